"""The closed loop as one Drake Diagram: the MPC as a `LeafSystem` with a periodic update, the continuous plant.

`MpcController` reads the plant's state (q, v) every dt, turns it into the paper's state with the plant's own
kinematics, measures it through the scenario's `pulley_verify.sensor.Sensor` (noise, a delay of whole steps), runs
one solver step and holds the input in its discrete state until the next update: a discrete controller around a
continuous plant, simulated by one `Simulator` over the whole flight. With an input latency the input computed at
t_k is kept pending and reaches the plant at t_k + latency, by a second periodic event with that offset. Its log
(time, measured state, input, step statistics per update) is abstract state in the Context, and the plant's fine
states go through Drake's `LogVectorOutput`, so two runs, or a cloned context, never mix their records.
`fly_diagram` returns the run as a `Trajectory`, the layout `verify` reads. (The interface-based `DrakePlant` under
`pulley_verify.mpc.run_mpc` flies the same loop; a test checks that the two agree.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import Value
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from pulley_verify import state as S
from pulley_verify.estimator import StateEstimator
from pulley_verify.multibody.drake_model import DrakeModel
from pulley_verify.multibody.drake_plant import DRAKE_ACCURACY
from pulley_verify.multibody.drake_simulation import PaperInputAdapter
from pulley_verify.ocp.solver import DEFAULT_SOLVER, SOLVERS, StepStats
from pulley_verify.params import PhysicalParams
from pulley_verify.plant import plant_params
from pulley_verify.run_record import Trajectory
from pulley_verify.scenario import Scenario
from pulley_verify.sensor import Sensor


@dataclass(frozen=True)
class ControllerUpdate:
    """One periodic update of `MpcController`: when, what it measured, what it applied, how the step went."""

    t: float  #: s
    x: np.ndarray  #: (20,) the paper's state of the plant at t
    u: np.ndarray  #: (5,) the input held from t to t + dt
    stats: StepStats


class MpcController(LeafSystem):
    """Input ``plant_state`` (q, v); discrete state and output ``u`` (5), updated every ``dt`` from t = 0; the log
    of updates (a tuple of `ControllerUpdate`) in abstract state, read with `updates`."""

    def __init__(self, solver, model: DrakeModel, dt: float, u_initial: np.ndarray, estimator=None,
                 sensor: Sensor | None = None, input_latency: float = 0.0) -> None:
        """``estimator``: the offset-free MPC's `pulley_verify.estimator.StateEstimator`; ``sensor``: the
        measurement (default: the exact state); ``input_latency`` (s, in [0, dt)): the input computed at t_k is
        applied from t_k + latency, ``u_initial`` before the first one. The estimator and the sensor keep their state
        themselves, outside the context: one controller flies one run."""
        super().__init__()
        if not 0.0 <= input_latency < dt:
            raise ValueError(f"input_latency must be in [0, dt = {dt}) s, not {input_latency}")
        self._solver, self._model, self._estimator, self._sensor = solver, model, estimator, sensor
        self._latency = float(input_latency)
        self._nq = model.plant.num_positions()
        self.state_port = self.DeclareVectorInputPort("plant_state", model.plant.num_multibody_states())
        self._held = self.DeclareDiscreteState(np.asarray(u_initial, dtype=float))
        self._pending = self.DeclareDiscreteState(np.asarray(u_initial, dtype=float))  #: computed, not yet applied
        self._log = self.DeclareAbstractState(Value[object](()))
        self.u_port = self.DeclareStateOutputPort("u", self._held)
        self.DeclarePeriodicUnrestrictedUpdateEvent(dt, 0.0, self._update)
        if self._latency > 0.0:
            self.DeclarePeriodicDiscreteUpdateEvent(dt, self._latency, self._apply)

    def _apply(self, context, discrete_state) -> None:
        """At t_k + latency: the input computed at t_k reaches the plant."""
        discrete_state.get_mutable_vector(self._held).SetFromVector(
            context.get_discrete_state(self._pending).get_value())

    def _update(self, context, state) -> None:
        qv = self.state_port.Eval(context)
        x = self._model.from_qv(qv[:self._nq], qv[self._nq:])
        x0 = self._sensor(x) if self._sensor is not None else x
        if self._estimator is not None:  # the offset-free MPC's estimate, as `pulley_verify.mpc.run_mpc` uses it
            estimate = self._estimator.estimate(x0)
            if self._estimator.enabled:
                self._solver.ocp.set_disturbance(estimate.disturbance)
                self._solver.ocp.set_backoff(estimate.backoff)  # the plate rows' tightening for the estimate's spread
            x0 = estimate.x0
        # the horizon starts when the input reaches the plant, as in `pulley_verify.mpc.run_mpc`
        u, stats = self._solver.step(x0, context.get_time() + self._latency)
        u = np.asarray(u, dtype=float).copy()
        if self._estimator is not None:
            self._estimator.sent(u)
        target = self._pending if self._latency > 0.0 else self._held
        state.get_mutable_discrete_state(target).SetFromVector(u)
        log = context.get_abstract_state(self._log).get_value()
        state.get_mutable_abstract_state(self._log).set_value((*log, ControllerUpdate(context.get_time(), x, u,
                                                                                      stats)))

    def updates(self, context) -> tuple[ControllerUpdate, ...]:
        """The updates recorded in ``context`` (this system's), oldest first."""
        return context.get_abstract_state(self._log).get_value()


@dataclass(frozen=True)
class ClosedLoopDiagram:
    """The built Diagram and the systems in it a run reads."""

    diagram: object  #: pydrake Diagram
    model: DrakeModel
    controller: MpcController
    logger: object  #: the `VectorLogSink` of the plant's state, every plant step


def build_closed_loop_diagram(params: PhysicalParams, scenario: Scenario, *,
                              solver: str = DEFAULT_SOLVER) -> ClosedLoopDiagram:
    """The closed loop of ``scenario`` as one Diagram: continuous plant of `plant_params`, MPC of ``params``."""
    model = DrakeModel(plant_params(params, scenario))
    builder = DiagramBuilder()
    plant = builder.AddSystem(model.plant)
    adapter = builder.AddSystem(PaperInputAdapter(model))
    mpc = SOLVERS[solver](params, scenario)
    mpc.start_plan(S.hanging_state(scenario.start_load_position, scenario.start_cable_length))  # as run_mpc does
    u_initial = mpc.ocp.u_des()  # held until the first input arrives, as run_mpc does
    controller = builder.AddSystem(MpcController(mpc, model, scenario.horizon.dt, u_initial,
                                                 StateEstimator(params, scenario, u_initial),
                                                 Sensor(scenario.measurement), scenario.measurement.input_latency))
    builder.Connect(plant.get_state_output_port(), controller.state_port)
    builder.Connect(controller.u_port, adapter.u_port)
    builder.Connect(plant.get_body_poses_output_port(), adapter.poses_port)
    builder.Connect(adapter.GetOutputPort("spatial_forces"), plant.get_applied_spatial_force_input_port())
    builder.Connect(adapter.GetOutputPort("actuation"), plant.get_actuation_input_port())
    logger = LogVectorOutput(plant.get_state_output_port(), builder, publish_period=scenario.plant.step)
    return ClosedLoopDiagram(diagram=builder.Build(), model=model, controller=controller, logger=logger)


def fly_diagram(params: PhysicalParams, scenario: Scenario, *, solver: str = DEFAULT_SOLVER,
                accuracy: float = DRAKE_ACCURACY) -> tuple[Trajectory, list[StepStats]]:
    """Closed loop of ``scenario`` flown by one `Simulator` of `build_closed_loop_diagram`.

    Returns the `Trajectory` (states every dt, fine states every plant step; no per-step arrays) and the solver's
    per-step stats.
    """
    dt = scenario.horizon.dt
    steps = round(scenario.duration / dt)
    loop = build_closed_loop_diagram(params, scenario, solver=solver)
    model, plant = loop.model, loop.model.plant
    simulator = Simulator(loop.diagram)
    context = simulator.get_mutable_context()
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    model.set_state(plant.GetMyMutableContextFromRoot(context), x0)
    ResetIntegratorFromFlags(simulator, "runge_kutta5", dt).set_target_accuracy(accuracy)
    simulator.Initialize()
    simulator.AdvanceTo(steps * dt)
    log = loop.logger.FindLog(context)
    nq = plant.num_positions()
    fine = np.array([model.from_qv(qv[:nq], qv[nq:]) for qv in log.data().T])
    x_end = model.paper_state(plant.GetMyContextFromRoot(context))
    updates = loop.controller.updates(loop.controller.GetMyContextFromRoot(context))[:steps]
    n = len(updates)
    t = dt * np.arange(n + 1)
    t_fine = log.sample_times()
    keep = t_fine <= t[-1] + 1e-9
    trajectory = Trajectory(t=t, x=np.array([*(e.x for e in updates), x_end]), u=np.array([e.u for e in updates]),
                            t_fine=t_fine[keep], x_fine=fine[keep])
    return trajectory, [e.stats for e in updates]
