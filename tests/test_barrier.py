"""The STT barrier b(t, x) of paper eq. (7): value, derivatives, parameter validity."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp
from strategies import corner_points, default_spec, face_grid

from sttcbf_gym.barrier import (
    STTBarrier,
    barrier_of_error,
    inner_box_radius,
    min_a2,
    validate_parameters,
)
from sttcbf_gym.spec import Box, Spec
from sttcbf_gym.tube import Tube, synthesize_tube

DEG = 3


def naive_b(e: np.ndarray, a1: float, a2: float) -> np.ndarray:
    """Paper eq. (7), computed literally."""
    return 1.0 - np.log(np.sum(np.exp(a1 * e * np.tanh(a2 * e)), axis=-1)) / a1


def clamped_knots(t_c: float, K: int) -> np.ndarray:
    return np.concatenate([[0.0] * DEG, np.linspace(0.0, t_c, K + 1), [t_c] * DEG])


def random_tube(rng: np.random.Generator, n: int, K: int = 9, t_c: float = 6.0) -> Tube:
    """A hand-made tube with random smooth (spline) centre and positive half-width."""
    X = Box(np.full(n, -10.0), np.full(n, 10.0))
    spec = Spec.ptras(
        X, Box(np.full(n, -1.0), np.ones(n)), Box(np.full(n, 2.0), np.full(n, 3.0)), t_c
    )
    M = K + DEG
    c = np.cumsum(rng.normal(0.0, 0.6, size=(M, n)), axis=0)
    r = 0.4 + np.abs(np.cumsum(rng.normal(0.0, 0.2, size=(M, n)), axis=0))
    return Tube(spec, clamped_knots(t_c, K), np.concatenate([c - r, c + r], axis=1))


@pytest.fixture(scope="module")
def tubes() -> list[tuple[str, Tube]]:
    rng = np.random.default_rng(7)
    out = [("default", synthesize_tube(default_spec(), max_rate=1.2))]
    out.append(("default_x0", synthesize_tube(default_spec(), x0=[0.3, 0.8], max_rate=1.2)))
    X3 = Box([0, 0, 0], [4, 4, 4])
    spec3 = Spec.ptras(
        X3,
        Box([0, 0, 0], [1, 1, 1]),
        Box([3, 3, 3], [4, 4, 4]),
        6.0,
        [Box([1.5, 1.5, 0], [2.5, 2.5, 4])],
    )
    out.append(("synth3d", synthesize_tube(spec3, max_rate=1.5, max_accel=3.0)))
    for n in (2, 3):
        out.append((f"random{n}", random_tube(rng, n)))
    return out


def sample_tx(rng, tube: Tube, N: int, spread: float = 2.5):
    """Random t away from knots and ends (FD stencils stay in one polynomial piece) and x
    with |e_i| up to ``spread`` (inside and outside the tube)."""
    taus = tube.knots[DEG:-DEG]
    t = []
    while len(t) < N:
        s = rng.uniform(0.01, tube.t_c - 0.01)
        if np.min(np.abs(taus - s)) > 1e-3:
            t.append(s)
    t = np.array(t)
    c, r = tube.center_radius(t, order=0)[:2]
    e = rng.uniform(-spread, spread, size=c.shape)
    return t, c + e * r


def close(a, b, rtol, atol_scale=1.0):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(1.0, float(np.max(np.abs(b)))) * atol_scale
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale)


# ------------------------------------------------------------------------------------------
# value
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize(("a1", "a2"), [(2.0, 2.0), (5.0, 4.0), (0.7, 3.0), (10.0, 0.5)])
def test_value_matches_naive_eq6(rng, n, a1, a2):
    e = rng.uniform(-3.0, 3.0, size=(500, n))
    b, db, hess = barrier_of_error(e, a1, a2)
    assert db is None and hess is None
    np.testing.assert_allclose(b, naive_b(e, a1, a2), rtol=1e-13, atol=1e-13)
    assert b.shape == (500,)


def test_value_examples():
    # centre: every z_i = 0, b = 1 - ln(n)/a1; e = (1, 0): b = 1 - ln(e^{a1 tanh a2} + 1)/a1
    b, _, _ = barrier_of_error(np.zeros(3), 2.0, 2.0)
    assert b == pytest.approx(1.0 - math.log(3) / 2.0, abs=1e-15)
    b, _, _ = barrier_of_error(np.array([1.0, 0.0]), 2.0, 2.0)
    assert b == pytest.approx(1.0 - math.log(math.exp(2 * math.tanh(2)) + 1) / 2, abs=1e-15)
    # symmetric in each e_i and permutation invariant
    e = np.array([0.3, -0.7, 1.2])
    b0 = barrier_of_error(e, 3.0, 2.0)[0]
    assert barrier_of_error(-e, 3.0, 2.0)[0] == pytest.approx(b0, abs=1e-15)
    assert barrier_of_error(e[::-1], 3.0, 2.0)[0] == pytest.approx(b0, abs=1e-15)


@pytest.mark.parametrize("a1", [50.0, 300.0, 1000.0, 1e5])
def test_value_stable_for_large_a1_and_errors(rng, a1):
    e = np.concatenate(
        [rng.uniform(-60, 60, size=(300, 3)), rng.uniform(-1, 1, size=(300, 3)), np.zeros((1, 3))]
    )
    z = a1 * e * np.tanh(3.0 * e)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            b, db, hess = barrier_of_error(e, a1, 3.0, order=2)
    ref = 1.0 - logsumexp(z, axis=-1) / a1
    np.testing.assert_allclose(b, ref, rtol=1e-12, atol=1e-12)
    assert np.all(np.isfinite(b)) and np.all(np.isfinite(db)) and np.all(np.isfinite(hess))
    # the naive formula overflows here, so the identity is what is being used
    with np.errstate(over="ignore"):
        assert not np.all(np.isfinite(naive_b(e, a1, 3.0)))
    # large a1: b tends to 1 - max_i z_i / a1
    np.testing.assert_allclose(b, 1.0 - z.max(axis=-1) / a1, atol=math.log(3) / a1 + 1e-12)


def test_value_large_error_gradient_bounded():
    # far outside the tube phi'(e) -> 1 and w -> one-hot: db/de -> -sign(e) on the largest axis
    e = np.array([[80.0, -3.0], [-200.0, 1.0]])
    _, db, hess = barrier_of_error(e, 2.0, 2.0, order=2)
    np.testing.assert_allclose(db, [[-1.0, 0.0], [1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(hess, 0.0, atol=1e-12)


# ------------------------------------------------------------------------------------------
# derivatives against central finite differences
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("order", [1, 2])
def test_barrier_of_error_derivatives_fd(rng, order):
    h = 1e-6
    for n in (1, 2, 3, 4):
        e = rng.uniform(-2.5, 2.5, size=(40, n))
        for a1, a2 in ((2.0, 2.0), (6.0, 5.0), (1.0, 0.8)):
            _, db, hess = barrier_of_error(e, a1, a2, order=order)
            fd = np.empty_like(e)
            fdh = np.empty((*e.shape, n))
            for i in range(n):
                d = np.zeros(n)
                d[i] = h
                fd[:, i] = (naive_b(e + d, a1, a2) - naive_b(e - d, a1, a2)) / (2 * h)
                gp = barrier_of_error(e + d, a1, a2, order=1)[1]
                gm = barrier_of_error(e - d, a1, a2, order=1)[1]
                fdh[:, :, i] = (gp - gm) / (2 * h)
            close(db, fd, 1e-6)
            if order == 2:
                close(hess, fdh, 1e-6)
                np.testing.assert_allclose(hess, np.swapaxes(hess, -1, -2), atol=1e-14)
            else:
                assert hess is None


def fd_all(bar: STTBarrier, t: np.ndarray, x: np.ndarray, h: float = 1e-6):
    """Central differences of b (first order) and of the analytic first derivatives
    (second order), plus plain second differences of b with a larger step."""
    n = x.shape[-1]
    value = bar.value
    d1 = bar.derivatives
    fx = np.empty_like(x)
    fxx = np.empty((*x.shape, n))
    ftx_from_x = np.empty_like(x)
    fxx2 = np.empty((*x.shape, n))
    H = 1e-4
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        fx[..., i] = (value(t, x + d) - value(t, x - d)) / (2 * h)
        dp, dm = d1(t, x + d, order=1), d1(t, x - d, order=1)
        fxx[..., :, i] = (dp.b_x - dm.b_x) / (2 * h)
        ftx_from_x[..., i] = (dp.b_t - dm.b_t) / (2 * h)
        for j in range(n):
            di = np.zeros(n)
            dj = np.zeros(n)
            di[i] = H
            dj[j] = H
            fxx2[..., i, j] = (
                value(t, x + di + dj)
                - value(t, x + di - dj)
                - value(t, x - di + dj)
                + value(t, x - di - dj)
            ) / (4 * H * H)
    ft = (value(t + h, x) - value(t - h, x)) / (2 * h)
    tp, tm = d1(t + h, x, order=1), d1(t - h, x, order=1)
    ftt = (tp.b_t - tm.b_t) / (2 * h)
    ftx = (tp.b_x - tm.b_x) / (2 * h)
    ftt2 = (value(t + H, x) - 2 * value(t, x) + value(t - H, x)) / (H * H)
    return fx, ft, fxx, ftx, ftx_from_x, ftt, fxx2, ftt2


@pytest.mark.parametrize("idx", range(5))
def test_sttbarrier_derivatives_fd(tubes, idx):
    _, tube = tubes[idx]
    rng = np.random.default_rng(100 + idx)
    for a1, a2 in ((2.0, 2.0), (4.0, 3.5)):
        bar = STTBarrier(tube, a1, a2)
        t, x = sample_tx(rng, tube, 60)
        d = bar.derivatives(t, x, order=2)
        n = tube.n
        assert d.b.shape == (60,) and d.b_x.shape == (60, n) and d.b_t.shape == (60,)
        assert d.b_xx.shape == (60, n, n) and d.b_tx.shape == (60, n) and d.b_tt.shape == (60,)
        fx, ft, fxx, ftx, ftx2, ftt, fxx2, ftt2 = fd_all(bar, t, x)
        np.testing.assert_allclose(d.b, bar.value(t, x), rtol=0, atol=1e-15)
        np.testing.assert_allclose(d.b, naive_b(d.e, a1, a2), atol=1e-13)
        c, r = tube.center_radius(t, order=0)[:2]
        np.testing.assert_allclose(d.e, (x - c) / r, atol=1e-12)
        close(d.b_x, fx, 1e-6)
        close(d.b_t, ft, 1e-6)
        close(d.b_xx, fxx, 1e-6)
        close(d.b_tx, ftx, 1e-6)
        close(d.b_tx, ftx2, 1e-6)
        close(d.b_tt, ftt, 1e-6)
        # plain second differences of b (step 1e-4, error ~1e-7): independent of b_x, b_t
        close(d.b_xx, fxx2, 2e-5)
        close(d.b_tt, ftt2, 2e-5)
        np.testing.assert_allclose(d.b_xx, np.swapaxes(d.b_xx, -1, -2), atol=1e-12)
        # order=1 gives the same first derivatives and no second ones
        d1 = bar.derivatives(t, x, order=1)
        assert d1.b_xx is None and d1.b_tx is None and d1.b_tt is None
        np.testing.assert_allclose(d1.b_x, d.b_x, atol=0)
        np.testing.assert_allclose(d1.b_t, d.b_t, atol=0)


@pytest.mark.parametrize("idx", [0, 2, 3, 4])
def test_sttbarrier_scalar_time_and_single_point(tubes, idx):
    _, tube = tubes[idx]
    rng = np.random.default_rng(idx)
    bar = STTBarrier(tube)
    t, x = sample_tx(rng, tube, 8)
    batch = bar.derivatives(t, x, order=2)
    for k in range(8):
        one = bar.derivatives(float(t[k]), x[k], order=2)
        assert one.b.shape == () and one.b_x.shape == (tube.n,) and one.b_xx.shape == (tube.n,) * 2
        for f in ("b", "b_x", "b_t", "b_xx", "b_tx", "b_tt", "e"):
            np.testing.assert_allclose(
                getattr(one, f), getattr(batch, f)[k], rtol=1e-13, atol=1e-13
            )
        assert float(bar.value(float(t[k]), x[k])) == pytest.approx(float(batch.b[k]), abs=1e-14)
    # scalar t with a batch of states (N, n)
    tk = float(t[0])
    xs = x[0] + rng.normal(0, 0.3, size=(5, tube.n))
    many = bar.derivatives(tk, xs, order=2)
    assert many.b.shape == (5,) and many.b_xx.shape == (5, tube.n, tube.n)
    ref = bar.derivatives(np.full(5, tk), xs, order=2)
    for f in ("b", "b_x", "b_t", "b_xx", "b_tx", "b_tt"):
        np.testing.assert_allclose(getattr(many, f), getattr(ref, f), rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        bar.derivatives(tk, x[0], order=3)


def test_reference_softmax_form_of_time_derivatives(tubes):
    """docs/theory.md (2.8): b_dot = -sum w phi' e_dot,
    b_ddot = -sum w (phi'' e_dot^2 + phi' e_ddot) - a1 Var_w(phi' e_dot),
    with e_dot = de/dt along a path (here x fixed: partial t)."""
    _, tube = tubes[3]
    rng = np.random.default_rng(3)
    a1, a2 = 2.5, 2.5
    bar = STTBarrier(tube, a1, a2)
    t, x = sample_tx(rng, tube, 50)
    d = bar.derivatives(t, x, order=2)
    c, r, cd, rd, cdd, rdd = tube.center_radius(t, order=2)
    e = (x - c) / r
    ed = -(cd + e * rd) / r
    edd = -(cdd + e * rdd) / r - 2 * ed * rd / r
    z = e * np.tanh(a2 * e)
    w = np.exp(a1 * z - logsumexp(a1 * z, axis=-1, keepdims=True))
    th = np.tanh(a2 * e)
    s2 = 1 - th**2
    p1 = th + a2 * e * s2
    p2 = 2 * a2 * s2 * (1 - a2 * e * th)
    q = p1 * ed
    var = np.sum(w * q * q, axis=-1) - np.sum(w * q, axis=-1) ** 2
    close(d.b_t, -np.sum(w * q, axis=-1), 1e-10)
    close(d.b_tt, -np.sum(w * (p2 * ed**2 + p1 * edd), axis=-1) - a1 * var, 1e-10)


@pytest.mark.parametrize("idx", range(5))
def test_hocbf_second_derivative_along_double_integrator(tubes, idx):
    """d^2/dt^2 b(t, p(t)) = b_tt + 2 b_tx.p_dot + p_dot^T b_xx p_dot + b_x.a
    (docs/theory.md (2.9))."""
    _, tube = tubes[idx]
    rng = np.random.default_rng(200 + idx)
    bar = STTBarrier(tube, 2.0, 2.0)
    n = tube.n
    checked = 0
    for _ in range(40):
        t, x = sample_tx(rng, tube, 1, spread=1.5)
        t0 = float(t[0])
        v0 = rng.normal(0, 1.0, n)
        acc = rng.normal(0, 1.0, n)

        # p(t0) = x: p(s) = x + v0 (s - t0) + acc (s - t0)^2 / 2
        def p(s, x=x[0], v0=v0, acc=acc, t0=t0):
            return x + v0 * (s - t0) + 0.5 * acc * (s - t0) ** 2

        def f(s, p=p):
            return float(bar.value(s, p(s)))

        d = bar.derivatives(t0, x[0], order=2)
        pd = v0
        exact = d.b_tt + 2 * d.b_tx @ pd + pd @ d.b_xx @ pd + d.b_x @ acc
        H = 1e-4
        fd2 = (f(t0 + H) - 2 * f(t0) + f(t0 - H)) / H**2
        assert exact == pytest.approx(fd2, rel=1e-5, abs=1e-5)
        # FD (step 1e-6) of the exact first total derivative b_t + b_x . p_dot
        h = 1e-6

        def bdot(s, p=p, v0=v0, acc=acc, t0=t0):
            ds = bar.derivatives(s, p(s), order=1)
            return float(ds.b_t + ds.b_x @ (v0 + acc * (s - t0)))

        assert bdot(t0) == pytest.approx((f(t0 + h) - f(t0 - h)) / (2 * h), rel=1e-6, abs=1e-7)
        fd1 = (bdot(t0 + h) - bdot(t0 - h)) / (2 * h)
        assert exact == pytest.approx(fd1, rel=1e-6, abs=1e-6)
        # the paper's simplified constraint drops 2 b_tx.p_dot: that term is genuinely there
        if abs(2 * d.b_tx @ pd) > 1e-3:
            assert abs((exact - 2 * d.b_tx @ pd) - fd1) > 1e-4
            checked += 1
    assert checked > 5


# ------------------------------------------------------------------------------------------
# parameter validity (docs/theory.md §3)
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n", "a1", "bound"), [(2, 2.0, 1.64), (2, 5.0, 3.65), (3, 2.0, 1.23)])
def test_validate_parameters_reference_bounds(n, a1, bound):
    validate_parameters(a1, bound, n)  # the tabulated value (docs/theory.md §3.2) is valid
    validate_parameters(a1, bound + 0.5, n)
    with pytest.raises(ValueError, match=r"a2 = .* is too small for a1") as exc:
        validate_parameters(a1, bound - 0.01, n)
    msg = str(exc.value)
    assert f"n = {n}" in msg and "tanh(a2) > ln(exp(a1) - (n - 1)) / a1" in msg
    thr = math.atanh(math.log(math.exp(a1) - (n - 1)) / a1)
    assert f"a2 > {thr:.6g}" in msg
    assert min_a2(a1, n) == pytest.approx(thr, rel=1e-12)
    assert bound - 0.01 < thr <= bound


def test_validate_parameters_paper_values_and_errors():
    for n in (2, 3):
        validate_parameters(2.0, 2.0, n)  # the paper's figure
    with pytest.raises(ValueError, match=r"a1 = 0.6 must exceed ln\(n\) = 0.693147 for n = 2"):
        validate_parameters(0.6, 5.0, 2)
    with pytest.raises(ValueError, match="C\\(t\\) is empty"):
        validate_parameters(math.log(3), 5.0, 3)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="a1 must be a finite positive number"):
            validate_parameters(bad, 2.0, 2)
        with pytest.raises(ValueError, match="a2 must be a finite positive number"):
            validate_parameters(2.0, bad, 2)
    for badn in (0, -2, 2.0, "2"):
        with pytest.raises(ValueError, match="dimension n must be a positive integer"):
            validate_parameters(2.0, 2.0, badn)  # type: ignore[arg-type]
    # n = 1: b(e = 1) = 1 - tanh(a2) > 0 for every a2, so no pair is valid
    with pytest.raises(ValueError, match="too small"):
        validate_parameters(3.0, 10.0, 1)
    assert barrier_of_error(np.array([1.0]), 3.0, 10.0)[0] > 0.0
    # the constructor validates too
    tube = synthesize_tube(default_spec(), max_rate=1.2)
    with pytest.raises(ValueError, match="too small"):
        STTBarrier(tube, 2.0, 1.6)


@pytest.mark.parametrize("a1", [40.0, 300.0, 800.0, 5000.0])
def test_validate_parameters_large_a1_no_overflow(a1):
    """Large a1 needs a2 of about (a1 + ln a1 + ln 2 - ln(n - 1)) / 2; exp(a1) must not
    overflow and the decision must not be lost to rounding."""
    n = 2
    thr = 0.5 * (a1 + math.log(a1) + math.log(2.0))
    assert min_a2(a1, n) == pytest.approx(thr, rel=1e-6)
    validate_parameters(a1, thr * 1.01 + 1.0, n)
    with pytest.raises(ValueError, match="too small"):
        validate_parameters(a1, thr * 0.99 - 1.0, n)
    rho = inner_box_radius(a1, 0.5 * a1, n)
    assert 0.0 < rho < 1.0


def _face_points_state(tube: Tube, t: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on the faces of the tube box at time t, and their normalized error."""
    c, r = tube.center_radius(np.array(t), order=0)[:2]
    e = face_grid(tube.n, m)
    return c + e * r, e


