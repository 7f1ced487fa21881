"""Constraint-row twins and the passage decision: the rows of `pulley_verify.obstacles` and the transcription's
compiled rows against plain numpy restatements at seeded random states; the tilted disc's vertical extent
against a dense sampling of the cylinder; blocked tunnels, their keep-out side and stop point from geometry."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from pulley_verify import obstacles as ob
from pulley_verify import state as S
from pulley_verify.dynamics import ClosedFormModel, hover_input
from pulley_verify.geometry import smallest_vertical_extent
from pulley_verify.ocp.transcription import Transcription
from pulley_verify.resources import data_dir
from pulley_verify.scenario import Tunnel, load_scenario

RNG_SEED = 21


def logistic(z):
    return 1.0 / (1.0 + np.exp(-z))


def np_quadrotor_velocity(x):
    return x[S.V_L] - x[S.LDOT] * x[S.P] - x[S.L] * np.cross(x[S.OMEGA], x[S.P])


def np_widening(x, radius, edge, half_interval):
    v_l, v_q = x[S.V_L], np_quadrotor_velocity(x)
    speed = np.sqrt(max(v_l[0] ** 2 + v_l[1] ** 2, v_q[0] ** 2 + v_q[1] ** 2) + 1e-12)
    return radius + 4.0 * edge + half_interval * speed


def np_footprint_weight(x, tunnel: Tunnel, widening, edge):
    quad = S.quadrotor_position(x)
    outside = 1.0
    for q in (x[S.X_L], 0.5 * (x[S.X_L] + quad), quad):
        f = (logistic((q[0] - tunnel.x[0] + widening) / edge) * logistic((tunnel.x[1] + widening - q[0]) / edge)
             * logistic((q[1] - tunnel.y[0] + widening) / edge) * logistic((tunnel.y[1] + widening - q[1]) / edge))
        outside *= 1.0 - f
    return 1.0 - outside


def np_disc_rim_heights(x, radius, height):
    row = S.rotation_zyx(x[S.PHI])[2]
    return np.array([radius * (sa * row[0] + sb * row[1]) + 0.5 * height * row[2]
                     for sa, sb in ((1, 1), (1, -1), (-1, 1), (-1, -1))])


def np_slab_rows(x, tunnel: Tunnel, g, margin):
    z_l, z_q = x[2], S.quadrotor_position(x)[2]
    rims = np_disc_rim_heights(x, g.quadrotor_radius, g.quadrotor_height)
    low, high = tunnel.z[0] + margin, tunnel.z[1] - margin
    return np.concatenate([[low - (z_l - g.load_radius), z_l + g.load_radius - high], z_q + rims - high,
                           low - (z_q - rims)])


def np_keep_out_rows(x, tunnel: Tunnel, normal, g, stop):
    n = np.asarray(normal)
    support = max(n[0] * tunnel.x[0], n[0] * tunnel.x[1]) + max(n[1] * tunnel.y[0], n[1] * tunnel.y[1])
    quad = S.quadrotor_position(x)
    points = ((x[S.X_L], g.load_radius), (0.5 * (x[S.X_L] + quad), 0.0), (quad, g.quadrotor_radius))
    return np.array([support + stop + r - n @ q[:2] for q, r in points] + [-stop] * (ob.ROWS_PER_TUNNEL - 3))


def test_the_disc_rows_bound_the_tilted_cylinders_top_from_above(params):
    """The largest of the four disc heights is never below the tilted cylinder's highest point (3600 rim points),
    equals it for a tilt about one body axis alone and exceeds it by at most (sqrt(2) - 1) x the tilt term."""
    g = params.geometry
    rng = np.random.default_rng(RNG_SEED)
    phi = ca.SX.sym("phi", 3)
    rims = ca.Function("h", [phi], [ob.disc_rim_heights_sym(phi, g.quadrotor_radius, g.quadrotor_height)])
    angles = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    attitudes = [rng.uniform(-0.6, 0.6, 3) for _ in range(20)]
    attitudes += [np.array([a, 0.0, rng.uniform(-3, 3)]) for a in rng.uniform(-0.6, 0.6, 5)]  # roll alone
    attitudes += [np.array([0.0, a, rng.uniform(-3, 3)]) for a in rng.uniform(-0.6, 0.6, 5)]  # pitch alone
    for attitude in attitudes:
        rotation = S.rotation_zyx(attitude)
        rim = (g.quadrotor_radius * (np.cos(angles)[:, None] * rotation[:, 0]
                                     + np.sin(angles)[:, None] * rotation[:, 1])
               + 0.5 * g.quadrotor_height * rotation[:, 2])
        sampled = rim[:, 2].max()  # the top face's rim is the highest part for a tilt below 90 deg
        heights = np.asarray(rims(attitude)).ravel()
        bound = float(heights.max())
        np.testing.assert_allclose(heights,
                                   np_disc_rim_heights(np.concatenate([np.zeros(6), attitude, np.zeros(11)]),
                                                       g.quadrotor_radius, g.quadrotor_height), rtol=1e-12)
        assert bound >= sampled - 1e-9
        tilt_term = sampled - 0.5 * g.quadrotor_height * rotation[2, 2]
        assert bound - sampled <= (np.sqrt(2) - 1) * tilt_term + 1e-6
        if attitude[0] == 0.0 or attitude[1] == 0.0:
            assert bound == pytest.approx(sampled, abs=2e-6)


def test_row_functions_equal_their_numpy_restatements(params, random_state):
    g = params.geometry
    tunnel = Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.2, 1.8))
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml")
    margin, edge, stop = 0.01, 0.02, 0.2
    x, w = ca.SX.sym("x", S.NX), ca.SX.sym("w")
    rng = np.random.default_rng(RNG_SEED + 1)
    for blocked, normal in ((False, (-1.0, 0.0)), (True, (-1.0, 0.0)), (True, (0.0, 1.0))):
        passage = (ob.Passage(0, tunnel.gap, 0.26, margin, blocked, normal),)
        p = ca.DM(ob.tunnel_parameters(scenario.replace(tunnels=(tunnel,)), params, 0.0, passages=passage))
        widening = ob.footprint_widening_sym(x, g.quadrotor_radius, edge, 0.03)
        weight = ca.Function("w", [x], [ob.footprint_weight_sym(x, p, widening, edge)])
        rows = ca.Function("g", [x, w], [ob.tunnel_rows_sym(x, p, w, params, margin, stop)])
        for _ in range(40):
            state = random_state(rng)
            state[0] = rng.uniform(1.0, 5.0)
            state[1] = rng.uniform(-1.2, 1.2)
            wk = np_footprint_weight(state, tunnel, np_widening(state, g.quadrotor_radius, edge, 0.03), edge)
            assert float(weight(state)) == pytest.approx(wk, rel=1e-10, abs=1e-14)
            expected = (np_keep_out_rows(state, tunnel, normal, g, stop) if blocked
                        else wk * np_slab_rows(state, tunnel, g, margin) - (1 - wk) * ob.INACTIVE_ROW)
            np.testing.assert_allclose(np.asarray(rows(state, wk)).ravel(), expected, rtol=1e-10, atol=1e-12)


def test_the_transcriptions_compiled_rows_are_the_numpy_rows_at_nodes_and_midpoints(params, random_state):
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=8, dt=0.06)
    ocp = Transcription(params, scenario)
    model = ClosedFormModel(params)
    c, g, tunnel = scenario.constraints, params.geometry, scenario.tunnels[0]
    inactive = ob.INACTIVE_ROW
    rng = np.random.default_rng(RNG_SEED + 2)
    xs = np.array([random_state(rng) for _ in range(ocp.N + 1)])
    xs[:, 0] = rng.uniform(1.5, 4.5, ocp.N + 1)
    us = hover_input(params) + 0.3 * rng.standard_normal((ocp.N, S.NU))
    ps = ocp.node_parameters(0.0)
    ws = ocp.windows(xs, ps)
    lin = ocp.linearize(xs, us, ps, ws)
    np.testing.assert_allclose(lin.g, ocp.row_values(xs, us, ps, ws), rtol=1e-12, atol=1e-12)
    for k in range(ocp.N + 1):
        wk = np_footprint_weight(xs[k], tunnel, np_widening(xs[k], g.quadrotor_radius, c.footprint_edge, 0.03),
                                 c.footprint_edge)
        assert ws[0, k] == pytest.approx(wk, rel=1e-10, abs=1e-14)
    for k in range(ocp.N):
        x_mid = np.asarray(ocp.F_half(xs[k], us[k], np.zeros(S.ND))).ravel()
        w_mid = max(ws[0, k], ws[0, k + 1])
        expected = np.concatenate([ws[0, k] * np_slab_rows(xs[k], tunnel, g, c.margin) - (1 - ws[0, k]) * inactive,
                                   w_mid * np_slab_rows(x_mid, tunnel, g, c.margin) - (1 - w_mid) * inactive,
                                   [c.min_tension - model.tension(xs[k], us[k]),
                                    c.min_tension - model.tension(x_mid, us[k])]])
        np.testing.assert_allclose(lin.g[k], expected, rtol=1e-9, atol=1e-10)
    last = ws[0, -1] * np_slab_rows(xs[-1], tunnel, g, c.margin) - (1 - ws[0, -1]) * inactive
    np.testing.assert_allclose(lin.g[ocp.N], np.concatenate([last, -np.ones(ob.ROWS_PER_TUNNEL + 2)]), rtol=1e-9,
                               atol=1e-10)
    assert not lin.Gu[ocp.N].any()
    # the rows' Jacobians against central differences at one node
    k, h = 3, 1e-6
    for i in range(S.NX):
        e = np.zeros(S.NX)
        e[i] = h
        plus, minus = xs.copy(), xs.copy()
        plus[k] += e
        minus[k] -= e
        diff = (ocp.row_values(plus, us, ps, ws)[k] - ocp.row_values(minus, us, ps, ws)[k]) / (2 * h)
        np.testing.assert_allclose(lin.Gx[k][:, i], diff, rtol=1e-5, atol=1e-6)


def test_the_tension_rows_see_the_tension_of_the_estimated_load(params, random_state):
    """Under a disturbance estimate, the tension rows are T_min - T of (6) under that estimate: for a load-mass entry
    mu alone, the tension of the model built with the load mass m_L exp(mu) (the load that flies), at the node and
    at the midpoint of the disturbed RK4 half step."""
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=6, dt=0.06)
    ocp = Transcription(params, scenario)
    c = scenario.constraints
    rng = np.random.default_rng(RNG_SEED + 5)
    for factor in (0.6, 1.4):
        d = np.zeros(S.ND)
        d[S.D_LOAD_MASS] = np.log(factor)
        ocp.set_disturbance(d)
        lighter = ClosedFormModel(params.replace(m_L=params.m_L * factor))
        xs = np.array([random_state(rng) for _ in range(ocp.N + 1)])
        us = hover_input(params, d=d) + 0.3 * rng.standard_normal((ocp.N, S.NU))
        ps = ocp.node_parameters(0.0)
        g = ocp.row_values(xs, us, ps, ocp.windows(xs, ps))
        for k in range(ocp.N):
            x_mid = np.asarray(ocp.F_half(xs[k], us[k], d)).ravel()
            np.testing.assert_allclose(g[k, -2:], [c.min_tension - lighter.tension(xs[k], us[k]),
                                                   c.min_tension - lighter.tension(x_mid, us[k])],
                                       rtol=1e-10, atol=1e-10)


def test_the_rows_curvature_is_the_central_difference_of_their_jacobians(params, random_state):
    """`Transcription.row_curvature` (compiled Hessians of y' g) against central differences of the compiled row
    Jacobians y' [Gx Gu] at seeded random nodes, the terminal node included; and inside its declared pattern."""
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=6, dt=0.06)
    ocp = Transcription(params, scenario)
    rng = np.random.default_rng(RNG_SEED + 3)
    xs = np.array([random_state(rng) for _ in range(ocp.N + 1)])
    xs[:, 0] = rng.uniform(2.2, 3.8, ocp.N + 1)  # in the tunnel's footprint, where the slab rows are curved
    us = hover_input(params) + 0.3 * rng.standard_normal((ocp.N, S.NU))
    ys = rng.uniform(0.0, 5.0, (ocp.N + 1, ocp.ng))
    ps = ocp.node_parameters(0.0)
    ws = ocp.windows(xs, ps)
    stage, terminal = ocp.row_curvature(xs, us, ps, ws, ys)
    assert stage.shape == (ocp.N, S.NX + S.NU, S.NX + S.NU) and terminal.shape == (S.NX, S.NX)

    def gradients(xs_, us_):
        lin = ocp.linearize(xs_, us_, ps, ws)
        gx = np.einsum("ki,kij->kj", ys, lin.Gx)
        gu = np.einsum("ki,kij->kj", ys[:ocp.N], lin.Gu[:ocp.N])
        return gx, gu

    h = 1e-6
    for k in (0, 3, ocp.N):
        nz = S.NX + (S.NU if k < ocp.N else 0)
        expected = np.zeros((nz, nz))
        for i in range(nz):
            plus_x, minus_x, plus_u, minus_u = xs.copy(), xs.copy(), us.copy(), us.copy()
            if i < S.NX:
                plus_x[k, i] += h
                minus_x[k, i] -= h
            else:
                plus_u[k, i - S.NX] += h
                minus_u[k, i - S.NX] -= h
            (gx_p, gu_p), (gx_m, gu_m) = gradients(plus_x, plus_u), gradients(minus_x, minus_u)
            grad_p = np.concatenate([gx_p[k], gu_p[k]]) if k < ocp.N else gx_p[k]
            grad_m = np.concatenate([gx_m[k], gu_m[k]]) if k < ocp.N else gx_m[k]
            expected[:, i] = (grad_p - grad_m) / (2 * h)
        got = stage[k] if k < ocp.N else terminal
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4 * max(1.0, np.abs(expected).max()))
    patterns = ocp.row_curvature_patterns()
    block = np.block([[patterns["Q"], patterns["S"].T], [patterns["S"], patterns["R"]]])
    assert not np.any(np.abs(stage[:, ~block]) > 0) and not np.any(np.abs(terminal[~patterns["Q"]]) > 0)


