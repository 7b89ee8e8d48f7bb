"""Robustness grids of the controller (in-process runs): ``kinopush robustness GRID``.

Grids (each row one deterministic in-process run, scored from its recorded trajectory):

- ``disturbance``: the 10 kg push of ``push_disturbance.toml`` (0.5 m cube, mu_g 0.5, 0.2 m/s),
  18 s, with a force on the box of 80, 120 or 150 N for 0.3 s toward +y or -y, starting at 3, 6
  or 9 s (18 runs; ``--forces`` / ``--starts`` for other values). Pass: no fall, both hands back on the face and pushing for >= 1 s within
  6 s of the force's end, box >= 1.5 m ahead (x) of its start.
- ``turn``: final box yaw +45, -45, +90, -90 deg with three 0.5 m cubes (6 kg mu_g 0.3, 10 kg
  0.4, 14 kg 0.5), the yaw ramp from 4 s at ``--rate`` deg/s, then 5 s held (12 runs). Pass: no
  fall, final box yaw within 10 deg of the command.
- ``neighbours``: the paper's 5 kg box (0.3 m cube, mu_g 0.7, push_5kg.toml) and its 12
  neighbours: 4 / 4.5 / 5.5 / 6 kg, mu_g 0.6 / 0.65 / 0.75, the box 2 cm to either side, 2 cm
  nearer or farther, a 0.32 m cube. Pass: the sweep's criteria (box dx >= 2 m, |yaw| < 5 deg,
  roll/pitch < 10 deg, only the hands touch the box, no torque at its limit).
- ``walk``: walking in place, 0.3 and 0.5 m/s forward, 1 m sideways (0.2 m/s for 5 s). Pass: no
  fall, the commanded displacement reached within 0.15 m (in place: within 0.15 m of the start).

"No fall" everywhere: trunk roll and pitch < 15 deg and the trunk height within 0.1 m of its
start (pushing with a plan: of the plan's trunk height, from 1 s after the command starts: the
robot crouches to it before the gait starts). "Torque at the limit": ticks where some joint's applied torque is at its motor limit (the
mapper clips the demand to the limit, so a demand over it shows as a tick at it).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from kinopush import SHARE_DIR

SCENARIOS = SHARE_DIR / "scenarios"
#: no fall: |roll|, |pitch| below this (deg) and the trunk height within FALL_DZ (m) of its start
#: height, or of the band between it and the pose plan's trunk height when the push crouches
FALL_RP_DEG = 15.0
FALL_DZ = 0.1
#: a hand is on the box when its contact force (PlantDiag.f_hand_box_W) exceeds this (N)
HAND_ON_N = 5.0
#: applied torque at its limit: |tau| >= (1 - TAU_AT_LIMIT_TOL) * limit
TAU_AT_LIMIT_TOL = 1e-6


@dataclass
class GridRow:
    grid: str
    name: str
    passed: bool
    checks: list = field(default_factory=list)       # failed checks
    metrics: dict = field(default_factory=dict)


def trajectory_checks(a, *, z_ref=None) -> dict:
    """Fall and torque metrics of a trajectory (kinopush.summary.trajectory_arrays). ``z_ref``
    (m, per tick, NaN: not judged): a second trunk height beside the start height; the height is
    judged against the band between the two (default: the start height alone)."""
    from kinopush.models import TAU_MAX

    z = a["p_WB"][:, 2]
    rp = float(np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))))
    z0 = np.full(len(z), z[0])
    lo, hi = z0.copy(), z0.copy()
    if z_ref is not None:
        zr = np.asarray(z_ref, float)
        lo, hi = np.fmin(z0, zr), np.fmax(z0, zr)
        out = np.isnan(zr)   # not judged while crouching into the pose
        lo[out], hi[out] = -np.inf, np.inf
    dz = float(np.max(np.maximum(0.0, np.maximum(z - hi, lo - z))))
    at_lim = int(np.count_nonzero(np.any(np.abs(a["tau"]) >= (1 - TAU_AT_LIMIT_TOL) * TAU_MAX, axis=1)))
    return dict(rp_max_deg=rp, dz_max_m=dz, fell=bool(rp >= FALL_RP_DEG or dz >= FALL_DZ),
                tau_at_limit_ticks=at_lim, tau_max_ratio=float(np.max(np.abs(a["tau"]) / TAU_MAX)))


def both_hands_on(diags, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(t of the PlantDiags (s), bool per diag: both hands press on the box, > HAND_ON_N)."""
    f = np.array([d.f_hand_box_W for d in diags]).reshape(-1, 2, 3)
    on = np.all(np.linalg.norm(f, axis=2) > HAND_ON_N, axis=1)
    return np.array([d.tick for d in diags]) * dt, on


