"""Scene files: validation messages, default scene layout, the blocked straight carry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from services.sim.scene import SCENES_DIR, load_scene
from vlpsa.errors import SceneError

# The carry height the default scene is designed for: TCP (and the held
# object's centre) 0.22 m above the table top.
CARRY_HEIGHT_M = 0.22


def _default_data() -> dict:
    return yaml.safe_load((SCENES_DIR / "pick_place_clutter.yaml").read_text())


def _write(tmp_path: Path, data: dict, name: str = "bad.yaml") -> str:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_default_scene_loads_by_name_and_path() -> None:
    scene = load_scene("pick_place_clutter")
    assert scene.name == "pick_place_clutter"
    assert load_scene(str(SCENES_DIR / "pick_place_clutter.yaml")).object.name == scene.object.name
    assert [c.name for c in scene.cameras] == ["cam_front", "cam_left"]
    assert all((c.width, c.height) == (320, 240) for c in scene.cameras)
    assert scene.lidar is not None and scene.prompt
    assert {d.name for d in scene.dynamic} >= {"ball"}


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (
            lambda d: d["bodies"][2].update(half_extents=[0.1, -1]),
            "scene bad.yaml: bodies[2].half_extents: expected 3 positive numbers, got [0.1, -1]",
        ),
        (lambda d: d["bodies"][0].update(shape="cone"), "scene bad.yaml: bodies[0].shape: expected one of"),
        (lambda d: d["object"].pop("mass_kg"), "scene bad.yaml: object.mass_kg: expected a value (missing)"),
        (
            lambda d: d["cameras"][1].update(width=0),
            "scene bad.yaml: cameras[1].width: expected a positive integer, got 0",
        ),
        (
            lambda d: d["dynamic"][0].update(period_s="fast"),
            "scene bad.yaml: dynamic[0].period_s: expected a finite number",
        ),
        (lambda d: d["bodies"][1].update(name="cube"), "scene bad.yaml: object.name: expected a name unique"),
        (
            lambda d: d["object"].update(half_extents=[0.05, 0.05, 0.05]),
            "scene bad.yaml: object.half_extents",
        ),
        (lambda d: d.update(lidar={"name": "l"}), "scene bad.yaml: lidar.pos: expected a value (missing)"),
    ],
)
def test_validation_names_file_field_and_value(tmp_path: Path, mutate, message: str) -> None:
    data = _default_data()
    mutate(data)
    with pytest.raises(SceneError) as err:
        load_scene(_write(tmp_path, data))
    assert message in str(err.value)


def test_unknown_scene_lists_known() -> None:
    with pytest.raises(SceneError, match=r"known scenes: .*pick_place_clutter"):
        load_scene("no_such_scene")


def test_not_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(SceneError, match=r"scene list.yaml: <root>: expected a mapping"):
        load_scene(str(path))


def _segment_hits_box(p0: np.ndarray, p1: np.ndarray, centre: np.ndarray, half: np.ndarray) -> bool:
    """Slab test of the segment p0 -> p1 against an axis-aligned box."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if abs(p0[k] - centre[k]) > half[k]:
                return False
            continue
        a, b = sorted(((centre[k] - half[k] - p0[k]) / d[k], (centre[k] + half[k] - p0[k]) / d[k]))
        t0, t1 = max(t0, a), min(t1, b)
    return t0 <= t1


def test_straight_carry_brings_the_held_cube_into_the_post_and_crosses_the_ball_path() -> None:
    scene = load_scene("pick_place_clutter")
    post = next(b for b in scene.bodies if b.name == "post")
    ball = next(d for d in scene.dynamic if d.name == "ball")
    tcp_z = scene.table_top_z_m + CARRY_HEIGHT_M
    z = tcp_z - scene.object.half_extents[2] + 0.002  # just above the held cube's bottom face
    r = scene.randomization
    rng = np.random.default_rng(0)
    for _ in range(50):  # over the randomization ranges, corners included
        jo, jc = rng.choice([-1.0, 1.0], 2) * r.object_xy_m, rng.choice([-1.0, 1.0], 2) * r.container_xy_m
        p0 = np.array([scene.object.pos[0] + jo[0], scene.object.pos[1] + jo[1], z])
        p1 = np.array([scene.container.pos[0] + jc[0], scene.container.pos[1] + jc[1], z])
        assert _segment_hits_box(p0, p1, post.pos, np.array(post.shape.size))
        # The ball's sweep (a box around its path, inflated by its radius) crosses the carry line too.
        ends = [ball.position_at(t) for t in (ball.period_s / 4, 3 * ball.period_s / 4)]
        sweep_centre = 0.5 * (ends[0] + ends[1])
        sweep_half = 0.5 * np.abs(ends[0] - ends[1]) + ball.shape.size[0]
        assert _segment_hits_box(p0, p1, sweep_centre, sweep_half)
    # the cube's bottom meets the post by more than a cm; the TCP (and the hand above it) passes over
    post_top = post.pos[2] + post.shape.size[2]
    assert z + 0.01 < post_top < tcp_z - 0.005


def test_layout_reachable() -> None:
    scene = load_scene("pick_place_clutter")
    shoulder = scene.base_pos + np.array([0.0, 0.0, 0.333])
    for p in (scene.object.pos, scene.container.pos + np.array([0, 0, 0.1])):
        assert np.linalg.norm(p - shoulder) < 0.8  # FR3 reach is 0.855 m


def test_sim_core_imports_no_bus() -> None:
    import subprocess
    import sys

    code = (
        "import sys, services.sim, services.robot_gateway; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('zenoh', 'google') "
        "or m.startswith(('vlpsa.v1', 'vlpsa.runtime'))]; "
        "assert not bad, bad"
    )
    root = Path(__file__).resolve().parents[2]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)
