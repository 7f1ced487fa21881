"""The closed-form model (1)-(6): equilibrium, invariants, the paper's u_des, Jacobians vs finite differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.consistency import random_states
from pulley_verify.dynamics import MODEL_TERMS, build_dynamics, hover_input, paper_hover_input, xdot


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_hover_input_is_an_exact_equilibrium(params, yaw):
    x = S.hanging_state([0.3, -1.0, 1.2], 0.8, yaw=yaw)
    assert np.max(np.abs(xdot(x, hover_input(params), params))) < 1e-9


def test_paper_u_des_pitches_the_quadrotor(params):
    """u_des (M = 0) leaves the pulley reaction -tau e_p in (5): Omega' = m_L g r I_Q^-1 e_p."""
    x = S.hanging_state([0, 0, 1], 1.0)
    omega_b_dot = xdot(x, paper_hover_input(params), params)[S.OMEGA_B]
    expected = np.linalg.solve(params.I_Q, params.m_L * params.g * params.r * params.e_p)
    np.testing.assert_allclose(omega_b_dot, expected, rtol=1e-12)
    assert np.linalg.norm(expected) > 1.0  # rad/s^2: far from an equilibrium


def test_cable_invariants_are_preserved(params):
    """d/dt |p|^2 = 0 and d/dt (omega . p) = 0 when omega is normal to p."""
    xs, us = random_states(params, 50, seed=3)
    for x, u in zip(xs, us, strict=True):
        d = xdot(x, u, params)
        assert abs(2 * x[S.P] @ d[S.P]) < 1e-12
        assert abs(d[S.OMEGA] @ x[S.P] + x[S.OMEGA] @ d[S.P]) < 1e-10


def test_tension_balances_gravity_at_hover(closed_form, params):
    x = S.hanging_state([0, 0, 1], 1.0)
    assert closed_form.tension(x, hover_input(params)) == pytest.approx(params.m_L * params.g, rel=1e-12)


def test_jacobians_match_finite_differences(params, closed_form):
    f = closed_form.f
    x_sym, u_sym = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
    jac = ca.Function("jacobian_xu", [x_sym, u_sym], [ca.jacobian(f(x_sym, u_sym), ca.vertcat(x_sym, u_sym))])
    xs, us = random_states(params, 20, seed=7)
    h = 1e-6
    for x, u in zip(xs, us, strict=True):
        z = np.concatenate([x, u])
        numeric = np.empty((S.NX, S.NX + S.NU))
        for j in range(z.size):
            zp, zm = z.copy(), z.copy()
            zp[j] += h
            zm[j] -= h
            numeric[:, j] = (closed_form.xdot(zp[:S.NX], zp[S.NX:]) - closed_form.xdot(zm[:S.NX], zm[S.NX:])) / (2 * h)
        analytic = np.asarray(jac(x, u))
        scale = max(1.0, np.max(np.abs(analytic)))
        assert np.max(np.abs(analytic - numeric)) < 1e-6 * scale


def test_function_is_named_and_built_once_per_parameter_set(params, closed_form):
    assert closed_form.f.name_in() == ["x", "u"] and closed_form.f.name_out() == ["xdot"]
    with pytest.raises(ValueError, match="unknown model term"):
        build_dynamics(params, omit=["gravity_typo"])
    assert set(MODEL_TERMS) >= {"cable_coriolis", "pulley_reaction"}
