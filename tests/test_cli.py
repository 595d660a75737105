"""The scripts as command-line tools: one-line usage errors (exit 2), ``--debug``, arguments
checked before any work, SB3 models checked against the env, staged ``--out``, progress,
``--spec``. Subprocess runs for what only a real process shows (exit codes, stderr, Ctrl-C);
``run_main`` in-process (the scripts' own code path) for the rest, to stay fast."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from strategies import run_script, script_env

from sttcbf_gym import cli, evaluation, reproduce, sweep, training
from sttcbf_gym.envs.layouts import default_spec
from sttcbf_gym.spec import Spec

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ROOT / "scripts"
UAV = "MultiUAVPayload-v0"
TRAIN_TINY = (
    "--timesteps 128 --n-envs 1 --n-steps 64 --batch-size 32 --n-epochs 1 --eval-freq 0 "
    "--checkpoint-freq 0 --no-progress --no-tensorboard --final-episodes 1"
).split()


def _script(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return run_script(name, *args, cwd=cwd)


def _lines(stderr: str) -> list[str]:
    # pybullet's own start-up print (a separate finding of the same issue) is not ours
    return [s for s in stderr.splitlines() if s.strip() and not s.startswith("pybullet build")]


def _one_error_line(stderr: str, prog: str) -> str:
    lines = _lines(stderr)
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    return lines[0]


def _run(main: Any, argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = cli.run_main(main, argv, prog="tool")
    return code, capsys.readouterr().err


def _spec_file(tmp_path: Path, n_unsafe: int = 1) -> tuple[Path, dict[str, Any]]:
    d = default_spec().to_dict()
    d["unsafe"] = d["unsafe"][:n_unsafe]
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(d))
    return p, d


@pytest.fixture(scope="module")
def omni_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An (untrained) SB3 PPO for OmniRobotPTRAS-v0, saved as train_ppo.py saves one."""
    from stable_baselines3 import PPO

    folder = tmp_path_factory.mktemp("omni_model")
    env = gym.make("OmniRobotPTRAS-v0")
    PPO("MlpPolicy", env, n_steps=64, batch_size=32, device="cpu").save(folder / "model.zip")
    env.close()
    (folder / "config.json").write_text(json.dumps({"env_id": "OmniRobotPTRAS-v0"}))
    return folder / "model.zip"


# ------------------------------------------------------------------------------------------
# one-line errors, exit 2, --debug (real processes)
# ------------------------------------------------------------------------------------------
def test_unknown_policy_is_one_line_naming_the_builtins(tmp_path: Path) -> None:
    proc = _script("evaluate.py", "--policy", "rand", "--out", "ev", cwd=tmp_path)
    assert proc.returncode == 2
    line = _one_error_line(proc.stderr, "evaluate.py")
    assert "neither a built-in policy" in line and "SB3 model file" in line
    for name in evaluation.BUILTIN_POLICIES:
        assert name in line
    assert "did you mean 'random'?" in line
    assert not (tmp_path / "ev").exists() and list(tmp_path.iterdir()) == []


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    proc = _script("evaluate.py", "--policy", "rand", "--debug", cwd=tmp_path)
    assert proc.returncode == 2
    assert "Traceback" in proc.stderr and "PolicyNotFoundError" in proc.stderr
    assert _lines(proc.stderr)[-1].startswith("evaluate.py: error: policy 'rand'")


def test_argparse_errors_are_one_line(tmp_path: Path) -> None:
    proc = _script("benchmark.py", "--sections", "bogus", cwd=tmp_path)
    assert proc.returncode == 2
    line = _one_error_line(proc.stderr, "benchmark.py")
    assert "invalid choice: 'bogus'" in line and "machine" in line


