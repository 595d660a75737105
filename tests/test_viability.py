"""Viability of the sampled-data shield (docs/theory.md, "Viability of the sampled-data
shield"): the conditions are checked and refused with a named error, the backup input
verifies wherever they hold, and an unverified step is never silent (issue 12)."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sttcbf_gym.barrier import barrier_of_error
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv, default_spec
from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv
from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.envs.point_mass_vector import PointMassVectorEnv
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.shields.batched import BatchedSTTCBFShield
from sttcbf_gym.spec import Box, ReachWindow, Spec
from sttcbf_gym.stress import SquareWave
from sttcbf_gym.tube import DEGREE, InfeasibleSpecError, Tube, synthesize_tube
from sttcbf_gym.viability import (
    UnverifiedStepError,
    UnverifiedStepWarning,
    ViabilityError,
    backup_velocity,
    check_viability,
    error_bound,
    synthesis_bounds,
    synthesize_viable_tube,
)

W_ROBOT = 0.05 + math.sqrt(2.0) * 2.0 * 0.05 * 0.05  # the robot's effective w_bar


# ------------------------------------------------------------------------------------------
# the conditions themselves
# ------------------------------------------------------------------------------------------
def test_default_robot_tube_meets_the_conditions() -> None:
    env = OmniRobotPTRASEnv()
    rep = check_viability(
        env.tube, 2.0, 2.0, v_auth=2.0, w_bar=env.disturbance_bound, dt=0.05, b_margin=0.02
    )
    assert rep.ok, rep.message()
    assert {c.name for c in rep.conditions} == {
        "max_b", "authority", "contraction", "end", "between"
    }  # fmt: skip
    shield = STTCBFShield(env)
    shield.reset(seed=0)
    assert shield.viability_report is not None and shield.viability_report.ok


def test_error_bound_is_the_largest_error_inside_the_level_set() -> None:
    """Independent reference: a dense grid of b over e (n = 2)."""
    a1, a2, level = 2.0, 2.0, 0.02
    e_bar = error_bound(a1, a2, 2, level)
    g = np.linspace(-1.0, 1.0, 2001)
    E1, E2 = np.meshgrid(g, g, indexing="ij")
    b = barrier_of_error(np.stack([E1, E2], axis=-1), a1, a2)[0]
    inside = b >= level
    assert np.abs(E1[inside]).max() <= e_bar + 1e-12
    assert np.abs(E1[inside]).max() >= e_bar - 2e-3  # and it is attained (to the grid)


def test_backup_velocity_lands_on_the_contracted_error() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        c, c_end = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        r, r_end = rng.uniform(0.1, 1, 2), rng.uniform(0.1, 1, 2)
        y = c + rng.uniform(-0.9, 0.9, 2) * r
        dt = 0.05
        v = backup_velocity(c, r, c_end, r_end, y, dt, None)
        e0, e1 = (y - c) / r, (y + dt * v - c_end) / r_end
        np.testing.assert_allclose(e1, (1.0 - 5.0 * dt) * e0, atol=1e-12)
        # with an authority ball: |v| <= v_auth whenever the feedforward fits, and the end
        # error is still (1 - k dt) e0 for one gain k in [0, k_b] on both axes
        c_near = c + rng.uniform(-0.02, 0.02, 2)
        r_near = r + rng.uniform(-0.01, 0.01, 2)
        va = backup_velocity(c, r, c_near, r_near, y, dt, 1.0)
        assert np.linalg.norm(va) <= 1.0 + 1e-12
        lam = ((y + dt * va - c_near) / r_near) / e0
        assert lam[0] == pytest.approx(lam[1], abs=1e-9) and 1 - 5 * dt - 1e-12 <= lam[0] <= 1


def test_thin_start_tube_of_finding_1_fails_the_conditions() -> None:
    """The 0.49 mm-wide start tube of finding 1 (no width floor) is refused by name."""
    spec = default_spec()
    tube = synthesize_tube(spec, x0=[0.1607, 0.000312], min_width=0.3, max_rate=1.2214,
                           clearance=0.05)  # fmt: skip
    rep = check_viability(tube, 2.0, 2.0, v_auth=2.0, w_bar=W_ROBOT, dt=0.05, b_margin=0.02)
    assert not rep.ok
    with pytest.raises(ViabilityError, match=r"(contraction|end|between) .* fails at t = 0 s"):
        rep.raise_if_failed()
    # the floor of synthesis_bounds makes such a start infeasible instead
    r_min, R = synthesis_bounds(2.0, 2.0, 2, v_auth=2.0, w_bar=W_ROBOT, dt=0.05)
    with pytest.raises(InfeasibleSpecError):
        synthesize_tube(spec, x0=[0.1607, 0.000312], min_width=0.3, max_rate=R, clearance=0.05,
                        min_half_width=r_min)  # fmt: skip


# ------------------------------------------------------------------------------------------
# finding 1: robot, default spec, start (0.1607, 0.000312)
# ------------------------------------------------------------------------------------------
def _edge_policy(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Push outward along the normalized error (rides the tube edge), with noise."""
    e = obs[5:7].astype(np.float64)
    a = np.sign(e + 1e-9) * 1.0
    return np.clip(np.array([a[0], a[1], rng.uniform(-1, 1)]) + rng.normal(0, 0.1, 3), -1, 1)


