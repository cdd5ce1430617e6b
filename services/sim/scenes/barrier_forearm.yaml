# Barrier probe: a slab above the forearm (closed-loop barrier tests).
#
# At Q_HOME the forearm (fr3_link5) runs nearly level at z ~ 0.7 from the
# elbow (x ~ -0.1) to the wrist (x ~ 0.22) while the hand hangs at x = 0.31.
# The slab's underside is at z = 0.86 over x in [-0.1, 0.2], not above the
# hand: raising the TCP by 0.25 m lifts the forearm into the slab while the
# hand itself stays clear of it.
# World frame = robot base frame, z up, table top z = 0. Lengths m, quaternions [w, x, y, z].
name: barrier_forearm
prompt: "lift"
table_top_z_m: 0.0

robot:
  base_pos: [0.0, 0.0, 0.0]
  base_quat_wxyz: [1.0, 0.0, 0.0, 0.0]

table:
  name: table
  shape: box
  half_extents: [0.55, 0.75, 0.025]
  pos: [0.45, 0.0, -0.025]

bodies:
  - name: slab
    shape: box
    half_extents: [0.15, 0.2, 0.02]
    pos: [0.05, 0.0, 0.88]
    rgba: [0.5, 0.5, 0.55, 1.0]

object:
  name: cube
  half_extents: [0.0225, 0.0225, 0.0225]
  pos: [0.5, -0.4, 0.0225]
  mass_kg: 0.1

container:
  name: bin
  pos: [0.5, 0.4, 0.0]
  inner_half_extents: [0.07, 0.07]
  wall_height_m: 0.07
  wall_thickness_m: 0.008

dynamic: []
