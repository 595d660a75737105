"""Tests of the omnidirectional-robot PT-RAS environment (sttcbf_gym.envs.omni_robot)."""

from __future__ import annotations

import math
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import quad, solve_ivp

import sttcbf_gym  # noqa: F401 - registers OmniRobotPTRAS-v0
from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.envs.layouts import random_obstacles
from sttcbf_gym.envs.omni_robot import OBS_NAMES, OmniRobotPTRASEnv
from sttcbf_gym.envs.omni_robot import default_spec as omni_default_spec
from sttcbf_gym.protocol import check_protocol
from sttcbf_gym.spec import Box, ReachWindow, Spec
from sttcbf_gym.tube import InfeasibleSpecError


# ------------------------------------------------------------------------------------------
# fixtures and helpers
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def env() -> OmniRobotPTRASEnv:
    e = OmniRobotPTRASEnv()
    yield e
    e.close()


@pytest.fixture(scope="module")
def env_nodist() -> OmniRobotPTRASEnv:
    e = OmniRobotPTRASEnv(disturbance_bound=0.0)
    yield e
    e.close()


def tiny_spec() -> Spec:
    """X = [0, 2]^2, S = [0, 0.5]^2, T = [0.6, 1.1] x [0, 0.5], t_c = 2 s, no obstacles."""
    return Spec.ptras(Box([0, 0], [2, 2]), Box([0, 0], [0.5, 0.5]), Box([0.6, 0], [1.1, 0.5]), 2.0)


def rhs(env: OmniRobotPTRASEnv, u: np.ndarray):
    v1, v2, om = u

    def f(t: float, x: np.ndarray) -> np.ndarray:
        w = env.disturbance(t)
        c, s = math.cos(x[2]), math.sin(x[2])
        return np.array([c * v1 - s * v2 + w[0], s * v1 + c * v2 + w[1], om + w[2]])

    return f


