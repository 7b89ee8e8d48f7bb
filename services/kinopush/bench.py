"""Benchmarks (`kinopush bench run`, `kinopush bench fmu`). They print figures; no timed tests.

Figures are wall-clock on this machine and vary with load: run them on an idle machine.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from kinopush import SHARE_DIR

import numpy as np

ROOT_SCENARIO = SHARE_DIR / "scenarios" / "stand.toml"


def _scenario(path, duration, **over):
    from kinopush.scenario import load_scenario

    sc = load_scenario(path)
    o = {"run": {"duration": duration}} if duration else {}
    o.update(over)
    return sc.with_overrides(**o) if o else sc


def _ms(a) -> dict:
    a = np.asarray(a, dtype=float) * 1e3
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "n": int(a.size)}


# --------------------------------------------------------------------------- bare round trip
#: bytes of the ping and the pong: a PlantState and a JointCommand (v2) frame
PING_BYTES, PONG_BYTES = 640, 680


def _spin(s: float) -> None:
    """Compute (busy) for ``s`` seconds: a stand-in for a service's step."""
    import time

    end = time.perf_counter() + s
    while time.perf_counter() < end:
        pass


def _pingpong_child(role: str, endpoint: str, n: int, spin_s: float = 0.0, mode: str = "peer") -> None:
    """One side of the bare round trip, a peer (``mode``; or a client) of the router at
    ``endpoint``, as a service is: Zenoh publisher (express, reliable, block) + pulled channel,
    nothing else. The ping's
    sequence number leads each frame; the pong echoes it (-1 ends). ``spin_s``: each side
    computes that long before it sends (the plant's and the mapper's steps: the other process
    then idles, as in a tick); the printed times are without it."""
    import struct
    import time

    from kinopush.transport import ZenohTransport

    t = (ZenohTransport(connect=[endpoint], mode="peer", listen=["tcp/127.0.0.1:0"]) if mode == "peer"
         else ZenohTransport(connect=[endpoint], mode="client"))
    me, other = ("ping", "pong") if role == "ping" else ("pong", "ping")
    ch = t.channel(f"kinopush/_bench/{other}", capacity=256)
    key = f"kinopush/_bench/{me}"
    pad = bytes((PING_BYTES if role == "ping" else PONG_BYTES) - 8)
    if role == "pong":
        while True:
            p = ch.recv()
            if p is None:
                continue
            seq = struct.unpack_from("<q", p)[0]
            if seq < 0:
                break
            if spin_s and seq > 0:
                _spin(spin_s)
            t.publish(key, p[:8] + pad)
    else:
        # hand-shake: until the pong's subscription and ours are up, frames may be lost
        deadline = time.monotonic() + 60.0
        got = None
        while got is None and time.monotonic() < deadline:
            t.publish(key, struct.pack("<q", 0) + pad)
            time.sleep(0.05)
            while (p := ch.try_recv()) is not None:
                got = p
        warm, rtt = 500, []
        for i in range(1, n + warm + 1):
            if spin_s:
                _spin(spin_s)
            a = time.perf_counter()
            t.publish(key, struct.pack("<q", i) + pad)
            while True:
                p = ch.recv()
                if p is not None and struct.unpack_from("<q", p)[0] == i:
                    break
            rtt.append(time.perf_counter() - a - spin_s)
        t.publish(key, struct.pack("<q", -1) + pad)
        time.sleep(0.1)
        print(json.dumps(_ms(rtt[warm:])), flush=True)
    t.close()


