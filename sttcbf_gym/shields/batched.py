"""Batched STT-CBF shield: :class:`~sttcbf_gym.shields.STTCBFShield` for N environments at once.

:class:`BatchedSTTCBFShield` is a Gymnasium ``VectorWrapper`` around a native vector env that
implements the *batched shield protocol* (currently
:class:`~sttcbf_gym.envs.omni_robot_vector.OmniRobotPTRASVectorEnv`). It takes the same options
as ``STTCBFShield``, makes the same decisions and reports the same info, per sub-env:

1. the CBF row (a, beta) and b (relative degree 1, robust disturbance term);
2. the exact one-row-plus-box QP (the breakpoint method of :func:`sttcbf_gym.qp.solve_row_box`,
   "hard first", slack QP when the hard row is infeasible over the box);
3. the sampled-data verification of the executed input over the whole control period, with
   the same bound as the single shield (docs/theory.md §7):
   the cheap "cannot fail" test first, then the per-sub-interval lower bound of b under every
   admissible disturbance at ``n_verify`` sub-intervals, refined x4, x16, x64 where it fails;
   sub-envs that fail are re-solved with the tightened row (up to ``max_tightening`` rounds)
   and then blended towards the backup input, exactly as the single shield does.

All three run in one compiled loop over the filtered sub-envs
(:func:`sttcbf_gym.shields._kernels.filter_rows`, numba): the per-sub-env work is small and
branchy (only 1-8 % of the sub-envs need refinement or tightening), which numpy can only
express as compress/scatter passes over all operands; compiled scalar code also follows the
single shield expression by expression.

Hence the guarantee is the same: an executed input that verifies keeps b(t, y(t)) >= 0 for
all t of the period and every admissible disturbance (and b >= ``b_margin`` at its end);
the viability conditions (:mod:`sttcbf_gym.viability`) are checked on every tube that enters
the env's pool; on an unverified step the candidate with the largest finite bound (else the
backup input) is executed, the step is counted in
``stats["unverified"]``, flagged in the info, and ``on_unverified`` applies per sub-env.

Speed also comes from the tube tables of the vector env's :class:`TubePool`: what the shield
needs about the tube at a control instant t_k (centre, radius and their rates for the row,
the convex-hull span bounds of [t_k, t_k + dt], the backup target) is tabulated once per tube;
the tube at the verification sub-samples is evaluated from the span Taylor polynomials
(the formula of :meth:`sttcbf_gym.tube.Tube.values`), once per sub-env and level.

The kernel's shortcuts (the finer levels reuse the coarser levels' sub-samples, a level
stops as soon as it provably can neither pass nor raise the margin, level 0's tube part is
tabulated per tube and t_k) are exact: they change no bit of any output (module docstring of
:mod:`sttcbf_gym.shields._kernels`; ``tests/test_vector.py`` compares the kernel with and
without them). Every filtered step is still verified by the full bound or flagged.

Equivalence: with the same states the decisions equal the single shield's up to rounding
(the tests compare executed actions and infos with ``STTCBFShield`` on N single envs to
1e-12). The remaining differences are a few units in the last place, none of them in a
bound's direction (every quantity is computed from the same formula; only its rounding
differs): the heading's cosine and sine come from the vector env's rotation recurrence; the
nominal positions of the period use the angle addition formula with a Taylor series of the
small in-period angle; tanh is evaluated as 1 - 2 / (exp(2 x) + 1) (one exp instead of
libm's tanh, absolute error a few 1e-16); |(v1, v2)| is sqrt(v1^2 + v2^2) instead of
``math.hypot``; the QP evaluates g at all breakpoints instead of walking them sorted (same
bracketing breakpoints); the backup input is the closed-form minimum-norm solution instead
of ``lstsq``. A decision could differ only where a margin is within ~1e-15 of 0 (never seen
in the tests). The wall time of each batch is ``BatchDecision.solve_time`` and accumulates in
``timing``; it is not in the step info, which is a deterministic function of seeds and actions.
"""

from __future__ import annotations

