"""Viability of the sampled-data shield: when the backup input always verifies.

The sampled-data shield (:mod:`sttcbf_gym.shields.stt_cbf`) executes an input only if its
verification bound certifies b >= 0 over the whole control period and b >= ``b_margin`` at
its end. This module holds what makes that *always* possible for relative degree 1 (proof:
``docs/theory.md``, section "Viability of the sampled-data shield"):

* :func:`backup_velocity`, the backup law: from the normalized error e at t_k it moves
  the output on the straight line that ends, at t_k + dt, at the normalized error
  (1 - k dt) e of the tube *at t_k + dt* (secant feedforward of the tube plus a feedback
  on e, with the gain k lowered until the velocity lies in the plant's authority ball);
* :func:`check_viability`, the conditions of the theorem, evaluated per control period on
  the actual tube (its per-span convex-hull bounds and its values at the verification's
  finest sub-samples); each failure names the inequality, the time and the deficit;
* :func:`synthesis_bounds`, the minimum half-width and the rate bound a tube needs for the
  conditions to hold on every period, given the plant (used as synthesis constraints);
* :func:`check_start` for b(0, x0) >= ``b_margin`` and, at relative degree 2,
  :func:`check_start_rd2`, a braking condition on the initial velocity relative to the tube.

Nothing here knows of Gymnasium: the plant enters only through numbers (the velocity
authority v_auth, the disturbance bound w_bar, the control period dt).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.barrier import (
    barrier_of_error,
    inner_box_radius,
    phi_inverse,
    phi_prime_sup,
    phi_second_sup,
    validate_parameters,
)
from sttcbf_gym.braking import braking_kappa, braking_slack, width_need
from sttcbf_gym.plant import Plant
from sttcbf_gym.shield_core import backup_gain, backup_velocity_row
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube

__all__ = [
    "DEFAULT_B_MARGIN",
    "DEFAULT_N_VERIFY",
    "SpanTables",
    "TubeNotViableError",
    "UnverifiedStepError",
    "UnverifiedStepWarning",
    "ViabilityCondition",
    "ViabilityError",
    "ViabilityReport",
    "backup_gain",
    "backup_velocity",
    "braking_radius",
    "braking_synthesis_bounds",
    "cached_braking_check",
    "cached_check",
    "check_braking",
    "check_max_b",
    "check_start",
    "check_start_braking",
    "check_start_rd2",
    "check_viability",
    "error_bound",
    "finest_subintervals",
    "start_barrier",
    "synthesis_bounds",
    "synthesize_viable_tube",
    "verification_radii",
    "viability_key",
]

FloatArray = NDArray[np.float64]


#: the shield's defaults (:class:`~sttcbf_gym.shields.STTCBFShield`), used where an
#: environment synthesizes a tube before any shield exists
DEFAULT_B_MARGIN = 0.02
DEFAULT_N_VERIFY = 4


class ViabilityError(ValueError):
    """A condition of the viability theorem fails: the shield cannot guarantee every step."""


class TubeNotViableError(InfeasibleSpecError, ViabilityError):
    """A synthesized tube fails the viability check (an environment treats it as no tube)."""


class UnverifiedStepError(RuntimeError):
    """No candidate input verified (``on_unverified="raise"``): the guarantee is lost."""


class UnverifiedStepWarning(RuntimeWarning):
    """No candidate input verified (``on_unverified="warn"``); the backup input was executed."""


# --------------------------------------------------------------------------------------------
# tube bounds per span (the verification's convex-hull bounds; one home for both shields)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpanTables:
    """Per knot span and axis: sup max(|gL_dot|, |gU_dot|) (``rate``, it bounds |c_dot| and
    |r_dot|), the same for second derivatives (``accel``), and the smallest control-point
    half-width (``r_low``, a lower bound of r on the span: B-spline convex hull)."""

    rate: FloatArray
    accel: FloatArray
    r_low: FloatArray
    starts: list[float]
    r_high: FloatArray | None = None  # largest control-point half-width (an upper bound of r)

    @classmethod
    def of(cls, tube: Tube) -> SpanTables:
        n, K = tube.n, tube.n_spans
        bounds = tube.span_bounds()
        rate, accel = bounds["rate"], bounds["accel"]
        half = 0.5 * (tube.coef[:, n:] - tube.coef[:, :n])
        r_low = np.stack([half[s : s + 4].min(axis=0) for s in range(K)])
        r_high = np.stack([half[s : s + 4].max(axis=0) for s in range(K)])
        return cls(
            np.maximum(rate[:, :n], rate[:, n:]),
            np.maximum(accel[:, :n], accel[:, n:]),
            r_low,
            tube.knots[3 : 3 + K].tolist(),
            r_high,
        )

    def spans(self, t0: float, t1: float) -> slice:
        """The spans that [t0, t1] touches."""
        s0 = max(0, bisect_right(self.starts, t0) - 1)
        s1 = max(s0, bisect_right(self.starts, t1) - 1)
        return slice(s0, s1 + 1)

    def accel_sup(self) -> FloatArray:
        """The whole tube's max |gamma_ddot| per axis (>= 0): Q of the braking certificate
        (docs/theory.md §10.6)."""
        return np.max(self.accel, axis=0, initial=0.0)

    def over(self, t0: float, t1: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(R, Q, r_low) per axis on [t0, t1]: max rate, max acceleration, min half-width."""
        sl = self.spans(t0, t1)
        return self.rate[sl].max(axis=0), self.accel[sl].max(axis=0), self.r_low[sl].min(axis=0)


