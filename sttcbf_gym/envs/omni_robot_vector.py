"""Native batched Gymnasium vector environment for OmniRobotPTRAS (N robots at once).

:class:`OmniRobotPTRASVectorEnv` steps ``num_envs`` independent copies of
:class:`~sttcbf_gym.envs.omni_robot.OmniRobotPTRASEnv` in one compiled loop (numba,
:func:`_step_kernel`): dynamics, disturbance, tube and barrier evaluation, rewards,
termination and observations of all sub-envs, on structure-of-arrays state. Resets loop in
Python over the sub-envs being reset only (random draws of each sub-env's own generator,
tube choice), followed by one compiled set-up loop (:func:`_setup_kernel`).

Build it with ``gym.make_vec("OmniRobotPTRAS-v0", num_envs=N,
vectorization_mode="vector_entry_point")`` or directly; every keyword argument of the single
env is accepted (same meaning) and shared by all sub-envs.

How the batching works
----------------------
* **Layout.** Every per-sub-env quantity is a contiguous row of length N (structure of
  arrays: (k, N) arrays), so no numpy reduction ever runs over a short inner axis.
* **Tubes.** Each sub-env carries its own tube (the cached tube, a start-cell tube, an
  x0-specific tube, the env's ``tube=`` or, with ``random_layout``, a fresh tube per reset).
  The distinct tubes live in a :class:`TubePool`: one slot per tube, holding the tube's values
  at every control instant t_k (c1, c2, r1, r2, c1_dot, c2_dot, computed by the single env's
  own table, so they are identical to its values). A step gathers these columns by
  ``slot * K1 + k``: there is no per-step spline evaluation. Slots are reference counted;
  unused slots stay cached (LRU) so that recurring tubes (the start cells) are built once.
  Extensions (the batched shield) register extra per-slot tables. Memory: about 8 KB per
  live tube, plus about 40 KB with the batched shield.
* **Trigonometry.** float64 ``cos``/``sin`` cost about 30 ns per element, far above the
  per-step budget, so none is called per step: the 9 disturbance harmonics are complex
  phasors advanced by one rotation per step, the heading's cosine and sine are rotated by the
  (small) heading increment, and the 5 Gauss-Legendre nodes use the angle-addition formula
  with precomputed node phasors and a short Taylor series of the small in-period angle
  (|angle| <= (omega_max + w_bar) dt; first omitted term < 2^-58; libm's cos/sin are used
  instead for an argument outside the series' range). The compiled loops evaluate the series
  of :class:`_SmallAngle` with the same operations in the same order as its numpy methods.
* **Memory.** The step kernel makes one pass per table row where it can (the harmonic
  phasors, the node angles, the Gauss-Legendre sums), then one pass over the sub-envs; the
  tube values at t_k are gathered from a row-major copy of the pool's table
  (``TubePool.env_rows``: one cache line per sub-env).
* **Resets** loop in Python over the sub-envs being reset only: each draws from its own
  generator in the single env's order (with cheaper calls that give bit-identical draws,
  checked at first use), picks its tube exactly as the single env does (through the template
  env's helpers: start cells, x0-specific synthesis, layouts), and the set-up of all reset
  rows (disturbance phasors, state, boxes, clearance, observation) is one compiled loop.
* **Autoreset.** Gymnasium 1.x NEXT_STEP (default): the step after a sub-env terminated or
  truncated resets it, ignores its action and returns its reset observation with reward 0,
  terminated = truncated = False and the reset info (``tube_resynthesized`` is present, with
  its mask, exactly for these rows). ``autoreset_mode=AutoresetMode.DISABLED`` is also
  supported: then ``step`` raises for ended sub-envs and they must be reset with
  ``reset(options={"reset_mask": mask})`` (partial resets work in both modes).

Seeding
-------
``reset(seed=s)`` seeds sub-env i with ``s + i`` (a list of N seeds or Nones is accepted too),
exactly like :class:`gymnasium.vector.SyncVectorEnv`; each sub-env keeps its own
``np.random.Generator`` and draws its reset randomness (x0, theta0, disturbance, layout) in
the same order as the single env. Hence sub-env i reproduces ``OmniRobotPTRASEnv`` reset with
seed s + i (and its later unseeded resets) under the same actions.

Equivalence with the single env (and why not bitwise)
-----------------------------------------------------
Same seeds and actions give the same trajectories up to floating-point rounding: states,
rewards and barrier values agree to a few 1e-15 over whole episodes (the tests check 1e-12),
episode ends, successes and violations agree exactly, observations (float32) agree to one
float32 rounding. The differences come only from (a) the rotation recurrences and series
above instead of fresh libm cos/sin (rounding error growing like k * 1e-16 over k steps),
(b) ``sqrt(dx^2 + dy^2)`` instead of ``math.hypot`` and, in the step's b and observation,
tanh(x) = 1 - 2 / (exp(2 x) + 1) (one exp; libm's tanh costs ~3x more; absolute error a few
1e-16) (exp, log, cos, sin are libm's in both), (c) a few algebraically equal regroupings.
A discrete decision could differ only if a state landed within ~1e-14 of a set boundary
(never observed in the tests).

Deviations from the single env
------------------------------
* ``info["spec"]["reach_time"]`` is a float array with ``nan`` where the single env has
  ``None`` (numeric arrays are what vector consumers need; an object array would cost a
  Python object per sub-env per step; note that gymnasium's ``SyncVectorEnv`` cannot even
  batch a None/float mix). ``info["spec"]["violation"]`` is an object array of ``None`` /
  ``"unsafe"`` / ``"outside_X"`` as in the single env.
* ``render_mode`` must be ``None`` (no rendering of the batch); there is no ``trajectory()``.
* ``disturbance`` must be ``"random"`` (the compiled kernel integrates the smooth random
  signal; "worst" and callables raise ``ValueError``: use the single env, e.g. through
  ``gym.make_vec(..., vectorization_mode="sync")``).
* Violations between control instants: the kernel flags the sub-envs whose period's
  envelope (the chord grown by the single env's speed or acceleration margin) leaves X or
  meets an unsafe box, and those are checked by the single env's own
  :meth:`~sttcbf_gym.envs.omni_robot.OmniRobotPTRASEnv.motion_violation` on their spec and
  disturbance, so the verdicts (cost, violation, termination, reward) are the single env's.
* Options of ``reset``: ``x0`` (shape (2,) or (N, 2)), ``theta0`` (scalar or (N,)) and
  ``reset_mask``; with a mask only the masked sub-envs are reset (the info masks say which).
* The statistics counters (``reset_count``, ``tube_resynthesized``, ``x0_resampled``) are
  totals over the sub-envs.
* Per-step cost (random actions, autoresets included) is a fixed overhead of about 30 us
  plus about 0.35 us per sub-env, of which about a quarter is the Python part of the
  autoresets (each sub-env's own generator and tube choice, ~5 us per reset): below ~3
  sub-envs the single env (pure-Python fast path) is faster.
"""

from __future__ import annotations

import math
import time
from bisect import bisect_right
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import njit
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import compile_notice
from sttcbf_gym.envs import omni_robot as _single
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube
from sttcbf_gym.validation import check_keys

__all__ = ["OmniRobotPTRASVectorEnv", "TubePool"]

compile_notice.install()  # one line on stderr when the step kernels compile (not on a cache hit)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_NH = 9  # disturbance harmonics: 3 components x 3
_GL_U = np.array([u for u, _ in _single._GL])  # Gauss-Legendre nodes on [0, 1]
_GL_W = np.array([w for _, w in _single._GL])
# |x| <= _POLY_MAX: the Taylor series of cos/sin below is used instead of numpy's cos/sin
_POLY_MAX = 0.5
_POLY_TOL = 2.0**-58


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


class _SmallAngle:
    """Taylor coefficients of cos(x) and sin(x)/x for |x| <= bound (error < 2^-58).

    The compiled kernels (``_step_kernel``, ``_setup_kernel`` and the batched shield's
    prediction) evaluate them; beyond ``bound`` (or ``use_series`` False) they call libm.
    """

    def __init__(self, bound: float) -> None:
        # the series is accurate on |x| <= self.bound; larger arguments use numpy's cos/sin
        self.bound = min(max(1.01 * float(bound), 1e-3), _POLY_MAX)
        self.use_series = float(bound) <= _POLY_MAX
        self._c, self._s = _series(self.bound)


# =============================================================================================
# tube pool
# =============================================================================================
SlotBuilder = Callable[[Tube, Any], dict[str, FloatArray]]

_EMPTY_BOX = (np.inf, np.inf, -np.inf, -np.inf, 0.0, 0.0, 0.0, 0.0)


