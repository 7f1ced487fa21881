"""The run directory: the one record of a closed-loop run, written by `plan` and read by `verify`, `report`, `sweep`.

Layout (schema `SCHEMA`):

    scenario.toml    the scenario with every default filled in (`Scenario.to_toml`)
    trajectory.npz   the `Trajectory` arrays (numeric only, read with ``allow_pickle=False``)
    summary.json     ``"schema"``, then the `RunSummary` (with the parameters and the solver)
    verify.json      the `VerificationReport` of `pulley-verify verify` (with ``"schema"``)

A summary.json without ``"schema"`` was written before the schema existed (version 1, the same keys) and loads; a
summary.json of any other schema fails with one line naming it. A ``disturbance_estimate`` of 7 columns was written
before the estimator had its parameter entries: it loads with them 0 (the model's values, as that estimator
assumed). This module is the only one that knows the file names and the JSON keys: everything else holds the typed
records.

Adding a field to `RunSummary` or `VerificationReport` (or one of their parts) is one line: the JSON key is the
field's name, and a field with a default may be absent from older files.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pulley_verify import state as S
from pulley_verify.errors import ConfigError
from pulley_verify.io import read_npz, write_json, write_npz, write_text
from pulley_verify.params import PhysicalParams, load_params, params_from_dict
from pulley_verify.scenario import Scenario, load_scenario

#: Version of the run directory's format written here (1: before the version was recorded; same keys).
SCHEMA = 2
#: Versions this module reads.
READABLE_SCHEMAS = (1, 2)
TRAJECTORY_FILE = "trajectory.npz"
SUMMARY_FILE = "summary.json"
VERIFY_FILE = "verify.json"
SCENARIO_FILE = "scenario.toml"
#: Arrays `verify` needs from trajectory.npz.
REQUIRED_ARRAYS = ("t", "x", "u", "t_fine", "x_fine")
#: Keys of a summary.json that records only which run it is (a run not made by `plan`, e.g. a constructed test).
IDENTITY_KEYS = frozenset({"schema", "scenario", "params", "solver", "plant"})


# --- typed records and their JSON edge --------------------------------------------------------------------------

#: Field metadata: the JSON key is left out when the value is None (a key older files never had).
OMIT_IF_NONE = types.MappingProxyType({"omit_if_none": True})
#: Field metadata: a nested part whose keys sit at the top level of the JSON object (verify.json is one flat object).
FLATTEN = types.MappingProxyType({"flatten": True})


class JsonRecord:
    """Mixin of the frozen records of this module: ``to_json()`` and ``from_json()`` by field name and type."""

    def to_json(self) -> dict:
        """The record as a JSON-ready dict, keys in field order."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata.get("flatten"):
                out.update(value.to_json())
            elif not (value is None and f.metadata.get("omit_if_none")):
                out[f.name] = _encode(value)
        return out

    @classmethod
    def from_json(cls, data: dict, file: str | Path | None = None):
        """The record of a dict read from JSON; a missing required key or a malformed value is a `ConfigError`."""
        if not isinstance(data, dict):
            raise ConfigError("must hold a JSON object", file=file, key=cls.__name__, value=type(data).__name__)
        hints = typing.get_type_hints(cls)
        values = {}
        for f in dataclasses.fields(cls):
            if f.metadata.get("flatten"):
                values[f.name] = hints[f.name].from_json(data, file)
            elif f.name in data:
                values[f.name] = _decode(hints[f.name], data[f.name], file, f.name)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError("required key is missing", file=file, key=f.name)
        return cls(**values)


def _encode(value: Any) -> Any:
    if isinstance(value, JsonRecord):
        return value.to_json()
    if isinstance(value, PhysicalParams):
        return value.to_dict()
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encode(v) for v in value]
    return value


