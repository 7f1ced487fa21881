"""Perturbed copies of a recorded run, for testing the verifier: the flight moved toward the plates.

`perturb_states` applies a rotation about the vertical through a pivot (the yaw of everything), a shift and a
scale of the cable length to paper states; a yaw rotation and a shift keep the states a solution of the model under
the same inputs (gravity is vertical, the inputs are in the body frame), a cable scale does not. `perturbed_run`
writes such a copy (optionally a window of the intervals) as a run directory `verify` reads; `random_perturbation`
draws one, seeded, of a size that makes about half of the paper's runs touch a plate.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from pulley_verify import state as S
from pulley_verify.run_record import Run, Trajectory, save_run


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """Yaw (rad) about the vertical through ``pivot`` (m), then ``shift`` (m); the cable length times ``scale``."""

    yaw: float = 0.0
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)


def perturb_states(x: np.ndarray, perturbation: Perturbation) -> np.ndarray:
    """The paper states x (n, 20) moved by ``perturbation``; the load stays at its end of the cable."""
    c, s = np.cos(perturbation.yaw), np.sin(perturbation.yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pivot = np.asarray(perturbation.pivot, dtype=float)
    out = np.array(x, dtype=float, copy=True)
    out[:, S.X_L] = (x[:, S.X_L] - pivot) @ rotation.T + pivot + np.asarray(perturbation.shift, dtype=float)
    for block in (S.P, S.V_L, S.OMEGA):
        out[:, block] = x[:, block] @ rotation.T
    out[:, S.PHI.stop - 1] = x[:, S.PHI.stop - 1] + perturbation.yaw  # R' = Rz(yaw) R: the ZYX yaw adds
    out[:, S.L] = x[:, S.L] * perturbation.scale
    out[:, S.LDOT] = x[:, S.LDOT] * perturbation.scale
    return out


def random_perturbation(rng: np.random.Generator, pivot) -> Perturbation:
    """A perturbation toward the plates: yaw up to 0.15 rad, shifts up to 6 cm vertically and 10 cm sideways, and in
    half of the draws a cable 10 % shorter to 10 % longer."""
    scale = float(rng.uniform(0.9, 1.1)) if rng.uniform() < 0.5 else 1.0
    return Perturbation(yaw=float(rng.uniform(-0.15, 0.15)),
                        shift=(float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1)),
                               float(rng.uniform(-0.06, 0.06))),
                        scale=scale, pivot=tuple(float(v) for v in pivot))


def perturbed_run(run: Run, perturbation: Perturbation, directory: str | Path,
                  intervals: tuple[int, int] | None = None) -> Path:
    """Write ``run`` moved by ``perturbation`` as a run directory; ``intervals`` (first, end) keeps only those."""
    traj, substeps = run.trajectory, run.substeps
    first, end = intervals if intervals is not None else (0, len(traj.u))
    fine = slice(first * substeps, end * substeps + 1)
    trajectory = Trajectory(t=traj.t[first:end + 1], x=perturb_states(traj.x[first:end + 1], perturbation),
                            u=traj.u[first:end], t_fine=traj.t_fine[fine],
                            x_fine=perturb_states(traj.x_fine[fine], perturbation), status=traj.status)
    return save_run(directory, trajectory, run.scenario, run.params)
