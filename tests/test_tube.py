"""Tubes: representation, certificate soundness, synthesis (dense-grid checks throughout)."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline
from strategies import (
    assert_certificate_sound,
    default_spec,
    dense_check,
    dense_margins,
    feasible_specs,
    unsafe_position,
)

from sttcbf_gym.barrier import STTBarrier, inner_box_radius
from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox
from sttcbf_gym.tube import InfeasibleSpecError, Tube, TubeCertificate, certify, synthesize_tube

DEG = 3
X2 = Box([0, 0], [5, 5])
S2 = Box([0, 0], [1, 1])
T2 = Box([4, 4], [5, 5])


def clamped_knots(t_c: float, K: int) -> np.ndarray:
    return np.concatenate([[0.0] * DEG, np.linspace(0.0, t_c, K + 1), [t_c] * DEG])


def greville(knots: np.ndarray) -> np.ndarray:
    M = len(knots) - DEG - 1
    return np.array([knots[k + 1 : k + DEG + 1].mean() for k in range(M)])


@pytest.fixture(scope="module")
def default_tubes() -> dict[str, Tube]:
    spec = default_spec()
    return {
        "plain": synthesize_tube(spec, max_rate=1.2),
        "x0": synthesize_tube(spec, x0=[0.5, 0.5], max_rate=1.2),
        "x0_edge": synthesize_tube(spec, x0=[0.9995, 0.2], max_rate=1.2),
        "accel": synthesize_tube(spec, max_rate=1.5, max_accel=3.0),
        "no_rate": synthesize_tube(spec),
    }


# ------------------------------------------------------------------------------------------
# default spec
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["plain", "x0", "x0_edge", "accel", "no_rate"])
def test_default_spec_dense(default_tubes, name):
    tube = default_tubes[name]
    x0 = {"x0": np.array([0.5, 0.5]), "x0_edge": np.array([0.9995, 0.2])}.get(name)
    rep = dense_check(tube, x0=x0)
    assert rep.n_times >= 10_000
    assert tube.spec == default_spec()
    # the knot vector is clamped cubic with simple, uniform interior knots (C^2)
    k = tube.knots
    assert np.all(k[:4] == 0.0) and np.all(k[-4:] == 8.0)
    inner = np.diff(k[3:-3])
    assert np.all(inner > 0) and np.allclose(inner, inner[0])
    assert tube.coef.shape == (len(k) - DEG - 1, 4)


def test_default_spec_x0_relaxes_only_the_start(default_tubes):
    tube = default_tubes["x0_edge"]
    cert = tube.certificate
    # x0 within 5e-4 of S's right edge: the tube starts narrow (<= 2 * 5e-4 / (1 - rho))
    assert cert.min_width < cert.declared_min_width
    assert not cert.certified
    y = tube.evaluate(np.linspace(2.0, 8.0, 2001), order=0)[0]
    assert (y[:, 2:] - y[:, :2]).min() >= tube.min_width - 1e-9  # full width later on


@pytest.mark.parametrize("a1_a2", [(2.0, 2.0), (3.0, 3.0)])
def test_x0_awareness_random_initial_states(a1_a2):
    a1, a2 = a1_a2
    spec = default_spec()
    rng = np.random.default_rng(11)
    pts = [rng.uniform(0.02, 0.98, 2) for _ in range(6)]
    # within 1e-3 of an edge or a corner of S
    for _ in range(6):
        p = rng.uniform(0.0, 1.0, 2)
        i = int(rng.integers(2))
        p[i] = rng.choice([rng.uniform(1e-6, 1e-3), 1.0 - rng.uniform(1e-6, 1e-3)])
        pts.append(p)
    pts += [np.array([1e-4, 1e-4]), np.array([1 - 1e-4, 1e-4]), np.array([1 - 1e-6, 0.5])]
    n = 2
    bmax = 1.0 - math.log(n) / a1
    for x0 in pts:
        for kw in ({"max_rate": 1.2}, {"max_rate": 1.5, "max_accel": 3.0}):
            tube = synthesize_tube(spec, x0=x0, a1=a1, a2=a2, **kw)
            b0 = float(STTBarrier(tube, a1, a2).value(0.0, x0))
            assert b0 > 0.0, (x0, kw, b0)
            assert b0 >= 0.25 * bmax - 1e-9, (x0, kw, b0)
            dense_check(tube, x0=x0)
    # initial_barrier is honoured too
    x0 = np.array([0.97, 0.05])
    tube = synthesize_tube(spec, x0=x0, max_rate=1.2, initial_barrier=0.6)
    assert float(STTBarrier(tube).value(0.0, x0)) >= 0.6 * (1 - math.log(2) / 2) - 1e-9


def test_x0_closer_to_edge_than_lp_guard_is_reported():
    """Limitation: the LP keeps a 1e-7 guard inside every constraint, so an x0 within about
    1e-7 of S's edge cannot be served; the error says so (rather than a wrong tube)."""
    with pytest.raises(InfeasibleSpecError, match="x0 is too close to the edge"):
        synthesize_tube(default_spec(), x0=[1 - 1e-9, 0.5], max_rate=1.2)


