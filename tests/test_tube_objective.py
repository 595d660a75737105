"""The tube LP's objectives (``objective="wide" | "smooth"``) and the Tube's peak face speed and
acceleration (certified bounds from derivative control points, against dense evaluation)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from scipy.interpolate import BSpline
from strategies import default_spec, dense_check, feasible_specs

from sttcbf_gym.tube import (
    OBJECTIVE_WEIGHTS,
    InfeasibleSpecError,
    Tube,
    resolve_objective_weights,
    synthesize_tube,
)

ROBOT = {"min_width": 0.3, "max_rate": 1.2214, "clearance": 0.05}  # the robot env's settings


@pytest.fixture(scope="module")
def robot_tubes() -> dict[str, Tube]:
    spec = default_spec()
    return {obj: synthesize_tube(spec, objective=obj, **ROBOT) for obj in ("wide", "smooth")}


def _dense_peaks(tube: Tube, n: int = 200_001) -> tuple[float, float]:
    """max |gamma_dot|, |gamma_ddot| from scipy's own spline derivatives (not Tube.evaluate),
    on a dense grid plus every knot."""
    t = np.unique(np.concatenate([np.linspace(0.0, tube.t_c, n), tube.knots]))
    spl = BSpline(tube.knots, tube.coef, 3)
    return float(np.abs(spl.derivative(1)(t)).max()), float(np.abs(spl.derivative(2)(t)).max())


@pytest.mark.parametrize("objective", ["wide", "smooth"])
def test_peaks_bound_dense_evaluation(robot_tubes: dict[str, Tube], objective: str) -> None:
    tube = robot_tubes[objective]
    speed, accel = _dense_peaks(tube)
    h = tube.t_c / tube.n_spans
    # upper bounds ...
    assert tube.peak_face_speed >= speed - 1e-9
    assert tube.peak_face_accel >= accel - 1e-9
    # ... and tight: gamma_ddot is piecewise linear (attained at a knot); a quadratic
    # B-spline comes within a quarter of a span's change of its control points
    assert tube.peak_face_accel == pytest.approx(accel, abs=1e-9)
    assert tube.peak_face_speed - speed <= 0.5 * tube.peak_face_accel * h + 1e-9
    sampled = tube.sampled_peaks()
    assert sampled["speed"] <= tube.peak_face_speed + 1e-12
    assert sampled["speed"] == pytest.approx(speed, abs=1e-4 * max(1.0, speed))
    assert sampled["accel"] == pytest.approx(accel, abs=1e-9)
    assert max(sampled["speed_per_face"]) == sampled["speed"]
    assert len(sampled["speed_per_face"]) == 2 * tube.n


def test_smooth_lowers_peak_speed_and_accel_on_robot_task(robot_tubes: dict[str, Tube]) -> None:
    wide, smooth = robot_tubes["wide"], robot_tubes["smooth"]
    for tube in (wide, smooth):
        dense_check(tube)
    assert smooth.info["objective"] == "smooth" and wide.info["objective"] == "wide"
    # the wide LP pushes faces to the rate bound; the smooth one stays well below it
    assert wide.peak_face_speed == pytest.approx(ROBOT["max_rate"], abs=1e-6)
    assert smooth.peak_face_speed < 0.9 * wide.peak_face_speed
    assert smooth.peak_face_accel < 0.2 * wide.peak_face_accel
    # start_width: the smooth tube starts as wide as S allows along x1 at least
    y0 = smooth.evaluate(0.0, order=0)[0]
    assert y0[2] - y0[0] == pytest.approx(1.0, abs=1e-6)


def test_objective_arguments_are_validated() -> None:
    spec = default_spec()
    with pytest.raises(ValueError, match="objective must be one of"):
        synthesize_tube(spec, objective="narrow")
    with pytest.raises(ValueError, match="unknown weight 'speed' for objective 'wide'"):
        synthesize_tube(spec, objective_weights={"speed": 1.0})
    with pytest.raises(ValueError, match=">= 0"):
        synthesize_tube(spec, objective="smooth", objective_weights={"accel": -1.0})
    w = resolve_objective_weights("smooth", {"accel": 0.2})
    assert w["accel"] == 0.2 and w["speed"] == OBJECTIVE_WEIGHTS["smooth"]["speed"]
    with pytest.raises(ValueError, match="n_samples"):
        synthesize_tube(spec, max_rate=1.5).sampled_peaks(1)


FAST = {"extent": (3.5, 5.0), "rate": (1.2, 2.5), "accel": (2.0, 4.0), "max_windows_3d": 3}


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(feasible_specs(**FAST))
def test_smooth_objective_keeps_the_certificate(case) -> None:
    """Same constraints, other objective: every certificate margin stays >= 0 (and the
    dense check agrees) on specs that are feasible by construction."""
    note(f"spec = {case.spec.to_json()}")
    kw = {"x0": case.x0, "max_rate": case.max_rate, "max_accel": case.max_accel}
    try:
        tube = synthesize_tube(case.spec, objective="smooth", **kw)
    except InfeasibleSpecError as exc:
        raise AssertionError(f"feasible-by-construction spec reported infeasible: {exc}") from exc
    dense_check(tube, x0=case.x0)
    cert = tube.certificate
    margins = [cert.inside_X, *cert.unsafe, *cert.windows]
    margins += [m for m in (cert.rate, cert.accel) if m is not None]
    assert min(margins) >= 0.0, cert
    assert tube.info["sides"] in ("fewest_switches", "room")
    assert tube.peak_face_speed <= case.max_rate + 1e-9
