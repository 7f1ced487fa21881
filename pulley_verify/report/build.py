"""`pulley-verify report`: every paper scenario planned, verified, plotted and replayed; Table 3; model consistency.

Layout of ``out`` (default ``reports/``):

    index.html                 the report (open it in a browser; no network needed)
    report.json                every figure of the tables, machine-readable
    RESULTS.md                 the same figures as Markdown (`pulley_verify.report.results`)
    fig4_overview.png, fig5_overview.png
    <scenario>.png             the run in the style of the paper's Fig. 4 / 5
    <scenario>_replay.html     3-D replay (Drake Meshcat recording, self-contained)
    runs/<scenario>/           the `plan` run directory (`pulley_verify.run_record`), with its verify report
    runs/<scenario>_<plant>[_<model>]_estimator_<on|off>/   the mismatch study's runs (`MISMATCH_PLANTS`)

Each scenario's files are written atomically as it completes; a Ctrl-C stops after the current scenario and still
writes index.html and report.json for what is done. Runs are deterministic (no randomness but the seeded
model-consistency states).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from tqdm import tqdm

from pulley_verify import state as S
from pulley_verify.bench import PAPER_TABLE_3, bench, machine, versions
from pulley_verify.consistency import check_model
from pulley_verify.interrupt import DeferredInterrupt
from pulley_verify.io import write_json, write_text
from pulley_verify.mpc import plan
from pulley_verify.params import PhysicalParams
from pulley_verify.report import html as H
from pulley_verify.report.figures import disturbance_figure, overview_figure, run_figure, save_figure
from pulley_verify.report.replay import write_replay
from pulley_verify.report.results import write_results
from pulley_verify.resources import portable_path
from pulley_verify.run_record import (
    SUMMARY_FILE,
    Divergence,
    RunSummary,
    VerificationReport,
    verification_path,
    write_verification,
)
from pulley_verify.scenario import DRAKE_PLANTS, load_scenario, paper_scenarios
from pulley_verify.verify.divergence import divergence
from pulley_verify.verify.run import verify_run
from pulley_verify.verify.settings import STEP_DEFECT_TOLERANCE, SUBSAMPLES

#: Drake plants each scenario is also flown on (`plan --plant`), compared with the closed-form plant's run.
REPORT_PLANTS = DRAKE_PLANTS


@dataclass(frozen=True)
class MismatchPlant:
    """A plant the MPC's model does not describe: a Drake plant, its load mass a factor of the model's; ``dynamics``
    the MPC's model (`pulley_verify.scenario.MODEL_DYNAMICS`; None: the scenario's, the paper's)."""

    plant: str  #: a name of `pulley_verify.scenario.DRAKE_PLANTS`
    load_mass_factor: float = 1.0
    dynamics: str | None = None

    @property
    def label(self) -> str:
        return (self.plant + ("" if self.load_mass_factor == 1.0 else f", load {self.load_mass_factor:g}x")
                + ("" if self.dynamics is None else f", {self.dynamics} model"))

    @property
    def slug(self) -> str:
        return (self.plant + ("" if self.load_mass_factor == 1.0 else f"_load{self.load_mass_factor:g}")
                + ("" if self.dynamics is None else f"_{self.dynamics}"))


#: The mismatch study: each plant flown with and without the estimator (issue 13's real-vehicle targets: the hifi
#: plant with the paper's model and with the exact one, and a load 0.6x and 1.4x the model's).
MISMATCH_PLANTS = (MismatchPlant("drake-hifi"), MismatchPlant("drake-hifi", dynamics="exact"),
                   MismatchPlant("drake", 0.6), MismatchPlant("drake", 1.4))
#: The scenarios of the mismatch study, by name: the reference tunnel, the lowest gap and the longest tunnel.
MISMATCH_SCENARIOS = ("fig4a", "fig4d", "fig5c")


def verify_digest(report: VerificationReport) -> dict:
    """The verification figures report.json keeps per run."""
    c, replay, tension = report.collisions, report.replay, report.tension
    return {"passed": report.passed, "failures": list(report.failures), "collision_free": c.collision_free,
            "min_clearance_m": c.min_clearance_m, "min_clearance_analytic_m": c.min_clearance_analytic_m,
            "max_step_defect": replay.max_step_defect, "step_defect_tolerance": replay.step_defect_tolerance,
            "step_consistent": replay.step_consistent, "min_tension_N": tension.min_tension_N, "taut": tension.taut,
            "slack_duration_s": tension.slack_duration_s}