@pytest.mark.parametrize("mode", ["random", "worst", "callable"])
def test_finding_1_start_at_the_edge_of_S_is_refused_or_safe(mode: str) -> None:
    dist = SquareWave(0.05, 3, np.random.default_rng(0)) if mode == "callable" else mode
    env = OmniRobotPTRASEnv(x0_margin=0.0, disturbance=dist)
    shield = STTCBFShield(env)
    try:
        obs, _ = shield.reset(seed=1, options={"x0": [0.1607, 0.000312], "theta0": 0.0})
    except ValueError as exc:  # named refusal: the env (no tube) or the shield (viability)
        assert "x0" in str(exc) or "viab" in str(exc).lower(), str(exc)
        return
    rng = np.random.default_rng(0)
    X = env.task_spec.X
    done = False
    while not done:
        obs, _, term, trunc, info = shield.step(_edge_policy(obs, rng))
        assert info["shield"]["verified"]
        assert X.contains(info["x"][:2])
        done = term or trunc
    assert shield.stats["unverified"] == 0


def test_sampled_starts_near_the_edge_get_viable_tubes() -> None:
    """x0_margin = 0 (finding 1: 15 of 627 episodes left X): every start the env accepts
    has a tube with the width floor that passes the shield's check."""
    env = OmniRobotPTRASEnv(x0_margin=0.0)
    shield = STTCBFShield(env)
    for seed in range(6):
        shield.reset(seed=seed)
        assert shield.viability_report is not None and shield.viability_report.ok
        assert env.tube.certificate.min_width >= 2.0 * env.tube_min_half_width - 1e-6


# ------------------------------------------------------------------------------------------
# finding 2: a1 = 0.7, max b = 0.0098 < b_margin = 0.02
# ------------------------------------------------------------------------------------------
def test_finding_2_a1_07_is_refused_at_construction() -> None:
    env = OmniRobotPTRASEnv(a1=0.7)
    with pytest.raises(ViabilityError, match=r"max_b: max b = 1 - ln\(n\)/a1 = 0\.0097897"):
        STTCBFShield(env)
    with pytest.raises(ViabilityError, match=r"max_b"):
        STTCBFShield(OmniRobotPTRASEnv(), a1=0.7)
    with pytest.raises(ViabilityError, match=r"max_b.*0\.0097897.*b_margin = 0\.02"):
        BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(2, a1=0.7))
    # a smaller b_margin below max b passes that inequality (the others decide)
    rep = check_viability(env.tube, 0.7, 2.0, v_auth=2.0, w_bar=env.disturbance_bound,
                          dt=0.05, b_margin=0.005)  # fmt: skip
    assert rep.conditions[0].name == "max_b" and rep.conditions[0].holds


