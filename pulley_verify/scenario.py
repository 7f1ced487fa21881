"""Problem definitions (``ocp/*.toml``): validated, frozen, with every default from ``ocp/defaults.toml``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pulley_verify.codegen import CODEGEN_MODES
from pulley_verify.config import Table, read_toml
from pulley_verify.errors import ConfigError
from pulley_verify.names import HPIPM_BUILDS, QP_BACKENDS
from pulley_verify.resources import data_dir

DEFAULTS_FILE = "defaults.toml"


@dataclass(frozen=True, eq=False)
class Tunnel:
    """Two horizontal plates (paper Fig. 2): x and y extents, plate heights (m); an optional velocity (m/s)."""

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]  #: heights of the lower and the upper plate
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def gap(self) -> float:
        return self.z[1] - self.z[0]

    @property
    def length(self) -> float:
        return self.x[1] - self.x[0]

    def at(self, t: float) -> Tunnel:
        """The tunnel moved to time ``t`` (s)."""
        dx, dy, dz = (v * t for v in self.velocity)
        return dataclasses.replace(self, x=(self.x[0] + dx, self.x[1] + dx), y=(self.y[0] + dy, self.y[1] + dy),
                                   z=(self.z[0] + dz, self.z[1] + dz))


@dataclass(frozen=True)
class Horizon:
    N: int  #: shooting intervals
    dt: float  #: s per interval
    rk4_steps: int  #: RK4 steps per interval


@dataclass(frozen=True)
class CostSettings:
    mode: str  #: "extended" (tracking cost, obstacles and tension as constraints) or "strict" (the paper's (12))
    huber_delta: float  #: m: the pseudo-Huber position cost grows linearly beyond this distance ("extended")


@dataclass(frozen=True)
class ConstraintSettings:
    """Soft inequality rows of the "extended" mode (`pulley_verify.obstacles`, docs/obstacles.md)."""

    margin: float  #: m: clearance the rows keep from each plate
    footprint_edge: float  #: m: logistic edge width of a tunnel's widened-footprint weight
    min_tension: float  #: N: T of (6) >= this at every node and interval midpoint
    geometry_l1: float  #: 1/m: linear price of a geometry row's slack
    geometry_l2: float  #: 1/m^2: quadratic price of a geometry row's slack
    tension_l1: float  #: 1/N
    tension_l2: float  #: 1/N^2
    stop_distance: float  #: m: a blocked tunnel's stop point and keep-out lie this far beyond its footprint
    stuck_slack: float  #: m: a geometry slack above this ...
    stuck_steps: int  #: ... for this many MPC steps in a row blocks that tunnel during the run
    backoff_sigmas: float  #: the plate rows keep this many standard deviations of the estimated heights more than
    #: the margin, with a noisy sensor (`pulley_verify.estimator.height_backoff`)


@dataclass(frozen=True)
class Weights:
    load_position: float
    cable_direction: float
    attitude: float
    load_velocity: float
    cable_rate: float
    body_rate: float
    cable_length: float
    cable_length_rate: float
    thrust: float
    moment: float
    pulley_torque: float
    terminal_factor: float
    obstacle: float  #: Q2 of (12) on the potential (15) ("strict" only)


@dataclass(frozen=True)
class Potential:
    alpha: int
    beta: float
    gamma: float


@dataclass(frozen=True)
class Bounds:
    cable_length: tuple[float, float]
    cable_length_tightening: float
    thrust: tuple[float, float]
    moment: float
    pulley_torque: float
    tilt: float


#: The plant of the model itself: (1)-(6) integrated by RK4 (`pulley_verify.plant.ClosedFormPlant`).
CLOSED_FORM = "closed_form"
#: Plant models a scenario may fly (built by `pulley_verify.plant.PLANTS`).
PLANT_MODELS = (CLOSED_FORM, "drake", "drake-hifi")
#: The plants other than the model's own (Drake's), which `report` also flies each scenario on.
DRAKE_PLANTS = tuple(model for model in PLANT_MODELS if model != CLOSED_FORM)


@dataclass(frozen=True)
class PlantSettings:
    model: str  #: one of `PLANT_MODELS`
    step: float  #: s, the plant's integration (or, for "drake-hifi", time) step
    lock_pulley: bool
    load_mass_factor: float = 1.0  #: the plant's m_L = this x the model's (parametric mismatch)
    pulley_inertia_factor: float = 1.0  #: the plant's I_p = this x the model's

    def check_locked_pulley(self, *, file: str | Path | None = None, key: str = "plant.model") -> None:
        """Raise `ConfigError` for a locked pulley on any plant but the closed form (only its model has a brake)."""
        if self.lock_pulley and self.model != CLOSED_FORM:
            raise ConfigError(f"a locked pulley is only available with the {CLOSED_FORM} plant", file=file, key=key,
                              value=self.model)


@dataclass(frozen=True)
class Measurement:
    """What the MPC measures: the true state plus seeded Gaussian noise (standard deviations), some steps late."""

    position_noise: float  #: m, on x_L
    velocity_noise: float  #: m/s, on v_L
    angle_noise: float  #: rad, on Phi and on the cable direction p (a small rotation)
    rate_noise: float  #: rad/s, on omega and Omega
    length_noise: float  #: m, on L
    length_rate_noise: float  #: m/s, on Ldot
    delay_steps: int  #: the MPC at step k sees the state of step k - delay_steps
    seed: int
    input_latency: float = 0.0  #: s, the plant applies each input this much after the MPC step that computed it

    @property
    def noiseless(self) -> bool:
        """No noise on any block (a delay may remain)."""
        return not any((self.position_noise, self.velocity_noise, self.angle_noise, self.rate_noise,
                        self.length_noise, self.length_rate_noise))

    @property
    def exact(self) -> bool:
        return self.delay_steps == 0 and self.noiseless


#: No noise, no delay.
EXACT_MEASUREMENT = Measurement(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, delay_steps=0, seed=0)


#: The MPC's models, named in ``[model] dynamics``: the paper's (`pulley_verify.dynamics._accelerations`) and the
#: exact rotor model (`pulley_verify.dynamics.exact_rotor_accelerations`).
MODEL_DYNAMICS = ("paper", "exact")


@dataclass(frozen=True)
class ModelSettings:
    """The model inside the MPC (its predictions, its estimator and its delay compensation)."""

    dynamics: str = "paper"  #: "paper" (1)-(6), or "exact" (the pulley as a rotor, `exact_rotor_accelerations`)


@dataclass(frozen=True)
class EstimatorSettings:
    """The offset-free MPC's EKF on [x, d] (`pulley_verify.estimator`), and the delay compensation."""

    enabled: bool  #: estimate the disturbance d and give it to the MPC
    compensate_delay: bool  #: predict the measured state through the inputs already sent (delay and latency)
    #: std of the measurement the EKF assumes, per block: position m, velocity m/s, angle rad, rate rad/s, length m,
    #: length rate m/s
    measurement_std: tuple[float, ...]
    process_std: tuple[float, ...]  #: std of the state's process noise per MPC interval, the same blocks and units
    disturbance_rate_std: tuple[float, ...]  #: random walk of d: force N/s^0.5, moment N m/s^0.5, torque N m/s^0.5
    initial_disturbance_std: tuple[float, ...]  #: std of d at the start: N, N m, N m
    #: random walk of the log parameter factors [mu (load mass), nu (pulley inertia)], 1/s^0.5
    parameter_rate_std: tuple[float, ...]
    initial_parameter_std: tuple[float, ...]  #: std of [mu, nu] at the start
    update_iterations: int  #: linearizations per measurement (iterated EKF, `DisturbanceEkf.predict_update`)


