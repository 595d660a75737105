"""The small protocol an environment implements so that the STT-CBF shields can filter it.

The shield never looks inside an environment. It reads, from ``env.unwrapped``:

================================  ==============================================================
``plant``                         the declared plant (:class:`sttcbf_gym.plant.Plant`): f, g,
                                  the output, the nominal prediction over a held input and its
                                  motion bounds, as compiled functions of a state row
``shield_state()``                (x, p): the plant's state row and parameter row now
``tube``                          the current :class:`~sttcbf_gym.tube.Tube` (may change at reset)
``control_period``                seconds each action is held (zero-order hold)
``disturbance_bound``             per-axis bound w_bar on the additive disturbance w in
                                  y^(relative_degree); 0 for none
``input_lower``, ``input_upper``  physical input bounds (m,)
``shield_time()``                 current time t
``action_to_input(a)``            normalized action (Box(-1, 1)) -> physical input u (m,)
``input_to_action(u)``            inverse of ``action_to_input``
================================  ==============================================================

Optional: ``input_rate_limit`` (per-axis bound on the change of the physical input between
control steps that ``disturbance_bound`` relies on) with ``initial_input()`` (the input held
before the first step). A native vector env offers ``shield_states()`` ((N, nx), (N, np)),
``shield_times()`` ((N,)) and ``shield_tubes()`` (the tubes and each row's index into them)
instead of the single-env members (:class:`sttcbf_gym.shields.BatchedSTTCBFShield`).

The plant's relative degree, its velocity authority (viability, docs/theory.md §10) and its
motion bounds are part of the declaration; the env's own ``relative_degree``, if it has one,
must agree with it.
"""

from __future__ import annotations

from sttcbf_gym.plant import Plant

__all__ = ["SINGLE_MEMBERS", "VECTOR_MEMBERS", "check_protocol"]

_COMMON = ("plant", "control_period", "disturbance_bound", "input_lower", "input_upper",
           "action_to_input", "input_to_action")  # fmt: skip
#: what a single env offers
SINGLE_MEMBERS: tuple[str, ...] = (*_COMMON, "tube", "shield_state", "shield_time")
#: what a native vector env offers
VECTOR_MEMBERS: tuple[str, ...] = (*_COMMON, "shield_states", "shield_times", "shield_tubes")


def check_protocol(env: object, members: tuple[str, ...] = SINGLE_MEMBERS) -> Plant:
    """Return ``env.plant``; raise ``TypeError`` naming every protocol member ``env`` lacks
    or a relative degree that disagrees with the plant's."""
    missing = [m for m in members if not hasattr(env, m)]
    if missing:
        raise TypeError(
            f"{type(env).__name__} does not implement the STT-CBF shield protocol; "
            f"missing: {', '.join(missing)} (see sttcbf_gym.protocol; declare the system as a "
            "sttcbf_gym.plant.Plant)"
        )
    plant = env.plant  # type: ignore[attr-defined]
    if not isinstance(plant, Plant):
        raise TypeError(f"{type(env).__name__}.plant must be a sttcbf_gym.plant.Plant, got "
                        f"{type(plant).__name__}")  # fmt: skip
    rd = getattr(env, "relative_degree", plant.relative_degree)
    if rd != plant.relative_degree:
        raise TypeError(f"{type(env).__name__}.relative_degree = {rd!r} disagrees with its "
                        f"plant's ({plant.relative_degree})")  # fmt: skip
    return plant
