"""Planner service core: Task message in, PosePlan message out (no transport code).

The NLP is built once at construction; ``solve`` only updates the box parameters.
"""
from __future__ import annotations

import logging

import numpy as np

from kinopush.protocol import message_types

from .pose import PlanInfeasible, PosePlanner, PoseTask, TaskError
from .verify import verify_solution

log = logging.getLogger("kinopush.planner")
_T = message_types()


class PlannerCore:
    inputs = {"task": "Task", "request": "PlanRequest"}
    outputs = {"plan": "PosePlan"}

    def __init__(self):
        self.planner = PosePlanner.build()

    def solve(self, *, task, request=None):
        """Solve the pushing pose for ``task`` (the box at the Task's initial pose, or at the
        ``request``'s: a PlanRequest); an infeasible task gives ``ok=0`` + the reason."""
        seq = int(request.seq) if request is not None else 0
        p_box = tuple(request.p_box_W) if request is not None else tuple(task.p_box0_W)
        yaw_box = float(request.yaw_box) if request is not None else float(task.yaw_box0)
        where = dict(request_seq=seq, p_box_W=p_box, yaw_box=yaw_box)
        try:
            pt = PoseTask(size_m=tuple(task.box_size_m), mass_kg=float(task.box_mass_kg),
                          mu_ground=float(task.mu_ground), mu_hand=float(task.mu_hand),
                          mu_foot=float(task.mu_foot), p_box_W=p_box, yaw_rad=yaw_box)
            sol = self.planner.solve(pt)
        except (PlanInfeasible, TaskError) as exc:
            log.error("plan infeasible: %s", exc)
            return _T["PosePlan"].make(ok=0, quat_WB_wxyz=[1, 0, 0, 0], message=f"infeasible: {exc}", **where)
        report = verify_solution(task=pt, solution=sol)
        msg = sol.status if report.ok else f"{sol.status}; verification failed: " + ", ".join(
            c.name for c in report.checks if not c.passed)
        return _T["PosePlan"].make(
            ok=int(report.ok), p_WB=sol.p_base_W, quat_WB_wxyz=sol.quat_WB_wxyz, rpy_WB=sol.rpy_WB,
            p_com_W=sol.p_com_W, q=sol.q, p_hand_W=np.ravel(sol.p_hand_W),
            p_foot_W=np.ravel(sol.p_foot_W), F_hand_W=np.ravel(sol.F_hand_W),
            F_foot_W=np.ravel(sol.F_foot_W), M_foot=np.ravel(sol.M_foot),
            solve_time_s=sol.solve_time_s, iterations=sol.iterations, message=msg, **where)