class TubePool:
    """The distinct tubes of a vector env, one slot each, with tables at the control instants.

    Tables are stored flat, (features, capacity * K1) with K1 = number of control instants,
    and gathered with :meth:`index` ``= slot * K1 + k``:

    * ``env_tab``: (c1, c2, r1, r2, c1_dot, c2_dot) at t_k, from the single env's
      ``_TubeTable`` (hence identical to the single env's values); ``env_rows`` holds the
      same values row-major, (capacity * K1, 6), for the compiled step's gather;
    * ``ext[name + "." + key]``: tables of the extensions registered by
      :meth:`add_extension` (the batched shield), built by ``builder(tube, table)`` as a dict
      of (F, K1) arrays and stored row-major, (capacity * K1, F): a compiled consumer reads
      the F values of one (slot, k) from one or two cache lines.

    ``boxes[slot]`` holds the slot's unsafe boxes (nb, 8): lo1, lo2, hi1, hi2, w1, w2,
    t_start, t_end (padded with empty boxes). Slots are reference counted; unreferenced slots
    stay cached (LRU, at most ``idle_cap``) so that recurring tubes are built once.
    """

    def __init__(self, times: FloatArray, idle_cap: int = 256) -> None:
        self.times = times
        self.K1 = int(times.size)
        self.idle_cap = int(idle_cap)
        self._slot_of: dict[int, int] = {}
        self.tubes: list[Tube | None] = []
        self._tables: list[Any] = []
        self.refs: list[int] = []
        self._idle: OrderedDict[int, None] = OrderedDict()
        self._free: list[int] = []
        self.capacity = 0
        self.env_tab = np.zeros((6, 0))
        self.env_rows = np.zeros((0, 6))  # env_tab row-major (the compiled step's gather)
        self.n_boxes = 0
        self.boxes = np.zeros((0, 0, 8))
        self.moving = np.zeros(0, dtype=bool)
        self.gen = np.zeros(0, dtype=np.int64)  # bumped whenever a slot gets a new tube
        self._ext: dict[str, SlotBuilder] = {}
        self.ext: dict[str, FloatArray] = {}
        self.builds = 0

    def __len__(self) -> int:
        return len(self._slot_of)

    def index(self, slot: IntArray, k: IntArray) -> IntArray:
        """Flat column index of (slot, k) in the tables."""
        return slot * self.K1 + k

    def tube_of(self, slot: int) -> Tube:
        tube = self.tubes[slot]
        if tube is None:
            raise KeyError(f"slot {slot} is empty")
        return tube

    # -- extensions ---------------------------------------------------------------------------
    def add_extension(self, name: str, builder: SlotBuilder) -> None:
        """Register per-slot tables ``builder(tube, table) -> {key: (F, K1) array}``."""
        if name in self._ext:
            return
        self._ext[name] = builder
        for slot in self._slot_of.values():
            self._store_ext(name, slot, builder(self.tube_of(slot), self._tables[slot]))

    def _store_ext(self, name: str, slot: int, vals: dict[str, FloatArray]) -> None:
        K1 = self.K1
        for key, arr in vals.items():
            a = np.asarray(arr, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != K1:
                raise ValueError(f"extension {name}.{key}: expected shape (F, {K1}), got {a.shape}")
            full = f"{name}.{key}"
            cur = self.ext.get(full)
            if cur is None:
                cur = self.ext[full] = np.zeros((self.capacity * K1, a.shape[0]))
            cur[slot * K1 : (slot + 1) * K1] = a.T

    # -- slots --------------------------------------------------------------------------------
    def _grow(self) -> None:
        old, new = self.capacity, max(8, 2 * self.capacity)
        K1 = self.K1

        def grown(a: FloatArray) -> FloatArray:
            out = np.zeros((a.shape[0], new * K1))
            out[:, : old * K1] = a
            return out

        self.env_tab = grown(self.env_tab)
        rows = np.zeros((new * K1, 6))
        rows[: old * K1] = self.env_rows
        self.env_rows = rows
        for key, tab in self.ext.items():  # row-major: (capacity * K1, F)
            self.ext[key] = np.zeros((new * K1, tab.shape[1]))
            self.ext[key][: old * K1] = tab
        boxes = np.empty((new, self.n_boxes, 8))
        boxes[:] = _EMPTY_BOX
        boxes[:old] = self.boxes
        moving = np.zeros(new, dtype=bool)
        moving[:old] = self.moving
        gen = np.zeros(new, dtype=np.int64)
        gen[:old] = self.gen
        self.boxes, self.moving, self.gen = boxes, moving, gen
        self._free.extend(range(new - 1, old - 1, -1))
        self.tubes.extend([None] * (new - old))
        self._tables.extend([None] * (new - old))
        self.refs.extend([0] * (new - old))
        self.capacity = new

    def _set_boxes(self, slot: int, spec: Spec) -> None:
        rows = [
            (*u.box.lower.tolist(), *u.box.upper.tolist(), *u.velocity.tolist(), u.t_start, u.t_end)
            for u in spec.unsafe
        ]
        if len(rows) > self.n_boxes:
            boxes = np.empty((self.capacity, len(rows), 8))
            boxes[:] = _EMPTY_BOX
            boxes[:, : self.n_boxes] = self.boxes
            self.boxes, self.n_boxes = boxes, len(rows)
        self.boxes[slot] = _EMPTY_BOX
        if rows:
            self.boxes[slot, : len(rows)] = rows
        self.moving[slot] = not all(u.is_static for u in spec.unsafe)

    def acquire(self, tube: Tube, table: Any, spec: Spec) -> int:
        """Slot of ``tube`` (built now if new), with its reference count incremented."""
        slot = self._slot_of.get(id(tube))
        if slot is None:
            slot = self._new_slot(tube, table, spec)
        if self.refs[slot] == 0:
            self._idle.pop(slot, None)
        self.refs[slot] += 1
        return slot

    def _new_slot(self, tube: Tube, table: Any, spec: Spec) -> int:
        if not self._free:
            if self._idle and len(self._idle) >= self.idle_cap:
                self._evict(next(iter(self._idle)))
            else:
                self._grow()
        slot = self._free.pop()
        self.gen[slot] += 1
        self._slot_of[id(tube)] = slot
        self.tubes[slot] = tube
        self._tables[slot] = table
        K1 = self.K1
        vals = np.array([table(float(t)) for t in self.times])  # (K1, 6)
        self.env_tab[:, slot * K1 : (slot + 1) * K1] = vals.T
        self.env_rows[slot * K1 : (slot + 1) * K1] = vals
        self._set_boxes(slot, spec)
        for name, builder in self._ext.items():
            self._store_ext(name, slot, builder(tube, table))
        self.builds += 1
        return slot

    def release(self, slot: int) -> None:
        self.refs[slot] -= 1
        if self.refs[slot] == 0:
            self._idle[slot] = None
            while len(self._idle) > self.idle_cap:
                self._evict(next(iter(self._idle)))

    def _evict(self, slot: int) -> None:
        self._idle.pop(slot, None)
        del self._slot_of[id(self.tube_of(slot))]
        self.tubes[slot] = None
        self._tables[slot] = None
        self._free.append(slot)


# =============================================================================================
# compiled set-up of reset rows
# =============================================================================================
@njit(cache=True, nogil=True, inline="always")
def _cos_sin(x: float, cc: FloatArray, sc: FloatArray, bound: float, use: bool) -> tuple:
    """cos(x), sin(x) and 1 - cos(x) as :class:`_SmallAngle` computes them: its series (the
    same operations in the same order, hence the same bits as its numpy version) where
    |x| <= bound, else libm (numpy's cos/sin there: last-bit differences at most)."""
    if use and abs(x) <= bound:
        x2 = x * x
        nc, ns = cc.size, sc.size
        c = x2 * cc[nc - 1]
        omc = (-cc[nc - 1]) * x2
        for q in range(nc - 2, 0, -1):
            c += cc[q]
            c *= x2
            omc -= cc[q]
            omc *= x2
        c += 1.0
        s = x2 * sc[ns - 1]
        for q in range(ns - 2, 0, -1):
            s += sc[q]
            s *= x2
        s += 1.0
        return c, s * x, omc
    hs = math.sin(0.5 * x)
    return math.cos(x), math.sin(x), 2.0 * (hs * hs)


@njit(cache=True, nogil=True)
def _setup_kernel(
    rows: IntArray, x0s: FloatArray, th0s: FloatArray, c: FloatArray, om: FloatArray,
    ph: FloatArray, fp: FloatArray, gl_u: FloatArray, hc: FloatArray, hs: FloatArray,
    use_h: bool, slots: IntArray, K1: int, env_tab: FloatArray, pool_boxes: FloatArray,
    pool_moving: BoolArray, obs_lo: NDArray[np.float32], obs_hi: NDArray[np.float32],
    dist: FloatArray, B: FloatArray, P: NDArray[np.complex128], Rot: NDArray[np.complex128],
    Zc: FloatArray, Zs: FloatArray, x1s: FloatArray, x2s: FloatArray, ths: FloatArray,
    cths: FloatArray, sths: FloatArray, ks: IntArray, ts: FloatArray, reached: BoolArray,
    reach_time: FloatArray, left_T: BoolArray, d_prev: FloatArray, boxes: FloatArray,
    moving: BoolArray, min_clear: FloatArray, obs: NDArray[np.float32], last_b: FloatArray,
) -> None:  # fmt: skip
    """:meth:`OmniRobotPTRASVectorEnv._setup_rows` per reset row, in scalars.

    ``fp``: w_bar, h, bound of the harmonic series, a1, a2, T_c (2), X (4), X centre (2),
    1 / X half-width (2), 1 / X width (2), 1 / t_c, 1 / v_max. The same formulas as the numpy
    version it replaces (libm's cos/sin/tanh/exp/log instead of numpy's: last-bit
    differences; the harmonic series and all products and sums are the same operations).
    """
    wbar, h, hb, a1, a2 = fp[0], fp[1], fp[2], fp[3], fp[4]
    tc0, tc1 = fp[5], fp[6]
    X0, X1, X2, X3 = fp[7], fp[8], fp[9], fp[10]
    xc0, xc1, xih0, xih1, xi0, xi1 = fp[11], fp[12], fp[13], fp[14], fp[15], fp[16]
    iv = fp[18]
    nb = boxes.shape[1]
    for r in range(rows.size):
        i = rows[r]
        # -- disturbance: amplitudes, integral coefficients, phasors at t = 0 and per period
        for m in range(9):
            amp = wbar * c[r, m]
            omm, phm = om[r, m], ph[r, m]
            dist[i, 0, m] = amp
            dist[i, 1, m] = omm
            dist[i, 2, m] = phm
            Bm = amp / omm
            B[m, i] = Bm
            P[m, i] = complex(math.cos(phm), math.sin(phm))
            x = omm * h
            cr, sr, _ = _cos_sin(x, hc, hs, hb, use_h)
            Rot[m, i] = complex(cr, sr)
        for m in range(3):
            Bm = B[6 + m, i]
            omm = om[r, 6 + m]
            for j in range(5):
                node = omm * (gl_u[j] * h)
                _, sn, omc = _cos_sin(node, hc, hs, hb, use_h)
                Zc[m, j, i] = Bm * omc
                Zs[m, j, i] = Bm * sn
        # -- state ---------------------------------------------------------------------------
        x1, x2, th = x0s[r, 0], x0s[r, 1], th0s[r]
        cth, sth = math.cos(th), math.sin(th)
        x1s[i], x2s[i], ths[i], cths[i], sths[i] = x1, x2, th, cth, sth
        ks[i] = 0
        ts[i] = 0.0
        reached[i] = False
        reach_time[i] = np.nan
        left_T[i] = False
        dx, dy = x1 - tc0, x2 - tc1
        d_prev[i] = math.sqrt(dx * dx + dy * dy)
        # -- unsafe boxes and the clearance at t = 0 -----------------------------------------
        slot = slots[r]
        mv = pool_moving[slot]
        moving[i] = mv
        best = math.inf
        for jb in range(nb):
            for f in range(8):
                boxes[f, jb, i] = pool_boxes[slot, jb, f]
            lo1, lo2 = pool_boxes[slot, jb, 0], pool_boxes[slot, jb, 1]
            hi1, hi2 = pool_boxes[slot, jb, 2], pool_boxes[slot, jb, 3]
            if mv:  # _boxes_at(t = 0)
                t_s, t_e = pool_boxes[slot, jb, 6], pool_boxes[slot, jb, 7]
                sft = (t_s if 0.0 < t_s else (t_e if 0.0 > t_e else 0.0)) - t_s
                w1, w2 = pool_boxes[slot, jb, 4], pool_boxes[slot, jb, 5]
                lo1 += sft * w1
                lo2 += sft * w2
                hi1 += sft * w1
                hi2 += sft * w2
            d1 = max(max(lo1 - x1, x1 - hi1), 0.0)
            d2 = max(max(lo2 - x2, x2 - hi2), 0.0)
            d = math.sqrt(d1 * d1 + d2 * d2)
            if d < best:
                best = d
        min_clear[i] = best
        # -- observation and b (OmniRobotPTRASVectorEnv._observe at k = 0) -------------------
        col = slot * K1
        g0, g1, g2, g3 = env_tab[col, 0], env_tab[col, 1], env_tab[col, 2], env_tab[col, 3]
        e1 = (x1 - g0) / g2
        e2 = (x2 - g1) / g3
        z1 = a1 * e1 * math.tanh(a2 * e1)
        z2 = a1 * e2 * math.tanh(a2 * e2)
        zm = max(z1, z2)
        b = 1.0 - (zm + math.log(1.0 + math.exp(-abs(z1 - z2)))) / a1
        last_b[i] = b
        o = obs[i]
        o[0] = (x1 - xc0) * xih0
        o[1] = (x2 - xc1) * xih1
        o[2] = sth
        o[3] = cth
        o[4] = 0.0
        o[5] = min(max(e1, -3.0), 3.0)
        o[6] = min(max(e2, -3.0), 3.0)
        o[7] = g2 * xi0
        o[8] = g3 * xi1
        o[9] = env_tab[col, 4] * iv
        o[10] = env_tab[col, 5] * iv
        o[11] = min(max(b, -1.0), 1.0)
        o[12] = (tc0 - x1) * xi0
        o[13] = (tc1 - x2) * xi1
        if x1 < X0 or x2 < X1 or x1 > X2 or x2 > X3:
            for f in range(14):
                o[f] = min(max(o[f], obs_lo[f]), obs_hi[f])


@njit(cache=True, nogil=True, inline="always")
def _tanh(x: float) -> float:
    """tanh(x) = 1 - 2 / (exp(2 x) + 1): one exp (libm's tanh costs ~3x more; absolute
    error a few 1e-16)."""
    return 1.0 - 2.0 / (math.exp(2.0 * x) + 1.0)


@njit(cache=True, nogil=True)
def _step_kernel(
    act: FloatArray, k1: IntArray, t1: FloatArray, fp: FloatArray, ip: IntArray,
    cc: FloatArray, sc: FloatArray, gl_u: FloatArray, gl_w: FloatArray,
    P: NDArray[np.complex128], Rot: NDArray[np.complex128], B: FloatArray, Zc: FloatArray,
    Zs: FloatArray, x1s: FloatArray, x2s: FloatArray, ths: FloatArray, cths: FloatArray,
    sths: FloatArray, ts: FloatArray, boxes: FloatArray, moving: BoolArray,
    min_clear: FloatArray, reached: BoolArray, reach_time: FloatArray, left_T: BoolArray,
    d_prev: FloatArray, slots: IntArray, K1: int, env_tab: FloatArray,
    obs_lo: NDArray[np.float32], obs_hi: NDArray[np.float32], obs: NDArray[np.float32],
    b_out: FloatArray, reward: FloatArray, terminated: BoolArray, truncated: BoolArray,
    success: BoolArray, violated: BoolArray, outside_o: BoolArray, unsafe_o: BoolArray,
    near: BoolArray, old: FloatArray,
) -> None:  # fmt: skip
    """One step of every sub-env (the single env's step, the formulas of the module
    docstring), fused into one compiled loop: integrator (5-node Gauss-Legendre, phasor
    rotation of the disturbance harmonics, rotation of the heading), spec, reward, episode
    end, observation and b at t_{k+1}. ``ts`` holds t_k on entry (not written).

    ``fp``: v_max, omega_max, series bound, a1, a2, T_c (2), X (4), T (4), X centre (2),
    1 / X half-width (2), 1 / X width (2), 1 / t_c, 1 / v_max, w_bar, bound on |w_dot|;
    ``ip``: w_on,
    use_series, n_steps, stay_until_tc, max_episode_steps (-1: none).

    ``near`` flags the sub-envs whose motion over the period may have left X or met an
    unsafe box between the instants (the envelope of the chord inflated by
    min(V h / 2, A h^2 / 8), V = ||(v1, v2)|| + w_bar, A the single env's acceleration
    bound, which contains the single env's envelope); ``old`` gets
    the state (x1, x2, theta) at t_k, for the exact check of those sub-envs in Python.
    """
    v_max, om_max, bound, a1, a2 = fp[0], fp[1], fp[2], fp[3], fp[4]
    tc0, tc1 = fp[5], fp[6]
    X0, X1, X2, X3 = fp[7], fp[8], fp[9], fp[10]
    T0, T1, T2, T3 = fp[11], fp[12], fp[13], fp[14]
    xc0, xc1, xih0, xih1, xi0, xi1 = fp[15], fp[16], fp[17], fp[18], fp[19], fp[20]
    inv_tc, iv, w_bar, wd_bar = fp[21], fp[22], fp[23], fp[24]
    w_on, use = ip[0] != 0, ip[1] != 0
    n_steps, stay, max_ep = ip[2], ip[3] != 0, ip[4]
    nb = boxes.shape[1]
    N = x1s.size
    # passes over one (sub-env) row at a time keep the memory access sequential
    # (a per-sub-env loop would touch ~80 rows of the harmonic and box tables at once)
    phi = np.empty((5, N))
    for j in range(5):
        for i in range(N):
            phi[j, i] = gl_u[j] * (t1[i] - ts[i]) * (act[i, 2] * om_max)
    W = np.zeros((3, N))
    if w_on:
        for m in range(9):
            q = m // 3
            for i in range(N):
                pr, pim = P[m, i].real, P[m, i].imag
                rr, ri = Rot[m, i].real, Rot[m, i].imag
                p1r = pr * rr - pim * ri  # (complex product, numpy's formula)
                p1i = pr * ri + pim * rr
                W[q, i] += (pr - p1r) * B[m, i]
                P[m, i] = complex(p1r, p1i)
                if m >= 6:  # the heading harmonics at the nodes: phi_j += int_0^s_j w3
                    for j in range(5):
                        phi[j, i] += Zc[m - 6, j, i] * pr
                        phi[j, i] += Zs[m - 6, j, i] * pim
    mcs = np.zeros(N)
    mss = np.zeros(N)
    for j in range(5):
        wj = gl_w[j]
        for i in range(N):
            cp, sp, _ = _cos_sin(phi[j, i], cc, sc, bound, use)
            mcs[i] += wj * cp
            mss[i] += wj * sp
    for i in range(N):
        v1 = act[i, 0] * v_max
        v2 = act[i, 1] * v_max
        om = act[i, 2] * om_max
        kk = k1[i]
        tt = t1[i]
        h = tt - ts[i]
        mc, ms = mcs[i], mss[i]
        W1, W2, W3 = W[0, i], W[1, i], W[2, i]
        cth, sth = cths[i], sths[i]
        x1o, x2o = x1s[i], x2s[i]
        old[0, i], old[1, i], old[2, i] = x1o, x2o, ths[i]
        C = (mc * cth - ms * sth) * h
        S = (mc * sth + ms * cth) * h
        x1 = x1s[i] + (C * v1 - S * v2)
        x2 = x2s[i] + (S * v1 + C * v2)
        dth = om * h
        th = ths[i] + dth
        if w_on:
            x1 += W1
            x2 += W2
            th += W3
            dth += W3
        cd, sd, _ = _cos_sin(dth, cc, sc, bound, use)
        cth, sth = cth * cd - sth * sd, sth * cd + cth * sd
        x1s[i], x2s[i], ths[i], cths[i], sths[i] = x1, x2, th, cth, sth
        # -- spec -----------------------------------------------------------------------------
        out = x1 < X0 or x2 < X1 or x1 > X2 or x2 > X3
        inside = False
        best = math.inf
        mv = moving[i]
        # envelope of the period (see the docstring); the slack covers rounding
        sp = math.sqrt(v1 * v1 + v2 * v2)
        vb = sp + w_bar
        ab = (abs(om) + w_bar) * sp + wd_bar
        mg = min(0.5 * vb * h, 0.125 * ab * h * h) + 1e-12 * (1.0 + vb)
        el1, eh1 = min(x1o, x1) - mg, max(x1o, x1) + mg
        el2, eh2 = min(x2o, x2) - mg, max(x2o, x2) + mg
        nr = el1 < X0 or el2 < X1 or eh1 > X2 or eh2 > X3
        for jb in range(nb):
            if not nr:
                bl1, bl2 = boxes[0, jb, i], boxes[1, jb, i]
                bh1, bh2 = boxes[2, jb, i], boxes[3, jb, i]
                if mv:  # hull of the box at t_k and t_{k+1} (it moves linearly)
                    t_s, t_e = boxes[6, jb, i], boxes[7, jb, i]
                    for tq in (ts[i], tt):
                        sq = (t_s if tq < t_s else (t_e if tq > t_e else tq)) - t_s
                        bl1 = min(bl1, boxes[0, jb, i] + sq * boxes[4, jb, i])
                        bh1 = max(bh1, boxes[2, jb, i] + sq * boxes[4, jb, i])
                        bl2 = min(bl2, boxes[1, jb, i] + sq * boxes[5, jb, i])
                        bh2 = max(bh2, boxes[3, jb, i] + sq * boxes[5, jb, i])
                nr = el1 < bh1 and bl1 < eh1 and el2 < bh2 and bl2 < eh2
            lo1, lo2, hi1, hi2 = boxes[0, jb, i], boxes[1, jb, i], boxes[2, jb, i], boxes[3, jb, i]
            if mv:  # _boxes_at(t_{k+1})
                t_s, t_e = boxes[6, jb, i], boxes[7, jb, i]
                sft = (t_s if tt < t_s else (t_e if tt > t_e else tt)) - t_s
                lo1 += sft * boxes[4, jb, i]
                lo2 += sft * boxes[5, jb, i]
                hi1 += sft * boxes[4, jb, i]
                hi2 += sft * boxes[5, jb, i]
            d1 = max(max(lo1 - x1, x1 - hi1), 0.0)
            d2 = max(max(lo2 - x2, x2 - hi2), 0.0)
            d = math.sqrt(d1 * d1 + d2 * d2)
            if d < best:
                best = d
            if lo1 < x1 and x1 < hi1 and lo2 < x2 and x2 < hi2:
                inside = True
        if best < min_clear[i]:
            min_clear[i] = best
        uns = inside and not out
        viol = out or uns
        in_T = T0 <= x1 and x1 <= T2 and T1 <= x2 and x2 <= T3
        if in_T and not reached[i]:
            reach_time[i] = tt
            reached[i] = True
        if reached[i] and not in_T:
            left_T[i] = True
        at_tc = kk >= n_steps
        # -- reward and episode end -----------------------------------------------------------
        dx, dy = x1 - tc0, x2 - tc1
        d_now = math.sqrt(dx * dx + dy * dy)
        rew = (d_prev[i] - d_now) - 0.01 * (v1 * v1 + v2 * v2 + om * om) * h
        d_prev[i] = d_now
        near[i] = nr and not viol
        if stay:  # the spec: in T at t_c (staying since the first arrival is reported apart)
            succ = not viol and at_tc and in_T
        else:
            succ = not viol and in_T
        if viol:
            rew -= 10.0
        if succ:
            rew += 10.0
        term = viol or succ
        trunc = at_tc and not term
        if max_ep >= 0 and kk >= max_ep:
            trunc = True
        reward[i] = rew
        terminated[i] = term
        truncated[i] = trunc
        success[i] = succ
        violated[i] = viol
        outside_o[i] = out
        unsafe_o[i] = uns
        # -- observation and b at t_{k+1} (OmniRobotPTRASVectorEnv._observe) -----------------
        col = slots[i] * K1 + kk
        g0, g1, g2, g3 = env_tab[col, 0], env_tab[col, 1], env_tab[col, 2], env_tab[col, 3]
        e1 = (x1 - g0) / g2
        e2 = (x2 - g1) / g3
        z1 = a1 * e1 * _tanh(a2 * e1)
        z2 = a1 * e2 * _tanh(a2 * e2)
        zm = max(z1, z2)
        b = 1.0 - (zm + math.log(1.0 + math.exp(-abs(z1 - z2)))) / a1
        b_out[i] = b
        o = obs[i]
        o[0] = (x1 - xc0) * xih0
        o[1] = (x2 - xc1) * xih1
        o[2] = sth
        o[3] = cth
        o[4] = tt * inv_tc
        o[5] = min(max(e1, -3.0), 3.0)
        o[6] = min(max(e2, -3.0), 3.0)
        o[7] = g2 * xi0
        o[8] = g3 * xi1
        o[9] = env_tab[col, 4] * iv
        o[10] = env_tab[col, 5] * iv
        o[11] = min(max(b, -1.0), 1.0)
        o[12] = (tc0 - x1) * xi0
        o[13] = (tc1 - x2) * xi1
        if out:
            for f in range(14):
                o[f] = min(max(o[f], obs_lo[f]), obs_hi[f])


# =============================================================================================
# the vector env
# =============================================================================================
class _FastDraws:
    """The single env's reset draws with cheaper, bit-identical Generator calls.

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
            two_pi = _single._TWO_PI
            for s in range(16):
                a, b = np.random.default_rng(s), np.random.default_rng(s)
                x_ref = a.uniform(lo, hi)
                th_ref = float(a.uniform(-math.pi, math.pi))
                c_ref = a.dirichlet(np.ones(3), size=3)
                om_ref = a.uniform(0.5, 3.0, size=(3, 3))
                ph_ref = a.uniform(0.0, two_pi, size=(3, 3))
                r0, r1 = b.random(2).tolist()
                x = np.array([0.01 + (0.97 - 0.01) * r0, 0.02 + (0.99 - 0.02) * r1])
                th = -math.pi + (math.pi - -math.pi) * b.random()
                g = np.empty((1, 9))
                u = np.empty((1, 18))
                b.standard_exponential(out=g[0])  # (the reset draws into preallocated rows)
                b.random(out=u[0])
                c, om, ph = _FastDraws.finish(g, u, two_pi)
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
    def finish(g: FloatArray, u: FloatArray, two_pi: float) -> tuple[FloatArray, ...]:
        """(c, om, ph), each (R, 9), from the raw draws g (R, 9) and u (R, 18)."""
        g3 = g.reshape(-1, 3, 3)
        inv = 1.0 / ((g3[:, :, 0] + g3[:, :, 1]) + g3[:, :, 2])
        c = (g3 * inv[:, :, None]).reshape(-1, 9)
        om = 0.5 + (3.0 - 0.5) * u[:, :9]
        ph = 0.0 + (two_pi - 0.0) * u[:, 9:]
        return c, om, ph


class OmniRobotPTRASVectorEnv(VectorEnv):
    """``num_envs`` OmniRobotPTRAS robots stepped together with numpy (see the module docstring).

    Args:
        num_envs: number of sub-environments N.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default) or ``AutoresetMode.DISABLED``
            (or their string values).
        max_episode_steps: optional extra time limit (truncation), as ``TimeLimit`` would add.
        tube_cache: number of unused tubes kept in the pool (LRU).
        **kwargs: the arguments of :class:`OmniRobotPTRASEnv`, shared by all sub-envs;
            ``render_mode`` must be ``None``.

    Spaces: ``single_observation_space`` / ``single_action_space`` are the single env's;
    ``observation_space`` is (N, 14) float32, ``action_space`` (N, 3) float32 in [-1, 1].

    ``step`` returns obs (N, 14) float32, rewards (N,) float64, terminations and truncations
    (N,) bool and an info dict of arrays with the single env's keys (``is_success``, ``cost``,
    ``t``, ``x`` (N, 3), ``spec`` = {``reached``, ``reach_time``, ``violated``, ``violation``,
    ``min_clearance``, ``b``}; after resets ``tube_resynthesized``), each with Gymnasium's
    ``_key`` mask.

    Batched shield protocol (see :class:`~sttcbf_gym.shields.batched.BatchedSTTCBFShield`):
    :meth:`shield_state` (state arrays), :attr:`tube_pool` (tube tables, extensible),
    :attr:`shield_small_angle` (the series of the in-period rotation), ``control_period``,
    ``disturbance_bound``, ``input_lower`` / ``input_upper``, :meth:`action_to_input`,
    :meth:`input_to_action`, ``relative_degree`` = 1, :attr:`autoreset_pending`.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }
    relative_degree: int = 1

    def __init__(
        self,
        num_envs: int = 1,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        tube_cache: int = 256,
        **kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer):
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs!r}")
        mode = AutoresetMode(autoreset_mode) if isinstance(autoreset_mode, str) else autoreset_mode
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED):
            raise ValueError(
                f"autoreset_mode must be NEXT_STEP or DISABLED, got {autoreset_mode!r}"
            )
        if kwargs.get("render_mode") is not None:
            raise ValueError("OmniRobotPTRASVectorEnv does not render: render_mode must be None")
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, int | np.integer)
            or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be None or an int >= 1, got {max_episode_steps!r}"
            )
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        N = self.num_envs = int(num_envs)
        # the template single env: validates the arguments, synthesizes the cached tube once
        # and provides the reset building blocks (tube choice, layouts); it is never stepped
        self.single_env = base = OmniRobotPTRASEnv(**kwargs)
        if base.disturbance_mode != "random":
            raise ValueError(
                f"the native vector env supports only disturbance='random', got "
                f"{base.disturbance_mode!r}; for 'worst' or a callable use the single env, e.g. "
                "gym.make_vec('OmniRobotPTRAS-v0', num_envs=N, vectorization_mode='sync', ...)"
            )
        self.render_mode = None
        self.single_observation_space = base.observation_space
        self.single_action_space = base.action_space
        self.observation_space = batch_space(base.observation_space, N)
        self.action_space = batch_space(base.action_space, N)

        # -- constants shared by all sub-envs ----------------------------------------------------
        self.task_spec: Spec = base.task_spec
        self.tube: Tube = base.tube  # the cached tube of the task (sub-envs may use others)
        self.control_period = float(base.control_period)
        self.v_max, self.omega_max = base.v_max, base.omega_max
        self.w_bar = base.w_bar
        self.disturbance_bound = base.disturbance_bound
        self.shield_velocity_authority = base.shield_velocity_authority
        self.plant = base.plant
        self._no_params = np.zeros((N, 0))
        self.input_lower, self.input_upper = base.input_lower.copy(), base.input_upper.copy()
        self.a1, self.a2 = base.a1, base.a2
        self.stay_until_tc = base.stay_until_tc
        self.random_layout = base.random_layout
        self._n_steps = int(base.max_steps)
        self._max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._scale = base._scale.copy()
        self._times = np.array([base._time_of(k) for k in range(self._n_steps + 1)])
        self._X, self._T, self._T_c = base._X, base._T, base._T_c
        self._X_c, self._X_inv_half, self._X_inv = base._X_c, base._X_inv_half, base._X_inv
        self._inv_t_c = base._inv_t_c
        self._inv_v_max = base._inv_v_max
        self._obs_low = _single._OBS_LOW.copy()
        self._obs_high = _single._OBS_HIGH.copy()
        self._w_on = base.w_bar > 0.0
        h = self.control_period
        # largest in-period angle: |omega| h + |int w3| <= (omega_max + w_bar) h
        self._small = _SmallAngle((self.omega_max * (1.0 + _single._ACTION_TOL) + self.w_bar) * h)
        self._fast_draws = _FastDraws.ok()
        self._cells: dict[tuple[int, int], tuple[Tube, Any]] = {}
        self._tab0_base = base._base_table(0.0)

        # -- tube pool -------------------------------------------------------------------------
        self.tube_pool = TubePool(self._times, idle_cap=tube_cache)

        # -- per-sub-env state (structure of arrays: one contiguous row per quantity) ------------
        z = np.zeros
        self._x1, self._x2, self._th = z(N), z(N), z(N)
        self._cth, self._sth = np.ones(N), z(N)
        self._k = z(N, dtype=np.int64)
        self._t = z(N)
        self._slot = np.full(N, -1, dtype=np.int64)
        self._boxes = z((8, 0, N))
        self._moving = z(N, dtype=bool)
        # disturbance w_j = sum_m amp_jm sin(om_jm t + ph_jm), harmonic jm in row 3 j + m
        self._dist = z((N, 3, _NH))  # (amp, om, ph) rows, for disturbance() only
        self._B = z((_NH, N))  # amp / om: int_t0^t1 w_j = sum_m B_jm (cos(.)(t0) - cos(.)(t1))
        self._P = np.ones((_NH, N), dtype=np.complex128)  # e^{i (om t + ph)} at the current t
        self._Rot = np.ones((_NH, N), dtype=np.complex128)  # e^{i om dt}: one period
        # heading harmonics at the Gauss-Legendre nodes s_j = u_j dt (3 x 5 x N):
        # int_0^s_j w3 = sum_m Zc_mj Re(P_3m) + Zs_mj Im(P_3m)
        self._Zc, self._Zs = z((3, 5, N)), z((3, 5, N))
        self._small_h = _SmallAngle(3.0 * h)  # harmonic frequencies om_jm <= 3 rad/s
        self._sh_c = np.array(self._small_h._c)
        self._sh_s = np.array(self._small_h._s)
        self._setup_fp = np.array(
            [
                self.w_bar,
                h,
                self._small_h.bound,
                self.a1,
                self.a2,
                *self._T_c,
                *self._X,
                *self._X_c,
                *self._X_inv_half,
                *self._X_inv,
                self._inv_t_c,
                self._inv_v_max,
            ],
            dtype=np.float64,
        )
        assert self._setup_fp.size == 19
        # constants of the compiled step (_step_kernel)
        self._sm_c = np.array(self._small._c)
        self._sm_s = np.array(self._small._s)
        self._step_fp = np.array(
            [
                self.v_max,
                self.omega_max,
                self._small.bound,
                self.a1,
                self.a2,
                *self._T_c,
                *self._X,
                *self._T,
                *self._X_c,
                *self._X_inv_half,
                *self._X_inv,
                self._inv_t_c,
                self._inv_v_max,
                self.w_bar,
                self.w_bar * _single._MAX_HARMONIC_OMEGA,
            ],
            dtype=np.float64,
        )
        assert self._step_fp.size == 25
        self._step_ip = np.array(
            [
                int(self._w_on),
                int(self._small.use_series),
                self._n_steps,
                int(self.stay_until_tc),
                -1 if self._max_episode_steps is None else self._max_episode_steps,
            ],
            dtype=np.int64,
        )
        self._reached = z(N, dtype=bool)
        self._reach_time = np.full(N, np.nan)
        self._left_T = z(N, dtype=bool)
        self._d_prev = z(N)
        self._min_clear = np.full(N, np.inf)
        self._ended = z(N, dtype=bool)  # terminated or truncated at the last step
        self._obs = z((N, 14), dtype=np.float32)
        self._last_b = z(N)
        self._rngs: list[np.random.Generator | None] = [None] * N
        self._ready = False

        # -- statistics -------------------------------------------------------------------------
        self.reset_count = 0
        self.tube_resynthesized = 0
        self.x0_resampled = 0
        self.timing: dict[str, float] = {"reset_s": 0.0, "step_s": 0.0}

    # =========================================================================================
    # properties
    # =========================================================================================
    @property
    def max_steps(self) -> int:
        """Steps per episode: t_c / control_period."""
        return self._n_steps

    @property
    def layouts_rejected(self) -> int:
        return int(self.single_env.layouts_rejected)

    @property
    def states(self) -> FloatArray:
        """(N, 3) copy of the states (x1, x2, theta)."""
        return np.stack([self._x1, self._x2, self._th], axis=1)

    @property
    def times(self) -> FloatArray:
        """(N,) copy of the sub-envs' times."""
        return self._t.copy()

    @property
    def step_index(self) -> IntArray:
        """(N,) copy of the sub-envs' step counters k (t = t_k)."""
        return self._k.copy()

    @property
    def autoreset_pending(self) -> BoolArray:
        """(N,) sub-envs whose episode ended at the last step (reset by the next ``step``)."""
        return self._ended.copy()

    def end_episodes(self, rows: IntArray) -> None:
        """End the episodes of sub-envs ``rows`` now (a wrapper terminated them, e.g. the
        shield's ``on_unverified="terminate"``): the next ``step`` resets them."""
        self._ended[np.asarray(rows, dtype=np.int64)] = True

    def tubes(self) -> list[Tube]:
        """The tube of each sub-env (list of N, shared objects)."""
        return [self.tube_pool.tube_of(int(s)) for s in self._slot]

    def barrier_values(self) -> FloatArray:
        """(N,) b(t, x) of every sub-env at its current time and position."""
        return self._last_b.copy()

    def disturbance(self, t: ArrayLike) -> FloatArray:
        """(N, 3): w(t_i) of sub-env i at the times t (N,) (for analysis)."""
        tt = np.broadcast_to(np.asarray(t, dtype=np.float64), (self.num_envs,))
        amp, om, ph = self._dist[:, 0], self._dist[:, 1], self._dist[:, 2]  # (N, 9)
        w = amp * np.sin(om * tt[:, None] + ph)
        return w.reshape(-1, 3, 3).sum(axis=2)

    def action_to_input(self, action: ArrayLike) -> FloatArray:
        return np.asarray(action, dtype=np.float64) * self._scale

    def input_to_action(self, u: ArrayLike) -> FloatArray:
        return np.asarray(u, dtype=np.float64) / self._scale

    # =========================================================================================
    # reset
    # =========================================================================================
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset all sub-envs, or those of ``options["reset_mask"]`` (seeds: see the module doc)."""
        t_start = time.perf_counter()
        N = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * N
        elif isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            super().reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(N)]
        else:
            seeds = [None if s is None else int(s) for s in seed]  # type: ignore[union-attr]
            if len(seeds) != N:
                raise ValueError(
                    f"If seeds are passed as a list the length must match num_envs={N} but got "
                    f"length={len(seeds)}."
                )
        opts = dict(options) if options else {}
        check_keys("reset option", opts, (*_single.RESET_OPTIONS, "reset_mask"))
        mask = opts.pop("reset_mask", None)
        if mask is not None:
            if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (N,):
                raise ValueError(
                    f"options['reset_mask'] must be a numpy bool array of shape ({N},), got "
                    f"{type(mask).__name__} {getattr(mask, 'dtype', '')} {np.shape(mask)}"
                )
            if not mask.any():
                raise ValueError("options['reset_mask'] must contain at least one True value")
            rows = np.flatnonzero(mask)
        else:
            rows = np.arange(N)
        x0_all = self._option_rows("x0", opts.get("x0"), (2,))
        th_all = self._option_rows("theta0", opts.get("theta0"), ())
        self._obs = self._obs.copy()  # the last returned array is the caller's: do not write it
        made = self._reset_rows(rows, [seeds[i] for i in rows.tolist()], x0_all, th_all)
        self._ready = True
        self._ended[rows] = False
        info = self._info(
            np.zeros(N, dtype=bool), np.zeros(N), np.zeros(N, dtype=bool), None, self._last_b
        )
        rs = np.zeros(N, dtype=bool)
        rs[rows] = made
        info["tube_resynthesized"] = rs
        info["_tube_resynthesized"] = self._row_mask(rows)
        if mask is not None:
            info = self._masked_info(info, self._row_mask(rows))
        self.timing["reset_s"] += time.perf_counter() - t_start
        return self._obs, info

    def _option_rows(self, name: str, value: Any, shape: tuple[int, ...]) -> FloatArray | None:
        if value is None:
            return None
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"options[{name!r}] must be numeric, got {value!r}") from None
        if arr.shape == shape:
            return np.broadcast_to(arr, (self.num_envs, *shape))
        if arr.shape == (self.num_envs, *shape):
            return arr
        raise ValueError(
            f"options[{name!r}] must have shape {shape} or {(self.num_envs, *shape)}, "
            f"got {arr.shape}"
        )

    @staticmethod
    def _masked_info(info: dict[str, Any], rows: BoolArray) -> dict[str, Any]:
        """Info of a partial reset: the masks are True only for the reset rows."""
        out: dict[str, Any] = {}
        for key, val in info.items():
            if isinstance(val, dict):
                out[key] = OmniRobotPTRASVectorEnv._masked_info(val, rows)
            elif key.startswith("_"):
                out[key] = val & rows
            else:
                out[key] = val
        return out

    def _row_mask(self, rows: IntArray) -> BoolArray:
        m = np.zeros(self.num_envs, dtype=bool)
        m[rows] = True
        return m

    def _reset_rows(
        self,
        rows: IntArray,
        seeds: list[int | None],
        x0_all: FloatArray | None,
        th_all: FloatArray | None,
    ) -> BoolArray:
        """Reset sub-envs ``rows``: per-row draws in the single env's order, then batched set-up.

        Mirrors :meth:`OmniRobotPTRASEnv.reset` (layout, x0 with its tube, theta0,
        disturbance), using the template env's helpers for the tube choice.
        """
        base = self.single_env
        pool = self.tube_pool
        R = rows.size
        x0s = np.empty((R, 2))
        th0s = np.empty(R)
        G = np.empty((R, _NH))
        U = np.empty((R, 2 * _NH))
        cs = np.empty((R, 3, 3))
        oms = np.empty((R, 3, 3))
        phs = np.empty((R, 3, 3))
        made = np.zeros(R, dtype=bool)
        fast = self._fast_draws
        threshold = base._b_threshold
        tanh, exp, log = math.tanh, math.exp, math.log
        a1, a2 = self.a1, self.a2
        base_table = base._base_table
        bc1, bc2, br1, br2 = self._tab0_base[:4]
        uniform = base.x0_sampling == "uniform"
        random_layout = self.random_layout
        fixed_tube = bool(getattr(base, "_fixed_tube", False))
        margin = base.x0_margin
        nh = _single._N_HARMONICS
        ones3 = np.ones(nh)
        two_pi = _single._TWO_PI
        S = base._base_spec.initial_set
        s_lo0, s_hi0 = S.lower + margin, S.upper - margin
        l0, l1 = s_lo0.tolist()
        h0, h1 = s_hi0.tolist()
        d0, d1 = (s_hi0 - s_lo0).tolist()
        slot_list = self._slot[rows].tolist()
        slot_of, refs = pool._slot_of, pool.refs
        pool_tubes = pool.tubes
        # start cells of S (the single env's partition) -> cached (tube, table)
        cells = self._cells
        e0, e1 = base._start_edges
        n0, n1 = len(e0) - 1, len(e1) - 1
        for r, i in enumerate(rows.tolist()):
            if seeds[r] is not None:
                self._rngs[i], _ = seeding.np_random(seeds[r])
            elif self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random()
            rng = self._rngs[i]
            assert rng is not None
            x0_opt = None if x0_all is None else base._check_x0(x0_all[i])
            th_opt = None
            if th_all is not None:
                th_opt = _single._check_real("options['theta0']", float(th_all[i]))
            # -- layout -----------------------------------------------------------------------
            if random_layout:
                base._sample_layout(rng)
            spec, tube, table = base._layout_spec, base._layout_tube, base._layout_table
            if spec is not base._base_spec:
                S = spec.initial_set
                s_lo, s_hi = S.lower + margin, S.upper - margin
            else:
                s_lo, s_hi = s_lo0, s_hi0
            # -- initial state and its tube ---------------------------------------------------
            use_tube, use_table, made_r = tube, table, False
            q_next: float | None = None  # a drawn double not used yet (see below)
            for attempt in range(_single._MAX_X0_TRIES):
                if x0_opt is not None:
                    x0a, x0b = x0_opt.tolist()
                elif fast and uniform and th_opt is None and spec is base._base_spec:
                    # x0 = lo + (hi - lo) * random(2), redrawn until strictly inside; the
                    # heading's uniform draw follows directly, so three doubles are drawn
                    # at once and a redraw reuses the third one (same stream of doubles)
                    for _ in range(_single._MAX_X0_DRAWS):
                        if q_next is None:
                            q0, q1, q_next = rng.random(3).tolist()
                        else:
                            q0, q1 = q_next, float(rng.random())
                            q_next = None
                        x0a, x0b = l0 + d0 * q0, l1 + d1 * q1
                        if l0 < x0a < h0 and l1 < x0b < h1:
                            break
                else:
                    x0a, x0b = base._sample_x0(rng, s_lo, s_hi, table).tolist()
                if table is base_table:
                    # OmniRobotPTRASEnv._b_of_error, inlined
                    e_a, e_b = (x0a - bc1) / br1, (x0b - bc2) / br2
                    z_a, z_b = a1 * e_a * tanh(a2 * e_a), a1 * e_b * tanh(a2 * e_b)
                    zm = z_a if z_a > z_b else z_b
                    b0 = 1.0 - (zm + log(exp(z_a - zm) + exp(z_b - zm))) / a1
                else:
                    b0 = base._b_table(table, 0.0, x0a, x0b)
                if b0 >= threshold:
                    use_tube, use_table = tube, table
                    break
                if fixed_tube:  # the env's tube= option: always that tube, starts must suit it
                    msg = base._low_start_message(np.array((x0a, x0b)), table)
                    if x0_opt is not None:
                        raise ValueError(msg)
                    self.x0_resampled += 1
                    if attempt == _single._MAX_X0_TRIES - 1:
                        raise RuntimeError(f"reset: {msg}")
                    continue
                if not random_layout:
                    j0 = bisect_right(e0, x0a) - 1
                    j1 = bisect_right(e1, x0b) - 1
                    cached = cells.get((j0, j1))
                    if cached is None and 0 <= j0 < n0 and 0 <= j1 < n1:
                        cached, made_r = base._start_tube(np.array((x0a, x0b)))
                        if cached is not None:
                            cells[(j0, j1)] = cached
                    if cached is not None:
                        use_tube, use_table = cached
                        break
                    if (x0_opt is None and base._require_viable
                            and base._cell_has_no_tube(np.array((x0a, x0b)))):
                        # as the single env: no viable tube for this start cell, draw again
                        self.x0_resampled += 1
                        if attempt == _single._MAX_X0_TRIES - 1:
                            raise RuntimeError(
                                f"reset: {_single._MAX_X0_TRIES} sampled starts fell in cells "
                                "of S without a tube that meets the shield's viability conditions"
                            )
                        continue
                x0 = np.array((x0a, x0b))
                try:
                    use_tube = base._synthesize(spec, x0)
                except InfeasibleSpecError as exc:
                    if x0_opt is not None:
                        raise ValueError(
                            f"options['x0'] = {x0.tolist()}: no certified tube starts there "
                            f"with b(0, x0) >= {threshold:.4g} ({exc})"
                        ) from exc
                    self.x0_resampled += 1
                    if attempt == _single._MAX_X0_TRIES - 1:
                        raise RuntimeError(
                            f"reset: no certified tube found for {_single._MAX_X0_TRIES} sampled "
                            f"initial positions in S {S!r}; last failure: {exc}"
                        ) from exc
                    continue
                use_table = _single._TubeTable(use_tube)
                made_r = True
                break
            # -- heading and disturbance ------------------------------------------------------
            if th_opt is not None:
                th0 = th_opt
            elif fast:
                q = q_next if q_next is not None else rng.random()
                th0 = -math.pi + (math.pi - -math.pi) * q
            else:
                th0 = float(rng.uniform(-math.pi, math.pi))
            if fast:  # (into the rows: the same draws as returning arrays, checked)
                rng.standard_exponential(out=G[r])
                rng.random(out=U[r])
            else:
                cs[r] = rng.dirichlet(ones3, size=3)
                oms[r] = rng.uniform(0.5, 3.0, size=(3, nh))
                phs[r] = rng.uniform(0.0, two_pi, size=(3, nh))
            x0s[r, 0] = x0a
            x0s[r, 1] = x0b
            th0s[r] = th0
            made[r] = made_r
            old = slot_list[r]
            if old < 0 or pool_tubes[old] is not use_tube:
                # TubePool.acquire / release, inlined where they only count references
                sl = slot_of.get(id(use_tube))
                if sl is not None and refs[sl] > 0:
                    refs[sl] += 1
                else:
                    sl = pool.acquire(use_tube, use_table, spec)
                slot_list[r] = sl
                if old >= 0:
                    if refs[old] > 1:
                        refs[old] -= 1
                    else:
                        pool.release(old)
        self._slot[rows] = slot_list
        if fast:
            c, om, ph = _FastDraws.finish(G, U, two_pi)
        else:
            c, om, ph = cs.reshape(R, _NH), oms.reshape(R, _NH), phs.reshape(R, _NH)
        self.reset_count += R
        self.tube_resynthesized += int(made.sum())
        self._setup_rows(rows, x0s, th0s, c, om, ph)
        return made

    def _setup_rows(
        self,
        rows: IntArray,
        x0s: FloatArray,
        th0s: FloatArray,
        c: FloatArray,
        om: FloatArray,
        ph: FloatArray,
    ) -> None:
        """Set-up of the reset rows (c, om, ph: (R, 9) in the single env's order): one
        compiled loop (:func:`_setup_kernel`, the formulas of the single env's reset)."""
        pool = self.tube_pool
        nb = pool.n_boxes
        if self._boxes.shape[1] != nb:
            grown = np.empty((8, nb, self.num_envs))
            grown[:] = np.array(_EMPTY_BOX)[:, None, None]
            grown[:, : self._boxes.shape[1]] = self._boxes
            self._boxes = grown
        sh = self._small_h
        _setup_kernel(
            rows, x0s, th0s, c, om, ph, self._setup_fp, _GL_U, self._sh_c, self._sh_s,
            sh.use_series, self._slot[rows], pool.K1, pool.env_rows, pool.boxes, pool.moving,
            self._obs_low, self._obs_high, self._dist, self._B, self._P, self._Rot, self._Zc,
            self._Zs, self._x1, self._x2, self._th, self._cth, self._sth, self._k, self._t,
            self._reached, self._reach_time, self._left_T, self._d_prev, self._boxes,
            self._moving, self._min_clear, self._obs, self._last_b,
        )  # fmt: skip

    # =========================================================================================
    # step
    # =========================================================================================
    def step(
        self, actions: Any
    ) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        t_start = time.perf_counter()
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        N = self.num_envs
        act = np.asarray(actions, dtype=np.float64)
        if act.shape != (N, 3):
            raise ValueError(f"actions must have shape ({N}, 3), got {act.shape}")
        pending = self._ended
        any_pending = bool(pending.any())
        if any_pending:
            if self.autoreset_mode == AutoresetMode.DISABLED:
                bad_rows = np.flatnonzero(pending).tolist()
                raise RuntimeError(
                    f"step() called on sub-envs {bad_rows[:10]} whose episode ended; reset them "
                    "with reset(options={'reset_mask': mask}) (autoreset_mode=DISABLED)"
                )
            act = act.copy()
            act[pending] = 0.0  # ignored: these sub-envs are reset below
        self._check_actions(act)
        k1 = self._k + 1
        if any_pending:
            np.minimum(k1, self._n_steps, out=k1)
        t1 = self._times[k1]
        obs = np.empty((N, 14), dtype=np.float32)
        b = np.empty(N)
        reward = np.empty(N)
        terminated = np.empty(N, dtype=bool)
        truncated = np.empty(N, dtype=bool)
        success = np.empty(N, dtype=bool)
        violated = np.empty(N, dtype=bool)
        outside = np.empty(N, dtype=bool)
        unsafe = np.empty(N, dtype=bool)
        near = np.empty(N, dtype=bool)
        old = np.empty((3, N))
        pool = self.tube_pool
        _step_kernel(
            np.ascontiguousarray(act), k1, t1, self._step_fp, self._step_ip, self._sm_c,
            self._sm_s, _GL_U, _GL_W, self._P, self._Rot, self._B, self._Zc, self._Zs,
            self._x1, self._x2, self._th, self._cth, self._sth, self._t, self._boxes,
            self._moving, self._min_clear, self._reached, self._reach_time, self._left_T,
            self._d_prev, self._slot, pool.K1, pool.env_rows, self._obs_low, self._obs_high,
            obs, b, reward, terminated, truncated, success, violated, outside, unsafe, near, old,
        )  # fmt: skip
        if any_pending:
            near[pending] = False
        if near.any():
            self._check_between(
                np.flatnonzero(near), act, k1, t1, old,
                (reward, terminated, truncated, success, violated, outside, unsafe),
            )
        self._k = k1
        self._t = t1
        self._obs = obs
        self._last_b = b
        info = self._info(success, violated.astype(np.float64), violated, (outside, unsafe), b)
        if any_pending:
            rows = np.flatnonzero(pending)
            reward[rows] = 0.0
            terminated[rows] = False
            truncated[rows] = False
            made = self._reset_rows(rows, [None] * rows.size, None, None)
            self._patch_reset_info(info, rows, made)
        self._ended = terminated | truncated
        self.timing["step_s"] += time.perf_counter() - t_start
        return obs, reward, terminated, truncated, info

    def _check_between(
        self,
        rows: IntArray,
        act: FloatArray,
        k1: IntArray,
        t1: FloatArray,
        old: FloatArray,
        out: tuple[FloatArray, BoolArray, BoolArray, BoolArray, BoolArray, BoolArray, BoolArray],
    ) -> None:
        """The single env's check of the motion between the instants for the flagged ``rows``
        (:meth:`OmniRobotPTRASEnv.motion_violation` of the template env, loaded with each
        row's disturbance and run on the row's spec); a violation found there turns the
        step into the single env's violating step (cost, -10, termination, no success)."""
        reward, terminated, truncated, success, violated, outside, unsafe = out
        base = self.single_env
        saved = base.disturbance_state()
        w_bar = self.w_bar
        max_ep = self._max_episode_steps
        try:
            for i in rows.tolist():
                amp, om, ph = self._dist[i, 0], self._dist[i, 1], self._dist[i, 2]
                c = amp / w_bar if w_bar > 0.0 else np.zeros_like(amp)
                base._set_disturbance(c.reshape(3, -1), om.reshape(3, -1), ph.reshape(3, -1))
                v1, v2, w = (act[i] * self._scale).tolist()
                last = (*old[:, i].tolist(), float(self._t[i]), float(t1[i]), v1, v2, w, None)
                spec = self.tube_pool.tube_of(int(self._slot[i])).spec
                kind = base.motion_violation(spec, last, float(self._x1[i]), float(self._x2[i]))
                if kind is None:
                    continue
                reward[i] -= 20.0 if success[i] else 10.0
                success[i] = False
                violated[i] = terminated[i] = True
                truncated[i] = max_ep is not None and int(k1[i]) >= max_ep
                outside[i] = kind == "outside_X"
                unsafe[i] = kind == "unsafe"
                if unsafe[i]:
                    self._min_clear[i] = 0.0
        finally:
            base.set_disturbance_state(saved)

    def _check_actions(self, act: FloatArray) -> None:
        lim = 1.0 + _single._ACTION_TOL
        if float(act.max(initial=0.0)) <= lim and float(act.min(initial=0.0)) >= -lim:
            return  # (NaN makes max / min NaN, which fails both comparisons)
        bad = ~(np.abs(act) <= lim)
        i, j = (int(v) for v in np.argwhere(bad)[0])
        val = float(act[i, j])
        if not math.isfinite(val):
            raise ValueError(
                f"action of sub-env {i} must be finite, got {act[i].tolist()} (component {j})"
            )
        raise ValueError(
            f"action component {j} of sub-env {i} = {val!r} is outside [-1, 1] "
            f"(tolerance {_single._ACTION_TOL}); actions are not clipped"
        )

    def _patch_reset_info(self, info: dict[str, Any], rows: IntArray, made: BoolArray) -> None:
        """Replace the step info of the autoreset ``rows`` by their reset info."""
        info["is_success"][rows] = False
        info["stayed_in_target"][rows] = False
        info["cost"][rows] = 0.0
        info["t"][rows] = 0.0
        info["x"][rows, 0] = self._x1[rows]
        info["x"][rows, 1] = self._x2[rows]
        info["x"][rows, 2] = self._th[rows]
        sp = info["spec"]
        sp["reached"][rows] = False
        sp["reach_time"][rows] = np.nan
        sp["violated"][rows] = False
        sp["violation"][rows] = None
        sp["min_clearance"][rows] = self._min_clear[rows]
        sp["b"][rows] = self._last_b[rows]
        rs = np.zeros(self.num_envs, dtype=bool)
        rs[rows] = made
        info["tube_resynthesized"] = rs
        info["_tube_resynthesized"] = self._row_mask(rows)

    # =========================================================================================
    # info
    # =========================================================================================
    def _info(
        self,
        success: BoolArray,
        cost: FloatArray,
        violated: BoolArray,
        kinds: tuple[BoolArray, BoolArray] | None,
        b: FloatArray,
    ) -> dict[str, Any]:
        N = self.num_envs
        violation = np.full(N, None, dtype=object)
        if kinds is not None and violated.any():
            outside, unsafe = kinds
            violation[outside] = "outside_X"
            violation[unsafe] = "unsafe"
        ones = np.ones(N, dtype=bool)
        spec = {
            "reached": self._reached.copy(),
            "reach_time": self._reach_time.copy(),
            "violated": violated.copy(),
            "violation": violation,
            "min_clearance": self._min_clear.copy(),
            "b": b.copy(),
            "_reached": ones,
            "_reach_time": ones.copy(),
            "_violated": ones.copy(),
            "_violation": ones.copy(),
            "_min_clearance": ones.copy(),
            "_b": ones.copy(),
        }
        x = np.empty((N, 3))
        x[:, 0] = self._x1
        x[:, 1] = self._x2
        x[:, 2] = self._th
        return {
            "is_success": success.copy(),
            "cost": cost,
            "stayed_in_target": self._reached & ~self._left_T,
            "_stayed_in_target": ones.copy(),
            "spec": spec,
            "t": self._t.copy(),
            "x": x,
            "_is_success": ones.copy(),
            "_cost": ones.copy(),
            "_spec": ones.copy(),
            "_t": ones.copy(),
            "_x": ones.copy(),
        }

    # =========================================================================================
    # batched shield protocol
    # =========================================================================================
    def shield_state(self) -> dict[str, Any]:
        """Current state arrays (do not modify): x1, x2, th, cth, sth, k, t, slot (N,)."""
        return {
            "x1": self._x1,
            "x2": self._x2,
            "th": self._th,
            "cth": self._cth,
            "sth": self._sth,
            "k": self._k,
            "t": self._t,
            "slot": self._slot,
        }

    def shield_states(self) -> tuple[FloatArray, FloatArray]:
        """The plant state rows (x1, x2, theta) (N, 3) and the (empty) parameter rows."""
        return np.stack([self._x1, self._x2, self._th], axis=1), self._no_params

    def shield_times(self) -> FloatArray:
        """The time of every sub-env (N,)."""
        return self._t

    def shield_tubes(self) -> tuple[list[Tube | None], IntArray]:
        """The pool's tubes (None: a free slot) and each sub-env's slot in it."""
        return self.tube_pool.tubes, self._slot

    @property
    def shield_small_angle(self) -> tuple[float, bool, FloatArray, FloatArray]:
        """(bound, use_series, cos coefficients, sin(x)/x coefficients) of the Taylor series
        for cos and sin of the in-period angle
        |omega tau / 2| <= (omega_max + w_bar) dt / 2 of the nominal prediction (libm beyond
        ``bound``): the batched shield's compiled prediction uses the same series as the
        integrator."""
        small = self._small
        return small.bound, small.use_series, np.array(small._c), np.array(small._s)

    def close_extras(self, **kwargs: Any) -> None:
        self.single_env.close()
