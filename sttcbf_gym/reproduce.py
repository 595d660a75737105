"""Reproduce the STT-CBF paper's case-study figures (the logic of ``scripts/reproduce_paper.py``).

``python scripts/reproduce_paper.py --case robot --out DIR`` runs the mobile-robot case study
(paper, Sec. 5.1) on the default task of ``OmniRobotPTRAS-v0`` and writes, into DIR:

* ``robot_tubes.png``       - gamma_lower, gamma_upper of x1 and x2 over [0, t_c] with the
  trajectory x_i(t) of the min-norm STT-CBF controller inside (paper, Fig. "STTs");
* ``robot_barrier.png``     - b(t, x(t)) along the (densely sampled) trajectory;
* ``robot_trajectory.png``  - the plane: X, the unsafe boxes U (red), S, T, tube
  cross-sections at a few instants and the trajectories;
* ``robot_superlevel.png``  - the 0-superlevel set C(t) of b(t, .) at one instant
  (a1 = a2 = 2) inside the tube box: C(t) is a strict subset of the box (REFERENCE.md 1a);
* ``robot_effort.png``      - ||(v1, v2)|| over time of the STT baseline controller
  (REFERENCE.md 2) and of the min-norm STT-CBF controller, on the same tube, with suprema;
* ``robot.json``            - the summary numbers and the figures' data.

Controllers
-----------
* STT-CBF: :class:`~sttcbf_gym.controllers.ZeroPolicy` under
  :class:`~sttcbf_gym.shields.STTCBFShield` with K = I (the paper's min-norm controller, eq. (7)),
  on ``gym.make("OmniRobotPTRAS-v0", stay_until_tc=True)`` so that the episode runs to t_c.
* STT baseline: :class:`~sttcbf_gym.controllers.STTBaselinePolicy` (u = -k g^+ Xi eps, k = 1).
  It ignores input bounds and is a continuous-time law, so it runs on a second
  :class:`~sttcbf_gym.envs.omni_robot.OmniRobotPTRASEnv` with wide input bounds
  (``v_max = 1000``) and a fine control period (1 ms by default), stepped by that env's own
  integrator. The environment's tube depends on ``v_max`` and the control period (through its
  rate bound), and the environment takes no ``tube=`` argument, so the baseline reads the
  STT-CBF run's tube through :class:`_TubeView` (a read-only view of the second env whose
  ``tube`` is the first env's); nothing inside either env is modified. Both runs use the same
  x0, theta0 and seed, hence the same disturbance realization (checked and reported).

``python scripts/reproduce_paper.py --case uav --out DIR`` runs the multi-UAV payload case
study (paper, Sec. 5.2, figure "STTs, barrier function and thrust, controlled trajectory") on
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
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

import sttcbf_gym  # noqa: F401 - registers the environments
from sttcbf_gym.barrier import STTBarrier, barrier_of_error, inner_box_radius
from sttcbf_gym.controllers import STTBaselinePolicy, ZeroPolicy
from sttcbf_gym.envs.omni_robot import OmniRobotPTRASEnv
from sttcbf_gym.quiet import quiet_stdout
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube

__all__ = [
    "PAPER_ROBOT",
    "CaseUnavailableError",
    "ControllerRun",
    "UAVRun",
    "main",
    "quiet_stdout",
    "reproduce",
    "reproduce_robot",
    "reproduce_uav",
    "run_stt_baseline",
    "run_stt_cbf",
    "run_uav_episode",
]

FloatArray = NDArray[np.float64]

ROBOT_ENV_ID = "OmniRobotPTRAS-v0"
UAV_ENV_ID = "MultiUAVPayload-v0"

#: the paper's mobile-robot numbers (sup of ||u||, m/s)
PAPER_ROBOT: dict[str, float] = {"sup_effort_stt": 13.0211, "sup_effort_stt_cbf": 0.7880}
#: target of the issue: STT-CBF's sup effort at least this many times below the baseline's
EFFORT_RATIO_TARGET = 10.0
#: second start shown in the effort figure (off the tube centre, where the baseline's
#: initial transient dominates its effort)
OFF_CENTRE_X0: tuple[float, float] = (0.15, 0.15)
#: starts of the x0 sweep (fractions of S's extent along each axis)
SWEEP_FRACTIONS: tuple[tuple[float, float], ...] = (
    (0.5, 0.5),
    (0.3, 0.3),
    (0.15, 0.15),
    (0.85, 0.15),
    (0.15, 0.85),
    (0.85, 0.85),
)


class CaseUnavailableError(RuntimeError):
    """The environment a case study needs is not registered with Gymnasium."""


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _json_safe(obj: Any) -> Any:
    """Replace numpy types by Python ones and non-finite floats by ``None`` (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer | int):
        return int(obj)
    if isinstance(obj, np.floating | float):
        return _finite(float(obj))
    return obj


