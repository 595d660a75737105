"""The STT-CBF shield algorithm, written once: compiled, generic in n and m, on rows.

Every shield of the package runs these functions: :class:`~sttcbf_gym.shields.STTCBFShield`
on one row, :class:`~sttcbf_gym.shields.BatchedSTTCBFShield` on N rows. A row is one plant
state (x, p) at a time t with a reference input u_ref; the plant (:mod:`sttcbf_gym.plant`)
enters through three compiled functions, ``dynamics``, ``output`` and ``predict``, passed to
:func:`filter_rows` by the plant's compiled entry. Per row, in this order (docs/theory.md):

1. the CBF row (a, beta) of relative degree 1 or 2 (§4; the HO-CBF row with the mixed term
   2 b_tx . y_dot), robust to the disturbance bound w_bar (|b_x|_1 w_bar);
2. the input box of the step: the physical bounds, the input-rate limit around the previous
   input (§7.9) and, at relative degree 2, the error-rate box (§7.10);
3. the exact row-plus-box QP with its slack relaxation (§6, :func:`sttcbf_gym.qp.row_box_exact`);
4. the cheap "cannot fail" test (§7.7) and otherwise the sampled-data verification of the held
   input over the whole period (§7.2-7.6: one sub-interval, then n_verify, refined x4, x16,
   x64), tightening rounds and blends
   towards the backup input (§7.8, §10), never the policy's input with an uncertified bound.

The functions that receive the plant's functions are inlined into the plant's entry
(``inline="always"``): numba would otherwise store a compiled function passed through a loop as
a process-specific address, which its on-disk cache refuses. The steps they call are compiled
once each (their own small helpers inlined into them), so an entry stays quick to compile;
those that allocate nothing are compiled without numba's reference counting (``_nrt=False``):
a call of a compiled step otherwise increfs and decrefs each of its array arguments (some 25
for :func:`verify_level`); on the robot's vector env this cut the core's time per row from
2.1 to 1.2 us.
Nothing here knows an environment or Gymnasium; the float and integer parameters are packed in
``cf`` and ``ci`` (indices ``C_*``, ``I_*``); per-row floats in ``rowf`` (``R_*``); results in
``u_out``, ``outf`` (``O_*``) and ``outi`` (``OI_*``). The parameters and every work array
live in two workspaces the caller allocates once (:func:`workspaces`): a call of the single
shield is dominated by fixed costs, and allocating some twenty arrays per call was one.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

from sttcbf_gym import compile_notice
from sttcbf_gym.barrier import b_of_error, barrier_at
from sttcbf_gym.braking import braking_backup, braking_kappa, braking_margin, ramp_bound
from sttcbf_gym.qp import row_box_exact
from sttcbf_gym.tube_eval import span_at, tube_eval

compile_notice.install()

__all__ = [
    "BACKUP",
    "C_A1",
    "C_A2",
    "C_ALPHA",
    "C_BMARGIN",
    "C_BRHO",
    "C_DT",
    "C_H",
    "C_K2",
    "C_L",
    "C_MAXRATE",
    "C_RAMP",
    "C_RHO",
    "C_VAUTH",
    "C_WBAR",
    "I_MAXT",
    "I_MODE",
    "I_RD",
    "I_TABLEV",
    "I_VERIFY",
    "MODE_BACKUP",
    "MODE_FILTER",
    "MODE_ROW",
    "MODE_VERIFY",
    "N_CF",
    "N_CI",
    "N_OUTF",
    "N_OUTI",
    "N_ROWF",
    "N_WHEAD",
    "OI_STATUS",
    "OI_VERIFIED",
    "OPTIMAL",
    "O_B",
    "O_BETA",
    "O_MARGIN",
    "O_NU",
    "O_ROUNDS",
    "O_SLACK",
    "RELAXED",
    "R_HASPREV",
    "R_K1",
    "R_T",
    "W_NLEV",
    "W_PMAX",
    "W_T0",
    "backup_velocity_row",
    "filter_rows",
    "workspace_lengths",
    "workspaces",
]  # fmt: skip

F1 = NDArray[np.float64]  # (annotations only: numba types the arguments at the call)
F2 = NDArray[np.float64]
F3 = NDArray[np.float64]
F4 = NDArray[np.float64]
I1 = NDArray[np.int64]

#: float parameters (cf): barrier a1, a2; alpha (rd 1); k2 (rd 2); disturbance bound w_bar;
#: L = sup |phi'|, H = sup |phi''| + a1 L^2 (§2.6); control period; b_margin; slack weight;
#: velocity authority (NaN: none); max error rate (rd 2; NaN: from the inputs, 0: off);
#: rd 2: inner-box radius of the braking certificate (NaN: off; docs/theory.md §10.6); rd 2
#: with an input-rate limit: radius of the ramp box (NaN: off; §7.11)
(C_A1, C_A2, C_ALPHA, C_K2, C_WBAR, C_L, C_H, C_DT, C_BMARGIN, C_RHO, C_VAUTH,
 C_MAXRATE, C_BRHO, C_RAMP) = range(14)  # fmt: skip
N_CF = 14
#: integer parameters (ci): relative degree, verify (0/1), tightening rounds, mode, the
#: verification level whose sub-samples the group table holds (the user's first level; the
#: one-interval level before it reads the same table, docs/theory.md §7.6)
I_RD, I_VERIFY, I_MAXT, I_MODE, I_TABLEV = range(5)
N_CI = 5
#: header of the integer workspace (:func:`workspaces`): number of verification levels, the
#: largest level's sub-samples, the sub-samples of the level ``ci[I_TABLEV]``
W_NLEV, W_PMAX, W_T0 = range(3)
N_WHEAD = 3
#: modes: the shield's decision; or, for inspection and tests, only the CBF row (a into U,
#: beta into outf[O_BETA]), the backup input, or the verification margin of the input UR
MODE_FILTER, MODE_ROW, MODE_BACKUP, MODE_VERIFY = range(4)
#: per-row floats (rowf): time, k1 (rd 2), previous input held (1.0) or none (0.0)
R_T, R_K1, R_HASPREV = range(3)
N_ROWF = 3
#: per-row float results (outf) and integer results (outi)
O_B, O_SLACK, O_MARGIN, O_NU, O_ROUNDS, O_BETA = range(6)
N_OUTF = 6
OI_STATUS, OI_VERIFIED = range(2)
N_OUTI = 2
#: status codes
OPTIMAL, RELAXED, BACKUP = 0, 1, 2
#: rows per block of :func:`filter_rows` (its groups' tube tables are evaluated per block)
ROW_BLOCK = 256
#: box rows: lower bound, upper bound, K's diagonal, input-rate limit (NaN: none)
BOX_LO, BOX_HI, BOX_K, BOX_RATE = range(4)
#: a row's ``tube`` tuple: its slot's span tables (starts, taylor, n_spans, t_c, rate, accel,
#: r_low) and the whole tube's max |gamma_ddot| per axis (T_QSUP), then its group's tables
#: (:func:`tube_groups`): gamma at t (order 2), at t + dt (order 1), :func:`period_bounds`,
#: gamma at the sub-samples t + taus[k] of level ``ci[I_TABLEV]``
T_QSUP, T_GAM0, T_GAMEND, T_PER, T_SAMPLES = 7, 8, 9, 10, 11


# --------------------------------------------------------------------------------------------
# borrowed arrays: the per-row loop without reference counting
# --------------------------------------------------------------------------------------------
@intrinsic
def borrowed(typingctx, arr):  # type: ignore[no-untyped-def]
    """The array ``arr`` without its owner (meminfo and parent set to NULL).

    Every view a compiled function takes (``X[i]``, ``ws[1, :n]``, ...) increments and later
    decrements its owner's reference count with an atomic instruction; in the per-row loop
    these were a third of the shield's time. A view of a borrowed array has no owner, so the
    counting is skipped. The caller must keep ``arr`` itself alive while the result is used
    (:func:`filter_rows` borrows its arguments and workspaces, all held until it returns)."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        ary = context.make_array(sig.args[0])(context, builder, value=args[0])
        ary.meminfo = cgutils.get_null_value(ary.meminfo.type)
        ary.parent = cgutils.get_null_value(ary.parent.type)
        return ary._getvalue()

    return arr(arr), codegen