def first_hold(t, on, *, t_from: float, t_to: float, hold: float) -> float | None:
    """End time of the first interval inside [t_from, t_to] in which ``on`` holds for ``hold`` s."""
    start = None
    for ti, o in zip(t, on):
        if ti < t_from - 1e-9:
            continue
        if ti > t_to + 1e-9:
            break
        if o:
            start = ti if start is None else start
            if ti - start >= hold - 1e-9:
                return float(ti)
        else:
            start = None
    return None


def height_reference(sc, plan, t) -> np.ndarray | None:
    """The plan's trunk height (m) per time t (s) to judge a fall by beside the start height:
    pushing with an ok plan, from 1 s after the command start (NaN before: crouching); else None."""
    if sc.command.mode != "push" or plan is None or not plan.ok or not sc.command.approach.endswith("+pose"):
        return None
    z = np.full(len(t), float(plan.p_WB[2]))
    z[t < sc.command.start_time + 1.0] = np.nan
    return z


# ---------------------------------------------------------------------------------- grids
#: the disturbance grid's forces (N) and start times (s): the issue's acceptance grid
DIST_FORCES = (80.0, 120.0, 150.0)
DIST_STARTS = (3.0, 6.0, 9.0)


def disturbance_cases(forces=DIST_FORCES, starts=DIST_STARTS):
    from kinopush.scenario import load_scenario

    base = load_scenario(SCENARIOS / "push_disturbance.toml")
    out = []
    for f in forces:
        for sgn in (1, -1):
            for t0 in starts:
                name = f"{f:.0f}N {'+y' if sgn > 0 else '-y'} at {t0:g}s"
                sc = base.with_overrides(run={"duration": 18.0, "name": "robust_disturbance"},
                                         command={"velocity": [0.2, 0.0, 0.0]},
                                         disturbance=[{"force": [0.0, sgn * f, 0.0], "start": t0, "duration": 0.3}])
                out.append(("disturbance", name, sc))
    return out


def turn_cases(rate_deg_s: float):
    from kinopush.scenario import load_scenario

    base = load_scenario(SCENARIOS / "push_turn.toml")
    out = []
    for yaw in (45.0, -45.0, 90.0, -90.0):
        t1 = 4.0 + abs(yaw) / rate_deg_s
        for m, mu in ((6.0, 0.3), (10.0, 0.4), (14.0, 0.5)):
            sc = base.with_overrides(run={"duration": round(t1 + 5.0, 3), "name": "robust_turn"},
                                     box={"mass": m, "mu_ground": mu},
                                     command={"yaw_waypoints": [[4.0, 0.0], [t1, math.radians(yaw)]]})
            out.append(("turn", f"{yaw:+.0f}deg {m:g}kg mu{mu:g}", sc))
    return out


def neighbour_cases():
    from kinopush.scenario import load_scenario

    base = load_scenario(SCENARIOS / "push_5kg.toml")
    x0, y0 = base.box.position
    over = [("nominal", {})]
    over += [(f"{m:g} kg", {"mass": m}) for m in (4.0, 4.5, 5.5, 6.0)]
    over += [(f"mu_g {mu:g}", {"mu_ground": mu}) for mu in (0.6, 0.65, 0.75)]
    over += [("2 cm left", {"position": [x0, y0 + 0.02]}), ("2 cm right", {"position": [x0, y0 - 0.02]}),
             ("2 cm nearer", {"position": [x0 - 0.02, y0]}), ("2 cm farther", {"position": [x0 + 0.02, y0]}),
             ("0.32 m cube", {"size": [0.32, 0.32, 0.32], "position": [x0 + 0.01, y0]})]
    return [("neighbours", n, base.with_overrides(box=o, run={"name": "robust_5kg"}) if o else base)
            for n, o in over]


def walk_cases():
    from kinopush.scenario import load_scenario

    wf = load_scenario(SCENARIOS / "walk_forward.toml")
    return [("walk", "in place", load_scenario(SCENARIOS / "walk_in_place.toml")),
            ("walk", "0.3 m/s forward", wf),
            ("walk", "0.5 m/s forward", wf.with_overrides(command={"velocity": [0.5, 0.0, 0.0]})),
            ("walk", "1 m sideways", wf.with_overrides(
                command={"velocity": [0.0, 0.2, 0.0]}, run={"duration": wf.command.start_time + 5.0}))]


