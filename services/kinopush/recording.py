"""Run recordings: MCAP files of every valid message, plus scenario and summary.

Layout of a run directory::

    scenario.toml    the validated scenario (all defaults filled in)
    run.mcap         every valid message: one channel per key (encoding: :data:`ENCODING`,
                     protobuf), Foxglove's 3D channels (/tf, /scene/...: kinopush.viz.foxglove),
                     zstd chunks, the run's metadata ("kinopush.run") and the scenario
                     (attachment "scenario.toml"); at the end the summary (metadata
                     "kinopush.summary", attachment "summary.json")
    summary.json     one-screen summary (sim/wall time, outcomes) with the verdict: ok, reasons

MCAP ``log_time`` is the wall clock (ns since the epoch) when the recorder received (or, in
process, was given) the message, so Foxglove shows the run's date and pace; ``publish_time`` is
the message's simulation time (tick x dt, ns), which the messages carry too (``tick``,
``PlantState.t``): recordings of one scenario compare by it across runners.

Nothing bad is written: :meth:`Recorder.write` checks each frame as a service does (the key's
message type, the codec's checks) and drops, counts and logs a bad one. A recording cut short
(SIGKILL, power loss) keeps every chunk written before the cut: chunks are small and go to the
OS at once, and :func:`read_recording` reads a file without its footer (in file order, no index)
and says how many records it could not read. ``kinopush recover RUN`` (:func:`recover`)
rewrites such a file as a complete one.
"""
from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import queue
import shutil
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from kinopush.protocol import DecodeError, decode, load_manifest, message_types
from kinopush.scenario import Scenario, to_toml

log = logging.getLogger("kinopush.recording")

#: MCAP chunk size, bytes: what a SIGKILL can lose at most (~35 messages of a run).
CHUNK_SIZE = 16 * 1024
RUN_FILES = ("run.mcap", "scenario.toml", "summary.json", "run.mcap.damaged")


class WireEncoding:
    """Messages stored as the wire frames (``kinopush-v1``, protocol/README.md) with the JSON
    Schema of the type: what recordings held before the protobuf encoding (still read)."""

    message_encoding = "kinopush-v1"
    schema_encoding = "jsonschema"

    def schema_name(self, mt) -> str:
        return mt.schema

    def schema_data(self, mt) -> bytes:
        return json.dumps(mt.json_schema()).encode()

    def encode(self, payload: bytes, msg) -> bytes:
        """Bytes to store for a validated frame ``payload`` (decoded: ``msg``)."""
        return payload

    def decode(self, data: bytes, type_name: str | None):
        return decode(data, expected=type_name)


class ProtobufEncoding(WireEncoding):
    """How messages are stored in the MCAP: the one place that knows it (the channel's
    ``message_encoding``, the schema records, the bytes of a message and their decoding).

    Protobuf generated from the manifest (kinopush.protocol.proto), its FileDescriptorSet in each
    schema record: Foxglove and the stock ``mcap`` reader with ``mcap-protobuf-support`` decode
    it with nothing of ours. Exact: doubles keep their bits, so a recorded message equals the wire
    message (tested). A reader picks the decoder by each channel's ``message_encoding``
    (:data:`DECODERS`), so older (``kinopush-v1``) recordings stay readable. Why protobuf and
    not JSON: the same size as the wire frames and 4-5x cheaper to write than JSON
    (``kinopush bench record``)."""

    message_encoding = "protobuf"
    schema_encoding = "protobuf"

    def schema_name(self, mt) -> str:
        from kinopush.protocol.proto import schema_name

        return schema_name(mt.name)

    def schema_data(self, mt) -> bytes:
        from kinopush.protocol.proto import file_descriptor_set

        return file_descriptor_set()

    def encode(self, payload: bytes, msg) -> bytes:
        from kinopush.protocol.proto import to_protobuf

        return to_protobuf(msg)

    def decode(self, data: bytes, type_name: str | None):
        from kinopush.protocol.proto import from_protobuf

        try:
            return from_protobuf(type_name, data)
        except Exception as exc:   # protobuf's DecodeError, a wrong array length, no type
            raise DecodeError("bad_protobuf", f"{type_name}: {exc}") from None


