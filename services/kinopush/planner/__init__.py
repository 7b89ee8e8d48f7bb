"""Kinodynamics-based pushing-pose optimization (kinopush.planner).

Main entry points (see pose.py for the sign convention):
``PoseTask``, ``PoseSolution``, ``PosePlanner``, ``PlanInfeasible``, ``TaskError`` (pose.py),
``verify_solution`` (verify.py), ``render_pose`` (render.py), ``main_plan``/``main_bench`` (cli.py).
"""
import os as _os

# MuJoCo picks its OpenGL backend when it is first imported: default to headless EGL.
_os.environ.setdefault("MUJOCO_GL", "egl")

_EXPORTS = {
    "PoseTask": "pose", "PoseSolution": "pose", "PosePlanner": "pose", "PlannerOptions": "pose",
    "PlanInfeasible": "pose", "TaskError": "pose", "solve_naive": "pose",
    "verify_solution": "verify", "VerificationReport": "verify", "render_pose": "render",
    "main_plan": "cli", "main_bench": "cli",
}


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(name)


__all__ = list(_EXPORTS)
