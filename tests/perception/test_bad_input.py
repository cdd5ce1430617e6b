"""Bad sensor input is rejected per frame with a counted reason, and the map keeps its last good state.

Real sim messages (services.sim.codec) into the perception service's handlers;
each broken copy changes one thing: the image's size, the calibration's size,
the intrinsics, the pose, NaN / inf depth, NaN ranges in a LiDAR sweep.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.perception import PerceptionNodeConfig
from services.perception.node import REJECT_BAD_SIZE, REJECT_INVALID, REJECT_NO_CALIBRATION, PerceptionService
from services.sim import SimConfig, Simulation
from services.sim import codec as sim_codec
from tests.perception.test_live_map_sim import GRID
from vlpsa.runtime.bus import InMemoryBus, InMemoryHub
from vlpsa.runtime.clock import ClockConfig
from vlpsa.stack import StackConfig


def _copy(msg: object) -> object:
    out = type(msg)()
    out.CopyFrom(msg)
    return out


def test_bad_frames_are_rejected_with_their_reason_and_leave_the_map_unchanged() -> None:
    sim = Simulation(SimConfig(seed=0))
    try:
        depth = sim.render_depth("cam_front")
    except RuntimeError as exc:  # no OpenGL backend on this machine
        pytest.skip(str(exc))
    lidar = sim.scene.lidar
    assert lidar is not None
    scan_msg = sim_codec.lidar_scan(
        sim.lidar_scan(),
        n_el=lidar.n_elevation,
        n_az=lidar.n_azimuth,
        el_min_deg=lidar.elevation_min_deg,
        el_max_deg=lidar.elevation_max_deg,
        max_range_m=lidar.max_range_m,
    )
    depth_msg = sim_codec.depth_image(depth, 3.0)
    stack = StackConfig(clock=ClockConfig(mode="realtime"), perception=PerceptionNodeConfig(core=GRID))
    service = PerceptionService(stack, InMemoryBus("perception", InMemoryHub()))
    service.live.add_joint_state(0.0, sim.q)
    service.live.set_gripper_width(sim.gripper_width_m)
    service._on_depth(depth_msg)  # one good frame of each sensor
    service._on_lidar(scan_msg)
    good = service.live.map.log_odds.copy()
    assert np.count_nonzero(good) > 10_000

    broken = []
    m = _copy(depth_msg)  # 320 x 240 bytes, said to be 320 x 200
    m.image.height = 200
    broken.append((m, REJECT_BAD_SIZE))
    m = _copy(depth_msg)  # the calibration is for another size
    m.calibration.width = 640
    broken.append((m, REJECT_BAD_SIZE))
    m = _copy(depth_msg)
    del m.calibration.K[:]
    broken.append((m, REJECT_NO_CALIBRATION))
    m = _copy(depth_msg)
    m.calibration.K[:] = [0.0] * 9
    broken.append((m, REJECT_NO_CALIBRATION))
    m = _copy(depth_msg)
    m.ClearField("camera_pose")
    broken.append((m, REJECT_NO_CALIBRATION))
    for value in (np.nan, np.inf):
        m = _copy(depth_msg)
        pixels = np.frombuffer(m.image.data, dtype=np.float32).copy()
        pixels[: int(0.6 * pixels.size)] = value  # 60 % > max_invalid_fraction = 0.5
        m.image.data = pixels.tobytes()
        broken.append((m, REJECT_INVALID))
    for msg, reason in broken:
        key = f"rejected/cam_front/{reason}"
        before = service.node.counters[key]
        service._on_depth(msg)
        assert service.node.counters[key] == before + 1, reason
    m = _copy(scan_msg)
    m.ranges[:] = [float("nan")] * len(m.ranges)
    service._on_lidar(m)
    m = _copy(scan_msg)
    m.cloud.ClearField("pose")
    service._on_lidar(m)

    np.testing.assert_array_equal(service.live.map.log_odds, good)  # the last good state
    c = service.node.counters
    assert c["rejected/cam_front/bad_size"] == 2 and c["rejected/cam_front/no_calibration"] == 3
    assert c["rejected/cam_front/invalid_returns"] == 2
    assert c["rejected/lidar/invalid_returns"] == 1 and c["rejected/lidar/no_calibration"] == 1
    totals = service.live.totals
    assert totals["cam_front"].frames == 1 and totals["cam_front"].rejected_frames == 7
    assert totals["lidar"].frames == 1 and totals["lidar"].rejected_frames == 2
    # A few NaN pixels (below the fraction) are counted and never used, the frame integrated.
    m = _copy(depth_msg)
    pixels = np.frombuffer(m.image.data, dtype=np.float32).copy()
    pixels[:1000] = np.nan
    m.image.data = pixels.tobytes()
    service._on_depth(m)
    assert totals["cam_front"].frames == 2 and totals["cam_front"].dropped >= 1000
    sim.close()