@dataclass(frozen=True)
class PlantComparison:
    """A scenario flown on a Drake plant: its outcome, verification and divergence from the closed-form run."""

    divergence: Divergence
    summary: RunSummary
    verification: VerificationReport
    run_dir: str  #: relative to the report folder
    disturbance_figure: str | None = None  #: the disturbance estimate's figure, relative to the report folder
    estimator: bool = False  #: whether the offset-free MPC's estimator flew it
    model: str = "paper"  #: the MPC's model
    final_disturbance_estimate: tuple[float, ...] = ()  #: d at the last step [F_L (N), M_d (N m), tau_d (N m), mu, nu]

    def to_json(self) -> dict:
        return {"divergence_from_closed_form": self.divergence.to_json(), "reached": self.summary.reached,
                "final_error_m": self.summary.final_error_m, "verify": verify_digest(self.verification),
                "run_dir": self.run_dir, "disturbance_figure": self.disturbance_figure, "estimator": self.estimator,
                "model": self.model, "final_disturbance_estimate": [float(v) for v in self.final_disturbance_estimate]}


@dataclass(frozen=True)
class ScenarioResult:
    """One scenario of the report: its closed-form run, verification, files, and its flights on other plants."""

    summary: RunSummary
    verification: VerificationReport
    plants: dict[str, PlantComparison]
    figure: str  #: file names relative to the report folder
    replay: str
    run_dir: str
    source: str  #: the scenario file, relative to the repository (or a packaged data name)

    def to_json(self) -> dict:
        summary = dataclasses.replace(self.summary, params=None, solver=None)  # report.json has them once
        return {"summary": summary.to_json(), "figure": self.figure, "replay": self.replay, "run_dir": self.run_dir,
                "source": self.source, "verify": verify_digest(self.verification),
                "plants": {model: plant.to_json() for model, plant in self.plants.items()}}

    @property
    def passed(self) -> bool:
        """Reached, collision-free, and verified."""
        return self.summary.reached and self.summary.collision_free and self.verification.passed


def verify_and_write(run_dir: Path, params: PhysicalParams) -> VerificationReport:
    """`verify` of the run in ``run_dir``, its report written there as `pulley-verify verify` writes it."""
    report = verify_run(run_dir, params=params)
    write_verification(verification_path(run_dir), report)
    return report


def compare_plants(scenario, run_dir: Path, traj, params: PhysicalParams,
                   plants: tuple[str, ...]) -> dict[str, PlantComparison]:
    """The scenario flown on each Drake plant (run directories beside ``run_dir``): divergence from the closed-form
    run ``traj``, outcome, and its own collisions judged by Drake geometry."""
    result = {}
    for model in plants:
        plant_dir = run_dir.parent / f"{run_dir.name}_{model}"
        plant_traj, plant_summary = plan(scenario.with_plant(model), plant_dir, params)
        figure = f"{scenario.name}_{model}_disturbance.png"
        save_figure(disturbance_figure(plant_traj, scenario.with_plant(model), params), run_dir.parent.parent / figure)
        result[model] = PlantComparison(divergence=divergence(plant_traj.t, plant_traj.x, traj.t, traj.x),
                                        summary=plant_summary, verification=verify_and_write(plant_dir, params),
                                        run_dir=f"runs/{plant_dir.name}", disturbance_figure=figure,
                                        estimator=scenario.estimator.enabled, model=scenario.model.dynamics,
                                        final_disturbance_estimate=tuple(plant_traj.disturbance_estimate[-1]))
    return result