@intrinsic
def unliteral(typingctx, x):  # type: ignore[no-untyped-def]
    """x with its literal type dropped: a constant passed to a compiled step would compile a
    specialization of the step for that literal, beside the one Python's calls use."""
    ty = types.unliteral(x)

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return context.cast(builder, args[0], sig.args[0], sig.return_type)

    return ty(x), codegen


# --------------------------------------------------------------------------------------------
# the CBF row (docs/theory.md §4)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def cbf_row(gam: F2, y: F1, ydot: F1, f: F1, g: F2, cf: F1, rd: int, k1: float, ws: F2,
            a_out: F1) -> tuple[float, float]:  # fmt: skip
    """Fill a = g^T b_x into ``a_out``; return (beta with nu = 0, b).

    rd 1: beta = -alpha b - b_t - b_x . f + w_bar |b_x|_1;
    rd 2: beta = -(b_tt + 2 b_tx . y_dot + y_dot^T b_xx y_dot + b_x . f) - (k1 + k2) b_dot
          - k1 k2 b + w_bar |b_x|_1, b_dot = b_t + b_x . y_dot.
    ``ws``: scratch (10 + n, n)."""
    n = y.size
    b_x, b_tx, b_xx = ws[6], ws[7], ws[10 : 10 + n]
    b, b_t, b_tt = barrier_at(gam, y, cf[C_A1], cf[C_A2], rd, ws[:6], b_x, b_xx, b_tx)
    robust, drift = 0.0, 0.0
    for i in range(n):
        robust += abs(b_x[i])
        drift += b_x[i] * f[i]
    for j in range(g.shape[1]):
        acc = 0.0
        for i in range(n):
            acc += g[i, j] * b_x[i]
        a_out[j] = acc
    if rd == 1:
        return -cf[C_ALPHA] * b - b_t - drift + cf[C_WBAR] * robust, b
    bdot = b_t
    for i in range(n):
        bdot += b_x[i] * ydot[i]
        drift += 2.0 * b_tx[i] * ydot[i]
        for j in range(n):
            drift += ydot[i] * b_xx[i, j] * ydot[j]
    k2 = cf[C_K2]
    return -(b_tt + drift) - (k1 + k2) * bdot - k1 * k2 * b + cf[C_WBAR] * robust, b


# --------------------------------------------------------------------------------------------
# the tube on the coming period, and the input box
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def period_bounds(starts: F1, n_spans: int, t_c: float, rate: F2, accel: F2, r_low: F2,
                  t: float, dt: float, out: F2) -> None:  # fmt: skip
    """Per axis on [t, t + dt] (B-spline convex hull, docs/theory.md §7.1): out[0] = R (max
    of |c_dot|, |r_dot|), out[1] = Q (the same for second derivatives), out[2] = r_low."""
    s0 = span_at(starts, n_spans, t_c, t)[0]
    s1 = max(s0, span_at(starts, n_spans, t_c, t + dt)[0])
    for i in range(rate.shape[1]):
        R, Q, rl = 0.0, 0.0, np.inf
        for s in range(s0, s1 + 1):
            R = max(R, rate[s, i])
            Q = max(Q, accel[s, i])
            rl = min(rl, r_low[s, i])
        out[0, i], out[1, i], out[2, i] = R, Q, rl


@njit(cache=True, nogil=True, inline="always")
def rate_limit_box(box: F2, u_prev: F1, lo: F1, hi: F1) -> None:
    """|u - u_prev| <= rate limit intersected with [lo, hi] in place (§7.9); where they do not
    meet, the rate limit wins (its point nearest the box's centre)."""
    for j in range(lo.size):
        lim = box[BOX_RATE, j]
        if not np.isfinite(lim):
            continue
        r_lo = max(u_prev[j] - lim, box[BOX_LO, j])
        r_hi = min(u_prev[j] + lim, box[BOX_HI, j])
        l2, h2 = max(lo[j], r_lo), min(hi[j], r_hi)
        if l2 > h2:
            near = min(max(0.5 * (lo[j] + hi[j]), r_lo), r_hi)
            l2 = h2 = near
        lo[j], hi[j] = l2, h2


@njit(cache=True, nogil=True, inline="always")
def error_rate_box(gam0: F2, gam1: F2, y: F1, ydot: F1, f: F1, g: F2, cf: F1, box: F2,
                   lo: F1, hi: F1) -> None:  # fmt: skip
    """Relative degree 2, diagonal square g: |e_i_dot| <= rate at the end of the period
    through the input box (a heuristic, docs/theory.md §7.10). gam0: tube at t (order 0),
    gam1: tube at t + dt (order 1)."""
    n = y.size
    if g.shape[1] != n:
        return
    for i in range(n):
        for j in range(n):
            if i != j and g[i, j] != 0.0:
                return
    rate, dt = cf[C_MAXRATE], cf[C_DT]
    if rate == 0.0:
        return
    if not np.isfinite(rate):  # from |b_x| u ~ u / r against (2 a2 + a1 L^2) e_dot^2
        umin, rmin = np.inf, np.inf
        for j in range(n):
            umin = min(umin, max(abs(box[BOX_LO, j]), abs(box[BOX_HI, j])))
            rmin = min(rmin, 0.5 * (gam1[0, n + j] - gam1[0, j]))
        rate = 0.5 * math.sqrt(umin / (rmin * cf[C_H]))
    for i in range(n):
        c0 = 0.5 * (gam0[0, n + i] + gam0[0, i])
        r0 = 0.5 * (gam0[0, n + i] - gam0[0, i])
        r1 = 0.5 * (gam1[0, n + i] - gam1[0, i])
        cd = 0.5 * (gam1[1, n + i] + gam1[1, i])
        rd = 0.5 * (gam1[1, n + i] - gam1[1, i])
        centre_speed = cd + (y[i] - c0) / r0 * rd
        u1 = ((centre_speed - rate * r1 - ydot[i]) / dt - f[i]) / g[i, i]
        u2 = ((centre_speed + rate * r1 - ydot[i]) / dt - f[i]) / g[i, i]
        lo_i = max(box[BOX_LO, i], min(u1, u2))
        hi_i = min(box[BOX_HI, i], max(u1, u2))
        if lo_i > hi_i:  # already too fast: brake as hard as the bounds allow
            lo_i = hi_i = min(max(0.5 * (u1 + u2), box[BOX_LO, i]), box[BOX_HI, i])
        lo[i], hi[i] = lo_i, hi_i


