"""Tests of :mod:`sttcbf_gym.qp`, the shield's one-row-plus-box QP (eq. (8) of the paper).

The exact fast path is checked against proxsuite (configured), DAQP through qpsolvers, its own
KKT conditions, a brute-force active-set enumeration (hypothesis) and, for the relaxed case, the
explicit ``(u, s)`` slack formulation solved by DAQP.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings

import numpy as np
import pytest
import qpsolvers
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sttcbf_gym.qp import (
    DEFAULT_RHO,
    FastRowBoxQP,
    ProxsuiteRowBoxQP,
    QPResult,
    QpsolversRowBoxQP,
    RowBoxSolver,
    hard_feasible,
    make_backend,
    max_row_value,
    row_box_objective,
    row_map,
    solve_row_box,
    solve_row_box_batch,
    u_of_multiplier,
    validate_qp_inputs,
)

RHO = DEFAULT_RHO
KINDS = ("inactive", "active", "saturated", "infeasible")
M_RANGE = (2, 3, 4, 5, 6)


# ------------------------------------------------------------------------------------------
# problem generation


def make_problem(
    rng: np.random.Generator,
    m: int,
    kind: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    u_ref_in_box: bool = True,
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
    """(u_ref, a, beta, lo, hi) of the given kind, relative to g(0) and max_box a^T u."""
    if lo is None or hi is None:
        lo = rng.uniform(-3.0, -0.2, m)
        hi = rng.uniform(0.2, 3.0, m)
    u_ref = rng.uniform(lo, hi)
    if not u_ref_in_box:
        u_ref = u_ref + rng.normal(0.0, 2.0, m)
    a = rng.normal(0.0, 1.0, m) * 10.0 ** rng.uniform(-1.0, 1.0)
    if rng.random() < 0.15:
        a[rng.integers(m)] = 0.0
    g0 = float(a @ np.clip(u_ref, lo, hi))
    gmax = max_row_value(a, lo, hi)
    if kind == "inactive":
        beta = g0 - rng.uniform(0.01, 1.0) * (1.0 + abs(g0))
    else:
        frac = {"active": (0.01, 0.4), "saturated": (0.6, 0.999), "infeasible": (1.01, 2.0)}[kind]
        beta = g0 + rng.uniform(*frac) * (gmax - g0)
    return u_ref, a, float(beta), lo, hi


def objective(u: np.ndarray, s: float, u_ref: np.ndarray, k: np.ndarray, rho: float) -> float:
    return row_box_objective(u, s, u_ref, np.diag(k), rho)


def kkt_violation(res: QPResult, u_ref, a, beta, lo, hi, k, rho) -> float:
    """Largest scaled violation of the KKT conditions of the fast path's answer."""
    u, lam, s = res.u, res.multiplier, res.slack
    scale = 1.0 + float(np.max(np.abs(k * (u - u_ref)))) + lam * float(np.max(np.abs(a)))
    viol = [max(0.0, -lam) / scale]
    # primal feasibility (the box holds exactly)
    assert np.all(u >= lo) and np.all(u <= hi)
    assert s >= 0.0
    row = float(a @ u) + s - beta
    viol.append(max(0.0, -row) / (1.0 + abs(beta)))
    # stationarity in u: r = K (u - u_ref) - lam a is 0 inside, <= 0 at hi, >= 0 at lo
    r = k * (u - u_ref) - lam * a
    for j in range(len(u)):
        if lo[j] < u[j] < hi[j]:
            viol.append(abs(r[j]) / scale)
        elif u[j] == hi[j]:
            viol.append(max(0.0, r[j]) / scale)
        else:
            viol.append(max(0.0, -r[j]) / scale)
    # stationarity in s (relaxed: s = lam / rho) and complementarity lam * row = 0
    if res.status == "relaxed":
        viol.append(abs(rho * s - lam) / (1.0 + lam))
    else:
        assert s == 0.0
    viol.append(abs(lam * row) / (scale * (1.0 + abs(beta))))
    return max(viol)


@pytest.fixture(scope="module")
def cross_check_set() -> list[tuple]:
    """2100 problems (420 per m = 2..6, the four kinds equally), u_ref inside the box."""
    rng = np.random.default_rng(20240611)
    out = []
    for m in M_RANGE:
        k = rng.uniform(0.1, 10.0, m)
        for i in range(420):
            out.append((m, k, KINDS[i % 4], *make_problem(rng, m, KINDS[i % 4])))
    return out


# ------------------------------------------------------------------------------------------
# cross-check of the three back-ends


