"""Reproduce the STT-CBF paper's case-study figures (the logic of ``scripts/reproduce_paper.py``).

``python scripts/reproduce_paper.py --case robot --out DIR`` runs the mobile-robot case study
(paper, Sec. 4.1, and its effort comparison) on the default task of
``OmniRobotPTRAS-v0``. The paper leaves the tube, the obstacles, x0, alpha, K, k, the
integration step and the disturbance open, so its exact numbers cannot be reproduced; the
values chosen here are in ``robot.json["assumptions"]``.

Set-up (as in the paper: one tube, any start in C(0))
----------------------------------------------------
* Two fixed tubes for the task (:func:`robot_tubes`), both made without x0 (they start inside
  S) with the robot env's min_width, rate bound and clearance: ``wide`` (the LP maximizes
  width: faces at the rate bound) and ``smooth`` (the LP minimizes peak face speed and
  acceleration; :mod:`sttcbf_gym.tube`, "Objectives"). Every start with b(0, x0) > 0 is
  accepted on them; no tube is re-synthesized for a start.
* Starts (:func:`table_starts`): the tube's centre at t = 0 and x0 = c(0) + e0 r(0) with
  e0 = (-l, -l) and (+l, +l), l = 0.4, 0.6, 0.7.
* Three controllers from each start, theta0 = 0:
  - the paper's plain QP, eq. (8) (:func:`run_plain_qp`): min u^T u subject to the CBF row
    only (K = I, alpha(b) = 2 b, no input bounds, no robust term, w = 0), held for 1 ms and
    for 10 ms;
  - the STT baseline u = -k g^+ Xi eps, k = 1 (:func:`run_stt_baseline`), same plant, same
    steps; its effort at t = 0 is (4 k / w_i)(1 - e0_i^2)^-1 |ln((1 + e0_i)/(1 - e0_i))| per
    axis (:func:`baseline_initial_effort`), zero at the centre;
  - this project's shield (:func:`run_stt_cbf`): ZeroPolicy under STTCBFShield (verified
    steps) on the env at 0.05 s with |v_i| <= 2 m/s, the robust term and the seeded
    disturbance.
* Effort = sup ||(v1, v2)|| over t >= 0 and over t >= ``T0_TRANSIENT`` (0.25 s: four time
  constants of the baseline's error dynamics at the centre of a unit-width tube), per row
  with the tube's peak face speed (certified bound and dense-sampled value).

Outputs in DIR:

* ``robot_effort_table.md`` / ``robot.json["table"]`` - the effort table (:func:`effort_table`);
  ``robot.json["acceptance"]`` checks the smooth tube at |e0| = 0.6 (ratio >= 10, plain-QP
  effort within 20 % of the peak face speed);
* ``robot_tubes.png``       - both tubes (x1, x2 over t) with the plain-QP trajectory;
* ``robot_barrier.png``     - b(t, x(t)) of the three controllers on the smooth tube;
* ``robot_trajectory.png``  - the plane: X, U (red), S, T, smooth-tube cross-sections, paths;
* ``robot_superlevel.png``  - C(t) = {b(t, .) >= 0} inside the tube box at six instants with
  the plain-QP state (it rides the boundary of C(t)); C(t) is a strict subset of the box;
* ``robot_effort.png`` / ``robot_effort_wide.png`` - effort on one tube (smooth / wide):
  STT vs plain QP at the same step on a linear axis (full range and zoom, with the peak face
  speed) and the shield vs the plain QP;
* ``robot.json`` - the table, the tubes (coefficients, certificates, peaks), the figures' runs.

Every figure names its tube and start. ``--quick`` runs the 10 ms step and two starts only.

``python scripts/reproduce_paper.py --case uav --out DIR`` runs the multi-UAV payload case
study (paper, Sec. 4.2, figure "STTs, barrier function and thrust, controlled trajectory") on
the default configuration of ``MultiUAVPayload-v0`` (:func:`reproduce_uav`) and writes:

* ``uav_tubes.png``          - gamma_lower, gamma_upper of x, y and z over [0, t_c] with the
  payload trajectory (physics rate) and the start/waypoint boxes at their times;
* ``uav_barrier_thrust.png`` - b(t, x(t)) at the physics rate and each UAV's total thrust (N,
  the sum of its four rotor thrusts at every physics step) with the hover share and the limit;
* ``uav_trajectory_3d.png``  - the room in 3-D: obstacle boxes, start and waypoint boxes and
  the trajectories;
* ``uav_trajectory_top.png`` - top (x-y) and side (x-z) views with the inflated unsafe boxes
  and tube cross-sections at the waypoint times;
* ``uav.json``               - reach times, min b, success, violations, sup/mean thrust per
  UAV, tracking errors (along the episode and from ``measure_tracking``), shield statistics
  and the figures' data.

Controllers: :class:`~sttcbf_gym.controllers.ZeroPolicy` under
:class:`~sttcbf_gym.shields.STTCBFShield` with K = I (min-norm STT-CBF, HO-CBF row of relative
degree 2) and, unless ``--no-random``, :class:`~sttcbf_gym.controllers.RandomPolicy` under the
same shield, both from the same seed. The environment does not keep the rotor thrusts it
applies; they are recorded by wrapping its controller's ``thrusts`` method on the instance
(:class:`_ThrustRecorder`; results unchanged). If the environment is not registered the case
raises :class:`CaseUnavailableError` and ``main`` exits with 2.

Waypoint timing: the env's default puts the waypoints 7 s apart; the paper prescribes 25 s per
waypoint. ``--paper-timing`` runs with ``segment_time = 25`` (:data:`PAPER_UAV_SEGMENT_TIME`;
``uav.json["paper"]["paper_timing"]`` says which was used).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

import sttcbf_gym  # noqa: F401 - registers the environments
from sttcbf_gym import jsonio
from sttcbf_gym.barrier import STTBarrier, barrier_of_error, inner_box_radius
from sttcbf_gym.controllers import STTBaselinePolicy, ZeroPolicy
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.quiet import quiet_stdout
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube, synthesize_tube

__all__ = [
    "PAPER_ROBOT",
    "PAPER_UAV_SEGMENT_TIME",
    "CaseUnavailableError",
    "ControllerRun",
    "UAVRun",
    "baseline_initial_effort",
    "effort_markdown",
    "effort_table",
    "main",
    "peak_face_velocity_norm",
    "quiet_stdout",
    "reproduce",
    "reproduce_robot",
    "reproduce_uav",
    "robot_tubes",
    "run_plain_qp",
    "run_stt_baseline",
    "run_stt_cbf",
    "run_uav_episode",
    "start_of_error",
    "table_starts",
]

FloatArray = NDArray[np.float64]
ROBOT_ENV_ID = "OmniRobotPTRAS-v0"
UAV_ENV_ID = "MultiUAVPayload-v0"

#: the paper's mobile-robot numbers (sup of ||u||, m/s)
PAPER_ROBOT: dict[str, float] = {"sup_effort_stt": 13.0211, "sup_effort_stt_cbf": 0.7880}
#: target of the issue: STT-CBF's sup effort at least this many times below the baseline's
EFFORT_RATIO_TARGET = 10.0
#: the tubes of the effort table (LP objectives of :func:`sttcbf_gym.tube.synthesize_tube`)
TUBE_OBJECTIVES: tuple[str, ...] = ("wide", "smooth")
#: |e0| of the off-centre starts (the same on both axes, both signs)
E0_LEVELS: tuple[float, ...] = (0.4, 0.6, 0.7)
#: the fine steps at which the STT baseline and the plain QP run (s)
FINE_STEPS: tuple[float, ...] = (1e-3, 1e-2)
#: start of the "after the transient" suprema (s): 4 time constants 1 / (k Xi^2) of the
#: baseline's linearized error dynamics at the centre of a unit-width tube (Xi = 4)
T0_TRANSIENT = 0.25
#: the plain QP and the baseline: "no input bounds" (never reached by either)
PLAIN_V_MAX = 1000.0
#: class-K gain of the CBF row, alpha(b) = ALPHA b (the shield's default; the paper gives none)
ALPHA = 2.0
#: gain of the STT baseline (the authors' omni-robot code)
BASELINE_K = 1.0
#: the start of the figures
FIGURE_START = "e0 = -0.6"
#: the paper's prescribed time per UAV waypoint (s; the env's default is 7 s)
PAPER_UAV_SEGMENT_TIME = 25.0


class CaseUnavailableError(RuntimeError):
    """The environment a case study needs is not registered with Gymnasium."""


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _round_series(x: ArrayLike, digits: int = 6) -> list[Any]:
    arr = np.asarray(x, dtype=np.float64)
    return np.round(arr, digits).tolist()


def _spec_check(spec: Spec, times: FloatArray, pos: FloatArray) -> dict[str, Any]:
    """PT-RAS check on a densely sampled trajectory: in X, out of U, in T by t_c."""
    X, T = spec.X, spec.target_set
    inside_X = bool(np.all(pos >= X.lower) and np.all(pos <= X.upper))
    hit = [float(t) for t, p in zip(times, pos) if spec.in_unsafe(p, float(t))]  # noqa: B905
    in_T = np.all((pos >= T.lower) & (pos <= T.upper), axis=1)
    reach = times[in_T & (times <= spec.t_c + 1e-9)]
    reach_time = float(reach[0]) if reach.size else None
    clearance = min(spec.clearance(p, float(t)) for t, p in zip(times, pos))  # noqa: B905
    return {
        "inside_X": inside_X,
        "avoided_unsafe": not hit,
        "first_unsafe_time": hit[0] if hit else None,
        "reached_T": reach_time is not None,
        "reach_time": reach_time,
        "in_T_at_t_c": bool(in_T[-1]) and abs(float(times[-1]) - spec.t_c) < 1e-9,
        "min_clearance": clearance,
        "met": inside_X and not hit and reach_time is not None,
    }

# --------------------------------------------------------------------------------------------
# the controllers on the robot
# --------------------------------------------------------------------------------------------
@dataclass
class ControllerRun:
    """One closed-loop run: per-step inputs and a (dense) trajectory."""

    name: str
    control_period: float
    step_times: FloatArray  # (K,) start of each control period
    inputs: FloatArray  # (K, 3) physical input (v1, v2, omega) held on each period
    times: FloatArray  # (N,) sample times
    states: FloatArray  # (N, 3) states (x1, x2, theta)
    b: FloatArray  # (N,) b(t, x(t)) on the samples (the run's tube)
    env_success: bool | None
    env_reach_time: float | None
    failure: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def effort(self) -> FloatArray:
        """||(v1, v2)|| per control period (m/s)."""
        if self.inputs.size == 0:
            return np.zeros(0)
        return np.hypot(self.inputs[:, 0], self.inputs[:, 1])

    @property
    def sup_effort(self) -> float:
        return self.sup_effort_after(0.0)

    def sup_effort_after(self, t0: float) -> float:
        """sup of ||(v1, v2)|| over t >= t0 (every held period that reaches past t0)."""
        e = self.effort
        keep = self.step_times + self.control_period > t0 + 1e-12
        return float(e[keep].max()) if np.any(keep) else math.nan


class _Recorder:
    """Collects the inputs and the trajectory of one episode of the robot env."""

    def __init__(self, base: OmniRobotPTRASEnv, n_sub: int) -> None:
        self.base, self.n_sub = base, n_sub
        self.times: list[float] = [float(base.t)]
        self.states: list[FloatArray] = [base.state]
        self.step_times: list[float] = []
        self.inputs: list[FloatArray] = []

    def record(self, t0: float, u: ArrayLike) -> None:
        self.step_times.append(t0)
        self.inputs.append(np.asarray(u, dtype=np.float64).copy())
        if self.n_sub > 1:
            ts, xs = self.base.trajectory(self.n_sub)
            self.times.extend(ts[1:].tolist())
            self.states.extend(xs[1:])
        else:
            self.times.append(float(self.base.t))
            self.states.append(self.base.state)

    def finish(
        self, name: str, tube: Tube, info: dict[str, Any], failure: str | None,
        extra: dict[str, Any],
    ) -> ControllerRun:
        t_arr, x_arr = np.asarray(self.times), np.asarray(self.states)
        barrier = STTBarrier(tube, self.base.a1, self.base.a2)
        return ControllerRun(
            name=name,
            control_period=float(self.base.control_period),
            step_times=np.asarray(self.step_times),
            inputs=np.asarray(self.inputs).reshape(-1, 3),
            times=t_arr,
            states=x_arr,
            b=np.asarray(barrier.value(t_arr, x_arr[:, :2]), dtype=np.float64),
            env_success=None if failure else bool(info["is_success"]),
            env_reach_time=None if failure else info["spec"]["reach_time"],
            failure=failure,
            extra={**extra, "env_violation": None if failure else info["spec"]["violation"]},
        )


def _shielded_run(
    name: str, shield: STTCBFShield, tube: Tube, x0: ArrayLike, seed: int, n_sub: int
) -> ControllerRun:
    """ZeroPolicy under ``shield`` (the min-norm STT-CBF controller, K = I), theta0 = 0."""
    base = shield.unwrapped
    policy = ZeroPolicy(shield.action_space)  # type: ignore[arg-type]
    obs, info = shield.reset(seed=seed, options={"x0": list(map(float, x0)), "theta0": 0.0})
    rec = _Recorder(base, n_sub)
    done = False
    while not done:
        t0 = float(base.t)
        obs, _, terminated, truncated, info = shield.step(policy(obs))
        assert shield.last_decision is not None
        rec.record(t0, shield.last_decision.u_executed)
        done = bool(terminated or truncated)
    extra = {"shield_stats": dict(shield.stats), "verify": shield.verify, "alpha": shield.alpha,
             "v_max": base.v_max, "disturbance_bound_w_bar": base.w_bar}
    return rec.finish(name, tube, info, None, extra)


def run_plain_qp(
    tube: Tube, x0: ArrayLike, control_period: float = 1e-3, *, alpha: float = ALPHA
) -> ControllerRun:
    """The paper's controller, eq. (7), as printed: min u^T u s.t. the CBF row, nothing else.

    K = I, no input bounds (``v_max`` = :data:`PLAIN_V_MAX`, never reached), no robust term
    and no disturbance (w = 0), theta0 = 0, no sampled-data verification; the input is held
    for ``control_period``. It is :class:`STTCBFShield` with ``verify=False`` around
    :class:`ZeroPolicy` on a robot env with those settings and the given ``tube``.
    """
    env = OmniRobotPTRASEnv(
        spec=tube.spec, control_period=control_period, v_max=PLAIN_V_MAX,
        disturbance_bound=0.0, stay_until_tc=True, tube=tube, x0_barrier_threshold=0.0,
    )
    shield = STTCBFShield(env, K=np.eye(3), alpha=alpha, verify=False)
    try:
        return _shielded_run(f"STT-CBF plain QP ({1e3 * control_period:g} ms)", shield, tube,
                             x0, 0, 1)
    finally:
        env.close()


def run_stt_cbf(
    tube: Tube,
    x0: ArrayLike,
    *,
    seed: int = 0,
    disturbance_bound: float | None = None,
    n_sub: int = 10,
    backend: str = "fast",
) -> ControllerRun:
    """This project's shield: ZeroPolicy under :class:`STTCBFShield` (K = I, verified steps)
    on ``gym.make("OmniRobotPTRAS-v0", tube=tube, stay_until_tc=True)``: input bounds
    |v1|, |v2| <= 2 m/s, 0.05 s hold, the seeded disturbance (``disturbance_bound``: the env
    default when None), theta0 = 0."""
    # as in the paper, every start in C(0) of the fixed tube is admitted
    kwargs: dict[str, Any] = {"stay_until_tc": True, "tube": tube, "x0_barrier_threshold": 0.0}
    if disturbance_bound is not None:
        kwargs["disturbance_bound"] = disturbance_bound
    env = gym.make(ROBOT_ENV_ID, **kwargs)
    shield = STTCBFShield(env, K=np.eye(3), backend=backend)
    try:
        return _shielded_run("STT-CBF shield (0.05 s, bounds, disturbance)", shield, tube, x0,
                             seed, n_sub)
    finally:
        env.close()


def run_stt_baseline(
    tube: Tube, x0: ArrayLike, control_period: float = 1e-3, *, k: float = BASELINE_K
) -> ControllerRun:
    """The STT baseline u = -k g^+ Xi eps (:class:`STTBaselinePolicy`) on ``tube``.

    Same plant settings as :func:`run_plain_qp` (w = 0, theta0 = 0, ``v_max`` =
    :data:`PLAIN_V_MAX`), integrated by the robot env's own step with the input held for
    ``control_period``. A failure (|e_i| >= 1, or an input beyond ``v_max``) ends the run
    and is reported.
    """
    env = OmniRobotPTRASEnv(
        spec=tube.spec, control_period=control_period, v_max=PLAIN_V_MAX,
        disturbance_bound=0.0, stay_until_tc=True, tube=tube, x0_barrier_threshold=0.0,
    )
    env.reset(seed=0, options={"x0": list(map(float, x0)), "theta0": 0.0})
    policy = STTBaselinePolicy(env, k=k)
    rec = _Recorder(env, 1)
    failure: str | None = None
    info: dict[str, Any] = {}
    done = False
    while not done:
        t0 = float(env.t)
        try:
            u = policy.input()
            _, _, terminated, truncated, info = env.step(env.input_to_action(u))
        except ValueError as exc:  # |e| >= 1, or the input left the (wide) bounds
            failure = f"t = {t0:.4f} s: {exc}"
            break
        rec.record(t0, u)
        done = bool(terminated or truncated)
    run = rec.finish(f"STT baseline k = {k:g} ({1e3 * control_period:g} ms)", tube, info,
                     failure, {"k": k, "v_max": PLAIN_V_MAX})
    env.close()
    return run


def baseline_initial_effort(tube: Tube, e0: ArrayLike, k: float = BASELINE_K) -> float:
    """||u(0)|| of the STT baseline from the error e0 (theta0 = 0, g = I): per axis
    k Xi_i |eps_i| = (4 k / w_i) (1 - e0_i^2)^-1 |ln((1 + e0_i) / (1 - e0_i))|."""
    e = np.asarray(e0, dtype=np.float64)
    gl, gu = tube.gamma(0.0)
    per_axis = 4.0 * k / ((gu - gl) * (1.0 - e * e)) * np.abs(np.log((1.0 + e) / (1.0 - e)))
    return float(np.linalg.norm(per_axis))


def _run_summary(run: ControllerRun, spec: Spec, t0: float) -> dict[str, Any]:
    check = _spec_check(spec, run.times, run.states[:, :2])
    return {
        "controller": run.name,
        "control_period_s": run.control_period,
        "sup_effort_m_per_s": run.sup_effort,
        f"sup_effort_after_{t0:g}s_m_per_s": run.sup_effort_after(t0),
        "time_of_sup_effort_s": float(run.step_times[int(np.argmax(run.effort))])
        if run.effort.size
        else None,
        "min_b": float(run.b.min()),
        "b_at_t0": float(run.b[0]),
        "env_reach_time_s": run.env_reach_time,
        "env_success": run.env_success,
        "failure": run.failure,
        "spec_check_dense": check,
        "spec_met": bool(check["met"] and run.failure is None and run.env_success is not False),
        **run.extra,
    }


# --------------------------------------------------------------------------------------------
# tubes, starts and the effort table
# --------------------------------------------------------------------------------------------
def robot_tubes(objectives: Sequence[str] = TUBE_OBJECTIVES) -> dict[str, Tube]:
    """One fixed tube per objective for the default robot task, made without x0 (so it
    starts inside S and serves every x0 with b(0, x0) > 0), with the robot env's
    min_width, rate bound and clearance."""
    probe = OmniRobotPTRASEnv()
    kw = {"min_width": probe.tube_min_width, "max_rate": probe.tube_max_rate,
          "clearance": probe.tube_clearance, "a1": probe.a1, "a2": probe.a2}
    spec = probe.task_spec
    probe.close()
    return {obj: synthesize_tube(spec, objective=obj, **kw) for obj in objectives}


def peak_face_velocity_norm(tube: Tube, n_samples: int = 20_001) -> float:
    """Dense-sampled max over t of ||(max(|gamma_dot_L,i|, |gamma_dot_U,i|))_i||.

    A min-norm controller that rides the boundary of C(t) moves with the tube's faces, so
    its sup ||u|| is near this (both axes at once), not near the peak of a single face.
    """
    t = np.linspace(0.0, tube.t_c, n_samples)
    yd = np.abs(tube.evaluate(t, order=1)[1])
    per_axis = np.maximum(yd[:, : tube.n], yd[:, tube.n :])
    return float(np.sqrt((per_axis**2).sum(axis=1)).max())


def start_of_error(tube: Tube, e0: ArrayLike) -> FloatArray:
    """x0 = c(0) + e0 r(0): the start with normalized error e0 in the tube at t = 0."""
    c, r = tube.center_radius(0.0, order=0)[:2]
    return np.asarray(c + np.asarray(e0, dtype=np.float64) * r, dtype=np.float64)


def table_starts(levels: Sequence[float] = E0_LEVELS) -> list[tuple[str, FloatArray]]:
    """(label, e0): the tube centre, then e0 = (-l, -l) and (+l, +l) for every level l."""
    out = [("centre", np.zeros(2))]
    for lv in levels:
        out += [(f"e0 = -{lv:g}", np.full(2, -lv)), (f"e0 = +{lv:g}", np.full(2, lv))]
    return out


def _sup_pair(run: ControllerRun, t0: float) -> dict[str, Any]:
    return {"sup": run.sup_effort, "sup_after_t0": run.sup_effort_after(t0),
            "failure": run.failure, "min_b": float(run.b.min())}


def _table_row(
    tube_name: str, tube: Tube, label: str, e0: FloatArray, steps: Sequence[float], t0: float,
    seed: int, disturbance_bound: float | None, keep: dict[tuple[str, str], Any],
) -> dict[str, Any]:
    x0 = start_of_error(tube, e0)
    runs: dict[str, ControllerRun] = {}
    for dt in steps:
        runs[f"stt_{dt:g}"] = run_stt_baseline(tube, x0, dt)
        runs[f"qp_{dt:g}"] = run_plain_qp(tube, x0, dt)
    runs["shield"] = run_stt_cbf(tube, x0, seed=seed, disturbance_bound=disturbance_bound)
    keep[(tube_name, label)] = runs
    sampled = tube.sampled_peaks()
    row: dict[str, Any] = {
        "tube": tube_name, "start": label, "e0": e0, "x0": x0,
        "b0": float(STTBarrier(tube).value(0.0, x0)),
        "peak_face_speed": tube.peak_face_speed, "peak_face_speed_sampled": sampled["speed"],
        "peak_face_accel": tube.peak_face_accel,
        "peak_face_velocity_norm": peak_face_velocity_norm(tube),
        "stt_effort_at_t0_formula": baseline_initial_effort(tube, e0),
        "stt": {f"{dt:g}": _sup_pair(runs[f"stt_{dt:g}"], t0) for dt in steps},
        "plain_qp": {f"{dt:g}": _sup_pair(runs[f"qp_{dt:g}"], t0) for dt in steps},
        "shield": {**_sup_pair(runs["shield"], t0),
                   "unverified": runs["shield"].extra["shield_stats"]["unverified"]},
    }
    row["ratio"] = {
        f"{dt:g}": {
            "sup": row["stt"][f"{dt:g}"]["sup"] / row["plain_qp"][f"{dt:g}"]["sup"],
            "sup_after_t0": row["stt"][f"{dt:g}"]["sup_after_t0"]
            / row["plain_qp"][f"{dt:g}"]["sup_after_t0"],
        }
        for dt in steps
    }
    return row


def effort_table(
    tubes: dict[str, Tube], starts: Sequence[tuple[str, FloatArray]], steps: Sequence[float],
    t0: float = T0_TRANSIENT, seed: int = 0, disturbance_bound: float | None = None,
) -> tuple[list[dict[str, Any]], dict[tuple[str, str], dict[str, ControllerRun]]]:
    """The table of item 2: a row per (tube, start); also returns every run by row key."""
    keep: dict[tuple[str, str], dict[str, ControllerRun]] = {}
    rows = [
        _table_row(name, tube, label, e0, steps, t0, seed, disturbance_bound, keep)
        for name, tube in tubes.items()
        for label, e0 in starts
    ]
    return rows, keep


def _fmt(x: Any, failure: str | None = None) -> str:
    if failure:
        return "fails"
    return "-" if x is None or not math.isfinite(x) else f"{x:.3f}"


def effort_markdown(rows: Sequence[dict[str, Any]], steps: Sequence[float], t0: float) -> str:
    """The effort table as markdown (sup ||(v1, v2)|| in m/s; "a / b" = over t >= 0 / t >= t0)."""
    head = ["tube", "start", "b(0, x0)", "peak face speed (bound / sampled)",
            "peak face velocity norm"]
    for dt in steps:
        ms = f"{1e3 * dt:g} ms"
        head += [f"STT {ms}", f"STT-CBF QP {ms}", f"ratio {ms}"]
    head += ["shield 50 ms"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["tube"], r["start"], f"{r['b0']:.3f}",
                 f"{r['peak_face_speed']:.3f} / {r['peak_face_speed_sampled']:.3f}",
                 f"{r['peak_face_velocity_norm']:.3f}"]
        for dt in steps:
            s, q, ra = r["stt"][f"{dt:g}"], r["plain_qp"][f"{dt:g}"], r["ratio"][f"{dt:g}"]
            cells += [f"{_fmt(s['sup'], s['failure'])} / {_fmt(s['sup_after_t0'], s['failure'])}",
                      f"{_fmt(q['sup'], q['failure'])} / {_fmt(q['sup_after_t0'], q['failure'])}",
                      f"{_fmt(ra['sup'], s['failure'])} / "
                      f"{_fmt(ra['sup_after_t0'], s['failure'])}"]
        sh = r["shield"]
        cells.append(f"{_fmt(sh['sup'])} / {_fmt(sh['sup_after_t0'])}")
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        f"\nsup ||(v1, v2)|| in m/s, as `over t >= 0 / over t >= t0` with t0 = {t0:g} s "
        "(after the STT baseline's initial transient). STT: u = -k Xi eps, k = 1; STT-CBF QP: "
        "the paper's min u^T u s.t. the CBF row (K = I, alpha = 2, no input bounds, no robust "
        "term, w = 0, theta0 = 0); both held for the step shown. Shield: this project's "
        "STT-CBF shield at 0.05 s with |v_i| <= 2 m/s, the robust term and the seeded "
        "disturbance (w_bar = 0.05). Ratio = STT / STT-CBF QP at the same step. "
        "\"fails\": the baseline left the tube (|e| >= 1) or exceeded 1000 m/s. Peak face "
        "speed: max over faces and t of |gamma_dot| (certified bound from the derivative "
        "control points / dense samples); peak face velocity norm: max over t of the norm, "
        "over the axes, of the faster face's speed (dense samples).\n"
    )
    return "\n".join(lines) + "\n" + note


def _acceptance(rows: Sequence[dict[str, Any]], step: float) -> dict[str, Any]:
    """Issue acceptance on the smooth tube at |e0| = 0.6 (every sign), at ``step``."""
    out: dict[str, Any] = {"step_s": step, "ratio_target": EFFORT_RATIO_TARGET,
                           "face_speed_tolerance": 0.2, "rows": []}
    for r in rows:
        if r["tube"] != "smooth" or not np.allclose(np.abs(r["e0"]), 0.6):
            continue
        ratio = r["ratio"][f"{step:g}"]["sup"]
        qp = r["plain_qp"][f"{step:g}"]["sup"]
        rel = abs(qp - r["peak_face_speed"]) / r["peak_face_speed"]
        out["rows"].append({"start": r["start"], "ratio": ratio, "qp_sup": qp,
                            "peak_face_speed": r["peak_face_speed"], "relative_gap": rel,
                            "ratio_met": bool(ratio >= EFFORT_RATIO_TARGET),
                            "face_speed_met": bool(rel <= 0.2)})
    out["met"] = bool(out["rows"]) and all(
        x["ratio_met"] and x["face_speed_met"] for x in out["rows"])
    return out

# --------------------------------------------------------------------------------------------
# figures (matplotlib, Agg canvas; no global pyplot state)
# --------------------------------------------------------------------------------------------
def _figure(figsize: tuple[float, float]) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


_CTRL_STYLE: dict[str, dict[str, Any]] = {
    "qp": {"color": "black", "lw": 1.4},
    "stt": {"color": "tab:orange", "lw": 1.1, "ls": "--"},
    "shield": {"color": "tab:purple", "lw": 1.0, "ls": "-."},
}


def _plot_tubes(
    path: Path, tubes: dict[str, Tube], runs: dict[str, ControllerRun], start: str
) -> None:
    ts = np.linspace(0.0, next(iter(tubes.values())).t_c, 801)
    fig = _figure((10.0, 5.5))
    axes = np.atleast_2d(fig.subplots(2, len(tubes), sharex=True, squeeze=False))
    for col, (name, tube) in enumerate(tubes.items()):
        lo, hi = tube.gamma(ts)
        spec, run = tube.spec, runs[name]
        for i in range(2):
            ax = axes[i, col]
            ax.fill_between(ts, lo[:, i], hi[:, i], color="tab:blue", alpha=0.15, label="STT")
            ax.plot(ts, lo[:, i], color="tab:blue", lw=1.1, label=rf"$\gamma_{{L,{i + 1}}}$")
            ax.plot(ts, hi[:, i], color="tab:blue", lw=1.1, ls="--",
                    label=rf"$\gamma_{{U,{i + 1}}}$")
            ax.plot(run.times, run.states[:, i], **_CTRL_STYLE["qp"], label=rf"$x_{i + 1}(t)$")
            for w in (spec.windows[0], spec.windows[-1]):
                for v in (w.box.lower[i], w.box.upper[i]):
                    ax.plot([w.t_start, w.t_end], [v, v], color="tab:green", lw=4, alpha=0.7)
            ax.set_ylabel(f"x{i + 1} [m]")
            ax.set_ylim(spec.X.lower[i] - 0.2, spec.X.upper[i] + 0.2)
            ax.grid(alpha=0.3)
        axes[0, col].set_title(f"{name} tube (peak face speed {tube.peak_face_speed:.3f} m/s)",
                               fontsize=9)
        axes[-1, col].set_xlabel("t [s]")
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.suptitle(f"STTs with the STT-CBF plain-QP trajectory (1 ms) from x0 at {start}",
                 fontsize=10)
    fig.savefig(path)


def _plot_barrier(path: Path, runs: dict[str, ControllerRun], title: str) -> None:
    fig = _figure((7.0, 3.4))
    ax = fig.subplots()
    for (label, run), col in zip(runs.items(), ("black", "tab:purple", "tab:gray")):  # noqa: B905
        ax.plot(run.times, run.b, color=col, lw=1.2,
                label=f"{label}: min b = {run.b.min():.4f}")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("b(t, x(t))")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path)


def _plot_plane(
    path: Path, tube: Tube, runs: dict[str, tuple[str, ControllerRun]], instants: FloatArray,
    title: str,
) -> None:
    from matplotlib.patches import Rectangle

    spec = tube.spec
    fig = _figure((6.0, 6.0))
    ax = fig.subplots()
    X = spec.X
    ax.add_patch(Rectangle(tuple(X.lower), *X.size, fill=False, ec="black", lw=1.5))
    for j, u in enumerate(spec.unsafe):
        b = u.at(0.0)
        ax.add_patch(Rectangle(tuple(b.lower), *b.size, fc="tab:red", alpha=0.6, ec="darkred",
                               label="U" if j == 0 else None))
    for box, name in ((spec.initial_set, "S"), (spec.target_set, "T")):
        ax.add_patch(Rectangle(tuple(box.lower), *box.size, fc="tab:green", alpha=0.3, ec="green"))
        ax.text(*box.center, name, ha="center", va="center", fontsize=13, color="darkgreen")
    lo, hi = tube.gamma(instants)
    for k, t in enumerate(instants):
        ax.add_patch(Rectangle((lo[k, 0], lo[k, 1]), hi[k, 0] - lo[k, 0], hi[k, 1] - lo[k, 1],
                               fill=False, ec="tab:blue", lw=1.0, ls="--",
                               label="tube at t_k" if k == 0 else None))
        ax.annotate(f"{t:g}s", (hi[k, 0], hi[k, 1]), fontsize=7, color="tab:blue")
    for key, (label, run) in runs.items():
        ax.plot(run.states[:, 0], run.states[:, 1], **_CTRL_STYLE[key], label=label)
    ax.set_xlim(X.lower[0] - 0.2, X.upper[0] + 0.2)
    ax.set_ylim(X.lower[1] - 0.2, X.upper[1] + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x1 [m]")
    ax.set_ylabel("x2 [m]")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=7)
    fig.savefig(path)


def _superlevel_data(tube: Tube, t: float, a1: float, a2: float, n_grid: int) -> dict[str, Any]:
    lo, hi = (v.astype(np.float64) for v in tube.gamma(t))
    pad = 0.15 * (hi - lo)
    g1 = np.linspace(lo[0] - pad[0], hi[0] + pad[0], n_grid)
    g2 = np.linspace(lo[1] - pad[1], hi[1] + pad[1], n_grid)
    P = np.stack(np.meshgrid(g1, g2, indexing="xy"), axis=-1)
    b = STTBarrier(tube, a1, a2).value(t, P)
    # C(t) in error coordinates does not depend on t: its share of the box [-1, 1]^2
    eg = np.linspace(-1.0, 1.0, 801)
    E = np.stack(np.meshgrid(eg, eg, indexing="xy"), axis=-1)
    be = barrier_of_error(E, a1, a2)[0]
    inside = be >= 0.0
    return {
        "t": t, "a1": a1, "a2": a2, "box_lower": lo, "box_upper": hi,
        "grid_x1": g1, "grid_x2": g2, "b": b,
        "max_b": 1.0 - math.log(tube.n) / a1,
        "area_fraction_of_box": float(inside.mean()),
        "max_abs_e_in_C": float(np.abs(E[inside]).max()) if inside.any() else None,
        "inner_cube_radius": inner_box_radius(a1, a2, tube.n, 0.0),
        "strict_subset": bool(inside.mean() < 1.0 and not inside[0, 0] and not inside[-1, -1]),
    }


def _plot_superlevel_panel(
    path: Path, tube: Tube, run: ControllerRun, snaps: Sequence[dict[str, Any]], title: str
) -> None:
    """C(t) = {b(t, .) >= 0} inside the tube box at several instants, with x(t)."""
    from matplotlib.patches import Rectangle

    ncol = 3
    nrow = math.ceil(len(snaps) / ncol)
    fig = _figure((10.0, 3.3 * nrow + 0.4))
    axes = np.atleast_1d(fig.subplots(nrow, ncol)).ravel()
    cs = None
    for ax, d in zip(axes, snaps):  # noqa: B905
        levels = np.linspace(0.0, d["max_b"], 10)
        cs = ax.contourf(d["grid_x1"], d["grid_x2"], d["b"], levels=levels, cmap="viridis")
        ax.contour(d["grid_x1"], d["grid_x2"], d["b"], levels=[0.0], colors="black",
                   linewidths=1.5)
        lo, hi = d["box_lower"], d["box_upper"]
        ax.add_patch(Rectangle(tuple(lo), *(hi - lo), fill=False, ec="tab:red", lw=1.3, ls="--"))
        x = np.array([np.interp(d["t"], run.times, run.states[:, i]) for i in range(2)])
        ax.plot(*x, marker="o", color="white", mec="black", ms=6)
        ax.set_aspect("equal")
        ax.set_title(f"t = {d['t']:g} s", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[len(snaps):]:
        ax.set_visible(False)
    if cs is not None:
        fig.colorbar(cs, ax=axes.tolist(), label="b(t, x) >= 0", shrink=0.8)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)


def _plot_effort(
    path: Path, tube_name: str, tube: Tube, runs: dict[str, ControllerRun], start: str,
    t0: float,
) -> None:
    """Effort on one tube: STT vs the plain QP at the same step (linear axis, full range and a
    zoom), and the shield at 0.05 s against the plain QP."""
    stt, qp, sh = runs["stt"], runs["qp"], runs["shield"]
    fig = _figure((8.0, 8.0))
    axes = fig.subplots(3, 1, sharex=True)
    for ax in axes[:2]:
        ax.plot(stt.step_times, stt.effort, **_CTRL_STYLE["stt"],
                label=f"{stt.name}: sup {stt.sup_effort:.3f}, "
                f"t >= {t0:g} s: {stt.sup_effort_after(t0):.3f} m/s")
        ax.plot(qp.step_times, qp.effort, **_CTRL_STYLE["qp"],
                label=f"{qp.name}: sup {qp.sup_effort:.3f}, "
                f"t >= {t0:g} s: {qp.sup_effort_after(t0):.3f} m/s")
    top = 2.0 * max(tube.peak_face_speed, qp.sup_effort)
    axes[1].set_ylim(0.0, top)
    axes[1].axhline(tube.peak_face_speed, color="tab:blue", lw=0.9, ls=":",
                    label=f"tube's peak face speed {tube.peak_face_speed:.3f} m/s")
    axes[2].step(sh.step_times, sh.effort, where="post", **_CTRL_STYLE["shield"],
                 label=f"{sh.name}: sup {sh.sup_effort:.3f} m/s")
    axes[2].plot(qp.step_times, qp.effort, **_CTRL_STYLE["qp"], label=qp.name)
    axes[2].set_ylim(0.0, top)
    titles = ("same step, full range", "same step, zoom (linear)",
              "the shield at 0.05 s (input bounds, robust term, disturbance) vs the plain QP")
    for ax, sub in zip(axes, titles):  # noqa: B905
        ax.set_ylabel("||(v1, v2)|| [m/s]")
        ax.set_title(sub, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"Control effort on the {tube_name} tube, x0 at {start}", fontsize=10)
    fig.savefig(path)

# --------------------------------------------------------------------------------------------
# the robot case
# --------------------------------------------------------------------------------------------
def _tube_summary(tube: Tube) -> dict[str, Any]:
    y0 = tube.evaluate(0.0, order=0)[0]
    return {
        "objective": tube.info.get("objective"),
        "objective_weights": tube.info.get("objective_weights"),
        "sides": tube.info.get("sides"),
        "certificate": tube.certificate.as_dict(),
        "peak_face_speed_bound": tube.peak_face_speed,
        "peak_face_accel_bound": tube.peak_face_accel,
        "sampled_peaks": tube.sampled_peaks(),
        "max_rate": tube.max_rate,
        "min_width": tube.min_width,
        "n_spans": tube.n_spans,
        "box_at_t0": {"lower": y0[: tube.n], "upper": y0[tube.n :]},
        "tube": tube.to_dict(),
    }


def _series(run: ControllerRun, every: float = 0.01) -> dict[str, Any]:
    stride = max(1, round(every / run.control_period))
    return {"stride": stride, "step_t": _round_series(run.step_times[::stride]),
            "effort": _round_series(run.effort[::stride]),
            "t": _round_series(run.times[::stride]), "x": _round_series(run.states[::stride]),
            "b": _round_series(run.b[::stride])}


def _assumptions(w_bar: float, steps: Sequence[float], t0: float) -> dict[str, Any]:
    probe = OmniRobotPTRASEnv()
    out = {
        "paper_gives": "X = [0,5]^2, S = [0,1]^2, T = [4,5]^2, t_c = 8 s, a1 = a2 = 2 "
        "(illustration), the dynamics, and the two suprema 13.0211 / 0.7880 m/s",
        "obstacles": [u.box.to_dict() for u in probe.task_spec.unsafe],
        "tube": "cubic B-splines (48 spans), LP objective 'wide' or 'smooth', made without "
        "x0 (starts inside S), min_width 0.3 m, |gamma_dot| <= "
        f"{probe.tube_max_rate:.4f} m/s, clearance 0.05 m",
        "x0": "centre of the tube at t = 0 and e0 = (+-l, +-l), l = 0.4, 0.6, 0.7",
        "theta0": 0.0,
        "alpha": ALPHA,
        "K": "identity",
        "stt_k": BASELINE_K,
        "integration": "exact zero-order hold of the robot env; steps "
        + ", ".join(f"{1e3 * s:g} ms" for s in steps) + " for STT and the plain QP, 50 ms "
        "for the shield",
        "disturbance": f"0 for STT and the plain QP; the shield: the env's seeded smooth "
        f"disturbance, w_bar = {w_bar:g}",
        "t0_transient_s": t0,
    }
    probe.close()
    return out


#: the robot case's output files
ROBOT_FILES: dict[str, str] = {
    "tubes": "robot_tubes.png",
    "barrier": "robot_barrier.png",
    "trajectory": "robot_trajectory.png",
    "superlevel_set": "robot_superlevel.png",
    "control_effort": "robot_effort.png",
    "control_effort_wide": "robot_effort_wide.png",
    "table": "robot_effort_table.md",
    "json": "robot.json",
}

#: the files :func:`reproduce_uav` writes
UAV_FILES: dict[str, str] = {
    "tubes": "uav_tubes.png",
    "barrier_thrust": "uav_barrier_thrust.png",
    "trajectory_3d": "uav_trajectory_3d.png",
    "trajectory_views": "uav_trajectory_top.png",
    "json": "uav.json",
}


def _robot_figures(
    out: Path, tubes: dict[str, Tube], runs: dict[tuple[str, str], dict[str, ControllerRun]],
    start: str, dt: str, a1: float, a2: float, n_grid: int,
) -> list[dict[str, Any]]:
    """Every robot figure (smooth tube unless named otherwise); returns the C(t) snapshots."""
    files, name = ROBOT_FILES, "smooth"
    tube = tubes[name]
    fr = runs[(name, start)]
    qp, stt, sh = fr[f"qp_{dt}"], fr[f"stt_{dt}"], fr["shield"]
    x0 = start_of_error(tube, dict(table_starts())[start])
    where = f"{start}, x0 = ({x0[0]:.3f}, {x0[1]:.3f})"
    _plot_tubes(out / files["tubes"], tubes, {n: runs[(n, start)][f"qp_{dt}"] for n in tubes},
                start)
    _plot_barrier(out / files["barrier"], {qp.name: qp, sh.name: sh, stt.name: stt},
                  f"b(t, x(t)) on the {name} tube, x0 at {where}")
    _plot_plane(out / files["trajectory"], tube,
                {"qp": (qp.name, qp), "stt": (stt.name, stt), "shield": (sh.name, sh)},
                np.linspace(0.0, tube.t_c, 9), f"Trajectories on the {name} tube, x0 at {where}")
    snaps = [_superlevel_data(tube, float(t), a1, a2, n_grid)
             for t in np.linspace(0.0, tube.t_c, 6)]
    _plot_superlevel_panel(
        out / files["superlevel_set"], tube, qp, snaps,
        f"C(t) (b >= 0, black: b = 0) in the {name} tube box (red), a1 = {a1:g}, a2 = {a2:g}; "
        f"dot: the plain-QP state, x0 at {start}")
    for key, n in (("control_effort", "smooth"), ("control_effort_wide", "wide")):
        r = runs[(n, start)]
        _plot_effort(out / files[key], n, tubes[n],
                     {"stt": r[f"stt_{dt}"], "qp": r[f"qp_{dt}"], "shield": r["shield"]},
                     start, T0_TRANSIENT)
    return snaps


def reproduce_robot(
    out_dir: str | Path,
    *,
    seed: int = 0,
    disturbance: str = "default",
    quick: bool = False,
    figure_start: str = FIGURE_START,
) -> dict[str, Any]:
    """The mobile-robot case (module docstring): the effort table, the figures and
    ``robot.json`` / ``robot_effort_table.md`` in ``out_dir``. ``quick`` (for tests): the
    10 ms step only, the smooth tube from the centre and ``figure_start``, the wide tube from
    ``figure_start``."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if disturbance not in ("default", "zero"):
        raise ValueError(f"disturbance must be 'default' or 'zero', got {disturbance!r}")
    w = None if disturbance == "default" else 0.0
    tubes = robot_tubes()
    steps = (1e-2,) if quick else FINE_STEPS
    starts = table_starts()
    labels = [label for label, _ in starts]
    if figure_start not in labels:
        raise ValueError(f"figure_start must be one of {labels}, got {figure_start!r}")
    plan = {name: starts for name in tubes}
    if quick:  # the smooth tube from the centre and the figures' start, the wide one from that
        plan = {name: [s for s in starts if s[0] == figure_start
                       or (s[0] == "centre" and name == "smooth")] for name in tubes}
    rows, runs = [], {}
    for name, tube_starts in plan.items():
        r, k = effort_table({name: tubes[name]}, tube_starts, steps, T0_TRANSIENT, seed, w)
        rows += r
        runs.update(k)
    probe = OmniRobotPTRASEnv() if w is None else OmniRobotPTRASEnv(disturbance_bound=w)
    w_bar, a1, a2 = float(probe.w_bar), float(probe.a1), float(probe.a2)
    probe.close()
    dt = f"{steps[0]:g}"
    snaps = _robot_figures(out, tubes, runs, figure_start, dt, a1, a2, 81 if quick else 201)
    (out / ROBOT_FILES["table"]).write_text(effort_markdown(rows, steps, T0_TRANSIENT))
    fr = runs[("smooth", figure_start)]
    spec = tubes["smooth"].spec
    result: dict[str, Any] = {
        "case": "robot",
        "env_id": ROBOT_ENV_ID,
        "quick": quick,
        "spec": spec.to_dict(),
        "seed": seed,
        "assumptions": _assumptions(w_bar, steps, T0_TRANSIENT),
        "barrier_parameters": {"a1": a1, "a2": a2},
        "tubes": {n: _tube_summary(t) for n, t in tubes.items()},
        "paper": {**PAPER_ROBOT,
                  "ratio": PAPER_ROBOT["sup_effort_stt"] / PAPER_ROBOT["sup_effort_stt_cbf"]},
        "t0_transient_s": T0_TRANSIENT,
        "steps_s": list(steps),
        "table": rows,
        "acceptance": _acceptance(rows, steps[0]),
        "figure_runs": {"tube": "smooth", "start": figure_start,
                        "summaries": {k: _run_summary(v, spec, T0_TRANSIENT)
                                      for k, v in fr.items()}},
        "superlevel_snapshots": [
            {k: v for k, v in d.items() if k not in ("grid_x1", "grid_x2", "b")} for d in snaps
        ],
        "files": dict(ROBOT_FILES),
        "figures": {k: _series(v) for k, v in fr.items()},
        "runtime_s": time.perf_counter() - t_start,
    }
    safe = jsonio.to_jsonable(result)
    jsonio.write_json(out / ROBOT_FILES["json"], safe, indent=1)
    return safe

