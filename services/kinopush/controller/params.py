"""Typed parameters of the controller core (one set for every task: walking, pushing, turning).

:class:`ControllerParams` is all a :class:`~kinopush.controller.core.ControllerCore` takes; the
task (box, command) and the pose plan come over the wire. ``from_mapping`` rejects unknown keys.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


class ParamsError(ValueError):
    """A bad controller parameter: ``field``, the value and the allowed range."""

    def __init__(self, field: str, value, allowed: str):
        super().__init__(f"controller parameter {field!r} = {value!r}: allowed {allowed}")
        self.field, self.value, self.allowed = field, value, allowed


@dataclass(frozen=True)
class ControllerParams:
    #: controller update rate (Hz) and the plant tick (s): the update period is a whole number of ticks
    rate_hz: float = 25.0
    plant_dt: float = 0.001
    #: MPC horizon (stages) and stage length (s, the paper's 0.04 independent of the update rate)
    horizon: int = 10
    mpc_dt: float = 0.04
    #: s, from a state to the first tick the mapper uses the wrench computed from it (RunSpec
    #: wrench_latency ticks): each update plans for that time (the state predicted to it, the
    #: CoM under the wrench in flight), and the gait's contact switches fall on it (delay
    #: compensation)
    latency: float = 0.0
    # --- pushing state machine (kinopush.controller.push)
    v_approach: float = 0.15      # m/s, CoM reference speed walking up to the pose location
    v_reapproach: float = 0.4     # m/s, the same walking back to a box that got away
    v_approach_lat: float = 0.4   # m/s, bound of either across the robot's heading (sideways steps)
    a_approach: float = 0.4       # m/s^2, the approach reference slows down to stop at its target
    v_contact: float = 0.15       # m/s, the CoM slower than this to put the hands on
    pre_gap: float = 0.04         # m, hands this far behind the face while approaching
    preload: float = 0.01         # m, hand PD target inside the face while in contact
    t_contact: float = 0.4        # s, hands move onto the face
    t_lean: float = 0.4           # s, then the feet blend to the pose's offsets
    t_lean_wait: float = 1.0      # s, max wait for both hands after t_contact before leaning anyway
    t_lost: float = 0.12          # s, both hands off the face this long while pushing: let go
    t_recover: float = 0.2        # s, after letting go: regain balance in place
    v_slip: float = 0.3           # m/s, box faster than commanded along the push by more: let go
    v_slip_lat: float = 0.25      # m/s, box sliding across the push faster than this: let go
    box_lead: float = 0.05        # m, max lead of the box reference over the measured box
    a_push: float = 0.5           # m/s^2, the box reference's speed ramps up at this from the push's start
    #: pushing, the CoM reference is the pose's offset from this blend of the measured box (1)
    #: and the box reference (0)
    com_follows_box: float = 1.0
    com_lead: float = 0.05        # m, max lead of the CoM reference over the measured CoM
    #: m, least gap the footholds keep between the toe tip and the box face before the push
    foot_clearance: float = 0.03
    #: the MPC's hand friction cone: mu_hand times this. The hands hold little sustained
    #: tangential force: walking, the trunk bobs and a force-controlled hand slides up and down the
    #: face, its friction alternating in sign (measured: -8 N commanded, -1.5 N delivered on
    #: average; the pose planner's hand cone is scaled for the same reason, PlannerOptions)
    hand_cone_scale: float = 0.2
    #: MPC weight of the CoM's horizontal position error (the paper's 500). With 500 the MPC
    #: trades centimetres of CoM position for trunk pitch: in crouched poses the CoM stood 4 cm
    #: ahead of its reference, where the footholds (kept behind the face) could not stop it
    q_com_xy: float = 3000.0
    #: MPC weight of the CoM's height error (the paper's 500)
    q_com_z: float = 3000.0
    # --- footholds (Raibert + CoM position feedback)
    k_pos_foot: float = 4.0       # 1/s, along the heading
    k_pos_foot_lat: float = 12.0  # 1/s, across it
    v_pos_max: float = 0.4        # m/s, bound of the feedback velocity
    # --- gait initiation (lateral CoM sway before the first step)
    t_weight_shift: float = 0.4   # s
    # --- offset-free MPC: disturbance observer (kinopush.controller.observer)
    observer_gain: float = 0.05   # per update, [0, 1]; 0 = off
    observer_acc_max: float = 3.0     # m/s^2, bound of each linear acceleration estimate
    observer_ang_max: float = 20.0    # rad/s^2, bound of each angular acceleration estimate

    def __post_init__(self):
        checks = [
            ("rate_hz", 0 < self.rate_hz <= 1.0 / self.plant_dt, f"in (0, 1/plant_dt = {1 / self.plant_dt:g}]"),
            ("plant_dt", 0 < self.plant_dt <= 0.01, "in (0, 0.01] s"),
            ("horizon", isinstance(self.horizon, int) and 2 <= self.horizon <= 50, "an integer in [2, 50]"),
            ("mpc_dt", 0 < self.mpc_dt <= 0.2, "in (0, 0.2] s"),
            ("latency", 0 <= self.latency <= 0.2, "in [0, 0.2] s"),
            ("observer_gain", 0 <= self.observer_gain <= 1, "in [0, 1]"),
            ("q_com_xy", 0 < self.q_com_xy <= 1e5, "in (0, 1e5]"),
            ("q_com_z", 0 < self.q_com_z <= 1e5, "in (0, 1e5]"),
            ("a_push", 0 < self.a_push <= 10, "in (0, 10] m/s^2"),
        ]
        for name, ok, allowed in checks:
            if not ok:
                raise ParamsError(name, getattr(self, name), allowed)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ParamsError(f.name, v, "a finite number")
        dec = 1.0 / (self.rate_hz * self.plant_dt)
        if abs(dec - round(dec)) > 1e-6:
            raise ParamsError("rate_hz", self.rate_hz, "a divisor of the plant rate 1/plant_dt")

    @property
    def decimation(self) -> int:
        """Plant ticks per controller update."""
        return int(round(1.0 / (self.rate_hz * self.plant_dt)))

    @property
    def ctrl_dt(self) -> float:
        return self.decimation * self.plant_dt

    @classmethod
    def from_mapping(cls, data: dict) -> "ControllerParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ParamsError(unknown[0], data[unknown[0]], f"one of the known keys {sorted(names)}")
        return cls(**data)

    @classmethod
    def from_scenario(cls, sc) -> "ControllerParams":
        """The scenario's [controller] section and plant tick (what ``kinopush run`` uses)."""
        return cls(rate_hz=float(sc.controller.rate_hz), horizon=int(sc.controller.horizon),
                   plant_dt=float(sc.plant.dt), latency=sc.wrench_latency * float(sc.plant.dt))