def bare_round_trip(*, n: int = 5000, spin_s: float = 0.0, timeout: float = 120.0,
                    connect: str | None = None) -> dict:
    """Median/p95/p99 (ms) of a bare zenoh-python round trip between two processes, both peers
    of a router in this process (the topology of ``kinopush run``), same transport settings.
    ``connect``: instead, both are clients of the router at that endpoint (the topology of
    services started elsewhere, e.g. docker compose: every message goes through the router).
    ``spin_s``: each side computes that long before it sends (not counted)."""
    import subprocess
    import sys

    from kinopush.launcher import free_port
    from kinopush.transport import ZenohTransport

    router = None
    if connect is None:
        ep, mode = f"tcp/127.0.0.1:{free_port()}", "peer"
        router = ZenohTransport(mode="router", listen=[ep])
    else:
        ep, mode = connect, "client"
    try:
        cmd = [sys.executable, "-m", "kinopush.bench", "pingpong"]
        pong = subprocess.Popen(cmd + ["pong", ep, str(n), str(spin_s), mode], stdout=subprocess.DEVNULL)
        ping = subprocess.run(cmd + ["ping", ep, str(n), str(spin_s), mode], capture_output=True, text=True,
                              timeout=timeout)
        pong.wait(timeout=10)
        if ping.returncode != 0:
            raise RuntimeError(f"round-trip benchmark failed: {ping.stderr[-2000:]}")
        return json.loads(ping.stdout.strip().splitlines()[-1])
    finally:
        if router is not None:
            router.close()


# --------------------------------------------------------------------------- compute after a block
#: s, the sleep before each "after a block" step of :func:`compute_after_block`: of the order of
#: what each side of a lockstep hand-over waits for the other
BLOCK_GAP_S = 0.0005


