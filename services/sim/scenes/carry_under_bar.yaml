# Grasp-triggered sample injection (paper Sec. III-B): a carry past a low bar.
#
# The tall box (14 cm) is held near its top: its centre 5 cm below the TCP
# (services.sim.grasp_start.grasp_in_hand with offset (0, 0, 0.05) in the
# TCP frame), so it hangs to 12 cm below the fingertips. Carrying it at the
# home height (TCP z = 0.487) along +x to x = 0.65 passes the horizontal bar
# across the path at x = 0.45: its top (z = 0.397) is 9 cm under the TCP, so
# the hand alone clears it with room for the occupancy buffer, while the
# box's lower 3 cm do not - the box must go over it or stop. Without the
# box's samples (the paper's VLPSA-NI ablation) the filter sees only the
# hand and drives the box into the bar.
# World frame = robot base frame, z up, table top z = 0. Lengths m, quaternions [w, x, y, z].
name: carry_under_bar
prompt: "carry the box forward"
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
  - name: bar
    shape: capsule
    radius: 0.015
    half_length: 0.25
    pos: [0.45, 0.0, 0.382]
    quat_wxyz: [0.70710678, 0.70710678, 0.0, 0.0]  # capsule axis along world y
    rgba: [0.5, 0.5, 0.55, 1.0]

object:
  name: tall_box
  half_extents: [0.0225, 0.0225, 0.07]
  pos: [0.3, -0.4, 0.07]
  mass_kg: 0.05  # light and grippy: the grasp must survive the carry's accelerations
  friction: [2.0, 0.01, 0.001]

container:
  name: bin
  pos: [0.65, 0.4, 0.0]
  inner_half_extents: [0.07, 0.07]
  wall_height_m: 0.07
  wall_thickness_m: 0.008

dynamic: []
