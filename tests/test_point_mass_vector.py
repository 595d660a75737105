"""PointMassVectorEnv: N rows of the point-mass model equal N single envs, bit for bit."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.disturbance import worst_case
from sttcbf_gym.envs.motion_check import check_motion
from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.envs.point_mass_model import (
    PointMassModel,
    check_row,
    envelope_clear,
    hold_times_row,
    motion_bounds,
    verdict,
    worst_knots,
)
from sttcbf_gym.envs.point_mass_vector import PointMassVectorEnv
from sttcbf_gym.spec import Box, ReachWindow, Spec, UnsafeBox
from sttcbf_gym.tube import synthesize_tube

N = 5


def _spec() -> Spec:
    """Short episodes (1.5 s = 30 steps), a window, a moving unsafe box and a tight X, so that
    random actions end some episodes early (outside X) and some rows need the rigorous check."""
    X = Box([0.0, 0.0], [1.6, 1.0])
    S = ReachWindow(Box([0.0, 0.0], [0.5, 0.5]), 0.0, 0.0)
    W = ReachWindow(Box([0.0, 0.0], [1.1, 0.7]), 0.5, 0.8)
    T = ReachWindow(Box([0.9, 0.2], [1.4, 0.7]), 1.5, 1.5)
    U = UnsafeBox(Box([1.3, 0.75], [1.5, 0.95]), velocity=[-0.2, 0.0], t_start=0.2, t_end=1.2)
    return Spec(X, (S, W, T), (U,))


@cache
def _tubes(rd: int) -> Any:
    spec = _spec()
    kw = {"max_rate": 1.0} if rd == 1 else {"max_rate": 1.0, "max_accel": 0.6}
    return spec, synthesize_tube(spec, x0=spec.initial_set.center, initial_barrier=0.25, **kw)


def _make(
    rd: int, mode: str, vec_kw: dict[str, Any] | None = None, **kw: Any
) -> tuple[list[PointMassEnv], PointMassVectorEnv]:
    spec, tube = _tubes(rd)
    args = {"relative_degree": rd, "u_max": 2.0, "disturbance_bound": 0.3,
            "disturbance": mode, "tube": tube, **kw}
    singles = [PointMassEnv(spec, **args) for _ in range(N)]
    return singles, PointMassVectorEnv(spec, N, **args, **(vec_kw or {}))


def _same_info(single: dict[str, Any], vec: dict[str, Any], i: int) -> None:
    """Row i of the batched info equals the single env's info (keys and masks too)."""
    for key, val in single.items():
        assert vec[f"_{key}"][i], key
        if key == "spec":
            sp = vec["spec"]
            for k2, v2 in val.items():
                assert sp[f"_{k2}"][i], k2
                if k2 == "missed_windows":
                    assert np.flatnonzero(sp[k2][i]).tolist() == v2
                else:
                    assert sp[k2][i] == v2, (k2, sp[k2][i], v2)
        else:
            assert vec[key][i] == val, (key, vec[key][i], val)
    for key in vec:
        if not key.startswith("_") and key not in single:
            assert not vec[f"_{key}"][i], key


@pytest.mark.parametrize("mode", ["random", "worst"])
@pytest.mark.parametrize("rd", [1, 2])
def test_vector_equals_single_envs(rd: int, mode: str) -> None:
    singles, vec = _make(rd, mode)
    obs, info = vec.reset(seed=7)
    for i, env in enumerate(singles):
        o, inf = env.reset(seed=7 + i)
        np.testing.assert_array_equal(obs[i], o)
        _same_info(inf, info, i)
    rng = np.random.default_rng(rd)
    ended = np.zeros(N, dtype=bool)
    ends = resets = costs = 0
    for _ in range(80):
        act = rng.uniform(-1, 1, (N, 2))
        obs, rew, term, trunc, info = vec.step(act)
        for i, env in enumerate(singles):
            if ended[i]:
                o, inf = env.reset()
                r, te, tr = 0.0, False, False
                resets += 1
            else:
                o, r, te, tr, inf = env.step(act[i])
                costs += inf["cost"] > 0
            np.testing.assert_array_equal(obs[i], o)
            assert (rew[i], term[i], trunc[i]) == (r, te, tr)
            _same_info(inf, info, i)
            np.testing.assert_array_equal(vec.shield_states()[0][i], env.shield_state()[0])
            assert vec.shield_times()[i] == env.t
            tubes, slot = vec.shield_tubes()
            np.testing.assert_array_equal(tubes[slot[i]].coef, env.tube.coef)
            ended[i] = te or tr
            ends += te
    assert resets >= N and ends >= 1  # autoresets happened, some episodes ended early
    assert costs >= 1  # violations: only the motion check (not its screen) reports them
    assert vec.autoreset_pending.tolist() == ended.tolist()


