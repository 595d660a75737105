"""Evaluate policies on PT-RAS environments: spec satisfaction, safety, effort, shield activity.

:func:`evaluate_policy` runs one policy (an SB3 model or ``.zip``, a built-in controller of
:mod:`sttcbf_gym.controllers`, or any callable ``obs -> action``) for N episodes over the seeds
``seed, seed + 1, ...``, with or without :class:`~sttcbf_gym.shields.STTCBFShield`, and returns
an :class:`EvaluationResult`: per-episode :class:`EpisodeRecord` rows and aggregate
:class:`EvalMetrics` with Wilson score intervals on every rate.

Definitions (per episode):

* **satisfied** (spec satisfaction): the episode ended with ``info["is_success"]`` (every
  reach window met), no step had ``info["cost"] > 0`` (no violation of X, U or a collision),
  no violation was found between control instants (below) and the policy did not raise.
* **violated**: some step had ``info["cost"] > 0`` or an inter-sample violation was found;
  ``violation`` is the first reason (``info["spec"]["violation"]``: "unsafe", "outside_X",
  "collision", ...; ``"intersample_<reason>"`` for one found only between control instants).
* **inter-sample check** (``intersample = n_sub > 0``, environments with ``trajectory()``
  such as ``OmniRobotPTRAS-v0``): the continuous trajectory of every control period is sampled
  at ``n_sub`` sub-steps and checked against X and the unsafe boxes of ``task_spec``; b is
  evaluated there too, so ``min_b`` covers the whole trajectory and not only the instants.
* **input norm**: ||u||_2 of the *executed* input in physical units,
  u = ``env.unwrapped.action_to_input(a_exec)`` (with the shield a_exec =
  ``info["shield"]["executed_action"]``; without it the action sent to the env, clipped to the
  action space). The input is held over each control period, so the integral is
  sum_k ||u_k|| dt. ``policy_input_sup`` is the same for the policy's own (unfiltered,
  unclipped) action.
* shield counters: interventions (``info["shield"]["intervened"]``), the correction norm
  ||a_exec - a_policy|| (normalized action units), QP infeasibility (``status == "relaxed"``:
  the CBF row could not be met inside the input box and the slack QP was used), backup steps
  (``status == "backup"``) and unverified steps (``verified`` False).

Aggregates (:func:`compute_metrics`): rates over episodes (satisfaction, violation, reach) and
over steps (interventions; steps within an episode are correlated, so read that interval as
indicative only), reach times over the episodes that reached, sup of the input norm over all
steps, the mean of the per-episode integrals, and the minimum of b.
"""

from __future__ import annotations

import csv
import json
import math
import os
import pickle
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from statistics import NormalDist
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from sttcbf_gym import jsonio
from sttcbf_gym.validation import did_you_mean

__all__ = [
    "BUILTIN_POLICIES",
    "EpisodeRecord",
    "EpisodeRecorder",
    "EvalMetrics",
    "EvaluationPlan",
    "EvaluationResult",
    "PolicyNotFoundError",
    "SB3Policy",
    "SpaceMismatchError",
    "Trajectory",
    "check_policy_spaces",
    "compute_metrics",
    "display_name",
    "error_summary",
    "evaluate_policy",
    "find_sb3_model",
    "find_vecnormalize",
    "format_table",
    "load_sb3_policy",
    "plan_evaluation",
    "plot_satisfaction",
    "plot_trajectories",
    "run_evaluation",
    "wilson_interval",
    "write_csv",
    "write_json",
]

FloatArray = NDArray[np.float64]

#: names accepted by :func:`sttcbf_gym.controllers.make_policy`
BUILTIN_POLICIES: tuple[str, ...] = (
    "zero",
    "random",
    "adversarial",
    "adversarial-mixed",
    "stt-baseline",
)
#: display names of the built-in policies
_DISPLAY = {"zero": "min-norm STT-CBF (zero)", "stt-baseline": "STT baseline"}


def display_name(policy: str) -> str:
    """The name a table shows for ``policy`` (built-ins have a descriptive one)."""
    return _DISPLAY.get(policy, policy)


