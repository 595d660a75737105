r"""The one-row-plus-box QP that the STT-CBF shield solves at every control step.

The paper's controller (eq. (8), ``\label{eq:QP}`` of the STT-CBF paper) is

.. math::

    \min_u\; u^T K u \quad\text{s.t.}\quad
    -\mathcal{L}_g b(t,x)\, u \le \mathcal{L}_f b(t,x) + \partial_t b(t,x) + \alpha(b(t,x)).

The shield uses it as a *filter* around a reference input ``u_ref`` (the policy's action), adds the
physical input bounds, and, so that it always has an answer, a quadratically penalised slack.
With ``a = L_g b`` (the row) and ``beta = -(L_f b + b_t + alpha(b))`` the problem solved here is,
for ``u`` in ``R^m``,

.. math::

    \min_{u, s}\; \tfrac12 (u - u_{ref})^T K (u - u_{ref}) + \tfrac12 \rho s^2
    \quad\text{s.t.}\quad a^T u + s \ge \beta,\; s \ge 0,\; lo \le u \le hi,

with ``K`` symmetric positive definite. ``rho = inf`` is the *hard* problem (``s = 0``); with
``u_ref = 0`` it is exactly eq. (8) plus the box.

Policy ("hard first"): hard feasibility is decided exactly,
``max_{lo<=u<=hi} a^T u = sum_j max(a_j lo_j, a_j hi_j) >= beta`` (:func:`hard_feasible`).
If the hard row is feasible the hard QP is solved (``status="optimal"``, ``slack=0``);
otherwise the slack QP with finite ``rho`` is solved (``status="relaxed"``, ``slack>0``).
``status="failed"`` is only reported by the iterative back-ends when the solver did not converge.

Back-ends, all with the :class:`RowBoxSolver` interface::

    solver = make_backend("fast", K, 1e6, lo=u_min, hi=u_max)       # built once per shield
    res = solver.solve(u_ref, a, beta)                               # every control step
    res = solver.solve(u_ref, a, beta, lo, hi)                       # or with per-call bounds

* ``"fast"`` (:class:`FastRowBoxQP`, :func:`solve_row_box`): exact, for diagonal ``K`` only.
  With ``lam`` the multiplier of the row, the KKT conditions give
  ``u(lam) = clip(u_ref + lam a / k, lo, hi)`` and ``s = lam / rho``; the map
  ``g(lam) = a^T u(lam) + lam / rho`` is piecewise linear and nondecreasing, so the root of
  ``g(lam) = beta`` is found exactly from the breakpoints (where a component reaches a bound) and
  a single linear interpolation, with no tolerance loop. Pure-Python floats for small ``m``
  (a few microseconds), numpy for large ``m``; :func:`solve_row_box_batch` is the
  ``(N, m)`` vectorised version.
* ``"proxsuite"`` (:class:`ProxsuiteRowBoxQP`): persistent ``proxsuite.proxqp.dense.QP`` objects,
  warm-started, for any symmetric PD ``K``. The hard QP has ``m`` variables, one row and native
  box constraints. The slack QP is solved with the slack eliminated (``m`` variables, box only,
  Hessian ``K + rho a a^T``; exact because the row is active at every box point when the hard row
  is infeasible): in the ``(u, s)`` form with ``rho = 1e6`` proxsuite often runs to
  ``max_iter``. Configured with ``check_duality_gap=True`` and tight tolerances
  (:data:`PROXSUITE_EXACT_SETTINGS`): with proxsuite's defaults it reports ``SOLVED`` while
  missing the optimum on a large fraction of these problems. A warm-started solve that stalls
  is redone cold on a fresh object.
* ``"qpsolvers:<solver>"`` (:class:`QpsolversRowBoxQP`): any solver installed for
  ``qpsolvers`` (``daqp``, ``proxqp``, ...), through ``qpsolvers.solve_problem`` (slack
  eliminated in the same way).

``K`` and ``rho`` are fixed at construction (the shield's weight matrix does not change), which
lets the fast back-end extract the diagonal once and the iterative back-ends build their QP data
once. ``lo``/``hi`` may be fixed at construction (validated once) or passed per call.
Construction validates everything (:func:`validate_qp_inputs`); the per-call path only checks
sizes and finiteness (a NaN anywhere raises ``ValueError``). Rows of extreme scale
(``max |a_j|`` outside ``[2^-64, 2^64]``) are rescaled exactly by a power of two first.

Measured medians at ``m = 3`` (CPython 3.11, a shared 2-core machine; mix of inactive, active,
saturated and infeasible rows): ``"fast"`` 4 us, ``"proxsuite"`` 30-40 us (fewer iterations on
the shield's slowly varying rows), ``"qpsolvers:daqp"`` 25 us, ``"qpsolvers:proxqp"`` 75 us;
:func:`solve_row_box_batch` 0.15-0.45 us per row at ``N = 4096``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_RHO",
    "PROXSUITE_EXACT_SETTINGS",
    "FastRowBoxQP",
    "ProxsuiteRowBoxQP",
    "QPResult",
    "QpsolversRowBoxQP",
    "RowBoxSolver",
    "Status",
    "hard_feasible",
    "make_backend",
    "max_row_value",
    "row_box_objective",
    "row_map",
    "solve_row_box",
    "solve_row_box_batch",
    "u_of_multiplier",
    "validate_qp_inputs",
]

FloatArray = NDArray[np.float64]
F1 = NDArray[np.float64]  # (annotations of the compiled functions)
F2 = NDArray[np.float64]
B1 = NDArray[np.bool_]
Status = Literal["optimal", "relaxed", "failed"]

DEFAULT_RHO: float = 1e6
"""Default slack penalty of the relaxed problem."""

PROXSUITE_EXACT_SETTINGS: Mapping[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-13,
    "check_duality_gap": True,
    "eps_duality_gap_abs": 1e-9,
    "eps_duality_gap_rel": 1e-13,
    "eps_primal_inf": 1e-12,
    "eps_dual_inf": 1e-12,
    "preconditioner_max_iter": 3,
}
"""proxsuite settings under which the dense solver returns the optimum of these QPs.

