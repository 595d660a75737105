"""Tests of sttcbf_gym.training: wrapper order, tiny runs, executed-action PPO, the CLI."""

from __future__ import annotations

import csv
import json
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

import sttcbf_gym  # noqa: F401  (registers the environments)
from sttcbf_gym.evaluation import evaluate_policy, load_sb3_policy, write_report
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.training import (
    EnvFactory,
    EpisodeSafetyInfo,
    ExecutedActionPPO,
    TrainConfig,
    main,
    make_training_env,
    train,
)

th.set_num_threads(1)

ROBOT = "OmniRobotPTRAS-v0"
UAV = "MultiUAVPayload-v0"


def _tiny(tmp: Path, **kw: Any) -> TrainConfig:
    base: dict[str, Any] = {
        "env_id": ROBOT,
        "timesteps": 512,
        "n_envs": 2,
        "vec_env": "dummy",
        "n_steps": 128,
        "batch_size": 128,
        "n_epochs": 2,
        "eval_freq": 256,
        "eval_episodes": 2,
        "checkpoint_freq": 256,
        "progress_bar": False,
        "out": str(tmp),
    }
    base.update(kw)
    return TrainConfig(**base)


# ------------------------------------------------------------------------------------------
# the env factory: the shield sits inside Monitor
# ------------------------------------------------------------------------------------------
def test_monitor_sees_penalized_reward_and_success() -> None:
    env = EnvFactory(ROBOT, shield=True, shield_kwargs={"correction_penalty": 0.5})()
    assert isinstance(env, Monitor)
    assert isinstance(env.env, EpisodeSafetyInfo)
    shield = env.env.env
    assert isinstance(shield, STTCBFShield) and shield.correction_penalty == 0.5
    env.reset(seed=3)
    total, penalty = 0.0, 0.0
    while True:
        _, r, term, trunc, info = env.step(np.zeros(3))
        total += float(r)
        penalty += 0.5 * info["shield"]["correction_norm"] ** 2
        if term or trunc:
            break
    assert penalty > 0.0
    assert info["episode"]["r"] == pytest.approx(total, abs=1e-5)  # Monitor: penalized return
    assert info["is_success"] is True and info["episode_cost"] == 0.0
    assert info["episode_interventions"] > 0
    env.close()


def test_config_validation_and_round_trip(tmp_path: Path) -> None:
    cfg = _tiny(tmp_path)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError):
        TrainConfig(batch_size=4096, n_steps=64, n_envs=1)
    with pytest.raises(ValueError):
        TrainConfig(vec_env="threads")
    typo = r"unknown TrainConfig key 'timestep' \(did you mean 'timesteps'\?\); valid: 'env_id'"
    with pytest.raises(ValueError, match=typo):
        TrainConfig.from_dict({"timestep": 5})
    with pytest.raises(ValueError, match=r"keys 'lr'.*'n_env' \(did you mean 'n_envs'\?\)"):
        TrainConfig.from_dict({"lr": 1e-3, "n_env": 2})


