"""Tube synthesis on the fixed seeded family of random specs (issue 13): the family itself,
certificates of the synthesized tubes (checked again on a dense grid), and specs that the
previous synthesis solved and that must stay solved. Timing is the benchmark's job."""

from __future__ import annotations

import numpy as np
import pytest
from strategies import dense_check

from sttcbf_gym.random_specs import random_case, random_specs
from sttcbf_gym.tube import InfeasibleSpecError, synthesize_tube


def test_random_specs_are_seeded_and_in_range():
    a = random_specs(3, 6, seed=0)
    b = random_specs(3, 6, seed=0)
    assert [c.spec.to_dict() for c in a] == [c.spec.to_dict() for c in b]
    assert [c.spec.to_dict() for c in a[:3]] == [c.spec.to_dict() for c in random_specs(3, 3)]
    assert random_case(3, 1, 0).spec.to_dict() != a[0].spec.to_dict()
    moving = total = 0
    for dim in (2, 3):
        for case in random_specs(dim, 40, seed=0):
            spec = case.spec
            assert spec.n == dim
            assert np.all(spec.X.lower == 0.0)
            assert np.all(spec.X.size >= 3.0) and np.all(spec.X.size <= 30.0)
            assert 2 <= len(spec.windows) <= 5  # S and 1-4 waypoint windows
            assert len(spec.unsafe) <= 8
            moving += sum(not u.is_static for u in spec.unsafe)
            total += len(spec.unsafe)
            kw = case.synthesis_kwargs()
            assert kw["max_rate"] > 0.0
            if "x0" in kw:
                assert spec.initial_set.contains(kw["x0"])
    assert total >= 3 * 80 * 0.9  # 3-8 obstacles (a few redrawn out of the windows' way)
    assert moving / total > 0.6  # mostly moving


def test_random_specs_rejects_bad_arguments():
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        random_case(4, 0, 0)
    with pytest.raises(ValueError, match="n must be >= 0"):
        random_specs(2, -1)


def _solve(dim: int, index: int):
    case = random_case(dim, 0, index)
    kw = case.synthesis_kwargs()
    return case, kw, synthesize_tube(case.spec, **kw)


#: specs of the family (seed 0) that the synthesis before issue 13 solved (a subset of the
#: cheaper ones, including ones it solved only at 2x or 4x the knot density: 2-D 16, 65 and
#: 88; 3-D 28 and 81); the full comparison is in the issue's report
PREVIOUSLY_SOLVED_2D = [1, 2, 3, 16, 65, 88]
PREVIOUSLY_SOLVED_3D = [5, 28, 81]


@pytest.mark.parametrize("index", PREVIOUSLY_SOLVED_2D)
def test_previously_solved_2d_still_solved_and_certified(index):
    _case, kw, tube = _solve(2, index)
    assert tube.certificate.certified or "x0" in kw
    dense_check(tube, n_t=4001, x0=kw.get("x0"))


@pytest.mark.parametrize("index", PREVIOUSLY_SOLVED_3D)
def test_previously_solved_3d_still_solved_and_certified(index):
    _case, kw, tube = _solve(3, index)
    assert tube.certificate.certified or "x0" in kw
    dense_check(tube, n_t=4001, x0=kw.get("x0"))


def test_jumps_only_when_the_plain_corridor_fails():
    # 3-D case 28: no plain corridor at 6 spans/s (the old search needed 12); with straight
    # jumps one is found at 6 spans/s
    _case, _kw, tube = _solve(3, 28)
    assert tube.info["jumps"] is True and tube.info["attempt"] == 0
    _case, _kw, tube = _solve(2, 1)
    assert tube.info["jumps"] is False


@pytest.mark.parametrize(
    ("index", "reason"),
    [(29, "the corridor is narrower than min_width"),
     (47, "no collision-free corridor of cells connects the reach windows")],
)
def test_previously_infeasible_2d_same_reason(index, reason):
    case = random_case(2, 0, index)
    with pytest.raises(InfeasibleSpecError, match=reason):
        synthesize_tube(case.spec, **case.synthesis_kwargs())


@pytest.mark.slow
@pytest.mark.parametrize("index", range(20))
def test_family_3d_certified_or_reasoned_slow(index):
    case = random_case(3, 0, index)
    kw = case.synthesis_kwargs()
    try:
        tube = synthesize_tube(case.spec, **kw)
    except InfeasibleSpecError as exc:
        assert "no certified tube" in str(exc)
        return
    dense_check(tube, n_t=4001, x0=kw.get("x0"))
