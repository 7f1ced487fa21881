"""RESULTS.md: every measured figure of a report, as Markdown, rendered from report.json's data.

The README and the pages under docs/ quote no measured number; they link here. `pulley-verify report` writes this
file next to report.json, and a test renders the committed report.json and compares it with the committed
RESULTS.md byte for byte, so the two cannot drift.
"""

from __future__ import annotations

import json
from pathlib import Path

from pulley_verify.io import write_text

#: Written next to report.json.
RESULTS_FILE = "RESULTS.md"
DEGREES_PER_RADIAN = 57.29577951308232
DASH = "–"


def _fixed(value, digits: int, scale: float = 1.0) -> str:
    """``value * scale`` with ``digits`` decimals, or a dash for a missing value."""
    return DASH if value is None else f"{value * scale:.{digits}f}"


def _sci(value) -> str:
    return DASH if value is None else f"{value:.1e}"


def _yes(flag) -> str:
    return DASH if flag is None else ("yes" if flag else "**no**")


def _table(headers: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(cell).replace("|", "\\|") for cell in row) + " |" for row in rows]
    return lines


def _scenario_section(scenarios: dict) -> list[str]:
    rows = []
    for name, entry in scenarios.items():
        s = entry["summary"]
        per_body = s.get("min_clearance_per_body_m") or {}
        length_low, length_high = s["cable_length_range_m"]
        solve = s["solve_time_ms"]
        rows.append([f"[{name}]({entry['figure']})", _yes(s["reached"]), _fixed(s["final_error_m"], 3),
                     _yes(s["collision_free"]), _fixed(s["min_clearance_m"], 2, 100),
                     " / ".join(_fixed(per_body.get(body), 2, 100) for body in ("load", "cable", "quadrotor")),
                     f"{length_low:.2f}-{length_high:.2f}", _fixed(s["max_tilt_rad"], 1, DEGREES_PER_RADIAN),
                     f"{solve['mean']:.2f} / {solve['median']:.2f} / {solve['max']:.2f}", str(s["faults"])])
    return ["## Paper scenarios (closed loop, closed-form plant)", "",
            "Clearances from exact geometry at every 1 ms plant sample (`plan`'s summary.json); each name links to "
            "the run's figure.", "",
            *_table(["scenario", "reached", "final error (m)", "collision-free", "min clearance (cm)",
                     "load / cable / rotor disc (cm)", "L range (m)", "max tilt (deg)",
                     "solve mean / median / max (ms)", "faults"], rows), ""]


def _verification_section(scenarios: dict) -> list[str]:
    plants = sorted({model for entry in scenarios.values() for model in entry.get("plants", {})})
    headers = ["scenario", "verify", "min clearance Drake / analytic (cm)", "max step defect", "min tension (N)"]
    for model in plants:
        headers += [f"{model}: max \\|x_L diff\\| (m)", f"{model}: reached (final error m)",
                    f"{model}: collision-free (cm), min tension (N)"]
    rows = []
    for name, entry in scenarios.items():
        v = entry["verify"]
        row = [name, "pass" if v["passed"] else "**FAIL** (" + ", ".join(v["failures"]) + ")",
               f"{_fixed(v['min_clearance_m'], 2, 100)} / {_fixed(v['min_clearance_analytic_m'], 2, 100)}",
               _sci(v["max_step_defect"]), _fixed(v["min_tension_N"], 2)]
        for model in plants:
            plant = entry.get("plants", {}).get(model)
            if plant is None:
                row += [DASH, DASH, DASH]
                continue
            pv = plant["verify"]
            row += [f"{plant['divergence_from_closed_form']['max_load_position_m']:.2g}",
                    f"{_yes(plant['reached'])} ({plant['final_error_m']:.2f})",
                    f"{_yes(pv['collision_free'])} ({_fixed(pv['min_clearance_m'], 2, 100)}), "
                    f"{_fixed(pv['min_tension_N'], 2)}"]
        rows.append(row)
    return ["## Verification in Drake", "",
            "`verify` of each run: Drake SceneGraph distances at every recorded state and 5 samples between (refined "
            "to 1 ms where close), each step replayed on Drake's plant, tension at every 1 ms sample. `drake`: the "
            "same closed loop on Drake's continuous plant of the paper's model; `drake-hifi`: on a discrete plant "
            "with the pulley a rotating body, where the MPC's M = tau e_p is a real mismatch (its step defects fail "
            "`verify` by design).", "",
            *_table(headers, rows), ""]


def _mismatch_section(rows: list[dict]) -> list[str]:
    table = []
    for row in rows:
        head = [row["scenario"], row["label"], "on" if row["estimator"] else "off"]
        if "error" in row:
            table.append([*head, f"**raised**: {row['error']}", DASH, DASH, DASH, DASH])
            continue
        v = row["verify"]
        estimate = (f"{row['estimated_load_mass_factor']:.3f} / {row['estimated_pulley_inertia_factor']:.3f}"
                    if row["estimator"] else DASH)
        table.append([*head, f"{_yes(row['reached'])} ({row['final_error_m']:.3f})",
                      "pass" if v["passed"] else "**FAIL** (" + ", ".join(v["failures"]) + ")",
                      _fixed(v["min_clearance_m"], 2, 100), _fixed(v["min_tension_N"], 2), estimate])
    return ["## Mismatched plants, with and without the estimator", "",
            "Each scenario on the hifi plant (the MPC with the paper's model, and with the exact model) and on "
            "Drake's plant with the load 0.6x and 1.4x the model's, the offset-free MPC's estimator on and off; each "
            "run judged by `verify` on the plant that flew.", "",
            *_table(["scenario", "plant", "estimator", "reached (final error m)", "verify", "min clearance (cm)",
                     "min tension (N)", "estimated load mass / pulley inertia factor"], table), ""]