def compute_after_block(sc, result, *, gap_s: float = BLOCK_GAP_S, ticks: int = 2000) -> dict:
    """The mapper's and the plant's step (us, medians) replayed from an in-process run's
    states, wrenches and commands (``result``, kept) into fresh cores, in one thread: on even
    ticks each step runs right after the previous one ("warm"), on odd ticks each after a
    ``gap_s`` sleep ("after_block"), as a service's step runs after it blocked for its message.

    Where an idle CPU halts and comes back with cold caches (a virtual machine whose host runs
    other work meanwhile), that is a part of the multi-process tick that no transport removes. ``added_us``: what the blocks
    add to a tick, the two steps in sequence (Gauss-Seidel) or side by side (Jacobi)."""
    import time

    from kinopush.coupling import wrench_tick
    from kinopush.runner import make_cores

    n = min(ticks, len(result.commands), len(result.states))
    if n < 2 or not result.wrenches:
        raise ValueError("compute_after_block needs a kept in-process run of at least 2 ticks")
    _, _, mapper, plant = make_cores(sc)
    plant.reset()
    dec = sc.decimation
    per = {"mapper": ([], []), "plant": ([], [])}
    clock, sleep = time.perf_counter, time.sleep
    for k in range(n):
        blocked = k % 2
        kw = wrench_tick(k, dec, sc.run.coupling, latency=sc.wrench_latency)
        wrench = None if kw is None else result.wrenches[min(kw // dec, len(result.wrenches) - 1)]
        if blocked:
            sleep(gap_s)
        a = clock()
        mapper.step(state=result.states[k], wrench=wrench)
        b = clock()
        if blocked:
            sleep(gap_s)
            b2 = clock()
        else:
            b2 = b
        plant.step_command(result.commands[k])
        c = clock()
        per["mapper"][blocked].append(b - a)
        per["plant"][blocked].append(c - b2)
    out = {"gap_ms": gap_s * 1e3, "ticks": n}
    for name, (warm, blk) in per.items():
        out[name] = {"warm_us": float(np.median(warm)) * 1e6, "after_block_us": float(np.median(blk)) * 1e6}
    m, p = out["mapper"], out["plant"]
    out["slowdown"] = (m["after_block_us"] + p["after_block_us"]) / (m["warm_us"] + p["warm_us"])
    out["added_us"] = {
        "gauss-seidel": m["after_block_us"] + p["after_block_us"] - m["warm_us"] - p["warm_us"],
        "jacobi": max(m["after_block_us"], p["after_block_us"]) - max(m["warm_us"], p["warm_us"])}
    return out


# --------------------------------------------------------------------------- bench run
def main_bench_run(argv=None) -> int:
    """Real-time factor through the in-process runner and the multi-process run per coupling,
    the bare Zenoh round trip, and the per-tick overhead as a multiple of it (one run)."""
    from kinopush.scenario import COUPLINGS, add_command_options
    from kinopush.sched import cpu_latency_held, latency_us_arg

    ap = argparse.ArgumentParser(prog="kinopush bench run")
    ap.add_argument("--scenario", default=str(ROOT_SCENARIO))
    ap.add_argument("--duration", type=float, default=None, help="override run.duration, s")
    ap.add_argument("--repeat", type=int, default=1, help="runs per runner (medians are printed)")
    ap.add_argument("--couplings", default=",".join(COUPLINGS),
                    help=f"comma-separated, of {', '.join(COUPLINGS)}")
    add_command_options(ap)
    ap.add_argument("--round-trips", type=int, default=5000)
    ap.add_argument("--controller-latency", type=float, default=None, metavar="S",
                    help="override controller.latency, s (0: the mapper waits for every MPC update)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--realtime", action="store_true",
                    help="also run the scenario in real-time mode: its real-time factor and deadline misses")
    ap.add_argument("--cpu-latency-us", type=latency_us_arg, default=None, metavar="US",
                    help="hold a PM QoS CPU wake-up latency request of US microseconds for the whole "
                         "benchmark, round trips included (kinopush.sched.cpu_latency_request)")
    ap.add_argument("--connect", default=None, metavar="ENDPOINT",
                    help="the multi-process runs go through services started elsewhere (e.g. docker "
                         "compose), via the Zenoh router at ENDPOINT; the bare round trip is then "
                         "between two clients of that router")
    a = ap.parse_args(argv)
    with cpu_latency_held(a.cpu_latency_us) as lat:
        return _bench_run(a, lat)


def _bench_run(a, lat) -> int:
    from kinopush.launcher import run_multiprocess
    from kinopush.runner import run_inprocess
    from kinopush.scenario import COUPLINGS, ScenarioError, command_options, latency_option

    couplings = [c.strip() for c in a.couplings.split(",") if c.strip()]
    for c in couplings:
        if c not in COUPLINGS:
            print(f"kinopush bench run: --couplings: {c!r} is not one of {list(COUPLINGS)}")
            return 2
    try:
        base = _scenario(a.scenario, a.duration)
    except ScenarioError as e:
        import sys

        print(f"kinopush bench run: {e}", file=sys.stderr)
        return 2
    base = latency_option(base, a.controller_latency, prog="kinopush bench run")
    base = command_options(base, a, prog="kinopush bench run")
    conn = a.connect
    # through a router: the services' own topology there (every message via the router)
    mp_kw = {"spawn": False, "connect": conn} if conn else {}
    rtt = [bare_round_trip(n=a.round_trips, connect=conn)]
    ip_runs, mp_runs = [], {c: [] for c in couplings}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeat):
            ip = run_inprocess(base, run_dir=Path(tmp) / f"ip{i}")
            # start-up: the wall time outside the steady loop (cores, imports on first use, the
            # pose plan, tick 0); the run's RTF counts it, the steady RTF does not
            ip_runs.append({"rtf": ip.rtf, "tick_ms": ip.loop_s / max(1, ip.ticks - 1) * 1e3,
                            "startup_s": ip.wall_s - ip.loop_s, "wall_s": ip.wall_s,
                            "timings": ip.timings})
            for c in couplings:
                sc = base.with_overrides(run={"coupling": c})
                s = run_multiprocess(sc, run_dir=Path(tmp) / f"mp{i}{c}", **mp_kw)
                mp_runs[c].append({"rtf": s["real_time_factor"],
                                   "tick_ms": s["plant_loop_s"] / max(1, s["ticks"] - 1) * 1e3,
                                   "cmd_wait_ms": s.get("plant_cmd_wait_ms"),
                                   "mapper_ms": s.get("mapper_compute_ms"),
                                   "controller_ms": s.get("controller_compute_ms")})
        rt = None
        if a.realtime:  # the figures a real-time test must not assert (kinopush.verdict judges the misses)
            s = run_multiprocess(base.with_overrides(run={"timing": "realtime"}), run_dir=Path(tmp) / "rt",
                                 **mp_kw)
            rt = {"rtf": s["real_time_factor"], "deadline_misses": s.get("deadline_misses"),
                  "ticks": s.get("ticks"), "ok": s["ok"]}
    rtt.append(bare_round_trip(n=a.round_trips, connect=conn))
    rt_ms = float(np.median([r["median"] for r in rtt]))
    ip_tick = float(np.median([r["tick_ms"] for r in ip_runs]))
    # the same round trip with each side computing half the in-process tick before it sends: the
    # other process idles meanwhile, as in a lockstep tick (a virtual CPU then halts; waking it
    # costs more than a busy hand-over)
    rt_gap = bare_round_trip(n=min(a.round_trips, 2000), spin_s=ip_tick * 1e-3 / 2, connect=conn)
    blk = compute_after_block(base, ip)
    dec = base.decimation
    t = ip_runs[-1]["timings"]
    out = {
        "scenario": base.run.name, "sim_time_s": base.run.duration, "repeat": a.repeat,
        "mapper_command": base.mapper.command, "comm_step_s": base.plant.dt, "substeps": base.plant.substeps,
        "controller_latency_s": base.controller.latency, "wrench_latency_ticks": base.wrench_latency,
        "cpu_latency": lat, "connect": conn,
        "round_trip_ms": {"before": rtt[0], "after": rtt[1], "median": rt_ms, "with_tick_gaps": rt_gap},
        "inprocess": {"rtf": float(np.median([r["rtf"] for r in ip_runs])), "tick_ms": ip_tick,
                      "rtf_steady": base.plant.dt * 1e3 / ip_tick,
                      "startup_s": float(np.median([r["startup_s"] for r in ip_runs])),
                      "wall_s": float(np.median([r["wall_s"] for r in ip_runs])),
                      "per_tick_ms": {"plant": t["plant"]["median_ms"], "mapper": t["mapper"]["median_ms"],
                                      "controller": t["controller"]["median_ms"] / dec},
                      "core_ms": t},
        "multiprocess": {},
        "targets": {"overhead_round_trips": {"gauss-seidel": 1.5, "jacobi": 1.0}, "rtf_inprocess": 6.0},
        "realtime": rt,
        "compute_after_block": blk,
    }
    for c, runs in mp_runs.items():
        tick = float(np.median([r["tick_ms"] for r in runs]))
        out["multiprocess"][c] = {
            "rtf": float(np.median([r["rtf"] for r in runs])), "tick_ms": tick,
            "rtf_steady": base.plant.dt * 1e3 / tick,
            "overhead_ms": tick - ip_tick, "overhead_round_trips": (tick - ip_tick) / rt_ms,
            "overhead_round_trips_with_gaps": (tick - ip_tick) / rt_gap["median"],
            "overhead_round_trips_after_block": (tick - ip_tick - blk["added_us"][c] * 1e-3) / rt_ms,
            "plant_cmd_wait_ms": runs[-1]["cmd_wait_ms"], "mapper_compute_ms": runs[-1]["mapper_ms"],
            "controller_compute_ms": runs[-1]["controller_ms"]}
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"benchmark: {base.run.name}, {base.run.duration:.1f} s simulated, {a.repeat} run(s) per "
          f"runner, mapper.command = {base.mapper.command}, communication step {base.plant.dt * 1e3:g} ms "
          f"({base.plant.substeps} physics step(s) of {base.plant.dt / base.plant.substeps * 1e3:g} ms), "
          f"controller latency {base.controller.latency * 1e3:g} ms ({base.wrench_latency} ticks)"
          + (f", {lat} (held for the whole benchmark)" if lat else "")
          + (f"; the multi-process runs through the services at {conn}" if conn else ""))
    r0, r1 = rtt
    print(f"  bare Zenoh round trip ({'2 clients of the router' if conn else '2 processes'})   median {rt_ms:.3f} ms   (before {r0['median']:.3f} / "
          f"after {r1['median']:.3f}; p99 {r0['p99']:.3f} / {r1['p99']:.3f} ms)")
    print(f"  the same with the tick's compute gaps median {rt_gap['median']:.3f} ms   (each side computes "
          f"{ip_tick / 2:.3f} ms first, not counted; p99 {rt_gap['p99']:.3f} ms)")
    ipo = out["inprocess"]
    print(f"  in-process runner        RTF {ipo['rtf']:6.2f}x   steady {ipo['rtf_steady']:6.2f}x   "
          f"tick {ip_tick:.4f} ms   (target >= 6x)")
    print(f"      start-up {ipo['startup_s']:.3f} s of the run's {ipo['wall_s']:.3f} s wall time (cores, "
          f"imports on first use, the pose plan; counted in the RTF, not in the steady RTF)")
    pt = ipo["per_tick_ms"]
    print(f"      per tick: plant {pt['plant']:.4f} ms, mapper {pt['mapper']:.4f} ms, controller "
          f"{pt['controller']:.4f} ms ({t['controller']['median_ms']:.3f} ms at 1/{dec})")
    bm, bp = blk["mapper"], blk["plant"]
    print(f"  steps after a block      mapper {bm['warm_us']:.0f} -> {bm['after_block_us']:.0f} us, plant "
          f"{bp['warm_us']:.0f} -> {bp['after_block_us']:.0f} us after a {blk['gap_ms']:g} ms sleep "
          f"({blk['slowdown']:.2f}x; the run's inputs replayed, {blk['ticks']} ticks): what a service "
          f"pays for blocking on this machine")
    for c, m in out["multiprocess"].items():
        tgt = out["targets"]["overhead_round_trips"][c]
        print(f"  multi-process lockstep {c:<12s} RTF {m['rtf']:6.2f}x   steady {m['rtf_steady']:6.2f}x   "
              f"tick {m['tick_ms']:.4f} ms   overhead {m['overhead_ms']:.4f} ms = "
              f"{m['overhead_round_trips']:.2f} round trips (target <= {tgt}), "
              f"{m['overhead_round_trips_with_gaps']:.2f} with gaps, "
              f"{m['overhead_round_trips_after_block']:.2f} beyond the slower steps after a block")
    if rt is not None:
        print(f"  multi-process real time  RTF {rt['rtf']:6.2f}x   deadline misses "
              f"{rt['deadline_misses']} of {rt['ticks']} ticks (verdict: {'ok' if rt['ok'] else 'not ok'})")
    return 0