@njit(cache=True, nogil=True, inline="always")
def ramp_box(gam1: F2, y: F1, ydot: F1, kappa: F1, cf: F1, box: F2, lo: F1, hi: F1) -> None:
    """Relative degree 2 with an input-rate limit: the held input must leave the worst-case
    end state from which the ramp to full braking keeps y inside the box c +- cf[C_RAMP] r
    on both edges of every axis (:func:`sttcbf_gym.braking.ramp_bound`), a heuristic
    tightening of the input box (docs/theory.md §7.11). Where the two edges' bounds cross,
    the box collapses to their midpoint clipped to it (as :func:`error_rate_box`)."""
    radius, wbar, dt = cf[C_RAMP], cf[C_WBAR], cf[C_DT]
    for i in range(y.size):
        if not kappa[i] > 0.0:
            continue  # (full braking cannot beat the disturbance and the tube: no ramp)
        lo_p, hi_p, rate = box[BOX_LO, i], box[BOX_HI, i], box[BOX_RATE, i]
        u_up = ramp_bound(i, 1.0, gam1, y, ydot, kappa[i], radius, lo_p, hi_p, rate, wbar, dt)
        u_dn = ramp_bound(i, -1.0, gam1, y, ydot, kappa[i], radius, lo_p, hi_p, rate, wbar, dt)
        lo_i, hi_i = max(lo[i], u_dn), min(hi[i], u_up)
        if lo_i > hi_i:
            lo_i = hi_i = min(max(0.5 * (u_dn + u_up), lo[i]), hi[i])
        lo[i], hi[i] = lo_i, hi_i


# --------------------------------------------------------------------------------------------
# sampled-data verification (docs/theory.md §7)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def cannot_fail(b: float, V: F1, gdot: F1, per: F2, cf: F1, rd: int) -> bool:
    """True when the held input cannot bring b below b_margin within one period: the
    first-order worst-case drop L max_i (V_i + w + 2 R_i) dt / r_low_i (docs/theory.md (7.8))
    is smaller than b - b_margin. V: the plant's bound on the nominal |y_dot| over the hold;
    w = w_bar (rd 1) or w_bar dt (rd 2); gdot: |gamma_dot| at t (2n,)."""
    n = V.size
    dt = cf[C_DT]
    w = cf[C_WBAR] if rd == 1 else cf[C_WBAR] * dt
    drop = 0.0
    for i in range(n):
        R = min(max(abs(gdot[i]), abs(gdot[n + i])) + per[1, i] * dt, per[0, i])
        drop = max(drop, (V[i] + w + 2.0 * R) * dt / per[2, i])
    return b - cf[C_L] * drop >= cf[C_BMARGIN]


@njit(cache=True, nogil=True, inline="always")
def sample_b(Y: F2, k: int, t: float, taus: F1, tube: tuple, cf: F1, ws: F2, gam: F2,
             stride: int) -> None:  # fmt: skip
    """b, |e| and r of the nominal output at sub-sample k into ws[0, k], ws[3 : 3 + n, k] and
    ws[5 + n : 5 + 2 n, k] (the tube at t + taus[k] by :func:`tube_eval`; where ``stride`` >
    0, entry k * stride of the table of the row's group, :func:`tube_groups`)."""
    n = Y.shape[1]
    if stride > 0:
        gk = tube[T_SAMPLES][k * stride]
    else:
        tube_eval(tube[0], tube[1], tube[2], tube[3], t + taus[k], 0, gam)
        gk = gam[0]
    e = ws[1, :n]
    for i in range(n):
        lo, hi = gk[i], gk[n + i]
        r = 0.5 * (hi - lo)
        e[i] = (Y[k, i] - 0.5 * (hi + lo)) / r
        ws[3 + i, k] = abs(e[i])
        ws[5 + n + i, k] = r
    ws[0, k] = b_of_error(e, cf[C_A1], cf[C_A2], 0, e, ws[2:3, :1], ws[3 + n : 5 + n, :n])


@njit(cache=True, nogil=True, inline="always")
def interval_bound(k: int, npts: int, V: F1, A: F1, has_accel: bool, per: F2, cf: F1,
                   rd: int, taus: F1, ws: F2) -> tuple[float, float]:  # fmt: skip
    """(lower bound of b on sub-interval k minus nothing, the disturbance term of its end) from
    the samples k, k + 1 (docs/theory.md (7.2)-(7.5)); -inf when the tube is too thin."""
    n = V.size
    L, H, dt, wbar = cf[C_L], cf[C_H], cf[C_DT], cf[C_WBAR]
    dtau = dt / (npts - 1)
    tau = taus[k + 1]
    shift = wbar * tau if rd == 1 else 0.5 * wbar * tau * tau
    Emax, Edmax, dist = 0.0, 0.0, 0.0
    for i in range(n):
        R, Q = per[0, i], per[1, i]
        r_min = max(min(ws[5 + n + i, k], ws[5 + n + i, k + 1]) - 0.5 * dtau * R, per[2, i])
        denom = r_min - 0.5 * dtau * R
        if denom <= 0.0:
            return -np.inf, np.inf  # the tube is too thin for this resolution
        e_hat = max(ws[3 + i, k], ws[3 + i, k + 1])
        E = (V[i] + R * (1.0 + e_hat)) / denom  # (7.3)
        Emax = max(Emax, E)
        if has_accel:
            Edmax = max(Edmax, (A[i] + Q * (1.0 + e_hat + 0.5 * dtau * E) + 2.0 * E * R) / r_min)
        dist = max(dist, shift / r_min)
    if has_accel:
        between = (H * Emax * Emax + L * Edmax) * (dtau * dtau / 8.0)
    else:
        between = L * Emax * 0.5 * dtau
    return min(ws[0, k], ws[0, k + 1]) - between - L * dist, L * dist


@njit(cache=True, nogil=True, inline="always")
def ensure_sample(Y: F2, k: int, t: float, taus: F1, tube: tuple, cf: F1, ws: F2, gam: F2,
                  have: I1, stamp: int, stride: int) -> None:  # fmt: skip
    """:func:`sample_b` at k unless this level already has it (``have[k] == stamp``)."""
    if have[k] != stamp:
        sample_b(Y, k, t, taus, tube, cf, ws, gam, stride)
        have[k] = stamp


@njit(cache=True, nogil=True, inline="always")
def reuse_samples(ws: F2, have: I1, prev: int, npts: int) -> None:
    """Mark as computed, for the level of ``npts`` samples that starts (stamp ``have[-1]``),
    the samples it shares with what this row has computed: tau = 0 (the current output and
    tube, the same for every candidate input) once column 0 holds it (its stamp is later than
    ``have[-2]``, the stamp at the row's start), and, when the same input's previous level
    had ``prev`` > 0 samples whose sub-intervals split this level's evenly, every one of them
    it computed (moved to its column here). Every level's offsets are k (dt / J) with 0 and
    dt exact (``row_filter``), so a shared offset has the same bits at both levels, and so
    has its sample."""
    n = (ws.shape[0] - 5) // 2
    if have[0] > have[-2]:
        have[0] = have[-1]
    if prev < 2 or (npts - 1) % (prev - 1) != 0:
        return
    ratio, done = (npts - 1) // (prev - 1), have[-1] - 1  # (the previous level's stamp)
    for j in range(prev - 1, 0, -1):  # (from the last: a column is read before it is written)
        src, dst = j, j * ratio
        if have[src] != done:
            continue  # (that level stopped before it needed this sample)
        ws[0, dst] = ws[0, src]
        for i in range(n):  # |e_i| and r_i (sample_b's layout)
            ws[3 + i, dst], ws[5 + n + i, dst] = ws[3 + i, src], ws[5 + n + i, src]
        have[dst] = have[-1]


