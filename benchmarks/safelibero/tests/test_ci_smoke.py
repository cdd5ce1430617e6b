"""The CI smoke run: one scenario per suite, two episodes each, every arm, through run.py and report.py.

Episodes are cut at SMOKE_MAX_STEPS (env SAFELIBERO_SMOKE_STEPS) so CI's 2 cores finish them; the
committed results run them in full. What it proves: every arm builds, steps and scores the same
initial states on all four suites, rows carry both collision rules, and the report renders them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import report
import run
from arms import ARMS

SMOKE_SCENARIOS = (("spatial", 1, "I"), ("object", 1, "I"), ("goal", 0, "I"), ("long", 0, "I"))
SMOKE_EPISODES = "2"
SMOKE_MAX_STEPS = int(os.environ.get("SAFELIBERO_SMOKE_STEPS", "100"))


def _units() -> list[run.Unit]:
    return [u for s, t, lv in SMOKE_SCENARIOS for u in run.work_units(s, str(t), lv, SMOKE_EPISODES)]


@pytest.fixture(scope="module")
def smoke_rows(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[dict]]:
    """Every arm's rows of the smoke run (the run is shared by the tests below)."""
    out_dir = Path(os.environ.get("SAFELIBERO_SMOKE_OUT", tmp_path_factory.mktemp("smoke")))
    rows = {}
    for arm in ARMS:
        out = out_dir / f"{arm}.jsonl"
        out.unlink(missing_ok=True)
        assert run.run(_units(), arm=arm, out=out, max_steps=SMOKE_MAX_STEPS) == 8
        rows[arm] = [json.loads(line) for line in out.read_text().splitlines()]
    return rows


def test_every_arm_runs_the_same_initial_states_on_every_suite(smoke_rows: dict[str, list[dict]]) -> None:
    want = sorted((s, t, lv, e) for s, t, lv in SMOKE_SCENARIOS for e in (0, 1))
    for arm, rows in smoke_rows.items():
        assert sorted((r["suite"], r["task"], r["level"], r["episode"]) for r in rows) == want, arm
        for r in rows:
            assert r["arm"] == arm
            assert 1 <= r["steps"] <= SMOKE_MAX_STEPS
            assert "obstacle" in r["obstacle"]
            # both rules on every row, each consistent with its own evidence
            assert r["collision_disp"] == (r["max_disp_l1_m"] > 1e-3)
            assert r["collision_contact"] == (r["collision_contact_step"] is not None)
    # one initial state per (scenario, episode): the same obstacle for every arm
    obstacles = {
        arm: sorted(((r["suite"], r["task"], r["episode"]), r["obstacle"]) for r in rows)
        for arm, rows in smoke_rows.items()
    }
    assert len({tuple(o) for o in obstacles.values()}) == 1


def test_the_report_gives_every_arm_under_both_rules(
    smoke_rows: dict[str, list[dict]], tmp_path: Path
) -> None:
    paths = []
    for arm, rows in smoke_rows.items():
        path = tmp_path / f"{arm}.jsonl"
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        paths.append(path)
    text = report.render(report.load_rows(paths))
    for arm in smoke_rows:
        assert f"| overall | {arm} | 8 |" in text
        for suite, _, _ in SMOKE_SCENARIOS:
            assert f"| {suite} | {arm} | 2 |" in text
    assert "CAR contact" in text and "SSR contact" in text
