"""Multi-UAV payload model: parameters, URDF generation and the inner control stack.

The vehicle (docs/theory.md §9; Rao and Sundaram 2022) is one kinematic tree:

* base link ``payload``: a rigid box with ``n_uavs`` vertical rigid rods standing on its top
  face (rods are extra visual/collision elements of the same link, so the payload frame is
  one rigid body); its inertial frame (the base position pybullet reports) is the centre of
  mass of box + rods, which is what this module calls *the payload position*;
* per UAV ``i``: a passive 2-DOF gimbal at the top of rod ``i``: revolute joint ``roll_i``
  (payload x axis) -> tiny link ``gimbal_i`` -> revolute joint ``pitch_i`` (y axis) ->
  link ``uav_i``, a quadrotor whose centre of mass sits on the pivot. The UAV rolls and
  pitches freely; its yaw is locked to the payload.

The control stack (:class:`PayloadController`) runs at the physics rate:

1. desired payload acceleration ``a_des`` (the commanded v, plus an optional in-period
   correction, off by default),
2. feedback linearization of the whole vehicle: F = M (a_des + g e3 + alpha x r_c +
   w x (w x r_c)) with the composite centre of mass at r_c from the payload position,
   and a PD moment that keeps the payload level at its initial yaw,
3. wrench allocation: per-UAV force vectors f = A^+ [F; tau] with the constant 6 x 3N wrench
   map A of the pivots in the payload frame (minimum-norm, no internal forces),
4. thrust vectoring: each UAV's attitude PD rotates its body z onto f_i / |f_i|; its collective
   thrust is f_i . z_body; a mixer turns (collective, roll and pitch torque, zero yaw torque)
   into four rotor thrusts in [0, t_max]; on saturation the collective is kept and the
   torque scaled down (so attitude demands never change the allocated thrust).

pybullet pitfall (checked by the environment): pybullet diagonalizes every link's inertia
tensor and reports the principal frame as the link frame; with ixx == iyy, round-off
off-diagonal terms turned the reported payload frame by 45 deg. :func:`urdf_text` writes
exact zeros.

Rotor model (per rotor j of a UAV): thrust t_j = kf w_j^2 along the UAV body z at the rotor
position, drag torque s_j km w_j^2 = s_j (km / kf) t_j about body z (s_j = +-1 alternating).
Rotor speed dynamics are not modelled (thrust changes instantly); there is no air drag.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from sttcbf_gym import compile_notice

__all__ = [
    "ASSETS_DIR",
    "GRAVITY",
    "STATE_P",
    "STATE_Q",
    "STATE_R",
    "STATE_RU",
    "STATE_V",
    "STATE_W",
    "ControllerGains",
    "PayloadController",
    "UAVPayloadParams",
    "link_wrenches",
    "mix_rotors",
    "quat_to_rot",
    "rotor_wrenches",
    "state_size",
    "urdf_text",
    "vehicle_state",
    "write_urdf",
]

FloatArray = NDArray[np.float64]
GRAVITY = 9.81
compile_notice.install()  # one line on stderr when the inner-loop kernels compile


@dataclass(frozen=True)
class UAVPayloadParams:
    """Physical parameters of the payload, rods, gimbals and quadrotors (SI units).

    Defaults (``n_uavs = 4``): payload 1.0 kg box 0.57 x 0.57 x 0.06 m, four 0.3 m rods of
    0.03 kg, gimbal links 5 g, quadrotors 0.45 kg with 0.12 m arms (a Crazyflie cf2x scaled by
    mass and arm length: J = diag(2.1, 2.1, 3.7) 1e-3 kg m^2), rotors kf = 1.25e-6 N s^2,
    km = 2.0e-8 N m s^2, w_max = 2000 rad/s, i.e. t_max = 5 N per rotor and 20 N per UAV.
    Total mass M = 2.94 kg, weight share 7.2 N per UAV: thrust-to-weight 2.77 including the
    payload share.
    """

    n_uavs: int = 4
    payload_mass: float = 1.0
    payload_height: float = 0.06
    pivot_radius: float | None = None  # default: 0.33 m, wider for many UAVs
    rod_length: float = 0.3
    rod_mass: float = 0.03
    rod_radius: float = 0.012
    gimbal_mass: float = 0.005
    uav_mass: float = 0.45
    uav_arm: float = 0.12
    uav_inertia: tuple[float, float, float] = (2.1e-3, 2.1e-3, 3.7e-3)
    uav_body_height: float = 0.04
    prop_radius: float = 0.06
    kf: float = 1.25e-6
    km: float = 2.0e-8
    max_rotor_speed: float = 2000.0
    gimbal_damping: float = 2.0e-3
    gimbal_limit: float = 1.75

    def __post_init__(self) -> None:
        if not (isinstance(self.n_uavs, int) and self.n_uavs >= 3):
            raise ValueError(f"n_uavs must be an integer >= 3, got {self.n_uavs!r}")
        for name in (
            "payload_mass",
            "payload_height",
            "rod_length",
            "rod_mass",
            "rod_radius",
            "gimbal_mass",
            "uav_mass",
            "uav_arm",
            "uav_body_height",
            "prop_radius",
            "kf",
            "km",
            "max_rotor_speed",
            "gimbal_limit",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")
        if not (math.isfinite(self.gimbal_damping) and self.gimbal_damping >= 0):
            raise ValueError(f"gimbal_damping must be finite and >= 0, got {self.gimbal_damping}")
        if len(self.uav_inertia) != 3 or not all(
            math.isfinite(j) and j > 0 for j in self.uav_inertia
        ):
            raise ValueError(f"uav_inertia must be 3 positive numbers, got {self.uav_inertia!r}")
        if self.pivot_radius is not None and not (
            math.isfinite(self.pivot_radius) and self.pivot_radius > 0
        ):
            raise ValueError(f"pivot_radius must be positive, got {self.pivot_radius!r}")
        if self.thrust_to_weight < 1.5:
            raise ValueError(
                f"thrust-to-weight {self.thrust_to_weight:.2f} < 1.5: the UAVs cannot carry the "
                "payload with any control authority left"
            )

    # -- derived geometry ---------------------------------------------------------------------
    @property
    def rho(self) -> float:
        """Pivot radius: UAV rotor disks (radius arm + prop) must not overlap."""
        if self.pivot_radius is not None:
            return float(self.pivot_radius)
        disk = self.uav_arm + self.prop_radius
        return max(0.33, 1.05 * disk / math.sin(math.pi / self.n_uavs))

    @property
    def pivot_angles(self) -> FloatArray:
        n = self.n_uavs
        return np.pi / n * (2 * np.arange(n) + 1) if n % 2 == 0 else (
            np.pi / 2 + 2 * np.pi * np.arange(n) / n
        )

    @property
    def payload_half_side(self) -> float:
        """Half side of the square payload box (the pivots lie 5 cm inside its top face)."""
        th = self.pivot_angles
        return float(self.rho * np.max(np.maximum(np.abs(np.cos(th)), np.abs(np.sin(th))))) + 0.05

    @property
    def payload_com_offset(self) -> float:
        """Height of the payload-frame centre of mass (box + rods) above the box centre."""
        h = self.payload_height
        m_r = self.n_uavs * self.rod_mass
        return m_r * (0.5 * h + 0.5 * self.rod_length) / (self.payload_mass + m_r)

    def pivots(self) -> FloatArray:
        """Pivot (UAV centre of mass) positions in the payload frame, relative to the payload
        position (centre of mass of box + rods), shape (N, 3)."""
        th = self.pivot_angles
        z = 0.5 * self.payload_height + self.rod_length - self.payload_com_offset
        return np.stack(
            [self.rho * np.cos(th), self.rho * np.sin(th), np.full(self.n_uavs, z)], axis=1
        )

    @property
    def rotor_thrust_max(self) -> float:
        return self.kf * self.max_rotor_speed**2

    @property
    def uav_thrust_max(self) -> float:
        return 4.0 * self.rotor_thrust_max

    @property
    def frame_mass(self) -> float:
        """Payload box + rods."""
        return self.payload_mass + self.n_uavs * self.rod_mass

    @property
    def total_mass(self) -> float:
        return self.frame_mass + self.n_uavs * (self.gimbal_mass + self.uav_mass)

    @property
    def thrust_to_weight(self) -> float:
        """Per UAV: maximum thrust over its share of the total weight."""
        return self.uav_thrust_max * self.n_uavs / (self.total_mass * GRAVITY)

    def composite(self) -> tuple[FloatArray, FloatArray]:
        """(c, J): composite centre of mass (payload frame, relative to the payload position)
        and the composite inertia about it of the vehicle with all UAVs level and rigid."""
        p = self.params_box_inertia()
        piv = self.pivots()
        m_pt = self.gimbal_mass + self.uav_mass
        M = self.total_mass
        c = m_pt * piv.sum(axis=0) / M
        J = p - self.frame_mass * _skew2(c)
        for q in piv:
            J = J + m_pt * -_skew2(q - c)
            J = J + np.diag(self.uav_inertia)
        return c, J

    def params_box_inertia(self) -> FloatArray:
        """Inertia of box + rods about the payload position (payload frame)."""
        a = 2.0 * self.payload_half_side
        h = self.payload_height
        m = self.payload_mass
        zc = self.payload_com_offset
        J = np.diag(
            [m * (a * a + h * h) / 12.0, m * (a * a + h * h) / 12.0, m * (2 * a * a) / 12.0]
        )
        J = J + m * -_skew2(np.array([0.0, 0.0, -zc]))
        L, rr = self.rod_length, self.rod_radius
        jr = np.diag(
            [
                self.rod_mass * (3 * rr * rr + L * L) / 12.0,
                self.rod_mass * (3 * rr * rr + L * L) / 12.0,
                0.5 * self.rod_mass * rr * rr,
            ]
        )
        th = self.pivot_angles
        for k in range(self.n_uavs):
            q = np.array(
                [self.rho * math.cos(th[k]), self.rho * math.sin(th[k]), 0.5 * h + 0.5 * L - zc]
            )
            J = J + jr + self.rod_mass * -_skew2(q)
        return J

    def collision_radius(self) -> float:
        """Radius of a ball about the payload position that holds every collision shape of
        the vehicle (box, rods, UAV disks) for any attitude and any gimbal angles."""
        a, h = self.payload_half_side, 0.5 * self.payload_height
        zc = self.payload_com_offset
        box = math.sqrt(2.0 * a * a + (h + zc) ** 2)
        rod_c = math.hypot(self.rho, h + 0.5 * self.rod_length - zc)  # every rod's centre
        rod = rod_c + math.hypot(self.rod_radius, 0.5 * self.rod_length)
        piv = float(np.max(np.linalg.norm(self.pivots(), axis=1)))
        disk = piv + math.hypot(self.uav_arm + self.prop_radius, 0.5 * self.uav_body_height)
        return max(box, rod, disk)

    def extents(self) -> tuple[FloatArray, FloatArray]:
        """(below, above): how far the level vehicle reaches from the payload position, per
        axis, towards -x/-y/-z and +x/+y/+z (rotor disks included)."""
        piv = self.pivots()
        disk = self.uav_arm + self.prop_radius
        half = self.payload_half_side
        xy = max(half, float(np.max(np.abs(piv[:, :2]))) + disk)
        top = float(piv[0, 2]) + 0.5 * self.uav_body_height
        bottom = 0.5 * self.payload_height + self.payload_com_offset
        return np.array([xy, xy, bottom]), np.array([xy, xy, top])


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _skew2(v: FloatArray) -> FloatArray:
    """[v]x [v]x (so that m * -[v]x^2 is the parallel-axis term)."""
    s = _skew(v)
    return s @ s


# --------------------------------------------------------------------------------------------
# URDF
# --------------------------------------------------------------------------------------------
def _inertia_xml(ixx: float, iyy: float, izz: float, ixy: float = 0, ixz: float = 0,
                 iyz: float = 0) -> str:
    # pybullet diagonalizes the tensor and rotates the inertial frame (the frame it reports)
    # to the principal axes: round-off off-diagonals with ixx == iyy would turn it by 45 deg.
    scale = max(abs(ixx), abs(iyy), abs(izz))
    ixy, ixz, iyz = (0.0 if abs(v) < 1e-9 * scale else v for v in (ixy, ixz, iyz))
    return (
        f'<inertia ixx="{ixx:.9g}" ixy="{ixy:.9g}" ixz="{ixz:.9g}" iyy="{iyy:.9g}" '
        f'iyz="{iyz:.9g}" izz="{izz:.9g}"/>'
    )


def urdf_text(params: UAVPayloadParams) -> str:
    """The URDF of the whole vehicle as one kinematic tree (see the module docstring)."""
    P = params
    a = 2.0 * P.payload_half_side
    h = P.payload_height
    zc = P.payload_com_offset
    Jp = P.params_box_inertia()
    th = P.pivot_angles
    parts = ['<?xml version="1.0"?>', '<robot name="multi_uav_payload">']
    parts += [
        '<material name="payload"><color rgba="0.85 0.55 0.2 1"/></material>',
        '<material name="rod"><color rgba="0.3 0.3 0.3 1"/></material>',
        '<material name="uav"><color rgba="0.15 0.35 0.8 1"/></material>',
        '<material name="prop"><color rgba="0.7 0.7 0.7 0.8"/></material>',
    ]
    links = ['<link name="payload">']
    links.append(
        f'<inertial><origin xyz="0 0 {zc:.9g}"/><mass value="{P.frame_mass:.9g}"/>'
        + _inertia_xml(Jp[0, 0], Jp[1, 1], Jp[2, 2], Jp[0, 1], Jp[0, 2], Jp[1, 2])
        + "</inertial>"
    )
    box = f'<geometry><box size="{a:.9g} {a:.9g} {h:.9g}"/></geometry>'
    links.append(f'<visual>{box}<material name="payload"/></visual>')
    links.append(f"<collision>{box}</collision>")
    for k in range(P.n_uavs):
        x, y = P.rho * math.cos(th[k]), P.rho * math.sin(th[k])
        z = 0.5 * h + 0.5 * P.rod_length
        cyl = (
            f'<origin xyz="{x:.9g} {y:.9g} {z:.9g}"/><geometry><cylinder '
            f'radius="{P.rod_radius:.9g}" length="{P.rod_length:.9g}"/></geometry>'
        )
        links.append(f'<visual>{cyl}<material name="rod"/></visual>')
        links.append(f"<collision>{cyl}</collision>")
    links.append("</link>")
    parts += links
    Jg = 1e-6
    Ju = P.uav_inertia
    d = P.uav_arm / math.sqrt(2.0)
    for k in range(P.n_uavs):
        x, y = P.rho * math.cos(th[k]), P.rho * math.sin(th[k])
        z = 0.5 * h + P.rod_length
        lim = (
            f'<limit lower="{-P.gimbal_limit:.9g}" upper="{P.gimbal_limit:.9g}" '
            'effort="0" velocity="100"/>'
        )
        parts.append(
            f'<joint name="roll_{k}" type="revolute"><parent link="payload"/>'
            f'<child link="gimbal_{k}"/><origin xyz="{x:.9g} {y:.9g} {z:.9g}"/>'
            f'<axis xyz="1 0 0"/>{lim}<dynamics damping="{P.gimbal_damping:.9g}"/></joint>'
        )
        parts.append(
            f'<link name="gimbal_{k}"><inertial><origin xyz="0 0 0"/>'
            f'<mass value="{P.gimbal_mass:.9g}"/>{_inertia_xml(Jg, Jg, Jg)}</inertial></link>'
        )
        parts.append(
            f'<joint name="pitch_{k}" type="revolute"><parent link="gimbal_{k}"/>'
            f'<child link="uav_{k}"/><origin xyz="0 0 0"/><axis xyz="0 1 0"/>{lim}'
            f'<dynamics damping="{P.gimbal_damping:.9g}"/></joint>'
        )
        bh = P.uav_body_height
        vis = [
            f'<visual><geometry><box size="0.08 0.08 {bh:.9g}"/></geometry>'
            '<material name="uav"/></visual>'
        ]
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            yaw = math.atan2(sy, sx)
            vis.append(
                f'<visual><origin xyz="{0.5 * sx * d:.9g} {0.5 * sy * d:.9g} 0" '
                f'rpy="0 0 {yaw:.9g}"/><geometry><box size="{P.uav_arm:.9g} 0.015 0.01"/>'
                '</geometry><material name="uav"/></visual>'
            )
            vis.append(
                f'<visual><origin xyz="{sx * d:.9g} {sy * d:.9g} {0.5 * bh:.9g}"/><geometry>'
                f'<cylinder radius="{P.prop_radius:.9g}" length="0.005"/></geometry>'
                '<material name="prop"/></visual>'
            )
        col = (
            f'<collision><geometry><cylinder radius="{P.uav_arm + P.prop_radius:.9g}" '
            f'length="{bh:.9g}"/></geometry></collision>'
        )
        parts.append(
            f'<link name="uav_{k}"><inertial><origin xyz="0 0 0"/>'
            f'<mass value="{P.uav_mass:.9g}"/>{_inertia_xml(*Ju)}</inertial>'
            + "".join(vis)
            + col
            + "</link>"
        )
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


_URDF_CACHE: dict[str, str] = {}
#: shipped URDFs of the default vehicles (regenerate with ``python -m
#: sttcbf_gym.envs.uav_model``); used when they match the generator byte for byte
ASSETS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")


def shipped_urdf_name(n_uavs: int) -> str:
    return f"multi_uav_payload_{n_uavs}.urdf"


def write_urdf(params: UAVPayloadParams, directory: str | None = None) -> str:
    """Path of a URDF file for ``params``: the shipped one in ``assets/`` when it matches,
    else one written once (content-addressed name) to ``directory`` (default: the system
    temp directory; the package may be read-only)."""
    text = urdf_text(params)
    key = hashlib.sha1(text.encode("utf-8")).hexdigest()[:16]
    cached = _URDF_CACHE.get(key)
    if cached is not None and os.path.exists(cached):
        return cached
    shipped = os.path.join(ASSETS_DIR, shipped_urdf_name(params.n_uavs))
    if directory is None and os.path.exists(shipped):
        with open(shipped, encoding="utf-8") as fh:
            if fh.read() == text:
                _URDF_CACHE[key] = shipped
                return shipped
    d = directory or os.path.join(tempfile.gettempdir(), "sttcbf_gym_urdf")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, f"multi_uav_payload_{params.n_uavs}_{key}.urdf")
    if not os.path.exists(path):
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    _URDF_CACHE[key] = path
    return path


# --------------------------------------------------------------------------------------------
# control stack
# --------------------------------------------------------------------------------------------
# The inner loop runs at the physics rate (240 Hz x N UAVs): it is compiled (numba) and works
# on plain scalars; the tuples pybullet returns go in as they are (no array conversion per
# physics step). Packed constants of a controller (one float64 array, see _pack):
_K_N, _K_M, _K_KATT, _K_KRATE, _K_KUAV, _K_KUAVR, _K_KPOS, _K_KVEL = range(8)
_K_CY, _K_SY, _K_TMAX = 8, 9, 10
_K_JB = 11  # composite inertia J_b (3 x 3, row-major)
_K_CB = 20  # composite centre of mass c_b (3)
_K_JU = 23  # UAV inertia diagonal (3)
_K_MIXINV = 26  # mix^-1 (4 x 4, row-major): rotor thrusts of (T, tau_x, tau_y, tau_z)
_K_MIX = 42  # mix (4 x 4, row-major): (T, tau_x, tau_y, tau_z) of the rotor thrusts
_K_APINV = 58  # A^+ (3N x 6, row-major)


@njit(cache=True, nogil=True)
def _rot9(x: float, y: float, z: float, w: float) -> tuple[float, ...]:
    """Row-major rotation matrix entries of the quaternion (x, y, z, w)."""
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip


@njit(cache=True, nogil=True)
def mix_rotors(
    K: FloatArray, T: float, tau_x: float, tau_y: float, out: FloatArray
) -> None:
    """Rotor thrusts (into ``out``, 4) for (collective T, roll and pitch torque, zero yaw
    torque), each in [0, t_max].

    Saturation keeps the collective (clipped to [0, 4 t_max]) and scales the torque down
    uniformly until every rotor is within [0, t_max]: a torque demand never changes the
    thrust the allocation asked for.
    """
    t_max = K[_K_TMAX]
    if T < 0.0:
        T = 0.0
    elif T > 4.0 * t_max:
        T = 4.0 * t_max
    s = 1.0
    for r in range(4):
        m = _K_MIXINV + 4 * r
        b = K[m] * T
        d = K[m + 1] * tau_x + K[m + 2] * tau_y
        out[r] = d
        if b + d > t_max:
            s = min(s, (t_max - b) / d)
        elif b + d < 0.0:
            s = min(s, -b / d)
    if s < 0.0:
        s = 0.0
    for r in range(4):
        t = K[_K_MIXINV + 4 * r] * T + s * out[r]
        out[r] = 0.0 if t < 0.0 else (t_max if t > t_max else t)


@njit(cache=True, nogil=True)
def _payload_wrench(
    K: FloatArray, a_des: tuple[float, float, float], R: tuple[float, ...],
    w: tuple[float, float, float],
) -> tuple[float, float, float, float, float, float]:
    """(F, tau) in the payload frame: feedback linearization of the vehicle for a_des (world)
    and the attitude PD moment to level at the held yaw (:meth:`PayloadController.wrench`)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    wx, wy, wz = w
    bx = r00 * wx + r10 * wy + r20 * wz  # body angular velocity
    by = r01 * wx + r11 * wy + r21 * wz
    bz = r02 * wx + r12 * wy + r22 * wz
    cy, sy = K[_K_CY], K[_K_SY]
    e01 = cy * r01 + sy * r11
    e02, e10 = cy * r02 + sy * r12, -sy * r00 + cy * r10
    e12 = -sy * r02 + cy * r12
    ex = 0.5 * (r21 - e12)
    ey = 0.5 * (e02 - r20)
    ez = 0.5 * (e10 - e01)
    ka, kr = K[_K_KATT], K[_K_KRATE]
    abx = -ka * ex - kr * bx
    aby = -ka * ey - kr * by
    abz = -ka * ez - kr * bz
    j00, j01, j02 = K[_K_JB], K[_K_JB + 1], K[_K_JB + 2]
    j10, j11, j12 = K[_K_JB + 3], K[_K_JB + 4], K[_K_JB + 5]
    j20, j21, j22 = K[_K_JB + 6], K[_K_JB + 7], K[_K_JB + 8]
    jwx = j00 * bx + j01 * by + j02 * bz
    jwy = j10 * bx + j11 * by + j12 * bz
    jwz = j20 * bx + j21 * by + j22 * bz
    tx = j00 * abx + j01 * aby + j02 * abz + (by * jwz - bz * jwy)
    ty = j10 * abx + j11 * aby + j12 * abz + (bz * jwx - bx * jwz)
    tz = j20 * abx + j21 * aby + j22 * abz + (bx * jwy - by * jwx)
    cbx, cby, cbz = K[_K_CB], K[_K_CB + 1], K[_K_CB + 2]
    rcx = r00 * cbx + r01 * cby + r02 * cbz
    rcy = r10 * cbx + r11 * cby + r12 * cbz
    rcz = r20 * cbx + r21 * cby + r22 * cbz
    awx = r00 * abx + r01 * aby + r02 * abz
    awy = r10 * abx + r11 * aby + r12 * abz
    awz = r20 * abx + r21 * aby + r22 * abz
    cx1, cy1, cz1 = wy * rcz - wz * rcy, wz * rcx - wx * rcz, wx * rcy - wy * rcx  # w x r_c
    M = K[_K_M]
    Fx = M * (a_des[0] + (awy * rcz - awz * rcy) + (wy * cz1 - wz * cy1))
    Fy = M * (a_des[1] + (awz * rcx - awx * rcz) + (wz * cx1 - wx * cz1))
    Fz = M * (a_des[2] + GRAVITY + (awx * rcy - awy * rcx) + (wx * cy1 - wy * cx1))
    fbx = r00 * Fx + r10 * Fy + r20 * Fz
    fby = r01 * Fx + r11 * Fy + r21 * Fz
    fbz = r02 * Fx + r12 * Fy + r22 * Fz
    return fbx, fby, fbz, tx, ty, tz


