"""A run directory written by `plan` (trajectory.npz, summary.json, scenario.toml), read and checked for use.

Every problem with the input is a `ConfigError` naming the file, the key and the value, so `verify` can exit 2
with one line.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pulley_verify import state as S
from pulley_verify.errors import ConfigError
from pulley_verify.params import PhysicalParams, load_params, params_from_dict
from pulley_verify.scenario import Scenario, load_scenario

TRAJECTORY_FILE, SUMMARY_FILE, SCENARIO_FILE = "trajectory.npz", "summary.json", "scenario.toml"
#: Arrays `verify` needs from trajectory.npz.
REQUIRED_ARRAYS = ("t", "x", "u", "t_fine", "x_fine")


@dataclass(frozen=True, eq=False)
class Recorded:
    """The arrays of trajectory.npz that verification reads (the layout of `pulley_verify.mpc.Trajectory`)."""

    t: np.ndarray  #: (T,) s
    x: np.ndarray  #: (T, 20)
    u: np.ndarray  #: (T - 1, 5), u[k] held on [t[k], t[k + 1])
    t_fine: np.ndarray  #: (F,) s
    x_fine: np.ndarray  #: (F, 20)
    status: str = "completed"
    u_before: np.ndarray | None = None  #: (5,) the input the plant held before u[0] arrived (input latency)
    disturbance_estimate: np.ndarray | None = None  #: (T - 1, 7) the MPC's disturbance estimate, if recorded


@dataclass(frozen=True, eq=False)
class Run:
    """A recorded closed-loop run: its trajectory, the scenario and the model parameters it was planned with."""

    directory: Path
    trajectory: Recorded
    scenario: Scenario
    params: PhysicalParams
    summary: dict
    substeps: int  #: fine samples per interval: x_fine[k * substeps] is x[k]

    @property
    def dt(self) -> float:
        """s, the (uniform) interval of the recorded states."""
        return float(self.trajectory.t[1] - self.trajectory.t[0])


def _fine_layout(traj: Recorded, file: Path) -> int:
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


def _optional(arrays: dict, name: str, shape: tuple[int, ...], file: Path) -> np.ndarray | None:
    """An optional array of trajectory.npz, checked for its shape and finiteness when present."""
    if name not in arrays:
        return None
    value = np.asarray(arrays[name], dtype=float)
    if value.shape != shape or not np.all(np.isfinite(value)):
        raise ConfigError(f"must be a finite array of shape {shape}", file=file, key=name, value=list(value.shape))
    return value


def load_run(directory: str | Path, params: PhysicalParams | None = None) -> Run:
    """Read and check a run directory. ``params`` overrides the parameters recorded in summary.json (if any)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError("is not a run directory (no such directory)", file=directory)
    npz = directory / TRAJECTORY_FILE
    if not npz.is_file():
        raise ConfigError("is missing: not a run directory written by `pulley-verify plan`", file=npz)
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot be read as .npz: {exc}", file=npz) from None
    for name in REQUIRED_ARRAYS:
        if name not in arrays:
            raise ConfigError("required array is missing", file=npz, key=name)
    t, x, u = arrays["t"], arrays["x"], arrays["u"]
    shapes = {"t": (t.ndim == 1 and len(t) >= 2, "(T,) with T >= 2"),
              "x": (x.shape == (len(t), S.NX), f"({len(t)}, {S.NX})"),
              "u": (u.shape == (len(t) - 1, S.NU), f"({len(t) - 1}, {S.NU})"),
              "t_fine": (arrays["t_fine"].ndim == 1, "(F,)"),
              "x_fine": (arrays["x_fine"].shape == (len(arrays["t_fine"]), S.NX), f"({len(arrays['t_fine'])}, 20)")}
    for name, (ok, expected) in shapes.items():
        if not ok:
            raise ConfigError(f"must have shape {expected}", file=npz, key=name, value=list(arrays[name].shape))
        if not np.all(np.isfinite(arrays[name])):
            raise ConfigError("contains non-finite values (a diverged run?)", file=npz, key=name)
    steps = np.diff(t)
    if np.any(steps <= 0) or np.ptp(steps) > 1e-9 * max(1.0, abs(float(t[-1]))):
        raise ConfigError("must be uniformly increasing", file=npz, key="t", value=[float(steps.min()),
                                                                                     float(steps.max())])
    status = str(arrays["status"]) if "status" in arrays else "completed"
    traj = Recorded(t=t.astype(float), x=x.astype(float), u=u.astype(float),
                    t_fine=arrays["t_fine"].astype(float), x_fine=arrays["x_fine"].astype(float), status=status,
                    u_before=_optional(arrays, "u_before", (S.NU,), npz),
                    disturbance_estimate=_optional(arrays, "disturbance_estimate", (len(t) - 1, S.ND), npz))
    substeps = _fine_layout(traj, npz)
    scenario_file = directory / SCENARIO_FILE
    if not scenario_file.is_file():
        raise ConfigError("is missing: not a run directory written by `pulley-verify plan`", file=scenario_file)
    scenario = load_scenario(scenario_file)
    summary_file = directory / SUMMARY_FILE
    summary: dict = {}
    if summary_file.is_file():
        try:
            summary = json.loads(summary_file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot be read as JSON: {exc}", file=summary_file) from None
        if not isinstance(summary, dict):
            raise ConfigError("must hold a JSON object", file=summary_file)
    if params is None:
        params = params_from_dict(summary["params"], summary_file) if "params" in summary else load_params()
    return Run(directory=directory, trajectory=traj, scenario=scenario, params=params, summary=summary,
               substeps=substeps)


def save_run(directory: str | Path, recorded: Recorded, scenario: Scenario, params: PhysicalParams,
             summary: dict | None = None) -> Path:
    """Write ``recorded`` as a run directory `verify` reads (for runs not made by `plan`, e.g. constructed tests)."""
    from pulley_verify.io import write_json, write_npz, write_text

    directory = Path(directory)
    write_text(directory / SCENARIO_FILE, scenario.to_toml())
    write_npz(directory / TRAJECTORY_FILE, t=recorded.t, x=recorded.x, u=recorded.u, t_fine=recorded.t_fine,
              x_fine=recorded.x_fine, status=np.array(recorded.status))
    write_json(directory / SUMMARY_FILE, {**(summary or {}), "scenario": scenario.name, "params": params.to_dict()})
    return directory