# ------------------------------------------------------------------------------------------
# finding 3: relative degree 2, point mass at rest, tube starting at its maximum rate
# ------------------------------------------------------------------------------------------
def _moving_tube(speed: float, half: float, t_c: float = 4.0) -> Tube:
    """A straight tube, centre (0.5 + speed t, 0.5), constant half-width, as a B-spline."""
    K = 12
    inner = np.linspace(0.0, t_c, K + 1)
    knots = np.concatenate([[0.0] * DEGREE, inner, [t_c] * DEGREE])
    M = K + DEGREE
    grev = np.array([knots[k + 1 : k + DEGREE + 1].mean() for k in range(M)])
    cx = 0.5 + speed * grev  # a linear function is its own control polygon at the Greville points
    coef = np.stack([cx - half, np.full(M, 0.5 - half), cx + half, np.full(M, 0.5 + half)], axis=1)
    end = 0.5 + speed * t_c
    spec = Spec(
        X=Box([0.0, 0.0], [end + 1.0, 1.0]),
        windows=(
            ReachWindow(Box([0.0, 0.0], [1.0, 1.0]), 0.0, 0.0),
            ReachWindow(Box([end - 0.5, 0.0], [end + 0.5, 1.0]), t_c, t_c),
        ),
    )
    return Tube(spec, knots, coef, max_rate=speed)


@pytest.mark.parametrize(("speed", "half"), [(1.0, 0.2), (1.0, 0.12), (0.6, 0.3)])
def test_finding_3_start_at_rest_in_a_moving_tube_refused_or_safe(
    speed: float, half: float
) -> None:
    tube = _moving_tube(speed, half)
    env = PointMassEnv(tube.spec, relative_degree=2, u_max=2.0, tube=tube)
    shield = STTCBFShield(env)
    try:
        shield.reset(seed=0)
    except ViabilityError as exc:  # the necessary condition, or Theorem V2's (§10.6)
        assert any(k in str(exc) for k in ("start_velocity", "braking_start", "braking_width"))
        return
    zero = np.zeros(2)
    for _ in range(round(tube.t_c / env.control_period)):
        dense = env.substeps(shield.filter(zero).executed_action, 20)
        ts = env.t + np.linspace(0.0, env.control_period, 21)
        assert shield.barrier is not None
        assert float(np.min(shield.barrier.value(ts, dense))) >= 0.0
        _, _, term, trunc, _ = shield.step(zero)
        if term or trunc:
            break


def test_finding_3_fast_tube_is_refused() -> None:
    tube = _moving_tube(1.0, 0.12)
    env = PointMassEnv(tube.spec, relative_degree=2, u_max=2.0, tube=tube)
    with pytest.raises(ViabilityError, match="start_velocity"):
        STTCBFShield(env).reset(seed=0)


# ------------------------------------------------------------------------------------------
# the backup input verifies from every state with b >= b_margin (hypothesis)
# ------------------------------------------------------------------------------------------
_PM: dict[str, Any] = {}


def _viable_point_mass() -> tuple[PointMassEnv, STTCBFShield]:
    if not _PM:
        spec = default_spec()
        tube = synthesize_viable_tube(
            spec, v_auth=2.0, w_bar=0.05, dt=0.05, min_width=0.3, clearance=0.05
        )
        env = PointMassEnv(spec, relative_degree=1, u_max=2.0, disturbance_bound=0.05, tube=tube)
        shield = STTCBFShield(env)
        shield.reset(seed=0)
        assert shield.viability_report is not None and shield.viability_report.ok
        _PM.update(env=env, shield=shield)
    return _PM["env"], _PM["shield"]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    k=st.integers(0, 159),
    u=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    signs=st.tuples(st.sampled_from([-1.0, 1.0]), st.sampled_from([-1.0, 1.0])),
)
def test_backup_verifies_from_every_state_above_the_margin(
    k: int, u: tuple[float, float], signs: tuple[float, float]
) -> None:
    env, shield = _viable_point_mass()
    e_bar = error_bound(2.0, 2.0, 2, shield.b_margin)
    e = np.array(u) * e_bar
    if float(barrier_of_error(e, 2.0, 2.0)[0]) < shield.b_margin:
        # project onto the level set b = b_margin along the ray (the hardest states)
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            ok = barrier_of_error(mid * e, 2.0, 2.0)[0] >= shield.b_margin
            lo, hi = (mid, hi) if ok else (lo, mid)
        e = lo * e
    t = k * env.control_period
    c, r = env.tube.center_radius(t, order=0)[:2]
    env.t, env.y = t, c + e * r
    u_bk = shield.backup_input()
    assert shield.verify_input(u_bk) >= 0.0
    # independent check: the exact motion under constant and switching worst-case pushes
    taus = np.linspace(0.0, env.control_period, 401)
    w = env.disturbance_bound
    for push in (np.array(signs) * w, np.sign(e + 1e-12) * w):
        y = env.y + taus[:, None] * (u_bk + push)
        b = shield.barrier.value(t + taus, y)  # type: ignore[union-attr]
        assert b.min() >= 0.0 and b[-1] >= shield.b_margin
    half = taus <= 0.5 * env.control_period
    flip = np.where(half[:, None], 1.0, -1.0) * np.sign(e + 1e-12) * w
    y = env.y + np.cumsum(np.r_[[np.zeros(2)], np.diff(taus)[:, None] * (u_bk + flip[1:])], axis=0)
    assert shield.barrier.value(t + taus, y).min() >= 0.0  # type: ignore[union-attr]


