"""Build the BoxFriction FMU (FMI 2.0 Co-Simulation) from its C source.

The archive is built into the user cache, never into the package (which may be installed
read-only): ``$KINOPUSH_CACHE_DIR`` or ``$XDG_CACHE_HOME/kinopush`` or ``~/.cache/kinopush``,
under ``fmu/<hash of the build inputs>/BoxFriction.fmu``, so checkouts with different sources
never share an archive. :func:`ensure_fmu` builds when the archive is missing or older than any
of its inputs (C sources, modelDescription.xml, this file) and otherwise returns the existing
path untouched.

CLI (hooked by the lead as ``kinopush fmu build``)::

    python -m kinopush.fmu.build [build] [--force] [--out-dir DIR]
    python -m kinopush.fmu.build reference      # regenerate reference/ CSV
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from kinopush import SHARE_DIR

MODEL_IDENTIFIER = "BoxFriction"
SRC_DIR = SHARE_DIR / "fmu" / "box_friction"
PLATFORM = "linux64"  # FMI 2.0 platform folder name (this project targets Linux x86_64)
CFLAGS = ["-O2", "-std=c99", "-fPIC", "-shared", "-fvisibility=default",
          "-Wall", "-Wextra", "-Werror=implicit-function-declaration"]


class FmuBuildError(RuntimeError):
    """Compilation or packaging of the FMU failed."""


def fmi_include_dir() -> Path:
    """Directory with the FMI 2.0 headers shipped by fmpy (``fmpy/c-code``)."""
    import fmpy

    inc = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (inc / "fmi2Functions.h").is_file():
        raise FmuBuildError(f"FMI 2.0 headers not found in {inc} (is fmpy installed?)")
    return inc


def _inputs(src_dir: Path) -> list[Path]:
    files = [src_dir / "modelDescription.xml", Path(__file__).resolve()]
    files += sorted((src_dir / "sources").glob("*.[ch]"))
    return files


def cache_dir() -> Path:
    """kinopush's user cache directory (built artefacts)."""
    if os.environ.get("KINOPUSH_CACHE_DIR"):
        return Path(os.environ["KINOPUSH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "kinopush"


def default_out_dir(src_dir: Path = SRC_DIR) -> Path:
    """Where the FMU of ``src_dir`` is built by default: the cache, keyed by the inputs' content."""
    h = hashlib.sha256()
    for f in _inputs(Path(src_dir)):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    h.update(" ".join(CFLAGS).encode())
    return cache_dir() / "fmu" / h.hexdigest()[:16]


def fmu_path(out_dir: Path | None = None) -> Path:
    return Path(out_dir or default_out_dir()) / f"{MODEL_IDENTIFIER}.fmu"


def is_stale(archive: Path, src_dir: Path = SRC_DIR) -> bool:
    """True if ``archive`` is missing or older than any build input."""
    if not archive.is_file():
        return True
    t = archive.stat().st_mtime_ns
    return any(f.stat().st_mtime_ns > t for f in _inputs(src_dir))


def build_fmu(*, out_dir: Path | None = None, force: bool = False,
              src_dir: Path | None = None) -> Path:
    """Compile the shared library with gcc and zip the FMU; returns the archive path.

    Idempotent: does nothing (returns the path) if the archive is up to date, unless
    ``force``.  ``src_dir`` (default ``fmu/box_friction``) must contain
    ``modelDescription.xml`` and ``sources/*.c``.  The archive is written to a
    temporary file and atomically renamed into place.
    """
    src_dir = Path(src_dir or SRC_DIR)
    archive = fmu_path(out_dir or default_out_dir(src_dir))
    if not force and not is_stale(archive, src_dir):
        return archive
    sources = sorted((src_dir / "sources").glob("*.c"))
    md = src_dir / "modelDescription.xml"
    if not md.is_file() or not sources:
        raise FmuBuildError(f"{src_dir} lacks modelDescription.xml or sources/*.c")
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        raise FmuBuildError(f"C compiler {cc!r} not found")
    archive.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=archive.parent, prefix=".stage-") as tmp:
        stage = Path(tmp)
        so = stage / "binaries" / PLATFORM / f"{MODEL_IDENTIFIER}.so"
        so.parent.mkdir(parents=True)
        cmd = [cc, *CFLAGS, f"-I{src_dir / 'sources'}", f"-I{fmi_include_dir()}",
               "-o", str(so), *map(str, sources), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise FmuBuildError(f"compilation failed ({' '.join(cmd)}):\n{res.stderr}")
        tmp_archive = stage / "out.fmu"
        with zipfile.ZipFile(tmp_archive, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.write(md, "modelDescription.xml")
            zf.write(so, f"binaries/{PLATFORM}/{MODEL_IDENTIFIER}.so")
            for f in sorted((src_dir / "sources").iterdir()):
                if f.is_file():
                    zf.write(f, f"sources/{f.name}")
            readme = src_dir / "README.md"
            if readme.is_file():
                zf.write(readme, "documentation/README.md")
        os.replace(tmp_archive, archive)
    return archive


def ensure_fmu(*, out_dir: Path | None = None, src_dir: Path | None = None) -> Path:
    """Return the FMU path, building it first if missing or stale."""
    return build_fmu(out_dir=out_dir, src_dir=src_dir, force=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush fmu", description="Build the BoxFriction FMU")
    ap.add_argument("action", nargs="?", default="build", choices=["build", "reference"])
    ap.add_argument("--force", action="store_true", help="rebuild even if up to date")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="output directory (default: the user cache, e.g. ~/.cache/kinopush/fmu/...)")
    args = ap.parse_args(argv)
    try:
        if args.action == "reference":
            from .friction import write_reference

            for p in write_reference():
                print(p)
            return 0
        archive = fmu_path(args.out_dir)
        was_stale = args.force or is_stale(archive)
        path = build_fmu(out_dir=args.out_dir, force=args.force)
        print(f"{'built' if was_stale else 'up to date'}: {path}")
        return 0
    except FmuBuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
