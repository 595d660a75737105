"""Argument checks shared by the environments: errors name the argument and the problem."""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Iterable

import numpy as np

__all__ = ["check_bool", "check_real", "did_you_mean", "is_real"]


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


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices`` to ``name``, or ``""``."""
    close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""
