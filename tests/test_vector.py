"""Tests of the native vector env, the batched shield and the SB3 adapter.

The central property: with the same seeds and actions, ``OmniRobotPTRASVectorEnv`` (and
``BatchedSTTCBFShield`` around it) reproduces N single ``OmniRobotPTRASEnv`` (``STTCBFShield``)
driven with Gymnasium's NEXT_STEP autoreset, sub-env i seeded with seed + i, to 1e-12.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode

import sttcbf_gym  # noqa: F401 - registers OmniRobotPTRAS-v0 (with its vector entry point)
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.envs.omni_robot_model import TubeTable
from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv, TubePool
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.shields.batched import BatchedSTTCBFShield

TOL = 1e-12
OBS_TOL = 1e-6  # observations are float32: one rounding of values up to 3
# the single and the batched shield are two implementations (numpy, compiled) of the filter:
# in closed loop their last-bit differences grow over an episode (measured: up to 8.4e-13 in
# u_executed before the robot's env model was shared, 1.4e-12 after, test seed 21)
SHIELD_TOL = 0.0  # one shield core on bitwise equal states: equal decisions


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def mixed_actions(rng: np.random.Generator, obs: np.ndarray, goal_frac: float = 0.5) -> np.ndarray:
    """Per sub-env: uniform random, or a noisy tracking of the tube's centre (which leads to T).

    From the observation (default task scales: X of size 5 m, v_max = 2 m/s): world velocity
    c_dot - 3 (x - c), rotated into the body frame.
    """
    N = obs.shape[0]
    a = rng.uniform(-1.0, 1.0, size=(N, 3))
    goal = rng.random(N) < goal_frac
    o = obs.astype(np.float64)
    v = 2.0 * o[:, 9:11] - 3.0 * o[:, 5:7] * 5.0 * o[:, 7:9]
    s, c = o[:, 2], o[:, 3]
    body = np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], axis=1) / 2.0
    a[goal, :2] = np.clip(body[goal] + 0.1 * a[goal, :2], -1.0, 1.0)
    return a


def adversarial_actions(rng: np.random.Generator, obs: np.ndarray) -> np.ndarray:
    """Full speed away from the tube centre (obs e = (x - c) / r), random turn rate."""
    N = obs.shape[0]
    e = obs[:, 5:7].astype(np.float64)
    e = np.where(np.abs(e) < 1e-3, rng.choice([-1.0, 1.0], size=e.shape), e)
    w = np.sign(e)
    s, c = obs[:, 2].astype(np.float64), obs[:, 3].astype(np.float64)
    a = np.empty((N, 3))
    a[:, 0] = c * w[:, 0] + s * w[:, 1]
    a[:, 1] = -s * w[:, 0] + c * w[:, 1]
    a[:, :2] /= np.maximum(np.abs(a[:, :2]).max(axis=1, keepdims=True), 1e-9)
    a[:, 2] = rng.uniform(-1.0, 1.0, size=N)
    return a


class NextStepSingles:
    """N single envs driven with NEXT_STEP autoreset semantics (the reference)."""

    def __init__(self, envs: list[gym.Env]) -> None:
        self.envs = envs
        self.pending = [False] * len(envs)

    def reset(self, seed: int, options: dict[str, Any] | None = None) -> tuple[np.ndarray, list]:
        out = [e.reset(seed=seed + i, options=options) for i, e in enumerate(self.envs)]
        self.pending = [False] * len(self.envs)
        return np.array([o for o, _ in out]), [i for _, i in out]

    def step(self, actions: np.ndarray) -> tuple[Any, ...]:
        obs, rew, te, tr, infos = [], [], [], [], []
        for i, e in enumerate(self.envs):
            if self.pending[i]:
                o, inf = e.reset()
                r, t1, t2 = 0.0, False, False
            else:
                o, r, t1, t2, inf = e.step(actions[i])
            self.pending[i] = bool(t1 or t2)
            obs.append(o)
            rew.append(float(r))
            te.append(bool(t1))
            tr.append(bool(t2))
            infos.append(inf)
        return np.array(obs), np.array(rew), np.array(te), np.array(tr), infos


def assert_env_info_matches(vinfo: dict[str, Any], infos: list[dict[str, Any]]) -> None:
    for i, inf in enumerate(infos):
        assert bool(vinfo["is_success"][i]) == bool(inf["is_success"])
        assert vinfo["cost"][i] == inf["cost"]
        assert vinfo["t"][i] == pytest.approx(inf["t"], abs=1e-15)
        np.testing.assert_allclose(vinfo["x"][i], inf["x"], rtol=0, atol=TOL)
        vs, ss = vinfo["spec"], inf["spec"]
        assert bool(vs["reached"][i]) == ss["reached"]
        assert bool(vs["violated"][i]) == ss["violated"]
        assert vs["violation"][i] == ss["violation"]
        if ss["reach_time"] is None:
            assert math.isnan(vs["reach_time"][i])
        else:
            assert vs["reach_time"][i] == pytest.approx(ss["reach_time"], abs=1e-15)
        if math.isinf(ss["min_clearance"]):
            assert math.isinf(vs["min_clearance"][i])
        else:
            assert vs["min_clearance"][i] == pytest.approx(ss["min_clearance"], abs=TOL)
        assert vs["b"][i] == pytest.approx(ss["b"], abs=TOL)
        # present exactly on resets (its value depends on which env synthesized a start-cell
        # tube first: the cache is shared by all envs of the process)
        mask = vinfo.get("_tube_resynthesized")
        assert ("tube_resynthesized" in inf) == (mask is not None and bool(mask[i]))


def run_equivalence(
    venv: gym.vector.VectorEnv,
    ref: NextStepSingles,
    steps: int,
    seed: int,
    policy: str = "mixed",
    shielded: bool = False,
) -> dict[str, int]:
    rng = np.random.default_rng(seed + 1000)
    obs_v, info_v = venv.reset(seed=seed)
    obs_s, infos = ref.reset(seed)
    np.testing.assert_allclose(obs_v, obs_s, rtol=0, atol=OBS_TOL)
    assert_env_info_matches(info_v, infos)
    counts = {"ends": 0, "success": 0, "violations": 0, "interventions": 0, "rounds": 0}
    for _ in range(steps):
        a = mixed_actions(rng, obs_s) if policy == "mixed" else rng.uniform(-1, 1, (len(infos), 3))
        obs_v, r_v, te_v, tr_v, info_v = venv.step(a)
        obs_s, r_s, te_s, tr_s, infos = ref.step(a)
        np.testing.assert_array_equal(te_v, te_s)
        np.testing.assert_array_equal(tr_v, tr_s)
        np.testing.assert_allclose(r_v, r_s, rtol=0, atol=TOL)
        np.testing.assert_allclose(obs_v, obs_s, rtol=0, atol=OBS_TOL)
        assert_env_info_matches(info_v, infos)
        counts["ends"] += int(te_s.sum() + tr_s.sum())
        counts["success"] += sum(bool(i["is_success"]) for i in infos)
        counts["violations"] += sum(i["cost"] > 0 for i in infos)
        if shielded:
            vs = info_v["shield"]
            for i, inf in enumerate(infos):
                assert bool(info_v["_shield"][i]) == ("shield" in inf)
                if "shield" not in inf:
                    continue
                ss = inf["shield"]
                np.testing.assert_allclose(
                    vs["executed_action"][i], ss["executed_action"], rtol=0, atol=SHIELD_TOL
                )
                np.testing.assert_allclose(
                    vs["u_executed"][i], ss["u_executed"], rtol=0, atol=SHIELD_TOL
                )
                np.testing.assert_allclose(vs["policy_action"][i], ss["policy_action"], atol=0)
                for key in ("status", "verified", "intervened", "rounds", "backend"):
                    assert vs[key][i] == ss[key], (key, vs[key][i], ss[key])
                for key in ("b", "correction_norm", "slack", "tightening"):
                    assert vs[key][i] == pytest.approx(ss[key], rel=TOL, abs=SHIELD_TOL), key
                if math.isfinite(ss["verified_margin"]):
                    assert vs["verified_margin"][i] == pytest.approx(ss["verified_margin"], abs=TOL)
                else:
                    assert vs["verified_margin"][i] == ss["verified_margin"]
                counts["interventions"] += int(ss["intervened"])
                counts["rounds"] += int(ss["rounds"])
    return counts


# ------------------------------------------------------------------------------------------
# registration, spaces, Gymnasium vector conventions
# ------------------------------------------------------------------------------------------
def test_make_vec_builds_the_native_vector_env() -> None:
    venv = gym.make_vec(
        "OmniRobotPTRAS-v0",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        disturbance_bound=0.02,
    )
    assert isinstance(venv.unwrapped, OmniRobotPTRASVectorEnv)
    assert venv.num_envs == 3
    assert venv.unwrapped.w_bar == 0.02
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    single = OmniRobotPTRASEnv(disturbance_bound=0.02)
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    assert venv.observation_space.shape == (3, 14)
    assert venv.action_space.shape == (3, 3)
    venv.close()


def test_vector_env_conventions() -> None:
    """What gymnasium's checks look at, for a vector env: spaces, dtypes, info masks,
    seeding determinism, no reuse of returned data, and gymnasium's own vector wrappers."""
    venv = OmniRobotPTRASVectorEnv(4)
    obs1, info1 = venv.reset(seed=7)
    obs2, info2 = venv.reset(seed=7)
    assert data_equivalence(obs1, obs2, exact=True)
    for key in ("is_success", "cost", "t", "x"):
        assert data_equivalence(info1[key], info2[key], exact=True)
    for key in ("reached", "violated", "min_clearance", "b"):
        assert data_equivalence(info1["spec"][key], info2["spec"][key], exact=True)
    assert obs1.dtype == np.float32 and obs1.flags["C_CONTIGUOUS"]
    assert venv.observation_space.contains(obs1)
    obs3, _ = venv.reset(seed=8)
    assert not np.array_equal(obs1, obs3)
    rng = np.random.default_rng(0)
    prev = obs1
    for _ in range(60):
        a = rng.uniform(-1, 1, (4, 3)).astype(np.float32)
        assert venv.action_space.contains(a)
        obs, rew, te, tr, info = venv.step(a)
        assert venv.observation_space.contains(obs)
        assert obs is not prev and not np.shares_memory(obs, prev)
        assert rew.dtype == np.float64 and rew.shape == (4,)
        assert te.dtype == np.bool_ and tr.dtype == np.bool_
        for key in ("is_success", "cost", "t", "x", "spec"):
            assert info[f"_{key}"].all()
        assert info["x"].shape == (4, 3)
        assert set(info["spec"]) >= {
            "reached",
            "reach_time",
            "violated",
            "violation",
            "min_clearance",
            "b",
        }
        prev = obs
    # gymnasium's episode statistics wrapper understands the NEXT_STEP autoreset
    rec = gym.wrappers.vector.RecordEpisodeStatistics(OmniRobotPTRASVectorEnv(4))
    rec.reset(seed=1)
    episodes = 0
    for _ in range(200):
        _, _, te, tr, info = rec.step(rng.uniform(-1, 1, (4, 3)))
        if "episode" in info:
            episodes += int(info["_episode"].sum())
            assert np.all(info["episode"]["l"][info["_episode"]] >= 1)
    assert episodes >= 4
    rec.close()