def _decode(hint: Any, value: Any, file, key: str) -> Any:
    """``value`` read from JSON, shaped as the type ``hint`` (records, parameters, tuples, dicts, optionals)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        return _decode(next(a for a in args if a is not type(None)), value, file, key)
    if isinstance(hint, type) and issubclass(hint, JsonRecord):
        return hint.from_json(value, file)
    if hint is PhysicalParams:
        return params_from_dict(value, file)
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError("must be a JSON list", file=file, key=key, value=value)
        items = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(items) != len(value):
            raise ConfigError(f"must be a list of {len(items)} entries", file=file, key=key, value=value)
        return tuple(_decode(a, v, file, key) for a, v in zip(items, value, strict=True))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError("must be a JSON object", file=file, key=key, value=value)
        return {k: _decode(args[1], v, file, f"{key}.{k}") for k, v in value.items()}
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


@dataclass(frozen=True, kw_only=True)
class SolveTimes(JsonRecord):
    """Wall time per MPC step (ms); None for a run of no step."""

    mean: float | None
    median: float | None
    max: float | None


@dataclass(frozen=True, kw_only=True)
class HorizonSummary(JsonRecord):
    N: int  #: intervals of the horizon
    dt: float  #: s per interval


@dataclass(frozen=True, kw_only=True)
class Divergence(JsonRecord):
    """Largest and final gaps between two closed loops of one scenario (`pulley_verify.verify.divergence`)."""

    samples: int  #: common recorded times compared
    max_load_position_m: float  #: max over time of |x_L,a - x_L,b|
    t_max_load_position_s: float
    max_quadrotor_position_m: float
    max_attitude_rad: float  #: largest Euler-angle difference
    max_cable_length_m: float
    max_load_velocity_m_s: float
    max_state_inf: float  #: inf norm over all 20 states
    final_load_position_m: float
    final_attitude_rad: float
    #: of the closed-form run it is measured against
    reference_min_clearance_m: float | None = field(default=None, metadata=OMIT_IF_NONE)
    reference_final_error_m: float | None = field(default=None, metadata=OMIT_IF_NONE)


@dataclass(frozen=True, kw_only=True)
class RunSummary(JsonRecord):
    """summary.json: what a closed-loop run achieved (see `pulley_verify.mpc.summarize`), its plant, parameters,
    solver and, on a plant other than the model's, its divergence from the closed-form run."""

    scenario: str
    status: str  #: "completed", "interrupted", "diverged: ...", "stopped: ...", "blocked: ..." (docs/obstacles.md)
    reached: bool  #: load within solver.goal_tolerance at the end of a completed run
    final_error_m: float
    collision_free: bool
    min_clearance_m: float | None  #: None: no obstacle
    min_clearance_per_body_m: dict[str, float | None]
    cable_length_range_m: tuple[float, float]
    max_tilt_rad: float
    input_ranges: dict[str, tuple[float | None, float | None]]  #: per input (f, M_x, M_y, M_z, tau), min and max
    inputs_within_bounds: bool
    solve_time_ms: SolveTimes
    faults: int
    qp_fallbacks: int = 0
    #: at every fine (1 ms) sample (`pulley_verify.plant.flight_tension`); the fields from here to
    #: quadrotor_cover_clearance_bound_m are None (absent) in summaries written before they existed
    min_tension_N: float | None = field(default=None, metadata=OMIT_IF_NONE)
    taut: bool | None = field(default=None, metadata=OMIT_IF_NONE)  #: T > 0 at every fine sample (verify's criterion)
    max_slack: float | None = field(default=None, metadata=OMIT_IF_NONE)  #: largest soft-row slack of any step (m, N)
    max_geometry_slack_m: float | None = field(default=None, metadata=OMIT_IF_NONE)  #: largest geometry-row slack
    #: m, the smallest certified lower bound of the quadrotor's clearance as verify measures it (its capsule cover:
    #: `pulley_verify.geometry.disc_cover_clearance_bound`) over the fine samples; absent with no tunnel and in
    #: summaries written before it existed. `plan` calls a run collision-free only where this is positive too.
    quadrotor_cover_clearance_bound_m: float | None = field(default=None, metadata=OMIT_IF_NONE)
    sqp_unconverged_steps: int | None = field(default=None, metadata=OMIT_IF_NONE)  #: full SQP only
    sqp_line_search_failures: int | None = field(default=None, metadata=OMIT_IF_NONE)
    max_kkt_residual: float | None = field(default=None, metadata=OMIT_IF_NONE)
    fault_messages: tuple[str, ...] = ()  #: the first 20
    steps: int
    horizon: HorizonSummary
    plant: dict[str, Any] = field(default_factory=dict)  #: the plant's ``describe()``
    divergence_from_closed_form: Divergence | None = field(default=None, metadata=OMIT_IF_NONE)
    params: PhysicalParams | None = field(default=None, metadata=OMIT_IF_NONE)
    solver: str | None = field(default=None, metadata=OMIT_IF_NONE)