def _round_series(x: ArrayLike, digits: int = 6) -> list[Any]:
    arr = np.asarray(x, dtype=np.float64)
    return np.round(arr, digits).tolist()


class _TubeView:
    """Read-only view of an environment whose ``tube`` is replaced by another one.

    Everything except ``tube`` (and ``unwrapped``, the view itself) is read from the wrapped
    environment, so a policy built on the view uses that env's state, dynamics and input maps
    with the given tube. The environment itself is not modified.
    """

    def __init__(self, env: gym.Env, tube: Tube) -> None:
        self._env = env.unwrapped
        self.tube = tube

    @property
    def unwrapped(self) -> _TubeView:
        return self

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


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
# the two controllers on the robot
# --------------------------------------------------------------------------------------------
@dataclass
class ControllerRun:
    """One closed-loop run: per-step inputs and a dense trajectory."""

    name: str
    control_period: float
    step_times: FloatArray  # (K,) start of each control period
    inputs: FloatArray  # (K, 3) physical input (v1, v2, omega) held on each period
    times: FloatArray  # (N,) dense sample times
    states: FloatArray  # (N, 3) dense states (x1, x2, theta)
    b: FloatArray  # (N,) b(t, x(t)) on the dense samples (the run's tube)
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
        e = self.effort
        return float(e.max()) if e.size else math.nan


def run_stt_cbf(
    x0: Sequence[float],
    theta0: float = 0.0,
    *,
    seed: int = 0,
    disturbance_bound: float | None = None,
    n_sub: int = 10,
    backend: str = "fast",
) -> tuple[ControllerRun, gym.Env]:
    """Min-norm STT-CBF (ZeroPolicy under STTCBFShield, K = I) on the default robot task.

    Returns the run and the (closed-over) gym env, whose ``unwrapped.tube`` is the tube used.
    """
    kwargs: dict[str, Any] = {"stay_until_tc": True}
    if disturbance_bound is not None:
        kwargs["disturbance_bound"] = disturbance_bound
    env = gym.make(ROBOT_ENV_ID, **kwargs)
    shield = STTCBFShield(env, K=np.eye(3), backend=backend)
    policy = ZeroPolicy(env.action_space)  # type: ignore[arg-type]
    obs, info = shield.reset(seed=seed, options={"x0": list(x0), "theta0": theta0})
    base = env.unwrapped
    tube: Tube = base.tube
    barrier = STTBarrier(tube, base.a1, base.a2)
    times: list[float] = [0.0]
    states: list[FloatArray] = [base.state]
    step_times: list[float] = []
    inputs: list[FloatArray] = []
    done = False
    while not done:
        t0 = float(base.t)
        obs, _, terminated, truncated, info = shield.step(policy(obs))
        decision = shield.last_decision
        assert decision is not None
        step_times.append(t0)
        inputs.append(np.asarray(decision.u_executed, dtype=np.float64).copy())
        ts, xs = base.trajectory(n_sub)
        times.extend(ts[1:].tolist())
        states.extend(xs[1:])
        done = bool(terminated or truncated)
    t_arr, x_arr = np.asarray(times), np.asarray(states)
    b = np.asarray(barrier.value(t_arr, x_arr[:, :2]), dtype=np.float64)
    run = ControllerRun(
        name="STT-CBF (min-norm, K = I)",
        control_period=float(base.control_period),
        step_times=np.asarray(step_times),
        inputs=np.asarray(inputs),
        times=t_arr,
        states=x_arr,
        b=b,
        env_success=bool(info["is_success"]),
        env_reach_time=info["spec"]["reach_time"],
        extra={
            "tube_resynthesized_at_reset": bool(base.tube_resynthesized),
            "shield_stats": dict(shield.stats),
            "env_violation": info["spec"]["violation"],
        },
    )
    return run, env


