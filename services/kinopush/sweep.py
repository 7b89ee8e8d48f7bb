"""Seeded sweep of pushing setups over the paper's object ranges: ``kinopush sweep``.

The setups are the pose benchmark's (:func:`kinopush.planner.cli.bench_tasks`: sides 0.3-1 m
drawn independently, mass 1-20 kg, mu_ground 0.2-0.7; the same seed gives the same boxes as
``kinopush bench plan``). Each one is the proposed approach (loco_manip+pose) pushing along +x at
``speed`` from the standard start (box face 0.35 m ahead of the trunk), run in process to
``duration``. Success, read from the recorded trajectory (the issue's criteria):

- box moved >= 2 m along x,
- box |yaw| < 5 deg throughout,
- robot upright: trunk roll/pitch < 10 deg throughout and never fell,
- no joint at its torque limit (the mapper clips its demand to the limit, the plant clips what it
  gets: a tick at the limit is a demand the motor could not meet),
- only the hands touch the box: the contact force between the box and any other robot geom
  (feet, legs, trunk, arms; PlantDiag.f_body_box_max_N) stays below BODY_TOUCH_N.

Runs are independent and deterministic, so ``--jobs`` and the backend only change the wall time.
Backends: ``local`` (default: ``--jobs`` processes on this machine) or ``ray`` (the ``ray`` extra:
a Ray cluster at ``--address``, or a local Ray of ``--jobs`` workers; the cluster's nodes need
kinopush installed). Rows stream in as runs finish: one line each, ``--json`` rewritten after
each, so an interrupted sweep keeps what it ran; ``--plot`` writes the success map over mass x
friction at the end (the ``viz`` extra).
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from kinopush import SHARE_DIR
from kinopush.argtypes import ranged

TEMPLATE = SHARE_DIR / "scenarios" / "push_10kg.toml"
FACE_X = 0.35          # m, box face ahead of the trunk at the start (as the scenario files)
DX_MIN = 2.0           # m
YAW_MAX_DEG = 5.0
RP_MAX_DEG = 10.0
BODY_TOUCH_N = 5.0     # N, a foot / trunk contact with the box above this fails the run ("touch")


@dataclass(frozen=True)
class SweepRow:
    index: int
    size_m: tuple
    mass_kg: float
    mu_ground: float
    plan_ok: bool
    plan_message: str      # the planner's status or why it failed
    plan_com_z_m: float      # the pose's whole-body CoM height
    plan_hand_z_m: float     # the pose's hand contact height (mean of both)
    box_dx_m: float
    box_yaw_max_deg: float
    rp_max_deg: float
    fell: bool
    tau_cmd_max_ratio: float
    tau_applied_max_ratio: float
    body_box_max_n: float = 0.0   # N, max contact force between the box and non-hand robot geoms
    tau_at_limit_ticks: int = 0   # ticks with a joint's applied torque at its motor limit

    @property
    def failed_checks(self) -> list[str]:
        out = []
        if not self.plan_ok:
            out.append("plan")
        if self.fell:
            out.append("fell")
        elif self.rp_max_deg >= RP_MAX_DEG:
            out.append("tilt")
        if self.box_dx_m < DX_MIN:
            out.append("dx")
        if self.box_yaw_max_deg >= YAW_MAX_DEG:
            out.append("yaw")
        if self.tau_at_limit_ticks > 0:
            out.append("torque")
        if self.body_box_max_n >= BODY_TOUCH_N:
            out.append("touch")
        return out

    @property
    def success(self) -> bool:
        return not self.failed_checks


def sweep_scenarios(*, n: int, seed: int, speed: float, duration: float):
    """The ``n`` seeded setups as validated :class:`~kinopush.scenario.Scenario` objects."""
    from kinopush.planner.cli import bench_tasks
    from kinopush.scenario import load_scenario

    base = load_scenario(TEMPLATE)
    out = []
    for i, t in enumerate(bench_tasks(n, seed)):
        l, w, h = (float(v) for v in t.size_m)
        out.append(base.with_overrides(
            run={"name": f"sweep_{seed}_{i:02d}", "duration": duration},
            box={"size": [l, w, h], "mass": float(t.mass_kg), "mu_ground": float(t.mu_ground),
                 "position": [FACE_X + l / 2, 0.0]},
            command={"velocity": [speed, 0.0, 0.0]}))
    return out


def run_setup(index: int, sc) -> SweepRow:
    """Run one setup in process and score it from the recorded trajectory."""
    import numpy as np

    from kinopush.controller.report import outcome
    from kinopush.runner import run_inprocess

    r = run_inprocess(sc)
    o = outcome(sc.run.name, r)
    plan = r.plan
    return SweepRow(index=index, size_m=tuple(round(float(v), 4) for v in sc.box.size),
                    mass_kg=float(sc.box.mass), mu_ground=float(sc.box.mu_ground),
                    plan_ok=bool(plan is not None and plan.ok),
                    plan_message=str(getattr(plan, "message", "no plan")),
                    plan_com_z_m=float(plan.p_com_W[2]) if plan is not None else float("nan"),
                    plan_hand_z_m=float(np.mean(np.asarray(plan.p_hand_W)[[2, 5]])) if plan is not None else float("nan"),
                    box_dx_m=o["box_dx"], box_yaw_max_deg=o["box_yaw"], rp_max_deg=o["rp"],
                    fell=o["fell"], tau_cmd_max_ratio=o["tau"],
                    tau_applied_max_ratio=float(o["tau_app"]), body_box_max_n=float(o.get("body_n", 0.0)),
                    tau_at_limit_ticks=int(o["tau_lim"]))


def _run_one(args):
    return run_setup(*args)


def row_dict(r: SweepRow) -> dict:
    return {**asdict(r), "success": r.success, "failed": r.failed_checks}


#: worker environment: one BLAS thread per run (the runs are the parallelism)
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run_local(jobs, *, workers: int):
    """Yield SweepRows as they finish, on ``workers`` local processes (1: in this process)."""
    if workers == 1:
        yield from map(_run_one, jobs)
        return
    import multiprocessing as mp
    import os
    from concurrent.futures import as_completed

    for k, v in WORKER_ENV.items():
        os.environ.setdefault(k, v)   # inherited by the spawned workers
    # spawn: a clean interpreter per worker (MuJoCo/Pinocchio state is not shared by fork)
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        for f in as_completed([ex.submit(_run_one, j) for j in jobs]):
            yield f.result()


def run_ray(jobs, *, address: str | None, workers: int):
    """Yield SweepRows as they finish, on a Ray cluster (``address``) or a local Ray of ``workers``."""
    try:
        import ray
    except ImportError:
        raise SystemExit("kinopush sweep: --backend ray needs Ray: pip install 'kinopush[ray]'") from None
    env = {"env_vars": dict(WORKER_ENV)}
    if address:
        ray.init(address=address, runtime_env=env, log_to_driver=False)
    else:
        ray.init(num_cpus=workers, include_dashboard=False, runtime_env=env, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_run_one)
        pending = [task.remote(j) for j in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        ray.shutdown()


def format_rows(rows) -> str:
    head = (f"{'#':>3s} {'l x w x h m':>17s} {'kg':>5s} {'mu':>5s} {'plan':>4s} {'CoM/hand z':>10s} {'box dx':>7s} "
            f"{'yaw deg':>7s} {'r/p deg':>7s} {'tau cmd/app':>11s} {'body N':>7s}  result")
    lines = [head, "-" * len(head)]
    for r in rows:
        size = "x".join(f"{v:.2f}" for v in r.size_m)
        res = "ok" if r.success else "FAIL " + ",".join(r.failed_checks)
        lines.append(f"{r.index:3d} {size:>17s} {r.mass_kg:5.1f} {r.mu_ground:5.2f} "
                     f"{'ok' if r.plan_ok else 'no':>4s} {r.plan_com_z_m:5.2f}/{r.plan_hand_z_m:<4.2f} {r.box_dx_m:7.3f} {r.box_yaw_max_deg:7.1f} "
                     f"{r.rp_max_deg:7.1f} {r.tau_cmd_max_ratio:5.2f}/{r.tau_applied_max_ratio:<5.2f} {r.body_box_max_n:7.0f}  {res}")
    return "\n".join(lines)


def summary_lines(rows) -> list[str]:
    """Success counts overall and by box height, mass and friction bins."""
    def rate(sel):
        sel = list(sel)
        return f"{sum(r.success for r in sel)}/{len(sel)}" if sel else "-"
    out = [f"success {rate(rows)}  (box dx >= {DX_MIN} m, |yaw| < {YAW_MAX_DEG} deg, roll/pitch < "
           f"{RP_MAX_DEG} deg, no fall, no joint at its torque limit, no box contact but the hands' >= {BODY_TOUCH_N} N)"]
    bins = [("box height m", lambda r: r.size_m[2], (0.3, 0.5, 0.75, 1.0)),
            ("plan hand z m", lambda r: r.plan_hand_z_m, (0.0, 0.3, 0.4, 1.0)),
            ("mass kg", lambda r: r.mass_kg, (1.0, 7.0, 14.0, 20.0)),
            ("mu_ground", lambda r: r.mu_ground, (0.2, 0.35, 0.5, 0.7))]
    for name, key, edges in bins:
        parts = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            parts.append(f"{lo:g}-{hi:g}: {rate(r for r in rows if lo <= key(r) < hi or (hi == edges[-1] and key(r) == hi))}")
        out.append(f"  by {name:13s} " + "   ".join(parts))
    fails: dict[str, int] = {}
    for r in rows:
        for c in r.failed_checks:
            fails[c] = fails.get(c, 0) + 1
    if fails:
        out.append("  failed checks: " + ", ".join(f"{k} {v}" for k, v in sorted(fails.items())))
    return out


def main_sweep(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush sweep", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=ranged(int, 1, 100_000), default=50,
                    help="number of setups (1-100000; default: the pose benchmark's 50)")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--speed", type=ranged(float, 0.0, 0.5, lo_open=True), default=0.3, help="push speed, m/s, (0, 0.5]")
    ap.add_argument("--duration", type=ranged(float, 0.0, 60.0, lo_open=True), default=13.0, help="sim time per setup, s, (0, 60]")
    ap.add_argument("--jobs", type=ranged(int, 1, 64), default=2,
                    help="parallel runs (1-64): local processes, or the workers of a local Ray")
    ap.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="local processes (default) or Ray (the ray extra)")
    ap.add_argument("--address", default=None,
                    help="--backend ray: the Ray cluster's address (e.g. ray://HEAD:10001 or auto); default: a local Ray")
    ap.add_argument("--controller-latency", type=float, default=None, metavar="S",
                    help="override controller.latency of every setup, s (the MPC's modelled compute time)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this file (rewritten as rows arrive)")
    ap.add_argument("--plot", type=Path, default=None, help="write the success map over mass x friction (PNG)")
    a = ap.parse_args(argv)
    if a.address and a.backend != "ray":
        ap.error("--address needs --backend ray")
    from kinopush.scenario import latency_option

    scs = [latency_option(sc, a.controller_latency, prog="kinopush sweep")
           for sc in sweep_scenarios(n=a.n, seed=a.seed, speed=a.speed, duration=a.duration)]
    print(f"push sweep: {a.n} setups (seed {a.seed}; sides 0.3-1 m, mass 1-20 kg, mu_g 0.2-0.7), "
          f"loco_manip+pose, {a.speed} m/s, {a.duration} s each"
          + (f", controller latency {a.controller_latency * 1e3:g} ms" if a.controller_latency else ""), flush=True)
    jobs = list(enumerate(scs))
    stream = run_ray(jobs, address=a.address, workers=a.jobs) if a.backend == "ray" else run_local(jobs, workers=a.jobs)
    rows: list[SweepRow] = []
    for r in stream:
        rows.append(r)
        print(f"[{len(rows)}/{a.n}] " + format_rows([r]).splitlines()[-1].strip(), flush=True)
        if a.json is not None:
            _write_json(a.json, rows)
    rows.sort(key=lambda r: r.index)
    print(format_rows(rows))
    for line in summary_lines(rows):
        print(line)
    if a.json is not None:
        _write_json(a.json, rows)
    if a.plot is not None:
        from kinopush.viz.plots import fig_sweep_map

        fig_sweep_map([row_dict(r) for r in rows], title=f"push sweep seed {a.seed}").savefig(a.plot, dpi=110)
        print(f"success map: {a.plot}")
    return 0


def _write_json(path: Path, rows) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps([row_dict(r) for r in sorted(rows, key=lambda r: r.index)], indent=1))
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main_sweep())
