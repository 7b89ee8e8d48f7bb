"""Real-time runs, repeated, optionally under an emulated host load (``kinopush bench realtime``).

A real-time run's deadline misses follow the machine: on a shared virtual machine the same run
missed 0.2 % of its ticks in a quiet hour and 4-10 % in a busy one (RESULTS-cosim.md). The host
load makes a busy window reproducible: on every CPU a process at SCHED_FIFO
:data:`HOST_LOAD_PRIORITY`, above every service, computes for ``duty`` of every ``period``
(shifted by half a period from one CPU to the next), as a hypervisor that takes the vCPU away
would. It needs CAP_SYS_NICE: at the default policy the services would preempt it and it would
load nothing, so the bench refuses to run it there.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kinopush import SHARE_DIR
from kinopush.argtypes import ranged

#: SCHED_FIFO priority of the host load (above every service: kinopush.sched.RT_PRIORITY)
HOST_LOAD_PRIORITY = 50
#: the duty cycle's range: at 1 the services would get no CPU at all
MAX_DUTY = 0.9
#: period range, ms
PERIOD_MS = (0.5, 1000.0)


def host_steal_s(path: str = "/proc/stat") -> float | None:
    """CPU time (s, summed over the CPUs) the hypervisor has taken from this guest since boot:
    the ``steal`` column of the aggregate ``cpu`` line of /proc/stat. None where it is not there
    (not Linux, an old kernel, a malformed file). A real-time run's misses follow it."""
    try:
        with open(path) as f:
            fields = f.readline().split()
        if fields[0] != "cpu":
            return None
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def steal_text(before: float | None, after: float | None) -> str:
    """``host steal X s`` over an interval, or ``host steal unknown``."""
    return "host steal unknown" if before is None or after is None else f"host steal {after - before:.2f} s"


class HostLoadError(RuntimeError):
    """The host load could not start (``why``: the reason, e.g. no CAP_SYS_NICE)."""

    def __init__(self, why: str):
        super().__init__(f"host load: {why}")
        self.why = why


def _hog(cpu: int, duty: float, period_s: float) -> None:
    """The load on one CPU: pinned, SCHED_FIFO, busy ``duty`` of every period, until killed or
    its parent (the bench) is gone: a real-time busy loop must not outlive it."""
    parent = os.getppid()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # the parent check below still ends it
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HOST_LOAD_PRIORITY))
    except OSError as exc:
        print(f"no: CPU {cpu}: SCHED_FIFO {HOST_LOAD_PRIORITY}: {exc.strerror}", flush=True)
        return
    print("ok", flush=True)
    busy = duty * period_s
    t = time.perf_counter() + (cpu % 2) * period_s / 2
    while os.getppid() == parent:
        t += period_s
        end = time.perf_counter() + busy
        while time.perf_counter() < end:
            pass
        left = t - time.perf_counter()
        if left > 0:
            time.sleep(left)


class HostLoad:
    """``with HostLoad(duty=0.25, period_s=0.004):`` the load runs on every CPU this process may
    use; it stops (the processes are killed) when the block ends. ``duty`` 0: no load."""

    def __init__(self, *, duty: float, period_s: float):
        if not 0.0 <= duty <= MAX_DUTY:
            raise ValueError(f"host load duty must be in [0, {MAX_DUTY}], got {duty!r}")
        if not PERIOD_MS[0] <= period_s * 1e3 <= PERIOD_MS[1]:
            raise ValueError(f"host load period must be in [{PERIOD_MS[0]}, {PERIOD_MS[1]}] ms, "
                             f"got {period_s * 1e3!r} ms")
        self.duty, self.period_s = duty, period_s
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "HostLoad":
        if self.duty == 0:
            return self
        try:
            for cpu in sorted(os.sched_getaffinity(0)):
                p = subprocess.Popen([sys.executable, "-m", "kinopush.rt_bench", "_hog", str(cpu),
                                      repr(self.duty), repr(self.period_s)],
                                     stdout=subprocess.PIPE, text=True)
                self.procs.append(p)
                answer = p.stdout.readline().strip()  # the child says once it has its scheduling
                if answer != "ok":
                    raise HostLoadError(answer.removeprefix("no: ") or f"exited with {p.wait()}")
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()
            if p.stdout is not None:
                p.stdout.close()
        self.procs = []

    def __exit__(self, *exc) -> None:
        self.stop()


