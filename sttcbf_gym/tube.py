"""Spatiotemporal tubes (paper, Definition 3.1): representation, certificate and synthesis.

Representation
--------------
Each bound gamma_lower_i, gamma_upper_i is a clamped cubic B-spline on uniform knots over
[0, t_c] (C^2, as the relative-degree-2 shield needs). Its control points are the LP variables.

Certificate (sound for all t, not only at samples)
--------------------------------------------------
On every knot span a B-spline lies in the convex hull of its four active control points, and
its derivatives are B-splines whose control points are linear in the original ones. Hence the
following per-span tests imply the constraint for *every* t of the span:

* inside X: every control point of gamma_lower >= X.lower, of gamma_upper <= X.upper;
* width: gamma_upper - gamma_lower is a B-spline with coefficients ``c_U - c_L``;
* unsafe set U_j on span [tau_s, tau_{s+1}]: some dimension i separates the tube from the box
  swept by U_j over the span (exact for linear motion): all four active control points of
  gamma_upper_i are <= its lower face, or all of gamma_lower_i are >= its upper face;
* reach window on [a, b]: point windows (a = b) use the exact spline value at a; interval
  windows use the convex hull of every span overlapping [a, b];
* rate limits: control points of the first (second) derivative bound |gamma_dot| (|gamma_ddot|).

:class:`TubeCertificate` returns the margin of each constraint (>= 0 means certified).

Synthesis (:func:`synthesize_tube`)
-----------------------------------
Which side of which obstacle the tube passes is a disjunction. It is resolved by a corridor
search, then the tube is optimized by one linear program (scipy's HiGHS):

1. Corridor search. The faces of X, of the reach windows and of the (inflated) unsafe boxes cut
   X into a rectilinear grid of cells (long intervals are subdivided so a cell can be crossed
   at the rate bound). A time-expanded graph has a node per (control point, cell); a node
   exists if the cell is free of every unsafe box swept over the control point's spans and
   inside every reach window the control point is tied to. A move goes to one of the 3^n - 1
   neighbouring cells (the whole block between them free) after the cell was held for at
   least three control points (more if the rate bound needs it), so that any four
   consecutive control points (one span) lie in a free box of two neighbouring cells. The
   shortest path (cost = centre-to-centre distance) fixes, for each span and unsafe set, the
   separating dimension and side with the largest gap. Every edge goes forward in time, so
   the shortest path is computed layer by layer (a compiled dynamic program, exact like
   Dijkstra); nodes that cannot reach the next window in time (each move holds >= 3 control
   points) are skipped, and a first pass skips nodes whose distance plus a lower bound of
   the remaining cost exceeds 1.25 times a lower bound of the whole path plus 0.15 times
   the extent of X (the plain pass runs only if that one finds nothing). If no corridor
   exists at a knot density, the graph with straight jumps over one free cell (a row of
   three cells) is tried before the knot density is doubled (three densities in all).
2. Linear program, decoupled per dimension once the sides are fixed. Variables: the control
   points of gamma_lower and gamma_upper. Constraints: all of the certificate above (with the
   sides from step 1), width >= ``min_width``, the rate limits, and x0-awareness
   |e_i(0, x0)| <= rho_0 where rho_0 is chosen so that b(0, x0) >= ``initial_barrier``.
   The objective is one of the two below (``objective=``); the constraints are the same.

Objectives
----------
Per dimension i, with extent E_i of X, control points c_L, c_U (M each), widths
w_k = c_U,k - c_L,k, second differences Q c (the L1 curvature proxy sum_k |(Q c)_k|, through
slack variables s >= |Q c|), derivative control points D1 c (of gamma_dot) and D2 c (of
gamma_ddot), and weights from :data:`OBJECTIVE_WEIGHTS` (overridable by
``objective_weights``). Both are linear; HiGHS solves them.

``"wide"`` (default): minimize

    ( -mean_k w_k - min_width * m + curvature * sum_k (|Q c_L|_k + |Q c_U|_k) ) / E_i,
    m <= w_k for all k,

i.e. wide tubes (mean width: room for the policy; minimum width m: robustness margin),
smooth in the L1 sense. Defaults min_width = 0.5, curvature = 0.25. Wide tubes drive their
faces to the rate bound wherever that buys width (piecewise straight faces at |gamma_dot| =
max_rate), and a min-norm controller that rides the boundary of C(t) needs about the
trailing face's speed.

``"smooth"``: two epigraph variables per dimension, v_i >= |D1 c_L|, |D1 c_U| and
a_i >= |D2 c_L|, |D2 c_U| (componentwise; by the convex hull property v_i and a_i bound the
peak face speed |gamma_dot| and acceleration |gamma_ddot| of dimension i for all t), and minimize

    ( speed * t_c * v_i + accel * t_c^2 * a_i - width * mean_k w_k
      - start_width * w_0 + curvature * sum_k (|Q c_L|_k + |Q c_U|_k) ) / E_i

(each term dimensionless: v_i t_c / E_i, a_i t_c^2 / E_i). Defaults speed = 1, accel = 0.05,
width = 0.1, start_width = 1 (w_0 is the width at t = 0: a tube that starts as wide as S
allows accepts the most starts with b(0, x0) >= 0), curvature = 0.01. Because the peak speed
also depends on *when* the corridor switches the side by which the tube passes an obstacle
(a switch from "above U" to "right of U" makes the whole tube cross U's face within the few
spans where both are valid), ``"smooth"`` first chooses, per unsafe set, the sides that
switch as rarely as possible (:func:`_fewest_switches`, a greedy interval cover over the
same valid sides); if that LP is infeasible it falls back to the sides of ``"wide"``.
``tube.info["sides"]`` says which was used. On the default robot task the peak face speed
drops from 1.2214 (= max_rate) to about 0.96 m/s, and the peak acceleration from about
10 to about 0.5 m/s^2.

Failure raises :class:`InfeasibleSpecError` naming what could not be met.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.sparse as sp
from numba import njit
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline
from scipy.optimize import linprog

from sttcbf_gym import compile_notice
from sttcbf_gym.barrier import initial_radius, validate_parameters
from sttcbf_gym.spec import Box, Spec, SpecError
from sttcbf_gym.tube_eval import tube_eval, tube_eval_many, tube_values
from sttcbf_gym.validation import check_keys

__all__ = [
    "OBJECTIVE_WEIGHTS",
    "InfeasibleSpecError",
    "Tube",
    "TubeCertificate",
    "resolve_objective_weights",
    "start_partition",
    "synthesize_tube",
]

FloatArray = NDArray[np.float64]
DEGREE = 3

compile_notice.install()  # one line on stderr when the corridor kernels compile (not on a hit)


class InfeasibleSpecError(SpecError):
    """No certified tube exists for the spec under the requested options (or none was found)."""


# --------------------------------------------------------------------------------------------
# B-spline helpers
# --------------------------------------------------------------------------------------------
def _knots(t_c: float, n_spans: int) -> FloatArray:
    inner = np.linspace(0.0, t_c, n_spans + 1)
    return np.concatenate([[0.0] * DEGREE, inner, [t_c] * DEGREE])


def _derivative_matrix(knots: FloatArray, degree: int, n_coef: int) -> sp.csr_matrix:
    """Map control points of a degree-p spline to those of its derivative (degree p - 1)."""
    rows, cols, vals = [], [], []
    for k in range(n_coef - 1):
        denom = knots[k + degree + 1] - knots[k + 1]
        s = degree / denom
        rows += [k, k]
        cols += [k, k + 1]
        vals += [-s, s]
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_coef - 1, n_coef))


def _greville(knots: FloatArray, n_coef: int) -> FloatArray:
    return np.array([knots[k + 1 : k + DEGREE + 1].mean() for k in range(n_coef)])


@dataclass(frozen=True)
class TubeCertificate:
    """Per-constraint margins of a tube; every value >= 0 certifies the constraint for all t.

    Margins are in the units of the state (rates: units per second, per second^2).
    """

    inside_X: float
    min_width: float
    unsafe: tuple[float, ...]
    windows: tuple[float, ...]
    rate: float | None
    accel: float | None
    declared_min_width: float

    @property
    def certified(self) -> bool:
        vals = [self.inside_X, self.min_width - self.declared_min_width]
        vals += [*self.unsafe, *self.windows]
        vals += [v for v in (self.rate, self.accel) if v is not None]
        return all(v >= 0.0 for v in vals)

    def as_dict(self) -> dict[str, Any]:
        return {
            "inside_X": self.inside_X,
            "min_width": self.min_width,
            "declared_min_width": self.declared_min_width,
            "unsafe": list(self.unsafe),
            "windows": list(self.windows),
            "rate": self.rate,
            "accel": self.accel,
            "certified": self.certified,
        }


# the keys of Tube.to_dict / Tube.from_dict
_TUBE_KEYS = ("spec", "knots", "coef", "max_rate", "max_accel", "min_width")


@dataclass
class Tube:
    """gamma_lower, gamma_upper: clamped cubic B-splines on uniform knots over [0, t_c].

    ``coef`` has shape (M, 2n): columns 0..n-1 are gamma_lower, n..2n-1 gamma_upper.
    Outside [0, t_c] the tube is held at its end value with zero derivatives (not certified).
    """

    spec: Spec
    knots: FloatArray
    coef: FloatArray
    max_rate: float | None = None
    max_accel: float | None = None
    min_width: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.n = self.spec.n
        self.t_c = float(self.knots[-1])
        self.n_spans = len(self.knots) - 2 * DEGREE - 1
        self._spline = BSpline(self.knots, self.coef, DEGREE, extrapolate=False)
        # Taylor coefficients of each span at its left end: y, y', y''/2, y'''/6 (from scipy).
        starts = self.knots[DEGREE : DEGREE + self.n_spans]
        mids = starts + 0.5 * np.diff(self.knots[DEGREE : DEGREE + self.n_spans + 1])
        taylor = np.stack(
            [
                self._spline(starts),
                self._spline(starts, nu=1),
                self._spline(starts, nu=2) / 2.0,
                self._spline(mids, nu=3) / 6.0,
            ]
        )  # (4, K, 2n)
        #: the span table of :mod:`sttcbf_gym.tube_eval`: span starts (K,) and Taylor
        #: coefficients (K, 4, 2n); every evaluation of the tube goes through it
        self.span_taylor = np.ascontiguousarray(taylor.transpose(1, 0, 2))
        self.span_starts = np.ascontiguousarray(starts, dtype=np.float64)
        self._cert: TubeCertificate | None = None

    # -- evaluation ---------------------------------------------------------------------------
    def evaluate(self, t: ArrayLike, order: int = 2) -> tuple[FloatArray, ...]:
        """(gamma, gamma_dot, gamma_ddot)[: order + 1], each of shape ``t.shape + (2n,)``.

        Columns 0..n-1 belong to gamma_lower, n..2n-1 to gamma_upper
        (:func:`sttcbf_gym.tube_eval.tube_eval_many`).
        """
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order}")
        tt = np.asarray(t, dtype=np.float64)
        flat = np.ascontiguousarray(tt.reshape(-1))
        out = np.empty((flat.size, order + 1, 2 * self.n))
        tube_eval_many(self.span_starts, self.span_taylor, self.n_spans, self.t_c, flat,
                       order, out)  # fmt: skip
        return tuple(out[:, q].reshape((*tt.shape, 2 * self.n)) for q in range(order + 1))

    def values(self, t: FloatArray) -> FloatArray:
        """gamma at a 1-D array of instants, shape (len(t), 2n) (:func:`tube_values`)."""
        ts = np.ascontiguousarray(t, dtype=np.float64).reshape(-1)
        out = np.empty((ts.size, 2 * self.n))
        tube_values(self.span_starts, self.span_taylor, self.n_spans, self.t_c, ts, out)
        return out

    def evaluate_scalar(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(gamma, gamma_dot, gamma_ddot) at one instant (:func:`tube_eval`)."""
        out = np.empty((3, 2 * self.n))
        tube_eval(self.span_starts, self.span_taylor, self.n_spans, self.t_c, float(t), 2, out)
        return out[0], out[1], out[2]

    def gamma(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(gamma_lower, gamma_upper) at t, each of shape ``t.shape + (n,)``."""
        y = self.evaluate(t, order=0)[0]
        return y[..., : self.n], y[..., self.n :]

    def center_radius(self, t: ArrayLike, order: int = 2) -> tuple[Any, ...]:
        """(c, r, c_dot, r_dot, c_ddot, r_ddot) with c = (gU + gL)/2, r = (gU - gL)/2.

        Entries above the requested order are ``None``.
        """
        vals = self.evaluate(t, order=order)
        n = self.n
        out: list[Any] = []
        for v in vals:
            out += [0.5 * (v[..., n:] + v[..., :n]), 0.5 * (v[..., n:] - v[..., :n])]
        out += [None] * (6 - len(out))
        return tuple(out)

    def span_bounds(self) -> dict[str, FloatArray]:
        """Per span, per column, sup of |gamma_dot| and |gamma_ddot| (convex-hull bounds)."""
        d1 = _derivative_matrix(self.knots, DEGREE, self.coef.shape[0]) @ self.coef
        k1 = self.knots[1:-1]
        d2 = _derivative_matrix(k1, DEGREE - 1, d1.shape[0]) @ d1
        K = self.n_spans
        rate = np.stack([np.abs(d1[s : s + DEGREE]).max(axis=0) for s in range(K)])
        accel = np.stack([np.abs(d2[s : s + DEGREE - 1]).max(axis=0) for s in range(K)])
        return {"rate": rate, "accel": accel}

    @property
    def peak_face_speed(self) -> float:
        """Upper bound of |gamma_dot| over every face and all t in [0, t_c] (m/s).

        The largest |derivative control point| (convex hull property): certified, and tight
        up to the spline's rounding of corners (:meth:`sampled_peaks` gives dense values).
        """
        return float(self.span_bounds()["rate"].max())

    @property
    def peak_face_accel(self) -> float:
        """Upper bound of |gamma_ddot| over every face and all t in [0, t_c] (m/s^2).

        gamma_ddot is piecewise linear, so its control points are its values at the knots and
        the bound is attained.
        """
        return float(self.span_bounds()["accel"].max())

    def sampled_peaks(self, n_samples: int = 20_001) -> dict[str, Any]:
        """Dense-sampled max |gamma_dot| and |gamma_ddot| (overall and per face column).

        Lower bounds of the true peaks (sampling), to set beside :attr:`peak_face_speed`
        and :attr:`peak_face_accel` (upper bounds).
        """
        if not (isinstance(n_samples, int) and n_samples >= 2):
            raise ValueError(f"n_samples must be an int >= 2, got {n_samples!r}")
        t = np.unique(np.concatenate([np.linspace(0.0, self.t_c, n_samples), self.span_starts]))
        _, yd, ydd = self.evaluate(t, order=2)
        speed, accel = np.abs(yd).max(axis=0), np.abs(ydd).max(axis=0)
        return {
            "speed": float(speed.max()),
            "accel": float(accel.max()),
            "speed_per_face": speed.tolist(),
            "accel_per_face": accel.tolist(),
            "n_samples": int(t.size),
        }

    # -- certificate --------------------------------------------------------------------------
    @property
    def certificate(self) -> TubeCertificate:
        if self._cert is None:
            self._cert = certify(self)
        return self._cert

    # -- serialization ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "spec": self.spec.to_dict(),
            "knots": self.knots.tolist(),
            "coef": self.coef.tolist(),
            "max_rate": self.max_rate,
            "max_accel": self.max_accel,
            "min_width": self.min_width,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Tube:
        """From the form of :meth:`to_dict`; unknown or missing keys raise ``ValueError``."""
        check_keys("tube key", d, _TUBE_KEYS)
        missing = [k for k in ("spec", "knots", "coef") if k not in d]
        if missing:
            raise ValueError(f"tube dictionary is missing key {missing[0]!r}")
        return cls(
            Spec.from_dict(d["spec"]),
            np.asarray(d["knots"], dtype=np.float64),
            np.asarray(d["coef"], dtype=np.float64),
            d.get("max_rate"),
            d.get("max_accel"),
            float(d.get("min_width", 0.0)),
        )


# --------------------------------------------------------------------------------------------
# certificate
# --------------------------------------------------------------------------------------------
def _span_times(knots: FloatArray, K: int) -> FloatArray:
    return knots[DEGREE : DEGREE + K + 1]


def _window_spans(a: float, b: float, taus: FloatArray) -> range:
    K = len(taus) - 1
    first = max(0, int(np.searchsorted(taus, a, side="right")) - 1)
    last = min(K - 1, int(np.searchsorted(taus, b, side="left")) - 1)
    return range(first, max(first, last) + 1)


def certify(tube: Tube) -> TubeCertificate:
    """Compute the sound per-constraint margins of ``tube`` (see the module docstring)."""
    spec, n, coef = tube.spec, tube.n, tube.coef
    K = tube.n_spans
    taus = _span_times(tube.knots, K)
    cL, cU = coef[:, :n], coef[:, n:]
    inside_X = float(min((cL - spec.X.lower).min(), (spec.X.upper - cU).min()))
    min_width = float((cU - cL).min())
    unsafe: list[float] = []
    for u in spec.unsafe:
        worst = math.inf
        for s in range(K):
            lo, hi = u.swept(float(taus[s]), float(taus[s + 1]))
            # separation margin of this span: best dimension and side
            below = lo - cU[s : s + DEGREE + 1].max(axis=0)
            above = cL[s : s + DEGREE + 1].min(axis=0) - hi
            worst = min(worst, float(max(below.max(), above.max())))
        unsafe.append(worst)
    windows: list[float] = []
    for w in spec.windows:
        if w.t_start == w.t_end:
            y = tube._spline(np.array([w.t_start]))[0]
            m = min((y[:n] - w.box.lower).min(), (w.box.upper - y[n:]).min())
        else:
            m = math.inf
            for s in _window_spans(w.t_start, w.t_end, taus):
                blk = slice(s, s + DEGREE + 1)
                m = min(m, (cL[blk] - w.box.lower).min(), (w.box.upper - cU[blk]).min())
        windows.append(float(m))
    bounds = tube.span_bounds()
    rate = None if tube.max_rate is None else float(tube.max_rate - bounds["rate"].max())
    accel = None if tube.max_accel is None else float(tube.max_accel - bounds["accel"].max())
    return TubeCertificate(
        inside_X=inside_X,
        min_width=min_width,
        unsafe=tuple(unsafe),
        windows=tuple(windows),
        rate=rate,
        accel=accel,
        declared_min_width=tube.min_width,
    )


# --------------------------------------------------------------------------------------------
# synthesis
# --------------------------------------------------------------------------------------------
@dataclass
class _Problem:
    spec: Spec
    K: int
    knots: FloatArray
    taus: FloatArray
    M: int
    min_width: float
    max_rate: float | None
    max_accel: float | None
    clearance: float
    x0: FloatArray | None
    rho0: float
    cell_size: float
    x0_hi: FloatArray | None = None  # upper corner when x0-awareness covers a box of starts
    min_half_width: float = 0.0  # hard floor of r for all t (never relaxed near x0)
    max_shrink: float | None = None  # r_dot >= -max_shrink (relative degree 2, §10.6)
    initial_rate: FloatArray | None = None  # gamma_dot(0) of both bounds (relative degree 2)

    @property
    def x0_upper(self) -> FloatArray | None:
        return self.x0 if self.x0_hi is None else self.x0_hi


def _grid(prob: _Problem) -> tuple[list[FloatArray], FloatArray, FloatArray]:
    """Rectilinear cells cut by the faces of X, the windows and the inflated unsafe boxes."""
    spec, n, d = prob.spec, prob.spec.n, prob.clearance
    coords: list[FloatArray] = []
    for i in range(n):
        lo, hi = spec.X.lower[i], spec.X.upper[i]
        pts = {lo, hi}
        for w in spec.windows:
            pts.update((w.box.lower[i], w.box.upper[i]))
        for u in spec.unsafe:
            for t in (0.0, spec.t_c):
                b = u.at(t)
                pts.update((b.lower[i] - d, b.upper[i] + d))
        arr = np.array(sorted(p for p in pts if lo <= p <= hi))
        arr = arr[np.concatenate([[True], np.diff(arr) > 1e-9])]
        fine = [arr[0]]
        for a, b in itertools.pairwise(arr):
            m = max(1, math.ceil((b - a) / prob.cell_size - 1e-9))
            fine += list(np.linspace(a, b, m + 1)[1:])
        coords.append(np.array(fine))
    mesh_lo = np.meshgrid(*[c[:-1] for c in coords], indexing="ij")
    mesh_hi = np.meshgrid(*[c[1:] for c in coords], indexing="ij")
    cell_lo = np.stack([m.ravel() for m in mesh_lo], axis=-1)
    cell_hi = np.stack([m.ravel() for m in mesh_hi], axis=-1)
    return coords, cell_lo, cell_hi


def _tied_windows(prob: _Problem) -> list[list[int]]:
    """For each control point, the reach windows that constrain it (conservatively)."""
    tied: list[list[int]] = [[] for _ in range(prob.M)]
    for m, w in enumerate(prob.spec.windows):
        if w.t_start == w.t_end:
            dm = BSpline.design_matrix(np.array([w.t_start]), prob.knots, DEGREE).toarray()[0]
            ks = [int(k) for k in np.flatnonzero(dm > 1e-12)]
        else:
            ks = sorted(
                {k for s in _window_spans(w.t_start, w.t_end, prob.taus) for k in range(s, s + 4)}
            )
        for k in ks:
            tied[k].append(m)
    return tied


HOLD = DEGREE  # control points a corridor cell is held, so one span sees at most two cells


def _blocked_spans(prob: _Problem, coords: list[FloatArray], shape: tuple[int, ...]) -> Any:
    """blocked[s] (shape (K,) + grid shape): cells met by an inflated unsafe box swept over
    span s. The grid is rectilinear, so the cells met on each axis are one index range."""
    spec, K, d, eps = prob.spec, prob.K, prob.clearance, 1e-9
    blocked = np.zeros((K, *shape), dtype=bool)
    taus = prob.taus
    for u in spec.unsafe:
        lo, hi = u.swept(taus[:-1], taus[1:])  # (K, n), exact for the piecewise-linear motion
        lo, hi = lo - d, hi + d
        # cell i of axis a is met iff cell_lo < hi - eps and lo + eps < cell_hi
        first = [np.searchsorted(c[1:], lo[:, a] + eps, side="right") for a, c in enumerate(coords)]
        stop = [np.searchsorted(c[:-1], hi[:, a] - eps, side="left") for a, c in enumerate(coords)]
        spans = range(1) if u.is_static else range(K)
        for s in spans:
            idx = tuple(slice(int(f[s]), int(e[s])) for f, e in zip(first, stop))  # noqa: B905
            if u.is_static:
                blocked[(slice(None), *idx)] = True
            else:
                blocked[(s, *idx)] = True
    return blocked.reshape(K, -1)


def _window_mask(box: Box, coords: list[FloatArray], shape: tuple[int, ...]) -> Any:
    """Cells inside ``box`` (up to 1e-9), as a flat boolean mask."""
    eps = 1e-9
    mask = np.zeros(shape, dtype=bool)
    idx = tuple(
        slice(int(np.searchsorted(c[:-1], box.lower[a] - eps, side="left")),
              int(np.searchsorted(c[1:], box.upper[a] + eps, side="right")))
        for a, c in enumerate(coords)
    )
    mask[idx] = True
    return mask.ravel()


@dataclass
class _Moves:
    """Moves of the corridor graph per (cell, offset): target, hold length, cost, corners."""

    offsets: NDArray[np.int64]  # (J, n)
    target: NDArray[np.int64]  # (C, J), -1 outside the grid
    tau: NDArray[np.int64]  # (C, J) control points the source cell is held
    cost: FloatArray  # (C, J)
    corners: NDArray[np.int64]  # (C, J, 2^n - 2), other cells of the block of the move
    n_corners: NDArray[np.int64]  # (J,)
    vmax_h: float  # largest displacement per control point at the rate bound (inf: none)


def _moves(prob: _Problem, shape: tuple[int, ...], centers: FloatArray, sizes: FloatArray,
           tiny: float, with_jumps: bool = False) -> _Moves:
    """Every move to the 3^n - 1 neighbouring cells, with the cells of the block it crosses
    (``subs``: the corners of the block other than source and target, per offset), and with
    ``with_jumps`` the straight jumps over one cell along an axis (the middle cell free)."""
    n = len(shape)
    offsets = np.stack(np.meshgrid(*[[-1, 0, 1]] * n, indexing="ij"), -1).reshape(-1, n)
    offsets = offsets[np.any(offsets != 0, axis=1)]
    eye = np.eye(n, dtype=np.int64)
    jumps = np.concatenate([2 * eye, -2 * eye]) if with_jumps else np.zeros((0, n), np.int64)
    cube = np.stack(np.meshgrid(*[[0, 1]] * n, indexing="ij"), -1).reshape(-1, n)
    J = offsets.shape[0]
    subs = np.zeros((J + jumps.shape[0], max(1, 2**n - 2), n), dtype=np.int64)
    n_corners = np.zeros(J + jumps.shape[0], dtype=np.int64)
    for j, off in enumerate(offsets):
        support = (off != 0).astype(np.int64)
        for sub in cube:
            if np.any(sub * support != sub) or not np.any(sub) or np.array_equal(sub, support):
                continue
            subs[j, n_corners[j]] = sub * off
            n_corners[j] += 1
    subs[J:, 0] = jumps // 2
    n_corners[J:] = 1
    vmax_h = (prob.max_rate if prob.max_rate is not None else math.inf) * prob.spec.t_c / prob.K
    offsets = np.concatenate([offsets, jumps])
    target, tau, cost, corners = _move_table(
        np.array(shape, dtype=np.int64), offsets, subs, n_corners, centers, sizes, vmax_h,
        prob.M, HOLD, tiny,
    )
    return _Moves(offsets, target, tau, cost, corners, n_corners, vmax_h)


@njit(cache=True, nogil=True)
def _move_table(
    shape: Any, offsets: Any, subs: Any, n_corners: Any, centers: Any, sizes: Any,
    vmax_h: float, M: int, hold: int, tiny: float,
) -> tuple[Any, Any, Any, Any]:  # pragma: no cover - compiled
    C, n = centers.shape
    J = offsets.shape[0]
    target = np.full((C, J), -1, dtype=np.int64)
    tau = np.zeros((C, J), dtype=np.int64)
    cost = np.zeros((C, J))
    corners = np.zeros((C, J, subs.shape[1]), dtype=np.int64)
    strides = np.ones(n, dtype=np.int64)
    for a in range(n - 2, -1, -1):
        strides[a] = strides[a + 1] * shape[a + 1]
    pos = np.zeros(n, dtype=np.int64)
    for c in range(C):
        rem = c
        for a in range(n):
            pos[a] = rem // strides[a]
            rem -= pos[a] * strides[a]
        for j in range(J):
            inside = True
            c2 = 0
            for a in range(n):
                p = pos[a] + offsets[j, a]
                if p < 0 or p >= shape[a]:
                    inside = False
                    break
                c2 += p * strides[a]
            if not inside:
                continue
            target[c, j] = c2
            delta, crossing, sq = 0.0, 0.0, 0.0
            for a in range(n):
                dc = centers[c2, a] - centers[c, a]
                delta = max(delta, abs(dc))
                cross = 0.5 * (sizes[c, a] + sizes[c2, a])
                if abs(offsets[j, a]) == 2:  # a jump also crosses the middle cell
                    cross += sizes[c + (offsets[j, a] // 2) * strides[a], a]
                crossing = max(crossing, cross)
                sq += dc * dc
            # half of each cell is crossed at the rate bound
            steps = min(np.ceil(min(delta, crossing) / vmax_h - 1e-9), float(M))
            tau[c, j] = max(hold, int(steps))
            cost[c, j] = math.sqrt(sq) + tiny
            for q in range(n_corners[j]):
                cq = 0
                for a in range(n):
                    cq += (pos[a] + subs[j, q, a]) * strides[a]
                corners[c, j, q] = cq
    return target, tau, cost, corners


@njit(cache=True, nogil=True)
def _corridor_dp(
    allowed: Any, free: Any, start_cells: Any, target: Any, tau: Any, cost: Any,
    corners: Any, n_corners: Any, hold: int, tiny: float, centers: Any, next_win: Any,
    win_lo: Any, win_hi: Any, rest: Any, ub: float, shape: Any, due: Any, due_win: Any,
    idx_lo: Any, idx_hi: Any, reach: int, vmax_h: float,
) -> tuple[Any, Any, Any, bool]:  # pragma: no cover - compiled
    """Shortest path through the time-expanded corridor graph, layer by layer.

    Every edge goes from control point k to a later one, so relaxing the layers in order of
    k is exact (the same distances as Dijkstra on the graph). dist keeps only the layers a
    move can reach (a ring buffer); pred[k, c] records how (k, c) was reached: -2 from the
    source, -3 by staying in c, j >= 0 by move j (the source cell follows from the offset).
    A node whose distance plus a lower bound of the cost still to come exceeds ``ub`` is not
    expanded: it lies on no path of cost <= ub. The bound: the distance from the cell centre
    to the box of the centres of the next window's cells (``next_win[k]``, boxes ``win_lo``,
    ``win_hi``), plus ``rest``, the box-to-box distances of the windows after it.
    A node that cannot be in window ``due_win[k]`` (cell indices ``idx_lo`` .. ``idx_hi``
    per axis) by its first tied control point ``due[k]`` is not expanded either: every move
    holds its cell >= ``hold`` control points and advances <= ``reach`` cells per axis, and
    holds it >= (Chebyshev displacement of the centre) / ``vmax_h`` control points (the
    move's tau, :func:`_move_table`), so the moves to the window take >= the Chebyshev
    distance to the box of its cell centres / ``vmax_h``.
    """
    n = centers.shape[1]
    strides = np.ones(n, dtype=np.int64)
    for a in range(n - 2, -1, -1):
        strides[a] = strides[a + 1] * shape[a + 1]
    M, C = allowed.shape
    J = target.shape[1]
    tmax = 1
    for c in range(C):
        for j in range(J):
            if target[c, j] >= 0 and tau[c, j] > tmax:
                tmax = tau[c, j]
    B = tmax + 1
    dist = np.full((B, C), np.inf)
    pred = np.full((M, C), -1, dtype=np.int8)
    reached = np.zeros(M, dtype=np.bool_)
    # run[k, c]: consecutive allowed control points from k (capped: no move needs more)
    run = np.zeros((M + 1, C), dtype=np.int32)
    for k in range(M - 1, -1, -1):
        for c in range(C):
            if allowed[k, c]:
                run[k, c] = min(run[k + 1, c] + 1, tmax)
    for c in start_cells:
        dist[0, c] = tiny
        pred[0, c] = -2
    last = np.full(C, np.inf)
    pending = len(start_cells)  # finite labels in the ring buffer
    cut = False  # whether ub skipped a node (else the result is that of the plain search)
    for k in range(M):
        if pending == 0:
            break  # no later layer can be reached
        row = k % B
        for c in range(C):
            d = dist[row, c]
            if d == np.inf:
                continue
            pending -= 1
            reached[k] = True
            if ub < np.inf:
                m = next_win[k]
                gap = 0.0
                for a in range(n):
                    e = max(win_lo[m, a] - centers[c, a], centers[c, a] - win_hi[m, a], 0.0)
                    gap += e * e
                if d + math.sqrt(gap) + rest[m] > ub:
                    cut = True
                    continue
            m = due_win[k]
            if m >= 0:
                cells, cheb, rem = 0, 0.0, c
                for a in range(n):
                    p = rem // strides[a]
                    rem -= p * strides[a]
                    cells = max(cells, idx_lo[m, a] - p, p - idx_hi[m, a])
                    cheb = max(cheb, win_lo[m, a] - centers[c, a], centers[c, a] - win_hi[m, a])
                # 1e-5: the moves round tau up from (displacement / vmax_h - 1e-9) each
                need = max(hold * ((cells + reach - 1) // reach), cheb / vmax_h - 1e-5)
                if k + need > due[k]:
                    continue
            if k + 1 < M and run[k, c] >= 1 and allowed[k + 1, c]:
                r1 = (k + 1) % B
                if d + tiny < dist[r1, c]:
                    pending += dist[r1, c] == np.inf
                    dist[r1, c] = d + tiny
                    pred[k + 1, c] = -3
            r = run[k, c]
            if r < hold:
                continue
            for j in range(J):
                c2 = target[c, j]
                t = tau[c, j]
                if c2 < 0 or t > r or k + t >= M:
                    continue
                nd = d + cost[c, j]
                r2 = (k + t) % B
                # cheapest test first: most relaxations do not improve the label
                if not nd < dist[r2, c2] or not allowed[k + t, c2]:
                    continue
                ok = True
                for q in range(n_corners[j]):
                    if not free[k + t - 1, corners[c, j, q]]:
                        ok = False
                        break
                if ok:
                    pending += dist[r2, c2] == np.inf
                    dist[r2, c2] = nd
                    pred[k + t, c2] = j
        if k == M - 1:
            last[:] = dist[row]
        dist[row, :] = np.inf
    return last, pred, reached, cut


#: cost budgets of the corridor search: (multiple of a lower bound of the path cost, plus a
#: fraction of the extent of X); the last, unbounded, pass is the plain search: it runs only
#: when no path fits the budget
CORRIDOR_BUDGET: tuple[tuple[float, float], ...] = ((1.25, 0.15), (math.inf, 0.0))


@dataclass
class _CostToGo:
    """Lower bound of the corridor cost from a cell centre at control point k: distance to the
    box of the centres of the next window's cells, plus the box-to-box distances after it."""

    next_win: NDArray[np.int64]  # (M,) first window whose tied control points reach k
    lo: FloatArray  # (W, n)
    hi: FloatArray
    rest: FloatArray  # (W,)
    due: NDArray[np.int64]  # (M,) first tied control point of the next window not yet begun
    due_win: NDArray[np.int64]  # (M,) that window, -1 after the last one has begun
    idx_lo: NDArray[np.int64]  # (W, n) index range of each window's cells
    idx_hi: NDArray[np.int64]

    def at(self, k: int, x: FloatArray) -> float:
        m = int(self.next_win[k])
        gap = np.maximum(np.maximum(self.lo[m] - x, x - self.hi[m]), 0.0)
        return float(np.linalg.norm(gap)) + float(self.rest[m])


def _cost_to_go(
    prob: _Problem, tied: list[list[int]], masks: list[Any], centers: FloatArray,
    shape: tuple[int, ...],
) -> _CostToGo:
    W = len(prob.spec.windows)
    lo = np.array([centers[mk].min(axis=0) if mk.any() else w.box.lower
                   for mk, w in zip(masks, prob.spec.windows)])  # noqa: B905
    hi = np.array([centers[mk].max(axis=0) if mk.any() else w.box.upper
                   for mk, w in zip(masks, prob.spec.windows)])  # noqa: B905
    last_cp = np.full(W, -1, dtype=np.int64)
    for k, ms in enumerate(tied):
        for m in ms:
            last_cp[m] = max(last_cp[m], k)
    # windows are in time order; a control point after every tied one belongs to the last
    next_win = np.full(prob.M, W - 1, dtype=np.int64)
    for k in range(prob.M):
        later = np.flatnonzero(last_cp >= k)
        if later.size:
            next_win[k] = int(later.min())
    step = np.zeros(W)
    gaps = np.maximum(np.maximum(lo[1:] - hi[:-1], lo[:-1] - hi[1:]), 0.0)
    step[:-1] = np.linalg.norm(gaps, axis=1)
    rest = np.cumsum(step[::-1])[::-1]  # window m -> m + 1 -> ... -> the last window
    first_cp = np.full(W, prob.M, dtype=np.int64)
    for k in range(len(tied) - 1, -1, -1):
        for m in tied[k]:
            first_cp[m] = k
    due = np.zeros(prob.M, dtype=np.int64)
    due_win = np.full(prob.M, -1, dtype=np.int64)
    for k in range(prob.M):
        later = np.flatnonzero(first_cp > k)
        if later.size:
            due_win[k] = int(later[np.argmin(first_cp[later])])
            due[k] = int(first_cp[due_win[k]])
    idx = [np.stack(np.unravel_index(np.flatnonzero(mk), shape), axis=-1) for mk in masks]
    idx_lo = np.array([i.min(axis=0) if i.size else np.zeros(len(shape), int) for i in idx])
    idx_hi = np.array([i.max(axis=0) if i.size else np.full(len(shape), -1) for i in idx])
    return _CostToGo(next_win, lo, hi, rest, due, due_win, idx_lo.astype(np.int64),
                     idx_hi.astype(np.int64))


def _search(prob: _Problem, jumps: bool = False) -> tuple[FloatArray, FloatArray] | str:
    """Corridor search; returns per-control-point cell boxes (lo, hi) or a failure reason.

    Graph nodes are (control point k, cell c). A move c -> c' (face- or corner-adjacent, the
    whole block of cells between them free) occupies c for tau >= 3 control points, with tau
    large enough to cross at the rate bound; so any four consecutive control points lie in at
    most two neighbouring cells whose bounding box is free of every swept unsafe box.
    """
    spec, M, K = prob.spec, prob.M, prob.K
    coords, cell_lo, cell_hi = _grid(prob)
    C = cell_lo.shape[0]
    shape = tuple(len(c) - 1 for c in coords)
    eps = 1e-9
    blocked_span = _blocked_spans(prob, coords, shape)
    # free[k, c]: no unsafe box meets cell c on any span of control point k (spans k-3 .. k)
    hit = np.zeros((M, C), dtype=bool)
    for d in range(DEGREE + 1):
        hit[d : d + K] |= blocked_span
    free = ~hit
    allowed = free.copy()
    masks = [_window_mask(w.box, coords, shape) for w in spec.windows]
    tied = _tied_windows(prob)
    for k, ms in enumerate(tied):
        for m in ms:
            allowed[k] &= masks[m]
    centers = 0.5 * (cell_lo + cell_hi)
    tiny = 1e-6
    mv = _moves(prob, shape, centers, cell_hi - cell_lo, tiny, jumps)
    start_cells = np.flatnonzero(allowed[0])
    if prob.x0 is not None:
        inside = np.all(cell_lo[start_cells] <= prob.x0_upper + eps, axis=1) & np.all(
            cell_hi[start_cells] >= prob.x0 - eps, axis=1
        )
        if np.any(inside):
            start_cells = start_cells[inside]
    if not start_cells.size:
        return "no free cell of the initial set at t = 0"
    bound = _cost_to_go(prob, tied, masks, centers, shape)
    start = start_cells.astype(np.int64)
    lb = tiny + float(np.min([bound.at(0, centers[c]) for c in start]))
    extent = float(spec.X.size.max())
    for factor, slack in CORRIDOR_BUDGET:
        # first with a cost budget (exact whenever a path within it exists), then without
        ub = factor * lb + slack * extent if math.isfinite(factor) else math.inf
        last, pred, reached, cut = _corridor_dp(
            allowed, free, start, mv.target, mv.tau, mv.cost, mv.corners, mv.n_corners, HOLD,
            tiny, centers, bound.next_win, bound.lo, bound.hi, bound.rest, ub,
            np.array(shape, dtype=np.int64), bound.due, bound.due_win, bound.idx_lo,
            bound.idx_hi, 2 if jumps else 1, mv.vmax_h,
        )
        best = int(np.argmin(last))
        if math.isfinite(last[best]) or not cut:
            break  # found, or the budget skipped nothing: a larger one finds nothing either
    if not math.isfinite(last[best]):
        kmax = int(np.flatnonzero(reached).max())
        return f"corridor search reached control point {kmax} of {M - 1}"
    cell_of = _path_cells(pred, best, mv, shape)
    pos = np.stack(np.unravel_index(np.arange(C), shape), axis=-1)
    cell_of = _retime(cell_of, centers, allowed, free, pos, shape)
    return cell_lo[cell_of], cell_hi[cell_of]


def _path_cells(
    pred: NDArray[np.int8], best: int, mv: _Moves, shape: tuple[int, ...]
) -> NDArray[np.int64]:
    """The cell of every control point on the path that ends in cell ``best`` at k = M - 1."""
    M = pred.shape[0]
    cell_of = np.empty(M, dtype=np.int64)
    k, c, nxt_k = M - 1, best, M
    while True:
        cell_of[k:nxt_k] = c
        nxt_k = k
        how = int(pred[k, c])
        if how == -2:
            break
        if how == -3:
            k -= 1
            continue
        p = np.unravel_index(c, shape)
        c = int(np.ravel_multi_index(tuple(np.subtract(p, mv.offsets[how])), shape))
        k -= int(mv.tau[c, how])
    return cell_of


def _retime(
    cell_of: NDArray[np.int64],
    centers: FloatArray,
    allowed: NDArray[np.bool_],
    free: NDArray[np.bool_],
    pos: NDArray[np.int64],
    shape: tuple[int, ...],
) -> NDArray[np.int64]:
    """Spread the path's control points over its cells in proportion to the distance covered.

    Dijkstra fixes the cell sequence but not its timing (stays cost nothing), and a path that
    idles early must rush later, which the rate bound forbids. The retimed path is kept only
    if every node is still allowed and every corner block still free; otherwise the original.
    """
    M = cell_of.size
    change = np.flatnonzero(np.diff(cell_of)) + 1
    starts = np.concatenate([[0], change])
    cells = cell_of[starts]
    m = cells.size
    if m < 3:
        return cell_of
    d = np.abs(np.diff(centers[cells], axis=0)).max(axis=1)  # Chebyshev: per-axis rate bound
    weight = np.zeros(m)
    weight[:-1] += 0.5 * d
    weight[1:] += 0.5 * d
    least = np.full(m, HOLD)
    least[0] = least[-1] = 1
    extra = M - int(least.sum())
    if extra < 0 or weight.sum() <= 0:
        return cell_of
    share = extra * weight / weight.sum()
    lengths = least + np.floor(share).astype(np.int64)
    rem = M - int(lengths.sum())
    lengths[np.argsort(-(share - np.floor(share)))[:rem]] += 1
    new = np.repeat(cells, lengths)
    if not allowed[np.arange(M), new].all():
        return cell_of
    for k in np.flatnonzero(np.diff(new)) + 1:
        a, b = pos[new[k - 1]], pos[new[k]]
        if np.count_nonzero(b - a) > 1 or np.abs(b - a).max() > 1:
            # every cell of the block between a and b (corners of a diagonal move, the
            # middle cell of a jump)
            block = np.ix_(*[np.arange(min(p, q), max(p, q) + 1) for p, q in zip(a, b)])  # noqa: B905
            if not free[k - 1].reshape(shape)[block].all():
                return cell_of
    return new


def _sides(
    prob: _Problem, cp_lo: FloatArray, cp_hi: FloatArray, fewest_switches: bool = False
) -> tuple[FloatArray, FloatArray]:
    """Per control point: lower bound for gamma_lower and upper bound for gamma_upper.

    For each span and unsafe set, the separating (dimension, side) is one along which the
    path's cell box is clear of the swept box. Spans with a single such choice are fixed
    first; where several are possible (cells cut at obstacle faces often touch an obstacle
    diagonally, a tie), the choice keeps at least ``min_width`` of room in its dimension if
    it can (largest gap among those), else the one with the most room: a tie broken towards
    the wrong dimension can pinch the corridor between two obstacles. The room counts the
    point windows and what the rate bound lets the other control points' bounds reach
    (:func:`_resolve_ties`): a side that a window shortly after (or before) excludes has
    no room.
    """
    spec, n, M = prob.spec, prob.spec.n, prob.M
    lbL = np.tile(spec.X.lower, (M, 1))
    ubU = np.tile(spec.X.upper, (M, 1))
    # a point window bounds the tube's value at its instant, not the control points (the LP
    # constrains that value), yet it limits the room there as much: the ties below count it
    pt_lo, pt_hi = lbL.copy(), ubU.copy()
    for k, ms in enumerate(_tied_windows(prob)):
        for m in ms:
            w = spec.windows[m]
            lo_k, hi_k = (lbL, ubU) if w.t_start != w.t_end else (pt_lo, pt_hi)
            lo_k[k] = np.maximum(lo_k[k], w.box.lower)
            hi_k[k] = np.minimum(hi_k[k], w.box.upper)

    K = prob.K
    # bounding box of the path's cells over each span (control points s .. s + 3)
    box_lo = np.lib.stride_tricks.sliding_window_view(cp_lo, DEGREE + 1, axis=0).min(axis=-1)
    box_hi = np.lib.stride_tricks.sliding_window_view(cp_hi, DEGREE + 1, axis=0).max(axis=-1)
    pending = []
    for u in spec.unsafe:
        if fewest_switches:
            for blk, lo, hi, j in _fewest_switches(prob, u, cp_lo, cp_hi):
                _apply_side(lbL, ubU, blk.start, blk.stop, lo, hi, j)
            continue
        lo, hi = u.swept(prob.taus[:-1], prob.taus[1:])  # (K, n)
        lo, hi = lo - prob.clearance, hi + prob.clearance
        gaps = np.concatenate([lo - box_hi, box_lo - hi], axis=1)  # below (dims), above (dims)
        valid = gaps >= -1e-9
        n_valid = valid.sum(axis=1)
        choice = np.where(n_valid == 1, np.argmax(valid, axis=1), np.argmax(gaps, axis=1))
        single = n_valid <= 1
        for j in range(2 * n):  # min/max commute: the single choices in any order
            sel = single & (choice == j)
            if not sel.any():
                continue
            face = np.where(sel, lo[:, j] if j < n else hi[:, j - n], np.inf if j < n else -np.inf)
            for dk in range(DEGREE + 1):
                if j < n:
                    ubU[dk : dk + K, j] = np.minimum(ubU[dk : dk + K, j], face)
                else:
                    lbL[dk : dk + K, j - n] = np.maximum(lbL[dk : dk + K, j - n], face)
        tie = np.flatnonzero(~single)
        pending.append((tie, lo[tie], hi[tie], gaps[tie], valid[tie]))
    if pending:  # the ties, in order, each seeing the choices before it
        spans, lo, hi, gaps, valid = (np.concatenate(a) for a in zip(*pending))  # noqa: B905
        rate = -1.0 if prob.max_rate is None else float(prob.max_rate)
        _resolve_ties(lbL, ubU, pt_lo, pt_hi, _greville(prob.knots, M), spans, lo, hi, gaps,
                      valid, float(prob.min_width), rate, REACH)  # fmt: skip
    return lbL, ubU


#: control points on either side of a span whose bounds its side tie looks at (_resolve_ties)
REACH = 4 * (DEGREE + 1)


@njit(cache=True, nogil=True)
def _resolve_ties(lbL: FloatArray, ubU: FloatArray, pt_lo: FloatArray, pt_hi: FloatArray,
                  grev: FloatArray, spans: NDArray[np.int64], lo: FloatArray, hi: FloatArray,
                  gaps: FloatArray, valid: NDArray[np.bool_], min_width: float, max_rate: float,
                  reach: int) -> None:  # fmt: skip
    """The side of each tie (:func:`_sides`; span ``spans[q]``, swept box [lo[q], hi[q]],
    ``gaps[q]`` and ``valid[q]`` per side: j < n below it on axis j, else above it on axis
    j - n), in order, each applied to lbL, ubU before the next: of the valid sides that keep
    min_width of room on the span's control points, the one with the largest gap, else the
    one with the most room. The room is taken within the control points' bounds (the larger
    of lbL, pt_lo; the smaller of ubU, pt_hi), tightened by those of the ``reach`` control
    points on either side through the rate bound (max_rate < 0: none): the LP's
    |gamma_dot| <= max_rate holds on the derivative's control points, so control point k
    lies within max_rate |g_k - g_j| of the bounds of control point j (Greville abscissae
    ``grev``). A tie-break, not a certificate: the LP certifies whatever is chosen."""
    M, n = lbL.shape
    for q in range(spans.size):
        b0, b1 = spans[q], spans[q] + DEGREE + 1
        w0, w1 = (max(b0 - reach, 0), min(b1 + reach, M)) if max_rate >= 0.0 else (b0, b0)
        pick, pick_gap, most, most_room = -1, -np.inf, -1, -np.inf
        for j in range(2 * n):
            if not valid[q, j]:
                continue
            i = j % n
            room = np.inf
            for k in range(b0, b1):
                lo_k, hi_k = max(lbL[k, i], pt_lo[k, i]), min(ubU[k, i], pt_hi[k, i])
                for jj in range(w0, w1):
                    d = max_rate * abs(grev[k] - grev[jj])
                    lo_k = max(lo_k, max(lbL[jj, i], pt_lo[jj, i]) - d)
                    hi_k = min(hi_k, min(ubU[jj, i], pt_hi[jj, i]) + d)
                r = min(hi_k, lo[q, i]) - lo_k if j < n else hi_k - max(lo_k, hi[q, i])
                room = min(room, r)
            if room >= min_width + 1e-6 and (pick < 0 or gaps[q, j] > pick_gap):
                pick, pick_gap = j, gaps[q, j]
            if most < 0 or room > most_room:
                most, most_room = j, room
        _apply_side(lbL, ubU, b0, b1, lo[q], hi[q], pick if pick >= 0 else most)


@njit(cache=True, nogil=True)
def _apply_side(lbL: FloatArray, ubU: FloatArray, k0: int, k1: int, lo: FloatArray,
                hi: FloatArray, j: int) -> None:
    """Keep control points k0 .. k1 - 1 on side j of the swept box [lo, hi] (j < n: below
    it on axis j, else above it on axis j - n)."""
    n = lo.size
    for k in range(k0, k1):
        if j < n:
            ubU[k, j] = min(ubU[k, j], lo[j])
        else:
            lbL[k, j - n] = max(lbL[k, j - n], hi[j - n])


def _fewest_switches(
    prob: _Problem, u: Any, cp_lo: FloatArray, cp_hi: FloatArray
) -> list[tuple[slice, FloatArray, FloatArray, int]]:
    """Separating (dimension, side) per span for one unsafe set, switching as rarely as possible.

    A switch of side (e.g. from "above the obstacle" to "right of it") makes the whole tube
    cross the obstacle's face within the few spans where both are valid, which sets its
    peak face speed. Greedy interval cover (optimal for the number of switches): at each
    span keep the current side while it is valid, else take the valid side that stays
    valid the longest; spans with no valid side take the largest gap (as :func:`_sides`).
    """
    K, n = prob.K, prob.spec.n
    swept, gaps = [], np.empty((K, 2 * n))
    for s in range(K):
        lo, hi = u.swept(float(prob.taus[s]), float(prob.taus[s + 1]))
        lo, hi = lo - prob.clearance, hi + prob.clearance
        blk = slice(s, s + DEGREE + 1)
        box_lo, box_hi = cp_lo[blk].min(axis=0), cp_hi[blk].max(axis=0)
        gaps[s] = np.concatenate([lo - box_hi, box_lo - hi])
        swept.append((blk, lo, hi))
    valid = gaps >= -1e-9
    run = np.zeros((K + 1, 2 * n), dtype=np.int64)  # consecutive valid spans from s on
    for s in range(K - 1, -1, -1):
        run[s] = np.where(valid[s], run[s + 1] + 1, 0)
    out, cur = [], -1
    for s, (blk, lo, hi) in enumerate(swept):
        if cur < 0 or not valid[s, cur]:
            cur = int(np.argmax(run[s])) if valid[s].any() else -1
        out.append((blk, lo, hi, cur if cur >= 0 else int(np.argmax(gaps[s]))))
    return out


@dataclass
class _LPOptions:
    rates: bool = True
    width: bool = True
    x0: bool = True
    objective: str = "wide"
    weights: dict[str, float] | None = None


#: objectives of :func:`synthesize_tube` and their weights (defaults; module docstring)
OBJECTIVE_WEIGHTS: dict[str, dict[str, float]] = {
    "wide": {"min_width": 0.5, "curvature": 0.25},
    "smooth": {"speed": 1.0, "accel": 0.05, "width": 0.1, "start_width": 1.0, "curvature": 0.01},
}


def resolve_objective_weights(
    objective: str, weights: Mapping[str, float] | None = None
) -> dict[str, float]:
    """The weights of ``objective`` with ``weights`` overriding the defaults (validated)."""
    if objective not in OBJECTIVE_WEIGHTS:
        raise ValueError(
            f"objective must be one of {sorted(OBJECTIVE_WEIGHTS)}, got {objective!r}"
        )
    out = dict(OBJECTIVE_WEIGHTS[objective])
    for key, val in (weights or {}).items():
        if key not in out:
            raise ValueError(
                f"unknown weight {key!r} for objective {objective!r}; valid: {sorted(out)}"
            )
        if not (isinstance(val, int | float) and math.isfinite(val) and val >= 0):
            raise ValueError(f"weight {key!r} must be a finite number >= 0, got {val!r}")
        out[key] = float(val)
    return out


@dataclass
class _LPObjective:
    """Cost of one dimension's LP and the epigraph rows/variables it appends.

    The LP variables of a dimension are ``[L, U, sL, sU, m]`` (:func:`_lp_structure`) followed
    by ``n_extra`` epigraph variables; ``rows @ z <= 0`` are their defining rows.
    """

    cost: FloatArray  # times E_i (dimensionless after :meth:`for_extent`)
    n_extra: int
    rows: sp.csr_matrix

    def for_extent(self, E: float) -> FloatArray:
        return self.cost / E

    def extend(self, A: sp.csr_matrix) -> sp.csr_matrix:
        """``A`` (rows over the base variables) with the epigraph columns and rows added."""
        if not self.n_extra:
            return A
        wide = sp.hstack([A, sp.csr_matrix((A.shape[0], self.n_extra))], format="csr")
        return sp.vstack([wide, self.rows], format="csr")


def _lp_objective(
    prob: _Problem, objective: str, weights: Mapping[str, float] | None
) -> _LPObjective:
    """The LP objective of one dimension (module docstring, "Objectives"); constraints of the
    certificate are not touched, only epigraph rows of the new variables are added."""
    w = resolve_objective_weights(objective, weights)
    M = prob.M
    nq = M - 2
    nv = 4 * M - 3  # [L, U, sL, sU, m]
    cost = np.zeros(nv)
    cost[:M] = 1.0 / M  # - mean width = mean(L) - mean(U)
    cost[M : 2 * M] = -1.0 / M
    cost[2 * M : 2 * M + 2 * nq] = w["curvature"]
    if objective == "wide":
        cost[-1] = -w["min_width"]
        return _LPObjective(cost, 0, sp.csr_matrix((0, nv)))
    cost[: 2 * M] *= w["width"]
    cost[0] += w["start_width"]  # - (U(0) - L(0)): clamped splines start at their first point
    cost[M] -= w["start_width"]
    t_c = prob.spec.t_c
    D1 = _derivative_matrix(prob.knots, DEGREE, M)
    D2 = _derivative_matrix(prob.knots[1:-1], DEGREE - 1, M - 1) @ D1
    rows = []
    for D, col in ((D1, nv), (D2, nv + 1)):  # |D c_L|, |D c_U| <= epigraph variable
        r = D.shape[0]
        z = sp.csr_matrix((r, M))
        ep = sp.csr_matrix((np.full(r, -1.0), (np.arange(r), np.full(r, col - nv))),
                           shape=(r, 2))
        rest = sp.csr_matrix((r, nv - 2 * M))
        for aL, aU in ((D, z), (-D, z), (z, D), (z, -D)):
            rows.append(sp.hstack([aL, aU, rest, ep], format="csr"))
    extra = np.array([w["speed"] * t_c, w["accel"] * t_c**2])  # v t_c / E, a t_c^2 / E
    return _LPObjective(np.concatenate([cost, extra]), 2, sp.vstack(rows, format="csr"))


def _lp_structure(prob: _Problem) -> tuple[sp.csr_matrix, list[tuple[str, int]]]:
    """Constraint matrix of one dimension's LP (identical for every dimension).

    Variable layout: [L (M), U (M), sL (M-2), sU (M-2), m]. Returns the matrix and the row
    groups (name, count) in order, so right-hand sides can be filled per dimension.
    """
    M = prob.M
    nq = M - 2
    D1 = _derivative_matrix(prob.knots, DEGREE, M)
    D2 = _derivative_matrix(prob.knots[1:-1], DEGREE - 1, M - 1) @ D1
    I_M = sp.identity(M, format="csr")
    Q = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(nq, M), format="csr")
    Iq = sp.identity(nq, format="csr")

    def blk(aL: Any, aU: Any, asL: Any = None, asU: Any = None, am: Any = None) -> Any:
        r = aL.shape[0]
        z = sp.csr_matrix((r, nq))
        return sp.hstack(
            [aL, aU, z if asL is None else asL, z if asU is None else asU,
             sp.csr_matrix((r, 1)) if am is None else am],
            format="csr",
        )

    zM = sp.csr_matrix((M, M))
    zq = sp.csr_matrix((nq, M))
    rows: list[Any] = []
    groups: list[tuple[str, int]] = []
    rows.append(blk(I_M, -I_M))  # L - U <= -w_min
    groups.append(("width", M))
    rows.append(blk(I_M, -I_M, am=sp.csr_matrix(np.ones((M, 1)))))  # m <= U - L
    groups.append(("zero", M))
    rows += [blk(Q, zq, asL=-Iq), blk(-Q, zq, asL=-Iq), blk(zq, Q, asU=-Iq), blk(zq, -Q, asU=-Iq)]
    groups.append(("zero", 4 * nq))
    if prob.max_rate is not None:
        z1 = sp.csr_matrix(D1.shape)
        rows += [blk(D1, z1), blk(-D1, z1), blk(z1, D1), blk(z1, -D1)]
        groups.append(("rate", 4 * D1.shape[0]))
    if prob.max_accel is not None:
        z2 = sp.csr_matrix(D2.shape)
        rows += [blk(D2, z2), blk(-D2, z2), blk(z2, D2), blk(z2, -D2)]
        groups.append(("accel", 4 * D2.shape[0]))
    if prob.max_shrink is not None:  # (U - L)_dot / 2 >= -max_shrink on the control points
        rows.append(blk(D1, -D1))
        groups.append(("shrink", D1.shape[0]))
    if prob.initial_rate is not None:  # gamma_dot(0) = the first derivative control point
        d0, z0 = D1[:1], sp.csr_matrix((1, M))
        rows += [blk(d0, z0), blk(-d0, z0), blk(z0, d0), blk(z0, -d0)]
        groups.append(("rate0", 4))
    for m, w in enumerate(prob.spec.windows):
        if w.t_start == w.t_end:
            r = BSpline.design_matrix(np.array([w.t_start]), prob.knots, DEGREE).tocsr()
            z = sp.csr_matrix((1, M))
            rows += [blk(-r, z), blk(z, r)]
            groups += [(f"win_lo{m}", 1), (f"win_hi{m}", 1)]
    if prob.x0 is not None:
        e0 = sp.csr_matrix(([1.0], ([0], [0])), shape=(1, M))
        rho = prob.rho0
        rows += [blk(-(1 - rho) * e0, -(1 + rho) * e0), blk((1 + rho) * e0, (1 - rho) * e0)]
        groups += [("x0_lo", 1), ("x0_hi", 1)]
    del zM
    return sp.vstack(rows, format="csr"), groups


