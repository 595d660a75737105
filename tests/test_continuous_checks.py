"""The spec on the continuous trajectory, validated starts and disturbance modes (issue 12).

Regression tests for findings 4 (starts outside C(0)), 5 (a missed window with cost 0),
7 (an unsafe corner cut between control instants with cost 0) and 8 (success that
disagrees with the spec), unit tests of the between-instant check against dense sampling
(an independent reference), vector-vs-single equivalence of the new checks, and the
"worst" and callable disturbances.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from strategies import feasible_specs, unsafe_position

from sttcbf_gym.envs.motion_check import check_motion, chord_meets_moving_box
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv
from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox
from sttcbf_gym.tube import synthesize_tube


# --------------------------------------------------------------------------------------------
# the between-instant check against dense sampling
# --------------------------------------------------------------------------------------------
def _dense_verdict(f, t0, t1, X, unsafe, windows, n=10_001):
    """Independent reference: the motion at n instants, the sets from their definitions."""
    ts = np.linspace(t0, t1, n)
    P = np.array([f(t) for t in ts])
    out = bool(np.any((P < X.lower) | (P > X.upper)))
    hit = False
    for u in unsafe:
        lo, hi = unsafe_position(u, ts)
        hit |= bool(np.any(np.all((P > lo) & (P < hi), axis=1)))
    missed = []
    for k, w in enumerate(windows):
        sel = (ts >= w.t_start) & (ts <= w.t_end)
        Q = P[sel]
        if Q.size and bool(np.any((Q < w.box.lower) | (Q > w.box.upper))):
            missed.append(k)
    return out, hit, missed, P, ts


coord = st.floats(0.5, 3.5, allow_nan=False)
vel = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=80)
@given(
    p0=st.tuples(coord, coord), v=st.tuples(vel, vel), A=st.tuples(vel, vel),
    om=st.floats(2.0, 30.0), lo=st.tuples(coord, coord), size=st.tuples(
        st.floats(0.05, 1.0), st.floats(0.05, 1.0)), uv=st.tuples(vel, vel),
    wlo=st.tuples(coord, coord),
)
def test_check_motion_never_misses_what_dense_sampling_sees(p0, v, A, om, lo, size, uv, wlo):
    """Curved motion with the declared speed bound: every violation on a dense grid of
    the motion is reported (soundness), against a moving box, X and a timed window."""
    p0, v, A = np.array(p0), np.array(v), 0.05 * np.array(A)
    f = lambda t: p0 + v * t + A * np.sin(om * t)  # noqa: E731
    V = np.abs(v) + np.abs(A) * om
    X = Box([0.0, 0.0], [4.0, 4.0])
    U = UnsafeBox(Box(lo, np.array(lo) + size), np.array(uv), 0.2, 0.7)
    W = ReachWindow(Box(wlo, np.array(wlo) + 0.8), 0.3, 0.6)
    out, hit, missed, _, _ = _dense_verdict(f, 0.0, 1.0, X, [U], [W])
    for acc in (None, np.abs(A) * om * om):  # speed bound alone, and with |p''| <= A om^2
        chk = check_motion(X, [U], [W], 0.0, 1.0, f(0.0), f(1.0), V, position=f,
                           accel_bound=acc)
        assert chk.outside_X or not out
        assert chk.unsafe or not hit
        assert set(missed) <= set(chk.missed)


@settings(max_examples=100)
@given(p0=st.tuples(coord, coord), d=st.tuples(vel, vel), lo=st.tuples(coord, coord),
       size=st.tuples(st.floats(0.05, 1.0), st.floats(0.05, 1.0)), uv=st.tuples(vel, vel))
def test_segment_vs_moving_box_is_exact(p0, d, lo, size, uv) -> None:
    """Straight motion (speed bound = its speed: no margin): the verdict equals dense
    sampling's whenever the motion is not within 1e-6 of grazing the box."""
    p0, d = np.array(p0), np.array(d)
    f = lambda t: p0 + d * t  # noqa: E731
    U = UnsafeBox(Box(lo, np.array(lo) + size), np.array(uv), 0.0, 1.0)
    ts = np.linspace(0.0, 1.0, 20_001)
    blo, bhi = unsafe_position(U, ts)
    P = p0 + d * ts[:, None]
    depth = np.min(np.minimum(P - blo, bhi - P), axis=1)  # > 0 inside the open box
    assume(abs(float(depth.max())) > 1e-6)
    ref = bool(depth.max() > 0.0)
    X = Box([-10.0, -10.0], [10.0, 10.0])
    chk = check_motion(X, [U], [], 0.0, 1.0, f(0.0), f(1.0), np.abs(d))
    assert chk.unsafe == ref and chk.resolved
    hit = chord_meets_moving_box(0.0, 1.0, p0.tolist(), d.tolist(), list(lo),
                                 (np.array(lo) + size).tolist(), list(uv), [0.0, 0.0])
    assert hit == ref


