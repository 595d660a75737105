"""MultiUAVPayloadEnv: model, control stack, task geometry, shield protocol and resources.

Default run: about a minute on two cores. ``-m slow`` adds 50 shielded episodes per policy
and 500 make/reset/close cycles.
"""

from __future__ import annotations

import gc
import math
import os
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.controllers import AdversarialPolicy, RandomPolicy
from sttcbf_gym.envs.multi_uav import (
    DEFAULT_DISTURBANCE_BOUND,
    OBS_NAMES,
    MultiUAVPayloadEnv,
    PayloadCourse,
    TubeCentrePolicy,
    _Hold,
    measure_tracking,
)
from sttcbf_gym.envs.uav_model import (
    ASSETS_DIR,
    ControllerGains,
    PayloadController,
    UAVPayloadParams,
    quat_to_rot,
    shipped_urdf_name,
    urdf_text,
)
from sttcbf_gym.protocol import check_protocol
from sttcbf_gym.shields.stt_cbf import STTCBFShield

#: documented tracking bounds (m/s^2, per axis; measured values in the class docstring)
RANDOM_POINTWISE_RMS_BOUND = 0.9  # measured 0.75 (x, y: 0.92, 0.88; z: 0.24)
RANDOM_Z_RMS_BOUND = 0.35  # measured 0.24
SMOOTH_POINTWISE_RMS_BOUND = 0.3  # commands changing <= 0.5 m/s^2 per step; measured 0.19
SMOOTH_HOLD_RMS_BOUND = 0.3  # measured 0.18


def _connected_clients(limit: int = 256) -> int:
    return sum(p.getConnectionInfo(physicsClientId=i)["isConnected"] for i in range(limit))


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    return float("nan")  # pragma: no cover - non-Linux


@pytest.fixture(scope="module")
def env():
    e = MultiUAVPayloadEnv()
    yield e
    e.close()


# --------------------------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------------------------
def test_vehicle_parameters_carry_the_payload():
    P = UAVPayloadParams()
    assert P.n_uavs == 4
    assert P.total_mass == pytest.approx(1.0 + 4 * 0.03 + 4 * (0.005 + 0.45))
    assert P.rotor_thrust_max == pytest.approx(5.0)
    assert P.thrust_to_weight >= 2.0
    assert UAVPayloadParams(n_uavs=3).thrust_to_weight >= 2.0
    with pytest.raises(ValueError, match="thrust-to-weight"):
        UAVPayloadParams(payload_mass=8.0)
    with pytest.raises(ValueError, match="n_uavs"):
        UAVPayloadParams(n_uavs=2)


def test_urdf_tree_frames_and_masses(env):
    """One tree: base + (gimbal, uav) per UAV; the frames pybullet reports are the URDF frames
    (a degenerate inertia tensor once made pybullet turn the base frame by 45 deg)."""
    cid, body = env._cid, env.body
    assert p.getNumJoints(body, physicsClientId=cid) == 2 * env.n_uavs
    total = 0.0
    for link in range(-1, 2 * env.n_uavs):
        info = p.getDynamicsInfo(body, link, physicsClientId=cid)
        total += info[0]
        assert info[4] == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-12)
    assert total == pytest.approx(env.params.total_mass)
    for j in range(2 * env.n_uavs):
        ji = p.getJointInfo(body, j, physicsClientId=cid)
        assert ji[2] == p.JOINT_REVOLUTE
        assert ji[6] == pytest.approx(env.params.gimbal_damping)
    env.reset(seed=0)
    ls = p.getLinkStates(body, env._uav_links, computeForwardKinematics=1, physicsClientId=cid)
    rel = np.array([s[0] for s in ls]) - env._p
    np.testing.assert_allclose(rel, env.params.pivots(), atol=1e-9)