def test_the_added_curvature_is_its_convex_part(params):
    """`GaussNewtonQp.add_curvature` adds the PSD projection of each block: a PSD block unchanged, an NSD block
    nothing, and the Hessian stays PSD."""
    from pulley_verify.ocp.qp import GaussNewtonQp

    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=4, dt=0.06)
    ocp = Transcription(params, scenario)
    full = {name: np.ones_like(pattern) for name, pattern in ocp.row_curvature_patterns().items()}
    qp = GaussNewtonQp(ocp.N, ocp.patterns, ocp.bounds, soft=ocp.soft_rows, backend="hpipm", curvature_patterns=full)
    rng = np.random.default_rng(RNG_SEED + 4)
    nz = S.NX + S.NU
    x = S.hanging_state(scenario.start_load_position, scenario.start_cable_length)
    xs, us = np.tile(x, (ocp.N + 1, 1)), np.tile(hover_input(params), (ocp.N, 1))
    ps = ocp.node_parameters(0.0)
    data = qp.assemble(ocp.linearize(xs, us, ps, ocp.windows(xs, ps)), xs, us)
    root = rng.standard_normal((ocp.N, nz, nz))
    psd = root @ root.transpose(0, 2, 1)
    added = qp.add_curvature(data, psd, np.zeros((S.NX, S.NX)))
    np.testing.assert_allclose(added.Q[:ocp.N] - data.Q[:ocp.N], psd[:, :S.NX, :S.NX], atol=1e-9)
    np.testing.assert_allclose(added.R - data.R, psd[:, S.NX:, S.NX:], atol=1e-9)
    np.testing.assert_allclose(added.S - data.S, psd[:, S.NX:, :S.NX], atol=1e-9)
    unchanged = qp.add_curvature(data, -psd, -np.eye(S.NX))
    np.testing.assert_allclose(unchanged.Q, data.Q, atol=1e-9)
    mixed = qp.add_curvature(data, root + root.transpose(0, 2, 1), np.zeros((S.NX, S.NX)))
    for k in range(ocp.N):
        hk = np.block([[mixed.Q[k], mixed.S[k].T], [mixed.S[k], mixed.R[k]]])
        assert np.linalg.eigvalsh(hk).min() > -1e-9


