"""Run recordings: MCAP files of every published message, plus scenario and summary.

Layout of a run directory::

    scenario.toml    the validated scenario (all defaults filled in)
    run.mcap         every message: one channel per key, protobuf (:data:`ENCODING`), and the
                     Foxglove 3D channels (/tf, /scene/...: kinopush.viz.foxglove); zstd chunks
    summary.json     one-screen summary (sim/wall time, real-time factor, outcomes)

MCAP ``log_time`` is the wall clock (ns since the epoch) when the recorder wrote the message;
``publish_time`` is the simulation time of the message (tick x dt, ns), which the messages also
carry (``tick``, ``PlantState.t``). A recording cut short (crash, kill -9) stays readable up to
its last written chunk: :func:`read_recording` scans without the summary section.
"""
from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path

from kinopush.protocol import DecodeError, decode, load_manifest, message_types
from kinopush.scenario import Scenario, to_toml


class WireEncoding:
    """Messages stored as the wire frames (``kinopush-v1``, protocol/README.md) with the JSON
    Schema of the type: what recordings held before the protobuf encoding (still read)."""

    message_encoding = "kinopush-v1"
    schema_encoding = "jsonschema"

    def schema_name(self, mt) -> str:
        return mt.schema

    def schema_data(self, mt) -> bytes:
        return json.dumps(mt.json_schema()).encode()

    def encode(self, msg, payload: bytes | None = None) -> bytes:
        """Bytes to store for ``msg`` (``payload``: its wire frame, if at hand)."""
        return payload if payload is not None else msg.encode()

    def decode(self, data: bytes, type_name: str | None):
        return decode(data, expected=type_name)


class ProtobufEncoding(WireEncoding):
    """Messages stored as protobuf generated from the manifest (kinopush.protocol.proto), the
    FileDescriptorSet in each schema record: Foxglove and the stock ``mcap`` reader with
    ``mcap-protobuf-support`` decode them with nothing of ours. Exact: doubles keep their bits,
    so a recorded message equals the wire message (tested). The one place that knows how
    messages are stored: the recorder writes through :data:`ENCODING`, readers pick the decoder
    by each channel's ``message_encoding`` (:data:`DECODERS`)."""

    message_encoding = "protobuf"
    schema_encoding = "protobuf"

    def schema_name(self, mt) -> str:
        from kinopush.protocol.proto import schema_name

        return schema_name(mt.name)

    def schema_data(self, mt) -> bytes:
        from kinopush.protocol.proto import file_descriptor_set

        return file_descriptor_set()

    def encode(self, msg, payload: bytes | None = None) -> bytes:
        from kinopush.protocol.proto import to_protobuf

        return to_protobuf(msg)

    def decode(self, data: bytes, type_name: str | None):
        from kinopush.protocol.proto import from_protobuf

        try:
            return from_protobuf(type_name, data)
        except Exception as exc:   # protobuf's DecodeError, a wrong array length
            raise DecodeError("bad_protobuf", f"{type_name}: {exc}") from None


ENCODING = ProtobufEncoding()
#: message_encoding -> decoder of recorded messages (older recordings: the wire frames)
DECODERS = {e.message_encoding: e for e in (ENCODING, WireEncoding())}
MESSAGE_ENCODING = ENCODING.message_encoding


