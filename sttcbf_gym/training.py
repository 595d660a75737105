"""Shielded PPO training for the PT-RAS environments (stable-baselines3).

:func:`train` builds the vectorized environment, trains PPO and writes into ``config.out``:

* ``model.zip``, ``vecnormalize.pkl`` (VecNormalize statistics), ``config.json`` (the full
  :class:`TrainConfig`), ``training_summary.json`` (violations counted during training,
  throughput, wall clock, evaluation history), ``best_model.zip`` /
  ``best_vecnormalize.pkl`` (best periodic evaluation), ``checkpoints/``, ``monitor/``
  (one Monitor CSV per env) and ``tb/`` (tensorboard logs).

Wrapper order of every training env (:class:`EnvFactory`)::

    gym.make(env_id) -> STTCBFShield (optional) -> EpisodeSafetyInfo -> Monitor

so Monitor (and SB3's ``rollout/ep_rew_mean``) sees the reward *after* the shield's
correction penalty, and the last info of each episode carries ``is_success`` (SB3's
``rollout/success_rate``), ``episode_cost`` and ``episode_interventions`` (Monitor columns).
(``make_vec_env(wrapper_class=...)`` would put Monitor *inside* the shield: docs/theory.md §A.4.)

Executed-action learning (``TrainConfig.executed_action``): PPO stores the action it sampled,
not the one the shield executed, so the update never sees the corrections.
:class:`ExecutedActionPPO` hooks the rollout buffer: on every step where the shield
intervened, the stored action is the executed one (``info["shield"]["executed_action"]``,
mapped to the policy's action space) and its log-probability is recomputed under the current
policy (the one that collected the rollout) before it is stored, so PPO's ratio starts at 1
for it. Steps without intervention are stored exactly as plain PPO stores them.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    SubprocVecEnv,
    VecEnv,
    VecNormalize,
)

from sttcbf_gym import jsonio
from sttcbf_gym.evaluation import (
    EvaluationResult,
    SB3Policy,
    evaluate_policy,
    make_eval_env,
)
from sttcbf_gym.validation import check_keys

__all__ = [
    "QUICK_PRESET",
    "EnvFactory",
    "EpisodeSafetyInfo",
    "ExecutedActionPPO",
    "SafetyCallback",
    "SpecEvalCallback",
    "TrainConfig",
    "TrainResult",
    "make_training_env",
    "resolve_vec_env",
    "train",
]

#: the ``--quick`` preset of ``scripts/train_ppo.py`` (a short shielded run on the robot)
QUICK_PRESET: dict[str, Any] = {
    "env_id": "OmniRobotPTRAS-v0",
    "shield": True,
    "timesteps": 80_000,
    "n_envs": 2,
    "n_steps": 1024,
    "batch_size": 256,
    "eval_freq": 20_000,
    "eval_episodes": 10,
    "checkpoint_freq": 40_000,
}


def _set_torch_threads(n: int) -> None:
    if th.get_num_threads() != n:
        th.set_num_threads(n)


@dataclass
class TrainConfig:
    """Everything :func:`train` needs (saved as ``config.json``).

    ``shield_kwargs`` go to :class:`~sttcbf_gym.shields.STTCBFShield` (``correction_penalty``
    defaults to 0.1 here: reward -= 0.1 ||a_exec - a_policy||^2 per step), ``env_kwargs`` to
    ``gym.make``. ``eval_freq`` and ``checkpoint_freq`` count env steps over all envs
    (0 disables). ``vec_env``: ``"dummy"``, ``"subproc"`` or ``"auto"``
    (:func:`resolve_vec_env`: DummyVecEnv unless there are more than ``n_envs + 1`` cores).
    """

    env_id: str = "OmniRobotPTRAS-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    shield: bool = True
    shield_kwargs: dict[str, Any] = field(default_factory=lambda: {"correction_penalty": 0.1})
    executed_action: bool = False
    timesteps: int = 200_000
    n_envs: int = 2
    vec_env: str = "auto"
    seed: int = 0
    out: str = "runs/ppo"
    # VecNormalize
    norm_obs: bool = True
    norm_reward: bool = True
    clip_obs: float = 10.0
    # PPO
    learning_rate: float = 3e-4
    n_steps: int = 1024
    batch_size: int = 256
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    log_std_init: float = -0.5
    # callbacks and logging
    eval_freq: int = 20_000
    eval_episodes: int = 20
    eval_seed: int = 1_000_000
    checkpoint_freq: int = 50_000
    progress_bar: bool = True
    tensorboard: bool = True
    verbose: int = 0
    torch_threads: int = 1
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not (isinstance(self.timesteps, int) and self.timesteps >= 1):
            raise ValueError(f"timesteps must be a positive int, got {self.timesteps!r}")
        if not (isinstance(self.n_envs, int) and self.n_envs >= 1):
            raise ValueError(f"n_envs must be a positive int, got {self.n_envs!r}")
        if self.vec_env not in ("auto", "dummy", "subproc"):
            raise ValueError(f"vec_env must be auto, dummy or subproc, got {self.vec_env!r}")
        if self.batch_size > self.n_steps * self.n_envs:
            raise ValueError(
                f"batch_size = {self.batch_size} exceeds the rollout size "
                f"n_steps * n_envs = {self.n_steps * self.n_envs}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """A config from a dict of its fields (``config.json``, a sweep's ``train`` section);
        an unknown key is a ``ValueError`` naming the nearest field and all of them."""
        check_keys("TrainConfig key", d, [f.name for f in fields(cls)])
        return cls(**dict(d))

    @property
    def shield_options(self) -> dict[str, Any]:
        """Shield kwargs without the reward-only ``correction_penalty``."""
        return {k: v for k, v in self.shield_kwargs.items() if k != "correction_penalty"}


# ------------------------------------------------------------------------------------------
# environments
# ------------------------------------------------------------------------------------------
class EpisodeSafetyInfo(gym.Wrapper):
    """Add ``episode_cost`` (sum of ``info["cost"]``) and ``episode_interventions`` (shield
    interventions) to the last info of every episode; ``is_success`` is made a bool."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._cost = 0.0
        self._interventions = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._cost = 0.0
        self._interventions = 0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._cost += float(info.get("cost", 0.0))
        sh = info.get("shield")
        if sh is not None:
            self._interventions += bool(sh.get("intervened", False))
        if terminated or truncated:
            info["episode_cost"] = self._cost
            info["episode_interventions"] = self._interventions
            info["is_success"] = bool(info.get("is_success", False))
        return obs, reward, terminated, truncated, info


@dataclass
class EnvFactory:
    """Picklable env constructor (for ``SubprocVecEnv``): see the module docstring."""

    env_id: str
    rank: int = 0
    shield: bool = True
    shield_kwargs: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    monitor_dir: str | None = None

    def __call__(self) -> gym.Env:
        _set_torch_threads(1)
        from sttcbf_gym.shields import STTCBFShield

        env = gym.make(self.env_id, **self.env_kwargs)
        if self.shield:
            env = STTCBFShield(env, **self.shield_kwargs)
        env = EpisodeSafetyInfo(env)
        filename = None
        if self.monitor_dir is not None:
            os.makedirs(self.monitor_dir, exist_ok=True)
            filename = os.path.join(self.monitor_dir, str(self.rank))
        return Monitor(
            env,
            filename=filename,
            info_keywords=("is_success", "episode_cost", "episode_interventions"),
        )


def resolve_vec_env(config: TrainConfig) -> str:
    """``"dummy"`` or ``"subproc"`` for ``config.vec_env``.

    ``"auto"`` uses subprocesses only when there is a core per env plus one for the learner:
    on 2 cores with 2 envs, DummyVecEnv was measured faster (shielded robot: 1480 vs 1000
    env steps/s; UAV: 590 vs 480), the per-step IPC of the info dicts costing more than
    the parallel env steps gain.
    """
    if config.vec_env != "auto":
        return config.vec_env
    cores = os.cpu_count() or 1
    return "subproc" if config.n_envs > 1 and cores > config.n_envs + 1 else "dummy"


def make_training_env(config: TrainConfig, monitor_dir: str | None = None) -> VecNormalize:
    """``VecNormalize(DummyVecEnv | SubprocVecEnv([EnvFactory(rank) ...]))``, seeded
    (``config.seed``: env ``rank`` resets first with seed ``config.seed + rank``)."""
    fns: list[Callable[[], gym.Env]] = [
        EnvFactory(
            config.env_id,
            rank,
            config.shield,
            dict(config.shield_kwargs),
            dict(config.env_kwargs),
            monitor_dir,
        )
        for rank in range(config.n_envs)
    ]
    kind = resolve_vec_env(config)
    venv: VecEnv = SubprocVecEnv(fns) if kind == "subproc" else DummyVecEnv(fns)
    venv.seed(config.seed)
    return VecNormalize(
        venv,
        norm_obs=config.norm_obs,
        norm_reward=config.norm_reward,
        clip_obs=config.clip_obs,
        gamma=config.gamma,
    )


# ------------------------------------------------------------------------------------------
# executed-action PPO
# ------------------------------------------------------------------------------------------
class _StepTap:
    """Forwards a VecEnv and remembers the infos of its last ``step``."""

    def __init__(self, venv: VecEnv) -> None:
        self.venv = venv
        self.infos: list[dict[str, Any]] = []

    def step(self, actions: np.ndarray) -> Any:
        out = self.venv.step(actions)
        self.infos = out[3]
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.venv, name)


