"""First contact (issue 10): hermetic CI, declared dependencies, clean env checkers, wrapper
order, strict inputs, and no silent numba compilation."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker
from gymnasium.wrappers import (
    ClipAction,
    NormalizeObservation,
    OrderEnforcing,
    RecordEpisodeStatistics,
    RepeatAction,
    RescaleAction,
    StickyAction,
    TimeLimit,
    TransformAction,
    TransformObservation,
)

import sttcbf_gym  # noqa: F401  (registers the environments)
from sttcbf_gym import Spec, SpecError, STTCBFShield, Tube
from sttcbf_gym.envs.layouts import default_spec
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.envs.point_mass import PointMassEnv
from sttcbf_gym.spec import Box

ROOT = Path(__file__).resolve().parent.parent
ROBOT, UAV = "OmniRobotPTRAS-v0", "MultiUAVPayload-v0"
_LO, _HI = np.full(3, -2.0, dtype=np.float32), np.full(3, 2.0, dtype=np.float32)


def _subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


# ------------------------------------------------------------------------------------------
# 1. hermetic CI and declared dependencies
# ------------------------------------------------------------------------------------------
def _pyproject() -> dict[str, Any]:
    tomllib = pytest.importorskip("tomllib")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _req_name(req: str) -> str:
    return re.split(r"[\s<>=!~\[;]", req.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _declared() -> set[str]:
    proj = _pyproject()["project"]
    names = {_req_name(r) for r in proj["dependencies"]}
    for extra in proj["optional-dependencies"].values():
        names |= {_req_name(r) for r in extra}
    return names


def _imported_top_modules() -> set[str]:
    mods: set[str] = set()
    for folder in ("sttcbf_gym", "tests", "scripts"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    mods |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods.add(node.module.split(".")[0])
    local = {"sttcbf_gym", "strategies", "conftest", "__future__"}
    return {m for m in mods if m not in sys.stdlib_module_names and m not in local}


# modules that come with a declared distribution under another name
_TRANSITIVE = {"pybullet_utils": "pybullet", "mpl_toolkits": "matplotlib"}


def test_every_imported_package_is_declared() -> None:
    """Every third-party module the package, tests and scripts import comes from a declared
    distribution (or a dependency of one): a fresh ``pip install -e ".[dev]"`` has it."""
    declared = _declared()
    by_module = metadata.packages_distributions()
    missing = {}
    for mod in sorted(_imported_top_modules()):
        # the module's distributions; cmeel wheels (proxsuite) install outside the mapping,
        # under the distribution's own name
        dists = {d.lower().replace("_", "-") for d in by_module.get(mod, [])}
        dists |= {mod.lower().replace("_", "-"), _TRANSITIVE.get(mod, "")}
        if not dists & declared:
            missing[mod] = sorted(dists - {""})
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"



def test_qp_solver_used_by_tests_and_benchmark_is_a_core_dependency() -> None:
    """``qpsolvers`` ships no solver but proxqp; ``"qpsolvers:daqp"`` (the benchmark's and the
    tests' reference back-end) needs the ``daqp`` distribution."""
    core = {_req_name(r) for r in _pyproject()["project"]["dependencies"]}
    assert "daqp" in core
    import qpsolvers

    assert "daqp" in qpsolvers.available_solvers


def test_ci_runs_the_readme_test_line_in_a_fresh_venv() -> None:
    ci = (ROOT / ".ci" / "run").read_text()
    readme = (ROOT / "README.md").read_text()
    quickstart = readme.split("## Quickstart", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    test_line = next(line for line in quickstart.splitlines() if "pytest" in line)
    install, _, test_cmd = test_line.partition("&&")
    assert install.strip() in ci and test_cmd.strip() in ci  # exactly the README's commands
    assert "set -euo pipefail" in ci
    assert re.search(r"-m venv ", ci) and "mktemp -d" in ci  # a fresh venv in a temp folder
    assert "--system-site-packages" not in ci and "PYTHONNOUSERSITE=1" in ci
    assert "unset PYTHONPATH" in ci
    assert re.search(r'"\$status" -eq 5', ci)  # "no tests collected" is a failure
    assert "install:" in ci and "tests:" in ci  # wall times printed
    assert os.access(ROOT / ".ci" / "run", os.X_OK)
    proc = subprocess.run(["bash", "-n", str(ROOT / ".ci" / "run")], capture_output=True)
    assert proc.returncode == 0, proc.stderr


# ------------------------------------------------------------------------------------------
# 2. Gymnasium and SB3 checkers, plain and shielded
# ------------------------------------------------------------------------------------------
_WRAPPED_NOTE = "is different from the unwrapped version"


def _make(env_id: str, shielded: bool, **kwargs: Any) -> gym.Env:
    env = gym.make(env_id, **kwargs)
    return STTCBFShield(env) if shielded else env


@pytest.mark.parametrize("shielded", [False, True], ids=["plain", "shielded"])
@pytest.mark.parametrize("env_id", [ROBOT, UAV])
def test_gymnasium_check_env(env_id: str, shielded: bool) -> None:
    env = _make(env_id, shielded)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # the shield is a wrapper, so the checker sees a wrapped env: that note is expected.
        # Rendering is checked on rgb_array below: check_env's own render check also makes
        # the env with render_mode="human", an error on a machine without a display.
        gym_check_env(env if shielded else env.unwrapped, skip_render_check=True)
        rgb = _make(env_id, shielded, render_mode="rgb_array")
        rgb.reset(seed=0)
        env_render_passive_checker(rgb)
        rgb.close()
    env.close()
    other = [str(w.message) for w in caught if _WRAPPED_NOTE not in str(w.message)]
    assert not other, other


@pytest.mark.parametrize("shielded", [False, True], ids=["plain", "shielded"])
@pytest.mark.parametrize("env_id", [ROBOT, UAV])
def test_sb3_check_env(env_id: str, shielded: bool) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = _make(env_id, shielded)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(env, warn=True)
    env.close()
    assert not [str(w.message) for w in caught], [str(w.message) for w in caught]


def test_shield_info_is_deterministic_and_timing_is_in_shield_timing() -> None:
    infos = []
    for _ in range(2):
        env = STTCBFShield(gym.make(ROBOT))
        env.reset(seed=3)
        step_infos = [env.step(np.full(3, 0.7))[4]["shield"] for _ in range(3)]
        infos.append(step_infos)
        assert env.timing["env_steps"] == 3 and env.timing["filter_s"] > 0
        assert env.stats["steps"] == 3
    for a, b in zip(*infos, strict=True):
        assert a.keys() == b.keys() and "solve_time" not in a
        for key in a:
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)


def test_batched_shield_info_has_no_wall_clock() -> None:
    from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv
    from sttcbf_gym.shields.batched import BatchedSTTCBFShield

    env = BatchedSTTCBFShield(OmniRobotPTRASVectorEnv(2))
    env.reset(seed=0)
    info = env.step(np.zeros((2, 3)))[4]
    assert "solve_time" not in info["shield"] and env.timing["env_steps"] == 2


# ------------------------------------------------------------------------------------------
# 3. wrapper order
# ------------------------------------------------------------------------------------------
class _Negate(gym.Wrapper):
    """Not an ActionWrapper, but its step changes the action."""

    def step(self, action: Any) -> Any:
        return self.env.step(-np.asarray(action))


class _CountSteps(gym.Wrapper):
    """Overrides step without changing the action (the user vouches for it)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.n = 0

    def step(self, action: Any) -> Any:
        self.n += 1
        return self.env.step(action)


@pytest.mark.parametrize(
    ("wrap", "name"),
    [
        (lambda e: TransformAction(e, lambda a: -a, e.action_space), "TransformAction"),
        (lambda e: RescaleAction(e, _LO, _HI), "RescaleAction"),
        (lambda e: ClipAction(e), "ClipAction"),
        (lambda e: StickyAction(e, 0.5), "StickyAction"),
        (lambda e: RepeatAction(e, 2), "RepeatAction"),
        (lambda e: _Negate(e), "_Negate"),
        (lambda e: TimeLimit(RescaleAction(e, _LO, _HI), 50), "RescaleAction"),
    ],
)
def test_shield_refuses_action_changing_wrappers_below_it(wrap: Any, name: str) -> None:
    with pytest.raises(TypeError, match=rf"{name}.*outside the shield") as info:
        STTCBFShield(wrap(gym.make(ROBOT)))
    assert "RescaleAction(STTCBFShield(env)" in str(info.value)  # says how to order them


def test_transform_action_inside_violated_the_spec_so_it_is_refused() -> None:
    """The issue's case: negated actions under the shield. Built outside the shield's check
    (the shield's filter on the base env, the negation applied after it), the executed
    actions leave the tube; the shield now refuses that order."""
    base = gym.make(ROBOT)
    with pytest.raises(TypeError, match="TransformAction"):
        STTCBFShield(TransformAction(base, lambda a: -a, base.action_space))
    shield = STTCBFShield(base)
    shield.reset(seed=0)
    min_b = np.inf
    while True:
        dec = shield.filter(np.ones(3))
        min_b = min(min_b, dec.b)
        _, _, term, trunc, info = base.step(-dec.executed_action)  # what the inner wrapper did
        if term or trunc:
            break
    # the control group: the spec is violated when the verified action is not the executed one
    assert min_b < 0.0 and (info["spec"]["violated"] or not info["is_success"])


@pytest.mark.parametrize(
    "wrap",
    [
        lambda e: TimeLimit(e, 100),
        lambda e: NormalizeObservation(e),
        lambda e: RecordEpisodeStatistics(e),
        lambda e: OrderEnforcing(e),
        lambda e: TransformObservation(e, lambda o: 2 * o, e.observation_space),
        lambda e: TimeLimit(NormalizeObservation(RecordEpisodeStatistics(e)), 100),
    ],
)
def test_shield_allows_action_preserving_wrappers(wrap: Any) -> None:
    env = STTCBFShield(wrap(gym.make(ROBOT)))
    env.reset(seed=0)
    env.step(np.zeros(3))


def test_shield_allows_sb3_monitor_inside() -> None:
    monitor = pytest.importorskip("stable_baselines3.common.monitor")
    env = STTCBFShield(monitor.Monitor(gym.make(ROBOT)))
    env.reset(seed=0)
    env.step(np.zeros(3))


def test_unknown_step_wrapper_needs_allow_wrappers() -> None:
    with pytest.raises(TypeError, match=r"_CountSteps.*allow_wrappers=\(_CountSteps,\)"):
        STTCBFShield(_CountSteps(gym.make(ROBOT)))
    inner = _CountSteps(gym.make(ROBOT))
    env = STTCBFShield(inner, allow_wrappers=(_CountSteps,))
    env.reset(seed=0)
    env.step(np.zeros(3))
    assert inner.n == 1
    with pytest.raises(TypeError, match="sequence of classes"):
        STTCBFShield(gym.make(ROBOT), allow_wrappers=("TimeLimit",))  # type: ignore[arg-type]


def test_changed_action_space_below_the_shield_is_refused() -> None:
    inner = gym.Wrapper(gym.make(ROBOT))
    inner.action_space = gym.spaces.Box(-2.0, 2.0, (3,), dtype=np.float32)
    with pytest.raises(TypeError, match="changes the action space"):
        STTCBFShield(inner)


def test_action_wrapper_outside_the_shield_keeps_the_spec() -> None:
    env = RescaleAction(STTCBFShield(gym.make(ROBOT)), _LO, _HI)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    while True:
        _, _, term, trunc, info = env.step(rng.uniform(-2.0, 2.0, 3).astype(np.float32))
        if term or trunc:
            break
    assert not info["spec"]["violated"] and info["is_success"]


def test_batched_shield_refuses_vector_action_wrappers() -> None:
    from gymnasium.wrappers import vector as vw

    from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv
    from sttcbf_gym.shields.batched import BatchedSTTCBFShield

    venv = OmniRobotPTRASVectorEnv(2)
    for wrapped in (
        vw.TransformAction(venv, lambda a: -a),
        vw.RescaleAction(venv, _LO, _HI),
        vw.ClipAction(venv),
    ):
        with pytest.raises(TypeError, match=rf"{type(wrapped).__name__}.*outside the shield"):
            BatchedSTTCBFShield(wrapped)
    ok = BatchedSTTCBFShield(vw.RecordEpisodeStatistics(vw.NormalizeObservation(venv)))
    ok.reset(seed=0)
    ok.step(np.zeros((2, 3)))


# ------------------------------------------------------------------------------------------
# 5. strict inputs
# ------------------------------------------------------------------------------------------
def _spec_dict() -> dict[str, Any]:
    return default_spec().to_dict()


def test_spec_from_dict_rejects_unknown_top_level_key() -> None:
    d = _spec_dict()
    d["unsafe_sets"] = d.pop("unsafe")  # the typo: silently no obstacles before
    with pytest.raises(SpecError, match=r"unknown spec key 'unsafe_sets' \(did you mean 'unsafe'"):
        Spec.from_dict(d)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["windows"][1].update(t_ends=8.0), r"windows\[1\]: .*'t_ends'.*'t_end'"),
        (lambda d: d["X"].update(uper=[5, 5]), r"X: unknown box key 'uper'.*'upper'"),
        (lambda d: d["unsafe"][0]["box"].update(lowr=[0, 0]), r"unsafe\[0\]: box: .*'lower'"),
        (lambda d: d["unsafe"][1].update(velocty=[0, 0]), r"unsafe\[1\]: .*'velocty'.*'velocity'"),
        (lambda d: d["windows"][0].pop("t_start"), r"windows\[0\]: .*missing key 't_start'"),
        (lambda d: d.update(windows={"box": 1}), "must be a list"),
    ],
)
def test_spec_from_dict_rejects_unknown_nested_keys(edit: Any, message: str) -> None:
    d = _spec_dict()
    edit(d)
    with pytest.raises(SpecError, match=message):
        Spec.from_dict(d)


def test_spec_json_round_trip_still_exact() -> None:
    spec = default_spec()
    assert Spec.from_json(spec.to_json()) == spec
    assert Box.from_dict({"lower": [0, 0], "upper": [1, 1]}) == Box([0, 0], [1, 1])


def test_tube_from_dict_rejects_unknown_keys() -> None:
    env = OmniRobotPTRASEnv()
    env.reset(seed=0)
    d = env.tube.to_dict()
    assert Tube.from_dict(d).to_dict() == d
    d["knot"] = d.pop("knots")
    with pytest.raises(ValueError, match=r"unknown tube key 'knot' \(did you mean 'knots'"):
        Tube.from_dict(d)


def test_robot_reset_option_typo_names_the_nearest_option() -> None:
    env = gym.make(ROBOT)
    with pytest.raises(ValueError, match=r"unknown reset option 'x00' \(did you mean 'x0'"):
        env.reset(options={"x00": [0.5, 0.5]})


def test_uav_rejects_unknown_reset_options() -> None:
    env = gym.make(UAV)
    with pytest.raises(ValueError, match=r"unknown reset option 'x_0' \(did you mean 'x0'"):
        env.reset(seed=0, options={"x_0": [0.0, 0.0, 1.0]})
    env.reset(seed=0)  # the env still works
    env.close()


def _point_mass() -> PointMassEnv:
    spec = Spec.ptras(Box([0, 0], [4, 4]), Box([0, 0], [1, 1]), Box([3, 3], [4, 4]), 6.0)
    return PointMassEnv(spec)


def test_point_mass_rejects_unknown_reset_options() -> None:
    env = _point_mass()
    with pytest.raises(ValueError, match=r"unknown reset option 'x_0' \(did you mean 'x0'"):
        env.reset(seed=0, options={"x_0": [0.5, 0.5]})


def test_vector_env_reset_option_typo() -> None:
    from sttcbf_gym.envs.omni_robot_vector import OmniRobotPTRASVectorEnv

    venv = OmniRobotPTRASVectorEnv(2)
    with pytest.raises(ValueError, match=r"'reset_msk' \(did you mean 'reset_mask'"):
        venv.reset(seed=0, options={"reset_msk": np.ones(2, dtype=bool)})


@pytest.mark.parametrize(
    ("env_id", "kwargs", "message"),
    [
        (ROBOT, {"v_mx": 1.0}, r"unknown OmniRobotPTRASEnv keyword argument 'v_mx' \(did you "
                               r"mean 'v_max'"),
        (UAV, {"a_mx": 1.0}, r"unknown MultiUAVPayloadEnv keyword argument 'a_mx' \(did you "
                             r"mean 'a_max'"),
    ],
)
def test_make_kwarg_typo_names_the_nearest_argument(env_id: str, kwargs: Any, message: str) -> None:
    with pytest.raises(TypeError, match=message):
        gym.make(env_id, **kwargs)


def test_point_mass_kwarg_typo() -> None:
    spec = default_spec()
    with pytest.raises(TypeError, match=r"'u_mx' \(did you mean 'u_max'"):
        PointMassEnv(spec, u_mx=1.0)  # type: ignore[call-arg]


def test_strict_keywords_keeps_the_signature() -> None:
    import inspect

    from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv

    assert "v_max" in inspect.signature(OmniRobotPTRASEnv).parameters
    assert "a_max" in inspect.signature(MultiUAVPayloadEnv).parameters
    assert "u_max" in inspect.signature(PointMassEnv).parameters


# ------------------------------------------------------------------------------------------
# 8a. numba: cache=True everywhere and one line when (and only when) kernels compile
# ------------------------------------------------------------------------------------------
def test_every_numba_kernel_caches() -> None:
    """Every compiled function of the package is cached on disk, except the entry that
    sttcbf_gym.plant.compile_filter builds for a user's plant (numba cannot cache closures)."""
    seen = 0
    for path in sorted((ROOT / "sttcbf_gym").rglob("*.py")):
        text = path.read_text()
        decorators = re.findall(r"@njit\(([^)]*)\)|@njit\s*$", text, flags=re.M)
        if path.name == "plant.py":
            assert decorators == ["nogil=True"], decorators
            continue
        seen += len(decorators)
        assert all("cache=True" in d for d in decorators), path
    assert seen > 40


_NOTICE_CHILD = """
import numba
from sttcbf_gym import compile_notice
compile_notice.install()
def source(name):
    g = {"__name__": name}
    exec("def f(x):\\n    return x + 1\\n", g)
    return numba.njit(g["f"])
numba.njit(lambda x: x * 2)(1)               # not ours: no notice
assert not compile_notice.announced()
source("sttcbf_gym.probe_a")(1)              # ours, compiles: the notice
source("sttcbf_gym.probe_b")(1.0)            # a second compilation: no second line
print("announced", compile_notice.announced())
"""


def test_compile_notice_is_one_line_and_only_for_package_kernels() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _NOTICE_CHILD], capture_output=True, text=True,
        env=_subprocess_env(), timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "announced True"
    lines = [ln for ln in proc.stderr.splitlines() if "compiling the numba kernels" in ln]
    assert len(lines) == 1, proc.stderr
    assert "cached" in lines[0] and lines[0].startswith("sttcbf_gym:")


def _first_batched_step(cache_dir: Path | None) -> subprocess.CompletedProcess[str]:
    code = (
        "import numpy as np, gymnasium as gym, sttcbf_gym\n"
        "from sttcbf_gym.shields.batched import BatchedSTTCBFShield\n"
        "env = BatchedSTTCBFShield(gym.make_vec('OmniRobotPTRAS-v0', num_envs=2,"
        " vectorization_mode='vector_entry_point'))\n"
        "env.reset(seed=0); env.step(np.zeros((2, 3)))\n"
    )
    env = _subprocess_env()
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(cache_dir)
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900,
        check=False,
    )  # fmt: skip


