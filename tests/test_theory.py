"""Numerical checks of the bounds derived in docs/theory.md that no other test covers.

* §2.6: sup |phi'| is the root u* of u tanh(u) = 1 (for every a2) and sup |phi''| = 2 a2, and
  the Lipschitz and curvature bounds L, H of B(e) hold along random curves (finite differences).
* §7: the sampled-data margin the shield reports is a lower bound of b along the held input's
  motion, evaluated densely, with and without disturbances at the bound.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from sttcbf_gym.barrier import barrier_of_error, phi_prime_sup, phi_second_sup
from sttcbf_gym.controllers import AdversarialPolicy
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv, default_spec
from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.shields.stt_cbf import STTCBFShield
from sttcbf_gym.tube import synthesize_tube

U_STAR = brentq(lambda u: u * math.tanh(u) - 1.0, 0.5, 2.0)


def _dphi(e: np.ndarray, a2: float) -> np.ndarray:
    th = np.tanh(a2 * e)
    return th + a2 * e * (1.0 - th * th)


def _ddphi(e: np.ndarray, a2: float) -> np.ndarray:
    th = np.tanh(a2 * e)
    return 2.0 * a2 * (1.0 - th * th) * (1.0 - a2 * e * th)


@pytest.mark.parametrize("a2", [0.3, 1.0, 2.0, 3.65, 10.0])
def test_phi_suprema_closed_forms(a2: float) -> None:
    """sup |phi'| = u* (u* tanh u* = 1, about 1.19968) and sup |phi''| = 2 a2, from above."""
    grid = np.linspace(-40.0 / a2, 40.0 / a2, 800001)
    dense1 = float(np.abs(_dphi(grid, a2)).max())
    dense2 = float(np.abs(_ddphi(grid, a2)).max())
    assert dense1 == pytest.approx(U_STAR, rel=1e-9)
    assert dense2 == pytest.approx(2.0 * a2, rel=1e-12)
    assert U_STAR <= phi_prime_sup(a2) <= U_STAR * (1.0 + 1e-5)
    assert 2.0 * a2 <= phi_second_sup(a2) <= 2.0 * a2 * (1.0 + 1e-5)


@pytest.mark.parametrize(("n", "a1", "a2"), [(2, 2.0, 2.0), (3, 2.0, 2.0), (2, 5.0, 4.0)])
def test_lipschitz_and_curvature_bounds_of_B(n: int, a1: float, a2: float) -> None:
    """|dB/de|_1 <= L and |d2/dtau2 B(e(tau))| <= H |e_dot|_inf^2 + L |e_ddot|_inf, with
    H = sup|phi''| + a1 L^2; the second derivative itself checked by finite differences."""
    rng = np.random.default_rng(7)
    L = phi_prime_sup(a2)
    H = phi_second_sup(a2) + a1 * L * L
    for k in range(400):
        e = rng.uniform(-1.5, 1.5, n)
        v, acc = rng.normal(size=n), rng.normal(size=n)
        _, db, hess = barrier_of_error(e, a1, a2, order=2)
        assert db is not None and hess is not None
        assert float(np.abs(db).sum()) <= L
        hpp = float(v @ hess @ v + db @ acc)
        assert abs(hpp) <= H * float(np.abs(v).max()) ** 2 + L * float(np.abs(acc).max())
        if k < 40:
            def h(t: float, e: np.ndarray = e, v: np.ndarray = v, acc: np.ndarray = acc) -> float:
                return float(barrier_of_error(e + v * t + 0.5 * acc * t * t, a1, a2)[0])

            s = 1e-4
            fd = (h(s) - 2.0 * h(0.0) + h(-s)) / (s * s)
            assert fd == pytest.approx(hpp, abs=1e-4 * (1.0 + abs(hpp)))


def _dense_min_b(sh: STTCBFShield, base, u: np.ndarray, relative_degree: int) -> float:
    """min of b over the period along y_nom + d, d a constant disturbance at a corner of the
    admissible box (|d_i(tau)| = D(tau)), and along y_nom itself."""
    t = float(base.shield_time())
    taus = np.linspace(0.0, base.control_period, 2001)
    y_nom, _ = base.shield_predict(u, taus)
    wbar = float(base.disturbance_bound)
    D = wbar * taus if relative_degree == 1 else 0.5 * wbar * taus * taus
    assert sh.barrier is not None
    worst = float(sh.barrier.value(t + taus, y_nom).min())
    for s in itertools.product((-1.0, 1.0), repeat=y_nom.shape[1]):
        y = y_nom + D[:, None] * np.asarray(s)
        worst = min(worst, float(sh.barrier.value(t + taus, y).min()))
    return worst


def _check_margins(env, relative_degree: int, steps: int) -> int:
    """Run the adversarial policy; wherever the shield verified a step, its margin (with
    b_margin = 0) must not exceed the dense minimum of b. Returns the number of checks."""
    # (b_margin = 0 fails the viability conditions of §10, which this test is not about)
    sh = STTCBFShield(env, b_margin=0.0, viability=False)
    sh.reset(seed=0)
    pol = AdversarialPolicy(sh)
    base = env.unwrapped
    checked = 0
    for _ in range(steps):
        d = sh.filter(pol(None))
        if math.isfinite(d.verified_margin):
            checked += 1
            assert d.verified_margin <= _dense_min_b(sh, base, d.u_executed, relative_degree)
        _, _, term, trunc, _ = env.step(d.executed_action)
        if term or trunc:
            break
    return checked


def test_verified_margin_is_a_lower_bound_robot() -> None:
    env = OmniRobotPTRASEnv()  # default disturbance 0.05: effective bound with heading drift
    assert _check_margins(env, 1, 60) >= 10


@pytest.mark.parametrize("wbar", [0.0, 0.05])
def test_verified_margin_is_a_lower_bound_point_mass_rd1(wbar: float) -> None:
    spec = default_spec()
    tube = synthesize_tube(spec, max_rate=1.27)
    env = PointMassEnv(spec, 1, 0.05, 2.0, disturbance_bound=wbar, tube=tube,
                       x0=tube.center_radius(0.0, 0)[0])
    assert _check_margins(env, 1, 80) >= 10


@pytest.mark.parametrize("wbar", [0.0, 0.05])
def test_verified_margin_is_a_lower_bound_point_mass_rd2(wbar: float) -> None:
    spec = default_spec()
    tube = synthesize_tube(spec, max_rate=1.5, max_accel=2.0)
    env = PointMassEnv(spec, 2, 0.05, 4.0, disturbance_bound=wbar, tube=tube,
                       x0=tube.center_radius(0.0, 0)[0])
    assert _check_margins(env, 2, 80) >= 10
