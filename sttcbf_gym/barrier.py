"""The STT time-varying control barrier function b(t, x) (paper, eq. (7)) and its derivatives.

With the tube centre c_i(t) = (gamma_upper_i + gamma_lower_i) / 2 and half-width
r_i(t) = (gamma_upper_i - gamma_lower_i) / 2, the normalized error (paper, eq. (6)) is
e_i = (x_i - c_i) / r_i and

    b(t, x) = 1 - (1 / a1) ln( sum_i exp(a1 e_i tanh(a2 e_i)) ),      a1, a2 > 0.

Write z_i = phi(e_i) = e_i tanh(a2 e_i) and w = softmax(a1 z). Then (docs/theory.md §2)

    db/de_i       = -w_i phi'(e_i),
    d2b/de_i de_j = -w_i phi''(e_i) delta_ij - a1 phi'(e_i) phi'(e_j) (w_i delta_ij - w_i w_j),
    phi'(e)  = tanh(a2 e) + a2 e sech^2(a2 e),
    phi''(e) = 2 a2 sech^2(a2 e) (1 - a2 e tanh(a2 e)),

and the chain rule through e(t, x) gives b_x, b_t, b_xx, b_tx, b_tt exactly. The log-sum-exp
is evaluated with its maximum factored out, so large a1 or large errors do not overflow.

Parameter validity (docs/theory.md §3; the paper's "b >= 0 iff |e_i| < 1" holds only
in one direction): the 0-superlevel set C(t) is non-empty iff a1 > ln n, and C(t) lies inside
the tube box iff tanh(a2) > ln(exp(a1) - (n - 1)) / a1. :func:`validate_parameters` checks both
and raises ``ValueError`` stating the bound that failed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.tube_eval import tube_eval

if TYPE_CHECKING:
    from sttcbf_gym.tube import Tube

__all__ = [
    "BarrierDerivatives",
    "STTBarrier",
    "b_of_error",
    "barrier_at",
    "barrier_of_error",
    "initial_radius",
    "inner_box_radius",
    "min_a2",
    "phi",
    "phi_inverse",
    "phi_prime_sup",
    "phi_second_sup",
    "validate_parameters",
]

FloatArray = NDArray[np.float64]
F1 = NDArray[np.float64]  # (annotations of the compiled functions: numba types at the call)
F2 = NDArray[np.float64]
F3 = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# the compiled formulas (the only place b and its derivatives are written; docs/theory.md §2)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def b_of_error(e: F1, a1: float, a2: float, order: int, de: F1, dee: F2, tmp: F2) -> float:
    """b(e) of one normalized error e (n,); order >= 1 fills db/de into ``de``, order 2 also
    d2b/de2 into ``dee`` (n, n); ``tmp`` is scratch (2, n). The log-sum-exp is taken with its
    maximum factored out.

    tanh(x) is taken as sign(x) (1 - E) / (1 + E), E = exp(-2 |x|): exact to about 1e-16
    absolutely (b needs no more; its relative error near x = 0 does not enter b or its
    derivatives), and one exp costs a third of libm's tanh (its expm1), which a profile of the
    shield core showed as its largest single cost."""
    n = e.size
    th, ez = tmp[0], tmp[1]
    zm = -np.inf
    for i in range(n):
        x = a2 * e[i]
        E = math.exp(-2.0 * abs(x))
        th[i] = math.copysign((1.0 - E) / (1.0 + E), x)
        ez[i] = a1 * e[i] * th[i]  # z_i, then exp(z_i - z_max)
        zm = max(zm, ez[i])
    s = 0.0
    for i in range(n):
        d = ez[i] - zm
        ez[i] = 1.0 if d == 0.0 else math.exp(d)  # (exp(0) = 1 exactly: one call fewer)
        s += ez[i]
    b = 1.0 - (zm + np.log(s)) / a1
    if order == 0:
        return b
    for i in range(n):
        w = ez[i] / s
        sech2 = 1.0 - th[i] * th[i]
        dphi = th[i] + a2 * e[i] * sech2
        de[i] = -w * dphi
        if order == 2:
            dee[i, i] = -w * 2.0 * a2 * sech2 * (1.0 - a2 * e[i] * th[i]) - a1 * w * dphi * dphi
    if order == 2:
        # off-diagonal (and the rank-one part of the diagonal): a1 (w_i phi'_i)(w_j phi'_j)
        for i in range(n):
            for j in range(n):
                dee[i, j] = (dee[i, j] if i == j else 0.0) + a1 * de[i] * de[j]
    return b


@njit(cache=True, nogil=True, inline="always")
def barrier_at(gam: F2, y: F1, a1: float, a2: float, order: int, work: F2,
               b_x: F1, b_xx: F2, b_tx: F1) -> tuple[float, float, float]:  # fmt: skip
    """(b, b_t, b_tt) at (t, y) from the tube values ``gam`` (order + 1, 2n) at t
    (:func:`sttcbf_gym.tube_eval.tube_eval`); fills b_x (n,) for order >= 1 and b_xx (n, n),
    b_tx (n,) for order 2. ``work`` is scratch of shape (6, n) (docs/theory.md §2.3, §4.2).

    With e_i = (y_i - c_i) / r_i: b_x = b_e / r, b_t = b_e . e_t, e_t = -(c_dot + e r_dot) / r,
    b_xx = b_ee / (r r^T), b_tx_i = (b_ee e_t)_i / r_i - b_e_i r_dot_i / r_i^2,
    b_tt = e_t^T b_ee e_t + b_e . e_tt, e_tt = -(c_ddot + e r_ddot) / r - 2 e_t r_dot / r.
    """
    n = y.size
    e, de, e_t, inv_r = work[0], work[1], work[2], work[3]
    for i in range(n):
        lo, hi = gam[0, i], gam[0, n + i]
        r = 0.5 * (hi - lo)  # (the operations of Tube.center_radius: the same bits)
        inv_r[i] = 1.0 / r
        e[i] = (y[i] - 0.5 * (hi + lo)) / r
    b = b_of_error(e, a1, a2, order, de, b_xx, work[4:6])
    if order == 0:
        return b, 0.0, 0.0
    b_t = 0.0
    for i in range(n):
        cd = 0.5 * (gam[1, n + i] + gam[1, i])
        rd = 0.5 * (gam[1, n + i] - gam[1, i])
        e_t[i] = -(cd + e[i] * rd) * inv_r[i]
        b_x[i] = de[i] * inv_r[i]
        b_t += de[i] * e_t[i]
    if order == 1:
        return b, b_t, 0.0
    he_t = work[4]
    b_tt = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += b_xx[i, j] * e_t[j]
        he_t[i] = acc
        rd = 0.5 * (gam[1, n + i] - gam[1, i])
        cdd = 0.5 * (gam[2, n + i] + gam[2, i])
        rdd = 0.5 * (gam[2, n + i] - gam[2, i])
        b_tx[i] = acc * inv_r[i] - de[i] * rd * inv_r[i] * inv_r[i]
        e_tt = -(cdd + e[i] * rdd) * inv_r[i] - 2.0 * e_t[i] * rd * inv_r[i]
        b_tt += e_t[i] * acc + de[i] * e_tt
    for i in range(n):  # b_ee -> b_xx in place (b_ee was needed above)
        for j in range(n):
            b_xx[i, j] *= inv_r[i] * inv_r[j]
    return b, b_t, b_tt


@njit(cache=True, nogil=True)
def barrier_rows(starts: F1, taylor: F3, n_spans: int, t_c: float, ts: F1, ys: F2,
                 a1: float, a2: float, order: int, b: F1, b_t: F1, b_tt: F1, b_x: F2,
                 b_xx: F3, b_tx: F2, e_out: F2) -> None:  # fmt: skip
    """:func:`barrier_at` for every row (ts[k], ys[k]) of a batch (the numpy API's engine)."""
    n = ys.shape[1]
    gam = np.empty((3, 2 * n))
    work = np.empty((6, n))
    for k in range(ts.size):
        tube_eval(starts, taylor, n_spans, t_c, ts[k], order, gam)
        b[k], b_t[k], b_tt[k] = barrier_at(gam, ys[k], a1, a2, order, work, b_x[k], b_xx[k],
                                           b_tx[k])  # fmt: skip
        e_out[k] = work[0]


@njit(cache=True, nogil=True)
def b_of_error_rows(es: F2, a1: float, a2: float, order: int, b: F1, de: F2, dee: F3) -> None:
    """:func:`b_of_error` for every row of ``es`` (the numpy API's engine)."""
    tmp = np.empty((2, es.shape[1]))
    for k in range(es.shape[0]):
        b[k] = b_of_error(es[k], a1, a2, order, de[k], dee[k], tmp)


def _log_gap(a1: float, n: int) -> float:
    """ln(1 - ln(exp(a1) - (n - 1)) / a1) for a1 > ln n, without overflow or cancellation.

    1 - ln(e^a1 - (n - 1)) / a1 = -log1p(-q) / a1 with q = (n - 1) e^(-a1) in [0, 1).
    """
    if n == 1:
        return -math.inf
    lq = math.log(n - 1) - a1
    q = math.exp(lq)
    ratio = -math.log1p(-q) / q if q > 0.0 else 1.0
    return lq + math.log(ratio) - math.log(a1)


def _log_one_minus_tanh(a2: float) -> float:
    """ln(1 - tanh(a2)) = ln 2 - 2 a2 - ln(1 + e^(-2 a2)), accurate for large a2."""
    return math.log(2.0) - 2.0 * a2 - math.log1p(math.exp(-2.0 * a2))


def min_a2(a1: float, n: int) -> float:
    """Smallest a2 (exclusive) for which C(t) lies inside the tube, given a1 > ln n."""
    if not a1 > math.log(n):
        return math.inf
    lg = _log_gap(a1, n)  # tanh(a2) > 1 - g, g = e^lg: a2 > atanh(1 - g) = ln((2 - g) / g) / 2
    if lg == -math.inf:
        return math.inf
    return 0.5 * (math.log(2.0 - math.exp(lg)) - lg)


def validate_parameters(a1: float, a2: float, n: int) -> None:
    """Raise ``ValueError`` unless (a1, a2) give a non-empty C(t) inside the tube for dim n."""
    if not (isinstance(n, int | np.integer) and n >= 1):
        raise ValueError(f"dimension n must be a positive integer, got {n!r}")
    for name, v in (("a1", a1), ("a2", a2)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be a finite positive number, got {v!r}")
    if not a1 > math.log(n):
        raise ValueError(
            f"a1 = {a1} must exceed ln(n) = {math.log(n):.6g} for n = {n}: "
            "otherwise b < 0 everywhere and C(t) is empty"
        )
    # tanh(a2) > bound, compared as ln(1 - tanh(a2)) < ln(1 - bound): exp(a1) overflows for
    # a1 > 709 and both sides round to 1 long before that.
    lg = _log_gap(a1, n)
    if not _log_one_minus_tanh(a2) < lg:
        bound = 1.0 - math.exp(lg)
        raise ValueError(
            f"a2 = {a2} is too small for a1 = {a1}, n = {n}: C(t) leaves the tube unless "
            f"tanh(a2) > ln(exp(a1) - (n - 1)) / a1 = {bound:.6g}, i.e. a2 > {min_a2(a1, n):.6g}"
        )


def phi(e: float, a2: float) -> float:
    """phi(e) = e tanh(a2 e), the shaping of one normalized error in b (module docstring).

    The scalar form the radii below invert; :func:`b_of_error` evaluates the same phi with its
    derivatives through one exp (docs/theory.md §2)."""
    return e * math.tanh(a2 * e)


def phi_inverse(a2: float, target: float) -> tuple[float, float]:
    """A bracket (lo, hi), hi - lo <= 2^-80, of the rho in [0, 1] with phi(rho) = target:
    phi(lo) <= target < phi(hi) (phi increases on [0, inf)); (1, 1) if phi(1) <= target."""
    lo, hi = 0.0, 1.0
    if phi(hi, a2) <= target:
        return 1.0, 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if phi(mid, a2) <= target else (lo, mid)
    return lo, hi


def inner_box_radius(a1: float, a2: float, n: int, level: float = 0.0) -> float:
    """Largest rho with b >= level whenever every |e_i| <= rho.

    On the cube |e_i| <= rho the minimum of b is at the corners (phi is increasing in |e|),
    where b = 1 - ln(n)/a1 - phi(rho): rho is :func:`phi_inverse` of 1 - ln(n)/a1 - level, from
    below.
    """
    target = 1.0 - math.log(n) / a1 - level
    if target <= 0.0:
        raise ValueError(f"level {level} is not below the maximum of b, {1 - math.log(n) / a1}")
    return phi_inverse(a2, target)[0]


def barrier_of_error(
    e: ArrayLike, a1: float, a2: float, order: int = 0
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """b as a function of the normalized error e (last axis = n), through :func:`b_of_error`.

    Returns ``(b, db_de, d2b_de2)``; the derivatives are ``None`` below the requested order.
    """
    e = np.asarray(e, dtype=np.float64)
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order}")
    n = e.shape[-1]
    flat = np.ascontiguousarray(e.reshape(-1, n))
    k = flat.shape[0]
    b = np.empty(k)
    de = np.empty((k, n))
    dee = np.empty((k, n, n) if order == 2 else (k, 1, 1))
    b_of_error_rows(flat, float(a1), float(a2), order, b, de, dee)
    lead = e.shape[:-1]
    return (
        b.reshape(lead),
        de.reshape(e.shape) if order >= 1 else None,
        dee.reshape((*e.shape, n)) if order == 2 else None,
    )


@dataclass(frozen=True)
class BarrierDerivatives:
    """b and its partial derivatives at a batch of (t, x); leading axes are the batch."""

    b: FloatArray  # (...)
    b_x: FloatArray  # (..., n)
    b_t: FloatArray  # (...)
    b_xx: FloatArray | None  # (..., n, n)
    b_tx: FloatArray | None  # (..., n)
    b_tt: FloatArray | None  # (...)
    e: FloatArray  # (..., n) normalized error


class STTBarrier:
    """b(t, x) of paper eq. (7) built on a :class:`~sttcbf_gym.tube.Tube`."""

    def __init__(self, tube: Tube, a1: float = 2.0, a2: float = 2.0) -> None:
        validate_parameters(a1, a2, tube.n)
        self.tube = tube
        self.a1 = float(a1)
        self.a2 = float(a2)
        self.n = tube.n

    def error(self, t: ArrayLike, x: ArrayLike) -> FloatArray:
        return self._rows(t, x, 0).e

    def value(self, t: ArrayLike, x: ArrayLike) -> FloatArray:
        """b(t, x); t broadcasts against the batch axes of x (last axis of x = n)."""
        return self._rows(t, x, 0).b

    def derivatives(self, t: ArrayLike, x: ArrayLike, order: int = 1) -> BarrierDerivatives:
        """b with first (order=1) or also second (order=2) partial derivatives in (t, x)."""
        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {order}")
        return self._rows(t, x, order)

    def _rows(self, t: ArrayLike, x: ArrayLike, order: int) -> BarrierDerivatives:
        """Broadcast (t, x) to rows and run :func:`barrier_rows` on them."""
        n = self.n
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape[-1:] != (n,):
            raise ValueError(f"x must have last axis of length n = {n}, got shape {xa.shape}")
        ta = np.asarray(t, dtype=np.float64)
        lead = np.broadcast_shapes(ta.shape, xa.shape[:-1])
        ts = np.ascontiguousarray(np.broadcast_to(ta, lead).reshape(-1))
        ys = np.ascontiguousarray(np.broadcast_to(xa, (*lead, n)).reshape(-1, n))
        k = ts.size
        b, b_t, b_tt = np.empty(k), np.empty(k), np.empty(k)
        b_x, b_tx, e = np.zeros((k, n)), np.zeros((k, n)), np.empty((k, n))
        b_xx = np.zeros((k, n, n))
        tb = self.tube
        barrier_rows(tb.span_starts, tb.span_taylor, tb.n_spans, tb.t_c, ts, ys, self.a1,
                     self.a2, order, b, b_t, b_tt, b_x, b_xx, b_tx, e)  # fmt: skip
        second = order == 2
        return BarrierDerivatives(
            b.reshape(lead), b_x.reshape((*lead, n)), b_t.reshape(lead),
            b_xx.reshape((*lead, n, n)) if second else None,
            b_tx.reshape((*lead, n)) if second else None,
            b_tt.reshape(lead) if second else None, e.reshape((*lead, n)),
        )  # fmt: skip


# --------------------------------------------------------------------------------------------
# bounds of the barrier: L = sup |phi'|, H's phi'' part (docs/theory.md §2) and the initial
# radius rho_0 (docs/theory.md §3)
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def phi_prime_sup(a2: float) -> float:
    """sup over e of |phi'(e)|, phi(e) = e tanh(a2 e) (attained at a finite e, limit 1)."""
    # scipy only for this one-off maximization (cached per a2): importing the barrier stays light
    from scipy.optimize import minimize_scalar

    def neg(e: float) -> float:
        th = math.tanh(a2 * e)
        return -(th + a2 * e * (1.0 - th * th))

    res = minimize_scalar(neg, bounds=(0.0, 5.0 / a2), method="bounded", options={"xatol": 1e-12})
    # phi' is smooth with a single interior maximum; a relative safety factor covers the
    # optimizer's tolerance so that L stays an upper bound.
    return max(1.0, -float(res.fun)) * (1.0 + 1e-6)


@functools.lru_cache(maxsize=64)
def phi_second_sup(a2: float) -> float:
    """sup over e of |phi''(e)| = |2 a2 sech^2(a2 e) (1 - a2 e tanh(a2 e))| (it is 2 a2, at 0)."""
    grid = np.linspace(0.0, 20.0 / a2, 200001)
    th = np.tanh(a2 * grid)
    vals = np.abs(2.0 * a2 * (1.0 - th * th) * (1.0 - a2 * grid * th))
    # the maximum is at e = 0 (value 2 a2); the grid guards against a larger side lobe
    return float(max(2.0 * a2, vals.max())) * (1.0 + 1e-6)


def initial_radius(a1: float, a2: float, n: int, initial_barrier: float = 0.25) -> float:
    """rho_0 of the x0 condition: |e_i(0, x0)| <= rho_0 gives b(0, x0) >= initial_barrier max b."""
    return inner_box_radius(a1, a2, n, level=initial_barrier * (1.0 - math.log(n) / a1))
