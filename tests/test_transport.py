"""Pulled channels and inbox waits: wake-ups, timeouts, stop, malformed frames (no timing)."""
import os
import threading

import numpy as np
import pytest

from kinopush.node import NodeContext
from kinopush.protocol import message_types
from kinopush.transport import InMemoryBus, InMemoryTransport

T = message_types()


def _blocked(ib):
    """Wait (on the inbox's own state, not on a clock) until its consumer blocks in recv."""
    while ib.deadline is None:
        os.sched_yield()


def test_memory_channel_wake_and_try_recv():
    t = InMemoryTransport(InMemoryBus())
    ch = t.channel("k/a", capacity=4)
    ch.wake()
    assert ch.recv() is None  # a wake-up, not a message
    t.publish("k/a", b"x")
    ch.wake()
    t.publish("k/a", b"y")
    assert ch.try_recv() == b"x" and ch.try_recv() == b"y" and ch.try_recv() is None
    ring = t.channel("k/b", capacity=2, drop_oldest=True)
    for p in (b"1", b"2", b"3"):
        t.publish("k/b", p)
    assert [ring.try_recv(), ring.try_recv(), ring.try_recv()] == [b"2", b"3", None]


def test_inbox_wait_returns_on_arrival_timeout_and_stop():
    bus = InMemoryBus()
    ctx = NodeContext(service="mapper", run="t", transport=InMemoryTransport(bus))
    pub = InMemoryTransport(bus)
    ib = ctx.inbox("plant", "state")
    try:
        # arrival wakes a blocked wait
        def send():
            _blocked(ib)
            pub.publish(ib.key, T["PlantState"].make(tick=5).encode())
        th = threading.Thread(target=send)
        th.start()
        assert ib.wait_tick(5, 60.0).tick == 5
        th.join()
        # the status thread ends a wait whose deadline passed
        assert ib.wait_tick(6, 0.1) is None
        # and every blocked wait once the run stops
        threading.Thread(target=lambda: (_blocked(ib), ctx.stop.set())).start()
        assert ib.wait_tick(6, 60.0, stop=ctx.stop) is None
    finally:
        ctx.close()


def test_zenoh_channel_wake_is_local_and_an_empty_frame_is_malformed():
    import logging

    from kinopush.launcher import free_port
    from kinopush.node import Inbox
    from kinopush.transport import ZenohTransport

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohTransport(mode="router", listen=[ep])
    a = ZenohTransport(connect=[ep], mode="peer", listen=["tcp/127.0.0.1:0"])
    try:
        ch = router.channel("kinopush/t/mapper/joint_cmd", capacity=16)
        ib = Inbox(type_name="JointCommand", key=ch.key, log=logging.getLogger("t"), channel=ch)
        stop = threading.Event()
        threading.Thread(target=lambda: (_blocked(ib), stop.set(), ch.wake())).start()
        assert ib.wait_tick(1, 60.0, stop=stop) is None and ib.dropped == 0  # woken, nothing received
        good = T["JointCommand"].make(tick=1, tau=np.ones(16)).encode()
        got = None
        while got is None:  # until the subscription has reached the other session
            a.publish(ch.key, b"")
            a.publish(ch.key, good)
            got = ib.wait_tick(1, 0.5)
        assert got.tick == 1 and ib.dropped >= 1  # the remote empty frame: dropped and counted
    finally:
        a.close()
        router.close()


@pytest.mark.parametrize("k,dec,lat,gs,j", [
    # (k, D, L, Gauss-Seidel (command, wrench), Jacobi (command, wrench))
    (0, 40, 0, (0, 0), (0, None)), (1, 40, 0, (1, 0), (0, 0)),
    (40, 40, 0, (40, 40), (39, 0)), (41, 40, 0, (41, 40), (40, 40)),
    # a wrench latency of L ticks: wrench j answers states from j + L (Jacobi: j + L + 1) on
    (9, 40, 10, (9, None), (8, None)), (10, 40, 10, (10, 0), (9, None)), (11, 40, 10, (11, 0), (10, 0)),
    (49, 40, 10, (49, 0), (48, 0)), (50, 40, 10, (50, 40), (49, 0)), (51, 40, 10, (51, 40), (50, 40)),
    # longer than the controller's period: the mapper answers with an older update's wrench
    (84, 40, 45, (84, 0), (83, 0)), (85, 40, 45, (85, 40), (84, 0))])
