"""Wire protocol: manifest consistency, round trips, and rejection of bad payloads."""
import logging
import math
import struct

import numpy as np
import pytest

from kinopush.node import Inbox
from kinopush.protocol import DecodeError, decode, load_manifest, message_types, peek_schema, peek_tick

TYPES = message_types()


def _random_message(mt, rng):
    kw = {}
    for f in mt.fields:
        if f.kind == "array":
            kw[f.name] = rng.normal(size=f.count) * 10
        elif f.kind == "str" and f.fmt == "b":  # a bytes field (FrameLog.frames: u32-length framed)
            from kinopush.protocol import pack_frames
            kw[f.name] = pack_frames([bytes(rng.integers(0, 256, size=int(rng.integers(0, 30)), dtype=np.uint8))
                                      for _ in range(int(rng.integers(0, 4)))])
        elif f.kind == "varray":
            kw[f.name] = rng.normal(size=int(rng.integers(0, 40))) * 10
        elif f.kind == "str":
            kw[f.name] = "hé/" + str(rng.integers(1e6))
        elif f.is_float:
            kw[f.name] = float(rng.normal())
        else:
            kw[f.name] = int(rng.integers(0, 200))
    return mt.make(**kw)


@pytest.mark.parametrize("name", sorted(TYPES))
def test_round_trip_every_type(name):
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    mt = TYPES[name]
    for _ in range(20):
        msg = _random_message(mt, rng)
        data = msg.encode()
        back = decode(data)
        assert type(back) is mt.cls
        for f in mt.fields:
            a, b = getattr(msg, f.name), getattr(back, f.name)
            if f.kind in ("array", "varray"):
                np.testing.assert_array_equal(a, b)  # bit exact
            else:
                assert a == b
        assert peek_schema(data) == (mt.schema, mt.version, 1)


def test_manifest_is_consistent():
    man = load_manifest()
    assert set(man.services) == {"plant", "planner", "controller", "mapper"}
    for k in man.keys:
        assert k.type in man.messages, k
        assert k.publisher in set(man.services) | {"supervisor", "any"}
        assert k.key.startswith("kinopush/{run}/")
        assert k.rate_hz >= 0
        assert (k.rate_hz == 0) == (k.latched or k.event) or k.publisher == "any"
        assert not (k.latched and k.event)
    # every key has a distinct expression and every message type is used
    assert len({k.key for k in man.keys}) == len(man.keys)
    assert {k.type for k in man.keys} == set(man.messages)
    assert man.type_for_expr("kinopush/r1/plant/state") == "PlantState"
    assert man.type_for_expr("kinopush/r1/mapper/status") == "ServiceStatus"
    assert man.expr("controller", "wrench", run="x") == "kinopush/x/controller/wrench"


def test_peek_tick_matches_decoded():
    msg = TYPES["PlantState"].make(tick=123456789, t=1.0)
    assert peek_tick(msg.encode()) == 123456789
    assert peek_tick(TYPES["Task"].make().encode()) is None  # no leading tick
    assert peek_tick(b"xx") is None


def _frame():
    return TYPES["JointCommand"].make(tick=7, tau=np.arange(16.0)).encode()


@pytest.mark.parametrize("mutate,reason", [
    (lambda b: b[:-1], "truncated"),
    (lambda b: b[:10], "truncated"),
    (lambda b: b + b"\x00", "trailing_bytes"),
    (lambda b: b"XXXX" + b[4:], "bad_magic"),
    (lambda b: b[:4] + bytes([9]) + b[5:], "wire_version"),
])
def test_malformed_frames_rejected(mutate, reason):
    with pytest.raises(DecodeError) as ei:
        decode(mutate(_frame()), expected="JointCommand")
    assert ei.value.reason == reason


def test_wrong_type_and_version_rejected():
    state = TYPES["PlantState"].make(tick=1).encode()
    with pytest.raises(DecodeError) as ei:
        decode(state, expected="JointCommand")
    assert ei.value.reason == "wrong_type"
    b = bytearray(_frame())
    n = b[5]
    struct.pack_into("<H", b, 6 + n, 99)
    with pytest.raises(DecodeError) as ei:
        decode(bytes(b), expected="JointCommand")
    assert ei.value.reason == "schema_version"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_rejected(bad):
    tau = np.zeros(16)
    tau[3] = bad
    data = TYPES["JointCommand"].make(tick=1, tau=tau).encode()  # the encoder does not police
    with pytest.raises(DecodeError) as ei:
        decode(data, expected="JointCommand")
    assert ei.value.reason == "non_finite"
    assert "tau" in str(ei.value)


