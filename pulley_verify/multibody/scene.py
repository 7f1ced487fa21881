"""The system and the tunnels as Drake `SceneGraph` geometry, posed from the paper's state; signed distances per body.

A standalone `SceneGraph` with one source: a frame per body (quadrotor, load, each cable capsule) and one per
tunnel (its displacement ``velocity * t``), posed through a `FramePoseVector` on the source's pose port of one
context that is reused for every query.

- Plates: boxes of the tunnel's x and y extent and thickness ``plate_thickness`` (default `PLATE_THICKNESS`), each
  with its gap-facing face at the scenario's height: the lower plate occupies [z0 - t, z0], the upper [z1, z1 + t],
  so the gap is the scenario's. (The OCP and `pulley_verify.geometry` see zero-thickness plates; the thickness only
  matters beside and behind a plate.)
- Load: a sphere of ``geometry.load_radius`` at x_L.
- Cable: the segment from the quadrotor's centre of mass to the load centre (the model's cable line), covered by a
  chain of ``cable_capsules`` capsules of ``geometry.cable_radius`` and fixed length ``cable_segment`` (m): each
  query spreads them evenly along the current cable, overlapping, so any length in [cable_segment,
  cable_capsules * cable_segment] is covered exactly (a shorter cable: the capsules overhang its ends by up to
  (cable_segment - L) / 2, into the load sphere and the rotor disc). No `ChangeShape`, so collision filters stay.
- Quadrotor: the rotor disc (cylinder of ``geometry.quadrotor_radius`` and ``quadrotor_height``, axis body z,
  centred at the centre of mass) as a union of capsules that contains it and exceeds it by at most
  ``quadrotor_tolerance`` (`pulley_verify.multibody.disc_cover`): distances to it are safe (never larger than to
  the disc) and at most that much too small.

Only body-plate pairs are queried: every pair within the system and within the tunnels is filtered once, in the
model, before the context exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    CollisionFilterDeclaration,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    GeometrySet,
    ProximityProperties,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from pulley_verify import state as S
from pulley_verify.geometry import BODIES, DISC_COVER_TOLERANCE, VERIFY_PLATE_THICKNESS
from pulley_verify.multibody.disc_cover import disc_capsule_cover
from pulley_verify.params import CollisionGeometry
from pulley_verify.scenario import Tunnel

#: m, default thickness of a tunnel plate.
PLATE_THICKNESS = VERIFY_PLATE_THICKNESS
#: m, default largest amount by which the quadrotor's capsule cover exceeds its rotor disc.
QUADROTOR_TOLERANCE = DISC_COVER_TOLERANCE
#: m, default length of one cable capsule.
CABLE_SEGMENT = 0.1
PLATES = ("lower", "upper")


@dataclass(frozen=True)
class Contact:
    """The closest body-plate pair of one body at one pose: signed distance (m), tunnel index, plate name."""

    distance: float
    body: str
    tunnel: int
    plate: str


class Scene:
    """Drake geometry of the system and ``tunnels``; `distances` gives the closest plate of each body at a state."""

    def __init__(self, tunnels: list[Tunnel] | tuple[Tunnel, ...], geometry: CollisionGeometry, *,
                 cable_segment: float = CABLE_SEGMENT, cable_capsules: int = 16,
                 plate_thickness: float = PLATE_THICKNESS, quadrotor_tolerance: float = QUADROTOR_TOLERANCE) -> None:
        if not cable_segment > 0 or cable_capsules < 1:
            raise ValueError(f"need cable_segment > 0 and cable_capsules >= 1, got {cable_segment}, {cable_capsules}")
        if not plate_thickness > 0:
            raise ValueError(f"plate_thickness must be > 0, got {plate_thickness}")
        self.tunnels = tuple(tunnels)
        self.geometry = geometry
        self.cable_segment, self.cable_capsules = float(cable_segment), int(cable_capsules)
        self.plate_thickness = float(plate_thickness)
        self.quadrotor_tolerance = float(quadrotor_tolerance)
        self.quadrotor_capsules = disc_capsule_cover(geometry.quadrotor_radius, geometry.quadrotor_height,
                                                     quadrotor_tolerance)
        sg = self.scene_graph = SceneGraph()
        source = self._source = sg.RegisterSource("pulley_verify.scene")
        self._label: dict = {}  # GeometryId -> (body, tunnel index, plate)
        robot, environment = [], []

        def add(frame, shape, name, X_FG=None):
            gid = sg.RegisterGeometry(source, frame, GeometryInstance(X_FG or RigidTransform(), shape, name))
            sg.AssignRole(source, gid, ProximityProperties())
            return gid

        self._quadrotor = sg.RegisterFrame(source, GeometryFrame("quadrotor"))
        for i, capsule in enumerate(self.quadrotor_capsules):
            p_a, p_b = np.asarray(capsule.p_a), np.asarray(capsule.p_b)
            X = RigidTransform(RotationMatrix.MakeFromOneVector(p_b - p_a, 2), 0.5 * (p_a + p_b))
            gid = add(self._quadrotor, Capsule(capsule.radius, capsule.length), f"quadrotor_{i}", X)
            self._label[gid] = ("quadrotor", -1, "")
            robot.append(gid)
        self._load = sg.RegisterFrame(source, GeometryFrame("load"))
        gid = add(self._load, Sphere(geometry.load_radius), "load")
        self._label[gid] = ("load", -1, "")
        robot.append(gid)
        self._cable = []
        for i in range(self.cable_capsules):
            frame = sg.RegisterFrame(source, GeometryFrame(f"cable_{i}"))
            gid = add(frame, Capsule(geometry.cable_radius, self.cable_segment), f"cable_{i}")
            self._label[gid] = ("cable", -1, "")
            self._cable.append(frame)
            robot.append(gid)
        self._tunnel_frames = []
        half = 0.5 * self.plate_thickness
        for j, tunnel in enumerate(self.tunnels):
            frame = sg.RegisterFrame(source, GeometryFrame(f"tunnel_{j}"))
            self._tunnel_frames.append(frame)
            size = (tunnel.x[1] - tunnel.x[0], tunnel.y[1] - tunnel.y[0], self.plate_thickness)
            centre = (0.5 * (tunnel.x[0] + tunnel.x[1]), 0.5 * (tunnel.y[0] + tunnel.y[1]))
            for plate, z in zip(PLATES, (tunnel.z[0] - half, tunnel.z[1] + half), strict=True):
                gid = add(frame, Box(*size), f"tunnel_{j}_{plate}", RigidTransform([*centre, z]))
                self._label[gid] = ("plate", j, plate)
                environment.append(gid)
        manager = sg.collision_filter_manager()
        manager.Apply(CollisionFilterDeclaration().ExcludeWithin(GeometrySet(robot))
                      .ExcludeWithin(GeometrySet(environment)))
        self.context = sg.CreateDefaultContext()
        self._pose_port = sg.get_source_pose_port(source)
        self._query_port = sg.get_query_output_port()

    @classmethod
    def for_cable_lengths(cls, tunnels, geometry: CollisionGeometry, lengths: np.ndarray, **kwargs) -> Scene:
        """A scene whose cable chain covers every length in ``lengths`` (m) without overhang (at most 0.1 m links)."""
        lengths = np.asarray(lengths, dtype=float)
        segment = float(min(CABLE_SEGMENT, lengths.min()))
        count = max(1, int(np.ceil(lengths.max() / segment - 1e-12)))
        return cls(tunnels, geometry, cable_segment=segment, cable_capsules=count, **kwargs)

    # --- posing -------------------------------------------------------------------------------------------------
    def set_state(self, x: np.ndarray, t: float = 0.0) -> None:
        """Pose every frame for the paper's state ``x`` (20,) at time ``t`` (s; moves the tunnels)."""
        poses = FramePoseVector()
        x_q = S.quadrotor_position(x)
        poses.set_value(self._quadrotor, RigidTransform(RollPitchYaw(x[S.PHI]), x_q))
        poses.set_value(self._load, RigidTransform(x[S.X_L]))
        length = float(x[S.L])
        p = x[S.P] / np.linalg.norm(x[S.P])
        rotation = RotationMatrix.MakeFromOneVector(p, 2)
        n, seg = self.cable_capsules, self.cable_segment
        if length >= seg and n > 1:
            centres = seg / 2 + (length - seg) * np.arange(n) / (n - 1)
        else:
            centres = np.full(n, length / 2)
        for frame, s in zip(self._cable, centres, strict=True):
            poses.set_value(frame, RigidTransform(rotation, x_q + s * p))
        for frame, tunnel in zip(self._tunnel_frames, self.tunnels, strict=True):
            poses.set_value(frame, RigidTransform(np.asarray(tunnel.velocity) * t))
        self._pose_port.FixValue(self.context, poses)

    # --- queries ------------------------------------------------------------------------------------------------
    def query_object(self):
        return self._query_port.Eval(self.context)

    def _closest(self, max_distance: float) -> dict[str, Contact | None]:
        best: dict[str, Contact | None] = dict.fromkeys(BODIES)
        label = self._label
        for pair in self.query_object().ComputeSignedDistancePairwiseClosestPoints(max_distance):
            first, second = label[pair.id_A], label[pair.id_B]
            body, plate = (first, second) if second[0] == "plate" else (second, first)
            current, distance = best[body[0]], pair.distance
            if current is None or distance < current.distance:
                best[body[0]] = Contact(float(distance), body[0], plate[1], plate[2])
        return best

    def distances(self, x: np.ndarray, t: float = 0.0, max_distance: float = np.inf) -> dict[str, Contact | None]:
        """Per body (`pulley_verify.geometry.BODIES`), its closest plate at state ``x``, time ``t``; None if no plate
        is within ``max_distance`` (m) or there is no tunnel. Negative distances are penetration depths.

        Drake returns only the pairs within ``max_distance`` (its broadphase culls the others), so a small one makes
        the query cheap."""
        self.set_state(x, t)
        return self._closest(max_distance)

    def distances_along(self, xs: np.ndarray, ts: np.ndarray, max_distance: float = np.inf
                        ) -> list[dict[str, Contact | None]]:
        """`distances` at each state of xs (n, 20) and time of ts (n,): one query per pose."""
        return [self.distances(x, float(t), max_distance) for x, t in zip(xs, ts, strict=True)]
