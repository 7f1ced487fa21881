"""The MPC as a Drake `LeafSystem` with a periodic discrete update, in one Diagram with the continuous plant.

`MpcController` reads the plant's state (q, v) every dt, turns it into the paper's state with the plant's own
kinematics, runs one solver step and holds the input in its discrete state until the next update: a discrete
controller around a continuous plant, simulated by one `Simulator` over the whole flight. `fly_diagram` records
the run in the layout `verify` reads. (The interface-based `DrakePlant` under `run_mpc` flies the same loop; a test
checks that the two agree.)
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from pulley_verify import state as S
from pulley_verify.multibody.drake_model import DrakeModel
from pulley_verify.multibody.drake_plant import DRAKE_ACCURACY
from pulley_verify.multibody.drake_simulation import PaperInputAdapter
from pulley_verify.estimator import StateEstimator
from pulley_verify.ocp.solver import SOLVERS
from pulley_verify.params import PhysicalParams
from pulley_verify.plant import plant_params
from pulley_verify.scenario import Scenario


class MpcController(LeafSystem):
    """Input ``plant_state`` (q, v); discrete state and output ``u`` (5), updated every ``dt`` from t = 0."""

    def __init__(self, solver, model: DrakeModel, dt: float, u_initial: np.ndarray, estimator=None) -> None:
        super().__init__()
        self._solver, self._model, self._estimator = solver, model, estimator
        self._nq = model.plant.num_positions()
        self.state_port = self.DeclareVectorInputPort("plant_state", model.plant.num_multibody_states())
        held = self.DeclareDiscreteState(np.asarray(u_initial, dtype=float))
        self.u_port = self.DeclareStateOutputPort("u", held)
        self.DeclarePeriodicDiscreteUpdateEvent(dt, 0.0, self._update)
        self.times: list[float] = []
        self.states: list[np.ndarray] = []
        self.inputs: list[np.ndarray] = []
        self.stats: list = []

    def _update(self, context, discrete_state) -> None:
        qv = self.state_port.Eval(context)
        x = self._model.from_qv(qv[:self._nq], qv[self._nq:])
        x0 = x
        if self._estimator is not None:  # the offset-free MPC's estimate, as `pulley_verify.mpc.run_mpc` uses it
            estimate = self._estimator.estimate(x)
            if self._estimator.enabled:
                self._solver.ocp.set_disturbance(estimate.disturbance)
            x0 = estimate.x0
        u, stats = self._solver.step(x0, context.get_time())
        if self._estimator is not None:
            self._estimator.sent(u)
        discrete_state.get_mutable_vector(0).SetFromVector(u)
        self.times.append(context.get_time())
        self.states.append(x)
        self.inputs.append(np.asarray(u, dtype=float).copy())
        self.stats.append(stats)


def fly_diagram(params: PhysicalParams, scenario: Scenario, *, solver: str = "rti",
                accuracy: float = DRAKE_ACCURACY):
    """Closed loop of ``scenario`` as one Diagram (continuous plant of `plant_params`, MPC of ``params``).

    Returns the `pulley_verify.verify.Recorded` arrays (states every dt, fine states every plant step) and the
    solver's per-step stats.
    """
    from pulley_verify.verify.run_dir import Recorded

    dt, step = scenario.horizon.dt, scenario.plant.step
    steps = round(scenario.duration / dt)
    model = DrakeModel(plant_params(params, scenario))
    builder = DiagramBuilder()
    plant = builder.AddSystem(model.plant)
    adapter = builder.AddSystem(PaperInputAdapter(model))
    if scenario.measurement.input_latency or not scenario.measurement.exact:
        raise ValueError("fly_diagram measures the plant's state exactly, without delay or input latency")
    mpc = SOLVERS[solver](params, scenario)
    estimator = StateEstimator(params, scenario, mpc.ocp.u_des())
    controller = builder.AddSystem(MpcController(mpc, model, dt, np.zeros(S.NU), estimator))
    builder.Connect(plant.get_state_output_port(), controller.state_port)
    builder.Connect(controller.u_port, adapter.u_port)
    builder.Connect(plant.get_body_poses_output_port(), adapter.poses_port)
    builder.Connect(adapter.GetOutputPort("spatial_forces"), plant.get_applied_spatial_force_input_port())
    builder.Connect(adapter.GetOutputPort("actuation"), plant.get_actuation_input_port())
    logger = LogVectorOutput(plant.get_state_output_port(), builder, publish_period=step)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    x0 = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    model.set_state(plant.GetMyMutableContextFromRoot(context), x0)
    ResetIntegratorFromFlags(simulator, "runge_kutta5", dt).set_target_accuracy(accuracy)
    simulator.Initialize()
    simulator.AdvanceTo(steps * dt)
    log = logger.FindLog(context)
    nq = plant.num_positions()
    fine = np.array([model.from_qv(qv[:nq], qv[nq:]) for qv in log.data().T])
    x_end = model.paper_state(plant.GetMyContextFromRoot(context))
    n = len(controller.inputs[:steps])
    t = dt * np.arange(n + 1)
    t_fine = log.sample_times()
    keep = t_fine <= t[-1] + 1e-9
    recorded = Recorded(t=t, x=np.array([*controller.states[:n], x_end]), u=np.array(controller.inputs[:n]),
                        t_fine=t_fine[keep], x_fine=fine[keep])
    return recorded, controller.stats[:n]
