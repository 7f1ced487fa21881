"""Sweep definitions (``ocp/sweeps/*.toml``): a base scenario, fixed overrides, grids and seeded random draws over
dotted scenario keys, validated strictly and expanded into `Case`s (one closed-loop run each).

A key is a dotted path into the scenario's data, with list indices: ``duration``, ``horizon.N``,
``tunnels[0].z``, ``start.load_position[1]``, ``plant.load_mass_factor``, ``measurement.position_noise``; a key under
``params.`` goes into the parameter file's data instead (``params.pulley.radius``: model and plant alike). Derived
tunnel keys map onto a tunnel's intervals (m): ``tunnels[i].gap`` and ``tunnels[i].mid_height`` onto ``z``,
``tunnels[i].length`` and ``tunnels[i].entrance`` onto ``x``, ``tunnels[i].width`` and ``tunnels[i].lateral_offset``
(the y of its centre line) onto ``y``; what a case does not set keeps the base's value (a longer tunnel keeps its
entrance, a lower gap its mid-height); ``tunnels[i].spacing`` (i >= 1) puts tunnel i's entrance that far beyond
tunnel i - 1's exit. Course keys (`pulley_verify.sweep.course`: ``tunnels.count``, ``course.run_out``,
``course.time_per_metre``, ``course.direction``) then keep the first tunnels, place the goal beyond them, set the
duration and turn the course to its travel direction. Keys are checked against the base with the sweep's
``[overrides]`` applied, so an override may add tunnels that grid and random keys then vary. Every case is
re-validated as a scenario file is, so a bad value is a `ConfigError` naming the sweep file, the key and the value
before anything runs.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import itertools
import json
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pulley_verify.config import Table, check_number, read_toml
from pulley_verify.errors import ConfigError
from pulley_verify.ocp.solver import DEFAULT_SOLVER, SOLVERS
from pulley_verify.params import PhysicalParams, default_params_path, load_params, load_params_data
from pulley_verify.resources import data_dir
from pulley_verify.scenario import Scenario, load_scenario, load_scenario_data, with_defaults
from pulley_verify.sweep.course import REPLACES, apply_course, check_value, is_course_key

#: Folder of the packaged sweeps, inside ``ocp/``.
SWEEPS_DIR = "sweeps"
#: Which closed-loop runs a sweep keeps as run directories (``DIR/runs/<case_id>/``).
KEEP_RUNS = ("none", "failed", "all")
#: The kept runs of a sweep that does not say.
DEFAULT_KEEP_RUNS = "failed"
#: How a case is checked: "verify" (`pulley_verify.verify.verify_run`: Drake geometry, step replay, cable tension)
#: or "analytic" (faster: `pulley_verify.geometry.clearances`, whose sampled rotor disc can read up to about 1 cm
#: too large, and the cable tension; no Drake, no replay).
CHECKS = ("verify", "analytic")
#: Random draws: name -> number of arguments (``choice`` takes a list of any length).
DISTRIBUTIONS = {"uniform": 2, "loguniform": 2, "normal": 2, "integers": 2, "choice": None}
#: Derived tunnel keys: name -> (interval it maps onto, role in that interval, must be > 0). A role other than
#: "size" places the interval; two such keys of one interval conflict.
DERIVED = {"gap": ("z", "size", True), "mid_height": ("z", "centre", False),
           "length": ("x", "size", True), "entrance": ("x", "low", False), "spacing": ("x", "after", True),
           "width": ("y", "size", True), "lateral_offset": ("y", "centre", False)}
#: The most cases one sweep may expand to.
MAX_CASES = 100_000

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_DERIVED_KEY = re.compile(r"^tunnels\[(\d+)\]\.([a-z_]+)$")


@dataclass(frozen=True)
class Distribution:
    """A seeded random draw of one key: ``uniform [low, high]``, ``loguniform [low, high]``, ``normal [mean, std]``,
    ``integers [low, high]`` (both included) or ``choice [values...]``."""

    name: str
    args: tuple

    def draw(self, rng: np.random.Generator) -> Any:
        a = self.args
        if self.name == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if self.name == "loguniform":
            return float(np.exp(rng.uniform(np.log(a[0]), np.log(a[1]))))
        if self.name == "normal":
            return float(rng.normal(a[0], a[1]))
        if self.name == "integers":
            return int(rng.integers(a[0], a[1], endpoint=True))
        return copy.deepcopy(a[int(rng.integers(len(a)))])

    def describe(self) -> str:
        return f"{self.name} {list(self.args)}"


@dataclass(frozen=True, eq=False)
class Case:
    """One closed-loop run of a sweep: its axis values, the validated scenario and parameters it flies."""

    case_id: str  #: 16 hex digits of a SHA-256 of the scenario, the parameters and the solver
    index: int  #: position in the sweep's expansion order
    values: dict[str, Any]  #: axis key -> value, and "seed" (measurement.seed)
    scenario: Scenario
    params: PhysicalParams
    solver: str
    check: str = "verify"  #: one of `CHECKS`


@dataclass(frozen=True, eq=False)
class SweepSpec:
    """A validated sweep file; `cases` expands it."""

    name: str
    source: Path
    description: str
    base: Path  #: the base scenario file
    base_name: str  #: the base as the sweep file names it
    params_file: Path  #: the parameter file (default: models/default.toml)
    solver: str
    check: str  #: one of `CHECKS`
    seeds: int  #: noise realisations per case: measurement.seed = base seed + 0 .. seeds - 1
    keep_runs: str
    overrides: dict[str, Any]
    grid: dict[str, list]  #: key -> values, crossed in this order
    random: dict[str, Distribution]
    draws: int  #: random draws (0 without random keys), crossed with the grid
    random_seed: int
    base_data: dict[str, Any] = field(repr=False, default_factory=dict)  #: the base scenario with defaults filled
    params_data: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def axes(self) -> list[str]:
        """The keys a case varies (grid, then random), without the seed."""
        return [*self.grid, *self.random]

    @property
    def size(self) -> int:
        """Number of cases before duplicates are merged."""
        grid = int(np.prod([len(v) for v in self.grid.values()])) if self.grid else 1
        return grid * max(self.draws, 1) * self.seeds

    def cases(self) -> list[Case]:
        """Every case, validated; cases with equal scenario, parameters and solver are merged (first kept)."""
        grid_points = list(itertools.product(*self.grid.values())) if self.grid else [()]
        draws = [self._draw(j) for j in range(self.draws)] if self.random else [{}]
        base_seed = int(self.base_data.get("measurement", {}).get("seed", 0))
        seeds = [None] if self.seeds == 1 else [base_seed + s for s in range(self.seeds)]
        out, seen = [], set()
        for point, drawn, seed in itertools.product(grid_points, draws, seeds):
            values = {**dict(zip(self.grid, point, strict=True)), **drawn}
            case = self._case(len(out), values, seed)
            if case.case_id not in seen:
                seen.add(case.case_id)
                out.append(case)
        return out

    def _draw(self, j: int) -> dict[str, Any]:
        """Random values of draw ``j``: each key from its own stream, so adding a key or a draw changes no other."""
        return {key: dist.draw(np.random.default_rng([self.random_seed, j, zlib.crc32(key.encode())]))
                for key, dist in self.random.items()}

    def _case(self, index: int, values: dict[str, Any], seed: int | None) -> Case:
        data, params_data = copy.deepcopy(self.base_data), copy.deepcopy(self.params_data)
        assignments = {**self.overrides, **values}
        if seed is not None:
            assignments["measurement.seed"] = seed
        where = ", ".join([f"{k} = {_short(v)}" for k, v in values.items()]
                          + ([f"measurement.seed = {seed}"] if seed is not None else []))
        apply_assignments(data, params_data, assignments, self._error_for(where))
        try:
            params = load_params_data(params_data, file=self.params_file)
            scenario = load_scenario_data(data, file=self.source, name=f"{self.name}[{index}]")
            check_endpoints(scenario, params)
        except ConfigError as exc:
            raise ConfigError(exc.reason + (f" (in the case {where})" if where else ""), file=self.source,
                              key=exc.key, value=exc.value) from None
        shown = {**values, "seed": scenario.measurement.seed}
        return Case(case_id=case_id(scenario, params, self.solver, self.check), index=index, values=shown,
                    scenario=scenario, params=params, solver=self.solver, check=self.check)

    def _error_for(self, where: str):
        def error(key: str, reason: str, value: Any = None) -> ConfigError:
            return ConfigError(reason + (f" (in the case {where})" if where else ""), file=self.source, key=key,
                               value=value)
        return error


def case_id(scenario: Scenario, params: PhysicalParams, solver: str, check: str = "verify") -> str:
    """Stable id of a case: 16 hex digits of the SHA-256 of its full scenario (defaults filled), parameters, solver
    and check."""
    physical = {k: v for k, v in params.to_dict().items() if k != "source"}
    text = json.dumps({"scenario": scenario.to_dict(), "params": physical, "solver": solver, "check": check},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def check_endpoints(scenario: Scenario, params: PhysicalParams) -> None:
    """`ConfigError` when a case's start or goal hanging state touches a plate (`run_mpc` would refuse it)."""
    from pulley_verify.mpc import check_endpoints_clear

    check_endpoints_clear(scenario, params)


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return json.dumps(value) if isinstance(value, list | dict) else repr(value)


