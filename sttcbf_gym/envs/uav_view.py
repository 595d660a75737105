"""Frames of the multi-UAV task (used by ``MultiUAVPayloadEnv.render`` in ``rgb_array`` mode).

pybullet's TinyRenderer (the only renderer without a GL context) draws every visual shape
opaque and skips fully transparent ones. So the vehicle and the floor are rendered by
pybullet, the task's boxes (obstacles, waypoints, the current tube slice) are kept at alpha
0 in the simulator and composited here as translucent volumes: per pixel, the camera ray is
intersected with each box and tinted where the box lies in front of the surface pybullet
drew (its depth buffer), with the box edges outlined, front and back. The camera follows the
payload; the payload's path is drawn as a trail (hidden where something is in front of it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.envs.frames import label_font

__all__ = ["BoxStyle", "Floor", "FollowCamera", "TranslucentBox"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BoxStyle:
    """Colour (RGB in [0, 1]), opacity of the fill and of the edges."""

    rgb: tuple[float, float, float]
    alpha: float = 0.3
    edge_alpha: float = 0.9


@dataclass(frozen=True)
class TranslucentBox:
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    style: BoxStyle


class FollowCamera:
    """A pybullet camera that looks at a target point from a fixed direction and distance.

    Args:
        width, height: frame size in pixels.
        distance: camera-to-target distance (m); ``yaw``, ``pitch`` (degrees) as in
            ``pybullet.computeViewMatrixFromYawPitchRoll`` (z up).
        fov: vertical field of view (degrees); ``near``, ``far``: clipping planes (m).
    """

    def __init__(
        self,
        width: int = 480,
        height: int = 360,
        *,
        distance: float = 3.2,
        yaw: float = -20.0,
        pitch: float = -28.0,
        fov: float = 60.0,
        near: float = 0.05,
        far: float = 60.0,
    ) -> None:
        self.width, self.height = int(width), int(height)
        self.distance, self.yaw, self.pitch = float(distance), float(yaw), float(pitch)
        self.fov, self.near, self.far = float(fov), float(near), float(far)
        # per-pixel ray directions in camera coordinates (OpenGL: the camera looks along -z)
        ty = math.tan(math.radians(self.fov) / 2.0)
        tx = ty * self.width / self.height
        xs = (2.0 * (np.arange(self.width) + 0.5) / self.width - 1.0) * tx
        ys = (1.0 - 2.0 * (np.arange(self.height) + 0.5) / self.height) * ty
        d = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], -1.0), axis=-1)
        ray_len = np.linalg.norm(d, axis=-1)
        self._ray_len = ray_len.astype(np.float32)  # length of the ray with unit view depth
        self._rays_cam = (d / ray_len[..., None]).astype(np.float32)
        self._rays_for: FloatArray | None = None
        self._rays_world: tuple[tuple[Any, ...], tuple[Any, ...]] = ((), ())

    # ------------------------------------------------------------------------------------
    def matrices(self, client: Any, target: Sequence[float]) -> tuple[list, list]:
        """(view, projection) matrices of the camera looking at ``target``."""
        view = client.computeViewMatrixFromYawPitchRoll(
            [float(v) for v in target], self.distance, self.yaw, self.pitch, 0.0, 2
        )
        proj = client.computeProjectionMatrixFOV(
            self.fov, self.width / self.height, self.near, self.far
        )
        return view, proj

    def frame(
        self,
        client: Any,
        target: Sequence[float],
        boxes: Sequence[TranslucentBox],
        trail: FloatArray,
        floor: Floor | None = None,
        text: str = "",
    ) -> NDArray[np.uint8]:
        """Render the pybullet ``client`` (a ``BulletClient``) looking at ``target``, add the
        ``floor``, composite ``boxes`` and the ``trail`` (k, 3), write ``text`` in the top-left
        corner; returns (height, width, 3) uint8."""
        w, h = self.width, self.height
        view, proj = self.matrices(client, target)
        img = client.getCameraImage(
            w, h, view, proj, renderer=client.ER_TINY_RENDERER,
            flags=client.ER_NO_SEGMENTATION_MASK,
        )
        rgb = np.reshape(np.asarray(img[2], dtype=np.uint8), (h, w, 4))
        depth = np.reshape(np.asarray(img[3], dtype=np.float32), (h, w))
        V = np.asarray(view, dtype=np.float64).reshape(4, 4).T  # pybullet: column-major
        R, tvec = V[:3, :3], V[:3, 3]
        eye = -R.T @ tvec
        rays, inv = self._world_rays(R)
        # distance along each ray to the surface pybullet drew (inf where it drew nothing)
        n, f = self.near, self.far
        z_eye = 2.0 * n * f / (f + n - (2.0 * depth - 1.0) * (f - n))
        scene = np.where(depth < 1.0, z_eye * self._ray_len, np.float32(np.inf))
        # colour planes, one contiguous (h, w) array per channel: numpy is slow on (h, w, 3)
        planes = tuple(rgb[..., c].astype(np.float32) * np.float32(1.0 / 255.0)
                       for c in range(3))
        shot = _Shot(eye, rays, inv, scene, planes, math.radians(self.fov) / h)
        if floor is not None:
            _draw_floor(shot, floor)
        for box in sorted(boxes, key=lambda b: -_centre_distance(b, eye)):
            win = self._window(view, proj, box)
            if win is not None:
                _composite(shot, box, win)
        frame = np.stack(
            [(np.clip(pl, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8) for pl in shot.out], axis=-1
        )
        return _overlay(frame, self._project(view, proj, trail), trail, eye, scene, text)

    def _world_rays(self, R: FloatArray) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
        """World ray directions R^T d per pixel (one 2-D array per axis, for fast elementwise
        work) and their inverses (slab tests). The camera only translates while it follows
        its target, so they are computed once per orientation."""
        if self._rays_for is None or not np.array_equal(self._rays_for, R):
            rays = tuple(
                np.ascontiguousarray(self._rays_cam @ R[:, a].astype(np.float32))
                for a in range(3)
            )
            tiny = np.float32(1e-9)  # an axis-parallel ray never crosses that axis' slabs
            inv = tuple(1.0 / np.where(np.abs(r) < tiny, tiny, r) for r in rays)
            self._rays_world = (rays, inv)
            self._rays_for = R.copy()
        return self._rays_world

    def _window(self, view: list, proj: list, box: TranslucentBox) -> tuple[slice, slice] | None:
        """Pixel rows and columns that the box can cover (None: off-screen)."""
        lo, hi = np.asarray(box.lower), np.asarray(box.upper)
        corners = np.array([[(hi if (k >> a) & 1 else lo)[a] for a in range(3)]
                            for k in range(8)])
        px = self._project(view, proj, corners)
        if np.any(px[:, 2] <= self.near):  # a corner behind the camera: use the whole frame
            return slice(0, self.height), slice(0, self.width)
        x0 = int(max(np.floor(px[:, 0].min()) - 2, 0))
        x1 = int(min(px[:, 0].max() + 3, self.width))
        y0 = int(max(np.floor(px[:, 1].min()) - 2, 0))
        y1 = int(min(px[:, 1].max() + 3, self.height))
        if x0 >= x1 or y0 >= y1:
            return None
        return slice(y0, y1), slice(x0, x1)

    def _project(self, view: list, proj: list, pts: FloatArray) -> FloatArray:
        """Pixel coordinates and view depth of points (k, 3): columns x, y, depth."""
        if len(pts) == 0:
            return np.zeros((0, 3))
        V = np.asarray(view, dtype=np.float64).reshape(4, 4).T
        P = np.asarray(proj, dtype=np.float64).reshape(4, 4).T
        hom = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
        cam = hom @ V.T
        clip = cam @ P.T
        with np.errstate(divide="ignore", invalid="ignore"):
            ndc = clip[:, :3] / clip[:, 3:4]
        x = (ndc[:, 0] + 1.0) * 0.5 * self.width
        y = (1.0 - ndc[:, 1]) * 0.5 * self.height
        return np.stack([x, y, -cam[:, 2]], axis=1)


@dataclass
class _Shot:
    """One frame being composited: camera position, per-pixel rays and scene distances."""

    eye: FloatArray
    rays: tuple[NDArray[np.float32], ...]  # world directions, one (h, w) array per axis
    inv_rays: tuple[NDArray[np.float32], ...]  # their inverses
    scene: NDArray[np.float32]
    out: tuple[NDArray[np.float32], ...]  # red, green, blue planes (h, w) in [0, 1]
    pix: float  # angle of one pixel (rad)


def _centre_distance(box: TranslucentBox, eye: FloatArray) -> float:
    c = 0.5 * (np.asarray(box.lower) + np.asarray(box.upper))
    return float(np.linalg.norm(c - eye))


def _on_edge(pts: list[Any], lo: list[float], hi: list[float], tol: Any) -> Any:
    """Points on the box surface within ``tol`` of two faces at once: on an edge."""
    count = 0
    for a in range(3):
        count = count + ((np.abs(pts[a] - lo[a]) < tol) | (np.abs(pts[a] - hi[a]) < tol))
    return count >= 2


def _composite(shot: _Shot, box: TranslucentBox, win: tuple[slice, slice]) -> None:
    """Tint the pixels of ``win`` whose rays pass through the box in front of the scene."""
    # Python floats keep the float32 arrays float32 (numpy scalars would promote them)
    lo, hi = [float(v) for v in box.lower], [float(v) for v in box.upper]
    eye = [float(v) for v in shot.eye]
    rays = [r[win] for r in shot.rays]
    scene = shot.scene[win]
    t_in = t_out = None
    for a in range(3):
        inv = shot.inv_rays[a][win]
        t1, t2 = (lo[a] - eye[a]) * inv, (hi[a] - eye[a]) * inv
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        t_in = near if t_in is None else np.maximum(t_in, near)
        t_out = far if t_out is None else np.minimum(t_out, far)
    assert t_in is not None and t_out is not None
    t_in = np.maximum(t_in, 0.0)
    hit = (t_in < t_out) & (t_in < scene)
    if not hit.any():
        return
    ti, to = t_in[hit], t_out[hit]
    rh = [r[hit] for r in rays]
    # about one pixel wide at the hit's distance
    edge = _on_edge([eye[a] + ti * rh[a] for a in range(3)], lo, hi, 1.2 * shot.pix * ti)
    back = to < scene[hit]  # the far side is visible through the box
    edge_back = back & _on_edge([eye[a] + to * rh[a] for a in range(3)], lo, hi,
                                1.2 * shot.pix * to)
    st = box.style
    a = np.where(edge, st.edge_alpha, np.where(edge_back, 0.6 * st.edge_alpha, st.alpha))
    a = a.astype(np.float32)
    a_shade = a * np.where(edge | edge_back, np.float32(0.6), np.float32(1.0))  # dark edges
    for plane, c in zip(shot.out, st.rgb, strict=True):
        sub = plane[win]
        sub[hit] = (1.0 - a) * sub[hit] + a_shade * float(c)


@dataclass(frozen=True)
class Floor:
    """The floor rectangle [lower, upper] (x, y) at height z, drawn here instead of by
    pybullet (TinyRenderer shades a floor that fills the frame slowly), with a 1 m grid and
    the soft shadow of a disc of ``shadow_radius`` below ``shadow_xy``."""

    z: float
    lower: tuple[float, float]
    upper: tuple[float, float]
    shadow_xy: tuple[float, float] | None = None
    shadow_radius: float = 0.4
    rgb: tuple[float, float, float] = (0.84, 0.84, 0.82)


def _draw_floor(shot: _Shot, floor: Floor) -> None:
    """Paint the floor where it is nearer than anything pybullet drew; it becomes the scene
    surface there (so boxes and the trail are occluded by it correctly)."""
    # Python floats keep the float32 arrays float32 (numpy scalars would promote them)
    ex, ey, ez = (float(v) for v in shot.eye)
    rx, ry, _ = shot.rays
    inv_z = shot.inv_rays[2]
    t = (float(floor.z) - ez) * inv_z
    x = ex + t * rx
    y = ey + t * ry
    on = (t > 0.0) & (t < shot.scene) & (x >= floor.lower[0]) & (x <= floor.upper[0]) & (
        y >= floor.lower[1]) & (y <= floor.upper[1])
    if not on.any():
        return
    # grid lines about one pixel wide: the ground one pixel covers grows at grazing angles
    tol = np.minimum((0.8 * shot.pix) * t * np.minimum(np.abs(inv_z), 20.0), 0.1)
    line = (np.abs(x - np.rint(x)) < tol) | (np.abs(y - np.rint(y)) < tol)
    shade = np.where(line, np.float32(0.8), np.float32(1.0))
    if floor.shadow_xy is not None:
        sx, sy = (float(v) for v in floor.shadow_xy)
        d2 = ((x - sx) ** 2 + (y - sy) ** 2) * (1.0 / float(floor.shadow_radius) ** 2)
        shade *= 1.0 - 0.35 * np.exp(-2.0 * np.minimum(d2, 20.0))
    for plane, c in zip(shot.out, floor.rgb, strict=True):
        np.copyto(plane, shade * float(c), where=on)
    np.copyto(shot.scene, t, where=on)


def _overlay(
    frame: NDArray[np.uint8],
    pix: FloatArray,
    trail: FloatArray,
    eye: FloatArray,
    scene: FloatArray,
    text: str,
) -> NDArray[np.uint8]:
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h, w = scene.shape
    if len(pix) >= 2:
        xi = np.clip(np.round(pix[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(pix[:, 1]).astype(int), 0, h - 1)
        inside = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
        dist = np.linalg.norm(trail - eye, axis=1)
        # visible unless a surface is in front of the point (1 cm + 0.5 % slack for the
        # depth buffer's resolution)
        seen = inside & (pix[:, 2] > 0) & (dist <= scene[yi, xi] + 0.01 + 0.005 * dist)
        for k in range(len(pix) - 1):
            if seen[k] and seen[k + 1]:
                draw.line(
                    [(pix[k, 0], pix[k, 1]), (pix[k + 1, 0], pix[k + 1, 1])],
                    fill=(110, 40, 170), width=3,
                )
    if text:
        font = label_font(13)
        x0, y0, x1, y1 = draw.textbbox((8, 6), text, font=font)
        draw.rectangle((x0 - 4, y0 - 3, x1 + 4, y1 + 3), fill=(255, 255, 255))
        draw.text((8, 6), text, fill=(0, 0, 0), font=font)
    return np.asarray(img).copy()
