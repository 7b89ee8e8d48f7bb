"""The ``kinopush`` command line.

Exit codes: 0 ok, 1 run failed (the message names the service), 2 bad input (scenario or
arguments: the message names the field and the allowed range), 3 infeasible plan, 130 Ctrl-C.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

EXIT_OK, EXIT_FAIL, EXIT_INPUT, EXIT_INFEASIBLE = 0, 1, 2, 3
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _load(path: str, overrides: dict | None = None):
    from kinopush.scenario import load_scenario

    sc = load_scenario(path)
    if overrides:
        sc = sc.with_overrides(**overrides)
    return sc


def _overrides(args) -> dict:
    o: dict = {}
    if getattr(args, "duration", None) is not None:
        o.setdefault("run", {})["duration"] = args.duration
    if getattr(args, "timing", None):
        o.setdefault("run", {})["timing"] = args.timing
    if getattr(args, "run", None):
        o.setdefault("run", {})["name"] = args.run
    return o


def _announce(what: str, run: str):
    def say(endpoint: str) -> None:
        print(f"kinopush {what}: run '{run}' via the Zenoh router at {endpoint} "
              f"(see its keys: kinopush keys --connect {endpoint})", flush=True)
    return say


def cmd_run(args) -> int:
    from kinopush.summary import format_summary

    sc = _load(args.scenario, _overrides(args))
    out = Path(args.out) / sc.run.name
    if args.runner == "inprocess":
        from kinopush.runner import run_inprocess

        run_inprocess(sc, run_dir=out)
        summary = json.loads((out / "summary.json").read_text())
    else:
        from kinopush.launcher import RunFailed, run_multiprocess

        try:
            summary = run_multiprocess(sc, run_dir=out, endpoint=args.listen or DEFAULT_ENDPOINT,
                                       endpoint_fallback=args.listen is None,
                                       on_router=_announce("run", sc.run.name))
        except RunFailed as exc:
            print(f"kinopush run: FAILED: {exc}", file=sys.stderr)
            s = out / "summary.json"
            if s.exists():
                print(format_summary(json.loads(s.read_text())))
            print(f"recording: {out / 'run.mcap'}", file=sys.stderr)
            return 130 if "Ctrl-C" in str(exc) else EXIT_FAIL
    print(format_summary(summary))
    print(f"run directory: {out}")
    return EXIT_OK


def cmd_supervise(args) -> int:
    from kinopush.launcher import RunFailed, run_multiprocess
    from kinopush.summary import format_summary

    sc = _load(args.scenario, _overrides(args))
    out = Path(args.out) / sc.run.name
    try:
        summary = run_multiprocess(sc, run_dir=out, spawn=False, connect=args.connect,
                                   on_router=_announce("supervise", sc.run.name))
    except RunFailed as exc:
        print(f"kinopush supervise: FAILED: {exc}", file=sys.stderr)
        return 130 if "Ctrl-C" in str(exc) else EXIT_FAIL
    print(format_summary(summary))
    print(f"run directory: {out}")
    return EXIT_OK


def cmd_service(args) -> int:
    import signal
    import threading

    from kinopush.service import open_retrying, serve

    expect = _load(args.scenario) if args.scenario else None
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    stop = threading.Event()

    def _term(*_):
        stop.set()  # (the KeyboardInterrupt may surface as another exception, e.g. mid-import)
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)

    def open_transport():
        return open_retrying(connect=args.connect, mode=args.zenoh_mode,
                             listen=[args.listen] if args.zenoh_mode == "peer" else None)
    try:
        return serve(args.name, open_transport=open_transport, run=args.run, once=args.once,
                     expect=expect, stop=stop)
    except KeyboardInterrupt:
        return 130
    except Exception:
        if stop.is_set():  # SIGTERM while importing/building: already logged by serve
            return 130
        raise


def _client(connect: str, what: str):
    """A Zenoh client session of the router at ``connect`` (None after a one-line error)."""
    from kinopush.transport import ZenohTransport

    try:
        return ZenohTransport(connect=[connect])
    except Exception as exc:  # zenoh.ZError
        print(f"kinopush {what}: no Zenoh router at {connect} ({str(exc).split(' at ')[0]}); "
              "give the endpoint `kinopush run` printed with --connect", file=sys.stderr)
        return None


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

    t = _client(args.connect, "echo")
    if t is None:
        return EXIT_FAIL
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

    t = _client(args.connect, "keys")
    if t is None:
        return EXIT_FAIL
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

    from kinopush.transport import open_router

    r = open_router(listen=args.listen)
    print(f"zenoh router listening on {args.listen}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        r.close()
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
    from kinopush.bench import main_bench_run
    return main_bench_run(rest)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kinopush", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scenario (multi-process co-simulation by default)")
    r.add_argument("scenario")
    r.add_argument("--runner", choices=("multiprocess", "inprocess"), default="multiprocess")
    r.add_argument("--out", default="runs", help="parent of the run directory (default: runs/)")
    r.add_argument("--run", help="run id (default: the scenario's run.name)")
    r.add_argument("--duration", type=float, help="override run.duration, s")
    r.add_argument("--timing", choices=("lockstep", "realtime"), help="override run.timing")
    r.add_argument("--listen", help=f"endpoint of the run's Zenoh router (default {DEFAULT_ENDPOINT}, "
                   "or a free port if that is taken; the run prints it)")
    s = sub.add_parser("service", help="run one service process: it serves run after run, each "
                       "built from the run description on the wire")
    s.add_argument("name", choices=("plant", "planner", "controller", "mapper"))
    s.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    s.add_argument("--run", help="serve only runs with this id (default: any run)")
    s.add_argument("--once", action="store_true", help="exit after one run")
    s.add_argument("--scenario", help="optional: check every run against this file and fail it, "
                   "naming the fields, where they differ")
    s.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="peer (default): direct links between services, discovered through the "
                        "router; client: all traffic through the router (e.g. across containers)")
    s.add_argument("--listen", default="tcp/127.0.0.1:0",
                   help="peer mode: endpoint this service listens on (default: an ephemeral loopback port)")
    su = sub.add_parser("supervise", help="publish the task and record a run of services started elsewhere")
    su.add_argument("scenario")
    su.add_argument("--connect", default=DEFAULT_ENDPOINT)
    su.add_argument("--out", default="runs")
    su.add_argument("--run", help="run id (default: the scenario's run.name)")
    su.add_argument("--duration", type=float)
    su.add_argument("--timing", choices=("lockstep", "realtime"))
    e = sub.add_parser("echo", help="print decoded messages of a key expression (latched ones "
                       "fetched too; enum fields by name)")
    e.add_argument("key", help="e.g. 'kinopush/stand/plant/state' or 'kinopush/**'")
    e.add_argument("--connect", default=DEFAULT_ENDPOINT)
    e.add_argument("--count", type=int, default=0, help="stop after N messages")
    e.add_argument("--timeout", type=float, default=0.0, help="stop after T s")
    e.add_argument("--json", action="store_true")
    k = sub.add_parser("keys", help="list the live keys with their message types and rates, and "
                       "the liveliness tokens (like ros2 topic list / hz)")
    k.add_argument("key", nargs="?", default="kinopush/**", help="key expression (default kinopush/**)")
    k.add_argument("--connect", default=DEFAULT_ENDPOINT)
    k.add_argument("--window", type=float, default=2.0, help="measuring window, s (default 2)")
    k.add_argument("--json", action="store_true")
    ro = sub.add_parser("router", help="run a Zenoh router (Python session in router mode)")
    ro.add_argument("--listen", default="tcp/0.0.0.0:7447")
    v = sub.add_parser("validate", help="check a scenario file and print it with defaults")
    v.add_argument("scenario")
    sub.add_parser("plan", help="solve the pushing pose (see kinopush plan --help)", add_help=False)
    b = sub.add_parser("bench", help="benchmarks: run | plan | mpc | fmu", add_help=False)
    b.add_argument("what", choices=("run", "plan", "mpc", "fmu"))
    sub.add_parser("report", help="run the scenarios and print the outcome table", add_help=False)
    sub.add_parser("sweep", help="seeded sweep of pushing setups over the paper's object ranges, "
                   "success table (see kinopush sweep --help)", add_help=False)
    f = sub.add_parser("fmu", help="friction FMU tools", add_help=False)
    f.add_argument("fmu_args", nargs=argparse.REMAINDER)
    return p


def main(argv: list[str] | None = None) -> int:
    from kinopush.scenario import ScenarioError

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "plan":
        from kinopush.planner.cli import main_plan
        return main_plan(argv[1:])
    if argv and argv[0] == "report":
        from kinopush.controller.report import main_report
        return main_report(argv[1:])
    if argv and argv[0] == "sweep":
        from kinopush.sweep import main_sweep
        return main_sweep(argv[1:])
    if argv and argv[0] == "fmu":
        from kinopush.fmu.build import main as fmu_main
        return fmu_main(argv[1:])
    p = build_parser()
    if argv and argv[0] == "bench":
        args, rest = p.parse_known_args(argv[:2])
        rest = argv[2:]
        try:
            return cmd_bench(args, rest)
        except ScenarioError as exc:
            print(f"kinopush: {exc}", file=sys.stderr)
            return EXIT_INPUT
    args = p.parse_args(argv)
    try:
        return {"run": cmd_run, "service": cmd_service, "echo": cmd_echo, "keys": cmd_keys,
                "router": cmd_router,
                "validate": cmd_validate, "supervise": cmd_supervise}[args.cmd](args)
    except ScenarioError as exc:
        print(f"kinopush: {exc}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
