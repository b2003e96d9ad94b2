"""Cross sections: surfaces sampled along a polyline, written as CSV and drawn as a PNG plot.

The plot is drawn with OpenCV (axes, ticks, labels, legend) so that it works inside
Blender, where matplotlib is not available.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .atomic import atomic_path
from .drawing import nice_ticks, write_png
from .errors import SettingsError
from .raster import Raster


@dataclass(frozen=True)
class Profile:
    distance: NDArray[np.float64]           # (K,) along the polyline from its start (m)
    xy: NDArray[np.float64]                 # (K, 2)
    heights: dict[str, NDArray[np.float64]]  # name -> (K,) heights (NaN where the surface has no data)
    water_level: float | None = None


def densify(polyline: ArrayLike, spacing: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points every ``spacing`` metres along a polyline (its vertices kept), with their distances."""
    p = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    if len(p) < 2:
        raise SettingsError("a cross section needs a polyline of at least two points")
    if not spacing > 0:
        raise SettingsError(f"sample spacing {spacing} must be positive")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    if cum[-1] <= 0:
        raise SettingsError("the cross-section polyline has zero length")
    d = np.unique(np.r_[np.arange(0.0, cum[-1], spacing), cum])
    x = np.interp(d, cum, p[:, 0])
    y = np.interp(d, cum, p[:, 1])
    return d, np.column_stack([x, y])


def sample_profile(surfaces: dict[str, Raster], polyline: ArrayLike, spacing: float,
                   water_level: float | None = None) -> Profile:
    """Every surface sampled (bilinear) along the polyline."""
    d, xy = densify(polyline, spacing)
    heights = {name: r.sample(xy[:, 0], xy[:, 1]) for name, r in surfaces.items()}
    return Profile(d, xy, heights, water_level)


def write_profile_csv(profile: Profile, path: str) -> None:
    names = list(profile.heights)
    with atomic_path(path, ".csv") as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["distance", "x", "y"] + names + (["water_level"] if profile.water_level is not None else []))
        for k in range(len(profile.distance)):
            vals = [profile.heights[n][k] for n in names]
            row = [f"{profile.distance[k]:.3f}", f"{profile.xy[k, 0]:.3f}", f"{profile.xy[k, 1]:.3f}"]
            row += ["" if not np.isfinite(v) else f"{v:.4f}" for v in vals]
            if profile.water_level is not None:
                row.append(f"{profile.water_level:.4f}")
            w.writerow(row)


_COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]   # BGR, tab10
WATER_COLOUR = (235, 206, 135)


def line_colour(index: int, water: bool = False) -> tuple[float, float, float]:
    """RGB in [0, 1] of the ``index``-th profile line (or the water line), as the PNG draws it."""
    b, g, r = WATER_COLOUR if water else _COLOURS[index % len(_COLOURS)]
    return r / 255.0, g / 255.0, b / 255.0


def plot_profile(profile: Profile, path: str, title: str = "Cross section", size: tuple[int, int] = (1400, 700),
                 exaggeration: float = 1.0) -> None:
    """Write the profile as a PNG line plot (see :func:`render_profile`)."""
    write_png(path, render_profile(profile, title, size, exaggeration))


def render_profile(profile: Profile, title: str = "Cross section", size: tuple[int, int] = (1400, 700),
                   exaggeration: float = 1.0) -> NDArray[np.uint8]:
    """The profile as a BGR line plot: one line per surface, the water line dashed, a legend."""
    w, h = size
    left, right, top, bottom = 110, 30, 60, 80
    img = np.full((h, w, 3), 255, np.uint8)
    d = profile.distance
    vals = [v for v in profile.heights.values() if np.isfinite(v).any()]
    zs = np.concatenate([v[np.isfinite(v)] for v in vals]) if vals else np.zeros(1)
    if profile.water_level is not None:
        zs = np.r_[zs, profile.water_level]
    z_lo, z_hi = float(zs.min()), float(zs.max())
    pad = 0.05 * max(z_hi - z_lo, 0.1)
    z_lo, z_hi = z_lo - pad, z_hi + pad
    x_lo, x_hi = float(d[0]), float(d[-1])

    def px(dist: NDArray, z: NDArray) -> NDArray:
        u = left + (dist - x_lo) / max(x_hi - x_lo, 1e-9) * (w - left - right)
        v = top + (z_hi - z) / max(z_hi - z_lo, 1e-9) * (h - top - bottom)
        return np.column_stack([u, v])

    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (90, 90, 90)
    for t in nice_ticks(z_lo, z_hi):
        v = int(round(px(np.array([x_lo]), np.array([t]))[0, 1]))
        cv2.line(img, (left, v), (w - right, v), (230, 230, 230), 1)
        cv2.putText(img, f"{t:g}", (10, v + 5), font, 0.5, grey, 1, cv2.LINE_AA)
    for t in nice_ticks(x_lo, x_hi, 8):
        u = int(round(px(np.array([t]), np.array([z_lo]))[0, 0]))
        cv2.line(img, (u, top), (u, h - bottom), (230, 230, 230), 1)
        cv2.putText(img, f"{t:g}", (u - 12, h - bottom + 22), font, 0.5, grey, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    cv2.putText(img, "distance along the section (m)", (w // 2 - 150, h - 25), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "height (m)", (10, top - 8), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    label = title + (f"  (vertical exaggeration x{exaggeration:g} in the viewport)" if exaggeration != 1 else "")
    cv2.putText(img, label, (left, 28), font, 0.75, (0, 0, 0), 2, cv2.LINE_AA)
    legend = []
    if profile.water_level is not None:
        p = px(np.array([x_lo, x_hi]), np.full(2, profile.water_level)).astype(int)
        for k in range(0, w, 24):
            a, b = p[0, 0] + k, min(p[0, 0] + k + 12, p[1, 0])
            if a < p[1, 0]:
                cv2.line(img, (a, p[0, 1]), (b, p[0, 1]), WATER_COLOUR, 2, cv2.LINE_AA)
        legend.append(("water level", WATER_COLOUR))
    for k, (name, z) in enumerate(profile.heights.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        ok = np.isfinite(z)
        pts = px(d, np.where(ok, z, 0.0))
        # Draw each run of valid samples as one polyline.
        edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= 2:
                cv2.polylines(img, [np.round(pts[a:b] * 16).astype(np.int32)], False, colour, 2, cv2.LINE_AA, shift=4)
        legend.append((name, colour))
    bx, by = w - right - 260, top + 12
    cv2.rectangle(img, (bx, by), (w - right - 10, by + 24 * len(legend) + 8), (255, 255, 255), -1)
    cv2.rectangle(img, (bx, by), (w - right - 10, by + 24 * len(legend) + 8), (160, 160, 160), 1)
    for k, (name, colour) in enumerate(legend):
        y = by + 20 + 24 * k
        cv2.line(img, (bx + 10, y - 5), (bx + 50, y - 5), colour, 3, cv2.LINE_AA)
        cv2.putText(img, name[:24], (bx + 60, y), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return img
