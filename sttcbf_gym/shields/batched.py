"""Batched STT-CBF shield: :class:`~sttcbf_gym.shields.STTCBFShield` for N environments at once.

:class:`BatchedSTTCBFShield` is a Gymnasium ``VectorWrapper`` around a native vector env that
implements the *batched shield protocol* (currently
:class:`~sttcbf_gym.envs.omni_robot_vector.OmniRobotPTRASVectorEnv`). It takes the same options
as ``STTCBFShield``, makes the same decisions and reports the same info, per sub-env, with array
operations only:

1. the CBF row (a, beta) and b for all sub-envs (relative degree 1, robust disturbance term);
2. the exact one-row-plus-box QP for all sub-envs in one vectorized call
   (:func:`solve_row_box_soa`: the breakpoint walk of :func:`sttcbf_gym.qp.solve_row_box`,
   evaluated for all candidate breakpoints at once, "hard first", slack QP when the hard row
   is infeasible over the box);
3. the sampled-data verification of the executed input over the whole control period, with
   the same bound as the single shield (module docstring of :mod:`sttcbf_gym.shields.stt_cbf`):
   the cheap "cannot fail" test first, then the per-sub-interval lower bound of b under every
   admissible disturbance at ``n_verify`` sub-intervals, refined x4, x16, x64 for the sub-envs
   where it fails; sub-envs that fail are re-solved
   with the tightened row (up to ``max_tightening`` rounds, all failing sub-envs in one
   vectorized re-solve per round) and then blended towards the backup input, exactly as the
   single shield does. Each round only touches the sub-envs that still need work.

Hence the guarantee is the same: an executed input that verifies keeps b(t, y(t)) >= 0 for
all t of the period and every admissible disturbance (and b >= ``b_margin`` at its end);
unverified steps (none occur in the tests) are counted in ``stats["unverified"]`` and flagged
in the info.

Speed comes from the tube tables of the vector env's :class:`TubePool`: everything about the
tube that the shield needs at a control instant t_k (centre, radius and their rates for the
row, the convex-hull span bounds, and the tube at the ``n_verify + 1`` sub-samples of the
period with the derived lower bounds of r) is tabulated once per tube and gathered per step.
The finer levels evaluate the tube directly, once per distinct tube among the sub-envs that
need them.

Equivalence: with the same states the decisions equal the single shield's up to rounding
(the tests compare executed actions and infos with ``STTCBFShield`` on N single envs to
1e-12). ``info["shield"]["solve_time"]`` is the batch's wall time divided by the number of
filtered sub-envs.
"""

from __future__ import annotations

import time
from bisect import bisect_right
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.barrier import validate_parameters
from sttcbf_gym.shields.stt_cbf import phi_prime_sup, phi_second_sup, validate_shield_options
from sttcbf_gym.tube import Tube

