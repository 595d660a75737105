"""The shield tested the hard way: a seeded campaign of shielded and unshielded episodes.

:func:`run_campaign` draws *scenarios* (an environment with its spec, relative degree,
control period, disturbance mode and bound, and start) and runs a few episodes on each
(different adversarial policies; one of every :data:`EPISODES_PER_SCENARIO` without the
shield, the control group). Every shielded episode ends in exactly one outcome:

* ``"refused"``: construction or reset raised a named error (``ValueError`` with a message:
  :class:`~sttcbf_gym.viability.ViabilityError`, :class:`~sttcbf_gym.spec.SpecError`,
  :class:`~sttcbf_gym.tube.InfeasibleSpecError`, ...), counted per reason;
* ``"safe"``: the whole episode ran, the environment's own continuous checks
  (``info["cost"]``, ``is_success``) saw no violation, an independent dense re-check of
  the recorded trajectory saw none (b >= 0, inside X, outside every unsafe set, inside
  every window during its interval) and no step was unverified;
* ``"unverified"``: some step was flagged ``info["shield"]["verified"] == False`` (the
  episode then ended with cost, ``on_unverified="terminate"``) and nothing was violated;
* ``"violation"``: any check saw a violation; ``silent`` counts the violations nothing
  reported (no step with cost, ``is_success`` True);
* ``"crash"``: any other exception (a bug, with its reproducer).

Generators (scenario kinds, :data:`KINDS`):

* ``point_mass_rd1`` / ``point_mass_rd2``: :class:`~sttcbf_gym.envs.point_mass.PointMassEnv`
  on the 2-D and 3-D specs of :func:`sttcbf_gym.random_specs.random_case` (static and
  moving obstacles, 1 to 4 waypoint windows, t_c and X of different sizes); the start is
  the case's x0, the centre of S, uniform in S or within 1e-4 to 3e-2 of S's boundary;
  the disturbance bound at a fraction of the authority u_max / sqrt(n), or (level
  ``"edge"``) at 0.999 of the largest bound the viability conditions admit on the env's
  tube (found by bisection with :func:`~sttcbf_gym.viability.check_viability`), or (level
  ``"over"``) above it, where the shield must refuse;
  At relative degree 1 the tube is the env's own or (``tube="viable"``, 70 %) one from
  :func:`~sttcbf_gym.viability.synthesize_viable_tube` for the disturbance bound;
* ``robot_spec``: ``OmniRobotPTRAS-v0`` on a 2-D random case reduced to S and its last
  window (t_c rounded up to a multiple of 0.8 s so every period of :data:`ROBOT_PERIODS`
  divides it, v_max scaled to the case's rate bound);
* ``robot_layout``: the robot with ``random_layout=True``;
* ``robot_default``: the default task with starts at S's edge (sampled with
  ``x0_margin=0``, or given in ``reset``);
* ``uav``: ``MultiUAVPayload-v0`` (relative degree 2, physics; only when asked for).

Disturbance modes (robot and point mass): ``"random"``, ``"worst"`` and a user callable
(:class:`SquareWave` or :class:`TowardObstacle`, both at the bound). Policies
(:data:`POLICIES`): steepest descent of b, bang-bang, the built-in bang-bang against b,
constant pushes, freeze-then-rush, riding the tube edge, random, zero.

Dense re-check: the robot's :meth:`trajectory` (its own integrator at ``n_sub`` + 1
instants of each period), the point mass's :meth:`substeps` (closed form, evaluated on a
copy taken before the step); the UAV exposes no trajectory (control instants and its own
physics-step checks only).
"""

from __future__ import annotations

import copy
import math
import multiprocessing
import re
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.controllers import AdversarialPolicy
from sttcbf_gym.random_specs import random_case
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.spec import ReachWindow, Spec, SpecError
from sttcbf_gym.viability import (
    DEFAULT_B_MARGIN,
    DEFAULT_N_VERIFY,
    check_viability,
    synthesize_viable_tube,
)

__all__ = [
    "EPISODES_PER_SCENARIO",
    "KINDS",
    "POLICIES",
    "ROBOT_PERIODS",
    "Scenario",
    "SquareWave",
    "TowardObstacle",
    "dense_violation",
    "draw_scenario",
    "make_policy",
    "run_campaign",
    "run_scenario",
]

FloatArray = NDArray[np.float64]

#: scenario kinds and their default weights (``uav`` only when asked for)
KINDS: dict[str, float] = {
    "point_mass_rd1": 0.35,
    "point_mass_rd2": 0.25,
    "robot_spec": 0.15,
    "robot_layout": 0.12,
    "robot_default": 0.13,
}
POLICIES: tuple[str, ...] = (
    "steepest", "bang_bang", "adversarial", "constant", "freeze_rush", "edge", "random", "zero",
)  # fmt: skip
#: control periods of the robot (each divides a multiple of 0.8 s)
ROBOT_PERIODS: tuple[float, ...] = (0.05, 0.08, 0.1, 0.16, 0.2)
#: episodes per scenario; the last of them runs without the shield (control group)
EPISODES_PER_SCENARIO = 5
MODES: tuple[str, ...] = ("random", "worst", "callable")
_B_TOL = 1e-9  # rounding of b evaluated at the tube's edge
_SET_TOL = 1e-9  # rounding of positions on a set's boundary
_REFUSALS = (ValueError,)  # ViabilityError, SpecError, InfeasibleSpecError are ValueErrors
_CONDITIONS = re.compile(
    r"\b(max_b|start_velocity|relative degree 2 start|authority|contraction|end|between|start)\b"
)