def test_bad_actions_raise_and_leave_state() -> None:
    venv = OmniRobotPTRASVectorEnv(3)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((3, 3)))
    venv.reset(seed=0)
    before = venv.states
    for bad, match in (
        (np.zeros((2, 3)), "shape"),
        (np.array([[0, 0, 0], [0, np.nan, 0], [0, 0, 0]], dtype=float), "finite"),
        (np.array([[0, 0, 0], [0, 0, 0], [1.5, 0, 0]]), "outside"),
    ):
        with pytest.raises(ValueError, match=match):
            venv.step(bad)
        np.testing.assert_array_equal(venv.states, before)
    venv.step(np.full((3, 3), 1.0 + 5e-7))  # within the single env's tolerance
    with pytest.raises(ValueError, match="render_mode"):
        OmniRobotPTRASVectorEnv(2, render_mode="rgb_array")
    with pytest.raises(ValueError, match="num_envs"):
        OmniRobotPTRASVectorEnv(0)
    with pytest.raises(ValueError, match="reset option"):
        venv.reset(options={"bogus": 1})


# ------------------------------------------------------------------------------------------
# equivalence with N single envs
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"disturbance_bound": 0.0},
        {"stay_until_tc": True, "x0_sampling": "barrier"},
        {"control_period": 0.1, "omega_max": 3.0, "disturbance_bound": 0.04},
    ],
    ids=["default", "no-disturbance", "stay-barrier", "coarse-fast-turn"],
)
def test_unshielded_equivalence_with_single_envs(kwargs: dict[str, Any]) -> None:
    N, seed = 6, 11
    venv = OmniRobotPTRASVectorEnv(N, **kwargs)
    ref = NextStepSingles([OmniRobotPTRASEnv(**kwargs) for _ in range(N)])
    counts = run_equivalence(venv, ref, steps=400, seed=seed)
    assert counts["ends"] >= N  # several autoresets happened
    assert counts["violations"] > 0
    if not kwargs.get("stay_until_tc"):
        assert counts["success"] > 0


