"""Multi-UAV payload transport: temporal waypoint navigation in pybullet (paper, Sec. 4.2).

A rigid payload carried by N quadrotors on passive 2-DOF gimbals (docs/theory.md §9) must visit
a sequence of waypoint boxes at prescribed times while avoiding box obstacles, flying in a
room. See :class:`MultiUAVPayloadEnv`; the vehicle model and its control stack live in
:mod:`sttcbf_gym.envs.uav_model`.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numba import njit
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import plants
from sttcbf_gym.barrier import STTBarrier, barrier_at, validate_parameters
from sttcbf_gym.envs.frames import has_display
from sttcbf_gym.envs.motion_check import MotionCheck, check_motion
from sttcbf_gym.envs.uav_model import (
    GRAVITY,
    STATE_P,
    STATE_Q,
    STATE_R,
    STATE_RU,
    STATE_V,
    STATE_W,
    ControllerGains,
    PayloadController,
    UAVPayloadParams,
    link_wrenches,
    rotor_wrenches,
    state_size,
    vehicle_state,
    write_urdf,
)
from sttcbf_gym.envs.uav_view import BoxStyle, Floor, FollowCamera, TranslucentBox
from sttcbf_gym.quiet import drop_lines
from sttcbf_gym.spec import Box, ReachWindow, Spec, SpecError, UnsafeBox
from sttcbf_gym.tube import InfeasibleSpecError, Tube, synthesize_tube
from sttcbf_gym.tube_eval import tube_eval
from sttcbf_gym.validation import check_keys, strict_keywords
from sttcbf_gym.validation import check_real as _real

# pybullet's C code prints its build time to stderr on import and "argv[0]=" to stdout on
# connect: drop exactly those lines, pass on anything else it says
_BUILD_TIME = "pybullet build time:"
_ARGV0 = "argv[0]="
with drop_lines(2, _BUILD_TIME):
    import pybullet as p
    from pybullet_utils.bullet_client import BulletClient

__all__ = [
    "CONTACT_SLACK",
    "DEFAULT_DISTURBANCE_BOUND",
    "OBS_NAMES",
    "MultiUAVPayloadEnv",
    "PayloadCourse",
    "TubeCentrePolicy",
    "default_course",
    "measure_tracking",
]

FloatArray = NDArray[np.float64]
_NO_PARAMS = np.zeros(0)

#: Per-axis bound w_bar (m/s^2) on the mismatch between the commanded and the achieved payload
#: acceleration, used as ``disturbance_bound`` by default: the measured pointwise maximum
#: (0.52) for commands that change by at most 0.5 m/s^2 per control step, times 1.15 (see
#: :func:`measure_tracking` and the class docstring, "Control stack").
DEFAULT_DISTURBANCE_BOUND = 0.6

#: Slack (m) added to the vehicle's collision radius when deciding that no contact is
#: possible: it covers Bullet's collision margins (0.04 m) and contact breaking threshold
#: (0.02 m) and the motion within one physics step (4 cm at 10 m/s) several times over.
CONTACT_SLACK = 0.25

#: names of the observation entries, in order
OBS_NAMES: tuple[str, ...] = (
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "qx",
    "qy",
    "qz",
    "qw",
    "wx",
    "wy",
    "wz",
    "t_over_tc",
    "dx_waypoint",
    "dy_waypoint",
    "dz_waypoint",
    "e1",
    "e2",
    "e3",
)

_ACTION_TOL = 1e-6
_VEL_BOUND = 10.0
_OMEGA_BOUND = 20.0
_E_BOUND = 5.0
# colours of the task's boxes in frames (and in the GUI)
_OBSTACLE_STYLE = BoxStyle((0.85, 0.2, 0.2), alpha=0.35)
_START_STYLE = BoxStyle((0.2, 0.4, 0.9), alpha=0.2)
_WAYPOINT_STYLE = BoxStyle((0.2, 0.75, 0.3), alpha=0.2, edge_alpha=0.6)
_CURRENT_STYLE = BoxStyle((0.1, 0.6, 0.2), alpha=0.3, edge_alpha=1.0)
_TUBE_STYLE = BoxStyle((1.0, 0.55, 0.0), alpha=0.12, edge_alpha=0.8)


# --------------------------------------------------------------------------------------------
# the course (physical geometry)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PayloadCourse:
    """Physical task geometry (metres, world frame, z up, floor at z = room_lower[2]).

    ``obstacles`` are physical boxes (lower, upper); waypoints and the start are positions of
    the payload centre with cube side ``waypoint_size`` / ``start_size``.
    """

    room_lower: tuple[float, float, float] = (0.0, 0.0, 0.0)
    room_upper: tuple[float, float, float] = (11.0, 4.0, 3.0)
    start: tuple[float, float, float] = (1.0, 1.2, 1.0)
    start_size: float = 0.6
    waypoints: tuple[tuple[float, float, float], ...] = (
        (3.8, 2.6, 1.6),
        (6.6, 1.2, 1.0),
        (9.4, 2.4, 1.5),
    )
    waypoint_size: float = 0.8
    obstacles: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
        ((2.2, 0.0, 0.0), (2.6, 4.0, 0.9)),  # low wall across the room: fly over it
        ((5.0, 0.0, 1.9), (5.4, 4.0, 3.0)),  # wall hanging from the ceiling: fly under it
        ((7.8, 0.0, 0.0), (8.2, 1.8, 3.0)),  # wall from the -y side: pass at high y
    )

    def to_dict(self) -> dict[str, Any]:
        return {
            "room_lower": list(self.room_lower),
            "room_upper": list(self.room_upper),
            "start": list(self.start),
            "start_size": self.start_size,
            "waypoints": [list(w) for w in self.waypoints],
            "waypoint_size": self.waypoint_size,
            "obstacles": [[list(lo), list(hi)] for lo, hi in self.obstacles],
        }


def default_course() -> PayloadCourse:
    """Three waypoints, one obstacle between each consecutive pair (module defaults)."""
    return PayloadCourse()


# --------------------------------------------------------------------------------------------
# tube cache (synthesis is the expensive part of construction)
# --------------------------------------------------------------------------------------------
@dataclass
class _CachedTube:
    tube: Tube
    seconds: float


_TUBE_CACHE: dict[str, _CachedTube] = {}
_MAX_START_DRAWS = 20
_TUBE_CACHE_MAX = 32


def _tube_for(spec: Spec, x0: FloatArray, opts: dict[str, Any]) -> tuple[Tube, float, bool]:
    key = json.dumps({"spec": spec.to_dict(), "x0": x0.tolist(), **opts}, sort_keys=True)
    hit = _TUBE_CACHE.get(key)
    if hit is not None:
        return hit.tube, hit.seconds, True
    t0 = time.perf_counter()
    tube = synthesize_tube(spec, x0=x0, **opts)
    sec = time.perf_counter() - t0
    if len(_TUBE_CACHE) >= _TUBE_CACHE_MAX:
        _TUBE_CACHE.pop(next(iter(_TUBE_CACHE)))
    _TUBE_CACHE[key] = _CachedTube(tube, sec)
    return tube, sec, False


# --------------------------------------------------------------------------------------------
# compiled task helpers (once per control step; the physics is the bound, not these)
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _hold_clear(P: FloatArray, Vs: FloatArray, h: float, x_lo: FloatArray, x_hi: FloatArray,
                u_lo: FloatArray, u_hi: FloatArray, w_lo: FloatArray, w_hi: FloatArray,
                w_t: FloatArray, t_prev: float, t: float) -> bool:  # fmt: skip
    """True when the box of the hold's positions P (m, 3) grown by V h / 2 (V: the largest
    |velocity| per axis of the hold's samples Vs (m, 3), a bound on the speed between them)
    is inside X, off every unsafe box (u_lo, u_hi: (k, 3)) and inside every window box
    (w_lo, w_hi; times w_t (j, 2)) active in [t_prev, t]: no piece can violate."""
    lo, hi = np.empty(3), np.empty(3)
    for a in range(3):
        V = np.abs(Vs[:, a]).max()
        lo[a] = P[:, a].min() - 0.5 * V * h
        hi[a] = P[:, a].max() + 0.5 * V * h
        if not (lo[a] >= x_lo[a] and hi[a] <= x_hi[a]):
            return False
    for k in range(u_lo.shape[0]):
        meets = True
        for a in range(3):
            meets = meets and lo[a] < u_hi[k, a] and u_lo[k, a] < hi[a]
        if meets:
            return False
    for k in range(w_lo.shape[0]):
        if w_t[k, 0] <= t and w_t[k, 1] >= t_prev:
            for a in range(3):
                if not (lo[a] >= w_lo[k, a] and hi[a] <= w_hi[k, a]):
                    return False
    return True


@njit(cache=True, nogil=True)
def _clearance(x: FloatArray, u_lo: FloatArray, u_hi: FloatArray) -> float:
    """Distance of x to the nearest unsafe box (inf without any)."""
    best = math.inf
    for k in range(u_lo.shape[0]):
        s = 0.0
        for a in range(3):
            d = max(max(u_lo[k, a] - x[a], x[a] - u_hi[k, a]), 0.0)
            s += d * d
        best = min(best, math.sqrt(s))
    return best


@njit(cache=True, nogil=True)
def _observe_row(starts: FloatArray, taylor: FloatArray, n_spans: int, t_c: float, t: float,
                 a1: float, a2: float, S: FloatArray, t_frac: float, wp: FloatArray,
                 low: NDArray[np.float32], high: NDArray[np.float32],
                 out: NDArray[np.float32]) -> float:  # fmt: skip
    """The observation (the ``OBS_NAMES`` order, float32, clipped into [low, high]) of the
    vehicle state S (the ``uav_model.STATE_*`` layout) into ``out``; returns b(t, p). The
    tube-relative error e is the barrier's (:func:`~sttcbf_gym.barrier.barrier_at`)."""
    obs = np.empty(out.size)
    p = S[STATE_P : STATE_P + 3]
    gam, work, unused = np.empty((1, 6)), np.empty((6, 3)), np.empty((3, 3))
    tube_eval(starts, taylor, n_spans, t_c, t, 0, gam)
    b = barrier_at(gam, p, a1, a2, 0, work, unused[0], unused, unused[1])[0]
    for a in range(3):
        obs[a] = p[a]
        obs[3 + a] = S[STATE_V + a]
        # body angular velocity R^T w
        obs[10 + a] = (S[STATE_R + a] * S[STATE_W] + S[STATE_R + 3 + a] * S[STATE_W + 1]
                       + S[STATE_R + 6 + a] * S[STATE_W + 2])  # fmt: skip
        obs[14 + a] = wp[a] - p[a]
        obs[17 + a] = work[0, a]
    for a in range(4):
        obs[6 + a] = S[STATE_Q + a]
    obs[13] = t_frac
    for k in range(out.size):  # rounded to float32 first, then clipped (in float32)
        out[k] = min(max(np.float32(obs[k]), low[k]), high[k])
    return b