# ------------------------------------------------------------------------------------------
# checkers and registration
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs", [{}, {"random_layout": True, "x0_sampling": "barrier"}])
def test_gymnasium_env_checker_no_warnings(kwargs) -> None:
    e = gym.make("OmniRobotPTRAS-v0", **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(e.unwrapped)
    e.close()


def test_sb3_env_checker_no_warnings() -> None:
    from stable_baselines3.common.env_checker import check_env

    e = OmniRobotPTRASEnv()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(e, warn=True)
    e.close()


def test_gym_make_after_import() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e = gym.make("OmniRobotPTRAS-v0", disturbance_bound=0.02)
        obs, _info = e.reset(seed=0)
        assert e.observation_space.contains(obs)
        obs, *_ = e.step(e.action_space.sample())
        assert e.observation_space.contains(obs)
    assert isinstance(e.unwrapped, OmniRobotPTRASEnv)
    assert e.unwrapped.w_bar == 0.02
    # env.spec is Gymnasium's EnvSpec; the task spec lives in task_spec
    assert e.spec is not None and e.spec.id == "OmniRobotPTRAS-v0"
    assert isinstance(e.unwrapped.task_spec, Spec)
    e.close()


def test_default_spec_and_tube(env: OmniRobotPTRASEnv) -> None:
    s = omni_default_spec()
    assert s == env.task_spec
    assert s.X == Box([0, 0], [5, 5]) and s.initial_set == Box([0, 0], [1, 1])
    assert s.target_set == Box([4, 4], [5, 5]) and s.t_c == 8.0
    assert [u.box for u in s.unsafe] == [Box([1.5, 0], [2.5, 2.2]), Box([2.8, 3.0], [3.8, 5.0])]
    cert = env._base_tube.certificate
    assert cert.certified, cert
    assert env.max_steps == 160
    assert env.metadata["render_fps"] == 20
    w_eff = 0.05 + math.sqrt(2) * 2.0 * 0.05 * 0.05
    assert env.disturbance_bound == pytest.approx(w_eff, rel=1e-15)
    assert env.tube_max_rate == pytest.approx(0.9 * (2.0 / math.sqrt(2) - w_eff), rel=1e-15)
    assert len(OBS_NAMES) == env.observation_space.shape[0] == 14


# ------------------------------------------------------------------------------------------
# determinism
# ------------------------------------------------------------------------------------------
def _rollout(e: OmniRobotPTRASEnv, seed: int, actions: np.ndarray) -> list:
    obs, info = e.reset(seed=seed)
    out = [(obs.copy(), info["x"].copy())]
    for a in actions:
        obs, r, term, trunc, info = e.step(a)
        out.append((obs.copy(), info["x"].copy(), r, term, trunc))
        if term or trunc:
            break
    return out


def test_seeded_determinism_bitwise() -> None:
    actions = np.random.default_rng(5).uniform(-0.3, 0.3, (80, 3)).astype(np.float32)
    e1, e2 = OmniRobotPTRASEnv(), OmniRobotPTRASEnv()
    for seed in (0, 1, 7):
        a, b = _rollout(e1, seed, actions), _rollout(e2, seed, actions)
        c = _rollout(e1, seed, actions)  # same env, re-seeded
        assert len(a) == len(b) == len(c)
        for ra, rb, rc in zip(a, b, c, strict=True):
            for xa, xb, xc in zip(ra, rb, rc, strict=True):
                assert np.array_equal(np.asarray(xa), np.asarray(xb))
                assert np.array_equal(np.asarray(xa), np.asarray(xc))
    # different seeds give different starts and disturbances
    o0, _ = e1.reset(seed=0)
    o1, _ = e1.reset(seed=1)
    assert not np.array_equal(o0, o1)


# ------------------------------------------------------------------------------------------
# dynamics and disturbance
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("w_bar", [0.05, 0.3, 0.0])
def test_integrator_matches_solve_ivp(w_bar: float) -> None:
    e = OmniRobotPTRASEnv(disturbance_bound=w_bar, control_period=0.1, v_max=3.0)
    e.reset(seed=3, options={"x0": [0.5, 0.5], "theta0": 0.4})
    rng = np.random.default_rng(11)
    actions = rng.uniform(-0.25, 0.25, (12, 3))
    actions[3, 2] = 0.0  # omega = 0
    actions[4, 2] = 1.0  # full turn rate
    for a in actions:
        x_prev, t_prev = e.state, e.t
        _, _, term, trunc, _ = e.step(a)
        u = e.action_to_input(a)
        sol = solve_ivp(rhs(e, u), (t_prev, e.t), x_prev, method="DOP853", rtol=1e-11, atol=1e-11)
        assert np.max(np.abs(sol.y[:, -1] - e.state)) < 1e-9
        # the substep helper uses the same integrator
        ts, xs = e.trajectory(5)
        assert np.array_equal(xs[0], x_prev) and np.array_equal(xs[-1], e.state)
        assert ts[0] == t_prev and ts[-1] == e.t
        sol = solve_ivp(
            rhs(e, u),
            (t_prev, e.t),
            x_prev,
            method="DOP853",
            rtol=1e-11,
            atol=1e-11,
            t_eval=ts,
        )
        assert np.max(np.abs(sol.y.T - xs)) < 1e-9
        assert not term and not trunc


def test_disturbance_bounded_and_integral() -> None:
    for w_bar in (0.05, 0.4):
        e = OmniRobotPTRASEnv(disturbance_bound=w_bar, v_max=3.0)
        for seed in range(5):
            e.reset(seed=seed)
            t = np.linspace(0.0, 40.0, 200_001)
            w = e.disturbance(t)
            assert w.shape == (t.size, 3)
            assert np.max(np.abs(w)) <= w_bar
            assert np.max(np.abs(w)) > 0.3 * w_bar  # not trivially small
            for j in range(3):
                ref = quad(lambda s, e=e, j=j: float(e.disturbance(s)[j]), 0.3, 1.7, epsabs=1e-13)[
                    0
                ]
                assert e.disturbance_integral(0.3, 1.7)[j] == pytest.approx(ref, abs=1e-12)
    e = OmniRobotPTRASEnv(disturbance_bound=0.0)
    e.reset(seed=0)
    assert np.all(e.disturbance(np.linspace(0, 8, 1001)) == 0.0)
    assert np.all(e.disturbance_integral(0.0, 8.0) == 0.0)


def test_zero_disturbance_step_is_nominal(env_nodist: OmniRobotPTRASEnv) -> None:
    e = env_nodist
    e.reset(seed=2, options={"x0": [0.5, 0.5], "theta0": 1.0})
    x = e.state
    e.step(np.zeros(3, dtype=np.float32))
    assert np.array_equal(e.state, x)  # w = 0 exactly: the robot does not move


# ------------------------------------------------------------------------------------------
# input validation
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(2, dtype=np.float32), r"shape \(3,\)"),
        (np.zeros((1, 3)), r"shape \(3,\)"),
        ([0.1, 0.2, 0.3, 0.4], r"shape \(3,\)"),
        ("abc", "numeric array"),
        (np.array([0.0, np.nan, 0.0]), "finite"),
        (np.array([np.inf, 0.0, 0.0], dtype=np.float32), "finite"),
        (np.array([0.0, 0.0, 1.5]), r"component 2 = 1.5 is outside \[-1, 1\]"),
        ([-1.01, 0.0, 0.0], r"component 0 = -1.01 is outside"),
    ],
)
def test_bad_action_raises_and_leaves_state(env: OmniRobotPTRASEnv, action, match) -> None:
    env.reset(seed=0)
    env.step(np.zeros(3, dtype=np.float32))
    x, t, k = env.state, env.t, env._k
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert np.array_equal(env.state, x) and env.t == t and env._k == k


