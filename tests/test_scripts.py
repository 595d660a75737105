"""Smoke tests of scripts/benchmark.py and scripts/reproduce_paper.py (sttcbf_gym.reproduce)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from strategies import run_script

from sttcbf_gym import reproduce
from sttcbf_gym.cli import run_main

ROOT = Path(__file__).resolve().parent.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _positive(x: Any) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


# ------------------------------------------------------------------------------------------
# benchmark
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    proc = run_script("benchmark.py", "--quick", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)  # exactly one JSON object on stdout
    written = json.loads(out.read_text())
    assert printed == written
    return printed


@pytest.mark.slow  # (the quick benchmark run behind them takes about a minute)
def test_benchmark_sections_and_machine(bench: dict[str, Any]) -> None:
    for key in (
        "machine",
        "shield_us_per_step",
        "env_step_rate",
        "reset_ms",
        "tube_synthesis_ms",
        "cartpole",
        "multi_uav",
        "sweep",
        "synthesis",
        "targets",
    ):
        assert key in bench, key
    m = bench["machine"]
    assert m["python"] and m["numpy"] and m["platform"] and m["cpu_count"] >= 1
    assert m["quick"] is True
    if "MultiUAVPayload-v0" not in gym.registry:
        assert bench["multi_uav"]["skipped"] is True


@pytest.mark.slow  # (the quick benchmark run behind them takes about a minute)
def test_benchmark_synthesis(bench: dict[str, Any]) -> None:
    syn = bench["synthesis"]
    for dim in ("2d", "3d"):
        d = syn[dim]
        assert d["specs"] >= 1 and 0 <= d["solved"] <= d["specs"]
        assert d["solved"] + len(d["infeasible"]) == d["specs"]
        assert d["uncertified"] == []
        for key in ("wall_s", "cpu_s"):
            st = d[key]
            assert st["n"] == d["specs"]
            assert 0 < st["median"] <= st["p90"] <= st["max"]
    assert set(syn["targets_3d_met"]) == {"p90", "max"}


@pytest.mark.slow  # (the quick benchmark run behind them takes about a minute)
def test_benchmark_sweep(bench: dict[str, Any]) -> None:
    sw = bench["sweep"]
    if sw.get("skipped"):
        pytest.skip(sw["reason"])
    for name, workers in (("serial", 1), ("ray_1_worker", 1), ("ray_2_workers", 2)):
        assert sw[name]["complete"] and sw[name]["workers"] == workers
        assert _positive(sw[name]["eval_wall_s"]) and _positive(sw[name]["episodes_per_s"])
    assert sw["same_table_serial_1_2"] is True
    assert math.isfinite(sw["ray_overhead_ms_per_episode"])
    assert _positive(sw["scaling_1_to_2_workers"])


def test_benchmark_multi_uav(bench: dict[str, Any]) -> None:
    if "MultiUAVPayload-v0" not in gym.registry:
        pytest.skip("MultiUAVPayload-v0 is not registered")
    uav = bench["multi_uav"]
    assert uav.get("skipped") is not True, uav
    dt = uav["config"]["control_period_s"]
    rates = uav["step_rate"]
    for key in ("no_shield_random", "no_shield_zero", "shield_random", "shield_zero_min_norm"):
        r = rates[key]
        assert _positive(r["steps_per_s"]) and r["resets"] >= 1, key
        assert math.isclose(r["real_time_factor"], r["steps_per_s"] * dt, rel_tol=1e-9), key
    for key in ("shield_random", "shield_zero_min_norm"):
        assert rates[key]["shield_stats"]["unverified"] == 0, key
    br = uav["shielded_step_breakdown_us"]
    assert _positive(br["shield_filter"]["median"]) and _positive(br["env_step"]["median"])
    reset = uav["reset_ms"]
    assert _positive(reset["median"]) and reset["urdf_loaded_once"] is True
    synth = uav["tube_synthesis_and_make"]
    assert _positive(synth["first_make_s"]) and synth["certified"] is True
    assert _positive(synth["make_cached_tube_ms"]["median"])
    tr = uav["tracking_error_m_per_s2"]
    for key in ("uniform_commands", "max_change_0.5_per_step"):
        assert 0 < tr[key]["pointwise_rms"] <= tr[key]["pointwise_max"], key
        assert 0 < tr[key]["hold_rms"] <= tr[key]["hold_max"], key
    ref = uav["reference_gym_pybullet_drones"]
    assert ref["one_drone_x_real_time"] == 21.6 and ref["three_drones_x_real_time"] == 7.8
    t = uav["targets"]
    rtf = t["shielded_real_time_factor"]
    assert rtf["measured"] == rates["shield_random"]["real_time_factor"]
    assert rtf["met"] is (rtf["measured"] >= 60.0)
    assert t["reset_median_ms"]["measured"] == reset["median"]
    assert t["reset_median_ms"]["met"] is (reset["median"] <= 5.0)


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
def robot(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    out = tmp_path_factory.mktemp("paper")
    proc = run_script("reproduce_paper.py", "--case", "robot", "--quick", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    return out, json.loads((out / "robot.json").read_text()), printed


def test_reproduce_files(robot: tuple[Path, dict[str, Any], dict[str, Any]]) -> None:
    out, res, printed = robot
    files = res["files"]
    for key in ("tubes", "barrier", "trajectory", "superlevel_set", "control_effort",
                "control_effort_wide"):
        p = out / files[key]
        assert p.exists() and p.read_bytes()[:8] == PNG_MAGIC, key
    assert printed["table"] == res["table"] and "figures" not in printed
    table = (out / files["table"]).read_text().splitlines()
    assert table[0].startswith("| tube | start |") and set(table[1]) <= set("|-")
    body = [ln for ln in table[2:] if ln.startswith("|")]
    assert len(body) == len(res["table"]) == 3  # quick: smooth from two starts, wide from one
    for line, row in zip(body, res["table"], strict=True):
        assert line.startswith(f"| {row['tube']} | {row['start']} |")


def test_reproduce_table_sane(robot: tuple[Path, dict[str, Any], dict[str, Any]]) -> None:
    _, res, _ = robot
    (dt,) = [f"{s:g}" for s in res["steps_s"]]
    assert {r["tube"] for r in res["table"]} == {"wide", "smooth"}
    for name, tube in res["tubes"].items():
        assert tube["certificate"]["certified"] is True, name
        assert tube["objective"] == name
        assert 0 < tube["sampled_peaks"]["speed"] <= tube["peak_face_speed_bound"] + 1e-12
        assert tube["peak_face_speed_bound"] <= tube["max_rate"] + 1e-9
    for r in res["table"]:
        key = (r["tube"], r["start"])
        assert r["b0"] > 0.0, key  # every start is in C(0) of the one fixed tube
        assert r["peak_face_speed"] == res["tubes"][r["tube"]]["peak_face_speed_bound"]
        for ctrl in ("stt", "plain_qp"):
            c = r[ctrl][dt]
            assert c["failure"] is None, (key, ctrl, c["failure"])
            assert 0.0 < c["sup_after_t0"] <= c["sup"], (key, ctrl)
        ratio = r["stt"][dt]["sup"] / r["plain_qp"][dt]["sup"]
        assert math.isclose(r["ratio"][dt]["sup"], ratio, rel_tol=1e-12)
        # the baseline's effort at t = 0 is the closed form; its sup is at least that
        assert r["stt"][dt]["sup"] >= r["stt_effort_at_t0_formula"] * (1 - 1e-9), key
        # the shield (0.05 s, bounds, disturbance): verified steps, b >= 0 on the dense path
        assert r["shield"]["unverified"] == 0 and r["shield"]["min_b"] >= 0.0, key
    # the first input of the figures' baseline run equals the closed form
    fig = res["figure_runs"]
    row = next(r for r in res["table"] if (r["tube"], r["start"]) == (fig["tube"], fig["start"]))
    first = res["figures"][f"stt_{dt}"]["effort"][0]
    assert first == pytest.approx(row["stt_effort_at_t0_formula"], rel=1e-5)
    for summ in fig["summaries"].values():
        assert summ["spec_met"] is True and summ["failure"] is None, summ["controller"]
    acc = res["acceptance"]
    for a in acc["rows"]:
        assert a["ratio_met"] is (a["ratio"] >= acc["ratio_target"])
        assert a["face_speed_met"] is (a["relative_gap"] <= acc["face_speed_tolerance"])
    assert acc["met"] is all(a["ratio_met"] and a["face_speed_met"] for a in acc["rows"])
    for snap in res["superlevel_snapshots"]:
        assert snap["strict_subset"] is True and 0.0 < snap["area_fraction_of_box"] < 1.0


def test_reproduce_paper_timing_option(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    def fake(out_dir: Any, **kwargs: Any) -> dict[str, Any]:
        seen.update(kwargs)
        return {"case": "uav"}

    monkeypatch.setattr(reproduce, "reproduce_uav", fake)
    assert reproduce.main(["--case", "uav", "--paper-timing", "--out", str(tmp_path)]) == 0
    assert seen["env_kwargs"] == {"segment_time": reproduce.PAPER_UAV_SEGMENT_TIME}
    seen.clear()
    assert reproduce.main(["--case", "uav", "--out", str(tmp_path)]) == 0
    assert seen["env_kwargs"] is None


def test_reproduce_uav_case_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if "MultiUAVPayload-v0" in gym.registry:
        pytest.skip("MultiUAVPayload-v0 is registered: the uav case has its own tests")
    code = run_main(reproduce.main, ["--case", "uav", "--out", str(tmp_path)])
    assert code == 2
    assert "MultiUAVPayload-v0" in capsys.readouterr().err
    with pytest.raises(reproduce.CaseUnavailableError):
        reproduce.reproduce("uav", tmp_path)


# ------------------------------------------------------------------------------------------
# reproduce_paper --case uav
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def uav(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    if "MultiUAVPayload-v0" not in gym.registry:
        pytest.skip("MultiUAVPayload-v0 is not registered")
    out = tmp_path_factory.mktemp("paper_uav")
    proc = run_script(
        "reproduce_paper.py", "--case", "uav", "--out", str(out), "--tracking-duration", "2"
    )
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)  # the summary, and nothing else (pybullet is silenced)
    res = json.loads((out / "uav.json").read_text())
    return out, res, printed


def test_reproduce_uav_files(uav: tuple[Path, dict[str, Any], dict[str, Any]]) -> None:
    out, res, printed = uav
    files = res["files"]
    for key in ("tubes", "barrier_thrust", "trajectory_3d", "trajectory_views"):
        p = out / files[key]
        assert p.exists() and p.read_bytes()[:8] == PNG_MAGIC, key
    assert printed["min_b"] == res["min_b"] and printed["runs"] == res["runs"]
    assert "figures" not in printed and res["figures"]["runs"]["stt_cbf_min_norm"]["b"]


def test_reproduce_uav_numbers_consistent(
    uav: tuple[Path, dict[str, Any], dict[str, Any]],
) -> None:
    _, res, _ = uav
    cfg = res["configuration"]
    assert set(res["runs"]) == {"stt_cbf_min_norm", "random_under_shield"}
    main = res["runs"]["stt_cbf_min_norm"]
    # the top level repeats the min-norm run
    assert res["min_b"] == main["min_b"] and res["success"] == main["success"]
    assert res["reach_times_s"] == main["reach_times_s"]
    assert res["thrust_per_uav"] == main["thrust_per_uav"]
    assert res["shield_stats"] == main["shield_stats"]
    assert res["tracking_error"]["episode_min_norm"] == main["tracking_error_m_per_s2"]
    prescribed = [w["t_end"] for w in res["spec"]["windows"][1:]]
    for name, run in res["runs"].items():
        # safe and on time: every waypoint at its prescribed time, b >= 0 at the physics rate
        assert run["success"] is True and run["violations"] == [], name
        assert run["reach_times_s"] == prescribed == run["prescribed_times_s"], name
        assert run["min_b"] >= 0.0, name
        assert run["min_b"] <= run["min_b_control_instants"] + 1e-12, name
        assert run["spec_check_dense"]["met"] is True, name
        assert run["cost_sum"] == 0.0 and run["final_t_s"] == res["spec"]["windows"][-1]["t_end"]
        st = run["shield_stats"]
        assert st["steps"] == round(run["final_t_s"] / cfg["control_period_s"]), name
        assert 0 <= st["relaxed"] <= st["interventions"] <= st["steps"], name
        assert st["unverified"] == 0, name
        assert sum(st["statuses"].values()) == st["steps"], name
        # thrusts: one entry per UAV, min <= mean <= sup <= limit, mean near the hover share
        thr = run["thrust_per_uav"]
        assert len(thr) == cfg["n_uavs"], name
        for t in thr:
            assert 0.0 <= t["min_N"] <= t["mean_N"] <= t["sup_N"] <= cfg["max_thrust_per_uav_N"]
            assert abs(t["mean_N"] / cfg["hover_thrust_per_uav_N"] - 1.0) < 0.1, (name, t)
        assert run["thrust_sup_N"] == max(t["sup_N"] for t in thr)
        track = run["tracking_error_m_per_s2"]
        for form in ("pointwise", "hold", "position"):
            assert 0.0 < track[form]["rms"] <= track[form]["max"], (name, form)
        assert run["sup_abs_input_m_per_s2"] <= cfg["a_max_m_per_s2"] + 1e-9
    fig = res["figures"]["runs"]["stt_cbf_min_norm"]
    assert len(fig["u"]) == main["shield_stats"]["steps"] == len(fig["t"]) - 1
    assert min(fig["b"]) == pytest.approx(main["min_b_control_instants"], abs=1e-6)
    assert res["tube"]["certificate"]["certified"] is True and res["spec_met"] is True
    mt = res["tracking_error"]["measure_tracking"]
    assert mt["duration_s"] == 2.0
    for key in ("uniform_commands", "max_change_0.5_per_step"):
        assert 0.0 < mt[key]["pointwise"]["rms"] <= mt[key]["pointwise"]["max"], key