def _width_floor(prob: _Problem, i: int, opts: _LPOptions) -> FloatArray:
    """The LP's lower bound of gamma_U - gamma_L at the M control points on axis i: the
    declared min_width, relaxed near an x0 (it may start at twice x0's room in S and grow
    as fast as the rate/acceleration bounds allow), never below the hard 2 min_half_width."""
    M = prob.M
    wmin = np.full(M, prob.min_width if opts.width else 1e-6)
    if prob.x0 is not None:
        S0 = prob.spec.initial_set
        p_lo, p_hi = prob.x0[i], prob.x0_upper[i]  # type: ignore[index]
        room = float(min(p_lo - S0.lower[i], S0.upper[i] - p_hi))
        # a box of starts needs r >= (room + its width) / (1 + rho_0)
        w0 = min(wmin[0], 2.0 * (room + p_hi - p_lo) / (1.0 + prob.rho0)
                 if p_hi > p_lo else 2.0 * room)  # fmt: skip
        # the hard floor (shield viability) is never relaxed: a start too close to the edge
        # of S then has no tube (InfeasibleSpecError), not a thin one
        if opts.width:
            w0 = max(w0, 2.0 * prob.min_half_width)
        wmin[0] = w0
        # The width can grow only as fast as the rate/acceleration bounds allow: relax
        # min_width while it grows from 2*room (generously: twice the time each bound needs
        # at half its rate, or with bang-bang acceleration).
        dw = float(wmin[1:].max(initial=w0)) - w0
        if dw > 0.0 and (prob.max_rate is not None or prob.max_accel is not None):
            t_grow = 0.0
            if prob.max_rate is not None:
                t_grow += dw / prob.max_rate
            if prob.max_accel is not None:
                t_grow += 2.0 * math.sqrt(dw / prob.max_accel)
            early = _greville(prob.knots, M) <= 2.0 * t_grow
            wmin[early] = np.minimum(wmin[early], w0)
    if opts.width:
        wmin = np.maximum(wmin, 2.0 * prob.min_half_width)
    return wmin