def test_action_within_tolerance_accepted(env: OmniRobotPTRASEnv) -> None:
    env.reset(seed=0)
    env.step(np.array([1.0 + 5e-7, -1.0 - 5e-7, 1.0]))
    env.step([0.0, 0.0, 0.0])  # lists are accepted too


def test_step_order_errors() -> None:
    e = OmniRobotPTRASEnv()
    with pytest.raises(RuntimeError, match="reset"):
        e.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="step"):
        e.reset(seed=0)
        e.trajectory()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"spec": "default"}, "spec must be"),
        ({"control_period": 0.0}, "control_period"),
        ({"control_period": -0.1}, "control_period"),
        ({"control_period": 0.03}, "control_period .* whole number"),
        ({"control_period": 9.0}, "control_period"),
        ({"control_period": float("nan")}, "control_period"),
        ({"v_max": 0.0}, "v_max"),
        ({"v_max": "2"}, "v_max"),
        ({"omega_max": -1.0}, "omega_max"),
        ({"omega_max": float("inf")}, "omega_max"),
        ({"disturbance_bound": -0.01}, "disturbance_bound"),
        ({"disturbance_bound": 1.5}, "disturbance_bound .* too large"),
        ({"random_layout": 1}, "random_layout"),
        ({"n_obstacles": -1}, "n_obstacles"),
        ({"n_obstacles": 2.0}, "n_obstacles"),
        ({"stay_until_tc": "yes"}, "stay_until_tc"),
        ({"a1": 0.0}, "a1"),
        ({"a1": 0.5}, "a1"),
        ({"a2": 0.5}, "a2"),
        ({"tube_clearance": -0.1}, "tube_clearance"),
        ({"tube_min_width": 0.0}, "tube_min_width"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"x0_sampling": "gaussian"}, "x0_sampling"),
        ({"x0_margin": -0.1}, "x0_margin"),
        ({"x0_margin": 0.5}, "x0_margin .* no room"),
    ],
)
def test_bad_constructor_args(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        OmniRobotPTRASEnv(**kwargs)


def test_bad_spec_shapes() -> None:
    s3 = Spec.ptras(Box([0] * 3, [5] * 3), Box([0] * 3, [1] * 3), Box([4] * 3, [5] * 3), 8.0)
    with pytest.raises(ValueError, match="2-dimensional"):
        OmniRobotPTRASEnv(spec=s3)
    X = Box([0, 0], [5, 5])
    three = Spec(
        X,
        (
            ReachWindow(Box([0, 0], [1, 1]), 0.0, 0.0),
            ReachWindow(Box([2, 2], [3, 3]), 4.0, 4.0),
            ReachWindow(Box([4, 4], [5, 5]), 8.0, 8.0),
        ),
    )
    with pytest.raises(ValueError, match="exactly two reach windows"):
        OmniRobotPTRASEnv(spec=three)
    # an infeasible spec: the tube's rate bound cannot reach T in time
    far = Spec.ptras(X, Box([0, 0], [1, 1]), Box([4, 4], [5, 5]), 0.5)
    with pytest.raises(InfeasibleSpecError, match="spec"):
        OmniRobotPTRASEnv(spec=far, control_period=0.05)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"x0": [1.5, 0.5]}, "strictly inside the initial set"),
        ({"x0": [0.0, 0.5]}, "strictly inside the initial set"),
        ({"x0": [0.5, 1.0]}, "strictly inside the initial set"),
        ({"x0": [0.5, 0.5, 0.5]}, r"shape \(2,\)"),
        ({"x0": [np.nan, 0.5]}, "finite"),
        ({"x0": "centre"}, "numeric"),
        ({"theta0": np.inf}, "theta0"),
        ({"theta": 0.0}, "unknown reset option"),
    ],
)
def test_bad_reset_options(env: OmniRobotPTRASEnv, options, match) -> None:
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_reset_options_fix_start(env: OmniRobotPTRASEnv) -> None:
    _, info = env.reset(seed=4, options={"x0": [0.5, 0.4], "theta0": 0.3})
    assert np.array_equal(info["x"], [0.5, 0.4, 0.3])
    assert not info["tube_resynthesized"]
    assert env.tube is env._base_tube


