"""Protobuf form of the manifest's messages: the encoding of recordings (run.mcap).

The schemas are generated from ``manifest.toml`` (one source of truth), so a recording carries
them as a protobuf FileDescriptorSet and any protobuf-aware MCAP tool (Foxglove, the ``mcap``
Python reader with ``mcap-protobuf-support``, ``mcap`` CLI) decodes it with nothing of ours.
Field mapping: ``u8``/``u16``/``u32`` -> ``uint32``, ``u64`` -> ``uint64``, ``i32`` -> ``int32``,
``f64`` -> ``double``, ``f64[N]`` and ``f64[]`` -> ``repeated double`` (packed), ``str`` ->
``string``, ``bytes`` -> ``bytes``; field numbers follow the manifest order from 1. Doubles are IEEE 754 bit patterns
in both encodings, so wire -> protobuf -> wire is exact (tested). :func:`to_protobuf` writes the
bytes itself (the recorder's hot path: a packed double array is the numpy buffer);
:func:`from_protobuf` parses with the protobuf library, so the tests check one against the other.

The wire itself stays the manifest's binary frames (protocol/README.md).
:func:`proto_file` prints the ``.proto`` text for people who want to generate code.
"""
from __future__ import annotations

import struct
from functools import lru_cache

import numpy as np

from .codec import NAMESPACE, Message, compile_function, message_types

_INT = {"u8": "uint32", "u16": "uint32", "u32": "uint32", "u64": "uint64", "i32": "int32"}


def _proto_type(ftype: str) -> tuple[str, bool]:
    """(protobuf scalar type, repeated) of a manifest field type."""
    if ftype == "str":
        return "string", False
    if ftype == "bytes":
        return "bytes", False
    if ftype.startswith("f64["):
        return "double", True
    if ftype == "f64":
        return "double", False
    return _INT[ftype], False


