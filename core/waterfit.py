"""The water surface from shoreline points: a horizontal level, a tilted plane or a TIN, fitted robustly.

Inputs are shoreline points in the block's coordinates: either points clicked on the
waterline (``id,x,y``), whose heights are read from a DSM on the land side of the line
(:func:`land_heights`), or measured water-level points (``id,x,y,z``, e.g. RTK), which
need no DSM (:func:`read_shoreline`).

Models (:func:`fit_water_level`):

- ``horizontal``: z = c (a lake, the sea at one instant);
- ``tilted``: z = a·x + b·y + c (a river reach: the slope and its direction);
- ``tin``: the Delaunay triangulation of the inlier points, linear in each triangle
  (a surface that bends: a river with a changing slope, a seiche). Needs SciPy.

Outliers (a misplaced click, a wave top, a wrong RTK code) are rejected before the
least-squares fit. For the two parametric models by RANSAC with a seeded generator:
minimal samples (every one when there are few, else ``draws`` random ones); the best
by least median of squares gives a robust scale of the residuals (the MAD, 1.4826 ×
median absolute deviation, with the small-sample factor 1 + 5/(n − p)); the threshold
is max(3 × scale, ``floor``) unless one is given; the sample with most points within
the threshold wins; then least squares on its inliers, re-classified until the set
stops changing. The TIN passes through every point it keeps, so its residuals are
leave-one-out: each point against a quadratic through its 12 nearest neighbours,
divided by that prediction's noise factor; the worst beyond the threshold (from the MAD
of those, the same rule) is dropped and the residuals recomputed, until no first-round
suspect is beyond it.

Uncertainty: the least-squares covariance of the inliers, σ0²·(AᵀA)⁻¹ with σ0² the sum
of squared residuals over (m − p). The level's standard error is σ0/√m (the plane's
height at the inliers' centroid for ``tilted``); a and b come with theirs, and the
slope sqrt(a² + b²) too. For the TIN σ0 is the RMS of the studentised leave-one-out
residuals (the points' noise, with the local surface's own error), over √m for the mean level.
Residuals are always measured minus fitted (positive: the point is above the surface).
"""
from __future__ import annotations

import csv
import io
import itertools
import math
import os
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError, SettingsError
from .raster import Raster

MODELS = ("horizontal", "tilted", "tin")
"""The surface models, simplest first."""

DEFAULT_THRESHOLD_FLOOR = 0.01
"""Smallest outlier threshold (m): residuals within 1 cm are never outliers, however clean the rest."""

DEFAULT_LAND_STEP = 2.0
"""Where the land samples start, in DSM cells from the clicked point (``--land-step``)."""

LAND_SPAN = 3.0
"""How far the land samples reach beyond the start, in DSM cells."""

LAND_SAMPLES = 7
"""Land samples per clicked point (every half cell over the span)."""

DEFAULT_DRAWS = 1000
"""Most random minimal samples RANSAC draws (fewer when every combination can be tried)."""

_PARAMS = {"horizontal": 1, "tilted": 3, "tin": 3}
_COLUMNS = {"id": ("id", "name", "point", "label"), "x": ("x", "easting", "east", "e"),
            "y": ("y", "northing", "north", "n"), "z": ("z", "elevation", "elev", "height", "h")}


# ---------------------------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class ShorePoints:
    """Shoreline points in the block's frame: ``z`` holds measured heights, or is None (clicked, no heights)."""

    ids: list[str]
    xy: NDArray[np.float64]                     # (N, 2)
    z: NDArray[np.float64] | None               # (N,) measured water levels, or None
    lines: list[int] = field(default_factory=list)   # the file's line of each point
    source: str | None = None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def measured(self) -> bool:
        return self.z is not None