# --------------------------------------------------------------------------------------------
# finding 7: the unshielded robot cuts the corner of an unsafe box between two instants
# --------------------------------------------------------------------------------------------
#: to (1.47, 2.15) in 20 steps at theta = 0 (left of U1 = [1.5, 2.5] x [0, 2.2]), then one
#: step at (1.6, 1.2) m/s to (1.55, 2.21): above U1, through its top-left corner between
#: the two instants
_CORNER_PLAN = [np.array([0.485, 0.825, 0.0])] * 20 + [np.array([0.8, 0.6, 0.0])]


def _run_corner(env: OmniRobotPTRASEnv) -> list[tuple]:
    env.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": 0.0})
    steps = []
    for a in _CORNER_PLAN:
        _, r, term, trunc, info = env.step(a)
        steps.append((r, term, trunc, info))
        if term or trunc:
            break
    return steps


def test_finding7_corner_cut_between_instants_is_a_violation() -> None:
    env = OmniRobotPTRASEnv(disturbance_bound=0.0)
    steps = _run_corner(env)
    assert len(steps) == len(_CORNER_PLAN)
    assert all(s[3]["cost"] == 0.0 for s in steps[:-1])
    r, term, trunc, info = steps[-1]
    spec = env.task_spec
    # both instants are outside every unsafe box: only the motion between them violates
    ts, xs = env.trajectory(400)
    assert not spec.in_unsafe(xs[0, :2], ts[0]) and not spec.in_unsafe(xs[-1, :2], ts[-1])
    inside = [spec.in_unsafe(x[:2], t) for t, x in zip(ts, xs)]  # noqa: B905
    assert any(inside)  # independent reference: dense samples of the env's integrator
    assert info["cost"] == 1.0 and info["spec"]["violation"] == "unsafe"
    assert term and not trunc and not info["is_success"] and r < -9.0
    assert info["spec"]["min_clearance"] == 0.0


def test_finding7_vector_env_sees_the_same_corner_cut() -> None:
    single = OmniRobotPTRASEnv(disturbance_bound=0.0)
    ref = _run_corner(single)
    venv = OmniRobotPTRASVectorEnv(2, disturbance_bound=0.0)
    venv.reset(seed=0, options={"x0": np.array([[0.5, 0.5], [0.5, 0.5]]),
                                "theta0": np.zeros(2)})
    for k, a in enumerate(_CORNER_PLAN):
        _, rew, term, trunc, info = venv.step(np.stack([a, np.zeros(3)]))
        r, t_s, tr_s, inf_s = ref[k]
        assert rew[0] == pytest.approx(r, abs=1e-12)
        assert bool(term[0]) == t_s and bool(trunc[0]) == tr_s
        assert info["cost"][0] == inf_s["cost"]
        assert info["spec"]["violation"][0] == inf_s["spec"]["violation"]
        assert info["spec"]["min_clearance"][0] == pytest.approx(inf_s["spec"]["min_clearance"])
    assert info["cost"][0] == 1.0 and info["cost"][1] == 0.0
    venv.close()


