"""Direct multiple shooting of the OCP (17)-(20): RK4 intervals, J1 + J2 as least-squares residuals, bounds.

Every function is built once per (parameters, scenario structure) and evaluated for all shooting intervals at once
(`casadi.Function.map`). Goal, hover input and tunnel geometry are per-node *parameters*, so a changed goal or a
moving tunnel needs no rebuild.

Stage residual r_k (42 + 2 per tunnel): [position (3), p (3), Phi (3), v_L (3), omega (3), Omega (3), L - L_ref (1),
Ldot (1), u - u_des (5), sqrt(Q2) Lambda (11 + 4 rim points), mid-height pull (1), plate crossings (2 per tunnel),
tension penalty (1)],
each scaled by the square root of its weight, so that
J1 + J2 = sum_k 1/2 |r_k|^2 + 1/2 |r_N|^2 and the Gauss-Newton Hessian J^T J is exact for the quadratic part of J1.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from pulley_verify import obstacles as ob
from pulley_verify import state as S
from pulley_verify.codegen import BufferedCall, compile_functions
from pulley_verify.dynamics import build_dynamics, build_tension, hover_input, paper_hover_input, rk4_step_function
from pulley_verify.ocp.linearization import Linearization, SoftRowWeights
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario

NR_STATE = 20  #: residual entries on the state (the terminal residual has these only)


def stage_residual_size(n_tunnels: int) -> int:
    """Entries of the stage residual: state 20, input 5, potential 11 cable + 4 rim points, mid-height pull 1, one
    plate-crossing penalty per plate (2 per tunnel), and the tension penalty 1."""
    return NR_STATE + S.NU + ob.CABLE_POINTS + ob.RIM_POINTS + 1 + 2 * n_tunnels + 1


@dataclass(frozen=True)
class BoundsVectors:
    """Lower and upper bounds of the inputs (5) and the bounded state components at nodes 1..N."""

    u_low: np.ndarray
    u_high: np.ndarray
    x_index: np.ndarray  #: indices of the bounded state components: L, roll, pitch
    x_low: np.ndarray
    x_high: np.ndarray


class Transcription:
    """The NLP of one scenario: dynamics, residuals, windows, bounds and parameters, as built CasADi functions."""

    def __init__(self, params: PhysicalParams, scenario: Scenario) -> None:
        self.params, self.scenario = params, scenario
        h = scenario.horizon
        self.N, self.dt = h.N, h.dt
        self.n_tunnels = len(scenario.tunnels)
        self.n_p = S.NX + S.NU + self.n_tunnels * ob.TUNNEL_PARAMS
        self.nr = stage_residual_size(self.n_tunnels)
        self.extended = scenario.cost.mode == "extended"
        locked = scenario.plant.lock_pulley
        self.f = build_dynamics(params, locked_pulley=locked)
        self.tension = build_tension(params, locked_pulley=locked)
        self.F = rk4_step_function(self.f, h.dt, h.rk4_steps)
        self._build()
        self.bounds = self._bounds()
        # node parameters of static tunnels are computed once, not per MPC step
        self._moving = any(any(v != 0.0 for v in tunnel.velocity) for tunnel in scenario.tunnels)
        self._static_parameters = np.concatenate([self.x_des(), self.u_des(),
                                                  ob.tunnel_parameters(scenario, params, 0.0)])
        self._static_columns = np.repeat(self._static_parameters[:, None], self.N + 1, axis=1)
        self._static_columns.setflags(write=False)
        self._parameter_velocity = np.zeros(self.n_p)  # d(parameters)/dt of moving tunnels
        for j, tunnel in enumerate(scenario.tunnels):
            base = S.NX + S.NU + j * ob.TUNNEL_PARAMS
            vx, vy, vz = tunnel.velocity
            for index, speed in ((ob.X1, vx), (ob.X2, vx), (ob.Y1, vy), (ob.Y2, vy), (ob.Z1, vz), (ob.Z2, vz)):
                self._parameter_velocity[base + index] = speed

    # --- parameters --------------------------------------------------------------------------------------------
    def x_des(self) -> np.ndarray:
        return S.hanging_state(self.scenario.goal_load_position, self.scenario.goal_cable_length)

    def u_des(self) -> np.ndarray:
        return hover_input(self.params) if self.extended else paper_hover_input(self.params)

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

    def _state_residual(self, x, p, w):
        """State part of the stage residual, Q1^(1/2) (x - x_des), with the windowed L_ref and (extended mode) the
        pseudo-Huber position error; times sqrt(terminal_factor) it is the terminal residual (see `_stage_residual`)."""
        sc, wt = self.scenario, self.scenario.weights
        x_des = p[:S.NX]
        tunnels = self._tunnels(p)
        e_pos = x[S.X_L] - x_des[S.X_L]
        if self.extended:
            rho = ca.dot(e_pos, e_pos)
            delta = sc.cost.huber_delta
            e_pos = e_pos * ca.sqrt(2.0 / (1.0 + ca.sqrt(1.0 + rho / delta**2)))
        length_ref = x_des[S.L]
        for j, tunnel in enumerate(tunnels):
            length_ref = length_ref + w[j] * (tunnel[ob.L_SHORT] - x_des[S.L])
        blocks = [
            np.sqrt(wt.load_position) * e_pos,
            np.sqrt(wt.cable_direction) * (x[S.P] - x_des[S.P]),
            np.sqrt(wt.attitude) * (x[S.PHI] - x_des[S.PHI]),
            np.sqrt(wt.load_velocity) * x[S.V_L],
            np.sqrt(wt.cable_rate) * x[S.OMEGA],
            np.sqrt(wt.body_rate) * x[S.OMEGA_B],
            np.sqrt(wt.cable_length) * (x[S.L] - length_ref),
            np.sqrt(wt.cable_length_rate) * x[S.LDOT],
        ]
        return ca.vertcat(*blocks)

    def _stage_residual(self, x, u, p, w):
        """Residual r_k of one stage, whose 1/2 |r_k|^2 is its cost: J1 of (12), [x - x_des; u - u_des] scaled by
        Q1^(1/2) (the state part from `_state_residual`, which also gives the terminal term with L = terminal_factor
        Q1), J2's Q2^(1/2) Lambda (see `ob.potential_vector_sym`), and the extended mode's mid-height pull, plate
        crossings and tension penalty."""
        sc, wt = self.scenario, self.scenario.weights
        u_des = p[S.NX:S.NX + S.NU]
        input_weights = np.sqrt([wt.thrust, wt.moment, wt.moment, wt.moment, wt.pulley_torque])
        tunnels = self._tunnels(p)
        if tunnels:
            potential = ob.potential_vector_sym(x, tunnels, sc.potential.alpha, sc.potential.beta,
                                                self.params.geometry.quadrotor_radius if self.extended else None)
            if not self.extended:
                potential = ca.vertcat(potential, ca.SX.zeros(ob.RIM_POINTS))
        else:
            potential = ca.SX.zeros(ob.CABLE_POINTS + ob.RIM_POINTS)
        mid = ca.SX(0)
        crossings = []
        if self.extended:
            mid_z = x[S.X_L][2] - 0.5 * x[S.L] * x[S.P][2]
            for j, tunnel in enumerate(tunnels):
                mid = mid + w[j] * (mid_z - 0.5 * (tunnel[ob.Z1] + tunnel[ob.Z2]))
                crossings.append(ob.crossing_penalty_sym(x, tunnel, sc.potential.alpha, sc.potential.beta))
        else:
            crossings = [ca.SX.zeros(2) for _ in tunnels]
        if self.extended:
            # the cable must stay taut: softplus((T_min - T) / s) * s, zero to machine precision at hover
            softness = sc.cost.tension_softness
            shortfall = (sc.cost.min_tension - self.tension(x, u)) / softness
            slack = softness * ca.if_else(shortfall > 30, shortfall, ca.log1p(ca.exp(shortfall)))
        else:
            slack = ca.SX(0)
        return ca.vertcat(self._state_residual(x, p, w), input_weights * (u - u_des),
                          np.sqrt(wt.obstacle) * potential, np.sqrt(wt.tunnel_mid_height) * mid,
                          np.sqrt(wt.plate_crossing) * ca.vertcat(*crossings, ca.SX.zeros(0)),
                          np.sqrt(wt.tension) * slack)

    def _build(self) -> None:
        """Build each per-node function once, compile them to C (cached), and map them over the horizon."""
        N, nt = self.N, max(self.n_tunnels, 1)
        sc = self.scenario
        x, u = ca.SX.sym("x", S.NX), ca.SX.sym("u", S.NU)
        p, w = ca.SX.sym("p", self.n_p), ca.SX.sym("w", nt)
        x_next = self.F(x, u)
        a, b = ca.jacobian(x_next, x), ca.jacobian(x_next, u)
        dynamics = ca.Function("dynamics_linearization", [x, u], [x_next, a, b], ["x", "u"], ["x_next", "A", "B"])
        shoot = ca.Function("shoot", [x, u], [x_next], ["x", "u"], ["x_next"])
        r = self._stage_residual(x, u, p, w)
        jx, ju = ca.jacobian(r, x), ca.jacobian(r, u)
        stage = ca.Function("stage_residual", [x, u, p, w], [r], ["x", "u", "p", "w"], ["r"])
        stage_lin = ca.Function("stage_linearization", [x, u, p, w], [r, jx, ju], ["x", "u", "p", "w"],
                                ["r", "Jx", "Ju"])
        r_terminal = np.sqrt(sc.weights.terminal_factor) * self._state_residual(x, p, w)
        jx_terminal = ca.jacobian(r_terminal, x)
        terminal = ca.Function("terminal_residual", [x, p, w], [r_terminal], ["x", "p", "w"], ["r"])
        terminal_lin = ca.Function("terminal_linearization", [x, p, w], [r_terminal, jx_terminal],
                                   ["x", "p", "w"], ["r", "Jx"])
        windows = [ob.window_sym(x[S.X_L], t, sc.cost.window_softness, sc.cost.window_lateral_margin,
                                 sc.cost.window_lag) for t in self._tunnels(p)] if self.extended else []
        while len(windows) < nt:
            windows.append(ca.SX(0))
        window = ca.Function("window", [x, p], [ca.vertcat(*windows)], ["x", "p"], ["w"])
        #: structural nonzeros of the per-interval Jacobians (exact zeros elsewhere, at every point)
        self.patterns = {
            "A": _pattern(a), "B": _pattern(b), "Jx": _pattern(jx), "Ju": _pattern(ju), "Jx_N": _pattern(jx_terminal),
            "Gx": np.zeros((0, S.NX), dtype=bool), "Gu": np.zeros((0, S.NU), dtype=bool),  # inequality rows
        }
        #: prices of the slacks of the inequality rows (`Linearization`)
        self.soft_rows = SoftRowWeights.none()
        mode = sc.solver.codegen
        self.codegen = [compile_functions("dynamics", [dynamics, shoot], mode),
                        compile_functions("cost", [stage, stage_lin, terminal, terminal_lin, window], mode)]
        fn = {name: f for group in self.codegen for name, f in group.functions.items()}
        self.dynamics_linearization = fn["dynamics_linearization"].map(N)
        self.shoot = fn["shoot"].map(N)
        self.stage_map = fn["stage_residual"].map(N)
        self.stage_linearization = fn["stage_linearization"].map(N)
        self.terminal = fn["terminal_residual"]
        self.terminal_linearization = fn["terminal_linearization"]
        self.window = fn["window"].map(N + 1)
        self._calls = {name: BufferedCall(getattr(self, name)) for name in (
            "dynamics_linearization", "shoot", "stage_map", "stage_linearization", "terminal",
            "terminal_linearization", "window")}

    @property
    def compiled(self) -> bool:
        """True when every function runs as compiled C."""
        return all(group.compiled for group in self.codegen)

    def build_report(self) -> dict:
        """What building cost: code generation and compilation per group, cache hits, fallbacks."""
        return {group.group: group.to_dict() for group in self.codegen}

    # --- numeric evaluation ------------------------------------------------------------------------------------
    def windows(self, xs: np.ndarray, ps: np.ndarray) -> np.ndarray:
        """Window values (n_windows, N + 1) at the node states ``xs`` (N + 1, 20), frozen for the Jacobians."""
        return self._calls["window"](xs.T, ps)[0]

    def linearize(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray, ws: np.ndarray) -> Linearization:
        """All intervals at once: x_next, A, B (dynamics), r, Jx, Ju (stage), r_N, Jx_N (terminal) and the
        inequality rows g, Gx, Gu of nodes 0..N (none yet: ng = 0)."""
        N, nx, nu = self.N, S.NX, S.NU
        x_next, a, b = self._calls["dynamics_linearization"](xs[:N].T, us.T)
        r, jx, ju = self._calls["stage_linearization"](xs[:N].T, us.T, ps[:, :N], ws[:, :N])
        r_n, jx_n = self._calls["terminal_linearization"](xs[N], ps[:, N], ws[:, N])
        return Linearization(
            x_next=x_next.T,
            A=a.reshape(nx, N, nx).transpose(1, 0, 2),
            B=b.reshape(nx, N, nu).transpose(1, 0, 2),
            r=r.T,
            Jx=jx.reshape(self.nr, N, nx).transpose(1, 0, 2),
            Ju=ju.reshape(self.nr, N, nu).transpose(1, 0, 2),
            r_N=r_n.ravel(),
            Jx_N=jx_n,
            g=np.zeros((N + 1, 0)), Gx=np.zeros((N + 1, 0, nx)), Gu=np.zeros((N + 1, 0, nu)),
        )

    def cost(self, xs: np.ndarray, us: np.ndarray, ps: np.ndarray, ws: np.ndarray) -> float:
        """J1 + J2 = sum 1/2 |r_k|^2 + 1/2 |r_N|^2 (with the windows ``ws`` frozen)."""
        r = self._calls["stage_map"](xs[:self.N].T, us.T, ps[:, :self.N], ws[:, :self.N])[0]
        r_n = self._calls["terminal"](xs[self.N], ps[:, self.N], ws[:, self.N])[0].ravel()
        return 0.5 * float(np.sum(r * r) + r_n @ r_n)

    def defects(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Shooting gaps F(x_k, u_k) - x_{k+1} (N, 20)."""
        return self._calls["shoot"](xs[:self.N].T, us.T)[0].T - xs[1:]

    def _bounds(self) -> BoundsVectors:
        """Bounds at nodes 1..N: the inputs, |roll| and |pitch| <= tilt, and the cable length of (16) tightened by
        ``cable_length_tightening`` (m) so that L stays inside between nodes."""
        b = self.scenario.bounds
        u_low = np.array([b.thrust[0], -b.moment, -b.moment, -b.moment, -b.pulley_torque])
        u_high = np.array([b.thrust[1], b.moment, b.moment, b.moment, b.pulley_torque])
        tight = b.cable_length_tightening
        length_low, length_high = b.cable_length[0] + tight, b.cable_length[1] - tight
        x_index = np.array([S.L, S.PHI.start, S.PHI.start + 1])
        x_low = np.array([length_low, -b.tilt, -b.tilt])
        x_high = np.array([length_high, b.tilt, b.tilt])
        return BoundsVectors(u_low=u_low, u_high=u_high, x_index=x_index, x_low=x_low, x_high=x_high)


def _pattern(expression: ca.SX) -> np.ndarray:
    """Boolean (rows, cols) array of the structural nonzeros of a CasADi matrix expression."""
    sparsity = expression.sparsity()
    mask = np.zeros(sparsity.shape, dtype=bool)
    rows, cols = sparsity.get_triplet()
    mask[np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)] = True
    return mask