# ------------------------------------------------------------------------------------------
# scenarios
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """One environment configuration; ``seed`` and ``index`` reproduce it exactly."""

    seed: int
    index: int
    kind: str
    relative_degree: int
    dim: int
    case: int
    control_period: float
    mode: str
    level: str
    w_frac: float
    start: str
    tube: str = "env"

    @property
    def env_name(self) -> str:
        return self.kind.split("_rd")[0] if self.kind.startswith("point_mass") else (
            "uav" if self.kind == "uav" else "robot"
        )


def draw_scenario(seed: int, index: int, weights: dict[str, float] | None = None) -> Scenario:
    """Scenario ``index`` of the campaign ``seed`` (depends on nothing else)."""
    rng = np.random.default_rng([int(seed), 7, int(index)])
    w = dict(KINDS if weights is None else weights)
    unknown = set(w) - {*KINDS, "uav"}
    if unknown:
        raise ValueError(f"unknown scenario kinds {sorted(unknown)}; choose from {[*KINDS, 'uav']}")
    names = sorted(w)
    p = np.array([w[k] for k in names], dtype=np.float64)
    kind = names[int(rng.choice(len(names), p=p / p.sum()))]
    rd = 2 if kind in ("point_mass_rd2", "uav") else 1
    dim = int(rng.choice([2, 3])) if kind.startswith("point_mass") else (3 if kind == "uav" else 2)
    if kind.startswith("robot"):
        dt = float(rng.choice(ROBOT_PERIODS))
    elif kind == "uav":
        dt = float(rng.choice([0.05, 0.1]))
    else:  # log-uniform: as many periods in 0.05-0.1 s as in 0.1-0.2 s
        dt = float(np.exp(rng.uniform(math.log(0.05), math.log(0.2))))
    mode = "physics" if kind == "uav" else str(rng.choice(MODES))
    level, frac = _draw_level(rng, kind)
    starts = {"robot_default": ("sampled_edge", "given_edge"), "uav": ("sampled",),
              "robot_layout": ("sampled", "sampled_edge", "given_edge"),
              "robot_spec": ("sampled", "sampled_edge", "given_edge")}  # fmt: skip
    start = str(rng.choice(starts.get(kind, ("case", "centre", "uniform", "edge"))))
    # relative degree 1 point mass: the env's own tube, or one synthesized with the
    # viability conditions as constraints (synthesize_viable_tube) for the disturbance
    tube = "viable" if kind == "point_mass_rd1" and rng.random() < 0.7 else "env"
    return Scenario(int(seed), int(index), kind, rd, dim, int(rng.integers(0, 10**6)), dt,
                    mode, level, frac, start, tube)  # fmt: skip


def _draw_level(rng: np.random.Generator, kind: str) -> tuple[str, float]:
    """Disturbance level: zero, a fraction of the env's cap, the viability edge or above it."""
    u = rng.random()
    if u < 0.1:
        return "zero", 0.0
    if kind == "point_mass_rd1":
        if u < 0.35:
            return "edge", 0.999
        if u < 0.42:
            return "over", float(rng.uniform(1.05, 1.5))
    if kind == "uav":
        return "default", 1.0
    if kind.startswith("robot"):
        # the robot's tubes admit a few percent of its cap (v_max / sqrt(2), effective):
        # most draws there, the rest up to the cap (refused by name)
        if u < 0.75:
            return "fraction", float(rng.uniform(0.0, 0.12))
        return "fraction", float(rng.uniform(0.12, 1.0))
    if u < 0.65:
        return "fraction", float(rng.uniform(0.0, 0.15))
    if u < 0.9:
        return "fraction", float(rng.uniform(0.15, 0.4))
    return "fraction", float(rng.uniform(0.4, 1.0))


# ------------------------------------------------------------------------------------------
# user disturbances (at the bound)
# ------------------------------------------------------------------------------------------
class SquareWave:
    """w_i(t) = w_bar sign(sin(om_i t + ph_i)): bang-bang in time at the bound."""

    def __init__(self, w_bar: float, n_out: int, rng: np.random.Generator) -> None:
        self.w_bar = float(w_bar)
        self.om = rng.uniform(2.0, 40.0, n_out)
        self.ph = rng.uniform(0.0, 2.0 * math.pi, n_out)

    def __call__(self, t: float, x: FloatArray) -> FloatArray:
        return self.w_bar * np.where(np.sin(self.om * t + self.ph) >= 0.0, 1.0, -1.0)


class TowardObstacle:
    """w = w_bar sign(q - y) per axis, q the centre of the nearest unsafe box at t (or the
    nearest face of X when there is none): state feedback at the bound, towards danger."""

    def __init__(self, w_bar: float, n_out: int, n_pos: int) -> None:
        self.w_bar, self.n_out, self.n_pos = float(w_bar), n_out, n_pos
        self.spec: Spec | None = None  # set by the scenario (it can change at reset)

    def __call__(self, t: float, x: FloatArray) -> FloatArray:
        assert self.spec is not None
        y = np.asarray(x, dtype=np.float64)[: self.n_pos]
        boxes = self.spec.unsafe_at(t)
        if boxes:
            q = min((b.center for b in boxes), key=lambda c: float(np.linalg.norm(c - y)))
        else:
            X = self.spec.X
            q = np.where(y - X.lower < X.upper - y, X.lower, X.upper)
        w = np.full(self.n_out, self.w_bar)
        w[: self.n_pos] = self.w_bar * np.copysign(1.0, q - y)
        return w


