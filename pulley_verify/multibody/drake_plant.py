"""Drake plants the closed-loop MPC can fly, with the interface of `pulley_verify.plant.ClosedFormPlant`.

`advance(x, u)` writes the paper's state x into the plant, holds u (zero-order hold) for one MPC interval dt and
returns the states at every ``step`` (s) of it; one `Simulator` and one context are built once and reused, only the
state, the time (reset to 0) and the fixed input value change per interval. So the MPC is a discrete controller with
period dt around a Drake plant.

The input u reaches the plant through Drake's own (C++) systems when the model's wrench is linear in u and fixed in
the quadrotor's body (both models here; checked at a random attitude and input when the plant is built): a
`MatrixGain` to six `Propeller` commands (a force and a moment along each body axis) and a `MatrixGain` to the
actuation, so no Python runs inside the integrator (measured about 2x faster replays than `PaperInputAdapter`,
which remains the fallback).

- `DrakePlant` ("drake"): the continuous `MultibodyPlant` of `DrakeModel` (the paper's model, built independently)
  under an error-controlled RK5 (`runge_kutta5`, target accuracy ``accuracy``);
- `HifiPlant` ("drake-hifi"): the discrete plant of `HifiModel` (rotating pulley, coupler constraint, SAP), its
  time step the plant step.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import Propeller, PropellerInfo
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import MatrixGain

from pulley_verify import state as S
from pulley_verify.dynamics import held_inputs
from pulley_verify.errors import PlantFailure
from pulley_verify.multibody.drake_model import DrakeModel
from pulley_verify.multibody.drake_simulation import PaperInputAdapter
from pulley_verify.multibody.hifi_model import HifiModel
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import plant_substeps

#: Default target accuracy of the continuous plant's RK5 (Drake's relative error measure per step).
DRAKE_ACCURACY = 1e-12
#: s: the smallest step the continuous plant's error control may take; below it Drake raises, which is a
#: `PlantFailure`. The smallest step over every replay of the committed runs in reports/runs was 6.5e-7 s; near the
#: cable joint's singularity (the cable along the body's x axis) the error control otherwise shrinks its step to
#: Drake's floor of 1e-14 s, which took one 60 ms interval more than 6 minutes before it failed (0.1-0.3 s now).
MINIMUM_STEP = 1e-10


def body_fixed_input_gains(model: DrakeModel, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """(6 x 5, n_a x 5) matrices taking u to the quadrotor's body-frame force and moment (one row per body axis) and
    to the plant's actuation, if ``model.wrench_from_rotation`` and ``model.generalized_actuation`` are linear in u
    and the wrench turns with the body (checked at a random attitude and input); None otherwise."""
    columns = [model.wrench_from_rotation(np.eye(3), e) for e in np.eye(S.NU)]
    wrench = np.array([np.concatenate([c.F_Bq_W.translational(), c.F_Bq_W.rotational()]) for c in columns]).T
    if any(np.any(c.p_BoBq_B != 0.0) for c in columns):
        return None
    actuation = np.array([model.generalized_actuation(e) for e in np.eye(S.NU)]).T
    rng = np.random.default_rng(seed)
    rotation = RotationMatrix(RollPitchYaw(rng.uniform(-np.pi, np.pi, 3))).matrix()
    u = rng.normal(size=S.NU)
    check = model.wrench_from_rotation(rotation, u).F_Bq_W
    body = wrench @ u
    scale = 1.0 + np.abs(body).max()
    if (np.abs(check.translational() - rotation @ body[:3]).max() > 1e-12 * scale
            or np.abs(check.rotational() - rotation @ body[3:]).max() > 1e-12 * scale
            or np.abs(model.generalized_actuation(u) - actuation @ u).max() > 1e-12 * scale):
        return None
    return wrench, actuation


class _SimulatedPlant:
    """A `DrakeModel` (or subclass) in a diagram with a `PaperInputAdapter`; u is the diagram's input port 0."""

    name = "drake"

    def __init__(self, model: DrakeModel, dt: float, step: float) -> None:
        self.model, self.params, self.dt, self.step = model, model.params, float(dt), float(step)
        self.substeps = plant_substeps(dt, step)
        builder = DiagramBuilder()
        plant = builder.AddSystem(model.plant)
        gains = body_fixed_input_gains(model)
        if gains is None:
            adapter = builder.AddSystem(PaperInputAdapter(model))
            builder.ExportInput(adapter.u_port, "u")
            builder.Connect(plant.get_body_poses_output_port(), adapter.poses_port)
            builder.Connect(adapter.GetOutputPort("spatial_forces"), plant.get_applied_spatial_force_input_port())
            builder.Connect(adapter.GetOutputPort("actuation"), plant.get_actuation_input_port())
        else:
            wrench_gain, actuation_gain = gains
            body = model.quadrotor.index()
            axes = [RotationMatrix(np.roll(np.eye(3), k, axis=1)) for k in (2, 1, 0)]  # body z -> x, y, z
            infos = ([PropellerInfo(body, RigidTransform(axis), 1.0, 0.0) for axis in axes]
                     + [PropellerInfo(body, RigidTransform(axis), 0.0, 1.0) for axis in axes])
            propellers = builder.AddSystem(Propeller(infos))
            to_commands = builder.AddSystem(MatrixGain(wrench_gain))
            to_actuation = builder.AddSystem(MatrixGain(actuation_gain))
            builder.ExportInput(to_commands.get_input_port(), "u")
            builder.ConnectInput("u", to_actuation.get_input_port())
            builder.Connect(to_commands.get_output_port(), propellers.get_command_input_port())
            builder.Connect(plant.get_body_poses_output_port(), propellers.get_body_poses_input_port())
            builder.Connect(propellers.get_spatial_forces_output_port(), plant.get_applied_spatial_force_input_port())
            builder.Connect(to_actuation.get_output_port(), plant.get_actuation_input_port())
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.plant_context = model.plant.GetMyMutableContextFromRoot(self.context)
        self._u_port = self.diagram.get_input_port(0)

    def _start(self, x: np.ndarray, u: np.ndarray) -> None:
        self.context.SetTime(0.0)
        self.model.set_state(self.plant_context, np.asarray(x, dtype=float))
        self._u_port.FixValue(self.context, np.asarray(u, dtype=float))
        self.simulator.Initialize()

    def advance(self, x: np.ndarray, u: np.ndarray, previous: np.ndarray | None = None,
                latency_steps: int = 0) -> np.ndarray:
        """States (substeps, 20) at step, 2 step, ..., dt after ``x`` under ``u`` (after ``previous`` for the first
        ``latency_steps`` steps: an input latency)."""
        inputs = held_inputs(u, previous, latency_steps, self.substeps)
        self._start(x, inputs[0])
        out = np.empty((self.substeps, S.NX))
        for i in range(self.substeps):
            if i == latency_steps and latency_steps:
                self._u_port.FixValue(self.context, inputs[i])
            self._advance_to((i + 1) * self.step)
            out[i] = self.model.paper_state(self.plant_context)
        return out

    def advance_to(self, x: np.ndarray, u: np.ndarray, duration: float) -> np.ndarray:
        """The state (20,) ``duration`` (s) after ``x`` under constant ``u``, without stops in between."""
        self._start(x, u)
        self._advance_to(float(duration))
        return self.model.paper_state(self.plant_context)

    def _advance_to(self, t: float) -> None:
        """Simulate to ``t`` (s); Drake's failure to get there (its integrator or discrete solver giving up, or a
        non-finite force) is a `PlantFailure`."""
        try:
            self.simulator.AdvanceTo(t)
        except RuntimeError as exc:
            reached = self.context.get_time()
            raise PlantFailure(f"the {self.name} plant failed at {reached:.4f} s into the step: "
                               f"{' '.join(str(exc).split())[:300]}") from exc

    def renormalize(self, x: np.ndarray) -> np.ndarray:
        """The state with p projected to the unit sphere and omega normal to it (a no-op up to round-off here)."""
        return S.project_cable(x)

    def describe(self) -> dict:
        """JSON-ready description of the plant."""
        return {"name": self.name, "step_s": self.step, "m_L": self.params.m_L, "I_p": self.params.I_p}


