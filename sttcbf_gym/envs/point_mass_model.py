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
  the per-axis speed and acceleration bounds of the motion (:func:`motion_bounds`), the
  between-instant check (:func:`check_row`: the compiled loop of
  :mod:`sttcbf_gym.envs.motion_check`, the one that ``check_motion`` drives, with the exact
  positions of :func:`position_row`) behind a conservative screen (:func:`envelope_clear`),
  and one whole period of one row (:func:`advance_row`).
* **A Python row** for what cannot be compiled: a user's callable disturbance
  (:func:`user_knots`, the same sub-step loop as :func:`worst_knots`, calling the same
  :func:`const_motion`); its knots then go through :func:`advance_row` as well.
* **Reset**, written once (:class:`PointMassModel`): start validation (finite, length n, in X,
  strictly inside S), the x0-aware tube choice with b(0, x0) >= ``x0_barrier_threshold``
  and the disturbance draws, in the order the single env has always drawn them.
* **Step outcome** (:func:`step_outcome`): violation kind, termination, truncation, reward (0).

The screen and the rigorous check
---------------------------------
Over a period of length h with |y_i_dot| <= V_i, every position lies in the box
E = [min(p0, p1) - V h, max(p0, p1) + V h] (per axis). Every piece [a, b] that the motion
check (:func:`~sttcbf_gym.envs.motion_check.check_motion`, :func:`check_row`) examines has
its chord plus margin inside E: its exact end positions are within
V min(a - t0, t1 - a) <= V h / 2 of min/max(p0, p1), and its margin m <= V (b - a) / 2 <=
V h / 2. Hence, when E (padded by :data:`SCREEN_PAD`) lies in X and in every window active
in the period, and misses the hull of every unsafe box over the period, the check returns
"no violation, resolved" for that period: the screen only skips checks whose answer is
known. Every other period gets the check itself.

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
from typing import Any

import numpy as np
from gymnasium import spaces
from numba import njit
from numpy.typing import NDArray

from sttcbf_gym.barrier import STTBarrier, inner_box_radius
from sttcbf_gym.disturbance import (
    HOLD_STEPS,
    DisturbanceFn,
    check_disturbance_mode,
    checked_user_disturbance,
)
from sttcbf_gym.envs.motion_check import (
    MAX_EVALS,
    TIME_TOL,
    MotionCheck,
    MotionSets,
    motion_cuts,
    motion_push,
    motion_run,
    motion_scratch,
    motion_stack_size,
    motion_start,
    unsafe_box_axis,
)
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube
from sttcbf_gym.viability import DEFAULT_B_MARGIN, braking_synthesis_bounds

__all__ = [
    "BRAKING_FLOORS",
    "GIVEN",
    "MAX_OMEGA",
    "RANDOM",
    "SCREEN_PAD",
    "VIOLATIONS",
    "WORST",
    "PointMassModel",
    "advance_row",
    "check_row",
    "const_motion",
    "envelope_clear",
    "held_position",
    "hold_times_row",
    "motion_bounds",
    "next_time",
    "position_row",
    "random_state",
    "step_outcome",
    "time_grid",
    "user_knots",
    "verdict",
    "worst_knots",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
#: relative degree 2: half-width floors of the tube (multiples of width_need(0) / (2 rho),
#: docs/theory.md §10.6) tried in this order
BRAKING_FLOORS: tuple[float, ...] = (1.5, 1.15, 3.0)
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
    X: FloatArray, U_box: FloatArray, U_t: FloatArray, W_box: FloatArray, W_t: FloatArray,
) -> bool:
    """Whether the period certainly has no violation (the module docstring's screen).

    The sets are :class:`~sttcbf_gym.envs.motion_check.MotionSets` arrays; an unsafe box's
    hull over [t0, t1] is that of its positions at t0 and t1 (it moves linearly in
    clip(t, t_start, t_end)). False means: run the rigorous check."""
    n = p0.size
    h = t1 - t0
    for i in range(n):
        lo, hi = _envelope_axis(p0, p1, V, h, i)
        if lo < X[0, i] or hi > X[1, i]:
            return False
    for j in range(U_box.shape[0]):
        apart = False
        for i in range(n):  # (unsafe boxes are open)
            lo, hi = _envelope_axis(p0, p1, V, h, i)
            lo0, hi0 = unsafe_box_axis(U_box[j], U_t[j], t0, i)
            lo1, hi1 = unsafe_box_axis(U_box[j], U_t[j], t1, i)
            if hi <= min(lo0, lo1) or lo >= max(hi0, hi1):
                apart = True
                break
        if not apart:
            return False
    for k in range(W_box.shape[0]):
        if max(t0, W_t[k, 0]) > min(t1, W_t[k, 1]):
            continue  # not active in the period
        for i in range(n):
            lo, hi = _envelope_axis(p0, p1, V, h, i)
            if lo < W_box[k, 0, i] or hi > W_box[k, 1, i]:
                return False
    return True