ENCODING = ProtobufEncoding()
#: message_encoding -> decoder of recorded messages (older recordings: the wire frames)
DECODERS = {e.message_encoding: e for e in (ENCODING, WireEncoding())}


class RunDirError(OSError):
    """A run directory that cannot be used. ``kind``: "exists", "busy" or "unwritable"."""

    def __init__(self, message: str, *, kind: str, path: Path):
        super().__init__(message)
        self.kind = kind
        self.path = path


def unique_run_id(name: str, *, now: datetime.datetime | None = None) -> str:
    """``NAME-YYYYmmdd-HHMMSS`` (local time); :func:`claim_run_dir` adds ``-2``, ``-3``... if
    another run took it in the same second."""
    now = now or datetime.datetime.now()
    return f"{name[:48]}-{now:%Y%m%d-%H%M%S}"


@dataclass
class RunDir:
    """A claimed run directory: ``path``, its ``run_id``; holds a lock until :meth:`release`."""

    path: Path
    run_id: str
    _lock_fd: int | None = None

    def release(self) -> None:
        """Unlock; a directory the run wrote nothing into (it failed before starting) goes."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
            try:
                (self.path / ".lock").unlink()
                self.path.rmdir()  # only if empty
            except OSError:
                pass


def claim_run_dir(out: Path, *, name: str, run_id: str | None = None, force: bool = False) -> RunDir:
    """Create and lock the directory of a run under ``out``.

    Without ``run_id``: a unique id from ``name`` (:func:`unique_run_id`), made unique by an
    atomic mkdir, so two runs started at once never share a directory. With ``run_id``: that
    directory; an existing one is an error unless ``force`` (then its run files are replaced).
    A directory another live run holds (its lock) is never taken. Raises :class:`RunDirError`.
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        if run_id is None:
            base = unique_run_id(name)
            for i in range(1, 1000):
                rid = base if i == 1 else f"{base}-{i}"
                try:
                    (out / rid).mkdir()
                    break
                except FileExistsError:
                    continue
            else:
                raise RunDirError(f"no free run directory for {base} in {out}", kind="exists", path=out / base)
        else:
            rid = run_id
            try:
                (out / rid).mkdir()
            except FileExistsError:
                if not force:
                    raise RunDirError(f"run directory {out / rid} exists: pass --force to replace "
                                      f"it, or another --run", kind="exists", path=out / rid) from None
        path = out / rid
        fd = os.open(path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    except RunDirError:
        raise
    except OSError as exc:
        raise RunDirError(f"cannot write the run directory under {out}: {exc.strerror or exc}",
                          kind="unwritable", path=out) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RunDirError(f"run directory {path} is in use by another run", kind="busy", path=path) from None
    if force:
        for f in [*RUN_FILES, *(p.name for p in path.glob("*.log"))]:
            try:
                (path / f).unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                os.close(fd)
                raise RunDirError(f"cannot replace {path / f}: {exc.strerror or exc}",
                                  kind="unwritable", path=path) from None
    return RunDir(path=path, run_id=rid, _lock_fd=fd)


class StopSignals:
    """While active (a context manager; main thread only), SIGINT and SIGTERM do not kill the
    process: they set :attr:`signum` and call ``on_signal``, so a run can stop its services,
    finish its recording and write its summary. The previous handlers come back on exit."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_signal=None):
        self.signum: int | None = None
        self._on_signal = on_signal
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
        if self._on_signal is not None:
            self._on_signal()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
        return False

    def describe(self) -> str:
        """'interrupted (Ctrl-C)' / 'interrupted (SIGTERM)'."""
        sig = signal.Signals(self.signum)
        return f"interrupted ({'Ctrl-C' if sig == signal.SIGINT else sig.name})"


class _WriteThrough:
    """File sink for the MCAP writer: every write goes to the OS at once (no user-space
    buffer), so a killed process loses only the chunk it was building."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        mv = memoryview(data)
        n_all = len(mv)
        while len(mv):
            n = os.write(self._fd, mv)
            mv = mv[n:]
        self._pos += n_all
        return n_all

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kinopush")
    except PackageNotFoundError:
        return "unknown"


class Recorder:
    """Writes one run.mcap. Thread-safe: Zenoh callbacks of several threads may call
    :meth:`write` at once."""

    def __init__(self, run_dir: Path, *, dt: float | None = None, metadata: dict | None = None,
                 chunk_size: int = CHUNK_SIZE, foxglove=None):
        from mcap.writer import CompressionType, Writer

        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.dt = dt
        self._man = load_manifest()
        self._types = message_types()
        self._f = _WriteThrough(self.run_dir / "run.mcap")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="kinopush", library="kinopush")
        #: a kinopush.viz.foxglove.FoxgloveScene: its 3D channels are written beside the messages
        self._fox = foxglove
        self._fox_channels: dict[str, int] = {}
        self._queue = None     # write(): frames for the writer thread (see _enqueue)
        self._writer = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str] | None] = {}
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._t_ns = 0  # sim time of the newest ticked message: the log time of the others
        self.count = 0
        #: key -> frames dropped (malformed, or a key outside the manifest)
        self.dropped: dict[str, int] = {}
        if metadata:
            self._w.add_metadata("kinopush.run", {k: str(v) for k, v in metadata.items()})

    @classmethod
    def create(cls, run_dir: Path, *, scenario: Scenario, metadata: dict | None = None,
               foxglove: bool = True) -> "Recorder":
        """A recorder for ``scenario``: writes scenario.toml and puts the run's metadata and the
        scenario into the MCAP; ``foxglove``: also the Foxglove 3D channels."""
        toml = to_toml(scenario)
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "scenario.toml").write_text(toml)
        md = {"run_id": scenario.run.name, "scenario_source": scenario.source,
              "timing": scenario.run.timing, "dt_s": repr(scenario.plant.dt),
              "duration_s": repr(scenario.run.duration), "seed": scenario.run.seed,
              "wire_version": load_manifest().wire_version, "kinopush_version": _version(),
              "message_encoding": ENCODING.message_encoding,
              "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              **(metadata or {})}
        fox = None
        if foxglove:
            from kinopush.viz.foxglove import FoxgloveScene

            fox = FoxgloveScene.of_scenario(scenario)
        rec = cls(run_dir, dt=scenario.plant.dt, metadata=md, foxglove=fox)
        now = time.time_ns()
        with rec._lock:
            rec._w.add_attachment(create_time=now, log_time=now, name="scenario.toml",
                                  media_type="application/toml", data=toml.encode())
        return rec

    def _channel(self, key: str) -> tuple[int, str] | None:
        """(channel id, type name) of a key of the manifest, None for any other key."""
        if key in self._channels:
            return self._channels[key]
        tname = self._man.type_for_expr(key)
        if tname is None:
            self._channels[key] = None
            return None
        mt = self._types[tname]
        sid = self._schemas.get(tname)
        if sid is None:
            sid = self._w.register_schema(name=ENCODING.schema_name(mt), encoding=ENCODING.schema_encoding,
                                          data=ENCODING.schema_data(mt))
            self._schemas[tname] = sid
        ch = self._w.register_channel(topic=key, message_encoding=ENCODING.message_encoding,
                                      schema_id=sid, metadata={"type": tname, "version": str(mt.version)})
        self._channels[key] = (ch, tname)
        return self._channels[key]

    def drop(self, key: str, why: str) -> None:
        """Count (and log) a bad frame received on ``key`` that is not written (e.g. a FrameLog
        that does not split into frames)."""
        with self._lock:
            self._drop(key, why)

    def _drop(self, key: str, why: str) -> None:
        n = self.dropped.get(key, 0) + 1
        self.dropped[key] = n
        if n <= 10 or n % 1000 == 0:
            log.warning("recorder: dropped bad frame #%d on %s: %s", n, key, why)

    def write(self, key: str, payload: bytes, *, sim_time_s: float | None = None):
        """Check and record a frame received on ``key``. Returns the decoded message, or None
        when the frame was dropped (then counted in :attr:`dropped` and logged).

        The publish time is ``sim_time_s`` if given, else tick x dt for messages with a tick,
        else the newest tick's time; the log time is now (the wall clock). The frame is checked
        here; encoding and writing happen on a writer thread, so a busy recorder never holds up
        the Zenoh thread that calls this (a live run's supervisor lagged 190 ticks behind)."""
        now = time.time_ns()
        with self._lock:
            if self._closed:
                return None
            ch = self._channel(key)
            if ch is None:
                self._drop(key, "not a key of the manifest")
                return None
            try:
                msg = decode(payload, expected=ch[1])
            except DecodeError as exc:
                self._drop(key, str(exc))
                return None
            if self._queue is None:
                self._queue = queue.SimpleQueue()
                self._writer = threading.Thread(target=self._drain, name="recorder", daemon=True)
                self._writer.start()
        self._queue.put((key, ch[0], payload, msg, sim_time_s, now))
        return msg

    def _drain(self) -> None:
        while (item := self._queue.get()) is not None:
            key, ch, payload, msg, sim_time_s, now = item
            data = ENCODING.encode(payload, msg)
            with self._lock:
                self._add(key, ch, data, msg, sim_time_s, now)

    def write_message(self, key: str, msg, *, sim_time_s: float, log_time_ns: int | None = None) -> None:
        """Record a message built in this process (trusted: the in-process runner) at simulation
        time ``sim_time_s`` (s); ``log_time_ns``: when it was given (ns since the epoch), default
        now (a recorder process passes the time its parent gave the message)."""
        data = ENCODING.encode(None, msg)
        with self._lock:
            if self._closed:
                return
            ch = self._channel(key)
            if ch is None:
                raise KeyError(f"{key} is not a key of the manifest")
            self._add(key, ch[0], data, msg, sim_time_s,
                      time.time_ns() if log_time_ns is None else log_time_ns)

    def _fox_channel(self, topic: str) -> int:
        ch = self._fox_channels.get(topic)
        if ch is None:
            from kinopush.viz.foxglove import TOPICS, schema

            name = f"foxglove.{TOPICS[topic]}"
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self._w.register_schema(name=name, encoding="protobuf",
                                                                    data=schema(TOPICS[topic]))
            ch = self._fox_channels[topic] = self._w.register_channel(topic=topic, message_encoding="protobuf",
                                                                      schema_id=sid)
        return ch

    def _add(self, key: str, ch: int, data: bytes, msg, sim_time_s, now: int) -> None:
        if self._closed:
            return
        if sim_time_s is not None:
            t = int(round(sim_time_s * 1e9))
        else:
            tick = getattr(msg, "tick", None)
            if tick is not None and self.dt is not None and msg.TYPE.fields[0].name == "tick":
                t = int(round(tick * self.dt * 1e9))
                self._t_ns = max(self._t_ns, t)
            else:
                t = self._t_ns
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        self._w.add_message(channel_id=ch, log_time=now, publish_time=t, data=data, sequence=seq)
        self.count += 1
        if self._fox is not None:
            for topic, fdata in self._fox.messages_for(msg, now):
                self._w.add_message(channel_id=self._fox_channel(topic), log_time=now, publish_time=t, data=fdata)

    def close(self, *, summary: dict | None = None) -> None:
        """Finish the file (summary as metadata + attachment, indexes, footer) and write
        summary.json. Idempotent."""
        if self._queue is not None and self._writer.is_alive():   # write what was received first
            self._queue.put(None)
            self._writer.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if summary is not None:
                    text = json.dumps(summary, indent=2, default=float)
                    self._w.add_metadata("kinopush.summary", {
                        "ok": str(summary.get("ok")).lower(),
                        "reasons": json.dumps([r.get("code") for r in summary.get("reasons", [])])})
                    self._w.add_attachment(create_time=time.time_ns(), log_time=time.time_ns(),
                                           name="summary.json", media_type="application/json",
                                           data=text.encode())
                self._w.finish()
            finally:
                self._f.close()
        if summary is not None:
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))


