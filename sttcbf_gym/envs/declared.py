"""A Gymnasium environment for any declared plant and spec: shield a new system without
writing the shield protocol by hand.

The user declares the system once as a :class:`sttcbf_gym.plant.Plant` (f, g, the output,
the nominal motion over a held input and its bounds) and gives its state transition;
:class:`DeclaredPlantEnv` does the rest: the start-aware tube, the shield protocol
(:mod:`sttcbf_gym.protocol`), the disturbance modes, the check of the continuous motion
between control instants and the PT-RAS reward, termination and ``info``.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym.barrier import STTBarrier
from sttcbf_gym.disturbance import (
    DisturbanceFn,
    check_disturbance_mode,
    checked_user_disturbance,
    hold_times,
    worst_case,
)
from sttcbf_gym.envs.motion_check import MotionCheck, check_motion
from sttcbf_gym.plant import Plant
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube
from sttcbf_gym.validation import check_keys, check_real, strict_keywords
from sttcbf_gym.viability import synthesize_viable_tube

__all__ = ["DeclaredPlantEnv", "TransitionFn"]

FloatArray = NDArray[np.float64]
#: ``transition(x, p, u, w, dt) -> x_next``: the state after dt under the held input u and the
#: held disturbance w (n,) on the output's relative-degree derivative
TransitionFn = Callable[[FloatArray, FloatArray, FloatArray, FloatArray, float], ArrayLike]

# fraction of max b that a start must reach: the level synthesize_tube guarantees for its x0
_INITIAL_BARRIER = 0.25
# the tube options a user may set (passed to synthesize_tube)
_TUBE_OPTIONS = ("max_rate", "max_accel", "min_width", "min_half_width", "clearance",
                 "objective", "spans_per_second", "n_spans")  # fmt: skip
# reward: potential-based progress to the centre of T, and the violation / success terms
_VIOLATION_PENALTY = 10.0
_SUCCESS_BONUS = 10.0


class DeclaredPlantEnv(gym.Env):
    """Any declared control-affine plant under a timed reach-avoid-stay spec.

    ## Description
    The plant (:class:`sttcbf_gym.plant.Plant`) declares the output y in R^n that the spec
    constrains and its relative-degree derivative y^(r) = f(x) + g(x) u + w (r = 1 or 2);
    ``transition`` moves the state. The spec (:class:`sttcbf_gym.spec.Spec`) asks y to start
    in S, meet every reach window during its interval, avoid the unsafe boxes and stay in X.
    The env implements the shield protocol (:mod:`sttcbf_gym.protocol`), so
    ``STTCBFShield(DeclaredPlantEnv(...))`` shields it.

    ## Dynamics
    Each action is held for ``control_period`` seconds (zero-order hold). The period is cut
    into :data:`sttcbf_gym.disturbance.HOLD_STEPS` equal sub-steps; on each, the disturbance
    w (n,) is held and the state moves by ``transition(x, p, u, w, h)``. ``transition`` is the
    user's exact (or accurate) solution of the state equation over a time h in
    [0, control_period] under constant u and w; it may be a numba or a Python function. w is
    the disturbance on the output's derivative: the user maps it into the state so that
    y^(r) = f + g u + w (e.g. a unicycle whose look-ahead point is the output adds w to the
    position rate, since the heading does not move the look-ahead point's offset; a double
    integrator adds it to the velocity rate).

    ## Disturbance (``disturbance``, bound ``disturbance_bound`` = w_bar per axis)
    * ``"random"`` (default): w_i = w_bar sin(om_i t_j + ph_i) at each sub-step start t_j,
      held; om_i ~ U[0.5, 3] rad/s and ph_i ~ U[0, 2 pi) drawn at reset.
    * ``"worst"``: w = -w_bar sign(db/dy) per axis on the env's barrier, held per sub-step.
    * a callable ``w(t, x)`` (x the state) returning n values with |w_i| <= w_bar (else
      ``ValueError``: nothing is clipped), held per sub-step.

    ## Action space
    ``Box(-1, 1, (m,), float32)``, mapped affinely onto the input box: u = mid + scale a with
    mid = (input_lower + input_upper) / 2 and scale = ``action_scale`` (default: the half
    range (input_upper - input_lower) / 2). The shield's input box (``input_lower`` and
    ``input_upper`` of the env) is mid +- scale, so every shielded input is an action.

    ## Observation space
    ``Box(-inf, inf, (state_size + n + 1,), float32)``: the state x, the output y, t / t_c.

    ## Rewards
    Every step: progress d_prev - d_now (d: distance from y to the centre of the last
    window's box, potential-based). On a violating step -10; on the step that reaches t_c
    with the spec met +10.

    ## Starting state
    x0 = ``reset(options={"x0": ...})`` else the constructor's ``x0`` (a full state row).
    Every start is validated: finite, of length state_size, its output strictly inside S and
    in X, and b(0, y0) >= ``x0_barrier_threshold`` = 0.25 (1 - ln(n) / a1). The env's tube
    is synthesized for the start's output (x0-aware; cached per start); a reset start below
    the threshold on the current tube gets its own tube. At relative degree 2 the start's
    output velocity is the plant's and is not otherwise checked.

    ## Tube
    If the plant declares ``velocity_authority`` (relative degree 1), the tube is synthesized
    under the shield's viability bounds (:func:`sttcbf_gym.viability.synthesize_viable_tube`);
    otherwise ``tube_options`` must give the bound the tube's faces move at (``max_rate``,
    relative degree 1; ``max_accel``, relative degree 2): a speed the plant can follow,
    which only the user knows. ``tube_options`` (keys: ``max_rate``, ``max_accel``,
    ``min_width``, ``min_half_width``, ``clearance``, ``objective``, ``spans_per_second``,
    ``n_spans``) are passed to :func:`sttcbf_gym.tube.synthesize_tube`.

    ## Spec checks (the continuous trajectory)
    Every step checks the whole motion over the period (:mod:`sttcbf_gym.envs.motion_check`)
    with exact positions from ``transition`` (bisection) and the speed bound of the plant's
    ``predict`` from every sub-step's state, plus w_bar (degree 1) or h w_bar (degree 2), and
    at degree 2 its acceleration bound plus w_bar: leaving X, entering an unsafe box (at the
    same time) and being outside a reach window at any time of its interval. Like the
    shield's verification, this rests on the declared bounds: they must hold from any state
    the disturbance can move the plant to (true when they do not depend on the state, as for
    the unicycle's and the shipped plants' at relative degree 1).

    ## Episode end
    Terminated when y leaves X or enters an unsafe box during the step (a missed window is a
    violation that does not end the episode); truncated at t_c. ``info``: ``cost`` (1.0 on a
    step with a violation), ``t``, ``is_success`` (True exactly on the step that reaches t_c
    if the spec holds on the whole continuous trajectory) and ``spec``: ``violated``,
    ``violation`` (None, "outside_X", "unsafe" or "missed_window"), ``missed_windows``,
    ``resolved`` (False when the verdict is the motion check's conservative one) and ``b``.

    ## Arguments
    ``plant``, ``spec`` (``spec.n`` must be ``plant.n``), ``transition``, ``x0``,
    ``params`` (the plant's parameter row, length ``plant.param_size``), ``input_lower`` and
    ``input_upper`` (m,), ``control_period`` (0.05 s; t_c must be a whole multiple of it),
    ``disturbance_bound`` (0), ``disturbance``, ``action_scale``, ``a1``, ``a2`` (barrier
    parameters), ``tube_options``, ``render_mode`` (None: the env draws nothing).
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium convention

    @strict_keywords
    def __init__(
        self,
        plant: Plant,
        spec: Spec,
        *,
        transition: TransitionFn,
        x0: ArrayLike,
        input_lower: ArrayLike,
        input_upper: ArrayLike,
        params: ArrayLike = (),
        control_period: float = 0.05,
        disturbance_bound: float = 0.0,
        disturbance: str | DisturbanceFn = "random",
        action_scale: ArrayLike | None = None,
        a1: float = 2.0,
        a2: float = 2.0,
        tube_options: Mapping[str, Any] | None = None,
        render_mode: str | None = None,
    ) -> None:
        self._check_declaration(plant, spec, transition, render_mode)
        self.plant, self.task_spec, self.transition = plant, spec, transition
        self.n, self.m, self.relative_degree = plant.n, plant.m, plant.relative_degree
        self.render_mode = render_mode
        self.params = self._row("params", params, plant.param_size)
        self.control_period = self._period(spec, control_period)
        self.disturbance_bound = check_real("disturbance_bound", disturbance_bound, nonneg=True)
        self.disturbance_mode = check_disturbance_mode(disturbance)
        self.a1 = check_real("a1", a1, positive=True)
        self.a2 = check_real("a2", a2, positive=True)
        self._set_inputs(input_lower, input_upper, action_scale)
        self.tube_options = dict(tube_options or {})
        check_keys("tube option", self.tube_options, _TUBE_OPTIONS)
        self._require_rate()
        self.action_space = spaces.Box(-1.0, 1.0, (self.m,), dtype=np.float32)
        dim = plant.state_size + self.n + 1
        self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
        self.x0_barrier_threshold = _INITIAL_BARRIER * (1.0 - math.log(self.n) / self.a1)
        self._tubes: dict[tuple[float, ...], Tube] = {}
        x0_row = self._row("x0", x0, plant.state_size)
        self._probe_plant(x0_row)
        self._x0 = self._check_start(x0_row, "x0")
        self._set_tube(self._tube_for(self._x0, "x0"))
        probe = self.predict_from(self._x0, self._mid, self.control_period, [0.0])
        self._gives_accel = probe[2] is not None
        self._T_c = spec.windows[-1].box.center
        self.x = self._x0.copy()
        self.t = 0.0
        self._ready = False

    # -- declaration checks -------------------------------------------------------------------
    @staticmethod
    def _check_declaration(plant: Any, spec: Any, transition: Any, render_mode: Any) -> None:
        if not isinstance(plant, Plant):
            raise TypeError(f"plant must be a sttcbf_gym.plant.Plant, got {type(plant).__name__}")
        if not isinstance(spec, Spec):
            raise TypeError(f"spec must be a sttcbf_gym.spec.Spec, got {type(spec).__name__}")
        if spec.n != plant.n:
            raise ValueError(f"spec.n = {spec.n} but plant {plant.name!r} has an output of "
                             f"size n = {plant.n}: the spec constrains the plant's output")
        if not callable(transition):
            raise TypeError("transition must be a callable transition(x, p, u, w, dt) -> x_next,"
                            f" got {type(transition).__name__}")  # fmt: skip
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (this env draws nothing), got "
                             f"{render_mode!r}")  # fmt: skip

    def _probe_plant(self, x0: FloatArray) -> None:
        """Run the declaration's functions once in Python at x0 (their ``py_func``: an index
        beyond a declared size raises there instead of writing out of bounds when
        compiled) and check that they fill every entry of f, g, y (and y_dot, Y, V)."""
        pl, n, m = self.plant, self.n, self.m
        f, g, y, ydot = np.full(n, np.nan), np.full((n, m), np.nan), np.full(n, np.nan), \
            np.full(n, np.nan)  # fmt: skip
        taus = np.array([0.0, 0.5 * self.control_period])
        Y, V, A = np.full((2, n), np.nan), np.full(n, np.nan), np.full(n, np.nan)
        calls = (("dynamics", (x0, self.params, f, g), (f, g)),
                 ("output", (x0, self.params, y, ydot), (y, ydot) if pl.relative_degree == 2
                  else (y,)),
                 ("predict", (x0, self.params, self._mid.copy(), self.control_period, taus, Y,
                              V, A), (Y, V)))  # fmt: skip
        sizes = (f"n = {n}, m = {m}, state_size = {pl.state_size}, param_size = "
                 f"{pl.param_size}")  # fmt: skip
        for name, args, outs in calls:
            try:
                getattr(pl, name).py_func(*args)
            except (IndexError, ValueError) as exc:
                raise ValueError(f"plant {pl.name!r}: {name} failed on arrays of the declared "
                                 f"sizes ({sizes}): {exc}") from exc  # fmt: skip
            if not all(np.all(np.isfinite(o)) for o in outs):
                raise ValueError(f"plant {pl.name!r}: {name} left entries unset or non-finite "
                                 f"at x0 (declared {sizes}): it must fill every entry")  # fmt: skip

    @staticmethod
    def _row(name: str, value: ArrayLike, size: int) -> FloatArray:
        try:
            arr = np.array(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a numeric vector, got {value!r}") from None
        if arr.shape != (size,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be a finite vector of length {size}, got {value!r}")
        return arr

    @staticmethod
    def _period(spec: Spec, control_period: float) -> float:
        dt = check_real("control_period", control_period, positive=True)
        k = round(spec.t_c / dt)
        if k < 1 or abs(k * dt - spec.t_c) > 1e-9:
            raise ValueError(f"t_c = {spec.t_c} must be a whole multiple of control_period = "
                             f"{dt}")  # fmt: skip
        return spec.t_c / k

    def _set_inputs(self, lo: ArrayLike, hi: ArrayLike, scale: ArrayLike | None) -> None:
        lo_a = self._row("input_lower", lo, self.m)
        hi_a = self._row("input_upper", hi, self.m)
        if not np.all(lo_a < hi_a):
            raise ValueError(f"input_lower {lo_a.tolist()} must be < input_upper {hi_a.tolist()}"
                             " on every axis")  # fmt: skip
        self._mid = 0.5 * (lo_a + hi_a)
        half = 0.5 * (hi_a - lo_a)
        self._scale = half if scale is None else self._row("action_scale", scale, self.m)
        if not np.all((self._scale > 0) & (self._scale <= half * (1 + 1e-12))):
            raise ValueError(f"action_scale must be in (0, (input_upper - input_lower) / 2] = "
                             f"(0, {half.tolist()}] per axis, got {self._scale.tolist()}")
        self.input_lower = self._mid - self._scale
        self.input_upper = self._mid + self._scale

    def _require_rate(self) -> None:
        """Without a declared authority the user states how fast the tube may move."""
        if self.plant.velocity_authority is not None and self.relative_degree == 1:
            return
        key = "max_rate" if self.relative_degree == 1 else "max_accel"
        if key not in self.tube_options:
            raise ValueError(
                f"plant {self.plant.name!r} declares no velocity_authority: give "
                f"tube_options={{{key!r}: ...}}, the bound on the tube faces' "
                f"{'speed' if key == 'max_rate' else 'acceleration'} that the plant can follow"
            )

    # -- starts and tubes ---------------------------------------------------------------------
    def _set_tube(self, tube: Tube) -> None:
        self.tube = tube
        self.barrier = STTBarrier(tube, self.a1, self.a2)

    def output_of(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(y, y_dot) of the plant at state x (y_dot is zeros at relative degree 1)."""
        y, ydot = np.zeros(self.n), np.zeros(self.n)
        self.plant.output(np.ascontiguousarray(x, dtype=np.float64), self.params, y, ydot)
        return y, ydot

    def _check_start(self, x0: Any, name: str) -> FloatArray:
        x = self._row(name, x0, self.plant.state_size)
        y = self.output_of(x)[0]
        spec = self.task_spec
        if not spec.X.contains(y):
            raise ValueError(f"{name}: output y = {y.tolist()} is outside X {spec.X!r}")
        S = spec.initial_set
        if not (np.all(y > S.lower) and np.all(y < S.upper)):
            raise ValueError(f"{name}: output y = {y.tolist()} is not strictly inside the "
                             f"initial set {S!r}")  # fmt: skip
        return x

    def _tube_for(self, x0: FloatArray, what: str) -> Tube:
        """The tube for the start's output (synthesized once per output)."""
        y0 = self.output_of(x0)[0]
        key = tuple(y0.tolist())
        if key not in self._tubes:
            kw: dict[str, Any] = {
                "a1": self.a1, "a2": self.a2, "initial_barrier": _INITIAL_BARRIER,
                **self.tube_options,
            }  # fmt: skip
            va = self.plant.velocity_authority
            try:
                if va is not None and self.relative_degree == 1:
                    # the shield's viability bounds; the shield's own check decides at reset
                    tube = synthesize_viable_tube(
                        self.task_spec, v_auth=va, w_bar=self.disturbance_bound,
                        dt=self.control_period, require=False, x0=y0, **kw)  # fmt: skip
                else:
                    tube = synthesize_tube(self.task_spec, x0=y0, **kw)
            except InfeasibleSpecError as exc:
                raise ValueError(
                    f"{what}: no certified tube starts at y0 = {y0.tolist()} with b(0, y0) >= "
                    f"{self.x0_barrier_threshold:.4g} ({exc})"
                ) from exc
            self._tubes[key] = tube
        return self._tubes[key]

    def _start_tube(self, x0: FloatArray, what: str) -> Tube:
        """A tube with b(0, y0) >= the threshold: the current one or one made for y0."""
        y0 = self.output_of(x0)[0]
        if float(self.barrier.value(0.0, y0)) >= self.x0_barrier_threshold:
            return self.tube
        tube = self._tube_for(x0, what)
        b0 = float(STTBarrier(tube, self.a1, self.a2).value(0.0, y0))
        if not b0 >= self.x0_barrier_threshold:  # pragma: no cover - the synthesis guarantees it
            raise ValueError(f"{what}: the synthesized tube has b(0, y0) = {b0:.4g}")
        return tube

    # -- protocol (sttcbf_gym.protocol) -------------------------------------------------------
    def shield_state(self) -> tuple[FloatArray, FloatArray]:
        """The plant's state row and parameter row now."""
        return self.x, self.params

    def shield_time(self) -> float:
        return self.t

    def action_to_input(self, action: FloatArray) -> FloatArray:
        return self._mid + self._scale * np.asarray(action, dtype=np.float64)

    def input_to_action(self, u: FloatArray) -> FloatArray:
        return (np.asarray(u, dtype=np.float64) - self._mid) / self._scale

    @property
    def shield_velocity_authority(self) -> float | None:
        """The plant's declared authority (relative degree 1), else None."""
        return self.plant.velocity_authority if self.relative_degree == 1 else None

    def shield_output(self) -> tuple[FloatArray, FloatArray | None]:
        y, ydot = self.output_of(self.x)
        return y, (ydot if self.relative_degree == 2 else None)

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]:
        f, g = np.zeros(self.n), np.zeros((self.n, self.m))
        self.plant.dynamics(self.x, self.params, f, g)
        return f, g

    def predict_from(
        self, x: FloatArray, u: FloatArray, dt: float, taus: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """The plant's nominal motion from state x under u held for dt: outputs at ``taus``,
        the |y_dot| bound and the |y_ddot| bound (None when the plant gives none)."""
        tau = np.ascontiguousarray(taus, dtype=np.float64).reshape(-1)
        Y, V, A = np.empty((tau.size, self.n)), np.empty(self.n), np.empty(self.n)
        ok = self.plant.predict(np.ascontiguousarray(x, dtype=np.float64), self.params,
                                np.ascontiguousarray(u, dtype=np.float64), float(dt), tau,
                                Y, V, A)  # fmt: skip
        return Y, V, (A if ok else None)

    def shield_predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.predict_from(self.x, u, self.control_period, taus)[:2]

    def shield_speed_bound(self, u: FloatArray) -> FloatArray:
        return self.predict_from(self.x, u, self.control_period, [0.0])[1]

    @property
    def shield_accel_bound(self) -> Callable[[FloatArray], FloatArray] | None:
        """The |y_ddot| bound of the plant's ``predict`` (None if it declares none at x0)."""
        return self._accel_bound if self._gives_accel else None

    def _accel_bound(self, u: FloatArray) -> FloatArray:
        A = self.predict_from(self.x, u, self.control_period, [0.0])[2]
        if A is None:
            raise RuntimeError(f"plant {self.plant.name!r}: predict gave no acceleration "
                               f"bound at t = {self.t} although it gave one at x0")  # fmt: skip
        return A

    # -- disturbance and motion ---------------------------------------------------------------
    def _held_w(self, t: float, x: FloatArray) -> FloatArray:
        wb = self.disturbance_bound
        if wb == 0.0:
            return np.zeros(self.n)
        if self.disturbance_mode == "random":
            return wb * np.sin(self._om * t + self._ph)
        if self.disturbance_mode == "worst":
            y = self.output_of(x)[0]
            b_x = self.barrier.derivatives(min(t, self.tube.t_c), y, order=1).b_x
            return worst_case(b_x, wb)
        return checked_user_disturbance(self.disturbance_mode, t, x, self.n, wb)  # type: ignore[arg-type]

    def _advance(self, x: FloatArray, u: FloatArray, w: FloatArray, h: float) -> FloatArray:
        """``transition`` over h, checked: a wrong shape or a non-finite state is an error."""
        raw = self.transition(x, self.params, u, w, float(h))
        out = np.asarray(raw, dtype=np.float64).reshape(-1)
        if out.shape != (self.plant.state_size,) or not np.all(np.isfinite(out)):
            raise ValueError(f"transition returned {raw!r}: expected a finite state of length "
                             f"{self.plant.state_size} (at t = {self.t}, dt = {h})")  # fmt: skip
        return out

    def _plan(self, u: FloatArray) -> list[tuple[float, FloatArray, FloatArray | None]]:
        """Knots (t_j, x_j, w_j) of the coming period: w_j held on [t_j, t_j+1]."""
        t1 = self.t + self.control_period
        if abs(t1 - self.task_spec.t_c) <= 1e-9:
            t1 = self.task_spec.t_c  # (the last step ends at t_c exactly: its windows count)
        times = hold_times(self.t, t1)
        knots: list[tuple[float, FloatArray, FloatArray | None]] = []
        x = self.x
        for ta, tb in itertools.pairwise(times):
            w = self._held_w(ta, x)
            knots.append((ta, x, w))
            x = self._advance(x, u, w, tb - ta)
        knots.append((t1, x, None))
        return knots

    def _state_at(self, knots: list[Any], u: FloatArray, t: float) -> FloatArray:
        j = min(max(bisect.bisect_right([k[0] for k in knots], t) - 1, 0), len(knots) - 2)
        ta, x, w = knots[j]
        return x if t == ta else self._advance(x, u, w, t - ta)

    def _motion_bounds(self, knots: list[Any], u: FloatArray) -> tuple[FloatArray, Any]:
        """Per-axis |y_dot| and |y_ddot| bounds over the period from every sub-step's state."""
        wb = self.disturbance_bound
        h = knots[1][0] - knots[0][0]
        V, A = np.zeros(self.n), np.zeros(self.n)
        accel_ok = True
        for _, x, _ in knots[:-1]:
            _, v, a = self.predict_from(x, u, h, [0.0])
            V = np.maximum(V, v)
            if a is None:
                accel_ok = False
            else:
                A = np.maximum(A, a)
        if self.relative_degree == 1:
            # a held disturbance jumps, so y_dot jumps at the knots: no acceleration bound
            return V + wb, None
        return V + h * wb, (A + wb if accel_ok else None)

    def _check_step(self, u: FloatArray, knots: list[Any]) -> MotionCheck:
        V, A = self._motion_bounds(knots, u)
        spec = self.task_spec
        return check_motion(
            spec.X, spec.unsafe, spec.windows, knots[0][0], knots[-1][0],
            self.output_of(knots[0][1])[0], self.output_of(knots[-1][1])[0], V,
            position=lambda t: self.output_of(self._state_at(knots, u, t))[0],
            accel_bound=A,
        )  # fmt: skip

    def substeps(self, action: Any, n_sub: int) -> FloatArray:
        """The outputs at n_sub + 1 equally spaced instants of the coming period under
        ``action`` (no state change; the same motion ``step`` takes)."""
        u = self.action_to_input(np.asarray(action, dtype=np.float64))
        knots = self._plan(u)
        ts = np.linspace(knots[0][0], knots[-1][0], n_sub + 1)
        return np.array([self.output_of(self._state_at(knots, u, t))[0] for t in ts])

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        check_keys("reset option", options or {}, ("x0",))  # before anything changes
        super().reset(seed=seed)
        if options and options.get("x0") is not None:
            x0, what = self._check_start(options["x0"], "options['x0']"), "options['x0']"
        else:
            x0, what = self._x0.copy(), "x0"
        tube = self._start_tube(x0, what)
        if tube is not self.tube:
            self._set_tube(tube)
        self.x, self.t = x0, 0.0
        self._om = self.np_random.uniform(0.5, 3.0, self.n)
        self._ph = self.np_random.uniform(0.0, 2 * np.pi, self.n)
        self._violated = False
        self._missed: set[int] = set()
        y = self.output_of(self.x)[0]
        self._d_prev = float(np.linalg.norm(y - self._T_c))
        self._ready = True
        return self._obs(y), {"t": self.t, "b": float(self.barrier.value(0.0, y))}

    def _obs(self, y: FloatArray) -> FloatArray:
        return np.concatenate([self.x, y, [self.t / self.task_spec.t_c]]).astype(np.float32)

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step() (and after the episode ended)")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.m,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1 + 1e-6):
            raise ValueError(f"action must be finite, shape ({self.m},), in [-1, 1]; got {a}")
        u = self.action_to_input(a)
        knots = self._plan(u)
        check = self._check_step(u, knots)
        self.t, self.x = knots[-1][0], knots[-1][1]
        self._missed.update(check.missed)
        violation = ("outside_X" if check.outside_X else "unsafe" if check.unsafe
                     else "missed_window" if check.missed else None)  # fmt: skip
        self._violated |= violation is not None
        terminal = check.outside_X or check.unsafe
        at_tc = self.t >= self.task_spec.t_c - 1e-9
        self._ready = not (terminal or at_tc)
        success = bool(at_tc and not terminal and not self._violated)
        y = self.output_of(self.x)[0]
        d_now = float(np.linalg.norm(y - self._T_c))
        reward = self._d_prev - d_now - _VIOLATION_PENALTY * (violation is not None)
        reward += _SUCCESS_BONUS * success
        self._d_prev = d_now
        info = {
            "cost": float(violation is not None), "t": self.t, "is_success": success,
            "spec": {"violated": self._violated, "violation": violation,
                     "missed_windows": sorted(self._missed), "resolved": check.resolved,
                     "b": float(self.barrier.value(min(self.t, self.tube.t_c), y))},
        }  # fmt: skip
        return self._obs(y), float(reward), bool(terminal), bool(at_tc and not terminal), info
