"""Tie-point observations for the adjustment: the table, camera position priors, triangulated tracks,
synthetic observations for tests, and pose errors against a truth."""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from .block import Block
from .camera import Pose, backproject, in_image, project
from .errors import InputError
from .intersect import triangulate
from .surface import WaterSurface
from .twomedia import project_two_media


DEFAULT_POSITION_SIGMA = 0.02
"""Default standard deviation of a camera position from GNSS (metres)."""


@dataclass(frozen=True)
class Observations:
    """Image measurements of tie points: one row per (image, point) pair.

    ``image`` indexes the block's images, ``point`` the tie points (0..P-1), ``xy`` are
    COLMAP pixels (centre of the top-left pixel at (0.5, 0.5)), ``sigma`` the
    measurement's standard deviation in pixels (a scalar is broadcast), ``n_points``
    the number of tie points P (default: the highest point index + 1).
    """

    image: NDArray[np.intp]
    point: NDArray[np.intp]
    xy: NDArray[np.float64]
    sigma: NDArray[np.float64] = field(default_factory=lambda: np.ones(0))
    n_points: int = -1

    def __post_init__(self) -> None:
        image = np.asarray(self.image).astype(np.intp, copy=False).ravel()
        point = np.asarray(self.point).astype(np.intp, copy=False).ravel()
        xy = np.asarray(self.xy, dtype=np.float64).reshape(-1, 2)
        sigma = np.asarray(self.sigma, dtype=np.float64).ravel()
        if sigma.size in (0, 1):
            sigma = np.full(image.size, float(sigma[0]) if sigma.size else 1.0)
        if not (image.size == point.size == xy.shape[0] == sigma.size):
            raise InputError(None, f"observations: {image.size} image indices, {point.size} point indices, "
                             f"{xy.shape[0]} pixels and {sigma.size} sigmas do not match")
        if image.size and (image.min() < 0 or point.min() < 0):
            raise InputError(None, "observations: negative image or point index")
        if not np.all(np.isfinite(xy)):
            raise InputError(None, "observations: pixel coordinates contain NaN or inf")
        if not np.all(sigma > 0.0) or not np.all(np.isfinite(sigma)):
            raise InputError(None, "observations: pixel sigmas must be positive and finite")
        if image.size:
            key = image.astype(np.int64) * (int(point.max()) + 1) + point
            if np.unique(key).size != key.size:
                raise InputError(None, "observations: a tie point is measured twice in the same image")
        count = int(point.max()) + 1 if point.size else 0
        if self.n_points >= 0 and self.n_points < count:
            raise InputError(None, f"observations: point index {count - 1} for {self.n_points} points")
        for name, value in (("image", image), ("point", point), ("xy", xy), ("sigma", sigma),
                            ("n_points", max(int(self.n_points), count))):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.image.size)


def read_positions(path: str | os.PathLike[str]) -> dict[str, tuple[NDArray[np.float64], float]]:
    """Camera positions from a CSV file: ``name,x,y,z[,sigma]`` per line.

    A first line that is not numeric is a header; blank lines and lines starting with
    ``#`` are skipped; a missing or empty sigma is NaN (the caller's default applies).
    Coordinates are in the block's CRS (not shifted by its origin).
    """
    out: dict[str, tuple[NDArray[np.float64], float]] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            row = [c.strip() for c in row]
            if not row or not row[0] or row[0].startswith("#"):
                continue
            try:
                values = [float(c) for c in row[1:5] if c != ""]
            except ValueError:
                if lineno == 1 and not out:
                    continue
                raise InputError(path, f"line {lineno}: expected name,x,y,z[,sigma] with numbers") from None
            if len(values) < 3 or not np.all(np.isfinite(values)) or (len(values) > 3 and not values[3] > 0):
                raise InputError(path, f"line {lineno}: expected name,x,y,z[,sigma] (finite, sigma > 0)")
            if row[0] in out:
                raise InputError(path, f"line {lineno}: camera {row[0]!r} appears twice")
            out[row[0]] = (np.array(values[:3]), values[3] if len(values) > 3 else float("nan"))
    if not out:
        raise InputError(path, "no camera positions in the file")
    return out


