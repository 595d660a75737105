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
the plant's nominal prediction and motion bounds (:mod:`sttcbf_gym.plant`), the tube's
convex-hull bounds on the period, the Lipschitz constant L = sup |phi'| and the curvature
constant H = sup |phi''| + a1 L^2 of b in the normalized error, and the disturbance shift, a
lower bound of b on every sub-interval under every admissible disturbance is computed (refined
x4, x16, x64 where it fails). A step is accepted when the bound is >= 0 throughout and
>= ``b_margin`` at the end of the period; then y(t) stays in the tube for ALL t of the period
(Theorem 7.1 of docs/theory.md). The check is skipped when a first-order worst-case drop
cannot reach ``b_margin`` (§7.7).

Candidates, in order (§7.8): the QP solution; the QP with the row tightened by nu; blends
towards a backup input (relative degree 1: the straight line that ends at the normalized
error (1 - k dt) e of the tube at t + dt, docs/theory.md §10; relative degree 2: for the
double integrator without an input-rate limit the braking backup of §10.6, whose steps must
also end in the braking set K (Theorem V2, checked at reset: braking_kappa, braking_width,
braking_start); otherwise a PD law on y - c). The first verified one is executed. Relative
degree 2 without the braking certificate also bounds the normalized error rate at the end of
each period through the input box (a heuristic, §7.10).

All of this is the shield core (:mod:`sttcbf_gym.shield_core`, compiled), which this wrapper
runs on one row and :class:`~sttcbf_gym.shields.BatchedSTTCBFShield` on N rows.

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
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from math import isfinite
from time import perf_counter
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import shield_core as core
from sttcbf_gym.barrier import STTBarrier, phi_prime_sup, phi_second_sup, validate_parameters
from sttcbf_gym.plant import Plant
from sttcbf_gym.protocol import check_protocol
from sttcbf_gym.qp import RowBoxSolver, make_backend
from sttcbf_gym.row_filter import STATUS_NAMES, FilterOptions, RowFilter
from sttcbf_gym.shield_core import (
    I_MODE,
    MODE_FILTER,
    O_B,
    O_MARGIN,
    O_NU,
    O_ROUNDS,
    O_SLACK,
    OI_STATUS,
    OI_VERIFIED,
    R_HASPREV,
    R_K1,
    R_T,
    RELAXED,
)
from sttcbf_gym.shields.wrapper_order import check_action_path
from sttcbf_gym.tube import Tube
from sttcbf_gym.viability import (
    UnverifiedStepError,
    UnverifiedStepWarning,
    ViabilityError,
    ViabilityReport,
    cached_braking_check,
    cached_check,
    check_max_b,
    check_start,
    check_start_braking,
    check_start_rd2,
)

