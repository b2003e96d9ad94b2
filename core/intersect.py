"""Least-squares intersection of N rays, straight and refracted (Skarlatos & Agrafiotis (2018), Eqs. 8 and 11).

Eq. 11 writes A = A_i + t_i·v_i for every ray and solves for (A, t_1..t_N) by least
squares. Eliminating the t_i gives the normal equations
``Σ (I − v_i v_iᵀ) A = Σ (I − v_i v_iᵀ) A_i``: the point closest to all the lines in
the sum of squared perpendicular distances. Both forms have the same minimiser;
the 3×3 form is solved here, for M points at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .surface import Surface


@dataclass(frozen=True)
class Intersection:
    """Points (M, 3), per-ray line parameters t (M, N), perpendicular residuals (M, N),
    and ``refracted`` (M,) telling which points used refracted rays."""

    points: NDArray[np.float64]
    t: NDArray[np.float64]
    residuals: NDArray[np.float64]
    refracted: NDArray[np.bool_]

    @property
    def rms(self) -> NDArray[np.float64]:
        """RMS of each point's ray residuals (NaN rays ignored)."""
        with np.errstate(invalid="ignore"):
            return np.sqrt(np.nanmean(self.residuals**2, axis=-1))


def intersect_lines(origins: ArrayLike, directions: ArrayLike,
                    valid: ArrayLike | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares point of M bundles of N lines each.

    ``origins``, ``directions``: (M, N, 3) (or (N, 3) for one bundle); ``valid``:
    (M, N) mask of rays to use (NaN rays are dropped too). Returns points (M, 3),
    t (M, N) with the foot of each point on its line at ``A_i + t·v_i``, and
    perpendicular residuals (M, N). Bundles with fewer than two usable,
    non-parallel rays give NaN.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    single = o.ndim == 2
    if single:
        o, d = o[None], d[None]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    ok = np.all(np.isfinite(o), axis=-1) & np.all(np.isfinite(d), axis=-1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(ok.shape)
    w = ok.astype(np.float64)
    o0 = np.where(ok[..., None], o, 0.0)
    d0 = np.where(ok[..., None], d, 0.0)
    eye = np.eye(3)
    proj = eye - d0[..., :, None] * d0[..., None, :]           # (M, N, 3, 3)
    a = np.einsum("mn,mnij->mij", w, proj)
    b = np.einsum("mn,mnij,mnj->mi", w, proj, o0)
    det = np.linalg.det(a)
    scale = np.maximum(np.einsum("mii->m", a), 1e-300) ** 3
    good = (np.sum(ok, axis=-1) >= 2) & (np.abs(det) > 1e-12 * scale)
    a_safe = np.where(good[:, None, None], a, eye)
    pts = np.linalg.solve(a_safe, np.where(good[:, None], b, 0.0)[..., None])[..., 0]
    pts[~good] = np.nan
    diff = pts[:, None, :] - o
    t = np.sum(diff * d, axis=-1)
    perp = diff - t[..., None] * d
    res = np.linalg.norm(perp, axis=-1)
    t = np.where(ok, t, np.nan)
    res = np.where(ok, res, np.nan)
    if single:
        return pts[0], t[0], res[0]
    return pts, t, res


def triangulate(centres: ArrayLike, directions: ArrayLike, surface: Surface | None = None,
                n_water: float | None = None, valid: ArrayLike | None = None) -> Intersection:
    """Triangulate M points from N rays each, refracting at the water where it matters.

    ``centres`` (M, N, 3) are the camera centres, ``directions`` (M, N, 3) the rays
    in air. The straight-ray intersection is computed first; where it lies under
    the water (and a surface and index are given) the rays are intersected with the
    surface (A_i, Eq. 8), refracted (Eq. 10) and intersected again (Eq. 11). A point
    whose refracted solution comes out above the water keeps its straight solution.
    """
    c = np.asarray(centres, dtype=np.float64)
    v = np.asarray(directions, dtype=np.float64)
    single = c.ndim == 2
    if single:
        c, v = c[None], v[None]
    pts, t, res = intersect_lines(c, v, valid)
    refracted = np.zeros(pts.shape[0], dtype=bool)
    if surface is not None and n_water is not None:
        below = surface.signed_height(pts) < 0.0
        if np.any(below):
            idx = np.flatnonzero(below)
            cb, vb = c[idx], v[idx]
            vb = vb / np.linalg.norm(vb, axis=-1, keepdims=True)
            _, hits = surface.intersect(cb, vb)
            v2 = surface.refract(vb.reshape(-1, 3), n_water, at=hits.reshape(-1, 3)).reshape(vb.shape)
            ok_b = None if valid is None else np.asarray(valid, dtype=bool)[idx]
            p2, t2, r2 = intersect_lines(hits, v2, ok_b)
            use = np.isfinite(p2[:, 0]) & (surface.signed_height(p2) <= 0.0)
            sel = idx[use]
            pts[sel], t[sel], res[sel] = p2[use], t2[use], r2[use]
            refracted[sel] = True
    if single:
        return Intersection(pts[0], t[0], res[0], refracted[:1].reshape(()))
    return Intersection(pts, t, res, refracted)