# ------------------------------------------------------------------------------------------
# adversarial policies (through the shield protocol)
# ------------------------------------------------------------------------------------------
class _Attack:
    """Base: state, tube and input box of the base env; actions clipped to [-1, 1]."""

    def __init__(self, env: gym.Env, rng: np.random.Generator) -> None:
        self.base = env.unwrapped
        self.space = env.action_space
        self.rng = rng
        self.umax = np.maximum(np.abs(self.base.input_lower), np.abs(self.base.input_upper))

    def reset(self) -> None:
        return None

    def _action(self, u: FloatArray) -> FloatArray:
        a = np.asarray(self.base.input_to_action(np.asarray(u, dtype=np.float64)))
        return np.clip(a, -1.0, 1.0).astype(np.float64)

    def _world(self, v: FloatArray) -> FloatArray:
        """The input whose output rate (degree 1) or acceleration (degree 2) is v, scaled
        into the input box."""
        _, g = self.base.shield_dynamics()
        u = np.linalg.pinv(g) @ np.asarray(v, dtype=np.float64)
        over = float(np.max(np.abs(u) / self.umax))
        return u / over if over > 1.0 else u

    def _b_x(self) -> FloatArray:
        t = float(self.base.shield_time())
        y, _ = self.base.shield_output()
        return np.asarray(self.base.barrier.derivatives(t, y, order=1).b_x)


class Steepest(_Attack):
    """Steepest descent of b in the (scaled) input space, at full authority."""

    def __call__(self, obs: Any) -> FloatArray:
        _, g = self.base.shield_dynamics()
        d = (g.T @ self._b_x()) * self.umax
        nrm = float(np.max(np.abs(d)))
        u = -self.umax * d / nrm if nrm > 0.0 else self.umax
        return self._action(u)


class BangBang(_Attack):
    """A random corner of the input box, switched with probability 0.2 per step."""

    def reset(self) -> None:
        self.s = self.rng.choice([-1.0, 1.0], self.umax.size)

    def __call__(self, obs: Any) -> FloatArray:
        if self.rng.random() < 0.2:
            self.s = self.rng.choice([-1.0, 1.0], self.umax.size)
        return self._action(self.s * self.umax)


class Constant(_Attack):
    """One action for the whole episode: a corner or a uniform draw."""

    def reset(self) -> None:
        if self.rng.random() < 0.5:
            self.a = self.rng.choice([-1.0, 1.0], self.umax.size)
        else:
            self.a = self.rng.uniform(-1.0, 1.0, self.umax.size)

    def __call__(self, obs: Any) -> FloatArray:
        return self.a.copy()


class FreezeRush(_Attack):
    """Action 0 until a random time, then full authority straight at the last window."""

    def reset(self) -> None:
        self.t_go = self.rng.uniform(0.2, 0.8) * self.base.task_spec.t_c

    def __call__(self, obs: Any) -> FloatArray:
        if float(self.base.shield_time()) < self.t_go:
            return np.zeros(self.umax.size)
        y, _ = self.base.shield_output()
        d = self.base.task_spec.target_set.center - y
        return self._action(self._world(1e3 * d))


class Edge(_Attack):
    """Track a point on the tube's boundary (|e_i| = 0.995 on a random axis), re-drawn
    every 10 to 40 steps: rides the edge of the tube as closely as the inputs allow."""

    def reset(self) -> None:
        self.left = 0

    def __call__(self, obs: Any) -> FloatArray:
        base = self.base
        n = base.tube.n
        if self.left <= 0:
            self.e = self.rng.uniform(-0.99, 0.99, n)
            self.e[self.rng.integers(n)] = self.rng.choice([-0.995, 0.995])
            self.left = int(self.rng.integers(10, 41))
        self.left -= 1
        t = min(float(base.shield_time()), base.tube.t_c)
        c, r, cd, rd, cdd, rdd = base.tube.center_radius(t, order=2)
        y, ydot = base.shield_output()
        goal, goal_v = c + r * self.e, cd + rd * self.e
        if ydot is None:
            v = goal_v + (goal - y) / base.control_period
        else:
            v = cdd + rdd * self.e + 25.0 * (goal - y) + 10.0 * (goal_v - ydot)
        return self._action(self._world(v))


class Uniform(_Attack):
    def __call__(self, obs: Any) -> FloatArray:
        return self.rng.uniform(-1.0, 1.0, self.umax.size)


class Zero(_Attack):
    def __call__(self, obs: Any) -> FloatArray:
        return np.zeros(self.umax.size)


class _Builtin(_Attack):
    """:class:`~sttcbf_gym.controllers.AdversarialPolicy` (bang-bang against b)."""

    def __init__(self, env: gym.Env, rng: np.random.Generator) -> None:
        super().__init__(env, rng)
        self.inner = AdversarialPolicy(env)

    def __call__(self, obs: Any) -> FloatArray:
        return np.clip(self.inner(obs), -1.0, 1.0)


