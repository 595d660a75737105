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

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from sttcbf_gym.tube import Tube

__all__ = [
    "BarrierDerivatives",
    "STTBarrier",
    "barrier_of_error",
    "inner_box_radius",
    "min_a2",
    "validate_parameters",
]

FloatArray = NDArray[np.float64]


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


def inner_box_radius(a1: float, a2: float, n: int, level: float = 0.0) -> float:
    """Largest rho with b >= level whenever every |e_i| <= rho.

    On the cube |e_i| <= rho the minimum of b is at the corners (phi is increasing in |e|),
    where b = 1 - ln(n)/a1 - rho tanh(a2 rho). Solved by bisection (monotone in rho).
    """
    target = 1.0 - math.log(n) / a1 - level
    if target <= 0.0:
        raise ValueError(f"level {level} is not below the maximum of b, {1 - math.log(n) / a1}")
    lo, hi = 0.0, 1.0
    if hi * math.tanh(a2 * hi) <= target:
        return 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if mid * math.tanh(a2 * mid) <= target:
            lo = mid
        else:
            hi = mid
    return lo


def barrier_of_error(
    e: ArrayLike, a1: float, a2: float, order: int = 0
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """b as a function of the normalized error e (last axis = n).

    Returns ``(b, db_de, d2b_de2)``; the derivatives are ``None`` below the requested order.
    """
    e = np.asarray(e, dtype=np.float64)
    th = np.tanh(a2 * e)
    z = a1 * e * th
    m = np.max(z, axis=-1, keepdims=True)
    ez = np.exp(z - m)
    s = np.sum(ez, axis=-1, keepdims=True)
    b = 1.0 - (m[..., 0] + np.log(s[..., 0])) / a1
    if order == 0:
        return b, None, None
    w = ez / s
    sech2 = 1.0 - th * th
    dphi = th + a2 * e * sech2
    db = -w * dphi
    if order == 1:
        return b, db, None
    ddphi = 2.0 * a2 * sech2 * (1.0 - a2 * e * th)
    wd = w * dphi
    hess = a1 * wd[..., :, None] * wd[..., None, :]
    diag = -w * ddphi - a1 * w * dphi * dphi
    idx = np.arange(e.shape[-1])
    hess[..., idx, idx] += diag
    return b, db, hess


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
        c, r = self.tube.center_radius(t, order=0)[:2]
        return (np.asarray(x, dtype=np.float64) - c) / r

    def value(self, t: ArrayLike, x: ArrayLike) -> FloatArray:
        """b(t, x); t broadcasts against the batch axes of x (last axis of x = n)."""
        return barrier_of_error(self.error(t, x), self.a1, self.a2)[0]

    def derivatives(self, t: ArrayLike, x: ArrayLike, order: int = 1) -> BarrierDerivatives:
        """b with first (order=1) or also second (order=2) partial derivatives in (t, x)."""
        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {order}")
        x = np.asarray(x, dtype=np.float64)
        c, r, cd, rd, cdd, rdd = self.tube.center_radius(t, order=order)
        inv_r = 1.0 / r
        e = (x - c) * inv_r
        b, db, hess = barrier_of_error(e, self.a1, self.a2, order=order)
        assert db is not None
        e_t = -(cd + e * rd) * inv_r  # partial t of e_i
        b_x = db * inv_r
        b_t = np.sum(db * e_t, axis=-1)
        if order == 1:
            return BarrierDerivatives(b, b_x, b_t, None, None, None, e)
        assert hess is not None and cdd is not None and rdd is not None
        b_xx = hess * inv_r[..., :, None] * inv_r[..., None, :]
        # d/dt (db/de_i / r_i) = (sum_j H_ij e_t_j) / r_i - db_i rdot_i / r_i^2
        he_t = np.einsum("...ij,...j->...i", hess, e_t)
        b_tx = he_t * inv_r - db * rd * inv_r * inv_r
        e_tt = -(cdd + e * rdd) * inv_r - 2.0 * e_t * rd * inv_r
        b_tt = np.sum(e_t * he_t, axis=-1) + np.sum(db * e_tt, axis=-1)
        return BarrierDerivatives(b, b_x, b_t, b_xx, b_tx, b_tt, e)


# --------------------------------------------------------------------------------------------
# bounds of the barrier: L = sup |phi'|, H's phi'' part (docs/theory.md §2) and the initial
# radius rho_0 (docs/theory.md §3)
# --------------------------------------------------------------------------------------------
# functools is imported here, with the bounds that use it, so that this section is one
# block; hoist it into the imports above when the top of the module next changes
import functools  # noqa: E402

__all__ += ["initial_radius", "phi_prime_sup", "phi_second_sup"]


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
