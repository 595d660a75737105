"""A point mass in R^n (single or double integrator) under a timed reach-avoid-stay spec.

It is the smallest environment that implements the shield protocol, for tests and as a
template for new environments: the relative-degree-2 variant is the double-integrator model
the multi-UAV payload is feedback-linearized to.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from sttcbf_gym import plants
from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.disturbance import (
    DisturbanceFn,
    check_disturbance_mode,
    checked_user_disturbance,
    hold_times,
    worst_case,
)
from sttcbf_gym.envs.motion_check import MotionCheck, check_motion
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube
from sttcbf_gym.validation import check_keys, strict_keywords

__all__ = ["PointMassEnv"]

FloatArray = NDArray[np.float64]
# fraction of max b that a start must reach: the level synthesize_tube guarantees for its x0
_INITIAL_BARRIER = 0.25
# largest frequency of the random disturbance (rad/s): |w_i_dot| <= it * w_bar
_MAX_OMEGA = 3.0


class PointMassEnv(gym.Env):
    """Point mass y in R^n: y_dot = u + w (relative degree 1) or y_ddot = u + w (degree 2).

    ## Action space
    ``Box(-1, 1, (n,), float32)`` scaled to ``[-u_max, u_max]^n`` (m/s or m/s^2).

    ## Observation space
    ``Box(-inf, inf)`` float32: position, velocity (degree 2 only), t / t_c.

    ## Disturbance (``disturbance``, bound ``disturbance_bound`` = w_bar per axis)
    * ``"random"`` (default): w_i(t) = w_bar sin(om_i t + ph_i), om_i ~ U[0.5, 3],
      ph_i ~ U[0, 2 pi) drawn at reset.
    * ``"worst"``: w = -w_bar sign(db/dy) per axis on the env's barrier (pushes y out of the
      tube at full strength), held over :data:`sttcbf_gym.disturbance.HOLD_STEPS` sub-steps.
    * a callable ``w(t, state)`` (state = y, or (y, y_dot) at degree 2) returning n values
      with |w_i| <= w_bar (else ``ValueError``), held the same way.

    ## Starting state
    x0 = ``reset(options={"x0": ...})``, else the constructor's ``x0``, else the centre of S.
    Every start is validated: finite, of length n, in X and strictly inside S, and
    b(0, x0) >= ``x0_barrier_threshold`` = 0.25 (1 - ln(n) / a1) on the episode's tube. The
    env's own tube (no ``tube=`` given) is synthesized for the start (x0-aware); a start whose
    b(0, x0) is below the threshold on the current tube gets a tube synthesized for it at
    reset (cached per start). With a ``tube=`` given, such a start is a ``ValueError``, as
    is a start no certified tube can begin at. The velocity starts at 0.

    ## Spec checks (the continuous trajectory)
    Every step checks the whole motion over the period (:mod:`sttcbf_gym.envs.motion_check`:
    exact positions from the closed form, bisection with the speed bound
    |y_dot_i| <= |u_i| + w_bar (degree 1) or |v_i(t_k)| + dt (|u_i| + w_bar) (degree 2) and
    the acceleration bound 3 w_bar (degree 1, random disturbance) or |u_i| + w_bar (degree 2)):
    leaving X, entering an unsafe box (at the same time) and being outside a reach window
    at any time of its interval.

    ## Rewards and episode end
    Reward 0 every step (this environment exists for the shield, not for learning).
    Terminated when y leaves X or enters an unsafe box during the step; a missed window is a
    violation that does not end the episode; truncated at t_c.
    ``info``: ``cost`` (1.0 on a step with a violation), ``t``, ``is_success`` (True on the
    step that reaches t_c iff the spec holds on the whole continuous trajectory: every window
    met during its interval, never unsafe, never outside X) and ``spec``: ``violated`` (any
    violation so far), ``violation`` (this step's: None, "outside_X", "unsafe" or
    "missed_window"), ``missed_windows`` (indices so far), ``resolved`` (False when this
    step's verdict is the conservative one of the motion check) and ``b`` (b(t, y)).
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium convention

    relative_degree: int
    tube: Tube | None = None

    @strict_keywords
    def __init__(
        self,
        spec: Spec,
        relative_degree: int = 1,
        control_period: float = 0.05,
        u_max: float = 2.0,
        disturbance_bound: float = 0.0,
        tube: Tube | None = None,
        x0: FloatArray | None = None,
        disturbance: str | DisturbanceFn = "random",
    ) -> None:
        if relative_degree not in (1, 2):
            raise ValueError(f"relative_degree must be 1 or 2, got {relative_degree!r}")
        for name, v in (("control_period", control_period), ("u_max", u_max)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")
        if not (math.isfinite(disturbance_bound) and disturbance_bound >= 0):
            raise ValueError(
                f"disturbance_bound must be finite and >= 0, got {disturbance_bound!r}"
            )
        if tube is not None and (not isinstance(tube, Tube) or tube.spec != spec):
            raise ValueError("tube must be a Tube synthesized for this env's spec")
        self.task_spec = spec
        self.n = spec.n
        self.relative_degree = relative_degree
        self.control_period = float(control_period)
        self.u_max = float(u_max)
        #: the plant the shield sees (sttcbf_gym.plants)
        self.plant = (plants.integrator(self.n, self.u_max) if relative_degree == 1
                      else plants.double_integrator(self.n))  # fmt: skip
        self.disturbance_bound = float(disturbance_bound)
        self.disturbance_mode = check_disturbance_mode(disturbance)
        self.input_lower = np.full(self.n, -self.u_max)
        self.input_upper = np.full(self.n, self.u_max)
        self.action_space = spaces.Box(-1.0, 1.0, (self.n,), dtype=np.float32)
        dim = self.n * relative_degree + 1
        self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
        self.a1 = self.a2 = 2.0
        self.x0_barrier_threshold = _INITIAL_BARRIER * (1.0 - math.log(self.n) / self.a1)
        self._fixed_tube = tube is not None
        self._x0 = None if x0 is None else self._check_start(x0, "x0")
        start = self._x0 if self._x0 is not None else spec.initial_set.center
        self._tubes: dict[tuple[float, ...], Tube] = {}
        if tube is None:
            tube = self._tube_for(start, "x0" if x0 is not None else "the centre of S")
        self._set_tube(tube)
        self.t = 0.0
        self.y = np.zeros(self.n)
        self.v = np.zeros(self.n)
        self._ready = False

    # -- starts and tubes ---------------------------------------------------------------------
    def _set_tube(self, tube: Tube) -> None:
        self.tube = tube
        self.barrier = STTBarrier(tube, self.a1, self.a2)

    def _check_start(self, x0: Any, name: str) -> FloatArray:
        try:
            arr = np.array(x0, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a numeric vector, got {x0!r}") from None
        if arr.shape != (self.n,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be a finite vector of length {self.n}, got {x0!r}")
        spec = self.task_spec
        if not spec.X.contains(arr):
            raise ValueError(f"{name} = {arr.tolist()} is outside the state space X {spec.X!r}")
        S = spec.initial_set
        if not (np.all(arr > S.lower) and np.all(arr < S.upper)):
            raise ValueError(
                f"{name} = {arr.tolist()} is not strictly inside the initial set {S!r}"
            )
        return arr

    def _tube_for(self, x0: FloatArray, what: str) -> Tube:
        """The env's own tube for the start x0 (synthesized once per start)."""
        key = tuple(x0.tolist())
        if key not in self._tubes:
            kw: dict[str, Any] = {"max_rate": 0.5 * self.u_max}
            if self.relative_degree == 2:
                kw["max_accel"] = 0.3 * self.u_max
            try:
                tube = synthesize_tube(
                    self.task_spec, x0=x0, a1=self.a1, a2=self.a2,
                    initial_barrier=_INITIAL_BARRIER, **kw,
                )
            except InfeasibleSpecError as exc:
                raise ValueError(
                    f"{what} = {x0.tolist()}: no certified tube starts there with b(0, x0) >= "
                    f"{self.x0_barrier_threshold:.4g} ({exc})"
                ) from exc
            self._tubes[key] = tube
        return self._tubes[key]

    def _start_tube(self, x0: FloatArray, what: str) -> Tube:
        """A tube on which b(0, x0) >= the threshold: the current one or one made for x0."""
        assert self.tube is not None
        b0 = float(STTBarrier(self.tube, self.a1, self.a2).value(0.0, x0))
        if b0 >= self.x0_barrier_threshold:
            return self.tube
        if self._fixed_tube:
            raise ValueError(
                f"{what} = {x0.tolist()} has b(0, x0) = {b0:.4g} < {self.x0_barrier_threshold:.4g}"
                " (x0_barrier_threshold) on the given tube; pass a start inside its C(0) or "
                "let the env synthesize its tube (tube=None)"
            )
        tube = self._tube_for(x0, what)
        b0 = float(STTBarrier(tube, self.a1, self.a2).value(0.0, x0))
        if not b0 >= self.x0_barrier_threshold:  # pragma: no cover - the synthesis guarantees it
            raise ValueError(f"{what} = {x0.tolist()}: synthesized tube has b(0, x0) = {b0:.4g}")
        return tube

    # -- protocol -----------------------------------------------------------------------------
    @property
    def shield_velocity_authority(self) -> float | None:
        """Relative degree 1: every velocity of norm <= u_max is the input itself (in the box,
        a straight line); the shield's viability check uses it. None at degree 2."""
        return self.u_max if self.relative_degree == 1 else None

    def shield_time(self) -> float:
        return self.t

    def shield_output(self) -> tuple[FloatArray, FloatArray | None]:
        return self.y, (self.v if self.relative_degree == 2 else None)

    def shield_state(self) -> tuple[FloatArray, FloatArray]:
        """The plant state row: y (degree 1) or (y, y_dot) (degree 2); no parameters."""
        x = self.y if self.relative_degree == 1 else np.concatenate([self.y, self.v])
        return np.asarray(x, dtype=np.float64), np.zeros(0)

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]:
        return np.zeros(self.n), np.eye(self.n)

    def action_to_input(self, action: FloatArray) -> FloatArray:
        return np.asarray(action, dtype=np.float64) * self.u_max

    def input_to_action(self, u: FloatArray) -> FloatArray:
        return np.asarray(u, dtype=np.float64) / self.u_max

    def shield_predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Nominal output at ``taus`` and the |y_dot| bound (the plant's ``predict``)."""
        return self._predict(u, taus)[:2]

    def shield_accel_bound(self, u: FloatArray) -> FloatArray:
        """Bound on |y_ddot| of the nominal motion over a period (the plant's ``predict``)."""
        return self._predict(u, np.zeros(1))[2]

    def _predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, ...]:
        tau = np.ascontiguousarray(taus, dtype=np.float64).reshape(-1)
        Y, V, A = np.empty((tau.size, self.n)), np.empty(self.n), np.empty(self.n)
        x, p = self.shield_state()
        self.plant.predict(x, p, np.asarray(u, dtype=np.float64), self.control_period, tau,
                           Y, V, A)  # fmt: skip
        return Y, V, A

    # -- disturbance --------------------------------------------------------------------------
    def _w_int(self, t0: float, t1: float) -> FloatArray:
        """int_{t0}^{t1} w of the random disturbance."""
        if not self.disturbance_bound:
            return np.zeros(self.n)
        om = self._om
        ph = self._ph
        return self.disturbance_bound * (np.cos(om * t0 + ph) - np.cos(om * t1 + ph)) / om

    def _w_int2(self, t0: float, t1: float) -> FloatArray:
        """int_{t0}^{t1} int_{t0}^{s} w, for the double integrator's position."""
        if not self.disturbance_bound:
            return np.zeros(self.n)
        om, ph, wb = self._om, self._ph, self.disturbance_bound
        # int_{t0}^{t1} (cos(om t0 + ph) - cos(om s + ph)) / om ds
        return wb * (
            (t1 - t0) * np.cos(om * t0 + ph) / om
            - (np.sin(om * t1 + ph) - np.sin(om * t0 + ph)) / (om * om)
        )

    def _held_w(self, t: float, y: FloatArray, v: FloatArray) -> FloatArray:
        """The held disturbance of the "worst" and callable modes at (t, y, v)."""
        wb = self.disturbance_bound
        if self.disturbance_mode == "worst":
            b_x = self.barrier.derivatives(min(t, self.tube.t_c), y, order=1).b_x
            return worst_case(b_x, wb)
        state = y if self.relative_degree == 1 else np.concatenate([y, v])
        return checked_user_disturbance(self.disturbance_mode, t, state, self.n, wb)  # type: ignore[arg-type]

    def _plan(self, u: FloatArray) -> list[tuple[float, FloatArray, FloatArray, FloatArray]]:
        """Knots (t_j, y_j, v_j, w_j) of the coming period: w_j held on [t_j, t_j+1]."""
        t0, t1 = self.t, self.t + self.control_period
        if abs(t1 - self.task_spec.t_c) <= 1e-9:
            t1 = self.task_spec.t_c  # (the last step ends at t_c exactly: its windows count)
        if self.disturbance_mode == "random":
            return [(t0, self.y, self.v, np.zeros(self.n)), (t1, *self._random_at(u, t1), None)]  # type: ignore[list-item]
        knots = []
        y, v = self.y, self.v
        times = hold_times(t0, t1)
        for ta, tb in itertools.pairwise(times):
            w = self._held_w(ta, y, v)
            knots.append((ta, y, v, w))
            y, v = self._const_motion(y, v, u + w, tb - ta)
        knots.append((t1, y, v, None))
        return knots  # type: ignore[return-value]

    def _const_motion(
        self, y: FloatArray, v: FloatArray, a: FloatArray, tau: float
    ) -> tuple[FloatArray, FloatArray]:
        """Motion over tau under a constant rate (degree 1) or acceleration (degree 2) a."""
        if self.relative_degree == 1:
            return y + tau * a, v
        return y + tau * v + 0.5 * tau * tau * a, v + tau * a

    def _random_at(self, u: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        """(y, v) at t in the coming period under u and the random disturbance."""
        t0, tau = self.t, t - self.t
        if self.relative_degree == 1:
            return self.y + tau * u + self._w_int(t0, t), self.v
        y = self.y + tau * self.v + 0.5 * tau * tau * u + self._w_int2(t0, t)
        return y, self.v + tau * u + self._w_int(t0, t)

    def _position(self, knots: list[Any], u: FloatArray, t: float) -> FloatArray:
        """y(t) in the coming period (closed form on the knots of :meth:`_plan`)."""
        if self.disturbance_mode == "random":
            return self._random_at(u, t)[0]
        j = len(knots) - 2
        while j > 0 and knots[j][0] > t:
            j -= 1
        ta, y, v, w = knots[j]
        return self._const_motion(y, v, u + w, t - ta)[0]

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        check_keys("reset option", options or {}, ("x0",))  # before anything changes
        super().reset(seed=seed)
        if options and options.get("x0") is not None:
            x0, what = self._check_start(options["x0"], "options['x0']"), "options['x0']"
        elif self._x0 is not None:
            x0, what = self._x0.copy(), "x0"
        else:
            x0, what = self.task_spec.initial_set.center.copy(), "the centre of S"
        tube = self._start_tube(x0, what)
        if tube is not self.tube:
            self._set_tube(tube)
        self.y = x0
        self.v = np.zeros(self.n)
        self.t = 0.0
        self._om = self.np_random.uniform(0.5, _MAX_OMEGA, self.n)
        self._ph = self.np_random.uniform(0.0, 2 * np.pi, self.n)
        self._violated = False
        self._missed: set[int] = set()
        self._ready = True
        return self._obs(), {"t": self.t, "b": float(self.barrier.value(0.0, self.y))}

    def _obs(self) -> FloatArray:
        parts = [self.y] + ([self.v] if self.relative_degree == 2 else [])
        return np.concatenate([*parts, [self.t / self.task_spec.t_c]]).astype(np.float32)

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.n,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1 + 1e-6):
            raise ValueError(f"action must be finite, shape ({self.n},), in [-1, 1]; got {a}")
        u = self.action_to_input(a)
        knots = self._plan(u)
        check = self._check_step(u, knots)
        t1, y1, v1, _ = knots[-1]
        self.y, self.v, self.t = y1, v1, t1
        self._missed.update(check.missed)
        violation = None
        if check.outside_X:
            violation = "outside_X"
        elif check.unsafe:
            violation = "unsafe"
        elif check.missed:
            violation = "missed_window"
        self._violated |= violation is not None
        terminal = check.outside_X or check.unsafe
        at_tc = self.t >= self.task_spec.t_c - 1e-9
        if terminal or at_tc:
            self._ready = False
        info = {
            "cost": float(violation is not None),
            "t": self.t,
            "is_success": bool(at_tc and not terminal and not self._violated),
            "spec": {
                "violated": self._violated,
                "violation": violation,
                "missed_windows": sorted(self._missed),
                "resolved": check.resolved,
                "b": float(self.barrier.value(min(self.t, self.tube.t_c), self.y)),
            },
        }
        return self._obs(), 0.0, bool(terminal), bool(at_tc and not terminal), info

    def _check_step(self, u: FloatArray, knots: list[Any]) -> MotionCheck:
        """The spec on the whole motion of the coming period (see the class docstring)."""
        t0, t1 = knots[0][0], knots[-1][0]
        wb = self.disturbance_bound
        if self.relative_degree == 1:
            V = np.abs(u) + wb
            A = np.full(self.n, _MAX_OMEGA * wb)  # y_ddot = w_dot (random mode)
        else:
            V = np.abs(self.v) + self.control_period * (np.abs(u) + wb)
            A = np.abs(u) + wb  # y_ddot = u + w
        spec = self.task_spec
        return check_motion(
            spec.X, spec.unsafe, spec.windows, t0, t1, knots[0][1], knots[-1][1], V,
            position=lambda t: self._position(knots, u, t),
            # a held disturbance jumps (degree 1: y_dot jumps), so no acceleration bound then
            accel_bound=A if (self.relative_degree == 2 or self.disturbance_mode == "random")
            else None,
        )

    def substeps(self, action: Any, n_sub: int) -> FloatArray:
        """Exact outputs at n_sub + 1 instants of the coming period (no state change)."""
        u = self.action_to_input(np.asarray(action, dtype=np.float64))
        knots = self._plan(u)
        taus = np.linspace(0.0, self.control_period, n_sub + 1)
        return np.array([self._position(knots, u, self.t + tau) for tau in taus])