def read_shoreline(path: str | os.PathLike[str], origin: ArrayLike | None = None) -> ShorePoints:
    """Read ``id,x,y`` (clicked) or ``id,x,y,z`` (measured) points; ``origin`` is subtracted.

    The delimiter is the first of comma, semicolon or tab in the first row, else white
    space. A first row without a single number is a header naming the columns
    (id/name/point/label, x/easting/east/e, y/northing/north/n, z/elevation/elev/height/h,
    any case; others are ignored; without an id column a point is named by its line);
    otherwise the columns are id, x, y[, z]. Blank lines and ``#`` lines are skipped.
    Every row must have the same columns; errors name the file and the line.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "shoreline file does not exist")
    with open(path, encoding="utf-8-sig") as fh:
        text = fh.read()
    rows = _split_rows(text)
    if not rows:
        raise InputError(path, "no shoreline points (the file is empty)")
    first_line, first = rows[0]
    if not any(_is_number(c) for c in first):
        columns, exact = _header_columns(path, first_line, first), False
        rows = rows[1:]
    else:
        columns, exact = _positional_columns(path, first_line, first), True
    ids, xy, z, lines, seen = [], [], [], [], set()
    for lineno, cells in rows:
        pid, vals = _parse_row(path, lineno, cells, columns, exact)
        if pid in seen:
            raise InputError(path, f"line {lineno}: point {pid!r} appears twice")
        seen.add(pid)
        ids.append(pid)
        xy.append(vals[:2])
        z.append(vals[2] if len(vals) > 2 else np.nan)
        lines.append(lineno)
    if not ids:
        raise InputError(path, "no shoreline points (only a header)")
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    heights = np.asarray(z) - o[2] if "z" in columns else None
    return ShorePoints(ids, np.asarray(xy, dtype=np.float64).reshape(-1, 2) - o[:2], heights, lines, path)


def _split_rows(text: str) -> list[tuple[int, list[str]]]:
    """(line number, stripped cells) of every row that is neither blank nor a ``#`` comment."""
    kept = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not kept:
        return []
    sample = kept[0][1]
    delim = next((d for d in ",;\t" if d in sample), None)
    out = []
    for lineno, ln in kept:
        cells = ln.split() if delim is None else next(csv.reader(io.StringIO(ln), delimiter=delim))
        cells = [c.strip() for c in cells]
        while cells and not cells[-1]:                      # a trailing delimiter
            cells.pop()
        out.append((lineno, cells))
    return out


def _header_columns(path: str, lineno: int, names: list[str]) -> dict[str, int]:
    """Column index of id, x, y (and z when present) from a header row."""
    columns: dict[str, int] = {}
    for k, raw in enumerate(names):
        name = raw.strip().lower()
        key = next((key for key, aliases in _COLUMNS.items() if name in aliases), None)
        if key is None:
            continue
        if key in columns:
            raise InputError(path, f"line {lineno}: two columns name {key} ({names[columns[key]]!r} and {raw!r})")
        columns[key] = k
    for key in ("x", "y"):
        if key not in columns:
            raise InputError(path, f"line {lineno}: the header names no {key} column (one of "
                             f"{', '.join(_COLUMNS[key])}); got {', '.join(names)}")
    return columns


def _positional_columns(path: str, lineno: int, cells: list[str]) -> dict[str, int]:
    if len(cells) == 3:
        return {"id": 0, "x": 1, "y": 2}
    if len(cells) == 4:
        return {"id": 0, "x": 1, "y": 2, "z": 3}
    raise InputError(path, f"line {lineno}: expected id,x,y (clicked) or id,x,y,z (measured); got {len(cells)} "
                     "value(s) (a header row names other layouts)")


def _parse_row(path: str, lineno: int, cells: list[str], columns: dict[str, int],
               exact: bool) -> tuple[str, list[float]]:
    """The point's id and its x, y[, z] as finite numbers; ``exact``: no other column may follow."""
    width = max(columns.values()) + 1
    if len(cells) < width or (exact and len(cells) != width):
        raise InputError(path, f"line {lineno}: expected {width} values ({_layout(columns)}) like the first row; "
                         f"got {len(cells)}")
    vals = []
    for key in ("x", "y", "z"):
        if key not in columns:
            continue
        cell = cells[columns[key]]
        try:
            v = float(cell)
        except ValueError:
            raise InputError(path, f"line {lineno}: {key} must be a number, got {cell!r}") from None
        if not math.isfinite(v):
            raise InputError(path, f"line {lineno}: {key} must be finite, got {cell!r}")
        vals.append(v)
    pid = cells[columns["id"]] if "id" in columns else f"line {lineno}"
    if not pid:
        raise InputError(path, f"line {lineno}: the point has no id")
    return pid, vals


def _layout(columns: dict[str, int]) -> str:
    return ",".join(k for k, _ in sorted(columns.items(), key=lambda kv: kv[1]))


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------- DSM heights

@dataclass(frozen=True)
class LandSamples:
    """Heights of clicked shoreline points read from the land side of the waterline."""

    z: NDArray[np.float64]            # (N,) the land's height carried back to each clicked point
    uphill: NDArray[np.float64]       # (N, 2) unit direction from the point towards the land
    land_slope: NDArray[np.float64]   # (N,) the land's slope along it (rise over run, >= 0)


