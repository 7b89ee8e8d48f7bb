"""Fingerprint of a run's trajectory: the SHA-256 of every wire frame an in-process run produces.

The closed loop is chaotic: one ulp of difference anywhere (a different summation order, a
fused multiply-add) grows into a different trajectory. So a change meant to keep the arithmetic
(a refactoring, a speed-up) must leave the fingerprint unchanged, and
``kinopush fingerprint SCENARIO`` run in two checkouts says whether it did. The in-process run
gives the same frames as the Zenoh run (tests/test_cosim.py), so one fingerprint covers both.

Per stream (PlantState, JointCommand, MpcWrench, PlantDiag, in order), the digest of the
frames' wire encoding, and one over the four. The fields that measure the machine, not the
simulation (:data:`WALL_CLOCK_FIELDS`), are zeroed first.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json

#: message type -> its fields holding wall-clock durations (s): not part of the trajectory
WALL_CLOCK_FIELDS = {"PlantDiag": ("step_wall_s",), "MpcWrench": ("solve_time_s",)}
#: RunResult lists fingerprinted, in this order
STREAMS = ("states", "commands", "wrenches", "diags")


def fingerprint(result) -> dict:
    """``{"frames": {stream: count}, "sha256": {stream: hex digest, "all": digest of the four}}``
    of a :class:`kinopush.runner.RunResult` (kept frames: ``run_inprocess(..., keep=True)``)."""
    digests, counts = {}, {}
    for name in STREAMS:
        h = hashlib.sha256()
        msgs = getattr(result, name)
        for msg in msgs:
            zero = WALL_CLOCK_FIELDS.get(msg.TYPE.name)
            if zero:
                msg = copy.copy(msg)   # (the run's own message keeps its value)
                for f in zero:
                    setattr(msg, f, 0.0)
            h.update(msg.encode())
        digests[name], counts[name] = h.hexdigest(), len(msgs)
    digests["all"] = hashlib.sha256("".join(digests[n] for n in STREAMS).encode()).hexdigest()
    return {"frames": counts, "sha256": digests}


def main_fingerprint(argv=None) -> int:
    """``kinopush fingerprint SCENARIO [--duration S] [--coupling C] [--mapper-command M] [--json]``."""
    from kinopush.runner import run_inprocess
    from kinopush.scenario import COUPLINGS, load_scenario

    ap = argparse.ArgumentParser(
        prog="kinopush fingerprint",
        description="SHA-256 of every frame of an in-process run (wall-clock fields zeroed): equal "
                    "in two checkouts when a change kept the arithmetic")
    ap.add_argument("scenario", help="scenario file or shipped name")
    ap.add_argument("--duration", type=float, default=None, help="override run.duration, s")
    ap.add_argument("--coupling", choices=list(COUPLINGS), default=None, help="override run.coupling")
    ap.add_argument("--mapper-command", choices=["torque", "motor_pd"], default=None,
                    help="override mapper.command")
    ap.add_argument("--json", action="store_true", help="print the fingerprint as JSON")
    a = ap.parse_args(argv)
    over: dict = {}
    if a.duration is not None:
        over.setdefault("run", {})["duration"] = a.duration
    if a.coupling is not None:
        over.setdefault("run", {})["coupling"] = a.coupling
    if a.mapper_command is not None:
        over["mapper"] = {"command": a.mapper_command}
    sc = load_scenario(a.scenario)
    if over:
        sc = sc.with_overrides(**over)   # out of range: ScenarioError naming the field (exit 2)
    fp = fingerprint(run_inprocess(sc))
    fp.update(scenario=sc.run.name, duration_s=sc.run.duration, coupling=sc.run.coupling,
              mapper_command=sc.mapper.command)
    if a.json:
        print(json.dumps(fp, indent=2))
        return 0
    print(f"fingerprint: {sc.run.name}, {sc.run.duration:g} s, coupling {sc.run.coupling}, "
          f"mapper.command {sc.mapper.command} (in-process; wall-clock fields zeroed)")
    for n in STREAMS:
        print(f"  {n:<9s} {fp['frames'][n]:7d} frames  {fp['sha256'][n]}")
    print(f"  {'all':<9s} {'':14s} {fp['sha256']['all']}")
    return 0
