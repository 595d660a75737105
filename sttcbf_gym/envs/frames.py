"""Small helpers shared by the environments' pictures (no environment logic here)."""

from __future__ import annotations

import functools
import os
import sys
from typing import Any

__all__ = ["has_display", "label_font"]


def has_display() -> bool:
    """Whether a window can be opened: on Linux a DISPLAY or WAYLAND_DISPLAY must be set;
    macOS and Windows always have a window system."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@functools.lru_cache(maxsize=8)
def label_font(size_px: int) -> Any:
    """Pillow font of matplotlib's default family (DejaVu Sans, shipped with matplotlib) at
    ``size_px`` pixels, for text written straight into frames."""
    from matplotlib import font_manager
    from PIL import ImageFont

    return ImageFont.truetype(font_manager.findfont(font_manager.FontProperties()), size_px)
