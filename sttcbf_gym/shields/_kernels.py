"""Fused numba kernels of the batched STT-CBF shield (:mod:`sttcbf_gym.shields.batched`).

:func:`filter_rows` is one compiled loop over the filtered sub-envs that makes, per sub-env,
exactly the decisions of :meth:`sttcbf_gym.shields.STTCBFShield.filter` for the omni robot
(relative degree 1, y_dot = R(theta) (v1, v2) + w, diagonal K, the exact "fast" QP), in the
single shield's order of operations:

1. the CBF row (paper eq. (8) with the robust disturbance term; ``STTCBFShield._row_rd1``)
   from the tube values tabulated at the control instant t_k;
2. the exact one-row-plus-box QP (:func:`qp_row_box`, the breakpoint method of
   :func:`sttcbf_gym.qp.solve_row_box`, "hard first");
3. the cheap "cannot fail" test (``_may_violate``) and, where it does not settle the step,
   the sampled-data verification of the held input over the whole period (the bound of the
   single shield, docs/theory.md §7: Lipschitz and curvature bounds of
   b in the normalized error, convex-hull bounds of the tube on the period, the disturbance
   shift), refined x4, x16, x64 where it fails, the tightening rounds and the backup blends.

Why a compiled loop: the per-sub-env work is a few hundred flops with data-dependent
branches (refinement levels, tightening rounds) that only 1-8 % of the sub-envs take; as
numpy array passes every such branch costs a compress/scatter of all its operands, which is
what dominated the numpy version. Scalar code per sub-env also follows the single shield
expression by expression, in scalars (the rounding differences that remain are listed in
the module docstring of :mod:`sttcbf_gym.shields.batched`).

The tube at the verification sub-samples t_k + tau_j is evaluated here from the tube's span
Taylor polynomials (the formula of :meth:`sttcbf_gym.tube.Tube.values`), once per sub-env,
level and filter call (the tightening rounds and blends of one step only change the input);
level 0 is tabulated per (tube, t_k) by :func:`level0_table` with the same code.

Three shortcuts, none of which changes a single bit of any output (the tests compare the
kernel with them against the kernel without them, and against N single shields):

* **Nested sub-samples.** Level k + 1's sub-samples contain level k's (linspace: tau_i =
  i * (dt / J) and J -> 4 J divides the step by 4 exactly, so taus[k + 1, 4 i] ==
  taus[k, i] bit for bit; the shield checks this and disables the reuse otherwise): a
  sample (|e1|, |e2|, b of the nominal output) that a coarser level computed for the same
  candidate is copied instead of recomputed (same tau, tube values, formula: same bits).
* **Early exit of a level that cannot matter.** A level's bound is lv = min(end term,
  min_j lower_j) and the candidate's margin is max over the levels so far; min and max are
  exact in any order. As soon as the running minimum is <= the margin of the coarser
  levels, max(margin, lv) = margin is certain and the level can neither pass nor change the
  margin, so its remaining sub-intervals are skipped. The sub-intervals are visited from
  where the coarser level was lowest (in blocks of 16 from level 2 on), which finds such a
  minimum early. Levels that pass or raise the margin are always evaluated completely, so
  every reported margin (and the tightening nu computed from it) is the exact value.
* **Level-0 table.** The tube part of level 0 (c, r at t_k + tau_j, r_min, the e-speed
  denominators, the disturbance shift, the "too thin" flag) depends only on the tube and
  t_k: it is computed once per tube and control instant by :func:`_tube_level`, the same
  inlined code the kernel runs for the finer levels, and used where the sub-env's time
  equals the pool's t_k exactly (always, in the vector env).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from sttcbf_gym import compile_notice

compile_notice.install()  # one line on stderr when these kernels compile (not on a cache hit)

F1 = NDArray[np.float64]  # (annotations only: numba types the arguments at the call)
F2 = NDArray[np.float64]
F4 = NDArray[np.float64]
I1 = NDArray[np.int64]
I8 = NDArray[np.int8]
B1 = NDArray[np.bool_]

OPTIMAL, RELAXED, BACKUP = 0, 1, 2

#: indices of the float parameters of :func:`filter_rows`
(P_A1, P_A2, P_ALPHA, P_WBAR, P_L, P_H, P_DT, P_BMARGIN, P_RHO, P_TC, P_KBACK, P_SBOUND,
 P_VAUTH) = range(13)  # fmt: skip
#: indices of the integer parameters
I_MAXT, I_VERIFY, I_SERIES, I_REUSE, I_EXIT = range(5)


@njit(cache=True, nogil=True, inline="always")
def _breaks(aj: float, dj: float, x: float, lo: float, hi: float) -> tuple[float, float, float]:
    """Breakpoints lam > 0 of one input component of u(lam) = clip(u_ref + lam a / k) and its
    contribution to the slope of g on (0, first breakpoint), as in the single fast path:
    (first breakpoint, second breakpoint, a_j d_j if the component is free at 0+ else 0);
    inf marks an absent breakpoint."""
    if dj == 0.0:  # (a_j = 0, or a_j / k_j below the smallest double: u_j does not move)
        return math.inf, math.inf, 0.0
    t_lo = (lo - x) / dj
    t_hi = (hi - x) / dj
    if aj > 0.0:
        t_in, t_out = t_lo, t_hi
    else:
        t_in, t_out = t_hi, t_lo
    if t_out > 0.0:
        if t_in > 0.0:
            if t_in < math.inf:  # (an overflowed t_in: u_j never leaves its bound)
                return t_in, t_out, 0.0
        else:
            return t_out, math.inf, aj * dj
    return math.inf, math.inf, 0.0


@njit(cache=True, nogil=True, inline="always")
def _clip(x: float, lo: float, hi: float) -> float:
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(cache=True, nogil=True)
def qp_row2(
    ur0: float, ur1: float, a0: float, a1: float, beta: float, lo0: float, lo1: float,
    hi0: float, hi1: float, k0: float, k1: float, rho: float,
) -> tuple[float, float, float, bool, float]:  # fmt: skip
    """Exact row-plus-box QP (eq. (8)) with a row on two of the inputs, "hard first".

    ``min 1/2 sum_j k_j (u_j - u_ref_j)^2 + 1/2 rho s^2`` s.t. ``a^T u + s >= beta``,
    ``s >= 0``, ``lo <= u <= hi``; the other inputs (the omni robot's omega, a_2 = 0) stay at
    clip(u_ref). :func:`sttcbf_gym.qp.solve_row_box` in scalars: u(lam) = clip(u_ref + lam
    a / k, lo, hi), g(lam) = a^T u(lam) + lam / rho nondecreasing, g evaluated at every
    breakpoint, the root between the largest breakpoint with g < beta and the smallest with
    g >= beta (the neighbours at which the single solver's sorted walk stops) by the same
    linear interpolation; same sums in the same order (a zero column adds an exact 0), so
    the results agree to rounding (the tests check 1e-12). Scalars only: a compiled call
    with array arguments costs more than this whole solve (reference counting).

    Returns ``(u0, u1, lam, relaxed, slack)`` (slack 0 unless relaxed).
    """
    x0 = _clip(ur0, lo0, hi0)
    x1 = _clip(ur1, lo1, hi1)
    g0 = a0 * x0 + a1 * x1
    gmax = (a0 * hi0 if a0 > 0.0 else a0 * lo0) + (a1 * hi1 if a1 > 0.0 else a1 * lo1)
    if not (math.isfinite(g0) and math.isfinite(gmax) and math.isfinite(beta)):
        raise ValueError("QP data must be finite (NaN/inf in u_ref, a or beta)")
    if gmax >= beta:
        inv_rho = 0.0
        relaxed = False
    elif rho == math.inf:
        raise ValueError("hard row infeasible over the box: solve the slack QP (finite rho)")
    else:
        inv_rho = 1.0 / rho if rho > 0.0 else math.inf
        relaxed = True
    if g0 >= beta:
        return x0, x1, 0.0, relaxed, 0.0
    if inv_rho == math.inf:  # rho underflowed: the slack is free
        return x0, x1, 0.0, relaxed, beta - g0
    d0 = a0 / k0
    d1 = a1 / k1
    b0, b1, sl0 = _breaks(a0, d0, ur0, lo0, hi0)
    b2, b3, sl1 = _breaks(a1, d1, ur1, lo1, hi1)
    slope0 = inv_rho + sl0 + sl1
    t_first = min(b0, b2)
    lam = (beta - g0) / slope0 if slope0 > 0.0 else math.inf
    if lam > t_first:
        t_prev = 0.0
        g_prev = g0
        t_next = math.inf
        g_next = math.inf
        for t in (b0, b1, b2, b3):
            if t == math.inf:  # absent
                continue
            g = t * inv_rho + a0 * _clip(ur0 + t * d0, lo0, hi0)
            g += a1 * _clip(ur1 + t * d1, lo1, hi1)
            if g >= beta:
                if t < t_next:
                    t_next = t
                    g_next = g
            elif t > t_prev:
                t_prev = t
                g_prev = g
        if t_next < math.inf:
            lam = t_prev + (beta - g_prev) * ((t_next - t_prev) / (g_next - g_prev))
        elif inv_rho == 0.0:
            # hard feasible, root at the last breakpoint up to rounding: the box corner
            # maximising a^T u, exactly
            c0 = hi0 if a0 > 0.0 else (lo0 if a0 < 0.0 else x0)
            c1 = hi1 if a1 > 0.0 else (lo1 if a1 < 0.0 else x1)
            return c0, c1, t_prev, relaxed, 0.0
        else:
            lam = t_prev + (beta - g_prev) / inv_rho  # only s moves past the last breakpoint
    u0 = _clip(ur0 + lam * d0 if d0 != 0.0 else ur0, lo0, hi0)
    u1 = _clip(ur1 + lam * d1 if d1 != 0.0 else ur1, lo1, hi1)
    return u0, u1, lam, relaxed, lam * inv_rho


@njit(cache=True, nogil=True)
def qp_row2_batch(
    u_ref: F2, a: F2, beta: F1, lo: F1, hi: F1, k: F1, rho: float, u: F2, slack: F1, lam: F1,
    relaxed: B1,
) -> None:  # fmt: skip
    """:func:`qp_row2` for M problems (u_ref, a: (M, 2); writes u (M, 2), slack, lam, relaxed)."""
    for i in range(beta.size):
        u[i, 0], u[i, 1], lam[i], relaxed[i], slack[i] = qp_row2(
            u_ref[i, 0], u_ref[i, 1], a[i, 0], a[i, 1], beta[i], lo[0], lo[1], hi[0], hi[1],
            k[0], k[1], rho,
        )  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _taylor(tay: F4, slot: int, span: int, col: int, uu: float) -> float:
    """Tube column ``col`` (lo1, lo2, hi1, hi2) at offset uu into span ``span`` of tube
    ``slot``: the formula of :meth:`sttcbf_gym.tube.Tube.values`."""
    a0, a1 = tay[slot, span, 0, col], tay[slot, span, 1, col]
    a2, a3 = tay[slot, span, 2, col], tay[slot, span, 3, col]
    return a0 + uu * (a1 + uu * (a2 + uu * a3))


@njit(cache=True, nogil=True, inline="always")
def _tanh(x: float) -> float:
    """tanh(x) = 1 - 2 / (exp(2 x) + 1): one exp (libm's tanh costs ~3x more here).

    Absolute error a few 1e-16 (relative accuracy is lost only where |tanh x| is itself
    below ~1e-8; tanh enters b, b_x and the bounds only through e tanh(a2 e) and
    tanh + a2 e sech^2, i.e. absolutely); exp overflow gives exactly +-1.
    """
    return 1.0 - 2.0 / (math.exp(2.0 * x) + 1.0)


@njit(cache=True, nogil=True, inline="always")
def _b_of_error(e1: float, e2: float, a1: float, a2: float) -> float:
    """b(e) of eq. (7) for n = 2 (:func:`sttcbf_gym.barrier.barrier_of_error`).

    The softmax term of the larger z is exp(0) = 1 exactly, and z_other - z_max is exactly
    -|z1 - z2|, so one exp gives the single shield's sum bit for bit.
    """
    z1 = a1 * e1 * _tanh(a2 * e1)
    z2 = a1 * e2 * _tanh(a2 * e2)
    if z1 > z2:
        return 1.0 - (z1 + math.log(1.0 + math.exp(z2 - z1))) / a1
    return 1.0 - (z2 + math.log(math.exp(z1 - z2) + 1.0)) / a1


@njit(cache=True, nogil=True, inline="always")
def _tube_level(
    tay: F4, tay_starts: F2, slot: int, K: int, t: float, taus: F2, lev: int, P: int,
    t_c: float, dt: float, R1: float, R2: float, rlo1: float, rlo2: float, wbar: float,
    L: float, tub: F4, der: F4,
) -> bool:  # fmt: skip
    """Tube part of verification level ``lev`` at t: c, r at the sub-samples t + taus
    (:meth:`sttcbf_gym.tube.Tube.values`) into tub[lev], the per-sub-interval r_min, the
    e-speed denominators and the disturbance shift into der[lev]; False if too thin."""
    sidx = 0
    for j in range(P):
        tc = _clip(t + taus[lev, j], 0.0, t_c)
        # span: searchsorted(starts, tc, "right") - 1, clipped to [0, K-1] (a walk from the
        # previous sub-sample's span: the sub-samples increase, so O(1) per sub-sample)
        while sidx > 0 and tay_starts[slot, sidx] > tc:
            sidx -= 1
        while sidx < K - 1 and tay_starts[slot, sidx + 1] <= tc:
            sidx += 1
        uu = tc - tay_starts[slot, sidx]
        g_l1 = _taylor(tay, slot, sidx, 0, uu)
        g_l2 = _taylor(tay, slot, sidx, 1, uu)
        g_u1 = _taylor(tay, slot, sidx, 2, uu)
        g_u2 = _taylor(tay, slot, sidx, 3, uu)
        tub[lev, 0, j] = 0.5 * (g_u1 + g_l1)
        tub[lev, 1, j] = 0.5 * (g_u2 + g_l2)
        tub[lev, 2, j] = 0.5 * (g_u1 - g_l1)
        tub[lev, 3, j] = 0.5 * (g_u2 - g_l2)
    hd = 0.5 * (dt / (P - 1))
    ok = True
    for j in range(P - 1):
        ra = max(min(tub[lev, 2, j], tub[lev, 2, j + 1]) - hd * R1, rlo1)
        rb = max(min(tub[lev, 3, j], tub[lev, 3, j + 1]) - hd * R2, rlo2)
        der[lev, 0, j] = ra
        der[lev, 1, j] = rb
        der[lev, 2, j] = ra - hd * R1
        der[lev, 3, j] = rb - hd * R2
        if der[lev, 2, j] <= 0.0 or der[lev, 3, j] <= 0.0:
            ok = False  # too thin: _verify returns -inf
        shift = wbar * taus[lev, j + 1]
        dist = max(shift / ra, shift / rb)
        der[lev, 4, j] = L * dist
    return ok


@njit(cache=True, nogil=True)
def level0_table(
    tay: F4, tay_starts: F2, K: int, times: F1, sp: F2, taus: F2, P: int, t_c: float,
    dt: float, wbar: float, L: float,
) -> F2:  # fmt: skip
    """Level 0 of the verification's tube part at every control instant of one tube (tay,
    tay_starts with a leading axis of 1; sp: the shield's span table (K1, 6)): rows
    (c1, c2, r1, r2 at the P sub-samples; r_min1, r_min2, denom1, denom2, shift at the P - 1
    sub-intervals; ok), by the kernel's own code (:func:`_tube_level`), hence the same bits."""
    K1 = times.size
    F = 4 * P + 5 * (P - 1) + 1
    out = np.empty((K1, F))
    tub = np.empty((1, 4, P))
    der = np.empty((1, 5, P))
    for k in range(K1):
        ok = _tube_level(tay, tay_starts, 0, K, times[k], taus, 0, P, t_c, dt, sp[k, 0],
                         sp[k, 1], sp[k, 4], sp[k, 5], wbar, L, tub, der)  # fmt: skip
        for q in range(4):
            for j in range(P):
                out[k, q * P + j] = tub[0, q, j]
        for q in range(5):
            for j in range(P - 1):
                out[k, 4 * P + q * (P - 1) + j] = der[0, q, j]
        out[k, F - 1] = 1.0 if ok else 0.0
    return out


@njit(cache=True, nogil=True)
def filter_rows(
    rows: I1, act: F2, x1s: F1, x2s: F1, cths: F1, sths: F1, ts: F1, ks: I1, slots: I1,
    K1: int, times: F1, row_tab: F2, mv_tab: F2, sp_tab: F2, bk_tab: F2, lv0_tab: F2, tay: F4,
    tay_starts: F2,
    tay_K: I1, fp: F1, ip: I1, lo: F1, hi: F1, kd: F1, scale: F1, mid: F1, half: F1,
    taus: F2, ntaus: I1, cos_c: F1, sin_c: F1,
    u_pol: F2, u_out: F2, a_out: F2, b_out: F1, slack_out: F1, status_out: I8,
    verified_out: B1, margin_out: F1, nu_out: F1, rounds_out: I1, corr_out: F1,
) -> None:  # fmt: skip
    """The batched shield's decisions for sub-envs ``rows`` (module docstring).

    Inputs: policy actions ``act`` (N, 3); the env's state arrays (N,); the pool's tables
    (rows ``slot * K1 + k``): ``row_tab`` (r1, r2, c1, c2, c1_dot, c2_dot, r1_dot, r2_dot,
    1/r1, 1/r2), ``mv_tab`` (R1, R2, rlo1, rlo2 of ``_may_violate``), ``sp_tab`` (R1, R2, Q1,
    Q2, rlo1, rlo2: span bounds on [t, t + dt]), ``bk_tab`` (c, r, c_dot, r_dot at t_k and
    c, r at t_k + dt),
    ``lv0_tab`` (:func:`level0_table`, used where t is the pool's ``times[k]`` exactly);
    the span Taylor tables ``tay`` (slots, spans, 4, 4), ``tay_starts``, ``tay_K``; float and
    int parameters ``fp``, ``ip`` (indices P_*, I_*); the box, K's diagonal, action scale,
    the sub-sample offsets per level ``taus`` (levels, P_max) with counts ``ntaus``, the
    series coefficients. Outputs, one entry per row: u_pol, u_out, a_out (M, 3), the rest (M,).

    Everything is inline in this one loop (helpers take scalars only): a compiled call with
    array arguments pays reference counting per array, which cost more than the work here.
    """
    a1, a2, alpha, wbar = fp[P_A1], fp[P_A2], fp[P_ALPHA], fp[P_WBAR]
    L, H, dt, b_margin, rho = fp[P_L], fp[P_H], fp[P_DT], fp[P_BMARGIN], fp[P_RHO]
    t_c, kb, bound = fp[P_TC], fp[P_KBACK], fp[P_SBOUND]
    v_auth = fp[P_VAUTH]  # NaN: the plant declares no velocity authority
    max_t = ip[I_MAXT]
    verify = ip[I_VERIFY] != 0
    use_series = ip[I_SERIES] != 0
    nlev = ntaus.size
    pmax = taus.shape[1]
    ncos = cos_c.size
    nsin = sin_c.size
    lo0, lo1, lo2, hi0, hi1, hi2 = lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
    have = np.zeros(nlev, dtype=np.bool_)
    good = np.zeros(nlev, dtype=np.bool_)
    tub = np.empty((nlev, 4, pmax))  # c1, c2, r1, r2 at the sub-samples
    der = np.empty((nlev, 5, pmax))  # r_min1, r_min2, denom1, denom2, disturbance shift
    eb = np.empty((nlev, 3, pmax))  # |e1|, |e2|, b at the sub-samples, per level
    full = np.full(nlev, -1, dtype=np.int64)  # candidate whose samples eb[lev] all hold
    jat = np.zeros(nlev, dtype=np.int64)  # sub-interval where each level was lowest
    cid = 0  # candidate counter
    reuse = ip[I_REUSE] != 0  # copy the coarser levels' samples (nested sub-samples)
    early = ip[I_EXIT] != 0  # stop a level that can neither pass nor raise the margin
    for i in range(rows.size):
        r = rows[i]
        col = slots[r] * K1 + ks[r]
        x1, x2, c, s = x1s[r], x2s[r], cths[r], sths[r]
        ur0, ur1, ur2 = act[r, 0] * scale[0], act[r, 1] * scale[1], act[r, 2] * scale[2]
        u_pol[i, 0], u_pol[i, 1], u_pol[i, 2] = ur0, ur1, ur2
        # -- the CBF row (STTCBFShield._row_rd1) -----------------------------------------
        ir1, ir2 = row_tab[col, 8], row_tab[col, 9]
        e1 = (x1 - row_tab[col, 2]) * ir1
        e2 = (x2 - row_tab[col, 3]) * ir2
        th1 = _tanh(a2 * e1)
        th2 = _tanh(a2 * e2)
        z1 = a1 * e1 * th1
        z2 = a1 * e2 * th2
        dphi1 = th1 + a2 * e1 * (1.0 - th1 * th1)
        dphi2 = th2 + a2 * e2 * (1.0 - th2 * th2)
        et1 = -(row_tab[col, 4] + e1 * row_tab[col, 6]) * ir1
        et2 = -(row_tab[col, 5] + e2 * row_tab[col, 7]) * ir2
        # softmax weights: exp(z - z_max) is exactly 1 for the larger z (see _b_of_error)
        if z1 > z2:
            zm, ex1 = z1, 1.0
            ex2 = math.exp(z2 - z1)
        else:
            zm, ex2 = z2, 1.0
            ex1 = math.exp(z1 - z2)
        sm = ex1 + ex2
        b = 1.0 - (zm + math.log(sm)) / a1
        w1 = ex1 / sm
        w2 = ex2 / sm
        bx1 = -w1 * dphi1 * ir1
        bx2 = -w2 * dphi2 * ir2
        b_t = -w1 * dphi1 * et1 + -w2 * dphi2 * et2
        beta0 = -alpha * b - b_t + wbar * (abs(bx1) + abs(bx2))
        # a = g^T b_x, g = [[c, -s, 0], [s, c, 0]]: the omega column is 0
        ra0 = bx1 * c + bx2 * s
        ra1 = bx1 * -s + bx2 * c
        sc = max(max(abs(ra0), abs(ra1)), 1e-12)
        as0 = ra0 / sc
        as1 = ra1 / sc
        # -- the QP (omega: a_2 = 0, so u_2 = clip(u_ref_2)) ------------------------------
        u0, u1, _, rel, slack = qp_row2(ur0, ur1, as0, as1, beta0 / sc, lo0, lo1, hi0, hi1,
                                        kd[0], kd[1], rho)  # fmt: skip
        u2 = _clip(ur2, lo2, hi2)
        status = RELAXED if rel else OPTIMAL
        nu = 0.0
        rounds = 0
        verified = True
        margin = math.inf
        need = False
        if verify:
            # -- _may_violate: first-order worst-case drop of b over the period ----------
            V = math.sqrt(u0 * u0 + u1 * u1) + wbar
            da = (V + 2.0 * mv_tab[col, 0]) * dt / mv_tab[col, 2]
            db = (V + 2.0 * mv_tab[col, 1]) * dt / mv_tab[col, 3]
            need = b - L * (da if da > db else db) < b_margin
        if need:
            # -- _verified_input: candidates QP, tightened QPs, backup blends -------------
            R1, R2, Q1, Q2 = sp_tab[col, 0], sp_tab[col, 1], sp_tab[col, 2], sp_tab[col, 3]
            rlo1, rlo2 = sp_tab[col, 4], sp_tab[col, 5]
            slot = slots[r]
            K = tay_K[slot]
            t = ts[r]
            have[:] = False
            e0a = e0b = e0c = 0.0  # |e| and b at tau = 0 (set with the level-0 tube part)
            cu0, cu1, cu2, cst, csl = u0, u1, u2, status, slack  # the candidate
            best_m = math.nan
            bu0, bu1, bu2, best_st, best_sl, best_nu = cu0, cu1, cu2, cst, csl, 0.0
            ul0, ul1, ul2 = u0, u1, u2  # the blends' start (the best QP candidate)
            bk0, bk1, bk2 = u0, u1, u2  # the backup input
            phase = 0  # 0: QP and tightening rounds; 1 + q: backup blend q
            done = False
            while True:
                # ---- _verify_refined(candidate): levels until the bound passes ----------
                cid += 1
                al = c * cu0 - s * cu1
                be = s * cu0 + c * cu1
                hom = 0.5 * cu2
                Vn = math.sqrt(cu0 * cu0 + cu1 * cu1)
                An = abs(cu2) * Vn
                mg = -math.inf
                for lev in range(nlev):
                    P = ntaus[lev]
                    if not have[lev]:
                        # tube part of the level (Tube.values at t + taus), once per sub-env;
                        # level 0 tabulated per (tube, t_k) by the same code (level0_table)
                        if lev == 0 and t == times[ks[r]]:
                            for q in range(4):
                                for j in range(P):
                                    tub[0, q, j] = lv0_tab[col, q * P + j]
                            o5 = 4 * P
                            for q in range(5):
                                for j in range(P - 1):
                                    der[0, q, j] = lv0_tab[col, o5 + q * (P - 1) + j]
                            ok = lv0_tab[col, o5 + 5 * (P - 1)] != 0.0
                        else:
                            ok = _tube_level(tay, tay_starts, slot, K, t, taus, lev, P, t_c, dt,
                                             R1, R2, rlo1, rlo2, wbar, L, tub, der)  # fmt: skip
                        good[lev] = ok
                        have[lev] = True
                        if lev == 0:  # tau = 0: y_nom = x whatever the input, at every level
                            f1 = (x1 - tub[lev, 0, 0]) / tub[lev, 2, 0]
                            f2 = (x2 - tub[lev, 1, 0]) / tub[lev, 3, 0]
                            e0a, e0b, e0c = abs(f1), abs(f2), _b_of_error(f1, f2, a1, a2)
                    lv = -math.inf
                    if good[lev]:
                        # ---- _verify at this level ------------------------------------
                        eb[lev, 0, 0], eb[lev, 1, 0], eb[lev, 2, 0] = e0a, e0b, e0c
                        # coarser level whose samples (every stride-th) can be copied
                        q = -1
                        if reuse:
                            for qq in range(lev - 1, -1, -1):
                                if full[qq] == cid:
                                    q = qq
                                    break
                        shift = 2 * (lev - q) if q >= 0 else 0
                        smask = (1 << shift) - 1
                        dtau = dt / (P - 1)
                        hdt = 0.5 * dtau
                        c8 = dtau * dtau / 8.0
                        nb = (P - 1) // 16 if lev >= 2 else 1  # blocks of sub-intervals
                        bs = (P - 1) // nb
                        b0 = ((4 * jat[lev - 1]) // bs) % nb if lev > 0 else 0
                        jm = b0 * bs
                        low = math.inf
                        broke = False
                        for ib in range(-1, nb):
                            if ib < 0:  # the end of the period first: j = P - 1 only
                                ja, jb = P - 1, P - 1
                            else:
                                blk = b0 + ib
                                if blk >= nb:
                                    blk -= nb
                                ja, jb = blk * bs, blk * bs + bs
                            for j in range(ja, jb + 1):
                                if j == 0 or (ib >= 0 and j == P - 1):
                                    continue  # tau = 0 above; the end already done
                                if q >= 0 and (j & smask) == 0:  # the same bits
                                    jq = j >> shift
                                    eb[lev, 0, j] = eb[q, 0, jq]
                                    eb[lev, 1, j] = eb[q, 1, jq]
                                    eb[lev, 2, j] = eb[q, 2, jq]
                                    continue
                                # shield_predict: int_0^tau e^{i(theta + om s)} ds =
                                # tau sinc(om tau / 2) e^{i(theta + om tau / 2)}, cos/sin of
                                # the small angle by the env's series
                                tau = taus[lev, j]
                                hf = tau * hom
                                if use_series and abs(hf) <= bound:
                                    hh = hf * hf
                                    ch = hh * cos_c[ncos - 1]
                                    for qq in range(ncos - 2, 0, -1):
                                        ch += cos_c[qq]
                                        ch *= hh
                                    ch += 1.0
                                    sn = hh * sin_c[nsin - 1]
                                    for qq in range(nsin - 2, 0, -1):
                                        sn += sin_c[qq]
                                        sn *= hh
                                    sn += 1.0
                                elif hf == 0.0:
                                    ch, sn = 1.0, 1.0
                                else:
                                    ch, sn = math.cos(hf), math.sin(hf) / hf
                                sh = hf * sn
                                mag = tau * sn
                                mc = mag * ch
                                ms = mag * sh
                                f1 = (mc * al - ms * be + x1 - tub[lev, 0, j]) / tub[lev, 2, j]
                                f2 = (mc * be + ms * al + x2 - tub[lev, 1, j]) / tub[lev, 3, j]
                                eb[lev, 0, j] = abs(f1)
                                eb[lev, 1, j] = abs(f2)
                                eb[lev, 2, j] = _b_of_error(f1, f2, a1, a2)
                            if ib < 0:
                                low = eb[lev, 2, P - 1] - der[lev, 4, P - 2] - b_margin
                            else:
                                for j in range(ja, jb):
                                    eh1 = max(eb[lev, 0, j], eb[lev, 0, j + 1])
                                    eh2 = max(eb[lev, 1, j], eb[lev, 1, j + 1])
                                    E1 = (Vn + R1 * (1.0 + eh1)) / der[lev, 2, j]
                                    E2 = (Vn + R2 * (1.0 + eh2)) / der[lev, 3, j]
                                    Em = max(E1, E2)
                                    Ed1 = An + Q1 * (1.0 + eh1 + hdt * E1) + 2.0 * E1 * R1
                                    Ed2 = An + Q2 * (1.0 + eh2 + hdt * E2) + 2.0 * E2 * R2
                                    Ed1 /= der[lev, 0, j]
                                    Ed2 /= der[lev, 1, j]
                                    between = (H * Em * Em + L * max(Ed1, Ed2)) * c8
                                    bmin = min(eb[lev, 2, j], eb[lev, 2, j + 1])
                                    lower = bmin - between - der[lev, 4, j]
                                    if lower < low:
                                        low = lower
                                        jm = j
                            # lv = min(end, min_j lower_j) is exact in any order; once
                            # lv <= mg is certain the level can neither pass nor raise the
                            # margin (max(mg, lv) = mg): the rest is not needed
                            if early and low <= mg:
                                broke = True
                                break
                        jat[lev] = jm
                        if not broke:
                            full[lev] = cid
                        lv = low
                    mg = max(mg, lv)
                    if mg >= 0.0 or (mg == -math.inf and lev > 0):
                        break
                # ---- the candidate search of STTCBFShield._verified_input --------------
                if phase == 0:
                    if math.isnan(best_m) or mg > best_m:
                        best_m = mg
                        bu0, bu1, bu2, best_st, best_sl, best_nu = cu0, cu1, cu2, cst, csl, nu
                    if mg >= 0.0:
                        done = True
                        break
                    stuck = cst == RELAXED or not math.isfinite(mg)
                    if not (rounds >= max_t or stuck):
                        rounds += 1
                        nu += max(2.0 * (-mg) / dt, 1e-3 * (1.0 + abs(beta0)))
                        bt = (beta0 + nu) / sc
                        cu0, cu1, _, rel, csl = qp_row2(
                            ur0, ur1, as0, as1, bt, lo0, lo1, hi0, hi1, kd[0], kd[1], rho
                        )
                        cu2 = u2
                        cst = RELAXED if rel else OPTIMAL
                        continue
                    # _backup_input (sttcbf_gym.viability.backup_velocity): the straight line
                    # to the normalized error (1 - k dt) e of the tube at t + dt, with k
                    # lowered until |v| <= v_auth
                    ul0, ul1, ul2 = bu0, bu1, bu2
                    bc1, bc2 = bk_tab[col, 0], bk_tab[col, 1]
                    br1, br2 = bk_tab[col, 2], bk_tab[col, 3]
                    ce1, ce2 = bk_tab[col, 8], bk_tab[col, 9]
                    re1, re2 = bk_tab[col, 10], bk_tab[col, 11]
                    f1 = (x1 - bc1) / br1
                    f2 = (x2 - bc2) / br2
                    ff1 = (ce1 - bc1 + f1 * (re1 - br1)) / dt
                    ff2 = (ce2 - bc2 + f2 * (re2 - br2)) / dt
                    fb1 = -f1 * re1
                    fb2 = -f2 * re2
                    kk = kb
                    if not math.isnan(v_auth):
                        nfb = math.sqrt(fb1 * fb1 + fb2 * fb2)
                        if nfb > 0.0:
                            nff = math.sqrt(ff1 * ff1 + ff2 * ff2)
                            kk = min(kk, max(0.0, (v_auth - nff) / nfb))
                    tg1 = ff1 + kk * fb1
                    tg2 = ff2 + kk * fb2
                    # minimum-norm solution of g u = target (g g^T = (c^2 + s^2) I)
                    nrm = c * c + s * s
                    bk0 = (c * tg1 + s * tg2) / nrm
                    bk1 = (-s * tg1 + c * tg2) / nrm
                    bk2 = 0.0
                    # scale rather than clip, so the output still moves towards the centre
                    excess = max(max(abs(bk0 - mid[0]) / half[0], abs(bk1 - mid[1]) / half[1]),
                                 abs(bk2 - mid[2]) / half[2])  # fmt: skip
                    if excess > 1.0:
                        bk0 = mid[0] + (bk0 - mid[0]) / excess
                        bk1 = mid[1] + (bk1 - mid[1]) / excess
                        bk2 = mid[2] + (bk2 - mid[2]) / excess
                    bk0, bk1, bk2 = _clip(bk0, lo0, hi0), _clip(bk1, lo1, hi1), _clip(bk2, lo2, hi2)
                else:
                    if mg > best_m:
                        best_m = mg
                        bu0, bu1, bu2, best_st, best_sl, best_nu = cu0, cu1, cu2, BACKUP, 0.0, nu
                    if mg >= 0.0:
                        done = True
                        break
                    if phase == 4:
                        break
                # next blend (1 - theta) u_last + theta u_backup, theta = 0.25, 0.5, 0.75, 1
                theta = 0.25 * (phase + 1)
                cu0 = (1.0 - theta) * ul0 + theta * bk0
                cu1 = (1.0 - theta) * ul1 + theta * bk1
                cu2 = (1.0 - theta) * ul2 + theta * bk2
                cst, csl = BACKUP, 0.0
                phase += 1
            if done:
                u0, u1, u2, status, slack, margin = cu0, cu1, cu2, cst, csl, mg
            elif best_m > -math.inf:  # nothing verified: the best finite bound, flagged
                u0, u1, u2 = bu0, bu1, bu2
                status, slack, margin, nu = best_st, best_sl, best_m, best_nu
                verified = False
            else:  # every bound is -inf: the backup input (the last blend, theta = 1)
                u0, u1, u2 = cu0, cu1, cu2
                status, slack, margin = BACKUP, 0.0, mg
                verified = False
        # -- outputs (u is in the box; the clip only removes rounding) ----------------------
        u0, u1, u2 = _clip(u0, lo0, hi0), _clip(u1, lo1, hi1), _clip(u2, lo2, hi2)
        u_out[i, 0], u_out[i, 1], u_out[i, 2] = u0, u1, u2
        ae0 = _clip(u0 / scale[0], -1.0, 1.0)
        ae1 = _clip(u1 / scale[1], -1.0, 1.0)
        ae2 = _clip(u2 / scale[2], -1.0, 1.0)
        a_out[i, 0], a_out[i, 1], a_out[i, 2] = ae0, ae1, ae2
        d0, d1, d2 = ae0 - act[r, 0], ae1 - act[r, 1], ae2 - act[r, 2]
        corr_out[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        b_out[i] = b
        slack_out[i] = slack * sc
        status_out[i] = status
        verified_out[i] = verified
        margin_out[i] = margin
        nu_out[i] = nu
        rounds_out[i] = rounds


@njit(cache=True, nogil=True)
def scatter_rows(rows: I1, vals: F2, out: F2) -> None:
    """``out[rows] = vals`` for 2-D arrays (numpy's fancy-index scatter costs ~10x more)."""
    for i in range(rows.size):
        r = rows[i]
        for j in range(vals.shape[1]):
            out[r, j] = vals[i, j]


@njit(cache=True, nogil=True)
def scatter_1d(rows: I1, vals: F1, out: F1) -> None:
    """``out[rows] = vals`` for 1-D arrays (any dtype)."""
    for i in range(rows.size):
        out[rows[i]] = vals[i]


@njit(cache=True, nogil=True)
def gather_rows(src: F2, rows: I1) -> F2:
    """``src[rows]`` for 2-D arrays."""
    out = np.empty((rows.size, src.shape[1]), dtype=src.dtype)
    for i in range(rows.size):
        r = rows[i]
        for j in range(src.shape[1]):
            out[i, j] = src[r, j]
    return out
