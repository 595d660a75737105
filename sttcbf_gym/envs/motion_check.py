"""Checks of the continuous motion over one control period against X, unsafe sets and windows.

Environments observe the state only at control instants (or at physics sub-steps); a
trajectory can leave X, cut the corner of an unsafe box or slip out of a reach window in
between. :func:`check_motion` decides, for the motion on [t0, t1], whether that happened.

The argument (rigorous for any motion with the declared per-axis speed bound)
---------------------------------------------------------------------------
On a piece [a, b] (length h) with exact end positions p_a, p_b and |x_i_dot| <= V_i, write
d_i = (p_b,i - p_a,i) / h and l(s) = p_a + d (s - a) (the chord). From
x_i(s) <= min(p_a,i + V_i (s - a), p_b,i + V_i (b - s)) (and the mirror lower bound),

    |x_i(s) - l_i(s)| <= m_i = h (V_i^2 - d_i^2) / (2 V_i)       for all s in [a, b]

(the maximum over s of min((s - a)(V - d), (b - s)(V + d))). So x(s) lies in the box
l(s) +- m, which moves linearly with s. Against a box moving at constant velocity, "l(s)
is in the box inflated by m" is two linear inequalities per axis: the set of such s is an
interval, computed exactly. Against a fixed convex box (X, a window box), l(s) +- m stays
inside for all s iff it does at the ends. Hence per piece and per set the answer is one of
*clear* (no violation possible), *certain* (an exact end position violates, or m = 0 and
the chord itself violates: the motion is then the chord) or *possible*.

A *possible* piece is bisected when the motion can be evaluated at any time (``position``
given: the kinematic robot's own integrator, the point mass's closed form): m shrinks
linearly with h. Pieces are first cut at every window and unsafe-motion time inside
[t0, t1], so windows start and end on piece ends. Bisection stops at pieces shorter than
``time_tol`` or after ``max_evals`` evaluations; a piece still *possible* then counts as a
violation (conservative: the motion comes within about V time_tol of the set without a
proof that it stays out). ``resolved`` in the result is False exactly then. Without
``position`` (physics sub-steps), a *possible* piece is a violation at once: the margin m
is the declared speed bound's slack over the chord (for a semi-implicit Euler step it is
(max(|v_k|, |v_k+1|) - |v_k+1|) h / 2 per axis, ~1e-5 m at 240 Hz).

Conventions: X and window boxes are closed (a point on their boundary is inside), unsafe
boxes are open (touching their boundary is not a violation), as in :mod:`sttcbf_gym.spec`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.spec import Box, ReachWindow, UnsafeBox

__all__ = ["MotionCheck", "check_motion", "chord_meets_moving_box"]

FloatArray = NDArray[np.float64]
PositionFn = Callable[[float], FloatArray]

_CLEAR, _POSSIBLE, _CERTAIN = 0, 1, 2


@dataclass(frozen=True)
class MotionCheck:
    """Verdict on the motion over [t0, t1].

    ``outside_X``: the motion left X; ``unsafe``: it entered the interior of an unsafe box
    (at the same time); ``missed``: indices of the windows it was outside of during their
    interval; ``resolved``: False when a verdict is conservative (see the module docstring).
    """

    outside_X: bool
    unsafe: bool
    missed: tuple[int, ...]
    resolved: bool = True

    @property
    def violated(self) -> bool:
        return self.outside_X or self.unsafe or bool(self.missed)


def chord_meets_moving_box(
    a: float,
    b: float,
    p_a: Sequence[float],
    d: Sequence[float],
    lo: Sequence[float],
    hi: Sequence[float],
    vel: Sequence[float],
    m: Sequence[float],
) -> bool:
    """Whether l(s) = p_a + d (s - a) lies in the open box (lo - m, hi + m) + vel (s - a)
    for some s in [a, b] (lo, hi: the box at time a). Exact: one interval per axis."""
    low, high = -math.inf, math.inf
    for i in range(len(p_a)):
        k = d[i] - vel[i]
        for c, sgn in ((lo[i] - m[i] - p_a[i], 1.0), (hi[i] + m[i] - p_a[i], -1.0)):
            # sgn = +1: k tau > c;  sgn = -1: k tau < c
            kk, cc = sgn * k, sgn * c
            if kk == 0.0:
                if not 0.0 > cc:
                    return False
            elif kk > 0.0:
                low = max(low, cc / kk)
            else:
                high = min(high, cc / kk)
    h = b - a
    return low < high and low < h and high > 0.0


def _margin(h: float, p_a: FloatArray, p_b: FloatArray, V: FloatArray) -> FloatArray:
    """m_i = h (V_i^2 - d_i^2) / (2 V_i) (0 where V_i = 0 or the chord is at full speed)."""
    if h <= 0.0:
        return np.zeros_like(p_a)
    d = (p_b - p_a) / h
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.where(V > 0.0, h * (V * V - d * d) / (2.0 * np.where(V > 0.0, V, 1.0)), 0.0)
    # a chord at full speed up to rounding is the motion itself: no margin
    return np.where(m > 8.0 * np.finfo(float).eps * V * h, m, 0.0)


def _in_closed(p: FloatArray, box: Box) -> bool:
    return bool(np.all(p >= box.lower) and np.all(p <= box.upper))


def _in_open(p: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    return bool(np.all(p > lo) and np.all(p < hi))


def _x_status(X: Box, p_a: FloatArray, p_b: FloatArray, m: FloatArray) -> int:
    if not (_in_closed(p_a, X) and _in_closed(p_b, X)):
        return _CERTAIN
    lo, hi = np.minimum(p_a, p_b) - m, np.maximum(p_a, p_b) + m
    return _CLEAR if bool(np.all(lo >= X.lower) and np.all(hi <= X.upper)) else _POSSIBLE


def _unsafe_status(
    u: UnsafeBox, a: float, b: float, p_a: FloatArray, p_b: FloatArray, m: FloatArray
) -> int:
    box_a, box_b = u.at(a), u.at(b)
    if _in_open(p_a, box_a.lower, box_a.upper) or _in_open(p_b, box_b.lower, box_b.upper):
        return _CERTAIN
    h = b - a
    if h <= 0.0:
        return _CLEAR
    d = (p_b - p_a) / h
    dl = d.tolist()
    # the box moves at constant velocity between its motion's start and end times
    inner = sorted(t for t in (u.t_start, u.t_end) if a < t < b)
    ends = [a, *inner, b]
    for c0, c1 in itertools.pairwise(ends):
        moving = u.t_start <= c0 and c1 <= u.t_end and not u.is_static
        vel = u.velocity.tolist() if moving else [0.0] * u.box.n
        box = u.at(c0)
        p_c = (p_a + d * (c0 - a)).tolist()
        if chord_meets_moving_box(
            c0, c1, p_c, dl, box.lower.tolist(), box.upper.tolist(), vel, m.tolist()
        ):
            return _CERTAIN if not np.any(m) else _POSSIBLE
    return _CLEAR


def _window_status(
    w: ReachWindow, a: float, b: float, p_a: FloatArray, p_b: FloatArray, m: FloatArray
) -> int:
    """Window w on the piece [a, b]: the part [c, e] of the piece inside [t_start, t_end]."""
    c, e = max(a, w.t_start), min(b, w.t_end)
    if c > e:
        return _CLEAR
    exact = [p for p, t in ((p_a, a), (p_b, b)) if c <= t <= e]
    if any(not _in_closed(p, w.box) for p in exact):
        return _CERTAIN
    h = b - a
    d = (p_b - p_a) / h if h > 0.0 else np.zeros_like(p_a)
    l_c, l_e = p_a + d * (c - a), p_a + d * (e - a)
    lo, hi = np.minimum(l_c, l_e) - m, np.maximum(l_c, l_e) + m
    if bool(np.all(lo >= w.box.lower) and np.all(hi <= w.box.upper)):
        return _CLEAR
    if not np.any(m) and not (_in_closed(l_c, w.box) and _in_closed(l_e, w.box)):
        return _CERTAIN
    return _POSSIBLE


def _cuts(
    t0: float, t1: float, windows: Sequence[ReachWindow], unsafe: Sequence[UnsafeBox]
) -> list[float]:
    inner = {t for w in windows for t in (w.t_start, w.t_end) if t0 < t < t1}
    inner |= {t for u in unsafe for t in (u.t_start, u.t_end) if t0 < t < t1}
    return [t0, *sorted(inner), t1]


def check_motion(
    X: Box,
    unsafe: Sequence[UnsafeBox],
    windows: Sequence[ReachWindow],
    t0: float,
    t1: float,
    p0: ArrayLike,
    p1: ArrayLike,
    speed_bound: ArrayLike,
    position: PositionFn | None = None,
    *,
    time_tol: float = 1e-9,
    max_evals: int = 4096,
) -> MotionCheck:
    """Check the motion on [t0, t1] from p0 = x(t0) to p1 = x(t1) with |x_i_dot| <= V_i.

    ``position(t)`` gives x(t) exactly for t in [t0, t1] and enables bisection; without it
    the verdict rests on the chord and its margin alone (one piece). See the module
    docstring.
    """
    V = np.asarray(speed_bound, dtype=np.float64)
    pa0 = np.asarray(p0, dtype=np.float64)
    pb0 = np.asarray(p1, dtype=np.float64)
    cuts = _cuts(t0, t1, windows, unsafe) if position is not None else [t0, t1]
    pts = [pa0] + [np.asarray(position(t), dtype=np.float64) for t in cuts[1:-1]] + [pb0]
    stack = [(cuts[j], cuts[j + 1], pts[j], pts[j + 1]) for j in range(len(cuts) - 1)][::-1]
    out_x = False
    hit_u = [False] * len(unsafe)
    miss = [False] * len(windows)
    resolved = True
    evals = 0
    while stack:
        a, b, p_a, p_b = stack.pop()
        m = _margin(b - a, p_a, p_b, V)
        possible = False
        if not out_x:
            s = _x_status(X, p_a, p_b, m)
            out_x = s == _CERTAIN
            possible |= s == _POSSIBLE
        for j, u in enumerate(unsafe):
            if not hit_u[j]:
                s = _unsafe_status(u, a, b, p_a, p_b, m)
                hit_u[j] = s == _CERTAIN
                possible |= s == _POSSIBLE
        for k, w in enumerate(windows):
            if not miss[k]:
                s = _window_status(w, a, b, p_a, p_b, m)
                miss[k] = s == _CERTAIN
                possible |= s == _POSSIBLE
        if not possible:
            continue
        if position is None or b - a < time_tol or evals >= max_evals:
            # still possible at the resolution limit: conservative verdict for this piece
            resolved = False
            out_x |= _x_status(X, p_a, p_b, m) == _POSSIBLE
            for j, u in enumerate(unsafe):
                hit_u[j] |= _unsafe_status(u, a, b, p_a, p_b, m) == _POSSIBLE
            for k, w in enumerate(windows):
                miss[k] |= _window_status(w, a, b, p_a, p_b, m) == _POSSIBLE
            continue
        mid = 0.5 * (a + b)
        p_mid = np.asarray(position(mid), dtype=np.float64)
        evals += 1
        stack.append((mid, b, p_mid, p_b))
        stack.append((a, mid, p_a, p_mid))
    missed = tuple(k for k, v in enumerate(miss) if v)
    return MotionCheck(out_x, any(hit_u), missed, resolved)