def test_rigorous_rows_are_exercised() -> None:
    """The screen leaves some periods to check_motion (else the equality test would not
    cover that path) and clears most of them."""
    spec, tube = _tubes(1)
    model = PointMassModel(spec, 1, 0.05, 2.0, 0.3, tube, None, "random")
    rng = np.random.default_rng(0)
    cleared = flagged = 0
    for _ in range(400):
        y0 = rng.uniform(spec.X.lower, spec.X.upper)
        y1 = y0 + rng.uniform(-0.1, 0.1, 2)
        V = np.full(2, 2.3)
        t0 = float(rng.integers(0, 30)) * 0.05
        ok = envelope_clear(y0, y1, V, t0, t0 + 0.05, *model.sets.args())
        cleared += ok
        flagged += not ok
    assert cleared > 0 and flagged > 0


def test_screen_never_clears_a_violating_period() -> None:
    """Independent reference: dense samples of a motion within the speed bound; whenever one
    leaves X, enters the unsafe box or leaves an active window, the screen does not clear."""
    spec, tube = _tubes(1)
    model = PointMassModel(spec, 1, 0.05, 2.0, 0.3, tube, None, "random")
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 201)[:, None]
    bad_seen = 0
    for _ in range(3000):
        t0 = float(rng.uniform(0.0, 1.5))
        h = 0.05
        y0 = rng.uniform(spec.X.lower - 0.05, spec.X.upper + 0.05)
        vel = rng.uniform(-2, 2, 2)
        wig = rng.uniform(-0.3, 0.3, 2)
        # y(t0 + s h) = y0 + s h vel + wig h sin(pi s) / pi: |y_dot| <= |vel| + |wig|
        path = y0 + s * h * vel + wig * h * np.sin(np.pi * s) / np.pi
        V = np.abs(vel) + np.abs(wig)
        ts = t0 + s[:, 0] * h
        def inside(p: np.ndarray, lo: Any, hi: Any) -> np.ndarray:
            return np.all((p >= lo) & (p <= hi), axis=-1)

        bad = not inside(path, spec.X.lower, spec.X.upper).all()
        for u in spec.unsafe:  # open boxes
            off = u.offset(ts)
            bad |= bool(np.any(np.all((path > u.box.lower + off) & (path < u.box.upper + off),
                                      axis=-1)))
        for w in spec.windows:
            act = (ts >= w.t_start) & (ts <= w.t_end)
            bad |= not inside(path[act], w.box.lower, w.box.upper).all()
        if bad:
            bad_seen += 1
            assert not envelope_clear(y0, path[-1], V, t0, t0 + h, *model.sets.args())
    assert bad_seen > 100


@pytest.mark.parametrize("mode", ["random", "worst"])
@pytest.mark.parametrize("rd", [1, 2])
def test_compiled_check_row_equals_check_motion(rd: int, mode: str) -> None:
    """The compiled row check (the motion-check loop driven by the compiled positions) gives
    check_motion's verdict driven from Python by the same positions, on periods that start
    near the sets' boundaries (many need bisection)."""
    spec, tube = _tubes(rd)
    model = PointMassModel(spec, rd, 0.05, 2.0, 0.3, tube, None, mode)
    rng = np.random.default_rng(11)
    hold = np.empty(11)
    nontrivial = 0
    for _ in range(300):
        t0 = float(rng.integers(0, 29)) * 0.05
        y0 = rng.uniform(spec.X.lower - 0.02, spec.X.upper + 0.02)
        v0 = rng.uniform(-1, 1, 2) if rd == 2 else np.zeros(2)
        u = rng.uniform(-2, 2, 2)
        om, ph = rng.uniform(0.5, 3.0, 2), rng.uniform(0, 6.28, 2)
        hold_times_row(t0, t0 + 0.05, hold)
        knots = None if mode == "random" else model.knots(y0, v0, u, hold,
                                                          model.centres(tube, hold))
        at = model.position_fn(y0, v0, u, t0, om, ph, hold, knots)
        y1 = at(t0 + 0.05)
        V, A = np.empty(2), np.empty(2)
        has_A = motion_bounds(u, v0, 0.3, 0.05, rd, mode == "random", V, A)
        ref = check_motion(spec.X, spec.unsafe, spec.windows, t0, t0 + 0.05, y0, y1, V,
                           position=at, accel_bound=A if has_A else None)
        res, miss = np.empty(3, dtype=np.int64), np.empty(len(spec.windows), dtype=bool)
        KY, KV, KW = knots if knots is not None else (np.empty((11, 2)),) * 2 + (
            np.empty((10, 2)),)
        check_row(model.mode, y0, v0, u, om, ph, 0.3, t0, t0 + 0.05, rd, hold, KY, KV, KW,
                  y1, V, A, has_A, *model.sets.args(), res, miss, model.scratch)
        assert verdict(res, miss) == ref
        nontrivial += ref.violated
    assert nontrivial > 30