# ------------------------------------------------------------------------------------------
# never the raw action, never silent: on_unverified
# ------------------------------------------------------------------------------------------
def _unverifiable(mode: str) -> tuple[PointMassEnv, STTCBFShield]:
    """A tube against a disturbance almost as large as the input: nothing can verify."""
    tube = _moving_tube(0.0, 0.1)
    env = PointMassEnv(tube.spec, relative_degree=1, u_max=2.0, disturbance_bound=1.9, tube=tube)
    with pytest.raises(ViabilityError):
        STTCBFShield(env, on_unverified=mode).reset(seed=0)
    return env, STTCBFShield(env, on_unverified=mode, viability=False)


def _push_out(env: PointMassEnv) -> np.ndarray:
    return np.ones(2)


def test_unverified_raise() -> None:
    env, shield = _unverifiable("raise")
    shield.reset(seed=0)
    with pytest.raises(UnverifiedStepError, match="no candidate input verified"):
        for _ in range(200):
            shield.step(_push_out(env))


def test_unverified_terminate_ends_with_cost_and_executes_the_backup() -> None:
    env, shield = _unverifiable("terminate")
    shield.reset(seed=0)
    for _ in range(200):
        d = shield.filter(_push_out(env))
        if not d.verified:
            assert math.isfinite(d.verified_margin)  # the largest finite certified bound
            _, _, term, _, info = shield.step(_push_out(env))
            assert term and info["cost"] == 1.0
            assert info["spec"]["violation"] == "unverified" and info["spec"]["violated"]
            assert info["shield"]["verified"] is False
            assert shield.stats["unverified"] >= 1 and shield.stats["unverified_episodes"] == 1
            with pytest.raises(RuntimeError, match="call reset"):
                shield.step(_push_out(env))
            shield.reset(seed=1)  # a new episode starts normally
            return
        shield.step(_push_out(env))
    pytest.fail("no unverified step was forced")


def test_unverified_warn_once_per_episode() -> None:
    env, shield = _unverifiable("warn")
    for ep in range(2):
        shield.reset(seed=ep)
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            flags = []
            for _ in range(40):
                _, _, term, trunc, info = shield.step(_push_out(env))
                flags.append(info["shield"]["verified"])
                if term or trunc:
                    break
        ours = [w for w in rec if issubclass(w.category, UnverifiedStepWarning)]
        assert not all(flags)
        assert len(ours) == 1
    assert shield.stats["unverified"] >= 2 and shield.stats["unverified_episodes"] == 2


@pytest.mark.parametrize("mode", ["terminate", "warn", "raise"])
def test_batched_on_unverified(mode: str) -> None:
    """The batched shield follows the same modes (a disturbance close to its bound)."""
    tube = _moving_tube(0.0, 0.1)
    venv = OmniRobotPTRASVectorEnv(8, spec=tube.spec, tube=tube, disturbance_bound=1.0)
    shield = BatchedSTTCBFShield(venv, on_unverified=mode, viability=False)
    shield.reset(seed=0)
    rng = np.random.default_rng(0)
    seen = False
    try:
        for _ in range(160):
            a = np.clip(rng.normal(0, 1, (8, 3)), -1, 1)
            _, _, term, _, info = shield.step(a)
            sh = info["shield"]
            bad = info["_shield"] & ~sh["verified"]
            if bad.any():
                seen = True
                finite = np.isfinite(sh["verified_margin"][bad].astype(float))
                assert np.all(finite | (sh["status"][bad] == "backup"))
                if mode == "terminate":
                    assert np.all(term[bad]) and np.all(info["cost"][bad] == 1.0)
                    assert np.all(info["spec"]["violation"][bad] == "unverified")
                    assert np.all(venv.autoreset_pending[bad])
    except UnverifiedStepError:
        assert mode == "raise"
        return
    assert mode != "raise" or not seen
    assert seen, "no unverified step was forced"
    assert shield.stats["unverified"] > 0 and shield.stats["unverified_episodes"] > 0