# ------------------------------------------------------------------------------ reading
class Recording(dict):
    """``{key: [decoded messages in file order]}`` plus what :func:`read_recording` found:

    - ``unreadable``: records it could not read (a cut-off or corrupt record or chunk, a
      message its decoder rejects);
    - ``complete``: the file ends with its footer (it was closed properly);
    - ``metadata`` (name -> dict) and ``attachments`` (name -> bytes).
    """

    unreadable: int = 0
    complete: bool = False

    def __init__(self):
        super().__init__()
        self.unreadable = 0
        self.complete = False
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}

    @property
    def message_count(self) -> int:
        return sum(map(len, self.values()))


def _mcap_path(path: Path) -> Path:
    p = Path(path)
    return p / "run.mcap" if p.is_dir() else p


def _scan(path: Path):
    """Yield ("header"|"schema"|"channel"|"message"|"metadata"|"attachment"|"footer", record)
    in file order, then ("unreadable", n) with the number of records that could not be read.

    A stream reader, no index: works on a file without a footer and past corrupt chunks
    (their CRC is checked; the outer records still frame them)."""
    from mcap.records import (Attachment, Channel, Chunk, Footer, Header, Message, Metadata,
                              Schema)
    from mcap.stream_reader import StreamReader, breakup_chunk

    kinds = {Header: "header", Schema: "schema", Channel: "channel", Message: "message",
             Metadata: "metadata", Attachment: "attachment", Footer: "footer"}
    bad = 0
    p = _mcap_path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=False)
        end = 0
        try:
            for rec in reader.records:
                end = f.tell()
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception:
                        bad += 1
                        continue
                    for r in inner:
                        k = kinds.get(type(r))
                        if k:
                            yield k, r
                    continue
                k = kinds.get(type(rec))
                if k:
                    yield k, rec
        except Exception:  # a cut-off or corrupt record: nothing after it can be framed
            if size > end:
                bad += 1
    yield "unreadable", bad