@njit(cache=True, nogil=True, _nrt=False)
def verify_level(Y: F2, t: float, taus: F1, npts: int, V: F1, A: F1, has_accel: bool,
                 tube: tuple, per: F2, cf: F1, rd: int, ws: F2, gam: F2, floor: float,
                 first: int, have: I1, stamp: int, stride: int) -> tuple[float, int]:  # fmt: skip
    """Lower bound of b over the period minus the requirements (>= 0: safe), on ``npts - 1``
    sub-intervals: the margin (7.7) of docs/theory.md §7.2-7.5, i.e. min(end term, min_k
    lower_k), and the sub-interval where it is lowest. Y: nominal outputs at t + taus
    (npts, n); V, A: the plant's bounds on |y_dot|, |y_ddot| of the nominal motion; per:
    :func:`period_bounds`. ``ws``: scratch (5 + 2n, max(npts, n)); ``gam``: (1, 2n);
    ``stride``: > 0 where the tube at this level's sub-samples is tabulated in ``tube``.

    ``floor``: the margin of the coarser levels. As soon as the running minimum is <= floor,
    max(floor, this level) = floor is certain and the rest is skipped (the value returned is
    then some number <= floor): every margin that can pass or raise the candidate's margin is
    computed in full, so the final margin is exact. The four sub-intervals from ``first`` on
    (where the coarser level was lowest) are visited first, which finds such a minimum
    early; samples are computed once per level (``have``, ``stamp``)."""
    last = npts - 1
    ensure_sample(Y, last - 1, t, taus, tube, cf, ws, gam, have, stamp, stride)
    ensure_sample(Y, last, t, taus, tube, cf, ws, gam, have, stamp, stride)
    lower, dist_end = interval_bound(last - 1, npts, V, A, has_accel, per, cf, rd, taus, ws)
    lowest, arg = min(lower, ws[0, last] - dist_end - cf[C_BMARGIN]), last - 1
    if lowest <= floor:
        return lowest, arg
    lo_blk, hi_blk = min(first, last - 1), min(first + 4, last - 1)
    for q in range(last - 1 + hi_blk - lo_blk):
        # the block [lo_blk, hi_blk) first, then the others in order
        k = lo_blk + q if q < hi_blk - lo_blk else q - (hi_blk - lo_blk)
        if q >= hi_blk - lo_blk and lo_blk <= k < hi_blk:
            continue
        ensure_sample(Y, k, t, taus, tube, cf, ws, gam, have, stamp, stride)
        ensure_sample(Y, k + 1, t, taus, tube, cf, ws, gam, have, stamp, stride)
        lk = interval_bound(k, npts, V, A, has_accel, per, cf, rd, taus, ws)[0]
        if lk < lowest:
            lowest, arg = lk, k
            if lowest <= floor:
                return lowest, arg
    return lowest, arg


@njit(cache=True, nogil=True, inline="always")
def verify_input(predict, x: F1, p: F1, u: F1, t: float, tube: tuple, levels: F2, nlev: I1,
                 per: F2, cf: F1, rd: int, tab: int, ws: tuple,
                 cap: float = 0.0) -> float:  # fmt: skip
    """:func:`verify_level` of the held input u at increasing resolution until it passes
    (levels: sub-sample offsets per level, (n_levels, P_max); narrow tubes need the finer
    ones; docs/theory.md §7.6): first one interval (the cheapest certificate), then the
    user's n_verify x 4^k, until the margin is >= ``cap`` (0: verified; a caller that takes
    min(margin, c) with c < 0 passes cap = c, as a larger margin cannot change that
    minimum); a user level after the first that is -inf stops the search.
    Levels up to ``tab`` = ci[I_TABLEV] read the tube from the group table of level
    ``tab``, whose sub-samples contain theirs."""
    Y, G, _, V, A, scratch, have = ws
    margin = -np.inf
    first = unliteral(0)  # (a literal 0 would first type verify_level for it)
    ntab = nlev[tab]
    for lev in range(nlev.size):
        npts = nlev[lev]
        taus = levels[lev, :npts]
        has_accel = predict(x, p, u, cf[C_DT], taus, Y, V, A)
        have[-1] += 1  # a new stamp: no sample of this level is computed yet
        reuse_samples(scratch, have, nlev[lev - 1] if lev > 0 else 0, npts)
        stride = (ntab - 1) // (npts - 1) if lev <= tab else 0
        m_lev, arg = verify_level(Y, t, taus, npts, V, A, has_accel, tube, per, cf, rd,
                                  scratch, G[:1], margin, first, have, have[-1],
                                  stride)  # fmt: skip
        # the finer level's sub-intervals inside this level's lowest one
        nxt = nlev[min(lev + 1, nlev.size - 1)] - 1
        first = arg * nxt // (npts - 1)
        margin = max(margin, m_lev)
        if margin >= cap or (margin == -np.inf and lev > tab):
            break
    return margin


# --------------------------------------------------------------------------------------------
# the backup input (docs/theory.md §7.8, §10)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def backup_gain(dt: float) -> float:
    """Largest feedback gain k_b of the backup: k_b dt <= 1/2 keeps every axis contracting
    (docs/theory.md §10)."""
    return min(5.0, 0.5 / dt)


@njit(cache=True, nogil=True, _nrt=False)
def backup_velocity_row(c: F1, r: F1, c_end: F1, r_end: F1, y: F1, dt: float, v_auth: float,
                        out: F1) -> None:  # fmt: skip
    """Output velocity of the relative-degree-1 backup (docs/theory.md §10.2): with
    e = (y - c) / r now and (c_end, r_end) at t + dt, the straight line y + tau v ends at
    c_end + (1 - k dt) e r_end: v = (c_end - c + e (r_end - r)) / dt - k e r_end, with
    k = min(k_b, (v_auth - |v_ff|) / |v_fb|) so that |v|_2 <= v_auth (v_auth NaN: k = k_b),
    k_b = min(5, 1 / (2 dt))."""
    n = y.size
    nff, nfb = 0.0, 0.0
    for i in range(n):
        e = (y[i] - c[i]) / r[i]
        ff = (c_end[i] - c[i] + e * (r_end[i] - r[i])) / dt
        fb = -e * r_end[i]
        out[i] = ff
        nff += ff * ff
        nfb += fb * fb
    k = backup_gain(dt)
    if np.isfinite(v_auth) and nfb > 0.0:
        k = min(k, max(0.0, (v_auth - math.sqrt(nff)) / math.sqrt(nfb)))
    for i in range(n):
        out[i] += k * (-(y[i] - c[i]) / r[i] * r_end[i])