@njit(cache=True, nogil=True, inline="always")
def _envelope_axis(
    p0: FloatArray, p1: FloatArray, V: FloatArray, h: float, i: int
) -> tuple[float, float]:
    """The screen's box E on axis i (padded)."""
    pad = V[i] * h + SCREEN_PAD
    return min(p0[i], p1[i]) - pad, max(p0[i], p1[i]) + pad


#: disturbance modes of :func:`advance_row`: smooth random, worst case, knots given (callable)
RANDOM, WORST, GIVEN = 0, 1, 2


@njit(cache=True, nogil=True)
def position_row(
    mode: int, y0: FloatArray, v0: FloatArray, u: FloatArray, om: FloatArray, ph: FloatArray,
    w_bar: float, t0: float, rd: int, hold: FloatArray, KY: FloatArray, KV: FloatArray,
    KW: FloatArray, t: float, y: FloatArray,
) -> None:
    """y(t) in the period: the closed form of :func:`random_state` (mode RANDOM) or of the
    held knots (:func:`held_position`)."""
    if mode == RANDOM:
        v = np.empty(y.size)
        random_state(y0, v0, u, om, ph, w_bar, t0, t, rd, y, v)
    else:
        held_position(hold, KY, KV, KW, u, t, rd, y)


@njit(cache=True, nogil=True)
def check_row(
    mode: int, y0: FloatArray, v0: FloatArray, u: FloatArray, om: FloatArray, ph: FloatArray,
    w_bar: float, t0: float, t1: float, rd: int, hold: FloatArray, KY: FloatArray,
    KV: FloatArray, KW: FloatArray, p1: FloatArray, V: FloatArray, A: FloatArray, has_A: bool,
    X: FloatArray, U_box: FloatArray, U_t: FloatArray, W_box: FloatArray, W_t: FloatArray,
    res: IntArray, miss: BoolArray, scratch: tuple[Any, ...],
) -> None:
    """The rigorous between-instant check of the period (what check_motion does, driven by
    the compiled :func:`position_row`): res = (outside X, unsafe, resolved), miss (n_windows,)
    the windows missed in the period; scratch: :func:`~sttcbf_gym.envs.motion_check.
    motion_scratch` buffers (a larger stack is made here if the period needs one)."""
    n = y0.size
    cuts, pts, stack, state, hit_u, _, req, work, p_mid = scratch
    count = motion_cuts(t0, t1, U_t, W_t, cuts)
    pts[0] = y0
    pts[count - 1] = p1
    for q in range(1, count - 1):
        position_row(mode, y0, v0, u, om, ph, w_bar, t0, rd, hold, KY, KV, KW, cuts[q], pts[q])
    cap = motion_stack_size(count - 1, t0, t1, TIME_TOL, MAX_EVALS)
    if cap > stack.shape[0]:
        stack = np.empty((cap, 2 + 2 * n))
    motion_start(cuts, count, pts, stack, state, hit_u, miss)
    while motion_run(stack, state, hit_u, miss, req, work, X, U_box, U_t, W_box, W_t, V, A,
                     has_A, True, TIME_TOL, MAX_EVALS):
        t_mid = 0.5 * (req[0] + req[1])
        position_row(mode, y0, v0, u, om, ph, w_bar, t0, rd, hold, KY, KV, KW, t_mid, p_mid)
        motion_push(stack, state, req, p_mid)
    res[0] = state[2]
    res[1] = 1 if hit_u.any() else 0
    res[2] = state[3]