# --------------------------------------------------------------------------------------------
# the backup law
# --------------------------------------------------------------------------------------------
def backup_velocity(
    c: FloatArray,
    r: FloatArray,
    c_end: FloatArray,
    r_end: FloatArray,
    y: FloatArray,
    dt: float,
    v_auth: float | None,
) -> FloatArray:
    """Output velocity of the backup input at the current state (relative degree 1).

    With e = (y - c) / r at t and the tube (c_end, r_end) at t + dt, the straight line
    y + tau v ends at c_end + (1 - k dt) e r_end:

        v = (c_end - c + e (r_end - r)) / dt  -  k e r_end,

    the secant of the tube at constant e (feedforward) plus the feedback -k e r_end. The
    gain k = min(k_b, (v_auth - |v_ff|) / |v_fb|) keeps |v|_2 <= v_auth (``None``: k = k_b).
    """
    out = np.empty(np.shape(y))
    f64 = [np.ascontiguousarray(v, dtype=np.float64) for v in (c, r, c_end, r_end, y)]
    # the shield core's compiled law (its one home; k_b = backup_gain(dt))
    backup_velocity_row(*f64, float(dt), math.nan if v_auth is None else float(v_auth), out)
    return out


# --------------------------------------------------------------------------------------------
# the conditions
# --------------------------------------------------------------------------------------------
def error_bound(a1: float, a2: float, n: int, level: float) -> float:
    """Largest |e_i| on {b >= level}: phi(e_bar) = ln(exp(a1 (1 - level)) - (n - 1)) / a1.

    (b >= level and z_j >= 0 for j != i give exp(a1 phi(e_i)) + n - 1 <= exp(a1 (1 - level)).)
    """
    x = a1 * (1.0 - level)
    if not x > math.log(n):
        raise ValueError(f"level {level} is not below the maximum of b, {1 - math.log(n) / a1}")
    target = (x + (math.log1p(-(n - 1) * math.exp(-x)) if n > 1 else 0.0)) / a1
    return phi_inverse(a2, target)[1]  # from above: the bound must not be too small


def finest_subintervals(n_verify: int) -> int:
    """Sub-intervals of the verification's finest level (the shield refines x4 three times)."""
    return n_verify * 4**3


@dataclass(frozen=True)
class ViabilityCondition:
    """One inequality of the theorem: ``margin >= 0`` means it holds (worst over periods)."""

    name: str
    inequality: str
    margin: float
    t: float | None = None  # the control instant where the margin is smallest

    @property
    def holds(self) -> bool:
        return self.margin >= 0.0

    def describe(self) -> str:
        where = "" if self.t is None else f" at t = {self.t:.6g} s"
        state = "holds" if self.holds else "fails"
        return f"{self.name} ({self.inequality}) {state}{where}: margin {self.margin:.6g}"


