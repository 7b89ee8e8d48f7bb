"""A run's :class:`~kinopush.recording.Recorder` in a child process: recording off the tick loop.

The in-process runner (:func:`kinopush.runner.run_inprocess`) hands every message to
:meth:`RecorderProcess.write_message`, which keeps only its wire frame (``msg.encode()``: the
codec is exact), its key, its simulation time and the wall clock: a few microseconds. Batches
of them go through a socket pair to a child process (``sys.executable``: a clean interpreter,
nothing of the parent's threads or MuJoCo state, and unlike multiprocessing's spawn it does not
re-run the parent's main script) that decodes each frame and writes it with
:meth:`Recorder.write_message` exactly as the runner would have in its own process: the same
channels, publish and log times, sequence numbers and Foxglove channels, in the order given.
The costly part (protobuf encoding, the MCAP writer with zstd, the Foxglove scene) runs on
another core.

A feeder thread of the parent does the sending (pickling a batch, writing the pipe: blocking when
the child is behind, or still starting), so the tick loop only appends to a list. Failures are
never silent: a child that died (killed, an exception) is found at the next batch or at
:meth:`RecorderProcess.close`, which raise :class:`RecorderProcessError` naming the run
directory, the child's exit code and its exception; its file then has no footer (read_recording:
``complete`` False) and no summary.json. The child runs in its own session and ignores SIGINT,
so a Ctrl-C in the terminal reaches only the parent, which stops the run and closes the
recording; a parent that vanishes closes the pipe, and the child finishes the file with what it
was sent (no summary: the run did not end).
"""
from __future__ import annotations

import datetime
import logging
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path

from kinopush.scenario import Scenario

log = logging.getLogger("kinopush.recording")

#: messages per batch sent to the child (~30 ticks of a push run): what a parent killed by
#: SIGKILL loses while the child keeps up
BATCH = 64
#: batches the parent holds while the child is behind (e.g. still starting); then
#: write_message blocks (bounded memory)
MAX_BATCHES = 256
#: s, how long a failed child may take to exit before its exit code is read
EXIT_TIMEOUT_S = 10.0
#: s, how long :meth:`RecorderProcess.close` waits for the child to take the last batches and
#: finish the file (it writes a full queue in a few seconds); then it is killed and reported
CLOSE_TIMEOUT_S = 120.0


class RecorderProcessError(RuntimeError):
    """The recorder process failed: the recording of ``run_dir`` is incomplete."""

    def __init__(self, message: str, *, run_dir: Path, exitcode: int | None):
        super().__init__(message)
        self.run_dir = run_dir
        self.exitcode = exitcode