def land_heights(dsm: Raster, points: ShorePoints, step: float = DEFAULT_LAND_STEP) -> LandSamples:
    """The water level at clicked shoreline points, from the DSM on the land side of the line.

    Why the land side: the waterline is where land meets water, and the DSM is right
    only on land. Over the water it holds the apparent seabed (refracted, too shallow,
    but still below the surface) or noise and holes from glints and waves, so the DSM
    read *at* the clicked point mixes in wrong heights, and a click a cell into the
    water reads low. Why not simply a step onto land: the land rises, so a sample taken
    d metres inland reads slope·d too high, always in the same direction (2 cm for two
    10 cm cells on a 10 % beach), a bias that no number of points averages away.

    So, for each point: the uphill direction is the gradient of a plane fitted to the
    valid DSM cells around it (the shoreline is a contour, the gradient is its normal
    and points to the land: the side of the line whose DSM is higher; it needs no order
    of the clicks, so scattered clicks and both banks of a river work alike). Along it
    the DSM is sampled (bilinear) from ``step`` to ``step`` + 3 cells, on land even when
    the click is off by up to about ``step`` − 1 cells towards the water; a straight
    line through those heights is carried back to the clicked point (its slope is the
    land's, clamped at zero where the land falls away again). On a planar beach this is
    exact at the click; what remains is the click's own error times the slope, which
    has no preferred sign and averages out, and the curvature of the land over a few
    cells. The price is noise: the extrapolated height is about twice as noisy as a
    single DSM cell, which the fit over many points absorbs.

    Refused, naming the points: a point outside the DSM; no valid cells around it, or
    fewer than two valid land samples (no-data on the land side); a DSM that is flat
    around the point (no land rises above the line there).
    """
    if not (np.isfinite(step) and step >= 0.0):
        raise SettingsError(f"land step {step} must be a number of cells >= 0")
    xy = points.xy
    n = len(points)
    cell = dsm.cell
    t = (step + np.linspace(0.0, LAND_SPAN, LAND_SAMPLES)) * cell
    z = np.full(n, np.nan)
    uphill = np.full((n, 2), np.nan)
    slope = np.full(n, np.nan)
    problems: dict[str, list[str]] = {"outside": [], "nodata": [], "flat": [], "land": []}
    inside = dsm.contains(xy[:, 0], xy[:, 1])
    for i in range(n):
        if not inside[i]:
            problems["outside"].append(points.ids[i])
            continue
        g = _local_gradient(dsm, xy[i], radius_cells=step + LAND_SPAN + 1.0)
        if g is None:
            problems["nodata"].append(points.ids[i])
            continue
        norm = float(np.hypot(*g))
        if norm < 1e-6:
            problems["flat"].append(points.ids[i])
            continue
        u = g / norm
        px, py = xy[i, 0] + t * u[0], xy[i, 1] + t * u[1]
        h = dsm.sample(px, py)
        ok = np.isfinite(h)
        if ok.sum() < 2:
            problems["land"].append(points.ids[i])
            continue
        s, c = np.polyfit(t[ok], h[ok], 1)
        if s < 0.0:
            s, c = 0.0, float(np.mean(h[ok]))
        z[i], uphill[i], slope[i] = c, u, s
    _raise_problems(points, dsm, problems)
    return LandSamples(z, uphill, slope)


def _local_gradient(dsm: Raster, p: NDArray[np.float64], radius_cells: float) -> NDArray[np.float64] | None:
    """(dz/dx, dz/dy) of the plane through the valid cells within ``radius_cells`` of ``p``; None without data."""
    col, row = dsm.colrow(p[0], p[1])
    rows, cols = dsm.shape
    w = int(math.ceil(radius_cells))
    c0, c1 = max(int(round(float(col))) - w, 0), min(int(round(float(col))) + w + 1, cols)
    r0, r1 = max(int(round(float(row))) - w, 0), min(int(round(float(row))) + w + 1, rows)
    block = dsm.data[r0:r1, c0:c1]
    cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    near = np.hypot(cc - col, rr - row) <= radius_cells
    ok = near & np.isfinite(block)
    if ok.sum() < 6:
        return None
    gx, gy = dsm.xy(cc[ok], rr[ok])
    a = np.column_stack([gx - p[0], gy - p[1], np.ones(gx.size)])
    coef, _, rank, _ = np.linalg.lstsq(a, block[ok], rcond=None)
    return None if rank < 3 else coef[:2]


def _raise_problems(points: ShorePoints, dsm: Raster, problems: dict[str, list[str]]) -> None:
    """One InputError naming every kind of problem and the first points of each."""
    xmin, xmax, ymin, ymax = dsm.extent
    what = {"outside": f"outside the DSM (x {xmin:.3f} to {xmax:.3f}, y {ymin:.3f} to {ymax:.3f})",
            "nodata": "on no-data (no valid DSM cells around them)",
            "land": "with no-data on the land side of the line",
            "flat": "where the DSM is flat: no land rises above the line there"}
    parts = []
    for key, ids in problems.items():
        if ids:
            more = f" and {len(ids) - 5} more" if len(ids) > 5 else ""
            parts.append(f"{len(ids)} point(s) {what[key]}: {', '.join(ids[:5])}{more}")
    if parts:
        raise InputError(points.source, "; ".join(parts) + f" (DSM {dsm.source or 'given'}); move or remove them")