def test_x0_edge_of_S_has_negative_barrier_without_x0(default_tubes):
    """docs/theory.md §3.4: x(0) in S is not enough; a state near S's edge has b(0, x) < 0 on a
    tube synthesized without x0 (which is why x0-awareness exists)."""
    tube = default_tubes["plain"]
    bar = STTBarrier(tube)
    gL, gU = tube.gamma(0.0)
    near = np.array([gU[0] - 1e-3, 0.5 * (gL[1] + gU[1])])
    assert S2.contains(near)
    assert float(bar.value(0.0, near)) < 0.0


# ------------------------------------------------------------------------------------------
# representation: evaluate / evaluate_scalar / scipy agree; C^2 across knots
# ------------------------------------------------------------------------------------------
def random_tube(rng, n: int, K: int, t_c: float, spec: Spec | None = None) -> Tube:
    if spec is None:
        X = Box(np.full(n, -20.0), np.full(n, 20.0))
        spec = Spec.ptras(
            X, Box(np.full(n, -1.0), np.ones(n)), Box(np.ones(n), np.full(n, 2.0)), t_c
        )
    M = K + DEG
    c = np.cumsum(rng.normal(0.0, 0.7, size=(M, n)), axis=0)
    r = 0.3 + np.abs(rng.normal(0.0, 0.5, size=(M, n)))
    return Tube(spec, clamped_knots(t_c, K), np.concatenate([c - r, c + r], axis=1))


def all_tubes(default_tubes):
    rng = np.random.default_rng(5)
    out = list(default_tubes.values())
    out += [random_tube(rng, 2, 7, 3.0), random_tube(rng, 3, 20, 11.0), random_tube(rng, 3, 1, 2.0)]
    return out


def test_evaluate_matches_scipy_and_scalar(default_tubes):
    for tube in all_tubes(default_tubes):
        ref = BSpline(tube.knots, tube.coef, DEG)
        rng = np.random.default_rng(0)
        t = np.concatenate(
            [
                rng.uniform(0, tube.t_c, 400),
                tube.knots[DEG:-DEG],
                [0.0, tube.t_c, 1e-14, tube.t_c - 1e-14],
            ]
        )
        vals = tube.evaluate(t, order=2)
        assert len(vals) == 3 and vals[0].shape == (t.size, 2 * tube.n)
        scale = 1.0 + np.abs(tube.coef).max()
        # agreement to 1e-12 relative to each derivative's magnitude
        mags = [1.0 + np.abs(ref(t, nu=nu)).max() for nu in range(3)]
        for nu in range(3):
            np.testing.assert_allclose(vals[nu], ref(t, nu=nu), rtol=0, atol=1e-12 * mags[nu])
        for k, tk in enumerate(t):
            s = tube.evaluate_scalar(float(tk))
            for nu in range(3):
                np.testing.assert_allclose(s[nu], vals[nu][k], rtol=0, atol=1e-12 * mags[nu])
        assert len(tube.evaluate(t, order=0)) == 1 and len(tube.evaluate(t, order=1)) == 2
        # batch shape is preserved
        tt = t[:12].reshape(3, 4)
        assert tube.evaluate(tt)[2].shape == (3, 4, 2 * tube.n)
        # gamma and center_radius views
        gL, gU = tube.gamma(t)
        np.testing.assert_array_equal(np.concatenate([gL, gU], axis=-1), vals[0])
        c, r, _, _, _, rdd = tube.center_radius(t, order=2)
        n = tube.n
        np.testing.assert_allclose(c, 0.5 * (vals[0][:, n:] + vals[0][:, :n]), atol=1e-15 * scale)
        np.testing.assert_allclose(r, 0.5 * (vals[0][:, n:] - vals[0][:, :n]), atol=1e-15 * scale)
        np.testing.assert_allclose(rdd, 0.5 * (vals[2][:, n:] - vals[2][:, :n]), atol=1e-14 * scale)
        assert tube.center_radius(t, order=0)[2:] == (None,) * 4


