"""Disturbance modes shared by the environments: smooth random (default), worst case, user.

* ``"random"``: each env's smooth bounded random signal (its docstring gives the formula).
* ``"worst"``: bang-bang at the bound against the barrier, w_i = -w_bar sign(db/dx_i)
  per axis (:func:`worst_case`), evaluated on the env's own barrier and held over
  :data:`HOLD_STEPS` equal sub-steps of each control period.
* a callable ``w(t, x) -> array``: the user's disturbance, evaluated at the start of each
  of the :data:`HOLD_STEPS` sub-steps and held; every value is checked
  (:func:`checked_user_disturbance`): shape, finite, and within the declared bound, else
  ``ValueError`` (nothing is clipped).

Holding over sub-steps makes the disturbance a piecewise-constant signal with
|w_i| <= w_bar, so the environments integrate it exactly (their motion under a constant
disturbance is closed form) and every bound the shield uses still holds.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DISTURBANCE_MODES",
    "HOLD_STEPS",
    "DisturbanceFn",
    "check_disturbance_mode",
    "checked_user_disturbance",
    "hold_times",
    "worst_case",
]

FloatArray = NDArray[np.float64]
DisturbanceFn = Callable[[float, FloatArray], ArrayLike]

#: named modes (a callable is the third kind)
DISTURBANCE_MODES: tuple[str, ...] = ("random", "worst")
#: sub-steps per control period over which "worst" and user disturbances are held
HOLD_STEPS = 10
# relative slack on the bound for user values (rounding of a value computed at the bound)
_BOUND_RTOL = 1e-12


def check_disturbance_mode(value: Any) -> str | DisturbanceFn:
    """Validate an env's ``disturbance`` argument: "random", "worst" or a callable w(t, x)."""
    if callable(value):
        return value
    if isinstance(value, str) and value in DISTURBANCE_MODES:
        return value
    raise ValueError(
        f"disturbance must be one of {DISTURBANCE_MODES} or a callable w(t, x) -> array, "
        f"got {value!r}"
    )


def worst_case(b_x: ArrayLike, w_bar: float) -> FloatArray:
    """w = -w_bar sign(b_x) per axis (sign(+-0) = +-1: always at the bound)."""
    g = np.asarray(b_x, dtype=np.float64)
    return -w_bar * np.copysign(1.0, g)


def checked_user_disturbance(
    fn: DisturbanceFn, t: float, x: FloatArray, dim: int, w_bar: float
) -> FloatArray:
    """fn(t, x) as a float vector of length ``dim`` with every |w_i| <= w_bar, else ValueError."""
    raw = fn(float(t), np.array(x, dtype=np.float64))
    try:
        w = np.asarray(raw, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"disturbance callable returned a non-numeric value {raw!r}") from None
    if w.shape != (dim,):
        raise ValueError(
            f"disturbance callable must return {dim} values, got shape {np.shape(raw)} at t = {t}"
        )
    if not np.all(np.isfinite(w)):
        raise ValueError(f"disturbance callable returned non-finite {w.tolist()} at t = {t}")
    lim = w_bar * (1.0 + _BOUND_RTOL)
    bad = np.flatnonzero(np.abs(w) > lim)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"disturbance callable returned w[{i}] = {w[i]!r} at t = {t}, beyond the declared "
            f"bound disturbance_bound = {w_bar!r} (values are not clipped; raise the bound or "
            "scale the callable)"
        )
    return w


def hold_times(t0: float, t1: float) -> list[float]:
    """The HOLD_STEPS + 1 sub-step instants of [t0, t1] (ends exact)."""
    h = (t1 - t0) / HOLD_STEPS
    return [t0 + j * h for j in range(HOLD_STEPS)] + [t1]