class Recorder:
    """Writes one run.mcap (thread-safe). ``foxglove``: a :class:`kinopush.viz.foxglove.FoxgloveScene`
    whose 3D channels are written beside the messages (see :meth:`create`)."""

    def __init__(self, run_dir: Path, *, foxglove=None):
        from mcap.writer import CompressionType, Writer

        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._f = open(self.run_dir / "run.mcap", "wb")
        # Small zstd chunks: an interrupted run loses at most ~64 KiB of messages.
        self._w = Writer(self._f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="kinopush", library="kinopush")
        self._fox = foxglove
        self._fox_channels: dict[str, int] = {}
        self._queue = None
        self._writer = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0

    @classmethod
    def create(cls, run_dir: Path, *, scenario: Scenario, foxglove: bool = True) -> "Recorder":
        fox = None
        if foxglove:
            from kinopush.viz.foxglove import FoxgloveScene

            fox = FoxgloveScene.of_scenario(scenario)
        rec = cls(run_dir, foxglove=fox)
        (rec.run_dir / "scenario.toml").write_text(to_toml(scenario))
        return rec

    def _channel(self, key: str) -> int | None:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        tname = load_manifest().type_for_expr(key)
        if tname is None:
            return None
        mt = message_types()[tname]
        sid = self._schemas.get(tname)
        if sid is None:
            sid = self._w.register_schema(name=ENCODING.schema_name(mt), encoding=ENCODING.schema_encoding,
                                          data=ENCODING.schema_data(mt))
            self._schemas[tname] = sid
        ch = self._w.register_channel(topic=key, message_encoding=ENCODING.message_encoding, schema_id=sid,
                                      metadata={"type": tname, "version": str(mt.version)})
        self._channels[key] = ch
        return ch

    def write(self, key: str, payload: bytes, *, sim_time_s: float) -> None:
        """Record a frame received on ``key`` (a Zenoh callback: returns at once; a writer thread
        decodes, encodes and writes it, so a busy recorder never holds up the receiving thread)."""
        if self._queue is None:
            self._start_writer()
        self._queue.put((key, payload, sim_time_s, time.time_ns()))

    def _start_writer(self) -> None:
        with self._lock:
            if self._queue is None:
                self._queue = queue.SimpleQueue()
                self._writer = threading.Thread(target=self._drain, name="recorder", daemon=True)
                self._writer.start()

    def _drain(self) -> None:
        man = load_manifest()
        while True:
            item = self._queue.get()
            if item is None:
                return
            key, payload, sim_time_s, now = item
            try:
                msg = decode(payload, expected=man.type_for_expr(key))
            except (DecodeError, KeyError):
                continue   # not a frame of the manifest's: not recorded
            self.write_message(key, msg, sim_time_s=sim_time_s, payload=payload, log_time_ns=now)

    def write_message(self, key: str, msg, *, sim_time_s: float, payload: bytes | None = None,
                      log_time_ns: int | None = None) -> None:
        """Record a decoded message (``payload``: its wire frame, if at hand; ``log_time_ns``:
        when it was received, default now)."""
        data = ENCODING.encode(msg, payload)
        now = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._closed:
                return
            ch = self._channel(key)
            if ch is None:
                return
            t = int(round(sim_time_s * 1e9))
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            self._w.add_message(channel_id=ch, log_time=now, publish_time=t, data=data, sequence=seq)
            self.count += 1
            if self._fox is not None:
                for topic, fdata in self._fox.messages_for(msg, now):
                    self._w.add_message(channel_id=self._fox_channel(topic), log_time=now, publish_time=t,
                                        data=fdata)

    def _fox_channel(self, topic: str) -> int:
        ch = self._fox_channels.get(topic)
        if ch is None:
            from kinopush.viz.foxglove import TOPICS, schema

            name = TOPICS[topic]
            sid = self._schemas.get(f"foxglove.{name}")
            if sid is None:
                sid = self._schemas[f"foxglove.{name}"] = self._w.register_schema(
                    name=f"foxglove.{name}", encoding="protobuf", data=schema(name))
            ch = self._fox_channels[topic] = self._w.register_channel(topic=topic, message_encoding="protobuf",
                                                                      schema_id=sid)
        return ch

    def close(self, *, summary: dict | None = None) -> None:
        if self._queue is not None:    # write what was received, then finish
            self._queue.put(None)
            self._writer.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._w.finish()
            self._f.close()
        if summary is not None:
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))


def read_recording(path: Path) -> dict[str, list]:
    """Decode every message of a run.mcap (or run directory) -> {key: [messages in order]}.

    Works on truncated files (reads records until the cut).
    """
    from mcap.reader import NonSeekingReader

    p = Path(path)
    if p.is_dir():
        p = p / "run.mcap"
    out: dict[str, list] = {}
    with open(p, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=False)
        try:
            for schema, channel, message in reader.iter_messages():
                dec = DECODERS.get(channel.message_encoding)
                tname = channel.metadata.get("type")
                if dec is None or tname is None:    # the Foxglove channels, foreign ones
                    continue
                out.setdefault(channel.topic, []).append(dec.decode(message.data, tname))
        except Exception:  # truncated tail: keep what was read
            pass
    return out
