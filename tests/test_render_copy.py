"""Copies and pickles of the environments, quiet pybullet start-up, and rendering.

Copies: a copy of MultiUAVPayload-v0 owns its own pybullet client and continues from the same
state; pybullet is deterministic given the same state, so original and copy fed the same
actions produce bit-identical trajectories (asserted exactly). Closing or collecting one
never affects the other.
"""

from __future__ import annotations

import copy
import ctypes
import gc
import pickle

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest

import sttcbf_gym  # noqa: F401 - registers the environments
from sttcbf_gym.envs.multi_uav import MultiUAVPayloadEnv
from sttcbf_gym.shields import STTCBFShield

UAV_ID = "MultiUAVPayload-v0"
ROBOT_ID = "OmniRobotPTRAS-v0"


def _pickle_copy(env: gym.Env) -> gym.Env:
    return pickle.loads(pickle.dumps(env))


COPIERS = {"deepcopy": copy.deepcopy, "pickle": _pickle_copy}
UAV_COPIERS = {**COPIERS, "copy": lambda env: copy.copy(env.unwrapped)}


def _actions(n: int, seed: int = 1) -> np.ndarray:
    # smooth-ish commands keep the vehicle in the room for the whole comparison
    return np.random.default_rng(seed).uniform(-0.3, 0.3, (n, 3)).astype(np.float32)


def _run(env: gym.Env, actions: np.ndarray) -> tuple[np.ndarray, list[float]]:
    obs, rew = [], []
    for a in actions:
        o, r, term, trunc, _ = env.step(a)
        obs.append(o)
        rew.append(r)
        assert not (term or trunc)
    return np.array(obs), rew


def _connected(cid: int) -> bool:
    return bool(p.getConnectionInfo(physicsClientId=cid)["isConnected"])


@pytest.fixture
def uav():
    env = gym.make(UAV_ID)
    env.reset(seed=3)
    _run(env, _actions(6, seed=0))  # mid-episode: velocities, gimbal angles, time all non-zero
    yield env
    env.close()


# --------------------------------------------------------------------------------------------
# item 4: copyable UAV env
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("how", sorted(UAV_COPIERS))
def test_uav_copy_continues_from_the_same_state_bit_identically(uav, how):
    twin = UAV_COPIERS[how](uav)
    try:
        base, tb = uav.unwrapped, twin.unwrapped
        assert tb is not base and tb._cid != base._cid
        assert _connected(tb._cid) and _connected(base._cid)
        assert tb.t == base.t > 0.0
        acts = _actions(30)
        obs_a, rew_a = _run(uav, acts)
        obs_b, rew_b = _run(twin, acts)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b
        np.testing.assert_array_equal(base.payload_position, tb.payload_position)
        np.testing.assert_array_equal(base.uav_tilts(), tb.uav_tilts())
        # the RNG is copied too: the next seeded-less reset draws the same start
        np.testing.assert_array_equal(uav.reset()[0], twin.reset()[0])
    finally:
        twin.close()


@pytest.mark.parametrize("how", sorted(COPIERS))
def test_uav_copy_is_independent_of_the_original(uav, how):
    """Stepping the copy leaves the original's world untouched, and vice versa."""
    ref = copy.deepcopy(uav)  # the original's future without interference
    twin = COPIERS[how](uav)
    try:
        _run(twin, _actions(10, seed=5))  # different actions on the copy
        obs_a, _ = _run(uav, _actions(10))
        obs_r, _ = _run(ref, _actions(10))
        np.testing.assert_array_equal(obs_a, obs_r)
    finally:
        twin.close()
        ref.close()


@pytest.mark.parametrize("how", sorted(COPIERS))
def test_uav_collecting_or_closing_one_never_affects_the_other(uav, how):
    twin = COPIERS[how](uav)
    cid = twin.unwrapped._cid
    del twin
    gc.collect()
    assert not _connected(cid)  # the copy's own client went with it
    uav.step(np.zeros(3, np.float32))  # before the fix: "Not connected to physics server"
    twin = COPIERS[how](uav)
    uav.close()
    twin.step(np.zeros(3, np.float32))
    assert _connected(twin.unwrapped._cid)
    twin.close()


def test_uav_copy_of_a_closed_env_reconnects_on_reset():
    env = MultiUAVPayloadEnv()
    env.close()
    assert env._cid == -1  # a stale id could reach a later env's world (ids are reused)
    twin = copy.deepcopy(env)
    assert twin._client is None
    twin.reset(seed=0)
    twin.step(np.zeros(3))
    twin.close()
    env.measure_tracking(0.2, settle=0.0)  # reconnects too, instead of using a stale id
    env.close()


