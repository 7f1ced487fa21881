"""Divergence of two closed-loop runs of one scenario (e.g. on a Drake plant vs on the closed-form plant).

Both runs start from the same state and their MPCs see the same problem; they differ only through the plants, so
the gap between the recorded states measures what the plant mismatch does in closed loop (the MPC's feedback
included). Compared over the common recorded times.
"""

from __future__ import annotations

import numpy as np

from pulley_verify import state as S
from pulley_verify.run_record import Divergence
from pulley_verify.verify.consistency import state_difference


def divergence(t_a: np.ndarray, x_a: np.ndarray, t_b: np.ndarray, x_b: np.ndarray) -> Divergence:
    """Largest and final gaps between runs a and b over their common recorded times (`Divergence`): the max over
    time of |x_L,a - x_L,b|, of the quadrotor position, of the Euler angles, L, v_L and all 20 states; the time of
    the largest load-position gap; the load-position and attitude gaps at the final common time.
    """
    n = min(len(t_a), len(t_b))
    if n == 0:
        raise ValueError("the runs have no common recorded time")
    if not np.allclose(t_a[:n], t_b[:n], rtol=0.0, atol=1e-9):
        raise ValueError("the runs are not sampled at the same times")
    d = state_difference(x_a[:n], x_b[:n])
    load = np.linalg.norm(d[:, S.X_L], axis=1)
    quad = np.linalg.norm(S.quadrotor_position(x_a[:n]) - S.quadrotor_position(x_b[:n]), axis=1)
    attitude = np.abs(d[:, S.PHI]).max(axis=1)
    length = np.abs(d[:, S.L])
    velocity = np.linalg.norm(d[:, S.V_L], axis=1)
    full = np.abs(d).max(axis=1)
    return Divergence(
        samples=n,
        max_load_position_m=float(load.max()), t_max_load_position_s=float(t_a[int(load.argmax())]),
        max_quadrotor_position_m=float(quad.max()), max_attitude_rad=float(attitude.max()),
        max_cable_length_m=float(length.max()), max_load_velocity_m_s=float(velocity.max()),
        max_state_inf=float(full.max()),
        final_load_position_m=float(load[-1]), final_attitude_rad=float(attitude[-1]),
    )