@dataclass(frozen=True, kw_only=True)
class ContactEvent(JsonRecord):
    """A sample of the collision check: when, which body, which plate, how far (m, negative inside)."""

    t_s: float
    body: str
    tunnel: int
    plate: str
    distance_m: float


@dataclass(frozen=True, kw_only=True)
class CollisionSummary(JsonRecord):
    """Collisions judged by Drake geometry (`pulley_verify.verify.collisions`)."""

    collision_free: bool
    min_clearance_m: float | None
    min_clearance_per_body_m: dict[str, float | None]
    first_contact: ContactEvent | None
    closest: ContactEvent | None
    clearance_lower_bound_m: float | None
    min_clearance_analytic_m: float | None
    min_clearance_analytic_per_body_m: dict[str, float | None]
    samples: int
    refined_gaps: int
    plate_thickness_m: float
    quadrotor_tolerance_m: float
    max_distance_m: float


@dataclass(frozen=True, kw_only=True)
class WorstStep(JsonRecord):
    k: int  #: interval index
    t_s: float


@dataclass(frozen=True, kw_only=True)
class ReplaySummary(JsonRecord):
    """Step consistency: each interval replayed in Drake (`pulley_verify.verify.consistency`); every value but the
    tolerance is None when the replay was skipped (``replay_skipped`` says why)."""

    max_step_defect: float | None
    step_defect_tolerance: float
    step_consistent: bool | None
    median_step_defect: float | None = None
    worst_step: WorstStep | None = None
    step_defect_per_block: dict[str, float] | None = None
    replay_plant: str | None = None
    inconsistent_steps: int | None = None  #: intervals over the tolerance, and those the plant could not integrate
    replay_skipped: str | None = field(default=None, metadata=OMIT_IF_NONE)
    #: intervals the replay plant could not integrate (a `PlantFailure`; omitted when none)
    plant_failures: int | None = field(default=None, metadata=OMIT_IF_NONE)
    first_plant_failure: str | None = field(default=None, metadata=OMIT_IF_NONE)  #: its time and the plant's message


@dataclass(frozen=True, kw_only=True)
class TensionSummary(JsonRecord):
    """Cable tension of (6) at every fine sample (`pulley_verify.tension`)."""

    min_tension_N: float
    min_tension_t_s: float
    max_tension_N: float
    taut: bool
    slack_intervals_s: tuple[tuple[float, float], ...]
    slack_duration_s: float


@dataclass(frozen=True, kw_only=True)
class JudgedOn(JsonRecord):
    """The plant a run is judged on (`pulley_verify.verify.run.plant_that_flew`) and its parameters."""

    plant: str  #: the ``[plant] model`` that flew the run
    load_mass_factor: float
    pulley_inertia_factor: float
    input_latency_s: float
    tension_model: str  #: the model whose tension is the plant's cable force ("paper" or "exact")
    m_L: float  #: kg, the plant's load mass
    I_p: float  #: kg m^2, the plant's pulley inertia


@dataclass(frozen=True, kw_only=True)
class ModelMismatch(JsonRecord):
    """The run replayed against the MPC's model with the model's parameters: reported, judged by nothing."""

    model: str  #: "paper" or "exact"
    replay_plant: str
    max_step_defect: float  #: over the intervals replayed (``plant_failures`` counts those that were not)
    median_step_defect: float
    step_defect_per_block: dict[str, float]
    plant_failures: int | None = field(default=None, metadata=OMIT_IF_NONE)  #: intervals not integrated; absent: none


@dataclass(frozen=True, kw_only=True)
class VerificationTiming(JsonRecord):
    """s of wall time per part of `verify`."""

    collisions: float
    replay: float
    tension: float
    total: float


@dataclass(frozen=True, kw_only=True)
class VerificationReport(JsonRecord):
    """verify.json: a recorded run judged by Drake geometry, a replay in Drake and the cable tension; one flat JSON
    object (the parts' keys at its top level)."""

    run: str  #: the run directory
    scenario: str
    plant: dict[str, Any]
    status: str  #: the run's status
    duration_s: float
    steps: int
    subsamples: int
    passed: bool
    #: "collision", "step replay failed", "step defect over tolerance", "slack cable"
    failures: tuple[str, ...]
    collisions: CollisionSummary = field(metadata=FLATTEN)
    replay: ReplaySummary = field(metadata=FLATTEN)
    tension: TensionSummary = field(metadata=FLATTEN)
    timing_s: VerificationTiming
    judged_on: JudgedOn | None = field(default=None, metadata=OMIT_IF_NONE)
    model_mismatch: ModelMismatch | None = field(default=None, metadata=OMIT_IF_NONE)


