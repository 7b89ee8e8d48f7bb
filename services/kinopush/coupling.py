"""Co-simulation coupling schemes: which message each service uses at each tick.

The scheme (scenario ``run.coupling``, protocol/README.md "Coupling") fixes the data flow, so
that the in-process runner and the services over Zenoh compute the same thing in the same
order and a lockstep run is reproducible to the bit in both schemes.

* ``gauss-seidel``: the mapper answers state k before the plant steps k. Exact and sequential.
* ``jacobi``: every service uses what the others published at the previous tick: the plant
  steps k with the command computed from state k - 1 (tick 0 with the one from state 0: none
  is older), and the mapper answers state k with what the controller had published before
  state k. The plant and the mapper compute in parallel; the command is one tick (1 ms) late,
  as on the robot's bus.

In both, the controller's answer to state j (j a multiple of the decimation D) is ready L ticks
later (the wrench latency, scenario ``controller.latency``: the MPC's modelled compute time), so
the mapper answers state k with the newest wrench j such that j + L <= k (Gauss-Seidel) or
j + L <= k - 1 (Jacobi), and with gravity compensation alone while there is none. With L > 0
the controller computes while the plant and the mapper go on, as a robot's MPC does.
"""
from __future__ import annotations

GAUSS_SEIDEL = "gauss-seidel"
JACOBI = "jacobi"


def command_tick(k: int, coupling: str) -> int:
    """Tick of the JointCommand (= the state it was computed from) the plant applies at step k."""
    return k - 1 if coupling == JACOBI and k > 0 else k


def wrench_tick(k: int, decimation: int, coupling: str, *, latency: int) -> int | None:
    """Tick of the MpcWrench the mapper uses for state k (None: no wrench yet). ``latency``: L,
    plant ticks from a wrench's state to the first state it answers (Gauss-Seidel)."""
    j = k - latency - (1 if coupling == JACOBI else 0)
    return None if j < 0 else j - j % decimation


def first_wrench_tick(coupling: str, *, latency: int) -> int:
    """The first state the mapper answers with the controller's first wrench (MpcWrench(0)): its
    answer waits for the controller's start-up (the MPC's set-up and its first plan)."""
    return latency + (1 if coupling == JACOBI else 0)
