"""The paper's figures from recordings: ``kinopush plot RUN_DIR [RUN_DIR ...]``.

Per run: box displacement and velocity against the MPC's reference (``box``), trunk height,
roll and pitch (``trunk``), hand and foot forces, MPC against plant contact (``forces``),
torque / limit per joint group (``torque``), box yaw against its reference (``yaw``: the turn
figure), a snapshot strip (``snapshots``, MuJoCo offscreen). Several runs: their overlays in one
figure (``compare``: the 4-approach comparison). A sweep's JSON (``kinopush sweep --json``): the
success map over mass x friction (``sweep_map``).

References come from the recorded ControllerPreview (the MPC's stage-1 reference); recordings
without it fall back to MpcWrench.v_des_W. Every figure function returns a matplotlib Figure
(tests read its axes); :func:`write_plots` saves PNGs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from kinopush.models import TAU_MAX
from kinopush.viz.rundata import RunData, RunDataError, load_run

#: joint groups of the 16 joints (wire order): indices and labels
JOINT_GROUPS = (("left leg", slice(0, 5)), ("right leg", slice(5, 10)), ("left arm", slice(10, 13)),
                ("right arm", slice(13, 16)))
RUN_FIGURES = ("box", "trunk", "forces", "torque", "yaw", "snapshots")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(nrows: int, ncols: int = 1, *, title: str, size=(8.0, 6.0)):
    plt = _plt()
    fig, axes = plt.subplots(nrows, ncols, figsize=size, squeeze=False, sharex=True)
    fig.suptitle(title)
    return fig, axes


def _finish(fig, axes, *, xlabel: str = "t, s"):
    for ax in axes.flat:
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def _preview_refs(run: RunData):
    """(t of stage 1, box position ref (n, 3), box velocity ref (n, 3), box yaw ref (n,)) or None."""
    if not run.previews:
        return None
    pv = run.previews
    t = run.times(pv) + np.array([p.dt for p in pv])
    pos = np.array([np.asarray(p.p_box_ref_W)[:3] for p in pv])
    return t, pos, run.stack(pv, "v_box_ref_W"), np.array([p.yaw_box_ref for p in pv])


def fig_box(run: RunData):
    """Box displacement and velocity (W) against the MPC's reference."""
    a = run.traj
    t, p0 = a["t"], a["p_WO"][0]
    fig, ax = _figure(2, title=f"{run.label}: box motion")
    ref = _preview_refs(run)
    for j, c in ((0, "x"), (1, "y")):
        ax[0, 0].plot(t, a["p_WO"][:, j] - p0[j], label=f"box {c}")
        ax[1, 0].plot(t, a["v_WO_W"][:, j], label=f"box v_{c}", lw=0.8)
    if ref is not None:
        tr, pos, vel, _ = ref
        # the reference exists once the push starts (before, the MPC holds the measured box)
        ax[0, 0].step(tr, pos[:, 0] - p0[0], "--", where="post", label="reference x (MPC)")
        ax[1, 0].step(tr, vel[:, 0], "--", where="post", label="reference v_x (MPC)")
    elif run.wrenches:
        ax[1, 0].step(run.times(run.wrenches), run.stack(run.wrenches, "v_des_W")[:, 0], "--",
                      where="post", label="desired v_x (MpcWrench)")
    ax[0, 0].set_ylabel("displacement, m")
    ax[1, 0].set_ylabel("velocity, m/s")
    return _finish(fig, ax)


def fig_trunk(run: RunData):
    a = run.traj
    fig, ax = _figure(3, title=f"{run.label}: trunk")
    ax[0, 0].plot(a["t"], a["p_WB"][:, 2], label="trunk height")
    ax[0, 0].set_ylabel("height, m")
    ax[1, 0].plot(a["t"], np.degrees(a["rpy_WB"][:, 0]), label="roll")
    ax[1, 0].set_ylabel("roll, deg")
    ax[2, 0].plot(a["t"], np.degrees(a["rpy_WB"][:, 1]), label="pitch")
    ax[2, 0].set_ylabel("pitch, deg")
    return _finish(fig, ax)


