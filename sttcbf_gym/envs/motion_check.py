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

(the maximum over s of min((s - a)(V - d), (b - s)(V + d))); for a C^2 motion with
|x_i_ddot| <= A_i also |x_i(s) - l_i(s)| <= A_i (s - a)(b - s) / 2 <= A_i h^2 / 8 (the
linear interpolation error), and m_i is the smaller of the two. So x(s) lies in the box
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
comes from the declared speed bound's slack over the chord (for a semi-implicit Euler
physics step, V = max(|v_k|, |v_k+1|) and d = v_k+1 give m ~ h |v_k+1 - v_k|, a few 1e-5 m
at 240 Hz).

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
PositionFn = Callable[[float], ArrayLike]
Vec = list[float]

_CLEAR, _POSSIBLE, _CERTAIN = 0, 1, 2
_FULL_SPEED_RTOL = 4.0 * float(np.finfo(float).eps)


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


def _margin(h: float, p_a: Vec, p_b: Vec, V: Vec, A: Vec | None = None) -> Vec:
    """m_i = h (V_i^2 - d_i^2) / (2 V_i) (0 where V_i = 0 or the chord is at full speed),
    and at most A_i h^2 / 8 when an acceleration bound A is given."""
    if h <= 0.0:
        return [0.0] * len(p_a)
    out = []
    for i, (a, b, v) in enumerate(zip(p_a, p_b, V)):  # noqa: B905
        d = (b - a) / h
        # a chord at full speed up to the rounding of b - a is the motion itself (the
        # neglected margin is below h * that rounding, ~1e-15 m): no margin
        if v - abs(d) <= _FULL_SPEED_RTOL * (abs(a) + abs(b)) / h:
            m = 0.0
        else:
            m = h * (v * v - d * d) / (2.0 * v)
        if A is not None:
            m = min(m, 0.125 * A[i] * h * h)
        out.append(m)
    return out


def _in_closed(p: Vec, lo: Vec, hi: Vec) -> bool:
    return all(lo_i <= x <= hi_i for x, lo_i, hi_i in zip(p, lo, hi))  # noqa: B905


def _hull_inside(p_a: Vec, p_b: Vec, m: Vec, lo: Vec, hi: Vec) -> bool:
    """Whether the chord's box [min - m, max + m] lies in the closed box [lo, hi]."""
    for a, b, mi, lo_i, hi_i in zip(p_a, p_b, m, lo, hi):  # noqa: B905
        if min(a, b) - mi < lo_i or max(a, b) + mi > hi_i:
            return False
    return True


class _Moving:
    """An unsafe box as floats: box at time t = box + vel (clip(t, t_s, t_e) - t_s)."""

    __slots__ = ("hi", "lo", "static", "t_e", "t_s", "vel")

    def __init__(self, u: UnsafeBox) -> None:
        self.lo, self.hi = u.box.lower.tolist(), u.box.upper.tolist()
        self.vel, self.t_s, self.t_e = u.velocity.tolist(), u.t_start, u.t_end
        self.static = u.is_static

    def at(self, t: float) -> tuple[Vec, Vec]:
        if self.static:
            return self.lo, self.hi
        s = min(max(t, self.t_s), self.t_e) - self.t_s
        return (
            [x + s * v for x, v in zip(self.lo, self.vel)],  # noqa: B905
            [x + s * v for x, v in zip(self.hi, self.vel)],  # noqa: B905
        )

    def contains(self, p: Vec, t: float) -> bool:
        lo, hi = self.at(t)
        return all(lo_i < x < hi_i for x, lo_i, hi_i in zip(p, lo, hi))  # noqa: B905


def _x_status(X: tuple[Vec, Vec], p_a: Vec, p_b: Vec, m: Vec) -> int:
    lo, hi = X
    if not (_in_closed(p_a, lo, hi) and _in_closed(p_b, lo, hi)):
        return _CERTAIN
    return _CLEAR if _hull_inside(p_a, p_b, m, lo, hi) else _POSSIBLE


def _unsafe_status(u: _Moving, a: float, b: float, p_a: Vec, p_b: Vec, m: Vec) -> int:
    if u.contains(p_a, a) or u.contains(p_b, b):
        return _CERTAIN
    h = b - a
    if h <= 0.0:
        return _CLEAR
    d = [(y - x) / h for x, y in zip(p_a, p_b)]  # noqa: B905
    # the box moves at constant velocity between its motion's start and end times
    ends = [a, *sorted(t for t in (u.t_s, u.t_e) if a < t < b), b]
    zero = [0.0] * len(p_a)
    for c0, c1 in itertools.pairwise(ends):
        moving = not u.static and u.t_s <= c0 and c1 <= u.t_e
        lo, hi = u.at(c0)
        p_c = [x + di * (c0 - a) for x, di in zip(p_a, d)]  # noqa: B905
        if chord_meets_moving_box(c0, c1, p_c, d, lo, hi, u.vel if moving else zero, m):
            return _CERTAIN if not any(m) else _POSSIBLE
    return _CLEAR