def test_shipped_urdf_matches_generator():
    for n in (3, 4):
        with open(os.path.join(ASSETS_DIR, shipped_urdf_name(n)), encoding="utf-8") as fh:
            assert fh.read() == urdf_text(UAVPayloadParams(n_uavs=n)), (
                "regenerate with: python -m sttcbf_gym.envs.uav_model"
            )


def test_fast_controller_matches_reference():
    """The compiled inner loop equals the numpy formulation (wrench + rotor_thrusts)."""
    ctrl = PayloadController(UAVPayloadParams())
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4) * np.array([0.05, 0.05, 0.3, 1.0])
        q /= np.linalg.norm(q)
        w = rng.normal(size=3)
        uq = rng.normal(size=(4, 4)) * np.array([0.15, 0.15, 0.3, 1.0])
        uq /= np.linalg.norm(uq, axis=1, keepdims=True)
        uw = rng.normal(size=(4, 3)) * 3
        a = rng.uniform(-2, 2, 3)
        fast = np.array(ctrl.thrusts(a.tolist(), q.tolist(), w.tolist(), uq.tolist(), uw.tolist()))
        f_w, _ = ctrl.wrench(a, quat_to_rot(q), w)
        ref = ctrl.rotor_thrusts(f_w, quat_to_rot(uq), uw)
        np.testing.assert_allclose(fast, ref, atol=1e-9)
        assert np.all(fast >= 0.0) and np.all(fast <= ctrl.t_max)


def test_allocation_realizes_the_wrench():
    ctrl = PayloadController(UAVPayloadParams(n_uavs=3))
    wrench = np.array([1.0, -2.0, 30.0, 0.1, -0.2, 0.05])
    f = ctrl.A_pinv @ wrench
    np.testing.assert_allclose(ctrl.A @ f, wrench, atol=1e-9)


def test_hover_holds_position(env):
    env.reset(seed=0, options={"x0": env.task_spec.initial_set.center})
    p0 = env.payload_position
    for _ in range(20):
        env.step(np.zeros(3))
    assert np.abs(env.payload_position - p0).max() < 1e-6
    assert np.abs(env.payload_velocity).max() < 1e-6
    assert env.uav_tilts().max() < 1e-6


def test_step_response_settles_to_command(env):
    """Constant commands are realized exactly once the UAVs have tilted (about 0.1 s)."""
    env.reset(seed=0, options={"x0": env.task_spec.initial_set.center})
    u = np.array([1.0, -0.5, 0.5])
    a = env.input_to_action(u)
    for _ in range(4):
        env.step(a)
    rec = _Hold()
    v0 = env.payload_velocity
    env._hold(u, rec)
    acc = (np.array(rec.v)[-1] - v0) / env.control_period
    np.testing.assert_allclose(acc, u, atol=0.05)


# --------------------------------------------------------------------------------------------
# control stack: tracking error
# --------------------------------------------------------------------------------------------
def test_tracking_error_bounds():
    t0 = time.perf_counter()
    rnd = measure_tracking(20.0, seed=0)
    smooth = measure_tracking(20.0, seed=1, max_change=0.5)
    for name, m in (("uniform random", rnd), ("change <= 0.5 per step", smooth)):
        print(
            f"\ntracking [{name}]: "
            + "; ".join(
                f"{k} rms {m[k]['rms']:.3f} (axes {np.round(m[k]['rms_axis'], 3).tolist()}) "
                f"q99.9 {m[k]['q999']:.3f} max {m[k]['max']:.3f}"
                for k in ("pointwise", "hold", "position")
            )
        )
    print(f"tracking measurement took {time.perf_counter() - t0:.2f} s")
    assert rnd["pointwise"]["rms"] < RANDOM_POINTWISE_RMS_BOUND
    assert rnd["pointwise"]["rms_axis"][2] < RANDOM_Z_RMS_BOUND
    assert smooth["pointwise"]["rms"] < SMOOTH_POINTWISE_RMS_BOUND
    assert smooth["hold"]["rms"] < SMOOTH_HOLD_RMS_BOUND
    # the documented disturbance bound covers jerk-limited commands pointwise
    assert smooth["pointwise"]["max"] < DEFAULT_DISTURBANCE_BOUND
    assert smooth["hold"]["max"] < DEFAULT_DISTURBANCE_BOUND


