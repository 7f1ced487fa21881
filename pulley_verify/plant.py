"""Plants the MPC flies: the closed-form model integrated finely with zero-order-hold inputs, or a Drake plant
(`pulley_verify.multibody.drake_plant`), chosen by `make_plant`."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pulley_verify import state as S
from pulley_verify.dynamics import ModelIntegrator, held_inputs
from pulley_verify.errors import ConfigError
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import (
    CLOSED_FORM,
    PLANT_MODELS,
    PlantSettings,
    Scenario,
    check_input_latency,
    plant_substeps,
)
from pulley_verify.tension import TensionReport, tension_along


class ClosedFormPlant:
    """RK4 of (1)-(6) (or of ``dynamics="exact"``) at ``step`` (s); `advance` holds u over one MPC interval ``dt`` and
    returns the fine states."""

    name = CLOSED_FORM

    def __init__(self, params: PhysicalParams, dt: float, step: float, *, locked_pulley: bool = False,
                 dynamics: str = "paper") -> None:
        self.params, self.dt, self.step, self.substeps = params, dt, step, plant_substeps(dt, step)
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


def describe_plant(plant) -> dict:
    """JSON-ready description of a plant: its ``describe()`` if it has one, else its name."""
    describe = getattr(plant, "describe", None)
    return describe() if callable(describe) else {"name": str(getattr(plant, "name", type(plant).__name__))}


#: The physics of each plant model, as a closed-form model (`pulley_verify.dynamics.MODEL_DYNAMICS`): the paper's, or
#: the exact one of the rotating-pulley plant (its cable tension (6) included).
PLANT_DYNAMICS = {"closed_form": "paper", "drake": "paper", "drake-hifi": "exact"}


def flight_tension(t: np.ndarray, x: np.ndarray, u: np.ndarray, t_fine: np.ndarray, x_fine: np.ndarray,
                   u_before: np.ndarray | None, params: PhysicalParams, scenario: Scenario) -> TensionReport:
    """The cable tension of a flight at every fine sample as the plant that flew it had it: its parameters
    (`plant_params`), its model of the tension (PLANT_DYNAMICS), its plant steps and input latency (``u_before``
    held before u[0]; u[0] when None). The one computation behind `plan`'s summary and `verify`."""
    h, plant = scenario.horizon, scenario.plant
    substeps = plant_substeps(h.dt, plant.step, scenario.source)
    latency_steps = check_input_latency(scenario.measurement.input_latency, h.dt, plant.step, scenario.source)
    return tension_along(t, x, u, t_fine, x_fine, substeps, plant_params(params, scenario),
                         locked_pulley=scenario.plant.lock_pulley,
                         dynamics=PLANT_DYNAMICS.get(scenario.plant.model, "paper"),
                         latency_steps=latency_steps, u_before=u_before if u_before is not None else u[0])


def plant_params(params: PhysicalParams, scenario: Scenario) -> PhysicalParams:
    """The plant's parameters: the model's with m_L and I_p scaled by ``[plant]`` load_mass_factor and
    pulley_inertia_factor (parametric mismatch; the MPC keeps ``params``)."""
    settings = scenario.plant
    if settings.load_mass_factor == 1.0 and settings.pulley_inertia_factor == 1.0:
        return params
    return params.replace(m_L=params.m_L * settings.load_mass_factor, I_p=params.I_p * settings.pulley_inertia_factor)


def _closed_form_plant(params: PhysicalParams, dt: float, settings: PlantSettings) -> ClosedFormPlant:
    return ClosedFormPlant(params, dt, settings.step, locked_pulley=settings.lock_pulley)


def _drake_plant(params: PhysicalParams, dt: float, settings: PlantSettings):
    from pulley_verify.multibody.drake_plant import DrakePlant

    return DrakePlant(params, dt, settings.step)


def _hifi_plant(params: PhysicalParams, dt: float, settings: PlantSettings):
    from pulley_verify.multibody.drake_plant import HifiPlant

    return HifiPlant(params, dt, settings.step)


#: Plant factories by the name a scenario's ``[plant] model`` gives (`pulley_verify.scenario.PLANT_MODELS`, in its
#: order): (params, dt, settings) -> plant. Unpacking the names fails at import if the two lists disagree in length.
_CLOSED_FORM, _DRAKE, _DRAKE_HIFI = PLANT_MODELS
PLANTS: dict[str, Callable] = {_CLOSED_FORM: _closed_form_plant, _DRAKE: _drake_plant, _DRAKE_HIFI: _hifi_plant}


def make_plant(params: PhysicalParams, scenario: Scenario):
    """The plant named by ``scenario.plant.model`` (`PLANTS`), at its step, with the parametric mismatch of
    `plant_params`. Each has ``advance(x, u)``, ``renormalize(x)``, ``step``, ``substeps`` and ``name``."""
    settings = scenario.plant
    settings.check_locked_pulley()
    if settings.model not in PLANTS:
        raise ConfigError(f"unknown plant model (one of {', '.join(PLANTS)})", key="plant.model",
                          value=settings.model)
    return PLANTS[settings.model](plant_params(params, scenario), scenario.horizon.dt, settings)
