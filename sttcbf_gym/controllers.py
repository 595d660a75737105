"""Built-in policies: random, zero (min-norm STT-CBF under the shield), adversarial, STT baseline.

Every policy is a callable ``policy(obs) -> action`` with a ``reset(seed)`` method. Policies
that need the physical state read it through the shield protocol (:mod:`sttcbf_gym.protocol`)
of the environment they were built for.

* :class:`ZeroPolicy` - action 0. Wrapped in :class:`~sttcbf_gym.shields.STTCBFShield` with
  K = I this is exactly the paper's min-norm STT-CBF controller, eq. (8): min u^T K u subject
  to the CBF row and the input bounds.
* :class:`RandomPolicy` - uniform samples of the action space.
* :class:`AdversarialPolicy` - bang-bang input that decreases b as fast as the input bounds
  allow (u_j = -u_max_j sign((g^T grad b)_j)), optionally mixed with random actions.
* :class:`STTBaselinePolicy` - the approximation-free STT controller of Das & Jagtap
  (docs/theory.md §8): u = -k g^+ Xi eps with eps_i = ln((1 + e_i) / (1 - e_i)) and
  Xi = diag(4 / ((gamma_U,i - gamma_L,i)(1 - e_i^2))). It ignores input bounds by design
  (its effort grows without bound near the tube boundary), so :meth:`STTBaselinePolicy.input`
  returns the physical input; ``__call__`` maps it to a normalized action, which may leave
  [-1, 1] (the environment then raises: run it with input bounds wide enough).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.protocol import check_protocol

__all__ = [
    "AdversarialPolicy",
    "Policy",
    "RandomPolicy",
    "STTBaselinePolicy",
    "ZeroPolicy",
    "make_policy",
]

FloatArray = NDArray[np.float64]


class Policy:
    """Base class: ``__call__(obs) -> action``; ``reset(seed)`` at episode start."""

    def __init__(self, action_space: gym.spaces.Box) -> None:
        self.action_space = action_space

    def reset(self, seed: int | None = None) -> None:
        return None

    def __call__(self, obs: Any) -> FloatArray:  # pragma: no cover - abstract
        raise NotImplementedError


class ZeroPolicy(Policy):
    """Action 0 (with the shield: the paper's min-norm STT-CBF controller)."""

    def __call__(self, obs: Any) -> FloatArray:
        return np.zeros(self.action_space.shape, dtype=np.float64)


class RandomPolicy(Policy):
    """Uniform random actions, seeded through :meth:`reset`."""

    def __init__(self, action_space: gym.spaces.Box, seed: int | None = None) -> None:
        super().__init__(action_space)
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> FloatArray:
        lo, hi = self.action_space.low, self.action_space.high
        return self.rng.uniform(lo, hi).astype(np.float64)


class _StatePolicy(Policy):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env.action_space)  # type: ignore[arg-type]
        self.base = env.unwrapped
        check_protocol(self.base)
        self._barrier: STTBarrier | None = None

    def barrier(self) -> STTBarrier:
        tube = self.base.tube
        if self._barrier is None or self._barrier.tube is not tube:
            b = getattr(self.base, "barrier", None)
            a1, a2 = getattr(b, "a1", 2.0), getattr(b, "a2", 2.0)
            self._barrier = STTBarrier(tube, a1, a2)
        return self._barrier


class AdversarialPolicy(_StatePolicy):
    """Drive b down as fast as the input bounds allow (worst case for a shield).

    With probability ``p_random`` a uniform random action is used instead, which mixes the
    greedy attack with exploration of other boundary points.
    """

    def __init__(self, env: gym.Env, p_random: float = 0.0, seed: int | None = None) -> None:
        super().__init__(env)
        if not 0.0 <= p_random <= 1.0:
            raise ValueError(f"p_random must be in [0, 1], got {p_random!r}")
        self.p_random = p_random
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> FloatArray:
        if self.p_random and self.rng.random() < self.p_random:
            return self.rng.uniform(self.action_space.low, self.action_space.high)
        base = self.base
        t = float(base.shield_time())
        y, _ = base.shield_output()
        d = self.barrier().derivatives(t, y, order=1)
        _, g = base.shield_dynamics()
        direction = g.T @ d.b_x
        lo, hi = np.asarray(base.input_lower), np.asarray(base.input_upper)
        u = np.where(direction > 0, lo, hi)
        # inputs that do not move b (e.g. the heading rate) spin at full rate
        u = np.where(direction == 0, hi, u)
        return np.asarray(base.input_to_action(u), dtype=np.float64)


class STTBaselinePolicy(_StatePolicy):
    """Approximation-free STT controller (docs/theory.md §8, control-affine form)."""

    def __init__(self, env: gym.Env, k: float = 1.0) -> None:
        super().__init__(env)
        if not (np.isfinite(k) and k > 0):
            raise ValueError(f"k must be a finite positive number, got {k!r}")
        self.k = float(k)

    def input(self) -> FloatArray:
        """Physical input u = -k g^+ Xi eps at the current state."""
        base = self.base
        t = float(base.shield_time())
        y, _ = base.shield_output()
        tube = base.tube
        gl, gu = tube.gamma(t)
        e = (y - 0.5 * (gu + gl)) / (0.5 * (gu - gl))
        if np.any(np.abs(e) >= 1.0):
            raise ValueError(
                f"STT baseline needs |e_i| < 1 strictly, got e = {e.tolist()} at t = {t}"
            )
        eps = np.log((1.0 + e) / (1.0 - e))
        xi = 4.0 / ((gu - gl) * (1.0 - e * e))
        _, g = base.shield_dynamics()
        return -self.k * np.linalg.pinv(g) @ (xi * eps)

    def __call__(self, obs: Any) -> FloatArray:
        return np.asarray(self.base.input_to_action(self.input()), dtype=np.float64)


def make_policy(name: str, env: gym.Env, seed: int | None = None) -> Policy:
    """Built-in policy by name: ``random``, ``zero``, ``adversarial``, ``adversarial-mixed``,
    ``stt-baseline``."""
    space = env.action_space
    if name == "random":
        return RandomPolicy(space, seed)  # type: ignore[arg-type]
    if name == "zero":
        return ZeroPolicy(space)  # type: ignore[arg-type]
    if name == "adversarial":
        return AdversarialPolicy(env, 0.0, seed)
    if name == "adversarial-mixed":
        return AdversarialPolicy(env, 0.3, seed)
    if name == "stt-baseline":
        return STTBaselinePolicy(env)
    raise ValueError(
        f"unknown policy {name!r}; choose random, zero, adversarial, adversarial-mixed, "
        "stt-baseline"
    )
