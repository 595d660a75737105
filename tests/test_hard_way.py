"""The shield tested the hard way (issue 12, acceptance): campaigns of :mod:`sttcbf_gym.stress`.

Every shielded episode must be refused with a named error or safe on the dense trajectory
(the env's own continuous checks and an independent re-check of b >= 0 and of the spec on
the recorded trajectory) with zero unverified steps; the unshielded control groups, on the
same scenarios and policies, must fail, between control instants too. The full run
(10,000 episodes) is ``scripts/hard_way.py``; these run the same function.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox
from sttcbf_gym.stress import (
    KINDS,
    POLICIES,
    dense_violation,
    draw_scenario,
    make_policy,
    run_campaign,
    run_scenario,
)

#: the kinds with a viability theorem (relative degree 1)
RD1 = {k: w for k, w in KINDS.items() if not k.endswith("rd2")}


def _assert_shield_held(out: dict[str, Any]) -> None:
    acc = out["acceptance"]
    sh = out["shielded"]
    assert sum(sh["outcomes"].values()) == sh["episodes"]
    assert set(sh["outcomes"]) <= {"safe", "refused", "violation", "unverified", "crash"}
    assert acc["crashes"] == 0, out["failures"]
    assert acc["violations"] == 0, out["failures"]
    assert acc["silent"] == 0, out["failures"]
    assert acc["unverified_steps"] == 0 and acc["unverified_episodes"] == 0, out["failures"]
    assert sh["outcomes"].get("safe", 0) > 0, "every shielded episode was refused"
    for reason in out["refused_reasons"]:  # named: Class@phase:what failed
        cls, _, what = reason.partition(":")
        assert "@" in cls and what and what != "(no message)", reason


def test_campaign_fast_relative_degree_1() -> None:
    """~20 episodes of the relative-degree-1 generators (point mass, robot): the default
    tier's sample of the acceptance run."""
    out = run_campaign(20, seed=3, weights=RD1, n_sub=6)
    assert out["episodes_run"] == 20
    _assert_shield_held(out)
    assert out["unshielded"]["episodes"] == 4
    assert out["acceptance"]["control_violated"] >= 1  # the control group fails


def test_campaign_fast_relative_degree_2_point_mass() -> None:
    """~20 episodes of the degree-2 point mass, which has a viability theorem now (Theorem
    V2, docs/theory.md §10.6): refused by name or safe, never an unverified step."""
    out = run_campaign(20, seed=0, weights={"point_mass_rd2": 1.0}, n_sub=6)
    _assert_shield_held(out)


@pytest.mark.slow
def test_campaign_few_hundred_episodes() -> None:
    """A few hundred episodes over every generator (relative degree 1 and 2, the UAV too):
    0 violations, 0 unverified steps, 0 silent failures; the control groups violate the
    spec, and some of their violations happen between control instants and show in cost."""
    out = run_campaign(300, seed=12, uav_episodes=2)
    _assert_shield_held(out)
    assert out["acceptance"]["control_violated"] >= out["unshielded"]["episodes"] // 3
    assert out["acceptance"]["control_between_instant_cost"] >= 1
    assert out["unshielded"]["silent"] == 0  # the envs report what they do


@pytest.mark.slow
@settings(max_examples=30, deadline=None)
@given(index=st.integers(0, 10**6), seed=st.integers(0, 2**16))
def test_any_scenario_is_refused_or_safe(index: int, seed: int) -> None:
    """Hypothesis over the scenario family: each shielded episode is refused by name or safe."""
    recs, _ = run_scenario(draw_scenario(seed, index), n_episodes=3, n_sub=6)
    for r in recs:
        if r.shielded:
            assert r.outcome in ("safe", "refused"), r
        else:
            assert r.outcome in ("safe", "refused", "violated") and not r.silent, r


# ------------------------------------------------------------------------------------------
# the checks themselves can fail (independent references)
# ------------------------------------------------------------------------------------------
def _open_spec() -> Spec:
    return Spec.ptras(Box([0, 0], [4, 4]), Box([0, 0], [1, 1]), Box([3, 3], [4, 4]), 8.0)


