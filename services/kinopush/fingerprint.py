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

import copy
import hashlib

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


def print_fingerprint(fp: dict, sc) -> None:
    """The fingerprint of a run of ``sc`` as lines: each stream's frame count and digest."""
    print(f"fingerprint: {sc.run.name}, {sc.run.duration:g} s, coupling {sc.run.coupling}, "
          f"mapper.command {sc.mapper.command} (in-process; wall-clock fields zeroed)")
    for n in STREAMS:
        print(f"  {n:<9s} {fp['frames'][n]:7d} frames  {fp['sha256'][n]}")
    print(f"  {'all':<9s} {'':14s} {fp['sha256']['all']}")
