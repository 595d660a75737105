"""Gymnasium environments for prescribed-time reach-avoid-stay tasks."""

from sttcbf_gym.envs.layouts import default_spec
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv

__all__ = ["OmniRobotPTRASEnv", "default_spec"]