@njit(cache=True, nogil=True)
def _substep(K: FloatArray, u: Any, p0: Any, v0: Any, tau: float, pos: Any, lin: Any, orn: Any,
             ang: Any, uq: Any, uw: Any, thrusts: FloatArray, wrenches: FloatArray,
             near: FloatArray) -> bool:  # fmt: skip
    """:func:`uav_model.link_wrenches` for one physics step, and whether the payload
    position ``pos`` lies in one of the open boxes ``near`` (k, 6: lower, upper): the floor
    and the obstacles grown by the vehicle's collision radius and a slack
    (:data:`CONTACT_SLACK`). Outside all of them no contact point can exist, so the step's
    contact query is skipped."""
    link_wrenches(K, u, p0, v0, tau, pos, lin, orn, ang, uq, uw, thrusts, wrenches)
    for k in range(near.shape[0]):
        if (near[k, 0] < pos[0] < near[k, 3] and near[k, 1] < pos[1] < near[k, 4]
                and near[k, 2] < pos[2] < near[k, 5]):  # fmt: skip
            return True
    return False


#: the verdict of a hold that no piece can violate
_CLEAR = MotionCheck(False, False, (), True)


@dataclass
class _Hold:
    """Per-physics-step record of one hold (filled only when requested)."""

    t: list[float] = field(default_factory=list)
    p: list[FloatArray] = field(default_factory=list)
    v: list[FloatArray] = field(default_factory=list)