def _thread_stats(pid: int) -> dict:
    """{tid: (name, cpu_s, run-queue wait_s, voluntary switches, involuntary switches)} of a
    process's threads (Linux /proc)."""
    import os

    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return out
    for tid in tids:
        base = f"/proc/{pid}/task/{tid}"
        try:
            name = "main" if int(tid) == pid else open(f"{base}/comm").read().strip()
            run_ns, wait_ns, _ = map(int, open(f"{base}/schedstat").read().split())
            st = open(f"{base}/status").read()
            vol = int(st.split("\nvoluntary_ctxt_switches:")[1].split()[0])
            inv = int(st.split("\nnonvoluntary_ctxt_switches:")[1].split()[0])
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
        out[tid] = (name, run_ns * 1e-9, wait_ns * 1e-9, vol, inv)
    return out


class _Warm:
    """A progress sink for run_multiprocess: ``reached`` is set once the run's sim time passed
    ``t_s``, ``ending`` once it passed ``t_end_s`` (the supervisor's view of the states; both
    when the run ends)."""

    def __init__(self, t_s: float, t_end_s: float = float("inf")):
        import threading

        self.t_s, self.t_end_s = t_s, t_end_s
        self.reached = threading.Event()
        self.ending = threading.Event()

    def start(self) -> None:
        pass

    def update(self, state, *, misses=None) -> None:
        t = float(state.t)
        if t >= self.t_s:
            self.reached.set()
        if t >= self.t_end_s:
            self.ending.set()

    def close(self) -> None:
        self.reached.set()
        self.ending.set()