@njit(cache=True, nogil=True)
def min_norm_solve(g: F2, v: F1) -> F1:
    """The least-squares, minimum-norm u of g u = v for g of full rank (n x m): through the
    normal equations of the smaller side, solved by Gaussian elimination with partial pivoting.
    (numba's np.linalg calls LAPACK through pointers that its on-disk cache cannot store.)"""
    n, m = g.shape
    wide = n <= m
    k = n if wide else m
    M = np.empty((k, k))
    r = np.empty(k)
    for i in range(k):
        for j in range(k):
            acc = 0.0
            for q in range(m if wide else n):
                acc += g[i, q] * g[j, q] if wide else g[q, i] * g[q, j]
            M[i, j] = acc
        if wide:
            r[i] = v[i]
        else:
            acc = 0.0
            for q in range(n):
                acc += g[q, i] * v[q]
            r[i] = acc
    for c in range(k):
        piv = c
        for i in range(c + 1, k):
            if abs(M[i, c]) > abs(M[piv, c]):
                piv = i
        if piv != c:
            for j in range(k):
                M[c, j], M[piv, j] = M[piv, j], M[c, j]
            r[c], r[piv] = r[piv], r[c]
        for i in range(c + 1, k):
            fac = M[i, c] / M[c, c]
            for j in range(c, k):
                M[i, j] -= fac * M[c, j]
            r[i] -= fac * r[c]
    z = np.empty(k)
    for i in range(k - 1, -1, -1):
        acc = r[i]
        for j in range(i + 1, k):
            acc -= M[i, j] * z[j]
        z[i] = acc / M[i, i]
    if not wide:
        return z
    u = np.zeros(m)
    for j in range(m):
        for i in range(n):
            u[j] += g[i, j] * z[i]
    return u


@njit(cache=True, nogil=True)
def backup_input(y: F1, ydot: F1, f: F1, g: F2, gam0: F2, gam_end: F2, cf: F1, rd: int,
                 box: F2, lo: F1, hi: F1, u_out: F1) -> None:  # fmt: skip
    """The input that steers the output towards the tube centre: rd 1 the viability law
    (:func:`backup_velocity_row`), rd 2 a PD law on y - c; u = g^+ (target - f), scaled
    (not clipped) into the physical box so that it still points the same way, then clipped
    to the step box [lo, hi]. gam0: tube at t (order 2), gam_end: at t + dt (order 0)."""
    n = y.size
    dt = cf[C_DT]
    c, r = np.empty(n), np.empty(n)
    target = np.empty(n)
    for i in range(n):
        c[i] = 0.5 * (gam0[0, n + i] + gam0[0, i])
        r[i] = 0.5 * (gam0[0, n + i] - gam0[0, i])
    if rd == 1:
        c_end, r_end = np.empty(n), np.empty(n)
        for i in range(n):
            c_end[i] = 0.5 * (gam_end[0, n + i] + gam_end[0, i])
            r_end[i] = 0.5 * (gam_end[0, n + i] - gam_end[0, i])
        backup_velocity_row(c, r, c_end, r_end, y, dt, cf[C_VAUTH], target)
    else:
        wn = min(3.0, 0.3 / dt)
        for i in range(n):
            cd = 0.5 * (gam0[1, n + i] + gam0[1, i])
            cdd = 0.5 * (gam0[2, n + i] + gam0[2, i])
            target[i] = cdd - wn * wn * (y[i] - c[i]) - 2.0 * wn * (ydot[i] - cd)
    u = min_norm_solve(g, target - f)
    excess = 0.0
    for j in range(u.size):
        mid = 0.5 * (box[BOX_LO, j] + box[BOX_HI, j])
        half = 0.5 * (box[BOX_HI, j] - box[BOX_LO, j])
        excess = max(excess, abs(u[j] - mid) / half)
    for j in range(u.size):
        mid = 0.5 * (box[BOX_LO, j] + box[BOX_HI, j])
        uj = mid + (u[j] - mid) / excess if excess > 1.0 else u[j]
        u_out[j] = min(max(uj, lo[j]), hi[j])


# --------------------------------------------------------------------------------------------
# relative degree 2: the braking certificate (docs/theory.md §10.6, :mod:`sttcbf_gym.braking`)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def braking_on(cf: F1, rd: int) -> bool:
    """Whether the step requires the braking certificate (rd 2, a double integrator)."""
    return rd == 2 and np.isfinite(cf[C_BRHO])


@njit(cache=True, nogil=True, inline="always")
def braking_end_needed(t: float, dt: float, t_c: float) -> bool:
    """The end state must be in K(t + dt) unless the period ends after t_c (no next step;
    nothing after t_c is part of the spec)."""
    return t + dt <= t_c + 1e-9


@njit(cache=True, nogil=True, inline="always")
def verify_candidate(predict, x: F1, p: F1, u: F1, t: float, tube: tuple, levels: F2,
                     nlev: I1, per: F2, cf: F1, ci: I1, ws: tuple,
                     bk: tuple) -> float:  # fmt: skip
    """:func:`verify_input`, with the braking requirement where :func:`braking_on`
    (docs/theory.md §10.6): the worst-case end state must lie in K(t + dt) ("end"), and the
    hold is certified by the braking bound ("stay") or by :func:`verify_input`. A braking-
    certified input returns 0 (b >= b_margin on the whole hold is certified, so 0 bounds the
    margin (7.7) from below); otherwise min(margin, end), with the margin raised to 0 where
    "stay" holds: in every case a lower bound of what (7.7) bounds, and >= 0 iff verified.
    bk: (y, y_dot, f, g, tube at t, tube at t + dt, kappa)."""
    rd, tab = ci[I_RD], ci[I_TABLEV]
    stay, end = -np.inf, np.inf  # without braking: the margin of verify_input alone
    if braking_on(cf, rd):
        stay, end = braking_margin(u, bk[4], bk[5], bk[0], bk[1], per[1], bk[6], cf[C_BRHO],
                                   cf[C_WBAR], cf[C_DT])  # fmt: skip
        if not braking_end_needed(t, cf[C_DT], tube[3]):
            end = np.inf
    if stay >= 0.0:
        return min(0.0, end)  # = min(max(margin, 0), end): no verification needed
    # the only call site of the verification: every site is a copy in each plant's entry
    margin = verify_input(predict, x, p, u, t, tube, levels, nlev, per, cf, rd, tab, ws,
                          min(0.0, end))  # fmt: skip
    return min(margin, end)


@njit(cache=True, nogil=True, inline="always")
def backup_candidate(bk: tuple, t: float, t_c: float, per: F2, cf: F1, rd: int, box: F2,
                     lo: F1, hi: F1, u_out: F1) -> None:  # fmt: skip
    """The backup input: the braking backup (:func:`sttcbf_gym.braking.braking_backup`)
    where :func:`braking_on`, else :func:`backup_input`."""
    if braking_on(cf, rd):
        braking_backup(bk[4], bk[5], bk[0], bk[1], per[1], bk[6], cf[C_BRHO], cf[C_WBAR],
                       cf[C_DT], lo, hi, braking_end_needed(t, cf[C_DT], t_c), u_out)  # fmt: skip
    else:
        backup_input(bk[0], bk[1], bk[2], bk[3], bk[4], bk[5], cf, rd, box, lo, hi, u_out)


