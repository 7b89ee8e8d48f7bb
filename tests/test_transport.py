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


@pytest.mark.parametrize("k,dec,gs,j", [(0, 40, (0, 0), (0, None)), (1, 40, (1, 0), (0, 0)),
                                        (40, 40, (40, 40), (39, 0)), (41, 40, (41, 40), (40, 40))])
def test_coupling_schedules(k, dec, gs, j):
    from kinopush.coupling import command_tick, wrench_tick

    assert (command_tick(k, "gauss-seidel"), wrench_tick(k, dec, "gauss-seidel")) == gs
    assert (command_tick(k, "jacobi"), wrench_tick(k, dec, "jacobi")) == j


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
