"""CPU scheduling of the services, in real time and in lockstep.

On a 2-core machine shared with other work, a real-time run keeps its deadlines only if the
services on the tick's path run as soon as their message arrives. So each of them asks for the
Linux real-time policy SCHED_FIFO, which needs CAP_SYS_NICE (root, or ``docker run --cap-add
SYS_NICE``); failing that, a lower nice value; failing that, nothing. None of them spins: each
blocks until its input arrives, and the kernel's real-time throttle (``sched_rt_runtime_us``,
95 % by default) leaves the rest of the machine its share.

Priorities: the plant above the mapper, the mapper above the controller, except where the
kernel places the services on two or more CPUs (not pinned): there the controller shares the
mapper's priority (in lockstep also without a controller latency: :func:`lockstep_scheduling`).
Linux wakes a real-time task on the CPU it ran on last when that CPU runs a task of lower
priority (which it preempts), and looks for another CPU only when it runs one of equal or higher
priority. So with the controller below the mapper, the mapper's 1 kHz answers preempted the MPC
update even when the other CPU was idle; at equal priority they go to the other CPU, which the
plant leaves free between its steps, and the update runs through. Where the mapper is pinned to
the controller's CPU and must answer ticks during the update, it stays above.

Real time, CPUs: in Gauss-Seidel the services are placed on CPUs (when there are at least two):
the plant and the mapper take turns, so they share one CPU (a hand-over then needs no wake-up of
an idle CPU, which costs hundreds of microseconds in a virtual machine) and the controller gets
the other. In Jacobi the kernel places them (pinned like Gauss-Seidel, or the plant and the
mapper on a CPU each, missed more deadlines).

Lockstep: a run's result does not depend on scheduling, only its speed does. On a machine with
at least two CPUs the services are placed on CPUs (:func:`lockstep_placement`): in Gauss-Seidel
the plant and the mapper take turns, so they share CPU 0 and the controller and planner take
CPU 1; in Jacobi the plant and the mapper compute at the same time, so the plant takes CPU 0 and
the mapper CPU 1 (with the controller and planner). The plant, the mapper and the controller
also ask for SCHED_FIFO (:func:`lockstep_scheduling`): a message that wakes one of them then runs
it at once, instead of waiting behind the supervisor's recorder and router, which take 20-40 % of
a core; the supervisor then asks for SCHED_FIFO below them (:func:`supervisor_lockstep_scheduling`),
so that its recorder keeps up with the faster run. The recorder thread runs at a higher nice
value in every run (``kinopush.launcher``; it matters where the supervisor has the default policy).
Measured in services/kinopush/RESULTS-cosim.md.

On bare metal a real-time run also asks the kernel's PM QoS for a CPU wake-up latency of 0 us
(:func:`cpu_latency_request`, as cyclictest does): idle CPUs then poll instead of halting, and
no thread waits for a CPU to leave a deep idle state. On a virtual machine it does not
(:func:`rt_cpu_latency`): a polling vCPU looks busy to the host, which then takes it from the
guest for milliseconds at a time (steal): on this project's VM polling shortened the round
trips and the MPC's tail but doubled the missed deadlines (RESULTS-cosim.md). A run that wants
it anyway holds it with ``kinopush run --cpu-latency-us 0`` (any timing). It costs idle power
while held.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import struct

#: SCHED_FIFO priority (1..99) per service; others keep the default policy. Where the kernel
#: places the services on two or more CPUs the controller takes the mapper's (:func:`rt_priority`)
RT_PRIORITY = {"plant": 30, "mapper": 29, "controller": 28}
#: SCHED_FIFO priority of the process that supervises a lockstep run (below every service)
SUPERVISOR_PRIORITY = 10
#: nice value asked for when SCHED_FIFO is not permitted
RT_NICE = -5
#: CPU slot (index into the CPUs this process may use) per coupling and service (none: not pinned)
RT_CPU = {"gauss-seidel": {"plant": 0, "mapper": 0, "controller": 1}}


#: True in a process that runs one service alone (``kinopush service``, set by
#: :func:`one_service_process`): lockstep placement pins the whole process, so a process hosting
#: several services (tests, threads) is never pinned
_ONE_SERVICE = False


def one_service_process() -> None:
    """Declare that this process runs a single service (enables :func:`lockstep_placement` and
    :func:`lockstep_scheduling`)."""
    global _ONE_SERVICE
    _ONE_SERVICE = True


#: lockstep: CPU slot per coupling and service (none: not pinned)
LOCKSTEP_CPU = {"gauss-seidel": {"plant": 0, "mapper": 0, "controller": 1, "planner": 1},
                "jacobi": {"plant": 0, "mapper": 1, "controller": 1, "planner": 1}}


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def rt_priority(service: str, *, with_mapper: bool) -> int | None:
    """SCHED_FIFO priority of a service (None: the default policy). ``with_mapper``: the
    controller takes the mapper's priority, so neither preempts the other (module docstring)."""
    if service == "controller" and with_mapper:
        return RT_PRIORITY["mapper"]
    return RT_PRIORITY.get(service)