@njit(cache=True, nogil=True)
def _uav_rotors(
    K: FloatArray, i: int, R: tuple[float, ...], wb: tuple[float, float, float, float, float,
    float], uq: tuple[float, float, float, float], uw: tuple[float, float, float],
    out: FloatArray,
) -> None:
    """Allocation of the payload-frame wrench ``wb`` to UAV ``i`` and its thrust vectoring
    (:meth:`PayloadController.rotor_thrusts`): its four rotor thrusts into ``out``."""
    fbx, fby, fbz, tx, ty, tz = wb
    a = _K_APINV + 18 * i
    fx_b = K[a] * fbx + K[a + 1] * fby + K[a + 2] * fbz + K[a + 3] * tx + K[a + 4] * ty \
        + K[a + 5] * tz
    a += 6
    fy_b = K[a] * fbx + K[a + 1] * fby + K[a + 2] * fbz + K[a + 3] * tx + K[a + 4] * ty \
        + K[a + 5] * tz
    a += 6
    fz_b = K[a] * fbx + K[a + 1] * fby + K[a + 2] * fbz + K[a + 3] * tx + K[a + 4] * ty \
        + K[a + 5] * tz
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    fx = r00 * fx_b + r01 * fy_b + r02 * fz_b  # the UAV's allocated force, world frame
    fy = r10 * fx_b + r11 * fy_b + r12 * fz_b
    fz = r20 * fx_b + r21 * fy_b + r22 * fz_b
    u00, u01, zx, u10, u11, zy, u20, u21, zz = _rot9(uq[0], uq[1], uq[2], uq[3])
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    if fn > 1e-9:
        dx, dy, dz = fx / fn, fy / fn, fz / fn
    else:
        dx, dy, dz = 0.0, 0.0, 1.0
    T = fx * zx + fy * zy + fz * zz
    if T < 0.0:
        T = 0.0
    erx, ery, erz = zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx
    ox, oy, oz = uw
    wp = ox * zx + oy * zy + oz * zz
    px, py, pz = ox - wp * zx, oy - wp * zy, oz - wp * zz
    ku, kur = K[_K_KUAV], K[_K_KUAVR]
    ax_ = ku * erx - kur * px
    ay_ = ku * ery - kur * py
    az_ = ku * erz - kur * pz
    abx_ = u00 * ax_ + u10 * ay_ + u20 * az_
    aby_ = u01 * ax_ + u11 * ay_ + u21 * az_
    obx = u00 * ox + u10 * oy + u20 * oz
    oby = u01 * ox + u11 * oy + u21 * oz
    obz = zx * ox + zy * oy + zz * oz
    Jx, Jy, Jz = K[_K_JU], K[_K_JU + 1], K[_K_JU + 2]
    tau_x = Jx * abx_ + (oby * Jz * obz - obz * Jy * oby)
    tau_y = Jy * aby_ + (obz * Jx * obx - obx * Jz * obz)
    mix_rotors(K, T, tau_x, tau_y, out)


