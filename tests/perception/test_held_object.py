"""Held-object carving: the d-inflated box shrinks to what no camera sees through, never past the object."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.surface_samples import epsilon_cover_of_box
from services.perception import DepthFrame, HeldObjectConfig, LiveMap, OccupancyConfig
from services.perception.held_object import HeldObjectVolume
from tests.perception.test_self_filter import F, H, K, W, look_along
from vlpsa import fr3

WORLD_T_HAND = np.eye(4)
WORLD_T_HAND[:3, 3] = [0.5, 0.0, 0.3]
OBJECT_CENTRE_HAND = np.array([0.0, 0.0, 0.04])  # below the hand's origin, as a grasped box hangs
OBJECT_HALF = np.full(3, 0.0225)
D = 0.03  # the inflation
TABLE = (np.array([0.5, 0.0, -0.01]), np.array([1.0, 1.0, 0.01]))


def render(T: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]]) -> DepthFrame:
    """z-depth of the nearest of axis-aligned boxes (centre, half) in world; 0 where nothing is hit."""
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones((H, W))], axis=-1) @ T[:3, :3].T
    depth = np.full((H, W), np.inf)
    for centre, half in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (centre - half - T[:3, 3]) / rays
            t2 = (centre + half - T[:3, 3]) / rays
        near = np.nanmax(np.minimum(t1, t2), axis=-1)
        far = np.nanmin(np.maximum(t1, t2), axis=-1)
        depth = np.where((near <= far) & (near > 0) & (near < depth), near, depth)
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return DepthFrame(sensor="c", stamp_s=0.0, depth=depth, K=K, world_T_camera=T, max_range_m=3.0)


def _views() -> list[DepthFrame]:
    obj = (WORLD_T_HAND[:3, 3] + OBJECT_CENTRE_HAND, OBJECT_HALF)
    target = obj[0]
    eyes = [
        target + np.array(e) for e in ([0.5, 0.0, 0.3], [0.0, 0.5, 0.3], [-0.3, -0.3, 0.3], [0.3, -0.3, -0.2])
    ]
    return [render(look_along(eye, target - eye), [obj, TABLE]) for eye in eyes]


def _volume() -> HeldObjectVolume:
    samples = epsilon_cover_of_box(
        OBJECT_HALF + D,
        0.01,
        np.block([[np.eye(3), OBJECT_CENTRE_HAND[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]),
    )
    return HeldObjectVolume.from_samples(
        "cube", samples, voxel_m=0.01, carve_margin_m=0.005, min_free_observations=2
    )


def test_carving_keeps_the_object_and_removes_what_is_seen_through() -> None:
    volume = _volume()
    assert volume.shape == (11, 11, 11) and volume.kept.all()  # 2 * (0.0225 + 0.03) = 10.5 cm -> 11 cubes
    views = _views()
    assert volume.carve(views[0], WORLD_T_HAND) == 0  # one see-through is not enough
    carved = sum(volume.carve(frame, WORLD_T_HAND) for frame in views[1:] + views)  # each view twice
    assert carved > 0.5 * volume.kept.size and volume.kept_fraction < 0.3  # measured 0.21
    offset = np.abs(volume.centres_hand - OBJECT_CENTRE_HAND) - OBJECT_HALF
    overlaps_object = np.all(offset <= 0.005, axis=1)
    assert np.all(volume.kept[overlaps_object])
    # A cube more than 2 cm from the object (cube centre) is seen through from some side: carved.
    far = np.linalg.norm(np.maximum(offset, 0.0), axis=1) > 0.02
    assert np.count_nonzero(far) > 300 and not volume.kept[far].any()
    boundary = volume.boundary_points_hand()
    assert 0 < len(boundary) < np.count_nonzero(volume.kept)
    assert volume.cover_radius_m == pytest.approx(0.00866, abs=1e-5)


def test_the_live_map_carves_a_grasped_object_and_drops_it_on_release() -> None:
    config = OccupancyConfig(min_corner_m=(0.2, -0.3, 0.0), size_m=(0.6, 0.6, 0.6), resolution_m=0.02)
    live = LiveMap(config, held_object=HeldObjectConfig(voxel_m=0.01, carve_margin_m=0.005))
    q = fr3.Q_HOME
    live.add_joint_state(0.0, q)
    hand = live.hand_pose(q)
    samples = epsilon_cover_of_box(np.full(3, 0.04), 0.01)
    live.grasp("cube", samples, 0.01)
    assert live.held is not None and live.samples.group_names[-1] == "cube"
    assert live.exclusion_radius_m == pytest.approx(0.04, abs=1e-4)
    frames = [
        render(look_along(hand[:3, 3] + e, -np.asarray(e)), [TABLE]) for e in ([0.4, 0, 0.3], [0, 0.4, 0.3])
    ]
    for frame in frames * 2:
        report = live.integrate_depth(frame)
        assert report.accepted
    assert live.held.kept_fraction < 0.9  # nothing there: the views carve what they see
    live.release()
    assert live.held is None and "cube" not in live.samples.group_names