def test_fast_vs_proxsuite_vs_daqp(cross_check_set: list[tuple]) -> None:
    backends: dict[int, tuple[RowBoxSolver, RowBoxSolver, RowBoxSolver]] = {}
    worst = {"proxsuite": (0.0, 0.0), "qpsolvers:daqp": (0.0, 0.0)}
    bad: list[str] = []
    kkt_worst = 0.0
    kinds_seen = {kind: 0 for kind in KINDS}
    for m, k, kind, u_ref, a, beta, lo, hi in cross_check_set:
        if m not in backends:
            backends[m] = (
                make_backend("fast", k, RHO),
                make_backend("proxsuite", np.diag(k), RHO),
                make_backend("qpsolvers:daqp", np.diag(k), RHO),
            )
        fast, prox, daqp = backends[m]
        ref = fast.solve(u_ref, a, beta, lo, hi)
        assert ref.status == ("relaxed" if kind == "infeasible" else "optimal")
        assert ref.active == (kind != "inactive")
        kinds_seen[kind] += 1
        kkt_worst = max(kkt_worst, kkt_violation(ref, u_ref, a, beta, lo, hi, k, RHO))
        f_ref = objective(ref.u, ref.slack, u_ref, k, RHO)
        for res in (prox.solve(u_ref, a, beta, lo, hi), daqp.solve(u_ref, a, beta, lo, hi)):
            du = float(np.max(np.abs(res.u - ref.u)))
            dobj = abs(objective(res.u, res.slack, u_ref, k, RHO) - f_ref) / (1.0 + abs(f_ref))
            w = worst[res.backend]
            worst[res.backend] = (max(w[0], du), max(w[1], dobj))
            if res.status != ref.status or du > 1e-6 or dobj > 1e-8:
                bad.append(f"{res.backend} m={m} {kind}: {res.status} du={du:.2e} dobj={dobj:.2e}")
            if ref.status == "relaxed":
                assert res.slack == pytest.approx(ref.slack, rel=1e-6, abs=1e-9)
            else:
                assert res.slack == 0.0
    assert len(cross_check_set) >= 2000 and min(kinds_seen.values()) >= 500
    assert not bad, f"{len(bad)} disagreements, e.g. {bad[:5]}; worst (du, dobj) {worst}"
    assert kkt_worst < 1e-10, kkt_worst


def test_fast_vs_daqp_u_ref_outside_box() -> None:
    """u_ref outside the box (not the shield's case, still a valid QP): fast == DAQP."""
    rng = np.random.default_rng(7)
    for m in M_RANGE:
        k = rng.uniform(0.1, 10.0, m)
        daqp = QpsolversRowBoxQP("daqp", k, RHO)
        prox = ProxsuiteRowBoxQP(k, RHO)
        for i in range(100):
            kind = KINDS[i % 4]
            u_ref, a, beta, lo, hi = make_problem(rng, m, kind, u_ref_in_box=False)
            ref = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
            assert kkt_violation(ref, u_ref, a, beta, lo, hi, k, RHO) < 1e-10
            res = daqp.solve(u_ref, a, beta, lo, hi)
            assert res.status == ref.status
            np.testing.assert_allclose(res.u, ref.u, atol=1e-6)
            # proxsuite 0.8 occasionally reports a feasible problem of this kind as primal
            # infeasible (status "failed"); it must never return a wrong answer as a success
            pr = prox.solve(u_ref, a, beta, lo, hi)
            if pr.status != "failed":
                np.testing.assert_allclose(pr.u, ref.u, atol=1e-6)


def test_full_K_proxsuite_vs_daqp() -> None:
    """Non-diagonal K (no fast path): the two iterative back-ends agree, KKT holds."""
    rng = np.random.default_rng(11)
    for m in (2, 3, 6):
        M = rng.normal(size=(m, m))
        K = M @ M.T + 0.5 * np.eye(m)
        prox = make_backend("proxsuite", K, RHO)
        daqp = make_backend("qpsolvers:daqp", K, RHO)
        for i in range(80):
            u_ref, a, beta, lo, hi = make_problem(rng, m, KINDS[i % 4])
            r1 = prox.solve(u_ref, a, beta, lo, hi)
            r2 = daqp.solve(u_ref, a, beta, lo, hi)
            assert r1.status == r2.status == ("relaxed" if i % 4 == 3 else "optimal")
            np.testing.assert_allclose(r1.u, r2.u, atol=1e-6)
            f1 = row_box_objective(r1.u, r1.slack, u_ref, K, RHO)
            f2 = row_box_objective(r2.u, r2.slack, u_ref, K, RHO)
            assert abs(f1 - f2) <= 1e-8 * (1.0 + abs(f2))
            if r2.status == "optimal":  # stationarity with the row multiplier, interior comps
                r = K @ (r2.u - u_ref) - r2.multiplier * a
                inside = (r2.u > lo + 1e-9) & (r2.u < hi - 1e-9)
                assert np.all(np.abs(r[inside]) < 1e-6 * (1.0 + np.abs(K @ u_ref).max()))


