"""Shared test helpers: hypothesis strategies for feasible specs and a dense-grid tube checker.

Feasible by construction
------------------------
:func:`feasible_specs` draws waypoints p_0, ..., p_m inside X and joins consecutive ones by a
rectilinear path (one axis at a time, in a random axis order). The *corridor* is the union of
the boxes of half-width h around every leg and the reach windows (boxes of half-size >= h
around each waypoint). Obstacles are random boxes (static or moving) whose interior, swept
over the whole horizon [0, t_c], is disjoint from the corridor; candidates that would touch
it are dropped. Window k opens ``SLACK`` times the travel time after window k - 1 closes,
plus half a second per dimension; the travel time is the leg's L1 length at ``max_rate``
(plus, with ``max_accel``, 2 sqrt(length / max_accel) per axis, a bang-bang stop-and-go, and
the way from x0 to p_0 when x0 is drawn). A C^2 tube of constant half-width 0.95 h that
follows the path (stopping at every corner) then meets every constraint with room to spare:
inside X, disjoint from every U_j(t), inside every window on its interval, width 1.9 h >=
the default min_width (a fifth of the smallest window side, <= 0.56 h) and, with enough
knots, within the rate and acceleration bounds. With x0 (strictly inside S = W_0, which is
free) the tube may start narrow around x0 as synthesize_tube documents. So the spec is
feasible, and an :class:`~sttcbf_gym.tube.InfeasibleSpecError` on it is a synthesis bug.

Also: :func:`dense_margins` / :func:`dense_check` (every constraint of a tube on >= 10^4
instants, from the spec's documented semantics, and soundness of the certificate), and
small geometry helpers for the barrier tests.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox

SLACK = 1.5

__all__ = [
    "SLACK",
    "DenseReport",
    "FeasibleCase",
    "assert_certificate_sound",
    "corner_points",
    "default_spec",
    "dense_check",
    "dense_margins",
    "dense_times",
    "face_grid",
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
    extent: tuple[float, float] = (4.0, 6.0),
    rate: tuple[float, float] = (0.8, 2.0),
    accel: tuple[float, float] = (1.0, 3.0),
    max_windows_3d: int | None = None,
) -> FeasibleCase:
    """A :class:`FeasibleCase` (see the module docstring); the ranges set X's sides, the rate
    and acceleration bounds (smaller X and faster tubes mean shorter horizons: cheaper)."""
    n = draw(st.sampled_from(list(dims)))
    unit = st.floats(0.0, 1.0, allow_nan=False)
    ext = np.array([draw(st.floats(*extent)) for _ in range(n)])
    h = draw(st.floats(0.3, 0.5))
    max_rate = draw(st.floats(*rate))
    max_accel = draw(st.floats(*accel)) if with_accel and draw(st.booleans()) else None
    top = max_windows if n == 2 or max_windows_3d is None else min(max_windows, max_windows_3d)
    m = draw(st.integers(2, top))
    half = np.array([[draw(st.floats(h, 1.4 * h)) for _ in range(n)] for _ in range(m)])
    pts = np.array(
        [[half[k, i] + draw(unit) * (ext[i] - 2 * half[k, i]) for i in range(n)] for k in range(m)]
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
            a = t + SLACK * travel + 0.5 * n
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
    """Margins measured on a dense time grid (>= 0 means satisfied at every sample)."""

    inside_X: float
    min_width: float
    unsafe: list[float]
    unsafe_worst_t: list[float]
    windows: list[float]
    max_rate: float
    max_accel: float
    ordered: bool  # gamma_lower < gamma_upper at every sample
    n_times: int


def dense_times(tube, n_t: int = 10_001) -> np.ndarray:
    spec = tube.spec
    extra = [tube.knots[3:-3]]
    for w in spec.windows:
        extra.append(np.linspace(w.t_start, w.t_end, 201))
    for u in spec.unsafe:
        extra.append(np.array([u.t_start, u.t_end]))
    t = np.unique(np.concatenate([np.linspace(0.0, tube.t_c, n_t), *extra]))
    return t[(t >= 0.0) & (t <= tube.t_c)]


def dense_margins(tube, n_t: int = 10_001) -> DenseReport:
    """Every constraint's margin over >= n_t instants of [0, t_c] (plus knots and window
    times), evaluated from the tube and the documented semantics of the spec only."""
    spec, n = tube.spec, tube.n
    t = dense_times(tube, n_t)
    y, yd, ydd = tube.evaluate(t, order=2)
    gL, gU = y[:, :n], y[:, n:]
    inside = float(min((gL - spec.X.lower).min(), (spec.X.upper - gU).min()))
    unsafe_m, worst_t = [], []
    for u in spec.unsafe:
        lo, hi = unsafe_position(u, t)
        sep = np.maximum((lo - gU).max(axis=1), (gL - hi).max(axis=1))
        unsafe_m.append(float(sep.min()))
        worst_t.append(float(t[int(np.argmin(sep))]))
    win_m = []
    for w in spec.windows:
        tw = np.unique(np.concatenate([[w.t_start, w.t_end], t[(t >= w.t_start) & (t <= w.t_end)]]))
        yw = tube.evaluate(tw, order=0)[0]
        win_m.append(float(min((yw[:, :n] - w.box.lower).min(), (w.box.upper - yw[:, n:]).min())))
    return DenseReport(
        inside_X=inside,
        min_width=float((gU - gL).min()),
        unsafe=unsafe_m,
        unsafe_worst_t=worst_t,
        windows=win_m,
        max_rate=float(np.abs(yd).max()),
        max_accel=float(np.abs(ydd).max()),
        ordered=bool(np.all(gL < gU)),
        n_times=int(t.size),
    )


def assert_certificate_sound(tube, rep: DenseReport, tol: float = 1e-9) -> None:
    """Certificate margins are lower bounds of the dense margins (whatever their sign)."""
    cert = tube.certificate
    assert rep.min_width >= cert.min_width - tol, (rep.min_width, cert.min_width)
    assert rep.inside_X >= cert.inside_X - tol, (rep.inside_X, cert.inside_X)
    for j, (d, c) in enumerate(zip(rep.unsafe, cert.unsafe, strict=True)):
        assert d >= c - tol, f"certificate unsafe[{j}] = {c} exceeds dense margin {d}"
    for k, (d, c) in enumerate(zip(rep.windows, cert.windows, strict=True)):
        assert d >= c - tol, f"certificate window[{k}] = {c} exceeds dense margin {d}"
    if tube.max_rate is not None:
        assert cert.rate is not None and tube.max_rate - rep.max_rate >= cert.rate - tol
    if tube.max_accel is not None:
        assert cert.accel is not None and tube.max_accel - rep.max_accel >= cert.accel - tol


def dense_check(
    tube, n_t: int = 10_001, x0: np.ndarray | None = None, tol: float = 1e-9
) -> DenseReport:
    """Assert every constraint on a dense grid, that the certificate's margins are all >= 0
    (min_width >= the declared one unless x0 was given) and that they are lower bounds of
    the dense margins."""
    spec = tube.spec
    cert = tube.certificate
    rep = dense_margins(tube, n_t)
    assert rep.n_times >= min(n_t, 10_001)
    assert rep.ordered, "gamma_lower >= gamma_upper somewhere"
    assert rep.min_width > 0.0
    assert cert.min_width > 0.0
    if x0 is None:
        assert cert.certified, cert
        assert cert.min_width >= cert.declared_min_width - tol
        assert rep.min_width >= tube.min_width - tol
    assert rep.inside_X >= -tol, f"tube leaves X by {-rep.inside_X}"
    assert cert.inside_X >= 0.0
    for j in range(len(spec.unsafe)):
        assert rep.unsafe[j] >= -tol, (
            f"tube meets unsafe set {j} at t = {rep.unsafe_worst_t[j]} (depth {-rep.unsafe[j]})"
        )
        assert cert.unsafe[j] >= 0.0, f"certificate unsafe[{j}] = {cert.unsafe[j]}"
    for k in range(len(spec.windows)):
        assert rep.windows[k] >= -tol, f"tube leaves window {k} by {-rep.windows[k]}"
        assert cert.windows[k] >= 0.0, f"certificate window[{k}] = {cert.windows[k]}"
    if tube.max_rate is not None:
        assert rep.max_rate <= tube.max_rate + tol, f"|gamma_dot| = {rep.max_rate}"
        assert cert.rate is not None and cert.rate >= 0.0
    if tube.max_accel is not None:
        assert rep.max_accel <= tube.max_accel + tol, f"|gamma_ddot| = {rep.max_accel}"
        assert cert.accel is not None and cert.accel >= 0.0
    assert_certificate_sound(tube, rep, tol)
    return rep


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


# ------------------------------------------------------------------------------------------
# running the scripts in a subprocess (shared by the script and command-line tests)
# ------------------------------------------------------------------------------------------
REPO_ROOT = Path(__file__).resolve().parent.parent


def script_env() -> dict[str, str]:
    """The environment of a script subprocess: this checkout first on PYTHONPATH, no display."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def run_script(
    name: str, *args: str, cwd: Path = REPO_ROOT, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    """Run ``scripts/<name>`` with ``args`` in a fresh interpreter; output captured as text."""
    return subprocess.run(
        [sys.executable, str(REPO_ROOT / "scripts" / name), *args],
        capture_output=True,
        text=True,
        env=script_env(),
        cwd=cwd,
        timeout=timeout,
        check=False,
    )
