"""Which wrappers may sit between a shield and its base environment.

The shield computes the executed action in the base environment's units
(``env.unwrapped.action_to_input``) and verifies it over the control period. A wrapper between
the shield and the base env that changes the action (``RescaleAction``, ``TransformAction``,
``ClipAction``, ``StickyAction``, ``RepeatAction``, ...) makes the executed input differ from
the verified one: the guarantee is void without any error. So the shield refuses every wrapper
on that path unless the ``step`` it runs is known to send each action unchanged, once, to the
wrapper below:

* a wrapper that does not override ``step`` (``gymnasium.Wrapper.step`` passes actions on);
* observation and reward wrappers whose ``step`` is Gymnasium's ``ObservationWrapper`` /
  ``RewardWrapper`` one (and the vector counterparts);
* the listed action-preserving wrappers of Gymnasium and Stable-Baselines3 (``TimeLimit``,
  ``OrderEnforcing``, ``PassiveEnvChecker``, ``RecordEpisodeStatistics``, ``RecordVideo``,
  ``Monitor``, ...), matched by the class that defines the ``step`` that runs, so a subclass
  that overrides ``step`` again is not trusted;
* classes the caller vouches for (``allow_wrappers``).

Action wrappers (``gymnasium.ActionWrapper``, ``gymnasium.vector.VectorActionWrapper``) are
refused always: they belong outside the shield, ``RescaleAction(STTCBFShield(env), ...)``.
Wrappers are identified by qualified name, so checking needs no optional package.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from gymnasium.vector import VectorActionWrapper, VectorWrapper

__all__ = ["PASS_THROUGH_STEPS", "check_action_path"]

# classes whose ``step`` sends the action unchanged, once, to the wrapped env
PASS_THROUGH_STEPS: frozenset[str] = frozenset(
    {
        "gymnasium.core.Wrapper",
        "gymnasium.core.ObservationWrapper",
        "gymnasium.core.RewardWrapper",
        "gymnasium.wrappers.common.TimeLimit",
        "gymnasium.wrappers.common.OrderEnforcing",
        "gymnasium.wrappers.common.PassiveEnvChecker",
        "gymnasium.wrappers.common.RecordEpisodeStatistics",
        "gymnasium.wrappers.rendering.RecordVideo",
        "gymnasium.wrappers.rendering.HumanRendering",
        "gymnasium.wrappers.rendering.RenderCollection",
        "gymnasium.wrappers.stateful_reward.NormalizeReward",
        "gymnasium.wrappers.stateful_observation.FrameStackObservation",
        "gymnasium.wrappers.stateful_observation.TimeAwareObservation",
        "stable_baselines3.common.monitor.Monitor",
        "gymnasium.vector.vector_env.VectorWrapper",
        "gymnasium.vector.vector_env.VectorObservationWrapper",
        "gymnasium.vector.vector_env.VectorRewardWrapper",
        "gymnasium.wrappers.vector.vectorize_observation.VectorizeTransformObservation",
        "gymnasium.wrappers.vector.common.RecordEpisodeStatistics",
        "gymnasium.wrappers.vector.rendering.RecordVideo",
        "gymnasium.wrappers.vector.rendering.HumanRendering",
        "gymnasium.wrappers.vector.stateful_reward.NormalizeReward",
    }
)


def _order_hint(shield: str) -> str:
    return (
        "The shield computes actions in the base environment's units, so an action-changing "
        "wrapper below it makes the executed action differ from the verified one. Put action "
        f"wrappers outside the shield: RescaleAction({shield}(env), -1, 1), not "
        f"{shield}(RescaleAction(env, -1, 1)). Wrappers that leave actions unchanged "
        "(TimeLimit, OrderEnforcing, PassiveEnvChecker, RecordEpisodeStatistics, Monitor, "
        "observation and reward wrappers) may stay inside."
    )


def _qualname(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _step_definer(cls: type) -> type:
    """The class of ``cls``'s MRO whose ``step`` runs."""
    for klass in cls.__mro__:
        if "step" in klass.__dict__:
            return klass
    return cls  # pragma: no cover - every wrapper inherits a step


def _chain(env: Any) -> list[Any]:
    """Wrappers from ``env`` down to (excluding) the base environment."""
    out = []
    while isinstance(env, gym.Wrapper | VectorWrapper):
        out.append(env)
        env = env.env
    return out


def check_action_path(shield: str, env: Any, allow_wrappers: Sequence[type] = ()) -> None:
    """Raise ``TypeError`` if a wrapper between a shield and ``env.unwrapped`` may change actions.

    ``shield`` names the shield in the message; ``allow_wrappers`` lists wrapper classes the
    caller vouches for (their ``step`` must send every action unchanged, once, to the env below).
    """
    allowed = tuple(allow_wrappers)
    bad = [c for c in allowed if not isinstance(c, type)]
    if bad:
        raise TypeError(f"allow_wrappers must be a sequence of classes, got {bad!r}")
    wrappers = _chain(env)
    path = " -> ".join(
        [shield, *(type(w).__name__ for w in wrappers), type(env.unwrapped).__name__]
    )
    hint = _order_hint(shield)
    for w in wrappers:
        cls = type(w)
        if isinstance(w, allowed):
            continue
        if isinstance(w, gym.ActionWrapper | VectorActionWrapper):
            raise TypeError(
                f"{shield}: {cls.__name__} ({_qualname(cls)}) transforms actions and sits "
                f"between the shield and the base env ({path}). {hint}"
            )
        definer = _step_definer(cls)
        if _qualname(definer) not in PASS_THROUGH_STEPS:
            raise TypeError(
                f"{shield}: {cls.__name__} ({_qualname(cls)}) sits between the shield and the "
                f"base env ({path}) and its step() ({_qualname(definer)}.step) is not known to "
                f"pass actions through unchanged. {hint} If {cls.__name__}.step sends "
                f"every action unchanged, once, to the env it wraps, pass "
                f"allow_wrappers=({cls.__name__},) to the shield."
            )
    if env.action_space != env.unwrapped.action_space:
        raise TypeError(
            f"{shield}: a wrapper between the shield and the base env ({path}) changes the "
            f"action space ({env.unwrapped.action_space} -> {env.action_space}). {hint}"
        )