def trace_run(sc, *, window: float = 3.0, warmup_s: float | None = None) -> dict:
    """Per process and thread of a multi-process run: CPU, run-queue wait and wake-ups (voluntary
    context switches) per tick over a steady-state window (Linux /proc) that starts once the run
    reached ``warmup_s`` of sim time (default: a third of its duration); and the timeline of its
    ticks from then on, hop by hop (:func:`kinopush.ticktrace.timeline`: the plant and the mapper
    stamp their ticks), and of the controller's updates (:func:`kinopush.ticktrace.controller_timeline`)."""
    import os
    import threading
    import time

    from kinopush import ticktrace
    from kinopush.launcher import run_multiprocess

    res = {}
    warm_s = sc.run.duration / 3 if warmup_s is None else warmup_s
    # the window ends after ``window`` s, or earlier, as the run nears its end (the services are
    # still there to be read): a fast run gets a shorter window, not none
    warm = _Warm(warm_s, t_end_s=warm_s + 0.9 * (sc.run.duration - warm_s))

    def on_start(procs):
        def go():
            warm.reached.wait()
            if any(p.poll() is not None for p in procs.values()):
                return
            pids = {n: p.pid for n, p in procs.items()}
            pids["supervisor"] = os.getpid()
            a = {n: _thread_stats(p) for n, p in pids.items()}
            t0 = time.monotonic()
            warm.ending.wait(window)
            b = {n: _thread_stats(p) for n, p in pids.items()}
            res["window_s"] = time.monotonic() - t0
            res["procs"] = {n: {"threads": len(b[n]), "rows": [
                (v[0],) + tuple(x - y for x, y in zip(v[1:], a[n][tid][1:]))
                for tid, v in b[n].items() if tid in a[n]]} for n in pids}
        threading.Thread(target=go, daemon=True).start()

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        tdir = Path(tmp) / "ticks"
        before = os.environ.get(ticktrace.ENV)
        os.environ[ticktrace.ENV] = str(tdir)   # the services inherit it (the launcher's env)
        try:
            s = run_multiprocess(sc, run_dir=run_dir, on_start=on_start, progress=warm)
        finally:
            if before is None:
                os.environ.pop(ticktrace.ENV, None)
            else:
                os.environ[ticktrace.ENV] = before
        span = (int(warm_s / sc.plant.dt), sc.n_ticks - 2)
        res["timeline"] = ticktrace.timeline(tdir, coupling=sc.run.coupling, ticks=span)
        res["controller_timeline"] = ticktrace.controller_timeline(
            tdir, coupling=sc.run.coupling, latency=sc.wrench_latency, timing=sc.run.timing, ticks=span)
    res["ticks_per_s"] = s["ticks"] / s["wall_time_s"]
    res["summary"] = s
    return res


