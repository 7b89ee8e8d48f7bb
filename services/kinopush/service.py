"""``kinopush service NAME``: a long-lived service process that serves run after run.

It waits for a supervisor (a liveliness token ``kinopush/{run}/alive/supervisor``), fetches
that run's description from the wire (``supervisor/run``, ``supervisor/task``), serves the run
to its end and leaves it. Each run gets a fresh Zenoh session, so every subscription, queryable
and token of a run goes with it and the next run starts clean. ``run`` serves only runs with
that id; ``once`` returns after one run. A service given a scenario file (``expect``) checks
every run against it and fails the run, naming the fields, where they differ.
"""
from __future__ import annotations

import importlib
import logging
import queue
import threading
import time

from kinopush.node import ERROR, ServiceError
from kinopush.protocol import DecodeError, decode, load_manifest, message_types

log = logging.getLogger("kinopush.service")

#: service name -> (module, function serving one run)
NODES = {"plant": ("kinopush.plant.node", "run_plant"),
         "planner": ("kinopush.planner.node", "run_planner"),
         "controller": ("kinopush.controller.node", "run_controller"),
         "mapper": ("kinopush.mapper.node", "run_mapper")}


def _run_of(key: str) -> str:
    """The run id in a liveliness key (the ``{run}`` chunk of the manifest's template)."""
    i = load_manifest().liveliness.split("/").index("{run}")
    return key.split("/")[i]


def next_run(transport, *, run: str | None, served: set, stop: threading.Event, name: str = ""):
    """Block until a supervisor of a run not served yet is alive; returns (run id, session)
    or None when ``stop`` is set. ``run``: only that run id (default: any); the service then
    declares its waiting token (so a supervisor of another run id can name the mismatch) and
    logs, once per run id, a supervisor it sees on another run id."""
    man = load_manifest()
    found: queue.Queue = queue.Queue()
    transport.watch_alive(man.alive_expr("supervisor", run="*"),
                          lambda key, up: found.put(_run_of(key)) if up else None)
    if run is not None and name:
        transport.declare_alive(man.waiting_expr(name, run=run))
    others: set = set()
    while not stop.is_set():
        try:
            r = found.get(timeout=0.25)
        except queue.Empty:
            continue
        if run is not None and r != run:
            if r not in others:
                others.add(r)
                log.warning("%s: a supervisor is up on run '%s', but this service serves only run "
                            "'%s' (--run): it did not join run '%s'", name or "service", r, run, r)
            continue
        payload = transport.fetch_latched(man.expr("supervisor", "run", run=r), timeout=5.0)
        if payload is None:
            continue  # that supervisor is gone already
        try:
            spec = decode(payload, expected="RunSpec")
        except DecodeError as exc:
            log.warning("run %s: undecodable supervisor/run (%s): not joining", r, exc)
            continue
        if (r, spec.session) not in served:
            return r, spec.session
    return None


def _report_error(transport, *, name: str, run: str, message: str) -> None:
    man = load_manifest()
    msg = message_types()["ServiceStatus"].make(service=name, state=ERROR, message=message)
    try:
        transport.publish(man.expr(name, "status", run=run), msg.encode())
    except Exception:  # best effort: leaving the run (the token goes) tells the supervisor too
        log.exception("status publish failed")


def serve(name: str, *, open_transport, run: str | None = None, once: bool = False,
          expect=None, stop: threading.Event | None = None) -> int:
    """Serve runs until ``stop`` (or after one run with ``once``). ``open_transport()`` returns
    a new Transport (one per run). Returns 0, or the exit code of the last run that failed in
    this service (kinopush.verdict.EXIT_CODES: 6 if the others did not join, else 1)."""
    from kinopush.verdict import EXIT_CODES

    module, fn_name = NODES[name]
    serve_one = getattr(importlib.import_module(module), fn_name)
    stop = stop or threading.Event()
    keep = {}
    if name == "planner":  # the NLP is built once per process, reused by every run
        from kinopush.planner.core import PlannerCore
        keep["core"] = PlannerCore()
    served: set = set()
    rc = 0
    log.info("%s: waiting for a run%s", name, f" '{run}'" if run else "")
    while not stop.is_set():
        t = open_transport()
        if t is None:  # stopped while reconnecting
            break
        try:
            got = next_run(t, run=run, served=served, stop=stop, name=name)
            if got is None:
                break
            served.add(got)
            run_id = got[0]
            log.info("%s: joining run %s (session %016x)", name, run_id, got[1])
            try:
                serve_one(transport=t, run=run_id, expect=expect, **keep)
                log.info("%s: run %s over", name, run_id)
            except ServiceError as exc:
                rc = EXIT_CODES.get(exc.code, EXIT_CODES["service_failed"])
                log.error("%s: run %s failed: %s (blames: %s)", name, run_id, exc, exc.service)
                _report_error(t, name=name, run=run_id, message=f"{exc.service}: {exc}")
            except Exception as exc:
                rc = EXIT_CODES["service_failed"]
                log.exception("%s: run %s failed", name, run_id)
                _report_error(t, name=name, run=run_id, message=f"{name}: {type(exc).__name__}: {exc}")
                if once or stop.is_set():  # stopping: do not wait for the next run
                    raise
        finally:
            t.close()
        if once:
            break
    return rc


def open_retrying(*, connect: str, mode: str, listen: list[str] | None, extra: dict | None = None,
                  stop: threading.Event | None = None):
    """A ZenohTransport to the router at ``connect``, retrying every second until it answers
    (the router went away between two runs: a restart, a reboot); None once ``stop`` is set.
    (The first session of a service does not retry: a wrong endpoint is a one-line error.)"""
    from kinopush.transport import TransportError, ZenohTransport

    n = 0
    while stop is None or not stop.is_set():
        try:
            return ZenohTransport(connect=[connect], mode=mode, listen=listen, extra=extra)
        except TransportError as exc:
            if n % 30 == 0:
                log.warning("%s; retrying every 1 s", exc)
            n += 1
            if stop is None:
                time.sleep(1.0)
            else:
                stop.wait(1.0)
    return None
