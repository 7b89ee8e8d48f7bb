"""Protobuf form of the manifest's messages: the encoding of recordings (run.mcap).

The schemas are generated from ``manifest.toml`` (one source of truth), so a recording carries
them as a protobuf FileDescriptorSet and any protobuf-aware MCAP tool (Foxglove, the ``mcap``
Python reader with ``mcap-protobuf-support``, ``mcap`` CLI) decodes it with nothing of ours.
Field mapping: ``u8``/``u16``/``u32`` -> ``uint32``, ``u64`` -> ``uint64``, ``i32`` -> ``int32``,
``f64`` -> ``double``, ``f64[N]`` and ``f64[]`` -> ``repeated double`` (packed), ``str`` ->
``string``; field numbers follow the manifest order from 1. Doubles are IEEE 754 bit patterns
in both encodings, so wire -> protobuf -> wire is exact (tested).

The wire itself stays the manifest's binary frames (protocol/README.md).
:func:`proto_file` prints the ``.proto`` text for people who want to generate code.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .codec import NAMESPACE, Message, message_types

_INT = {"u8": "uint32", "u16": "uint32", "u32": "uint32", "u64": "uint64", "i32": "int32"}


def _proto_type(ftype: str) -> tuple[str, bool]:
    """(protobuf scalar type, repeated) of a manifest field type."""
    if ftype == "str":
        return "string", False
    if ftype.startswith("f64["):
        return "double", True
    if ftype == "f64":
        return "double", False
    return _INT[ftype], False


@lru_cache(maxsize=1)
def _pool():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    FT = descriptor_pb2.FieldDescriptorProto
    kinds = {"string": FT.TYPE_STRING, "double": FT.TYPE_DOUBLE, "uint32": FT.TYPE_UINT32,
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


def to_protobuf(msg: Message) -> bytes:
    mt = msg.TYPE
    pb = _pool()[0][mt.name]()
    d = msg.__dict__
    for f in mt.fields:
        v = d[f.name]
        if f.kind in ("array", "varray"):
            getattr(pb, f.name).extend(np.asarray(v, float).tolist())
        else:
            setattr(pb, f.name, v)
    return pb.SerializeToString()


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
