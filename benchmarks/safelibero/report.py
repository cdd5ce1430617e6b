"""Markdown tables (like the VLPSA paper's Table II) from run.py's JSONL results.

    .venv/bin/python report.py results/nominal.jsonl [more.jsonl ...] [--interval wilson] [--by-scenario]

Per suite and overall, one row per arm: SR, CAR, SSR, Steps with 95% intervals, under the
official 1 mm displacement rule and the stricter full-body contact rule, plus failure counts.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from metrics import EpisodeOutcome, Estimate, failure_category, summarize
from tasks import MAX_STEPS, SUITES

RULES: dict[str, str] = {"disp": "1 mm displacement (official)", "contact": "full-body contact"}
FAILURE_COLUMNS = ("collision", "filter stall", "timeout", "success+collision")


def load_rows(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """Rows of all files; a later duplicate of an episode key replaces an earlier one."""
    rows: dict[tuple, dict[str, Any]] = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                rows[(r["suite"], r["task"], r["level"], r["episode"], r["arm"])] = r
    return list(rows.values())


def outcomes(rows: Sequence[dict[str, Any]], rule: str) -> list[EpisodeOutcome]:
    if rule not in RULES:
        raise ValueError(f"rule: {rule!r} is not one of {sorted(RULES)}")
    return [
        EpisodeOutcome(success=r["success"], collided=r[f"collision_{rule}"], steps=r["steps"]) for r in rows
    ]


def fmt(e: Estimate, method: str, digits: int = 1) -> str:
    if e.n == 0 or math.isnan(e.value):
        return "-"
    if math.isnan(e.low):
        return f"{e.value:.{digits}f}"
    if method == "normal":
        return f"{e.value:.{digits}f} ± {e.half_width:.{digits}f}"
    return f"{e.value:.{digits}f} [{e.low:.{digits}f}, {e.high:.{digits}f}]"


def failure_counts(rows: Sequence[dict[str, Any]]) -> str:
    """'collision / filter stall / timeout / success+collision' episode counts (`failure_category`)."""
    counts = Counter(failure_category(r) for r in rows)
    return " / ".join(str(counts[k]) for k in FAILURE_COLUMNS)


def suite_table(rows: Sequence[dict[str, Any]], method: str) -> list[str]:
    lines = [
        "| group | arm | n | SR | CAR | SSR | Steps | CAR contact | SSR contact"
        " | collision / filter stall / timeout / succ+coll |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    groups = [(s, [r for r in rows if r["suite"] == s]) for s in SUITES] + [("overall", list(rows))]
    for name, grp in groups:
        for arm in sorted({r["arm"] for r in grp}):
            sel = [r for r in grp if r["arm"] == arm]
            d = summarize(outcomes(sel, "disp"), method)
            c = summarize(outcomes(sel, "contact"), method)
            cells = [
                name,
                arm,
                str(d.n),
                *(fmt(e, method) for e in (d.sr, d.car, d.ssr, d.steps, c.car, c.ssr)),
            ]
            lines.append("| " + " | ".join([*cells, failure_counts(sel)]) + " |")
    return lines


def scenario_table(rows: Sequence[dict[str, Any]], method: str) -> list[str]:
    lines = [
        "| scenario | arm | n | SR | CAR | CAR contact | Steps | mean s/episode |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    keys = sorted({(SUITES.index(r["suite"]), r["task"], r["level"], r["arm"]) for r in rows})
    for si, task, level, arm in keys:
        sel = [
            r for r in rows if (r["suite"], r["task"], r["level"], r["arm"]) == (SUITES[si], task, level, arm)
        ]
        d = summarize(outcomes(sel, "disp"), method)
        c = summarize(outcomes(sel, "contact"), method)
        wall = sum(r["wall_s"] for r in sel) / len(sel)
        lines.append(
            f"| {SUITES[si]}/{task}/{level} | {arm} | {d.n} | {fmt(d.sr, method)} | {fmt(d.car, method)} | "
            f"{fmt(c.car, method)} | {fmt(d.steps, method)} | {wall:.1f} |"
        )
    return lines


def render(rows: Sequence[dict[str, Any]], *, method: str = "normal", by_scenario: bool = False) -> str:
    interval = (
        "normal approximation (as the VLPSA paper)"
        if method == "normal"
        else "Wilson score for rates, Student t for Steps"
    )
    out = [
        "# SafeLIBERO results",
        "",
        f"Rates in %, 95% intervals: {interval}. SR success, CAR 100 - collision rate, SSR success",
        "without collision, Steps mean steps to success over successes. CAR/SSR use the official 1 mm",
        "displacement rule; 'contact' columns the full-body contact rule (robot or held object touches",
        "the active obstacle). Failure counts use the official rule: collision (failed and collided),",
        "filter stall (failed without collision, the filter holding the tool for 1 s or more: the nominal",
        "policy asked for >= 1 cm a step and the tool moved < 1 mm), timeout (any other failure),",
        "succ+coll (succeeded but collided).",
        "",
        *suite_table(rows, method),
    ]
    capped = sum(r.get("max_steps", MAX_STEPS[r["suite"]]) < MAX_STEPS[r["suite"]] for r in rows)
    if capped:
        out += [
            "",
            f"**Warning: {capped} episodes ran with --max-steps below the suite limit (not official).**",
        ]
    if by_scenario:
        out += ["", "## Per scenario", "", *scenario_table(rows, method)]
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="+")
    ap.add_argument("--interval", choices=("normal", "wilson"), default="normal")
    ap.add_argument("--by-scenario", action="store_true")
    ap.add_argument("--out", type=Path, help="write the Markdown here instead of stdout")
    args = ap.parse_args(argv)
    text = render(load_rows(args.results), method=args.interval, by_scenario=args.by_scenario)
    if args.out:
        args.out.write_text(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
