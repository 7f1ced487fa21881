"""Plants the MPC flies: the closed-form model integrated finely with zero-order-hold inputs."""

from __future__ import annotations

import numpy as np

from pulley_verify import state as S
from pulley_verify.dynamics import build_dynamics, rk4_step_function
from pulley_verify.errors import ConfigError
from pulley_verify.params import PhysicalParams


class ClosedFormPlant:
    """RK4 of (1)-(6) at ``step`` (s); `advance` holds u over one MPC interval ``dt`` and returns the fine states."""

    name = "closed_form"

    def __init__(self, params: PhysicalParams, dt: float, step: float, *, locked_pulley: bool = False) -> None:
        substeps = round(dt / step)
        if substeps < 1 or abs(substeps * step - dt) > 1e-9 * dt:
            raise ConfigError(f"must divide horizon.dt = {dt} into whole steps", key="plant.step", value=step)
        self.params, self.dt, self.step, self.substeps = params, dt, step, substeps
        one = rk4_step_function(build_dynamics(params, locked_pulley=locked_pulley), step, 1, name="plant_step")
        self._accumulate = one.mapaccum("plant_interval", substeps)

    def advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (substeps, 20) at step, 2 step, ..., dt after ``x`` under constant ``u``."""
        states = np.asarray(self._accumulate(x, np.tile(np.asarray(u, dtype=float)[:, None], (1, self.substeps))))
        return states.T

    def renormalize(self, x: np.ndarray) -> np.ndarray:
        """The state with p projected back to the unit sphere and omega normal to it (integration drift)."""
        x = x.copy()
        p = x[S.P] / np.linalg.norm(x[S.P])
        x[S.P] = p
        x[S.OMEGA] -= (x[S.OMEGA] @ p) * p
        return x
