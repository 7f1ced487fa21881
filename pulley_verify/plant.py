"""Plants the MPC flies: the closed-form model integrated finely with zero-order-hold inputs, or a Drake plant
(`pulley_verify.multibody.drake_plant`), chosen by `make_plant`."""

from __future__ import annotations

import numpy as np

from pulley_verify import state as S
from pulley_verify.dynamics import ModelIntegrator
from pulley_verify.errors import ConfigError
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario


class ClosedFormPlant:
    """RK4 of (1)-(6) (or of ``dynamics="exact"``) at ``step`` (s); `advance` holds u over one MPC interval ``dt`` and
    returns the fine states."""

    name = "closed_form"

    def __init__(self, params: PhysicalParams, dt: float, step: float, *, locked_pulley: bool = False,
                 dynamics: str = "paper") -> None:
        substeps = round(dt / step)
        if substeps < 1 or abs(substeps * step - dt) > 1e-9 * dt:
            raise ConfigError(f"must divide horizon.dt = {dt} into whole steps", key="plant.step", value=step)
        self.params, self.dt, self.step, self.substeps = params, dt, step, substeps
        self._integrator = ModelIntegrator(params, dynamics, step, locked_pulley=locked_pulley)
        self.dynamics = dynamics

    def advance(self, x: np.ndarray, u: np.ndarray, previous: np.ndarray | None = None,
                latency_steps: int = 0) -> np.ndarray:
        """States (substeps, 20) at step, 2 step, ..., dt after ``x`` under ``u``, held from the start or, with an
        input latency, after ``previous`` held for the first ``latency_steps`` steps."""
        return self._integrator.states(x, held_inputs(u, previous, latency_steps, self.substeps))

    def describe(self) -> dict:
        """JSON-ready description of the plant."""
        return {"name": self.name, "step_s": self.step, "m_L": self.params.m_L, "I_p": self.params.I_p}

    def renormalize(self, x: np.ndarray) -> np.ndarray:
        """The state with p projected back to the unit sphere and omega normal to it (integration drift)."""
        return S.project_cable(x)


def held_inputs(u: np.ndarray, previous: np.ndarray | None, latency_steps: int, substeps: int) -> np.ndarray:
    """The input (substeps, 5) on each plant step of an interval: ``previous`` for ``latency_steps``, then ``u``."""
    if not 0 <= latency_steps < substeps:
        raise ValueError(f"latency_steps must be in [0, {substeps}), got {latency_steps}")
    inputs = np.repeat(np.asarray(u, dtype=float)[None, :], substeps, axis=0)
    if latency_steps:
        if previous is None:
            raise ValueError("an input latency needs the previous input")
        inputs[:latency_steps] = previous
    return inputs


def describe_plant(plant) -> dict:
    """JSON-ready description of a plant: its ``describe()`` if it has one, else its name."""
    describe = getattr(plant, "describe", None)
    return describe() if callable(describe) else {"name": str(getattr(plant, "name", type(plant).__name__))}


def plant_params(params: PhysicalParams, scenario: Scenario) -> PhysicalParams:
    """The plant's parameters: the model's with m_L and I_p scaled by ``[plant]`` load_mass_factor and
    pulley_inertia_factor (parametric mismatch; the MPC keeps ``params``)."""
    settings = scenario.plant
    if settings.load_mass_factor == 1.0 and settings.pulley_inertia_factor == 1.0:
        return params
    return params.replace(m_L=params.m_L * settings.load_mass_factor, I_p=params.I_p * settings.pulley_inertia_factor)


def make_plant(params: PhysicalParams, scenario: Scenario):
    """The plant named by ``scenario.plant.model`` ("closed_form", "drake", "drake-hifi"), at its step, with the
    parametric mismatch of `plant_params`. Each has ``advance(x, u)``, ``renormalize(x)``, ``step``, ``substeps``
    and ``name``."""
    settings, dt = scenario.plant, scenario.horizon.dt
    physical = plant_params(params, scenario)
    if settings.model == "closed_form":
        return ClosedFormPlant(physical, dt, settings.step, locked_pulley=settings.lock_pulley)
    if settings.lock_pulley:
        raise ConfigError("a locked pulley is only available with the closed_form plant", key="plant.model",
                          value=settings.model)
    from pulley_verify.multibody.drake_plant import DrakePlant, HifiPlant

    if settings.model == "drake":
        return DrakePlant(physical, dt, settings.step)
    if settings.model == "drake-hifi":
        return HifiPlant(physical, dt, settings.step)
    raise ConfigError("unknown plant model", key="plant.model", value=settings.model)