@dataclass(frozen=True)
class ViabilityReport:
    """The conditions of the viability theorem for one tube, plant and shield setting."""

    conditions: tuple[ViabilityCondition, ...]
    params: dict[str, float] = field(default_factory=dict)
    #: the arguments it was computed for (a1, a2, v_auth, w_bar, dt, b_margin, n_verify,
    #: accel_bound): a shield reuses a tube's report only if they are its own
    key: tuple[Any, ...] = ()

    @property
    def ok(self) -> bool:
        return all(c.holds for c in self.conditions)

    @property
    def failures(self) -> tuple[ViabilityCondition, ...]:
        return tuple(c for c in self.conditions if not c.holds)

    def message(self, context: str = "") -> str:
        """The failing inequalities, each with the time and the margin by which it fails."""
        head = f"{context}: " if context else ""
        lines = "; ".join(c.describe() for c in self.failures)
        return (
            f"{head}the shield cannot guarantee that every step verifies "
            f"(docs/theory.md §10): {lines}"
        )

    def raise_if_failed(self, context: str = "") -> None:
        """Raise :class:`ViabilityError` naming every failing inequality and its deficit."""
        if self.failures:
            raise ViabilityError(self.message(context))


def _max_b(a1: float, n: int, b_margin: float) -> ViabilityCondition:
    bmax = 1.0 - math.log(n) / a1
    return ViabilityCondition(
        "max_b", f"max b = 1 - ln(n)/a1 = {bmax:.6g} > b_margin = {b_margin:.6g}", bmax - b_margin
    )


def check_max_b(a1: float, a2: float, n: int, b_margin: float) -> None:
    """Raise ``ValueError`` for invalid barrier parameters and ``ViabilityError`` when
    max b = 1 - ln(n)/a1 does not exceed b_margin (no step could then verify)."""
    validate_parameters(a1, a2, n)
    bmax = 1.0 - math.log(n) / a1
    if not bmax > b_margin:
        raise ViabilityError(
            f"max_b: max b = 1 - ln(n)/a1 = {bmax:.6g} (a1 = {a1}, n = {n}) must exceed "
            f"b_margin = {b_margin}: no state can end a step with b >= b_margin, so no step "
            "can verify (lower b_margin or raise a1)"
        )


