"""Step consistency: do a run's inputs explain its states? Each interval replayed in Drake from the recorded state.

From every recorded x[k], Drake's continuous plant of the paper's model (`DrakePlant`, RK5 at target accuracy
1e-12) under u[k] held for one interval gives x_D; the defect of the interval is |x_D - x[k+1]|_inf over the 20
states (m, rad, m/s, rad/s mixed; Euler-angle differences wrapped to (-pi, pi]). One Simulator and context serve
every interval.

Measured on the paper's seven runs (closed-form plant, RK4 at 1 ms): defects of 0.7e-10 to 3e-10, the integration
error of the two integrators. `STEP_DEFECT_TOLERANCE` (1e-6) leaves four orders above that and is over three below
what a 1 % thrust error produces (at least 6e-3 in every 60 ms interval of fig4a; 10 %: 0.06). A run flown on
another plant (drake-hifi, or a parametric mismatch) shows that plant's mismatch with the model here.

An interval the plant cannot integrate (`PlantFailure`: Drake's error control below the plant's minimum step, as
near the cable joint's singularity with the cable along the body's x axis) has no defect; it is counted and the
first failure's message kept, and a replay with any such interval is not consistent: the run is not verified.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from pulley_verify import state as S
from pulley_verify.errors import PlantFailure
from pulley_verify.params import PhysicalParams
from pulley_verify.run_record import ReplaySummary, WorstStep
from pulley_verify.state import state_difference
from pulley_verify.verify.settings import STEP_DEFECT_TOLERANCE

__all__ = ["STEP_DEFECT_TOLERANCE", "StepConsistencyReport", "replay_defects", "state_difference"]



@dataclass
class StepConsistencyReport:
    """Per-interval defects of a replay (inf norm), their per-block maxima and the tolerance they are judged by."""

    times: np.ndarray  #: (T - 1,) s, start of each interval
    defects: np.ndarray  #: (T - 1,) inf norm of x_D - x[k + 1]; NaN where the plant failed (``failed``)
    block_max: dict[str, float]  #: per state block (`pulley_verify.state.STATE_BLOCKS`), the largest |difference|
    tolerance: float
    replay_plant: str
    #: (T - 1,) the intervals the plant could not integrate (`PlantFailure`); all False when None
    failed: np.ndarray | None = None
    first_failure: str | None = None  #: the first failed interval's time and the plant's message

    @property
    def plant_failures(self) -> int:
        return 0 if self.failed is None else int(self.failed.sum())

    @property
    def _replayed(self) -> np.ndarray:
        """The defects of the intervals the plant integrated."""
        return self.defects[~np.isnan(self.defects)]

    @property
    def max_defect(self) -> float:
        """The largest defect of the intervals replayed (0 when none was)."""
        replayed = self._replayed
        return float(replayed.max()) if len(replayed) else 0.0

    @property
    def consistent(self) -> bool:
        return self.max_defect <= self.tolerance and not self.plant_failures

    def summary(self) -> ReplaySummary:
        """What verify.json records of the replay."""
        replayed = self._replayed
        k = int(np.nanargmax(self.defects)) if len(replayed) else None
        failures = self.plant_failures
        return ReplaySummary(
            max_step_defect=self.max_defect, step_defect_tolerance=self.tolerance, step_consistent=self.consistent,
            median_step_defect=float(np.median(replayed)) if len(replayed) else 0.0,
            worst_step=None if k is None else WorstStep(k=k, t_s=float(self.times[k])),
            step_defect_per_block=self.block_max, replay_plant=self.replay_plant,
            inconsistent_steps=int(np.sum(replayed > self.tolerance)) + failures,
            plant_failures=failures or None, first_plant_failure=self.first_failure)


def replay_defects(t: np.ndarray, x: np.ndarray, u: np.ndarray, params: PhysicalParams, *, plant=None,
                   tolerance: float = STEP_DEFECT_TOLERANCE, progress: bool = False, latency_steps: int = 0,
                   u_before: np.ndarray | None = None) -> StepConsistencyReport:
    """Replay every interval of (t, x, u) in ``plant`` (default: `DrakePlant` of ``params``) and measure defects.

    With an input latency of ``latency_steps`` plant steps, interval k holds u[k - 1] (``u_before`` for k = 0) for
    those steps first, as the plant loop did."""
    if plant is None:
        from pulley_verify.multibody.drake_plant import DrakePlant

        dt = float(t[1] - t[0])
        plant = DrakePlant(params, dt, dt)
    diffs = np.full((len(u), S.NX), np.nan)
    failed = np.zeros(len(u), dtype=bool)
    first_failure = None
    for k in tqdm(range(len(u)), desc="replay", unit="step", disable=not progress, leave=False):
        try:
            if latency_steps:
                previous = u[k - 1] if k else u_before
                replayed = plant.advance(x[k], u[k], previous, latency_steps)[-1]
            elif hasattr(plant, "advance_to"):
                replayed = plant.advance_to(x[k], u[k], float(t[k + 1] - t[k]))
            else:
                replayed = plant.advance(x[k], u[k])[-1]
        except PlantFailure as failure:  # no defect for this interval; the replay goes on from the next state
            failed[k] = True
            first_failure = first_failure or f"interval at t = {float(t[k]):.3f} s: {failure}"
            continue
        diffs[k] = state_difference(replayed, x[k + 1])
    replayed_rows = np.abs(diffs[~failed])
    block_max = {name: float(replayed_rows[:, sl].max()) if len(replayed_rows) else 0.0
                 for name, sl in S.STATE_BLOCKS.items()}
    defects = np.full(len(u), np.nan)
    defects[~failed] = replayed_rows.max(axis=1) if len(replayed_rows) else 0.0
    return StepConsistencyReport(times=t[:-1], defects=defects, block_max=block_max, tolerance=tolerance,
                                 replay_plant=plant.name, failed=failed, first_failure=first_failure)