def test_vector_matches_single_on_between_instant_checks() -> None:
    """Full speed towards a wall thinner than one step's travel (jumped over between two
    instants about 40% of the time): same rewards, costs, violations, successes and episode
    ends in the vector env as in N single envs, and violations that only the check between
    the instants sees do happen."""
    spec = Spec.ptras(Box([0, 0], [5, 5]), Box([0, 0], [1, 1]), Box([4, 4], [5, 5]), 8.0,
                      [Box([2.0, 0.0], [2.06, 3.5])])
    N, steps = 4, 80
    venv = OmniRobotPTRASVectorEnv(N, spec=spec)
    singles = [OmniRobotPTRASEnv(spec=spec) for _ in range(N)]
    obs, _ = venv.reset(seed=7)
    for i, e in enumerate(singles):
        e.reset(seed=7 + i)
    rng = np.random.default_rng(3)
    between = 0
    for _ in range(steps):
        acts = np.empty((N, 3))
        for i in range(N):  # world velocity (1, noise) in the body frame, random turning
            s, c = float(obs[i, 2]), float(obs[i, 3])
            vw = np.array([1.0, rng.uniform(-0.3, 0.3)])
            acts[i, :2] = np.clip([c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1]], -1, 1)
            acts[i, 2] = rng.uniform(-1.0, 1.0)
        obs, rew, term, trunc, vinfo = venv.step(acts)
        for i, e in enumerate(singles):
            if e._done:
                e.reset()
                continue
            _, r, t, tr, inf = e.step(acts[i])
            assert rew[i] == pytest.approx(r, abs=1e-9)
            assert (bool(term[i]), bool(trunc[i])) == (t, tr)
            assert vinfo["cost"][i] == inf["cost"]
            assert vinfo["spec"]["violation"][i] == inf["spec"]["violation"]
            assert bool(vinfo["is_success"][i]) == inf["is_success"]
            x = inf["x"][:2]
            if inf["cost"] and not spec.in_unsafe(x, inf["t"]) and spec.X.contains(x):
                between += 1
    venv.close()
    assert between > 0


# --------------------------------------------------------------------------------------------
# finding 8: is_success is the spec (in T at t_c), staying in T is reported apart
# --------------------------------------------------------------------------------------------
def _tiny_spec() -> Spec:
    return Spec.ptras(Box([0, 0], [2, 2]), Box([0, 0], [0.5, 0.5]), Box([0.6, 0], [1.1, 0.5]),
                      2.0)


def test_finding8_success_is_the_spec_not_staying() -> None:
    e = OmniRobotPTRASEnv(spec=_tiny_spec(), disturbance_bound=0.0, stay_until_tc=True)
    go, stop = np.array([0.5, 0.0, 0.0]), np.zeros(3)
    e.reset(seed=0, options={"x0": [0.45, 0.25], "theta0": 0.0})
    # in at t = 0.2 s, out again (back to x1 < 0.6), then in again and stay until t_c
    plan = [go] * 4 + [-go] * 3 + [stop] * 10 + [go] * 4
    plan += [stop] * (e.max_steps - len(plan))
    left = False
    for a in plan:
        _, r, term, trunc, info = e.step(a)
        left |= info["spec"]["reached"] and not e.task_spec.target_set.contains(info["x"][:2])
    assert left  # it did leave T after the first arrival
    assert term and not trunc and info["t"] == e.task_spec.t_c
    assert info["is_success"] and info["cost"] == 0.0 and r > 9.0
    assert not info["stayed_in_target"]
    # the stricter variant holds when it stays
    e.reset(seed=0, options={"x0": [0.45, 0.25], "theta0": 0.0})
    for k in range(e.max_steps):
        _, _, term, _, info = e.step(go if k < 4 else stop)
    assert info["is_success"] and info["stayed_in_target"]


@pytest.mark.parametrize("mode", ["random", "worst", "callable"])
def test_finding8_shielded_success_agrees_with_the_spec(mode: str) -> None:
    from sttcbf_gym.controllers import AdversarialPolicy
    from sttcbf_gym.shields import STTCBFShield
    from sttcbf_gym.stress import SquareWave

    dist = SquareWave(0.05, 3, np.random.default_rng(0)) if mode == "callable" else mode
    sh = STTCBFShield(OmniRobotPTRASEnv(stay_until_tc=True, disturbance=dist))
    base = sh.unwrapped
    for seed in range(3):
        obs, _ = sh.reset(seed=seed)
        pol = AdversarialPolicy(sh)
        cost = 0.0
        while True:
            obs, _, term, trunc, info = sh.step(pol(obs))
            cost += info["cost"]
            if term or trunc:
                break
        in_T = base.task_spec.target_set.contains(info["x"][:2])
        assert info["is_success"] == (in_T and cost == 0.0 and info["t"] == base.task_spec.t_c)


