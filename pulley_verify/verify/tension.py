"""Cable tension along a recorded run, from the model: T = -m_L p . (v_L' + g e3) of equation (6).

The paper assumes a taut cable and never checks it; a cable can only pull, so T <= 0 anywhere means the model's
motion is not physical there (the cable would go slack). T is evaluated at every fine sample with the input held
on its interval, and at the start of every interval with that interval's input (where u switches).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pulley_verify.dynamics import build_tension
from pulley_verify.params import PhysicalParams
from pulley_verify.run_record import TensionSummary


@dataclass
class TensionReport:
    """Cable tension samples (N) and the slack intervals among them."""

    times: np.ndarray  #: (n,) s, sorted
    tension: np.ndarray  #: (n,) N

    @property
    def min_tension(self) -> float:
        return float(self.tension.min())

    def slack_intervals(self) -> list[tuple[float, float]]:
        """Time intervals [start, end] (s) of consecutive samples with T <= 0."""
        slack = self.tension <= 0.0
        out, start = [], None
        for i, flag in enumerate(slack):
            if flag and start is None:
                start = i
            if start is not None and (not flag or i == len(slack) - 1):
                end = i if flag else i - 1
                out.append((float(self.times[start]), float(self.times[end])))
                start = None
        return out

    @property
    def taut(self) -> bool:
        return bool(np.all(self.tension > 0.0))

    def summary(self) -> TensionSummary:
        """What verify.json records of the tension."""
        intervals = self.slack_intervals()
        i = int(self.tension.argmin())
        return TensionSummary(min_tension_N=self.min_tension, min_tension_t_s=float(self.times[i]),
                              max_tension_N=float(self.tension.max()), taut=self.taut,
                              slack_intervals_s=tuple(intervals),
                              slack_duration_s=float(sum(b - a for a, b in intervals)))


def tension_along(t: np.ndarray, x: np.ndarray, u: np.ndarray, t_fine: np.ndarray, x_fine: np.ndarray,
                  substeps: int, params: PhysicalParams, *, locked_pulley: bool = False) -> TensionReport:
    """Tension at every fine sample (interval (i - 1) // substeps, sample 0 with u[0]) and at each x[k] with u[k]."""
    fine_interval = np.maximum(np.arange(len(t_fine)) - 1, 0) // substeps
    times = np.concatenate([t_fine, t[:-1]])
    states = np.concatenate([x_fine, x[:-1]])
    inputs = np.concatenate([u[fine_interval], u])
    tension = build_tension(params, locked_pulley=locked_pulley).map(len(times))
    values = np.asarray(tension(states.T, inputs.T)).ravel()
    order = np.argsort(times, kind="stable")
    return TensionReport(times=times[order], tension=values[order])
