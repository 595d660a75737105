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
from sttcbf_gym.row_filter import MIN_ROWS_PER_THREAD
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
    ``row_qp_us_per_env`` the same with ``verify=False`` (CBF row and exact QP only);
    ``shielded_threads_2`` and ``shield_us_per_env_threads_2`` the shield with ``threads=2``
    (N >= 128; the env itself steps on one core).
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
        env = OmniRobotPTRASVectorEnv(N, **kw)
        n_warm = 3 * env.max_steps if warmup_steps is None else int(warmup_steps)
        acts = _Actions(rng.uniform(-1.0, 1.0, size=(64, N, 3)).astype(np.float32))
        res: dict[str, Any] = {"unshielded": _warm_rate(env, N, acts, seed, n_warm, min_time)}
        res["pool_tubes"] = len(env.tube_pool)
        env.close()
        if shield:
            res.update(_shield_rates(N, kw, acts, seed, n_warm, min_time))
        out["omni_vector"][N] = res
    if cartpole:
        out["cartpole"] = _cartpole_rates(sizes, rng, seed, min_time)
    return out


class _Actions:
    """Pre-sampled batches of actions, one per step, cycling; the runs at one size continue
    the same cycle."""

    def __init__(self, batches: NDArray[Any]) -> None:
        self.batches, self.i = batches, 0

    def next(self) -> NDArray[Any]:
        a = self.batches[self.i % len(self.batches)]
        self.i += 1
        return a


def _warm_rate(
    env: Any,
    n_envs: int,
    acts: _Actions,
    seed: int,
    n_warm: int,
    min_time: float,
    on_warm: Callable[[], None] | None = None,
) -> dict[str, float]:
    """:func:`_rate` of stepping ``env`` after a reset and ``n_warm`` steps (then
    ``on_warm()``, which may reset counters)."""
    env.reset(seed=seed)

    def step() -> None:
        env.step(acts.next())

    for _ in range(n_warm):
        step()
    if on_warm is not None:
        on_warm()
    return _rate(step, n_envs, min_time)


def _shield_rates(
    N: int, kw: dict[str, Any], acts: _Actions, seed: int, n_warm: int, min_time: float
) -> dict[str, Any]:
    """Rates under the batched shield, with and without the sampled-data verification, and
    the wall time of its ``filter`` per filtered sub-env step (the warm-up not counted)."""
    res: dict[str, Any] = {}
    res["shielded"], res["shield_us_per_env"], res["shield_stats"] = _timed_shield(
        N, kw, acts, seed, n_warm, min_time)  # fmt: skip
    if N >= 2 * MIN_ROWS_PER_THREAD:  # the same on the machine's two cores (threads=2)
        res["shielded_threads_2"], res["shield_us_per_env_threads_2"], _ = _timed_shield(
            N, kw, acts, seed, n_warm, min_time, threads=2)  # fmt: skip
    # the row and the exact QP alone (no sampled-data verification)
    res["shielded_no_verify"], res["row_qp_us_per_env"], _ = _timed_shield(
        N, kw, acts, seed, n_warm, min_time, verify=False)  # fmt: skip
    return res


def _timed_shield(
    N: int, kw: dict[str, Any], acts: _Actions, seed: int, n_warm: int, min_time: float,
    **shield_kw: Any,
) -> tuple[dict[str, float], float, dict[str, Any]]:  # fmt: skip
    """(rates, filter us per env, stats) of a batched shield with ``shield_kw`` on a fresh
    vector env (without verification the warm-up is at most one episode)."""
    env = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(N, **kw), **shield_kw)
    if shield_kw.get("verify", True) is False:
        n_warm = min(n_warm, env.unwrapped.max_steps)
    rate = _warm_rate(env, N, acts, seed, n_warm, min_time, _restart(env))
    out = rate, _filter_us_per_env(env.timing), dict(env.stats)
    env.close()
    return out


def _restart(shield: BatchedSTTCBFShield) -> Callable[[], None]:
    """A callback that zeroes the filter-time counters of ``shield``."""
    return lambda: shield.timing.update(filter_s=0.0, env_steps=0)


def _filter_us_per_env(timing: dict[str, float]) -> float:
    return 1e6 * timing["filter_s"] / max(timing["env_steps"], 1)


def _cartpole_rates(
    sizes: Sequence[int], rng: np.random.Generator, seed: int, min_time: float
) -> dict[str, Any]:
    """The reference: CartPole-v1 single (random actions, reset on episode end) and as
    Gymnasium's native vector env at each size."""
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
    return cp
