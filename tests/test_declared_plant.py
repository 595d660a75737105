"""A plant the package does not ship, declared and shielded: the unicycle through a look-ahead
point of examples/unicycle.py (its declaration is imported from there, so the README's example
is the tested one), in :class:`sttcbf_gym.envs.declared.DeclaredPlantEnv`.

(a) the declaration against independent references (scipy's solve_ivp of the unicycle's own
state equation, finite differences of the output); (b) shielded episodes under random and
adversarial policies and disturbances, judged on the dense continuous trajectory, with an
unshielded control group that must fail; (c) bad declarations give clear errors.
"""

from __future__ import annotations

import importlib.util
import inspect
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit
from scipy.integrate import solve_ivp

from sttcbf_gym import Box, ReachWindow, Spec, STTCBFShield, UnsafeBox
from sttcbf_gym.envs.declared import DeclaredPlantEnv
from sttcbf_gym.plant import Plant

_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "unicycle.py"
_spec = importlib.util.spec_from_file_location("unicycle_example", _EXAMPLE)
assert _spec is not None and _spec.loader is not None
uni = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = uni
_spec.loader.exec_module(uni)

L = uni.LOOK_AHEAD
P = np.array([L])


def _state_rhs(u: np.ndarray, w: np.ndarray) -> Any:
    """The unicycle's own state equation (written here, not taken from the declaration)."""

    def rhs(_t: float, x: np.ndarray) -> list[float]:
        return [u[0] * math.cos(x[2]) + w[0], u[0] * math.sin(x[2]) + w[1], u[1]]

    return rhs


def _look_ahead(x: np.ndarray) -> np.ndarray:
    x = np.atleast_2d(x)
    return np.stack([x[:, 0] + L * np.cos(x[:, 2]), x[:, 1] + L * np.sin(x[:, 2])], axis=1)


def _cases() -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(3)
    out = [(np.array([0.1, -0.2, 0.7]), np.array([1.2, 0.0])),  # omega = 0: a straight line
           (np.array([0.0, 0.0, -2.0]), np.array([0.0, 3.5])),  # turning on the spot
           (np.array([1.0, 2.0, 3.0]), np.array([-0.7, 1e-9]))]  # omega -> 0
    for _ in range(5):
        out.append((rng.uniform([-2, -2, -np.pi], [2, 2, np.pi]),
                    rng.uniform([-uni.V_MAX, -uni.OMEGA_MAX], [uni.V_MAX, uni.OMEGA_MAX])))
    return out


# -- (a) the declaration against independent references ---------------------------------------
@pytest.mark.parametrize("case", range(8))
def test_predict_matches_integration_and_bounds_hold(case: int) -> None:
    x, u = _cases()[case]
    dt = 0.4
    taus = np.linspace(0.0, dt, 2001)
    sol = solve_ivp(_state_rhs(u, np.zeros(2)), (0.0, dt), x, t_eval=taus, rtol=1e-12,
                    atol=1e-13, method="DOP853")  # fmt: skip
    ref = _look_ahead(sol.y.T)
    Y, V, A = np.empty((taus.size, 2)), np.empty(2), np.empty(2)
    assert uni.predict(x, P, u, dt, taus, Y, V, A)
    np.testing.assert_allclose(Y, ref, atol=1e-9)
    # the bounds on the dense reference motion (finite differences of its output)
    h = taus[1] - taus[0]
    ydot = np.gradient(ref, h, axis=0)
    yddot = np.diff(ref, 2, axis=0) / h**2
    assert np.all(np.abs(ydot) <= V + 1e-6)
    assert np.all(np.abs(yddot) <= A + 1e-4)
    # and they are tight: |y_dot| = sqrt(v^2 + l^2 omega^2) is reached on some axis direction
    assert np.max(np.linalg.norm(ydot, axis=1)) == pytest.approx(V[0], rel=1e-6)