# --------------------------------------------------------------------------------------------
# finding 4: every start validated, and inside C(0)
# --------------------------------------------------------------------------------------------
@settings(max_examples=12, deadline=None)
@given(case=feasible_specs(dims=(2, 3), max_windows=3, max_obstacles=2, with_x0=False,
                           with_accel=False))
def test_finding4_point_mass_starts_inside_C0(case) -> None:
    try:
        env = PointMassEnv(case.spec, 1, 0.05, 2.0 * case.max_rate + 0.5)
    except ValueError:
        return  # no certified tube for the centre of S: refused at construction, named
    env.reset(seed=0)
    assert float(env.barrier.value(0.0, env.y)) >= env.x0_barrier_threshold


def test_finding4_point_mass_reset_validates_x0() -> None:
    spec = _tiny_spec()
    env = PointMassEnv(spec, 1)
    with pytest.raises(ValueError, match="outside the state space X"):
        env.reset(options={"x0": [3.0, 0.2]})
    with pytest.raises(ValueError, match="not strictly inside the initial set"):
        env.reset(options={"x0": [0.7, 0.2]})
    with pytest.raises(ValueError, match="length 2"):
        env.reset(options={"x0": [0.2]})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"x_0": [0.2, 0.2]})
    # near the edge of S: b(0, x0) is low on the centre's tube, so a tube for it is made
    x0 = np.array([0.03, 0.47])
    assert float(env.barrier.value(0.0, x0)) < env.x0_barrier_threshold
    env.reset(options={"x0": x0})
    assert float(env.barrier.value(0.0, env.y)) >= env.x0_barrier_threshold
    # a given tube is never replaced: the same start is refused, naming the threshold
    fixed = PointMassEnv(spec, 1, tube=synthesize_tube(spec, x0=spec.initial_set.center,
                                                       max_rate=1.0))
    with pytest.raises(ValueError, match="x0_barrier_threshold"):
        fixed.reset(options={"x0": x0})


def test_finding4_uav_noisy_starts_inside_C0() -> None:
    pytest.importorskip("pybullet")
    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv

    env = MultiUAVPayloadEnv(init_noise=0.25)
    try:
        for seed in range(3):
            env.reset(seed=seed)
            b0 = float(env.barrier.value(0.0, env.payload_position))
            assert b0 >= env.x0_barrier_threshold
        assert env.tube_resynthesized >= 1  # (seeds 0-2 include starts the cached tube lacks)
    finally:
        env.close()


# --------------------------------------------------------------------------------------------
# finding 5: the point mass checks reach windows (between instants too)
# --------------------------------------------------------------------------------------------
def _window_spec() -> Spec:
    X = Box([0, 0], [4, 2])
    S = ReachWindow(Box([0, 0], [0.5, 0.5]), 0.0, 0.0)
    W = ReachWindow(Box([1.5, 0.17], [1.66, 0.33]), 1.5, 2.0)  # 0.16 m wide, 0.5 s
    T = ReachWindow(Box([3.0, 0.0], [3.5, 0.5]), 4.0, 4.0)
    return Spec(X, (S, W, T))


def test_finding5_missed_window_costs() -> None:
    env = PointMassEnv(_window_spec(), 1, u_max=2.0, disturbance_bound=0.5)
    env.reset(seed=0)
    costs, kinds = [], []
    while True:
        _, _, term, trunc, info = env.step(np.zeros(2))  # never goes to the window
        costs.append(info["cost"])
        kinds.append(info["spec"]["violation"])
        if term or trunc:
            break
    assert "missed_window" in kinds and sum(costs) >= 1.0
    assert trunc and not info["is_success"] and info["spec"]["missed_windows"] == [1, 2]