class RecorderProcess:
    """What :meth:`Recorder.create` makes, in a child process; :meth:`write_message` and
    :meth:`close` as the Recorder's. One thread (the runner's) writes."""

    def __init__(self, run_dir: Path, *, scenario: Scenario, metadata: dict | None = None,
                 batch: int = BATCH, close_timeout_s: float = CLOSE_TIMEOUT_S):
        self.run_dir = Path(run_dir)
        # an unusable directory fails here, before the run, as with the Recorder
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # the start is stamped here: the parent logs messages before the child is up
        md = {"started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              **(metadata or {})}
        ours, theirs = socket.socketpair()
        try:
            with _sigint_ignored():   # inherited through exec: no window before _serve ignores it
                self._proc = subprocess.Popen(
                    [sys.executable, "-c", _BOOT, str(Path(__file__).resolve().parents[1]),
                     str(theirs.fileno())],
                    pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, start_new_session=True)
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()   # the child's end lives in the child only: its exit closes the pipe
        self._conn = Connection(ours.detach())
        self._batch = batch
        self._close_timeout_s = float(close_timeout_s)
        self._buf: list = []
        self._queue: queue.Queue = queue.Queue(maxsize=MAX_BATCHES)
        self._queue.put((str(self.run_dir), scenario, md))   # the child's first item: its Recorder
        self._failure: RecorderProcessError | None = None
        self._closed = False
        #: messages written, known after :meth:`close`
        self.count = 0
        self._feeder = threading.Thread(target=self._feed, name="recorder-feed", daemon=True)
        self._feeder.start()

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
        buf = self._buf
        buf.append((key, msg.encode(), sim_time_s, time.time_ns()))
        if len(buf) >= self._batch:
            if self._failure is not None:
                raise self._failure
            self._queue.put(buf)
            self._buf = []

    def _feed(self) -> None:
        while (batch := self._queue.get()) is not None:
            if self._failure is None:
                try:
                    self._conn.send(batch)
                except OSError:   # the child closed its end: it died
                    self._failure = self._failed()
                except Exception as exc:   # not sendable: stop the child, its file unfinished
                    self._proc.kill()
                    self._failure = self._failed(("error", f"cannot send to it: {type(exc).__name__}: {exc}"))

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
        """Send what is left and ``summary``; wait until the child has written everything,
        finished the file and written summary.json (as :meth:`Recorder.close`), and exited.
        Raises :class:`RecorderProcessError` if it failed, or did not finish within
        ``close_timeout_s`` (then it is killed). Idempotent."""
        if self._closed:
            if self._failure is not None:
                raise self._failure
            return
        self._closed = True
        try:
            if self._buf:
                self._queue.put(self._buf)
                self._buf = []
            self._queue.put(None)
            deadline = time.monotonic() + self._close_timeout_s
            self._feeder.join(self._close_timeout_s)
            stuck = self._feeder.is_alive()   # a child alive but not reading: the send blocks
            if stuck:
                self._proc.kill()   # (the blocked send then fails: the feeder ends)
                self._feeder.join()
                self._failure = self._failed(("error", "it did not take the last batches within "
                                                       f"{self._close_timeout_s:g} s (killed)"))
            if self._failure is None:
                reply = None
                try:
                    if not stuck:
                        self._conn.send(("close", summary))
                        if self._conn.poll(max(0.0, deadline - time.monotonic())):
                            reply = self._conn.recv()   # EOFError: it died
                        else:
                            stuck = True
                except (OSError, EOFError):
                    pass
                if stuck:
                    self._proc.kill()
                    reply = ("error", f"it did not finish the file within {self._close_timeout_s:g} s "
                                      "(killed)")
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
        if self._failure is not None:
            raise self._failure


#: the child's main: this kinopush importable (its directory on the path, if the parent put it
#: there itself), then :func:`_serve` on the inherited socket
_BOOT = ("import sys\n"
         "root, fd = sys.argv[1], int(sys.argv[2])\n"
         "if root not in sys.path:\n"
         "    sys.path.insert(0, root)\n"
         "from multiprocessing.connection import Connection\n"
         "from kinopush.recorder_process import _serve\n"
         "_serve(Connection(fd))\n")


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


def _serve(conn: Connection) -> None:
    """The child: receives (run_dir, scenario, metadata), then writes the batches it receives
    until ("close", summary), or until the parent is gone (then the file is finished with what it
    was sent, without a summary)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent decides when the recording ends
    from kinopush.protocol import decode, load_manifest
    from kinopush.recording import Recorder

    run_dir = "?"
    try:
        run_dir, scenario, metadata = conn.recv()
        rec = Recorder.create(Path(run_dir), scenario=scenario, metadata=metadata)
        man = load_manifest()
        types: dict[str, str] = {}
        summary = None
        while True:
            try:
                item = conn.recv()
            except EOFError:
                break
            if isinstance(item, tuple):   # ("close", summary)
                summary = item[1]
                break
            for key, data, sim_time_s, log_time_ns in item:
                tname = types.get(key)
                if tname is None:
                    tname = man.type_for_expr(key)
                    if tname is None:
                        raise KeyError(f"{key} is not a key of the manifest")
                    types[key] = tname
                rec.write_message(key, decode(data, expected=tname), sim_time_s=sim_time_s,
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