# --------------------------------------------------------------------------------------------
# Gymnasium / SB3 conformance and determinism
# --------------------------------------------------------------------------------------------
def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    e = MultiUAVPayloadEnv()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(e, skip_render_check=True)
    finally:
        e.close()


def test_sb3_env_checker():
    from stable_baselines3.common.env_checker import check_env

    e = MultiUAVPayloadEnv()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(e, warn=True)
    finally:
        e.close()


def test_spaces_and_observation(env):
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    assert env.observation_space.shape == (len(OBS_NAMES),)
    assert np.all(np.isfinite(env.observation_space.low))
    assert np.all(np.isfinite(env.observation_space.high))
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    np.testing.assert_allclose(obs[:3], env.payload_position, atol=1e-6)
    np.testing.assert_allclose(obs[6:10], [0, 0, 0, 1], atol=1e-6)
    assert obs[13] == 0.0
    np.testing.assert_allclose(obs[14:17], env._wp_centers[0] - env.payload_position, atol=1e-5)
    e = env.barrier.error(0.0, env.payload_position)
    np.testing.assert_allclose(obs[17:20], e, atol=1e-5)
    assert set(info) >= {"is_success", "cost", "spec", "synthesis_time"}
    assert set(info["spec"]) == {
        "reached", "reach_time", "violated", "violation", "min_clearance", "b",
        "waypoint_index", "reach_times",
    }


def _rollout(e, seed, n=120, action_seed=7):
    obs, _ = e.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out = [obs.astype(np.float64)]
    states = [np.concatenate([e._p, e._v, e._q, e._w, [0.0]])]
    for _ in range(n):
        obs, r, term, trunc, _ = e.step(rng.uniform(-0.6, 0.6, 3))
        out.append(obs.astype(np.float64))
        states.append(np.concatenate([e._p, e._v, e._q, e._w, [r]]))
        if term or trunc:
            break
    return np.array(out), np.array(states)


def test_seeded_determinism(env):
    a_obs, a = _rollout(env, 11)
    # an episode that ends in a collision in between must not leave state behind
    env.reset(seed=0)
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0, -1.0]))
        if term or trunc:
            break
    assert info["spec"]["violation"] in ("collision", "outside_X")
    _, b = _rollout(env, 11)
    other = MultiUAVPayloadEnv()
    try:
        c_obs, c = _rollout(other, 11)
    finally:
        other.close()
    assert len(a) == len(b) == len(c) > 20
    assert np.abs(a - b).max() <= 1e-9
    assert np.abs(a - c).max() <= 1e-9
    assert np.abs(a_obs - c_obs).max() == 0.0
    d_obs, _ = _rollout(env, 12)
    assert np.abs(d_obs[0] - a_obs[0]).max() > 0  # the seed moves the start


def test_reset_is_fast(env):
    ts = []
    for i in range(60):
        t0 = time.perf_counter()
        env.reset(seed=i)
        ts.append(time.perf_counter() - t0)
    med = 1e3 * float(np.median(ts))
    print(f"\nreset: median {med:.3f} ms")
    assert med <= 5.0


