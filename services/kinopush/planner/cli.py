"""``kinopush plan`` and ``kinopush bench plan`` (hooked into the console script by the lead).

Exit codes: 0 ok, 2 bad arguments, 3 infeasible task (PlanInfeasible), 1 verification failed.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from kinopush.models import JOINT_NAMES, TAU_MAX

PAPER_MEAN_S = 0.250  # paper: average pose-optimization solve time over 50 setups (other machine)
EXIT_BAD_ARGS, EXIT_INFEASIBLE, EXIT_VERIFY = 2, 3, 1


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse exits 2 already; keep its message format
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_ARGS)


def _plan_parser():
    p = _Parser(prog="kinopush plan", description="Solve the kinodynamic pushing pose for a box.")
    p.add_argument("--mass", type=float, required=True, help="box mass, kg (> 0)")
    p.add_argument("--size", type=float, nargs=3, required=True, metavar=("L", "W", "H"),
                   help="box side lengths l (push direction), w, h, m (0.05-3)")
    p.add_argument("--mu-ground", type=float, required=True, help="box-ground kinetic friction (> 0)")
    p.add_argument("--mu-hand", type=float, default=0.8, help="hand-box friction (> 0), default 0.8")
    p.add_argument("--mu-foot", type=float, default=1.0, help="foot-ground friction (> 0), default 1.0")
    p.add_argument("--box-x", type=float, default=None,
                   help="x of the centre of the box face toward the robot, m (default 0.35)")
    p.add_argument("--box-yaw", type=float, default=0.0,
                   help="box yaw about z, rad, [-pi, pi] (default 0): the robot pushes along the box's x axis")
    p.add_argument("--json", action="store_true", help="print the solution as JSON")
    p.add_argument("--render", metavar="PNG", default=None, help="write a MuJoCo picture of the pose")
    return p


def _task_from_args(args):
    from .pose import MU_RANGE, SIZE_RANGE, PoseTask, TaskError

    checks = [("--mass", args.mass, 0.0, 1000.0, "(0, 1000] kg")]
    for name, v in zip(("--size L", "--size W", "--size H"), args.size):
        checks.append((name, v, SIZE_RANGE[0], SIZE_RANGE[1], f"[{SIZE_RANGE[0]}, {SIZE_RANGE[1]}] m"))
    for name in ("mu_ground", "mu_hand", "mu_foot"):
        checks.append((f"--{name.replace('_', '-')}", getattr(args, name), 0.0, MU_RANGE[1],
                       f"(0, {MU_RANGE[1]}]"))
    for name, v, lo, hi, allowed in checks:
        open_lo = not name.startswith("--size")
        if not np.isfinite(v) or (v <= lo if open_lo else v < lo) or v > hi:
            raise TaskError(name, v, allowed)
    if not np.isfinite(args.box_yaw) or abs(args.box_yaw) > np.pi:
        raise TaskError("--box-yaw", args.box_yaw, "[-pi, pi] rad")
    p_box = None
    if args.box_x is not None or args.box_yaw != 0.0:
        x_face = 0.35 if args.box_x is None else args.box_x
        c, s = np.cos(args.box_yaw), np.sin(args.box_yaw)
        p_box = (x_face + args.size[0] / 2 * c, args.size[0] / 2 * s, args.size[2] / 2)
    return PoseTask(size_m=tuple(args.size), mass_kg=args.mass, mu_ground=args.mu_ground,
                    mu_hand=args.mu_hand, mu_foot=args.mu_foot, p_box_W=p_box, yaw_rad=args.box_yaw)


def format_solution(sol, report=None) -> str:
    f = lambda v: " ".join(f"{x:+.4f}" for x in np.ravel(v))  # noqa: E731
    lines = [
        f"status: {sol.status}   iterations: {sol.iterations}   solve time: {sol.solve_time_s * 1e3:.2f} ms"
        f"   cost: {sol.cost:.4f}",
        f"CoM position W [m]:         {f(sol.p_com_W)}",
        f"trunk base position W [m]:  {f(sol.p_base_W)}",
        f"trunk rpy (ZYX) [deg]:      {f(np.degrees(sol.rpy_WB))}",
        "joint angles [deg]:",
    ]
    lines += [f"  {n:<22s} {np.degrees(v):+9.3f}" for n, v in zip(JOINT_NAMES, sol.q)]
    for n, s in enumerate(("left", "right")):
        lines.append(f"{s:>5s} hand W [m]: {f(sol.p_hand_W[n])}   foot W [m]: {f(sol.p_foot_W[n])}")
    lines.append("forces (F_hand: by the hand on the box; F_foot, M_foot=(My,Mz): ground on the robot):")
    for n, s in enumerate(("left", "right")):
        lines.append(f"{s:>5s} F_hand [N]: {f(sol.F_hand_W[n])}   F_foot [N]: {f(sol.F_foot_W[n])}"
                     f"   M_foot [N m]: {f(sol.M_foot[n])}")
    ratio = np.abs(sol.tau_static) / TAU_MAX
    j = int(np.argmax(ratio))
    lines.append(f"static joint torques [N m]: {f(sol.tau_static)}")
    lines.append(f"  max |tau| / limit: {ratio[j]:.3f} ({JOINT_NAMES[j]})")
    if report is not None:
        mm = report.measured
        lines.append(f"nearest robot geom to the box (not the hands): {mm['min_body_gap_geom']} "
                     f"{mm['min_body_gap_m'] * 1e3:.1f} mm;  push / (mu_g N): {mm['slide_ratio']:.6f}")
    return "\n".join(lines)


def main_plan(argv: list[str] | None = None) -> int:
    from .pose import PlanInfeasible, PosePlanner, TaskError
    from .verify import verify_solution

    args = _plan_parser().parse_args(argv)
    try:
        task = _task_from_args(args)
    except TaskError as e:
        print(f"kinopush plan: error: argument {e.field}: {e.value} outside the allowed range "
              f"{e.allowed}", file=sys.stderr)
        return EXIT_BAD_ARGS
    planner = PosePlanner.build()
    try:
        sol = planner.solve(task)
    except PlanInfeasible as e:
        print(f"kinopush plan: infeasible: {e.reason}", file=sys.stderr)
        if e.details:
            print(f"  details: {json.dumps(e.details, default=float)}", file=sys.stderr)
        return EXIT_INFEASIBLE
    report = verify_solution(task=task, solution=sol)
    if args.json:
        out = sol.to_dict()
        out["task"] = {"size_m": list(task.size_m), "mass_kg": task.mass_kg, "mu_ground": task.mu_ground,
                       "mu_hand": task.mu_hand, "mu_foot": task.mu_foot, "p_box_W": list(task.p_box_W),
                       "yaw_rad": task.yaw_rad}
        out["verification"] = report.to_dict()
        print(json.dumps(out, indent=2))
    else:
        print(format_solution(sol, report))
        print(f"verification: {'OK' if report.ok else 'FAILED'}")
        if not report.ok:
            print(report)
    if args.render:
        from .render import render_pose

        path = render_pose(task=task, solution=sol, path=args.render)
        print(f"rendered {path}", file=sys.stderr if args.json else sys.stdout)
    return 0 if report.ok else EXIT_VERIFY


def bench_tasks(n: int = 50, seed: int = 2024):
    """The paper's randomized setups: sides 0.3-1 m, mass 1-20 kg, mu_g 0.2-0.7."""
    from .pose import PoseTask

    rng = np.random.default_rng(seed)
    return [PoseTask(size_m=tuple(rng.uniform(0.3, 1.0, 3)), mass_kg=float(rng.uniform(1.0, 20.0)),
                     mu_ground=float(rng.uniform(0.2, 0.7))) for _ in range(n)]


