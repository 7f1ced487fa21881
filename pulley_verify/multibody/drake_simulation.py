"""Drake diagrams that fly the `DrakeModel` plant under the paper's input u = [f, M, tau].

`PaperInputAdapter` turns u into what the plant takes (an external spatial force on the quadrotor and the pulley's
generalized force); `simulate_open_loop` runs an error-controlled Drake `Simulator` under a given u(t).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ExternallyAppliedSpatialForce
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from pulley_verify import state as S
from pulley_verify.multibody.drake_model import DrakeModel


class PaperInputAdapter(LeafSystem):
    """Input port ``u`` (5) and the plant's body poses in; the plant's spatial forces and actuation out."""

    def __init__(self, model: DrakeModel) -> None:
        super().__init__()
        self._model = model
        self._quadrotor_index = int(model.quadrotor.index())
        self.u_port = self.DeclareVectorInputPort("u", S.NU)
        self.poses_port = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareAbstractOutputPort("spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
                                       self._calc_forces)
        self.DeclareVectorOutputPort("actuation", 1, self._calc_actuation)

    def _calc_forces(self, context, output) -> None:
        u = self.u_port.Eval(context)
        rotation = self.poses_port.Eval(context)[self._quadrotor_index].rotation()
        output.set_value([self._model.wrench_from_rotation(rotation.matrix(), u)])

    def _calc_actuation(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._model.generalized_actuation(self.u_port.Eval(context)))


class TimeFunctionSource(LeafSystem):
    """A vector source whose output is ``function(t)``."""

    def __init__(self, function: Callable[[float], np.ndarray], size: int) -> None:
        super().__init__()
        self._function = function
        self.DeclareVectorOutputPort("y", size, lambda context, out: out.SetFromVector(
            self._function(context.get_time())))


def build_plant_diagram(model: DrakeModel, source: LeafSystem):
    """Diagram of ``model.plant`` driven by ``source``'s ``u`` output through a `PaperInputAdapter`."""
    builder = DiagramBuilder()
    plant = builder.AddSystem(model.plant)
    adapter = builder.AddSystem(PaperInputAdapter(model))
    builder.AddSystem(source)
    builder.Connect(source.get_output_port(0), adapter.u_port)
    builder.Connect(plant.get_body_poses_output_port(), adapter.poses_port)
    builder.Connect(adapter.GetOutputPort("spatial_forces"), plant.get_applied_spatial_force_input_port())
    builder.Connect(adapter.GetOutputPort("actuation"), plant.get_actuation_input_port())
    return builder.Build()


def simulate_open_loop(model: DrakeModel, u_of_t: Callable[[float], np.ndarray], x0: np.ndarray,
                       times: np.ndarray, accuracy: float = 1e-10) -> np.ndarray:
    """Paper states (len(times), 20) of Drake's `Simulator` from ``x0`` under ``u_of_t``.

    Error-controlled RK5 with target accuracy ``accuracy``.

    The plant must not yet be in a diagram (a `DrakeModel` owns a fresh one).
    """
    diagram = build_plant_diagram(model, TimeFunctionSource(u_of_t, S.NU))
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = model.plant.GetMyMutableContextFromRoot(context)
    model.set_state(plant_context, x0)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta5", 0.01)
    integrator.set_target_accuracy(accuracy)
    simulator.Initialize()
    out = np.empty((len(times), S.NX))
    for k, t in enumerate(times):
        if t > context.get_time():
            simulator.AdvanceTo(float(t))
        out[k] = model.paper_state(plant_context)
    return out
