"""MPC benchmark: build + OSQP solve time over a run, and the same QPs solved by qpOASES.

``main_bench_mpc(argv) -> int``; the CLI hooks it to ``kinopush bench mpc``.
Usage: ``python -m kinopush.controller.bench [scenario.toml] [--duration S]``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main_bench_mpc(argv=None) -> int:
    import casadi as ca

    from kinopush.controller import mpc as M
    from kinopush.runner import make_cores, run_inprocess
    from kinopush.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="kinopush bench mpc")
    ap.add_argument("scenario", nargs="?", default="scenarios/walk_forward.toml")
    ap.add_argument("--duration", type=float, default=4.0)
    a = ap.parse_args(argv)
    sc = load_scenario(a.scenario).with_overrides(run={"duration": a.duration})
    osqp_t, qpoases_t, obj_gap = [], [], []
    state = {"solver": None}
    orig = M.LocoManipMPC.solve

    def solve(self, x0, sd, **kw):
        out = orig(self, x0, sd, **kw)
        osqp_t.append(self.solve_s)
        P, A, l, u = self.qp_matrices()
        q = self._last_q
        H = ca.DM(P)
        Ad = ca.DM(A)
        if state["solver"] is None:
            state["solver"] = ca.conic("s", "qpoases", {"h": H.sparsity(), "a": Ad.sparsity()},
                                       {"printLevel": "none", "error_on_fail": False})
        big = 1e20
        t0 = time.perf_counter()
        r = state["solver"](h=H, g=q, a=Ad, lba=np.clip(l, -big, big), uba=np.clip(u, -big, big))
        qpoases_t.append(time.perf_counter() - t0)
        if out[0] is not None and self.prev_z is not None:
            z1 = np.asarray(r["x"]).ravel()
            f = lambda z: 0.5 * z @ (self.Pdiag * z) + q @ z
            obj_gap.append(f(self.prev_z) - f(z1))
        return out

    M.LocoManipMPC.solve = solve
    try:
        run_inprocess(sc, cores=make_cores(sc), keep=False)
    finally:
        M.LocoManipMPC.solve = orig
    o = np.asarray(osqp_t) * 1e3
    qa = np.asarray(qpoases_t) * 1e3
    print(f"scenario {sc.run.name}: {len(o)} MPC updates")
    print(f"OSQP   (build+solve) median {np.median(o):.3f} ms  p99 {np.percentile(o, 99):.3f} ms")
    print(f"qpOASES (solve only) median {np.median(qa):.3f} ms  p99 {np.percentile(qa, 99):.3f} ms")
    print(f"ratio qpOASES/OSQP median {np.median(qa) / np.median(o):.2f}")
    if obj_gap:
        print(f"objective OSQP - qpOASES: median {np.median(obj_gap):.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main_bench_mpc())