class ExecutedActionPPO(PPO):
    """PPO that learns from the shield's executed action (module docstring).

    ``learn_executed_action=False`` makes it plain PPO. ``executed_stats`` counts the stored
    steps, the replaced ones and the mean change of log-probability caused by the
    replacement (new - sampled).
    """

    def __init__(self, *args: Any, learn_executed_action: bool = True, **kwargs: Any) -> None:
        self.learn_executed_action = learn_executed_action
        self.executed_stats: dict[str, float] = {"steps": 0, "replaced": 0, "logp_delta_sum": 0.0}
        super().__init__(*args, **kwargs)

    def to_policy_space(self, executed: np.ndarray) -> np.ndarray:
        """Executed env actions -> the space the policy's distribution lives in."""
        a = np.asarray(executed, dtype=np.float32)
        if self.policy.squash_output:
            # tanh-squashed distributions live in [-1, 1]; keep off the end points (inf log-prob)
            return np.clip(self.policy.scale_action(a), -1.0 + 1e-6, 1.0 - 1e-6)
        # Gaussian policies sample directly in the env's action space (SB3 clips afterwards)
        return a

    def replace_executed(
        self,
        obs: Any,
        actions: np.ndarray,
        log_probs: th.Tensor,
        infos: list[dict[str, Any]],
    ) -> tuple[np.ndarray, th.Tensor]:
        """Return (actions, log_probs) with every intervened step's action replaced by the
        executed one and its log-probability recomputed under the current policy."""
        n = len(infos)
        self.executed_stats["steps"] += n
        if not self.learn_executed_action or not isinstance(self.action_space, spaces.Box):
            return actions, log_probs
        mask = np.array(
            [bool((info.get("shield") or {}).get("intervened", False)) for info in infos]
        )
        if not mask.any():
            return actions, log_probs
        new_actions = np.array(actions, copy=True)
        executed = np.stack(
            [np.asarray(infos[i]["shield"]["executed_action"]) for i in np.flatnonzero(mask)]
        )
        new_actions[mask] = self.to_policy_space(executed).reshape(new_actions[mask].shape)
        with th.no_grad():
            obs_t = obs_as_tensor(obs, self.device)
            dist = self.policy.get_distribution(obs_t)
            act_t = th.as_tensor(new_actions, device=self.device, dtype=th.float32)
            new_lp = dist.log_prob(act_t)
        mask_t = th.as_tensor(mask, device=log_probs.device)
        out_lp = log_probs.clone()
        out_lp[mask_t] = new_lp[mask_t].to(out_lp.dtype)
        self.executed_stats["replaced"] += int(mask.sum())
        self.executed_stats["logp_delta_sum"] += float((out_lp - log_probs)[mask_t].sum())
        return new_actions, out_lp

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        if not self.learn_executed_action:
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        tap = _StepTap(env)
        original_add = rollout_buffer.add

        def add(
            obs: Any,
            action: np.ndarray,
            reward: np.ndarray,
            episode_start: np.ndarray,
            value: th.Tensor,
            log_prob: th.Tensor,
        ) -> None:
            # called right after env.step(action) for the obs the action was sampled at
            action, log_prob = self.replace_executed(obs, action, log_prob, tap.infos)
            original_add(obs, action, reward, episode_start, value, log_prob)

        rollout_buffer.add = add  # type: ignore[method-assign]
        try:
            return super().collect_rollouts(tap, callback, rollout_buffer, n_rollout_steps)  # type: ignore[arg-type]
        finally:
            del rollout_buffer.add  # back to the class method

    def _dump_logs(self, iteration: int = 0) -> None:
        st = self.executed_stats
        if st["steps"]:
            self.logger.record("executed/replaced_fraction", st["replaced"] / st["steps"])
        if st["replaced"]:
            self.logger.record("executed/mean_logp_delta", st["logp_delta_sum"] / st["replaced"])
        super()._dump_logs(iteration)


