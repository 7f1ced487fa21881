"""Closed-loop MPC: a solver (RTI or full SQP) flying a plant, recorded into a `Trajectory`."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pulley_verify import state as S
from pulley_verify.errors import ConfigError, PlantFailure
from pulley_verify.estimator import StateEstimator
from pulley_verify.geometry import BODIES, clearances, disc_cover_clearance_bound
from pulley_verify.interrupt import DeferredInterrupt
from pulley_verify.ocp.solver import DEFAULT_SOLVER, SOLVERS, StepStats
from pulley_verify.params import PhysicalParams, load_params
from pulley_verify.plant import describe_plant, flight_tension, make_plant
from pulley_verify.run_record import HorizonSummary, RunSummary, SolveTimes, Trajectory, write_run
from pulley_verify.scenario import Scenario
from pulley_verify.sensor import Sensor


def check_endpoints_clear(scenario: Scenario, params: PhysicalParams) -> None:
    """Raise `ConfigError` when the start (at t = 0) or the goal (at the end) hanging state touches a plate."""
    if not scenario.tunnels:
        return
    for key, position, length, t in (
            ("start.load_position", scenario.start_load_position, scenario.start_cable_length, 0.0),
            ("goal.load_position", scenario.goal_load_position, scenario.goal_cable_length, scenario.duration)):
        x = S.hanging_state(position, length)[None, :]
        clear = clearances(x, list(scenario.tunnels), params, np.array([t]))
        touching = [name for name in BODIES if np.isfinite(clear[name][0]) and clear[name][0] <= 0.0]
        if touching:
            raise ConfigError(f"the system hanging there (cable {length} m) intersects a plate "
                              f"({', '.join(touching)}, at t = {t:g} s)", file=scenario.source, key=key,
                              value=position.tolist())


def run_mpc(params: PhysicalParams, scenario: Scenario, *, solver: str = DEFAULT_SOLVER, progress: bool = False,
            plant=None, solver_object=None) -> Trajectory:
    """Fly ``scenario`` in closed loop with the named solver; the plant defaults to ``scenario.plant``.

    Raises `ConfigError` before anything runs when the start or goal intersects a plate.
    """
    check_endpoints_clear(scenario, params)
    h = scenario.horizon
    plant = plant or make_plant(params, scenario)
    mpc = solver_object or SOLVERS[solver](params, scenario)
    steps = round(scenario.duration / h.dt)
    u_previous = mpc.ocp.u_des()  # held by the plant until the first input arrives (with an input latency)
    estimator = StateEstimator(params, scenario, u_previous)
    latency, latency_steps = scenario.measurement.input_latency, estimator.latency_steps
    disturbances, backoffs = [], []
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    prepared = mpc.start_plan(x)  # before the clock starts (docs/obstacles.md)
    ts, xs, us, fine_t, fine_x = [0.0], [x], [], [np.array([0.0])], [x[None, :]]
    stats_list: list[StepStats] = []
    predicted = []
    consecutive, stuck, worst, status, messages = 0, 0, -1, "completed", []
    retry, retried = None, set()  # (tunnel, passages before its block during the run): tried again once, from rest
    if prepared is not None and (prepared.fault or not prepared.converged):
        messages.append(f"start plan: {prepared.fault or 'not converged'} (KKT residual "
                        f"{prepared.kkt_residual:.1e} after {prepared.sqp_iterations} SQP iterations)")
    sensor = Sensor(scenario.measurement)
    bar = tqdm(total=steps, desc=f"{scenario.name} ({mpc.name})", unit="step", disable=not progress, leave=False)
    with DeferredInterrupt() as interrupt:
        for k in range(steps):
            if interrupt.requested:
                status = "interrupted"
                break
            t = k * h.dt
            estimate = estimator.estimate(sensor(x))
            if estimator.enabled:  # the new estimate reaches the nodes' parameters before this step's feedback
                if not all(np.all(np.isfinite(v)) for v in (estimate.x0, estimate.disturbance, estimate.backoff)):
                    status = f"diverged: step {k} (t = {t:.2f} s): the estimator's estimate is not finite"
                    break  # the estimator's state is lost: the flight ends here; what was flown is kept
                mpc.ocp.set_disturbance(estimate.disturbance)
                mpc.ocp.set_backoff(estimate.backoff)  # the plate rows' tightening for the estimate's spread
            u, stats = mpc.feedback(estimate.x0, t + latency)
            estimator.sent(u)
            disturbances.append(estimate.disturbance)
            backoffs.append(estimate.backoff)
            if k + 1 < steps:  # the next step's preparation, right after this feedback (same t), with this estimate
                mpc.prepare((k + 1) * h.dt + latency)
            stats_list.append(stats)
            sol = mpc.solution
            predicted.append(sol.xs.copy() if sol is not None else np.full((h.N + 1, S.NX), np.nan))
            # large slacks in a row at a tunnel, or a QP that fails right after them: the rows cannot be met
            slack_limit = scenario.constraints.stuck_slack
            high = stats.max_geometry_slack > slack_limit
            if high:
                worst = stats.worst_tunnel
            stuck = stuck + 1 if high or (stuck and stats.fault) else 0
            if stuck >= scenario.constraints.stuck_steps:  # the rows cannot be met: stop in front if that is safe
                before = mpc.ocp.passages
                done = block_if_stop_is_clear(mpc, scenario, params, worst, x, t, stuck)
                messages.append(f"step {k} (t = {t:.2f} s): tunnel {worst} {done}")
                if done.startswith("blocked") and worst not in retried:
                    retry = (worst, before)
                stuck = 0
            elif retry is not None and at_rest_at_stop_point(mpc, scenario, x):
                messages.append(f"step {k} (t = {t:.2f} s): tunnel {retry[0]} " + retry_passage_from_rest(
                    mpc, scenario, retry[1], x, t))
                retried.add(retry[0])
                retry = None
            if stats.fault:
                consecutive += 1
                messages.append(f"step {k} (t = {t:.2f} s): {stats.fault}")
            else:
                consecutive = 0
            try:
                fine = plant.advance(x, u, u_previous, latency_steps) if latency_steps else plant.advance(x, u)
            except PlantFailure as exc:  # the flight ends here; what was flown is kept
                status = f"diverged: step {k} (t = {t:.2f} s): {exc}"
                break
            u_previous = u
            x = plant.renormalize(fine[-1])
            fine = np.vstack([fine[:-1], x])  # the plant goes on from x: the fine sample at t_{k+1} is x_{k+1} exactly
            fine_t.append(t + plant.step * np.arange(1, plant.substeps + 1))
            fine_x.append(fine)
            ts.append(t + h.dt)
            xs.append(x)
            us.append(u)
            bar.update(1)
            if not np.all(np.isfinite(x)):
                status = "diverged: the plant state is not finite"
                break
            if consecutive >= scenario.solver.max_consecutive_faults:
                status = f"stopped: {consecutive} consecutive solver faults"
                break
    bar.close()
    n = len(us)
    if mpc.ocp.blocked and status == "completed":
        status = "blocked: " + "; ".join(p.reason for p in mpc.ocp.blocked)

    def col(name):
        return np.array([getattr(s, name) for s in stats_list[:n]], dtype=float)

    return Trajectory(
        t=np.array(ts[:n + 1]), x=np.array(xs[:n + 1]), u=np.array(us).reshape(n, S.NU),
        t_fine=np.concatenate(fine_t[:n + 1]), x_fine=np.concatenate(fine_x[:n + 1]),
        solve_time=col("total"), linearize_time=col("linearize"), assemble_time=col("assemble"), qp_time=col("qp"),
        qp_iterations=col("qp_iterations").astype(int), sqp_iterations=col("sqp_iterations").astype(int),
        qp_fallbacks=col("qp_fallbacks").astype(int), max_slack=col("max_slack"),
        max_geometry_slack=col("max_geometry_slack"), kkt_residual=col("kkt_residual"),
        converged=col("converged").astype(bool), line_search_failed=col("line_search_failed").astype(bool),
        preparation_time=col("preparation"),
        feedback_time=col("feedback"),
        feedback_sensitivity=np.array([s.feedback_path == "sensitivity" for s in stats_list[:n]], dtype=bool),
        qp_solved=np.array([not s.fault for s in stats_list[:n]], dtype=bool),
        fault=np.array([bool(s.fault) for s in stats_list[:n]], dtype=bool),
        predicted_x=np.array(predicted[:n]).reshape(n, h.N + 1, S.NX), status=status, fault_messages=tuple(messages),
        disturbance_estimate=np.array(disturbances[:n]).reshape(n, S.ND),
        plate_backoff=np.array(backoffs[:n]).reshape(n, 2), u_before=estimator.sent_inputs[0].copy())


def block_if_stop_is_clear(mpc, scenario: Scenario, params: PhysicalParams, index: int, x: np.ndarray, t: float,
                           steps: int) -> str:
    """Block tunnel ``index`` during the run (its rows' slacks persisted for ``steps`` steps) only when the stop in
    front of it is itself clear: the plan converged for the stop point (`Transcription.block`, then the solver's
    ``replan`` from ``x`` at ``t`` s) keeps every body at least the rows' margin from every plate at its nodes, to
    within ``stuck_slack``, the tolerance to which the stuck rule calls rows met (`geometry.clearances`). Otherwise
    (the system is inside the footprint, or too fast to stop short of it) blocking would drive it into the plates:
    the block is undone, the previous plan flies on, and the tunnel's rows stay those of a passage. Returns what was
    done, for the run's messages."""
    c, dt = scenario.constraints, scenario.horizon.dt
    why = f"constraints not met (geometry slack above {c.stuck_slack * 100:.1f} cm for {steps} steps)"
    passages, plan = mpc.ocp.passages, None if mpc.iterate is None else mpc.iterate.copy()
    mpc.ocp.block(index, x[S.X_L], t, why)
    stats = mpc.replan(x, t + dt)  # the next step starts from a plan converged for the stop point
    clearance = -np.inf
    if mpc.iterate is not None and not stats.fault:
        times = t + dt * np.arange(len(mpc.iterate.xs))
        clear = clearances(mpc.iterate.xs, list(scenario.tunnels), params, times)
        clearance = float(min(np.min(clear[name]) for name in BODIES))
    if clearance >= c.margin - c.stuck_slack:
        return f"blocked: {why}"
    mpc.ocp.set_passages(passages)
    mpc.restore_plan(plan)
    return (f"kept as a passage: {why}, but the plan to stop in front of it comes {clearance * 100:.1f} cm from a "
            f"plate (inside it, or too fast to stop short)")


def at_rest_at_stop_point(mpc, scenario: Scenario, x: np.ndarray) -> bool:
    """The load within ``[solver] goal_tolerance`` of the goal the OCP aims at (a blocked tunnel's stop point), and
    so slow that it would not leave that ball within a horizon (|v_L| N dt <= goal_tolerance)."""
    tolerance, h = scenario.solver.goal_tolerance, scenario.horizon
    return bool(np.linalg.norm(x[S.X_L] - mpc.ocp.goal_position) <= tolerance
                and np.linalg.norm(x[S.V_L]) * h.N * h.dt <= tolerance)


def retry_passage_from_rest(mpc, scenario: Scenario, passages: tuple, x: np.ndarray, t: float) -> str:
    """Try once more a tunnel blocked during the run, now that the vehicle has come to rest at its stop point: the
    slacks that blocked it can come from the approach rather than from the geometry (campaign case 29: at 4 m/s
    through a first tunnel, the plan could not climb 0.34 m in the 1.9 m before the second in time, and the rows of
    the second kept 1-2.7 cm of slack for 10 steps; with the block lifted the same flight passes, 0.49 cm from the
    plates by Drake). The passage (``passages``, as before the block) is kept only when the plan converged from rest
    (the solver's ``replan`` from ``x`` at ``t`` s) meets its rows, geometry slack within ``stuck_slack``; otherwise
    the block and its plan are restored, for good. Returns what was done, for the run's messages."""
    c, dt = scenario.constraints, scenario.horizon.dt
    blocked, plan = mpc.ocp.passages, None if mpc.iterate is None else mpc.iterate.copy()
    mpc.ocp.set_passages(passages)
    stats = mpc.replan(x, t + dt)
    if mpc.iterate is not None and not stats.fault and stats.max_geometry_slack <= c.stuck_slack:
        return "retried from rest at its stop point: a passage again (the plan from rest meets its rows)"
    mpc.ocp.set_passages(blocked)
    mpc.restore_plan(plan)
    return (f"retried from rest at its stop point: still blocked (the plan from rest keeps "
            f"{stats.max_geometry_slack * 100:.1f} cm of geometry slack)")


def summarize(traj: Trajectory, params: PhysicalParams, scenario: Scenario) -> RunSummary:
    """The run's summary: goal reached, final error, clearances, ranges, solve times, faults (no plant, parameters
    or solver: `plan` adds them)."""
    goal = scenario.goal_load_position
    final_error = float(np.linalg.norm(traj.x[-1, S.X_L] - goal))
    clear = clearances(traj.x_fine, list(scenario.tunnels), params, traj.t_fine)
    per_body = {name: float(np.min(clear[name])) if np.isfinite(np.min(clear[name])) else None for name in BODIES}
    finite = [v for v in per_body.values() if v is not None]
    min_clearance = min(finite) if finite else None
    cover_bound = (float(np.min(disc_cover_clearance_bound(traj.x_fine, list(scenario.tunnels), params, traj.t_fine)))
                   if scenario.tunnels else None)
    reached = bool(final_error <= scenario.solver.goal_tolerance and traj.status == "completed")
    u = traj.u
    tilt = S.tilt_angle(traj.x_fine)
    solve_ms = traj.solve_time * 1e3
    return RunSummary(
        scenario=scenario.name,
        status=traj.status,
        reached=reached,
        final_error_m=final_error,
        collision_free=bool((min_clearance is None or min_clearance > 0.0)
                            and (cover_bound is None or cover_bound > 0.0)),
        min_clearance_m=min_clearance,
        min_clearance_per_body_m=per_body,
        cable_length_range_m=(float(traj.x_fine[:, S.L].min()), float(traj.x_fine[:, S.L].max())),
        max_tilt_rad=float(tilt.max()),
        input_ranges={name: (float(u[:, i].min()), float(u[:, i].max())) if len(u) else (None, None)
                      for i, name in enumerate(("f", "M_x", "M_y", "M_z", "tau"))},
        inputs_within_bounds=_inputs_within_bounds(u, scenario),
        solve_time_ms=SolveTimes(mean=float(solve_ms.mean()) if len(solve_ms) else None,
                                 median=float(np.median(solve_ms)) if len(solve_ms) else None,
                                 max=float(solve_ms.max()) if len(solve_ms) else None),
        faults=int(traj.fault.sum()),
        qp_fallbacks=int(traj.qp_fallbacks.sum()),
        **_tension_summary(traj, params, scenario),
        max_slack=_largest(traj.max_slack),
        max_geometry_slack_m=_largest(traj.max_geometry_slack),
        quadrotor_cover_clearance_bound_m=cover_bound,
        **_convergence_summary(traj),
        fault_messages=tuple(traj.fault_messages[:20]),
        steps=len(u),
        horizon=HorizonSummary(N=scenario.horizon.N, dt=scenario.horizon.dt),
    )


def _largest(values: np.ndarray | None) -> float:
    return float(values.max()) if values is not None and values.size else 0.0


def _tension_summary(traj: Trajectory, params: PhysicalParams, scenario: Scenario) -> dict:
    """``min_tension_N`` at every fine (1 ms) sample and ``taut``: `verify`'s computation (`flight_tension`: the
    plant's parameters and tension model, the input latency) and criterion."""
    if not len(traj.u):
        return {"min_tension_N": None, "taut": True}  # no interval: nothing could go slack
    report = flight_tension(traj.t, traj.x, traj.u, traj.t_fine, traj.x_fine, traj.u_before, params, scenario)
    return {"min_tension_N": report.min_tension, "taut": report.taut}


def _convergence_summary(traj: Trajectory) -> dict:
    """Full SQP: steps that did not converge (KKT residual over tolerance) or whose line search failed."""
    if traj.kkt_residual is None or not np.any(np.isfinite(traj.kkt_residual)):
        return {}
    return {"sqp_unconverged_steps": int(np.sum(~traj.converged)),
            "sqp_line_search_failures": int(np.sum(traj.line_search_failed)),
            "max_kkt_residual": float(np.nanmax(traj.kkt_residual))}


def _inputs_within_bounds(u: np.ndarray, scenario: Scenario, tol: float = 1e-6) -> bool:
    b = scenario.bounds
    if not len(u):
        return True
    return bool(np.all(u[:, S.THRUST] >= b.thrust[0] - tol) and np.all(u[:, S.THRUST] <= b.thrust[1] + tol)
                and np.all(np.abs(u[:, S.MOMENT]) <= b.moment + tol)
                and np.all(np.abs(u[:, S.TAU]) <= b.pulley_torque + tol))


def plan(scenario: Scenario, out: str | Path | None = None, params: PhysicalParams | None = None, *,
         solver: str = DEFAULT_SOLVER, progress: bool = False, plant=None) -> tuple[Trajectory, RunSummary]:
    """Closed-loop run of ``scenario``; with ``out`` writes the run directory there
    (`pulley_verify.run_record.write_run`).

    The plant defaults to the one ``scenario.plant`` names (`pulley_verify.plant.make_plant`)."""
    params = params or load_params()
    plant = plant or make_plant(params, scenario)
    traj = run_mpc(params, scenario, solver=solver, progress=progress, plant=plant)
    summary = dataclasses.replace(summarize(traj, params, scenario), plant=describe_plant(plant), params=params,
                                  solver=solver)
    if out is not None:
        with DeferredInterrupt():  # a Ctrl-C while writing lets the writes finish
            write_run(out, scenario, traj, summary)
    return traj, summary
