"""How much deeper is the seabed than it looks? The survey planner's map (Skarlatos & Agrafiotis (2018), §2.1.5 and Figs 4-6).

A nadir stereo pair at height H above a flat water surface (z = 0), base along the
short side of the frame, sees a point at apparent depth D (the straight-ray
intersection). Back-tracking the two straight rays to the surface (Eq. 8),
refracting them (Eq. 10) and intersecting them again (Eq. 11) gives the true point;
the map is true minus apparent depth over the pair's overlap (negative: deeper
than it looks). The overlap is taken on the water surface, where the footprint is
the frame scaled by H / f.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import SettingsError
from .intersect import intersect_lines
from .surface import WaterSurface


@dataclass(frozen=True)
class TheoryMap:
    """True minus apparent depth (m) on a grid over the overlap; x along the long side."""

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    difference: NDArray[np.float64]   # (len(y), len(x))
    base: float
    footprint: tuple[float, float]

    @property
    def centre(self) -> float:
        return float(self.difference[len(self.y) // 2, len(self.x) // 2])

    def summary(self) -> dict[str, float]:
        return {"center": self.centre, "min": float(np.nanmin(self.difference)),
                "max": float(np.nanmax(self.difference))}


def theory_map(focal_mm: float, pixel_um: float, width_px: int, height_px: int, flying_height: float,
               overlap: float, apparent_depth: float, ior: float, samples: int = 81) -> TheoryMap:
    """Map of true − apparent depth over a stereo pair's overlap (see module docstring).

    ``overlap`` is a fraction (0.8) or a percentage (80); ``apparent_depth`` is
    positive down. ``samples`` points along the long side (odd, so the centre is a sample).
    """
    if overlap > 1.0:
        overlap /= 100.0
    for name, v in (("focal length", focal_mm), ("pixel size", pixel_um), ("flying height", flying_height)):
        if not v > 0:
            raise SettingsError(f"{name} must be positive, got {v}")
    if not 0.0 < overlap < 1.0:
        raise SettingsError(f"overlap must be between 0 and 100%, got {overlap}")
    if apparent_depth < 0:
        raise SettingsError("apparent depth is positive down (metres below the surface)")
    long_px, short_px = max(width_px, height_px), min(width_px, height_px)
    scale = flying_height / (focal_mm * 1e-3)
    foot_long = long_px * pixel_um * 1e-6 * scale
    foot_short = short_px * pixel_um * 1e-6 * scale
    base = (1.0 - overlap) * foot_short
    samples = samples | 1
    x = np.linspace(-foot_long / 2, foot_long / 2, samples)
    half_overlap = (foot_short - base) / 2
    ny = max(3, int(round(samples * half_overlap / (foot_long / 2) / 2)) * 2 + 1)
    y = np.linspace(-half_overlap, half_overlap, ny)
    gx, gy = np.meshgrid(x, y)
    apparent = np.stack([gx, gy, np.full_like(gx, -apparent_depth)], axis=-1).reshape(-1, 1, 3)
    cams = np.array([[0.0, -base / 2, flying_height], [0.0, base / 2, flying_height]])
    origins = np.broadcast_to(cams[None], (apparent.shape[0], 2, 3))
    rays = apparent - origins
    surface = WaterSurface.horizontal(0.0)
    _, at_surface = surface.intersect(origins, rays)
    refr = surface.refract(rays.reshape(-1, 3), ior).reshape(rays.shape)
    true_pts, _, _ = intersect_lines(at_surface, refr)
    diff = (true_pts[:, 2] + apparent_depth).reshape(gx.shape)
    return TheoryMap(x, y, diff, base, (foot_long, foot_short))


def plot_theory(tm: TheoryMap, path: str, title: str | None = None) -> None:
    """PNG of the map with a colour bar and labelled axes (written atomically)."""
    from .plots import atomic_savefig, pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
    levels = np.linspace(np.nanmin(tm.difference), np.nanmax(tm.difference), 15)
    cs = ax.contourf(tm.x, tm.y, tm.difference, levels=levels, cmap="viridis")
    ax.contour(tm.x, tm.y, tm.difference, levels=levels[::2], colors="k", linewidths=0.4)
    cb = fig.colorbar(cs, ax=ax)
    cb.set_label("true − apparent depth (m)")
    ax.set_xlabel("along the long side of the frame (m)")
    ax.set_ylabel("along the base (m)")
    ax.set_aspect("equal")
    s = tm.summary()
    ax.set_title(title or f"Stereo-pair overlap, base {tm.base:.1f} m: centre {s['center']:.2f} m, "
                 f"range {s['min']:.2f} to {s['max']:.2f} m", fontsize=9)
    atomic_savefig(fig, path)
    plt.close(fig)