def _ask_fifo(tids: list[int], prio: int, *, reset_on_fork: bool = False, nice: bool = True):
    """SCHED_FIFO ``prio`` for the threads (``reset_on_fork``: processes they start get the
    default policy); failing that, nice RT_NICE for the process (if ``nice``); failing that,
    nothing. ``(fifo, what, restore)``: ``fifo`` True if SCHED_FIFO was applied."""
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    try:
        before = {t: (os.sched_getscheduler(t), os.sched_getparam(t)) for t in tids}
        for t in tids:
            os.sched_setscheduler(t, policy, os.sched_param(prio))
    except (OSError, AttributeError):
        if not nice:
            return False, "default", lambda: None
        try:
            nice0 = os.getpriority(os.PRIO_PROCESS, 0)
            os.setpriority(os.PRIO_PROCESS, 0, RT_NICE)
            return False, f"nice {RT_NICE}", lambda: _try(os.setpriority, os.PRIO_PROCESS, 0, nice0)
        except (OSError, AttributeError):
            return False, "default", lambda: None

    def restore() -> None:
        # threads started since inherited the policy: they go back to the default
        for t in _threads():
            was, param = before.get(t, (os.SCHED_OTHER, os.sched_param(0)))
            _try(os.sched_setscheduler, t, was, param)
    return True, f"SCHED_FIFO {prio}", restore


def _pin(tids: list[int], cpus: list[int], cpu: int):
    """Pin the threads (allowed on ``cpus``) to ``cpu``; returns the restore."""
    before = {}
    for t in tids:
        try:
            before[t] = os.sched_getaffinity(t)
        except OSError:  # a thread that has ended
            continue
        _try(os.sched_setaffinity, t, {cpu})

    def restore() -> None:
        for t in _threads():
            _try(os.sched_setaffinity, t, before.get(t, set(cpus)))
    return restore


def realtime_scheduling(service: str, coupling: str):
    """Give every thread of this process (its Zenoh threads too; threads started later inherit
    the caller's) the service's real-time scheduling. Returns ``(what, restore)``: what was
    applied ("SCHED_FIFO 30, CPU 0", "nice -5" or "default") and a function that puts the
    previous scheduling back (a long-lived service serves a lockstep run next)."""
    if service not in RT_PRIORITY:
        return "default", lambda: None
    tids = _threads()
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        cpus = []
    pinned = len(cpus) >= 2 and coupling in RT_CPU
    fifo, what, restore_fifo = _ask_fifo(tids, rt_priority(service, with_mapper=len(cpus) >= 2 and not pinned))
    if not fifo:
        return what, restore_fifo
    restore_pin = lambda: None  # noqa: E731
    if pinned:
        cpu = cpus[RT_CPU[coupling][service]]
        restore_pin = _pin(tids, cpus, cpu)
        what += f", CPU {cpu}"

    def restore() -> None:
        restore_fifo()
        restore_pin()
    return what, restore


def lockstep_scheduling(service: str, coupling: str, *, latency_ticks: int):
    """A lockstep run's scheduling for a process that runs this service alone
    (:func:`one_service_process`): its CPU placement (:func:`lockstep_placement`), and for the
    plant, the mapper and the controller SCHED_FIFO at :func:`rt_priority` (their result does not
    depend on it, only their speed). The controller shares the mapper's priority where the
    kernel places them on two or more CPUs, as in real time, and with ``latency_ticks`` = 0: the
    MPC update is then on the tick's path (the tick after the controller's waits for its
    wrench), and it ran faster uninterrupted than preempted by the mapper's one answer during it
    (Jacobi; RESULTS-cosim.md). With a latency the mapper answers ticks during the update, so it
    preempts it. Returns ``(what, restore)`` ("CPU 1, SCHED_FIFO 29", "not pinned, nice -5",
    "CPU 1" for the planner, "default", ...)."""
    where, restore_pin = lockstep_placement(service, coupling)
    if not _ONE_SERVICE or service not in RT_PRIORITY:
        return where, restore_pin
    try:
        placed = where == "default" and len(os.sched_getaffinity(0)) >= 2
    except (OSError, AttributeError):
        placed = False
    _, how, restore_fifo = _ask_fifo(_threads(), rt_priority(service, with_mapper=placed or latency_ticks == 0))

    def restore() -> None:
        restore_fifo()
        restore_pin()
    return f"{'not pinned' if where == 'default' else where}, {how}", restore