def test_invalid_arguments_and_actions(env):
    with pytest.raises(ValueError, match="whole number of physics steps"):
        MultiUAVPayloadEnv(control_period=0.047)
    with pytest.raises(ValueError, match="control grid"):
        MultiUAVPayloadEnv(segment_time=7.01)
    with pytest.raises(ValueError, match="render_mode"):
        MultiUAVPayloadEnv(render_mode="ascii")
    with pytest.raises(ValueError, match="a_max"):
        MultiUAVPayloadEnv(a_max=-1.0)
    with pytest.raises(ValueError, match="disturbance_bound"):
        MultiUAVPayloadEnv(disturbance_bound=1.5)
    with pytest.raises(ValueError, match="inflated geometry"):
        # a waypoint inside an (inflated) obstacle
        MultiUAVPayloadEnv(course=PayloadCourse(waypoints=((2.4, 2.0, 0.5),)))
    fresh = MultiUAVPayloadEnv()
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(np.zeros(3))
    fresh.close()
    env.reset(seed=0)
    for bad in (np.zeros(2), np.array([0.0, np.nan, 0.0]), np.array([1.5, 0.0, 0.0])):
        with pytest.raises(ValueError):
            env.step(bad)
    with pytest.raises(ValueError, match="start box"):
        env.reset(options={"x0": [5.0, 2.0, 1.0]})


# --------------------------------------------------------------------------------------------
# task: geometry, spec, tube, rewards
# --------------------------------------------------------------------------------------------
def test_task_geometry_accounts_for_vehicle_extent(env):
    spec = env.task_spec
    below, above = env.params.extents()
    m = env.margin
    np.testing.assert_allclose(spec.X.lower, np.array(env.course.room_lower) + below + m)
    np.testing.assert_allclose(spec.X.upper, np.array(env.course.room_upper) - above - m)
    assert len(spec.unsafe) == len(env.course.obstacles)
    for u, (lo, hi) in zip(spec.unsafe, env.obstacle_boxes):  # noqa: B905
        # every centre outside the unsafe box keeps the level vehicle off the obstacle
        exp_lo = np.maximum(lo - above - m, spec.X.lower - 1.0)
        exp_hi = np.minimum(hi + below + m, spec.X.upper + 1.0)
        np.testing.assert_allclose(u.box.lower, exp_lo)
        np.testing.assert_allclose(u.box.upper, exp_hi)
    assert len(spec.windows) == 1 + len(env.course.waypoints)
    assert [w.t_end for w in spec.windows] == [0.0, 7.0, 14.0, 21.0]
    assert env.max_steps == 420


def test_tube_is_certified_and_cached():
    t0 = time.perf_counter()
    e1 = MultiUAVPayloadEnv(segment_time=7.5)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    e2 = MultiUAVPayloadEnv(segment_time=7.5)
    t_second = time.perf_counter() - t0
    try:
        print(
            f"\ntube synthesis {1e3 * e1.synthesis_time:.0f} ms ({e1.tube.n_spans} spans); "
            f"first make {1e3 * t_first:.0f} ms, cached make {1e3 * t_second:.0f} ms"
        )
        assert e2.tube is e1.tube and e2.tube_cached and not e1.tube_cached
        cert = e1.tube.certificate
        assert cert.certified, cert.as_dict()
        assert e1.tube.max_accel == pytest.approx(0.3 * e1.a_max)
        b0 = e1.barrier.value(0.0, e1.task_spec.initial_set.center)
        assert b0 > 0.2
    finally:
        e1.close()
        e2.close()


def test_tube_centre_policy_completes_the_task(env):
    """Tracking the tube centre (the STT as a plan) visits every waypoint on time, safely:
    the geometry, the tube and the control stack agree."""
    pol = TubeCentrePolicy(env)
    obs, _ = env.reset(seed=5)
    ret, bmin, costs = 0.0, math.inf, 0.0
    while True:
        obs, r, term, trunc, info = env.step(pol(obs))
        ret += r
        costs += info["cost"]
        bmin = min(bmin, info["spec"]["b"])
        if term or trunc:
            break
    assert info["is_success"] and term and not trunc
    assert info["spec"]["reach_times"] == [7.0, 14.0, 21.0]
    assert info["spec"]["reached"] and info["spec"]["reach_time"] == 21.0
    assert costs == 0.0 and not info["spec"]["violated"]
    assert bmin > 0.1
    # rewards: 3 x 5 + 10 + potential difference (telescoping shaping)
    phi0 = -(np.linalg.norm(env._wp_centers[0] - env.task_spec.initial_set.center)
             + env._remaining[0])
    assert ret == pytest.approx(25.0 + env._phi - phi0, abs=0.1)