def test_unshielded_equivalence_random_layouts_and_time_limit() -> None:
    N, seed = 3, 5
    kw = {"random_layout": True, "n_obstacles": 2}
    venv = OmniRobotPTRASVectorEnv(N, max_episode_steps=60, **kw)
    envs = [gym.wrappers.TimeLimit(OmniRobotPTRASEnv(**kw), max_episode_steps=60) for _ in range(N)]
    counts = run_equivalence(venv, NextStepSingles(envs), steps=150, seed=seed)
    assert counts["ends"] >= 2 * N
    assert len(venv.tube_pool) >= N  # each episode has its own layout and tube


def _bitwise_episodes(
    venv: OmniRobotPTRASVectorEnv, ref: NextStepSingles, steps: int, seed: int
) -> tuple[int, int]:
    """Step both with the same random actions; every output must be equal to the bit.
    Returns (episode ends, violating steps)."""
    N = venv.num_envs
    rng = np.random.default_rng(seed)
    obs_v, _ = venv.reset(seed=seed)
    obs_s, _ = ref.reset(seed)
    np.testing.assert_array_equal(obs_v, obs_s)
    ends = viol = 0
    for _ in range(steps):
        a = rng.uniform(-1.0, 1.0, (N, 3))
        obs_v, r_v, te_v, tr_v, info_v = venv.step(a)
        obs_s, r_s, te_s, tr_s, infos = ref.step(a)
        np.testing.assert_array_equal(obs_v, obs_s)
        np.testing.assert_array_equal(r_v, r_s)
        np.testing.assert_array_equal(te_v, te_s)
        np.testing.assert_array_equal(tr_v, tr_s)
        np.testing.assert_array_equal(info_v["x"], np.array([i["x"] for i in infos]))
        np.testing.assert_array_equal(info_v["cost"], [i["cost"] for i in infos])
        np.testing.assert_array_equal(info_v["spec"]["b"], [i["spec"]["b"] for i in infos])
        ends += int(te_s.sum() + tr_s.sum())
        viol += int(np.sum(info_v["cost"]))
    return ends, viol


