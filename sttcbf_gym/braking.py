"""The braking certificate of relative degree 2 (docs/theory.md §10.6), compiled.

For the double integrator y_ddot = u + w (|w_i| <= w_bar, u in the box [lo, hi]) and the
inner box of C_margin = {b >= b_margin} (edges c_i +- rho r_i, ``barrier.inner_box_radius``),
per axis i and edge (sigma = +1: the upper edge c + rho r, sigma = -1: the lower edge
c - rho r):

* d = sigma (edge - y) (distance to the edge, >= 0 inside), s = d_dot (its rate);
* kappa_i = min(-lo_i, hi_i) - w_bar - Q_i, Q_i the tube's largest |gamma_ddot| on axis i
  (B-spline convex hull over the whole tube): the relative acceleration d_ddot under full
  braking of that edge is >= kappa_i whatever the disturbance and the tube do;
* the braking set K(t) = {d >= max(0, -s)^2 / (2 kappa_i) for every axis and both edges}
  (:func:`braking_slack`), invariant under full braking in continuous time.

A held input u is *braking-certified* on [t, t + dt] when, on every axis and edge, (stay)
the quadratic lower bound d0 + s0 tau + m tau^2 / 2, m = -Q_i - sigma u_i - w_bar, of the
distance is >= 0 on the whole hold, and (end) the worst-case end state (exact tube at
t + dt, disturbance at the bound) is in K(t + dt). Then y stays in the inner box, so
b >= b_margin on the whole period, for every admissible disturbance. :func:`braking_backup`
picks, per axis, the input of a grid over [lo_i, hi_i] (both full brakes included) that
certifies with the largest margin; Theorem V2 of docs/theory.md §10.6 states when a full
brake always does (:func:`width_margin`).

Nothing here knows the shield core; it imports nothing of the package.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = [
    "BACKUP_GRID",
    "RAMP_BISECTIONS",
    "braking_backup",
    "braking_kappa",
    "braking_margin",
    "braking_slack",
    "edge_margins",
    "edge_rate",
    "end_state",
    "hold_minimum",
    "leave_input",
    "ramp_bound",
    "ramp_end_slack",
    "ramp_slack",
    "width_need",
]

F1 = NDArray[np.float64]  # (annotations only: numba types the arguments at the call)
F2 = NDArray[np.float64]


@njit(cache=True, nogil=True, _nrt=False)
def braking_slack(d: float, s: float, kappa: float) -> float:
    """d - max(0, -s)^2 / (2 kappa): >= 0 iff (d, s) is in the braking set of one edge."""
    if s >= 0.0:
        return d
    return d - s * s / (2.0 * kappa)


@njit(cache=True, nogil=True, _nrt=False)
def ramp_slack(d: float, s: float, sgn: float, u_i: float, kappa_i: float, lo_i: float,
               hi_i: float, rate_i: float, w_bar: float, dt: float) -> float:  # fmt: skip
    """:func:`braking_slack` of edge sgn when the input moves by at most ``rate_i`` per
    period (docs/theory.md §7.11): the periods after this one ramp the input from the held
    u_i to the brake (lo_i for sgn = +1, hi_i for sgn = -1; lo_i, hi_i the physical box), on
    each of them the distance's lower bound (10.1) with that input, Q_i the whole tube's
    max |gamma_ddot_i| = min(-lo_i, hi_i) - w_bar - kappa_i, must stay >= 0
    (:func:`hold_minimum`), and the state where the brake is reached must be in the braking
    set. ``rate_i`` not finite: :func:`braking_slack` itself; not > 0: -inf unless u_i is
    the brake."""
    brake = lo_i if sgn > 0.0 else hi_i
    if not np.isfinite(rate_i):
        return braking_slack(d, s, kappa_i)
    if not rate_i > 0.0:
        return braking_slack(d, s, kappa_i) if u_i == brake else -np.inf
    Q_i = min(-lo_i, hi_i) - w_bar - kappa_i
    low, u = np.inf, u_i
    while True:
        u = max(brake, u - rate_i) if sgn > 0.0 else min(brake, u + rate_i)
        if u == brake:
            return min(low, braking_slack(d, s, kappa_i))
        m = -Q_i - sgn * u - w_bar
        low = min(low, hold_minimum(d, s, m, dt))
        d, s = d + s * dt + 0.5 * m * dt * dt, s + m * dt


@njit(cache=True, nogil=True, _nrt=False)
def end_state(i: int, sgn: float, u_i: float, gam1: F2, y: F1, ydot: F1, radius: float,
              w_bar: float, dt: float) -> tuple[float, float]:  # fmt: skip
    """Lower bounds (d1, s1) of the distance to edge sgn of the box c +- radius r at t + dt
    and of its rate after holding u_i on axis i (§10.6, "end"): the nominal end (w = 0)
    against the exact tube at t + dt (gam1: rows value, rate; columns gamma_L, gamma_U),
    minus the disturbance's w_bar dt^2 / 2 and w_bar dt."""
    n = y.size
    # the edge c + sgn radius r = ((1 + sgn radius) gamma_U + (1 - sgn radius) gamma_L) / 2
    a, b = 0.5 * (1.0 + sgn * radius), 0.5 * (1.0 - sgn * radius)
    y1 = y[i] + dt * ydot[i] + 0.5 * dt * dt * u_i
    v1 = ydot[i] + dt * u_i
    d1 = sgn * (a * gam1[0, n + i] + b * gam1[0, i] - y1) - 0.5 * w_bar * dt * dt
    s1 = sgn * (a * gam1[1, n + i] + b * gam1[1, i] - v1) - w_bar * dt
    return d1, s1


