"""The verdict of a run: ``ok`` and the reasons it is not, each with its exit code.

summary.json carries ``"ok": bool`` and ``"reasons": [{"code", "message", "exit_code"}]``;
``kinopush run`` exits with the code of the first reason (:data:`EXIT_CODES` is also the
README's table). Add a check by appending to the reasons :func:`judge` returns, or pass
``extra`` reasons (a service's own verdict).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

#: exit codes of the ``kinopush`` commands, in the order a run's reasons are ranked: the exit
#: code of a run is that of its first reason in this order (the root cause first)
EXIT_OK = 0
EXIT_CODES = {
    "interrupted": 130,      # SIGINT (130) or SIGTERM (143): 128 + the signal number
    "network": 7,            # port in use, router unreachable (the message names the endpoint)
    "unwritable": 8,         # the run directory cannot be written (read-only, no space, ...)
    "did_not_join": 6,       # services did not join the run (the message names each side's run id)
    "service_failed": 1,     # a service stopped the run, exited or lost liveliness (named)
    "infeasible_plan": 3,    # the task needs the pushing pose and the planner found none
    "deadline_misses": 5,    # real time: more than REALTIME_MISS_LIMIT of the ticks missed (a
                             # robot that fell in such a run may have fallen for that reason)
    "fell": 4,               # the robot fell (see FELL_*)
}
EXIT_INPUT = 2               # bad input: scenario, arguments, run name, existing run directory
EXIT_BROKEN_PIPE = 141       # stdout closed early (e.g. `kinopush plan --json | head`): 128 + SIGPIPE

#: the robot fell: the trunk frame origin lower than this at any tick, m (standing: 0.548 m;
#: the lowest pushing pose the planner makes: ~0.4 m)
FELL_TRUNK_HEIGHT_M = 0.3
#: ... or the trunk's |roll| or |pitch| above this at any tick, deg
FELL_TILT_DEG = 45.0
#: a real-time run is not a real-time result if more than this share of its ticks missed their
#: deadline
REALTIME_MISS_LIMIT = 0.01


@dataclass(frozen=True)
class Reason:
    code: str        #: a key of EXIT_CODES
    message: str     #: one line, for people
    exit_code: int

    @classmethod
    def of(cls, code: str, message: str, *, exit_code: int | None = None) -> "Reason":
        return cls(code=code, message=message,
                   exit_code=EXIT_CODES[code] if exit_code is None else exit_code)


def fell(p_WB: np.ndarray, rpy_WB: np.ndarray) -> bool:
    """Whether the robot fell: trunk positions (N x 3, m, W) and roll/pitch/yaw (N x 3, rad)."""
    if len(p_WB) == 0:
        return False
    return bool(np.min(p_WB[:, 2]) < FELL_TRUNK_HEIGHT_M
                or np.max(np.abs(rpy_WB[:, :2])) > math.radians(FELL_TILT_DEG))


def _coupling_hint(summary: dict, misses: int) -> str:
    """What to try when a Gauss-Seidel real-time run missed mostly through late commands: there
    the plant's tick waits for the mapper's answer to its own state, so a message round trip and
    the mapper's compute must fit in the tick; Jacobi gives the mapper a whole tick."""
    late = summary.get("late_commands")
    if summary.get("coupling") != "gauss-seidel" or not isinstance(late, int) or 2 * late <= misses:
        return ""
    return (f"; {late} of them were late commands: in Gauss-Seidel each tick waits for the answer to "
            "its own state, a round trip plus the mapper's compute; --coupling jacobi gives the "
            "mapper a whole tick (one tick of delay, as on the robot's bus)")


def _comm_step_hint(summary: dict) -> str:
    """What to try when a real-time run did not keep up: the next communication step this
    scenario allows (the command then holds for longer, and the services run that much less
    often). The default 1 ms is the paper's; a machine too slow for it still runs in real time."""
    from kinopush.scenario import comm_steps

    step, phys, rate = (summary.get(k) for k in ("comm_step_s", "physics_step_s", "controller_rate_hz"))
    if not all(isinstance(v, (int, float)) and v > 0 for v in (step, phys, rate)):
        return ""
    longer = [s for s in comm_steps(physics_step_s=phys, controller_rate_hz=rate) if s > step * (1 + 1e-9)]
    if not longer:
        return ""
    pd = "" if summary.get("mapper_command") == "motor_pd" else " --mapper-command motor_pd"
    return (f"; the services did not keep up with a {step * 1e3:g} ms communication step on this "
            f"machine: a longer one (e.g. --comm-step {longer[0]:g}{pd}) holds each command for "
            f"{longer[0] / phys:g} physics steps of {phys * 1e3:g} ms, with the motor PD at each")


def judge(summary: dict, *, plan=None, plan_needed: bool = False, extra=()) -> list[Reason]:
    """The reasons a run is not ok, from its summary (and the plan it got), ranked by
    :data:`EXIT_CODES`. ``plan_needed``: the task uses the pushing pose
    (:func:`kinopush.tasks.uses_pose_plan`)."""
    reasons = list(extra)
    if plan_needed and plan is not None and not plan.ok:
        reasons.append(Reason.of("infeasible_plan", f"no feasible pushing pose: {plan.message}"))
    if summary.get("fell"):
        reasons.append(Reason.of(
            "fell", f"the robot fell (trunk min height {summary.get('trunk_height_min_m', float('nan')):.3f} m, "
                    f"roll/pitch max {summary.get('trunk_roll_max_deg', 0):.1f} / "
                    f"{summary.get('trunk_pitch_max_deg', 0):.1f} deg; bounds {FELL_TRUNK_HEIGHT_M} m, "
                    f"{FELL_TILT_DEG:g} deg)"))
    misses, ticks = summary.get("deadline_misses"), summary.get("ticks")
    if summary.get("timing") == "realtime" and isinstance(misses, int) and ticks:
        if misses > REALTIME_MISS_LIMIT * ticks:
            reasons.append(Reason.of(
                "deadline_misses", f"real time not kept: {misses} of {ticks} ticks missed their "
                                   f"deadline ({100 * misses / ticks:.1f} % > {100 * REALTIME_MISS_LIMIT:g} %)"
                                   + _coupling_hint(summary, misses) + _comm_step_hint(summary)))
    order = list(EXIT_CODES)
    reasons.sort(key=lambda r: order.index(r.code) if r.code in order else len(order))
    return reasons


def apply(summary: dict, reasons) -> dict:
    """Put the verdict into ``summary`` (in place): ``ok`` and ``reasons``; returns it."""
    summary["ok"] = not reasons
    summary["reasons"] = [asdict(r) for r in reasons]
    return summary


def exit_code(summary: dict) -> int:
    """The exit code of a judged summary: that of its first reason, 0 if ok."""
    reasons = summary.get("reasons") or []
    return int(reasons[0]["exit_code"]) if reasons else EXIT_OK
