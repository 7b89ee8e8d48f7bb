"""Outcome table of the scenarios (in-process runs): ``main_report(argv) -> int``.

The CLI hooks it to ``kinopush report``. Usage:
``python -m kinopush.controller.report [--quick] [--only NAME ...]``.

Rows: the locomotion scenarios (stand, walk in place, walk 0.3 m/s, walk a waypoint path), the
pushing task with the four approaches (the paper's comparison, one scenario file each, see
COMPARISON) and the further pushing scenarios (paper box setups, 20 kg and 22.5 kg / 1 m box,
disturbance, 90-degree turn, waypoint path). Columns, all from the recorded trajectory:
fell (trunk below 0.3 m or roll/pitch > 45 deg), trunk height deviation, roll/pitch max, forward
speed tracking RMS (after the command starts + 1 s; with position waypoints: the x-y velocity
against their segment's, trunk or box, so a walk's lateral sway counts), box displacement, box |yaw| max, hand slip
(range of the hand contact point along the face, box frame y and z, while in contact), max
commanded / applied torque over the limit, MPC build+solve median and p99, QP failures, the
largest contact force between the box and a robot part other than the hands ("body N": the box
must move only through the hands and the ground), and the ticks with a joint at its torque limit
("at lim": the mapper clips its demand to the limit, so a demand over it shows there).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from kinopush import SHARE_DIR

import numpy as np


APPROACHES = ("loco_manip+pose", "loco_manip", "locomotion+pose", "locomotion")


#: the paper's 2-D comparison: approach -> scenario file (same task, 10 kg / 0.5 m / mu_g 0.5)
COMPARISON = {"loco_manip+pose": "push_10kg.toml", "loco_manip": "push_10kg_loco_manip.toml",
              "locomotion+pose": "push_10kg_locomotion_pose.toml",
              "locomotion": "push_10kg_locomotion.toml"}
#: further pushing scenarios (proposed approach)
PUSH_SCENARIOS = ("push_5kg", "push_10kg_mu04", "push_15kg", "push_20kg_1m", "push_22kg_1m", "push_disturbance",
                  "push_turn", "push_path")


def _runs(quick: bool):
    out = [("stand", "stand.toml", {}), ("walk_in_place", "walk_in_place.toml", {}),
           ("walk_forward", "walk_forward.toml", {}), ("walk_path", "walk_path.toml", {})]
    for a in APPROACHES:
        out.append((f"push_10kg [{a}]", COMPARISON[a], {}))
    for n in PUSH_SCENARIOS:
        out.append((n, f"{n}.toml", {}))
    if quick:
        out = [(n, f, {**o, "run": {"duration": 4.0}}) for n, f, o in out]
    return out


def hand_slip(states, diags, box_size) -> float:
    """Max range (m) of each hand's position along the box face (box y, z) while in contact."""
    from kinopush.robot import PinRobot, R_from_quat_wxyz, mj_to_pin_q

    robot = PinRobot.load()
    by_tick = {s.tick: s for s in states}
    pts = {0: [], 1: []}
    for d in diags:
        s = by_tick.get(d.tick)
        if s is None:
            continue
        f = np.asarray(d.f_hand_box_W).reshape(2, 3)
        on = np.linalg.norm(f, axis=1) > 1.0
        if not on.any():
            continue
        robot.update(q_pin=mj_to_pin_q(np.concatenate([s.p_WB, s.quat_WB_wxyz, s.q])))
        R = R_from_quat_wxyz(s.quat_WO_wxyz)
        for n, side in enumerate(("left", "right")):
            if on[n]:
                pts[n].append(R.T @ (robot.site_position_W(f"{side}_hand") - np.asarray(s.p_WO)))
    slip = 0.0
    for n in (0, 1):
        if len(pts[n]) > 1:
            p = np.array(pts[n])[:, 1:3]
            slip = max(slip, float(np.max(np.ptp(p, axis=0))))
    return slip


def path_velocity(waypoints, t) -> np.ndarray:
    """(len(t), 2) velocity (m/s, W) of position waypoints [(t, x, y)]: their segment's, 0
    outside them."""
    wp = np.asarray(waypoints, float)
    t = np.asarray(t, float)
    v = np.zeros((len(t), 2))
    for (t0, x0, y0), (t1, x1, y1) in zip(wp[:-1], wp[1:]):
        m = (t >= t0) & (t < t1)
        v[m] = [(x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)]
    return v