def run_stt_baseline(
    tube: Tube,
    x0: Sequence[float],
    theta0: float = 0.0,
    *,
    seed: int = 0,
    disturbance_bound: float | None = None,
    control_period: float = 1e-3,
    v_max: float = 1000.0,
    omega_max: float = 1.5,
    k: float = 1.0,
) -> tuple[ControllerRun, OmniRobotPTRASEnv]:
    """The STT baseline (REFERENCE.md 2) on ``tube``, integrated by the robot env's own step.

    The env has input bounds ``v_max``/``omega_max`` wide enough for the baseline and the
    given control period; the policy reads ``tube`` (not the env's own) through a view.
    A failure (|e_i| >= 1, or an input beyond the bounds) ends the run and is reported.
    """
    kwargs: dict[str, Any] = {
        "spec": tube.spec,
        "control_period": control_period,
        "v_max": v_max,
        "omega_max": omega_max,
        "stay_until_tc": True,
    }
    if disturbance_bound is not None:
        kwargs["disturbance_bound"] = disturbance_bound
    env = OmniRobotPTRASEnv(**kwargs)
    env.reset(seed=seed, options={"x0": list(x0), "theta0": theta0})
    view = _TubeView(env, tube)
    policy = STTBaselinePolicy(view, k=k)  # type: ignore[arg-type]
    barrier = STTBarrier(tube, env.a1, env.a2)
    times: list[float] = [0.0]
    states: list[FloatArray] = [env.state]
    step_times: list[float] = []
    inputs: list[FloatArray] = []
    failure: str | None = None
    info: dict[str, Any] = {"is_success": False, "spec": {"reach_time": None, "violation": None}}
    done = False
    while not done:
        t0 = float(env.t)
        try:
            u = policy.input()
            _, _, terminated, truncated, info = env.step(env.input_to_action(u))
        except ValueError as exc:  # |e| >= 1, or the input left the (wide) bounds
            failure = f"t = {t0:.4f} s: {exc}"
            break
        step_times.append(t0)
        inputs.append(np.asarray(u, dtype=np.float64).copy())
        times.append(float(env.t))
        states.append(env.state)
        done = bool(terminated or truncated)
    t_arr, x_arr = np.asarray(times), np.asarray(states)
    b = np.asarray(barrier.value(t_arr, x_arr[:, :2]), dtype=np.float64)
    e = np.asarray(barrier.error(t_arr, x_arr[:, :2]), dtype=np.float64)
    run = ControllerRun(
        name=f"STT baseline (k = {k})",
        control_period=float(env.control_period),
        step_times=np.asarray(step_times),
        inputs=np.asarray(inputs).reshape(-1, 3),
        times=t_arr,
        states=x_arr,
        b=b,
        env_success=None if failure else bool(info["is_success"]),
        env_reach_time=None if failure else info["spec"]["reach_time"],
        failure=failure,
        extra={
            "max_abs_e": float(np.abs(e).max()),
            "v_max": v_max,
            "omega_max": omega_max,
            "env_violation": None if failure else info["spec"]["violation"],
        },
    )
    return run, env


def _same_disturbance(env_a: gym.Env, env_b: OmniRobotPTRASEnv, t_c: float) -> bool:
    ts = np.linspace(0.0, t_c, 101)
    wa = env_a.unwrapped.disturbance(ts)
    wb = env_b.disturbance(ts)
    return bool(np.array_equal(wa, wb))


def _comparison(
    x0: Sequence[float],
    theta0: float,
    seed: int,
    disturbance_bound: float | None,
    baseline_dt: float,
    n_sub: int = 10,
) -> dict[str, Any]:
    """Run both controllers from the same start on the same tube."""
    cbf, env = run_stt_cbf(x0, theta0, seed=seed, disturbance_bound=disturbance_bound, n_sub=n_sub)
    tube: Tube = env.unwrapped.tube
    base, benv = run_stt_baseline(
        tube, x0, theta0, seed=seed, disturbance_bound=disturbance_bound, control_period=baseline_dt
    )
    ratio = base.sup_effort / cbf.sup_effort if cbf.sup_effort > 0 else math.inf
    out = {
        "x0": list(map(float, x0)),
        "theta0": float(theta0),
        "cbf": cbf,
        "baseline": base,
        "tube": tube,
        "env": env,
        "same_disturbance": _same_disturbance(env, benv, tube.t_c),
        "ratio": ratio,
    }
    env.close()
    benv.close()
    return out