def test_stay_in_last_extends_the_last_window():
    e = MultiUAVPayloadEnv(stay_in_last=True, stay_time=1.0)
    try:
        assert e.task_spec.windows[-1].t_start == 21.0 and e.task_spec.t_c == 22.0
        pol = TubeCentrePolicy(e)
        obs, _ = e.reset(seed=0)
        while True:
            obs, _, term, trunc, info = e.step(pol(obs))
            if term or trunc:
                break
        assert info["is_success"] and e.t == pytest.approx(22.0)
    finally:
        e.close()


def test_floor_collision_terminates(env):
    env.reset(seed=0)
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0, -1.0]))
        if term or trunc:
            break
    assert term and info["cost"] == 1.0 and info["spec"]["violated"]
    assert info["spec"]["violation"] in ("outside_X", "collision")
    with pytest.raises(RuntimeError, match="ended"):
        env.step(np.zeros(3))


def test_unshielded_random_policy_fails(env):
    """Without the shield random commands crash, leave X or miss the waypoints."""
    outcomes = []
    for ep in range(3):
        pol = RandomPolicy(env.action_space, seed=ep)
        obs, _ = env.reset(seed=ep)
        while True:
            obs, _, term, trunc, info = env.step(pol(obs))
            if term or trunc:
                break
        outcomes.append((info["is_success"], info["spec"]["violated"]))
    assert not any(s for s, _ in outcomes)
    assert all(v for _, v in outcomes)


# --------------------------------------------------------------------------------------------
# shield protocol
# --------------------------------------------------------------------------------------------
def test_protocol_members(env):
    check_protocol(env)
    assert env.relative_degree == 2
    assert env.control_period == pytest.approx(0.05)
    assert env.disturbance_bound == DEFAULT_DISTURBANCE_BOUND
    np.testing.assert_allclose(env.input_upper, [2.0, 2.0, 2.0])
    np.testing.assert_allclose(env.input_lower, -env.input_upper)
    f, g = env.shield_dynamics()
    np.testing.assert_array_equal(f, np.zeros(3))
    np.testing.assert_array_equal(g, np.eye(3))
    a = np.array([0.3, -1.0, 0.7])
    np.testing.assert_allclose(env.input_to_action(env.action_to_input(a)), a)
    env.reset(seed=1)
    for _ in range(5):
        env.step(np.array([0.5, 0.2, -0.1]))
    y, ydot = env.shield_output()
    np.testing.assert_array_equal(y, env.payload_position)
    np.testing.assert_array_equal(ydot, env.payload_velocity)
    assert env.shield_time() == pytest.approx(0.25)
    u = np.array([1.0, -2.0, 0.5])
    taus = np.linspace(0.0, env.control_period, 11)
    pred, speed = env.shield_predict(u, taus)
    np.testing.assert_allclose(pred, y + taus[:, None] * ydot + 0.5 * taus[:, None] ** 2 * u)
    assert np.all(speed >= np.abs(ydot + taus[:, None] * u).max(axis=0) - 1e-12)
    np.testing.assert_allclose(env.shield_accel_bound(u), np.abs(u))
    # the prediction is close to what the simulator then does (smooth command after a hold)
    env.step(env.input_to_action(u))
    y, ydot = env.shield_output()
    pred, _ = env.shield_predict(u, taus)
    env.step(env.input_to_action(u))
    assert np.abs(env.payload_position - pred[-1]).max() < 2e-3