@njit(cache=True, nogil=True, _nrt=False)
def ramp_end_slack(i: int, sgn: float, u_i: float, gam1: F2, y: F1, ydot: F1, kappa_i: float,
                   radius: float, lo_i: float, hi_i: float, rate_i: float, w_bar: float,
                   dt: float) -> float:  # fmt: skip
    """:func:`ramp_slack` of the worst-case end state (:func:`end_state`) of holding u_i on
    axis i, for edge sgn of the box c +- radius r at t + dt."""
    d1, s1 = end_state(i, sgn, u_i, gam1, y, ydot, radius, w_bar, dt)
    return ramp_slack(d1, s1, sgn, u_i, kappa_i, lo_i, hi_i, rate_i, w_bar, dt)


#: bisection steps of :func:`ramp_bound` (the input box's width / 2^24: below 1e-6 m/s^2 for
#: the UAV's 4 m/s^2)
RAMP_BISECTIONS = 24


@njit(cache=True, nogil=True, _nrt=False)
def ramp_bound(i: int, sgn: float, gam1: F2, y: F1, ydot: F1, kappa_i: float, radius: float,
               lo_i: float, hi_i: float, rate_i: float, w_bar: float,
               dt: float) -> float:  # fmt: skip
    """For edge sgn = +1 the largest held u_i in [lo_i, hi_i] whose :func:`ramp_end_slack`
    is >= 0 (the slack does not increase with u_i: a smaller input ends farther from the
    upper edge, slower towards it and nearer its brake), lo_i if none; for sgn = -1 the
    smallest, hi_i if none. By bisection."""
    worst, best = (hi_i, lo_i) if sgn > 0.0 else (lo_i, hi_i)
    args = (gam1, y, ydot, kappa_i, radius, lo_i, hi_i, rate_i, w_bar, dt)
    if ramp_end_slack(i, sgn, worst, *args) >= 0.0:
        return worst
    if ramp_end_slack(i, sgn, best, *args) < 0.0:
        return best
    for _ in range(RAMP_BISECTIONS):  # invariant: slack(best) >= 0 > slack(worst)
        mid = 0.5 * (worst + best)
        if ramp_end_slack(i, sgn, mid, *args) >= 0.0:
            best = mid
        else:
            worst = mid
    return best