def _solve_lp(
    prob: _Problem, lbL: FloatArray, ubU: FloatArray, opts: _LPOptions
) -> FloatArray | None:
    spec, n, M = prob.spec, prob.spec.n, prob.M
    guard = 1e-7  # keep the LP's tolerance on the safe side of every certified constraint
    nq = M - 2
    A1, groups = _lp_structure(prob)
    obj = _lp_objective(prob, opts.objective, opts.weights)
    nv = A1.shape[1] + obj.n_extra
    keep = np.ones(A1.shape[0], dtype=bool)
    b_all, bounds, cost = [], [], []
    for i in range(n):
        E = spec.X.upper[i] - spec.X.lower[i]
        rhs: list[FloatArray] = []
        row0 = 0
        for name, cnt in groups:
            sl = slice(row0, row0 + cnt)
            if name == "width":
                rhs.append(-(_width_floor(prob, i, opts) + guard))
            elif name == "zero":
                rhs.append(np.zeros(cnt))
            elif name == "rate":
                rhs.append(np.full(cnt, (prob.max_rate or 0.0) - guard))
                keep[sl] = opts.rates
            elif name == "accel":
                rhs.append(np.full(cnt, (prob.max_accel or 0.0) - guard))
                keep[sl] = opts.rates
            elif name == "shrink":
                rhs.append(np.full(cnt, 2.0 * (prob.max_shrink or 0.0) - guard))
                keep[sl] = opts.rates
            elif name == "rate0":
                assert prob.initial_rate is not None
                v0 = float(prob.initial_rate[i])
                tol = 1e-9 * (1.0 + abs(v0))  # an equality, as two inequalities
                rhs.append(np.array([v0 + tol, -v0 + tol, v0 + tol, -v0 + tol]))
                keep[sl] = opts.rates
            elif name.startswith("win_lo"):
                rhs.append(np.array([-(spec.windows[int(name[6:])].box.lower[i] + guard)]))
            elif name.startswith("win_hi"):
                rhs.append(np.array([spec.windows[int(name[6:])].box.upper[i] - guard]))
            elif name in ("x0_lo", "x0_hi"):
                assert prob.x0 is not None
                # |x - c| <= rho_0 r for x in [p_lo, p_hi]: the far corner in each direction
                p = prob.x0_upper[i] if name == "x0_lo" else prob.x0[i]  # type: ignore[index]
                rhs.append(np.array([(-2.0 if name == "x0_lo" else 2.0) * p]))
                keep[sl] = opts.x0
            row0 += cnt
        b_all.append(np.concatenate(rhs))
        lo_L = lbL[:, i] + guard
        hi_U = ubU[:, i] - guard
        bounds += list(zip(lo_L, np.full(M, spec.X.upper[i])))  # noqa: B905
        bounds += list(zip(np.full(M, spec.X.lower[i]), hi_U))  # noqa: B905
        bounds += [(0.0, None)] * (2 * nq) + [(None, None)] + [(0.0, None)] * obj.n_extra
        cost.append(obj.for_extent(E))
    A = sp.block_diag([obj.extend(A1[keep])] * n, format="csr")
    b = np.concatenate([np.concatenate([bi[keep], np.zeros(obj.rows.shape[0])]) for bi in b_all])
    res = linprog(np.concatenate(cost), A_ub=A, b_ub=b, bounds=bounds, method="highs")
    if res.status != 0:
        return None
    z = res.x.reshape(n, nv)
    return np.concatenate([z[:, :M].T, z[:, M : 2 * M].T], axis=1)