@njit(cache=True, nogil=True, inline="always")
def skip_end_ok(u: F1, t: float, t_c: float, per: F2, cf: F1, rd: int, bk: tuple) -> bool:
    """The pre-test may skip the verification only if the end state is also in K(t + dt)
    where :func:`braking_on` (the pre-test knows nothing of K)."""
    if not braking_on(cf, rd) or not braking_end_needed(t, cf[C_DT], t_c):
        return True
    return braking_margin(u, bk[4], bk[5], bk[0], bk[1], per[1], bk[6], cf[C_BRHO],
                          cf[C_WBAR], cf[C_DT])[1] >= 0.0  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def braking_kappa_row(tube: tuple, box: F2, cf: F1, rd: int, out: F1) -> None:
    """kappa of :mod:`sttcbf_gym.braking` for this row's tube (only where braking or the
    ramp box is on)."""
    if braking_on(cf, rd) or (rd == 2 and np.isfinite(cf[C_RAMP])):
        braking_kappa(tube[T_QSUP], box[BOX_LO], box[BOX_HI], cf[C_WBAR], out)


# --------------------------------------------------------------------------------------------
# one row: the QP, then the candidates (docs/theory.md §7.8)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def solve_qp(ur: F1, a_s: F1, beta_s: float, lo: F1, hi: F1, box: F2, cf: F1, u: F1,
             qpw: F2) -> tuple[bool, float]:  # fmt: skip
    """The exact row-plus-box QP ("hard first"); returns (relaxed, slack) in row units."""
    _, relaxed, slack, code = row_box_exact(ur, a_s, beta_s, lo, hi, box[BOX_K], cf[C_RHO],
                                            True, u, qpw)  # fmt: skip
    if code != 0:
        raise ValueError("shield: non-finite QP data (NaN or inf in the state, tube or action)")
    return relaxed, slack


@njit(cache=True, nogil=True, inline="always")
def search(predict, x: F1, p: F1, t: float, ur: F1, a_s: F1, beta0: float, scale: float,
           relaxed: bool, slack: float, lo: F1, hi: F1, bk: tuple, tube: tuple, per: F2,
           cf: F1, ci: I1, box: F2, levels: F2, nlev: I1, ws: tuple, u: F1, uws: tuple,
           qpw: F2, only_first: bool) -> tuple[int, float, float, int, bool, float]:  # fmt: skip
    """Search the candidates for one that verifies: the QP solution ``u``, the QP with the
    row tightened by nu (``max_tightening`` rounds), then blends towards the backup input
    (:func:`backup_input` of ``bk`` = (y, y_dot, f, g, tube at t, tube at t + dt)). Leaves
    the executed input in ``u``; returns (status, slack, nu, rounds, verified, margin).
    When none verifies: the candidate with the largest finite certified bound, or the backup
    input itself if every bound is -inf (never an uncertified input). ``only_first``: verify
    ``u`` alone (:data:`MODE_VERIFY`). ``uws``: work inputs (best, last QP candidate,
    backup). One loop verifies every candidate: each call site of the verification would be
    another copy of it in every plant's compiled entry."""
    rd, dt = ci[I_RD], cf[C_DT]
    u_best, u_last, u_bk = uws
    status = RELAXED if relaxed else OPTIMAL
    best_m, best_st, best_sl, best_nu = -np.inf, BACKUP, 0.0, 0.0
    nu, rounds = 0.0, 0
    blend = 0  # 0: the QP's candidates; q = 1..4: (1 - q / 4) u_last + (q / 4) u_bk
    while True:
        margin = verify_candidate(predict, x, p, u, t, tube, levels, nlev, per, cf, ci, ws, bk)
        if only_first:
            return status, slack, nu, rounds, margin >= 0.0, margin
        st, sl = (status, slack) if blend == 0 else (BACKUP, 0.0)
        # the first QP candidate is kept even at -inf: the blends start from it
        if margin > best_m or (blend == 0 and rounds == 0):
            best_m, best_st, best_sl, best_nu = margin, st, sl, nu
            u_best[:] = u
        if margin >= 0.0:
            return st, sl, nu, rounds, True, margin
        if (blend == 0 and rounds < ci[I_MAXT] and status != RELAXED
                and np.isfinite(margin)):  # fmt: skip
            rounds += 1
            nu += max(2.0 * (-margin) / dt, 1e-3 * (1.0 + abs(beta0)))
            relaxed, slack = solve_qp(ur, a_s, (beta0 + nu) / scale, lo, hi, box, cf, u, qpw)
            status = RELAXED if relaxed else OPTIMAL
            continue
        if blend == 4:
            break
        if blend == 0:
            u_last[:] = u_best
            backup_candidate(bk, t, tube[3], per, cf, rd, box, lo, hi, u_bk)
        blend += 1
        theta = 0.25 * blend
        for j in range(u.size):
            u[j] = (1.0 - theta) * u_last[j] + theta * u_bk[j] if blend < 4 else u_bk[j]
    if best_m > -np.inf:
        u[:] = u_best
        return best_st, best_sl, best_nu, rounds, False, best_m
    return BACKUP, 0.0, nu, rounds, False, margin  # u is u_bk (theta = 1)


@njit(cache=True, nogil=True, _nrt=False)
def step_box(gam0: F2, gam_end: F2, y: F1, ydot: F1, f: F1, g: F2, rowf: F1, u_prev: F1,
             cf: F1, rd: int, box: F2, kappa: F1, lo: F1, hi: F1) -> None:  # fmt: skip
    """The input box of this step into lo, hi: physical bounds, the error-rate box and the
    ramp box (rd 2) and the rate limit around the previous input (when one is held)."""
    for j in range(lo.size):  # (element loops: this step runs without the NRT)
        lo[j], hi[j] = box[BOX_LO, j], box[BOX_HI, j]
    if rd == 2:
        error_rate_box(gam0, gam_end, y, ydot, f, g, cf, box, lo, hi)
        if np.isfinite(cf[C_RAMP]):
            ramp_box(gam_end, y, ydot, kappa, cf, box, lo, hi)
    if rowf[R_HASPREV] != 0.0:
        rate_limit_box(box, u_prev, lo, hi)


