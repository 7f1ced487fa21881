"""Sweep throughput: closed-loop runs per minute on a local Dask cluster of 1 and of 2 worker processes.

    .venv/bin/python benchmarks/sweep_throughput.py [--spec smoke] [--checks verify,analytic] [--workers 1,2]
                                                     [--repeats 1] [--cases N]
                                                     [--json benchmarks/results/sweep_throughput.json]
                                                     [--before EARLIER.json]

Each measurement is a fresh sweep of the spec's cases into an empty folder (`pulley_verify.sweep.runner.run_sweep`,
in this process): ``runs_per_minute`` counts from the first submission to the last row written; ``wall_s``
includes starting the local cluster and its workers importing the package. ``--cases N`` measures the first N
cases only (e.g. of the 200-case campaign, to estimate its wall time from the CPU seconds per case). One case first
warms the codegen cache (not counted). The machine is shared: the load average before and after each measurement
is recorded, and the CPU seconds per case (this process and its workers), which bound the throughput on free cores:
60 / cpu_s_per_case runs per minute per core.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def measure(spec, cases, workers: int, folder: Path) -> dict:
    from pulley_verify.sweep.runner import run_sweep

    load_before = os.getloadavg()[0]
    cpu_before = _cpu_seconds()
    start = time.perf_counter()
    run = run_sweep(spec, folder, workers=workers, progress=False, keep_runs="none", cases=cases)
    wall = time.perf_counter() - start
    cpu = _cpu_seconds() - cpu_before  # this process and its (ended) worker processes
    if not run.complete:
        raise RuntimeError(f"sweep incomplete: {run.to_dict()}")
    return {"workers": workers, "cases": run.ran, "sweep_s": run.wall_s, "wall_s": wall,
            "runs_per_minute": run.runs_per_minute, "runs_per_minute_with_startup": 60.0 * run.ran / wall,
            "cpu_s": cpu, "cpu_s_per_case": cpu / run.ran, "outcomes": run.outcomes, "load_before": load_before,
            "load_after": os.getloadavg()[0]}


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have ended."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _commit() -> str:
    """Short commit of the package measured (the tree PYTHONPATH points at, else this repository)."""
    import pulley_verify

    tree = Path(pulley_verify.__file__).resolve().parent.parent
    result = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False)
    return result.stdout.strip() or "unknown"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", default="smoke", help="sweep file or packaged name (default smoke)")
    parser.add_argument("--checks", default="verify,analytic", help="checks to measure (default verify,analytic)")
    parser.add_argument("--workers", default="1,2", help="local worker counts (default 1,2)")
    parser.add_argument("--repeats", type=int, default=1, help="measurements per setting (median reported)")
    parser.add_argument("--cases", type=int, help="measure only the first N cases of the spec (default: all)")
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "sweep_throughput.json")
    parser.add_argument("--before", type=Path, help="an earlier result of this script (e.g. with PYTHONPATH on the "
                        "commit before a change): its rates are kept in the report with the gain over them")
    args = parser.parse_args()
    from pulley_verify.io import write_json
    from pulley_verify.resources import portable_path
    from pulley_verify.sweep.runner import run_sweep
    from pulley_verify.sweep.spec import load_sweep, resolve_spec_path

    base = load_sweep(resolve_spec_path(args.spec))
    worker_counts = [int(w) for w in args.workers.split(",")]
    results = []
    with tempfile.TemporaryDirectory(prefix="sweep-throughput-") as tmp:
        first = base.cases()[:1]
        run_sweep(base, Path(tmp) / "warm-up", workers=1, progress=False, keep_runs="none", cases=first)
        for check in args.checks.split(","):
            spec = dataclasses.replace(base, check=check)
            cases = spec.cases()[:args.cases]
            for workers in worker_counts:
                runs = [measure(spec, cases, workers, Path(tmp) / f"{check}-{workers}-{i}")
                        for i in range(args.repeats)]
                row = {"check": check, "workers": workers, "cases": len(cases), "repeats": args.repeats,
                       **{key: float(np.median([r[key] for r in runs])) for key in (
                           "runs_per_minute", "runs_per_minute_with_startup", "sweep_s", "wall_s",
                           "cpu_s_per_case")},
                       "runs": runs}
                results.append(row)
                print(f"{spec.name}, check {check}, {workers} worker(s): {row['runs_per_minute']:.1f} runs/min "
                      f"({row['runs_per_minute_with_startup']:.1f} with cluster start-up; {len(cases)} cases in "
                      f"{row['sweep_s']:.1f} s, {row['wall_s']:.1f} s wall; {row['cpu_s_per_case']:.1f} CPU s per "
                      f"case), load {runs[0]['load_before']:.1f}",
                      flush=True)
    by_check = {}
    for row in results:
        by_check.setdefault(row["check"], {})[row["workers"]] = row["runs_per_minute"]
    speedup = {check: (rates[2] / rates[1] if 1 in rates and 2 in rates else None) for check, rates in by_check.items()}
    report = {"spec": portable_path(base.source), "commit": _commit(), "cases_measured": args.cases,
              "results": results,
              "speedup_2_over_1": speedup,
              "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.platform(),
                          "processor": platform.processor() or platform.machine()}}
    if args.before is not None:
        before = json.loads(args.before.read_text(encoding="utf-8"))
        rates = {(r["check"], r["workers"]): r["runs_per_minute"] for r in before["results"]}
        report["before"] = {"commit": before.get("commit"), "runs_per_minute": {
            f"{check}/{workers}": rate for (check, workers), rate in rates.items()}}
        report["gain_over_before"] = {f"{r['check']}/{r['workers']}": r["runs_per_minute"] / rates[r["check"],
                                                                                                    r["workers"]]
                                      for r in results if (r["check"], r["workers"]) in rates}
        print("runs per minute over before: " + ", ".join(f"{k} {v:.2f}x"
                                                          for k, v in report["gain_over_before"].items()))
    write_json(args.json, report)
    print("2 workers / 1 worker: " + ", ".join(f"{c} {s:.2f}x" for c, s in speedup.items() if s) + f"; wrote "
          f"{args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