# ------------------------------------------------------------------------------------------
# tiny training run, then evaluation of the saved model
# ------------------------------------------------------------------------------------------
def test_tiny_shielded_run_then_evaluate(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = train(_tiny(out))
    for name in (
        "model.zip",
        "vecnormalize.pkl",
        "config.json",
        "training_summary.json",
        "best_model.zip",
        "best_vecnormalize.pkl",
    ):
        assert (out / name).is_file(), name
    assert list((out / "checkpoints").glob("ppo_*_steps.zip"))
    assert list((out / "checkpoints").glob("ppo_vecnormalize_*_steps.pkl"))
    assert list((out / "tb").rglob("events.out.tfevents.*"))
    assert json.loads((out / "config.json").read_text())["env_id"] == ROBOT

    s = json.loads((out / "training_summary.json").read_text())
    tr = s["training"]
    assert s["timesteps"] == 512 and tr["steps"] == 512
    assert tr["violation_steps"] == 0 and tr["violation_episodes"] == 0  # shielded
    assert tr["unverified_steps"] == 0 and tr["interventions"] > 0
    assert s["throughput_steps_per_s"] > 0 and s["wall_clock_total_s"] > 0
    assert [h["timesteps"] for h in s["eval_history"]] == [256, 512]
    assert all(h["satisfaction_rate"] == 1.0 for h in s["eval_history"])
    # SB3 saw is_success at the episode ends (rollout/success_rate)
    assert len(res.model.ep_success_buffer) > 0 and all(res.model.ep_success_buffer)
    # Monitor CSVs carry the success flag and the episode cost
    with open(out / "monitor" / "0.monitor.csv") as fh:
        fh.readline()
        rows = list(csv.DictReader(fh))
    assert rows and {"is_success", "episode_cost", "episode_interventions"} <= set(rows[0])
    assert all(float(r["episode_cost"]) == 0.0 for r in rows)

    ev = evaluate_policy(str(out / "model.zip"), n_episodes=3, seed=11)
    assert ev.env_id == ROBOT and ev.shielded  # taken from config.json
    m = ev.metrics
    assert m.n_episodes == 3 and m.n_steps == sum(e.steps for e in ev.episodes)
    assert m.satisfied == sum(e.satisfied for e in ev.episodes) == 3
    assert m.violated == 0 and m.min_b >= 0.0
    assert m.satisfaction_ci[0] <= m.satisfaction_rate <= m.satisfaction_ci[1]
    assert 0.0 <= m.intervention_rate <= 1.0
    # the policy used the saved VecNormalize statistics
    assert ev.config["shield_kwargs"] == {"correction_penalty": 0.1}
    # checkpoints and the best model find their own VecNormalize statistics and config
    for zip_path, pkl in (
        (
            out / "checkpoints" / "ppo_256_steps.zip",
            out / "checkpoints" / "ppo_vecnormalize_256_steps.pkl",
        ),
        (out / "best_model.zip", out / "best_vecnormalize.pkl"),
        (out / "model.zip", out / "vecnormalize.pkl"),
    ):
        pol, cfg = load_sb3_policy(zip_path)
        assert cfg["env_id"] == ROBOT
        with open(pkl, "rb") as fh:
            stats = pickle.load(fh).obs_rms
        np.testing.assert_array_equal(pol.obs_rms.mean, stats.mean)
    files = write_report([ev], tmp_path / "eval", plots=False)
    data = json.loads(Path(files["json"]).read_text())
    assert data["results"][0]["metrics"]["satisfied"] == 3


def test_unshielded_violations_are_counted(tmp_path: Path) -> None:
    out = tmp_path / "noshield"
    train(
        _tiny(
            out,
            shield=False,
            eval_freq=0,
            checkpoint_freq=0,
            tensorboard=False,
            log_std_init=0.5,
            timesteps=256,
            n_envs=1,
            n_steps=256,
            batch_size=128,
        )
    )
    s = json.loads((out / "training_summary.json").read_text())
    tr = s["training"]
    assert tr["violation_steps"] > 0 and tr["interventions"] == 0
    with open(out / "monitor" / "0.monitor.csv") as fh:
        fh.readline()
        rows = list(csv.DictReader(fh))
    # every violation ends an episode of the robot env, so Monitor's sums agree
    assert tr["violation_steps"] == sum(float(r["episode_cost"]) for r in rows)
    assert tr["violation_episodes"] == sum(float(r["episode_cost"]) > 0 for r in rows)
    assert sum(tr["violations_by_type"].values()) == tr["violation_episodes"]


# ------------------------------------------------------------------------------------------
# executed-action PPO
# ------------------------------------------------------------------------------------------
class _Record(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.sampled: list[np.ndarray] = []
        self.sampled_logp: list[np.ndarray] = []
        self.executed: list[np.ndarray] = []
        self.intervened: list[np.ndarray] = []

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        self.sampled.append(np.array(self.locals["actions"]))
        self.sampled_logp.append(self.locals["log_probs"].numpy().copy())
        self.executed.append(np.stack([i["shield"]["executed_action"] for i in infos]))
        self.intervened.append(np.array([i["shield"]["intervened"] for i in infos]))
        return True


def _one_rollout(learn_executed: bool) -> tuple[ExecutedActionPPO, _Record]:
    cfg = TrainConfig(n_envs=2, vec_env="dummy", n_steps=64, batch_size=64)
    venv = make_training_env(cfg)
    model = ExecutedActionPPO(
        "MlpPolicy",
        venv,
        n_steps=64,
        batch_size=64,
        seed=1,
        learn_executed_action=learn_executed,
        policy_kwargs={"log_std_init": -0.5},
    )
    cb = _Record()
    _, callback = model._setup_learn(128, cb)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, 64)
    return model, cb


def _gaussian_logp(model: ExecutedActionPPO, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """log N(act; mean(obs), diag(std^2)) from the policy's mean and log_std, by hand."""
    with th.no_grad():
        obs_t = th.as_tensor(obs, dtype=th.float32)
        latent = model.policy.mlp_extractor.forward_actor(model.policy.extract_features(obs_t))
        mean = model.policy.action_net(latent).numpy()
        std = np.exp(model.policy.log_std.numpy())
    z = (act - mean) / std
    return (-0.5 * z * z - np.log(std) - 0.5 * np.log(2.0 * np.pi)).sum(axis=-1)


def test_executed_action_stored_with_recomputed_log_prob() -> None:
    model, rec = _one_rollout(True)
    buf = model.rollout_buffer
    acts = buf.actions  # (n_steps, n_envs, 3)
    mask = np.stack(rec.intervened)
    executed = np.stack(rec.executed)
    sampled = np.stack(rec.sampled)
    sampled_lp = np.stack(rec.sampled_logp)
    assert 0 < mask.sum() < mask.size
    # intervened steps store the executed action; the others the sampled one, untouched
    np.testing.assert_allclose(acts[mask], executed[mask], atol=1e-6)
    np.testing.assert_array_equal(acts[~mask], sampled[~mask])
    # every stored log-prob is that of the stored action under the policy's Gaussian
    obs = buf.observations.reshape(-1, buf.observations.shape[-1])
    manual = _gaussian_logp(model, obs, acts.reshape(-1, acts.shape[-1])).reshape(mask.shape)
    np.testing.assert_allclose(buf.log_probs, manual, atol=1e-4)
    np.testing.assert_array_equal(buf.log_probs[~mask], sampled_lp[~mask])
    assert np.all(np.abs(buf.log_probs[mask] - sampled_lp[mask]) > 0)
    st = model.executed_stats
    assert st["steps"] == mask.size and st["replaced"] == mask.sum()


def test_executed_action_off_is_plain_ppo() -> None:
    model, rec = _one_rollout(False)
    buf = model.rollout_buffer
    np.testing.assert_array_equal(buf.actions, np.stack(rec.sampled))
    np.testing.assert_array_equal(buf.log_probs, np.stack(rec.sampled_logp))
    assert model.executed_stats["replaced"] == 0


# ------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------
def test_train_cli_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    args = (
        "--timesteps 256 --n-envs 1 --n-steps 128 --batch-size 64 --n-epochs 1 --eval-freq 0 "
        "--checkpoint-freq 0 --no-progress --no-tensorboard --executed-action "
        "--final-episodes 2 --no-plots"
    ).split()
    rc = main([*args, "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "violations during training: 0 steps" in printed
    assert "PPO (shielded) [shield]" in printed and "min-norm STT-CBF (zero) [shield]" in printed
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["executed_action"] is True and cfg["timesteps"] == 256
    assert (out / "eval" / "evaluation.json").is_file()


# ------------------------------------------------------------------------------------------
# MultiUAVPayload-v0 (being built elsewhere: skipped until it is registered)
# ------------------------------------------------------------------------------------------
@pytest.mark.skipif(UAV not in gym.registry, reason=f"{UAV} is not registered yet")
def test_uav_tiny_shielded_run(tmp_path: Path) -> None:
    out = tmp_path / "uav"
    train(
        _tiny(
            out,
            env_id=UAV,
            timesteps=128,
            n_envs=1,
            n_steps=128,
            batch_size=64,
            eval_freq=0,
            checkpoint_freq=0,
            tensorboard=False,
        )
    )
    s = json.loads((out / "training_summary.json").read_text())
    assert s["env_id"] == UAV and s["training"]["steps"] == 128
    ev = evaluate_policy(str(out / "model.zip"), n_episodes=1, seed=0)
    assert ev.env_id == UAV and ev.metrics.n_episodes == 1
    assert ev.metrics.n_steps == ev.episodes[0].steps > 0


def test_subproc_vec_env_steps_with_shield_infos() -> None:
    from stable_baselines3.common.vec_env import SubprocVecEnv

    cfg = TrainConfig(n_envs=2, vec_env="subproc", seed=5)
    venv = make_training_env(cfg)
    try:
        assert isinstance(venv.venv, SubprocVecEnv)
        venv.reset()
        for _ in range(3):
            _, _, _, infos = venv.step(np.zeros((2, 3), dtype=np.float32))
        assert all("shield" in i and i["cost"] == 0.0 for i in infos)
    finally:
        venv.close()


def test_resolve_vec_env(monkeypatch: pytest.MonkeyPatch) -> None:
    from sttcbf_gym.training import resolve_vec_env

    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert resolve_vec_env(TrainConfig(n_envs=2)) == "dummy"
    assert resolve_vec_env(TrainConfig(n_envs=2, vec_env="subproc")) == "subproc"
    monkeypatch.setattr("os.cpu_count", lambda: 8)
    assert resolve_vec_env(TrainConfig(n_envs=4)) == "subproc"
    assert resolve_vec_env(TrainConfig(n_envs=1)) == "dummy"