def test_evaluate_outside_horizon_holds_end_values(default_tubes):
    for tube in all_tubes(default_tubes):
        ref = BSpline(tube.knots, tube.coef, DEG)
        for t, end in (
            (-1.0, 0.0),
            (-1e-9, 0.0),
            (tube.t_c + 1e-9, tube.t_c),
            (tube.t_c + 5.0, tube.t_c),
        ):
            y, yd, ydd = tube.evaluate(np.array([t]), order=2)
            np.testing.assert_allclose(y[0], ref(end), atol=1e-12 * (1 + np.abs(tube.coef).max()))
            assert np.all(yd == 0.0) and np.all(ydd == 0.0)
            s = tube.evaluate_scalar(t)
            np.testing.assert_allclose(s[0], y[0], atol=1e-12 * (1 + np.abs(tube.coef).max()))
            assert np.all(s[1] == 0.0) and np.all(s[2] == 0.0)
        # at the ends themselves, derivatives are the spline's one-sided ones
        for t in (0.0, tube.t_c):
            y, yd, ydd = tube.evaluate(np.array([t]))
            np.testing.assert_allclose(
                yd[0], ref(t, nu=1), atol=1e-9 * (1 + np.abs(tube.coef).max())
            )


def test_c2_continuity_across_knots(default_tubes):
    for tube in all_tubes(default_tubes):
        taus = tube.knots[DEG + 1 : -DEG - 1]  # interior knots
        if taus.size == 0:
            continue
        d = 1e-7
        left = tube.evaluate(taus - d, order=2)
        right = tube.evaluate(taus + d, order=2)
        ref = BSpline(tube.knots, tube.coef, DEG)
        d3 = np.abs(ref(np.linspace(0, tube.t_c, 4001), nu=3)).max() + 1.0
        d2 = np.abs(ref(np.linspace(0, tube.t_c, 4001), nu=2)).max() + 1.0
        d1 = np.abs(ref(np.linspace(0, tube.t_c, 4001), nu=1)).max() + 1.0
        np.testing.assert_allclose(left[0], right[0], atol=2 * d * d1 + 1e-12)
        np.testing.assert_allclose(left[1], right[1], atol=2 * d * d2 + 1e-10)
        np.testing.assert_allclose(left[2], right[2], atol=2 * d * d3 + 1e-8)
        # and the scalar path agrees at the knots themselves from both sides
        for tk in taus:
            a = tube.evaluate_scalar(float(tk) - d)
            b = tube.evaluate_scalar(float(tk) + d)
            np.testing.assert_allclose(a[2], b[2], atol=2 * d * d3 + 1e-8)


def test_c2_check_detects_a_double_knot():
    """The continuity check is not vacuous: a double interior knot breaks C^2."""
    rng = np.random.default_rng(1)
    knots = np.array([0, 0, 0, 0, 1, 2, 2, 3, 4, 4, 4, 4], dtype=float)
    coef = rng.normal(size=(len(knots) - 4, 2))
    coef = np.concatenate([coef - 1, coef + 1], axis=1)
    tube = Tube(
        Spec.ptras(Box([-9, -9], [9, 9]), Box([-1, -1], [1, 1]), Box([1, 1], [2, 2]), 4.0),
        knots,
        coef,
    )
    d = 1e-7
    jump = np.abs(tube.evaluate(np.array([2 + d]))[2] - tube.evaluate(np.array([2 - d]))[2]).max()
    assert jump > 1e-3


def test_tube_serialization_round_trip(default_tubes):
    for tube in default_tubes.values():
        d = json.loads(json.dumps(tube.to_dict()))
        back = Tube.from_dict(d)
        t = np.linspace(-1, 9, 777)
        for a, b in zip(tube.evaluate(t), back.evaluate(t), strict=True):
            np.testing.assert_array_equal(a, b)
        assert back.certificate == tube.certificate
        assert back.spec == tube.spec and back.max_rate == tube.max_rate


