"""Numbers of a sweep from its results table: outcome counts, success rates per axis, the feasibility map (gap
height x tunnel length of the first tunnel), solve-time statistics; as JSON and as a Markdown table."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from pulley_verify.resources import portable_path
from pulley_verify.sweep.outcomes import LABELS, MEANINGS, OUTCOMES, canonical
from pulley_verify.sweep.spec import Case, SweepSpec

#: More distinct values than this on a numeric axis are grouped into this many equal-width bins.
MAX_LEVELS = 8
#: m: a case is geometrically feasible when every tunnel's gap is at least the system's smallest vertical extent
#: (`pulley_verify.geometry.smallest_vertical_extent`) plus this.
FEASIBLE_MARGIN = 0.02
#: The feasibility map is drawn for at most this many distinct gaps and lengths (a grid, not random draws).
MAX_MAP_LEVELS = 12


def axis_groups(axes: list[str]) -> dict[str, list[str]]:
    """Axes by what they vary: "mismatch" (plant. and params.), "noise" (measurement.), "other"."""
    groups: dict[str, list[str]] = {"mismatch": [], "noise": [], "other": []}
    for key in axes:
        if key.startswith(("plant.", "params.")):
            groups["mismatch"].append(key)
        elif key.startswith("measurement."):
            groups["noise"].append(key)
        else:
            groups["other"].append(key)
    return groups


def current_rows(cases: list[Case], rows: list[dict]) -> list[dict]:
    """The rows of ``cases`` (a table may also hold rows of an earlier version of the sweep), in case order, their
    outcomes as named today (`pulley_verify.sweep.outcomes.canonical`)."""
    by_id = {row["case_id"]: row for row in rows}
    return [{**by_id[c.case_id], "outcome": canonical(by_id[c.case_id]["outcome"])} for c in cases
            if c.case_id in by_id]


def _majority(outcomes: list[str]) -> str:
    """The most frequent outcome; a tie goes to the worse one."""
    counts = Counter(outcomes)
    return max(OUTCOMES, key=lambda o: (counts[o], OUTCOMES.index(o)))


def feasibility(cases: list[Case], rows: list[dict]) -> dict | None:
    """The map gap height x length of the first tunnel, or None unless one of them takes two values or more and
    neither more than `MAX_MAP_LEVELS` (random draws are binned per axis instead, `levels`).

    Each cell: the majority outcome of its cases, how many passed of how many have rows, how many of those passed
    by a detour (around or over the tunnel, not between its plates), the smallest clearance.
    """
    tunnel_cases = [c for c in cases if c.scenario.tunnels]
    if not tunnel_cases:
        return None
    key = {c.case_id: (round(c.scenario.tunnels[0].gap, 9), round(c.scenario.tunnels[0].length, 9))
           for c in tunnel_cases}
    gaps = sorted({g for g, _ in key.values()})
    lengths = sorted({length for _, length in key.values()})
    if (len(gaps) < 2 and len(lengths) < 2) or max(len(gaps), len(lengths)) > MAX_MAP_LEVELS:
        return None
    cells = [[{"outcome": None, "passed": 0, "detours": 0, "n": 0, "cases": 0, "min_clearance_m": None}
              for _ in lengths] for _ in gaps]
    outcomes: dict[tuple[int, int], list[str]] = {}
    by_id = {row["case_id"]: row for row in rows}
    for case in tunnel_cases:
        gap, length = key[case.case_id]
        i, j = gaps.index(gap), lengths.index(length)
        cell = cells[i][j]
        cell["cases"] += 1
        row = by_id.get(case.case_id)
        if row is None:
            continue
        cell["n"] += 1
        cell["passed"] += row["outcome"] == "passed"
        cell["detours"] += row["outcome"] == "passed" and row.get("through_tunnels") is False
        outcomes.setdefault((i, j), []).append(row["outcome"])
        clearance = row.get("min_clearance_m")
        if isinstance(clearance, float | int) and (cell["min_clearance_m"] is None
                                                    or clearance < cell["min_clearance_m"]):
            cell["min_clearance_m"] = float(clearance)
    for (i, j), seen in outcomes.items():
        cells[i][j]["outcome"] = _majority(seen)
    return {"gap_m": gaps, "length_m": lengths, "cells": cells}


def gap_margin(case: Case) -> float | None:
    """m: the smallest tunnel gap of ``case`` minus the system's smallest vertical extent (None without tunnels)."""
    from pulley_verify.geometry import smallest_vertical_extent

    if not case.scenario.tunnels:
        return None
    extent = smallest_vertical_extent(case.params, case.scenario.bounds)
    return min(t.gap for t in case.scenario.tunnels) - extent


