"""sttcbf-gym: Gymnasium environments and an STT-CBF safety shield for PT-RAS tasks."""

import gymnasium

if "OmniRobotPTRAS-v0" not in gymnasium.registry:
    gymnasium.register(
        id="OmniRobotPTRAS-v0",
        entry_point="sttcbf_gym.envs.omni_robot:OmniRobotPTRASEnv",
        max_episode_steps=None,
    )