# ------------------------------------------------------------------------------------------
# callbacks
# ------------------------------------------------------------------------------------------
class SafetyCallback(BaseCallback):
    """Count violations (``info["cost"] > 0``) and shield activity on every training step.

    Logged at each rollout end under ``safety/`` and ``shield/``; totals in :attr:`totals`.
    Also times the rollouts (env stepping + policy inference) for the throughput figures.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.steps = 0
        self.violation_steps = 0
        self.violation_episodes = 0
        self.episodes = 0
        self.successes = 0
        self.by_type: Counter[str] = Counter()
        self.interventions = 0
        self.correction_sum = 0.0
        self.relaxed = 0
        self.backup = 0
        self.unverified = 0
        self.rollout_time = 0.0
        self._ep_violated: np.ndarray | None = None
        self._t_rollout = 0.0
        self._roll = {"steps": 0, "interventions": 0, "correction": 0.0}

    def _on_training_start(self) -> None:
        self._ep_violated = np.zeros(self.training_env.num_envs, dtype=bool)

    def _on_rollout_start(self) -> None:
        self._t_rollout = time.perf_counter()
        self._roll = {"steps": 0, "interventions": 0, "correction": 0.0}

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        dones = self.locals["dones"]
        assert self._ep_violated is not None
        for i, info in enumerate(infos):
            self.steps += 1
            self._roll["steps"] += 1
            if float(info.get("cost", 0.0)) > 0.0:
                self.violation_steps += 1
                if not self._ep_violated[i]:
                    self._ep_violated[i] = True
                    reason = (info.get("spec") or {}).get("violation") or "cost"
                    self.by_type[str(reason)] += 1
            sh = info.get("shield")
            if sh is not None:
                hit = bool(sh.get("intervened", False))
                corr = float(sh.get("correction_norm", 0.0))
                self.interventions += hit
                self.correction_sum += corr
                self._roll["interventions"] += hit
                self._roll["correction"] += corr
                status = sh.get("status")
                self.relaxed += status == "relaxed"
                self.backup += status == "backup"
                self.unverified += not bool(sh.get("verified", True))
            if dones[i]:
                self.episodes += 1
                self.violation_episodes += bool(self._ep_violated[i])
                self.successes += bool(info.get("is_success", False))
                self._ep_violated[i] = False
        return True

    def _on_rollout_end(self) -> None:
        self.rollout_time += time.perf_counter() - self._t_rollout
        rec = self.logger.record
        rec("safety/violation_steps_total", self.violation_steps)
        rec("safety/violation_episodes_total", self.violation_episodes)
        rec("safety/episodes_total", self.episodes)
        if self._roll["steps"]:
            rec("shield/intervention_rate", self._roll["interventions"] / self._roll["steps"])
            rec("shield/mean_correction", self._roll["correction"] / self._roll["steps"])
        rec("shield/qp_relaxed_total", self.relaxed)
        rec("shield/unverified_total", self.unverified)

    @property
    def totals(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "episodes": self.episodes,
            "successes": self.successes,
            "violation_steps": self.violation_steps,
            "violation_episodes": self.violation_episodes,
            "violations_by_type": dict(self.by_type),
            "interventions": self.interventions,
            "intervention_rate": self.interventions / self.steps if self.steps else None,
            "mean_correction": self.correction_sum / self.steps if self.steps else None,
            "qp_relaxed": self.relaxed,
            "backup_steps": self.backup,
            "unverified_steps": self.unverified,
        }


class SpecEvalCallback(BaseCallback):
    """Every ``eval_freq`` env steps, run :func:`evaluate_policy` (deterministic policy, the
    current VecNormalize statistics, fixed seeds) and log ``eval/`` metrics, including the
    spec satisfaction rate. Keeps the best model (satisfaction, then mean return)."""

    def __init__(
        self,
        config: TrainConfig,
        eval_freq: int,
        n_episodes: int,
        best_path: str | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.config = config
        self.eval_freq = int(eval_freq)
        self.n_episodes = int(n_episodes)
        self.best_path = best_path
        self.history: list[dict[str, Any]] = []
        self.eval_time = 0.0
        self.eval_time_in_rollouts = 0.0
        self._env: gym.Env | None = None
        self._next = self.eval_freq
        self._best: tuple[float, float] = (-math.inf, -math.inf)
        self._t0 = 0.0

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        self._env = make_eval_env(
            self.config.env_id,
            self.config.shield,
            self.config.shield_kwargs,
            self.config.env_kwargs,
        )

    def evaluate(self) -> EvaluationResult:
        assert self._env is not None
        t = time.perf_counter()
        pol = SB3Policy.from_vecnormalize(self.model, self.model.get_vec_normalize_env())
        res = evaluate_policy(
            pol,
            self.config.env_id,
            n_episodes=self.n_episodes,
            seed=self.config.eval_seed,
            shield=self.config.shield,
            shield_kwargs=self.config.shield_kwargs,
            env_kwargs=self.config.env_kwargs,
            intersample=0,
            keep_trajectories=0,
            name="ppo",
            env=self._env,
        )
        dt = time.perf_counter() - t
        self.eval_time += dt
        m = res.metrics
        rec = self.logger.record
        rec("eval/spec_satisfaction", m.satisfaction_rate)
        rec("eval/spec_satisfaction_wilson_lo", m.satisfaction_ci[0])
        rec("eval/violation_rate", m.violation_rate)
        rec("eval/mean_return", m.mean_return)
        rec("eval/mean_reach_time", m.mean_reach_time)
        rec("eval/sup_input_norm", m.sup_input_norm)
        if self.config.shield:
            rec("eval/intervention_rate", m.intervention_rate)
            rec("eval/mean_correction", m.mean_correction)
        self.history.append(
            {
                "timesteps": int(self.num_timesteps),
                "wall_time": time.perf_counter() - self._t0,
                "satisfaction_rate": m.satisfaction_rate,
                "violation_rate": m.violation_rate,
                "mean_return": m.mean_return,
                "mean_reach_time": m.mean_reach_time,
                "intervention_rate": m.intervention_rate,
                "mean_correction": m.mean_correction,
                "sup_input_norm": m.sup_input_norm,
                "mean_input_integral": m.mean_input_integral,
            }
        )
        key = (m.satisfaction_rate, m.mean_return)
        if self.best_path is not None and key > self._best:
            self._best = key
            self.model.save(os.path.join(self.best_path, "best_model.zip"))
            vn = self.model.get_vec_normalize_env()
            if vn is not None:
                vn.save(os.path.join(self.best_path, "best_vecnormalize.pkl"))
        if self.verbose:
            print(
                f"[eval @ {self.num_timesteps}] satisfaction {m.satisfaction_rate:.3f} "
                f"return {m.mean_return:.2f} interventions {m.intervention_rate:.3f} ({dt:.1f} s)"
            )
        return res

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.num_timesteps >= self._next:
            self._next += self.eval_freq
            t = time.perf_counter()
            self.evaluate()
            self.eval_time_in_rollouts += time.perf_counter() - t
        return True

    def _on_training_end(self) -> None:
        if self.eval_freq > 0 and (
            not self.history or self.history[-1]["timesteps"] != self.num_timesteps
        ):
            self.evaluate()
        if self._env is not None:
            self._env.close()
            self._env = None


def _plateau(history: list[dict[str, Any]], frac: float = 0.05) -> dict[str, Any] | None:
    """First evaluation whose mean return is within ``frac`` of the (first -> best) gain."""
    if not history:
        return None
    rets = [h["mean_return"] for h in history]
    best, first = max(rets), rets[0]
    thresh = best - frac * abs(best - first)
    for h in history:
        if h["mean_return"] >= thresh:
            return {
                "timesteps": h["timesteps"],
                "wall_time": h["wall_time"],
                "criterion": (
                    f"first periodic evaluation with mean return >= best - {frac:g} (best - first)"
                ),
            }
    return None  # pragma: no cover - the best one qualifies


# ------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What :func:`train` returns (the model stays usable in memory)."""

    config: TrainConfig
    out_dir: Path
    model_path: Path
    vecnormalize_path: Path
    config_path: Path
    summary_path: Path
    summary: dict[str, Any]
    model: Any = None