def mismatch_runs(scenario, runs_dir: Path, params: PhysicalParams, plants: tuple[MismatchPlant, ...] = MISMATCH_PLANTS,
                  interrupt: DeferredInterrupt | None = None) -> list[dict]:
    """``scenario`` flown on each mismatched plant with the estimator on and off, each run verified (its directory
    under ``runs_dir``); a run that raises is a row with its error (a plant's integrator can fail on a wild flight).
    Stops before the next run once ``interrupt`` is requested."""
    rows = []
    for case in plants:
        for estimator in (True, False):
            if interrupt is not None and interrupt.requested:
                return rows
            flown = scenario.with_plant(case.plant, load_mass_factor=case.load_mass_factor).with_mpc(
                dynamics=case.dynamics, estimator=estimator)
            run_dir = runs_dir / f"{scenario.name}_{case.slug}_estimator_{'on' if estimator else 'off'}"
            row = {"scenario": scenario.name, "plant": case.plant, "load_mass_factor": case.load_mass_factor,
                   "dynamics": flown.model.dynamics, "label": case.label, "estimator": estimator,
                   "run_dir": f"runs/{run_dir.name}"}
            try:
                traj, summary = plan(flown, run_dir, params)
                verification = verify_and_write(run_dir, params)
            except Exception as exc:  # that run's outcome, not the report's: recorded, and the study goes on
                rows.append({**row, "error": f"{type(exc).__name__}: {exc}"})
                continue
            final = traj.disturbance_estimate[-1] if len(traj.u) else np.zeros(S.ND)
            rows.append({**row, "reached": summary.reached, "final_error_m": summary.final_error_m,
                         "status": summary.status, "verify": verify_digest(verification),
                         "estimated_load_mass_factor": float(np.exp(final[S.D_LOAD_MASS])),
                         "estimated_pulley_inertia_factor": float(np.exp(final[S.D_PULLEY_INERTIA]))})
    return rows


@dataclass
class Report:
    """What `build_report` made: the typed scenario results and report.json's data."""

    scenarios: dict[str, ScenarioResult]
    data: dict  #: report.json

    @property
    def interrupted(self) -> bool:
        return bool(self.data["interrupted"])


def build_report(out: str | Path, params: PhysicalParams, *, scenarios: list[Path] | None = None,
                 bench_scenario: Path | None = None, consistency_states: int = 300, progress: bool = True,
                 plants: tuple[str, ...] = REPORT_PLANTS,
                 mismatch_scenarios: tuple[str, ...] = MISMATCH_SCENARIOS) -> Report:
    """Build the report in ``out``; returns the scenario results and what report.json holds. The scenarios named in
    ``mismatch_scenarios`` are also flown on `MISMATCH_PLANTS`, with and without the estimator."""
    out = Path(out)
    scenario_paths = list(scenarios) if scenarios is not None else paper_scenarios()
    started = time.time()
    data: dict = {"scenarios": {}, "machine": machine(), "versions": versions(), "params": params.to_dict(),
                  "interrupted": False, "mismatch": []}
    results: dict[str, ScenarioResult] = {}
    with DeferredInterrupt() as interrupt:
        steps = tqdm(total=len(scenario_paths) + 2, desc="report", unit="part", disable=not progress)
        consistency = check_model(params, n=consistency_states, seed=0)
        data["model_consistency"] = {**consistency.to_dict(), "max_rel_err": consistency.max_rel_err()}
        steps.update(1)
        runs = {}
        meshcat = Meshcat()  # one local server for every replay
        for path in scenario_paths:
            if interrupt.requested:
                data["interrupted"] = True
                break
            scenario = load_scenario(path)
            steps.set_postfix_str(scenario.name)
            run_dir = out / "runs" / scenario.name
            traj, summary = plan(scenario, run_dir, params)
            if interrupt.requested:  # stopped inside this scenario's closed loop: not a completed scenario
                data["interrupted"] = True
                break
            save_figure(run_figure(traj, scenario, params, summary), out / f"{scenario.name}.png")
            write_replay(out / f"{scenario.name}_replay.html", traj.t_fine, traj.x_fine, scenario, params,
                         meshcat=meshcat)
            runs[scenario.name] = (traj, scenario)
            results[scenario.name] = ScenarioResult(
                summary=summary, verification=verify_and_write(run_dir, params),
                plants=compare_plants(scenario, run_dir, traj, params, plants), figure=f"{scenario.name}.png",
                replay=f"{scenario.name}_replay.html", run_dir=f"runs/{scenario.name}", source=portable_path(path))
            data["scenarios"][scenario.name] = results[scenario.name].to_json()
            if scenario.name in mismatch_scenarios:
                data["mismatch"] += mismatch_runs(scenario, out / "runs", params, interrupt=interrupt)
            steps.update(1)
        for prefix, title in (("fig4", "Fig. 4: tunnels of decreasing height"),
                              ("fig5", "Fig. 5: tunnels of increasing length")):
            selected = [(traj, sc, _label(sc)) for name, (traj, sc) in sorted(runs.items()) if name.startswith(prefix)]
            if selected:
                save_figure(overview_figure(selected, params, title), out / f"{prefix}_overview.png")
                data[f"{prefix}_overview"] = f"{prefix}_overview.png"
        if not interrupt.requested and bench_scenario is not None:
            steps.set_postfix_str("bench")
            data["bench"] = bench(params, load_scenario(bench_scenario))
        steps.update(1)
        steps.close()
        data["sweeps"] = _sweeps(out)
        data["elapsed_s"] = time.time() - started
        write_json(out / "report.json", data)
        write_results(out)  # RESULTS.md: the measured figures the README and docs/ link to
        write_text(out / "index.html", render_index(data, results))
    return Report(scenarios=results, data=data)


