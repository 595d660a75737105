"""The single shield's step path: the core's row bound once, the tube pool, copies."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import sttcbf_gym  # noqa: F401 - registers the environments
from sttcbf_gym.shields import STTCBFShield, stt_cbf

ROBOT_ID = "OmniRobotPTRAS-v0"


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def _decisions(env: gym.Env, acts: np.ndarray) -> list[tuple]:
    out = []
    for a in acts:
        obs, reward, term, trunc, info = env.step(a)
        sh = info["shield"]
        out.append((obs.tolist(), reward, sh["executed_action"].tolist(), sh["b"],
                    sh["verified_margin"], sh["status"]))
        if term or trunc:
            break
    return out


def test_shield_state_is_a_read_only_view_that_follows_the_env():
    env = gym.make(ROBOT_ID)
    env.reset(seed=1)
    base = env.unwrapped
    x, p = base.shield_state()
    assert p.size == 0
    with pytest.raises(ValueError, match="read-only"):
        x[0] = 5.0
    env.step(np.array([1.0, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(x, base.state)  # the view follows the state
    env.close()


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_shielded_copy_steps_as_the_original(how):
    env = STTCBFShield(gym.make(ROBOT_ID))
    env.reset(seed=3)
    env.step(np.array([0.3, -0.2, 0.1], np.float32))
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    acts = _actions(12)
    a, b = _decisions(env, acts), _decisions(twin, acts)
    assert a == b
    # the copy's row is its own: its state moved with its own steps, not the original's
    np.testing.assert_array_equal(twin.unwrapped.shield_state()[0], twin.unwrapped.state)
    assert twin._x0 is not env._x0
    env.close()
    twin.close()


def test_tube_pool_decides_as_a_fresh_shield(monkeypatch):
    """With a pool of 2 tubes (evictions on most switches), every first decision after a
    reset equals that of a shield built afresh on the same state."""
    monkeypatch.setattr(stt_cbf, "TUBE_POOL", 2)
    env = STTCBFShield(gym.make(ROBOT_ID))
    tubes = set()
    a = np.array([0.9, 0.9, -0.5], np.float32)
    for seed in range(12):
        env.reset(seed=seed)
        tubes.add(id(env.unwrapped.tube))
        assert len(env._pool) <= 2 and env._pool[env._rf.slot[0]] is env.unwrapped.tube
        fresh = STTCBFShield(env.env)  # the same env, its own row filter (no reset)
        d_fresh = fresh.filter(a)
        d = env.filter(a)
        np.testing.assert_array_equal(d.executed_action, d_fresh.executed_action)
        assert (d.b, d.verified_margin, d.status, d.rounds) == (
            d_fresh.b, d_fresh.verified_margin, d_fresh.status, d_fresh.rounds)
    assert len(tubes) >= 3  # the seeds switched tubes (else the pool was not exercised)
    env.close()


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_copied_row_filter_carves_its_own_parameter_views(how):
    """The row filter's cf, ci, box, levels, nlev are views of its workspaces: a copy's views
    must be of the copy's workspaces (else a mode set on the copy would not reach its core)."""
    env = STTCBFShield(gym.make(ROBOT_ID))
    env.reset(seed=2)
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    rf, trf = env._rf, twin._rf
    for name, ws in (("cf", "wf"), ("box", "wf"), ("levels", "wf"), ("ci", "wi"),
                     ("nlev", "wi")):  # fmt: skip
        view = getattr(trf, name)
        assert np.shares_memory(view, getattr(trf, ws)), name
        assert not np.shares_memory(view, getattr(rf, ws)), name
        np.testing.assert_array_equal(view, getattr(rf, name))
    assert twin._ci is trf.ci
    a = np.array([0.4, -0.3, 0.2], np.float32)
    twin.row()  # runs the twin's core in MODE_ROW ...
    d, d_twin = env.filter(a), twin.filter(a)  # ... and filter sets MODE_FILTER again
    np.testing.assert_array_equal(d.executed_action, d_twin.executed_action)
    assert (d.b, d.verified_margin, d.status) == (d_twin.b, d_twin.verified_margin,
                                                  d_twin.status)  # fmt: skip
    env.close()
    twin.close()


def test_short_workspace_is_a_clear_error():
    env = STTCBFShield(gym.make(ROBOT_ID))
    env.reset(seed=0)
    args = list(env._entry_args)
    i = next(k for k, v in enumerate(args) if v is env._rf.wf)
    args[i] = env._rf.wf[:-1].copy()
    with pytest.raises(ValueError, match="workspace too short"):
        env._entry(*args)
    env.close()


def test_more_rows_than_the_workspace_holds_is_a_clear_error():
    """rows with repeats beyond N would overrun the group tables (numba does not check bounds):
    the core refuses them."""
    env = STTCBFShield(gym.make(ROBOT_ID))
    env.reset(seed=0)
    args = list(env._entry_args)
    args[0] = np.zeros(2, dtype=np.int64)  # row 0 twice, N = 1
    with pytest.raises(ValueError, match="more rows than the workspace"):
        env._entry(*args)
    env.close()