def _per_tick(r: dict) -> dict:
    """trace_run's thread rows as figures per tick of its window: per process, and per thread
    name within it (CPU and run-queue wait in us, wake-ups and preemptions per tick)."""
    ticks = r["ticks_per_s"] * r["window_s"]

    def figures(cpu, wait, vol, inv, **extra):
        return {"cpu_us": cpu / ticks * 1e6, "wait_us": wait / ticks * 1e6, "wakeups": vol / ticks,
                "preempted": inv / ticks, **extra}
    out = {}
    for name, p in r["procs"].items():
        rows = p["rows"]
        sums = [sum(x[i] for x in rows) for i in range(1, 5)]
        agg: dict = {}
        for row in rows:
            g = agg.setdefault(row[0], [0, 0.0, 0.0, 0, 0])
            g[0] += 1
            for i in range(1, 5):
                g[i] += row[i]
        out[name] = figures(*sums, threads=p["threads"], core_pct=sums[0] / r["window_s"] * 100,
                            by_thread={t: figures(*g[1:], count=g[0]) for t, g in
                                       sorted(agg.items(), key=lambda x: -x[1][1])})
    return out


def main_bench_trace(argv=None) -> int:
    """Where a tick's time goes across the processes: CPU, run-queue wait and wake-ups per tick,
    and the tick hop by hop."""
    ap = argparse.ArgumentParser(prog="kinopush bench trace")
    ap.add_argument("--scenario", default=str(SHARE_DIR / "scenarios" / "push_10kg.toml"))
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--coupling", choices=("gauss-seidel", "jacobi"), default="gauss-seidel")
    ap.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--window", type=float, default=3.0,
                    help="s of the steady state traced (at most: it ends as the run nears its end)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    sc = _scenario(a.scenario, a.duration, run={"duration": a.duration, "coupling": a.coupling,
                                                "timing": a.timing})
    r = trace_run(sc, window=a.window)
    if "procs" not in r:
        print("kinopush bench trace: the run ended before the trace window")
        return 1
    s = r["summary"]
    ticks = r["ticks_per_s"] * r["window_s"]
    per = _per_tick(r)
    if a.json:
        print(json.dumps({"scenario": sc.run.name, "coupling": a.coupling, "timing": a.timing,
                          "ticks": s["ticks"], "ticks_per_s": r["ticks_per_s"],
                          "real_time_factor": s["real_time_factor"], "window_s": r["window_s"],
                          "window_ticks": ticks, "processes": per, "timeline": r["timeline"],
                          "controller_timeline": r["controller_timeline"]}, indent=2))
        return 0
    print(f"trace: {sc.run.name}, {a.coupling}, {a.timing}: {s['ticks']} ticks at {r['ticks_per_s']:.0f}"
          f" ticks/s (RTF {s['real_time_factor']:.2f}); window {r['window_s']:.2f} s = {ticks:.0f} ticks")
    print("  per tick: CPU us, run-queue wait us, wake-ups (voluntary switches), preemptions")
    for name, f in per.items():
        print(f"  {name:<11s} {f['threads']:3d} threads  CPU {f['cpu_us']:7.1f}  wait {f['wait_us']:7.1f}  "
              f"wake-ups {f['wakeups']:5.2f}  preempted {f['preempted']:5.2f}   ({f['core_pct']:4.1f} % of a core)")
        for tname, g in f["by_thread"].items():
            if g["cpu_us"] >= 0.5 or g["wakeups"] >= 0.01:
                print(f"      {tname:<18s} x{g['count']:<2d} CPU {g['cpu_us']:7.1f}  wait {g['wait_us']:7.1f}"
                      f"  wake-ups {g['wakeups']:5.2f}  preempted {g['preempted']:5.2f}")
    cpu = sum(f["cpu_us"] for f in per.values())
    print(f"  all         CPU {cpu:7.1f} us/tick ({cpu * 1e-6 * ticks / r['window_s']:.2f} cores), "
          f"wake-ups {sum(f['wakeups'] for f in per.values()):.2f}/tick")
    _print_timeline(r["timeline"])
    _print_controller_timeline(r["controller_timeline"])
    return 0


