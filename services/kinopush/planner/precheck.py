"""Pre-check of a pushing task: necessary conditions implied by the pose NLP's own constraints.

The NLP's box, hand and foot constraints (:mod:`kinopush.planner.pose`) say, summed over both
hands and written with P = sum F_hand,x (the push, N, face frame) and d = -sum F_hand,z (the
hands' downward force on the box, N):

===============  ==========================================================================
slide            P >= k (m_o g + d),  k = (1 + slide_margin) mu_g       (the box slides)
hand cone        |d| <= mu_hand hand_cone_scale P                       (per hand, summed)
box normal       m_o g + d >= 0
tip forward      z_lo P - (l/2) d <= a (m_o g + d)   a = (1 - box_cop_margin) l/2, the hands at
tip backward     z_hi P - (l/2) d >= -a (m_o g + d)  heights z in [z_lo, z_hi] on the face
foot friction    P <= mu_foot (m_r g - d)            (sum |F_foot,x| = P, sum F_foot,z = m_r g - d)
feet loaded      d <= m_r g
===============  ==========================================================================

(the box's y-moment about the ground point under its CoM is sum z F_x - (l/2) sum F_z, since the
contact points are on the face at x = -l/2; N's centre of pressure x_N = M_y / N is within +-a.)
Every pose the NLP accepts satisfies these, so a task whose (P, d) polygon is empty has no pose:
refusing it never refuses a task the NLP would solve. The polygon is a 2-D linear program,
solved exactly by enumerating its vertices (it is bounded). The rows whose removal alone would
make it non-empty are the binding requirements; each is reported with its numbers at the point
that comes closest to meeting it. Not implied by these rows (and so left to IPOPT): kinematics,
torques, clearance.
"""
from __future__ import annotations

from dataclasses import dataclass
import numpy as np

#: polygon slack, N or N m: the vertices are computed to ~1e-12 relative
_TOL = 1e-9
#: artificial bounds that make the polygon bounded whatever the task, N
_BIG = 1e7


@dataclass(frozen=True)
class Requirement:
    """One row a . (P, d) <= b of the pre-check's polygon."""

    key: str
    text: str
    a: tuple[float, float]
    b: float


@dataclass(frozen=True)
class Conflict:
    """The task is infeasible: ``binding`` requirements, each with its numbers."""

    binding: tuple[Requirement, ...]
    numbers: dict

    def reason(self) -> str:
        return "; ".join(self.numbers[r.key]["text"] for r in self.binding)


def requirements(*, l, h, m_o, mu_g, mu_hand, mu_foot, m_robot, g, hand_margin, hand_top_margin,
                 hand_cone_scale, box_cop_margin, slide_margin, box_normal_cop=True
                 ) -> list[Requirement]:
    """The rows of the polygon for one task (SI units); see the module docstring."""
    k = (1.0 + slide_margin) * mu_g
    mu_hc = mu_hand * hand_cone_scale
    z_lo, z_hi = hand_margin, h - hand_top_margin
    rows = [
        Requirement("slide", "the box slides: push >= (1 + slide_margin) mu_g (m_o g + hands' down-force)",
                    (-1.0, k), -k * m_o * g),
        Requirement("cone_down", "hand friction cone: down-force <= mu_hand hand_cone_scale push",
                    (-mu_hc, 1.0), 0.0),
        Requirement("cone_up", "hand friction cone: up-force <= mu_hand hand_cone_scale push",
                    (-mu_hc, -1.0), 0.0),
        Requirement("normal", "box normal force N >= 0", (0.0, -1.0), m_o * g),
        Requirement("foot", "foot friction: push <= mu_foot (robot weight - hands' down-force)",
                    (1.0, mu_foot), mu_foot * m_robot * g),
        Requirement("feet_loaded", "feet loaded: hands' down-force <= robot weight", (0.0, 1.0), m_robot * g),
    ]
    if box_normal_cop:
        a = (1.0 - box_cop_margin) * l / 2
        rows += [
            Requirement("tip_forward", "the box does not tip forward", (z_lo, -(l / 2 + a)), a * m_o * g),
            Requirement("tip_backward", "the box does not tip backward", (-z_hi, l / 2 - a), a * m_o * g),
        ]
    return rows