@pytest.mark.slow  # (about 17 s)
def test_interrupt_leaves_no_output(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPTS / "evaluate.py"), "--policy", "zero", "--episodes", "100",
         "--no-plots", "--out", "ev"],
        cwd=tmp_path, env=script_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # a test run started in the background (nohup ... &) ignores SIGINT, and a child
        # inherits that: give the script the default handler, as in a terminal
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.default_int_handler),
    )  # fmt: skip
    assert proc.stderr is not None
    # the first progress line (after 10 episodes) shows the run is under way
    for line in proc.stderr:
        if "episodes" in line:
            break
    assert "10/100 episodes" in line, line
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == cli.EXIT_INTERRUPTED, err
    assert err.strip().endswith("evaluate.py: interrupted") and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # neither ev nor its temporary folder


# ------------------------------------------------------------------------------------------
# checks before any work (in-process, same code path as the scripts)
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("main", "argv", "needle"),
    [
        (evaluation.main, ["--polcy", "zero"], "did you mean '--policy'?"),
        (evaluation.main, ["--episodes", "0"], "--episodes must be >= 1"),
        (evaluation.main, ["--env", "OmniRobot-v0"], "unknown env id 'OmniRobot-v0'"),
        (evaluation.main, ["--env-kwargs", "{bad"], "--env-kwargs: not valid JSON"),
        (evaluation.main, ["--env-kwargs", '{"n_obstacles": 99}'], "n_obstacles must be in"),
        (evaluation.main, ["--alpha", "-1"], "alpha must be"),
        (evaluation.main, ["--intersample", "-2"], "intersample must be an int >= 0"),
        (training.main, [*TRAIN_TINY, "--net-arch", "64,x"], "--net-arch: hidden sizes"),
        (training.main, [*TRAIN_TINY, "--batch-size", "999"], "exceeds the rollout size"),
        (training.main, [*TRAIN_TINY, "--env-kwargs", "[1]"], "must be a JSON object"),
        (sweep.main, ["--serial", "--policy", "rand"], "did you mean 'random'?"),
        (sweep.main, ["--serial", "--shield-kwargs", '{"alpha": 0}'], "alpha must be"),
        (sweep.main, ["--serial", "--workers", "0"], "--workers must be >= 1"),
        (reproduce.main, ["--case", "uav", "--quick"], "--quick applies to --case robot"),
        (reproduce.main, ["--case", "robot", "--paper-timing"], "--paper-timing applies to"),
        (reproduce.main, ["--figure-start", "e0 = 0.6"], "--figure-start must be one of"),
    ],
)
def test_bad_arguments_fail_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], main: Any, argv: list[str], needle: str
) -> None:
    out = tmp_path / "out"
    code, err = _run(main, [*argv, "--out", str(out)], capsys)
    assert code == cli.EXIT_USAGE
    assert _one_error_line(err, "tool") and needle in err, err
    assert list(tmp_path.iterdir()) == []


def test_bad_compare_name_fails_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_training(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("training started")

    monkeypatch.setattr(training, "train", no_training)
    argv = [*TRAIN_TINY, "--compare", "zero,randm", "--out", str(tmp_path / "run")]
    code, err = _run(training.main, argv, capsys)
    assert code == 2
    line = _one_error_line(err, "tool")
    assert "--compare: 'randm' is not a built-in policy" in line and "'random'" in line
    assert list(tmp_path.iterdir()) == []


def test_omni_model_on_the_uav_env_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], omni_model: Path
) -> None:
    if UAV not in gym.registry:
        pytest.skip(f"{UAV} is not registered")
    argv = ["--policy", str(omni_model), "--env", UAV, "--episodes", "1"]
    code, err = _run(evaluation.main, [*argv, "--out", str(tmp_path / "ev")], capsys)
    assert code == 2
    line = _one_error_line(err, "tool")
    assert f"does not fit {UAV}" in line and "trained on OmniRobotPTRAS-v0" in line
    assert list(tmp_path.iterdir()) == []


