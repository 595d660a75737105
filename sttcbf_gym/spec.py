"""Prescribed-time reach-avoid-stay specifications (paper, Definition 2.1).

A :class:`Spec` holds the state space X, a timed sequence of reach windows and a list of
(possibly moving) unsafe boxes U_j, all axis-aligned boxes in R^n.

* A reach window ``ReachWindow(box=W, t_start=a, t_end=b)`` demands x(t) in W for every
  t in [a, b]. The paper's PT-RAS task is two windows: the initial set S on [0, 0] and the
  target set T on [t_c, t_c]; :meth:`Spec.ptras` builds it. A waypoint sequence is a longer
  list of windows. The prescribed time t_c is the end of the last window.
* An unsafe box ``UnsafeBox(box=U0, velocity=v, t_start=a, t_end=b)`` is present at all
  times; it sits at U0 until a, moves with constant velocity v on [a, b], and stays at
  U0 + v (b - a) afterwards. A static obstacle has v = 0.

Every constructor validates its input and raises :class:`SpecError` (a ``ValueError``) naming
the problem: malformed boxes, NaN, mismatched dimensions, windows outside X or meeting an
unsafe set during their time interval, non-increasing times, t_c <= 0. Nothing is clipped.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.validation import check_keys

__all__ = ["Box", "ReachWindow", "Spec", "SpecError", "UnsafeBox"]

FloatArray = NDArray[np.float64]


class SpecError(ValueError):
    """A specification is malformed or self-contradictory."""


def _vector(name: str, value: ArrayLike, n: int | None = None) -> FloatArray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise SpecError(f"{name} must be a non-empty 1-D vector, got shape {arr.shape}")
    if n is not None and arr.size != n:
        raise SpecError(f"{name} must have {n} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise SpecError(f"{name} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _fields(
    what: str, d: object, required: tuple[str, ...], optional: tuple[str, ...] = ()
) -> Mapping[str, Any]:
    """``d`` as a mapping with every required key and no unknown one (a typo such as
    ``"unsafe_sets"`` must not silently drop the obstacles), else :class:`SpecError`."""
    if not isinstance(d, Mapping):
        raise SpecError(f"{what} must be a dictionary, got {type(d).__name__}")
    check_keys(f"{what} key", d, (*required, *optional), error=SpecError)
    missing = [k for k in required if k not in d]
    if missing:
        raise SpecError(f"{what} dictionary is missing key {missing[0]!r}")
    return d


def _items(what: str, d: Mapping[str, Any], key: str) -> list[Any]:
    seq = d.get(key, [])
    if not isinstance(seq, Sequence) or isinstance(seq, str):
        raise SpecError(f"{what} {key!r} must be a list, got {type(seq).__name__}")
    return list(seq)


def _nested(where: str, build: Any, item: Any) -> Any:
    """``build(item)``; a :class:`SpecError` names the item's place (``windows[1].box: ...``)."""
    try:
        return build(item)
    except SpecError as exc:
        raise SpecError(f"{where}: {exc}") from None


def _time(name: str, value: float) -> float:
    t = float(value)
    if not math.isfinite(t):
        raise SpecError(f"{name} must be finite, got {value!r}")
    return t