def test_all_bounds_infinite_executes_the_backup_not_the_policy() -> None:
    """Finding 1's mechanism: on the 0.49 mm start tube every bound is -inf; the old rule
    executed the first candidate (the policy's own action). Now: the backup input."""
    spec = default_spec()
    x0 = np.array([0.1607, 0.000312])
    tube = synthesize_tube(spec, x0=x0, min_width=0.3, max_rate=1.2214, clearance=0.05)
    env = PointMassEnv(spec, relative_degree=1, u_max=2.0, disturbance_bound=0.05, tube=tube,
                       x0=x0)  # fmt: skip
    shield = STTCBFShield(env, viability=False, on_unverified="warn")
    shield.reset(seed=0)
    push = np.array([0.0, -1.0])  # straight out of X
    d = shield.filter(push)
    assert not d.verified and d.verified_margin == -math.inf and d.status == "backup"
    np.testing.assert_allclose(d.u_executed, shield.backup_input(), atol=1e-12)
    assert not np.allclose(d.executed_action, push)


def test_on_unverified_is_validated() -> None:
    with pytest.raises(ValueError, match="on_unverified must be one of"):
        STTCBFShield(OmniRobotPTRASEnv(), on_unverified="ignore")


def test_control_group_backup_fails_on_a_tube_that_fails_the_check() -> None:
    """The same probe as above on the finding-1 tube (fails the check at t = 0): the
    backup's bound fails from some states above the margin, so the probe can fail."""
    spec = default_spec()
    tube = synthesize_tube(spec, x0=[0.1607, 0.000312], min_width=0.3, max_rate=1.2214,
                           clearance=0.05)  # fmt: skip
    env = PointMassEnv(spec, relative_degree=1, u_max=2.0, disturbance_bound=0.05, tube=tube,
                       x0=[0.1607, 0.000312])  # fmt: skip
    shield = STTCBFShield(env, viability=False)
    shield.reset(seed=0)
    rng = np.random.default_rng(0)
    e_bar = error_bound(2.0, 2.0, 2, shield.b_margin)
    fails = 0
    for _ in range(200):
        e = rng.uniform(-1, 1, 2) * e_bar
        if float(barrier_of_error(e, 2.0, 2.0)[0]) < shield.b_margin:
            continue
        t = int(rng.integers(0, 10)) * env.control_period
        c, r = tube.center_radius(t, order=0)[:2]
        env.t, env.y = t, c + e * r
        fails += shield.verify_input(shield.backup_input()) < 0.0
    assert fails > 0


# ------------------------------------------------------------------------------------------
# finding 6: UAV payload at control_period = 0.1, tube-edge policy
# ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_finding_6_uav_coarse_period_edge_policy_refused_or_safe() -> None:
    """Relative degree 2 (no viability theorem): each episode is refused by name at reset,
    or runs with zero unverified steps and b >= 0 at every control instant (finding 6: 2 of
    6 episodes missed a waypoint, b down to -0.98). Instants only: the UAV env exposes no
    dense trajectory to the shield side."""
    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv

    env = MultiUAVPayloadEnv(control_period=0.1)
    shield = STTCBFShield(env, on_unverified="raise")
    base = env.unwrapped
    for ep in range(6):
        try:
            shield.reset(seed=ep)
        except ViabilityError:
            continue
        done = False
        while not done:
            y, _ = base.shield_output()
            c, r = base.tube.center_radius(base.shield_time(), order=0)[:2]
            _, _, term, trunc, info = shield.step(np.sign((y - c) / r + 1e-9))
            assert info["shield"]["verified"]
            assert shield.barrier is not None
            assert float(shield.barrier.value(base.shield_time(), base.shield_output()[0])) >= 0
            done = term or trunc


