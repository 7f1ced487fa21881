"""The MPC's measurement of the plant's state: seeded Gaussian noise and a delay of whole MPC steps."""

from __future__ import annotations

from collections import deque

import numpy as np

from pulley_verify import state as S
from pulley_verify.scenario import Measurement


class Sensor:
    """``sensor(x)`` -> the measured state (20,) of the true state ``x`` at this MPC step (called once per step)."""

    def __init__(self, measurement: Measurement) -> None:
        self.measurement = measurement
        self._rng = np.random.default_rng(measurement.seed)
        self._history: deque[np.ndarray] = deque(maxlen=measurement.delay_steps + 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        m = self.measurement
        if m.exact:
            return x
        self._history.append(np.array(x, dtype=float))
        seen = self._history[0].copy()  # the oldest kept: delay_steps steps ago (the start state before that)
        rng = self._rng
        seen[S.X_L] += m.position_noise * rng.standard_normal(3)
        seen[S.V_L] += m.velocity_noise * rng.standard_normal(3)
        seen[S.PHI] += m.angle_noise * rng.standard_normal(3)
        seen[S.OMEGA_B] += m.rate_noise * rng.standard_normal(3)
        seen[S.L] += m.length_noise * rng.standard_normal()
        seen[S.LDOT] += m.length_rate_noise * rng.standard_normal()
        seen[S.P] += m.angle_noise * rng.standard_normal(3)
        seen[S.OMEGA] += m.rate_noise * rng.standard_normal(3)
        return S.project_cable(seen)  # the cable direction stays a unit vector and its rate tangent to the sphere