def test_shielded_uav_deepcopies_with_the_shield_on_the_copy(uav):
    shielded = STTCBFShield(uav)
    shielded.reset(seed=4)
    acts = _actions(8)
    twin = copy.deepcopy(shielded)
    try:
        assert twin.unwrapped is not uav.unwrapped
        # the shield's bound protocol methods follow the copy
        assert twin._base is twin.unwrapped
        obs_a, _ = _run(shielded, acts)
        obs_b, _ = _run(twin, acts)
        np.testing.assert_array_equal(obs_a, obs_b)
    finally:
        twin.close()


# --------------------------------------------------------------------------------------------
# the robot env copies and pickles too, also after rendering
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("how", sorted(COPIERS))
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_robot_copies_and_pickles(how, render_mode):
    env = gym.make(ROBOT_ID, render_mode=render_mode)
    env.reset(seed=2)
    env.step(np.array([0.2, 0.1, 0.0], np.float32))
    if render_mode:
        env.render()
    twin = COPIERS[how](env)
    acts = _actions(10)
    obs_a, _ = _run(env, acts)
    obs_b, _ = _run(twin, acts)
    np.testing.assert_array_equal(obs_a, obs_b)
    if render_mode:  # before the fix: the copied canvas had no renderer
        np.testing.assert_array_equal(env.render(), twin.render())
    env.close()
    twin.close()


# --------------------------------------------------------------------------------------------
# item 8b: pybullet's start-up prints
# --------------------------------------------------------------------------------------------
def _flush_c_stdio() -> None:
    # pybullet prints with C stdio; on a file (capfd) the text waits in the C buffer until it
    # is flushed, so flush before reading or a print would go unseen
    ctypes.CDLL(None).fflush(None)


def test_make_prints_nothing(capfd):
    capfd.readouterr()
    env = gym.make(UAV_ID)
    env.reset(seed=0)
    twin = copy.deepcopy(env)  # a copy connects too
    _flush_c_stdio()
    out, err = capfd.readouterr()
    env.close()
    twin.close()
    assert "argv[0]" not in out and out == ""
    assert "pybullet build time" not in err


def test_fresh_process_make_prints_nothing():
    """In a fresh process, where pybullet is first imported by the env module (its build-time
    line goes to stderr on import) and connected on make."""
    import os
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, sttcbf_gym\n"
        "env = gym.make('MultiUAVPayload-v0'); env.reset(seed=0); env.close()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, check=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.stdout == ""
    assert "pybullet build time" not in proc.stderr and "argv[0]" not in proc.stderr


def test_drop_lines_passes_other_output_on(capfd):
    from sttcbf_gym.quiet import drop_lines

    libc = ctypes.CDLL(None)
    with drop_lines(1, "argv[0]="):
        libc.printf(b"argv[0]=\n")
        libc.printf(b"kept line\n")
        print("python line")
    _flush_c_stdio()
    out, _ = capfd.readouterr()
    assert sorted(out.splitlines()) == ["kept line", "python line"]


# --------------------------------------------------------------------------------------------
# item 7a: robot frames (blitted onto a cached background)
# --------------------------------------------------------------------------------------------
def test_robot_blitted_frame_equals_a_fresh_drawing():
    """After many frames, the blitted frame shows no trace of earlier ones: it equals the
    first frame drawn by a fresh view of the same state."""
    env = gym.make(ROBOT_ID, render_mode="rgb_array")
    env.reset(seed=5)
    env.render()
    for a in _actions(25, seed=2):
        env.step(a)
        frame = env.render()
    twin = copy.deepcopy(env)  # same state, no picture yet
    assert twin.unwrapped._view is None
    fresh = twin.render()
    assert frame.shape == (500, 500, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, fresh)
    env.step(np.zeros(3, np.float32))
    assert not np.array_equal(env.render(), fresh)  # and the picture does move
    env.close()
    twin.close()


def test_superlevel_boundary_is_the_zero_level_of_b():
    from sttcbf_gym.barrier import barrier_of_error
    from sttcbf_gym.envs.robot_view import superlevel_boundary

    a1, a2 = 2.0, 2.0
    pts = superlevel_boundary(a1, a2, 361)
    np.testing.assert_allclose(barrier_of_error(pts, a1, a2)[0], 0.0, atol=1e-9)
    assert np.all(np.abs(pts) < 1.0)  # C(t) inside the tube box
    # enclosed area (shoelace) against a dense grid of [-1, 1]^2
    x, y = pts[:, 0], pts[:, 1]
    area = 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))
    g = np.linspace(-1.0, 1.0, 1001)
    grid = np.stack(np.meshgrid(g, g), axis=-1)
    frac = float((barrier_of_error(grid, a1, a2)[0] >= 0.0).mean())
    assert area == pytest.approx(4.0 * frac, rel=5e-3)


