"""MPC benchmark: MPC update time (QP build + OSQP solve) and controller step time over a run,
and the same QPs solved by qpOASES (CasADi ``conic``, dense) for comparison.

The controller's OSQP QP is the banded one (``LocoManipMPC``); qpOASES gets the same QP, unscaled
(``LocoManipMPC.qp()``, extracted outside the timed update), so the u_0 agreement checks OSQP's
scaled, polished solve against an exact active-set solve of the same problem.

``main_bench_mpc(argv) -> int``; the CLI hooks it to ``kinopush bench mpc``.
Usage: ``python -m kinopush.controller.bench [scenario] [--duration S] [--tol-n N] [--tol-rel R]
[--baseline DIR]``. ``--baseline DIR``: a checkout of an earlier commit (its package root
``DIR/services``); its own benchmark runs on the same scenario before and after this one, in
the same invocation, and the ratio of the update medians is printed (the same load for both).

Printed: median and p99 of the MPC update (``LocoManipMPC.solve``: build from the current state +
OSQP update/solve) and of the whole controller step (``ControllerCore.step``, without the
benchmark's qpOASES solve and condensed build), the qpOASES solve time of the same QPs and the
ratio, how many OSQP solutions were polished (exact on the active set), and the agreement of u_0
between the two solvers. Exit code 1 if some u_0 differ by more than
max(tol_n, tol_rel * max|u_0|) or a solver failed where the other did not; else 0.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main_bench_mpc(argv=None) -> int:
    import casadi as ca

    from kinopush.controller import core as C
    from kinopush.controller import mpc as M
    from kinopush.runner import make_cores, run_inprocess
    from kinopush.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="kinopush bench mpc")
    ap.add_argument("scenario", nargs="?", default="walk_forward", help="file or shipped name")
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--tol-n", type=float, default=1.0, help="u_0 agreement, absolute (N, N m)")
    ap.add_argument("--tol-rel", type=float, default=0.02, help="u_0 agreement, relative to max|u_0|")
    ap.add_argument("--baseline", default=None, help="checkout of an earlier commit to compare with")
    a = ap.parse_args(argv)
    base = [_baseline(a)] if a.baseline else []
    sc = load_scenario(a.scenario).with_overrides(run={"duration": a.duration})
    upd_t, build_t, step_t, qpoases_t, iters, du, bad, polished = [], [], [], [], [], [], [], []
    state = {"solver": None, "qp_s": 0.0, "osqp_fail": 0, "qpoases_fail": 0, "nc_cond": 0}
    orig_solve = M.LocoManipMPC.solve
    orig_step = C.ControllerCore.step

    def solve(self, x0, sd, **kw):
        U, status = orig_solve(self, x0, sd, **kw)
        upd_t.append(self.solve_s)
        build_t.append(self.build_s)
        iters.append(self.last_iter)
        polished.append(bool(getattr(self, "last_polished", False)))
        t00 = time.perf_counter()
        P, q, A, lo, hi = self.qp()                      # the same QP, unscaled: not timed
        H, A = P.toarray(), A.toarray()
        t0 = time.perf_counter()
        if state["solver"] is None:
            state["solver"] = ca.conic("s", "qpoases", {"h": ca.DM(H != 0).sparsity(),
                                                        "a": ca.DM(A != 0).sparsity()},
                                       {"printLevel": "none", "error_on_fail": False})
        big = 1e20
        r = state["solver"](h=ca.DM(H), g=q, a=ca.DM(A), lba=np.clip(lo, -big, big),
                            uba=np.clip(hi, -big, big))
        dt = time.perf_counter() - t0
        qpoases_t.append(dt)
        state["qp_s"] += time.perf_counter() - t00
        ok_q = bool(state["solver"].stats()["success"])
        if status != 0:
            state["osqp_fail"] += 1
        if not ok_q:
            state["qpoases_fail"] += 1
        if status == 0 and ok_q:
            z = np.asarray(r["x"]).ravel().reshape(self.N, self.nv)[:, :self.nus].ravel()
            u0_q = self._expand(z)[0]
            d = float(np.max(np.abs(U[0] - u0_q)))
            du.append(d)
            if d > max(a.tol_n, a.tol_rel * float(np.max(np.abs(u0_q)))):
                bad.append((len(upd_t) - 1, d))
        elif status != int(not ok_q):
            bad.append((len(upd_t) - 1, float("nan")))
        return U, status

    def step(self, **kw):
        state["qp_s"] = 0.0
        t0 = time.perf_counter()
        out = orig_step(self, **kw)
        step_t.append(time.perf_counter() - t0 - state["qp_s"])
        return out

    M.LocoManipMPC.solve = solve
    C.ControllerCore.step = step
    try:
        cores = make_cores(sc)
        run_inprocess(sc, cores=cores, keep=False)
    finally:
        M.LocoManipMPC.solve = orig_solve
        C.ControllerCore.step = orig_step
    ms = lambda x: np.asarray(x) * 1e3
    o, b, s, qa = ms(upd_t), ms(build_t), ms(step_t), ms(qpoases_t)
    mpc = cores[1].mpc
    st = mpc.settings
    print(f"scenario {sc.run.name}: {len(o)} MPC updates, banded QP {mpc.nz} variables x "
          f"{mpc.nc} rows (OSQP eps_abs {st['eps_abs']:g}, eps_rel {st['eps_rel']:g}, polishing "
          f"{'on' if st['polishing'] else 'off'}: {sum(polished)} of {len(o)} polished); "
          f"qpOASES: the same QP")
    print(f"MPC update (build+OSQP solve) median {np.median(o):.3f} ms  p99 {np.percentile(o, 99):.3f} ms"
          f"  max {o.max():.3f} ms   (build median {np.median(b):.3f} ms; OSQP iterations median "
          f"{np.median(iters):.0f}, max {max(iters)})")
    print(f"controller step (whole)      median {np.median(s):.3f} ms  p99 {np.percentile(s, 99):.3f} ms"
          f"  max {s.max():.3f} ms")
    print(f"qpOASES (same QPs, solve)    median {np.median(qa):.3f} ms  p99 {np.percentile(qa, 99):.3f} ms")
    print(f"ratio qpOASES/OSQP-update median {np.median(qa) / np.median(o):.2f}")
    print(f"failures: OSQP {state['osqp_fail']}, qpOASES {state['qpoases_fail']}")
    if du:
        du = np.asarray(du)
        print(f"u_0 |OSQP - qpOASES| max-abs: median {np.median(du):.3g}  p99 {np.percentile(du, 99):.3g}"
              f"  max {du.max():.3g}  (tolerance max({a.tol_n:g}, {a.tol_rel:g} max|u_0|))")
    if a.baseline:
        base.append(_baseline(a))
        bm = [b for b in base if b is not None]
        if bm:
            med = float(np.mean([b[0] for b in bm]))
            p99 = float(np.mean([b[1] for b in bm]))
            print(f"baseline {a.baseline}: MPC update median {med:.3f} ms  p99 {p99:.3f} ms (mean of "
                  f"{len(bm)} runs, before and after this one); ratio this/baseline: median "
                  f"{np.median(o) / med:.2f}, p99 {np.percentile(o, 99) / p99:.2f}")
    if bad:
        print(f"DISAGREE at {len(bad)} updates: " + ", ".join(f"#{k} {d:.3g}" for k, d in bad[:10]))
        return 1
    print("u_0 agree: OK")
    return 0


def _baseline(a):
    """Run the benchmark of the checkout ``a.baseline`` on the same scenario: (median, p99) ms of
    its MPC update, or None (printed why)."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(a.baseline).resolve()
    env = dict(os.environ, PYTHONPATH=str(root / "services"))
    scen = str(Path(a.scenario).resolve())
    out = subprocess.run([sys.executable, "-m", "kinopush.controller.bench", scen, "--duration",
                          str(a.duration)], env=env, cwd=root, capture_output=True, text=True)
    m = re.search(r"MPC update \(build\+OSQP solve\) median ([0-9.]+) ms\s+p99 ([0-9.]+) ms", out.stdout)
    if not m:
        print(f"baseline {root}: no figure (exit {out.returncode}): {out.stderr.strip()[-300:]}")
        return None
    return float(m.group(1)), float(m.group(2))


if __name__ == "__main__":
    raise SystemExit(main_bench_mpc())
