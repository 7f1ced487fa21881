"""Command line: ``pulley-verify COMMAND ...`` (also ``python -m pulley_verify``).

Exit status: 0 success, 1 a check failed, 2 bad input (one line naming the file, key and value; no traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from pulley_verify.errors import ConfigError


def _cmd_check_model(args: argparse.Namespace) -> int:
    from pulley_verify.consistency import MODEL_TOLERANCE, PAIRS, check_model
    from pulley_verify.io import write_json
    from pulley_verify.params import load_params
    from pulley_verify.state import STATE_BLOCKS

    if args.n < 1:
        raise ConfigError("must be >= 1", key="--n", value=args.n)
    params = load_params(args.params)
    report = check_model(params, n=args.n, seed=args.seed, dynamics=args.model)
    blocks = [*STATE_BLOCKS, "overall"]
    print(f"model consistency of the {args.model} model at {report.n} random states and disturbances "
          f"(seed {report.seed}), parameters {params.source}")
    print("max abs / rel error of xdot per block")
    print(f"{'pair':28s}" + "".join(f"{b:>18s}" for b in blocks))
    for first, second in PAIRS:
        row = report.errors[f"{first}_vs_{second}"]
        print(f"{first + ' vs ' + second:28s}" + "".join(
            f"{row[b]['max_abs_err']:9.1e}/{row[b]['max_rel_err']:8.1e}" for b in blocks))
    print("time per xdot evaluation: " + ", ".join(
        f"{name} {seconds * 1e6:.1f} us" for name, seconds in report.seconds_per_eval.items()))
    print("rotor terms the paper drops (median / max, N m; median ratio):")
    for name, size in report.rotor_terms.items():
        print(f"  {name:22s} {size['median_Nm']:.2e} / {size['max_Nm']:.2e}  ({size['median_ratio']:.1e})")
    worst = report.max_rel_err()
    passed = worst < MODEL_TOLERANCE
    print(f"largest relative error {worst:.2e}: {'PASS' if passed else 'FAIL'} (tolerance {MODEL_TOLERANCE:g})")
    extra = {}
    if args.model == "exact":
        from pulley_verify.consistency import hifi_agreement

        agreement = hifi_agreement(params, progress=not args.quiet)
        extra["hifi_agreement"] = agreement.to_dict()
        print(f"drake-hifi plant (SAP, {agreement.step:g} s) over {agreement.intervals} intervals of "
              f"{agreement.dt:g} s, open loop: largest |difference| per block after one interval")
        print(f"{'':28s}" + "".join(f"{b:>10s}" for b in STATE_BLOCKS))
        for label, row in (("hifi step vs half step", agreement.discretization),
                           ("hifi vs exact model", agreement.exact), ("hifi vs paper model", agreement.paper)):
            print(f"{label:28s}" + "".join(f"{row[b]:10.1e}" for b in STATE_BLOCKS))
    if args.json:
        write_json(args.json, {**report.to_dict(), **extra, "tolerance": MODEL_TOLERANCE, "passed": passed,
                               "params": params.to_dict()})
    return 0 if passed else 1


def _collision_word(summary) -> str:
    """'collision-free', 'COLLISION', or, where the sampled clearance is positive but the certified bound of the
    verifier's rotor-disc cover is not, 'NOT certified collision-free' with that bound."""
    if summary.min_clearance_m <= 0:
        return "COLLISION"
    bound = summary.quadrotor_cover_clearance_bound_m
    if summary.collision_free or bound is None:
        return "collision-free"
    return (f"NOT certified collision-free: the verifier's rotor-disc cover may touch a plate, lower bound "
            f"{bound * 100:.2f} cm; run verify")


