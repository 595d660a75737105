"""Animated GIF of one shielded OmniRobotPTRAS-v0 episode with its tube slice.

    python -m sttcbf_gym.animation docs/figures/robot_shielded_episode.gif

Each frame shows X, S, T and the obstacles, the tube slice [gamma_lower(t), gamma_upper(t)]
(orange box), the barrier's safe set C(t) = {x : b(t, x) >= 0} (dashed curve), the path so
far and the robot (:class:`~sttcbf_gym.envs.robot_view.RobotView`). The default policy is
the mixed adversarial one (drives b down, with random actions mixed in): the shield keeps
the robot inside C(t) all the same.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sttcbf_gym  # noqa: F401 - registers the environments
from sttcbf_gym.controllers import make_policy
from sttcbf_gym.envs.robot_view import RobotView
from sttcbf_gym.shields import STTCBFShield

__all__ = ["main", "shielded_robot_gif"]

ROBOT_ID = "OmniRobotPTRAS-v0"


def _episode_frames(
    env: gym.Env, policy: Any, seed: int, px: int
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Run one episode; a frame at reset and after every step."""
    base = env.unwrapped
    view = RobotView(px)
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    path = [tuple(base.position)]

    def snap() -> np.ndarray:
        view.draw(base.task_spec, base.tube, base.t, base.state, path, base.barrier_value(),
                  base.a1, base.a2)
        return view.rgb()

    frames = [snap()]
    b_min = base.barrier_value()
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        path.append(tuple(base.position))
        frames.append(snap())
        b_min = min(b_min, info["spec"]["b"])
        if terminated or truncated:
            break
    summary = {
        "steps": len(frames) - 1,
        "success": bool(info["is_success"]),
        "violated": bool(info["spec"]["violated"]),
        "min_b": float(b_min),
        "t_end": float(base.t),
    }
    return frames, summary


def _write_gif(path: Path, frames: Sequence[np.ndarray], fps: float) -> None:
    """One shared 64-colour palette, no dithering: flat colours compress well."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    palette = images[len(images) // 2].quantize(64, dither=Image.Dither.NONE)
    pal = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    path.parent.mkdir(parents=True, exist_ok=True)
    pal[0].save(path, save_all=True, append_images=pal[1:], duration=round(1000.0 / fps),
                loop=0, optimize=True)


def shielded_robot_gif(
    path: str | Path,
    *,
    policy: str = "adversarial-mixed",
    seed: int = 0,
    frames: int = 80,
    px: int = 320,
    fps: float = 10.0,
) -> dict[str, Any]:
    """Write the GIF of one shielded episode to ``path``; returns a summary (steps, success,
    min b over the control instants, frames written, file size in bytes).

    ``frames`` frames are picked evenly over the episode (first and last included; all of
    them if the episode is shorter); ``px`` is the frame width and height in pixels.
    """
    if not (isinstance(frames, int) and frames >= 2):
        raise ValueError(f"frames must be an int >= 2, got {frames!r}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    env = STTCBFShield(gym.make(ROBOT_ID))
    try:
        pol = make_policy(policy, env, seed=seed)
        shots, summary = _episode_frames(env, pol, seed, px)
    finally:
        env.close()
    idx = np.unique(np.round(np.linspace(0, len(shots) - 1, min(frames, len(shots)))))
    out = Path(path)
    _write_gif(out, [shots[int(i)] for i in idx], fps)
    summary.update(policy=policy, seed=seed, frames=len(idx), px=px, bytes=out.stat().st_size)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sttcbf_gym.animation", description=__doc__.split("\n")[0]
    )
    parser.add_argument("path", help="output .gif file")
    parser.add_argument("--policy", default="adversarial-mixed",
                        help="built-in policy (random, zero, adversarial, adversarial-mixed, "
                        "stt-baseline); default adversarial-mixed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--px", type=int, default=320)
    parser.add_argument("--fps", type=float, default=10.0)
    args = parser.parse_args(argv)
    try:
        s = shielded_robot_gif(args.path, policy=args.policy, seed=args.seed,
                               frames=args.frames, px=args.px, fps=args.fps)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.path}: {s['frames']} frames, {s['bytes'] / 1e6:.2f} MB; episode of "
          f"{s['steps']} steps, success {s['success']}, min b {s['min_b']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
