"""The docs follow the manifest; the README's commands are the ones CI runs."""
import re
from pathlib import Path

from kinopush.protocol import docs, load_manifest

ROOT = Path(__file__).resolve().parents[1]


def test_generated_tables_are_current():
    for p in (ROOT / "README.md", ROOT / "protocol" / "README.md"):
        assert p.read_text() == docs.expected(p), f"{p}: run python -m kinopush.protocol.docs --write"


def test_every_key_and_type_is_documented():
    text = (ROOT / "protocol" / "README.md").read_text()
    man = load_manifest()
    for k in man.keys:
        assert k.key in text
    for name, spec in man.messages.items():
        assert f"### {name}" in text
        for f in spec["fields"]:
            assert f"`{f[0]}`" in text


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    cmds = re.findall(r"^(python3 -m venv .*)$", readme, flags=re.M)
    assert len(cmds) == 2
    assert cmds[1] in ci  # the test command, verbatim
    assert "kinopush run scenarios/push_10kg.toml" in cmds[0]