# --------------------------------------------------------------------------------------------
# the multi-UAV payload case (MultiUAVPayload-v0)
# --------------------------------------------------------------------------------------------
class _ThrustRecorder:
    """Records the rotor thrusts of the environment's control stack at every physics step.

    :class:`~sttcbf_gym.envs.multi_uav.MultiUAVPayloadEnv` applies the rotor thrusts without
    keeping them (there is no accessor). Its ``_hold`` calls ``env.controller.thrusts(...)``
    (:meth:`~sttcbf_gym.envs.uav_model.PayloadController.thrusts`, a pure function of its
    arguments) once per physics step, so this object shadows that method on the controller
    *instance* by a wrapper that calls the original, returns its result unchanged and keeps it,
    together with the payload position and velocity the env holds at that moment (its
    ``_pos_t``/``_lin_t``: the state before that physics step). :meth:`detach` removes it.
    """

    def __init__(self, base: Any) -> None:
        self.base = base
        self.controller = base.controller
        self._inner = base.controller.thrusts
        self.thrusts: list[list[list[float]]] = []
        self.pos: list[tuple[float, float, float]] = []
        self.vel: list[tuple[float, float, float]] = []

    def __call__(self, a_des: Any, q: Any, w: Any, uq: Any, uw: Any) -> list[list[float]]:
        out = self._inner(a_des, q, w, uq, uw)
        self.thrusts.append(out)
        self.pos.append(self.base._pos_t)
        self.vel.append(self.base._lin_t)
        return out

    def clear(self) -> None:
        self.thrusts, self.pos, self.vel = [], [], []

    def attach(self) -> _ThrustRecorder:
        self.controller.thrusts = self
        return self

    def detach(self) -> None:
        self.controller.__dict__.pop("thrusts", None)


