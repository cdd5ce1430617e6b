# Default VLPSA scene: pick the red cube, place it in the blue bin, past clutter.
#
# World frame = robot base frame (FR3 base at the origin, z up). The robot
# stands on the table: table top z = 0.0 m. Object at (0.5, -0.25), bin at
# (0.5, +0.25). A straight carry from the cube to the bin at the designed
# carry height (TCP 0.22 m above the table top, the held cube's bottom at
# 0.20 m) runs along x = 0.5 over the 0.21 m "post" at (0.5, 0.0): the hand
# alone clears it, the cube in the hand does not (the paper's VLPSA-NI case);
# the "ball" crosses that line at y = 0.10.
# Lengths m, angles deg, quaternions [w, x, y, z].
name: pick_place_clutter
prompt: "pick up the red cube and put it in the blue bin"
table_top_z_m: 0.0

robot:
  base_pos: [0.0, 0.0, 0.0]
  base_quat_wxyz: [1.0, 0.0, 0.0, 0.0]

table:
  name: table
  shape: box
  half_extents: [0.55, 0.75, 0.025]
  pos: [0.45, 0.0, -0.025]
  rgba: [0.55, 0.45, 0.35, 1.0]

bodies:  # static clutter
  - name: post
    shape: box
    half_extents: [0.04, 0.04, 0.105]
    pos: [0.5, 0.0, 0.105]
    rgba: [0.35, 0.35, 0.38, 1.0]
  - name: can
    shape: cylinder
    radius: 0.035
    half_length: 0.06
    pos: [0.33, -0.12, 0.06]
    rgba: [0.2, 0.6, 0.3, 1.0]
  - name: crate
    shape: box
    half_extents: [0.06, 0.05, 0.05]
    pos: [0.72, -0.2, 0.05]
    rgba: [0.6, 0.5, 0.2, 1.0]
  - name: block
    shape: box
    half_extents: [0.04, 0.04, 0.03]
    pos: [0.7, 0.1, 0.03]
    rgba: [0.5, 0.3, 0.6, 1.0]

object:
  name: cube
  half_extents: [0.0225, 0.0225, 0.0225]
  pos: [0.5, -0.25, 0.0225]
  mass_kg: 0.1
  friction: [1.5, 0.01, 0.001]
  rgba: [0.85, 0.1, 0.1, 1.0]

container:
  name: bin
  pos: [0.5, 0.25, 0.0]
  inner_half_extents: [0.07, 0.07]
  wall_height_m: 0.07
  wall_thickness_m: 0.008
  rgba: [0.15, 0.35, 0.8, 1.0]

dynamic:  # mocap bodies: centre + axis * amplitude * sin(2 pi t / period + phase)
  - name: ball
    shape: sphere
    radius: 0.05
    centre: [0.5, 0.1, 0.22]
    axis: [1.0, 0.0, 0.0]
    amplitude_m: 0.22
    period_s: 4.0
    phase_deg: 0.0
    rgba: [0.95, 0.55, 0.1, 1.0]
  - name: sweeper
    shape: capsule
    radius: 0.025
    half_length: 0.1
    centre: [0.82, 0.0, 0.3]
    quat_wxyz: [0.70710678, 0.0, 0.70710678, 0.0]  # capsule axis along world x
    axis: [0.0, 1.0, 0.0]
    amplitude_m: 0.3
    period_s: 6.0
    phase_deg: 90.0
    rgba: [0.9, 0.8, 0.1, 1.0]

cameras:
  - name: cam_front
    pos: [1.35, 0.0, 0.75]
    look_at: [0.5, 0.0, 0.05]
    width: 320
    height: 240
    fovy_deg: 58.0
    max_range_m: 3.0
  - name: cam_left
    pos: [0.55, 1.0, 0.8]
    look_at: [0.5, 0.0, 0.05]
    width: 320
    height: 240
    fovy_deg: 58.0
    max_range_m: 3.0

lidar:
  name: lidar
  pos: [1.05, 0.0, 0.25]
  n_azimuth: 360
  n_elevation: 16
  elevation_min_deg: -30.0
  elevation_max_deg: 15.0
  max_range_m: 4.0

randomization:
  object_xy_m: 0.03
  container_xy_m: 0.03
  dynamic_phase: true
