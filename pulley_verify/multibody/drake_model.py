"""Drake `MultibodyPlant` (continuous, time_step = 0) of the quadrotor-pulley system, with a prismatic cable joint.

- quadrotor: a free body (quaternion floating joint) with mass m_Q and inertia I_Q;
- cable direction: two revolute joints at the quadrotor's centre of mass (see `pulley_verify.robot_description`);
- cable length: a `PrismaticJoint` with coordinate L; the pulley is its actuator with rotor inertia I_p and gear
  ratio 1/r, so Drake adds the reflected inertia I_p / r^2; the pulley torque enters as the generalized force tau / r;
- load: a point mass m_L;
- thrust f R e3, body moment M and the motor's reaction -tau e_p: an `ExternallyAppliedSpatialForce` on the quadrotor.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.math import SpatialForce, SpatialVelocity
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable

from pulley_verify import robot_description as rd
from pulley_verify import state as S
from pulley_verify.multibody.cable_joint import cable_angle_rates, cable_angles
from pulley_verify.params import PhysicalParams


def build_plant(params: PhysicalParams, plant: MultibodyPlant | None = None) -> MultibodyPlant:
    """Add the system (from its URDF) to ``plant`` (default: a new continuous plant), set gravity; not finalized."""
    plant = MultibodyPlant(0.0) if plant is None else plant
    Parser(plant).AddModelsFromString(rd.urdf_text(params), "urdf")
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -params.g])
    return plant


class DrakeModel:
    """A finalized continuous Drake plant of one parameter set, with maps to and from the paper's state."""

    def __init__(self, params: PhysicalParams, plant: MultibodyPlant | None = None) -> None:
        """``plant``: a finalized plant holding this system (default: a new continuous one of ``params``)."""
        self.params = params
        if plant is None:
            plant = build_plant(params)
            plant.Finalize()
        self.plant = plant
        self.quadrotor = plant.GetBodyByName(rd.QUADROTOR_LINK)
        self.load = plant.GetBodyByName(rd.LOAD_LINK)
        self.roll = plant.GetJointByName(rd.ROLL_JOINT)
        self.pitch = plant.GetJointByName(rd.PITCH_JOINT)
        self.length = plant.GetJointByName(rd.LENGTH_JOINT)
        self.context = plant.CreateDefaultContext()
        self._length_v = self.length.velocity_start()

    # --- state maps -------------------------------------------------------------------------------------------
    def set_state(self, context, x: np.ndarray) -> None:
        """Write the paper's state ``x`` (20,) into a plant context."""
        plant = self.plant
        rotation = RotationMatrix(RollPitchYaw(x[S.PHI]))
        r_wb = rotation.matrix()
        p, length, length_dot = x[S.P], x[S.L], x[S.LDOT]
        p_dot = np.cross(x[S.OMEGA], p)
        x_q = x[S.X_L] - length * p
        v_q = x[S.V_L] - length_dot * p - length * p_dot
        omega_b = x[S.OMEGA_B]
        plant.SetFreeBodyPose(context, self.quadrotor, RigidTransform(rotation, x_q))
        plant.SetFreeBodySpatialVelocity(context, self.quadrotor, SpatialVelocity(r_wb @ omega_b, v_q))
        p_body = r_wb.T @ p
        p_body_dot = r_wb.T @ p_dot - np.cross(omega_b, p_body)
        a, b = cable_angles(p_body)
        a_dot, b_dot = cable_angle_rates(a, b, p_body_dot)
        self.roll.set_angle(context, a)
        self.roll.set_angular_rate(context, a_dot)
        self.pitch.set_angle(context, b)
        self.pitch.set_angular_rate(context, b_dot)
        self.length.set_translation(context, length)
        self.length.set_translation_rate(context, length_dot)

    def to_qv(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drake's generalized positions and velocities (q, v) of the paper's state."""
        self.set_state(self.context, x)
        return self.plant.GetPositions(self.context).copy(), self.plant.GetVelocities(self.context).copy()

    def _kinematics(self, context):
        plant = self.plant
        x_wq = plant.EvalBodyPoseInWorld(context, self.quadrotor)
        x_wl = plant.EvalBodyPoseInWorld(context, self.load)
        v_wq = plant.EvalBodySpatialVelocityInWorld(context, self.quadrotor)
        v_wl = plant.EvalBodySpatialVelocityInWorld(context, self.load)
        length = self.length.get_translation(context)
        length_dot = self.length.get_translation_rate(context)
        p = (x_wl.translation() - x_wq.translation()) / length
        p_dot = (v_wl.translational() - v_wq.translational() - length_dot * p) / length
        return x_wq, x_wl, v_wq, v_wl, length, length_dot, p, p_dot

    def paper_state(self, context) -> np.ndarray:
        """The paper's state (20,) of a plant context, read through Drake's forward kinematics."""
        x_wq, x_wl, v_wq, v_wl, length, length_dot, p, p_dot = self._kinematics(context)
        rotation = x_wq.rotation()
        x = np.empty(S.NX)
        x[S.X_L] = x_wl.translation()
        x[S.P] = p
        x[S.PHI] = RollPitchYaw(rotation).vector()
        x[S.V_L] = v_wl.translational()
        x[S.OMEGA] = np.cross(p, p_dot)
        x[S.OMEGA_B] = rotation.inverse().multiply(v_wq.rotational())
        x[S.L] = length
        x[S.LDOT] = length_dot
        return x

    def from_qv(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The paper's state of Drake's (q, v)."""
        self.plant.SetPositions(self.context, q)
        self.plant.SetVelocities(self.context, v)
        return self.paper_state(self.context)

    # --- inputs ------------------------------------------------------------------------------------------------
    def wrench_from_rotation(self, rotation: np.ndarray, u: np.ndarray) -> ExternallyAppliedSpatialForce:
        """Thrust f R e3, body moment M and pulley reaction -tau e_p on the quadrotor as Drake's spatial force (in W),
        for the quadrotor attitude ``rotation`` (3x3, body to world)."""
        force = ExternallyAppliedSpatialForce()
        force.body_index = self.quadrotor.index()
        force.p_BoBq_B = np.zeros(3)
        torque_b = u[S.MOMENT] - u[S.TAU] * self.params.e_p
        force.F_Bq_W = SpatialForce(rotation @ torque_b, u[S.THRUST] * rotation[:, 2])
        return force

    def body_wrench(self, context, u: np.ndarray) -> ExternallyAppliedSpatialForce:
        """`wrench_from_rotation` at the quadrotor attitude of a plant context."""
        rotation = self.plant.EvalBodyPoseInWorld(context, self.quadrotor).rotation().matrix()
        return self.wrench_from_rotation(rotation, u)

    def generalized_actuation(self, u: np.ndarray) -> np.ndarray:
        """Actuation vector of the plant: the pulley's generalized force tau / r on the prismatic joint (N)."""
        return np.array([u[S.TAU] / self.params.r])

    def apply_inputs(self, context, u: np.ndarray, d: np.ndarray | None = None) -> None:
        """Fix the plant's input ports of a context to the paper's input ``u`` (5,) and disturbance ``d`` (9,, its
        parameter entries 0): the load force F_L on the load, M_d added to M and tau_d to the pulley's torque (not to
        its reaction)."""
        u = np.asarray(u, dtype=float)
        forces = [self.body_wrench(context, u)]
        actuation = self.generalized_actuation(u)
        if d is not None:
            d = S.external_disturbance(d)
            rotation = self.plant.EvalBodyPoseInWorld(context, self.quadrotor).rotation().matrix()
            forces[0].F_Bq_W = SpatialForce(forces[0].F_Bq_W.rotational() + rotation @ d[S.D_MOMENT],
                                            forces[0].F_Bq_W.translational())
            load_force = ExternallyAppliedSpatialForce()
            load_force.body_index = self.load.index()
            load_force.p_BoBq_B = np.zeros(3)
            load_force.F_Bq_W = SpatialForce(np.zeros(3), d[S.D_FORCE])
            forces.append(load_force)
            actuation = actuation + self.generalized_actuation(np.r_[np.zeros(S.NU - 1), d[S.D_TORQUE]])
        self.plant.get_applied_spatial_force_input_port().FixValue(context, forces)
        self.plant.get_actuation_input_port().FixValue(context, actuation)

    # --- dynamics ----------------------------------------------------------------------------------------------
    def xdot(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The paper's state derivative (20,), from Drake's forward dynamics and kinematics (disturbed by ``d``)."""
        context, plant = self.context, self.plant
        self.set_state(context, x)
        self.apply_inputs(context, u, d)
        vdot = plant.EvalTimeDerivatives(context).get_generalized_velocity().CopyToVector()
        return self.paper_state_derivative(context, vdot)

    def paper_state_derivative(self, context, vdot: np.ndarray) -> np.ndarray:
        """The paper's xdot (20,) of a context and its generalized accelerations ``vdot``."""
        plant, world = self.plant, self.plant.world_frame()
        x_wq, _, v_wq, v_wl, length, length_dot, p, p_dot = self._kinematics(context)
        kv = JacobianWrtVariable.kV
        zero = np.zeros(3)
        a_wq = (plant.CalcJacobianSpatialVelocity(context, kv, self.quadrotor.body_frame(), zero, world, world) @ vdot
                + plant.CalcBiasSpatialAcceleration(context, kv, self.quadrotor.body_frame(), zero, world,
                                                    world).get_coeffs())
        a_wl = (plant.CalcJacobianTranslationalVelocity(context, kv, self.load.body_frame(), zero, world, world) @ vdot
                + plant.CalcBiasTranslationalAcceleration(context, kv, self.load.body_frame(), zero, world,
                                                          world).ravel())
        length_ddot = vdot[self._length_v]
        p_ddot = (a_wl - a_wq[3:] - length_ddot * p - 2.0 * length_dot * p_dot) / length
        rotation = x_wq.rotation()
        omega_b = rotation.inverse().multiply(v_wq.rotational())
        xdot = np.empty(S.NX)
        xdot[S.X_L] = v_wl.translational()
        xdot[S.P] = p_dot
        xdot[S.PHI] = RollPitchYaw(rotation).CalcRpyDtFromAngularVelocityInChild(omega_b)
        xdot[S.V_L] = a_wl
        xdot[S.OMEGA] = np.cross(p, p_ddot)
        xdot[S.OMEGA_B] = rotation.inverse().multiply(a_wq[:3])
        xdot[S.L] = length_dot
        xdot[S.LDOT] = length_ddot
        return xdot