# ------------------------------------------------------------------------------------------
# certificate soundness on arbitrary (not synthesized) tubes
# ------------------------------------------------------------------------------------------
@st.composite
def random_tube_and_spec(draw):
    n = draw(st.integers(1, 3))
    K = draw(st.integers(1, 14))
    t_c = draw(st.floats(0.5, 10.0))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    ext = 6.0
    X = Box(np.full(n, -ext), np.full(n, ext))
    wins = [ReachWindow(Box(np.full(n, -5.0), np.full(n, 5.0)), 0.0, 0.0)]
    n_w = draw(st.integers(0, 3))
    ts = np.sort(rng.uniform(0.0, t_c, size=2 * n_w))
    for k in range(n_w):
        a, b = ts[2 * k], ts[2 * k + 1]
        if b <= wins[-1].t_end or (k + 1 == n_w):
            continue
        lo = rng.uniform(-4, 0, n)
        wins.append(ReachWindow(Box(lo, lo + rng.uniform(0.5, 4, n)), float(a), float(b)))
    lo = rng.uniform(-4, 0, n)
    wins.append(ReachWindow(Box(lo, lo + rng.uniform(0.5, 4, n)), t_c, t_c))
    unsafe = []
    for _ in range(draw(st.integers(0, 3))):
        lo = rng.uniform(-8, 6, n)
        box = Box(lo, lo + rng.uniform(0.1, 3.0, n))
        if draw(st.booleans()):
            a, b = np.sort(rng.uniform(-1, t_c + 1, 2))
            u = UnsafeBox(box, rng.normal(0, 3.0, n), float(a), float(b))
        else:
            u = UnsafeBox(box)
        if not any(u.meets_during(w.box, w.t_start, w.t_end) for w in wins):
            unsafe.append(u)
    spec = Spec(X, tuple(wins), tuple(unsafe))
    M = K + DEG
    c = np.cumsum(rng.normal(0.0, draw(st.floats(0.05, 1.5)), size=(M, n)), axis=0)
    r = 0.05 + np.abs(rng.normal(0.0, 1.0, size=(M, n)))
    rate = draw(st.none() | st.floats(0.1, 20.0))
    accel = draw(st.none() | st.floats(0.1, 50.0))
    return Tube(
        spec, clamped_knots(t_c, K), np.concatenate([c - r, c + r], axis=1), rate, accel, 0.1
    )


@settings(max_examples=150)
@given(random_tube_and_spec())
def test_certificate_is_sound_on_random_tubes(tube):
    """Whatever the sign of a margin, the certificate never claims more than a dense grid
    shows (convex-hull bounds are lower bounds)."""
    rep = dense_margins(tube, n_t=4001)
    assert_certificate_sound(tube, rep)
    cert = certify(tube)
    assert cert == tube.certificate
    if cert.certified:
        assert rep.inside_X >= 0 and min(rep.unsafe, default=1) >= 0 and min(rep.windows) >= 0


def test_certificate_fields_and_certified_flag(default_tubes):
    cert = default_tubes["plain"].certificate
    assert isinstance(cert, TubeCertificate)
    d = cert.as_dict()
    assert d["certified"] is True and len(d["unsafe"]) == 2 and len(d["windows"]) == 2
    bad = TubeCertificate(1.0, 0.5, (1.0, -1e-12), (0.1,), None, None, 0.2)
    assert not bad.certified
    assert not TubeCertificate(1.0, 0.1, (), (0.1,), None, None, 0.2).certified  # too narrow
    assert not TubeCertificate(1.0, 0.5, (), (0.1,), -1e-9, None, 0.2).certified  # rate
    assert TubeCertificate(0.0, 0.2, (0.0,), (0.0,), 0.0, 0.0, 0.2).certified


# ------------------------------------------------------------------------------------------
# the certificate is sound where sample-only checking (the authors' z3 synthesis) is not
# ------------------------------------------------------------------------------------------
def sampled_check(tube: Tube, times: np.ndarray) -> bool:
    """What a sampled-constraint synthesis checks: tube box (corners and midpoints: the box
    itself) disjoint from every U_j at the sample instants only."""
    n = tube.n
    y = tube.evaluate(times, order=0)[0]
    for u in tube.spec.unsafe:
        lo, hi = unsafe_position(u, times)
        hit = np.all(y[:, :n] < hi, axis=1) & np.all(lo < y[:, n:], axis=1)
        if hit.any():
            return False
    return True


def linear_tube(spec: Spec, K: int, start, end, half: float) -> Tube:
    """Centre moving linearly from start to end (coefficients = f(Greville) reproduce a
    linear f exactly), constant half-width."""
    knots = clamped_knots(spec.t_c, K)
    g = greville(knots)[:, None] / spec.t_c
    c = np.asarray(start) + g * (np.asarray(end) - np.asarray(start))
    return Tube(
        spec, knots, np.concatenate([c - half, c + half], axis=1), max_rate=1.0, min_width=0.05
    )