@njit(cache=True, nogil=True, _nrt=False)
def hold_minimum(d0: float, s0: float, m: float, dt: float) -> float:
    """min over tau in [0, dt] of d0 + s0 tau + m tau^2 / 2 (a lower bound of the distance
    when d_ddot >= m on the hold)."""
    low = min(d0, d0 + s0 * dt + 0.5 * m * dt * dt)
    if m > 0.0 and 0.0 < -s0 < m * dt:
        low = min(low, d0 - s0 * s0 / (2.0 * m))
    return low


@njit(cache=True, nogil=True, _nrt=False)
def braking_kappa(Q: F1, lo: F1, hi: F1, w_bar: float, out: F1) -> None:
    """kappa_i = min(-lo_i, hi_i) - w_bar - Q_i into out, Q_i the whole tube's max
    |gamma_ddot_i| (``viability.SpanTables.accel_sup``: a per-tube constant, tabulated once
    per tube, not per step)."""
    for i in range(out.size):
        out[i] = min(-lo[i], hi[i]) - w_bar - Q[i]


@njit(cache=True, nogil=True, _nrt=False)
def edge_margins(i: int, u_i: float, gam0: F2, gam1: F2, y: F1, ydot: F1, Q_i: float,
                 kappa_i: float, rho: float, w_bar: float,
                 dt: float) -> tuple[float, float]:  # fmt: skip
    """(stay, end) of axis i under the held input u_i, normalized by rho r_i(t + dt), the
    worse of the two edges: stay = min over the hold of the distance's lower bound, end =
    :func:`braking_slack` of the worst-case end state. gam0: tube at t (rows: value, rate;
    columns gamma_L then gamma_U), gam1: the same at t + dt."""
    n = y.size
    lo0, hi0, lo1, hi1 = gam0[0, i], gam0[0, n + i], gam1[0, i], gam1[0, n + i]
    scale = rho * 0.5 * (hi1 - lo1)
    stay, end = np.inf, np.inf
    for sgn in (1.0, -1.0):
        # the edge c + sgn rho r = ((1 + sgn rho) gamma_U + (1 - sgn rho) gamma_L) / 2
        a, b = 0.5 * (1.0 + sgn * rho), 0.5 * (1.0 - sgn * rho)
        d0 = sgn * (a * hi0 + b * lo0 - y[i])
        s0 = sgn * (a * gam0[1, n + i] + b * gam0[1, i] - ydot[i])
        m = -Q_i - sgn * u_i - w_bar
        stay = min(stay, hold_minimum(d0, s0, m, dt))
        d1, s1 = end_state(i, sgn, u_i, gam1, y, ydot, rho, w_bar, dt)
        end = min(end, braking_slack(d1, s1, kappa_i))
    return stay / scale, end / scale


@njit(cache=True, nogil=True, _nrt=False)
def braking_margin(u: F1, gam0: F2, gam1: F2, y: F1, ydot: F1, Q: F1, kappa: F1, rho: float,
                   w_bar: float, dt: float) -> tuple[float, float]:  # fmt: skip
    """(stay, end) of the held input u over all axes (:func:`edge_margins`); both >= 0:
    braking-certified. Q: the period's |gamma_ddot| bounds per axis."""
    stay, end = np.inf, np.inf
    for i in range(y.size):
        s_i, e_i = edge_margins(i, u[i], gam0, gam1, y, ydot, Q[i], kappa[i], rho, w_bar, dt)
        stay, end = min(stay, s_i), min(end, e_i)
    return stay, end


#: inputs per axis the backup tries besides the two "leave the edge" ones: evenly spaced over
#: [lo_i, hi_i], both full brakes included
BACKUP_GRID = 9


@njit(cache=True, nogil=True, _nrt=False)
def edge_rate(i: int, sgn: float, gam0: F2, ydot: F1, rho: float) -> float:
    """s = d_dot of edge sgn (+1 upper, -1 lower) of axis i at t (gam0: tube at t)."""
    n = ydot.size
    a, b = 0.5 * (1.0 + sgn * rho), 0.5 * (1.0 - sgn * rho)
    return sgn * (a * gam0[1, n + i] + b * gam0[1, i] - ydot[i])