def _cmd_plan(args: argparse.Namespace) -> int:
    from pulley_verify.params import load_params
    from pulley_verify.scenario import load_scenario
    from pulley_verify.verify.closed_loop import plan_with_reference

    scenario = load_scenario(args.scenario).with_plant(args.plant, args.load_mass_factor, args.pulley_inertia_factor)
    scenario = scenario.with_mpc(args.model, None if args.estimator is None else args.estimator == "on",
                                 args.delay_steps, args.input_latency)
    if args.qp_backend is not None:
        scenario = scenario.replace(solver=dataclasses.replace(scenario.solver, qp_backend=args.qp_backend))
    params = load_params(args.params)
    _, summary = plan_with_reference(scenario, args.out, params, solver=args.solver, progress=not args.quiet,
                                     reference=not args.no_reference)
    clearance = summary.min_clearance_m
    low, high = summary.cable_length_range_m
    print(f"{scenario.name}: {summary.status}; goal {'reached' if summary.reached else 'NOT reached'} "
          f"(final error {summary.final_error_m:.3f} m); "
          + ("no obstacle" if clearance is None else
             f"min clearance {clearance * 100:.1f} cm ({_collision_word(summary)})")
          + ("" if summary.min_tension_N is None else
             f"; min tension {summary.min_tension_N:.2f} N ({'taut' if summary.taut else 'SLACK CABLE'})")
          + f"; L in [{low:.2f}, {high:.2f}] m; "
          f"solve time mean {summary.solve_time_ms.mean:.1f} ms, max {summary.solve_time_ms.max:.1f} ms; "
          f"wrote {args.out}")
    d = summary.divergence_from_closed_form
    if d is not None:
        print(f"plant {scenario.plant.model} vs closed_form: max |x_L difference| {d.max_load_position_m:.3g} m "
              f"(t = {d.t_max_load_position_s:.2f} s), max attitude difference {d.max_attitude_rad:.3g} rad, "
              f"max |L difference| {d.max_cable_length_m:.3g} m")
    if summary.status == "interrupted":
        return 130
    ok = summary.reached and summary.collision_free and summary.taut and summary.status == "completed"
    return 0 if ok else 1  # a blocked run (status "blocked: ...") did not reach its goal: 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from pulley_verify.bench import bench, format_table
    from pulley_verify.io import write_json
    from pulley_verify.params import load_params
    from pulley_verify.scenario import QP_BACKENDS, load_scenario

    scenario = load_scenario(args.scenario)
    if args.N is not None and args.N < 2:
        raise ConfigError("must be >= 2", key="--N", value=args.N)
    if args.dt is not None and not args.dt > 0:
        raise ConfigError("must be > 0", key="--dt", value=args.dt)
    if args.N is not None or args.dt is not None:
        scenario = scenario.with_horizon(args.N, args.dt)
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    for backend in backends:
        if backend not in QP_BACKENDS:
            raise ConfigError(f"must be among {', '.join(QP_BACKENDS)}", key="--backends", value=backend)
    report = bench(load_params(args.params), scenario, backends=backends, full_sqp=not args.no_full_sqp,
                   progress=not args.quiet)
    print(format_table(report))
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from pulley_verify.params import load_params
    from pulley_verify.report.build import MISMATCH_SCENARIOS, REPORT_PLANTS, build_report
    from pulley_verify.resources import data_dir
    from pulley_verify.scenario import load_scenario, paper_scenarios

    params = load_params(args.params)
    scenarios = [Path(p) for p in args.scenarios] if args.scenarios else paper_scenarios()
    for path in scenarios:
        load_scenario(path)  # every input validated before anything runs
    bench_scenario = None if args.no_bench else data_dir("ocp") / "fig4a.toml"
    plants = () if args.plants == "none" else tuple(p.strip() for p in args.plants.split(",") if p.strip())
    for plant in plants:
        if plant not in REPORT_PLANTS:
            raise ConfigError(f"must be among {', '.join(REPORT_PLANTS)} (or none)", key="--plants", value=plant)
    mismatch = (MISMATCH_SCENARIOS if args.mismatch is None else () if args.mismatch == "none"
                else tuple(name.strip() for name in args.mismatch.split(",") if name.strip()))
    report = build_report(args.out, params, scenarios=scenarios, bench_scenario=bench_scenario,
                          progress=not args.quiet, plants=plants, mismatch_scenarios=mismatch)
    failed = [name for name, result in report.scenarios.items() if not result.passed]
    print(f"wrote {args.out / 'index.html'}: {len(report.scenarios)} scenarios"
          + (f"; not passed: {', '.join(failed)}" if failed else "; all reached, collision-free, verified")
          + ("; interrupted" if report.interrupted else ""))
    if report.interrupted:
        return 130
    return 1 if failed else 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pulley_verify.interrupt import DeferredInterrupt
    from pulley_verify.sweep.plots import write_report
    from pulley_verify.sweep.runner import run_sweep
    from pulley_verify.sweep.spec import load_sweep, resolve_spec_path

    spec = load_sweep(resolve_spec_path(args.spec))
    cases = spec.cases()  # every case validated before anything runs or is written
    if args.scheduler is not None and args.scheduler_file is not None:
        raise ConfigError("give --scheduler or --scheduler-file, not both", key="--scheduler-file",
                          value=str(args.scheduler_file))
    print(f"sweep {spec.name}: {len(cases)} cases ({spec.source})", file=sys.stderr)
    run = run_sweep(spec, args.out, scheduler=args.scheduler, scheduler_file=args.scheduler_file,
                    workers=args.workers, progress=not args.quiet, retry_failed=args.retry_failed,
                    keep_runs=args.keep_runs, cases=cases)
    with DeferredInterrupt():  # a Ctrl-C while the report is written lets it finish
        summary = write_report(args.out, spec, cases, invocation=run.to_dict())
    speed = f", {run.runs_per_minute:.1f} runs/min on {run.workers} worker(s)" if run.runs_per_minute else ""
    counts = ", ".join(f"{n} {o.replace('_', ' ')}" for o, n in summary["outcomes"].items() if n)
    print(f"{spec.name}: ran {run.ran} case(s) now, {run.done_before} done before{speed}; table has "
          f"{summary['rows']} of {summary['cases']} cases ({counts or 'none'}); wrote {args.out}")
    if run.interrupted:
        print(f"pulley-verify: interrupted; {summary['missing']} case(s) left, rerun the same command to complete "
              "the table", file=sys.stderr)
        return 130
    if summary["missing"]:
        lost = (f"the Dask scheduler at {run.address} was lost" if run.scheduler_lost
                else "scheduler or workers lost")
        print(f"pulley-verify: {summary['missing']} case(s) came back without a result ({lost}); rerun the same "
              "command to complete the table", file=sys.stderr)
        return 1
    return 0


