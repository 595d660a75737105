"""Argument checks shared by the environments: errors name the argument and the problem."""

from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = ["check_bool", "check_real", "is_real"]


def is_real(v: object) -> bool:
    """A real number that is not a bool."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


def check_real(name: str, v: object, *, positive: bool = False, nonneg: bool = False) -> float:
    """``float(v)``, or ``ValueError`` naming ``name`` if v is not finite (and > 0 / >= 0)."""
    if not is_real(v):
        raise ValueError(f"{name} must be a real number, got {v!r}")
    f = float(v)  # type: ignore[arg-type]
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if positive and not f > 0.0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    if nonneg and not f >= 0.0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")
    return f


def check_bool(name: str, v: object) -> bool:
    """``bool(v)``, or ``ValueError`` naming ``name`` if v is not a bool."""
    if not isinstance(v, bool | np.bool_):
        raise ValueError(f"{name} must be a bool, got {v!r}")
    return bool(v)