@pytest.mark.parametrize("kind", ["thin_static", "fast_moving"])
def test_certificate_catches_crossing_between_samples(kind):
    if kind == "thin_static":
        # a small obstacle centred on the tube's path at t = 3 (between Greville points 2, 4)
        spec = Spec.ptras(X2, S2, T2, 8.0, [Box([1.98, 1.98], [2.02, 2.02])])
        tube = linear_tube(spec, 4, [0.5, 0.5], [4.5, 4.5], 0.05)
    else:
        # a standing tube [2,3]^2 and a 0.2-wide box flying through it during t in (2.88, 3.0)
        S = Box([1.5, 1.5], [3.5, 3.5])
        u = UnsafeBox(Box([-1.0, 2.4], [-0.8, 2.6]), [10.0, 0.0], 2.6, 3.2)
        spec = Spec.ptras(X2, S, S, 8.0, [u])
        tube = linear_tube(spec, 4, [2.5, 2.5], [2.5, 2.5], 0.5)
    g = greville(tube.knots)
    assert sampled_check(tube, g)  # fine at every Greville instant (the control points)
    assert sampled_check(tube, np.arange(0.0, 8.0 + 1e-9, 0.35))  # and on the 0.35 s grid
    rep = dense_margins(tube)
    assert rep.unsafe[0] < 0.0  # but it does cross the obstacle
    assert 2.8 < rep.unsafe_worst_t[0] < 3.15
    cert = tube.certificate
    assert cert.unsafe[0] < 0.0 and not cert.certified
    assert cert.unsafe[0] <= rep.unsafe[0]
    assert min(cert.windows) >= 0.0 and cert.inside_X >= 0.0  # only the obstacle is violated


def test_synthesized_tube_sound_between_samples(default_tubes):
    """The certified tube also passes the sampled check (consistency) and, unlike a sampled
    synthesis, keeps a positive clearance on a 10^5-point grid."""
    tube = default_tubes["plain"]
    assert sampled_check(tube, np.arange(0.0, 8.0 + 1e-9, 0.35))
    rep = dense_margins(tube, n_t=100_001)
    assert min(rep.unsafe) >= 0.0


# ------------------------------------------------------------------------------------------
# moving obstacles and waypoints (deterministic)
# ------------------------------------------------------------------------------------------
def test_moving_obstacle_sweeping_start_after_departure():
    spec0 = default_spec()
    # a unit-wide box moving up the column x in [0, 1] from below: it covers S for t in (3.5, 5)
    u = UnsafeBox(Box([0.0, -1.5], [1.0, -0.5]), [0.0, 1.0], 3.0, 8.0)
    spec = Spec.ptras(X2, S2, T2, 8.0, [*spec0.unsafe, u])
    tube = synthesize_tube(spec, max_rate=1.2)
    rep = dense_check(tube)
    assert rep.unsafe[2] >= 0.0


def test_moving_obstacle_crossing_target_before_arrival():
    spec0 = default_spec()
    # moving down the column x in [4, 5]: inside T for t in (1, 3), gone by t = 8
    u = UnsafeBox(Box([4.0, 6.0], [5.0, 7.0]), [0.0, -1.0], 0.0, 7.0)
    spec = Spec.ptras(X2, S2, T2, 8.0, [*spec0.unsafe, u])
    tube = synthesize_tube(spec, max_rate=1.2)
    dense_check(tube)


def test_waypoints_with_interval_windows_and_clearance():
    spec = Spec(
        X2,
        (
            ReachWindow(S2, 0.0, 0.0),
            ReachWindow(Box([0.0, 3.5], [1.5, 5.0]), 3.0, 4.0),
            ReachWindow(Box([3.0, 2.0], [5.0, 3.0]), 7.0, 7.0),
            ReachWindow(T2, 9.0, 10.0),
        ),
        (
            UnsafeBox(Box([1.5, 0.0], [2.5, 2.2])),
            UnsafeBox(Box([2.0, 3.5], [3.0, 4.5]), [0.1, 0], 2, 8),
        ),
    )
    for clearance in (0.0, 0.1):
        tube = synthesize_tube(spec, max_rate=1.5, clearance=clearance)
        rep = dense_check(tube)
        assert min(rep.unsafe) >= clearance - 1e-9


def test_regression_corridor_pinched_by_tie_break():
    """Found by the property test: x0 in S's cell between two obstacles' faces (x = 1.65 and
    x = 1.78, a 0.13-wide column); the side choice broke a tie towards separating *both*
    obstacles along x and pinched the corridor below min_width = 0.14 although separating
    U2 along y leaves plenty of room. Used to raise "the corridor is narrower than min_width"."""
    X = Box([0, 0], [4, 4.5])
    spec = Spec.ptras(
        X,
        Box([1.1, 3.8], [2.1, 4.5]),
        Box([3.1, 0.9], [4, 1.8]),
        5.4,
        [Box([0, 0], [1.65, 2.2]), Box([1.78, 2.97], [3.0, 3.39])],
    )
    for x0 in (None, [1.6, 4.1], [1.63, 4.45]):
        tube = synthesize_tube(spec, x0=x0, max_rate=1.7)
        dense_check(tube, x0=None if x0 is None else np.asarray(x0))