def _spec() -> Spec:
    X = Box([0.0, 0.0], [4.0, 4.0])
    W = (ReachWindow(Box([0, 0], [1, 1]), 0.0, 0.0), ReachWindow(Box([3, 3], [4, 4]), 2.0, 3.0))
    U = (UnsafeBox(Box([1.5, 1.5], [2.0, 2.0]), np.array([0.5, 0.0]), 0.0, 1.0),)
    return Spec(X, W, U)


def test_dense_violation_sees_each_kind() -> None:
    spec = _spec()
    t = np.linspace(0.0, 1.0, 11)
    line = lambda a, b: a + (np.asarray(b) - np.asarray(a)) * t[:, None]  # noqa: E731
    assert dense_violation(spec, t, line([0.5, 0.5], [1.0, 1.0])) is None
    assert dense_violation(spec, t, line([0.5, 0.5], [4.2, 1.0])) == "outside_X"
    # the box moves right by 0.5 m over [0, 1]: at t = 1 it covers (2, 2.5) x (1.5, 2)
    late = line([2.25, 1.0], [2.25, 1.75])
    assert dense_violation(spec, t[1:], late[1:]) == "unsafe"
    assert dense_violation(spec, t[1:4], late[1:4]) is None  # the box has not arrived yet
    t2 = np.linspace(2.0, 3.0, 11)
    assert dense_violation(spec, t2, np.tile([3.5, 3.5], (11, 1))) is None
    assert dense_violation(spec, t2, np.tile([2.9, 3.5], (11, 1))) == "missed_window"
    assert dense_violation(spec, t2 + 1.5, np.tile([2.9, 3.5], (11, 1))) is None  # after t_c


@pytest.mark.parametrize("name", POLICIES)
def test_policies_give_valid_actions(name: str) -> None:
    from sttcbf_gym.envs.point_mass import PointMassEnv

    env = PointMassEnv(_open_spec(), 1, u_max=2.0)
    pol = make_policy(name, env, np.random.default_rng(0))
    obs, _ = env.reset(seed=0)
    pol.reset()
    for _ in range(5):
        a = pol(obs)
        assert a.shape == (2,) and np.all(np.abs(a) <= 1.0) and np.all(np.isfinite(a))
        obs, *_ = env.step(a)


def test_unknown_policy_and_kind_are_named() -> None:
    from sttcbf_gym.envs.point_mass import PointMassEnv

    env = PointMassEnv(_open_spec(), 1)
    with pytest.raises(ValueError, match="unknown policy 'x'; choose from"):
        make_policy("x", env, np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown scenario kinds"):
        draw_scenario(0, 0, {"robot": 1.0})
    with pytest.raises(ValueError, match="workers must be a positive int"):
        run_campaign(1, workers=0)


def test_time_budget_stops_new_scenarios() -> None:
    out = run_campaign(20, seed=3, time_budget=1e-9)
    assert out["episodes_run"] == 0 and out["scenarios_skipped"] == 4
    assert not out["acceptance"]["ok"]  # nothing ran: nothing was shown


def test_main_prints_the_counts_and_names_bad_options(capsys: pytest.CaptureFixture) -> None:
    import json

    from sttcbf_gym.cli import run_main
    from sttcbf_gym.stress import main

    assert run_main(main, ["--episodes", "-1"], prog="hard_way.py") == 2
    assert "--episodes must be >= 0" in capsys.readouterr().err
    code = run_main(main, ["--episodes", "10", "--time-budget", "1e-9", "--quiet"])
    out = json.loads(capsys.readouterr().out)
    assert out["episodes_requested"] == 10 and out["scenarios_skipped"] == 2
    assert code == 1  # nothing ran, so the acceptance is not shown


@pytest.mark.slow
def test_script_runs() -> None:
    import json

    from strategies import run_script

    proc = run_script("hard_way.py", "--episodes", "5", "--seed", "1", "--quiet")
    out = json.loads(proc.stdout)
    assert out["episodes_run"] == 5
    assert proc.returncode == (0 if out["acceptance"]["ok"] else 1), proc.stderr
