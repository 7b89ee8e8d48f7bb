"""Thin wiring shared by the service processes: inboxes, status, liveliness, stop.

A service = a pure core + a loop in ``services/<name>/node.py`` that uses a
:class:`NodeContext` bound to a :class:`~kinopush.transport.Transport` (Zenoh in processes,
in-memory in tests). Keys come from the manifest only.
"""
from __future__ import annotations

import contextlib
import gc
import logging
import threading
import time
from collections import deque

from kinopush.protocol import DecodeError, decode, load_manifest, message_types, pack_frames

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
    """Decoded messages of one key, pulled from a transport channel by the service's own thread.

    Malformed payloads (and those ``validate`` rejects) are dropped, counted and logged. Messages
    are decoded only when the consumer asks for them (every frame is checked; ``tick_filter``
    then keeps those it needs). One consumer thread; the node's status thread only wakes it (timeouts,
    stop). Without a channel (tests) the inbox holds what :meth:`on_payload` was given.
    """

    def __init__(self, *, type_name: str, key: str, log: logging.Logger, maxlen: int = 4096,
                 tick_filter=None, channel=None, validate=None):
        self.tick_filter = tick_filter  # keep only (valid) frames whose tick passes it
        self.validate = validate        # msg -> None, or raises ValueError: dropped and counted
        self.type_name = type_name
        self.key = key
        self.log = log
        self.channel = channel
        self.dropped = 0
        self.received = 0
        self._by_tick: dict[int, object] = {}
        self._order: deque = deque(maxlen=maxlen)
        self._latest = None
        #: monotonic time after which the status thread wakes a blocked wait (None: not waiting)
        self.deadline: float | None = None
        #: set once the service has what it needed from this (latched) key: the status thread
        #: then takes in, and checks, what still comes (bad frames are counted)
        self.background = False

    def on_payload(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload, expected=self.type_name)
            if self.validate is not None:
                self.validate(msg)
        except (DecodeError, ValueError) as exc:
            self.dropped += 1
            n = self.dropped
            if n <= 10 or n % 1000 == 0:
                self.log.warning("dropped malformed message #%d on %s: %s", n, key, exc)
            return
        if self.tick_filter is not None and not self.tick_filter(msg.tick):
            return  # checked (a bad frame is counted) but not needed
        self.received += 1
        self._latest = msg
        tick = getattr(msg, "tick", None)
        if tick is not None:
            if len(self._order) == self._order.maxlen:
                self._by_tick.pop(self._order.popleft(), None)
            self._by_tick[tick] = msg
            self._order.append(tick)

    def poll(self) -> None:
        """Take in every payload that has arrived (never blocks)."""
        ch = self.channel
        if ch is None:
            return
        key = self.key
        while (p := ch.try_recv()) is not None:
            self.on_payload(key, p)

    def _block(self, deadline: float, stop: threading.Event | None) -> bool:
        """Wait for one payload (or a wake-up); False when the deadline passed or stop is set."""
        if self.channel is None or time.monotonic() >= deadline or (stop is not None and stop.is_set()):
            return False
        self.deadline = deadline
        try:
            p = self.channel.recv()
        finally:
            self.deadline = None
        if p is not None:  # (None: woken)
            self.on_payload(self.key, p)
        return True

    @property
    def latest(self):
        self.poll()
        return self._latest

    def wait_tick(self, tick: int, timeout: float, *, stop: threading.Event | None = None):
        """Message with this tick, or None after ``timeout`` s (or when ``stop`` is set)."""
        deadline = time.monotonic() + timeout
        by_tick = self._by_tick
        while True:
            msg = by_tick.get(tick)
            if msg is not None:
                return msg
            self.poll()
            msg = by_tick.get(tick)
            if msg is not None:
                return msg
            if not self._block(deadline, stop):
                return by_tick.get(tick)

    def wait_any(self, timeout: float, *, stop: threading.Event | None = None):
        deadline = time.monotonic() + timeout
        self.poll()
        while self._latest is None:
            if not self._block(deadline, stop):
                break
        return self._latest

    def wait_for(self, pred, timeout: float, *, stop: threading.Event | None = None):
        """The latest message once ``pred(msg)`` holds for it, or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            self.poll()
            msg = self._latest
            if msg is not None and pred(msg):
                return msg
            if not self._block(deadline, stop):
                self.poll()
                msg = self._latest
                return msg if msg is not None and pred(msg) else None

    def wait_newer(self, tick: int, timeout: float, *, stop: threading.Event | None = None,
                   newest: bool = False):
        """The smallest tick > ``tick`` (in order, lockstep; ``newest``: the largest, real time),
        or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        pick = max if newest else min
        while True:
            self.poll()
            newer = [t for t in self._by_tick if t > tick]
            if newer:
                return self._by_tick[pick(newer)]
            if not self._block(deadline, stop):
                return None

    def newest_upto(self, tick: int):
        """The held message with the largest tick <= ``tick`` (None if there is none; never
        blocks)."""
        self.poll()
        best = None
        for t in self._by_tick:
            if t <= tick and (best is None or t > best):
                best = t
        return None if best is None else self._by_tick[best]

    def discard_upto(self, tick: int) -> None:
        for t in [t for t in self._by_tick if t < tick]:
            del self._by_tick[t]