def outcome(name, r) -> dict:
    from kinopush.controller.robustness import trajectory_checks
    from kinopush.models import TAU_MAX
    from kinopush.summary import trajectory_arrays
    from kinopush.verdict import fell as robot_fell

    sc = r.scenario
    a = trajectory_arrays(r.states, r.diags)
    z = a["p_WB"][:, 2]
    rp = np.degrees(np.max(np.abs(a["rpy_WB"][:, :2])))
    fell = robot_fell(a["p_WB"], a["rpy_WB"])
    v_cmd = sc.command.velocity[0] if sc.command.mode in ("walk", "push") else 0.0
    m = a["t"] >= sc.command.start_time + 1.0
    if sc.command.mode == "push":
        v_meas = a["v_WO_W"][m, 0]
    else:
        v_meas = a["v_WB_W"][m, 0]
    rms = float(np.sqrt(np.mean((v_meas - v_cmd) ** 2))) if m.any() else float("nan")
    if sc.command.path_waypoints and m.any():
        # speed tracking against the waypoints' segment velocity (x and y)
        v_xy = (a["v_WO_W"] if sc.command.mode == "push" else a["v_WB_W"])[m, :2]
        e = v_xy - path_velocity(sc.command.path_waypoints, a["t"][m])
        rms = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    st = np.array([w.solve_time_s for w in r.wrenches]) * 1e3
    row = dict(name=name, rate=sc.controller.rate_hz, T=float(a["t"][-1]), fell=fell,
               dz=float(np.max(np.abs(z - z[0]))), rp=float(rp), v_rms=rms,
               tau=float(np.max(a["tau_cmd_ratio"])) if "tau_cmd_ratio" in a else float("nan"),
               tau_app=float(np.max(np.abs(a["tau"]) / TAU_MAX)),
               tau_lim=trajectory_checks(a)["tau_at_limit_ticks"],
               mpc_med=float(np.median(st)), mpc_p99=float(np.percentile(st, 99)),
               qp_fail=int(sum(w.qp_status != 0 for w in r.wrenches)))
    if sc.box.enabled:
        row["box_dx"] = float(a["p_WO"][-1, 0] - a["p_WO"][0, 0])
        row["box_yaw"] = float(np.degrees(np.max(np.abs(a["yaw_WO"] - a["yaw_WO"][0]))))
        row["slip"] = hand_slip(r.states, r.diags, sc.box.size) if sc.command.mode == "push" else float("nan")
        row["body_n"] = float(np.max(a["f_body_box_N"])) if "f_body_box_N" in a else float("nan")
    return row


def format_table(rows) -> str:
    def f(v, fmt):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)
    head = (f"{'run':32s} {'Hz':>4s} {'T s':>5s} {'fell':>5s} {'|dz| m':>7s} {'r/p deg':>7s} "
            f"{'v RMS':>6s} {'box dx':>7s} {'yaw deg':>7s} {'slip m':>7s} {'tau cmd/app':>11s} "
            f"{'MPC ms med/p99':>15s} {'QP fail':>7s} {'body N':>7s} {'at lim':>6s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['name']:32s} {r['rate']:4.0f} {r['T']:5.1f} {str(r['fell']):>5s} {r['dz']:7.3f} "
            f"{r['rp']:7.1f} {f(r['v_rms'], '{:6.3f}'):>6s} {f(r.get('box_dx'), '{:7.3f}'):>7s} "
            f"{f(r.get('box_yaw'), '{:7.1f}'):>7s} {f(r.get('slip'), '{:7.3f}'):>7s} "
            f"{f(r['tau'], '{:5.2f}'):>5s}/{r['tau_app']:<5.2f} {r['mpc_med']:7.2f}/{r['mpc_p99']:<7.2f} {r['qp_fail']:7d} "
            f"{f(r.get('body_n'), '{:7.0f}'):>7s} {r.get('tau_lim', 0):6d}")
    return "\n".join(lines)


def main_report(argv=None) -> int:
    from kinopush.runner import run_inprocess
    from kinopush.scenario import add_command_options, command_options, latency_option, load_scenario

    ap = argparse.ArgumentParser(prog="kinopush report")
    ap.add_argument("--quick", action="store_true", help="4 s per run (smoke test)")
    ap.add_argument("--only", nargs="*", default=None, help="run names containing these strings")
    ap.add_argument("--scenarios", default=str(SHARE_DIR / "scenarios"))
    ap.add_argument("--coupling", choices=("gauss-seidel", "jacobi"), help="override run.coupling")
    add_command_options(ap)
    ap.add_argument("--controller-latency", type=float, default=None, metavar="S",
                    help="override controller.latency, s (the MPC's modelled compute time)")
    a = ap.parse_args(argv)
    variant = {"run": {"coupling": a.coupling}} if a.coupling else {}
    rows = []
    for name, fn, ov in _runs(a.quick):
        if a.only and not any(s in name for s in a.only):
            continue
        sc = load_scenario(Path(a.scenarios) / fn)
        if variant:
            sc = sc.with_overrides(**variant)
        if ov:
            sc = sc.with_overrides(**ov)
        sc = command_options(sc, a, prog="kinopush report")
        sc = latency_option(sc, a.controller_latency, prog="kinopush report")
        r = run_inprocess(sc)
        rows.append(outcome(name, r))
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main_report())
