"""A declared plant: what the shield needs to know about a control-affine system.

In the spirit of cbfpy's config (the user writes f, g and h and gets a filter), a
:class:`Plant` is three compiled functions of one state row, and the shield core
(:mod:`sttcbf_gym.shield_core`) does the rest (docs/theory.md §4, §7):

``dynamics(x, p, f, g)``
    fill f (n,) and g (n, m) of the output's relative-degree derivative at state x:
    y_dot = f + g u + w (relative degree 1) or y_ddot = f + g u + w (relative degree 2).
``output(x, p, y, ydot)``
    fill the tube-constrained output y (n,) and, at relative degree 2, its velocity (n,).
``predict(x, p, u, dt, taus, Y, V, A) -> bool``
    the nominal (w = 0) motion under u held for dt: ``Y[j] = y(t + taus[j])``, V (n,) a
    per-axis bound on |y_dot| over the whole hold, A (n,) one on |y_ddot|; return whether A
    is a valid bound (False: none). The verification's soundness rests on these bounds.
    ``Y[j]`` is the output at ``taus[j]`` alone (not a step of an integration over the
    ``taus``): the core keeps a sample it has for one offset when a finer level of the same
    input needs it again, and ``Y`` at tau = 0 is the current output y for every u.

x is a float64 state row and p a float64 parameter row (length 0 if unused); every function is
``numba.njit``-compiled. :func:`compile_filter` builds the compiled entry of a plant; the
plants this package ships (:mod:`sttcbf_gym.plants`) have cached module-level entries.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from numba import njit
from numba.core.registry import CPUDispatcher

from sttcbf_gym.shield_core import filter_rows

__all__ = ["Plant", "compile_filter"]


def compile_filter(dynamics: Any, output: Any, predict: Any) -> Any:
    """The compiled entry ``entry(rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf,
    outi)`` of :func:`sttcbf_gym.shield_core.filter_rows` for these functions.

    numba does not cache functions that close over other compiled functions, so an entry
    built here compiles once per process (the shipped plants define theirs at module level,
    which is cached on disk)."""

    @njit(nogil=True)
    def entry(rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf,
              outi):  # type: ignore[no-untyped-def]  # fmt: skip
        filter_rows(dynamics, output, predict, rows, X, P, rowf, UR, UP, slot, tubes, wf, wi,
                    U, outf, outi)  # fmt: skip

    return entry


@dataclass(frozen=True)
class Plant:
    """A control-affine system declared for the shield (module docstring).

    Args:
        name: shown in errors and reports.
        n, m: output and input dimensions; ``relative_degree``: 1 or 2.
        state_size, param_size: lengths of the rows x and p.
        dynamics, output, predict: ``numba.njit`` functions (module docstring).
        velocity_authority: relative degree 1: a radius v_auth such that at every state every
            output velocity with |v|_2 <= v_auth is realized by u = g^+ (v - f) inside the
            input box along a straight line (the viability theorem, docs/theory.md §10);
            ``None``: not declared (the viability check is then skipped).
        entry: the compiled filter entry (:func:`compile_filter` if not given).
    """

    name: str
    n: int
    m: int
    relative_degree: int
    state_size: int
    dynamics: Callable[..., None]
    output: Callable[..., None]
    predict: Callable[..., bool]
    param_size: int = 0
    velocity_authority: float | None = None
    entry: Any = field(default=None, compare=False)

    def __post_init__(self) -> None:
        for name in ("n", "m", "state_size"):
            val = getattr(self, name)
            if not (isinstance(val, int) and val >= 1):
                raise ValueError(f"Plant {self.name!r}: {name} must be a positive int, got {val!r}")
        if not (isinstance(self.param_size, int) and self.param_size >= 0):
            raise ValueError(f"Plant {self.name!r}: param_size must be an int >= 0")
        if self.relative_degree not in (1, 2):
            raise ValueError(
                f"Plant {self.name!r}: relative_degree must be 1 or 2, got {self.relative_degree!r}"
            )
        for name in ("dynamics", "output", "predict"):
            if not isinstance(getattr(self, name), CPUDispatcher):
                raise TypeError(
                    f"Plant {self.name!r}: {name} must be a numba.njit function, got "
                    f"{type(getattr(self, name)).__name__} (decorate it with @numba.njit)"
                )
        va = self.velocity_authority
        if va is not None and not (math.isfinite(va) and va > 0):
            raise ValueError(f"Plant {self.name!r}: velocity_authority must be > 0 or None")
        if self.entry is None:
            object.__setattr__(self, "entry", compile_filter(self.dynamics, self.output,
                                                             self.predict))  # fmt: skip
