"""Two nominal episodes through run.py: JSONL rows, resume skips them, report renders them."""

import json
from pathlib import Path

import report
import run


def test_two_episode_nominal_run_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "results.jsonl"
    argv = [
        "--suite",
        "object",
        "--task",
        "1",
        "--level",
        "I",
        "--episodes",
        "2",
        "--arm",
        "nominal",
        "--out",
        str(out),
        "--max-steps",
        "60",
    ]
    assert run.main(argv) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["episode"] for r in sorted(rows, key=lambda r: r["episode"])] == [0, 1]
    for r in rows:
        assert (r["suite"], r["task"], r["level"], r["arm"]) == ("object", 1, "I", "nominal")
        assert r["task_name"] == "pick_up_the_chocolate_pudding_and_place_it_in_the_basket"
        assert 1 <= r["steps"] <= 60 and r["max_steps"] == 60
        assert isinstance(r["success"], bool) and isinstance(r["collision_disp"], bool)
        assert r["collision_disp"] == (r["collision_disp_step"] is not None)
        assert r["collision_disp"] == (r["max_disp_l1_m"] > 1e-3)
        assert r["collision_contact"] == (r["collision_contact_step"] is not None)
        assert "obstacle" in r["obstacle"]
    # resumed: nothing new runs, the file is unchanged
    before = out.read_text()
    units = run.work_units("object", "1", "I", "2")
    assert run.run(units, arm="nominal", out=out) == 0
    assert out.read_text() == before
    # one more episode runs alone
    assert run.run(run.work_units("object", "1", "I", "0-2"), arm="nominal", out=out, max_steps=20) == 1
    assert len(out.read_text().splitlines()) == 3

    text = report.render(report.load_rows([out]))
    assert "| object | nominal | 3 |" in text
    assert "| overall | nominal | 3 |" in text
    assert "3 episodes ran with --max-steps" in text


def test_unknown_arm_and_bad_episodes_are_rejected(tmp_path: Path) -> None:
    import pytest

    with pytest.raises(ValueError, match=r"available: .*'vlpsa-ni'"):
        run.run(run.work_units("object", "1", "I", "1"), arm="vlpsa-x", out=tmp_path / "x.jsonl")
    with pytest.raises(ValueError, match="--episodes"):
        run.work_units("object", "1", "I", "49-50")
