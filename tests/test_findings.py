"""Regression tests for the eight findings of issue 12 that no other file covers, and an
index that every finding has one.

Where each finding is tested:

1. raw action passed through: test_viability.py ``test_thin_start_tube_of_finding_1_*``,
   ``test_finding_1_*``, ``test_all_bounds_infinite_executes_the_backup_not_the_policy``,
   ``test_sampled_starts_near_the_edge_get_viable_tubes``;
2. a1 = 0.7: test_viability.py ``test_finding_2_*``;
3. relative degree 2 without an initial-velocity condition: test_viability.py
   ``test_finding_3_*``; here the edge start the stress campaign found (``test_finding_3_rd2_*``);
4. starts outside C(0): test_continuous_checks.py ``test_finding4_*``;
5. large disturbance, narrow window: test_continuous_checks.py ``test_finding5_*`` (the
   env reports the miss); here the shielded sweep of the disturbance (:func:`
   test_finding_5_shielded_disturbance_sweep_on_a_narrow_window`);
6. UAV at control_period = 0.1: test_viability.py ``test_finding_6_*`` (slow);
7. violations between control instants: test_continuous_checks.py ``test_finding7_*``;
8. success that disagrees with the spec: test_continuous_checks.py ``test_finding8_*``.
"""

from __future__ import annotations

import ast
import copy
import math
from pathlib import Path

import numpy as np
import pytest

from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.spec import Box, ReachWindow, Spec
from sttcbf_gym.stress import SquareWave, dense_violation, make_policy
from sttcbf_gym.viability import ViabilityError, synthesize_viable_tube

HERE = Path(__file__).resolve().parent


def _window_spec() -> Spec:
    """Finding 5's task: a 0.16 m wide waypoint window open for 0.5 s."""
    X = Box([0, 0], [4, 2])
    S = ReachWindow(Box([0, 0], [0.5, 0.5]), 0.0, 0.0)
    W = ReachWindow(Box([1.5, 0.17], [1.66, 0.33]), 1.5, 2.0)
    T = ReachWindow(Box([3.0, 0.0], [3.5, 0.5]), 4.0, 4.0)
    return Spec(X, (S, W, T))


def _shielded_episode(env: PointMassEnv, policy: str, seed: int) -> tuple[str, float]:
    """('refused: ...' | 'safe' | what went wrong, dense min of b) of one shielded episode."""
    try:
        sh = STTCBFShield(env, on_unverified="terminate")
        obs, _ = sh.reset(seed=seed)
    except ValueError as exc:  # ViabilityError: named refusal
        assert str(exc).strip()
        return f"refused: {type(exc).__name__}", math.nan
    pol = make_policy(policy, sh, np.random.default_rng(seed))
    pol.reset()
    b_min = math.inf
    while True:
        snap = copy.copy(env)
        obs, _, term, trunc, info = sh.step(pol(obs))
        sub = snap.substeps(info["shield"]["executed_action"], 20)
        ts = snap.t + np.linspace(0.0, snap.control_period, 21)
        b_min = min(b_min, float(env.barrier.value(ts, sub).min()))
        bad = dense_violation(env.task_spec, ts, sub)
        if not info["shield"]["verified"] or info["cost"] or bad:
            return f"unverified={not info['shield']['verified']} cost={info['cost']} {bad}", b_min
        if term or trunc:
            return ("safe" if info["is_success"] else "not_success"), b_min


@pytest.mark.parametrize(
    "mode", [pytest.param("random", marks=pytest.mark.slow), "worst", "callable"]
)  # (random: about 40 s; the other two modes keep the finding in the fast suite)
def test_finding_5_shielded_disturbance_sweep_on_a_narrow_window(mode: str) -> None:
    """Finding 5: on a 0.16 m window the shield let b < 0 from a disturbance of 0.15 u_max
    and missed the window at 0.4 u_max, silently. Now each disturbance level is refused by
    name (no viable tube, or the shield's viability check at reset) or kept: b >= 0 on 20
    exact sub-steps of every period, the window met, no unverified step."""
    spec, u_max, dt = _window_spec(), 2.0, 0.05
    outcomes = {}
    for frac in (0.0, 0.05, 0.15, 0.25, 0.4):
        w = frac * u_max
        dist = SquareWave(w, 2, np.random.default_rng(1)) if mode == "callable" else mode
        for source in ("env", "viable"):
            try:
                tube = None if source == "env" else synthesize_viable_tube(
                    spec, v_auth=u_max, w_bar=w, dt=dt, x0=spec.initial_set.center)
                env = PointMassEnv(spec, 1, dt, u_max, disturbance_bound=w, tube=tube,
                                   disturbance=dist)  # fmt: skip
            except ValueError as exc:  # InfeasibleSpecError / TubeNotViableError: named
                outcomes[frac, source] = f"refused: {type(exc).__name__}"
                continue
            for policy in ("edge", "steepest"):
                res, b_min = _shielded_episode(env, policy, seed=3)
                assert res == "safe" or res.startswith("refused"), (frac, source, policy, res)
                assert res != "safe" or b_min >= 0.0, (frac, source, policy, b_min)
                outcomes[frac, source, policy] = res
    # the large disturbances cannot be served on this window: refused, never run unsafe
    assert all(v.startswith("refused") for k, v in outcomes.items() if k[0] >= 0.25), outcomes
    assert any(v == "safe" for v in outcomes.values()), outcomes