@dataclass(frozen=True, eq=False)
class Box:
    """Closed axis-aligned box ``{x : lower <= x <= upper}`` with ``lower < upper``."""

    lower: FloatArray
    upper: FloatArray

    def __init__(self, lower: ArrayLike, upper: ArrayLike) -> None:
        lo = _vector("box lower corner", lower)
        hi = _vector("box upper corner", upper, lo.size)
        bad = np.flatnonzero(~(lo < hi))
        if bad.size:
            i = int(bad[0])
            raise SpecError(
                f"malformed box: lower[{i}] = {lo[i]} is not below upper[{i}] = {hi[i]}"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def n(self) -> int:
        return int(self.lower.size)

    @property
    def center(self) -> FloatArray:
        return 0.5 * (self.lower + self.upper)

    @property
    def size(self) -> FloatArray:
        return self.upper - self.lower

    def contains(self, x: ArrayLike, tol: float = 0.0) -> bool:
        """Whether the point (or every point of a batch, last axis = n) lies in the box."""
        p = np.asarray(x, dtype=np.float64)
        return bool(np.all(p >= self.lower - tol) and np.all(p <= self.upper + tol))

    def contains_box(self, other: Box, tol: float = 0.0) -> bool:
        return bool(
            np.all(other.lower >= self.lower - tol) and np.all(other.upper <= self.upper + tol)
        )

    def overlaps(self, other: Box) -> bool:
        """True when the interiors intersect (touching faces do not count)."""
        return bool(np.all(self.lower < other.upper) and np.all(other.lower < self.upper))

    def shifted(self, offset: ArrayLike) -> Box:
        d = np.asarray(offset, dtype=np.float64)
        return Box(self.lower + d, self.upper + d)

    def to_dict(self) -> dict[str, list[float]]:
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Box:
        """From ``{"lower": [...], "upper": [...]}``; unknown or missing keys raise."""
        f = _fields("box", d, ("lower", "upper"))
        return cls(f["lower"], f["upper"])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Box):
            return NotImplemented
        return bool(
            np.array_equal(self.lower, other.lower) and np.array_equal(self.upper, other.upper)
        )

    def __hash__(self) -> int:
        return hash((tuple(self.lower), tuple(self.upper)))

    def __repr__(self) -> str:
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


class _DictEq:
    """Equality through the JSON form: the fields hold numpy arrays."""

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.to_dict() == other.to_dict()  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))


@dataclass(frozen=True, eq=False)
class ReachWindow(_DictEq):
    """Reach-and-stay requirement: x(t) in ``box`` for all t in [t_start, t_end]."""

    box: Box
    t_start: float
    t_end: float

    def __post_init__(self) -> None:
        if not isinstance(self.box, Box):
            raise SpecError(f"reach window box must be a Box, got {type(self.box).__name__}")
        object.__setattr__(self, "t_start", _time("window t_start", self.t_start))
        object.__setattr__(self, "t_end", _time("window t_end", self.t_end))
        if self.t_start < 0.0:
            raise SpecError(f"reach window starts at negative time {self.t_start}")
        if self.t_end < self.t_start:
            raise SpecError(
                f"reach window ends at {self.t_end} before it starts at {self.t_start}"
            )

    def to_dict(self) -> dict[str, Any]:
        return {"box": self.box.to_dict(), "t_start": self.t_start, "t_end": self.t_end}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ReachWindow:
        """From ``{"box", "t_start", "t_end"}``; unknown or missing keys raise."""
        f = _fields("reach window", d, ("box", "t_start", "t_end"))
        return cls(_nested("box", Box.from_dict, f["box"]), f["t_start"], f["t_end"])


