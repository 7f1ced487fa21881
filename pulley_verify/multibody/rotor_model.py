"""The exact rotor model (`pulley_verify.dynamics.exact_rotor_accelerations`) from multibody models, to check it.

Both hold the body of `HifiModel`: the pulley a rotor body on a revolute joint about e_p at the quadrotor's centre
of mass, driven by the motor torque (its reaction internal), but without the coupler constraint L = r theta. The
constraint is eliminated instead by the velocity map v = G v_r (theta' = L'/r, G constant): with the mass matrix
M(q), the bias C(q, v) v and the generalized forces Q (gravity, thrust and moment on the body, the disturbance's load
force, motor torque on the shaft),

    G^T M G v_r' = G^T (Q - C(q, v) v),   v' = G v_r'

(the reduced equations of the constrained system: G spans the admissible velocities, and G^T annihilates the
constraint force). Drake gives M, C v and Q by CalcMassMatrix, CalcBiasTerm, CalcGravityGeneralizedForces and
CalcGeneralizedForces; Pinocchio by crba and rnea (with the external forces).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import MultibodyForces

from pulley_verify import state as S
from pulley_verify.multibody.drake_model import DrakeModel
from pulley_verify.multibody.hifi_model import PULLEY_JOINT, ROTOR_MASS, add_rotor_system, rotor_inertia
from pulley_verify.multibody.pinocchio_model import PinocchioModel
from pulley_verify.params import PhysicalParams


def coupler_velocity_map(nv: int, length_v: int, shaft_v: int, r: float) -> np.ndarray:
    """G (nv, nv - 1): the admissible generalized velocities v = G v_r of L = r theta (theta' = L' / r)."""
    keep = [i for i in range(nv) if i != shaft_v]
    g = np.zeros((nv, nv - 1))
    for column, i in enumerate(keep):
        g[i, column] = 1.0
    g[shaft_v, keep.index(length_v)] = 1.0 / r
    return g


def reduced_accelerations(mass: np.ndarray, forces: np.ndarray, g: np.ndarray) -> np.ndarray:
    """v' = G (G^T M G)^-1 G^T (Q - C v), with ``forces`` = Q - C v (nv,)."""
    return g @ np.linalg.solve(g.T @ mass @ g, g.T @ forces)


class RotorDrakeModel(DrakeModel):
    """A continuous Drake plant with the rotor on a joint; `xdot` by the coupler's velocity map."""

    def __init__(self, params: PhysicalParams, rotor_mass: float = ROTOR_MASS) -> None:
        plant = MultibodyPlant(0.0)
        self.shaft = add_rotor_system(plant, params, rotor_mass)
        plant.Finalize()
        super().__init__(params, plant)
        self.map = coupler_velocity_map(plant.num_velocities(), self.length.velocity_start(),
                                        self.shaft.velocity_start(), params.r)

    def set_state(self, context, x: np.ndarray) -> None:
        """The paper's state, with the pulley at theta = L / r, theta' = L' / r."""
        super().set_state(context, x)
        self.shaft.set_angle(context, x[S.L] / self.params.r)
        self.shaft.set_angular_rate(context, x[S.LDOT] / self.params.r)

    def xdot(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The paper's xdot (20,) of the exact model, from Drake's M, C v and generalized forces."""
        plant, context = self.plant, self.context
        d = np.zeros(S.ND - 1) if d is None else S.external_disturbance(d)
        self.set_state(context, x)
        rotation = plant.EvalBodyPoseInWorld(context, self.quadrotor).rotation().matrix()
        forces = MultibodyForces(plant)
        world = plant.world_frame()
        self.quadrotor.AddInForce(context, np.zeros(3), SpatialForce(rotation @ (u[S.MOMENT] + d[S.D_MOMENT]),
                                                                     u[S.THRUST] * rotation[:, 2]), world, forces)
        self.load.AddInForce(context, np.zeros(3), SpatialForce(np.zeros(3), d[S.D_FORCE]), world, forces)
        self.shaft.AddInOneForce(context, 0, u[S.TAU] + d[S.D_TORQUE], forces)
        total = (plant.CalcGeneralizedForces(context, forces) + plant.CalcGravityGeneralizedForces(context)
                 - plant.CalcBiasTerm(context))
        vdot = reduced_accelerations(plant.CalcMassMatrix(context), total, self.map)
        return self.paper_state_derivative(context, vdot)


class RotorPinocchioModel(PinocchioModel):
    """The Pinocchio model with the rotor as a revolute joint on the quadrotor; `xdot` by crba, rnea and the map."""

    pulley_reaction = False  #: the motor's reaction acts through the shaft joint, inside the system

    def __init__(self, params: PhysicalParams, rotor_mass: float = ROTOR_MASS) -> None:
        i_rotor = rotor_inertia(params)
        super().__init__(params.replace(m_Q=params.m_Q - rotor_mass, I_Q=params.I_Q - i_rotor))
        self.params = params
        model = self.model
        model.armature[self._length_v] = 0.0  # the rotor's inertia is a body here, not a reflected armature
        self.shaft = model.addJoint(self.root, pin.JointModelRevoluteUnaligned(np.asarray(params.e_p)),
                                    pin.SE3.Identity(), PULLEY_JOINT)
        model.appendBodyToJoint(self.shaft, pin.Inertia(rotor_mass, np.zeros(3), i_rotor), pin.SE3.Identity())
        self._shaft_v, self._shaft_q = model.joints[self.shaft].idx_v, model.joints[self.shaft].idx_q
        self.data = model.createData()
        self.map = coupler_velocity_map(model.nv, self._length_v, self._shaft_v, params.r)

    def to_qv(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, v = super().to_qv(x)
        q[self._shaft_q] = x[S.L] / self.params.r
        v[self._shaft_v] = x[S.LDOT] / self.params.r
        return q, v

    def xdot(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The paper's xdot (20,) of the exact model, from Pinocchio's crba and rnea."""
        model, data = self.model, self.data
        q, v = self.to_qv(x)
        fext = self.external_forces(q, u, d)
        bias = pin.rnea(model, data, q, v, np.zeros(model.nv), fext).copy()  # C v + g - J^T f_ext
        mass = pin.crba(model, data, q).copy()
        mass = np.triu(mass) + np.triu(mass, 1).T
        actuation = np.zeros(model.nv)
        actuation[self._shaft_v] = u[S.TAU] + (0.0 if d is None else d[S.D_TORQUE])
        a = reduced_accelerations(mass, actuation - bias, self.map)
        return self.paper_state_derivative(q, v, a)



