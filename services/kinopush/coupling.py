"""Co-simulation coupling schemes: which message each service uses at each tick.

The scheme (scenario ``run.coupling``, protocol/README.md "Coupling") fixes the data flow, so
that the in-process runner and the services over Zenoh compute the same thing in the same
order and a lockstep run is reproducible to the bit in both schemes.

* ``gauss-seidel``: the mapper answers state k (with the wrench computed at tick k - k % D)
  before the plant steps k. Exact and sequential.
* ``jacobi``: every service uses what the others published at the previous tick: the plant
  steps k with the command computed from state k - 1 (tick 0 with the one from state 0: none
  is older), and the mapper answers state k with the newest wrench computed from a state
  before k (none at tick 0: gravity compensation only). The plant and the mapper compute in
  parallel; the command is one tick (1 ms) late, as on the robot's bus.
"""
from __future__ import annotations

GAUSS_SEIDEL = "gauss-seidel"
JACOBI = "jacobi"


def command_tick(k: int, coupling: str) -> int:
    """Tick of the JointCommand (= the state it was computed from) the plant applies at step k."""
    return k - 1 if coupling == JACOBI and k > 0 else k


def wrench_tick(k: int, decimation: int, coupling: str) -> int | None:
    """Tick of the MpcWrench the mapper uses for state k (None: no wrench yet)."""
    if coupling == JACOBI:
        return None if k == 0 else (k - 1) - (k - 1) % decimation
    return k - k % decimation