def _start_cell_ok(p: float, q: float, lo: float, hi: float, rho: float) -> bool:
    # exists c, r: [c - r, c + r] in [lo, hi] and [p, q] in [c - rho r, c + rho r]
    need = (q - p) / (2.0 * rho)
    return need <= min((hi - q) / (1.0 - rho), (p - lo) / (1.0 - rho), 0.5 * (hi - lo))


def start_partition(S: Box, margin: float, rho: float) -> list[FloatArray]:
    """Cut S shrunk by ``margin`` into cells, per dimension, that each admit an x0-aware tube.

    A tube at t = 0 must lie in S and hold a cell of starts inside |e_i| <= rho, so cells
    near the edge of S must be small (width <= 2 rho d / (1 - rho) at distance d from it).
    The cells grow geometrically from each edge towards the middle (greedy, largest cell
    first). Returns the cell boundaries of each dimension.
    """
    if not (0.0 < rho < 1.0):
        raise ValueError(f"rho must be in (0, 1), got {rho!r}")
    edges: list[FloatArray] = []
    for i in range(S.n):
        lo, hi = float(S.lower[i]), float(S.upper[i])
        if not 0.0 < margin < 0.5 * (hi - lo):
            raise ValueError(f"margin {margin!r} must be in (0, {0.5 * (hi - lo)}) for S {S!r}")
        mid = 0.5 * (lo + hi)
        pts = [lo + margin]
        while True:
            p = pts[-1]
            if _start_cell_ok(p, lo + hi - p, lo, hi, rho):
                break  # the central cell [p, mirror(p)] works
            a, b = p, mid
            if _start_cell_ok(p, mid, lo, hi, rho):
                pts.append(mid)
                break
            for _ in range(60):  # largest feasible q in (p, mid)
                m = 0.5 * (a + b)
                a, b = (m, b) if _start_cell_ok(p, m, lo, hi, rho) else (a, m)
            pts.append(a)
        lower = np.array(pts)
        upper = (lo + hi) - lower[::-1]
        if lower[-1] == mid:
            arr = np.concatenate([lower, upper[1:]])
        else:
            arr = np.concatenate([lower, upper])
        edges.append(arr)
    return edges


