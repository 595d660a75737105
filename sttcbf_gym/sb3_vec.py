"""Stable-Baselines3 ``VecEnv`` adapter for native Gymnasium vector envs (NEXT_STEP autoreset).

SB3 does not accept Gymnasium ``VectorEnv`` objects: its algorithms need its own
:class:`stable_baselines3.common.vec_env.VecEnv` API, whose semantics differ:

* SB3 auto-resets *in the same step*: the observation returned for a finished sub-env is the
  first observation of its next episode, the last observation of the finished episode goes to
  ``infos[i]["terminal_observation"]``, ``dones[i] = terminated or truncated`` and
  ``infos[i]["TimeLimit.truncated"] = truncated and not terminated`` (used for bootstrapping).
* Gymnasium 1.x native vector envs auto-reset on the *next* step (NEXT_STEP): the finished
  sub-env's final observation is returned, and the following ``step`` ignores its action and
  returns the reset observation with reward 0.

:class:`SB3VecEnvAdapter` converts: after every ``step`` of the wrapped vector env, the sub-envs
that finished are reset at once with ``reset(options={"reset_mask": done})`` (so that the
next action the policy picks for them acts on their new episode, never ignored), their final
observation is stored in ``terminal_observation`` and the reset observation is returned in
its place. Rewards and dones are exactly those of the finished step.

Infos: one dict per sub-env (SB3's format), with the scalar entries of the vector env's info
dict for ``info_keys`` (default: ``is_success``, which feeds SB3's success-rate logging, and
``cost``), ``TimeLimit.truncated``, and, for finished sub-envs, ``terminal_observation`` and
``final_info`` (that sub-env's full info of the finishing step, nested dicts sliced). Building
N Python dicts per step is the adapter's main cost; keep ``info_keys`` short for large N.

Usage::

    venv = gym.make_vec("OmniRobotPTRAS-v0", num_envs=64, vectorization_mode="vector_entry_point")
    venv = BatchedSTTCBFShield(venv)            # optional: batched shield
    env = VecMonitor(SB3VecEnvAdapter(venv))    # episode statistics for SB3's logger
    PPO("MlpPolicy", env).learn(100_000)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

__all__ = ["SB3VecEnvAdapter", "benchmark_ppo", "slice_info"]


def slice_info(info: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s entries of a Gymnasium vector info dict (masks ``_key`` respected)."""
    out: dict[str, Any] = {}
    for key, val in info.items():
        if key.startswith("_"):
            continue
        mask = info.get(f"_{key}")
        if mask is not None and not bool(mask[i]):
            continue
        if isinstance(val, dict):
            out[key] = slice_info(val, i)
        else:
            v = val[i]
            out[key] = v.item() if isinstance(v, np.generic) else v
    return out