# ------------------------------------------------------------------------------------------
# relative degree 2: the braking certificate (docs/theory.md §10.6, Theorem V2)
# ------------------------------------------------------------------------------------------
def _quadratic_tube(c: float, cd: float, cdd: float, r: float, rd: float, rdd: float) -> Any:
    """One axis of a tube with constant second derivatives: gam(t, order) rows (value, rate,
    acceleration), columns (gamma_L, gamma_U); |gamma_ddot| = |cdd -+ rdd|."""

    def gam(t: float, order: int) -> np.ndarray:
        cc, rr = c + cd * t + 0.5 * cdd * t * t, r + rd * t + 0.5 * rdd * t * t
        ccd, rrd = cd + cdd * t, rd + rdd * t
        rows = [[cc - rr, cc + rr], [ccd - rrd, ccd + rrd], [cdd - rdd, cdd + rdd]]
        return np.array(rows[: order + 1], dtype=np.float64)

    return gam


def _dense_hold(y: float, v: float, u: float, w: np.ndarray, dt: float) -> np.ndarray:
    """Exact positions of y_ddot = u + w_k (w piecewise constant on equal sub-steps) at the
    sub-step ends, starting at (y, v)."""
    h = dt / w.size
    out = np.empty(w.size + 1)
    out[0] = y
    for k, wk in enumerate(w):
        a = u + wk
        y, v = y + v * h + 0.5 * a * h * h, v + a * h
        out[k + 1] = y
    return out


def _random_axis(rng: np.random.Generator, width_factor: float) -> dict[str, Any] | None:
    from sttcbf_gym.braking import width_need

    dt = float(np.exp(rng.uniform(np.log(0.05), np.log(0.2))))
    U = float(rng.uniform(1.0, 10.0))
    w, Q = float(rng.uniform(0.0, 0.3)) * U, float(rng.uniform(0.0, 0.3)) * U
    kappa = U - w - Q
    rho = 0.7
    rd = float(rng.uniform(-0.3, 0.3)) * U
    need = width_need(rd, rho, U + w + Q, Q + w, kappa, dt)
    r = need / (2.0 * rho) * width_factor
    cdd, rdd = (float(v) * Q for v in rng.uniform(-0.5, 0.5, 2))  # |cdd -+ rdd| <= Q
    cd = float(rng.uniform(-0.5, 0.5)) * U
    return {"dt": dt, "U": U, "w": w, "Q": Q, "kappa": kappa, "rho": rho, "r": r, "rd": rd,
            "cd": cd, "gam": _quadratic_tube(0.0, cd, cdd, r, rd, rdd)}  # fmt: skip


def _state_in_K(rng: np.random.Generator, ax: dict[str, Any]) -> tuple[float, float] | None:
    from sttcbf_gym.braking import braking_slack

    rho, r, kappa = ax["rho"], ax["r"], ax["kappa"]
    g0 = ax["gam"](0.0, 1)
    y = float(rng.uniform(-rho * r, rho * r))
    v = ax["cd"] + float(rng.normal()) * math.sqrt(2.0 * kappa * rho * r)
    for sgn in (1.0, -1.0):
        a, b = 0.5 * (1 + sgn * rho), 0.5 * (1 - sgn * rho)
        d = sgn * (a * g0[0, 1] + b * g0[0, 0] - y)
        s = sgn * (a * g0[1, 1] + b * g0[1, 0] - v)
        if braking_slack(d, s, kappa) < 0.0:
            return None
    return y, v


