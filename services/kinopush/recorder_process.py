"""A run's :class:`~kinopush.recording.Recorder` in a child process: recording off the tick loop.

The in-process runner (:func:`kinopush.runner.run_inprocess`) hands every message to
:meth:`RecorderProcess.write_message`, which copies its wire frame (``msg.encode()``: the codec
is exact), its key, its simulation time and the wall clock into a ring buffer in memory shared
with a child process: a few microseconds, and no system call. The child (``sys.executable``: a
clean interpreter, nothing of the parent's threads or MuJoCo state, and unlike multiprocessing's
spawn it does not re-run the parent's main script) takes the records from the ring, decodes each
frame and writes it with :meth:`Recorder.write_message` exactly as the runner would have in its
own process: the same channels, publish and log times, sequence numbers and Foxglove channels, in
the order given. The costly part (protobuf encoding, the MCAP writer with zstd, the Foxglove
scene) runs on another core.

The ring (:class:`Ring`) has one writer (the parent's tick loop) and one reader (the child), and
no lock. Each record carries its position in the stream and a CRC-32 of its bytes, so a reader
that sees the writer's stores out of order (a weakly ordered CPU; not x86) waits for the record
instead of taking a torn one, and a record that stays torn is an error, never silent. When the
ring is full (the child still starting, or behind), the writer waits for room.

A socket pair carries the rest: the recorder's arguments to the child, ``("close", summary,
end)`` to it, and its answer ``("ok", count)`` or ``("error", text)``. Failures are never silent:
a child that died (killed, an exception) is found within :data:`CHECK_EVERY` messages, while
waiting for room, or at :meth:`RecorderProcess.close`, which raise
:class:`RecorderProcessError` naming the run directory, the child's exit code and its exception;
its file then has no footer (read_recording: ``complete`` False) and no summary.json. The child
runs in its own session and ignores SIGINT, so a Ctrl-C in the terminal reaches only the parent,
which stops the run and closes the recording; a parent that vanishes closes the socket, and the
child finishes the file with every record the parent completed (no summary: the run did not
end).
"""
from __future__ import annotations

import datetime
import logging
import mmap
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from multiprocessing.connection import Connection
from pathlib import Path

from kinopush.scenario import Scenario

log = logging.getLogger("kinopush.recording")

#: bytes of the ring's data area (~1.4 kB a tick in a push run: ~6,000 ticks, more than the
#: child's start-up at the loop's speed, so a child that is still starting does not hold it up)
RING_BYTES = 8 << 20
#: the parent looks for a dead child once every this many messages (a waitpid: about a
#: microsecond)
CHECK_EVERY = 64
#: s, how often the child looks at the ring and at the socket when the ring is empty
POLL_S = 0.005
#: s, how long the parent waits for the child to make room in a full ring before it kills it
#: and reports it (the child writes a full ring in a few seconds)
STALL_TIMEOUT_S = 120.0
#: s, how long a failed child may take to exit before its exit code is read
EXIT_TIMEOUT_S = 10.0
#: s, how long :meth:`RecorderProcess.close` waits for the child to take the last records and
#: finish the file; then it is killed and reported
CLOSE_TIMEOUT_S = 120.0


class RecorderProcessError(RuntimeError):
    """The recorder process failed: the recording of ``run_dir`` is incomplete."""

    def __init__(self, message: str, *, run_dir: Path, exitcode: int | None):
        super().__init__(message)
        self.run_dir = run_dir
        self.exitcode = exitcode


class RingError(RuntimeError):
    """A record in the ring stayed unreadable (torn, or not at its position): ``position`` is its
    byte offset in the stream."""

    def __init__(self, message: str, *, position: int):
        super().__init__(message)
        self.position = position


def _seed(pos: int) -> int:
    """The CRC's start value for a record at stream byte ``pos``: an old record left at the same
    place in the ring does not check out at the new position."""
    return (pos ^ (pos >> 32)) & 0xFFFFFFFF