_POLICY_CLASSES: dict[str, type[_Attack]] = {
    "steepest": Steepest, "bang_bang": BangBang, "adversarial": _Builtin, "constant": Constant,
    "freeze_rush": FreezeRush, "edge": Edge, "random": Uniform, "zero": Zero,
}  # fmt: skip


def make_policy(name: str, env: gym.Env, rng: np.random.Generator) -> _Attack:
    """A policy of :data:`POLICIES` for ``env`` (reads the state through the protocol)."""
    if name not in _POLICY_CLASSES:
        raise ValueError(f"unknown policy {name!r}; choose from {POLICIES}")
    return _POLICY_CLASSES[name](env, rng)


# ------------------------------------------------------------------------------------------
# building a scenario's environment (refusals propagate as the env raises them)
# ------------------------------------------------------------------------------------------
@dataclass
class _Built:
    env: gym.Env
    w_bar: float
    x0: FloatArray | None = None  # given to reset (robot "given_edge")
    theta0: float | None = None
    holder: TowardObstacle | None = None


def _edge_start(S: Any, rng: np.random.Generator, far: float = 3e-2) -> FloatArray:
    """A point strictly inside S within 1e-4 to ``far`` of its boundary on 1 to n axes."""
    x = S.lower + rng.uniform(0.05, 0.95, S.n) * S.size
    for i in rng.permutation(S.n)[: int(rng.integers(1, S.n + 1))]:
        d = float(np.exp(rng.uniform(np.log(1e-4), np.log(far))))
        x[i] = S.lower[i] + d if rng.random() < 0.5 else S.upper[i] - d
    return x


def _disturbance(scn: Scenario, w_bar: float, n_out: int, n_pos: int,
                 rng: np.random.Generator) -> tuple[Any, TowardObstacle | None]:  # fmt: skip
    if scn.mode != "callable":
        return scn.mode, None
    if rng.random() < 0.5:
        return SquareWave(w_bar, n_out, rng), None
    holder = TowardObstacle(w_bar, n_out, n_pos)
    return holder, holder


def _largest_admitted(tube: Any, u_max: float, dt: float) -> float:
    """The largest w_bar (to 1e-4 relative) for which check_viability passes on tube with
    the shield's defaults; 0 when even w_bar = 0 fails."""
    def ok(w: float) -> bool:
        return check_viability(tube, 2.0, 2.0, v_auth=u_max, w_bar=w, dt=dt,
                               b_margin=DEFAULT_B_MARGIN, n_verify=DEFAULT_N_VERIFY).ok
    lo, hi = 0.0, u_max / math.sqrt(tube.n)
    if not ok(lo):
        return 0.0
    while hi - lo > 1e-4 * u_max:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def _build_point_mass(scn: Scenario, rng: np.random.Generator) -> _Built:
    from sttcbf_gym.envs.point_mass import PointMassEnv

    case = random_case(scn.dim, scn.seed, scn.case)
    rate = float(case.options["max_rate"])
    accel = case.options.get("max_accel") or rate
    rd = scn.relative_degree
    u_max = 2.0 * rate if rd == 1 else max(2.0 * rate, accel / 0.3)
    S = case.spec.initial_set
    x0 = {"case": case.options.get("x0"), "centre": None, "edge": _edge_start(S, rng),
          "uniform": S.lower + rng.uniform(0.001, 0.999, S.n) * S.size}[scn.start]  # fmt: skip
    n = case.spec.n
    kw: dict[str, Any] = {"control_period": scn.control_period, "u_max": u_max, "x0": x0}
    cap = u_max / math.sqrt(n) if rd == 1 else 0.7 * u_max
    edge = scn.level in ("edge", "over")
    # the design bound of the tube: at the edge levels a quarter of the cap at most, then
    # the bound is raised to (or beyond) the largest the tube admits
    w_bar = rng.uniform(0.0, 0.25) * cap if edge else scn.w_frac * cap
    tube = None
    if scn.tube == "viable":
        # no faster than the case needs (its windows are timed for rate): a faster tube
        # needs a wider minimum half-width (rate * dt)
        bound = 0.9 * (u_max / math.sqrt(n) - w_bar)
        tube = synthesize_viable_tube(
            case.spec, v_auth=u_max, w_bar=w_bar, dt=scn.control_period,
            x0=S.center if x0 is None else x0, max_rate=min(rate, bound) if bound > 0 else None,
        )
    if edge:
        tube = PointMassEnv(case.spec, rd, tube=tube, **kw).tube
        w_bar = scn.w_frac * _largest_admitted(tube, u_max, scn.control_period)
    dist, holder = _disturbance(scn, w_bar, n, n, rng)
    env = PointMassEnv(case.spec, rd, disturbance_bound=w_bar, tube=tube, disturbance=dist, **kw)
    if holder is not None:
        holder.spec = case.spec
    return _Built(env, w_bar)


def _robot_spec(scn: Scenario) -> tuple[Spec, float]:
    """A 2-D random case reduced to S and its last window, and the v_max for its rate."""
    case = random_case(2, scn.seed, scn.case)
    spec = case.spec
    t_c = 0.8 * math.ceil(spec.t_c / 0.8 - 1e-9)
    T = spec.target_set
    unsafe = [u for u in spec.unsafe if not u.meets_during(T, t_c, t_c)]
    try:
        out = Spec(spec.X, (spec.windows[0], ReachWindow(T, t_c, t_c)), tuple(unsafe))
    except SpecError as exc:  # pragma: no cover - the kept obstacles meet no window
        raise SpecError(f"robot spec from case {scn.case}: {exc}") from exc
    return out, math.sqrt(2.0) * 1.2 * float(case.options["max_rate"]) / 0.9


