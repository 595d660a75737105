"""The omnidirectional robot's env model, written once for its two front ends.

:class:`~sttcbf_gym.envs.omni_robot.OmniRobotPTRASEnv` (one robot) and
:class:`~sttcbf_gym.envs.omni_robot_vector.OmniRobotPTRASVectorEnv` (N robots) are front
ends of this model: the single env is row 0 of the same arrays the vector env holds N rows
of, and both call the same compiled row functions, so equal seeds and actions give equal
trajectories by construction.

* **Row arrays.** Per robot, one row of each of: ``Z`` (N, NZ) float64 (state, time and
  episode bookkeeping, columns ``Z_*``), ``IS`` (N, NI) int64 (step index, tube slot, reached,
  left T: columns ``I_*``), ``DW`` (N, ND) float64 (the random disturbance's integration
  tables, columns ``D_*``) and ``DIST`` (N, 27) (its amplitudes, frequencies, phases). Tube
  values at the control instants come from a per-slot table (``env_rows``, row
  ``slot * K1 + k``: c1, c2, r1, r2, c1_dot, c2_dot), the unsafe boxes from a per-slot
  array ``boxes`` (slots, nb, 8): lo1, lo2, hi1, hi2, w1, w2, t_start, t_end.
* **Compiled row functions** (numba, ``cache=True``): :func:`propagate` (the held-input
  integration under the random disturbance), :func:`judge_row` (spec checks at the instant
  and the envelope flag of the motion between the instants, reward, episode end),
  :func:`observe_row` (observation and b), :func:`setup_row` (a reset row) and
  :func:`period_state` (the state at any time of a period, for the exact check between the
  instants and for ``trajectory``).
* **Reset** (start sampling, start validation, start-cell tube choice, random layouts, the
  disturbance draws): :class:`StartChooser`, one object per env.
* **Held disturbances** ("worst", callables; the single env only): :func:`held_motion`,
  :func:`held_plan` and the motion check :func:`motion_violation`.

Integration under the random disturbance w_j(t) = sum_m A_jm sin(om_jm t + ph_jm):
theta(s) = theta + om s + int_0^s w3 is closed form, int_0^h R(theta(s)) (v1, v2) ds uses
the 5-node Gauss-Legendre rule, the position's disturbance integral is closed form. float64
``cos``/``sin`` are avoided on the hot path: the 9 harmonics are phasors P = e^{i (om t +
ph)} advanced by one rotation e^{i om dt} per step, the heading's cosine and sine are
rotated by the heading increment, and the node angles use a short Taylor series of the
small in-period angle (:class:`SmallAngle`; libm beyond the series' range).
"""

from __future__ import annotations

import itertools
import math
from bisect import bisect_right
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit
from numpy.polynomial.legendre import leggauss
from numpy.typing import NDArray

from sttcbf_gym import compile_notice
from sttcbf_gym.barrier import b_of_error as barrier_b_of_error
from sttcbf_gym.disturbance import checked_user_disturbance, hold_times, worst_case
from sttcbf_gym.envs.layouts import random_obstacles, with_obstacles
from sttcbf_gym.envs.motion_check import check_motion
from sttcbf_gym.spec import Box, Spec
from sttcbf_gym.tube import DEGREE, InfeasibleSpecError, Tube
from sttcbf_gym.viability import synthesize_viable_tube

__all__ = [
    "ACTION_TOL",
    "MAX_HARMONIC_OMEGA",
    "OBS_HIGH",
    "OBS_LOW",
    "OBS_NAMES",
    "RESET_OPTIONS",
    "START_TUBES",
    "SmallAngle",
    "StartChooser",
    "TubeTable",
    "held_motion",
    "held_plan",
    "model_params",
    "motion_violation",
    "period_state",
    "setup_rows",
    "step_rows",
]

compile_notice.install()

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

TWO_PI = 2.0 * math.pi
# Gauss-Legendre rule mapped to [0, 1] (5 nodes, exact to degree 9)
_gx, _gw = leggauss(5)
GL_U = 0.5 * (1.0 + _gx)
GL_W = 0.5 * _gw
ACTION_TOL = 1e-6
N_HARMONICS = 3
NW = 3 * N_HARMONICS  # harmonics of the disturbance: 3 components x 3, harmonic jm = 3 j + m
# largest harmonic frequency of the random disturbance (rad/s): |w_j_dot| <= it * w_bar
MAX_HARMONIC_OMEGA = 3.0
MAX_LAYOUT_TRIES = 20
MAX_X0_TRIES = 20
MAX_X0_DRAWS = 1000
X0_SAMPLING = ("uniform", "barrier")
#: the options of reset(options=...) (the vector env adds "reset_mask")
RESET_OPTIONS: tuple[str, ...] = ("x0", "theta0")
# Tubes for cells of starts, shared by every env with the same task and options
# (key: task JSON, synthesis options, cells, cell index). Bounded: oldest entries are dropped.
START_TUBES: dict[tuple[Any, ...], Any] = {}
START_TUBES_MAX = 4096

#: names of the observation entries, in order
OBS_NAMES: tuple[str, ...] = (
    "x1_norm", "x2_norm", "sin_theta", "cos_theta", "t_over_tc", "e1", "e2", "r1_norm",
    "r2_norm", "c1_dot_norm", "c2_dot_norm", "b", "dx1_target_norm", "dx2_target_norm",
)  # fmt: skip
OBS_LOW = np.array([-1, -1, -1, -1, 0, -3, -3, 0, 0, -1, -1, -1, -1, -1], dtype=np.float32)
OBS_HIGH = np.array([1, 1, 1, 1, 1, 3, 3, 1, 1, 1, 1, 1, 1, 1], dtype=np.float32)
N_OBS = 14

# -- columns of the row arrays ------------------------------------------------------------------
Z_X1, Z_X2, Z_TH, Z_CTH, Z_STH, Z_T, Z_DPREV, Z_CLEAR, Z_REACH_T, Z_B = range(10)
NZ = 10
I_K, I_SLOT, I_REACHED, I_LEFT = range(4)
NI = 4
# DW: B = A / om (9), P = e^{i (om t + ph)} real and imaginary parts (9 + 9), one period's
# rotation e^{i om dt} (9 + 9), heading harmonics at the Gauss-Legendre nodes s_j = u_j dt:
# int_0^s_j w3 = sum_m Zc_mj Re(P_3m) + Zs_mj Im(P_3m) (15 + 15, index 5 m + j)
D_B, D_PR, D_PI, D_RR, D_RI, D_ZC, D_ZS = 0, 9, 18, 27, 36, 45, 60
ND = 75
# DIST: amplitude, frequency, phase of each harmonic
W_AMP, W_OM, W_PH = 0, 9, 18
# step outputs: R (N, 2) float64, F (N, NF) bool
R_REWARD, R_B = 0, 1
F_TERM, F_TRUNC, F_SUCC, F_VIOL, F_OUT, F_UNSAFE, F_NEAR = range(7)
NF = 7
# parameters (model_params): fp float64, ip int64, ser (4, L) Taylor coefficients
P_VMAX, P_OMMAX, P_BOUND, P_A1, P_A2, P_TC0, P_TC1 = range(7)
P_X, P_T, P_XC, P_XIH, P_XI = 7, 11, 15, 17, 19  # (4, 4, 2, 2, 2 entries)
P_INVTC, P_IV, P_WBAR, P_WDBAR, P_H, P_HBOUND = range(21, 27)
NP = 27
Q_WON, Q_USE, Q_NSTEPS, Q_STAY, Q_MAXEP, Q_USEH, Q_K1, Q_NC, Q_NS, Q_NHC, Q_NHS = range(11)
NQ = 11