# ------------------------------------------------------------------------------------------
# initial tube choice
# ------------------------------------------------------------------------------------------
def test_x0_specific_tube_when_b0_small() -> None:
    e = OmniRobotPTRASEnv()
    thr = 0.25 * (1 - math.log(2) / e.a1)
    x0 = np.array([0.05, 0.07])
    assert float(e.barrier.value(0.0, x0)) < thr
    _, info = e.reset(seed=0, options={"x0": x0})
    assert info["tube_resynthesized"] and e.tube_resynthesized == 1
    assert e.tube is not e._base_tube
    assert float(e.barrier.value(0.0, x0)) >= thr - 1e-9
    assert info["spec"]["b"] == pytest.approx(float(e.barrier.value(0.0, x0)), abs=1e-12)
    # the next central start goes back to the cached tube
    _, info = e.reset(options={"x0": [0.5, 0.5]})
    assert not info["tube_resynthesized"] and e.tube is e._base_tube
    # sampled starts always satisfy the threshold on the tube in use
    for seed in range(40):
        _, info = e.reset(seed=seed)
        assert info["spec"]["b"] >= thr - 1e-9
    assert e.reset_count == 42


class _ScriptedRNG:
    """Delegates to a Generator but returns scripted initial positions from ``uniform``."""

    def __init__(self, base: np.random.Generator, x0s: list[np.ndarray]) -> None:
        self.base, self.x0s = base, list(x0s)

    def uniform(self, low=0.0, high=1.0, size=None):
        if size is None and np.shape(low) == (2,) and self.x0s:
            return self.x0s.pop(0)
        return self.base.uniform(low, high, size)

    def __getattr__(self, name: str):
        return getattr(self.base, name)


def test_x0_margin() -> None:
    e = OmniRobotPTRASEnv()
    assert e.x0_margin == pytest.approx(e.disturbance_bound * e.control_period, rel=1e-15)
    assert OmniRobotPTRASEnv(disturbance_bound=0.0).x0_margin == 0.0
    e = OmniRobotPTRASEnv(x0_margin=0.3, x0_sampling="barrier")
    xs = np.array([e.reset(seed=s)[1]["x"][:2] for s in range(100)])
    assert xs.min() >= 0.3 and xs.max() <= 0.7
    # starts given in options only need to be strictly inside S
    e.reset(options={"x0": [0.5, 0.1]})


def test_barrier_x0_sampling_never_resynthesizes() -> None:
    e = OmniRobotPTRASEnv(x0_sampling="barrier")
    thr = 0.25 * (1 - math.log(2) / e.a1)
    xs = []
    for seed in range(60):
        _, info = e.reset(seed=seed)
        assert not info["tube_resynthesized"] and e.tube is e._base_tube
        assert info["spec"]["b"] >= thr
        xs.append(info["x"][:2])
    assert e.tube_resynthesized == 0
    xs = np.array(xs)
    assert xs.min() < 0.25 and xs.max() > 0.75  # spread over S, not only its centre
    # a start given in options still gets its own tube when it needs one
    _, info = e.reset(options={"x0": [0.03, 0.97]})
    assert info["tube_resynthesized"]


