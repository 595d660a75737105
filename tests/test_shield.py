"""STTCBFShield: safety the hard way (property tests), the QP it solves, its info and errors."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from strategies import default_spec, feasible_specs

import sttcbf_gym  # noqa: F401 - registers the environments
from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.controllers import AdversarialPolicy, RandomPolicy, ZeroPolicy, make_policy
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.stress import SquareWave
from sttcbf_gym.tube import InfeasibleSpecError, synthesize_tube
from sttcbf_gym.viability import ViabilityError

POLICIES = ("zero", "random", "adversarial", "adversarial-mixed")
#: the disturbance modes every property test runs: smooth random, bang-bang against the
#: barrier, and a user callable (a square wave at the bound on every axis)
MODES = ("random", "worst", "callable")


def disturbance(mode: str, w_bar: float, n_out: int):
    """The env's ``disturbance`` argument for ``mode`` (the callable at the bound w_bar)."""
    return SquareWave(w_bar, n_out, np.random.default_rng(7)) if mode == "callable" else mode


def run_episode(env: gym.Env, policy, seed: int, n_sub: int = 8) -> dict:
    """Run one episode; check b and the spec at every control step and between them."""
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    spec = base.task_spec
    out = {"b_min": math.inf, "b_min_sub": math.inf, "violations": 0, "unsafe": 0,
           "outside": 0, "unverified": 0, "steps": 0, "success": False}
    while True:
        obs, _, term, trunc, info = env.step(policy(obs))
        out["steps"] += 1
        sh = info.get("shield")
        if sh is not None:
            out["unverified"] += not sh["verified"]
        t = base.shield_time()
        y, _ = base.shield_output()
        out["b_min"] = min(out["b_min"], float(base.barrier.value(t, y)))
        times, states = base.trajectory(n_sub)
        pos = states[:, :2]
        out["b_min_sub"] = min(out["b_min_sub"], float(base.barrier.value(times, pos).min()))
        for tj, pj in zip(times, pos):  # noqa: B905
            out["unsafe"] += spec.in_unsafe(pj, float(tj))
            out["outside"] += not spec.X.contains(pj)
        out["violations"] += info["cost"]
        if term or trunc:
            out["success"] = bool(info["is_success"])
            out["in_T"] = spec.target_set.contains(y)
            return out


def point_mass_episode_b_min(sh: STTCBFShield, env: PointMassEnv, policy, seed: int) -> float:
    """One shielded point-mass episode; min of b over 8 exact sub-steps of every period."""
    obs, _ = sh.reset(seed=seed)
    b_min = math.inf
    while True:
        a = policy(obs)
        sub = env.substeps(sh.filter(a).executed_action, 8)
        times = env.t + np.linspace(0, env.control_period, 9)
        b_min = min(b_min, float(env.barrier.value(times, sub).min()))
        obs, _, term, trunc, info = sh.step(a)
        assert not term, info
        if trunc:
            return b_min


# --------------------------------------------------------------------------------------------
# property tests: random layouts, random x0, random / adversarial / zero policies, disturbance
# at its declared bound, default control period
# --------------------------------------------------------------------------------------------
_envs: dict[tuple[int, str], STTCBFShield] = {}


def _shielded_random_layout(n_obstacles: int, mode: str) -> STTCBFShield:
    if (n_obstacles, mode) not in _envs:
        _envs[n_obstacles, mode] = STTCBFShield(
            OmniRobotPTRASEnv(random_layout=True, n_obstacles=n_obstacles,
                              disturbance=disturbance(mode, 0.05, 3))
        )
    return _envs[n_obstacles, mode]


@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=70, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_obstacles=st.integers(1, 4),
    policy=st.sampled_from(POLICIES),
)
def test_shield_keeps_spec_on_random_layouts(
    mode: str, seed: int, n_obstacles: int, policy: str
) -> None:
    env = _shielded_random_layout(n_obstacles, mode)
    assert env.unwrapped.w_bar == 0.05  # the disturbance is on, at its declared bound
    out = run_episode(env, make_policy(policy, env, seed), seed)
    assert out["b_min"] >= 0.0, out
    assert out["b_min_sub"] >= 0.0, out
    assert out["unsafe"] == 0 and out["outside"] == 0 and out["violations"] == 0, out
    assert out["success"] and out["in_T"], out
    assert out["unverified"] == 0, out


