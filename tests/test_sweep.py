"""Sweeps (sttcbf_gym.sweep): grid expansion, keys, resume, Ray equals serial, worker death."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from sttcbf_gym.evaluation import evaluate_policy
from sttcbf_gym.sweep import Chunk, SweepConfig, TrainGrid, main, run_sweep

ray = pytest.importorskip("ray")

#: a small grid: 2 policies x shield on/off on random specs, 6 episodes in chunks of 2
SMALL: dict[str, Any] = {
    "env_kwargs": [{"random_layout": True}],
    "policies": ["zero", "random"],
    "shields": [{"shield": True}, {"shield": False}],
    "seeds": [500],
    "episodes": 6,
    "chunk_episodes": 2,
}
#: measurements, not results: they differ from run to run
_TIMING = ("wall_time", "steps_per_second")


def table(out: Path) -> list[dict[str, Any]]:
    """evaluation.json of a sweep without its timings."""
    rows = json.loads((out / "evaluation.json").read_text())["results"]
    for r in rows:
        for k in _TIMING:
            r.pop(k)
    return rows


@pytest.fixture(scope="module")
def serial_small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial")
    res = run_sweep(SweepConfig.from_dict(SMALL), out, executor="serial", log=None)
    assert res.complete
    return out


# ------------------------------------------------------------------------------------------
# the grid
# ------------------------------------------------------------------------------------------
def test_grid_expansion_and_chunks() -> None:
    cfg = SweepConfig.from_dict({**SMALL, "seeds": [0, 100], "episodes": 5})
    cells = cfg.cells()
    assert len(cells) == 2 * 2 * 2
    # table rows are distinguishable (the table shows [shield] / [no shield] beside the label)
    assert len({(c.label, c.shielded) for c in cells}) == len(cells)
    chunks = cfg.chunks(cells)
    for ci, cell in enumerate(cells):
        mine = [c for c in chunks if c.cell == ci]
        seeds = [s for c in mine for s in range(c.seed, c.seed + c.n_episodes)]
        assert seeds == list(range(cell.seed, cell.seed + 5))  # every seed once, in order
        assert [c.n_episodes for c in mine] == [2, 2, 1]


def test_chunk_keys_name_everything_the_result_depends_on() -> None:
    cfg = SweepConfig.from_dict(SMALL)
    cell = cfg.cells()[0]
    ch = Chunk(0, cell.seed, 2)
    key = ch.key(cell, None)
    assert key == Chunk(0, cell.seed, 2).key(cfg.cells()[0], None)  # stable
    variants = [
        Chunk(0, cell.seed + 1, 2).key(cell, None),
        Chunk(0, cell.seed, 3).key(cell, None),
        ch.key(SweepConfig.from_dict({**SMALL, "env_kwargs": [{}]}).cells()[0], None),
        ch.key(SweepConfig.from_dict({**SMALL, "intersample": 0}).cells()[0], None),
        ch.key(SweepConfig.from_dict({**SMALL, "shields": [{"alpha": 2.0}]}).cells()[0], None),
        ch.key(cfg.cells()[2], None),  # the other policy
        ch.key(cell, "digest-of-a-model"),
    ]
    assert key not in variants and len(set(variants)) == len(variants)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"episodes": 0}, "episodes must be an int >= 1"),
        ({"chunk_episodes": 1.5}, "chunk_episodes"),
        ({"policies": []}, "no policy"),
        ({"policies": ["trained:abc"]}, "train section"),
        ({"shields": [{"shield": "yes"}]}, "'shield' must be true or false"),
        ({"shields": []}, "shields must be a non-empty list"),
        ({"env_ids": "OmniRobotPTRAS-v0"}, "env_ids must be a non-empty list of strings"),
        ({"env_kwargs": [1]}, "env_kwargs must be a list of dicts"),
        ({"seeds": [-1]}, "seeds"),
        ({"confidence": 1.0}, "confidence"),
        ({"colour": "red"}, "unknown sweep config key 'colour'; valid: 'env_ids', "),
        ({"episode": 5}, "unknown sweep config key 'episode' \\(did you mean 'episodes'\\?\\)"),
        (
            {"train": {"seeds": [0], "variant": [{}]}},
            "unknown train section key 'variant' \\(did you mean 'variants'\\?\\); valid: "
            "'seeds', 'variants', 'base'",
        ),
        ({"train": {"seeds": []}}, "train.seeds"),
        ({"train": {"seeds": [0], "variants": [{"seed": 3}]}}, "train.variants set 'seed'"),
    ],
)
def test_bad_config_is_named(change: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SweepConfig.from_dict({**SMALL, **change})


def test_bad_run_options_are_named(tmp_path: Path) -> None:
    cfg = SweepConfig.from_dict(SMALL)
    with pytest.raises(ValueError, match="executor"):
        run_sweep(cfg, tmp_path, executor="dask", log=None)
    with pytest.raises(ValueError, match="workers"):
        run_sweep(cfg, tmp_path, executor="serial", workers=0, log=None)
    with pytest.raises(ValueError, match="needs executor='ray'"):
        run_sweep(cfg, tmp_path, executor="serial", address="auto", log=None)
    bad = SweepConfig.from_dict({**SMALL, "policies": [str(tmp_path / "missing.zip")]})
    with pytest.raises(FileNotFoundError, match="neither a built-in"):
        run_sweep(bad, tmp_path, executor="serial", log=None)


# ------------------------------------------------------------------------------------------
# serial: chunking and resume
# ------------------------------------------------------------------------------------------
def test_chunked_sweep_equals_one_evaluation(serial_small: Path) -> None:
    """Chunks of 2 give the episodes of one evaluate_policy call over the same seeds."""
    rows = {(r["name"], r["shielded"]): r for r in table(serial_small)}
    assert len(rows) == 4
    direct = evaluate_policy(
        "random", n_episodes=6, seed=500, shield=True, env_kwargs={"random_layout": True}
    )
    row = rows[("random", True)]
    assert row["shielded"] and row["config"]["seeds"] == [500, 505]
    assert row["episodes"] == [e.to_dict() for e in direct.episodes]
    assert row["metrics"] == json.loads(json.dumps({"m": direct.metrics.to_dict()}))["m"]
    # the same schema as scripts/evaluate.py, plus Wilson intervals per cell
    lo, hi = row["metrics"]["satisfaction_ci"]
    assert 0.0 <= lo <= row["metrics"]["satisfaction_rate"] <= hi <= 1.0
    for name in ("evaluation.csv", "episodes.csv", "sweep.json"):
        assert (serial_small / name).is_file()


def test_resume_redoes_only_missing_chunks(serial_small: Path, tmp_path: Path) -> None:
    out = tmp_path / "resume"
    (out / "chunks").mkdir(parents=True)
    stored = sorted((serial_small / "chunks").glob("*.json"))
    assert len(stored) == 12
    for p in stored[1:]:  # as if the first run had died before one chunk was stored
        (out / "chunks" / p.name).write_bytes(p.read_bytes())
    res = run_sweep(SweepConfig.from_dict(SMALL), out, executor="serial", log=None)
    assert res.summary["chunks_run"] == 1 and res.summary["reused"]["chunks"] == 11
    assert table(out) == table(serial_small)
    again = run_sweep(SweepConfig.from_dict(SMALL), out, executor="serial", log=None)
    assert again.summary["chunks_run"] == 0
    fresh = run_sweep(SweepConfig.from_dict(SMALL), out, executor="serial", resume=False, log=None)
    assert fresh.summary["chunks_run"] == 12


def test_failed_chunk_is_reported_and_the_run_is_incomplete(tmp_path: Path) -> None:
    cfg = SweepConfig.from_dict(
        {
            **SMALL,
            "env_kwargs": [{"n_obstacles": -1, "random_layout": True}],
            "policies": ["zero"],
            "shields": [{"shield": True}],
        }
    )
    res = run_sweep(cfg, tmp_path, executor="serial", log=None)
    assert not res.complete
    assert len(res.summary["failures"]) == 3 and res.results == []
    assert "n_obstacles" in res.summary["failures"][0]["error"]
    assert res.summary["missing_cells"] == [cfg.cells()[0].label]


# ------------------------------------------------------------------------------------------
# Ray
# ------------------------------------------------------------------------------------------
@pytest.mark.slow  # (about 10 s: starts a local Ray cluster)
def test_ray_two_workers_equals_serial(serial_small: Path, tmp_path: Path) -> None:
    res = run_sweep(SweepConfig.from_dict(SMALL), tmp_path, workers=2, log=None)
    assert res.complete and res.summary["workers"] == 2 and res.summary["executor"] == "ray"
    assert res.summary["attempts_total"] == 12 and not res.summary["retried"]
    assert table(tmp_path) == table(serial_small)


def _busy_workers() -> list[int]:
    """pids of Ray workers in the middle of a chunk, from the sweep's attempt ledger."""
    from sttcbf_gym.sweep import LEDGER_PREFIX

    if not ray.is_initialized():
        return []
    for info in ray.util.list_named_actors(all_namespaces=True):
        name = info["name"] if isinstance(info, dict) else info
        if name.startswith(LEDGER_PREFIX):
            ns = info.get("namespace") if isinstance(info, dict) else None
            ledger = ray.get_actor(name, namespace=ns)
            return list(ray.get(ledger.running.remote()))
    return []


