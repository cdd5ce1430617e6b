"""`vlpsa bench filter` with tiny repeats: runs, prints the table, writes valid JSON (no timing asserts)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vlpsa.bench_filter_scene import scene_occupancy
from vlpsa.cli import main


def test_scene_is_deterministic_and_clear_of_the_robot_base() -> None:
    a, origin = scene_occupancy(0.03)
    b, _ = scene_occupancy(0.03)
    np.testing.assert_array_equal(a, b)
    assert 0.005 < a.mean() < 0.2
    centres = origin + 0.03 * np.stack(np.nonzero(a), axis=1)
    assert np.min(np.linalg.norm(centres[:, :2], axis=1)) > 0.1  # nothing within 10 cm of the base axis


def test_bench_filter_runs_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    args = [
        "bench",
        "filter",
        "--epsilons",
        "0.06",
        "--dense-radius-m",
        "0.005",
        "--cache-dir",
        str(tmp_path),
    ]
    args += ["--configs", "1", "--ticks", "3", "--qp-ticks", "3", "--runs", "1", "--grid-spacing-m", "0.03"]
    args += ["--interpolant", "trilinear", "--json", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "cover radius (mm)" in text and "daqp/pruned" in text and "piqp" in text
    report = json.loads(out.read_text())
    (case,) = report["cases"].values()
    assert case["n_samples"] > 0 and max(case["cover_radius_m"].values()) <= 0.06
    assert case["interpolant"] == "trilinear"
    assert set(case["qp"]) == {"piqp/full", "piqp/pruned", "daqp/full", "daqp/pruned"}
    for row in case["qp"].values():
        assert row["median_ms"] > 0
    for backend in ("piqp", "daqp"):
        tick = case["ticks"][backend]
        assert tick["tick_median_ms"] > 0 and 0.0 <= tick["ok_fraction"] <= 1.0
    assert case["qp_rows"] > 2 * case["n_samples"]  # both levels' rows plus the limits
