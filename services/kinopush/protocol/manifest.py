"""Load ``manifest.toml``: keys, publishers, rates and message schemas."""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from kinopush import SHARE_DIR

MANIFEST_PATH = SHARE_DIR / "protocol" / "manifest.toml"


@dataclass(frozen=True, kw_only=True)
class KeySpec:
    key: str          #: key expression template with ``{run}``
    type: str         #: message type name
    publisher: str    #: service name, "supervisor" (the launcher) or "any"
    rate_hz: float    #: nominal rate; 0 for latched one-shot messages and event keys
    latched: bool     #: also served by a queryable so late joiners can fetch it
    event: bool = False   #: published on an event (no rate), not latched
    #: key expression template of the FrameLog that carries this key's frames to recorders
    #: (recorders do not subscribe this key), or None
    recorded_in: str | None = None
    #: False: a copy of another key's frames (recorders skip it)
    recorded: bool = True

    @property
    def service(self) -> str:
        return self.key.split("/")[2]

    @property
    def signal(self) -> str:
        return self.key.split("/")[3]

    def expr(self, run: str) -> str:
        return self.key.format(run=run)


@dataclass(frozen=True, kw_only=True)
class Manifest:
    wire_version: int
    key_prefix: str
    liveliness: str
    waiting: str
    services: tuple[str, ...]
    messages: dict
    keys: tuple[KeySpec, ...]

    def key(self, service: str, signal: str) -> KeySpec:
        for k in self.keys:
            if k.service == service and k.signal == signal:
                return k
        for k in self.keys:  # wildcard publisher (status)
            if k.service == "*" and k.signal == signal:
                return k
        raise KeyError(f"no key {service}/{signal} in the manifest")

    def expr(self, service: str, signal: str, *, run: str) -> str:
        spec = self.key(service, signal)
        return spec.key.replace("*", service).format(run=run)

    def alive_expr(self, service: str, *, run: str) -> str:
        return self.liveliness.format(run=run, service=service)

    def waiting_expr(self, service: str, *, run: str) -> str:
        """The token of a service waiting for run ``run``'s supervisor (it serves only that run)."""
        return self.waiting.format(run=run, service=service)

    def type_for_expr(self, expr: str) -> str | None:
        """Message type of a concrete key expression (``kinopush/<run>/<service>/<signal>``)."""
        parts = expr.split("/")
        if len(parts) != 4:
            return None
        for k in self.keys:
            kp = k.key.split("/")
            if all(a == b or a in ("*", "{run}") for a, b in zip(kp, parts)):
                return k.type
        return None


    def recorded_keys(self) -> tuple[KeySpec, ...]:
        """Keys a recorder subscribes: recorded, and not carried by a FrameLog."""
        return tuple(k for k in self.keys if k.recorded and k.recorded_in is None)

    def logged_key(self, log_key: str, type_name: str) -> KeySpec:
        """The key whose ``type_name`` frames the FrameLog ``log_key`` (template) carries."""
        for k in self.keys:
            if k.recorded_in == log_key and k.type == type_name and k.recorded:
                return k
        raise KeyError(f"no key of type {type_name} recorded in {log_key}")


@lru_cache(maxsize=4)
def load_manifest(path: Path = MANIFEST_PATH) -> Manifest:
    data = tomllib.loads(Path(path).read_text())
    keys = tuple(KeySpec(key=k["key"], type=k["type"], publisher=k["publisher"],
                         rate_hz=float(k["rate_hz"]), latched=bool(k.get("latched", False)),
                         event=bool(k.get("event", False)),
                         recorded_in=k.get("recorded_in"), recorded=bool(k.get("recorded", True)))
                 for k in data["keys"])
    return Manifest(wire_version=int(data["wire_version"]), key_prefix=data["key_prefix"],
                    liveliness=data["liveliness"], waiting=data["waiting"], services=tuple(data["services"]),
                    messages=data["messages"], keys=keys)