# ------------------------------------------------------------------------------------------
# proxsuite settings


def test_proxsuite_default_settings_miss_the_optimum(cross_check_set: list[tuple]) -> None:
    """proxsuite's defaults report success but miss the optimum; our settings do not."""
    default: dict[int, ProxsuiteRowBoxQP] = {}
    exact: dict[int, ProxsuiteRowBoxQP] = {}
    n = miss = miss_4 = miss_big = claimed = 0
    exact_bad = 0
    for m, k, _, u_ref, a, beta, lo, hi in cross_check_set:
        if m not in default:
            default[m] = ProxsuiteRowBoxQP(k, RHO, settings={}, warm_start=False)
            exact[m] = ProxsuiteRowBoxQP(k, RHO)
        ref = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
        f_ref = objective(ref.u, ref.slack, u_ref, k, RHO)
        for backend, is_default in ((default[m], True), (exact[m], False)):
            res = backend.solve(u_ref, a, beta, lo, hi)
            du = float(np.max(np.abs(res.u - ref.u)))
            dobj = abs(objective(res.u, res.slack, u_ref, k, RHO) - f_ref) / (1.0 + abs(f_ref))
            wrong = res.status == "failed" or du > 1e-6 or dobj > 1e-8
            if is_default:
                n += 1
                claimed += res.status != "failed"
                miss += wrong and res.status != "failed"
                miss_4 += du > 1e-4 and res.status != "failed"
                miss_big += du > 1e-3 and res.status != "failed"
            else:
                exact_bad += wrong
    msg = (
        f"proxsuite default settings: {miss}/{n} = {miss / n:.1%} reported success but missed "
        f"the optimum (|du| > 1e-6 or rel. objective error > 1e-8); {miss_4 / n:.2%} with "
        f"|du| > 1e-4, {miss_big / n:.2%} with |du| > 1e-3; configured object wrong on "
        f"{exact_bad}/{n}"
    )
    # u_ref outside the box: the defaults' misses get large
    rng = np.random.default_rng(77)
    n_out = far = 0
    worst = 0.0
    for m in M_RANGE:
        k = rng.uniform(0.1, 10.0, m)
        backend = ProxsuiteRowBoxQP(k, RHO, settings={}, warm_start=False)
        for i in range(200):
            u_ref, a, beta, lo, hi = make_problem(rng, m, KINDS[i % 4], u_ref_in_box=False)
            ref = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
            res = backend.solve(u_ref, a, beta, lo, hi)
            if res.status != "failed":
                du = float(np.max(np.abs(res.u - ref.u)))
                n_out += 1
                far += du > 1e-2
                worst = max(worst, du)
    msg += f"; u_ref outside the box: {far}/{n_out} off by > 1e-2 (worst {worst:.3g})"
    assert far > 0, msg  # observed: about 3%, worst about 0.5
    assert claimed == n, msg  # every default solve claimed success ...
    assert miss > 0, msg  # ... and many were wrong (observed: 56%, errors below 1e-3)
    assert exact_bad == 0, msg


def test_proxsuite_explicit_slack_form_stalls_eliminated_form_exact() -> None:
    """With rho = 1e6 the (u, s) slack QP stalls in proxsuite; the eliminated form is exact."""
    rng = np.random.default_rng(3)
    m = 3
    k = rng.uniform(0.1, 10.0, m)
    explicit = ProxsuiteRowBoxQP(
        k, RHO, slack_form="explicit", warm_start=False, settings={"max_iter": 500}
    )
    eliminated = ProxsuiteRowBoxQP(k, RHO)
    stalled = 0
    for _ in range(30):
        u_ref, a, beta, lo, hi = make_problem(rng, m, "infeasible")
        ref = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
        res = eliminated.solve(u_ref, a, beta, lo, hi)
        assert res.status == "relaxed"
        np.testing.assert_allclose(res.u, ref.u, atol=1e-7)
        assert res.slack == pytest.approx(ref.slack, rel=1e-7)
        e = explicit.solve(u_ref, a, beta, lo, hi)
        stalled += e.status == "failed"
    assert stalled > 0, "explicit (u, s) form never stalled on these 30 problems"


