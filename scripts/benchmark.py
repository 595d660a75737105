#!/usr/bin/env python
"""Performance benchmark of sttcbf-gym; prints ONE JSON object (optionally ``--out FILE``).

    PYTHONPATH=. python scripts/benchmark.py            # full run (a few minutes)
    PYTHONPATH=. python scripts/benchmark.py --quick    # smoke run (seconds), used by the tests

Single process, ``time.perf_counter``, warm-up before every timed loop; per-call figures are
medians over many calls (means reported next to them), rates are medians over repeated runs.

Sections (one function each; an environment that is not registered is reported as skipped):

* ``machine``            - python, numpy, platform, cpu count.
* ``shield_us_per_step`` - per QP back-end ("fast", "proxsuite", "qpsolvers:daqp"):
  ``qp_solve``: microseconds of ``shield.solver.solve(u_ref, a, beta)`` alone, replayed on
  the rows recorded from real shielded OmniRobotPTRAS-v0 episodes with random actions (every
  solve the shield made, tightening rounds included), with the largest deviation from the
  exact "fast" solution; ``filter``: microseconds of the full ``shield.filter(action)`` (row +
  QP + sampled-data verification) per step on fresh episodes, and the fraction of steps that
  ran the verification.
* ``env_step_rate``      - OmniRobotPTRAS-v0 through ``gym.make`` steps/s, resets counted in:
  without the shield (pre-sampled random actions, zero actions), with the shield (pre-sampled
  random actions, ZeroPolicy = min-norm STT-CBF); also with ``x0_sampling="barrier"``.
* ``reset_ms``           - reset milliseconds (median, mean), split into resets that reuse the
  cached tube and resets that re-synthesize one (``info["tube_resynthesized"]``).
* ``tube_synthesis_ms``  - the default spec with the env's synthesis options (with and without
  x0), a feasible 10-obstacle 2-D spec (certificate checked), and a spec comparable to the
  authors' z3 tube of docs/theory.md §A.1 (two reach windows, two obstacles, domain [0, 20]^2),
  next to the 950 ms reference.
* ``cartpole``           - CartPole-v1 steps/s in the same run (``action_space.sample()`` in the
  loop and pre-sampled actions), the reference for the shielded env's step rate.
* ``multi_uav``          - MultiUAVPayload-v0 (default configuration): steps/s and real-time
  factor (simulated s per wall s) without and with the shield (pre-sampled random actions,
  zero actions / min-norm), reset ms (URDF loaded once), first ``gym.make`` (tube synthesis)
  and cached ``gym.make`` times, direct tube synthesis, the acceleration tracking error of
  ``measure_tracking`` (RMS, max), and the issue's targets (>= 50x real time shielded,
  reset <= 5 ms median) with "met" flags next to gym-pybullet-drones (docs/theory.md §A.2).
* ``sweep``              - a shielded evaluation sweep (random policy, random specs) run by
  ``sttcbf_gym.sweep.run_sweep`` serially (the reference) and on a local Ray with 1 and 2
  workers: wall clock, Ray's overhead per episode, the 1 -> 2 worker scaling, and whether the
  three tables are identical.
* ``synthesis``          - tube synthesis time (median, p90, max; wall and CPU seconds) and
  solved counts on the fixed seeded family of :func:`sttcbf_gym.random_specs.random_specs`,
  2-D and 3-D (100 specs each; 4 and 3 with ``--quick``), with issue 13's 3-D targets.
* ``render``             - ``rgb_array`` frame times (median ms): OmniRobotPTRAS-v0 over 50
  frames against the 15 ms target, MultiUAVPayload-v0 over 20 frames.
* ``first_shielded_step`` - seconds from launching a fresh Python process to its first shielded
  step returning (imports, ``gym.make``, tube, reset, step), with the numba cache warm (one
  untimed launch first): the batched shield on the native vector env (numba kernels) and the
  single ``STTCBFShield``; per phase, and whether numba compiled in the timed processes.
* ``targets``            - the issue's targets next to the measured values, each with "met".

To add an environment: write a ``section_<name>(cfg)`` function returning a dict (or
``_skipped(...)``) and add it to :data:`SECTIONS`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

try:
    import sttcbf_gym  # registers the environments
except ImportError:  # run from a checkout without PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import sttcbf_gym  # noqa: F401

from sttcbf_gym import jsonio
from sttcbf_gym.cli import ArgumentParser, UsageError, run_main
from sttcbf_gym.controllers import ZeroPolicy
from sttcbf_gym.envs.layouts import default_spec
from sttcbf_gym.quiet import quiet_stdout
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube

FloatArray = NDArray[np.float64]

ROBOT_ID = "OmniRobotPTRAS-v0"
UAV_ID = "MultiUAVPayload-v0"
CARTPOLE_ID = "CartPole-v1"
BACKENDS: tuple[str, ...] = ("fast", "proxsuite", "qpsolvers:daqp")
#: docs/theory.md §A.1: the authors' z3 synthesis of the first tube takes about 0.95 s
Z3_REFERENCE_MS = 950.0

#: the issue's targets: (section path, key, comparison, bound)
TARGETS: dict[str, dict[str, Any]] = {
    "fast_qp_us_per_step": {"bound": 10.0, "op": "<="},
    "proxsuite_qp_us_per_step": {"bound": 40.0, "op": "<="},
    "default_tube_ms": {"bound": 20.0, "op": "<="},
    "ten_obstacle_tube_ms": {"bound": 200.0, "op": "<="},
    "reset_median_ms": {"bound": 2.0, "op": "<="},
    "shielded_over_cartpole_step_rate": {"bound": 0.5, "op": ">="},
    "vector_unshielded_steps_per_s_at_4096": {"bound": 2e6, "op": ">="},
    "vector_shielded_steps_per_s_at_4096": {"bound": 1e6, "op": ">="},
    "batched_shield_us_per_env_at_4096": {"bound": 0.2, "op": "<="},
    "first_shielded_step_s_warm_cache": {"bound": 3.0, "op": "<="},
    # the shared shield core (issue "one home for every formula")
    "single_shielded_over_unshielded": {"bound": 0.5, "op": ">="},
    "single_shielded_over_cartpole": {"bound": 0.25, "op": ">="},
    "single_filter_median_us": {"bound": 20.0, "op": "<="},
    "batched_robot_shielded_steps_per_s_at_4096": {"bound": 2e6, "op": ">="},
    "batched_robot_shield_us_per_env_at_4096": {"bound": 0.25, "op": "<="},
    "batched_point_mass_rd2_shielded_steps_per_s_at_4096": {"bound": 1e6, "op": ">="},
    "uav_shielded_real_time_factor": {"bound": 60.0, "op": ">="},
    "ppo_shielded_over_unshielded": {"bound": 0.8, "op": ">="},
}


@dataclass(frozen=True)
class Config:
    """Sizes of the timed loops."""

    quick: bool
    record_episodes: int  # shielded episodes whose QP rows are replayed
    qp_reps: int  # replays of the recorded rows per back-end
    filter_episodes: int  # episodes timed per back-end for the full filter
    rate_steps: int  # env steps per timed run
    rate_reps: int  # timed runs per configuration
    resets: int  # resets timed
    tube_reps: int  # syntheses timed per spec
    cartpole_steps: int
    warmup_steps: int
    seed: int = 0


FULL = Config(False, 20, 20, 10, 20_000, 5, 400, 15, 100_000, 2_000)
QUICK = Config(True, 2, 3, 1, 1_000, 2, 20, 2, 5_000, 200)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _registered(env_id: str) -> bool:
    return env_id in gym.registry


def _skipped(reason: str) -> dict[str, Any]:
    return {"skipped": True, "reason": reason}


def _stats_us(samples: Sequence[float]) -> dict[str, Any]:
    """Median/mean/p90 of durations given in seconds, in microseconds."""
    arr = np.asarray(samples, dtype=np.float64) * 1e6
    return {
        "median": float(np.median(arr)),
        "mean": float(arr.mean()),
        "p90": float(np.percentile(arr, 90)),
        "n": int(arr.size),
    }


def _stats_ms(samples: Sequence[float]) -> dict[str, Any] | None:
    if not samples:
        return None
    arr = np.asarray(samples, dtype=np.float64) * 1e3
    return {"median": float(np.median(arr)), "mean": float(arr.mean()), "n": int(arr.size)}


def _random_actions(n: int, seed: int, dim: int = 3) -> NDArray[np.float32]:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, dim)).astype(np.float32)


def _run_steps(
    env: gym.Env,
    n_steps: int,
    act: Callable[[Any, int], Any],
    seed: int,
) -> tuple[float, int]:
    """Step ``env`` n_steps times (resetting when an episode ends); (seconds, resets)."""
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    resets = 1
    for k in range(n_steps):
        obs, _, terminated, truncated, _ = env.step(act(obs, k))
        if terminated or truncated:
            obs, _ = env.reset()
            resets += 1
    return time.perf_counter() - t0, resets


def _rate(
    make: Callable[[], gym.Env],
    act_factory: Callable[[gym.Env], Callable[[Any, int], Any]],
    cfg: Config,
    seed: int,
) -> dict[str, Any]:
    """steps/s (median over cfg.rate_reps runs of cfg.rate_steps steps, resets counted in)."""
    env = make()
    act = act_factory(env)
    _run_steps(env, cfg.warmup_steps, act, seed + 999)
    rates: list[float] = []
    resets = 0
    base = env.unwrapped
    r0 = getattr(base, "tube_resynthesized", 0)
    for rep in range(cfg.rate_reps):
        dt, n_reset = _run_steps(env, cfg.rate_steps, act, seed + rep)
        rates.append(cfg.rate_steps / dt)
        resets += n_reset
    env.close()
    out: dict[str, Any] = {
        "steps_per_s": float(statistics.median(rates)),
        "steps_per_s_runs": rates,
        "steps_per_run": cfg.rate_steps,
        "resets": resets,
    }
    if hasattr(base, "tube_resynthesized"):
        out["tube_resynthesized"] = int(base.tube_resynthesized - r0)
    return out


# --------------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------------
def section_machine(cfg: Config) -> dict[str, Any]:
    import scipy

    return {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "gymnasium": gym.__version__,
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "quick": cfg.quick,
    }


def _record_rows(cfg: Config) -> tuple[list[tuple[FloatArray, FloatArray, float]], int]:
    """QP rows (u_ref, a, beta, scaled as the core solves them) of real shielded episodes
    (random actions): the row of every step, from ``STTCBFShield.row``."""
    env = STTCBFShield(gym.make(ROBOT_ID))
    actions = _random_actions(100_000, cfg.seed + 1)
    rows: list[tuple[FloatArray, FloatArray, float]] = []
    k = 0
    for ep in range(cfg.record_episodes):
        env.reset(seed=cfg.seed + ep)
        done = False
        while not done:
            a_pol = actions[k % len(actions)]
            a, beta, _ = env.row()
            scale = max(float(np.abs(a).max()), 1e-12)
            rows.append((env.unwrapped.action_to_input(a_pol), a / scale, beta / scale))
            _, _, terminated, truncated, _ = env.step(a_pol)
            k += 1
            done = bool(terminated or truncated)
    env.close()
    return rows, k


def section_shield_us_per_step(cfg: Config) -> dict[str, Any]:
    if not _registered(ROBOT_ID):
        return _skipped(f"{ROBOT_ID} is not registered")
    rows, n_steps = _record_rows(cfg)
    out: dict[str, Any] = {
        "env": ROBOT_ID,
        "recorded": {"episodes": cfg.record_episodes, "steps": n_steps, "qp_rows": len(rows)},
    }
    reference: list[FloatArray] | None = None
    for name in BACKENDS:
        entry: dict[str, Any] = {}
        try:
            probe = STTCBFShield(gym.make(ROBOT_ID), backend=name)
        except (ImportError, ValueError) as exc:
            out[name] = _skipped(f"backend unavailable: {exc}")
            continue
        solver = probe.solver
        # -- the QP alone, replayed on the recorded rows --------------------------------------
        for u_ref, a, beta in rows[: min(len(rows), 200)]:  # warm-up
            solver.solve(u_ref, a, beta)
        times: list[float] = []
        sols: list[FloatArray] = []
        statuses: dict[str, int] = {}
        pc = time.perf_counter
        for rep in range(cfg.qp_reps):
            for u_ref, a, beta in rows:
                t0 = pc()
                res = solver.solve(u_ref, a, beta)
                t1 = pc()
                times.append(t1 - t0)
                if rep == 0:
                    sols.append(res.u)
                    statuses[res.status] = statuses.get(res.status, 0) + 1
        qp = _stats_us(times)
        qp["statuses"] = statuses
        if reference is None:
            reference = sols
            qp["max_abs_diff_vs_fast"] = 0.0
        else:
            qp["max_abs_diff_vs_fast"] = float(
                max(np.abs(s - r).max() for s, r in zip(sols, reference))  # noqa: B905
            )
        entry["qp_solve_us"] = qp
        probe.close()
        # -- the full filter per step, on fresh episodes ------------------------------------
        shield = STTCBFShield(gym.make(ROBOT_ID), backend=name)
        actions = _random_actions(100_000, cfg.seed + 2)
        k = 0
        f_times: list[float] = []
        verified_steps = tightened = backup = unverified = relaxed = 0
        for ep in range(cfg.filter_episodes + 1):  # episode 0 is the warm-up
            shield.reset(seed=cfg.seed + 100 + ep)
            inner = shield.env
            done = False
            while not done:
                a_pol = actions[k % len(actions)]
                k += 1
                t0 = pc()
                d = shield.filter(a_pol)
                t1 = pc()
                _, _, terminated, truncated, _ = inner.step(d.executed_action)
                done = bool(terminated or truncated)
                if ep == 0:
                    continue
                f_times.append(t1 - t0)
                verified_steps += math.isfinite(d.verified_margin)
                tightened += d.rounds > 0
                backup += d.status == "backup"
                relaxed += d.status == "relaxed"
                unverified += not d.verified
        n = max(len(f_times), 1)
        filt = _stats_us(f_times)
        filt.update(
            {
                "fraction_verified": verified_steps / n,
                "fraction_tightened": tightened / n,
                "fraction_backup": backup / n,
                "fraction_relaxed": relaxed / n,
                "unverified_steps": unverified,
                "episodes": cfg.filter_episodes,
            }
        )
        entry["filter_us"] = filt
        shield.close()
        out[name] = entry
    return out


def section_env_step_rate(cfg: Config) -> dict[str, Any]:
    if not _registered(ROBOT_ID):
        return _skipped(f"{ROBOT_ID} is not registered")
    actions = _random_actions(cfg.rate_steps + cfg.warmup_steps, cfg.seed + 3)

    def pre_sampled(env: gym.Env) -> Callable[[Any, int], Any]:
        return lambda obs, k: actions[k]

    def zeros(env: gym.Env) -> Callable[[Any, int], Any]:
        pol = ZeroPolicy(env.action_space)  # type: ignore[arg-type]
        return lambda obs, k: pol(obs)

    def raw(**kw: Any) -> Callable[[], gym.Env]:
        return lambda: gym.make(ROBOT_ID, **kw)

    def shielded(**kw: Any) -> Callable[[], gym.Env]:
        return lambda: STTCBFShield(gym.make(ROBOT_ID, **kw))

    s = cfg.seed + 10
    return {
        "env": ROBOT_ID,
        "note": "gym.make; medians over runs; resets (and tube re-syntheses) counted in",
        "no_shield_random": _rate(raw(), pre_sampled, cfg, s),
        "no_shield_zero": _rate(raw(), zeros, cfg, s),
        "shield_random": _rate(shielded(), pre_sampled, cfg, s),
        "shield_zero_min_norm": _rate(shielded(), zeros, cfg, s),
        "x0_sampling_barrier": {
            "no_shield_random": _rate(raw(x0_sampling="barrier"), pre_sampled, cfg, s),
            "shield_random": _rate(shielded(x0_sampling="barrier"), pre_sampled, cfg, s),
        },
    }


def section_reset_ms(cfg: Config) -> dict[str, Any]:
    if not _registered(ROBOT_ID):
        return _skipped(f"{ROBOT_ID} is not registered")

    def measure(**kw: Any) -> dict[str, Any]:
        env = gym.make(ROBOT_ID, **kw)
        for i in range(20):  # warm-up
            env.reset(seed=10_000 + i)
        cached: list[float] = []
        resynth: list[float] = []
        pc = time.perf_counter
        for i in range(cfg.resets):
            t0 = pc()
            _, info = env.reset(seed=cfg.seed + i)
            t1 = pc()
            (resynth if info["tube_resynthesized"] else cached).append(t1 - t0)
        env.close()
        return {
            "all": _stats_ms(cached + resynth),
            "cached_tube": _stats_ms(cached),
            "resynthesized_tube": _stats_ms(resynth),
            "fraction_resynthesized": len(resynth) / max(cfg.resets, 1),
        }

    return {
        "env": ROBOT_ID,
        "x0_sampling_uniform_default": measure(),
        "x0_sampling_barrier": measure(x0_sampling="barrier"),
    }


def _time_synthesis(
    spec: Spec, reps: int, **kw: Any
) -> tuple[dict[str, float] | None, Tube | None, str | None]:
    try:
        tube = synthesize_tube(spec, **kw)  # warm-up (and feasibility)
    except InfeasibleSpecError as exc:
        return None, None, str(exc)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        tube = synthesize_tube(spec, **kw)
        times.append(time.perf_counter() - t0)
    return _stats_ms(times), tube, None


def ten_obstacle_spec() -> Spec:
    """X = [0, 10]^2, S = [0, 1]^2, T = [9, 10]^2, t_c = 12 s, ten static 1 x 1 boxes in a
    staggered field between them (feasibility is checked by synthesis + certificate)."""
    centres = [
        (2.5, 1.0), (2.5, 4.0), (2.5, 7.0),
        (5.0, 2.5), (5.0, 5.5), (5.0, 8.5),
        (7.5, 1.0), (7.5, 4.0), (7.5, 7.0),
        (1.0, 9.0),
    ]  # fmt: skip
    boxes = [Box((x - 0.5, y - 0.5), (x + 0.5, y + 0.5)) for x, y in centres]
    return Spec.ptras(Box((0, 0), (10, 10)), Box((0, 0), (1, 1)), Box((9, 9), (10, 10)), 12.0,
                      boxes)


def z3_comparable_spec() -> Spec:
    """The first tube of the authors' OmnidirectionalRobot.py (docs/theory.md §A.1): domain
    [0, 20]^2, reach [4, 5]^2 on [0, 1] s and [8, 9] x [14, 15] on [3, 4] s, avoid
    [5, 7] x [8, 10] and [15, 17] x [12, 14] at all times."""
    return Spec(
        Box((0, 0), (20, 20)),
        (
            ReachWindow(Box((4, 4), (5, 5)), 0.0, 1.0),
            ReachWindow(Box((8, 14), (9, 15)), 3.0, 4.0),
        ),
        (UnsafeBox(Box((5, 8), (7, 10))), UnsafeBox(Box((15, 12), (17, 14)))),
    )


def _cert(tube: Tube | None) -> dict[str, Any] | None:
    return None if tube is None else tube.certificate.as_dict()


def section_tube_synthesis_ms(cfg: Config) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if _registered(ROBOT_ID):
        env = gym.make(ROBOT_ID)
        base = env.unwrapped
        opts = {
            "min_width": base.tube_min_width,
            "max_rate": base.tube_max_rate,
            "clearance": base.tube_clearance,
            "a1": base.a1,
            "a2": base.a2,
        }
        env.close()
    else:
        opts = {}
    spec = default_spec()
    st, tube, err = _time_synthesis(spec, cfg.tube_reps, **opts)
    out["default_spec"] = {
        "options": opts,
        "ms": st,
        "error": err,
        "certified": None if tube is None else tube.certificate.certified,
        "n_spans": None if tube is None else tube.n_spans,
    }
    x0s = [(0.15, 0.15), (0.85, 0.15), (0.15, 0.85), (0.85, 0.85), (0.3, 0.7)]
    per_x0 = []
    all_times: list[float] = []
    for x0 in x0s[: 2 if cfg.quick else len(x0s)]:
        st, tube, err = _time_synthesis(spec, cfg.tube_reps, x0=x0, **opts)
        per_x0.append({"x0": x0, "ms": st, "error": err,
                       "certified": None if tube is None else tube.certificate.certified})
        if st is not None:
            all_times.append(st["median"])
    out["default_spec_with_x0"] = {
        "median_of_medians_ms": float(np.median(all_times)) if all_times else None,
        "per_x0": per_x0,
    }
    spec10 = ten_obstacle_spec()
    opts10 = {"max_rate": opts.get("max_rate"), "clearance": opts.get("clearance", 0.0)}
    st, tube, err = _time_synthesis(spec10, cfg.tube_reps, **opts10)
    out["ten_obstacles"] = {
        "spec": spec10.to_dict(),
        "options": opts10,
        "ms": st,
        "error": err,
        "certificate": _cert(tube),
        "feasible_and_certified": bool(tube is not None and tube.certificate.certified),
    }
    specz = z3_comparable_spec()
    optsz = {"min_width": 0.32}
    st, tube, err = _time_synthesis(specz, cfg.tube_reps, **optsz)
    out["z3_comparable"] = {
        "description": "docs/theory.md A.1: first tube of FocasLab/STL_STT OmnidirectionalRobot.py "
        "(two reach windows, two static obstacles, domain [0,20]^2); z3 degree-5 polynomials, "
        "sampled constraints, no rate bound; ours: certified B-spline tube, min_width 0.32 "
        "(the z3 script's minimum thickness), no rate bound",
        "spec": specz.to_dict(),
        "options": optsz,
        "ms": st,
        "error": err,
        "certificate": _cert(tube),
        "reference_z3_ms": Z3_REFERENCE_MS,
        "ratio_z3_over_ours": None if st is None else Z3_REFERENCE_MS / st["median"],
    }
    return out


def section_cartpole(cfg: Config) -> dict[str, Any]:
    if not _registered(CARTPOLE_ID):
        return _skipped(f"{CARTPOLE_ID} is not registered")
    n = cfg.cartpole_steps
    pre = np.random.default_rng(cfg.seed + 4).integers(0, 2, size=n + cfg.warmup_steps)

    def sample(env: gym.Env) -> Callable[[Any, int], Any]:
        space = env.action_space
        space.seed(cfg.seed)
        return lambda obs, k: space.sample()

    def pre_sampled(env: gym.Env) -> Callable[[Any, int], Any]:
        return lambda obs, k: int(pre[k])

    ccfg = replace(cfg, rate_steps=n)
    return {
        "env": CARTPOLE_ID,
        "sample_in_loop": _rate(lambda: gym.make(CARTPOLE_ID), sample, ccfg, cfg.seed),
        "pre_sampled": _rate(lambda: gym.make(CARTPOLE_ID), pre_sampled, ccfg, cfg.seed),
    }


#: docs/theory.md §A.2: gym-pybullet-drones (DIRECT, 240 Hz physics, 48 Hz DSLPID) on a machine like
#: ours, times real time, and its HoverAviary.reset() milliseconds
GPD_REFERENCE: dict[str, float] = {
    "one_drone_x_real_time": 21.6,
    "three_drones_x_real_time": 7.8,
    "hover_aviary_reset_ms": 31.0,
}
#: the issue's targets for MultiUAVPayload-v0 (default configuration, one core)
UAV_TARGETS: dict[str, dict[str, Any]] = {
    "shielded_real_time_factor": {"bound": 60.0, "op": ">="},
    "reset_median_ms": {"bound": 5.0, "op": "<="},
}


@dataclass(frozen=True)
class UAVSizes:
    """Sizes of the multi_uav loops (a control step is 12 physics steps: far slower than the
    robot's, so the section has its own sizes)."""

    rate_steps: int  # control steps per timed run
    rate_reps: int
    warmup_steps: int
    resets: int
    synth_reps: int  # direct tube syntheses timed (0: only the first make's)
    makes: int  # gym.make calls timed with the tube cached
    tracking_s: float  # simulated seconds of each measure_tracking run


UAV_FULL = UAVSizes(1_680, 3, 100, 200, 3, 5, 60.0)
UAV_QUICK = UAVSizes(60, 1, 10, 20, 0, 1, 3.0)


# pybullet prints to fd 1 on connect; keep the JSON on stdout clean
_quiet_fd1 = quiet_stdout


def _uav_target(value: float | None, name: str, **extra: Any) -> dict[str, Any]:
    t = UAV_TARGETS[name]
    met = None
    if value is not None:
        met = value <= t["bound"] if t["op"] == "<=" else value >= t["bound"]
    return {"target": f"{t['op']} {t['bound']}", "measured": value, "met": met, **extra}


def _uav_rate(
    make: Callable[[], gym.Env],
    act_factory: Callable[[gym.Env], Callable[[Any, int], Any]],
    sizes: UAVSizes,
    seed: int,
) -> dict[str, Any]:
    """steps/s and real-time factor (simulated s per wall s), median over runs, resets in."""
    with _quiet_fd1():
        env = make()
    base = env.unwrapped
    act = act_factory(env)
    _run_steps(env, sizes.warmup_steps, act, seed + 999)
    rates: list[float] = []
    cpu_rates: list[float] = []
    resets = 0
    for rep in range(sizes.rate_reps):
        c0 = time.process_time()
        dt, n_reset = _run_steps(env, sizes.rate_steps, act, seed + rep)
        cpu = time.process_time() - c0
        rates.append(sizes.rate_steps / dt)
        cpu_rates.append(sizes.rate_steps / cpu if cpu > 0 else math.inf)
        resets += n_reset
    stats = dict(getattr(env, "stats", {}))
    env.close()
    sps = float(statistics.median(rates))
    cp = float(base.control_period)
    cps = float(statistics.median(cpu_rates))
    out: dict[str, Any] = {
        "steps_per_s": sps,
        "real_time_factor": sps * cp,
        "physics_steps_per_s": sps * int(base.n_substeps),
        "steps_per_cpu_s": cps,
        "real_time_factor_cpu": cps * cp,
        "steps_per_s_runs": rates,
        "steps_per_run": sizes.rate_steps,
        "resets": resets,
    }
    if stats:
        out["shield_stats"] = stats
    return out


def _uav_breakdown(sizes: UAVSizes, actions: NDArray[np.float32], seed: int) -> dict[str, Any]:
    """Where a shielded step's time goes: ``shield.filter`` versus the env step (us/step)."""
    with _quiet_fd1():
        shield = STTCBFShield(gym.make(UAV_ID))
    inner = shield.env
    pc = time.perf_counter
    f_times: list[float] = []
    s_times: list[float] = []
    shield.reset(seed=seed)
    for k in range(sizes.warmup_steps + sizes.rate_steps):
        t0 = pc()
        d = shield.filter(actions[k % len(actions)])
        t1 = pc()
        _, _, terminated, truncated, _ = inner.step(d.executed_action)
        t2 = pc()
        if k >= sizes.warmup_steps:
            f_times.append(t1 - t0)
            s_times.append(t2 - t1)
        if terminated or truncated:
            shield.reset()
    shield.close()
    f, e = _stats_us(f_times), _stats_us(s_times)
    return {"shield_filter": f, "env_step": e,
            "filter_share_of_mean": f["mean"] / (f["mean"] + e["mean"])}


def section_multi_uav(cfg: Config) -> dict[str, Any]:
    """MultiUAVPayload-v0: step rate and real-time factor with and without the shield, reset
    and construction times, tube synthesis, and the acceleration tracking error."""
    if not _registered(UAV_ID):
        return _skipped(f"{UAV_ID} is not registered")
    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv, measure_tracking

    sizes = UAV_QUICK if cfg.quick else UAV_FULL
    pc = time.perf_counter
    out: dict[str, Any] = {"env": UAV_ID, "sizes": sizes.__dict__}

    # -- construction: the first make synthesizes the tube (unless this process has it) ------
    t0 = pc()
    with _quiet_fd1():
        env = gym.make(UAV_ID)
    first_make = pc() - t0
    base = env.unwrapped
    assert isinstance(base, MultiUAVPayloadEnv)
    dt = float(base.control_period)
    config = {
        "n_uavs": base.n_uavs,
        "control_period_s": dt,
        "physics_hz": 1.0 / base.physics_dt,
        "n_substeps": base.n_substeps,
        "t_c_s": base.task_spec.t_c,
        "episode_steps": base.max_steps,
        "disturbance_bound": base.disturbance_bound,
    }
    make_times: list[float] = []
    for _ in range(sizes.makes):
        t0 = pc()
        with _quiet_fd1():
            e2 = gym.make(UAV_ID)
        make_times.append(pc() - t0)
        e2.close()
    synth: dict[str, Any] = {
        "first_make_s": first_make,
        "first_make_synthesis_s": base.synthesis_time,
        "first_make_tube_was_cached": bool(base.tube_cached),
        "make_cached_tube_ms": _stats_ms(make_times),
        "certified": base.tube.certificate.certified,
        "n_spans": base.tube.n_spans,
    }
    if sizes.synth_reps:
        spec, x0 = base.task_spec, base.task_spec.initial_set.center
        opts: dict[str, Any] = {"max_rate": base.tube_max_rate, "max_accel": base.tube_max_accel,
                                "a1": base.a1, "a2": base.a2}
        if base.tube_min_width is not None:
            opts["min_width"] = base.tube_min_width
        times = []
        for _ in range(sizes.synth_reps):
            t0 = pc()
            synthesize_tube(spec, x0=x0, **opts)
            times.append(pc() - t0)
        synth["synthesize_tube_ms"] = _stats_ms(times)
    out["config"] = config
    out["tube_synthesis_and_make"] = synth

    # -- reset: the URDF is loaded once per env; reset only moves the bodies -----------------
    import pybullet as p

    cid = base._cid
    bodies0, body0 = p.getNumBodies(physicsClientId=cid), base.body
    for i in range(10):
        env.reset(seed=10_000 + i)
    r_times: list[float] = []
    for i in range(sizes.resets):
        t0 = pc()
        env.reset(seed=cfg.seed + i)
        r_times.append(pc() - t0)
    out["reset_ms"] = {
        **(_stats_ms(r_times) or {}),
        "urdf_loaded_once": bool(
            p.getNumBodies(physicsClientId=cid) == bodies0 and base.body == body0
        ),
        "bodies_in_world": bodies0,
    }
    env.close()

    # -- step rates ------------------------------------------------------------------------
    n_act = sizes.rate_steps + sizes.warmup_steps
    actions = _random_actions(n_act, cfg.seed + 20)

    def pre_sampled(env: gym.Env) -> Callable[[Any, int], Any]:
        return lambda obs, k: actions[k % n_act]

    def zeros(env: gym.Env) -> Callable[[Any, int], Any]:
        pol = ZeroPolicy(env.action_space)  # type: ignore[arg-type]
        return lambda obs, k: pol(obs)

    def raw() -> gym.Env:
        return gym.make(UAV_ID)

    def shielded() -> gym.Env:
        return STTCBFShield(gym.make(UAV_ID))

    s = cfg.seed + 30
    rates = {
        "no_shield_random": _uav_rate(raw, pre_sampled, sizes, s),
        "no_shield_zero": _uav_rate(raw, zeros, sizes, s),
        "shield_random": _uav_rate(shielded, pre_sampled, sizes, s),
        "shield_zero_min_norm": _uav_rate(shielded, zeros, sizes, s),
    }
    out["step_rate"] = {
        "note": "gym.make (+ STTCBFShield); pre-sampled uniform actions or ZeroPolicy; medians "
        "over runs; resets counted in; real_time_factor = steps/s x control_period (wall "
        "clock); *_cpu: the same per CPU second of this process (time.process_time), less "
        "sensitive to a loaded machine; one process, pybullet DIRECT (single-threaded)",
        **rates,
    }
    out["shielded_step_breakdown_us"] = _uav_breakdown(sizes, actions, cfg.seed + 40)

    # -- acceleration tracking error (measure_tracking: free space, middle of the room) ------
    tracking: dict[str, Any] = {"duration_s": sizes.tracking_s}
    for key, mc in (("uniform_commands", None), ("max_change_0.5_per_step", 0.5)):
        t0 = pc()
        with _quiet_fd1():
            r = measure_tracking(sizes.tracking_s, seed=cfg.seed, max_change=mc)
        tracking[key] = {
            "pointwise_rms": r["pointwise"]["rms"],
            "pointwise_max": r["pointwise"]["max"],
            "hold_rms": r["hold"]["rms"],
            "hold_max": r["hold"]["max"],
            "position_rms": r["position"]["rms"],
            "position_max": r["position"]["max"],
            "samples": r["samples"],
            "seconds": pc() - t0,
        }
    tracking["disturbance_bound"] = config["disturbance_bound"]
    tracking["bound_holds_for_max_change_0.5"] = (
        tracking["max_change_0.5_per_step"]["pointwise_max"] <= config["disturbance_bound"]
    )
    out["tracking_error_m_per_s2"] = tracking

    # -- targets and the reference ---------------------------------------------------------
    rtf = rates["shield_random"]["real_time_factor"]
    out["reference_gym_pybullet_drones"] = {
        **GPD_REFERENCE,
        "source": "docs/theory.md A.2 (DIRECT, 240 Hz physics, 48 Hz DSLPID, machine like ours)",
        "ours_shielded_over_one_drone": rtf / GPD_REFERENCE["one_drone_x_real_time"],
        "ours_shielded_over_three_drones": rtf / GPD_REFERENCE["three_drones_x_real_time"],
    }
    out["targets"] = {
        "shielded_real_time_factor": _uav_target(
            rtf, "shielded_real_time_factor",
            measured_as="shielded MultiUAVPayload-v0, random pre-sampled actions, "
            "sim s per wall s",
            shield_zero_min_norm=rates["shield_zero_min_norm"]["real_time_factor"],
            shield_zero_min_norm_met=rates["shield_zero_min_norm"]["real_time_factor"] >= 50.0,
            no_shield_random=rates["no_shield_random"]["real_time_factor"],
            cpu_time_based=rates["shield_random"]["real_time_factor_cpu"],
            cpu_time_based_met=rates["shield_random"]["real_time_factor_cpu"] >= 50.0,
        ),
        "reset_median_ms": _uav_target(out["reset_ms"]["median"], "reset_median_ms",
                                       measured_as="median ms of env.reset()"),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "cpu_count": os.cpu_count(),
    }
    return out


def section_omni_vector(cfg: Config) -> dict[str, Any]:
    """Native vector env and batched shield (issue 5): env-steps/s at several N, one core."""
    from sttcbf_gym.benchmarks import benchmark_vector

    sizes = (1, 64) if cfg.quick else (1, 64, 1024, 4096)
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    res = benchmark_vector(sizes, min_time=0.2 if cfg.quick else 1.0)
    # the machine may be shared: the 1-minute load before and after (CPU-time rates are in
    # the "cpu" entries)
    res["load_average_1_5_15min"] = {
        "start": load_start,
        "end": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }
    top = res.get("omni_vector", {}).get(sizes[-1], res.get("omni_vector", {}).get(str(sizes[-1])))
    if top is not None and not cfg.quick:
        res["targets"] = {
            "unshielded_steps_per_s_at_4096": _target(
                top["unshielded"]["wall"], "vector_unshielded_steps_per_s_at_4096",
                "env-steps/s (wall), N = 4096, one process",
            ),
            "shielded_steps_per_s_at_4096": _target(
                top["shielded"]["wall"], "vector_shielded_steps_per_s_at_4096",
                "env-steps/s (wall) with BatchedSTTCBFShield, N = 4096",
            ),
            "shield_us_per_env_at_4096": _target(
                top["shield_us_per_env"], "batched_shield_us_per_env_at_4096",
                "us of the batched shield per sub-env and step, N = 4096",
            ),
        }
    return res


def section_sweep(cfg: Config) -> dict[str, Any]:
    """Ray sweeps (issue 6): one shielded evaluation sweep (random policy, random specs) run
    serially in this process (the reference), then on a local Ray with 1 and 2 workers."""
    import tempfile

    try:
        import ray  # noqa: F401
    except ImportError:
        return _skipped("ray is not installed (pip install -e '.[ray]')")
    from sttcbf_gym.sweep import SweepConfig, run_sweep

    episodes, chunk = (8, 4) if cfg.quick else (400, 20)
    sweep = SweepConfig(
        env_kwargs=[{"random_layout": True}],
        policies=["random"],
        seeds=[cfg.seed + 20_000],
        episodes=episodes,
        chunk_episodes=chunk,
    )
    out: dict[str, Any] = {"episodes": episodes, "chunk_episodes": chunk}
    tables = {}
    with tempfile.TemporaryDirectory() as d:
        for name, kw in (
            ("serial", {"executor": "serial"}),
            ("ray_1_worker", {"workers": 1}),
            ("ray_2_workers", {"workers": 2}),
        ):
            with quiet_stdout():
                r = run_sweep(sweep, Path(d) / name, log=None, **kw)
            s = r.summary
            out[name] = {
                "eval_wall_s": s["eval_wall_time"],
                "total_wall_s": s["wall_time"],
                "episodes_per_s": episodes / s["eval_wall_time"],
                "workers": s["workers"],
                "complete": r.complete,
            }
            tables[name] = [[e.to_dict() for e in res.episodes] for res in r.results]
    ser, one, two = out["serial"], out["ray_1_worker"], out["ray_2_workers"]
    out["ray_overhead_ms_per_episode"] = 1e3 * (one["eval_wall_s"] - ser["eval_wall_s"]) / episodes
    out["scaling_1_to_2_workers"] = one["eval_wall_s"] / two["eval_wall_s"]
    out["same_table_serial_1_2"] = tables["serial"] == tables["ray_1_worker"] == tables[
        "ray_2_workers"
    ]
    return out


#: synthesis section: specs per dimension of the fixed random family (full, quick runs)
SYNTHESIS_SPECS: dict[int, tuple[int, int]] = {2: (100, 4), 3: (100, 3)}
#: issue 13's targets for 3-D synthesis on the family (seconds)
SYNTHESIS_TARGETS: dict[str, float] = {"p90": 1.0, "max": 5.0}


def _spread_s(samples: Sequence[float]) -> dict[str, Any] | None:
    if not samples:
        return None
    arr = np.asarray(samples, dtype=np.float64)
    return {"median": float(np.median(arr)), "p90": float(np.percentile(arr, 90)),
            "max": float(arr.max()), "mean": float(arr.mean()), "n": int(arr.size)}


def section_synthesis(cfg: Config) -> dict[str, Any]:
    """Tube synthesis time on the fixed seeded family of ``sttcbf_gym.random_specs`` (issue 13):
    2-D and 3-D, 3-8 mostly moving obstacles, 1-4 waypoint windows, X from 3 m to 30 m.
    Every spec is timed once (wall and CPU seconds of ``synthesize_tube``, failures
    included: an infeasible spec costs every retry); every returned tube's certificate is
    checked. The compiled corridor kernels are warmed up first."""
    from sttcbf_gym.random_specs import random_specs

    warm = random_specs(2, 1, seed=cfg.seed)[0]
    try:
        synthesize_tube(warm.spec, **warm.synthesis_kwargs())
    except InfeasibleSpecError:
        pass
    out: dict[str, Any] = {
        "family": "sttcbf_gym.random_specs.random_specs(dim, n, seed)",
        "load_average_1min_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "seed": cfg.seed,
        "targets_3d_s": SYNTHESIS_TARGETS,
    }
    for dim, (n_full, n_quick) in SYNTHESIS_SPECS.items():
        cases = random_specs(dim, n_quick if cfg.quick else n_full, seed=cfg.seed)
        wall: list[float] = []
        cpu: list[float] = []
        solved_wall: list[float] = []
        solved, infeasible, uncertified, narrow_start = [], [], [], []
        retried = jumped = 0
        for case in cases:
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                tube = synthesize_tube(case.spec, **case.synthesis_kwargs())
            except InfeasibleSpecError:
                tube = None
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            if tube is None:
                infeasible.append(case.index)
                continue
            solved.append(case.index)
            solved_wall.append(wall[-1])
            retried += int(tube.info.get("attempt", 0) > 0)
            jumped += int(bool(tube.info.get("jumps", False)))
            cert = tube.certificate
            if not cert.certified:
                # with x0 near the edge of S the tube may start narrower than min_width
                # (documented); every other margin must still be >= 0
                c = cert.as_dict()
                others = [c["inside_X"], *c["unsafe"], *c["windows"]]
                others += [v for v in (c["rate"], c["accel"]) if v is not None]
                if "x0" in case.options and min(others) >= 0.0 and c["min_width"] > 0.0:
                    narrow_start.append(case.index)
                else:
                    uncertified.append(case.index)
        out[f"{dim}d"] = {
            "specs": len(cases),
            "solved": len(solved),
            "infeasible": infeasible,
            "uncertified": uncertified,
            "x0_narrow_start": narrow_start,
            "solved_after_retry": retried,
            "solved_with_jumps": jumped,
            "wall_s": _spread_s(wall),
            "cpu_s": _spread_s(cpu),
            "solved_wall_s": _spread_s(solved_wall),
        }
    out["load_average_1min_at_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    w3 = out["3d"]["wall_s"]
    out["targets_3d_met"] = None if w3 is None else {
        k: bool(w3[k] <= bound) for k, bound in SYNTHESIS_TARGETS.items()
    }
    return out


# --------------------------------------------------------------------------------------------
# render: rgb_array frame times
# --------------------------------------------------------------------------------------------
#: issue 10: a robot rgb_array frame in at most this many milliseconds (median)
ROBOT_FRAME_MS_TARGET = 15.0


def _frame_ms(env: gym.Env, frames: int, seed: int) -> dict[str, Any] | None:
    """Median/mean wall ms (and median CPU ms) of ``env.render()`` after each of ``frames``
    random steps (resets when an episode ends are not timed); the first frame (figure set-up)
    is timed separately."""
    env.reset(seed=seed)
    t0 = time.perf_counter()
    env.render()
    first = time.perf_counter() - t0
    acts = _random_actions(frames, seed)
    samples, cpu = [], []
    for a in acts:
        _, _, term, trunc, _ = env.step(0.5 * a)
        t0, c0 = time.perf_counter(), time.process_time()
        env.render()
        samples.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if term or trunc:
            env.reset()
    out = _stats_ms(samples)
    assert out is not None
    # this process's CPU time per frame: what the frame costs on a machine shared with others
    out["cpu_median_ms"] = 1e3 * float(np.median(cpu))
    out["first_frame_ms"] = 1e3 * first
    out["shape"] = list(np.shape(env.render()))
    return out


def section_render(cfg: Config) -> dict[str, Any]:
    """``render_mode="rgb_array"`` frame times: OmniRobotPTRAS-v0 (matplotlib, cached
    background + blitting), ~50 frames, against the 15 ms target; MultiUAVPayload-v0
    (pybullet TinyRenderer), fewer frames."""
    out: dict[str, Any] = {}
    if not _registered(ROBOT_ID):
        return _skipped(f"{ROBOT_ID} is not registered")
    env = gym.make(ROBOT_ID, render_mode="rgb_array")
    robot = _frame_ms(env, 20 if cfg.quick else 50, cfg.seed)
    env.close()
    assert robot is not None
    med = robot["median"]
    robot["target"] = {"bound_ms": ROBOT_FRAME_MS_TARGET, "met": med <= ROBOT_FRAME_MS_TARGET}
    out["robot_rgb_array_ms"] = robot
    if _registered(UAV_ID):
        with quiet_stdout():
            uav = gym.make(UAV_ID, render_mode="rgb_array")
        out["uav_rgb_array_ms"] = _frame_ms(uav, 5 if cfg.quick else 20, cfg.seed)
        uav.close()
    return out


# --------------------------------------------------------------------------------------------
# first shielded step in a fresh process (numba cache warm)
# --------------------------------------------------------------------------------------------
_FIRST_STEP_CHILD = """
import sys, time
t_launch, kind = float(sys.argv[1]), sys.argv[2]
t_start = time.time()
import json
import gymnasium as gym
import numpy as np
import sttcbf_gym
from sttcbf_gym import compile_notice
if kind == "batched":
    from sttcbf_gym.shields.batched import BatchedSTTCBFShield
t_import = time.time()
if kind == "batched":
    env = BatchedSTTCBFShield(
        gym.make_vec("OmniRobotPTRAS-v0", num_envs=4, vectorization_mode="vector_entry_point")
    )
    action = np.zeros((4, 3), dtype=np.float32)
else:
    env = sttcbf_gym.STTCBFShield(gym.make("OmniRobotPTRAS-v0"))
    action = np.zeros(3, dtype=np.float32)
t_make = time.time()
env.reset(seed=0)
t_reset = time.time()
env.step(action)
t_step = time.time()
print(json.dumps({
    "seconds_to_first_step": t_step - t_launch,
    "interpreter_start_s": t_start - t_launch, "import_s": t_import - t_start,
    "make_s": t_make - t_import, "reset_s": t_reset - t_make, "step_s": t_step - t_reset,
    "numba_compiled": compile_notice.announced(),
}))
"""


def _first_step_run(kind: str) -> dict[str, Any]:
    import subprocess

    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    proc = subprocess.run(
        [sys.executable, "-c", _FIRST_STEP_CHILD, repr(time.time()), kind],
        capture_output=True, text=True, env=env, timeout=900, check=False,
    )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"first-step child ({kind}) failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _ppo_rate(shield: bool, steps: int, seed: int) -> dict[str, Any]:
    """Env steps/s of SB3 PPO (2 envs, DummyVecEnv, the training defaults) over ``steps``
    env steps after one warm-up rollout."""
    from stable_baselines3 import PPO

    from sttcbf_gym.training import TrainConfig, make_training_env

    tc = TrainConfig(shield=shield, n_envs=2, n_steps=512, batch_size=256, timesteps=steps,
                     vec_env="dummy", progress_bar=False, tensorboard=False, seed=seed)  # fmt: skip
    venv = make_training_env(tc)
    model = PPO("MlpPolicy", venv, n_steps=tc.n_steps, batch_size=tc.batch_size,
                n_epochs=tc.n_epochs, seed=seed, device="cpu", verbose=0)  # fmt: skip
    model.learn(2 * tc.n_steps)  # warm-up: one rollout and update
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(steps, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    venv.close()
    return {"env_steps": steps, "steps_per_s": steps / wall, "steps_per_cpu_s": steps / cpu}


def section_ppo(cfg: Config) -> dict[str, Any]:
    """SB3 PPO training throughput on OmniRobotPTRAS-v0, shielded and unshielded (2 envs)."""
    if not _registered(ROBOT_ID):
        return _skipped(f"{ROBOT_ID} is not registered")
    import torch

    torch.set_num_threads(1)
    steps = 2048 if cfg.quick else 16384
    plain = _ppo_rate(False, steps, cfg.seed)
    shielded = _ppo_rate(True, steps, cfg.seed)
    return {"env": ROBOT_ID, "n_envs": 2, "unshielded": plain, "shielded": shielded,
            "shielded_over_unshielded": shielded["steps_per_s"] / plain["steps_per_s"]}


def section_point_mass_vector(cfg: Config) -> dict[str, Any]:
    """Point mass, relative degree 2, native vector env with the batched shield (N rows)."""
    out: dict[str, Any] = {}
    for N in (64,) if cfg.quick else (64, 1024, 4096):
        for threads in (1, 2) if N >= 1024 else (1,):
            key = str(N) if threads == 1 else f"{N}_threads_2"
            out[key] = _point_mass_run(cfg, N, threads)
    return out


def _point_mass_run(cfg: Config, N: int, threads: int) -> dict[str, Any]:
    """One timed run of :func:`section_point_mass_vector`: 5 untimed steps, then 40 (10 with
    ``--quick``) of random actions."""
    from sttcbf_gym.envs.layouts import default_spec
    from sttcbf_gym.envs.point_mass_vector import PointMassVectorEnv
    from sttcbf_gym.shields.batched import BatchedSTTCBFShield

    venv = PointMassVectorEnv(default_spec(), N, relative_degree=2, u_max=4.0)
    shield = BatchedSTTCBFShield(venv, threads=threads)
    shield.reset(seed=cfg.seed)
    acts = np.random.default_rng(cfg.seed).uniform(-1, 1, (64, N, 2))
    for k in range(5):
        shield.step(acts[k])
    n_steps = 10 if cfg.quick else 40
    f0 = shield.timing["filter_s"]
    t0 = time.perf_counter()
    for k in range(n_steps):
        shield.step(acts[k % 64])
    wall = time.perf_counter() - t0
    out = {
        "shielded_steps_per_s": n_steps * N / wall,
        "shield_us_per_env": (shield.timing["filter_s"] - f0) / (n_steps * N) * 1e6,
        "unverified": shield.stats["unverified"], "steps": shield.stats["steps"],
    }
    shield.close()
    return out


def section_first_shielded_step(cfg: Config) -> dict[str, Any]:
    """First shielded step in a fresh process, numba cache warm (issue 10: <= 3 s)."""
    reps = 1 if cfg.quick else 3
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    # the machine may be shared: imports dominate and slow down with the load
    out: dict[str, Any] = {"runs_per_kind": reps, "load_average_1_5_15min_start": load}
    # one untimed launch fills the numba cache if it is cold (the single shield has no kernels)
    warm = _first_step_run("batched")
    for kind in ("batched", "single"):
        runs = [_first_step_run(kind) for _ in range(reps)]
        med = statistics.median(r["seconds_to_first_step"] for r in runs)
        out[kind] = {
            "median_seconds_to_first_step": med,
            "runs": runs,
            "cache_warm_in_timed_runs": not any(r["numba_compiled"] for r in runs),
        }
    out["warm_up_run_compiled"] = warm["numba_compiled"]
    out["targets"] = {
        "first_shielded_step_s_warm_cache": _target(
            out["batched"]["median_seconds_to_first_step"], "first_shielded_step_s_warm_cache",
            "median s from process launch to the first BatchedSTTCBFShield step (N = 4), "
            "numba cache warm",
            single_shield_median_s=out["single"]["median_seconds_to_first_step"],
        )
    }
    return out


SECTIONS: dict[str, Callable[[Config], dict[str, Any]]] = {
    "machine": section_machine,
    "shield_us_per_step": section_shield_us_per_step,
    "env_step_rate": section_env_step_rate,
    "reset_ms": section_reset_ms,
    "tube_synthesis_ms": section_tube_synthesis_ms,
    "cartpole": section_cartpole,
    "multi_uav": section_multi_uav,
    "omni_vector": section_omni_vector,
    "sweep": section_sweep,
    "synthesis": section_synthesis,
    "render": section_render,
    "first_shielded_step": section_first_shielded_step,
    "ppo": section_ppo,
    "point_mass_vector": section_point_mass_vector,
}


# --------------------------------------------------------------------------------------------
# targets
# --------------------------------------------------------------------------------------------
def _get(d: dict[str, Any], *path: str) -> Any:
    for p in path:
        if not isinstance(d, dict) or p not in d or d[p] is None:
            return None
        d = d[p]
    return d


def _target(value: float | None, name: str, measured: str, **extra: Any) -> dict[str, Any]:
    t = TARGETS[name]
    met = None
    if value is not None:
        met = value <= t["bound"] if t["op"] == "<=" else value >= t["bound"]
    return {"target": f"{t['op']} {t['bound']}", "measured": value, "met": met,
            "measured_as": measured, **extra}


def targets(res: dict[str, Any]) -> dict[str, Any]:
    sh, rate, cp = res.get("shield_us_per_step", {}), res.get("env_step_rate", {}), res.get(
        "cartpole", {}
    )
    shield_rate = _get(rate, "shield_random", "steps_per_s")
    cp_pre = _get(cp, "pre_sampled", "steps_per_s")
    cp_smp = _get(cp, "sample_in_loop", "steps_per_s")
    tubes = res.get("tube_synthesis_ms", {})
    resets = _get(res, "reset_ms", "x0_sampling_uniform_default")
    return {
        "fast_qp_us_per_step": _target(
            _get(sh, "fast", "qp_solve_us", "median"), "fast_qp_us_per_step",
            "median us of shield.solver.solve on recorded rows (backend fast)",
            full_filter_median_us=_get(sh, "fast", "filter_us", "median"),
            full_filter_met=None if _get(sh, "fast", "filter_us", "median") is None
            else _get(sh, "fast", "filter_us", "median") <= 10.0,
        ),
        "proxsuite_qp_us_per_step": _target(
            _get(sh, "proxsuite", "qp_solve_us", "median"), "proxsuite_qp_us_per_step",
            "median us of shield.solver.solve on recorded rows (backend proxsuite)",
            full_filter_median_us=_get(sh, "proxsuite", "filter_us", "median"),
            full_filter_met=None if _get(sh, "proxsuite", "filter_us", "median") is None
            else _get(sh, "proxsuite", "filter_us", "median") <= 40.0,
        ),
        "default_tube_ms": _target(
            _get(tubes, "default_spec", "ms", "median"), "default_tube_ms",
            "median ms, default spec, env options, no x0",
            with_x0_median_ms=_get(tubes, "default_spec_with_x0", "median_of_medians_ms"),
        ),
        "ten_obstacle_tube_ms": _target(
            _get(tubes, "ten_obstacles", "ms", "median"), "ten_obstacle_tube_ms",
            "median ms, 10-obstacle spec",
        ),
        "reset_median_ms": _target(
            _get(resets, "all", "median"), "reset_median_ms",
            "median ms over all resets, default x0 sampling (cached and re-synthesized tubes)",
            cached_tube_median_ms=_get(resets, "cached_tube", "median"),
            resynthesized_tube_median_ms=_get(resets, "resynthesized_tube", "median"),
            x0_sampling_barrier_median_ms=_get(res, "reset_ms", "x0_sampling_barrier", "all",
                                               "median"),
        ),
        "shielded_over_cartpole_step_rate": _target(
            None if shield_rate is None or not cp_pre else shield_rate / cp_pre,
            "shielded_over_cartpole_step_rate",
            "shielded OmniRobotPTRAS-v0 (random pre-sampled actions) / CartPole-v1 "
            "(pre-sampled actions), steps/s",
            vs_cartpole_sample_in_loop=None if shield_rate is None or not cp_smp
            else shield_rate / cp_smp,
            shielded_min_norm_over_cartpole=None
            if _get(rate, "shield_zero_min_norm", "steps_per_s") is None or not cp_pre
            else _get(rate, "shield_zero_min_norm", "steps_per_s") / cp_pre,
            shielded_steps_per_s=shield_rate,
            cartpole_pre_sampled_steps_per_s=cp_pre,
            cartpole_sample_in_loop_steps_per_s=cp_smp,
        ),
    }


def core_targets(res: dict[str, Any]) -> dict[str, Any]:
    """The targets of the shared shield core, from the sections of the same run."""
    rate, cp = res.get("env_step_rate", {}), res.get("cartpole", {})
    shielded = _get(rate, "shield_random", "steps_per_s")
    plain = _get(rate, "no_shield_random", "steps_per_s")
    cp_pre = _get(cp, "pre_sampled", "steps_per_s")
    vec = _get(res, "omni_vector", "omni_vector") or {}
    top = vec.get(4096, vec.get("4096")) or {}
    pm = _get(res, "point_mass_vector", "4096")
    ratio = (lambda a, b: None if a is None or not b else a / b)  # noqa: E731
    return {
        "single_shielded_over_unshielded": _target(
            ratio(shielded, plain), "single_shielded_over_unshielded",
            "gym.make + STTCBFShield / gym.make, random pre-sampled actions, steps/s"),
        "single_shielded_over_cartpole": _target(
            ratio(shielded, cp_pre), "single_shielded_over_cartpole",
            "gym.make + STTCBFShield / CartPole-v1 (pre-sampled actions), steps/s"),
        "single_filter_median_us": _target(
            _get(res, "shield_us_per_step", "fast", "filter_us", "median"),
            "single_filter_median_us", "median us of STTCBFShield.filter, random actions"),
        # judged on one thread; the two-thread figure of the same run is shown beside it
        "batched_robot_shielded_steps_per_s_at_4096": _target(
            _get(top, "shielded", "wall"), "batched_robot_shielded_steps_per_s_at_4096",
            "env-steps/s (wall) with BatchedSTTCBFShield, N = 4096, threads=1",
            with_threads_2=_get(top, "shielded_threads_2", "wall")),
        "batched_robot_shield_us_per_env_at_4096": _target(
            _get(top, "shield_us_per_env"), "batched_robot_shield_us_per_env_at_4096",
            "us of the batched shield per sub-env and step, N = 4096, threads=1",
            with_threads_2=_get(top, "shield_us_per_env_threads_2")),
        "batched_point_mass_rd2_shielded_steps_per_s_at_4096": _target(
            None if pm is None else pm["shielded_steps_per_s"],
            "batched_point_mass_rd2_shielded_steps_per_s_at_4096",
            "PointMassVectorEnv (degree 2) + BatchedSTTCBFShield, env-steps/s, N = 4096, "
            "threads=1",
            with_threads_2=_get(res, "point_mass_vector", "4096_threads_2",
                                "shielded_steps_per_s")),
        "uav_shielded_real_time_factor": _target(
            _get(res, "multi_uav", "step_rate", "shield_random", "real_time_factor"),
            "uav_shielded_real_time_factor", "MultiUAVPayload-v0 + STTCBFShield, sim s / wall s"),
        "ppo_shielded_over_unshielded": _target(
            _get(res, "ppo", "shielded_over_unshielded"), "ppo_shielded_over_unshielded",
            "SB3 PPO env steps/s, 2 envs, shielded / unshielded"),
    }


def run(cfg: Config, sections: Sequence[str] | None = None) -> dict[str, Any]:
    t0 = time.perf_counter()
    res: dict[str, Any] = {}
    for name, fn in SECTIONS.items():
        if sections is not None and name not in sections and name != "machine":
            continue
        s0 = time.perf_counter()
        res[name] = fn(cfg)
        if isinstance(res[name], dict):
            res[name]["section_seconds"] = time.perf_counter() - s0
    res["targets"] = targets(res)
    res["core_targets"] = core_targets(res)
    res["total_seconds"] = time.perf_counter() - t0
    return jsonio.to_jsonable(res)


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(prog="benchmark.py", description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fast smoke run (seconds)")
    parser.add_argument(
        "--out",
        default=None,
        help="also write the JSON to this file (replaced only when the run succeeded)",
    )
    parser.add_argument("--sections", nargs="*", default=None, choices=sorted(SECTIONS),
                        help="run only these sections (default: all)")
    args = parser.parse_args(argv)
    if args.out is not None and Path(args.out).is_dir():
        raise UsageError(f"--out {args.out!r} is a folder; give the path of a JSON file")
    res = run(QUICK if args.quick else FULL, args.sections)
    text = jsonio.dumps(res, indent=1)
    if args.out:
        jsonio.write_text_atomic(args.out, text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
