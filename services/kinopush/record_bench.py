"""``kinopush bench record [RUN_DIR]``: file size and recorder cost of the recording encodings.

Re-encodes the messages of a recorded run (default: push_10kg, 13 s, run in process first) in
each candidate message encoding - the wire frames (``kinopush-v1``, what recordings held before),
JSON against the JSON Schema, protobuf generated from the manifest - and writes each into an
MCAP with each chunk compression (none, zstd, lz4) at the recorder's chunk size. Prints per
option the file size, the recorder's cost per message (encode + MCAP write; median, p99 and the
whole file) and the ratio to the wire frames uncompressed, all measured in this run.
"""
from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kinopush.recording import CHUNK_SIZE


def _messages(run_dir: Path):
    """(key, decoded message) of a recording, in file order."""
    from kinopush.recording import read_recording

    return [(k, m) for k, msgs in read_recording(run_dir).items() for m in msgs]


def _encoders():
    from kinopush.protocol.proto import file_descriptor_set, to_protobuf

    def schema_json(mt):
        return json.dumps(mt.json_schema()).encode()

    return {
        "kinopush-v1 (wire frames)": ("kinopush-v1", "jsonschema", schema_json, lambda m: m.encode()),
        "json": ("json", "jsonschema", schema_json,
                 lambda m: json.dumps(m.TYPE.to_dict(m), separators=(",", ":")).encode()),
        "protobuf": ("protobuf", "protobuf", lambda mt: file_descriptor_set(), to_protobuf),
    }


def bench(msgs, *, chunk_size: int) -> list[dict]:
    from mcap.writer import CompressionType, Writer

    rows = []
    for label, (menc, senc, schema_of, enc) in _encoders().items():
        for comp in (CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4):
            buf = io.BytesIO()
            w = Writer(buf, chunk_size=chunk_size, compression=comp)
            w.start(profile="kinopush", library="kinopush")
            schemas, channels, per = {}, {}, []
            t0 = time.perf_counter()
            for i, (key, m) in enumerate(msgs):
                a = time.perf_counter()
                ch = channels.get(key)
                if ch is None:
                    name = m.TYPE.name
                    if name not in schemas:
                        schemas[name] = w.register_schema(name=m.TYPE.schema, encoding=senc, data=schema_of(m.TYPE))
                    ch = channels[key] = w.register_channel(topic=key, message_encoding=menc, schema_id=schemas[name])
                w.add_message(channel_id=ch, log_time=i, publish_time=i, data=enc(m))
                per.append(time.perf_counter() - a)
            w.finish()
            total = time.perf_counter() - t0
            p = np.asarray(per) * 1e6
            rows.append({"encoding": label, "compression": comp.name.lower(), "size_mb": buf.tell() / 1e6,
                         "median_us": float(np.median(p)), "p99_us": float(np.percentile(p, 99)),
                         "total_s": total, "messages": len(msgs)})
    base = rows[0]
    for r in rows:
        r["size_ratio"] = r["size_mb"] / base["size_mb"]
        r["cost_ratio"] = r["total_s"] / base["total_s"]
    return rows


def main_bench_record(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush bench record", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", type=Path, help="a recorded run (default: push_10kg run in process)")
    ap.add_argument("--chunk-size", type=int, default=CHUNK_SIZE, help=f"MCAP chunk size, bytes (default {CHUNK_SIZE})")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = a.run_dir
        if run_dir is None:
            from kinopush import SHARE_DIR
            from kinopush.runner import run_inprocess
            from kinopush.scenario import load_scenario

            run_dir = Path(tmp) / "push_10kg"
            run_inprocess(load_scenario(SHARE_DIR / "scenarios" / "push_10kg.toml"), run_dir=run_dir, keep=False)
        rows = bench(_messages(run_dir), chunk_size=a.chunk_size)
    if a.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{rows[0]['messages']} messages, chunk size {a.chunk_size} B; cost = encode + MCAP write per message")
    print(f"{'encoding':27s} {'chunks':6s} {'size MB':>8s} {'x wire':>7s} {'median us':>10s} {'p99 us':>8s} "
          f"{'file s':>7s} {'x wire':>7s}")
    for r in rows:
        print(f"{r['encoding']:27s} {r['compression']:6s} {r['size_mb']:8.2f} {r['size_ratio']:7.2f} "
              f"{r['median_us']:10.1f} {r['p99_us']:8.1f} {r['total_s']:7.2f} {r['cost_ratio']:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main_bench_record())
