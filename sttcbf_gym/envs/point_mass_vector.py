"""Native Gymnasium vector env of the point mass: N rows of the env model at once.

:class:`PointMassVectorEnv` steps ``num_envs`` copies of
:class:`~sttcbf_gym.envs.point_mass.PointMassEnv` in one compiled loop over rows
(:func:`step_rows`), each row running :func:`~sttcbf_gym.envs.point_mass_model.advance_row`
(dynamics and the between-instant spec check), the function the single env runs on its one
row; resets run the model's reset (:class:`~sttcbf_gym.envs.point_mass_model.PointMassModel`)
row by row. So sub-env i gives the
same observations, rewards, terminations and infos as a single env reset with seed s + i and
fed the same actions, bit for bit (tested).

State (structure of arrays): ``(N, 2n)`` rows (y, v) (v stays 0 at relative degree 1), times
and step indices ``(N,)``, the disturbance's (om, ph) ``(N, n)``, a tube slot ``(N,)``. The
distinct tubes of the rows (x0-aware start tubes, as in the single env) live in slots; each slot
holds the tube's centre and radius at the control instants (for b) and, for the worst-case
disturbance, the centre at every hold instant of every period, computed once per tube by
:meth:`~sttcbf_gym.tube.Tube.center_radius` exactly as the single env computes them per step.

Autoreset: Gymnasium 1.x ``NEXT_STEP`` (default; the step after a sub-env ended resets it,
ignores its action and returns its reset observation, reward 0, terminated = truncated = False
and the reset info ``t``, ``b``, as :class:`gymnasium.vector.SyncVectorEnv` does) or
``DISABLED`` (``step`` raises for ended sub-envs; reset them with
``reset(options={"reset_mask": mask})``). Seeds: ``reset(seed=s)`` seeds sub-env i with
s + i (or a list of N seeds / Nones), each sub-env keeping its own generator.

Infos are batched as ``SyncVectorEnv`` batches them (each key with its ``_key`` mask, True
for the sub-envs whose own info has the key), with one deviation: ``info["spec"]
["missed_windows"]`` is an ``(N, n_windows)`` bool array (row i: the windows missed so far)
where the single env has the sorted list of their indices (numeric arrays instead of a
Python list per sub-env per step). ``violation`` is an object array of None / kind names.

Disturbances: ``"random"`` and ``"worst"``; a callable cannot run inside the compiled loop and
is refused with ``ValueError`` (use ``SyncVectorEnv`` of ``PointMassEnv``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import njit
from numpy.typing import NDArray

from sttcbf_gym import plants
from sttcbf_gym.barrier import barrier_of_error
from sttcbf_gym.disturbance import HOLD_STEPS, DisturbanceFn
from sttcbf_gym.envs.motion_check import MAX_EVALS, TIME_TOL, motion_scratch, motion_stack_size
from sttcbf_gym.envs.point_mass_model import (
    VIOLATIONS,
    WORST,
    PointMassModel,
    advance_row,
    hold_times_row,
    step_outcome,
    time_grid,
)
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube
from sttcbf_gym.validation import check_keys

__all__ = ["PointMassVectorEnv", "step_rows"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
_ACTION_TOL = 1e-6  # as the single env: |a_i| <= 1 + 1e-6
_VIOLATION_NAMES = np.array(VIOLATIONS, dtype=object)


@njit(cache=True, nogil=True)
def step_rows(
    act: FloatArray, u_max: float, active: BoolArray, k: IntArray, times: FloatArray,
    hold_tab: FloatArray, ctab: FloatArray, slot: IntArray, S0: FloatArray, S1: FloatArray,
    OM: FloatArray, PH: FloatArray, w_bar: float, rd: int, mode: int, dt: float,
    res: IntArray, miss: BoolArray,
    X: FloatArray, U_box: FloatArray, U_t: FloatArray, W_box: FloatArray, W_t: FloatArray,
) -> None:
    """:func:`~sttcbf_gym.envs.point_mass_model.advance_row` on every active row.

    act (N, n) actions; S0 / S1 (N, 2n) rows (y, v) before / after; hold_tab (K, H + 1) the
    hold instants of period k; ctab (slots, K, H, n) the tube centres there (worst mode);
    res (N, 3) (outside X, unsafe, resolved) and miss (N, n_windows) of the period (inactive
    rows: no violation)."""
    N, n = act.shape
    H = hold_tab.shape[1] - 1
    u, V, A = np.empty(n), np.empty(n), np.empty(n)
    KY, KV, KW = np.empty((H + 1, n)), np.empty((H + 1, n)), np.empty((H, n))
    empty_c = np.zeros((H, n))
    nu, nw = U_box.shape[0], W_box.shape[0]
    h_max = 0.0
    for kk in range(times.size - 1):
        h_max = max(h_max, times[kk + 1] - times[kk])
    cap = motion_stack_size(1 + 2 * (nu + nw), 0.0, h_max, TIME_TOL, MAX_EVALS)
    scratch = motion_scratch(n, nu, nw, cap)
    for i in range(N):
        if not active[i]:
            S1[i, :] = S0[i, :]
            res[i, 0], res[i, 1], res[i, 2] = 0, 0, 1
            miss[i, :] = False
            continue
        for j in range(n):
            u[j] = act[i, j] * u_max
        kk = k[i]
        C = ctab[slot[i], kk] if mode == WORST else empty_c
        advance_row(
            S0[i, :n], S0[i, n:], u, times[kk], times[kk + 1], OM[i], PH[i], hold_tab[kk], C,
            w_bar, rd, mode, dt, KY, KV, KW, S1[i, :n], S1[i, n:], V, A, res[i], miss[i],
            X, U_box, U_t, W_box, W_t, scratch,
        )


class _TubeSlots:
    """The distinct tubes of the rows and their tables at the grid's instants."""

    def __init__(self, times: FloatArray, hold_tab: FloatArray, worst: bool) -> None:
        self.times, self.hold_tab, self.worst = times, hold_tab, worst
        self.tubes: list[Tube] = []
        self._index: dict[int, int] = {}
        self._cr: list[FloatArray] = []
        self._c: list[FloatArray] = []
        self.cr = np.zeros((0, times.size, 2, 0))
        self.ctab = np.zeros((1, 1, 1, 1))

    def slot_of(self, tube: Tube) -> int:
        """The slot of ``tube`` (made on first use)."""
        key = id(tube)
        if key in self._index:
            return self._index[key]
        t_c = tube.t_c
        c, r = tube.center_radius(np.minimum(self.times, t_c), 0)[:2]
        self._cr.append(np.stack([c, r], axis=1))  # (K + 1, 2, n)
        self.cr = np.ascontiguousarray(np.stack(self._cr))
        if self.worst:
            hold = np.minimum(self.hold_tab[:, :-1], t_c)
            self._c.append(tube.center_radius(hold, 0)[0])  # (K, H, n)
            self.ctab = np.ascontiguousarray(np.stack(self._c))
        self.tubes.append(tube)
        self._index[key] = len(self.tubes) - 1
        return len(self.tubes) - 1