def test_proxsuite_warm_start_smooth_sequence() -> None:
    """The shield's use: slowly varying rows, fixed box; warm starts stay exact and short."""
    rng = np.random.default_rng(5)
    m = 3
    k = np.array([1.0, 2.0, 0.5])
    lo, hi = -np.ones(m), np.ones(m)
    prox = make_backend("proxsuite", k, RHO, lo=lo, hi=hi)
    fast = make_backend("fast", k, RHO, lo=lo, hi=hi)
    u_ref, a, frac = np.zeros(m), rng.normal(size=m), 0.3
    iters = []
    for _ in range(300):
        u_ref = np.clip(u_ref + rng.normal(0, 0.05, m), lo, hi)
        a = a + rng.normal(0, 0.05, m)
        frac = float(np.clip(frac + rng.normal(0, 0.05), -0.5, 1.2))
        g0, gmax = float(a @ u_ref), max_row_value(a, lo, hi)
        beta = g0 + frac * (gmax - g0)
        r, ref = prox.solve(u_ref, a, beta), fast.solve(u_ref, a, beta)
        assert r.status == ref.status
        np.testing.assert_allclose(r.u, ref.u, atol=1e-6)
        iters.append(r.iterations)
    assert np.median(iters) <= 10


# ------------------------------------------------------------------------------------------
# property test of the fast path against a brute-force active-set enumeration


def brute_force(u_ref, a, beta, lo, hi, k, rho) -> tuple[np.ndarray, float, float]:
    """Minimum over every active set (each u_j at lo, at hi or free; row inactive or active)."""
    m = len(u_ref)
    rho_eff = math.inf if max_row_value(a, lo, hi) >= beta else rho
    inv_rho = 0.0 if rho_eff == math.inf else 1.0 / rho_eff
    best = (math.inf, None, 0.0)
    for states in itertools.product((0, 1, 2), repeat=m):
        st_ = np.array(states)
        fixed = np.where(st_ == 0, lo, hi)
        free = st_ == 2
        for row_active in (False, True):
            if not row_active:
                u = np.where(free, u_ref, fixed)
                s = 0.0
            else:
                denom = float(np.sum(a[free] ** 2 / k[free])) + inv_rho
                if denom <= 0.0:
                    continue
                rest = float(a[~free] @ fixed[~free] + a[free] @ u_ref[free])
                lam = (beta - rest) / denom
                if lam < 0.0:
                    continue
                u = np.where(free, u_ref + lam * a / k, fixed)
                s = lam * inv_rho
            tol = 1e-12 * (1.0 + np.abs(u).max())
            if np.any(u < lo - tol) or np.any(u > hi + tol):
                continue
            if float(a @ u) + s < beta - 1e-10 * (1.0 + abs(beta)):
                continue
            f = objective(u, s, u_ref, k, rho_eff)
            if f < best[0]:
                best = (f, u, s)
    assert best[1] is not None
    return best[1], best[2], best[0]


@st.composite
def row_box_problems(draw: st.DrawFn) -> tuple:
    m = draw(st.integers(2, 5))
    fl = lambda lo_, hi_: st.floats(lo_, hi_, allow_nan=False, allow_infinity=False)  # noqa: E731
    k = np.array(draw(st.lists(fl(0.1, 10.0), min_size=m, max_size=m)))
    lo = np.array(draw(st.lists(fl(-3.0, -0.05), min_size=m, max_size=m)))
    width = np.array(draw(st.lists(fl(0.1, 5.0), min_size=m, max_size=m)))
    hi = lo + width
    u_ref = np.array(draw(st.lists(fl(-4.0, 4.0), min_size=m, max_size=m)))
    # |a_j| in {0} or [1e-3, 5] (the shield's rows are normalised to max |a_j| = 1);
    # extreme scales are covered by test_extreme_row_scales
    mag = st.one_of(st.just(0.0), fl(1e-3, 5.0))
    a = np.array(draw(st.lists(mag, min_size=m, max_size=m)))
    a *= np.array(draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=m, max_size=m)))
    if not np.any(a != 0.0):
        a[0] = 1.0
    g0 = float(a @ np.clip(u_ref, lo, hi))
    gmax = max_row_value(a, lo, hi)
    frac = draw(fl(-1.5, 2.5))
    beta = g0 + frac * (gmax - g0) if gmax > g0 else g0 + frac
    rho = draw(st.sampled_from([10.0, 1e3, 1e6]))
    return u_ref, a, float(beta), lo, hi, k, rho