def _sweeps(out: Path) -> list[dict]:
    """Sweep results already in ``out/sweeps/NAME/`` (from `pulley-verify sweep`), to link from the index."""
    found = []
    for folder in sorted((out / "sweeps").glob("*/")):
        if (folder / "summary.md").exists():
            found.append({"name": folder.name, "summary": f"sweeps/{folder.name}/summary.md",
                          "table": f"sweeps/{folder.name}/results.csv",
                          "figures": [f"sweeps/{folder.name}/{png.name}" for png in sorted(folder.glob("*.png"))]})
    return found


def _label(scenario) -> str:
    if not scenario.tunnels:
        return scenario.name
    tunnel = scenario.tunnels[0]
    return f"{scenario.name}: gap {tunnel.gap:.2f} m, length {tunnel.length:.1f} m"


def _cm(value) -> str:
    return "&ndash;" if value is None else f"{value * 100:.1f}"


def _intro(data: dict) -> str:
    m, v = data["machine"], data["versions"]
    return (f"<p>Oh, Byun and Lee, <i>Real-Time Trajectory Generation of a Quadrotor UAV with Load Suspended "
            f"from a Pulley</i>, regenerated by <code>pulley-verify report</code>. Machine: {H.esc(m['cpu'])}, "
            f"{m['cores']} cores, {H.esc(m['platform'])}, Python {H.esc(m['python'])}; CasADi {v['casadi']}, "
            f"Clarabel {v['clarabel']}, Drake {v['drake']}. Built in {data.get('elapsed_s', 0):.0f} s"
            + ("; <b>interrupted</b>: only the scenarios below were run" if data.get("interrupted") else "")
            + ".</p>")


def _results_section(results: dict[str, ScenarioResult]) -> tuple[str, str]:
    rows = []
    for name, entry in results.items():
        s = entry.summary
        per_body = s.min_clearance_per_body_m
        f_range, tau_range, times = s.input_ranges["f"], s.input_ranges["tau"], s.solve_time_ms
        rows.append([H.Raw(f'<a href="{H.esc(entry.replay)}">{H.esc(name)}</a>'), H.verdict(s.reached),
                     f"{s.final_error_m:.3f}", H.verdict(s.collision_free), H.Raw(_cm(s.min_clearance_m)),
                     H.Raw(_cm(per_body.get("load"))), H.Raw(_cm(per_body.get("cable"))),
                     H.Raw(_cm(per_body.get("quadrotor"))),
                     f"{s.cable_length_range_m[0]:.2f}-{s.cable_length_range_m[1]:.2f}",
                     f"{s.max_tilt_rad * 57.29578:.1f}", f"{f_range[0]:.1f}-{f_range[1]:.1f}",
                     f"{tau_range[0]:.2f}-{tau_range[1]:.2f}", f"{times.mean:.1f} / {times.max:.1f}", s.faults])
    return ("Scenario results", H.table(
        ["scenario (replay)", "reached", "final error (m)", "collision-free", "min clearance (cm)", "load (cm)",
         "cable (cm)", "quadrotor (cm)", "L range (m)", "max tilt (deg)", "f range (N)", "tau range (N m)",
         "solve mean / max (ms)", "faults"], rows)
        + "<p class='small'>Clearances of the plan summary at every 1 ms plant sample (closed-form plant; load and "
          "cable exact, the rotor disc sampled, so it can read up to about 1 cm too large; collision-free also "
          "needs the certified bound of the verifier's disc cover positive: Drake's verdict below is the judge). "
          "Each scenario name links to its 3-D replay.</p>")