@pytest.mark.slow
def test_killed_worker_is_retried_and_every_cell_is_present(
    serial_small: Path, tmp_path: Path
) -> None:
    killed: list[int] = []

    def kill_one() -> None:
        deadline = time.monotonic() + 120.0
        while not killed and time.monotonic() < deadline:
            try:
                pids = _busy_workers()
            except Exception:  # Ray still starting
                pids = []
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.02)

    t = threading.Thread(target=kill_one, daemon=True)
    t.start()
    res = run_sweep(SweepConfig.from_dict(SMALL), tmp_path, workers=2, log=None)
    t.join(5.0)
    assert killed, "no evaluation worker was seen running"
    assert res.complete and not res.summary["failures"]
    assert res.summary["retried"], "the killed chunk should have been run twice"
    assert res.summary["attempts_total"] > 12
    assert table(tmp_path) == table(serial_small)


# ------------------------------------------------------------------------------------------
# training runs and SB3 zips
# ------------------------------------------------------------------------------------------
TINY_TRAIN: dict[str, Any] = {
    "timesteps": 256,
    "n_envs": 1,
    "n_steps": 128,
    "batch_size": 64,
    "n_epochs": 1,
    "eval_freq": 0,
    "checkpoint_freq": 0,
}


@pytest.mark.slow
def test_training_runs_are_evaluated_and_reused(tmp_path: Path) -> None:
    cfg = SweepConfig.from_dict(
        {
            "policies": ["zero"],
            "seeds": [7],
            "episodes": 2,
            "chunk_episodes": 1,
            "train": TrainGrid(seeds=[0, 1], base=TINY_TRAIN),
        }
    )
    res = run_sweep(cfg, tmp_path, workers=2, log=None)
    assert res.complete
    names = [r.name for r in res.results]
    assert names == ["min-norm STT-CBF (zero)", "PPO seed 0", "PPO seed 1"]
    runs = sorted((tmp_path / "train").iterdir())
    assert len(runs) == 2 and all((r / "model.zip").is_file() for r in runs)
    assert all(r.metrics.n_episodes == 2 for r in res.results)
    # seeds make different policies (else the grid over training seeds is meaningless)
    assert res.results[1].episodes != res.results[2].episodes
    # resumed serially: no training, no evaluation, the same table
    again = run_sweep(cfg, tmp_path, executor="serial", log=None)
    assert again.summary["reused"] == {"train": 2, "chunks": 6}
    assert [r.episodes for r in again.results] == [r.episodes for r in res.results]
    # a stored model given as a zip path evaluates like its trained cell
    zcfg = SweepConfig.from_dict(
        {"policies": [str(runs[0] / "model.zip")], "seeds": [7], "episodes": 2, "chunk_episodes": 1}
    )
    zres = run_sweep(zcfg, tmp_path / "zip", executor="serial", log=None)
    trained = {r.name: r for r in res.results}
    key = runs[0].name
    label = next(c.label for c in cfg.cells() if c.policy.endswith(key))
    assert zres.results[0].episodes == trained[label].episodes


def test_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(
        [
            "--serial",
            "--policy",
            "zero",
            "--shield",
            "both",
            "--episodes",
            "2",
            "--chunk",
            "1",
            "--seed",
            "3",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "2 episodes" not in printed and "4 episodes in 2 cells" in printed
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert summary["config"]["shields"] == [{"shield": True}, {"shield": False}]
    assert math.isfinite(summary["eval_wall_time"])


def test_config_file_typo_names_the_nearest_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sttcbf_gym.cli import EXIT_USAGE, run_main

    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps({**SMALL, "chunk_episode": 1}))
    argv = ["--serial", "--config", str(grid), "--out", str(tmp_path / "out")]
    assert run_main(main, argv, prog="sweep.py") == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"sweep.py: error: --config {str(grid)!r}: unknown sweep config ")
    assert "key 'chunk_episode' (did you mean 'chunk_episodes'?); valid: 'env_ids'," in err[0]
    assert not (tmp_path / "out").exists()