def train(config: TrainConfig, out_dir: str | os.PathLike[str] | None = None) -> TrainResult:
    """Train PPO as configured and write the files listed in the module docstring into
    ``out_dir`` (default ``config.out``; ``scripts/train_ppo.py`` gives a temporary folder
    that becomes ``config.out`` when the run succeeded)."""
    _set_torch_threads(config.torch_threads)
    if config.env_id not in gym.registry:
        raise gym.error.UnregisteredEnv(f"environment id {config.env_id!r} is not registered")
    out = Path(config.out if out_dir is None else out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "config.json"
    # "keep": an infinite option must read back as inf (load_sb3_policy reads this file)
    jsonio.write_json(config_path, config.to_dict(), indent=2, nonfinite="keep")

    t_start = time.perf_counter()
    venv = make_training_env(config, str(out / "monitor"))
    t_envs = time.perf_counter() - t_start
    model = _make_model(config, venv, out)
    safety = SafetyCallback()
    spec_eval, callbacks = _callbacks(config, out, safety)
    t_learn = time.perf_counter()
    model.learn(
        total_timesteps=config.timesteps,
        callback=callbacks,
        progress_bar=config.progress_bar,
        tb_log_name="shielded" if config.shield else "unshielded",
    )
    learn_time = time.perf_counter() - t_learn
    model_path = out / "model.zip"
    vn_path = out / "vecnormalize.pkl"
    model.save(model_path)
    venv.save(str(vn_path))
    venv.close()
    timing = {
        "wall_clock_total_s": time.perf_counter() - t_start,
        "env_construction_s": t_envs,
        "learn_s": learn_time,
    }
    summary = _summary(config, model, safety, spec_eval, timing)
    summary_path = out / "training_summary.json"
    jsonio.write_json(summary_path, summary, indent=2)
    return TrainResult(
        config=config,
        out_dir=out,
        model_path=model_path,
        vecnormalize_path=vn_path,
        config_path=config_path,
        summary_path=summary_path,
        summary=summary,
        model=model,
    )


def _make_model(config: TrainConfig, venv: VecEnv, out: Path) -> ExecutedActionPPO:
    """The PPO model of ``config`` on ``venv`` (TensorBoard logs under ``out/tb``)."""
    return ExecutedActionPPO(
        "MlpPolicy",
        venv,
        learn_executed_action=config.executed_action,
        learning_rate=config.learning_rate,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        policy_kwargs={"net_arch": list(config.net_arch), "log_std_init": config.log_std_init},
        tensorboard_log=str(out / "tb") if config.tensorboard else None,
        seed=config.seed,
        device=config.device,
        verbose=config.verbose,
    )


def _callbacks(
    config: TrainConfig, out: Path, safety: SafetyCallback
) -> tuple[SpecEvalCallback | None, CallbackList]:
    """The safety counter, the periodic spec evaluation (if on) and checkpoints (if on)."""
    callbacks: list[BaseCallback] = [safety]
    spec_eval: SpecEvalCallback | None = None
    if config.eval_freq > 0 and config.eval_episodes > 0:
        spec_eval = SpecEvalCallback(
            config, config.eval_freq, config.eval_episodes, str(out), verbose=config.verbose
        )
        callbacks.append(spec_eval)
    if config.checkpoint_freq > 0:
        callbacks.append(
            CheckpointCallback(
                save_freq=max(config.checkpoint_freq // config.n_envs, 1),
                save_path=str(out / "checkpoints"),
                name_prefix="ppo",
                save_vecnormalize=True,
            )
        )
    return spec_eval, CallbackList(callbacks)


def _summary(
    config: TrainConfig,
    model: ExecutedActionPPO,
    safety: SafetyCallback,
    spec_eval: SpecEvalCallback | None,
    timing: dict[str, float],
) -> dict[str, Any]:
    """``training_summary.json``: throughput with the periodic evaluation taken out, the
    violations counted during training and the evaluation history."""
    learn_time = timing["learn_s"]
    eval_time = spec_eval.eval_time if spec_eval is not None else 0.0
    eval_in_rollouts = spec_eval.eval_time_in_rollouts if spec_eval is not None else 0.0
    steps = int(model.num_timesteps)
    train_time = learn_time - eval_time
    rollout_time = safety.rollout_time - eval_in_rollouts
    history = spec_eval.history if spec_eval is not None else []
    return {
        "env_id": config.env_id,
        "shield": config.shield,
        "executed_action": config.executed_action,
        "timesteps": steps,
        "n_envs": config.n_envs,
        "vec_env": resolve_vec_env(config),
        "torch_threads": th.get_num_threads(),
        "wall_clock_total_s": timing["wall_clock_total_s"],
        "env_construction_s": timing["env_construction_s"],
        "learn_s": learn_time,
        "periodic_eval_s": eval_time,
        "rollout_s": rollout_time,
        "update_s": train_time - rollout_time,
        "throughput_steps_per_s": steps / train_time if train_time > 0 else None,
        "rollout_steps_per_s": steps / rollout_time if rollout_time > 0 else None,
        "training": safety.totals,
        "executed_action_stats": dict(model.executed_stats),
        "eval_history": history,
        "plateau": _plateau(history),
    }


# ------------------------------------------------------------------------------------------
# command line (scripts/train_ppo.py)
# ------------------------------------------------------------------------------------------
def _parser() -> Any:
    """The argument parser of ``scripts/train_ppo.py``."""
    from sttcbf_gym.cli import ArgumentParser
    from sttcbf_gym.evaluation import add_shield_arguments

    ap = ArgumentParser(
        description="Train PPO (optionally behind the STT-CBF shield) on a PT-RAS env, then "
        "evaluate the saved model and print the spec-satisfaction table. Every argument is "
        "checked (env built once, --compare names, --out) before training starts.",
    )
    d = TrainConfig()
    _add_run_arguments(ap, d)
    _add_ppo_arguments(ap, d)
    _add_callback_arguments(ap, d)
    _add_final_evaluation_arguments(ap)
    add_shield_arguments(ap)
    return ap


def _add_run_arguments(ap: Any, d: TrainConfig) -> None:
    """What to train and where: preset, env, spec, shield, budget, seed, output."""
    import argparse

    ap.add_argument(
        "--quick",
        action="store_true",
        help=f"short shielded run on {QUICK_PRESET['env_id']}: "
        + ", ".join(f"{k}={v}" for k, v in QUICK_PRESET.items() if k != "env_id")
        + ", out=runs/quick (explicit options override it)",
    )
    ap.add_argument("--env", default=None, help=f"env id (default {d.env_id})")
    ap.add_argument("--env-kwargs", default=None, help="JSON dict of gym.make options")
    ap.add_argument(
        "--spec",
        metavar="FILE.json",
        help="custom task spec (Spec.to_dict JSON) for envs with a spec= option; stored in "
        "config.json, so evaluate.py uses it for the model too",
    )
    ap.add_argument(
        "--shield", action=argparse.BooleanOptionalAction, default=None, help="default: on"
    )
    ap.add_argument(
        "--executed-action",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="store the shield's executed action (log-prob recomputed) instead of the sampled one",
    )
    ap.add_argument("--timesteps", type=int, default=None, help=f"default {d.timesteps}")
    ap.add_argument("--n-envs", type=int, default=None, help=f"default {d.n_envs}")
    ap.add_argument("--vec-env", choices=("auto", "dummy", "subproc"), default=None)
    ap.add_argument("--seed", type=int, default=None, help=f"default {d.seed}")
    ap.add_argument(
        "--out",
        default=None,
        help=f"output folder (default {d.out}), written in a temporary folder beside it and "
        "moved into place when the run (training and final evaluation) succeeded; an existing "
        "non-empty one needs --overwrite",
    )
    ap.add_argument(
        "--overwrite", action="store_true", help="replace an existing --out (after success)"
    )


def _add_ppo_arguments(ap: Any, d: TrainConfig) -> None:
    ppo = ap.add_argument_group("PPO")
    for flag, typ in (
        ("learning-rate", float),
        ("n-steps", int),
        ("batch-size", int),
        ("n-epochs", int),
        ("gamma", float),
        ("gae-lambda", float),
        ("clip-range", float),
        ("ent-coef", float),
        ("log-std-init", float),
    ):
        key = flag.replace("-", "_")
        ppo.add_argument(f"--{flag}", type=typ, default=None, help=f"default {getattr(d, key)}")
    ppo.add_argument("--net-arch", default=None, help="hidden sizes, e.g. 64,64")


def _add_callback_arguments(ap: Any, d: TrainConfig) -> None:
    cb = ap.add_argument_group("callbacks")
    cb.add_argument(
        "--eval-freq", type=int, default=None, help=f"env steps (default {d.eval_freq})"
    )
    cb.add_argument("--eval-episodes", type=int, default=None, help=f"default {d.eval_episodes}")
    cb.add_argument("--checkpoint-freq", type=int, default=None)
    cb.add_argument("--no-progress", action="store_true", help="no progress bars")
    cb.add_argument("--no-tensorboard", action="store_true")
    cb.add_argument("--verbose", type=int, default=None)


def _add_final_evaluation_arguments(ap: Any) -> None:
    from sttcbf_gym.evaluation import BUILTIN_POLICIES

    fe = ap.add_argument_group("final evaluation")
    fe.add_argument(
        "--final-episodes", type=int, default=100, help="episodes (0: skip the evaluation)"
    )
    fe.add_argument("--final-seed", type=int, default=10_000)
    fe.add_argument(
        "--compare",
        default="zero",
        help=f"comma-separated built-ins evaluated alongside ({', '.join(BUILTIN_POLICIES)}; "
        "'' for none)",
    )
    fe.add_argument("--no-plots", action="store_true")


_EXPLICIT = (
    "shield", "executed_action", "timesteps", "n_envs", "vec_env", "seed", "out",
    "learning_rate", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range",
    "ent_coef", "log_std_init", "eval_freq", "eval_episodes", "checkpoint_freq", "verbose",
)  # fmt: skip


def _cli_config(args: Any) -> tuple[TrainConfig, list[str]]:
    """The :class:`TrainConfig` and ``--compare`` names of the command line, all checked
    (UsageError) and the env built once with its options and the shield's."""
    from sttcbf_gym import cli
    from sttcbf_gym.evaluation import BUILTIN_POLICIES, shield_kwargs_from_args
    from sttcbf_gym.validation import did_you_mean

    values: dict[str, Any] = dict(QUICK_PRESET) if args.quick else {}
    if args.quick:
        values["out"] = "runs/quick"
    if args.env is not None:
        values["env_id"] = args.env
    values.update({k: getattr(args, k) for k in _EXPLICIT if getattr(args, k) is not None})
    if args.net_arch:
        parts = [x.strip() for x in args.net_arch.split(",") if x.strip()]
        if not parts or not all(x.isdigit() and int(x) > 0 for x in parts):
            raise cli.UsageError(
                f"--net-arch: hidden sizes must be positive ints separated by commas, such as "
                f"64,64; got {args.net_arch!r}"
            )
        values["net_arch"] = [int(x) for x in parts]
    env_id = str(values.get("env_id", TrainConfig.env_id))
    cli.check_env_id(env_id)
    kw = cli.mapping_arg(args.env_kwargs, "--env-kwargs") if args.env_kwargs else {}
    if args.spec:
        cli.check_spec_option(env_id)
        kw["spec"] = cli.read_spec_file(args.spec)
    values["env_kwargs"] = kw
    values["shield_kwargs"] = {**TrainConfig().shield_kwargs, **shield_kwargs_from_args(args)}
    values["progress_bar"] = not args.no_progress
    values["tensorboard"] = not args.no_tensorboard
    with cli.validating():
        config = TrainConfig(**values)
        if args.final_episodes < 0:
            raise ValueError(f"--final-episodes must be >= 0, got {args.final_episodes}")
    compare = [c.strip() for c in args.compare.split(",") if c.strip()]
    for name in compare:
        if name not in BUILTIN_POLICIES:
            raise cli.UsageError(
                f"--compare: {name!r} is not a built-in policy; choose from "
                f"{', '.join(BUILTIN_POLICIES)}{did_you_mean(name, BUILTIN_POLICIES)}"
            )
    cli.check_output_dir(config.out, overwrite=args.overwrite)
    with cli.validating():
        # the env and shield options fail here rather than after the first rollout; the
        # shield is built when the final evaluation of the built-ins needs it
        env = make_eval_env(
            config.env_id,
            config.shield or bool(compare and args.final_episodes),
            config.shield_kwargs,
            config.env_kwargs,
        )
        env.close()
    return config, compare


def main(argv: list[str] | None = None) -> int:
    """``scripts/train_ppo.py``: train, then evaluate the saved model and print the table."""
    from sttcbf_gym import cli
    from sttcbf_gym.evaluation import error_summary, format_table, write_report

    args = _parser().parse_args(argv)
    config, compare = _cli_config(args)
    t0 = time.perf_counter()
    label = "shielded" if config.shield else "unshielded"
    print(
        f"training {label} PPO on {config.env_id}: {config.timesteps} steps, "
        f"{config.n_envs} envs, seed {config.seed} -> {config.out}",
        flush=True,
    )
    with cli.staged_output(config.out, overwrite=args.overwrite) as stage:
        result = train(config, out_dir=stage)
        _print_training(result)
        if args.final_episodes > 0:
            results = _final_evaluation(result, config, compare, args)
            print()
            print(format_table(results))
            write_report(results, stage / "eval", plots=not args.no_plots)
            for res in results:
                line = error_summary(res)
                if line is not None:
                    print(f"warning: {line}", file=sys.stderr)
    out = Path(config.out)
    if args.final_episodes > 0:
        ev = out / "eval"
        print(f"evaluation files: {ev / 'evaluation.json'}, {ev / 'evaluation.csv'}")
    print(f"total wall clock {time.perf_counter() - t0:.1f} s; model {out / 'model.zip'}")
    return 0


def _print_training(result: TrainResult) -> None:
    s = result.summary
    tr = s["training"]
    print(
        f"trained in {s['wall_clock_total_s']:.1f} s: {s['throughput_steps_per_s']:.0f} env "
        f"steps/s (rollouts {s['rollout_steps_per_s']:.0f} steps/s); episodes {tr['episodes']}, "
        f"violations during training: {tr['violation_steps']} steps in "
        f"{tr['violation_episodes']} episodes"
        + (
            f"; shield interventions {tr['intervention_rate']:.3f} of steps"
            if result.config.shield and tr["intervention_rate"] is not None
            else ""
        ),
        flush=True,
    )


def _final_evaluation(
    result: TrainResult, config: TrainConfig, compare: list[str], args: Any
) -> list[EvaluationResult]:
    """The trained model and the ``--compare`` built-ins on the same seeds."""
    from sttcbf_gym.cli import episode_progress

    label = "shielded" if config.shield else "unshielded"
    runs: list[tuple[str, dict[str, Any]]] = [
        (str(result.model_path), {"name": f"PPO ({label})"})
    ]
    for name in compare:
        runs.append(
            (
                name,
                {
                    "env_id": config.env_id,
                    "shield": True,
                    "shield_kwargs": config.shield_kwargs,
                    "env_kwargs": config.env_kwargs,
                },
            )
        )
    results = []
    for policy, kwargs in runs:
        desc = kwargs.get("name", policy)
        with episode_progress(desc, args.final_episodes, not args.no_progress) as progress:
            results.append(
                evaluate_policy(
                    policy,
                    n_episodes=args.final_episodes,
                    seed=args.final_seed,
                    progress=progress or False,
                    **kwargs,
                )
            )
    return results