# ------------------------------------------------------------------------------------------
# statistics
# ------------------------------------------------------------------------------------------
def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n.

    ``(nan, nan)`` for n = 0. With z the two-sided normal quantile,
    centre = (p + z^2 / 2n) / (1 + z^2 / n) and
    half-width = z / (1 + z^2 / n) sqrt(p (1 - p) / n + z^2 / 4n^2).
    For k = n the lower bound is n / (n + z^2) (500 / 500 at 95%: 0.99238).
    """
    if not (isinstance(k, int | np.integer) and isinstance(n, int | np.integer)):
        raise TypeError(f"k and n must be integers, got {k!r}, {n!r}")
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k = {k}, n = {n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if n == 0:
        return math.nan, math.nan
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    p = k / n
    z2n = z * z / n
    centre = (p + 0.5 * z2n) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n))
    lo, hi = centre - half, centre + half
    # exact end points at k = 0 and k = n (the formula gives them up to rounding)
    if k == 0:
        lo = 0.0
    if k == n:
        hi = 1.0
    return max(0.0, lo), min(1.0, hi)


# ------------------------------------------------------------------------------------------
# records
# ------------------------------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """Outcome of one evaluation episode (see the module docstring for the definitions)."""

    seed: int | None
    steps: int = 0
    duration: float = 0.0
    episode_return: float = 0.0
    task_return: float = 0.0
    success: bool = False
    satisfied: bool = False
    violated: bool = False
    violation: str | None = None
    violation_steps: int = 0
    intersample_violations: int = 0
    reached: bool = False
    reach_time: float | None = None
    min_b: float = math.inf
    min_clearance: float = math.inf
    input_sup: float = 0.0
    input_integral: float = 0.0
    policy_input_sup: float = 0.0
    interventions: int = 0
    correction_sum: float = 0.0
    correction_max: float = 0.0
    qp_relaxed: int = 0
    backup_steps: int = 0
    unverified_steps: int = 0
    terminated: bool = False
    truncated: bool = False
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {k: jsonio.to_jsonable(v) for k, v in asdict(self).items()}


@dataclass
class Trajectory:
    """Positions (the tube-constrained output y) of one episode, for plots."""

    seed: int | None
    times: FloatArray
    positions: FloatArray
    satisfied: bool
    violated: bool
    tube: Any = None
    spec: Any = None


class EpisodeRecorder:
    """Accumulate an :class:`EpisodeRecord` from the info dicts of one episode.

    Call :meth:`start` with the reset info, :meth:`step` after every env step and
    :meth:`finish` at the end. Usable on hand-made info dicts (tests).
    """

    def __init__(self, seed: int | None, control_period: float) -> None:
        self.rec = EpisodeRecord(seed=seed)
        self.dt = float(control_period)

    def start(self, info: Mapping[str, Any]) -> None:
        spec = info.get("spec") or {}
        if spec.get("b") is not None:
            self.rec.min_b = min(self.rec.min_b, float(spec["b"]))
        if spec.get("min_clearance") is not None:
            self.rec.min_clearance = float(spec["min_clearance"])

    def step(
        self,
        reward: float,
        terminated: bool,
        truncated: bool,
        info: Mapping[str, Any],
        u_executed: FloatArray,
        u_policy: FloatArray | None = None,
        dense_b: FloatArray | None = None,
        intersample_violation: str | None = None,
        correction_penalty: float = 0.0,
    ) -> None:
        r = self.rec
        r.steps += 1
        r.duration = float(info.get("t", r.steps * self.dt))
        r.episode_return += float(reward)
        task_reward = float(reward)
        cost = float(info.get("cost", 0.0))
        spec = info.get("spec") or {}
        if cost > 0.0:
            r.violation_steps += 1
            if not r.violated:
                r.violated = True
                r.violation = str(spec.get("violation") or "cost")
        if intersample_violation is not None:
            r.intersample_violations += 1
            if not r.violated:
                r.violated = True
                r.violation = f"intersample_{intersample_violation}"
        if spec.get("b") is not None:
            r.min_b = min(r.min_b, float(spec["b"]))
        if dense_b is not None and np.size(dense_b):
            r.min_b = min(r.min_b, float(np.min(dense_b)))
        if spec.get("min_clearance") is not None:
            r.min_clearance = min(r.min_clearance, float(spec["min_clearance"]))
        norm = float(np.linalg.norm(np.asarray(u_executed, dtype=np.float64)))
        r.input_sup = max(r.input_sup, norm)
        r.input_integral += norm * self.dt
        if u_policy is not None:
            pn = float(np.linalg.norm(np.asarray(u_policy, dtype=np.float64)))
            r.policy_input_sup = max(r.policy_input_sup, pn)
        sh = info.get("shield")
        if sh is not None:
            r.interventions += bool(sh.get("intervened", False))
            corr = float(sh.get("correction_norm", 0.0))
            task_reward += correction_penalty * corr * corr
            r.correction_sum += corr
            r.correction_max = max(r.correction_max, corr)
            status = sh.get("status")
            r.qp_relaxed += status == "relaxed"
            r.backup_steps += status == "backup"
            r.unverified_steps += not bool(sh.get("verified", True))
        r.task_return += task_reward
        r.terminated, r.truncated = bool(terminated), bool(truncated)
        r.success = bool(info.get("is_success", False))
        r.reached = bool(spec.get("reached", r.success))
        rt = spec.get("reach_time")
        r.reach_time = None if rt is None else float(rt)

    def fail(self, error: str) -> None:
        """The policy raised: the episode ends unsatisfied."""
        self.rec.error = error

    def finish(self) -> EpisodeRecord:
        r = self.rec
        r.satisfied = bool(r.success and not r.violated and r.error is None)
        if not r.reached:
            r.reach_time = None
        return r


@dataclass
class EvalMetrics:
    """Aggregate metrics of :func:`compute_metrics` (rates with Wilson intervals)."""

    n_episodes: int
    n_steps: int
    confidence: float
    satisfied: int
    satisfaction_rate: float
    satisfaction_ci: tuple[float, float]
    violated: int
    violation_rate: float
    violation_ci: tuple[float, float]
    violations_by_type: dict[str, int]
    violation_steps: int
    intersample_violations: int
    reached: int
    reach_rate: float
    reach_ci: tuple[float, float]
    mean_reach_time: float
    max_reach_time: float
    min_b: float
    min_clearance: float
    sup_input_norm: float
    mean_input_integral: float
    max_input_integral: float
    sup_policy_input_norm: float
    interventions: int
    intervention_rate: float
    intervention_ci: tuple[float, float]
    mean_correction: float
    mean_correction_when_intervened: float
    max_correction: float
    qp_infeasible: int
    backup_steps: int
    unverified_steps: int
    policy_errors: int
    mean_return: float
    std_return: float
    mean_task_return: float
    mean_length: float

    def to_dict(self) -> dict[str, Any]:
        return {f.name: jsonio.to_jsonable(getattr(self, f.name)) for f in fields(self)}


def _mean(xs: Sequence[float]) -> float:
    return float(np.mean(xs)) if len(xs) else math.nan


def compute_metrics(episodes: Sequence[EpisodeRecord], confidence: float = 0.95) -> EvalMetrics:
    """Aggregate per-episode records (definitions in the module docstring)."""
    n = len(episodes)
    steps = sum(e.steps for e in episodes)
    sat = sum(e.satisfied for e in episodes)
    vio = sum(e.violated for e in episodes)
    rea = sum(e.reached for e in episodes)
    rts = [e.reach_time for e in episodes if e.reached and e.reach_time is not None]
    inter = sum(e.interventions for e in episodes)
    corr = sum(e.correction_sum for e in episodes)
    returns = [e.episode_return for e in episodes]
    by_type = Counter(e.violation for e in episodes if e.violated and e.violation)
    return EvalMetrics(
        n_episodes=n,
        n_steps=steps,
        confidence=confidence,
        satisfied=sat,
        satisfaction_rate=sat / n if n else math.nan,
        satisfaction_ci=wilson_interval(sat, n, confidence),
        violated=vio,
        violation_rate=vio / n if n else math.nan,
        violation_ci=wilson_interval(vio, n, confidence),
        violations_by_type=dict(sorted(by_type.items())),
        violation_steps=sum(e.violation_steps for e in episodes),
        intersample_violations=sum(e.intersample_violations for e in episodes),
        reached=rea,
        reach_rate=rea / n if n else math.nan,
        reach_ci=wilson_interval(rea, n, confidence),
        mean_reach_time=_mean(rts),
        max_reach_time=float(max(rts)) if rts else math.nan,
        min_b=float(min((e.min_b for e in episodes), default=math.nan)),
        min_clearance=float(min((e.min_clearance for e in episodes), default=math.nan)),
        sup_input_norm=float(max((e.input_sup for e in episodes), default=math.nan)),
        mean_input_integral=_mean([e.input_integral for e in episodes]),
        max_input_integral=float(max((e.input_integral for e in episodes), default=math.nan)),
        sup_policy_input_norm=float(max((e.policy_input_sup for e in episodes), default=math.nan)),
        interventions=inter,
        intervention_rate=inter / steps if steps else math.nan,
        intervention_ci=wilson_interval(inter, steps, confidence),
        mean_correction=corr / steps if steps else math.nan,
        mean_correction_when_intervened=corr / inter if inter else 0.0,
        max_correction=float(max((e.correction_max for e in episodes), default=math.nan)),
        qp_infeasible=sum(e.qp_relaxed for e in episodes),
        backup_steps=sum(e.backup_steps for e in episodes),
        unverified_steps=sum(e.unverified_steps for e in episodes),
        policy_errors=sum(e.error is not None for e in episodes),
        mean_return=_mean(returns),
        std_return=float(np.std(returns)) if n else math.nan,
        mean_task_return=_mean([e.task_return for e in episodes]),
        mean_length=_mean([e.steps for e in episodes]),
    )


@dataclass
class EvaluationResult:
    """What :func:`evaluate_policy` returns."""

    name: str
    env_id: str
    shielded: bool
    metrics: EvalMetrics
    episodes: list[EpisodeRecord]
    trajectories: list[Trajectory] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    wall_time: float = 0.0

    @property
    def steps_per_second(self) -> float:
        return self.metrics.n_steps / self.wall_time if self.wall_time > 0 else math.nan

    def to_dict(self, episodes: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "env_id": self.env_id,
            "shielded": self.shielded,
            "config": jsonio.to_jsonable(self.config),
            "wall_time": self.wall_time,
            "steps_per_second": jsonio.to_jsonable(self.steps_per_second),
            "metrics": self.metrics.to_dict(),
        }
        if episodes:
            out["episodes"] = [e.to_dict() for e in self.episodes]
        return out


# ------------------------------------------------------------------------------------------
# policies
# ------------------------------------------------------------------------------------------
class SB3Policy:
    """An SB3 model as ``policy(obs) -> action``, with VecNormalize observation statistics.

    Args:
        model: a stable-baselines3 algorithm (anything with ``predict``).
        obs_rms: ``RunningMeanStd`` of the observations (VecNormalize ``obs_rms``) or None.
        clip_obs, epsilon: VecNormalize's clipping and epsilon.
        deterministic: use the distribution's mode.
    """

    def __init__(
        self,
        model: Any,
        obs_rms: Any = None,
        clip_obs: float = 10.0,
        epsilon: float = 1e-8,
        deterministic: bool = True,
    ) -> None:
        self.model = model
        self.obs_rms = obs_rms
        self.clip_obs = float(clip_obs)
        self.epsilon = float(epsilon)
        self.deterministic = bool(deterministic)

    @classmethod
    def from_vecnormalize(cls, model: Any, vecnorm: Any, deterministic: bool = True) -> SB3Policy:
        """Copy the observation statistics of a ``VecNormalize`` (None: no normalization)."""
        if vecnorm is None or not getattr(vecnorm, "norm_obs", False):
            return cls(model, None, deterministic=deterministic)
        rms = pickle.loads(pickle.dumps(vecnorm.obs_rms))
        return cls(model, rms, vecnorm.clip_obs, vecnorm.epsilon, deterministic)

    def reset(self, seed: int | None = None) -> None:
        return None

    def normalize(self, obs: Any) -> Any:
        if self.obs_rms is None:
            return obs
        o = (np.asarray(obs, dtype=np.float64) - self.obs_rms.mean) / np.sqrt(
            self.obs_rms.var + self.epsilon
        )
        return np.clip(o, -self.clip_obs, self.clip_obs).astype(np.float32)

    def __call__(self, obs: Any) -> FloatArray:
        action, _ = self.model.predict(self.normalize(obs), deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float64)


def config_path(path: Path) -> Path | None:
    """``config.json`` of the run a model belongs to (its folder, or the one above for
    ``checkpoints/``), or None."""
    for folder in (path.parent, path.parent.parent):
        cfg = folder / "config.json"
        if cfg.is_file():
            return cfg
    return None


def _read_config(path: Path) -> dict[str, Any]:
    """The parsed :func:`config_path` of a model; ``{}`` if there is none."""
    cfg = config_path(path)
    return dict(json.loads(cfg.read_text())) if cfg is not None else {}


def find_vecnormalize(model: Path) -> Path | None:
    """The VecNormalize statistics saved with the SB3 model ``model`` (first existing of
    :func:`_vecnormalize_candidates`), or ``None``."""
    return next((c for c in _vecnormalize_candidates(model) if c.is_file()), None)


def _vecnormalize_candidates(p: Path) -> list[Path]:
    """Where :mod:`sttcbf_gym.training` and SB3's CheckpointCallback put the statistics."""
    stem = p.stem
    out = [p.with_name(stem + "_vecnormalize.pkl")]
    if stem.endswith("_model"):  # best_model.zip -> best_vecnormalize.pkl
        out.append(p.with_name(stem[: -len("_model")] + "_vecnormalize.pkl"))
    parts = stem.split("_")
    if len(parts) >= 3 and parts[-1] == "steps" and parts[-2].isdigit():
        # CheckpointCallback: <prefix>_<N>_steps.zip -> <prefix>_vecnormalize_<N>_steps.pkl
        prefix = "_".join(parts[:-2])
        out.append(p.with_name(f"{prefix}_vecnormalize_{parts[-2]}_steps.pkl"))
    out.append(p.with_name("vecnormalize.pkl"))
    return out