``check_duality_gap`` is what removes the wrong ``SOLVED`` answers. The small relative
tolerances are needed too: the slack QP's multipliers are of order ``rho * s`` (about 1e7 for
``rho = 1e6``), where purely absolute 1e-9 tolerances are below rounding and the solver runs to
``max_iter``. The infeasibility thresholds are tiny because feasibility is decided exactly
before the solve (the hard QP is only solved when feasible; the slack QP always is): with the
default 1e-4, warm-started solves occasionally stop with a false ``PROXQP_PRIMAL_INFEASIBLE``.
Three equilibration passes instead of ten: the preconditioner is recomputed at every update
(see ``update_preconditioner`` of :class:`ProxsuiteRowBoxQP`), which then costs about 10 us
instead of 18 us, with the same answers on the test problems."""



@dataclass(frozen=True, slots=True)
class QPResult:
    """Solution of the row-plus-box QP.

    Attributes:
        u: the input, shape ``(m,)``, always inside ``[lo, hi]``.
        slack: ``s >= 0``; ``0.0`` unless ``status == "relaxed"``.
        status: ``"optimal"`` (hard QP solved), ``"relaxed"`` (hard row infeasible over the box,
            slack QP solved) or ``"failed"`` (an iterative solver did not converge; ``u`` is its
            last iterate clipped to the box, or ``u_ref`` clipped if it returned nothing).
        active: whether the row is active (its multiplier is positive).
        iterations: solver iterations, ``None`` for the exact fast path or when unknown.
        backend: name of the back-end that produced the result.
        multiplier: the row's Lagrange multiplier ``lam >= 0`` (convention
            ``K (u - u_ref) = lam a + box terms``; ``nan`` if unavailable).
    """

    u: FloatArray
    slack: float
    status: Status
    active: bool
    iterations: int | None
    backend: str
    multiplier: float = math.nan


@runtime_checkable
class RowBoxSolver(Protocol):
    """Common interface of the back-ends (see :func:`make_backend`)."""

    name: str
    m: int
    rho: float

    def solve(
        self,
        u_ref: ArrayLike,
        a: ArrayLike,
        beta: float,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
    ) -> QPResult:
        """Solve the QP (hard first, slack QP if the hard row is infeasible)."""
        ...


# --------------------------------------------------------------------------------------------
# validation and small helpers


def _vector(x: ArrayLike, name: str, m: int | None = None) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D vector, got shape {arr.shape}")
    if m is not None and arr.shape[0] != m:
        raise ValueError(f"{name} must have length {m}, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def _weight_matrix(K: ArrayLike) -> FloatArray:
    """K as an (m, m) matrix; a 1-D K is read as the diagonal."""
    Km = np.asarray(K, dtype=np.float64)
    if Km.ndim == 1:
        Km = np.diag(Km)
    if Km.ndim != 2 or Km.shape[0] != Km.shape[1] or Km.shape[0] == 0:
        raise ValueError(f"K must be a square (m, m) matrix or a diagonal vector, got {Km.shape}")
    return Km


def validate_qp_inputs(
    K: ArrayLike,
    lo: ArrayLike | None = None,
    hi: ArrayLike | None = None,
    rho: float = DEFAULT_RHO,
    *,
    u_ref: ArrayLike | None = None,
    a: ArrayLike | None = None,
    beta: float | None = None,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Validate the data of the QP (eq. (8) of the paper, plus box and slack); raise ValueError.

    Checks that ``K`` (an ``(m, m)`` matrix, or a vector read as its diagonal) is finite,
    symmetric and positive definite; that ``lo`` and ``hi`` are finite with ``lo < hi``
    component-wise; that ``rho > 0`` (``inf`` allowed); and, if given, that ``u_ref``, ``a``
    and ``beta`` are finite and of length ``m``.

    Returns:
        ``(K, lo, hi)`` as float arrays (``K`` as a full matrix; ``lo``/``hi`` ``None`` if not
        given).
    """
    Km = _weight_matrix(K)
    m = Km.shape[0]
    if not np.all(np.isfinite(Km)):
        raise ValueError("K must be finite")
    if not np.allclose(Km, Km.T, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(Km)))):
        raise ValueError("K must be symmetric")
    try:
        np.linalg.cholesky(Km)
    except np.linalg.LinAlgError:
        eig = float(np.min(np.linalg.eigvalsh(Km)))
        raise ValueError(f"K must be positive definite (smallest eigenvalue {eig:.3g})") from None
    lo_a = None if lo is None else _vector(lo, "lo", m)
    hi_a = None if hi is None else _vector(hi, "hi", m)
    if lo_a is not None and hi_a is not None and not np.all(lo_a < hi_a):
        bad = np.flatnonzero(~(lo_a < hi_a))
        raise ValueError(f"lo < hi required component-wise; violated at indices {bad.tolist()}")
    try:
        rho_f = float(rho)
    except (TypeError, ValueError):
        rho_f = math.nan
    if not rho_f > 0.0:  # also rejects NaN
        raise ValueError(f"rho must be > 0 (math.inf for the hard problem), got {rho!r}")
    if u_ref is not None:
        _vector(u_ref, "u_ref", m)
    if a is not None:
        _vector(a, "a", m)
    if beta is not None and not math.isfinite(beta):
        raise ValueError(f"beta must be finite, got {beta!r}")
    return Km, lo_a, hi_a


def _diagonal_of(K: ArrayLike) -> FloatArray:
    """The diagonal of a validated K, or ValueError if K is not diagonal."""
    Km, _, _ = validate_qp_inputs(K)
    d = np.diag(Km).copy()
    if np.any(Km - np.diag(d) != 0.0):
        raise ValueError(
            "the 'fast' QP back-end requires a diagonal K (got off-diagonal entries); "
            "use the 'proxsuite' or 'qpsolvers:<solver>' back-end for a full K"
        )
    return d