def _verification_section(results: dict[str, ScenarioResult]) -> tuple[str, str]:
    rows = []
    plant_names = sorted({model for entry in results.values() for model in entry.plants})
    for name, entry in results.items():
        v = entry.verification
        defect = v.replay.max_step_defect
        row = [name, H.verdict(v.passed, "pass", "FAIL"), H.verdict(v.collisions.collision_free),
               H.Raw(_cm(v.collisions.min_clearance_m)), "–" if defect is None else f"{defect:.1e}",
               f"{v.tension.min_tension_N:.2f}"]
        for model in plant_names:
            plant = entry.plants.get(model)
            if plant is None:
                row += ["", "", ""]
                continue
            collisions = plant.verification.collisions
            row += [f"{plant.divergence.max_load_position_m:.2g}",
                    H.Raw(f"{H.verdict(plant.summary.reached)} ({plant.summary.final_error_m:.2f})"),
                    H.Raw(f"{H.verdict(collisions.collision_free)} ({_cm(collisions.min_clearance_m)})")]
        rows.append(row)
    headers = ["scenario", "verify", "collision-free (Drake)", "min clearance (cm)", "max step defect",
               "min tension (N)"]
    for model in plant_names:
        headers += [f"{model}: max |x_L diff| (m)", f"{model}: reached (final error m)",
                    f"{model}: collision-free (cm)"]
    return ("Verification in Drake", H.table(headers, rows)
            + f"<p class='small'>verify: Drake SceneGraph distances at every recorded state and {SUBSAMPLES} samples "
              f"between, each step replayed on Drake's plant (tolerance {STEP_DEFECT_TOLERANCE:g}), tension at "
              "every 1 ms sample. drake: the closed loop on Drake's continuous plant of the same model; drake-hifi: "
              "on a discrete plant with the pulley a rotating body (coupler constraint), where the MPC's "
              "M = tau e_p of equation (5) is a real mismatch (no integral action).</p>")


def _bench_section(b: dict) -> tuple[str, str]:
    rti, sqp = b["rti"], b.get("full_sqp")

    def outcome(run: dict) -> str:
        return ("reached" if run["reached"] else "goal NOT reached") + (
            ", collision-free" if run["collision_free"] else ", COLLISION")

    rows = [["RTI (" + b["default_qp_backend"] + ")", PAPER_TABLE_3["rti"]["mean_ms"],
             PAPER_TABLE_3["rti"]["max_ms"], f"{rti['mean_ms']:.2f}", f"{rti['max_ms']:.2f}", outcome(rti)]]
    for backend, run in b["rti_by_backend"].items():
        if backend != b["default_qp_backend"]:
            rows.append([f"RTI ({backend})", "", "", f"{run['mean_ms']:.2f}", f"{run['max_ms']:.2f}", outcome(run)])
    if sqp:
        rows.append(["without RTI (full SQP)", PAPER_TABLE_3["full_sqp"]["mean_ms"],
                     PAPER_TABLE_3["full_sqp"]["max_ms"], f"{sqp['mean_ms']:.1f}", f"{sqp['max_ms']:.1f}",
                     outcome(sqp)])
    return ("Table 3: computation time per MPC step (ms)", H.table(
        ["solver", "paper mean", "paper max", "this machine mean", "this machine max", "closed loop"], rows)
        + f"<p class='small'>{H.esc(b['scenario'])}, N = {b['N']}, dt = {b['dt']} s, one closed loop each; "
          "paper: MATMPC, compiled C, qpOASES, Intel i7-1165G7."
        + (" Here the converged SQP does not reach the goal while the RTI does: it stalls in front of the "
           "tunnel, a local minimum of the extended cost (docs/performance.md)." if sqp and rti["reached"]
           and not sqp["reached"] else "") + "</p>")


