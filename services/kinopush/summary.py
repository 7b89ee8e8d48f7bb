"""Outcome metrics of a run, computed from the recorded PlantState/PlantDiag messages."""
from __future__ import annotations

import math

import numpy as np

from kinopush.models import TAU_MAX
from kinopush.robot import R_from_quat_wxyz, rpy_from_R
from kinopush.scenario import Scenario
from kinopush.verdict import fell


def trajectory_arrays(states, diags=None) -> dict[str, np.ndarray]:
    """Stack the fields used for outcome checks into arrays (one row per tick)."""
    if not states:
        return {}
    t = np.array([s.t for s in states])
    p = np.array([s.p_WB for s in states])
    rpy = np.array([rpy_from_R(R_from_quat_wxyz(s.quat_WB_wxyz)) for s in states])
    pb = np.array([s.p_WO for s in states])
    yaw_b = np.array([rpy_from_R(R_from_quat_wxyz(s.quat_WO_wxyz))[2] for s in states])
    tau = np.array([s.tau_applied for s in states])
    out = dict(t=t, p_WB=p, rpy_WB=rpy, v_WB_W=np.array([s.v_WB_W for s in states]), p_WO=pb,
               yaw_WO=np.unwrap(yaw_b), v_WO_W=np.array([s.v_WO_W for s in states]), tau=tau,
               q=np.array([s.q for s in states]))
    if diags:
        out["tau_cmd_ratio"] = np.array([d.tau_cmd_max_ratio for d in diags])
        out["f_hand_box_W"] = np.array([d.f_hand_box_W for d in diags])
        out["f_friction_box_W"] = np.array([d.f_friction_box_W for d in diags])
        out["f_body_box_N"] = np.array([d.f_body_box_max_N for d in diags])
    return out


def _run_fields(sc: Scenario) -> dict:
    """How the run was simulated and coupled (the verdict's hints use them)."""
    return {"timing": sc.run.timing, "coupling": sc.run.coupling,
            "comm_step_s": sc.plant.dt, "physics_step_s": sc.plant.dt / sc.plant.substeps,
            "controller_rate_hz": sc.controller.rate_hz, "mapper_command": sc.mapper.command}


def summarize_states(states, diags, *, scenario: Scenario, wall_s: float, extra: dict | None = None) -> dict:
    a = trajectory_arrays(states, diags)
    run = _run_fields(scenario)
    if not a:
        return {"scenario": scenario.run.name, "ticks": 0, **run, **(extra or {})}
    sim = float(a["t"][-1])
    z = a["p_WB"][:, 2]
    dz = z - z[0]
    box_disp = a["p_WO"][-1, :2] - a["p_WO"][0, :2]
    out = {
        "scenario": scenario.run.name,
        **run,
        "ticks": len(states) - 1,
        "sim_time_s": sim,
        "wall_time_s": wall_s,
        "real_time_factor": sim / wall_s if wall_s > 0 else math.inf,
        "trunk_height_start_m": float(z[0]),
        "trunk_height_final_m": float(z[-1]),
        "trunk_height_max_dev_m": float(np.max(np.abs(dz))),
        "trunk_height_min_m": float(np.min(z)),
        "trunk_roll_max_deg": float(np.degrees(np.max(np.abs(a["rpy_WB"][:, 0])))),
        "trunk_pitch_max_deg": float(np.degrees(np.max(np.abs(a["rpy_WB"][:, 1])))),
        "robot_xy_final_m": a["p_WB"][-1, :2].tolist(),
        "box_displacement_m": float(np.linalg.norm(box_disp)),
        "box_displacement_xy_m": box_disp.tolist(),
        "box_yaw_max_abs_deg": float(np.degrees(np.max(np.abs(a["yaw_WO"] - a["yaw_WO"][0])))),
        "box_yaw_final_deg": float(np.degrees(a["yaw_WO"][-1])),
        "tau_applied_max_ratio": float(np.max(np.abs(a["tau"]) / TAU_MAX)),
        "tau_cmd_max_ratio": float(np.max(a["tau_cmd_ratio"])) if "tau_cmd_ratio" in a else None,
        "fell": fell(a["p_WB"], a["rpy_WB"]),
    }
    out.update(extra or {})
    return out


def format_summary(s: dict) -> str:
    def g(k, fmt="{:.3f}"):
        v = s.get(k)
        return "-" if v is None else (fmt.format(v) if isinstance(v, (int, float)) else str(v))
    lines = [
        f"run {s.get('scenario')}  ({s.get('runner', '?')}, {s.get('timing', '?')})",
        f"  sim time       {g('sim_time_s', '{:.3f}')} s    wall time {g('wall_time_s', '{:.3f}')} s"
        f"    real-time factor {g('real_time_factor', '{:.2f}')}x",
        f"  deadline misses {g('deadline_misses', '{}')}    ticks {g('ticks', '{}')}"
        + (f"    (late commands {s['late_commands']}, plant overruns {s['overruns']})"
           if s.get("timing") == "realtime" and s.get("late_commands") is not None else ""),
        f"  trunk height   start {g('trunk_height_start_m')} m  final {g('trunk_height_final_m')} m"
        f"  max |dz| {g('trunk_height_max_dev_m')} m",
        f"  trunk roll/pitch max {g('trunk_roll_max_deg', '{:.2f}')} / {g('trunk_pitch_max_deg', '{:.2f}')} deg"
        f"    fell: {s.get('fell')}",
        f"  box moved {g('box_displacement_m')} m   box |yaw| max {g('box_yaw_max_abs_deg', '{:.2f}')} deg",
        f"  torque / limit: applied max {g('tau_applied_max_ratio')}   commanded max {g('tau_cmd_max_ratio')}",
    ]
    if s.get("transport_overhead_ms"):
        o = s["transport_overhead_ms"]
        lines.append(f"  per-tick transport overhead: median {o.get('median', 0):.3f} ms  p99 {o.get('p99', 0):.3f} ms")
    for n in ("controller", "mapper"):
        c = s.get(f"{n}_compute_ms")
        if c and s.get("timing") == "realtime":
            lines.append(f"  {n} compute: median {c['median_ms']:.3f} ms  p99 {c['p99_ms']:.3f} ms")
    if s.get("dropped"):
        lines.append("  dropped bad frames: " + ", ".join(f"{k} {v}" for k, v in s["dropped"].items()))
    if s.get("error"):
        lines.append(f"  ERROR: {s['error']}")
    if "ok" in s:
        lines.append("  verdict: ok" if s["ok"] else "  verdict: NOT OK: " + "; ".join(
            r["message"] for r in s.get("reasons", [])))
    return "\n".join(lines)