def test_infeasible_x0_is_resampled_or_rejected(monkeypatch) -> None:
    e = OmniRobotPTRASEnv()

    def fail(spec, x0):
        raise InfeasibleSpecError("forced failure")

    monkeypatch.setattr(e.starts, "synthesize", fail)
    monkeypatch.setattr(e.starts, "start_tube", lambda x0a, x0b: (None, False))  # no cell tube
    with pytest.raises(ValueError, match=r"options\['x0'\].*no certified tube.*forced failure"):
        e.reset(seed=0, options={"x0": [0.02, 0.02]})
    # a sampled start that needs its own tube is redrawn when synthesis fails
    e._np_random = _ScriptedRNG(
        np.random.default_rng(0), [np.array([0.01, 0.01])] * 2 + [np.array([0.5, 0.5])]
    )
    _, info = e.reset(options={"theta0": 0.0})
    assert e.x0_resampled == 2 and not info["tube_resynthesized"]
    assert np.array_equal(e.position, [0.5, 0.5])
    # ... and reset gives up after 20 draws
    e._np_random = _ScriptedRNG(np.random.default_rng(0), [np.array([0.01, 0.01])] * 30)
    with pytest.raises(RuntimeError, match="no certified tube found for 20 sampled"):
        e.reset()


# ------------------------------------------------------------------------------------------
# rewards and episode end
# ------------------------------------------------------------------------------------------
def test_drive_into_obstacle_terminates_with_cost() -> None:
    e = OmniRobotPTRASEnv()
    e.reset(seed=0, options={"x0": [0.8, 0.5], "theta0": 0.0})
    a = np.array([1.0, 0.0, 0.0], dtype=np.float32)
    for _ in range(40):
        _, r, term, trunc, info = e.step(a)
        if term:
            break
        assert info["cost"] == 0.0 and r > -1.0
    assert term and not trunc and info["t"] < 0.5
    assert info["cost"] == 1.0 and not info["is_success"]
    assert info["spec"]["violated"] and info["spec"]["violation"] == "unsafe"
    assert info["spec"]["min_clearance"] == 0.0
    assert r < -9.0
    assert e.task_spec.in_unsafe(info["x"][:2], info["t"])
    with pytest.raises(RuntimeError, match="episode ended"):
        e.step(a)


def test_leave_X_terminates() -> None:
    e = OmniRobotPTRASEnv(disturbance_bound=0.0)
    e.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": math.pi})
    for _ in range(40):
        obs, _, term, _, info = e.step(np.array([1.0, 0.0, 0.0]))
        if term:
            break
    assert term and info["spec"]["violation"] == "outside_X" and info["cost"] == 1.0
    assert info["x"][0] < 0.0
    assert e.observation_space.contains(obs)  # clipped into bounds


def test_reach_target_success_bonus() -> None:
    e = OmniRobotPTRASEnv(spec=tiny_spec(), disturbance_bound=0.0)
    e.reset(seed=0, options={"x0": [0.45, 0.25], "theta0": 0.0})
    d0 = math.hypot(0.45 - 0.85, 0.25 - 0.25)
    a = np.array([0.5, 0.0, 0.0])
    _obs, r, term, trunc, info = e.step(a)  # 1 m/s for 0.05 s: x1 = 0.5, not yet in T
    assert not term and not info["is_success"]
    assert r == pytest.approx(0.05 - 0.01 * 1.0 * 0.05, abs=1e-12)
    total = r
    for _ in range(5):
        _, r, term, trunc, info = e.step(a)
        total += r
        if term:
            break
    assert term and not trunc and info["is_success"] and info["cost"] == 0.0
    assert info["spec"]["reached"] and info["spec"]["reach_time"] == pytest.approx(info["t"])
    assert e.task_spec.target_set.contains(info["x"][:2])
    d_now = math.hypot(info["x"][0] - 0.85, info["x"][1] - 0.25)
    n = round(info["t"] / e.control_period)
    assert total == pytest.approx(d0 - d_now - 0.01 * n * 0.05 + 10.0, abs=1e-12)