__all__ = ["BatchDecision", "BatchedSTTCBFShield", "solve_row_box_soa"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

OPTIMAL, RELAXED, BACKUP = 0, 1, 2
STATUS_NAMES = np.array(["optimal", "relaxed", "backup"], dtype=object)

_PROTOCOL = (
    "shield_state",
    "shield_predict_batch",
    "tube_pool",
    "control_period",
    "disturbance_bound",
    "input_lower",
    "input_upper",
    "autoreset_pending",
)


# =============================================================================================
# exact batched QP (structure of arrays)
# =============================================================================================
def solve_row_box_soa(
    u_ref: FloatArray,
    a: FloatArray,
    beta: FloatArray,
    lo: ArrayLike,
    hi: ArrayLike,
    k_diag: ArrayLike,
    rho: float,
) -> tuple[FloatArray, FloatArray, BoolArray, FloatArray]:
    """Exact row-plus-box QP for M problems, component-major: u_ref, a of shape (m, M).

    Solves ``min 1/2 sum_j k_j (u_j - u_ref_j)^2 + 1/2 rho s^2`` s.t. ``a^T u + s >= beta``,
    ``s >= 0``, ``lo <= u <= hi``, "hard first" (the slack QP only where the hard row is
    infeasible over the box), by the breakpoint method of the single fast path
    (:func:`sttcbf_gym.qp.solve_row_box`): u(lam) = clip(u_ref + lam a / k, lo, hi); g(lam) =
    a^T u(lam) + lam / rho is evaluated at every breakpoint (with the scalar path's summation
    order); the root lies between the largest breakpoint with g < beta and the smallest with
    g >= beta (g is nondecreasing, so these are the neighbours the sorted walk of the single
    solver stops at) and is found by one linear interpolation. Components with a_j = 0 for
    every problem are skipped. Agrees with the single solver to rounding (the tests check
    1e-12); it needs no sort and no (N, 2m, m) temporaries, so it is also faster than
    :func:`sttcbf_gym.qp.solve_row_box_batch` for small m.

    Returns:
        ``(u (m, M), slack (M,), relaxed (M,), lam (M,))``.
    """
    m, M = u_ref.shape
    lo_l = [float(v) for v in np.asarray(lo, dtype=np.float64).reshape(-1)]
    hi_l = [float(v) for v in np.asarray(hi, dtype=np.float64).reshape(-1)]
    k_l = [float(v) for v in np.asarray(k_diag, dtype=np.float64).reshape(-1)]
    cols = [j for j in range(m) if np.any(a[j] != 0.0)]
    u0 = np.minimum(np.maximum(u_ref, np.array(lo_l)[:, None]), np.array(hi_l)[:, None])
    g0 = np.zeros(M)
    gmax = np.zeros(M)
    for j in cols:
        aj = a[j]
        g0 += aj * u0[j]
        gmax += np.where(aj > 0.0, aj * hi_l[j], aj * lo_l[j])
    relaxed = ~(gmax >= beta)
    inv_rho = np.where(relaxed, 1.0 / rho, 0.0)
    lam = np.zeros(M)
    todo = ~(g0 >= beta)
    if not todo.any():
        return u0, np.zeros(M), relaxed, lam
    # only the problems with an active row: compress
    idx = np.flatnonzero(todo)
    ur = u_ref[:, idx]
    av = a[:, idx]
    bt = beta[idx]
    ir = inv_rho[idx]
    gp = g0[idx]
    d = {j: av[j] / k_l[j] for j in cols}
    bps: list[tuple[FloatArray, BoolArray]] = []
    for j in cols:
        nz = av[j] != 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            for bound in (lo_l[j], hi_l[j]):
                t = (bound - ur[j]) / d[j]
                bps.append((t, nz & (t > 0.0)))
    n = idx.size
    t_prev = np.zeros(n)
    g_prev = gp.copy()
    t_next = np.full(n, np.inf)
    g_next = np.full(n, np.inf)
    for t, valid in bps:
        tt = np.where(valid, t, 0.0)
        g = tt * ir
        for j in cols:
            x = np.minimum(np.maximum(ur[j] + tt * d[j], lo_l[j]), hi_l[j])
            g += av[j] * x
        above = valid & (g >= bt)
        below = valid & ~(g >= bt)
        # smallest breakpoint with g >= beta; largest one with g < beta
        better = above & (tt < t_next)
        t_next = np.where(better, tt, t_next)
        g_next = np.where(better, g, g_next)
        later = below & (tt > t_prev)
        t_prev = np.where(later, tt, t_prev)
        g_prev = np.where(later, g, g_prev)
    has_next = np.isfinite(t_next)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_in = t_prev + (bt - g_prev) * ((t_next - t_prev) / (g_next - g_prev))
        lam_tail = np.where(ir > 0.0, t_prev + (bt - g_prev) / np.where(ir > 0.0, ir, 1.0), t_prev)
    lam_c = np.where(has_next, lam_in, lam_tail)
    u = u0.copy()
    uc = u0[:, idx]
    for j in cols:
        uc[j] = np.minimum(np.maximum(ur[j] + lam_c * d[j], lo_l[j]), hi_l[j])
    # hard feasible with the root at the last breakpoint (rounding): the exact corner
    corner = ~has_next & (ir == 0.0)
    if corner.any():
        for j in cols:
            aj = av[j]
            cj = np.where(aj > 0.0, hi_l[j], np.where(aj < 0.0, lo_l[j], u0[j, idx]))
            uc[j] = np.where(corner, cj, uc[j])
    u[:, idx] = uc
    lam[idx] = lam_c
    slack = np.where(relaxed, lam * inv_rho, 0.0)
    return u, slack, relaxed, lam


# =============================================================================================
# decisions
# =============================================================================================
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
        M = rows.size
        N = num_envs

        def full(vals: NDArray[Any], fill: Any, dtype: Any = None) -> NDArray[Any]:
            out = np.full((N, *vals.shape[1:]), fill, dtype=dtype or vals.dtype)
            out[rows] = vals
            return out

        status = np.full(N, None, dtype=object)
        status[rows] = STATUS_NAMES[self.status]
        backend = np.full(N, None, dtype=object)
        backend[rows] = self.backend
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
            "solve_time": full(np.full(M, self.solve_time / max(M, 1)), 0.0),
        }
        mask = np.zeros(N, dtype=bool)
        mask[rows] = True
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
    ``max_tightening``, ``correction_penalty``). ``backend`` must be ``"fast"`` (the exact
    batched solver) and ``K`` diagonal; only relative degree 1 is batched (``k1``, ``k2`` are
    accepted and unused, as in the single shield for relative degree 1).

    ``step(actions)`` filters the sub-envs that are not being autoreset (NEXT_STEP: their
    actions are ignored by the env) and adds ``info["shield"]`` (dict of arrays with the single
    shield's keys, masks ``_key`` True on the filtered sub-envs). ``filter(actions)`` alone
    returns a :class:`BatchDecision` without stepping. ``stats`` counts steps, interventions,
    relaxed and unverified steps over all sub-envs; ``timing`` the time spent in ``filter``.

    Raises:
        TypeError: the env does not implement the batched shield protocol.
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
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        missing = [name for name in _PROTOCOL if not hasattr(base, name)]
        if missing:
            raise TypeError(
                f"{type(base).__name__} does not implement the batched shield protocol "
                f"(missing {missing}); use a native vector env such as OmniRobotPTRASVectorEnv"
            )
        if int(getattr(base, "relative_degree", 0)) != 1:
            raise ValueError("BatchedSTTCBFShield supports relative degree 1 only")
        if getattr(base, "input_rate_limit", None) is not None:
            raise ValueError(
                "the environment declares input_rate_limit (a per-step input box that depends "
                "on the previous input): not supported by the batched shield; use STTCBFShield"
            )
        self._base = base
        self.relative_degree = 1
        dt = float(base.control_period)
        validate_shield_options(
            alpha=alpha, k1=k1, k2=k2, rho=rho, dt=dt, relative_degree=1,
            n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            correction_penalty=correction_penalty, max_error_rate=max_error_rate,
        )
        self.max_error_rate = max_error_rate  # relative degree 2 only: unused here
        if backend != "fast":
            raise ValueError(
                f"backend {backend!r}: the batched shield solves the QP exactly with its own "
                "vectorized 'fast' solver; other back-ends are per-env only (use STTCBFShield)"
            )
        m = int(np.asarray(base.input_lower).size)
        Km = np.eye(m) if K is None else np.asarray(K, dtype=np.float64)
        if Km.ndim == 1:
            Km = np.diag(Km)
        if Km.shape != (m, m):
            raise ValueError(f"K must be ({m}, {m}), got {Km.shape}")
        kd = np.diag(Km).copy()
        if np.any(Km - np.diag(kd)) or not np.all(kd > 0) or not np.all(np.isfinite(kd)):
            raise ValueError("the fast back-end needs a diagonal K with positive entries")
        env_barrier = getattr(base, "barrier", None)
        self.a1 = float(
            a1 if a1 is not None else getattr(env_barrier, "a1", getattr(base, "a1", 2.0))
        )
        self.a2 = float(
            a2 if a2 is not None else getattr(env_barrier, "a2", getattr(base, "a2", 2.0))
        )
        validate_parameters(self.a1, self.a2, 2)
        self.alpha, self.k1_default, self.k2 = float(alpha), float(k1), float(k2)
        self.k1 = self.k1_default
        self.K = Km
        self.k_diag = kd
        self.rho = float(rho)
        self.verify = bool(verify)
        self.n_verify = n_verify
        self.b_margin = float(b_margin)
        self.max_tightening = max_tightening
        self.correction_penalty = float(correction_penalty)
        self.dt = dt
        self.lo = np.asarray(base.input_lower, dtype=np.float64).copy()
        self.hi = np.asarray(base.input_upper, dtype=np.float64).copy()
        self.backend = backend
        self.wbar = float(base.disturbance_bound)
        self._scale = self.hi.copy()  # action -> input: u = a * scale (base.action_to_input)
        if hasattr(base, "action_to_input"):
            self._scale = np.asarray(base.action_to_input(np.ones(m)), dtype=np.float64)
        self._L = phi_prime_sup(self.a2)
        self._H = phi_second_sup(self.a2) + self.a1 * self._L**2
        self._taus_levels = [np.linspace(0.0, dt, n_verify * 4**k + 1) for k in range(4)]
        self._mid = 0.5 * (self.lo + self.hi)
        self._half = 0.5 * (self.hi - self.lo)
        self.last_decision: BatchDecision | None = None
        self.stats = {"steps": 0, "interventions": 0, "relaxed": 0, "unverified": 0}
        self.timing: dict[str, float] = {"filter_s": 0.0, "env_steps": 0}
        # per-tube tables in the env's pool (shared by shields with the same table options)
        self._ext = f"stt_cbf:{n_verify}:{self._L!r}:{self.wbar!r}:{dt!r}"
        base.tube_pool.add_extension(self._ext, self._build_tables)
        # stacked Taylor tables of the pool's tubes (finer verification levels)
        self._tay = np.zeros((0, 1, 4, 4))
        self._tay_starts = np.full((0, 1), np.inf)
        self._tay_K = np.ones(0, dtype=np.int64)
        self._tay_gen = np.full(0, -1, dtype=np.int64)
        self._tay_T = np.zeros((16, 0))

    # =========================================================================================
    # per-tube tables
    # =========================================================================================
    def _span_data(self, tube: Tube) -> tuple[FloatArray, FloatArray, FloatArray, list[float]]:
        """As :meth:`STTCBFShield._sync_tube`: per span sup|rate|, sup|accel|, min r."""
        n, K = tube.n, tube.n_spans
        bounds = tube.span_bounds()
        rate, accel = bounds["rate"], bounds["accel"]
        span_R = np.maximum(rate[:, :n], rate[:, n:])
        span_Q = np.maximum(accel[:, :n], accel[:, n:])
        half = 0.5 * (tube.coef[:, n:] - tube.coef[:, :n])
        span_rlo = np.stack([half[s : s + 4].min(axis=0) for s in range(K)])
        return span_R, span_Q, span_rlo, tube.knots[3 : 3 + K].tolist()

    def _r_bounds(
        self,
        r1: FloatArray,
        r2: FloatArray,
        R: FloatArray,
        rlo: FloatArray,
        dtau: float,
        taus: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
        """r_min, denom per axis (J, M), dist (J, M) and the denom <= 0 flag (M,) of ``_verify``.

        r1, r2: (J + 1, M) tube half-widths at the sub-samples; R, rlo: (2, M).
        """
        hd = 0.5 * dtau
        rmin1 = np.maximum(np.minimum(r1[:-1], r1[1:]) - hd * R[0], rlo[0])
        rmin2 = np.maximum(np.minimum(r2[:-1], r2[1:]) - hd * R[1], rlo[1])
        den1 = rmin1 - hd * R[0]
        den2 = rmin2 - hd * R[1]
        bad = ((den1 <= 0.0) | (den2 <= 0.0)).any(axis=0)
        shift = (self.wbar * taus[1:])[:, None]
        dist = self._L * np.maximum(shift / rmin1, shift / rmin2)
        return rmin1, rmin2, den1, den2, dist, bad

    def _build_tables(self, tube: Tube, table: Any) -> dict[str, FloatArray]:
        """Tables at every control instant t_k of the pool (columns) for one tube."""
        if tube.n != 2:
            raise ValueError(f"the batched shield needs a 2-D tube, got n = {tube.n}")
        times = self._base.tube_pool.times
        dt = self.dt
        K1 = times.size
        span_R, span_Q, span_rlo, starts = self._span_data(tube)
        gam = np.empty((K1, 4))
        gdot = np.empty((K1, 4))
        for i, t in enumerate(times.tolist()):
            g, gd, _ = tube.evaluate_scalar(t)
            gam[i] = g
            gdot[i] = gd
        gl, gu = gam[:, :2], gam[:, 2:]
        gdl, gdu = gdot[:, :2], gdot[:, 2:]
        r = 0.5 * (gu - gl)
        c = 0.5 * (gu + gl)
        cd = 0.5 * (gdu + gdl)
        rd = 0.5 * (gdu - gdl)
        row = np.concatenate([r.T, c.T, cd.T, rd.T, (1.0 / r).T])  # (10, K1)
        # spans of [t, t + dt] (STTCBFShield._spans) and their bounds
        Rv = np.empty((K1, 2))
        Qv = np.empty((K1, 2))
        rlov = np.empty((K1, 2))
        for i, t in enumerate(times.tolist()):
            s0 = max(0, bisect_right(starts, t) - 1)
            s1 = max(s0, bisect_right(starts, t + dt) - 1)
            sl = slice(s0, s1 + 1)
            Rv[i] = span_R[sl].max(axis=0)
            Qv[i] = span_Q[sl].max(axis=0)
            rlov[i] = span_rlo[sl].min(axis=0)
        # _may_violate: R = min(max|gamma_dot(t)| + sup|gamma_ddot| dt, sup|gamma_dot|)
        ag = np.abs(gdot)
        Rmv = np.minimum(np.maximum(ag[:, :2], ag[:, 2:]) + Qv * dt, Rv)
        mv = np.concatenate([Rmv.T, rlov.T])  # (4, K1)
        bk = np.concatenate(list(tube.center_radius(times, order=2)[:4]), axis=1).T  # (8, K1)
        sp = np.concatenate([Rv.T, Qv.T, rlov.T])  # (6, K1)
        # level-0 sub-samples of the period and the derived bounds of _verify
        taus = self._taus_levels[0]
        tt = (times[:, None] + taus[None, :]).ravel()
        g0 = tube.values(tt).reshape(K1, taus.size, 4)
        lo, hi = g0[:, :, :2], g0[:, :, 2:]
        rr = (0.5 * (hi - lo)).transpose(2, 1, 0)  # (2, J + 1, K1)
        cc = (0.5 * (hi + lo)).transpose(2, 1, 0)
        dtau = dt / (taus.size - 1)
        rmin1, rmin2, den1, den2, dist, bad = self._r_bounds(rr[0], rr[1], Rv.T, rlov.T, dtau, taus)
        v0 = np.concatenate(
            [cc[0], cc[1], rr[0], rr[1], rmin1, rmin2, den1, den2, dist, bad[None, :]]
        )
        return {"row": row, "mv": mv, "bk": bk, "sp": sp, "v0": v0}

    def _gather(self, key: str, idx: IntArray) -> FloatArray:
        return np.take(self._base.tube_pool.ext[f"{self._ext}.{key}"], idx, axis=1)

    # =========================================================================================
    # gymnasium API
    # =========================================================================================
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        N = self.num_envs
        act = self._check_actions(actions)
        pending = self._base.autoreset_pending
        rows = np.flatnonzero(~pending)
        dec = self.filter(act, rows)
        exec_all = np.zeros((N, act.shape[1]))
        exec_all[rows] = dec.executed_action
        obs, reward, terminated, truncated, info = self.env.step(exec_all)
        if self.correction_penalty:
            reward = np.asarray(reward, dtype=np.float64).copy()
            reward[rows] -= self.correction_penalty * dec.correction_norm**2
        info["shield"] = dec.as_info(N)
        mask = np.zeros(N, dtype=bool)
        mask[rows] = True
        info["_shield"] = mask
        return obs, reward, terminated, truncated, info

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
        """Filter the policy actions (N, 3) of sub-envs ``rows`` (default: all) at the current
        state (does not step the env)."""
        t_start = time.perf_counter()
        base = self._base
        N = self.num_envs
        act = np.asarray(actions, dtype=np.float64)
        rows = np.arange(N) if rows is None else np.asarray(rows, dtype=np.int64)
        a_pol = act[rows]
        if not np.all(np.isfinite(a_pol)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(a_pol), axis=1))[0])
            raise ValueError(
                f"action of sub-env {int(rows[bad])} must be finite, got {a_pol[bad].tolist()}"
            )
        M = rows.size
        st = base.shield_state()
        pool = base.tube_pool
        k = st["k"][rows]
        idx = pool.index(st["slot"][rows], k)
        u_ref = (a_pol * self._scale).T  # (m, M)
        a_row, beta0, b = self._row(rows, idx, st)
        scale = np.maximum(
            np.maximum(np.maximum(np.abs(a_row[0]), np.abs(a_row[1])), np.abs(a_row[2])), 1e-12
        )
        a_s = a_row / scale
        u, slack, relaxed, _ = solve_row_box_soa(
            u_ref, a_s, beta0 / scale, self.lo, self.hi, self.k_diag, self.rho
        )
        status = np.where(relaxed, RELAXED, OPTIMAL).astype(np.int8)
        nu = np.zeros(M)
        rounds = np.zeros(M, dtype=np.int64)
        verified = np.ones(M, dtype=bool)
        margin = np.full(M, np.inf)
        if self.verify and M:
            self._cache = [{"pos": np.full(N, -1, dtype=np.int64)} for _ in self._taus_levels]
            need = self._may_violate(idx, b, u)
            if need.any():
                w = np.flatnonzero(need)
                out = self._verified_input(
                    rows[w],
                    idx[w],
                    k[w],
                    u_ref[:, w],
                    a_s[:, w],
                    beta0[w],
                    scale[w],
                    u[:, w],
                    status[w],
                    slack[w],
                    st,
                )
                u[:, w], status[w], slack[w], nu[w], rounds[w], verified[w], margin[w] = out
        lo, hi = self.lo[:, None], self.hi[:, None]
        u = np.minimum(np.maximum(u, lo), hi)  # rounding only: u is in the box
        a_exec = np.minimum(np.maximum(u / self._scale[:, None], -1.0), 1.0)
        diff = a_exec - a_pol.T
        corr = np.sqrt(diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2])
        elapsed = time.perf_counter() - t_start
        dec = BatchDecision(
            rows=rows,
            policy_action=a_pol,
            executed_action=a_exec.T.copy(),
            u_policy=u_ref.T.copy(),
            u_executed=u.T.copy(),
            intervened=corr > 1e-9,
            correction_norm=corr,
            b=b,
            slack=slack * scale,
            status=status,
            verified=verified,
            verified_margin=margin,
            tightening=nu,
            rounds=rounds,
            backend=self.backend,
            solve_time=elapsed,
        )
        s = self.stats
        s["steps"] += M
        s["interventions"] += int(dec.intervened.sum())
        s["relaxed"] += int((status == RELAXED).sum())
        s["unverified"] += int((~verified).sum())
        self.timing["filter_s"] += elapsed
        self.timing["env_steps"] += M
        self.last_decision = dec
        return dec

    def _row(
        self, rows: IntArray, idx: IntArray, st: dict[str, Any]
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(a (m, M), beta (M,), b (M,)): ``STTCBFShield._row_rd1`` for every sub-env."""
        tab = self._gather("row", idx)
        _, _, c1, c2, cd1, cd2, rd1, rd2, ir1, ir2 = tab
        a1, a2 = self.a1, self.a2
        e1 = (st["x1"][rows] - c1) * ir1
        e2 = (st["x2"][rows] - c2) * ir2
        th1 = np.tanh(a2 * e1)
        th2 = np.tanh(a2 * e2)
        z1 = a1 * e1 * th1
        z2 = a1 * e2 * th2
        dphi1 = th1 + a2 * e1 * (1.0 - th1 * th1)
        dphi2 = th2 + a2 * e2 * (1.0 - th2 * th2)
        et1 = -(cd1 + e1 * rd1) * ir1
        et2 = -(cd2 + e2 * rd2) * ir2
        zm = np.maximum(z1, z2)
        ex1 = np.exp(z1 - zm)
        ex2 = np.exp(z2 - zm)
        s = ex1 + ex2
        b = 1.0 - (zm + np.log(s)) / a1
        w1 = ex1 / s
        w2 = ex2 / s
        bx1 = -w1 * dphi1 * ir1
        bx2 = -w2 * dphi2 * ir2
        b_t = -w1 * dphi1 * et1 + -w2 * dphi2 * et2
        beta = -self.alpha * b - b_t + self.wbar * (np.abs(bx1) + np.abs(bx2))
        cth, sth = st["cth"][rows], st["sth"][rows]
        a = np.empty((self.lo.size, rows.size))
        a[0] = bx1 * cth + bx2 * sth
        a[1] = bx1 * -sth + bx2 * cth
        a[2:] = 0.0
        return a, beta, b

    def _may_violate(self, idx: IntArray, b: FloatArray, u: FloatArray) -> BoolArray:
        """``STTCBFShield._may_violate`` for every sub-env: False when the check cannot fail."""
        R1, R2, rlo1, rlo2 = self._gather("mv", idx)
        V = np.sqrt(u[0] * u[0] + u[1] * u[1]) + self.wbar
        dt = self.dt
        drop = self._L * np.maximum((V + 2.0 * R1) * dt / rlo1, (V + 2.0 * R2) * dt / rlo2)
        return b - drop < self.b_margin

    # -- verification -------------------------------------------------------------------------
    def _verify(
        self,
        rows: IntArray,
        idx: IntArray,
        k: IntArray,
        u: FloatArray,
        level: int,
        st: dict[str, Any],
    ) -> FloatArray:
        """``STTCBFShield._verify`` for sub-envs ``rows`` under inputs u (m, M): margins (M,)."""
        taus = self._taus_levels[level]
        J = taus.size - 1
        dtau = self.dt / J
        base = self._base
        p, V, A = base.shield_predict_batch(rows, u, taus)  # (2, J + 1, M), (M,), (M,)
        sp = self._gather("sp", idx)
        R, Q = sp[0:2], sp[2:4]
        if level == 0:
            v0 = self._gather("v0", idx)
        else:
            v0 = self._level_table(level, rows, R, sp[4:6], st)
        P = J + 1
        M = rows.size
        c = v0[0 : 2 * P].reshape(2, P, M)
        r = v0[2 * P : 4 * P].reshape(2, P, M)
        o = 4 * P
        rmin = v0[o : o + 2 * J].reshape(2, J, M)
        den = v0[o + 2 * J : o + 4 * J].reshape(2, J, M)
        dist = v0[o + 4 * J : o + 5 * J]
        bad = v0[o + 5 * J] != 0.0
        return self._margin(p, V, A, c, r, rmin, den, dist, bad, R, Q, dtau)

    def _margin(
        self,
        p: FloatArray,
        V: FloatArray,
        A: FloatArray,
        c: FloatArray,
        r: FloatArray,
        rmin: FloatArray,
        den: FloatArray,
        dist: FloatArray,
        bad: BoolArray,
        R: FloatArray,
        Q: FloatArray,
        dtau: float,
    ) -> FloatArray:
        """The bound of ``STTCBFShield._verify``: axes (output axis, sub-sample, sub-env).

        p, c, r: (2, J + 1, M) nominal positions, tube centre and half-width; rmin, den:
        (2, J, M) lower bounds of r and the e-speed denominators; dist (J, M) the disturbance
        shift of b; R, Q (2, M) the span bounds; V, A (M,) the speed and acceleration bounds.
        B_j from the nominal positions; E (e-speed) and Ed (e-acceleration) bounds per
        sub-interval; margin = min_j (min(B_j, B_j+1) - M dtau^2 / 8 - disturbance shift),
        also against the end value minus b_margin; -inf where the tube is too thin
        (denom <= 0). Algebraically the single shield's expressions (a few are regrouped, so
        rounding may differ in the last bits).
        """
        e = p - c
        e /= r
        a1, a2 = self.a1, self.a2
        z = np.tanh(a2 * e)
        z *= a1 * e
        zm = np.maximum(z[0], z[1])
        d = np.subtract(z[0], z[1])
        np.abs(d, out=d)
        np.negative(d, out=d)
        np.exp(d, out=d)
        d += 1.0
        np.log(d, out=d)
        d += zm
        d /= a1
        Bv = np.subtract(1.0, d, out=d)  # (J + 1, M)
        np.abs(e, out=e)
        g = np.maximum(e[:, :-1], e[:, 1:])
        g += 1.0  # 1 + e_hat, (2, J, M)
        Rb = R[:, None, :]
        Qb = Q[:, None, :]
        E = Rb * g
        E += V
        E /= den
        Emax = np.maximum(E[0], E[1])
        # Ed = (A + Q (1 + e_hat + dtau E / 2) + 2 E R) / r_min
        #    = (A + Q g + E (Q dtau / 2 + 2 R)) / r_min   with g = 1 + e_hat
        Ed = Qb * g
        Ed += A
        E *= Qb * (0.5 * dtau) + 2.0 * Rb
        Ed += E
        Ed /= rmin
        Edm = np.maximum(Ed[0], Ed[1])
        c8 = dtau * dtau / 8.0
        Edm *= self._L * c8
        Emax *= Emax
        Emax *= self._H * c8
        Emax += Edm  # M dtau^2 / 8
        Emax += dist
        lower = np.minimum(Bv[:-1], Bv[1:])
        lower -= Emax
        end = Bv[-1] - dist[-1] - self.b_margin
        margin = np.minimum(lower.min(axis=0), end)
        margin[bad] = -np.inf
        return margin

    def _level_table(
        self, level: int, rows: IntArray, R: FloatArray, rlo: FloatArray, st: dict[str, Any]
    ) -> FloatArray:
        """The tube part of a finer level for sub-envs ``rows``, stacked like the level-0
        table; computed once per sub-env and filter call (the tightening rounds and backup
        blends of one step reuse it: only the input changes)."""
        cache = self._cache[level]
        pos = cache["pos"]
        p = pos[rows]
        miss = p < 0
        if miss.any():
            new = rows[miss]
            taus = self._taus_levels[level]
            c1, c2, r1, r2 = self._tube_at(st["slot"][new], st["t"][new], taus)
            rb = self._r_bounds(r1, r2, R[:, miss], rlo[:, miss], self.dt / (taus.size - 1), taus)
            tab = np.concatenate([c1, c2, r1, r2, *rb[:5], rb[5][None, :].astype(np.float64)])
            data = cache.get("data")
            start = 0 if data is None else data.shape[1]
            cache["data"] = tab if data is None else np.concatenate([data, tab], axis=1)
            pos[new] = np.arange(start, start + new.size)
            p = pos[rows]
        return cache["data"][:, p]

    def _sync_taylor(self, slots: IntArray) -> None:
        """Copy the Taylor tables of the tubes in ``slots`` (unique) that changed since last use."""
        pool = self._base.tube_pool
        cap = pool.capacity
        if self._tay_gen.size < cap:
            grow = cap - self._tay_gen.size
            self._tay_gen = np.concatenate([self._tay_gen, np.full(grow, -1, dtype=np.int64)])
            self._tay_K = np.concatenate([self._tay_K, np.ones(grow, dtype=np.int64)])
            self._tay = np.concatenate([self._tay, np.zeros((grow, *self._tay.shape[1:]))])
            st = np.full((grow, self._tay_starts.shape[1]), np.inf)
            self._tay_starts = np.concatenate([self._tay_starts, st])
        stale = slots[self._tay_gen[slots] != pool.gen[slots]]
        if not stale.size:
            return
        for s in stale.tolist():
            tube = pool.tube_of(s)
            K = tube.n_spans
            if K > self._tay.shape[1]:
                extra = K - self._tay.shape[1]
                self._tay = np.concatenate(
                    [self._tay, np.zeros((self._tay.shape[0], extra, 4, 4))], axis=1
                )
                st = np.full((self._tay_starts.shape[0], extra), np.inf)
                self._tay_starts = np.concatenate([self._tay_starts, st], axis=1)
            self._tay[s] = 0.0
            self._tay[s, :K] = tube._taylor
            self._tay_starts[s] = np.inf
            self._tay_starts[s, :K] = tube._starts
            self._tay_K[s] = K
            self._tay_gen[s] = pool.gen[s]
        # coefficient-major copy for the gathers: (16, slots x spans)
        self._tay_T = np.ascontiguousarray(self._tay.reshape(-1, 16).T)

    def _tube_at(
        self, slots: IntArray, t: FloatArray, taus: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Tube centre and half-width (c1, c2, r1, r2), each (J + 1, M), at t + taus.

        ``Tube.values`` of each sub-env's tube, vectorized over sub-envs with different tubes:
        the span is the largest one starting at or before the (clipped) time, as
        ``searchsorted(starts, t, "right") - 1`` (uniform knots: a floor guess corrected by
        one step each way), then the span's Taylor polynomial.
        """
        self._sync_taylor(np.unique(slots))
        tt = t[None, :] + taus[:, None]  # (P, M), as t + taus in the single shield
        t_c = self._base.task_spec.t_c
        tc = np.minimum(np.maximum(tt, 0.0), t_c)
        K = self._tay_K[slots]
        Kmax = self._tay_starts.shape[1]
        starts = self._tay_starts.ravel()
        s = np.minimum((tc * (K / t_c)).astype(np.int64), K - 1)
        base_i = slots * Kmax  # (M,)
        s = np.where(tc < np.take(starts, base_i + s), s - 1, s)
        np.maximum(s, 0, out=s)
        nxt = np.minimum(s + 1, Kmax - 1)
        s = np.where((s + 1 < K) & (tc >= np.take(starts, base_i + nxt)), s + 1, s)
        flat = base_i + s
        u = tc - np.take(starts, flat)
        a = np.take(self._tay_T, flat.ravel(), axis=1)  # (4 powers x 4 columns, P M)
        u = u.ravel()
        y = a[12:16] * u
        y += a[8:12]
        y *= u
        y += a[4:8]
        y *= u
        y += a[0:4]
        y = y.reshape(4, *tc.shape)
        lo1, lo2, hi1, hi2 = y[0], y[1], y[2], y[3]
        return 0.5 * (hi1 + lo1), 0.5 * (hi2 + lo2), 0.5 * (hi1 - lo1), 0.5 * (hi2 - lo2)

    def _verify_refined(
        self, rows: IntArray, idx: IntArray, k: IntArray, u: FloatArray, st: dict[str, Any]
    ) -> FloatArray:
        """``STTCBFShield._verify_refined``: finer levels only for the sub-envs that still fail."""
        M = rows.size
        margin = np.full(M, -np.inf)
        todo = np.arange(M)
        for level in range(len(self._taus_levels)):
            mg = self._verify(rows[todo], idx[todo], k[todo], u[:, todo], level, st)
            cur = np.maximum(margin[todo], mg)
            margin[todo] = cur
            stop = (cur >= 0.0) | ((cur == -np.inf) & (level > 0))
            todo = todo[~stop]
            if not todo.size:
                break
        return margin

    def _backup_input(self, rows: IntArray, idx: IntArray, st: dict[str, Any]) -> FloatArray:
        """``STTCBFShield._backup_input`` for sub-envs ``rows``: (m, M)."""
        c1, c2, r1, r2, cd1, cd2, rd1, rd2 = self._gather("bk", idx)
        e1 = (st["x1"][rows] - c1) / r1
        e2 = (st["x2"][rows] - c2) / r2
        kk = min(5.0, 0.5 / self.dt)
        t1 = cd1 + e1 * rd1 - kk * e1 * r1
        t2 = cd2 + e2 * rd2 - kk * e2 * r2
        cth, sth = st["cth"][rows], st["sth"][rows]
        # least squares (minimum norm) solution of g u = target, g = [[c, -s, 0], [s, c, 0]]
        nrm = cth * cth + sth * sth
        u = np.zeros((self.lo.size, rows.size))
        u[0] = (cth * t1 + sth * t2) / nrm
        u[1] = (-sth * t1 + cth * t2) / nrm
        mid, half = self._mid[:, None], self._half[:, None]
        excess = (np.abs(u - mid) / half).max(axis=0)
        big = excess > 1.0
        if big.any():
            u[:, big] = mid + (u[:, big] - mid) / excess[big]
        return np.minimum(np.maximum(u, self.lo[:, None]), self.hi[:, None])

    def _verified_input(
        self,
        rows: IntArray,
        idx: IntArray,
        k: IntArray,
        u_ref: FloatArray,
        a_s: FloatArray,
        beta0: FloatArray,
        scale: FloatArray,
        u: FloatArray,
        status: NDArray[np.int8],
        slack: FloatArray,
        st: dict[str, Any],
    ) -> tuple[
        FloatArray, NDArray[np.int8], FloatArray, FloatArray, IntArray, BoolArray, FloatArray
    ]:
        """``STTCBFShield._verified_input`` for all sub-envs that need the check, vectorized."""
        M = rows.size
        cu, cst, csl = u.copy(), status.copy(), slack.copy()
        nu = np.zeros(M)
        rounds = np.zeros(M, dtype=np.int64)
        best_m = np.full(M, np.nan)
        best_u, best_st, best_sl, best_nu = cu.copy(), cst.copy(), csl.copy(), nu.copy()
        out_u, out_st, out_sl = cu.copy(), cst.copy(), csl.copy()
        out_ver = np.zeros(M, dtype=bool)
        out_m = np.full(M, -np.inf)
        act = np.arange(M)
        while act.size:
            mg = self._verify_refined(rows[act], idx[act], k[act], cu[:, act], st)
            upd = np.isnan(best_m[act]) | (mg > best_m[act])
            iu = act[upd]
            best_m[iu] = mg[upd]
            best_u[:, iu] = cu[:, iu]
            best_st[iu], best_sl[iu], best_nu[iu] = cst[iu], csl[iu], nu[iu]
            ok = mg >= 0.0
            io = act[ok]
            out_u[:, io], out_st[io], out_sl[io] = cu[:, io], cst[io], csl[io]
            out_ver[io] = True
            out_m[io] = mg[ok]
            stop = (rounds[act] >= self.max_tightening) | (cst[act] == RELAXED) | ~np.isfinite(mg)
            go = ~ok & ~stop
            act, mg = act[go], mg[go]
            if not act.size:
                break
            rounds[act] += 1
            nu[act] += np.maximum(2.0 * (-mg) / self.dt, 1e-3 * (1.0 + np.abs(beta0[act])))
            sc = scale[act]
            u2, sl2, rel2, _ = solve_row_box_soa(
                u_ref[:, act],
                a_s[:, act],
                (beta0[act] + nu[act]) / sc,
                self.lo,
                self.hi,
                self.k_diag,
                self.rho,
            )
            cu[:, act] = u2
            cst[act] = np.where(rel2, RELAXED, OPTIMAL)
            csl[act] = sl2
        # backup blends for those that did not verify
        rest = np.flatnonzero(~out_ver)
        if rest.size:
            u_bk = self._backup_input(rows[rest], idx[rest], st)
            u_last = best_u[:, rest].copy()
            pend = np.arange(rest.size)
            for theta in (0.25, 0.5, 0.75, 1.0):
                if not pend.size:
                    break
                g = rest[pend]
                uc = (1.0 - theta) * u_last[:, pend] + theta * u_bk[:, pend]
                mg = self._verify_refined(rows[g], idx[g], k[g], uc, st)
                upd = mg > best_m[g]
                gu = g[upd]
                best_m[gu] = mg[upd]
                best_u[:, gu] = uc[:, upd]
                best_st[gu], best_sl[gu], best_nu[gu] = BACKUP, 0.0, nu[gu]
                ok = mg >= 0.0
                go = g[ok]
                out_u[:, go] = uc[:, ok]
                out_st[go], out_sl[go] = BACKUP, 0.0
                out_ver[go] = True
                out_m[go] = mg[ok]
                pend = pend[~ok]
            g = rest[pend]  # nothing verified: the best candidate
            out_u[:, g], out_st[g], out_sl[g] = best_u[:, g], best_st[g], best_sl[g]
            out_m[g] = best_m[g]
            nu_out = nu.copy()
            nu_out[g] = best_nu[g]
        else:
            nu_out = nu
        return out_u, out_st, out_sl, nu_out, rounds, out_ver, out_m
