"""sttcbf-gym: Gymnasium environments and an STT-CBF safety shield for PT-RAS tasks.

Importing the package registers the environments (Gymnasium 1.x has no plugin entry points):
``OmniRobotPTRAS-v0`` and ``MultiUAVPayload-v0``. The math core (spec -> tube -> barrier -> QP)
is importable without creating any environment.
"""

import gymnasium

from sttcbf_gym import kernel_cache

# before any compiled module is imported: drop cached kernels built from other sources
kernel_cache.refresh()

from sttcbf_gym.barrier import STTBarrier, validate_parameters  # noqa: E402
from sttcbf_gym.controllers import make_policy  # noqa: E402
from sttcbf_gym.shields import STTCBFShield  # noqa: E402
from sttcbf_gym.spec import Box, ReachWindow, Spec, SpecError, UnsafeBox  # noqa: E402
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube  # noqa: E402

__all__ = [
    "Box",
    "EvaluationResult",
    "InfeasibleSpecError",
    "ReachWindow",
    "STTBarrier",
    "STTCBFShield",
    "Spec",
    "SpecError",
    "Tube",
    "UnsafeBox",
    "evaluate_policy",
    "make_policy",
    "synthesize_tube",
    "validate_parameters",
]


def __getattr__(name: str) -> object:
    # the evaluation API may pull in stable-baselines3 (the "rl" extra): import it on use
    if name in ("evaluate_policy", "EvaluationResult"):
        from sttcbf_gym import evaluation

        return getattr(evaluation, name)
    raise AttributeError(f"module 'sttcbf_gym' has no attribute {name!r}")

__version__ = "0.1.0"

if "OmniRobotPTRAS-v0" not in gymnasium.registry:
    gymnasium.register(
        id="OmniRobotPTRAS-v0",
        entry_point="sttcbf_gym.envs.omni_robot:OmniRobotPTRASEnv",
        vector_entry_point="sttcbf_gym.envs.omni_robot_vector:OmniRobotPTRASVectorEnv",
        max_episode_steps=None,
    )
if "MultiUAVPayload-v0" not in gymnasium.registry:
    # pybullet is imported only when the environment is made
    gymnasium.register(
        id="MultiUAVPayload-v0",
        entry_point="sttcbf_gym.envs.multi_uav:MultiUAVPayloadEnv",
        max_episode_steps=None,
    )