def _score(grid, name, sc, r) -> GridRow:
    from kinopush.summary import trajectory_arrays

    a = trajectory_arrays(r.states, r.diags)
    m = trajectory_checks(a, z_ref=height_reference(sc, r.plan, a["t"]))
    failed = []
    if m["fell"]:
        failed.append("fell")
    if grid == "disturbance":
        d = sc.disturbance[0]
        t_end = d.start + d.duration
        t_d, on = both_hands_on(r.diags, sc.plant.dt)
        back = first_hold(t_d, on, t_from=t_end, t_to=t_end + 6.0, hold=1.0)
        m["hands_back_s"] = None if back is None else round(back - t_end, 2)
        m["box_dx_m"] = float(a["p_WO"][-1, 0] - a["p_WO"][0, 0])
        m["box_dy_m"] = float(a["p_WO"][-1, 1] - a["p_WO"][0, 1])
        if back is None:
            failed.append("hands")
        if m["box_dx_m"] < 1.5:
            failed.append("dx")
    elif grid == "turn":
        cmd = math.degrees(sc.command.yaw_waypoints[-1][1])
        m["box_yaw_final_deg"] = float(np.degrees(a["yaw_WO"][-1]))
        m["yaw_err_deg"] = float(abs(m["box_yaw_final_deg"] - cmd))
        if m["yaw_err_deg"] > 10.0:
            failed.append("yaw")
    elif grid == "neighbours":
        m["box_dx_m"] = float(a["p_WO"][-1, 0] - a["p_WO"][0, 0])
        m["box_yaw_max_deg"] = float(np.degrees(np.max(np.abs(a["yaw_WO"] - a["yaw_WO"][0]))))
        m["body_box_max_n"] = float(np.max(a["f_body_box_N"]))
        if m["box_dx_m"] < 2.0:
            failed.append("dx")
        if m["box_yaw_max_deg"] >= 5.0:
            failed.append("yaw")
        if m["rp_max_deg"] >= 10.0 and not m["fell"]:
            failed.append("tilt")
        if m["body_box_max_n"] >= 5.0:
            failed.append("touch")
        if m["tau_at_limit_ticks"] > 0:
            failed.append("torque")
    elif grid == "walk":
        c = sc.command
        p = a["p_WB"][:, :2]
        v = np.array(c.velocity[:2])
        t_move = max(0.0, float(a["t"][-1]) - c.start_time)
        want = v * t_move
        m["disp_m"] = (p[-1] - p[0]).round(3).tolist()
        m["disp_err_m"] = float(np.linalg.norm((p[-1] - p[0]) - want))
        if m["disp_err_m"] > 0.15:
            failed.append("track")
    return GridRow(grid=grid, name=name, passed=not failed, checks=failed, metrics=m)


def run_case(case, overrides: dict | None = None) -> GridRow:
    """Run one grid case in process (``overrides``: ControllerParams fields to change)."""
    import dataclasses

    from kinopush.controller.core import ControllerCore
    from kinopush.controller.params import ControllerParams
    from kinopush.runner import make_cores, run_inprocess

    grid, name, sc = case
    cores = list(make_cores(sc))
    if overrides:
        cores[1] = ControllerCore(params=dataclasses.replace(ControllerParams.from_scenario(sc), **overrides))
    r = run_inprocess(sc, cores=cores)
    return _score(grid, name, sc, r)


def _run_case(args) -> GridRow:
    return run_case(*args)


#: ControllerParams fields set from the scenario (ControllerParams.from_scenario) that the rest of
#: the loop follows as well: overriding them for the controller alone would break the schedule
_SCENARIO_OWNED = {"latency": "use --controller-latency", "rate_hz": "not a --set parameter",
                   "plant_dt": "not a --set parameter"}