def test_finding5_window_left_between_instants() -> None:
    """A step whose ends are in the window box but whose motion leaves it in between."""
    env = PointMassEnv(_window_spec(), 1, u_max=2.0, disturbance_bound=0.5,
                       disturbance=lambda t, y: np.array([0.0, 0.5 if (t * 40) % 2 < 1 else -0.5]))
    env.reset(seed=0)
    env.t, env.y = 1.6, np.array([1.58, 0.32])  # in W; the push leaves it for a while
    _, _, _, _, info = env.step(np.zeros(2))
    assert env.task_spec.windows[1].box.contains(env.y)  # back in at the instant
    assert info["spec"]["violation"] == "missed_window" and info["cost"] == 1.0


def test_point_mass_corner_cut_between_instants() -> None:
    spec = Spec.ptras(Box([0, 0], [4, 4]), Box([0, 0], [0.5, 0.5]), Box([3, 3], [3.5, 3.5]),
                      8.0, [Box([1.0, 1.0], [2.0, 2.0])])
    env = PointMassEnv(spec, 1, u_max=2.0)
    env.reset(seed=0)
    env.y = np.array([0.98, 1.04])  # left of the box; one step to below it via the corner
    _, _, term, _, info = env.step(np.array([0.6, -0.6]))
    assert not spec.in_unsafe(env.y, env.t)
    assert term and info["cost"] == 1.0 and info["spec"]["violation"] == "unsafe"


# --------------------------------------------------------------------------------------------
# disturbance modes
# --------------------------------------------------------------------------------------------
def test_disturbance_mode_validation() -> None:
    with pytest.raises(ValueError, match="disturbance must be one of"):
        OmniRobotPTRASEnv(disturbance="adversarial")
    with pytest.raises(ValueError, match="disturbance must be one of"):
        PointMassEnv(_tiny_spec(), disturbance="max")
    with pytest.raises(ValueError, match="disturbance must be one of"):
        OmniRobotPTRASVectorEnv(2, disturbance="adversarial")


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda t, x: np.array([0.0, 0.2, 0.0]), "beyond the declared bound"),
        (lambda t, x: np.zeros(2), "must return 3 values"),
        (lambda t, x: np.array([np.nan, 0.0, 0.0]), "non-finite"),
    ],
)
def test_user_disturbance_is_checked_never_clipped(fn, match) -> None:
    env = OmniRobotPTRASEnv(disturbance_bound=0.05, disturbance=fn)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(np.zeros(3))


def test_user_disturbance_is_applied() -> None:
    w = np.array([0.01, -0.02, 0.0])
    env = OmniRobotPTRASEnv(disturbance_bound=0.05, disturbance=lambda t, x: w)
    env.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": 0.3})
    _, _, _, _, info = env.step(np.zeros(3))
    assert info["x"][:2] == pytest.approx(np.array([0.5, 0.5]) + w[:2] * env.control_period,
                                          abs=1e-15)


def test_worst_disturbance_pushes_out_of_the_tube() -> None:
    """Zero input: the worst case moves every axis away from the tube centre at w_bar (the
    sign of -db/dx_i is that of e_i); on the point mass and the robot."""
    spec = _tiny_spec()
    pm = PointMassEnv(spec, 1, disturbance_bound=0.1, disturbance="worst")
    pm.reset(options={"x0": [0.2, 0.3]})
    e0 = np.sign(pm.barrier.error(0.0, pm.y))
    y0 = pm.y.copy()
    pm.step(np.zeros(2))
    assert pm.y - y0 == pytest.approx(0.1 * pm.control_period * e0, abs=1e-15)
    rob = OmniRobotPTRASEnv(spec=spec, disturbance_bound=0.05, disturbance="worst")
    rob.reset(seed=0, options={"x0": [0.2, 0.3], "theta0": 0.0})
    e0 = np.sign(rob.barrier.error(0.0, rob.position))
    p0 = rob.position
    rob.step(np.zeros(3))
    assert rob.position - p0 == pytest.approx(0.05 * rob.control_period * e0, abs=1e-12)


def test_worst_disturbance_lowers_b_more_than_random() -> None:
    spec = _tiny_spec()
    drops = {}
    for mode in ("random", "worst"):
        env = PointMassEnv(spec, 1, disturbance_bound=0.3, disturbance=mode)
        env.reset(seed=1)
        b0 = float(env.barrier.value(0.0, env.y))
        for _ in range(10):
            env.step(np.zeros(2))
        drops[mode] = b0 - float(env.barrier.value(env.t, env.y))
    assert drops["worst"] > drops["random"]


