"""What every QP backend takes and returns: the structure (once), the stage-wise numbers (per solve), the solution.

The QP of one Gauss-Newton SQP iteration, in the variables of a step from the linearization point, stage by stage
(k = 0..N, no input at node N):

    minimize    sum_k 1/2 [dx_k; du_k]' [Q_k S_k'; S_k R_k] [dx_k; du_k] + q_k' dx_k + r_k' du_k
                + sum_k l1 . s_k + 1/2 l2 . s_k^2
    subject to  dx_0 = x0                                       (the embedded measurement: x_meas - x_0)
                A_k dx_k + B_k du_k - dx_{k+1} + b_k = 0        (k < N)
                u_low_k <= du_k <= u_high_k                     (k < N)
                x_low_k <= dx_k[x_bounded] <= x_high_k          (k >= 1)
                g_k + Gx_k dx_k + Gu_k du_k - s_k <= 0,  s_k >= 0   (the soft rows, ng per node)

Multipliers follow one convention in every backend: each row is written ``expression (==, <=) 0`` as above and
stationarity reads grad(cost) + sum_rows y_row grad(expression) = 0, with y >= 0 on the inequalities.

Row screening, shared by the backends: an inequality that cannot become active in this QP is left out of the interior
point, and the answer is still the full QP's. A row g + G dz <= 0 is kept when g + SCREEN_REACH_FACTOR |G| |dz_prev|
>= 0, |dz_prev| the largest step per component of the previous QP (`step_reach`; every row is kept at the first
solve): `rows_in_reach` for the soft rows, `bounds_in_reach` for the bounds (rows with G = +-1 on one variable).
After the solve every row left out is checked at the step (`violated_rows`, `violated_bounds`); the rows found
violated are put back and the QP solved again (then every row, if that happens `SCREEN_ROUNDS` times). A step that
meets every row left out, with their multipliers and slacks zero, is a KKT point of the full QP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from pulley_verify.ocp.linearization import SoftRowWeights

#: A row is screened out when it stays met after this many times the previous step's reach (module docstring); only
#: speed depends on it, the solution is the full QP's either way.
SCREEN_REACH_FACTOR = 3.0
#: Re-solves with the violated rows put back before every row is imposed.
SCREEN_ROUNDS = 2


@dataclass(frozen=True)
class QpStructure:
    """Sizes, bounded components, slack prices and structural nonzeros of the stage blocks (fixed at set-up)."""

    N: int
    nx: int
    nu: int
    x_bounded: np.ndarray  #: (nxb,) indices of the state components bounded at nodes 1..N
    soft: SoftRowWeights  #: prices of the ng soft rows' slacks
    #: boolean structural nonzeros: "Q" (nx, nx), "S" (nu, nx), "R" (nu, nu), "Q_N" (nx, nx), "A" (nx, nx),
    #: "B" (nx, nu), "Gx" (ng, nx), "Gu" (ng, nu); dense patterns are always valid, only slower
    patterns: dict[str, np.ndarray]

    @property
    def ng(self) -> int:
        return self.soft.ng

    @property
    def nxb(self) -> int:
        return self.x_bounded.size

    def check(self, data: StageQp) -> None:
        """Raise ValueError naming the field when ``data``'s shapes do not fit this structure."""
        N, nx, nu, ng, nxb = self.N, self.nx, self.nu, self.ng, self.nxb
        expected = {"Q": (N + 1, nx, nx), "S": (N, nu, nx), "R": (N, nu, nu), "q": (N + 1, nx), "r": (N, nu),
                    "A": (N, nx, nx), "B": (N, nx, nu), "b": (N, nx), "x0": (nx,), "u_low": (N, nu),
                    "u_high": (N, nu), "x_low": (N, nxb), "x_high": (N, nxb), "g": (N + 1, ng),
                    "Gx": (N + 1, ng, nx), "Gu": (N, ng, nu)}
        wrong = [f"{name} {getattr(data, name).shape} (expected {shape})" for name, shape in expected.items()
                 if getattr(data, name).shape != shape]
        if wrong:
            raise ValueError("QP data does not fit the QP's structure: " + ", ".join(wrong))


