"""The one tube evaluator: span-wise cubic polynomials of gamma = (gamma_lower, gamma_upper).

A :class:`~sttcbf_gym.tube.Tube` is a clamped cubic B-spline on K knot spans. On span s,
starting at ``starts[s]``, every column of gamma is the cubic

    gamma(t) = a0 + a1 u + a2 u^2 + a3 u^3,     u = t - starts[s],

with ``taylor[s] = (a0, a1, a2, a3)`` (shape (4, 2n); columns 0..n-1 gamma_lower, n..2n-1
gamma_upper), built once per tube from scipy's B-spline (docs/theory.md §1). Outside
[0, t_c] the tube is held at its end value with zero derivatives (not certified there).

These compiled functions are the only place where the tube is evaluated: the
:class:`~sttcbf_gym.tube.Tube` methods, the barrier, the shield core and the environments all
call them (numba, ``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["span_at", "tube_eval", "tube_eval_many", "tube_values"]

F1 = NDArray[np.float64]  # (annotations only: numba types the arguments at the call)
F2 = NDArray[np.float64]
F3 = NDArray[np.float64]


@njit(cache=True, nogil=True, inline="always")
def span_at(starts: F1, n_spans: int, t_c: float, t: float) -> tuple[int, float, bool]:
    """(span s, offset u = t - starts[s], inside [0, t_c]) of time t (clamped to [0, t_c])."""
    if t <= 0.0:
        return 0, 0.0, t == 0.0
    if t >= t_c:
        s = n_spans - 1
        return s, t_c - starts[s], t == t_c
    lo, hi = 0, n_spans - 1  # largest s with starts[s] <= t (binary search)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if starts[mid] <= t:
            lo = mid
        else:
            hi = mid - 1
    return lo, t - starts[lo], True


@njit(cache=True, nogil=True, inline="always")
def tube_eval(starts: F1, taylor: F3, n_spans: int, t_c: float, t: float, order: int,
              out: F2) -> None:  # fmt: skip
    """gamma and its first ``order`` derivatives at t into ``out[0..order]`` (each (2n,)).

    The derivatives are zero outside [0, t_c] (the held tube)."""
    s, u, inside = span_at(starts, n_spans, t_c, t)
    a = taylor[s]
    for j in range(a.shape[1]):
        a0, a1, a2, a3 = a[0, j], a[1, j], a[2, j], a[3, j]
        out[0, j] = a0 + u * (a1 + u * (a2 + u * a3))
        if order >= 1:
            out[1, j] = a1 + u * (2.0 * a2 + 3.0 * u * a3) if inside else 0.0
        if order >= 2:
            out[2, j] = 2.0 * a2 + 6.0 * u * a3 if inside else 0.0


@njit(cache=True, nogil=True)
def tube_values(starts: F1, taylor: F3, n_spans: int, t_c: float, ts: F1, out: F2) -> None:
    """gamma at each instant of ``ts`` into the rows of ``out`` ((len(ts), 2n))."""
    for k in range(ts.size):
        s, u, _ = span_at(starts, n_spans, t_c, ts[k])
        a = taylor[s]
        for j in range(a.shape[1]):
            out[k, j] = a[0, j] + u * (a[1, j] + u * (a[2, j] + u * a[3, j]))


@njit(cache=True, nogil=True)
def tube_eval_many(starts: F1, taylor: F3, n_spans: int, t_c: float, ts: F1, order: int,
                   out: F3) -> None:  # fmt: skip
    """:func:`tube_eval` at each instant of ``ts``: ``out[k, q]`` is the q-th derivative at
    ``ts[k]`` (out has shape (len(ts), order + 1, 2n))."""
    for k in range(ts.size):
        tube_eval(starts, taylor, n_spans, t_c, ts[k], order, out[k])