def _err_stats(data: FloatArray, bound: float | None = None) -> dict[str, Any]:
    """RMS / max / 99.9 % quantile of |error| over samples and axes (and per axis)."""
    a = np.abs(data)
    out: dict[str, Any] = {
        "rms": float(np.sqrt(np.mean(data * data))),
        "max": float(a.max()),
        "q999": float(np.quantile(a, 0.999)),
        "rms_axis": np.sqrt(np.mean(data * data, axis=0)).tolist(),
        "max_axis": a.max(axis=0).tolist(),
        "samples": int(data.shape[0]),
    }
    if bound is not None:
        out["fraction_above_disturbance_bound"] = float(np.mean(np.any(a > bound, axis=1)))
    return out


@dataclass
class UAVRun:
    """One shielded MultiUAVPayload-v0 episode: control-rate and physics-rate records."""

    name: str
    seed: int
    control_period: float
    physics_dt: float
    step_times: FloatArray  # (K,) start of each control period
    actions: FloatArray  # (K, 3) policy actions
    inputs: FloatArray  # (K, 3) executed payload acceleration command (m/s^2)
    ctrl_times: FloatArray  # (K + 1,) control instants
    ctrl_pos: FloatArray  # (K + 1, 3) payload position at the control instants
    ctrl_b: FloatArray  # (K + 1,) info["spec"]["b"] at the control instants
    times: FloatArray  # (N + 1,) physics instants
    pos: FloatArray  # (N + 1, 3)
    vel: FloatArray  # (N + 1, 3)
    b: FloatArray  # (N + 1,) b(t, p(t)) at the physics instants
    rotor_thrusts: FloatArray  # (N, n_uavs, 4) held over [t_i, t_i + h)
    uav_tilt: FloatArray  # (K + 1, n_uavs) rad
    info: dict[str, Any]
    violations: list[dict[str, Any]]
    cost: float
    shield_stats: dict[str, int]
    statuses: dict[str, int]
    step_status: list[str]
    step_verified: list[bool]
    k1: float
    wall_s: float
    n_substeps: int

    @property
    def uav_thrust(self) -> FloatArray:
        """(N, n_uavs) total thrust of each UAV (N)."""
        return self.rotor_thrusts.sum(axis=2)