def _run_row(label: str, run: dict, paper: dict | None) -> list[str]:
    outcome = ("reached" if run["reached"] else "goal not reached") + (
        ", collision-free" if run["collision_free"] else ", **collision**")
    return [label, DASH if paper is None else f"{paper['mean_ms']:g} / {paper['max_ms']:g}",
            f"{run['mean_ms']:.2f} / {run['median_ms']:.2f} / {run['p99_ms']:.2f} / {run['max_ms']:.2f}",
            f"{run['first_step_ms']:.2f}",
            f"{run['linearize_ms']:.2f} / {run['assemble_ms']:.2f} / {run['qp_ms']:.2f}",
            f"{run['qp_iterations_mean']:.1f}", f"{run['sqp_iterations_mean']:.1f}", outcome]


def _bench_section(bench: dict) -> list[str]:
    paper = bench["paper_table_3"]
    default = bench["default_qp_backend"]
    rows = [_run_row(f"RTI, {default} (default)", bench["rti"], paper["rti"])]
    rows += [_run_row(f"RTI, {backend}", run, None)
             for backend, run in bench["rti_by_backend"].items() if backend != default]
    lines = ["## Table 3: computation time per MPC step", "",
             f"`pulley-verify bench` on {bench['scenario']}, N = {bench['N']}, dt = {bench['dt']} s, one closed "
             f"loop of {bench['duration_s']:g} s per solver. Paper: MATMPC, compiled C, qpOASES, Intel i7-1165G7 "
             "(its horizon is not stated).", ""]
    sqp = bench.get("full_sqp")
    if sqp:
        rows.append(_run_row(f"full SQP (\"without RTI\"), {sqp['qp_backend']}", sqp, paper["full_sqp"]))
    lines += _table(["solver", "paper mean / max (ms)", "mean / median / p99 / max (ms)", "first step (ms)",
                     "linearize / assemble / QP (ms)", "QP iterations", "SQP iterations", "closed loop"], rows)
    if sqp:
        lines += ["", f"Full SQP mean / RTI mean: {bench['full_sqp_over_rti_mean']:.1f}x (paper: "
                      f"{paper['full_sqp']['mean_ms'] / paper['rti']['mean_ms']:.1f}x)."]
    return [*lines, ""]


def _consistency_section(mc: dict) -> list[str]:
    pairs = [key for key in mc if "_vs_" in key]
    rows = [[pair.replace("_vs_", " vs "), _sci(mc[pair]["overall"]["max_abs_err"]),
             _sci(mc[pair]["overall"]["max_rel_err"])] for pair in pairs]
    lines = ["## Model consistency (`check-model`)", "",
             f"{mc['n']} seeded random states (seed {mc['seed']}); largest relative error {_sci(mc['max_rel_err'])}.",
             "", *_table(["pair", "max abs error", "max rel error"], rows), ""]
    timing = mc.get("seconds_per_eval") or {}
    if timing:
        lines += ["Time per evaluation of xdot: "
                  + ", ".join(f"{name} {seconds * 1e6:.0f} us" for name, seconds in timing.items()) + ".", ""]
    dropped = mc.get("dropped_rotor_terms") or {}
    if dropped:
        rows = [[name, f"{term['median_Nm']:.1e}", f"{term['max_Nm']:.1e}", f"{term['median_ratio'] * 100:.2f} %"]
                for name, term in dropped.items()]
        lines += ["Rotor terms the paper's model leaves out (docs/modelling.md in the repository), at the same states:",
                  "", *_table(["term", "median (N m)", "max (N m)", "median ratio"], rows), "",
                  "Median ratio: to |I_Q Omega'| for the two terms of the attitude equation (5), to the hover pulley "
                  "torque m_L g r for the pulley row of (6).", ""]
    return lines


def _sweeps_section(sweeps: list[dict]) -> list[str]:
    lines = ["## Sweeps", "", "Written by `pulley-verify sweep ocp/sweeps/NAME.toml --out reports/sweeps/NAME`; each "
             "summary holds its own tables.", ""]
    lines += [f"- `{sweep['name']}`: [summary]({sweep['summary']}), [results table]({sweep['table']})"
              for sweep in sweeps]
    return [*lines, ""]


def render_results(data: dict) -> str:
    """RESULTS.md from report.json's data (a dict as read back from the JSON file)."""
    m, v = data["machine"], data["versions"]
    lines = ["# Measured results", "",
             "Written by `pulley-verify report` from `report.json` in this folder; do not edit by hand, run the "
             "command again. The other pages quote no measured number: they link here.", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}, Python {m['python']}. "
             + ", ".join(f"{name} {version}" for name, version in v.items())
             + f". Built in {data.get('elapsed_s', 0):.0f} s"
             + ("; **interrupted**: only the scenarios below were run" if data.get("interrupted") else "") + ".", ""]
    if data["scenarios"]:
        lines += _scenario_section(data["scenarios"]) + _verification_section(data["scenarios"])
    if data.get("mismatch"):
        lines += _mismatch_section(data["mismatch"])
    if "bench" in data:
        lines += _bench_section(data["bench"])
    if "model_consistency" in data:
        lines += _consistency_section(data["model_consistency"])
    if data.get("sweeps"):
        lines += _sweeps_section(data["sweeps"])
    return "\n".join(lines).rstrip("\n") + "\n"


def write_results(out: str | Path) -> Path:
    """Render ``out/report.json`` (as read back from the file) into ``out/RESULTS.md``, atomically."""
    out = Path(out)
    return write_text(out / RESULTS_FILE, render_results(json.loads((out / "report.json").read_text(encoding="utf-8"))))
