"""The photo warp of Skarlatos & Agrafiotis (2018), §2.2 and Fig. 9: where each pixel would be without water.

For one photo, on a grid every ``step`` pixels:

1. back-project the pixel and intersect its (straight) ray with the current DSM;
2. a pixel whose DSM point is above the water, or that misses the DSM, does not move;
3. otherwise its new position a' is
   - ``paper`` (Eq. 12): the point moves radially from the principal point (in
     undistorted image coordinates) by c_air / c_mixed, c_mixed = (P_air + n·P_water)·c_air,
     with P_water the share of the camera-to-point height below the water (Fig. 7);
   - ``snell``: the ray is refracted at the surface (about its local normal: a horizontal
     or tilted plane, or a raster of water heights, :mod:`.surface`) and intersected with
     the DSM again; a' is the straight projection of that seabed point into the same camera.

The grid of a → a' is a forward map; :func:`invert_map` turns it into the
backward map cv2.remap needs (for every output pixel, its source), by fixed-point
iteration on the grid, and reports the round-trip error. Pixel coordinates are
COLMAP's; :func:`remap_grid` converts to OpenCV's at the cv2 boundary.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .camera import Camera, Pose, backproject, project, to_opencv_pixels
from .errors import SettingsError
from .raycast import RaycastGrid
from .refraction import check_ior
from .surface import Surface, WaterSurface

MODES = ("paper", "snell")


@dataclass(frozen=True)
class WarpGrid:
    """Forward map on a pixel grid: sources ``xs`` × ``ys`` (COLMAP pixels) → ``target`` (ny, nx, 2).

    ``moved`` marks submerged grid nodes; ``counts`` tallies what the rays met.
    """

    xs: NDArray[np.float64]
    ys: NDArray[np.float64]
    target: NDArray[np.float64]
    moved: NDArray[np.bool_]
    counts: dict[str, int]

    @property
    def displacement(self) -> NDArray[np.float64]:
        gx, gy = np.meshgrid(self.xs, self.ys)
        return self.target - np.stack([gx, gy], axis=-1)


def grid_axes(width: int, height: int, step: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Grid nodes every ``step`` pixels at ((m − ½)·step), from half a step outside one edge of
    the image to at least half a step outside the other.

    This is the sampling :func:`dense_map` interpolates with ``cv2.resize`` (exact
    bilinear, no extrapolation at the image edges).
    """
    if int(step) != step or step < 2:
        raise SettingsError(f"grid step {step} must be a whole number of pixels, at least 2")
    step = int(step)
    nx = int(np.ceil(width / step)) + 2
    ny = int(np.ceil(height / step)) + 2
    return (np.arange(nx) - 0.5) * step, (np.arange(ny) - 0.5) * step


def forward_map(camera: Camera, pose: Pose, dsm: RaycastGrid, surface: Surface, ior: float,
                mode: str = "snell", step: int = 16) -> WarpGrid:
    """Where every grid pixel of this photo moves (see the module docstring)."""
    if mode not in MODES:
        raise SettingsError(f"warp mode must be one of {', '.join(MODES)}, got {mode!r}")
    n = check_ior(ior)
    surface.check_cameras_above(pose.centre[None])
    xs, ys = grid_axes(camera.width, camera.height, step)
    gx, gy = np.meshgrid(xs, ys)
    pix = np.column_stack([gx.ravel(), gy.ravel()])
    rays = backproject(camera, pose, pix)                  # unit vectors: t is a distance
    if mode == "paper":
        hits = dsm.intersect(pose.centre[None], rays)
    else:
        # Only land before the water matters to the straight ray: its search ends at the surface.
        t_surface, at_surface = surface.intersect(pose.centre[None], rays)
        reaches = np.isfinite(t_surface) & (t_surface > 0)
        hits = dsm.intersect(pose.centre[None], rays, t_max=np.where(reaches, t_surface, np.inf))
    target = pix.copy()
    # A point above the water, or where the surface is unknown (off a raster surface), is dry.
    dry = hits.hit & ~(surface.signed_height(np.nan_to_num(hits.points)) < 0.0)
    if mode == "paper":
        # Eq. 12 needs the point's depth: only rays that reach the DSM under the water move.
        under = hits.hit & ~dry
    else:
        # The ray enters the water unless it met land first; a ray that misses the (too shallow)
        # DSM may still reach it once refracted, so it is refracted too.
        under = ~dry & reaches
    counts = {"grid": int(pix.shape[0]), "dry": int(dry.sum())}
    idx = np.flatnonzero(under)
    if idx.size:
        if mode == "paper":
            new = _paper_targets(camera, pose, surface, n, pix[idx], hits.points[idx])
            ok = np.all(np.isfinite(new), axis=1)
            target[idx[ok]] = new[ok]
            idx = idx[ok]
        else:
            new, ok = _snell_targets(camera, pose, dsm, surface, n, rays[idx], at_surface[idx])
            target[idx[ok]] = new[ok]
            counts["refracted_miss"] = int((~ok).sum())
            idx = idx[ok]
    counts["submerged"] = int(idx.size)
    counts["no_dsm"] = counts["grid"] - counts["dry"] - counts["submerged"]   # pixels left as they are
    moved = np.zeros(pix.shape[0], dtype=bool)
    moved[idx] = True
    return WarpGrid(xs, ys, target.reshape(gy.shape + (2,)), moved.reshape(gy.shape), counts)