def _checked_rate0(spec: Spec, max_shrink: float | None,
                   initial_rate: ArrayLike | None) -> FloatArray | None:  # fmt: skip
    """Validate ``max_shrink`` and ``initial_rate``; the latter as a float vector."""
    if max_shrink is not None and not (math.isfinite(max_shrink) and max_shrink >= 0):
        raise ValueError(f"max_shrink must be None or a finite number >= 0, got {max_shrink!r}")
    if initial_rate is None:
        return None
    v0 = np.asarray(initial_rate, dtype=np.float64).reshape(-1)
    if v0.shape != (spec.n,) or not np.all(np.isfinite(v0)):
        raise ValueError(f"initial_rate must be {spec.n} finite numbers, got {initial_rate!r}")
    return v0


def synthesize_tube(
    spec: Spec,
    x0: ArrayLike | None = None,
    *,
    x0_box: Box | None = None,
    min_width: float | None = None,
    max_rate: float | None = None,
    max_accel: float | None = None,
    clearance: float = 0.0,
    min_half_width: float = 0.0,
    max_shrink: float | None = None,
    initial_rate: ArrayLike | None = None,
    a1: float = 2.0,
    a2: float = 2.0,
    initial_barrier: float = 0.25,
    spans_per_second: float | None = None,
    n_spans: int | None = None,
    objective: str = "wide",
    objective_weights: Mapping[str, float] | None = None,
) -> Tube:
    """Synthesize a certified STT for ``spec`` (see the module docstring for the method).

    Parameters
    ----------
    x0:
        Initial state, strictly inside the initial set; the tube then satisfies
        b(0, x0) >= ``initial_barrier`` * max b (docs/theory.md §3.4: the guarantee needs
        x(0) in C(0)).
    x0_box:
        Instead of one x0: a box of initial states strictly inside S; the tube then
        satisfies b(0, x0) >= ``initial_barrier`` * max b for EVERY x0 in the box (the
        condition is linear per dimension and holds on the box iff it holds at its corners).
        Environments cache one such tube per cell of a partition of S.
    min_width:
        Declared minimum of gamma_upper - gamma_lower for all t (default: a fifth of the
        smallest side of any reach window). With x0 near the edge of S the tube may start
        narrower (twice x0's distance to that edge); the certificate reports the true minimum.
    max_rate, max_accel:
        Bounds on |gamma_dot| (relative degree 1) and |gamma_ddot| (relative degree 2).
    clearance:
        Extra distance kept from every unsafe box.
    min_half_width:
        Hard lower bound on every half-width r_i(t), for all t, never relaxed near x0
        (unlike ``min_width``): the shield's viability conditions need it
        (:func:`sttcbf_gym.viability.synthesis_bounds`). A start closer to the edge of S
        than the tube can then be, or a corridor narrower, raises InfeasibleSpecError.
    max_shrink:
        r_dot >= -max_shrink for all t (relative degree 2: the braking condition of
        docs/theory.md §10.6, :func:`sttcbf_gym.viability.braking_synthesis_bounds`).
    initial_rate:
        gamma_dot(0) of both bounds (n values): a relative-degree-2 tube that starts at the
        start velocity (c_dot(0) = v0, r_dot(0) = 0), not ahead of a start at rest.
    a1, a2:
        Barrier parameters, used for the x0 condition.
    spans_per_second, n_spans:
        Knot density (default: 6 spans per second, at least 12).
    objective:
        What the LP optimizes among the certified tubes of the corridor (module docstring,
        "Objectives"): ``"wide"`` (default) or ``"smooth"`` (small peak face speed and
        acceleration). Every certificate constraint is the same for both.
    objective_weights:
        Overrides of the objective's weights (:data:`OBJECTIVE_WEIGHTS` lists the keys and
        defaults); an unknown key or a negative weight is a ``ValueError``.
    """
    if not isinstance(spec, Spec):
        raise TypeError(f"spec must be a Spec, got {type(spec).__name__}")
    validate_parameters(a1, a2, spec.n)
    weights = resolve_objective_weights(objective, objective_weights)
    opts = _LPOptions(objective=objective, weights=weights)
    min_width = _checked_min_width(
        spec, max_rate, max_accel, clearance, min_width, min_half_width, initial_barrier
    )
    x0_arr, x0_hi = _start_states(spec, x0, x0_box)
    rate0 = _checked_rate0(spec, max_shrink, initial_rate)
    _check_windows(spec, min_width)
    rho0 = initial_radius(a1, a2, spec.n, initial_barrier)
    cell = max(float(spec.X.size.max()) / 4.0, 1e-6)
    base = _Problem(spec, 0, np.empty(0), np.empty(0), 0, min_width, max_rate, max_accel,
                    clearance, x0_arr, rho0, cell, x0_hi, min_half_width, max_shrink, rate0)
    return _synthesize_attempts(base, opts, _initial_spans(spec, n_spans, spans_per_second))


