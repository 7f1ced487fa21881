"""Direct multiple shooting of the OCP (17)-(20): RK4 intervals, the cost (12) as least-squares residuals, soft
inequality rows, bounds.

Every function is built once per (parameters, scenario structure) and evaluated for all shooting intervals at once
(`casadi.Function.map`). Goal, hover input, tunnel geometry, the plate rows' back-off (`Transcription.set_backoff`)
and the estimated disturbance d (the last `S.ND` entries, `Transcription.d_slice`) are per-node *parameters*, so a
changed goal, a moving tunnel or a new estimate needs no rebuild. The dynamics are the ``[model] dynamics`` model's,
``f(x, u, d)``. The cost's terms are the named functions of `pulley_verify.ocp.cost`, the rows those of
`pulley_verify.obstacles`; this module only assembles them.

Stage residual r_k: load position (3), the rest of the state (17), input (5) and, in "strict" mode with tunnels, the
potential (11); the terminal residual has the 20 state entries. J = sum_k 1/2 |r_k|^2 + 1/2 |r_N|^2.

Inequality rows ("extended" mode; `Linearization`): at each node k = 0..N-1, for every tunnel the rows of
`obstacles.tunnel_rows_sym` at x_k and at the interval's midpoint x_{k+1/2} (an RK4 half step from x_k with u_k),
then the tension rows T_min - T(x_k, u_k) and T_min - T(x_{k+1/2}, u_k) (N). At node N the geometry rows at x_N
(no input: the midpoint and tension slots are constant -1, always met). Geometry rows are in m, tension rows in N.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from pulley_verify import obstacles as ob
from pulley_verify import state as S
from pulley_verify.codegen import BufferedCall, compile_functions
from pulley_verify.dynamics import (
    build_model_dynamics,
    build_model_tension,
    hover_input,
    paper_hover_input,
    rk4_step_function,
)
from pulley_verify.errors import ConfigError
from pulley_verify.ocp import cost as C
from pulley_verify.ocp.linearization import Linearization, SoftRowWeights
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario

NR_STATE = 20  #: residual entries on the state (the terminal residual has these only)
BACKOFFS = 2  #: node parameters of the plate rows' back-off: the load's and the quadrotor's (m)


def stage_residual_size(n_tunnels: int, mode: str) -> int:
    """Entries of the stage residual: state 20, input 5 and, in "strict" mode with tunnels, the potential 11."""
    return NR_STATE + S.NU + (ob.CABLE_POINTS if mode == "strict" and n_tunnels else 0)


def row_count(n_tunnels: int, mode: str) -> int:
    """Inequality rows per node: 2 x `ob.ROWS_PER_TUNNEL` (10) per tunnel (node and midpoint) and 2 tension rows
    ("extended"), else 0."""
    return 2 * ob.ROWS_PER_TUNNEL * n_tunnels + 2 if mode == "extended" else 0


@dataclass(frozen=True)
class BoundsVectors:
    """Lower and upper bounds of the inputs (5) and the bounded state components at nodes 1..N."""

    u_low: np.ndarray
    u_high: np.ndarray
    x_index: np.ndarray  #: indices of the bounded state components: L, roll, pitch
    x_low: np.ndarray
    x_high: np.ndarray


class Transcription:
    """The NLP of one scenario: dynamics, residuals, rows, footprint weights, bounds and parameters, as built
    CasADi functions."""

    def __init__(self, params: PhysicalParams, scenario: Scenario) -> None:
        self.params, self.scenario = params, scenario
        h = scenario.horizon
        self.N, self.dt = h.N, h.dt
        self.n_tunnels = len(scenario.tunnels)
        self.n_p = S.NX + S.NU + self.n_tunnels * ob.TUNNEL_PARAMS + BACKOFFS + S.ND
        self.d_slice = slice(self.n_p - S.ND, self.n_p)  #: the disturbance's rows of the node parameters
        #: the plate rows' back-off of the load and of the quadrotor (m), before the disturbance
        self.backoff_slice = slice(self.d_slice.start - BACKOFFS, self.d_slice.start)
        self.dynamics = scenario.model.dynamics
        self.disturbance = np.zeros(S.ND)
        self.backoff = np.zeros(BACKOFFS)
        mode = scenario.cost.mode
        self.extended = mode == "extended"
        self.nr = stage_residual_size(self.n_tunnels, mode)
        self.ng = row_count(self.n_tunnels, mode)
        #: which tunnels can be passed (geometry, before the run), and the goal or the stop point in front of a
        #: blocked tunnel
        self.passages = ob.decide_passages(scenario, params)
        self.goal_position = ob.stop_point(scenario, params, self.passages)
        self.bounds = scenario_bounds(scenario)
        # before any build; the model's own rest input (the paper's u_des has M = 0, which the paper's model cannot
        # rest with: `hover_input`)
        check_rest_within_limits(params, scenario, hover_input(params, self.dynamics), self.bounds, self.extended)
        locked = scenario.plant.lock_pulley
        self.f = build_model_dynamics(params, self.dynamics, locked_pulley=locked)
        self.tension = build_model_tension(params, self.dynamics, locked_pulley=locked)
        self.F = rk4_step_function(self.f, h.dt, h.rk4_steps)
        self.F_half = rk4_step_function(self.f, 0.5 * h.dt, h.rk4_steps, name="F_half")
        self._build()
        self.soft_rows = self._soft_row_weights()
        # node parameters of static tunnels are computed once, not per MPC step
        self._moving = any(any(v != 0.0 for v in tunnel.velocity) for tunnel in scenario.tunnels)
        self._set_parameters()
        self._parameter_velocity = np.zeros(self.n_p)  # d(parameters)/dt of moving tunnels
        for j, tunnel in enumerate(scenario.tunnels):
            base = S.NX + S.NU + j * ob.TUNNEL_PARAMS
            vx, vy, vz = tunnel.velocity
            for index, speed in ((ob.X1, vx), (ob.X2, vx), (ob.Y1, vy), (ob.Y2, vy), (ob.Z1, vz), (ob.Z2, vz)):
                self._parameter_velocity[base + index] = speed

    # --- parameters --------------------------------------------------------------------------------------------
    def _set_parameters(self) -> None:
        """The node parameters at t = 0 (goal or stop point, u_des, tunnels) of the current passages."""
        tunnels = ob.tunnel_parameters(self.scenario, self.params, 0.0, passages=self.passages)
        self._static_parameters = np.concatenate([self.x_des(), self.u_des(), tunnels, self.backoff,
                                                  self.disturbance])
        self._static_columns = np.repeat(self._static_parameters[:, None], self.N + 1, axis=1)
        self._static_columns.setflags(write=False)

    def block(self, index: int, load_position: np.ndarray, t: float, why: str) -> None:
        """Block tunnel ``index`` during the run (its rows could not be met): its rows become the keep-out
        half-space on the side of ``load_position`` (m) at time ``t`` (s), and the goal the stop point in front of
        it. Only parameters change: nothing is rebuilt."""
        tunnel = self.scenario.tunnels[index].at(t)
        passages = list(self.passages)
        passages[index] = dataclasses.replace(passages[index], blocked=True, why=why,
                                              normal=ob.face_toward(tunnel, load_position))
        self.set_passages(tuple(passages))

    def set_passages(self, passages: tuple[ob.Passage, ...]) -> None:
        """Which tunnels are blocked (`block`, or undoing it), and with them the goal or stop point; parameters
        only."""
        self.passages = tuple(passages)
        self.goal_position = ob.stop_point(self.scenario, self.params, self.passages)
        self._set_parameters()

    def x_des(self) -> np.ndarray:
        """The desired hanging state: at the goal, or at the stop point in front of a blocked tunnel."""
        return S.hanging_state(self.goal_position, self.scenario.goal_cable_length)

    def u_des(self) -> np.ndarray:
        """The input the cost aims at: the hanging equilibrium of the model under the current disturbance estimate
        ("extended"), or the paper's u_des ("strict")."""
        if not self.extended:
            return paper_hover_input(self.params)
        return hover_input(self.params, self.dynamics, self.disturbance)

    def set_disturbance(self, d: np.ndarray) -> None:
        """The disturbance (7,) of every node from now on (the estimator's), and the input target that balances it."""
        d = np.asarray(d, dtype=float)
        if d.shape != (S.ND,) or not np.all(np.isfinite(d)):
            raise ValueError(f"a disturbance must be {S.ND} finite numbers, got {d}")
        if np.array_equal(d, self.disturbance):
            return
        self.disturbance = d.copy()
        self._set_parameters()

    def set_backoff(self, backoff: np.ndarray) -> None:
        """The plate rows' back-off (2,) of the load's and the quadrotor's heights (m, >= 0) at every node from now
        on (`pulley_verify.estimator.height_backoff`): each keeps that much more than the margin from a plate."""
        backoff = np.asarray(backoff, dtype=float)
        if backoff.shape != (BACKOFFS,) or not np.all(np.isfinite(backoff)) or np.any(backoff < 0.0):
            raise ValueError(f"a back-off must be {BACKOFFS} finite numbers >= 0 (m), got {backoff}")
        if np.array_equal(backoff, self.backoff):
            return
        self.backoff = backoff.copy()
        self._set_parameters()

    @property
    def blocked(self) -> tuple[ob.Passage, ...]:
        """The blocked tunnels that moved the goal to a stop point or were blocked during the run (empty when the
        goal is reachable)."""
        goal_moved = not np.array_equal(self.goal_position, self.scenario.goal_load_position)
        return tuple(p for p in self.passages if p.blocked and (goal_moved or p.why))

    def node_parameters(self, t: float) -> np.ndarray:
        """Parameters (n_p, N + 1) of the nodes of a horizon starting at time ``t`` (s), each at its own time.

        A moving tunnel is a pure translation, so only its coordinates change with time: they are the parameters at
        t = 0 plus velocity * (node time), one vectorized update (`ob.tunnel_parameters` at each node's time gives
        the same numbers; a test checks it).
        """
        if not self._moving:
            return self._static_columns
        times = t + self.dt * np.arange(self.N + 1)
        return self._static_parameters[:, None] + self._parameter_velocity[:, None] * times[None, :]

    # --- symbolic functions ------------------------------------------------------------------------------------
    def _tunnels(self, p):
        base = S.NX + S.NU
        return [p[base + j * ob.TUNNEL_PARAMS: base + (j + 1) * ob.TUNNEL_PARAMS] for j in range(self.n_tunnels)]

    def _huber(self) -> float | None:
        return self.scenario.cost.huber_delta if self.extended else None

    def _stage_residual(self, x, u, p):
        """Residual r_k of one stage, whose 1/2 |r_k|^2 is its cost: J1 + J2 of (12), the terms of
        `pulley_verify.ocp.cost` this mode uses, stacked (the terminal residual: `cost.terminal_residual`)."""
        sc = self.scenario
        x_des, u_des = p[:S.NX], p[S.NX:S.NX + S.NU]
        blocks = [C.load_position_residual(x, x_des, sc.weights, self._huber()),
                  C.state_residual(x, x_des, sc.weights), C.input_residual(u, u_des, sc.weights)]
        if not self.extended and self.n_tunnels:
            blocks.append(C.potential_residual(x, self._tunnels(p), sc.potential, sc.weights))
        return ca.vertcat(*blocks)

    def _rows_at(self, x, p, w):
        """The geometry rows of every tunnel at one state (4 n_tunnels,)."""
        c = self.scenario.constraints
        backoff = p[self.backoff_slice]
        rows = [ob.tunnel_rows_sym(x, t, w[j], self.params, c.margin, c.stop_distance, (backoff[0], backoff[1]))
                for j, t in enumerate(self._tunnels(p))]
        return ca.vertcat(*rows, ca.SX.zeros(0))

    def _stage_rows(self, x, u, p, w, w_mid):
        """Rows of node k (ng,): geometry at x_k and x_{k+1/2}, then tension at both (see the module docstring)."""
        d = p[self.d_slice]
        x_mid = self.F_half(x, u, d)
        t_min = self.scenario.constraints.min_tension
        return ca.vertcat(self._rows_at(x, p, w), self._rows_at(x_mid, p, w_mid),
                          t_min - self.tension(x, u, d), t_min - self.tension(x_mid, u, d))

    def _terminal_rows(self, x, p, w):
        inactive = -ca.DM.ones(ob.ROWS_PER_TUNNEL * self.n_tunnels + 2)
        return ca.vertcat(self._rows_at(x, p, w), inactive)

    def _build(self) -> None:
        """Build each per-node function once, compile them to C (cached), and map them over the horizon."""
        N, nt = self.N, max(self.n_tunnels, 1)
        sc = self.scenario
        x, u, d = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU), ca.SX.sym("d", S.ND)
        p, w, w_mid = ca.SX.sym("p", self.n_p), ca.SX.sym("w", nt), ca.SX.sym("w_mid", nt)
        x_next = self.F(x, u, d)
        a, b = ca.jacobian(x_next, x), ca.jacobian(x_next, u)
        dynamics = ca.Function("dynamics_linearization", [x, u, d], [x_next, a, b], ["x", "u", "d"],
                               ["x_next", "A", "B"])
        shoot = ca.Function("shoot", [x, u, d], [x_next], ["x", "u", "d"], ["x_next"])
        r = self._stage_residual(x, u, p)
        jx, ju = ca.jacobian(r, x), ca.jacobian(r, u)
        stage = ca.Function("stage_residual", [x, u, p], [r], ["x", "u", "p"], ["r"])
        stage_lin = ca.Function("stage_linearization", [x, u, p], [r, jx, ju], ["x", "u", "p"], ["r", "Jx", "Ju"])
        r_terminal = C.terminal_residual(x, p[:S.NX], sc.weights, self._huber())
        jx_terminal = ca.jacobian(r_terminal, x)
        terminal = ca.Function("terminal_residual", [x, p], [r_terminal], ["x", "p"], ["r"])
        terminal_lin = ca.Function("terminal_linearization", [x, p], [r_terminal, jx_terminal], ["x", "p"],
                                   ["r", "Jx"])
        c = sc.constraints
        widening = ob.footprint_widening_sym(x, self.params.geometry.quadrotor_radius, c.footprint_edge,
                                             0.5 * self.dt)
        weights = [ob.footprint_weight_sym(x, t, widening, c.footprint_edge) for t in self._tunnels(p)]
        while len(weights) < nt:
            weights.append(ca.SX(0))
        window = ca.Function("window", [x, p], [ca.vertcat(*weights)], ["x", "p"], ["w"])
        groups = [("dynamics", [dynamics, shoot]), ("cost", [stage, stage_lin, terminal, terminal_lin, window])]
        patterns_g = {"Gx": np.zeros((0, S.NX), dtype=bool), "Gu": np.zeros((0, S.NU), dtype=bool)}
        if self.ng:
            g = self._stage_rows(x, u, p, w, w_mid)
            gx, gu = ca.jacobian(g, x), ca.jacobian(g, u)
            g_n = self._terminal_rows(x, p, w)
            gx_n = ca.jacobian(g_n, x)
            rows = ca.Function("rows", [x, u, p, w, w_mid], [g], ["x", "u", "p", "w", "w_mid"], ["g"])
            rows_lin = ca.Function("rows_linearization", [x, u, p, w, w_mid], [g, gx, gu],
                                   ["x", "u", "p", "w", "w_mid"], ["g", "Gx", "Gu"])
            terminal_rows = ca.Function("terminal_rows", [x, p, w], [g_n, gx_n], ["x", "p", "w"], ["g", "Gx"])
            groups.append(("rows", [rows, rows_lin, terminal_rows]))
            patterns_g = {"Gx": _pattern(gx) | _pattern(gx_n), "Gu": _pattern(gu)}
        #: structural nonzeros of the per-interval Jacobians (exact zeros elsewhere, at every point)
        self.patterns = {
            "A": _pattern(a), "B": _pattern(b), "Jx": _pattern(jx), "Ju": _pattern(ju), "Jx_N": _pattern(jx_terminal),
            **patterns_g,
        }
        mode = sc.solver.codegen
        self.codegen = [compile_functions(name, functions, mode) for name, functions in groups]
        fn = {name: f for group in self.codegen for name, f in group.functions.items()}
        self.dynamics_linearization = fn["dynamics_linearization"].map(N)
        self.shoot = fn["shoot"].map(N)
        self.stage_map = fn["stage_residual"].map(N)
        self.stage_linearization = fn["stage_linearization"].map(N)
        self.terminal = fn["terminal_residual"]
        self.terminal_linearization = fn["terminal_linearization"]
        self.window = fn["window"].map(N + 1)
        names = ["dynamics_linearization", "shoot", "stage_map", "stage_linearization", "terminal",
                 "terminal_linearization", "window"]
        if self.ng:
            self.rows = fn["rows"].map(N)
            self.rows_linearization = fn["rows_linearization"].map(N)
            self.terminal_rows = fn["terminal_rows"]
            names += ["rows", "rows_linearization", "terminal_rows"]
        self._calls = {name: BufferedCall(getattr(self, name)) for name in names}

    # --- the rows' curvature (the converged SQP) -----------------------------------------------------------------
    def _build_row_curvature(self) -> dict:
        """Once, on first use: the Hessians of y' g_k in (x_k, u_k) and of y' g_N in x_N, y the rows' multipliers,
        compiled like the rest; with their structural nonzeros."""
        nt = max(self.n_tunnels, 1)
        x, u = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
        p, w, w_mid, y = (ca.SX.sym("p", self.n_p), ca.SX.sym("w", nt), ca.SX.sym("w_mid", nt),
                          ca.SX.sym("y", self.ng))
        h = ca.hessian(ca.dot(y, self._stage_rows(x, u, p, w, w_mid)), ca.vertcat(x, u))[0]
        h_n = ca.hessian(ca.dot(y, self._terminal_rows(x, p, w)), x)[0]
        stage = ca.Function("row_curvature", [x, u, p, w, w_mid, y], [h], ["x", "u", "p", "w", "w_mid", "y"], ["H"])
        terminal = ca.Function("terminal_row_curvature", [x, p, w, y], [h_n], ["x", "p", "w", "y"], ["H"])
        group = compile_functions("row_curvature", [stage, terminal], self.scenario.solver.codegen)
        self.codegen.append(group)
        # a PSD projection fills in each connected block of the Hessian's graph: the patterns cover those blocks
        pattern, nx = _connected_blocks(_pattern(h) | np.pad(_pattern(h_n), (0, S.NU))), S.NX
        return {"stage": BufferedCall(group.functions["row_curvature"].map(self.N)),
                "terminal": BufferedCall(group.functions["terminal_row_curvature"]),
                "patterns": {"Q": pattern[:nx, :nx], "S": pattern[nx:, :nx], "R": pattern[nx:, nx:]}}

    @functools.cached_property
    def _row_curvature(self) -> dict:
        return self._build_row_curvature()

    def row_curvature_patterns(self) -> dict[str, np.ndarray]:
        """Structural nonzeros "Q" (20, 20), "S" (5, 20), "R" (5, 5) of the rows' curvature (`row_curvature`)."""
        if not self.ng:
            return {}
        return self._row_curvature["patterns"]

    def row_curvature(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray, ws: np.ndarray,
                      ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows' part of the Lagrangian's Hessian, sum_i y_i d2 g_i, at (xs, us) with multipliers ``ys``
        (N + 1, ng) >= 0 (footprint weights ``ws`` frozen): (N, 25, 25) in (x_k, u_k) for k < N, and (20, 20) in
        x_N. The Gauss-Newton Hessian leaves it out; the converged SQP adds its convex part (`GaussNewtonSqp`)."""
        N, nz = self.N, S.NX + S.NU
        call = self._row_curvature
        h = call["stage"](*self._row_inputs(xs, us, ps, ws), ys[:N].T)[0]
        h_n = call["terminal"](xs[N], ps[:, N], ws[:, N], ys[N])[0]
        return h.reshape(nz, N, nz).transpose(1, 0, 2), h_n

    def geometry_slack_per_tunnel(self, slacks: np.ndarray) -> np.ndarray:
        """The largest slack (m) of each tunnel's rows (nodes and midpoints) in a QP's slacks (N + 1, ng)."""
        nt = self.n_tunnels
        if not nt:
            return np.zeros(0)
        rows = slacks[:, :2 * ob.ROWS_PER_TUNNEL * nt].reshape(-1, 2, nt, ob.ROWS_PER_TUNNEL)
        return rows.max(axis=(0, 1, 3))

    def _soft_row_weights(self) -> SoftRowWeights:
        """Slack prices per row (`[constraints]`): geometry rows per m, tension rows per N."""
        if not self.ng:
            return SoftRowWeights.none()
        c = self.scenario.constraints
        geometry = 2 * ob.ROWS_PER_TUNNEL * self.n_tunnels
        l1 = np.concatenate([np.full(geometry, c.geometry_l1), np.full(2, c.tension_l1)])
        l2 = np.concatenate([np.full(geometry, c.geometry_l2), np.full(2, c.tension_l2)])
        return SoftRowWeights(l1, l2)

    @property
    def compiled(self) -> bool:
        """True when every function runs as compiled C."""
        return all(group.compiled for group in self.codegen)

    def build_report(self) -> dict:
        """What building cost: code generation and compilation per group, cache hits, fallbacks."""
        return {group.group: group.to_dict() for group in self.codegen}

    # --- numeric evaluation ------------------------------------------------------------------------------------
    def windows(self, xs: np.ndarray, ps: np.ndarray) -> np.ndarray:
        """Footprint weights (max(n_tunnels, 1), N + 1) of each tunnel at the node states ``xs`` (N + 1, 20), frozen
        at the linearization point (`obstacles.footprint_weight_sym`)."""
        return self._calls["window"](xs.T, ps)[0]

    def _row_inputs(self, xs, us, ps, ws):
        """Arguments of the mapped row functions: the midpoint rows take the larger of the two nodes' weights."""
        N = self.N
        return xs[:N].T, us.T, ps[:, :N], ws[:, :N], np.maximum(ws[:, :N], ws[:, 1:])

    def linearize(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray, ws: np.ndarray) -> Linearization:
        """All intervals at once: x_next, A, B (dynamics), r, Jx, Ju (stage), r_N, Jx_N (terminal) and the
        inequality rows g, Gx, Gu of nodes 0..N (footprint weights ``ws`` frozen)."""
        N, nx, nu, ng = self.N, S.NX, S.NU, self.ng
        x_next, a, b = self._calls["dynamics_linearization"](xs[:N].T, us.T, ps[self.d_slice, :N])
        r, jx, ju = self._calls["stage_linearization"](xs[:N].T, us.T, ps[:, :N])
        r_n, jx_n = self._calls["terminal_linearization"](xs[N], ps[:, N])
        g, gx, gu = np.zeros((N + 1, ng)), np.zeros((N + 1, ng, nx)), np.zeros((N + 1, ng, nu))
        if ng:
            g_k, gx_k, gu_k = self._calls["rows_linearization"](*self._row_inputs(xs, us, ps, ws))
            g_n, gx_n = self._calls["terminal_rows"](xs[N], ps[:, N], ws[:, N])
            g[:N], g[N] = g_k.T, g_n.ravel()
            gx[:N] = gx_k.reshape(ng, N, nx).transpose(1, 0, 2)
            gu[:N] = gu_k.reshape(ng, N, nu).transpose(1, 0, 2)
            gx[N] = gx_n
        return Linearization(
            x_next=x_next.T,
            A=a.reshape(nx, N, nx).transpose(1, 0, 2),
            B=b.reshape(nx, N, nu).transpose(1, 0, 2),
            r=r.T,
            Jx=jx.reshape(self.nr, N, nx).transpose(1, 0, 2),
            Ju=ju.reshape(self.nr, N, nu).transpose(1, 0, 2),
            r_N=r_n.ravel(),
            Jx_N=jx_n,
            g=g, Gx=gx, Gu=gu,
        )

    def row_values(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray, ws: np.ndarray) -> np.ndarray:
        """The inequality rows g (N + 1, ng) at (xs, us), footprint weights ``ws`` frozen (<= 0 where met)."""
        g = np.zeros((self.N + 1, self.ng))
        if self.ng:
            g[:self.N] = self._calls["rows"](*self._row_inputs(xs, us, ps, ws))[0].T
            g[self.N] = self._calls["terminal_rows"](xs[self.N], ps[:, self.N], ws[:, self.N])[0].ravel()
        return g

    def tracking_cost(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray) -> float:
        """J as assembled here (see `_stage_residual`): sum 1/2 |r_k|^2 + 1/2 |r_N|^2."""
        r = self._calls["stage_map"](xs[:self.N].T, us.T, ps[:, :self.N])[0]
        r_n = self._calls["terminal"](xs[self.N], ps[:, self.N])[0].ravel()
        return 0.5 * float(np.sum(r * r) + r_n @ r_n)

    def cost(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray, ws: np.ndarray) -> float:
        """The soft-constrained NLP's objective: J plus the exact penalty sum l1 v + 1/2 l2 v^2 of the rows'
        violations v = max(g, 0) (the footprint weights ``ws`` frozen)."""
        total = self.tracking_cost(xs, us, ps)
        if self.ng:
            v = np.maximum(self.row_values(xs, us, ps, ws), 0.0)
            total += float(np.sum(v @ self.soft_rows.l1 + 0.5 * (v * v) @ self.soft_rows.l2))
        return total

    def defects(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray | None = None) -> np.ndarray:
        """Shooting gaps F(x_k, u_k, d_k) - x_{k+1} (N, 20), d from ``ps`` (default: the current disturbance)."""
        ds = np.repeat(self.disturbance[:, None], self.N, axis=1) if ps is None else ps[self.d_slice, :self.N]
        return self._calls["shoot"](xs[:self.N].T, us.T, ds)[0].T - xs[1:]

def scenario_bounds(scenario: Scenario) -> BoundsVectors:
    """The input bounds and (16) as L_min + tightening <= L <= L_max - tightening at nodes 1..N, with the tilt
    bounds on roll and pitch."""
    b = scenario.bounds
    u_low = np.array([b.thrust[0], -b.moment, -b.moment, -b.moment, -b.pulley_torque])
    u_high = np.array([b.thrust[1], b.moment, b.moment, b.moment, b.pulley_torque])
    tight = b.cable_length_tightening
    length_low, length_high = b.cable_length[0] + tight, b.cable_length[1] - tight
    x_index = np.array([S.L, S.PHI.start, S.PHI.start + 1])
    x_low = np.array([length_low, -b.tilt, -b.tilt])
    x_high = np.array([length_high, b.tilt, b.tilt])
    return BoundsVectors(u_low=u_low, u_high=u_high, x_index=x_index, x_low=x_low, x_high=x_high)


#: The inputs in `scenario_bounds`' order: (name, unit, the key of its bound in the scenario's [bounds]).
INPUT_LIMITS = (("thrust f", "N", "thrust"), ("moment M_x", "N m", "moment"), ("moment M_y", "N m", "moment"),
                ("moment M_z", "N m", "moment"), ("pulley torque tau", "N m", "pulley_torque"))


def check_rest_within_limits(params: PhysicalParams, scenario: Scenario, u_rest: np.ndarray,
                             bounds: BoundsVectors, tautness_rows: bool) -> None:
    """A `ConfigError` naming the scenario's limit unless the vehicle can rest within it: ``u_rest`` (5,), the input
    that holds the load hanging still below a level quadrotor (`hover_input` of the MPC's model, undisturbed),
    inside the input ``bounds``, and the cable's tension at rest, m_L g (N), at least ``constraints.min_tension``
    where the tautness rows hold it (``tautness_rows``). Without a rest state the flight cannot settle: the MPC
    ends in solver faults (a hover thrust above its bound) or short of the goal (a load lighter than the minimum
    tension), with no word of why."""
    vehicle = f"m_Q = {params.m_Q:g} kg, m_L = {params.m_L:g} kg, r = {params.r:g} m"
    for i, (name, unit, key) in enumerate(INPUT_LIMITS):
        if key == "pulley_torque" and scenario.plant.lock_pulley:
            continue  # a locked pulley takes the cable's pull; its motor torque is not used
        if not bounds.u_low[i] <= u_rest[i] <= bounds.u_high[i]:
            limit = getattr(scenario.bounds, key)
            raise ConfigError(f"the vehicle cannot hover within it: holding the load still needs {name} = "
                              f"{u_rest[i]:.4g} {unit} ({vehicle})", file=scenario.source, key=f"bounds.{key}",
                              value=list(limit) if isinstance(limit, tuple) else limit)
    t_min, t_rest = scenario.constraints.min_tension, params.m_L * params.g
    if tautness_rows and t_min > t_rest:
        raise ConfigError(f"above the cable's tension at rest, m_L g = {t_rest:.4g} N (m_L = {params.m_L:g} kg): "
                          "no state at the goal meets it", file=scenario.source, key="constraints.min_tension",
                          value=t_min)


def _connected_blocks(pattern: np.ndarray) -> np.ndarray:
    """The symmetric (n, n) ``pattern`` with every connected component of its graph made dense: the nonzeros a
    matrix of this pattern can have after an eigendecomposition (a PSD projection)."""
    graph = pattern | pattern.T
    out = np.zeros_like(graph)
    unseen = set(np.nonzero(graph.any(axis=0))[0].tolist())
    while unseen:
        component, frontier = set(), {unseen.pop()}
        while frontier:
            component |= frontier
            frontier = set(np.nonzero(graph[sorted(frontier)].any(axis=0))[0].tolist()) - component
        unseen -= component
        index = np.array(sorted(component))
        out[np.ix_(index, index)] = True
    return out


def _pattern(expression: ca.SX) -> np.ndarray:
    """Boolean (rows, cols) array of the structural nonzeros of a CasADi matrix expression."""
    sparsity = expression.sparsity()
    mask = np.zeros(sparsity.shape, dtype=bool)
    rows, cols = sparsity.get_triplet()
    mask[np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)] = True
    return mask
