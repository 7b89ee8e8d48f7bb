"""Binary codec of the kinopush wire format (see README.md, "Encoding").

Frame layout, little-endian, no padding::

    magic      4 bytes  b"KPSH"
    wire_ver   u8       manifest wire_version (1)
    name_len   u8       length of the schema name
    name       ASCII    e.g. "kinopush.PlantState"
    schema_ver u16      message schema version
    body_len   u32      number of body bytes that follow
    body       fields in manifest order

A frame is rejected (``DecodeError``) when truncated or longer than declared, when the magic,
wire version, schema name or schema version is not the expected one, or when any f64 is not
finite (NaN/inf). Receivers count and log rejected frames and carry on.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, fields as dc_fields, make_dataclass
from functools import lru_cache

import numpy as np

from .manifest import load_manifest

MAGIC = b"KPSH"
NAMESPACE = "kinopush"
_SCALAR = {"u8": "B", "u16": "H", "u32": "I", "u64": "Q", "i32": "i", "f64": "d"}


class DecodeError(ValueError):
    """A payload that cannot be accepted. ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, detail: str, *, schema: str | None = None):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.schema = schema


@dataclass(frozen=True)
class _Field:
    name: str
    kind: str        # "scalar", "array", "str"
    fmt: str         # struct code for scalar/array element
    count: int       # array length (1 for scalar)
    is_float: bool


class Message:
    """Base of generated message dataclasses; ``TYPE`` is set on each subclass."""

    TYPE: "MessageType"

    def encode(self) -> bytes:
        return self.TYPE.encode(self)


