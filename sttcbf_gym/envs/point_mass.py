"""A point mass in R^n (single or double integrator) under a timed reach-avoid-stay spec.

It is the smallest environment that implements the shield protocol, for tests and as a
template for new environments: the relative-degree-2 variant is the double-integrator model
the multi-UAV payload is feedback-linearized to.

The env is one row of its env model (:mod:`sttcbf_gym.envs.point_mass_model`: dynamics,
disturbances, the between-instant spec check, reset and step outcome, written once);
:class:`~sttcbf_gym.envs.point_mass_vector.PointMassVectorEnv` runs N rows of the same model.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from sttcbf_gym import plants
from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.disturbance import DisturbanceFn
from sttcbf_gym.envs.point_mass_model import (
    HOLD_STEPS,
    VIOLATIONS,
    PointMassModel,
    hold_times_row,
    next_time,
    step_outcome,
)
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube
from sttcbf_gym.validation import check_keys, strict_keywords

__all__ = ["PointMassEnv"]

FloatArray = NDArray[np.float64]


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
    Every step checks the whole motion over the period (:mod:`sttcbf_gym.envs.motion_check`,
    compiled, run by :func:`~sttcbf_gym.envs.point_mass_model.advance_row`: exact positions
    from the closed form, bisection with the speed bound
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

    ## Shield members
    The protocol members below, and ``shield_state() -> (x, p)``: the plant state row x = y
    (degree 1) or (y, y_dot) (degree 2) and the empty parameter row p.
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
        # the env model (sttcbf_gym.envs.point_mass_model): validation, reset, the rows of a step
        self.model = m = PointMassModel(
            spec, relative_degree, control_period, u_max, disturbance_bound, tube, x0,
            disturbance,
        )
        self.task_spec = spec
        self.n = spec.n
        self.relative_degree = m.relative_degree
        self.control_period = m.control_period
        self.u_max = m.u_max
        self.disturbance_bound = m.disturbance_bound
        self.disturbance_mode = m.disturbance_mode
        #: the plant the shield sees (sttcbf_gym.plants)
        self.plant = (plants.integrator(self.n, self.u_max) if self.relative_degree == 1
                      else plants.double_integrator(self.n))  # fmt: skip
        self.input_lower = np.full(self.n, -self.u_max)
        self.input_upper = np.full(self.n, self.u_max)
        self.action_space = m.action_space()
        self.observation_space = m.observation_space()
        self.a1, self.a2 = m.a1, m.a2
        self.x0_barrier_threshold = m.x0_barrier_threshold
        self._set_tube(m.tube)
        self.t = 0.0
        self.y = np.zeros(self.n)
        self.v = np.zeros(self.n)
        self._om = np.ones(self.n)
        self._ph = np.zeros(self.n)
        self._ready = False

    def _set_tube(self, tube: Tube) -> None:
        self.tube = tube
        self.barrier = STTBarrier(tube, self.a1, self.a2)

    # -- protocol -----------------------------------------------------------------------------
    @property
    def shield_velocity_authority(self) -> float | None:
        """Relative degree 1: every velocity of norm <= u_max is the input itself (in the box,
        a straight line); the shield's viability check uses it. None at degree 2."""
        return self.u_max if self.relative_degree == 1 else None

    def shield_time(self) -> float:
        return self.t

    def shield_state(self) -> tuple[FloatArray, FloatArray]:
        """(x, p): the plant state row x = y (degree 1) or (y, y_dot) (degree 2) and the
        (empty) parameter row p."""
        x = self.y if self.relative_degree == 1 else np.concatenate([self.y, self.v])
        return np.asarray(x, dtype=np.float64), np.empty(0)

    def shield_output(self) -> tuple[FloatArray, FloatArray | None]:
        return self.y, (self.v if self.relative_degree == 2 else None)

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

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        check_keys("reset option", options or {}, ("x0",))  # before anything changes
        super().reset(seed=seed)
        m = self.model
        x0, what = m.start((options or {}).get("x0"), "options['x0']")
        assert self.tube is not None
        tube = m.start_tube(x0, what, self.tube)
        if tube is not self.tube:
            self._set_tube(tube)
        self.y = x0
        self.v = np.zeros(self.n)
        self.t = 0.0
        self._om, self._ph = m.draw_disturbance(self.np_random)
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
        assert self.tube is not None
        y0, v0 = np.asarray(self.y, dtype=np.float64), np.asarray(self.v, dtype=np.float64)
        y1, v1, t1, check = self.model.advance(
            y0, v0, float(self.t), u, self._om, self._ph, self.tube
        )
        self.y, self.v, self.t = y1, v1, t1
        self._missed.update(check.missed)
        at_tc = self.t >= self.task_spec.t_c - 1e-9
        code, term, trunc, reward = step_outcome(
            check.outside_X, check.unsafe, bool(check.missed), at_tc
        )
        terminated, truncated, violation = bool(term), bool(trunc), VIOLATIONS[int(code)]
        self._violated |= violation is not None
        if terminated or at_tc:
            self._ready = False
        info = {
            "cost": float(violation is not None),
            "t": self.t,
            "is_success": bool(truncated and not self._violated),
            "spec": {
                "violated": self._violated,
                "violation": violation,
                "missed_windows": sorted(self._missed),
                "resolved": check.resolved,
                "b": float(self.barrier.value(min(self.t, self.tube.t_c), self.y)),
            },
        }
        return self._obs(), float(reward), terminated, truncated, info

    def substeps(self, action: Any, n_sub: int) -> FloatArray:
        """Exact outputs at n_sub + 1 instants of the coming period (no state change)."""
        m = self.model
        u = self.action_to_input(np.asarray(action, dtype=np.float64))
        y0, v0, t0 = np.asarray(self.y, float), np.asarray(self.v, float), float(self.t)
        hold = np.empty(HOLD_STEPS + 1)
        hold_times_row(t0, next_time(t0, self.control_period, self.task_spec.t_c), hold)
        knots = None
        if not m.smooth:
            assert self.tube is not None
            C = m.centres(self.tube, hold) if self.disturbance_mode == "worst" else None
            knots = m.knots(y0, v0, u, hold, C)
        at = m.position_fn(y0, v0, u, t0, self._om, self._ph, hold, knots)
        taus = np.linspace(0.0, self.control_period, n_sub + 1)
        return np.array([at(t0 + tau) for tau in taus])
