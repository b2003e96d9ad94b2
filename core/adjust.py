"""Refraction-aware bundle adjustment of a block's poses and tie points (METHOD §9, issue 9).

SfM run over wet photos with straight rays lets the seabed tie points pull the poses:
the adjustment absorbs refraction into them. This adjustment projects every seabed
tie point through its refraction point on the water plane (:mod:`.twomedia`) and every
land point straight, so the poses come out as if the photos were dry.

Unknowns: each image's rotation (a rotation vector ω, R = Exp(ω)·R₀, relative to its
initial world-from-camera rotation R₀) and centre, every tie point's XYZ and,
optionally, the intrinsics of each camera (focal length, principal point, the first
two radial terms k1, k2; fixed by default: a pre-calibrated camera keeps them, since
refraction biases self-calibration, 000 §2.3). The water level and index are known.

Residuals: reprojection errors over their pixel sigma, and camera positions (GNSS)
over their sigma as a prior (the datum). Each tie point is seabed (below the water:
two-media projection) or land (straight) by its current height; the classes are
decided again after every least-squares run as the points move (an outer loop of a
few runs, stopped when no point changes side).

Solver: :func:`scipy.optimize.least_squares`, trust-region reflective with the
sparse LSMR trust-region solver, ``x_scale="jac"`` and tight tolerances. The
Jacobian is analytic and sparse (an observation depends on its image's 6 pose
unknowns, its point's 3 and its camera's intrinsics): the two-media derivatives
come from the implicit-function theorem on Snell's equation, the rotation's from
the left Jacobian of SO(3), the lens model's from central differences through
pycolmap. scipy's finite differences over the same sparsity pattern
(``jacobian="2-point"``) give the same solution at a few times the cost. Nothing
dense is ever built: memory is linear in the observations.

Why scipy and not Ceres: pyceres is not on the project's dependency list and has
no wheels for every Python that Blender ships, while scipy (already a dependency,
1.17.1) is on all of them; TRF with LSMR and a tight LSMR tolerance reaches the
same minimum, far below the noise (bench/adjust_synthetic.py), on blocks of
thousands of points and hundreds of images.
"""
from __future__ import annotations

import csv
import os
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from .block import Block
from .camera import Camera, Pose, backproject, in_image, project
from .errors import InputError, SettingsError
from .intersect import triangulate
from .refraction import check_ior
from .surface import WaterSurface
from .twomedia import check_cameras_above, project_two_media, refracted_surface_point

#: Observations per block when evaluating residuals and Jacobians (bounds the temporaries).
_CHUNK = 1 << 16
#: Intrinsic groups that :attr:`AdjustSettings.intrinsics` may name.
ALL_INTRINSICS = ("focal", "principal_point", "k1", "k2")
LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
DEFAULT_POSITION_SIGMA = 0.02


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


@dataclass(frozen=True)
class AdjustSettings:
    """How the adjustment runs.

    ``refraction``: seabed points through the water (False: every ray straight, as
    plain SfM). ``intrinsics``: names from :data:`ALL_INTRINSICS` to estimate per camera.
    ``loss`` / ``f_scale``: scipy's robust loss and its soft threshold in sigma units
    (applied to every residual, priors included). ``outer_iterations``: least-squares
    runs at most, the seabed/land classes decided again before each. ``min_views``:
    tie points seen in fewer images are left out. ``min_points``: images measuring
    fewer points keep their pose. ``jacobian``: "analytic" (exact, the default) or
    scipy's finite differences over the sparsity pattern ("2-point", "3-point").
    """

    refraction: bool = True
    intrinsics: tuple[str, ...] = ()
    loss: str = "linear"
    f_scale: float = 3.0
    outer_iterations: int = 5
    ftol: float = 1e-12
    xtol: float = 1e-12
    gtol: float = 1e-12
    lsmr_tol: float = 1e-10
    lsmr_maxiter: int | None = None
    max_nfev: int | None = 200
    min_views: int = 2
    min_points: int = 3
    jacobian: str = "analytic"

    def __post_init__(self) -> None:
        bad = [i for i in self.intrinsics if i not in ALL_INTRINSICS]
        if bad:
            raise SettingsError(f"unknown intrinsics {bad}: choose from {list(ALL_INTRINSICS)}")
        if self.loss not in LOSSES:
            raise SettingsError(f"loss {self.loss!r} is not one of {list(LOSSES)}")
        if self.jacobian not in ("analytic", "2-point", "3-point"):
            raise SettingsError(f"jacobian {self.jacobian!r} is not analytic, 2-point or 3-point")
        if not (self.f_scale > 0 and self.outer_iterations >= 1 and self.min_views >= 2 and self.min_points >= 1):
            raise SettingsError("f_scale must be positive, outer_iterations >= 1, min_views >= 2, min_points >= 1")