class DrakePlant(_SimulatedPlant):
    """The continuous Drake plant (the paper's model), RK5 with error control at ``accuracy``, its steps at least
    MINIMUM_STEP."""

    name = "drake"

    def __init__(self, params: PhysicalParams, dt: float, step: float, *, accuracy: float = DRAKE_ACCURACY) -> None:
        super().__init__(DrakeModel(params), dt, step)
        self.accuracy = float(accuracy)
        integrator = ResetIntegratorFromFlags(self.simulator, "runge_kutta5", float(dt))
        integrator.set_target_accuracy(self.accuracy)
        integrator.set_requested_minimum_step_size(MINIMUM_STEP)
        integrator.set_throw_on_minimum_step_size_violation(True)

    def describe(self) -> dict:
        return {**super().describe(), "integrator": "runge_kutta5", "accuracy": self.accuracy}


class HifiPlant(_SimulatedPlant):
    """The discrete plant with a rotating pulley (`HifiModel`), time step = ``step``."""

    name = "drake-hifi"

    def __init__(self, params: PhysicalParams, dt: float, step: float, **model_options) -> None:
        super().__init__(HifiModel(params, time_step=step, **model_options), dt, step)

    def advance_to(self, x: np.ndarray, u: np.ndarray, duration: float) -> np.ndarray:
        """The state (20,) after the whole number of time steps nearest ``duration`` (s): a discrete plant stops only
        at its steps, and a duration a rounding error short of one would lose the last."""
        return super().advance_to(x, u, round(float(duration) / self.step) * self.step)

    def describe(self) -> dict:
        return {**super().describe(), "discrete_solver": "sap", "rotor_mass_kg": self.model.rotor_mass}