def params_notice(directory: str | Path, params) -> str | None:
    """A one-line notice when ``params`` (`--params`) differ from the parameters the run in ``directory`` was
    planned with (its summary.json): `verify` then judges the run as another vehicle's flight, and the step replay
    measures the difference. None when they agree or the run records none."""
    from pulley_verify.params import params_from_dict
    from pulley_verify.run_record import SUMMARY_FILE, read_summary

    data, _ = read_summary(directory)
    if "params" not in data:
        return None
    recorded = params_from_dict(data["params"], Path(directory) / SUMMARY_FILE).to_dict()
    given = params.to_dict()
    changed = [name for name in given if name != "source" and given[name] != recorded.get(name)]
    if not changed:
        return None
    return (f"note: judging {directory} with {given['source']}, whose {', '.join(changed)} differ from the parameters "
            f"it was planned with ({recorded['source']}): the step replay measures that difference")


def _cmd_verify(args: argparse.Namespace) -> int:
    from pulley_verify.params import load_params
    from pulley_verify.run_record import verification_path, write_verification
    from pulley_verify.verify.run import verify_run

    if args.subsamples < 4:
        raise ConfigError("must be >= 4", key="--subsamples", value=args.subsamples)
    if not args.tolerance > 0:
        raise ConfigError("must be > 0", key="--tolerance", value=args.tolerance)
    params = load_params(args.params) if args.params else None
    notice = None if params is None else params_notice(args.directory, params)
    if notice:
        print(notice, file=sys.stderr)
    report = verify_run(args.directory, params=params, subsamples=args.subsamples, defect_tolerance=args.tolerance,
                        progress=not args.quiet, model=args.model)
    path = write_verification(args.json or verification_path(args.directory), report)
    c, replay, tension = report.collisions, report.replay, report.tension
    clear, defect, contact = c.min_clearance_m, replay.max_step_defect, c.first_contact
    print(f"{report.scenario}: "
          + ("no obstacle, " if clear is None else f"min clearance {clear * 100:.2f} cm (analytic "
             f"{c.min_clearance_analytic_m * 100:.2f} cm), ")
          + ("collision-free" if c.collision_free else
             f"COLLISION at t = {contact.t_s:.3f} s ({contact.body} / tunnel {contact.tunnel} "
             f"{contact.plate} plate)")
          + "; " + ("step replay skipped" if defect is None else f"max step defect {defect:.1e} (tolerance "
                    f"{replay.step_defect_tolerance:g}{'' if replay.step_consistent else ', INCONSISTENT'}"
                    + ("" if report.judged_on is None else f", on {report.judged_on.plant}") + ")"
                    + ("" if not replay.plant_failures else f", REPLAY FAILED in {replay.plant_failures} "
                       f"interval(s), the first {replay.first_plant_failure}"))
          + ("" if report.model_mismatch is None else
             f"; {report.model_mismatch.model} model mismatch {report.model_mismatch.max_step_defect:.1e}"
             + ("" if not report.model_mismatch.plant_failures else
                f" ({report.model_mismatch.plant_failures} interval(s) not integrated)"))
          + f"; min tension {tension.min_tension_N:.2f} N"
          + ("" if tension.taut else f", SLACK for {tension.slack_duration_s:.3f} s")
          + f"; {'PASS' if report.passed else 'FAIL'} in {report.timing_s.total:.1f} s; wrote {path}")
    return 0 if report.passed else 1