def test_inbox_drops_counts_and_logs_bad_payloads(caplog):
    ib = Inbox(type_name="JointCommand", key="kinopush/t/mapper/joint_cmd", log=logging.getLogger("t"))
    good = _frame()
    with caplog.at_level(logging.WARNING):
        for bad in (b"", b"garbage", good[:-3], TYPES["PlantState"].make().encode()):
            ib.on_payload(ib.key, bad)  # must not raise
        ib.on_payload(ib.key, good)
    assert ib.dropped == 4
    assert ib.received == 1
    assert ib.wait_tick(7, 0.01).tick == 7
    assert sum("dropped malformed" in r.message for r in caplog.records) == 4


def test_make_rejects_unknown_fields_and_wrong_lengths():
    with pytest.raises(TypeError):
        TYPES["JointCommand"].make(tick=1, torque=np.zeros(16))
    with pytest.raises(ValueError):
        TYPES["JointCommand"].make(tick=1, tau=np.zeros(15))


@pytest.mark.parametrize("name", sorted(TYPES))
def test_make_owned_equals_make(name):
    """The trusted fast path builds the same message (same wire bytes) as make()."""
    rng = np.random.default_rng(7)
    mt = TYPES[name]
    msg = _random_message(mt, rng)
    owned = mt.make_owned(**{f.name: getattr(msg, f.name) for f in mt.fields})
    assert type(owned) is mt.cls
    assert owned.encode() == msg.encode()
    assert decode(owned.encode()).encode() == msg.encode()


def test_encode_checks_array_length_and_decode_rejects_non_finite_sum_overflow():
    mt = TYPES["JointCommand"]
    bad = mt.make(tick=1, tau=np.zeros(16))
    bad.tau = np.zeros(15)
    with pytest.raises(ValueError):
        bad.encode()
    # finite values whose sum overflows must still be accepted (the sum is only a shortcut)
    big = mt.make(tick=1, tau=np.full(16, 1e308))
    with pytest.warns(RuntimeWarning, match="overflow"):   # numpy's, from the shortcut sum
        np.testing.assert_array_equal(decode(big.encode()).tau, big.tau)
    nan = mt.make(tick=1, tau=np.zeros(16)).encode()
    nan = nan[:-8] + struct.pack("<d", math.nan)
    with pytest.raises(DecodeError) as e:
        decode(nan)
    assert e.value.reason == "non_finite"


def test_inbox_drops_and_counts_commands_the_motor_driver_would_not_take():
    from kinopush.plant.core import validate_command

    ib = Inbox(type_name="JointCommand", key="kinopush/t/mapper/joint_cmd", log=logging.getLogger("t"),
               validate=validate_command)
    ib.on_payload(ib.key, TYPES["JointCommand"].make(tick=3, kp=np.full(16, -1.0)).encode())
    ib.on_payload(ib.key, _frame())
    assert ib.dropped == 1 and ib.received == 1
    assert ib.wait_tick(3, 0.0) is None and ib.wait_tick(7, 0.0).tick == 7


def test_frame_log_bundles_frames_and_rejects_a_cut():
    from kinopush.protocol import pack_frames, unpack_frames

    frames = [TYPES["PlantState"].make(tick=k).encode() for k in range(3)] + [_frame()]
    log = TYPES["FrameLog"].make(frames=pack_frames(frames))
    back = decode(log.encode(), expected="FrameLog")
    assert unpack_frames(back.frames) == frames
    assert [decode(f).TYPE.name for f in unpack_frames(back.frames)] == ["PlantState"] * 3 + ["JointCommand"]
    with pytest.raises(DecodeError):
        unpack_frames(back.frames[:-5])
    man = load_manifest()
    assert man.logged_key("kinopush/{run}/plant/log", "PlantDiag").signal == "diag"
    assert man.logged_key("kinopush/{run}/mapper/log", "JointCommand").signal == "joint_cmd"
    recorded = {k.signal for k in man.recorded_keys()}
    assert not recorded & {"state", "state_ctrl", "diag", "joint_cmd"} and {"log", "wrench"} <= recorded


