"""kinopush wire protocol: manifest, message types and the binary codec.

Everything here follows ``manifest.toml`` (the one source of truth for keys, types, rates and
publishers). See ``README.md`` for the wire format. No Zenoh import here: the protocol is
transport-independent.
"""
from .codec import (DecodeError, Message, MessageType, decode, encode, message_types, pack_frames,
                    peek_schema, peek_tick, unpack_frames)
from .manifest import KeySpec, Manifest, load_manifest

__all__ = ["DecodeError", "KeySpec", "Manifest", "Message", "MessageType", "decode", "encode",
           "load_manifest", "message_types", "pack_frames", "peek_schema", "peek_tick", "unpack_frames"]
