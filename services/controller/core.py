"""Controller service core (foundation skeleton): standing contact wrench.

Inputs: PlantState, PosePlan, Task. Output: MpcWrench at the controller rate.
The loco-manipulation MPC replaces this skeleton (issue 4); the interface stays.
"""
from __future__ import annotations

import numpy as np

from kinopush.protocol import message_types
from kinopush.scenario import Scenario

_T = message_types()
GRAVITY = 9.81


class ControllerCore:
    inputs = {"state": "PlantState", "plan": "PosePlan", "task": "Task"}
    outputs = {"wrench": "MpcWrench"}

    def __init__(self, *, scenario: Scenario, robot_mass_kg: float = 16.721):
        self.sc = scenario
        self.m = robot_mass_kg

    def step(self, *, state, plan, task):
        """Both feet in stance, each carrying half the weight (standing)."""
        fz = 0.5 * self.m * GRAVITY
        return _T["MpcWrench"].make(tick=state.tick, F_foot_W=[0, 0, fz, 0, 0, fz], stance=[1, 1],
                                    qp_status=0)
