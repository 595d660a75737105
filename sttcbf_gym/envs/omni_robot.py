"""Omnidirectional mobile robot under a prescribed-time reach-avoid-stay task (paper, Sec. 4.1).

The robot of the paper's "Mobile Robot" case study: planar position (x1, x2), heading
x3 = theta, body-frame velocity inputs (v1, v2) and turn rate omega, and an unknown bounded
disturbance w(t). See :class:`OmniRobotPTRASEnv`.
"""

from __future__ import annotations

import itertools
import math
import numbers
from bisect import bisect_right
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.polynomial.legendre import leggauss
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import plants
from sttcbf_gym.barrier import STTBarrier, initial_radius, validate_parameters
from sttcbf_gym.disturbance import (
    DisturbanceFn,
    check_disturbance_mode,
    checked_user_disturbance,
    hold_times,
    worst_case,
)
from sttcbf_gym.envs.layouts import default_spec, random_obstacles, with_obstacles
from sttcbf_gym.envs.motion_check import MotionCheck, check_motion
from sttcbf_gym.envs.robot_view import RobotView, check_human_display, human_mode_available
from sttcbf_gym.spec import Box, Spec
from sttcbf_gym.tube import (
    DEGREE,
    InfeasibleSpecError,
    Tube,
    start_partition,
)
from sttcbf_gym.validation import check_bool as _check_bool
from sttcbf_gym.validation import check_keys, strict_keywords
from sttcbf_gym.validation import check_real as _check_real
from sttcbf_gym.viability import synthesis_bounds, synthesize_viable_tube

__all__ = ["OBS_NAMES", "OmniRobotPTRASEnv", "default_spec"]

FloatArray = NDArray[np.float64]

_SQRT2 = math.sqrt(2.0)
_NO_PARAMS = np.zeros(0)
_TWO_PI = 2.0 * math.pi
# Gauss-Legendre rule mapped to [0, 1]: (node, weight) pairs (5 nodes, exact to degree 9).
_GL_X, _GL_W = leggauss(5)
_GL: tuple[tuple[float, float], ...] = tuple(
    (0.5 * (1.0 + float(x)), 0.5 * float(w))
    for x, w in zip(_GL_X, _GL_W)  # noqa: B905
)
_ACTION_TOL = 1e-6
_N_HARMONICS = 3
# largest harmonic frequency of the random disturbance (rad/s): |w_j_dot| <= it * w_bar
_MAX_HARMONIC_OMEGA = 3.0
_MAX_LAYOUT_TRIES = 20
_MAX_X0_TRIES = 20
_MAX_X0_DRAWS = 1000
_X0_SAMPLING = ("uniform", "barrier")
# Tubes for cells of starts, shared by every env instance with the same task and options
# (key: task JSON, synthesis options, cell index). Bounded: oldest entries are dropped.
_START_TUBES: dict[tuple[Any, ...], Any] = {}
_START_TUBES_MAX = 4096

#: names of the observation entries, in order
OBS_NAMES: tuple[str, ...] = (
    "x1_norm",
    "x2_norm",
    "sin_theta",
    "cos_theta",
    "t_over_tc",
    "e1",
    "e2",
    "r1_norm",
    "r2_norm",
    "c1_dot_norm",
    "c2_dot_norm",
    "b",
    "dx1_target_norm",
    "dx2_target_norm",
)
_OBS_LOW = np.array([-1, -1, -1, -1, 0, -3, -3, 0, 0, -1, -1, -1, -1, -1], dtype=np.float32)
_OBS_HIGH = np.array([1, 1, 1, 1, 1, 3, 3, 1, 1, 1, 1, 1, 1, 1], dtype=np.float32)


class _TubeTable:
    """Per-span cubic coefficients of the tube centre c and half-width r, as Python floats.

    Built from the public :meth:`Tube.evaluate` (values and first two derivatives at each
    span's start, second derivative at its midpoint); evaluation mirrors
    :meth:`Tube.evaluate_scalar` (the tube is held, with zero derivatives, outside [0, t_c]).
    """

    __slots__ = ("rows", "starts", "t_c")

    def __init__(self, tube: Tube) -> None:
        if tube.n != 2:
            raise ValueError(f"the omni robot needs a 2-D tube, got n = {tube.n}")
        K = tube.n_spans
        starts = np.asarray(tube.knots[DEGREE : DEGREE + K], dtype=np.float64)
        ends = np.asarray(tube.knots[DEGREE + 1 : DEGREE + K + 1], dtype=np.float64)
        mids = 0.5 * (starts + ends)
        y, yd, ydd = tube.evaluate(starts, order=2)
        ydd_mid = tube.evaluate(mids, order=2)[2]
        a3 = (ydd_mid - ydd) / (6.0 * (mids - starts))[:, None]
        coef = np.stack([y, yd, 0.5 * ydd, a3], axis=1)  # (K, 4, 4): span, power, column
        lo, hi = coef[:, :, :2], coef[:, :, 2:]
        c = 0.5 * (hi + lo)
        r = 0.5 * (hi - lo)
        # row: c1 a0..a3, c2 a0..a3, r1 a0..a3, r2 a0..a3
        flat = np.concatenate([c[:, :, 0], c[:, :, 1], r[:, :, 0], r[:, :, 1]], axis=1)  # (K, 16)
        self.rows: list[list[float]] = flat.tolist()
        self.starts: list[float] = starts.tolist()
        self.t_c = float(tube.t_c)

    def __call__(self, t: float) -> tuple[float, float, float, float, float, float]:
        """(c1, c2, r1, r2, c1_dot, c2_dot) at time t."""
        starts = self.starts
        if t <= 0.0:
            s, u, inside = 0, 0.0, t == 0.0
        elif t >= self.t_c:
            s = len(starts) - 1
            u, inside = self.t_c - starts[s], t == self.t_c
        else:
            s = bisect_right(starts, t) - 1
            u, inside = t - starts[s], True
        (p0, p1, p2, p3, q0, q1, q2, q3, r0, r1, r2, r3, s0, s1, s2, s3) = self.rows[s]
        c1 = p0 + u * (p1 + u * (p2 + u * p3))
        c2 = q0 + u * (q1 + u * (q2 + u * q3))
        rr1 = r0 + u * (r1 + u * (r2 + u * r3))
        rr2 = s0 + u * (s1 + u * (s2 + u * s3))
        if inside:
            cd1 = p1 + u * (2.0 * p2 + 3.0 * u * p3)
            cd2 = q1 + u * (2.0 * q2 + 3.0 * u * q3)
        else:
            cd1 = cd2 = 0.0
        return c1, c2, rr1, rr2, cd1, cd2


