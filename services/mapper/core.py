"""Mapper service core (foundation skeleton): joint PD to ``home`` + gravity compensation.

Inputs: PlantState, MpcWrench. Output: JointCommand every plant tick.
Gravity compensation: the stance feet carry the MPC's foot forces, mapped to leg torques by
``tau = -J_foot^T F`` (Pinocchio contact Jacobians); the arms get their own gravity torques.
"""
from __future__ import annotations

import mujoco
import numpy as np

from kinopush.models import HECTOR_XML, JOINT_NAMES, TAU_MAX
from kinopush.protocol import message_types
from kinopush.robot import JOINT_V_SLICE, PinRobot, mj_to_pin_q, mj_to_pin_v
from kinopush.scenario import Scenario

_T = message_types()


def home_joint_angles() -> np.ndarray:
    m = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    return np.array(m.key("home").qpos[7:7 + len(JOINT_NAMES)])


class MapperCore:
    inputs = {"state": "PlantState", "wrench": "MpcWrench"}
    outputs = {"joint_cmd": "JointCommand"}

    def __init__(self, *, scenario: Scenario, kp: float = 120.0, kd: float = 3.0):
        self.sc = scenario
        self.robot = PinRobot.load()
        self.q_home = home_joint_angles()
        self.kp = np.full(len(JOINT_NAMES), kp)
        self.kd = np.full(len(JOINT_NAMES), kd)
        self.arm = np.array([("shoulder" in n or "elbow" in n) for n in JOINT_NAMES])

    def step(self, *, state, wrench, plan=None):
        qpos = np.concatenate([state.p_WB, state.quat_WB_wxyz, state.q])
        qvel = np.concatenate([state.v_WB_W, state.omega_WB_B, state.qd])
        q_pin = mj_to_pin_q(qpos)
        self.robot.update(q_pin=q_pin, v_pin=mj_to_pin_v(qpos, qvel))
        tau = self.kp * (self.q_home - state.q) - self.kd * state.qd
        g = self.robot.gravity_torques()[JOINT_V_SLICE]
        tau[self.arm] += g[self.arm]
        for i, side in enumerate(("left", "right")):
            if wrench.stance[i] > 0.5:
                J = self.robot.site_jacobian_W(f"{side}_foot")[:, JOINT_V_SLICE]
                tau -= J.T @ wrench.F_foot_W[3 * i:3 * i + 3]
        return _T["JointCommand"].make(tick=state.tick, tau=np.clip(tau, -TAU_MAX, TAU_MAX))
