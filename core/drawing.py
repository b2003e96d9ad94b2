"""Raster plots for PNG files, drawn with OpenCV: the core's one way of making a picture.

Reports are HTML with hand-written SVG (:mod:`.report_html`); every PNG (the planner's
map, cross sections, error maps) is drawn here with OpenCV, which Bathywarp needs
anyway and which Blender's Python has through the extension's wheels; matplotlib is
not bundled with the extension, so the panel could not rely on it.
"""
from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path

FONT = cv2.FONT_HERSHEY_SIMPLEX
BLACK, GREY, LIGHT = (0, 0, 0), (90, 90, 90), (230, 230, 230)


def nice_ticks(lo: float, hi: float, n: int = 6) -> NDArray[np.float64]:
    """About ``n`` round tick values (1, 2, 2.5 or 5 × 10^k apart) covering [lo, hi]."""
    span = max(hi - lo, 1e-9)
    raw = span / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    return np.arange(np.ceil(lo / step) * step, hi + 1e-9 * span, step)


def write_png(path: str, image: NDArray[np.uint8]) -> None:
    """Write a BGR image as PNG, atomically."""
    with atomic_path(path, ".png") as tmp:
        if not cv2.imwrite(tmp, image):
            raise OSError(f"{path}: could not write the plot")


def text(img: NDArray[np.uint8], s: str, at: tuple[int, int], scale: float = 0.5, colour=BLACK,
         thickness: int = 1) -> None:
    cv2.putText(img, s, at, FONT, scale, colour, thickness, cv2.LINE_AA)