@njit(cache=True, nogil=True, _nrt=False)
def leave_input(sgn: float, s0: float, Q_i: float, w_bar: float, dt: float, lo_i: float,
                hi_i: float) -> float:  # fmt: skip
    """The input that keeps d_dot >= 0 of edge sgn over the hold from s0 >= 0 with the least
    push towards the other edge: d_ddot >= -Q - sgn u - w_bar = -s0 / dt (Theorem V2,
    options O_U, O_L); clipped to [lo_i, hi_i]."""
    u = sgn * (s0 / dt - Q_i - w_bar)
    return min(max(u, lo_i), hi_i)


@njit(cache=True, nogil=True, _nrt=False)
def braking_backup(gam0: F2, gam1: F2, y: F1, ydot: F1, Q: F1, kappa: F1, rho: float,
                   w_bar: float, dt: float, lo: F1, hi: F1, need_end: bool,
                   u_out: F1) -> None:  # fmt: skip
    """Per axis, of the inputs "leave the upper edge" and "leave the lower edge"
    (:func:`leave_input`, where that edge's s >= 0) and :data:`BACKUP_GRID` evenly spaced ones
    in [lo_i, hi_i] (both full brakes included), the one with the largest min(stay, end)
    (:func:`edge_margins`; ties: the first). These contain the options of Theorem V2, so it
    certifies whenever the theorem's conditions hold. ``need_end`` False (the last period,
    which ends after t_c): only "stay" counts."""
    for i in range(y.size):
        best, pick = -np.inf, lo[i]
        for k in range(BACKUP_GRID + 2):
            if k < 2:
                sgn = 1.0 if k == 0 else -1.0
                s0 = edge_rate(i, sgn, gam0, ydot, rho)
                if s0 < 0.0:
                    continue
                u_i = leave_input(sgn, s0, Q[i], w_bar, dt, lo[i], hi[i])
            elif k < BACKUP_GRID + 1:
                u_i = lo[i] + (hi[i] - lo[i]) * (k - 2) / (BACKUP_GRID - 1)
            else:
                u_i = hi[i]
            s_i, e_i = edge_margins(i, u_i, gam0, gam1, y, ydot, Q[i], kappa[i], rho, w_bar, dt)
            m_i = min(s_i, e_i) if need_end else s_i
            if m_i > best:
                best, pick = m_i, u_i
        u_out[i] = pick


@njit(cache=True, nogil=True)
def width_need(r_dot: float, rho: float, a: float, g: float, kappa: float, dt: float) -> float:
    """The width W = 2 rho r that Theorem V2 needs at an instant where W_dot = 2 rho r_dot
    (docs/theory.md §10.6): max(2 c1, h0 + c3, 2 c2 if W_dot < 0) with Wm = max(0, -W_dot),
    a = max(-lo, hi) + w_bar + Q, g = Q + w_bar and
    h0 = a dt^2 / 2 + (a dt)^2 / (2 kappa), c1 = g dt^2 + (2 g dt)^2 / (2 kappa),
    c2 = Wm dt + a dt^2 / 2 + (Wm + a dt)^2 / (2 kappa),
    c3 = max((a dt + Wm) dt + g dt^2, Wm dt + a dt^2 / 2 + g dt^2 + (Wm + 2 g dt)^2 / (2 kappa))."""
    Wm = max(0.0, -2.0 * rho * r_dot)
    k2 = 2.0 * kappa
    h0 = 0.5 * a * dt * dt + (a * dt) ** 2 / k2
    c1 = g * dt * dt + (2.0 * g * dt) ** 2 / k2
    c3 = max((a * dt + Wm) * dt + g * dt * dt,
             Wm * dt + 0.5 * a * dt * dt + g * dt * dt + (Wm + 2.0 * g * dt) ** 2 / k2)
    need = max(2.0 * c1, h0 + c3)
    if Wm > 0.0:
        need = max(need, 2.0 * (Wm * dt + 0.5 * a * dt * dt + (Wm + a * dt) ** 2 / k2))
    return need


