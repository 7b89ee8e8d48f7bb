"""The ``kinopush`` command line.

Exit codes (README, "Exit codes"; kinopush.verdict): 0 ok, 1 a service failed (named), 2 bad
input (scenario, arguments, run name, an existing run directory without --force: the message
names the field and the allowed range), 3 infeasible plan, 4 the robot fell, 5 real-time
deadline misses above 1 % of the ticks, 6 services did not join (both sides' run ids named),
7 network (port in use, router unreachable: the endpoint named), 8 output not writable,
130/143 interrupted (SIGINT/SIGTERM), 141 broken pipe. Every expected failure is one line on
stderr.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from kinopush.scenario import COUPLINGS, add_command_options
from kinopush.sched import latency_us_arg
from kinopush.verdict import EXIT_BROKEN_PIPE, EXIT_CODES, EXIT_INPUT, EXIT_OK

EXIT_FAIL, EXIT_DID_NOT_JOIN = EXIT_CODES["service_failed"], EXIT_CODES["did_not_join"]
EXIT_NETWORK, EXIT_UNWRITABLE = EXIT_CODES["network"], EXIT_CODES["unwritable"]
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class CliError(Exception):
    """An expected failure: one line on stderr, then exit ``code``."""

    def __init__(self, message: str, *, code: int):
        super().__init__(message)
        self.code = code


def _run_id(value: str) -> str:
    """argparse type of --run: a valid run id (exit 2 otherwise)."""
    from kinopush.scenario import run_id_problem

    why = run_id_problem(value)
    if why:
        raise argparse.ArgumentTypeError(f"{value!r}: allowed {why}")
    return value


CPU_LATENCY_HELP = ("hold a PM QoS request that every CPU wakes within US microseconds for the "
                    "run (0: idle CPUs poll instead of halting; faster hand-overs between the "
                    "processes, more idle power; needs write access to /dev/cpu_dma_latency). "
                    "Real-time runs ask for 0 in each service anyway")


def _warn_exposed(endpoint: str, what: str) -> None:
    from kinopush.transport import is_loopback

    if not is_loopback(endpoint):
        print(f"kinopush: warning: {what} listens on {endpoint}, reachable from other machines; "
              f"anyone who reaches it can command the robot unless --secure is on", file=sys.stderr)


def _load(path: str, overrides: dict | None = None):
    from kinopush.scenario import load_scenario

    sc = load_scenario(path)
    if overrides:
        sc = sc.with_overrides(**overrides)
    return sc


def _overrides(args, *, with_name: bool = True) -> dict:
    o: dict = {}
    if getattr(args, "duration", None) is not None:
        o.setdefault("run", {})["duration"] = args.duration
    if getattr(args, "timing", None):
        o.setdefault("run", {})["timing"] = args.timing
    if getattr(args, "coupling", None):
        o.setdefault("run", {})["coupling"] = args.coupling
    if with_name and getattr(args, "run", None):
        o.setdefault("run", {})["name"] = args.run
    return o


def _load_run(args, prog: str):
    """The scenario of ``kinopush run`` / ``supervise``: the file with the CLI's overrides
    (``--mapper-command`` and ``--comm-step`` included: a bad step exits 2 naming ``plant.dt``)."""
    from kinopush.scenario import command_options

    return command_options(_load(args.scenario, _overrides(args, with_name=False)), args, prog=prog)


def _claim(args, sc):
    """Claim the run directory: (scenario with the run id as its key prefix, RunDir). Without
    --run the id is unique (NAME-YYYYmmdd-HHMMSS): the wire-only services join any run id."""
    from kinopush.recording import claim_run_dir

    rd = claim_run_dir(Path(args.out), name=sc.run.name, run_id=args.run, force=args.force)
    if rd.run_id != sc.run.name:
        sc = sc.with_overrides(run={"name": rd.run_id})
    return sc, rd


def _secure_arg(args):
    """--secure [DIR] / KINOPUSH_SECURE: a credentials directory, "auto" (fresh ones), or None."""
    from kinopush.security import secure_dir

    return getattr(args, "secure", None) or (str(secure_dir(None)) if secure_dir(None) else None)


def _announce(what: str, run: str, out: Path, *, secure: bool = False):
    """on_router of run_multiprocess: the line that names the run id, the router endpoint (for
    echo / keys / your own service) and the run directory."""
    def say(endpoint: str) -> None:
        print(f"kinopush {what}: run '{run}' via the Zenoh router at {endpoint}"
              f"{' (secure)' if secure else ''} into {out} "
              f"(see its keys: kinopush keys --connect {endpoint})", flush=True)
    return say


def _finish(cmd: str, summary: dict, out: Path) -> int:
    from kinopush.summary import format_summary
    from kinopush.verdict import exit_code

    if summary.get("ticks"):
        print(format_summary(summary))
    print(f"run directory: {out}")
    rc = exit_code(summary)
    if rc:
        print(f"kinopush {cmd}: {summary['reasons'][0]['message']}", file=sys.stderr)
    return rc


def _progress(sc, args):
    """The live line of a run (kinopush.progress), unless --quiet."""
    from kinopush.progress import RunProgress

    return None if getattr(args, "quiet", False) else RunProgress(name=sc.run.name, duration_s=sc.run.duration)


def cmd_run(args) -> int:
    from kinopush.sched import cpu_latency_held

    sc, rd = _claim(args, _load_run(args, "kinopush run"))
    with cpu_latency_held(args.cpu_latency_us) as lat:
        if lat is not None:
            print(f"kinopush run: {lat}", flush=True)
        return _cmd_run(args, sc, rd)


def _cmd_run(args, sc, rd) -> int:
    import shutil
    import tempfile

    out = rd.path
    try:
        if args.runner == "inprocess":
            from kinopush.runner import run_inprocess

            print(f"run {rd.run_id} (in process): {out}", flush=True)
            run_inprocess(sc, run_dir=out, progress=_progress(sc, args))
            return _finish("run", json.loads((out / "summary.json").read_text()), out)
        from kinopush.launcher import RunFailed, run_multiprocess
        from kinopush.security import init

        if args.listen:
            _warn_exposed(args.listen, "the run's router")
        secure, tmp = _secure_arg(args), None
        if secure == "auto":  # fresh credentials for this run only, removed after it
            tmp = tempfile.mkdtemp(prefix="kinopush-secure-")
            secure = init(Path(tmp))
        try:
            # DEFAULT_ENDPOINT (so `kinopush echo` / `keys` reach the run without --connect),
            # a free loopback port if that is taken; --listen: exactly there (taken: exit 7)
            summary = run_multiprocess(sc, run_dir=out, endpoint=args.listen or DEFAULT_ENDPOINT,
                                       endpoint_fallback=args.listen is None,
                                       on_router=_announce("run", rd.run_id, out, secure=bool(secure)),
                                       secure=Path(secure) if secure else None,
                                       progress=_progress(sc, args))
        except RunFailed as exc:
            summary = exc.summary or {"reasons": [{"message": str(exc), "exit_code": EXIT_FAIL}]}
        finally:
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
        return _finish("run", summary, out)
    finally:
        rd.release()


def cmd_supervise(args) -> int:
    from kinopush.launcher import RunFailed, run_multiprocess

    # the services join any run id from the wire (unless started with --run ID: then give the
    # same --run here); without --run the id is unique, as for `kinopush run`
    sc, rd = _claim(args, _load_run(args, "kinopush supervise"))
    secure = _secure_arg(args)
    try:
        summary = run_multiprocess(sc, run_dir=rd.path, spawn=False, connect=args.connect,
                                   secure=Path(secure) if secure else None,
                                   on_router=_announce("supervise", sc.run.name, rd.path,
                                                       secure=bool(secure)),
                                   progress=_progress(sc, args))
    except RunFailed as exc:
        summary = exc.summary or {"reasons": [{"message": str(exc), "exit_code": EXIT_FAIL}]}
    finally:
        rd.release()
    return _finish("supervise", summary, rd.path)


def cmd_service(args) -> int:
    import signal
    import threading

    from kinopush.security import client_config, secure_dir
    from kinopush.service import open_retrying, serve
    from kinopush.transport import ZenohTransport

    expect = _load(args.scenario) if args.scenario else None
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)   # PyOpenGL's import notice
    slog = logging.getLogger(f"kinopush.{args.name}")
    secure = secure_dir(args.secure)
    mode = args.zenoh_mode
    if secure and mode == "peer":
        mode = "client"  # through the router only: peer links would bypass its access control
    if mode == "peer":
        _warn_exposed(args.listen, f"service {args.name}")
    conn = dict(connect=args.connect, mode=mode, listen=[args.listen] if mode == "peer" else None,
                extra=client_config(secure, args.name) if secure else None)
    stop = threading.Event()
    got = {}

    def _term(signum, _frame):
        got["signum"] = signum
        stop.set()  # (the KeyboardInterrupt may surface as another exception, e.g. mid-import)
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)

    first: list = []

    def open_transport():   # one session per run
        t = first.pop() if first else open_retrying(**conn, stop=stop)
        if t is not None:
            slog.info("connected to %s (zenoh %s)", args.connect, mode)
        return t
    from kinopush.sched import one_service_process

    one_service_process()   # this process is the service: lockstep may place it on a CPU
    try:
        # the first session fails in one line (exit 7) if no router answers within 3 s; the
        # sessions of later runs retry (a router restarted between runs)
        first.append(ZenohTransport(**{**conn, "connect": [args.connect]}))
        return serve(args.name, open_transport=open_transport, run=args.run, once=args.once,
                     expect=expect, stop=stop)
    except KeyboardInterrupt:
        return 128 + got.get("signum", signal.SIGINT)
    except Exception:
        if stop.is_set():  # SIGTERM while importing/building: already logged by serve
            return 128 + got.get("signum", signal.SIGTERM)
        raise


def _client(args):
    """A Zenoh client session of the router at ``args.connect`` (as 'observer' with --secure /
    KINOPUSH_SECURE); no router there: a one-line TransportError naming it (exit 7)."""
    from kinopush.security import OBSERVER, client_config, secure_dir
    from kinopush.transport import ZenohTransport

    secure = secure_dir(args.secure)
    return ZenohTransport(connect=[args.connect], extra=client_config(secure, OBSERVER) if secure else None)


def _show(key: str, payload: bytes, *, as_json: bool, latched: bool = False) -> str:
    """One message for echo: decoded, enum fields by name."""
    from kinopush.protocol import DecodeError, decode

    try:
        msg = decode(payload)
    except DecodeError as exc:
        return f"--- {key}: undecodable ({exc})"
    body = msg.TYPE.to_dict(msg, enum_names=True)
    if as_json:
        return json.dumps({"key": key, "type": msg.TYPE.name, **body})
    tag = ", latched" if latched else ""
    return f"--- {key} ({msg.TYPE.name}{tag})\n" + "\n".join(f"{k}: {v}" for k, v in body.items())


def cmd_echo(args) -> int:
    import threading

    t = _client(args)
    n = {"count": 0}
    lock = threading.Lock()
    done = threading.Event()

    def on(key, payload, latched=False):
        with lock:
            if done.is_set():
                return
            print(_show(key, payload, as_json=args.json, latched=latched), flush=True)
            n["count"] += 1
            if args.count and n["count"] >= args.count:
                done.set()
    t.subscribe(args.key, on)
    # latched keys (task, run description, plan) were published once: ask their queryables
    for key, payload in t.fetch_all(args.key, timeout=1.0):
        on(key, payload, latched=True)
    try:
        done.wait(args.timeout if args.timeout else None)
    except KeyboardInterrupt:
        pass
    t.close()
    return EXIT_OK


def cmd_keys(args) -> int:
    import threading
    import time

    from kinopush.protocol import DecodeError, load_manifest, peek_schema

    t = _client(args)
    man = load_manifest()
    seen: dict[str, dict] = {}
    lock = threading.Lock()

    def on(key, payload):
        now = time.monotonic()
        with lock:
            e = seen.setdefault(key, {"n": 0, "t0": now, "bytes": 0, "type": "?"})
            e["n"] += 1
            e["t1"] = now
            e["bytes"] += len(payload)
            if e["type"] == "?":
                try:
                    e["type"] = peek_schema(payload)[0].removeprefix("kinopush.")
                except DecodeError:
                    e["type"] = "undecodable"
    t.subscribe(args.key, on)
    try:
        time.sleep(args.window)  # the measuring window (a CLI tool: rates need wall time)
    except KeyboardInterrupt:
        pass
    latched = {}
    for key, payload in t.fetch_all(args.key, timeout=1.0):
        try:
            latched[key] = peek_schema(payload)[0].removeprefix("kinopush.")
        except DecodeError:
            latched[key] = "undecodable"
    tokens = t.alive_tokens(man.liveliness.format(run="*", service="*"), timeout=1.0)
    t.close()
    rows = []
    with lock:
        for key in sorted(set(seen) | set(latched)):
            e = seen.get(key, {"n": 0})
            n = e["n"]
            rate = (n - 1) / (e["t1"] - e["t0"]) if n > 1 and e["t1"] > e["t0"] else None
            spec = next((k for k in man.keys if man.type_for_expr(key) == k.type
                         and k.signal == key.split("/")[-1]), None)
            nominal = ("latched" if spec.latched else f"{spec.rate_hz:g} Hz") if spec else "-"
            rows.append({"key": key, "type": e.get("type") if n else latched[key],
                         "count": n, "rate_hz": rate, "latched": key in latched, "nominal": nominal})
    if args.json:
        print(json.dumps({"endpoint": args.connect, "window_s": args.window, "keys": rows,
                          "alive": tokens}, indent=2))
        return EXIT_OK
    print(f"keys on {args.connect} ({args.window:g} s window; rates from the messages seen)")
    w = max([len(r["key"]) for r in rows] + [20])
    print(f"{'key':<{w}}  {'type':<14} {'rate':>12} {'count':>7}  nominal")
    for r in rows:
        rate = f"{r['rate_hz']:.1f} Hz" if r["rate_hz"] is not None else ("latched" if r["latched"] else "-")
        print(f"{r['key']:<{w}}  {r['type']:<14} {rate:>12} {r['count']:>7}  {r['nominal']}")
    if not rows:
        print("(no messages)")
    print("alive: " + (", ".join(tokens) if tokens else "(no liveliness tokens)"))
    return EXIT_OK


def cmd_router(args) -> int:
    import time

    from kinopush.security import router_config, secure_dir
    from kinopush.transport import open_router

    _warn_exposed(args.listen, "the router")
    secure = secure_dir(args.secure)
    r = open_router(listen=args.listen, extra=router_config(secure) if secure else None)
    print(f"zenoh router listening on {args.listen}{' (secure: ' + str(secure) + ')' if secure else ''}",
          flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        r.close()
    return EXIT_OK


def cmd_recover(args) -> int:
    from kinopush.recording import recover

    p = Path(args.run)
    if not p.exists() and not p.is_absolute() and (Path(args.out) / args.run).exists():
        p = Path(args.out) / args.run
    mcap = p / "run.mcap" if p.is_dir() else p
    if not mcap.is_file():
        raise CliError(f"kinopush recover: no recording at {mcap}", code=EXIT_INPUT)
    try:
        r = recover(mcap)
    except OSError as exc:
        raise CliError(f"kinopush recover: cannot rewrite {mcap}: {exc.strerror or exc}",
                       code=EXIT_UNWRITABLE) from None
    if r.was_complete:
        print(f"{r.path}: complete, {r.messages} messages: nothing to recover")
    else:
        print(f"recovered {r.path}: {r.messages} messages, {r.unreadable} unreadable record(s) "
              f"lost; the damaged file is kept as {r.damaged}")
    return EXIT_OK


def cmd_secure(args) -> int:
    from kinopush.security import init

    d = init(Path(args.dir))
    print(f"credentials for {', '.join(sorted(p.stem for p in d.glob('*.key')))} and the router's "
          f"settings (passwords.txt, zenohd.json5) in {d}; use: --secure {d} or KINOPUSH_SECURE={d}")
    return EXIT_OK


def cmd_validate(args) -> int:
    from kinopush.plant.friction import friction_model_for
    from kinopush.scenario import to_toml

    sc = _load(args.scenario)
    fm = friction_model_for(sc)  # FMU problems are input errors too
    if fm is not None:
        fm.close()
    print(to_toml(sc))
    return EXIT_OK


def cmd_fingerprint(args) -> int:
    from kinopush.fingerprint import fingerprint, print_fingerprint
    from kinopush.runner import run_inprocess

    o = _overrides(args, with_name=False)
    if args.mapper_command:
        o["mapper"] = {"command": args.mapper_command}
    sc = _load(args.scenario, o)
    fp = fingerprint(run_inprocess(sc))
    if args.json:
        print(json.dumps({"scenario": sc.run.name, "duration_s": sc.run.duration, "coupling": sc.run.coupling,
                          "mapper_command": sc.mapper.command, **fp}, indent=2))
    else:
        print_fingerprint(fp, sc)
    return EXIT_OK


def cmd_bench(args, rest) -> int:
    if args.what == "plan":
        from kinopush.planner.cli import main_bench
        return main_bench(rest)
    if args.what == "mpc":
        from kinopush.controller.bench import main_bench_mpc
        return main_bench_mpc(rest)
    if args.what == "fmu":
        from kinopush.bench import main_bench_fmu
        return main_bench_fmu(rest)
    if args.what == "trace":
        from kinopush.bench import main_bench_trace
        return main_bench_trace(rest)
    if args.what == "soak":
        from kinopush.bench import main_bench_soak
        return main_bench_soak(rest)
    if args.what == "realtime":
        from kinopush.rt_bench import main_bench_realtime
        return main_bench_realtime(rest)
    if args.what == "record":
        from kinopush.record_bench import main_bench_record
        return main_bench_record(rest)
    from kinopush.bench import main_bench_run
    return main_bench_run(rest)


SECURE_HELP = ("authenticate with the credentials in DIR (kinopush secure init; or "
               "KINOPUSH_SECURE=DIR): the router lets each service publish only its own keys")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line (no usage block), exit 2; --help shows the usage
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_INPUT)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="kinopush", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scenario (multi-process co-simulation by default)")
    r.add_argument("scenario")
    r.add_argument("--runner", choices=("multiprocess", "inprocess"), default="multiprocess")
    r.add_argument("--out", default="runs", help="parent of the run directory (default: runs/)")
    r.add_argument("--run", type=_run_id, help="run id: key prefix and directory name (default: "
                   "the scenario's run.name + a timestamp, unique)")
    r.add_argument("--force", action="store_true", help="replace the run directory of --run if it exists")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.add_argument("--secure", nargs="?", const="auto", metavar="DIR",
                   help="authentication + access control; without DIR: fresh credentials for this run")
    r.add_argument("--duration", type=float, help="override run.duration, s")
    r.add_argument("--timing", choices=("lockstep", "realtime"), help="override run.timing")
    r.add_argument("--coupling", choices=COUPLINGS, help="override run.coupling")
    add_command_options(r)
    r.add_argument("--cpu-latency-us", type=latency_us_arg, metavar="US", help=CPU_LATENCY_HELP)
    r.add_argument("--listen", help=f"endpoint of the run's Zenoh router (default {DEFAULT_ENDPOINT}, "
                   "or a free loopback port if that is taken; the run prints it)")
    s = sub.add_parser("service", help="run one service process: it serves run after run, each "
                       "built from the run description on the wire")
    s.add_argument("name", choices=("plant", "planner", "controller", "mapper"))
    s.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    s.add_argument("--run", type=_run_id, help="serve only runs with this id (default: any run)")
    s.add_argument("--once", action="store_true", help="exit after one run")
    s.add_argument("--scenario", help="optional: check every run against this file and fail it, "
                   "naming the fields, where they differ")
    s.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="peer (default): direct links between services, discovered through the "
                        "router; client: all traffic through the router (e.g. across containers; "
                        "always with --secure)")
    s.add_argument("--listen", default="tcp/127.0.0.1:0",
                   help="peer mode: endpoint this service listens on (default: an ephemeral loopback port)")
    s.add_argument("--secure", metavar="DIR", help=SECURE_HELP)
    su = sub.add_parser("supervise", help="publish the task and record a run of services started elsewhere")
    su.add_argument("scenario")
    su.add_argument("--connect", default=DEFAULT_ENDPOINT)
    su.add_argument("--out", default="runs")
    su.add_argument("--run", type=_run_id, help="run id (default: the scenario's run.name; the "
                    "directory then gets a timestamp)")
    su.add_argument("--force", action="store_true", help="replace the run directory of --run if it exists")
    su.add_argument("--secure", metavar="DIR", help=SECURE_HELP)
    su.add_argument("--duration", type=float)
    su.add_argument("--timing", choices=("lockstep", "realtime"))
    su.add_argument("--coupling", choices=COUPLINGS)
    add_command_options(su)
    su.add_argument("--quiet", action="store_true", help="no progress line")
    e = sub.add_parser("echo", help="print decoded messages of a key expression (latched ones "
                       "fetched too; enum fields by name)")
    e.add_argument("key", help="e.g. 'kinopush/stand/plant/state' or 'kinopush/**'")
    e.add_argument("--connect", default=DEFAULT_ENDPOINT)
    e.add_argument("--count", type=int, default=0, help="stop after N messages")
    e.add_argument("--timeout", type=float, default=0.0, help="stop after T s")
    e.add_argument("--json", action="store_true")
    e.add_argument("--secure", metavar="DIR", help="log in as 'observer' (read-only) with the "
                   "credentials in DIR (or KINOPUSH_SECURE)")
    k = sub.add_parser("keys", help="list the live keys with their message types and rates, and "
                       "the liveliness tokens (like ros2 topic list / hz)")
    k.add_argument("key", nargs="?", default="kinopush/**", help="key expression (default kinopush/**)")
    k.add_argument("--connect", default=DEFAULT_ENDPOINT)
    k.add_argument("--window", type=float, default=2.0, help="measuring window, s (default 2)")
    k.add_argument("--json", action="store_true")
    k.add_argument("--secure", metavar="DIR", help="log in as 'observer' (read-only) with the "
                   "credentials in DIR (or KINOPUSH_SECURE)")
    ro = sub.add_parser("router", help="run a Zenoh router (Python session in router mode)")
    ro.add_argument("--listen", default=DEFAULT_ENDPOINT,
                    help=f"default {DEFAULT_ENDPOINT} (this machine only; another address warns)")
    ro.add_argument("--secure", metavar="DIR", help="authenticate sessions with the passwords in "
                    "DIR and enforce the manifest's publishers (or KINOPUSH_SECURE)")
    v = sub.add_parser("validate", help="check a scenario file and print it with defaults")
    v.add_argument("scenario")
    rc = sub.add_parser("recover", help="rewrite a damaged (cut short) run.mcap as a complete one")
    rc.add_argument("run", help="run directory, run.mcap path, or run id under --out")
    rc.add_argument("--out", default="runs")
    se = sub.add_parser("secure", help="security: 'kinopush secure init DIR' writes credentials "
                        "and the router's access control")
    se.add_argument("action", choices=("init",))
    se.add_argument("dir")
    sub.add_parser("plan", help="solve the pushing pose (see kinopush plan --help)", add_help=False)
    b = sub.add_parser("bench", help="benchmarks: run | plan | mpc | fmu | record | trace | soak | realtime",
                       add_help=False)
    b.add_argument("what", choices=("run", "plan", "mpc", "fmu", "record", "trace", "soak", "realtime"))
    sub.add_parser("report", help="run the scenarios and print the outcome table", add_help=False)
    fp = sub.add_parser("fingerprint", help="SHA-256 of every frame of an in-process run (wall-clock fields "
                        "zeroed): equal in two checkouts when a change kept the arithmetic")
    fp.add_argument("scenario", help="scenario file or shipped name")
    fp.add_argument("--duration", type=float, help="override run.duration, s")
    fp.add_argument("--coupling", choices=COUPLINGS, help="override run.coupling")
    fp.add_argument("--mapper-command", choices=["torque", "motor_pd"], help="override mapper.command")
    fp.add_argument("--json", action="store_true", help="print the fingerprint as JSON")
    sub.add_parser("sweep", help="seeded sweep of pushing setups over the paper's object ranges, "
                   "success table (see kinopush sweep --help)", add_help=False)
    sub.add_parser("robustness", help="controller robustness grids: disturbance | turn | neighbours | walk "
                   "(see kinopush robustness --help)", add_help=False)
    sub.add_parser("plot", help="the paper's figures of recorded runs as PNGs (see kinopush plot --help)",
                   add_help=False)
    sub.add_parser("replay", help="video of a recorded run: --mp4 / --gif (see kinopush replay --help)",
                   add_help=False)
    sub.add_parser("view", help="3D view in the browser (Rerun): live from the keys (--run ID) or of a "
                   "recording (RUN_DIR); see kinopush view --help", add_help=False)
    f = sub.add_parser("fmu", help="friction FMU tools", add_help=False)
    f.add_argument("fmu_args", nargs=argparse.REMAINDER)
    return p


def _dispatch(argv: list[str]) -> int:
    if argv and argv[0] == "plan":
        from kinopush.planner.cli import main_plan
        return main_plan(argv[1:])
    if argv and argv[0] == "report":
        from kinopush.controller.report import main_report
        return main_report(argv[1:])
    if argv and argv[0] == "sweep":
        from kinopush.sweep import main_sweep
        return main_sweep(argv[1:])
    if argv and argv[0] == "robustness":
        from kinopush.controller.robustness import main_robustness
        return main_robustness(argv[1:])
    if argv and argv[0] in ("plot", "replay", "view"):
        from kinopush.viz.plots import main_plot
        from kinopush.viz.video import main_replay
        from kinopush.viz.view import main_view
        return {"plot": main_plot, "replay": main_replay, "view": main_view}[argv[0]](argv[1:])
    if argv and argv[0] == "fmu":
        from kinopush.fmu.build import main as fmu_main
        return fmu_main(argv[1:])
    p = build_parser()
    if argv and argv[0] == "bench":
        args, rest = p.parse_known_args(argv[:2])
        return cmd_bench(args, argv[2:])
    args = p.parse_args(argv)
    return {"run": cmd_run, "service": cmd_service, "echo": cmd_echo, "keys": cmd_keys, "router": cmd_router,
            "validate": cmd_validate, "supervise": cmd_supervise, "recover": cmd_recover,
            "fingerprint": cmd_fingerprint,
            "secure": cmd_secure}[args.cmd](args)


def main(argv: list[str] | None = None) -> int:
    """Run a command; every expected failure is one line on stderr and its exit code."""
    import os

    from kinopush.recording import RunDirError
    from kinopush.scenario import ScenarioError
    from kinopush.security import SecurityError
    from kinopush.transport import TransportError

    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = argv[0] if argv else ""
    try:
        return _dispatch(argv)
    except ScenarioError as exc:
        print(f"kinopush: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except CliError as exc:
        print(exc, file=sys.stderr)
        return exc.code
    except RunDirError as exc:
        print(f"kinopush {cmd}: {exc}", file=sys.stderr)
        return EXIT_UNWRITABLE if exc.kind == "unwritable" else EXIT_INPUT
    except TransportError as exc:
        print(f"kinopush {cmd}: {exc}", file=sys.stderr)
        return EXIT_INPUT if exc.kind == "runtime" else EXIT_NETWORK
    except SecurityError as exc:
        print(f"kinopush {cmd}: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except BrokenPipeError:
        # the reader went away (`kinopush plan --json | head`): no traceback, and none at exit
        # when Python flushes stdout
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        print(f"kinopush {cmd}: output closed early (broken pipe)", file=sys.stderr)
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"kinopush {cmd}: interrupted (Ctrl-C)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