def _consistency_section(mc: dict) -> tuple[str, str]:
    pairs = [key for key in mc if "_vs_" in key]
    rows = [[pair.replace("_vs_", " vs "), f"{mc[pair]['overall']['max_abs_err']:.1e}",
             f"{mc[pair]['overall']['max_rel_err']:.1e}"] for pair in pairs]
    return ("Model consistency (check-model)", H.table(["pair", "max abs error", "max rel error"], rows)
            + f"<p class='small'>{mc.get('n')} seeded random states; largest relative error "
              f"{mc['max_rel_err']:.1e}.</p>")


def _figures_section(data: dict, results: dict[str, ScenarioResult]) -> tuple[str, str]:
    figures = [f'<img src="{H.esc(data[key])}" alt="{H.esc(key)}">' for key in ("fig4_overview", "fig5_overview")
               if key in data]
    for name, entry in results.items():
        figures.append(f'<h3>{H.esc(name)}</h3><img src="{H.esc(entry.figure)}" alt="{H.esc(name)}">'
                       f'<p><a href="{H.esc(entry.replay)}">3-D replay</a> &middot; '
                       f'<a href="{H.esc(entry.run_dir)}/{SUMMARY_FILE}">{SUMMARY_FILE}</a></p>')
        for model, plant in entry.plants.items():
            if plant.disturbance_figure:
                figures.append(f'<p class="small">{H.esc(name)} on {H.esc(model)} ({H.esc(plant.model)} model, '
                               f'estimator {"on" if plant.estimator else "off"}): the disturbance estimate, dashed '
                               f'the known mismatch</p><img src="{H.esc(plant.disturbance_figure)}" '
                               f'alt="{H.esc(name)} {H.esc(model)}">')
    return ("Figures", "".join(figures))


def _sweeps_section(sweeps: list[dict]) -> tuple[str, str]:
    parts = []
    for sweep in sweeps:
        parts.append(f"<h3>{H.esc(sweep['name'])}</h3><p><a href='{H.esc(sweep['summary'])}'>summary</a> &middot; "
                     f"<a href='{H.esc(sweep['table'])}'>results table</a></p>")
        parts += [f'<img src="{H.esc(figure)}" alt="{H.esc(sweep["name"])}">' for figure in sweep["figures"]]
    return ("Sweeps (pulley-verify sweep)", "<p class='small'>Results of the sweeps found in this folder's sweeps/ "
            "(written by <code>pulley-verify sweep ocp/sweeps/NAME.toml --out reports/sweeps/NAME</code>).</p>"
            + "".join(parts))


def _mismatch_section(rows: list[dict]) -> tuple[str, str]:
    table = []
    for row in rows:
        head = [row["scenario"], row["label"], "on" if row["estimator"] else "off"]
        if "error" in row:
            table.append([*head, H.Raw(f"<b>raised</b>: {H.esc(row['error'])}"), "", "", "", ""])
            continue
        v = row["verify"]
        table.append([*head, H.Raw(f"{H.verdict(row['reached'])} ({row['final_error_m']:.3f})"),
                      H.verdict(v["passed"], "pass", "FAIL"), H.Raw(_cm(v["min_clearance_m"])),
                      f"{v['min_tension_N']:.2f}",
                      f"{row['estimated_load_mass_factor']:.3f} / {row['estimated_pulley_inertia_factor']:.3f}"
                      if row["estimator"] else ""])
    return ("Mismatched plants, with and without the estimator", H.table(
        ["scenario", "plant", "estimator", "reached (final error m)", "verify", "min clearance (cm)",
         "min tension (N)", "estimated load mass / pulley inertia factor"], table)
        + "<p class='small'>Each run judged by verify on the plant that flew (docs/real-vehicle.md).</p>")


def render_index(data: dict, results: dict[str, ScenarioResult]) -> str:
    """index.html from the scenario results and report.json's data (machine, bench, model consistency, sweeps)."""
    sections = [_results_section(results), _verification_section(results)]
    if data.get("mismatch"):
        sections.append(_mismatch_section(data["mismatch"]))
    if "bench" in data:
        sections.append(_bench_section(data["bench"]))
    sections += [_consistency_section(data["model_consistency"]), _figures_section(data, results)]
    if data.get("sweeps"):
        sections.append(_sweeps_section(data["sweeps"]))
    return H.page("pulley-verify report", sections, _intro(data))