@njit(cache=True, nogil=True)
def _thrusts_kernel(
    K: FloatArray, a: FloatArray, q: FloatArray, w: FloatArray, uq: FloatArray,
    uw: FloatArray, out: FloatArray,
) -> None:
    R = _rot9(q[0], q[1], q[2], q[3])
    wb = _payload_wrench(K, (a[0], a[1], a[2]), R, (w[0], w[1], w[2]))
    for i in range(out.shape[0]):
        _uav_rotors(K, i, R, wb, (uq[i, 0], uq[i, 1], uq[i, 2], uq[i, 3]),
                    (uw[i, 0], uw[i, 1], uw[i, 2]), out[i])  # fmt: skip


@njit(cache=True, nogil=True)
def rotor_wrenches(K: FloatArray, thrusts: FloatArray, out: FloatArray) -> None:
    """Per UAV, the wrench of its rotors (the rotor model, module docstring) in its body
    frame: out[i] = (T, tau_x, tau_y, tau_z) = mix @ thrusts[i]; T acts along body z at the
    centre of mass, (tau_x, tau_y) are the rotor thrusts' moments, tau_z the drag torque."""
    for i in range(thrusts.shape[0]):
        for r in range(4):
            m = _K_MIX + 4 * r
            out[i, r] = (K[m] * thrusts[i, 0] + K[m + 1] * thrusts[i, 1]
                         + K[m + 2] * thrusts[i, 2] + K[m + 3] * thrusts[i, 3])  # fmt: skip


