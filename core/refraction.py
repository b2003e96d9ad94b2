"""Refraction at the air/water boundary (Skarlatos & Agrafiotis (2018), §2.1): refractive index, vector Snell, Shan (1994).

Conventions: unit direction vectors point along the travelling light *from the camera*
(downwards for a ray entering the water); the surface normal points up, into the air.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import SettingsError

N_AIR = 1.0
IOR_RANGE = (1.0, 1.6)


def refractive_index(salinity: float, temperature: float, wavelength_nm: float) -> float:
    """Refractive index of water, Quan & Fry (1995), Eq. 13 of Skarlatos & Agrafiotis (2018).

    ``salinity`` in PSU (0-40), ``temperature`` in °C (0-30), ``wavelength_nm`` in
    nanometres (400-700). S=35, T=20, 550 nm gives 1.3408; fresh water 1.3343.
    """
    s, t, lam = float(salinity), float(temperature), float(wavelength_nm) / 1000.0
    if not (0.0 <= s <= 45.0):
        raise SettingsError(f"salinity {s} PSU is outside 0-45 (Quan & Fry's model)")
    if not (-2.0 <= t <= 35.0):
        raise SettingsError(f"temperature {t} °C is outside -2..35 (Quan & Fry's model)")
    if not (0.35 <= lam <= 0.75):
        raise SettingsError(f"wavelength {wavelength_nm} nm is outside 350-750 nm (Quan & Fry's model)")
    return (
        1.447824 + 3.0110e-4 * s - 1.8029e-5 * t - 1.6916e-6 * t**2
        - 4.89040e-1 * lam + 7.28364e-1 * lam**2 - 3.83745e-1 * lam**3
        - s * (7.9362e-7 * t - 8.0597e-9 * t**2 + 4.249e-4 * lam - 5.847e-4 * lam**2 + 2.812e-4 * lam**3)
    )


def check_ior(n: float) -> float:
    """Return ``n`` as float, or raise if it is not a plausible water index."""
    n = float(n)
    if not (np.isfinite(n) and IOR_RANGE[0] <= n <= IOR_RANGE[1]):
        raise SettingsError(f"refractive index {n} is outside [{IOR_RANGE[0]}, {IOR_RANGE[1]}]")
    return n


def snell(v1: ArrayLike, normal: ArrayLike, n1: float, n2: float) -> NDArray[np.float64]:
    """Refracted unit directions by vector Snell (Eq. 10), for N rays at once.

    ``v1``: (N, 3) or (3,) incident directions (normalised here); ``normal``: (3,) or
    (N, 3) unit surface normal pointing back towards the incident side. Rays in total
    internal reflection come back as NaN.
    """
    v1 = np.asarray(v1, dtype=np.float64)
    nrm = np.asarray(normal, dtype=np.float64)
    v1 = v1 / np.linalg.norm(v1, axis=-1, keepdims=True)
    nrm = nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)
    r = n1 / n2
    nxv = np.cross(nrm, v1)
    tangential = np.cross(nrm, -nxv)
    under = 1.0 - r * r * np.sum(nxv * nxv, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        root = np.where(under >= 0.0, np.sqrt(np.maximum(under, 0.0)), np.nan)
    return r * tangential - nrm * root


def shan_s(tan_alpha: ArrayLike, n: float) -> NDArray[np.float64]:
    """Shan's depth correction index s = sqrt(n² + (n² − 1)·tan²α) (Eqs. 2, 7)."""
    ta = np.asarray(tan_alpha, dtype=np.float64)
    return np.sqrt(n * n + (n * n - 1.0) * ta * ta)


def shan_true_depth(apparent_depth: ArrayLike, radial: ArrayLike, camera_height: ArrayLike,
                    n: float) -> NDArray[np.float64]:
    """True depth below the surface of a point seen at ``apparent_depth`` (both positive down).

    ``radial`` is the horizontal distance from the camera's nadir to the point and
    ``camera_height`` the camera's height above the water. The straight ray to the
    apparent point gives α directly (Eq. 5), then Z = Z'·s (Eq. 1).
    """
    d_app = np.asarray(apparent_depth, dtype=np.float64)
    tan_a = np.asarray(radial, dtype=np.float64) / (np.asarray(camera_height, dtype=np.float64) + d_app)
    return d_app * shan_s(tan_a, n)


def shan_apparent_depth(true_depth: ArrayLike, radial: ArrayLike, camera_height: ArrayLike, n: float,
                        tol: float = 1e-12, max_iter: int = 100) -> tuple[NDArray[np.float64], int]:
    """Apparent depth Z' = Z/s of a true point, by Shan's iteration (Eqs. 4-7).

    Starts from tan α = R / Z_o (Eq. 6 with Z = 0) and alternates Eq. 7 and Eq. 6
    until tan α changes by less than ``tol``. Returns the apparent depths and the
    number of iterations used.
    """
    d = np.asarray(true_depth, dtype=np.float64)
    radial = np.asarray(radial, dtype=np.float64)
    zo = np.asarray(camera_height, dtype=np.float64)
    tan_a = radial / zo
    for it in range(1, max_iter + 1):
        s = shan_s(tan_a, n)
        new = radial / (zo + d / s)
        if np.all(np.abs(new - tan_a) <= tol):
            tan_a = new
            break
        tan_a = new
    return d / shan_s(tan_a, n), it