@pytest.mark.parametrize("rd", [1, 2])
def test_compiled_worst_case_is_minus_sign_of_barrier_gradient(rd: int) -> None:
    """worst_knots' w = w_bar copysign(1, y - c) equals disturbance.worst_case on the
    barrier's gradient (STTBarrier.derivatives) at every hold instant."""
    spec, tube = _tubes(rd)
    bar = STTBarrier(tube, 2.0, 2.0)
    model = PointMassModel(spec, rd, 0.05, 2.0, 0.3, tube, None, "worst")
    rng = np.random.default_rng(5)
    for _ in range(50):
        t0 = float(rng.uniform(0.0, 1.4))
        hold = np.empty(11)
        hold_times_row(t0, t0 + 0.05, hold)
        c, r = tube.center_radius(t0, 0)[:2]
        y0 = c + rng.uniform(-0.8, 0.8, 2) * r
        v0 = rng.uniform(-0.5, 0.5, 2) if rd == 2 else np.zeros(2)
        u = rng.uniform(-2, 2, 2)
        KY, KV, KW = np.empty((11, 2)), np.empty((11, 2)), np.empty((10, 2))
        worst_knots(y0, v0, u, hold, model.centres(tube, hold), 0.3, rd, KY, KV, KW)
        for j in range(10):
            b_x = bar.derivatives(min(hold[j], tube.t_c), KY[j], order=1).b_x
            np.testing.assert_array_equal(KW[j], worst_case(b_x, 0.3))


def test_spaces_and_shield_members() -> None:
    singles, vec = _make(2, "random")
    env = singles[0]
    assert vec.single_observation_space == env.observation_space
    assert vec.single_action_space == env.action_space
    assert vec.observation_space.shape == (N, 5) and vec.action_space.shape == (N, 2)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (N, 5) and obs.dtype == np.float32 and obs in vec.observation_space
    X, P = vec.shield_states()
    assert X.shape == (N, 4) and P.shape == (N, 0) and P.dtype == np.float64
    x, p = env.shield_state()
    env.reset(seed=0)
    x, p = env.shield_state()
    np.testing.assert_array_equal(X[0], x)
    assert p.shape == (0,)
    assert vec.shield_times().shape == (N,)
    tubes, slot = vec.shield_tubes()
    assert slot.dtype == np.int64 and slot.shape == (N,) and all(0 <= s < len(tubes) for s in slot)
    for name in ("relative_degree", "control_period", "disturbance_bound"):
        assert getattr(vec, name) == getattr(env, name)
    np.testing.assert_array_equal(vec.input_lower, env.input_lower)
    np.testing.assert_array_equal(vec.input_upper, env.input_upper)
    A = np.linspace(-1, 1, 2 * N).reshape(N, 2)
    np.testing.assert_array_equal(vec.input_to_action(vec.action_to_input(A)), A)
    np.testing.assert_array_equal(vec.action_to_input(A)[1], env.action_to_input(A[1]))


def test_partial_reset_and_disabled_autoreset() -> None:
    _, vec = _make(1, "random", {"autoreset_mode": AutoresetMode.DISABLED})
    vec.reset(seed=0)
    push = np.tile([1.0, 1.0], (N, 1))
    for _ in range(60):
        _, _, term, trunc, _ = vec.step(push)
        if (term | trunc).any():
            break
    assert (term | trunc).any()
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(push)
    mask = term | trunc
    _, info = vec.reset(options={"reset_mask": mask})
    assert info["_t"].tolist() == mask.tolist()
    assert np.all(vec.shield_times()[mask] == 0.0)
    vec.step(np.zeros((N, 2)))  # every sub-env steps again