@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=350, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_obstacles=st.integers(1, 5),
    policy=st.sampled_from(POLICIES),
)
def test_shield_keeps_spec_on_random_layouts_slow(
    mode: str, seed: int, n_obstacles: int, policy: str
) -> None:
    test_shield_keeps_spec_on_random_layouts.hypothesis.inner_test(mode, seed, n_obstacles, policy)


def test_default_spec_all_policies_many_seeds() -> None:
    env = STTCBFShield(gym.make("OmniRobotPTRAS-v0"))
    for policy in POLICIES:
        for seed in range(5):
            out = run_episode(env, make_policy(policy, env, seed), seed)
            assert out["b_min_sub"] >= 0.0 and out["violations"] == 0, (policy, seed, out)
            assert out["success"], (policy, seed, out)


def test_without_shield_the_same_episodes_violate() -> None:
    """The spec is not met by itself: unshielded random/adversarial policies fail."""
    failures = 0
    total = 0
    for n_obstacles in (2, 3):
        env = OmniRobotPTRASEnv(random_layout=True, n_obstacles=n_obstacles)
        for policy in ("random", "adversarial"):
            for seed in range(10):
                pol = make_policy(policy, env, seed)
                obs, _ = env.reset(seed=seed)
                pol.reset(seed)
                while True:
                    obs, _, term, trunc, info = env.step(pol(obs))
                    if term or trunc:
                        break
                total += 1
                failures += not info["is_success"]
    assert failures >= total // 2, f"only {failures} of {total} unshielded episodes failed"


@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=15, deadline=None)
@given(case=feasible_specs(dims=(2, 3), max_windows=3, max_obstacles=3, with_accel=False))
def test_shield_on_point_mass_feasible_specs(mode: str, case) -> None:
    """Any spec the synthesis certifies is kept by the shield on a single integrator in 2-D/3-D."""
    if case.x0 is not None:
        S = case.spec.initial_set
        # a start closer to the edge of S than the disturbance drifts in one period cannot be
        # kept inside a tube that must start inside S (the environments keep such a margin)
        assume(float(min((case.x0 - S.lower).min(), (S.upper - case.x0).min())) >= 0.01)
    try:
        tube = synthesize_tube(case.spec, x0=case.x0, max_rate=case.max_rate)
    except InfeasibleSpecError:
        return  # counted and reported by test_tube.py
    u_max = 2.0 * case.max_rate + 0.5
    try:
        env = PointMassEnv(case.spec, 1, 0.05, u_max, disturbance_bound=0.05, tube=tube,
                           x0=case.x0 if case.x0 is not None else tube.center_radius(0.0, 0)[0],
                           disturbance=disturbance(mode, 0.05, case.spec.n))
    except ValueError as exc:
        # a tube made without the env's start threshold can leave x0 below it: refused by
        # name (finding 4), never started outside C(0)
        assert "x0_barrier_threshold" in str(exc), str(exc)
        return
    sh = STTCBFShield(env)
    try:
        sh.reset(seed=0)
    except ViabilityError:
        # a tube synthesized without the viability constraints may fail them (e.g. a start
        # near the edge of S): refused at reset with the failing inequality named, which is
        # one of the two allowed outcomes (docs/theory.md §10)
        return
    for policy in (RandomPolicy(env.action_space, 1), AdversarialPolicy(env)):
        assert point_mass_episode_b_min(sh, env, policy, seed=0) >= 0.0
        assert case.spec.windows[-1].box.contains(env.y)


# --------------------------------------------------------------------------------------------
# the QP itself
# --------------------------------------------------------------------------------------------
def test_zero_reference_is_the_papers_min_norm_qp() -> None:
    """ZeroPolicy under the shield solves min u^T K u s.t. the CBF row and the box."""
    qpsolvers = pytest.importorskip("qpsolvers")
    env = STTCBFShield(gym.make("OmniRobotPTRAS-v0"), verify=False)
    obs, _ = env.reset(seed=3)
    pol = ZeroPolicy(env.action_space)
    checked = 0
    for _ in range(160):
        a_row, beta, _ = env.row()
        lo, hi = env.lo, env.hi
        u_ref = qpsolvers.solve_qp(
            np.eye(3), np.zeros(3), -a_row[None, :], np.array([-beta]), lb=lo, ub=hi,
            solver="daqp",
        )
        d = env.filter(pol(obs))
        if u_ref is not None:
            np.testing.assert_allclose(d.u_executed, u_ref, atol=1e-6)
            checked += 1
        obs, _, term, trunc, _ = env.step(pol(obs))
        if term or trunc:
            break
    assert checked > 100