# ---------------------------------------------------------------------------------------------- the models

@dataclass(frozen=True)
class TinSurface:
    """Linear interpolation over the Delaunay triangles of ``xy`` (M, 2) with heights ``z``; NaN outside the hull."""

    xy: NDArray[np.float64]
    z: NDArray[np.float64]
    _tri: object = field(repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        if self._tri is None:
            object.__setattr__(self, "_tri", _delaunay(self.xy - self.centre))

    @property
    def centre(self) -> NDArray[np.float64]:
        return self.xy.mean(axis=0)

    @property
    def triangles(self) -> NDArray[np.intp]:
        return np.asarray(self._tri.simplices)           # type: ignore[attr-defined]

    def height_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        p = np.column_stack([x.ravel(), y.ravel()]) - self.centre
        tri = self._tri
        s = tri.find_simplex(p)                          # type: ignore[attr-defined]
        t = tri.transform[np.maximum(s, 0)]              # type: ignore[attr-defined]
        b = np.einsum("kij,kj->ki", t[:, :2], p - t[:, 2])
        w = np.column_stack([b, 1.0 - b.sum(axis=1)])
        h = np.einsum("ki,ki->k", w, self.z[tri.simplices[np.maximum(s, 0)]])   # type: ignore[attr-defined]
        return np.where(s >= 0, h, np.nan).reshape(x.shape)


@dataclass(frozen=True)
class WaterFit:
    """A fitted water surface and how well the shoreline points agree with it.

    ``level``: the horizontal level; for ``tilted`` the plane's height at the inliers'
    centroid (their mean level); for ``tin`` the inliers' mean height. ``level_sigma``
    its standard error (NaN without redundancy). ``plane`` [a, b, c] of z = a·x + b·y + c
    and its covariance for ``tilted``. ``residuals`` measured minus fitted, per input
    point (leave-one-out for ``tin``); ``rmse`` over the inliers; ``sigma0`` the a
    posteriori standard deviation of a point (m − p degrees of freedom); ``scale`` the
    robust (MAD) scale and ``threshold`` the outlier threshold used.
    """

    model: str
    level: float
    level_sigma: float
    residuals: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    rmse: float
    sigma0: float
    threshold: float
    scale: float
    centroid: NDArray[np.float64]
    plane: NDArray[np.float64] | None = None
    plane_cov: NDArray[np.float64] | None = None
    tin: TinSurface | None = None
    notes: tuple[str, ...] = ()

    @property
    def inlier_count(self) -> int:
        return int(self.inliers.sum())

    @property
    def plane_sigma(self) -> NDArray[np.float64] | None:
        return None if self.plane_cov is None else np.sqrt(np.diag(self.plane_cov))

    @property
    def slope(self) -> float | None:
        """Steepest slope of the tilted plane (rise over run), or None."""
        return None if self.plane is None else float(np.hypot(self.plane[0], self.plane[1]))

    @property
    def slope_sigma(self) -> float | None:
        if self.plane is None or self.plane_cov is None:
            return None
        g = self.slope or 0.0
        if g == 0.0:
            return float(np.sqrt(0.5 * (self.plane_cov[0, 0] + self.plane_cov[1, 1])))
        j = self.plane[:2] / g
        return float(np.sqrt(j @ self.plane_cov[:2, :2] @ j))

    @property
    def downhill_azimuth_deg(self) -> float | None:
        """Direction the surface falls towards (the flow of a river), degrees clockwise from +y (north)."""
        if self.plane is None or self.slope == 0.0:
            return None
        return float(np.degrees(np.arctan2(-self.plane[0], -self.plane[1])) % 360.0)

    def height_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Z of the fitted surface (NaN outside the TIN's hull)."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        if self.tin is not None:
            return self.tin.height_at(x, y)
        if self.plane is not None:
            return self.plane[0] * x + self.plane[1] * y + self.plane[2]
        return np.full(x.shape, self.level)

    def surface(self):
        """The fit as a :class:`~.surface.WaterSurface` (horizontal or tilted plane; not for a TIN)."""
        from .surface import WaterSurface

        if self.tin is not None:
            raise SettingsError("a TIN water surface is not a plane")
        if self.plane is None:
            return WaterSurface.horizontal(self.level)
        a, b, c = self.plane
        return WaterSurface(np.array([-a, -b, 1.0]), c)

    def summary(self) -> dict:
        """JSON-able numbers (NaN as None)."""
        sig = self.plane_sigma
        out = {"model": self.model, "level": self.level, "level_sigma_m": self.level_sigma,
               "plane": None if self.plane is None else self.plane.tolist(),
               "plane_sigma": None if sig is None else sig.tolist(),
               "slope": self.slope, "slope_sigma": self.slope_sigma,
               "downhill_azimuth_deg": self.downhill_azimuth_deg,
               "residuals_m": self.residuals.tolist(), "rmse_m": self.rmse, "sigma0_m": self.sigma0,
               "inliers": self.inliers.tolist(), "inlier_count": self.inlier_count,
               "threshold_m": self.threshold, "scale_m": self.scale, "centroid": self.centroid.tolist(),
               "notes": list(self.notes)}
        if self.tin is not None:
            out["triangles"] = int(self.tin.triangles.shape[0])
        return _no_nan(out)


#: Fewer shoreline samples than this give no check of each other: refused.
MIN_SAMPLES = 3
#: Samples of one water surface that spread about the fit by more than this (metres) were
#: clicked or measured on something else: noted, naming the worst; more than half of them
#: outside the threshold is refused.
EXPECTED_RANGE = 1.0


def fit_water_level(xy: ArrayLike, z: ArrayLike, model: str = "horizontal", threshold: float | None = None,
                    floor: float = DEFAULT_THRESHOLD_FLOOR, seed: int = 0, draws: int = DEFAULT_DRAWS,
                    ids: Sequence[str] | None = None, expected_range: float = EXPECTED_RANGE) -> WaterFit:
    """Fit ``model`` (one of :data:`MODELS`) to shoreline points (N, 2) with heights (N,), robustly.

    ``threshold`` (m) fixes the outlier threshold (``inf`` keeps every point); by default
    max(3 × the robust scale, ``floor``). ``seed`` makes RANSAC's draws repeatable. With
    fewer than p + 2 points (p: 1 horizontal, 3 tilted and tin) no outliers are sought.
    Fewer than :data:`MIN_SAMPLES` samples are refused; samples spreading about the fit by
    more than ``expected_range`` get a note naming the worst (``ids``, default their
    1-based numbers), and a fit that leaves more than half of them out is refused naming them.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(z, dtype=np.float64).ravel()
    if model not in MODELS:
        raise SettingsError(f"water surface model {model!r} is not one of {', '.join(MODELS)}")
    if xy.shape[0] != z.size:
        raise SettingsError(f"{xy.shape[0]} shoreline positions but {z.size} heights")
    if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(z))):
        raise SettingsError("shoreline points must have finite x, y and z")
    if threshold is not None and not threshold > 0.0:
        raise SettingsError(f"outlier threshold {threshold} must be a positive distance in metres (inf: keep all)")
    if not (np.isfinite(floor) and floor >= 0.0):
        raise SettingsError(f"threshold floor {floor} must be >= 0")
    if z.size < MIN_SAMPLES:
        raise SettingsError(f"a water surface needs at least {MIN_SAMPLES} shoreline samples to check each other; "
                            f"got {z.size}")
    p = _PARAMS[model]
    need = "at least 1 point" if p == 1 else "at least 3 points not on one line"
    if z.size < p or (p == 3 and not _spread(xy)):
        raise SettingsError(f"the {model} model needs {need}; got {z.size} point(s)"
                            + (" on one line" if z.size >= p else "")
                            + ("; use --model horizontal, or add points off the line" if p == 3 else ""))
    fit = _fit_tin(xy, z, threshold, floor) if model == "tin" else \
        _fit_parametric(xy, z, model, threshold, floor, seed, draws)
    return _check_spread(fit, ids, expected_range)


def _check_spread(fit: WaterFit, ids: Sequence[str] | None, expected_range: float) -> WaterFit:
    """Refuse a fit that leaves most samples out; note samples spread beyond ``expected_range``."""
    res = np.asarray(fit.residuals, np.float64)
    names = [str(i) for i in ids] if ids is not None else [str(k + 1) for k in range(res.size)]
    order = np.argsort(-np.abs(np.nan_to_num(res, nan=np.inf)))
    worst = ", ".join(f"{names[k]} ({res[k]:+.3f} m)" for k in order[:5])
    if 2 * fit.inlier_count < res.size:
        raise SettingsError(f"the shoreline samples disagree: only {fit.inlier_count} of {res.size} lie within "
                            f"{fit.threshold:.3f} m of the {fit.model} fit; the worst: {worst}; check the samples "
                            "(clicked on the waterline? one water surface?)")
    spread = float(np.nanmax(res) - np.nanmin(res)) if res.size else 0.0
    if spread > expected_range:
        note = (f"the samples spread over {spread:.2f} m about the fit, more than the {expected_range:g} m expected "
                f"of one water surface; the worst: {worst}" + (" (left out as outliers)" if not fit.inliers.all()
                                                                   else ""))
        fit = replace(fit, notes=tuple(fit.notes) + (note,))
    return fit


def robust_scale(residuals: NDArray[np.float64], params: int) -> float:
    """1.4826 × the median absolute deviation, with the small-sample factor 1 + 5/(n − p)."""
    r = np.asarray(residuals, dtype=np.float64)
    if r.size == 0:
        return float("nan")
    mad = float(np.median(np.abs(r - np.median(r))))
    return 1.4826 * (1.0 + 5.0 / max(r.size - params, 1)) * mad


def _spread(xy: NDArray[np.float64]) -> bool:
    """True when the points span an area (not all on one line, nor one spot)."""
    if xy.shape[0] < 3:
        return False
    sv = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
    return bool(sv[0] > 0.0 and sv[1] > 1e-9 * sv[0])


def _design(xy: NDArray[np.float64], model: str, centre: NDArray[np.float64]) -> NDArray[np.float64]:
    if model == "horizontal":
        return np.ones((xy.shape[0], 1))
    return np.column_stack([xy - centre, np.ones(xy.shape[0])])


def _candidates(xy: NDArray[np.float64], z: NDArray[np.float64], model: str, centre: NDArray[np.float64],
                seed: int, draws: int) -> NDArray[np.float64]:
    """Model coefficients (K, p) from minimal samples (every one when there are at most ``draws``),
    and the least-squares fit of all the points (so that there is always one)."""
    n = z.size
    rng = np.random.default_rng(seed)
    every = np.linalg.lstsq(_design(xy, model, centre), z, rcond=None)[0][None, :]
    if model == "horizontal":
        return np.vstack([(z if n <= draws else z[rng.choice(n, draws, replace=False)])[:, None], every])
    if math.comb(n, 3) <= draws:
        idx = np.array(list(itertools.combinations(range(n), 3)), dtype=np.intp)
    else:
        idx = rng.integers(0, n, size=(3 * draws, 3))
        idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])][:draws]
    a = _design(xy, model, centre)[idx]                          # (K, 3, 3)
    d = xy[idx] - xy[idx][:, :1]
    area = np.abs(d[:, 1, 0] * d[:, 2, 1] - d[:, 1, 1] * d[:, 2, 0])
    scale = np.ptp(xy, axis=0).max() ** 2
    ok = area > 1e-9 * scale
    return np.vstack([np.linalg.solve(a[ok], z[idx[ok]][..., None])[..., 0], every])


def _fit_parametric(xy: NDArray[np.float64], z: NDArray[np.float64], model: str, threshold: float | None,
                    floor: float, seed: int, draws: int) -> WaterFit:
    p = _PARAMS[model]
    centre = xy.mean(axis=0)
    notes: list[str] = []
    inl = np.ones(z.size, dtype=bool)
    scale = float("nan")
    tau = float("inf") if threshold is None else float(threshold)
    if z.size >= p + 2:
        coef = _candidates(xy, z, model, centre, seed, draws)
        a = _design(xy, model, centre)
        best_med, best_res = np.inf, None
        for lo in range(0, coef.shape[0], 256):                  # least median of squares: the robust scale
            res = z[None, :] - coef[lo:lo + 256] @ a.T
            med = np.median(np.abs(res), axis=1)
            k = int(np.argmin(med))
            if med[k] < best_med:
                best_med, best_res = float(med[k]), res[k]
        scale = robust_scale(best_res, p)
        if threshold is None:
            tau = max(3.0 * scale, floor)
        best = (-1, np.inf)
        for lo in range(0, coef.shape[0], 256):                  # RANSAC: most points within the threshold
            res = np.abs(z[None, :] - coef[lo:lo + 256] @ a.T)
            count = (res <= tau).sum(axis=1)
            cost = (np.minimum(res, tau) ** 2).sum(axis=1)     # MSAC: ties go to the tighter fit
            for k in np.flatnonzero(count == count.max()):
                if (count[k], -cost[k]) > (best[0], -best[1]):
                    best = (int(count[k]), float(cost[k]))
                    inl = res[k] <= tau
        inl = _refine(xy, z, model, inl, tau)
    else:
        notes.append(f"{z.size} point(s): too few to look for outliers (the {model} model needs {p + 2})")
    return _least_squares(xy, z, model, inl, tau, scale, tuple(notes))


def _refine(xy: NDArray[np.float64], z: NDArray[np.float64], model: str, inl: NDArray[np.bool_],
            tau: float) -> NDArray[np.bool_]:
    """Least squares on the inliers, re-classified by the threshold, until the set stops changing."""
    p = _PARAMS[model]
    for _ in range(20):
        centre = xy[inl].mean(axis=0)
        a = _design(xy, model, centre)
        coef = np.linalg.lstsq(a[inl], z[inl], rcond=None)[0]
        new = np.abs(z - a @ coef) <= tau
        if new.sum() < p or (p == 3 and not _spread(xy[new])) or np.array_equal(new, inl):
            break
        inl = new
    return inl


def _least_squares(xy: NDArray[np.float64], z: NDArray[np.float64], model: str, inl: NDArray[np.bool_],
                   tau: float, scale: float, notes: tuple[str, ...]) -> WaterFit:
    """The least-squares fit on the inliers with its covariance; residuals of every point."""
    p = _PARAMS[model]
    m = int(inl.sum())
    centre = xy[inl].mean(axis=0)
    a = _design(xy, model, centre)
    coef = np.linalg.lstsq(a[inl], z[inl], rcond=None)[0]
    res = z - a @ coef
    ssr = float(np.sum(res[inl] ** 2))
    sigma0 = math.sqrt(ssr / (m - p)) if m > p else float("nan")
    cov = sigma0**2 * np.linalg.inv(a[inl].T @ a[inl])
    rmse = math.sqrt(ssr / m)
    if model == "horizontal":
        return WaterFit(model, float(coef[0]), float(math.sqrt(cov[0, 0])), res, inl, rmse, sigma0, tau, scale,
                        centre, notes=notes)
    j = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-centre[0], -centre[1], 1.0]])
    plane = j @ coef
    return WaterFit(model, float(coef[2]), float(math.sqrt(cov[2, 2])), res, inl, rmse, sigma0, tau, scale,
                    centre, plane=plane, plane_cov=j @ cov @ j.T, notes=notes)


# ---------------------------------------------------------------------------------------------- the TIN

def _scipy_spatial():
    """SciPy's spatial module (SciPy is optional: the ``full`` extra)."""
    try:
        import scipy.spatial as spatial
    except ImportError:
        raise SettingsError("the tin model needs SciPy (pip install scipy), "
                            "or use --model horizontal or tilted") from None
    return spatial


def _delaunay(xy: NDArray[np.float64]):
    return _scipy_spatial().Delaunay(xy)


def _fit_tin(xy: NDArray[np.float64], z: NDArray[np.float64], threshold: float | None, floor: float) -> WaterFit:
    """Drop outliers by their leave-one-out residuals, the worst first; the TIN of the rest.

    A TIN passes through every point it keeps, so a point is judged against the others:
    its residual is its height minus a smooth local surface through its nearest
    neighbours, without it (:func:`_local_residuals`). A linear TIN of the others would
    do the same job badly: where its triangles are long (slivers along the hull) its
    interpolation error alone reaches several noise sigmas on a curved surface. Each
    residual is divided by its prediction's noise factor (studentised) before it is
    compared: ``threshold`` and ``scale`` are in those units (metres for a point whose
    neighbours fixed its height exactly), and ``sigma0`` is the points' noise so measured.
    The threshold comes from the MAD of the first round's residuals and stays fixed;
    only the points beyond it in that round are suspects. After each drop the residuals
    are recomputed, so that a neighbour whose residual was only raised by the dropped
    blunder is kept.
    """
    _scipy_spatial()                                             # SciPy present: say so before any work
    inl = np.ones(z.size, dtype=bool)
    notes: list[str] = []
    tau = float("inf") if threshold is None else float(threshold)
    scale = float("nan")
    res, factor = _local_residuals(xy, z, inl)
    if z.size < 5:
        notes.append(f"{z.size} point(s): too few to look for outliers (the tin model needs 5)")
    else:
        scale = robust_scale(res / factor, 3)
        if threshold is None:
            tau = max(3.0 * scale, floor)
        suspect = np.abs(res / factor) > tau
        while suspect.any() and inl.sum() > 3:
            worst = int(np.argmax(np.where(suspect & inl, np.abs(res / factor), -1.0)))
            keep = inl.copy()
            keep[worst] = False
            if not (suspect[worst] and abs(res[worst] / factor[worst]) > tau) or not _spread(xy[keep]):
                break
            inl, suspect[worst] = keep, False
            res, factor = _local_residuals(xy, z, inl)
    idx = np.flatnonzero(inl)
    m = idx.size
    rmse = math.sqrt(float(np.mean(res[idx] ** 2)))
    sigma0 = math.sqrt(float(np.mean((res[idx] / factor[idx]) ** 2)))
    return WaterFit("tin", float(np.mean(z[idx])), sigma0 / math.sqrt(m), res, inl, rmse, sigma0, tau, scale,
                    xy[idx].mean(axis=0), tin=TinSurface(xy[idx].copy(), z[idx].copy()), notes=tuple(notes))


LOCAL_NEIGHBOURS = 12
"""Neighbours of the local quadratic a TIN point is judged against."""


def _local_residuals(xy: NDArray[np.float64], z: NDArray[np.float64],
                     ref: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each point's height minus the local surface of its nearest ``ref`` points other than itself,
    and the factor sqrt(1 + |w|²) by which the prediction's own noise widens that residual.

    The surface is a quadratic through the 12 nearest (a plane with 3 to 7, their mean
    with fewer), by least squares in the neighbours' principal axes scaled to their
    extent. Neighbours strung along a line (clicks along a shore, RTK along a bank: the
    spread across under a quarter of the spread along) fix no curvature across it, so
    they give a curve along the line instead. The prediction is w·z of the neighbours'
    heights: with equal noise σ on every point the residual's sigma is σ·sqrt(1 + |w|²),
    larger where the quadratic extrapolates (on the hull), so residuals are judged
    divided by it.
    """
    idx = np.flatnonzero(ref)
    tree = _scipy_spatial().cKDTree(xy[idx])
    k = min(LOCAL_NEIGHBOURS + 1, idx.size)
    _, near = tree.query(xy, k=k)
    near = idx[np.asarray(near).reshape(xy.shape[0], k)]
    out, factor = np.empty(z.size), np.empty(z.size)
    for i in range(z.size):
        nn = near[i][near[i] != i][:LOCAL_NEIGHBOURS]
        w = _local_weights(xy[nn] - xy[i])
        out[i], factor[i] = z[i] - w @ z[nn], math.sqrt(1.0 + float(w @ w))
    return out, factor


def _local_weights(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weights w of neighbours at offsets ``q`` (K, 2) such that w·z is their local surface at the origin."""
    if q.shape[0] < 3:
        return np.full(q.shape[0], 1.0 / q.shape[0])
    _, sv, vt = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)
    u = q @ vt.T / max(float(np.abs(q).max()), 1e-12)          # principal axes, scaled to about 1
    line = sv[1] < 0.25 * sv[0]
    cols = [np.ones(q.shape[0]), u[:, 0]] if line else [np.ones(q.shape[0]), u[:, 0], u[:, 1]]
    if q.shape[0] >= 8:
        cols += [u[:, 0] ** 2] if line else [u[:, 0] ** 2, u[:, 1] ** 2, u[:, 0] * u[:, 1]]
    return np.linalg.pinv(np.column_stack(cols), rcond=1e-6)[0]


# ---------------------------------------------------------------------------------------------- output

def surface_raster(fit: WaterFit, xy: NDArray[np.float64], like: Raster | None = None, cell: float | None = None,
                   max_cells: int | None = None, crs: str | None = None) -> Raster:
    """The fitted surface over the extent of ``xy`` (the inliers), on ``like``'s grid or at ``cell``.

    With ``like`` (the DSM) the cells are its cells, so the two rasters overlay; NaN
    outside a TIN's hull.
    """
    from .limits import DEFAULT_MAX_CELLS, check_cells

    xmin, ymin = xy.min(axis=0)
    xmax, ymax = xy.max(axis=0)
    if like is not None:
        dx, dy = like.dx, like.dy
        x0 = like.x0 + math.floor((xmin - like.x0) / dx) * dx
        y0 = like.y0 - math.floor((like.y0 - ymax) / dy) * dy
        crs = like.crs if crs is None else crs
    else:
        if cell is None or not (np.isfinite(cell) and cell > 0):
            raise SettingsError("the surface raster needs a cell size (a DSM, or a positive --cell)")
        dx = dy = float(cell)
        x0, y0 = math.floor(xmin / dx) * dx, math.ceil(ymax / dy) * dy
    cols = int(math.floor((xmax - x0) / dx)) + 1
    rows = int(math.floor((y0 - ymin) / dy)) + 1
    check_cells(None, cols, rows, DEFAULT_MAX_CELLS if max_cells is None else max_cells, "water surface raster",
                advice="give a larger --cell")
    grid = Raster(np.zeros((rows, cols)), x0, y0, dx, dy, crs)
    gx, gy = np.meshgrid(grid.x_centres(), grid.y_centres())
    return grid.with_data(fit.height_at(gx, gy))


def _no_nan(value):
    """NaN and inf as None, through dicts and lists (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_no_nan(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value
