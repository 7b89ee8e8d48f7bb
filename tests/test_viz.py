"""Seeing a run: the paper's plots, the replay video, the 3D view in a real browser (live and
replayed), and the MPC preview they draw. Outcomes are read from recordings made here."""
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinopush.launcher import free_port
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SC = ROOT / "scenarios"
APPROACHES = ("push_10kg", "push_10kg_loco_manip", "push_10kg_locomotion_pose", "push_10kg_locomotion")


@pytest.fixture(scope="module")
def push_dir(tmp_path_factory):
    """push_10kg, the main job, recorded in process (full 13 s)."""
    d = tmp_path_factory.mktemp("viz") / "push_10kg"
    run_inprocess(load_scenario(SC / "push_10kg.toml"), run_dir=d, keep=False)
    return d


@pytest.fixture(scope="module")
def approach_dirs(tmp_path_factory, push_dir):
    """The 4-approach comparison: push_10kg and the three baselines (5 s: the push starts at ~2.5 s)."""
    out = [push_dir]
    base = tmp_path_factory.mktemp("approaches")
    for name in APPROACHES[1:]:
        sc = load_scenario(SC / f"{name}.toml").with_overrides(run={"duration": 5.0})
        run_inprocess(sc, run_dir=base / name, keep=False)
        out.append(base / name)
    return out


def _check_axes(fig):
    """Every axes with data has labelled axes and finite, non-constant data."""
    n = 0
    for ax in fig.axes:
        if ax.images:               # snapshot strip: pictures, not curves
            for im in ax.images:
                a = np.asarray(im.get_array(), float)
                assert a.std() > 5, "a blank snapshot"
            assert ax.get_xlabel().startswith("t =")
            n += 1
            continue
        if not ax.lines and not ax.collections:
            continue            # colorbar
        assert ax.get_xlabel() and ax.get_ylabel(), f"unlabelled axes in {fig._suptitle.get_text()!r}"
        ys = [np.asarray(ln.get_ydata(), float) for ln in ax.lines]
        assert ys or ax.collections
        for y in ys:
            assert y.size > 1 and np.isfinite(y).all()
        n += 1
    assert n >= 1


def test_plots_push_10kg_and_comparison(push_dir, approach_dirs, tmp_path):
    from kinopush.viz import plots
    from kinopush.viz.rundata import load_run

    runs = [load_run(d) for d in approach_dirs]
    main = runs[0]
    assert main.previews and len(main.previews) == len(main.wrenches)
    for kind, fn in plots.FIGURES.items():
        fig = fn(main)
        _check_axes(fig)
        if kind == "box":    # the data is the run's: the box moved ~2 m along x, the reference too
            disp, ref = fig.axes[0].lines[0], fig.axes[0].lines[2]
            assert np.asarray(disp.get_ydata())[-1] > 1.9
            assert abs(np.asarray(ref.get_ydata())[-1] - np.asarray(disp.get_ydata())[-1]) < 0.1
    cmp = plots.fig_compare(runs)
    _check_axes(cmp)
    assert len(cmp.axes[0].lines) == 4
    # the comparison's outcome: the proposed approach moves the box furthest
    final = [np.asarray(ln.get_xdata()) for ln in cmp.axes[0].lines]
    at5 = [np.interp(5.0, x, np.asarray(ln.get_ydata())) for x, ln in zip(final, cmp.axes[0].lines)]
    assert at5[0] == max(at5) and at5[0] > 0.3
    sweep = tmp_path / "sweep.json"
    sweep.write_text('[{"mass_kg": 5, "mu_ground": 0.3, "size_m": [0.5, 0.5, 0.5], "success": true, "failed": []},'
                     ' {"mass_kg": 18, "mu_ground": 0.65, "size_m": [0.4, 0.6, 0.8], "success": false, "failed": ["tilt"]}]')
    from kinopush.cli import main as cli

    assert cli(["plot", str(push_dir), str(approach_dirs[1]), str(sweep), "--out", str(tmp_path / "png"),
                "--only", "box"]) == 0
    pngs = sorted(p.name for p in (tmp_path / "png").glob("*.png"))
    assert "compare.png" in pngs and "sweep_map.png" in pngs and "push_10kg_box.png" in pngs
    assert all((tmp_path / "png" / p).stat().st_size > 10_000 for p in pngs)


