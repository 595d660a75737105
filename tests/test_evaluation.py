"""Tests of sttcbf_gym.evaluation: Wilson intervals, episode metrics, evaluate_policy, reports."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import sttcbf_gym  # noqa: F401  (registers the environments)
from sttcbf_gym.evaluation import (
    EpisodeRecorder,
    compute_metrics,
    evaluate_policy,
    format_table,
    main,
    wilson_interval,
    write_report,
)
from sttcbf_gym.shields import STTCBFShield

ROBOT = "OmniRobotPTRAS-v0"
UAV = "MultiUAVPayload-v0"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
Z95 = 1.959963984540054


# ------------------------------------------------------------------------------------------
# Wilson score intervals
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [
        # textbook values (e.g. statsmodels proportion_confint(method="wilson"))
        (8, 10, 0.4901625, 0.9433178),
        (1, 2, 0.0945312, 0.9054688),
        (500, 500, 500 / (500 + Z95**2), 1.0),
        (0, 500, 0.0, Z95**2 / (500 + Z95**2)),
    ],
)
def test_wilson_known_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got[0] == pytest.approx(lo, abs=2e-7)
    assert got[1] == pytest.approx(hi, abs=2e-7)


def test_wilson_matches_scipy() -> None:
    from scipy.stats import binomtest

    for k, n in [(0, 1), (3, 7), (50, 100), (499, 500), (12, 13)]:
        for conf in (0.9, 0.95, 0.99):
            ref = binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
            lo, hi = wilson_interval(k, n, conf)
            assert lo == pytest.approx(ref.low, abs=1e-12)
            assert hi == pytest.approx(ref.high, abs=1e-12)


def test_wilson_edge_cases() -> None:
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    # 500 / 500 clears the acceptance bar of 0.99; 499 / 500 does not
    assert wilson_interval(500, 500)[0] > 0.99 > wilson_interval(499, 500)[0]
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    with pytest.raises(ValueError):
        wilson_interval(1, 2, confidence=1.0)
    with pytest.raises(TypeError):
        wilson_interval(0.5, 2)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------
# hand-made episodes
# ------------------------------------------------------------------------------------------
def _info(
    t: float,
    *,
    success: bool = False,
    cost: float = 0.0,
    violation: str | None = None,
    b: float = 0.5,
    reach_time: float | None = None,
    shield: dict[str, Any] | None = None,
) -> dict[str, Any]:
    info: dict[str, Any] = {
        "is_success": success,
        "cost": cost,
        "t": t,
        "spec": {
            "reached": reach_time is not None,
            "reach_time": reach_time,
            "violated": cost > 0,
            "violation": violation,
            "min_clearance": 0.3,
            "b": b,
        },
    }
    if shield is not None:
        info["shield"] = shield
    return info


def _sh(intervened: bool, corr: float, status: str = "optimal") -> dict[str, Any]:
    return {
        "intervened": intervened,
        "correction_norm": corr,
        "status": status,
        "verified": True,
    }


def test_metrics_on_synthetic_episodes() -> None:
    dt = 0.5
    # satisfying episode: three steps, reaches at t = 1.5, the shield corrects twice
    good = EpisodeRecorder(seed=1, control_period=dt)
    good.start(_info(0.0, b=0.4))
    good.step(1.0, False, False, _info(0.5, b=0.3, shield=_sh(True, 0.2)), np.array([3.0, 4.0]))
    good.step(
        1.0, False, False, _info(1.0, b=0.2, shield=_sh(True, 0.4, "relaxed")), np.array([0.0, 1.0])
    )
    good.step(
        10.0,
        True,
        False,
        _info(1.5, success=True, b=0.25, reach_time=1.5, shield=_sh(False, 0.0)),
        np.array([0.0, 0.0]),
    )
    g = good.finish()
    assert g.satisfied and g.success and not g.violated and g.violation is None
    assert g.steps == 3 and g.reach_time == 1.5 and g.duration == 1.5
    assert g.min_b == pytest.approx(0.2)
    assert g.input_sup == pytest.approx(5.0)
    assert g.input_integral == pytest.approx((5.0 + 1.0 + 0.0) * dt)
    assert g.interventions == 2 and g.qp_relaxed == 1
    assert g.correction_sum == pytest.approx(0.6) and g.correction_max == pytest.approx(0.4)
    assert g.episode_return == pytest.approx(12.0)

    # violating episode: enters an unsafe box on its second step (terminal)
    bad = EpisodeRecorder(seed=2, control_period=dt)
    bad.start(_info(0.0, b=0.4))
    bad.step(0.0, False, False, _info(0.5, b=-0.1), np.array([1.0, 0.0]))
    bad.step(
        -10.0, True, False, _info(1.0, cost=1.0, violation="unsafe", b=-0.6), np.array([2.0, 0.0])
    )
    v = bad.finish()
    assert v.violated and not v.satisfied and v.violation == "unsafe"
    assert v.violation_steps == 1 and v.min_b == pytest.approx(-0.6)
    assert v.reach_time is None and not v.reached
    assert v.interventions == 0 and v.input_sup == pytest.approx(2.0)

    m = compute_metrics([g, v])
    assert m.n_episodes == 2 and m.n_steps == 5
    assert m.satisfied == 1 and m.satisfaction_rate == 0.5
    assert m.satisfaction_ci == wilson_interval(1, 2)
    assert m.violated == 1 and m.violation_rate == 0.5
    assert m.violations_by_type == {"unsafe": 1}
    assert m.mean_reach_time == 1.5 and m.max_reach_time == 1.5
    assert m.min_b == pytest.approx(-0.6)
    assert m.sup_input_norm == pytest.approx(5.0)
    assert m.mean_input_integral == pytest.approx((3.0 + 1.5) / 2)
    assert m.interventions == 2 and m.intervention_rate == pytest.approx(2 / 5)
    assert m.mean_correction == pytest.approx(0.6 / 5)
    assert m.mean_correction_when_intervened == pytest.approx(0.3)
    assert m.qp_infeasible == 1 and m.policy_errors == 0
    assert m.mean_return == pytest.approx((12.0 - 10.0) / 2)


def test_policy_error_and_intersample_violation_are_unsatisfied() -> None:
    rec = EpisodeRecorder(seed=0, control_period=0.1)
    rec.start(_info(0.0))
    rec.step(0.0, False, False, _info(0.1), np.zeros(2))
    rec.fail("ValueError: |e| >= 1")
    e = rec.finish()
    assert not e.satisfied and not e.violated and e.error
    rec = EpisodeRecorder(seed=0, control_period=0.1)
    rec.start(_info(0.0))
    rec.step(
        10.0,
        True,
        False,
        _info(0.1, success=True, reach_time=0.1),
        np.zeros(2),
        dense_b=np.array([0.2, -0.05, 0.1]),
        intersample_violation="unsafe",
    )
    e = rec.finish()
    assert e.success and e.violated and not e.satisfied
    assert e.violation == "intersample_unsafe" and e.min_b == pytest.approx(-0.05)


def _run_by_hand(env: gym.Env, action: np.ndarray, options: dict[str, Any]) -> Any:
    base = env.unwrapped
    rec = EpisodeRecorder(seed=0, control_period=base.control_period)
    _, info = env.reset(seed=0, options=options)
    rec.start(info)
    while True:
        _, r, term, trunc, info = env.step(action)
        sh = info.get("shield")
        a_exec = sh["executed_action"] if sh is not None else action
        rec.step(r, term, trunc, info, base.action_to_input(a_exec), base.action_to_input(action))
        if term or trunc:
            return rec.finish()


def test_hand_made_robot_episodes_violate_and_satisfy() -> None:
    # full speed along +x from (0.8, 0.5), heading 0: straight into U1 = [1.5, 2.5] x [0, 2.2]
    env = gym.make(ROBOT)
    opts = {"x0": [0.8, 0.5], "theta0": 0.0}
    e = _run_by_hand(env, np.array([1.0, 0.0, 0.0]), opts)
    assert e.violated and not e.satisfied and e.violation == "unsafe"
    assert e.steps <= 10 and e.min_b < 0.0
    assert e.input_sup == pytest.approx(2.0)  # v_max = 2 m/s
    # the same start with the shield and the zero action (min-norm STT-CBF): satisfied
    sh = STTCBFShield(gym.make(ROBOT))
    e = _run_by_hand(sh, np.zeros(3), opts)
    assert e.satisfied and not e.violated and e.reached and e.reach_time <= 8.0 + 1e-9
    assert e.min_b >= 0.0 and e.interventions > 0
    assert e.policy_input_sup == 0.0 < e.input_sup
    env.close()
    sh.close()


# ------------------------------------------------------------------------------------------
# evaluate_policy
# ------------------------------------------------------------------------------------------
def _consistent(res: Any) -> None:
    m, eps = res.metrics, res.episodes
    assert m.n_episodes == len(eps) and m.n_steps == sum(e.steps for e in eps)
    assert m.satisfied == sum(e.satisfied for e in eps)
    assert m.satisfaction_rate == pytest.approx(m.satisfied / m.n_episodes)
    assert m.satisfaction_ci[0] <= m.satisfaction_rate <= m.satisfaction_ci[1]
    assert m.violated == sum(e.violated for e in eps)
    assert sum(m.violations_by_type.values()) == m.violated
    for e in eps:
        assert not (e.satisfied and e.violated)
        assert e.satisfied == (e.success and not e.violated and e.error is None)
    assert [e.seed for e in eps] == list(range(res.config["seed"], res.config["seed"] + len(eps)))


def test_evaluate_builtins_with_and_without_shield(tmp_path: Path) -> None:
    shielded = evaluate_policy("random", ROBOT, n_episodes=3, seed=7, shield=True)
    _consistent(shielded)
    m = shielded.metrics
    assert shielded.shielded and m.satisfied == 3 and m.violated == 0
    assert m.min_b >= 0.0  # includes the inter-sample samples
    assert shielded.config["intersample"] > 0
    assert 0.0 < m.intervention_rate <= 1.0 and m.qp_infeasible >= 0
    base = gym.make(ROBOT).unwrapped
    assert m.sup_input_norm <= float(np.linalg.norm(base.input_upper)) + 1e-9
    # a constant full-speed action without the shield leaves X quickly
    straight = evaluate_policy(
        lambda obs: np.array([1.0, 0.0, 0.0]),
        ROBOT,
        n_episodes=3,
        seed=7,
        shield=False,
        name="straight",
    )
    _consistent(straight)
    assert straight.metrics.violated == 3 and straight.metrics.satisfied == 0
    assert straight.metrics.interventions == 0

    table = format_table([shielded, straight])
    assert "random [shield]" in table and "straight [no shield]" in table
    files = write_report([shielded, straight], tmp_path)
    data = json.loads(Path(files["json"]).read_text())
    assert [r["name"] for r in data["results"]] == ["random", "straight"]
    assert data["results"][0]["metrics"]["satisfied"] == 3
    assert len(data["results"][1]["episodes"]) == 3
    with open(files["csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and rows[1]["violated"] == "3"
    with open(files["episodes_csv"]) as fh:
        assert len(list(csv.DictReader(fh))) == 6
    for key in ("trajectories", "satisfaction"):
        assert Path(files[key]).read_bytes()[:8] == PNG_MAGIC


def test_evaluate_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["--policy", "zero", "--episodes", "2", "--out", str(out), "--no-plots"]) == 0
    printed = capsys.readouterr().out
    assert "min-norm STT-CBF (zero) [shield]" in printed
    assert (out / "evaluation.json").is_file() and (out / "evaluation.csv").is_file()


@pytest.mark.skipif(UAV not in gym.registry, reason=f"{UAV} is not registered yet")
def test_evaluate_uav_builtin(tmp_path: Path) -> None:
    res = evaluate_policy("zero", UAV, n_episodes=1, seed=0, shield=True, keep_trajectories=1)
    _consistent(res)
    assert res.trajectories and res.trajectories[0].positions.shape[1] == 3
    files = write_report([res], tmp_path)
    assert Path(files["trajectories"]).read_bytes()[:8] == PNG_MAGIC