#: Estimator off, delay compensated (a scenario built in Python without ``[estimator]``).
ESTIMATOR_OFF = EstimatorSettings(enabled=False, compensate_delay=True, measurement_std=(1e-3,) * 6,
                                  process_std=(1e-3,) * 6, disturbance_rate_std=(1.0,) * 3,
                                  initial_disturbance_std=(1.0,) * 3, parameter_rate_std=(1.0,) * 2,
                                  initial_parameter_std=(1.0,) * 2, update_iterations=1)


@dataclass(frozen=True)
class SolverSettings:
    max_consecutive_faults: int
    qp_tolerance: float
    qp_max_iter: int
    goal_tolerance: float
    qp_backend: str  #: "hpipm" (default) or "clarabel"
    qp_fallback: str  #: backend tried when the first fails on a QP: "clarabel" (default), "hpipm" or "none"
    codegen: str  #: "auto", "never" or "always": CasADi functions compiled to C
    kkt_tolerance: float = 1e-6  #: full SQP: a step is converged when its KKT residual is below this
    hpipm_build: str = "auto"  #: HPIPM library: "auto" (optimized where installed), "generic" or "optimized"


@dataclass(frozen=True, eq=False)
class Scenario:
    """One closed-loop problem: start, goal, obstacles, horizon, weights, bounds, plant and solver settings."""

    name: str
    duration: float  #: s of closed-loop simulation
    start_load_position: np.ndarray  #: m
    start_cable_length: float  #: m
    goal_load_position: np.ndarray  #: m
    goal_cable_length: float  #: m
    tunnels: tuple[Tunnel, ...]
    horizon: Horizon
    cost: CostSettings
    weights: Weights
    potential: Potential
    constraints: ConstraintSettings
    bounds: Bounds
    plant: PlantSettings
    solver: SolverSettings
    measurement: Measurement = field(default_factory=lambda: EXACT_MEASUREMENT)
    model: ModelSettings = field(default_factory=ModelSettings)
    estimator: EstimatorSettings = field(default_factory=lambda: ESTIMATOR_OFF)
    source: str = "<python>"

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)

    def with_horizon(self, N: int | None = None, dt: float | None = None) -> Scenario:
        """A copy with another horizon (as `bench --N --dt`)."""
        return self.replace(horizon=dataclasses.replace(self.horizon, N=N or self.horizon.N,
                                                        dt=dt or self.horizon.dt))

    def with_plant(self, model: str | None = None, load_mass_factor: float | None = None,
                   pulley_inertia_factor: float | None = None) -> Scenario:
        """A copy with the ``[plant]`` model and mismatch factors replaced where given (as `plan --plant` does)."""
        changes = {}
        if model is not None:
            if model not in PLANT_MODELS:
                raise ConfigError(f"must be one of {', '.join(PLANT_MODELS)}", key="--plant", value=model)
            changes["model"] = model
        for key, value in (("load_mass_factor", load_mass_factor), ("pulley_inertia_factor", pulley_inertia_factor)):
            if value is not None:
                if not value > 0:
                    raise ConfigError("must be > 0", key="--" + key.replace("_", "-"), value=value)
                changes[key] = float(value)
        if not changes:
            return self
        plant = dataclasses.replace(self.plant, **changes)
        plant.check_locked_pulley(key="--plant")
        return self.replace(plant=plant)

    def with_mpc(self, dynamics: str | None = None, estimator: bool | None = None, delay_steps: int | None = None,
                 input_latency: float | None = None) -> Scenario:
        """A copy with the MPC's model, the estimator switch, the measurement delay (steps) and the input latency (s)
        replaced where given (as `plan --model --estimator --delay-steps --input-latency` do)."""
        out = self
        if dynamics is not None:
            if dynamics not in MODEL_DYNAMICS:
                raise ConfigError(f"must be one of {', '.join(MODEL_DYNAMICS)}", key="--model", value=dynamics)
            out = out.replace(model=dataclasses.replace(out.model, dynamics=dynamics))
        if estimator is not None:
            out = out.replace(estimator=dataclasses.replace(out.estimator, enabled=bool(estimator)))
        if delay_steps is not None:
            if not 0 <= delay_steps <= 100:
                raise ConfigError("must be in [0, 100]", key="--delay-steps", value=delay_steps)
            out = out.replace(measurement=dataclasses.replace(out.measurement, delay_steps=int(delay_steps)))
        if input_latency is not None:
            check_input_latency(input_latency, out.horizon.dt, out.plant.step, "--input-latency")
            out = out.replace(measurement=dataclasses.replace(out.measurement, input_latency=float(input_latency)))
        return out

    def to_toml(self) -> str:
        """The scenario with every default filled in, as TOML text (a run directory's ``scenario.toml``)."""
        return _to_toml(self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        sections = {}
        for name in ("horizon", "cost", "weights", "potential", "constraints", "bounds", "plant", "solver",
                     "measurement", "model", "estimator"):
            sections[name] = dataclasses.asdict(getattr(self, name))
        return {
            "duration": self.duration,
            "start": {"load_position": self.start_load_position.tolist(), "cable_length": self.start_cable_length},
            "goal": {"load_position": self.goal_load_position.tolist(), "cable_length": self.goal_cable_length},
            "tunnels": [{"x": list(t.x), "y": list(t.y), "z": list(t.z), "velocity": list(t.velocity)}
                        for t in self.tunnels],
            **sections,
        }


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _to_toml(data: dict[str, Any]) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict | list)
             or (isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for key, value in data.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"] + [f"{k} = {_toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for item in value:
                lines += ["", f"[[{key}]]"] + [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def _interval(table: Table, name: str, default=None, *, positive: bool = False) -> tuple[float, float]:
    values = table.vector(name, 2, default=default, positive=positive)
    if not values[0] < values[1]:
        raise table.error(name, "must be an increasing interval [low, high]", values.tolist())
    return float(values[0]), float(values[1])


def _merge(defaults: dict, overrides: dict, file, prefix: str = "") -> dict:
    out = dict(defaults)
    for key, value in overrides.items():
        if key in defaults and isinstance(defaults[key], dict):
            if not isinstance(value, dict):
                raise ConfigError("expected a table", file=file, key=prefix + key, value=value)
            out[key] = _merge(defaults[key], value, file, prefix + key + ".")
        else:
            out[key] = value
    return out


def _section(root: Table, name: str, cls, reader) -> Any:
    table = root.table(name)
    values = {f.name: reader(table, f.name) for f in dataclasses.fields(cls)}
    table.finish()
    return cls(**values)


def load_scenario(path: str | Path) -> Scenario:
    """Read, default-fill and validate a scenario TOML; `ConfigError` names the file, key and bad value."""
    path = Path(path)
    return load_scenario_data(read_toml(path), file=path)


def with_defaults(data: dict[str, Any], *, file: str | Path | None = None) -> dict[str, Any]:
    """Scenario data (as parsed from TOML) with every table of ``ocp/defaults.toml`` filled in; not validated."""
    return _merge(read_toml(data_dir("ocp") / DEFAULTS_FILE), data, file)


def load_scenario_data(data: dict[str, Any], *, file: str | Path = "<data>", name: str | None = None) -> Scenario:
    """Default-fill and validate scenario data (a dict as parsed from TOML), exactly as `load_scenario` does.

    ``file`` is named in error messages and kept as the scenario's ``source``; ``name`` defaults to its stem.
    """
    path = Path(file)
    scenario = _build(Table(with_defaults(data, file=path), file=path), path)
    return scenario if name is None else scenario.replace(name=name)


def _build(root: Table, path: Path) -> Scenario:
    duration = root.number("duration", required=True, positive=True)
    start, goal = root.table("start", required=True), root.table("goal", required=True)
    start_position = start.vector("load_position", 3, required=True)
    start_length = start.number("cable_length", required=True, positive=True)
    goal_position = goal.vector("load_position", 3, required=True)
    goal_length = goal.number("cable_length", required=True, positive=True)
    tunnels = _read_tunnels(root, path)
    horizon = _read_horizon(root.table("horizon"))
    cost = _read_cost(root.table("cost"))
    constraints = _read_constraints(root.table("constraints"))
    weights = _section(root, "weights", Weights, lambda table, name: table.number(name, nonnegative=True))
    potential = _read_potential(root.table("potential"))
    bounds = _read_bounds(root.table("bounds"), path)
    plant = _read_plant(root.table("plant"))
    solver = _read_solver(root.table("solver"))
    measurement = _read_measurement(root.table("measurement"))
    model = _read_model(root.table("model"))
    estimator = _read_estimator(root.table("estimator"))
    for table in (root, start, goal):
        table.finish()
    low, high = bounds.cable_length
    for key, value in (("start.cable_length", start_length), ("goal.cable_length", goal_length)):
        if not low <= value <= high:
            raise ConfigError(f"outside the cable-length bounds [{low}, {high}]", file=path, key=key, value=value)
    plant.check_locked_pulley(file=path)
    if plant.step > horizon.dt:
        raise ConfigError(f"must not exceed horizon.dt = {horizon.dt}", file=path, key="plant.step", value=plant.step)
    plant_substeps(horizon.dt, plant.step, path)
    check_input_latency(measurement.input_latency, horizon.dt, plant.step, path)
    if round(duration / horizon.dt) < 1:  # the closed loop flies round(duration / dt) MPC steps
        raise ConfigError(f"must be at least one MPC step: horizon.dt = {horizon.dt} s", file=path, key="duration",
                          value=duration)
    return Scenario(name=path.stem, duration=duration, start_load_position=start_position,
                    start_cable_length=start_length, goal_load_position=goal_position, goal_cable_length=goal_length,
                    tunnels=tunnels, horizon=horizon, cost=cost, weights=weights, potential=potential,
                    constraints=constraints, bounds=bounds, plant=plant, solver=solver, measurement=measurement,
                    model=model, estimator=estimator, source=str(path))


def plant_substeps(dt: float, step: float, file: str | Path | None = None) -> int:
    """The plant steps of ``step`` (s) in one MPC interval ``dt`` (s); a `ConfigError` unless they are whole."""
    substeps = round(dt / step)
    if substeps < 1 or abs(substeps * step - dt) > 1e-9 * dt:
        raise ConfigError(f"must divide horizon.dt = {dt} into whole steps", file=file, key="plant.step", value=step)
    return substeps


def _read_tunnels(root: Table, path: Path) -> tuple[Tunnel, ...]:
    if not root.has("tunnels"):
        raise ConfigError("required key is missing (use tunnels = [] for free flight)", file=path, key="tunnels")
    tunnels = []
    for t in root.tables("tunnels"):
        tunnels.append(Tunnel(x=_interval(t, "x"), y=_interval(t, "y"), z=_interval(t, "z"),
                              velocity=tuple(t.vector("velocity", 3, default=(0.0, 0.0, 0.0)).tolist())))
        t.finish()
    return tuple(tunnels)


def _read_horizon(horizon: Table) -> Horizon:
    values = Horizon(N=horizon.integer("N", minimum=2, maximum=1000),
                     dt=horizon.number("dt", positive=True, maximum=10.0),
                     rk4_steps=horizon.integer("rk4_steps", minimum=1, maximum=100))
    horizon.finish()
    return values


def _read_cost(cost: Table) -> CostSettings:
    values = CostSettings(mode=cost.string("mode", choices=("extended", "strict")),
                          huber_delta=cost.number("huber_delta", positive=True))
    cost.finish()
    return values


def _read_constraints(constraints: Table) -> ConstraintSettings:
    positive = ("footprint_edge", "geometry_l2", "tension_l2")
    values = ConstraintSettings(
        **{f.name: constraints.number(f.name, positive=f.name in positive, nonnegative=f.name not in positive)
           for f in dataclasses.fields(ConstraintSettings) if f.name != "stuck_steps"},
        stuck_steps=constraints.integer("stuck_steps", minimum=1))
    constraints.finish()
    return values


def _read_potential(potential: Table) -> Potential:
    alpha = potential.integer("alpha", minimum=2, maximum=64)
    if alpha % 2:
        raise potential.error("alpha", "must be an even integer (an odd power is not a potential)", alpha)
    values = Potential(alpha=alpha, beta=potential.number("beta", positive=True),
                       gamma=potential.number("gamma", positive=True))
    potential.finish()
    return values


def _read_bounds(bounds: Table, path: Path) -> Bounds:
    values = Bounds(cable_length=_interval(bounds, "cable_length", positive=True),
                    cable_length_tightening=bounds.number("cable_length_tightening", nonnegative=True),
                    thrust=_interval(bounds, "thrust"), moment=bounds.number("moment", positive=True),
                    pulley_torque=bounds.number("pulley_torque", positive=True),
                    tilt=bounds.number("tilt", positive=True, maximum=1.5))
    bounds.finish()
    if values.thrust[0] < 0:
        raise ConfigError("the lower thrust bound must be >= 0 (rotors push)", file=path, key="bounds.thrust",
                          value=list(values.thrust))
    return values


def _read_plant(plant: Table) -> PlantSettings:
    values = PlantSettings(model=plant.string("model", choices=PLANT_MODELS),
                           step=plant.number("step", positive=True, maximum=0.1),
                           lock_pulley=plant.boolean("lock_pulley", False),
                           load_mass_factor=plant.number("load_mass_factor", 1.0, positive=True),
                           pulley_inertia_factor=plant.number("pulley_inertia_factor", 1.0, positive=True))
    plant.finish()
    return values


def _read_solver(solver: Table) -> SolverSettings:
    values = SolverSettings(max_consecutive_faults=solver.integer("max_consecutive_faults", minimum=1),
                            qp_tolerance=solver.number("qp_tolerance", positive=True),
                            qp_max_iter=solver.integer("qp_max_iter", minimum=1),
                            goal_tolerance=solver.number("goal_tolerance", positive=True),
                            qp_backend=solver.string("qp_backend", choices=QP_BACKENDS),
                            qp_fallback=solver.string("qp_fallback", choices=(*QP_BACKENDS, "none")),
                            codegen=solver.string("codegen", choices=CODEGEN_MODES),
                            kkt_tolerance=solver.number("kkt_tolerance", positive=True),
                            hpipm_build=solver.string("hpipm_build", choices=HPIPM_BUILDS))
    solver.finish()
    return values


def _read_measurement(measurement: Table) -> Measurement:
    values = Measurement(
        **{name: measurement.number(name, nonnegative=True) for name in (
            "position_noise", "velocity_noise", "angle_noise", "rate_noise", "length_noise", "length_rate_noise")},
        delay_steps=measurement.integer("delay_steps", minimum=0, maximum=100),
        seed=measurement.integer("seed", minimum=0),
        input_latency=measurement.number("input_latency", nonnegative=True))
    measurement.finish()
    return values


def _read_model(model: Table) -> ModelSettings:
    values = ModelSettings(dynamics=model.string("dynamics", choices=MODEL_DYNAMICS))
    model.finish()
    return values


def _read_estimator(estimator: Table) -> EstimatorSettings:
    values = EstimatorSettings(
        enabled=estimator.boolean("enabled", True), compensate_delay=estimator.boolean("compensate_delay", True),
        measurement_std=tuple(estimator.vector("measurement_std", 6, positive=True).tolist()),
        process_std=tuple(estimator.vector("process_std", 6, positive=True).tolist()),
        disturbance_rate_std=tuple(estimator.vector("disturbance_rate_std", 3, positive=True).tolist()),
        initial_disturbance_std=tuple(estimator.vector("initial_disturbance_std", 3, positive=True).tolist()),
        parameter_rate_std=tuple(estimator.vector("parameter_rate_std", 2, positive=True).tolist()),
        initial_parameter_std=tuple(estimator.vector("initial_parameter_std", 2, positive=True).tolist()),
        update_iterations=estimator.integer("update_iterations", minimum=1))
    estimator.finish()
    return values


def check_input_latency(latency: float, dt: float, step: float, file=None) -> int:
    """The input latency in plant steps; `ConfigError` unless it is a whole number of plant steps below dt."""
    if not 0.0 <= latency < dt:
        raise ConfigError(f"must be in [0, horizon.dt = {dt}) s", file=file, key="measurement.input_latency",
                          value=latency)
    steps = round(latency / step)
    if abs(steps * step - latency) > 1e-9 * max(dt, 1.0):
        raise ConfigError(f"must be a whole number of plant steps (plant.step = {step} s)", file=file,
                          key="measurement.input_latency", value=latency)
    return steps


def paper_scenarios() -> list[Path]:
    """The scenario files of the paper's figures, ``ocp/fig4*.toml`` and ``ocp/fig5*.toml``, sorted."""
    folder = data_dir("ocp")
    return sorted([*folder.glob("fig4*.toml"), *folder.glob("fig5*.toml")])
