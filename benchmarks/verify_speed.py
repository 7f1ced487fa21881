"""`verify` speed and equivalence: this tree against an older one (the commit before the fast judge), interleaved.

    PYTHONPATH=. .venv/bin/python benchmarks/verify_speed.py --base OLD_TREE [--runs DIR] [--repeats 3]
        [--cli-repeats 2] [--perturbed 100] [--window 50] [--json benchmarks/results/verify_speed.json]

``--runs`` is a folder of run directories written by `plan` (each with trajectory.npz; copied to a temporary folder
first); without it the seven paper scenarios are planned into one. ``--base`` is a source tree of the old package
(e.g. a `git worktree` of the commit before), imported through PYTHONPATH in its own processes.

- in-process: `verify_run` on every run, in one process per tree and repeat (after one warm-up call that is not
  counted), the trees' order alternating between repeats; medians over repeats per run and their ratio old / new;
- whole-process: ``python -m pulley_verify verify RUN --quiet`` per run, the two trees in turn, medians and ratio;
- equivalence: the reports of both trees on every run and on ``--perturbed`` seeded perturbed copies
  (`pulley_verify.verify.perturb`, about half of them touching a plate; each a window of ``--window`` intervals,
  50 = 3 s, around the tunnel passage, 0 for the whole run): identical passed / collision_free, samples and refined
  gaps, the first contact's and closest pair's body, tunnel and plate, and the per-body minimum clearance, first
  contact, closest and lower bound within 1e-4 m.
The JSON names runs and trees by name and commit only (no machine paths).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: m, largest difference accepted between the two trees' distances.
DISTANCE_TOLERANCE = 1e-4
BODIES = ("load", "cable", "quadrotor")
PAPER = ("fig4a", "fig4b", "fig4c", "fig4d", "fig5a", "fig5b", "fig5c")


def worker(directories: list[str], out: Path) -> None:
    """In this process: time `verify_run` on each run (one uncounted warm-up first), write each report to out."""
    from pulley_verify.verify import verify_run

    verify_run(directories[0])
    times = {}
    for directory in directories:
        start = time.perf_counter()
        report = verify_run(directory)
        times[Path(directory).name] = time.perf_counter() - start
        report = report.to_json() if hasattr(report, "to_json") else report  # typed since the run record
        (out / f"{Path(directory).name}.json").write_text(json.dumps(report), encoding="utf-8")
    print(json.dumps(times))


def run_worker(tree: Path, directories: list[Path], out: Path) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg"}
    result = subprocess.run([sys.executable, __file__, "--worker", str(out), *map(str, directories)], env=env,
                            capture_output=True, text=True, check=True, cwd=tree)
    return json.loads(result.stdout.strip().splitlines()[-1])


def whole_process(tree: Path, directory: Path, report: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg"}
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pulley_verify", "verify", str(directory), "--quiet", "--json", str(report)],
                   env=env, capture_output=True, check=False, cwd=tree)
    return time.perf_counter() - start


def compare(old: dict, new: dict) -> dict:
    """Differences of two verify reports: verdicts (must be equal) and distances (m)."""
    same = {key: old[key] == new[key] for key in ("passed", "collision_free", "samples", "refined_gaps")}
    diffs = []
    for body in BODIES:
        a, b = old["min_clearance_per_body_m"][body], new["min_clearance_per_body_m"][body]
        same[f"{body}_known"] = (a is None) == (b is None)
        if a is not None and b is not None:
            diffs.append(abs(a - b))
    for event in ("first_contact", "closest"):
        a, b = old[event], new[event]
        same[event] = (a is None) == (b is None)
        if a is not None and b is not None:
            same[event] = same[event] and all(a[k] == b[k] for k in ("body", "tunnel", "plate"))
            same[f"{event}_t"] = abs(a["t_s"] - b["t_s"]) < 1e-9
            diffs.append(abs(a["distance_m"] - b["distance_m"]))
    if old["clearance_lower_bound_m"] is not None:
        diffs.append(abs(old["clearance_lower_bound_m"] - new["clearance_lower_bound_m"]))
    worst = max(diffs, default=0.0)
    return {"equal": all(same.values()) and worst <= DISTANCE_TOLERANCE, "max_distance_difference_m": worst,
            "mismatches": [k for k, v in same.items() if not v], "collision_free": new["collision_free"]}


def equivalence(old_dir: Path, new_dir: Path, names: list[str]) -> dict:
    rows = {name: compare(json.loads((old_dir / f"{name}.json").read_text()),
                          json.loads((new_dir / f"{name}.json").read_text())) for name in names}
    return {"runs": len(rows), "all_equal": all(r["equal"] for r in rows.values()),
            "colliding": sum(not r["collision_free"] for r in rows.values()),
            "max_distance_difference_m": max(r["max_distance_difference_m"] for r in rows.values()),
            "not_equal": {k: r for k, r in rows.items() if not r["equal"]}}


def commit_of(tree: Path) -> str:
    result = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            check=False)
    return result.stdout.strip() or "unknown"


def prepare_runs(source: Path | None, folder: Path) -> list[Path]:
    folder.mkdir(parents=True)
    if source is None:
        from pulley_verify.mpc import plan
        from pulley_verify.params import load_params
        from pulley_verify.resources import data_dir
        from pulley_verify.scenario import load_scenario

        for name in PAPER:
            plan(load_scenario(data_dir("ocp") / f"{name}.toml"), folder / name, load_params())
    else:
        for run in sorted(source.iterdir()):
            if (run / "trajectory.npz").is_file():
                shutil.copytree(run, folder / run.name, ignore=shutil.ignore_patterns("verify.json"))
    return sorted(p for p in folder.iterdir() if p.is_dir())


def perturbed_copies(runs: list[Path], count: int, folder: Path, window: int, seed: int = 14) -> list[Path]:
    from pulley_verify.run_record import load_run
    from pulley_verify.verify.perturb import perturbed_run, random_perturbation

    rng = np.random.default_rng(seed)
    loaded = [load_run(run) for run in runs]
    out = []
    for k in range(count):
        run = loaded[k % len(loaded)]
        tunnels = run.scenario.tunnels
        pivot = ((np.mean(tunnels[0].x), np.mean(tunnels[0].y), np.mean(tunnels[0].z)) if tunnels
                 else run.trajectory.x[:, :3].mean(axis=0))
        intervals = None
        if window and tunnels and len(run.trajectory.u) > window:
            load_x = run.trajectory.x[:, 0]
            inside = np.flatnonzero((load_x > tunnels[0].x[0]) & (load_x < tunnels[0].x[1]))
            middle = int(inside.mean()) if len(inside) else len(run.trajectory.u) // 2
            first = int(np.clip(middle - window // 2, 0, len(run.trajectory.u) - window))
            intervals = (first, first + window)
        out.append(perturbed_run(run, random_perturbation(rng, pivot), folder / f"perturbed_{k:03d}", intervals))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", type=Path, help="source tree of the old package (required)")
    parser.add_argument("--runs", type=Path, help="folder of run directories (default: plan the paper's seven)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cli-repeats", type=int, default=2)
    parser.add_argument("--perturbed", type=int, default=100)
    parser.add_argument("--window", type=int, default=50, help="intervals of each perturbed copy (0: whole run)")
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "verify_speed.json")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args, rest = parser.parse_known_args()
    if args.worker is not None:
        worker(rest, args.worker)
        return 0
    if args.base is None:
        parser.error("--base OLD_TREE is required")
    trees = {"new": ROOT, "old": args.base.resolve()}
    with tempfile.TemporaryDirectory(prefix="verify-speed-") as tmp:
        tmp = Path(tmp)
        runs = prepare_runs(args.runs, tmp / "runs")
        names = [r.name for r in runs]
        in_process = {key: {name: [] for name in names} for key in trees}
        for rep in range(args.repeats):
            for key in (("new", "old") if rep % 2 == 0 else ("old", "new")):
                for name, seconds in run_worker(trees[key], runs, tmp / "reports" / key).items():
                    in_process[key][name].append(seconds)
            print(f"in-process repeat {rep + 1}/{args.repeats} done", flush=True)
        whole = {key: {name: [] for name in names} for key in trees}
        for rep in range(args.cli_repeats):
            for run in runs:
                for key in (("new", "old") if rep % 2 == 0 else ("old", "new")):
                    whole[key][run.name].append(whole_process(trees[key], run, tmp / f"{key}-cli.json"))
            print(f"whole-process repeat {rep + 1}/{args.cli_repeats} done", flush=True)
        committed = equivalence(tmp / "reports" / "old", tmp / "reports" / "new", names)
        perturbed = perturbed_copies(runs, args.perturbed, tmp / "perturbed", args.window)
        for key in trees:
            run_worker(trees[key], perturbed, tmp / "perturbed-reports" / key)
        perturbed_eq = equivalence(tmp / "perturbed-reports" / "old", tmp / "perturbed-reports" / "new",
                                   [p.name for p in perturbed])
        queries = {name: json.loads((tmp / "reports" / "new" / f"{name}.json").read_text()).get("drake_queries")
                   for name in names}  # None where verify.json does not record it
    rows = {}
    for name in names:
        row = {f"{kind}_{key}_s": float(np.median(data[key][name])) for kind, data in
               (("in_process", in_process), ("whole_process", whole)) for key in trees}
        row["in_process_ratio"] = row["in_process_old_s"] / row["in_process_new_s"]
        row["whole_process_ratio"] = row["whole_process_old_s"] / row["whole_process_new_s"]
        row["drake_queries"] = queries[name]
        rows[name] = row
    summary = {kind: {"old_s": sum(r[f"{kind}_old_s"] for r in rows.values()),
                      "new_s": sum(r[f"{kind}_new_s"] for r in rows.values()),
                      "median_ratio": float(np.median([r[f"{kind}_ratio"] for r in rows.values()]))}
               for kind in ("in_process", "whole_process")}
    for value in summary.values():
        value["ratio_of_totals"] = value["old_s"] / value["new_s"]
    result = {"command": "benchmarks/verify_speed.py", "old_commit": commit_of(trees["old"]),
              "new_commit": commit_of(ROOT), "repeats": args.repeats, "cli_repeats": args.cli_repeats,
              "perturbed_window_intervals": args.window, "runs": rows, "summary": summary,
              "equivalence_runs": committed, "equivalence_perturbed": perturbed_eq,
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "platform": platform.platform(), "load_average": os.getloadavg()[0]}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"{'run':<18}{'old s':>8}{'new s':>8}{'ratio':>7}{'old CLI s':>11}{'new CLI s':>11}{'ratio':>7}")
    for name, r in rows.items():
        print(f"{name:<18}{r['in_process_old_s']:8.2f}{r['in_process_new_s']:8.2f}{r['in_process_ratio']:7.1f}"
              f"{r['whole_process_old_s']:11.2f}{r['whole_process_new_s']:11.2f}{r['whole_process_ratio']:7.1f}")
    for kind, value in summary.items():
        print(f"{kind}: {value['old_s']:.2f} s -> {value['new_s']:.2f} s, ratio of totals "
              f"{value['ratio_of_totals']:.1f}, median ratio {value['median_ratio']:.1f}")
    for label, eq in (("runs", committed), ("perturbed", perturbed_eq)):
        print(f"equivalence on {eq['runs']} {label} ({eq['colliding']} colliding): "
              f"{'all equal' if eq['all_equal'] else 'NOT EQUAL: ' + ', '.join(eq['not_equal'])}, "
              f"largest distance difference {eq['max_distance_difference_m']:.1e} m")
    print(f"wrote {args.json.relative_to(ROOT) if args.json.is_relative_to(ROOT) else args.json}")
    return 0 if committed["all_equal"] and perturbed_eq["all_equal"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
