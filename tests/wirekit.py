"""Test helpers on the wire (not a test module): malformed frames for fault injection, an
observer session to synchronize on events, and process waits on pidfds.

Every kind a receiver must drop, count and log (protocol/README.md, "Encoding"): a truncated
frame, a NaN value, another wire version, another message type, another schema version and
random bytes.
"""
from __future__ import annotations

import random
import struct

import numpy as np

from kinopush.protocol import load_manifest, message_types

KINDS = ("truncated", "non_finite", "wire_version", "wrong_type", "schema_version", "random")


def _sample(type_name: str):
    mt = message_types()[type_name]
    vals = {}
    for f in mt.fields:
        if f.kind == "str":
            vals[f.name] = "x"
        elif f.kind == "array":
            vals[f.name] = np.full(f.count, 1.0)
        else:
            vals[f.name] = 1.0 if f.is_float else 1
    return mt, mt.make(**vals)


def bad_frames(type_name: str, *, seed: int = 0) -> list[bytes]:
    """One frame of each kind in KINDS for a key of message type ``type_name``."""
    rng = random.Random(seed)
    mt, msg = _sample(type_name)
    good = msg.encode()
    n = len(mt.header)
    floats = [f for f in mt.fields if f.is_float]
    if floats:
        f = floats[-1]
        setattr(msg, f.name, np.full(f.count, np.nan) if f.kind == "array" else float("nan"))
        non_finite = msg.encode()
    else:  # no f64 field (ServiceStatus): an invalid UTF-8 string is the value a decoder rejects
        body = good[n + 4:]
        non_finite = good[:n + 4] + body[:-1] + b"\xff"
    other = "JointCommand" if type_name != "JointCommand" else "ServiceStatus"
    _, other_msg = _sample(other)
    wrong_version = good[:n - 2] + struct.pack("<H", mt.version + 1) + good[n:]
    return [good[:-5], non_finite, good[:4] + bytes([good[4] + 1]) + good[5:], other_msg.encode(),
            wrong_version, bytes(rng.getrandbits(8) for _ in range(len(good)))]


def state_matrix(states) -> np.ndarray:
    """PlantStates as rows (tick, t and every field a trajectory holds): compare runs bit for bit."""
    return np.array([np.concatenate([[s.tick, s.t], s.p_WB, s.quat_WB_wxyz, s.v_WB_W, s.omega_WB_B,
                                     s.q, s.qd, s.tau_applied, s.p_WO, s.quat_WO_wxyz]) for s in states])


def manifest_keys(run: str) -> dict[str, str]:
    """Every concrete key of a run -> its message type (status: the plant's)."""
    man = load_manifest()
    return {k.key.replace("*", "plant").format(run=run): k.type for k in man.keys}


class Observer:
    """A session on a run's router that counts its valid frames (those a recording holds) and
    lets a test wait for an event (a tick reached, N frames seen) instead of sleeping."""

    def __init__(self, endpoint: str, run: str, *, extra: dict | None = None, attempts: int = 40):
        import threading

        from kinopush.transport import TransportError, ZenohTransport

        for i in range(attempts):  # the router may not be up yet: each attempt waits for it
            try:
                self.t = ZenohTransport(connect=[endpoint], extra=extra)
                break
            except TransportError:
                if i == attempts - 1:
                    raise
        self.man = load_manifest()
        self.count = 0
        self.tick = -1
        self._cv = threading.Condition()
        self._state_key = self.man.expr("plant", "state", run=run)
        #: liveliness token key (alive and waiting tokens, every run) -> up
        self.alive: dict[str, bool] = {}
        self.t.subscribe(f"kinopush/{run}/**", self._on)
        self.t.watch_alive(self.man.liveliness.format(run="*", service="*"), self._on_alive)
        self.t.watch_alive(self.man.waiting_expr("*", run="*"), self._on_alive)

    def _on_alive(self, key: str, up: bool) -> None:
        with self._cv:
            self.alive[key] = up
            self._cv.notify_all()

    def _on(self, key: str, payload: bytes) -> None:
        from kinopush.protocol import DecodeError, decode

        try:
            msg = decode(payload, expected=self.man.type_for_expr(key))
            _, _run, svc, sig = key.split("/")
            spec = self.man.key(svc, sig)
        except (DecodeError, KeyError, ValueError):
            return
        with self._cv:
            # count what a recording holds: not the copies of state frames (state_ctrl) nor the
            # FrameLog bundles (their frames are counted on their own keys)
            self.count += spec.recorded and spec.type != "FrameLog"
            if key == self._state_key:
                self.tick = max(self.tick, msg.tick)
            self._cv.notify_all()

    def wait(self, predicate, timeout: float = 180.0) -> bool:
        """Block until ``predicate(self)`` holds (an event), or give up after ``timeout`` s
        (a safety net for a broken run, not a timing check)."""
        with self._cv:
            return self._cv.wait_for(lambda: predicate(self), timeout)

    def close(self) -> None:
        self.t.close()


def wait_exited(pids, timeout: float = 60.0) -> list[int]:
    """Wait (on pidfds: an event, not polling) until the processes end; returns those still
    running after ``timeout``."""
    import os
    import select

    left = []
    for pid in pids:
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        try:
            r, _, _ = select.select([fd], [], [], timeout)
            if not r:
                left.append(pid)
        finally:
            os.close(fd)
    return left


def pids_of_run(run: str) -> list[int]:
    """PIDs of the `kinopush service ... --run RUN` processes (read from /proc)."""
    import os

    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            cmd = open(f"/proc/{d}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"service" in cmd and b"--run" in cmd and run.encode() in cmd:
            out.append(int(d))
    return out