def max_row_value(a: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> float:
    """``max_{lo <= u <= hi} a^T u = sum_j max(a_j lo_j, a_j hi_j)``."""
    total = 0.0  # same summation order as the solvers' own feasibility decision
    for aj, lj, hj in zip(np.asarray(a, dtype=np.float64).tolist(),
                          np.asarray(lo, dtype=np.float64).tolist(),
                          np.asarray(hi, dtype=np.float64).tolist(), strict=True):  # fmt: skip
        total += aj * hj if aj > 0.0 else aj * lj
    return total


def hard_feasible(a: ArrayLike, beta: float, lo: ArrayLike, hi: ArrayLike) -> bool:
    """Whether the hard row ``a^T u >= beta`` has a solution in the box (decided exactly)."""
    return max_row_value(a, lo, hi) >= beta


def u_of_multiplier(
    lam: float, u_ref: ArrayLike, a: ArrayLike, lo: ArrayLike, hi: ArrayLike, k_diag: ArrayLike
) -> FloatArray:
    """KKT primal for diagonal K: ``u(lam) = clip(u_ref + lam a / k, lo, hi)``."""
    ur, av, kd = (np.asarray(x, dtype=np.float64) for x in (u_ref, a, k_diag))
    return np.clip(ur + lam * av / kd, lo, hi)


def row_map(
    lam: float,
    u_ref: ArrayLike,
    a: ArrayLike,
    lo: ArrayLike,
    hi: ArrayLike,
    k_diag: ArrayLike,
    rho: float = math.inf,
) -> float:
    """``g(lam) = a^T u(lam) + lam / rho``: piecewise linear and nondecreasing in ``lam >= 0``."""
    u = u_of_multiplier(lam, u_ref, a, lo, hi, k_diag)
    return float(np.dot(np.asarray(a, dtype=np.float64), u)) + lam / rho


def row_box_objective(
    u: ArrayLike, slack: float, u_ref: ArrayLike, K: ArrayLike, rho: float = math.inf
) -> float:
    """``1/2 (u - u_ref)^T K (u - u_ref) + 1/2 rho s^2`` (the slack term is 0 when ``s == 0``)."""
    d = np.asarray(u, dtype=np.float64) - np.asarray(u_ref, dtype=np.float64)
    Km = _weight_matrix(K)
    val = 0.5 * float(d @ Km @ d)
    if slack != 0.0:
        val += 0.5 * rho * slack * slack
    return val


# --------------------------------------------------------------------------------------------
# the exact solver (diagonal K): the only implementation of the row-plus-box QP
# --------------------------------------------------------------------------------------------
#: return codes of :func:`row_box_exact`
QP_OK, QP_NONFINITE, QP_HARD_INFEASIBLE = 0, 1, 2
#: Rows with max |a_j| outside [2^-64, 2^64] are rescaled by a power of two (exact) first.
_ROW_SCALE_LO = 2.0**-64
_ROW_SCALE_HI = 2.0**64
_FLOAT_MAX = sys.float_info.max


@njit(cache=True, nogil=True, inline="always")
def _g_at(lam: float, ur: F1, a: F1, d: F1, lo: F1, hi: F1, inv_rho: float) -> float:
    """g(lam) = a^T clip(u_ref + lam d, lo, hi) + lam / rho (nondecreasing in lam)."""
    g = lam * inv_rho
    for j in range(a.size):
        x = ur[j] + lam * d[j] if d[j] != 0.0 else ur[j]
        g += a[j] * min(max(x, lo[j]), hi[j])
    return g


@njit(cache=True, nogil=True, inline="always")
def _breakpoints(ur: F1, a: F1, k: F1, lo: F1, hi: F1, d: F1, bps: F1) -> tuple[int, float, float]:
    """Fill d = a / k and the positive breakpoints of u(lam); returns (count, slope of g on
    (0, first breakpoint) without the slack term, first breakpoint)."""
    nb, slope, t_first = 0, 0.0, np.inf
    for j in range(a.size):
        dj = a[j] / k[j]
        d[j] = dj
        if dj == 0.0:  # (a_j = 0, or a_j / k_j below the smallest double: u_j does not move)
            continue
        t_lo, t_hi = (lo[j] - ur[j]) / dj, (hi[j] - ur[j]) / dj
        t_in, t_out = (t_lo, t_hi) if a[j] > 0.0 else (t_hi, t_lo)
        if t_out <= 0.0:
            continue
        if t_in > 0.0:
            if t_in < np.inf:  # (an overflowed t_in: u_j never leaves its bound)
                bps[nb] = t_in
                nb += 1
                if t_out < np.inf:
                    bps[nb] = t_out
                    nb += 1
                t_first = min(t_first, t_in)
        else:
            slope += a[j] * dj
            if t_out < np.inf:
                bps[nb] = t_out
                nb += 1
                t_first = min(t_first, t_out)
    return nb, slope, t_first


@njit(cache=True, nogil=True, inline="always")
def _sort_in_place(v: F1) -> None:
    """Insertion sort of the few breakpoints (at most 2m), without a work array, so that the
    shield core can run the solve without numba's reference-counted allocations."""
    for i in range(1, v.size):
        x = v[i]
        j = i - 1
        while j >= 0 and v[j] > x:
            v[j + 1] = v[j]
            j -= 1
        v[j + 1] = x


@njit(cache=True, nogil=True, inline="always")
def _solve_unit(ur: F1, a: F1, beta: float, lo: F1, hi: F1, k: F1, inv_rho: float, u: F1,
                d: F1, bps: F1) -> float:  # fmt: skip
    """The multiplier lam of the row at unit scale, u = u(lam) filled (module docstring)."""
    m = a.size
    g0 = 0.0
    for j in range(m):
        u[j] = min(max(ur[j], lo[j]), hi[j])
        g0 += a[j] * u[j]
    if g0 >= beta:
        return 0.0
    if inv_rho == np.inf:  # rho underflowed after rescaling a tiny row: the slack is free
        return 0.0
    nb, slope, t_first = _breakpoints(ur, a, k, lo, hi, d, bps)
    slope += inv_rho
    lam = (beta - g0) / slope if slope > 0.0 else np.inf
    if lam > t_first:  # the root is past the first breakpoint: g at the sorted breakpoints
        ts = bps[:nb]
        _sort_in_place(ts)  # (bps is scratch): the solve allocates nothing
        t_prev, g_prev, found = 0.0, g0, False
        for t in ts:
            g = _g_at(t, ur, a, d, lo, hi, inv_rho)
            if g >= beta:
                lam = t_prev + (beta - g_prev) * ((t - t_prev) / (g - g_prev))
                found = True
                break
            t_prev, g_prev = t, g
        if not found:
            if inv_rho == 0.0:  # hard feasible, root at the last breakpoint up to rounding:
                for j in range(m):  # the box corner maximising a^T u, exactly
                    if a[j] != 0.0:
                        u[j] = hi[j] if a[j] > 0.0 else lo[j]
                return t_prev
            lam = t_prev + (beta - g_prev) / inv_rho  # only s moves past the last breakpoint
    for j in range(m):
        x = ur[j] + lam * d[j] if d[j] != 0.0 else ur[j]
        u[j] = min(max(x, lo[j]), hi[j])
    return lam


@njit(cache=True, nogil=True, inline="always")
def row_box_exact(ur: F1, a: F1, beta: float, lo: F1, hi: F1, k: F1, rho: float,
                  hard_first: bool, u: F1, work: F2) -> tuple[float, bool, float, int]:  # fmt: skip
    """Exact solve of min 1/2 sum k_j (u_j - ur_j)^2 + rho s^2 / 2, a^T u + s >= beta,
    s >= 0, lo <= u <= hi (module docstring). Fills u; returns (lam, relaxed, slack, code)
    with code :data:`QP_OK`, :data:`QP_NONFINITE` or :data:`QP_HARD_INFEASIBLE` (rho = inf
    and max_box a^T u < beta). ``work``: scratch of shape (3, 2m)."""
    m = a.size
    g0, gmax, amax = 0.0, 0.0, 0.0
    for j in range(m):
        x = min(max(ur[j], lo[j]), hi[j])
        g0 += a[j] * x
        gmax += a[j] * hi[j] if a[j] > 0.0 else a[j] * lo[j]
        amax = max(amax, abs(a[j]))
    if not (np.isfinite(g0) and np.isfinite(gmax) and np.isfinite(beta)):
        return 0.0, False, 0.0, QP_NONFINITE
    feasible = gmax >= beta  # the exact hard-feasibility decision
    if rho == np.inf and not feasible:
        return 0.0, False, 0.0, QP_HARD_INFEASIBLE
    relaxed = not (feasible and (hard_first or rho == np.inf))
    e, a_s, beta_s, rho_s = 0, a, beta, rho
    if amax != 0.0 and (amax < _ROW_SCALE_LO or amax > _ROW_SCALE_HI):
        e = math.frexp(amax)[1]  # exact power-of-two rescaling of (a, beta, s, lam, rho)
        a_s = work[2, :m]
        for j in range(m):
            a_s[j] = math.ldexp(a[j], -e)
        beta_s = math.ldexp(beta, -e)
        if np.isinf(beta_s):  # |beta| far beyond anything a^T u reaches: negligible row
            a_s[:] = 0.0
            beta_s, e = beta, 0
        rho_s = min(math.ldexp(rho, 2 * e), _FLOAT_MAX) if rho != np.inf else rho
    inv_rho = 0.0 if not relaxed else (1.0 / rho_s if rho_s > 0.0 else np.inf)
    lam = _solve_unit(ur, a_s, beta_s, lo, hi, k, inv_rho, u, work[0, :m], work[1])
    if lam == 0.0:
        return 0.0, relaxed, 0.0, QP_OK
    if relaxed:  # the row is active: s = beta - a^T u (exact at any scale)
        g = 0.0
        for j in range(m):
            g += a_s[j] * u[j]
        slack = math.ldexp(max(beta_s - g, 0.0), e) if e != 0 else lam * inv_rho
        return (rho * slack if e != 0 else lam), True, slack, QP_OK
    return math.ldexp(lam, -e), False, 0.0, QP_OK


def solve_row_box(
    u_ref: ArrayLike,
    a: ArrayLike,
    beta: float,
    lo: ArrayLike,
    hi: ArrayLike,
    k_diag: ArrayLike,
    rho: float = math.inf,
    *,
    hard_first: bool = True,
) -> QPResult:
    """Exact solution of the row-plus-box QP (eq. (8) of the paper) for diagonal ``K``.

    Solves ``min 1/2 sum_j k_j (u_j - u_ref_j)^2 + 1/2 rho s^2`` s.t. ``a^T u + s >= beta``,
    ``s >= 0``, ``lo <= u <= hi`` through the multiplier ``lam`` of the row:
    ``u(lam) = clip(u_ref + lam a / k, lo, hi)``, ``s = lam / rho`` and
    ``g(lam) = a^T u(lam) + lam / rho`` is piecewise linear nondecreasing; ``lam = 0`` if
    ``g(0) >= beta``, otherwise the root of ``g(lam) = beta`` is located between consecutive
    sorted breakpoints and obtained by one linear interpolation (exact up to rounding).

    Args:
        u_ref, a: reference input and row, shape ``(m,)``.
        beta: right-hand side of ``a^T u >= beta``.
        lo, hi: box, ``lo < hi``.
        k_diag: diagonal of ``K`` (all > 0).
        rho: slack penalty; ``math.inf`` for the hard problem.
        hard_first: if True (default), solve the hard problem whenever the hard row is feasible
            over the box, and the slack QP only otherwise (``status="relaxed"`` exactly when the
            hard row is infeasible). If False, solve the slack QP as posed with finite ``rho``
            (``status="relaxed"`` iff the optimal slack is positive).

    Raises:
        ValueError: on NaN/inf data, mismatched sizes, or ``rho = inf`` with an infeasible row.

    This function does not check ``lo < hi`` or ``k > 0`` (see :func:`validate_qp_inputs`, or
    build a :class:`FastRowBoxQP` which validates once).
    """
    ur, av, lov, hiv, kv = (np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
                            for x in (u_ref, a, lo, hi, k_diag))  # fmt: skip
    m = kv.size
    if not (ur.size == av.size == lov.size == hiv.size == m):
        raise ValueError(
            f"u_ref, a, lo, hi must all have length m = {m}; got "
            f"{ur.size}, {av.size}, {lov.size}, {hiv.size}"
        )
    u = np.empty(m)
    lam, relaxed, slack, code = row_box_exact(ur, av, float(beta), lov, hiv, kv, float(rho),
                                              hard_first, u, np.empty((3, 2 * m)))  # fmt: skip
    _raise_for(code, ur, av, float(beta), lov, hiv)
    if relaxed and not hard_first:
        relaxed = slack > 0.0
    return QPResult(u, slack if relaxed else 0.0, "relaxed" if relaxed else "optimal",
                    lam > 0.0, None, "fast", lam)  # fmt: skip


def _raise_for(code: int, ur: FloatArray, av: FloatArray, beta: float, lo: FloatArray,
               hi: FloatArray) -> None:  # fmt: skip
    """The ``ValueError`` of a :func:`row_box_exact` return code."""
    if code == QP_NONFINITE:
        raise ValueError(
            f"QP data must be finite (NaN/inf in u_ref, a or beta): u_ref={ur.tolist()}, "
            f"a={av.tolist()}, beta={beta}"
        )
    if code == QP_HARD_INFEASIBLE:
        raise ValueError(
            f"hard row infeasible over the box: max a^T u = {max_row_value(av, lo, hi)!r} < "
            f"beta = {beta!r}; solve the slack-relaxed QP (finite rho)"
        )


@njit(cache=True, nogil=True)
def _solve_rows(ur: F2, a: F2, beta: F1, lo: F2, hi: F2, k: F1, rho: float, hard_first: bool,
                u: F2, slack: F1, relaxed: B1, lam: F1) -> int:  # fmt: skip
    """:func:`row_box_exact` for every row; returns -1, or the first row whose code is not OK
    (as row * 4 + code)."""
    work = np.empty((3, 2 * k.size))
    for i in range(ur.shape[0]):
        lam[i], relaxed[i], slack[i], code = row_box_exact(
            ur[i], a[i], beta[i], lo[i], hi[i], k, rho, hard_first, u[i], work
        )
        if code != QP_OK:
            return i * 4 + code
    return -1


def solve_row_box_batch(
    u_ref: ArrayLike,
    a: ArrayLike,
    beta: ArrayLike,
    lo: ArrayLike,
    hi: ArrayLike,
    k_diag: ArrayLike,
    rho: float = DEFAULT_RHO,
    *,
    hard_first: bool = True,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Vectorised :func:`solve_row_box` over N independent problems (same diagonal K).

    Args:
        u_ref, a: shape ``(N, m)``.
        beta: shape ``(N,)``.
        lo, hi: shape ``(m,)`` or ``(N, m)``.
        k_diag: shape ``(m,)``, all > 0.
        rho: slack penalty for the rows whose hard row is infeasible (``math.inf``: every row
            must be hard feasible).
        hard_first: as in :func:`solve_row_box`.

    Returns:
        ``(u (N, m), slack (N,), relaxed (N,) bool)``.

    Raises:
        ValueError: on shape mismatch, NaN/inf data, or ``rho = inf`` with infeasible rows.
    """
    ur = np.asarray(u_ref, dtype=np.float64)
    av = np.asarray(a, dtype=np.float64)
    bv = np.asarray(beta, dtype=np.float64)
    lov = np.asarray(lo, dtype=np.float64)
    hiv = np.asarray(hi, dtype=np.float64)
    kv = np.asarray(k_diag, dtype=np.float64)
    if ur.ndim != 2 or av.shape != ur.shape or bv.shape != ur.shape[:1]:
        raise ValueError(
            "solve_row_box_batch expects u_ref (N, m), a (N, m), beta (N,); got "
            f"{ur.shape}, {av.shape}, {bv.shape}"
        )
    m = ur.shape[1]
    if kv.shape != (m,):
        raise ValueError(f"k_diag must have shape ({m},), got {kv.shape}")
    for name, arr in (("lo", lov), ("hi", hiv)):
        if arr.shape not in ((m,), ur.shape):
            raise ValueError(f"{name} must have shape ({m},) or {ur.shape}, got {arr.shape}")
    if not (np.all(np.isfinite(ur)) and np.all(np.isfinite(av)) and np.all(np.isfinite(bv))):
        raise ValueError("QP data must be finite (NaN/inf in u_ref, a or beta)")
    n = ur.shape[0]
    u, slack, lam = np.empty((n, m)), np.empty(n), np.empty(n)
    relaxed = np.empty(n, dtype=np.bool_)
    lo2 = np.ascontiguousarray(np.broadcast_to(lov, ur.shape))
    hi2 = np.ascontiguousarray(np.broadcast_to(hiv, ur.shape))
    bad = _solve_rows(np.ascontiguousarray(ur), np.ascontiguousarray(av), np.ascontiguousarray(bv),
                      lo2, hi2, kv, float(rho), hard_first, u, slack, relaxed, lam)  # fmt: skip
    if bad >= 0:
        row = bad // 4
        if bad % 4 == QP_HARD_INFEASIBLE:
            raise ValueError(
                f"hard row infeasible over the box for rows [{row}] (the first); solve the "
                "slack-relaxed QP "
                "(finite rho)"
            )
        _raise_for(bad % 4, ur[row], av[row], float(bv[row]), lo2[row], hi2[row])
    if not hard_first and rho != math.inf:
        relaxed = slack > 0.0
    return u, np.where(relaxed, slack, 0.0), relaxed


class FastRowBoxQP:
    """Exact back-end for diagonal K (see :func:`solve_row_box`); K and rho fixed at build."""

    name = "fast"

    def __init__(
        self,
        K: ArrayLike,
        rho: float = DEFAULT_RHO,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
    ) -> None:
        """Validate once and cache K's diagonal (and the box, if given) as Python floats.

        Args:
            K: ``(m, m)`` diagonal matrix or the vector of its diagonal.
            rho: slack penalty of the relaxed QP (``math.inf``: never relax, raise instead).
            lo, hi: optional fixed box; otherwise pass it to every :meth:`solve` call.

        Raises:
            ValueError: if K is not diagonal, not positive definite, or the box is invalid.
        """
        kd = _diagonal_of(K)
        _, lo_a, hi_a = validate_qp_inputs(np.diag(kd), lo, hi, rho)
        self.m: int = kd.shape[0]
        self.rho: float = float(rho)
        self.k_diag: FloatArray = kd
        self._lo = lo_a
        self._hi = hi_a

    def solve(
        self,
        u_ref: ArrayLike,
        a: ArrayLike,
        beta: float,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
    ) -> QPResult:
        """Solve (hard first; slack QP if the hard row is infeasible). See :func:`solve_row_box`."""
        lov = self._lo if lo is None else lo
        hiv = self._hi if hi is None else hi
        if lov is None or hiv is None:
            raise ValueError("no box: pass lo and hi to solve() or to the constructor")
        return solve_row_box(u_ref, a, beta, lov, hiv, self.k_diag, self.rho)


# --------------------------------------------------------------------------------------------
# iterative back-ends


class _BoxedBackend:
    """Shared construction / bookkeeping of the iterative back-ends."""

    name: str

    def __init__(
        self,
        K: ArrayLike,
        rho: float,
        lo: ArrayLike | None,
        hi: ArrayLike | None,
    ) -> None:
        Km, lo_a, hi_a = validate_qp_inputs(K, lo, hi, rho)
        self.m: int = Km.shape[0]
        self.rho: float = float(rho)
        self.K: FloatArray = Km
        self._lo = lo_a
        self._hi = hi_a

    def _box(self, lo: ArrayLike | None, hi: ArrayLike | None) -> tuple[FloatArray, FloatArray]:
        """The box for this call (per-call arguments override the constructor's)."""
        if lo is None and hi is None:
            if self._lo is None or self._hi is None:
                raise ValueError("no box: pass lo and hi to solve() or to the constructor")
            return self._lo, self._hi
        lov = self._lo if lo is None else np.asarray(lo, dtype=np.float64)
        hiv = self._hi if hi is None else np.asarray(hi, dtype=np.float64)
        if lov is None or hiv is None:
            raise ValueError("no box: pass both lo and hi to solve() or to the constructor")
        if lov.shape != (self.m,) or hiv.shape != (self.m,):
            raise ValueError(f"lo and hi must have shape ({self.m},), got {lov.shape}, {hiv.shape}")
        return lov, hiv

    def _row(self, u_ref: ArrayLike, a: ArrayLike, beta: float) -> tuple[FloatArray, FloatArray]:
        ur = np.asarray(u_ref, dtype=np.float64)
        av = np.asarray(a, dtype=np.float64)
        if ur.shape != (self.m,) or av.shape != (self.m,):
            raise ValueError(f"u_ref and a must have shape ({self.m},), got {ur.shape}, {av.shape}")
        total = sum(ur.tolist()) + sum(av.tolist()) + beta
        if total - total != 0.0:  # NaN or inf somewhere
            raise ValueError(
                f"QP data must be finite (NaN/inf in u_ref, a or beta): u_ref={ur}, a={av}, "
                f"beta={beta}"
            )
        return ur, av

    def _classify(self, av: FloatArray, beta: float, lo: FloatArray, hi: FloatArray) -> bool:
        """True if the slack QP must be solved (hard row infeasible); raise if rho is inf."""
        gmax = max_row_value(av, lo, hi)
        if gmax >= beta:
            return False
        if self.rho == math.inf:
            raise ValueError(
                f"hard row infeasible over the box: max a^T u = {gmax!r} < beta = {beta!r}; "
                "solve the slack-relaxed QP (finite rho)"
            )
        return True


#: Relative threshold above which an iterative solver's row multiplier counts as "active".
_ACTIVE_TOL = 1e-8

SlackForm = Literal["eliminated", "explicit"]


def _relaxed_data(
    K: FloatArray, rho: float, ur: FloatArray, av: FloatArray, beta: float
) -> tuple[FloatArray, FloatArray]:
    """Hessian and linear term of the slack QP with the slack eliminated.

    When the hard row is infeasible over the box, ``a^T u <= max_box a^T u < beta`` for every
    box point, so the optimal slack is ``s = beta - a^T u > 0`` and the slack QP is exactly the
    box-constrained QP ``min 1/2 (u - u_ref)^T K (u - u_ref) + 1/2 rho (beta - a^T u)^2``:
    Hessian ``K + rho a a^T``, linear term ``-K u_ref - rho beta a``.
    """
    return K + rho * np.outer(av, av), -(K @ ur) - (rho * beta) * av


class ProxsuiteRowBoxQP(_BoxedBackend):
    """Back-end on persistent ``proxsuite.proxqp.dense.QP`` objects, warm-started.

    Two QP objects are built once:

    * hard: ``m`` variables, Hessian ``K``, one inequality row ``beta <= a^T u``, native box;
    * slack (only if ``rho`` is finite; used when the hard row is infeasible over the box):
      by default (``slack_form="eliminated"``) ``m`` variables, box only, Hessian
      ``K + rho a a^T`` (see :func:`_relaxed_data`: exact, since the row is then active at
      every box point). ``slack_form="explicit"`` keeps ``(u, s)`` as ``m + 1`` variables
      (Hessian ``blkdiag(K, rho)``, row ``beta <= a^T u + s``, box ``0 <= s``); with
      ``rho = 1e6`` the row multiplier is ``rho s`` (about 1e7) and proxsuite ran to
      ``max_iter`` on about one in eight such problems (one in four with the absolute-only
      tolerances), so that form is kept only for comparison.

    Each :meth:`solve` updates the linear term and the row (the Hessian for the slack problem,
    the box if passed) and solves, warm-started from that object's previous result. A
    warm-started solve that does not return ``SOLVED`` within ``warm_max_iter`` iterations is
    redone cold on a freshly built QP object, which then replaces the old one (``retries``
    counts these): warm starts from a distant previous solution (random test sequences, not
    the shield's smooth ones) occasionally stall for up to seconds, and ``cleanup()`` +
    ``init()`` on the stalled object does not fully reset it.
    """

    name = "proxsuite"

    def __init__(
        self,
        K: ArrayLike,
        rho: float = DEFAULT_RHO,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
        *,
        settings: Mapping[str, Any] | None = None,
        warm_start: bool = True,
        update_preconditioner: bool = True,
        slack_form: SlackForm = "eliminated",
        warm_max_iter: int = 30,
    ) -> None:
        """Build and initialise the QP objects.

        Args:
            K: symmetric positive definite ``(m, m)`` (or its diagonal).
            rho: slack penalty (``math.inf``: never relax, raise instead).
            lo, hi: optional fixed box; otherwise pass it to every :meth:`solve` call.
            settings: proxsuite settings applied to both objects; default
                :data:`PROXSUITE_EXACT_SETTINGS`. Pass ``{}`` for proxsuite's own defaults
                (which miss the optimum on many of these QPs while reporting ``SOLVED``).
            warm_start: start each solve from the previous result
                (``InitialGuess.WARM_START_WITH_PREVIOUS_RESULT``), with the cold fallback.
            update_preconditioner: recompute proxsuite's equilibration at every update
                (default). With ``False`` (proxsuite's default) and native box constraints,
                warm-started solves returned ``SOLVED`` with a wrong ``u`` (error 2e-2 on one
                of the 2100 test problems, up to 0.66 on slack problems); this matches
                proxsuite PR #477 (open): with a kept preconditioner the scaling of the box
                multipliers compounds on every update, and the warm start reuses them.
            slack_form: ``"eliminated"`` (default) or ``"explicit"``, see the class docstring.
            warm_max_iter: ``max_iter`` and ``max_iter_in`` of a warm-started solve before the
                cold fallback (capping only the outer iterations still let stalled warm starts
                run for tens of milliseconds).

        Raises:
            ValueError: invalid K, box or rho, unknown setting or slack form.
        """
        from proxsuite import proxqp

        super().__init__(K, rho, lo, hi)
        if slack_form not in ("eliminated", "explicit"):
            raise ValueError(f"slack_form must be 'eliminated' or 'explicit', got {slack_form!r}")
        if int(warm_max_iter) < 1:
            raise ValueError(f"warm_max_iter must be >= 1, got {warm_max_iter!r}")
        self.slack_form: SlackForm = slack_form
        self._proxqp = proxqp
        self._solved = proxqp.QPSolverOutput.PROXQP_SOLVED
        self._settings = dict(PROXSUITE_EXACT_SETTINGS if settings is None else settings)
        self._warm = bool(warm_start)
        self._warm_max_iter = int(warm_max_iter)
        self._upd = bool(update_preconditioner)
        self.retries = 0  # cold re-solves after a warm-started solve failed
        m = self.m
        self._inf1 = np.array([np.inf])
        lo0 = self._lo if self._lo is not None else -np.ones(m)
        hi0 = self._hi if self._hi is not None else np.ones(m)
        row0 = np.ones((1, m))

        # the box currently loaded in each QP object (updated only when it changes)
        box0 = (lo0.tolist(), hi0.tolist())
        self._loaded_box: dict[str, tuple[list[float], list[float]]] = {
            "hard_qp": box0,
            "slack_qp": box0,
        }
        # fixed data of each QP object (passed again when an object is rebuilt)
        self._hard_fixed: dict[str, Any] = {"H": self.K, "u": self._inf1}
        self.hard_qp: Any = self._new_qp(m, 1, self._warm)
        self.hard_qp.init(
            g=np.zeros(m), C=row0, l=np.zeros(1), l_box=lo0, u_box=hi0, **self._hard_fixed
        )
        self.slack_qp: Any = None
        self._slack_fixed: dict[str, Any] = {}
        if self.rho == math.inf:
            return
        if slack_form == "eliminated":
            self.slack_qp = self._new_qp(m, 0, self._warm)
            H, g = _relaxed_data(self.K, self.rho, np.zeros(m), row0[0], 0.0)
            self.slack_qp.init(H=H, g=g, l_box=lo0, u_box=hi0)
        else:
            H = np.zeros((m + 1, m + 1))
            H[:m, :m] = self.K
            H[m, m] = self.rho
            self._slack_fixed = {"H": H, "u": self._inf1}
            self._srow = np.ones((1, m + 1))
            self._sg = np.zeros(m + 1)
            self.slack_qp = self._new_qp(m + 1, 1, self._warm)
            self.slack_qp.init(
                g=self._sg,
                C=self._srow,
                l=np.zeros(1),
                l_box=np.append(lo0, 0.0),
                u_box=np.append(hi0, np.inf),
                **self._slack_fixed,
            )

    def _new_qp(self, n: int, n_in: int, warm: bool) -> Any:
        qp = self._proxqp.dense.QP(n, 0, n_in, True)
        s = qp.settings
        for key, val in self._settings.items():
            if not hasattr(s, key):
                raise ValueError(f"unknown proxsuite setting {key!r}")
            setattr(s, key, val)
        if warm:
            self._set_warm(qp)
        return qp

    def _set_warm(self, qp: Any) -> None:
        s = qp.settings
        s.initial_guess = self._proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        s.max_iter = min(self._warm_max_iter, int(self._settings.get("max_iter", s.max_iter)))
        s.max_iter_in = min(
            self._warm_max_iter, int(self._settings.get("max_iter_in", s.max_iter_in))
        )

    def solve(
        self,
        u_ref: ArrayLike,
        a: ArrayLike,
        beta: float,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
    ) -> QPResult:
        """Solve (hard first; slack QP if the hard row is infeasible)."""
        beta = float(beta)
        ur, av = self._row(u_ref, a, beta)
        lov, hiv = self._box(lo, hi)
        relaxed = self._classify(av, beta, lov, hiv)
        m = self.m
        lvec = np.array([beta])
        if not relaxed:
            g = -(self.K @ ur)
            data: dict[str, Any] = {"g": g, "C": av.reshape(1, m), "l": lvec}
            ok, iters, res = self._solve_qp("hard_qp", data, lov, hiv)
            u = np.minimum(np.maximum(res.x, lov), hiv)
            lam = max(-float(res.z[0]), 0.0)
            active = lam > _ACTIVE_TOL * (1.0 + float(np.abs(g).max()))
            return QPResult(u, 0.0, "optimal" if ok else "failed", active, iters, self.name, lam)
        if self.slack_form == "eliminated":
            H, g = _relaxed_data(self.K, self.rho, ur, av, beta)
            ok, iters, res = self._solve_qp("slack_qp", {"H": H, "g": g}, lov, hiv)
            u = np.minimum(np.maximum(res.x, lov), hiv)
        else:
            self._sg[:m] = -(self.K @ ur)
            self._srow[0, :m] = av
            ok, iters, res = self._solve_qp(
                "slack_qp", {"g": self._sg, "C": self._srow, "l": lvec}, lov, hiv
            )
            u = np.minimum(np.maximum(res.x[:m], lov), hiv)
        slack = beta - float(av @ u)  # > 0: the row is infeasible over the box
        return QPResult(
            u, slack, "relaxed" if ok else "failed", True, iters, self.name, self.rho * slack
        )

    def _solve_qp(
        self,
        attr: str,
        data: dict[str, Any],
        lo: FloatArray,
        hi: FloatArray,
    ) -> tuple[bool, int, Any]:
        """update (+ the box if it changed) and solve ``self.<attr>``; cold fallback on a fresh
        object if a warm-started solve fails."""
        qp = getattr(self, attr)
        key = (lo.tolist(), hi.tolist())
        new_box = key != self._loaded_box[attr]
        if self.slack_form == "explicit" and attr == "slack_qp":
            lo, hi = np.append(lo, 0.0), np.append(hi, np.inf)
        if new_box:
            qp.update(update_preconditioner=self._upd, l_box=lo, u_box=hi, **data)
            self._loaded_box[attr] = key
        else:
            qp.update(update_preconditioner=self._upd, **data)
        qp.solve()
        res = qp.results
        iters = int(res.info.iter)
        if res.info.status == self._solved or not self._warm:
            return res.info.status == self._solved, iters, res
        self.retries += 1
        model = qp.model
        fresh = self._new_qp(model.dim, model.n_in, warm=False)
        fixed = self._hard_fixed if attr == "hard_qp" else self._slack_fixed
        fresh.init(l_box=lo, u_box=hi, **fixed, **data)
        fresh.solve()
        self._set_warm(fresh)
        setattr(self, attr, fresh)
        self._loaded_box[attr] = key
        res = fresh.results
        return res.info.status == self._solved, iters + int(res.info.iter), res


_PROXQP_ONE_SHOT_KEYS = (
    "eps_abs",
    "eps_rel",
    "check_duality_gap",
    "eps_duality_gap_abs",
    "eps_duality_gap_rel",
)


class QpsolversRowBoxQP(_BoxedBackend):
    """Back-end through ``qpsolvers.solve_problem`` with any installed solver.

    Hard QP: ``min 1/2 u^T K u - (K u_ref)^T u`` s.t. ``-a^T u <= -beta``, ``lo <= u <= hi``.
    Slack QP (hard row infeasible over the box): the slack is eliminated exactly as in
    :class:`ProxsuiteRowBoxQP`, leaving the box-constrained QP with Hessian ``K + rho a a^T``.
    """

    def __init__(
        self,
        solver: str,
        K: ArrayLike,
        rho: float = DEFAULT_RHO,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
        **solver_options: Any,
    ) -> None:
        """Build the back-end.

        Args:
            solver: one of ``qpsolvers.available_solvers`` (e.g. ``"daqp"``, ``"proxqp"``).
            K, rho, lo, hi: as :class:`ProxsuiteRowBoxQP`.
            solver_options: forwarded to the solver; for ``"proxqp"`` they default to the
                tolerances of :data:`PROXSUITE_EXACT_SETTINGS` (override by keyword).

        Raises:
            ValueError: unknown/unavailable solver, invalid K, box or rho.
        """
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"unknown or unavailable qpsolvers solver {solver!r}; "
                f"available: {sorted(qpsolvers.available_solvers)}"
            )
        super().__init__(K, rho, lo, hi)
        self._qps = qpsolvers
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        opts: dict[str, Any] = {}
        if solver == "proxqp":
            # the subset that the one-shot proxsuite.proxqp.dense.solve accepts
            opts.update({k: PROXSUITE_EXACT_SETTINGS[k] for k in _PROXQP_ONE_SHOT_KEYS})
        opts.update(solver_options)
        self.options = opts

    def solve(
        self,
        u_ref: ArrayLike,
        a: ArrayLike,
        beta: float,
        lo: ArrayLike | None = None,
        hi: ArrayLike | None = None,
    ) -> QPResult:
        """Solve (hard first; slack QP if the hard row is infeasible)."""
        beta = float(beta)
        ur, av = self._row(u_ref, a, beta)
        lov, hiv = self._box(lo, hi)
        relaxed = self._classify(av, beta, lov, hiv)
        m = self.m
        if not relaxed:
            q = -(self.K @ ur)
            problem = self._qps.Problem(
                self.K, q, -av.reshape(1, m), np.array([-beta]), lb=lov, ub=hiv
            )
        else:
            H, q = _relaxed_data(self.K, self.rho, ur, av, beta)
            problem = self._qps.Problem(H, q, lb=lov, ub=hiv)
        sol = self._qps.solve_problem(problem, solver=self.solver, **self.options)
        x = sol.x
        if not (sol.found and x is not None and np.all(np.isfinite(x))):
            return QPResult(np.clip(ur, lov, hiv), 0.0, "failed", False, None, self.name, math.nan)
        u = np.minimum(np.maximum(x, lov), hiv)
        if relaxed:
            slack = beta - float(av @ u)
            return QPResult(
                u, slack, "relaxed", True, _iterations(sol), self.name, self.rho * slack
            )
        lam = max(float(sol.z[0]), 0.0) if sol.z is not None else math.nan
        active = bool(lam > _ACTIVE_TOL * (1.0 + float(np.abs(q).max()))) if lam == lam else False
        return QPResult(u, 0.0, "optimal", active, _iterations(sol), self.name, lam)


def _iterations(sol: Any) -> int | None:
    extras = getattr(sol, "extras", None) or {}
    info = extras.get("info")
    if info is not None:
        it = getattr(info, "iter", None)
        if it is None and isinstance(info, dict):
            it = info.get("iter", info.get("iterations"))
        if it is not None:
            return int(it)
    return None


def make_backend(
    name: str,
    K: ArrayLike,
    rho: float = DEFAULT_RHO,
    *,
    lo: ArrayLike | None = None,
    hi: ArrayLike | None = None,
    **options: Any,
) -> RowBoxSolver:
    """Build a back-end by name: ``"fast"``, ``"proxsuite"`` or ``"qpsolvers:<solver>"``.

    Args:
        name: back-end name.
        K: the weight matrix of eq. (8) of the paper, ``(m, m)`` symmetric PD (or its diagonal);
            ``"fast"`` requires it diagonal.
        rho: slack penalty of the relaxed QP (``math.inf``: raise when the row is infeasible).
        lo, hi: optional fixed input box.
        options: forwarded to the back-end's constructor (e.g. ``settings=`` for proxsuite,
            solver options for qpsolvers).

    Raises:
        ValueError: unknown name or solver, non-diagonal K for ``"fast"``, invalid K or box.
    """
    if name == "fast":
        if options:
            raise ValueError(f"the 'fast' back-end takes no options, got {sorted(options)}")
        return FastRowBoxQP(K, rho, lo, hi)
    if name == "proxsuite":
        return ProxsuiteRowBoxQP(K, rho, lo, hi, **options)
    if name.startswith("qpsolvers:"):
        return QpsolversRowBoxQP(name.split(":", 1)[1], K, rho, lo, hi, **options)
    raise ValueError(
        f"unknown QP back-end {name!r}; expected 'fast', 'proxsuite' or 'qpsolvers:<solver>'"
    )
