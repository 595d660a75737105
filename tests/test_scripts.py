"""Smoke tests of scripts/benchmark.py and scripts/reproduce_paper.py (sttcbf_gym.reproduce)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest

from sttcbf_gym import reproduce

ROOT = Path(__file__).resolve().parent.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def _positive(x: Any) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


# ------------------------------------------------------------------------------------------
# benchmark
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "benchmark.py"), "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=ROOT,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)  # exactly one JSON object on stdout
    written = json.loads(out.read_text())
    assert printed == written
    return printed


def test_benchmark_sections_and_machine(bench: dict[str, Any]) -> None:
    for key in (
        "machine",
        "shield_us_per_step",
        "env_step_rate",
        "reset_ms",
        "tube_synthesis_ms",
        "cartpole",
        "multi_uav",
        "targets",
    ):
        assert key in bench, key
    m = bench["machine"]
    assert m["python"] and m["numpy"] and m["platform"] and m["cpu_count"] >= 1
    assert m["quick"] is True
    if "MultiUAVPayload-v0" not in gym.registry:
        assert bench["multi_uav"]["skipped"] is True


def test_benchmark_shield_numbers(bench: dict[str, Any]) -> None:
    sh = bench["shield_us_per_step"]
    assert sh["recorded"]["qp_rows"] > 0
    for name in ("fast", "proxsuite", "qpsolvers:daqp"):
        entry = sh[name]
        assert _positive(entry["qp_solve_us"]["median"]), name
        assert _positive(entry["qp_solve_us"]["mean"]), name
        assert entry["qp_solve_us"]["max_abs_diff_vs_fast"] < 1e-5, name
        f = entry["filter_us"]
        assert _positive(f["median"]) and _positive(f["mean"]), name
        assert 0.0 <= f["fraction_verified"] <= 1.0
        # the full filter includes the QP
        assert f["median"] > entry["qp_solve_us"]["median"]


def test_benchmark_rates_resets_tubes(bench: dict[str, Any]) -> None:
    rate = bench["env_step_rate"]
    for key in ("no_shield_random", "no_shield_zero", "shield_random", "shield_zero_min_norm"):
        assert _positive(rate[key]["steps_per_s"]), key
        assert rate[key]["resets"] >= 1
    # without tube re-syntheses at reset the shield's cost shows (with them, short unshielded
    # random episodes spend most of their time resetting)
    barrier = rate["x0_sampling_barrier"]
    assert barrier["no_shield_random"]["tube_resynthesized"] == 0
    assert barrier["no_shield_random"]["steps_per_s"] > barrier["shield_random"]["steps_per_s"]
    resets = bench["reset_ms"]["x0_sampling_uniform_default"]
    assert _positive(resets["all"]["median"]) and _positive(resets["all"]["mean"])
    tubes = bench["tube_synthesis_ms"]
    assert _positive(tubes["default_spec"]["ms"]["median"])
    assert tubes["default_spec"]["certified"] is True
    assert _positive(tubes["default_spec_with_x0"]["median_of_medians_ms"])
    assert tubes["ten_obstacles"]["feasible_and_certified"] is True
    assert len(tubes["ten_obstacles"]["spec"]["unsafe"]) == 10
    z3 = tubes["z3_comparable"]
    assert z3["reference_z3_ms"] == 950.0 and _positive(z3["ratio_z3_over_ours"])
    assert z3["certificate"]["certified"] is True
    cp = bench["cartpole"]
    assert _positive(cp["sample_in_loop"]["steps_per_s"])
    assert _positive(cp["pre_sampled"]["steps_per_s"])


def test_benchmark_targets(bench: dict[str, Any]) -> None:
    t = bench["targets"]
    for key in (
        "fast_qp_us_per_step",
        "proxsuite_qp_us_per_step",
        "default_tube_ms",
        "ten_obstacle_tube_ms",
        "reset_median_ms",
        "shielded_over_cartpole_step_rate",
    ):
        assert _positive(t[key]["measured"]), key
        assert isinstance(t[key]["met"], bool), key
        bound = float(t[key]["target"].split()[1])
        op = t[key]["target"].split()[0]
        expect = t[key]["measured"] <= bound if op == "<=" else t[key]["measured"] >= bound
        assert t[key]["met"] is expect, key


# ------------------------------------------------------------------------------------------
# reproduce_paper
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("paper")
    res = reproduce.reproduce_robot(out, sweep=False)
    return out, res


def test_reproduce_files(robot: tuple[Path, dict[str, Any]]) -> None:
    out, res = robot
    files = res["files"]
    for key in ("tubes", "barrier", "trajectory", "superlevel_set", "control_effort"):
        p = out / files[key]
        assert p.exists() and p.read_bytes()[:8] == PNG_MAGIC, key
    on_disk = json.loads((out / files["json"]).read_text())
    assert on_disk["effort"] == res["effort"]
    assert on_disk["figures"]["stt_cbf"]["b"]


def test_reproduce_numbers_consistent(robot: tuple[Path, dict[str, Any]]) -> None:
    _, res = robot
    cbf, base, eff = res["stt_cbf"], res["stt_baseline"], res["effort"]
    # the STT-CBF run: b >= 0 on the dense trajectory, the spec is met, the tube is certified
    assert res["min_b"] >= 0.0 and cbf["min_b"] == res["min_b"]
    assert res["spec_met"] is True and cbf["spec_check_dense"]["met"] is True
    assert cbf["shield_stats"]["unverified"] == 0
    assert 0.0 < res["reach_time_s"] <= res["spec"]["windows"][-1]["t_end"] + 1e-9
    assert res["tube"]["certificate"]["certified"] is True
    # both controllers ran on the same tube, from the same start, under the same disturbance
    assert res["disturbance"]["same_realization_both_runs"] is True
    assert base["failure"] is None and base["spec_met"] is True
    # reported numbers agree with each other
    assert eff["sup_stt_cbf_m_per_s"] == cbf["sup_effort_m_per_s"] > 0
    assert eff["sup_stt_baseline_m_per_s"] == base["sup_effort_m_per_s"] > 0
    ratio = eff["sup_stt_baseline_m_per_s"] / eff["sup_stt_cbf_m_per_s"]
    assert math.isclose(eff["ratio_baseline_over_cbf"], ratio, rel_tol=1e-12)
    assert eff["target_met"] is (ratio >= eff["target_ratio"])
    # from a start off the tube centre the baseline's effort is far above the min-norm one
    # (from the centre of S both track the tube and their suprema are close: see the JSON)
    off = [s for s in eff["shown_starts"] if s["x0"] == list(reproduce.OFF_CENTRE_X0)]
    assert off, eff["shown_starts"]
    assert off[0]["sup_stt_cbf_m_per_s"] < off[0]["sup_stt_baseline_m_per_s"]
    # C(t) is a strict subset of the tube box
    sl = res["superlevel_set"]
    assert sl["strict_subset"] is True and 0.0 < sl["area_fraction_of_box"] < 1.0
    assert sl["max_abs_e_in_C"] < 1.0


def test_reproduce_uav_case_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if "MultiUAVPayload-v0" in gym.registry:
        pytest.skip("MultiUAVPayload-v0 is registered: the uav case has its own tests")
    code = reproduce.main(["--case", "uav", "--out", str(tmp_path)])
    assert code == 2
    assert "MultiUAVPayload-v0" in capsys.readouterr().err
    with pytest.raises(reproduce.CaseUnavailableError):
        reproduce.reproduce("uav", tmp_path)