def geometric_classes(cases: list[Case], rows: list[dict]) -> dict | None:
    """The cases with tunnels split into geometrically feasible (every gap >= the smallest vertical extent +
    `FEASIBLE_MARGIN`) and infeasible; per class: cases, rows, the count of each outcome, how many passed through
    every tunnel (`through_tunnels`) and that rate over the rows, and how many passed through every tunnel in the
    way of the start-goal line (`through_tunnels_in_the_way`: beside the others allowed) and that rate, and how many
    the planner's own passage rule blocks before the run (`obstacles.decide_passages`: a gap below the extent plus
    twice the rows' margin, which can be above `FEASIBLE_MARGIN`). None without tunnel cases."""
    from pulley_verify.obstacles import decide_passages

    tunnel_cases = [c for c in cases if c.scenario.tunnels]
    if not tunnel_cases:
        return None
    by_id = {row["case_id"]: row for row in rows}
    out = {}
    for name, feasible in (("feasible", True), ("infeasible", False)):
        members = [c for c in tunnel_cases if (gap_margin(c) >= FEASIBLE_MARGIN - 1e-12) is feasible]
        seen = [by_id[c.case_id] for c in members if c.case_id in by_id]
        counts = Counter(row["outcome"] for row in seen)
        through = sum(row["outcome"] == "passed" and row.get("through_tunnels") is True for row in seen)
        in_the_way = sum(row["outcome"] == "passed" and row.get("through_tunnels_in_the_way",
                                                                 row.get("through_tunnels")) is True for row in seen)
        by_rule = sum(any(p.blocked for p in decide_passages(c.scenario, c.params)) for c in members)
        out[name] = {"cases": len(members), "rows": len(seen), "outcomes": {o: counts[o] for o in OUTCOMES},
                     "blocked_by_passage_rule": by_rule,
                     "passed_through": through, "pass_through_rate": through / len(seen) if seen else None,
                     "passed_through_in_the_way": in_the_way,
                     "pass_through_in_the_way_rate": in_the_way / len(seen) if seen else None}
    return {"margin_m": FEASIBLE_MARGIN, **out}


def _numeric(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def levels(rows: list[dict], key: str) -> list[dict]:
    """Success per value of ``key``: exact values, or `MAX_LEVELS` bins of a numeric axis with more values (of equal
    width, or of equal ratio when the values span a factor of 10 or more).

    Each level: ``value`` (a number, the bin's centre for bins, or the value's text), ``low``/``high`` for bins,
    ``n``, ``passed``, ``rate`` and the count of each outcome.
    """
    values = [row.get(key) for row in rows]
    numeric = all(_numeric(v) for v in values)
    distinct = sorted({v for v in values}, key=lambda v: v) if numeric else sorted({str(v) for v in values})
    groups: list[tuple[dict, list[dict]]] = []
    if numeric and len(distinct) > MAX_LEVELS:
        low, high = min(distinct), max(distinct)
        spread = low > 0 and high / low >= 10  # a log-uniform draw: bins of equal ratio
        edges = (np.geomspace if spread else np.linspace)(low, high, MAX_LEVELS + 1)
        index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, MAX_LEVELS - 1)
        for b in range(MAX_LEVELS):
            members = [row for row, k in zip(rows, index, strict=True) if k == b]
            centre = np.sqrt(edges[b] * edges[b + 1]) if spread else (edges[b] + edges[b + 1]) / 2
            groups.append(({"value": float(centre), "low": float(edges[b]),
                            "high": float(edges[b + 1])}, members))
    else:
        for level in distinct:
            members = [row for row, v in zip(rows, values, strict=True) if (v if numeric else str(v)) == level]
            groups.append(({"value": level}, members))
    out = []
    for head, members in groups:
        counts = Counter(row["outcome"] for row in members)
        n = len(members)
        out.append({**head, "n": n, "passed": counts["passed"], "rate": counts["passed"] / n if n else None,
                    **{o: counts[o] for o in OUTCOMES}})
    return out


