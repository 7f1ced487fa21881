"""Pinocchio model of the quadrotor-pulley system: free-flyer root, the two cable-direction joints, a prismatic joint
for L with armature I_p / r^2; forward dynamics by the articulated-body algorithm (`pinocchio.aba`).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pulley_verify import robot_description as rd
from pulley_verify import state as S
from pulley_verify.multibody.cable_joint import cable_angle_rates, cable_angles
from pulley_verify.params import PhysicalParams


class PinocchioModel:
    """Pinocchio ``Model`` and ``Data`` of one parameter set, with maps to and from the paper's state."""

    def __init__(self, params: PhysicalParams) -> None:
        self.params = params
        model = pin.buildModelFromXML(rd.urdf_text(params), pin.JointModelFreeFlyer())
        model.gravity.linear = np.array([0.0, 0.0, -params.g])
        self.root = model.getJointId("root_joint")
        self.roll = model.getJointId(rd.ROLL_JOINT)
        self.pitch = model.getJointId(rd.PITCH_JOINT)
        self.length = model.getJointId(rd.LENGTH_JOINT)
        self._length_v = model.joints[self.length].idx_v
        model.armature[self._length_v] = params.I_p / params.r**2
        self.model = model
        self.data = model.createData()

    # --- state maps -------------------------------------------------------------------------------------------
    def to_qv(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio's (q, v) of the paper's state: free-flyer q = [x_Q, quat_xyzw], v = [R^T v_Q, Omega] (LOCAL)."""
        model = self.model
        rotation = pin.rpy.rpyToMatrix(x[S.PHI])
        p, length, length_dot, omega_b = x[S.P], x[S.L], x[S.LDOT], x[S.OMEGA_B]
        p_dot = np.cross(x[S.OMEGA], p)
        q = pin.neutral(model)
        v = np.zeros(model.nv)
        root = model.joints[self.root]
        q[root.idx_q:root.idx_q + 7] = pin.SE3ToXYZQUAT(pin.SE3(rotation, x[S.X_L] - length * p))
        v[root.idx_v:root.idx_v + 3] = rotation.T @ (x[S.V_L] - length_dot * p - length * p_dot)
        v[root.idx_v + 3:root.idx_v + 6] = omega_b
        p_body = rotation.T @ p
        p_body_dot = rotation.T @ p_dot - np.cross(omega_b, p_body)
        a, b = cable_angles(p_body)
        rates = cable_angle_rates(a, b, p_body_dot)
        for joint_id, angle, rate in ((self.roll, a, rates[0]), (self.pitch, b, rates[1])):
            joint = model.joints[joint_id]
            q[joint.idx_q:joint.idx_q + joint.nq] = [np.cos(angle), np.sin(angle)] if joint.nq == 2 else [angle]
            v[joint.idx_v] = rate
        q[model.joints[self.length].idx_q] = length
        v[self._length_v] = length_dot
        return q, v

    def _kinematics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray):
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, q, v, a)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        x_q, x_l = data.oMi[self.root].translation, data.oMi[self.length].translation
        v_q = pin.getVelocity(model, data, self.root, world).linear
        v_l = pin.getVelocity(model, data, self.length, world).linear
        length, length_dot = q[model.joints[self.length].idx_q], v[self._length_v]
        p = (x_l - x_q) / length
        p_dot = (v_l - v_q - length_dot * p) / length
        return x_l, v_l, v_q, length, length_dot, p, p_dot

    def from_qv(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The paper's state of Pinocchio's (q, v), read through Pinocchio's forward kinematics."""
        x_l, v_l, _, length, length_dot, p, p_dot = self._kinematics(q, v, np.zeros(self.model.nv))
        rotation = self.data.oMi[self.root].rotation
        x = np.empty(S.NX)
        x[S.X_L] = x_l
        x[S.P] = p
        x[S.PHI] = pin.rpy.matrixToRpy(rotation)
        x[S.V_L] = v_l
        x[S.OMEGA] = np.cross(p, p_dot)
        x[S.OMEGA_B] = pin.getVelocity(self.model, self.data, self.root, pin.ReferenceFrame.LOCAL).angular
        x[S.L] = length
        x[S.LDOT] = length_dot
        return x

    # --- inputs and dynamics -----------------------------------------------------------------------------------
    #: Whether the motor's reaction -tau e_p acts on the quadrotor from outside (the paper's (5)).
    pulley_reaction = True

    def external_forces(self, q: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> list:
        """Per-joint external forces (LOCAL frames): thrust, body moment (+ M_d) and, as in the paper's attitude
        equation, the pulley's reaction on the quadrotor; the disturbance's load force F_L on the load."""
        d = np.zeros(S.ND - 1) if d is None else S.external_disturbance(d)
        forces = [pin.Force.Zero() for _ in range(self.model.njoints)]
        reaction = u[S.TAU] * self.params.e_p if self.pulley_reaction else np.zeros(3)
        forces[self.root] = pin.Force(np.array([0.0, 0.0, u[S.THRUST]]), u[S.MOMENT] + d[S.D_MOMENT] - reaction)
        pin.forwardKinematics(self.model, self.data, q)
        forces[self.length] = pin.Force(self.data.oMi[self.length].rotation.T @ d[S.D_FORCE], np.zeros(3))
        return forces

    def xdot(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The paper's state derivative (20,), from `pinocchio.aba` and Pinocchio's kinematics (disturbed by ``d``)."""
        model = self.model
        q, v = self.to_qv(x)
        tau = np.zeros(model.nv)
        tau[self._length_v] = (u[S.TAU] + (0.0 if d is None else d[S.D_TORQUE])) / self.params.r
        a = pin.aba(model, self.data, q, v, tau, self.external_forces(q, u, d)).copy()
        return self.paper_state_derivative(q, v, a)

    def paper_state_derivative(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The paper's xdot (20,) of Pinocchio's (q, v) and generalized accelerations ``a``."""
        model, data = self.model, self.data
        _, v_l, _, length, length_dot, p, p_dot = self._kinematics(q, v, a)
        world, local = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED, pin.ReferenceFrame.LOCAL
        a_l = pin.getClassicalAcceleration(model, data, self.length, world).linear
        a_q = pin.getClassicalAcceleration(model, data, self.root, world).linear
        length_ddot = a[self._length_v]
        p_ddot = (a_l - a_q - length_ddot * p - 2.0 * length_dot * p_dot) / length
        omega_b = pin.getVelocity(model, data, self.root, local).angular
        rpy = pin.rpy.matrixToRpy(data.oMi[self.root].rotation)
        xdot = np.empty(S.NX)
        xdot[S.X_L] = v_l
        xdot[S.P] = p_dot
        xdot[S.PHI] = pin.rpy.computeRpyJacobianInverse(rpy, local) @ omega_b
        xdot[S.V_L] = a_l
        xdot[S.OMEGA] = np.cross(p, p_ddot)
        xdot[S.OMEGA_B] = pin.getAcceleration(model, data, self.root, local).angular
        xdot[S.L] = length_dot
        xdot[S.LDOT] = length_ddot
        return xdot