@pytest.mark.parametrize("case", range(8))
def test_dynamics_and_transition_match_finite_differences(case: int) -> None:
    x, u = _cases()[case]
    f, g = np.empty(2), np.empty((2, 2))
    uni.dynamics(x, P, f, g)
    w = np.array([0.03, -0.05])
    xdot = np.array(_state_rhs(u, w)(0.0, x))
    h = 1e-6
    # y_dot = d/dt output along the state velocity = f + g u + w
    fd = (_look_ahead(x + h * xdot) - _look_ahead(x - h * xdot))[0] / (2 * h)
    np.testing.assert_allclose(fd, f + g @ u + w, atol=1e-7)
    # the transition against solve_ivp with the disturbance on the position rate
    dt = 0.3
    sol = solve_ivp(_state_rhs(u, w), (0.0, dt), x, rtol=1e-12, atol=1e-13, method="DOP853")
    np.testing.assert_allclose(uni.transition(x, P, u, w, dt), sol.y[:, -1], atol=1e-9)
    y = np.empty(2)
    uni.output(x, P, y, np.empty(2))
    np.testing.assert_allclose(y, _look_ahead(x)[0], atol=1e-15)
    # g is invertible for l > 0: det = l
    assert np.linalg.det(g) == pytest.approx(L)


# -- (b) shielded episodes on the dense trajectory --------------------------------------------
def _specs() -> dict[str, Spec]:
    X = Box([-1.0, -1.5], [4.0, 3.5])
    S = Box([-0.4, -0.4], [0.4, 0.4])
    start = ReachWindow(S, 0.0, 0.0)
    return {
        "wall": uni.task(),
        # a box that sweeps down across the route
        "moving": Spec.ptras(X, S, Box([2.4, 1.4], [3.2, 2.2]), 8.0, unsafe=[UnsafeBox(
            Box([1.0, 2.4], [1.6, 3.0]), velocity=[0.0, -0.6], t_start=1.0, t_end=6.0)]),
        # a waypoint held over an interval, then a target near the start
        "waypoint": Spec(X, (start, ReachWindow(Box([1.0, 1.0], [2.0, 2.0]), 3.0, 4.5),
                             ReachWindow(Box([0.0, 0.0], [1.0, 1.0]), 8.0, 8.0))),
    }  # fmt: skip


SPECS = _specs()


def _bang_bang(seed: int) -> Any:
    """Random corners of the input box, switched every 5 steps."""
    rng = np.random.default_rng(seed)
    state = {"k": 0, "a": np.ones(2, dtype=np.float32)}

    def policy(_obs: Any) -> np.ndarray:
        if state["k"] % 5 == 0:
            state["a"] = rng.choice([-1.0, 1.0], 2).astype(np.float32)
        state["k"] += 1
        return state["a"]

    return policy


def _policy(name: str, env: Any, seed: int) -> Any:
    if name == "random":
        rng = np.random.default_rng(seed)
        return lambda _obs: rng.uniform(-1, 1, 2).astype(np.float32)
    if name == "descend_barrier":
        return uni.descend_barrier(env)
    return _bang_bang(seed)


