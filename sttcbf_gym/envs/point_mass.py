"""A point mass in R^n (single or double integrator) under a timed reach-avoid-stay spec.

It is the smallest environment that implements the shield protocol, for tests and as a
template for new environments: the relative-degree-2 variant is the double-integrator model
the multi-UAV payload is feedback-linearized to.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube, synthesize_tube

__all__ = ["PointMassEnv"]

FloatArray = NDArray[np.float64]


class PointMassEnv(gym.Env):
    """Point mass y in R^n: y_dot = u + w (relative degree 1) or y_ddot = u + w (degree 2).

    ## Action space
    ``Box(-1, 1, (n,), float32)`` scaled to ``[-u_max, u_max]^n`` (m/s or m/s^2).

    ## Observation space
    ``Box(-inf, inf)`` float32: position, velocity (degree 2 only), t / t_c.

    ## Disturbance
    w_i(t) = w_bar sin(om_i t + ph_i), seeded at reset, |w_i| <= w_bar.

    ## Rewards and episode end
    Reward 0 every step (this environment exists for the shield, not for learning);
    terminated when y leaves X or enters an unsafe box; truncated at t_c.
    ``info``: ``cost`` (1.0 on a violating step), ``t``.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium convention

    relative_degree: int
    tube: Tube | None = None

    def __init__(
        self,
        spec: Spec,
        relative_degree: int = 1,
        control_period: float = 0.05,
        u_max: float = 2.0,
        disturbance_bound: float = 0.0,
        tube: Tube | None = None,
        x0: FloatArray | None = None,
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
        self.task_spec = spec
        self.n = spec.n
        self.relative_degree = relative_degree
        self.control_period = float(control_period)
        self.u_max = float(u_max)
        self.disturbance_bound = float(disturbance_bound)
        self.input_lower = np.full(self.n, -self.u_max)
        self.input_upper = np.full(self.n, self.u_max)
        self.action_space = spaces.Box(-1.0, 1.0, (self.n,), dtype=np.float32)
        dim = self.n * relative_degree + 1
        self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
        if tube is None:
            if relative_degree == 1:
                tube = synthesize_tube(spec, x0=x0, max_rate=0.5 * self.u_max)
            else:
                tube = synthesize_tube(
                    spec, x0=x0, max_rate=0.5 * self.u_max, max_accel=0.3 * self.u_max
                )
        self.tube = tube
        self.barrier = STTBarrier(tube, 2.0, 2.0)
        self._x0 = None if x0 is None else np.asarray(x0, dtype=np.float64)
        self.t = 0.0
        self.y = np.zeros(self.n)
        self.v = np.zeros(self.n)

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

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]:
        return np.zeros(self.n), np.eye(self.n)

    def action_to_input(self, action: FloatArray) -> FloatArray:
        return np.asarray(action, dtype=np.float64) * self.u_max

    def input_to_action(self, u: FloatArray) -> FloatArray:
        return np.asarray(u, dtype=np.float64) / self.u_max

    def shield_predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, FloatArray]:
        tt = np.asarray(taus, dtype=np.float64)[:, None]
        if self.relative_degree == 1:
            return self.y + tt * u, np.abs(u)
        pred = self.y + tt * self.v + 0.5 * tt * tt * u
        speed = np.maximum(np.abs(self.v), np.abs(self.v + self.control_period * u))
        return pred, speed

    def shield_accel_bound(self, u: FloatArray) -> FloatArray:
        """Bound on |y_ddot| of the nominal motion over a period (optional protocol member)."""
        if self.relative_degree == 1:
            return np.zeros(self.n)
        return np.abs(np.asarray(u, dtype=np.float64))

    # -- gymnasium API ------------------------------------------------------------------------
    def _w_int(self, t0: float, t1: float) -> FloatArray:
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

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        super().reset(seed=seed)
        S = self.task_spec.initial_set
        if options and "x0" in options:
            self.y = np.asarray(options["x0"], dtype=np.float64).copy()
        elif self._x0 is not None:
            self.y = self._x0.copy()
        else:
            self.y = S.center.copy()
        self.v = np.zeros(self.n)
        self.t = 0.0
        self._om = self.np_random.uniform(0.5, 3.0, self.n)
        self._ph = self.np_random.uniform(0.0, 2 * np.pi, self.n)
        return self._obs(), {"t": self.t}

    def _obs(self) -> FloatArray:
        parts = [self.y] + ([self.v] if self.relative_degree == 2 else [])
        return np.concatenate([*parts, [self.t / self.task_spec.t_c]]).astype(np.float32)

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.n,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1 + 1e-6):
            raise ValueError(f"action must be finite, shape ({self.n},), in [-1, 1]; got {a}")
        u = self.action_to_input(a)
        dt = self.control_period
        t0, t1 = self.t, self.t + dt
        if self.relative_degree == 1:
            self.y = self.y + dt * u + self._w_int(t0, t1)
        else:
            self.y = self.y + dt * self.v + 0.5 * dt * dt * u + self._w_int2(t0, t1)
            self.v = self.v + dt * u + self._w_int(t0, t1)
        self.t = t1
        task = self.task_spec
        violated = (not task.X.contains(self.y)) or task.in_unsafe(self.y, self.t)
        truncated = self.t >= self.task_spec.t_c - 1e-9
        info = {"cost": float(violated), "t": self.t}
        return self._obs(), 0.0, bool(violated), bool(truncated and not violated), info

    def substeps(self, action: Any, n_sub: int) -> FloatArray:
        """Exact outputs at n_sub + 1 instants of the coming period (no state change)."""
        u = self.action_to_input(np.asarray(action, dtype=np.float64))
        out = []
        for tau in np.linspace(0.0, self.control_period, n_sub + 1):
            t0, t1 = self.t, self.t + tau
            if self.relative_degree == 1:
                out.append(self.y + tau * u + self._w_int(t0, t1))
            else:
                out.append(self.y + tau * self.v + 0.5 * tau * tau * u + self._w_int2(t0, t1))
        return np.array(out)
