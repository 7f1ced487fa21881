"""3-D replay of a run with Drake's Meshcat: the recording exported as one self-contained HTML page (offline).

Scene: each tunnel's plates as thin boxes (moved with the tunnel's velocity), the load as a sphere, the cable as a
thin cylinder from the quadrotor to the load (scaled to L), the quadrotor as a disc of its rotor span with a marker
on its body x axis. Frames are sampled from the plant's fine samples at ``fps``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.geometry import Box, Cylinder, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from pulley_verify import state as S
from pulley_verify.io import write_text
from pulley_verify.params import PhysicalParams
from pulley_verify.scenario import Scenario

#: Plate thickness drawn in the replay (m); the plates are zero-thickness in the cost and the clearance reference.
PLATE_THICKNESS = 0.01


def _cable_pose(x_q: np.ndarray, p: np.ndarray, length: float) -> RigidTransform:
    """Pose of a z-aligned unit cylinder's frame: at the cable's midpoint, its z axis along -p."""
    z = -p / np.linalg.norm(p)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), x_q + 0.5 * length * p)


def replay_html(t_fine: np.ndarray, x_fine: np.ndarray, scenario: Scenario, params: PhysicalParams, *,
                fps: float = 30.0, meshcat: Meshcat | None = None) -> str:
    """The recording's self-contained HTML page (about 2-3 MB)."""
    meshcat = meshcat or Meshcat()
    meshcat.Delete()
    meshcat.DeleteRecording()
    geometry = params.geometry
    plate_rgba = Rgba(0.55, 0.58, 0.65, 0.55)
    for j, tunnel in enumerate(scenario.tunnels):
        size = (tunnel.x[1] - tunnel.x[0], tunnel.y[1] - tunnel.y[0], PLATE_THICKNESS)
        for i in range(2):
            meshcat.SetObject(f"/tunnels/{j}/plate{i}", Box(*size), plate_rgba)
    meshcat.SetObject("/system/load", Sphere(geometry.load_radius), Rgba(0.85, 0.33, 0.1, 1.0))
    meshcat.SetObject("/system/quadrotor/disc", Cylinder(geometry.quadrotor_radius, geometry.quadrotor_height),
                      Rgba(0.15, 0.35, 0.75, 0.8))
    meshcat.SetObject("/system/quadrotor/nose", Sphere(0.03), Rgba(0.9, 0.9, 0.1, 1.0))
    meshcat.SetTransform("/system/quadrotor/nose", RigidTransform([geometry.quadrotor_radius, 0.0, 0.0]))
    meshcat.SetObject("/system/cable/line", Cylinder(max(geometry.cable_radius, 0.004), 1.0), Rgba(0.1, 0.1, 0.1, 1))
    def pose(t: float, x: np.ndarray, time_in_recording: float | None) -> None:
        x_q = S.quadrotor_position(x)
        meshcat.SetTransform("/system/quadrotor", RigidTransform(RotationMatrix(RollPitchYaw(x[S.PHI])), x_q),
                             time_in_recording)
        meshcat.SetTransform("/system/load", RigidTransform(x[S.X_L]), time_in_recording)
        meshcat.SetTransform("/system/cable", _cable_pose(x_q, x[S.P], x[S.L]), time_in_recording)
        meshcat.SetProperty("/system/cable/line", "scale", [1.0, 1.0, float(x[S.L])], time_in_recording)
        for j, tunnel in enumerate(scenario.tunnels):
            moved = tunnel.at(t)
            centre = [0.5 * (moved.x[0] + moved.x[1]), 0.5 * (moved.y[0] + moved.y[1])]
            for i, z in enumerate(moved.z):
                meshcat.SetTransform(f"/tunnels/{j}/plate{i}", RigidTransform([*centre, z]), time_in_recording)

    pose(0.0, x_fine[0], None)  # the still scene a viewer sees before the animation plays
    points = np.vstack([x_fine[:, S.X_L], S.quadrotor_position(x_fine)])
    low, high = points.min(axis=0), points.max(axis=0)
    centre, span = 0.5 * (low + high), float(np.max(high - low))
    meshcat.SetCameraPose(centre + np.array([0.1 * span, -0.75 * span - 0.5, 0.25 * span]), centre)
    meshcat.StartRecording(fps, False)
    frame_times = np.arange(0.0, t_fine[-1] + 1e-9, 1.0 / fps)
    indices = np.minimum(np.searchsorted(t_fine, frame_times), len(t_fine) - 1)
    for t, index in zip(frame_times, indices, strict=True):
        pose(float(t), x_fine[index], float(t))
    meshcat.StopRecording()
    meshcat.PublishRecording()
    return offline(meshcat.StaticHtml())


#: Network addresses in Meshcat's page: two a browser could fetch or follow (WebXR controller profiles, a link shown
#: when WebXR is missing) and two in comments and messages; replaced so the page holds no network reference at all.
#: (The XHTML namespace "http://www.w3.org/1999/xhtml" is an identifier, never fetched, and stays.)
NETWORK_REFERENCES = {"https://cdn.jsdelivr.net/npm/@webxr-input-profiles/assets@1.0/dist/profiles": "",
                      'A.href="https://immersiveweb.dev/"': 'A.href="#"',
                      "https://developer.mozilla.org/": "developer.mozilla.org/",
                      "https://beej.us/": "beej.us/"}


def offline(page: str) -> str:
    """The page with every fetchable network reference removed (the WebXR controller profiles and a link)."""
    for old, new in NETWORK_REFERENCES.items():
        page = page.replace(old, new)
    return page


def write_replay(path: str | Path, t_fine: np.ndarray, x_fine: np.ndarray, scenario: Scenario,
                 params: PhysicalParams, *, fps: float = 30.0, meshcat: Meshcat | None = None) -> Path:
    """Write the replay page to ``path`` (atomically)."""
    return write_text(path, replay_html(t_fine, x_fine, scenario, params, fps=fps, meshcat=meshcat))
