"""The paper's state and input layout, named once, and the attitude convention.

State (20): ``x = [x_L, p, Phi, v_L, omega, Omega, L, Ldot]``

- ``x_L`` (m) load position in the inertial frame I (z up);
- ``p`` unit vector from the quadrotor's centre of mass to the load, in I;
- ``Phi = [phi, theta, psi]`` (rad) quadrotor attitude as **ZYX Euler angles** (roll, pitch, yaw):
  ``R = Rz(psi) @ Ry(theta) @ Rx(phi)`` maps body-frame vectors to I (Drake's RollPitchYaw, Pinocchio's rpy);
- ``v_L`` (m/s) load velocity in I; ``omega`` (rad/s) angular velocity of the cable direction in I, with
  ``omega . p = 0``; ``Omega`` (rad/s) quadrotor angular velocity in the body frame B;
- ``L`` (m) cable length, ``Ldot`` (m/s) its rate.

Input (5): ``u = [f, M, tau]``: total thrust f (N) along body z, body moment M (N m, in B), pulley torque tau (N m;
positive unreels the cable).
"""

from __future__ import annotations

import numpy as np

NX = 20
NU = 5

#: Slices of the state vector, in the paper's order.
X_L = slice(0, 3)
P = slice(3, 6)
PHI = slice(6, 9)
V_L = slice(9, 12)
OMEGA = slice(12, 15)
OMEGA_B = slice(15, 18)
L = 18
LDOT = 19

#: Named blocks of the state (and of its derivative) for reports, as slices.
STATE_BLOCKS: dict[str, slice] = {
    "x_L": X_L, "p": P, "Phi": PHI, "v_L": V_L, "omega": OMEGA, "Omega": OMEGA_B,
    "L": slice(L, L + 1), "Ldot": slice(LDOT, LDOT + 1),
}

#: Slices of the input vector.
THRUST = 0
MOMENT = slice(1, 4)
TAU = 4

E3 = np.array([0.0, 0.0, 1.0])

#: Disturbance (9) of the offset-free MPC, an extra input of the dynamics ``f(x, u, d)``:
#: ``d = [F_L, M_d, tau_d, mu, nu]``: a force on the load (N, in I), a moment on the quadrotor body (N m, in B), a
#: torque on the pulley (N m, about its shaft, the sign of tau), and two parameters as the logs of their factors: the
#: load's mass is m_L exp(mu) and the pulley's inertia I_p exp(nu) (0 is the model's value, every value positive).
ND = 9
D_FORCE = slice(0, 3)
D_MOMENT = slice(3, 6)
D_TORQUE = 6
D_LOAD_MASS = 7
D_PULLEY_INERTIA = 8
D_EXTERNAL = slice(0, 7)  #: the forces and torques
D_PARAMETERS = slice(7, 9)  #: the log parameter factors [mu, nu]
DISTURBANCE_BLOCKS: dict[str, slice] = {"force_on_load": D_FORCE, "moment_on_body": D_MOMENT,
                                        "torque_on_pulley": slice(D_TORQUE, D_TORQUE + 1),
                                        "load_mass_log_factor": slice(D_LOAD_MASS, D_LOAD_MASS + 1),
                                        "pulley_inertia_log_factor": slice(D_PULLEY_INERTIA, D_PULLEY_INERTIA + 1)}


def external_disturbance(d) -> np.ndarray:
    """The external forces and torques [F_L, M_d, tau_d] (7,) of a disturbance ``d`` (9,) that a multibody model
    applies as forces; raises `ValueError` when its parameter entries [mu, nu] are not zero (a multibody model's load
    mass and pulley inertia are its parameters: build it with those values instead)."""
    d = np.asarray(d, dtype=float)
    if d.shape != (ND,):
        raise ValueError(f"a disturbance must have {ND} entries, got shape {d.shape}")
    if np.any(d[D_PARAMETERS] != 0.0):
        raise ValueError(f"a multibody model cannot apply a load-mass or pulley-inertia disturbance "
                         f"(mu, nu = {d[D_PARAMETERS].tolist()}): build it with m_L exp(mu) and I_p exp(nu) instead")
    return d[D_EXTERNAL]


def rotation_zyx(phi_theta_psi: np.ndarray) -> np.ndarray:
    """Rotation matrix R (body to inertial) of ZYX Euler angles ``[phi, theta, psi]`` (rad)."""
    phi, theta, psi = phi_theta_psi
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    return np.array([
        [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
        [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
        [-st, ct * sf, ct * cf],
    ])


def euler_zyx(rotation: np.ndarray) -> np.ndarray:
    """ZYX Euler angles ``[phi, theta, psi]`` (rad) of a rotation matrix; theta in [-pi/2, pi/2]."""
    theta = -np.arcsin(np.clip(rotation[2, 0], -1.0, 1.0))
    phi = np.arctan2(rotation[2, 1], rotation[2, 2])
    psi = np.arctan2(rotation[1, 0], rotation[0, 0])
    return np.array([phi, theta, psi])


def hanging_state(load_position, cable_length: float, yaw: float = 0.0) -> np.ndarray:
    """The system at rest with the load hanging straight below the quadrotor (p = -e_3), level attitude."""
    x = np.zeros(NX)
    x[X_L] = load_position
    x[P] = -E3
    x[PHI] = [0.0, 0.0, yaw]
    x[L] = cable_length
    return x


def quadrotor_position(x: np.ndarray) -> np.ndarray:
    """Quadrotor centre of mass ``x_Q = x_L - L p`` (m); works on a state (20,) or a batch (T, 20)."""
    x = np.asarray(x)
    return x[..., X_L] - x[..., L, None] * x[..., P]


def tilt_angle(x: np.ndarray) -> np.ndarray:
    """Angle (rad) between the body z axis and the inertial z axis; state (20,) or batch (T, 20)."""
    phi, theta = np.asarray(x)[..., PHI.start], np.asarray(x)[..., PHI.start + 1]
    return np.arccos(np.clip(np.cos(phi) * np.cos(theta), -1.0, 1.0))


def state_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b for paper states (.., 20), with the Euler-angle entries wrapped to (-pi, pi]."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., PHI] = -(np.mod(-d[..., PHI] + np.pi, 2.0 * np.pi) - np.pi)
    return d


def project_cable(x: np.ndarray) -> np.ndarray:
    """A copy of the state (20,) with p on the unit sphere and omega normal to p (removes integration drift)."""
    x = np.array(x, dtype=float)
    p = x[P] / np.linalg.norm(x[P])
    x[P] = p
    x[OMEGA] -= (x[OMEGA] @ p) * p
    return x
