"""Figures of a run in the style of the paper's Fig. 4 and Fig. 5 (matplotlib, written as PNG atomically).

`run_figure`: the x-z path of load and quadrotor with the plates and the cable at regular snapshots (the quadrotor
drawn as its tilted rotor disc), and below it L(t), the inputs f, M, tau, the tilt and the per-step solve time.
`overview_figure`: the x-z paths of several runs side by side (Fig. 4: heights, Fig. 5: lengths).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: no global state, no display backend

from pulley_verify import state as S
from pulley_verify.params import PhysicalParams
from pulley_verify.run_record import RunSummary, Trajectory
from pulley_verify.scenario import Scenario

LOAD_COLOUR, QUAD_COLOUR, CABLE_COLOUR, PLATE_COLOUR = "#d4541a", "#2459bf", "0.25", "0.45"


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save ``fig`` as PNG at ``path`` atomically and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
    return path


def draw_path(ax, traj: Trajectory, scenario: Scenario, params: PhysicalParams, *, snapshot_every: float = 0.5,
              title: str | None = None) -> None:
    """x-z path of load and quadrotor, plates (at t = 0; the end position dashed if they move), cable snapshots."""
    x = traj.x_fine
    x_q = S.quadrotor_position(x)
    for tunnel in scenario.tunnels:
        for moved, style in ((tunnel.at(0.0), "-"), (tunnel.at(traj.t[-1]), "--")):
            for z in moved.z:
                ax.plot(moved.x, [z, z], style, color=PLATE_COLOUR, lw=3 if style == "-" else 1, solid_capstyle="butt")
            if not any(tunnel.velocity):
                break
    times = np.arange(0.0, traj.t_fine[-1] + 1e-9, snapshot_every)
    indices = np.minimum(np.searchsorted(traj.t_fine, times), len(traj.t_fine) - 1)
    radius = params.geometry.quadrotor_radius
    for i in indices:
        ax.plot([x_q[i, 0], x[i, 0]], [x_q[i, 2], x[i, 2]], color=CABLE_COLOUR, lw=0.7, alpha=0.7)
        body_x = S.rotation_zyx(x[i, S.PHI])[:, 0]  # the disc's x-z trace: along the body x axis
        ax.plot(x_q[i, 0] + radius * np.array([-body_x[0], body_x[0]]),
                x_q[i, 2] + radius * np.array([-body_x[2], body_x[2]]), color=QUAD_COLOUR, lw=1.6)
        ax.plot(x[i, 0], x[i, 2], "o", color=LOAD_COLOUR, ms=3)
    ax.plot(x[:, 0], x[:, 2], color=LOAD_COLOUR, lw=1.2, label="load")
    ax.plot(x_q[:, 0], x_q[:, 2], color=QUAD_COLOUR, lw=1.2, label="quadrotor")
    ax.plot(*scenario.goal_load_position[[0, 2]], "x", color="k", ms=7, label="goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)


def run_figure(traj: Trajectory, scenario: Scenario, params: PhysicalParams, summary: RunSummary | None = None):
    """The whole run on one page: path on top; L, inputs, tilt and solve time below."""
    fig = Figure(figsize=(11, 9.5), layout="constrained")
    grid = fig.add_gridspec(3, 2, height_ratios=[1.4, 1, 1])
    ax = fig.add_subplot(grid[0, :])
    title = scenario.name
    if summary:
        clearance = summary.min_clearance_m
        title += (f": {'reached' if summary.reached else 'not reached'}"
                  + ("" if clearance is None else f", min clearance {clearance * 100:.1f} cm"))
    draw_path(ax, traj, scenario, params, title=title)
    ax.legend(loc="upper right", fontsize=8)
    t, u = traj.t[:-1], traj.u
    ax_l = fig.add_subplot(grid[1, 0])
    ax_l.plot(traj.t_fine, traj.x_fine[:, S.L], color="k")
    b = scenario.bounds.cable_length
    ax_l.axhline(b[0], color="r", lw=0.8, ls=":")
    ax_l.axhline(b[1], color="r", lw=0.8, ls=":")
    ax_l.set_ylabel("cable length L (m)")
    ax_f = fig.add_subplot(grid[1, 1])
    ax_f.step(t, u[:, S.THRUST], where="post", color="k", label="f (N)")
    ax_f.set_ylabel("thrust f (N)")
    ax_m = ax_f.twinx()
    for i, name in enumerate(("M_x", "M_y", "M_z")):
        ax_m.step(t, u[:, S.MOMENT.start + i], where="post", lw=0.9, label=f"{name} (N m)")
    ax_m.step(t, u[:, S.TAU], where="post", lw=1.2, color="m", label="tau (N m)")
    ax_m.set_ylabel("M, tau (N m)")
    ax_m.legend(loc="upper right", fontsize=7, ncol=2)
    ax_t = fig.add_subplot(grid[2, 0])
    ax_t.plot(traj.t_fine, np.degrees(S.tilt_angle(traj.x_fine)), color="k")
    ax_t.axhline(np.degrees(scenario.bounds.tilt), color="r", lw=0.8, ls=":")
    ax_t.set_ylabel("tilt (deg)")
    ax_s = fig.add_subplot(grid[2, 1])
    ax_s.plot(t, traj.solve_time * 1e3, ".", ms=2.5, color="k")
    ax_s.set_ylabel("solve time per step (ms)")
    for a in (ax_l, ax_f, ax_t, ax_s):
        a.set_xlabel("t (s)")
        a.grid(True, alpha=0.3)
    return fig


def overview_figure(runs: list[tuple[Trajectory, Scenario, str]], params: PhysicalParams, title: str):
    """x-z paths of several runs stacked (the paper's Fig. 4 / Fig. 5 overview)."""
    fig = Figure(figsize=(10, 2.9 * len(runs)), layout="constrained")
    axes = fig.subplots(len(runs), 1, squeeze=False)
    for ax, (traj, scenario, label) in zip(axes[:, 0], runs, strict=True):
        draw_path(ax, traj, scenario, params, title=label)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    return fig


def known_mismatch(traj: Trajectory, scenario: Scenario, params: PhysicalParams) -> np.ndarray:
    """The disturbance (T - 1, 9) the plant's known mismatch amounts to, NaN where it is not known in closed form:
    a load of mass factor k is mu = ln k and no force (the estimator may split it at rest, where mu and F_z act
    alike), a pulley of inertia factor j is nu = ln j, with no torque; the paper's model flown on the drake-hifi plant
    misses the motor's reaction, a moment tau e_p on the body (the rotor terms are left out)."""
    out = np.full((len(traj.u), S.ND), np.nan)
    out[:, S.D_FORCE] = 0.0
    out[:, S.D_TORQUE] = 0.0
    out[:, S.D_LOAD_MASS] = np.log(scenario.plant.load_mass_factor)
    out[:, S.D_PULLEY_INERTIA] = np.log(scenario.plant.pulley_inertia_factor)
    if scenario.plant.model == "drake-hifi" and scenario.model.dynamics == "paper":
        out[:, S.D_MOMENT] = traj.u[:, S.TAU, None] * params.e_p[None, :]
    else:
        out[:, S.D_MOMENT] = 0.0
    return out


def disturbance_figure(traj: Trajectory, scenario: Scenario, params: PhysicalParams, title: str | None = None):
    """The MPC's disturbance estimate over time (force on the load, moment on the body, torque on the pulley, load
    mass and pulley inertia factors), with the known mismatch (`known_mismatch`) dashed."""
    fig = Figure(figsize=(10, 6.6), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    t = traj.t[:-1]
    d, known = traj.disturbance_estimate.copy(), known_mismatch(traj, scenario, params)
    d[:, S.D_PARAMETERS], known[:, S.D_PARAMETERS] = np.exp(d[:, S.D_PARAMETERS]), np.exp(known[:, S.D_PARAMETERS])
    panels = (("force on load (N)", S.D_FORCE, ("x", "y", "z")), ("moment on body (N m)", S.D_MOMENT, ("x", "y", "z")),
              ("torque on pulley (N m)", slice(S.D_TORQUE, S.D_TORQUE + 1), ("",)),
              ("parameter factor", S.D_PARAMETERS, ("load mass exp(mu)", "pulley inertia exp(nu)")))
    for ax, (label, sl, names) in zip(axes, panels, strict=True):
        for i, name in enumerate(names):
            line, = ax.plot(t, d[:, sl][:, i], lw=1.2, label=f"estimate {name}".strip())
            if np.all(np.isfinite(known[:, sl][:, i])):
                ax.plot(t, known[:, sl][:, i], "--", lw=1.0, color=line.get_color(), label=f"known {name}".strip())
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=6, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(title or f"{scenario.name}: disturbance estimate ({scenario.plant.model} plant, "
                          f"{scenario.model.dynamics} model)")
    return fig
