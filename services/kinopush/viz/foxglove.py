"""Foxglove 3D channels of a recording: the robot and the box as ``foxglove.SceneUpdate``
entities attached to per-body frames, the frames as ``foxglove.FrameTransforms``, force arrows and
the MPC's plan as SceneUpdates in the world frame (protobuf, Foxglove's own schemas from
``foxglove-schemas-protobuf``, carried in the file).

Topics (frame ``world``: W, z up; one frame per MuJoCo body, named after it):

- ``/tf`` (foxglove.FrameTransforms): world -> each body, from the recorded PlantState (50 Hz)
- ``/scene/robot`` (foxglove.SceneUpdate): one entity per body with its geoms (cubes, cylinders,
  spheres; a capsule is a cylinder and two spheres), re-sent every second so a seek finds them
- ``/scene/forces`` (foxglove.SceneUpdate): arrows of the measured contact forces (PlantDiag,
  red) and the MPC's commanded forces (MpcWrench, blue)
- ``/scene/mpc`` (foxglove.SceneUpdate): the MPC's predicted CoM path (yellow), its reference
  (green) and the planned footholds (ControllerPreview)

All stamps are the record's log time (wall clock of the run), as the 3D panel expects.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

TF_TOPIC, ROBOT_TOPIC, FORCES_TOPIC, MPC_TOPIC = "/tf", "/scene/robot", "/scene/forces", "/scene/mpc"
TF_EVERY = 20          # plant ticks between transforms (50 Hz at 1 kHz)
SCENE_PERIOD_NS = 1_000_000_000


@lru_cache(maxsize=None)
def schema(name: str) -> bytes:
    """Serialized FileDescriptorSet of Foxglove message ``name`` (e.g. "SceneUpdate") and its imports."""
    import importlib

    from google.protobuf import descriptor_pb2

    cls = getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd):
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())
    add(cls.DESCRIPTOR.file)
    return fds.SerializeToString()


def _pb():
    from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return FrameTransforms, SceneUpdate, ArrowPrimitive


def _stamp(ts, ns: int) -> None:
    ts.seconds, ts.nanos = divmod(int(ns), 1_000_000_000)


def _quat_x_to(v) -> tuple:
    """Quaternion (x, y, z, w) turning +x onto the direction of ``v`` (scalar math: called per arrow)."""
    x, y, z = (float(c) for c in v)
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    x, y, z = x / n, y / n, z / n
    # half-way quaternion: axis e_x x v = (0, -z, y), w = 1 + x, normalised
    w = 1.0 + x
    if w < 1e-9:
        return (0.0, 0.0, 1.0, 0.0)   # v = -x: half a turn about z
    k = 1.0 / math.sqrt(w * w + z * z + y * y)
    return (0.0, -z * k, y * k, w * k)


def _set_pose(pose, pos, q_wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in pos)
    w, x, y, z = (float(v) for v in q_wxyz)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = x, y, z, w


def _set_color(c, rgba) -> None:
    c.r, c.g, c.b, c.a = (float(v) for v in rgba)


#: topic -> Foxglove schema name
TOPICS = {TF_TOPIC: "FrameTransforms", ROBOT_TOPIC: "SceneUpdate", FORCES_TOPIC: "SceneUpdate",
          MPC_TOPIC: "SceneUpdate"}
POSE_EVERY = 10        # plant ticks between scene poses (the PlantDiag rate: arrows start right)


class FoxgloveScene:
    """Builds the Foxglove messages of one run from its Scene (MuJoCo model + posed data)."""

    def __init__(self, scene):
        self.scene = scene
        self._last_scene_ns = None
        self._posed = False

    @classmethod
    def of_scenario(cls, scenario) -> "FoxgloveScene":
        from kinopush.viz.scene import Scene

        return cls(Scene.of_scenario(scenario))

    def messages_for(self, msg, stamp_ns: int) -> list[tuple[str, bytes]]:
        """(topic, protobuf bytes) of the Foxglove messages a recorded kinopush message makes
        (in tick order per type): PlantState -> /tf (+ /scene/robot every second), PlantDiag and
        MpcWrench -> /scene/forces, ControllerPreview -> /scene/mpc."""
        name = msg.TYPE.name
        out = []
        if name == "PlantState":
            if msg.tick % POSE_EVERY == 0 or not self._posed:
                self.scene.set_state(msg)
                self._posed = True
            if msg.tick % TF_EVERY == 0:
                out.append((TF_TOPIC, self.transforms(stamp_ns)))
                if self.robot_due(stamp_ns):
                    out.append((ROBOT_TOPIC, self.robot(stamp_ns)))
        elif not self._posed:
            return out
        elif name == "PlantDiag" and msg.tick % TF_EVERY == 0:
            out.append((FORCES_TOPIC, self.forces(stamp_ns, diag=msg)))
        elif name == "MpcWrench":
            out.append((FORCES_TOPIC, self.forces(stamp_ns, wrench=msg)))
        elif name == "ControllerPreview":
            out.append((MPC_TOPIC, self.mpc(stamp_ns, msg)))
        return out

    # -- frames ------------------------------------------------------------------------
    def transforms(self, stamp_ns: int) -> bytes:
        """FrameTransforms world -> every body at the scene's current state."""
        FrameTransforms, _, _ = _pb()
        msg = FrameTransforms()
        for b in self.scene.bodies:
            p, q = self.scene.body_pose(b)
            tf = msg.transforms.add()
            _stamp(tf.timestamp, stamp_ns)
            tf.parent_frame_id, tf.child_frame_id = "world", b
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in p)
            w, x, y, z = (float(v) for v in q)
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = x, y, z, w
        return msg.SerializeToString()

    def robot_due(self, stamp_ns: int) -> bool:
        """Time to (re-)send the robot's entities (every SCENE_PERIOD_NS)."""
        if self._last_scene_ns is None or stamp_ns - self._last_scene_ns >= SCENE_PERIOD_NS:
            self._last_scene_ns = stamp_ns
            return True
        return False

    def robot(self, stamp_ns: int) -> bytes:
        """SceneUpdate: one entity per body (frame = the body) holding its geoms."""
        from kinopush.robot import R_from_quat_wxyz

        _, SceneUpdate, _ = _pb()
        msg = SceneUpdate()
        ents = {}
        for s in self.scene.shapes:
            e = ents.get(s.body)
            if e is None:
                e = ents[s.body] = msg.entities.add()
                _stamp(e.timestamp, stamp_ns)
                e.frame_id, e.id = s.body, s.body
                e.frame_locked = True   # moves with its frame between scene updates
            if s.kind == "box":
                c = e.cubes.add()
                _set_pose(c.pose, s.pos, s.quat_wxyz)
                c.size.x, c.size.y, c.size.z = (2 * v for v in s.size)
                _set_color(c.color, s.rgba)
            elif s.kind == "sphere":
                self._sphere(e, s.pos, s.size[0], s.rgba)
            else:   # cylinder, capsule: a cylinder along local z (+ end spheres)
                r, hl = s.size
                c = e.cylinders.add()
                _set_pose(c.pose, s.pos, s.quat_wxyz)
                c.size.x = c.size.y = 2 * r
                c.size.z = 2 * hl
                c.bottom_scale = c.top_scale = 1.0
                _set_color(c.color, s.rgba)
                if s.kind == "capsule":
                    axis = R_from_quat_wxyz(np.asarray(s.quat_wxyz))[:, 2]
                    for sign in (-1.0, 1.0):
                        self._sphere(e, np.asarray(s.pos) + sign * hl * axis, r, s.rgba)
        return msg.SerializeToString()

    @staticmethod
    def _sphere(entity, pos, r, rgba) -> None:
        sp = entity.spheres.add()
        _set_pose(sp.pose, pos)
        sp.size.x = sp.size.y = sp.size.z = 2 * r
        _set_color(sp.color, rgba)

    # -- forces and the MPC's plan -------------------------------------------------------
    def forces(self, stamp_ns: int, *, diag=None, wrench=None) -> bytes:
        """SceneUpdate with the arrows of a PlantDiag (measured) or an MpcWrench (commanded)."""
        from kinopush.viz.scene import force_arrows

        _, SceneUpdate, _ = _pb()
        msg = SceneUpdate()
        e = msg.entities.add()
        _stamp(e.timestamp, stamp_ns)
        e.frame_id, e.id = "world", "measured" if diag is not None else "commanded"
        for start, vec, rgba in force_arrows(self.scene, diag=diag, wrench=wrench):
            n = float(np.linalg.norm(vec))
            if n < 1e-3:
                continue
            a = e.arrows.add()
            a.pose.position.x, a.pose.position.y, a.pose.position.z = (float(v) for v in start)
            (a.pose.orientation.x, a.pose.orientation.y, a.pose.orientation.z,
             a.pose.orientation.w) = _quat_x_to(vec)
            head = min(0.04, 0.3 * n)
            a.shaft_length, a.head_length = n - head, head
            a.shaft_diameter, a.head_diameter = 0.012, 0.03
            _set_color(a.color, rgba)
        return msg.SerializeToString()

    def mpc(self, stamp_ns: int, preview) -> bytes:
        """SceneUpdate: predicted CoM path, its reference, planned footholds (stance stages)."""
        _, SceneUpdate, _ = _pb()
        msg = SceneUpdate()
        e = msg.entities.add()
        _stamp(e.timestamp, stamp_ns)
        e.frame_id, e.id = "world", "mpc"
        for field, rgba in (("p_com_W", (1.0, 0.8, 0.0, 1.0)), ("p_com_ref_W", (0.0, 0.85, 0.45, 1.0))):
            pts = np.asarray(getattr(preview, field)).reshape(-1, 3)
            if len(pts) < 2:
                continue
            ln = e.lines.add()
            ln.type = ln.LINE_STRIP
            ln.thickness, ln.scale_invariant = 0.01, False
            _set_pose(ln.pose, (0, 0, 0))
            for p in pts:
                q = ln.points.add()
                q.x, q.y, q.z = (float(v) for v in p)
            _set_color(ln.color, rgba)
        feet = np.asarray(preview.p_foot_W).reshape(-1, 2, 3)
        on = np.asarray(preview.stance).reshape(-1, 2) > 0.5
        for side, rgba in ((0, (0.25, 0.8, 0.25, 1.0)), (1, (0.8, 0.25, 0.8, 1.0))):
            for p in feet[on[:, side], side]:
                self._sphere(e, p, 0.015, rgba)
        return msg.SerializeToString()