def fig_forces(run: RunData):
    """Hand forces (by the hand on the box) and foot forces (ground on the robot): the MPC's
    command (MpcWrench, held over its period) against the plant's contact forces (PlantDiag)."""
    fig, ax = _figure(2, 2, title=f"{run.label}: contact forces, MPC vs plant", size=(10.0, 6.5))
    tw = run.times(run.wrenches) if run.wrenches else None
    td = run.times(run.diags) if run.diags else None
    panels = (("hand", "F_hand_W", "f_hand_box_W", ((0, "x"), (2, "z"))),
              ("foot", "F_foot_W", "f_foot_W", ((2, "z"), (0, "x"))))
    for r, (what, fw, fd, comps) in enumerate(panels):
        for c, side in enumerate(("left", "right")):
            a = ax[r, c]
            for (j, name), (light, dark) in zip(comps, (("tab:cyan", "tab:blue"), ("gold", "tab:red"))):
                if td is not None:
                    a.plot(td, run.stack(run.diags, fd)[:, 3 * c + j], lw=0.6, color=light,
                           label=f"plant F_{name}")
                if tw is not None:
                    a.step(tw, run.stack(run.wrenches, fw)[:, 3 * c + j], "--", where="post", lw=1.1,
                           color=dark, label=f"MPC F_{name}")
            a.set_ylabel(f"{side} {what} force, N")
    return _finish(fig, ax)


def fig_torque(run: RunData):
    """Applied |tau| / limit, max over each joint group's joints, and the plant's commanded ratio."""
    a = run.traj
    fig, ax = _figure(1, title=f"{run.label}: torque / motor limit", size=(8.0, 4.0))
    r = np.abs(a["tau"]) / TAU_MAX
    for name, sl in JOINT_GROUPS:
        ax[0, 0].plot(a["t"], r[:, sl].max(axis=1), lw=0.7, label=name)
    if run.diags:
        ax[0, 0].plot(run.times(run.diags), [d.tau_cmd_max_ratio for d in run.diags], "k:", lw=0.7,
                      label="commanded, all joints (before the clip)")
    ax[0, 0].axhline(1.0, color="r", lw=1.0, label="limit")
    ax[0, 0].set_ylabel("|tau| / tau_max")
    return _finish(fig, ax)


def fig_yaw(run: RunData):
    """Box yaw against its reference (and the trunk yaw): the turn figure."""
    a = run.traj
    fig, ax = _figure(1, title=f"{run.label}: yaw", size=(8.0, 4.0))
    ax[0, 0].plot(a["t"], np.degrees(a["yaw_WO"]), label="box yaw")
    ax[0, 0].plot(a["t"], np.degrees(np.unwrap(a["rpy_WB"][:, 2])), lw=0.7, label="trunk yaw")
    ref = _preview_refs(run)
    if ref is not None:
        ax[0, 0].step(ref[0], np.degrees(np.unwrap(ref[3])), "--", where="post", label="box yaw reference (MPC)")
    if run.wrenches:
        ax[0, 0].step(run.times(run.wrenches), np.degrees(np.unwrap([w.yaw_des for w in run.wrenches])), ":",
                      where="post", label="commanded heading")
    ax[0, 0].set_ylabel("yaw, deg")
    return _finish(fig, ax)


def snapshot_frames(run: RunData, *, n: int = 6, width: int = 480, height: int = 400):
    """``n`` MuJoCo renders at evenly spaced times (camera on the robot), with force arrows."""
    from kinopush.viz.scene import Scene, force_arrows, latest_at
    from kinopush.viz.video import FollowCamera

    scene = Scene.of_scenario(run.scenario)
    cam = FollowCamera(run)
    dticks = np.array([d.tick for d in run.diags]) if run.diags else None
    wticks = np.array([w.tick for w in run.wrenches]) if run.wrenches else None
    out = []
    r = scene.renderer(width=width, height=height)
    try:
        for i in np.linspace(0, len(run.states) - 1, n).round().astype(int):
            st = run.states[i]
            scene.set_state(st)
            arrows = force_arrows(scene, diag=latest_at(run.diags, dticks, st.tick) if dticks is not None else None,
                                  wrench=latest_at(run.wrenches, wticks, st.tick) if wticks is not None else None)
            cam.reset()
            look, az = cam(st)
            out.append((float(st.t), scene.render(r, lookat=look, arrows=arrows, azimuth=az)))
    finally:
        r.close()
    return out


def fig_snapshots(run: RunData, *, n: int = 6):
    plt = _plt()
    frames = snapshot_frames(run, n=n)
    fig, axes = plt.subplots(1, n, figsize=(2.4 * n, 2.6), squeeze=False)
    fig.suptitle(f"{run.label}: snapshots (red: measured contact force, blue: MPC command)", fontsize=9)
    for ax, (t, img) in zip(axes[0], frames):
        ax.imshow(img)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"t = {t:.1f} s")
    fig.tight_layout()
    return fig


