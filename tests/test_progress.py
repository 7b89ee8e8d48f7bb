"""kinopush run's live line and the services' life-cycle logs."""
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STAND = ROOT / "scenarios" / "stand.toml"


def test_progress_lines_without_a_terminal(tmp_path):
    """Not a terminal: plain lines (sim time / duration, RTF, box dx, trunk z, misses), the last at the end."""
    r = subprocess.run([sys.executable, "-m", "kinopush.cli", "run", str(STAND), "--runner", "inprocess",
                        "--run", "stand", "--duration", "1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, MUJOCO_GL="egl"))
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("stand: t ")]
    assert lines and lines[-1].startswith("stand: t 1.0/1.0 s  RTF ")
    assert "box dx +0.000 m" in lines[-1] and "trunk z 0.5" in lines[-1] and "misses -" in lines[-1]


@pytest.mark.slow
def test_progress_bar_in_tmux_and_service_logs(tmp_path):
    """In a terminal (tmux), kinopush run shows a progress bar; each service logs its life cycle."""
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed (.ci/run installs it)")
    session = f"kp{uuid.uuid4().hex[:8]}"
    done = tmp_path / "exit_code"
    # the pane signals a tmux channel when the run has ended (and stays open to be captured)
    cmd = (f"cd {ROOT} && MUJOCO_GL=egl {sys.executable} -m kinopush.cli run {STAND} --run stand --duration 2 "
           f"--out {tmp_path}; echo $? > {done}; tmux wait-for -S {session}; sleep 600")
    subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "160", "-y", "30", cmd], check=True)
    try:
        subprocess.run(["tmux", "wait-for", session], check=True, timeout=600)
        screen = subprocess.run(["tmux", "capture-pane", "-p", "-t", session], capture_output=True,
                                text=True, check=True).stdout
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], check=False)
    assert done.read_text().strip() == "0", screen
    bar = [ln for ln in screen.splitlines() if ln.startswith("stand |")]
    assert bar, screen
    assert "| 2.0/2.0 s sim, RTF " in bar[-1] and "trunk z 0.5" in bar[-1] and "misses -" in bar[-1], bar[-1]
    assert "█" in bar[-1]
    for svc, events in (("plant", ("connected to", "waiting for mapper", "ready", "first tick 0", "done")),
                        ("controller", ("connected to", "waiting for supervisor/task", "ready", "first tick 0", "done")),
                        ("mapper", ("connected to", "waiting for planner/plan", "ready", "first tick 0", "done")),
                        ("planner", ("connected to", "waiting for supervisor/task", "ready", "done"))):
        log = (tmp_path / "stand" / f"{svc}.log").read_text()
        for e in events:
            assert f"{svc} INFO {e}" in log, (svc, e, log)
