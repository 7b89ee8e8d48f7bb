"""The one robot model of kinopush: HECTOR in MJCF, loaded by MuJoCo and Pinocchio.

Files follow MuJoCo Menagerie's layout: ``hector/hector.xml`` (the robot) and
``hector/scene.xml`` (robot + floor). :func:`build_scene` adds a scenario's box with
``mujoco.MjSpec`` (never by string templating).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from kinopush import SHARE_DIR

import numpy as np

MODEL_DIR = SHARE_DIR / "models" / "hector"
HECTOR_XML = MODEL_DIR / "hector.xml"
SCENE_XML = MODEL_DIR / "scene.xml"

SIDES = ("left", "right")
LEG_JOINTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle")
ARM_JOINTS = ("shoulder_pitch", "shoulder_roll", "elbow")
#: Actuated joints in wire and MuJoCo order: left leg, right leg, left arm, right arm.
JOINT_NAMES: tuple[str, ...] = tuple(f"{s}_{j}" for s in SIDES for j in LEG_JOINTS) + tuple(
    f"{s}_{j}" for s in SIDES for j in ARM_JOINTS)
NJ = len(JOINT_NAMES)
#: Motor torque limits, N m (Unitree A1: 33.5; knee with halved gear ratio: 67).
TAU_MAX = np.array([67.0 if n.endswith("knee") else 33.5 for n in JOINT_NAMES])
#: Motor speed limit, rad/s (A1).
QD_MAX = 21.0
#: Sites used as contact/kinematic points by the planner, controller and mapper.
SITES = tuple(f"{s}_{p}" for s in SIDES for p in ("hand", "foot", "hip", "shoulder", "toe", "heel"))
BOX_BODY = "box"
BOX_GEOM = "box"
FLOOR_GEOM = "floor"
#: Collision bit of objects (the box): the robot's body shells (hector.xml class "shell": motor
#: housings, links) have contype OBJECT_BIT and conaffinity 0, so they touch objects only, not the
#: floor or the robot (bit 1 is the environment: floor and box, touched by feet, hands and trunk).
OBJECT_BIT = 4


@lru_cache(maxsize=1)
def _home_qpos() -> tuple:
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    return tuple(m.key("home").qpos[:7 + NJ])


def home_qpos() -> np.ndarray:
    """Robot qpos of the ``home`` keyframe: trunk position (m), quaternion (w-x-y-z), 16 joints
    (rad, JOINT_NAMES order). A fresh copy each call."""
    return np.array(_home_qpos())


#: the four sole points: the robot starts with the lowest of them on the floor (z = 0)
SOLE_SITES = tuple(f"{s}_{p}" for s in SIDES for p in ("toe", "heel"))


@lru_cache(maxsize=1)
def _initial_qpos() -> tuple:
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_kinematics(m, d)
    q = d.qpos[:7 + NJ].copy()
    q[2] -= min(d.site_xpos[m.site(s).id][2] for s in SOLE_SITES)
    return tuple(q)


def initial_qpos() -> np.ndarray:
    """Robot qpos the plant starts from: the ``home`` keyframe with the trunk lowered until the
    lowest sole point (toe/heel site) is on the floor. The keyframe's trunk height 0.5485 m
    leaves the soles 0.373 mm above it (the exact touching height with the home angles is
    0.197 + 0.04 + 0.44 cos 45 deg = 0.548127 m); starting there would drop the robot at t = 0.
    Units and order as :func:`home_qpos`. A fresh copy each call."""
    return np.array(_initial_qpos())


@dataclass(frozen=True, kw_only=True)
class BoxGeometry:
    """A rigid box resting on the floor.

    size_m: full side lengths (l along box x, w along y, h along z), m.
    mass_kg: mass, kg. mu_ground: box-ground Coulomb coefficient.
    p_xy_W: initial centre position in the world frame, m. yaw_rad: initial yaw about z.
    ground_friction: "mujoco" (MuJoCo contact friction) or "fmu" (MuJoCo keeps only the
    normal force; tangential friction is applied by the plant from an FMU).
    """

    size_m: tuple[float, float, float]
    mass_kg: float
    mu_ground: float
    p_xy_W: tuple[float, float]
    yaw_rad: float = 0.0
    mu_hand: float = 0.8
    ground_friction: str = "mujoco"


def build_scene_spec(*, box: BoxGeometry | None):
    """Return an ``mujoco.MjSpec`` of scene.xml plus the box (if any)."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    if box is None:
        return spec
    l, w, h = box.size_m
    body = spec.worldbody.add_body(name=BOX_BODY, pos=[box.p_xy_W[0], box.p_xy_W[1], h / 2],
                                   quat=[np.cos(box.yaw_rad / 2), 0, 0, np.sin(box.yaw_rad / 2)])
    body.add_freejoint(name="box_free")
    body.add_geom(name=BOX_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[l / 2, w / 2, h / 2],
                  mass=box.mass_kg, rgba=[0.55, 0.4, 0.25, 1.0],
                  # hand-box friction is MuJoCo's max of the two geoms: the box side is the hand's
                  friction=[box.mu_hand, 0.005, 0.0001], contype=1, conaffinity=1 | OBJECT_BIT)
    body.add_site(name="box_center", pos=[0, 0, 0], size=[0.01, 0.01, 0.01], group=4)
    # Box-ground contact through an explicit pair so its friction is exactly mu_ground,
    # independent of the floor's (foot) friction; the automatic box-floor contact is excluded.
    spec.add_exclude(bodyname1="world", bodyname2=BOX_BODY)
    pair = spec.add_pair(geomname1=FLOOR_GEOM, geomname2=BOX_GEOM)
    if box.ground_friction == "fmu":
        pair.condim = 1  # normal force only; the FMU supplies tangential friction
        pair.friction = [1e-5, 1e-5, 1e-5, 1e-5, 1e-5]
    else:
        pair.condim = 3
        pair.friction = [box.mu_ground, box.mu_ground, 0.0, 0.0, 0.0]
    return spec


def build_scene(*, box: BoxGeometry | None):
    """Compile scene.xml plus a box into an ``mujoco.MjModel``."""
    return build_scene_spec(box=box).compile()