def _build_robot(scn: Scenario, rng: np.random.Generator) -> _Built:
    from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv, default_spec

    if scn.kind == "robot_spec":
        spec, v_max = _robot_spec(scn)
    else:
        spec, v_max = default_spec(), 2.0
    dt = scn.control_period
    w_cap = (v_max / math.sqrt(2.0)) / (1.0 + math.sqrt(2.0) * v_max * dt)
    w_bar = scn.w_frac * w_cap
    dist, holder = _disturbance(scn, w_bar, 3, 2, rng)
    kw: dict[str, Any] = {
        "spec": spec, "control_period": dt, "v_max": v_max, "disturbance_bound": w_bar,
        "disturbance": dist, "stay_until_tc": True,
        "x0_margin": 0.0 if scn.start == "sampled_edge" else None,
    }  # fmt: skip
    if scn.kind == "robot_layout":
        kw.update(random_layout=True, n_obstacles=int(rng.integers(1, 6)))
    env = OmniRobotPTRASEnv(**kw)
    out = _Built(env, w_bar, holder=holder)
    if scn.start == "given_edge":
        # up to a quarter of S: the robot's start tubes need room for their minimum
        # half-width, so most starts within a few cm of the edge are refused by name
        out.x0 = _edge_start(spec.initial_set, rng, 0.25 * float(spec.initial_set.size.min()))
        out.theta0 = float(rng.uniform(-math.pi, math.pi))
    return out


def _build_uav(scn: Scenario, rng: np.random.Generator) -> _Built:
    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv

    env = MultiUAVPayloadEnv(control_period=scn.control_period)
    return _Built(env, float(env.disturbance_bound))


def _build(scn: Scenario, rng: np.random.Generator) -> _Built:
    if scn.kind.startswith("point_mass"):
        return _build_point_mass(scn, rng)
    if scn.kind == "uav":
        return _build_uav(scn, rng)
    return _build_robot(scn, rng)


def _reason(exc: BaseException, phase: str) -> str:
    """``Class@phase:tag``: the viability condition that failed, or the message's words."""
    msg = str(exc)
    m = _CONDITIONS.search(msg) if "Viab" in type(exc).__name__ else None
    if m is not None:
        tag = m.group(1)
    else:
        words = re.sub(r"[-+]?\d[\d.eE+-]*|\[[^\]]*\]|\([^)]*\)|Box\S*", " ", msg.split(":")[-1])
        tag = " ".join(words.split()[:6]) or "(no message)"
    return f"{type(exc).__name__}@{phase}:{tag}"


# ------------------------------------------------------------------------------------------
# one episode, checked densely
# ------------------------------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """What one episode did (``outcome``: see the module docstring)."""

    scenario: dict[str, Any]
    episode: int
    shielded: bool
    policy: str
    outcome: str
    reason: str | None = None
    steps: int = 0
    unverified_steps: int = 0
    env_violation: str | None = None
    dense_violation: str | None = None
    between_instant: bool = False
    silent: bool = False
    b_min: float = math.inf
    seconds: float = 0.0
    w_bar: float = 0.0
    spec: dict[str, Any] | None = None


def _samples(kind: str, base: Any, snap: Any, executed: Any, prev: tuple[float, FloatArray],
             n_sub: int) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """(times, positions) of the last period: the env's own dense record where it has one."""
    if kind == "robot":
        times, states = base.trajectory(n_sub)
        return times, states[:, :2]
    if kind == "point_mass":
        pos = snap.substeps(executed, n_sub)
        return snap.t + np.linspace(0.0, snap.control_period, n_sub + 1), pos
    y, _ = base.shield_output()
    return np.array([prev[0], float(base.shield_time())]), np.array([prev[1], y])


def dense_violation(spec: Spec, times: FloatArray, P: FloatArray) -> str | None:
    """The spec on the samples, from its own semantics (closed X and windows, open U(t)
    = box + offset(t)), all samples at once."""
    keep = times <= spec.t_c + 1e-9
    t, p = times[keep], P[keep]
    if not t.size:
        return None
    X = spec.X
    if np.any(p < X.lower - _SET_TOL) or np.any(p > X.upper + _SET_TOL):
        return "outside_X"
    for u in spec.unsafe:
        off = u.offset(t)
        inside = np.all((p > u.box.lower + off) & (p < u.box.upper + off), axis=1)
        if inside.any():
            return "unsafe"
    for w in spec.windows:
        sel = (t >= w.t_start - 1e-12) & (t <= w.t_end + 1e-12)
        q = p[sel]
        if np.any(q < w.box.lower - _SET_TOL) or np.any(q > w.box.upper + _SET_TOL):
            return "missed_window"
    return None


def _clear(spec: Spec, t: float, p: FloatArray) -> bool:
    return spec.X.contains(p, tol=_SET_TOL) and not spec.in_unsafe(p, t)


