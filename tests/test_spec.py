"""Spec, Box, ReachWindow, UnsafeBox: validation messages, JSON, moving-obstacle geometry."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import default_spec, feasible_specs, unsafe_position

from sttcbf_gym.spec import Box, ReachWindow, Spec, SpecError, UnsafeBox

X2 = Box([0, 0], [5, 5])
S2 = Box([0, 0], [1, 1])
T2 = Box([4, 4], [5, 5])


def windows(*items):
    return tuple(ReachWindow(Box(lo, hi), a, b) for lo, hi, a, b in items)


# ------------------------------------------------------------------------------------------
# Box
# ------------------------------------------------------------------------------------------
def test_box_basics():
    b = Box([0, 1], [2, 4])
    assert b.n == 2
    np.testing.assert_array_equal(b.center, [1.0, 2.5])
    np.testing.assert_array_equal(b.size, [2.0, 3.0])
    assert b.contains([0, 1]) and b.contains([2, 4]) and not b.contains([2.0001, 2])
    assert b.contains(np.array([[1, 2], [0.5, 3.9]]))
    assert not b.contains(np.array([[1, 2], [0.5, 4.1]]))
    assert b.contains([2.05, 2], tol=0.1)
    assert Box([0, 1], [2, 4]).contains_box(Box([0, 1], [1, 2]))
    assert not Box([0, 1], [2, 4]).contains_box(Box([-0.1, 1], [1, 2]))
    # touching faces is not an overlap; any interior intersection is
    assert not b.overlaps(Box([2, 1], [3, 4]))
    assert b.overlaps(Box([1.999, 3.999], [3, 5]))
    assert not b.overlaps(Box([1, 4], [3, 5]))
    assert b.shifted([1, -1]) == Box([1, 0], [3, 3])
    assert b == Box(np.array([0.0, 1.0]), (2, 4)) and hash(b) == hash(Box([0, 1], [2, 4]))
    assert b != Box([0, 1], [2, 4.5])
    with pytest.raises((ValueError, TypeError, AttributeError)):
        b.lower[0] = 5.0  # read-only arrays: a frozen box cannot be mutated in place


@pytest.mark.parametrize(
    ("lo", "hi", "pattern"),
    [
        ([0, 1], [1, 1], r"malformed box: lower\[1\] = 1.0 is not below upper\[1\] = 1.0"),
        ([2, 0], [1, 1], r"malformed box: lower\[0\] = 2.0 is not below upper\[0\] = 1.0"),
        ([0, math.nan], [1, 1], r"box lower corner must be finite, got \[0.0, nan\]"),
        ([0, 0], [1, math.inf], r"box upper corner must be finite"),
        ([0, 0], [1, 1, 1], r"box upper corner must have 2 entries, got 3"),
        ([], [], r"box lower corner must be a non-empty 1-D vector, got shape \(0,\)"),
        ([[0, 0]], [[1, 1]], r"must be a non-empty 1-D vector, got shape \(1, 2\)"),
    ],
)
def test_box_errors(lo, hi, pattern):
    with pytest.raises(SpecError, match=pattern):
        Box(lo, hi)


def test_spec_error_is_value_error():
    assert issubclass(SpecError, ValueError)


# ------------------------------------------------------------------------------------------
# windows and spec validation
# ------------------------------------------------------------------------------------------
def test_reach_window_errors():
    with pytest.raises(SpecError, match="reach window box must be a Box, got list"):
        ReachWindow([0, 1], 0.0, 0.0)  # type: ignore[arg-type]
    with pytest.raises(SpecError, match=r"reach window starts at negative time -1\.0"):
        ReachWindow(S2, -1.0, 0.0)
    with pytest.raises(SpecError, match=r"reach window ends at 1\.0 before it starts at 2\.0"):
        ReachWindow(S2, 2.0, 1.0)
    with pytest.raises(SpecError, match="window t_start must be finite"):
        ReachWindow(S2, math.nan, 1.0)
    with pytest.raises(SpecError, match="window t_end must be finite"):
        ReachWindow(S2, 0.0, math.inf)


def test_unsafe_box_errors():
    with pytest.raises(SpecError, match="unsafe set box must be a Box"):
        UnsafeBox((0, 1))  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="unsafe set velocity must have 2 entries, got 3"):
        UnsafeBox(S2, [1, 0, 0])
    with pytest.raises(SpecError, match="unsafe set velocity must be finite"):
        UnsafeBox(S2, [math.nan, 0])
    with pytest.raises(SpecError, match=r"unsafe set motion ends at 1\.0 before it starts at 2\.0"):
        UnsafeBox(S2, [1, 0], 2.0, 1.0)
    with pytest.raises(SpecError, match="unsafe set t_start must be finite"):
        UnsafeBox(S2, [1, 0], math.nan, 1.0)
    u = UnsafeBox(S2)
    assert u.is_static and np.array_equal(u.velocity, [0.0, 0.0])
    assert UnsafeBox(S2, [1, 0], 2.0, 2.0).is_static
    assert not UnsafeBox(S2, [1, 0], 2.0, 3.0).is_static


@pytest.mark.parametrize(
    ("build", "pattern"),
    [
        (
            lambda: Spec([0, 5], windows(([0, 0], [1, 1], 0, 0), ([4, 4], [5, 5], 8, 8))),
            "state space X must be a Box, got list",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0, 0))),
            "a spec needs at least two reach windows .* got 1",
        ),
        (
            lambda: Spec(X2, (ReachWindow(S2, 0, 0), (T2, 8, 8))),
            "window 1 must be a ReachWindow, got tuple",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0, 0), ([4, 4, 4], [5, 5, 5], 8, 8))),
            "window 1 has dimension 3, X has 2",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0, 0), ([4, 4], [5.5, 5], 8, 8))),
            r"window 1 Box\(lower=\[4.0, 4.0\], upper=\[5.5, 5.0\]\) is not inside X",
        ),
        (
            lambda: Spec(X2, windows(([-1, 0], [1, 1], 0, 0), ([4, 4], [5, 5], 8, 8))),
            "window 0 .* is not inside X",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0.5, 0.5), ([4, 4], [5, 5], 8, 8))),
            r"the first window \(initial set\) must start at t = 0, got 0.5",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0, 2), ([4, 4], [5, 5], 2, 8))),
            "window times must increase: window 1 starts at 2.0, not after window 0 ends at 2.0",
        ),
        (
            lambda: Spec(
                X2, windows(([0, 0], [1, 1], 0, 0), ([2, 2], [3, 3], 5, 5), ([4, 4], [5, 5], 4, 8))
            ),
            "window times must increase: window 2 starts at 4.0, not after window 1 ends at 5.0",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0, 0), ([4, 4], [5, 5], 0, 0))),
            "window times must increase",
        ),
        (
            lambda: Spec(X2, windows(([0, 0], [1, 1], 0, 0), ([4, 4], [5, 5], 8, 8)), (S2,)),
            "unsafe set 0 must be an UnsafeBox, got Box",
        ),
        (
            lambda: Spec(
                X2,
                windows(([0, 0], [1, 1], 0, 0), ([4, 4], [5, 5], 8, 8)),
                (UnsafeBox(Box([1, 1, 1], [2, 2, 2])),),
            ),
            "unsafe set 0 has dimension 3, X has 2",
        ),
        (
            lambda: Spec.ptras(X2, S2, T2, 8.0, [Box([2, 2], [3, 3]), Box([0.5, 0.5], [2, 2])]),
            r"window 0 Box\(lower=\[0.0, 0.0\], upper=\[1.0, 1.0\]\) intersects unsafe set 1 "
            r"during \[0.0, 0.0\]",
        ),
        (
            lambda: Spec.ptras(X2, S2, T2, 8.0, [Box([4.5, 4.5], [6, 6])]),
            r"window 1 .* intersects unsafe set 0 during \[8.0, 8.0\]",
        ),
        (lambda: Spec.ptras(X2, S2, T2, 0.0), r"prescribed time t_c must be > 0, got 0.0"),
        (lambda: Spec.ptras(X2, S2, T2, -3.0), r"prescribed time t_c must be > 0, got -3.0"),
        (lambda: Spec.ptras(X2, S2, T2, math.nan), "t_c must be finite, got nan"),
    ],
)
def test_spec_validation_messages(build, pattern):
    with pytest.raises(SpecError, match=pattern):
        build()


def test_unsafe_touching_window_face_is_allowed():
    Spec.ptras(X2, S2, T2, 8.0, [Box([1, 0], [2, 1]), Box([3, 4], [4, 5])])
    with pytest.raises(SpecError, match="intersects unsafe set 0"):
        Spec.ptras(X2, S2, T2, 8.0, [Box([0.999, 0], [2, 1])])


def _interval_spec(unsafe):
    """S on [0,0], waypoint W = [2,3]^2 on [3, 5], T on [8, 8]."""
    return Spec(
        X2,
        windows(([0, 0], [1, 1], 0, 0), ([2, 2], [3, 3], 3, 5), ([4, 4], [5, 5], 8, 8)),
        unsafe,
    )


def test_moving_unsafe_meets_window_only_mid_window():
    W = Box([2, 2], [3, 3])

    # a 0.5-wide box crossing W from left to right at speed 2: x(t) = [2 (t - ts), 2 (t - ts)
    # + 0.5], inside W's x-range for t - ts in (0.75, 1.5). With ts = 3: on (3.75, 4.5), so it
    # is clear of W at both ends of W's interval [3, 5] and inside it mid-window.
    def crossing(ts: float) -> UnsafeBox:
        return UnsafeBox(Box([0.0, 2.25], [0.5, 2.75]), [2.0, 0.0], ts, 20.0)

    u = crossing(3.0)
    assert not u.at(3.0).overlaps(W) and not u.at(5.0).overlaps(W) and u.at(4.0).overlaps(W)
    with pytest.raises(SpecError, match=r"window 1 .* intersects unsafe set 0 during \[3.0, 5.0\]"):
        _interval_spec([u])
    # the same motion passing just before the window opens (leaves W at t = 2.99) ...
    early = crossing(2.99 - 1.5)
    assert early.at(2.9).overlaps(W) and not early.at(3.0).overlaps(W)
    _interval_spec([early])  # no error
    # ... and just after it closes (enters W at t = 5.01)
    late = crossing(5.01 - 0.75)
    assert late.at(5.2).overlaps(W) and not late.at(5.0).overlaps(W)
    _interval_spec([late])
    # touching W's face exactly when it closes (t = 5) or opens (t = 3) is not an overlap
    _interval_spec([crossing(5.0 - 0.75)])
    _interval_spec([crossing(3.0 - 1.5)])
    with pytest.raises(SpecError, match="window 1"):
        _interval_spec([crossing(5.0 - 0.75 - 2.0**-20)])
    # a moving box that parks inside W before it opens
    parked = UnsafeBox(Box([0.0, 2.4], [0.2, 2.6]), [1.0, 0.0], 0.0, 2.5)
    with pytest.raises(SpecError, match=r"window 1 .* intersects unsafe set 0"):
        _interval_spec([parked])
    # a box moving diagonally: [t - 2, t - 1.5]^2 meets W for t in (3.5, 5), nothing else
    diag = UnsafeBox(Box([-2.0, -2.0], [-1.5, -1.5]), [1.0, 1.0], 0.0, 100.0)
    with pytest.raises(SpecError, match=r"window 1 .* intersects unsafe set 0"):
        _interval_spec([diag])


def test_moving_unsafe_point_window():
    # x(t) = [t, t + 1] for t >= 2 in T's y-range: inside T = [4,5]^2 exactly for t in (3, 5)
    u = UnsafeBox(Box([2.0, 4.25], [3.0, 4.75]), [1.0, 0.0], 2.0, 100.0)
    assert u.meets_during(T2, 3.5, 4.5) and not u.meets_during(T2, 5.0, 9.0)
    for t_c in (4.0, 4.5, 3.25):
        with pytest.raises(SpecError, match="window 1"):
            Spec.ptras(X2, S2, T2, t_c, [u])
    for t_c in (3.0, 5.0, 8.0):
        Spec.ptras(X2, S2, T2, t_c, [u])  # touching at t_c = 3 or 5, or not there at all


# ------------------------------------------------------------------------------------------
# views
# ------------------------------------------------------------------------------------------
def test_spec_views(default_spec):
    spec = default_spec
    assert spec.n == 2 and spec.t_c == 8.0
    assert spec.initial_set == S2 and spec.target_set == T2
    assert spec.unsafe_at(3.0) == [Box([1.5, 0.0], [2.5, 2.2]), Box([2.8, 3.0], [3.8, 5.0])]
    assert spec.in_unsafe([2.0, 1.0], 0.0) and not spec.in_unsafe([2.5, 1.0], 0.0)
    assert spec.clearance([2.0, 1.0], 0.0) == 0.0
    assert spec.clearance([0.5, 2.2], 0.0) == pytest.approx(1.0)
    assert spec.clearance([2.6, 2.7], 0.0) == pytest.approx(math.hypot(0.2, 0.3))
    assert Spec.ptras(X2, S2, T2, 8.0).clearance([1, 1], 0.0) == math.inf
    m = Spec.ptras(X2, S2, T2, 8.0, [UnsafeBox(Box([2, 2], [3, 3]), [0.5, 0.0], 1.0, 3.0)])
    assert m.in_unsafe([3.5, 2.5], 3.0) and not m.in_unsafe([3.5, 2.5], 1.0)
    assert m.clearance([4.5, 2.5], 10.0) == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------
# JSON
# ------------------------------------------------------------------------------------------
def test_json_round_trip_default_and_moving(default_spec):
    for spec in (
        default_spec,
        _interval_spec([UnsafeBox(Box([0.0, 2.4], [0.2, 2.6]), [2.0, 0.0], 0.5, 0.9)]),
        Spec.ptras(
            Box([0, 0, 0], [1e-3, 7.1, 1 / 3]),
            Box([0, 0, 0], [1e-4, 1, 0.1]),
            Box([0, 6, 0.2], [1e-3, 7.1, 1 / 3]),
            math.pi,
            [UnsafeBox(Box([0, 3, 0], [1e-3, 4, 1 / 3]), [0.1, -1 / 7, 0.0], 0.1, 0.9)],
        ),
    ):
        text = spec.to_json()
        back = Spec.from_json(text)
        assert back == spec and hash(back) == hash(spec)
        assert back.to_json() == text
        assert json.loads(text)["unsafe"] == [u.to_dict() for u in spec.unsafe]
        for u, v in zip(back.unsafe, spec.unsafe, strict=True):
            np.testing.assert_array_equal(u.velocity, v.velocity)
    assert Spec.from_json(default_spec.to_json(indent=2)) == default_spec


def test_json_equality_detects_changes(default_spec):
    d = default_spec.to_dict()
    d["unsafe"][1]["velocity"] = [0.0, 1e-12]
    other = Spec.from_dict(d)
    assert other != default_spec
    d2 = default_spec.to_dict()
    d2["windows"][1]["t_end"] = 8.5
    assert Spec.from_dict(d2) != default_spec
    assert default_spec != "not a spec"


def test_from_dict_errors_and_defaults():
    d = default_spec().to_dict()
    del d["windows"]
    with pytest.raises(SpecError, match="spec dictionary is missing key 'windows'"):
        Spec.from_dict(d)
    d = default_spec().to_dict()
    for u in d["unsafe"]:
        del u["velocity"], u["t_start"], u["t_end"]
    assert Spec.from_dict(d) == default_spec()  # static by default
    d = default_spec().to_dict()
    d.pop("unsafe")
    assert Spec.from_dict(d) == Spec.ptras(X2, S2, T2, 8.0)
    d = default_spec().to_dict()
    d["windows"][1]["box"]["upper"] = [5.0, float("nan")]
    with pytest.raises(SpecError, match="must be finite"):
        Spec.from_dict(d)


@settings(max_examples=40)
@given(feasible_specs(max_obstacles=4))
def test_json_round_trip_random(case):
    spec = case.spec
    back = Spec.from_json(spec.to_json())
    assert back == spec
    assert back.to_dict() == spec.to_dict()


# ------------------------------------------------------------------------------------------
# UnsafeBox geometry against brute-force dense sampling (hypothesis)
# ------------------------------------------------------------------------------------------
# Coordinates on the lattice Z/4, velocities in Z/2 with |v| <= 2, times in Z/4: every
# endpoint of an overlap interval is then in Z/24, so a non-empty open overlap interval is
# at least 1/24 long and sampling at the odd multiples of 1/480 cannot miss it (nor land on an
# endpoint, where rounding could fake a touch as an overlap).
q4 = st.integers(-16, 16).map(lambda k: k / 4)
pos4 = st.integers(1, 8).map(lambda k: k / 4)
vel2 = st.integers(-4, 4).map(lambda k: k / 2)
time4 = st.integers(0, 24).map(lambda k: k / 4)


@st.composite
def moving_and_other(draw, n=None):
    n = draw(st.integers(1, 3)) if n is None else n
    lo = np.array([draw(q4) for _ in range(n)])
    size = np.array([draw(pos4) for _ in range(n)])
    v = np.array([draw(vel2) for _ in range(n)])
    ts = draw(time4)
    te = draw(time4.filter(lambda x: x >= ts))
    olo = np.array([draw(q4) for _ in range(n)])
    osize = np.array([draw(pos4) for _ in range(n)])
    t0 = draw(time4)
    t1 = draw(time4.filter(lambda x: x >= t0))
    return UnsafeBox(Box(lo, lo + size), v, ts, te), Box(olo, olo + osize), t0, t1


def brute_meets(u: UnsafeBox, other: Box, t0: float, t1: float) -> bool:
    if t1 == t0:
        ts = np.array([t0])
    else:
        k = np.arange(round((t1 - t0) * 240))
        ts = np.concatenate([[t0, t1], t0 + (2 * k + 1) / 480.0])
    lo, hi = unsafe_position(u, ts)
    hit = np.all(lo < other.upper, axis=1) & np.all(other.lower < hi, axis=1)
    return bool(hit.any())


@settings(max_examples=400)
@given(moving_and_other())
def test_meets_during_matches_brute_force(data):
    u, other, t0, t1 = data
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = u.meets_during(other, t0, t1)
    assert got == brute_meets(u, other, t0, t1)


@settings(max_examples=200)
@given(moving_and_other(), st.floats(-3.0, 10.0))
def test_at_and_offset_match_definition(data, t):
    u, _, _, _ = data
    lo, hi = unsafe_position(u, np.array(t))
    np.testing.assert_allclose(u.at(t).lower, lo, atol=1e-12)
    np.testing.assert_allclose(u.at(t).upper, hi, atol=1e-12)
    np.testing.assert_allclose(u.offset(t), lo - u.box.lower, atol=1e-12)
    tt = np.array([[t, t + 1.0], [t - 2.0, 0.0]])
    assert u.offset(tt).shape == (2, 2, u.box.n)
    np.testing.assert_allclose(u.offset(tt), unsafe_position(u, tt)[0] - u.box.lower, atol=1e-12)


@settings(max_examples=200)
@given(moving_and_other(), st.floats(-2.0, 8.0), st.floats(0.0, 6.0))
def test_swept_is_exact_bounding_box(data, t0, dur):
    u, _, _, _ = data
    t1 = t0 + dur
    lo, hi = u.swept(t0, t1)
    ts = np.concatenate([np.linspace(t0, t1, 2001), [u.t_start, u.t_end]])
    ts = ts[(ts >= t0) & (ts <= t1)]
    blo, bhi = unsafe_position(u, ts)
    np.testing.assert_allclose(lo, blo.min(axis=0), atol=1e-12)
    np.testing.assert_allclose(hi, bhi.max(axis=0), atol=1e-12)


def test_meets_during_examples():
    u = UnsafeBox(Box([0.0], [1.0]), [1.0], 0.0, 10.0)  # [t, t + 1] for t in [0, 10]
    assert u.meets_during(Box([5.0], [6.0]), 0.0, 10.0)
    assert not u.meets_during(Box([5.0], [6.0]), 0.0, 4.0)  # touches at t = 4 only
    assert u.meets_during(Box([5.0], [6.0]), 0.0, 4.001)
    assert not u.meets_during(Box([5.0], [6.0]), 6.0, 9.0)  # touches at t = 6 only
    assert u.meets_during(Box([5.0], [6.0]), 5.5, 5.5)  # degenerate interval: at(5.5)
    assert not u.meets_during(Box([11.5], [12.0]), 0.0, 50.0)  # stops at [10, 11]
    assert u.meets_during(Box([10.5], [12.0]), 20.0, 30.0)  # parked there afterwards
    still = UnsafeBox(Box([0.0], [1.0]), [1.0], 3.0, 3.0)  # zero-length motion: static
    assert not still.meets_during(Box([2.0], [3.0]), 0.0, 10.0)


def test_meets_during_tiny_velocity_no_overflow_warning():
    """A subnormal velocity must not raise 'overflow in divide' warnings (pytest -W error)."""
    u = UnsafeBox(Box([0.0, 0.0], [1.0, 1.0]), [1e-310, 0.0], 0.0, 5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not u.meets_during(Box([2.0, 0.0], [3.0, 1.0]), 0.0, 5.0)
        assert u.meets_during(Box([0.5, 0.0], [3.0, 1.0]), 0.0, 5.0)