@dataclass(frozen=True, eq=False)
class UnsafeBox(_DictEq):
    """Unsafe box U(t): ``box`` until t_start, moving at ``velocity`` on [t_start, t_end]."""

    box: Box
    velocity: FloatArray = field(default=None)  # type: ignore[assignment]
    t_start: float = 0.0
    t_end: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.box, Box):
            raise SpecError(f"unsafe set box must be a Box, got {type(self.box).__name__}")
        vel = np.zeros(self.box.n) if self.velocity is None else self.velocity
        object.__setattr__(self, "velocity", _vector("unsafe set velocity", vel, self.box.n))
        object.__setattr__(self, "t_start", _time("unsafe set t_start", self.t_start))
        object.__setattr__(self, "t_end", _time("unsafe set t_end", self.t_end))
        if self.t_end < self.t_start:
            raise SpecError(
                f"unsafe set motion ends at {self.t_end} before it starts at {self.t_start}"
            )

    @property
    def is_static(self) -> bool:
        return bool(not np.any(self.velocity) or self.t_end == self.t_start)

    def offset(self, t: ArrayLike) -> FloatArray:
        """Displacement of the box at time(s) t, shape ``t.shape + (n,)``."""
        tt = np.clip(np.asarray(t, dtype=np.float64), self.t_start, self.t_end) - self.t_start
        return tt[..., None] * self.velocity

    def at(self, t: float) -> Box:
        """The unsafe box at time t."""
        return self.box.shifted(self.offset(t))

    def swept(self, t0: float, t1: float) -> tuple[FloatArray, FloatArray]:
        """Bounding box (lower, upper) of U(t) over t in [t0, t1] (exact: motion is linear)."""
        o0, o1 = self.offset(t0), self.offset(t1)
        lo = self.box.lower + np.minimum(o0, o1)
        hi = self.box.upper + np.maximum(o0, o1)
        return lo, hi

    def meets_during(self, other: Box, t0: float, t1: float) -> bool:
        """Whether U(t) and ``other`` have overlapping interiors for some t in [t0, t1]."""
        if t1 <= t0:
            return self.at(t0).overlaps(other)
        # U(t) is linear in t on at most three pieces; on each piece the overlap condition is
        # 2n strict linear inequalities in t, whose solution set is an open interval (L, H).
        cuts = sorted({t0, t1, *(s for s in (self.t_start, self.t_end) if t0 < s < t1)})
        for a, b in itertools.pairwise(cuts):
            moving = self.t_start <= a and b <= self.t_end
            o_a = self.offset(a)
            low, high = -math.inf, math.inf
            for i in range(other.n):
                v = float(self.velocity[i]) if moving else 0.0
                # python floats: a subnormal v makes c / k overflow to +-inf, which is the
                # right bound, without numpy's overflow warning
                p = float(self.box.lower[i] + o_a[i])
                q = float(self.box.upper[i] + o_a[i])
                # other.lower < q + v s  and  p + v s < other.upper, with s = t - a
                for k, c in ((v, float(other.lower[i]) - q), (-v, p - float(other.upper[i]))):
                    if k == 0.0:
                        if c >= 0.0:
                            low, high = math.inf, -math.inf
                    elif k > 0.0:
                        low = max(low, a + c / k)
                    else:
                        high = min(high, a + c / k)
            lo, hi = max(a, low), min(b, high)
            if lo < hi or (lo == hi and self.at(lo).overlaps(other)):
                return True
        return False

    def to_dict(self) -> dict[str, Any]:
        return {
            "box": self.box.to_dict(),
            "velocity": self.velocity.tolist(),
            "t_start": self.t_start,
            "t_end": self.t_end,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> UnsafeBox:
        """From ``{"box", "velocity", "t_start", "t_end"}`` (all but ``box`` optional: static);
        unknown keys raise."""
        f = _fields("unsafe set", d, ("box",), ("velocity", "t_start", "t_end"))
        box = _nested("box", Box.from_dict, f["box"])
        return cls(
            box,
            np.asarray(f.get("velocity", np.zeros(box.n))),
            f.get("t_start", 0.0),
            f.get("t_end", 0.0),
        )


@dataclass(frozen=True, eq=False)
class Spec(_DictEq):
    """A timed reach-avoid-stay specification: X, reach windows W_k, unsafe boxes U_j.

    Validation (each failure raises :class:`SpecError` naming the offending item):

    * all boxes have the dimension of X; windows lie inside X;
    * the first window starts at t = 0 (it is the initial set S);
    * window times are increasing: ``t_end[k] < t_start[k+1]``;
    * t_c (end of the last window) is > 0;
    * no window meets an unsafe set during its own time interval.
    """

    X: Box
    windows: tuple[ReachWindow, ...]
    unsafe: tuple[UnsafeBox, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.X, Box):
            raise SpecError(f"state space X must be a Box, got {type(self.X).__name__}")
        object.__setattr__(self, "windows", tuple(self.windows))
        object.__setattr__(self, "unsafe", tuple(self.unsafe))
        n = self.X.n
        if len(self.windows) < 2:
            raise SpecError(
                "a spec needs at least two reach windows (the initial set and a target), "
                f"got {len(self.windows)}"
            )
        for k, w in enumerate(self.windows):
            if not isinstance(w, ReachWindow):
                raise SpecError(f"window {k} must be a ReachWindow, got {type(w).__name__}")
            if w.box.n != n:
                raise SpecError(f"window {k} has dimension {w.box.n}, X has {n}")
            if not self.X.contains_box(w.box):
                raise SpecError(f"window {k} {w.box!r} is not inside X {self.X!r}")
        if self.windows[0].t_start != 0.0:
            raise SpecError(
                f"the first window (initial set) must start at t = 0, got {self.windows[0].t_start}"
            )
        for k in range(len(self.windows) - 1):
            a, b = self.windows[k], self.windows[k + 1]
            if not b.t_start > a.t_end:
                raise SpecError(
                    f"window times must increase: window {k + 1} starts at {b.t_start}, "
                    f"not after window {k} ends at {a.t_end}"
                )
        if not self.t_c > 0.0:
            raise SpecError(f"prescribed time t_c must be > 0, got {self.t_c}")
        for j, u in enumerate(self.unsafe):
            if not isinstance(u, UnsafeBox):
                raise SpecError(f"unsafe set {j} must be an UnsafeBox, got {type(u).__name__}")
            if u.box.n != n:
                raise SpecError(f"unsafe set {j} has dimension {u.box.n}, X has {n}")
            for k, w in enumerate(self.windows):
                if u.meets_during(w.box, w.t_start, w.t_end):
                    raise SpecError(
                        f"window {k} {w.box!r} intersects unsafe set {j} during "
                        f"[{w.t_start}, {w.t_end}]"
                    )

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def ptras(
        cls,
        X: Box,
        S: Box,
        T: Box,
        t_c: float,
        unsafe: Sequence[UnsafeBox | Box] = (),
    ) -> Spec:
        """The paper's PT-RAS task: start in S at t = 0, be in T at t = t_c, avoid U, stay in X."""
        t_c = _time("t_c", t_c)
        if not t_c > 0.0:
            raise SpecError(f"prescribed time t_c must be > 0, got {t_c}")
        us = tuple(u if isinstance(u, UnsafeBox) else UnsafeBox(u) for u in unsafe)
        return cls(X, (ReachWindow(S, 0.0, 0.0), ReachWindow(T, t_c, t_c)), us)

    # -- views --------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.X.n

    @property
    def t_c(self) -> float:
        return self.windows[-1].t_end

    @property
    def initial_set(self) -> Box:
        return self.windows[0].box

    @property
    def target_set(self) -> Box:
        return self.windows[-1].box

    def unsafe_at(self, t: float) -> list[Box]:
        return [u.at(t) for u in self.unsafe]

    def in_unsafe(self, x: ArrayLike, t: float) -> bool:
        """Whether x lies in the interior of some U_j(t)."""
        p = np.asarray(x, dtype=np.float64)
        for u in self.unsafe:
            b = u.at(t)
            if np.all(p > b.lower) and np.all(p < b.upper):
                return True
        return False

    def clearance(self, x: ArrayLike, t: float) -> float:
        """Euclidean distance from x to the nearest U_j(t) (inf without unsafe sets)."""
        p = np.asarray(x, dtype=np.float64)
        best = math.inf
        for u in self.unsafe:
            b = u.at(t)
            d = np.maximum(np.maximum(b.lower - p, p - b.upper), 0.0)
            best = min(best, float(np.linalg.norm(d)))
        return best

    # -- serialization ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "X": self.X.to_dict(),
            "windows": [w.to_dict() for w in self.windows],
            "unsafe": [u.to_dict() for u in self.unsafe],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Spec:
        """From the form of :meth:`to_dict` (``unsafe`` optional). Unknown keys raise
        :class:`SpecError` naming the key, its place and the nearest valid name."""
        f = _fields("spec", d, ("X", "windows"), ("unsafe",))
        windows = _items("spec", f, "windows")
        unsafe = _items("spec", f, "unsafe")
        return cls(
            _nested("X", Box.from_dict, f["X"]),
            tuple(
                _nested(f"windows[{i}]", ReachWindow.from_dict, w) for i, w in enumerate(windows)
            ),
            tuple(_nested(f"unsafe[{i}]", UnsafeBox.from_dict, u) for i, u in enumerate(unsafe)),
        )

    def to_json(self, **kwargs: Any) -> str:
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_json(cls, text: str) -> Spec:
        return cls.from_dict(json.loads(text))