#: what the shield does when no candidate verifies (module docstring)
ON_UNVERIFIED = ("raise", "terminate", "warn")
#: tubes kept packed for the core (the current one and those of recent episodes)
TUBE_POOL = 32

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
    ramp_box: bool = True,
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
    if not isinstance(ramp_box, (bool, np.bool_)):
        raise ValueError(f"ramp_box must be True or False, got {ramp_box!r}")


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

    @classmethod
    def of_values(cls, *values: Any) -> ShieldDecision:
        """The decision of these field values, in field order (what the generated
        ``__init__`` does without its per-field frozen ``__setattr__``: a step makes one)."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "__dict__", _decision_state(*values))
        return obj

    def as_info(self) -> dict[str, Any]:
        """Every field but ``solve_time``, in field order (a frozen instance's ``__dict__``
        holds exactly its fields in that order, so a copy is the cheapest way to list them)."""
        info = self.__dict__.copy()
        del info["solve_time"]
        return info


_DECISION_FIELDS = tuple(f.name for f in fields(ShieldDecision))


def _state_builder(names: tuple[str, ...]) -> Callable[..., dict[str, Any]]:
    """``f(*values) -> {name: value}`` for these field names, compiled as one dict display (as
    dataclasses compile ``__init__``): a step builds one, and a display is several times
    faster than filling a dict by a loop or ``zip``."""
    if not all(n.isidentifier() for n in names):
        raise ValueError(f"field names must be identifiers, got {names}")
    code = f"lambda {', '.join(names)}: {{{', '.join(f'{n!r}: {n}' for n in names)}}}"
    return eval(code, {})  # type: ignore[no-any-return]  # (names checked above)


_decision_state = _state_builder(_DECISION_FIELDS)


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
        ramp_box: relative degree 2, the shipped double integrator with an input-rate limit
            (the UAV payload): also keep, through the input box, the worst-case end state
            from which the ramp to full braking stays in the inner box of {b >= b_margin}
            (docs/theory.md §7.11; a heuristic that makes verifiable inputs likelier).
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
        ramp_box: bool = True,
        allow_wrappers: Sequence[type] = (),
        on_unverified: str = "terminate",
        viability: bool = True,
    ) -> None:
        # recorded so that env.spec (gym.make(env.spec), the env checkers) recreates the shield
        gym.utils.RecordConstructorArgs.__init__(
            self, alpha=alpha, k1=k1, k2=k2, K=K, backend=backend, rho=rho, a1=a1, a2=a2,
            verify=verify, n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            correction_penalty=correction_penalty, max_error_rate=max_error_rate,
            ramp_box=ramp_box, allow_wrappers=allow_wrappers, on_unverified=on_unverified,
            viability=viability,
        )  # fmt: skip
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        check_protocol(base)
        check_action_path(type(self).__name__, env, allow_wrappers)
        self._base = base
        self._action_shape = self.action_space.shape
        self.plant: Plant = base.plant
        self.relative_degree = self.plant.relative_degree
        dt = float(base.control_period)
        validate_shield_options(
            alpha=alpha, k1=k1, k2=k2, rho=rho, dt=dt, relative_degree=self.relative_degree,
            n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            correction_penalty=correction_penalty, max_error_rate=max_error_rate,
            on_unverified=on_unverified, ramp_box=ramp_box,
        )
        self.options = FilterOptions.of_env(
            base, alpha=alpha, k1=k1, k2=k2, a1=a1, a2=a2, rho=rho, verify=verify,
            n_verify=n_verify, b_margin=b_margin, max_tightening=max_tightening,
            max_error_rate=max_error_rate, ramp_box=ramp_box,
        )  # fmt: skip
        self._set_parameters(backend, K, dt)
        self.correction_penalty = float(correction_penalty)
        self._u_prev: FloatArray | None = None
        self._tube: Tube | None = None
        self._pool: list[Tube] = []
        self._pool_used: list[int] = []
        self._pool_clock = 0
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
        self.viability_report: ViabilityReport | None = None
        self._episode_flagged = False
        self._ended_unverified = False
        tube0 = getattr(base, "tube", None)
        if self.viability and tube0 is not None:
            check_max_b(self.a1, self.a2, tube0.n, self.b_margin)

    def _set_parameters(self, backend: str, K: NDArray[np.float64] | None, dt: float) -> None:
        """The shield's attributes, the QP back-end and the core's row filter."""
        base, o = self._base, self.options
        m = self.plant.m
        self.a1, self.a2, self.alpha, self.k2 = o.a1, o.a2, o.alpha, o.k2
        self.k1_default = self.k1 = o.k1
        self.rho, self.verify, self.n_verify = o.rho, o.verify, o.n_verify
        self.b_margin = o.b_margin
        self.max_tightening, self.max_error_rate, self.dt = o.max_tightening, o.max_error_rate, dt
        self.K = np.eye(m) if K is None else np.asarray(K, dtype=np.float64)
        self.lo = np.asarray(base.input_lower, dtype=np.float64).copy()
        self.hi = np.asarray(base.input_upper, dtype=np.float64).copy()
        # validates K, the box and the name; the exact solver of the core needs K diagonal
        self.solver: RowBoxSolver = make_backend(backend, self.K, self.rho, lo=self.lo, hi=self.hi)
        self.backend = backend
        self._fast = backend == "fast"
        self._L = phi_prime_sup(self.a2)
        # sup |phi''| + a1 L^2 bounds the curvature of B along a curve (docs/theory.md §2.6)
        self._H = phi_second_sup(self.a2) + self.a1 * self._L**2
        limit = getattr(base, "input_rate_limit", None)
        self._rate_limit = None if limit is None else np.asarray(limit, dtype=np.float64)
        self.velocity_authority = self.plant.velocity_authority
        self._rf = RowFilter(
            self.plant, o, dt=dt, w_bar=float(base.disturbance_bound), lo=self.lo, hi=self.hi,
            k_diag=np.diag(self.K), rate_limit=self._rate_limit, n_rows=1,
        )  # fmt: skip
        #: the ramp box's radius (docs/theory.md §7.11), None where it is off
        self.ramp_radius: float | None = self._rf.ramp_radius
        self._bind_row()

    # -- tube bookkeeping ---------------------------------------------------------------------
    def _sync_tube(self) -> None:
        tube = self._base.tube
        if tube is None:
            raise RuntimeError("the environment has no tube yet: call reset() first")
        if tube is self._tube:
            return
        validate_parameters(self.a1, self.a2, tube.n)
        if tube.n != self.plant.n:
            raise ValueError(f"the tube has n = {tube.n} but the plant's output has n = "
                             f"{self.plant.n}")  # fmt: skip
        self._tube = tube
        self.n = tube.n
        self.barrier = STTBarrier(tube, self.a1, self.a2)
        self._rf.slot[0] = self._pool_slot(tube)

    def _pool_slot(self, tube: Tube) -> int:
        """The core's slot of ``tube``: the tubes of the last episodes stay packed (an env
        that draws its tube from a cache switches tubes at most resets, and packing one
        costs milliseconds); the least recently used slot is refilled when the pool is full."""
        pool, used = self._pool, self._pool_used
        self._pool_clock += 1
        for s, known in enumerate(pool):
            if known is tube:
                used[s] = self._pool_clock
                return s
        if len(pool) < TUBE_POOL:
            pool.append(tube)
            used.append(self._pool_clock)
            s = len(pool) - 1
        else:
            s = min(range(len(pool)), key=used.__getitem__)
            pool[s], used[s] = tube, self._pool_clock
        self._rf.set_tubes(pool)
        self._entry_args = self._rf.entry_args()
        return s

    def _output(self) -> tuple[float, FloatArray, FloatArray]:
        """(t, y, y_dot) of the plant now (y_dot is zero at relative degree 1)."""
        x, p = self._base.shield_state()
        y, ydot = np.zeros(self.plant.n), np.zeros(self.plant.n)
        # (copies: the env's rows may be read-only views)
        self.plant.output(np.array(x, dtype=np.float64), np.array(p, dtype=np.float64),
                          y, ydot)  # fmt: skip
        return float(self._base.shield_time()), y, ydot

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
            t, y, ydot = self._output()
            assert self.barrier is not None
            d = self.barrier.derivatives(t, y, order=1)
            b0, bdot0 = float(d.b), float(d.b_t + d.b_x @ ydot)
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
        tube = self._tube
        check_max_b(self.a1, self.a2, tube.n, self.b_margin)
        t, y, ydot = self._output()
        start = check_start(float(self.barrier.value(t, y)), self.b_margin)
        if not start.holds:
            raise ViabilityError(
                f"start: {start.describe()}: the start is not in C(0) with room b_margin "
                f"(x0 = {y.tolist()}; use an x0-aware tube or another start)"
            )
        w_bar = float(self._base.disturbance_bound)
        if self.relative_degree == 2:
            g = self._input_matrix()
            if g.shape[0] == g.shape[1] and np.allclose(g, np.diag(np.diag(g))):
                u_max = np.abs(np.diag(g)) * np.maximum(np.abs(self.lo), np.abs(self.hi))
                cond = check_start_rd2(tube, y, ydot, u_max=u_max, w_bar=w_bar, a1=self.a1,
                                       a2=self.a2)  # fmt: skip
                if not cond.holds:
                    raise ViabilityError(f"relative degree 2 start: {cond.describe()}")
            self._check_braking(y, ydot, w_bar)
            self._check_first_period()
            return
        if self.velocity_authority is None or not self.verify:
            self.viability_report = None  # the plant declares no authority: not checked
            return
        # per tube, kept in tube.info (an env that synthesized it may have checked it)
        report = cached_check(
            tube, self.a1, self.a2, v_auth=self.velocity_authority, w_bar=w_bar, dt=self.dt,
            b_margin=self.b_margin, n_verify=self.n_verify, accel_bound=True,
        )  # fmt: skip
        self.viability_report = report
        report.raise_if_failed("reset")

    def _check_braking(self, y: FloatArray, ydot: FloatArray, w_bar: float) -> None:
        """Relative degree 2 with the braking certificate (docs/theory.md §10.6, Theorem V2):
        the tube's conditions (per tube, cached) and the start in the braking set K(0)."""
        rho = self._rf.braking_rho
        if rho is None:
            return
        assert self._tube is not None
        report = cached_braking_check(self._tube, rho=rho, lo=self.lo, hi=self.hi, w_bar=w_bar,
                                      dt=self.dt)  # fmt: skip
        self.viability_report = report
        report.raise_if_failed("reset (relative degree 2)")
        cond = check_start_braking(self._tube, y, ydot, rho=rho, lo=self.lo, hi=self.hi,
                                   w_bar=w_bar)  # fmt: skip
        if not cond.holds:
            raise ViabilityError(f"relative degree 2 start: {cond.describe()}")

    def _check_first_period(self) -> None:
        """Relative degree 2: some input must verify the first period from the start (a
        mass at rest where the tube starts at full speed cannot follow it: no sufficient
        condition is proven for degree 2, docs/theory.md §10.6, so this one is checked)."""
        if not self.verify:
            return
        self._load_row(np.zeros(self.plant.m))
        self._rf.run()
        if not self._rf.outi[0, core.OI_VERIFIED]:
            _, y, ydot = self._output()
            raise ViabilityError(
                f"relative degree 2 start: no input verifies the first period from x0 = "
                f"{y.tolist()}, v0 = {ydot.tolist()} (best certified bound "
                f"{float(self._rf.outf[0, core.O_MARGIN]):.4g} < 0): the tube moves away "
                "faster than the inputs can follow; start inside the tube with a matching "
                "velocity, or use a tube that starts slower"
            )

    def _input_matrix(self) -> FloatArray:
        """g(x) of the plant now."""
        x, p = self._base.shield_state()
        f, g = np.zeros(self.plant.n), np.zeros((self.plant.n, self.plant.m))
        self.plant.dynamics(np.array(x, dtype=np.float64), np.array(p, dtype=np.float64),
                            f, g)  # fmt: skip
        return g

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

    # -- the filter ---------------------------------------------------------------------------
    def _check_action(self, action: Any) -> tuple[FloatArray, list[float]]:
        """The action as float64 (validated) and its components."""
        shape = self._action_shape
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be numeric with shape {shape}: {exc}") from None
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape}, got {a.shape}")
        flat = a.tolist() if a.ndim == 1 else a.ravel().tolist()
        # a finite sum has finite terms (one C loop); otherwise check each (a finite action
        # whose sum overflows is valid)
        if not isfinite(sum(flat)) and not all(map(isfinite, flat)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return a, flat

    def _bind_row(self) -> None:
        """Views of row 0 of the core's arrays (allocated once by the row filter), so that a
        step writes its inputs and reads its outputs without indexing afresh."""
        rf = self._rf
        self._x0, self._p0, self._rowf0 = rf.X[0], rf.P[0], rf.rowf[0]
        self._ur0, self._up0, self._u0 = rf.UR[0], rf.UP[0], rf.U[0, 0]
        self._outf0, self._outi0 = rf.outf[0], rf.outi[0]
        self._ci, self._entry = rf.ci, self.plant.entry

    def __setstate__(self, state: dict[str, Any]) -> None:
        # copied views would no longer be the core's arrays: bind them again
        self.__dict__.update(state)
        self._bind_row()

    def _load_row(self, u_ref: FloatArray) -> None:
        """The core's inputs for the current state (one row; ``[...] =`` is numpy's
        cheapest copy into an existing array)."""
        base = self._base
        if base.tube is not self._tube or self._tube is None:
            self._sync_tube()  # (raises when the env has no tube yet)
        x, p = base.shield_state()
        self._x0[...] = x
        if p.size:
            self._p0[...] = p
        rowf = self._rowf0
        rowf[R_T] = base.shield_time()
        rowf[R_K1] = self.k1
        if self._u_prev is None:
            rowf[R_HASPREV] = 0.0
        else:
            rowf[R_HASPREV] = 1.0
            self._up0[...] = self._u_prev
        self._ur0[...] = u_ref

    def filter(self, action: Any) -> ShieldDecision:
        """Filter one policy action at the current state (does not step the env)."""
        t_start = perf_counter()
        a_pol, pol_list = self._check_action(action)
        base = self._base
        u_ref = np.asarray(base.action_to_input(a_pol), dtype=np.float64)
        self._load_row(u_ref)
        if self._fast:
            self._ci[I_MODE] = MODE_FILTER
            self._entry(*self._entry_args)
        else:
            self._run_backend(u_ref)
        u = self._u0.copy()
        out, outi = self._outf0.tolist(), self._outi0.tolist()
        code, verified = outi[OI_STATUS], outi[OI_VERIFIED] != 0
        a_exec = np.asarray(base.input_to_action(u), dtype=np.float64)
        exec_list = a_exec.tolist() if a_exec.ndim == 1 else a_exec.ravel().tolist()
        if min(exec_list) < -1.0 or max(exec_list) > 1.0:  # rounding only
            np.clip(a_exec, -1.0, 1.0, out=a_exec)
            exec_list = a_exec.ravel().tolist()
        corr = math.dist(exec_list, pol_list)
        intervened = corr > 1e-9
        decision = ShieldDecision.of_values(
            a_pol, a_exec, u_ref, u, intervened, corr, out[O_B], out[O_SLACK],
            STATUS_NAMES[code], verified, out[O_MARGIN], out[O_NU], int(out[O_ROUNDS]),
            self.backend, perf_counter() - t_start,
        )  # fmt: skip
        st = self.stats
        st["steps"] += 1
        if intervened:
            st["interventions"] += 1
        if code == RELAXED:
            st["relaxed"] += 1
        if not verified:
            st["unverified"] += 1
        timing = self.timing
        timing["filter_s"] += decision.solve_time
        timing["env_steps"] += 1
        self.last_decision = decision
        return decision

    def _run_backend(self, u_ref: FloatArray) -> None:
        """A named QP back-end: it solves the QP of eq. (8) with the full K; if its solution
        does not verify, the core's candidate search (exact solver, K's diagonal) decides."""
        rf = self._rf
        rf.run(mode=core.MODE_ROW)
        a, lo, hi = rf.U[0, 0].copy(), rf.U[0, 1].copy(), rf.U[0, 2].copy()
        beta0, b = float(rf.outf[0, core.O_BETA]), float(rf.outf[0, core.O_B])
        scale = max(float(np.abs(a).max()), 1e-12)
        res = self.solver.solve(u_ref, a / scale, beta0 / scale, lo, hi)
        margin = math.inf
        if self.verify:
            rf.UR[0] = res.u
            rf.run(mode=core.MODE_VERIFY)
            rf.UR[0] = u_ref
            margin = float(rf.outf[0, core.O_MARGIN])
            if margin < 0.0:
                rf.run()
                return
        rf.U[0, 0] = np.clip(res.u, lo, hi)
        rf.outf[0, [core.O_B, core.O_SLACK, core.O_MARGIN, core.O_NU, core.O_ROUNDS]] = (
            b, res.slack * scale, margin, 0.0, 0.0)  # fmt: skip
        rf.outi[0] = (core.RELAXED if res.status == "relaxed" else core.OPTIMAL, 1)

    # -- inspection (tests, diagnostics) ------------------------------------------------------
    def row(self) -> tuple[FloatArray, float, float]:
        """The CBF row (a, beta) with nu = 0 and b, at the current state (docs/theory.md §4)."""
        self._load_row(np.zeros(self.plant.m))
        self._rf.run(mode=core.MODE_ROW)
        out = self._rf.outf[0]
        return self._rf.U[0, 0].copy(), float(out[core.O_BETA]), float(out[core.O_B])

    def backup_input(self) -> FloatArray:
        """The backup input at the current state, in this step's input box (§7.8, §10)."""
        self._load_row(np.zeros(self.plant.m))
        self._rf.run(mode=core.MODE_BACKUP)
        return self._rf.U[0, 0].copy()

    def verify_input(self, u: ArrayLike) -> float:
        """The certified margin of holding the physical input u over the coming period
        (>= 0: b stays >= 0 throughout and ends >= b_margin under every admissible
        disturbance; docs/theory.md §7)."""
        uu = np.asarray(u, dtype=np.float64).reshape(-1)
        if uu.shape != (self.plant.m,) or not np.isfinite(uu).all():
            raise ValueError(f"u must be {self.plant.m} finite numbers, got {uu.tolist()}")
        self._load_row(uu)
        self._rf.run(mode=core.MODE_VERIFY)
        return float(self._rf.outf[0, core.O_MARGIN])