def supervisor_lockstep_scheduling():
    """For the process that supervises a lockstep run (its router and recorder): SCHED_FIFO
    :data:`SUPERVISOR_PRIORITY`, below every service, for all its threads, and the default policy
    for the processes it starts. With the services at SCHED_FIFO the recorder would otherwise
    write only with the CPU they leave, and fall behind a lockstep run (RESULTS-cosim.md).
    ``(what, restore)``; nothing where it is not permitted."""
    _, what, restore = _ask_fifo(_threads(), SUPERVISOR_PRIORITY, reset_on_fork=True, nice=False)
    return what, restore


def lockstep_placement(service: str, coupling: str):
    """Pin every thread of this process (its Zenoh threads too; later threads inherit it) to the
    service's CPU of :data:`LOCKSTEP_CPU`, when the process runs this service alone
    (:func:`one_service_process`) and may use at least two CPUs. Returns
    ``(what, restore)`` like :func:`realtime_scheduling` ("CPU 0" or "default")."""
    slot = LOCKSTEP_CPU.get(coupling, {}).get(service)
    if slot is None or not _ONE_SERVICE:
        return "default", lambda: None
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        return "default", lambda: None
    if len(cpus) < 2:
        return "default", lambda: None
    cpu = cpus[slot]
    return f"CPU {cpu}", _pin(_threads(), cpus, cpu)


#: the kernel's PM QoS interface: a CPU wake-up latency (int32, us) written to it holds for the
#: whole machine while the file stays open
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
#: wake-up latency a real-time run asks for on bare metal, us (0: idle CPUs poll)
RT_CPU_LATENCY_US = 0
#: where the CPU flags are read (the x86 ``hypervisor`` flag: the CPUID bit hypervisors set)
CPUINFO = "/proc/cpuinfo"
#: the largest request (the kernel's PM QoS default, "no constraint")
MAX_LATENCY_US = 2_000_000_000


def cpu_latency_request(us: int, *, device: str = CPU_LATENCY_DEVICE):
    """Hold a PM QoS request that every CPU wakes within ``us`` microseconds (0..2e9).

    Returns ``(what, release)``: what was applied ("CPU wake-up latency <= 0 us", or "CPU
    wake-up latency default (...)" naming why not: no such device, not permitted) and a function
    that drops the request (idempotent; the kernel also drops it when the process exits). Needs
    write access to ``device`` (root; in a container, the device passed in)."""
    us = _checked_latency_us(us)
    try:
        fd = os.open(device, os.O_WRONLY)
        try:
            os.write(fd, struct.pack("=i", us))
        except OSError:
            os.close(fd)
            raise
    except OSError as exc:
        return f"CPU wake-up latency default ({device}: {exc.strerror or exc})", lambda: None
    held = [fd]

    def release() -> None:
        if held:
            _try(os.close, held.pop())
    return f"CPU wake-up latency <= {us} us", release


def on_virtual_machine(*, cpuinfo: str = CPUINFO) -> bool:
    """True when this is a virtual machine as its CPU flags say (``hypervisor``, x86); False
    when they do not say so or cannot be read."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return "hypervisor" in line.split(":", 1)[-1].split()
    except OSError:
        pass
    return False


def rt_cpu_latency(*, cpuinfo: str = CPUINFO) -> tuple[int | None, str]:
    """The CPU wake-up latency a real-time service asks for: ``(RT_CPU_LATENCY_US, "")`` on bare
    metal; ``(None, why)`` on a virtual machine, where idle vCPUs that poll look busy to the host,
    which then takes them from the guest for milliseconds at a time (measured in
    RESULTS-cosim.md). ``kinopush run --cpu-latency-us 0`` still holds it for a run."""
    if on_virtual_machine(cpuinfo=cpuinfo):
        return None, "not requested on a virtual machine: polling vCPUs invite the host to take them"
    return RT_CPU_LATENCY_US, ""


def _checked_latency_us(us) -> int:
    """``us`` as an int in 0..MAX_LATENCY_US; ValueError naming the range otherwise."""
    v = int(us)
    if not 0 <= v <= MAX_LATENCY_US:
        raise ValueError(f"cpu latency must be 0..{MAX_LATENCY_US} us, got {us}")
    return v


def latency_us_arg(value: str) -> int:
    """argparse type of ``--cpu-latency-us``: an integer 0..2000000000 (else exit 2, naming it)."""
    try:
        return _checked_latency_us(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r}: allowed an integer 0..{MAX_LATENCY_US} (us)") from None


@contextlib.contextmanager
def cpu_latency_held(us: int | None):
    """:func:`cpu_latency_request` for a ``with`` block; yields what was applied (None when
    ``us`` is None: nothing asked)."""
    if us is None:
        yield None
        return
    what, release = cpu_latency_request(us)
    try:
        yield what
    finally:
        release()


def _try(fn, *args) -> None:
    try:
        fn(*args)
    except (OSError, AttributeError):
        pass