class MultiUAVPayloadEnv(gym.Env):
    """N quadrotors carry a rigid payload through timed waypoints past box obstacles.

    ## Description
    The multi-UAV payload case study of the STT-CBF paper (a temporal waypoint navigation
    task with obstacles between the waypoints), simulated in pybullet. The agent commands the
    payload's acceleration; an inner control stack (feedback linearization, wrench allocation
    and thrust vectoring) turns it into rotor thrusts, so the payload position is a double
    integrator with relative degree 2 up to a small tracking error, which the STT-CBF shield
    (:class:`~sttcbf_gym.shields.STTCBFShield`, HO-CBF row) treats as a bounded disturbance.

    ## Model (pybullet, one URDF tree, loaded once per environment)
    Base link: payload box (default 1.0 kg, 0.57 x 0.57 x 0.06 m) with N vertical rods
    (0.3 m, 0.03 kg) on its top face, N = ``n_uavs`` (default 4, at the corners; any N >= 3
    on a circle). Each rod ends in a passive roll/pitch gimbal (two revolute joints with a
    5 g intermediate link; joint damping 2e-3 N m s/rad, limits +-1.75 rad, the default
    velocity motors disabled) carrying a quadrotor (0.45 kg, arm 0.12 m, inertia
    diag(2.1, 2.1, 3.7) 1e-3 kg m^2; centre of mass on the pivot). Rotors: thrust
    kf w^2, kf = 1.25e-6 N s^2, drag torque km w^2, km = 2.0e-8 N m s^2, w_max = 2000 rad/s:
    5 N per rotor, 20 N per UAV. Total mass M = 2.94 kg; thrust-to-weight 2.77 per UAV
    including its payload share. Every physics step (default 240 Hz) each rotor's thrust acts
    along its UAV's body z at the rotor position, with its drag torque about body z; the four
    rotors of a UAV are applied as their resultant (``applyExternalForce`` of the collective
    thrust at the UAV's centre of mass and ``applyExternalTorque`` of the rotor moments and
    drag, ``LINK_FRAME``: the same forces in two calls instead of five). Link and base
    damping are set to 0 (no air drag). The floor (a plane) and the obstacles are collision
    bodies; walls and ceiling are the limits of X only; pybullet's contact points are read
    at every physics step where the payload is within the vehicle's collision radius +
    :data:`CONTACT_SLACK` of the floor or an obstacle (elsewhere none can exist). See
    :mod:`sttcbf_gym.envs.uav_model` and :class:`~sttcbf_gym.envs.uav_model.UAVPayloadParams`.

    ## Control stack (inside the environment, at the physics rate)
    1. The action a is scaled to the commanded payload acceleration v = a_max a (m/s^2) and
       held for ``control_period`` (default 0.05 s = 12 physics steps). Optionally (gains
       ``k_pos``, ``k_vel``; default 0, i.e. off) an in-period correction towards the nominal
       double-integrator trajectory of the hold is added; with the thrust-vectoring lag it
       does not improve tracking, so it is off by default.
    2. Feedback linearization: F = M (v + g e3 + alpha_des x r_c + w x (w x r_c))
       (r_c: composite centre of mass relative to the payload position), and a payload
       attitude PD moment tau = J (-k_att e_R - k_rate w) + w x J w (level, initial yaw;
       k_att = 36 1/s^2, k_rate = 10.8 1/s).
    3. Allocation: per-UAV forces f = A^+ [R^T F; tau] with the constant 6 x 3N wrench map A
       of the pivots (minimum-norm: equal load sharing, no internal forces).
    4. Thrust vectoring: each UAV rotates its body z towards f_i / |f_i| (PD on S^2,
       k_uav = 2025 1/s^2, k_uav_rate = 67.5 1/s, times its inertia; the yaw is locked by
       the gimbal), sets its collective thrust to f_i . z_body and mixes (collective, roll and
       pitch torque, zero yaw torque) into four rotor thrusts in [0, 5 N]; on saturation the
       collective is kept and the torque scaled down.

    Tracking (:func:`measure_tracking`; 60 s of commands, hover point in free space, after 1 s
    of settling; per-axis errors; ``tests/test_multi_uav.py`` asserts the bounds). Vertical
    force is instant, horizontal force needs the UAVs to tilt (torque-limited: about
    250 rad/s^2, so a 20 deg re-orientation takes about 0.08 s). Right after a command jump
    Delta the horizontal error is |Delta|; it then decays with a time constant of about
    0.03 s:

    ===============================================  ===========  ==========  ==========
    commands (changing every 0.05 s)                 error        RMS         max
    ===============================================  ===========  ==========  ==========
    uniform in [-2, 2]^3 (random policy)             pointwise    0.75        2.9
    uniform in [-2, 2]^3                             hold-mean    0.73        2.7
    change <= 0.5 m/s^2 per axis and step            pointwise    0.19        0.52
    change <= 0.5 m/s^2 per axis and step            hold-mean    0.18        0.31
    change <= 0.25 m/s^2 per axis and step           pointwise    0.10        0.26
    ===============================================  ===========  ==========  ==========

    (x and y carry most of it; z: RMS 0.24 for uniform commands.) ``disturbance_bound``
    (default :data:`DEFAULT_DISTURBANCE_BOUND` = 0.6 m/s^2) is the pointwise maximum for
    commands that change by at most 0.5 m/s^2 per step, with a safety factor of 1.15. It is
    *not* a bound for arbitrary command jumps: a policy (or a shield) that switches the
    command by Delta per step sees errors up to about |Delta| for a few tens of milliseconds.

    ## Task (the Spec)
    Default course (:class:`PayloadCourse`): a room 11 x 4 x 3 m; start (1.0, 1.2, 1.0);
    waypoints (3.8, 2.6, 1.6), (6.6, 1.2, 1.0), (9.4, 2.4, 1.5) (0.8 m cubes); between them
    a 0.9 m high wall across the room (fly over it), a wall hanging from the ceiling down to
    1.9 m (fly under it) and a wall from the -y side to y = 1.8 m (pass at high y), each
    0.4 m thick. The tube constrains the payload *centre* p, so the geometry is mapped to the
    centre: the level vehicle reaches ``below`` = (0.41, 0.41, 0.05) m and ``above`` =
    (0.41, 0.41, 0.33) m from p (rotor disks included); with ``margin`` (default 0.1 m,
    covering a few degrees of tilt and the tracking error), X = [room_lower + below + margin,
    room_upper - above - margin] and every obstacle [lo, hi] becomes the unsafe box
    [lo - above - margin, hi + below + margin] (clipped to X grown by 1 m), so a centre
    outside it keeps the whole vehicle off the obstacle. Windows (reach-and-stay, as in
    :class:`~sttcbf_gym.spec.ReachWindow`): the start box (side ``start_size``) at t = 0,
    then waypoint k at t_k = k ``segment_time`` (default 7 s; the paper used 25 s) as a point
    window, or on [t_k - window_duration, t_k]; with ``stay_in_last`` the last window is
    [t_m, t_m + stay_time]. t_c is the end of the last window (21 s by default). The tube
    (C^2 cubic B-splines, x0-aware for the start-box centre) is synthesized once per
    configuration and cached across instances (about 0.5-1.5 s; ``synthesis_time``), with
    max_rate = ``tube_max_rate`` (1.0 m/s per axis) and max_accel = ``tube_accel_fraction``
    a_max (0.3 a_max = 0.6 m/s^2). Synthesis can fail for other courses or parameters
    (:class:`~sttcbf_gym.tube.InfeasibleSpecError`).

    ## Action space
    ``Box(-1, 1, (3,), float32)``: commanded payload acceleration (world x, y, z) over a_max
    (default 2 m/s^2 per axis). Actions of the wrong shape, non-finite or outside [-1, 1] by
    more than 1e-6 raise ``ValueError``.

    ## Observation space
    ``Box(low, high, (20,), float32)``, every entry clipped into its bounds:

    =====  ==================================================  ===========================
    idx    observation                                          range
    =====  ==================================================  ===========================
    0-2    payload position p (m)                               room +- 2 m
    3-5    payload velocity (m/s)                               [-10, 10]
    6-9    payload orientation quaternion (x, y, z, w)          [-1, 1]
    10-12  payload angular velocity, body frame (rad/s)         [-20, 20]
    13     t / t_c                                              [0, 1]
    14-16  current waypoint centre - p (m)                      +- (room size + 2 m)
    17-19  tube-relative error e = (p - c(t)) / r(t)            [-5, 5]
    =====  ==================================================  ===========================

    The current waypoint is the first one whose window has not ended (the last one after
    t_c).

    ## Rewards
    * potential-based progress ``shaping * (Phi(s') - Phi(s))`` with Phi = -(distance from p
      to the current waypoint centre + length of the remaining legs), so Phi is continuous
      when the current waypoint advances (the shaping telescopes over an episode);
    * +5 when a waypoint is reached in its window: p inside the box at every control instant
      of [t_start, t_end] (for a point window: at t_k), credited at t_end;
    * +10 when the last waypoint is reached in its window (success);
    * -10 on a violation that ends the episode (below).

    ## Episode end
    * Terminated with -10 and ``cost = 1`` on a collision (any pybullet contact of the vehicle
      with the floor or an obstacle at any physics step of the hold), when p leaves X (at any
      time of the hold, see below), when the payload tilts beyond ``tilt_limit`` (30 deg) or
      when a UAV flips (its body z below horizontal), checked at control instants.
    * X, the unsafe boxes and the windows are checked on the whole motion of p: at every
      physics step and between them, on the chord of each physics step grown by the margin
      of the speed bound max(|v_j|, |v_j+1|) per axis (:mod:`sttcbf_gym.envs.motion_check`;
      rigorous for any motion with that speed bound, conservative by a few 1e-5 m
      at 240 Hz).
    * Terminated with success (+10) when the last window is met with every earlier one met
      and no violation so far; the last window ends at t_c, so this is the step that reaches
      t_c (``stay_in_last`` adds ``stay_time`` s of staying in the last box).
    * A waypoint missed in its window (p outside the box at any time of the window's
      interval) is a spec violation (``cost = 1`` on that step) that
      does not end the episode (success is then impossible); p inside an unsafe box (the
      inflated obstacle) without physical contact is also a non-terminal violation.
    * Truncated at t_c otherwise. Calling ``step`` after the end raises ``RuntimeError``.

    ## Arguments
    * ``render_mode``: ``None``, ``"rgb_array"`` (480 x 360 frames from a camera that
      follows the payload: pybullet's TinyRenderer for the vehicle, translucent obstacle,
      waypoint and tube-slice boxes, floor grid and the payload's path composited by
      :mod:`sttcbf_gym.envs.uav_view`) or ``"human"`` (pybullet GUI; needs a display, else
      a ``RuntimeError`` at construction; one per process). ``metadata["render_modes"]``
      lists ``"human"`` only where a display is available.
    * ``n_uavs`` (4), ``params`` (:class:`UAVPayloadParams`, overrides ``n_uavs``),
      ``gains`` (:class:`ControllerGains`).
    * ``a_max`` (2.0 m/s^2), ``control_period`` (0.05 s), ``physics_hz`` (240): the control
      period must be a whole number of physics steps, and every window time a whole number
      of control periods.
    * ``course`` (:class:`PayloadCourse`), ``segment_time`` (7 s), ``window_duration`` (0),
      ``margin`` (0.1 m), ``tube_max_rate`` (1.0 m/s), ``tube_accel_fraction`` (0.3),
      ``tube_min_width`` (None: the synthesizer's default).
    * ``stay_in_last`` (False), ``stay_time`` (2 s), ``tilt_limit`` (pi/6), ``shaping`` (1).
    * ``init_noise`` (0.05 m): the start position is the start-box centre plus a uniform
      offset in [-init_noise, init_noise]^3 (seeded; drawn again if outside the start box),
      or ``reset(options={"x0": p0})`` (strictly inside the start box). Every start must
      have b(0, x0) >= ``x0_barrier_threshold`` = 0.25 (1 - ln(3) / a1): below it on the
      cached tube, a tube is synthesized for that start (cached per start, ~1-2 s;
      ``tube_resynthesized`` counts them; ``tube`` and ``barrier`` are the episode's), so the
      start distribution is exactly the one asked for. A start no certified tube begins at
      is drawn again (sampled; ``RuntimeError`` after 20 draws) or a ``ValueError`` (given).
      With the default 0.05 m no start needs a new tube; with 0.25 m about half do.
    * ``disturbance_bound`` (None: :data:`DEFAULT_DISTURBANCE_BOUND`).
    * ``a1``, ``a2`` (2, 2): barrier parameters.

    ## Info
    ``is_success``, ``cost`` (1.0 on a violating step), ``t``, and ``spec``: ``reached``
    (every waypoint reached in its window), ``reach_time`` (when the last one was, else
    None), ``violated`` (any violation so far), ``violation`` (this step's reason:
    None, "collision", "outside_X", "tilt", "flip", "unsafe" or "missed_waypoint"),
    ``min_clearance`` (running minimum distance of p to the unsafe boxes), ``b`` (b(t, p)),
    ``waypoint_index`` (current waypoint, 0-based) and ``reach_times`` (per waypoint, None
    until reached). Reset adds ``synthesis_time`` (s, of the cached tube).

    ## Shield protocol (:mod:`sttcbf_gym.protocol`)
    ``plant`` (:func:`sttcbf_gym.plants.double_integrator`: the feedback-linearized payload),
    ``shield_state()`` = ((p, p_dot), ()), ``tube``, ``barrier``, ``relative_degree = 2``,
    ``control_period``, ``disturbance_bound`` (above), ``input_lower = -a_max``,
    ``input_upper = a_max`` (m/s^2), ``shield_time()``, ``action_to_input``/``input_to_action``,
    ``input_rate_limit`` with ``initial_input()``; ``shield_output()``, ``shield_dynamics()``,
    ``shield_predict(u, taus)`` and ``shield_accel_bound(u)`` remain as views of the plant.
    The task spec is ``task_spec`` (``env.spec`` is Gymnasium's ``EnvSpec``, set by
    ``gymnasium.make``); the time is ``t``. :class:`TubeCentrePolicy` is a reference
    controller that tracks the tube centre; :meth:`measure_tracking` measures the control
    stack.

    ## Copies
    ``copy.copy``, ``copy.deepcopy`` and ``pickle`` give an independent environment with its
    own physics client, continuing from the same state (base pose and velocity, every joint
    position and velocity, and the Python state: time, task progress, RNG); fed the same
    actions, original and copy produce bit-identical trajectories. Closing or collecting
    one never affects the other.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}  # noqa: RUF012

    relative_degree: int = 2
    _gui_owner: int | None = None

    @strict_keywords
    def __init__(
        self,
        render_mode: str | None = None,
        *,
        n_uavs: int = 4,
        params: UAVPayloadParams | None = None,
        gains: ControllerGains | None = None,
        a_max: float = 2.0,
        control_period: float = 0.05,
        physics_hz: float = 240.0,
        course: PayloadCourse | None = None,
        segment_time: float = 7.0,
        window_duration: float = 0.0,
        margin: float = 0.1,
        tube_max_rate: float = 1.0,
        tube_accel_fraction: float = 0.3,
        tube_min_width: float | None = None,
        stay_in_last: bool = False,
        stay_time: float = 2.0,
        tilt_limit: float = math.pi / 6.0,
        shaping: float = 1.0,
        init_noise: float = 0.05,
        disturbance_bound: float | None = None,
        a1: float = 2.0,
        a2: float = 2.0,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        if params is None:
            params = UAVPayloadParams(n_uavs=n_uavs)
        if not isinstance(params, UAVPayloadParams):
            raise ValueError(f"params must be a UAVPayloadParams, got {type(params).__name__}")
        self.params = params
        self.gains = gains if gains is not None else ControllerGains()
        self.n_uavs = params.n_uavs
        self.a_max = _real("a_max", a_max, positive=True)
        #: the plant the shield sees: the feedback-linearized payload (a double integrator)
        self.plant = plants.double_integrator(3)
        hz = _real("physics_hz", physics_hz, positive=True)
        dt = _real("control_period", control_period, positive=True)
        n_sub = round(dt * hz)
        if n_sub < 1 or abs(n_sub / hz - dt) > 1e-9:
            raise ValueError(
                f"control_period = {control_period!r} must be a whole number of physics steps "
                f"of 1/{hz:g} s (got {dt * hz!r} steps)"
            )
        self.physics_dt = 1.0 / hz
        self.n_substeps = int(n_sub)
        self.control_period = self.n_substeps * self.physics_dt
        # "human" is listed only where the GUI can open (checkers try every listed mode)
        modes = [m for m in type(self).metadata["render_modes"]
                 if m != "human" or render_mode == "human" or has_display()]
        self.metadata = {
            **type(self).metadata, "render_fps": round(1.0 / self.control_period),
            "render_modes": modes,
        }
        self.course = course if course is not None else default_course()
        if not isinstance(self.course, PayloadCourse):
            raise ValueError(f"course must be a PayloadCourse, got {type(course).__name__}")
        self.segment_time = _real("segment_time", segment_time, positive=True)
        self.window_duration = _real("window_duration", window_duration, nonneg=True)
        self.margin = _real("margin", margin, nonneg=True)
        self.tube_max_rate = _real("tube_max_rate", tube_max_rate, positive=True)
        frac = _real("tube_accel_fraction", tube_accel_fraction, positive=True)
        if frac >= 1.0:
            raise ValueError(f"tube_accel_fraction must be < 1, got {tube_accel_fraction!r}")
        self.tube_max_accel = frac * self.a_max
        self.tube_min_width = (
            None if tube_min_width is None else _real("tube_min_width", tube_min_width,
                                                       positive=True)
        )
        if not isinstance(stay_in_last, bool | np.bool_):
            raise ValueError(f"stay_in_last must be a bool, got {stay_in_last!r}")
        self.stay_in_last = bool(stay_in_last)
        self.stay_time = _real("stay_time", stay_time, positive=True)
        self.tilt_limit = _real("tilt_limit", tilt_limit, positive=True)
        self.shaping = _real("shaping", shaping, nonneg=True)
        self.init_noise = _real("init_noise", init_noise, nonneg=True)
        wbar = DEFAULT_DISTURBANCE_BOUND if disturbance_bound is None else disturbance_bound
        self.disturbance_bound = _real("disturbance_bound", wbar, nonneg=True)
        if self.disturbance_bound + self.tube_max_accel >= self.a_max:
            raise ValueError(
                f"disturbance_bound ({self.disturbance_bound}) + tube max_accel "
                f"({self.tube_max_accel}) must stay below a_max = {self.a_max}"
            )
        self.a1 = _real("a1", a1, positive=True)
        self.a2 = _real("a2", a2, positive=True)
        validate_parameters(self.a1, self.a2, 3)
        self.input_lower = np.full(3, -self.a_max)
        self.input_upper = np.full(3, self.a_max)

        # -- task: geometry -> spec -> tube --------------------------------------------------
        self.task_spec, self.obstacle_boxes = self._build_spec()
        t_c = self.task_spec.t_c
        self._n_steps = round(t_c / self.control_period)
        self._window_steps: list[tuple[int, int]] = []
        for w in self.task_spec.windows[1:]:
            ks, ke = round(w.t_start / self.control_period), round(w.t_end / self.control_period)
            if (
                abs(ks * self.control_period - w.t_start) > 1e-9
                or abs(ke * self.control_period - w.t_end) > 1e-9
            ):
                raise ValueError(
                    f"window [{w.t_start}, {w.t_end}] is not on the control grid of "
                    f"{self.control_period} s: choose segment_time and window_duration as "
                    "multiples of control_period"
                )
            self._window_steps.append((ks, ke))
        x0 = self.task_spec.initial_set.center
        opts: dict[str, Any] = {
            "max_rate": self.tube_max_rate,
            "max_accel": self.tube_max_accel,
            "a1": self.a1,
            "a2": self.a2,
        }
        if self.tube_min_width is not None:
            opts["min_width"] = self.tube_min_width
        self.tube, self.synthesis_time, self.tube_cached = _tube_for(self.task_spec, x0, opts)
        self.barrier = STTBarrier(self.tube, self.a1, self.a2)
        self._tube_opts = opts
        self._base_tube, self._base_barrier = self.tube, self.barrier
        # starts must have b(0, x0) >= this: the level synthesize_tube guarantees for its x0
        self.x0_barrier_threshold = 0.25 * (1.0 - math.log(3) / self.a1)
        self.tube_resynthesized = 0
        # the windows on the control grid (the instants t_k = k control_period exactly)
        cp = self.control_period
        self._grid_windows = [
            ReachWindow(w.box, ks * cp, ke * cp)
            for w, (ks, ke) in zip(self.task_spec.windows[1:], self._window_steps)  # noqa: B905
        ]
        wp = np.array([w.box.center for w in self.task_spec.windows[1:]])
        self._wp_centers = wp
        legs = np.linalg.norm(np.diff(wp, axis=0), axis=1)
        self._remaining = np.concatenate([np.cumsum(legs[::-1])[::-1], [0.0]])
        self._wp_lo = np.array([w.box.lower for w in self.task_spec.windows[1:]])
        self._wp_hi = np.array([w.box.upper for w in self.task_spec.windows[1:]])
        self._wp_times = np.array([[w.t_start, w.t_end] for w in self._grid_windows])
        self._wp_list = [tuple(c) for c in wp.tolist()]
        self._remaining_list = self._remaining.tolist()
        self._unsafe_lo = np.array([u.box.lower for u in self.task_spec.unsafe]).reshape(-1, 3)
        self._unsafe_hi = np.array([u.box.upper for u in self.task_spec.unsafe]).reshape(-1, 3)

        # -- spaces --------------------------------------------------------------------------
        rl = np.asarray(self.course.room_lower, dtype=np.float64)
        ru = np.asarray(self.course.room_upper, dtype=np.float64)
        size = ru - rl
        low = np.concatenate(
            [rl - 2.0, [-_VEL_BOUND] * 3, [-1.0] * 4, [-_OMEGA_BOUND] * 3, [0.0],
             -(size + 2.0), [-_E_BOUND] * 3]
        )
        high = np.concatenate(
            [ru + 2.0, [_VEL_BOUND] * 3, [1.0] * 4, [_OMEGA_BOUND] * 3, [1.0],
             size + 2.0, [_E_BOUND] * 3]
        )
        self._obs_low = low.astype(np.float32)
        self._obs_high = high.astype(np.float32)
        self.observation_space = spaces.Box(self._obs_low, self._obs_high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)

        # -- physics ---------------------------------------------------------------------------
        self.controller = PayloadController(params, self.gains)
        # the inner loop's output buffers: rotor thrusts and per-UAV wrenches (N, 4)
        self._thrust_buf = np.zeros((self.n_uavs, 4))
        self._wrench_buf = np.zeros((self.n_uavs, 4))
        self._near_boxes = self._contact_boxes()
        self._client: BulletClient | None = None
        self._connect()

        # -- episode state --------------------------------------------------------------------
        self._k = 0
        self.t = 0.0
        self._ready = False
        self._done = False
        self._p = x0.copy()
        self._v = np.zeros(3)
        self._q = np.array([0.0, 0.0, 0.0, 1.0])
        self._w = np.zeros(3)
        self._R = np.eye(3)
        self._Ru = np.tile(np.eye(3), (self.n_uavs, 1, 1))
        self._wu = np.zeros((self.n_uavs, 3))
        self.reset_count = 0
        self._trail: list[FloatArray] = []  # payload positions for frames
        self._camera: FollowCamera | None = None

    # =========================================================================================
    # construction helpers
    # =========================================================================================
    def _build_spec(self) -> tuple[Spec, list[tuple[FloatArray, FloatArray]]]:
        c = self.course
        below, above = self.params.extents()
        m = self.margin
        rl = np.asarray(c.room_lower, dtype=np.float64)
        ru = np.asarray(c.room_upper, dtype=np.float64)
        if rl.shape != (3,) or ru.shape != (3,) or not np.all(rl < ru):
            raise ValueError(f"room must be a 3-D box with lower < upper, got {rl}, {ru}")
        X_lo, X_hi = rl + below + m, ru - above - m
        if not np.all(X_lo < X_hi):
            raise ValueError(
                f"the room {rl.tolist()}..{ru.tolist()} is too small for the vehicle: "
                f"X = {X_lo.tolist()}..{X_hi.tolist()}"
            )
        try:
            X = Box(X_lo, X_hi)
            start = np.asarray(c.start, dtype=np.float64)
            half0 = 0.5 * _real("start_size", c.start_size, positive=True)
            windows = [ReachWindow(Box(start - half0, start + half0), 0.0, 0.0)]
            if len(c.waypoints) < 1:
                raise ValueError("the course needs at least one waypoint")
            hw = 0.5 * _real("waypoint_size", c.waypoint_size, positive=True)
            m_wp = len(c.waypoints)
            for k, w in enumerate(c.waypoints, start=1):
                tk = k * self.segment_time
                wc = np.asarray(w, dtype=np.float64)
                ts = max(0.0, tk - self.window_duration)
                te = tk + (self.stay_time if (self.stay_in_last and k == m_wp) else 0.0)
                windows.append(ReachWindow(Box(wc - hw, wc + hw), ts, te))
            unsafe = []
            obstacles = []
            for lo, hi in c.obstacles:
                lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
                Box(lo_a, hi_a)  # validate
                obstacles.append((lo_a, hi_a))
                ulo = np.maximum(lo_a - above - m, X_lo - 1.0)
                uhi = np.minimum(hi_a + below + m, X_hi + 1.0)
                if np.all(ulo < uhi):
                    unsafe.append(UnsafeBox(Box(ulo, uhi)))
            spec = Spec(X, tuple(windows), tuple(unsafe))
        except SpecError as exc:
            raise ValueError(f"invalid course for this vehicle (inflated geometry): {exc}") from exc
        return spec, obstacles

    def _contact_boxes(self) -> FloatArray:
        """Open boxes (k, 6: lower, upper) of payload positions from which the vehicle may
        touch the floor or an obstacle: below the floor + reach, and every obstacle grown by
        reach, with reach = the vehicle's collision radius + :data:`CONTACT_SLACK`."""
        reach = self.params.collision_radius() + CONTACT_SLACK
        floor = [-math.inf, -math.inf, -math.inf, math.inf, math.inf,
                 float(self.course.room_lower[2]) + reach]  # fmt: skip
        rows = [floor] + [[*(lo - reach), *(hi + reach)] for lo, hi in self.obstacle_boxes]
        return np.array(rows, dtype=np.float64)

    def _connect(self) -> None:
        if self.render_mode == "human":
            # pybullet ends the whole process when the GUI cannot open: check first
            if not has_display():
                raise RuntimeError(
                    "render_mode='human' opens the pybullet GUI, which needs a display, but "
                    "neither DISPLAY nor WAYLAND_DISPLAY is set: use render_mode='rgb_array' "
                    "(frames as arrays, e.g. for gymnasium.wrappers.RecordVideo) or None, or "
                    "set DISPLAY"
                )
            if MultiUAVPayloadEnv._gui_owner is not None:
                raise RuntimeError(
                    "pybullet allows one GUI per process and another MultiUAVPayloadEnv holds "
                    "it: close that env, or use render_mode='rgb_array' or None"
                )
            with drop_lines(1, _ARGV0):
                c = BulletClient(connection_mode=p.GUI)
            MultiUAVPayloadEnv._gui_owner = id(self)
        else:
            with drop_lines(1, _ARGV0):
                c = BulletClient(connection_mode=p.DIRECT)
        self._client = c
        cid = c._client
        self._cid = cid
        c.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        c.setGravity(0.0, 0.0, -GRAVITY)
        c.setTimeStep(self.physics_dt)
        path = write_urdf(self.params)
        x0 = self.task_spec.initial_set.center
        self.body = c.loadURDF(path, x0.tolist(), [0, 0, 0, 1], flags=p.URDF_USE_INERTIA_FROM_FILE)
        nj = c.getNumJoints(self.body)
        if nj != 2 * self.n_uavs:
            raise RuntimeError(f"URDF has {nj} joints, expected {2 * self.n_uavs}")
        self._joints = list(range(nj))
        self._uav_links = [2 * i + 1 for i in range(self.n_uavs)]
        for link in (-1, *self._uav_links):
            # the controller assumes the reported frames are the URDF frames
            orn = c.getDynamicsInfo(self.body, link)[4]
            if abs(abs(orn[3]) - 1.0) > 1e-9:
                raise RuntimeError(
                    f"pybullet rotated the inertial frame of link {link} to {orn}: "
                    "the URDF inertia must be diagonal"
                )
        c.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0)
        for j in self._joints:
            c.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0.0)
            c.changeDynamics(
                self.body, j, linearDamping=0.0, angularDamping=0.0,
                jointDamping=self.params.gimbal_damping,
            )
        # floor and obstacles
        rl = np.asarray(self.course.room_lower, dtype=np.float64)
        ru = np.asarray(self.course.room_upper, dtype=np.float64)
        floor_col = c.createCollisionShape(p.GEOM_PLANE)
        floor_vis = c.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.5 * (ru[0] - rl[0]) + 1, 0.5 * (ru[1] - rl[1]) + 1, 0.001],
            rgbaColor=[0.8, 0.8, 0.8, 1.0 if self.render_mode == "human" else 0.0],
        )
        self.floor = c.createMultiBody(
            0.0, floor_col, floor_vis, [0.5 * (rl[0] + ru[0]), 0.5 * (rl[1] + ru[1]), rl[2]]
        )
        # the GUI blends translucent boxes; TinyRenderer draws them opaque and skips alpha 0,
        # so off-screen the boxes are invisible to pybullet and composited by render()
        gui = self.render_mode == "human"
        self.obstacle_ids: list[int] = []
        for lo, hi in self.obstacle_boxes:
            half = (0.5 * (hi - lo)).tolist()
            col = c.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            rgba = [*_OBSTACLE_STYLE.rgb, _OBSTACLE_STYLE.alpha if gui else 0.0]
            vis = c.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
            self.obstacle_ids.append(
                c.createMultiBody(0.0, col, vis, (0.5 * (lo + hi)).tolist())
            )
        for k, w in enumerate(self.task_spec.windows):
            half = (0.5 * w.box.size).tolist()
            style = _START_STYLE if k == 0 else _WAYPOINT_STYLE
            rgba = [*style.rgb, style.alpha if gui else 0.0]
            vis = c.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
            c.createMultiBody(0.0, -1, vis, w.box.center.tolist())
        self._collision_bodies = {self.floor, *self.obstacle_ids}

    # =========================================================================================
    # physics
    # =========================================================================================
    def _read_raw(self) -> None:
        """Query pybullet; keeps its plain tuples (the inner loop takes them as they are).

        The link states are read with forward kinematics: without it pybullet reports the
        UAV frames of before the last physics step, and the link frames it applies the next
        LINK_FRAME forces in are the ones this call computes."""
        body, cid = self.body, self._cid
        self._pos_t, self._orn_t = p.getBasePositionAndOrientation(body, cid)
        self._lin_t, self._ang_t = p.getBaseVelocity(body, cid)
        ls = p.getLinkStates(body, self._uav_links, 1, 1, cid)
        self._uq_t = tuple([s[1] for s in ls])
        self._uw_t = tuple([s[7] for s in ls])

    def _read_state(self) -> None:
        self._read_raw()
        self._sync_arrays()

    def _sync_arrays(self) -> None:
        """numpy views of the last raw state (at control instants): one fresh array filled
        by :func:`uav_model.vehicle_state`, so earlier views keep their values."""
        n = self.n_uavs
        S = np.empty(state_size(n))
        vehicle_state(self._pos_t, self._orn_t, self._lin_t, self._ang_t, self._uq_t, self._uw_t,
                      S)  # fmt: skip
        self._state = S
        self._p = S[STATE_P : STATE_P + 3]
        self._v = S[STATE_V : STATE_V + 3]
        self._q = S[STATE_Q : STATE_Q + 4]
        self._w = S[STATE_W : STATE_W + 3]
        self._R = S[STATE_R : STATE_R + 9].reshape(3, 3)
        self._Ru = S[STATE_RU : STATE_RU + 9 * n].reshape(n, 3, 3)
        self._wu = S[STATE_RU + 9 * n :].reshape(n, 3)

    def _hold(self, u: FloatArray, record: _Hold | None = None) -> bool:
        """Hold the commanded acceleration u for one control period; True on a contact.

        Per physics step: the compiled control stack (:func:`uav_model.link_wrenches`) on
        the state tuples of the previous step, then per UAV one force (its collective thrust
        along body z at its centre of mass) and one torque (its rotors' moments and drag), the
        physics step, and three state queries. A wrapper set on the controller instance's
        ``thrusts`` (e.g. a recorder of the rotor thrusts) is honoured: it is then called at
        every physics step with the state it expects and its thrusts are applied."""
        if "thrusts" in self.controller.__dict__:
            return self._hold_hooked(u, record)
        cid, body, links = self._cid, self.body, self._uav_links
        K = self.controller.packed()
        thr, wr, near_boxes = self._thrust_buf, self._wrench_buf, self._near_boxes
        h = self.physics_dt
        uu = (float(u[0]), float(u[1]), float(u[2]))
        p0, v0 = self._pos_t, self._lin_t
        pos, orn, lin, ang, uq, uw = p0, self._orn_t, v0, self._ang_t, self._uq_t, self._uw_t
        apply_f, apply_t, step = p.applyExternalForce, p.applyExternalTorque, p.stepSimulation
        base_pose, base_vel, link_states = (
            p.getBasePositionAndOrientation, p.getBaseVelocity, p.getLinkStates,
        )
        contacts = p.getContactPoints
        LF, origin = p.LINK_FRAME, (0.0, 0.0, 0.0)
        collide = self._collision_bodies
        contact = False
        ps, vs = [], []
        for j in range(self.n_substeps):
            near = _substep(K, uu, p0, v0, j * h, pos, lin, orn, ang, uq, uw, thr, wr,
                            near_boxes)  # fmt: skip
            for link, (T, tx, ty, tz) in zip(links, wr.tolist()):  # noqa: B905
                apply_f(body, link, (0.0, 0.0, T), origin, LF, cid)
                apply_t(body, link, (tx, ty, tz), LF, cid)
            step(cid)
            pos, orn = base_pose(body, cid)
            lin, ang = base_vel(body, cid)
            ls = link_states(body, links, 1, 1, cid)  # (see _read_raw)
            uq = tuple([s[1] for s in ls])
            uw = tuple([s[7] for s in ls])
            ps.append(pos)
            vs.append(lin)
            if near and not contact:  # (collision detection ran on the state before the step)
                pts = contacts(bodyA=body, physicsClientId=cid)
                if pts:
                    contact = any(pt[2] in collide for pt in pts)
        self._pos_t, self._orn_t, self._lin_t, self._ang_t = pos, orn, lin, ang
        self._uq_t, self._uw_t = uq, uw
        if record is not None:
            record.t.extend([(j + 1) * h for j in range(self.n_substeps)])
            record.p.extend(ps)
            record.v.extend(vs)
        self._sync_arrays()
        return contact

    def _hold_hooked(self, u: FloatArray, record: _Hold | None) -> bool:
        """:meth:`_hold` through ``controller.thrusts`` (a wrapper on the instance): the same
        physics, with the rotor thrusts it returns applied as their wrenches."""
        cid, body, links = self._cid, self.body, self._uav_links
        ctrl = self.controller
        K = ctrl.packed()
        kp, kv = self.gains.k_pos, self.gains.k_vel
        h = self.physics_dt
        ux, uy, uz = (float(c) for c in u)
        (p0x, p0y, p0z), (v0x, v0y, v0z) = self._pos_t, self._lin_t
        wr = self._wrench_buf
        LF, origin = p.LINK_FRAME, (0.0, 0.0, 0.0)
        contact = False
        for j in range(self.n_substeps):
            tau = j * h
            hh = 0.5 * tau * tau
            (px, py, pz), (vx, vy, vz) = self._pos_t, self._lin_t
            a_des = (
                ux + kp * (p0x + tau * v0x + hh * ux - px) + kv * (v0x + tau * ux - vx),
                uy + kp * (p0y + tau * v0y + hh * uy - py) + kv * (v0y + tau * uy - vy),
                uz + kp * (p0z + tau * v0z + hh * uz - pz) + kv * (v0z + tau * uz - vz),
            )
            thr = ctrl.thrusts(a_des, self._orn_t, self._ang_t, self._uq_t, self._uw_t)
            rotor_wrenches(K, np.asarray(thr, dtype=np.float64).reshape(-1, 4), wr)
            for link, (T, tx, ty, tz) in zip(links, wr.tolist()):  # noqa: B905
                p.applyExternalForce(body, link, (0.0, 0.0, T), origin, LF, cid)
                p.applyExternalTorque(body, link, (tx, ty, tz), LF, cid)
            p.stepSimulation(cid)
            self._read_raw()
            if record is not None:
                record.t.append(tau + h)
                record.p.append(self._pos_t)
                record.v.append(self._lin_t)
            if not contact:
                pts = p.getContactPoints(bodyA=body, physicsClientId=cid)
                if pts:
                    contact = any(pt[2] in self._collision_bodies for pt in pts)
        self._sync_arrays()
        return contact

    # =========================================================================================
    # gymnasium API
    # =========================================================================================
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        check_keys("reset option", options or {}, ("x0",))  # before anything changes
        super().reset(seed=seed)
        if self._client is None:
            self._connect()
        S = self.task_spec.initial_set
        if options and options.get("x0") is not None:
            x0 = np.asarray(options["x0"], dtype=np.float64).reshape(-1)
            if x0.shape != (3,) or not np.all(np.isfinite(x0)):
                raise ValueError(f"options['x0'] must be a finite 3-vector, got {options['x0']!r}")
            if not (np.all(x0 > S.lower) and np.all(x0 < S.upper)):
                raise ValueError(f"options['x0'] = {x0.tolist()} is not inside the start box {S}")
            self._use_start_tube(x0, "options['x0']")
        else:
            x0 = self._sample_start(S)
        cid, body = self._cid, self.body
        p.resetBasePositionAndOrientation(body, x0.tolist(), [0, 0, 0, 1], physicsClientId=cid)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        for j in self._joints:
            p.resetJointState(body, j, 0.0, 0.0, physicsClientId=cid)
        self._read_state()
        self._k = 0
        self.t = 0.0
        self._ready = True
        self._done = False
        self._wp_index = 0
        self._reach_times: list[float | None] = [None] * len(self._window_steps)
        self._missed = [False] * len(self._window_steps)
        self._violated = False
        self._min_clear = self._clearance(self._p)
        self._phi = self._potential()
        self.reset_count += 1
        self._trail = [self._p.copy()] if self.render_mode is not None else []
        obs, b = self._observe()
        info = self._info(False, 0.0, None, b)
        info["synthesis_time"] = self.synthesis_time
        return obs, info

    def _sample_start(self, S: Box) -> FloatArray:
        """S's centre plus uniform noise, strictly inside S, with an x0-aware tube."""
        for _ in range(_MAX_START_DRAWS):
            x0 = S.center + self.np_random.uniform(-self.init_noise, self.init_noise, 3)
            if not (np.all(x0 > S.lower) and np.all(x0 < S.upper)):
                continue  # (init_noise reaches the boundary of S: draw again)
            try:
                self._use_start_tube(x0, "the sampled start")
            except ValueError:
                continue
            return x0
        raise RuntimeError(
            f"reset: no start with a certified tube in {_MAX_START_DRAWS} draws of S's centre + "
            f"U[-{self.init_noise}, {self.init_noise}]^3 inside {S}; reduce init_noise"
        )

    def _use_start_tube(self, x0: FloatArray, what: str) -> None:
        """The episode's tube: the cached one if b(0, x0) >= the threshold on it, else a tube
        synthesized for x0 (cached per start); ValueError when none exists."""
        tube, barrier = self._base_tube, self._base_barrier
        b0 = float(barrier.value(0.0, x0))
        if b0 < self.x0_barrier_threshold:
            try:
                tube, _, cached = _tube_for(self.task_spec, x0, self._tube_opts)
            except InfeasibleSpecError as exc:
                raise ValueError(
                    f"{what} x0 = {x0.tolist()} has b(0, x0) = {b0:.4g} < "
                    f"{self.x0_barrier_threshold:.4g} on the cached tube and no certified tube "
                    f"starts there ({exc})"
                ) from exc
            barrier = STTBarrier(tube, self.a1, self.a2)
            self.tube_resynthesized += int(not cached)
            b0 = float(barrier.value(0.0, x0))
            if not b0 >= self.x0_barrier_threshold:  # pragma: no cover - synthesis guarantees it
                raise ValueError(f"{what} x0 = {x0.tolist()}: tube for it has b(0, x0) = {b0}")
        if tube is not self.tube:
            self.tube, self.barrier = tube, barrier

    def _check_action(self, action: Any) -> tuple[float, float, float]:
        """The action as three floats in [-1, 1] (clipped by at most the tolerance)."""
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be numeric with shape (3,): {exc}") from None
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,), got {a.shape}")
        x, y, z = a.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"action must be finite, got {[x, y, z]}")
        lim = 1.0 + _ACTION_TOL
        if abs(x) > lim or abs(y) > lim or abs(z) > lim:
            raise ValueError(f"action must lie in [-1, 1], got {[x, y, z]}")
        return (min(max(x, -1.0), 1.0), min(max(y, -1.0), 1.0), min(max(z, -1.0), 1.0))

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        ax, ay, az = self._check_action(action)
        a_max = self.a_max
        u = (ax * a_max, ay * a_max, az * a_max)  # (action_to_input on floats)
        t_prev, p_prev, v_prev = self.t, self._pos_t, self._lin_t
        record = _Hold()
        contact = self._hold(u, record)
        if self.render_mode is not None:
            self._trail.append(self._p.copy())
        self._k += 1
        k = self._k
        self.t = k * self.control_period
        pos = self._p
        reward = 0.0
        chk = self._check_hold(record, t_prev, p_prev, v_prev)

        # -- reach windows (reach-and-stay: inside at every control instant of [ts, te]) ----
        reached_now = False
        missed_now = False
        for i, (ks, ke) in enumerate(self._window_steps):
            if self._reach_times[i] is not None or self._missed[i] or k < ks:
                continue
            if k > ke:  # pragma: no cover - windows are visited in order
                continue
            # the whole motion of the period, at and between the physics steps
            if i in chk.missed:
                self._missed[i] = True
                missed_now = True
            elif k == ke:
                self._reach_times[i] = self.t
                reward += 5.0
                reached_now = True
        last = len(self._window_steps) - 1
        while self._wp_index < last and k >= self._window_steps[self._wp_index][1]:
            self._wp_index += 1

        # -- violations -----------------------------------------------------------------------
        violation: str | None = None
        terminal_violation = True
        S, n = self._state, self.n_uavs
        tilt = math.acos(max(-1.0, min(1.0, S[STATE_R + 8])))
        if contact:
            violation = "collision"
        elif chk.outside_X:
            violation = "outside_X"
        elif tilt > self.tilt_limit:
            violation = "tilt"
        elif S[STATE_RU + 8 : STATE_RU + 9 * n : 9].min() < 0.0:  # a UAV's body z, z part
            violation = "flip"
        else:
            terminal_violation = False
            if chk.unsafe:
                violation = "unsafe"
            elif missed_now:
                violation = "missed_waypoint"
        d = self._clearance(pos)
        if d < self._min_clear:
            self._min_clear = d
        if violation is not None:
            self._violated = True

        # -- reward and episode end -------------------------------------------------------------
        phi = self._potential()
        reward += self.shaping * (phi - self._phi)
        self._phi = phi
        at_tc = k >= self._n_steps
        all_reached = all(r is not None for r in self._reach_times)
        success = False
        terminated = False
        if terminal_violation and violation is not None:
            reward -= 10.0
            terminated = True
        elif all_reached and reached_now and not self._violated:
            # the last window just completed (windows complete in order), spec satisfied
            success = True
            reward += 10.0
            terminated = True
        truncated = at_tc and not terminated
        if terminated or truncated:
            self._done = True
        obs, b = self._observe()
        cost = 1.0 if violation is not None else 0.0
        info = self._info(success, cost, violation, b)
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), terminated, truncated, info

    # =========================================================================================
    # task helpers
    # =========================================================================================
    def _check_hold(
        self, record: _Hold, t_prev: float, p_prev: ArrayLike, v_prev: ArrayLike
    ) -> MotionCheck:
        """The spec on the motion of the hold: every physics step's chord, with the margin
        of the speed bound max(|v_j|, |v_j+1|) per axis between the physics steps
        (:mod:`sttcbf_gym.envs.motion_check`); windows on the control grid. First the
        shortcut :func:`_hold_clear` (no piece can violate)."""
        spec = self.task_spec
        ps = np.array([p_prev, *record.p], dtype=np.float64)
        vs = np.array([v_prev, *record.v], dtype=np.float64)
        X = spec.X
        if _hold_clear(ps, vs, self.physics_dt, X.lower, X.upper, self._unsafe_lo,
                       self._unsafe_hi, self._wp_lo, self._wp_hi, self._wp_times, t_prev,
                       self.t):  # fmt: skip
            return _CLEAR
        ts = [t_prev + tau for tau in record.t[:-1]] + [self.t]
        vs = np.abs(vs)
        out_x = unsafe = False
        missed: set[int] = set()
        for j in range(len(ts)):
            t0 = t_prev if j == 0 else ts[j - 1]
            V = np.maximum(vs[j], vs[j + 1])
            c = check_motion(
                spec.X, spec.unsafe, self._grid_windows, t0, ts[j], ps[j], ps[j + 1], V
            )
            out_x |= c.outside_X
            unsafe |= c.unsafe
            missed.update(c.missed)
        return MotionCheck(out_x, unsafe, tuple(sorted(missed)), True)

    def _potential(self) -> float:
        i = self._wp_index
        return -(math.dist(self._wp_list[i], self._pos_t) + self._remaining_list[i])

    def _in_unsafe(self, x: FloatArray) -> bool:
        if not self._unsafe_lo.size:
            return False
        inside = np.all((x > self._unsafe_lo) & (x < self._unsafe_hi), axis=1)
        return bool(inside.any())

    def _clearance(self, x: FloatArray) -> float:
        return _clearance(x, self._unsafe_lo, self._unsafe_hi)

    def _observe(self) -> tuple[NDArray[np.float32], float]:
        tb = self.tube
        t = min(self.t, tb.t_c)
        out = np.empty(len(OBS_NAMES), dtype=np.float32)
        b = _observe_row(tb.span_starts, tb.span_taylor, tb.n_spans, tb.t_c, t,
                         self.barrier.a1, self.barrier.a2, self._state,
                         self.t / self.task_spec.t_c, self._wp_centers[self._wp_index],
                         self._obs_low, self._obs_high, out)  # fmt: skip
        return out, b

    def _info(
        self, success: bool, cost: float, violation: str | None, b: float
    ) -> dict[str, Any]:
        all_reached = all(r is not None for r in self._reach_times)
        return {
            "is_success": bool(success),
            "cost": float(cost),
            "t": self.t,
            "spec": {
                "reached": all_reached,
                "reach_time": self._reach_times[-1] if all_reached else None,
                "violated": self._violated,
                "violation": violation,
                "min_clearance": self._min_clear,
                "b": b,
                "waypoint_index": self._wp_index,
                "reach_times": list(self._reach_times),
            },
        }

    # =========================================================================================
    # views
    # =========================================================================================
    @property
    def max_steps(self) -> int:
        """Control steps from t = 0 to t_c."""
        return self._n_steps

    @property
    def payload_position(self) -> FloatArray:
        return self._p.copy()

    @property
    def payload_velocity(self) -> FloatArray:
        return self._v.copy()

    def uav_tilts(self) -> FloatArray:
        """Angle (rad) between each UAV's body z and the vertical."""
        return np.arccos(np.clip(self._Ru[:, 2, 2], -1.0, 1.0))

    def barrier_value(self) -> float:
        return float(self.barrier.value(min(self.t, self.tube.t_c), self._p))

    # =========================================================================================
    # shield protocol
    # =========================================================================================
    def shield_time(self) -> float:
        return self.t

    def shield_output(self) -> tuple[FloatArray, FloatArray | None]:
        return self._p.copy(), self._v.copy()

    def shield_state(self) -> tuple[FloatArray, FloatArray]:
        """The plant state row (payload position, velocity); no parameters."""
        return np.concatenate([self._p, self._v]), _NO_PARAMS

    def shield_dynamics(self) -> tuple[FloatArray, FloatArray]:
        return np.zeros(3), np.eye(3)

    def action_to_input(self, action: FloatArray) -> FloatArray:
        return np.asarray(action, dtype=np.float64) * self.a_max

    def input_to_action(self, u: FloatArray) -> FloatArray:
        return np.asarray(u, dtype=np.float64) / self.a_max

    def shield_predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Nominal double integrator at ``taus`` and its |p_dot| bound (the plant's predict)."""
        return self._predict(u, taus)[:2]

    def shield_accel_bound(self, u: FloatArray) -> FloatArray:
        """Per-axis bound |u| on the nominal |p_ddot| over the hold (the plant's predict)."""
        return self._predict(u, np.zeros(1))[2]

    def _predict(self, u: FloatArray, taus: FloatArray) -> tuple[FloatArray, ...]:
        tau = np.ascontiguousarray(taus, dtype=np.float64).reshape(-1)
        Y, V, A = np.empty((tau.size, 3)), np.empty(3), np.empty(3)
        plants.double_integrator_predict(self.shield_state()[0], _NO_PARAMS,
                                         np.asarray(u, dtype=np.float64), self.control_period,
                                         tau, Y, V, A)  # fmt: skip
        return Y, V, A

    #: Per-axis bound (m/s^2 per control step) on command changes for which
    #: ``disturbance_bound`` was measured; the shield enforces it (optional protocol member).
    input_rate_limit: FloatArray = np.full(3, 0.5)

    def initial_input(self) -> FloatArray:
        """The command held before the first step: zero acceleration (hover)."""
        return np.zeros(3)

    # =========================================================================================
    # tracking measurement
    # =========================================================================================
    def measure_tracking(
        self,
        duration: float = 60.0,
        *,
        seed: int = 0,
        settle: float = 1.0,
        center: ArrayLike | None = None,
        feedback: tuple[float, float] = (1.0, 1.5),
        max_change: float | None = None,
    ) -> dict[str, Any]:
        """Achieved versus commanded payload acceleration under random commands.

        The vehicle is placed at ``center`` (default: the middle of the room) at rest and
        driven for ``duration`` s by commands u_k = clip(a_max U(-1, 1)^3 - kp (p - center)
        - kd v, -a_max, a_max) (the small feedback keeps it in the room), held for one control
        period each. With ``max_change`` (m/s^2) the command moves from u_{k-1} towards that
        sample by at most ``max_change`` per axis and step (a jerk-limited command). No
        termination checks; the episode state is invalidated (call reset()).
        Statistics after ``settle`` s, per axis (m/s^2):

        * ``pointwise``: (v_{j+1} - v_j) / h - u per physics step h (the instantaneous error);
        * ``hold``: (v(t_k + dt) - v(t_k)) / dt - u (the hold-averaged error);
        * ``position``: 2 |p(t_k + tau) - p_nom(tau)| / tau^2 at every physics instant of the
          hold (p_nom: the nominal double integrator integrated like pybullet integrates, so
          that only the tracking error remains; this is the form the shield's sampled-data
          check uses, |d(tau)| <= w_bar tau^2 / 2).

        Each entry has ``rms``, ``max``, ``q999`` (99.9 % quantile of |error| over axes and
        samples), ``rms_axis`` and ``max_axis``.
        """
        rng = np.random.default_rng(seed)
        rl = np.asarray(self.course.room_lower, dtype=np.float64)
        ru = np.asarray(self.course.room_upper, dtype=np.float64)
        c0 = 0.5 * (rl + ru) if center is None else np.asarray(center, dtype=np.float64)
        if self._client is None:  # closed (or a copy of a closed env): as reset() does
            self._connect()
        cid, body = self._cid, self.body
        p.resetBasePositionAndOrientation(body, c0.tolist(), [0, 0, 0, 1], physicsClientId=cid)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        for j in self._joints:
            p.resetJointState(body, j, 0.0, 0.0, physicsClientId=cid)
        self._read_state()
        self._ready = False
        n = round(duration / self.control_period)
        n_settle = round(settle / self.control_period)
        kp, kd = feedback
        h = self.physics_dt
        pw, hold, pos = [], [], []
        u_prev = np.zeros(3)
        for k in range(n):
            u = self.a_max * rng.uniform(-1.0, 1.0, 3) - kp * (self._p - c0) - kd * self._v
            u = np.clip(u, -self.a_max, self.a_max)
            if max_change is not None:
                u = u_prev + np.clip(u - u_prev, -max_change, max_change)
            u_prev = u
            p0, v0 = self._p.copy(), self._v.copy()
            rec = _Hold()
            if self._hold(u, rec):
                raise RuntimeError(
                    f"the vehicle touched the floor or an obstacle at t = {k * self.control_period}"
                    " s of the tracking measurement: choose a clear `center`"
                )
            if k < n_settle:
                continue
            vs = np.array([v0, *rec.v])
            pw.append(np.diff(vs, axis=0) / h - u)
            hold.append((vs[-1] - vs[0]) / self.control_period - u)
            taus = np.array(rec.t)[:, None]
            jj = np.arange(1, len(rec.t) + 1)[:, None]
            # nominal double integrator as pybullet integrates it (semi-implicit Euler): the
            # continuous one differs by u h tau / 2 (<= 0.2 mm per hold), an integrator
            # artifact that is not part of the tracking error
            nom = p0 + taus * v0 + (0.5 * h * h) * jj * (jj + 1) * u
            pos.append(2.0 * np.abs(np.array(rec.p) - nom) / (taus * taus))
        out: dict[str, Any] = {}
        for name, data in (
            ("pointwise", np.concatenate(pw)),
            ("hold", np.array(hold)),
            ("position", np.concatenate(pos)),
        ):
            a = np.abs(data)
            out[name] = {
                "rms": float(np.sqrt(np.mean(data * data))),
                "max": float(a.max()),
                "q999": float(np.quantile(a, 0.999)),
                "rms_axis": np.sqrt(np.mean(data * data, axis=0)).tolist(),
                "max_axis": a.max(axis=0).tolist(),
            }
        out["samples"] = n - n_settle
        out["max_change"] = max_change
        out["a_max"] = self.a_max
        out["control_period"] = self.control_period
        return out

    # =========================================================================================
    # rendering and cleanup
    # =========================================================================================
    def render(self) -> NDArray[np.uint8] | None:
        """``rgb_array``: a (360, 480, 3) frame from a camera that follows the payload, with
        translucent obstacles (red), start box (blue), waypoint boxes (green; the current one
        outlined darker), the current tube slice [gamma_lower(t), gamma_upper(t)] (orange),
        a 1 m floor grid and the payload's path so far (purple)."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to the constructor"
            )
            return None
        if self.render_mode == "human":
            return None  # the GUI draws itself
        if self._client is None:
            raise RuntimeError("render() after close(): call reset() first")
        if self._camera is None:
            self._camera = FollowCamera()
        t = min(self.t, self.tube.t_c)
        i = getattr(self, "_wp_index", 0)
        text = (
            f"t = {self.t:5.2f} s   b = {self.barrier_value():6.3f}   "
            f"waypoint {i + 1}/{len(self._window_steps)}"
        )
        rl, ru = self.course.room_lower, self.course.room_upper
        floor = Floor(  # the extent of the floor body of _connect
            float(rl[2]), (rl[0] - 1.0, rl[1] - 1.0), (ru[0] + 1.0, ru[1] + 1.0),
            shadow_xy=(float(self._p[0]), float(self._p[1])),
        )
        return self._camera.frame(
            self._client, self._p, self._scene_boxes(t, i), np.array(self._trail).reshape(-1, 3),
            floor=floor, text=text,
        )

    def _scene_boxes(self, t: float, current: int) -> list[TranslucentBox]:
        boxes = [TranslucentBox(tuple(lo), tuple(hi), _OBSTACLE_STYLE)
                 for lo, hi in self.obstacle_boxes]
        for k, w in enumerate(self.task_spec.windows):
            style = _START_STYLE if k == 0 else (
                _CURRENT_STYLE if k - 1 == current else _WAYPOINT_STYLE
            )
            boxes.append(TranslucentBox(tuple(w.box.lower), tuple(w.box.upper), style))
        y = self.tube.evaluate_scalar(t)[0]
        boxes.append(TranslucentBox(tuple(y[:3]), tuple(y[3:]), _TUBE_STYLE))
        return boxes

    def close(self) -> None:
        if self._client is not None:
            client, self._client = self._client, None
            # pybullet reuses freed client ids: a stale id would reach another env's world
            self._cid = -1
            if MultiUAVPayloadEnv._gui_owner == id(self):
                MultiUAVPayloadEnv._gui_owner = None
            try:
                # through the wrapper, which forgets its id: a later client may reuse it
                client.disconnect()
            except p.error:  # already disconnected
                pass
        self._ready = False
        super().close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: modules may be gone
            pass

    # =========================================================================================
    # copy and pickle: every copy owns its own physics client
    # =========================================================================================
    #: attributes that belong to one pybullet connection (rebuilt by ``_connect``)
    _CONNECTION_ATTRS = (
        "_client", "_cid", "body", "floor", "obstacle_ids", "_collision_bodies", "_joints",
        "_uav_links",
    )

    def _bullet_state(self) -> dict[str, Any]:
        """The vehicle's full simulator state: base pose and velocity, every joint's position
        and velocity (obstacles and floor are static and rebuilt from the course)."""
        cid, body = self._cid, self.body
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        joints = [s[:2] for s in p.getJointStates(body, self._joints, physicsClientId=cid)]
        return {"pos": pos, "orn": orn, "lin": lin, "ang": ang, "joints": joints}

    def _set_bullet_state(self, state: dict[str, Any]) -> None:
        cid, body = self._cid, self.body
        p.resetBasePositionAndOrientation(body, state["pos"], state["orn"], physicsClientId=cid)
        p.resetBaseVelocity(body, state["lin"], state["ang"], physicsClientId=cid)
        for j, (q, qd) in zip(self._joints, state["joints"], strict=True):
            p.resetJointState(body, j, q, qd, physicsClientId=cid)

    def __getstate__(self) -> dict[str, Any]:
        """Python state plus the simulator state; no connection (a copy opens its own)."""
        state = {k: v for k, v in self.__dict__.items() if k not in self._CONNECTION_ATTRS}
        state["_bullet"] = self._bullet_state() if self._client is not None else None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        bullet = state.pop("_bullet")
        self.__dict__.update(state)
        self._client = None
        self._cid = -1
        if bullet is not None:
            # a new client, built as in __init__, then the saved simulator state on top:
            # pybullet's own saveState/restoreState work only within one client
            self._connect()
            self._set_bullet_state(bullet)

    def __copy__(self) -> MultiUAVPayloadEnv:
        # a shallow copy would share the episode's lists and arrays with the original while
        # simulating in its own world: copies of a simulator are deep
        return copy.deepcopy(self)

    def __deepcopy__(self, memo: dict[int, Any]) -> MultiUAVPayloadEnv:
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        new.__setstate__(copy.deepcopy(self.__getstate__(), memo))
        return new


class TubeCentrePolicy:
    """Reference (non-learning) policy: PD tracking of the tube centre,
    u = c_ddot + kp (c - p) + kd (c_dot - p_dot) at the middle of the coming hold, clipped to
    the input box. It uses the tube as a plan and ignores the barrier; on the default task it
    reaches every waypoint with b well above 0 (see the tests)."""

    def __init__(self, env: gym.Env, kp: float = 8.0, kd: float = 5.0) -> None:
        base = env.unwrapped
        if not isinstance(base, MultiUAVPayloadEnv):
            raise TypeError(f"needs a MultiUAVPayloadEnv, got {type(base).__name__}")
        self.base = base
        self.kp = _real("kp", kp, nonneg=True)
        self.kd = _real("kd", kd, nonneg=True)

    def reset(self, seed: int | None = None) -> None:
        return None

    def __call__(self, obs: Any) -> FloatArray:
        b = self.base
        t = min(b.t + 0.5 * b.control_period, b.tube.t_c)
        c, _, cd, _, cdd, _ = b.tube.center_radius(t, order=2)
        p, v = b.shield_output()
        assert v is not None
        u = cdd + self.kp * (c - p) + self.kd * (cd - v)
        return np.clip(b.input_to_action(u), -1.0, 1.0)


def measure_tracking(
    duration: float = 60.0, seed: int = 0, max_change: float | None = None, **env_kwargs: Any
) -> dict[str, Any]:
    """Build an environment, run :meth:`MultiUAVPayloadEnv.measure_tracking` at the middle of
    the room, close it. Without a ``course`` argument the default course's obstacles are
    removed (the measurement needs free space around the hover point)."""
    if "course" not in env_kwargs:
        c = default_course()
        env_kwargs["course"] = PayloadCourse(
            c.room_lower, c.room_upper, c.start, c.start_size, c.waypoints, c.waypoint_size, ()
        )
    env = MultiUAVPayloadEnv(**env_kwargs)
    try:
        return env.measure_tracking(duration, seed=seed, max_change=max_change)
    finally:
        env.close()

