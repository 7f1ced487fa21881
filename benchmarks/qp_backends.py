"""QP backend configurations on the recorded QPs of one closed loop: which HPIPM build, mode and partial condensing.

Flies the scenario once (default fig4a at its N = 40) with the default solver, records every QP its preparation
phase assembled, then solves all of them with each configuration, in blocks (one configuration over all QPs, then
the next, repeated), so each configuration runs with its own workspace warm in the cache as it would in a loop.
Times are CPU seconds of this thread (``time.thread_time``): on a shared machine they do not count the time the
process waits for a core. Prints a table and writes JSON.

    python benchmarks/qp_backends.py [--scenario ocp/fig4a.toml] [--repeats 4] [--json FILE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def record_qps(scenario, params):
    """The solver and the QPs (`StageQp`, dx_0 = 0) assembled in one closed loop of ``scenario``."""
    from pulley_verify.mpc import run_mpc
    from pulley_verify.ocp.solver import RtiSolver

    solver = RtiSolver(params, scenario)
    recorded = solver.record_qps()
    run_mpc(params, scenario, solver_object=solver)
    return solver, [record.data for record in recorded]


def configurations(builds: tuple[str, ...]) -> dict[str, tuple[str, dict]]:
    """name -> (backend, backend options)."""
    from pulley_verify.ocp.backends.optimized import select_library

    configs = {}
    for build in builds:
        library = select_library(build)
        for mode in ("speed", "speed_abs", "balance"):
            for blocks in (0, 10, 20):
                configs[f"hpipm {build} {mode} blocks={blocks}"] = ("hpipm", {"library": library, "mode": mode,
                                                                              "n_blocks": blocks})
    configs["clarabel"] = ("clarabel", {})
    return configs


def main() -> int:
    from pulley_verify.bench import machine
    from pulley_verify.io import write_json
    from pulley_verify.ocp.backends.optimized import library_builds, library_choice
    from pulley_verify.ocp.qp import GaussNewtonQp
    from pulley_verify.params import load_params
    from pulley_verify.resources import data_dir
    from pulley_verify.scenario import load_scenario

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, default=data_dir("ocp") / "fig4a.toml")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--json", type=Path, default=RESULTS / "qp_backends.json")
    args = parser.parse_args()
    params = load_params()
    scenario = load_scenario(args.scenario)
    solver, records = record_qps(scenario, params)
    ocp = solver.ocp
    qps = {name: GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, soft=ocp.soft_rows, backend=backend,
                               tolerance=scenario.solver.qp_tolerance, max_iter=scenario.solver.qp_max_iter,
                               backend_options=options)
           for name, (backend, options) in configurations(library_builds()).items()}
    times = {name: [] for name in qps}
    iterations = {name: [] for name in qps}
    failures = dict.fromkeys(qps, 0)
    for _ in range(args.repeats):
        for name, qp in qps.items():
            for data in records:
                start = time.thread_time()
                result = qp.solve(data)
                times[name].append(time.thread_time() - start)
                iterations[name].append(result.iterations)
                failures[name] += not result.solved
    reference = next(iter(qps))
    steps = [qps[reference].solve(data).dus for data in records]
    rows = {}
    for name, qp in qps.items():
        ms = np.array(times[name]) * 1e3
        deviation = max(float(np.abs(qp.solve(data).dus - du).max()) for data, du in zip(records, steps, strict=True))
        rows[name] = {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
                      "p99_ms": float(np.percentile(ms, 99)), "iterations_mean": float(np.mean(iterations[name])),
                      "failed_qps": failures[name], "max_du_difference_to_first": deviation}
    print(f"{scenario.name}: N = {ocp.N}, {len(records)} recorded QPs x {args.repeats}; CPU ms per QP; "
          f"{machine()['cpu']}")
    print(f"{'configuration':36s} {'mean':>7s} {'median':>7s} {'p99':>7s} {'its':>5s} {'fails':>5s} "
          f"{'|du - first|':>12s}")
    for name, row in rows.items():
        print(f"{name:36s} {row['mean_ms']:7.3f} {row['median_ms']:7.3f} {row['p99_ms']:7.3f} "
              f"{row['iterations_mean']:5.2f} {row['failed_qps']:5d} {row['max_du_difference_to_first']:12.1e}")
    print(library_choice()[1])
    write_json(args.json, {"scenario": scenario.name, "N": ocp.N, "qps": len(records), "repeats": args.repeats,
                           "timer": "thread CPU time", "configurations": rows, "machine": machine(),
                           "hpipm_builds": list(library_builds()), "date": time.strftime("%Y-%m-%d")})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
