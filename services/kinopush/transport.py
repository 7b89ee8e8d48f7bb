"""Transports that bind service cores to keys: Zenoh (real) and in-memory (tests).

A transport moves opaque payloads (bytes, encoded by ``kinopush.protocol``) between keys, and
tracks liveliness. Services never import zenoh directly; only :class:`ZenohTransport` does.

Two ways to receive:

* :meth:`Transport.channel`: the consumer's own thread pulls the payloads (``recv`` blocks,
  ``try_recv`` does not). With Zenoh the network thread only pushes the sample into a Rust
  queue: no Python runs per message outside the consumer, one wake-up per message. The hot
  keys (state, joint_cmd, wrench, the recorder's ``**``) use channels.
* :meth:`Transport.subscribe`: a Python callback per message, for rare messages only.

``Channel.wake()`` makes a blocked ``recv`` return None (a sample only this session sees,
marked by an attachment): stop requests and timeouts reach a waiting service that way.
"""
from __future__ import annotations

import json
import logging
import os
import threading
from collections import defaultdict, deque
from typing import Callable

log = logging.getLogger("kinopush.transport")

Callback = Callable[[str, bytes], None]
AliveCallback = Callable[[str, bool], None]


class Channel:
    """Interface of a pulled subscription (see the module docstring). ``recv`` returns None
    when woken; ``try_recv`` returns None when nothing is queued (wake-ups are skipped)."""

    key: str

    def recv(self) -> bytes | None: ...
    def try_recv(self) -> bytes | None: ...
    def try_recv_keyed(self) -> tuple[str, bytes] | None: ...
    def wake(self) -> None: ...
    def close(self) -> None:
        """Undeclare the subscription (nothing may be blocked in ``recv`` on it)."""


class Transport:
    """Interface. ``key`` arguments are concrete key expressions (``kinopush/<run>/...``)."""

    def publish(self, key: str, payload: bytes) -> None: ...
    def subscribe(self, key: str, callback: Callback) -> None: ...
    def channel(self, key: str, *, capacity: int, drop_oldest: bool = False) -> Channel:
        """A pulled subscription of ``key``. ``capacity``: messages held; when full, the
        oldest is dropped (``drop_oldest``, for 'newest wins' real-time consumers) or the
        sender waits (lockstep: nothing may be lost)."""
    def alive_channel(self, pattern: str) -> Channel:
        """Liveliness changes of ``pattern`` as a pulled channel: ``try_recv_keyed`` gives
        ``(key, b"+")`` when a token appears (also for tokens present at declaration) and
        ``(key, b"-")`` when it goes."""
    def declare_alive(self, key: str) -> None: ...
    def watch_alive(self, pattern: str, callback: AliveCallback) -> None: ...
    def serve_latched(self, key: str, get: Callable[[], bytes | None]) -> None: ...
    def fetch_latched(self, key: str, *, timeout: float) -> bytes | None: ...
    def fetch_all(self, selector: str, *, timeout: float) -> list[tuple[str, bytes]]: ...
    def alive_tokens(self, pattern: str, *, timeout: float) -> list[str]: ...
    def close(self) -> None: ...


#: Zenoh's tokio runtimes for every kinopush process (RON, read once, when the process opens its
#: first session; a ZENOH_RUNTIME set by the user wins). One RX worker instead of two: a service
#: receives a few small messages per millisecond, and on 2 cores each extra thread woken per
#: message is a context switch (services/kinopush/RESULTS-cosim.md). Handing every runtime to
#: one worker was tried and stalled a router's links (lease expiry) in one start-up in ten.
ZENOH_RUNTIME = "(rx: (worker_threads: 1))"

#: how long a session tries to reach its router before it gives up, ms (then the command
#: fails naming the endpoint: "router unreachable", exit 7)
CONNECT_TIMEOUT_MS = 3000