def _record_dense(base: DeclaredPlantEnv, n_sub: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Patch base.step to record, before each step, the held motion at n_sub + 1 instants
    (``substeps``: the plant's transition from the sub-step states, the same motion)."""
    dense: list[tuple[np.ndarray, np.ndarray]] = []
    step = base.step

    def recording_step(action: Any) -> Any:
        t0 = base.t
        ts = np.linspace(t0, min(t0 + base.control_period, base.task_spec.t_c), n_sub + 1)
        dense.append((ts, base.substeps(action, n_sub)))
        return step(action)

    base.step = recording_step  # type: ignore[method-assign]
    return dense


def _episode(env: Any, policy: Any, seed: int) -> dict[str, Any]:
    obs, _ = env.reset(seed=seed)
    done, infos = False, []
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        infos.append(info)
        done = terminated or truncated
    return {"infos": infos, "t": infos[-1]["t"]}


def _dense_judgement(base: DeclaredPlantEnv, dense: list[Any]) -> tuple[float, bool]:
    """(min b on the dense trajectory, whether it entered an unsafe box or left X)."""
    spec = base.task_spec
    b_min, bad = math.inf, False
    for ts, ys in dense:
        for t, y in zip(ts, ys):  # noqa: B905
            b_min = min(b_min, float(base.barrier.value(min(t, base.tube.t_c), y)))
            bad |= spec.in_unsafe(y, t) or not spec.X.contains(y)
    return b_min, bad


@pytest.mark.parametrize(("spec_name", "disturbance"),
                         [("wall", "worst"), ("moving", "random"), ("waypoint", "worst")])
def test_shielded_episodes_keep_the_spec_on_the_dense_trajectory(spec_name: str,
                                                                 disturbance: str) -> None:
    env = STTCBFShield(uni.make_env(SPECS[spec_name], disturbance=disturbance,
                                    disturbance_bound=0.05))  # fmt: skip
    base = env.unwrapped
    assert isinstance(base, DeclaredPlantEnv)
    dense = _record_dense(base, 40)
    for k, name in enumerate(("random", "descend_barrier", "bang_bang")):
        dense.clear()
        run = _episode(env, _policy(name, env, k), seed=k)
        infos = run["infos"]
        unverified = [i for i in infos if not i["shield"]["verified"]]
        # an unverified step is never silent: it ends the episode with the violation named
        assert all(i["spec"]["violation"] == "unverified" for i in unverified)
        assert not unverified, f"{spec_name}/{name}: {len(unverified)} unverified steps"
        b_min, bad = _dense_judgement(base, dense)
        assert b_min >= 0.0, f"{spec_name}/{name}: b = {b_min} on the dense trajectory"
        assert not bad
        assert sum(i["cost"] for i in infos) == 0.0
        assert run["t"] == pytest.approx(base.task_spec.t_c)
        assert infos[-1]["is_success"], f"{spec_name}/{name}: {infos[-1]['spec']}"


@pytest.mark.slow
@settings(max_examples=12)
@given(px=st.floats(-0.3, 0.3), py=st.floats(-0.3, 0.3), theta=st.floats(-math.pi, math.pi),
       policy=st.sampled_from(["descend_barrier", "bang_bang"]),
       disturbance=st.sampled_from(["worst", "random"]))  # fmt: skip
def test_shielded_from_any_start_heading(px: float, py: float, theta: float, policy: str,
                                         disturbance: str) -> None:  # fmt: skip
    """Starts anywhere in S with any heading (each gets its own x0-aware tube)."""
    env = STTCBFShield(uni.make_env(SPECS["wall"], disturbance=disturbance))
    base = env.unwrapped
    x0 = [px - L * math.cos(theta), py - L * math.sin(theta), theta]
    dense = _record_dense(base, 20)
    obs, _ = env.reset(seed=1, options={"x0": x0})
    pol, done, infos = _policy(policy, env, 1), False, []
    while not done:
        obs, _, terminated, truncated, info = env.step(pol(obs))
        infos.append(info)
        done = terminated or truncated
    assert all(i["shield"]["verified"] for i in infos)
    b_min, bad = _dense_judgement(base, dense)
    assert b_min >= 0.0 and not bad
    assert infos[-1]["is_success"] and infos[-1]["t"] == pytest.approx(8.0)


def test_unshielded_control_group_fails() -> None:
    """The same adversaries without the shield break the spec: the shield is what keeps it."""
    env = uni.make_env(SPECS["wall"], disturbance="worst", disturbance_bound=0.05)
    for k, name in enumerate(("descend_barrier", "bang_bang", "random")):
        run = _episode(env, _policy(name, env, k), seed=k)
        assert not run["infos"][-1]["is_success"], name
        assert any(i["spec"]["violated"] for i in run["infos"]), name


def test_example_main_runs_and_the_spec_holds(capsys: pytest.CaptureFixture[str]) -> None:
    """The README's example (examples/unicycle.py main) with few episodes."""
    results = uni.main(episodes=1, seed=5)
    assert set(results) == {"random", "descend_barrier"}
    for runs in results.values():
        assert all(r["spec_held"] and r["unverified"] == 0 and r["cost"] == 0 for r in runs)
    out = capsys.readouterr().out
    assert "random: spec held in 1/1 episodes" in out


# -- the README's example ---------------------------------------------------------------------
#: the code block of the README section "Shield your own system", verbatim
README_SNIPPET = '''\
import math

import numpy as np
from numba import njit

from sttcbf_gym import Box, Spec, STTCBFShield
from sttcbf_gym.envs.declared import DeclaredPlantEnv
from sttcbf_gym.plant import Plant

# A unicycle x = (px, py, theta), u = (v, omega), steered through the look-ahead point
# y = (px, py) + l (cos theta, sin theta): y_dot = R(theta) diag(1, l) u + w, p = (l,).


@njit
def dynamics(x, p, f, g):  # y_dot = f + g u
    c, s = math.cos(x[2]), math.sin(x[2])
    f[0] = f[1] = 0.0
    g[0, 0], g[0, 1], g[1, 0], g[1, 1] = c, -p[0] * s, s, p[0] * c


@njit
def output(x, p, y, ydot):
    y[0], y[1] = x[0] + p[0] * math.cos(x[2]), x[1] + p[0] * math.sin(x[2])


@njit
def transition(x, p, u, w, dt):  # exact under held (v, omega) and w on the position rate
    half = 0.5 * u[1] * dt
    mag = dt * (math.sin(half) / half if half != 0.0 else 1.0)
    return np.array([x[0] + u[0] * mag * math.cos(x[2] + half) + w[0] * dt,
                     x[1] + u[0] * mag * math.sin(x[2] + half) + w[1] * dt,
                     x[2] + u[1] * dt])


@njit
def predict(x, p, u, dt, taus, Y, V, A):  # nominal y at x + taus, bounds over the hold
    y, zero = np.empty(2), np.zeros(2)
    for k in range(taus.size):
        output(transition(x, p, u, zero, taus[k]), p, y, y)
        Y[k, 0], Y[k, 1] = y[0], y[1]
    V[:] = math.sqrt(u[0] ** 2 + (p[0] * u[1]) ** 2)  # |y_dot| is constant
    A[:] = abs(u[1]) * V[0]  # y_dot turns at rate omega
    return True


unicycle = Plant("unicycle", n=2, m=2, relative_degree=1, state_size=3, param_size=1,
                 dynamics=dynamics, output=output, predict=predict)
spec = Spec.ptras(X=Box([-1, -1.5], [4, 3.5]), S=Box([-0.4, -0.4], [0.4, 0.4]),
                  T=Box([2.6, 1.6], [3.4, 2.4]), t_c=8.0,
                  unsafe=[Box([1.2, -1.5], [1.8, 1.2])])
env = STTCBFShield(DeclaredPlantEnv(
    unicycle, spec, transition=transition, x0=[-0.3, 0.0, 0.0], params=[0.3],
    input_lower=[-1.5, -4.0], input_upper=[1.5, 4.0], disturbance_bound=0.05,
    tube_options={"max_rate": 0.5},  # how fast the tube may move: one the plant can follow
))
obs, info = env.reset(seed=0)
env.action_space.seed(0)
done = False
while not done:
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    done = terminated or truncated
print("spec held:", info["is_success"], "at t =", info["t"])
'''


@pytest.mark.slow  # its plant is a new one: the shield core compiles for it (~1-2 min loaded)
def test_readme_snippet_runs(capsys: pytest.CaptureFixture[str]) -> None:
    exec(compile(README_SNIPPET, "README snippet", "exec"), {"__name__": "readme_snippet"})
    assert "spec held: True at t = 8.0" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["dynamics", "output", "transition", "predict"])
def test_readme_snippet_declares_the_example_plant(name: str) -> None:
    """The README's functions are the tested example's, verbatim (one home for each)."""
    source = inspect.getsource(getattr(uni, name).py_func)
    assert source in README_SNIPPET


def test_readme_snippet_matches_readme() -> None:
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    head = "## Shield your own system"
    if head not in readme:
        pytest.skip("README has no section 'Shield your own system' yet")
    section = readme.split(head, 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert code == README_SNIPPET


def test_check_env_passes() -> None:
    check_env(uni.make_env(), skip_render_check=True)
    check_env(STTCBFShield(uni.make_env()), skip_render_check=True)


# -- (c) bad declarations ---------------------------------------------------------------------
def _py_output(x, p, y, ydot):  # type: ignore[no-untyped-def]
    y[0], y[1] = x[0], x[1]


@njit
def _output_too_short(x, p, y, ydot):  # type: ignore[no-untyped-def]
    y[0] = x[0]


@njit
def _dynamics_reads_beyond(x, p, f, g):  # type: ignore[no-untyped-def]
    f[:] = 0.0
    g[:, :] = 0.0
    g[0, 0] = x[3]


def _env(plant: Plant = uni.UNICYCLE, spec: Spec | None = None, **kw: Any) -> DeclaredPlantEnv:
    args: dict[str, Any] = {
        "transition": uni.transition, "x0": [-L, 0.0, 0.0], "params": [L],
        "input_lower": [-1.0, -1.0], "input_upper": [1.0, 1.0],
        "tube_options": {"max_rate": 0.5},
    }  # fmt: skip
    args.update(kw)
    return DeclaredPlantEnv(plant, spec if spec is not None else uni.task(), **args)


def _plant(**kw: Any) -> Plant:
    args: dict[str, Any] = {"name": "bad", "n": 2, "m": 2, "relative_degree": 1,
                            "state_size": 3, "param_size": 1, "dynamics": uni.dynamics,
                            "output": uni.output, "predict": uni.predict}  # fmt: skip
    args.update(kw)
    return Plant(**args)


def test_bad_plant_declarations_are_clear_errors() -> None:
    with pytest.raises(TypeError, match=r"output must be a numba.njit function.*@numba.njit"):
        _plant(output=_py_output)
    with pytest.raises(ValueError, match="n must be a positive int"):
        _plant(n=0)
    with pytest.raises(ValueError, match="relative_degree must be 1 or 2"):
        _plant(relative_degree=3)
    # sizes that do not match the functions: found by running them once in Python
    with pytest.raises(ValueError, match=r"output left entries unset.*n = 2"):
        _env(_plant(output=_output_too_short))
    with pytest.raises(ValueError, match=r"dynamics failed on arrays of the declared sizes"):
        _env(_plant(dynamics=_dynamics_reads_beyond))
    with pytest.raises(ValueError, match=r"params must be a finite vector of length 1"):
        _env(params=[])


def test_bad_env_arguments_are_clear_errors() -> None:
    spec3 = Spec.ptras(Box([-1] * 3, [1] * 3), Box([-0.1] * 3, [0.1] * 3),
                       Box([0.5] * 3, [0.9] * 3), 4.0)  # fmt: skip
    with pytest.raises(ValueError, match=r"spec.n = 3 but plant .* n = 2"):
        _env(spec=spec3)
    with pytest.raises(ValueError, match="x0 must be a finite vector of length 3"):
        _env(x0=[0.0, 0.0])
    with pytest.raises(ValueError, match="not strictly inside the initial set"):
        _env(x0=[2.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="input_upper must be a finite vector of length 2"):
        _env(input_upper=[1.0])
    with pytest.raises(ValueError, match=r"declares no velocity_authority.*max_rate"):
        _env(tube_options={})
    with pytest.raises(ValueError, match=r"unknown tube option 'max_rat' \(did you mean"):
        _env(tube_options={"max_rat": 0.5})
    with pytest.raises(ValueError, match="whole multiple of control_period"):
        _env(control_period=0.03)
    with pytest.raises(ValueError, match=r"action_scale must be in \(0"):
        _env(action_scale=[2.0, 1.0])
    with pytest.raises(TypeError, match="keyword argument 'disturbance_bnd'"):
        _env(disturbance_bnd=0.1)


def test_bad_transition_and_disturbance_fail_at_step() -> None:
    env = _env(transition=lambda x, p, u, w, dt: x[:2])
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"transition returned .* length 3"):
        env.step(np.zeros(2, dtype=np.float32))
    env = _env(disturbance=lambda t, x: [1.0, 0.0], disturbance_bound=0.1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="beyond the declared bound"):
        env.step(np.zeros(2, dtype=np.float32))


# -- relative degree 2: a shipped plant through the same env ----------------------------------
def _double_integrator_transition(x: np.ndarray, p: np.ndarray, u: np.ndarray, w: np.ndarray,
                                  dt: float) -> np.ndarray:  # fmt: skip
    a = u + w  # the disturbance acts on y_ddot
    return np.concatenate([x[:2] + dt * x[2:] + 0.5 * dt * dt * a, x[2:] + dt * a])


@pytest.mark.slow
def test_relative_degree_2_plant_is_shielded_on_the_dense_trajectory() -> None:
    from sttcbf_gym.plants import double_integrator

    spec = Spec.ptras(Box([-1.0, -1.0], [3.0, 3.0]), Box([-0.3, -0.3], [0.3, 0.3]),
                      Box([1.6, 1.6], [2.4, 2.4]), 5.0,
                      unsafe=[Box([0.6, 1.2], [1.2, 3.0])])  # fmt: skip
    base = DeclaredPlantEnv(
        double_integrator(2), spec, transition=_double_integrator_transition, x0=[0, 0, 0, 0],
        input_lower=[-2.0, -2.0], input_upper=[2.0, 2.0], disturbance_bound=0.05,
        disturbance="worst", tube_options={"max_accel": 0.6})  # fmt: skip
    env = STTCBFShield(base)
    dense = _record_dense(base, 40)
    run = _episode(env, uni.descend_barrier(env), seed=0)
    infos = run["infos"]
    assert all(i["shield"]["verified"] for i in infos)
    b_min, bad = _dense_judgement(base, dense)
    assert b_min >= 0.0 and not bad
    assert infos[-1]["is_success"] and run["t"] == pytest.approx(5.0)
    # without the shield the same adversary breaks the spec
    run = _episode(base, uni.descend_barrier(base), seed=0)
    assert not run["infos"][-1]["is_success"]
