"""A recorded run as arrays: what the plots, the video and the replayed view read.

Reads a run directory (``run.mcap`` + ``scenario.toml`` + ``summary.json``) through
:func:`kinopush.recording.read_recording`; messages of a key are ordered and de-duplicated by
tick (a multi-process run records a state re-sent at start-up twice).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinopush.scenario import Scenario


class RunDataError(ValueError):
    """A run directory that cannot be read (missing file, no states)."""


@dataclass
class RunData:
    """One recorded run. Arrays have one row per message; times in s (sim time)."""

    run_dir: Path
    scenario: Scenario
    summary: dict
    task: object | None
    plan: object | None
    states: list
    diags: list
    wrenches: list
    previews: list
    traj: dict = field(default_factory=dict)   # kinopush.summary.trajectory_arrays of the states

    @property
    def name(self) -> str:
        return self.scenario.run.name

    @property
    def label(self) -> str:
        """A legend label: run name and approach (the 4-approach comparison)."""
        c = self.scenario.command
        return f"{self.name} ({c.approach})" if c.mode == "push" else self.name

    @property
    def dt(self) -> float:
        return self.scenario.plant.dt

    def times(self, msgs) -> np.ndarray:
        return np.array([m.tick for m in msgs], float) * self.dt

    def stack(self, msgs, name: str) -> np.ndarray:
        return np.array([np.asarray(getattr(m, name), float) for m in msgs])


def _by_tick(msgs) -> list:
    return sorted({m.tick: m for m in msgs}.values(), key=lambda m: m.tick)


def load_run(run_dir: Path) -> RunData:
    """Read a run directory into a :class:`RunData` (raises :class:`RunDataError`)."""
    from kinopush.protocol import load_manifest
    from kinopush.recording import read_recording
    from kinopush.scenario import load_scenario
    from kinopush.summary import trajectory_arrays

    d = Path(run_dir)
    for f in ("run.mcap", "scenario.toml"):
        if not (d / f).is_file():
            raise RunDataError(f"{d}: no {f} (not a run directory)")
    sc = load_scenario(d / "scenario.toml")
    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
    man = load_manifest()
    by_type: dict[str, list] = {}
    for key, msgs in read_recording(d / "run.mcap").items():
        t = man.type_for_expr(key)
        if t is not None:
            by_type.setdefault(t, []).extend(msgs)
    states = _by_tick(by_type.get("PlantState", []))
    if not states:
        raise RunDataError(f"{d}: the recording holds no PlantState")
    diags = _by_tick(by_type.get("PlantDiag", []))
    wrenches = _by_tick(by_type.get("MpcWrench", []))
    previews = _by_tick(by_type.get("ControllerPreview", []))
    task = (by_type.get("Task") or [None])[-1]
    plan = (by_type.get("PosePlan") or [None])[-1]
    return RunData(run_dir=d, scenario=sc, summary=summary, task=task, plan=plan, states=states,
                   diags=diags, wrenches=wrenches, previews=previews,
                   traj=trajectory_arrays(states, diags))
