# Barrier probe: a wall in front of the hand (closed-loop barrier tests).
#
# At Q_HOME the TCP is at (0.307, 0, 0.487) pointing down; the wall's face is
# at x = 0.46, 0.15 m ahead of the TCP, spanning y in [-0.3, 0.3] and z in
# [0.25, 0.56] (below link 7). A TCP target at x = 0.6 drives the hand (or the long box it
# holds, which sticks out 0.08 m along x) into the wall. The object (a long
# box, grasped across its 4.5 cm y width) starts on the table out of the way;
# the held-box test puts it in the hand (services.sim.grasp_start).
# World frame = robot base frame, z up, table top z = 0. Lengths m, quaternions [w, x, y, z].
name: barrier_wall
prompt: "push forward"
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
  - name: wall
    shape: box
    half_extents: [0.02, 0.3, 0.155]
    pos: [0.48, 0.0, 0.405]
    rgba: [0.5, 0.5, 0.55, 1.0]

object:
  name: long_box
  half_extents: [0.08, 0.0225, 0.0225]
  pos: [0.3, -0.45, 0.0225]
  mass_kg: 0.05  # light and grippy: the grasp must survive the push's accelerations
  friction: [2.0, 0.01, 0.001]

container:
  name: bin
  pos: [0.3, 0.45, 0.0]
  inner_half_extents: [0.07, 0.07]
  wall_height_m: 0.07
  wall_thickness_m: 0.008

dynamic: []
