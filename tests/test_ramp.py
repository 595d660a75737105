"""The ramp box of relative degree 2 under an input-rate limit (docs/theory.md §7.11).

``braking.ramp_slack`` is checked against a dense integration of the worst-case ramp (an
independent reference: a fine time step, not the closed form), ``braking.ramp_bound``
against a dense grid of inputs, and the shield against the UAV payload at a 0.1 s control
period, where its episodes met steps that nothing verified before the ramp box (with a
control group: the same episodes with ``ramp_box=False``).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sttcbf_gym.braking import braking_slack, ramp_bound, ramp_end_slack, ramp_slack


def _axis(seed: int) -> dict[str, float]:
    """A random axis: symmetric input box U, disturbance w, tube acceleration Q, period dt,
    rate limit (1-8 periods from one end of the box to the other), state (d, s, u)."""
    rng = np.random.default_rng(seed)
    U = float(rng.uniform(1.0, 5.0))
    w, Q = (float(v) * U for v in rng.uniform(0.0, 0.3, 2))
    dt = float(rng.uniform(0.02, 0.2))
    rate = 2.0 * U / float(rng.uniform(1.0, 8.0))
    return {"U": U, "w": w, "Q": Q, "dt": dt, "rate": rate, "kappa": U - w - Q,
            "d": float(rng.uniform(0.0, 1.0)), "s": float(rng.uniform(-2.0, 1.0)),
            "u": float(rng.uniform(-U, U))}  # fmt: skip


def _worst_ramp_minimum(ax: dict[str, float], sgn: float, h: float = 1e-4) -> float:
    """min over time of the distance to edge sgn when the input ramps from ax["u"] to that
    edge's brake by ax["rate"] per period and then brakes until the distance stops falling,
    with the tube edge accelerating towards the mass (Q) and the disturbance pushing at the
    bound (w): Euler steps of h, exact within a period (constant acceleration)."""
    U, w, Q, dt, rate = ax["U"], ax["w"], ax["Q"], ax["dt"], ax["rate"]
    brake = -U if sgn > 0 else U
    d, s, u, low = ax["d"], ax["s"], ax["u"], ax["d"]
    n = max(1, round(dt / h))
    while True:
        u = max(brake, u - rate) if sgn > 0 else min(brake, u + rate)
        acc = -Q - sgn * u - w
        for _ in range(n):  # (one period)
            d, s = d + s * (dt / n) + 0.5 * acc * (dt / n) ** 2, s + acc * (dt / n)
            low = min(low, d)
        if u == brake and s >= 0.0:
            return low


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sgn=st.sampled_from([1.0, -1.0]))
def test_ramp_slack_is_the_worst_case_minimum_distance(seed: int, sgn: float) -> None:
    """Against the worst case (tube edge and disturbance at their bounds towards the mass,
    full braking then exactly kappa) the ramp slack is the trajectory's minimum distance,
    up to the integration step: sound (slack >= 0 implies the distance stays >= 0) and not
    vacuous (a negative slack is a real crossing)."""
    ax = _axis(seed)
    slack = ramp_slack(ax["d"], ax["s"], sgn, ax["u"], ax["kappa"], -ax["U"], ax["U"],
                       ax["rate"], ax["w"], ax["dt"])  # fmt: skip
    assert slack == pytest.approx(_worst_ramp_minimum(ax, sgn), abs=1e-6)


def test_ramp_slack_without_a_rate_limit_is_the_braking_slack() -> None:
    for seed in range(200):
        ax = _axis(seed)
        for sgn in (1.0, -1.0):
            got = ramp_slack(ax["d"], ax["s"], sgn, ax["u"], ax["kappa"], -ax["U"], ax["U"],
                             math.inf, ax["w"], ax["dt"])  # fmt: skip
            assert got == braking_slack(ax["d"], ax["s"], ax["kappa"])


def test_ramp_slack_counts_the_ramp() -> None:
    """Far from the brake the ramp costs distance: the same state with the input at the
    other end of the box has a smaller slack than with the input at the brake."""
    U, w, Q, dt = 2.0, 0.6, 0.6, 0.1
    at_brake = ramp_slack(0.3, -0.2, 1.0, -U, U - w - Q, -U, U, 0.5, w, dt)
    at_far_end = ramp_slack(0.3, -0.2, 1.0, U, U - w - Q, -U, U, 0.5, w, dt)
    assert at_brake == braking_slack(0.3, -0.2, U - w - Q)
    assert at_far_end < at_brake - 0.1


def _tube_at(c: float, r: float, cd: float, rd: float) -> np.ndarray:
    """gamma of one axis (rows value, rate; columns gamma_L, gamma_U)."""
    return np.array([[c - r, c + r], [cd - rd, cd + rd]])


@pytest.mark.parametrize("seed", range(40))
def test_ramp_bound_is_the_edge_of_the_admissible_inputs(seed: int) -> None:
    """ramp_bound against a dense grid of 4,001 held inputs: every input on its side of the
    bound keeps the end state's ramp slack >= 0, and none more than one grid step past it
    does; where no input keeps it, the bound is that edge's brake."""
    rng = np.random.default_rng(seed)
    U, w, Q, dt, rate, radius = 2.0, 0.6, 0.6, 0.1, 0.5, 0.54
    kappa = U - w - Q
    gam1 = _tube_at(0.0, float(rng.uniform(0.3, 1.0)), float(rng.uniform(-0.5, 0.5)),
                    float(rng.uniform(-0.2, 0.2)))  # fmt: skip
    y = np.array([float(rng.uniform(-0.3, 0.3))])
    v = np.array([float(rng.uniform(-0.8, 0.8))])
    grid = np.linspace(-U, U, 4001)
    for sgn in (1.0, -1.0):
        args = (gam1, y, v, kappa, radius, -U, U, rate, w, dt)
        bound = ramp_bound(0, sgn, *args)
        ok = np.array([ramp_end_slack(0, sgn, float(u), *args) >= 0.0 for u in grid])
        inside = grid <= bound if sgn > 0 else grid >= bound
        if ok.any():
            assert ok[inside].all()
            step = grid[1] - grid[0]
            past = grid > bound + step if sgn > 0 else grid < bound - step
            assert not ok[past].any()
        else:  # nothing keeps the edge: the bound is that edge's brake
            assert bound == (-U if sgn > 0 else U)