def _run_summary(run: ControllerRun, spec: Spec) -> dict[str, Any]:
    check = _spec_check(spec, run.times, run.states[:, :2])
    return {
        "controller": run.name,
        "control_period_s": run.control_period,
        "sup_effort_m_per_s": run.sup_effort,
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
# figures (matplotlib, Agg canvas; no global pyplot state)
# --------------------------------------------------------------------------------------------
def _figure(figsize: tuple[float, float]) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _plot_tubes(path: Path, tube: Tube, run: ControllerRun) -> None:
    ts = np.linspace(0.0, tube.t_c, 801)
    lo, hi = tube.gamma(ts)
    fig = _figure((7.0, 5.5))
    axes = fig.subplots(2, 1, sharex=True)
    spec = tube.spec
    for i, ax in enumerate(axes):
        ax.fill_between(ts, lo[:, i], hi[:, i], color="tab:blue", alpha=0.15, label="STT")
        k = i + 1
        ax.plot(ts, lo[:, i], color="tab:blue", lw=1.2, label=rf"$\gamma_{{L,{k}}}$")
        ax.plot(ts, hi[:, i], color="tab:blue", lw=1.2, ls="--", label=rf"$\gamma_{{U,{k}}}$")
        ax.plot(run.times, run.states[:, i], color="black", lw=1.4, label=rf"$x_{k}(t)$")
        for w, col in ((spec.windows[0], "tab:green"), (spec.windows[-1], "tab:green")):
            ax.plot([w.t_start, w.t_end], [w.box.lower[i]] * 2, color=col, lw=4, alpha=0.7)
            ax.plot([w.t_start, w.t_end], [w.box.upper[i]] * 2, color=col, lw=4, alpha=0.7)
        ax.set_ylabel(f"x{i + 1} [m]")
        ax.set_ylim(spec.X.lower[i] - 0.2, spec.X.upper[i] + 0.2)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_title("Spatiotemporal tubes and the min-norm STT-CBF trajectory")
    axes[-1].set_xlabel("t [s]")
    fig.savefig(path)


def _plot_barrier(path: Path, run: ControllerRun) -> None:
    fig = _figure((7.0, 3.5))
    ax = fig.subplots()
    ax.plot(run.times, run.b, color="tab:purple", lw=1.4, label=r"$b(t, x(t))$")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("b")
    ax.set_title(f"Barrier along the STT-CBF trajectory (min b = {run.b.min():.4f} > 0)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(path)


def _plot_plane(
    path: Path, tube: Tube, run: ControllerRun, baseline: ControllerRun, instants: FloatArray
) -> None:
    from matplotlib.patches import Rectangle

    spec = tube.spec
    fig = _figure((6.0, 6.0))
    ax = fig.subplots()
    X = spec.X
    ax.add_patch(Rectangle(tuple(X.lower), *X.size, fill=False, ec="black", lw=1.5))
    for j, u in enumerate(spec.unsafe):
        b = u.at(0.0)
        ax.add_patch(
            Rectangle(tuple(b.lower), *b.size, fc="tab:red", alpha=0.6, ec="darkred",
                      label="U" if j == 0 else None)
        )
    for box, name in ((spec.initial_set, "S"), (spec.target_set, "T")):
        ax.add_patch(Rectangle(tuple(box.lower), *box.size, fc="tab:green", alpha=0.3, ec="green"))
        ax.text(*box.center, name, ha="center", va="center", fontsize=13, color="darkgreen")
    lo, hi = tube.gamma(instants)
    for k, t in enumerate(instants):
        ax.add_patch(
            Rectangle((lo[k, 0], lo[k, 1]), hi[k, 0] - lo[k, 0], hi[k, 1] - lo[k, 1], fill=False,
                      ec="tab:blue", lw=1.0, ls="--", label="tube at t_k" if k == 0 else None)
        )
        ax.annotate(f"{t:g}s", (hi[k, 0], hi[k, 1]), fontsize=7, color="tab:blue")
    ax.plot(run.states[:, 0], run.states[:, 1], color="black", lw=1.6, label="STT-CBF")
    ax.plot(baseline.states[:, 0], baseline.states[:, 1], color="tab:orange", lw=1.0, ls=":",
            label="STT baseline")
    ax.set_xlim(X.lower[0] - 0.2, X.upper[0] + 0.2)
    ax.set_ylim(X.lower[1] - 0.2, X.upper[1] + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x1 [m]")
    ax.set_ylabel("x2 [m]")
    ax.set_title("Controlled trajectory (mobile robot)")
    ax.legend(loc="upper left", fontsize=8)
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
        "t": t,
        "a1": a1,
        "a2": a2,
        "box_lower": lo,
        "box_upper": hi,
        "grid_x1": g1,
        "grid_x2": g2,
        "b": b,
        "max_b": 1.0 - math.log(tube.n) / a1,
        "area_fraction_of_box": float(inside.mean()),
        "max_abs_e_in_C": float(np.abs(E[inside]).max()) if inside.any() else None,
        "inner_cube_radius": inner_box_radius(a1, a2, tube.n, 0.0),
        "strict_subset": bool(inside.mean() < 1.0 and not inside[0, 0] and not inside[-1, -1]),
    }


def _squarest_instant(tube: Tube) -> float:
    """An instant in [0.1 t_c, 0.9 t_c] where the tube box is closest to a square."""
    ts = np.linspace(0.1 * tube.t_c, 0.9 * tube.t_c, 81)
    lo, hi = tube.gamma(ts)
    w = hi - lo
    return float(np.round(ts[int(np.argmin(np.abs(np.log(w[:, 0] / w[:, 1]))))], 3))


def _plot_superlevel(path: Path, d: dict[str, Any]) -> None:
    from matplotlib.patches import Rectangle

    fig = _figure((5.5, 5.0))
    ax = fig.subplots()
    g1, g2, b = d["grid_x1"], d["grid_x2"], d["b"]
    cs = ax.contourf(g1, g2, b, levels=np.linspace(0.0, d["max_b"], 12), cmap="viridis")
    ax.contour(g1, g2, b, levels=[0.0], colors="black", linewidths=1.8)
    lo, hi = d["box_lower"], d["box_upper"]
    ax.add_patch(Rectangle(tuple(lo), *(hi - lo), fill=False, ec="tab:red", lw=1.5, ls="--"))
    c, r = 0.5 * (hi + lo), 0.5 * (hi - lo)
    rho = d["inner_cube_radius"]
    ax.add_patch(Rectangle(tuple(c - rho * r), *(2 * rho * r), fill=False, ec="white", lw=1.0,
                           ls=":"))
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color="black", lw=1.8, label="boundary of C(t) (b = 0)"),
        Line2D([], [], color="tab:red", lw=1.5, ls="--", label="tube box"),
        Line2D([], [], color="gray", lw=1.0, ls=":", label=f"cube |e_i| <= {rho:.3f} inside C(t)"),
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=7,
              ncol=2, frameon=False)
    fig.colorbar(cs, ax=ax, label="b(t, x) >= 0")
    ax.set_aspect("equal")
    ax.set_xlabel("x1 [m]")
    ax.set_ylabel("x2 [m]")
    ax.set_title(
        f"C(t) at t = {d['t']:g} s, a1 = a2 = {d['a1']:g}: {100 * d['area_fraction_of_box']:.1f}% "
        "of the tube box",
        fontsize=9,
    )
    fig.savefig(path)