@njit(cache=True, nogil=True)
def advance_row(
    y0: FloatArray, v0: FloatArray, u: FloatArray, t0: float, t1: float,
    om: FloatArray, ph: FloatArray, hold: FloatArray, C: FloatArray, w_bar: float, rd: int,
    mode: int, dt: float, KY: FloatArray, KV: FloatArray, KW: FloatArray,
    y1: FloatArray, v1: FloatArray, V: FloatArray, A: FloatArray, res: IntArray,
    miss: BoolArray,
    X: FloatArray, U_box: FloatArray, U_t: FloatArray, W_box: FloatArray, W_t: FloatArray,
    scratch: tuple[Any, ...],
) -> None:
    """One period of one row: (y1, v1) at t1, the motion bounds V, A (:func:`motion_bounds`)
    and the spec on the motion in between.

    mode RANDOM: the closed form of :func:`random_state`; WORST: the knots of
    :func:`worst_knots` (C: tube centre at the hold instants); GIVEN: KY, KV, KW already hold
    the knots (a callable disturbance, :func:`user_knots`). res = (outside X, unsafe,
    resolved), miss: windows missed; the screen (:func:`envelope_clear`) answers "none,
    resolved" where it can, :func:`check_row` everywhere else."""
    if mode == RANDOM:
        random_state(y0, v0, u, om, ph, w_bar, t0, t1, rd, y1, v1)
    else:
        if mode == WORST:
            worst_knots(y0, v0, u, hold, C, w_bar, rd, KY, KV, KW)
        H = hold.size - 1
        y1[:] = KY[H]
        v1[:] = KV[H]
    has_A = motion_bounds(u, v0, w_bar, dt, rd, mode == RANDOM, V, A)
    if envelope_clear(y0, y1, V, t0, t1, X, U_box, U_t, W_box, W_t):
        res[0], res[1], res[2] = 0, 0, 1
        miss[:] = False
        return
    check_row(mode, y0, v0, u, om, ph, w_bar, t0, t1, rd, hold, KY, KV, KW, y1, V, A, has_A,
              X, U_box, U_t, W_box, W_t, res, miss, scratch)


# ---------------------------------------------------------------------------------------------
# step outcome
# ---------------------------------------------------------------------------------------------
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


