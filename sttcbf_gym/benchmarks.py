"""Throughput benchmarks of the package's environments and shields (``scripts/benchmark.py``).

Benchmark code lives here, above the environments and the shields it times, so that no
environment module imports a shield.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv
from sttcbf_gym.shields.batched import BatchedSTTCBFShield

__all__ = ["benchmark_vector"]

FloatArray = NDArray[np.float64]


def _rate(
    step: Callable[[], Any], n_envs: int, min_time: float, repeats: int = 3
) -> dict[str, float]:
    """Env-steps/s of ``step`` (one call = n_envs env-steps): the median over ``repeats`` runs
    of at least ``min_time`` s, by wall clock and by this process's CPU time (the machine may
    be shared: CPU time is what one core spends)."""
    wall, cpu = [], []
    for _ in range(repeats):
        n = 0
        t0, c0 = time.perf_counter(), time.process_time()
        while True:
            step()
            n += 1
            el = time.perf_counter() - t0
            if el >= min_time and n >= 3:
                break
        wall.append(n * n_envs / el)
        cpu.append(n * n_envs / max(time.process_time() - c0, 1e-9))
    return {"wall": float(np.median(wall)), "cpu": float(np.median(cpu))}


def benchmark_vector(
    sizes: Sequence[int] = (1, 64, 1024, 4096),
    *,
    min_time: float = 1.0,
    warmup_steps: int | None = None,
    shield: bool = True,
    cartpole: bool = True,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Env-steps per second of the vector env (unshielded and shielded) and of CartPole-v1.

    One core (numpy's element-wise kernels are single-threaded), pre-sampled uniform random
    actions, NEXT_STEP autoresets counted in. Each rate is the median of 3 runs of at least
    ``min_time`` s after ``warmup_steps`` steps (default: 3 episode lengths, so that the
    start-cell tubes are synthesized and tabulated before timing). Rates are reported by wall
    clock and by process CPU time.

    Returns ``{"machine": {...}, "omni_vector": {N: {"unshielded": {"wall", "cpu"},
    "shielded": {...}, "shield_us_per_env": ..., "shield_stats": ..., "pool_tubes": ...}},
    "cartpole": {"single": {...}, "vector_N": {...}}}``; ``shield_us_per_env`` is the wall
    time spent in ``BatchedSTTCBFShield.filter`` (row, QP, verification) per filtered
    sub-env step, measured during the shielded runs; ``shielded_no_verify`` and
    ``row_qp_us_per_env`` the same with ``verify=False`` (CBF row and exact QP only).
    """
    out: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "gymnasium": gym.__version__,
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
        },
        "omni_vector": {},
    }
    kw = dict(env_kwargs or {})
    rng = np.random.default_rng(seed)
    for N in sizes:
        res: dict[str, Any] = {}
        env = OmniRobotPTRASVectorEnv(N, **kw)
        n_warm = 3 * env.max_steps if warmup_steps is None else int(warmup_steps)
        acts = rng.uniform(-1.0, 1.0, size=(64, N, 3)).astype(np.float32)
        env.reset(seed=seed)
        it = [0]

        def step_plain(env: Any = env, acts: FloatArray = acts, it: list[int] = it) -> None:
            env.step(acts[it[0] % 64])
            it[0] += 1

        for _ in range(n_warm):
            step_plain()
        res["unshielded"] = _rate(step_plain, N, min_time)
        res["pool_tubes"] = len(env.tube_pool)
        env.close()
        if shield:
            senv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N, **kw))
            senv.reset(seed=seed)

            def step_sh(senv: Any = senv, acts: FloatArray = acts, it: list[int] = it) -> None:
                senv.step(acts[it[0] % 64])
                it[0] += 1

            for _ in range(n_warm):
                step_sh()
            senv.timing.update(filter_s=0.0, env_steps=0)
            res["shielded"] = _rate(step_sh, N, min_time)
            tm = senv.timing
            res["shield_us_per_env"] = 1e6 * tm["filter_s"] / max(tm["env_steps"], 1)
            res["shield_stats"] = dict(senv.stats)
            senv.close()
            # the row and the exact QP alone (no sampled-data verification)
            qenv = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N, **kw), verify=False)
            qenv.reset(seed=seed)

            def step_q(qenv: Any = qenv, acts: FloatArray = acts, it: list[int] = it) -> None:
                qenv.step(acts[it[0] % 64])
                it[0] += 1

            for _ in range(min(n_warm, qenv.unwrapped.max_steps)):
                step_q()
            qenv.timing.update(filter_s=0.0, env_steps=0)
            res["shielded_no_verify"] = _rate(step_q, N, min_time)
            res["row_qp_us_per_env"] = (
                1e6 * qenv.timing["filter_s"] / max(qenv.timing["env_steps"], 1)
            )
            qenv.close()
        out["omni_vector"][N] = res
    if cartpole:
        cp: dict[str, Any] = {}
        single = gym.make("CartPole-v1")
        single.reset(seed=seed)
        sa = [single.action_space.sample() for _ in range(1000)]
        j = [0]

        def cp_step() -> None:
            _, _, te, tr, _ = single.step(sa[j[0] % 1000])
            j[0] += 1
            if te or tr:
                single.reset()

        cp["single"] = _rate(cp_step, 1, min_time)
        single.close()
        for N in sizes:
            venv = gym.make_vec("CartPole-v1", num_envs=N, vectorization_mode="vector_entry_point")
            venv.reset(seed=seed)
            va = rng.integers(0, 2, size=(64, N))

            def cpv_step(venv: Any = venv, va: NDArray[np.int64] = va) -> None:
                venv.step(va[j[0] % 64])
                j[0] += 1

            for _ in range(50):
                cpv_step()
            cp[f"vector_{N}"] = _rate(cpv_step, N, min_time)
            venv.close()
        out["cartpole"] = cp
    return out