def position_priors(block: Block, table: dict[str, tuple[NDArray[np.float64], float]],
                    default_sigma: float = DEFAULT_POSITION_SIGMA) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions (M, 3) in the block's local frame (NaN rows: no fix) and sigmas (M,) per image.

    Names in ``table`` that match no image raise :class:`~.errors.InputError`.
    """
    names = set(block.names)
    unknown = sorted(set(table) - names)
    if unknown:
        raise InputError(None, f"camera positions name {len(unknown)} photo(s) not in the block: "
                         + ", ".join(unknown[:5]))
    pos = np.full((len(block.images), 3), np.nan)
    sig = np.full(len(block.images), float(default_sigma))
    for i, im in enumerate(block.images):
        if im.name in table:
            xyz, s = table[im.name]
            pos[i] = xyz - block.origin
            if np.isfinite(s):
                sig[i] = s
    return pos, sig


def observation_rays(block: Block, obs: Observations) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera centres (K, 3) and unit ray directions in air (K, 3) of every observation."""
    rays = np.full((len(obs), 3), np.nan)
    order = np.argsort(obs.image, kind="stable")
    bounds = np.searchsorted(obs.image[order], np.arange(len(block.images) + 1))
    for i, im in enumerate(block.images):
        sel = order[bounds[i]:bounds[i + 1]]
        if sel.size:
            rays[sel] = backproject(block.camera_of(im), im.pose, obs.xy[sel])
    return block.centres[obs.image], rays


def triangulate_tracks(block: Block, obs: Observations, water_level: float | None = None,
                       n_water: float | None = None, chunk: int = 20000) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Initial tie points (P, 3) by multi-ray intersection, refracted where under water.

    Tracks of the same length are intersected together, ``chunk`` at a time (no
    padding, bounded memory). Points with fewer than two rays are NaN. Returns the
    points and which of them used refracted rays.
    """
    n_pts = obs.n_points
    pts = np.full((n_pts, 3), np.nan)
    refracted = np.zeros(n_pts, dtype=bool)
    if not n_pts:
        return pts, refracted
    centres, rays = observation_rays(block, obs)
    surface = None if water_level is None or n_water is None else WaterSurface.horizontal(water_level)
    order = np.argsort(obs.point, kind="stable")
    counts = np.bincount(obs.point, minlength=n_pts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for length in np.unique(counts[counts >= 2]):
        ids = np.flatnonzero(counts == length)
        for lo in range(0, ids.size, chunk):
            sub = ids[lo:lo + chunk]
            rows = order[starts[sub][:, None] + np.arange(length)]
            res = triangulate(centres[rows], rays[rows], surface, n_water)
            pts[sub], refracted[sub] = res.points, res.refracted
    return pts, refracted


def simulate_observations(block: Block, points: ArrayLike, water_level: float | None = None,
                          n_water: float | None = None, sigma_px: float = 0.0, seed: int = 0,
                          margin: float = 0.0) -> Observations:
    """Synthetic measurements of known ``points`` (P, 3) in every image that contains them.

    Seabed points are projected through the water (:func:`.twomedia.project_two_media`)
    when a water level and index are given, straight otherwise; Gaussian pixel noise of
    ``sigma_px`` (seeded) is added; ``margin`` pixels along the border are left out.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    img, pt, xy = [], [], []
    for i, im in enumerate(block.images):
        cam = block.camera_of(im)
        if water_level is None or n_water is None:
            px = project(cam, im.pose, p)
        else:
            px = project_two_media(cam, im.pose, p, water_level, n_water)
        inside = np.flatnonzero(in_image(cam, px, margin=margin))
        img.append(np.full(inside.size, i))
        pt.append(inside)
        xy.append(px[inside] + rng.normal(0.0, sigma_px, (inside.size, 2)) if sigma_px > 0 else px[inside])
    return Observations(np.concatenate(img), np.concatenate(pt), np.concatenate(xy).reshape(-1, 2),
                        np.array([sigma_px if sigma_px > 0 else 1.0]), n_points=p.shape[0])


def rotation_error_deg(a: Sequence[Pose], b: Sequence[Pose]) -> NDArray[np.float64]:
    """Angle (deg) of the rotation between each pair of poses."""
    ra = np.array([p.rotation for p in a]).reshape(-1, 3, 3)
    rb = np.array([p.rotation for p in b]).reshape(-1, 3, 3)
    return np.degrees(Rotation.from_matrix(np.einsum("kji,kjl->kil", ra, rb)).magnitude())


def pose_errors(estimate: Sequence[Pose], truth: Sequence[Pose]) -> dict:
    """RMS and maximum rotation (deg) and centre (m) errors of poses against the truth."""
    rot = rotation_error_deg(estimate, truth)
    cen = np.linalg.norm(np.array([p.centre for p in estimate]) - np.array([p.centre for p in truth]), axis=1)
    return {"rotation_rms_deg": float(np.sqrt(np.mean(rot**2))), "rotation_max_deg": float(rot.max()),
            "centre_rms_m": float(np.sqrt(np.mean(cen**2))), "centre_max_m": float(cen.max())}