def test_x0_option_per_row_and_start_tubes() -> None:
    singles, vec = _make(1, "random", tube=None)
    x0 = np.array([[0.25, 0.25], [0.1, 0.4], [0.25, 0.25], [0.4, 0.1], [0.3, 0.2]])
    obs, info = vec.reset(seed=1, options={"x0": x0})
    for i, env in enumerate(singles):
        o, inf = env.reset(seed=1 + i, options={"x0": x0[i]})
        np.testing.assert_array_equal(obs[i], o)
        assert info["b"][i] == inf["b"] >= env.x0_barrier_threshold
        np.testing.assert_array_equal(vec.tubes()[i].coef, env.tube.coef)


def test_bad_inputs_raise_clear_errors() -> None:
    spec, tube = _tubes(1)
    with pytest.raises(ValueError, match="'random' or 'worst'"):
        PointMassVectorEnv(spec, 2, disturbance=lambda t, x: np.zeros(2))
    with pytest.raises(ValueError, match="num_envs"):
        PointMassVectorEnv(spec, 0)
    with pytest.raises(ValueError, match="autoreset_mode"):
        PointMassVectorEnv(spec, 2, autoreset_mode="same-step")
    with pytest.raises(ValueError, match="relative_degree"):
        PointMassVectorEnv(spec, 2, relative_degree=3)
    vec = PointMassVectorEnv(spec, 3, tube=tube)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="first reset must reset every sub-env"):
        vec.reset(options={"reset_mask": np.array([True, False, False])})
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
        vec.step(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="sub-env 1 must be finite"):
        vec.step(np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"component 0 of sub-env 2 .* not clipped"):
        vec.step(np.array([[0.0, 0.0], [0.0, 0.0], [1.5, 0.0]]))
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": [True, False, True]})
    with pytest.raises(ValueError, match="at least one True"):
        vec.reset(options={"reset_mask": np.zeros(3, dtype=bool)})
    with pytest.raises(ValueError, match="x0"):
        vec.reset(options={"x0": np.zeros((2, 2))})
    with pytest.raises(ValueError, match=r"options\['x0'\]\[1\] .* initial set"):
        vec.reset(options={"x0": [[0.25, 0.25], [0.9, 0.9], [0.25, 0.25]]})
    with pytest.raises(ValueError, match="reset option"):
        vec.reset(options={"x_0": [0.2, 0.2]})
    with pytest.raises(ValueError, match="num_envs = 3"):
        vec.reset(seed=[1, 2])


def test_disturbance_draws_are_the_uniform_draws() -> None:
    """draw_disturbance (one rng.random call) gives exactly rng.uniform(0.5, 3, n) then
    rng.uniform(0, 2 pi, n), the single env's draws, and advances the generator alike."""
    spec, tube = _tubes(1)
    model = PointMassModel(spec, 1, 0.05, 2.0, 0.3, tube, None, "random")
    for seed in range(50):
        g1, g2 = np.random.default_rng(seed), np.random.default_rng(seed)
        om, ph = model.draw_disturbance(g1)
        np.testing.assert_array_equal(om, g2.uniform(0.5, 3.0, 2))
        np.testing.assert_array_equal(ph, g2.uniform(0.0, 2 * np.pi, 2))
        assert g1.random() == g2.random()


def test_threads_do_not_change_a_degree_2_decision() -> None:
    """Relative degree 2 (braking certificate, error-rate box): 300 sub-envs on 1 and on 2
    threads decide bit for bit the same."""
    from sttcbf_gym.shields.batched import BatchedSTTCBFShield

    spec, tube = _tubes(2)
    runs = []
    for threads in (1, 2):
        venv = PointMassVectorEnv(spec, 300, relative_degree=2, u_max=2.0, tube=tube)
        shield = BatchedSTTCBFShield(venv, threads=threads)
        shield.reset(seed=4)
        rng = np.random.default_rng(4)
        out = []
        for _ in range(20):
            _, _, _, _, info = shield.step(rng.uniform(-1.0, 1.0, (300, 2)))
            out += [info["shield"]["executed_action"], info["shield"]["verified_margin"]]
        runs.append(out)
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