class MessageType:
    """One schema of the manifest: a generated dataclass plus its encoder/decoder."""

    def __init__(self, name: str, spec: dict, wire_version: int):
        self.name = name
        self.schema = f"{NAMESPACE}.{name}"
        self.version = int(spec["version"])
        self.doc = spec.get("doc", "")
        self.wire_version = wire_version
        self.fields: list[_Field] = []
        self.rows = spec["fields"]
        for fname, ftype, _unit, _desc in spec["fields"]:
            if ftype == "str":
                self.fields.append(_Field(fname, "str", "", 1, False))
            elif ftype.startswith("f64[") and ftype.endswith("]"):
                self.fields.append(_Field(fname, "array", "d", int(ftype[4:-1]), True))
            elif ftype in _SCALAR:
                self.fields.append(_Field(fname, "scalar", _SCALAR[ftype], 1, ftype == "f64"))
            else:
                raise ValueError(f"manifest: unknown field type {ftype!r} for {name}.{fname}")
        name_b = self.schema.encode("ascii")
        self.header = MAGIC + struct.pack("<BB", wire_version, len(name_b)) + name_b + struct.pack(
            "<H", self.version)
        # Group consecutive fixed-size fields into one struct for speed.
        self._segments: list[tuple[str, object, list[_Field]]] = []
        cur: list[_Field] = []
        for f in self.fields:
            if f.kind == "str":
                if cur:
                    self._segments.append(("fixed", struct.Struct("<" + "".join(
                        (str(x.count) if x.count > 1 else "") + x.fmt for x in cur)), cur))
                    cur = []
                self._segments.append(("str", None, [f]))
            else:
                cur.append(f)
        if cur:
            self._segments.append(("fixed", struct.Struct("<" + "".join(
                (str(x.count) if x.count > 1 else "") + x.fmt for x in cur)), cur))
        self._layout: dict[int, list] = {}
        self._float_idx: dict[int, object] = {}
        for kind, st, flist in self._segments:
            if kind != "fixed":
                continue
            lay, i, fl = [], 0, []
            for f in flist:
                if f.kind == "array":
                    lay.append((f, slice(i, i + f.count)))
                    fl.extend(range(i, i + f.count))
                    i += f.count
                else:
                    lay.append((f, i))
                    if f.is_float:
                        fl.append(i)
                    i += 1
            self._layout[id(st)] = lay
            self._float_idx[id(st)] = np.array(fl, dtype=int) if fl else None
        self.cls = make_dataclass(
            name, [(f.name, object, field(default=None)) for f in self.fields],
            bases=(Message,), kw_only=True, eq=False)
        self.cls.TYPE = self
        self.cls.__doc__ = self.doc

    # -- construction -------------------------------------------------------------------
    def make(self, **values) -> Message:
        """Build a message; arrays become float64 numpy arrays, missing fields zero/empty."""
        unknown = set(values) - {f.name for f in self.fields}
        if unknown:
            raise TypeError(f"{self.name}: unknown field(s) {sorted(unknown)}")
        out = {}
        for f in self.fields:
            v = values.get(f.name)
            if f.kind == "array":
                # always a copy: callers pass views into simulator buffers that change later
                a = np.zeros(f.count) if v is None else np.array(v, dtype=np.float64).reshape(-1)
                if a.shape != (f.count,):
                    raise ValueError(f"{self.name}.{f.name}: expected {f.count} values, got {a.size}")
                out[f.name] = a
            elif f.kind == "str":
                out[f.name] = "" if v is None else str(v)
            else:
                out[f.name] = (0.0 if f.is_float else 0) if v is None else (
                    float(v) if f.is_float else int(v))
        return self.cls(**out)

    # -- codec --------------------------------------------------------------------------
    def encode(self, msg: Message) -> bytes:
        parts = []
        for kind, st, flist in self._segments:
            if kind == "str":
                b = getattr(msg, flist[0].name).encode("utf-8")
                parts.append(struct.pack("<I", len(b)) + b)
            else:
                vals = []
                for f in flist:
                    v = getattr(msg, f.name)
                    if f.kind == "array":
                        a = np.asarray(v, dtype=np.float64).reshape(-1)
                        if a.size != f.count:
                            raise ValueError(f"{self.name}.{f.name}: expected {f.count} values")
                        vals.extend(a.tolist())
                    else:
                        vals.append(float(v) if f.is_float else int(v))
                parts.append(st.pack(*vals))
        body = b"".join(parts)
        return self.header + struct.pack("<I", len(body)) + body

    def decode(self, data: bytes | bytearray | memoryview) -> Message:
        data = bytes(data)
        hlen = len(self.header)
        if len(data) < 4 or data[:4] != MAGIC:
            raise DecodeError("bad_magic", "payload does not start with KPSH", schema=self.schema)
        schema, version, wire = peek_schema(data)
        if wire != self.wire_version:
            raise DecodeError("wire_version", f"wire version {wire}, expected {self.wire_version}",
                              schema=schema)
        if schema != self.schema:
            raise DecodeError("wrong_type", f"got {schema}, expected {self.schema}", schema=schema)
        if version != self.version:
            raise DecodeError("schema_version", f"{schema} v{version}, expected v{self.version}",
                              schema=schema)
        if len(data) < hlen + 4:
            raise DecodeError("truncated", "header cut short", schema=schema)
        (blen,) = struct.unpack_from("<I", data, hlen)
        off = hlen + 4
        if len(data) - off != blen:
            raise DecodeError("truncated" if len(data) - off < blen else "trailing_bytes",
                              f"body is {len(data) - off} bytes, header says {blen}", schema=schema)
        out = {}
        for kind, st, flist in self._segments:
            if kind == "str":
                if off + 4 > len(data):
                    raise DecodeError("truncated", f"string {flist[0].name} cut short", schema=schema)
                (n,) = struct.unpack_from("<I", data, off)
                off += 4
                if off + n > len(data):
                    raise DecodeError("truncated", f"string {flist[0].name} cut short", schema=schema)
                try:
                    out[flist[0].name] = data[off:off + n].decode("utf-8")
                except UnicodeDecodeError as exc:
                    raise DecodeError("bad_string", f"{flist[0].name}: {exc}", schema=schema) from None
                off += n
            else:
                if off + st.size > len(data):
                    raise DecodeError("truncated", "fixed fields cut short", schema=schema)
                vals = st.unpack_from(data, off)
                off += st.size
                arr = np.array(vals, dtype=np.float64)
                fidx = self._float_idx[id(st)]
                if fidx is not None and not np.isfinite(arr[fidx]).all():
                    bad = [f.name for f, sl in self._layout[id(st)] if f.is_float
                           and not np.isfinite(arr[sl]).all()]
                    raise DecodeError("non_finite", f"{self.name}.{bad[0]} holds NaN/inf",
                                      schema=schema)
                for f, sl in self._layout[id(st)]:
                    out[f.name] = arr[sl] if f.kind == "array" else vals[sl]
        if off != len(data):
            raise DecodeError("trailing_bytes", f"{len(data) - off} bytes left over", schema=schema)
        return self.cls(**out)

    def to_dict(self, msg: Message) -> dict:
        return {f.name: (getattr(msg, f.name).tolist() if f.kind == "array" else getattr(msg, f.name))
                for f in self.fields}

    def json_schema(self) -> dict:
        props = {}
        for (fname, ftype, unit, desc), f in zip(self.rows, self.fields):
            d = {"description": f"{desc} [{unit}]"}
            if f.kind == "array":
                d.update(type="array", items={"type": "number"}, minItems=f.count, maxItems=f.count)
            elif f.kind == "str":
                d["type"] = "string"
            else:
                d["type"] = "number" if f.is_float else "integer"
            props[fname] = d
        return {"title": self.schema, "type": "object", "properties": props,
                "x-kinopush-version": self.version, "x-kinopush-fields": self.rows}