@dataclass(frozen=True)
class StageQp:
    """The numbers of one QP, stage by stage (see the module docstring); every array float64, C-contiguous."""

    Q: np.ndarray  #: (N + 1, nx, nx), Q_N the terminal block
    S: np.ndarray  #: (N, nu, nx)
    R: np.ndarray  #: (N, nu, nu)
    q: np.ndarray  #: (N + 1, nx)
    r: np.ndarray  #: (N, nu)
    A: np.ndarray  #: (N, nx, nx)
    B: np.ndarray  #: (N, nx, nu)
    b: np.ndarray  #: (N, nx) F(x_k, u_k) - x_{k+1}
    x0: np.ndarray  #: (nx,) the fixed dx_0
    u_low: np.ndarray  #: (N, nu) bounds on du_k
    u_high: np.ndarray
    x_low: np.ndarray  #: (N, nxb) bounds on dx_k[x_bounded], k = 1..N
    x_high: np.ndarray
    g: np.ndarray  #: (N + 1, ng)
    Gx: np.ndarray  #: (N + 1, ng, nx)
    Gu: np.ndarray  #: (N, ng, nu)

    def linear_cost(self, solution: StagewiseSolution, soft: SoftRowWeights) -> float:
        """The linear part of the objective at ``solution``: q.dx + r.du + l1.s (the directional derivative of the
        cost along the step, for a line search)."""
        return float(np.sum(self.q * solution.dxs) + np.sum(self.r * solution.dus)
                     + np.sum(solution.slacks * soft.l1))


@dataclass(frozen=True)
class StagewiseSolution:
    """A QP solution by stage: the primal step, the slacks and the multipliers (module docstring's convention)."""

    dxs: np.ndarray  #: (N + 1, nx)
    dus: np.ndarray  #: (N, nu)
    slacks: np.ndarray  #: (N + 1, ng)
    dynamics: np.ndarray  #: (N, nx) of A_k dx_k + B_k du_k - dx_{k+1} + b_k = 0
    u_upper: np.ndarray  #: (N, nu) of du_k - u_high_k <= 0
    u_lower: np.ndarray  #: (N, nu) of u_low_k - du_k <= 0
    x_upper: np.ndarray  #: (N, nxb) of the state bounds at nodes 1..N
    x_lower: np.ndarray
    rows: np.ndarray  #: (N + 1, ng) of the soft rows


@dataclass
class QpResult:
    """One QP solve: the solution by stage, the solver's status and statistics."""

    solution: StagewiseSolution
    status: str
    solved: bool
    iterations: int
    solve_time: float  #: s, the solver's own timer
    backend: str = ""  #: the backend whose solution this is (the fallback's when the primary failed)

    @property
    def dxs(self) -> np.ndarray:
        return self.solution.dxs

    @property
    def dus(self) -> np.ndarray:
        return self.solution.dus

    @property
    def slacks(self) -> np.ndarray:
        return self.solution.slacks

    @property
    def step_size(self) -> float:
        """max |dx|, |du| (the slacks are not a step)."""
        return float(max(np.max(np.abs(self.dxs)), np.max(np.abs(self.dus))))


def failed_solution(structure: QpStructure) -> StagewiseSolution:
    """An all-NaN solution, for a result whose solver failed before producing numbers."""
    N, nx, nu, ng, nxb = structure.N, structure.nx, structure.nu, structure.ng, structure.nxb

    def nan(*shape):
        return np.full(shape, np.nan)

    return StagewiseSolution(dxs=nan(N + 1, nx), dus=nan(N, nu), slacks=nan(N + 1, ng), dynamics=nan(N, nx),
                             u_upper=nan(N, nu), u_lower=nan(N, nu), x_upper=nan(N, nxb), x_lower=nan(N, nxb),
                             rows=nan(N + 1, ng))