def verdict(res: IntArray, miss: BoolArray) -> MotionCheck:
    """The :class:`~sttcbf_gym.envs.motion_check.MotionCheck` of one row's (res, miss)."""
    missed = tuple(int(k) for k in np.flatnonzero(miss))
    return MotionCheck(bool(res[0]), bool(res[1]), missed, bool(res[2]))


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
        self.sets = MotionSets.of(spec.X, spec.unsafe, spec.windows)
        nu, nw = len(spec.unsafe), len(spec.windows)
        #: buffers of the single env's motion checks (reused every step)
        self.scratch = motion_scratch(self.n, nu, nw, motion_stack_size(
            1 + 2 * (nu + nw), 0.0, self.control_period, TIME_TOL, MAX_EVALS))
        self.fixed_tube = tube is not None
        self._tubes: dict[tuple[float, ...], Tube] = {}
        self._b0_seen: dict[tuple[int, bytes], tuple[Tube, float]] = {}
        self._centre = spec.initial_set.center.astype(np.float64)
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
        """The env's own tube for the start x0 (synthesized once per start). Relative degree
        2: the first of :data:`BRAKING_FLOORS` whose braking bounds admit a tube (a lower
        floor fits narrower windows, a higher one allows faster shrinking)."""
        key = tuple(x0.tolist())
        if key not in self._tubes:
            floors = BRAKING_FLOORS if self.relative_degree == 2 else (0.0,)
            for k, floor in enumerate(floors):
                kw: dict[str, Any] = {"max_rate": 0.5 * self.u_max}
                if self.relative_degree == 2:
                    kw.update(self.braking_tube_bounds(floor))
                try:
                    tube = synthesize_tube(
                        self.spec, x0=x0, a1=self.a1, a2=self.a2,
                        initial_barrier=INITIAL_BARRIER, **kw,
                    )
                    break
                except InfeasibleSpecError as exc:
                    if k == len(floors) - 1:
                        raise ValueError(
                            f"{what} = {x0.tolist()}: no certified tube starts there with "
                            f"b(0, x0) >= {self.x0_barrier_threshold:.4g} ({exc})"
                        ) from exc
            self._tubes[key] = tube
        return self._tubes[key]

    def braking_tube_bounds(self, floor_factor: float = BRAKING_FLOORS[0]) -> dict[str, Any]:
        """Relative degree 2: the tube's acceleration bound (0.3 u_max), the half-width floor
        and shrink-rate bound of the braking condition (docs/theory.md §10.6,
        :func:`~sttcbf_gym.viability.braking_synthesis_bounds`) and a start at rest
        (gamma_dot(0) = 0, the velocity starts at 0)."""
        accel = 0.3 * self.u_max
        rho = inner_box_radius(self.a1, self.a2, self.n, DEFAULT_B_MARGIN)
        r_min, shrink = braking_synthesis_bounds(
            self.u_max, self.disturbance_bound, self.control_period, rho, accel, floor_factor)
        return {"max_accel": accel, "min_half_width": r_min, "max_shrink": shrink,
                "initial_rate": np.zeros(self.n)}  # fmt: skip

    def start_tube(self, x0: FloatArray, what: str, current: Tube) -> Tube:
        """A tube on which b(0, x0) >= the threshold: ``current`` or one made for x0."""
        b0 = self._b0(current, x0)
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

    def _b0(self, tube: Tube, x0: FloatArray) -> float:
        """b(0, x0) on ``tube``, remembered per (tube, start): starts recur (the constructor's
        x0, the centre of S) and every reset of every row asks."""
        key = (id(tube), x0.tobytes())
        hit = self._b0_seen.get(key)
        if hit is not None and hit[0] is tube:
            return hit[1]
        b0 = float(STTBarrier(tube, self.a1, self.a2).value(0.0, x0))
        if len(self._b0_seen) >= 4096:
            self._b0_seen.clear()
        self._b0_seen[key] = (tube, b0)
        return b0

    def start(self, x0_option: Any, name: str) -> tuple[FloatArray, str]:
        """The start of an episode and how to name it in errors: the reset option (checked),
        else the constructor's x0, else the centre of S."""
        if x0_option is not None:
            return self.check_start(x0_option, name), name
        if self.x0 is not None:
            return self.x0.copy(), "x0"
        return self._centre.copy(), "the centre of S"

    def draw_disturbance(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """(om, ph) of the random disturbance, drawn at every reset (every mode draws them, so
        the generator advances alike): om_i ~ U[0.5, 3], ph_i ~ U[0, 2 pi)."""
        # one draw of 2n doubles r: Generator.uniform(low, high, n) is low + (high - low) r
        # on the next n doubles, so these are its values bit for bit, in its order
        r = rng.random(2 * self.n)
        om = MIN_OMEGA + (MAX_OMEGA - MIN_OMEGA) * r[: self.n]
        ph = 0.0 + (2 * np.pi - 0.0) * r[self.n :]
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
        """y(t) in the period (:func:`position_row`, for substeps and plots)."""
        H, n = hold.size - 1, self.n
        KY, KV, KW = knots if knots is not None else (np.empty((H + 1, n)),) * 2 + (
            np.empty((H, n)),)
        mode, wb, rd = self.mode, self.disturbance_bound, self.relative_degree

        def at(t: float) -> FloatArray:
            y = np.empty(n)
            position_row(mode, y0, v0, u, om, ph, wb, t0, rd, hold, KY, KV, KW, float(t), y)
            return y

        return at

    def advance(
        self, y0: FloatArray, v0: FloatArray, t0: float, u: FloatArray, om: FloatArray,
        ph: FloatArray, tube: Tube,
    ) -> tuple[FloatArray, FloatArray, float, MotionCheck]:
        """One period of one row from (t0, y0, v0) under the input u: (y1, v1, t1, check).

        The single env's step: :func:`advance_row`, the row the vector env runs N times
        (a callable disturbance's knots first, in Python: :func:`user_knots`)."""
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
        res, miss = np.empty(3, dtype=np.int64), np.empty(len(self.spec.windows), dtype=bool)
        advance_row(
            y0, v0, u, t0, t1, om, ph, hold, C, self.disturbance_bound, self.relative_degree,
            self.mode, self.control_period, KY, KV, KW, y1, v1, V, A, res, miss,
            *self.sets.args(), self.scratch,
        )
        return y1, v1, t1, verdict(res, miss)