def solve_time_stats(rows: list[dict]) -> dict:
    """Over the cases with a closed loop: medians of the per-case mean and median, the largest p95 and max (ms)."""
    def column(name: str) -> np.ndarray:
        return np.array([row[name] for row in rows if _numeric(row.get(name))], dtype=float)

    medians, means, p95, maxima = (column(n) for n in ("solve_ms_median", "solve_ms_mean", "solve_ms_p95",
                                                       "solve_ms_max"))
    if not len(medians):
        return {"cases": 0}
    over = sum(int(row.get("over_budget_steps") or 0) for row in rows)
    steps = sum(int(row.get("steps") or 0) for row in rows)
    return {"cases": len(medians), "median_of_case_medians_ms": float(np.median(medians)),
            "median_of_case_means_ms": float(np.median(means)), "max_case_p95_ms": float(p95.max()),
            "max_ms": float(maxima.max()), "steps": steps, "steps_over_dt": over}


def summarize_sweep(spec: SweepSpec, cases: list[Case], rows: list[dict]) -> dict:
    """The sweep's summary (JSON-ready)."""
    rows = current_rows(cases, rows)
    counts = Counter(row["outcome"] for row in rows)
    checks = sorted({row.get("check") for row in rows if row.get("check")})
    return {
        "sweep": spec.name, "description": spec.description, "spec": portable_path(spec.source), "base": spec.base_name,
        "solver": spec.solver, "cases": len(cases), "rows": len(rows), "missing": len(cases) - len(rows),
        "outcomes": {o: counts[o] for o in OUTCOMES},
        "pass_rate": counts["passed"] / len(rows) if rows else None,
        "check": checks,
        "axes": spec.axes, "seeds": spec.seeds, "draws": spec.draws,
        "solve_time": solve_time_stats(rows),
        "feasibility": feasibility(cases, rows),
        "geometric_classes": geometric_classes(cases, rows),
        "by_axis": {key: levels(rows, key) for key in spec.axes},
    }


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown(summary: dict) -> str:
    """The summary as Markdown: outcome counts, the feasibility map, success per axis level."""
    lines = [f"# Sweep `{summary['sweep']}`", ""]
    if summary["description"]:
        lines += [summary["description"], ""]
    rate = summary["pass_rate"]
    lines += [f"{summary['rows']} of {summary['cases']} cases have a row"
              + (f"; {summary['missing']} missing (rerun the sweep to complete it)" if summary["missing"] else "")
              + (f"; pass rate {rate:.0%}" if rate is not None else "") + f". Check: {', '.join(summary['check'])}.",
              "", "| outcome | cases |", "|---|---|"]
    lines += [f"| {o} | {n} |" for o, n in summary["outcomes"].items()]
    solve = summary["solve_time"]
    if solve.get("cases"):
        lines += ["", f"Solve time per MPC step: median of the case medians {solve['median_of_case_medians_ms']:.2f}"
                      f" ms, largest case p95 {solve['max_case_p95_ms']:.2f} ms, max {solve['max_ms']:.1f} ms; "
                      f"{solve['steps_over_dt']} of {solve['steps']} steps over the interval dt."]
    classes = summary.get("geometric_classes")
    if classes:
        lines += ["", "## Geometrically feasible and infeasible cases", "",
                  f"Feasible: every tunnel's gap at least the system's smallest vertical extent (load radius + "
                  f"shortest cable + half the rotor disc) plus {classes['margin_m'] * 100:.0f} cm. Passed through: "
                  f"passed, and between the plates of every tunnel (`through_tunnels`). In the way: passed, and "
                  f"through every tunnel the straight start-goal line crosses, beside the others allowed "
                  f"(`through_tunnels_in_the_way`).", "",
                  "| class | cases | rows | " + " | ".join(o.replace("_", " ") for o in OUTCOMES)
                  + " | passed through | pass-through rate | through those in the way | rate |",
                  "|---" * (len(OUTCOMES) + 7) + "|"]
        for name in ("feasible", "infeasible"):
            c = classes[name]
            rates = ["" if c[key] is None else f"{c[key]:.1%}"
                     for key in ("pass_through_rate", "pass_through_in_the_way_rate")]
            lines.append(f"| {name} | {c['cases']} | {c['rows']} | " + " | ".join(str(c["outcomes"][o])
                                                                                for o in OUTCOMES)
                         + f" | {c['passed_through']} | {rates[0]} | {c['passed_through_in_the_way']} | {rates[1]} |")
        by_rule = classes["feasible"]["blocked_by_passage_rule"]
        if by_rule:
            lines += ["", f"{by_rule} feasible case(s) have a gap below the planner's own blocked threshold (the "
                          f"extent plus twice the rows' `[constraints] margin`, `obstacles.decide_passages`): the "
                          f"planner blocks them before the run, by design."]
    fmap = summary["feasibility"]
    if fmap:
        lines += ["", "## Feasibility map (first tunnel)", "",
                  "Rows: gap height (m); columns: tunnel length (m). `pass` (min clearance in cm), `detour` passed "
                  "around or over the tunnel instead of between its plates, "
                  + ", ".join(f"`{LABELS[o]}` {MEANINGS[o]}" for o in OUTCOMES[1:])
                  + "; k/n passed where a cell holds several cases.", "",
                  "| gap \\ length | " + " | ".join(_fmt(v) for v in fmap["length_m"]) + " |",
                  "|---" * (len(fmap["length_m"]) + 1) + "|"]
        for gap, cells in reversed(list(zip(fmap["gap_m"], fmap["cells"], strict=True))):
            lines.append(f"| {_fmt(gap)} | " + " | ".join(_cell_text(c) for c in cells) + " |")
    for key, rows in summary["by_axis"].items():
        lines += ["", f"## Success against `{key}`", "",
                  "| value | cases | passed | rate | " + " | ".join(o.replace("_", " ") for o in OUTCOMES[1:]) + " |",
                  "|---" * (len(OUTCOMES) + 3) + "|"]
        for level in rows:
            value = (f"[{level['low']:.4g}, {level['high']:.4g})" if "low" in level else _fmt(level["value"]))
            rate_text = "" if level["rate"] is None else f"{level['rate']:.0%}"
            lines.append(f"| {value} | {level['n']} | {level['passed']} | {rate_text} | "
                         + " | ".join(str(level[o]) for o in OUTCOMES[1:]) + " |")
    return "\n".join(lines) + "\n"


def _cell_text(cell: dict) -> str:
    if cell["outcome"] is None:
        return "-" if cell["cases"] == 0 else "(missing)"
    detour = f", {cell['detours']} detour" if cell["detours"] else ""
    if cell["n"] > 1:
        return f"{LABELS[cell['outcome']]} {cell['passed']}/{cell['n']}{detour}"
    if cell["outcome"] == "passed" and cell["min_clearance_m"] is not None:
        return f"{'detour' if cell['detours'] else 'pass'} ({cell['min_clearance_m'] * 100:.1f})"
    return LABELS[cell["outcome"]]