# --------------------------------------------------------------------------------------------
# item 7c: render_mode="human" without a display is an error at make
# --------------------------------------------------------------------------------------------
def test_robot_human_mode_with_a_non_interactive_backend_raises():
    import matplotlib.pyplot as plt

    if plt.get_backend().lower() != "agg":
        pytest.skip("needs the non-interactive agg backend (the test default without display)")
    with pytest.raises(RuntimeError, match=r"non-interactive.*render_mode='rgb_array'"):
        gym.make(ROBOT_ID, render_mode="human")


def test_robot_human_mode_with_a_toolkit_backend_and_no_display_raises(monkeypatch):
    import sys

    import matplotlib.pyplot as plt

    from sttcbf_gym.envs.robot_view import check_human_display

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    monkeypatch.setattr(plt, "get_backend", lambda: "TkAgg")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match=r"needs a display.*set DISPLAY"):
        check_human_display()
    monkeypatch.setenv("DISPLAY", ":0")
    check_human_display()  # a toolkit backend with a display is fine


def test_uav_human_mode_without_display_names_the_choices(monkeypatch):
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match=r"display.*render_mode='rgb_array'.*set DISPLAY"):
        gym.make(UAV_ID, render_mode="human")


# --------------------------------------------------------------------------------------------
# item 7b: UAV frames follow the payload, boxes are translucent, the path is drawn
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flying():
    """A rendering UAV env 4 s into an episode of the tube-centre policy."""
    from sttcbf_gym.envs.multi_uav import TubeCentrePolicy

    env = MultiUAVPayloadEnv(render_mode="rgb_array")
    pol = TubeCentrePolicy(env)
    obs, _ = env.reset(seed=0)
    for _ in range(80):
        obs, *_ = env.step(pol(obs))
    yield env
    env.close()


def _payload_pixels(env: MultiUAVPayloadEnv) -> np.ndarray:
    """(row, col) of the pixels where the camera sees the payload (pybullet's segmentation)."""
    cam = env._camera
    view, proj = cam.matrices(env._client, env.payload_position)
    seg = np.reshape(
        env._client.getCameraImage(
            cam.width, cam.height, view, proj, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
        )[4],
        (cam.height, cam.width),
    )
    body, link = seg & ((1 << 24) - 1), (seg >> 24) - 1
    return np.argwhere((seg >= 0) & (body == env.body) & (link == -1))


def test_uav_frame_follows_the_payload_and_shows_it_large(flying):
    frame = flying.render()
    assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8
    px = _payload_pixels(flying)
    assert len(px) > 1000  # before: about 20 px wide (~150 px in all), in opaque boxes
    centre = px.mean(axis=0)
    assert abs(centre[0] - 180) < 40 and abs(centre[1] - 240) < 40


def test_uav_boxes_are_translucent_and_occluded_correctly(flying):
    from sttcbf_gym.envs.uav_view import BoxStyle, TranslucentBox

    cam, client, target = flying._camera, flying._client, flying.payload_position
    none = np.zeros((0, 3))
    plain = cam.frame(client, target, [], none).astype(float)
    pay = _payload_pixels(flying)
    style = BoxStyle((1.0, 0.0, 1.0), alpha=0.4, edge_alpha=0.4)
    # a box between the camera and the payload: the payload shows through it, blended
    view = np.asarray(cam.matrices(client, target)[0]).reshape(4, 4).T
    eye = -view[:3, :3].T @ view[:3, 3]
    mid = target + 0.5 * (eye - target)  # its edges lie outside the payload's pixels
    front = TranslucentBox(tuple(mid - 0.6), tuple(mid + 0.6), style)
    tinted = cam.frame(client, target, [front], none).astype(float)
    expect = 0.6 * plain + 0.4 * 255.0 * np.array(style.rgb)
    on = tinted[pay[:, 0], pay[:, 1]]
    np.testing.assert_allclose(on, expect[pay[:, 0], pay[:, 1]], atol=1.5)
    # a box behind the payload leaves the payload's pixels untouched
    far = target - 1.5 * (eye - target) / np.linalg.norm(eye - target)
    back = TranslucentBox(tuple(far - 0.5), tuple(far + 0.5), style)
    behind = cam.frame(client, target, [back], none).astype(float)
    np.testing.assert_array_equal(behind[pay[:, 0], pay[:, 1]], plain[pay[:, 0], pay[:, 1]])
    assert np.any(behind != plain)  # but the box is drawn around it


