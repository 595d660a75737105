"""The small protocol an environment implements so that :class:`STTCBFShield` can filter it.

The shield never looks inside an environment. It reads, from ``env.unwrapped``:

================================  ==============================================================
``tube``                          the current :class:`~sttcbf_gym.tube.Tube` (may change at reset)
``relative_degree``               1 (y_dot = f + g u + w) or 2 (y_ddot = f + g u + w)
``control_period``                seconds each action is held (zero-order hold)
``disturbance_bound``             per-axis bound w_bar on the additive disturbance w in
                                  y^(relative_degree); 0 for none
``input_lower``, ``input_upper``  physical input bounds (m,)
``shield_time()``                 current time t
``shield_output()``               (y, y_dot): the tube-constrained output (n,) and, for relative
                                  degree 2, its velocity (n,) (``None`` for relative degree 1)
``shield_dynamics()``             (f, g) in physical units at the current state: f (n,), g (n, m)
``action_to_input(a)``            normalized action (Box(-1, 1)) -> physical input u (m,)
``input_to_action(u)``            inverse of ``action_to_input``
``shield_predict(u, taus)``       nominal (w = 0) output y at the offsets ``taus`` in
                                  [0, control_period] under the held input u, shape (len, n),
                                  and a per-axis bound on |y_dot| over the whole hold, shape (n,)
================================  ==============================================================

Optional members, used when present: ``shield_speed_bound(u)`` and ``shield_accel_bound(u)``
(per-axis bounds on |y_dot| and |y_ddot| of the nominal motion over a period, for tighter
checks), ``input_rate_limit`` (per-axis bound on the change of the physical input between
control steps that ``disturbance_bound`` relies on) with ``initial_input()`` (the input
held before the first step), and ``shield_velocity_authority`` (relative degree 1: a radius
v_auth such that at every state every output velocity v with |v|_2 <= v_auth is realized by
the minimum-norm input u = g^+ (v - f), which lies in the input box, moves the nominal
output on the straight line y + tau v over the period and has the speed bound of
``shield_predict`` <= v_auth; the shield's viability check and backup law use it, see
:mod:`sttcbf_gym.viability`).

y is the part of the state that the tube constrains (the robot's position, the payload's
position); f and g are those of y's relative-degree derivative, so that the barrier's
Lie derivatives are grad_y b . f and grad_y b . g.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.tube import Tube

__all__ = ["ShieldableEnv", "check_protocol"]

FloatArray = NDArray[np.float64]


@runtime_checkable
class ShieldableEnv(Protocol):
    """What :class:`~sttcbf_gym.shields.STTCBFShield` needs from ``env.unwrapped``."""

    tube: Tube
    relative_degree: int
    control_period: float
    disturbance_bound: float
    input_lower: FloatArray
    input_upper: FloatArray

    def shield_time(self) -> float: ...

    def shield_output(self) -> tuple[FloatArray, FloatArray | None]: ...

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]: ...

    def action_to_input(self, action: FloatArray) -> FloatArray: ...

    def input_to_action(self, u: FloatArray) -> FloatArray: ...

    def shield_predict(
        self, u: FloatArray, taus: FloatArray
    ) -> tuple[FloatArray, FloatArray]: ...


_MEMBERS = (
    "tube",
    "relative_degree",
    "control_period",
    "disturbance_bound",
    "input_lower",
    "input_upper",
    "shield_time",
    "shield_output",
    "shield_dynamics",
    "action_to_input",
    "input_to_action",
    "shield_predict",
)


def check_protocol(env: object) -> None:
    """Raise ``TypeError`` naming every protocol member that ``env`` lacks."""
    missing = [m for m in _MEMBERS if not hasattr(env, m)]
    if missing:
        raise TypeError(
            f"{type(env).__name__} does not implement the STT-CBF shield protocol; "
            f"missing: {', '.join(missing)} (see sttcbf_gym.protocol)"
        )
    rd = env.relative_degree
    if rd not in (1, 2):
        raise TypeError(f"relative_degree must be 1 or 2, got {rd!r}")