_UAV_FAILED_AT_01 = (1000015, 1000079, 1000101)  # seed 0: flagged unverified without it


@pytest.mark.parametrize("index", _UAV_FAILED_AT_01)
def test_uav_at_a_tenth_of_a_second_is_served_with_the_ramp_box(
    index: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three UAV scenarios of the hard-way generator (seed 0, control period 0.1 s) whose
    bang-bang episode met a step that nothing verified: with the ramp box every shielded
    episode is safe on the dense trajectory; without it (control group) one is not."""
    pytest.importorskip("pybullet")
    from sttcbf_gym import stress
    from sttcbf_gym.shields import STTCBFShield

    scn = stress.draw_scenario(0, index, {"uav": 1.0})
    assert scn.control_period == 0.1
    recs, _ = stress.run_scenario(scn, n_episodes=2)
    assert [r.outcome for r in recs if r.shielded] == ["safe"], recs
    monkeypatch.setattr(stress, "STTCBFShield", functools.partial(STTCBFShield, ramp_box=False))
    recs, _ = stress.run_scenario(scn, n_episodes=2)
    assert [r.outcome for r in recs if r.shielded] != ["safe"], recs


def test_ramp_box_option_is_checked_and_reported() -> None:
    pytest.importorskip("pybullet")
    from sttcbf_gym.envs.layouts import default_spec
    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv
    from sttcbf_gym.envs.point_mass import PointMassEnv
    from sttcbf_gym.shields import STTCBFShield

    env = MultiUAVPayloadEnv()
    try:
        with pytest.raises(ValueError, match="ramp_box must be True or False"):
            STTCBFShield(env, ramp_box="yes")  # type: ignore[arg-type]
        on, off = STTCBFShield(env), STTCBFShield(env, ramp_box=False)
        assert on.ramp_radius == pytest.approx(0.5419820129537121)
        assert off.ramp_radius is None
    finally:
        env.close()
    # no rate limit (the degree-2 point mass has the braking certificate): no ramp box
    pm = STTCBFShield(PointMassEnv(default_spec(), relative_degree=2, u_max=5.0))
    assert pm.ramp_radius is None