@pytest.mark.parametrize(("n", "a1"), [(2, 2.0), (2, 5.0), (3, 2.0), (3, 4.0)])
def test_superlevel_set_inside_tube_iff_bound(n, a1):
    """Valid pair: b < 0 everywhere on the tube faces; a pair just below the bound: some
    face point has b >= 0 (so the bound is the real one, not merely sufficient)."""
    thr = min_a2(a1, n)
    if n == 2:
        tube = synthesize_tube(default_spec(), max_rate=1.2)
    else:
        tube = random_tube(np.random.default_rng(n), 3)
    for t in np.linspace(0.0, tube.t_c, 5):
        x, e = _face_points_state(tube, float(t), 41 if n == 2 else 21)
        good = STTBarrier(tube, a1, thr + 0.02)
        assert np.all(good.value(float(t), x) < 0.0)
        np.testing.assert_allclose(good.error(float(t), x), e, atol=1e-9)
        bad = barrier_of_error(e, a1, thr - 0.02)[0]
        assert bad.max() >= 0.0
        # the face centres are where C(t) pokes out
        k = int(np.argmax(bad))
        assert np.count_nonzero(np.abs(e[k]) > 1e-12) == 1


@pytest.mark.parametrize(
    ("n", "a1", "a2"), [(2, 2.0, 2.0), (3, 2.0, 2.0), (2, 5.0, 4.0), (4, 3.0, 2.0)]
)
@pytest.mark.parametrize("frac", [0.0, 0.25, 0.6])
def test_inner_box_radius(n, a1, a2, frac):
    bmax = 1.0 - math.log(n) / a1
    level = frac * bmax
    rho = inner_box_radius(a1, a2, n, level=level)
    assert 0.0 < rho < 1.0
    corners = corner_points(np.full(n, -rho), np.full(n, rho))
    b = barrier_of_error(corners, a1, a2)[0]
    assert b.min() >= level - 1e-12
    assert b.min() == pytest.approx(level, abs=1e-9)  # the largest such radius: tight
    bigger = corner_points(np.full(n, -rho * (1 + 1e-6)), np.full(n, rho * (1 + 1e-6)))
    assert barrier_of_error(bigger, a1, a2)[0].max() < level
    # the corners are the minimum over the whole cube
    g = np.linspace(-rho, rho, 9 if n <= 3 else 5)
    cube = np.stack(np.meshgrid(*[g] * n, indexing="ij"), -1).reshape(-1, n)
    assert barrier_of_error(cube, a1, a2)[0].min() >= level - 1e-12
    with pytest.raises(ValueError, match="is not below the maximum of b"):
        inner_box_radius(a1, a2, n, level=bmax)


@settings(max_examples=60)
@given(
    n=st.integers(2, 4),
    a1=st.floats(1.5, 12.0),
    extra=st.floats(0.01, 3.0),
    frac=st.floats(0.0, 0.95),
)
def test_inner_box_radius_property(n, a1, extra, frac):
    a1 = max(a1, math.log(n) + 0.2)
    a2 = min_a2(a1, n) + extra
    validate_parameters(a1, a2, n)
    level = frac * (1.0 - math.log(n) / a1)
    rho = inner_box_radius(a1, a2, n, level)
    corner = np.full((1, n), rho)
    assert barrier_of_error(corner, a1, a2)[0][0] >= level - 1e-12
    assert barrier_of_error(corner * (1 + 1e-7) + 1e-12, a1, a2)[0][0] < level
