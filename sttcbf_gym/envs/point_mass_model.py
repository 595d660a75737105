"""The point mass's env model, written once: the rows that both front ends run.

:class:`~sttcbf_gym.envs.point_mass.PointMassEnv` is one row and
:class:`~sttcbf_gym.envs.point_mass_vector.PointMassVectorEnv` is N rows of the same model, so
their trajectories are equal by construction (the tests check bit equality).

What is here
------------
* **Row functions** (numba, ``cache=True``), each on one row of structure-of-arrays state
  (y, v: float64 (n,)): the time grid (:func:`next_time`, :func:`hold_times_row`), the exact
  motion over a held period under the random disturbance (:func:`random_state`) or a
  piecewise-constant one (:func:`const_motion`, :func:`worst_knots`, :func:`held_position`),
  the per-axis speed and acceleration bounds of the motion (:func:`motion_bounds`) and a
  conservative screen of the between-instant check (:func:`envelope_clear`).
* **Python rows** that cannot be compiled: a user's callable disturbance
  (:func:`user_knots`, the same sub-step loop as :func:`worst_knots`, calling the same
  :func:`const_motion`) and the rigorous between-instant check of
  :func:`sttcbf_gym.envs.motion_check.check_motion`, which runs only on rows the screen does
  not clear (:meth:`PointMassModel.check_row`).
* **Reset**, written once (:class:`PointMassModel`): start validation (finite, length n, in X,
  strictly inside S), the x0-aware tube choice with b(0, x0) >= ``x0_barrier_threshold``
  and the disturbance draws, in the order the single env has always drawn them.
* **Step outcome** (:func:`step_outcome`): violation kind, termination, truncation, reward (0).

The screen and the rigorous check
---------------------------------
Over a period of length h with |y_i_dot| <= V_i, every position lies in the box
E = [min(p0, p1) - V h, max(p0, p1) + V h] (per axis). Every piece [a, b] that
:func:`~sttcbf_gym.envs.motion_check.check_motion` examines has its chord plus margin inside E:
its exact end positions are within V min(a - t0, t1 - a) <= V h / 2 of min/max(p0, p1), and
its margin m <= V (b - a) / 2 <= V h / 2. Hence, when E (padded by :data:`SCREEN_PAD`) lies in
X and in every window active in the period, and misses the hull of every unsafe box over the
period, ``check_motion`` returns "no violation, resolved" for that period: the screen only
skips calls whose answer is known. Every other period gets ``check_motion`` itself.

The worst-case disturbance
--------------------------
w = -w_bar sign(db/dy_i) per axis (:func:`sttcbf_gym.disturbance.worst_case`). For the STT
barrier db/de_i = -softmax_i(z) phi'(e_i) with phi' odd, so sign(db/dy_i) = -sign(e_i) =
-sign(y_i - c_i(t)) (signed zeros included: a positive weight times phi'(+-0) = +-0), and the
compiled row uses w_i = w_bar copysign(1, y_i - c_i), which needs only the tube centre c at
the hold instants (tests compare it with ``worst_case`` on the barrier's gradient).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from numba import njit
from numpy.typing import NDArray

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.disturbance import (
    HOLD_STEPS,
    DisturbanceFn,
    check_disturbance_mode,
    checked_user_disturbance,
)
from sttcbf_gym.envs.motion_check import MotionCheck, check_motion
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube

__all__ = [
    "MAX_OMEGA",
    "SCREEN_PAD",
    "VIOLATIONS",
    "PointMassModel",
    "SpecArrays",
    "const_motion",
    "envelope_clear",
    "held_position",
    "hold_times_row",
    "motion_bounds",
    "next_time",
    "random_state",
    "step_outcome",
    "time_grid",
    "user_knots",
    "worst_knots",
]

FloatArray = NDArray[np.float64]
#: fraction of max b that a start must reach: the level synthesize_tube guarantees for its x0
INITIAL_BARRIER = 0.25
#: largest frequency of the random disturbance (rad/s): |w_i_dot| <= it * w_bar
MAX_OMEGA = 3.0
#: smallest frequency of the random disturbance (rad/s)
MIN_OMEGA = 0.5
#: padding of the screen's box (m): far above the rounding of check_motion's arithmetic
SCREEN_PAD = 1e-9
# the last step ends at t_c exactly when it lands this close (its windows count)
_T_SNAP = 1e-9


# ---------------------------------------------------------------------------------------------
# time grid
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def next_time(t: float, dt: float, t_c: float) -> float:
    """The end of the period that starts at t (t + dt, snapped to t_c within 1e-9)."""
    t1 = t + dt
    if abs(t1 - t_c) <= _T_SNAP:
        return t_c
    return t1


@njit(cache=True, nogil=True)
def hold_times_row(t0: float, t1: float, out: FloatArray) -> None:
    """The HOLD_STEPS + 1 sub-step instants of [t0, t1] (ends exact), as
    :func:`sttcbf_gym.disturbance.hold_times`."""
    H = out.size - 1
    h = (t1 - t0) / H
    for j in range(H):
        out[j] = t0 + j * h
    out[H] = t1


def time_grid(t_c: float, dt: float) -> FloatArray:
    """The control instants an episode visits: 0, next_time(0), ... up to t_c - 1e-9."""
    times = [0.0]
    while times[-1] < t_c - _T_SNAP:
        times.append(next_time(times[-1], dt, t_c))
    return np.array(times)


# ---------------------------------------------------------------------------------------------
# motion over a held period
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def random_state(
    y0: FloatArray, v0: FloatArray, u: FloatArray, om: FloatArray, ph: FloatArray,
    w_bar: float, t0: float, t: float, rd: int, y: FloatArray, v: FloatArray,
) -> None:
    """(y, v)(t) from (y0, v0) at t0 under u and w_i = w_bar sin(om_i s + ph_i).

    Degree 1: y = y0 + tau u + int w; degree 2 also v = v0 + tau u + int w and
    y = y0 + tau v0 + tau^2 u / 2 + int int w (tau = t - t0, closed forms)."""
    tau = t - t0
    half = 0.5 * tau * tau
    for i in range(y0.size):
        wi = 0.0
        wi2 = 0.0
        if w_bar != 0.0:
            c0 = math.cos(om[i] * t0 + ph[i])
            # int_{t0}^{t} w
            wi = w_bar * (c0 - math.cos(om[i] * t + ph[i])) / om[i]
            if rd == 2:
                # int_{t0}^{t} int_{t0}^{s} w = int (cos(om t0 + ph) - cos(om s + ph)) / om ds
                wi2 = w_bar * (
                    tau * c0 / om[i]
                    - (math.sin(om[i] * t + ph[i]) - math.sin(om[i] * t0 + ph[i]))
                    / (om[i] * om[i])
                )
        if rd == 1:
            y[i] = y0[i] + tau * u[i] + wi
            v[i] = v0[i]
        else:
            y[i] = y0[i] + tau * v0[i] + half * u[i] + wi2
            v[i] = v0[i] + tau * u[i] + wi


@njit(cache=True, nogil=True)
def const_motion(
    y0: FloatArray, v0: FloatArray, a: FloatArray, tau: float, rd: int,
    y: FloatArray, v: FloatArray,
) -> None:
    """Motion over tau under a constant rate (degree 1) or acceleration (degree 2) a."""
    half = 0.5 * tau * tau
    for i in range(y0.size):
        if rd == 1:
            y[i] = y0[i] + tau * a[i]
            v[i] = v0[i]
        else:
            y[i] = y0[i] + tau * v0[i] + half * a[i]
            v[i] = v0[i] + tau * a[i]


@njit(cache=True, nogil=True)
def worst_knots(
    y0: FloatArray, v0: FloatArray, u: FloatArray, hold: FloatArray, C: FloatArray,
    w_bar: float, rd: int, KY: FloatArray, KV: FloatArray, KW: FloatArray,
) -> None:
    """Knots of the period under the worst-case disturbance held on each sub-step.

    hold (H + 1,): the sub-step instants; C (H, n): the tube centre at min(hold[j], t_c).
    Fills KY, KV (H + 1, n): y, v at the instants and KW (H, n): the held w_j =
    w_bar copysign(1, y_j - c_j) (the module docstring shows it is -w_bar sign(db/dy))."""
    n = y0.size
    KY[0, :] = y0
    KV[0, :] = v0
    a = np.empty(n)
    for j in range(hold.size - 1):
        for i in range(n):
            KW[j, i] = w_bar * math.copysign(1.0, KY[j, i] - C[j, i])
            a[i] = u[i] + KW[j, i]
        const_motion(KY[j], KV[j], a, hold[j + 1] - hold[j], rd, KY[j + 1], KV[j + 1])


def user_knots(
    fn: DisturbanceFn, y0: FloatArray, v0: FloatArray, u: FloatArray, hold: FloatArray,
    w_bar: float, rd: int, KY: FloatArray, KV: FloatArray, KW: FloatArray,
) -> None:
    """:func:`worst_knots` with a user's callable w(t, state) (Python: it calls the user),
    each value checked by :func:`~sttcbf_gym.disturbance.checked_user_disturbance`; the
    state passed is y (degree 1) or (y, y_dot) (degree 2)."""
    n = y0.size
    KY[0, :] = y0
    KV[0, :] = v0
    for j in range(hold.size - 1):
        state = KY[j] if rd == 1 else np.concatenate([KY[j], KV[j]])
        KW[j, :] = checked_user_disturbance(fn, float(hold[j]), state, n, w_bar)
        tau = float(hold[j + 1] - hold[j])
        const_motion(KY[j], KV[j], u + KW[j], tau, rd, KY[j + 1], KV[j + 1])


@njit(cache=True, nogil=True)
def held_position(
    hold: FloatArray, KY: FloatArray, KV: FloatArray, KW: FloatArray, u: FloatArray,
    t: float, rd: int, y: FloatArray,
) -> None:
    """y(t) in the period of the knots (closed form on the sub-step that holds t)."""
    j = hold.size - 2
    while j > 0 and hold[j] > t:
        j -= 1
    n = u.size
    a = np.empty(n)
    for i in range(n):
        a[i] = u[i] + KW[j, i]
    v = np.empty(n)
    const_motion(KY[j], KV[j], a, t - hold[j], rd, y, v)


@njit(cache=True, nogil=True)
def motion_bounds(
    u: FloatArray, v0: FloatArray, w_bar: float, dt: float, rd: int, smooth: bool,
    V: FloatArray, A: FloatArray,
) -> bool:
    """Per-axis bounds over the period: V on |y_dot|, A on |y_ddot|; returns whether A holds.

    Degree 1: V = |u| + w_bar, A = MAX_OMEGA w_bar when the disturbance is the smooth random
    one (y_ddot = w_dot); a held disturbance jumps (y_dot jumps): no A. Degree 2:
    V = |v0| + dt (|u| + w_bar), A = |u| + w_bar (y_ddot = u + w)."""
    for i in range(u.size):
        au = abs(u[i])
        if rd == 1:
            V[i] = au + w_bar
            A[i] = MAX_OMEGA * w_bar
        else:
            V[i] = abs(v0[i]) + dt * (au + w_bar)
            A[i] = au + w_bar
    return rd == 2 or smooth


@njit(cache=True, nogil=True)
def envelope_clear(
    p0: FloatArray, p1: FloatArray, V: FloatArray, t0: float, t1: float,
    X_lo: FloatArray, X_hi: FloatArray, SU_lo: FloatArray, SU_hi: FloatArray,
    W_lo: FloatArray, W_hi: FloatArray, W_t: FloatArray,
) -> bool:
    """Whether the period certainly has no violation (the module docstring's screen).

    SU_* (n_unsafe, n): each unsafe box's hull over [t0, t1] (:meth:`UnsafeBox.swept
    <sttcbf_gym.spec.UnsafeBox.swept>`); W_* (n_windows, n) the window boxes, W_t
    (n_windows, 2) their (t_start, t_end). False means: run check_motion."""
    n = p0.size
    h = t1 - t0
    lo = np.empty(n)
    hi = np.empty(n)
    for i in range(n):
        pad = V[i] * h + SCREEN_PAD
        lo[i] = min(p0[i], p1[i]) - pad
        hi[i] = max(p0[i], p1[i]) + pad
        if lo[i] < X_lo[i] or hi[i] > X_hi[i]:
            return False
    for j in range(SU_lo.shape[0]):
        apart = False
        for i in range(n):
            if hi[i] <= SU_lo[j, i] or lo[i] >= SU_hi[j, i]:  # (unsafe boxes are open)
                apart = True
                break
        if not apart:
            return False
    for k in range(W_lo.shape[0]):
        if max(t0, W_t[k, 0]) > min(t1, W_t[k, 1]):
            continue  # not active in the period
        for i in range(n):
            if lo[i] < W_lo[k, i] or hi[i] > W_hi[k, i]:
                return False
    return True


#: disturbance modes of :func:`advance_row`: smooth random, worst case, knots given (callable)
RANDOM, WORST, GIVEN = 0, 1, 2


@njit(cache=True, nogil=True)
def advance_row(
    y0: FloatArray, v0: FloatArray, u: FloatArray, t0: float, t1: float,
    om: FloatArray, ph: FloatArray, hold: FloatArray, C: FloatArray, w_bar: float, rd: int,
    mode: int, dt: float, KY: FloatArray, KV: FloatArray, KW: FloatArray,
    y1: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray,
    X_lo: FloatArray, X_hi: FloatArray, SU_lo: FloatArray, SU_hi: FloatArray,
    W_lo: FloatArray, W_hi: FloatArray, W_t: FloatArray,
) -> bool:
    """One period of one row: (y1, v1) at t1, the bounds V, A and the screen's verdict.

    mode RANDOM: the closed form of :func:`random_state`; WORST: the knots of
    :func:`worst_knots` (C: tube centre at the hold instants); GIVEN: KY, KV, KW already hold
    the knots (a callable disturbance, :func:`user_knots`). Returns True when the screen
    (:func:`envelope_clear`) clears the period, False when check_motion must decide."""
    if mode == RANDOM:
        random_state(y0, v0, u, om, ph, w_bar, t0, t1, rd, y1, v1)
    else:
        if mode == WORST:
            worst_knots(y0, v0, u, hold, C, w_bar, rd, KY, KV, KW)
        H = hold.size - 1
        y1[:] = KY[H]
        v1[:] = KV[H]
    motion_bounds(u, v0, w_bar, dt, rd, mode == RANDOM, V, A)
    return envelope_clear(y0, y1, V, t0, t1, X_lo, X_hi, SU_lo, SU_hi, W_lo, W_hi, W_t)


# ---------------------------------------------------------------------------------------------
# spec as arrays, step outcome
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpecArrays:
    """The spec's X and windows as float64 arrays for the compiled rows, and the unsafe
    boxes' hulls over a period (see :func:`envelope_clear`)."""

    spec: Spec
    X_lo: FloatArray
    X_hi: FloatArray
    W_lo: FloatArray
    W_hi: FloatArray
    W_t: FloatArray

    @classmethod
    def of(cls, spec: Spec) -> SpecArrays:
        n, ws = spec.n, spec.windows

        def stack(rows: list[Any], width: int) -> FloatArray:
            return np.ascontiguousarray(np.array(rows, dtype=np.float64).reshape(-1, width))

        return cls(
            spec, spec.X.lower.astype(np.float64), spec.X.upper.astype(np.float64),
            stack([w.box.lower for w in ws], n), stack([w.box.upper for w in ws], n),
            stack([(w.t_start, w.t_end) for w in ws], 2),
        )

    def swept(self, t0: float, t1: float) -> tuple[FloatArray, FloatArray]:
        """(lower, upper) (n_unsafe, n): each unsafe box's hull over [t0, t1]."""
        n = self.spec.n
        lo, hi = np.empty((len(self.spec.unsafe), n)), np.empty((len(self.spec.unsafe), n))
        for j, u in enumerate(self.spec.unsafe):
            lo[j], hi[j] = u.swept(t0, t1)
        return lo, hi

    def args(self, t0: float, t1: float) -> tuple[FloatArray, ...]:
        """The set arrays of the period [t0, t1] in the order :func:`envelope_clear` takes them."""
        return (self.X_lo, self.X_hi, *self.swept(t0, t1), self.W_lo, self.W_hi, self.W_t)


#: violation kinds by code (:func:`step_outcome`)
VIOLATIONS: tuple[str | None, ...] = (None, "outside_X", "unsafe", "missed_window")


def step_outcome(
    outside: Any, unsafe: Any, missed: Any, at_tc: Any
) -> tuple[Any, Any, Any, Any]:
    """(violation code, terminated, truncated, reward) of steps, on scalars or (N,) arrays.

    The code indexes :data:`VIOLATIONS`: the first of outside_X, unsafe, missed_window (any
    window missed in this step). Terminated: the motion left X or entered an unsafe box;
    truncated: t_c reached otherwise; reward always 0 (the env exists for the shield, not for
    learning)."""
    out, uns = np.asarray(outside, dtype=bool), np.asarray(unsafe, dtype=bool)
    miss, end = np.asarray(missed, dtype=bool), np.asarray(at_tc, dtype=bool)
    code = np.where(out, 1, np.where(uns, 2, np.where(miss, 3, 0)))
    terminated = out | uns
    truncated = end & ~terminated
    return code, terminated, truncated, np.zeros(code.shape)


CLEAR = MotionCheck(False, False, (), True)


# ---------------------------------------------------------------------------------------------
# the model: parameters, reset, the Python part of a step
# ---------------------------------------------------------------------------------------------
class PointMassModel:
    """Parameters of a point-mass env and the parts of reset and step shared by its front ends.

    Arguments are validated here (same meaning as :class:`~sttcbf_gym.envs.point_mass.
    PointMassEnv`). Holds the per-start tube cache (x0-aware synthesis)."""

    def __init__(
        self,
        spec: Spec,
        relative_degree: int,
        control_period: float,
        u_max: float,
        disturbance_bound: float,
        tube: Tube | None,
        x0: Any,
        disturbance: str | DisturbanceFn,
    ) -> None:
        if relative_degree not in (1, 2):
            raise ValueError(f"relative_degree must be 1 or 2, got {relative_degree!r}")
        for name, v in (("control_period", control_period), ("u_max", u_max)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")
        if not (math.isfinite(disturbance_bound) and disturbance_bound >= 0):
            raise ValueError(
                f"disturbance_bound must be finite and >= 0, got {disturbance_bound!r}"
            )
        if tube is not None and (not isinstance(tube, Tube) or tube.spec != spec):
            raise ValueError("tube must be a Tube synthesized for this env's spec")
        self.spec = spec
        self.n = spec.n
        self.relative_degree = int(relative_degree)
        self.control_period = float(control_period)
        self.u_max = float(u_max)
        self.disturbance_bound = float(disturbance_bound)
        self.disturbance_mode = check_disturbance_mode(disturbance)
        self.a1 = self.a2 = 2.0
        self.x0_barrier_threshold = INITIAL_BARRIER * (1.0 - math.log(self.n) / self.a1)
        self.arrays = SpecArrays.of(spec)
        self.fixed_tube = tube is not None
        self._tubes: dict[tuple[float, ...], Tube] = {}
        self.x0 = None if x0 is None else self.check_start(x0, "x0")
        if tube is None:
            start = self.x0 if self.x0 is not None else spec.initial_set.center
            tube = self.tube_for(start, "x0" if x0 is not None else "the centre of S")
        self.tube: Tube = tube  # the tube every row starts with

    @property
    def smooth(self) -> bool:
        """Whether the disturbance is the smooth random one (else held per sub-step)."""
        return self.disturbance_mode == "random"

    @property
    def mode(self) -> int:
        """The disturbance mode as :func:`advance_row` takes it: RANDOM, WORST or GIVEN."""
        if self.disturbance_mode == "random":
            return RANDOM
        return WORST if self.disturbance_mode == "worst" else GIVEN

    # -- spaces --------------------------------------------------------------------------------
    def action_space(self) -> spaces.Box:
        """``Box(-1, 1, (n,), float32)``, scaled to [-u_max, u_max]^n."""
        return spaces.Box(-1.0, 1.0, (self.n,), dtype=np.float32)

    def observation_space(self) -> spaces.Box:
        """``Box(-inf, inf, (n rd + 1,), float32)``: y, v (degree 2 only), t / t_c."""
        dim = self.n * self.relative_degree + 1
        return spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)

    # -- reset ---------------------------------------------------------------------------------
    def check_start(self, x0: Any, name: str) -> FloatArray:
        """x0 as a float vector: finite, of length n, in X, strictly inside S; else ValueError."""
        try:
            arr = np.array(x0, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a numeric vector, got {x0!r}") from None
        if arr.shape != (self.n,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be a finite vector of length {self.n}, got {x0!r}")
        spec = self.spec
        if not spec.X.contains(arr):
            raise ValueError(f"{name} = {arr.tolist()} is outside the state space X {spec.X!r}")
        S = spec.initial_set
        if not (np.all(arr > S.lower) and np.all(arr < S.upper)):
            raise ValueError(
                f"{name} = {arr.tolist()} is not strictly inside the initial set {S!r}"
            )
        return arr

    def tube_for(self, x0: FloatArray, what: str) -> Tube:
        """The env's own tube for the start x0 (synthesized once per start)."""
        key = tuple(x0.tolist())
        if key not in self._tubes:
            kw: dict[str, Any] = {"max_rate": 0.5 * self.u_max}
            if self.relative_degree == 2:
                kw["max_accel"] = 0.3 * self.u_max
            try:
                tube = synthesize_tube(
                    self.spec, x0=x0, a1=self.a1, a2=self.a2,
                    initial_barrier=INITIAL_BARRIER, **kw,
                )
            except InfeasibleSpecError as exc:
                raise ValueError(
                    f"{what} = {x0.tolist()}: no certified tube starts there with b(0, x0) >= "
                    f"{self.x0_barrier_threshold:.4g} ({exc})"
                ) from exc
            self._tubes[key] = tube
        return self._tubes[key]

    def start_tube(self, x0: FloatArray, what: str, current: Tube) -> Tube:
        """A tube on which b(0, x0) >= the threshold: ``current`` or one made for x0."""
        b0 = float(STTBarrier(current, self.a1, self.a2).value(0.0, x0))
        if b0 >= self.x0_barrier_threshold:
            return current
        if self.fixed_tube:
            raise ValueError(
                f"{what} = {x0.tolist()} has b(0, x0) = {b0:.4g} < {self.x0_barrier_threshold:.4g}"
                " (x0_barrier_threshold) on the given tube; pass a start inside its C(0) or "
                "let the env synthesize its tube (tube=None)"
            )
        tube = self.tube_for(x0, what)
        b0 = float(STTBarrier(tube, self.a1, self.a2).value(0.0, x0))
        if not b0 >= self.x0_barrier_threshold:  # pragma: no cover - the synthesis guarantees it
            raise ValueError(f"{what} = {x0.tolist()}: synthesized tube has b(0, x0) = {b0:.4g}")
        return tube

    def start(self, x0_option: Any, name: str) -> tuple[FloatArray, str]:
        """The start of an episode and how to name it in errors: the reset option (checked),
        else the constructor's x0, else the centre of S."""
        if x0_option is not None:
            return self.check_start(x0_option, name), name
        if self.x0 is not None:
            return self.x0.copy(), "x0"
        return self.spec.initial_set.center.astype(np.float64).copy(), "the centre of S"

    def draw_disturbance(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """(om, ph) of the random disturbance, drawn at every reset (every mode draws them, so
        the generator advances alike): om_i ~ U[0.5, 3], ph_i ~ U[0, 2 pi)."""
        om = rng.uniform(MIN_OMEGA, MAX_OMEGA, self.n)
        ph = rng.uniform(0.0, 2 * np.pi, self.n)
        return om, ph

    # -- the Python part of a step ---------------------------------------------------------------
    def centres(self, tube: Tube, hold: FloatArray) -> FloatArray:
        """(len(hold) - 1, n): the tube centre at min(hold[j], t_c), for :func:`worst_knots`."""
        return np.ascontiguousarray(tube.center_radius(np.minimum(hold[:-1], tube.t_c), 0)[0])

    def knots(
        self, y0: FloatArray, v0: FloatArray, u: FloatArray, hold: FloatArray, C: FloatArray | None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(KY, KV, KW) of a period under a held disturbance ("worst" with C, or the callable)."""
        H, n = hold.size - 1, self.n
        KY, KV, KW = np.empty((H + 1, n)), np.empty((H + 1, n)), np.empty((H, n))
        wb, rd = self.disturbance_bound, self.relative_degree
        if self.disturbance_mode == "worst":
            assert C is not None
            worst_knots(y0, v0, u, hold, C, wb, rd, KY, KV, KW)
        else:
            user_knots(self.disturbance_mode, y0, v0, u, hold, wb, rd, KY, KV, KW)  # type: ignore[arg-type]
        return KY, KV, KW

    def position_fn(
        self, y0: FloatArray, v0: FloatArray, u: FloatArray, t0: float, om: FloatArray,
        ph: FloatArray, hold: FloatArray, knots: tuple[FloatArray, ...] | None,
    ) -> Callable[[float], FloatArray]:
        """y(t) in the period (the compiled closed forms, for check_motion and substeps)."""
        rd, wb = self.relative_degree, self.disturbance_bound

        if knots is None:
            def at(t: float) -> FloatArray:
                y, v = np.empty(self.n), np.empty(self.n)
                random_state(y0, v0, u, om, ph, wb, t0, float(t), rd, y, v)
                return y
        else:
            KY, KV, KW = knots

            def at(t: float) -> FloatArray:
                y = np.empty(self.n)
                held_position(hold, KY, KV, KW, u, float(t), rd, y)
                return y

        return at

    def rigorous(
        self, y0: FloatArray, v0: FloatArray, u: FloatArray, t0: float, t1: float,
        om: FloatArray, ph: FloatArray, hold: FloatArray,
        knots: tuple[FloatArray, FloatArray, FloatArray] | None,
        p1: FloatArray, V: FloatArray, A: FloatArray,
    ) -> MotionCheck:
        """The rigorous between-instant check of one period that the screen did not clear:
        :func:`~sttcbf_gym.envs.motion_check.check_motion` on the exact motion (the held
        modes' knots, or None for the random mode)."""
        has_A = self.relative_degree == 2 or self.smooth  # as motion_bounds says
        spec = self.spec
        return check_motion(
            spec.X, spec.unsafe, spec.windows, t0, t1, y0, p1, V,
            position=self.position_fn(y0, v0, u, t0, om, ph, hold, knots),
            accel_bound=A if has_A else None,
        )

    def advance(
        self, y0: FloatArray, v0: FloatArray, t0: float, u: FloatArray, om: FloatArray,
        ph: FloatArray, tube: Tube,
    ) -> tuple[FloatArray, FloatArray, float, MotionCheck]:
        """One period of one row from (t0, y0, v0) under the input u: (y1, v1, t1, check).

        The single env's step: :func:`advance_row` (the row the vector env runs N times),
        then check_motion if the screen did not clear the period."""
        t1 = next_time(t0, self.control_period, self.spec.t_c)
        H, n = HOLD_STEPS, self.n
        hold = np.empty(H + 1)
        hold_times_row(t0, t1, hold)
        KY, KV, KW = np.empty((H + 1, n)), np.empty((H + 1, n)), np.empty((H, n))
        C = self.centres(tube, hold) if self.mode == WORST else np.empty((H, n))
        if self.mode == GIVEN:
            user_knots(self.disturbance_mode, y0, v0, u, hold,  # type: ignore[arg-type]
                       self.disturbance_bound, self.relative_degree, KY, KV, KW)
        y1, v1, V, A = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        clear = advance_row(
            y0, v0, u, t0, t1, om, ph, hold, C, self.disturbance_bound, self.relative_degree,
            self.mode, self.control_period, KY, KV, KW, y1, v1, V, A, *self.arrays.args(t0, t1),
        )
        if clear:
            return y1, v1, t1, CLEAR
        knots = None if self.mode == RANDOM else (KY, KV, KW)
        return y1, v1, t1, self.rigorous(y0, v0, u, t0, t1, om, ph, hold, knots, y1, V, A)