def test_stay_until_tc() -> None:
    e = OmniRobotPTRASEnv(spec=tiny_spec(), disturbance_bound=0.0, stay_until_tc=True)
    stop = np.zeros(3)
    go = np.array([0.5, 0.0, 0.0])
    # drive in and stay: success at t_c only
    e.reset(seed=0, options={"x0": [0.45, 0.25], "theta0": 0.0})
    for k in range(e.max_steps):
        _obs, r, term, trunc, info = e.step(go if k < 4 else stop)
        if k < e.max_steps - 1:
            assert not term and not trunc and not info["is_success"]
    assert term and not trunc and info["is_success"] and r > 9.0
    assert info["t"] == e.task_spec.t_c and info["spec"]["reached"]
    # drive in, then out again: no success, truncated at t_c
    e.reset(seed=0, options={"x0": [0.45, 0.25], "theta0": 0.0})
    for k in range(e.max_steps):
        a = go if k < 4 else (-go if k < 8 else stop)
        _, _, term, trunc, info = e.step(a)
        assert not term
    assert trunc and not info["is_success"] and info["spec"]["reached"]


def test_truncation_at_tc(env_nodist: OmniRobotPTRASEnv) -> None:
    e = env_nodist
    e.reset(seed=0, options={"x0": [0.5, 0.5]})
    for k in range(e.max_steps):
        obs, _, term, trunc, info = e.step(np.zeros(3))
        assert not term
        assert trunc == (k == e.max_steps - 1)
    assert info["t"] == 8.0 and obs[4] == 1.0 and not info["is_success"]


# ------------------------------------------------------------------------------------------
# observation
# ------------------------------------------------------------------------------------------
def test_observation_entries(env: OmniRobotPTRASEnv) -> None:
    rng = np.random.default_rng(0)
    env.reset(seed=9)
    for _ in range(60):
        obs, _, term, trunc, info = env.step(rng.uniform(-0.5, 0.5, 3).astype(np.float32))
        assert env.observation_space.contains(obs)
        t, x = info["t"], info["x"]
        c, rr, cd = env.tube.center_radius(t, order=1)[:3]
        b = float(env.barrier.value(t, x[:2]))
        assert info["spec"]["b"] == pytest.approx(b, abs=1e-12)
        ref = np.concatenate(
            [
                (x[:2] - 2.5) / 2.5,
                [math.sin(x[2]), math.cos(x[2]), t / 8.0],
                np.clip((x[:2] - c) / rr, -3, 3),
                rr / 5.0,
                cd / 2.0,
                [np.clip(b, -1, 1)],
                (4.5 - x[:2]) / 5.0,
            ]
        )
        lo, hi = env.observation_space.low, env.observation_space.high
        assert np.allclose(obs, np.clip(ref, lo, hi), atol=1e-6)
        if term or trunc:
            break


def test_fast_tube_table_matches_tube(env: OmniRobotPTRASEnv) -> None:
    tube = env.tube
    ts = np.concatenate([np.linspace(0, tube.t_c, 997), tube.knots, [-1.0, 9.0]])
    for t in ts:
        c1, c2, r1, r2, cd1, cd2 = env._table(float(t))
        y, yd, _ = tube.evaluate_scalar(float(t))
        assert np.allclose([c1, c2], 0.5 * (y[2:] + y[:2]), atol=1e-12, rtol=0)
        assert np.allclose([r1, r2], 0.5 * (y[2:] - y[:2]), atol=1e-12, rtol=0)
        assert np.allclose([cd1, cd2], 0.5 * (yd[2:] + yd[:2]), atol=1e-10, rtol=0)


# ------------------------------------------------------------------------------------------
# shield protocol
# ------------------------------------------------------------------------------------------
def test_protocol_members(env: OmniRobotPTRASEnv) -> None:
    check_protocol(env)
    env.reset(seed=0)
    assert env.relative_degree == 1
    assert np.array_equal(env.input_upper, [2.0, 2.0, 1.5])
    assert np.array_equal(env.input_lower, -env.input_upper)
    y, yd = env.shield_output()
    assert yd is None and np.array_equal(y, env.state[:2])
    assert env.shield_time() == env.t == 0.0
    a = np.array([0.3, -1.0, 0.7])
    assert np.allclose(env.input_to_action(env.action_to_input(a)), a, atol=1e-15)
    f, g = env.shield_dynamics()
    th = env.state[2]
    assert np.array_equal(f, np.zeros(2))
    assert np.allclose(g, [[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0]])


