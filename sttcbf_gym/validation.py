"""Argument checks shared by the package: errors name the argument and the problem."""

from __future__ import annotations

import difflib
import functools
import inspect
import math
import numbers
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import numpy as np

__all__ = [
    "check_bool",
    "check_keys",
    "check_real",
    "did_you_mean",
    "is_real",
    "nearest_name",
    "strict_keywords",
]

F = TypeVar("F", bound=Callable[..., Any])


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


def nearest_name(name: object, choices: Iterable[object]) -> str | None:
    """The closest of ``choices`` to ``name`` (``difflib``), or ``None``: the one matcher that
    every "did you mean" message uses."""
    close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
    return close[0] if close else None


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices`` to ``name``, or ``""``."""
    near = nearest_name(name, choices)
    return f"; did you mean {near!r}?" if near else ""


def check_keys(
    what: str,
    given: Iterable[object],
    allowed: Sequence[str],
    *,
    error: type[Exception] = ValueError,
) -> None:
    """Raise ``error`` if ``given`` holds a key not in ``allowed``.

    The message names the unknown key(s) as ``unknown <what> 'key'``, the nearest valid name
    (``difflib.get_close_matches``) and every valid one: a typo must never be ignored.
    """
    unknown = [k for k in given if k not in allowed]
    if not unknown:
        return
    valid = ", ".join(repr(a) for a in allowed) or "none"
    parts = []
    for k in unknown:
        near = nearest_name(k, allowed)
        parts.append(f"{k!r}" + (f" (did you mean {near!r}?)" if near else ""))
    plural = "s" if len(unknown) > 1 else ""
    raise error(f"unknown {what}{plural} {', '.join(parts)}; valid: {valid}")


def strict_keywords(init: F) -> F:
    """Decorate an ``__init__`` so that an unknown keyword argument (``gym.make`` kwargs) raises
    ``TypeError`` naming it and the nearest valid name; the signature stays visible."""
    params = list(inspect.signature(init).parameters.values())[1:]  # without self
    names = [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    if any(p.kind is p.VAR_KEYWORD for p in params):
        raise TypeError(f"{init.__qualname__} takes **kwargs: nothing to check")

    @functools.wraps(init)
    def wrapper(self: object, *args: Any, **kwargs: Any) -> Any:
        check_keys(f"{type(self).__name__} keyword argument", kwargs, names, error=TypeError)
        return init(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]
