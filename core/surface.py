"""The water surface: a plane (horizontal or tilted) or a height field on a raster.

Two types share one interface (:class:`Surface`), which the warp, the refracted
matching and the simulator call:

- :class:`WaterSurface`: the plane ``normal · X = offset`` with an upward unit normal
  (``WaterSurface.horizontal(z)`` is the water level of a lake or the sea; a tilted
  plane is a river reach, e.g. from ``bathywarp water-level --model tilted``);
- :class:`RasterWaterSurface`: heights on a regular grid (a :class:`~.raster.Raster`,
  bilinear between cell centres, e.g. the TIN of ``water-level --model tin``), its
  local normal from the bilinear gradient.

``refract(directions, n, at=points)`` takes the points where the rays meet the surface
(from ``intersect``): a curved surface bends each ray about its local normal there; a
plane ignores them. :func:`water_surface_from` loads either type from a level, the JSON
of ``bathywarp water-level --out`` or a GeoTIFF of water heights.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError, SettingsError
from .raster import Raster
from .refraction import N_AIR, check_ior, snell

#: The refusal of the orientation work (the two-media adjustment, sfm/reorient) for other surfaces.
HORIZONTAL_ONLY = ("the refraction-aware adjustment needs a horizontal water plane; this water surface is {what}: "
                   "orient with a horizontal --water-level (e.g. the surface's mean level {level:.4f}), "
                   "or give poses adjusted elsewhere (--reorient none)")


@runtime_checkable
class Surface(Protocol):
    """What every water surface offers (heights and points in the block's local frame)."""

    is_horizontal: bool

    def height_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]: ...
    def normal_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]: ...
    def signed_height(self, points: ArrayLike) -> NDArray[np.float64]: ...
    def depth(self, points: ArrayLike) -> NDArray[np.float64]: ...
    def intersect(self, origins: ArrayLike, directions: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...
    def refract(self, directions: ArrayLike, n_water: float, at: ArrayLike | None = None) -> NDArray[np.float64]: ...
    def check_cameras_above(self, centres: ArrayLike, names: list[str] | None = None) -> None: ...
    def level_near(self, xy: ArrayLike) -> float: ...
    def digest(self) -> str: ...
    def describe(self) -> str: ...


def _check_above(h: NDArray[np.float64], names: list[str] | None) -> None:
    bad = np.flatnonzero(~(h > 0.0))
    if bad.size == h.size:
        raise SettingsError(
            f"water level is above every camera (highest camera is {float(-np.nanmax(h)):.3f} below it)")
    if bad.size:
        label = ", ".join((names[i] if names else str(i)) for i in bad[:5])
        raise SettingsError(f"water level is above {bad.size} camera(s): {label}")


@dataclass(frozen=True)
class WaterSurface:
    """Plane ``normal · X = offset``; ``normal`` is unit and points up into the air."""

    normal: NDArray[np.float64] = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    offset: float = 0.0

    def __post_init__(self) -> None:
        nrm = np.asarray(self.normal, dtype=np.float64).reshape(3)
        length = float(np.linalg.norm(nrm))
        if not np.isfinite(length) or length == 0.0 or not np.isfinite(self.offset):
            raise SettingsError("water surface: the plane needs a finite, non-zero normal and offset")
        if nrm[2] <= 0.0:
            raise SettingsError("water surface: the normal must point up (positive z component)")
        object.__setattr__(self, "normal", nrm / length)
        object.__setattr__(self, "offset", float(self.offset) / length)

    @classmethod
    def horizontal(cls, z: float) -> "WaterSurface":
        """The plane z = ``z`` (the water level in block units)."""
        z = float(z)
        if not np.isfinite(z):
            raise SettingsError(f"water level {z} is not a finite number")
        return cls(np.array([0.0, 0.0, 1.0]), z)

    @classmethod
    def tilted(cls, a: float, b: float, c: float) -> "WaterSurface":
        """The plane z = a·x + b·y + c (the ``plane`` of ``water-level --model tilted``)."""
        if not all(np.isfinite([a, b, c])):
            raise SettingsError(f"water plane z = {a}*x + {b}*y + {c}: the coefficients must be finite")
        return cls(np.array([-float(a), -float(b), 1.0]), float(c))

    @property
    def is_horizontal(self) -> bool:
        return bool(abs(self.normal[2] - 1.0) < 1e-15)

    def height_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Z of the surface above (x, y)."""
        a, b, c = self.normal
        return (self.offset - a * np.asarray(x, np.float64) - b * np.asarray(y, np.float64)) / c

    def normal_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """The (upward, unit) normal at (x, y): the plane's, everywhere."""
        shape = np.broadcast(np.asarray(x), np.asarray(y)).shape
        return np.broadcast_to(self.normal, shape + (3,)).copy()

    def signed_height(self, points: ArrayLike) -> NDArray[np.float64]:
        """Distance of points above the plane, perpendicular to it (negative: under water);
        for a horizontal plane the vertical height z − z_w."""
        return np.asarray(points, dtype=np.float64) @ self.normal - self.offset

    def depth(self, points: ArrayLike) -> NDArray[np.float64]:
        """Vertical depth below the surface (positive under water): z_surface(x, y) − z."""
        p = np.asarray(points, dtype=np.float64)
        return self.height_at(p[..., 0], p[..., 1]) - p[..., 2]

    def intersect(self, origins: ArrayLike, directions: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Ray parameters t and points where ``origin + t·direction`` meets the plane.

        Rays parallel to the plane or meeting it behind their origin get NaN.
        """
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        denom = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.offset - o @ self.normal) / denom
        t = np.where((np.abs(denom) > 1e-15) & (t >= 0.0), t, np.nan)
        return t, o + t[..., None] * d

    def refract(self, directions: ArrayLike, n_water: float, at: ArrayLike | None = None) -> NDArray[np.float64]:
        """Directions of downward rays after entering the water (Eq. 10, air → water); ``at`` (the
        points on the surface) is accepted for the common interface and not needed by a plane."""
        return snell(directions, self.normal, N_AIR, check_ior(n_water))

    def check_cameras_above(self, centres: ArrayLike, names: list[str] | None = None) -> None:
        """Raise unless every camera centre is above the water."""
        _check_above(self.signed_height(np.atleast_2d(centres)), names)

    def level_near(self, xy: ArrayLike) -> float:
        """One representative height: the level of a horizontal plane, else the mean height under ``xy``."""
        if self.is_horizontal:
            return float(self.offset)
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return float(np.mean(self.height_at(xy[:, 0], xy[:, 1])))

    def digest(self) -> str:
        """The plane's content (what a resumed run compares)."""
        h = hashlib.sha256(b"plane")
        h.update(np.r_[self.normal, self.offset].astype(np.float64).tobytes())
        return h.hexdigest()[:32]

    def describe(self) -> str:
        if self.is_horizontal:
            return f"the horizontal plane z = {self.offset:g}"
        a, b, c = -self.normal[0] / self.normal[2], -self.normal[1] / self.normal[2], self.offset / self.normal[2]
        return f"the tilted plane z = {a:+.6g}*x {b:+.6g}*y {c:+.6g}"

    def key(self) -> list[float]:
        """The numbers a warped photo depends on (photowarp.warp_key)."""
        return [*map(float, self.normal), float(self.offset)]


#: Bisection ends when the bracket is shorter than this (metres along the ray).
INTERSECT_TOL = 1e-10


@dataclass(frozen=True)
class RasterWaterSurface:
    """Water heights on a regular grid (bilinear between cell centres; NaN: no water surface known).

    ``signed_height`` is the VERTICAL height above the surface, z − h(x, y), and ``depth``
    its negative; outside the grid, and next to no-data cells, both are NaN (no water
    there: the warp leaves such points as they are). The local normal is the bilinear
    surface's, (−∂h/∂x, −∂h/∂y, 1) normalised.
    """

    raster: Raster

    def __post_init__(self) -> None:
        r = self.raster
        if not np.isfinite(r.data).any():
            raise SettingsError(f"water surface raster{' ' + r.source if r.source else ''} has no valid cell")
        object.__setattr__(self, "_zmin", float(np.nanmin(r.data)))
        object.__setattr__(self, "_zmax", float(np.nanmax(r.data)))

    @property
    def is_horizontal(self) -> bool:
        return False

    @property
    def z_range(self) -> tuple[float, float]:
        return self._zmin, self._zmax          # type: ignore[attr-defined]

    def height_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        return self.raster.sample(x, y)

    def _gradient(self, x: ArrayLike, y: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Height and its x, y derivatives of the bilinear surface (zero across the held outer half cell)."""
        r = self.raster
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        col, row = r.colrow(x, y)
        rows, cols = r.shape
        ok = np.isfinite(col) & np.isfinite(row) & r.contains(x, y)
        c = np.clip(np.where(ok, col, 0.0), 0.0, cols - 1.0)
        rr = np.clip(np.where(ok, row, 0.0), 0.0, rows - 1.0)
        c0 = np.minimum(c.astype(np.intp), max(cols - 2, 0))
        r0 = np.minimum(rr.astype(np.intp), max(rows - 2, 0))
        fc, fr = c - c0, rr - r0
        flat = r.data.reshape(-1)
        i00 = r0 * cols + c0
        sc, sr = (1 if cols > 1 else 0), (cols if rows > 1 else 0)
        v00, v01, v10, v11 = flat.take(i00), flat.take(i00 + sc), flat.take(i00 + sr), flat.take(i00 + sr + sc)
        h = (v00 + (v01 - v00) * fc) + ((v10 + (v11 - v10) * fc) - (v00 + (v01 - v00) * fc)) * fr
        dh_dc = (v01 - v00) * (1 - fr) + (v11 - v10) * fr
        dh_dr = (v10 - v00) * (1 - fc) + (v11 - v01) * fc
        inside_c = (col >= 0.0) & (col <= cols - 1.0) & (cols > 1)
        inside_r = (row >= 0.0) & (row <= rows - 1.0) & (rows > 1)
        hx = np.where(inside_c, dh_dc / r.dx, 0.0)
        hy = np.where(inside_r, -dh_dr / r.dy, 0.0)
        nan = ~ok | ~np.isfinite(h)
        return np.where(nan, np.nan, h), np.where(nan, np.nan, hx), np.where(nan, np.nan, hy)

    def normal_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Upward unit normal of the bilinear surface at (x, y) (NaN where there is no surface)."""
        _, hx, hy = self._gradient(x, y)
        n = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def signed_height(self, points: ArrayLike) -> NDArray[np.float64]:
        """VERTICAL height of points above the surface, z − h(x, y) (negative: under water; NaN off the grid)."""
        p = np.asarray(points, dtype=np.float64)
        return p[..., 2] - self.height_at(p[..., 0], p[..., 1])

    def depth(self, points: ArrayLike) -> NDArray[np.float64]:
        """Vertical depth below the surface (positive under water): h(x, y) − z."""
        return -self.signed_height(points)

    def intersect(self, origins: ArrayLike, directions: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Ray parameters t and points where ``origin + t·direction`` first crosses the height field.

        The ray is cut to the slab between the grid's lowest and highest height, sampled
        every half cell (horizontally) for the first change of side, and the crossing
        refined by bisection to :data:`INTERSECT_TOL` m. NaN where the ray never crosses
        inside the grid, where the sample before its first crossing is off the grid or on
        no-data (the ray leaves the grid, or enters the water where the surface is unknown),
        and for rays that do not descend from above the surface.
        """
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        o, d = np.broadcast_arrays(o, d)
        shape = o.shape[:-1]
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        zmin, zmax = self.z_range
        t = np.full(o.shape[0], np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = np.maximum((zmax - o[:, 2]) / d[:, 2], 0.0)
            t_bot = (zmin - o[:, 2]) / d[:, 2]
        go = np.flatnonzero((d[:, 2] < 0.0) & np.isfinite(t_bot) & (t_bot >= t_top) & np.all(np.isfinite(o), axis=1))
        if go.size:
            t[go] = self._crossing(o[go], d[go], t_top[go], t_bot[go])
        pts = o + t[:, None] * d
        return t.reshape(shape), pts.reshape(shape + (3,))

    def _f(self, o: NDArray, d: NDArray, t: NDArray) -> NDArray:
        p = o + t[..., None] * d
        return p[..., 2] - self.raster.sample(p[..., 0], p[..., 1])

    def _crossing(self, o: NDArray, d: NDArray, t0: NDArray, t1: NDArray) -> NDArray:
        step = 0.5 * min(self.raster.dx, self.raster.dy)
        horiz = np.hypot(d[:, 0], d[:, 1]) * (t1 - t0)
        n = int(min(max(2, np.ceil(np.max(horiz) / step) + 1), 1 << 14))
        out = np.full(o.shape[0], np.nan)
        # Sample in chunks of rays so that (rays, samples) stays small.
        per = max(1, (1 << 22) // n)
        s = np.linspace(0.0, 1.0, n)
        for k in range(0, o.shape[0], per):
            sl = slice(k, k + per)
            ts = t0[sl, None] + (t1 - t0)[sl, None] * s[None, :]
            f = self._f(o[sl, None, :], d[sl, None, :], ts)
            below = np.isfinite(f) & (f <= 0.0)
            first = np.argmax(below, axis=1)
            found = below[np.arange(len(first)), first] & (first > 0)
            prev = np.where(found, first - 1, 0)
            f_prev = f[np.arange(len(first)), prev]
            found &= np.isfinite(f_prev) & (f_prev > 0.0)
            idx = np.flatnonzero(found)
            if not idx.size:
                continue
            lo, hi = ts[idx, prev[idx]], ts[idx, first[idx]]
            oo, dd = o[sl][idx], d[sl][idx]
            length = np.linalg.norm(dd, axis=1)
            for _ in range(200):
                if np.all((hi - lo) * length <= INTERSECT_TOL):
                    break
                mid = 0.5 * (lo + hi)
                fm = self._f(oo, dd, mid)
                up = fm > 0.0                    # NaN (a no-data cell inside the bracket): treated as below
                lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
            out[k + idx] = 0.5 * (lo + hi)
        return out

    def refract(self, directions: ArrayLike, n_water: float, at: ArrayLike | None = None) -> NDArray[np.float64]:
        """Directions after entering the water, by vector Snell about the LOCAL normal at ``at``
        (the points where the rays meet the surface, from :meth:`intersect`; required)."""
        if at is None:
            raise SettingsError("a raster water surface refracts about its local normal: pass the points "
                                "where the rays meet it (refract(directions, n, at=points))")
        p = np.asarray(at, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        nrm = self.normal_at(p[..., 0], p[..., 1])
        return snell(d, np.broadcast_to(nrm, d.shape), N_AIR, check_ior(n_water))

    def check_cameras_above(self, centres: ArrayLike, names: list[str] | None = None) -> None:
        """Raise unless every camera centre is above the water (off the grid: above its highest height)."""
        c = np.atleast_2d(np.asarray(centres, np.float64))
        h = self.signed_height(c)
        h = np.where(np.isfinite(h), h, c[:, 2] - self.z_range[1])
        _check_above(h, names)

    def level_near(self, xy: ArrayLike) -> float:
        """The mean surface height under ``xy`` (the grid's mean where none of them is over it)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        h = self.height_at(xy[:, 0], xy[:, 1])
        return float(np.mean(h[np.isfinite(h)])) if np.isfinite(h).any() else float(np.nanmean(self.raster.data))

    def digest(self) -> str:
        return "raster:" + self.raster.digest()

    def describe(self) -> str:
        lo, hi = self.z_range
        what = f" ({self.raster.source})" if self.raster.source else ""
        return f"a raster of water heights{what}, {lo:.4f} to {hi:.4f}"

    def key(self) -> list:
        return ["raster", self.raster.digest()]


AnySurface = WaterSurface | RasterWaterSurface


def horizontal_level(surface: "AnySurface | None", level: float | None = None) -> float:
    """The level of a horizontal plane, for the orientation work (two-media adjustment, sfm/reorient):
    any other surface is refused (:data:`HORIZONTAL_ONLY`)."""
    if surface is None:
        return float(level)            # type: ignore[arg-type]
    if isinstance(surface, WaterSurface) and surface.is_horizontal:
        return float(surface.offset)
    mean = surface.level_near(np.zeros((1, 2))) if level is None else float(level)
    raise SettingsError(HORIZONTAL_ONLY.format(what=surface.describe(), level=mean))


def water_surface_from(level: float | None = None, path: str | os.PathLike[str] | None = None,
                       origin: ArrayLike | None = None, max_cells: int | None = None) -> AnySurface:
    """The water surface from a ``level`` (horizontal), or from a file in the block's coordinates:

    - the JSON of ``bathywarp water-level --out FILE.json``: model ``horizontal`` (its
      ``level``), ``tilted`` (its ``plane`` [a, b, c] of z = a·x + b·y + c) or ``tin``
      (the GeoTIFF it names in ``raster``, looked for beside the JSON first). The fit's
      own frame is the JSON's ``origin`` (what ``water-level --origin`` subtracted; none:
      the block's coordinates);
    - a GeoTIFF (``.tif``/``.tiff``) of water heights (no-data where there is no water).

    ``origin`` (the block's :attr:`~.block.Block.origin`) is subtracted: the surface
    comes back in the block's local frame. Exactly one of ``level`` and ``path``.
    """
    if (level is None) == (path is None):
        raise SettingsError("give the water as either a level (--water-level Z) or a surface file "
                            "(--water-surface FILE), not both" if level is not None else
                            "the water is needed: --water-level Z or --water-surface FILE")
    if level is not None:
        return WaterSurface.horizontal(level)
    path = os.fspath(path)           # type: ignore[arg-type]
    o = np.zeros(3) if origin is None else np.asarray(origin, np.float64).reshape(3)
    if not os.path.isfile(path):
        raise InputError(path, "water surface file does not exist")
    low = path.lower()
    if low.endswith((".tif", ".tiff")):
        return _raster_surface(path, o, max_cells)
    if not low.endswith(".json"):
        raise InputError(path, "a water surface is the JSON of 'bathywarp water-level --out' or a GeoTIFF of "
                         "water heights (.json, .tif)")
    try:
        with open(path, encoding="utf-8") as fh:
            model = json.load(fh)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(path, f"not a readable JSON water surface: {exc}") from None
    if not isinstance(model, dict) or model.get("model") not in ("horizontal", "tilted", "tin"):
        raise InputError(path, "not the JSON of 'bathywarp water-level --out': no \"model\" of horizontal, "
                         "tilted or tin")
    fit_origin = model.get("origin")
    try:
        f = np.zeros(3) if fit_origin is None else np.asarray(fit_origin, np.float64).reshape(3)
    except (TypeError, ValueError):
        raise InputError(path, f"\"origin\" {fit_origin!r} is not three numbers") from None
    shift = o - f                               # block frame = fit frame − (block origin − fit origin)
    kind = model["model"]
    try:
        if kind == "horizontal":
            z = float(model["level"])
            if not np.isfinite(z):
                raise ValueError(z)
            return WaterSurface.horizontal(z - shift[2])
        if kind == "tilted":
            a, b, c = (float(v) for v in model["plane"])
            if not np.all(np.isfinite([a, b, c])):
                raise ValueError(model["plane"])
            # z + s_z = a (x + s_x) + b (y + s_y) + c in the fit frame, (x, y, z) in the block frame.
            return WaterSurface.tilted(a, b, c + a * shift[0] + b * shift[1] - shift[2])
    except (KeyError, TypeError, ValueError):
        need = "a finite \"level\"" if kind == "horizontal" else "\"plane\": [a, b, c], three finite numbers"
        raise InputError(path, f"the {kind} water surface needs {need}") from None
    tif = model.get("raster")
    if not isinstance(tif, str) or not tif:
        raise InputError(path, "the tin water surface names no \"raster\" GeoTIFF")
    near = os.path.join(os.path.dirname(os.path.abspath(path)), os.path.basename(tif))
    found = near if os.path.isfile(near) else tif if os.path.isfile(tif) else None
    if found is None:
        raise InputError(path, f"the tin water surface's raster {tif} is not there (nor beside the JSON)")
    return _raster_surface(found, o, max_cells)


def _raster_surface(path: str, origin: NDArray[np.float64], max_cells: int | None) -> RasterWaterSurface:
    from .limits import DEFAULT_MAX_CELLS
    from .loaders import load_dsm

    raster = load_dsm(path, origin=origin, max_cells=DEFAULT_MAX_CELLS if max_cells is None else max_cells)
    if not raster.valid_cells():
        raise InputError(path, "the water surface raster has no valid cell")
    return RasterWaterSurface(raster)