class SB3VecEnvAdapter(VecEnv):
    """An SB3 ``VecEnv`` over a Gymnasium vector env with NEXT_STEP (or DISABLED) autoreset.

    Args:
        venv: the Gymnasium vector env (e.g. ``OmniRobotPTRASVectorEnv``, possibly wrapped by
            ``BatchedSTTCBFShield``); it must support partial resets through
            ``reset(options={"reset_mask": mask})``.
        info_keys: top-level scalar info keys copied into every sub-env's info dict.
    """

    def __init__(
        self, venv: gym.vector.VectorEnv, info_keys: Sequence[str] = ("is_success", "cost")
    ) -> None:
        mode = venv.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if isinstance(mode, str):
            mode = AutoresetMode(mode)
        if mode == AutoresetMode.SAME_STEP:
            raise ValueError(
                "SB3VecEnvAdapter converts from NEXT_STEP (or DISABLED) autoreset; got SAME_STEP"
            )
        self.venv = venv
        self.info_keys = tuple(info_keys)
        self.render_mode = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self.metadata = {"render_modes": [], "autoreset_mode": mode}
        self._actions: np.ndarray | None = None

    # -- core API -----------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        seeds = self._seeds
        seed: Any = None if all(s is None for s in seeds) else list(seeds)
        opts = self._options[0] if self._options and self._options[0] else None
        obs, info = self.venv.reset(seed=seed, options=opts)
        self.reset_infos = [slice_info(info, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_async() must be called before step_wait()")
        obs, rew, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        term = np.asarray(terminated, dtype=bool)
        trunc = np.asarray(truncated, dtype=bool)
        dones = term | trunc
        time_limit = trunc & ~term
        N = self.num_envs
        cols = []
        for key in self.info_keys:
            if key in info:
                vals = info[key]
                mask = info.get(f"_{key}")
                cols.append((key, vals.tolist(), None if mask is None else mask.tolist()))
        tl = time_limit.tolist()
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": tl[i]} for i in range(N)]
        for key, vals, mask in cols:
            for i in range(N):
                if mask is None or mask[i]:
                    infos[i][key] = vals[i]
        obs = np.array(obs, copy=True)
        if dones.any():
            rows = np.flatnonzero(dones)
            for i in rows.tolist():
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["final_info"] = slice_info(info, i)
            reset_obs, reset_info = self.venv.reset(options={"reset_mask": dones.copy()})
            obs[rows] = reset_obs[rows]
            for i in rows.tolist():
                self.reset_infos[i] = slice_info(reset_info, i)
        return obs, np.asarray(rew, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    # -- attributes ----------------------------------------------------------------------------
    def _target(self, name: str) -> Any:
        env: Any = self.venv
        while True:
            if name in vars(env) or hasattr(type(env), name):
                return getattr(env, name)
            inner = getattr(env, "env", None)
            if inner is None or inner is env:
                return getattr(env, name)
            env = inner

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The vector env's attribute (shared by all sub-envs), once per index."""
        val = self._target(attr_name)
        return [val for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set the attribute on the vector env (it is shared by all sub-envs)."""
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Call a method of the vector env once and return its result for each index."""
        res = self._target(method_name)(*method_args, **method_kwargs)
        return [res for _ in self._get_indices(indices)]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        """Native vector envs have no per-sub-env Gymnasium wrappers."""
        return [False for _ in self._get_indices(indices)]

    def _get_indices(self, indices: VecEnvIndices) -> Iterable[int]:
        return super()._get_indices(indices)

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]


def _single_shielded_env(shielded: bool) -> gym.Env:
    from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
    from sttcbf_gym.shields import STTCBFShield

    env: gym.Env = OmniRobotPTRASEnv()
    return STTCBFShield(env) if shielded else env


def benchmark_ppo(
    n_envs: int = 8,
    total_timesteps: int = 8192,
    *,
    shielded: bool = True,
    n_steps: int = 256,
    seed: int = 0,
    subproc: bool = True,
) -> dict[str, Any]:
    """PPO training throughput (env-steps/s of ``model.learn``) with this adapter over the
    native vector env (and the batched shield) against SB3's ``SubprocVecEnv`` of single envs
    (with ``STTCBFShield``) at equal ``n_envs``; also ``DummyVecEnv``. Same PPO settings, one
    torch thread, construction excluded from the timing."""
    import time

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv
    from sttcbf_gym.shields.batched import BatchedSTTCBFShield

    torch.set_num_threads(1)

    def learn(env: VecEnv) -> float:
        model = PPO(
            "MlpPolicy", env, n_steps=n_steps, batch_size=min(256, n_steps * n_envs),
            n_epochs=2, seed=seed, device="cpu", verbose=0,
        )  # fmt: skip
        t0 = time.perf_counter()
        model.learn(total_timesteps=total_timesteps)
        el = time.perf_counter() - t0
        env.close()
        return model.num_timesteps / el

    out: dict[str, Any] = {"n_envs": n_envs, "total_timesteps": total_timesteps}
    venv: gym.vector.VectorEnv = OmniRobotPTRASVectorEnv(n_envs)
    if shielded:
        venv = BatchedSTTCBFShield(venv)
    out["adapter"] = learn(VecMonitor(SB3VecEnvAdapter(venv)))
    fns = [lambda: _single_shielded_env(shielded) for _ in range(n_envs)]
    out["dummy_vec_env"] = learn(VecMonitor(DummyVecEnv(fns)))
    if subproc:
        import multiprocessing as mp

        method = "fork" if "fork" in mp.get_all_start_methods() else None
        out["subproc_vec_env"] = learn(VecMonitor(SubprocVecEnv(fns, start_method=method)))
        out["speedup_vs_subproc"] = out["adapter"] / out["subproc_vec_env"]
    out["speedup_vs_dummy"] = out["adapter"] / out["dummy_vec_env"]
    return out