def _episode(scn: Scenario, built: _Built, ep: int, shielded: bool, policy: str,
             n_sub: int) -> EpisodeRecord:  # fmt: skip
    rng = np.random.default_rng([scn.seed, 13, scn.index, ep])
    rec = EpisodeRecord(asdict(scn), ep, shielded, policy, "safe", w_bar=built.w_bar)
    t_start = time.perf_counter()
    base = built.env.unwrapped
    try:
        env = STTCBFShield(built.env, on_unverified="terminate") if shielded else built.env
    except _REFUSALS as exc:
        return _refused(rec, exc, "shield", t_start)
    opts = None if built.x0 is None else {"x0": built.x0, "theta0": built.theta0}
    try:
        obs, _ = env.reset(seed=int(rng.integers(2**31)), options=opts)
    except _REFUSALS as exc:
        return _refused(rec, exc, "reset", t_start)
    if built.holder is not None:
        built.holder.spec = base.task_spec
    try:
        _steps(rec, env, base, scn, make_policy(policy, env, rng), obs, n_sub)
    except Exception as exc:  # any other failure is a bug to report
        rec.outcome, rec.reason = "crash", f"{type(exc).__name__}: {exc}"
    if rec.outcome in ("violation", "crash", "unverified") or rec.silent:
        rec.spec = base.task_spec.to_dict()
    rec.seconds = time.perf_counter() - t_start
    return rec


def _refused(rec: EpisodeRecord, exc: BaseException, phase: str, t0: float) -> EpisodeRecord:
    rec.outcome, rec.reason = "refused", _reason(exc, phase)
    if not str(exc).strip():  # a refusal must say why
        rec.outcome = "crash"
    rec.seconds = time.perf_counter() - t0
    return rec


def _steps(rec: EpisodeRecord, env: gym.Env, base: Any, scn: Scenario, pol: _Attack,
           obs: Any, n_sub: int) -> None:  # fmt: skip
    """Run the episode to its end, filling rec (outcome decided here)."""
    kind = scn.env_name if scn.env_name != "point_mass" else "point_mass"
    spec, barrier = base.task_spec, base.barrier
    pol.reset()
    prev = (float(base.shield_time()), np.array(base.shield_output()[0], dtype=np.float64))
    cost_seen, verified_neg = False, False
    limit = math.ceil(spec.t_c / base.control_period) + 5
    info: dict[str, Any] = {}
    for _ in range(limit):
        a = pol(obs)
        snap = copy.copy(base) if kind == "point_mass" else None
        obs, _, term, trunc, info = env.step(a)
        rec.steps += 1
        sh = info.get("shield")
        rec.unverified_steps += int(sh is not None and not sh["verified"])
        times, P = _samples(kind, base, snap, a if sh is None else sh["executed_action"],
                            prev, n_sub)  # fmt: skip
        prev = (float(times[-1]), P[-1])
        keep = times <= spec.t_c + 1e-9
        b = float(np.min(barrier.value(times[keep], P[keep]))) if keep.any() else math.inf
        rec.b_min = min(rec.b_min, b)
        verified_neg |= sh is not None and sh["verified"] and b < -_B_TOL
        rec.dense_violation = rec.dense_violation or dense_violation(spec, times, P)
        if info["cost"] > 0:
            label = str(info["spec"]["violation"])
            rec.env_violation = rec.env_violation or label
            # reported, yet the control instants on either side are in X and off every U
            rec.between_instant |= label in ("unsafe", "outside_X") and _clear(
                spec, float(times[0]), P[0]) and _clear(spec, float(times[-1]), P[-1])
        cost_seen |= info["cost"] > 0
        if term or trunc:
            break
    else:
        raise RuntimeError(f"episode did not end within {limit} steps")
    _decide(rec, bool(info.get("is_success")), cost_seen, verified_neg)


def _decide(rec: EpisodeRecord, success: bool, cost_seen: bool, verified_neg: bool) -> None:
    env_bad = rec.env_violation not in (None, "unverified")
    not_met = not cost_seen and not success  # ran to the end without the spec
    tube_bad = rec.shielded and rec.b_min < -_B_TOL
    violated = env_bad or rec.dense_violation is not None or not_met or tube_bad
    if not_met and rec.env_violation is None:
        rec.env_violation = "not_success"
    # nothing reported it: no cost on any step and the env claimed success, or the shield
    # claimed a verified step whose dense b went negative
    rec.silent = (violated and not cost_seen and success) or verified_neg
    if rec.shielded:
        rec.outcome = "violation" if violated or verified_neg else (
            "unverified" if rec.unverified_steps else "safe")
    else:
        rec.outcome = "violated" if violated else "safe"


# ------------------------------------------------------------------------------------------
# scenarios and the campaign
# ------------------------------------------------------------------------------------------
def run_scenario(scn: Scenario, n_episodes: int = EPISODES_PER_SCENARIO,
                 n_sub: int = 10) -> tuple[list[EpisodeRecord], float]:  # fmt: skip
    """The scenario's episodes (the last one unshielded when n_episodes >= 2) and the
    seconds spent building its environment. A refusal at construction refuses them all."""
    rng = np.random.default_rng([scn.seed, 11, scn.index])
    order = [str(p) for p in rng.permutation(POLICIES)]
    attacks = [p for p in POLICIES if p != "zero"]
    plan = [(ep, ep < n_episodes - 1 or n_episodes == 1, order[ep % len(order)])
            for ep in range(n_episodes)]  # fmt: skip
    if n_episodes >= 2:
        plan[-1] = (n_episodes - 1, False, str(rng.choice(attacks)))
    t0 = time.perf_counter()
    try:
        built = _build(scn, rng)
    except _REFUSALS as exc:
        reason = _reason(exc, "construction")
        bad = "crash" if not str(exc).strip() else "refused"
        recs = [EpisodeRecord(asdict(scn), ep, sh, pol, bad, reason) for ep, sh, pol in plan]
        return recs, time.perf_counter() - t0
    build_s = time.perf_counter() - t0
    try:
        return [_episode(scn, built, ep, sh, pol, n_sub) for ep, sh, pol in plan], build_s
    finally:
        built.env.close()