def test_plot_rejects_a_directory_that_is_not_a_run(tmp_path, capsys):
    from kinopush.cli import main as cli

    assert cli(["plot", str(tmp_path)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_preview_is_the_mpc_plan(push_dir):
    """ControllerPreview: the MPC's predicted CoM starts at the measured CoM's neighbourhood and
    its footholds are where the feet then land."""
    from kinopush.viz.rundata import load_run

    run = load_run(push_dir)
    pv = run.previews
    assert [p.tick for p in pv] == [w.tick for w in run.wrenches]
    n = load_scenario(SC / "push_10kg.toml").controller.horizon
    solved = [p for p, w in zip(pv, run.wrenches) if w.qp_status == 0]
    assert len(solved) > 0.9 * len(pv)
    for p in solved:
        assert np.asarray(p.p_com_W).size == 3 * n and np.asarray(p.p_foot_W).size == 6 * n
    assert {p.phase for p in pv} == {"approach", "contact", "lean", "push"}
    # stage-1 prediction vs the state 0.04 s later: the model's one-step error is small
    ticks = np.array([s.tick for s in run.states])
    errs = []
    for p in solved[10:]:
        k = p.tick + int(round(p.dt / run.dt))
        i = int(np.searchsorted(ticks, k))
        if i < len(ticks) and ticks[i] == k:
            errs.append(np.linalg.norm(np.asarray(p.p_box_W)[:3] - np.asarray(run.states[i].p_WO)))
    assert np.median(errs) < 0.01


def test_preview_reads_point_and_line_feet():
    """The preview is a read-only accessor that follows the MPC's foot model: point feet
    (StageData.r_f) or line feet with a toe and a heel point each (r_p: the issue-11 MPC), whose
    midpoint it publishes; a push state 'none' goes out empty. Both from the same solve."""
    from types import SimpleNamespace

    from kinopush.controller.preview import preview_message
    from kinopush.runner import make_cores

    sc = load_scenario(SC / "push_10kg.toml").with_overrides(run={"duration": 1.5})
    cores = make_cores(sc)
    res = run_inprocess(sc, cores=cores, keep=False)
    ctrl = cores[1]
    assert res.error is None and ctrl.last_sd is not None
    wrench = SimpleNamespace(tick=res.ticks, qp_status=0)
    line = preview_message(ctrl, wrench)
    sd = ctrl.last_sd
    e = np.array([1.0, 0.0, 0.0])
    # point feet 0.02 m ahead of the line feet's midpoints (toe 0.10 m ahead, heel 0.06 m behind)
    r_f = np.asarray(sd.r_p).mean(axis=2) + 0.02 * e
    point_sd = SimpleNamespace(x_ref=sd.x_ref, stance=sd.stance, r_f=r_f)
    point_core = SimpleNamespace(mpc=ctrl.mpc, last_sd=point_sd, prev_U=ctrl.prev_U,
                                 push_state="none", has_box=True)
    point = preview_message(point_core, wrench)
    n = sc.controller.horizon
    assert np.asarray(line.p_com_W).size == 3 * n
    np.testing.assert_array_equal(line.p_com_W, point.p_com_W)
    np.testing.assert_array_equal(line.stance, point.stance)
    shift = np.asarray(point.p_foot_W).reshape(n, 2, 3) - np.asarray(line.p_foot_W).reshape(n, 2, 3)
    np.testing.assert_allclose(shift, np.broadcast_to(0.02 * e, (n, 2, 3)), atol=1e-12)
    assert line.phase == ctrl.push_state and point.phase == ""
    wire = line.TYPE.decode(line.encode())
    np.testing.assert_array_equal(wire.p_foot_W, line.p_foot_W)


def test_replay_video_frames(push_dir, tmp_path):
    """A video of push_10kg: its frame count is duration x fps, its frames differ."""
    import imageio.v3 as iio

    from kinopush.cli import main as cli

    out = tmp_path / "push.mp4"
    assert cli(["replay", str(push_dir), "--mp4", str(out), "--fps", "5", "--size", "160", "128"]) == 0
    frames = np.stack(list(iio.imiter(out)))
    assert frames.shape[0] == 13 * 5
    assert frames.shape[1:3] == (128, 160)
    diffs = np.abs(np.diff(frames[::5].astype(int), axis=0)).mean(axis=(1, 2, 3))
    assert (diffs > 0.5).all()     # the robot walks, the box moves, the clock runs: no repeats
    gif = tmp_path / "push.gif"
    assert cli(["replay", str(push_dir), "--gif", str(gif), "--fps", "2", "--size", "120", "90"]) == 0
    assert len(list(iio.imiter(gif))) == 26


# -- the 3D view in a browser -----------------------------------------------------------------

def _hsv(img, box):
    a = np.asarray(img.crop(box), float) / 255.0
    mx, mn = a.max(axis=2), a.min(axis=2)
    s = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    h = np.where(mx == mn, 0, np.where(mx == r, (60 * (g - b) / np.maximum(mx - mn, 1e-9)) % 360, 0))
    return h, s, mx, (r >= g) & (g >= b)


def robot_and_box_pixels(img) -> tuple[int, int]:
    """Pixels of the robot's orange links (MJCF rgba 0.85 0.45 0.1) and of the brown box (0.55 0.4
    0.25) in the 3D view (the left 3/5 of the page): hue 15-40 deg, told apart by saturation."""
    w, h = img.size
    hue, sat, val, order = _hsv(img, (0, 60, int(0.58 * w), h - 50))
    warm = order & (hue > 15) & (hue < 40) & (val > 0.2)
    return int((warm & (sat > 0.78)).sum()), int((warm & (sat > 0.42) & (sat < 0.68)).sum())


def _entity_paths(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {ch.entity_path.lstrip("/") for ch in RrdReader(rrd).stream()}


def _read_until(proc, pattern: str, lines: list) -> str:
    for line in proc.stdout:
        lines.append(line)
        if re.search(pattern, line):
            return line
    raise AssertionError(f"process ended before {pattern!r}:\n{''.join(lines[-30:])}")


def _viewer(args, env):
    return subprocess.Popen([sys.executable, "-m", "kinopush.cli", "view", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _check_view(browser, url: str, viewer, out: Path) -> None:
    """The page at ``url`` shows the robot and the box; after the viewer stops, its --save file
    (``out``.rrd) holds the expected entity paths."""
    from kinopush.viz.view import ENTITIES

    img = browser.screenshot_until(url, lambda im: min(robot_and_box_pixels(im)) > 400)
    img.save(out.with_suffix(".png"))
    robot, box = robot_and_box_pixels(img)
    assert robot > 400 and box > 400, (robot, box, out.with_suffix(".png"))
    _stop(viewer)
    assert set(ENTITIES) <= _entity_paths(out.with_suffix(".rrd"))


@pytest.mark.slow
def test_view_in_browser_live_and_replay(tmp_path):
    """The Rerun view in headless Chromium shows the robot and the box, live during a
    multi-process run (the viewer subscribes to the keys) and replaying a recording; the
    expected entity paths are logged (read back from --save)."""
    from browser import Browser, chromium_path

    exe = chromium_path()
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium; .ci/run installs it)")
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
    browser = Browser(exe)
    procs = []
    try:
        # live: the viewer first (it waits for the router), then the run
        ep = f"tcp/127.0.0.1:{free_port()}"
        web, grpc = free_port(), free_port()
        live = _viewer(["--run", "vizlive", "--connect", ep, "--web-port", str(web), "--grpc-port", str(grpc),
                        "--save", str(tmp_path / "live.rrd")], env)
        procs.append(live)
        lines: list = []
        url = _read_until(live, r"^viewer: ", lines).split("viewer: ", 1)[1].strip()
        run = subprocess.Popen([sys.executable, "-m", "kinopush.cli", "run", str(SC / "push_10kg.toml"), "--run",
                                "vizlive", "--listen", ep, "--duration", "5", "--quiet", "--out", str(tmp_path / "runs")],
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _read_until(live, r"first state", lines)
        # while the run goes (it lasts ~10-20 s here): the page shows what came over the keys so far
        img = browser.screenshot_until(url, lambda im: min(robot_and_box_pixels(im)) > 400)
        img.save(tmp_path / "live_during.png")
        during = run.poll() is None
        assert min(robot_and_box_pixels(img)) > 400, tmp_path / "live_during.png"
        assert run.wait(timeout=600) == 0, run.stderr.read()
        _read_until(live, r"^done", lines)
        print(f"live screenshot taken {'during' if during else 'after'} the run")
        _check_view(browser, url, live, tmp_path / "live")

        # replay of a recording (the live run's), the same way
        web, grpc = free_port(), free_port()
        rep = _viewer([str(tmp_path / "runs" / "vizlive"), "--web-port", str(web), "--grpc-port", str(grpc),
                       "--save", str(tmp_path / "replay.rrd")], env)
        procs.append(rep)
        lines = []
        url = _read_until(rep, r"^viewer: ", lines).split("viewer: ", 1)[1].strip()
        _read_until(rep, r"^ready", lines)
        _check_view(browser, url, rep, tmp_path / "replay")
    finally:
        for p in procs:
            _stop(p)
        browser.close()