def _print_timeline(tl: dict) -> None:
    from kinopush.ticktrace import HOPS

    adds = "they add up to the tick" if tl["coupling"] == "gauss-seidel" else \
        "the plant steps while the mapper computes: the hops overlap"
    print(f"  the tick hop by hop, us ({tl['ticks']} ticks from a third of the run on, one clock for "
          f"every process; {adds}):" + (f" {tl['held']} ticks held an older command, left out" if tl["held"] else ""))
    _print_hops(HOPS + (("tick", "state k -> state k + 1 published"),), {**tl["hops"], "tick": tl["tick"]})
    if tl["violations"]:
        print(f"      ({tl['violations']} ticks break causality on the stamps: the timeline is not trustworthy)")


def _print_hops(spec, hops: dict) -> None:
    """A header and one row per hop of ``spec`` ((name, what it spans)) that has figures (us)."""
    print(f"      {'':<19s} {'median':>8s} {'mean':>8s} {'p90':>8s} {'p99':>8s}")
    for h, what in spec:
        v = hops.get(h)
        if v:
            print(f"      {h:<19s} {v['median']:8.1f} {v['mean']:8.1f} {v['p90']:8.1f} {v['p99']:8.1f}   {what}")


def _print_controller_timeline(ct: dict | None) -> None:
    from kinopush.ticktrace import CONTROLLER_HOPS

    if ct is None:
        print("  the controller wrote no tick trace (a replacement controller need not)")
        return
    print(f"  the controller's updates, us ({ct['updates']} updates in the same span; the wrench hop over "
          f"the {ct['waited']} the mapper waited for):")
    _print_hops(CONTROLLER_HOPS, ct["hops"])
    if ct["violations"]:
        print(f"      ({ct['violations']} updates break causality on the stamps: not trustworthy)")