#: :func:`_decoded` of a message on a channel that holds no kinopush type (the Foxglove 3D
#: channels the recorder writes beside the messages): readable, not ours to decode
FOREIGN = object()


def _decoded(r, channels: dict):
    """The message of an MCAP message record, decoded by its channel's encoding; None if it
    has no known channel or decoder, or the decoder rejects it; :data:`FOREIGN` for a channel
    without a kinopush type."""
    ch = channels.get(r.channel_id)
    if ch is not None and "type" not in ch.metadata:
        return FOREIGN
    dec = DECODERS.get(ch.message_encoding) if ch is not None else None
    if dec is None:
        return None
    try:
        return dec.decode(r.data, ch.metadata.get("type"))
    except DecodeError:
        return None


def read_recording(path: Path) -> Recording:
    """Decode every message of a run.mcap (or run directory): ``{key: [messages]}`` in file
    order (a :class:`Recording`: also ``unreadable``, ``complete``, ``metadata``,
    ``attachments``).

    Reads files cut short (no footer, a partial last chunk) up to the cut, and skips what it
    cannot read instead of stopping there.
    """
    out = Recording()
    channels: dict[int, object] = {}
    for kind, r in _scan(path):
        if kind == "channel":
            channels[r.id] = r
        elif kind == "message":
            msg = _decoded(r, channels)
            if msg is None:
                out.unreadable += 1
                continue
            if msg is FOREIGN:
                continue
            out.setdefault(channels[r.channel_id].topic, []).append(msg)
        elif kind == "metadata":
            out.metadata[r.name] = dict(r.metadata)
        elif kind == "attachment":
            out.attachments[r.name] = bytes(r.data)
        elif kind == "footer":
            out.complete = True
        elif kind == "unreadable":
            out.unreadable += r
    return out


