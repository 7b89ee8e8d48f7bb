"""Thin wiring shared by the service processes: inboxes, status, liveliness, stop.

A service = a pure core + a loop in ``services/<name>/node.py`` that uses a
:class:`NodeContext` bound to a :class:`~kinopush.transport.Transport` (Zenoh in processes,
in-memory in tests). Keys come from the manifest only.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque

from kinopush.protocol import DecodeError, decode, load_manifest, message_types

STARTING, READY, RUNNING, DONE, ERROR = range(5)
STATE_NAMES = message_types()["ServiceStatus"].enums["state"]


class ServiceError(RuntimeError):
    """A service cannot go on; ``service`` names the culprit (may be another service)."""

    code = "service_failed"

    def __init__(self, message: str, *, service: str):
        super().__init__(message)
        self.service = service


class DidNotJoin(ServiceError):
    """Services a service waits for did not join its run (the message names the run ids seen)."""

    code = "did_not_join"


def other_runs_text(seen: dict[str, set], run: str, wanted=None) -> str:
    """The text ``; seen on other run ids: 'X' (a, b)`` for tokens of the ``wanted`` services
    seen on run ids other than ``run``: it names a run-id mismatch between two sides."""
    others = {r: sorted(s if wanted is None else set(s) & set(wanted)) for r, s in seen.items() if r != run}
    others = {r: s for r, s in others.items() if s}
    if not others:
        return ""
    return "; seen on other run ids: " + ", ".join(f"'{r}' ({', '.join(s)})" for r, s in sorted(others.items()))


class Inbox:
    """Decoded messages of one key. Malformed payloads are dropped, counted and logged."""

    def __init__(self, *, type_name: str, key: str, log: logging.Logger, maxlen: int = 4096,
                 tick_filter=None):
        self.tick_filter = tick_filter  # keep only (valid) frames whose tick passes it
        self.type_name = type_name
        self.key = key
        self.log = log
        self.dropped = 0
        self.received = 0
        self._by_tick: dict[int, object] = {}
        self._order: deque = deque(maxlen=maxlen)
        self._latest = None
        self._cv = threading.Condition()

    def on_payload(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload, expected=self.type_name)
        except DecodeError as exc:
            with self._cv:
                self.dropped += 1
                n = self.dropped
            if n <= 10 or n % 1000 == 0:
                self.log.warning("dropped malformed message #%d on %s: %s", n, key, exc)
            return
        if self.tick_filter is not None and not self.tick_filter(msg.tick):
            return  # checked (a bad frame is counted) but not needed
        with self._cv:
            self.received += 1
            self._latest = msg
            tick = getattr(msg, "tick", None)
            if tick is not None:
                if len(self._order) == self._order.maxlen:
                    self._by_tick.pop(self._order.popleft(), None)
                self._by_tick[tick] = msg
                self._order.append(tick)
            self._cv.notify_all()

    @property
    def latest(self):
        return self._latest

    def wait_tick(self, tick: int, timeout: float, *, stop: threading.Event | None = None):
        """Message with this tick, or None after ``timeout`` s (or when ``stop`` is set)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                msg = self._by_tick.get(tick)
                if msg is not None:
                    return msg
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return None
                self._cv.wait(min(left, 0.05))

    def wait_any(self, timeout: float, *, stop: threading.Event | None = None):
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._latest is None:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return None
                self._cv.wait(min(left, 0.05))
            return self._latest

    def wait_for(self, pred, timeout: float, *, stop: threading.Event | None = None):
        """The latest message once ``pred(msg)`` holds for it, or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                if self._latest is not None and pred(self._latest):
                    return self._latest
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return None
                self._cv.wait(min(left, 0.05))

    def wait_newer(self, tick: int, timeout: float, *, stop: threading.Event | None = None):
        """Smallest tick > ``tick`` (in order, lockstep), or None after timeout."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                newer = [t for t in self._by_tick if t > tick]
                if newer:
                    return self._by_tick[min(newer)]
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return None
                self._cv.wait(min(left, 0.05))

    def discard_upto(self, tick: int) -> None:
        with self._cv:
            for t in [t for t in self._by_tick if t < tick]:
                del self._by_tick[t]


