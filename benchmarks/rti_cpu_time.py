"""The RTI step in thread CPU time: one closed loop of a scenario, each MPC step's CPU time (ms) printed as JSON.

    PYTHONPATH=<tree> .venv/bin/python benchmarks/rti_cpu_time.py ocp/fig4a.toml [--backend clarabel]
        [--hpipm-build generic]
        [--json out.json]

Run from each of two trees with its own ``PYTHONPATH`` (it uses only what both a tree without the two-phase RTI and
one with it have), interleaved, and compare the runs pair by pair. `RtiSolver.feedback` and `prepare` (or `step`)
are timed with `time.thread_time`: a step is its feedback plus the preparation that follows it. On a shared machine
CPU time is steadier than the wall time `pulley-verify bench` reports, because waiting for a core does not count.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from pulley_verify.mpc import run_mpc
from pulley_verify.ocp.solver import SOLVERS
from pulley_verify.params import load_params
from pulley_verify.scenario import load_scenario


def timed_flight(scenario_path: str, backend: str | None = None, hpipm_build: str | None = None) -> dict:
    """Fly the scenario with the RTI solver (its QP backend and HPIPM build, or ``backend``, ``hpipm_build``);
    per-step thread CPU time statistics (ms) and QP iterations."""
    params, scenario = load_params(), load_scenario(scenario_path)
    changes = {"qp_backend": backend, "hpipm_build": hpipm_build}
    scenario = scenario.replace(solver=dataclasses.replace(
        scenario.solver, **{name: value for name, value in changes.items() if value is not None}))
    mpc = SOLVERS["rti"](params, scenario)
    per_step: list[float] = []

    def timed(name: str, starts_a_step: bool) -> None:
        method = getattr(mpc, name)

        def wrapper(*args, **kwargs):
            start = time.thread_time()
            result = method(*args, **kwargs)
            spent = time.thread_time() - start
            if starts_a_step:
                per_step.append(spent)
            elif per_step:  # a preparation belongs to the step it follows
                per_step[-1] += spent
            return result

        setattr(mpc, name, wrapper)

    if "feedback" in type(mpc).__dict__:  # the two-phase RTI
        timed("feedback", True)
        timed("prepare", False)
    else:
        timed("step", True)
    trajectory = run_mpc(params, scenario, solver_object=mpc)
    ms = np.asarray(per_step) * 1e3
    return {"scenario": scenario.name, "qp_backend": scenario.solver.qp_backend,
            # a tree older than the HPIPM builds (83b3ad4) has no such setting: it used CasADi's generic HPIPM
            "hpipm_build": getattr(scenario.solver, "hpipm_build", "generic"), "steps": int(ms.size),
            "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "qp_iterations_mean": float(np.mean(trajectory.qp_iterations))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("--backend", default=None, help="QP backend (default: the scenario's)")
    parser.add_argument("--hpipm-build", default=None, help="HPIPM build (default: the scenario's)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    report = timed_flight(args.scenario, args.backend, args.hpipm_build)
    text = json.dumps(report, indent=2)
    if args.json is not None:
        args.json.write_text(text + "\n", encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