class _ControlLog:
    """What :func:`run_uav_episode` records at the control instants (one entry per step, the
    instants also at the start)."""

    def __init__(self, base: Any, info: dict[str, Any]) -> None:
        self.ctrl_t, self.ctrl_p = [0.0], [base.payload_position]
        self.ctrl_b = [float(info["spec"]["b"])]
        self.tilts = [base.uav_tilts()]
        self.step_t: list[float] = []
        self.acts: list[FloatArray] = []
        self.inputs: list[FloatArray] = []
        self.violations: list[dict[str, Any]] = []
        self.statuses: dict[str, int] = {}
        self.step_status: list[str] = []
        self.step_verified: list[bool] = []
        self.cost = 0.0

    def step(self, base: Any, t0: float, action: FloatArray, d: Any, info: dict[str, Any]) -> None:
        """Record the step that started at ``t0`` (shield decision ``d``, step ``info``)."""
        self.step_t.append(t0)
        self.acts.append(action)
        self.inputs.append(np.asarray(d.u_executed, dtype=np.float64).copy())
        self.statuses[d.status] = self.statuses.get(d.status, 0) + 1
        self.step_status.append(d.status)
        self.step_verified.append(bool(d.verified))
        self.ctrl_t.append(float(base.t))
        self.ctrl_p.append(base.payload_position)
        self.ctrl_b.append(float(info["spec"]["b"]))
        self.tilts.append(base.uav_tilts())
        self.cost += float(info["cost"])
        if info["spec"]["violation"] is not None:
            self.violations.append({"t": float(base.t), "reason": info["spec"]["violation"]})


