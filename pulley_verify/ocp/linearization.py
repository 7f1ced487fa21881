"""The linearization of the multiple-shooting NLP at one iterate: the typed contract between the transcription
(which evaluates it) and the QP (which assembles and solves it).

Shapes: N intervals, nx = 20 states, nu = 5 inputs, nr stage residuals, nr_N terminal residuals, ng inequality
rows per node (ng = 0: no rows). Everything is a numpy array in SI units.

Inequality rows are *soft*: at node k (0..N) the QP imposes ``g[k] + Gx[k] dx_k + Gu[k] du_k <= s_k`` with a
slack ``s_k >= 0`` per row, priced ``l1 . s_k + 1/2 l2 . s_k^2`` (`SoftRowWeights`), an exact penalty, so every QP
is feasible and a violation is visible as a nonzero slack. At node 0, dx_0 is fixed: zero when the QP is linearized at
the measured state, x_meas - x_pred when the two-phase RTI linearized it at the predicted state (then ``Gx[0]`` acts
too); at node N there is no input and ``Gu[N]`` is zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Linearization:
    """Dynamics, least-squares residuals and inequality rows of all intervals, evaluated at (xs, us)."""

    x_next: np.ndarray  #: (N, nx) F(x_k, u_k), the RK4 step of each interval
    A: np.ndarray  #: (N, nx, nx) dF/dx
    B: np.ndarray  #: (N, nx, nu) dF/du
    r: np.ndarray  #: (N, nr) stage residuals, J = 1/2 sum |r_k|^2 + 1/2 |r_N|^2
    Jx: np.ndarray  #: (N, nr, nx)
    Ju: np.ndarray  #: (N, nr, nu)
    r_N: np.ndarray  #: (nr_N,) terminal residual
    Jx_N: np.ndarray  #: (nr_N, nx)
    g: np.ndarray  #: (N + 1, ng) inequality rows g(x_k, u_k) <= 0 (m or N, scaled as the transcription documents)
    Gx: np.ndarray  #: (N + 1, ng, nx)
    Gu: np.ndarray  #: (N + 1, ng, nu); Gu[N] = 0

    @property
    def N(self) -> int:
        return self.x_next.shape[0]

    @property
    def ng(self) -> int:
        return self.g.shape[1]

    def non_finite(self) -> list[str]:
        """Names of the fields that hold a NaN or an infinity (empty when all are finite). A field's sum is finite
        when every entry is (a NaN or an infinity makes it NaN or infinite; finite entries overflow it only beyond
        1e308): one pass per field, and the entries are looked at only when a sum is not finite."""
        fields = [getattr(self, name) for name in self.__dataclass_fields__]
        if all(np.isfinite(np.sum(field)) for field in fields):
            return []
        return [name for name, field in zip(self.__dataclass_fields__, fields, strict=True)
                if not np.all(np.isfinite(field))]


@dataclass(frozen=True)
class SoftRowWeights:
    """Exact-penalty prices of the slacks of the ng inequality rows (the same at every node)."""

    l1: np.ndarray  #: (ng,) linear price per unit of violation (must exceed the rows' multipliers to be exact)
    l2: np.ndarray  #: (ng,) quadratic price

    def __post_init__(self) -> None:
        l1, l2 = np.asarray(self.l1, dtype=float), np.asarray(self.l2, dtype=float)
        if l1.shape != l2.shape or l1.ndim != 1:
            raise ValueError(f"soft-row prices must be two vectors of one length, got {l1.shape} and {l2.shape}")
        if np.any(l1 < 0) or np.any(l2 <= 0):
            raise ValueError(f"soft-row prices need l1 >= 0 and l2 > 0, got l1 = {l1.tolist()}, l2 = {l2.tolist()}")
        object.__setattr__(self, "l1", l1)
        object.__setattr__(self, "l2", l2)

    @property
    def ng(self) -> int:
        return self.l1.size

    @classmethod
    def none(cls) -> SoftRowWeights:
        """No inequality rows."""
        return cls(np.zeros(0), np.zeros(0))
