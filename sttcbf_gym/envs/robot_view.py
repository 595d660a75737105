"""Pictures of the omnidirectional-robot task (used by ``OmniRobotPTRASEnv.render``).

One matplotlib figure per view, built once per task. In ``rgb_array`` mode the static part
(X, S, T, static obstacles, axes) is rendered once and cached as a pixel buffer; each frame
restores that buffer and draws only the moving artists (blitting), so a frame costs a few
milliseconds instead of a full figure redraw.

Drawn each frame: the tube slice [gamma_lower(t), gamma_upper(t)] (orange box), the
barrier's 0-superlevel set C(t) = {x : b(t, x) >= 0} (dashed orange curve), the path so far,
the robot with its heading, moving obstacles, and the time and b(t, x) in the title.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sttcbf_gym.barrier import barrier_of_error
from sttcbf_gym.envs.frames import has_display, label_font
from sttcbf_gym.spec import Spec
from sttcbf_gym.tube import Tube

__all__ = ["RobotView", "check_human_display", "human_mode_available", "superlevel_boundary"]

FloatArray = NDArray[np.float64]

#: matplotlib's non-interactive built-in backends (a fallback list for matplotlib < 3.9,
#: which has no backend registry)
_NON_INTERACTIVE = ("agg", "cairo", "pdf", "pgf", "ps", "svg", "template")
#: backends that open windows through a desktop toolkit and so need a display (on Linux)
_TOOLKITS = ("gtk", "qt", "tk", "wx")


def _non_interactive_backends() -> tuple[str, ...]:
    try:
        from matplotlib.backends import BackendFilter, backend_registry
    except ImportError:  # matplotlib < 3.9
        return _NON_INTERACTIVE
    return tuple(backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE))


def _backend_if_known() -> str | None:
    """matplotlib's backend if it is already decided, without importing pyplot (which would
    probe GUI toolkits): pyplot's if imported, else $MPLBACKEND, else None."""
    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:
        return str(plt.get_backend()).lower()
    env = os.environ.get("MPLBACKEND")
    return env.lower() if env else None


def human_mode_available() -> bool:
    """A cheap guess whether ``check_human_display`` would pass (no pyplot import): used to
    list ``"human"`` in an env's ``metadata["render_modes"]`` only where it can work."""
    if not has_display():
        return False
    backend = _backend_if_known()
    return backend is None or backend not in _non_interactive_backends()


def check_human_display() -> None:
    """Raise ``RuntimeError`` if ``render_mode='human'`` cannot show a matplotlib window:
    the backend is non-interactive (e.g. 'agg', which pyplot falls back to without a
    display), or a toolkit backend has no display to open a window on."""
    import matplotlib.pyplot as plt

    backend = str(plt.get_backend()).lower()
    where = "" if has_display() else " (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    if backend in _non_interactive_backends():
        problem = f"matplotlib's backend {backend!r} is non-interactive{where}"
    elif not has_display() and any(backend.startswith(k) for k in _TOOLKITS):
        problem = f"matplotlib's backend {backend!r} needs a display{where}"
    else:
        return
    raise RuntimeError(
        f"render_mode='human' draws into a window, but {problem}, so nothing would be shown: "
        "use render_mode='rgb_array' (frames as arrays, e.g. for "
        "gymnasium.wrappers.RecordVideo) or None, or set DISPLAY and an interactive "
        "matplotlib backend (e.g. MPLBACKEND=TkAgg)"
    )


def superlevel_boundary(a1: float, a2: float, n_points: int = 181) -> FloatArray:
    """The boundary of {e : b(e) >= 0} in normalized error coordinates, shape (n_points, 2)
    (closed: the last point repeats the first).

    C(t) is this curve mapped by x = c(t) + r(t) e: in error coordinates the set does not
    depend on t. b decreases along every ray from e = 0 (it is a decreasing function of
    each |e_i|), so the boundary point on each ray is found by bisection.
    """
    ang = np.linspace(0.0, 2.0 * math.pi, n_points)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    lo = np.zeros(n_points)
    hi = np.full(n_points, math.sqrt(2.0))  # C(t) lies inside the tube box |e_i| < 1
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        inside = barrier_of_error(mid[:, None] * d, a1, a2)[0] >= 0.0
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    pts = lo[:, None] * d
    pts[-1] = pts[0]
    return pts


