"""Before and after: the paper's seven runs of two trees, scenario by scenario.

    .venv/bin/python benchmarks/compare_runs.py BASE_DIR NEW_DIR [--tolerance 1e-9] [--json PATH]

BASE_DIR and NEW_DIR hold one run directory per paper scenario (``BASE_DIR/fig4a/``, ...), as ``pulley-verify plan``
and ``pulley-verify verify`` write them. A scenario missing from NEW_DIR is planned and verified there with this
tree (so ``NEW_DIR`` may start empty); BASE_DIR is only read, and may have been written by an older version (a run
directory of schema 1 loads). Per scenario it prints the outcome (reached, collision-free, verify passed) and the
minimum clearances (analytic, from summary.json; Drake, from verify.json) before and after, and the largest
|difference| of the recorded states (x and the fine plant samples x_fine). Exit 0 when every outcome is the same and
every difference is within the tolerance, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pulley_verify.io import write_json
from pulley_verify.mpc import plan
from pulley_verify.params import load_params
from pulley_verify.run_record import (
    Run,
    VerificationReport,
    load_run,
    read_verification,
    verification_path,
    write_verification,
)
from pulley_verify.scenario import load_scenario, paper_scenarios
from pulley_verify.verify.run import verify_run


def _run_and_verification(directory: Path, scenario_file: Path | None) -> tuple[Run, VerificationReport]:
    """The run in ``directory`` and its verification; planned and verified first when ``scenario_file`` is given and
    the directory holds no run yet."""
    if scenario_file is not None and not directory.is_dir():
        params = load_params()
        plan(load_scenario(scenario_file), directory, params)
        write_verification(verification_path(directory), verify_run(directory, params=params))
    return load_run(directory), read_verification(directory)


def _largest_difference(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return float("inf")
    return float(np.max(np.abs(a - b))) if a.size else 0.0


def _gap(a: float | None, b: float | None) -> float:
    if a is None or b is None:
        return 0.0 if a is b else float("inf")
    return abs(a - b)


def compare(base: Path, new: Path) -> list[dict]:
    rows = []
    for scenario_file in paper_scenarios():
        name = scenario_file.stem
        before, before_check = _run_and_verification(base / name, None)
        after, after_check = _run_and_verification(new / name, scenario_file)
        outcome = {side: (run.summary.reached, run.summary.collision_free, check.passed)
                   for side, run, check in (("before", before, before_check), ("after", after, after_check))}
        clearance = {side: (run.summary.min_clearance_m, check.collisions.min_clearance_m)
                     for side, run, check in (("before", before, before_check), ("after", after, after_check))}
        rows.append({
            "scenario": name, "schema_before": before.schema, "schema_after": after.schema,
            "outcome_before": outcome["before"], "outcome_after": outcome["after"],
            "min_clearance_before_m": clearance["before"], "min_clearance_after_m": clearance["after"],
            "clearance_difference_m": max(_gap(a, b) for a, b in zip(clearance["before"], clearance["after"],
                                                                        strict=True)),
            "max_x_difference": _largest_difference(before.trajectory.x, after.trajectory.x),
            "max_x_fine_difference": _largest_difference(before.trajectory.x_fine, after.trajectory.x_fine),
        })
    return rows


def _yes(flags: tuple[bool, bool, bool]) -> str:
    return "/".join("y" if flag else "N" for flag in flags)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="run directories of the tree before (read only)")
    parser.add_argument("new", type=Path, help="run directories of this tree (missing ones are planned here)")
    parser.add_argument("--tolerance", type=float, default=1e-9,
                        help="largest clearance or state difference accepted (default 1e-9)")
    parser.add_argument("--json", type=Path, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    rows = compare(args.base, args.new)
    print("outcome = reached/collision-free/verify passed; clearances analytic / Drake (cm)")
    print(f"{'scenario':9s} {'schema':>6s} {'outcome':>9s} {'':>9s} {'clearance before':>18s} "
          f"{'clearance after':>18s} {'|d clear| m':>12s} {'max|dx|':>9s} {'max|dx_fine|':>12s}")
    failed = []
    for row in rows:
        cb, ca = row["min_clearance_before_m"], row["min_clearance_after_m"]
        print(f"{row['scenario']:9s} {row['schema_before']}->{row['schema_after']:<3d} "
              f"{_yes(row['outcome_before']):>9s} {_yes(row['outcome_after']):>9s} "
              f"{cb[0] * 100:8.4f} / {cb[1] * 100:7.4f} {ca[0] * 100:8.4f} / {ca[1] * 100:7.4f} "
              f"{row['clearance_difference_m']:12.1e} {row['max_x_difference']:9.1e} "
              f"{row['max_x_fine_difference']:12.1e}")
        if (row["outcome_before"] != row["outcome_after"] or row["clearance_difference_m"] > args.tolerance
                or max(row["max_x_difference"], row["max_x_fine_difference"]) > args.tolerance):
            failed.append(row["scenario"])
    print(f"{len(rows) - len(failed)} of {len(rows)} scenarios the same to {args.tolerance:g}"
          + (f"; differ: {', '.join(failed)}" if failed else ""))
    if args.json:
        write_json(args.json, {"tolerance": args.tolerance, "rows": rows})
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