@dataclass
class RecoverResult:
    path: Path            #: the rewritten file
    messages: int         #: kinopush messages in it (the Foxglove channels' are kept too)
    unreadable: int       #: records of the damaged file that could not be read (lost)
    was_complete: bool    #: the file was already complete and fully readable: not rewritten
    damaged: Path | None  #: where the damaged original was kept


def recover(path: Path, *, out: Path | None = None) -> RecoverResult:
    """Rewrite a damaged (cut short, corrupt) run.mcap as a complete one, like ``mcap recover``.

    Keeps every record that can be read (schemas, channels, messages whose decoder accepts
    them, metadata, attachments) in file order. Without ``out`` the file is replaced in place
    and the damaged original kept as ``run.mcap.damaged``.
    """
    from mcap.writer import CompressionType, Writer

    src = _mcap_path(path)
    scanned = list(_scan(src))
    unreadable = scanned[-1][1]
    complete = any(k == "footer" for k, _ in scanned)
    if complete and unreadable == 0 and out is None:
        n = sum(1 for k, _ in scanned if k == "message")
        return RecoverResult(path=src, messages=n, unreadable=0, was_complete=True, damaged=None)
    dst = Path(out) if out is not None else src.with_suffix(".mcap.recovering")
    f = _WriteThrough(dst)
    header = next((r for k, r in scanned if k == "header"), None)
    w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    w.start(profile=header.profile if header else "kinopush",
            library=header.library if header else "kinopush")
    schemas: dict[int, object] = {}
    schema_ids: dict[int, int] = {}
    channels: dict[int, object] = {}
    channel_ids: dict[int, int] = {}
    n = 0
    for kind, r in scanned:
        if kind == "schema":
            schemas[r.id] = r
        elif kind == "channel":
            channels[r.id] = r
        elif kind == "message":
            msg = _decoded(r, channels)
            if msg is None:
                unreadable += 1
                continue
            ch = channels[r.channel_id]
            if r.channel_id not in channel_ids:
                sid = 0
                if ch.schema_id in schemas:
                    if ch.schema_id not in schema_ids:
                        s = schemas[ch.schema_id]
                        schema_ids[ch.schema_id] = w.register_schema(name=s.name, encoding=s.encoding,
                                                                     data=s.data)
                    sid = schema_ids[ch.schema_id]
                channel_ids[r.channel_id] = w.register_channel(
                    topic=ch.topic, message_encoding=ch.message_encoding, schema_id=sid,
                    metadata=dict(ch.metadata))
            w.add_message(channel_id=channel_ids[r.channel_id], log_time=r.log_time,
                          publish_time=r.publish_time, data=r.data, sequence=r.sequence)
            n += msg is not FOREIGN
        elif kind == "metadata":
            w.add_metadata(r.name, dict(r.metadata))
        elif kind == "attachment":
            w.add_attachment(create_time=r.create_time, log_time=r.log_time, name=r.name,
                             media_type=r.media_type, data=r.data)
    w.finish()
    f.close()
    damaged = None
    if out is None:
        damaged = src.with_name(src.name + ".damaged")
        shutil.move(src, damaged)
        os.replace(dst, src)
        dst = src
    return RecoverResult(path=dst, messages=n, unreadable=unreadable, was_complete=False,
                         damaged=damaged)
