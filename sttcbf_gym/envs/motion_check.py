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

Implementation: the algorithm is compiled (numba, ``cache=True``) and written once, as a
resumable loop on arrays (:func:`motion_run` processes pieces until one needs a midpoint,
:func:`motion_push` takes the caller's position there): :func:`check_motion` drives it from
Python with any position callable, and a compiled env model (the point mass) drives the same
functions from its compiled rows with its compiled closed form
(:class:`MotionSets` holds the sets as arrays, :func:`motion_scratch` the buffers of a
check, :func:`motion_cuts` and :func:`motion_start` begin it, :func:`motion_verdict` reads
it).

Conventions: X and window boxes are closed (a point on their boundary is inside), unsafe
boxes are open (touching their boundary is not a violation), as in :mod:`sttcbf_gym.spec`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.spec import Box, ReachWindow, UnsafeBox

__all__ = [
    "MAX_EVALS",
    "TIME_TOL",
    "MotionCheck",
    "MotionSets",
    "check_motion",
    "chord_meets_moving_box",
    "motion_cuts",
    "motion_push",
    "motion_run",
    "motion_scratch",
    "motion_stack_size",
    "motion_start",
    "motion_verdict",
    "unsafe_box_at",
    "unsafe_box_axis",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
PositionFn = Callable[[float], ArrayLike]

#: defaults of check_motion: shortest piece bisected (s) and most position evaluations
TIME_TOL, MAX_EVALS = 1e-9, 4096
_CLEAR, _POSSIBLE, _CERTAIN = 0, 1, 2
_FULL_SPEED_RTOL = 4.0 * float(np.finfo(float).eps)
# the int state of a check: stack pointer, evaluations, outside X, resolved
_SP, _EVALS, _OUT_X, _RESOLVED = 0, 1, 2, 3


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


@dataclass(frozen=True)
class MotionSets:
    """X, the unsafe boxes and the windows as float64 arrays for the compiled check.

    ``U_box`` (n_unsafe, 3, n): lower, upper (at t_start) and velocity; ``U_t``
    (n_unsafe, 3): t_start, t_end, 1.0 if static; ``W_box`` (n_windows, 2, n): lower, upper;
    ``W_t`` (n_windows, 2): t_start, t_end. :meth:`args` gives them in the order the
    compiled functions take them."""

    X: FloatArray  # (2, n)
    U_box: FloatArray
    U_t: FloatArray
    W_box: FloatArray
    W_t: FloatArray

    @classmethod
    def of(cls, X: Box, unsafe: Sequence[UnsafeBox], windows: Sequence[ReachWindow]) -> MotionSets:
        n = X.lower.size
        U_box = np.empty((len(unsafe), 3, n))
        U_t = np.empty((len(unsafe), 3))
        for j, u in enumerate(unsafe):
            U_box[j] = (u.box.lower, u.box.upper, u.velocity)
            U_t[j] = (u.t_start, u.t_end, 1.0 if u.is_static else 0.0)
        W_box = np.empty((len(windows), 2, n))
        W_t = np.empty((len(windows), 2))
        for k, w in enumerate(windows):
            W_box[k] = (w.box.lower, w.box.upper)
            W_t[k] = (w.t_start, w.t_end)
        return cls(np.array([X.lower, X.upper], dtype=np.float64), U_box, U_t, W_box, W_t)

    def args(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        return self.X, self.U_box, self.U_t, self.W_box, self.W_t


# ---------------------------------------------------------------------------------------------
# one piece: margin and the status of each set
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _chord_meets(
    a: float, b: float, p_a: FloatArray, d: FloatArray, lo: FloatArray, hi: FloatArray,
    vel: FloatArray, m: FloatArray,
) -> bool:
    low, high = -math.inf, math.inf
    for i in range(p_a.size):
        k = d[i] - vel[i]
        for side in range(2):
            # side 0: k tau > lo - m - p_a;  side 1: k tau < hi + m - p_a
            if side == 0:
                c, sgn = lo[i] - m[i] - p_a[i], 1.0
            else:
                c, sgn = hi[i] + m[i] - p_a[i], -1.0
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
    def f(x: Sequence[float]) -> FloatArray:
        return np.asarray(x, dtype=np.float64)

    return bool(_chord_meets(float(a), float(b), f(p_a), f(d), f(lo), f(hi), f(vel), f(m)))


@njit(cache=True, nogil=True)
def _margin(
    h: float, p_a: FloatArray, p_b: FloatArray, V: FloatArray, A: FloatArray, has_A: bool,
    m: FloatArray,
) -> None:
    """m_i = h (V_i^2 - d_i^2) / (2 V_i) (0 where V_i = 0 or the chord is at full speed),
    and at most A_i h^2 / 8 when an acceleration bound A is given."""
    for i in range(p_a.size):
        if h <= 0.0:
            m[i] = 0.0
            continue
        a, b, v = p_a[i], p_b[i], V[i]
        d = (b - a) / h
        # a chord at full speed up to the rounding of b - a is the motion itself (the
        # neglected margin is below h * that rounding, ~1e-15 m): no margin
        if v - abs(d) <= _FULL_SPEED_RTOL * (abs(a) + abs(b)) / h:
            mi = 0.0
        else:
            mi = h * (v * v - d * d) / (2.0 * v)
        if has_A:
            mi = min(mi, 0.125 * A[i] * h * h)
        m[i] = mi


@njit(cache=True, nogil=True)
def _in_closed(p: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    for i in range(p.size):
        if not (lo[i] <= p[i] <= hi[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _hull_inside(
    p_a: FloatArray, p_b: FloatArray, m: FloatArray, lo: FloatArray, hi: FloatArray
) -> bool:
    """Whether the chord's box [min - m, max + m] lies in the closed box [lo, hi]."""
    for i in range(p_a.size):
        if min(p_a[i], p_b[i]) - m[i] < lo[i] or max(p_a[i], p_b[i]) + m[i] > hi[i]:
            return False
    return True


@njit(cache=True, nogil=True)
def unsafe_box_axis(box: FloatArray, ut: FloatArray, t: float, i: int) -> tuple[float, float]:
    """(lower, upper) on axis i of an unsafe box at time t: box + vel (clip(t, t_s, t_e) -
    t_s) (static: the box). ``box`` (3, n): lower, upper, velocity; ``ut``: t_s, t_e, static."""
    if ut[2] != 0.0:
        return box[0, i], box[1, i]
    s = min(max(t, ut[0]), ut[1]) - ut[0]
    return box[0, i] + s * box[2, i], box[1, i] + s * box[2, i]


@njit(cache=True, nogil=True)
def unsafe_box_at(
    box: FloatArray, ut: FloatArray, t: float, lo: FloatArray, hi: FloatArray
) -> None:
    """The unsafe box at time t into lo, hi (:func:`unsafe_box_axis` on every axis)."""
    for i in range(lo.size):
        lo[i], hi[i] = unsafe_box_axis(box, ut, t, i)


@njit(cache=True, nogil=True)
def _box_contains(
    box: FloatArray, ut: FloatArray, p: FloatArray, t: float, work: FloatArray
) -> bool:
    n = p.size
    lo, hi = work[0], work[1]
    unsafe_box_at(box, ut, t, lo, hi)
    for i in range(n):
        if not (lo[i] < p[i] < hi[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _x_status(X: FloatArray, p_a: FloatArray, p_b: FloatArray, m: FloatArray) -> int:
    if not (_in_closed(p_a, X[0], X[1]) and _in_closed(p_b, X[0], X[1])):
        return _CERTAIN
    return _CLEAR if _hull_inside(p_a, p_b, m, X[0], X[1]) else _POSSIBLE


@njit(cache=True, nogil=True)
def _unsafe_status(
    box: FloatArray, ut: FloatArray, a: float, b: float, p_a: FloatArray, p_b: FloatArray,
    m: FloatArray, work: FloatArray,
) -> int:
    """(work (7, n): scratch rows, so that no status allocates)"""
    if _box_contains(box, ut, p_a, a, work) or _box_contains(box, ut, p_b, b, work):
        return _CERTAIN
    h = b - a
    if h <= 0.0:
        return _CLEAR
    n = p_a.size
    lo, hi, d, p_c, zero = work[0], work[1], work[2], work[3], work[4]
    for i in range(n):
        d[i] = (p_b[i] - p_a[i]) / h
        zero[i] = 0.0
    # the box moves at constant velocity between its motion's start and end times: the
    # segments of [a, b] cut at t_s and t_e where inside
    t_s, t_e = min(ut[0], ut[1]), max(ut[0], ut[1])
    in_s, in_e = a < t_s < b, a < t_e < b
    if in_s and in_e:
        ends, ne = (a, t_s, t_e, b), 4
    elif in_s or in_e:
        ends, ne = (a, t_s if in_s else t_e, b, b), 3
    else:
        ends, ne = (a, b, b, b), 2
    any_m = False
    for i in range(n):
        any_m |= m[i] != 0.0
    for q in range(ne - 1):
        c0, c1 = ends[q], ends[q + 1]  # (a homogeneous tuple: indexed at run time)
        moving = ut[2] == 0.0 and ut[0] <= c0 and c1 <= ut[1]
        unsafe_box_at(box, ut, c0, lo, hi)
        for i in range(n):
            p_c[i] = p_a[i] + d[i] * (c0 - a)
        if _chord_meets(c0, c1, p_c, d, lo, hi, box[2] if moving else zero, m):
            return _POSSIBLE if any_m else _CERTAIN
    return _CLEAR


@njit(cache=True, nogil=True)
def _window_status(
    box: FloatArray, wt: FloatArray, a: float, b: float, p_a: FloatArray, p_b: FloatArray,
    m: FloatArray, work: FloatArray,
) -> int:
    """Window on the piece [a, b]: the part [c, e] of the piece inside [t_start, t_end]."""
    lo, hi = box[0], box[1]
    c, e = max(a, wt[0]), min(b, wt[1])
    if c > e:
        return _CLEAR
    if c <= a <= e and not _in_closed(p_a, lo, hi):
        return _CERTAIN
    if c <= b <= e and not _in_closed(p_b, lo, hi):
        return _CERTAIN
    h = b - a
    n = p_a.size
    l_c, l_e = work[5], work[6]
    any_m = False
    for i in range(n):
        di = (p_b[i] - p_a[i]) / h if h > 0.0 else 0.0
        l_c[i] = p_a[i] + di * (c - a)
        l_e[i] = p_a[i] + di * (e - a)
        any_m |= m[i] != 0.0
    if _hull_inside(l_c, l_e, m, lo, hi):
        return _CLEAR
    if not any_m and not (_in_closed(l_c, lo, hi) and _in_closed(l_e, lo, hi)):
        return _CERTAIN
    return _POSSIBLE


# ---------------------------------------------------------------------------------------------
# the check: cuts, stack, the resumable loop
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def motion_cuts(t0: float, t1: float, U_t: FloatArray, W_t: FloatArray, out: FloatArray) -> int:
    """Write [t0, every window and unsafe-motion time strictly inside (t0, t1) sorted, t1]
    into out (size >= 2 + 2 (n_windows + n_unsafe)); returns how many."""
    c = 1
    for k in range(W_t.shape[0] + U_t.shape[0]):
        row = W_t[k] if k < W_t.shape[0] else U_t[k - W_t.shape[0]]
        for q in range(2):
            t = row[q]
            if t0 < t < t1:
                # insertion into the sorted inner times out[1:c], once per value
                j = c
                while j > 1 and out[j - 1] > t:
                    j -= 1
                if j > 1 and out[j - 1] == t:
                    continue
                for r in range(c, j, -1):
                    out[r] = out[r - 1]
                out[j] = t
                c += 1
    out[0] = t0
    out[c] = t1
    return c + 1


@njit(cache=True, nogil=True)
def motion_scratch(n: int, n_unsafe: int, n_windows: int, cap: int) -> tuple[Any, ...]:
    """Buffers of one check (reusable): cuts, pts, stack (cap rows), state, hit_u, miss,
    req, work (8, n) and a position row."""
    C = 2 + 2 * (n_unsafe + n_windows)
    return (
        np.empty(C), np.empty((C, n)), np.empty((cap, 2 + 2 * n)), np.zeros(4, dtype=np.int64),
        np.zeros(n_unsafe, dtype=np.bool_), np.zeros(n_windows, dtype=np.bool_),
        np.empty(2 + 2 * n), np.empty((8, n)), np.empty(n),
    )


@njit(cache=True, nogil=True)
def motion_stack_size(n_pieces: int, t0: float, t1: float, time_tol: float, max_evals: int) -> int:
    """Pieces the stack can hold at once: the first pieces plus one per bisection level
    (a piece shorter than time_tol is never split; at most max_evals splits)."""
    depth = max_evals
    if time_tol > 0.0 and t1 > t0:
        depth = min(max_evals, int(math.log2(max((t1 - t0) / time_tol, 1.0))) + 4)
    return n_pieces + depth + 2


@njit(cache=True, nogil=True)
def motion_start(
    cuts: FloatArray, count: int, pts: FloatArray, stack: FloatArray, state: IntArray,
    hit_u: BoolArray, miss: BoolArray,
) -> None:
    """Begin a check: the pieces between the cuts (positions ``pts`` (len(cuts), n)) on the
    stack stack (cap, 2 + 2 n) rows (a, b, p_a, p_b), the first piece on top; state, hit_u, miss
    cleared (state: stack pointer, evaluations, outside X, resolved)."""
    n = pts.shape[1]
    P = count - 1
    for q in range(P):
        r = P - 1 - q  # reversed: piece 0 is popped first
        stack[q, 0], stack[q, 1] = cuts[r], cuts[r + 1]
        stack[q, 2 : 2 + n] = pts[r]
        stack[q, 2 + n :] = pts[r + 1]
    state[_SP], state[_EVALS], state[_OUT_X], state[_RESOLVED] = P, 0, 0, 1
    hit_u[:] = False
    miss[:] = False


@njit(cache=True, nogil=True)
def motion_run(
    stack: FloatArray, state: IntArray, hit_u: BoolArray, miss: BoolArray, req: FloatArray,
    work: FloatArray,
    X: FloatArray, U_box: FloatArray, U_t: FloatArray, W_box: FloatArray, W_t: FloatArray,
    V: FloatArray, A: FloatArray, has_A: bool, bisect: bool, time_tol: float, max_evals: int,
) -> bool:
    """Process pieces until the stack is empty (False) or a piece needs its midpoint (True:
    req = (a, b, p_a, p_b) of the piece; the caller evaluates y((a + b) / 2) and calls
    :func:`motion_push`). ``bisect`` False: no position (every possible piece counts)."""
    n = V.size
    m, scratch = work[0], work[1:]  # (work (8, n): margin and the statuses' scratch rows)
    while state[_SP] > 0:
        state[_SP] -= 1
        row = stack[state[_SP]]
        a, b = row[0], row[1]
        p_a, p_b = row[2 : 2 + n], row[2 + n :]
        _margin(b - a, p_a, p_b, V, A, has_A, m)
        final = (not bisect) or b - a < time_tol or state[_EVALS] >= max_evals
        # at the resolution limit a piece still possible counts (conservative verdict)
        level = _POSSIBLE if final else _CERTAIN
        open_ = False
        if state[_OUT_X] == 0:
            sx = _x_status(X, p_a, p_b, m)
            state[_OUT_X] = 1 if sx >= level else 0
            open_ |= sx == _POSSIBLE
        for j in range(U_box.shape[0]):
            if not hit_u[j]:
                su = _unsafe_status(U_box[j], U_t[j], a, b, p_a, p_b, m, scratch)
                hit_u[j] = su >= level
                open_ |= su == _POSSIBLE
        for k in range(W_box.shape[0]):
            if not miss[k]:
                sw = _window_status(W_box[k], W_t[k], a, b, p_a, p_b, m, scratch)
                miss[k] = sw >= level
                open_ |= sw == _POSSIBLE
        if not open_:
            continue
        if final:
            state[_RESOLVED] = 0
            continue
        req[:] = row
        return True
    return False


@njit(cache=True, nogil=True)
def motion_push(stack: FloatArray, state: IntArray, req: FloatArray, p_mid: FloatArray) -> None:
    """Split the requested piece at its midpoint (position p_mid): both halves on the stack,
    the first half on top."""
    n = p_mid.size
    a, b = req[0], req[1]
    mid = 0.5 * (a + b)
    state[_EVALS] += 1
    top = state[_SP]
    stack[top, 0], stack[top, 1] = mid, b
    stack[top, 2 : 2 + n] = p_mid
    stack[top, 2 + n :] = req[2 + n :]
    stack[top + 1, 0], stack[top + 1, 1] = a, mid
    stack[top + 1, 2 : 2 + n] = req[2 : 2 + n]
    stack[top + 1, 2 + n :] = p_mid
    state[_SP] = top + 2


def motion_verdict(state: IntArray, hit_u: BoolArray, miss: BoolArray) -> MotionCheck:
    """The :class:`MotionCheck` of a finished check."""
    missed = tuple(int(k) for k in np.flatnonzero(miss))
    return MotionCheck(bool(state[_OUT_X]), bool(hit_u.any()), missed, bool(state[_RESOLVED]))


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
    time_tol: float = TIME_TOL,
    max_evals: int = MAX_EVALS,
) -> MotionCheck:
    """Check the motion on [t0, t1] from p0 = x(t0) to p1 = x(t1) with |x_i_dot| <= V_i.

    ``position(t)`` gives x(t) exactly for t in [t0, t1] and enables bisection; without it
    the verdict rests on the chord and its margin alone (one piece). ``accel_bound``
    (|x_i_ddot| <= A_i, for C^2 motion) tightens the margin to A_i h^2 / 8. See the module
    docstring.
    """
    sets = MotionSets.of(X, unsafe, windows)
    V = np.asarray(speed_bound, dtype=np.float64).reshape(-1)
    n = V.size
    A = np.zeros(n) if accel_bound is None else np.asarray(accel_bound, np.float64).reshape(-1)
    t0, t1 = float(t0), float(t1)

    def at(t: float) -> FloatArray:
        assert position is not None
        return np.asarray(position(t), dtype=np.float64).reshape(n)

    nu, nw = len(unsafe), len(windows)
    cap = motion_stack_size(1 + 2 * (nu + nw), t0, t1, float(time_tol), int(max_evals))
    cuts, pts, stack, state, hit_u, miss, req, work, _ = motion_scratch(n, nu, nw, cap)
    if position is not None:
        count = motion_cuts(t0, t1, sets.U_t, sets.W_t, cuts)
    else:
        count, cuts[0], cuts[1] = 2, t0, t1
    pts[0] = np.asarray(p0, dtype=np.float64).reshape(n)
    pts[count - 1] = np.asarray(p1, dtype=np.float64).reshape(n)
    for q in range(1, count - 1):
        pts[q] = at(float(cuts[q]))
    motion_start(cuts, count, pts, stack, state, hit_u, miss)
    args = (*sets.args(), V, A, accel_bound is not None, position is not None,
            float(time_tol), int(max_evals))
    while motion_run(stack, state, hit_u, miss, req, work, *args):
        motion_push(stack, state, req, at(0.5 * (req[0] + req[1])))
    return motion_verdict(state, hit_u, miss)
