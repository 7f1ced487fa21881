"""The Clarabel backend on the recorded QPs of one closed loop: thread CPU time per QP, best of several replays.

Flies the scenario (default fig4a at its N = 40) with the RTI solver and ``qp_backend = "clarabel"``, records every
QP its preparation loaded (dx_0 = 0) with the dx_0 its feedback then solved for, and replays the sequence through a
fresh `ClarabelBackend` (``load`` then ``solve_loaded``, in the loop's order, so the row screening sees the same
history) ``--repeats`` times. Per QP the smallest thread CPU time over the replays is kept (the least disturbed on a
shared machine), for the load (stacking, screening, a set-up when the rows change) and the solve. Prints the mean
and p99 over the QPs, the approach (the QPs with rows in reach) and the rest, iterations and set-ups, and writes JSON.
Uses only what the backend's protocol offers, so it runs from any tree with its own ``PYTHONPATH``:

    PYTHONPATH=<tree> python benchmarks/clarabel_replay.py [--scenario ocp/fig4a.toml] [--repeats 5] [--json FILE]
        [--lookahead-nodes N] [--setting NAME=VALUE ...]

``--setting`` overrides one of Clarabel's settings by name (the backend's ``settings``), the value read as JSON when
it is JSON and kept as a string otherwise: ``--setting direct_solve_method=mkl`` (docs/qp-backends.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def recorded_loop(scenario_path: Path):
    """(QP structure, tolerance, max_iter, [(StageQp, x0)]) of one closed loop with Clarabel."""
    from pulley_verify.mpc import run_mpc
    from pulley_verify.ocp.solver import SOLVERS
    from pulley_verify.params import load_params
    from pulley_verify.scenario import load_scenario

    params, scenario = load_params(), load_scenario(scenario_path)
    scenario = scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend="clarabel"))
    mpc = SOLVERS["rti"](params, scenario)
    qp, records = mpc.qp, []
    load, solve_loaded = qp.load, qp.solve_loaded

    def recording_load(data):
        records.append([data, None])
        return load(data)

    def recording_solve(x0):
        records[-1][1] = np.array(x0, dtype=float)
        return solve_loaded(x0)

    qp.load, qp.solve_loaded = recording_load, recording_solve
    run_mpc(params, scenario, solver_object=mpc)
    return qp.structure, qp.tolerance, qp.max_iter, [(data, x0) for data, x0 in records if x0 is not None]


def replay(structure, tolerance, max_iter, qps, options: dict | None = None) -> dict:
    """One replay through a fresh backend: per-QP load and solve times (ms), iterations, rows and set-ups."""
    from pulley_verify.ocp.backends.clarabel import ClarabelBackend

    backend = ClarabelBackend(structure, tolerance=tolerance, max_iter=max_iter, **(options or {}))
    load_ms, solve_ms, iterations, rows = [], [], [], []
    for data, x0 in qps:
        start = time.thread_time()
        backend.load(data)
        loaded = time.thread_time()
        result = backend.solve_loaded(x0)
        load_ms.append((loaded - start) * 1e3)
        solve_ms.append((time.thread_time() - loaded) * 1e3)
        iterations.append(result.iterations)
        rows.append(backend.masked_rows)
    return {"load_ms": np.array(load_ms), "solve_ms": np.array(solve_ms), "iterations": np.array(iterations),
            "masked_rows": np.array(rows), "setups": backend.setups}


def clarabel_setting(text: str) -> tuple[str, object]:
    """(name, value) of ``NAME=VALUE``: the value as JSON when it parses, else the string."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise SystemExit(f"--setting must be NAME=VALUE, got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def main() -> int:
    from pulley_verify.io import write_json
    from pulley_verify.resources import data_dir

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, default=data_dir("ocp") / "fig4a.toml")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--lookahead-nodes", type=int, default=None,
                        help="the backend's look-ahead (default: its own; not passed to a tree without it)")
    parser.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                        help="a Clarabel setting for the replayed backend (repeatable)")
    args = parser.parse_args()
    settings = dict(clarabel_setting(text) for text in args.setting)
    structure, tolerance, max_iter, qps = recorded_loop(args.scenario)
    options = {} if args.lookahead_nodes is None else {"lookahead_nodes": args.lookahead_nodes}
    if settings:
        options["settings"] = settings
    runs = [replay(structure, tolerance, max_iter, qps, options) for _ in range(args.repeats)]
    load_ms = np.min([run["load_ms"] for run in runs], axis=0)
    solve_ms = np.min([run["solve_ms"] for run in runs], axis=0)
    total = load_ms + solve_ms
    approach = runs[0]["masked_rows"] < runs[0]["masked_rows"].max()  # the QPs with some row in reach
    report = {"scenario": str(args.scenario), "qps": len(qps), "repeats": args.repeats, **options,
              "mean_ms": float(total.mean()), "p99_ms": float(np.percentile(total, 99)),
              "load_mean_ms": float(load_ms.mean()), "solve_mean_ms": float(solve_ms.mean()),
              "approach_qps": int(approach.sum()), "approach_mean_ms": float(total[approach].mean()),
              "rest_mean_ms": float(total[~approach].mean()) if (~approach).any() else None,
              "iterations_mean": float(runs[0]["iterations"].mean()), "setups": int(runs[0]["setups"])}
    if args.json is not None:
        write_json(args.json, report)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