class TransportError(RuntimeError):
    """A session that cannot be opened. ``kind``: "listen" (e.g. the port is in use),
    "connect" (no router at the endpoint, or it refused the credentials) or "runtime" (the
    ``ZENOH_RUNTIME`` environment variable is not a runtime configuration); ``endpoint``."""

    def __init__(self, message: str, *, kind: str, endpoint: str | None):
        super().__init__(message)
        self.kind = kind
        self.endpoint = endpoint


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/HOST:PORT``) is reachable from this machine only."""
    import ipaddress

    host = endpoint.split("/", 1)[-1].split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def configure_runtime() -> None:
    """Set :data:`ZENOH_RUNTIME` for this process unless the user set one (an empty value counts
    as unset; call before the first session opens; later calls have no effect on an initialised
    runtime)."""
    if ZENOH_RUNTIME and not os.environ.get("ZENOH_RUNTIME"):
        os.environ["ZENOH_RUNTIME"] = ZENOH_RUNTIME


def zenoh_config(*, mode: str, connect: list[str] | None = None, listen: list[str] | None = None,
                 extra: dict | None = None):
    """A Zenoh config with multicast scouting and shared memory off and explicit endpoints (see
    FACTS); a peer or router listens on loopback unless told otherwise. A session that connects
    tries for CONNECT_TIMEOUT_MS, then fails. ``extra``: more settings, config
    path -> value (e.g. the credentials of kinopush.security).

    (Zenoh's low-latency unicast transport is not used: it lost subscriptions at start-up, see
    services/kinopush/RESULTS-cosim.md.)
    """
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # Zenoh's shared-memory transport sends payloads over 3 KB (FrameLogs, plans, previews)
    # through a pool it sets up lazily: a publisher's first few such puts then blocked for ~5 ms,
    # and every real-time run missed 15-40 deadlines at its start (RESULTS-cosim.md)
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
        conf.insert_json5("connect/exit_on_failure", "true")
    if listen is None and mode != "client":
        listen = ["tcp/127.0.0.1:0"]  # Zenoh's own default is every interface (tcp/[::]:0)
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    for path, value in (extra or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


#: attachment of the wake-up sample (``Channel.wake``)
WAKE = b"kinopush-wake"


class _ZenohChannel(Channel):
    def __init__(self, transport: "ZenohTransport", key: str, sub, *, local_key: str | None):
        self.key = key
        self._t = transport
        self._sub = sub
        self._local_key = local_key  # concrete key that wake() puts to (None: not wakeable)

    def recv(self) -> bytes | None:
        s = self._sub.recv()
        if s.attachment is not None and s.attachment.to_bytes() == WAKE:
            return None
        return s.payload.to_bytes()

    def try_recv(self) -> bytes | None:
        while (s := self._sub.try_recv()) is not None:
            if s.attachment is None or s.attachment.to_bytes() != WAKE:
                return s.payload.to_bytes()
        return None

    def try_recv_keyed(self) -> tuple[str, bytes] | None:
        s = self._sub.try_recv()
        return None if s is None else (str(s.key_expr), s.payload.to_bytes())

    def wake(self) -> None:
        if self._local_key is None:
            raise RuntimeError(f"channel {self.key!r} (a wildcard) cannot be woken")
        self._t._wake(self._local_key)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # already gone with its session
            pass


class _ZenohAliveChannel(Channel):
    def __init__(self, pattern: str, sub, put_kind):
        self.key = pattern
        self._sub = sub
        self._put = put_kind

    def try_recv_keyed(self) -> tuple[str, bytes] | None:
        s = self._sub.try_recv()
        return None if s is None else (str(s.key_expr), b"+" if s.kind == self._put else b"-")


def open_session(*, mode: str, connect: list[str] | None = None, listen: list[str] | None = None,
                 extra: dict | None = None):
    """``zenoh.open`` that fails with a :class:`TransportError` naming the endpoint (or the
    ``ZENOH_RUNTIME`` value Zenoh could not parse)."""
    configure_runtime()
    import zenoh

    try:
        return zenoh.open(zenoh_config(mode=mode, connect=connect, listen=listen, extra=extra))
    except zenoh.ZError as exc:
        text = str(exc)
        if "already in use" in text or "listener" in text:
            ep = ", ".join(listen or [])
            why = "address already in use" if "already in use" in text else text.split(" at /")[0]
            raise TransportError(f"cannot listen on {ep}: {why}", kind="listen", endpoint=ep) from None
        if "connect" in text.lower():
            ep = ", ".join(connect or [])
            hint = ("is it running, and are the credentials right?" if extra and any("auth" in k for k in extra)
                    else "is it running? a secure router also refuses sessions without --secure DIR")
            raise TransportError(f"cannot reach the Zenoh router at {ep} within "
                                 f"{CONNECT_TIMEOUT_MS / 1000:g} s ({hint})",
                                 kind="connect", endpoint=ep) from None
        raise TransportError(f"cannot open a Zenoh session: {text.split(' at /')[0]}",
                             kind="connect", endpoint=None) from None
    except BaseException as exc:
        # Zenoh parses ZENOH_RUNTIME when its first runtime starts and panics on a bad one (a
        # pyo3 PanicException, a BaseException)
        if type(exc).__name__ != "PanicException" or "SpannedError" not in str(exc):
            raise
        raise TransportError(
            f"ZENOH_RUNTIME={os.environ.get('ZENOH_RUNTIME', '')!r} is not a Zenoh runtime "
            f"configuration (RON, e.g. {ZENOH_RUNTIME!r}; unset it for kinopush's): "
            f"{str(exc).split('Err` value: ', 1)[-1]}", kind="runtime", endpoint=None) from None


class ZenohTransport(Transport):
    """Zenoh 1.x session (client of a router by default). Publishers are express + reliable +
    blocking congestion control, so lockstep never loses a tick to batching or dropping."""

    def __init__(self, *, connect: list[str] | None = None, mode: str = "client",
                 listen: list[str] | None = None, extra: dict | None = None):
        import zenoh

        self._z = zenoh
        self.session = open_session(mode=mode, connect=connect, listen=listen, extra=extra)
        self._pubs: dict[str, object] = {}
        self._keep: list[object] = []  # subscribers, tokens, queryables must stay referenced
        self._lock = threading.Lock()
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            z = self._z
            with self._lock:  # the main thread and the status thread both publish
                pub = self._pubs.get(key) or self.session.declare_publisher(
                    key, express=True, congestion_control=z.CongestionControl.BLOCK,
                    reliability=z.Reliability.RELIABLE)
                self._pubs[key] = pub
        pub.put(payload)

    def channel(self, key: str, *, capacity: int, drop_oldest: bool = False) -> Channel:
        h = self._z.handlers
        sub = self.session.declare_subscriber(
            key, h.RingChannel(capacity) if drop_oldest else h.FifoChannel(capacity))
        self._keep.append(sub)
        return _ZenohChannel(self, key, sub, local_key=None if "*" in key else key)

    def _wake(self, key: str) -> None:
        # an empty sample delivered to this session's own subscribers only
        self.session.put(key, b"", attachment=WAKE,
                         allowed_destination=self._z.Locality.SESSION_LOCAL)

    def alive_channel(self, pattern: str) -> Channel:
        z = self._z
        sub = self.session.liveliness().declare_subscriber(pattern, z.handlers.FifoChannel(1024),
                                                           history=True)
        self._keep.append(sub)
        return _ZenohAliveChannel(pattern, sub, z.SampleKind.PUT)

    def subscribe(self, key: str, callback: Callback) -> None:
        def _cb(sample):
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a bad message must never kill the session thread
                log.exception("subscriber callback on %s failed", key)
        self._keep.append(self.session.declare_subscriber(key, _cb))

    def declare_alive(self, key: str) -> None:
        self._keep.append(self.session.liveliness().declare_token(key))

    def watch_alive(self, pattern: str, callback: AliveCallback) -> None:
        z = self._z

        def _cb(sample):
            callback(str(sample.key_expr), sample.kind == z.SampleKind.PUT)
        self._keep.append(self.session.liveliness().declare_subscriber(pattern, _cb, history=True))

    def serve_latched(self, key: str, get: Callable[[], bytes | None]) -> None:
        def _q(query):
            payload = get()
            if payload is not None:
                query.reply(key, payload)
        self._keep.append(self.session.declare_queryable(key, _q))

    def fetch_latched(self, key: str, *, timeout: float) -> bytes | None:
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def fetch_all(self, selector: str, *, timeout: float) -> list[tuple[str, bytes]]:
        """Every latched message matching ``selector`` (one reply per queryable)."""
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes())
                for r in self.session.get(selector, timeout=timeout) if r.ok is not None]

    def alive_tokens(self, pattern: str, *, timeout: float) -> list[str]:
        """Keys of the liveliness tokens alive now that match ``pattern``."""
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=timeout)
                      if r.ok is not None)

    def close(self) -> None:
        self.closed = True
        for obj in self._keep:
            try:
                obj.undeclare()
            except Exception:
                pass
        self._keep.clear()
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._pubs.clear()
        try:
            self.session.close()
        except Exception:
            pass


def open_router(*, listen: str, extra: dict | None = None):
    """A Zenoh router session in this process (no zenohd binary needed)."""
    return open_session(mode="router", listen=[listen], extra=extra)


def _match(pattern: str, key: str) -> bool:
    """Zenoh-style match for the wildcards we use: ``*`` (one chunk) and ``**`` (rest)."""
    pp, kk = pattern.split("/"), key.split("/")
    for i, p in enumerate(pp):
        if p == "**":
            return True
        if i >= len(kk) or (p != "*" and p != kk[i]):
            return False
    return len(pp) == len(kk)


class InMemoryBus:
    """A process-local bus shared by :class:`InMemoryTransport` endpoints (fake transport).

    Delivery is synchronous, in subscription order, on the publisher's thread.
    """

    def __init__(self):
        self.subs: list[tuple[str, Callback]] = []
        self.alive: set[str] = set()
        self.alive_watchers: list[tuple[str, AliveCallback]] = []
        self.latched: dict[str, Callable[[], bytes | None]] = {}
        self.lock = threading.RLock()
        self.counts: dict[str, int] = defaultdict(int)


class _MemChannel(Channel):
    """In-memory pulled subscription: a deque and a condition (fake transport)."""

    _WAKE = object()

    def __init__(self, key: str, *, maxlen: int | None):
        self.key = key
        self._q: deque = deque(maxlen=maxlen)
        self._cv = threading.Condition()

    def push(self, key: str, payload) -> None:
        with self._cv:
            self._q.append((key, payload))
            self._cv.notify()

    def recv(self) -> bytes | None:
        with self._cv:
            while not self._q:
                self._cv.wait()
            p = self._q.popleft()[1]
        return None if p is self._WAKE else p

    def try_recv_keyed(self) -> tuple[str, bytes] | None:
        with self._cv:
            while self._q:
                item = self._q.popleft()
                if item[1] is not self._WAKE:
                    return item
        return None

    def try_recv(self) -> bytes | None:
        x = self.try_recv_keyed()
        return None if x is None else x[1]

    def wake(self) -> None:
        self.push(self.key, self._WAKE)

    def close(self) -> None:
        self.closed = True  # (InMemoryTransport.channel stops delivering to it)


class InMemoryTransport(Transport):
    def __init__(self, bus: InMemoryBus):
        self.bus = bus
        self._tokens: list[str] = []

    def channel(self, key: str, *, capacity: int, drop_oldest: bool = False) -> Channel:
        ch = _MemChannel(key, maxlen=capacity if drop_oldest else None)
        self.subscribe(key, lambda k, p: None if getattr(ch, "closed", False) else ch.push(k, p))
        return ch

    def alive_channel(self, pattern: str) -> Channel:
        ch = _MemChannel(pattern, maxlen=None)
        self.watch_alive(pattern, lambda k, up: ch.push(k, b"+" if up else b"-"))
        return ch

    def publish(self, key: str, payload: bytes) -> None:
        with self.bus.lock:
            self.bus.counts[key] += 1
            subs = [cb for pat, cb in self.bus.subs if _match(pat, key)]
        for cb in subs:
            cb(key, payload)

    def subscribe(self, key: str, callback: Callback) -> None:
        with self.bus.lock:
            self.bus.subs.append((key, callback))

    def declare_alive(self, key: str) -> None:
        with self.bus.lock:
            self.bus.alive.add(key)
            self._tokens.append(key)
            watchers = [cb for pat, cb in self.bus.alive_watchers if _match(pat, key)]
        for cb in watchers:
            cb(key, True)

    def watch_alive(self, pattern: str, callback: AliveCallback) -> None:
        with self.bus.lock:
            self.bus.alive_watchers.append((pattern, callback))
            present = [k for k in self.bus.alive if _match(pattern, k)]
        for k in present:
            callback(k, True)

    def serve_latched(self, key: str, get: Callable[[], bytes | None]) -> None:
        with self.bus.lock:
            self.bus.latched[key] = get

    def fetch_latched(self, key: str, *, timeout: float) -> bytes | None:
        with self.bus.lock:
            get = self.bus.latched.get(key)
        return get() if get else None

    def fetch_all(self, selector: str, *, timeout: float) -> list[tuple[str, bytes]]:
        with self.bus.lock:
            gets = [(k, g) for k, g in self.bus.latched.items() if _match(selector, k)]
        return [(k, p) for k, g in gets for p in [g()] if p is not None]

    def alive_tokens(self, pattern: str, *, timeout: float) -> list[str]:
        with self.bus.lock:
            return sorted(k for k in self.bus.alive if _match(pattern, k))

    def close(self) -> None:
        with self.bus.lock:
            for k in self._tokens:
                self.bus.alive.discard(k)
            watchers = list(self.bus.alive_watchers)
        for k in self._tokens:
            for pat, cb in watchers:
                if _match(pat, k):
                    cb(k, False)
        self._tokens.clear()
