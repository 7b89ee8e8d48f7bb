"""CPU scheduling of the services in a real-time run.

On a 2-core machine shared with other work, a real-time run keeps its deadlines only if the
services on the tick's path run as soon as their message arrives. So in a real-time run each of
them asks for the Linux real-time policy SCHED_FIFO (the plant above the mapper above the
controller: the 1 kHz loop before the 25 Hz MPC), which needs CAP_SYS_NICE (root, or
``docker run --cap-add SYS_NICE``); failing that, a lower nice value; failing that, nothing.
None of them spins: each blocks until its input arrives, and the kernel's real-time throttle
(``sched_rt_runtime_us``, 95 % by default) leaves the rest of the machine its share. Lockstep runs
keep the default scheduling (their result does not depend on it). The recorder thread runs at a
higher nice value in every run (``kinopush.launcher``).
"""
from __future__ import annotations

import os

#: SCHED_FIFO priority (1..99) per service; others keep the default policy
RT_PRIORITY = {"plant": 30, "mapper": 29, "controller": 28}
#: nice value asked for when SCHED_FIFO is not permitted
RT_NICE = -5


def _pin(service: str) -> str:
    """The plant and the mapper share one CPU, the controller gets another (at least 2 CPUs)."""
    import os as _os
    cpus = sorted(_os.sched_getaffinity(0))
    if len(cpus) < 2 or service not in ("plant", "mapper", "controller"):
        return ""
    cpu = cpus[0] if service in ("plant", "mapper") else cpus[1]
    _os.sched_setaffinity(0, {cpu})
    return f", CPU {cpu}"


def realtime_scheduling(service: str) -> str:
    """Give this thread (and the threads it starts afterwards) the service's real-time
    scheduling; returns what was applied: "SCHED_FIFO N", "nice N" or "default"."""
    prio = RT_PRIORITY.get(service)
    if prio is None:
        return "default"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return f"SCHED_FIFO {prio}" + (_pin(service) if os.environ.get("KP_PIN") == "1" else "")
    except (OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, RT_NICE)
        return f"nice {RT_NICE}"
    except (OSError, AttributeError):
        return "default"
