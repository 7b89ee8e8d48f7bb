"""The ``kinopush`` command line.

Exit codes: 0 ok, 1 run failed (the message names the service; also a real-time run that missed
more than 1 % of its deadlines), 2 bad input (scenario or arguments: the message names the field
and the allowed range), 3 infeasible plan, 130 Ctrl-C.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from kinopush.scenario import COUPLINGS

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
    if getattr(args, "coupling", None):
        o.setdefault("run", {})["coupling"] = args.coupling
    if getattr(args, "run", None):
        o.setdefault("run", {})["name"] = args.run
    return o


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
            summary = run_multiprocess(sc, run_dir=out)
        except RunFailed as exc:
            print(f"kinopush run: FAILED: {exc}", file=sys.stderr)
            s = out / "summary.json"
            if s.exists():
                print(format_summary(json.loads(s.read_text())))
            print(f"recording: {out / 'run.mcap'}", file=sys.stderr)
            return 130 if "Ctrl-C" in str(exc) else EXIT_FAIL
    print(format_summary(summary))
    print(f"run directory: {out}")
    return EXIT_FAIL if summary.get("realtime_reasons") else EXIT_OK


def cmd_supervise(args) -> int:
    from kinopush.launcher import RunFailed, run_multiprocess
    from kinopush.summary import format_summary

    sc = _load(args.scenario, _overrides(args))
    out = Path(args.out) / sc.run.name
    try:
        summary = run_multiprocess(sc, run_dir=out, spawn=False, connect=args.connect)
    except RunFailed as exc:
        print(f"kinopush supervise: FAILED: {exc}", file=sys.stderr)
        return EXIT_FAIL
    print(format_summary(summary))
    print(f"run directory: {out}")
    return EXIT_FAIL if summary.get("realtime_reasons") else EXIT_OK


def cmd_service(args) -> int:
    from kinopush.node import ServiceError
    from kinopush.transport import ZenohTransport

    sc = _load(args.scenario, _overrides(args))
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    if sc.run.timing == "realtime":  # before Zenoh starts its threads: they inherit it
        from kinopush.sched import realtime_scheduling

        logging.info("real-time scheduling: %s", realtime_scheduling(args.name, sc.run.coupling))
    t = ZenohTransport(connect=[args.connect], mode=args.zenoh_mode,
                       listen=[args.listen] if args.zenoh_mode == "peer" else None)
    import signal

    def _term(*_):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)
    try:
        if args.name == "plant":
            from kinopush.plant.node import run_plant
            stats = run_plant(scenario=sc, transport=t)
            logging.info("plant done: %s", stats)
        elif args.name == "mapper":
            from kinopush.mapper.node import run_mapper
            run_mapper(scenario=sc, transport=t)
        elif args.name == "controller":
            from kinopush.controller.node import run_controller
            run_controller(scenario=sc, transport=t)
        elif args.name == "planner":
            from kinopush.planner.node import run_planner
            run_planner(scenario=sc, transport=t)
        return EXIT_OK
    except ServiceError as exc:
        logging.error("%s (blames: %s)", exc, exc.service)
        return EXIT_FAIL
    except KeyboardInterrupt:
        return 130
    finally:
        t.close()


def cmd_echo(args) -> int:
    import threading

    from kinopush.protocol import DecodeError, decode
    from kinopush.transport import ZenohTransport

    t = ZenohTransport(connect=[args.connect])
    n = {"count": 0}
    done = threading.Event()

    def on(key, payload):
        if done.is_set():
            return
        try:
            msg = decode(payload)
            body = msg.TYPE.to_dict(msg)
            print(json.dumps({"key": key, "type": msg.TYPE.name, **body}) if args.json else
                  f"--- {key} ({msg.TYPE.name})\n" + "\n".join(f"{k}: {v}" for k, v in body.items()),
                  flush=True)
        except DecodeError as exc:
            print(f"--- {key}: undecodable ({exc})", flush=True)
        n["count"] += 1
        if args.count and n["count"] >= args.count:
            done.set()
    t.subscribe(args.key, on)
    try:
        done.wait(args.timeout if args.timeout else None)
    except KeyboardInterrupt:
        pass
    t.close()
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
    if args.what == "trace":
        from kinopush.bench import main_bench_trace
        return main_bench_trace(rest)
    if args.what == "soak":
        from kinopush.bench import main_bench_soak
        return main_bench_soak(rest)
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
    r.add_argument("--coupling", choices=COUPLINGS, help="override run.coupling")
    s = sub.add_parser("service", help="run one service process (joins a Zenoh router)")
    s.add_argument("name", choices=("plant", "planner", "controller", "mapper"))
    s.add_argument("--scenario", required=True)
    s.add_argument("--connect", default=DEFAULT_ENDPOINT, help=f"router endpoint (default {DEFAULT_ENDPOINT})")
    s.add_argument("--run", help="run id (default: the scenario's run.name)")
    s.add_argument("--duration", type=float)
    s.add_argument("--timing", choices=("lockstep", "realtime"))
    s.add_argument("--coupling", choices=COUPLINGS)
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
    su.add_argument("--coupling", choices=COUPLINGS)
    e = sub.add_parser("echo", help="print decoded messages of a key expression")
    e.add_argument("key", help="e.g. 'kinopush/stand/plant/state' or 'kinopush/**'")
    e.add_argument("--connect", default=DEFAULT_ENDPOINT)
    e.add_argument("--count", type=int, default=0, help="stop after N messages")
    e.add_argument("--timeout", type=float, default=0.0, help="stop after T s")
    e.add_argument("--json", action="store_true")
    ro = sub.add_parser("router", help="run a Zenoh router (Python session in router mode)")
    ro.add_argument("--listen", default="tcp/0.0.0.0:7447")
    v = sub.add_parser("validate", help="check a scenario file and print it with defaults")
    v.add_argument("scenario")
    sub.add_parser("plan", help="solve the pushing pose (see kinopush plan --help)", add_help=False)
    b = sub.add_parser("bench", help="benchmarks: run | plan | mpc | fmu | trace | soak", add_help=False)
    b.add_argument("what", choices=("run", "plan", "mpc", "fmu", "trace", "soak"))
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
        return {"run": cmd_run, "service": cmd_service, "echo": cmd_echo, "router": cmd_router,
                "validate": cmd_validate, "supervise": cmd_supervise}[args.cmd](args)
    except ScenarioError as exc:
        print(f"kinopush: {exc}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
