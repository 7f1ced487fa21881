"""Cable tension along a recorded run, from a model: T = -m_L p . (v_L' + g e3) of equation (6) (or of the exact rotor
model, the physics of the drake-hifi plant), with the parameters of the plant that flew.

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
                  substeps: int, params: PhysicalParams, *, locked_pulley: bool = False, dynamics: str = "paper",
                  latency_steps: int = 0, u_before: np.ndarray | None = None) -> TensionReport:
    """Tension at every fine sample (interval (i - 1) // substeps, sample 0 with u[0]) and at each x[k] with u[k],
    of the ``dynamics`` model with ``params`` (the plant's). With an input latency, the input held at each sample is
    the previous one for the first ``latency_steps`` steps of an interval (``u_before`` before u[0])."""
    index = np.arange(len(t_fine))
    fine_interval = np.maximum(index - 1, 0) // substeps
    held = u[fine_interval]
    switched = np.r_[u_before if u_before is not None else u[0]][None, :]
    if latency_steps:
        late = (np.maximum(index - 1, 0) % substeps) < latency_steps  # the steps before the new input arrives
        previous = np.concatenate([switched, u[:-1]])[fine_interval]
        held = np.where(late[:, None], previous, held)
    times = np.concatenate([t_fine, t[:-1]])
    states = np.concatenate([x_fine, x[:-1]])
    starts = u if not latency_steps else np.concatenate([switched, u[:-1]])
    inputs = np.concatenate([held, starts])
    tension = build_tension(params, locked_pulley=locked_pulley, dynamics=dynamics).map(len(times))
    values = np.asarray(tension(states.T, inputs.T)).ravel()
    order = np.argsort(times, kind="stable")
    return TensionReport(times=times[order], tension=values[order])
