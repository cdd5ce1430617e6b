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
    episode_timeout_s: 12.0    # the scripted plan takes about 7.4 s
  depth_rate_hz: 15.0         # 2 cameras x 320x240, software GL here; 30 Hz on a GPU box
  lidar_rate_hz: 10.0

policy:
  core:
    backend: scripted
    scripted:
      carry_height_m: 0.2    # TCP 0.22 m above the table: the held cube meets the scene's post
  rate_hz: 10.0

filter:
  core:
    field_max_age_s: 0.25    # depth at 15 Hz -> occupancy -> field at 20 Hz: ages reach ~0.15 s
    qp:
      backend: daqp
    barrier:
      enabled: false         # the robot's surface samples against the dual field (--no-filter: off)

perception:
  core:
    resolution_m: 0.04       # 38^3 cells over the 1.5 m cube; 2 cm fits this CPU, 1 cm wants a GPU
    backend: warp
    device: cpu
  publish_rate_hz: 20.0

poisson:
  rate_hz: 20.0
  device: cpu
  core:
    method: multigrid        # converged to 1e-4 in a few ms on this CPU for the 4 cm grid
  grid:
    coarsen_factor: 2        # 8 cm coarse level over the 4 cm perception grid; 4 cm window

recorder:
  output_dir: runs/latest