def peek_schema(data: bytes) -> tuple[str, int, int]:
    """Return (schema name, schema version, wire version) of a frame without decoding it."""
    if len(data) < 6 or data[:4] != MAGIC:
        raise DecodeError("bad_magic", "payload does not start with KPSH")
    wire, n = data[4], data[5]
    if len(data) < 6 + n + 2:
        raise DecodeError("truncated", "header cut short")
    try:
        name = data[6:6 + n].decode("ascii")
    except UnicodeDecodeError:
        raise DecodeError("bad_header", "schema name is not ASCII") from None
    (ver,) = struct.unpack_from("<H", data, 6 + n)
    return name, ver, wire


@lru_cache(maxsize=1)
def message_types() -> dict[str, MessageType]:
    m = load_manifest()
    return {name: MessageType(name, spec, m.wire_version) for name, spec in m.messages.items()}


def encode(msg: Message) -> bytes:
    return msg.TYPE.encode(msg)


def decode(data: bytes, *, expected: str | None = None) -> Message:
    """Decode a frame; with ``expected`` (type name) a frame of another type is rejected."""
    types = message_types()
    if expected is not None:
        return types[expected].decode(data)
    schema, _v, _w = peek_schema(bytes(data))
    name = schema.removeprefix(NAMESPACE + ".")
    if name not in types or not schema.startswith(NAMESPACE + "."):
        raise DecodeError("unknown_type", f"unknown schema {schema}", schema=schema)
    return types[name].decode(data)


def peek_tick(data: bytes) -> int | None:
    """The ``tick`` of a frame whose first field is ``tick: u64``, without decoding it.

    Lets a receiver skip frames it does not need (e.g. the controller only uses every 40th
    state). Returns None when the frame is too short or the type has no leading tick.
    """
    if len(data) < 6:
        return None
    n = data[5]
    off = 6 + n + 2 + 4
    if len(data) < off + 8:
        return None
    name = bytes(data[6:6 + n]).decode("ascii", "replace").removeprefix(NAMESPACE + ".")
    mt = message_types().get(name)
    if mt is None or not mt.fields or mt.fields[0].name != "tick" or mt.fields[0].fmt != "Q":
        return None
    return struct.unpack_from("<Q", data, off)[0]
