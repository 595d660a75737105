"""Native batched Gymnasium vector environment for OmniRobotPTRAS (N robots at once).

:class:`OmniRobotPTRASVectorEnv` steps ``num_envs`` independent copies of
:class:`~sttcbf_gym.envs.omni_robot.OmniRobotPTRASEnv` in one compiled loop over rows
(numba, :func:`~sttcbf_gym.envs.omni_robot_model.step_rows`). Both envs are front ends of one model,
:mod:`sttcbf_gym.envs.omni_robot_model`: the single env is row 0 of the same row arrays this
env holds N rows of, and both call the same compiled row functions (dynamics, spec checks,
reward, episode end, observation, b) and the same reset (:class:`~sttcbf_gym.envs.
omni_robot_model.StartChooser`), so equal seeds and actions give equal trajectories by
construction. Resets loop in Python over the sub-envs being reset only (each sub-env's own
generator, tube choice), followed by one compiled set-up loop
(:func:`~sttcbf_gym.envs.omni_robot_model.setup_rows`).

Build it with ``gym.make_vec("OmniRobotPTRAS-v0", num_envs=N,
vectorization_mode="vector_entry_point")`` or directly; every keyword argument of the single
env is accepted (same meaning) and shared by all sub-envs.

How the batching works
----------------------
* **Layout.** Every sub-env is one row of the model's row arrays (state ``Z``, counters
  ``IS``, disturbance tables ``DW``): a step reads and writes one short contiguous stretch of
  memory per sub-env.
* **Tubes.** Each sub-env carries its own tube (the cached tube, a start-cell tube, an
  x0-specific tube, the env's ``tube=`` or, with ``random_layout``, a fresh tube per reset).
  The distinct tubes live in a :class:`TubePool`: one slot per tube, holding the tube's values
  at every control instant t_k (c1, c2, r1, r2, c1_dot, c2_dot, from the model's
  :class:`~sttcbf_gym.envs.omni_robot_model.TubeTable`, the single env's own values) and its
  unsafe boxes. A step gathers these by ``slot * K1 + k``: there is no per-step spline
  evaluation. Slots are reference counted; unused slots stay cached (LRU) so that recurring
  tubes (the start cells) are built once. Extensions (the batched shield) register extra
  per-slot tables. Memory: about 8 KB per live tube, plus about 40 KB with the batched shield.
* **Trigonometry**: see :mod:`sttcbf_gym.envs.omni_robot_model` (phasors, rotations, a short
  Taylor series of the small in-period angle; no libm cos/sin per step).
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
``np.random.Generator`` and draws its reset randomness (x0, theta0, disturbance, layout) with
the single env's code. Hence sub-env i reproduces ``OmniRobotPTRASEnv`` reset with seed
s + i (and its later unseeded resets) under the same actions.

Deviations from the single env
------------------------------
* ``info["spec"]["reach_time"]`` is a float array with ``nan`` where the single env has
  ``None`` (numeric arrays are what vector consumers need; note that gymnasium's
  ``SyncVectorEnv`` cannot even batch a None/float mix). ``info["spec"]["violation"]`` is an
  object array of ``None`` / ``"unsafe"`` / ``"outside_X"`` as in the single env.
* ``render_mode`` must be ``None`` (no rendering of the batch); there is no ``trajectory()``.
* ``disturbance``: ``"random"`` runs in the compiled row loop. ``"worst"`` and callables are
  evaluated per sub-step against each sub-env's own barrier, exactly as the single env does
  (:func:`~sttcbf_gym.envs.omni_robot_model.held_plan`), one row at a time in Python: for
  testing and adversarial evaluation, not for speed.
* Options of ``reset``: ``x0`` (shape (2,) or (N, 2)), ``theta0`` (scalar or (N,)) and
  ``reset_mask``; with a mask only the masked sub-envs are reset (the info masks say which).
* The statistics counters (``reset_count``, ``tube_resynthesized``, ``x0_resampled``) are
  totals over the sub-envs.
* Per-step cost (random actions, autoresets included) is a fixed overhead of some 30 us
  plus some 0.3 us per sub-env, of which the Python part of the autoresets (each sub-env's own
  generator and tube choice, a few us per reset) is a large share: below ~3 sub-envs the
  single env is faster.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.envs import omni_robot_model as model
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.envs.omni_robot_model import (
    ACTION_TOL,
    EMPTY_BOX,
    NW,
    RESET_OPTIONS,
    TubeTable,
    setup_rows,
    step_rows,
)
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube
from sttcbf_gym.validation import check_keys, check_real

__all__ = ["OmniRobotPTRASVectorEnv", "TubePool"]


FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_EMPTY_BOX = EMPTY_BOX


# =============================================================================================
# tube pool
# =============================================================================================
SlotBuilder = Callable[[Tube, Any], dict[str, FloatArray]]



class TubePool:
    """The distinct tubes of a vector env, one slot each, with tables at the control instants.

    Tables are stored flat, (features, capacity * K1) with K1 = number of control instants,
    and gathered with :meth:`index` ``= slot * K1 + k``:

    * ``env_tab``: (c1, c2, r1, r2, c1_dot, c2_dot) at t_k, from the model's
      :class:`~sttcbf_gym.envs.omni_robot_model.TubeTable` (the single env's values);
      ``env_rows`` holds the same values row-major, (capacity * K1, 6), for the compiled
      step's gather;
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
        rows, moving = model.boxes_of(spec)
        if len(rows) > self.n_boxes:
            boxes = np.empty((self.capacity, len(rows), 8))
            boxes[:] = _EMPTY_BOX
            boxes[:, : self.n_boxes] = self.boxes
            self.boxes, self.n_boxes = boxes, len(rows)
        self.boxes[slot] = _EMPTY_BOX
        if rows:
            self.boxes[slot, : len(rows)] = rows
        self.moving[slot] = moving

    def acquire(self, tube: Tube, table: TubeTable, spec: Spec) -> int:
        """Slot of ``tube`` (built now if new), with its reference count incremented."""
        slot = self._slot_of.get(id(tube))
        if slot is None:
            slot = self._new_slot(tube, table, spec)
        if self.refs[slot] == 0:
            self._idle.pop(slot, None)
        self.refs[slot] += 1
        return slot

    def _new_slot(self, tube: Tube, table: TubeTable, spec: Spec) -> int:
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
        vals = table.instant_values(self.times)  # (K1, 6)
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
# the vector env
# =============================================================================================
class OmniRobotPTRASVectorEnv(VectorEnv):
    """``num_envs`` OmniRobotPTRAS robots stepped together (see the module docstring).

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

    Shield core: :meth:`shield_states`, :meth:`shield_times`, :meth:`shield_tubes`.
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
        mode = self._check_options(num_envs, autoreset_mode, max_episode_steps, kwargs)
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        N = self.num_envs = int(num_envs)
        # the template single env: validates the arguments, synthesizes the cached tube once
        # and owns the reset's chooser (tube choice, layouts); it is never stepped
        self.single_env = base = OmniRobotPTRASEnv(**kwargs)
        self.disturbance_mode = base.disturbance_mode
        # "worst" and callables are evaluated per sub-step against each row's barrier
        self._held = base.disturbance_mode != "random"
        self._barriers: dict[int, tuple[Tube, STTBarrier]] = {}
        self.starts = base.starts
        self.render_mode = None
        self.single_observation_space = base.observation_space
        self.single_action_space = base.action_space
        self.observation_space = batch_space(base.observation_space, N)
        self.action_space = batch_space(base.action_space, N)

        # -- constants shared by all sub-envs ----------------------------------------------------
        self.task_spec: Spec = base.task_spec
        self.tube: Tube = base.tube  # the cached tube of the task (sub-envs may use others)
        self.control_period = h = float(base.control_period)
        self.v_max, self.omega_max = base.v_max, base.omega_max
        self.w_bar = base.w_bar
        self.disturbance_bound = base.disturbance_bound
        self.shield_velocity_authority = base.shield_velocity_authority
        self.plant = base.plant
        self.input_lower, self.input_upper = base.input_lower.copy(), base.input_upper.copy()
        self.a1, self.a2 = base.a1, base.a2
        self.stay_until_tc = base.stay_until_tc
        self.random_layout = base.random_layout
        self._n_steps = int(base.max_steps)
        self._max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._scale = self.input_upper.copy()
        self._times = base.instant_times()
        self._fp, self._ip, self._ser, self._small = model.model_params(
            self.task_spec, v_max=self.v_max, omega_max=self.omega_max, w_bar=self.w_bar, h=h,
            a1=self.a1, a2=self.a2, n_steps=self._n_steps, stay_until_tc=self.stay_until_tc,
            max_episode_steps=self._max_episode_steps, held=False,
        )  # fmt: skip

        # -- tube pool and the rows (one per sub-env) --------------------------------------------
        self.tube_pool = TubePool(self._times, idle_cap=tube_cache)
        self._Z = np.zeros((N, model.NZ))
        self._I = np.zeros((N, model.NI), dtype=np.int64)
        self._I[:, model.I_SLOT] = -1
        self._DW = np.zeros((N, model.ND))
        self._DIST = np.zeros((N, 3 * NW))
        self._DIST[:, model.W_OM : model.W_PH] = 1.0  # (no episode yet: w = 0)
        self._ended = np.zeros(N, dtype=bool)  # terminated or truncated at the last step
        self._obs = np.zeros((N, model.N_OBS), dtype=np.float32)
        self._rngs: list[np.random.Generator | None] = [None] * N
        self._ready = False

        # -- statistics -------------------------------------------------------------------------
        self.reset_count = 0
        self.tube_resynthesized = 0
        self.timing: dict[str, float] = {"reset_s": 0.0, "step_s": 0.0}

    @staticmethod
    def _check_options(
        num_envs: Any, autoreset_mode: Any, max_episode_steps: Any, kwargs: dict[str, Any]
    ) -> AutoresetMode:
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
        return mode

    # =========================================================================================
    # properties
    # =========================================================================================
    @property
    def max_steps(self) -> int:
        """Steps per episode: t_c / control_period."""
        return self._n_steps

    @property
    def x0_resampled(self) -> int:
        return int(self.starts.x0_resampled)

    @property
    def layouts_rejected(self) -> int:
        return int(self.starts.layouts_rejected)

    @property
    def states(self) -> FloatArray:
        """(N, 3) copy of the states (x1, x2, theta)."""
        return self._Z[:, : model.Z_TH + 1].copy()

    @property
    def times(self) -> FloatArray:
        """(N,) copy of the sub-envs' times."""
        return self._Z[:, model.Z_T].copy()

    @property
    def step_index(self) -> IntArray:
        """(N,) copy of the sub-envs' step counters k (t = t_k)."""
        return self._I[:, model.I_K].copy()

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
        return [self.tube_pool.tube_of(int(s)) for s in self._I[:, model.I_SLOT]]

    def barrier_values(self) -> FloatArray:
        """(N,) b(t, x) of every sub-env at its current time and position."""
        return self._Z[:, model.Z_B].copy()

    def disturbance(self, t: ArrayLike) -> FloatArray:
        """(N, 3): w(t_i) of sub-env i at the times t (N,) (for analysis)."""
        tt = np.broadcast_to(np.asarray(t, dtype=np.float64), (self.num_envs,))
        D = self._DIST
        amp, om = D[:, model.W_AMP : model.W_OM], D[:, model.W_OM : model.W_PH]
        ph = D[:, model.W_PH :]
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
        check_keys("reset option", opts, (*RESET_OPTIONS, "reset_mask"))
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
            np.zeros(N, dtype=bool), np.zeros(N), np.zeros(N, dtype=bool), None,
            self._Z[:, model.Z_B],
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
        """Reset sub-envs ``rows``: per row the single env's draws and tube choice (the
        model's :class:`~sttcbf_gym.envs.omni_robot_model.StartChooser`), then one compiled
        set-up of all of them."""
        starts = self.starts
        pool = self.tube_pool
        R = rows.size
        x0s = np.empty((R, 2))
        th0s = np.empty(R)
        G = np.empty((R, NW))
        U = np.empty((R, 2 * NW))
        made = np.zeros(R, dtype=bool)
        slot_list = self._I[rows, model.I_SLOT].tolist()
        slot_of, refs, pool_tubes = pool._slot_of, pool.refs, pool.tubes
        rngs = self._rngs
        for r, i in enumerate(rows.tolist()):
            if seeds[r] is not None:
                rngs[i], _ = seeding.np_random(seeds[r])
            elif rngs[i] is None:
                rngs[i], _ = seeding.np_random()
            rng = rngs[i]
            x0_opt = None if x0_all is None else starts.check_x0(x0_all[i])
            th_opt = None
            if th_all is not None:
                th_opt = check_real("options['theta0']", float(th_all[i]))
            spec, use_tube, use_table, x0a, x0b, th0, made_r = starts.choose(rng, x0_opt, th_opt)
            starts.draw_disturbance(rng, G, U, r)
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
        c, om, ph = starts.disturbance_of(G, U)
        self.reset_count += R
        self.tube_resynthesized += int(made.sum())
        setup_rows(
            rows, x0s, th0s, np.array(slot_list, dtype=np.int64), c, om, ph, self._fp, self._ip,
            self._ser, self._Z, self._I, self._DW, self._DIST, pool.boxes, pool.moving,
            pool.env_rows, self._obs,
        )  # fmt: skip
        return made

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
        obs = np.empty((N, model.N_OBS), dtype=np.float32)
        R = np.empty((N, 2))
        F = np.empty((N, model.NF), dtype=np.bool_)
        old = np.empty((N, 3))
        pool = self.tube_pool
        if self._held:
            knots = self._step_held(act, obs, R, F, old)
        else:
            knots = None
            step_rows(
                np.ascontiguousarray(act), self._times, self._fp, self._ip, self._ser, self._Z,
                self._I, self._DW, pool.boxes, pool.moving, pool.env_rows, obs, R, F, old,
            )  # fmt: skip
        near = F[:, model.F_NEAR]
        if any_pending:
            near &= ~pending
        if near.any():
            self._check_between(np.flatnonzero(near), act, old, R, F, knots)
        self._obs = obs
        reward = R[:, model.R_REWARD].copy()
        b = R[:, model.R_B].copy()
        terminated = F[:, model.F_TERM].copy()
        truncated = F[:, model.F_TRUNC].copy()
        violated = F[:, model.F_VIOL].copy()
        kinds = (F[:, model.F_OUT].copy(), F[:, model.F_UNSAFE].copy())
        info = self._info(F[:, model.F_SUCC].copy(), violated.astype(np.float64), violated,
                          kinds, b)  # fmt: skip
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

    def _step_held(
        self, act: FloatArray, obs: NDArray[np.float32], R: FloatArray, F: BoolArray,
        old: FloatArray,
    ) -> list[list[tuple[Any, ...]]]:  # fmt: skip
        """Every row's step under the held disturbance ("worst" or the user's callable), as
        the single env steps it: :func:`~sttcbf_gym.envs.omni_robot_model.held_plan` on the
        row's own barrier, then :func:`~sttcbf_gym.envs.omni_robot_model.judge_row`. Returns
        each row's knots (for the check between the instants)."""
        Z, IS, fp, ip, pool = self._Z, self._I, self._fp, self._ip, self.tube_pool
        all_knots = []
        for i in range(self.num_envs):
            k1 = min(int(IS[i, model.I_K]) + 1, int(ip[model.Q_NSTEPS]))
            t0, t1 = float(Z[i, model.Z_T]), float(self._times[k1])
            v1, v2, om = (act[i] * self._scale).tolist()
            x1a, x2a, tha = Z[i, :3].tolist()
            old[i] = (x1a, x2a, tha)
            w_of = self._held_w(i, v1, v2)
            knots = model.held_plan(x1a, x2a, tha, t0, t1, v1, v2, om, w_of)
            x1, x2, th = knots[-1][1:4]
            Z[i, model.Z_X1], Z[i, model.Z_X2], Z[i, model.Z_TH] = x1, x2, th
            Z[i, model.Z_CTH], Z[i, model.Z_STH] = math.cos(th), math.sin(th)
            Z[i, model.Z_T] = t1
            IS[i, model.I_K] = k1
            model.judge_row(
                i, k1, t0, t1, v1, v2, om, x1a, x2a, fp, ip, Z, IS, pool.boxes, pool.moving,
                pool.env_rows, obs, R, F,
            )  # fmt: skip
            all_knots.append(knots)
        return all_knots

    def _held_w(
        self, i: int, v1: float, v2: float
    ) -> Callable[[float, float, float, float], tuple[float, float, float]]:
        """Row i's held disturbance w(t, x1, x2, theta) for the period's input (v1, v2)."""
        tube = self.tube_pool.tube_of(int(self._I[i, model.I_SLOT]))
        slot = int(self._I[i, model.I_SLOT])
        cached = self._barriers.get(slot)
        if cached is None or cached[0] is not tube:
            cached = self._barriers[slot] = (tube, STTBarrier(tube, self.a1, self.a2))
        barrier, mode, t_c, w_bar = cached[1], self.disturbance_mode, tube.spec.t_c, self.w_bar

        def w_of(t: float, x1: float, x2: float, th: float) -> tuple[float, float, float]:
            return model.held_disturbance(mode, barrier, t_c, w_bar, t, x1, x2, th, v1, v2)

        return w_of

    def _check_between(
        self, rows: IntArray, act: FloatArray, old: FloatArray, R: FloatArray, F: BoolArray,
        knots: list[list[tuple[Any, ...]]] | None,
    ) -> None:  # fmt: skip
        """The exact check of the motion between the instants for the flagged ``rows`` (the
        model's :func:`~sttcbf_gym.envs.omni_robot_model.motion_violation`, as the single env
        runs it, on the row's spec and disturbance, held ``knots`` included): a violation
        turns the step into a violating step (cost, -10, termination, no success)."""
        Z, times = self._Z, self._times
        for i in rows.tolist():
            k1 = int(self._I[i, model.I_K])
            v1, v2, w = (act[i] * self._scale).tolist()
            kn = None if knots is None else knots[i]
            last = (*old[i].tolist(), float(times[k1 - 1]), float(times[k1]), v1, v2, w, kn)
            spec = self.tube_pool.tube_of(int(self._I[i, model.I_SLOT])).spec
            kind = model.motion_violation(
                spec, last, float(Z[i, model.Z_X1]), float(Z[i, model.Z_X2]), self._DIST[i],
                self._fp, self._ip, self._ser, kn is not None,
            )  # fmt: skip
            if kind is not None:
                model.apply_motion_violation(i, kind, k1, self._max_episode_steps, Z, R, F)

    def _check_actions(self, act: FloatArray) -> None:
        lim = 1.0 + ACTION_TOL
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
            f"(tolerance {ACTION_TOL}); actions are not clipped"
        )

    def _patch_reset_info(self, info: dict[str, Any], rows: IntArray, made: BoolArray) -> None:
        """Replace the step info of the autoreset ``rows`` by their reset info."""
        info["is_success"][rows] = False
        info["stayed_in_target"][rows] = False
        info["cost"][rows] = 0.0
        info["t"][rows] = 0.0
        info["x"][rows] = self._Z[rows, : model.Z_TH + 1]
        sp = info["spec"]
        sp["reached"][rows] = False
        sp["reach_time"][rows] = np.nan
        sp["violated"][rows] = False
        sp["violation"][rows] = None
        sp["min_clearance"][rows] = self._Z[rows, model.Z_CLEAR]
        sp["b"][rows] = self._Z[rows, model.Z_B]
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
        reached = self._I[:, model.I_REACHED] != 0
        spec = {
            "reached": reached,
            "reach_time": self._Z[:, model.Z_REACH_T].copy(),
            "violated": violated.copy(),
            "violation": violation,
            "min_clearance": self._Z[:, model.Z_CLEAR].copy(),
            "b": b.copy(),
            "_reached": ones,
            "_reach_time": ones.copy(),
            "_violated": ones.copy(),
            "_violation": ones.copy(),
            "_min_clearance": ones.copy(),
            "_b": ones.copy(),
        }
        x = self._Z[:, : model.Z_TH + 1].copy()
        return {
            "is_success": success.copy(),
            "cost": cost,
            "stayed_in_target": reached & (self._I[:, model.I_LEFT] == 0),
            "_stayed_in_target": ones.copy(),
            "spec": spec,
            "t": self._Z[:, model.Z_T].copy(),
            "x": x,
            "_is_success": ones.copy(),
            "_cost": ones.copy(),
            "_spec": ones.copy(),
            "_t": ones.copy(),
            "_x": ones.copy(),
        }
    # =========================================================================================
    # shield protocols
    # =========================================================================================
    def shield_states(self) -> tuple[FloatArray, FloatArray]:
        """(X, P): the plant state rows (N, 3) = (x1, x2, theta) and parameter rows (N, 0)."""
        return self._Z[:, : model.Z_TH + 1].copy(), np.zeros((self.num_envs, 0))

    def shield_times(self) -> FloatArray:
        """(N,) the sub-envs' times."""
        return self._Z[:, model.Z_T].copy()

    def shield_tubes(self) -> tuple[list[Tube | None], IntArray]:
        """(tubes, slot): sub-env i uses ``tubes[slot[i]]`` (None marks a free slot)."""
        return list(self.tube_pool.tubes), self._I[:, model.I_SLOT].copy()

    def shield_state(self) -> dict[str, Any]:
        """Current state arrays (copies): x1, x2, th, cth, sth, k, t, slot (N,)."""
        Z, IS = self._Z, self._I
        col = np.ascontiguousarray
        return {
            "x1": col(Z[:, model.Z_X1]),
            "x2": col(Z[:, model.Z_X2]),
            "th": col(Z[:, model.Z_TH]),
            "cth": col(Z[:, model.Z_CTH]),
            "sth": col(Z[:, model.Z_STH]),
            "k": col(IS[:, model.I_K]),
            "t": col(Z[:, model.Z_T]),
            "slot": col(IS[:, model.I_SLOT]),
        }

    @property
    def shield_small_angle(self) -> tuple[float, bool, FloatArray, FloatArray]:
        """(bound, use_series, cos coefficients, sin(x)/x coefficients) of the Taylor series
        for cos and sin of the in-period angle
        |omega tau / 2| <= (omega_max + w_bar) dt / 2 of the nominal prediction (libm beyond
        ``bound``): the batched shield's compiled prediction uses the same series as the
        integrator."""
        small = self._small
        return small.bound, small.use_series, np.array(small.cos_c), np.array(small.sin_c)

    def close_extras(self, **kwargs: Any) -> None:
        self.single_env.close()
