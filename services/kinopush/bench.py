"""Benchmarks (`kinopush bench run`, `kinopush bench fmu`). They print figures; no timed tests.

Figures are wall-clock on this machine and vary with load: run them on an idle machine.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from kinopush import SHARE_DIR

import numpy as np

ROOT_SCENARIO = SHARE_DIR / "scenarios" / "stand.toml"


def _scenario(path, duration, **over):
    from kinopush.scenario import load_scenario

    sc = load_scenario(path)
    o = {"run": {"duration": duration}} if duration else {}
    o.update(over)
    return sc.with_overrides(**o) if o else sc


def main_bench_run(argv=None) -> int:
    """Real-time factor of a scenario through both runners + per-tick transport overhead."""
    from kinopush.launcher import run_multiprocess
    from kinopush.runner import run_inprocess

    ap = argparse.ArgumentParser(prog="kinopush bench run")
    ap.add_argument("--scenario", default=str(ROOT_SCENARIO))
    ap.add_argument("--duration", type=float, default=None, help="override run.duration, s")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--realtime", action="store_true",
                    help="also run the scenario in real-time mode: its real-time factor and deadline misses")
    a = ap.parse_args(argv)
    sc = _scenario(a.scenario, a.duration)
    rows = {"inprocess": [], "multiprocess": []}
    overhead, waits = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeat):
            ip = run_inprocess(sc, run_dir=Path(tmp) / f"ip{i}")
            rows["inprocess"].append(ip.rtf)
            s = run_multiprocess(sc, run_dir=Path(tmp) / f"mp{i}")
            rows["multiprocess"].append(s["real_time_factor"])
            if s.get("transport_overhead_ms"):
                overhead.append(s["transport_overhead_ms"])
                waits.append(s.get("plant_cmd_wait_ms"))
            timings = ip.timings
        rt = None
        if a.realtime:  # the figures a real-time test must not assert (kinopush.verdict judges the misses)
            s = run_multiprocess(sc.with_overrides(run={"timing": "realtime"}), run_dir=Path(tmp) / "rt")
            rt = {"rtf": s["real_time_factor"], "deadline_misses": s.get("deadline_misses"),
                  "ticks": s.get("ticks"), "ok": s["ok"]}
    out = {
        "scenario": sc.run.name, "sim_time_s": sc.run.duration, "repeat": a.repeat,
        "rtf_inprocess": float(np.median(rows["inprocess"])),
        "rtf_multiprocess_lockstep": float(np.median(rows["multiprocess"])),
        "per_tick_transport_overhead_ms": {
            "median": float(np.median([o["median"] for o in overhead])) if overhead else None,
            "p99": float(np.median([o["p99"] for o in overhead])) if overhead else None},
        "plant_cmd_wait_ms": waits[-1] if waits else None,
        "inprocess_core_ms": timings,
        "targets": {"rtf_multiprocess_lockstep": 2.0, "rtf_inprocess": 10.0},
        "realtime": rt,
    }
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"benchmark: {sc.run.name}, {sc.run.duration:.1f} s simulated, {a.repeat} run(s) per runner")
    print(f"  in-process runner        real-time factor {out['rtf_inprocess']:6.2f}x   (target >= 10x)")
    print(f"  multi-process lockstep   real-time factor {out['rtf_multiprocess_lockstep']:6.2f}x   (target >= 2x)")
    if rt is not None:
        print(f"  multi-process real time  real-time factor {rt['rtf']:6.2f}x   deadline misses "
              f"{rt['deadline_misses']} of {rt['ticks']} ticks (verdict: {'ok' if rt['ok'] else 'not ok'})")
    o = out["per_tick_transport_overhead_ms"]
    if o["median"] is not None:
        print(f"  per-tick transport overhead (plant's wait for joint_cmd minus mapper compute): "
              f"median {o['median']:.3f} ms, p99 {o['p99']:.3f} ms")
    for name, t in timings.items():
        if t:
            print(f"  in-process {name:<10s} step: median {t['median_ms']:.3f} ms, p99 {t['p99_ms']:.3f} ms (n={t['n']})")
    return 0


def main_bench_fmu(argv=None) -> int:
    """Plant step cost and run real-time factor with MuJoCo vs FMU box-ground friction."""
    from kinopush.fmu.friction import bench_friction
    from kinopush.runner import run_inprocess

    ap = argparse.ArgumentParser(prog="kinopush bench fmu")
    ap.add_argument("--scenario", default=str(ROOT_SCENARIO))
    ap.add_argument("--duration", type=float, default=3.0)
    a = ap.parse_args(argv)
    print(f"friction backends on {Path(a.scenario).name}, {a.duration:.1f} s simulated (in-process runner)")
    for backend in ("mujoco", "fmu"):
        sc = _scenario(a.scenario, a.duration, plant={"friction": backend})
        r = run_inprocess(sc)
        t = r.timings["plant"]
        print(f"  {backend:<7s} plant step median {t['median_ms']:.3f} ms  p99 {t['p99_ms']:.3f} ms   "
              f"run real-time factor {r.rtf:.2f}x")
    b = bench_friction(20000)
    print(f"  FMU call alone: {json.dumps(b)}")
    return 0