def test_braking_backup_certifies_from_every_state_of_the_braking_set() -> None:
    """Theorem V2: where the width condition holds, from every state in K the backup is
    braking-certified, and the certificate holds on dense trajectories under constant and
    bang-bang disturbances at the bound (inside the inner box, end state in K)."""
    from sttcbf_gym.braking import braking_backup, braking_slack, edge_margins

    rng = np.random.default_rng(12)
    checked = 0
    while checked < 1500:
        ax = _random_axis(rng, float(rng.uniform(1.0, 1.2)))
        st0 = _state_in_K(rng, ax)
        if st0 is None:
            continue
        y, v = st0
        dt, U, w, rho, kappa = ax["dt"], ax["U"], ax["w"], ax["rho"], ax["kappa"]
        g0, g1 = ax["gam"](0.0, 2), ax["gam"](dt, 1)
        u = np.empty(1)
        args = (np.array([y]), np.array([v]), np.array([ax["Q"]]), np.array([kappa]), rho, w, dt)
        braking_backup(g0, g1, *args, np.array([-U]), np.array([U]), True, u)
        stay, end = edge_margins(0, float(u[0]), g0, g1, args[0], args[1], ax["Q"], kappa, rho,
                                 w, dt)  # fmt: skip
        assert min(stay, end) >= 0.0, (ax, y, v, stay, end)
        for wseq in (np.full(40, w), np.full(40, -w), w * np.sign(np.sin(np.arange(40) * 0.7))):
            pos = _dense_hold(y, v, float(u[0]), wseq, dt)
            ts = np.linspace(0.0, dt, 41)
            g = np.array([ax["gam"](t, 0)[0] for t in ts])
            c, r = 0.5 * (g[:, 1] + g[:, 0]), 0.5 * (g[:, 1] - g[:, 0])
            assert np.all(np.abs(pos - c) <= rho * r + 1e-12)
            v1 = v + float(u[0]) * dt + float(wseq.sum()) * dt / wseq.size
            gd = ax["gam"](dt, 1)
            for sgn in (1.0, -1.0):
                a, b = 0.5 * (1 + sgn * rho), 0.5 * (1 - sgn * rho)
                d1 = sgn * (a * gd[0, 1] + b * gd[0, 0] - pos[-1])
                s1 = sgn * (a * gd[1, 1] + b * gd[1, 0] - v1)
                assert braking_slack(d1, s1, kappa) >= -1e-12
        checked += 1


def test_braking_width_condition_is_not_vacuous() -> None:
    """Control group: on tubes far below the width condition some states of K have no
    certified backup (the condition is what the theorem needs, not decoration)."""
    from sttcbf_gym.braking import braking_backup, edge_margins

    rng = np.random.default_rng(5)
    failed = 0
    for _ in range(3000):
        ax = _random_axis(rng, 0.25)
        st0 = _state_in_K(rng, ax)
        if st0 is None:
            continue
        dt, U, w, rho, kappa = ax["dt"], ax["U"], ax["w"], ax["rho"], ax["kappa"]
        g0, g1 = ax["gam"](0.0, 2), ax["gam"](dt, 1)
        y, v = np.array([st0[0]]), np.array([st0[1]])
        u = np.empty(1)
        braking_backup(g0, g1, y, v, np.array([ax["Q"]]), np.array([kappa]), rho, w, dt,
                       np.array([-U]), np.array([U]), True, u)  # fmt: skip
        failed += min(edge_margins(0, float(u[0]), g0, g1, y, v, ax["Q"], kappa, rho, w, dt)) < 0
    assert failed > 0


def test_full_braking_keeps_the_braking_set_on_a_dense_trajectory() -> None:
    """The lemma of §10.6: from (d, s) in K, full braking against the worst disturbance and
    a tube edge accelerating towards the mass keeps d - max(0, -s)^2 / (2 kappa) >= 0."""
    from sttcbf_gym.braking import braking_slack, hold_minimum

    U, w, Q, dt = 3.0, 0.6, 0.9, 0.1
    kappa = U - w - Q
    for s0 in (-2.0, -1.0, -0.3, 0.0, 0.5):
        d0 = s0 * s0 / (2.0 * kappa) * (1.0 if s0 < 0 else 0.0) + 1e-3
        # relative acceleration d_ddot = Q_edge(t) + U - w(t) with the edge accelerating
        # towards the mass (-Q) and the disturbance pushing at the bound: exactly kappa
        d, s, h = d0, s0, 1e-4
        low = math.inf
        for _ in range(round(3.0 / h)):
            acc = -Q + U - w
            d, s = d + s * h + 0.5 * acc * h * h, s + acc * h
            low = min(low, braking_slack(d, s, kappa))
        assert low >= -1e-9
        # the hold bound is a lower bound of the distance under d_ddot >= m
        assert hold_minimum(d0, s0, kappa, dt) <= min(d0, d0 + s0 * dt + 0.5 * kappa * dt * dt)