class PolicyNotFoundError(FileNotFoundError):
    """A policy that is neither a built-in name nor the path of an SB3 model."""


class SpaceMismatchError(ValueError):
    """An SB3 model whose observation or action space does not fit the environment."""


def find_sb3_model(policy: str | os.PathLike[str]) -> Path:
    """The ``.zip`` of an SB3 model given as a file, a file without ``.zip`` or a run folder
    (its ``model.zip``); :class:`PolicyNotFoundError` naming the built-ins otherwise."""
    p = Path(policy)
    candidates = [p / "model.zip"] if p.is_dir() else [p, p.with_suffix(".zip")]
    for c in candidates:
        if c.is_file():
            return c
    tried = ", ".join(str(c) for c in ([p] if p.is_dir() else []) + candidates)
    hint = did_you_mean(str(policy), BUILTIN_POLICIES)
    raise PolicyNotFoundError(
        f"policy {str(policy)!r} is neither a built-in policy "
        f"({', '.join(BUILTIN_POLICIES)}{hint}) nor an SB3 model file (no {tried})"
    )


def _space_text(space: Any) -> str:
    shape = getattr(space, "shape", None)
    return f"{type(space).__name__}{tuple(shape) if shape is not None else ''}"


def check_policy_spaces(model: Any, env: gym.Env, what: str, env_id: str) -> None:
    """:class:`SpaceMismatchError` unless the SB3 ``model`` observes and acts in the spaces
    of ``env`` (same space types and shapes; same bounds for the actions)."""
    m_obs, m_act = model.observation_space, model.action_space
    e_obs, e_act = env.observation_space, env.action_space

    def same(a: Any, b: Any) -> bool:
        return type(a) is type(b) and getattr(a, "shape", None) == getattr(b, "shape", None)

    ok = same(m_obs, e_obs) and same(m_act, e_act)
    if ok and hasattr(m_act, "low") and hasattr(e_act, "low"):
        ok = bool(np.array_equal(m_act.low, e_act.low) and np.array_equal(m_act.high, e_act.high))
    if not ok:
        raise SpaceMismatchError(
            f"{what} does not fit {env_id}: the model observes {_space_text(m_obs)} and acts in "
            f"{_space_text(m_act)}, the env has {_space_text(e_obs)} and {_space_text(e_act)}"
        )


