"""kinopush fingerprint: the trajectory's digest is reproducible, sees one ulp, ignores only the
wall-clock fields, and its command validates its arguments."""
import copy
import json

import numpy as np
import pytest

from kinopush.cli import main
from kinopush.fingerprint import STREAMS, WALL_CLOCK_FIELDS, fingerprint
from kinopush.protocol.codec import message_types
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario

# 0.3 s of a push scenario: 300 ticks, 8 MPC updates (25 Hz), 31 diagnostics (tick 0 and every 10th)
_SC = load_scenario("push_5kg").with_overrides(run={"duration": 0.3})


@pytest.fixture(scope="module")
def runs():
    return run_inprocess(_SC), run_inprocess(_SC)


def test_two_runs_of_a_scenario_have_one_fingerprint(runs):
    a, b = (fingerprint(r) for r in runs)
    assert a == b
    assert a["frames"] == {"states": 301, "commands": 300, "wrenches": 8, "diags": 31}


def test_one_ulp_in_one_frame_changes_its_stream_and_the_whole(runs):
    r = copy.copy(runs[0])
    ref = fingerprint(r)
    r.states = list(r.states)
    s = copy.copy(r.states[150])
    s.q = s.q.copy()
    s.q[3] = np.nextafter(s.q[3], np.inf)
    r.states[150] = s
    fp = fingerprint(r)
    assert fp["sha256"]["states"] != ref["sha256"]["states"]
    assert fp["sha256"]["all"] != ref["sha256"]["all"]
    assert [fp["sha256"][n] == ref["sha256"][n] for n in STREAMS[1:]] == [True] * 3


def test_only_the_wall_clock_fields_are_ignored(runs):
    r = copy.copy(runs[0])
    ref = fingerprint(r)
    for stream, tname in (("diags", "PlantDiag"), ("wrenches", "MpcWrench")):
        msgs = [copy.copy(m) for m in getattr(r, stream)]
        for f in WALL_CLOCK_FIELDS[tname]:
            setattr(msgs[3], f, 123.0)
        setattr(r, stream, msgs)
        assert fingerprint(r) == ref, stream
    # every field the manifest documents as a wall time or a compute time, in the streams
    types = message_types()
    timed = {(t, f.name) for t in ("PlantState", "JointCommand", "MpcWrench", "PlantDiag")
             for f, row in zip(types[t].fields, types[t].rows)
             if "wall" in row[3] or f.name.endswith("_time_s")}
    assert timed == {(t, f) for t, fs in WALL_CLOCK_FIELDS.items() for f in fs}


def test_the_command_prints_the_digests_and_rejects_bad_arguments(capsys, runs):
    assert main(["fingerprint", "push_5kg", "--duration", "0.3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sha256"] == fingerprint(runs[0])["sha256"] and out["scenario"] == _SC.run.name
    assert main(["fingerprint", "push_5kg", "--duration", "-1"]) == 2
    assert "run.duration" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["fingerprint", "push_5kg", "--coupling", "sideways"])
    assert e.value.code == 2