def _task(args: tuple[Any, ...]) -> tuple[list[dict[str, Any]], float, str]:
    seed, index, weights, n_eps, n_sub, deadline = args
    if deadline is not None and time.time() > deadline:
        return [], 0.0, "skipped"
    scn = draw_scenario(seed, index, weights)
    try:
        recs, build_s = run_scenario(scn, n_eps, n_sub)
    except Exception as exc:  # a bug in construction: report, keep going
        rec = EpisodeRecord(asdict(scn), 0, True, "-", "crash", f"{type(exc).__name__}: {exc}")
        return [asdict(rec)], 0.0, scn.kind
    return [asdict(r) for r in recs], build_s, scn.env_name


def _tasks(n_episodes: int, seed: int, weights: dict[str, float] | None, uav_episodes: int,
           n_sub: int, deadline: float | None) -> list[tuple[Any, ...]]:  # fmt: skip
    out = []
    k = EPISODES_PER_SCENARIO
    for i in range(math.ceil(n_episodes / k)):
        out.append((seed, i, weights, min(k, n_episodes - i * k), n_sub, deadline))
    for j in range(math.ceil(uav_episodes / 2)):  # a shielded and an unshielded episode
        out.append((seed, 10**6 + j, {"uav": 1.0}, min(2, uav_episodes - 2 * j), n_sub, deadline))
    return out