class Ring:
    """A single-writer, single-reader byte ring over ``buf`` (a shared mmap of
    ``Ring.size(capacity)`` bytes), without locks.

    Layout (little-endian): the writer's stream position ``head`` (u64) at byte 64, the reader's
    ``tail`` (u64) at byte 128, each alone in its cache line; the data area of ``capacity`` bytes
    from byte 4096. Positions count bytes of the stream since the start and never wrap; a record
    sits at ``position % capacity``, 16-byte aligned (so a wrap marker always fits): ``n`` (u32, its body's length), ``crc`` (u32,
    CRC-32 of the body, seeded with the position), ``position`` (u64), then the body. A record
    that would cross the end of the data area is preceded by a wrap marker (``n`` = 0xFFFFFFFF)
    and starts at the beginning. The writer stores a record, then ``head``; the reader checks a
    record's position and CRC before it takes it, then stores ``tail``.
    """

    HEAD = 64
    TAIL = 128
    DATA = 4096
    _U64 = struct.Struct("<Q")
    _REC = struct.Struct("<IIQ")
    _WRAP = 0xFFFFFFFF

    def __init__(self, buf, capacity: int, *, retry_s: float = 1.0):
        if capacity < 4096 or capacity % 16:
            raise ValueError(f"capacity: {capacity} bytes; it must be a multiple of 16, >= 4096")
        if len(buf) < self.size(capacity):
            raise ValueError(f"buffer: {len(buf)} bytes; a ring of {capacity} needs {self.size(capacity)}")
        self.buf = buf
        self.capacity = capacity
        #: s, how long the reader waits for a record that does not check out before
        #: :class:`RingError`
        self.retry_s = retry_s
        self._head = self._U64.unpack_from(buf, self.HEAD)[0]   # the writer's (or last seen)
        self._tail = self._U64.unpack_from(buf, self.TAIL)[0]   # the reader's (or last seen)
        self._torn_since: float | None = None

    @staticmethod
    def size(capacity: int) -> int:
        """Bytes of shared memory a ring of ``capacity`` needs."""
        return Ring.DATA + capacity

    # -- writer --------------------------------------------------------------------------------
    def put(self, body: bytes) -> bool:
        """Append one record of ``body``; False (nothing written) if the ring has no room for it
        yet."""
        n = len(body)
        need = (self._REC.size + n + 15) & ~15
        cap = self.capacity
        if need > cap:
            raise ValueError(f"record: {n} bytes; a ring of {cap} bytes takes at most "
                             f"{cap - self._REC.size}")
        buf = self.buf
        while True:
            head = self._head
            off = head % cap
            to_end = cap - off
            step = need if need <= to_end else to_end   # the record, or first the wrap marker
            if cap - (head - self._tail) < step:
                self._tail = self._U64.unpack_from(buf, self.TAIL)[0]
                if cap - (head - self._tail) < step:
                    return False
            at = self.DATA + off
            if step == need:
                start = at + self._REC.size
                buf[start:start + n] = body
                self._REC.pack_into(buf, at, n, zlib.crc32(body, _seed(head)), head)
                self._head = head + need
                self._U64.pack_into(buf, self.HEAD, self._head)
                return True
            self._REC.pack_into(buf, at, self._WRAP, zlib.crc32(b"wrap", _seed(head)), head)
            self._head = head + to_end
            self._U64.pack_into(buf, self.HEAD, self._head)

    @property
    def head(self) -> int:
        """The writer's stream position: bytes written."""
        return self._head

    # -- reader --------------------------------------------------------------------------------
    def get(self) -> bytes | None:
        """The next record's body, or None if there is none yet. Raises :class:`RingError` if a
        record written (below ``head``) does not check out for ``retry_s``."""
        buf, cap = self.buf, self.capacity
        while True:
            tail = self._tail
            if tail == self._U64.unpack_from(buf, self.HEAD)[0]:
                return None
            off = tail % cap
            at = self.DATA + off
            n, crc, pos = self._REC.unpack_from(buf, at)
            body = None
            if pos == tail:
                if n == self._WRAP:
                    if crc == zlib.crc32(b"wrap", _seed(pos)):
                        self._advance(tail + cap - off)
                        continue
                elif n <= cap - off - self._REC.size:
                    body = bytes(buf[at + self._REC.size:at + self._REC.size + n])
                    if zlib.crc32(body, _seed(pos)) != crc:
                        body = None
            if body is not None:
                self._advance(tail + ((self._REC.size + n + 15) & ~15))
                return body
            # not (yet) what the writer stored: its stores reach this CPU out of order
            now = time.monotonic()
            if self._torn_since is None:
                self._torn_since = now
            elif now - self._torn_since >= self.retry_s:
                raise RingError(f"the record at stream byte {tail} of the recorder's ring stayed "
                                f"unreadable for {self.retry_s:g} s (length {n}, position field "
                                f"{pos})", position=tail)
            return None

    def _advance(self, tail: int) -> None:
        self._torn_since = None
        self._tail = tail
        self._U64.pack_into(self.buf, self.TAIL, tail)

    @property
    def tail(self) -> int:
        """The reader's stream position: bytes taken."""
        return self._tail

    def head_now(self) -> int:
        """The writer's stream position as stored in the shared memory now."""
        return self._U64.unpack_from(self.buf, self.HEAD)[0]