def _paper_targets(camera: Camera, pose: Pose, surface: Surface, n: float, pix: NDArray,
                   points: NDArray) -> NDArray:
    """Eq. 12: radial move by c_air / c_mixed in undistorted coordinates (Fig. 7 proportions).

    P_water is the share of the camera-to-point height below the water. Under a
    horizontal plane that is depth / (camera height + depth), as in the paper; under a
    tilted plane or a raster surface the water's height is taken where the pixel's
    (straight) ray crosses the surface: P_water = (z_s − z_p) / (z_c − z_p). Rays whose
    crossing is unknown (off a raster surface) come back NaN and do not move.
    """
    if isinstance(surface, WaterSurface) and surface.is_horizontal:
        depth = surface.depth(points)                                  # below the water, > 0
        cam_h = float(surface.signed_height(pose.centre[None])[0])     # camera above the water
        p_water = depth / (cam_h + depth)
    else:
        rays = points - pose.centre
        _, at = surface.intersect(np.broadcast_to(pose.centre, rays.shape), rays)
        with np.errstate(invalid="ignore", divide="ignore"):
            p_water = (at[:, 2] - points[:, 2]) / (pose.centre[2] - points[:, 2])
    scale = 1.0 / ((1.0 - p_water) * 1.0 + p_water * n)           # c_air / c_mixed
    xy = camera.cam_from_img(pix) * scale[:, None]
    return camera.img_from_cam(np.column_stack([xy, np.ones(len(xy))]))


def _snell_targets(camera: Camera, pose: Pose, dsm: RaycastGrid, surface: Surface, n: float,
                   rays: NDArray, at_surface: NDArray) -> tuple[NDArray, NDArray]:
    """Refract where the rays cross the surface (``at_surface``), hit the DSM again, project the seabed point
    straight."""
    refracted = surface.refract(rays, n, at=at_surface)     # about the local normal where the ray enters
    second = dsm.intersect(at_surface, refracted)
    ok = second.hit
    out = np.full((rays.shape[0], 2), np.nan)
    out[ok] = project(camera, pose, second.points[ok])
    return out, ok & np.all(np.isfinite(out), axis=1)


def _sample_grid(field: NDArray, xs: NDArray, ys: NDArray, px: NDArray) -> NDArray:
    """Bilinear sample of a (ny, nx, k) field on the regular grid (xs, ys) at pixels (..., 2)."""
    fx = np.clip((px[..., 0] - xs[0]) / (xs[1] - xs[0]), 0, len(xs) - 1)
    fy = np.clip((px[..., 1] - ys[0]) / (ys[1] - ys[0]), 0, len(ys) - 1)
    x0 = np.minimum(fx.astype(np.intp), len(xs) - 2)
    y0 = np.minimum(fy.astype(np.intp), len(ys) - 2)
    wx, wy = (fx - x0)[..., None], (fy - y0)[..., None]
    top = field[y0, x0] * (1 - wx) + field[y0, x0 + 1] * wx
    bot = field[y0 + 1, x0] * (1 - wx) + field[y0 + 1, x0 + 1] * wx
    return top * (1 - wy) + bot * wy


@dataclass(frozen=True)
class InverseGrid:
    """Backward map on the same grid: output pixel (xs × ys) → source pixel; ``residual`` in px."""

    xs: NDArray[np.float64]
    ys: NDArray[np.float64]
    source: NDArray[np.float64]
    residual: NDArray[np.float64]


def invert_map(fwd: WarpGrid, iterations: int = 20, tol: float = 1e-3) -> InverseGrid:
    """Solve F(G(b)) = b on the grid by fixed-point iteration G ← b − D(G).

    Converges in a few iterations where the displacement field is smooth (its gradient
    is far below one). Where it is not (a DSM edge inside the photo: moved next to
    unmoved pixels) the inverse does not exist and those nodes stop at the last
    iterate. ``residual`` is |F(G(b)) − b| per node (the round-trip check).
    """
    disp = fwd.displacement
    gx, gy = np.meshgrid(fwd.xs, fwd.ys)
    b = np.stack([gx, gy], axis=-1)
    g = b - disp
    for _ in range(iterations):
        new = b - _sample_grid(disp, fwd.xs, fwd.ys, g)
        change = np.abs(new - g).max(axis=-1)
        g = new
        if np.percentile(change, 99.9) < tol:
            break
    residual = np.linalg.norm(g + _sample_grid(disp, fwd.xs, fwd.ys, g) - b, axis=-1)
    return InverseGrid(fwd.xs, fwd.ys, g, residual)


def dense_map(inv: InverseGrid, width: int, height: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The cv2.remap maps (x, y), each (height, width), OpenCV pixel convention, bilinear between nodes.

    Two planes rather than one two-channel map: OpenCV's bicubic remap reads them about 1.7x faster."""
    step = int(round(inv.xs[1] - inv.xs[0]))
    src = to_opencv_pixels(inv.source).astype(np.float32)
    ny, nx = src.shape[:2]
    planes = (cv2.resize(np.ascontiguousarray(src[..., c]), (nx * step, ny * step), interpolation=cv2.INTER_LINEAR)
              for c in (0, 1))
    return tuple(p[step:step + height, step:step + width] for p in planes)  # type: ignore[return-value]


def warp_image(image: NDArray, inv: InverseGrid) -> NDArray:
    """Resample a photo bicubically by the inverse map; uncovered pixels are black."""
    h, w = image.shape[:2]
    mx, my = dense_map(inv, w, h)
    return cv2.remap(image, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