def test_a_gap_below_the_systems_extent_is_blocked_on_the_vehicles_side(params):
    base = load_scenario(data_dir("ocp") / "fig4a.toml")
    extent = smallest_vertical_extent(params, base.bounds)
    margin = 2 * base.constraints.margin
    cases = [  # (tunnel, start, expected blocked, expected face normal)
        (Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.375, 1.625)), (0.0, 0.0, 1.0), True, (-1.0, 0.0)),
        (Tunnel(x=(2.0, 4.0), y=(-0.5, 0.5), z=(1.35, 1.65)), (0.0, 0.0, 1.0), False, (-1.0, 0.0)),
        (Tunnel(x=(-4.0, -2.0), y=(-0.5, 0.5), z=(1.4, 1.6)), (0.0, 0.0, 1.0), True, (1.0, 0.0)),
        (Tunnel(x=(-0.5, 0.5), y=(2.0, 3.0), z=(1.4, 1.6)), (0.0, 0.0, 1.0), True, (0.0, -1.0)),
    ]
    for tunnel, start, blocked, normal in cases:
        scenario = base.replace(tunnels=(tunnel,), start_load_position=np.array(start))
        (passage,) = ob.decide_passages(scenario, params)
        assert passage.blocked == (tunnel.gap < extent + margin - 1e-9) == blocked
        assert passage.normal == normal
        if blocked:
            assert passage.reason == (f"tunnel 0 gap {tunnel.gap:.3g} m below the system's {extent:.3g} m extent "
                                      f"plus 2 x {base.constraints.margin:.3g} m margin")
    # the stop point: the goal moved onto the start's side, the quadrotor's radius and twice stop_distance clear
    scenario = base.replace(tunnels=(cases[0][0],))
    passages = ob.decide_passages(scenario, params)
    stop = ob.stop_point(scenario, params, passages)
    expected_x = 2.0 - params.geometry.quadrotor_radius - 2 * base.constraints.stop_distance
    np.testing.assert_allclose(stop, [expected_x, 0.0, 1.0])
    assert Transcription(params, scenario).blocked == passages
    # strict mode asks the paper's question: nothing is blocked
    strict = scenario.replace(cost=dataclasses.replace(scenario.cost, mode="strict"))
    assert not any(p.blocked for p in ob.decide_passages(strict, params))
    assert Transcription(params, strict).ng == 0