@pytest.mark.parametrize("name", sorted(TYPES))
def test_protobuf_form_is_exact(name):
    """Recordings' protobuf encoding (generated from the manifest): wire -> protobuf -> wire is
    the same bytes, for every type; the compiled writer gives the plan walk's bytes, also for
    integers of one and of ten varint bytes (a negative i32)."""
    from kinopush.protocol.proto import from_protobuf, to_protobuf, to_protobuf_reference

    rng = np.random.default_rng(3)
    mt = TYPES[name]
    for i in range(5):
        msg = _random_message(mt, rng)
        for f in mt.fields:
            if f.kind == "scalar" and not f.is_float:
                top = {"B": 255, "H": 2**16 - 1, "I": 2**32 - 1, "Q": 2**64 - 1, "i": -5}[f.fmt]
                setattr(msg, f.name, (0, 127, 128, top, getattr(msg, f.name))[i])
        assert to_protobuf(msg) == to_protobuf_reference(msg)
        assert from_protobuf(name, to_protobuf(msg)).encode() == msg.encode()


def test_protobuf_schema_follows_the_manifest():
    from google.protobuf import descriptor_pb2

    from kinopush.protocol.proto import file_descriptor_set, proto_file

    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set())
    (f,) = fds.file
    assert f.package == "kinopush"
    by_name = {m.name: m for m in f.message_type}
    assert set(by_name) == set(TYPES)
    for name, mt in TYPES.items():
        assert [fd.name for fd in by_name[name].field] == [x.name for x in mt.fields]
    assert "repeated double tau = 6;" in proto_file() and "bytes frames = 1;" in proto_file()


def test_scalar_only_f64_runs_and_non_float64_arrays():
    """RunSpec's friction parameters (mu_static, v_stribeck, c_viscous) are an f64 run without an
    array, between integer fields: they decode to Python floats (the sign of -0.0 kept) and a
    NaN among them is rejected naming it; an array given as a list, float32 or 2-D array of the
    declared size encodes as its float64 values."""
    mt = TYPES["RunSpec"]
    msg = mt.make(mu_static=-0.0, v_stribeck=0.01, c_viscous=2.5)
    back = decode(msg.encode())
    assert [type(getattr(back, f)) for f in ("mu_static", "v_stribeck", "c_viscous")] == [float] * 3
    assert math.copysign(1, back.mu_static) == -1 and (back.v_stribeck, back.c_viscous) == (0.01, 2.5)
    msg.v_stribeck = math.nan
    with pytest.raises(DecodeError) as e:
        decode(msg.encode())
    assert e.value.reason == "non_finite" and "v_stribeck" in str(e.value)
    jc = TYPES["JointCommand"]
    tau = np.arange(16) * 0.25 - 2.0  # exact in float32
    ref = jc.make(tick=1, tau=tau).encode()
    for alt in (tau.tolist(), tau.astype(np.float32), tau.reshape(4, 4)):
        m = jc.make(tick=1, tau=tau)
        m.tau = alt
        assert m.encode() == ref


@pytest.mark.parametrize("name", sorted(TYPES))
def test_compiled_encoder_equals_the_plan_walk(name):
    """Every type's compiled encoder gives the reference encoder's bytes, for random messages and
    for values the reference converts (lists, float32, 2-D arrays, numpy scalars, a bytes field
    given as bytearray), and raises the same error for a wrong-length array."""
    rng = np.random.default_rng(11)
    mt = TYPES[name]
    for _ in range(20):
        msg = _random_message(mt, rng)
        assert mt.encode(msg) == mt.encode_reference(msg) == msg.encode()
    msg = _random_message(mt, rng)
    for f in mt.fields:
        v = getattr(msg, f.name)
        if f.kind in ("array", "varray"):
            alts = [v.tolist(), v.astype(np.float32)]
            if f.kind == "array" and f.count % 2 == 0:
                alts.append(v.reshape(2, -1))
        elif f.kind == "str":
            alts = [bytearray(v)] if f.fmt == "b" else []
        elif f.is_float:
            alts = [np.float64(v), int(round(v))]
        else:
            alts = [np.uint8(v), np.int64(v)]
        for alt in alts:
            setattr(msg, f.name, alt)
            assert mt.encode(msg) == mt.encode_reference(msg), (f.name, type(alt))
        setattr(msg, f.name, v)
        if f.kind == "array":
            setattr(msg, f.name, np.zeros(f.count + 1))
            errors = []
            for enc in (mt.encode, mt.encode_reference):
                with pytest.raises(ValueError) as e:
                    enc(msg)
                errors.append(str(e.value))
            assert errors[0] == errors[1] and f.name in errors[0]
            setattr(msg, f.name, v)
