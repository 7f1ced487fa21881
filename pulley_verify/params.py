"""Physical parameters of the quadrotor-pulley system, read from ``models/*.toml`` and validated once."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pulley_verify.config import Table, read_toml
from pulley_verify.errors import ConfigError
from pulley_verify.resources import data_dir, portable_path

DEFAULT_PARAMS_FILE = "default.toml"


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class CollisionGeometry:
    """Sizes of the collision shapes used by verification (m); not part of the dynamics."""

    quadrotor_radius: float = 0.25  #: m, radius of the rotor disc span
    quadrotor_height: float = 0.08  #: m, thickness of the rotor disc
    load_radius: float = 0.05  #: m, the load as a sphere
    cable_radius: float = 0.003  #: m

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value) or value <= 0.0:
                raise ConfigError("must be a finite number > 0", key=f"geometry.{f.name}", value=value)


@dataclass(frozen=True, eq=False)
class PhysicalParams:
    """Masses, inertias and geometry of the quadrotor-pulley system (SI units).

    Validated at construction: positive masses, a symmetric positive-definite quadrotor inertia that obeys the
    triangle inequality of its principal moments, ``r > 0``, ``I_p > 0``, a unit pulley axis ``e_p`` and ``g > 0``.
    """

    m_Q: float  #: kg, quadrotor mass (pulley housing included)
    m_L: float  #: kg, suspended point-mass load
    I_Q: np.ndarray  #: kg m^2, 3x3 quadrotor inertia about its centre of mass, body frame
    I_p: float  #: kg m^2, pulley (spool + rotor) moment of inertia about its shaft
    r: float  #: m, pulley radius
    e_p: np.ndarray  #: unit vector of the pulley shaft in the body frame
    g: float = 9.81  #: m/s^2, gravity along -e_3
    geometry: CollisionGeometry = field(default_factory=CollisionGeometry)
    source: str = "<python>"  #: where the values came from (a file path or "<python>")

    def __post_init__(self) -> None:
        file = self.source
        for name in ("m_Q", "m_L", "I_p", "r", "g"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not np.isfinite(value):
                raise ConfigError("must be a finite number", file=file, key=name, value=value)
            if value <= 0.0:
                raise ConfigError("must be > 0", file=file, key=name, value=value)
            object.__setattr__(self, name, float(value))
        inertia = np.asarray(self.I_Q, dtype=float)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ConfigError("must be a finite 3x3 matrix", file=file, key="I_Q", value=inertia.tolist())
        if not np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(inertia).max())):
            raise ConfigError("must be symmetric", file=file, key="I_Q", value=inertia.tolist())
        moments = np.linalg.eigvalsh(inertia)
        if moments[0] <= 0.0:
            raise ConfigError(f"must be positive definite (principal moments {moments.tolist()})", file=file,
                              key="I_Q", value=inertia.tolist())
        if moments[0] + moments[1] < moments[2] * (1.0 - 1e-12):
            raise ConfigError(f"violates the triangle inequality: principal moments {moments.tolist()} have "
                              f"{moments[0]:.6g} + {moments[1]:.6g} < {moments[2]:.6g}, so no rigid body has them",
                              file=file, key="I_Q", value=inertia.tolist())
        axis = np.asarray(self.e_p, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)):
            raise ConfigError("must be a finite 3-vector", file=file, key="e_p", value=axis.tolist())
        if abs(np.linalg.norm(axis) - 1.0) > 1e-9:
            raise ConfigError(f"must be a unit vector (norm {np.linalg.norm(axis):.6g})", file=file, key="e_p",
                              value=axis.tolist())
        object.__setattr__(self, "I_Q", _frozen(0.5 * (inertia + inertia.T)))
        object.__setattr__(self, "e_p", _frozen(axis))

    @property
    def m_total(self) -> float:
        """kg, quadrotor plus load."""
        return self.m_Q + self.m_L

    def replace(self, **changes) -> PhysicalParams:
        """A validated copy with some fields changed (e.g. a heavier load for a mismatch study)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready view of the parameters."""
        return {
            "m_Q": self.m_Q, "m_L": self.m_L, "I_Q": self.I_Q.tolist(), "I_p": self.I_p, "r": self.r,
            "e_p": self.e_p.tolist(), "g": self.g, "geometry": dataclasses.asdict(self.geometry),
            "source": portable_path(self.source),
        }


def default_params_path() -> Path:
    """Path of the packaged default parameter set."""
    return data_dir("models") / DEFAULT_PARAMS_FILE


def load_params(path: str | Path | None = None) -> PhysicalParams:
    """Read and validate a parameter TOML (default: ``models/default.toml``).

    Raises `ConfigError` (a `ValueError`) naming the file, the key and the bad value.
    """
    path = default_params_path() if path is None else Path(path)
    return load_params_data(read_toml(path), file=path)


def load_params_data(data: dict, *, file: str | Path = "<data>") -> PhysicalParams:
    """Validate parameter data (a dict as parsed from a parameter TOML), exactly as `load_params` does."""
    path = Path(file)
    root = Table(data, file=path)
    quad, load, pulley = root.table("quadrotor", required=True), root.table("load", required=True), \
        root.table("pulley", required=True)
    env, geom = root.table("environment"), root.table("geometry")
    defaults = CollisionGeometry()
    values = dict(
        m_Q=quad.number("mass", required=True, positive=True),
        I_Q=quad.matrix("inertia", (3, 3)),
        m_L=load.number("mass", required=True, positive=True),
        r=pulley.number("radius", required=True, positive=True),
        I_p=pulley.number("inertia", required=True, positive=True),
        e_p=pulley.vector("shaft_axis", 3, default=(0.0, 1.0, 0.0)),
        g=env.number("gravity", 9.81, positive=True),
    )
    geometry_values = {f.name: geom.number(f.name, getattr(defaults, f.name), positive=True)
                       for f in dataclasses.fields(CollisionGeometry)}
    for table in (root, quad, load, pulley, env, geom):
        table.finish()
    keys = {"I_Q": "quadrotor.inertia", "e_p": "pulley.shaft_axis"}
    try:
        return PhysicalParams(**values, geometry=CollisionGeometry(**geometry_values), source=str(path))
    except ConfigError as exc:
        raise ConfigError(exc.reason, file=path, key=keys.get(exc.key, exc.key), value=exc.value) from None


def params_from_dict(data: dict, file: str | Path | None = None) -> PhysicalParams:
    """The parameters of a `PhysicalParams.to_dict` view (e.g. a run's summary.json), validated.

    Raises `ConfigError` naming ``file`` and the missing or bad key.
    """
    if not isinstance(data, dict):
        raise ConfigError("expected a table of parameters", file=file, key="params", value=type(data).__name__)
    names = ("m_Q", "m_L", "I_Q", "I_p", "r", "e_p")
    for name in names:
        if name not in data:
            raise ConfigError("required key is missing", file=file, key=f"params.{name}")
    geometry = data.get("geometry", {})
    known = {f.name for f in dataclasses.fields(CollisionGeometry)}
    if not isinstance(geometry, dict) or set(geometry) - known:
        raise ConfigError(f"expected a table with keys among {sorted(known)}", file=file, key="params.geometry",
                          value=geometry)
    try:
        return PhysicalParams(m_Q=data["m_Q"], m_L=data["m_L"], I_Q=np.asarray(data["I_Q"], dtype=float),
                              I_p=data["I_p"], r=data["r"], e_p=np.asarray(data["e_p"], dtype=float),
                              g=data.get("g", 9.81), geometry=CollisionGeometry(**geometry),
                              source=str(data.get("source", file or "<dict>")))
    except ConfigError as exc:
        raise ConfigError(exc.reason, file=file, key=f"params.{exc.key}", value=exc.value) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"malformed parameters: {exc}", file=file, key="params") from None