@njit(cache=True, nogil=True, inline="always")
def filter_one(dynamics, output, predict, x: F1, p: F1, rowf: F1, ur: F1, u_prev: F1,
               tube: tuple, cf: F1, ci: I1, box: F2, levels: F2, nlev: I1, ws: tuple,
               uo: F2, outf: F1, outi: I1) -> None:  # fmt: skip
    """The shield's decision for one row (module docstring): the executed input and the
    step's input box into ``uo`` (3, m) = (u, lo, hi), b, slack, margin, nu, rounds, beta
    into ``outf`` and status, verified into ``outi``. The inspection modes (module
    constants): the row a into u (:data:`MODE_ROW`), the backup input (:data:`MODE_BACKUP`),
    or the certified margin of holding ``ur`` (:data:`MODE_VERIFY`, through the search's one
    verification site)."""
    (y, ydot, f, g, a, a_s, u_best, u_last, u_bk, qpw, roww, kappa, vws) = ws
    vws[6][-2] = vws[6][-1]  # the stamp at this row's start: no sample of it yet (reuse_samples)
    u, lo, hi = uo[0], uo[1], uo[2]
    rd, t, dt, t_c, mode = ci[I_RD], rowf[R_T], cf[C_DT], tube[3], ci[I_MODE]
    gam0, gam_end, per = tube[T_GAM0], tube[T_GAMEND], tube[T_PER]
    output(x, p, y, ydot)
    dynamics(x, p, f, g)
    beta0, b = cbf_row(gam0, y, ydot, f, g, cf, rd, rowf[R_K1], roww, a)
    braking_kappa_row(tube, box, cf, rd, kappa)
    step_box(gam0, gam_end, y, ydot, f, g, rowf, u_prev, cf, rd, box, kappa, lo, hi)
    outf[O_B], outf[O_BETA] = b, beta0
    bk = (y, ydot, f, g, gam0, gam_end, kappa)
    if mode == MODE_ROW:
        u[:] = a
        return
    if mode == MODE_BACKUP:
        backup_candidate(bk, t, t_c, per, cf, rd, box, lo, hi, u)
        return
    only = mode == MODE_VERIFY
    scale = 1e-12
    for j in range(a.size):
        scale = max(scale, abs(a[j]))
    for j in range(a.size):
        a_s[j] = a[j] / scale
    relaxed, slack = False, 0.0
    if only:
        u[:] = ur
    else:
        relaxed, slack = solve_qp(ur, a_s, beta0 / scale, lo, hi, box, cf, u, qpw)
    status, nu, rounds, verified, margin = RELAXED if relaxed else OPTIMAL, 0.0, 0, True, np.inf
    if ci[I_VERIFY] != 0 or only:
        skip = False
        if not only:
            predict(x, p, u, dt, levels[0, :1], vws[0], vws[3], vws[4])
            skip = cannot_fail(b, vws[3], gam0[1], per, cf, rd) and skip_end_ok(
                u, t, t_c, per, cf, rd, bk)  # fmt: skip
        if not skip:
            status, slack, nu, rounds, verified, margin = search(
                predict, x, p, t, ur, a_s, beta0, scale, relaxed, slack, lo, hi, bk, tube,
                per, cf, ci, box, levels, nlev, vws, u, (u_best, u_last, u_bk), qpw, only,
            )
    if only:
        outf[O_MARGIN] = margin
        return
    for j in range(u.size):  # rounding only
        u[j] = min(max(u[j], lo[j]), hi[j])
    outf[O_B], outf[O_SLACK], outf[O_MARGIN] = b, slack * scale, margin
    outf[O_NU], outf[O_ROUNDS] = nu, rounds
    outi[OI_STATUS], outi[OI_VERIFIED] = status, 1 if verified else 0


@njit(cache=True, nogil=True, inline="always")
def filter_rows(dynamics, output, predict, rows: I1, X: F2, P: F2, rowf: F2, UR: F2, UP: F2,
                slot: I1, tubes: tuple, wf: F1, wi: I1, U: F3, outf: F2,
                outi: I1) -> None:  # fmt: skip
    """:func:`filter_one` for the rows ``rows`` (indices into X, P, rowf, UR, UP, slot and
    the outputs U (N, 3, m): executed input and step box, outf (N, N_OUTF), outi (N, N_OUTI)).

    ``tubes`` = (starts (S, K), taylor (S, K, 4, 2n), n_spans (S,), t_c (S,), rate, accel,
    r_low (S, K, n), accel_sup (S, n)): row i uses tube ``slot[i]`` (span tables of
    :class:`sttcbf_gym.viability.SpanTables`, padded to the largest K, and its
    ``accel_sup``). ``wf``, ``wi``: the
    float and integer workspaces of :func:`workspaces` (the parameters cf, box, levels and
    ci, nlev at their heads), allocated once by the caller: a call allocates nothing."""
    n, m = tubes[6].shape[2], UR.shape[1]
    if rows.size > slot.size:  # (the group tables hold at most min(N, ROW_BLOCK) groups)
        raise ValueError("shield core: more rows than the workspace's N")
    # carved from the borrowed workspaces, the views have no owner to count references of
    par, own_v, own_w, own_g, own_i, _ = workspaces(borrowed(wf), borrowed(wi), n, m,
                                                    slot.size, wi[W_NLEV], wi[W_PMAX],
                                                    wi[W_T0], unliteral(False))  # fmt: skip
    have, grp, table, first = own_i
    # as the fresh arrays of a call were: no verification stamp yet, y_dot = 0 unless the
    # plant's output fills it (relative degree 2), gamma_ddot at t + dt zero
    have[:] = 0
    own_w[1][:] = 0.0
    own_g[1][: min(rows.size, ROW_BLOCK), 2] = 0.0
    # the arguments are held by the caller for the whole call: the loop uses borrowed views
    vws = (borrowed(own_v[0]), borrowed(own_v[1]), borrowed(own_v[2]), borrowed(own_v[3]),
           borrowed(own_v[4]), borrowed(own_v[5]), borrowed(have))  # fmt: skip
    ws = (borrowed(own_w[0]), borrowed(own_w[1]), borrowed(own_w[2]), borrowed(own_w[3]),
          borrowed(own_w[4]), borrowed(own_w[5]), borrowed(own_w[6]), borrowed(own_w[7]),
          borrowed(own_w[8]), borrowed(own_w[9]), borrowed(own_w[10]), borrowed(own_w[11]),
          vws)  # fmt: skip
    tb = (borrowed(tubes[0]), borrowed(tubes[1]), borrowed(tubes[2]), borrowed(tubes[3]),
          borrowed(tubes[4]), borrowed(tubes[5]), borrowed(tubes[6]),
          borrowed(tubes[7]))  # fmt: skip
    Xb, Pb, rowfb, URb, UPb = borrowed(X), borrowed(P), borrowed(rowf), borrowed(UR), borrowed(UP)
    Ub, outfb, outib = borrowed(U), borrowed(outf), borrowed(outi)
    cfb, boxb, levb, cib, nlevb = (borrowed(par[0]), borrowed(par[1]), borrowed(par[2]),
                                   borrowed(par[3]), borrowed(par[4]))  # fmt: skip
    tab = cib[I_TABLEV]
    gb = (borrowed(own_g[0]), borrowed(own_g[1]), borrowed(own_g[2]), borrowed(own_g[3]))
    # blocks of rows: a block's group tables stay in the cache while its rows use them (at
    # N = 4096 the tables of all rows did not fit: the batched robot shield's filter took 1.95
    # us per env with them, 1.74 in blocks; the degree-2 point mass's 1.32 and 1.06)
    for b0 in range(0, rows.size, ROW_BLOCK):
        block = rows[b0 : b0 + ROW_BLOCK]
        tube_groups(block, slot, rowf, tubes, cfb[C_DT], levb[tab, : nlevb[tab]], grp, table,
                    first, own_g)  # fmt: skip
        for i in block:
            s, q = slot[i], grp[i]
            tube = (tb[0][s], tb[1][s], tb[2][s], tb[3][s], tb[4][s], tb[5][s], tb[6][s],
                    tb[7][s], gb[0][q], gb[1][q], gb[2][q], gb[3][q])  # fmt: skip
            filter_one(dynamics, output, predict, Xb[i], Pb[i], rowfb[i], URb[i], UPb[i], tube,
                       cfb, cib, boxb, levb, nlevb, ws, Ub[i], outfb[i], outib[i])  # fmt: skip