def _synthesize_attempts(base: _Problem, opts: _LPOptions, K0: int) -> Tube:
    """Up to three knot densities (K0, 2 K0, 4 K0 spans) of the problem ``base``: the first
    certified tube, else InfeasibleSpecError with the reasons of every attempt."""
    reasons: list[str] = []
    for attempt in range(3):
        K = K0 * (2**attempt)
        knots = _knots(base.spec.t_c, K)
        prob = replace(base, K=K, knots=knots, taus=_span_times(knots, K), M=K + DEGREE)
        tube = _synthesis_attempt(prob, opts, attempt, reasons)
        if tube is not None:
            return tube
    raise InfeasibleSpecError(
        _explain(base.spec, reasons, base.max_rate, base.max_accel, base.min_width)
    )


def _checked_min_width(
    spec: Spec,
    max_rate: float | None,
    max_accel: float | None,
    clearance: float,
    min_width: float | None,
    min_half_width: float,
    initial_barrier: float,
) -> float:
    """Check the numeric options of :func:`synthesize_tube` (ValueError naming the option);
    returns the minimum width in force (default: a fifth of the narrowest reach window, at
    least twice ``min_half_width``)."""
    for name, val in (("max_rate", max_rate), ("max_accel", max_accel)):
        if val is not None and not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite positive number or None, got {val!r}")
    if not (math.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"clearance must be a finite non-negative number, got {clearance!r}")
    if min_width is None:
        min_width = 0.2 * min(float(w.box.size.min()) for w in spec.windows)
    if not (math.isfinite(min_width) and min_width > 0):
        raise ValueError(f"min_width must be a finite positive number, got {min_width!r}")
    if not (math.isfinite(min_half_width) and min_half_width >= 0):
        raise ValueError(
            f"min_half_width must be a finite non-negative number, got {min_half_width!r}"
        )
    if not 0.0 < initial_barrier < 1.0:
        raise ValueError(f"initial_barrier must be in (0, 1), got {initial_barrier!r}")
    return max(min_width, 2.0 * min_half_width)


