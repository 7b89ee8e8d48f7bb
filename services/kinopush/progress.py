"""The live line of ``kinopush run``: sim time / duration, real-time factor, box dx, trunk height,
deadline misses.

In a terminal it is a progress bar (tqdm) redrawn a few times a second; otherwise (a log file, a
pipe, CI) one plain line every ``period`` seconds of wall time, and one at the end.
"""
from __future__ import annotations

import sys
import time


class RunProgress:
    def __init__(self, *, name: str, duration_s: float, stream=None, period_s: float = 5.0,
                 tty: bool | None = None):
        self.name, self.duration = name, float(duration_s)
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.period = period_s
        self._box0 = None
        self._t_wall0 = None
        self._last_print = None
        self._last = None
        self._bar = None
        self._printed = None
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=self.duration, desc=name, unit="s", file=self.stream, leave=True,
                             bar_format="{desc} |{bar}| {n:.1f}/{total:.1f} s sim{postfix}",
                             dynamic_ncols=True, mininterval=0.25)

    def line(self, state, *, misses=None) -> str:
        rtf = self._rtf(float(state.t))
        dx = round(float(state.p_WO[0]) - self._box0, 3) + 0.0 if self._box0 is not None else 0.0  # no "-0.000"
        return (f"RTF {'-' if rtf is None else f'{rtf:.2f}x'}  box dx {dx:+.3f} m  trunk z {float(state.p_WB[2]):.3f} m  "
                f"misses {'-' if misses is None else misses}")

    def _rtf(self, t: float) -> float | None:
        """Sim time over wall time since the start; None in the first 0.2 s (the first states
        come within microseconds of the start: their ratio means nothing)."""
        wall = time.perf_counter() - self._t_wall0
        return t / wall if wall >= 0.2 else None

    def start(self) -> None:
        """The run's clock starts (sim time 0): the real-time factor counts from here."""
        self._t_wall0 = time.perf_counter()

    def update(self, state, *, misses=None) -> None:
        """Show the run at PlantState ``state`` (``misses``: deadline misses so far, None in lockstep)."""
        now = time.perf_counter()
        if self._t_wall0 is None:
            self._t_wall0 = now - 1e-9
        if self._box0 is None:
            self._box0 = float(state.p_WO[0])
        self._last = (state, misses)
        if self._bar is not None:
            self._bar.n = min(float(state.t), self.duration)
            self._bar.set_postfix_str(self.line(state, misses=misses), refresh=False)
            self._bar.refresh()
            return
        if self._last_print is None or now - self._last_print >= self.period:
            self._print(state, misses)
            self._last_print = now

    def _print(self, state, misses) -> None:
        if self._printed is state:
            return
        self._printed = state
        print(f"{self.name}: t {float(state.t):.1f}/{self.duration:.1f} s  {self.line(state, misses=misses)}",
              file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self._last is not None:
            self._print(*self._last)
