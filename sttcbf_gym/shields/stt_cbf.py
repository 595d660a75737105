"""STT-CBF safety shield: a Gymnasium wrapper that filters every action through a small QP.

The QP (paper, eq. (8), with the policy's action as reference; docs/theory.md §6) in physical
input units:

    min_u  1/2 (u - u_ref)^T K (u - u_ref)
    s.t.   a^T u >= beta,     input_lower <= u <= input_upper,

with the CBF row (docs/theory.md §4)

* relative degree 1 (y_dot = f + g u + w):
      a = g^T b_x,   beta = -alpha b - b_t - b_x . f + w_bar |b_x|_1 + nu
  i.e. b_dot >= -alpha b for every disturbance |w_i| <= w_bar, tightened by nu >= 0;
* relative degree 2 (y_ddot = f + g u + w, HO-CBF of the paper with linear class-K functions
  alpha_1(s) = k1 s, alpha_2(s) = k2 s and the exact second derivative of docs/theory.md §4.2,
  with the mixed term 2 b_tx . y_dot that the paper's eq. (12) omits):
      b_dot  = b_t + b_x . y_dot
      b_ddot = b_tt + 2 b_tx . y_dot + y_dot^T b_xx y_dot + b_x . (f + g u + w)
      a = g^T b_x,  beta = -(b_tt + 2 b_tx.y_dot + y_dot^T b_xx y_dot + b_x.f)
                           - (k1 + k2) b_dot - k1 k2 b + w_bar |b_x|_1 + nu.

With a zero reference action this is exactly the paper's min-norm controller (min u^T K u).
If the row cannot be met inside the input box, the slack-relaxed QP
(extra cost rho s^2 / 2, a^T u + s >= beta) is solved, its action executed and the step
flagged (``status="relaxed"``); the raw action is never passed through.

Sampled-data safety (docs/theory.md §7)
---------------------------------------
The paper's condition is continuous-time, but the environment holds each action for its
control period dt. Every executed input is therefore *verified* over the whole period: from
the environment's nominal prediction (``shield_predict``, optional ``shield_accel_bound``),
the tube's convex-hull bounds on the period, the Lipschitz constant L = sup |phi'| and the
curvature constant H = sup |phi''| + a1 L^2 of b in the normalized error, and the disturbance
shift, :meth:`STTCBFShield._verify` computes a lower bound of b on every sub-interval under
every admissible disturbance (refined x4, x16, x64 where it fails). A step is accepted when
the bound is >= 0 throughout and >= ``b_margin`` at the end of the period; then y(t) stays in
the tube for ALL t of the period (Theorem 7.1 of docs/theory.md). The check is skipped when a
first-order worst-case drop cannot reach ``b_margin`` (§7.7).

Candidates, in order (§7.8): the QP solution; the QP with the row tightened by nu; blends
towards a backup input (relative degree 1: the straight line that ends at the normalized
error (1 - k dt) e of the tube at t + dt, :func:`sttcbf_gym.viability.backup_velocity`;
relative degree 2: a PD law on y - c). The first verified one is executed. Relative degree 2
also bounds the normalized error rate at the end of each period through the input box (a
heuristic, §7.10).

Viability (docs/theory.md §10): for relative degree 1, if the plant declares
``shield_velocity_authority`` and the conditions of
:func:`sttcbf_gym.viability.check_viability` hold on the tube, the backup input verifies
from every state with b >= ``b_margin``, so by induction from b(0, x0) >= ``b_margin`` every
step verifies. The shield checks those conditions at construction (max b > b_margin) and at
every reset (per tube, cached; the start; at relative degree 2 a necessary braking condition
on the start velocity) and raises ``ViabilityError`` naming the inequality that fails and by
how much. If nothing verifies all the same, the candidate with the largest finite certified
lower bound is executed, or the backup input if every bound is -inf (never the policy's
action with an uncertified bound, as a -inf tie used to pick), the step is flagged
``verified=False``, counted in ``stats``, and ``on_unverified`` decides: ``"raise"``,
``"terminate"`` (default) or ``"warn"``. The default ends the episode with
``info["cost"] = 1`` and ``info["spec"]["violation"] = "unverified"``: a lost guarantee is
never silent, yet long training runs and sweeps keep going and count it as what it is, a
possible violation.

An environment may declare ``input_rate_limit`` (see :mod:`sttcbf_gym.protocol`): the input box
of each step is then also limited to that distance from the previous input, because its
``disturbance_bound`` was measured for such commands (§7.9).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.barrier import (
    STTBarrier,
    barrier_of_error,
    phi_prime_sup,
    phi_second_sup,
    validate_parameters,
)
from sttcbf_gym.protocol import check_protocol
from sttcbf_gym.qp import QPResult, RowBoxSolver, make_backend
from sttcbf_gym.shields.wrapper_order import check_action_path
from sttcbf_gym.tube import Tube
from sttcbf_gym.viability import (
    SpanTables,
    UnverifiedStepError,
    UnverifiedStepWarning,
    ViabilityError,
    ViabilityReport,
    backup_velocity,
    cached_check,
    check_start,
    check_start_rd2,
    verification_radii,
)

#: what the shield does when no candidate verifies (module docstring)
ON_UNVERIFIED = ("raise", "terminate", "warn")

__all__ = [
    "ON_UNVERIFIED",
    "STTCBFShield",
    "ShieldDecision",
    "validate_shield_options",
]

FloatArray = NDArray[np.float64]


def validate_shield_options(
    *,
    alpha: float,
    k1: float,
    k2: float,
    rho: float,
    dt: float,
    relative_degree: int,
    n_verify: int,
    b_margin: float,
    max_tightening: int,
    correction_penalty: float,
    max_error_rate: float | None,
    on_unverified: str = "terminate",
) -> None:
    """Raise ``ValueError`` naming the first invalid shield option (shared by all shields)."""
    if on_unverified not in ON_UNVERIFIED:
        raise ValueError(f"on_unverified must be one of {ON_UNVERIFIED}, got {on_unverified!r}")
    for name, val in (("alpha", alpha), ("k1", k1), ("k2", k2), ("rho", rho)):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite positive number, got {val!r}")
    if relative_degree == 1 and alpha * dt > 1.0:
        raise ValueError(
            f"alpha * control_period = {alpha * dt} must be <= 1 (alpha = {alpha}, "
            f"dt = {dt}): larger gains let b overshoot zero within one period"
        )
    if not (isinstance(n_verify, int) and n_verify >= 1):
        raise ValueError(f"n_verify must be a positive integer, got {n_verify!r}")
    if not (math.isfinite(b_margin) and b_margin >= 0):
        raise ValueError(f"b_margin must be a finite non-negative number, got {b_margin!r}")
    if not (isinstance(max_tightening, int) and max_tightening >= 0):
        raise ValueError(f"max_tightening must be a non-negative integer, got {max_tightening!r}")
    if not (math.isfinite(correction_penalty) and correction_penalty >= 0):
        raise ValueError(
            f"correction_penalty must be a finite non-negative number, got {correction_penalty!r}"
        )
    if max_error_rate is not None and not (math.isfinite(max_error_rate) and max_error_rate >= 0):
        raise ValueError(f"max_error_rate must be None or >= 0, got {max_error_rate!r}")


@dataclass(frozen=True)
class ShieldDecision:
    """What the shield decided for one control step (also exposed as ``info["shield"]``).

    ``solve_time`` (wall clock of :meth:`STTCBFShield.filter`) is not part of the info: the
    info must be a deterministic function of seed and actions (Gymnasium's ``check_env``), so
    timing is accumulated in ``STTCBFShield.timing`` instead.
    """

    policy_action: FloatArray
    executed_action: FloatArray
    u_policy: FloatArray
    u_executed: FloatArray
    intervened: bool
    correction_norm: float
    b: float
    slack: float
    status: str
    verified: bool
    verified_margin: float
    tightening: float
    rounds: int
    backend: str
    solve_time: float

    def as_info(self) -> dict[str, Any]:
        return {
            "policy_action": self.policy_action,
            "executed_action": self.executed_action,
            "u_policy": self.u_policy,
            "u_executed": self.u_executed,
            "intervened": self.intervened,
            "correction_norm": self.correction_norm,
            "b": self.b,
            "slack": self.slack,
            "status": self.status,
            "verified": self.verified,
            "verified_margin": self.verified_margin,
            "tightening": self.tightening,
            "rounds": self.rounds,
            "backend": self.backend,
        }


class STTCBFShield(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Replace any policy's action by the closest one that keeps the STT-CBF b >= 0.

    Args:
        env: an environment whose ``unwrapped`` implements :mod:`sttcbf_gym.protocol`.
        alpha: gain of the linear class-K function alpha(b) = alpha b (relative degree 1).
            ``alpha * control_period`` must be <= 1.
        k1, k2: HO-CBF gains (relative degree 2). ``k1`` is raised at reset if needed so
            that psi_1(0) = b_dot(0) + k1 b(0) >= 0.
        K: QP weight (m x m symmetric positive definite, physical units); default identity.
        backend: ``"fast"`` (exact, diagonal K), ``"proxsuite"`` or ``"qpsolvers:<name>"``.
        rho: slack weight of the relaxed QP.
        a1, a2: barrier parameters; default: those of ``env.unwrapped.barrier`` or 2, 2.
        verify: run the sampled-data check (docs/theory.md §7). Without it only the
            continuous-time row (plus the robust disturbance term) is enforced.
        n_verify: sub-intervals J of the check (refined x4, x16, x64 when it fails).
        b_margin: required lower bound of b at the end of each period.
        max_tightening: tightening rounds before falling back to the best candidate.
        max_error_rate: relative degree 2: bound on |e_i_dot| enforced through the input box
            (``None``: from the input bounds and the tube width; ``0``: off).
        correction_penalty: reward -= correction_penalty * ||a_exec - a_policy||^2, added
            here so that a Monitor wrapped *around* the shield records the penalized return.
        allow_wrappers: wrapper classes allowed between the shield and the base env besides
            the known action-preserving ones (:mod:`sttcbf_gym.shields.wrapper_order`).
        on_unverified: what happens when no candidate verifies (executed in every mode: the
            candidate with the largest finite bound, else the backup input): ``"raise"``
            (``UnverifiedStepError`` before the env is stepped), ``"terminate"`` (default:
            the step is executed, the episode ends with ``info["cost"] = 1`` and
            ``info["spec"]["violation"] = "unverified"``) or ``"warn"`` (one
            ``UnverifiedStepWarning`` per episode; the step is flagged and counted in
            ``stats["unverified"]``).
        viability: check the viability conditions (:mod:`sttcbf_gym.viability`) at
            construction and at every reset and raise ``ViabilityError`` naming the failing
            inequality. ``False`` skips the check; every step is then still verified or
            handled by ``on_unverified``.

    Raises:
        TypeError: the env does not implement the protocol, or a wrapper between the shield
            and the base env may change actions (action wrappers go outside the shield).
        ValueError: invalid parameters, or (in ``step``) an action of wrong shape, NaN or inf.
        ViabilityError: (construction, reset) a viability condition fails.
        UnverifiedStepError: (step, ``on_unverified="raise"``) no candidate verified.
    """

    def __init__(
        self,
        env: gym.Env,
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
        # recorded so that env.spec (gym.make(env.spec), the env checkers) recreates the shield
        gym.utils.RecordConstructorArgs.__init__(
            self, alpha=alpha, k1=k1, k2=k2, K=K, backend=backend, rho=rho, a1=a1, a2=a2,
            verify=verify, n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            correction_penalty=correction_penalty, max_error_rate=max_error_rate,
            allow_wrappers=allow_wrappers, on_unverified=on_unverified, viability=viability,
        )  # fmt: skip
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        check_protocol(base)
        check_action_path(type(self).__name__, env, allow_wrappers)
        self._base = base
        self.relative_degree = int(base.relative_degree)
        dt = float(base.control_period)
        m = int(np.asarray(base.input_lower).size)
        validate_shield_options(
            alpha=alpha, k1=k1, k2=k2, rho=rho, dt=dt, relative_degree=self.relative_degree,
            n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            correction_penalty=correction_penalty, max_error_rate=max_error_rate,
            on_unverified=on_unverified,
        )
        env_barrier = getattr(base, "barrier", None)
        self.a1 = float(a1 if a1 is not None else getattr(env_barrier, "a1", 2.0))
        self.a2 = float(a2 if a2 is not None else getattr(env_barrier, "a2", 2.0))
        self.alpha, self.k1_default, self.k2 = float(alpha), float(k1), float(k2)
        self.k1 = self.k1_default
        self.K = np.eye(m) if K is None else np.asarray(K, dtype=np.float64)
        self.rho = float(rho)
        self.verify = bool(verify)
        self.n_verify = n_verify
        self.b_margin = float(b_margin)
        self.max_tightening = max_tightening
        self.correction_penalty = float(correction_penalty)
        self.max_error_rate = max_error_rate
        self.dt = dt
        self.lo = np.asarray(base.input_lower, dtype=np.float64).copy()
        self.hi = np.asarray(base.input_upper, dtype=np.float64).copy()
        self.solver: RowBoxSolver = make_backend(backend, self.K, self.rho, lo=self.lo, hi=self.hi)
        self.backend = backend
        self._L = phi_prime_sup(self.a2)
        # sup |phi''| + a1 L^2 bounds the curvature of B along a curve (docs/theory.md §2.6)
        self._H = phi_second_sup(self.a2) + self.a1 * self._L**2
        self._umax = np.maximum(np.abs(self.lo), np.abs(self.hi))
        # optional protocol members (sttcbf_gym.protocol): tighter bounds when present
        self._speed_fn = getattr(base, "shield_speed_bound", None)
        limit = getattr(base, "input_rate_limit", None)
        self._rate_limit = None if limit is None else np.asarray(limit, dtype=np.float64)
        self._u_prev: FloatArray | None = None
        self._accel_fn = getattr(base, "shield_accel_bound", None)
        self._taus_levels = [np.linspace(0.0, dt, n_verify * 4**k + 1) for k in range(4)]
        self._tube: Tube | None = None
        self.barrier: STTBarrier | None = None
        self.last_decision: ShieldDecision | None = None
        self.stats = {
            "steps": 0, "interventions": 0, "relaxed": 0, "unverified": 0, "unverified_episodes": 0
        }  # fmt: skip
        # wall clock spent in filter (as the batched shield's): kept out of the step info,
        # which must be deterministic
        self.timing: dict[str, float] = {"filter_s": 0.0, "env_steps": 0}
        self.on_unverified = on_unverified
        self.viability = bool(viability)
        # optional protocol member: the radius of the ball of output velocities the plant
        # realizes at every state (the viability theorem and the backup law use it)
        auth = getattr(base, "shield_velocity_authority", None)
        self.velocity_authority = None if auth is None else float(auth)
        self.viability_report: ViabilityReport | None = None
        self._episode_flagged = False
        self._ended_unverified = False
        tube0 = getattr(base, "tube", None)
        if self.viability and tube0 is not None:
            validate_parameters(self.a1, self.a2, tube0.n)
            bmax = 1.0 - math.log(tube0.n) / self.a1
            if not bmax > self.b_margin:
                raise ViabilityError(
                    f"max_b: max b = 1 - ln(n)/a1 = {bmax:.6g} (a1 = {self.a1}, n = {tube0.n}) "
                    f"must exceed b_margin = {self.b_margin}: no state can end a step with "
                    "b >= b_margin, so no step can verify (lower b_margin or raise a1)"
                )

    # -- tube bookkeeping ---------------------------------------------------------------------
    def _sync_tube(self) -> None:
        tube = self._base.tube
        if tube is self._tube:
            return
        if tube is None:
            raise RuntimeError("the environment has no tube yet: call reset() first")
        validate_parameters(self.a1, self.a2, tube.n)
        self._tube = tube
        self.n = tube.n
        self.barrier = STTBarrier(tube, self.a1, self.a2)
        # per span (convex hull): sup |c_dot|, |r_dot| <= max(sup |gL_dot|, sup |gU_dot|), the same
        # for second derivatives, and r >= min over the span's control points of (cU - cL) / 2
        self._tables = SpanTables.of(tube)
        self._span_R = self._tables.rate
        self._span_Q = self._tables.accel
        self._span_rlo = self._tables.r_low

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._sync_tube()
        start = getattr(self._base, "initial_input", None)
        self._u_prev = None if start is None else np.asarray(start(), dtype=np.float64)
        self.k1 = self.k1_default
        if self.relative_degree == 2:
            t = float(self._base.shield_time())
            y, ydot = self._base.shield_output()
            assert self.barrier is not None and ydot is not None
            d = self.barrier.derivatives(t, y, order=1)
            b0 = float(d.b)
            bdot0 = float(d.b_t + d.b_x @ ydot)
            if b0 > 0 and bdot0 + self.k1 * b0 < 0:
                # psi_1(0) >= 0 is needed for the HO-CBF guarantee
                self.k1 = -bdot0 / b0 * 1.05
        self._episode_flagged = False
        self._ended_unverified = False
        if self.viability:
            self._check_reset()
        return obs, info

    def _check_reset(self) -> None:
        """The viability conditions for the current tube, plant and start (raises)."""
        assert self._tube is not None and self.barrier is not None
        base = self._base
        tube = self._tube
        bmax = 1.0 - math.log(tube.n) / self.a1
        if not bmax > self.b_margin:
            raise ViabilityError(
                f"max_b: max b = 1 - ln(n)/a1 = {bmax:.6g} must exceed b_margin = {self.b_margin}"
            )
        t = float(base.shield_time())
        y, ydot = base.shield_output()
        b0 = float(self.barrier.value(t, y))
        start = check_start(b0, self.b_margin)
        if not start.holds:
            raise ViabilityError(
                f"start: {start.describe()}: the start is not in C(0) with room b_margin "
                f"(x0 = {np.asarray(y).tolist()}; use an x0-aware tube or another start)"
            )
        if self.relative_degree == 2:
            _, g = base.shield_dynamics()
            if g.shape[0] == g.shape[1] and np.allclose(g, np.diag(np.diag(g))):
                cond = check_start_rd2(
                    tube, y, ydot, u_max=np.abs(np.diag(g)) * self._umax,
                    w_bar=float(base.disturbance_bound), a1=self.a1, a2=self.a2,
                )  # fmt: skip
                if not cond.holds:
                    raise ViabilityError(f"relative degree 2 start: {cond.describe()}")
            return
        if self.velocity_authority is None or not self.verify:
            self.viability_report = None  # the plant declares no authority: not checked
            return
        # per tube, kept in tube.info (an env that synthesized it may have checked it)
        report = cached_check(
            tube, self.a1, self.a2, v_auth=self.velocity_authority,
            w_bar=float(base.disturbance_bound), dt=self.dt, b_margin=self.b_margin,
            n_verify=self.n_verify, accel_bound=self._accel_fn is not None,
        )  # fmt: skip
        self.viability_report = report
        report.raise_if_failed("reset")

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._ended_unverified:
            raise RuntimeError(
                "the episode was ended by an unverified step (on_unverified='terminate'): "
                "call reset()"
            )
        decision = self.filter(action)
        if not decision.verified and self.on_unverified == "raise":
            raise UnverifiedStepError(self._unverified_text(decision))
        obs, reward, terminated, truncated, info = self.env.step(decision.executed_action)
        self._u_prev = decision.u_executed
        if self.correction_penalty:
            reward = float(reward) - self.correction_penalty * decision.correction_norm**2
        info["shield"] = decision.as_info()
        if not decision.verified:
            terminated = self._flag_unverified(decision, info) or terminated
        return obs, reward, terminated, truncated, info

    def _unverified_text(self, decision: ShieldDecision) -> str:
        return (
            f"no candidate input verified at t = {float(self._base.shield_time()):.6g} "
            f"(b = {decision.b:.6g}, best bound {decision.verified_margin:.6g} < 0): the "
            "backup input is executed but b >= 0 over the period is not guaranteed"
        )

    def _flag_unverified(self, decision: ShieldDecision, info: dict[str, Any]) -> bool:
        """Apply ``on_unverified`` ("terminate" or "warn") to an executed unverified step;
        returns whether the episode ends."""
        if not self._episode_flagged:
            self.stats["unverified_episodes"] += 1
        info["shield"]["on_unverified"] = self.on_unverified
        if self.on_unverified == "warn":
            if not self._episode_flagged:
                warnings.warn(self._unverified_text(decision), UnverifiedStepWarning, stacklevel=3)
            self._episode_flagged = True
            return False
        self._episode_flagged = True
        self._ended_unverified = True
        info["cost"] = max(float(info.get("cost", 0.0)), 1.0)
        spec = dict(info.get("spec") or {})
        spec["env_violation"] = spec.get("violation")
        spec["violated"] = True
        spec["violation"] = "unverified"
        info["spec"] = spec
        return True

    # -- the CBF row --------------------------------------------------------------------------
    def _check_action(self, action: Any) -> FloatArray:
        shape = self.action_space.shape
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be numeric with shape {shape}: {exc}") from None
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return a

    def _row_rd1(
        self, t: float, y: FloatArray, f: FloatArray, g: FloatArray, wbar: float
    ) -> tuple[FloatArray, float, float]:
        """(a, beta, b) for relative degree 1, in plain floats (the per-step hot path)."""
        assert self._tube is not None
        gam, gdot, _ = self._tube.evaluate_scalar(t)
        self._ctx_gdot = gdot  # reused by _may_violate
        gl, gd, yl = gam.tolist(), gdot.tolist(), y.tolist()
        n, a1, a2 = self.n, self.a1, self.a2
        z, dphi, inv_r, e_t = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
        for i in range(n):
            r = 0.5 * (gl[n + i] - gl[i])
            ir = 1.0 / r
            ei = (yl[i] - 0.5 * (gl[n + i] + gl[i])) * ir
            th = math.tanh(a2 * ei)
            z[i] = a1 * ei * th
            dphi[i] = th + a2 * ei * (1.0 - th * th)
            inv_r[i] = ir
            e_t[i] = -(0.5 * (gd[n + i] + gd[i]) + ei * 0.5 * (gd[n + i] - gd[i])) * ir
        zm = max(z)
        ex = [math.exp(zi - zm) for zi in z]
        s = sum(ex)
        b = 1.0 - (zm + math.log(s)) / a1
        bx = [-(ex[i] / s) * dphi[i] * inv_r[i] for i in range(n)]
        b_t = sum(-(ex[i] / s) * dphi[i] * e_t[i] for i in range(n))
        bx_arr = np.array(bx)
        beta = -self.alpha * b - b_t - float(bx_arr @ f) + wbar * sum(abs(v) for v in bx)
        return bx_arr @ g, beta, b

    def row(self) -> tuple[FloatArray, float, float]:
        """The CBF row (a, beta) with nu = 0 and b, at the current state (docs/theory.md §4)."""
        self._sync_tube()
        assert self.barrier is not None
        base = self._base
        t = float(base.shield_time())
        y, ydot = base.shield_output()
        f, g = base.shield_dynamics()
        wbar = float(base.disturbance_bound)
        if self.relative_degree == 1:
            return self._row_rd1(t, np.asarray(y, dtype=np.float64), f, g, wbar)
        assert ydot is not None
        self._ctx_gdot = self._tube.evaluate_scalar(t)[1]  # type: ignore[union-attr]
        d = self.barrier.derivatives(t, y, order=2)
        assert d.b_tt is not None and d.b_tx is not None and d.b_xx is not None
        b = float(d.b)
        bx = d.b_x
        bdot = float(d.b_t + bx @ ydot)
        drift = float(d.b_tt + 2.0 * d.b_tx @ ydot + ydot @ d.b_xx @ ydot + bx @ f)
        beta = (
            -drift
            - (self.k1 + self.k2) * bdot
            - self.k1 * self.k2 * b
            + wbar * float(np.abs(bx).sum())
        )
        return bx @ g, beta, b

    # -- the filter ---------------------------------------------------------------------------
    def filter(self, action: Any) -> ShieldDecision:
        """Filter one policy action at the current state (does not step the env)."""
        t_start = time.perf_counter()
        a_pol = self._check_action(action)
        base = self._base
        u_ref = np.asarray(base.action_to_input(a_pol), dtype=np.float64)
        a_row, beta0, b = self.row()
        self._context()
        self._step_lo, self._step_hi = self._input_box()
        scale = max(float(np.abs(a_row).max()), 1e-12)
        a_s = a_row / scale
        res = self.solver.solve(u_ref, a_s, beta0 / scale, self._step_lo, self._step_hi)
        u, status, slack = res.u, res.status, res.slack
        nu, rounds, verified, margin = 0.0, 0, True, math.inf
        if self.verify and self._may_violate(b, u):
            u, status, slack, nu, rounds, verified, margin = self._verified_input(
                u_ref, a_s, beta0, scale, res
            )
        u = np.minimum(np.maximum(u, self._step_lo), self._step_hi)  # rounding only
        a_exec = np.asarray(base.input_to_action(u), dtype=np.float64)
        a_exec = np.minimum(np.maximum(a_exec, -1.0), 1.0)
        diff = a_exec - a_pol
        corr = math.sqrt(float(diff @ diff))
        decision = ShieldDecision(
            policy_action=a_pol,
            executed_action=a_exec,
            u_policy=u_ref,
            u_executed=u,
            intervened=corr > 1e-9,
            correction_norm=corr,
            b=b,
            slack=float(slack * scale),
            status=status,
            verified=verified,
            verified_margin=float(margin),
            tightening=float(nu),
            rounds=rounds,
            backend=res.backend,
            solve_time=time.perf_counter() - t_start,
        )
        st = self.stats
        st["steps"] += 1
        st["interventions"] += decision.intervened
        st["relaxed"] += status == "relaxed"
        st["unverified"] += not verified
        self.timing["filter_s"] += decision.solve_time
        self.timing["env_steps"] += 1
        self.last_decision = decision
        return decision

    def _verified_input(
        self, u_ref: FloatArray, a_s: FloatArray, beta0: float, scale: float, res: QPResult
    ) -> tuple[FloatArray, str, float, float, int, bool, float]:
        """Search the candidates (docs/theory.md §7.8) for one that verifies."""
        best: tuple[float, FloatArray, str, float, float] | None = None
        nu, rounds = 0.0, 0
        while True:
            margin = self._verify_refined(res.u)
            if best is None or margin > best[0]:
                best = (margin, res.u, res.status, res.slack, nu)
            if margin >= 0.0:
                return res.u, res.status, res.slack, nu, rounds, True, margin
            stuck = res.status == "relaxed" or not math.isfinite(margin)
            if rounds >= self.max_tightening or stuck:
                break
            rounds += 1
            nu += max(2.0 * (-margin) / self.dt, 1e-3 * (1.0 + abs(beta0)))
            res = self.solver.solve(
                u_ref, a_s, (beta0 + nu) / scale, self._step_lo, self._step_hi
            )
        u_bk = self._backup_input()
        u_last = best[1]
        for theta in (0.25, 0.5, 0.75, 1.0):
            u = (1.0 - theta) * u_last + theta * u_bk
            margin = self._verify_refined(u)
            if margin > best[0]:
                best = (margin, u, "backup", 0.0, nu)
            if margin >= 0.0:
                return u, "backup", 0.0, nu, rounds, True, margin
        if best[0] > -math.inf:
            # nothing verified: the largest certified lower bound of b (flagged)
            margin, u, status, slack, nu = best
            return u, status, slack, nu, rounds, False, margin
        # every bound is -inf (nothing is certified at all, e.g. a tube too thin for the
        # period): the backup input (theta = 1, u = u_bk exactly), never the policy's action
        return u, "backup", 0.0, nu, rounds, False, margin

    def _backup_input(self) -> FloatArray:
        """Input that steers the output towards the tube centre (clipped to the box)."""
        assert self._tube is not None
        base = self._base
        t = float(base.shield_time())
        y, ydot = base.shield_output()
        f, g = base.shield_dynamics()
        c, r, cd, _, cdd, _ = self._tube.center_radius(t, order=2)
        if self.relative_degree == 1:
            # the viability theorem's law (sttcbf_gym.viability.backup_velocity)
            c_end, r_end = self._tube.center_radius(t + self.dt, order=0)[:2]
            target = backup_velocity(
                c, r, c_end, r_end, np.asarray(y, dtype=np.float64), self.dt,
                self.velocity_authority,
            )  # fmt: skip
        else:
            assert ydot is not None
            wn = min(3.0, 0.3 / self.dt)
            target = cdd - wn * wn * (np.asarray(y) - c) - 2.0 * wn * (np.asarray(ydot) - cd)
        u = np.linalg.lstsq(g, target - f, rcond=None)[0]
        # scale rather than clip, so the output still moves towards the centre
        mid = 0.5 * (self.lo + self.hi)
        half = 0.5 * (self.hi - self.lo)
        excess = float(np.max(np.abs(u - mid) / half))
        if excess > 1.0:
            u = mid + (u - mid) / excess
        return np.minimum(np.maximum(u, self._step_lo), self._step_hi)

    def _input_box(self) -> tuple[FloatArray, FloatArray]:
        """The input box of this step: the physical bounds; for relative degree 2 also
        |e_i_dot| <= max_error_rate at the end of the period; and, if the environment
        declares ``input_rate_limit``, |u - u_previous| <= that limit.

        A double integrator may build up speed relative to the tube while b sits at its
        margin; the curvature term y_dot^T b_xx y_dot of the HO-CBF row then outgrows the
        input bounds and the row becomes infeasible. Bounding the normalized error rate keeps
        that term below what the inputs can compensate (heuristic; docs/theory.md §7.10).
        """
        lo, hi = self._error_rate_box()
        limit = self._rate_limit
        if limit is None or self._u_prev is None:
            return lo, hi
        # the environment's disturbance bound holds only for commands that change slowly
        r_lo = np.maximum(self._u_prev - limit, self.lo)
        r_hi = np.minimum(self._u_prev + limit, self.hi)
        lo2, hi2 = np.maximum(lo, r_lo), np.minimum(hi, r_hi)
        empty = lo2 > hi2
        if np.any(empty):  # the rate limit wins: the nearest point of its box
            near = np.clip(0.5 * (lo + hi), r_lo, r_hi)
            lo2 = np.where(empty, near, lo2)
            hi2 = np.where(empty, near, hi2)
        return lo2, hi2

    def _error_rate_box(self) -> tuple[FloatArray, FloatArray]:
        if self.relative_degree == 1 or self.max_error_rate == 0.0:
            return self.lo, self.hi
        assert self._tube is not None
        base = self._base
        t = self._ctx_t
        y, ydot = base.shield_output()
        f, g = base.shield_dynamics()
        if not (g.shape[0] == g.shape[1] and np.allclose(g, np.diag(np.diag(g)))):
            return self.lo, self.hi
        _, r, cd, rd, _, _ = self._tube.center_radius(t + self.dt, order=1)
        c0, r0 = self._tube.center_radius(t, order=0)[:2]
        e = (np.asarray(y) - c0) / r0
        rate = self.max_error_rate
        if rate is None:  # from |b_x| u ~ u / r against (2 a2 + a1 L^2) e_dot^2
            umin = float(np.min(self._umax))
            rate = 0.5 * math.sqrt(umin / (float(r.min()) * self._H))
        gd = np.diag(g)
        centre_speed = cd + e * rd
        lo_acc = (centre_speed - rate * r - np.asarray(ydot)) / self.dt - f
        hi_acc = (centre_speed + rate * r - np.asarray(ydot)) / self.dt - f
        u1, u2 = lo_acc / gd, hi_acc / gd
        lo = np.maximum(self.lo, np.minimum(u1, u2))
        hi = np.minimum(self.hi, np.maximum(u1, u2))
        empty = lo > hi
        if np.any(empty):
            # already too fast: brake as hard as the bounds allow (the box collapses there)
            brake = np.clip(0.5 * (u1 + u2), self.lo, self.hi)
            lo = np.where(empty, brake, lo)
            hi = np.where(empty, brake, hi)
        return lo, hi

    # -- sampled-data verification ------------------------------------------------------------
    def _disturbance_shift(self, taus: FloatArray) -> FloatArray:
        wbar = float(self._base.disturbance_bound)
        if self.relative_degree == 1:
            return wbar * taus
        return 0.5 * wbar * taus * taus

    def _context(self) -> None:
        """Tube bounds on the coming period (B-spline convex hull), shared by the checks."""
        t = float(self._base.shield_time())
        sl = self._tables.spans(t, t + self.dt)
        self._ctx_t = t
        self._ctx_R = self._span_R[sl].max(axis=0)
        self._ctx_Q = self._span_Q[sl].max(axis=0)
        self._ctx_rlo = self._span_rlo[sl].min(axis=0)

    def _may_violate(self, b: float, u: FloatArray) -> bool:
        """False when the held input u cannot bring b below b_margin within one period.

        First-order worst-case drop L max_i (V_i + 2 R_i) dt / r_min_i (docs/theory.md (7.8));
        the fallback speed bound assumes f = 0 and g constant over the period.
        """
        base = self._base
        wbar = float(base.disturbance_bound)
        speed = self._speed_fn
        if speed is not None and self.relative_degree == 1:
            V = np.asarray(speed(u), dtype=np.float64) + wbar
        else:
            _, g = base.shield_dynamics()
            push = np.abs(g) @ self._umax + wbar
            if self.relative_degree == 1:
                V = push
            else:
                _, ydot = base.shield_output()
                V = np.abs(ydot) + push * self.dt
        gdot = np.abs(self._ctx_gdot)
        n = self.n
        R = np.minimum(np.maximum(gdot[:n], gdot[n:]) + self._ctx_Q * self.dt, self._ctx_R)
        drop = self._L * float(np.max((V + 2.0 * R) * self.dt / self._ctx_rlo))
        return b - drop < self.b_margin

    def _verify(self, u: FloatArray, level: int = 0) -> float:
        """Worst-case lower bound of b over the period minus the requirements (>= 0: safe).

        The margin (7.7) of docs/theory.md §7.2-7.5. ``level`` k uses ``n_verify * 4**k``
        sub-intervals; the bounds are per sub-interval.
        """
        assert self._tube is not None
        base = self._base
        t = self._ctx_t
        taus = self._taus_levels[level]
        y_nom, V = base.shield_predict(u, taus)
        accel = self._accel_fn
        gam = self._tube.values(t + taus)
        n = self.n
        lo, hi = gam[:, :n], gam[:, n:]
        r = 0.5 * (hi - lo)
        e = (y_nom - 0.5 * (hi + lo)) / r
        B = barrier_of_error(e, self.a1, self.a2)[0]
        R = self._ctx_R
        dtau = self.dt / (taus.size - 1)
        # lower bound of r_i on each sub-interval, and the e-speed bound E there ((7.2), (7.3))
        r_min, denom = verification_radii(r, R, self._ctx_rlo, dtau)
        if np.any(denom <= 0.0):
            return -math.inf
        abs_e = np.abs(e)
        e_hat = np.maximum(abs_e[:-1], abs_e[1:])
        E = (np.asarray(V, dtype=np.float64) + R * (1.0 + e_hat)) / denom  # (J, n)
        Emax = E.max(axis=1)
        if accel is None:
            between = self._L * Emax * 0.5 * dtau
        else:
            A = np.asarray(accel(u), dtype=np.float64)
            Q = self._ctx_Q
            Ed = (A + Q * (1.0 + e_hat + 0.5 * dtau * E) + 2.0 * E * R) / r_min
            between = (self._H * Emax * Emax + self._L * Ed.max(axis=1)) * (dtau * dtau / 8.0)
        dist = self._L * (self._disturbance_shift(taus[1:])[:, None] / r_min).max(axis=1)
        lower = np.minimum(B[:-1], B[1:]) - between - dist
        end = B[-1] - dist[-1] - self.b_margin
        return float(min(lower.min(), end))

    def _verify_refined(self, u: FloatArray) -> float:
        """:meth:`_verify` at increasing resolution until it passes (narrow tubes need it)."""
        margin = -math.inf
        for level in range(len(self._taus_levels)):
            margin = max(margin, self._verify(u, level))
            if margin >= 0.0 or (margin == -math.inf and level > 0):
                break
        return margin
