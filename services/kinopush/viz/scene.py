"""The robot and the box at a recorded state, from the one MJCF model.

:class:`Scene` builds the plant's scene (``models/hector/scene.xml`` + the scenario's box), puts
a ``PlantState`` into it (forward kinematics only: nothing is simulated) and hands out what the
viewers draw: the primitive shapes of every visible geom in its body frame (static) and each
body's world pose (per state). The video and the snapshots render it with MuJoCo itself
(:meth:`Scene.render`, offscreen, ``MUJOCO_GL=egl``), with force arrows.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

#: N -> m: arrow length per newton in the pictures and the 3D views, hands (25 N = 0.2 m) and
#: feet (the weight, 164 N = 0.33 m)
HAND_SCALE, FOOT_SCALE = 0.008, 0.002
#: arrow colours (RGBA 0..1): measured contact force, MPC command
RGBA_MEASURED = (0.95, 0.25, 0.2, 1.0)
RGBA_COMMANDED = (0.2, 0.55, 1.0, 1.0)
GEOM_KINDS = {"box", "capsule", "cylinder", "sphere"}


@dataclass(frozen=True)
class Shape:
    """One visible geom in its body's frame. ``size``: box half sizes (3); capsule/cylinder
    (radius, half length along local z); sphere (radius,). m."""

    name: str
    body: str
    kind: str
    size: tuple
    pos: tuple        # m, body frame
    quat_wxyz: tuple  # body frame
    rgba: tuple


class Scene:
    """MuJoCo model + data of a scenario's scene, posed from recorded states."""

    def __init__(self, *, box):
        """``box``: a :class:`kinopush.models.BoxGeometry` or None (see :meth:`of_scenario`,
        :func:`box_of_task`)."""
        import mujoco

        from kinopush.models import JOINT_NAMES, build_scene

        self._mj = mujoco
        self.model = m = build_scene(box=box)
        self.data = mujoco.MjData(m)
        self.has_box = box is not None
        self._jq = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._bq = m.jnt_qposadr[m.joint("box_free").id] if self.has_box else None
        mujoco.mj_forward(m, self.data)
        kinds = {int(getattr(mujoco.mjtGeom, f"mjGEOM_{k.upper()}")): k for k in GEOM_KINDS}
        self.shapes: list[Shape] = []
        for g in range(m.ngeom):
            kind = kinds.get(int(m.geom_type[g]))
            if kind is None or m.geom_group[g] > 2 or m.geom_rgba[g, 3] == 0 or m.geom_bodyid[g] == 0:
                continue   # the floor (world body), markers, invisible groups
            body = m.body(int(m.geom_bodyid[g])).name
            size = m.geom_size[g]
            size = tuple(map(float, size[:3] if kind == "box" else size[:1] if kind == "sphere" else size[:2]))
            self.shapes.append(Shape(name=m.geom(g).name or f"{body}_{kind}{g}", body=body, kind=kind,
                                     size=size, pos=tuple(map(float, m.geom_pos[g])),
                                     quat_wxyz=tuple(map(float, m.geom_quat[g])),
                                     rgba=tuple(map(float, m.geom_rgba[g]))))
        self.bodies = sorted({s.body for s in self.shapes}, key=lambda b: m.body(b).id)
        # ids once: MuJoCo's named accessors cost ~10 us a call
        self._body_id = {b: m.body(b).id for b in self.bodies}
        self._contact_sites = [(f"{s}_{p}", m.site(f"{s}_{p}").id) for s in ("left", "right")
                               for p in ("hand", "foot")]

    @classmethod
    def of_scenario(cls, scenario) -> "Scene":
        from kinopush.plant.core import box_geometry

        return cls(box=box_geometry(scenario))

    def set_state(self, state) -> None:
        """Pose the scene at a PlantState (positions only; kinematics, sites, geoms)."""
        d = self.data
        d.qpos[0:3] = state.p_WB
        d.qpos[3:7] = state.quat_WB_wxyz
        d.qpos[self._jq] = state.q
        if self._bq is not None:
            d.qpos[self._bq:self._bq + 3] = state.p_WO
            d.qpos[self._bq + 3:self._bq + 7] = state.quat_WO_wxyz
        self._mj.mj_kinematics(self.model, d)

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """World position (m) and quaternion (w-x-y-z) of a body at the current state."""
        b = self._body_id.get(body)
        if b is None:
            b = self.model.body(body).id
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def site(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(name).id].copy()

    def contact_points(self) -> dict[str, np.ndarray]:
        """World positions of the hand and foot contact sites (where the force arrows start)."""
        x = self.data.site_xpos
        return {name: x[i].copy() for name, i in self._contact_sites}

    # -- offscreen rendering (video, snapshots) ---------------------------------------------
    def renderer(self, *, width: int, height: int, quality: str = "high"):
        """An offscreen renderer. ``quality`` "fast": no shadows, reflections or multisampling
        (about 8x cheaper with software OpenGL, as on machines without a GPU); "high": MuJoCo's
        scene as the plant's viewer shows it."""
        m = self.model
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
        m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        self._fast = quality == "fast"
        if self._fast:
            m.vis.quality.offsamples = 0
        return self._mj.Renderer(m, height=height, width=width)

    def render(self, renderer, *, lookat, arrows=(), distance: float = 2.0, azimuth: float = 60.0,
               elevation: float = -15.0) -> np.ndarray:
        """RGB image (H, W, 3) of the current state; ``arrows``: (start, vector (m), rgba)."""
        mj = self._mj
        cam = mj.MjvCamera()
        cam.type = mj.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = lookat
        cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
        renderer.update_scene(self.data, camera=cam)
        scn = renderer.scene
        if getattr(self, "_fast", False):
            scn.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
            scn.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        for start, vec, rgba in arrows:
            if scn.ngeom >= scn.maxgeom or float(np.linalg.norm(vec)) < 1e-3:
                continue
            g = scn.geoms[scn.ngeom]
            mj.mjv_initGeom(g, mj.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.zeros(9),
                            np.asarray(rgba, np.float32))
            mj.mjv_connector(g, mj.mjtGeom.mjGEOM_ARROW, 0.012, np.asarray(start, float),
                             np.asarray(start, float) + np.asarray(vec, float))
            scn.ngeom += 1
        return renderer.render()