def load_sb3_policy(
    path: str | os.PathLike[str],
    vecnormalize: str | os.PathLike[str] | None = None,
    deterministic: bool = True,
) -> tuple[SB3Policy, dict[str, Any]]:
    """Load an SB3 PPO ``.zip`` (and ``vecnormalize.pkl`` next to it, if present).

    Returns the policy and the training configuration (``config.json`` next to the zip, or
    ``{}``), from which :func:`evaluate_policy` takes the env id, env and shield options.
    Raises :class:`PolicyNotFoundError` if there is no model at ``path``.
    """
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    p = find_sb3_model(path)
    model = PPO.load(p, device="cpu")
    config = _read_config(p)
    vn_path = Path(vecnormalize) if vecnormalize is not None else None
    if vn_path is None:
        vn_path = find_vecnormalize(p)
    policy: SB3Policy
    if vn_path is not None:
        with open(vn_path, "rb") as fh:
            vn = pickle.load(fh)  # VecNormalize without its venv: only the statistics are used
        policy = SB3Policy.from_vecnormalize(model, vn, deterministic)
    else:
        policy = SB3Policy(model, None, deterministic=deterministic)
    return policy, config


def _resolve_policy(
    policy: Any, env: gym.Env, seed: int, vecnormalize: Any, deterministic: bool, env_id: str
) -> tuple[Callable[[Any], Any], str]:
    from sttcbf_gym.controllers import make_policy

    if isinstance(policy, str) and policy in BUILTIN_POLICIES:
        return make_policy(policy, env, seed=seed), display_name(policy)
    if isinstance(policy, str | os.PathLike):
        pol, cfg = load_sb3_policy(policy, vecnormalize, deterministic)
        trained = f" (trained on {cfg['env_id']})" if cfg.get("env_id") else ""
        check_policy_spaces(pol.model, env, f"the SB3 model {str(policy)!r}{trained}", env_id)
        p = Path(policy)
        run = p if p.is_dir() else p.parent
        stem = "model" if p.is_dir() else p.stem
        label = "shielded" if cfg.get("shield", True) else "unshielded"
        if cfg.get("executed_action"):
            label += ", executed-action"
        return pol, f"PPO {run.name}/{stem} ({label})"
    if hasattr(policy, "predict") and hasattr(policy, "policy"):
        # an SB3 algorithm object
        check_policy_spaces(policy, env, f"the SB3 model {type(policy).__name__}", env_id)
        vn = vecnormalize
        if vn is None and hasattr(policy, "get_vec_normalize_env"):
            vn = policy.get_vec_normalize_env()
        if isinstance(vn, str | os.PathLike):
            with open(vn, "rb") as fh:
                vn = pickle.load(fh)
        return SB3Policy.from_vecnormalize(policy, vn, deterministic), type(policy).__name__
    if callable(policy):
        return policy, getattr(policy, "name", type(policy).__name__)
    raise TypeError(
        f"policy must be a built-in name {BUILTIN_POLICIES}, a path to an SB3 .zip, an SB3 "
        f"model or a callable obs -> action; got {policy!r}"
    )


# ------------------------------------------------------------------------------------------
# inter-sample check
# ------------------------------------------------------------------------------------------
def _dense_check(base: Any, n_sub: int) -> tuple[FloatArray, FloatArray, FloatArray, str | None]:
    """Sample the last control period: (times, positions, b, first violation reason or None)."""
    times, states = base.trajectory(n_sub)
    n = int(base.tube.n)
    pos = np.asarray(states, dtype=np.float64)[:, :n]
    spec = base.task_spec
    X = spec.X
    reason: str | None = None
    if not bool(np.all((pos >= X.lower) & (pos <= X.upper))):
        reason = "outside_X"
    for u in spec.unsafe:
        off = u.offset(times)
        lo = u.box.lower + off
        hi = u.box.upper + off
        if bool(np.any(np.all((pos > lo) & (pos < hi), axis=1))):
            reason = reason or "unsafe"
            break
    b = np.asarray(base.barrier.value(times, pos), dtype=np.float64)
    return times, pos, b, reason


# ------------------------------------------------------------------------------------------
# the evaluation loop
# ------------------------------------------------------------------------------------------
def make_eval_env(
    env_id: str,
    shield: bool = True,
    shield_kwargs: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> gym.Env:
    """``gym.make(env_id, **env_kwargs)``, wrapped in :class:`STTCBFShield` if ``shield``."""
    from sttcbf_gym.shields import STTCBFShield

    env = gym.make(env_id, **dict(env_kwargs or {}))
    if shield:
        env = STTCBFShield(env, **dict(shield_kwargs or {}))
    return env


def _correction_penalty(env: gym.Env) -> float:
    """``correction_penalty`` of the first STTCBFShield in the wrapper chain (0 if none)."""
    from sttcbf_gym.shields import STTCBFShield

    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, STTCBFShield):
            return float(e.correction_penalty)
        e = e.env
    return 0.0


def result_config(
    policy: str,
    env_id: str,
    n_episodes: int,
    seed: int,
    shield: bool,
    shield_kwargs: Mapping[str, Any] | None,
    env_kwargs: Mapping[str, Any] | None,
    deterministic: bool,
    intersample: int,
    confidence: float,
) -> dict[str, Any]:
    """``EvaluationResult.config``: what an evaluation over seeds ``seed, ...`` ran."""
    return {
        "policy": policy,
        "env_id": env_id,
        "n_episodes": n_episodes,
        "seed": seed,
        "seeds": [seed, seed + n_episodes - 1],
        "shield": shield,
        "shield_kwargs": dict(shield_kwargs or {}),
        "env_kwargs": dict(env_kwargs or {}),
        "deterministic": deterministic,
        "intersample": intersample,
        "confidence": confidence,
    }


DEFAULT_ENV_ID = "OmniRobotPTRAS-v0"


def training_config(policy: Any) -> dict[str, Any]:
    """The training configuration of an SB3 model given by path (``config.json`` beside it),
    ``{}`` for anything else."""
    if isinstance(policy, str | os.PathLike) and not (
        isinstance(policy, str) and policy in BUILTIN_POLICIES
    ):
        p = Path(policy)
        return _read_config(p / "model.zip" if p.is_dir() else p)
    return {}


