"""Offscreen MuJoCo picture of a pushing pose against its box."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np


os.environ.setdefault("MUJOCO_GL", "egl")
_IN_PROCESS_GL_BROKEN = False


def render_pose(*, task, solution, path, width: int = 800, height: int = 600,
                azimuth: float = 70.0, elevation: float = -12.0) -> Path:
    """Write a PNG of the robot in ``solution``'s pose against ``task``'s box.

    If MuJoCo was imported earlier in this process with a GL backend that cannot open a
    context (e.g. GLFW without a display), the picture is rendered in a subprocess with EGL.
    """
    global _IN_PROCESS_GL_BROKEN
    if not _IN_PROCESS_GL_BROKEN:
        try:
            return _render(task, solution, path, width, height, azimuth, elevation)
        except Exception as exc:  # noqa: BLE001 - mujoco.FatalError has no stable base class
            if "OpenGL" not in str(exc) and "GL" not in type(exc).__name__:
                raise
            _IN_PROCESS_GL_BROKEN = True
    return _render_subprocess(task, solution, path, width, height, azimuth, elevation)


def _render_subprocess(task, solution, path, width, height, azimuth, elevation) -> Path:
    import json
    import subprocess
    import sys

    payload = json.dumps({"task": {"size_m": list(task.size_m), "mass_kg": task.mass_kg,
                                   "mu_ground": task.mu_ground, "mu_hand": task.mu_hand,
                                   "mu_foot": task.mu_foot, "p_box_W": list(task.p_box_W)},
                          "solution": {"p_base_W": list(map(float, solution.p_base_W)),
                                       "quat_WB_wxyz": list(map(float, solution.quat_WB_wxyz)),
                                       "q": list(map(float, solution.q)),
                                       "p_foot_W": np.asarray(solution.p_foot_W).tolist()},
                          "path": str(path), "size": [width, height, azimuth, elevation]})
    env = dict(os.environ, MUJOCO_GL="egl")
    subprocess.run([sys.executable, "-m", "kinopush.planner.render"], input=payload.encode(),
                   env=env, check=True)
    return Path(path)


def _render(task, solution, path, width, height, azimuth, elevation) -> Path:
    import mujoco

    from kinopush.models import JOINT_NAMES, BoxGeometry, build_scene

    box = BoxGeometry(size_m=tuple(task.size_m), mass_kg=task.mass_kg, mu_ground=task.mu_ground,
                      p_xy_W=(task.p_box_W[0], task.p_box_W[1]), mu_hand=task.mu_hand)
    m = build_scene(box=box)
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    d = mujoco.MjData(m)
    free = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "floating_base")
    a = m.jnt_qposadr[free]
    d.qpos[a:a + 3] = solution.p_base_W
    d.qpos[a + 3:a + 7] = solution.quat_WB_wxyz
    for i, n in enumerate(JOINT_NAMES):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = solution.q[i]
    bj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "box_free")
    b = m.jnt_qposadr[bj]
    d.qpos[b:b + 3] = task.p_box_W
    d.qpos[b + 3:b + 7] = [1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    l, w, h = task.size_m
    x_mid = 0.5 * (float(np.min(solution.p_foot_W[:, 0])) - 0.1 + task.p_box_W[0] + l / 2)
    cam.lookat[:] = [x_mid, 0.0, 0.5 * max(h, 0.6)]
    cam.distance = 1.2 + 1.3 * max(l, w, h, 0.6)
    cam.azimuth, cam.elevation = azimuth, elevation
    renderer = mujoco.Renderer(m, height=height, width=width)
    try:
        renderer.update_scene(d, camera=cam)
        img = renderer.render()
    finally:
        renderer.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_png(path, img)
    return path


def _write_png(path: Path, img: np.ndarray) -> None:
    """Minimal PNG writer (zlib) so no imaging library is needed."""
    import struct
    import zlib

    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].astype(np.uint8).tobytes() for r in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    path.write_bytes(png)


if __name__ == "__main__":  # used by _render_subprocess
    import json
    import sys
    from types import SimpleNamespace

    job = json.loads(sys.stdin.read())
    sol = {k: np.asarray(v) for k, v in job["solution"].items()}
    _render(SimpleNamespace(**job["task"]), SimpleNamespace(**sol), job["path"], *job["size"])