def test_unshielded_trajectories_are_bitwise_equal_to_single_envs() -> None:
    """One model, two front ends: the same row functions and reset give the same bits."""
    N = 4
    venv = OmniRobotPTRASVectorEnv(N)
    ref = NextStepSingles([OmniRobotPTRASEnv() for _ in range(N)])
    ends, _ = _bitwise_episodes(venv, ref, steps=150, seed=5)
    assert ends >= N  # resets were exercised


def _push_right(t: float, x: np.ndarray) -> np.ndarray:
    """A user disturbance at the bound (0.05) that depends on time and state."""
    return np.array([0.05, -0.05 if x[1] > 0.5 else 0.05, 0.05 * math.sin(3.0 * t)])


@pytest.mark.parametrize("mode", ["worst", "callable"])
def test_held_disturbance_trajectories_are_bitwise_equal_to_single_envs(mode: str) -> None:
    """"worst" and user disturbances: the vector env steps each row as the single env does."""
    dist = "worst" if mode == "worst" else _push_right
    kw = {"random_layout": True, "n_obstacles": 2, "disturbance": dist}
    N = 3
    venv = OmniRobotPTRASVectorEnv(N, **kw)
    ref = NextStepSingles([OmniRobotPTRASEnv(**kw) for _ in range(N)])
    ends, viol = _bitwise_episodes(venv, ref, steps=130, seed=8)
    assert ends >= N and viol > 0  # resets and violations (random actions) were exercised


