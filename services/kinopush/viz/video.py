"""Video of a recorded run: ``kinopush replay RUN_DIR --mp4 out.mp4`` (or ``--gif out.gif``).

MuJoCo renders the recorded states offscreen (``MUJOCO_GL=egl``, no display) with the plant's own
scene; the camera follows the robot (the point between the trunk and the box, low-pass filtered,
turning with the commanded heading); arrows show the measured contact forces (red, PlantDiag) and
the MPC's commanded forces (blue, MpcWrench) at the hands and feet. Frame ``i`` shows sim time
``i / fps`` (at ``--speed 1``), so a run of duration T gives ``round(T * fps / speed)`` frames and
a video that lasts T / speed. MP4 through imageio-ffmpeg (H.264), GIF through Pillow (palette per frame).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from kinopush.viz.rundata import RunData, RunDataError, load_run

#: s, time constant of the camera's low-pass filter (the trunk sways with every step)
CAMERA_TAU = 0.6


def frame_ticks(run: RunData, *, fps: float, speed: float = 1.0) -> np.ndarray:
    """Index into ``run.states`` of each frame: sim time i * speed / fps, i = 0 .. n - 1 with
    n = round(duration * fps / speed)."""
    t_end = float(run.states[-1].t)
    n = max(1, int(round(t_end * fps / speed)))
    ticks = np.array([s.tick for s in run.states])
    want = np.round(np.arange(n) * speed / fps / run.dt).astype(int)
    idx = np.clip(np.searchsorted(ticks, want), 0, len(ticks) - 1)
    return idx


class FollowCamera:
    """Look-at point and azimuth that follow the robot, low-pass filtered over sim time."""

    def __init__(self, run: RunData, *, azimuth: float = 60.0):
        self.run, self.az0 = run, azimuth
        self._p = None
        self._t = None
        self._wt = np.array([w.tick for w in run.wrenches]) if run.wrenches else None

    def reset(self) -> None:
        """Forget the filter state (the next call looks straight at the robot)."""
        self._p = None

    def __call__(self, state):
        from kinopush.viz.scene import latest_at

        p = np.array(state.p_WB, float)
        if self.run.scenario.box.enabled:
            p = 0.6 * p + 0.4 * np.array(state.p_WO, float)
        p[2] = 0.35
        t = float(state.t)
        if self._p is None:
            self._p = p
        else:
            a = 1.0 - math.exp(-max(t - self._t, 0.0) / CAMERA_TAU)
            self._p = self._p + a * (p - self._p)
        self._t = t
        w = latest_at(self.run.wrenches, self._wt, state.tick) if self._wt is not None else None
        yaw = float(w.yaw_des) if w is not None else 0.0
        return self._p.copy(), self.az0 + math.degrees(yaw)


def render_frames(run: RunData, *, fps: float, speed: float = 1.0, width: int = 640, height: int = 480,
                  label: bool = True, quality: str = "fast"):
    """Yield the RGB frames (H, W, 3 uint8) of the replay."""
    from kinopush.viz.scene import Scene, force_arrows, latest_at

    scene = Scene.of_scenario(run.scenario)
    cam = FollowCamera(run)
    dt = np.array([d.tick for d in run.diags]) if run.diags else None
    wt = np.array([w.tick for w in run.wrenches]) if run.wrenches else None
    x0 = float(run.states[0].p_WO[0])
    r = scene.renderer(width=width, height=height, quality=quality)
    try:
        for i in frame_ticks(run, fps=fps, speed=speed):
            st = run.states[i]
            scene.set_state(st)
            arrows = force_arrows(scene, diag=latest_at(run.diags, dt, st.tick) if dt is not None else None,
                                  wrench=latest_at(run.wrenches, wt, st.tick) if wt is not None else None)
            look, az = cam(st)
            img = scene.render(r, lookat=look, arrows=arrows, azimuth=az)
            if label:
                img = _label(img, f"{run.name}  t = {st.t:5.2f} s   box dx {st.p_WO[0] - x0:+.2f} m"
                                  f"   trunk z {st.p_WB[2]:.3f} m")
            yield img
    finally:
        r.close()


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    d.rectangle([0, 0, im.width, 18], fill=(0, 0, 0))
    d.text((6, 3), text, fill=(255, 255, 255))
    return np.asarray(im)


def write_mp4(frames, path: Path, *, fps: float) -> int:
    import imageio.v2 as imageio

    n = 0
    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=8,
                            ffmpeg_log_level="error") as w:
        for f in frames:
            w.append_data(f)
            n += 1
    return n


def write_gif(frames, path: Path, *, fps: float, colors: int = 96) -> int:
    from PIL import Image

    ims = [Image.fromarray(f).quantize(colors=colors, method=Image.Quantize.MEDIANCUT) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000 / fps)), loop=0,
                optimize=True)
    return len(ims)


def main_replay(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush replay", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--mp4", type=Path, help="write an H.264 MP4 here")
    ap.add_argument("--gif", type=Path, help="write an animated GIF here")
    ap.add_argument("--fps", type=float, default=None, help="frames per second (default 30 for MP4, 10 for GIF)")
    ap.add_argument("--speed", type=float, default=1.0, help="sim seconds per video second (default 1)")
    ap.add_argument("--size", type=int, nargs=2, default=None, metavar=("W", "H"),
                    help="frame size in pixels (default 640 480 for MP4, 400 300 for GIF)")
    ap.add_argument("--quality", choices=("fast", "high"), default="fast",
                    help="fast (default): no shadows, reflections or anti-aliasing; high: MuJoCo's "
                         "full scene (~5x slower without a GPU)")
    a = ap.parse_args(argv)
    if a.mp4 is None and a.gif is None:
        ap.error("give --mp4 PATH and/or --gif PATH")
    for name, v, lo, hi in (("--fps", a.fps, 1, 120), ("--speed", a.speed, 0.05, 20)):
        if v is not None and not (lo <= v <= hi):
            ap.error(f"{name} {v}: allowed in [{lo}, {hi}]")
    try:
        run = load_run(a.run_dir)
    except RunDataError as exc:
        print(f"kinopush replay: {exc}", file=sys.stderr)
        return 2
    for path, write, fps0, size0 in ((a.mp4, write_mp4, 30.0, (640, 480)), (a.gif, write_gif, 10.0, (400, 300))):
        if path is None:
            continue
        fps = a.fps or fps0
        w, h = a.size or size0
        n = write(render_frames(run, fps=fps, speed=a.speed, width=w, height=h, quality=a.quality),
                  path, fps=fps)
        print(f"{path}: {n} frames at {fps:g} fps ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main_replay())