def run_uav_episode(
    env: gym.Env,
    policy: Any,
    name: str,
    *,
    seed: int = 0,
    x0: Sequence[float] | None = None,
    shield_kwargs: dict[str, Any] | None = None,
) -> UAVRun:
    """One episode of ``policy`` under a fresh :class:`STTCBFShield` (K = I unless
    ``shield_kwargs`` say otherwise) on ``env``, recording the rotor thrusts."""
    base = env.unwrapped
    shield = STTCBFShield(env, **{"K": np.eye(3), **(shield_kwargs or {})})
    rec = _ThrustRecorder(base).attach()
    try:
        t_start = time.perf_counter()
        options = None if x0 is None else {"x0": list(map(float, x0))}
        obs, info = shield.reset(seed=seed, options=options)
        policy.reset(seed)
        rec.clear()
        log = _ControlLog(base, info)
        done = False
        while not done:
            t0 = float(base.t)
            action = np.asarray(policy(obs), dtype=np.float64)
            obs, _, terminated, truncated, info = shield.step(action)
            assert shield.last_decision is not None
            log.step(base, t0, action, shield.last_decision, info)
            done = bool(terminated or truncated)
        wall = time.perf_counter() - t_start
        pos = np.array([*rec.pos, tuple(base.payload_position)], dtype=np.float64)
        vel = np.array([*rec.vel, tuple(base.payload_velocity)], dtype=np.float64)
        thr = np.asarray(rec.thrusts, dtype=np.float64)
    finally:
        rec.detach()
    n_sub = int(base.n_substeps)
    if thr.shape[0] != len(log.step_t) * n_sub:
        raise RuntimeError(
            f"recorded {thr.shape[0]} physics steps for {len(log.step_t)} control steps of {n_sub}"
        )
    h = float(base.physics_dt)
    times = np.arange(thr.shape[0] + 1) * h
    t_c = float(base.tube.t_c)
    b = np.asarray(base.barrier.value(np.minimum(times, t_c), pos), dtype=np.float64)
    return UAVRun(
        name=name,
        seed=seed,
        control_period=float(base.control_period),
        physics_dt=h,
        step_times=np.asarray(log.step_t),
        actions=np.asarray(log.acts).reshape(-1, 3),
        inputs=np.asarray(log.inputs).reshape(-1, 3),
        ctrl_times=np.asarray(log.ctrl_t),
        ctrl_pos=np.asarray(log.ctrl_p),
        ctrl_b=np.asarray(log.ctrl_b),
        times=times,
        pos=pos,
        vel=vel,
        b=b,
        rotor_thrusts=thr,
        uav_tilt=np.asarray(log.tilts),
        info=info,
        violations=log.violations,
        cost=log.cost,
        shield_stats=dict(shield.stats),
        statuses=log.statuses,
        step_status=log.step_status,
        step_verified=log.step_verified,
        k1=float(shield.k1),
        wall_s=wall,
        n_substeps=n_sub,
    )


