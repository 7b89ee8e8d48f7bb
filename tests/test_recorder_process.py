"""The in-process runner's recorder process (kinopush.recorder_process): it writes what the inline
Recorder writes (every message, the same channels, times and sequence numbers), and its failures
are never silent: a killed or failing child raises naming the run directory, an unfinished file
stays incomplete; Ctrl-C does not reach it; a parent that vanishes leaves a finished file."""
import json
import mmap
import os
import random
import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from kinopush import recorder_process
from kinopush.recorder_process import Ring, RingError, RecorderProcess, RecorderProcessError
from kinopush.recording import _scan, read_recording
from kinopush.runner import make_cores, run_inprocess
from kinopush.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PUSH = ROOT / "scenarios" / "push_10kg.toml"
STAND = ROOT / "scenarios" / "stand.toml"


def _records(run_dir):
    """topic -> [(publish_time, sequence, log_time)] in file order, of every channel."""
    topics, out = {}, defaultdict(list)
    for kind, r in _scan(run_dir):
        if kind == "channel":
            topics[r.id] = r.topic
        elif kind == "message":
            out[topics[r.channel_id]].append((r.publish_time, r.sequence, r.log_time))
    return out


def _bits(msgs):
    return [m.encode() for m in msgs]


def test_recorder_process_writes_what_the_inline_recorder_writes(tmp_path):
    sc = load_scenario(PUSH).with_overrides(run={"duration": 0.3})
    res = run_inprocess(sc, run_dir=tmp_path / "process")
    inline = run_inprocess(sc, run_dir=tmp_path / "inline", record_in="inline")
    assert res.error is None and res.ticks == inline.ticks == 300
    rec = read_recording(tmp_path / "process")
    assert rec.complete and rec.unreadable == 0
    key = "kinopush/push_10kg/"
    # the run's own messages, in order, to the bit
    assert _bits(rec[key + "plant/state"]) == _bits(res.states)
    assert _bits(rec[key + "plant/diag"]) == _bits(res.diags)
    assert _bits(rec[key + "controller/wrench"]) == _bits(res.wrenches)
    assert _bits(rec[key + "mapper/joint_cmd"]) == _bits(res.commands)
    assert _bits(rec[key + "planner/plan"]) == _bits([res.plan])
    # the same channels as the inline recorder, each with the same publish times (sim time) and
    # sequence numbers, the Foxglove ones too; log times in the order given
    a, b = _records(tmp_path / "process"), _records(tmp_path / "inline")
    assert set(a) == set(b) and {"/tf", "/scene/robot", "/scene/forces", "/scene/mpc"} <= set(a)
    for topic in b:
        if topic == "/scene/robot":   # re-sent every second of wall time: once in a run this short
            assert len(a[topic]) >= 1
            continue
        assert [r[:2] for r in a[topic]] == [r[:2] for r in b[topic]], topic
        assert [r[2] for r in a[topic]] == sorted(r[2] for r in a[topic]), topic
    assert rec.message_count == read_recording(tmp_path / "inline").message_count
    # the run's metadata (stamped by the parent), the scenario and the summary
    ri = read_recording(tmp_path / "inline")
    assert set(rec.metadata["kinopush.run"]) == set(ri.metadata["kinopush.run"])
    assert rec.metadata["kinopush.run"]["runner"] == "inprocess"
    assert rec.attachments["scenario.toml"] == ri.attachments["scenario.toml"]
    assert (tmp_path / "process" / "scenario.toml").read_text() == rec.attachments["scenario.toml"].decode()
    s = json.loads((tmp_path / "process" / "summary.json").read_text())
    assert s["ticks"] == 300 and json.loads(rec.attachments["summary.json"]) == s
    assert rec.metadata["kinopush.summary"]["ok"] == str(s["ok"]).lower()


def test_record_in_is_validated(tmp_path):
    with pytest.raises(ValueError, match="record_in: 'thread' is not one of"):
        run_inprocess(load_scenario(STAND), run_dir=tmp_path, record_in="thread")


def _capture_recorder(monkeypatch):
    """The RecorderProcess run_inprocess creates, in a list."""
    made = []
    create = RecorderProcess.create.__func__

    def capture(cls, *args, **kw):
        made.append(create(cls, *args, **kw))
        return made[-1]
    monkeypatch.setattr(RecorderProcess, "create", classmethod(capture))
    return made


def _signal_at(plant, tick, action):
    step = plant.step

    def step_and_act(*, tau):
        r = step(tau=tau)
        if r.state.tick == tick:
            action()
        return r
    plant.step = step_and_act