import math
import time
import warnings
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.barrier import phi_prime_sup, phi_second_sup, validate_parameters
from sttcbf_gym.shields import _kernels
from sttcbf_gym.shields.stt_cbf import validate_shield_options
from sttcbf_gym.shields.wrapper_order import check_action_path
from sttcbf_gym.tube import Tube
from sttcbf_gym.viability import (
    SpanTables,
    UnverifiedStepError,
    UnverifiedStepWarning,
    ViabilityError,
    backup_gain,
    cached_check,
)

__all__ = ["BatchDecision", "BatchedSTTCBFShield", "solve_row_box_soa"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

OPTIMAL, RELAXED, BACKUP = _kernels.OPTIMAL, _kernels.RELAXED, _kernels.BACKUP
STATUS_NAMES = np.array(["optimal", "relaxed", "backup"], dtype=object)
_STATUS_OR_NONE = np.array(["optimal", "relaxed", "backup", None], dtype=object)

_PROTOCOL = (
    "shield_state",
    "shield_small_angle",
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
        N = num_envs

        def full(vals: NDArray[Any], fill: Any) -> NDArray[Any]:
            out = np.full((N, *vals.shape[1:]), fill, dtype=vals.dtype)
            if vals.ndim == 2:
                _kernels.scatter_rows(rows, vals, out)
            else:
                _kernels.scatter_1d(rows, vals, out)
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
    ``max_tightening``, ``correction_penalty``, ``allow_wrappers``, ``on_unverified``,
    ``viability``; the viability check runs on every tube that enters the env's pool).
    ``backend`` must be ``"fast"`` (the exact batched solver) and ``K`` diagonal; only
    relative degree 1 is batched (``k1``, ``k2`` are accepted and unused, as in the single
    shield for relative degree 1).

    ``step(actions)`` filters the sub-envs that are not being autoreset (NEXT_STEP: their
    actions are ignored by the env) and adds ``info["shield"]`` (dict of arrays with the single
    shield's keys, masks ``_key`` True on the filtered sub-envs). ``filter(actions)`` alone
    returns a :class:`BatchDecision` without stepping. ``stats`` counts steps, interventions,
    relaxed and unverified steps over all sub-envs; ``timing`` the time spent in ``filter``.

    Raises:
        TypeError: the env does not implement the batched shield protocol, or a vector
            wrapper between the shield and the base env may change actions.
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
        allow_wrappers: Sequence[type] = (),
        on_unverified: str = "terminate",
        viability: bool = True,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        missing = [name for name in _PROTOCOL if not hasattr(base, name)]
        if missing:
            raise TypeError(
                f"{type(base).__name__} does not implement the batched shield protocol "
                f"(missing {missing}); use a native vector env such as OmniRobotPTRASVectorEnv"
            )
        check_action_path(type(self).__name__, env, allow_wrappers)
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
            alpha=alpha,
            k1=k1,
            k2=k2,
            rho=rho,
            dt=dt,
            relative_degree=1,
            n_verify=n_verify,
            b_margin=b_margin,
            max_tightening=max_tightening,
            correction_penalty=correction_penalty,
            max_error_rate=max_error_rate,
            on_unverified=on_unverified,
        )
        self.max_error_rate = max_error_rate  # relative degree 2 only: unused here
        self.on_unverified = on_unverified
        self.viability = bool(viability)
        auth = getattr(base, "shield_velocity_authority", None)
        self.velocity_authority = None if auth is None else float(auth)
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
        bmax = 1.0 - math.log(2) / self.a1
        if self.viability and not bmax > b_margin:
            raise ViabilityError(
                f"max_b: max b = 1 - ln(n)/a1 = {bmax:.6g} (a1 = {self.a1}, n = 2) must exceed "
                f"b_margin = {b_margin}: no step can verify (lower b_margin or raise a1)"
            )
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
        # sub-sample offsets of the verification levels (n_verify 4^k sub-intervals), padded
        levels = [np.linspace(0.0, dt, n_verify * 4**k + 1) for k in range(4)]
        self._ntaus = np.array([lv.size for lv in levels], dtype=np.int64)
        self._taus = np.zeros((len(levels), levels[-1].size))
        for i, lv in enumerate(levels):
            self._taus[i, : lv.size] = lv
        self._mid = 0.5 * (self.lo + self.hi)
        self._half = 0.5 * (self.hi - self.lo)
        # parameters of the compiled filter (indices P_* / I_* of sttcbf_gym.shields._kernels);
        # the series of the nominal prediction is the env's (same cos/sin of the small angle)
        bound, use_series, self._cos_c, self._sin_c = base.shield_small_angle
        self._fp = np.array(
            [
                self.a1, self.a2, self.alpha, self.wbar, self._L, self._H, dt, self.b_margin,
                self.rho, float(base.task_spec.t_c), backup_gain(dt), bound,
                math.nan if self.velocity_authority is None else self.velocity_authority,
            ]
        )  # fmt: skip
        # the finer levels reuse the coarser levels' samples where the sub-samples coincide
        # bit for bit (linspace: tau = i * (dt / J), and J -> 4 J only halves the step twice)
        nested = all(np.array_equal(levels[k][::4], levels[k - 1]) for k in range(1, len(levels)))
        self._ip = np.array(
            [max_tightening, int(self.verify), int(use_series), int(nested), 1], dtype=np.int64
        )
        # the kernel's exact shortcuts (sample reuse, early exit, level-0 table); False runs
        # the plain computation (the tests check that both give the same bits)
        self._shortcuts = True
        self._ip_plain = self._ip.copy()
        self._ip_plain[_kernels.I_REUSE] = 0
        self._ip_plain[_kernels.I_EXIT] = 0
        self.last_decision: BatchDecision | None = None
        self.stats = {
            "steps": 0, "interventions": 0, "relaxed": 0, "unverified": 0, "unverified_episodes": 0
        }  # fmt: skip
        self._flagged = np.zeros(self.num_envs, dtype=bool)  # episode already counted/warned
        self.timing: dict[str, float] = {"filter_s": 0.0, "env_steps": 0}
        # per-tube tables in the env's pool (shared by shields with the same table options)
        self._ext = f"stt_cbf:{n_verify}:{self._L!r}:{self.wbar!r}:{dt!r}"
        base.tube_pool.add_extension(self._ext, self._build_tables)
        # stacked Taylor tables of the pool's tubes (finer verification levels)
        self._tay = np.zeros((0, 1, 4, 4))
        self._tay_starts = np.full((0, 1), np.inf)
        self._tay_K = np.ones(0, dtype=np.int64)
        self._tay_gen = np.full(0, -1, dtype=np.int64)

    # =========================================================================================
    # per-tube tables
    # =========================================================================================
    def _span_data(self, tube: Tube) -> tuple[FloatArray, FloatArray, FloatArray, list[float]]:
        """As :meth:`STTCBFShield._sync_tube`: per span sup|rate|, sup|accel|, min r."""
        tb = SpanTables.of(tube)
        return tb.rate, tb.accel, tb.r_low, tb.starts

    def _build_tables(self, tube: Tube, table: Any) -> dict[str, FloatArray]:
        """Tables at every control instant t_k of the pool (columns) for one tube."""
        if tube.n != 2:
            raise ValueError(f"the batched shield needs a 2-D tube, got n = {tube.n}")
        if self.viability and self.verify and self.velocity_authority is not None:
            # every tube that enters the pool: the conditions of the viability theorem
            cached_check(
                tube, self.a1, self.a2, v_auth=self.velocity_authority, w_bar=self.wbar,
                dt=self.dt, b_margin=self.b_margin, n_verify=self.n_verify,
                accel_bound=True,
            ).raise_if_failed("batched shield, tube of the pool")  # fmt: skip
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
        # backup: c, r, c_dot, r_dot at t_k and c, r at t_k + dt (backup_velocity)
        ends = list(tube.center_radius(times + dt, order=0)[:2])
        bk = np.concatenate(list(tube.center_radius(times, order=2)[:4]) + ends, axis=1).T
        sp = np.concatenate([Rv.T, Qv.T, rlov.T])  # (6, K1)
        # level 0 of the verification's tube part at every t_k (the kernel's own code)
        lv0 = _kernels.level0_table(
            np.ascontiguousarray(tube._taylor)[None], np.ascontiguousarray(tube._starts)[None],
            int(tube.n_spans), np.ascontiguousarray(times, dtype=np.float64),
            np.ascontiguousarray(sp.T), self._taus, int(self._ntaus[0]),
            float(self._base.task_spec.t_c), dt, self.wbar, self._L,
        )  # fmt: skip
        return {"row": row, "mv": mv, "bk": bk, "sp": sp, "lv0": lv0.T}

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
        _kernels.scatter_rows(rows, dec.executed_action, exec_all)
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
        """Filter the policy actions (N, 3) of sub-envs ``rows`` (default: all) at the current
        state (does not step the env)."""
        t_start = time.perf_counter()
        base = self._base
        N = self.num_envs
        act = np.ascontiguousarray(actions, dtype=np.float64)
        rows = np.arange(N) if rows is None else np.asarray(rows, dtype=np.int64)
        a_pol = _kernels.gather_rows(act, rows)
        if not np.isfinite(a_pol.sum()):  # (one reduction; NaN/inf make the sum non-finite)
            bad = int(np.flatnonzero(~np.all(np.isfinite(a_pol), axis=1))[0])
            raise ValueError(
                f"action of sub-env {int(rows[bad])} must be finite, got {a_pol[bad].tolist()}"
            )
        M = rows.size
        m = self.lo.size
        st = base.shield_state()
        pool = base.tube_pool
        if self.verify and M:
            self._sync_taylor()
        ext = pool.ext
        u_pol = np.empty((M, m))
        u_exe = np.empty((M, m))
        a_exe = np.empty((M, m))
        b = np.empty(M)
        slack = np.empty(M)
        status = np.empty(M, dtype=np.int8)
        verified = np.empty(M, dtype=np.bool_)
        margin = np.empty(M)
        nu = np.empty(M)
        rounds = np.empty(M, dtype=np.int64)
        corr = np.empty(M)
        if self._shortcuts:
            times, ip = pool.times, self._ip
        else:  # no time equals NaN: the level-0 table is not used
            times, ip = np.full_like(pool.times, np.nan), self._ip_plain
        _kernels.filter_rows(
            rows, act, st["x1"], st["x2"], st["cth"], st["sth"], st["t"], st["k"], st["slot"],
            pool.K1, times, ext[self._ext + ".row"], ext[self._ext + ".mv"],
            ext[self._ext + ".sp"], ext[self._ext + ".bk"], ext[self._ext + ".lv0"], self._tay,
            self._tay_starts, self._tay_K, self._fp, ip, self.lo, self.hi, self.k_diag,
            self._scale, self._mid, self._half, self._taus, self._ntaus, self._cos_c, self._sin_c,
            u_pol, u_exe, a_exe, b, slack, status, verified, margin, nu, rounds, corr,
        )  # fmt: skip
        elapsed = time.perf_counter() - t_start
        dec = BatchDecision(
            rows=rows,
            policy_action=a_pol,
            executed_action=a_exe,
            u_policy=u_pol,
            u_executed=u_exe,
            intervened=corr > 1e-9,
            correction_norm=corr,
            b=b,
            slack=slack,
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
        s["interventions"] += int(np.count_nonzero(dec.intervened))
        s["relaxed"] += int(np.count_nonzero(status == RELAXED))
        s["unverified"] += M - int(np.count_nonzero(verified))
        self.timing["filter_s"] += elapsed
        self.timing["env_steps"] += M
        self.last_decision = dec
        return dec

    def _sync_taylor(self) -> None:
        """Copy the Taylor tables of the pool's tubes that changed since the last call (a
        comparison of the pool's slot generations: O(pool capacity), not O(N))."""
        pool = self._base.tube_pool
        cap = pool.capacity
        if self._tay_gen.size < cap:
            grow = cap - self._tay_gen.size
            self._tay_gen = np.concatenate([self._tay_gen, np.full(grow, -1, dtype=np.int64)])
            self._tay_K = np.concatenate([self._tay_K, np.ones(grow, dtype=np.int64)])
            self._tay = np.concatenate([self._tay, np.zeros((grow, *self._tay.shape[1:]))])
            st = np.full((grow, self._tay_starts.shape[1]), np.inf)
            self._tay_starts = np.concatenate([self._tay_starts, st])
        stale = np.flatnonzero(self._tay_gen[:cap] != pool.gen[:cap])
        if not stale.size:
            return
        for s in stale.tolist():
            tube = pool.tubes[s]
            if tube is None:  # a free slot: nothing to copy (its gen moves with a new tube)
                self._tay_gen[s] = pool.gen[s]
                continue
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
