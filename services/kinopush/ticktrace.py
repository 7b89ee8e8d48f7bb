"""Per-tick timestamps of the plant's, the mapper's and the controller's loops, and the timeline
of a tick built from them (``kinopush bench trace``): where the wall time of a multi-process tick
goes, hop by hop.

A service traces when ``KINOPUSH_TICK_TRACE`` names a directory: the plant, the mapper and the
controller then stamp each tick (the controller: each update) with ``time.perf_counter()``
(Linux: CLOCK_MONOTONIC, one clock for every process of a machine) and write ``<service>.npz``
there when their loop ends (one run per directory: a later run replaces it). Off by default; on, it costs a few clock reads per tick and
changes no result.

Stamps (s), one row per tick:

* plant, row k (the loop's tick k, whose step makes state k + 1): ``cmd_tick`` the tick of the
  command it steps with (real time: an older one when the coupling's came late); ``t_wait`` the
  loop iteration starts; ``t_cmd`` it has the command it steps with (lockstep: the coupling's;
  real time: after the latch); ``t_stepped`` the step is done; ``t_pub`` it starts publishing state k + 1 (real
  time: after sleeping to the tick's wall time; lockstep: = ``t_stepped``); ``t_done`` the
  publications are done.
* mapper, row k (state k): ``t_wait`` it starts waiting for a state; ``t_state`` state k is
  decoded; ``t_inputs`` the wrench is there too; ``t_computed`` the command is computed;
  ``t_done`` it is published.
* controller, one row per update (state k, k a multiple of the decimation): ``t_wait`` it starts
  waiting for a state; ``t_state`` state k is decoded; ``t_start`` it starts the update (after
  waiting for the planner's answer to a re-plan request, if it asked for one); ``t_computed``
  the wrench is computed; ``t_done`` the wrench is published (the preview goes out after).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from kinopush.coupling import first_wrench_tick

ENV = "KINOPUSH_TICK_TRACE"
FIELDS = {"plant": ("tick", "cmd_tick", "t_wait", "t_cmd", "t_stepped", "t_pub", "t_done"),
          "mapper": ("tick", "t_wait", "t_state", "t_inputs", "t_computed", "t_done"),
          "controller": ("tick", "t_wait", "t_state", "t_start", "t_computed", "t_done")}
clock = time.perf_counter


class TickTrace:
    """The rows of one service's loop; :meth:`save` writes them to ``<dir>/<service>.npz``."""

    def __init__(self, service: str, directory: Path):
        if service not in FIELDS:
            raise ValueError(f"TickTrace: service {service!r}; allowed: {sorted(FIELDS)}")
        self.service = service
        self.path = Path(directory) / f"{service}.npz"
        self.rows: list[tuple] = []
        self.add = self.rows.append

    @classmethod
    def from_env(cls, service: str) -> "TickTrace | None":
        """A trace when ``KINOPUSH_TICK_TRACE`` is set (to a directory), else None."""
        d = os.environ.get(ENV)
        return cls(service, Path(d)) if d else None

    def save(self, log=None) -> Path | None:
        """Write the rows; with ``log`` (a logger) a failure is logged instead of raised (a
        service's diagnostics never end its run)."""
        try:
            return self._save()
        except OSError as exc:
            if log is None:
                raise
            log.warning("tick trace not saved to %s: %s", self.path, exc)
            return None

    def _save(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rows = np.asarray(self.rows, dtype=np.float64).reshape(-1, len(FIELDS[self.service]))
        np.savez(self.path, rows=rows, fields=np.array(FIELDS[self.service]))
        return self.path


def load(directory: Path, service: str) -> dict[str, np.ndarray]:
    """A saved trace as {field: column}; raises FileNotFoundError when the service wrote none."""
    with np.load(Path(directory) / f"{service}.npz") as z:
        rows, fields = z["rows"], [str(f) for f in z["fields"]]
    if tuple(fields) != FIELDS[service]:
        raise ValueError(f"{service} trace: fields {fields}, expected {list(FIELDS[service])}")
    return {f: rows[:, i] for i, f in enumerate(fields)}


#: the hops of a tick: (name, what it spans)
HOPS = (("state_to_mapper", "plant publishes state k -> the mapper has it decoded"),
        ("wrench_wait", "the mapper waits for the controller's wrench (its ticks only)"),
        ("mapper_compute", "the mapper computes command k"),
        ("command_to_plant", "the mapper publishes command k -> the plant has it"),
        ("plant_step", "the plant steps"),
        ("plant_to_publish", "the plant's step done -> it publishes (real time: the sleep)"))


#: the hops of a controller update: (name, what it spans); "wrench_to_mapper" includes the
#: publication, as the tick's hops do ("wrench_put", the publish call alone, overlaps it: the
#: receiver may have the wrench before the call returns)
CONTROLLER_HOPS = (
    ("state_to_controller", "plant publishes state k -> the controller has it decoded"),
    ("plan_wait", "the controller waits for the planner's answer to a re-plan request"),
    ("controller_compute", "the controller computes its wrench (the MPC update)"),
    ("wrench_to_mapper", "it publishes the wrench -> the mapper has it (lockstep: updates it waited for)"),
    ("wrench_put", "the controller's publish call alone (overlaps the hop above)"),
    ("mapper_wrench_wait", "the mapper's wait for that wrench (lockstep)"))


def _row_of(trace: dict[str, np.ndarray]) -> dict[int, int]:
    """{tick: row index} of a loaded trace."""
    return {int(k): i for i, k in enumerate(trace["tick"])}


def _stats(v) -> dict:
    a = np.asarray(v) * 1e6
    return ({"median": float(np.median(a)), "mean": float(a.mean()),
             "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99))}
            if a.size else {})


def controller_timeline(directory: Path, *, coupling: str, latency: int, timing: str = "lockstep",
                        ticks: tuple[int, int] | None = None) -> dict | None:
    """The hops of each traced controller update (us: median, mean, p90, p99), or None when the
    controller wrote no trace (a replacement controller need not).

    Update k: state k from the plant's row k - 1, the controller's row k, and in lockstep the
    mapper's row of the first tick that uses wrench k (``latency``: the run's wrench latency L,
    ticks; Gauss-Seidel: k + L; Jacobi: k + L + 1). The
    wrench hop is counted only for the updates the mapper was waiting for (it had its state
    before the wrench was computed), where its end is the mapper's wake-up. ``violations``:
    updates whose stamps break causality (state k decoded before the plant made it; a wrench
    taken in before it was computed). ``timing``: the run's ("lockstep" or "realtime"; in real
    time the mapper takes the newest wrench without waiting, so no wrench hop is matched)."""
    try:
        c = load(directory, "controller")
    except FileNotFoundError:
        return None
    p, m = load(directory, "plant"), load(directory, "mapper")
    p_row, m_row = _row_of(p), _row_of(m)
    lockstep = timing == "lockstep"
    lag = first_wrench_tick(coupling, latency=latency)
    lo, hi = ticks if ticks is not None else (1, 1 << 62)
    cols = {h: [] for h, _ in CONTROLLER_HOPS}
    used, bad, waited = 0, 0, 0
    for i, k in enumerate(c["tick"].astype(int).tolist()):
        ip0 = p_row.get(k - 1)
        if not lo <= k <= hi or ip0 is None:
            continue
        used += 1
        t_state, t_start, t_comp, t_done = (c[f][i] for f in ("t_state", "t_start", "t_computed", "t_done"))
        if t_state < p["t_stepped"][ip0]:
            bad += 1
        cols["state_to_controller"].append(t_state - p["t_pub"][ip0])
        cols["plan_wait"].append(t_start - t_state)
        cols["controller_compute"].append(t_comp - t_start)
        cols["wrench_put"].append(t_done - t_comp)
        im = m_row.get(k + lag)
        if not lockstep or im is None:
            continue
        t_in = m["t_inputs"][im]
        if t_in < t_comp:
            bad += 1
        cols["mapper_wrench_wait"].append(t_in - m["t_state"][im])
        if m["t_state"][im] < t_comp:
            waited += 1
            cols["wrench_to_mapper"].append(t_in - t_comp)
    return {"updates": used, "waited": waited, "violations": bad,
            "hops": {h: _stats(v) for h, v in cols.items()}}


def timeline(directory: Path, *, coupling: str, ticks: tuple[int, int] | None = None) -> dict:
    """The hops of each traced tick k (plant rows k - 1 and k, mapper row k), in us: median,
    mean, p90 and p99 per hop and of the tick (state k -> state k + 1 publication).

    Gauss-Seidel: the hops are the tick's critical path, one after the other, and they add up
    to the tick exactly. Jacobi: the plant steps k with command k - 1 while the mapper computes
    command k, so "command_to_plant" is command k until the plant takes it at tick k + 1 (it
    includes the plant's own step) and the hops overlap. ``ticks``: (first, last) traced tick
    to use. Ticks whose plant stepped with an older command (real time: it came late) are
    counted in ``held`` and left out. Also checks causality on the shared clock (a message is
    had only after it was made); ``violations`` counts the ticks where it does not hold (0
    unless the stamps are wrong)."""
    p, m = load(directory, "plant"), load(directory, "mapper")
    p_row, m_row = _row_of(p), _row_of(m)
    jacobi = coupling == "jacobi"
    lo, hi = ticks if ticks is not None else (1, 1 << 62)
    cols = {h: [] for h, _ in HOPS}
    tick_us, bad, used, held = [], 0, 0, 0
    for k, im in m_row.items():
        ip, ip0 = p_row.get(k), p_row.get(k - 1)
        ip1 = p_row.get(k + 1) if jacobi else ip
        if not lo <= k <= hi or ip is None or ip0 is None or ip1 is None:
            continue
        if int(p["cmd_tick"][ip1]) != k:
            held += 1
            continue
        used += 1
        t_state, t_in, t_comp = m["t_state"][im], m["t_inputs"][im], m["t_computed"][im]
        t_cmd = p["t_cmd"][ip1]
        # state k exists once the plant's step k - 1 is done; command k once the mapper computed it
        if t_state < p["t_stepped"][ip0] or t_cmd < t_comp:
            bad += 1
        cols["state_to_mapper"].append(t_state - p["t_pub"][ip0])
        cols["wrench_wait"].append(t_in - t_state)
        cols["mapper_compute"].append(t_comp - t_in)
        cols["command_to_plant"].append(t_cmd - t_comp)
        cols["plant_step"].append(p["t_stepped"][ip] - p["t_cmd"][ip])
        cols["plant_to_publish"].append(p["t_pub"][ip] - p["t_stepped"][ip])
        tick_us.append(p["t_pub"][ip] - p["t_pub"][ip0])

    return {"coupling": coupling, "ticks": used, "held": held, "violations": bad,
            "hops": {h: _stats(v) for h, v in cols.items()}, "tick": _stats(tick_us)}