def _plot_effort(path: Path, comparisons: Sequence[dict[str, Any]]) -> None:
    fig = _figure((7.0, 3.2 * len(comparisons)))
    axes = np.atleast_1d(fig.subplots(len(comparisons), 1, sharex=True))
    for ax, cmp_ in zip(axes, comparisons):  # noqa: B905
        base, cbf = cmp_["baseline"], cmp_["cbf"]
        ax.step(base.step_times, base.effort, where="post", color="tab:orange", lw=1.2,
                label=f"STT baseline, sup = {base.sup_effort:.4f} m/s")
        ax.step(cbf.step_times, cbf.effort, where="post", color="black", lw=1.4,
                label=f"STT-CBF (min-norm), sup = {cbf.sup_effort:.4f} m/s")
        ax.set_yscale("log")
        ax.set_ylabel("||u(t)|| [m/s]")
        ax.set_title(
            f"x0 = ({cmp_['x0'][0]:g}, {cmp_['x0'][1]:g}), theta0 = {cmp_['theta0']:g}: "
            f"ratio {cmp_['ratio']:.2f}",
            fontsize=9,
        )
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.savefig(path)


# --------------------------------------------------------------------------------------------
# the cases
# --------------------------------------------------------------------------------------------
def reproduce_robot(
    out_dir: str | Path,
    *,
    x0: Sequence[float] | None = None,
    theta0: float = 0.0,
    seed: int = 0,
    disturbance: str = "default",
    baseline_dt: float = 1e-3,
    superlevel_time: float | None = None,
    sweep: bool = True,
) -> dict[str, Any]:
    """The mobile-robot case study on the default task; writes the PNGs and ``robot.json``."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if disturbance not in ("default", "zero"):
        raise ValueError(f"disturbance must be 'default' or 'zero', got {disturbance!r}")
    w = None if disturbance == "default" else 0.0
    probe = OmniRobotPTRASEnv() if w is None else OmniRobotPTRASEnv(disturbance_bound=w)
    spec: Spec = probe.task_spec
    S = spec.initial_set
    w_bar = float(probe.w_bar)
    probe.close()
    x0_main = np.asarray(S.center if x0 is None else x0, dtype=np.float64)

    main_cmp = _comparison(x0_main, theta0, seed, w, baseline_dt)
    off = np.asarray(OFF_CENTRE_X0, dtype=np.float64)
    show = [main_cmp]
    if not np.allclose(off, x0_main):
        show.append(_comparison(off, theta0, seed, w, baseline_dt))
    cbf, base, tube = main_cmp["cbf"], main_cmp["baseline"], main_cmp["tube"]
    a1, a2 = float(main_cmp["env"].unwrapped.a1), float(main_cmp["env"].unwrapped.a2)

    # the baseline at the shielded env's own control period (ZOH), for reference
    coarse, _ = run_stt_baseline(
        tube, x0_main, theta0, seed=seed, disturbance_bound=w, control_period=cbf.control_period
    )

    sweep_rows: list[dict[str, Any]] = []
    if sweep:
        for fx in SWEEP_FRACTIONS:
            p = S.lower + np.asarray(fx) * S.size
            known = [c for c in show if np.allclose(c["x0"], p)]
            c = known[0] if known else _comparison(p, theta0, seed, w, baseline_dt)
            sweep_rows.append(
                {
                    "x0": p,
                    "e0": STTBarrier(c["tube"], a1, a2).error(0.0, p),
                    "tube_resynthesized": c["cbf"].extra["tube_resynthesized_at_reset"],
                    "sup_effort_stt_cbf": c["cbf"].sup_effort,
                    "sup_effort_stt_baseline": c["baseline"].sup_effort,
                    "ratio": c["ratio"],
                    "ratio_target_met": c["ratio"] >= EFFORT_RATIO_TARGET,
                    "stt_cbf_min_b": float(c["cbf"].b.min()),
                    "stt_cbf_spec_met": _run_summary(c["cbf"], spec)["spec_met"],
                    "baseline_spec_met": _run_summary(c["baseline"], spec)["spec_met"],
                    "baseline_failure": c["baseline"].failure,
                }
            )

    t_sl = _squarest_instant(tube) if superlevel_time is None else float(superlevel_time)
    sl = _superlevel_data(tube, t_sl, a1, a2, n_grid=301)
    instants = np.linspace(0.0, tube.t_c, 9)

    files = {
        "tubes": "robot_tubes.png",
        "barrier": "robot_barrier.png",
        "trajectory": "robot_trajectory.png",
        "superlevel_set": "robot_superlevel.png",
        "control_effort": "robot_effort.png",
        "json": "robot.json",
    }
    _plot_tubes(out / files["tubes"], tube, cbf)
    _plot_barrier(out / files["barrier"], cbf)
    _plot_plane(out / files["trajectory"], tube, cbf, base, instants)
    _plot_superlevel(out / files["superlevel_set"], sl)
    _plot_effort(out / files["control_effort"], show)

    cbf_sum = _run_summary(cbf, spec)
    base_sum = _run_summary(base, spec)
    ratio = main_cmp["ratio"]
    ts = np.linspace(0.0, tube.t_c, 401)
    glo, ghi = tube.gamma(ts)
    # the baseline's series are stored every `stride` steps (its suprema use every step)
    stride = max(1, round(0.01 / base.control_period))
    result: dict[str, Any] = {
        "case": "robot",
        "env_id": ROBOT_ENV_ID,
        "spec": spec.to_dict(),
        "x0": x0_main,
        "theta0": theta0,
        "seed": seed,
        "disturbance": {
            "setting": disturbance,
            "w_bar": w_bar,
            "note": "env default: smooth bounded w(t) drawn at reset from the seed; both "
            "controllers see the same realization"
            if disturbance == "default"
            else "no disturbance",
            "same_realization_both_runs": main_cmp["same_disturbance"],
        },
        "barrier_parameters": {"a1": a1, "a2": a2},
        "tube": {
            "certificate": tube.certificate.as_dict(),
            "max_rate": tube.max_rate,
            "n_spans": tube.n_spans,
            "resynthesized_for_x0": cbf.extra["tube_resynthesized_at_reset"],
            "note": "the same Tube object drives both controllers",
        },
        "stt_cbf": cbf_sum,
        "stt_baseline": base_sum,
        "stt_baseline_at_env_control_period": {
            "control_period_s": coarse.control_period,
            "failure": coarse.failure,
            "sup_effort_m_per_s": coarse.sup_effort if coarse.effort.size else None,
            "spec_met": _run_summary(coarse, spec)["spec_met"] if not coarse.failure else False,
        },
        "effort": {
            "sup_stt_baseline_m_per_s": base.sup_effort,
            "sup_stt_cbf_m_per_s": cbf.sup_effort,
            "ratio_baseline_over_cbf": ratio,
            "target_ratio": EFFORT_RATIO_TARGET,
            "target_met": bool(ratio >= EFFORT_RATIO_TARGET),
            "paper": {**PAPER_ROBOT, "ratio": PAPER_ROBOT["sup_effort_stt"]
                      / PAPER_ROBOT["sup_effort_stt_cbf"]},
            "shown_starts": [
                {
                    "x0": c["x0"],
                    "sup_stt_baseline_m_per_s": c["baseline"].sup_effort,
                    "sup_stt_cbf_m_per_s": c["cbf"].sup_effort,
                    "ratio": c["ratio"],
                    "target_met": bool(c["ratio"] >= EFFORT_RATIO_TARGET),
                }
                for c in show
            ],
            "x0_sweep": sweep_rows,
        },
        "min_b": cbf_sum["min_b"],
        "reach_time_s": cbf_sum["env_reach_time_s"],
        "spec_met": cbf_sum["spec_met"],
        "superlevel_set": {k: v for k, v in sl.items() if k not in ("grid_x1", "grid_x2", "b")},
        "files": files,
        "figures": {
            "tubes": {
                "t": _round_series(ts),
                "gamma_lower": _round_series(glo),
                "gamma_upper": _round_series(ghi),
            },
            "stt_cbf": {
                "t": _round_series(cbf.times),
                "x": _round_series(cbf.states),
                "b": _round_series(cbf.b),
                "step_t": _round_series(cbf.step_times),
                "u": _round_series(cbf.inputs),
                "effort": _round_series(cbf.effort),
            },
            "stt_baseline": {
                "stride": stride,
                "t": _round_series(base.times[::stride]),
                "x": _round_series(base.states[::stride]),
                "b": _round_series(base.b[::stride]),
                "step_t": _round_series(base.step_times[::stride]),
                "effort": _round_series(base.effort[::stride]),
            },
            "trajectory_plane": {"tube_instants": _round_series(instants)},
        },
        "runtime_s": time.perf_counter() - t_start,
    }
    safe = _json_safe(result)
    (out / files["json"]).write_text(json.dumps(safe, indent=1, allow_nan=False))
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
        ctrl_t, ctrl_p = [0.0], [base.payload_position]
        ctrl_b = [float(info["spec"]["b"])]
        tilts = [base.uav_tilts()]
        step_t: list[float] = []
        acts: list[FloatArray] = []
        inputs: list[FloatArray] = []
        violations: list[dict[str, Any]] = []
        statuses: dict[str, int] = {}
        step_status: list[str] = []
        step_verified: list[bool] = []
        cost = 0.0
        done = False
        while not done:
            t0 = float(base.t)
            action = np.asarray(policy(obs), dtype=np.float64)
            obs, _, terminated, truncated, info = shield.step(action)
            d = shield.last_decision
            assert d is not None
            step_t.append(t0)
            acts.append(action)
            inputs.append(np.asarray(d.u_executed, dtype=np.float64).copy())
            statuses[d.status] = statuses.get(d.status, 0) + 1
            step_status.append(d.status)
            step_verified.append(bool(d.verified))
            ctrl_t.append(float(base.t))
            ctrl_p.append(base.payload_position)
            ctrl_b.append(float(info["spec"]["b"]))
            tilts.append(base.uav_tilts())
            cost += float(info["cost"])
            if info["spec"]["violation"] is not None:
                violations.append({"t": float(base.t), "reason": info["spec"]["violation"]})
            done = bool(terminated or truncated)
        wall = time.perf_counter() - t_start
        pos = np.array([*rec.pos, tuple(base.payload_position)], dtype=np.float64)
        vel = np.array([*rec.vel, tuple(base.payload_velocity)], dtype=np.float64)
        thr = np.asarray(rec.thrusts, dtype=np.float64)
    finally:
        rec.detach()
    n_sub = int(base.n_substeps)
    if thr.shape[0] != len(step_t) * n_sub:
        raise RuntimeError(
            f"recorded {thr.shape[0]} physics steps for {len(step_t)} control steps of {n_sub}"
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
        step_times=np.asarray(step_t),
        actions=np.asarray(acts).reshape(-1, 3),
        inputs=np.asarray(inputs).reshape(-1, 3),
        ctrl_times=np.asarray(ctrl_t),
        ctrl_pos=np.asarray(ctrl_p),
        ctrl_b=np.asarray(ctrl_b),
        times=times,
        pos=pos,
        vel=vel,
        b=b,
        rotor_thrusts=thr,
        uav_tilt=np.asarray(tilts),
        info=info,
        violations=violations,
        cost=cost,
        shield_stats=dict(shield.stats),
        statuses=statuses,
        step_status=step_status,
        step_verified=step_verified,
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
    from sttcbf_gym.controllers import RandomPolicy
    from sttcbf_gym.envs.multi_uav import measure_tracking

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
        tube: Tube = base.tube
        runs: dict[str, UAVRun] = {
            "stt_cbf_min_norm": run_uav_episode(
                env, ZeroPolicy(env.action_space), "stt_cbf_min_norm", seed=seed, x0=x0
            )
        }
        if random_policy:
            runs["random_under_shield"] = run_uav_episode(
                env, RandomPolicy(env.action_space, seed=seed), "random_under_shield",
                seed=seed, x0=x0,
            )
        params = base.params
        hover = float(params.total_mass * 9.81 / params.n_uavs)
        t_max_uav = float(params.uav_thrust_max)
        room = (np.asarray(base.course.room_lower, dtype=np.float64),
                np.asarray(base.course.room_upper, dtype=np.float64))
        obstacles = [(np.asarray(lo), np.asarray(hi)) for lo, hi in base.obstacle_boxes]
        summaries = {name: _uav_summary(r, spec, base) for name, r in runs.items()}
        tracking: dict[str, Any] = {}
        if tracking_duration > 0:
            t0 = time.perf_counter()
            with quiet_stdout():
                track_kw = {k: v for k, v in kwargs.items() if k != "course"}
                uni = measure_tracking(tracking_duration, seed=seed, **track_kw)
                lim = measure_tracking(tracking_duration, seed=seed, max_change=0.5, **track_kw)
            tracking = {
                "duration_s": tracking_duration,
                "uniform_commands": uni,
                "max_change_0.5_per_step": lim,
                "seconds": time.perf_counter() - t0,
                "note": "measure_tracking (free space, middle of the room): achieved minus "
                "commanded payload acceleration, m/s^2",
            }

        files = {
            "tubes": "uav_tubes.png",
            "barrier_thrust": "uav_barrier_thrust.png",
            "trajectory_3d": "uav_trajectory_3d.png",
            "trajectory_views": "uav_trajectory_top.png",
            "json": "uav.json",
        }
        _plot_uav_tubes(out / files["tubes"], tube, runs)
        _plot_uav_barrier_thrust(out / files["barrier_thrust"], runs, hover, t_max_uav)
        _plot_uav_3d(out / files["trajectory_3d"], spec, obstacles, room, runs)
        _plot_uav_views(out / files["trajectory_views"], tube, obstacles, room, runs)

        main_run, main_sum = runs["stt_cbf_min_norm"], summaries["stt_cbf_min_norm"]
        ts = np.linspace(0.0, tube.t_c, round(tube.t_c / base.control_period) + 1)
        glo, ghi = tube.gamma(ts)
        n_sub = main_run.n_substeps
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
        result: dict[str, Any] = {
            "case": "uav",
            "env_id": UAV_ENV_ID,
            "env_kwargs": kwargs,
            "seed": seed,
            "configuration": {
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
            },
            "shield": {
                "class": "STTCBFShield",
                "K": "identity",
                "relative_degree": base.relative_degree,
                "parameters": _shield_defaults(),
                "note": "ZeroPolicy under the shield = the paper's min-norm controller "
                "(HO-CBF row, eq. (7) with the relative-degree-2 constraint)",
            },
            "course": base.course.to_dict(),
            "spec": spec.to_dict(),
            "tube": {
                "certificate": tube.certificate.as_dict(),
                "synthesis_time_s": base.synthesis_time,
                "taken_from_cache": bool(base.tube_cached),
                "n_spans": tube.n_spans,
                "t_c": tube.t_c,
            },
            "make_s": make_s,
            "paper": {
                "segment_time_s": 25.0,
                "simulator": "Gazebo",
                "note": "the paper gives figures only (no numbers) for this case; its "
                "parameters, number of UAVs and waypoints are not public (REFERENCE.md 3)",
            },
            # the min-norm STT-CBF run (the paper's figure)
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
            "runs": summaries,
            "thrust_recording": "per physics step, from the env's controller.thrusts (wrapped "
            "on the controller instance; results unchanged)",
            "files": files,
            "figures": {
                "tubes": {"t": _round_series(ts), "gamma_lower": _round_series(glo),
                          "gamma_upper": _round_series(ghi)},
                "runs": fig_runs,
            },
            "runtime_s": time.perf_counter() - t_start,
        }
    finally:
        env.close()
    safe = _json_safe(result)
    (out / files["json"]).write_text(json.dumps(safe, indent=1, allow_nan=False))
    return safe


CASES: dict[str, Callable[..., dict[str, Any]]] = {"robot": reproduce_robot, "uav": reproduce_uav}


def reproduce(case: str, out_dir: str | Path, **kwargs: Any) -> dict[str, Any]:
    """Run one case study by name (``robot`` or ``uav``)."""
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; choose one of {sorted(CASES)}")
    return CASES[case](out_dir, **kwargs)


def _summary_view(result: dict[str, Any]) -> dict[str, Any]:
    """The result without the bulky figure data (what ``main`` prints)."""
    return {k: v for k, v in result.items() if k not in ("figures", "spec")}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="reproduce_paper.py", description="Reproduce the STT-CBF paper's case studies."
    )
    parser.add_argument("--case", choices=sorted(CASES), default="robot")
    parser.add_argument("--out", default="out/paper", help="output directory (default out/paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--x0", type=float, nargs=2, default=None,
                        help="initial position (default: the centre of S)")
    parser.add_argument("--theta0", type=float, default=0.0)
    parser.add_argument("--disturbance", choices=("default", "zero"), default="default")
    parser.add_argument("--baseline-dt", type=float, default=1e-3,
                        help="control period of the STT baseline run (s)")
    parser.add_argument("--no-sweep", action="store_true", help="skip the x0 sweep")
    parser.add_argument("--no-random", action="store_true",
                        help="uav: skip the random policy under the shield")
    parser.add_argument("--tracking-duration", type=float, default=20.0,
                        help="uav: seconds of each measure_tracking run (0: skip)")
    args = parser.parse_args(argv)
    try:
        if args.case == "robot":
            result = reproduce_robot(
                args.out,
                x0=args.x0,
                theta0=args.theta0,
                seed=args.seed,
                disturbance=args.disturbance,
                baseline_dt=args.baseline_dt,
                sweep=not args.no_sweep,
            )
        elif args.case == "uav":
            result = reproduce_uav(
                args.out,
                seed=args.seed,
                random_policy=not args.no_random,
                tracking_duration=args.tracking_duration,
            )
        else:
            result = reproduce(args.case, args.out)
    except CaseUnavailableError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(_summary_view(result), indent=1))
    return 0