def test_fast_and_proxsuite_backends_agree() -> None:
    e1 = STTCBFShield(gym.make("OmniRobotPTRAS-v0"), backend="fast")
    e2 = STTCBFShield(gym.make("OmniRobotPTRAS-v0"), backend="proxsuite")
    rng = np.random.default_rng(0)
    e1.reset(seed=5)
    e2.reset(seed=5)
    for _ in range(150):
        a = rng.uniform(-1, 1, 3)
        d1, d2 = e1.filter(a), e2.filter(a)
        np.testing.assert_allclose(d1.executed_action, d2.executed_action, atol=1e-6)
        _, _, t1, tr1, _ = e1.step(a)
        e2.step(a)
        if t1 or tr1:
            break


def test_relaxed_when_inputs_too_weak_and_flagged() -> None:
    """Input bounds too tight for the row: slack QP, executed, flagged, never raw."""
    env = STTCBFShield(OmniRobotPTRASEnv(v_max=2.0), verify=False)
    env.reset(seed=0)
    # shrink the shield's input box only (the core's box rows: lower, upper)
    env._rf.box[:2] *= 1e-3
    seen = 0
    for _ in range(40):
        _, _, term, trunc, info = env.step(np.ones(3))
        sh = info["shield"]
        if sh["status"] == "relaxed":
            seen += 1
            assert sh["slack"] > 0
            assert np.all(np.abs(sh["executed_action"]) <= 1e-3 + 1e-12)
            assert not np.allclose(sh["executed_action"], sh["policy_action"])
        if term or trunc:
            break
    assert seen > 0


# --------------------------------------------------------------------------------------------
# the HO-CBF row (relative degree 2)
# --------------------------------------------------------------------------------------------
def test_ho_cbf_row_matches_finite_differences() -> None:
    """a^T u - beta == b_ddot + (k1 + k2) b_dot + k1 k2 b along y_ddot = u (w = 0)."""
    spec = default_spec()
    tube = synthesize_tube(spec, max_rate=1.5, max_accel=1.5)
    env = PointMassEnv(spec, 2, 0.05, 3.0, 0.0, tube=tube)
    # the row identity does not depend on viability (this tube fails braking_width, §10.6)
    sh = STTCBFShield(env, k1=1.5, k2=2.5, viability=False)
    sh.reset(seed=0)
    bar = STTBarrier(tube, 2.0, 2.0)
    rng = np.random.default_rng(1)
    for _ in range(25):
        t = rng.uniform(0.5, 7.5)
        c, r = tube.center_radius(t, 0)[:2]
        y0 = c + rng.uniform(-0.6, 0.6, 2) * r
        v0 = rng.uniform(-1, 1, 2)
        u = rng.uniform(-3, 3, 2)
        env.t, env.y, env.v = t, y0, v0
        a_row, beta, _ = sh.row()
        h = 1e-4

        def bb(s: float, y0=y0, v0=v0, u=u, t=t) -> float:
            p = y0 + v0 * s + 0.5 * u * s * s
            return float(bar.value(t + s, p))

        b0, bp, bm = bb(0.0), bb(h), bb(-h)
        bdot = (bp - bm) / (2 * h)
        bddot = (bp - 2 * b0 + bm) / (h * h)
        psi2 = bddot + (sh.k1 + sh.k2) * bdot + sh.k1 * sh.k2 * b0
        assert abs((a_row @ u - beta) - psi2) <= 1e-4 * (1 + abs(psi2)), (a_row @ u - beta, psi2)