def test_batched_shield_under_worst_disturbance_matches_single_shields() -> None:
    N, seed = 3, 4
    venv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N, disturbance="worst"))
    ref = NextStepSingles([STTCBFShield(OmniRobotPTRASEnv(disturbance="worst"))
                           for _ in range(N)])  # fmt: skip
    counts = run_equivalence(venv, ref, steps=220, seed=seed, policy="uniform", shielded=True)
    assert counts["ends"] >= N
    assert counts["violations"] == 0
    assert venv.stats["unverified"] == 0


def test_shielded_equivalence_with_single_shields() -> None:
    N, seed = 6, 3
    venv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N), correction_penalty=0.1)
    ref = NextStepSingles(
        [STTCBFShield(OmniRobotPTRASEnv(), correction_penalty=0.1) for _ in range(N)]
    )
    counts = run_equivalence(venv, ref, steps=330, seed=seed, policy="uniform", shielded=True)
    assert counts["ends"] >= N
    assert counts["violations"] == 0
    assert counts["interventions"] > 100
    assert counts["rounds"] > 0  # the tightening path was exercised
    single_stats = {k: sum(e.stats[k] for e in ref.envs) for k in venv.stats}
    assert venv.stats == single_stats


def test_shielded_equivalence_options_and_no_verification() -> None:
    N, seed = 4, 21
    opts = {
        "alpha": 4.0,
        "b_margin": 0.05,
        "n_verify": 2,
        "max_tightening": 3,
        "K": np.diag([1.0, 2.0, 0.5]),
    }
    venv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N, disturbance_bound=0.03), **opts)
    ref = NextStepSingles(
        [STTCBFShield(OmniRobotPTRASEnv(disturbance_bound=0.03), **opts) for _ in range(N)]
    )
    run_equivalence(venv, ref, steps=200, seed=seed, policy="uniform", shielded=True)
    venv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N), verify=False)
    ref = NextStepSingles([STTCBFShield(OmniRobotPTRASEnv(), verify=False) for _ in range(N)])
    run_equivalence(venv, ref, steps=120, seed=seed, policy="uniform", shielded=True)


def test_reset_options_match_single_env() -> None:
    N = 3
    venv = OmniRobotPTRASVectorEnv(N)
    single = OmniRobotPTRASEnv()
    x0 = np.array([[0.5, 0.5], [0.2, 0.8], [0.05, 0.3]])
    obs, _ = venv.reset(seed=2, options={"x0": x0, "theta0": 0.3})
    for i in range(N):
        o, _ = single.reset(seed=2 + i, options={"x0": x0[i], "theta0": 0.3})
        np.testing.assert_allclose(obs[i], o, atol=OBS_TOL)
        np.testing.assert_allclose(venv.states[i], single.state, atol=0)
    obs, _ = venv.reset(seed=4, options={"x0": [0.4, 0.6]})
    o, _ = single.reset(seed=5, options={"x0": [0.4, 0.6]})
    np.testing.assert_allclose(obs[1], o, atol=OBS_TOL)
    with pytest.raises(ValueError, match="strictly inside"):
        venv.reset(options={"x0": [2.0, 0.5]})


