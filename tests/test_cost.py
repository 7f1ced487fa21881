"""Cost twins: each term of (12) in `pulley_verify.ocp.cost` against a plain numpy restatement at seeded random
states, and the transcription's compiled stage and terminal residuals against the numpy assembly of those terms."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from pulley_verify import state as S
from pulley_verify.dynamics import hover_input, paper_hover_input
from pulley_verify.ocp import cost as C
from pulley_verify.ocp.transcription import Transcription
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario

RNG_SEED = 12


# --- numpy restatements ---------------------------------------------------------------------------------------

def np_pseudo_huber(e, delta):
    return np.sqrt(2.0 / (1.0 + np.sqrt(1.0 + e @ e / delta**2)))


def np_load_position(x, x_des, w, delta=None):
    e = x[S.X_L] - x_des[S.X_L]
    if delta is not None:
        e = e * np_pseudo_huber(e, delta)
    return np.sqrt(w.load_position) * e


def np_state(x, x_des, w):
    return np.concatenate([np.sqrt(w.cable_direction) * (x[S.P] - x_des[S.P]),
                           np.sqrt(w.attitude) * (x[S.PHI] - x_des[S.PHI]),
                           np.sqrt(w.load_velocity) * x[S.V_L], np.sqrt(w.cable_rate) * x[S.OMEGA],
                           np.sqrt(w.body_rate) * x[S.OMEGA_B], [np.sqrt(w.cable_length) * (x[S.L] - x_des[S.L])],
                           [np.sqrt(w.cable_length_rate) * x[S.LDOT]]])


def np_input(u, u_des, w):
    return np.sqrt([w.thrust, w.moment, w.moment, w.moment, w.pulley_torque]) * (u - u_des)


def np_potential(x, tunnels, potential, w):
    """(15): sqrt(Q2) sum over tunnels of (14) at x_L - (i/10) L p, (13) per plate."""
    out = np.zeros(11)
    for i in range(11):
        point = x[S.X_L] - (i / 10) * x[S.L] * x[S.P]
        for t in tunnels:
            box = 1.0
            for c, (lo, hi) in ((point[0], t.x), (point[1], t.y)):
                box *= np.exp(-min(((c - 0.5 * (lo + hi)) * potential.beta / (hi - lo)) ** potential.alpha, 50.0))
            out[i] += sum(box * np.exp(-min(potential.gamma * (point[2] - z) ** 2, 50.0)) for z in t.z)
    return np.sqrt(w.obstacle) * out


# --- twins --------------------------------------------------------------------------------------------------------

def _function(expression, *symbols):
    return ca.Function("f", list(symbols), [expression])


def test_each_cost_term_equals_its_numpy_restatement(random_state):
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml")
    w, pot = scenario.weights, scenario.potential
    delta = scenario.cost.huber_delta
    x, x_des, u, u_des = ca.SX.sym("x", S.NX), ca.SX.sym("xd", S.NX), ca.SX.sym("u", S.NU), ca.SX.sym("ud", S.NU)
    terms = {
        "position": (_function(C.load_position_residual(x, x_des, w), x, x_des),
                     lambda a, b: np_load_position(a, b, w)),
        "huber position": (_function(C.load_position_residual(x, x_des, w, delta), x, x_des),
                           lambda a, b: np_load_position(a, b, w, delta)),
        "state": (_function(C.state_residual(x, x_des, w), x, x_des), lambda a, b: np_state(a, b, w)),
        "terminal": (_function(C.terminal_residual(x, x_des, w, delta), x, x_des),
                     lambda a, b: np.sqrt(w.terminal_factor) * np.concatenate([np_load_position(a, b, w, delta),
                                                                               np_state(a, b, w)])),
    }
    from pulley_verify.obstacles import tunnel_parameters

    tunnel_p = ca.DM(tunnel_parameters(scenario, None, 0.0, passages=_passable(scenario)))
    potential = _function(C.potential_residual(x, [tunnel_p], pot, w), x)
    input_term = _function(C.input_residual(u, u_des, w), u, u_des)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(50):
        a, b = random_state(rng), random_state(rng)
        for name, (compiled, twin) in terms.items():
            np.testing.assert_allclose(np.asarray(compiled(a, b)).ravel(), twin(a, b), rtol=1e-12, atol=1e-12,
                                       err_msg=name)
        np.testing.assert_allclose(np.asarray(potential(a)).ravel(), np_potential(a, scenario.tunnels, pot, w),
                                   rtol=1e-10, atol=1e-14)
        ua, ub = rng.standard_normal(S.NU), rng.standard_normal(S.NU)
        np.testing.assert_allclose(np.asarray(input_term(ua, ub)).ravel(), np_input(ua, ub, w), rtol=1e-12)


def test_pseudo_huber_is_quadratic_near_the_goal_and_linear_far_away():
    delta = 0.5
    e = ca.SX.sym("e", 3)
    scale = ca.Function("s", [e], [C.pseudo_huber_scale(e, delta)])
    for r in (1e-4, 0.3, 2.0, 30.0):
        v = np.array([r, 0.0, 0.0])
        cost = (float(scale(v)) * r) ** 2  # |s e|^2 = 2 delta^2 (sqrt(1 + r^2 / delta^2) - 1)
        assert cost == pytest.approx(2 * delta**2 * (np.sqrt(1 + r**2 / delta**2) - 1), rel=1e-12)
    assert float(scale(np.array([1e-4, 0, 0]))) == pytest.approx(1.0, abs=1e-7)


def _passable(scenario):
    from pulley_verify.obstacles import Passage

    return tuple(Passage(j, t.gap, 0.0, 0.0, False, (-1.0, 0.0)) for j, t in enumerate(scenario.tunnels))


@pytest.mark.parametrize("mode", ["extended", "strict"])
def test_the_transcription_assembles_exactly_these_terms(params, mode, random_state):
    """The compiled stage and terminal residuals are the numpy terms stacked: no cost logic of its own."""
    base = load_scenario(data_dir("ocp") / "fig4a.toml")
    scenario = base.replace(cost=dataclasses.replace(base.cost, mode=mode))
    ocp = Transcription(params, scenario)
    w, delta = scenario.weights, (scenario.cost.huber_delta if mode == "extended" else None)
    rng = np.random.default_rng(RNG_SEED + 1)
    N = ocp.N
    xs = np.array([random_state(rng) for _ in range(N + 1)])
    us = hover_input(params) + 0.5 * rng.standard_normal((N, S.NU))
    ps = ocp.node_parameters(0.0)
    lin = ocp.linearize(xs, us, ps, ocp.windows(xs, ps))
    x_des = ps[:S.NX, 0]
    u_des = hover_input(params) if mode == "extended" else paper_hover_input(params)
    np.testing.assert_array_equal(ps[S.NX:S.NX + S.NU, 0], u_des)
    for k in range(N):
        expected = [np_load_position(xs[k], x_des, w, delta), np_state(xs[k], x_des, w), np_input(us[k], u_des, w)]
        if mode == "strict":
            expected.append(np_potential(xs[k], scenario.tunnels, scenario.potential, w))
        np.testing.assert_allclose(lin.r[k], np.concatenate(expected), rtol=1e-10, atol=1e-12)
    terminal = np.sqrt(w.terminal_factor) * np.concatenate([np_load_position(xs[N], x_des, w, delta),
                                                            np_state(xs[N], x_des, w)])
    np.testing.assert_allclose(lin.r_N, terminal, rtol=1e-10, atol=1e-12)
    assert ocp.tracking_cost(xs, us, ps) == pytest.approx(0.5 * (np.sum(lin.r**2) + terminal @ terminal), rel=1e-12)
    # one tunnel: 10 geometry rows at the node and at the midpoint, then 2 tension rows
    assert ocp.ng == (0 if mode == "strict" else 22)
