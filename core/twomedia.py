"""Exact two-media projection through a horizontal water plane (Skarlatos & Agrafiotis 2018, §2.1, Eqs. 1-11).

A seabed point P (below the plane z = z_w, index n under it, air above) is seen by a
camera at C along the straight line C → S, where S is the point of the surface at
which the ray refracted by Snell's law reaches P. S lies in the vertical plane
through C and P; with h = C_z − z_w (camera height above the water), d = z_w − P_z
(depth of P), R the horizontal distance C–P and r the horizontal distance of S from
C's nadir, Snell's law n1·sin θ1 = n2·sin θ2 reads

    f(r) = r / √(r² + h²) − n · (R − r) / √((R − r)² + d²) = 0,    0 ≤ r ≤ R.

f is strictly increasing on [0, R] (f(0) ≤ 0 ≤ f(R)), so the root is unique; it is
found by Newton's method from the paraxial guess r₀ = R·h / (h + d/n), safeguarded
by bisection on the bracket, vectorised over any number of (camera, point) pairs
and run to the last bits (|Δr| ≤ 1e-15 of the pair's size), so the result is a
smooth function of its inputs. Its exact derivatives with respect to C and P (for
the bundle adjustment, :mod:`.adjust`) follow from the implicit-function theorem
on f(r) = 0.

Points at or above the plane are seen straight (S = P). The inverse, pixel → ray
in air → refracted ray in water, is :func:`refracted_rays` (vector Snell of
:mod:`.refraction` through :class:`.surface.WaterSurface`).

Pixels are COLMAP's, as in :func:`.camera.project`.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .camera import Camera, Pose, backproject, project
from .errors import SettingsError
from .refraction import check_ior
from .surface import WaterSurface

#: Newton stops when a step is below this fraction of R + h + d (a few ulps).
_TOL = 1e-15
_MAX_ITER = 100


def check_cameras_above(centres: ArrayLike, z_w: float) -> NDArray[np.float64]:
    """Heights of camera centres above the plane z = ``z_w``; raise if any is not above it."""
    c = np.asarray(centres, dtype=np.float64)
    h = c[..., 2] - float(z_w)
    if not np.all(h > 0.0):
        worst = float(np.nanmin(h)) if np.any(np.isfinite(h)) else float("nan")
        raise SettingsError(f"a camera is not above the water (z_w = {float(z_w):g}; lowest camera height "
                            f"above it {worst:.3f}): two-media projection needs cameras in the air")
    return h


def surface_radius(h: ArrayLike, d: ArrayLike, radial: ArrayLike, n: float) -> NDArray[np.float64]:
    """Horizontal distance r of the refraction point from the camera's nadir.

    ``h`` (> 0) camera heights above the water, ``d`` (≥ 0) depths of the points,
    ``radial`` (≥ 0) horizontal camera-point distances, all broadcast together; ``n``
    the water's index (air is 1). Solves Snell's law f(r) = 0 (module docstring).
    """
    h, d, big_r = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (h, d, radial)))
    shape = h.shape
    h, d, big_r = h.ravel(), d.ravel(), big_r.ravel()
    r = big_r * h / (h + d / n)                 # paraxial start: exact at R = 0 and at d = 0
    lo, hi = np.zeros_like(r), big_r.copy()
    scale = big_r + h + d
    idx = np.flatnonzero((big_r > 0.0) & (d > 0.0))
    for _ in range(_MAX_ITER):
        if not idx.size:
            break
        ri, hh, dd, rr = r[idx], h[idx], d[idx], big_r[idx]
        q = rr - ri
        a = np.sqrt(ri * ri + hh * hh)
        b = np.sqrt(q * q + dd * dd)
        f = ri / a - n * q / b
        fp = hh * hh / a**3 + n * dd * dd / b**3
        lo[idx] = np.where(f < 0.0, ri, lo[idx])
        hi[idx] = np.where(f > 0.0, ri, hi[idx])
        new = ri - f / fp
        outside = ~((new >= lo[idx]) & (new <= hi[idx]))
        new = np.where(outside, 0.5 * (lo[idx] + hi[idx]), new)
        r[idx] = new
        done = (np.abs(new - ri) <= _TOL * scale[idx]) | (hi[idx] - lo[idx] <= _TOL * scale[idx]) | (f == 0.0)
        idx = idx[~done]
    return r.reshape(shape)


def refracted_surface_point(centres: ArrayLike, points: ArrayLike, z_w: float, n: float,
                            jacobian: bool = False):
    """Surface points S (…, 3) where the refracted rays from ``centres`` reach ``points``.

    ``centres`` and ``points`` are (…, 3) and broadcast together (one camera and many
    points, or one camera per point). Points at or above the plane z = ``z_w`` come
    back unchanged (their ray is straight: S = P). A camera at or below the water
    raises :class:`~.errors.SettingsError`.

    With ``jacobian`` it returns ``(S, dS/dC, dS/dP)``, the derivatives (…, 3, 3)
    (``[..., i, j] = ∂S_i/∂C_j``) by the implicit-function theorem on f(r) = 0:
    exact, for the adjustment's analytic Jacobian. Above the water dS/dP = I, dS/dC = 0.
    """
    n = check_ior(n)
    c, p = np.broadcast_arrays(np.asarray(centres, dtype=np.float64), np.asarray(points, dtype=np.float64))
    h = check_cameras_above(c, z_w)
    d = float(z_w) - p[..., 2]
    delta = p[..., :2] - c[..., :2]
    big_r = np.hypot(delta[..., 0], delta[..., 1])
    under = d > 0.0
    d = np.where(under, d, 0.0)
    r = surface_radius(h, d, big_r, n)
    nz = big_r > 0.0
    safe_r = np.where(nz, big_r, 1.0)
    g = np.where(nz, r / safe_r, h / (h + d / n))          # r / R, and its limit at R = 0
    s = np.empty(c.shape, dtype=np.float64)
    s[..., :2] = c[..., :2] + g[..., None] * delta
    s[..., 2] = float(z_w)
    s = np.where(under[..., None], s, p)
    if not jacobian:
        return s
    a = np.sqrt(r * r + h * h)
    q = big_r - r
    b = np.sqrt(q * q + d * d)
    with np.errstate(divide="ignore", invalid="ignore"):
        wet = np.where(under & (b > 0.0), n * d * d / b**3, 0.0)
        f_r = h * h / a**3 + wet
        dr_dh = (r * h / a**3) / f_r
        dr_dd = -(n * q * d / b**3) / f_r
        dr_dR = wet / f_r
    u = np.where(nz[..., None], delta / safe_r[..., None], 0.0)
    # ∂S_xy/∂Δ = g·I + (∂r/∂R − g)·u uᵀ with Δ = P_xy − C_xy (→ g·I at R = 0).
    ds_ddelta = g[..., None, None] * np.eye(2) + (dr_dR - g)[..., None, None] * (u[..., :, None] * u[..., None, :])
    ds_dp = np.zeros(c.shape + (3,))
    ds_dc = np.zeros(c.shape + (3,))
    ds_dp[..., :2, :2] = ds_ddelta
    ds_dp[..., :2, 2] = -u * dr_dd[..., None]             # d = z_w − P_z
    ds_dc[..., :2, :2] = np.eye(2) - ds_ddelta
    ds_dc[..., :2, 2] = u * dr_dh[..., None]              # h = C_z − z_w
    dry = ~under
    ds_dp[dry] = np.eye(3)
    ds_dc[dry] = 0.0
    return s, ds_dc, ds_dp


def project_two_media(camera: Camera, pose: Pose, points: ArrayLike, z_w: float, n: float) -> NDArray[np.float64]:
    """Pixels (N, 2) of world points (N, 3) seen through the water plane z = ``z_w``.

    Seabed points project through their refraction point S; points at or above the
    water project straight, exactly as :func:`.camera.project`. NaN behind the camera.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return project(camera, pose, refracted_surface_point(pose.centre, p, z_w, n))


def refracted_rays(camera: Camera, pose: Pose, pixels: ArrayLike, z_w: float,
                   n: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The inverse: pixels (N, 2) → (surface points A (N, 3), unit directions in water (N, 3)).

    Each pixel's ray in air meets the plane at A (Eq. 8) and goes on along the
    refracted direction (Eq. 10); a seabed point at depth d below the water is
    ``A + (d / −v_z)·v``. Rays that do not reach the water give NaN.
    """
    check_cameras_above(pose.centre, z_w)
    surface = WaterSurface.horizontal(z_w)
    rays = backproject(camera, pose, pixels)
    _, hits = surface.intersect(np.broadcast_to(pose.centre, rays.shape), rays)
    return hits, surface.refract(rays, n)


def point_at_depth(camera: Camera, pose: Pose, pixels: ArrayLike, z_w: float, n: float,
                   z: ArrayLike) -> NDArray[np.float64]:
    """World points (N, 3) at height ``z`` (below ``z_w``) on the refracted rays of ``pixels``."""
    hits, v = refracted_rays(camera, pose, pixels, z_w, n)
    t = (np.asarray(z, dtype=np.float64) - float(z_w)) / v[:, 2]
    return hits + np.asarray(t)[..., None] * v
