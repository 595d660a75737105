"""The exact fast path of the row-plus-box QP against proxsuite and DAQP, and its KKT conditions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sttcbf_gym.qp import (
    ProxsuiteRowBoxQP,
    make_backend,
    row_box_objective,
    solve_row_box,
    solve_row_box_batch,
)

M = 3
LO = np.array([-2.0, -2.0, -1.5])
HI = np.array([2.0, 2.0, 1.5])


def random_problems(n: int, seed: int = 0):
    """Mix of inactive, active, saturated and infeasible (relaxed) rows.

    Rows are normalized to max |a_j| = 1, as the shield passes them (it divides the CBF row
    by its largest coefficient; the iterative solvers need that conditioning).
    """
    rng = np.random.default_rng(seed)
    for _ in range(n):
        u_ref = rng.uniform(-3, 3, M)
        a = rng.normal(size=M) * rng.choice([1e-3, 1.0, 10.0])
        if rng.random() < 0.2:
            a[rng.integers(M)] = 0.0
        a = a / max(float(np.abs(a).max()), 1e-300)
        reach = float(np.sum(np.maximum(a * LO, a * HI)))
        beta = float(rng.uniform(-1.5, 1.3) * abs(reach)) if reach else float(rng.normal())
        k = rng.uniform(0.2, 5.0, M)
        yield u_ref, a, beta, k


def kkt_check(u, lam, s, u_ref, a, beta, k, rho) -> None:
    """Stationarity, complementarity and feasibility of the fast-path solution."""
    g = k * (u - u_ref) - lam * a  # gradient of the Lagrangian w.r.t. u, box part aside
    at_lo = np.isclose(u, LO, atol=1e-12)
    at_hi = np.isclose(u, HI, atol=1e-12)
    free = ~(at_lo | at_hi)
    assert np.allclose(g[free], 0.0, atol=1e-8)
    assert np.all(g[at_lo] >= -1e-8) and np.all(g[at_hi] <= 1e-8)
    assert lam >= 0.0
    row = float(a @ u) + s
    assert row >= beta - 1e-9 * (1 + abs(beta))
    if lam > 0:
        assert abs(row - beta) <= 1e-8 * (1 + abs(beta))
    if s > 0:  # relaxed: the slack QP's stationarity in s
        assert abs(s - lam / rho) <= 1e-9 * (1 + s)


def test_fast_path_matches_proxsuite_and_daqp_on_2000_problems() -> None:
    rho = 1e6
    prox = ProxsuiteRowBoxQP(np.eye(M), rho, LO, HI)
    daqp = make_backend("qpsolvers:daqp", np.eye(M), rho, lo=LO, hi=HI)
    worst_u, worst_obj, relaxed = 0.0, 0.0, 0
    failed = {"proxsuite": 0, "qpsolvers:daqp": 0}
    for u_ref, a, beta, _ in random_problems(2000):
        fast = solve_row_box(u_ref, a, beta, LO, HI, np.ones(M), rho)
        relaxed += fast.status == "relaxed"
        f_obj = row_box_objective(fast.u, fast.slack, u_ref, np.eye(M), rho)
        for other in (prox.solve(u_ref, a, beta), daqp.solve(u_ref, a, beta)):
            if other.status == "failed":  # reported, never silently wrong
                failed[other.backend] += 1
                continue
            assert other.status == fast.status, (other, fast)
            o_obj = row_box_objective(other.u, other.slack, u_ref, np.eye(M), rho)
            # fast is exact: nobody does better; the others are within solver tolerance
            assert f_obj <= o_obj + 1e-9 * (1 + abs(o_obj))
            worst_obj = max(worst_obj, (o_obj - f_obj) / (1 + abs(f_obj)))
            worst_u = max(worst_u, float(np.abs(other.u - fast.u).max()))
    assert relaxed > 50
    print(f"iterative back-ends reporting 'failed' on 2000 problems: {failed}")
    assert failed["qpsolvers:daqp"] == 0
    assert failed["proxsuite"] <= 40, failed  # measured about 1 %: see the closing notes
    assert worst_u < 1e-5, worst_u
    assert worst_obj < 1e-7, worst_obj


def test_proxsuite_default_settings_miss_optima_configured_do_not() -> None:
    """docs/theory.md §A.3: with default settings proxsuite reports SOLVED yet misses optima."""
    default = ProxsuiteRowBoxQP(np.eye(M), math.inf, LO, HI, settings={})
    configured = ProxsuiteRowBoxQP(np.eye(M), math.inf, LO, HI)
    missed_default = missed_configured = total = 0
    for u_ref, a, beta, _ in random_problems(1500, seed=3):
        fast = solve_row_box(u_ref, a, beta, LO, HI, np.ones(M), math.inf) if (
            float(np.sum(np.maximum(a * LO, a * HI))) >= beta
        ) else None
        if fast is None:
            continue
        total += 1
        f_obj = row_box_objective(fast.u, 0.0, u_ref, np.eye(M))
        for solver, counter in ((default, "d"), (configured, "c")):
            r = solver.solve(u_ref, a, beta)
            obj = row_box_objective(r.u, 0.0, u_ref, np.eye(M))
            if obj > f_obj + 1e-6 * (1 + f_obj) or r.status == "failed":
                if counter == "d":
                    missed_default += 1
                else:
                    missed_configured += 1
    assert total > 500
    print(f"proxsuite missed or failed: default settings {missed_default}/{total}, "
          f"configured {missed_configured}/{total}")
    assert missed_configured < missed_default
    assert missed_configured <= 0.02 * total


@settings(max_examples=300, deadline=None)
@given(
    u_ref=st.lists(st.floats(-5, 5), min_size=M, max_size=M),
    a=st.lists(st.floats(-10, 10), min_size=M, max_size=M),
    beta=st.floats(-30, 30),
    k=st.lists(st.floats(0.1, 10), min_size=M, max_size=M),
    rho=st.sampled_from([1.0, 1e3, 1e6]),
)
def test_fast_path_kkt(u_ref, a, beta, k, rho) -> None:
    u_ref, a, k = np.array(u_ref), np.array(a), np.array(k)
    res = solve_row_box(u_ref, a, beta, LO, HI, k, rho)
    assert np.all(res.u >= LO - 1e-12) and np.all(res.u <= HI + 1e-12)
    kkt_check(res.u, res.multiplier, res.slack, u_ref, a, beta, k, rho)
    feasible = float(np.sum(np.maximum(a * LO, a * HI))) >= beta
    assert (res.status == "relaxed") == (not feasible)
    if res.status == "relaxed":
        kkt_check(res.u, res.multiplier, res.slack, u_ref, a, beta, k, rho)
        assert res.slack > 0
    else:
        assert res.slack == 0.0


def test_batch_equals_scalar() -> None:
    probs = list(random_problems(500, seed=9))
    U = np.array([p[0] for p in probs])
    A = np.array([p[1] for p in probs])
    B = np.array([p[2] for p in probs])
    u, s, relaxed = solve_row_box_batch(U, A, B, LO, HI, np.ones(M), 1e6)
    for i, (u_ref, a, beta, _) in enumerate(probs):
        r = solve_row_box(u_ref, a, beta, LO, HI, np.ones(M), 1e6)
        np.testing.assert_allclose(u[i], r.u, atol=1e-10)
        assert bool(relaxed[i]) == (r.status == "relaxed")
        assert abs(s[i] - r.slack) <= 1e-9 * (1 + r.slack)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: make_backend("fast", np.array([[1.0, 0.2, 0], [0.2, 1, 0], [0, 0, 1]])),
         "diagonal"),
        (lambda: make_backend("qpsolvers:nope", np.eye(3)), "nope"),
        (lambda: make_backend("what", np.eye(3)), "what"),
        (lambda: make_backend("proxsuite", -np.eye(3)), "positive definite"),
        (lambda: solve_row_box(np.zeros(3), [np.nan, 0, 0], 0.0, LO, HI, np.ones(3)), "NaN"),
        (lambda: make_backend("fast", np.eye(3), lo=HI, hi=LO), "lo"),
    ],
)
def test_bad_inputs(call, message) -> None:
    with pytest.raises(ValueError, match=message):
        call()