def main_bench_realtime(argv=None) -> int:
    """Repeated real-time runs of a scenario, with or without the host load: per run the deadline
    misses, the controller's compute median and p99, the box's displacement and whether the robot
    fell; then their median and worst. Exit 1 if a run failed its verdict."""
    from kinopush.launcher import RunFailed, run_multiprocess
    from kinopush.scenario import add_command_options, command_options, load_scenario

    ap = argparse.ArgumentParser(prog="kinopush bench realtime", description=main_bench_realtime.__doc__)
    ap.add_argument("--scenario", default=str(SHARE_DIR / "scenarios" / "push_10kg.toml"))
    ap.add_argument("--runs", type=ranged(int, 1, 1000), default=3)
    ap.add_argument("--coupling", choices=("gauss-seidel", "jacobi"), default="jacobi")
    ap.add_argument("--duration", type=ranged(float, 0.0, 3600.0, lo_open=True), default=None,
                    help="s of simulated time (default: the scenario's)")
    ap.add_argument("--host-load", type=ranged(float, 0.0, MAX_DUTY), default=0.0,
                    help="fraction of every period the load takes from each CPU (default 0: none)")
    ap.add_argument("--host-load-period-ms", type=ranged(float, *PERIOD_MS), default=4.0)
    add_command_options(ap)
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temporary directory)")
    a = ap.parse_args(argv)
    base = command_options(load_scenario(a.scenario), a, prog="kinopush bench realtime")
    run = {"timing": "realtime", "coupling": a.coupling}
    if a.duration is not None:
        run["duration"] = a.duration
    load = (f"host load {100 * a.host_load:g} % of every {a.host_load_period_ms:g} ms on each CPU "
            f"(SCHED_FIFO {HOST_LOAD_PRIORITY})" if a.host_load else "no host load")
    print(f"bench realtime: {base.run.name}, {a.runs} runs, {a.coupling}, communication step "
          f"{base.plant.dt * 1e3:g} ms ({base.plant.substeps} physics step(s)), mapper.command = "
          f"{base.mapper.command}, {load}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.out) if a.out else Path(tmp)
        try:
            host = HostLoad(duty=a.host_load, period_s=a.host_load_period_ms * 1e-3).__enter__()
        except HostLoadError as exc:
            print(f"kinopush bench realtime: {exc} (the load must preempt the services: it needs "
                  f"CAP_SYS_NICE, as root or with --cap-add SYS_NICE)", file=sys.stderr)
            return 2
        try:
            for i in range(a.runs):
                sc = base.with_overrides(run={**run, "name": f"{base.run.name}-rt{i + 1}"})
                run_dir = out / sc.run.name
                steal0 = host_steal_s()
                try:
                    s = run_multiprocess(sc, run_dir=run_dir)
                except RunFailed as exc:
                    print(f"  run {i + 1}: failed: {exc} ({steal_text(steal0, host_steal_s())})")
                    rows.append(None)
                    continue
                steal = steal_text(steal0, host_steal_s())
                rows.append(s)
                c = s.get("controller_compute_ms") or {}
                print(f"  run {i + 1}: misses {s.get('deadline_misses')} of {s['ticks']} "
                      f"({100 * (s.get('deadline_misses') or 0) / max(1, s['ticks']):.2f} %; late commands "
                      f"{s.get('late_commands')}, plant overruns {s.get('overruns')}), controller median / "
                      f"p99 {c.get('median_ms', float('nan')):.2f} / {c.get('p99_ms', float('nan')):.2f} ms, "
                      f"box {s['box_displacement_m']:.3f} m, {'FELL' if s['fell'] else 'no fall'}, {steal}; "
                      f"verdict {'ok' if s['ok'] else 'NOT OK: ' + '; '.join(r.get('message', '') for r in s.get('reasons') or [])}")
        finally:
            host.stop()
    done = [r for r in rows if r is not None]
    if done:
        miss = np.array([100 * (r.get("deadline_misses") or 0) / max(1, r["ticks"]) for r in done])
        p99 = np.array([(r.get("controller_compute_ms") or {}).get("p99_ms", np.nan) for r in done])
        box = np.array([r["box_displacement_m"] for r in done])
        print(f"  over {len(done)} runs: misses, % of ticks: median {np.median(miss):.2f}, max {miss.max():.2f}; "
              f"controller p99, ms: median {np.nanmedian(p99):.2f}, max {np.nanmax(p99):.2f}; box, m: min "
              f"{box.min():.3f}; falls {sum(bool(r['fell']) for r in done)}; verdict ok in "
              f"{sum(bool(r['ok']) for r in done)} of {a.runs}")
    return 0 if len(done) == a.runs and all(r["ok"] for r in done) else 1


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "_hog":
        _hog(int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]))
    else:
        sys.exit(main_bench_realtime())