# --- trajectory.npz ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Trajectory:
    """A closed-loop run. ``u[k]`` is held on ``[t[k], t[k+1])``; fine plant samples in ``t_fine``, ``x_fine``.

    The per-step arrays are None for a run not flown by `pulley_verify.mpc.run_mpc` (a constructed or replayed one).
    """

    t: np.ndarray  #: (T,) s
    x: np.ndarray  #: (T, 20)
    u: np.ndarray  #: (T - 1, 5)
    t_fine: np.ndarray  #: (F,) s, the plant's integration grid
    x_fine: np.ndarray  #: (F, 20)
    solve_time: np.ndarray | None = None  #: (T - 1,) s per MPC step
    linearize_time: np.ndarray | None = None
    assemble_time: np.ndarray | None = None
    qp_time: np.ndarray | None = None
    qp_iterations: np.ndarray | None = None  #: (T - 1,) QP iterations per step (summed over SQP iterations)
    sqp_iterations: np.ndarray | None = None
    qp_solved: np.ndarray | None = None  #: (T - 1,) bool
    fault: np.ndarray | None = None  #: (T - 1,) bool: the step fell back on the shifted previous solution
    predicted_x: np.ndarray | None = None  #: (T - 1, N + 1, 20) the horizon planned at each step
    status: str = "completed"
    fault_messages: tuple[str, ...] = ()
    #: (T - 1,) QPs per step solved by the fallback QP backend after the primary failed
    qp_fallbacks: np.ndarray | None = None
    #: (T - 1,) largest slack of the soft rows per step (m for geometry rows, N for tension rows; 0: all met)
    max_slack: np.ndarray | None = None
    max_geometry_slack: np.ndarray | None = None  #: (T - 1,) m
    #: (T - 1,) full SQP: KKT residual at the step's returned iterate (NaN for RTI), converged, failed line search
    kkt_residual: np.ndarray | None = None
    converged: np.ndarray | None = None
    line_search_failed: np.ndarray | None = None
    #: (T - 1,) s: the RTI's preparation phase of each step (before its measurement) and its feedback phase (from the
    #: measurement to u_0); solve_time is their sum plus the step's rest once u_0 is known (the full step, the shift)
    #: (None in runs recorded before the two phases)
    preparation_time: np.ndarray | None = None
    feedback_time: np.ndarray | None = None
    #: (T - 1,) bool: the feedback took u_0 from the prepared QP solution plus one sensitivity solve (False: it solved
    #: the QP, because the QP was cheap, the active set changed or the backend has no sensitivity; None in older runs)
    feedback_sensitivity: np.ndarray | None = None
    #: (T - 1, 9) the disturbance the MPC used at each step [F_L (N), M_d (N m), tau_d (N m), mu, nu] (the logs of the
    #: load-mass and pulley-inertia factors; zeros: no estimator)
    disturbance_estimate: np.ndarray | None = None
    #: (T - 1, 2) m: the plate rows' back-off the MPC used at each step, of the load's and of the quadrotor's height
    #: (`pulley_verify.estimator.height_backoff`; zeros without measurement noise; None in older runs)
    plate_backoff: np.ndarray | None = None
    #: (5,) the input the plant held before u[0] arrived (seen only with an input latency)
    u_before: np.ndarray | None = None

    def save(self, path: str | Path) -> Path:
        """Write the arrays (and status, fault messages) to ``path`` as .npz, atomically."""
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        arrays["status"] = np.array(self.status)
        arrays["fault_messages"] = np.array(list(self.fault_messages) or [""])
        return write_npz(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """The trajectory in ``path`` as saved (unchecked: see `load_run` for a run `verify` can use)."""
        return cls.from_arrays(read_npz(path))

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> Trajectory:
        """The trajectory of the arrays of a trajectory.npz (unknown names ignored)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"status", "fault_messages"}
        messages = tuple(str(m) for m in data.get("fault_messages", np.array([""])) if str(m))
        return cls(**{k: v for k, v in data.items() if k in names}, status=str(data.get("status", "completed")),
                   fault_messages=messages)


# --- the run directory ------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Run:
    """A recorded closed-loop run read back: its trajectory, scenario, parameters and summary."""

    directory: Path
    trajectory: Trajectory
    scenario: Scenario
    params: PhysicalParams
    summary: RunSummary | None  #: None for a run directory that records no summary (not written by `plan`)
    substeps: int  #: fine samples per interval: x_fine[k * substeps] is x[k]
    schema: int = SCHEMA  #: the format version it was written in

    @property
    def dt(self) -> float:
        """s, the (uniform) interval of the recorded states."""
        return float(self.trajectory.t[1] - self.trajectory.t[0])


def write_run(directory: str | Path, scenario: Scenario, trajectory: Trajectory, summary: RunSummary) -> Path:
    """Write a run directory: scenario.toml, trajectory.npz, then summary.json (each atomically)."""
    directory = Path(directory)
    write_text(directory / SCENARIO_FILE, scenario.to_toml())
    trajectory.save(directory / TRAJECTORY_FILE)
    write_summary(directory, summary)
    return directory


def write_summary(directory: str | Path, summary: RunSummary) -> Path:
    """(Re)write the run's summary.json."""
    return write_json(Path(directory) / SUMMARY_FILE, {"schema": SCHEMA, **summary.to_json()})


def save_run(directory: str | Path, trajectory: Trajectory, scenario: Scenario, params: PhysicalParams) -> Path:
    """Write ``trajectory`` as a run directory `verify` reads, for a run not flown by `plan` (no summary)."""
    directory = Path(directory)
    write_text(directory / SCENARIO_FILE, scenario.to_toml())
    trajectory.save(directory / TRAJECTORY_FILE)
    write_json(directory / SUMMARY_FILE, {"schema": SCHEMA, "scenario": scenario.name, "params": params.to_dict()})
    return directory


def verification_path(directory: str | Path) -> Path:
    """Where `verify` writes the report of a run directory by default."""
    return Path(directory) / VERIFY_FILE


def write_verification(path: str | Path, report: VerificationReport) -> Path:
    """Write ``report`` to ``path`` (a verify.json), atomically."""
    return write_json(path, {"schema": SCHEMA, **report.to_json()})


def read_verification(path: str | Path) -> VerificationReport:
    """The report of a verify.json (or of a run directory's)."""
    path = Path(path)
    if path.is_dir():
        path = verification_path(path)
    data = _read_json_object(path)
    _check_schema(data, path)
    return VerificationReport.from_json(data, path)


def _read_json_object(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot be read as JSON: {exc}", file=path) from None
    if not isinstance(data, dict):
        raise ConfigError("must hold a JSON object", file=path)
    return data


def _check_schema(data: dict, file: Path) -> int:
    schema = data.get("schema", 1)
    if schema not in READABLE_SCHEMAS:
        raise ConfigError(f"run-directory schema {schema!r} is not one this pulley-verify reads "
                          f"({', '.join(map(str, READABLE_SCHEMAS))})", file=file, key="schema", value=schema)
    return schema


def read_summary(directory: str | Path) -> tuple[dict, int]:
    """summary.json of a run directory as a dict and its schema (checked); ({}, SCHEMA) when there is none."""
    path = Path(directory) / SUMMARY_FILE
    if not path.is_file():
        return {}, SCHEMA
    data = _read_json_object(path)
    return data, _check_schema(data, path)


def _fine_layout(traj: Trajectory, file: Path) -> int:
    t, t_fine = traj.t, traj.t_fine
    intervals = len(t) - 1
    if (len(t_fine) - 1) % intervals:
        raise ConfigError(f"has {len(t_fine)} samples, not 1 + a whole number per interval of t ({intervals})",
                          file=file, key="t_fine", value=len(t_fine))
    substeps = (len(t_fine) - 1) // intervals
    scale = max(1.0, float(np.abs(t).max()))
    if not np.allclose(t_fine[::substeps], t, rtol=0.0, atol=1e-9 * scale):
        raise ConfigError("every recorded time t[k] must be the fine sample t_fine[k * substeps]", file=file,
                          key="t_fine", value=substeps)
    if not np.allclose(traj.x_fine[::substeps], traj.x, rtol=0.0, atol=1e-9):
        raise ConfigError("the fine states at the recorded times must be the recorded states x", file=file,
                          key="x_fine", value=substeps)
    return substeps


def _with_load_mass_entry(traj: Trajectory) -> Trajectory:
    """A trajectory whose 7-column ``disturbance_estimate`` (before the parameter entries) gains them, 0."""
    d = traj.disturbance_estimate
    if d is None or d.ndim != 2 or d.shape[1] != S.D_LOAD_MASS:
        return traj
    return dataclasses.replace(traj, disturbance_estimate=np.hstack([d, np.zeros((len(d), S.ND - S.D_LOAD_MASS))]))


def _checked_trajectory(npz: Path) -> Trajectory:
    """The trajectory of ``npz``, with the arrays `verify` needs present, shaped, finite and uniformly timed."""
    if not npz.is_file():
        raise ConfigError("is missing: not a run directory written by `pulley-verify plan`", file=npz)
    try:
        arrays = read_npz(npz)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # truncated, empty or corrupted files too
        raise ConfigError(f"cannot be read as .npz: {' '.join(str(exc).split()) or type(exc).__name__}",
                          file=npz) from None
    for name in REQUIRED_ARRAYS:
        if name not in arrays:
            raise ConfigError("required array is missing", file=npz, key=name)
    traj = _with_load_mass_entry(Trajectory.from_arrays(arrays))
    t, x, u, t_fine = traj.t, traj.x, traj.u, traj.t_fine
    shapes = {"t": (t.ndim == 1 and len(t) >= 2, "(T,) with T >= 2"),
              "x": (x.shape == (len(t), S.NX), f"({len(t)}, {S.NX})"),
              "u": (u.shape == (len(t) - 1, S.NU), f"({len(t) - 1}, {S.NU})"),
              "t_fine": (t_fine.ndim == 1, "(F,)"),
              "x_fine": (traj.x_fine.shape == (len(t_fine), S.NX), f"({len(t_fine)}, 20)")}
    for name, (ok, expected) in shapes.items():
        value = getattr(traj, name)
        if not ok:
            raise ConfigError(f"must have shape {expected}", file=npz, key=name, value=list(value.shape))
        if not np.all(np.isfinite(value)):
            raise ConfigError("contains non-finite values (a diverged run?)", file=npz, key=name)
    optional = (("disturbance_estimate", (len(t) - 1, S.ND)), ("plate_backoff", (len(t) - 1, 2)),
                ("u_before", (S.NU,)))
    for name, shape in optional:
        value = getattr(traj, name)
        if value is not None and (value.shape != shape or not np.all(np.isfinite(value))):
            raise ConfigError(f"must be a finite array of shape {shape}", file=npz, key=name,
                              value=list(value.shape))
    steps = np.diff(t)
    if np.any(steps <= 0) or np.ptp(steps) > 1e-9 * max(1.0, abs(float(t[-1]))):
        raise ConfigError("must be uniformly increasing", file=npz, key="t", value=[float(steps.min()),
                                                                                     float(steps.max())])
    return dataclasses.replace(traj, **{name: getattr(traj, name).astype(float) for name in REQUIRED_ARRAYS})


def load_run(directory: str | Path, params: PhysicalParams | None = None) -> Run:
    """Read and check a run directory. ``params`` overrides the parameters recorded in summary.json (if any).

    Every problem is a `ConfigError` naming the file, the key and the value (`verify` exits 2 with one line).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError("is not a run directory (no such directory)", file=directory)
    data, schema = read_summary(directory)  # the schema first: an unknown format fails before anything else
    npz = directory / TRAJECTORY_FILE
    traj = _checked_trajectory(npz)
    substeps = _fine_layout(traj, npz)
    scenario_file = directory / SCENARIO_FILE
    if not scenario_file.is_file():
        raise ConfigError("is missing: not a run directory written by `pulley-verify plan`", file=scenario_file)
    scenario = load_scenario(scenario_file)
    summary_file = directory / SUMMARY_FILE
    summary = None if set(data) <= IDENTITY_KEYS else RunSummary.from_json(data, summary_file)
    if params is None:
        params = params_from_dict(data["params"], summary_file) if "params" in data else load_params()
    return Run(directory=directory, trajectory=traj, scenario=scenario, params=params, summary=summary,
               substeps=substeps, schema=schema)