# |x| <= _POLY_MAX: the Taylor series of cos/sin is used instead of libm's cos/sin
_POLY_MAX = 0.5
_POLY_TOL = 2.0**-58


# =============================================================================================
# tube values as Python floats (start checks) and at the control instants (the row functions)
# =============================================================================================
class TubeTable:
    """Per-span cubic coefficients of the tube centre c and half-width r, as Python floats.

    Built from the public :meth:`Tube.evaluate` (values and first two derivatives at each
    span's start, second derivative at its midpoint); evaluation mirrors
    :meth:`Tube.evaluate_scalar` (the tube is held, with zero derivatives, outside [0, t_c]).
    """

    __slots__ = ("_instants", "row0", "rows", "starts", "t_c")

    def __init__(self, tube: Tube) -> None:
        if tube.n != 2:
            raise ValueError(f"the omni robot needs a 2-D tube, got n = {tube.n}")
        K = tube.n_spans
        starts = np.asarray(tube.knots[DEGREE : DEGREE + K], dtype=np.float64)
        ends = np.asarray(tube.knots[DEGREE + 1 : DEGREE + K + 1], dtype=np.float64)
        mids = 0.5 * (starts + ends)
        y, yd, ydd = tube.evaluate(starts, order=2)
        ydd_mid = tube.evaluate(mids, order=2)[2]
        a3 = (ydd_mid - ydd) / (6.0 * (mids - starts))[:, None]
        coef = np.stack([y, yd, 0.5 * ydd, a3], axis=1)  # (K, 4, 4): span, power, column
        lo, hi = coef[:, :, :2], coef[:, :, 2:]
        c = 0.5 * (hi + lo)
        r = 0.5 * (hi - lo)
        # row: c1 a0..a3, c2 a0..a3, r1 a0..a3, r2 a0..a3
        flat = np.concatenate([c[:, :, 0], c[:, :, 1], r[:, :, 0], r[:, :, 1]], axis=1)  # (K, 16)
        self.rows: list[list[float]] = flat.tolist()
        self.starts: list[float] = starts.tolist()
        self.t_c = float(tube.t_c)
        self.row0 = self(0.0)
        self._instants: tuple[bytes, FloatArray] | None = None

    def __call__(self, t: float) -> tuple[float, float, float, float, float, float]:
        """(c1, c2, r1, r2, c1_dot, c2_dot) at time t."""
        starts = self.starts
        if t <= 0.0:
            s, u, inside = 0, 0.0, t == 0.0
        elif t >= self.t_c:
            s = len(starts) - 1
            u, inside = self.t_c - starts[s], t == self.t_c
        else:
            s = bisect_right(starts, t) - 1
            u, inside = t - starts[s], True
        (p0, p1, p2, p3, q0, q1, q2, q3, r0, r1, r2, r3, s0, s1, s2, s3) = self.rows[s]
        c1 = p0 + u * (p1 + u * (p2 + u * p3))
        c2 = q0 + u * (q1 + u * (q2 + u * q3))
        rr1 = r0 + u * (r1 + u * (r2 + u * r3))
        rr2 = s0 + u * (s1 + u * (s2 + u * s3))
        if inside:
            cd1 = p1 + u * (2.0 * p2 + 3.0 * u * p3)
            cd2 = q1 + u * (2.0 * q2 + 3.0 * u * q3)
        else:
            cd1 = cd2 = 0.0
        return c1, c2, rr1, rr2, cd1, cd2

    def instant_values(self, times: FloatArray) -> FloatArray:
        """(K1, 6) values at the control instants ``times`` (cached for the last ``times``)."""
        key = times.tobytes()
        if self._instants is None or self._instants[0] != key:
            vals = np.array([self(float(t)) for t in times.tolist()], dtype=np.float64)
            self._instants = (key, vals)
        return self._instants[1]

    def b0(self, x1: float, x2: float, a1: float, a2: float) -> float:
        """b(0, x) on this tube (the start check)."""
        c1, c2, r1, r2, _, _ = self.row0
        return b_of_error((x1 - c1) / r1, (x2 - c2) / r2, a1, a2)


def boxes_of(spec: Spec) -> tuple[list[tuple[float, ...]], bool]:
    """The spec's unsafe boxes as rows (lo1, lo2, hi1, hi2, w1, w2, t_start, t_end), moving?"""
    rows = [
        (*u.box.lower.tolist(), *u.box.upper.tolist(), *u.velocity.tolist(), u.t_start, u.t_end)
        for u in spec.unsafe
    ]
    return rows, not all(u.is_static for u in spec.unsafe)


EMPTY_BOX = (np.inf, np.inf, -np.inf, -np.inf, 0.0, 0.0, 0.0, 0.0)