def test_hocbf_row_identity_against_finite_differences(env):
    """d2/dt2 b(t, p(t)) = b_tt + 2 b_tx.p_dot + p_dot^T b_xx p_dot + b_x.a along
    p_ddot = a (docs/theory.md §4.2), on this environment's tube."""
    bar = STTBarrier(env.tube, env.a1, env.a2)
    rng = np.random.default_rng(3)
    h = 1e-4
    checked = 0
    for _ in range(40):
        t = float(rng.uniform(0.3, env.tube.t_c - 0.3))
        c, r = env.tube.center_radius(t, order=0)[:2]
        p0 = c + r * rng.uniform(-0.8, 0.8, 3)
        v0 = rng.uniform(-1.0, 1.0, 3)
        acc = rng.uniform(-2.0, 2.0, 3)

        def b_of(s: float, p0=p0, v0=v0, acc=acc, t=t) -> float:
            return float(bar.value(t + s, p0 + v0 * s + 0.5 * acc * s * s))

        fd = (b_of(h) - 2.0 * b_of(0.0) + b_of(-h)) / (h * h)
        d = bar.derivatives(t, p0, order=2)
        exact = float(d.b_tt + 2.0 * d.b_tx @ v0 + v0 @ d.b_xx @ v0 + d.b_x @ acc)
        # the tube is C^2 (cubic B-splines): the FD error is O(h) at knots, O(h^2) elsewhere
        assert fd == pytest.approx(exact, rel=2e-3, abs=2e-3)
        fd1 = (b_of(h) - b_of(-h)) / (2 * h)
        assert fd1 == pytest.approx(float(d.b_t + d.b_x @ v0), rel=1e-5, abs=1e-6)
        checked += 1
    assert checked == 40


# --------------------------------------------------------------------------------------------
# shielded episodes
# --------------------------------------------------------------------------------------------
def _shielded_episode(sh, pol, seed):
    obs, _ = sh.reset(seed=seed)
    pol.reset(seed)
    bs, costs, info = [], 0.0, {}
    while True:
        obs, _, term, trunc, info = sh.step(pol(obs))
        bs.append(info["spec"]["b"])
        costs += info["cost"]
        if term or trunc:
            break
    return info, np.array(bs), costs


def _assert_safe_and_on_time(info, bs, costs, label):
    assert info["spec"]["violation"] != "collision", label
    assert info["spec"]["reach_times"] == [7.0, 14.0, 21.0], label
    assert info["is_success"] and costs == 0.0, label
    assert bs.min() >= 0.0, f"{label}: min b = {bs.min():.3f}"




@pytest.mark.parametrize("policy", ["random", "adversarial"])
def test_shielded_policies_reach_every_waypoint_safely(env, policy):
    sh = STTCBFShield(env)
    for seed in range(2):
        pol = (
            RandomPolicy(env.action_space, seed=seed)
            if policy == "random"
            else AdversarialPolicy(sh, seed=seed)
        )
        info, bs, costs = _shielded_episode(sh, pol, seed)
        _assert_safe_and_on_time(info, bs, costs, f"{policy} seed {seed}")


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["random", "adversarial", "adversarial-mixed"])
def test_shielded_policies_many_episodes(env, policy):
    sh = STTCBFShield(env)
    failures = []
    for seed in range(50):
        if policy == "random":
            pol = RandomPolicy(env.action_space, seed=seed)
        else:
            pol = AdversarialPolicy(sh, p_random=0.3 if policy != "adversarial" else 0.0,
                                    seed=seed)
        info, bs, costs = _shielded_episode(sh, pol, seed)
        ok = (
            info["is_success"] and costs == 0.0 and bs.min() >= 0.0
            and info["spec"]["reach_times"] == [7.0, 14.0, 21.0]
        )
        if not ok:
            failures.append((seed, info["spec"]["violation"], round(float(bs.min()), 3)))
    print(f"\n{policy}: {50 - len(failures)}/50 safe and on time; failures {failures[:10]}")
    assert not failures


