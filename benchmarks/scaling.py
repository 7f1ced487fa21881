"""Per-step RTI time against the horizon length N, for each QP backend (closed loop on fig4a).

    .venv/bin/python benchmarks/scaling.py [--N 12 24 48 96] [--horizon 2.4] [--out benchmarks/results]

The horizon's duration is held (dt = horizon / N), so only the QP's size changes. Writes scaling.json, scaling.md
(a table) and scaling.png (log-log time against N with a line of slope 1: a structure-exploiting path follows it).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--N", type=int, nargs="+", default=[12, 24, 48, 96])
    parser.add_argument("--horizon", type=float, default=2.4, help="s, N * dt")
    parser.add_argument("--duration", type=float, default=10.0, help="s of closed loop per run")
    parser.add_argument("--scenario", type=Path, default=ROOT / "ocp" / "fig4a.toml")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    from pulley_verify.bench import machine, timed_run, versions
    from pulley_verify.io import write_json, write_text
    from pulley_verify.names import QP_BACKENDS
    from pulley_verify.params import load_params
    from pulley_verify.scenario import load_scenario

    params, base = load_params(), load_scenario(args.scenario)
    rows = []
    cases = [(N, backend) for N in args.N for backend in QP_BACKENDS]
    for N, backend in tqdm(cases, desc="scaling", unit="run"):
        dt = round(args.horizon / N, 6)
        scenario = base.with_horizon(N, dt).replace(duration=args.duration)
        scenario = scenario.replace(solver=replace(scenario.solver, qp_backend=backend))
        r = timed_run(params, scenario, "rti")
        rows.append({"N": N, "dt": dt, "backend": backend, **{k: r[k] for k in (
            "mean_ms", "median_ms", "p99_ms", "max_ms", "linearize_ms", "assemble_ms", "qp_ms", "qp_iterations_mean",
            "build_s", "reached", "collision_free")}})
    write_json(args.out / "scaling.json", {"rows": rows, "horizon_s": args.horizon, "scenario": base.name,
                                           "machine": machine(), "versions": versions()})
    lines = [f"RTI per-step time against N ({base.name}, horizon {args.horizon} s, {machine()['cpu']}, "
             f"{machine()['cores']} cores)", "",
             "| N | dt (s) | backend | mean (ms) | median | p99 | max | linearize | assemble | QP | QP its | outcome |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        outcome = ("reached" if r["reached"] else "not reached") + ("" if r["collision_free"] else ", collision")
        lines.append(f"| {r['N']} | {r['dt']:g} | {r['backend']} | {r['mean_ms']:.2f} | {r['median_ms']:.2f} | "
                     f"{r['p99_ms']:.2f} | {r['max_ms']:.2f} | {r['linearize_ms']:.2f} | {r['assemble_ms']:.2f} | "
                     f"{r['qp_ms']:.2f} | {r['qp_iterations_mean']:.1f} | {outcome} |")
    write_text(args.out / "scaling.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for backend in QP_BACKENDS:
        sel = [r for r in rows if r["backend"] == backend]
        ax.loglog([r["N"] for r in sel], [r["mean_ms"] for r in sel], "o-", label=f"{backend}: mean")
        ax.loglog([r["N"] for r in sel], [r["max_ms"] for r in sel], "x:", label=f"{backend}: max")
    n0 = min(args.N)
    first = min(r["mean_ms"] for r in rows if r["N"] == n0)
    ax.loglog(args.N, [first * n / n0 for n in args.N], "k--", lw=0.8, label="slope 1 (linear in N)")
    ax.set_xlabel("horizon intervals N")
    ax.set_ylabel("RTI time per MPC step (ms)")
    ax.set_title(f"RTI step vs N, {base.name}, horizon {args.horizon} s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = args.out / "scaling.png"
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(png)
    print(f"wrote {args.out / 'scaling.json'}, scaling.md, scaling.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
