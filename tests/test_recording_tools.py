"""run.mcap is read by standard tools: the stock `mcap` reader with `mcap-protobuf-support`, in a
fresh venv with nothing of ours, decodes every channel (kinopush messages and the Foxglove 3D
channels); chunks are zstd; log_time is the wall clock of the run, sim time is in the messages."""
import json
import datetime
import subprocess
import sys
from pathlib import Path

import pytest

from kinopush.recording import read_recording
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

READER = r'''
import collections, json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

out = {"topics": collections.Counter(), "schemas": {}, "encodings": {}, "log_time": [], "t": [], "frames": set(),
       "entities": set(), "arrows": 0}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    out["compression"] = sorted({c.compression for c in reader.get_summary().chunk_indexes})
    for schema, channel, message, msg in reader.iter_decoded_messages():
        out["topics"][channel.topic] += 1
        out["schemas"][channel.topic] = schema.name
        out["encodings"][channel.topic] = channel.message_encoding
        if schema.name == "kinopush.PlantState":
            out["log_time"].append(message.log_time)
            out["t"].append(msg.t)
            out["q_len"] = len(msg.q)
        elif schema.name == "foxglove.FrameTransforms":
            out["frames"].update(tf.child_frame_id for tf in msg.transforms)
        elif schema.name == "foxglove.SceneUpdate":
            for e in msg.entities:
                out["entities"].add(e.id)
                out["arrows"] += len(e.arrows)
out["frames"], out["entities"] = sorted(out["frames"]), sorted(out["entities"])
print(json.dumps(out))
'''


@pytest.fixture(scope="module")
def stock_venv(tmp_path_factory):
    """A fresh venv with only the stock MCAP reader and its protobuf decoder (from PyPI)."""
    venv = tmp_path_factory.mktemp("stock") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    r = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "mcap", "mcap-protobuf-support"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot install mcap + mcap-protobuf-support from the package index: {r.stderr[-300:]}")
    return venv / "bin" / "python"


@pytest.mark.slow
def test_stock_mcap_reader_decodes_every_channel(stock_venv, tmp_path):
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(run={"duration": 3.0})
    run_inprocess(sc, run_dir=tmp_path / "run", keep=False)
    meta = read_recording(tmp_path / "run").metadata["kinopush.run"]
    t0 = int(datetime.datetime.fromisoformat(meta["started_utc"]).timestamp()) * 10**9   # whole seconds
    # the file's last write plus 1 s: file times come from the kernel's coarse clock, which lags
    # the wall clock the recorder reads by up to a tick (the last messages can be logged a few ms
    # "after" the mtime of the write that stores them, also across a whole second)
    t1 = (tmp_path / "run" / "run.mcap").stat().st_mtime_ns + 10**9
    r = subprocess.run([str(stock_venv), "-c", READER, str(tmp_path / "run" / "run.mcap")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    key = "kinopush/push_10kg/"
    topics = out["topics"]
    # every kinopush key and every Foxglove channel decoded, protobuf all through
    assert topics[key + "plant/state"] == 3001 and topics[key + "mapper/joint_cmd"] == 3000
    for k in ("supervisor/task", "planner/plan", "plant/diag", "controller/wrench", "controller/preview"):
        assert topics[key + k] >= 1, k
    assert set(out["encodings"].values()) == {"protobuf"}
    assert out["schemas"]["/tf"] == "foxglove.FrameTransforms"
    assert out["schemas"]["/scene/robot"] == out["schemas"]["/scene/forces"] == "foxglove.SceneUpdate"
    assert topics["/tf"] == 151 and topics["/scene/mpc"] == 75
    assert out["compression"] == ["zstd"]
    # the robot's bodies and the box have frames; robot entities, arrows and the MPC's plan exist
    assert {"trunk", "left_foot", "right_forearm", "box"} <= set(out["frames"])
    assert {"trunk", "box", "measured", "commanded", "mpc"} <= set(out["entities"])
    assert out["arrows"] > 100
    # log_time: the wall clock of the run; sim time: in the message
    assert t0 <= min(out["log_time"]) and max(out["log_time"]) <= t1, (t0, t1, min(out["log_time"]), max(out["log_time"]))
    assert out["log_time"] == sorted(out["log_time"])
    assert out["t"][0] == 0.0 and out["t"][-1] == pytest.approx(3.0) and out["q_len"] == 16


def test_recording_reads_back_exactly(tmp_path):
    """What the recorder stores (protobuf) decodes to the messages that were sent, to the bit."""
    sc = load_scenario(ROOT / "scenarios" / "stand.toml").with_overrides(run={"duration": 0.2})
    res = run_inprocess(sc, run_dir=tmp_path)
    states = read_recording(tmp_path)["kinopush/stand/plant/state"]
    assert [s.encode() for s in states] == [s.encode() for s in res.states]