@pytest.mark.slow
def test_cold_cache_prints_the_notice_once_warm_cache_never(tmp_path: Path) -> None:
    cold = _first_batched_step(tmp_path)
    assert cold.returncode == 0, cold.stderr
    assert cold.stderr.count("compiling the numba kernels") == 1, cold.stderr
    warm = _first_batched_step(tmp_path)
    assert warm.returncode == 0, warm.stderr
    assert "compiling the numba kernels" not in warm.stderr, warm.stderr


@pytest.mark.slow
def test_benchmark_first_shielded_step_section() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "benchmark.py"), "--quick", "--sections",
         "first_shielded_step"],
        capture_output=True, text=True, env=_subprocess_env(), cwd=ROOT, timeout=900,
        check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)["first_shielded_step"]
    for kind in ("batched", "single"):
        run = res[kind]["runs"][0]
        assert res[kind]["cache_warm_in_timed_runs"] is True  # the warm-up filled the cache
        parts = ("interpreter_start_s", "import_s", "make_s", "reset_s", "step_s")
        assert run["seconds_to_first_step"] == pytest.approx(sum(run[p] for p in parts))
        assert all(run[p] >= 0 for p in parts)
    tgt = res["targets"]["first_shielded_step_s_warm_cache"]
    assert tgt["target"] == "<= 3.0"
    assert tgt["met"] is (tgt["measured"] <= 3.0)