def test_shield_predict_consistent_with_step(env_nodist: OmniRobotPTRASEnv) -> None:
    e = env_nodist
    rng = np.random.default_rng(1)
    e.reset(seed=1)
    for omega_a in (0.0, 1e-12, 1e-7, 0.3, -1.0, None):
        a = rng.uniform(-0.4, 0.4, 3)
        if omega_a is not None:
            a[2] = omega_a
        u = e.action_to_input(a)
        pos, bound = e.shield_predict(u, np.array([0.0, 0.5 * e.control_period, e.control_period]))
        assert pos.shape == (3, 2) and bound.shape == (2,)
        assert np.array_equal(pos[0], e.state[:2])
        e.step(a)
        assert np.max(np.abs(pos[2] - e.state[:2])) < 1e-9
        _, xs = e.trajectory(2)
        assert np.max(np.abs(pos[1] - xs[1, :2])) < 1e-9
        assert np.allclose(bound, math.hypot(u[0], u[1]))
        # the bounds cover the velocity and acceleration over the hold
        h = e.control_period / 200
        xs = e.trajectory(200)[1][:, :2]
        vel = np.diff(xs, axis=0) / h
        assert np.all(np.abs(vel) <= bound + 1e-9)
        Y, V, A = np.empty((1, 2)), np.empty(2), np.empty(2)
        x, p = e.shield_state()
        assert e.plant.predict(x, p, u, e.control_period, np.zeros(1), Y, V, A)
        assert np.array_equal(V, bound)
        acc = np.diff(xs, 2, axis=0) / (h * h)
        assert np.all(np.abs(acc) <= A + 1e-5)
        assert np.allclose(A, abs(u[2]) * math.hypot(u[0], u[1]))


def test_dynamics_g_matches_finite_differences(env_nodist: OmniRobotPTRASEnv) -> None:
    e = env_nodist
    e.reset(seed=5, options={"theta0": 2.1})
    _, g = e.shield_dynamics()
    x1, x2, th = e.state
    eps = 1e-5
    for j in range(3):
        u = np.zeros(3)
        u[j] = 1.0
        plus = e._propagate(x1, x2, th, 0.0, eps, *u)
        minus = e._propagate(x1, x2, th, 0.0, -eps, *u)
        jac = (np.array(plus[:2]) - np.array(minus[:2])) / (2 * eps)
        assert np.allclose(jac, g[:, j], atol=1e-9)


@given(
    st.floats(-2, 2),
    st.floats(-2, 2),
    st.floats(-1.5, 1.5) | st.sampled_from([0.0, 1e-14, -1e-9]),
    st.floats(-math.pi, math.pi),
)
def test_shield_predict_closed_form_property(v1: float, v2: float, om: float, th: float) -> None:
    e = _PREDICT_ENV
    e.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": th})
    taus = np.array([0.0, 0.01, 0.05])
    pos, _ = e.shield_predict(np.array([v1, v2, om]), taus)
    for tau, p in zip(taus, pos, strict=True):
        ref = e._propagate(0.5, 0.5, th, 0.0, float(tau), v1, v2, om)
        assert np.max(np.abs(p - ref[:2])) < 1e-12


_PREDICT_ENV = OmniRobotPTRASEnv(disturbance_bound=0.0)


# ------------------------------------------------------------------------------------------
# random layouts
# ------------------------------------------------------------------------------------------
def test_random_layouts() -> None:
    e1 = OmniRobotPTRASEnv(random_layout=True, n_obstacles=3)
    e2 = OmniRobotPTRASEnv(random_layout=True, n_obstacles=3)
    layouts = []
    for seed in (0, 1, 2):
        e1.reset(seed=seed)
        e2.reset(seed=seed)
        assert e1.task_spec == e2.task_spec  # equal seeds: identical layouts
        assert np.array_equal(e1.tube.coef, e2.tube.coef)
        spec = e1.task_spec
        assert len(spec.unsafe) == 3
        for u in spec.unsafe:
            assert spec.X.contains_box(u.box)
            assert not u.box.overlaps(spec.initial_set) and not u.box.overlaps(spec.target_set)
        assert e1._layout_tube.certificate.certified
        layouts.append(spec)
        obs, *_ = e1.step(np.zeros(3, dtype=np.float32))
        assert e1.observation_space.contains(obs)
    assert layouts[0] != layouts[1] and layouts[1] != layouts[2] and layouts[0] != layouts[2]