def _initial_spans(spec: Spec, n_spans: int | None, spans_per_second: float | None) -> int:
    """Spans of the first attempt: ``n_spans``, else 6 per second (or ``spans_per_second``),
    at least 12."""
    if n_spans is None:
        sps = 6.0 if spans_per_second is None else float(spans_per_second)
        n_spans = max(12, math.ceil(sps * spec.t_c))
    return int(n_spans)


def _check_windows(spec: Spec, min_width: float) -> None:
    for m, w in enumerate(spec.windows):
        if float(w.box.size.min()) < min_width:
            raise InfeasibleSpecError(
                f"window {m} {w.box!r} is narrower than min_width = {min_width}"
            )


def _start_states(
    spec: Spec, x0: ArrayLike | None, x0_box: Box | None
) -> tuple[FloatArray | None, FloatArray | None]:
    """The start condition of the synthesis as (lower, upper) corner: ``(x0, None)`` for one
    start, the box's corners for ``x0_box``, ``(None, None)`` for none; each strictly inside
    the initial set (InfeasibleSpecError otherwise)."""
    n, S0 = spec.n, spec.initial_set
    if x0 is not None and x0_box is not None:
        raise ValueError("pass either x0 or x0_box, not both")
    if x0_box is not None:
        if not isinstance(x0_box, Box) or x0_box.n != n:
            raise ValueError(f"x0_box must be a Box of dimension {n}, got {x0_box!r}")
        if not (np.all(x0_box.lower > S0.lower) and np.all(x0_box.upper < S0.upper)):
            raise InfeasibleSpecError(
                f"x0_box {x0_box!r} is not strictly inside the initial set {S0!r}"
            )
        return x0_box.lower.copy(), x0_box.upper.copy()
    if x0 is None:
        return None, None
    x0_arr = np.asarray(x0, dtype=np.float64).reshape(-1)
    if x0_arr.size != n or not np.all(np.isfinite(x0_arr)):
        raise ValueError(f"x0 must be a finite vector of length {n}, got {x0!r}")
    if not (np.all(x0_arr > S0.lower) and np.all(x0_arr < S0.upper)):
        raise InfeasibleSpecError(
            f"x0 = {x0_arr.tolist()} is not strictly inside the initial set {S0!r}"
        )
    return x0_arr, None


