"""Run recordings: MCAP files of every published message, plus scenario and summary.

Layout of a run directory::

    scenario.toml    the validated scenario (all defaults filled in)
    run.mcap         every message: one channel per key, message_encoding "kinopush-v1"
                     (the wire bytes, see protocol/README.md), schema = JSON Schema of the type
    summary.json     one-screen summary (sim/wall time, real-time factor, outcomes)

MCAP log_time and publish_time are the simulation time of the message (ns), so recordings of
the same scenario are comparable across runners. A recording cut short (crash, kill -9) stays
readable up to its last written chunk: :func:`read_recording` scans without the summary section.
"""
from __future__ import annotations

import json
import threading
from pathlib import Path

from kinopush.protocol import decode, load_manifest, message_types
from kinopush.scenario import Scenario, to_toml

MESSAGE_ENCODING = "kinopush-v1"


class Recorder:
    def __init__(self, run_dir: Path):
        from mcap.writer import CompressionType, Writer

        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._f = open(self.run_dir / "run.mcap", "wb")
        # Small chunks: an interrupted run loses at most ~64 KiB of messages.
        self._w = Writer(self._f, chunk_size=64 * 1024, compression=CompressionType.NONE)
        self._w.start(profile="kinopush", library="kinopush")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0

    @classmethod
    def create(cls, run_dir: Path, *, scenario: Scenario) -> "Recorder":
        rec = cls(run_dir)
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
            sid = self._w.register_schema(name=mt.schema, encoding="jsonschema",
                                          data=json.dumps(mt.json_schema()).encode())
            self._schemas[tname] = sid
        ch = self._w.register_channel(topic=key, message_encoding=MESSAGE_ENCODING, schema_id=sid,
                                      metadata={"type": tname, "version": str(mt.version)})
        self._channels[key] = ch
        return ch

    def write(self, key: str, payload: bytes, *, sim_time_s: float) -> None:
        with self._lock:
            if self._closed:
                return
            ch = self._channel(key)
            if ch is None:
                return
            t = int(round(sim_time_s * 1e9))
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            self._w.add_message(channel_id=ch, log_time=t, publish_time=t, data=payload, sequence=seq)
            self.count += 1

    def close(self, *, summary: dict | None = None) -> None:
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
                out.setdefault(channel.topic, []).append(decode(message.data))
        except Exception:  # truncated tail: keep what was read
            pass
    return out