# --------------------------------------------------------------------------------------------
# performance (printed, not asserted)
# --------------------------------------------------------------------------------------------
def test_print_throughput(env):
    rng = np.random.default_rng(0)
    n = 300
    env.reset(seed=0)
    k = 0
    t0 = time.perf_counter()
    while k < n:
        _, _, term, trunc, _ = env.step(rng.uniform(-0.2, 0.2, 3))
        k += 1
        if term or trunc:
            env.reset(seed=k)
    dt = time.perf_counter() - t0
    sh = STTCBFShield(env)
    pol = RandomPolicy(env.action_space, seed=0)
    obs, _ = sh.reset(seed=0)
    k = 0
    t1 = time.perf_counter()
    while k < n:
        obs, _, term, trunc, _ = sh.step(pol(obs))
        k += 1
        if term or trunc:
            obs, _ = sh.reset(seed=k)
    ds = time.perf_counter() - t1
    cp = env.control_period
    print(
        f"\nthroughput: {n / dt:.0f} steps/s ({n * cp / dt:.1f}x real time, "
        f"{n * env.n_substeps / dt:.0f} physics steps/s) without shield; "
        f"{n / ds:.0f} steps/s ({n * cp / ds:.1f}x real time) with STTCBFShield"
    )


# --------------------------------------------------------------------------------------------
# rendering and resources
# --------------------------------------------------------------------------------------------
def test_render_rgb_array():
    e = MultiUAVPayloadEnv(render_mode="rgb_array")
    try:
        e.reset(seed=0)
        img = e.render()
        assert img is not None and img.dtype == np.uint8 and img.shape == (360, 480, 3)
        assert img.std() > 5  # not blank
    finally:
        e.close()
    e.close()  # idempotent


def _cycles(n):
    for i in range(n):
        e = MultiUAVPayloadEnv()
        e.reset(seed=i)
        e.step(np.zeros(3))
        e.close()


def test_no_leaked_clients_short():
    before = _connected_clients()
    _cycles(20)
    gc.collect()
    assert _connected_clients() == before


def test_close_does_not_disconnect_a_reused_client_id():
    """close() goes through the BulletClient wrapper, so a later env that gets the same
    physics client id is not disconnected when the first env is garbage collected."""
    e1 = MultiUAVPayloadEnv()
    cid = e1._cid
    e1.close()
    e2 = MultiUAVPayloadEnv()
    try:
        del e1
        gc.collect()
        assert p.getConnectionInfo(physicsClientId=e2._cid)["isConnected"] == 1
        e2.reset(seed=0)
        e2.step(np.zeros(3))
        assert e2._cid == cid or e2._cid >= 0
    finally:
        e2.close()


@pytest.mark.slow
def test_no_leak_over_500_cycles():
    before = _connected_clients()
    _cycles(20)
    gc.collect()
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    _cycles(500)
    gc.collect()
    rss1 = _rss_mb()
    print(f"\n500 make/reset/step/close cycles: {time.perf_counter() - t0:.1f} s, "
          f"RSS {rss0:.1f} -> {rss1:.1f} MB")
    assert _connected_clients() == before
    assert rss1 - rss0 < 50.0


def test_gym_make_when_registered():
    """Through the registry (the id is registered in sttcbf_gym/__init__.py)."""
    import sttcbf_gym  # noqa: F401

    env_id = "MultiUAVPayload-v0"
    if env_id not in gym.registry:
        pytest.skip(f"{env_id} is not registered yet")
    e = gym.make(env_id)
    try:
        obs, _ = e.reset(seed=0)
        assert e.unwrapped.task_spec.t_c == 21.0
        assert e.spec is not None and e.spec.id == env_id
        obs, *_ = e.step(np.zeros(3, dtype=np.float32))
        assert obs.shape == (20,)
    finally:
        e.close()