# --------------------------------------------------------------------------------------------
# info, errors, penalty, Monitor
# --------------------------------------------------------------------------------------------
def test_info_keys_and_types() -> None:
    env = STTCBFShield(gym.make("OmniRobotPTRAS-v0"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3))
    sh = info["shield"]
    for key in ("policy_action", "executed_action", "intervened", "correction_norm", "b",
                "slack", "status", "verified", "backend"):
        assert key in sh
    # wall-clock time is not deterministic: it is accumulated in shield.timing, not in info
    assert "solve_time" not in sh
    assert sh["status"] in ("optimal", "relaxed", "backup")
    assert isinstance(sh["intervened"], bool)
    assert env.timing["env_steps"] == 1 and env.timing["filter_s"] > 0


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(2), "shape"),
        (np.array([np.nan, 0, 0]), "finite"),
        (np.array([np.inf, 0, 0]), "finite"),
        ("abc", "numeric"),
    ],
)
def test_bad_actions_raise_and_leave_state(action, message) -> None:
    env = STTCBFShield(gym.make("OmniRobotPTRAS-v0"))
    env.reset(seed=0)
    before = env.unwrapped.state.copy(), env.unwrapped.t
    with pytest.raises(ValueError, match=message):
        env.step(action)
    np.testing.assert_array_equal(env.unwrapped.state, before[0])
    assert env.unwrapped.t == before[1]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"alpha": -1.0}, "alpha"),
        ({"alpha": 100.0}, "alpha \\* control_period"),
        ({"k1": 0.0}, "k1"),
        ({"n_verify": 0}, "n_verify"),
        ({"b_margin": -0.1}, "b_margin"),
        ({"backend": "nope"}, "nope"),
        ({"K": np.array([[1.0, 0.5, 0], [0.5, 1.0, 0], [0, 0, 1.0]])}, "diagonal"),
        ({"a2": 0.5}, "a2"),
    ],
)
def test_bad_parameters(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        env = STTCBFShield(gym.make("OmniRobotPTRAS-v0"), **kwargs)
        env.reset(seed=0)


def test_protocol_required() -> None:
    with pytest.raises(TypeError, match="protocol"):
        STTCBFShield(gym.make("CartPole-v1"))


def test_correction_penalty_reaches_monitor() -> None:
    from stable_baselines3.common.monitor import Monitor

    rewards = {}
    for pen in (0.0, 5.0):
        env = Monitor(STTCBFShield(OmniRobotPTRASEnv(), correction_penalty=pen))
        env.reset(seed=1)
        pol = AdversarialPolicy(env)
        obs = None
        while True:
            obs, _, term, trunc, info = env.step(pol(obs))
            if term or trunc:
                break
        rewards[pen] = info["episode"]["r"]
    assert rewards[5.0] < rewards[0.0]


def test_verification_is_what_keeps_b_nonnegative() -> None:
    """The naive continuous-time row at dt = 0.05 s lets b go negative; the verified one not."""
    results = {}
    for verify in (False, True):
        env = STTCBFShield(OmniRobotPTRASEnv(), verify=verify, alpha=20.0)
        worst = math.inf
        for seed in range(6):
            out = run_episode(env, AdversarialPolicy(env), seed)
            worst = min(worst, out["b_min_sub"])
        results[verify] = worst
    assert results[True] >= 0.0
    assert results[False] < 0.0, results


@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=6, deadline=None)
@given(case=feasible_specs(dims=(2, 3), max_windows=3, max_obstacles=2, moving=False,
                           with_x0=False, with_accel=True), seed=st.integers(0, 1000))
def test_relative_degree_2_shield_on_double_integrator(mode: str, case, seed: int) -> None:
    """HO-CBF shield on y_ddot = u + w: random and adversarial policies keep b >= 0."""
    accel = case.max_accel if case.max_accel is not None else 1.0
    try:
        tube = synthesize_tube(case.spec, max_rate=case.max_rate, max_accel=accel)
    except InfeasibleSpecError:
        return
    x0 = tube.center_radius(0.0, 0)[0]
    env = PointMassEnv(case.spec, 2, 0.05, u_max=max(2.0, 4.0 * accel),
                       disturbance_bound=0.05, tube=tube, x0=x0,
                       disturbance=disturbance(mode, 0.05, case.spec.n))
    # relative degree 2 has no viability theorem (docs/theory.md): unverified steps can occur;
    # they execute the backup and are counted ("warn"), and the claim here is b >= 0 densely
    sh = STTCBFShield(env, on_unverified="warn")
    try:
        sh.reset(seed=seed)
    except ViabilityError as exc:  # outside Theorem V2 (docs/theory.md §10.6): named refusal
        assert "braking" in str(exc) or "start" in str(exc)
        return
    for policy in (RandomPolicy(env.action_space, seed), AdversarialPolicy(env)):
        assert point_mass_episode_b_min(sh, env, policy, seed=seed) >= 0.0
        assert case.spec.windows[-1].box.contains(env.y)