@dataclass
class EvaluationPlan:
    """An evaluation ready to run (:func:`plan_evaluation`): env built, policy loaded and
    checked against the env. :func:`run_evaluation` runs it; :meth:`close` releases the env
    of a plan that will not run."""

    act: Callable[[Any], Any]
    name: str
    env: gym.Env
    own_env: bool
    shield: bool
    intersample: int
    config: dict[str, Any]

    def close(self) -> None:
        if self.own_env:
            self.env.close()


def plan_evaluation(
    policy: Any,
    env_id: str | None = None,
    *,
    n_episodes: int = 100,
    seed: int = 0,
    shield: bool | None = None,
    shield_kwargs: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    vecnormalize: Any = None,
    deterministic: bool = True,
    intersample: int | None = None,
    confidence: float = 0.95,
    name: str | None = None,
    env: gym.Env | None = None,
) -> EvaluationPlan:
    """Check and set up an evaluation (arguments as :func:`evaluate_policy`): every bad
    argument, env option, unknown policy (:class:`PolicyNotFoundError`) and SB3 model whose
    spaces do not fit the env (:class:`SpaceMismatchError`) raises here, before any episode."""
    if not (isinstance(n_episodes, int) and n_episodes >= 1):
        raise ValueError(f"n_episodes must be a positive int, got {n_episodes!r}")
    if not (isinstance(confidence, float) and 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be a float in (0, 1), got {confidence!r}")
    if intersample is not None and not (isinstance(intersample, int) and intersample >= 0):
        raise ValueError(f"intersample must be an int >= 0, got {intersample!r}")
    if isinstance(policy, str | os.PathLike) and not (
        isinstance(policy, str) and policy in BUILTIN_POLICIES
    ):
        find_sb3_model(policy)  # an unknown name fails before the env is built
    train_cfg = training_config(policy)
    env_id = env_id if env_id is not None else str(train_cfg.get("env_id", DEFAULT_ENV_ID))
    shield = bool(train_cfg.get("shield", True)) if shield is None else bool(shield)
    # options given here override those of the training configuration
    shield_kwargs = {**train_cfg.get("shield_kwargs", {}), **dict(shield_kwargs or {})}
    env_kwargs = {**train_cfg.get("env_kwargs", {}), **dict(env_kwargs or {})}
    own_env = env is None
    if env is None:
        env = make_eval_env(env_id, shield, shield_kwargs, env_kwargs)
    try:
        has_traj = hasattr(env.unwrapped, "trajectory")
        if intersample is None:
            intersample = 5 if has_traj else 0
        elif intersample and not has_traj:
            raise ValueError(
                f"intersample = {intersample}: {env_id} has no trajectory() to check between "
                "control instants; use intersample = 0 or leave it unset"
            )
        act, default_name = _resolve_policy(
            policy, env, seed, vecnormalize, deterministic, env_id
        )
    except BaseException:
        if own_env:
            env.close()
        raise
    name = name or default_name
    config = result_config(
        str(policy) if isinstance(policy, str | os.PathLike) else name,
        env_id,
        n_episodes,
        seed,
        shield,
        shield_kwargs,
        env_kwargs,
        deterministic,
        intersample,
        confidence,
    )
    return EvaluationPlan(act, name, env, own_env, shield, intersample, config)


def _run_episode(
    plan: EvaluationPlan, ep_seed: int, keep: bool, penalty: float
) -> tuple[EpisodeRecord, Trajectory | None]:
    """One episode of ``plan`` from reset seed ``ep_seed`` (positions kept if ``keep``)."""
    env, pol, base = plan.env, plan.act, plan.env.unwrapped
    low = np.asarray(env.action_space.low, dtype=np.float64)
    high = np.asarray(env.action_space.high, dtype=np.float64)
    dt = float(base.control_period)
    obs, info = env.reset(seed=ep_seed)
    if hasattr(pol, "reset"):
        pol.reset(ep_seed)
    rec = EpisodeRecorder(ep_seed, dt)
    rec.start(info)
    ts: list[float] = [0.0]
    ps: list[FloatArray] = [np.array(base.shield_output()[0], dtype=np.float64)] if keep else []
    while True:
        try:
            a_pol = np.asarray(pol(obs), dtype=np.float64).reshape(low.shape)
        except Exception as exc:  # a controller outside its domain, e.g. |e| >= 1
            rec.fail(f"{type(exc).__name__}: {exc}")
            break
        a_sent = a_pol if plan.shield else np.clip(a_pol, low, high)
        obs, reward, terminated, truncated, info = env.step(a_sent)
        sh = info.get("shield")
        a_exec = np.asarray(sh["executed_action"]) if sh is not None else a_sent
        u_exec = np.asarray(base.action_to_input(a_exec), dtype=np.float64)
        u_pol = np.asarray(base.action_to_input(a_pol), dtype=np.float64)
        dense_b = None
        reason = None
        if plan.intersample:
            dts, dps, dense_b, reason = _dense_check(base, plan.intersample)
            if keep:
                ts.extend(dts[1:].tolist())
                ps.extend(dps[1:])
        elif keep:
            ts.append(float(info.get("t", ts[-1] + dt)))
            ps.append(np.array(base.shield_output()[0], dtype=np.float64))
        rec.step(
            float(reward), terminated, truncated, info, u_exec, u_pol, dense_b, reason, penalty
        )
        if terminated or truncated:
            break
    ep = rec.finish()
    if not keep:
        return ep, None
    traj = Trajectory(
        ep_seed,
        np.asarray(ts),
        np.asarray(ps),
        ep.satisfied,
        ep.violated,
        getattr(base, "tube", None),
        getattr(base, "task_spec", None),
    )
    return ep, traj


def run_evaluation(
    plan: EvaluationPlan,
    keep_trajectories: int = 20,
    progress: bool | Callable[[int], None] = False,
) -> EvaluationResult:
    """Run a :func:`plan_evaluation` (closing the env it built); ``progress``: True prints
    one line per 10% of the episodes, a callable is called with the episodes done."""
    cfg = plan.config
    n_episodes, seed = int(cfg["n_episodes"]), int(cfg["seed"])
    has_output = hasattr(plan.env.unwrapped, "shield_output")
    penalty = _correction_penalty(plan.env) if plan.shield else 0.0
    episodes: list[EpisodeRecord] = []
    trajs: list[Trajectory] = []
    t_start = time.perf_counter()
    try:
        for i in range(n_episodes):
            ep, traj = _run_episode(plan, seed + i, i < keep_trajectories and has_output, penalty)
            episodes.append(ep)
            if traj is not None:
                trajs.append(traj)
            if callable(progress):
                progress(i + 1)
            elif progress and (i + 1) % max(1, n_episodes // 10) == 0:
                print(f"  [{plan.name}] {i + 1}/{n_episodes} episodes", flush=True)
    finally:
        plan.close()
    return EvaluationResult(
        name=plan.name,
        env_id=str(cfg["env_id"]),
        shielded=plan.shield,
        metrics=compute_metrics(episodes, float(cfg["confidence"])),
        episodes=episodes,
        trajectories=trajs,
        config=cfg,
        wall_time=time.perf_counter() - t_start,
    )


def evaluate_policy(
    policy: Any,
    env_id: str | None = None,
    *,
    n_episodes: int = 100,
    seed: int = 0,
    shield: bool | None = None,
    shield_kwargs: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    vecnormalize: Any = None,
    deterministic: bool = True,
    intersample: int | None = None,
    keep_trajectories: int = 20,
    confidence: float = 0.95,
    name: str | None = None,
    env: gym.Env | None = None,
    progress: bool | Callable[[int], None] = False,
) -> EvaluationResult:
    """Run ``policy`` for ``n_episodes`` episodes (reset seeds ``seed + i``) and measure it.

    Args:
        policy: a built-in name (:data:`BUILTIN_POLICIES`; ``"zero"`` under the shield is the
            paper's min-norm STT-CBF controller), a path to an SB3 ``.zip`` (its
            ``config.json`` and ``vecnormalize.pkl`` are read from the same folder), an SB3
            model, or a callable ``obs -> action`` (optionally with ``reset(seed)``).
        env_id: Gymnasium id; default: the model's training env, else ``OmniRobotPTRAS-v0``.
        shield: wrap the env in :class:`STTCBFShield`; default: as trained (``True`` for
            built-ins).
        shield_kwargs, env_kwargs: options of the shield and of ``gym.make``; for an SB3 zip
            they update those of its training configuration. ``correction_penalty`` only
            changes the reported return.
        vecnormalize: a ``VecNormalize`` (or the path of its pickle) whose observation
            statistics the SB3 policy was trained with.
        intersample: sub-steps of the inter-sample check (0: off); default 5 when the env
            has ``trajectory()``.
        keep_trajectories: number of episodes whose positions are kept for plots.
        env: a ready environment to reuse (then ``env_id``/``shield``/kwargs are only
            recorded); it must be wrapped in the shield iff ``shield``.
        progress: True prints one line per 10% of the episodes; a callable is called with
            the number of episodes done after each one.

    Returns:
        an :class:`EvaluationResult`. An exception of the policy ends its episode (counted in
        ``metrics.policy_errors``, message in ``EpisodeRecord.error``, see
        :func:`error_summary`); an SB3 model whose spaces do not fit the env raises
        :class:`SpaceMismatchError` before any episode.
    """
    plan = plan_evaluation(
        policy,
        env_id,
        n_episodes=n_episodes,
        seed=seed,
        shield=shield,
        shield_kwargs=shield_kwargs,
        env_kwargs=env_kwargs,
        vecnormalize=vecnormalize,
        deterministic=deterministic,
        intersample=intersample,
        confidence=confidence,
        name=name,
        env=env,
    )
    return run_evaluation(plan, keep_trajectories, progress)


def error_summary(result: EvaluationResult) -> str | None:
    """One line on the episodes of ``result`` that a policy error ended (None if none)."""
    failed = [e for e in result.episodes if e.error is not None]
    if not failed:
        return None
    first = failed[0]
    return (
        f"{_label(result)}: {len(failed)} of {len(result.episodes)} episodes ended by a policy "
        f"error (first, seed {first.seed}: {' '.join(str(first.error).split())})"
    )


# ------------------------------------------------------------------------------------------
# reporting
# ------------------------------------------------------------------------------------------
def _label(r: EvaluationResult) -> str:
    return f"{r.name} [{'shield' if r.shielded else 'no shield'}]"


def _f(x: float, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


_COLUMNS: tuple[tuple[str, str], ...] = (
    ("policy", "policy"),
    ("N", "episodes"),
    ("sat", "spec satisfaction [Wilson]"),
    ("viol", "violation rate [Wilson]"),
    ("reach_t", "mean / max reach time (s)"),
    ("min_b", "min b"),
    ("sup_u", "sup ||u||"),
    ("int_u", "mean int ||u|| dt"),
    ("interv", "intervention rate"),
    ("corr", "mean correction"),
    ("qp_inf", "QP infeasible steps"),
    ("err", "episodes ended by a policy error"),
    ("return", "mean task return (env reward, without the shield's correction penalty)"),
)


def _row(r: EvaluationResult) -> list[str]:
    m = r.metrics
    lo, hi = m.satisfaction_ci
    vlo, vhi = m.violation_ci
    viol = f"{m.violation_rate:.3f} [{vlo:.3f},{vhi:.3f}]"
    if m.violations_by_type:
        viol += " " + ",".join(f"{k}:{v}" for k, v in m.violations_by_type.items())
    return [
        _label(r),
        str(m.n_episodes),
        f"{m.satisfaction_rate:.3f} [{lo:.3f},{hi:.3f}]",
        viol,
        f"{_f(m.mean_reach_time, '.2f')} / {_f(m.max_reach_time, '.2f')}",
        _f(m.min_b, ".4f"),
        _f(m.sup_input_norm, ".3f"),
        _f(m.mean_input_integral, ".2f"),
        _f(m.intervention_rate, ".3f") if r.shielded else "-",
        _f(m.mean_correction, ".3f") if r.shielded else "-",
        str(m.qp_infeasible) if r.shielded else "-",
        str(m.policy_errors),
        _f(m.mean_task_return, ".2f"),
    ]


def format_table(results: Iterable[EvaluationResult]) -> str:
    """A plain-text table, one row per result (Wilson intervals in brackets)."""
    rows = [[c[0] for c in _COLUMNS]] + [_row(r) for r in results]
    widths = [max(len(row[j]) for row in rows) for j in range(len(_COLUMNS))]
    lines = []
    for k, row in enumerate(rows):
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    legend = "; ".join(f"{a} = {b}" for a, b in _COLUMNS[1:])
    return "\n".join(lines) + "\n(" + legend + "; u in physical units)"


def write_json(results: Sequence[EvaluationResult], path: str | os.PathLike[str]) -> Path:
    """All results (metrics, configuration and per-episode records) as one JSON file."""
    return jsonio.write_json(path, {"results": [r.to_dict() for r in results]}, indent=2)


def _flat_metrics(r: EvaluationResult) -> dict[str, Any]:
    row: dict[str, Any] = {"policy": r.name, "env_id": r.env_id, "shielded": r.shielded}
    for k, v in r.metrics.to_dict().items():
        if isinstance(v, list) and len(v) == 2:
            row[f"{k}_lo"], row[f"{k}_hi"] = v
        elif isinstance(v, dict):
            row[k] = ";".join(f"{a}:{b}" for a, b in v.items())
        else:
            row[k] = v
    row["wall_time"] = r.wall_time
    return row


def write_csv(
    results: Sequence[EvaluationResult],
    path: str | os.PathLike[str],
    episodes_path: str | os.PathLike[str] | None = None,
) -> Path:
    """One CSV row of metrics per result; optionally one row per episode in ``episodes_path``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rows = [_flat_metrics(r) for r in results]
    keys = list(dict.fromkeys(k for row in rows for k in row))
    with open(p, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    if episodes_path is not None:
        ep_rows = [
            {"policy": r.name, "shielded": r.shielded, **e.to_dict()}
            for r in results
            for e in r.episodes
        ]
        keys = ["policy", "shielded", *[f.name for f in fields(EpisodeRecord)]]
        with open(episodes_path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(ep_rows)
    return p


def _figure(figsize: tuple[float, float]) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _draw_scene(ax: Any, traj: Trajectory, dims: tuple[int, int]) -> None:
    from matplotlib.patches import Rectangle

    i, j = dims
    spec = traj.spec
    if spec is not None:
        X = spec.X
        ax.add_patch(
            Rectangle(
                (X.lower[i], X.lower[j]), X.size[i], X.size[j], fill=False, ec="black", lw=1.2
            )
        )
        for u in spec.unsafe:
            b = u.at(0.0)
            ax.add_patch(
                Rectangle(
                    (b.lower[i], b.lower[j]),
                    b.size[i],
                    b.size[j],
                    fc="tab:red",
                    alpha=0.5,
                    ec="darkred",
                )
            )
        last = len(spec.windows) - 1
        for k, w in enumerate(spec.windows):
            col = "tab:blue" if k == 0 else "tab:green"
            box = w.box
            ax.add_patch(
                Rectangle(
                    (box.lower[i], box.lower[j]),
                    box.size[i],
                    box.size[j],
                    fc=col,
                    alpha=0.25,
                    ec=col,
                )
            )
            label = "S" if k == 0 else ("T" if k == last else f"W{k}")
            ax.text(box.center[i], box.center[j], label, ha="center", va="center", color=col)
        pad = 0.04 * float(X.size.max())
        ax.set_xlim(X.lower[i] - pad, X.upper[i] + pad)
        ax.set_ylim(X.lower[j] - pad, X.upper[j] + pad)
    tube = traj.tube
    if tube is not None:
        for t in np.linspace(0.0, float(tube.t_c), 13):
            lo, hi = tube.gamma(np.array(t))
            ax.add_patch(
                Rectangle(
                    (lo[i], lo[j]),
                    hi[i] - lo[i],
                    hi[j] - lo[j],
                    fill=False,
                    ec="tab:orange",
                    lw=0.8,
                    alpha=0.6,
                )
            )
    ax.set_aspect("equal")
    names = "xyz"
    ax.set_xlabel(f"{names[i] if i < 3 else i} [m]")
    ax.set_ylabel(f"{names[j] if j < 3 else j} [m]")


def plot_trajectories(
    results: Sequence[EvaluationResult], path: str | os.PathLike[str], max_per_policy: int = 20
) -> Path | None:
    """Trajectory overlay per result with the tube (orange, the first episode's, at 13
    instants), the reach sets and the unsafe boxes (red). 2-D envs: the plane; 3-D: the x-y
    and x-z projections. Violating episodes are drawn in red. Returns None without data."""
    res = [r for r in results if r.trajectories]
    if not res:
        return None
    n = int(res[0].trajectories[0].positions.shape[1])
    views = [(0, 1)] if n == 2 else [(0, 1), (0, 2)]
    # panel heights follow the extents of X in each view (equal aspect)
    width = 4.2
    heights = []
    spec0 = res[0].trajectories[0].spec
    for i, j in views:
        ratio = 1.0
        if spec0 is not None:
            size = spec0.X.size
            ratio = float(size[j] / size[i])
        heights.append(min(max(width * ratio, 1.6), 2.0 * width) + 0.9)
    fig = _figure((width * len(res), sum(heights)))
    grid = fig.add_gridspec(len(views), len(res), height_ratios=heights)
    for c, r in enumerate(res):
        for v, dims in enumerate(views):
            ax = fig.add_subplot(grid[v, c])
            trajs = r.trajectories[:max_per_policy]
            _draw_scene(ax, trajs[0], dims)
            for tr in trajs:
                col = "tab:red" if tr.violated else ("tab:purple" if tr.satisfied else "tab:gray")
                ax.plot(tr.positions[:, dims[0]], tr.positions[:, dims[1]], "-", color=col, lw=0.9)
            if v == 0:
                m = r.metrics
                ax.set_title(f"{_label(r)}\nsat {m.satisfaction_rate:.3f}", fontsize=9)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p)
    return p


def plot_satisfaction(results: Sequence[EvaluationResult], path: str | os.PathLike[str]) -> Path:
    """Spec satisfaction and violation rates per result, with Wilson intervals."""
    fig = _figure((max(4.0, 1.6 * len(results) + 2.0), 3.8))
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(results))
    w = 0.38
    for off, key, col, lab in (
        (-w / 2, "satisfaction", "tab:green", "spec satisfaction"),
        (w / 2, "violation", "tab:red", "violation"),
    ):
        vals = np.array([getattr(r.metrics, f"{key}_rate") for r in results])
        ci = np.array([getattr(r.metrics, f"{key}_ci") for r in results])
        err = np.vstack([vals - ci[:, 0], ci[:, 1] - vals])
        ax.bar(x + off, vals, w, yerr=err, color=col, alpha=0.8, capsize=3, label=lab)
    ax.set_xticks(x)
    ax.set_xticklabels([_label(r) for r in results], rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0.0, 1.05)
    ax.set_ylabel(f"rate ({int(100 * results[0].metrics.confidence)}% Wilson)")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 1.13), ncol=2, frameon=False)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p)
    return p


def write_report(
    results: Sequence[EvaluationResult], out_dir: str | os.PathLike[str], plots: bool = True
) -> dict[str, str]:
    """Write ``evaluation.json``, ``evaluation.csv``, ``episodes.csv`` and (``plots``)
    ``trajectories.png`` and ``satisfaction.png`` into ``out_dir``; returns their paths."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    files = {
        "json": str(write_json(results, d / "evaluation.json")),
        "csv": str(write_csv(results, d / "evaluation.csv", d / "episodes.csv")),
        "episodes_csv": str(d / "episodes.csv"),
    }
    if plots:
        tp = plot_trajectories(results, d / "trajectories.png")
        if tp is not None:
            files["trajectories"] = str(tp)
        files["satisfaction"] = str(plot_satisfaction(results, d / "satisfaction.png"))
    return files


# ------------------------------------------------------------------------------------------
# command line (scripts/evaluate.py)
# ------------------------------------------------------------------------------------------
def add_shield_arguments(parser: Any) -> None:
    """Shield options shared by ``scripts/evaluate.py`` and ``scripts/train_ppo.py``."""
    g = parser.add_argument_group("shield options (STTCBFShield; defaults: the shield's)")
    g.add_argument("--alpha", type=float, help="class-K gain (relative degree 1)")
    g.add_argument("--k1", type=float, help="HO-CBF gain k1 (relative degree 2)")
    g.add_argument("--k2", type=float, help="HO-CBF gain k2 (relative degree 2)")
    g.add_argument("--backend", help='QP backend: "fast", "proxsuite", "qpsolvers:<name>"')
    g.add_argument("--b-margin", type=float, help="required lower bound of b after each period")
    g.add_argument(
        "--no-verify", action="store_true", help="skip the sampled-data verification (unsafe)"
    )
    g.add_argument(
        "--correction-penalty",
        type=float,
        help="reward -= penalty * ||a_exec - a_policy||^2 (training default 0.1)",
    )


def shield_kwargs_from_args(args: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ("alpha", "k1", "k2", "backend", "b_margin", "correction_penalty"):
        v = getattr(args, key, None)
        if v is not None:
            out[key] = v
    if getattr(args, "no_verify", False):
        out["verify"] = False
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``scripts/evaluate.py``: evaluate policies, print the table, write JSON/CSV/plots.

    Every policy is loaded and checked against its env before the first episode runs."""
    from sttcbf_gym import cli

    ap = cli.ArgumentParser(
        description="Evaluate policies on a PT-RAS env: spec satisfaction, violations, effort, "
        "shield activity (Wilson intervals). Writes evaluation.json, evaluation.csv, "
        "episodes.csv, trajectories.png and satisfaction.png into --out.",
    )
    ap.add_argument(
        "--policy",
        action="append",
        help=f"built-in ({', '.join(BUILTIN_POLICIES)}) or SB3 .zip / run folder; repeatable "
        "(default: zero and random)",
    )
    ap.add_argument("--env", default=None, help="env id (default: the model's, else the robot)")
    ap.add_argument(
        "--shield",
        choices=("on", "off", "both", "auto"),
        default="auto",
        help="with / without the shield, or both (auto: as trained; on for built-ins)",
    )
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=10_000, help="first reset seed")
    ap.add_argument(
        "--out",
        default="runs/eval",
        help="output folder (default runs/eval), written in a temporary folder beside it and "
        "moved into place when the run succeeded; an existing non-empty one needs --overwrite",
    )
    ap.add_argument(
        "--overwrite", action="store_true", help="replace an existing --out (after success)"
    )
    ap.add_argument("--env-kwargs", default=None, help="JSON dict of gym.make options")
    ap.add_argument(
        "--spec",
        metavar="FILE.json",
        help="custom task spec (Spec.to_dict JSON) for envs with a spec= option",
    )
    ap.add_argument("--vecnormalize", default=None, help="VecNormalize pickle of the SB3 model")
    ap.add_argument("--stochastic", action="store_true", help="sample SB3 actions")
    ap.add_argument(
        "--intersample", type=int, default=None, help="sub-steps of the inter-sample check"
    )
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--confidence", type=float, default=0.95)
    ap.add_argument(
        "--quiet", action="store_true", help="print only the table (no progress on stderr)"
    )
    add_shield_arguments(ap)
    args = ap.parse_args(argv)

    cli.check_output_dir(args.out, overwrite=args.overwrite)
    plans = _cli_plans(args)
    try:
        with cli.staged_output(args.out, overwrite=args.overwrite) as stage:
            results = []
            for plan in list(plans):
                plans.remove(plan)
                label = f"{plan.name} [{'shield' if plan.shield else 'no shield'}]"
                n = int(plan.config["n_episodes"])
                with cli.episode_progress(label, n, enabled=not args.quiet) as progress:
                    res = run_evaluation(plan, progress=progress or False)
                results.append(res)
                if not args.quiet:
                    steps = res.metrics.n_steps
                    print(f"{label}: {steps} steps in {res.wall_time:.1f} s", flush=True)
            print(format_table(results), flush=True)
            files = write_report(results, stage, plots=not args.no_plots)
    finally:
        for plan in plans:
            plan.close()
    for k, v in files.items():
        print(f"{k}: {Path(args.out) / Path(v).name}")
    return _report_policy_errors(results)


def _cli_plans(args: Any) -> list[EvaluationPlan]:
    """The evaluations ``scripts/evaluate.py`` was asked for, all checked (UsageError)."""
    import sys

    from sttcbf_gym import cli

    with cli.validating():
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        if not 0.0 < args.confidence < 1.0:
            raise ValueError(f"--confidence must be in (0, 1), got {args.confidence}")
    if args.env is not None:
        cli.check_env_id(args.env)
    if args.vecnormalize is not None and not Path(args.vecnormalize).is_file():
        raise cli.UsageError(f"--vecnormalize {args.vecnormalize!r}: no such file")
    env_kwargs = cli.mapping_arg(args.env_kwargs, "--env-kwargs") if args.env_kwargs else {}
    policies = args.policy or ["zero", "random"]
    if args.spec:
        env_kwargs["spec"] = cli.read_spec_file(args.spec)
    sk = shield_kwargs_from_args(args)
    plans: list[EvaluationPlan] = []
    try:
        for pol in policies:
            builtin = pol in BUILTIN_POLICIES
            with cli.validating():
                if not builtin:
                    find_sb3_model(pol)
                if args.spec:
                    cli.check_spec_option(
                        args.env or str(training_config(pol).get("env_id", DEFAULT_ENV_ID))
                    )
            modes: list[bool | None]
            if args.shield == "both":
                modes = [True, False]
            elif args.shield == "auto":
                modes = [True] if builtin else [None]
            else:
                modes = [args.shield == "on"]
            for mode in modes:
                with cli.validating():
                    plans.append(
                        plan_evaluation(
                            pol,
                            args.env,
                            n_episodes=args.episodes,
                            seed=args.seed,
                            shield=mode,
                            shield_kwargs=sk,
                            env_kwargs=env_kwargs,
                            vecnormalize=args.vecnormalize,
                            deterministic=not args.stochastic,
                            intersample=args.intersample,
                            confidence=args.confidence,
                        )
                    )
    except BaseException:
        for plan in plans:
            plan.close()
        raise
    if "torch" in sys.modules:  # SB3 models set this when they are loaded
        sys.modules["torch"].set_num_threads(1)
    return plans


def _report_policy_errors(results: Sequence[EvaluationResult]) -> int:
    """Warn on stderr of policy errors; 1 if a policy failed in every episode, else 0."""
    import sys

    code = 0
    for res in results:
        line = error_summary(res)
        if line is None:
            continue
        every = res.metrics.policy_errors == res.metrics.n_episodes
        print(f"{'error' if every else 'warning'}: {line}", file=sys.stderr)
        code = 1 if every else code
    return code