@runtime_checkable
class QpBackend(Protocol):
    """A QP solver for one `QpStructure`, set up once, then solving any number of `StageQp`s of that structure.

    Implementations take ``(structure, *, tolerance, max_iter)`` in their constructor. ``solve`` never raises on a
    numerical failure: it returns a result with ``solved = False`` and the solver's status; data of the wrong shapes
    is a ValueError naming them. ``load`` then ``solve_loaded(x0)`` is ``solve`` in two phases (the two-phase RTI):
    everything is handed over first, and only the fixed dx_0 at the second call.

    The advanced-step feedback (``has_sensitivity``): ``solve_prepared`` solves the loaded QP at its own dx_0 (the
    preparation phase), then ``sensitivity_feedback(x0)`` returns the solution with dx_0 = ``x0`` from that one by a
    single sensitivity solve, or None when the result is not a solution of the QP (the active set changed), and
    ``solve_loaded(x0)`` must solve it. A backend without ``has_sensitivity`` returns None there.
    """

    name: str
    has_sensitivity: bool

    def solve(self, data: StageQp) -> QpResult: ...

    def load(self, data: StageQp) -> None: ...

    def solve_loaded(self, x0: np.ndarray) -> QpResult: ...

    def solve_prepared(self) -> QpResult: ...

    def sensitivity_feedback(self, x0: np.ndarray) -> QpResult | None: ...


# --- row screening (module docstring) ---------------------------------------------------------------------------
def step_reach(dxs: np.ndarray, dus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(|dx| (nx,), |du| (nu,)): the largest step per component of a solution, the next screening's reach."""
    return np.abs(dxs).max(axis=0), np.abs(dus).max(axis=0)


def rows_in_reach(data: StageQp, reach: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Boolean (N + 1, ng): the soft rows that a step of SCREEN_REACH_FACTOR times ``reach`` (`step_reach`) could
    make active, g + F (|Gx| |dx| + |Gu| |du|) >= 0; every row when ``reach`` is None."""
    if reach is None:
        return np.ones(data.g.shape, dtype=bool)
    reach_x, reach_u = reach
    value = np.abs(data.Gx) @ reach_x
    value[:-1] += np.abs(data.Gu) @ reach_u
    return data.g + SCREEN_REACH_FACTOR * value >= 0.0


def row_values(data: StageQp, dxs: np.ndarray, dus: np.ndarray) -> np.ndarray:
    """(N + 1, ng): g + Gx dx + Gu du of the soft rows at the step (dxs (N + 1, nx), dus (N, nu))."""
    value = data.g + np.matmul(data.Gx, dxs[:, :, None])[:, :, 0]
    value[:-1] += np.matmul(data.Gu, dus[:, :, None])[:, :, 0]
    return value


def violated_rows(data: StageQp, dxs: np.ndarray, dus: np.ndarray) -> np.ndarray:
    """Boolean (N + 1, ng): the soft rows that the step violates, `row_values` > 0 (a violated row needs a positive
    slack, so it cannot be left out)."""
    return row_values(data, dxs, dus) > 0.0


def bounds_in_reach(data: StageQp, reach: tuple[np.ndarray, np.ndarray] | None,
                    x_bounded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (N, nu, 2) and (N, nxb, 2), [..., 0] the upper and [..., 1] the lower bounds of du_k and of
    dx_k[x_bounded] (k = 1..N) that a step of SCREEN_REACH_FACTOR times ``reach`` could reach; all when None."""
    if reach is None:
        return (np.ones((*data.u_high.shape, 2), dtype=bool), np.ones((*data.x_high.shape, 2), dtype=bool))
    reach_u = SCREEN_REACH_FACTOR * reach[1]
    reach_x = SCREEN_REACH_FACTOR * reach[0][x_bounded]
    return (np.stack([reach_u - data.u_high >= 0.0, data.u_low + reach_u >= 0.0], axis=-1),
            np.stack([reach_x - data.x_high >= 0.0, data.x_low + reach_x >= 0.0], axis=-1))


def violated_bounds(data: StageQp, dxs: np.ndarray, dus: np.ndarray,
                    x_bounded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (N, nu, 2) and (N, nxb, 2) as in `bounds_in_reach`: the bounds that the step violates."""
    x = dxs[1:, x_bounded]
    return (np.stack([dus > data.u_high, dus < data.u_low], axis=-1),
            np.stack([x > data.x_high, x < data.x_low], axis=-1))
