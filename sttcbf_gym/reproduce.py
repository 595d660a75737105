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

``--case uav`` (MultiUAVPayload-v0) is a separate function, :func:`reproduce_uav`; until that
environment is registered it raises :class:`CaseUnavailableError` and ``main`` exits with 2.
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
from sttcbf_gym.shields import STTCBFShield
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube

__all__ = [
    "PAPER_ROBOT",
    "CaseUnavailableError",
    "ControllerRun",
    "main",
    "reproduce",
    "reproduce_robot",
    "reproduce_uav",
    "run_stt_baseline",
    "run_stt_cbf",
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


def reproduce_uav(out_dir: str | Path, **kwargs: Any) -> dict[str, Any]:
    """The multi-UAV payload case study (MultiUAVPayload-v0): to be added with that env."""
    if UAV_ENV_ID not in gym.registry:
        raise CaseUnavailableError(
            f"--case uav needs the Gymnasium environment {UAV_ENV_ID!r}, which is not "
            "registered (import sttcbf_gym does not provide it yet)"
        )
    raise CaseUnavailableError(
        f"{UAV_ENV_ID!r} is registered, but the uav case study is not implemented yet "
        "(sttcbf_gym.reproduce.reproduce_uav)"
    )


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
        else:
            result = reproduce(args.case, args.out)
    except CaseUnavailableError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(_summary_view(result), indent=1))
    return 0
