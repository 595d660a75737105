"""Batched STT-CBF shield: :class:`~sttcbf_gym.shields.STTCBFShield` for N environments at once.

:class:`BatchedSTTCBFShield` is a Gymnasium ``VectorWrapper`` around a native vector env that
implements the vector members of :mod:`sttcbf_gym.protocol` (``plant``, ``shield_states()``,
``shield_times()``, ``shield_tubes()``; e.g.
:class:`~sttcbf_gym.envs.omni_robot_vector.OmniRobotPTRASVectorEnv`). It takes the same
options as ``STTCBFShield`` and runs the same shield core (:mod:`sttcbf_gym.shield_core`) on
the N rows that the single shield runs on one: the CBF row, the exact row-plus-box QP, the
sampled-data verification with refinement, tightening and backup blends, the input-rate
limit and (relative degree 2) the error-rate box. Equal decisions on equal states hold by
construction: it is the same compiled function.

The guarantee is the same: an executed input that verifies keeps b(t, y(t)) >= 0 for all t
of the period and every admissible disturbance (and b >= ``b_margin`` at its end); the
viability conditions (:mod:`sttcbf_gym.viability`) are checked on every tube the env offers;
on an unverified step the candidate with the largest finite bound (else the backup input) is
executed, the step is counted in ``stats["unverified"]``, flagged in the info, and
``on_unverified`` applies per sub-env. The wall time of each batch is
``BatchDecision.solve_time`` and accumulates in ``timing``; it is not in the step info, which
is a deterministic function of seeds and actions.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import shield_core as core
from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.protocol import VECTOR_MEMBERS, check_protocol
from sttcbf_gym.row_filter import FilterOptions, RowFilter, check_threads
from sttcbf_gym.shields.stt_cbf import validate_shield_options
from sttcbf_gym.shields.wrapper_order import check_action_path
from sttcbf_gym.tube import Tube
from sttcbf_gym.viability import (
    UnverifiedStepError,
    UnverifiedStepWarning,
    ViabilityError,
    cached_braking_check,
    cached_check,
    check_max_b,
    check_start_braking,
)

__all__ = ["BatchDecision", "BatchedSTTCBFShield"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

OPTIMAL, RELAXED, BACKUP = core.OPTIMAL, core.RELAXED, core.BACKUP
STATUS_NAMES = np.array(["optimal", "relaxed", "backup"], dtype=object)
_STATUS_OR_NONE = np.array(["optimal", "relaxed", "backup", None], dtype=object)


@dataclass(frozen=True)
class BatchDecision:
    """What the shield decided for the filtered sub-envs ``rows`` (arrays, one entry per row)."""

    rows: IntArray
    policy_action: FloatArray  # (M, 3)
    executed_action: FloatArray  # (M, 3)
    u_policy: FloatArray  # (M, m)
    u_executed: FloatArray  # (M, m)
    intervened: BoolArray
    correction_norm: FloatArray
    b: FloatArray
    slack: FloatArray
    status: NDArray[np.int8]  # OPTIMAL, RELAXED or BACKUP
    verified: BoolArray
    verified_margin: FloatArray
    tightening: FloatArray
    rounds: IntArray
    backend: str
    solve_time: float

    @property
    def status_names(self) -> NDArray[np.object_]:
        return STATUS_NAMES[self.status]

    def as_info(self, num_envs: int) -> dict[str, Any]:
        """Info dict of arrays over all ``num_envs`` sub-envs (masks True on ``rows``)."""
        rows = self.rows
        N = num_envs
        every = rows.size == N  # (rows are sorted and distinct: every sub-env, in order)

        def full(vals: NDArray[Any], fill: Any) -> NDArray[Any]:
            if every:  # the decision's arrays are its own (none is a view of the core's)
                return vals
            out = np.full((N, *vals.shape[1:]), fill, dtype=vals.dtype)
            out[rows] = vals
            return out

        # object arrays by one take each: code 3 (status) / 0 (backend) means "not filtered"
        status = _STATUS_OR_NONE[full(self.status, np.int8(3))]
        mask = np.zeros(N, dtype=bool)
        mask[rows] = True
        backend = np.array([None, self.backend], dtype=object)[mask.view(np.int8)]
        info: dict[str, Any] = {
            "policy_action": full(self.policy_action, 0.0),
            "executed_action": full(self.executed_action, 0.0),
            "u_policy": full(self.u_policy, 0.0),
            "u_executed": full(self.u_executed, 0.0),
            "intervened": full(self.intervened, False),
            "correction_norm": full(self.correction_norm, 0.0),
            "b": full(self.b, 0.0),
            "slack": full(self.slack, 0.0),
            "status": status,
            "verified": full(self.verified, False),
            "verified_margin": full(self.verified_margin, 0.0),
            "tightening": full(self.tightening, 0.0),
            "rounds": full(self.rounds, 0),
            "backend": backend,
        }
        for key in list(info):
            info[f"_{key}"] = mask.copy()
        return info


# =============================================================================================
# the wrapper
# =============================================================================================
class BatchedSTTCBFShield(VectorWrapper):
    """Filter the actions of all sub-envs through the STT-CBF QP (see the module docstring).

    Args: as :class:`~sttcbf_gym.shields.STTCBFShield` (``alpha``, ``k1``, ``k2``, ``K``,
    ``backend``, ``rho``, ``a1``, ``a2``, ``verify``, ``n_verify``, ``b_margin``,
    ``max_tightening``, ``correction_penalty``, ``max_error_rate``, ``ramp_box``,
    ``allow_wrappers``, ``on_unverified``, ``viability``; the viability check runs on every tube
    the env offers).
    ``backend`` must be ``"fast"`` (the core's exact solver) and ``K`` diagonal. ``threads``:
    threads that share the sub-envs of a filter call (the compiled core releases the GIL; each
    thread gets at least 64 sub-envs; decisions are the same for every value; default 1, as
    a sweep's workers or torch may already use the other cores).

    ``step(actions)`` filters the sub-envs that are not being autoreset (NEXT_STEP: their
    actions are ignored by the env) and adds ``info["shield"]`` (dict of arrays with the single
    shield's keys, masks ``_key`` True on the filtered sub-envs). ``filter(actions)`` alone
    returns a :class:`BatchDecision` without stepping. ``stats`` counts steps, interventions,
    relaxed and unverified steps over all sub-envs; ``timing`` the time spent in ``filter``.

    Raises:
        TypeError: the env does not implement the vector protocol, or a vector wrapper between
            the shield and the base env may change actions.
        ValueError: invalid parameters, or (in ``step``) actions of the wrong shape or not finite.
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        *,
        alpha: float = 2.0,
        k1: float = 2.0,
        k2: float = 2.0,
        K: NDArray[np.float64] | None = None,
        backend: str = "fast",
        rho: float = 1e6,
        a1: float | None = None,
        a2: float | None = None,
        verify: bool = True,
        n_verify: int = 4,
        b_margin: float = 0.02,
        max_tightening: int = 8,
        correction_penalty: float = 0.0,
        max_error_rate: float | None = None,
        ramp_box: bool = True,
        allow_wrappers: Sequence[type] = (),
        on_unverified: str = "terminate",
        viability: bool = True,
        threads: int = 1,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        try:
            self.plant = check_protocol(base, VECTOR_MEMBERS)
        except TypeError as exc:
            raise TypeError(f"{exc}; the batched shield needs a native vector env such as "
                            "OmniRobotPTRASVectorEnv") from None  # fmt: skip
        check_action_path(type(self).__name__, env, allow_wrappers)
        self._base = base
        self.relative_degree = self.plant.relative_degree
        self.dt = dt = float(base.control_period)
        validate_shield_options(
            alpha=alpha, k1=k1, k2=k2, rho=rho, dt=dt, relative_degree=self.relative_degree,
            n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            correction_penalty=correction_penalty, max_error_rate=max_error_rate,
            on_unverified=on_unverified, ramp_box=ramp_box,
        )  # fmt: skip
        if backend != "fast":
            raise ValueError(
                f"backend {backend!r}: the batched shield solves the QP with the core's exact "
                "solver ('fast'); other back-ends are per-env only (use STTCBFShield)"
            )
        self.options = FilterOptions.of_env(
            base, alpha=alpha, k1=k1, k2=k2, a1=a1, a2=a2, rho=rho, verify=verify,
            n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            max_error_rate=max_error_rate, ramp_box=ramp_box,
        )  # fmt: skip
        self.threads = check_threads(threads)
        self._set_parameters(K, backend)
        self.correction_penalty = float(correction_penalty)
        self.on_unverified = on_unverified
        self.viability = bool(viability)
        if self.viability:
            check_max_b(self.a1, self.a2, self.plant.n, self.b_margin)
        self.last_decision: BatchDecision | None = None
        self.stats = {
            "steps": 0, "interventions": 0, "relaxed": 0, "unverified": 0, "unverified_episodes": 0
        }  # fmt: skip
        self._flagged = np.zeros(self.num_envs, dtype=bool)  # episode already counted/warned
        self.timing: dict[str, float] = {"filter_s": 0.0, "env_steps": 0}

    def _set_parameters(self, K: NDArray[np.float64] | None, backend: str) -> None:
        """The attributes, the QP weight (diagonal) and the core's row filter for N rows."""
        base, o, m = self._base, self.options, self.plant.m
        Km = np.eye(m) if K is None else np.asarray(K, dtype=np.float64)
        if Km.ndim == 1:
            Km = np.diag(Km)
        if Km.shape != (m, m):
            raise ValueError(f"K must be ({m}, {m}), got {Km.shape}")
        kd = np.diag(Km).copy()
        if np.any(Km - np.diag(kd)) or not np.all(kd > 0) or not np.all(np.isfinite(kd)):
            raise ValueError("the fast back-end needs a diagonal K with positive entries")
        self.K, self.k_diag, self.backend = Km, kd, backend
        self.a1, self.a2, self.alpha, self.k2 = o.a1, o.a2, o.alpha, o.k2
        self.k1_default = self.k1 = o.k1
        self.rho, self.verify, self.n_verify = o.rho, o.verify, o.n_verify
        self.b_margin = o.b_margin
        self.max_tightening, self.max_error_rate = o.max_tightening, o.max_error_rate
        self.lo = np.asarray(base.input_lower, dtype=np.float64).copy()
        self.hi = np.asarray(base.input_upper, dtype=np.float64).copy()
        self.wbar = float(base.disturbance_bound)
        self.velocity_authority = self.plant.velocity_authority
        self._scale = np.asarray(base.action_to_input(np.ones((1, m))), dtype=np.float64)[0]
        limit = getattr(base, "input_rate_limit", None)
        self._rf = RowFilter(self.plant, o, dt=self.dt, w_bar=self.wbar, lo=self.lo, hi=self.hi,
                             k_diag=kd, rate_limit=limit, n_rows=self.num_envs,
                             threads=self.threads)  # fmt: skip
        #: the ramp box's radius (docs/theory.md §7.11), None where it is off
        self.ramp_radius: float | None = self._rf.ramp_radius
        start = getattr(base, "initial_input", None)
        self._u_start = None if start is None else np.asarray(start(), dtype=np.float64)
        if limit is not None:
            self._rf.rowf[:, core.R_HASPREV] = 1.0
            self._rf.UP[:] = 0.0 if self._u_start is None else self._u_start

    def _sync_tubes(self) -> None:
        """The env's tubes into the core (repacked when they change); viability per tube."""
        tubes, slot = self._base.shield_tubes()
        first = next(t for t in tubes if t is not None)
        packed = [first if t is None else t for t in tubes]  # (free slots: any valid tube)
        check = None
        if self.viability and self.verify:
            if self.relative_degree == 1 and self.velocity_authority is not None:
                check = self._check_tube
            elif self._rf.braking_rho is not None:
                check = self._check_braking_tube
        self._rf.set_tubes(packed, check)
        self._rf.slot = np.ascontiguousarray(slot, dtype=np.int64)

    def _check_tube(self, tube: Tube) -> None:
        report = cached_check(
            tube, self.a1, self.a2, v_auth=self.velocity_authority, w_bar=self.wbar,
            dt=self.dt, b_margin=self.b_margin, n_verify=self.n_verify, accel_bound=True,
        )  # fmt: skip
        report.raise_if_failed("batched shield")

    def _check_braking_tube(self, tube: Tube) -> None:
        """Theorem V2's conditions on a tube the env offers (as the single shield's reset)."""
        box = self._rf.box
        assert self._rf.braking_rho is not None  # (checked by _sync_tubes)
        report = cached_braking_check(tube, rho=self._rf.braking_rho,
                                      lo=box[core.BOX_LO], hi=box[core.BOX_HI], w_bar=self.wbar,
                                      dt=self.dt)  # fmt: skip
        report.raise_if_failed("batched shield (relative degree 2)")

    def _check_braking_starts(self, rows: IntArray, ys: FloatArray, vs: FloatArray,
                              tubes: Sequence[Tube | None]) -> None:  # fmt: skip
        """Theorem V2's start condition, (x0, v0) in K(0), for the sub-envs ``rows`` that
        start an episode (outputs ``ys``, velocities ``vs``; ``tubes`` by slot)."""
        rho = self._rf.braking_rho
        if rho is None or not (self.viability and self.verify):
            return
        box = self._rf.box
        for i, y, v in zip(rows.tolist(), ys, vs, strict=True):
            cond = check_start_braking(tubes[self._rf.slot[i]], y, v, rho=rho,
                                       lo=box[core.BOX_LO], hi=box[core.BOX_HI],
                                       w_bar=self.wbar)  # fmt: skip
            if not cond.holds:
                raise ViabilityError(f"relative degree 2 start of sub-env {i}: {cond.describe()}")

    def _start_gains(self, rows: IntArray) -> None:
        """Relative degree 2: k1 per sub-env at the start of its episode (t = 0), raised as
        the single shield does so that psi_1(0) = b_dot(0) + k1 b(0) >= 0."""
        rf = self._rf
        tubes, _ = self._base.shield_tubes()
        n = self.plant.n
        ys, vs = np.zeros((rows.size, n)), np.zeros((rows.size, n))
        for r, i in enumerate(rows.tolist()):
            rf.rowf[i, core.R_K1] = k1 = self.k1_default
            y, ydot = ys[r], vs[r]
            self.plant.output(rf.X[i], rf.P[i], y, ydot)
            d = STTBarrier(tubes[rf.slot[i]], self.a1, self.a2).derivatives(0.0, y, order=1)
            b0, bdot0 = float(d.b), float(d.b_t + d.b_x @ ydot)
            if b0 > 0 and bdot0 + k1 * b0 < 0:
                rf.rowf[i, core.R_K1] = -bdot0 / b0 * 1.05
        self._check_braking_starts(rows, ys, vs, tubes)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        return self.env.reset(seed=seed, options=options)

    def close(self, **kwargs: Any) -> None:
        self._rf.close()  # the threads of threads > 1 would otherwise idle until exit
        self.env.close(**kwargs)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        N = self.num_envs
        act = self._check_actions(actions)
        pending = self._base.autoreset_pending
        self._flagged[pending] = False  # these sub-envs start a new episode in this step
        rows = np.flatnonzero(~pending)
        dec = self.filter(act, rows)
        bad = rows[~dec.verified]
        if bad.size and self.on_unverified == "raise":
            raise UnverifiedStepError(
                f"no candidate input verified in sub-env(s) {bad.tolist()} (best bounds "
                f"{dec.verified_margin[~dec.verified].tolist()}): the backup input would be "
                "executed but b >= 0 over the period is not guaranteed"
            )
        exec_all = np.zeros((N, act.shape[1]))
        exec_all[rows] = dec.executed_action
        if self._u_start is not None and pending.any():  # a new episode holds the start input
            self._rf.UP[pending] = self._u_start
        obs, reward, terminated, truncated, info = self.env.step(exec_all)
        if self.correction_penalty:
            reward = np.asarray(reward, dtype=np.float64).copy()
            reward[rows] -= self.correction_penalty * dec.correction_norm**2
        info["shield"] = dec.as_info(N)
        mask = np.zeros(N, dtype=bool)
        mask[rows] = True
        info["_shield"] = mask
        if bad.size:
            terminated = self._flag_unverified(bad, np.asarray(terminated), info)
        return obs, reward, terminated, truncated, info

    def _flag_unverified(
        self, bad: IntArray, terminated: BoolArray, info: dict[str, Any]
    ) -> BoolArray:
        """``on_unverified`` ("terminate" or "warn") for the sub-envs ``bad`` (the single
        shield's ``_flag_unverified``, per sub-env)."""
        new = bad[~self._flagged[bad]]
        self.stats["unverified_episodes"] += int(new.size)
        self._flagged[bad] = True
        if self.on_unverified == "warn":
            if new.size:
                warnings.warn(
                    f"no candidate input verified in sub-env(s) {new.tolist()}: the backup "
                    "input was executed; b >= 0 over the period is not guaranteed",
                    UnverifiedStepWarning,
                    stacklevel=3,
                )
            return terminated
        terminated = terminated.copy()
        terminated[bad] = True
        self._base.end_episodes(bad)
        cost = np.asarray(info["cost"], dtype=np.float64).copy()
        cost[bad] = np.maximum(cost[bad], 1.0)
        info["cost"] = cost
        spec = dict(info["spec"])
        violated = np.asarray(spec["violated"]).copy()
        violation = np.asarray(spec["violation"], dtype=object).copy()
        env_violation = violation.copy()
        violated[bad] = True
        violation[bad] = "unverified"
        spec.update(violated=violated, violation=violation, env_violation=env_violation)
        spec["_env_violation"] = np.ones(terminated.size, dtype=bool)
        info["spec"] = spec
        return terminated

    def _check_actions(self, actions: Any) -> FloatArray:
        shape = (self.num_envs, *self._base.single_action_space.shape)
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"actions must be numeric with shape {shape}: {exc}") from None
        if a.shape != shape:
            raise ValueError(f"actions must have shape {shape}, got {a.shape}")
        return a

    # =========================================================================================
    # the filter
    # =========================================================================================
    def filter(self, actions: ArrayLike, rows: IntArray | None = None) -> BatchDecision:
        """Filter the policy actions (N, m) of sub-envs ``rows`` (default: all) at the current
        state (does not step the env)."""
        t_start = time.perf_counter()
        base, rf = self._base, self._rf
        act = np.ascontiguousarray(actions, dtype=np.float64)
        rows = rf.all_rows if rows is None else np.asarray(rows, dtype=np.int64)
        a_pol = act[rows]
        if not np.isfinite(a_pol.sum()):  # (one reduction; NaN/inf make the sum non-finite)
            bad = int(np.flatnonzero(~np.all(np.isfinite(a_pol), axis=1))[0])
            raise ValueError(
                f"action of sub-env {int(rows[bad])} must be finite, got {a_pol[bad].tolist()}"
            )
        X, P = base.shield_states()
        rf.X = np.ascontiguousarray(X, dtype=np.float64)
        if P.shape[1]:
            rf.P = np.ascontiguousarray(P, dtype=np.float64)
        times = base.shield_times()
        rf.rowf[:, core.R_T] = times
        self._sync_tubes()
        if self.relative_degree == 2:
            starts = rows[times[rows] == 0.0]
            if starts.size:
                self._start_gains(starts)
        u_pol = a_pol * self._scale
        rf.UR[rows] = u_pol
        rf.run(rows)
        u_exe = rf.U[rows, 0]
        a_exe = np.clip(u_exe / self._scale, -1.0, 1.0)
        corr = np.sqrt(((a_exe - a_pol) ** 2).sum(axis=1))
        outf, outi = rf.outf[rows], rf.outi[rows]
        status = outi[:, core.OI_STATUS].astype(np.int8)
        verified = outi[:, core.OI_VERIFIED] != 0
        if self._rf.rowf[0, core.R_HASPREV]:
            rf.UP[rows] = u_exe
        elapsed = time.perf_counter() - t_start
        dec = BatchDecision(
            rows=rows, policy_action=a_pol, executed_action=a_exe, u_policy=u_pol,
            u_executed=u_exe, intervened=corr > 1e-9, correction_norm=corr,
            b=outf[:, core.O_B], slack=outf[:, core.O_SLACK], status=status, verified=verified,
            verified_margin=outf[:, core.O_MARGIN], tightening=outf[:, core.O_NU],
            rounds=outf[:, core.O_ROUNDS].astype(np.int64), backend=self.backend,
            solve_time=elapsed,
        )  # fmt: skip
        self._count(dec, elapsed)
        return dec

    def _count(self, dec: BatchDecision, elapsed: float) -> None:
        M = dec.rows.size
        s = self.stats
        s["steps"] += M
        s["interventions"] += int(np.count_nonzero(dec.intervened))
        s["relaxed"] += int(np.count_nonzero(dec.status == RELAXED))
        s["unverified"] += M - int(np.count_nonzero(dec.verified))
        self.timing["filter_s"] += elapsed
        self.timing["env_steps"] += M
        self.last_decision = dec