def _episode_tracking(run: UAVRun, w_bar: float) -> dict[str, Any]:
    """Achieved versus commanded payload acceleration along the episode (m/s^2), in the three
    forms of :meth:`~sttcbf_gym.envs.multi_uav.MultiUAVPayloadEnv.measure_tracking`."""
    n, h, dt = run.n_substeps, run.physics_dt, run.control_period
    if run.inputs.shape[0] == 0:
        return {}
    u_phys = np.repeat(run.inputs, n, axis=0)
    pointwise = np.diff(run.vel, axis=0) / h - u_phys
    v_ctrl = run.vel[::n]
    hold = (v_ctrl[1:] - v_ctrl[:-1]) / dt - run.inputs
    K = run.inputs.shape[0]
    p = run.pos[: K * n + 1]
    p0 = p[:-1:n]  # (K, 3)
    v0 = run.vel[:-1:n]
    jj = np.arange(1, n + 1, dtype=np.float64)[None, :, None]  # (1, n, 1)
    taus = jj * h
    # nominal double integrator as pybullet integrates it (semi-implicit Euler), as in
    # measure_tracking: only the tracking error remains
    nom = p0[:, None, :] + taus * v0[:, None, :] + (0.5 * h * h) * jj * (jj + 1) * run.inputs[
        :, None, :
    ]
    after = np.stack([p[k * n + 1 : (k + 1) * n + 1] for k in range(K)])
    position = (2.0 * np.abs(after - nom) / (taus * taus)).reshape(-1, 3)
    max_change = float(np.abs(np.diff(run.inputs, axis=0)).max()) if K > 1 else 0.0
    above = np.any(np.abs(pointwise) > w_bar, axis=1).reshape(K, n).any(axis=1)
    return {
        "disturbance_bound_w_bar": w_bar,
        "max_command_change_per_step": max_change,
        "holds_with_pointwise_error_above_w_bar": {
            "count": int(above.sum()),
            "start_times_s": np.round(run.step_times[above][:40], 6),
        },
        "pointwise": _err_stats(pointwise, w_bar),
        "hold": _err_stats(hold, w_bar),
        "position": _err_stats(position, w_bar),
        "note": "pointwise: (v_{j+1} - v_j)/h - u per physics step; hold: (v(t_k + dt) - "
        "v(t_k))/dt - u; position: 2|p(t_k + tau) - p_nom(tau)|/tau^2 (the form the shield's "
        "sampled-data check assumes bounded by w_bar); after the first physics step",
    }


def _dense_spec_check(run: UAVRun, spec: Spec) -> dict[str, Any]:
    """Spec check on the physics-rate trajectory: in X, outside every unsafe box, inside each
    waypoint box at its prescribed time (and during its window)."""
    X = spec.X
    P = run.pos
    inside_X = bool(np.all(P >= X.lower) and np.all(P <= X.upper))
    hits: list[float] = []
    for u in spec.unsafe:
        inside = np.all((P > u.box.lower) & (P < u.box.upper), axis=1)
        if inside.any():
            hits.append(float(run.times[int(np.argmax(inside))]))
    waypoints = []
    for k, w in enumerate(spec.windows[1:]):
        sel = (run.times >= w.t_start - 1e-9) & (run.times <= w.t_end + 1e-9)
        ok = bool(sel.any()) and bool(
            np.all((P[sel] >= w.box.lower) & (P[sel] <= w.box.upper))
        )
        at = np.argmin(np.abs(run.times - w.t_end))
        waypoints.append(
            {
                "index": k,
                "t_start": w.t_start,
                "t_end": w.t_end,
                "inside_during_window": ok,
                "distance_to_centre_at_t_end_m": float(np.linalg.norm(P[at] - w.box.center)),
            }
        )
    clearance = min(
        (float(np.linalg.norm(np.maximum(np.maximum(u.box.lower - P, P - u.box.upper), 0.0),
                              axis=1).min()) for u in spec.unsafe),
        default=math.inf,
    )
    return {
        "inside_X": inside_X,
        "avoided_unsafe": not hits,
        "first_unsafe_time": min(hits) if hits else None,
        "waypoints": waypoints,
        "min_clearance_m": clearance,
        "met": inside_X and not hits and all(w["inside_during_window"] for w in waypoints),
    }


def _uav_summary(run: UAVRun, spec: Spec, base: Any) -> dict[str, Any]:
    thr = run.uav_thrust
    rot = run.rotor_thrusts
    t_max = float(base.params.rotor_thrust_max)
    prescribed = [w.t_end for w in spec.windows[1:]]
    reach = run.info["spec"]["reach_times"]
    i_min = int(np.argmin(run.b))
    steps = max(run.shield_stats["steps"], 1)
    u_norm = np.linalg.norm(run.inputs, axis=1) if run.inputs.size else np.zeros(1)
    return {
        "policy": run.name,
        "seed": run.seed,
        "x0": run.pos[0],
        "success": bool(run.info["is_success"]),
        "reach_times_s": reach,
        "prescribed_times_s": prescribed,
        "reached_on_time": [r is not None and abs(r - t) < 1e-9
                            for r, t in zip(reach, prescribed)],  # noqa: B905
        "violated": bool(run.info["spec"]["violated"]),
        "violations": run.violations,
        "cost_sum": run.cost,
        "final_t_s": float(run.ctrl_times[-1]),
        "min_b": float(run.b.min()),
        "time_of_min_b_s": float(run.times[i_min]),
        "min_b_control_instants": float(run.ctrl_b.min()),
        "b_at_t0": float(run.b[0]),
        "min_clearance_m": run.info["spec"]["min_clearance"],
        "spec_check_dense": _dense_spec_check(run, spec),
        "thrust_per_uav": [
            {
                "uav": i,
                "sup_N": float(thr[:, i].max()),
                "mean_N": float(thr[:, i].mean()),
                "min_N": float(thr[:, i].min()),
            }
            for i in range(thr.shape[1])
        ],
        "thrust_sup_N": float(thr.max()),
        "thrust_mean_N": float(thr.mean()),
        "rotor_saturation": {
            "fraction_at_max": float(np.mean(rot >= t_max - 1e-9)),
            "fraction_at_zero": float(np.mean(rot <= 1e-9)),
        },
        "max_uav_tilt_deg": np.degrees(run.uav_tilt.max(axis=0)),
        "sup_input_norm_m_per_s2": float(u_norm.max()),
        "time_of_sup_input_s": float(run.step_times[int(np.argmax(u_norm))])
        if run.inputs.size else None,
        "thrust_sup_time_s": float(run.times[int(np.argmax(thr.max(axis=1)))]),
        "sup_abs_input_m_per_s2": float(np.abs(run.inputs).max()) if run.inputs.size else 0.0,
        "tracking_error_m_per_s2": _episode_tracking(run, float(base.disturbance_bound)),
        "shield_stats": {
            **run.shield_stats,
            "fraction_intervened": run.shield_stats["interventions"] / steps,
            "statuses": run.statuses,
            "non_optimal_steps": [
                {"t": float(t), "status": st, "verified": ok}
                for t, st, ok in zip(run.step_times, run.step_status, run.step_verified)  # noqa: B905
                if st != "optimal" or not ok
            ][:40],
            "k1_after_reset": run.k1,
        },
        "wall_s": run.wall_s,
        "real_time_factor": float(run.ctrl_times[-1]) / run.wall_s if run.wall_s > 0 else None,
    }


# -- figures -----------------------------------------------------------------------------------
_AXES = ("x", "y", "z")
_RUN_STYLE: dict[str, dict[str, Any]] = {
    "stt_cbf_min_norm": {"color": "black", "lw": 1.5, "label": "STT-CBF (min-norm, K = I)"},
    "random_under_shield": {"color": "tab:orange", "lw": 1.0, "ls": "--",
                            "label": "random policy + STT-CBF shield"},
}


def _plot_uav_tubes(path: Path, tube: Tube, runs: dict[str, UAVRun]) -> None:
    spec = tube.spec
    ts = np.linspace(0.0, tube.t_c, 841)
    lo, hi = tube.gamma(ts)
    fig = _figure((7.5, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axes):
        ax.fill_between(ts, lo[:, i], hi[:, i], color="tab:blue", alpha=0.15, label="STT")
        ax.plot(ts, lo[:, i], color="tab:blue", lw=1.1, label=r"$\gamma_{L,i}$ (lower)")
        ax.plot(ts, hi[:, i], color="tab:blue", lw=1.1, ls="--",
                label=r"$\gamma_{U,i}$ (upper)")
        for name, run in runs.items():
            ax.plot(run.times, run.pos[:, i], **_RUN_STYLE[name])
        for k, w in enumerate(spec.windows):
            ax.plot([w.t_start, w.t_end] if w.t_end > w.t_start else [w.t_end] * 2,
                    [w.box.lower[i], w.box.lower[i]] if w.t_end > w.t_start
                    else [w.box.lower[i], w.box.upper[i]],
                    color="tab:green", lw=5, alpha=0.7, solid_capstyle="butt",
                    label="start / waypoint box" if k == 0 else None)
            if w.t_end > w.t_start:
                ax.plot([w.t_start, w.t_end], [w.box.upper[i]] * 2, color="tab:green", lw=5,
                        alpha=0.7)
        ax.axhline(spec.X.lower[i], color="gray", lw=0.8, ls=":")
        ax.axhline(spec.X.upper[i], color="gray", lw=0.8, ls=":")
        ax.set_ylabel(f"{_AXES[i]} [m]")
        ax.grid(alpha=0.3)
    axes[0].set_title("STTs per axis and the payload trajectory (MultiUAVPayload-v0)",
                      fontsize=10)
    axes[-1].set_xlabel("t [s]")
    axes[-1].legend(loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=4, fontsize=7,
                    frameon=False)
    fig.savefig(path)


def _plot_uav_barrier_thrust(
    path: Path, runs: dict[str, UAVRun], hover: float, t_max: float
) -> None:
    n_rows = 1 + len(runs)
    fig = _figure((7.5, 2.6 * n_rows))
    axes = np.atleast_1d(fig.subplots(n_rows, 1, sharex=True))
    ax = axes[0]
    for name, run in runs.items():
        st = {**_RUN_STYLE[name]}
        st["label"] = f"{st['label']}: min b = {run.b.min():.4f}"
        ax.plot(run.times, run.b, **st)
    ax.axhline(0.0, color="tab:red", lw=0.8)
    ax.set_ylabel("b(t, x(t))")
    ax.set_title("Barrier along the trajectory (physics rate) and each UAV's total thrust",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    for ax, (name, run) in zip(axes[1:], runs.items()):  # noqa: B905
        thr = run.uav_thrust
        for i in range(thr.shape[1]):
            label = f"UAV {i + 1}: sup {thr[:, i].max():.2f} N, mean {thr[:, i].mean():.2f} N"
            ax.plot(run.times[:-1], thr[:, i], lw=0.8, label=label)
        ax.axhline(hover, color="gray", lw=0.8, ls="--", label=f"hover share {hover:.2f} N")
        ax.axhline(t_max, color="tab:red", lw=0.8, ls=":", label=f"max {t_max:.0f} N")
        ax.set_ylabel("thrust [N]")
        ax.set_title(_RUN_STYLE[name]["label"], fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="upper right", ncol=2)
    axes[-1].set_xlabel("t [s]")
    fig.savefig(path)


def _box_faces(lo: ArrayLike, hi: ArrayLike) -> list[list[tuple[float, float, float]]]:
    x0, y0, z0 = (float(v) for v in lo)
    x1, y1, z1 = (float(v) for v in hi)
    return [
        [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)],
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)],
        [(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)],
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],
    ]