@dataclass(frozen=True)
class AdjustResult:
    """The adjusted block and how the adjustment went.

    ``points`` (P, 3): NaN for tie points left out (``used`` False); ``seabed`` (P,):
    each point's final class; ``image_rms`` (M,): reprojection RMS in pixels of each
    image's observations (NaN without any); ``free`` (M,): images whose pose moved.
    ``cost_before`` / ``cost_after``: ½·Σρ(r²) of the normalised residuals at the start
    and at the end. ``summary``: the same in JSON-ready form with counts and timings.
    """

    block: Block
    points: NDArray[np.float64]
    used: NDArray[np.bool_]
    seabed: NDArray[np.bool_]
    image_rms: NDArray[np.float64]
    free: NDArray[np.bool_]
    outer_iterations: int
    nfev: int
    cost_before: float
    cost_after: float
    summary: dict

    @property
    def poses(self) -> list[Pose]:
        return [im.pose for im in self.block.images]

    @property
    def cameras(self) -> dict[int, Camera]:
        return self.block.cameras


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


class _Problem:
    """The residual function, its unknowns and their sparsity, for one block."""

    def __init__(self, block: Block, obs: Observations, free: NDArray[np.bool_], used: NDArray[np.bool_],
                 positions: NDArray[np.float64], position_sigma: NDArray[np.float64],
                 water_level: float | None, n_water: float | None, settings: AdjustSettings) -> None:
        self.block, self.settings = block, settings
        self.z_w, self.n = water_level, n_water
        keep = used[obs.point]
        self.img = obs.image[keep]
        remap = np.cumsum(used) - 1
        self.pt = remap[obs.point[keep]]
        self.xy, self.w = obs.xy[keep], 1.0 / obs.sigma[keep]
        self.n_img, self.n_pt = len(block.images), int(used.sum())
        self.free_idx = np.flatnonzero(free)
        self.pose_col = np.full(self.n_img, -1)
        self.pose_col[self.free_idx] = np.arange(self.free_idx.size) * 6
        self.r0 = np.array([im.pose.rotation for im in block.images]).reshape(-1, 3, 3)
        self.c0 = block.centres.copy()
        self.cam_ids = np.array([im.camera_id for im in block.images])
        self.obs_cam = self.cam_ids[self.img]
        self.point_col0 = 6 * self.free_idx.size
        self.intr: list[tuple[int, NDArray[np.intp]]] = []       # (camera id, parameter indices)
        col = self.point_col0 + 3 * self.n_pt
        self.intr_col: dict[int, NDArray[np.intp]] = {}
        for cid in np.unique(self.obs_cam).tolist():
            idx = _intrinsic_indices(block.cameras[cid], settings.intrinsics)
            if idx.size:
                self.intr.append((cid, idx))
                self.intr_col[cid] = col + np.arange(idx.size)
                col += idx.size
        self.n_x = col
        has = np.all(np.isfinite(positions), axis=1) & free
        self.prior_img = np.flatnonzero(has)
        self.prior_pos = positions[has]
        self.prior_w = 1.0 / position_sigma[has]
        self.seabed_obs = np.zeros(self.img.size, dtype=bool)
        self._csr: tuple | None = None

    def x0(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.zeros(self.n_x)                       # rotation vectors start at 0
        cen = self.c0[self.free_idx]
        for k in range(3):
            x[3 + k:self.point_col0:6] = cen[:, k]
        x[self.point_col0:self.point_col0 + 3 * self.n_pt] = points.ravel()
        for cid, idx in self.intr:
            x[self.intr_col[cid]] = self.block.cameras[cid].params[idx]
        return x

    def unpack(self, x: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray, dict[int, Camera]]:
        pose = x[:self.point_col0].reshape(-1, 6)
        rot, cen = self.r0.copy(), self.c0.copy()
        if pose.shape[0]:
            rot[self.free_idx] = Rotation.from_rotvec(pose[:, :3]).as_matrix() @ self.r0[self.free_idx]
            cen[self.free_idx] = pose[:, 3:]
        pts = x[self.point_col0:self.point_col0 + 3 * self.n_pt].reshape(-1, 3)
        cams = dict(self.block.cameras)
        for cid, idx in self.intr:
            cam = cams[cid]
            params = cam.params.copy()
            params[idx] = x[self.intr_col[cid]]
            cams[cid] = Camera(cam.model, cam.width, cam.height, params)
        return rot, cen, pts, cams

    def classify(self, pts: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Seabed points by height (all False without a water level)."""
        if self.z_w is None:
            return np.zeros(pts.shape[0], dtype=bool)
        return pts[:, 2] < self.z_w

    def _chunks(self) -> list[slice]:
        """Observations in blocks of :data:`_CHUNK` (bounded temporaries)."""
        k = self.img.size
        return [slice(i, min(i + _CHUNK, k)) for i in range(0, k, _CHUNK)]

    def _camera_frame(self, rot: NDArray[np.float64], cen: NDArray[np.float64], pts: NDArray[np.float64],
                      sl: slice, jacobian: bool = False):
        """For observations ``sl``: x_cam (n, 3), the vector v = T − C (n, 3) from the centre to
        what the camera looks at (S for seabed points, the point on land) and, with
        ``jacobian``, the seabed rows with dS/dC and dS/dP."""
        img = self.img[sl]
        c = cen[img]
        target = pts[self.pt[sl]]
        sb = np.flatnonzero(self.seabed_obs[sl]) if self.settings.refraction else np.zeros(0, dtype=np.intp)
        ds_dc = ds_dp = None
        if sb.size and jacobian:
            target[sb], ds_dc, ds_dp = refracted_surface_point(c[sb], target[sb], self.z_w, self.n, jacobian=True)
        elif sb.size:
            target[sb] = refracted_surface_point(c[sb], target[sb], self.z_w, self.n)
        v = target - c
        return np.einsum("kji,kj->ki", rot[img], v), v, (sb, ds_dc, ds_dp)

    def _camera_groups(self, sl: slice) -> list[tuple[int, NDArray[np.intp]]]:
        cam = self.obs_cam[sl]
        return [(int(cid), np.flatnonzero(cam == cid)) for cid in np.unique(cam)]

    def reprojection(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Reprojection errors (K, 2) in pixels."""
        rot, cen, pts, cams = self.unpack(x)
        px = np.empty((self.img.size, 2))
        for sl in self._chunks():
            xc, _, _ = self._camera_frame(rot, cen, pts, sl)
            out = px[sl]
            for cid, sel in self._camera_groups(sl):
                out[sel] = cams[cid].img_from_cam(xc[sel])
        return px - self.xy

    def residuals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        e = self.reprojection(x) * self.w[:, None]
        cen = x[:self.point_col0].reshape(-1, 6)[:, 3:]
        prior = (cen[self.pose_col[self.prior_img] // 6] - self.prior_pos) * self.prior_w
        return np.concatenate([e.ravel(), prior.ravel()])

    def jacobian(self, x: NDArray[np.float64]) -> csr_matrix:
        """The analytic Jacobian of :meth:`residuals`, laid out as :meth:`sparsity`.

        x_cam = Rᵀ(T − C) with T = S(C, X) for seabed points (dS/dC, dS/dP from
        :func:`.twomedia.refracted_surface_point`) and T = X on land; R = Exp(ω)·R₀
        moves by the left Jacobian of SO(3); pixels by the camera model's derivative
        (closed form without distortion, central differences through pycolmap with it).
        """
        rot, cen, pts, cams = self.unpack(x)
        left = _left_jacobian(x[:self.point_col0].reshape(-1, 6)[:, :3])
        indices, indptr, valid, width, shape = self._skeleton()
        values = np.zeros(indices.size)
        k = self.img.size
        # Per row: ω, C, X, intrinsics; written in place when every slot exists (the usual case).
        data = values[:2 * k * width].reshape(k, 2, width) if valid is None else np.zeros((k, 2, width))
        for sl in self._chunks():
            xc, v, (sb, ds_dc, ds_dp) = self._camera_frame(rot, cen, pts, sl, jacobian=True)
            rk = rot[self.img[sl]]
            m = np.empty((xc.shape[0], 2, 3))
            for cid, sel in self._camera_groups(sl):
                m[sel] = _pixel_jacobian(cams[cid], xc[sel])
            m = np.einsum("kab,kcb->kac", m, rk) * self.w[sl, None, None]     # ∂px/∂v, weighted
            out = data[sl]
            out[:, :, 3:6] = -m
            out[:, :, 6:9] = m
            if sb.size:
                out[sb, :, 3:6] = m[sb] @ (ds_dc - np.eye(3))
                out[sb, :, 6:9] = m[sb] @ ds_dp
            pc = self.pose_col[self.img[sl]]
            fr = np.flatnonzero(pc >= 0)
            out[fr, :, :3] = m[fr] @ _skew(v[fr]) @ left[pc[fr] // 6]
            for cid, idx in self.intr:
                sel = np.flatnonzero(self.obs_cam[sl] == cid)
                out[sel, :, 9:9 + idx.size] = (_intrinsics_jacobian(cams[cid], idx, xc[sel])
                                               * self.w[sl][sel, None, None])
        n_obs = 2 * k * width if valid is None else int(valid.sum())
        if valid is not None:
            values[:n_obs] = data[valid]
        values[n_obs:] = self.prior_w.ravel()
        return csr_matrix((values, indices, indptr), shape=shape)

    def _skeleton(self) -> tuple[NDArray[np.int32], NDArray[np.int64], NDArray[np.bool_] | None, int, tuple[int, int]]:
        """The Jacobian's CSR layout, built once: indices, row pointers, which of the (K, 2, L)
        per-row slots exist (None: all), L, and the shape.

        An observation's two rows hold its unknowns' columns in increasing order: pose
        (ω, C; absent for fixed images), point, intrinsics (as many as its camera has).
        The prior rows follow, one centre column each.
        """
        if self._csr is None:
            k = self.img.size
            width = 9 + max((c.size for c in self.intr_col.values()), default=0)
            cols = np.zeros((k, width), dtype=np.int64)
            valid = np.ones((k, width), dtype=bool)
            pc = self.pose_col[self.img]
            cols[:, :6] = pc[:, None] + np.arange(6)
            valid[:, :6] = (pc >= 0)[:, None]
            cols[:, 6:9] = self.point_col0 + 3 * self.pt[:, None] + np.arange(3)
            valid[:, 9:] = False
            obs_cam = self.obs_cam
            for cid, icols in self.intr_col.items():
                sel = obs_cam == cid
                cols[sel, 9:9 + icols.size] = icols
                valid[sel, 9:9 + icols.size] = True
            cols = np.repeat(cols[:, None, :], 2, axis=1)
            valid = np.repeat(valid[:, None, :], 2, axis=1)
            prior_cols = (self.pose_col[self.prior_img][:, None] + 3 + np.arange(3)).ravel()
            indices = np.concatenate([cols[valid], prior_cols]).astype(np.int32)
            per_row = np.concatenate([valid.sum(axis=2).ravel(), np.ones(prior_cols.size, dtype=np.int64)])
            indptr = np.concatenate([[0], np.cumsum(per_row)])
            shape = (2 * k + prior_cols.size, self.n_x)
            self._csr = (indices, indptr, None if valid.all() else valid, width, shape)
        return self._csr

    def sparsity(self) -> csr_matrix:
        """Which unknowns each residual depends on: pose, point and camera of its observation."""
        indices, indptr, _, _, shape = self._skeleton()
        return csr_matrix((np.ones(indices.size, dtype=np.int8), indices, indptr), shape=shape)

    def cost(self, x: NDArray[np.float64]) -> float:
        f = self.residuals(x)
        return _loss_cost(f, self.settings)


def _loss_cost(f: NDArray[np.float64], settings: AdjustSettings) -> float:
    """½·Σ ρ(f²) with scipy's loss definitions (ρ scaled by f_scale²)."""
    z = (f / settings.f_scale) ** 2
    rho = {"linear": lambda: z, "huber": lambda: np.where(z <= 1, z, 2 * np.sqrt(z) - 1),
           "soft_l1": lambda: 2 * (np.sqrt(1 + z) - 1), "cauchy": lambda: np.log1p(z),
           "arctan": lambda: np.arctan(z)}[settings.loss]()
    return float(0.5 * settings.f_scale**2 * np.sum(rho))


def _intrinsic_indices(camera: Camera, names: Sequence[str]) -> NDArray[np.intp]:
    """Indices into the camera's COLMAP parameters of the named intrinsic groups."""
    cm = camera.colmap
    extra = list(cm.extra_params_idxs())
    groups = {"focal": list(cm.focal_length_idxs()), "principal_point": list(cm.principal_point_idxs()),
              "k1": extra[:1], "k2": extra[1:2]}
    return np.array(sorted({i for name in names for i in groups[name]}), dtype=np.intp)


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """[v]× for (N, 3) vectors: (N, 3, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _left_jacobian(omega: NDArray[np.float64]) -> NDArray[np.float64]:
    """Left Jacobian of SO(3) at rotation vectors (N, 3): Exp(ω + δ) ≈ Exp(J_l·δ)·Exp(ω)."""
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    k = _skew(omega)
    small = theta < 1e-5
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return np.eye(3) + a * k + b * (k @ k)


#: Step in normalised image coordinates for the lens model's central differences.
_UV_STEP = 1e-5


def _pixel_jacobian(camera: Camera, xc: NDArray[np.float64]) -> NDArray[np.float64]:
    """∂pixel/∂x_cam (N, 2, 3) of camera-frame points (N, 3)."""
    z = xc[:, 2]
    uv = xc[:, :2] / z[:, None]
    if camera.colmap.extra_params_idxs():
        d_uv = np.empty((xc.shape[0], 2, 2))
        for j in range(2):
            step = np.zeros(3)
            step[j] = _UV_STEP
            hom = np.column_stack([uv, np.ones(uv.shape[0])])
            d_uv[:, :, j] = (camera.img_from_cam(hom + step) - camera.img_from_cam(hom - step)) / (2 * _UV_STEP)
    else:
        fx, fy = camera.focal
        d_uv = np.zeros((xc.shape[0], 2, 2))
        d_uv[:, 0, 0], d_uv[:, 1, 1] = fx, fy
    d_proj = np.zeros((xc.shape[0], 2, 3))
    d_proj[:, 0, 0] = d_proj[:, 1, 1] = 1.0 / z
    d_proj[:, :, 2] = -uv / z[:, None]
    return d_uv @ d_proj


def _intrinsics_jacobian(camera: Camera, idx: NDArray[np.intp], xc: NDArray[np.float64]) -> NDArray[np.float64]:
    """∂pixel/∂params[idx] (N, 2, len(idx)) by central differences through the camera model."""
    out = np.empty((xc.shape[0], 2, idx.size))
    for j, i in enumerate(idx):
        step = 1e-6 * max(1.0, abs(float(camera.params[i])))
        hi, lo = camera.params.copy(), camera.params.copy()
        hi[i] += step
        lo[i] -= step
        out[:, :, j] = (Camera(camera.model, camera.width, camera.height, hi).img_from_cam(xc)
                        - Camera(camera.model, camera.width, camera.height, lo).img_from_cam(xc)) / (2 * step)
    return out


def adjust(block: Block, observations: Observations, water_level: float | None = None,
           n_water: float | None = None, *, points: ArrayLike | None = None, positions: ArrayLike | None = None,
           position_sigma: ArrayLike = DEFAULT_POSITION_SIGMA, settings: AdjustSettings = AdjustSettings(),
           progress: Callable[[str], None] | None = None) -> AdjustResult:
    """Bundle-adjust ``block`` on tie-point ``observations``, refracting at the water.

    ``water_level`` (z of the horizontal water plane, block units) and ``n_water``
    are needed when ``settings.refraction`` is on; with it off they only name each
    point's class in the result. ``points`` (P, 3): initial tie points (default: the
    refracted multi-ray intersection of each track from the initial poses).
    ``positions`` (M, 3): camera positions in the block's local frame (NaN rows: none)
    with ``position_sigma`` (scalar, (M,) or (M, 3), metres): the datum. Without
    positions the datum is free and only the trust region holds the block in place.
    """
    t_start = time.perf_counter()
    say = progress or (lambda _msg: None)
    n_img = len(block.images)
    if observations.image.size and observations.image.max() >= n_img:
        raise InputError(None, f"observations refer to image {int(observations.image.max())}, "
                         f"the block has {n_img}")
    if settings.refraction:
        if water_level is None or n_water is None:
            raise SettingsError("refraction-aware adjustment needs the water level and the refractive index")
        n_water = check_ior(n_water)
        check_cameras_above(block.centres, water_level)
    z_w = None if water_level is None else float(water_level)
    if points is None:
        pts0, _ = triangulate_tracks(block, observations, z_w if settings.refraction else None,
                                     n_water if settings.refraction else None)
    else:
        pts0 = np.array(points, dtype=np.float64).reshape(-1, 3)
        if pts0.shape[0] != observations.n_points:
            raise InputError(None, f"{pts0.shape[0]} initial points for {observations.n_points} tie points")
    pos = np.full((n_img, 3), np.nan) if positions is None else np.array(positions, np.float64).reshape(n_img, 3)
    used = (np.bincount(observations.point, minlength=pts0.shape[0]) >= settings.min_views) \
        & np.all(np.isfinite(pts0), axis=1)
    free = np.bincount(observations.image[used[observations.point]], minlength=n_img) >= settings.min_points
    if not free.any() or not used.any():
        raise InputError(None, "nothing to adjust: no image measures enough tie points seen twice")
    prob = _Problem(block, observations, free, used, pos, _position_sigmas(position_sigma, n_img), z_w, n_water,
                    settings)
    x0 = prob.x0(pts0[used])
    prob.seabed_obs = prob.classify(pts0[used])[prob.pt]
    cost_before = prob.cost(x0)
    say(f"adjusting {free.sum()} images, {used.sum()} points ({prob.classify(pts0[used]).sum()} seabed), "
        f"{prob.img.size} observations; cost {cost_before:.6g}")
    x, seabed, run = _solve(prob, x0, say)
    run.update(cost_before=cost_before, time_s=time.perf_counter() - t_start)
    return _result(prob, x, seabed, used, run, pts0.shape[0])


def _position_sigmas(position_sigma: ArrayLike, n_img: int) -> NDArray[np.float64]:
    """Position sigmas as (M, 3) from a scalar, one per image (M,) or per axis (M, 3)."""
    sig = np.asarray(position_sigma, dtype=np.float64)
    try:
        sig = np.broadcast_to(sig[:, None] if sig.ndim == 1 else sig, (n_img, 3))
    except ValueError:
        raise SettingsError(f"position sigmas: shape {sig.shape} is not (), (M,) or (M, 3) "
                            f"for {n_img} images") from None
    if not np.all(sig > 0):
        raise SettingsError("position sigmas must be positive")
    return sig


def _solve(prob: _Problem, x: NDArray[np.float64],
           say: Callable[[str], None]) -> tuple[NDArray[np.float64], NDArray[np.bool_], dict]:
    """Least-squares runs until no point changes side (or ``outer_iterations`` runs).

    A point that has changed side twice (it sits on the water line, within its noise)
    keeps the class it has then, so the runs cannot cycle. Returns the solution, the
    classes it was solved with and the run's statistics.
    """
    settings = prob.settings
    seabed_pt = prob.classify(x[prob.point_col0:prob.point_col0 + 3 * prob.n_pt].reshape(-1, 3))
    prob.seabed_obs = seabed_pt[prob.pt]
    flips = np.zeros(prob.n_pt, dtype=np.int64)
    analytic = settings.jacobian == "analytic"
    sparsity = None if analytic else prob.sparsity()
    run = {"nfev": 0, "njev": 0, "outer_iterations": 0, "changed_side_last": 0, "water_line_points": 0}
    for outer in range(1, settings.outer_iterations + 1):
        tr_options: dict = {"atol": settings.lsmr_tol, "btol": settings.lsmr_tol}
        if settings.lsmr_maxiter is not None:
            tr_options["maxiter"] = settings.lsmr_maxiter
        sol = least_squares(prob.residuals, x, jac=prob.jacobian if analytic else settings.jacobian,
                            jac_sparsity=sparsity, method="trf", x_scale="jac", loss=settings.loss,
                            f_scale=settings.f_scale, ftol=settings.ftol, xtol=settings.xtol, gtol=settings.gtol,
                            tr_solver="lsmr", tr_options=tr_options, max_nfev=settings.max_nfev)
        x = sol.x
        new = prob.classify(x[prob.point_col0:prob.point_col0 + 3 * prob.n_pt].reshape(-1, 3))
        new[flips >= 2] = seabed_pt[flips >= 2]
        moved = new != seabed_pt
        flips += moved
        changed = int(moved.sum())
        run.update(nfev=run["nfev"] + sol.nfev, njev=run["njev"] + sol.njev, outer_iterations=outer,
                   changed_side_last=changed, status=int(sol.status), message=str(sol.message),
                   cost_after=float(sol.cost), water_line_points=int(np.sum(flips >= 2)))
        say(f"run {outer}: cost {sol.cost:.6g}, {sol.nfev} evaluations, {changed} point(s) changed side")
        if not settings.refraction or changed == 0:
            break
        seabed_pt = new
        prob.seabed_obs = seabed_pt[prob.pt]
        run["cost_after"] = prob.cost(x)
    return x, seabed_pt, run


def _result(prob: _Problem, x: NDArray[np.float64], seabed_used: NDArray[np.bool_], used: NDArray[np.bool_],
            run: dict, n_pts: int) -> AdjustResult:
    block, settings = prob.block, prob.settings
    n_img = len(block.images)
    free = np.zeros(n_img, dtype=bool)
    free[prob.free_idx] = True
    rot, cen, pts, cams = prob.unpack(x)
    sq = np.sum(prob.reprojection(x) ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        image_rms = np.sqrt(np.bincount(prob.img, weights=sq, minlength=n_img)
                            / np.bincount(prob.img, minlength=n_img))
    images = [replace(im, pose=Pose(rot[i], cen[i])) if free[i] else im for i, im in enumerate(block.images)]
    out_block = Block(cams, images, origin=block.origin, crs=block.crs, source=block.source, notes=list(block.notes))
    all_pts = np.full((n_pts, 3), np.nan)
    all_pts[used] = pts
    seabed = np.zeros(n_pts, dtype=bool)
    seabed[used] = seabed_used if settings.refraction else prob.classify(pts)
    summary = {
        "refraction": settings.refraction, "water_level": prob.z_w, "ior": prob.n,
        "images": n_img, "images_adjusted": int(free.sum()), "points": int(used.sum()),
        "points_left_out": int(n_pts - used.sum()), "seabed_points": int(seabed[used].sum()),
        "land_points": int((~seabed[used]).sum()), "observations": int(prob.img.size),
        "position_priors": int(prob.prior_img.size), "intrinsics": list(settings.intrinsics),
        "loss": settings.loss, "jacobian": settings.jacobian, **run,
        "rms_px": float(np.sqrt(np.mean(sq))) if sq.size else float("nan"),
        "unknowns": prob.n_x, "residuals": int(2 * prob.img.size + 3 * prob.prior_img.size),
    }
    return AdjustResult(out_block, all_pts, used, seabed, image_rms, free, run["outer_iterations"], run["nfev"],
                        run["cost_before"], run["cost_after"], summary)