# ------------------------------------------------------------------------------------------
# property test over feasible-by-construction specs
# ------------------------------------------------------------------------------------------
def _synthesize_and_check(case) -> None:
    note(f"spec = {case.spec.to_json()}")
    note(f"max_rate = {case.max_rate}, max_accel = {case.max_accel}, x0 = {case.x0}")
    try:
        tube = synthesize_tube(
            case.spec, x0=case.x0, max_rate=case.max_rate, max_accel=case.max_accel
        )
    except InfeasibleSpecError as exc:  # a bug: the spec is feasible by construction
        raise AssertionError(f"feasible-by-construction spec reported infeasible: {exc}") from exc
    dense_check(tube, x0=case.x0)
    if case.x0 is not None:
        b0 = float(STTBarrier(tube).value(0.0, case.x0))
        assert b0 >= 0.25 * (1.0 - math.log(case.spec.n) / 2.0) - 1e-9


FAST = {"extent": (3.5, 5.0), "rate": (1.2, 2.5), "accel": (2.0, 4.0), "max_windows_3d": 3}


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(feasible_specs(**FAST))
def test_property_feasible_specs(case):
    _synthesize_and_check(case)


@pytest.mark.slow
@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(feasible_specs())
def test_property_feasible_specs_slow(case):
    _synthesize_and_check(case)


def test_point_window_counts_in_the_side_ties():
    """Found by test_property_feasible_specs_slow: the corridor passes the point window
    [2.54, 3.29] x [0, 1] at t = 4.62 through its sliver left of an obstacle above it
    ([2.625, 3.625] x [1, 2]). Both "left of it" and "below it" separate the two there; the
    tie went to "left" (x <= 2.625, most room in X), which leaves the window 0.086 < min_width
    in x, and every knot density then failed ("the corridor is narrower than min_width").
    The ties now count the point window's room (tube._sides)."""
    spec = Spec(
        Box([0, 0], [4, 4]),
        (
            ReachWindow(Box([0, 0], [1, 1]), 0.0, 0.0),
            ReachWindow(Box([2.5390625, 0.0], [3.2890625, 1.0]), 4.62109375, 4.62109375),
            ReachWindow(Box([0, 0], [1, 1]), 9.2421875, 10.2421875),
            ReachWindow(Box([0, 0], [1, 1]), 11.2421875, 12.2421875),
        ),
        (UnsafeBox(Box([0.0, 3.9], [1.0, 4.0])), UnsafeBox(Box([2.625, 1.0], [3.625, 2.0]))),
    )
    tube = synthesize_tube(spec, max_rate=1.0)
    assert tube.info["attempt"] == 0
    dense_check(tube)  # every constraint on a dense grid, the declared min_width included


def test_side_ties_count_what_the_rate_bound_lets_a_window_reach():
    """Found by test_property_feasible_specs_slow: from S = [3, 4] x [0, 1] the corridor
    passes above-right of the obstacle [0, 1]^2 into T = [0, 1] x [1.5, 2.5] (from t = 7.75).
    On the spans before T both "right of it" (x >= 1) and "above it" (y >= 1) separate the
    corridor from it; the tie went to "right" up to three control points before T's first,
    where x <= 1 holds, and the tube cannot leave x >= 1 + min_width that fast at
    |gamma_dot| <= 1 ("the rate bound cannot be met along the corridor" at every density).
    The ties now count the room that the rate bound leaves (tube._resolve_ties)."""
    spec = Spec(
        Box([0, 0], [4, 4]),
        (
            ReachWindow(Box([3, 0], [4, 1]), 0.0, 0.0),
            ReachWindow(Box([0.0, 1.5], [1.0, 2.5]), 7.75, 9.75),
        ),
        (UnsafeBox(Box([0, 0], [1, 1])),),
    )
    tube = synthesize_tube(spec, max_rate=1.0)
    assert tube.info["attempt"] == 0
    dense_check(tube)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(feasible_specs(dims=(3,), max_obstacles=6, max_windows=4))
def test_property_feasible_specs_3d_slow(case):
    _synthesize_and_check(case)