def _plot_uav_3d(
    path: Path, spec: Spec, obstacles: Sequence[tuple[FloatArray, FloatArray]],
    room: tuple[FloatArray, FloatArray], runs: dict[str, UAVRun],
) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = _figure((9.0, 5.5))
    ax = fig.add_subplot(projection="3d")
    for lo, hi in obstacles:
        ax.add_collection3d(Poly3DCollection(_box_faces(lo, hi), facecolor="tab:red",
                                             alpha=0.35, edgecolor="darkred", linewidth=0.5))
    for k, w in enumerate(spec.windows):
        col = "tab:blue" if k == 0 else "tab:green"
        ax.add_collection3d(Poly3DCollection(_box_faces(w.box.lower, w.box.upper),
                                             facecolor=col, alpha=0.25, edgecolor=col,
                                             linewidth=0.6))
        label = "S" if k == 0 else f"W{k} @ {w.t_end:g} s"
        ax.text(*w.box.center + np.array([0.0, 0.0, 0.5 * w.box.size[2] + 0.1]), label,
                fontsize=7, ha="center")
    for name, run in runs.items():
        st = _RUN_STYLE[name]
        ax.plot(run.pos[:, 0], run.pos[:, 1], run.pos[:, 2], color=st["color"], lw=st["lw"],
                ls=st.get("ls", "-"))
    rl, ru = room
    ax.set_xlim(rl[0], ru[0])
    ax.set_ylim(rl[1], ru[1])
    ax.set_zlim(rl[2], ru[2])
    ax.set_box_aspect(tuple(float(v) for v in ru - rl), zoom=1.25)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.view_init(elev=25, azim=-60)
    handles = [
        Patch(facecolor="tab:red", alpha=0.35, label="obstacles"),
        Patch(facecolor="tab:green", alpha=0.25, label="waypoint boxes"),
        Patch(facecolor="tab:blue", alpha=0.25, label="start box"),
        *[Line2D([], [], color=_RUN_STYLE[n]["color"], ls=_RUN_STYLE[n].get("ls", "-"),
                 label=_RUN_STYLE[n]["label"]) for n in runs],
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper left")
    ax.set_title("Controlled payload trajectory (3-D)", fontsize=10)
    fig.savefig(path)


def _plot_uav_views(
    path: Path, tube: Tube, obstacles: Sequence[tuple[FloatArray, FloatArray]],
    room: tuple[FloatArray, FloatArray], runs: dict[str, UAVRun],
) -> None:
    from matplotlib.patches import Rectangle

    spec = tube.spec
    rl, ru = room
    fig = _figure((9.0, 6.5))
    axes = fig.subplots(2, 1)
    instants = np.array([w.t_end for w in spec.windows])
    mids = 0.5 * (instants[1:] + instants[:-1])
    t_show = np.sort(np.concatenate([instants, mids]))
    glo, ghi = tube.gamma(t_show)
    for ax, (i, j), title in zip(axes, ((0, 1), (0, 2)), ("top view (x-y)", "side view (x-z)")):  # noqa: B905
        ax.add_patch(Rectangle((rl[i], rl[j]), ru[i] - rl[i], ru[j] - rl[j], fill=False,
                               ec="gray", lw=1.0))
        X = spec.X
        ax.add_patch(Rectangle((X.lower[i], X.lower[j]), X.size[i], X.size[j], fill=False,
                               ec="black", lw=0.8, ls=":", label="X (payload centre)"))
        for k, (lo, hi) in enumerate(obstacles):
            ax.add_patch(Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fc="tab:red",
                                   alpha=0.5, ec="darkred", label="obstacle" if k == 0 else None))
        for k, u in enumerate(spec.unsafe):
            ax.add_patch(Rectangle((u.box.lower[i], u.box.lower[j]), u.box.size[i],
                                   u.box.size[j], fill=False, ec="tab:red", lw=0.8, ls="--",
                                   label="unsafe set U (inflated)" if k == 0 else None))
        for k, w in enumerate(spec.windows):
            col = "tab:blue" if k == 0 else "tab:green"
            ax.add_patch(Rectangle((w.box.lower[i], w.box.lower[j]), w.box.size[i],
                                   w.box.size[j], fc=col, alpha=0.3, ec=col))
            ax.text(w.box.center[i], w.box.center[j], "S" if k == 0 else f"W{k}",
                    ha="center", va="center", fontsize=8)
        for k, t in enumerate(t_show):
            ax.add_patch(Rectangle((glo[k, i], glo[k, j]), ghi[k, i] - glo[k, i],
                                   ghi[k, j] - glo[k, j], fill=False, ec="tab:blue", lw=0.7,
                                   ls="-.", label="tube at t_k" if k == 0 else None))
            ax.annotate(f"{t:g}s", (ghi[k, i], ghi[k, j]), fontsize=6, color="tab:blue")
        for name, run in runs.items():
            ax.plot(run.pos[:, i], run.pos[:, j], **_RUN_STYLE[name])
        ax.set_xlim(rl[i] - 0.1, ru[i] + 0.1)
        ax.set_ylim(rl[j] - 0.1, ru[j] + 0.1)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{_AXES[i]} [m]")
        ax.set_ylabel(f"{_AXES[j]} [m]")
        ax.set_title(title, fontsize=9)
    axes[0].legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=4, fontsize=7,
                   frameon=False)
    fig.savefig(path)


def _shield_defaults() -> dict[str, Any]:
    """The scalar keyword defaults of :class:`STTCBFShield` (what the runs use)."""
    import inspect

    params = inspect.signature(STTCBFShield.__init__).parameters.values()
    return {
        p.name: p.default
        for p in params
        if p.kind is p.KEYWORD_ONLY and isinstance(p.default, int | float | str | None)
        and p.name != "K"
    }


def _per_hold(x: FloatArray, n: int, fn: Callable[..., FloatArray]) -> FloatArray:
    """Reduce a physics-rate series (N, ...) over each hold of n steps."""
    k = x.shape[0] // n
    return fn(x[: k * n].reshape(k, n, *x.shape[1:]), axis=1)