def main_bench(argv: list[str] | None = None) -> int:
    from .pose import PlanInfeasible, PlannerOptions, PosePlanner, solve_naive
    from .verify import verify_solution

    p = _Parser(prog="kinopush bench plan", description="Benchmark the pose optimization.")
    p.add_argument("--n", type=int, default=50, help="number of random setups (default 50)")
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--naive", type=int, default=None,
                   help="setups also solved by the naive rebuild-every-call formulation (default: all)")
    p.add_argument("--jit", action="store_true", help="JIT-compile the NLP functions with gcc")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.n < 1:
        print("kinopush bench plan: error: argument --n: must be >= 1", file=sys.stderr)
        return EXIT_BAD_ARGS
    tasks = bench_tasks(args.n, args.seed)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    planner = PosePlanner.build(options=PlannerOptions(jit=args.jit))
    t_build = time.perf_counter() - t0
    n_naive = len(tasks) if args.naive is None else max(0, min(args.naive, len(tasks)))
    times, naive_times, solved, verified, failures = [], [], 0, 0, []
    cpu, naive_cpu = [], []   # process CPU time of the same calls: less sensitive to other load
    gaps, ratios, slides = [], [], []
    # ours and the naive baseline alternate setup by setup, so a change of machine load hits both
    for i, task in enumerate(tasks):
        c0 = time.process_time()
        try:
            sol = planner.solve(task)
            cpu.append(time.process_time() - c0)
        except PlanInfeasible as e:
            failures.append((i, e.reason))
            sol = None
        if i < n_naive:
            c0 = time.process_time()
            try:
                naive_times.append(solve_naive(task, kin=planner.kin).solve_time_s)
                naive_cpu.append(time.process_time() - c0)
            except PlanInfeasible:
                pass
        if sol is None:
            continue
        solved += 1
        times.append(sol.solve_time_s)
        rep = verify_solution(task=task, solution=sol)
        gaps.append(rep.measured["min_body_gap_m"])
        ratios.append(rep.measured["tau_ratio_max"])
        slides.append(rep.measured["slide_ratio"])
        if rep.ok:
            verified += 1
        else:
            failures.append((i, "verification failed: " + ", ".join(c.name for c in rep.checks if not c.passed)))
    t = np.array(times) if times else np.array([np.nan])
    tn = np.array(naive_times) if naive_times else np.array([np.nan])
    med, p95, mean = float(np.median(t)), float(np.percentile(t, 95)), float(np.mean(t))
    naive_med, naive_p95 = float(np.median(tn)), float(np.percentile(tn, 95))
    res = {"setups": len(tasks), "seed": args.seed, "solved": solved, "verified": verified,
           "build_s": t_build, "median_ms": med * 1e3, "p95_ms": p95 * 1e3, "mean_ms": mean * 1e3,
           "max_ms": float(np.max(t)) * 1e3, "naive_setups": len(naive_times),
           "naive_median_ms": naive_med * 1e3, "naive_p95_ms": naive_p95 * 1e3,
           "speedup_vs_naive": naive_med / med, "paper_mean_ms": PAPER_MEAN_S * 1e3,
           "cpu_median_ms": float(np.median(cpu)) * 1e3 if cpu else float("nan"),
           "naive_cpu_median_ms": float(np.median(naive_cpu)) * 1e3 if naive_cpu else float("nan"),
           "paper_over_our_median": PAPER_MEAN_S / med, "paper_mean_over_our_mean": PAPER_MEAN_S / mean,
           "min_body_gap_m": min(gaps, default=float("nan")), "max_tau_ratio": max(ratios, default=float("nan")),
           "min_slide_ratio": min(slides, default=float("nan")),
           "load_avg_1min": [load0, os.getloadavg()[0]], "jit": args.jit, "failures": failures}
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"pose optimization benchmark: {len(tasks)} setups (seed {args.seed}; sides 0.3-1 m, "
              f"mass 1-20 kg, mu_g 0.2-0.7), jit={args.jit}; load average {load0:.2f} -> {os.getloadavg()[0]:.2f}"
              f" ({os.cpu_count()} cores)")
        print(f"  NLP build (once, incl. nominal warm-start solve): {t_build * 1e3:.1f} ms")
        print(f"  solved: {solved}/{len(tasks)}   verified: {verified}/{len(tasks)}   (nearest robot geom to the "
              f"box {res['min_body_gap_m'] * 1e3:.1f} mm, static torque <= {res['max_tau_ratio']:.3f} of the "
              f"limit, push >= {res['min_slide_ratio']:.6f} mu_g N)")
        print(f"  solve time: median {med * 1e3:.2f} ms   p95 {p95 * 1e3:.2f} ms   mean {mean * 1e3:.2f} ms"
              f"   max {np.max(t) * 1e3:.2f} ms   (CPU time median {res['cpu_median_ms']:.2f} ms)")
        print(f"  rebuild every call (build + solve from home, {len(naive_times)} setups, same run): median "
              f"{naive_med * 1e3:.2f} ms   p95 {naive_p95 * 1e3:.2f} ms   -> ratio rebuild/ours (median): "
              f"{naive_med / med:.1f}x (CPU time: {res['naive_cpu_median_ms'] / res['cpu_median_ms']:.1f}x)")
        print(f"  paper: 250 ms average (other machine) -> ratio paper/ours: {PAPER_MEAN_S / med:.1f}x (median), "
              f"{PAPER_MEAN_S / mean:.1f}x (mean)")
        for i, r in failures:
            print(f"  setup {i}: {r}")
    return 0 if verified == len(tasks) else 1


if __name__ == "__main__":
    raise SystemExit(main_plan())
