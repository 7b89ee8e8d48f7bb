"""argparse types shared by the command-line tools: a bad value exits 2 with the allowed range."""
from __future__ import annotations

import argparse
import math


def ranged(kind, lo, hi, *, lo_open: bool = False):
    """argparse type: a ``kind`` (int or float) in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    def f(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not (math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi):
            raise argparse.ArgumentTypeError(f"{v}: allowed in {'(' if lo_open else '['}{lo}, {hi}]")
        return v
    return f