class NodeContext:
    """Keys, publishing, inboxes, status and liveliness of one service of one run.

    ``stop`` is set when the run ends for this service: the plant's or the supervisor's final
    status (done/error), or - for every service but the plant, which fails the run itself - the
    plant's or the supervisor's liveliness token disappearing.

    Two threads per service: the service's own loop, and this context's status thread, which
    every :data:`PERIOD` s takes in liveliness changes and the plant's and the supervisor's
    status (pulled channels: no Python callback runs in Zenoh's threads), publishes the 1 Hz
    heartbeat, and wakes an inbox wait whose deadline passed, or every blocked wait once the run
    stops or a service is lost (``interrupt``).
    """

    #: s, period of the status thread (timeout resolution of the inbox waits)
    PERIOD = 0.05

    def __init__(self, *, service: str, run: str, transport):
        self.service = service
        self.run = run
        self.t = transport
        self.man = load_manifest()
        self.types = message_types()
        self.log = logging.getLogger(f"kinopush.{service}")
        self.stop = threading.Event()
        #: set with ``stop`` and when a service loses liveliness: blocked waits return
        self.interrupt = threading.Event()
        self.inboxes: list[Inbox] = []
        self.alive: dict[str, bool] = {}
        self.lost: list[str] = []
        self._alive_cv = threading.Condition()
        self.plant_status = None
        self.supervisor_status = None
        self._state = STARTING
        self._tick = 0
        self._final = False
        self._beat_period: float | None = None
        self._closed = threading.Event()
        self._restore_sched = None
        self._pub_keys: dict[str, str] = {}
        self._ticked = False
        self._logged = False
        #: typed health fields of ServiceStatus (deadline_misses, steps, compute_*, wait_*)
        self.stats: dict[str, float] = {}
        #: run id -> services whose liveliness token was seen (all runs: names a run-id mismatch)
        self.seen_runs: dict[str, set] = {}
        self._status_dropped = 0
        self._alive_chs = [(self.t.alive_channel(self.man.liveliness.format(run=run, service="*")), self._on_alive),
                           (self.t.alive_channel(self.man.liveliness.format(run="*", service="*")), self._on_any_alive),
                           (self.t.alive_channel(self.man.waiting_expr("*", run="*")), self._on_any_alive)]
        self._status_chs = [(self.t.channel(self.man.expr(svc, "status", run=run), capacity=256,
                                            drop_oldest=True), on)
                            for svc, on in (("plant", self._on_plant_status),
                                            ("supervisor", self._on_supervisor_status))]
        self._thread = threading.Thread(target=self._housekeeping, name=f"{service}-status",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """End the status thread (the service is leaving the run) and put back the process's
        scheduling if the run changed it."""
        self._closed.set()
        restore, self._restore_sched = self._restore_sched, None
        if restore is not None:
            restore()

    # -- keys / publishing ------------------------------------------------------------
    def key(self, service: str, signal: str) -> str:
        return self.man.expr(service, signal, run=self.run)

    def publish(self, signal: str, msg) -> bytes:
        key = self._pub_keys.get(signal)
        if key is None:
            key = self._pub_keys[signal] = self.key(self.service, signal)
        payload = msg.encode()
        self.t.publish(key, payload)
        return payload

    def inbox(self, service: str, signal: str, *, tick_filter=None, capacity: int = 16,
              drop_oldest: bool = True, validate=None) -> Inbox:
        """Inbox of another service's key (a pulled channel; see :class:`Inbox`).

        By default the oldest message goes when ``capacity`` are waiting: a queue that is
        full would hold up Zenoh's receiving thread, and with it every other key of this
        process (a latched key read once, flooded with bad frames, stalled a run). Lockstep
        inboxes that need every message and are drained every tick pass ``drop_oldest=False``
        and a larger capacity."""
        spec = self.man.key(service, signal)
        key = self.key(service, signal)
        ib = Inbox(type_name=spec.type, key=key, log=self.log, tick_filter=tick_filter,
                   channel=self.t.channel(key, capacity=capacity, drop_oldest=drop_oldest),
                   validate=validate)
        self.inboxes.append(ib)
        return ib

    def fetch_latched(self, service: str, signal: str, inbox: Inbox, *, timeout: float):
        """A latched message: from the subscription if it came, else by querying for it. The
        inbox is then left to the status thread (see :attr:`Inbox.background`)."""
        if inbox.latest is None:
            self.log.info("waiting for %s/%s", service, signal)
        msg = self._fetch_latched(service, signal, inbox, timeout=timeout)
        if msg is not None:
            self.log.info("got %s/%s", service, signal)
        inbox.background = True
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
        # until close(): see kinopush.sched
        from kinopush.sched import cpu_latency_request, lockstep_scheduling, realtime_scheduling, rt_cpu_latency

        if sc.run.timing == "realtime":
            what, restore_sched = realtime_scheduling(self.service, sc.run.coupling)
            us, why = rt_cpu_latency()
            if us is None:
                lat, release_lat = f"CPU wake-up latency default ({why})", lambda: None
            else:
                lat, release_lat = cpu_latency_request(us)

            def restore() -> None:
                release_lat()
                restore_sched()
            self._restore_sched = restore
            self.log.info("real-time scheduling: %s; %s", what, lat)
        else:
            what, self._restore_sched = lockstep_scheduling(self.service, sc.run.coupling,
                                                            latency_ticks=int(sc.wrench_latency))
            self.log.info("lockstep scheduling: %s", what)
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
                self.interrupt.set()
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

    # -- status thread --------------------------------------------------------------------
    def _housekeeping(self) -> None:
        next_beat = 0.0
        while not self._closed.wait(self.PERIOD):
            if getattr(self.t, "closed", False):  # the run's session is gone: so is this thread
                return
            try:
                for ch, on in self._alive_chs:
                    while (ev := ch.try_recv_keyed()) is not None:
                        on(ev[0], ev[1] == b"+")
                for ch, on in self._status_chs:
                    while (p := ch.try_recv()) is not None:
                        on(ch.key, p)
                if self.stop.is_set():
                    self.interrupt.set()
                now = time.monotonic()
                wake_all = self.interrupt.is_set()
                for ib in self.inboxes:
                    if ib.background:  # (the service's thread is done with it)
                        ib.poll()
                        continue
                    d = ib.deadline
                    if d is not None and (wake_all or now >= d):
                        ib.channel.wake()
                if self._beat_period is not None and not self._final and now >= next_beat:
                    if next_beat:
                        self.status(self._state, "heartbeat")
                    next_beat = now + self._beat_period
            except Exception:  # the status thread must outlive any one bad event
                self.log.exception("status thread")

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
            self.interrupt.set()

    def _on_supervisor_status(self, key: str, payload: bytes) -> None:
        st = self._status_of(key, payload)
        if st is not None and st.state in (DONE, ERROR):
            self.supervisor_status = st
            self.stop.set()
            self.interrupt.set()

    @property
    def dropped(self) -> int:
        return sum(ib.dropped for ib in self.inboxes) + self._status_dropped

    def status(self, state: int, message: str = "", *, tick: int | None = None) -> None:
        if state in (DONE, ERROR):
            self._final = True  # no heartbeat after a final status
        elif self._final:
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
        """Publish the current status every ``period`` s (from the status thread)."""
        self._beat_period = period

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


class FrameLog:
    """A service's frames on its 1 kHz keys, published to recorders in bundles (FrameLog on its
    ``log`` key, see the manifest's ``recorded_in``): a recorder is then woken 100 times a second
    instead of 1,000 times per key, off the tick's path."""

    #: frames per FrameLog
    EVERY = 10

    def __init__(self, ctx: "NodeContext"):
        self.ctx = ctx
        self.frames: list[bytes] = []
        self._msg = ctx.types["FrameLog"]

    def add(self, payload: bytes) -> None:
        self.frames.append(payload)
        if len(self.frames) >= self.EVERY:
            self.flush()

    def flush(self) -> None:
        """Publish what was collected (call before the final status too)."""
        if self.frames:
            frames, self.frames = self.frames, []
            try:
                self.ctx.publish("log", self._msg.make_owned(frames=pack_frames(frames)))
            except Exception:  # the record is best effort; never take the service down
                self.ctx.log.exception("frame log publish failed")


def pause_free_gc():
    """For a tick loop: no cyclic garbage collection from here on (a full collection of a
    service's objects took up to 150 ms; the tick code creates no reference cycles: 0 unreachable
    objects after 4000 ticks). The objects alive now are frozen out of later collections (garbage
    among them waits for the restore). Returns a function that restores the collector's state."""
    was = gc.isenabled()
    gc.freeze()
    gc.disable()

    def restore() -> None:
        gc.unfreeze()
        if was:
            gc.enable()
    return restore


@contextlib.contextmanager
def no_gc_pauses():
    """:func:`pause_free_gc` for the duration of a ``with`` block."""
    restore = pause_free_gc()
    try:
        yield
    finally:
        restore()


def timing_stats(values_s, prefix: str) -> dict:
    """ServiceStatus fields ``{prefix}_median_s``, ``{prefix}_p99_s`` of durations (s)."""
    import numpy as np

    if not len(values_s):
        return {}
    a = np.asarray(values_s)
    return {f"{prefix}_median_s": float(np.median(a)), f"{prefix}_p99_s": float(np.percentile(a, 99))}
