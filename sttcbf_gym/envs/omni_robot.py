"""Omnidirectional mobile robot under a prescribed-time reach-avoid-stay task (paper, Sec. 4.1).

The robot of the paper's "Mobile Robot" case study: planar position (x1, x2), heading
x3 = theta, body-frame velocity inputs (v1, v2) and turn rate omega, and an unknown bounded
disturbance w(t). See :class:`OmniRobotPTRASEnv`. Its dynamics, spec checks, reward,
termination, observation and reset live in :mod:`sttcbf_gym.envs.omni_robot_model`, shared
with the native vector env: this env is one row of that model.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import plants
from sttcbf_gym.barrier import STTBarrier, initial_radius, validate_parameters
from sttcbf_gym.disturbance import DisturbanceFn, check_disturbance_mode
from sttcbf_gym.envs import omni_robot_model as model
from sttcbf_gym.envs.layouts import default_spec
from sttcbf_gym.envs.omni_robot_model import (
    ACTION_TOL,
    OBS_HIGH,
    OBS_LOW,
    OBS_NAMES,
    RESET_OPTIONS,
    X0_SAMPLING,
    StartChooser,
    TubeTable,
)
from sttcbf_gym.envs.robot_view import RobotView, check_human_display, human_mode_available
from sttcbf_gym.spec import Box, Spec
from sttcbf_gym.tube import InfeasibleSpecError, Tube, start_partition
from sttcbf_gym.validation import check_bool as _check_bool
from sttcbf_gym.validation import check_keys, strict_keywords
from sttcbf_gym.validation import check_real as _check_real
from sttcbf_gym.viability import synthesis_bounds

__all__ = ["OBS_NAMES", "RESET_OPTIONS", "OmniRobotPTRASEnv", "default_spec"]

FloatArray = NDArray[np.float64]
_NO_PARAMS = np.zeros(0)


class _Row(NamedTuple):
    """Row 0 of the model's arrays (views): state, ints, flags, reward and b, the state
    before the step, the action, the observation."""

    z: NDArray[np.float64]
    ints: NDArray[np.int64]
    flags: NDArray[np.bool_]
    r: NDArray[np.float64]
    old: NDArray[np.float64]
    act: NDArray[np.float64]
    obs: NDArray[np.float32]

_SQRT2 = math.sqrt(2.0)
_X0_SAMPLING = X0_SAMPLING
# the cache of start-cell tubes (shared by all envs with the same task and options)
_START_TUBES = model.START_TUBES


class OmniRobotPTRASEnv(gym.Env):
    r"""Omnidirectional robot that must reach a target box by a prescribed time, avoiding obstacles.

    ## Description
    The mobile-robot case study of the STT-CBF paper: a planar omnidirectional robot starts
    in the initial set S, must be in the target set T by the prescribed time t_c, and must
    stay inside the state space X and out of every unsafe box U_j. The environment also
    carries a certified spatiotemporal tube (STT) for the task and its time-varying control
    barrier function b(t, x), and implements the shield protocol of
    :mod:`sttcbf_gym.protocol`, so :class:`~sttcbf_gym.shields.STTCBFShield` can filter a
    policy's actions.

    Default task (:func:`default_spec`): X = [0, 5]^2, S = [0, 1]^2, T = [4, 5]^2,
    t_c = 8 s, unsafe boxes U1 = [1.5, 2.5] x [0, 2.2] and U2 = [2.8, 3.8] x [3.0, 5.0]
    (metres), which force an S-shaped detour. The paper gives no obstacle coordinates;
    these are this project's choice.

    ## Dynamics
    State (x1, x2, theta): position (m) and heading (rad); input (v1, v2, omega) in the
    body frame (m/s, m/s, rad/s)::

        x1_dot = cos(theta) v1 - sin(theta) v2 + w1(t)
        x2_dot = sin(theta) v1 + cos(theta) v2 + w2(t)
        theta_dot = omega + w3(t)

    The disturbance is smooth and bounded, drawn at every reset from ``np_random``:
    w_j(t) = w_bar * sum_{m=1..3} c_jm sin(om_jm t + ph_jm), c_j ~ Dirichlet(1, 1, 1)
    (so c_jm >= 0, sum_m c_jm = 1 and |w_j| <= w_bar), om_jm ~ U[0.5, 3] rad/s,
    ph_jm ~ U[0, 2 pi). With ``disturbance_bound = 0`` it is exactly zero. That is the default
    ``disturbance="random"``; ``disturbance="worst"`` is bang-bang at the bound against the
    barrier (w_i = -w_bar sign(db/dx_i) for the position, w3 = -w_bar sign(b_x .
    R(theta + pi/2) (v1, v2)), the sign of the heading's effect on b_dot), and a callable
    ``w(t, state) -> 3 values`` (state = (x1, x2, theta)) is the user's, checked at every call
    (shape, finite, every |w_j| <= w_bar; else ``ValueError``, never clipped). Those two are
    held over :data:`sttcbf_gym.disturbance.HOLD_STEPS` equal sub-steps of each period and
    integrated exactly (closed form under a constant disturbance); :meth:`disturbance`
    describes the random signal only.

    Each action is held for one control period (zero-order hold). The step is integrated
    exactly up to quadrature: theta(s) is closed form (its disturbance integral too), and
    the rotated body velocity is integrated with 5-node Gauss-Legendre quadrature (error of
    order 1e-15 for the default period).

    ## Action space
    ``Box(-1, 1, (3,), float32)``, scaled to v1, v2 in [-v_max, v_max] and omega in
    [-omega_max, omega_max]. Actions of the wrong shape, non-finite, or outside [-1, 1] by
    more than 1e-6 raise ``ValueError``; nothing is clipped, and the state is unchanged.

    ## Observation space
    ``Box(low, high, (14,), float32)``; every entry is clipped into its bounds:

    ====  ======================================================  ============
    idx   observation                                             range
    ====  ======================================================  ============
    0-1   position normalized to X: 2 (x - centre(X)) / size(X)   [-1, 1]
    2     sin(theta)                                              [-1, 1]
    3     cos(theta)                                              [-1, 1]
    4     t / t_c                                                 [0, 1]
    5-6   tube-relative error e = (x - c(t)) / r(t)               [-3, 3]
    7-8   tube half-width r(t) / size(X)                          [0, 1]
    9-10  tube centre velocity c_dot(t) / v_max                   [-1, 1]
    11    barrier value b(t, x)                                   [-1, 1]
    12-13 (centre(T) - x) / size(X)                               [-1, 1]
    ====  ======================================================  ============

    ## Rewards
    Every step: progress ``d_prev - d_now`` (d = distance from the position to the centre
    of T, potential-based) minus ``0.01 * |u|^2 * dt`` with u = (v1, v2, omega) in physical
    units. On a violation: an extra -10. On success: an extra +10.

    ## Starting state
    (x1, x2) uniform in the open interior of S shrunk by ``x0_margin`` (see also
    ``x0_sampling``), theta uniform in [-pi, pi); or fixed by
    ``reset(options={"x0": [x1, x2], "theta0": theta})`` (x0 strictly inside S).
    The tube for the spec is synthesized once in ``__init__``. The STT-CBF guarantee needs
    x(0) well inside the barrier's safe set C(0): if b(0, x0) < 0.25 (1 - ln(2) / a1) on that
    tube, the tube made for x0's cell of a partition of S is used instead
    (:func:`sttcbf_gym.tube.start_partition`: cells shrink geometrically towards the edge of
    S; each cell's tube gives b(0, x0) >= the threshold for every x0 in the cell). Cell
    tubes are synthesized on first use and cached for all instances with the same task
    (``tube_resynthesized`` counts syntheses), so resets are cheap after a warm-up.
    If no tube exists for a sampled x0 (a point within a few mm of the edge of S), x0 is
    drawn again (``x0_resampled`` counts these); for an x0 given in ``options`` it is a
    ``ValueError``.

    ## Episode end
    * Terminated, with the -10 penalty and ``info["cost"] = 1``, when the position is in the
      interior of an unsafe box (at the same time) or outside X at ANY time of the step, at
      or between the control instants (:meth:`between_instant_violation`: rigorous, from the
      env's own integrator and the speed bound ||(v1, v2)|| + w_bar).
    * Terminated, with the +10 bonus and ``is_success``, when the position is in T at a
      control instant (at or before t_c: the paper's PT-RAS definition, "reach T within
      t_c"), unless ``stay_until_tc``: then the episode runs to t_c and ``is_success`` is
      exactly the spec: in T at t_c, never unsafe, never outside X (bonus on the last step).
      The stricter variant "in T at every instant from the first arrival through t_c" is
      ``info["stayed_in_target"]``; it does not change ``is_success``.
    * Truncated when t reaches t_c (after t_c / control_period steps).
    Calling ``step`` after the episode ended raises ``RuntimeError``.

    ## Arguments
    * ``spec``: a 2-D :class:`~sttcbf_gym.spec.Spec` with exactly two reach windows (S at
      t = 0, then T), its :meth:`~sttcbf_gym.spec.Spec.to_dict` (so that JSON option sets,
      e.g. ``--spec FILE.json`` of the scripts, can carry it), or ``None`` for
      :func:`default_spec`.
    * ``control_period`` (0.05 s): hold time of each action; t_c must be a whole multiple
      of it (within 1e-9 s). The stored value is t_c / round(t_c / control_period).
    * ``v_max`` (2.0 m/s), ``omega_max`` (1.5 rad/s): input bounds.
    * ``disturbance_bound`` (0.05): w_bar, the bound on every |w_j| (m/s, rad/s).
    * ``random_layout`` (False), ``n_obstacles`` (3): draw ``n_obstacles`` obstacle boxes
      at every reset (replacing the spec's unsafe sets; each at least
      max(5% of X's extent, 2 tube_clearance) from S and T) and synthesize their tube,
      resampling up to 20 layouts on infeasibility (then ``RuntimeError``).
    * ``stay_until_tc`` (False): the episode runs to t_c; success is being in T at t_c
      (see above).
    * ``disturbance`` (``"random"``): ``"random"``, ``"worst"`` or a callable (see Dynamics).
    * ``a1``, ``a2`` (2.0, 2.0): barrier parameters (validated for n = 2).
    * ``tube_clearance`` (0.05 m): distance kept between the tube and every unsafe box.
    * ``tube_min_width`` (None): declared minimum tube width; ``None`` means 0.3 times the
      smallest side of a reach window (0.3 m for the default task, whose tube is then at
      least 0.32 m wide). Narrow tubes leave the shield little room within one control
      period; random layouts whose corridor is narrower are rejected and redrawn.
    * ``x0_sampling`` (``"uniform"``): how reset draws x0 when it is not given.
      ``"uniform"``: uniform in the open interior of S (about half of those starts have
      b(0, x0) below the threshold on the default task and cost a tube synthesis, ~15 ms).
      ``"barrier"``: uniform over the part of S where the cached tube already has
      b(0, x0) >= the threshold, so reset never synthesizes a tube for a sampled start.
    * ``x0_margin`` (None): sampled starts keep this distance from the boundary of S;
      ``None`` means the worst-case disturbance drift over one period,
      ``disturbance_bound_eff * control_period`` (2.9 mm by default; 0 without
      disturbance). Closer to the boundary the x0-specific tube starts narrower than that
      drift and the shield cannot verify the first step. ``0`` samples all of S's interior.
      Starts given in ``reset`` options only need to be strictly inside S.
    * ``tube`` (None): a ready tube for ``spec`` (e.g. to compare controllers with different
      input bounds on the SAME tube). It is used for every episode: no synthesis, no
      start-cell tubes; sampled starts are drawn where b(0, x0) >= the threshold, and a
      start given in ``reset`` options must have b(0, x0) >= the threshold too (else
      ``ValueError``).
      Not combinable with ``random_layout``.
    * ``x0_barrier_threshold`` (None = 0.25 (1 - ln 2 / a1), the level synthesized start
      tubes guarantee): the smallest b(0, x0) a start may have. Lower it, down to 0 (the
      paper's x0 in C(0)), to admit starts nearer the edge of C(0) on a given ``tube``; the
      shield still asks b(0, x0) >= its ``b_margin``.
    * ``render_mode``: ``None``, ``"human"`` (a matplotlib window: needs a display and an
      interactive backend, else a ``RuntimeError`` at construction) or ``"rgb_array"``
      (500 x 500 frames: X, S, T, obstacles, the tube slice, C(t), the path and the robot;
      see :mod:`sttcbf_gym.envs.robot_view`). ``metadata["render_modes"]`` lists
      ``"human"`` only where a window can open. Copies and pickles draw their own picture.

    The tube's rate bound is ``0.9 (v_max / sqrt(2) - disturbance_bound_eff)`` per axis:
    whatever theta is, the robot can realize any world-frame velocity of norm <= v_max
    (``shield_velocity_authority = v_max``). Every tube the env synthesizes has every
    half-width >= ``tube_min_half_width``. If the task's tube passes the shield's viability
    check (:func:`sttcbf_gym.viability.check_viability` at the shield's default
    ``b_margin``), so must every later one (layout, start cell, single start): a tube that
    fails counts as no tube (a sampled start or layout is drawn again — a sampled start in
    a start cell without a viable tube at once, with no tube tried for that start alone —
    and a given start is refused with ``ValueError``). If the task's tube fails (e.g.
    ``control_period=0.1``), the env still runs, and the shield refuses it at reset with
    ``ViabilityError``.

    ## Info
    Every step (and reset): ``is_success`` (bool, above), ``cost`` (1.0 on a step whose
    motion violated X or an unsafe box at or between the instants, else 0.0),
    ``stayed_in_target`` (reached T and in T at every instant since), ``t``, ``x`` (copy of
    the state (x1, x2, theta)), and ``spec``, a dict with ``reached`` (bool), ``reach_time``
    (first time in T at an instant, or None), ``violated`` (bool), ``violation`` (None,
    "unsafe" or "outside_X"), ``min_clearance`` (running minimum of the Euclidean distance
    to the unsafe boxes at the instants, 0 after an entry between them; inf without any)
    and ``b`` (b(t, x)).
    Reset adds ``tube_resynthesized`` (bool).

    ## Shield protocol
    ``tube``, ``barrier`` (the :class:`STTBarrier` of the current tube), ``relative_degree``
    = 1, ``control_period``, ``disturbance_bound`` (the *effective* per-axis bound
    w_bar + sqrt(2) v_max w_bar control_period on the deviation of the position's velocity
    from the nominal model over a period: the heading disturbance rotates the body velocity
    by at most w_bar control_period), ``input_lower``/``input_upper``, and the methods of
    :mod:`sttcbf_gym.protocol`: ``plant`` (:func:`sttcbf_gym.plants.omni_robot`: the closed-form
    nominal motion, |x_i_dot| <= ||(v1, v2)||, |x_i_ddot| <= |omega| ||(v1, v2)||) and
    ``shield_state()`` (the plant state row (x1, x2, theta) and an empty parameter row).
    The task spec is ``task_spec`` (``env.spec`` is Gymnasium's
    ``EnvSpec``, set by ``gymnasium.make``), the state ``state`` and the time ``t``.
    The raw amplitude w_bar is ``w_bar``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}  # noqa: RUF012

    relative_degree: int = 1

    @strict_keywords
    def __init__(
        self,
        spec: Spec | Mapping[str, Any] | None = None,
        control_period: float = 0.05,
        v_max: float = 2.0,
        omega_max: float = 1.5,
        disturbance_bound: float = 0.05,
        random_layout: bool = False,
        n_obstacles: int = 3,
        stay_until_tc: bool = False,
        a1: float = 2.0,
        a2: float = 2.0,
        tube_clearance: float = 0.05,
        tube_min_width: float | None = None,
        x0_sampling: str = "uniform",
        x0_margin: float | None = None,
        tube: Tube | None = None,
        render_mode: str | None = None,
        disturbance: str | DisturbanceFn = "random",
        x0_barrier_threshold: float | None = None,
    ) -> None:
        super().__init__()
        spec, n_steps = self._init_arguments(
            spec, control_period, v_max, omega_max, disturbance_bound, random_layout,
            n_obstacles, stay_until_tc, a1, a2, tube_clearance, tube_min_width, x0_sampling, tube,
            render_mode, disturbance,
        )  # fmt: skip
        self._init_constants(spec, n_steps, x0_margin, x0_barrier_threshold, render_mode,
                             disturbance_bound, v_max)  # fmt: skip
        self._init_task(spec, tube)
        self._init_rows(spec)

        # -- statistics ------------------------------------------------------------------
        self.reset_count = 0
        self.tube_resynthesized = 0

        # -- episode state (set by reset) ------------------------------------------------
        self.t = 0.0
        self._ready = False
        self._done = False
        self._last: tuple[Any, ...] | None = None
        self._history: list[tuple[float, float]] = []
        self._view: RobotView | None = None

    def _init_arguments(
        self, spec: Any, control_period: Any, v_max: Any, omega_max: Any,
        disturbance_bound: Any, random_layout: Any, n_obstacles: Any, stay_until_tc: Any,
        a1: Any, a2: Any, tube_clearance: Any, tube_min_width: Any, x0_sampling: Any,
        tube: Any, render_mode: Any, disturbance: Any,
    ) -> tuple[Spec, int]:  # fmt: skip
        """The checked arguments (stored); returns the spec and the number of steps."""
        if spec is None:
            spec = default_spec()
        if isinstance(spec, Mapping):
            spec = Spec.from_dict(dict(spec))
        if not isinstance(spec, Spec):
            raise ValueError(
                f"spec must be a sttcbf_gym.spec.Spec, its to_dict() or None, got {type(spec)!r}"
            )
        if spec.n != 2:
            raise ValueError(f"spec must be 2-dimensional (x1, x2), got n = {spec.n}")
        if len(spec.windows) != 2:
            raise ValueError(
                "spec must have exactly two reach windows (initial set S, target set T), "
                f"got {len(spec.windows)}"
            )
        dt = _check_real("control_period", control_period, positive=True)
        t_c = spec.t_c
        n_steps = round(t_c / dt)
        if n_steps < 1 or abs(n_steps * dt - t_c) > 1e-9:
            raise ValueError(
                f"control_period = {control_period!r} must divide t_c = {t_c} a whole number "
                f"of times (within 1e-9 s); t_c / control_period = {t_c / dt!r}"
            )
        self.v_max = _check_real("v_max", v_max, positive=True)
        self.omega_max = _check_real("omega_max", omega_max, positive=True)
        self.w_bar = _check_real("disturbance_bound", disturbance_bound, nonneg=True)
        self.disturbance_mode = check_disturbance_mode(disturbance)
        self._held = self.disturbance_mode != "random"
        self.random_layout = _check_bool("random_layout", random_layout)
        if not (isinstance(n_obstacles, numbers.Integral) and not isinstance(n_obstacles, bool)):
            raise ValueError(f"n_obstacles must be an int, got {n_obstacles!r}")
        if not 0 <= int(n_obstacles) <= 50:
            raise ValueError(f"n_obstacles must be in [0, 50], got {n_obstacles!r}")
        self.n_obstacles = int(n_obstacles)
        self.stay_until_tc = _check_bool("stay_until_tc", stay_until_tc)
        self.a1 = _check_real("a1", a1, positive=True)
        self.a2 = _check_real("a2", a2, positive=True)
        validate_parameters(self.a1, self.a2, 2)
        self.tube_clearance = _check_real("tube_clearance", tube_clearance, nonneg=True)
        if tube_min_width is None:
            self.tube_min_width = 0.3 * min(float(w.box.size.min()) for w in spec.windows)
        else:
            self.tube_min_width = _check_real("tube_min_width", tube_min_width, positive=True)
        if x0_sampling not in _X0_SAMPLING:
            raise ValueError(f"x0_sampling must be one of {_X0_SAMPLING}, got {x0_sampling!r}")
        self.x0_sampling = "barrier" if tube is not None else x0_sampling
        self._fixed_tube = tube is not None
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if render_mode == "human":
            check_human_display()  # else the frames would silently go nowhere
        self.render_mode = render_mode
        return spec, int(n_steps)

    def _init_constants(
        self, spec: Spec, n_steps: int, x0_margin: Any, x0_barrier_threshold: Any,
        render_mode: str | None, disturbance_bound: Any, v_max: Any,
    ) -> None:  # fmt: skip
        """The constants derived from the arguments: period, bounds, starts, spaces."""
        t_c = spec.t_c
        self._n_steps = int(n_steps)
        self.control_period = t_c / self._n_steps
        h = self.control_period
        self.disturbance_bound = self.w_bar + _SQRT2 * self.v_max * self.w_bar * h
        room = self.v_max / _SQRT2 - self.disturbance_bound
        if not room > 0.0:
            raise ValueError(
                f"disturbance_bound = {disturbance_bound!r} is too large for v_max = {v_max!r}: "
                f"the effective disturbance {self.disturbance_bound:.6g} must stay below "
                f"v_max / sqrt(2) = {self.v_max / _SQRT2:.6g}"
            )
        # the shield's viability conditions (sttcbf_gym.viability): every world-frame
        # velocity of norm <= v_max is realized with omega = 0 (a straight line) at any theta
        self.shield_velocity_authority = self.v_max
        #: the plant the shield sees (sttcbf_gym.plants.omni_robot)
        self.plant = plants.omni_robot(self.v_max)
        self.tube_min_half_width, self.tube_max_rate = synthesis_bounds(
            self.a1, self.a2, 2, v_auth=self.v_max, w_bar=self.disturbance_bound, dt=h
        )  # max_rate = 0.9 (v_max / sqrt(2) - disturbance_bound_eff)
        S = spec.initial_set
        if x0_margin is None:
            self.x0_margin = self.disturbance_bound * h
        else:
            self.x0_margin = _check_real("x0_margin", x0_margin, nonneg=True)
        if not 2.0 * self.x0_margin < float(S.size.min()):
            raise ValueError(
                f"x0_margin = {self.x0_margin!r} leaves no room in the initial set {S!r}"
            )
        self._inv_v_max = 1.0 / self.v_max
        self._scale = np.array([self.v_max, self.v_max, self.omega_max])
        self.input_lower = -self._scale.copy()
        self.input_upper = self._scale.copy()
        # the level synthesize_tube(x0=...) guarantees (docs/theory.md §3); a lower one (down
        # to 0, the paper's x0 in C(0)) only admits more starts on a given tube=
        default_threshold = 0.25 * (1.0 - math.log(2.0) / self.a1)
        if x0_barrier_threshold is None:
            self._b_threshold = default_threshold
        else:
            self._b_threshold = _check_real("x0_barrier_threshold", x0_barrier_threshold)
            if not 0.0 <= self._b_threshold <= default_threshold:
                raise ValueError(
                    f"x0_barrier_threshold must be in [0, {default_threshold:.4g}] (0: the "
                    "paper's b(0, x0) >= 0; the upper end is the level synthesized start tubes "
                    f"guarantee, 0.25 (1 - ln 2 / a1)), got {x0_barrier_threshold!r}"
                )
        self.x0_barrier_threshold = self._b_threshold
        # "human" is listed only where a window can open (checkers try every listed mode)
        modes = [m for m in type(self).metadata["render_modes"]
                 if m != "human" or render_mode == "human" or human_mode_available()]
        self.metadata = {
            **type(self).metadata, "render_fps": round(1.0 / h), "render_modes": modes
        }

        self.action_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)

    def _init_task(self, spec: Spec, tube: Tube | None) -> None:
        """The task's tube and the reset's chooser (start cells, layouts, cache key)."""
        S = spec.initial_set
        h = self.control_period
        self._base_spec = spec
        rho0 = initial_radius(self.a1, self.a2, 2)
        self._start_edges = [
            # 0.9 rho_0: the LP keeps small guards, so cells must not sit on the limit
            e.tolist() for e in start_partition(S, max(self.x0_margin, 1e-4), 0.9 * rho0)
        ]
        synthesis = {
            "v_auth": self.v_max, "w_bar": self.disturbance_bound, "dt": h, "a1": self.a1,
            "a2": self.a2, "max_rate": self.tube_max_rate, "rate_factors": (1.0,),
            "require": False, "min_width": self.tube_min_width, "clearance": self.tube_clearance,
        }  # fmt: skip
        try:
            if tube is not None:
                if not isinstance(tube, Tube) or tube.spec != spec:
                    raise ValueError("tube must be a Tube synthesized for this env's spec")
                if self.random_layout:
                    raise ValueError("tube= cannot be combined with random_layout=True")
            # the task's tube decides: if it meets the shield's viability conditions, so
            # must every tube synthesized later (start cells, layouts); if not (e.g. a long
            # control period), the shield refuses it at reset, naming the inequality
            chooser = StartChooser(
                spec=spec, synthesis=synthesis, a1=self.a1, a2=self.a2,
                threshold=self._b_threshold, x0_margin=self.x0_margin,
                x0_sampling=self.x0_sampling, tube=tube, random_layout=self.random_layout,
                n_obstacles=self.n_obstacles, tube_clearance=self.tube_clearance,
                start_edges=self._start_edges, key=(),
            )  # fmt: skip
            base_tube = tube if tube is not None else chooser.synthesize(spec, None)
            report = base_tube.info.get("viability")
            self._require_viable = bool(report is not None and report.ok)
        except InfeasibleSpecError as exc:
            raise InfeasibleSpecError(f"spec: {exc}") from exc
        chooser.synthesis["require"] = self._require_viable
        chooser.key = (
            spec.to_json(), self.tube_min_width, self.tube_max_rate, self.tube_clearance,
            self.a1, self.a2,
            # what the viability check of a cell tube depends on
            self.v_max, self.disturbance_bound, self.control_period, self._require_viable,
            # the cells themselves (x0_margin moves them): an index means nothing without them
            tuple(tuple(e) for e in self._start_edges),
        )
        self._start_key = chooser.key
        chooser.set_base(base_tube)
        #: the reset's layout, start and tube choice (shared with the vector env)
        self.starts = chooser
        self._base_tube = base_tube


    def _init_rows(self, spec: Spec) -> None:
        """The model's row arrays (this env is row 0) and the task's tables on them."""
        h, t_c = self.control_period, spec.t_c
        self._fp, self._ip, self._ser, self._small = model.model_params(
            spec, v_max=self.v_max, omega_max=self.omega_max, w_bar=self.w_bar, h=h,
            a1=self.a1, a2=self.a2, n_steps=self._n_steps, stay_until_tc=self.stay_until_tc,
            max_episode_steps=None, held=self._held,
        )  # fmt: skip
        self._times = np.array([k * h for k in range(self._n_steps)] + [t_c])
        self._times_list: list[float] = self._times.tolist()
        self._Z = np.zeros((1, model.NZ))
        self._I = np.zeros((1, model.NI), dtype=np.int64)
        self._DW = np.zeros((1, model.ND))
        self._DIST = np.zeros((1, 3 * model.NW))
        self._DIST[0, model.W_OM : model.W_PH] = 1.0  # (no episode yet: w = 0)
        self._obs = np.zeros((1, model.N_OBS), dtype=np.float32)
        self._R = np.zeros((1, 2))
        self._F = np.zeros((1, model.NF), dtype=np.bool_)
        self._old = np.zeros((1, 3))
        self._act = np.zeros((1, 3))
        self._G = np.zeros((1, model.NW))
        self._U = np.zeros((1, 2 * model.NW))
        self._bind_views()
        self._set_task(spec, self._base_tube, self.starts.base_table)
    # =================================================================================
    # setup helpers
    # =================================================================================
    @property
    def x0_resampled(self) -> int:
        """Sampled starts drawn again (no tube for them)."""
        return self.starts.x0_resampled

    @property
    def layouts_rejected(self) -> int:
        """Random layouts drawn again (no tube for them)."""
        return self.starts.layouts_rejected

    @property
    def _layout_tube(self) -> Tube:
        return self.starts.layout_tube

    @property
    def _k(self) -> int:
        return int(self._I[0, model.I_K])

    def _synthesize(self, spec: Spec, x0: FloatArray | None, x0_box: Box | None = None) -> Tube:
        return self.starts.synthesize(spec, x0, x0_box)

    def _set_task(self, spec: Spec, tube: Tube, table: TubeTable) -> None:
        self.task_spec = spec
        self.tube = tube
        self.barrier = STTBarrier(tube, self.a1, self.a2)
        self._table = table
        self._env_rows = table.instant_values(self._times)
        rows, moving = model.boxes_of(spec)
        self._boxes = np.empty((1, max(len(rows), 1), 8))
        self._boxes[:] = model.EMPTY_BOX
        if rows:
            self._boxes[0, : len(rows)] = rows
        self._moving = np.array([moving])

    def instant_times(self) -> FloatArray:
        """(max_steps + 1,) the control instants t_k = k control_period (t_c at the end)."""
        return self._times.copy()

    # =================================================================================
    # disturbance
    # =================================================================================
    def _harmonics(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        d = self._DIST[0]
        amp, om = d[model.W_AMP : model.W_OM], d[model.W_OM : model.W_PH]
        return amp.reshape(3, -1), om.reshape(3, -1), d[model.W_PH :].reshape(3, -1)

    def disturbance(self, t: ArrayLike) -> FloatArray:
        """w(t) of the current episode, shape ``t.shape + (3,)`` (vectorized, for analysis)."""
        tt = np.asarray(t, dtype=np.float64)[..., None, None]
        amp, om, ph = self._harmonics()
        return np.sum(amp * np.sin(om * tt + ph), axis=-1)

    def disturbance_integral(self, t0: float, t1: float) -> FloatArray:
        """int_{t0}^{t1} w(s) ds (closed form), shape (3,)."""
        amp, om, ph = self._harmonics()
        return np.sum(amp / om * (np.cos(om * t0 + ph) - np.cos(om * t1 + ph)), axis=-1)

    def _propagate(
        self, x1: float, x2: float, th: float, t0: float, t1: float, v1: float, v2: float,
        om: float,
    ) -> tuple[float, float, float]:  # fmt: skip
        """State at t1 from (x1, x2, th) at t0 under the held input (the step's integrator)."""
        return model.period_state(x1, x2, th, t0, t1 - t0, v1, v2, om, self._DIST[0], self._fp,
                                  self._ip, self._ser)  # fmt: skip

    # =================================================================================
    # gymnasium API
    # =================================================================================
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        x0_opt: FloatArray | None = None
        th_opt: float | None = None
        if options:
            check_keys("reset option", options, RESET_OPTIONS)
            if options.get("theta0") is not None:
                th_opt = _check_real("options['theta0']", options["theta0"])
            if options.get("x0") is not None:
                x0_opt = self.starts.check_x0(options["x0"])
        rng = self.np_random
        spec, tube, table, x0a, x0b, th0, resynth = self.starts.choose(rng, x0_opt, th_opt)
        self.starts.draw_disturbance(rng, self._G, self._U, 0)
        c, om, ph = self.starts.disturbance_of(self._G, self._U)
        self.reset_count += 1
        self.tube_resynthesized += int(resynth)
        if tube is not self.tube or spec is not self.task_spec:
            self._set_task(spec, tube, table)
        b = model.setup_row(
            0, x0a, x0b, th0, 0, c[0], om[0], ph[0], self._fp, self._ip, self._ser, self._Z,
            self._I, self._DW, self._DIST, self._boxes, self._moving, self._env_rows, self._obs,
        )  # fmt: skip
        self.t = 0.0
        self._ready = True
        self._done = False
        self._last = None
        self._history = [(x0a, x0b)] if self.render_mode is not None else []
        info = self._info(False, 0.0, False, None, b)
        info["tube_resynthesized"] = resynth
        if self.render_mode == "human":
            self.render()
        return self._obs[0].copy(), info

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        a0, a1, a2 = self._parse_action(action)
        act, row = self._act, self._row
        row.act[0], row.act[1], row.act[2] = a0, a1, a2
        Z, R, F = self._Z, self._R, self._F
        t0 = self.t
        k1 = int(row.ints[model.I_K]) + 1
        t1 = self._times_list[k1]
        v1, v2, om = a0 * self.v_max, a1 * self.v_max, a2 * self.omega_max
        if self._held:
            knots = self._held_step(t0, t1, k1, v1, v2, om)
            x1a, x2a, tha = knots[0][1:4]
        else:
            knots = None
            model.step_row(
                0, act, self._times, self._fp, self._ip, self._ser, Z, self._I, self._DW,
                self._boxes, self._moving, self._env_rows, self._obs, R, F, self._old,
            )  # fmt: skip
            x1a, x2a, tha = row.old.tolist()
        self._last = (x1a, x2a, tha, t0, t1, v1, v2, om, knots)
        self.t = t1
        flags = row.flags.tolist()
        if self.render_mode is not None:
            self._history.append((float(Z[0, model.Z_X1]), float(Z[0, model.Z_X2])))
        if flags[model.F_NEAR]:
            kind = self.between_instant_violation(self._last, float(Z[0, model.Z_X1]),
                                                  float(Z[0, model.Z_X2]))  # fmt: skip
            if kind is not None:
                model.apply_motion_violation(0, kind, k1, None, Z, R, F)
                flags = row.flags.tolist()
        term, trunc, succ, viol, out = flags[:5]
        if term or trunc:
            self._done = True
        violation = ("outside_X" if out else "unsafe") if viol else None
        r = row.r.tolist()
        info = self._info(succ, 1.0 if viol else 0.0, viol, violation, r[model.R_B])
        if self.render_mode == "human":
            self.render()
        return row.obs.copy(), r[model.R_REWARD], term, trunc, info

    def _held_step(
        self, t0: float, t1: float, k1: int, v1: float, v2: float, om: float
    ) -> list[tuple[float, ...]]:  # fmt: skip
        """A step under a held (state-dependent) disturbance: the knots of the period's plan
        (the first is the start state), the new state and the judge of the step."""
        Z = self._Z
        x1a, x2a, tha = Z[0, :3].tolist()
        knots = model.held_plan(x1a, x2a, tha, t0, t1, v1, v2, om, self._held_w)
        x1, x2, th = knots[-1][1:4]
        Z[0, model.Z_X1], Z[0, model.Z_X2], Z[0, model.Z_TH] = x1, x2, th
        Z[0, model.Z_CTH], Z[0, model.Z_STH] = math.cos(th), math.sin(th)
        Z[0, model.Z_T] = t1
        self._I[0, model.I_K] = k1
        model.judge_row(
            0, k1, t0, t1, v1, v2, om, x1a, x2a, self._fp, self._ip, Z, self._I, self._boxes,
            self._moving, self._env_rows, self._obs, self._R, self._F,
        )  # fmt: skip
        return knots

    # =================================================================================
    # the motion between control instants
    # =================================================================================
    def between_instant_violation(
        self, last: tuple[Any, ...], x1: float, x2: float
    ) -> str | None:
        """Violation of X or an unsafe box by the motion of the period ``last`` (the tuple
        :meth:`step` stores: start state, t0, t1, input, held-disturbance knots) ending at
        (x1, x2): None, "outside_X" or "unsafe" (:func:`~sttcbf_gym.envs.omni_robot_model.
        motion_violation`: rigorous, from the env's own integrator and its speed and
        acceleration bounds)."""
        return model.motion_violation(
            self.task_spec, last, x1, x2, self._DIST[0], self._fp, self._ip, self._ser,
            self._held,
        )  # fmt: skip

    def _state_in_period(self, last: tuple[Any, ...], t: float) -> FloatArray:
        """(x1, x2, theta) at time t of the period ``last`` (same integrator as step)."""
        return np.array(model.state_in_period(last, t, self._DIST[0], self._fp, self._ip,
                                              self._ser))  # fmt: skip

    def _held_w(self, t: float, x1: float, x2: float, th: float) -> tuple[float, float, float]:
        v1, v2 = self._act[0, 0] * self.v_max, self._act[0, 1] * self.v_max
        return model.held_disturbance(self.disturbance_mode, self.barrier, self.task_spec.t_c,
                                      self.w_bar, t, x1, x2, th, v1, v2)  # fmt: skip

    def _parse_action(self, action: Any) -> tuple[float, float, float]:
        if type(action) is np.ndarray and action.shape == (3,) and action.dtype.kind == "f":
            a0, a1, a2 = action.tolist()
        else:
            try:
                arr = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(
                    f"action must be a numeric array of shape (3,), got {action!r}"
                ) from None
            if arr.shape != (3,):
                raise ValueError(f"action must have shape (3,), got shape {arr.shape}")
            a0, a1, a2 = arr.tolist()
        lim = 1.0 + ACTION_TOL
        if -lim <= a0 <= lim and -lim <= a1 <= lim and -lim <= a2 <= lim:
            return a0, a1, a2
        vals = (a0, a1, a2)
        bad = [i for i, v in enumerate(vals) if not math.isfinite(v)]
        if bad:
            raise ValueError(f"action must be finite, got {list(vals)} (component {bad[0]})")
        i = next(i for i, v in enumerate(vals) if not -lim <= v <= lim)
        raise ValueError(
            f"action component {i} = {vals[i]!r} is outside [-1, 1] (tolerance {ACTION_TOL}); "
            "actions are not clipped"
        )

    # =================================================================================
    # info
    # =================================================================================
    def _info(
        self, success: bool, cost: float, violated: bool, violation: str | None, b: float
    ) -> dict[str, Any]:
        z = self._row.z.tolist()
        ints = self._row.ints.tolist()
        reached = ints[model.I_REACHED] != 0
        return {
            "is_success": success,
            "cost": cost,
            "spec": {
                "reached": reached,
                "reach_time": z[model.Z_REACH_T] if reached else None,
                "violated": violated,
                "violation": violation,
                "min_clearance": z[model.Z_CLEAR],
                "b": b,
            },
            "stayed_in_target": reached and ints[model.I_LEFT] == 0,
            "t": self.t,
            "x": self._row.z[:3].copy(),
        }

    # =================================================================================
    # state access and analysis helpers
    # =================================================================================
    @property
    def state(self) -> FloatArray:
        """Copy of the physical state (x1, x2, theta)."""
        return self._Z[0, :3].copy()

    @property
    def position(self) -> FloatArray:
        """Copy of the position (x1, x2)."""
        return self._Z[0, :2].copy()

    @property
    def max_steps(self) -> int:
        """Steps per episode: t_c / control_period."""
        return self._n_steps

    def trajectory(self, n_sub: int = 20) -> tuple[FloatArray, FloatArray]:
        """Times (n_sub + 1,) and states (n_sub + 1, 3) at t_k + j dt / n_sub, j = 0..n_sub,
        over the last control period (same integrator; the last row equals the current
        state bitwise). For checking the continuous trajectory between control instants."""
        if self._last is None:
            raise RuntimeError("trajectory() needs at least one step() since the last reset()")
        if not (isinstance(n_sub, numbers.Integral) and n_sub >= 1):
            raise ValueError(f"n_sub must be a positive int, got {n_sub!r}")
        last = self._last
        t0, t1 = last[3], last[4]
        h = t1 - t0
        times = [t0 + h * j / n_sub for j in range(n_sub)]
        states = [tuple(last[:3])]
        for tj in times[1:]:
            states.append(tuple(self._state_in_period(last, tj)))
        states.append(tuple(self._Z[0, :3].tolist()))
        return np.array([*times, t1]), np.array(states)

    def barrier_value(self) -> float:
        """b(t, x) at the current time and position."""
        return float(self._Z[0, model.Z_B])

    # =================================================================================
    # shield protocol
    # =================================================================================
    def shield_time(self) -> float:
        return self.t

    def shield_state(self) -> tuple[FloatArray, FloatArray]:
        """(x, p): the plant state row (x1, x2, theta) and the (empty) parameter row:
        read-only views of the env's state (they follow it; copy to keep one)."""
        return self._x_row, _NO_PARAMS

    def _bind_views(self) -> None:
        # a read-only view of the state row: the shield reads it every step without a copy
        self._x_row = self._Z[0, :3]
        self._x_row.flags.writeable = False
        # row 0 of the model's arrays, indexed once (a step reads and writes each of them)
        self._row = _Row(self._Z[0], self._I[0], self._F[0], self._R[0], self._old[0],
                         self._act[0], self._obs[0])  # fmt: skip

    def shield_output(self) -> tuple[FloatArray, None]:
        return self._Z[0, :2].copy(), None

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]:
        """(f, g) of y_dot = f + g u (:func:`sttcbf_gym.plants.omni_robot_dynamics`)."""
        f, g = np.zeros(2), np.zeros((2, 3))
        plants.omni_robot_dynamics(self._Z[0, :3], _NO_PARAMS, f, g)
        return f, g

    def action_to_input(self, action: FloatArray) -> FloatArray:
        return np.asarray(action, dtype=np.float64) * self._scale

    def input_to_action(self, u: FloatArray) -> FloatArray:
        return np.asarray(u, dtype=np.float64) / self._scale

    def shield_predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Nominal (w = 0) positions at offsets ``taus`` under the held input u = (v1, v2,
        omega) and the per-axis bound on |x_i_dot|
        (:func:`sttcbf_gym.plants.omni_robot_predict`)."""
        uu = np.asarray(u, dtype=np.float64).reshape(-1)
        if uu.shape != (3,):
            raise ValueError(f"u must have shape (3,), got {np.shape(u)}")
        tau = np.ascontiguousarray(taus, dtype=np.float64).reshape(-1)
        pos, V, A = np.empty((tau.size, 2)), np.empty(2), np.empty(2)
        plants.omni_robot_predict(self._Z[0, :3], _NO_PARAMS, uu, self.control_period,
                                  tau, pos, V, A)  # fmt: skip
        return pos, V

    # =================================================================================
    # rendering
    # =================================================================================
    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to the constructor"
            )
            return None
        if self._view is None:
            self._view = RobotView(interactive=self.render_mode == "human")
        self._view.draw(
            self.task_spec, self.tube, self.t, tuple(self._Z[0, :3].tolist()), self._history,
            self.barrier_value(), self.a1, self.a2,
        )
        if self.render_mode == "rgb_array":
            return self._view.rgb()
        self._view.show(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._view is not None:
            self._view.close()
            self._view = None
        super().close()

    # the picture is a cache of matplotlib objects: copies and pickles draw their own
    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_view": None, "_x_row": None, "_row": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a copied view would no longer follow the state: bind it again
        self.__dict__.update(state)
        self._bind_views()