def test_robot_trajectory_follows_held_disturbance() -> None:
    """trajectory() reproduces the step under a held disturbance (same integrator)."""
    env = OmniRobotPTRASEnv(disturbance_bound=0.05, disturbance="worst")
    env.reset(seed=2, options={"x0": [0.5, 0.5], "theta0": 1.0})
    env.step(np.array([0.3, -0.2, 0.8]))
    ts, xs = env.trajectory(10)
    assert xs[-1] == pytest.approx(env.state, abs=1e-12)
    assert math.isclose(ts[-1], env.t)


def test_robot_given_tube_refuses_starts_below_the_threshold() -> None:
    tube = OmniRobotPTRASEnv(disturbance_bound=0.0).tube
    env = OmniRobotPTRASEnv(disturbance_bound=0.0, tube=tube)
    g = np.linspace(0.02, 0.98, 49)
    pts = np.array([(a, b) for a in g for b in g])
    bs = env.barrier.value(0.0, pts)
    low = pts[(bs > 0.0) & (bs < env._b_threshold)]
    assert low.size  # b > 0 but below the start threshold: accepted before, refused now
    with pytest.raises(ValueError, match="start threshold"):
        env.reset(options={"x0": low[0]})
    for seed in range(5):  # sampled starts all meet the threshold
        env.reset(seed=seed)
        assert env.barrier_value() >= env._b_threshold


def test_robot_start_threshold_can_be_lowered_to_the_papers_condition() -> None:
    """x0_barrier_threshold=0 admits every start in C(0) of a given tube (the paper's rule,
    used by the reproduction); out-of-range thresholds are refused by name."""
    tube = OmniRobotPTRASEnv(disturbance_bound=0.0).tube
    strict = OmniRobotPTRASEnv(disturbance_bound=0.0, tube=tube)
    env = OmniRobotPTRASEnv(disturbance_bound=0.0, tube=tube, x0_barrier_threshold=0.0)
    g = np.linspace(0.02, 0.98, 49)
    pts = np.array([(a, b) for a in g for b in g])
    bs = env.barrier.value(0.0, pts)
    low = pts[(bs > 0.0) & (bs < strict.x0_barrier_threshold)]
    assert low.size
    env.reset(options={"x0": low[0]})
    assert 0.0 < env.barrier_value() < strict.x0_barrier_threshold
    with pytest.raises(ValueError, match="start threshold"):
        env.reset(options={"x0": pts[bs < 0.0][0]})
    for bad in (-0.01, 0.5):
        with pytest.raises(ValueError, match="x0_barrier_threshold must be in"):
            OmniRobotPTRASEnv(tube=tube, x0_barrier_threshold=bad)


def test_uav_physics_step_chord_cutting_an_edge_is_unsafe() -> None:
    """One physics step whose two samples are outside the low wall's unsafe box while the
    motion between them crosses its top edge: the UAV's hold check reports it."""
    pytest.importorskip("pybullet")
    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv, _Hold

    env = MultiUAVPayloadEnv()
    try:
        U = env.task_spec.unsafe[0].box
        y = 0.5 * (env.task_spec.X.lower[1] + env.task_spec.X.upper[1])
        p_a = np.array([U.lower[0] - 0.001, y, U.upper[2] - 0.002])
        p_b = np.array([U.lower[0] + 0.002, y, U.upper[2] + 0.001])
        assert not env.task_spec.in_unsafe(p_a, 0.0) and not env.task_spec.in_unsafe(p_b, 0.0)
        h = env.physics_dt
        v = (p_b - p_a) / h
        env.t = h
        rec = _Hold(t=[h], p=[p_b], v=[v])
        chk = env._check_hold(rec, 0.0, p_a, v)
        assert chk.unsafe and not chk.outside_X
        # the same step shifted off the edge is clear
        dz = np.array([0.0, 0.0, 0.01])
        rec = _Hold(t=[h], p=[p_b + dz], v=[v])
        assert not env._check_hold(rec, 0.0, p_a + dz, v).unsafe
    finally:
        env.close()
