"""Coordinates of the 2-DOF cable-direction joint (cable_roll about body x, then cable_pitch about gimbal y).

The cable direction in the body frame is p_B = Rx(a) Ry(b) (-e3) = (-sin b, sin a cos b, -cos a cos b); this module
inverts that map. It is the only kinematics shared by the two multibody models, and only for writing their state: both
read the paper's state back through their own forward kinematics, so a mistake here shows up in the round-trip tests.
"""

from __future__ import annotations

import numpy as np

#: |sin b| above which the joint is too close to its singularity (cable along body x) to be used.
SINGULARITY_LIMIT = 1.0 - 1e-9


def cable_angles(p_body: np.ndarray) -> tuple[float, float]:
    """Joint angles (a, b) (rad) of a unit cable direction ``p_body`` in the body frame."""
    sin_b = -p_body[0]
    if abs(sin_b) > SINGULARITY_LIMIT:
        raise ValueError(f"cable direction {p_body.tolist()} lies on the body x axis: the cable joint is singular")
    b = float(np.arcsin(np.clip(sin_b, -1.0, 1.0)))
    a = float(np.arctan2(p_body[1], -p_body[2]))
    return a, b


def cable_angle_rates(a: float, b: float, p_body_dot: np.ndarray) -> np.ndarray:
    """Joint rates (a', b') (rad/s) producing the body-frame cable-direction rate ``p_body_dot``."""
    sa, ca_, sb, cb = np.sin(a), np.cos(a), np.sin(b), np.cos(b)
    jacobian = np.array([[0.0, -cb], [ca_ * cb, -sa * sb], [sa * cb, ca_ * sb]])
    rates, *_ = np.linalg.lstsq(jacobian, p_body_dot, rcond=None)
    return rates