@settings(
    max_examples=250,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(row_box_problems())
def test_fast_path_property(problem: tuple) -> None:
    u_ref, a, beta, lo, hi, k, rho = problem
    res = solve_row_box(u_ref, a, beta, lo, hi, k, rho)
    feasible = hard_feasible(a, beta, lo, hi)
    # feasibility of the returned u (box exactly, row up to rounding)
    assert np.all(res.u >= lo) and np.all(res.u <= hi)
    assert res.status == ("optimal" if feasible else "relaxed")
    assert (res.slack > 0.0) == (not feasible)
    assert float(a @ res.u) + res.slack >= beta - 1e-12 * (1.0 + abs(beta) + np.abs(a).sum())
    # optimality against the enumeration of all active sets
    u_bf, s_bf, f_bf = brute_force(u_ref, a, beta, lo, hi, k, rho)
    rho_eff = math.inf if feasible else rho
    f = objective(res.u, res.slack, u_ref, k, rho_eff)
    assert f <= f_bf + 1e-9 * (1.0 + abs(f_bf))
    assert f_bf <= f + 1e-9 * (1.0 + abs(f))
    np.testing.assert_allclose(res.u, u_bf, atol=1e-7)
    assert res.slack == pytest.approx(s_bf, rel=1e-6, abs=1e-9)
    # KKT with the reported multiplier
    assert kkt_violation(res, u_ref, a, beta, lo, hi, k, rho_eff) < 1e-10
    np.testing.assert_allclose(
        u_of_multiplier(res.multiplier, u_ref, a, lo, hi, k), res.u, rtol=0, atol=1e-9
    )
    # g(lam) is nondecreasing (grid through the multiplier and every breakpoint) and hits beta
    with np.errstate(divide="ignore", invalid="ignore"):
        bps = np.concatenate(((lo - u_ref) * k / a, (hi - u_ref) * k / a))
    bps = bps[np.isfinite(bps) & (bps > 0)]
    top = max(res.multiplier, float(bps.max()) if bps.size else 1.0) * 1.5 + 1.0
    grid = np.unique(np.concatenate((np.linspace(0.0, top, 60), bps, [res.multiplier])))
    g = np.array([row_map(lam, u_ref, a, lo, hi, k, rho_eff) for lam in grid])
    assert np.all(np.diff(g) >= -1e-12 * (1.0 + np.abs(g[:-1])))
    if res.active:
        g_star = row_map(res.multiplier, u_ref, a, lo, hi, k, rho_eff)
        assert g_star == pytest.approx(beta, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("p", [-1074, -1040, -1000, -600, -30, 30, 600, 1000])
def test_extreme_row_scales(p: int) -> None:
    """Rows scaled by 2**p: no exception, box respected, scalar == batch, and the answer of the
    unit-scale problem (hard: invariant; relaxed: invariant with rho scaled by 2**(2p))."""
    rng = np.random.default_rng(29)
    k = np.array([1.0, 2.0, 0.5])
    lo, hi = -np.ones(3), np.ones(3)
    for i in range(40):
        u_ref, a, beta, _, _ = make_problem(rng, 3, KINDS[i % 4], lo, hi)
        amax = float(np.abs(a).max())
        a1, b1 = a / amax, beta / amax
        a2, b2 = np.ldexp(a1, p), float(np.ldexp(b1, p))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no overflow/underflow RuntimeWarnings either
            res = solve_row_box(u_ref, a2, b2, lo, hi, k, RHO)
            u_b, s_b, rel_b = solve_row_box_batch(u_ref[None], a2[None], [b2], lo, hi, k, RHO)
        assert np.all(res.u >= lo) and np.all(res.u <= hi) and np.all(np.isfinite(res.u))
        assert res.status == ("optimal" if hard_feasible(a2, b2, lo, hi) else "relaxed")
        np.testing.assert_allclose(u_b[0], res.u, rtol=0, atol=1e-12)
        assert bool(rel_b[0]) == (res.status == "relaxed")
        assert s_b[0] == pytest.approx(res.slack, rel=1e-12, abs=0.0)
        if p < -1000:  # components of a underflow: only sanity
            continue
        with np.errstate(over="ignore"):
            rho1 = float(np.ldexp(RHO, 2 * p))
        if res.status == "relaxed" and not 1e-300 < rho1 < 1e300:
            continue
        ref = solve_row_box(u_ref, a1, b1, lo, hi, k, rho1 if res.status == "relaxed" else RHO)
        assert ref.status == res.status
        np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-12)
        assert res.slack == pytest.approx(float(np.ldexp(ref.slack, p)), rel=1e-9)


# ------------------------------------------------------------------------------------------
# relaxed case


def explicit_slack_qp_daqp(u_ref, a, beta, lo, hi, k, rho) -> tuple[np.ndarray, float]:
    """The slack QP in its (u, s) form, solved by DAQP (independent of our elimination)."""
    m = len(u_ref)
    P = np.diag(np.append(k, rho))
    q = np.append(-k * u_ref, 0.0)
    G = -np.append(a, 1.0)[None, :]
    x = qpsolvers.solve_qp(
        P,
        q,
        G,
        np.array([-beta]),
        lb=np.append(lo, 0.0),
        ub=np.append(hi, 1e30),
        solver="daqp",
    )
    assert x is not None
    return x[:m], float(x[m])


@pytest.mark.parametrize("rho", [10.0, 1e3, 1e6])
def test_relaxed_case(rho: float) -> None:
    rng = np.random.default_rng(13)
    n_relaxed = 0
    for i in range(300):
        m = int(rng.integers(2, 7))
        k = rng.uniform(0.1, 10.0, m)
        kind = KINDS[i % 4]
        u_ref, a, beta, lo, hi = make_problem(rng, m, kind, u_ref_in_box=i % 3 != 0)
        res = solve_row_box(u_ref, a, beta, lo, hi, k, rho)
        infeasible = not hard_feasible(a, beta, lo, hi)
        # slack > 0 exactly when the hard row is infeasible
        assert (res.slack > 0.0) == infeasible == (res.status == "relaxed")
        if infeasible:
            n_relaxed += 1
            assert res.active
            assert res.slack >= beta - max_row_value(a, lo, hi) - 1e-12
            u_x, s_x = explicit_slack_qp_daqp(u_ref, a, beta, lo, hi, k, rho)
            np.testing.assert_allclose(res.u, u_x, atol=1e-6)
            assert res.slack == pytest.approx(s_x, rel=1e-6, abs=1e-9)
            assert res.multiplier == pytest.approx(rho * res.slack, rel=1e-12)
            with pytest.raises(ValueError, match="hard row infeasible"):
                solve_row_box(u_ref, a, beta, lo, hi, k, math.inf)
        # hard_first=False solves the slack QP as posed, even when the hard row is feasible
        r2 = solve_row_box(u_ref, a, beta, lo, hi, k, rho, hard_first=False)
        u_x, s_x = explicit_slack_qp_daqp(u_ref, a, beta, lo, hi, k, rho)
        np.testing.assert_allclose(r2.u, u_x, atol=1e-6)
        assert r2.slack == pytest.approx(s_x, rel=1e-6, abs=1e-9)
        assert (r2.status == "relaxed") == (r2.slack > 0.0)
    assert n_relaxed >= 50


def test_relaxed_backends_and_rho_inf() -> None:
    rng = np.random.default_rng(17)
    k = np.array([1.0, 3.0, 0.3])
    u_ref, a, beta, lo, hi = make_problem(rng, 3, "infeasible")
    ref = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
    assert ref.status == "relaxed" and ref.slack > 0
    for name in ("fast", "proxsuite", "qpsolvers:daqp", "qpsolvers:proxqp"):
        res = make_backend(name, k, RHO).solve(u_ref, a, beta, lo, hi)
        assert res.status == "relaxed" and res.active, name
        np.testing.assert_allclose(res.u, ref.u, atol=1e-6)
        assert res.slack == pytest.approx(ref.slack, rel=1e-6)
        hard = make_backend(name, k, math.inf)
        with pytest.raises(ValueError, match="hard row infeasible"):
            hard.solve(u_ref, a, beta, lo, hi)


# ------------------------------------------------------------------------------------------
# batched version


@pytest.mark.parametrize("m", [2, 3, 6])
@pytest.mark.parametrize("per_row_box", [False, True])
def test_batch_equals_scalar(m: int, per_row_box: bool) -> None:
    rng = np.random.default_rng(100 + m)
    n = 800
    k = rng.uniform(0.1, 10.0, m)
    lo0, hi0 = rng.uniform(-3, -0.2, m), rng.uniform(0.2, 3, m)
    rows = []
    for i in range(n):
        if per_row_box:
            rows.append(make_problem(rng, m, KINDS[i % 4], u_ref_in_box=i % 5 != 0))
        else:
            rows.append(make_problem(rng, m, KINDS[i % 4], lo0, hi0, u_ref_in_box=i % 5 != 0))
    U = np.array([r[0] for r in rows])
    A = np.array([r[1] for r in rows])
    B = np.array([r[2] for r in rows])
    LO = np.array([r[3] for r in rows]) if per_row_box else lo0
    HI = np.array([r[4] for r in rows]) if per_row_box else hi0
    for hard_first in (True, False):
        u, s, relaxed = solve_row_box_batch(U, A, B, LO, HI, k, RHO, hard_first=hard_first)
        assert u.shape == (n, m) and s.shape == (n,) and relaxed.shape == (n,)
        for i, (u_ref, a, beta, lo, hi) in enumerate(rows):
            r = solve_row_box(u_ref, a, beta, lo, hi, k, RHO, hard_first=hard_first)
            np.testing.assert_allclose(u[i], r.u, rtol=0, atol=1e-12)
            assert s[i] == pytest.approx(r.slack, rel=1e-12, abs=1e-15)
            assert relaxed[i] == (r.status == "relaxed")
    # rho = inf: feasible rows only, else a ValueError naming the rows
    feas = np.array([hard_feasible(a, b, lo, hi) for _, a, b, lo, hi in rows])
    LOf = LO[feas] if per_row_box else LO
    HIf = HI[feas] if per_row_box else HI
    u, s, relaxed = solve_row_box_batch(U[feas], A[feas], B[feas], LOf, HIf, k, math.inf)
    assert not relaxed.any() and not s.any()
    with pytest.raises(ValueError, match="hard row infeasible over the box for rows"):
        solve_row_box_batch(U, A, B, LO, HI, k, math.inf)


def test_batch_bad_shapes() -> None:
    z = np.zeros((4, 3))
    with pytest.raises(ValueError, match="expects u_ref"):
        solve_row_box_batch(z, z[:, :2], np.zeros(4), -np.ones(3), np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="k_diag must have shape"):
        solve_row_box_batch(z, z, np.zeros(4), -np.ones(3), np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="lo must have shape"):
        solve_row_box_batch(z, z, np.zeros(4), -np.ones(2), np.ones(3), np.ones(3))
    a = z.copy()
    a[1, 1] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        solve_row_box_batch(z, a, np.zeros(4), -np.ones(3), np.ones(3), np.ones(3))


# ------------------------------------------------------------------------------------------
# API and bad inputs


def test_backend_api() -> None:
    k = np.array([1.0, 2.0, 4.0])
    lo, hi = -np.ones(3), np.ones(3)
    u_ref, a, beta = np.array([0.2, -0.1, 0.3]), np.array([1.0, 0.5, -0.2]), 0.9
    ref = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
    for name in ("fast", "proxsuite", "qpsolvers:daqp", "qpsolvers:proxqp"):
        with_box = make_backend(name, np.diag(k), RHO, lo=lo, hi=hi)
        without = make_backend(name, np.diag(k), RHO)
        assert isinstance(with_box, RowBoxSolver)
        assert with_box.name == name and with_box.m == 3 and with_box.rho == RHO
        r1 = with_box.solve(u_ref, a, beta)
        r2 = without.solve(u_ref, a, beta, lo, hi)
        assert r1.backend == r2.backend == name
        for r in (r1, r2):
            assert r.status == "optimal" and r.active and r.slack == 0.0
            np.testing.assert_allclose(r.u, ref.u, atol=1e-7)
            assert r.multiplier == pytest.approx(ref.multiplier, rel=1e-5)
        with pytest.raises(ValueError, match="no box"):
            without.solve(u_ref, a, beta)
    # K as the vector of its diagonal, lists as inputs, inactive row
    res = make_backend("fast", k, lo=lo, hi=hi).solve([0.1, 0.1, 0.1], [1.0, 1.0, 1.0], -5.0)
    assert res.status == "optimal" and not res.active and res.multiplier == 0.0
    np.testing.assert_array_equal(res.u, [0.1, 0.1, 0.1])
    assert res.iterations is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.slack = 1.0  # type: ignore[misc]


@pytest.mark.parametrize("name", ["fast", "proxsuite", "qpsolvers:daqp"])
def test_per_call_box_overrides_constructor_box(name: str) -> None:
    k = np.array([1.0, 2.0, 4.0])
    lo, hi = -np.ones(3), np.ones(3)
    backend = make_backend(name, k, RHO, lo=lo, hi=hi)
    u_ref, a = np.zeros(3), np.array([1.0, 1.0, 1.0])
    for beta in (1.2, 2.0):  # active in both boxes / relaxed in the small one
        big = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
        small = solve_row_box(u_ref, a, beta, 0.5 * lo, 0.5 * hi, k, RHO)
        for box, ref in (((), big), ((0.5 * lo, 0.5 * hi), small), ((), big)):
            res = backend.solve(u_ref, a, beta, *box)
            assert res.status == ref.status
            np.testing.assert_allclose(res.u, ref.u, atol=1e-7)


def test_large_m_numpy_dispatch() -> None:
    """m above the pure-Python threshold takes the numpy path; same answers as DAQP."""
    rng = np.random.default_rng(23)
    m = 70
    k = rng.uniform(0.5, 2.0, m)
    fast = FastRowBoxQP(k, RHO)
    daqp = QpsolversRowBoxQP("daqp", k, RHO)
    for kind in KINDS:
        u_ref, a, beta, lo, hi = make_problem(rng, m, kind)
        r1, r2 = fast.solve(u_ref, a, beta, lo, hi), daqp.solve(u_ref, a, beta, lo, hi)
        assert r1.status == r2.status
        np.testing.assert_allclose(r1.u, r2.u, atol=1e-6)
        r3 = solve_row_box(u_ref, a, beta, lo, hi, k, RHO)
        np.testing.assert_allclose(r3.u, r1.u, atol=1e-12)


def test_helpers() -> None:
    a, lo, hi = np.array([2.0, -1.0, 0.0]), np.array([-1.0, -2.0, -3.0]), np.array([1.0, 3.0, 3.0])
    assert max_row_value(a, lo, hi) == 4.0
    assert hard_feasible(a, 4.0, lo, hi) and not hard_feasible(a, 4.0 + 1e-12, lo, hi)
    u = u_of_multiplier(1.0, np.zeros(3), a, lo, hi, np.array([4.0, 1.0, 1.0]))
    np.testing.assert_allclose(u, [0.5, -1.0, 0.0])
    assert row_map(1.0, np.zeros(3), a, lo, hi, np.array([4.0, 1.0, 1.0]), 2.0) == 2.5
    K, lo_v, hi_v = validate_qp_inputs([1.0, 2.0], [-1, -1], [1, 1], math.inf, a=[1, 0], beta=0.0)
    np.testing.assert_array_equal(K, np.diag([1.0, 2.0]))
    assert lo_v is not None and hi_v is not None


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: validate_qp_inputs(np.diag([1.0, -1.0])), "positive definite"),
        (lambda: validate_qp_inputs(np.array([[1.0, 0.5], [0.0, 1.0]])), "symmetric"),
        (lambda: validate_qp_inputs(np.ones((2, 3))), "square"),
        (lambda: validate_qp_inputs(np.diag([1.0, np.nan])), "K must be finite"),
        (lambda: validate_qp_inputs(np.eye(2), [0.0, 0.0], [1.0, 0.0]), r"lo < hi.*\[1\]"),
        (lambda: validate_qp_inputs(np.eye(2), [0.0, np.nan], [1.0, 1.0]), "lo must be finite"),
        (lambda: validate_qp_inputs(np.eye(2), [0.0], [1.0]), "lo must have length 2"),
        (lambda: validate_qp_inputs(np.eye(2), rho=0.0), "rho must be > 0"),
        (lambda: validate_qp_inputs(np.eye(2), rho=math.nan), "rho must be > 0"),
        (lambda: validate_qp_inputs(np.eye(2), a=[1.0, np.nan]), "a must be finite"),
        (lambda: validate_qp_inputs(np.eye(2), beta=math.inf), "beta must be finite"),
        (
            lambda: solve_row_box([0, 0], [1.0, np.nan], 0.5, [-1, -1], [1, 1], [1, 1]),
            "must be finite",
        ),
        (
            lambda: solve_row_box([0, 0, 0], [1.0, 1.0], 0.5, [-1, -1], [1, 1], [1, 1]),
            "must all have length m = 2",
        ),
        (
            lambda: make_backend("fast", np.eye(2), lo=[-1, -1], hi=[1, 1]).solve(
                [0, 0], [np.nan, 1.0], 0.1
            ),
            "must be finite",
        ),
        (
            lambda: make_backend("proxsuite", np.eye(2), lo=[-1, -1], hi=[1, 1]).solve(
                [0, 0], [np.nan, 1.0], 0.1
            ),
            "must be finite",
        ),
        (
            lambda: make_backend("qpsolvers:daqp", np.eye(2), lo=[-1, -1], hi=[1, 1]).solve(
                [0, 0, 0], [1.0, 1.0], 0.1
            ),
            "must have shape",
        ),
        (lambda: make_backend("fast", np.diag([1.0, -2.0])), "positive definite"),
        (lambda: make_backend("proxsuite", np.diag([1.0, -2.0])), "positive definite"),
        (lambda: make_backend("fast", np.eye(2), lo=[1, 0], hi=[0, 1]), "lo < hi"),
        (
            lambda: make_backend("fast", np.array([[2.0, 0.5], [0.5, 2.0]])),
            "'fast' QP back-end requires a diagonal K",
        ),
        (lambda: make_backend("qpsolvers:nosuch", np.eye(2)), "unknown or unavailable.*nosuch"),
        (lambda: QpsolversRowBoxQP("osqp_typo", np.eye(2)), "available: .*daqp"),
        (lambda: make_backend("cvxpy", np.eye(2)), "unknown QP back-end 'cvxpy'"),
        (lambda: make_backend("fast", np.eye(2), settings={}), "takes no options"),
        (
            lambda: make_backend("proxsuite", np.eye(2), settings={"eps_abz": 1.0}),
            "unknown proxsuite setting 'eps_abz'",
        ),
        (lambda: make_backend("proxsuite", np.eye(2), slack_form="dual"), "slack_form"),
    ],
)
def test_bad_inputs(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()
