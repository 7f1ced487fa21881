"""Issue-4 speed targets: `pulley-verify bench` invoked repeatedly (fresh processes), medians over invocations.

    .venv/bin/python benchmarks/targets.py [--repeats 5] [--json benchmarks/results/targets.json]

Targets (fig4a, closed loop, RTI with the default QP backend): N = 24 (dt = 0.1): mean <= 3 ms, max <= 10 ms;
N = 48 (dt = 0.05): mean <= 6 ms, max <= 15 ms; the full SQP's mean at least 10x the RTI mean. Each invocation runs
RTI with every QP backend and the full SQP in one process, so the ratios within an invocation are comparable.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TARGETS = {24: {"dt": 0.1, "mean_ms": 3.0, "max_ms": 10.0}, 48: {"dt": 0.05, "mean_ms": 6.0, "max_ms": 15.0}}
FULL_SQP_RATIO = 10.0


def invoke(N: int, dt: float, directory: Path, index: int) -> dict:
    out = directory / f"bench_N{N}_{index}.json"
    subprocess.run([sys.executable, "-m", "pulley_verify", "bench", str(ROOT / "ocp" / "fig4a.toml"), "--N", str(N),
                    "--dt", str(dt), "--json", str(out), "--quiet"], check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "targets.json")
    args = parser.parse_args()
    from pulley_verify.io import write_json

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for N, target in TARGETS.items():
            reports = [invoke(N, target["dt"], Path(tmp), i) for i in range(args.repeats)]
            row = {"N": N, "dt": target["dt"], "targets": target, "invocations": args.repeats}
            for backend in reports[0]["rti_by_backend"]:
                runs = [r["rti_by_backend"][backend] for r in reports]
                row[f"rti_{backend}"] = {key: float(np.median([run[key] for run in runs])) for key in (
                    "mean_ms", "median_ms", "p99_ms", "max_ms", "first_step_ms", "linearize_ms", "assemble_ms",
                    "qp_ms", "qp_iterations_mean", "build_s", "run_wall_s")}
            row["full_sqp"] = {key: float(np.median([r["full_sqp"][key] for r in reports]))
                               for key in ("mean_ms", "median_ms", "max_ms", "sqp_iterations_mean")}
            row["full_sqp_over_rti_mean"] = float(np.median([r["full_sqp_over_rti_mean"] for r in reports]))
            default = reports[0]["default_qp_backend"]
            rti = row[f"rti_{default}"]
            row["default_qp_backend"] = default
            row["met"] = {"mean": rti["mean_ms"] <= target["mean_ms"], "max": rti["max_ms"] <= target["max_ms"],
                          "full_sqp_ratio": row["full_sqp_over_rti_mean"] >= FULL_SQP_RATIO}
            results[f"N{N}"] = row
            print(f"N = {N}, dt = {target['dt']}: medians over {args.repeats} invocations")
            for backend in reports[0]["rti_by_backend"]:
                r = row[f"rti_{backend}"]
                print(f"  rti ({backend:8s}) mean {r['mean_ms']:6.2f} median {r['median_ms']:6.2f} "
                      f"p99 {r['p99_ms']:6.2f} max {r['max_ms']:6.2f} ms "
                      f"(lin {r['linearize_ms']:.2f}, asm {r['assemble_ms']:.2f}, qp {r['qp_ms']:.2f})")
            sqp = row["full_sqp"]
            print(f"  full_sqp ({default}) mean {sqp['mean_ms']:.1f} max {sqp['max_ms']:.1f} ms; "
                  f"ratio {row['full_sqp_over_rti_mean']:.1f}x")
            print(f"  targets (default backend {default}): mean <= {target['mean_ms']} ms "
                  f"{'met' if row['met']['mean'] else 'NOT met'}; max <= {target['max_ms']} ms "
                  f"{'met' if row['met']['max'] else 'NOT met'}; full SQP >= {FULL_SQP_RATIO}x "
                  f"{'met' if row['met']['full_sqp_ratio'] else 'NOT met'}")
        results["machine"] = reports[0]["machine"]
        results["versions"] = reports[0]["versions"]
    write_json(args.json, results)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