class PointMassVectorEnv(VectorEnv):
    """``num_envs`` point masses stepped together (see the module docstring).

    Args:
        spec, relative_degree, control_period, u_max, disturbance_bound, tube, x0,
            disturbance: as :class:`~sttcbf_gym.envs.point_mass.PointMassEnv`, shared by all
            sub-envs (``disturbance``: "random" or "worst").
        num_envs: number of sub-environments N.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default) or ``AutoresetMode.DISABLED``
            (or their string values).

    Spaces: ``single_observation_space`` / ``single_action_space`` are the single env's;
    ``observation_space`` (N, n rd + 1) float32, ``action_space`` (N, n) float32 in [-1, 1].

    Shield members (one value for all rows): ``relative_degree``, ``control_period``,
    ``disturbance_bound``, ``input_lower`` / ``input_upper`` (n,), :meth:`action_to_input` /
    :meth:`input_to_action` on (N, n), :meth:`shield_states`, :meth:`shield_times`,
    :meth:`shield_tubes`.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        spec: Spec,
        num_envs: int = 1,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        relative_degree: int = 1,
        control_period: float = 0.05,
        u_max: float = 2.0,
        disturbance_bound: float = 0.0,
        tube: Tube | None = None,
        x0: FloatArray | None = None,
        disturbance: str | DisturbanceFn = "random",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer):
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED):
            raise ValueError(
                f"autoreset_mode must be NEXT_STEP or DISABLED, got {autoreset_mode!r}"
            )
        if callable(disturbance):
            raise ValueError(
                "PointMassVectorEnv supports disturbance='random' or 'worst', got a callable "
                f"{disturbance!r} (it cannot run in the compiled loop); use "
                "gymnasium.vector.SyncVectorEnv of PointMassEnv for a callable"
            )
        self.model = m = PointMassModel(
            spec, relative_degree, control_period, u_max, disturbance_bound, tube, x0,
            disturbance,
        )
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        N = self.num_envs = int(num_envs)
        n = self.n = m.n
        self.task_spec = spec
        self.tube = m.tube
        self.relative_degree = m.relative_degree
        self.control_period = m.control_period
        self.u_max = m.u_max
        self.disturbance_bound = m.disturbance_bound
        #: the plant the batched shield sees (sttcbf_gym.plants)
        self.plant = (plants.integrator(spec.n, self.u_max) if m.relative_degree == 1
                      else plants.double_integrator(spec.n))  # fmt: skip
        self.disturbance_mode = m.disturbance_mode
        self.input_lower = np.full(n, -self.u_max)
        self.input_upper = np.full(n, self.u_max)
        self.a1, self.a2 = m.a1, m.a2
        self.x0_barrier_threshold = m.x0_barrier_threshold
        self.render_mode = None
        self.single_action_space = m.action_space()
        self.single_observation_space = m.observation_space()
        self.observation_space = batch_space(self.single_observation_space, N)
        self.action_space = batch_space(self.single_action_space, N)

        self._times = time_grid(spec.t_c, m.control_period)
        K = self._times.size - 1
        self._hold = np.empty((K, HOLD_STEPS + 1))
        for kk in range(K):
            hold_times_row(self._times[kk], self._times[kk + 1], self._hold[kk])
        self._slots = _TubeSlots(self._times, self._hold, m.mode == WORST)
        self._slots.slot_of(m.tube)
        self._S = np.zeros((N, 2 * n))
        self._t = np.zeros(N)
        self._k = np.zeros(N, dtype=np.int64)
        self._om = np.ones((N, n))
        self._ph = np.zeros((N, n))
        self._slot = np.zeros(N, dtype=np.int64)
        self._b = np.zeros(N)
        self._violated = np.zeros(N, dtype=bool)
        self._missed = np.zeros((N, len(spec.windows)), dtype=bool)
        self._ended = np.zeros(N, dtype=bool)
        self._rngs: list[np.random.Generator | None] = [None] * N
        self._obs = np.zeros((N, self.single_observation_space.shape[0]), dtype=np.float32)
        self._ready = False

    # -- state and shield members --------------------------------------------------------------
    @property
    def max_steps(self) -> int:
        """Steps per episode (the control instants after 0 up to t_c)."""
        return self._times.size - 1

    @property
    def shield_velocity_authority(self) -> float | None:
        """As the single env: u_max at relative degree 1, None at degree 2."""
        return self.u_max if self.relative_degree == 1 else None

    @property
    def autoreset_pending(self) -> BoolArray:
        """(N,) sub-envs whose episode ended at the last step (reset by the next ``step``)."""
        return self._ended.copy()

    def end_episodes(self, rows: Any) -> None:
        """End the episodes of sub-envs ``rows`` now (a wrapper terminated them): the next
        ``step`` resets them (NEXT_STEP) or refuses them until reset (DISABLED)."""
        self._ended[np.asarray(rows, dtype=np.int64)] = True

    def shield_states(self) -> tuple[FloatArray, FloatArray]:
        """(X (N, nx), P (N, 0)): x = y (degree 1) or (y, y_dot) (degree 2); views, read only."""
        nx = self.n * self.relative_degree
        return self._S[:, :nx], np.empty((self.num_envs, 0))

    def shield_times(self) -> FloatArray:
        """(N,) the sub-envs' times (a view, read only)."""
        return self._t

    def shield_tubes(self) -> tuple[list[Tube], IntArray]:
        """(tubes, slot): row i runs on tubes[slot[i]] (shared objects and a view)."""
        return self._slots.tubes, self._slot

    def tubes(self) -> list[Tube]:
        """The tube of each sub-env (list of N)."""
        return [self._slots.tubes[s] for s in self._slot.tolist()]

    def action_to_input(self, action: Any) -> FloatArray:
        return np.asarray(action, dtype=np.float64) * self.u_max

    def input_to_action(self, u: Any) -> FloatArray:
        return np.asarray(u, dtype=np.float64) / self.u_max

    # -- reset ---------------------------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset all sub-envs, or those of ``options["reset_mask"]``; option ``x0``: shape
        (n,) for all or (N, n) per sub-env."""
        N = self.num_envs
        seeds = self._seeds(seed)
        opts = dict(options) if options else {}
        check_keys("reset option", opts, ("x0", "reset_mask"))
        rows = self._mask_rows(opts.get("reset_mask"))
        if not self._ready and rows.size < N:
            raise ValueError(
                "the first reset must reset every sub-env: options['reset_mask'] is for later "
                "partial resets"
            )
        x0 = self._x0_rows(opts.get("x0"))
        self._reset_rows(rows, [seeds[i] for i in rows.tolist()], x0)
        self._ready = True
        self._ended[rows] = False
        self._obs = self._observe()
        mask = np.zeros(N, dtype=bool)
        mask[rows] = True
        info = {"t": self._t.copy(), "b": self._b.copy(), "_t": mask, "_b": mask.copy()}
        return self._obs, info

    def _seeds(self, seed: Any) -> list[int | None]:
        N = self.num_envs
        if seed is None:
            return [None] * N
        if isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            super().reset(seed=int(seed))
            return [int(seed) + i for i in range(N)]
        seeds = [None if s is None else int(s) for s in seed]
        if len(seeds) != N:
            raise ValueError(
                f"seed must be an int, None or a list of num_envs = {N} seeds, got length "
                f"{len(seeds)}"
            )
        return seeds

    def _mask_rows(self, mask: Any) -> IntArray:
        N = self.num_envs
        if mask is None:
            return np.arange(N)
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (N,):
            raise ValueError(
                f"options['reset_mask'] must be a numpy bool array of shape ({N},), got "
                f"{type(mask).__name__} {getattr(mask, 'dtype', '')} {np.shape(mask)}"
            )
        if not mask.any():
            raise ValueError("options['reset_mask'] must contain at least one True value")
        return np.flatnonzero(mask)

    def _x0_rows(self, value: Any) -> list[tuple[Any, str]]:
        """Per row: (its x0 option or None, the name its errors use)."""
        N, n = self.num_envs, self.n
        if value is None:
            return [(None, "options['x0']")] * N
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"options['x0'] must be numeric, got {value!r}") from None
        if arr.shape == (n,):
            return [(arr, "options['x0']")] * N
        if arr.shape == (N, n):
            return [(arr[i], f"options['x0'][{i}]") for i in range(N)]
        raise ValueError(f"options['x0'] must have shape ({n},) or ({N}, {n}), got {arr.shape}")

    def _reset_rows(
        self, rows: IntArray, seeds: list[int | None], x0: list[tuple[Any, str]]
    ) -> None:
        """The model's reset on each row (every start and tube checked before any row changes):
        the start, the tube (the row's current one or one made for its start), the draws."""
        m = self.model
        starts = []
        for i in rows.tolist():
            start, what = m.start(*x0[i])
            current = self._slots.tubes[self._slot[i]]
            starts.append((start, m.start_tube(start, what, current)))
        for i, seed, (start, tube) in zip(rows.tolist(), seeds, starts, strict=True):
            if seed is not None or self._rngs[i] is None:
                self._rngs[i] = seeding.np_random(seed)[0]
            rng = self._rngs[i]
            assert rng is not None
            self._om[i], self._ph[i] = m.draw_disturbance(rng)
            self._slot[i] = self._slots.slot_of(tube)
            self._S[i, : self.n] = start
            self._S[i, self.n :] = 0.0
        self._t[rows] = 0.0
        self._k[rows] = 0
        self._violated[rows] = False
        self._missed[rows] = False
        self._b[rows] = self._barrier(rows)

    def _barrier(self, rows: IntArray) -> FloatArray:
        """b(min(t, t_c), y) of ``rows`` (the tube values of their slots at their instants)."""
        cr = self._slots.cr[self._slot[rows], self._k[rows]]  # (R, 2, n)
        e = (self._S[rows, : self.n] - cr[:, 0]) / cr[:, 1]
        return barrier_of_error(e, self.a1, self.a2)[0]

    def _observe(self) -> NDArray[np.float32]:
        nx = self.n * self.relative_degree
        obs = np.empty((self.num_envs, nx + 1), dtype=np.float32)
        obs[:, :nx] = self._S[:, :nx]
        obs[:, nx] = self._t / self.task_spec.t_c
        return obs

    # -- step ----------------------------------------------------------------------------------
    def step(
        self, actions: Any
    ) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        N, n, m = self.num_envs, self.n, self.model
        act = np.array(actions, dtype=np.float64)  # a copy: pending rows are zeroed
        if act.shape != (N, n):
            raise ValueError(f"actions must have shape ({N}, {n}), got {act.shape}")
        pending = self._ended.copy()
        if pending.any() and self.autoreset_mode == AutoresetMode.DISABLED:
            raise RuntimeError(
                f"step() called on sub-envs {np.flatnonzero(pending)[:10].tolist()} whose "
                "episode ended; reset them with reset(options={'reset_mask': mask}) "
                "(autoreset_mode=DISABLED)"
            )
        act[pending] = 0.0  # ignored: these sub-envs are reset below
        self._check_actions(act)
        active = ~pending
        S1 = np.empty_like(self._S)
        res = np.empty((N, 3), dtype=np.int64)
        missed_now = np.empty_like(self._missed)
        step_rows(
            act, self.u_max, active, self._k, self._times, self._hold, self._slots.ctab,
            self._slot, self._S, S1, self._om, self._ph, self.disturbance_bound,
            self.relative_degree, m.mode, self.control_period, res, missed_now, *m.sets.args(),
        )
        outside, unsafe, resolved = res[:, 0] != 0, res[:, 1] != 0, res[:, 2] != 0
        self._S = S1
        self._k = np.where(active, self._k + 1, self._k)
        self._t = self._times[self._k]
        self._missed |= missed_now
        at_tc = self._t >= self.task_spec.t_c - 1e-9
        code, terminated, truncated, reward = step_outcome(
            outside, unsafe, missed_now.any(axis=1), at_tc
        )
        terminated &= active
        truncated &= active
        self._violated |= code != 0
        self._b = self._barrier(np.arange(N))
        info = self._step_info(code, truncated & ~self._violated, resolved, active)
        rows = np.flatnonzero(pending)
        if rows.size:
            self._reset_rows(rows, [None] * rows.size, self._x0_rows(None))
            info["b"] = self._b.copy()
            info["_b"] = pending
            info["t"][rows] = 0.0
        self._ended = terminated | truncated
        self._obs = self._observe()
        return self._obs, reward, terminated, truncated, info

    def _check_actions(self, act: FloatArray) -> None:
        lim = 1.0 + _ACTION_TOL
        if float(act.max(initial=0.0)) <= lim and float(act.min(initial=0.0)) >= -lim:
            return  # (NaN makes max / min NaN, which fails both comparisons)
        i, j = (int(v) for v in np.argwhere(~(np.abs(act) <= lim))[0])
        val = float(act[i, j])
        if not math.isfinite(val):
            raise ValueError(f"action of sub-env {i} must be finite, got {act[i].tolist()}")
        raise ValueError(
            f"action component {j} of sub-env {i} = {val!r} is outside [-1, 1] "
            f"(tolerance {_ACTION_TOL}); actions are not clipped"
        )

    def _step_info(
        self, code: IntArray, success: BoolArray, resolved: BoolArray, stepped: BoolArray
    ) -> dict[str, Any]:
        """The single envs' step infos batched (keys masked by the rows that stepped)."""
        mk = stepped.copy
        spec = {
            "violated": self._violated.copy(),
            "violation": _VIOLATION_NAMES[code],
            "missed_windows": self._missed.copy(),
            "resolved": resolved,
            "b": self._b.copy(),
            "_violated": mk(), "_violation": mk(), "_missed_windows": mk(), "_resolved": mk(),
            "_b": mk(),
        }
        return {
            "cost": (code != 0).astype(np.float64),
            "t": self._t.copy(),
            "is_success": success,
            "spec": spec,
            "_cost": mk(), "_t": np.ones(self.num_envs, dtype=bool), "_is_success": mk(),
            "_spec": mk(),
        }