def test_random_layout_gives_up(monkeypatch) -> None:
    e = OmniRobotPTRASEnv(random_layout=True, n_obstacles=2)

    def fail(spec, x0):
        raise InfeasibleSpecError("forced failure")

    monkeypatch.setattr(e.starts, "synthesize", fail)
    with pytest.raises(RuntimeError, match=r"random_layout: no feasible layout.*forced failure"):
        e.reset(seed=0)
    assert e.layouts_rejected == 20


def test_random_obstacles_sampler() -> None:
    spec = omni_default_spec()
    a = random_obstacles(np.random.default_rng(3), spec, 4, margin=0.3)
    b = random_obstacles(np.random.default_rng(3), spec, 4, margin=0.3)
    assert a == b and len(a) == 4
    for box in a:
        for w in spec.windows:
            gap = np.maximum(np.maximum(w.box.lower - box.upper, box.lower - w.box.upper), 0)
            assert np.linalg.norm(gap) >= 0.3
    with pytest.raises(RuntimeError, match="could not place obstacle"):
        random_obstacles(np.random.default_rng(0), spec, 1, margin=10.0, max_tries=5)


# ------------------------------------------------------------------------------------------
# rendering
# ------------------------------------------------------------------------------------------
def test_render_rgb_array() -> None:
    e = OmniRobotPTRASEnv(render_mode="rgb_array")
    assert e._view is None
    e.reset(seed=0)
    assert e._view is None  # the figure is created lazily
    for _ in range(5):
        e.step(np.array([0.5, 0.5, 0.2], dtype=np.float32))
    img = e.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 100
    assert img.std() > 0
    e.reset(seed=1)
    img2 = e.render()
    assert img2.shape == img.shape and not np.array_equal(img, img2)
    e.close()
    e.close()


def test_render_without_mode_warns(env: OmniRobotPTRASEnv) -> None:
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


# ------------------------------------------------------------------------------------------
# timing (reported, not asserted)
# ------------------------------------------------------------------------------------------
def test_report_timing() -> None:
    lines = []
    for mode in ("uniform", "barrier"):
        e = OmniRobotPTRASEnv(x0_sampling=mode)
        ts = []
        for seed in range(200):
            t0 = time.perf_counter()
            e.reset(seed=seed)
            ts.append(time.perf_counter() - t0)
        lines.append(
            f"reset ({mode}): median {1e3 * np.median(ts):.3f} ms, mean {1e3 * np.mean(ts):.3f} "
            f"ms, {e.tube_resynthesized} of {e.reset_count} resets synthesized a tube"
        )
    e.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-0.05, 0.05, (5000, 3)).astype(np.float32)
    n, busy = 0, 0.0
    for a in acts:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = e.step(a)
        busy += time.perf_counter() - t0
        n += 1
        if term or trunc:
            e.reset()
    lines.append(f"step: {n / busy:,.0f} steps/s ({1e6 * busy / n:.1f} us/step)")
    print("\n" + "\n".join(lines))


def test_start_cell_tubes_hold_every_start_of_their_cell() -> None:
    """Uniform starts reuse per-cell tubes whose x0 condition covers the whole cell."""
    from sttcbf_gym.envs import omni_robot

    e = OmniRobotPTRASEnv()
    thr = e._b_threshold
    rng = np.random.default_rng(7)
    before = e.tube_resynthesized
    for seed in range(120):
        _, info = e.reset(seed=seed)
        assert info["spec"]["b"] >= thr - 1e-12
    made = e.tube_resynthesized - before
    # the cache is shared by instances with the same task: a second env synthesizes nothing
    e2 = OmniRobotPTRASEnv()
    for seed in range(120):
        e2.reset(seed=seed)
    assert e2.tube_resynthesized == 0
    assert made <= len(omni_robot._START_TUBES)
    for key, entry in list(omni_robot._START_TUBES.items()):
        if entry is None or key[:-1] != e._start_key:
            continue
        tube = entry[0]
        idx = key[-1]
        lo = [e._start_edges[i][j] for i, j in enumerate(idx)]
        hi = [e._start_edges[i][j + 1] for i, j in enumerate(idx)]
        pts = rng.uniform(lo, hi, size=(200, 2))
        corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
        b = STTBarrier(tube, e.a1, e.a2).value(0.0, np.concatenate([pts, corners]))
        assert b.min() >= thr - 1e-9, (idx, b.min())
        assert tube.certificate.inside_X >= 0 and min(tube.certificate.unsafe) >= 0