class NodeContext:
    """Keys, publishing, inboxes, status and liveliness of one service of one run.

    ``stop`` is set when the run ends for this service: the plant's or the supervisor's final
    status (done/error), or - for every service but the plant, which fails the run itself - the
    plant's or the supervisor's liveliness token disappearing."""

    def __init__(self, *, service: str, run: str, transport):
        self.service = service
        self.run = run
        self.t = transport
        self.man = load_manifest()
        self.types = message_types()
        self.log = logging.getLogger(f"kinopush.{service}")
        self.stop = threading.Event()
        self.inboxes: list[Inbox] = []
        self.alive: dict[str, bool] = {}
        self.lost: list[str] = []
        self._alive_cv = threading.Condition()
        self.plant_status = None
        self.supervisor_status = None
        self._state = STARTING
        self._tick = 0
        self._ticked = False
        self._logged = False
        self._status_thread = None
        #: typed health fields of ServiceStatus (deadline_misses, steps, compute_*, wait_*)
        self.stats: dict[str, float] = {}
        self.t.watch_alive(self.man.liveliness.format(run=run, service="*"), self._on_alive)
        #: run id -> services whose liveliness token was seen (all runs: names a run-id mismatch)
        self.seen_runs: dict[str, set] = {}
        self.t.watch_alive(self.man.liveliness.format(run="*", service="*"), self._on_any_alive)
        self.t.watch_alive(self.man.waiting_expr("*", run="*"), self._on_any_alive)
        self._status_dropped = 0
        self.t.subscribe(self.man.expr("plant", "status", run=run), self._on_plant_status)
        self.t.subscribe(self.man.expr("supervisor", "status", run=run), self._on_supervisor_status)

    # -- keys / publishing ------------------------------------------------------------
    def key(self, service: str, signal: str) -> str:
        return self.man.expr(service, signal, run=self.run)

    def publish(self, signal: str, msg) -> bytes:
        payload = msg.encode()
        self.t.publish(self.key(self.service, signal), payload)
        return payload

    def inbox(self, service: str, signal: str, *, tick_filter=None) -> Inbox:
        spec = self.man.key(service, signal)
        ib = Inbox(type_name=spec.type, key=self.key(service, signal), log=self.log,
                   tick_filter=tick_filter)
        self.t.subscribe(ib.key, ib.on_payload)
        self.inboxes.append(ib)
        return ib

    def fetch_latched(self, service: str, signal: str, inbox: Inbox, *, timeout: float):
        """A latched message: from the subscription if it came, else by querying for it."""
        if inbox.latest is None:
            self.log.info("waiting for %s/%s", service, signal)
        msg = self._fetch_latched(service, signal, inbox, timeout=timeout)
        if msg is not None:
            self.log.info("got %s/%s", service, signal)
        return msg

    def _fetch_latched(self, service: str, signal: str, inbox: Inbox, *, timeout: float):
        deadline = time.monotonic() + timeout
        while not self.stop.is_set():
            if inbox.latest is not None:
                return inbox.latest
            payload = self.t.fetch_latched(self.key(service, signal), timeout=0.5)
            if payload is not None:
                inbox.on_payload(self.key(service, signal), payload)
                if inbox.latest is not None:
                    return inbox.latest
            if inbox.wait_any(0.2, stop=self.stop) is not None:
                return inbox.latest
            if time.monotonic() > deadline:
                raise ServiceError(f"{self.service}: no {service}/{signal} within {timeout:.1f} s",
                                   service=service)
        return None

    def join_run(self, *, expect=None, timeout: float = 30.0):
        """The run description from the wire: ``(scenario, run_spec, task)``, or None if the
        run ended first. ``expect`` (a Scenario from a file): any field where it and the wire
        differ is a ServiceError naming this service and the fields."""
        from kinopush.runspec import scenario_from_wire, scenario_mismatch
        from kinopush.scenario import ScenarioError

        run_in, task_in = self.inbox("supervisor", "run"), self.inbox("supervisor", "task")
        spec = self.fetch_latched("supervisor", "run", run_in, timeout=timeout)
        task = self.fetch_latched("supervisor", "task", task_in, timeout=timeout) if spec else None
        if spec is None or task is None:
            return None
        try:
            sc = scenario_from_wire(run=self.run, spec=spec, task=task)
        except ScenarioError as exc:
            raise ServiceError(f"the run description on the wire is invalid: {exc}",
                               service="supervisor") from None
        if expect is not None:
            diff = scenario_mismatch(expect, sc)
            if diff:
                src = expect.source or "the scenario file"
                raise ServiceError(f"{src} does not match the run on the wire: " + "; ".join(diff),
                                   service=self.service)
        return sc, spec, task

    # -- liveliness ----------------------------------------------------------------------
    def declare_alive(self) -> None:
        self.t.declare_alive(self.man.alive_expr(self.service, run=self.run))

    def _on_alive(self, key: str, up: bool) -> None:
        svc = key.rsplit("/", 1)[-1]
        with self._alive_cv:
            was = self.alive.get(svc, False)
            self.alive[svc] = up
            if was and not up:
                self.lost.append(svc)
                if self.service != "plant" and svc in ("plant", "supervisor"):
                    self.stop.set()  # the run is over for us: nothing will come any more
            self._alive_cv.notify_all()

    def wait_alive(self, services, *, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        self.log.info("waiting for %s", ", ".join(services))
        with self._alive_cv:
            while True:
                missing = [s for s in services if not self.alive.get(s)]
                if not missing:
                    self.log.info("%s alive", ", ".join(services))
                    return
                left = deadline - time.monotonic()
                if left <= 0 or self.stop.is_set():
                    raise DidNotJoin(f"{self.service}: {', '.join(missing)} did not join run "
                                     f"'{self.run}' within {timeout:.1f} s"
                                     + other_runs_text(self.seen_runs, self.run, services),
                                     service=missing[0])
                self._alive_cv.wait(min(left, 0.1))

    def _on_any_alive(self, key: str, up: bool) -> None:
        parts = key.split("/")
        if len(parts) < 4:
            return
        if up:  # ever seen while waiting: a token that came and went still names the mismatch
            with self._alive_cv:
                self.seen_runs.setdefault(parts[1], set()).add(parts[-1])

    # -- status --------------------------------------------------------------------------
    def _status_of(self, key: str, payload: bytes):
        """A ServiceStatus frame decoded, or None (a bad frame: dropped, counted, logged)."""
        try:
            return decode(payload, expected="ServiceStatus")
        except DecodeError as exc:
            self._status_dropped += 1
            if self._status_dropped <= 10:
                self.log.warning("dropped malformed message on %s: %s", key, exc)
            return None

    def _on_plant_status(self, key: str, payload: bytes) -> None:
        st = self._status_of(key, payload)
        if st is None:
            return
        self.plant_status = st
        if st.state in (DONE, ERROR) and self.service != "plant":
            self.stop.set()

    def _on_supervisor_status(self, key: str, payload: bytes) -> None:
        st = self._status_of(key, payload)
        if st is not None and st.state in (DONE, ERROR):
            self.supervisor_status = st
            self.stop.set()

    @property
    def dropped(self) -> int:
        return sum(ib.dropped for ib in self.inboxes) + self._status_dropped

    def status(self, state: int, message: str = "", *, tick: int | None = None) -> None:
        if state in (DONE, ERROR):
            self._final = True  # no heartbeat after a final status
        elif getattr(self, "_final", False):
            return
        if state != self._state or state in (DONE, ERROR) or not self._logged:
            self._logged = True   # the life cycle at info: ready, running, done (with its detail)
            (self.log.error if state == ERROR else self.log.info)(
                "%s%s", STATE_NAMES[state],
                f": {message[:300]}" if message and message not in ("heartbeat", STATE_NAMES[state]) else "")
        self._state = state
        if tick is not None:
            self._tick = tick
        msg = self.types["ServiceStatus"].make(service=self.service, state=state, tick=self._tick,
                                                dropped=self.dropped, message=message, **self.stats)
        try:
            self.publish("status", msg)
        except Exception:  # status is best effort; never take the service down
            self.log.exception("status publish failed")

    def start_heartbeat(self, period: float = 1.0) -> None:
        def beat():
            while not self.stop.wait(period):
                self.status(self._state, "heartbeat")
        self._status_thread = threading.Thread(target=beat, daemon=True)
        self._status_thread.start()

    def announce_ready(self, message: str = "") -> None:
        """Start-up, once the inboxes exist: liveliness token, READY status, 1 Hz heartbeat."""
        self.declare_alive()
        self.status(READY, message)
        self.start_heartbeat()

    def set_tick(self, tick: int) -> None:
        if not self._ticked:
            self._ticked = True
            self.log.info("first tick %d", tick)
        self._tick = tick


def timing_stats(values_s, prefix: str) -> dict:
    """ServiceStatus fields ``{prefix}_median_s``, ``{prefix}_p99_s`` of durations (s)."""
    import numpy as np

    if not len(values_s):
        return {}
    a = np.asarray(values_s)
    return {f"{prefix}_median_s": float(np.median(a)), f"{prefix}_p99_s": float(np.percentile(a, 99))}