def _window_status(
    w: tuple[Vec, Vec, float, float], a: float, b: float, p_a: Vec, p_b: Vec, m: Vec
) -> int:
    """Window w on the piece [a, b]: the part [c, e] of the piece inside [t_start, t_end]."""
    lo, hi, t_s, t_e = w
    c, e = max(a, t_s), min(b, t_e)
    if c > e:
        return _CLEAR
    for p, t in ((p_a, a), (p_b, b)):
        if c <= t <= e and not _in_closed(p, lo, hi):
            return _CERTAIN
    h = b - a
    d = [(y - x) / h if h > 0.0 else 0.0 for x, y in zip(p_a, p_b)]  # noqa: B905
    l_c = [x + di * (c - a) for x, di in zip(p_a, d)]  # noqa: B905
    l_e = [x + di * (e - a) for x, di in zip(p_a, d)]  # noqa: B905
    if _hull_inside(l_c, l_e, m, lo, hi):
        return _CLEAR
    if not any(m) and not (_in_closed(l_c, lo, hi) and _in_closed(l_e, lo, hi)):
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
    accel_bound: ArrayLike | None = None,
    time_tol: float = 1e-9,
    max_evals: int = 4096,
) -> MotionCheck:
    """Check the motion on [t0, t1] from p0 = x(t0) to p1 = x(t1) with |x_i_dot| <= V_i.

    ``position(t)`` gives x(t) exactly for t in [t0, t1] and enables bisection; without it
    the verdict rests on the chord and its margin alone (one piece). ``accel_bound``
    (|x_i_ddot| <= A_i, for C^2 motion) tightens the margin to A_i h^2 / 8. See the module
    docstring.
    """
    V = np.asarray(speed_bound, dtype=np.float64).tolist()
    A = None if accel_bound is None else np.asarray(accel_bound, dtype=np.float64).tolist()
    Xs = (X.lower.tolist(), X.upper.tolist())
    us = [_Moving(u) for u in unsafe]
    ws = [(w.box.lower.tolist(), w.box.upper.tolist(), w.t_start, w.t_end) for w in windows]

    def at(t: float) -> Vec:
        assert position is not None
        return np.asarray(position(t), dtype=np.float64).tolist()

    cuts = _cuts(t0, t1, windows, unsafe) if position is not None else [t0, t1]
    pa0 = np.asarray(p0, dtype=np.float64).tolist()
    pb0 = np.asarray(p1, dtype=np.float64).tolist()
    pts = [pa0] + [at(t) for t in cuts[1:-1]] + [pb0]
    stack = [(cuts[j], cuts[j + 1], pts[j], pts[j + 1]) for j in range(len(cuts) - 1)][::-1]
    out_x = False
    hit_u = [False] * len(us)
    miss = [False] * len(ws)
    resolved = True
    evals = 0
    while stack:
        a, b, p_a, p_b = stack.pop()
        m = _margin(b - a, p_a, p_b, V, A)
        # per goal still open: its status on this piece
        sx = _CLEAR if out_x else _x_status(Xs, p_a, p_b, m)
        su = [
            _CLEAR if hit_u[j] else _unsafe_status(u, a, b, p_a, p_b, m)
            for j, u in enumerate(us)
        ]
        sw = [
            _CLEAR if miss[k] else _window_status(w, a, b, p_a, p_b, m)
            for k, w in enumerate(ws)
        ]
        final = position is None or b - a < time_tol or evals >= max_evals
        # at the resolution limit a piece still possible counts (conservative verdict)
        level = _POSSIBLE if final else _CERTAIN
        out_x |= sx >= level
        hit_u = [h or s >= level for h, s in zip(hit_u, su)]  # noqa: B905
        miss = [h or s >= level for h, s in zip(miss, sw)]  # noqa: B905
        open_ = [sx == _POSSIBLE, *(s == _POSSIBLE for s in su), *(s == _POSSIBLE for s in sw)]
        if not any(open_):
            continue
        if final:
            resolved = False
            continue
        mid = 0.5 * (a + b)
        p_mid = at(mid)
        evals += 1
        stack.append((mid, b, p_mid, p_b))
        stack.append((a, mid, p_a, p_mid))
    missed = tuple(k for k, v in enumerate(miss) if v)
    return MotionCheck(out_x, any(hit_u), missed, resolved)
