"""The package as tools and users see it: a static type checker resolves every kinopush import
of the editable install; a regular `pip install .` works from any directory."""
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "services" / "kinopush"


def test_mypy_resolves_every_kinopush_import(tmp_path):
    """Only import resolution must be clean (not full typing): mypy, run outside the checkout,
    finds the package through the editable install (a static path, no import hook) and
    resolves every `kinopush` import of the package and of the tests to its file."""
    pytest.importorskip("mypy")
    tests = sorted(str(p) for p in (ROOT / "tests").glob("*.py"))
    out = ""
    for what in (["-p", "kinopush"], tests):  # every module of the package; the tests' imports
        r = subprocess.run([sys.executable, "-m", "mypy", *what, "--python-executable", sys.executable,
                            "--show-error-codes", "--no-error-summary", "--cache-dir", str(tmp_path / "cache")],
                           capture_output=True, text=True, cwd=tmp_path)
        assert r.returncode in (0, 1), r.stdout + r.stderr  # 1: typing errors (not checked here)
        out += r.stdout + r.stderr
    assert "can't find" not in out.lower(), out
    bad = [line for line in out.splitlines()
           if re.search(r"\[(import-not-found|import-untyped|import)\]", line) and "kinopush" in line.split("error:", 1)[-1]
           or re.search(r'Module "kinopush[\w.]*" has no attribute', line)
           or re.search(r'"kinopush[\w.]*" has no attribute', line)]
    assert not bad, "\n".join(bad)
    # the package was analysed from the source tree, through the editable install
    files = {line.split(":", 1)[0] for line in out.splitlines() if line.startswith("/")}
    assert files and all(f.startswith(str(ROOT)) for f in files), sorted(files)[:5]


@pytest.mark.slow
def test_a_regular_install_works_from_any_directory(tmp_path):
    """`pip install .` (not editable) into a fresh venv, then the commands users run, from a
    directory that is not the checkout. Lean: the fresh venv reuses this environment's
    dependencies (a .pth line) and installs only kinopush itself (--no-deps), so the test
    checks the installed package - its share/ data, scenarios by name, the FMU cache - without
    downloading 200 MB again (tests/compose/run.sh does the full install, in an image)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    # addsitedir: the dependencies' own .pth files count too (pin puts pinocchio on a .pth path);
    # appended after the fresh site-packages, so the installed kinopush comes first
    (Path(site) / "_kinopush_test_deps.pth").write_text(
        f"import site; site.addsitedir({sysconfig.get_paths()['purelib']!r})\n")
    src = tmp_path / "src"  # a copy: pip builds in place, and the checkout stays untouched
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".venv", ".git", "runs", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".mypy_cache"))
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    shutil.rmtree(src)  # nothing may come from the source tree any more
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "MUJOCO_GL": "egl", "KINOPUSH_CACHE_DIR": str(tmp_path / "cache"),
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    kp = str(venv / "bin" / "kinopush")
    where = subprocess.run([str(py), "-c", "import kinopush; print(kinopush.__file__)"], cwd=work,
                           capture_output=True, text=True, env=env, check=True).stdout
    assert where.startswith(site)  # the installed copy, not the checkout

    def ok(*args):
        r = subprocess.run([kp, *args], cwd=work, capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, f"kinopush {' '.join(args)}\n{r.stdout}\n{r.stderr}"
        return r.stdout

    out = ok("run", "push_10kg", "--runner", "inprocess")
    (run_dir,) = (work / "runs").glob("push_10kg-*")  # a unique run id
    assert "box moved" in out and (run_dir / "run.mcap").is_file()
    out = ok("sweep", "--n", "2")
    assert "push sweep: 2 setups" in out
    out = ok("bench", "run", "--duration", "1")
    assert "in-process runner" in out and "multi-process lockstep" in out
    out = ok("fmu", "build")
    assert str(tmp_path / "cache") in out  # into the user cache, not into the package
    assert not list(Path(site, "kinopush").rglob("*.fmu"))
