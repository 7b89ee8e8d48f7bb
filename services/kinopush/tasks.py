"""Scenario -> Task message (what the supervisor publishes on supervisor/task)."""
from __future__ import annotations

import json

import numpy as np

from kinopush.protocol import message_types
from kinopush.scenario import Scenario


def task_from_scenario(sc: Scenario):
    T = message_types()["Task"]
    l, w, h = sc.box.size
    return T.make(box_size_m=[l, w, h], box_mass_kg=sc.box.mass, mu_ground=sc.box.mu_ground,
                  mu_hand=sc.box.mu_hand, mu_foot=sc.robot.mu_foot,
                  p_box0_W=[sc.box.position[0], sc.box.position[1], h / 2], yaw_box0=sc.box.yaw,
                  mode=T.enum_value("mode", sc.command.mode),
                  approach=T.enum_value("approach", sc.command.approach),
                  v_cmd_B=np.array(sc.command.velocity), t_start=sc.command.start_time,
                  waypoints=json.dumps([list(w) for w in sc.command.yaw_waypoints]),
                  path_waypoints=json.dumps([list(w) for w in sc.command.path_waypoints]),
                  box_present=int(sc.box.enabled))


def mode_name(task) -> str:
    return message_types()["Task"].enum_name("mode", int(task.mode))


def approach_name(task) -> str:
    return message_types()["Task"].enum_name("approach", int(task.approach))


def uses_pose_plan(task) -> bool:
    """Whether the controller tracks the planner's pushing pose for this task (a push of a box
    with a "+pose" approach); otherwise an infeasible plan does not matter."""
    return float(task.box_mass_kg) > 0 and mode_name(task) == "push" and \
        approach_name(task).endswith("+pose")