@njit(cache=True, nogil=True)
def link_wrenches(
    K: FloatArray, u: tuple[float, float, float], p0: tuple[float, float, float],
    v0: tuple[float, float, float], tau: float, pos: tuple[float, float, float],
    lin: tuple[float, float, float], orn: tuple[float, float, float, float],
    ang: tuple[float, float, float], uq: Any, uw: Any, thrusts: FloatArray, out: FloatArray,
) -> None:
    """One physics step of the whole control stack on pybullet's state tuples.

    ``u``: the held command; ``p0``, ``v0``: the payload state at the start of the hold and
    ``tau`` the time since (the optional in-period correction, :class:`ControllerGains`);
    ``pos``, ``lin``, ``orn``, ``ang``: the payload's base state (world); ``uq``, ``uw``: the
    UAVs' quaternions and angular velocities (world; tuples of N tuples). Fills ``thrusts``
    (N, 4) with the rotor thrusts and ``out`` (N, 4) with their wrenches
    (:func:`rotor_wrenches`).
    """
    kp, kv = K[_K_KPOS], K[_K_KVEL]
    hh = 0.5 * tau * tau
    a_des = (
        u[0] + kp * (p0[0] + tau * v0[0] + hh * u[0] - pos[0])
        + kv * (v0[0] + tau * u[0] - lin[0]),
        u[1] + kp * (p0[1] + tau * v0[1] + hh * u[1] - pos[1])
        + kv * (v0[1] + tau * u[1] - lin[1]),
        u[2] + kp * (p0[2] + tau * v0[2] + hh * u[2] - pos[2])
        + kv * (v0[2] + tau * u[2] - lin[2]),
    )
    R = _rot9(orn[0], orn[1], orn[2], orn[3])
    wb = _payload_wrench(K, a_des, R, ang)
    for i in range(thrusts.shape[0]):
        _uav_rotors(K, i, R, wb, uq[i], uw[i], thrusts[i])
    rotor_wrenches(K, thrusts, out)


