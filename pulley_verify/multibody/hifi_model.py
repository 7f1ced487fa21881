"""A higher-fidelity Drake plant: the pulley as a real rotating body on the quadrotor, tied to the cable length.

Differences from `DrakeModel` (which is the paper's model (1)-(6) exactly):

- the pulley (spool and rotor) is a body of its own on a `RevoluteJoint` about e_p at the quadrotor's centre of
  mass, with inertia I_p about the shaft (I_p / 2 across it, a disc) and a small mass ``rotor_mass``; the quadrotor
  body carries m_Q and I_Q minus the rotor's, so the locked system has the paper's mass and inertia;
- the cable length L (the prismatic joint, no transmission) and the pulley angle theta are tied by a coupler
  constraint L = r theta, so L' = r theta' (Drake requires a discrete plant with the SAP solver for it);
- the motor torque tau acts on the pulley joint, its reaction -tau e_p on the quadrotor is internal to the joint;
  thrust f R e3 and the body moment M are the only external wrench.

So the rotor terms the paper drops (axial coupling I_p e_p . Omega', gyroscopic (I_p L' / r) Omega x e_p) are
present, and the motor's reaction is balanced inside the system: hanging still is an equilibrium with M = 0, where
the paper's (5) needs M = tau e_p. An MPC built on (5) therefore applies a pitch moment of about m_L g r too much on
this plant, a real model mismatch that verification measures. Time stepping is Drake's discrete (SAP) scheme at
``time_step``.
"""

from __future__ import annotations

import numpy as np
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import DiscreteContactApproximation, ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import RevoluteJoint, RotationalInertia, SpatialInertia

from pulley_verify import robot_description as rd
from pulley_verify import state as S
from pulley_verify.multibody.drake_model import DrakeModel
from pulley_verify.params import PhysicalParams

#: kg, default mass of the pulley's rotor body (Drake aborts on a rotor of zero mass; it is taken from m_Q).
ROTOR_MASS = 1e-3
PULLEY_LINK, PULLEY_JOINT = "pulley", "pulley_shaft"


def rotor_inertia(params: PhysicalParams) -> np.ndarray:
    """kg m^2, the pulley's rotational inertia (3x3, body frame): I_p about e_p, I_p / 2 across it (a disc)."""
    e = np.asarray(params.e_p)
    return params.I_p * (0.5 * (np.eye(3) - np.outer(e, e)) + np.outer(e, e))


class HifiModel(DrakeModel):
    """The discrete plant with a rotating pulley, with the same maps to and from the paper's state as `DrakeModel`."""

    def __init__(self, params: PhysicalParams, time_step: float = 1e-3, rotor_mass: float = ROTOR_MASS) -> None:
        if not time_step > 0:
            raise ValueError(f"time_step must be > 0 (a discrete plant), got {time_step}")
        if not 0 < rotor_mass < params.m_Q:
            raise ValueError(f"rotor_mass must be in (0, m_Q = {params.m_Q}) kg, got {rotor_mass}")
        plant = MultibodyPlant(time_step)
        # SAP before the coupler constraint: AddCouplerConstraint refuses any other discrete solver
        plant.set_discrete_contact_approximation(DiscreteContactApproximation.kSap)
        i_rotor = rotor_inertia(params)
        body = params.replace(m_Q=params.m_Q - rotor_mass, I_Q=params.I_Q - i_rotor)
        (instance,) = Parser(plant).AddModelsFromString(rd.urdf_text(body, pulley_transmission=False), "urdf")
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -params.g])
        quadrotor = plant.GetBodyByName(rd.QUADROTOR_LINK)
        pulley = plant.AddRigidBody(PULLEY_LINK, instance, SpatialInertia.MakeFromCentralInertia(
            rotor_mass, np.zeros(3), RotationalInertia(*np.diag(i_rotor), i_rotor[0, 1], i_rotor[0, 2],
                                                       i_rotor[1, 2])))
        shaft = plant.AddJoint(RevoluteJoint(PULLEY_JOINT, quadrotor.body_frame(), pulley.body_frame(),
                                             np.asarray(params.e_p), 0.0))
        plant.AddJointActuator("pulley_motor", shaft)
        plant.AddCouplerConstraint(plant.GetJointByName(rd.LENGTH_JOINT, instance), shaft, gear_ratio=params.r,
                                   offset=0.0)
        plant.Finalize()
        super().__init__(params, plant)
        self.time_step = float(time_step)
        self.rotor_mass = float(rotor_mass)
        self.shaft = shaft

    def set_state(self, context, x: np.ndarray) -> None:
        """Write the paper's state into a plant context, with the pulley at theta = L / r, theta' = L' / r."""
        super().set_state(context, x)
        self.shaft.set_angle(context, x[S.L] / self.params.r)
        self.shaft.set_angular_rate(context, x[S.LDOT] / self.params.r)

    def wrench_from_rotation(self, rotation: np.ndarray, u: np.ndarray) -> ExternallyAppliedSpatialForce:
        """Thrust f R e3 and body moment M on the quadrotor (in W); the motor's reaction is internal here."""
        force = ExternallyAppliedSpatialForce()
        force.body_index = self.quadrotor.index()
        force.p_BoBq_B = np.zeros(3)
        force.F_Bq_W = SpatialForce(rotation @ u[S.MOMENT], u[S.THRUST] * rotation[:, 2])
        return force

    def generalized_actuation(self, u: np.ndarray) -> np.ndarray:
        """Actuation vector: the motor torque tau (N m) on the pulley joint."""
        return np.array([u[S.TAU]])

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError("a discrete plant has no time derivatives; step it with a Simulator")

    def coupler_violation(self, context) -> float:
        """m, |L - r theta| of a context (the coupler constraint is enforced to the solver's tolerance)."""
        return abs(self.length.get_translation(context) - self.params.r * self.shaft.get_angle(context))