@pytest.mark.parametrize(("v", "phases"), [(1.0, (2.0, 4.0, 6.0)), (0.8, (2.0, 4.0, 5.5))])
def test_default_spec_low_rate_feasible_but_not_synthesized(v, phases):
    """Known incompleteness (reported): the default spec at max_rate = 1.0 and 0.8 has a
    certified tube (built here: obstacle sides fixed on a time line by hand, then the
    module's own LP), yet synthesize_tube raises InfeasibleSpecError below about 0.835 (its
    corridor search times each cell move centre to centre; it was 1.05 before the side ties
    counted the rate bound's reach, and 1.0 passes since). The lower bound for any tube of
    width 0.2 is about 0.64 (see test_infeasible_tiny_rate_names_the_bound). xfails while
    synthesis fails; passes (with a dense check) once it succeeds."""
    from sttcbf_gym import tube as tm

    spec = default_spec()
    K = 48
    b1, b2, b3 = phases
    knots = tm._knots(spec.t_c, K)
    prob = tm._Problem(
        spec, K, knots, tm._span_times(knots, K), K + DEG, 0.2, v, None, 0.0, None, 0.5, 1.25
    )
    M = K + DEG
    lbL = np.tile(spec.X.lower, (M, 1))
    ubU = np.tile(spec.X.upper, (M, 1))
    taus = knots[DEG : DEG + K + 1]
    for s in range(K):
        blk = slice(s, s + DEG + 1)
        b = taus[s + 1]
        if b <= b1 + 1e-12:
            ubU[blk, 0] = np.minimum(ubU[blk, 0], 1.5)  # left of U1
        elif b <= b2 + 1e-12:
            lbL[blk, 1] = np.maximum(lbL[blk, 1], 2.2)  # above U1
        else:
            lbL[blk, 0] = np.maximum(lbL[blk, 0], 2.5)  # right of U1
        if b <= b3 + 1e-12:
            ubU[blk, 1] = np.minimum(ubU[blk, 1], 3.0)  # below U2
        else:
            lbL[blk, 0] = np.maximum(lbL[blk, 0], 3.8)  # right of U2
    coef = tm._solve_lp(prob, lbL, ubU, tm._LPOptions())
    assert coef is not None
    dense_check(Tube(spec, knots, coef, max_rate=v, min_width=0.2))  # a certified tube exists
    try:
        tube = synthesize_tube(spec, max_rate=v)
    except InfeasibleSpecError as exc:
        pytest.xfail(f"synthesize_tube misses a certified tube at max_rate={v}: {exc}")
    dense_check(tube)


# ------------------------------------------------------------------------------------------
# infeasible specs and argument errors
# ------------------------------------------------------------------------------------------
def test_infeasible_tiny_rate_names_the_bound():
    with pytest.raises(InfeasibleSpecError, match=r"under the rate bound \|gamma_dot\| <= 0\.05"):
        synthesize_tube(default_spec(), max_rate=0.05)
    # genuinely infeasible at 0.5 (time >= 2.8 + 5 + 2.4 s > 8 s around the two obstacles)
    with pytest.raises(InfeasibleSpecError, match=r"\|gamma_dot\| <= 0\.5"):
        synthesize_tube(default_spec(), max_rate=0.5)
    # straight-line distance alone: 3 per axis in 1 s at rate 1 is impossible
    with pytest.raises(InfeasibleSpecError, match=r"\|gamma_dot\| <= 1\.0"):
        synthesize_tube(Spec.ptras(X2, S2, T2, 1.0), max_rate=1.0)
    with pytest.raises(InfeasibleSpecError, match=r"\|gamma_ddot\| <= 0\.01"):
        synthesize_tube(default_spec(), max_accel=0.01)


def test_infeasible_wall():
    wall = Spec.ptras(X2, S2, T2, 8.0, [Box([2.0, 0.0], [3.0, 5.0])])
    with pytest.raises(InfeasibleSpecError, match="no collision-free corridor") as exc:
        synthesize_tube(wall, max_rate=1.2)
    assert "unsafe sets: 1" in str(exc.value)
    with pytest.raises(InfeasibleSpecError, match="no collision-free corridor"):
        synthesize_tube(wall)
    # a gap narrower than min_width (0.1 < 0.2)
    gap = Spec.ptras(X2, S2, T2, 8.0, [Box([2, 0], [3, 2.45]), Box([2, 2.55], [3, 5])])
    with pytest.raises(InfeasibleSpecError, match=r"narrower than min_width = 0\.2"):
        synthesize_tube(gap, max_rate=1.2)
    # ... which a narrower tube passes
    tube = synthesize_tube(gap, max_rate=1.2, min_width=0.05)
    dense_check(tube)
    # a moving wall that sweeps across the whole X while the tube must be in the middle
    sweep = UnsafeBox(Box([-1.0, -1.0], [-0.5, 6.0]), [1.0, 0.0], 1.5, 8.0)
    with pytest.raises(InfeasibleSpecError):
        synthesize_tube(Spec.ptras(X2, S2, T2, 8.0, [sweep]), max_rate=1.2)


