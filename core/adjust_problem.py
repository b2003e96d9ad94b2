"""The adjustment's least-squares problem: unknowns, residuals and the analytic sparse Jacobian
(see :mod:`.adjust` for the model)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from .block import Block
from .camera import Camera
from .errors import SettingsError
from .twomedia import refracted_surface_point

from .observations import Observations

_CHUNK = 1 << 16
#: Intrinsic groups that :attr:`AdjustSettings.intrinsics` may name.
ALL_INTRINSICS = ("focal", "principal_point", "k1", "k2")
LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")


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