def _parse_set(items) -> dict:
    """``["name=value", ...]`` -> {name: value} for ControllerParams (numbers)."""
    import dataclasses

    from kinopush.controller.params import ControllerParams

    types = {f.name: f.type for f in dataclasses.fields(ControllerParams) if f.name not in _SCENARIO_OWNED}
    out = {}
    for it in items or ():
        name, _, val = it.partition("=")
        if name in _SCENARIO_OWNED:
            raise SystemExit(f"kinopush robustness: --set {it!r}: {name} comes from the scenario, which the "
                             f"runner and the mapper follow too: {_SCENARIO_OWNED[name]}")
        if name not in types:
            raise SystemExit(f"kinopush robustness: --set {it!r}: unknown controller parameter; known: {sorted(types)}")
        try:
            out[name] = int(val) if types[name] in ("int", int) else float(val)
        except ValueError:
            raise SystemExit(f"kinopush robustness: --set {it!r}: not a number") from None
    return out


def cases(grid: str, *, rate_deg_s: float, forces=DIST_FORCES, starts=DIST_STARTS):
    return {"disturbance": lambda: disturbance_cases(forces, starts), "turn": lambda: turn_cases(rate_deg_s),
            "neighbours": neighbour_cases, "walk": walk_cases}[grid]()


def _floats(text: str, *, name: str, lo: float, hi: float, unit: str, ap) -> tuple:
    """A comma-separated list of numbers in [lo, hi] (a CLI option), or an argparse error naming it."""
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        ap.error(f"{name} {text!r}: a comma-separated list of numbers")
    bad = [v for v in vals if not (lo <= v <= hi)]
    if bad:
        ap.error(f"{name} {text!r}: {bad[0]:g} is outside the allowed range [{lo:g}, {hi:g}] {unit}")
    return vals


def format_rows(rows) -> str:
    lines = []
    for r in rows:
        m = r.metrics
        extra = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in m.items()
                         if k not in ("fell",))
        lines.append(f"{r.grid:11s} {r.name:22s} {'pass' if r.passed else 'FAIL ' + ','.join(r.checks):18s} {extra}")
    n = sum(r.passed for r in rows)
    lines.append(f"passed {n}/{len(rows)}")
    return "\n".join(lines)


def main_robustness(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush robustness", description=__doc__.splitlines()[0])
    ap.add_argument("grid", choices=("disturbance", "turn", "neighbours", "walk", "all"))
    ap.add_argument("--rate", type=float, default=6.0, help="turn grid: yaw rate, deg/s, [5, 20]")
    ap.add_argument("--jobs", type=int, default=2, help="parallel runs, 1-64")
    ap.add_argument("--only", default=None, help="run only rows whose name contains this")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this file")
    ap.add_argument("--forces", default=None, metavar="N,N,..",
                    help="disturbance grid: forces (N, each in [1, 300]; default 80,120,150)")
    ap.add_argument("--starts", default=None, metavar="S,S,..",
                    help="disturbance grid: start times (s, each in [2, 12]; default 3,6,9)")
    ap.add_argument("--controller-latency", type=float, default=None, metavar="S",
                    help="override controller.latency of every case, s (the MPC's modelled compute time)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="override a ControllerParams field (what-if studies; repeatable)")
    a = ap.parse_args(argv)
    from kinopush.scenario import latency_option

    over = _parse_set(a.set)
    if not (5.0 <= a.rate <= 20.0):
        ap.error(f"--rate {a.rate}: allowed in [5, 20] deg/s")
    if not (1 <= a.jobs <= 64):
        ap.error(f"--jobs {a.jobs}: allowed in [1, 64]")
    forces = DIST_FORCES if a.forces is None else _floats(a.forces, name="--forces", lo=1.0, hi=300.0, unit="N", ap=ap)
    starts = DIST_STARTS if a.starts is None else _floats(a.starts, name="--starts", lo=2.0, hi=12.0, unit="s", ap=ap)
    grids = ("disturbance", "turn", "neighbours", "walk") if a.grid == "all" else (a.grid,)
    cs = [(g, name, latency_option(sc, a.controller_latency, prog="kinopush robustness"))
          for g in grids for _, name, sc in cases(g, rate_deg_s=a.rate, forces=forces, starts=starts)
          if a.only is None or a.only in name]
    jobs = [(c, over) for c in cs]
    if a.jobs == 1:
        rows = [_run_case(j) for j in jobs]
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=a.jobs, mp_context=mp.get_context("spawn")) as ex:
            rows = list(ex.map(_run_case, jobs))
    print(format_rows(rows))
    if len(grids) > 1:
        print("  ".join(f"{g} {sum(r.passed for r in rows if r.grid == g)}/{sum(r.grid == g for r in rows)}"
                        for g in grids))
    if a.json is not None:
        a.json.write_text(json.dumps([asdict(r) for r in rows], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main_robustness())