def reproduce_uav(
    out_dir: str | Path,
    *,
    seed: int = 0,
    x0: Sequence[float] | None = None,
    random_policy: bool = True,
    tracking_duration: float = 20.0,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The multi-UAV payload case study on ``MultiUAVPayload-v0``; writes PNGs and ``uav.json``.

    Runs the min-norm STT-CBF controller (:class:`ZeroPolicy` under :class:`STTCBFShield`,
    K = I; HO-CBF row, relative degree 2) and, with ``random_policy``, a uniform random policy
    under the same shield, from the same seed (hence the same start). ``tracking_duration``
    (s; 0 skips it) is the length of each
    :func:`~sttcbf_gym.envs.multi_uav.measure_tracking` run (uniform commands, and commands
    changing by <= 0.5 m/s^2 per step). ``env_kwargs`` go to ``gym.make``.
    """
    if UAV_ENV_ID not in gym.registry:
        raise CaseUnavailableError(
            f"--case uav needs the Gymnasium environment {UAV_ENV_ID!r}, which is not "
            "registered (import sttcbf_gym does not provide it)"
        )
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kwargs = dict(env_kwargs or {})
    t0 = time.perf_counter()
    with quiet_stdout():
        env = gym.make(UAV_ENV_ID, **kwargs)
    make_s = time.perf_counter() - t0
    base = env.unwrapped
    try:
        spec: Spec = base.task_spec
        runs = _uav_runs(env, seed, x0, random_policy)
        summaries = {name: _uav_summary(r, spec, base) for name, r in runs.items()}
        tracking = _uav_tracking(tracking_duration, seed, kwargs)
        _plot_uav(out, base, runs)
        main_sum = summaries["stt_cbf_min_norm"]
        result: dict[str, Any] = {
            "case": "uav",
            "env_id": UAV_ENV_ID,
            "env_kwargs": kwargs,
            "seed": seed,
            "configuration": _uav_configuration(base),
            "shield": _uav_shield(base),
            "course": base.course.to_dict(),
            "spec": spec.to_dict(),
            "tube": {
                "certificate": base.tube.certificate.as_dict(),
                "synthesis_time_s": base.synthesis_time,
                "taken_from_cache": bool(base.tube_cached),
                "n_spans": base.tube.n_spans,
                "t_c": base.tube.t_c,
            },
            "make_s": make_s,
            "paper": _uav_paper(base),
            # the min-norm STT-CBF run (the paper's figure)
            **_uav_main_run(main_sum, tracking),
            "runs": summaries,
            "thrust_recording": "per physics step, from the env's controller.thrusts (wrapped "
            "on the controller instance; results unchanged)",
            "files": dict(UAV_FILES),
            "figures": _uav_figures(base, runs),
            "runtime_s": time.perf_counter() - t_start,
        }
    finally:
        env.close()
    safe = jsonio.to_jsonable(result)
    jsonio.write_json(out / UAV_FILES["json"], safe, indent=1)
    return safe


def _uav_runs(
    env: gym.Env, seed: int, x0: Sequence[float] | None, random_policy: bool
) -> dict[str, UAVRun]:
    """The min-norm STT-CBF run and, with ``random_policy``, a random policy's, same start."""
    from sttcbf_gym.controllers import RandomPolicy

    runs = {
        "stt_cbf_min_norm": run_uav_episode(
            env, ZeroPolicy(env.action_space), "stt_cbf_min_norm", seed=seed, x0=x0
        )
    }
    if random_policy:
        runs["random_under_shield"] = run_uav_episode(
            env, RandomPolicy(env.action_space, seed=seed), "random_under_shield",
            seed=seed, x0=x0,
        )  # fmt: skip
    return runs


def _uav_tracking(duration: float, seed: int, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The two :func:`~sttcbf_gym.envs.multi_uav.measure_tracking` runs (``{}`` if
    ``duration`` is 0)."""
    if duration <= 0:
        return {}
    from sttcbf_gym.envs.multi_uav import measure_tracking

    t0 = time.perf_counter()
    with quiet_stdout():
        track_kw = {k: v for k, v in env_kwargs.items() if k != "course"}
        uni = measure_tracking(duration, seed=seed, **track_kw)
        lim = measure_tracking(duration, seed=seed, max_change=0.5, **track_kw)
    return {
        "duration_s": duration,
        "uniform_commands": uni,
        "max_change_0.5_per_step": lim,
        "seconds": time.perf_counter() - t0,
        "note": "measure_tracking (free space, middle of the room): achieved minus "
        "commanded payload acceleration, m/s^2",
    }


def _uav_thrust_levels(base: Any) -> tuple[float, float]:
    """Hover thrust and maximum thrust of one UAV (N)."""
    params = base.params
    return float(params.total_mass * 9.81 / params.n_uavs), float(params.uav_thrust_max)


def _plot_uav(out: Path, base: Any, runs: dict[str, UAVRun]) -> None:
    """The four PNGs of :data:`UAV_FILES` into ``out``."""
    hover, t_max_uav = _uav_thrust_levels(base)
    room = (np.asarray(base.course.room_lower, dtype=np.float64),
            np.asarray(base.course.room_upper, dtype=np.float64))  # fmt: skip
    obstacles = [(np.asarray(lo), np.asarray(hi)) for lo, hi in base.obstacle_boxes]
    spec, tube = base.task_spec, base.tube
    _plot_uav_tubes(out / UAV_FILES["tubes"], tube, runs)
    _plot_uav_barrier_thrust(out / UAV_FILES["barrier_thrust"], runs, hover, t_max_uav)
    _plot_uav_3d(out / UAV_FILES["trajectory_3d"], spec, obstacles, room, runs)
    _plot_uav_views(out / UAV_FILES["trajectory_views"], tube, obstacles, room, runs)


def _uav_configuration(base: Any) -> dict[str, Any]:
    params = base.params
    hover, t_max_uav = _uav_thrust_levels(base)
    return {
        "n_uavs": base.n_uavs,
        "a_max_m_per_s2": base.a_max,
        "control_period_s": base.control_period,
        "physics_dt_s": base.physics_dt,
        "segment_time_s": base.segment_time,
        "disturbance_bound_w_bar": base.disturbance_bound,
        "barrier_parameters": {"a1": base.a1, "a2": base.a2},
        "total_mass_kg": params.total_mass,
        "hover_thrust_per_uav_N": hover,
        "max_thrust_per_uav_N": t_max_uav,
        "thrust_to_weight": params.thrust_to_weight,
    }


def _uav_shield(base: Any) -> dict[str, Any]:
    return {
        "class": "STTCBFShield",
        "K": "identity",
        "relative_degree": base.relative_degree,
        "parameters": _shield_defaults(),
        "note": "ZeroPolicy under the shield = the paper's min-norm controller "
        "(HO-CBF row, eq. (8) with the relative-degree-2 constraint)",
    }


def _uav_paper(base: Any) -> dict[str, Any]:
    """What the paper gives for this case, and whether the run used its timing."""
    return {
        "segment_time_s": PAPER_UAV_SEGMENT_TIME,
        "paper_timing": bool(base.segment_time == PAPER_UAV_SEGMENT_TIME),
        "simulator": "Gazebo",
        "note": "the paper gives figures only (no numbers) for this case; its "
        "parameters, number of UAVs and waypoints are not public "
        "(docs/theory.md section 9)",
    }


def _uav_main_run(main_sum: dict[str, Any], tracking: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``uav.json`` that report the min-norm STT-CBF run."""
    return {
        "reach_times_s": main_sum["reach_times_s"],
        "prescribed_times_s": main_sum["prescribed_times_s"],
        "min_b": main_sum["min_b"],
        "success": main_sum["success"],
        "violations": main_sum["violations"],
        "thrust_per_uav": main_sum["thrust_per_uav"],
        "tracking_error": {
            "episode_min_norm": main_sum["tracking_error_m_per_s2"],
            "measure_tracking": tracking,
        },
        "shield_stats": main_sum["shield_stats"],
        "spec_met": bool(main_sum["success"] and main_sum["spec_check_dense"]["met"]
                         and main_sum["min_b"] >= 0.0),
    }  # fmt: skip


def _uav_figures(base: Any, runs: dict[str, UAVRun]) -> dict[str, Any]:
    """The series behind the figures: the tube at the control instants and, per run, the
    control-rate records with per-hold minima of b and per-hold thrust."""
    tube: Tube = base.tube
    ts = np.linspace(0.0, tube.t_c, round(tube.t_c / base.control_period) + 1)
    glo, ghi = tube.gamma(ts)
    n_sub = runs["stt_cbf_min_norm"].n_substeps
    fig_runs: dict[str, Any] = {}
    for name, r in runs.items():
        thr = r.uav_thrust
        fig_runs[name] = {
            "t": _round_series(r.ctrl_times),
            "p": _round_series(r.ctrl_pos),
            "b": _round_series(r.ctrl_b),
            "min_b_per_hold": _round_series(_per_hold(r.b[:-1], n_sub, np.min)),
            "step_t": _round_series(r.step_times),
            "u": _round_series(r.inputs),
            "policy_action": _round_series(r.actions),
            "thrust_mean_per_hold_N": _round_series(_per_hold(thr, n_sub, np.mean), 4),
            "thrust_max_per_hold_N": _round_series(_per_hold(thr, n_sub, np.max), 4),
        }
    return {
        "tubes": {"t": _round_series(ts), "gamma_lower": _round_series(glo),
                  "gamma_upper": _round_series(ghi)},
        "runs": fig_runs,
    }  # fmt: skip


CASES: dict[str, Callable[..., dict[str, Any]]] = {"robot": reproduce_robot, "uav": reproduce_uav}


def reproduce(case: str, out_dir: str | Path, **kwargs: Any) -> dict[str, Any]:
    """Run one case study by name (``robot`` or ``uav``)."""
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; choose one of {sorted(CASES)}")
    return CASES[case](out_dir, **kwargs)


def _summary_view(result: dict[str, Any]) -> dict[str, Any]:
    """The result without the bulky figure data and tube coefficients (what ``main`` prints)."""
    out = {k: v for k, v in result.items() if k not in ("figures", "spec")}
    if "tubes" in out:
        out["tubes"] = {n: {k: v for k, v in t.items() if k != "tube"}
                        for n, t in out["tubes"].items()}
    return out


#: options of one case only, with their defaults (given for the other case: an error)
_CASE_OPTIONS: dict[str, dict[str, Any]] = {
    "robot": {"disturbance": "default", "quick": False, "figure_start": FIGURE_START},
    "uav": {"no_random": False, "tracking_duration": 20.0, "paper_timing": False},
}  # fmt: skip


def _parser() -> Any:
    from sttcbf_gym.cli import ArgumentParser

    parser = ArgumentParser(
        prog="reproduce_paper.py",
        description="Reproduce the STT-CBF paper's case studies. The case's files are written "
        "into a temporary folder beside --out and replace their namesakes in --out only when "
        "the run succeeded; other files in --out (e.g. the other case's) stay.",
    )
    parser.add_argument("--case", choices=sorted(CASES), default="robot")
    parser.add_argument("--out", default="out/paper", help="output directory (default out/paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--disturbance", choices=("default", "zero"), default=None,
                        help="robot: the shield run's disturbance (default: default)")
    parser.add_argument("--quick", action="store_true", default=None,
                        help="robot: 10 ms step and two starts only (a smoke run)")
    parser.add_argument("--figure-start", default=None,
                        help=f"robot: the start the figures show (default {FIGURE_START!r})")
    parser.add_argument("--no-random", action="store_true", default=None,
                        help="uav: skip the random policy under the shield")
    parser.add_argument("--tracking-duration", type=float, default=None,
                        help="uav: seconds of each measure_tracking run (0: skip; default 20)")
    parser.add_argument("--paper-timing", action="store_true", default=None,
                        help=f"uav: waypoints {PAPER_UAV_SEGMENT_TIME:g} s apart as in the "
                        "paper (default: the env's 7 s)")
    return parser


def _check_args(args: Any) -> None:
    """Fill the case's defaults; UsageError for an option of the other case or a bad value."""
    from sttcbf_gym.cli import UsageError

    for case, options in _CASE_OPTIONS.items():
        for key, default in options.items():
            if getattr(args, key) is None:
                setattr(args, key, default)
            elif case != args.case:
                raise UsageError(
                    f"--{key.replace('_', '-')} applies to --case {case} only, not "
                    f"--case {args.case}"
                )
    if args.case == "uav" and UAV_ENV_ID not in gym.registry:
        raise UsageError(
            f"--case uav needs the Gymnasium environment {UAV_ENV_ID!r}, which is not registered"
        )
    if not (math.isfinite(args.tracking_duration) and args.tracking_duration >= 0.0):
        raise UsageError(f"--tracking-duration must be >= 0 s, got {args.tracking_duration}")
    labels = [label for label, _ in table_starts()]
    if args.figure_start not in labels:
        raise UsageError(f"--figure-start must be one of {labels}, got {args.figure_start!r}")


def main(argv: Sequence[str] | None = None) -> int:
    """``scripts/reproduce_paper.py``: run one case study, print its summary JSON."""
    from sttcbf_gym.cli import UsageError, staged_output

    args = _parser().parse_args(argv)
    _check_args(args)
    with staged_output(args.out, merge=True) as stage:
        try:
            if args.case == "robot":
                result = reproduce_robot(stage, seed=args.seed, disturbance=args.disturbance,
                                         quick=args.quick, figure_start=args.figure_start)
            else:
                kwargs = {"segment_time": PAPER_UAV_SEGMENT_TIME} if args.paper_timing else None
                result = reproduce_uav(stage, seed=args.seed, random_policy=not args.no_random,
                                       tracking_duration=args.tracking_duration,
                                       env_kwargs=kwargs)
        except CaseUnavailableError as exc:
            raise UsageError(str(exc)) from exc
    print(jsonio.dumps(_summary_view(result), indent=1))
    return 0