# =============================================================================================
# parameters
# =============================================================================================
def _series(bound: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Taylor coefficients (in x^2) of cos(x) and sin(x)/x (first omitted term < _POLY_TOL)."""
    cos_c: list[float] = []
    sin_c: list[float] = []
    p = 0
    while True:
        cos_c.append((-1.0) ** p / math.factorial(2 * p))
        sin_c.append((-1.0) ** p / math.factorial(2 * p + 1))
        p += 1
        if bound ** (2 * p) / math.factorial(2 * p) < _POLY_TOL:
            break
    return tuple(cos_c), tuple(sin_c)


class SmallAngle:
    """Taylor coefficients of cos(x) and sin(x)/x for |x| <= bound (error < 2^-58).

    The compiled row functions (and the batched shield's prediction) evaluate them; beyond
    ``bound`` (or with ``use_series`` False) they call libm.
    """

    def __init__(self, bound: float) -> None:
        self.bound = min(max(1.01 * float(bound), 1e-3), _POLY_MAX)
        self.use_series = float(bound) <= _POLY_MAX
        self.cos_c, self.sin_c = _series(self.bound)


def model_params(
    spec: Spec, *, v_max: float, omega_max: float, w_bar: float, h: float, a1: float, a2: float,
    n_steps: int, stay_until_tc: bool, max_episode_steps: int | None, held: bool,
) -> tuple[FloatArray, IntArray, FloatArray, SmallAngle]:  # fmt: skip
    """(fp, ip, ser, in-period series) of the row functions for one env configuration."""
    X, T = spec.X, spec.target_set
    xs = X.size.tolist()
    # largest in-period angle: |omega| h + |int w3| <= (omega_max + w_bar) h
    small = SmallAngle((omega_max * (1.0 + ACTION_TOL) + w_bar) * h)
    small_h = SmallAngle(MAX_HARMONIC_OMEGA * h)  # harmonic angles om_jm tau, om_jm <= 3
    # held disturbances jump: no acceleration bound for the envelope (inf)
    wd_bar = math.inf if held else w_bar * MAX_HARMONIC_OMEGA
    fp = np.array(
        [
            v_max, omega_max, small.bound, a1, a2, *T.center.tolist(), *X.lower.tolist(),
            *X.upper.tolist(), *T.lower.tolist(), *T.upper.tolist(), *X.center.tolist(),
            2.0 / xs[0], 2.0 / xs[1], 1.0 / xs[0], 1.0 / xs[1], 1.0 / spec.t_c, 1.0 / v_max,
            w_bar, wd_bar, h, small_h.bound,
        ],
        dtype=np.float64,
    )  # fmt: skip
    assert fp.size == NP
    L = max(len(small.cos_c), len(small.sin_c), len(small_h.cos_c), len(small_h.sin_c))
    ser = np.zeros((4, L))
    for r, coef in enumerate((small.cos_c, small.sin_c, small_h.cos_c, small_h.sin_c)):
        ser[r, : len(coef)] = coef
    ip = np.array(
        [
            int(w_bar > 0.0 and not held), int(small.use_series), n_steps, int(stay_until_tc),
            -1 if max_episode_steps is None else int(max_episode_steps),
            int(small_h.use_series), n_steps + 1, len(small.cos_c), len(small.sin_c),
            len(small_h.cos_c), len(small_h.sin_c),
        ],
        dtype=np.int64,
    )  # fmt: skip
    return fp, ip, ser, small


# =============================================================================================
# compiled row functions
# =============================================================================================
@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def cos_sin(
    x: float, ser: FloatArray, r: int, nc: int, ns: int, bound: float, use: bool
) -> tuple[float, float, float]:
    """cos(x), sin(x) and 1 - cos(x): the series of ``ser[r]`` (cos) and ``ser[r + 1]``
    (sin(x)/x) where |x| <= bound, else libm."""
    if use and abs(x) <= bound:
        x2 = x * x
        c = x2 * ser[r, nc - 1]
        omc = (-ser[r, nc - 1]) * x2
        for q in range(nc - 2, 0, -1):
            c += ser[r, q]
            c *= x2
            omc -= ser[r, q]
            omc *= x2
        c += 1.0
        s = x2 * ser[r + 1, ns - 1]
        for q in range(ns - 2, 0, -1):
            s += ser[r + 1, q]
            s *= x2
        s += 1.0
        return c, s * x, omc
    hs = math.sin(0.5 * x)
    return math.cos(x), math.sin(x), 2.0 * (hs * hs)


@njit(cache=True, nogil=True, inline="always")
def b_of_error(e1: float, e2: float, a1: float, a2: float) -> float:
    """b of the normalized error e = (x - c) / r, n = 2 (:func:`sttcbf_gym.barrier.b_of_error`,
    docs/theory.md §2)."""
    e = np.empty(2)
    e[0], e[1] = e1, e2
    tmp = np.empty((2, 2))
    return barrier_b_of_error(e, a1, a2, 0, e, tmp, tmp)


@njit(cache=True, nogil=True, error_model="numpy")
def disturbance_tables(
    amp: FloatArray, om: FloatArray, ph: FloatArray, t0: float, tau: float,
    fp: FloatArray, ip: IntArray, ser: FloatArray, D: FloatArray,
) -> None:  # fmt: skip
    """Fill one DW row for the period [t0, t0 + tau]: B, P at t0, the rotation over tau and
    the heading harmonics at the nodes (the reset's tables with t0 = 0, tau = dt)."""
    hb, useh, nc, ns = fp[P_HBOUND], ip[Q_USEH] != 0, ip[Q_NHC], ip[Q_NHS]
    for m in range(NW):
        omm = om[m]
        D[D_B + m] = amp[m] / omm
        arg = omm * t0 + ph[m]
        D[D_PR + m] = math.cos(arg)
        D[D_PI + m] = math.sin(arg)
        cr, sr, _ = cos_sin(omm * tau, ser, 2, nc, ns, hb, useh)
        D[D_RR + m] = cr
        D[D_RI + m] = sr
    for m in range(3):
        Bm, omm = D[D_B + 6 + m], om[6 + m]
        for j in range(5):
            _, sn, omc = cos_sin(omm * (GL_U[j] * tau), ser, 2, nc, ns, hb, useh)
            D[D_ZC + 5 * m + j] = Bm * omc
            D[D_ZS + 5 * m + j] = Bm * sn


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _node_sums(
    p0: float, p1: float, p2: float, p3: float, p4: float, ser: FloatArray, nc: int, ns: int,
    bound: float, use: bool,
) -> tuple[float, float]:  # fmt: skip
    """sum_j w_j cos(p_j), sum_j w_j sin(p_j) over the 5 Gauss-Legendre nodes: the series of
    :func:`cos_sin` (the same operations, hence the same bits) run on the five angles in
    lockstep (independent chains the processor overlaps), libm where one is out of range."""
    if not (use and max(max(abs(p0), abs(p1)), max(max(abs(p2), abs(p3)), abs(p4))) <= bound):
        mc = ms = 0.0
        for j, pj in enumerate((p0, p1, p2, p3, p4)):
            cp, sp, _ = cos_sin(pj, ser, 0, nc, ns, bound, use)
            mc += GL_W[j] * cp
            ms += GL_W[j] * sp
        return mc, ms
    q0, q1, q2, q3, q4 = p0 * p0, p1 * p1, p2 * p2, p3 * p3, p4 * p4
    a = ser[0, nc - 1]
    c0, c1, c2, c3, c4 = q0 * a, q1 * a, q2 * a, q3 * a, q4 * a
    for q in range(nc - 2, 0, -1):
        a = ser[0, q]
        c0 = (c0 + a) * q0
        c1 = (c1 + a) * q1
        c2 = (c2 + a) * q2
        c3 = (c3 + a) * q3
        c4 = (c4 + a) * q4
    a = ser[1, ns - 1]
    s0, s1, s2, s3, s4 = q0 * a, q1 * a, q2 * a, q3 * a, q4 * a
    for q in range(ns - 2, 0, -1):
        a = ser[1, q]
        s0 = (s0 + a) * q0
        s1 = (s1 + a) * q1
        s2 = (s2 + a) * q2
        s3 = (s3 + a) * q3
        s4 = (s4 + a) * q4
    mc = GL_W[0] * (c0 + 1.0)
    mc += GL_W[1] * (c1 + 1.0)
    mc += GL_W[2] * (c2 + 1.0)
    mc += GL_W[3] * (c3 + 1.0)
    mc += GL_W[4] * (c4 + 1.0)
    ms = GL_W[0] * ((s0 + 1.0) * p0)
    ms += GL_W[1] * ((s1 + 1.0) * p1)
    ms += GL_W[2] * ((s2 + 1.0) * p2)
    ms += GL_W[3] * ((s3 + 1.0) * p3)
    ms += GL_W[4] * ((s4 + 1.0) * p4)
    return mc, ms


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def propagate(
    x1: float, x2: float, th: float, cth: float, sth: float, v1: float, v2: float, om: float,
    h: float, w_on: bool, fp: FloatArray, ip: IntArray, ser: FloatArray, D: FloatArray, r: int,
) -> tuple[float, float, float, float, float]:  # fmt: skip
    """State (x1, x2, theta, cos theta, sin theta) after the input held for h from a state,
    under the random disturbance of row r of DW tables D (whose phasors P are advanced to the end of
    the period). Gauss-Legendre rule for int_0^h R(theta(s)) (v1, v2) ds; theta(s) and the
    disturbance integrals are closed form."""
    bound, use, nc, ns = fp[P_BOUND], ip[Q_USE] != 0, ip[Q_NC], ip[Q_NS]
    p0 = GL_U[0] * h * om
    p1 = GL_U[1] * h * om
    p2 = GL_U[2] * h * om
    p3 = GL_U[3] * h * om
    p4 = GL_U[4] * h * om
    W1 = W2 = W3 = 0.0
    if w_on:
        for m in range(NW):
            pr, pim = D[r, D_PR + m], D[r, D_PI + m]
            rr, ri = D[r, D_RR + m], D[r, D_RI + m]
            p1r = pr * rr - pim * ri
            dW = (pr - p1r) * D[r, D_B + m]
            D[r, D_PR + m] = p1r
            D[r, D_PI + m] = pr * ri + pim * rr
            if m < 3:
                W1 += dW
            elif m < 6:
                W2 += dW
            else:  # the heading harmonics at the nodes: phi_j += int_0^s_j w3
                W3 += dW
                q = 5 * (m - 6)
                p0 += D[r, D_ZC + q] * pr
                p0 += D[r, D_ZS + q] * pim
                p1 += D[r, D_ZC + q + 1] * pr
                p1 += D[r, D_ZS + q + 1] * pim
                p2 += D[r, D_ZC + q + 2] * pr
                p2 += D[r, D_ZS + q + 2] * pim
                p3 += D[r, D_ZC + q + 3] * pr
                p3 += D[r, D_ZS + q + 3] * pim
                p4 += D[r, D_ZC + q + 4] * pr
                p4 += D[r, D_ZS + q + 4] * pim
    mc, ms = _node_sums(p0, p1, p2, p3, p4, ser, nc, ns, bound, use)
    C = (mc * cth - ms * sth) * h
    S = (mc * sth + ms * cth) * h
    dth = om * h + W3
    cd, sd, _ = cos_sin(dth, ser, 0, nc, ns, bound, use)
    return (
        x1 + (C * v1 - S * v2) + W1,
        x2 + (S * v1 + C * v2) + W2,
        th + om * h + W3,
        cth * cd - sth * sd,
        sth * cd + cth * sd,
    )


@njit(cache=True, nogil=True, error_model="numpy")
def period_state(
    x1: float, x2: float, th: float, t0: float, tau: float, v1: float, v2: float, om: float,
    dist: FloatArray, fp: FloatArray, ip: IntArray, ser: FloatArray,
) -> tuple[float, float, float]:  # fmt: skip
    """(x1, x2, theta) at t0 + tau from the state at t0 under the held input and the random
    disturbance ``dist`` (a DIST row): the step's integrator with tables made for tau."""
    D = np.empty((1, ND))
    w_on = ip[Q_WON] != 0
    if w_on:
        disturbance_tables(dist[W_AMP:W_OM], dist[W_OM:W_PH], dist[W_PH:], t0, tau, fp, ip,
                           ser, D[0])  # fmt: skip
    y = propagate(x1, x2, th, math.cos(th), math.sin(th), v1, v2, om, tau, w_on, fp, ip, ser, D,
                  0)  # fmt: skip
    return y[0], y[1], y[2]


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def observe_row(
    i: int, k: int, t: float, fp: FloatArray, Z: FloatArray, IS: IntArray, K1: int,
    env_rows: FloatArray, obs: NDArray[np.float32],
) -> float:  # fmt: skip
    """Observation (obs[i]) and b at step k (time t) of row i; returns b."""
    x1, x2 = Z[i, Z_X1], Z[i, Z_X2]
    col = IS[i, I_SLOT] * K1 + k
    g0, g1, g2, g3 = env_rows[col, 0], env_rows[col, 1], env_rows[col, 2], env_rows[col, 3]
    e1 = (x1 - g0) / g2
    e2 = (x2 - g1) / g3
    b = b_of_error(e1, e2, fp[P_A1], fp[P_A2])
    xi0, xi1, iv = fp[P_XI], fp[P_XI + 1], fp[P_IV]
    o = obs
    o[i, 0] = (x1 - fp[P_XC]) * fp[P_XIH]
    o[i, 1] = (x2 - fp[P_XC + 1]) * fp[P_XIH + 1]
    o[i, 2] = Z[i, Z_STH]
    o[i, 3] = Z[i, Z_CTH]
    o[i, 4] = t * fp[P_INVTC]
    o[i, 5] = min(max(e1, -3.0), 3.0)
    o[i, 6] = min(max(e2, -3.0), 3.0)
    o[i, 7] = g2 * xi0
    o[i, 8] = g3 * xi1
    o[i, 9] = env_rows[col, 4] * iv
    o[i, 10] = env_rows[col, 5] * iv
    o[i, 11] = min(max(b, -1.0), 1.0)
    o[i, 12] = (fp[P_TC0] - x1) * xi0
    o[i, 13] = (fp[P_TC1] - x2) * xi1
    # inside X the position and target entries lie in [-1, 1]; the tube's half-width
    # (<= size(X) / 2) and centre speed (<= its rate bound < v_max) are always in range
    if x1 < fp[P_X] or x2 < fp[P_X + 1] or x1 > fp[P_X + 2] or x2 > fp[P_X + 3]:
        for f in range(N_OBS):
            o[i, f] = min(max(o[i, f], OBS_LOW[f]), OBS_HIGH[f])
    Z[i, Z_B] = b
    return b


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def scan_boxes(
    x1: float, x2: float, t0: float, t1: float, env: tuple[float, float, float, float],
    near: bool, s: int, boxes: FloatArray, moving: BoolArray,
) -> tuple[bool, float, bool]:  # fmt: skip
    """One pass over the unsafe boxes of slot s: (x in the interior of a box at t1, distance
    to the nearest box at t1, near), near: the envelope ``env`` = (lo1, hi1, lo2, hi2) of the
    period's motion meets the hull of a box over [t0, t1] (or ``near`` was True already)."""
    inside = False
    best = math.inf
    mv = moving[s]
    el1, eh1, el2, eh2 = env
    for jb in range(boxes.shape[1]):
        lo1, lo2, hi1, hi2 = boxes[s, jb, 0], boxes[s, jb, 1], boxes[s, jb, 2], boxes[s, jb, 3]
        a1, a2, b1, b2 = lo1, lo2, hi1, hi2
        if mv:  # the box moves linearly on [t_start, t_end]: at t1, and its hull with t0
            t_s, t_e = boxes[s, jb, 6], boxes[s, jb, 7]
            w1, w2 = boxes[s, jb, 4], boxes[s, jb, 5]
            s1 = (t_s if t1 < t_s else (t_e if t1 > t_e else t1)) - t_s
            s0 = (t_s if t0 < t_s else (t_e if t0 > t_e else t0)) - t_s
            lo1, lo2, hi1, hi2 = lo1 + s1 * w1, lo2 + s1 * w2, hi1 + s1 * w1, hi2 + s1 * w2
            a1, a2, b1, b2 = a1 + s0 * w1, a2 + s0 * w2, b1 + s0 * w1, b2 + s0 * w2
            a1, a2, b1, b2 = min(a1, lo1), min(a2, lo2), max(b1, hi1), max(b2, hi2)
        if not near:
            near = el1 < b1 and a1 < eh1 and el2 < b2 and a2 < eh2
        d1 = max(max(lo1 - x1, x1 - hi1), 0.0)
        d2 = max(max(lo2 - x2, x2 - hi2), 0.0)
        d = math.sqrt(d1 * d1 + d2 * d2)
        if d < best:
            best = d
        if lo1 < x1 and x1 < hi1 and lo2 < x2 and x2 < hi2:
            inside = True
    return inside, best, near


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def envelope(
    x1o: float, x2o: float, x1: float, x2: float, h: float, v1: float, v2: float, om: float,
    fp: FloatArray,
) -> tuple[tuple[float, float, float, float], bool]:  # fmt: skip
    """The envelope (lo1, hi1, lo2, hi2) of the period's motion and whether it leaves X: the
    chord inflated by min(V h / 2, A h^2 / 8) (V = ||(v1, v2)|| + w_bar per axis,
    A = (|om| + w_bar) ||(v1, v2)|| + the |w_dot| bound, inf for held disturbances;
    :mod:`sttcbf_gym.envs.motion_check`). A motion outside it or near no box cannot have
    violated the spec between the instants; the others are checked exactly."""
    sp = math.sqrt(v1 * v1 + v2 * v2)
    vb = sp + fp[P_WBAR]
    ab = (abs(om) + fp[P_WBAR]) * sp + fp[P_WDBAR]
    mg = min(0.5 * vb * h, 0.125 * ab * h * h) + 1e-12 * (1.0 + vb)  # (slack: rounding)
    el1, eh1 = min(x1o, x1) - mg, max(x1o, x1) + mg
    el2, eh2 = min(x2o, x2) - mg, max(x2o, x2) + mg
    out = el1 < fp[P_X] or el2 < fp[P_X + 1] or eh1 > fp[P_X + 2] or eh2 > fp[P_X + 3]
    return (el1, eh1, el2, eh2), out


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def judge_row(
    i: int, k1: int, t0: float, t1: float, v1: float, v2: float, om: float, x1o: float,
    x2o: float, fp: FloatArray, ip: IntArray, Z: FloatArray, IS: IntArray, boxes: FloatArray,
    moving: BoolArray, env_rows: FloatArray, obs: NDArray[np.float32], R: FloatArray,
    F: NDArray[np.bool_],
) -> None:  # fmt: skip
    """Spec at t1, reward, episode end, observation and b of row i after its step from
    (x1o, x2o) at t0 (the new state is in Z[i]); F[i, F_NEAR] flags a motion that may have
    violated the spec between the instants (:func:`envelope`; checked exactly by
    :func:`motion_violation`)."""
    x1, x2 = Z[i, Z_X1], Z[i, Z_X2]
    s = IS[i, I_SLOT]
    out = x1 < fp[P_X] or x2 < fp[P_X + 1] or x1 > fp[P_X + 2] or x2 > fp[P_X + 3]
    env, near = envelope(x1o, x2o, x1, x2, t1 - t0, v1, v2, om, fp)
    inside, best, near = scan_boxes(x1, x2, t0, t1, env, near, s, boxes, moving)
    if best < Z[i, Z_CLEAR]:
        Z[i, Z_CLEAR] = best
    uns = inside and not out
    viol = out or uns
    in_T = fp[P_T] <= x1 and x1 <= fp[P_T + 2] and fp[P_T + 1] <= x2 and x2 <= fp[P_T + 3]
    if in_T and IS[i, I_REACHED] == 0:
        Z[i, Z_REACH_T] = t1
        IS[i, I_REACHED] = 1
    if IS[i, I_REACHED] != 0 and not in_T:
        IS[i, I_LEFT] = 1
    at_tc = k1 >= ip[Q_NSTEPS]
    # -- reward and episode end ------------------------------------------------------------------
    dx, dy = x1 - fp[P_TC0], x2 - fp[P_TC1]
    d_now = math.sqrt(dx * dx + dy * dy)
    rew = (Z[i, Z_DPREV] - d_now) - 0.01 * (v1 * v1 + v2 * v2 + om * om) * (t1 - t0)
    Z[i, Z_DPREV] = d_now
    F[i, F_NEAR] = near and not viol
    if ip[Q_STAY] != 0:  # the spec: in T at t_c (staying since the first arrival: apart)
        succ = not viol and at_tc and in_T
    else:
        succ = not viol and in_T
    if viol:
        rew -= 10.0
    if succ:
        rew += 10.0
    term = viol or succ
    trunc = at_tc and not term
    if ip[Q_MAXEP] >= 0 and k1 >= ip[Q_MAXEP]:
        trunc = True
    R[i, R_REWARD] = rew
    F[i, F_TERM] = term
    F[i, F_TRUNC] = trunc
    F[i, F_SUCC] = succ
    F[i, F_VIOL] = viol
    F[i, F_OUT] = out
    F[i, F_UNSAFE] = uns
    R[i, R_B] = observe_row(i, k1, t1, fp, Z, IS, ip[Q_K1], env_rows, obs)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def step_row(
    i: int, act: FloatArray, times: FloatArray, fp: FloatArray, ip: IntArray, ser: FloatArray,
    Z: FloatArray, IS: IntArray, DW: FloatArray, boxes: FloatArray, moving: BoolArray,
    env_rows: FloatArray, obs: NDArray[np.float32], R: FloatArray, F: NDArray[np.bool_],
    old: FloatArray,
) -> None:  # fmt: skip
    """One step of row i under the action act[i] (in [-1, 1]^3): integrate, then
    :func:`judge_row`; ``old[i]`` gets the state (x1, x2, theta) at the period's start."""
    k1 = min(IS[i, I_K] + 1, ip[Q_NSTEPS])
    t0, t1 = Z[i, Z_T], times[k1]
    v1, v2, om = act[i, 0] * fp[P_VMAX], act[i, 1] * fp[P_VMAX], act[i, 2] * fp[P_OMMAX]
    x1o, x2o, tho = Z[i, Z_X1], Z[i, Z_X2], Z[i, Z_TH]
    old[i, 0], old[i, 1], old[i, 2] = x1o, x2o, tho
    y = propagate(x1o, x2o, tho, Z[i, Z_CTH], Z[i, Z_STH], v1, v2, om, t1 - t0,
                  ip[Q_WON] != 0, fp, ip, ser, DW, i)  # fmt: skip
    Z[i, Z_X1], Z[i, Z_X2], Z[i, Z_TH], Z[i, Z_CTH], Z[i, Z_STH] = y
    Z[i, Z_T] = t1
    IS[i, I_K] = k1
    judge_row(i, k1, t0, t1, v1, v2, om, x1o, x2o, fp, ip, Z, IS, boxes, moving, env_rows, obs,
              R, F)  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def setup_row(
    i: int, x1: float, x2: float, th: float, slot: int, c: FloatArray, om: FloatArray,
    ph: FloatArray, fp: FloatArray, ip: IntArray, ser: FloatArray, Z: FloatArray, IS: IntArray,
    DW: FloatArray, DIST: FloatArray, boxes: FloatArray, moving: BoolArray,
    env_rows: FloatArray, obs: NDArray[np.float32],
) -> float:  # fmt: skip
    """Reset row i: start (x1, x2, theta) on tube ``slot``, disturbance of the Dirichlet
    weights c, frequencies om and phases ph (9 each); returns b(0, x)."""
    wbar = fp[P_WBAR]
    for m in range(NW):
        DIST[i, W_AMP + m] = wbar * c[m]
        DIST[i, W_OM + m] = om[m]
        DIST[i, W_PH + m] = ph[m]
    disturbance_tables(DIST[i, W_AMP:W_OM], om, ph, 0.0, fp[P_H], fp, ip, ser, DW[i])
    Z[i, Z_X1], Z[i, Z_X2], Z[i, Z_TH] = x1, x2, th
    Z[i, Z_CTH], Z[i, Z_STH] = math.cos(th), math.sin(th)
    Z[i, Z_T] = 0.0
    dx, dy = x1 - fp[P_TC0], x2 - fp[P_TC1]
    Z[i, Z_DPREV] = math.sqrt(dx * dx + dy * dy)
    Z[i, Z_CLEAR] = scan_boxes(x1, x2, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0), True, slot, boxes,
                               moving)[1]  # fmt: skip
    Z[i, Z_REACH_T] = np.nan
    IS[i, I_K] = 0
    IS[i, I_SLOT] = slot
    IS[i, I_REACHED] = 0
    IS[i, I_LEFT] = 0
    return observe_row(i, 0, 0.0, fp, Z, IS, ip[Q_K1], env_rows, obs)


# =============================================================================================
# the compiled loops over rows (the vector env; the single env calls the row functions)
# =============================================================================================
@njit(cache=True, nogil=True, error_model="numpy")
def step_rows(
    act: FloatArray, times: FloatArray, fp: FloatArray, ip: IntArray, ser: FloatArray,
    Z: FloatArray, IS: IntArray, DW: FloatArray, boxes: FloatArray, moving: BoolArray,
    env_rows: FloatArray, obs: NDArray[np.float32], R: FloatArray, F: BoolArray, old: FloatArray,
) -> None:  # fmt: skip
    """One step of every row (:func:`step_row`)."""
    for i in range(Z.shape[0]):
        step_row(i, act, times, fp, ip, ser, Z, IS, DW, boxes, moving, env_rows, obs, R, F, old)


@njit(cache=True, nogil=True, error_model="numpy")
def setup_rows(
    rows: IntArray, x0s: FloatArray, th0s: FloatArray, slots: IntArray, c: FloatArray,
    om: FloatArray, ph: FloatArray, fp: FloatArray, ip: IntArray, ser: FloatArray,
    Z: FloatArray, IS: IntArray, DW: FloatArray, DIST: FloatArray, boxes: FloatArray,
    moving: BoolArray, env_rows: FloatArray, obs: NDArray[np.float32],
) -> None:  # fmt: skip
    """Set-up of the reset rows (:func:`setup_row`)."""
    for r in range(rows.size):
        setup_row(rows[r], x0s[r, 0], x0s[r, 1], th0s[r], slots[r], c[r], om[r], ph[r], fp, ip,
                  ser, Z, IS, DW, DIST, boxes, moving, env_rows, obs)  # fmt: skip


# =============================================================================================
# the motion between the control instants, held disturbances
# =============================================================================================
def speed_bound(th: float, v1: float, v2: float, om: float, w_bar: float) -> tuple[float, float]:
    """Per-axis bound on |x_i_dot| over the hold: ||(v1, v2)|| + w_bar; without turning
    and disturbance the velocity is constant, so it is exact (the chord is the motion)."""
    if om == 0.0 and w_bar == 0.0:
        c, s = math.cos(th), math.sin(th)
        return abs(c * v1 - s * v2), abs(s * v1 + c * v2)
    sp = math.hypot(v1, v2) + w_bar
    return sp, sp


def accel_bound(v1: float, v2: float, om: float, w_bar: float, held: bool) -> float | None:
    """Bound on |x_i_ddot| under the random (smooth) disturbance, None when it is held:
    x_ddot = theta_dot R(theta + pi/2) (v1, v2) + w_dot, |theta_dot| <= |om| + w_bar and
    |w_j_dot| <= w_bar * MAX_HARMONIC_OMEGA (the held modes jump: no bound)."""
    if held:
        return None
    return (abs(om) + w_bar) * math.hypot(v1, v2) + w_bar * MAX_HARMONIC_OMEGA


def held_motion(
    x1: float, x2: float, th: float, v1: float, v2: float, om: float,
    w: tuple[float, float, float], tau: float,
) -> tuple[float, float, float]:  # fmt: skip
    """Exact motion over tau under the input and a constant disturbance w: theta is
    linear, int_0^tau e^{i(th + k s)} ds = tau sinc(k tau / 2) e^{i(th + k tau / 2)}."""
    k = om + w[2]
    half = 0.5 * k * tau
    sinc = math.sin(half) / half if abs(half) > 1e-8 else 1.0 - half * half / 6.0
    C = tau * sinc * math.cos(th + half)
    S = tau * sinc * math.sin(th + half)
    return (
        x1 + (C * v1 - S * v2) + w[0] * tau,
        x2 + (S * v1 + C * v2) + w[1] * tau,
        th + k * tau,
    )


def held_plan(
    x1: float, x2: float, th: float, t0: float, t1: float, v1: float, v2: float, om: float,
    w_of: Callable[[float, float, float, float], tuple[float, float, float]],
) -> list[tuple[Any, ...]]:  # fmt: skip
    """Knots (t_j, x1, x2, theta, w_j) of the period, w_j = w_of(t_j, x1, x2, theta) held on
    [t_j, t_j+1] (:data:`sttcbf_gym.disturbance.HOLD_STEPS` sub-steps)."""
    knots: list[tuple[Any, ...]] = []
    for ta, tb in itertools.pairwise(hold_times(t0, t1)):
        w = w_of(ta, x1, x2, th)
        knots.append((ta, x1, x2, th, w))
        x1, x2, th = held_motion(x1, x2, th, v1, v2, om, w, tb - ta)
    knots.append((t1, x1, x2, th, None))
    return knots


def held_disturbance(
    mode: Any, barrier: Any, t_c: float, w_bar: float, t: float, x1: float, x2: float,
    th: float, v1: float, v2: float,
) -> tuple[float, float, float]:  # fmt: skip
    """The held disturbance at (t, state): "worst" pushes against b (w_i = -w_bar
    sign(db/dx_i); the heading's w3 = -w_bar sign(b_x . R(theta + pi/2) (v1, v2)), the sign
    of its effect on b_dot), or the user's callable ``mode`` (validated)."""
    if mode == "worst":
        b_x = barrier.derivatives(min(t, t_c), (x1, x2), order=1).b_x
        c, s = math.cos(th), math.sin(th)
        turn = float(b_x[0]) * (-s * v1 - c * v2) + float(b_x[1]) * (c * v1 - s * v2)
        w12 = worst_case(b_x, w_bar)
        return float(w12[0]), float(w12[1]), float(worst_case([turn], w_bar)[0])
    w = checked_user_disturbance(mode, t, np.array((x1, x2, th)), 3, w_bar)
    return float(w[0]), float(w[1]), float(w[2])


def state_in_period(
    last: tuple[Any, ...], t: float, dist: FloatArray, fp: FloatArray, ip: IntArray,
    ser: FloatArray,
) -> tuple[float, float, float]:  # fmt: skip
    """(x1, x2, theta) at time t of the period ``last`` = (x1, x2, theta at t0, t0, t1, v1,
    v2, omega, held knots or None): the env's own integrator."""
    x1, x2, th, t0, _, v1, v2, om, knots = last
    if knots is None:
        return period_state(x1, x2, th, t0, t - t0, v1, v2, om, dist, fp, ip, ser)
    j = len(knots) - 2
    while j > 0 and knots[j][0] > t:
        j -= 1
    ta, y1, y2, yth, w = knots[j]
    return held_motion(y1, y2, yth, v1, v2, om, w, t - ta)


def motion_violation(
    spec: Spec, last: tuple[Any, ...], x1: float, x2: float, dist: FloatArray,
    fp: FloatArray, ip: IntArray, ser: FloatArray, held: bool,
) -> str | None:  # fmt: skip
    """Violation of X or an unsafe box of ``spec`` by the motion of the period ``last``
    (see :func:`state_in_period`) ending at (x1, x2): None, "outside_X" or "unsafe".

    Rigorous (:func:`~sttcbf_gym.envs.motion_check.check_motion`): the env's own integrator
    gives the position at any time of the period (the bisection's samples),
    :func:`speed_bound` bounds the velocity and :func:`accel_bound` the acceleration.
    """
    x1a, x2a, th, t0, t1, v1, v2, om, _ = last
    w_bar = float(fp[P_WBAR])
    V = speed_bound(th, v1, v2, om, w_bar)
    A = accel_bound(v1, v2, om, w_bar, held)
    chk = check_motion(
        spec.X, spec.unsafe, (), t0, t1, (x1a, x2a), (x1, x2), V,
        position=lambda t: np.array(state_in_period(last, t, dist, fp, ip, ser)[:2]),
        accel_bound=None if A is None else (A, A),
    )  # fmt: skip
    if chk.outside_X:
        return "outside_X"
    return "unsafe" if chk.unsafe else None


def apply_motion_violation(
    i: int, kind: str, k1: int, max_episode_steps: int | None, Z: FloatArray, R: FloatArray,
    F: NDArray[np.bool_],
) -> None:  # fmt: skip
    """Turn row i's step into a violating step (cost, -10, termination, no success)."""
    R[i, R_REWARD] -= 20.0 if F[i, F_SUCC] else 10.0
    F[i, F_SUCC] = False
    F[i, F_VIOL] = F[i, F_TERM] = True
    F[i, F_TRUNC] = max_episode_steps is not None and k1 >= max_episode_steps
    F[i, F_OUT] = kind == "outside_X"
    F[i, F_UNSAFE] = kind == "unsafe"
    if kind == "unsafe":
        Z[i, Z_CLEAR] = 0.0


# =============================================================================================
# reset: start sampling, start validation, start-cell tubes, layouts, disturbance draws
# =============================================================================================
class FastDraws:
    """The reset draws with cheaper, bit-identical Generator calls.

    ``rng.uniform(lo, hi)`` == ``lo + (hi - lo) * rng.random(n)``, and
    ``rng.dirichlet(ones(3), size=3)`` == ``g * (1 / ((g0 + g1) + g2))`` row-wise with
    ``g = rng.standard_exponential(9)`` (numpy's Generator; checked once against the reference
    calls; if they ever disagree the reference calls are used).
    """

    _checked: bool | None = None

    @classmethod
    def ok(cls) -> bool:
        if cls._checked is None:
            good = True
            lo, hi = np.array([0.01, 0.02]), np.array([0.97, 0.99])
            for s in range(16):
                a, b = np.random.default_rng(s), np.random.default_rng(s)
                x_ref = a.uniform(lo, hi)
                th_ref = float(a.uniform(-math.pi, math.pi))
                c_ref = a.dirichlet(np.ones(3), size=3)
                om_ref = a.uniform(0.5, 3.0, size=(3, 3))
                ph_ref = a.uniform(0.0, TWO_PI, size=(3, 3))
                r0, r1 = b.random(2).tolist()
                x = np.array([0.01 + (0.97 - 0.01) * r0, 0.02 + (0.99 - 0.02) * r1])
                th = -math.pi + (math.pi - -math.pi) * b.random()
                g = np.empty((1, 9))
                u = np.empty((1, 18))
                b.standard_exponential(out=g[0])  # (the reset draws into preallocated rows)
                b.random(out=u[0])
                c, om, ph = FastDraws.finish(g, u)
                good &= bool(
                    np.array_equal(x, x_ref)
                    and th == th_ref
                    and np.array_equal(c.reshape(3, 3), c_ref)
                    and np.array_equal(om.reshape(3, 3), om_ref)
                    and np.array_equal(ph.reshape(3, 3), ph_ref)
                )
            cls._checked = good
        return cls._checked

    @staticmethod
    def finish(g: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(c, om, ph), each (R, 9), from the raw draws g (R, 9) and u (R, 18)."""
        g3 = g.reshape(-1, 3, 3)
        inv = 1.0 / ((g3[:, :, 0] + g3[:, :, 1]) + g3[:, :, 2])
        c = (g3 * inv[:, :, None]).reshape(-1, 9)
        om = 0.5 + (MAX_HARMONIC_OMEGA - 0.5) * u[:, :9]
        ph = 0.0 + (TWO_PI - 0.0) * u[:, 9:]
        return c, om, ph


class StartChooser:
    """Reset's choice of the layout, the start and its tube, for one env (both front ends).

    ``synthesis`` holds the keyword arguments of
    :func:`~sttcbf_gym.viability.synthesize_viable_tube` other than the spec, x0 and x0_box.
    The start cells of S and the key of the shared cell cache (:data:`START_TUBES`) are the
    env's; :meth:`choose` is the single env's start rule (see its docstring, "Starting state").
    """

    def __init__(
        self, *, spec: Spec, synthesis: dict[str, Any], a1: float, a2: float, threshold: float,
        x0_margin: float, x0_sampling: str, tube: Tube | None, random_layout: bool,
        n_obstacles: int, tube_clearance: float, start_edges: list[list[float]],
        key: tuple[Any, ...],
    ) -> None:  # fmt: skip
        self.base_spec = spec
        self.synthesis = dict(synthesis)
        self.a1, self.a2 = a1, a2
        self.threshold = threshold
        self.x0_margin = x0_margin
        self.x0_sampling = x0_sampling
        self.fixed_tube = tube is not None
        self.random_layout = random_layout
        self.n_obstacles = n_obstacles
        self.tube_clearance = tube_clearance
        self.start_edges = start_edges
        self.key = key
        self.fast = FastDraws.ok()
        self._ref_rows: set[int] = set()  # rows of draw_disturbance's reference calls
        self._cells: dict[tuple[int, int], tuple[Tube, TubeTable]] = {}
        self.x0_resampled = 0
        self.layouts_rejected = 0
        S = spec.initial_set
        self._s_lo, self._s_hi = S.lower + x0_margin, S.upper - x0_margin
        self.base_tube: Tube | None = None
        self.base_table: TubeTable | None = None
        self.layout_spec, self.layout_tube, self.layout_table = spec, tube, None

    def set_base(self, tube: Tube) -> None:
        """The task's tube (synthesized by :meth:`synthesize` or given)."""
        self.base_tube = tube
        self.base_table = TubeTable(tube)
        self.layout_tube, self.layout_table = tube, self.base_table

    def synthesize(self, spec: Spec, x0: FloatArray | None, x0_box: Box | None = None) -> Tube:
        """A tube that meets the shield's viability conditions (TubeNotViableError, an
        InfeasibleSpecError, otherwise)."""
        return synthesize_viable_tube(spec, x0=x0, x0_box=x0_box, **self.synthesis)

    # -- layouts ---------------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator) -> None:
        base = self.base_spec
        margin = max(0.05 * float(base.X.size.min()), 2.0 * self.tube_clearance)
        last: Exception | None = None
        for _ in range(MAX_LAYOUT_TRIES):
            boxes = random_obstacles(rng, base, self.n_obstacles, margin=margin)
            spec = with_obstacles(base, boxes)
            try:
                tube = self.synthesize(spec, None)
            except InfeasibleSpecError as exc:
                last = exc
                self.layouts_rejected += 1
                continue
            self.layout_spec, self.layout_tube = spec, tube
            self.layout_table = TubeTable(tube)
            return
        raise RuntimeError(
            f"random_layout: no feasible layout of {self.n_obstacles} obstacles found in "
            f"{MAX_LAYOUT_TRIES} attempts (tube synthesis failed each time; last: {last})"
        )

    # -- starts ----------------------------------------------------------------------------------
    def check_x0(self, x0: Any) -> FloatArray:
        try:
            arr = np.asarray(x0, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"options['x0'] must be a numeric vector, got {x0!r}") from None
        if arr.shape != (2,):
            raise ValueError(f"options['x0'] must have shape (2,), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"options['x0'] must be finite, got {arr.tolist()}")
        S = self.layout_spec.initial_set
        if not (np.all(arr > S.lower) and np.all(arr < S.upper)):
            raise ValueError(
                f"options['x0'] = {arr.tolist()} is not strictly inside the initial set {S!r}"
            )
        return arr

    def sample_x0(
        self, rng: np.random.Generator, lo: FloatArray, hi: FloatArray, table: TubeTable
    ) -> FloatArray:
        """Uniform in the open box (lo, hi); with ``x0_sampling="barrier"``, uniform in its
        part where b(0, x0) >= the threshold on the cached tube (rejection sampling)."""
        barrier = self.x0_sampling == "barrier"
        for _ in range(MAX_X0_DRAWS):
            x0 = rng.uniform(lo, hi)
            if not (np.all(x0 > lo) and np.all(x0 < hi)):
                continue
            if not barrier:
                return x0
            if table.b0(float(x0[0]), float(x0[1]), self.a1, self.a2) >= self.threshold:
                return x0
        return x0

    def _cell_index(self, x0a: float, x0b: float) -> tuple[int, int] | None:
        e0, e1 = self.start_edges
        j0, j1 = bisect_right(e0, x0a) - 1, bisect_right(e1, x0b) - 1
        if 0 <= j0 < len(e0) - 1 and 0 <= j1 < len(e1) - 1:
            return j0, j1
        return None

    def cell_has_no_tube(self, x0a: float, x0b: float) -> bool:
        """x0's start cell was tried and has no (viable) tube."""
        idx = self._cell_index(x0a, x0b)
        if idx is None:
            return False
        key = (*self.key, idx)
        return key in START_TUBES and START_TUBES[key] is None

    def start_tube(self, x0a: float, x0b: float) -> tuple[tuple[Tube, TubeTable] | None, bool]:
        """The cached tube of x0's start cell (synthesized now if new); None outside cells."""
        idx = self._cell_index(x0a, x0b)
        if idx is None:
            return None, False
        mine = self._cells.get(idx)
        if mine is not None:
            return mine, False
        key = (*self.key, idx)
        made = False
        if key in START_TUBES:
            entry = START_TUBES[key]
        else:
            cell = Box(
                [self.start_edges[i][j] for i, j in enumerate(idx)],
                [self.start_edges[i][j + 1] for i, j in enumerate(idx)],
            )
            try:
                tube = self.synthesize(self.base_spec, None, cell)
                entry = (tube, TubeTable(tube))
            except InfeasibleSpecError:
                entry = None  # fall back to a tube for this x0 alone
            if len(START_TUBES) >= START_TUBES_MAX:
                START_TUBES.pop(next(iter(START_TUBES)))
            START_TUBES[key] = entry
            made = entry is not None
        if entry is not None:
            self._cells[idx] = entry
        return entry, made

    def low_start_message(self, x0a: float, x0b: float, table: TubeTable) -> str:
        b0 = table.b0(x0a, x0b, self.a1, self.a2)
        return (
            f"start x0 = {[x0a, x0b]} has b(0, x0) = {b0:.4g} < {self.threshold:.4g} (the "
            "start threshold x0_barrier_threshold) on the given tube=; starts must lie where it "
            "certifies them"
        )

    def _draw_x0(
        self, rng: Any, fast: bool, spec: Spec, table: TubeTable, q: list[float | None]
    ) -> tuple[float, float]:
        """A sampled start. The fast path draws x0 = lo + (hi - lo) * random(2) until strictly
        inside, three doubles at once (the heading's uniform draw follows directly; a redraw
        reuses the third one: the same stream of doubles), leaving an unused double in q."""
        if fast and self.x0_sampling == "uniform" and spec is self.base_spec:
            (l0, l1), (h0, h1) = self._s_lo.tolist(), self._s_hi.tolist()
            d0, d1 = h0 - l0, h1 - l1
            for _ in range(MAX_X0_DRAWS):
                if q[0] is None:
                    q0, q1, q[0] = rng.random(3).tolist()
                else:
                    q0, q1 = q[0], float(rng.random())
                    q[0] = None
                x0a, x0b = l0 + d0 * q0, l1 + d1 * q1
                if l0 < x0a < h0 and l1 < x0b < h1:
                    break
            return x0a, x0b
        S = spec.initial_set
        x0 = self.sample_x0(rng, S.lower + self.x0_margin, S.upper - self.x0_margin, table)
        return float(x0[0]), float(x0[1])

    def _resampled(self, attempt: int, message: str, exc: Exception | None = None) -> None:
        self.x0_resampled += 1
        if attempt == MAX_X0_TRIES - 1:
            raise RuntimeError(f"reset: {message}") from exc

    def choose(
        self, rng: Any, x0_opt: FloatArray | None, th_opt: float | None
    ) -> tuple[Spec, Tube, TubeTable, float, float, float, bool]:
        """(spec, tube, table, x0a, x0b, theta0, tube made) of a reset, drawing from rng."""
        if self.random_layout:
            self.sample_layout(rng)
        spec, tube, table = self.layout_spec, self.layout_tube, self.layout_table
        assert tube is not None and table is not None
        fast = self.fast and type(rng) is np.random.Generator
        q: list[float | None] = [None]  # a drawn double not used yet
        use_tube, use_table, made = tube, table, False
        for attempt in range(MAX_X0_TRIES):
            if x0_opt is not None:
                x0a, x0b = float(x0_opt[0]), float(x0_opt[1])
            else:
                x0a, x0b = self._draw_x0(rng, fast and th_opt is None, spec, table, q)
            if table.b0(x0a, x0b, self.a1, self.a2) >= self.threshold:
                use_tube, use_table = tube, table
                break
            if self.fixed_tube:  # never replaced: the start must suit it
                msg = self.low_start_message(x0a, x0b, table)
                if x0_opt is not None:
                    raise ValueError(msg)
                self._resampled(attempt, msg)
                continue
            if not self.random_layout:
                cached, made = self.start_tube(x0a, x0b)
                if cached is not None:
                    use_tube, use_table = cached
                    break
                if (x0_opt is None and self.synthesis.get("require")
                        and self.cell_has_no_tube(x0a, x0b)):  # fmt: skip
                    # no viable tube holds this start cell: draw again rather than
                    # synthesize (and check) a tube for this one start at every reset
                    self._resampled(attempt, f"{MAX_X0_TRIES} sampled starts fell in cells "
                                    "of S without a tube that meets the shield's viability "
                                    "conditions")  # fmt: skip
                    continue
            try:
                use_tube = self.synthesize(spec, np.array((x0a, x0b)))
            except InfeasibleSpecError as exc:
                if x0_opt is not None:
                    raise ValueError(
                        f"options['x0'] = {[x0a, x0b]}: no certified tube starts there "
                        f"with b(0, x0) >= {self.threshold:.4g} ({exc})"
                    ) from exc
                self._resampled(attempt, f"no certified tube found for {MAX_X0_TRIES} sampled "
                                f"initial positions in S {spec.initial_set!r}; last failure: "
                                f"{exc}", exc)  # fmt: skip
                continue
            use_table = TubeTable(use_tube)
            made = True
            break
        if th_opt is not None:
            th0 = th_opt
        elif fast:
            qq = q[0] if q[0] is not None else rng.random()
            th0 = -math.pi + (math.pi - -math.pi) * qq
        else:
            th0 = float(rng.uniform(-math.pi, math.pi))
        return spec, use_tube, use_table, x0a, x0b, th0, made

    def draw_disturbance(self, rng: Any, g: FloatArray, u: FloatArray, r: int) -> None:
        """The random disturbance's draws into row r of g (R, 9) and u (R, 18) (raw, see
        :meth:`disturbance_of`)."""
        if self.fast and type(rng) is np.random.Generator:
            rng.standard_exponential(out=g[r])
            rng.random(out=u[r])
            return
        # the reference calls (e.g. a stand-in generator): (c, om, ph) stored in g and u
        c = rng.dirichlet(np.ones(N_HARMONICS), size=3).reshape(-1)
        om = rng.uniform(0.5, MAX_HARMONIC_OMEGA, size=(3, N_HARMONICS)).reshape(-1)
        ph = rng.uniform(0.0, TWO_PI, size=(3, N_HARMONICS)).reshape(-1)
        g[r] = c
        u[r, :9] = om
        u[r, 9:] = ph
        self._ref_rows.add(r)

    def disturbance_of(self, g: FloatArray, u: FloatArray) -> tuple[FloatArray, ...]:
        """(c, om, ph), each (R, 9), of the draws of :meth:`draw_disturbance`."""
        c, om, ph = FastDraws.finish(g, u)
        for r in self._ref_rows:
            c[r], om[r], ph[r] = g[r], u[r, :9], u[r, 9:]
        self._ref_rows.clear()
        return c, om, ph