def fig_compare(runs: list[RunData]):
    """Overlay of several runs (the 4-approach comparison): box x, box velocity, box yaw, trunk pitch."""
    fig, ax = _figure(2, 2, title="comparison: " + ", ".join(r.name for r in runs), size=(11.0, 7.0))
    for run in runs:
        a = run.traj
        t = a["t"]
        ax[0, 0].plot(t, a["p_WO"][:, 0] - a["p_WO"][0, 0], label=run.label)
        ax[0, 1].plot(t, a["v_WO_W"][:, 0], lw=0.7, label=run.label)
        ax[1, 0].plot(t, np.degrees(a["yaw_WO"] - a["yaw_WO"][0]), label=run.label)
        ax[1, 1].plot(t, np.degrees(a["rpy_WB"][:, 1]), lw=0.7, label=run.label)
    ax[0, 0].set_ylabel("box displacement x, m")
    ax[0, 1].set_ylabel("box velocity x, m/s")
    ax[1, 0].set_ylabel("box yaw, deg")
    ax[1, 1].set_ylabel("trunk pitch, deg")
    return _finish(fig, ax)


def fig_sweep_map(rows: list[dict], *, title: str = "sweep"):
    """Success over mass x ground friction: every setup (marker: success / failure, size: box
    height) and the success rate per bin."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.5), squeeze=False)
    fig.suptitle(f"{title}: {sum(r['success'] for r in rows)}/{len(rows)} pass")
    ax = axes[0, 0]
    m = np.array([r["mass_kg"] for r in rows])
    mu = np.array([r["mu_ground"] for r in rows])
    ok = np.array([bool(r["success"]) for r in rows])
    h = np.array([r["size_m"][2] for r in rows])
    ax.scatter(m[ok], mu[ok], s=20 + 60 * h[ok], c="tab:green", marker="o", label="pass")
    ax.scatter(m[~ok], mu[~ok], s=20 + 60 * h[~ok], c="tab:red", marker="x", label="fail")
    for r in rows:
        if not r["success"]:
            ax.annotate(",".join(r.get("failed", [])), (r["mass_kg"], r["mu_ground"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("box mass, kg")
    ax.set_ylabel("ground friction mu_g")
    ax.set_title("setups (marker size: box height)", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    me = np.linspace(min(m.min(), 1.0), max(m.max(), 20.0), 5)
    ue = np.linspace(min(mu.min(), 0.2), max(mu.max(), 0.7), 5)
    rate = np.full((4, 4), np.nan)
    for i in range(4):
        for j in range(4):
            sel = (m >= me[i]) & ((m < me[i + 1]) | (i == 3)) & (mu >= ue[j]) & ((mu < ue[j + 1]) | (j == 3))
            if sel.any():
                rate[j, i] = ok[sel].mean()
                ax.text((me[i] + me[i + 1]) / 2, (ue[j] + ue[j + 1]) / 2, f"{ok[sel].sum()}/{sel.sum()}",
                        ha="center", va="center", fontsize=8)
    im = ax.pcolormesh(me, ue, rate, cmap="RdYlGn", vmin=0, vmax=1)
    fig.colorbar(im, ax=ax, label="success rate")
    ax.set_xlabel("box mass, kg")
    ax.set_ylabel("ground friction mu_g")
    ax.set_title("success rate per bin", fontsize=9)
    fig.tight_layout()
    return fig


FIGURES = {"box": fig_box, "trunk": fig_trunk, "forces": fig_forces, "torque": fig_torque,
           "yaw": fig_yaw, "snapshots": fig_snapshots}


def write_plots(*, runs: list[RunData], sweeps: list[Path] = (), out: Path,
                which=RUN_FIGURES) -> list[Path]:
    """Save the figures as PNGs in ``out``; returns the paths written."""
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name):
        p = out / f"{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    for run in runs:
        for kind in which:
            save(FIGURES[kind](run), f"{run.name}_{kind}")
    if len(runs) > 1:
        save(fig_compare(runs), "compare")
    for s in sweeps:
        save(fig_sweep_map(json.loads(Path(s).read_text()), title=Path(s).stem), f"{Path(s).stem}_map")
    return written


def main_plot(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush plot", description=__doc__.splitlines()[0])
    ap.add_argument("inputs", nargs="+", type=Path,
                    help="run directories (from kinopush run/report) and/or sweep JSON files (kinopush sweep --json)")
    ap.add_argument("--out", type=Path, default=Path("plots"), help="output directory (default: plots/)")
    ap.add_argument("--only", nargs="+", choices=RUN_FIGURES, default=list(RUN_FIGURES),
                    help="per-run figures to write (default: all)")
    a = ap.parse_args(argv)
    runs, sweeps = [], []
    try:
        for p in a.inputs:
            if p.suffix == ".json" and p.is_file():
                sweeps.append(p)
            else:
                runs.append(load_run(p))
    except RunDataError as exc:
        print(f"kinopush plot: {exc}", file=sys.stderr)
        return 2
    for p in write_plots(runs=runs, sweeps=sweeps, out=a.out, which=a.only):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main_plot())
