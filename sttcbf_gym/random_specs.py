"""A fixed, seeded family of random reach-avoid specs for timing and testing tube synthesis.

:func:`random_specs` draws ``n`` cases of dimension 2 or 3; case ``i`` depends only on
``(seed, dim, i)``, so a prefix of a longer list is the shorter list. Each case is

* X = [0, L_1] x ... x [0, L_n]: a scale L log-uniform in [3, 30] m, each side L times a
  factor in [0.6, 1] (at least 3 m);
* the initial set S (a cube of side 0.1 L to 0.2 L) and 1 to 4 waypoint windows (cubes of
  side 0.08 L to 0.2 L, at least 0.3 m), each a point window or an interval of 0.5 to 2 s;
* a rate bound max_rate = L / v_time with v_time uniform in [4, 10] s (a side of X is
  crossed in 4 to 10 s at full rate) and, in half of the cases, an acceleration bound
  max_accel = max_rate / a_time, a_time uniform in [0.5, 2] s;
* window k opens 1.5 to 3 times the L1 travel time from window k - 1 (at max_rate) after it
  closes, plus, with max_accel, the time to reach max_rate;
* 3 to 8 obstacle boxes (sides 0.08 L to 0.3 L per axis); each moves with probability 0.75
  (constant velocity on a random sub-interval of [0, t_c], displacement up to 0.5 L per
  axis). An obstacle that would meet a window during the window's interval is redrawn (it
  would make the spec invalid); after 50 failed draws the case has fewer obstacles;
* an initial state x0 strictly inside S in half of the cases.

The family is not feasible by construction: obstacles may wall off a window, and some
cases have no certified tube. It is the set behind the synthesis benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.spec import Box, ReachWindow, Spec, SpecError, UnsafeBox

__all__ = ["RandomCase", "random_case", "random_specs"]

FloatArray = NDArray[np.float64]

_OBSTACLE_DRAWS = 50


@dataclass(frozen=True)
class RandomCase:
    """A spec with the synthesis options it is meant to be solved with."""

    spec: Spec
    index: int
    options: dict[str, Any] = field(default_factory=dict)

    def synthesis_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :func:`~sttcbf_gym.tube.synthesize_tube` (besides the spec)."""
        return dict(self.options)


def _cube(rng: np.random.Generator, ext: FloatArray, side: float) -> Box:
    side_v = np.minimum(np.full(ext.size, side), 0.9 * ext)
    lo = rng.uniform(0.0, 1.0, ext.size) * (ext - side_v)
    return Box(lo, lo + side_v)


def random_case(dim: int, seed: int, index: int) -> RandomCase:
    """Case ``index`` of the family (see the module docstring)."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    rng = np.random.default_rng([int(seed), dim, int(index)])
    L = float(np.exp(rng.uniform(np.log(3.0), np.log(30.0))))
    ext = np.maximum(L * rng.uniform(0.6, 1.0, dim), 3.0)
    max_rate = L / rng.uniform(3.0, 6.0)
    max_accel = max_rate / rng.uniform(0.5, 2.0) if rng.random() < 0.5 else None
    S = _cube(rng, ext, rng.uniform(0.1, 0.2) * L)
    windows = [ReachWindow(S, 0.0, 0.0)]
    t, prev = 0.0, S
    for _ in range(int(rng.integers(1, 5))):
        box = _cube(rng, ext, max(0.3, rng.uniform(0.08, 0.2) * L))
        travel = float(np.abs(box.center - prev.center).sum()) / max_rate
        if max_accel is not None:
            travel += max_rate / max_accel
        a = t + rng.uniform(1.5, 2.5) * travel
        b = a if rng.random() < 0.5 else a + rng.uniform(0.5, 2.0)
        windows.append(ReachWindow(box, a, b))
        t, prev = b, box
    t_c = t
    unsafe: list[UnsafeBox] = []
    for _ in range(int(rng.integers(3, 9))):
        for _ in range(_OBSTACLE_DRAWS):
            side = rng.uniform(0.08, 0.3, dim) * L
            side = np.minimum(side, 0.5 * ext)
            lo = rng.uniform(0.0, 1.0, dim) * (ext - side)
            u = UnsafeBox(Box(lo, lo + side))
            if rng.random() < 0.75:
                ts, te = np.sort(rng.uniform(0.0, t_c, 2))
                if te - ts > 0.1:
                    disp = np.zeros(dim)
                    disp[rng.integers(dim)] = rng.uniform(-0.5, 0.5) * L
                    u = UnsafeBox(Box(lo, lo + side), disp / (te - ts), ts, te)
            if not any(u.meets_during(w.box, w.t_start, w.t_end) for w in windows):
                unsafe.append(u)
                break
    try:
        spec = Spec(Box(np.zeros(dim), ext), tuple(windows), tuple(unsafe))
    except SpecError as exc:  # pragma: no cover - the draws above keep every rule
        raise AssertionError(f"random_case({dim}, {seed}, {index}) drew an invalid spec") from exc
    opts: dict[str, Any] = {"max_rate": max_rate, "max_accel": max_accel}
    if rng.random() < 0.5:
        opts["x0"] = S.lower + rng.uniform(0.05, 0.95, dim) * S.size
    return RandomCase(spec, index, opts)


def random_specs(dim: int, n: int, seed: int = 0) -> list[RandomCase]:
    """The first ``n`` cases of the family for dimension ``dim`` and ``seed``."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n!r}")
    return [random_case(dim, seed, i) for i in range(n)]
