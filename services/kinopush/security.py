"""Zenoh security of a run: who may connect (user/password) and who may publish what (ACL).

With security on (``--secure [DIR]`` or ``KINOPUSH_SECURE=DIR``), every session authenticates
with Zenoh's own user/password mechanism (``transport/auth/usrpwd``) as one identity - a
service name, ``supervisor``, or ``observer`` (read-only: echo, viewers) - and the router's
``access_control`` (default: deny) lets each identity publish only the keys
protocol/manifest.toml names it the publisher of: only the plant puts plant/state, only the
mapper puts mapper/joint_cmd, each service only its own status and liveliness token, only the
publisher of a latched key answers queries on it. Everyone authenticated may subscribe and
query. :func:`acl` derives the rules from the manifest, so they follow it.

A credentials directory (``kinopush secure init DIR``) holds ``<identity>.key`` (the
password, mode 0600: give each container only its own), ``passwords.txt`` (the router's
dictionary) and ``zenohd.json5`` (the same router settings for the zenohd binary or the
official image). Services are clients of the router in secure mode: peer-to-peer links would
bypass its access control. User/password authenticates; it does not encrypt: across machines,
add TLS endpoints (Zenoh's ``transport/link/tls``) to the same config.
"""
from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from kinopush.protocol import load_manifest

SECURE_ENV = "KINOPUSH_SECURE"
PASSWORDS_FILE = "passwords.txt"
ZENOHD_CONFIG = "zenohd.json5"
OBSERVER = "observer"
#: what a subscriber may do (ingress: the session asks; egress: the router delivers)
_READ = ["declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query"]
_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
        "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


class SecurityError(RuntimeError):
    """Missing or unreadable credentials."""


def identities(man=None) -> tuple[str, ...]:
    man = man or load_manifest()
    return (*man.services, "supervisor", OBSERVER)


def acl(man=None) -> dict:
    """The router's ``access_control`` config, derived from the manifest's publishers."""
    man = man or load_manifest()
    ns = man.key_prefix.format(run="*").split("/")[0]
    everything = f"{ns}/**"
    rules = [
        {"id": "deliver", "messages": _ALL, "flows": ["egress"], "permission": "allow",
         "key_exprs": [everything]},
        {"id": "read", "messages": _READ, "flows": ["ingress"], "permission": "allow",
         "key_exprs": [everything]},
    ]
    policies = [{"rules": ["deliver", "read"], "subjects": list(identities(man))}]
    for who in identities(man):
        if who == OBSERVER:
            continue
        puts, latched = [], []
        for k in man.keys:
            if k.publisher == who:
                puts.append(k.key.format(run="*"))
                if k.latched:
                    latched.append(k.key.format(run="*"))
            elif k.publisher == "any":  # e.g. */status: each its own
                puts.append(k.key.replace("/*/", f"/{who}/").format(run="*"))
        rules.append({"id": f"{who}-put", "messages": ["put"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": puts})
        rules.append({"id": f"{who}-alive", "messages": ["liveliness_token"], "flows": ["ingress"],
                      "permission": "allow",
                      "key_exprs": [man.liveliness.format(run="*", service=who),
                                    man.waiting.format(run="*", service=who)]})
        mine = [f"{who}-put", f"{who}-alive"]
        if latched:
            rules.append({"id": f"{who}-latched", "messages": ["declare_queryable", "reply"],
                          "flows": ["ingress"], "permission": "allow", "key_exprs": latched})
            mine.append(f"{who}-latched")
        policies.append({"rules": mine, "subjects": [who]})
    subjects = [{"id": who, "usernames": [who]} for who in identities(man)]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def init(directory: Path) -> Path:
    """Write fresh credentials for every identity and the router's settings into ``directory``
    (created mode 0700). Returns it."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    lines = []
    for who in identities():
        pw = secrets.token_urlsafe(24)
        _write_private(d / f"{who}.key", pw + "\n")
        lines.append(f"{who}:{pw}")
    _write_private(d / PASSWORDS_FILE, "\n".join(lines) + "\n")
    zenohd = {"mode": "router", "listen": {"endpoints": ["tcp/0.0.0.0:7447"]},
              "scouting": {"multicast": {"enabled": False}},
              "transport": {"auth": {"usrpwd": {"dictionary_file": f"/secure/{PASSWORDS_FILE}"}}},
              "access_control": acl()}
    (d / ZENOHD_CONFIG).write_text(
        "// kinopush router settings for zenohd / the official image (kinopush secure init);\n"
        "// mount this directory at /secure. Access control: kinopush.security.acl (from the manifest).\n"
        + json.dumps(zenohd, indent=2) + "\n")
    return d


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def router_config(directory: Path) -> dict:
    """Zenoh config settings (path -> value) of a router that authenticates and enforces the ACL."""
    p = Path(directory) / PASSWORDS_FILE
    if not p.is_file():
        raise SecurityError(f"no {PASSWORDS_FILE} in {directory} (make one with: kinopush secure init DIR)")
    return {"transport/auth/usrpwd/dictionary_file": str(p.resolve()), "access_control": acl()}


def client_config(directory: Path, identity: str) -> dict:
    """Zenoh config settings (path -> value) of a session that logs in as ``identity``."""
    p = Path(directory) / f"{identity}.key"
    try:
        pw = p.read_text().strip()
    except OSError as exc:
        raise SecurityError(f"cannot read the credentials of '{identity}' ({p}): "
                            f"{exc.strerror or exc}") from None
    return {"transport/auth/usrpwd/user": identity, "transport/auth/usrpwd/password": pw}


def secure_dir(arg: str | None) -> Path | None:
    """The credentials directory from a ``--secure DIR`` argument or ``KINOPUSH_SECURE``."""
    v = arg or os.environ.get(SECURE_ENV) or None
    return Path(v) if v else None