def test_coupling_schedules(k, dec, lat, gs, j):
    from kinopush.coupling import command_tick, wrench_tick

    assert (command_tick(k, "gauss-seidel"), wrench_tick(k, dec, "gauss-seidel", latency=lat)) == gs
    assert (command_tick(k, "jacobi"), wrench_tick(k, dec, "jacobi", latency=lat)) == j


@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("lat", [0, 1, 10, 39, 40, 45])
def test_the_first_wrench_tick_is_the_first_state_answered_with_the_first_wrench(coupling, lat):
    from kinopush.coupling import first_wrench_tick, wrench_tick

    first = first_wrench_tick(coupling, latency=lat)
    assert [wrench_tick(k, 40, coupling, latency=lat) for k in range(first + 1)] == [None] * first + [0]


def test_lockstep_placement_pins_only_a_one_service_process_and_restores():
    from kinopush.sched import lockstep_placement

    before = os.sched_getaffinity(0)
    assert lockstep_placement("plant", "gauss-seidel")[0] == "default"  # this process hosts many
    assert os.sched_getaffinity(0) == before
    # a process that runs one service (as `kinopush service` does): in a child, so that the test
    # process is never pinned
    import json
    import subprocess
    import sys

    code = ("import json, os\nfrom kinopush import sched\nsched.one_service_process()\nout = {}\n"
            "for svc, c in (('plant', 'gauss-seidel'), ('mapper', 'gauss-seidel'), ('mapper', 'jacobi'), "
            "('supervisor', 'jacobi')):\n"
            "    what, restore = sched.lockstep_placement(svc, c)\n"
            "    out[svc + '/' + c] = [what, sorted(os.sched_getaffinity(0))]\n"
            "    restore()\n"
            "    out[svc + '/' + c].append(sorted(os.sched_getaffinity(0)))\n"
            "print(json.dumps(out))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out = json.loads(r.stdout)
    cpus = sorted(before)
    for k, (what, during, after) in out.items():
        assert after == cpus, k  # restored
        svc, coupling = k.split("/")
        if len(cpus) < 2 or svc == "supervisor":
            assert what == "default" and during == cpus, k
        else:
            slot = {"plant": 0, "mapper": 0 if coupling == "gauss-seidel" else 1}[svc]
            assert what == f"CPU {cpus[slot]}" and during == [cpus[slot]], k


def test_the_controller_shares_the_mapper_priority_where_neither_needs_to_preempt_the_other():
    """The controller's SCHED_FIFO priority equals the mapper's where the kernel places them on
    two or more CPUs (a waking mapper then takes the other CPU instead of preempting the MPC
    update) and in lockstep without a controller latency (the update is on the tick's path); it
    is below where the mapper is pinned with it or on one CPU and must answer ticks during the
    update (real time; lockstep with a latency). Checked on the policy and, in a child process
    that runs one service (SCHED_FIFO needs CAP_SYS_NICE), on what each service gets, that
    lockstep pins as before, and that everything is restored."""
    import json
    import subprocess
    import sys

    from kinopush.sched import LOCKSTEP_CPU, rt_priority

    assert rt_priority("plant", with_mapper=True) > rt_priority("mapper", with_mapper=True) \
        == rt_priority("controller", with_mapper=True)
    assert rt_priority("plant", with_mapper=False) > rt_priority("mapper", with_mapper=False) \
        > rt_priority("controller", with_mapper=False)
    assert rt_priority("planner", with_mapper=True) is None
    cpus = sorted(os.sched_getaffinity(0))
    code = ("import json, os\nfrom kinopush import sched\nsched.one_service_process()\nout = []\n"
            f"for cs in ({cpus!r}, {cpus[:1]!r}):\n"
            "    os.sched_setaffinity(0, set(cs))\n"
            "    for svc, lat, c in (('controller', None, 'jacobi'), ('controller', None, 'gauss-seidel'),\n"
            "                        ('controller', 0, 'jacobi'), ('controller', 10, 'jacobi'),\n"
            "                        ('controller', 10, 'gauss-seidel'), ('mapper', 0, 'jacobi'),\n"
            "                        ('plant', 10, 'gauss-seidel'), ('planner', 0, 'jacobi')):\n"
            "        if lat is None:\n"
            "            what, restore = sched.realtime_scheduling(svc, c)\n"
            "        else:\n"
            "            what, restore = sched.lockstep_scheduling(svc, c, latency_ticks=lat)\n"
            "        during = [os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, sorted(os.sched_getaffinity(0))]\n"
            "        restore()\n"
            "        after = [os.sched_getscheduler(0), sorted(os.sched_getaffinity(0))]\n"
            "        out.append([cs, svc, lat, c, what, during, after])\n"
            "print(json.dumps(out))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    for cs, svc, lat, c, what, (policy, prio, during), after in json.loads(r.stdout):
        case = (cs, svc, lat, c, what)
        assert after == [os.SCHED_OTHER, cs], case  # restored
        two = len(cs) >= 2
        if svc == "planner":
            assert policy == os.SCHED_OTHER and during == ([cs[1]] if two else cs), case
            continue
        if policy != os.SCHED_FIFO:
            pytest.skip(f"SCHED_FIFO not permitted here ({what})")
        if lat is None:  # real time: Gauss-Seidel pinned, Jacobi placed by the kernel
            pinned = two and c == "gauss-seidel"
            assert during == ([cs[1]] if pinned else cs), case
            assert what == f"SCHED_FIFO {prio}" + (f", CPU {cs[1]}" if pinned else ""), case
            with_mapper = two and not pinned
        else:  # lockstep: pinned on two or more CPUs
            assert during == ([cs[LOCKSTEP_CPU[c][svc]]] if two else cs), case
            assert what == (f"CPU {during[0]}" if two else "not pinned") + f", SCHED_FIFO {prio}", case
            with_mapper = lat == 0
        assert prio == rt_priority(svc, with_mapper=with_mapper), case


def test_the_lockstep_supervisor_runs_below_the_services_and_its_children_start_default():
    """The process that supervises a lockstep run asks for SCHED_FIFO below every service (so its
    recorder keeps up with them), the service processes it starts get the default policy (they
    ask for their own), and the restore puts the default back. In a child (CAP_SYS_NICE)."""
    import json
    import subprocess
    import sys

    from kinopush.sched import RT_PRIORITY, SUPERVISOR_PRIORITY

    assert SUPERVISOR_PRIORITY < min(RT_PRIORITY.values())
    code = ("import json, os, subprocess, sys\nfrom kinopush import sched\n"
            "what, restore = sched.supervisor_lockstep_scheduling()\n"
            "during = [os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(0).sched_priority]\n"
            "child = int(subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'],\n"
            "                           capture_output=True, text=True, check=True).stdout)\n"
            "restore()\n"
            "print(json.dumps([what, during, child, os.sched_getscheduler(0)]))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    what, during, child, after = json.loads(r.stdout)
    assert after == os.SCHED_OTHER and child == os.SCHED_OTHER, (what, child, after)
    if what == "default":
        pytest.skip("SCHED_FIFO not permitted here")
    assert what == f"SCHED_FIFO {SUPERVISOR_PRIORITY}" and during == [os.SCHED_FIFO, SUPERVISOR_PRIORITY]


def _fds_on(path) -> int:
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            n += os.readlink(f"/proc/self/fd/{fd}") == str(path)
        except OSError:
            pass
    return n


def test_cpu_latency_request_writes_the_value_holds_the_file_and_releases(tmp_path):
    """The PM QoS request is an int32 written to the device, held while the file is open
    (a regular file stands in for /dev/cpu_dma_latency); an unusable device changes nothing and
    says why; a value out of range is refused."""
    import struct

    from kinopush.sched import cpu_latency_held, cpu_latency_request

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    what, release = cpu_latency_request(7, device=str(dev))
    assert what == "CPU wake-up latency <= 7 us"
    assert dev.read_bytes() == struct.pack("=i", 7) and _fds_on(dev) == 1
    release()
    release()  # idempotent
    assert _fds_on(dev) == 0
    what, release = cpu_latency_request(0, device=str(tmp_path / "missing"))
    assert what.startswith("CPU wake-up latency default") and "missing" in what
    release()
    for bad in (-1, 2_000_000_001):
        with pytest.raises(ValueError, match="0..2000000000"):
            cpu_latency_request(bad, device=str(dev))
    with cpu_latency_held(None) as lat:
        assert lat is None


def test_real_time_asks_for_polling_idle_cpus_on_bare_metal_only(tmp_path):
    """A real-time service asks for a wake-up latency of 0 us where the CPU flags do not name a
    hypervisor (or cannot be read), and for nothing on a virtual machine, saying why."""
    from kinopush.sched import RT_CPU_LATENCY_US, on_virtual_machine, rt_cpu_latency

    flags = "flags\t\t: fpu vme de pse tsc msr pae mce cx8 apic sep mtrr sse sse2 avx2"
    metal, vm = tmp_path / "metal", tmp_path / "vm"
    metal.write_text(f"processor\t: 0\n{flags}\n\nprocessor\t: 1\n{flags}\n")
    vm.write_text(f"processor\t: 0\n{flags} hypervisor lahf_lm\n")
    assert not on_virtual_machine(cpuinfo=str(metal)) and on_virtual_machine(cpuinfo=str(vm))
    assert not on_virtual_machine(cpuinfo=str(tmp_path / "missing"))
    assert rt_cpu_latency(cpuinfo=str(metal)) == (RT_CPU_LATENCY_US, "") and RT_CPU_LATENCY_US == 0
    us, why = rt_cpu_latency(cpuinfo=str(vm))
    assert us is None and "virtual machine" in why
    # a flag that only contains the word is not it
    vm.write_text(f"{flags} not_a_hypervisor_flag\n")
    assert not on_virtual_machine(cpuinfo=str(vm))


@pytest.mark.parametrize("value", ["-1", "fast", "2000000001"])
def test_cpu_latency_option_out_of_range_exits_2_naming_it(tmp_path, capsys, value):
    from kinopush import SHARE_DIR
    from kinopush.cli import main

    argv = ["run", str(SHARE_DIR / "scenarios" / "stand.toml"), "--runner", "inprocess", "--out", str(tmp_path),
            "--cpu-latency-us", value]
    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert "--cpu-latency-us" in err and "0..2000000000" in err
    assert not any(tmp_path.iterdir())  # nothing started, nothing written


def test_zenoh_sessions_do_not_use_shared_memory():
    """Every session kinopush opens (services, router, tools) has Zenoh's shared-memory transport
    off: its lazily built pool blocked a publisher's first large puts for milliseconds, which a
    real-time run paid as missed deadlines at its start (RESULTS-cosim.md); the other settings
    stay as they were."""
    import json as _json

    from kinopush.transport import zenoh_config

    for mode in ("peer", "client", "router"):
        conf = zenoh_config(mode=mode, connect=["tcp/127.0.0.1:7447"] if mode != "router" else None)
        assert _json.loads(conf.get_json("transport/shared_memory/enabled")) is False, mode
        assert _json.loads(conf.get_json("scouting/multicast/enabled")) is False, mode


def test_bench_realtime_refuses_bad_arguments_naming_the_field_and_range(capsys):
    """kinopush bench realtime: a bad --runs, --host-load or --host-load-period-ms exits 2 with a
    message that names the option and its range, before any run starts."""
    from kinopush.rt_bench import main_bench_realtime

    for argv, text in ((["--runs", "0"], "argument --runs: 0: allowed in [1, 1000]"),
                       (["--host-load", "0.95"], "argument --host-load: 0.95: allowed in [0.0, 0.9]"),
                       (["--host-load", "lots"], "argument --host-load: 'lots' is not a number"),
                       (["--host-load-period-ms", "0.1"], "argument --host-load-period-ms: 0.1: allowed in [0.5, 1000.0]"),
                       (["--duration", "0"], "argument --duration: 0.0: allowed in (0.0, 3600.0]")):
        with pytest.raises(SystemExit) as exc:
            main_bench_realtime(argv)
        assert exc.value.code == 2 and text in capsys.readouterr().err, argv


def test_host_steal_is_read_from_the_cpu_line_of_proc_stat(tmp_path):
    """The steal the real-time benches print beside each run: the 8th value of /proc/stat's
    aggregate cpu line, in clock ticks, as seconds; None for a file without it."""
    import os

    from kinopush.rt_bench import host_steal_s, steal_text

    f = tmp_path / "stat"
    hz = os.sysconf("SC_CLK_TCK")
    f.write_text(f"cpu  10 0 5 900 1 0 2 {3 * hz} 0 0\ncpu0 5 0 2 450 0 0 1 {hz} 0 0\n")
    assert host_steal_s(str(f)) == 3.0
    for bad in ("cpu0 1 2 3 4 5 6 7 8\n", "cpu 1 2 3\n", "cpu 1 2 3 4 5 6 7 x\n", ""):
        f.write_text(bad)
        assert host_steal_s(str(f)) is None, bad
    assert host_steal_s(str(tmp_path / "missing")) is None
    assert steal_text(1.0, 3.5) == "host steal 2.50 s" and steal_text(None, 3.5) == "host steal unknown"
    here = host_steal_s()
    if here is not None:  # this machine's own: a count since boot, which never goes down
        assert 0.0 <= here <= host_steal_s()


def test_host_load_runs_one_fifo_process_per_cpu_above_the_services_and_stops():
    """The emulated host load: one process per CPU this process may use, pinned to it, at
    SCHED_FIFO above every service; all gone when the block ends. Where SCHED_FIFO is not
    permitted it refuses with the reason (a load at the default policy would load nothing).
    Bad parameters are refused; no duty starts nothing."""
    from kinopush.rt_bench import HOST_LOAD_PRIORITY, HostLoad, HostLoadError
    from kinopush.sched import RT_PRIORITY

    assert HOST_LOAD_PRIORITY > max(RT_PRIORITY.values())
    for bad in ({"duty": -0.1, "period_s": 0.004}, {"duty": 0.95, "period_s": 0.004},
                {"duty": 0.1, "period_s": 1e-5}):
        with pytest.raises(ValueError, match="host load (duty|period) must be in"):
            HostLoad(**bad)
    with HostLoad(duty=0.0, period_s=0.004) as h:
        assert h.procs == []
    cpus = sorted(os.sched_getaffinity(0))
    try:
        with HostLoad(duty=0.05, period_s=0.01) as h:
            procs = list(h.procs)
            seen = [(sorted(os.sched_getaffinity(p.pid)), os.sched_getscheduler(p.pid),
                     os.sched_getparam(p.pid).sched_priority) for p in procs]
    except HostLoadError as exc:
        assert "SCHED_FIFO" in exc.why
        return
    assert seen == [([c], os.SCHED_FIFO, HOST_LOAD_PRIORITY) for c in cpus]
    assert all(p.poll() is not None for p in procs)