# ------------------------------------------------------------------------------------------
# autoreset
# ------------------------------------------------------------------------------------------
def test_next_step_autoreset_semantics() -> None:
    N = 3
    venv = OmniRobotPTRASVectorEnv(N, disturbance_bound=0.0)
    obs, _ = venv.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": 0.0})
    drive = np.zeros((N, 3))
    drive[0] = (-1.0, 0.0, 0.0)  # sub-env 0 leaves X through x1 = 0 within a few steps
    ended_at = None
    for k in range(40):
        obs, rew, te, tr, info = venv.step(drive)
        if te[0]:
            ended_at = k
            assert info["cost"][0] == 1.0 and info["spec"]["violation"][0] == "outside_X"
            assert rew[0] < -9.0
            final_obs = obs[0].copy()
            break
    assert ended_at is not None
    assert venv.autoreset_pending.tolist() == [True, False, False]
    # the next step resets sub-env 0 and ignores its action (even a NaN one)
    act = np.zeros((N, 3))
    act[0] = np.nan
    obs, rew, te, tr, info = venv.step(act)
    assert rew[0] == 0.0 and not te[0] and not tr[0]
    assert info["t"][0] == 0.0 and info["t"][1] > 0.0
    assert info["_tube_resynthesized"].tolist() == [True, False, False]
    assert not np.array_equal(obs[0], final_obs)
    # the reset draws come from sub-env 0's own generator (seed 0), as a single env would
    single = OmniRobotPTRASEnv(disturbance_bound=0.0)
    single.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": 0.0})
    o_ref, _ = single.reset()
    np.testing.assert_allclose(obs[0], o_ref, atol=OBS_TOL)
    assert not venv.autoreset_pending.any()


def test_partial_reset_and_disabled_mode() -> None:
    N = 4
    venv = OmniRobotPTRASVectorEnv(N, autoreset_mode="Disabled")
    assert venv.metadata["autoreset_mode"] == AutoresetMode.DISABLED
    venv.reset(seed=3)
    for _ in range(5):
        venv.step(np.zeros((N, 3)))
    states = venv.states
    mask = np.array([False, True, False, True])
    _, info = venv.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(venv.states[~mask], states[~mask])
    assert info["_t"].tolist() == mask.tolist()
    assert (info["t"][mask] == 0.0).all() and (info["t"][~mask] > 0.0).all()
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(N, dtype=bool)})
    # stepping an ended sub-env without resetting it is an error in DISABLED mode
    venv.reset(seed=0, options={"x0": [0.5, 0.5], "theta0": 0.0})
    act = np.zeros((N, 3))
    act[:, 0] = -1.0
    for _ in range(40):
        _, _, te, tr, _ = venv.step(act)
        if (te | tr).any():
            break
    with pytest.raises(RuntimeError, match="reset_mask"):
        venv.step(act)
    venv.reset(options={"reset_mask": te | tr})
    venv.step(np.zeros((N, 3)))


# ------------------------------------------------------------------------------------------
# batched shield: guarantee, QP, API
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("policy", ["random", "adversarial"])
def test_batched_shield_keeps_b_nonnegative(policy: str) -> None:
    N = 256
    venv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N, x0_sampling="barrier"))
    obs, _ = venv.reset(seed=100 if policy == "random" else 200)
    rng = np.random.default_rng(9)
    base = venv.unwrapped
    min_b = np.inf
    for _ in range(2 * base.max_steps):
        a = rng.uniform(-1, 1, (N, 3)) if policy == "random" else adversarial_actions(rng, obs)
        obs, _, _, _, info = venv.step(a)
        assert not info["cost"].any(), "a shielded sub-env violated the spec"
        b = info["spec"]["b"]
        assert (b >= 0.0).all()
        min_b = min(min_b, float(b.min()))
        sh = info["shield"]
        assert sh["verified"][info["_shield"]].all()
    assert venv.stats["unverified"] == 0
    assert venv.stats["interventions"] > 0.3 * venv.stats["steps"]
    assert min_b >= 0.0


