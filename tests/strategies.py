"""Shared test helpers: hypothesis strategies for feasible specs and a dense-grid tube checker.

Feasible by construction
------------------------
:func:`feasible_specs` draws waypoints p_0, ..., p_m inside X and joins consecutive ones by a
rectilinear path (one axis at a time, in a random axis order). The *corridor* is the union of
the boxes of half-width h around every leg and the reach windows (boxes of half-size >= h
around each waypoint). Obstacles are random boxes (static or moving) whose interior, swept
over the whole horizon [0, t_c], is disjoint from the corridor; candidates that would touch
it are dropped. Window times leave every leg at least ``SLACK`` times the time it takes to
cover its L1 length at ``max_rate`` plus a second per leg. A C^2 tube of constant half-width
0.95 h that follows the path (stopping at every corner) then meets every constraint with
room to spare: inside X, disjoint from every U_j(t), inside every window on its interval,
width 1.9 h >= the default min_width (a fifth of the smallest window side <= 0.56 h) and,
with enough knots, within the rate bound. So the spec is feasible, and an
:class:`~sttcbf_gym.tube.InfeasibleSpecError` on it is a bug of the synthesis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from hypothesis import strategies as st

from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox

SLACK = 2.5

__all__ = [
    "SLACK",
    "DenseReport",
    "FeasibleCase",
    "dense_check",
    "default_spec",
    "feasible_specs",
    "unsafe_position",
]


def default_spec() -> Spec:
    """X=[0,5]^2, S=[0,1]^2, T=[4,5]^2, t_c=8, U1=[1.5,2.5]x[0,2.2], U2=[2.8,3.8]x[3,5]."""
    return Spec.ptras(
        Box([0, 0], [5, 5]),
        Box([0, 0], [1, 1]),
        Box([4, 4], [5, 5]),
        8.0,
        [Box([1.5, 0.0], [2.5, 2.2]), Box([2.8, 3.0], [3.8, 5.0])],
    )


# --------------------------------------------------------------------------------------------
# strategies
# --------------------------------------------------------------------------------------------
@dataclass
class FeasibleCase:
    """A spec that is feasible by construction, with what was used to build it."""

    spec: Spec
    max_rate: float
    max_accel: float | None
    x0: np.ndarray | None
    corridor: list[tuple[np.ndarray, np.ndarray]]
    waypoints: np.ndarray
    h: float
    dropped_obstacles: int = 0
    notes: dict = field(default_factory=dict)


def _overlap(lo1, hi1, lo2, hi2) -> bool:
    return bool(np.all(lo1 < hi2) and np.all(lo2 < hi1))


def _leg_boxes(p: np.ndarray, q: np.ndarray, order: list[int], h: float):
    boxes = []
    cur = p.copy()
    for ax in order:
        nxt = cur.copy()
        nxt[ax] = q[ax]
        lo = np.minimum(cur, nxt) - h
        hi = np.maximum(cur, nxt) + h
        boxes.append((lo, hi))
        cur = nxt
    return boxes


@st.composite
def feasible_specs(
    draw,
    dims=(2, 3),
    max_windows: int = 4,
    max_obstacles: int = 4,
    moving: bool = True,
    with_x0: bool = True,
    with_accel: bool = True,
) -> FeasibleCase:
    n = draw(st.sampled_from(list(dims)))
    unit = st.floats(0.0, 1.0, allow_nan=False)
    ext = np.array([draw(st.floats(4.0, 7.0)) for _ in range(n)])
    h = draw(st.floats(0.3, 0.5))
    max_rate = draw(st.floats(0.8, 2.0))
    max_accel = draw(st.floats(0.5, 2.0)) if with_accel and draw(st.booleans()) else None
    m = draw(st.integers(2, max_windows))
    half = np.array([[draw(st.floats(h, 1.4 * h)) for _ in range(n)] for _ in range(m)])
    pts = np.array(
        [
            [half[k, i] + draw(unit) * (ext[i] - 2 * half[k, i]) for i in range(n)]
            for k in range(m)
        ]
    )
    pts = np.clip(pts, half, ext - half)
    # times
    windows = []
    t = 0.0
    corridor: list[tuple[np.ndarray, np.ndarray]] = []
    x0 = None
    if with_x0 and draw(st.booleans()):
        u = np.array([draw(st.floats(-0.999, 0.999)) for _ in range(n)])
        x0 = pts[0] + u * half[0]
    for k in range(m):
        if k == 0:
            a = b = 0.0
        else:
            l1 = float(np.abs(pts[k] - pts[k - 1]).sum())
            if k == 1 and x0 is not None:
                l1 += float(np.abs(x0 - pts[0]).sum())
            travel = l1 / max_rate
            if max_accel is not None:  # bang-bang per leg, plus getting from x0 to p_0
                legs = np.abs(pts[k] - pts[k - 1])
                if k == 1 and x0 is not None:
                    legs = np.concatenate([legs, np.abs(x0 - pts[0])])
                travel += float(np.sum(2.0 * np.sqrt(legs / max_accel)))
            a = t + SLACK * travel + 1.0 * n
            point = draw(st.booleans())
            b = a if point else a + draw(st.floats(0.5, 2.0))
        w_lo = np.maximum(pts[k] - half[k], 0.0)
        w_hi = np.minimum(pts[k] + half[k], ext)
        windows.append(ReachWindow(Box(w_lo, w_hi), a, b))
        corridor.append((w_lo, w_hi))
        if k > 0:
            order = draw(st.permutations(list(range(n))))
            corridor += _leg_boxes(pts[k - 1], pts[k], list(order), h)
        t = b
    t_c = t
    unsafe: list[UnsafeBox] = []
    dropped = 0
    n_obs = draw(st.integers(0, max_obstacles))
    for _ in range(2 * n_obs):
        if len(unsafe) >= n_obs:
            break
        lo = np.array([draw(unit) * ext[i] for i in range(n)])
        size = np.array([draw(st.floats(0.3, 2.5)) for _ in range(n)])
        hi = np.minimum(lo + size, ext)
        lo = np.minimum(lo, hi - 0.1)
        vel = np.zeros(n)
        ts = te = 0.0
        if moving and draw(st.integers(0, 3)) == 0:
            disp = np.array([draw(st.floats(-2.0, 2.0)) for _ in range(n)])
            ts = draw(st.floats(0.0, t_c))
            te = draw(st.floats(ts, t_c))
            if te > ts + 0.1:
                vel = disp / (te - ts)
            else:
                disp = np.zeros(n)
        else:
            disp = np.zeros(n)
        sw_lo = lo + np.minimum(disp, 0.0)
        sw_hi = hi + np.maximum(disp, 0.0)
        if any(_overlap(sw_lo, sw_hi, c_lo, c_hi) for c_lo, c_hi in corridor):
            dropped += 1
            continue
        unsafe.append(UnsafeBox(Box(lo, hi), vel, ts, te))
    spec = Spec(Box(np.zeros(n), ext), tuple(windows), tuple(unsafe))
    return FeasibleCase(spec, max_rate, max_accel, x0, corridor, pts, h, dropped)


# --------------------------------------------------------------------------------------------
# dense-grid checker (independent of the certificate's convex-hull shortcuts)
# --------------------------------------------------------------------------------------------
def unsafe_position(u: UnsafeBox, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """U(t) from the documented semantics (not from UnsafeBox.at): shape t.shape + (n,)."""
    tt = np.asarray(t, dtype=np.float64)
    s = np.clip(tt, u.t_start, u.t_end) - u.t_start
    off = s[..., None] * np.asarray(u.velocity)
    return u.box.lower + off, u.box.upper + off


@dataclass
class DenseReport:
    inside_X: float
    min_width: float
    unsafe: list[float]
    windows: list[float]
    max_rate: float
    max_accel: float
    n_times: int


def dense_check(
    tube, n_t: int = 10_001, x0: np.ndarray | None = None, tol: float = 1e-9
) -> DenseReport:
    """Evaluate the tube on a dense grid (plus knots and window times) and assert every
    constraint, and that the certificate's margins are non-negative lower bounds of the
    dense margins."""
    spec, n = tube.spec, tube.n
    cert = tube.certificate
    extra = [tube.knots[3:-3]]
    for w in spec.windows:
        extra.append(np.linspace(w.t_start, w.t_end, 201))
    for u in spec.unsafe:
        extra.append(np.array([u.t_start, u.t_end]))
    t = np.unique(np.concatenate([np.linspace(0.0, tube.t_c, n_t), *extra]))
    t = t[(t >= 0.0) & (t <= tube.t_c)]
    y, yd, ydd = tube.evaluate(t, order=2)
    gL, gU = y[:, :n], y[:, n:]
    width = gU - gL
    assert np.all(gL < gU), "gamma_lower >= gamma_upper somewhere"
    assert width.min() >= cert.min_width - tol, (width.min(), cert.min_width)
    if x0 is None:
        assert cert.min_width >= cert.declared_min_width - tol
    inside = float(min((gL - spec.X.lower).min(), (spec.X.upper - gU).min()))
    assert inside >= -tol, f"tube leaves X by {-inside}"
    assert inside >= cert.inside_X - tol, "certificate inside_X is not a lower bound"
    assert cert.inside_X >= 0.0
    unsafe_m = []
    for j, u in enumerate(spec.unsafe):
        lo, hi = unsafe_position(u, t)
        sep = np.maximum((lo - gU).max(axis=1), (gL - hi).max(axis=1))
        mj = float(sep.min())
        unsafe_m.append(mj)
        k = int(np.argmin(sep))
        assert mj >= -tol, f"tube meets unsafe set {j} at t = {t[k]} (depth {-mj})"
        assert cert.unsafe[j] >= 0.0, f"certificate unsafe[{j}] = {cert.unsafe[j]}"
        assert mj >= cert.unsafe[j] - tol, f"certificate unsafe[{j}] is not a lower bound"
    win_m = []
    for k, w in enumerate(spec.windows):
        tw = np.unique(np.concatenate([[w.t_start, w.t_end], t[(t >= w.t_start) & (t <= w.t_end)]]))
        yw = tube.evaluate(tw, order=0)[0]
        mk = float(min((yw[:, :n] - w.box.lower).min(), (w.box.upper - yw[:, n:]).min()))
        win_m.append(mk)
        assert mk >= -tol, f"tube leaves window {k} by {-mk}"
        assert cert.windows[k] >= 0.0, f"certificate window[{k}] = {cert.windows[k]}"
        assert mk >= cert.windows[k] - tol, f"certificate window[{k}] is not a lower bound"
    rate = float(np.abs(yd).max())
    accel = float(np.abs(ydd).max())
    if tube.max_rate is not None:
        assert rate <= tube.max_rate + tol, f"|gamma_dot| = {rate} > {tube.max_rate}"
        assert cert.rate is not None and cert.rate >= 0.0
        assert tube.max_rate - rate >= cert.rate - tol, "certificate rate is not a lower bound"
    if tube.max_accel is not None:
        assert accel <= tube.max_accel + tol, f"|gamma_ddot| = {accel} > {tube.max_accel}"
        assert cert.accel is not None and cert.accel >= 0.0
        assert tube.max_accel - accel >= cert.accel - tol
    return DenseReport(
        inside, float(width.min()), unsafe_m, win_m, rate, accel, int(t.size)
    )


def corner_points(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    n = lo.size
    sel = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T
    return np.where(sel == 0, lo, hi)


def face_grid(n: int, m: int = 41) -> np.ndarray:
    """Points on the faces of [-1, 1]^n: every face sampled on an m^(n-1) grid (m odd)."""
    g = np.linspace(-1.0, 1.0, m)
    out = []
    for i in range(n):
        mesh = np.meshgrid(*[g] * (n - 1), indexing="ij")
        rest = np.stack([q.ravel() for q in mesh], axis=-1) if n > 1 else np.zeros((1, 0))
        for s in (-1.0, 1.0):
            p = np.insert(rest, i, s, axis=1)
            out.append(p)
    return np.concatenate(out)


def log_sum_exp_naive(z: np.ndarray) -> np.ndarray:
    return np.log(np.sum(np.exp(z), axis=-1))