def check_viability(
    tube: Tube,
    a1: float,
    a2: float,
    *,
    v_auth: float,
    w_bar: float,
    dt: float,
    b_margin: float,
    n_verify: int = 4,
    accel_bound: bool = True,
) -> ViabilityReport:
    """Evaluate the relative-degree-1 viability conditions on every control period of tube.

    Args:
        tube: the tube (the periods are [k dt, (k + 1) dt], k < t_c / dt).
        a1, a2: barrier parameters.
        v_auth: the plant's velocity authority (``shield_velocity_authority``).
        w_bar: per-axis disturbance bound on y_dot.
        dt: control period.
        b_margin, n_verify: the shield's options.
        accel_bound: whether the plant declares ``shield_accel_bound`` (second-order
            bound between sub-samples) or not (first-order bound).

    Returns the :class:`ViabilityReport`; :meth:`ViabilityReport.raise_if_failed` raises.
    """
    n = tube.n
    validate_parameters(a1, a2, n)
    for name, v in (("v_auth", v_auth), ("dt", dt)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be a finite positive number, got {v!r}")
    if not (math.isfinite(w_bar) and w_bar >= 0.0):
        raise ValueError(f"w_bar must be a finite non-negative number, got {w_bar!r}")
    key = viability_key(a1, a2, v_auth, w_bar, dt, b_margin, n_verify, accel_bound)
    first = _max_b(a1, n, b_margin)
    if not first.holds:
        return ViabilityReport((first,), {"a1": a1, "b_margin": b_margin}, key)
    L = phi_prime_sup(a2)
    H = phi_second_sup(a2) + a1 * L * L
    consts = _Consts(a1, a2, n, L, H, v_auth, w_bar, dt, b_margin, n_verify, accel_bound)
    tables = SpanTables.of(tube)
    times = np.arange(max(1, round(tube.t_c / dt))) * dt
    margins = _period_margins(tube, tables, times, consts)
    conds = [first]
    for name, m in margins.items():
        j = int(np.argmin(m))
        conds.append(ViabilityCondition(name, _INEQ[name], float(m[j]), float(times[j])))
    params = {"L": L, "H": H, "e_bar": consts.e_bar, "b_max": consts.bmax, "k_b": consts.kb}
    return ViabilityReport(tuple(conds), params, key)


def viability_key(
    a1: float, a2: float, v_auth: float, w_bar: float, dt: float, b_margin: float,
    n_verify: int, accel_bound: bool,
) -> tuple[Any, ...]:  # fmt: skip
    """The arguments of :func:`check_viability` that its report depends on (besides the tube)."""
    return (float(a1), float(a2), float(v_auth), float(w_bar), float(dt), float(b_margin),
            int(n_verify), bool(accel_bound))  # fmt: skip


def cached_check(
    tube: Tube, a1: float, a2: float, *, v_auth: float, w_bar: float, dt: float,
    b_margin: float, n_verify: int, accel_bound: bool,
) -> ViabilityReport:  # fmt: skip
    """:func:`check_viability`, reusing the report kept in ``tube.info["viability"]`` when it
    was computed for the same arguments (the environment's synthesis already checked it)."""
    key = viability_key(a1, a2, v_auth, w_bar, dt, b_margin, n_verify, accel_bound)
    old = tube.info.get("viability")
    if isinstance(old, ViabilityReport) and old.key == key:
        return old
    report = check_viability(
        tube, a1, a2, v_auth=v_auth, w_bar=w_bar, dt=dt, b_margin=b_margin,
        n_verify=n_verify, accel_bound=accel_bound,
    )  # fmt: skip
    tube.info["viability"] = report
    return report


_INEQ = {
    "authority": "|v_ff|_2 <= F < v_auth: the tube's secant velocity is realizable",
    "contraction": "k_b tau r_i(t+dt) <= r_i(t+tau) and r_low_i > R_i dt / (8 n_verify)",
    "end": "k_min dt (b_max - b_margin) >= L w_bar dt / r_min_J (gain beats the disturbance)",
    "between": "min(G_j, G_j+1) >= between_j + L w_bar tau_j+1 / r_min_j on every sub-interval",
}


@dataclass(frozen=True)
class _Consts:
    a1: float
    a2: float
    n: int
    L: float
    H: float
    v_auth: float
    w_bar: float
    dt: float
    b_margin: float
    n_verify: int
    accel_bound: bool

    @property
    def bmax(self) -> float:
        return 1.0 - math.log(self.n) / self.a1

    @property
    def e_bar(self) -> float:
        return error_bound(self.a1, self.a2, self.n, self.b_margin)

    @property
    def kb(self) -> float:
        return backup_gain(self.dt)


def _period_margins(
    tube: Tube, tables: SpanTables, times: FloatArray, k: _Consts
) -> dict[str, FloatArray]:
    """Margins of the conditions on the periods [t, t + dt], t in times (docs/theory.md,
    Theorem V); arrays over the periods. Axis order: (period, sub-sample, dimension)."""
    dt, n, L = k.dt, k.n, k.L
    per = [tables.over(float(t), float(t) + dt) for t in times]
    R = np.stack([p[0] for p in per])[:, None, :]  # (P, 1, n)
    Q = np.stack([p[1] for p in per])[:, None, :]
    rlo = np.stack([p[2] for p in per])[:, None, :]
    J = finest_subintervals(k.n_verify)
    taus = np.linspace(0.0, dt, J + 1)
    gam = tube.values((times[:, None] + taus[None, :]).ravel()).reshape(times.size, J + 1, 2 * n)
    c_s, r_s = 0.5 * (gam[..., n:] + gam[..., :n]), 0.5 * (gam[..., n:] - gam[..., :n])
    r_end = r_s[:, -1:, :]  # (P, 1, n)
    e_bar = k.e_bar
    # |v_ff_i| <= (|Delta c_i| + e_bar |Delta r_i|) / dt for every |e_i| <= e_bar
    dc, dr = np.abs(c_s[:, -1] - c_s[:, 0]), np.abs(r_s[:, -1] - r_s[:, 0])
    F = np.linalg.norm((dc + e_bar * dr) / dt, axis=-1)  # (P,)
    out = {"authority": k.v_auth - F}
    room = np.maximum(0.0, k.v_auth - F)
    k_min = np.minimum(k.kb, room / (e_bar * np.linalg.norm(r_end[:, 0], axis=-1)))
    ratio = taus[None, :, None] * r_end / r_s  # tau r_i(t + dt) / r_i(t + tau)
    thin = np.min((rlo - R * dt / (8.0 * k.n_verify)) / np.maximum(R, 1e-300), axis=(1, 2))
    out["contraction"] = np.minimum(1.0 - k.kb * ratio.max(axis=(1, 2)), thin)
    # gain of the scaling lemma per tau: 1 - max_i lambda_i, lambda_i = 1 - k_min ratio_i
    kappa = 1.0 - np.max(1.0 - k_min[:, None, None] * ratio, axis=2)  # (P, J+1)
    # secant interpolation error of the tube: |eps_i| <= Q_i tau (dt - tau) / 2
    eps = Q * (taus * (dt - taus) / 2.0)[None, :, None] / r_s  # (P, J+1, n)
    G = k.b_margin + kappa * (k.bmax - k.b_margin) - L * eps.max(axis=2)
    dtau = dt / J
    # the verification's own lower bounds of r per sub-interval (functions of the tube only)
    r_min, denom = verification_radii(r_s, R, rlo, dtau)
    bad = np.any(denom <= 0.0, axis=(1, 2))
    dist = L * (k.w_bar * taus[None, 1:, None] / r_min).max(axis=2)  # (P, J)
    out["end"] = np.where(bad, -math.inf, G[:, -1] - dist[:, -1] - k.b_margin)
    e_hat = 1.0 + np.maximum(eps[:, :-1], eps[:, 1:])  # bound of the sampled |e_i|
    denom = np.where(denom > 0.0, denom, np.nan)
    E = (k.v_auth + R * (1.0 + e_hat)) / denom
    if k.accel_bound:
        Ed = (Q * (1.0 + e_hat + 0.5 * dtau * E) + 2.0 * E * R) / r_min
        between = (k.H * E.max(axis=2) ** 2 + L * Ed.max(axis=2)) * dtau * dtau / 8.0
    else:
        between = L * E.max(axis=2) * 0.5 * dtau
    mid = np.min(np.minimum(G[:, :-1], G[:, 1:]) - between - dist, axis=1)
    out["between"] = np.where(bad, -math.inf, mid)
    return out


def verification_radii(
    r: FloatArray, R: FloatArray, r_low: FloatArray, dtau: float
) -> tuple[FloatArray, FloatArray]:
    """Lower bounds of r_i on each sub-interval of the verification and its e-speed
    denominators: r_min = max(min(r_j, r_j+1) - R dtau / 2, r_low), denom = r_min - R dtau / 2
    (r: half-widths at the J + 1 sub-samples, (..., J + 1, n); R, r_low: the period's
    bounds, broadcasting against r)."""
    r_min = np.maximum(np.minimum(r[..., :-1, :], r[..., 1:, :]) - 0.5 * dtau * R, r_low)
    return r_min, r_min - 0.5 * dtau * R


def synthesis_bounds(
    a1: float,
    a2: float,
    n: int,
    *,
    v_auth: float,
    w_bar: float,
    dt: float,
    b_margin: float = DEFAULT_B_MARGIN,
    rate_fraction: float = 0.9,
) -> tuple[float, float]:
    """(min_half_width, max_rate) for tube synthesis from the plant (relative degree 1).

    * max_rate = rate_fraction (v_auth / sqrt(n) - w_bar): the tube's own motion (at most
      sqrt(n) max_rate in the 2-norm) leaves part of the authority ball to the backup's
      feedback;
    * min_half_width = max(L w_bar / (k_b (b_max - b_margin)), max_rate dt): below the first
      the "end" inequality fails even at the largest backup gain k_b, below the second the
      "contraction" inequality can fail (docs/theory.md). Both are necessary for
      :func:`check_viability`, not sufficient: the check decides on the synthesized tube.
    """
    bmax = 1.0 - math.log(n) / a1
    R = rate_fraction * (v_auth / math.sqrt(n) - w_bar)
    if not R > 0.0:
        raise ViabilityError(
            f"authority: v_auth / sqrt(n) = {v_auth / math.sqrt(n):.6g} must exceed w_bar = "
            f"{w_bar:.6g} so that a moving tube can be followed against the disturbance"
        )
    if not bmax > b_margin:  # no tube is viable (check_viability says why): no floor
        return float(R * dt), float(R)
    L = phi_prime_sup(a2)
    r_min = max(L * w_bar / (backup_gain(dt) * (bmax - b_margin)), R * dt)
    return float(r_min), float(R)


def synthesize_viable_tube(
    spec: Spec,
    *,
    v_auth: float,
    w_bar: float,
    dt: float,
    a1: float = 2.0,
    a2: float = 2.0,
    b_margin: float = DEFAULT_B_MARGIN,
    n_verify: int = DEFAULT_N_VERIFY,
    accel_bound: bool = True,
    max_rate: float | None = None,
    rate_factors: tuple[float, ...] = (1.0, 0.85, 0.7, 0.55),
    require: bool = True,
    **kwargs: Any,
) -> Tube:
    """:func:`~sttcbf_gym.tube.synthesize_tube` with the viability conditions as constraints.

    The tube gets ``min_half_width`` and ``max_rate`` from :func:`synthesis_bounds` (or the
    given ``max_rate``); it is accepted only if :func:`check_viability` passes; otherwise
    it is synthesized again with the rate bound scaled by the next of ``rate_factors``
    (a slower tube leaves more authority to the backup's feedback). Raises
    :class:`TubeNotViableError` (naming the failing inequality of the last try) if none
    passes and ``require``, :class:`~sttcbf_gym.tube.InfeasibleSpecError` if no tube exists
    under the constraints. The report is in ``tube.info["viability"]`` (also when
    ``require=False`` returns a tube that fails it).
    """
    r_min, R = synthesis_bounds(a1, a2, spec.n, v_auth=v_auth, w_bar=w_bar, dt=dt,
                                b_margin=b_margin)  # fmt: skip
    R = R if max_rate is None else float(max_rate)
    report: ViabilityReport | None = None
    for f in rate_factors:
        tube = synthesize_tube(
            spec, min_half_width=max(r_min, R * f * dt), max_rate=R * f, a1=a1, a2=a2, **kwargs
        )
        report = check_viability(
            tube, a1, a2, v_auth=v_auth, w_bar=w_bar, dt=dt, b_margin=b_margin,
            n_verify=n_verify, accel_bound=accel_bound,
        )  # fmt: skip
        tube.info["viability"] = report
        if report.ok:
            return tube
    assert report is not None
    if not require:
        return tube
    raise TubeNotViableError(report.message(f"tube (rate bound {R * rate_factors[-1]:.4g})"))


# --------------------------------------------------------------------------------------------
# the start
# --------------------------------------------------------------------------------------------
def check_start(b0: float, b_margin: float) -> ViabilityCondition:
    """b(0, x0) >= b_margin: the induction's base case."""
    return ViabilityCondition("start", f"b(0, x0) = {b0:.6g} >= b_margin", b0 - b_margin, 0.0)


def check_start_rd2(
    tube: Tube,
    y0: ArrayLike,
    v0: ArrayLike,
    *,
    u_max: ArrayLike,
    w_bar: float,
    a1: float,
    a2: float,
) -> ViabilityCondition:
    """Relative degree 2 (y_ddot = u + w, |u_i| <= u_max_i): can the start be stopped in C?

    Per axis, p = y - c and q = y_dot - c_dot obey p_ddot = u + w - c_ddot, so
    |p_ddot| <= a_i = u_max_i + w_bar + sup|c_i_ddot| whatever the inputs and the
    disturbance do, and p travels at least q_i^2 / (2 a_i) towards sign(q_i) before q_i
    can vanish. Staying in C(t) needs |p_i| <= e_bar r_i <= e_bar r_high_i (e_bar: the
    largest |e_i| in C; r_high_i: the largest half-width over that braking time). Hence the
    *necessary* condition sign(q_i) p_i + q_i^2 / (2 a_i) <= e_bar r_high_i on every axis
    (docs/theory.md): a start that fails it leaves C under every input. That starts passing
    it stay safe under the shield is measured, not proven.
    """
    y0 = np.asarray(y0, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    c, _, cd = tube.center_radius(0.0, order=1)[:3]
    tables = SpanTables.of(tube)
    assert tables.r_high is not None
    p, q = y0 - c, v0 - cd
    amax = np.asarray(u_max, dtype=np.float64) + w_bar
    e_bar = error_bound(a1, a2, tube.n, 0.0)
    worst = math.inf
    for i in range(tube.n):
        t_stop = 0.0
        for _ in range(30):  # braking time <-> the tube's acceleration over it: fixed point
            a_i = float(amax[i] + tables.over(0.0, t_stop)[1][i])
            new = abs(float(q[i])) / a_i
            if abs(new - t_stop) <= 1e-12:
                break
            t_stop = new
        a_i = float(amax[i] + tables.over(0.0, t_stop)[1][i])
        travel = math.copysign(1.0, float(q[i])) * float(p[i]) + float(q[i]) ** 2 / (2.0 * a_i)
        room = e_bar * float(tables.r_high[tables.spans(0.0, t_stop)].max(axis=0)[i])
        worst = min(worst, room - travel)
    return ViabilityCondition(
        "start_velocity",
        "sign(q_i) p_i + q_i^2 / (2 (u_max_i + w_bar + sup|c_ddot_i|)) <= e_bar r_high_i: even "
        "the hardest braking of q = y_dot - c_dot relative to the tube must stop inside C",
        worst,
        0.0,
    )


def start_barrier(tube: Tube, a1: float, a2: float, x0: ArrayLike) -> float:
    """b(0, x0) on tube (for :func:`check_start`)."""
    c, r = tube.center_radius(0.0, order=0)[:2]
    e = (np.asarray(x0, dtype=np.float64) - c) / r
    return float(barrier_of_error(e, a1, a2)[0])


# --------------------------------------------------------------------------------------------
# relative degree 2: the braking certificate (docs/theory.md §10.6, Theorem V2)
# --------------------------------------------------------------------------------------------
def braking_radius(
    plant: Plant, a1: float, a2: float, b_margin: float, *, verify: bool = True,
    rate_limit: ArrayLike | None = None,
) -> float | None:  # fmt: skip
    """The inner-box radius rho of {b >= b_margin} when the shield uses the braking
    certificate (:mod:`sttcbf_gym.braking`): relative degree 2, the shipped double
    integrator y_ddot = u + w (its nominal motion is y + v tau + u tau^2 / 2 whatever the
    state), verification on, no input-rate limit (full braking must be available at once).
    ``None`` otherwise (the plant keeps the PD backup and the error-rate box)."""
    from sttcbf_gym.plants import double_integrator_dynamics

    if plant.relative_degree != 2 or not verify or rate_limit is not None:
        return None
    if plant.dynamics is not double_integrator_dynamics:
        return None
    if not 1.0 - math.log(plant.n) / a1 > b_margin:
        return None  # check_max_b refuses the shield
    return inner_box_radius(a1, a2, plant.n, b_margin)


def _kappa(tube: Tube, lo: FloatArray, hi: FloatArray, w_bar: float) -> FloatArray:
    """kappa per axis, through the kernel's own function (its one home)."""
    out = np.empty(tube.n)
    braking_kappa(SpanTables.of(tube).accel_sup(), lo, hi, float(w_bar), out)
    return out


def check_braking(
    tube: Tube, *, rho: float, lo: ArrayLike, hi: ArrayLike, w_bar: float, dt: float,
) -> ViabilityReport:  # fmt: skip
    """Theorem V2's conditions on the tube (docs/theory.md §10.6): ``braking_kappa``
    kappa_i = min(-lo_i, hi_i) - w_bar - Q_i > 0 (Q_i: max |gamma_ddot_i| over the tube), and
    ``braking_width``: 2 rho r_i(t_k) >= :func:`sttcbf_gym.braking.width_need` at every control
    instant t_k and axis. Margins in m/s^2 and m."""
    lo_a = np.asarray(lo, dtype=np.float64).reshape(-1)
    hi_a = np.asarray(hi, dtype=np.float64).reshape(-1)
    kappa = _kappa(tube, lo_a, hi_a, w_bar)
    j = int(np.argmin(kappa))
    conds = [ViabilityCondition(
        "braking_kappa",
        f"kappa_i = min(-lo_i, hi_i) - w_bar - max|gamma_ddot_i| > 0 (axis {j})",
        float(kappa[j]) if kappa[j] > 0.0 else min(float(kappa[j]), -1e-300), None)]  # fmt: skip
    if kappa[j] > 0.0:
        Q = np.minimum(-lo_a, hi_a) - w_bar - kappa  # the tube's max |gamma_ddot| per axis
        a = np.maximum(-lo_a, hi_a) + w_bar + Q
        times = np.arange(max(1, math.ceil(tube.t_c / dt - 1e-9))) * dt
        _, r, _, rd = tube.center_radius(times, order=1)[:4]
        worst, t_w = math.inf, 0.0
        for k, tk in enumerate(times):
            for i in range(tube.n):
                m = 2.0 * rho * float(r[k, i]) - width_need(
                    float(rd[k, i]), rho, float(a[i]), float(Q[i] + w_bar), float(kappa[i]), dt)
                if m < worst:
                    worst, t_w = m, float(tk)
        conds.append(ViabilityCondition("braking_width", _INEQ_RD2, worst, t_w))
    return ViabilityReport(tuple(conds), {"rho": rho, "kappa_min": float(kappa[j])})


_INEQ_RD2 = ("2 rho r_i(t_k) >= width_need(r_i_dot(t_k)): from every state of the braking set "
             "one backup option of every axis keeps it over the period (Theorem V2)")  # fmt: skip


def cached_braking_check(
    tube: Tube, *, rho: float, lo: ArrayLike, hi: ArrayLike, w_bar: float, dt: float,
) -> ViabilityReport:  # fmt: skip
    """:func:`check_braking`, computed once per tube and arguments (kept in ``tube.info``)."""
    key = ("braking", float(rho), tuple(np.asarray(lo, dtype=np.float64).tolist()),
           tuple(np.asarray(hi, dtype=np.float64).tolist()), float(w_bar), float(dt))  # fmt: skip
    report = tube.info.get(key)
    if not isinstance(report, ViabilityReport):
        report = check_braking(tube, rho=rho, lo=lo, hi=hi, w_bar=w_bar, dt=dt)
        tube.info[key] = report
    return report


def check_start_braking(
    tube: Tube, y0: ArrayLike, v0: ArrayLike, *, rho: float, lo: ArrayLike, hi: ArrayLike,
    w_bar: float,
) -> ViabilityCondition:  # fmt: skip
    """(x0, v0) in the braking set K(0) (docs/theory.md §10.6): on every axis and edge,
    d - max(0, -s)^2 / (2 kappa) >= 0 with d the distance to the edge c +- rho r of the inner
    box and s its rate (:func:`sttcbf_gym.braking.braking_slack`); margin in m."""
    y0 = np.asarray(y0, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    kappa = _kappa(tube, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64),
                   w_bar)  # fmt: skip
    c, r, cd, rd = tube.center_radius(0.0, order=1)[:4]
    worst = math.inf
    for i in range(tube.n):
        for sgn in (1.0, -1.0):
            d = sgn * (c[i] + sgn * rho * r[i] - y0[i])
            s = sgn * (cd[i] + sgn * rho * rd[i] - v0[i])
            worst = min(worst, braking_slack(float(d), float(s), float(kappa[i])))
    return ViabilityCondition(
        "braking_start",
        "d - max(0, -s)^2 / (2 kappa) >= 0 on every axis and edge of the inner box at t = 0: "
        "the start must be able to stop before the edge under full braking",
        worst,
        0.0,
    )


def braking_synthesis_bounds(
    u_max: float, w_bar: float, dt: float, rho: float, max_accel: float, floor_factor: float = 1.5
) -> tuple[float, float]:
    """(min_half_width, max_shrink) for a relative-degree-2 tube with |gamma_ddot| <= max_accel
    and input box [-u_max, u_max] so that ``braking_width`` holds at every instant
    (docs/theory.md §10.6): the half-width floor is ``floor_factor`` width_need(0) / (2 rho),
    max_shrink the largest S with width_need(-S) <= 2 rho floor (width_need grows with the
    shrink rate; W >= 2 rho floor everywhere). Raises ``ViabilityError`` ("braking_kappa")
    when u_max - w_bar - max_accel <= 0."""
    kappa = u_max - w_bar - max_accel
    if not kappa > 0.0:
        raise ViabilityError(
            f"braking_kappa: u_max - w_bar - max_accel = {kappa:.6g} must be > 0 (u_max = "
            f"{u_max}, w_bar = {w_bar}, max_accel = {max_accel}): full braking must beat the "
            "disturbance and the tube's own acceleration"
        )
    a, g = u_max + w_bar + max_accel, max_accel + w_bar
    W = floor_factor * width_need(0.0, rho, a, g, kappa, dt)
    lo, hi = 0.0, 1.0
    while width_need(-hi, rho, a, g, kappa, dt) <= W and hi < 1e6:
        hi *= 2.0
    for _ in range(60):  # width_need is non-decreasing in the shrink rate
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if width_need(-mid, rho, a, g, kappa, dt) <= W else (lo, mid)
    return W / (2.0 * rho), lo