def main_bench_soak(argv=None) -> int:
    """Real-time soak: walking in place for minutes in real time; deadline misses, no fall."""
    from kinopush.launcher import run_multiprocess
    from kinopush.rt_bench import host_steal_s, steal_text
    from kinopush.scenario import add_command_options, command_options

    ap = argparse.ArgumentParser(prog="kinopush bench soak")
    ap.add_argument("--scenario", default=str(SHARE_DIR / "scenarios" / "walk_in_place.toml"))
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--coupling", choices=("gauss-seidel", "jacobi"), default="jacobi",
                    help="default jacobi: the real robot's bus (the mapper has 1.8 ticks, not 0.8)")
    add_command_options(ap)
    ap.add_argument("--out", default=None, help="keep the run here (default: a temporary directory)")
    a = ap.parse_args(argv)
    sc = _scenario(a.scenario, a.minutes * 60.0, run={"duration": a.minutes * 60.0,
                                                       "timing": "realtime", "coupling": a.coupling})
    sc = command_options(sc, a, prog="kinopush bench soak")
    steal0 = host_steal_s()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.out) if a.out else Path(tmp)
        s = run_multiprocess(sc, run_dir=out / sc.run.name)
    steal = steal_text(steal0, host_steal_s())
    miss = s.get("deadline_misses") or 0
    ratio = miss / max(1, s["ticks"])
    print(f"soak: {sc.run.name}, {a.minutes:g} min real time ({a.coupling}, communication step "
          f"{sc.plant.dt * 1e3:g} ms, mapper.command = {sc.mapper.command}): {s['ticks']} ticks, "
          f"RTF {s['real_time_factor']:.3f}, {steal}")
    print(f"  deadline misses {miss} ({ratio * 100:.3f} % of ticks; target < 1 %): late commands "
          f"{s.get('late_commands')}, plant overruns {s.get('overruns')}")
    if s.get("state_lateness_ms"):
        lt = s["state_lateness_ms"]
        print(f"  state publication lateness: median {lt['median']:.3f} ms, p99 {lt['p99']:.3f} ms, max {lt['max']:.3f} ms")
    for n in ("controller", "mapper"):
        c = s.get(f"{n}_compute_ms")
        if c:
            print(f"  {n} compute: median {c['median_ms']:.3f} ms, p99 {c['p99_ms']:.3f} ms")
    print(f"  fell: {s['fell']}   trunk height max |dz| {s['trunk_height_max_dev_m']:.3f} m   roll/pitch max "
          f"{s['trunk_roll_max_deg']:.2f} / {s['trunk_pitch_max_deg']:.2f} deg")
    return 0 if ratio < 0.01 and not s["fell"] else 1


def _pingpong_main(argv) -> int:
    role, endpoint, n = argv[0], argv[1], int(argv[2])
    _pingpong_child(role, endpoint, n, float(argv[3]) if len(argv) > 3 else 0.0,
                    argv[4] if len(argv) > 4 else "peer")
    return 0


def main_bench_fmu(argv=None) -> int:
    """Plant step cost and run real-time factor with MuJoCo vs FMU box-ground friction."""
    from kinopush.fmu.friction import bench_friction
    from kinopush.runner import run_inprocess

    ap = argparse.ArgumentParser(prog="kinopush bench fmu")
    ap.add_argument("--scenario", default=str(ROOT_SCENARIO))
    ap.add_argument("--duration", type=float, default=3.0)
    a = ap.parse_args(argv)
    print(f"friction backends on {Path(a.scenario).name}, {a.duration:.1f} s simulated (in-process runner)")
    for backend in ("mujoco", "fmu"):
        sc = _scenario(a.scenario, a.duration, plant={"friction": backend})
        r = run_inprocess(sc)
        t = r.timings["plant"]
        print(f"  {backend:<7s} plant step median {t['median_ms']:.3f} ms  p99 {t['p99_ms']:.3f} ms   "
              f"run real-time factor {r.rtf:.2f}x")
    b = bench_friction(20000)
    print(f"  FMU call alone: {json.dumps(b)}")
    return 0


if __name__ == "__main__":
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "pingpong":
        sys.exit(_pingpong_main(sys.argv[2:]))