@njit(cache=True, nogil=True)
def group_rows(rows: I1, slot: I1, rowf: F2, grp: I1, table: I1, first: I1) -> int:
    """Group the rows by (slot, t): ``grp[i]`` is row i's group, ``first[q]`` a row of group
    q; returns the number of groups. ``table``: work array of :func:`table_size` (rows.size)
    entries for the open addressing on hash((slot, t)); one row is one group (no hash)."""
    if rows.size == 1:
        grp[rows[0]], first[0] = 0, rows[0]
        return 1
    size = table_size(rows.size)
    table[:size] = -1
    G = 0
    for i in rows:
        s, t = slot[i], rowf[i, R_T]
        h = hash((s, t)) & (size - 1)
        while table[h] >= 0:
            j = first[table[h]]
            if slot[j] == s and rowf[j, R_T] == t:
                break
            h = (h + 1) & (size - 1)
        if table[h] < 0:
            table[h], first[G] = G, i
            G += 1
        grp[i] = table[h]
    return G


@njit(cache=True, nogil=True)
def tube_groups(rows: I1, slot: I1, rowf: F2, tubes: tuple, dt: float, taus0: F1, grp: I1,
                table: I1, first: I1, tabs: tuple) -> int:  # fmt: skip
    """Group the rows by (slot, t) (:func:`group_rows`) and evaluate each group's tube once (a
    vector env's rows share a few tubes and times): fills the tables ``tabs`` of the
    ``tube`` tuple (``T_GAM0`` ... ``T_SAMPLES``, one entry per group; work arrays of
    :func:`workspaces`) and returns the number of groups. The values are those of
    :func:`tube_eval` and :func:`period_bounds` at the group's (slot, t), computed by them:
    the same bits as per row."""
    G = group_rows(rows, slot, rowf, grp, table, first)
    gam0, gam_end, per, samples = tabs
    for q in range(G):
        s, t = slot[first[q]], rowf[first[q], R_T]
        starts, taylor, n_spans, t_c = tubes[0][s], tubes[1][s], tubes[2][s], tubes[3][s]
        tube_eval(starts, taylor, n_spans, t_c, t, 2, gam0[q])
        tube_eval(starts, taylor, n_spans, t_c, t + dt, 1, gam_end[q])
        period_bounds(starts, n_spans, t_c, tubes[4][s], tubes[5][s], tubes[6][s], t, dt,
                      per[q])  # fmt: skip
        for k in range(taus0.size):
            tube_eval(starts, taylor, n_spans, t_c, t + taus0[k], 0, samples[q, k : k + 1])
    return G


# --------------------------------------------------------------------------------------------
# workspaces: allocated once by the caller (sttcbf_gym.row_filter.RowFilter), carved per call
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def table_size(k: int) -> int:
    """Entries of :func:`group_rows`' hash table for k rows (a power of two >= 2 k)."""
    size = 2
    while size < 2 * k:
        size *= 2
    return size


@njit(cache=True, nogil=True, inline="always")
def take1(w, o: int, k: int, measure: bool):  # type: ignore[no-untyped-def]
    """The view of k entries of the workspace w from offset o, and the next offset; measuring
    (``measure``), a fresh array instead (w may be empty)."""
    end = o + k
    if measure:
        return np.zeros(k, dtype=w.dtype), end
    if end > w.size:
        raise ValueError("shield core: workspace too short for these rows (allocate it with "
                         "workspace_lengths)")  # fmt: skip
    return w[o:end], end


@njit(cache=True, nogil=True, inline="always")
def take(w, o: int, shape: tuple, measure: bool):  # type: ignore[no-untyped-def]
    """:func:`take1` viewed with ``shape`` (1-D pieces use take1: no reshape call)."""
    size = 1
    for d in shape:
        size *= d
    v, end = take1(w, o, size, measure)
    return v.reshape(shape), end


@njit(cache=True, nogil=True)
def workspaces(wf: F1, wi: I1, n: int, m: int, N: int, nlevels: int, pmax: int, t0: int,
               measure: bool) -> tuple:  # fmt: skip
    """The layout of :func:`filter_rows`' workspaces for n outputs, m inputs, N rows and
    ``nlevels`` verification levels of at most ``pmax`` sub-samples (the first: ``t0``):
    (parameters (cf, box, levels, ci, nlev), verification scratch, row scratch, group tables
    (for the groups of one block of at most ``ROW_BLOCK`` rows), integer scratch (have, grp,
    table, first), (length of wf, length of wi)). ``wi`` starts
    with the header ``W_NLEV``, ``W_PMAX``, ``W_T0``."""
    cf, o = take1(wf, 0, N_CF, measure)
    box, o = take(wf, o, (4, m), measure)
    levels, o = take(wf, o, (nlevels, pmax), measure)
    Y, o = take(wf, o, (pmax, n), measure)
    G2, o = take(wf, o, (pmax, 2 * n), measure)
    w2, o = take1(wf, o, pmax, measure)
    V, o = take1(wf, o, n, measure)
    A, o = take1(wf, o, n, measure)
    scratch, o = take(wf, o, (5 + 2 * n, max(pmax, n)), measure)
    y, o = take1(wf, o, n, measure)
    ydot, o = take1(wf, o, n, measure)
    f, o = take1(wf, o, n, measure)
    g, o = take(wf, o, (n, m), measure)
    a, o = take1(wf, o, m, measure)
    a_s, o = take1(wf, o, m, measure)
    u_best, o = take1(wf, o, m, measure)
    u_last, o = take1(wf, o, m, measure)
    u_bk, o = take1(wf, o, m, measure)
    qpw, o = take(wf, o, (3, 2 * m), measure)
    roww, o = take(wf, o, (10 + n, n), measure)
    kappa, o = take1(wf, o, n, measure)
    G = min(N, ROW_BLOCK)  # groups of one block of rows (filter_rows)
    gam0, o = take(wf, o, (G, 3, 2 * n), measure)
    gam_end, o = take(wf, o, (G, 3, 2 * n), measure)
    per, o = take(wf, o, (G, 3, n), measure)
    samples, o = take(wf, o, (G, t0, 2 * n), measure)
    _, oi = take1(wi, 0, N_WHEAD, measure)
    ci, oi = take1(wi, oi, N_CI, measure)
    nlev, oi = take1(wi, oi, nlevels, measure)
    have, oi = take1(wi, oi, pmax + 2, measure)  # (stamps, the row's first stamp, counter)
    grp, oi = take1(wi, oi, N, measure)
    table, oi = take1(wi, oi, table_size(G), measure)
    first, oi = take1(wi, oi, G, measure)
    return ((cf, box, levels, ci, nlev), (Y, G2, w2, V, A, scratch),
            (y, ydot, f, g, a, a_s, u_best, u_last, u_bk, qpw, roww, kappa),
            (gam0, gam_end, per, samples),
            (have, grp, table, first), (o, oi))  # fmt: skip


def workspace_lengths(n: int, m: int, N: int, nlevels: int, pmax: int,
                      t0: int) -> tuple[int, int]:  # fmt: skip
    """Lengths of the float and integer workspaces of :func:`filter_rows` (:func:`workspaces`)."""
    return workspaces(np.zeros(0), np.zeros(0, dtype=np.int64), n, m, N, nlevels, pmax, t0,
                      True)[-1]  # fmt: skip
