"""Obstacle layouts for the omnidirectional-robot PT-RAS task.

* :func:`default_spec` is the paper's mobile-robot task (X = [0, 5]^2, S = [0, 1]^2,
  T = [4, 5]^2, t_c = 8 s) with two static unsafe boxes that force an S-shaped detour.
  The paper shows its obstacles only as red regions in a figure and gives no coordinates,
  so these two boxes are this project's choice.
* :func:`random_obstacles` samples axis-aligned obstacle boxes inside X that keep a margin
  from the initial and target sets; :func:`with_obstacles` puts them into a spec.

Feasibility (whether a certified tube exists) is not decided here: the environment calls
:func:`~sttcbf_gym.tube.synthesize_tube` and resamples on failure.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sttcbf_gym.spec import Box, Spec, UnsafeBox

__all__ = [
    "DEFAULT_INITIAL_SET",
    "DEFAULT_STATE_SPACE",
    "DEFAULT_TARGET_SET",
    "DEFAULT_T_C",
    "DEFAULT_UNSAFE",
    "default_spec",
    "random_obstacles",
    "with_obstacles",
]

#: X = [0, 5]^2 (m)
DEFAULT_STATE_SPACE: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (5.0, 5.0))
#: S = [0, 1]^2 (m)
DEFAULT_INITIAL_SET: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (1.0, 1.0))
#: T = [4, 5]^2 (m)
DEFAULT_TARGET_SET: tuple[tuple[float, float], tuple[float, float]] = ((4.0, 4.0), (5.0, 5.0))
#: prescribed time t_c (s)
DEFAULT_T_C: float = 8.0
#: U1 = [1.5, 2.5] x [0, 2.2] and U2 = [2.8, 3.8] x [3.0, 5.0] (m), as (lower, upper) corners
DEFAULT_UNSAFE: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = (
    ((1.5, 0.0), (2.5, 2.2)),
    ((2.8, 3.0), (3.8, 5.0)),
)


def default_spec() -> Spec:
    """The default task: X = [0,5]^2, S = [0,1]^2, T = [4,5]^2, t_c = 8 s, U1, U2 as above."""
    return Spec.ptras(
        Box(*DEFAULT_STATE_SPACE),
        Box(*DEFAULT_INITIAL_SET),
        Box(*DEFAULT_TARGET_SET),
        DEFAULT_T_C,
        [Box(lo, hi) for lo, hi in DEFAULT_UNSAFE],
    )


def with_obstacles(spec: Spec, obstacles: Sequence[Box | UnsafeBox]) -> Spec:
    """``spec`` with its unsafe sets replaced by ``obstacles`` (same X, windows and t_c)."""
    us = tuple(u if isinstance(u, UnsafeBox) else UnsafeBox(u) for u in obstacles)
    return Spec(spec.X, spec.windows, us)


def _gap(a_lo: np.ndarray, a_hi: np.ndarray, b: Box) -> float:
    """Euclidean distance between the box [a_lo, a_hi] and ``b`` (0 when they meet)."""
    d = np.maximum(np.maximum(b.lower - a_hi, a_lo - b.upper), 0.0)
    return float(np.linalg.norm(d))


def random_obstacles(
    rng: np.random.Generator,
    spec: Spec,
    n_obstacles: int,
    *,
    size_range: tuple[float, float] = (0.1, 0.35),
    margin: float | None = None,
    max_tries: int = 200,
) -> list[Box]:
    """Sample ``n_obstacles`` boxes inside X, each at distance >= ``margin`` from every window.

    Side lengths are uniform in ``size_range`` times X's extent along each axis; the lower
    corner is uniform among the positions that keep the box inside X. Boxes may overlap one
    another. ``margin`` defaults to 5% of X's smallest extent. Raises ``RuntimeError`` if a
    box cannot be placed in ``max_tries`` draws (the windows leave too little room).
    """
    if n_obstacles < 0:
        raise ValueError(f"n_obstacles must be >= 0, got {n_obstacles}")
    lo_f, hi_f = size_range
    if not 0.0 < lo_f <= hi_f < 1.0:
        raise ValueError(f"size_range must satisfy 0 < low <= high < 1, got {size_range}")
    X = spec.X
    ext = X.size
    if margin is None:
        margin = 0.05 * float(ext.min())
    boxes: list[Box] = []
    for j in range(n_obstacles):
        for _ in range(max_tries):
            side = rng.uniform(lo_f, hi_f, size=X.n) * ext
            lo = X.lower + rng.uniform(0.0, 1.0, size=X.n) * (ext - side)
            hi = lo + side
            if all(_gap(lo, hi, w.box) >= margin for w in spec.windows):
                boxes.append(Box(lo, hi))
                break
        else:
            raise RuntimeError(
                f"random_obstacles: could not place obstacle {j} inside X {X!r} at distance "
                f">= {margin} from every reach window in {max_tries} draws"
            )
    return boxes