def test_gains_are_configurable():
    e = MultiUAVPayloadEnv(gains=ControllerGains(k_uav=1600.0, k_uav_rate=60.0))
    try:
        e.reset(seed=0)
        e.step(np.array([0.5, 0.0, 0.0]))
        assert e.controller.gains.k_uav == 1600.0
    finally:
        e.close()


def test_human_mode_without_display_raises_instead_of_exiting(monkeypatch):
    """pybullet ends the process when its GUI cannot connect; the env checks first."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    with pytest.raises(RuntimeError, match="display"):
        MultiUAVPayloadEnv(render_mode="human")


def test_three_uavs():
    """N = 3 (UAVs on a circle): hovers, and the tube-centre policy completes the task."""
    e = MultiUAVPayloadEnv(n_uavs=3)
    try:
        assert e.n_uavs == 3 and p.getNumJoints(e.body, physicsClientId=e._cid) == 6
        assert e.params.thrust_to_weight >= 2.0
        pol = TubeCentrePolicy(e)
        obs, _ = e.reset(seed=0)
        while True:
            obs, _, term, trunc, info = e.step(pol(obs))
            if term or trunc:
                break
        assert info["is_success"] and not info["spec"]["violated"]
    finally:
        e.close()


# --------------------------------------------------------------------------------------------
# contact queries: skipped only where no contact can exist
# --------------------------------------------------------------------------------------------
def test_collision_radius_bounds_the_vehicle_in_any_pose():
    """Every collision shape lies within collision_radius() of the payload position for any
    attitude and gimbal angles: placed that far above the floor, no pose reaches it (and
    some pose comes close, so the bound is not loose)."""
    for n in (3, 4):
        e = MultiUAVPayloadEnv(n_uavs=n, course=PayloadCourse(obstacles=()))
        try:
            cid, body = e._cid, e.body
            R = e.params.collision_radius()
            z_floor = e.course.room_lower[2]
            rng = np.random.default_rng(n)
            closest = math.inf
            for _ in range(150):
                q = rng.normal(size=4)
                q /= np.linalg.norm(q)
                p.resetBasePositionAndOrientation(body, [5.0, 2.0, z_floor + R + 1e-4],
                                                  q.tolist(), physicsClientId=cid)
                for j in e._joints:
                    p.resetJointState(body, j, rng.uniform(-1.75, 1.75), 0.0,
                                      physicsClientId=cid)
                pts = p.getClosestPoints(body, e.floor, 0.5, physicsClientId=cid)
                d = min((pt[8] for pt in pts), default=0.5)
                assert d >= 0.0, (n, q, d)
                closest = min(closest, d)
            assert closest < 0.1 * R, closest
        finally:
            e.close()


def _wall_crash(e, seed=7):
    """Hold z = 0.6 m and accelerate towards the low wall: a physical collision."""
    e.reset(seed=seed)
    while True:
        x = e.payload_position
        v = e.payload_velocity
        a = [0.3, -(x[1] - 1.2) - v[1], -2.0 * (x[2] - 0.6) - 1.5 * v[2]]
        obs, _, term, trunc, info = e.step(np.clip(a, -1.0, 1.0))
        if term or trunc:
            return obs, info, e.t


def test_contact_query_gating_changes_nothing():
    """Skipping the contact query far from the floor and the obstacles gives the same
    episode, to the bit, as querying at every physics step; the crash is a collision."""
    gated = MultiUAVPayloadEnv()
    every = MultiUAVPayloadEnv()
    try:
        every._near_boxes = np.array([[-np.inf] * 3 + [np.inf] * 3])  # query always
        a = _wall_crash(gated)
        b = _wall_crash(every)
        assert a[1]["spec"]["violation"] == "collision" and a[2] < 5.0
        assert b[1]["spec"]["violation"] == "collision"
        assert a[2] == b[2]
        np.testing.assert_array_equal(a[0], b[0])
    finally:
        gated.close()
        every.close()