def test_the_back_off_moves_each_bodys_plate_rows_by_its_own_amount(params, random_state):
    """`Transcription.set_backoff`: with a back-off (b_L, b_Q) the load's two slab rows grow by w b_L and the
    quadrotor's eight by w b_Q (w the footprint weight), at the node and the midpoint; the tension rows do not move.
    Only parameters change (the same compiled functions)."""
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").with_horizon(N=6, dt=0.06)
    ocp = Transcription(params, scenario)
    rng = np.random.default_rng(RNG_SEED + 7)
    xs = np.array([random_state(rng) for _ in range(ocp.N + 1)])
    xs[:, 0] = rng.uniform(1.9, 4.1, ocp.N + 1)  # about the footprint: weights between 0 and 1
    us = hover_input(params) + 0.3 * rng.standard_normal((ocp.N, S.NU))
    ps0 = ocp.node_parameters(0.0).copy()
    ws = ocp.windows(xs, ps0)
    g0 = ocp.row_values(xs, us, ps0, ws)
    backoff = np.array([0.004, 0.007])
    ocp.set_backoff(backoff)
    ps = ocp.node_parameters(0.0)
    np.testing.assert_array_equal(ps[ocp.backoff_slice], np.repeat(backoff[:, None], ocp.N + 1, axis=1))
    g = ocp.row_values(xs, us, ps, ws)
    per_body = np.r_[[backoff[0]] * 2, [backoff[1]] * (ob.ROWS_PER_TUNNEL - 2)]
    n = ob.ROWS_PER_TUNNEL
    for k in range(ocp.N + 1):
        node = ws[0, k] * per_body
        np.testing.assert_allclose(g[k, :n] - g0[k, :n], node, rtol=1e-9, atol=1e-12)
        if k < ocp.N:  # the midpoint's rows with the midpoint's weight (the larger node's); tension rows unchanged
            middle = max(ws[0, k], ws[0, k + 1]) * per_body
            np.testing.assert_allclose(g[k, n:2 * n] - g0[k, n:2 * n], middle, rtol=1e-9, atol=1e-12)
            np.testing.assert_array_equal(g[k, -2:], g0[k, -2:])
    with pytest.raises(ValueError, match="back-off"):
        ocp.set_backoff(np.array([-0.001, 0.0]))