def test_space_mismatch_in_the_evaluation_layer(omni_model: Path, tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    pend = PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=32, device="cpu")
    with pytest.raises(evaluation.SpaceMismatchError, match="does not fit OmniRobotPTRAS-v0"):
        evaluation.evaluate_policy(pend, "OmniRobotPTRAS-v0", n_episodes=1)
    pend.save(tmp_path / "pendulum.zip")
    cfg = sweep.SweepConfig.from_dict({"policies": [str(tmp_path / "pendulum.zip")]})
    with pytest.raises(ValueError, match=r"OmniRobotPTRAS-v0, env_kwargs \{\}, shield"):
        sweep.check_config(cfg)
    # the matching model passes
    evaluation.plan_evaluation(str(omni_model), n_episodes=1).close()


def test_policy_errors_are_reported(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(obs: Any) -> Any:
        raise RuntimeError("boom")

    res = evaluation.evaluate_policy(broken, "OmniRobotPTRAS-v0", n_episodes=2)
    assert res.metrics.policy_errors == 2
    assert "2 of 2 episodes ended by a policy error" in str(evaluation.error_summary(res))
    # on the command line: a policy failing in every episode is an error (exit 1), loudly
    import sttcbf_gym.controllers as controllers

    monkeypatch.setattr(controllers, "make_policy", lambda *a, **k: broken)
    argv = ["--policy", "zero", "--episodes", "2", "--no-plots", "--quiet"]
    code, err = _run(evaluation.main, [*argv, "--out", str(tmp_path / "ev")], capsys)
    assert code == 1
    assert "error: min-norm STT-CBF (zero) [shield]: 2 of 2 episodes" in err
    assert "RuntimeError: boom" in err


# ------------------------------------------------------------------------------------------
# outputs: staged, --overwrite; progress
# ------------------------------------------------------------------------------------------
def test_failed_run_leaves_no_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def crash(results: Any, out_dir: Any, plots: bool = True) -> None:
        (Path(out_dir) / "evaluation.json").write_text("{half")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(evaluation, "write_report", crash)
    with pytest.raises(RuntimeError, match="disk on fire"):  # an internal error: traceback
        cli.run_main(evaluation.main, ["--policy", "zero", "--episodes", "1", "--quiet",
                                       "--out", str(tmp_path / "ev")])  # fmt: skip
    assert list(tmp_path.iterdir()) == []

    def train_crash(config: Any, out_dir: Any = None) -> None:
        (Path(out_dir) / "config.json").write_text("{}")
        raise RuntimeError("training diverged")

    monkeypatch.setattr(training, "train", train_crash)
    with pytest.raises(RuntimeError, match="training diverged"):
        cli.run_main(training.main, [*TRAIN_TINY, "--out", str(tmp_path / "run")])
    assert list(tmp_path.iterdir()) == []
    capsys.readouterr()


def test_out_exists_needs_overwrite_and_progress(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ev"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    args = ["--policy", "zero", "--episodes", "2", "--no-plots", "--out", str(out)]
    code, err = _run(evaluation.main, args, capsys)
    assert code == 2 and "pass --overwrite" in _one_error_line(err, "tool")
    assert (out / "old.txt").is_file()
    code, err = _run(evaluation.main, [*args, "--overwrite"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [
        "episodes.csv", "evaluation.csv", "evaluation.json"
    ]  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev"]  # no temporary folder left
    # progress over the episodes on stderr (stdout keeps the table), none with --quiet
    assert "[min-norm STT-CBF (zero) [shield]] 1/2 episodes" in err
    assert "[min-norm STT-CBF (zero) [shield]] 2/2 episodes" in err
    code, err = _run(evaluation.main, [*args, "--overwrite", "--quiet"], capsys)
    assert code == 0 and "episodes" not in err


def test_staged_output_merge_keeps_other_files(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    out.mkdir()
    (out / "robot.json").write_text("robot")
    (out / "uav.json").write_text("old uav")
    with cli.staged_output(out, merge=True) as stage:
        (stage / "uav.json").write_text("new uav")
        assert not (out / "uav.json").read_text() == "new uav"
    assert (out / "robot.json").read_text() == "robot"
    assert (out / "uav.json").read_text() == "new uav"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paper"]


# ------------------------------------------------------------------------------------------
# --spec
# ------------------------------------------------------------------------------------------
def test_robot_env_takes_a_spec_dict(tmp_path: Path) -> None:
    _, d = _spec_file(tmp_path)
    env = gym.make("OmniRobotPTRAS-v0", spec=d)
    assert env.unwrapped.task_spec == Spec.from_dict(d) and len(d["unsafe"]) == 1
    env.close()


def test_spec_reaches_evaluate_sweep_and_train(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path, d = _spec_file(tmp_path)
    ev = tmp_path / "ev"
    argv = ["--policy", "zero", "--episodes", "1", "--no-plots", "--quiet", "--spec", str(path)]
    code, err = _run(evaluation.main, [*argv, "--out", str(ev)], capsys)
    assert code == 0, err
    res = json.loads((ev / "evaluation.json").read_text())["results"][0]
    assert res["config"]["env_kwargs"]["spec"] == d
    sw = tmp_path / "sw"
    code, err = _run(sweep.main, ["--serial", "--policy", "zero", "--episodes", "1",
                                  "--spec", str(path), "--out", str(sw)], capsys)  # fmt: skip
    assert code == 0, err
    assert json.loads((sw / "sweep.json").read_text())["config"]["env_kwargs"] == [{"spec": d}]

    seen: dict[str, Any] = {}

    def fake_train(config: training.TrainConfig, out_dir: Any = None) -> None:
        seen["env_kwargs"] = config.env_kwargs
        raise KeyboardInterrupt  # stop here: the spec reached the training configuration

    monkeypatch.setattr(training, "train", fake_train)
    code, _ = _run(training.main, [*TRAIN_TINY, "--spec", str(path),
                                   "--out", str(tmp_path / "run")], capsys)  # fmt: skip
    assert code == cli.EXIT_INTERRUPTED and seen["env_kwargs"] == {"spec": d}
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (None, "no such file"),
        ('{"X": ', "not valid JSON (Expecting value at line 1 column 7)"),
        ("[1, 2]", "must hold a JSON object"),
        ('{"X": {"lower": [0, 0], "upper": [5, 5]}}', "missing key 'windows'"),
    ],
)
def test_bad_spec_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None, needle: str
) -> None:
    path = tmp_path / "spec.json"
    if content is not None:
        path.write_text(content)
    for main in (evaluation.main, training.main, sweep.main):
        extra = TRAIN_TINY if main is training.main else ["--serial"] if main is sweep.main else []
        code, err = _run(main, [*extra, "--spec", str(path), "--out", str(tmp_path / "o")], capsys)
        assert code == 2
        line = _one_error_line(err, "tool")
        assert f"--spec '{path}'" in line and needle in line, line
    assert not (tmp_path / "o").exists()


def test_spec_on_an_env_without_spec_option(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if UAV not in gym.registry:
        pytest.skip(f"{UAV} is not registered")
    path, _ = _spec_file(tmp_path)
    code, err = _run(evaluation.main, ["--env", UAV, "--spec", str(path), "--out",
                                       str(tmp_path / "o")], capsys)  # fmt: skip
    assert code == 2
    line = _one_error_line(err, "tool")
    assert f"{UAV} takes no spec= option" in line and "OmniRobotPTRAS-v0" in line



def test_out_of_the_wrong_kind_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "notes.txt"
    afile.write_text("x")
    code, err = _run(evaluation.main, ["--out", str(afile)], capsys)
    assert code == 2 and "is a file; give a folder" in _one_error_line(err, "tool")
    other = tmp_path / "run"
    other.mkdir()
    (other / "model.zip").write_text("not a sweep")
    code, err = _run(sweep.main, ["--serial", "--out", str(other)], capsys)
    assert code == 2 and "holds no sweep" in _one_error_line(err, "tool")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "run"]
    assert [p.name for p in other.iterdir()] == ["model.zip"]