def _synthesis_attempt(
    prob: _Problem, opts: _LPOptions, attempt: int, reasons: list[str]
) -> Tube | None:
    """One knot density: the corridor search, then the LP over it. Returns the certified
    tube, or ``None`` after appending why this density failed to ``reasons``."""
    found = _search(prob)
    jumps = isinstance(found, str)
    if jumps:
        reasons.append(str(found))
        # No corridor keeps up at this knot density. Before doubling it, try the graph
        # with straight jumps over one free cell (a superset of edges, tried only here,
        # so every spec the plain graph solves is solved as before).
        found = _search(prob, jumps=True)
        if isinstance(found, str):
            return None
    coef, sides = None, "room"
    if opts.objective == "smooth":  # fewer side switches: lower peak face speed (_sides)
        lbL, ubU = _sides(prob, *found, fewest_switches=True)
        coef, sides = _solve_lp(prob, lbL, ubU, opts), "fewest_switches"
    if coef is None:
        lbL, ubU = _sides(prob, *found)
        coef, sides = _solve_lp(prob, lbL, ubU, opts), "room"
    if coef is None:
        if not jumps:
            # only the last attempt's reason is reported: diagnose (three more LPs) then
            last = attempt == 2
            reasons.append(_diagnose_lp(prob, lbL, ubU) if last else "the corridor LP failed")
        return None
    tube = Tube(prob.spec, prob.knots, coef, prob.max_rate, prob.max_accel, prob.min_width)
    tube.info = {"n_spans": prob.K, "attempt": attempt, "cells_path": found[0].shape[0],
                 "objective": opts.objective, "objective_weights": opts.weights,
                 "sides": sides, "jumps": jumps}  # fmt: skip
    cert = tube.certificate
    if not cert.certified and not _x0_only_narrow(cert, prob.x0):
        raise AssertionError(f"internal error: synthesized tube is not certified: {cert}")
    return tube


def _x0_only_narrow(cert: TubeCertificate, x0: FloatArray | None) -> bool:
    others = [cert.inside_X, *cert.unsafe, *cert.windows]
    others += [v for v in (cert.rate, cert.accel) if v is not None]
    return x0 is not None and all(v >= 0 for v in others)


def _diagnose_lp(prob: _Problem, lbL: FloatArray, ubU: FloatArray) -> str:
    if _solve_lp(prob, lbL, ubU, _LPOptions(rates=False)) is not None:
        parts = []
        if prob.max_rate is not None:
            parts.append(f"|gamma_dot| <= {prob.max_rate}")
        if prob.max_accel is not None:
            parts.append(f"|gamma_ddot| <= {prob.max_accel}")
        return "the rate bound " + " and ".join(parts) + " cannot be met along the corridor"
    if _solve_lp(prob, lbL, ubU, _LPOptions(rates=False, width=False)) is not None:
        return f"the corridor is narrower than min_width = {prob.min_width}"
    if _solve_lp(prob, lbL, ubU, _LPOptions(rates=False, width=False, x0=False)) is not None:
        return "x0 is too close to the edge of the initial set for b(0, x0) > 0"
    return "the corridor constraints are contradictory"


def _explain(
    spec: Spec,
    reasons: list[str],
    max_rate: float | None,
    max_accel: float | None,
    min_width: float,
) -> str:
    last = reasons[-1] if reasons else "unknown"
    if last.startswith("corridor search reached control point"):
        windows = ", ".join(
            f"window {m} {w.box!r} on [{w.t_start}, {w.t_end}]"
            for m, w in enumerate(spec.windows)
        )
        rates = []
        if max_rate is not None:
            rates.append(f"|gamma_dot| <= {max_rate}")
        if max_accel is not None:
            rates.append(f"|gamma_ddot| <= {max_accel}")
        rate_txt = (" under the rate bound " + " and ".join(rates)) if rates else ""
        return (
            "no certified tube: no collision-free corridor of cells connects the reach windows "
            f"in time{rate_txt} ({last}); windows: {windows}; "
            f"unsafe sets: {len(spec.unsafe)}; min_width = {min_width}"
        )
    return f"no certified tube: {last}"