def box_of_task(task):
    """The box of a Task message (what a live viewer knows of the scene)."""
    from kinopush.models import BoxGeometry

    return BoxGeometry(size_m=tuple(map(float, task.box_size_m)), mass_kg=float(task.box_mass_kg),
                       mu_ground=float(task.mu_ground), p_xy_W=tuple(map(float, task.p_box0_W[:2])),
                       yaw_rad=float(task.yaw_box0), mu_hand=float(task.mu_hand))


def force_arrows(scene: Scene, *, diag=None, wrench=None) -> list:
    """Arrows of the measured (PlantDiag) and commanded (MpcWrench) hand and foot forces at the
    current state: hand forces BY the hand ON the box, foot forces ground reaction on the robot."""
    pts = scene.contact_points()
    out = []
    for msg, rgba, fh, ff in ((diag, RGBA_MEASURED, "f_hand_box_W", "f_foot_W"),
                              (wrench, RGBA_COMMANDED, "F_hand_W", "F_foot_W")):
        if msg is None:
            continue
        h, f = np.asarray(getattr(msg, fh)).reshape(2, 3), np.asarray(getattr(msg, ff)).reshape(2, 3)
        for i, s in enumerate(("left", "right")):
            # a hand arrow ends at the hand (it points into the box: drawn from the hand it would
            # be hidden inside it)
            out.append((pts[f"{s}_hand"] - h[i] * HAND_SCALE, h[i] * HAND_SCALE, rgba))
            out.append((pts[f"{s}_foot"], f[i] * FOOT_SCALE, rgba))
    return out


def latest_at(msgs, ticks: np.ndarray, tick: int):
    """The last message of ``msgs`` (sorted by tick, ``ticks`` their ticks) at or before ``tick``."""
    i = int(np.searchsorted(ticks, tick, side="right")) - 1
    return msgs[i] if i >= 0 else None