def _vertices(rows: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """The polygon's vertices (k, 2): the pairwise intersections of the rows' lines that satisfy
    every row (Cramer's rule on all pairs at once)."""
    A = np.array([r[0] for r in rows])
    b = np.array([r[1] for r in rows])
    i, j = np.triu_indices(len(rows), 1)
    det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
    ok = np.abs(det) > 1e-14 * np.maximum(1.0, np.maximum(np.abs(A[i]).max(1), np.abs(A[j]).max(1)) ** 2)
    i, j, det = i[ok], j[ok], det[ok]
    x = np.stack([(b[i] * A[j, 1] - A[i, 1] * b[j]) / det, (A[i, 0] * b[j] - b[i] * A[j, 0]) / det], axis=1)
    feasible = np.all(x @ A.T <= b + _TOL * np.maximum(1.0, np.abs(b)), axis=1)
    return x[feasible]


def _bounded(reqs) -> list[tuple[np.ndarray, float]]:
    rows = [(np.array(r.a, float), float(r.b)) for r in reqs]
    return rows + [(np.array([1.0, 0.0]), _BIG), (np.array([-1.0, 0.0]), 0.0),  # 0 <= P (x bound)
                   (np.array([0.0, 1.0]), _BIG), (np.array([0.0, -1.0]), _BIG)]


def check(reqs: list[Requirement], *, l: float, h: float, m_o: float, mu_foot: float, m_robot: float,
          g: float, hand_margin: float, hand_top_margin: float, box_cop_margin: float, **_ignored
          ) -> Conflict | None:
    """None if the polygon is non-empty, else the requirements that conflict with the slide
    (each one's removal would make it non-empty) with their numbers at the point (P, d) that
    comes closest to meeting it. Keyword arguments as for :func:`requirements`."""
    if len(_vertices(_bounded(reqs))):
        return None
    z_lo, z_hi, a_cop = hand_margin, h - hand_top_margin, (1.0 - box_cop_margin) * l / 2
    binding, numbers = [], {}
    for r in reqs:
        if r.key == "slide":  # the task itself: without it (P, d) = 0 always fits
            continue
        verts = _vertices(_bounded([o for o in reqs if o is not r]))
        if not len(verts):
            continue
        a = np.array(r.a)
        P, d = (float(v) for v in verts[int(np.argmin(verts @ a))])
        N = m_o * g + d
        nums = {"push_N": P, "hand_down_force_N": d, "excess": float(a @ (P, d) - r.b)}
        if r.key == "foot":
            nums["foot_friction_N"] = mu_foot * (m_robot * g - d)
            nums["text"] = (f"foot friction: the box needs a push of {P:.1f} N (hands' down-force {d:.1f} N), "
                            f"the feet hold at most mu_foot (m_r g - down-force) = {nums['foot_friction_N']:.1f} N "
                            f"(robot {m_robot:.3f} kg, mu_foot {mu_foot:g})")
        elif r.key in ("tip_forward", "tip_backward"):
            z = z_lo if r.key == "tip_forward" else z_hi
            nums["tipping_moment_Nm"] = z * P - (l / 2) * d
            nums["restoring_moment_Nm"] = a_cop * N
            nums["text"] = (f"the box tips {r.key[4:]}: a push of {P:.1f} N at hand height {z:.3f} m with "
                            f"{d:.1f} N down-force gives a moment of {nums['tipping_moment_Nm']:.2f} N m about "
                            f"the box's ground point; N = {N:.1f} N within the inner footprint "
                            f"(+-{a_cop:.3f} m) holds +-{nums['restoring_moment_Nm']:.2f} N m")
        else:
            nums["text"] = f"{r.text}: short by {nums['excess']:.3g} at a push of {P:.1f} N, down-force {d:.1f} N"
        binding.append(r)
        numbers[r.key] = nums
    if not binding:  # infeasible only in combination: name them all
        binding = [r for r in reqs if r.key != "slide"]
        numbers = {r.key: {"text": r.text} for r in binding}
    # the hand cones bind whenever more vertical hand force would help (lifting the box to cut
    # its friction): named only when nothing else binds
    physical = [r for r in binding if not r.key.startswith("cone")]
    binding = physical or binding
    return Conflict(tuple(binding), {r.key: numbers[r.key] for r in binding})