def _rd2_edge_start() -> tuple[PointMassEnv, STTCBFShield]:
    """Finding 3's remaining case (found by scripts/hard_way.py, seed 0, scenario 36): a
    3-D random spec, relative degree 2, the start 3.9 mm below S's upper z face, at rest,
    no disturbance. It passes the shield's reset checks (b(0, x0) = 0.246, start_velocity),
    yet no candidate of the first step verifies and b falls to about -0.03 within it."""
    from sttcbf_gym.random_specs import random_case

    case = random_case(3, 0, 241916)
    rate = float(case.options["max_rate"])
    accel = case.options.get("max_accel") or rate
    u_max = max(2.0 * rate, accel / 0.3)
    x0 = np.array([8.2723029, 2.13600447, 2.25725393])
    env = PointMassEnv(case.spec, 2, 0.1741957015246971, u_max, x0=x0)
    return env, STTCBFShield(env, on_unverified="terminate")


def _rd2_first_step(env: PointMassEnv, sh: STTCBFShield) -> tuple[dict, float]:
    snap = copy.copy(env)
    _, _, term, _, info = sh.step(np.zeros(3))  # the zero policy: the min-norm controller
    sub = snap.substeps(info["shield"]["executed_action"], 20)
    ts = snap.t + np.linspace(0.0, snap.control_period, 21)
    return {**info, "terminated": term}, float(env.barrier.value(ts, sub).min())


def test_finding_3_rd2_edge_start_is_never_silent() -> None:
    """If that first step leaves the tube, it is flagged and the episode ends with cost."""
    try:
        env, sh = _rd2_edge_start()
    except ValueError as exc:  # no tube meets the braking conditions there (§10.6): named
        assert "no certified tube" in str(exc)
        return
    try:
        sh.reset(seed=0)
    except ValueError as exc:  # a named refusal at reset is the other correct outcome
        assert "start" in str(exc)
        return
    info, b_min = _rd2_first_step(env, sh)
    if b_min < 0.0 or not info["shield"]["verified"]:
        assert not info["shield"]["verified"] and info["cost"] == 1.0
        assert info["terminated"] and info["spec"]["violation"] == "unverified"


def test_finding_3_rd2_edge_start_is_refused_or_safe() -> None:
    """What issue 12 asks: refused at reset by name, or a verified first step with b >= 0.
    The degree-2 point mass now synthesizes only tubes that meet Theorem V2's conditions
    (docs/theory.md §10.6): at this control period (0.174 s) its half-width floor exceeds the
    spec's windows, so the env is refused at construction by name; a start it accepts is
    refused by the first-period check or safe."""
    try:
        env, sh = _rd2_edge_start()
    except ValueError as exc:
        assert "no certified tube" in str(exc) and "min_width" in str(exc)
        return
    try:
        sh.reset(seed=0)
    except ViabilityError as exc:
        assert "no input verifies the first period" in str(exc) or "braking" in str(exc)
        return
    info, b_min = _rd2_first_step(env, sh)
    assert info["shield"]["verified"] and b_min >= 0.0, (info["shield"], b_min)


@pytest.mark.slow
@pytest.mark.parametrize("index", [6, 10])
def test_finding_3_rd2_campaign_failures_now_refused_or_safe(index: int) -> None:
    """Scenarios of the degree-2 campaign (scripts/hard_way.py --kind point_mass_rd2, seed 0)
    that had unverified steps (6: worst-case disturbance, uniform start) and b < 0 in a
    flagged step (10) before the braking certificate (docs/theory.md §10.6): every episode is
    now refused by name or safe on the dense trajectory with zero unverified steps."""
    from sttcbf_gym import stress

    scn = stress.draw_scenario(0, index, {"point_mass_rd2": 1.0})
    recs, _ = stress.run_scenario(scn)
    for rec in recs:
        if rec.shielded:
            assert rec.outcome in ("safe", "refused"), (rec.outcome, rec.reason, rec.policy)
            assert rec.unverified_steps == 0
            assert rec.outcome != "refused" or rec.reason


def test_every_finding_has_a_regression_test() -> None:
    """Each finding k = 1..8 of issue 12 is named by at least one test function."""
    names: list[str] = []
    for path in HERE.glob("test_*.py"):
        tree = ast.parse(path.read_text())
        names += [n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)
                  and n.name.startswith("test_")]  # fmt: skip
    for k in range(1, 9):
        assert any(f"finding{k}" in n or f"finding_{k}" in n for n in names), k