def build_parser() -> argparse.ArgumentParser:
    from pulley_verify.consistency import DEFAULT_STATES
    from pulley_verify.dynamics import MODEL_DYNAMICS
    from pulley_verify.ocp.solver import DEFAULT_SOLVER, SOLVERS
    from pulley_verify.scenario import CLOSED_FORM, DRAKE_PLANTS, PLANT_MODELS, QP_BACKENDS
    from pulley_verify.sweep.spec import DEFAULT_KEEP_RUNS, KEEP_RUNS
    from pulley_verify.verify.settings import STEP_DEFECT_TOLERANCE, SUBSAMPLES

    parser = argparse.ArgumentParser(prog="pulley-verify", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check-model", help="closed form vs Drake vs Pinocchio at random states")
    check.add_argument("--n", type=int, default=DEFAULT_STATES,
                       help=f"number of random states (default {DEFAULT_STATES})")
    check.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    check.add_argument("--json", type=Path, help="write the errors and timings as JSON here")
    check.add_argument("--params", type=Path, help="parameter TOML (default: the packaged models/default.toml)")
    check.add_argument("--quiet", action="store_true", help="no progress bar")
    check.add_argument("--model", choices=MODEL_DYNAMICS, default="paper",
                       help="closed-form model to check: the paper's (1)-(6) against Drake and Pinocchio, or the "
                            "exact rotor model against both with the pulley a rotating body (default paper)")
    check.set_defaults(run=_cmd_check_model)
    plan = sub.add_parser("plan", help="closed-loop RTI MPC run of a scenario")
    plan.add_argument("scenario", type=Path, help="scenario TOML (e.g. ocp/fig4a.toml)")
    plan.add_argument("--out", type=Path, required=True, help="run directory to write")
    plan.add_argument("--plant", choices=PLANT_MODELS,
                      help=f"plant model (default: the scenario's [plant] model, {CLOSED_FORM})")
    plan.add_argument("--load-mass-factor", type=float, help="plant's load mass / the model's (default 1)")
    plan.add_argument("--pulley-inertia-factor", type=float, help="plant's pulley inertia / the model's (default 1)")
    plan.add_argument("--no-reference", action="store_true",
                      help="on another plant, skip the closed-form run that the divergence is measured against")
    plan.add_argument("--model", choices=MODEL_DYNAMICS,
                      help="the MPC's model (default: the scenario's [model] dynamics, paper)")
    plan.add_argument("--estimator", choices=("on", "off"),
                      help="offset-free MPC's disturbance estimator (default: the scenario's [estimator] enabled, on)")
    plan.add_argument("--delay-steps", type=int, help="measurement delay in MPC steps (default: the scenario's)")
    plan.add_argument("--input-latency", type=float, help="input latency in s (default: the scenario's, 0)")
    plan.add_argument("--solver", default=DEFAULT_SOLVER, choices=tuple(SOLVERS),
                      help=f"MPC solver (default {DEFAULT_SOLVER})")
    plan.add_argument("--qp-backend", choices=QP_BACKENDS,
                      help="QP solver (default: the scenario's solver.qp_backend, hpipm)")
    plan.add_argument("--params", type=Path, help="parameter TOML (default: models/default.toml)")
    plan.add_argument("--quiet", action="store_true", help="no progress bar")
    plan.set_defaults(run=_cmd_plan)
    bench = sub.add_parser("bench", help="RTI (each QP backend) vs full SQP timing on one closed-loop run")
    bench.add_argument("scenario", type=Path, help="scenario TOML (e.g. ocp/fig4a.toml)")
    bench.add_argument("--json", type=Path, help="write the figures as JSON here")
    bench.add_argument("--N", type=int, help="horizon intervals (default: the scenario's)")
    bench.add_argument("--dt", type=float, help="interval length in s (default: the scenario's)")
    bench.add_argument("--backends", default=",".join(QP_BACKENDS),
                       help=f"QP backends of the RTI runs (default all: {','.join(QP_BACKENDS)})")
    bench.add_argument("--no-full-sqp", action="store_true", help="skip the full-SQP run")
    bench.add_argument("--params", type=Path, help="parameter TOML (default: models/default.toml)")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.set_defaults(run=_cmd_bench)
    report = sub.add_parser("report", help="every paper scenario planned, verified, plotted and replayed; Table 3")
    report.add_argument("--out", type=Path, default=Path("reports"), help="output directory (default reports/)")
    report.add_argument("--scenarios", nargs="+", help="scenario TOMLs (default: the paper's, ocp/fig4*, fig5*)")
    report.add_argument("--no-bench", action="store_true", help="skip the timing benchmark (Table 3)")
    report.add_argument("--plants", default=",".join(DRAKE_PLANTS),
                        help=f"Drake plants each scenario is also flown on (default {','.join(DRAKE_PLANTS)}; "
                             "none)")
    report.add_argument("--mismatch",
                        help="scenario names also flown on mismatched plants (hifi, load 0.6x and 1.4x) with the "
                             "estimator on and off (default: report.build.MISMATCH_SCENARIOS, fig4a,fig4d,fig5c; "
                             "none)")
    report.add_argument("--params", type=Path, help="parameter TOML (default: models/default.toml)")
    report.add_argument("--quiet", action="store_true", help="no progress bar")
    report.set_defaults(run=_cmd_report)
    sweep = sub.add_parser("sweep", help="many closed-loop runs of a sweep file on Dask, into one results table")
    sweep.add_argument("spec", type=Path, help="sweep TOML (e.g. ocp/sweeps/smoke.toml, or a packaged name: smoke)")
    sweep.add_argument("--out", type=Path, required=True,
                       help="folder of the results table, figures and summary (rerun to complete it)")
    sweep.add_argument("--scheduler", help="address of a running Dask scheduler, tcp://host:port (default: a "
                                           "local cluster)")
    sweep.add_argument("--scheduler-file", type=Path, help="a Dask scheduler file instead of --scheduler")
    sweep.add_argument("--workers", type=int, help="worker processes of the local cluster (default: cores, "
                                                   "at most the number of cases)")
    sweep.add_argument("--retry-failed", action="store_true", help="run again the cases whose outcome is failed")
    sweep.add_argument("--keep-runs", choices=KEEP_RUNS,
                       help="run directories kept under DIR/runs/ (default: the sweep's keep_runs, "
                            f"{DEFAULT_KEEP_RUNS})")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(run=_cmd_sweep)
    verify = sub.add_parser("verify", help="replay of a run in Drake: collisions, step consistency, cable tension")
    verify.add_argument("directory", type=Path, metavar="DIR", help="run directory written by plan")
    verify.add_argument("--json", type=Path, help="write the report here (default RUN/verify.json)")
    verify.add_argument("--subsamples", type=int, default=SUBSAMPLES,
                        help=f"fine samples posed between recorded states (default {SUBSAMPLES}, at least 4)")
    verify.add_argument("--tolerance", type=float, default=STEP_DEFECT_TOLERANCE,
                        help=f"largest step defect accepted (default {STEP_DEFECT_TOLERANCE:g})")
    verify.add_argument("--params", type=Path, help="parameter TOML (default: the run's, from summary.json)")
    verify.add_argument("--model", choices=MODEL_DYNAMICS,
                        help="model the mismatch replay runs (default: the run's [model] dynamics); the verdict "
                             "replays the plant that flew")
    verify.add_argument("--quiet", action="store_true", help="no progress bar")
    verify.set_defaults(run=_cmd_verify)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except ConfigError as exc:
        print(f"pulley-verify: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pulley-verify: interrupted; completed outputs are intact", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): outputs are written, nothing to say
        sys.stderr.close()
        return 141


if __name__ == "__main__":
    sys.exit(main())
