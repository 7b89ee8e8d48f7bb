"""Generate the key and message tables of protocol/README.md (and the README key table)
from manifest.toml, so the docs cannot drift: ``python -m kinopush.protocol.docs --write``.
A test checks that both READMEs hold the current tables.
"""
from __future__ import annotations

import sys
from pathlib import Path

from kinopush import SHARE_DIR

from .codec import message_types
from .manifest import load_manifest

#: the wire docs, and the project README beside them (present in a source checkout only)
PROTOCOL_README = (SHARE_DIR / "protocol" / "README.md").resolve()
PROJECT_README = PROTOCOL_README.parents[1] / "README.md"
BEGIN, END = "<!-- BEGIN GENERATED: {} -->", "<!-- END GENERATED: {} -->"


def key_table() -> str:
    man = load_manifest()
    rows = ["| key expression | message type | publisher | rate |", "| --- | --- | --- | --- |"]
    for k in man.keys:
        rate = "latched (also a queryable)" if k.latched else (f"{k.rate_hz:g} Hz" if k.rate_hz > 0 else "on event")
        if k.signal in ("wrench", "preview"):
            rate += " (scenario `controller.rate_hz`)"
        if k.signal == "status":
            rate = "1 Hz and on change"
        rows.append(f"| `{k.key}` | `{k.type}` | {k.publisher} | {rate} |")
    rows.append(f"| `{man.liveliness}` | liveliness token | each service and the supervisor | while alive |")
    rows.append(f"| `{man.waiting}` | liveliness token | a service started for one run id (`--run`) | from its start until it has served that run |")
    return "\n".join(rows)


def message_tables() -> str:
    out = []
    for name, mt in message_types().items():
        size = _fixed_size(mt)
        out.append(f"### {name} (schema `{mt.schema}`, version {mt.version})\n\n{mt.doc}\n")
        out.append("| # | field | type | unit / frame | meaning |\n| --- | --- | --- | --- | --- |")
        for i, (f, t, u, d) in enumerate(mt.rows):
            out.append(f"| {i} | `{f}` | `{t}` | {u} | {mt.describe(f, d)} |")
        out.append(f"\nBody size: {size}.\n")
    return "\n".join(out)


def _fixed_size(mt) -> str:
    n, var = 0, False
    for f in mt.fields:
        if f.kind in ("str", "varray"):
            n += 4
            var = True
        else:
            n += {"B": 1, "H": 2, "I": 4, "Q": 8, "i": 4, "d": 8}[f.fmt] * f.count
    return f"{n} bytes + string and f64[] bytes" if var else f"{n} bytes"


def render(text: str, name: str, content: str) -> str:
    b, e = BEGIN.format(name), END.format(name)
    i, j = text.index(b) + len(b), text.index(e)
    return text[:i] + "\n" + content + "\n" + text[j:]


def expected(path: Path) -> str:
    text = path.read_text()
    if BEGIN.format("keys") in text:
        text = render(text, "keys", key_table())
    if BEGIN.format("messages") in text:
        text = render(text, "messages", message_tables())
    return text


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    targets = [PROTOCOL_README, PROJECT_README]
    stale = [p for p in targets if p.exists() and p.read_text() != expected(p)]
    if "--write" in argv:
        for p in stale:
            p.write_text(expected(p))
            print(f"updated {p}")
        return 0
    for p in stale:
        print(f"stale: {p} (run python -m kinopush.protocol.docs --write)")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