def test_batched_shield_api_and_errors() -> None:
    venv = OmniRobotPTRASVectorEnv(4)
    shield = BatchedSTTCBFShield(venv)
    shield.reset(seed=0)
    dec = shield.filter(np.zeros((4, 3)))
    assert dec.rows.tolist() == [0, 1, 2, 3]
    assert dec.executed_action.shape == (4, 3) and np.all(np.abs(dec.executed_action) <= 1)
    single = STTCBFShield(OmniRobotPTRASEnv())
    single.reset(seed=0)
    keys = set(single.filter(np.zeros(3)).as_info())
    _, _, _, _, info = shield.step(np.zeros((4, 3)))
    assert {k for k in info["shield"] if not k.startswith("_")} == keys
    with pytest.raises(ValueError, match="finite"):
        shield.step(np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="shape"):
        shield.step(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="backend"):
        BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(2), backend="proxsuite")
    with pytest.raises(ValueError, match="alpha"):
        BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(2), alpha=100.0)
    with pytest.raises(ValueError, match="diagonal"):
        BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(2), K=np.ones((3, 3)))
    sync = gym.vector.SyncVectorEnv([lambda: OmniRobotPTRASEnv()])
    with pytest.raises(TypeError, match="shield protocol"):
        BatchedSTTCBFShield(sync)


def test_tube_pool_dedupes_counts_and_evicts() -> None:
    single = OmniRobotPTRASEnv()
    times = single.instant_times()
    pool = TubePool(times, idle_cap=1)
    t1 = single.tube
    s1 = pool.acquire(t1, single.starts.base_table, single.task_spec)
    assert pool.acquire(t1, single.starts.base_table, single.task_spec) == s1
    assert pool.refs[s1] == 2 and len(pool) == 1
    col = pool.index(np.array([s1]), np.array([0]))
    np.testing.assert_array_equal(pool.env_tab[:, col][:, 0], single.starts.base_table(0.0))
    pool.release(s1)
    pool.release(s1)
    assert len(pool) == 1  # idle, still cached
    other = OmniRobotPTRASEnv(disturbance_bound=0.0).tube
    s2 = pool.acquire(other, TubeTable(other), single.task_spec)
    pool.release(s2)  # two idle slots > idle_cap: the oldest is evicted
    assert len(pool) == 1 and pool.tubes[s1] is None


# ------------------------------------------------------------------------------------------
# SB3 adapter
# ------------------------------------------------------------------------------------------
def test_sb3_adapter_matches_dummy_vec_env() -> None:
    """Same-step autoreset conversion: identical to SB3's DummyVecEnv over single envs."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sttcbf_gym.sb3_vec import SB3VecEnvAdapter

    N, seed = 4, 17
    ad = SB3VecEnvAdapter(OmniRobotPTRASVectorEnv(N))
    dummy = DummyVecEnv([OmniRobotPTRASEnv for _ in range(N)])
    ad.seed(seed)
    dummy.seed(seed)
    np.testing.assert_allclose(ad.reset(), dummy.reset(), atol=OBS_TOL)
    rng = np.random.default_rng(0)
    dones_seen = 0
    for _ in range(300):
        a = rng.uniform(-1, 1, (N, 3)).astype(np.float32)
        o1, r1, d1, i1 = ad.step(a)
        o2, r2, d2, i2 = dummy.step(a)
        np.testing.assert_allclose(o1, o2, atol=OBS_TOL)
        np.testing.assert_allclose(r1, r2, atol=1e-6)
        np.testing.assert_array_equal(d1, d2)
        for x, y in zip(i1, i2, strict=True):
            assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"]
            assert x["is_success"] == y["is_success"] and x["cost"] == y["cost"]
            assert ("terminal_observation" in x) == ("terminal_observation" in y)
            if "terminal_observation" in x:
                np.testing.assert_allclose(
                    x["terminal_observation"], y["terminal_observation"], atol=OBS_TOL
                )
                assert x["final_info"]["spec"]["violation"] == y["spec"]["violation"]
        dones_seen += int(d1.sum())
    assert dones_seen >= N


def test_sb3_ppo_smoke_with_batched_shield() -> None:
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    from sttcbf_gym.sb3_vec import SB3VecEnvAdapter

    torch.set_num_threads(1)
    venv = gym.make_vec("OmniRobotPTRAS-v0", num_envs=8, vectorization_mode="vector_entry_point")
    env = VecMonitor(SB3VecEnvAdapter(BatchedSTTCBFShield(venv)))
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=256, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    assert env.get_attr("control_period")[0] == pytest.approx(0.05)
    shield = env.venv.venv
    assert shield.stats["steps"] >= 2048 - 8 and shield.stats["unverified"] == 0
    env.close()


def _shielded_run(venv: Any, threads: int, steps: int, seed: int) -> list[np.ndarray]:
    """The executed actions, b and certified margins of a random policy's run."""
    shield = BatchedSTTCBFShield(venv, threads=threads)
    shield.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        a = rng.uniform(-1.0, 1.0, size=shield.action_space.shape)
        _, _, _, _, info = shield.step(a)
        s = info["shield"]
        out += [s["executed_action"], s["b"], s["verified_margin"], s["status"]]
    return out