# --- reading a sweep file ------------------------------------------------------------------------------------------

def resolve_spec_path(spec: str | Path) -> Path:
    """The sweep file ``spec``; a bare name not found here is looked up among the packaged ``ocp/sweeps/``."""
    path = Path(spec)
    if path.exists() or path.parent != Path("."):
        return path
    packaged = data_dir("ocp") / SWEEPS_DIR
    for candidate in (packaged / path.name, packaged / f"{path.name}.toml"):
        if candidate.is_file():
            return candidate
    return path


def packaged_sweeps() -> list[Path]:
    """The sweep files shipped in ``ocp/sweeps/``, sorted."""
    return sorted((data_dir("ocp") / SWEEPS_DIR).glob("*.toml"))


def _resolve_data_file(table: Table, name: str, value: str, folder: str) -> Path:
    """A file named in a sweep: relative to the sweep file, else to the packaged data folder ``folder``."""
    here = Path(table.file).parent / value
    if here.is_file():
        return here
    packaged = data_dir(folder) / value
    if packaged.is_file():
        return packaged
    raise table.error(name, f"file not found (looked beside the sweep file and in the packaged {folder}/)", value)


def _flatten(data: dict, prefix: str, is_leaf) -> dict[str, Any]:
    """Nested tables of unquoted dotted keys (``a.b = 1``) as flat dotted keys (``"a.b" = 1``)."""
    out = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict) and not is_leaf(value):
            out.update(_flatten(value, full + ".", is_leaf))
        else:
            out[full] = value
    return out


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file, its base scenario and parameter file; `ConfigError` on anything wrong.

    Keys and value kinds are checked here; `SweepSpec.cases` builds and validates every case as a scenario.
    """
    path = Path(path)
    root = Table(read_toml(path), file=path)
    description = root.string("description", "")
    base = _resolve_data_file(root, "base", root.string("base"), "ocp")
    params_name = root.raw("params")
    if params_name is None:
        params_file = default_params_path()
    elif isinstance(params_name, str):
        params_file = _resolve_data_file(root, "params", params_name, "models")
    else:
        # a [params] table would be ambiguous with params.* keys: overrides go in [overrides]
        raise root.error("params", "expected a parameter file name (override values under [overrides] as "
                                   "\"params.pulley.radius\" = ...)", params_name)
    solver = root.string("solver", DEFAULT_SOLVER, choices=tuple(SOLVERS))
    check = root.string("check", "verify", choices=CHECKS)
    seeds = root.integer("seeds", 1, minimum=1, maximum=10_000)
    keep_runs = root.string("keep_runs", DEFAULT_KEEP_RUNS, choices=KEEP_RUNS)
    overrides_table = root.table("overrides")
    grid_table = root.table("grid")
    random_table = root.table("random")
    root.finish()

    load_scenario(base)  # the base on its own: its errors name its own file
    load_params(params_file)
    base_data = with_defaults(read_toml(base), file=base)
    params_data = read_toml(params_file)
    checker = _KeyChecker(base_data, params_data, path)

    overrides = _flatten(overrides_table.data, "", lambda v: False)
    for key, value in overrides.items():
        checker.check(f"overrides.{key}", key, value)
    checker = checker.with_overrides(overrides)

    grid = _flatten(grid_table.data, "", lambda v: False)
    for key, values in grid.items():
        name = f"grid.{key}"
        if not isinstance(values, list) or not values:
            raise ConfigError("expected a non-empty list of values", file=path, key=name, value=values)
        for value in values:
            checker.check(name, key, value)
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise ConfigError("has duplicate values", file=path, key=name, value=values)

    settings = {"draws", "seed"}
    random_items = {k: v for k, v in random_table.data.items() if k not in settings}
    random_raw = _flatten(random_items, "", lambda v: len(v) == 1 and next(iter(v)) in DISTRIBUTIONS)
    draws = random_table.integer("draws", 0, minimum=0, maximum=MAX_CASES)
    random_seed = random_table.integer("seed", 0, minimum=0)
    random = {key: _distribution(path, f"random.{key}", value, checker, key) for key, value in random_raw.items()}
    if random and draws == 0:
        raise ConfigError("must be >= 1 when random keys are given", file=path, key="random.draws", value=draws)
    if draws and not random:
        raise ConfigError("random draws of no key: add keys to [random], e.g. "
                          "\"measurement.position_noise\" = { uniform = [0.0, 0.01] }", file=path,
                          key="random.draws", value=draws)

    everything = [("overrides", k) for k in overrides] + [("grid", k) for k in grid] + [("random", k) for k in random]
    _check_conflicts(path, everything, seeds)

    spec = SweepSpec(name=path.stem, source=path, description=description, base=base,
                     base_name=root.data["base"], params_file=params_file,
                     solver=solver, check=check, seeds=seeds, keep_runs=keep_runs, overrides=overrides, grid=grid,
                     random=random, draws=draws if random else 0, random_seed=random_seed, base_data=base_data,
                     params_data=params_data)
    if spec.size > MAX_CASES:
        raise ConfigError(f"expands to {spec.size} cases, more than {MAX_CASES}", file=path, key="grid")
    return spec


def _distribution(path: Path, name: str, value: Any, checker: _KeyChecker, key: str) -> Distribution:
    if not (isinstance(value, dict) and len(value) == 1 and next(iter(value)) in DISTRIBUTIONS):
        raise ConfigError(f"expected one distribution, {{ {' | '.join(DISTRIBUTIONS)} = [...] }}", file=path,
                          key=name, value=value)
    kind, args = next(iter(value.items()))
    where = f"{name}.{kind}"
    if not isinstance(args, list) or not args:
        raise ConfigError("expected a non-empty list", file=path, key=where, value=args)
    count = DISTRIBUTIONS[kind]
    if count is not None:
        if len(args) != count:
            raise ConfigError(f"expected {count} numbers", file=path, key=where, value=args)
        if kind == "integers":
            if not all(isinstance(a, int) and not isinstance(a, bool) for a in args) or args[0] > args[1]:
                raise ConfigError("expected two integers [low, high], low <= high", file=path, key=where, value=args)
        else:
            for a in args:
                check_number(a, lambda reason, _v: ConfigError(reason, file=path, key=where, value=args))
            if kind in ("uniform", "loguniform") and not args[0] < args[1]:
                raise ConfigError("must be an increasing interval [low, high]", file=path, key=where, value=args)
            if kind == "loguniform" and args[0] <= 0:
                raise ConfigError("needs low > 0", file=path, key=where, value=args)
            if kind == "normal" and args[1] < 0:
                raise ConfigError("needs a standard deviation >= 0", file=path, key=where, value=args)
        probes = [args[0]] if kind == "normal" else [args[0], args[1]]
    else:
        probes = args
    for probe in probes:
        checker.check(name, key, probe)
    return Distribution(kind, tuple(args))


def _check_conflicts(path: Path, keys: list[tuple[str, str]], seeds: int) -> None:
    """One key set twice, or a derived key together with the interval it maps onto, is an error (two derived keys
    of one interval, such as gap and mid_height, are not)."""
    claimed: dict[str, str] = {}  # key -> "section.key" that set it
    by_derived: dict[str, str] = {}  # interval key -> "section.key" of a derived key mapping onto it
    placed: dict[str, str] = {}  # interval key -> "section.key" of the derived key placing it (not its size)
    replaced = {old: new for new, olds in REPLACES.items() for old in olds}  # key -> course key taking it over
    for section, key in keys:
        name = f"{section}.{key}"
        if key in claimed:
            raise ConfigError(f"already set by {claimed[key]}", file=path, key=name)
        claimed[key] = name
        for other in (*REPLACES.get(key, ()), replaced.get(key)):
            if other in claimed and other != key:
                raise ConfigError(f"conflicts with {claimed[other]}", file=path, key=name)
        derived = _DERIVED_KEY.match(key)
        if derived and derived.group(2) in DERIVED:
            interval_name, role, _ = DERIVED[derived.group(2)]
            interval = f"tunnels[{derived.group(1)}].{interval_name}"
            if interval in claimed:
                raise ConfigError(f"conflicts with {claimed[interval]}", file=path, key=name)
            if role != "size" and interval in placed:
                raise ConfigError(f"conflicts with {placed[interval]}", file=path, key=name)
            by_derived.setdefault(interval, name)
            if role != "size":
                placed[interval] = name
        elif key in by_derived:
            raise ConfigError(f"conflicts with {by_derived[key]}", file=path, key=name)
    if seeds > 1 and "measurement.seed" in claimed:
        raise ConfigError(f"conflicts with {claimed['measurement.seed']} (seeds sets measurement.seed)", file=path,
                          key="seeds", value=seeds)


# --- applying dotted keys ------------------------------------------------------------------------------------------

def parse_key(key: str) -> list[str | int]:
    """``"tunnels[0].z[1]"`` -> ``["tunnels", 0, "z", 1]``; `ValueError` on bad syntax."""
    parts: list[str | int] = []
    for segment in key.split("."):
        match = _SEGMENT.match(segment)
        if match is None:
            raise ValueError(f"bad key segment {segment!r}: expected name or name[index]")
        parts.append(match.group(1))
        parts.extend(int(i) for i in re.findall(r"\[(\d+)\]", match.group(2)))
    return parts


class _KeyChecker:
    """Checks at load time that a key exists in the base (or its parameter file) and a value has the right kind."""

    def __init__(self, base_data: dict, params_data: dict, path: Path) -> None:
        self.base_data, self.params_data, self.path = base_data, params_data, path

    def with_overrides(self, overrides: dict[str, Any]) -> _KeyChecker:
        """A checker of the base with ``overrides`` applied (keys of tunnels an override adds then exist)."""
        data, params_data = copy.deepcopy(self.base_data), copy.deepcopy(self.params_data)

        def error(key: str, reason: str, value: Any = None) -> ConfigError:
            return ConfigError(reason, file=self.path, key=f"overrides.{key}", value=value)

        apply_assignments(data, params_data, overrides, error)
        return _KeyChecker(data, params_data, self.path)

    def check(self, name: str, key: str, value: Any) -> None:
        def error(reason: str, bad: Any = None) -> ConfigError:
            return ConfigError(reason, file=self.path, key=name, value=bad)

        if isinstance(value, dict):
            raise error("expected a value, not a table", value)
        if is_course_key(key):
            check_value(key, value, len(self.base_data.get("tunnels", [])), lambda reason: error(reason, value))
            return
        try:
            parts = parse_key(key)
        except ValueError as exc:
            raise error(str(exc)) from None
        derived = _DERIVED_KEY.match(key)
        if derived and derived.group(2) in DERIVED:
            _, role, positive = DERIVED[derived.group(2)]
            check_number(value, lambda reason, v: error(reason, v), positive=positive)
            if role == "after" and int(derived.group(1)) == 0:
                raise error("places a tunnel after the one before it: tunnels[0] has none (use entrance)", value)
            _lookup(self.base_data, ["tunnels", int(derived.group(1))], lambda reason: error(reason, value),
                    key)
            return
        if parts[0] == "params":
            if len(parts) < 2:
                raise error("expected params.<table>.<key>, e.g. params.pulley.radius")
            _lookup(self.params_data, parts[1:-1], lambda reason: error(reason, value), key, parent=True)
            return
        _lookup(self.base_data, parts[:-1], lambda reason: error(reason, value), key, parent=True)
        if len(parts) == 1 and parts[0] not in self.base_data:
            close = difflib.get_close_matches(str(parts[0]), list(self.base_data), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise error(f"not a scenario key{hint}", value)


def _lookup(data: Any, parts: list[str | int], error, key: str, *, parent: bool = False) -> Any:
    """The item at ``parts`` of ``data``; raises ``error(reason)`` (a `ConfigError`) when a table or index on the way
    does not exist."""
    node, walked = data, []
    for part in parts:
        if isinstance(part, int):
            if not isinstance(node, list):
                raise error(f"{'.'.join(map(str, walked)) or 'the scenario'} is not a list")
            if part >= len(node):
                raise error(f"index {part} out of range: the base has {len(node)} {'.'.join(map(str, walked))}")
            node = node[part]
        else:
            if not isinstance(node, dict):
                raise error(f"{'.'.join(map(str, walked))} is not a table")
            if part not in node:
                close = difflib.get_close_matches(part, list(node), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise error(f"no {part!r} in the base{hint}")
            node = node[part]
        walked.append(part)
    if parent and not isinstance(node, dict | list):
        raise error(f"{key} does not name a value in a table")
    return node


def apply_assignments(data: dict, params_data: dict, assignments: dict[str, Any], error) -> None:
    """Set every dotted key of ``assignments`` in the scenario ``data`` (or ``params_data`` for ``params.``) in
    place: direct keys first, then derived tunnel keys onto the intervals they left. ``error(key, reason, value)``
    builds the exception."""
    derived: dict[tuple[int, str], dict[str, float]] = {}
    course_keys = {key: value for key, value in assignments.items() if is_course_key(key)}
    for key, value in assignments.items():
        if key in course_keys:
            continue
        match = _DERIVED_KEY.match(key)
        if match and match.group(2) in DERIVED:
            interval, role, _ = DERIVED[match.group(2)]
            derived.setdefault((int(match.group(1)), interval), {})[role] = float(value)
            continue
        parts = parse_key(key)
        target, parts = (params_data, parts[1:]) if parts[0] == "params" else (data, parts)
        node = _lookup(target, parts[:-1], lambda reason, k=key, v=value: error(k, reason, v), key, parent=True)
        last = parts[-1]
        if isinstance(last, int) and (not isinstance(node, list) or last >= len(node)):
            raise error(key, "index out of range", value)
        node[last] = copy.deepcopy(value)
    for (index, interval), roles in sorted(derived.items()):  # tunnel i - 1 placed before tunnel i's spacing
        tunnel = data["tunnels"][index]
        low, high = (float(v) for v in tunnel[interval])
        size = roles.get("size", high - low)
        if "low" in roles:
            low = roles["low"]
        elif "after" in roles:
            low = float(data["tunnels"][index - 1]["x"][1]) + roles["after"]
        elif "centre" in roles:
            low = roles["centre"] - size / 2
        else:
            low = (low + high) / 2 - size / 2 if interval != "x" else low
        tunnel[interval] = [round(low, 12), round(low + size, 12)]  # 1e-12 m: 1.7, not 1.7000000000000002
    apply_course(data, course_keys)