# the options of reset(options=...) (the vector env adds "reset_mask")
RESET_OPTIONS: tuple[str, ...] = ("x0", "theta0")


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
    :mod:`sttcbf_gym.protocol`, plus the optional ``shield_speed_bound(u)`` (||(v1, v2)||
    per axis) and ``shield_accel_bound(u)`` (|omega| ||(v1, v2)|| per axis) that the shield
    uses when present. The task spec is ``task_spec`` (``env.spec`` is Gymnasium's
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
        # -- arguments -------------------------------------------------------------------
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

        # -- derived constants -----------------------------------------------------------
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
        self.observation_space = spaces.Box(_OBS_LOW, _OBS_HIGH, dtype=np.float32)

        # -- task and base tube ----------------------------------------------------------
        self._base_spec = spec
        try:
            if tube is not None:
                if not isinstance(tube, Tube) or tube.spec != spec:
                    raise ValueError("tube must be a Tube synthesized for this env's spec")
                if self.random_layout:
                    raise ValueError("tube= cannot be combined with random_layout=True")
            # the task's tube decides: if it meets the shield's viability conditions, so
            # must every tube synthesized later (start cells, layouts); if not (e.g. a long
            # control period), the shield refuses it at reset, naming the inequality
            self._require_viable = False
            base_tube = tube if tube is not None else self._synthesize(spec, None)
            report = base_tube.info.get("viability")
            self._require_viable = bool(report is not None and report.ok)
        except InfeasibleSpecError as exc:
            raise InfeasibleSpecError(f"spec: {exc}") from exc
        self._base_tube = base_tube
        self._base_table = _TubeTable(base_tube)
        # starts where the cached tube gives b(0, x0) below the threshold use a tube made
        # for their cell of a partition of S (synthesized on first use, then cached)
        rho0 = initial_radius(self.a1, self.a2, 2)
        self._start_edges = [
            # 0.9 rho_0: the LP keeps small guards, so cells must not sit on the limit
            e.tolist() for e in start_partition(S, max(self.x0_margin, 1e-4), 0.9 * rho0)
        ]
        self._start_key = (
            spec.to_json(), self.tube_min_width, self.tube_max_rate, self.tube_clearance,
            self.a1, self.a2,
            # what the viability check of a cell tube depends on
            self.v_max, self.disturbance_bound, self.control_period, self._require_viable,
            # the cells themselves (x0_margin moves them): an index means nothing without them
            tuple(tuple(e) for e in self._start_edges),
        )
        self._layout_spec = spec
        self._layout_tube = base_tube
        self._layout_table = self._base_table
        self._set_task(spec, base_tube, self._base_table)

        # -- statistics ------------------------------------------------------------------
        self.reset_count = 0
        self.tube_resynthesized = 0
        self.x0_resampled = 0
        self.layouts_rejected = 0

        # -- episode state (set by reset) ------------------------------------------------
        self._x1 = self._x2 = self._th = 0.0
        self._k = 0
        self.t = 0.0
        self._ready = False
        self._done = False
        self._last: tuple[float, ...] | None = None
        self._set_disturbance(
            np.zeros((3, _N_HARMONICS)), np.ones((3, _N_HARMONICS)), np.zeros((3, _N_HARMONICS))
        )
        self._history: list[tuple[float, float]] = []
        self._view: RobotView | None = None

    # =================================================================================
    # setup helpers
    # =================================================================================
    def _synthesize(
        self, spec: Spec, x0: FloatArray | None, x0_box: Box | None = None
    ) -> Tube:
        """A tube that meets the shield's viability conditions (TubeNotViableError, an
        InfeasibleSpecError, otherwise)."""
        return synthesize_viable_tube(
            spec,
            v_auth=self.v_max,
            w_bar=self.disturbance_bound,
            dt=self.control_period,
            a1=self.a1,
            a2=self.a2,
            max_rate=self.tube_max_rate,
            rate_factors=(1.0,),
            require=self._require_viable,
            x0=x0,
            x0_box=x0_box,
            min_width=self.tube_min_width,
            clearance=self.tube_clearance,
        )

    def _set_task(self, spec: Spec, tube: Tube, table: _TubeTable) -> None:
        self.task_spec = spec
        self.tube = tube
        self.barrier = STTBarrier(tube, self.a1, self.a2)
        self._table = table
        X, T = spec.X, spec.target_set
        self._X = (*X.lower.tolist(), *X.upper.tolist())
        self._T = (*T.lower.tolist(), *T.upper.tolist())
        xc = X.center.tolist()
        xs = X.size.tolist()
        self._X_c = (xc[0], xc[1])
        self._X_inv_half = (2.0 / xs[0], 2.0 / xs[1])
        self._X_inv = (1.0 / xs[0], 1.0 / xs[1])
        tc = T.center.tolist()
        self._T_c = (tc[0], tc[1])
        self._unsafe = [
            (*u.box.lower.tolist(), *u.box.upper.tolist(), *u.velocity.tolist(), u.t_start, u.t_end)
            for u in spec.unsafe
        ]
        self._static_boxes: list[tuple[float, float, float, float]] | None = None
        if all(u.is_static for u in spec.unsafe):
            self._static_boxes = [
                (*u.box.lower.tolist(), *u.box.upper.tolist()) for u in spec.unsafe
            ]
        self._inv_t_c = 1.0 / spec.t_c

    def _set_disturbance(self, c: FloatArray, om: FloatArray, ph: FloatArray) -> None:
        """Store w_j = sum_m A_jm sin(om_jm t + ph_jm) and its integral coefficients."""
        amp = self.w_bar * c
        self._w_on = self.w_bar > 0.0
        self._w_amp = amp.tolist()
        self._w_om = om.tolist()
        self._w_ph = ph.tolist()
        # B_jm = A_jm / om_jm: int_{t0}^{t1} w_j = sum_m B_jm (cos(om t0 + ph) - cos(om t1 + ph))
        self._w_int = (amp / om).tolist()
        # flat (B, om, ph) of all 9 harmonics for the hot path: components 1, 2, 3
        self._w_flat = tuple(
            v
            for j in range(3)
            for m in range(_N_HARMONICS)
            for v in (self._w_int[j][m], self._w_om[j][m], self._w_ph[j][m])
        )
        self._w_cos = self._harmonic_cos(0.0)

    def disturbance_state(self) -> tuple[Any, ...]:
        """The random disturbance's stored coefficients (for :meth:`set_disturbance_state`)."""
        return (
            self._w_on, self._w_amp, self._w_om, self._w_ph, self._w_int, self._w_flat,
            self._w_cos,
        )

    def set_disturbance_state(self, state: tuple[Any, ...]) -> None:
        (
            self._w_on, self._w_amp, self._w_om, self._w_ph, self._w_int, self._w_flat,
            self._w_cos,
        ) = state

    def _harmonic_cos(self, t: float) -> tuple[float, ...]:
        """cos(om_jm t + ph_jm) for the 9 harmonics (the disturbance integral's end terms)."""
        f = self._w_flat
        cos = math.cos
        return tuple(cos(f[i + 1] * t + f[i + 2]) for i in range(0, 27, 3))

    # =================================================================================
    # disturbance
    # =================================================================================
    def disturbance(self, t: ArrayLike) -> FloatArray:
        """w(t) of the current episode, shape ``t.shape + (3,)`` (vectorized, for analysis)."""
        tt = np.asarray(t, dtype=np.float64)[..., None, None]
        amp, om, ph = (np.asarray(v) for v in (self._w_amp, self._w_om, self._w_ph))
        return np.sum(amp * np.sin(om * tt + ph), axis=-1)

    def disturbance_integral(self, t0: float, t1: float) -> FloatArray:
        """int_{t0}^{t1} w(s) ds (closed form), shape (3,)."""
        k0, k1 = self._harmonic_cos(t0), self._harmonic_cos(t1)
        f = self._w_flat
        W = [f[3 * i] * (k0[i] - k1[i]) for i in range(9)]
        return np.array([W[0] + W[1] + W[2], W[3] + W[4] + W[5], W[6] + W[7] + W[8]])

    # =================================================================================
    # integration
    # =================================================================================
    def _propagate(
        self,
        x1: float,
        x2: float,
        th: float,
        t0: float,
        t1: float,
        v1: float,
        v2: float,
        om: float,
    ) -> tuple[float, float, float]:
        """State at t1 from (x1, x2, th) at t0 under the held input (v1, v2, om)."""
        k0 = self._harmonic_cos(t0) if self._w_on else ()
        return self._propagate_k(x1, x2, th, t0, t1, v1, v2, om, k0)[:3]

    def _propagate_k(
        self,
        x1: float,
        x2: float,
        th: float,
        t0: float,
        t1: float,
        v1: float,
        v2: float,
        om: float,
        k0: tuple[float, ...],
    ) -> tuple[float, float, float, tuple[float, ...]]:
        """:meth:`_propagate` given the harmonics' cosines k0 at t0; also returns them at t1.

        theta(s) = th + om s + W3(t0, t0 + s) is closed form; int_0^h R(theta(s)) (v1, v2) ds
        uses the Gauss-Legendre rule; the position's disturbance integral is closed form.
        """
        h = t1 - t0
        cos, sin = math.cos, math.sin
        sx = sy = 0.0
        if self._w_on:
            (
                a0, o0, q0, a1, o1, q1, a2, o2, q2,
                b0, u0, r0, b1, u1, r1, b2, u2, r2,
                c0, w0, s0, c1, w1, s1, c2, w2, s2,
            ) = self._w_flat  # fmt: skip
            (k10, k11, k12, k20, k21, k22, k30, k31, k32) = k0
            base3 = th + c0 * k30 + c1 * k31 + c2 * k32
            for u, wt in _GL:
                s = u * h
                ts = t0 + s
                ang = (
                    base3
                    + om * s
                    - (c0 * cos(w0 * ts + s0) + c1 * cos(w1 * ts + s1) + c2 * cos(w2 * ts + s2))
                )
                sx += wt * cos(ang)
                sy += wt * sin(ang)
            e10, e11, e12 = cos(o0 * t1 + q0), cos(o1 * t1 + q1), cos(o2 * t1 + q2)
            e20, e21, e22 = cos(u0 * t1 + r0), cos(u1 * t1 + r1), cos(u2 * t1 + r2)
            e30, e31, e32 = cos(w0 * t1 + s0), cos(w1 * t1 + s1), cos(w2 * t1 + s2)
            W1 = a0 * (k10 - e10) + a1 * (k11 - e11) + a2 * (k12 - e12)
            W2 = b0 * (k20 - e20) + b1 * (k21 - e21) + b2 * (k22 - e22)
            W3 = c0 * (k30 - e30) + c1 * (k31 - e31) + c2 * (k32 - e32)
            k1 = (e10, e11, e12, e20, e21, e22, e30, e31, e32)
        else:
            for u, wt in _GL:
                ang = th + om * (u * h)
                sx += wt * cos(ang)
                sy += wt * sin(ang)
            W1 = W2 = W3 = 0.0
            k1 = k0
        C = sx * h
        S = sy * h
        return (
            x1 + (C * v1 - S * v2) + W1,
            x2 + (S * v1 + C * v2) + W2,
            th + om * h + W3,
            k1,
        )

    def _time_of(self, k: int) -> float:
        return self.task_spec.t_c if k >= self._n_steps else k * self.control_period

    # =================================================================================
    # gymnasium API
    # =================================================================================
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        x0_opt: FloatArray | None = None
        th_opt: float | None = None
        if options:
            check_keys("reset option", options, RESET_OPTIONS)
            if options.get("theta0") is not None:
                th_opt = _check_real("options['theta0']", options["theta0"])
            if options.get("x0") is not None:
                x0_opt = self._check_x0(options["x0"])

        # -- layout ----------------------------------------------------------------------
        if self.random_layout:
            self._sample_layout(rng)
        spec, tube, table = self._layout_spec, self._layout_tube, self._layout_table

        # -- initial state ---------------------------------------------------------------
        S = spec.initial_set
        s_lo, s_hi = S.lower + self.x0_margin, S.upper - self.x0_margin
        resynth = False
        for attempt in range(_MAX_X0_TRIES):
            x0 = x0_opt if x0_opt is not None else self._sample_x0(rng, s_lo, s_hi, table)
            if self._b_table(table, 0.0, float(x0[0]), float(x0[1])) >= self._b_threshold:
                use_tube, use_table = tube, table
                break
            if self._fixed_tube:  # never replaced: the start must suit it
                if x0_opt is not None:
                    raise ValueError(self._low_start_message(x0, table))
                self.x0_resampled += 1
                if attempt == _MAX_X0_TRIES - 1:
                    raise RuntimeError(f"reset: {self._low_start_message(x0, table)}")
                continue
            if not self.random_layout:
                cached, made = self._start_tube(x0)
                if cached is not None:
                    use_tube, use_table = cached
                    resynth = made
                    break
                if x0_opt is None and self._require_viable and self._cell_has_no_tube(x0):
                    # no viable tube holds this start cell: draw again rather than
                    # synthesize (and check) a tube for this one start at every reset
                    self.x0_resampled += 1
                    if attempt == _MAX_X0_TRIES - 1:
                        raise RuntimeError(
                            f"reset: {_MAX_X0_TRIES} sampled starts fell in cells of S without "
                            "a tube that meets the shield's viability conditions"
                        )
                    continue
            try:
                use_tube = self._synthesize(spec, x0)
            except InfeasibleSpecError as exc:
                if x0_opt is not None:
                    raise ValueError(
                        f"options['x0'] = {x0.tolist()}: no certified tube starts there "
                        f"with b(0, x0) >= {self._b_threshold:.4g} ({exc})"
                    ) from exc
                self.x0_resampled += 1
                if attempt == _MAX_X0_TRIES - 1:
                    raise RuntimeError(
                        f"reset: no certified tube found for {_MAX_X0_TRIES} sampled initial "
                        f"positions in S {S!r}; last failure: {exc}"
                    ) from exc
                continue
            use_table = _TubeTable(use_tube)
            resynth = True
            break
        th0 = th_opt if th_opt is not None else float(rng.uniform(-math.pi, math.pi))
        c = rng.dirichlet(np.ones(_N_HARMONICS), size=3)
        om = rng.uniform(0.5, _MAX_HARMONIC_OMEGA, size=(3, _N_HARMONICS))
        ph = rng.uniform(0.0, _TWO_PI, size=(3, _N_HARMONICS))
        self._set_disturbance(c, om, ph)
        self.reset_count += 1
        self.tube_resynthesized += int(resynth)
        if use_tube is not self.tube or spec is not self.task_spec:
            self._set_task(spec, use_tube, use_table)

        self._x1, self._x2, self._th = float(x0[0]), float(x0[1]), th0
        self._k = 0
        self.t = 0.0
        self._ready = True
        self._done = False
        self._last = None
        self._reached = False
        self._reach_time: float | None = None
        self._left_T = False
        self._d_prev = math.hypot(self._x1 - self._T_c[0], self._x2 - self._T_c[1])
        self._min_clear = self._clearance(self._x1, self._x2, 0.0)
        self._history = [(self._x1, self._x2)] if self.render_mode is not None else []
        obs, b = self._observe()
        info = self._info(False, 0.0, False, None, b)
        info["tube_resynthesized"] = resynth
        if self.render_mode == "human":
            self.render()
        return obs, info

    def _low_start_message(self, x0: FloatArray, table: _TubeTable) -> str:
        b0 = self._b_table(table, 0.0, float(x0[0]), float(x0[1]))
        return (
            f"start x0 = {x0.tolist()} has b(0, x0) = {b0:.4g} < {self._b_threshold:.4g} (the "
            "start threshold x0_barrier_threshold) on the given tube=; starts must lie where it "
            "certifies them"
        )

    def _cell_has_no_tube(self, x0: FloatArray) -> bool:
        """x0's start cell was tried and has no (viable) tube."""
        idx = []
        for i, edges in enumerate(self._start_edges):
            j = bisect_right(edges, float(x0[i])) - 1
            if not 0 <= j < len(edges) - 1:
                return False
            idx.append(j)
        key = (*self._start_key, tuple(idx))
        return key in _START_TUBES and _START_TUBES[key] is None

    def _start_tube(self, x0: FloatArray) -> tuple[tuple[Tube, _TubeTable] | None, bool]:
        """The cached tube of x0's start cell (synthesized now if new); None outside cells."""
        idx = []
        for i, edges in enumerate(self._start_edges):
            j = bisect_right(edges, float(x0[i])) - 1
            if not 0 <= j < len(edges) - 1:
                return None, False
            idx.append(j)
        key = (*self._start_key, tuple(idx))
        if key in _START_TUBES:
            return _START_TUBES[key], False
        cell = Box(
            [self._start_edges[i][j] for i, j in enumerate(idx)],
            [self._start_edges[i][j + 1] for i, j in enumerate(idx)],
        )
        try:
            tube = self._synthesize(self._base_spec, None, cell)
            entry: tuple[Tube, _TubeTable] | None = (tube, _TubeTable(tube))
        except InfeasibleSpecError:
            entry = None  # fall back to a tube for this x0 alone
        if len(_START_TUBES) >= _START_TUBES_MAX:
            _START_TUBES.pop(next(iter(_START_TUBES)))
        _START_TUBES[key] = entry
        return entry, entry is not None

    def _sample_x0(
        self, rng: np.random.Generator, lo: FloatArray, hi: FloatArray, table: _TubeTable
    ) -> FloatArray:
        """Uniform in the open box (lo, hi); with ``x0_sampling="barrier"``, uniform in its
        part where b(0, x0) >= the threshold on the cached tube (rejection sampling)."""
        barrier = self.x0_sampling == "barrier"
        for _ in range(_MAX_X0_DRAWS):
            x0 = rng.uniform(lo, hi)
            if not (np.all(x0 > lo) and np.all(x0 < hi)):
                continue
            if not barrier:
                return x0
            if self._b_table(table, 0.0, float(x0[0]), float(x0[1])) >= self._b_threshold:
                return x0
        return x0

    def _check_x0(self, x0: Any) -> FloatArray:
        try:
            arr = np.asarray(x0, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"options['x0'] must be a numeric vector, got {x0!r}") from None
        if arr.shape != (2,):
            raise ValueError(f"options['x0'] must have shape (2,), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"options['x0'] must be finite, got {arr.tolist()}")
        S = self._layout_spec.initial_set
        if not (np.all(arr > S.lower) and np.all(arr < S.upper)):
            raise ValueError(
                f"options['x0'] = {arr.tolist()} is not strictly inside the initial set {S!r}"
            )
        return arr

    def _sample_layout(self, rng: np.random.Generator) -> None:
        base = self._base_spec
        margin = max(0.05 * float(base.X.size.min()), 2.0 * self.tube_clearance)
        last: Exception | None = None
        for _ in range(_MAX_LAYOUT_TRIES):
            boxes = random_obstacles(rng, base, self.n_obstacles, margin=margin)
            spec = with_obstacles(base, boxes)
            try:
                tube = self._synthesize(spec, None)
            except InfeasibleSpecError as exc:
                last = exc
                self.layouts_rejected += 1
                continue
            self._layout_spec, self._layout_tube = spec, tube
            self._layout_table = _TubeTable(tube)
            return
        raise RuntimeError(
            f"random_layout: no feasible layout of {self.n_obstacles} obstacles found in "
            f"{_MAX_LAYOUT_TRIES} attempts (tube synthesis failed each time; last: {last})"
        )

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        a0, a1, a2 = self._parse_action(action)
        v1 = a0 * self.v_max
        v2 = a1 * self.v_max
        om = a2 * self.omega_max
        k1 = self._k + 1
        t0 = self.t
        t1 = self._time_of(k1)
        x0_1, x0_2, th = self._x1, self._x2, self._th
        if self._held:
            knots = self._held_plan(x0_1, x0_2, th, t0, t1, v1, v2, om)
            x1, x2, th = knots[-1][1:4]
        else:
            knots = None
            x1, x2, th, self._w_cos = self._propagate_k(
                x0_1, x0_2, th, t0, t1, v1, v2, om, self._w_cos
            )
        self._last = (x0_1, x0_2, self._th, t0, t1, v1, v2, om, knots)
        self._x1, self._x2, self._th = x1, x2, th
        self._k = k1
        self.t = t1
        if self.render_mode is not None:
            self._history.append((x1, x2))

        # -- spec ------------------------------------------------------------------------
        X = self._X
        violation: str | None = None
        if x1 < X[0] or x2 < X[1] or x1 > X[2] or x2 > X[3]:
            violation = "outside_X"
        if self._unsafe:
            inside, d = self._unsafe_scan(x1, x2, t1)
            if d < self._min_clear:
                self._min_clear = d
            if inside and violation is None:
                violation = "unsafe"
        if violation is None:
            violation = self.between_instant_violation(self._last, x1, x2)
            if violation == "unsafe":
                self._min_clear = 0.0
        T = self._T
        in_T = T[0] <= x1 <= T[2] and T[1] <= x2 <= T[3]
        if in_T and not self._reached:
            self._reached = True
            self._reach_time = t1
        elif self._reached and not in_T:
            self._left_T = True
        at_tc = k1 >= self._n_steps

        # -- reward and episode end ------------------------------------------------------
        d_now = math.hypot(x1 - self._T_c[0], x2 - self._T_c[1])
        reward = (self._d_prev - d_now) - 0.01 * (v1 * v1 + v2 * v2 + om * om) * (t1 - t0)
        self._d_prev = d_now
        success = False
        if violation is not None:
            reward -= 10.0
            terminated = True
        elif self.stay_until_tc:
            # the spec: in T at t_c (staying in T since the first arrival is reported apart)
            terminated = False
            success = at_tc and in_T
        else:
            success = in_T
            terminated = in_T
        if success:
            reward += 10.0
            terminated = True
        truncated = at_tc and not terminated
        if terminated or truncated:
            self._done = True
        obs, b = self._observe()
        cost = 1.0 if violation is not None else 0.0
        info = self._info(success, cost, violation is not None, violation, b)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    # =================================================================================
    # the motion between control instants
    # =================================================================================
    def _speed_bound(self, th: float, v1: float, v2: float, om: float) -> tuple[float, float]:
        """Per-axis bound on |x_i_dot| over the hold: ||(v1, v2)|| + w_bar; without turning
        and disturbance the velocity is constant, so it is exact (the chord is the motion)."""
        if om == 0.0 and self.w_bar == 0.0:
            c, s = math.cos(th), math.sin(th)
            return abs(c * v1 - s * v2), abs(s * v1 + c * v2)
        sp = math.hypot(v1, v2) + self.w_bar
        return sp, sp

    def _accel_bound(self, v1: float, v2: float, om: float) -> float | None:
        """Bound on |x_i_ddot| under the random (smooth) disturbance, None when it is held:
        x_ddot = theta_dot R(theta + pi/2) (v1, v2) + w_dot, |theta_dot| <= |om| + w_bar and
        |w_j_dot| <= w_bar * _MAX_HARMONIC_OMEGA (the held modes jump: no bound)."""
        if self._held:
            return None
        return (abs(om) + self.w_bar) * math.hypot(v1, v2) + self.w_bar * _MAX_HARMONIC_OMEGA

    def _envelope_near(
        self,
        last: tuple[Any, ...],
        x1: float,
        x2: float,
        V: tuple[float, float],
        A: float | None,
    ) -> bool:
        """Whether the chord-and-margin envelope of the whole period (see
        :mod:`sttcbf_gym.envs.motion_check`) leaves X or meets an unsafe box's swept box."""
        x1a, x2a = last[0], last[1]
        h = last[4] - last[3]
        V1, V2 = V
        d1, d2 = x1 - x1a, x2 - x2a
        # m_i = h (V_i^2 - (d_i / h)^2) / (2 V_i) = ((V_i h)^2 - d_i^2) / (2 V_i h)
        m1 = max(((V1 * h) ** 2 - d1 * d1) / (2.0 * V1 * h), 0.0) if V1 > 0.0 else 0.0
        m2 = max(((V2 * h) ** 2 - d2 * d2) / (2.0 * V2 * h), 0.0) if V2 > 0.0 else 0.0
        if A is not None:  # (the interpolation error bound of a C^2 motion)
            m1 = min(m1, 0.125 * A * h * h)
            m2 = min(m2, 0.125 * A * h * h)
        lo1, hi1 = (x1a, x1) if d1 >= 0.0 else (x1, x1a)
        lo2, hi2 = (x2a, x2) if d2 >= 0.0 else (x2, x2a)
        lo1 -= m1
        hi1 += m1
        lo2 -= m2
        hi2 += m2
        X = self._X
        if lo1 < X[0] or lo2 < X[1] or hi1 > X[2] or hi2 > X[3]:
            return True
        if self._static_boxes is not None:
            for a1, a2, b1, b2 in self._static_boxes:
                if lo1 < b1 and a1 < hi1 and lo2 < b2 and a2 < hi2:
                    return True
            return False
        for (a1, a2, b1, b2), (c1, c2, e1, e2) in zip(  # noqa: B905
            self._boxes_at(last[3]), self._boxes_at(last[4])
        ):
            if (
                lo1 < max(b1, e1) and min(a1, c1) < hi1
                and lo2 < max(b2, e2) and min(a2, c2) < hi2
            ):
                return True
        return False

    def between_instant_violation(
        self, last: tuple[Any, ...], x1: float, x2: float
    ) -> str | None:
        """Violation of X or an unsafe box by the motion of the period ``last`` (the tuple
        :meth:`step` stores: start state, t0, t1, input, held-disturbance knots) ending at
        (x1, x2): None, "outside_X" or "unsafe".

        Rigorous (:func:`~sttcbf_gym.envs.motion_check.check_motion`): the env's own
        integrator gives the exact position at any time of the period (the bisection's
        samples), :meth:`_speed_bound` bounds the velocity and :meth:`_accel_bound` the
        acceleration between samples.
        """
        V = self._speed_bound(last[2], last[5], last[6], last[7])
        if not self._envelope_near(last, x1, x2, V, self._accel_bound(*last[5:8])):
            return None  # (then motion_violation finds none either: same envelope, tighter)
        return self.motion_violation(self.task_spec, last, x1, x2)

    def motion_violation(
        self, spec: Spec, last: tuple[Any, ...], x1: float, x2: float
    ) -> str | None:
        """:meth:`between_instant_violation` against ``spec`` without the envelope shortcut
        (the vector env calls it for its sub-envs, on their own specs and disturbances)."""
        x1a, x2a, th, t0, t1, v1, v2, om, _ = last
        V = self._speed_bound(th, v1, v2, om)
        A = self._accel_bound(v1, v2, om)
        chk: MotionCheck = check_motion(
            spec.X, spec.unsafe, (), t0, t1, (x1a, x2a), (x1, x2), V,
            position=lambda t: self._state_in_period(last, t)[:2],
            accel_bound=None if A is None else (A, A),
        )
        if chk.outside_X:
            return "outside_X"
        return "unsafe" if chk.unsafe else None

    def _state_in_period(self, last: tuple[Any, ...], t: float) -> FloatArray:
        """(x1, x2, theta) at time t of the period ``last`` (same integrator as step)."""
        x1, x2, th, t0, _, v1, v2, om, knots = last
        if knots is None:
            return np.array(self._propagate(x1, x2, th, t0, t, v1, v2, om))
        j = len(knots) - 2
        while j > 0 and knots[j][0] > t:
            j -= 1
        ta, y1, y2, yth, w = knots[j]
        return np.array(self._held_motion(y1, y2, yth, v1, v2, om, w, t - ta))

    # =================================================================================
    # held disturbances ("worst", callables)
    # =================================================================================
    @staticmethod
    def _held_motion(
        x1: float, x2: float, th: float, v1: float, v2: float, om: float,
        w: tuple[float, float, float], tau: float,
    ) -> tuple[float, float, float]:
        """Exact motion over tau under the input and a constant disturbance w: theta is
        linear, int_0^tau e^{i(th + k s)} ds = tau sinc(k tau / 2) e^{i(th + k tau / 2)}."""
        k = om + w[2]
        half = 0.5 * k * tau
        sinc = math.sin(half) / half if abs(half) > 1e-8 else 1.0 - half * half / 6.0
        C = tau * sinc * math.cos(th + half)
        S = tau * sinc * math.sin(th + half)
        return (
            x1 + (C * v1 - S * v2) + w[0] * tau,
            x2 + (S * v1 + C * v2) + w[1] * tau,
            th + k * tau,
        )

    def _held_w(
        self, t: float, x1: float, x2: float, th: float, v1: float, v2: float
    ) -> tuple[float, float, float]:
        """The held disturbance at (t, state): "worst" pushes against b (w_i = -w_bar
        sign(db/dx_i); the heading's w3 = -w_bar sign(b_x . R(theta + pi/2) (v1, v2)), the sign
        of its effect on b_dot), or the user's callable (validated)."""
        wb = self.w_bar
        if self.disturbance_mode == "worst":
            b_x = self.barrier.derivatives(min(t, self.task_spec.t_c), (x1, x2), order=1).b_x
            c, s = math.cos(th), math.sin(th)
            turn = float(b_x[0]) * (-s * v1 - c * v2) + float(b_x[1]) * (c * v1 - s * v2)
            w12 = worst_case(b_x, wb)
            return float(w12[0]), float(w12[1]), float(worst_case([turn], wb)[0])
        fn = self.disturbance_mode
        w = checked_user_disturbance(fn, t, np.array((x1, x2, th)), 3, wb)  # type: ignore[arg-type]
        return float(w[0]), float(w[1]), float(w[2])

    def _held_plan(
        self, x1: float, x2: float, th: float, t0: float, t1: float,
        v1: float, v2: float, om: float,
    ) -> list[tuple[Any, ...]]:
        """Knots (t_j, x1, x2, theta, w_j) of the period, w_j held on [t_j, t_j+1]."""
        times = hold_times(t0, t1)
        knots: list[tuple[Any, ...]] = []
        for ta, tb in itertools.pairwise(times):
            w = self._held_w(ta, x1, x2, th, v1, v2)
            knots.append((ta, x1, x2, th, w))
            x1, x2, th = self._held_motion(x1, x2, th, v1, v2, om, w, tb - ta)
        knots.append((t1, x1, x2, th, None))
        return knots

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
        lim = 1.0 + _ACTION_TOL
        if -lim <= a0 <= lim and -lim <= a1 <= lim and -lim <= a2 <= lim:
            return a0, a1, a2
        vals = (a0, a1, a2)
        bad = [i for i, v in enumerate(vals) if not math.isfinite(v)]
        if bad:
            raise ValueError(f"action must be finite, got {list(vals)} (component {bad[0]})")
        i = next(i for i, v in enumerate(vals) if not -lim <= v <= lim)
        raise ValueError(
            f"action component {i} = {vals[i]!r} is outside [-1, 1] (tolerance {_ACTION_TOL}); "
            "actions are not clipped"
        )

    # =================================================================================
    # observation, info, spec checks
    # =================================================================================
    @staticmethod
    def _b_of_error(e1: float, e2: float, a1: float, a2: float) -> float:
        z1 = a1 * e1 * math.tanh(a2 * e1)
        z2 = a1 * e2 * math.tanh(a2 * e2)
        m = z1 if z1 > z2 else z2
        return 1.0 - (m + math.log(math.exp(z1 - m) + math.exp(z2 - m))) / a1

    def _b_table(self, table: _TubeTable, t: float, x1: float, x2: float) -> float:
        c1, c2, r1, r2, _, _ = table(t)
        return self._b_of_error((x1 - c1) / r1, (x2 - c2) / r2, self.a1, self.a2)

    def _observe(self) -> tuple[NDArray[np.float32], float]:
        x1, x2, th, t = self._x1, self._x2, self._th, self.t
        c1, c2, r1, r2, cd1, cd2 = self._table(t)
        e1 = (x1 - c1) / r1
        e2 = (x2 - c2) / r2
        b = self._b_of_error(e1, e2, self.a1, self.a2)
        xc, xih, xi, tc = self._X_c, self._X_inv_half, self._X_inv, self._T_c
        iv = self._inv_v_max
        obs = np.array(
            (
                (x1 - xc[0]) * xih[0],
                (x2 - xc[1]) * xih[1],
                math.sin(th),
                math.cos(th),
                t * self._inv_t_c,
                -3.0 if e1 < -3.0 else (3.0 if e1 > 3.0 else e1),
                -3.0 if e2 < -3.0 else (3.0 if e2 > 3.0 else e2),
                r1 * xi[0],
                r2 * xi[1],
                cd1 * iv,
                cd2 * iv,
                -1.0 if b < -1.0 else (1.0 if b > 1.0 else b),
                (tc[0] - x1) * xi[0],
                (tc[1] - x2) * xi[1],
            ),
            dtype=np.float32,
        )
        # Inside X the position and target entries lie in [-1, 1]; the tube's half-width
        # (<= size(X) / 2) and centre speed (<= its rate bound < v_max) are always in range.
        X = self._X
        if x1 < X[0] or x2 < X[1] or x1 > X[2] or x2 > X[3]:
            np.clip(obs, _OBS_LOW, _OBS_HIGH, out=obs)
        return obs, b

    def _info(
        self, success: bool, cost: float, violated: bool, violation: str | None, b: float
    ) -> dict[str, Any]:
        return {
            "is_success": success,
            "cost": cost,
            "spec": {
                "reached": self._reached,
                "reach_time": self._reach_time,
                "violated": violated,
                "violation": violation,
                "min_clearance": self._min_clear,
                "b": b,
            },
            "stayed_in_target": self._reached and not self._left_T,
            "t": self.t,
            "x": np.array((self._x1, self._x2, self._th)),
        }

    def _boxes_at(self, t: float) -> list[tuple[float, float, float, float]]:
        """The unsafe boxes (lo1, lo2, hi1, hi2) at time t."""
        if self._static_boxes is not None:
            return self._static_boxes
        out = []
        for lo1, lo2, hi1, hi2, w1, w2, ts, te in self._unsafe:
            s = (ts if t < ts else (te if t > te else t)) - ts
            out.append((lo1 + s * w1, lo2 + s * w2, hi1 + s * w1, hi2 + s * w2))
        return out

    def _unsafe_scan(self, x1: float, x2: float, t: float) -> tuple[bool, float]:
        """(inside the interior of some unsafe box, Euclidean distance to the nearest one)."""
        inside = False
        best = math.inf
        for lo1, lo2, hi1, hi2 in self._boxes_at(t):
            d1 = lo1 - x1 if x1 < lo1 else (x1 - hi1 if x1 > hi1 else 0.0)
            d2 = lo2 - x2 if x2 < lo2 else (x2 - hi2 if x2 > hi2 else 0.0)
            if d1 == 0.0 and d2 == 0.0:
                best = 0.0
                if lo1 < x1 < hi1 and lo2 < x2 < hi2:
                    inside = True
            else:
                d = math.hypot(d1, d2)
                if d < best:
                    best = d
        return inside, best

    def _in_unsafe(self, x1: float, x2: float, t: float) -> bool:
        return self._unsafe_scan(x1, x2, t)[0]

    def _clearance(self, x1: float, x2: float, t: float) -> float:
        return self._unsafe_scan(x1, x2, t)[1]

    # =================================================================================
    # state access and analysis helpers
    # =================================================================================
    @property
    def state(self) -> FloatArray:
        """Copy of the physical state (x1, x2, theta)."""
        return np.array((self._x1, self._x2, self._th))

    @property
    def position(self) -> FloatArray:
        """Copy of the position (x1, x2)."""
        return np.array((self._x1, self._x2))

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
        states.append((self._x1, self._x2, self._th))
        return np.array([*times, t1]), np.array(states)

    def barrier_value(self) -> float:
        """b(t, x) at the current time and position (fast scalar path)."""
        return self._b_table(self._table, self.t, self._x1, self._x2)

    # =================================================================================
    # shield protocol
    # =================================================================================
    def shield_time(self) -> float:
        return self.t

    def shield_output(self) -> tuple[FloatArray, None]:
        return np.array((self._x1, self._x2)), None

    def shield_state(self) -> tuple[FloatArray, FloatArray]:
        """The plant state row (x1, x2, theta) and its (empty) parameter row."""
        return np.array((self._x1, self._x2, self._th)), _NO_PARAMS

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]:
        """(f, g) of y_dot = f + g u (:func:`sttcbf_gym.plants.omni_robot_dynamics`)."""
        f, g = np.zeros(2), np.zeros((2, 3))
        plants.omni_robot_dynamics(self.shield_state()[0], _NO_PARAMS, f, g)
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
        plants.omni_robot_predict(self.shield_state()[0], _NO_PARAMS, uu, self.control_period,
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
            self.task_spec, self.tube, self.t, (self._x1, self._x2, self._th), self._history,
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
        return {**self.__dict__, "_view": None}