@pytest.mark.parametrize("threads", [2, 3])
def test_threads_do_not_change_a_decision(threads: int) -> None:
    """700 sub-envs: three of the core's row blocks and 2-3 threads of >= 64 rows each. Every
    decision, bit for bit, is the one-thread run's (rows are independent: each thread has its
    own workspaces and evaluates its own groups' tubes)."""
    one = _shielded_run(OmniRobotPTRASVectorEnv(700), 1, 12, seed=3)
    many = _shielded_run(OmniRobotPTRASVectorEnv(700), threads, 12, seed=3)
    for a, b in zip(one, many, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_row_decides_the_same_in_any_block_or_subset() -> None:
    """The core evaluates each block's (slot, t) groups of tubes on its own: a row's decision
    in a run of all 600 rows equals the one in a run of a random subset of 90 rows."""
    shield = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(600))
    shield.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(6):
        shield.step(rng.uniform(-1.0, 1.0, (600, 3)))
    a = rng.uniform(-1.0, 1.0, (600, 3))
    full = shield.filter(a)
    rows = np.sort(rng.choice(600, 90, replace=False))
    part = shield.filter(a, rows)
    np.testing.assert_array_equal(part.executed_action, full.executed_action[rows])
    np.testing.assert_array_equal(part.verified_margin, full.verified_margin[rows])


@pytest.mark.parametrize("threads", [0, -1, 1.5, True, "2"])
def test_bad_threads_is_a_clear_error(threads: Any) -> None:
    with pytest.raises(ValueError, match=r"threads must be an int >= 1"):
        BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(2), threads=threads)


def test_an_error_in_another_threads_rows_reaches_the_caller() -> None:
    """A row of the second thread's chunk with a non-finite state: the core's error is raised
    by the call, not lost in the thread."""
    shield = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(256), threads=2)
    shield.reset(seed=0)
    shield.filter(np.zeros((256, 3)))
    rf = shield._rf
    rf.X[200] = np.nan
    with pytest.raises(ValueError, match="non-finite QP data"):
        rf.run()


def test_close_stops_the_threads_of_a_threaded_shield() -> None:
    """close() shuts the pool that threads=2 started (its worker would idle until exit)."""
    import threading

    before = set(threading.enumerate())
    shield = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(256), threads=2)
    shield.reset(seed=0)
    shield.step(np.zeros((256, 3)))
    mine = [t for t in set(threading.enumerate()) - before if t.name.startswith("sttcbf-rows")]
    assert len(mine) == 1 and mine[0].is_alive()
    shield.close()
    assert not mine[0].is_alive()
