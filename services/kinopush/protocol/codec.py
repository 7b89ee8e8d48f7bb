"""Binary codec of the kinopush wire format (see README.md, "Encoding").

Frame layout, little-endian, no padding::

    magic      4 bytes  b"KPSH"
    wire_ver   u8       manifest wire_version (1)
    name_len   u8       length of the schema name
    name       ASCII    e.g. "kinopush.PlantState"
    schema_ver u16      message schema version
    body_len   u32      number of body bytes that follow
    body       fields in manifest order

Field types: see the manifest. ``str``: u32 byte count + UTF-8; ``bytes``: u32 byte count +
the raw bytes; ``f64[]``: u32 element count + that many f64 (a variable-length array, e.g. a
preview over a horizon the scenario sets); fixed-size scalars and ``f64[N]`` arrays.

A frame is rejected (``DecodeError``) when truncated or longer than declared, when the magic,
wire version, schema name or schema version is not the expected one, or when any f64 is not
finite (NaN/inf). Receivers count and log rejected frames and carry on.
"""
from __future__ import annotations

import base64
import math
import struct
from dataclasses import dataclass, field, make_dataclass
from functools import lru_cache

import numpy as np

from .manifest import load_manifest

MAGIC = b"KPSH"
NAMESPACE = "kinopush"
_F8 = np.dtype("<f8")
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
    kind: str        # "scalar", "array", "str" (also "bytes" fields: fmt "b"), "varray" (f64[]: u32 count + f64s)
    fmt: str         # struct code for scalar/array element; "b" for a bytes field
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
        #: names of the values of enum fields: {field: (name of 0, name of 1, ...)}
        self.enums: dict[str, tuple[str, ...]] = {k: tuple(v) for k, v in spec.get("enums", {}).items()}
        for fname in self.enums:
            if fname not in [r[0] for r in self.rows]:
                raise ValueError(f"manifest: enum for unknown field {name}.{fname}")
        for fname, ftype, _unit, _desc in spec["fields"]:
            if ftype in ("str", "bytes"):  # both: u32 byte count + the bytes (UTF-8 for str)
                self.fields.append(_Field(fname, "str", "b" if ftype == "bytes" else "", 1, False))
            elif ftype == "f64[]":
                self.fields.append(_Field(fname, "varray", "d", 0, True))
            elif ftype.startswith("f64[") and ftype.endswith("]"):
                self.fields.append(_Field(fname, "array", "d", int(ftype[4:-1]), True))
            elif ftype in _SCALAR:
                self.fields.append(_Field(fname, "scalar", _SCALAR[ftype], 1, ftype == "f64"))
            else:
                raise ValueError(f"manifest: unknown field type {ftype!r} for {name}.{fname}")
        name_b = self.schema.encode("ascii")
        self.header = MAGIC + struct.pack("<BB", wire_version, len(name_b)) + name_b + struct.pack(
            "<H", self.version)
        # Segments: runs of consecutive fixed-size fields (one struct each: its size is the
        # truncation check), strings and variable arrays; see _plan for how they are encoded
        # and decoded.
        self._segments: list[tuple[str, object, list[_Field]]] = []
        cur: list[_Field] = []
        for f in self.fields:
            if f.kind in ("str", "varray"):
                if cur:
                    self._segments.append(("fixed", struct.Struct("<" + "".join(
                        (str(x.count) if x.count > 1 else "") + x.fmt for x in cur)), cur))
                    cur = []
                self._segments.append((f.kind, None, [f]))
            else:
                cur.append(f)
        if cur:
            self._segments.append(("fixed", struct.Struct("<" + "".join(
                (str(x.count) if x.count > 1 else "") + x.fmt for x in cur)), cur))
        self.cls = make_dataclass(
            name, [(f.name, object, field(default=None)) for f in self.fields],
            bases=(Message,), kw_only=True, eq=False)
        self.cls.TYPE = self
        self.cls.__doc__ = self.doc
        self._names = frozenset(f.name for f in self.fields)
        self._make_plan = [(f.name, f.kind, f.count, f.is_float, f.fmt) for f in self.fields]
        self._header_len = len(self.header)
        self._plans = [self._plan(kind, st, flist) for kind, st, flist in self._segments]
        self._dplans = [(k, st.size if st is not None else 0,
                         self._decode_ops(dec) if k == "fixed" else (enc, dec))
                        for (k, enc, dec), (_k, st, _f) in zip(self._plans, self._segments)]
        self._eplan = self._encode_plan()
        # without strings and variable arrays the body length is a constant (encode checks
        # every array's length), so the header and length field are one prebuilt prefix
        self._prefix = None if any(k != "fixed" for k, _s, _f in self._segments) else (
            self.header + struct.pack("<I", sum(st.size for _k, st, _f in self._segments)))
        #: the encoder compiled from the plan (see _compile_encoder); also the message class's
        #: ``encode`` method
        self._encode = self._compile_encoder()
        self.cls.encode = self._encode

    @staticmethod
    def _decode_ops(dec):
        """A fixed segment's decoding ops: ("int", Struct, name); ("f64", n_values, members,
        [(name, slice of an array or None, index)]) a run holding an array (one copied block
        its arrays are views of); ("fsc", Struct, names) a run of f64 scalars only (struct
        gives the Python floats without a numpy block)."""
        ops = []
        for op in dec:
            if op[0] == "int":
                ops.append(op)
                continue
            _, n, members = op
            if any(count for _name, count, _start in members):
                ops.append(("f64", n, members, [(name, slice(start, start + count) if count else None, start)
                                                for name, count, start in members]))
            else:
                ops.append(("fsc", struct.Struct(f"<{n}d"), [name for name, _c, _s in members]))
        return ops

    def _encode_plan(self):
        """Encoding ops in field order: ("a", name, count) an f64[N] array, ("s", Struct,
        ((name, is_float), ...)) a run of consecutive scalars packed at once, and the
        segments' own ("str", ...) and ("varray", ...)."""
        ops = []
        for kind, enc, _dec in self._plans:
            if kind != "fixed":
                ops.append((kind, enc, _dec))
                continue
            for name, count, sc, is_float in enc:
                if count:
                    ops.append(("a", name, count))
                elif ops and ops[-1][0] == "s":
                    ops[-1] = ("s", ops[-1][1] + sc.format[1:], ops[-1][2] + ((name, is_float),))
                else:
                    ops.append(("s", sc.format, ((name, is_float),)))
        return [(k, struct.Struct(a), b) if k == "s" else (k, a, b) for k, a, b in ops]

    def _compile_encoder(self):
        """:meth:`encode_reference` unrolled for this type: the same statements in the same
        order for each op of the plan, without the loop over the plan and its dispatch (the
        hot loops encode ~2,000 frames a second). Built with ``exec`` as dataclasses build their
        methods; the names it uses are passed in, nothing is read from the manifest text."""
        env = {"_nd": np.ndarray, "_F8": _F8, "_asarray": np.asarray, "_u32": struct.Struct("<I").pack,
               "_join": b"".join, "_header": self.header, "_prefix": self._prefix}
        src = ["def encode(msg):", "    d = msg.__dict__"]
        out = []
        for i, (kind, a, b) in enumerate(self._eplan):
            v = f"v{i}"
            if kind == "a":
                env[f"_e{i}"] = f"{self.name}.{a}: expected {b} values"
                src += [f"    {v} = d[{a!r}]",
                        f"    if {v}.__class__ is not _nd or {v}.dtype is not _F8:",
                        f"        {v} = _asarray({v}, dtype='<f8')",
                        f"    if {v}.size != {b}:",
                        f"        raise ValueError(_e{i})",
                        f"    {v} = {v}.tobytes()"]
                out.append(v)
            elif kind == "s":
                env[f"_s{i}"] = a.pack
                args = ", ".join(f"float(d[{n!r}])" if f else f"int(d[{n!r}])" for n, f in b)
                src.append(f"    {v} = _s{i}({args})")
                out.append(v)
            elif kind == "str":
                src += [f"    {v} = d[{a!r}]" + ("" if b else ".encode('utf-8')"),
                        f"    n{i} = _u32(len({v}))"]
                out += [f"n{i}", v]
            else:  # "varray"
                src += [f"    {v} = _asarray(d[{a!r}], dtype='<f8').reshape(-1)",
                        f"    n{i} = _u32({v}.size)",
                        f"    {v} = {v}.tobytes()"]
                out += [f"n{i}", v]
        if self._prefix is not None:
            src.append(f"    return _join((_prefix, {', '.join(out)}))")
        else:
            src += [f"    body = ({', '.join(out)},)",
                    "    return _join((_header, _u32(sum(map(len, body))), *body))"]
        exec("\n".join(src), env)  # noqa: S102 - generated from the plan above
        fn = env["encode"]
        fn.__qualname__ = f"{self.name}.encode"
        fn.__doc__ = f"The wire frame of this {self.name} (bytes)."
        return fn

    @staticmethod
    def _plan(kind, st, flist):
        """Encode/decode plan of one segment. Encoding: one op per field (arrays as one
        little-endian float64 block, scalars with a 1-item struct). Decoding: runs of f64
        fields (one numpy block each) and integer scalars (struct)."""
        if kind == "str":
            return ("str", flist[0].name, flist[0].fmt == "b")
        if kind == "varray":
            return ("varray", flist[0].name, None)
        enc = []  # (name, count of an array or 0 for a scalar, struct of a scalar, is_float)
        dec = []  # ("f64", n_values, [(name, count or 0 for a scalar, start)]) | ("int", Struct, name)
        for f in flist:
            sc = struct.Struct("<" + f.fmt)
            enc.append((f.name, f.count if f.kind == "array" else 0, sc, f.is_float))
            if f.is_float:
                if not dec or dec[-1][0] != "f64":
                    dec.append(("f64", 0, []))
                _, n, members = dec[-1]
                members.append((f.name, f.count if f.kind == "array" else 0, n))
                dec[-1] = ("f64", n + f.count, members)
            else:
                dec.append(("int", sc, f.name))
        return ("fixed", enc, dec)

    def _new(self, values: dict) -> Message:
        # same object the dataclass __init__ builds (no __post_init__, not frozen), without
        # the keyword-argument overhead
        msg = object.__new__(self.cls)
        msg.__dict__.update(values)
        return msg

    # -- construction -------------------------------------------------------------------
    def make(self, **values) -> Message:
        """Build a message; arrays become float64 numpy arrays, missing fields zero/empty."""
        if not self._names.issuperset(values):
            unknown = set(values) - self._names
            raise TypeError(f"{self.name}: unknown field(s) {sorted(unknown)}")
        out = {}
        get = values.get
        for name, kind, count, is_float, fmt in self._make_plan:
            v = get(name)
            if kind == "array":
                # always a copy: callers pass views into simulator buffers that change later
                if v is None:
                    a = np.zeros(count)
                else:
                    a = np.array(v, dtype=np.float64)
                    if a.ndim != 1:
                        a = a.reshape(-1)
                if a.shape[0] != count:
                    raise ValueError(f"{self.name}.{name}: expected {count} values, got {a.size}")
                out[name] = a
            elif kind == "varray":
                out[name] = np.zeros(0) if v is None else np.array(v, dtype=np.float64).reshape(-1)
            elif kind == "str":
                if fmt:  # a bytes field (text is taken as its UTF-8 bytes)
                    out[name] = b"" if v is None else (v.encode("utf-8") if isinstance(v, str) else bytes(v))
                else:
                    out[name] = "" if v is None else str(v)
            else:
                out[name] = (0.0 if is_float else 0) if v is None else (
                    float(v) if is_float else int(v))
        return self._new(out)

    def make_owned(self, **values) -> Message:
        """Trusted fast path of :meth:`make` for hot loops: no conversion, no copy, no check.

        The caller passes EVERY field, already of the right type (float64 1-D numpy arrays
        of the declared length, Python int/float, str) and hands the arrays over: they must
        not be views of buffers that change later (copy them first, e.g. into one fresh
        array and pass slices of it). Equal to ``make(**values)`` for such values.
        """
        return self._new(values)

    # -- codec --------------------------------------------------------------------------
    def encode(self, msg: Message) -> bytes:
        """The wire frame of ``msg`` (bytes); ValueError if an array has the wrong length."""
        return self._encode(msg)

    def encode_reference(self, msg: Message) -> bytes:
        """:meth:`encode` by walking the plan: the reference the compiled encoder is checked
        against (tests)."""
        prefix = self._prefix
        parts = [self.header, b""] if prefix is None else [prefix]
        d = msg.__dict__
        for kind, a, b in self._eplan:
            if kind == "a":  # a, b: name, count
                v = d[a]
                # a float64 ndarray is written as it is (what asarray would return)
                if v.__class__ is not np.ndarray or v.dtype is not _F8:
                    v = np.asarray(v, dtype="<f8")
                if v.size != b:
                    raise ValueError(f"{self.name}.{a}: expected {b} values")
                parts.append(v.tobytes())  # C order == reshape(-1)
            elif kind == "s":  # a, b: Struct, ((name, is_float), ...)
                parts.append(a.pack(*[float(d[n]) if f else int(d[n]) for n, f in b]))
            elif kind == "str":  # a, b: name, is a bytes field
                v = d[a] if b else d[a].encode("utf-8")
                parts.append(struct.pack("<I", len(v)))
                parts.append(v)
            else:  # "varray"; a: name
                v = np.asarray(d[a], dtype="<f8").reshape(-1)
                parts.append(struct.pack("<I", v.size))
                parts.append(v.tobytes())
        if prefix is None:
            parts[1] = struct.pack("<I", sum(map(len, parts)) - self._header_len)
        return b"".join(parts)

    def decode(self, data: bytes | bytearray | memoryview) -> Message:
        data = bytes(data)
        hlen = self._header_len
        if not data.startswith(self.header):
            self._reject_header(data)
        if len(data) < hlen + 4:
            raise DecodeError("truncated", "header cut short", schema=self.schema)
        (blen,) = struct.unpack_from("<I", data, hlen)
        off = hlen + 4
        if len(data) - off != blen:
            raise DecodeError("truncated" if len(data) - off < blen else "trailing_bytes",
                              f"body is {len(data) - off} bytes, header says {blen}",
                              schema=self.schema)
        out = {}
        for kind, st_size, dec in self._dplans:
            if kind in ("str", "varray"):
                # u32 count, then the bytes (str, bytes) or count f64 (varray)
                name, is_bytes = dec
                what, width = ("string", 1) if kind == "str" else ("array", 8)
                if off + 4 > len(data):
                    raise DecodeError("truncated", f"{what} {name} cut short", schema=self.schema)
                (n,) = struct.unpack_from("<I", data, off)
                off += 4
                if off + width * n > len(data):
                    raise DecodeError("truncated", f"{what} {name} cut short", schema=self.schema)
                if kind == "str":
                    try:
                        out[name] = data[off:off + n] if is_bytes else data[off:off + n].decode("utf-8")
                    except UnicodeDecodeError as exc:
                        raise DecodeError("bad_string", f"{name}: {exc}", schema=self.schema) from None
                else:
                    arr = np.frombuffer(data, dtype="<f8", count=n, offset=off).astype(np.float64)
                    if not np.isfinite(arr).all():
                        raise DecodeError("non_finite", f"{self.name}.{name} holds NaN/inf", schema=self.schema)
                    out[name] = arr
                off += width * n
                continue
            if off + st_size > len(data):
                raise DecodeError("truncated", "fixed fields cut short", schema=self.schema)
            for op in dec:
                if op[0] == "int":
                    out[op[2]] = op[1].unpack_from(data, off)[0]
                    off += op[1].size
                    continue
                if op[0] == "fsc":
                    _, st, names = op
                    for name, v in zip(names, st.unpack_from(data, off)):
                        if not math.isfinite(v):
                            raise DecodeError("non_finite", f"{self.name}.{name} holds NaN/inf",
                                              schema=self.schema)
                        out[name] = v
                    off += st.size
                    continue
                _, n, members, views = op
                # a writable native float64 copy; arrays are views of it (as make() builds)
                arr = np.frombuffer(data, dtype="<f8", count=n, offset=off).astype(np.float64)
                off += 8 * n
                # a finite sum means every value is finite (NaN/inf propagate); a sum that
                # overflows is checked value by value
                if not math.isfinite(np.add.reduce(arr)) and not np.isfinite(arr).all():
                    bad = [name for name, count, start in members
                           if not np.isfinite(arr[start:start + max(count, 1)]).all()]
                    raise DecodeError("non_finite", f"{self.name}.{bad[0]} holds NaN/inf",
                                      schema=self.schema)
                for name, sl, i in views:
                    out[name] = arr[sl] if sl is not None else float(arr[i])
        if off != len(data):
            raise DecodeError("trailing_bytes", f"{len(data) - off} bytes left over", schema=self.schema)
        if self.name == "FrameLog":  # its bytes must split into frames (each is checked on its key)
            unpack_frames(out["frames"])
        return self._new(out)

    def _reject_header(self, data: bytes) -> None:
        """Raise the DecodeError of a frame whose header is not this type's (a slow path)."""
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
        raise DecodeError("bad_header", "malformed header", schema=schema)  # not reached

    def enum_value(self, field: str, name: str) -> int:
        """The wire value of enum ``field``'s value ``name`` (ValueError if it has none)."""
        try:
            return self.enums[field].index(name)
        except (KeyError, ValueError):
            raise ValueError(f"{self.name}.{field}: no enum value {name!r}") from None

    def enum_name(self, field: str, value: int) -> str:
        """The name of enum ``field``'s wire value (``'?N'`` for a value without a name)."""
        names = self.enums[field]
        return names[value] if 0 <= value < len(names) else f"?{value}"

    def to_dict(self, msg: Message, *, enum_names: bool = False) -> dict:
        """Fields as plain Python values (arrays as lists); enum fields as their names when
        ``enum_names``."""
        def value(f):
            v = getattr(msg, f.name)
            if f.kind in ("array", "varray"):
                return v.tolist()
            return base64.b64encode(v).decode("ascii") if f.fmt == "b" else v  # (bytes: base64)
        out = {f.name: value(f) for f in self.fields}
        if enum_names:
            for name in self.enums:
                out[name] = self.enum_name(name, out[name])
        return out

    def describe(self, field: str, desc: str) -> str:
        """A field's meaning for the docs: enum fields list their values."""
        if field not in self.enums:
            return desc
        return f"{desc}: " + ", ".join(f"{i} {n}" for i, n in enumerate(self.enums[field]))

    def json_schema(self) -> dict:
        props = {}
        for (fname, ftype, unit, desc), f in zip(self.rows, self.fields):
            d = {"description": f"{self.describe(fname, desc)} [{unit}]"}
            if f.kind == "array":
                d.update(type="array", items={"type": "number"}, minItems=f.count, maxItems=f.count)
            elif f.kind == "varray":
                d.update(type="array", items={"type": "number"})
            elif f.kind == "str":
                d["type"] = "string"
                if f.fmt == "b":
                    d["contentEncoding"] = "base64"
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


def pack_frames(frames) -> bytes:
    """A FrameLog's ``frames`` field: each frame as a u32 byte length + the frame."""
    return b"".join(struct.pack("<I", len(f)) + f for f in frames)


def unpack_frames(blob: bytes) -> list[bytes]:
    """The frames of a FrameLog's ``frames`` field (DecodeError when the lengths do not add up)."""
    out, off, n = [], 0, len(blob)
    while off < n:
        if off + 4 > n:
            raise DecodeError("truncated", "frame length cut short", schema=f"{NAMESPACE}.FrameLog")
        (m,) = struct.unpack_from("<I", blob, off)
        off += 4
        if off + m > n:
            raise DecodeError("truncated", "frame cut short", schema=f"{NAMESPACE}.FrameLog")
        out.append(blob[off:off + m])
        off += m
    return out
