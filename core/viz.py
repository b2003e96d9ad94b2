"""Colours for surfaces in the viewport: by height, depth, change or difference, water tint.

A small perceptual colour map (viridis and a blue-white-red diverging map, sampled at
nine points and interpolated) so that no plotting library is needed inside Blender.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import SettingsError

_VIRIDIS = np.array([[0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530], [0.207, 0.372, 0.553],
                     [0.164, 0.471, 0.558], [0.128, 0.567, 0.551], [0.135, 0.659, 0.518], [0.267, 0.749, 0.441],
                     [0.478, 0.821, 0.318], [0.741, 0.873, 0.150], [0.993, 0.906, 0.144]])
_DIVERGING = np.array([[0.019, 0.188, 0.380], [0.129, 0.400, 0.675], [0.263, 0.576, 0.765], [0.573, 0.773, 0.871],
                       [0.820, 0.898, 0.941], [0.969, 0.969, 0.969], [0.992, 0.859, 0.780], [0.957, 0.647, 0.510],
                       [0.839, 0.376, 0.302], [0.698, 0.094, 0.169], [0.404, 0.000, 0.122]])
MODES = ("height", "depth", "change", "difference")


def colour_map(values: ArrayLike, lo: float, hi: float, diverging: bool = False) -> NDArray[np.float64]:
    """RGBA (N, 4) in [0, 1]; NaN values are grey."""
    v = np.asarray(values, dtype=np.float64).ravel()
    lut = _DIVERGING if diverging else _VIRIDIS
    t = np.clip((v - lo) / max(hi - lo, 1e-12), 0.0, 1.0) * (len(lut) - 1)
    k = np.minimum(np.nan_to_num(t).astype(int), len(lut) - 2)
    f = (np.nan_to_num(t) - k)[:, None]
    rgb = lut[k] * (1 - f) + lut[k + 1] * f
    rgb[~np.isfinite(v)] = 0.5
    return np.column_stack([rgb, np.ones(len(v))])


def symmetric_range(values: NDArray, percentile: float = 98.0) -> tuple[float, float]:
    v = np.abs(values[np.isfinite(values)])
    m = float(np.percentile(v, percentile)) if v.size else 1.0
    return -max(m, 1e-6), max(m, 1e-6)


def surface_colours(z: NDArray[np.float64], mode: str, water_level: float, other: NDArray[np.float64] | None = None,
                    tint_submerged: bool = True) -> NDArray[np.float64]:
    """Vertex colours for heights ``z``; ``other`` is the previous iteration (change) or the reference
    (difference) at the same points. Submerged vertices are tinted blue in height mode."""
    if mode == "height":
        finite = z[np.isfinite(z)]
        lo, hi = (float(np.percentile(finite, 1)), float(np.percentile(finite, 99))) if finite.size else (0.0, 1.0)
        rgba = colour_map(z, lo, hi)
        if tint_submerged:
            wet = z < water_level
            rgba[wet, :3] = 0.45 * rgba[wet, :3] + 0.55 * np.array([0.10, 0.35, 0.85])
        return rgba
    if mode == "depth":
        depth = np.where(z < water_level, water_level - z, np.nan)
        finite = depth[np.isfinite(depth)]
        rgba = colour_map(depth, 0.0, float(np.percentile(finite, 99)) if finite.size else 1.0)
        rgba[~np.isfinite(depth), :3] = 0.8                     # land: light grey
        return rgba
    if mode in ("change", "difference"):
        if other is None:
            return colour_map(np.full(z.shape, np.nan), 0.0, 1.0)
        diff = z - other
        lo, hi = symmetric_range(diff)
        return colour_map(diff, lo, hi, diverging=True)
    raise SettingsError(f"colour mode must be one of {MODES}, got {mode!r}")