class RobotView:
    """A reusable picture of one robot task; ``draw`` updates it, ``rgb`` returns pixels.

    Args:
        px: width and height of the frame in pixels.
        interactive: draw into a pyplot window (``human`` mode) instead of an off-screen
            canvas; the window is redrawn fully, without the cached background.
    """

    def __init__(self, px: int = 500, *, interactive: bool = False) -> None:
        if not (isinstance(px, int) and px >= 64):
            raise ValueError(f"px must be an int >= 64, got {px!r}")
        self.px = px
        self.interactive = interactive
        dpi = 100
        if interactive:
            import matplotlib.pyplot as plt

            plt.ion()
            self.fig = plt.figure(figsize=(px / dpi, px / dpi), dpi=dpi)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=(px / dpi, px / dpi), dpi=dpi)
            FigureCanvasAgg(self.fig)
        self._font = max(6.0, 10.0 * px / 500.0)
        self.ax = self.fig.add_axes((0.13, 0.1, 0.84, 0.82))
        self._key: tuple[Any, ...] | None = None
        self._background: Any = None
        self._c_curve: FloatArray = np.zeros((0, 2))

    # ------------------------------------------------------------------------------------
    def _build(self, spec: Spec, a1: float, a2: float, t: float) -> None:
        """Everything that is fixed for one task; the moving artists start empty."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Circle, Rectangle

        ax, fs = self.ax, self._font
        ax.clear()
        X = spec.X
        ax.add_patch(Rectangle(tuple(X.lower), *X.size, fill=False, ec="black", lw=1.5))
        self._moving: list[tuple[Any, Any]] = []
        for u in spec.unsafe:
            b = u.at(t)
            patch = Rectangle(tuple(b.lower), *b.size, fc="tab:red", alpha=0.6, ec="darkred")
            ax.add_patch(patch)
            if not u.is_static:
                self._moving.append((u, patch))
        for box, col, name in (
            (spec.initial_set, "tab:blue", "S"),
            (spec.target_set, "tab:green", "T"),
        ):
            ax.add_patch(Rectangle(tuple(box.lower), *box.size, fc=col, alpha=0.3, ec=col))
            ax.text(*box.center, name, ha="center", va="center", color=col, fontsize=1.2 * fs)
        pad = 0.05 * float(X.size.max())
        ax.set_xlim(X.lower[0] - pad, X.upper[0] + pad)
        ax.set_ylim(X.lower[1] - pad, X.upper[1] + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("x1 [m]", fontsize=fs)
        ax.set_ylabel("x2 [m]", fontsize=fs)
        ax.tick_params(labelsize=0.9 * fs)
        orange = "tab:orange"
        self._tube = Rectangle((0, 0), 1, 1, fc=orange, alpha=0.15, ec=orange, lw=1.5)
        self._tube_edge = Rectangle((0, 0), 1, 1, fill=False, ec=orange, lw=1.5)
        ax.add_patch(self._tube)
        ax.add_patch(self._tube_edge)
        (self._c_line,) = ax.plot([], [], "--", color="darkorange", lw=1.2)
        self._c_curve = superlevel_boundary(a1, a2)
        (self._path,) = ax.plot([], [], "-", color="tab:purple", lw=1.2)
        radius = 0.022 * float(X.size.max())
        self._radius = radius
        self._robot = Circle((0, 0), radius, fc="tab:gray", ec="black", zorder=5)
        ax.add_patch(self._robot)
        (self._heading,) = ax.plot([], [], "-", color="black", lw=2, zorder=6)
        self._title = ax.set_title("", fontsize=fs)
        ax.legend(
            handles=[
                Rectangle((0, 0), 1, 1, fc=orange, alpha=0.3, ec=orange,
                          label="tube [γL(t), γU(t)]"),
                Line2D([], [], ls="--", color="darkorange", label="C(t): b(t, x) ≥ 0"),
                Line2D([], [], color="tab:purple", label="path"),
            ],
            loc="lower right", fontsize=0.8 * fs, framealpha=0.8,
        )
        self._dynamic = [
            *(pt for _, pt in self._moving), self._tube, self._tube_edge, self._c_line,
            self._path, self._robot, self._heading,
        ]
        if not self.interactive:
            # moving artists are left out of full draws and blitted onto the cached background;
            # the title is written with Pillow (matplotlib's text layout costs ~5 ms a frame)
            for a in (*self._dynamic, self._title):
                a.set_animated(True)
            self.fig.canvas.draw()
            self._background = self.fig.canvas.copy_from_bbox(self.fig.bbox)
            self._title_xy = (0.5 * (ax.bbox.x0 + ax.bbox.x1), self.px - ax.bbox.y1 - 4.0)

    def draw(
        self,
        spec: Spec,
        tube: Tube,
        t: float,
        state: Sequence[float],
        path: Sequence[tuple[float, float]],
        b: float,
        a1: float,
        a2: float,
    ) -> None:
        """Update the picture to time ``t``: robot at ``state`` = (x1, x2, theta), the path
        so far, the barrier value ``b``; (a1, a2) are the barrier's parameters."""
        key = (id(spec), a1, a2)
        if key != self._key:
            self._build(spec, a1, a2, t)
            self._key = key
            self._spec = spec  # keeps id(spec) from being reused while the key refers to it
        for u, patch in self._moving:
            patch.set_xy(tuple(u.at(t).lower))
        lo, hi = tube.gamma(t)
        for rect in (self._tube, self._tube_edge):
            rect.set_xy((float(lo[0]), float(lo[1])))
            rect.set_width(float(hi[0] - lo[0]))
            rect.set_height(float(hi[1] - lo[1]))
        c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
        curve = c + r * self._c_curve
        self._c_line.set_data(curve[:, 0], curve[:, 1])
        if path:
            xs, ys = zip(*path)  # noqa: B905
            self._path.set_data(xs, ys)
        x1, x2, th = (float(v) for v in state[:3])
        self._robot.center = (x1, x2)
        L = 2.0 * self._radius
        self._heading.set_data([x1, x1 + L * math.cos(th)], [x2, x2 + L * math.sin(th)])
        self._title.set_text(f"t = {t:.2f} s   b = {b:.3f}")

    def rgb(self) -> NDArray[np.uint8]:
        """The current picture as an (px, px, 3) uint8 array (off-screen views only)."""
        if self.interactive or self._background is None:
            raise RuntimeError("rgb() needs an off-screen view on which draw() was called")
        from PIL import Image, ImageDraw

        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        for a in self._dynamic:
            self.fig.draw_artist(a)
        # Pillow drops the alpha channel ~20x faster than numpy's strided copy of [..., :3]
        img = Image.frombuffer("RGBA", (self.px, self.px), canvas.buffer_rgba(), "raw", "RGBA",
                               0, 1).convert("RGB")
        ImageDraw.Draw(img).text(self._title_xy, self._title.get_text(), fill="black",
                                 font=label_font(round(self._font * 100 / 72)), anchor="ms")
        return np.array(img)

    def show(self, pause: float) -> None:
        """Redraw the window (interactive views) and let the GUI process events."""
        import matplotlib.pyplot as plt

        self.fig.canvas.draw_idle()
        plt.pause(pause)

    def close(self) -> None:
        if self.interactive:
            import matplotlib.pyplot as plt

            plt.close(self.fig)