def test_rd2_point_mass_tube_meets_the_braking_conditions() -> None:
    """The degree-2 point mass synthesizes tubes that start at rest and meet Theorem V2's
    conditions for its own input box, disturbance bound and control period."""
    from sttcbf_gym.barrier import inner_box_radius
    from sttcbf_gym.viability import check_braking

    env = PointMassEnv(default_spec(), relative_degree=2, u_max=5.0, disturbance_bound=0.1,
                       control_period=0.05)  # fmt: skip
    tube = env.tube
    assert tube is not None
    _, _, cd, rd = tube.center_radius(0.0, order=1)[:4]
    assert np.allclose(cd, 0.0, atol=1e-6) and np.allclose(rd, 0.0, atol=1e-6)
    rho = inner_box_radius(2.0, 2.0, 2, 0.02)
    rep = check_braking(tube, rho=rho, lo=-np.full(2, 5.0), hi=np.full(2, 5.0), w_bar=0.1,
                        dt=0.05)  # fmt: skip
    assert rep.ok, rep.message()


def test_rd2_shield_refuses_a_doomed_candidate() -> None:
    """The per-step requirement: at the tube centre moving fast towards an edge, holding zero
    input leaves the braking set (negative margin) while the braking backup verifies."""
    env = PointMassEnv(default_spec(), relative_degree=2, u_max=5.0, disturbance_bound=0.1,
                       control_period=0.05)  # fmt: skip
    shield = STTCBFShield(env)
    shield.reset(seed=0)
    assert shield.viability_report is not None and shield.viability_report.ok
    tube = env.tube
    assert tube is not None
    from sttcbf_gym.barrier import inner_box_radius

    c, r = tube.center_radius(0.0, order=0)[:2]
    kappa = 5.0 - 0.1 - float(tube.span_bounds()["accel"].max())
    rho = inner_box_radius(2.0, 2.0, 2, shield.b_margin)
    # towards the upper edge of axis 0 (the tube starts at rest) just inside the braking set
    d = float(c[0] + rho * r[0] - env.y[0])
    env.v[:] = (0.999 * math.sqrt(2.0 * kappa * d), 0.0)
    assert shield.verify_input(np.zeros(2)) < 0.0
    assert shield.verify_input(shield.backup_input()) >= 0.0


def test_batched_shield_checks_theorem_v2_as_the_single_shield_does() -> None:
    """Relative degree 2: a tube that fails braking_width (docs/theory.md §10.6) is refused by
    the batched shield as by the single one (not only flagged step by step), and a start
    outside the braking set K(0) is refused by name; viability=False runs the same set-up."""
    spec = default_spec()
    tube = synthesize_tube(spec, max_rate=1.5, max_accel=1.5)
    single = STTCBFShield(PointMassEnv(spec, 2, 0.05, 3.0, 0.0, tube=tube))
    with pytest.raises(ViabilityError, match="braking_width"):
        single.reset(seed=0)

    def vector(**kw: Any) -> BatchedSTTCBFShield:
        venv = PointMassVectorEnv(spec, 3, relative_degree=2, control_period=0.05, u_max=3.0,
                                  tube=kw.pop("tube", tube), x0=kw.pop("x0", None))
        sh = BatchedSTTCBFShield(venv, **kw)
        sh.reset(seed=0)
        return sh

    with pytest.raises(ViabilityError, match="braking_width"):
        vector().step(np.zeros((3, 2)))
    vector(viability=False).step(np.zeros((3, 2)))  # the check refuses, not the env
    # finding 3's moving tube leaves a mass at rest behind: both shields refuse the start
    # (the single one first by the necessary start_velocity condition); a slower, wider one
    # is admitted by both
    for speed, half, refused in ((1.0, 0.2, True), (0.6, 0.3, False)):
        moving = _moving_tube(speed, half)
        single = STTCBFShield(PointMassEnv(moving.spec, relative_degree=2, u_max=2.0,
                                           tube=moving))  # fmt: skip
        sh = BatchedSTTCBFShield(PointMassVectorEnv(moving.spec, 2, relative_degree=2,
                                                    u_max=2.0, tube=moving))  # fmt: skip
        sh.reset(seed=0)
        if refused:
            with pytest.raises(ViabilityError, match=r"start_velocity|braking_start"):
                single.reset(seed=0)
            with pytest.raises(ViabilityError, match="sub-env 0: braking_start"):
                sh.step(np.zeros((2, 2)))
        else:
            single.reset(seed=0)
            sh.step(np.zeros((2, 2)))