def test_a_killed_recorder_process_fails_the_run_naming_it(tmp_path, monkeypatch):
    made = _capture_recorder(monkeypatch)
    sc = load_scenario(STAND).with_overrides(run={"duration": 1.0, "name": "killed"})
    planner, controller, mapper, plant = cores = make_cores(sc)
    _signal_at(plant, 100, lambda: os.kill(made[0].pid, signal.SIGKILL))
    with pytest.raises(RuntimeError, match=rf"recorder process of {tmp_path} failed \(killed by SIGKILL\)"):
        run_inprocess(sc, run_dir=tmp_path, cores=cores)
    assert not (tmp_path / "summary.json").exists()
    # killed while starting (no file yet) or while writing (a file without its footer)
    assert not (tmp_path / "run.mcap").exists() or read_recording(tmp_path).complete is False


def test_a_failing_recorder_process_reports_its_exception(tmp_path):
    from kinopush.runner import _T

    rec = RecorderProcess.create(tmp_path, scenario=load_scenario(STAND), metadata={})
    rec.write_message("no/such/key", _T["PlanRequest"].make(seq=1, tick=0), sim_time_s=0.0)
    with pytest.raises(RecorderProcessError, match="exit code 1.*KeyError.*no/such/key is not a key of the manifest") as e:
        rec.close(summary={"ok": True})
    assert e.value.run_dir == tmp_path and e.value.exitcode == 1
    with pytest.raises(RecorderProcessError):   # still failed
        rec.close()
    assert not (tmp_path / "summary.json").exists()


def test_ctrl_c_stops_the_run_not_its_recorder_process(tmp_path, monkeypatch):
    """SIGINT to both processes (as a Ctrl-C in the terminal would): the child keeps recording,
    the parent stops after the tick and closes the recording."""
    made = _capture_recorder(monkeypatch)
    sc = load_scenario(STAND).with_overrides(run={"duration": 1.0, "name": "ctrlc"})
    planner, controller, mapper, plant = cores = make_cores(sc)

    def ctrl_c():
        os.kill(made[0].pid, signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
    _signal_at(plant, 100, ctrl_c)
    res = run_inprocess(sc, run_dir=tmp_path, cores=cores)
    assert res.error == "interrupted (Ctrl-C)" and res.ticks == 100
    r = read_recording(tmp_path)
    assert r.complete and r.unreadable == 0 and len(r["kinopush/ctrlc/plant/state"]) == 101
    assert json.loads((tmp_path / "summary.json").read_text())["reasons"][0]["code"] == "interrupted"
    assert made[0]._proc.returncode == 0


PARENT = r'''
import os, signal, sys
from kinopush.recorder_process import RecorderProcess
from kinopush.runner import _T
from kinopush.scenario import load_scenario
rec = RecorderProcess(sys.argv[1], scenario=load_scenario(sys.argv[2]), metadata={})
for k in range(10):   # each in the shared ring when write_message returns
    rec.write_message("kinopush/stand/mapper/plan_request", _T["PlanRequest"].make(seq=k, tick=k), sim_time_s=k * 1e-3)
os.kill(os.getpid(), signal.SIGKILL)
'''


def test_a_parent_that_vanishes_leaves_a_finished_recording(tmp_path):
    from kinopush.protocol import load_manifest

    key = load_manifest().expr("controller", "plan_request", run="stand")
    script = PARENT.replace("kinopush/stand/mapper/plan_request", key)
    p = subprocess.run([sys.executable, "-c", script, str(tmp_path), str(STAND)], capture_output=True,
                       text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(Path(recorder_process.__file__).parents[1])})
    # run() returned at the end of the output: the child, which shares it, has exited too
    assert p.returncode == -signal.SIGKILL, p.stderr
    r = read_recording(tmp_path)
    assert r.complete and r.unreadable == 0
    assert [m.seq for m in r[key]] == list(range(10))
    assert not (tmp_path / "summary.json").exists()   # no summary: the run never ended


