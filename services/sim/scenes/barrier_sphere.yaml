# Barrier probe: a ball beside the hand (closed-loop barrier tests).
#
# At Q_HOME the TCP is at (0.307, 0, 0.487) and the hand spans y in about
# [-0.1, 0.1]. The ball (radius 0.05) hangs at (0.31, 0.25, 0.5), its surface
# 0.1 m from the hand's side; a TCP target at y = 0.35 drives the hand into it.
# World frame = robot base frame, z up, table top z = 0. Lengths m, quaternions [w, x, y, z].
name: barrier_sphere
prompt: "reach sideways"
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
  - name: ball
    shape: sphere
    radius: 0.05
    pos: [0.31, 0.25, 0.5]
    rgba: [0.95, 0.55, 0.1, 1.0]

object:
  name: cube
  half_extents: [0.0225, 0.0225, 0.0225]
  pos: [0.5, -0.4, 0.0225]
  mass_kg: 0.1

container:
  name: bin
  pos: [0.65, 0.0, 0.0]
  inner_half_extents: [0.07, 0.07]
  wall_height_m: 0.07
  wall_thickness_m: 0.008

dynamic: []