def test_uav_frame_draws_the_payload_path(flying):
    purple = np.array([110, 40, 170])

    def trail_pixels(img: np.ndarray) -> int:
        return int((np.abs(img.astype(int) - purple).sum(axis=-1) < 10).sum())

    assert len(flying._trail) == 81  # the start and every step
    assert trail_pixels(flying.render()) > 100
    twin = copy.deepcopy(flying)
    twin.reset(seed=0)
    assert trail_pixels(twin.render()) == 0  # a new episode starts a new path
    twin.close()


# --------------------------------------------------------------------------------------------
# item 7d: the README's RecordVideo snippet writes an mp4 (the "video" extra)
# --------------------------------------------------------------------------------------------
def test_record_video_snippet_writes_an_mp4(tmp_path, monkeypatch):
    pytest.importorskip("moviepy", reason="the 'video' extra (moviepy) is not installed")
    import imageio.v3 as iio  # a moviepy dependency

    monkeypatch.chdir(tmp_path)
    # --- the README snippet ("Recording videos"), verbatim but for the noqa ----------------
    from gymnasium.wrappers import RecordVideo

    from sttcbf_gym import STTCBFShield

    # the shield goes directly around the environment; RecordVideo (and any other wrapper) outside
    env = STTCBFShield(gym.make("OmniRobotPTRAS-v0", render_mode="rgb_array"))
    env = RecordVideo(env, video_folder="videos", name_prefix="shielded",
                      episode_trigger=lambda episode: episode == 0)
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())  # noqa: RUF059
        done = terminated or truncated
    env.close()  # writes videos/shielded-episode-0.mp4
    # --- end of snippet -------------------------------------------------------------------
    path = tmp_path / "videos" / "shielded-episode-0.mp4"
    assert path.is_file() and path.stat().st_size > 10_000
    frames = iio.imread(path)
    assert frames.ndim == 4 and frames.shape[1:] == (500, 500, 3)
    steps = round(info["t"] / env.unwrapped.control_period)
    # a frame at reset and after every step (the encoder may merge the last one)
    assert steps <= len(frames) <= steps + 1


# --------------------------------------------------------------------------------------------
# item 7e: the animated GIF of a shielded episode
# --------------------------------------------------------------------------------------------
def test_shielded_robot_gif(tmp_path):
    from PIL import Image

    from sttcbf_gym.animation import main, shielded_robot_gif

    path = tmp_path / "ep.gif"
    s = shielded_robot_gif(path, frames=6, px=128, seed=1)
    assert s["frames"] == 6 and s["bytes"] == path.stat().st_size
    assert not s["violated"] and s["min_b"] >= 0.0  # the adversary is shielded
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 6 and im.size == (128, 128)
        im.seek(5)
        last = np.asarray(im.convert("RGB"))
    assert last.std() > 5
    assert main([str(tmp_path / "x.gif"), "--frames", "1"]) == 2  # a clear error, no traceback


def test_shipped_gif_is_small_and_animated():
    from pathlib import Path

    from PIL import Image

    gif = Path(__file__).resolve().parent.parent / "docs" / "figures" / "robot_shielded_episode.gif"
    assert gif.stat().st_size < 2_000_000
    with Image.open(gif) as im:
        assert im.n_frames >= 40 and max(im.size) <= 400


def test_benchmark_render_section():
    import importlib.util
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "scripts" / "benchmark.py"
    spec = importlib.util.spec_from_file_location("sttcbf_benchmark", script)
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # dataclasses look their module up there
    try:
        spec.loader.exec_module(bench)
    finally:
        del sys.modules[spec.name]
    out = bench.section_render(bench.QUICK)
    robot = out["robot_rgb_array_ms"]
    assert robot["n"] == 20 and robot["median"] > 0 and robot["shape"] == [500, 500, 3]
    assert robot["target"]["bound_ms"] == 15.0 and isinstance(robot["target"]["met"], bool)
    assert out["uav_rgb_array_ms"]["shape"] == [360, 480, 3]


@pytest.mark.parametrize("env_id", [ROBOT_ID, UAV_ID])
def test_headless_metadata_lists_only_usable_render_modes(env_id, monkeypatch):
    """gymnasium's check_env makes every listed render mode: without a display "human" is
    not listed (making it is the clear error above), so the checker passes headless."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = gym.make(env_id)
    assert env.unwrapped.metadata["render_modes"] == ["rgb_array"]
    assert "human" in type(env.unwrapped).metadata["render_modes"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)  # includes the render check of every listed mode
    env.close()