@njit(cache=True, nogil=True)
def _rot_rows(q: FloatArray, out: FloatArray) -> None:
    for k in range(q.shape[0]):
        R = _rot9(q[k, 0], q[k, 1], q[k, 2], q[k, 3])
        for m in range(9):
            out[k, m] = R[m]


def quat_to_rot(q: FloatArray) -> FloatArray:
    """Rotation matrices of quaternions (x, y, z, w), shape (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    flat = np.ascontiguousarray(q.reshape(-1, 4))
    out = np.empty((flat.shape[0], 9))
    _rot_rows(flat, out)
    return out.reshape((*q.shape[:-1], 3, 3))


#: layout of :func:`vehicle_state`'s output for N UAVs: payload position, velocity,
#: quaternion, angular velocity (world), rotation matrix (row-major); then per UAV its
#: rotation matrix, then per UAV its angular velocity (world)
STATE_P, STATE_V, STATE_Q, STATE_W, STATE_R, STATE_RU = 0, 3, 6, 10, 13, 22


def state_size(n_uavs: int) -> int:
    return STATE_RU + 12 * n_uavs


@njit(cache=True, nogil=True)
def vehicle_state(
    pos: tuple[float, float, float], orn: tuple[float, float, float, float],
    lin: tuple[float, float, float], ang: tuple[float, float, float], uq: Any, uw: Any,
    out: FloatArray,
) -> None:
    """The vehicle state as one float64 array (layout ``STATE_*``) from pybullet's tuples
    (as for :func:`link_wrenches`)."""
    for k in range(3):
        out[STATE_P + k] = pos[k]
        out[STATE_V + k] = lin[k]
        out[STATE_W + k] = ang[k]
    for k in range(4):
        out[STATE_Q + k] = orn[k]
    R = _rot9(orn[0], orn[1], orn[2], orn[3])
    for m in range(9):
        out[STATE_R + m] = R[m]
    n = len(uq)
    for i in range(n):
        q = uq[i]
        Ru = _rot9(q[0], q[1], q[2], q[3])
        for m in range(9):
            out[STATE_RU + 9 * i + m] = Ru[m]
        w = uw[i]
        for k in range(3):
            out[STATE_RU + 9 * n + 3 * i + k] = w[k]


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the inner loops (all run at the physics rate).

    * ``k_pos``, ``k_vel``: in-period correction a_des = v + k_pos (p_ref - p) + k_vel
      (v_ref - v) towards the nominal double-integrator reference of the current hold
      (p_ref, v_ref restart from the measured state at every control instant); default 0
      (off): with the thrust-vectoring lag it made the measured tracking slightly worse;
    * ``k_att``, ``k_rate``: payload attitude PD, alpha_des = -k_att e_R - k_rate omega
      (1/s^2, 1/s; natural frequency 6 rad/s, damping 0.9);
    * ``k_uav``, ``k_uav_rate``: UAV thrust-direction PD, angular acceleration
      k_uav (z x z_des) - k_uav_rate omega_perp (natural frequency 45 rad/s, damping 0.75;
      faster gains trade a smaller error for smooth commands against a larger one for
      command jumps, which saturate the rotors).
    """

    k_pos: float = 0.0
    k_vel: float = 0.0
    k_att: float = 36.0
    k_rate: float = 10.8
    k_uav: float = 2025.0
    k_uav_rate: float = 67.5

    def __post_init__(self) -> None:
        for name in ("k_pos", "k_vel", "k_att", "k_rate", "k_uav", "k_uav_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


@dataclass
class PayloadController:
    """Feedback linearization, wrench allocation and thrust vectoring (module docstring)."""

    params: UAVPayloadParams
    gains: ControllerGains = field(default_factory=ControllerGains)

    def __post_init__(self) -> None:
        P = self.params
        n = P.n_uavs
        self.n = n
        self.M = P.total_mass
        self.c_b, self.J_b = P.composite()
        self.J_b_inv = np.linalg.inv(self.J_b)
        piv = P.pivots()
        A = np.zeros((6, 3 * n))
        for i in range(n):
            A[:3, 3 * i : 3 * i + 3] = np.eye(3)
            A[3:, 3 * i : 3 * i + 3] = _skew(piv[i] - self.c_b)
        if np.linalg.matrix_rank(A) < 6:
            raise ValueError("wrench map is rank deficient: pivots must not be collinear")
        self.A = A
        self.A_pinv = np.linalg.pinv(A)
        d = P.uav_arm / math.sqrt(2.0)
        # rotors: (x, y, spin) in the UAV body frame; spin +1 = drag torque +z
        self.rotors = np.array([[d, d, -1.0], [-d, d, 1.0], [-d, -d, -1.0], [d, -d, 1.0]])
        kappa = P.km / P.kf
        mix = np.stack(
            [np.ones(4), self.rotors[:, 1], -self.rotors[:, 0], kappa * self.rotors[:, 2]]
        )  # (T, tau_x, tau_y, tau_z) = mix @ t
        self.mix = mix
        self.mix_inv = np.linalg.inv(mix)
        self.kappa = kappa
        self.t_max = P.rotor_thrust_max
        self.J_u = np.array(P.uav_inertia)
        self.yaw0 = 0.0
        self._packed: FloatArray | None = None
        self._packed_for: tuple[ControllerGains, float] | None = None

    def set_yaw(self, yaw: float) -> None:
        """Yaw the payload attitude loop holds (radians)."""
        self.yaw0 = float(yaw)

    def packed(self) -> FloatArray:
        """The constants of the compiled inner loop as one float64 array (the ``_K_*``
        layout), rebuilt when the gains or the held yaw changed."""
        key = (self.gains, self.yaw0)
        if self._packed is None or self._packed_for != key:
            g = self.gains
            head = [self.n, self.M, g.k_att, g.k_rate, g.k_uav, g.k_uav_rate, g.k_pos,
                    g.k_vel, math.cos(self.yaw0), math.sin(self.yaw0), self.t_max]  # fmt: skip
            K = np.concatenate([
                np.array(head, dtype=np.float64), self.J_b.ravel(), self.c_b, self.J_u,
                self.mix_inv.ravel(), self.mix.ravel(), self.A_pinv.ravel(),
            ])  # fmt: skip
            assert K.size == _K_APINV + 18 * self.n
            self._packed, self._packed_for = K, key
        return self._packed

    def thrusts(
        self,
        a_des: Sequence[float],
        q: Sequence[float],
        w: Sequence[float],
        uav_q: Sequence[Sequence[float]],
        uav_w: Sequence[Sequence[float]],
    ) -> list[list[float]]:
        """Rotor thrusts (N lists of 4) for the desired payload acceleration ``a_des`` (world).

        ``q``, ``w``: payload quaternion (x, y, z, w) and world angular velocity; ``uav_q``,
        ``uav_w``: the same for every UAV. The compiled scalar implementation of
        :meth:`wrench` followed by :meth:`rotor_thrusts` (equal results; these numpy forms
        are its reference), the code the environment runs at every physics step
        (:func:`link_wrenches`).
        """
        f8 = np.float64
        out = np.empty((self.n, 4))
        _thrusts_kernel(
            self.packed(), np.asarray(a_des, dtype=f8), np.asarray(q, dtype=f8),
            np.asarray(w, dtype=f8), np.asarray(uav_q, dtype=f8).reshape(self.n, 4),
            np.asarray(uav_w, dtype=f8).reshape(self.n, 3), out,
        )  # fmt: skip
        return out.tolist()

    def wrench(
        self, a_des: FloatArray, R: FloatArray, omega: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Per-UAV world force vectors (N, 3) and the body-frame moment for a_des (world)."""
        g = self.gains
        Rt = R.T
        w_b = Rt @ omega
        # attitude error to level at yaw0: R_d = Rz(yaw0)
        cy, sy = math.cos(self.yaw0), math.sin(self.yaw0)
        Rd = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        E = Rd.T @ R
        Em = 0.5 * (E - E.T)
        e_R = np.array([Em[2, 1], Em[0, 2], Em[1, 0]])
        alpha_b = -g.k_att * e_R - g.k_rate * w_b
        Jw = self.J_b @ w_b
        tau_b = self.J_b @ alpha_b + np.cross(w_b, Jw)
        r_c = R @ self.c_b
        alpha_w = R @ alpha_b
        acc_com = a_des + np.cross(alpha_w, r_c) + np.cross(omega, np.cross(omega, r_c))
        F = self.M * (acc_com + np.array([0.0, 0.0, GRAVITY]))
        wb = np.concatenate([Rt @ F, tau_b])
        f_b = (self.A_pinv @ wb).reshape(self.n, 3)
        return f_b @ Rt, tau_b

    def rotor_thrusts(
        self, f_w: FloatArray, R_u: FloatArray, omega_u: FloatArray
    ) -> FloatArray:
        """Thrust vectoring: rotor thrusts (N, 4) for allocated forces f_w (N, 3) given the UAV
        rotations R_u (N, 3, 3) and angular velocities omega_u (N, 3), world frame."""
        g = self.gains
        zb = R_u[:, :, 2]
        fn = np.linalg.norm(f_w, axis=1, keepdims=True)
        zd = np.where(fn > 1e-9, f_w / np.maximum(fn, 1e-9), np.array([0.0, 0.0, 1.0]))
        T = np.maximum(np.sum(f_w * zb, axis=1), 0.0)
        err = np.cross(zb, zd)
        w_par = np.sum(omega_u * zb, axis=1, keepdims=True) * zb
        w_perp = omega_u - w_par
        acc_w = g.k_uav * err - g.k_uav_rate * w_perp
        acc_b = np.einsum("nji,nj->ni", R_u, acc_w)
        w_b = np.einsum("nji,nj->ni", R_u, omega_u)
        tau_b = self.J_u * acc_b + np.cross(w_b, self.J_u * w_b)
        K = self.packed()
        out = np.empty((self.n, 4))
        for i in range(self.n):
            mix_rotors(K, float(T[i]), float(tau_b[i, 0]), float(tau_b[i, 1]), out[i])
        return out


if __name__ == "__main__":  # regenerate the shipped URDFs
    os.makedirs(ASSETS_DIR, exist_ok=True)
    for n in (3, 4):
        out = os.path.join(ASSETS_DIR, shipped_urdf_name(n))
        with open(out, "w", encoding="utf-8") as fh:
            fh.write(urdf_text(UAVPayloadParams(n_uavs=n)))
        print(out)
