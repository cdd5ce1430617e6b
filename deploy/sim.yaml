# VLPSA stack in simulation: every service as a local process on this machine,
# the MuJoCo sim behind the robot gateway's topics, lockstep clock.
# Defaults live in the config dataclasses; this file only sets what differs.
# Override any field with `--set section.field=value` or VLPSA__SECTION__FIELD=value.
robot: fr3

bus:                         # Zenoh peer mode on loopback, multicast scouting off
  hub_listen: tcp/127.0.0.1:7447
  connect: [tcp/127.0.0.1:7447]
  listen: [tcp/127.0.0.1:0]

clock:
  mode: lockstep             # deterministic; "realtime" for hardware
  control_dt_s: 0.001        # 1 kHz joint state in, joint-velocity command out

services: [sim, policy, filter, perception, poisson, recorder]

sim:
  core:
    scene: pick_place_clutter
    seed: 0
    episode_timeout_s: 20.0    # the plan takes 7.4 s unhindered, 10-13 s when the barrier slows or holds the arm
  depth_rate_hz: 15.0         # 2 cameras x 320x240, software GL here; 30 Hz on a GPU box
  lidar_rate_hz: 10.0

policy:
  core:
    backend: scripted
    scripted:
      carry_height_m: 0.2    # TCP 0.22 m above the table: the held cube meets the scene's post
      leg_timeout_s: 5.0     # a knot not reached 5 s past its nominal time fails the plan (logged)
      # replan_raise_m: 0.1  # opt-in: a carry held 1 s without progress is re-planned 0.1 m higher
  rate_hz: 10.0

filter:
  core:
    field_max_age_s: 0.25    # depth at 15 Hz -> occupancy -> field at 20 Hz: ages reach ~0.15 s
    qp:
      backend: daqp
    tracking:
      slack_weight: 1.0      # a cheap CLF slack: the barrier may hold the arm off the policy's path
    barrier:
      enabled: true          # the robot's surface samples against the dual field (--no-filter: off)
      # The field's latency (50-150 ms) is budgeted by the filter node, which predicts each
      # field to the age it has when the next one comes with its own dh/dt (min(dh/dt, 0)):
      # the ball (0.35 m/s) lowers h ahead of it. A constant stale margin grows with the
      # age inside a field's life, faster than a held-back sample can retreat (min h < 0 at
      # fr3_link5 in the grasp descent with 0.01), and at 0.0625 it closes the free space around
      # the cube (the fingers stop 8 cm above it).
      stale_margin_per_s: 0.0

perception:
  core:
    resolution_m: 0.02       # 75^3 cells over the 1.5 m cube: the free space by the cube and bin is cells wide
    backend: warp
    device: cpu
  # KNOWN VIOLATION (warned at startup, vlpsa/stack.self_filter_band_violation): perception drops
  # returns within r_E = 2 cm cover + 2 cm = 4 cm of a robot sample (7 cm along camera rays), but
  # the barrier keeps samples only poisson.core.epsilon_m = 2 cm from the map, so an obstacle 2-4 cm
  # from the arm is invisible (seed 0: the ball grazes the hand at the bin). A consistent set
  # (sim.grasp_cover_epsilon_m=0.01, perception.self_filter.samples.epsilon_m=0.01,
  # perception.self_filter.camera_range_margin_m=0, perception.core.flying_pixel_jump_m=0,
  # poisson.core.epsilon_m=0.03) fixes seed 0's contact but its 3 cm buffer stalls the place
  # in the bin on seed 7; r_E cannot go below ~3 cm: the FR3 visual meshes the cameras see lie
  # up to 1.6 cm outside the 1 cm cover of its collision meshes.
  targets:
    pick_margin_m: 0.06      # the cleared box around the cube: room for the open fingers (8 cm)
    place_margin_m: 0.02     # the bin's floor, so the cube can be set down inside its walls
  publish_rate_hz: 20.0

poisson:
  rate_hz: 20.0
  device: cpu
  core:
    method: multigrid        # converged to 1e-4 warm-started on this CPU
  grid:
    coarsen_factor: 2        # 4 cm coarse level over the 2 cm perception grid; 2 cm window
    fine_min_corner_m: [0.27, -0.43, -0.05]   # the fine window holds the cube, the post and the bin
    fine_size_m: [0.48, 0.88, 0.44]

recorder:
  output_dir: runs/latest
