"""kinopush fingerprint: the trajectory's digest is reproducible, sees one ulp, ignores only the
wall-clock fields, and its command validates its arguments."""
import copy
import hashlib
import json
import os
from pathlib import Path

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


# -- golden digests --------------------------------------------------------------------------
#: short runs whose digests are stored: a torque push (Gauss-Seidel), a motor-level push
#: (Jacobi), a push through the force on the box (6.0-6.3 s), a walk along a path
_GOLDEN = {
    "push_5kg 0.3 s": ("push_5kg", 0.3, {}),
    "push_10kg 1 s jacobi motor_pd": ("push_10kg", 1.0, {"run": {"coupling": "jacobi"},
                                                          "mapper": {"command": "motor_pd"}}),
    "push_disturbance 6.5 s": ("push_disturbance", 6.5, {}),
    "walk_path 1 s": ("walk_path", 1.0, {}),
}
_GOLDEN_FILE = Path(__file__).with_name("golden_fingerprints.json")


def _environment() -> tuple[dict, str]:
    """What the bits of a run depend on besides our code: (the numerical libraries' versions and
    the interpreter, a digest of the CPU features numpy and the BLAS dispatch on: a summation
    order)."""
    import platform
    from importlib.metadata import version

    from numpy._core._multiarray_umath import __cpu_features__

    feats = ",".join(sorted(k for k, v in __cpu_features__.items() if v))
    return {"python": platform.python_version(), "machine": platform.machine(),
            **{p: version(p) for p in ("numpy", "scipy", "mujoco", "pin", "osqp", "casadi")}}, \
        hashlib.sha256(feats.encode()).hexdigest()[:16]


def test_golden_digests_are_unchanged():
    """The trajectories of four short runs are the stored ones, to the bit, where digests are
    stored for this environment: the libraries' versions, and digests per CPU-feature set (two
    Intel VMs gave the same bits, an AMD EPYC one others). Elsewhere the test is skipped, naming
    what differs. A change that means to change the arithmetic refreshes the file:
    ``KINOPUSH_UPDATE_GOLDEN=1 pytest tests/test_fingerprint.py -k golden`` (it keeps other CPUs'
    digests only where this CPU's did not change), and says so in its commit; on a new CPU the same
    command adds its digests."""
    got = {}
    for label, (name, duration, over) in _GOLDEN.items():
        sc = load_scenario(name).with_overrides(run={"duration": duration, **over.get("run", {})},
                                               **{k: v for k, v in over.items() if k != "run"})
        got[label] = fingerprint(run_inprocess(sc))["sha256"]["all"]
    env, cpu = _environment()
    if os.environ.get("KINOPUSH_UPDATE_GOLDEN") == "1":
        old = json.loads(_GOLDEN_FILE.read_text()) if _GOLDEN_FILE.exists() else {}
        by_cpu = old.get("digests_by_cpu", {}) if old.get("environment") == env else {}
        if by_cpu.get(cpu, got) != got:  # the arithmetic changed: the other CPUs' digests are stale
            by_cpu = {}
        by_cpu[cpu] = got
        _GOLDEN_FILE.write_text(json.dumps({"environment": env, "digests_by_cpu": by_cpu}, indent=2) + "\n")
    stored = json.loads(_GOLDEN_FILE.read_text())
    differ = {k: (v, env.get(k)) for k, v in stored["environment"].items() if env.get(k) != v}
    if differ:
        pytest.skip(f"golden digests were stored in another environment: {differ} (stored, here)")
    if cpu not in stored["digests_by_cpu"]:
        pytest.skip(f"no golden digests stored for this CPU's features ({cpu}; stored: "
                    f"{sorted(stored['digests_by_cpu'])})")
    want = stored["digests_by_cpu"][cpu]
    assert set(want) == set(_GOLDEN)
    changed = [k for k in _GOLDEN if got[k] != want[k]]
    assert not changed, f"trajectories changed: {changed}"