@lru_cache(maxsize=1)
def _pool():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    FT = descriptor_pb2.FieldDescriptorProto
    kinds = {"string": FT.TYPE_STRING, "bytes": FT.TYPE_BYTES, "double": FT.TYPE_DOUBLE, "uint32": FT.TYPE_UINT32,
             "uint64": FT.TYPE_UINT64, "int32": FT.TYPE_INT32}
    fdp = descriptor_pb2.FileDescriptorProto(name=f"{NAMESPACE}.proto", package=NAMESPACE, syntax="proto3")
    for name, mt in message_types().items():
        d = fdp.message_type.add(name=name)
        for i, (fname, ftype, _unit, _desc) in enumerate(mt.rows, 1):
            pt, rep = _proto_type(ftype)
            d.field.add(name=fname, number=i, type=kinds[pt],
                        label=FT.LABEL_REPEATED if rep else FT.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    classes = {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{NAMESPACE}.{n}"))
               for n in message_types()}
    fds = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
    return classes, fds


def schema_name(type_name: str) -> str:
    """Fully qualified protobuf name of a manifest type, e.g. ``kinopush.PlantState``."""
    return f"{NAMESPACE}.{type_name}"


def file_descriptor_set() -> bytes:
    """Serialized FileDescriptorSet of every manifest type (an MCAP schema's ``data``)."""
    return _pool()[1]


_ONE_BYTE = [bytes((i,)) for i in range(0x80)]


def _varint(n: int) -> bytes:
    if 0 <= n < 0x80:           # one byte: most lengths, counts and enums
        return _ONE_BYTE[n]
    n &= (1 << 64) - 1          # negative int32: ten bytes, two's complement (protobuf's rule)
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


@lru_cache(maxsize=None)
def _plan(type_name: str):
    """Per field: (name, kind, prefix bytes): "d" double (fixed64), "v" varint, "s" string,
    "b" bytes, "p" packed repeated double (length-delimited; "P": of fixed length, the length is in the
    prefix)."""
    mt = message_types()[type_name]
    plan = []
    for i, (f, (_n, ftype, _u, _d)) in enumerate(zip(mt.fields, mt.rows), 1):
        pt, rep = _proto_type(ftype)
        kind = "p" if rep else "s" if pt == "string" else "b" if pt == "bytes" else "d" if pt == "double" else "v"
        tag = _varint(i << 3 | {"d": 1, "v": 0, "s": 2, "b": 2, "p": 2}[kind])
        if kind == "p" and f.kind == "array":
            kind, tag = "P", tag + _varint(8 * f.count)
        plan.append((f.name, kind, tag))
    return plan


_F64 = struct.Struct("<d")


def to_protobuf(msg: Message) -> bytes:
    """Protobuf bytes of a message, written directly (a packed double array is its numpy bytes);
    every field is written, zeros too (valid protobuf: a parser takes them as set). The
    per-type writer is :func:`to_protobuf_reference` unrolled (:func:`_writer`)."""
    return _writer(msg.TYPE.name)(msg)


def to_protobuf_reference(msg: Message) -> bytes:
    """:func:`to_protobuf` by walking the type's plan: the reference its compiled writer is
    checked against (tests)."""
    d = msg.__dict__
    parts = []
    add = parts.append
    for name, kind, prefix in _plan(msg.TYPE.name):
        v = d[name]
        add(prefix)
        if kind == "P":
            add(np.asarray(v, dtype="<f8").tobytes())
        elif kind == "d":
            add(_F64.pack(v))
        elif kind == "v":
            add(_varint(int(v)))
        else:
            b = (np.asarray(v, dtype="<f8").tobytes() if kind == "p" else bytes(v) if kind == "b"
                 else v.encode("utf-8"))
            add(_varint(len(b)))
            add(b)
    return b"".join(parts)


@lru_cache(maxsize=None)
def _writer(type_name: str):
    """The protobuf writer of one type: the reference's statements for each field of its plan,
    in order, without the loop and its dispatch (the recorder writes ~2,000 messages a second).
    Built with ``exec`` from the plan; the names it uses are passed in."""
    env = {"_asarray": np.asarray, "_f64": _F64.pack, "_varint": _varint, "_join": b"".join}
    src = ["def to_protobuf(msg):", "    d = msg.__dict__"]
    out = []
    for i, (name, kind, prefix) in enumerate(_plan(type_name)):
        env[f"_p{i}"] = prefix
        v = f"v{i}"
        if kind == "P":
            src.append(f"    {v} = _asarray(d[{name!r}], dtype='<f8').tobytes()")
        elif kind == "d":
            src.append(f"    {v} = _f64(d[{name!r}])")
        elif kind == "v":
            src.append(f"    {v} = _varint(int(d[{name!r}]))")
        else:
            conv = {"p": f"_asarray(d[{name!r}], dtype='<f8').tobytes()", "b": f"bytes(d[{name!r}])",
                    "s": f"d[{name!r}].encode('utf-8')"}[kind]
            src += [f"    {v} = {conv}", f"    n{i} = _varint(len({v}))"]
            out += [f"_p{i}", f"n{i}", v]
            continue
        out += [f"_p{i}", v]
    src.append(f"    return _join(({', '.join(out)},))")
    return compile_function(src, env, qualname=f"to_protobuf[{type_name}]",
                            doc=f"Protobuf bytes of a {type_name}.")


def from_protobuf(type_name: str, data: bytes) -> Message:
    """A manifest message from its protobuf bytes (arrays as float64 numpy arrays, as decode gives)."""
    mt = message_types()[type_name]
    pb = _pool()[0][type_name].FromString(data)
    values = {}
    for f in mt.fields:
        v = getattr(pb, f.name)
        if f.kind == "array":
            a = np.array(v, dtype=np.float64)
            if a.size != f.count:
                raise ValueError(f"{type_name}.{f.name}: {a.size} values, expected {f.count}")
            values[f.name] = a
        elif f.kind == "varray":
            values[f.name] = np.array(v, dtype=np.float64)
        else:
            values[f.name] = float(v) if f.is_float else v
    return mt.make_owned(**values)


def proto_file() -> str:
    """The ``.proto`` source of the manifest's messages (units and frames as comments)."""
    lines = [f"// Generated from protocol/manifest.toml (python -m kinopush.protocol.proto).",
             'syntax = "proto3";', f"package {NAMESPACE};", ""]
    for name, mt in message_types().items():
        lines.append(f"// {mt.doc} (schema version {mt.version})")
        lines.append(f"message {name} {{")
        for i, (fname, ftype, unit, desc) in enumerate(mt.rows, 1):
            pt, rep = _proto_type(ftype)
            lines.append(f"  {'repeated ' if rep else ''}{pt} {fname} = {i};  // {ftype} [{unit}] {desc}")
        lines += ["}", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    print(proto_file())