def _shared_memory(nbytes: int) -> int:
    """A file descriptor of ``nbytes`` of zeroed memory a child can map (memfd where there is one,
    else an unlinked temporary file)."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("kinopush-recorder", os.MFD_CLOEXEC)
    else:
        f = tempfile.TemporaryFile()
        fd = os.dup(f.fileno())
        f.close()
    try:
        os.ftruncate(fd, nbytes)
    except BaseException:
        os.close(fd)
        raise
    return fd


#: a record's body: simulation time (s), log time (ns), key length, then the key (UTF-8) and
#: the message's wire frame
_BODY = struct.Struct("<dqH")


class RecorderProcess:
    """What :meth:`Recorder.create` makes, in a child process; :meth:`write_message` and
    :meth:`close` as the Recorder's. One thread (the runner's) writes."""

    def __init__(self, run_dir: Path, *, scenario: Scenario, metadata: dict | None = None,
                 ring_bytes: int = RING_BYTES, close_timeout_s: float = CLOSE_TIMEOUT_S,
                 stall_timeout_s: float = STALL_TIMEOUT_S):
        self.run_dir = Path(run_dir)
        # an unusable directory fails here, before the run, as with the Recorder
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # the start is stamped here: the parent logs messages before the child is up
        md = {"started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              **(metadata or {})}
        size = Ring.size(ring_bytes)
        fd = _shared_memory(size)
        try:
            self._mem = mmap.mmap(fd, size)
            self._ring = Ring(self._mem, ring_bytes)
            ours, theirs = socket.socketpair()
            try:
                with _sigint_ignored():   # inherited through exec: no window before _serve ignores it
                    self._proc = subprocess.Popen(
                        [sys.executable, "-c", _BOOT, str(Path(__file__).resolve().parents[1]),
                         str(theirs.fileno()), str(fd), str(ring_bytes)],
                        pass_fds=[theirs.fileno(), fd], stdin=subprocess.DEVNULL, start_new_session=True)
            except BaseException:
                ours.close()
                raise
            finally:
                theirs.close()   # the child's end lives in the child only: its exit closes the socket
        finally:
            os.close(fd)   # the mapping keeps the memory
        self._conn = Connection(ours.detach())
        self._close_timeout_s = float(close_timeout_s)
        self._stall_timeout_s = float(stall_timeout_s)
        self._keys: dict[str, bytes] = {}
        self._until_check = CHECK_EVERY
        self._failure: RecorderProcessError | None = None
        self._closed = False
        #: messages written, known after :meth:`close`
        self.count = 0
        try:
            self._conn.send((str(self.run_dir), scenario, md))   # the child's Recorder
        except OSError:
            self._failure = self._failed()

    @classmethod
    def create(cls, run_dir: Path, *, scenario: Scenario, metadata: dict | None = None) -> "RecorderProcess":
        """A recorder process writing what ``Recorder.create(run_dir, scenario=scenario,
        metadata=metadata)`` would (scenario.toml, the run's metadata, Foxglove channels)."""
        return cls(run_dir, scenario=scenario, metadata=metadata)

    @property
    def pid(self) -> int:
        """Process id of the child."""
        return self._proc.pid

    def write_message(self, key: str, msg, *, sim_time_s: float) -> None:
        """Record ``msg`` on ``key`` at simulation time ``sim_time_s`` (s), logged now (wall
        clock). Raises :class:`RecorderProcessError` once the child is found dead."""
        if self._closed:
            return
        if self._failure is not None:
            raise self._failure
        kb = self._keys.get(key)
        if kb is None:
            kb = self._keys[key] = key.encode()
        body = b"".join((_BODY.pack(sim_time_s, time.time_ns(), len(kb)), kb, msg.encode()))
        if not self._ring.put(body):
            self._wait_for_room(body)
        self._until_check -= 1
        if self._until_check <= 0:
            self._until_check = CHECK_EVERY
            if self._proc.poll() is not None:
                self._failure = self._failed()
                raise self._failure

    def _wait_for_room(self, body: bytes) -> None:
        """Write the record of ``body`` once the child has taken enough of a full ring; raise if
        it died, or took nothing for ``stall_timeout_s`` (then it is killed)."""
        tail, since = self._ring.tail, time.monotonic()
        while not self._ring.put(body):
            if self._proc.poll() is not None:
                self._failure = self._failed()
                raise self._failure
            if self._ring.tail != tail:
                tail, since = self._ring.tail, time.monotonic()
            elif time.monotonic() - since > self._stall_timeout_s:
                self._proc.kill()
                self._failure = self._failed(("error", "it took nothing from a full ring for "
                                                       f"{self._stall_timeout_s:g} s (killed)"))
                raise self._failure
            time.sleep(POLL_S / 5)

    def _failed(self, reply=None) -> RecorderProcessError:
        """The error of a child that failed; reads its report (("error", text)) if it sent one."""
        try:
            if reply is None and self._conn.poll(0):
                reply = self._conn.recv()
        except (OSError, EOFError):
            pass
        try:
            code = self._proc.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            code = None
        how = (f"killed by {signal.Signals(-code).name}" if code is not None and code < 0
               else f"exit code {code}" if code is not None else "did not exit")
        text = reply[1] if isinstance(reply, tuple) and reply[0] == "error" else "no error reported"
        return RecorderProcessError(f"recorder process of {self.run_dir} failed ({how}): {text}; "
                                    f"the recording is incomplete", run_dir=self.run_dir, exitcode=code)

    def close(self, *, summary: dict | None = None) -> None:
        """Send ``summary``; wait until the child has taken every record, finished the file and
        written summary.json (as :meth:`Recorder.close`), and exited. Raises
        :class:`RecorderProcessError` if it failed, or did not finish within ``close_timeout_s``
        (then it is killed). Idempotent."""
        if self._closed:
            if self._failure is not None:
                raise self._failure
            return
        self._closed = True
        try:
            if self._failure is None:
                reply = None
                try:
                    self._conn.send(("close", summary, self._ring.head))
                    if self._conn.poll(self._close_timeout_s):
                        reply = self._conn.recv()   # EOFError: it died
                    else:
                        self._proc.kill()
                        reply = ("error", f"it did not finish the file within {self._close_timeout_s:g} s "
                                          "(killed)")
                except (OSError, EOFError):
                    pass
                ok = isinstance(reply, tuple) and reply[0] == "ok"
                if ok:
                    self.count = reply[1]
                    try:
                        ok = self._proc.wait(timeout=EXIT_TIMEOUT_S) == 0
                    except subprocess.TimeoutExpired:
                        ok = False
                if not ok:
                    self._failure = self._failed(reply)
        finally:
            self._conn.close()   # a child still waiting sees the end and exits
            self._mem.close()
        if self._failure is not None:
            raise self._failure


#: the child's main: this kinopush importable (its directory on the path, if the parent put it
#: there itself), then :func:`_serve` on the inherited socket and shared memory
_BOOT = ("import sys\n"
         "root, fd, mem, cap = sys.argv[1], *map(int, sys.argv[2:5])\n"
         "if root not in sys.path:\n"
         "    sys.path.insert(0, root)\n"
         "from multiprocessing.connection import Connection\n"
         "from kinopush.recorder_process import _serve\n"
         "_serve(Connection(fd), mem, cap)\n")


class _sigint_ignored:
    """SIGINT ignored in the block (main thread only; elsewhere a no-op)."""

    def __enter__(self):
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, signal.SIG_IGN)

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _serve(conn: Connection, mem_fd: int, capacity: int) -> None:
    """The child: receives (run_dir, scenario, metadata), then writes the ring's records until
    ("close", summary, end) and the records up to ``end``, or until the parent is gone (then the
    file is finished with every record it completed, without a summary)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent decides when the recording ends
    from kinopush.protocol import decode, load_manifest
    from kinopush.recording import Recorder

    run_dir = "?"
    try:
        size = Ring.size(capacity)
        mem = mmap.mmap(mem_fd, size)
        os.close(mem_fd)
        ring = Ring(mem, capacity)
        run_dir, scenario, metadata = conn.recv()
        rec = Recorder.create(Path(run_dir), scenario=scenario, metadata=metadata)
        man = load_manifest()
        types: dict[str, str] = {}
        hdr = _BODY.size
        summary, end = None, None   # end: the stream position the parent closed at
        while True:
            body = ring.get()
            if body is None:
                if end is not None and ring.tail >= end:
                    break
                try:
                    if end is None and conn.poll(POLL_S):
                        item = conn.recv()   # ("close", summary, end)
                        summary, end = item[1], item[2]
                except EOFError:   # the parent is gone: its last complete record is below head
                    end = ring.head_now()
                continue
            sim_time_s, log_time_ns, klen = _BODY.unpack_from(body)
            key = body[hdr:hdr + klen].decode()
            tname = types.get(key)
            if tname is None:
                tname = man.type_for_expr(key)
                if tname is None:
                    raise KeyError(f"{key} is not a key of the manifest")
                types[key] = tname
            rec.write_message(key, decode(body[hdr + klen:], expected=tname), sim_time_s=sim_time_s,
                              log_time_ns=log_time_ns)
        rec.close(summary=summary)
    except BaseException as exc:   # reported to the parent; the file keeps no footer
        log.exception("recorder process of %s failed", run_dir)
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except OSError:
            pass
        sys.exit(1)
    try:
        conn.send(("ok", rec.count))
    except OSError:
        pass