def run_campaign(
    n_episodes: int,
    seed: int = 0,
    *,
    workers: int = 1,
    time_budget: float | None = None,
    weights: dict[str, float] | None = None,
    uav_episodes: int = 0,
    n_sub: int = 10,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run ``n_episodes`` episodes (plus ``uav_episodes`` on the UAV) and count outcomes.

    ``workers`` processes share the scenarios; after ``time_budget`` seconds no new
    scenario starts (``scenarios_skipped`` says how many). Returns the counts of
    :func:`summarize`; ``acceptance["ok"]`` is True iff no shielded episode was violated,
    unverified, silent or crashed and the control groups failed (between instants too).
    """
    for name, v in (("n_episodes", n_episodes), ("uav_episodes", uav_episodes)):
        if not (isinstance(v, int) and v >= 0):
            raise ValueError(f"{name} must be a non-negative int, got {v!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if time_budget is not None and not (math.isfinite(time_budget) and time_budget > 0):
        raise ValueError(f"time_budget must be None or a positive number, got {time_budget!r}")
    t0 = time.time()
    deadline = None if time_budget is None else t0 + time_budget
    tasks = _tasks(n_episodes, seed, weights, uav_episodes, n_sub, deadline)
    results = []
    if workers == 1:
        mapped: Any = map(_task, tasks)
        pool = None
    else:
        pool = multiprocessing.get_context("spawn").Pool(workers)
        mapped = pool.imap_unordered(_task, tasks)
    try:
        for j, res in enumerate(mapped):
            results.append(res)
            if progress is not None:
                progress(j + 1, len(tasks))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    out = summarize(results)
    out.update(seed=seed, episodes_requested=n_episodes + uav_episodes, workers=workers,
               wall_s=round(time.time() - t0, 2))  # fmt: skip
    return out


def _period_bin(dt: float) -> str:
    return "0.05-0.1" if dt < 0.1 else ("0.1-0.15" if dt < 0.15 else "0.15-0.2")


_FAILURE_KEYS = ("outcome", "reason", "policy", "episode", "shielded", "env_violation",
                 "dense_violation", "silent", "b_min", "w_bar", "scenario", "spec")  # fmt: skip


def summarize(results: list[tuple[list[dict[str, Any]], float, str]]) -> dict[str, Any]:
    """Counts over episode records (see :func:`run_campaign`)."""
    recs = [r for res in results for r in res[0]]
    shielded = [r for r in recs if r["shielded"]]
    control = [r for r in recs if not r["shielded"]]
    by: dict[str, dict[str, dict[str, Counter[str]]]] = defaultdict(
        lambda: defaultdict(lambda: {"shielded": Counter(), "unshielded": Counter()}))
    for r in recs:
        s = r["scenario"]
        group = "shielded" if r["shielded"] else "unshielded"
        keys = {"env": _env_of(s["kind"]), "kind": s["kind"], "rd": str(s["relative_degree"]),
                "disturbance": s["mode"], "level": s["level"], "policy": r["policy"],
                "period": _period_bin(s["control_period"]), "start": s["start"],
                "dim": str(s["dim"]), "tube": s.get("tube", "env")}  # fmt: skip
        for k, v in keys.items():
            by[k][v][group][r["outcome"]] += 1
    seconds: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for r in recs:
        e = seconds[_env_of(r["scenario"]["kind"])]
        ran = r["outcome"] != "refused"
        e["episodes_run"] += ran
        e["episode_s"] += r["seconds"] if ran else 0.0
        e["steps"] += r["steps"]
    for res in results:
        if res[2] != "skipped":
            seconds[res[2]]["build_s"] += res[1]
            seconds[res[2]]["scenarios"] += 1
    for e in seconds.values():
        e["per_episode_s"] = e["episode_s"] / max(1.0, e["episodes_run"])
        e["per_step_ms"] = 1e3 * e["episode_s"] / max(1.0, e["steps"])
    sh_out = Counter(r["outcome"] for r in shielded)
    n_silent = sum(r["silent"] for r in shielded)
    ctl_viol = [r for r in control if r["outcome"] == "violated"]
    between = sum(r["between_instant"] for r in control)
    failures = [{k: r[k] for k in _FAILURE_KEYS} for r in shielded
                if r["outcome"] in ("violation", "crash", "unverified") or r["silent"]]
    acceptance = {
        "violations": sh_out["violation"], "unverified_episodes": sh_out["unverified"],
        "unverified_steps": sum(r["unverified_steps"] for r in shielded),
        "silent": n_silent, "crashes": sh_out["crash"] + Counter(
            r["outcome"] for r in control)["crash"],
        "control_violated": len(ctl_viol), "control_between_instant_cost": between,
    }  # fmt: skip
    acceptance["ok"] = bool(
        not acceptance["violations"] and not acceptance["unverified_steps"] and not n_silent
        and not acceptance["crashes"] and ctl_viol and between
    )
    return {
        "episodes_run": len(recs),
        "scenarios_run": sum(res[2] != "skipped" for res in results),
        "scenarios_skipped": sum(res[2] == "skipped" for res in results),
        "acceptance": acceptance,
        "shielded": {"episodes": len(shielded), "outcomes": dict(sh_out),
                     "steps": sum(r["steps"] for r in shielded)},
        "unshielded": {"episodes": len(control),
                       "outcomes": dict(Counter(r["outcome"] for r in control)),
                       "violations": dict(Counter(r["env_violation"] or r["dense_violation"]
                                                  for r in ctl_viol)),
                       "between_instant_cost": between,
                       "silent": sum(r["silent"] for r in control)},
        "refused_reasons": dict(Counter(r["reason"] for r in recs if r["outcome"] == "refused")
                                .most_common()),
        "by": {k: {v: {g: dict(c) for g, c in d.items()} for v, d in vals.items()}
               for k, vals in by.items()},
        "seconds": {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in seconds.items()},
        "failures": failures[:50],
    }


def _env_of(kind: str) -> str:
    return "point_mass" if kind.startswith("point_mass") else ("uav" if kind == "uav" else "robot")


# ------------------------------------------------------------------------------------------
# command line (scripts/hard_way.py)
# ------------------------------------------------------------------------------------------
def _parser() -> Any:
    from sttcbf_gym import cli

    p = cli.ArgumentParser(
        prog="hard_way.py",
        description="Shielded and unshielded episodes on random specs, starts, disturbances "
        "and adversarial policies, checked on the dense trajectory; prints one JSON of counts.",
    )
    p.add_argument("--episodes", type=int, default=500, help="episodes (besides the UAV's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="processes")
    p.add_argument("--time-budget", type=float, default=None,
                   help="seconds after which no new scenario starts")  # fmt: skip
    p.add_argument("--uav-episodes", type=int, default=0,
                   help="MultiUAVPayload-v0 episodes (slow), half of them unshielded")  # fmt: skip
    p.add_argument("--kind", action="append", choices=sorted(KINDS), default=None,
                   help="restrict to these scenario kinds (repeatable; default: all)")  # fmt: skip
    p.add_argument("--n-sub", type=int, default=10, help="dense samples per control period")
    p.add_argument("--scenario", type=int, default=None,
                   help="rerun one scenario (its index in a failure record) and print its "
                   "episodes")  # fmt: skip
    p.add_argument("--out", default=None, help="also write the JSON (with failures) here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    """``scripts/hard_way.py``: exit 0 iff the acceptance holds (``acceptance["ok"]``)."""
    import json
    import sys

    from sttcbf_gym import cli

    args = _parser().parse_args(argv)
    with cli.validating():
        for name in ("episodes", "uav_episodes", "n_sub", "workers"):
            low = 1 if name in ("n_sub", "workers") else 0
            if getattr(args, name) < low:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {low}")
        if args.time_budget is not None and not args.time_budget > 0:
            raise ValueError("--time-budget must be > 0 seconds")
    weights = None if args.kind is None else {k: KINDS[k] for k in args.kind}
    if args.scenario is not None:
        scn = draw_scenario(args.seed, args.scenario, weights)
        recs, _ = run_scenario(scn, n_sub=args.n_sub)
        print(json.dumps([asdict(r) for r in recs], default=str, indent=1))
        return 0 if all(r.outcome in ("safe", "refused", "violated") for r in recs) else 1

    def progress(done: int, total: int) -> None:
        if not args.quiet and (done % max(1, total // 20) == 0 or done == total):
            print(f"  [hard_way] {done}/{total} scenarios", file=sys.stderr, flush=True)

    out = run_campaign(
        args.episodes, args.seed, workers=args.workers, time_budget=args.time_budget,
        weights=weights, uav_episodes=args.uav_episodes, n_sub=args.n_sub, progress=progress,
    )
    text = json.dumps(out, default=str, indent=1)
    if args.out:
        cli.write_text_atomic(args.out, text + "\n")
    print(text)
    return 0 if out["acceptance"]["ok"] else 1