def test_a_stuck_recorder_process_is_killed_at_close_and_named(tmp_path):
    sc = load_scenario(STAND).with_overrides(run={"duration": 0.05})
    rec = RecorderProcess(tmp_path / "r", scenario=sc, metadata={}, close_timeout_s=0.5)
    _p, _c, _m, plant = make_cores(sc)
    rec.write_message(f"kinopush/{sc.run.name}/plant/state", plant.reset().state, sim_time_s=0.0)
    os.kill(rec.pid, signal.SIGSTOP)   # alive, but it takes nothing more
    try:
        with pytest.raises(RecorderProcessError, match="did not finish the file within 0.5 s") as err:
            rec.close(summary={"ok": True})
        assert err.value.exitcode == -signal.SIGKILL and err.value.run_dir == tmp_path / "r"
        assert not (tmp_path / "r" / "summary.json").exists()
    finally:
        try:
            os.kill(rec.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _ring(capacity=4096, **kw):
    mem = mmap.mmap(-1, Ring.size(capacity))
    return Ring(mem, capacity, **kw), Ring(mem, capacity, **kw)


def test_the_ring_gives_back_every_record_in_order_across_its_end():
    writer, reader = _ring()
    rng = random.Random(7)
    sent, got = [], []
    for _ in range(3000):
        body = rng.randbytes(rng.randrange(0, 1500))
        while not writer.put(body):   # full: the reader makes room
            got.append(reader.get())
        sent.append(body)
        if rng.random() < 0.3 and (b := reader.get()) is not None:
            got.append(b)
    while (b := reader.get()) is not None:
        got.append(b)
    assert got == sent
    assert writer.head == reader.tail > 100 * writer.capacity   # wrapped many times


def test_a_full_ring_refuses_a_record_and_writes_nothing():
    writer, reader = _ring()
    while writer.put(b"x" * 1000):
        pass
    head = writer.head
    assert not writer.put(b"y" * 1000) and writer.head == head
    assert reader.get() == b"x" * 1000 and writer.put(b"y" * 1000)
    with pytest.raises(ValueError, match="record: 4081 bytes; a ring of 4096 bytes takes at most 4080"):
        writer.put(bytes(4081))
    with pytest.raises(ValueError, match="capacity: 4100 bytes; it must be a multiple of 16, >= 4096"):
        Ring(mmap.mmap(-1, Ring.size(4100)), 4100)


def test_a_torn_record_is_waited_for_then_an_error_never_taken():
    """A record whose bytes do not check out (as a weakly ordered CPU may show the writer's
    stores) is not taken: the reader waits, then raises naming its position."""
    writer, reader = _ring(retry_s=0.0)
    writer.put(b"first")
    writer.put(b"second record")
    assert reader.get() == b"first"
    at = Ring.DATA + reader.tail + 16
    writer.buf[at] ^= 0x01   # one bit of the second record's body
    assert reader.get() is None   # not yet: it may still be arriving
    with pytest.raises(RingError, match=rf"stream byte {reader.tail} .* stayed unreadable") as e:
        reader.get()
    assert e.value.position == reader.tail == 32
    writer.buf[at] ^= 0x01   # its bytes arrive: taken
    assert reader.get() == b"second record"


def test_an_old_record_at_the_same_place_is_not_taken_for_a_new_one():
    writer, reader = _ring(retry_s=0.0)
    n = 0
    while writer.head < writer.capacity:   # one lap, read as it goes
        writer.put(b"lap one %d" % n)
        assert reader.get() == b"lap one %d" % n
        n += 1
    # the writer's next head, stored before its record (out of order): the bytes there are a
    # record of the first lap, complete and with a good CRC, at the wrong position
    Ring._U64.pack_into(writer.buf, Ring.HEAD, writer.head + 32)
    assert reader.get() is None
    with pytest.raises(RingError, match="position field"):
        reader.get()


def test_a_ring_smaller_than_the_run_is_written_in_full(tmp_path):
    """The parent waits for room while the child is still starting or behind: nothing is lost."""
    from kinopush.protocol import load_manifest
    from kinopush.runner import _T

    key = load_manifest().expr("controller", "plan_request", run="stand")
    rec = RecorderProcess(tmp_path, scenario=load_scenario(STAND), metadata={}, ring_bytes=4096)
    for k in range(2000):   # ~100 kB through 4 kB
        rec.write_message(key, _T["PlanRequest"].make(seq=k, tick=k), sim_time_s=k * 1e-3)
    rec.close(summary={"ok": True})
    r = read_recording(tmp_path)
    assert r.complete and rec.count == 2000 and [m.seq for m in r[key]] == list(range(2000))


def test_a_recorder_process_that_takes_nothing_from_a_full_ring_is_killed_and_named(tmp_path):
    from kinopush.protocol import load_manifest
    from kinopush.runner import _T

    key = load_manifest().expr("controller", "plan_request", run="stand")
    rec = RecorderProcess(tmp_path, scenario=load_scenario(STAND), metadata={}, ring_bytes=4096,
                          stall_timeout_s=0.5)
    os.kill(rec.pid, signal.SIGSTOP)
    with pytest.raises(RecorderProcessError, match="took nothing from a full ring for 0.5 s") as err:
        for k in range(1000):
            rec.write_message(key, _T["PlanRequest"].make(seq=k, tick=k), sim_time_s=0.0)
    assert err.value.exitcode == -signal.SIGKILL and k > 10
    with pytest.raises(RecorderProcessError):   # and stays failed
        rec.close(summary={"ok": True})
    assert not (tmp_path / "summary.json").exists()