def test_infeasible_x0_and_min_width():
    spec = default_spec()
    for x0 in ([1.5, 0.5], [1.0, 0.5], [0.0, 0.5], [-1e-9, 0.2]):
        with pytest.raises(InfeasibleSpecError, match="is not strictly inside the initial set"):
            synthesize_tube(spec, x0=x0, max_rate=1.2)
    with pytest.raises(InfeasibleSpecError, match=r"window 0 .* is narrower than min_width = 1\.5"):
        synthesize_tube(spec, min_width=1.5)
    narrow = Spec.ptras(X2, S2, Box([4, 4], [4.1, 5]), 8.0)
    with pytest.raises(InfeasibleSpecError, match=r"window 1 .* is narrower than min_width = 0\.3"):
        synthesize_tube(narrow, min_width=0.3)
    assert issubclass(InfeasibleSpecError, ValueError)


def test_argument_errors():
    spec = default_spec()
    with pytest.raises(TypeError, match="spec must be a Spec"):
        synthesize_tube(spec.to_dict())  # type: ignore[arg-type]
    for kw, pat in (
        ({"max_rate": 0.0}, "max_rate must be a finite positive number"),
        ({"max_rate": math.inf}, "max_rate must be a finite positive number"),
        ({"max_accel": -1.0}, "max_accel must be a finite positive number"),
        ({"clearance": -0.1}, "clearance must be a finite non-negative number"),
        ({"min_width": 0.0}, "min_width must be a finite positive number"),
        ({"initial_barrier": 1.0}, r"initial_barrier must be in \(0, 1\)"),
        ({"x0": [0.5, 0.5, 0.5]}, "x0 must be a finite vector of length 2"),
        ({"x0": [0.5, math.nan]}, "x0 must be a finite vector of length 2"),
        ({"a1": 2.0, "a2": 1.0}, "a2 = 1.0 is too small"),
    ):
        with pytest.raises(ValueError, match=pat):
            synthesize_tube(spec, **kw)


# ------------------------------------------------------------------------------------------
# timing (printed, never asserted)
# ------------------------------------------------------------------------------------------
def ten_obstacle_spec() -> Spec:
    X = Box([0, 0], [10, 10])
    obs = [
        Box([2, 0], [3, 3]),
        Box([2, 4.5], [3, 7]),
        Box([2, 8], [3, 10]),
        Box([4.5, 1.5], [5.5, 4]),
        Box([4.5, 5.5], [5.5, 8.5]),
        Box([7, 0], [8, 2.5]),
        Box([7, 3.5], [8, 6]),
        Box([7, 7], [8, 10]),
        Box([0.5, 3], [1.5, 4]),
        Box([8.8, 6.5], [10, 7.5]),
    ]
    return Spec.ptras(X, Box([0, 0], [1, 1]), Box([9, 9], [10, 10]), 20.0, obs)


def test_synthesis_timing(capsys):
    rows = []
    for name, spec, kw in (
        ("default, max_rate=1.2", default_spec(), {"max_rate": 1.2}),
        ("default, x0, max_rate=1.2", default_spec(), {"max_rate": 1.2, "x0": [0.5, 0.5]}),
        ("10 obstacles, max_rate=1.5", ten_obstacle_spec(), {"max_rate": 1.5}),
    ):
        synthesize_tube(spec, **kw)  # warm-up
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            tube = synthesize_tube(spec, **kw)
            ts.append(1e3 * (time.perf_counter() - t0))
        dense_check(tube, x0=kw.get("x0"))
        rows.append(f"{name}: {min(ts):.1f} ms (best of 3; n_spans={tube.info['n_spans']})")
    with capsys.disabled():
        print("\nsynthesis timing: " + "; ".join(rows))


def test_inner_box_radius_used_for_x0_matches_barrier():
    # the x0 condition |e_i(0)| <= rho0 with rho0 = inner_box_radius(level) gives b >= level
    rho = inner_box_radius(2.0, 2.0, 2, level=0.25 * (1 - math.log(2) / 2))
    tube = synthesize_tube(default_spec(), x0=[0.999, 0.999], max_rate=1.2)
    c, r = tube.center_radius(0.0, order=0)[:2]
    e = (np.array([0.999, 0.999]) - c) / r
    assert np.all(np.abs(e) <= rho + 1e-6)
