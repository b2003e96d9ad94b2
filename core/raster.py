"""North-up DSM rasters: one :class:`Raster` type, sampled bilinearly between cell centres.

Georeference is stored *pixel-is-area*: (x0, y0) is the outer top-left corner of the
top-left cell, cells are dx wide and dy tall (rows run south). A value belongs to the
centre of its cell. Readers of pixel-is-point files (GeoTIFF RasterPixelIsPoint, ESRI
``xllcenter``) shift by half a cell on the way in, so every raster here agrees.
"""
from __future__ import annotations

import hashlib
import sys
from dataclasses import InitVar, dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import SettingsError


def as_heights(data: ArrayLike) -> NDArray:
    """``data`` as a raster's heights: float32 and float64 arrays as they are, anything else as float64."""
    a = np.asarray(data)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


@dataclass(frozen=True)
class Raster:
    """Heights (rows, cols) with NaN where there is no data, and a north-up georeference.

    The heights are float64, or float32 where they are given so (:func:`as_heights`): a survey's DSM as its
    files hold it (a DSM of this package is written in float32), in half the memory. Every computation
    on them is in float64 (:func:`bilinear` samples in float64); only what is stored keeps the type."""

    data: NDArray[np.float64]
    x0: float
    y0: float
    dx: float
    dy: float
    crs: str | None = None
    nodata: float | None = None  # the value used for NaN cells when written to a file
    source: str | None = field(default=None, compare=False, repr=False)   # the file it was read from
    notes: tuple[str, ...] = field(default=(), compare=False, repr=False)  # what its reader noticed in the file
    #: False: the array given is the raster's own from now on (nobody else writes to it): not copied.
    copy: InitVar[bool] = True

    def __post_init__(self, copy: bool = True) -> None:
        data = as_heights(self.data)
        if data.ndim != 2 or data.size == 0:
            raise SettingsError(f"raster must be a non-empty 2-D array, got shape {data.shape}")
        if not (self.dx > 0 and self.dy > 0 and np.isfinite(self.dx) and np.isfinite(self.dy)):
            raise SettingsError(f"raster cell size ({self.dx}, {self.dy}) must be positive")
        if not (np.isfinite(self.x0) and np.isfinite(self.y0)):
            raise SettingsError("raster origin is not finite")
        if copy or data is not self.data or not data.flags.writeable or not data.flags.c_contiguous:
            data = data.copy()
        for rows in row_bands(data):            # (by bands: no grid-sized masks on a survey's DSM)
            v = data[rows]
            v[~np.isfinite(v)] = np.nan
            if self.nodata is not None:
                v[v == self.nodata] = np.nan
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "notes", tuple(self.notes))
        for name in ("x0", "y0", "dx", "dy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the outer cell edges."""
        rows, cols = self.shape
        return self.x0, self.x0 + cols * self.dx, self.y0 - rows * self.dy, self.y0

    @property
    def cell(self) -> float:
        """Mean cell size."""
        return 0.5 * (self.dx + self.dy)

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.data)

    def valid_cells(self) -> int:
        """How many cells hold a height (counted by bands of rows: no grid-sized mask)."""
        return finite_count(self.data)

    def x_centres(self) -> NDArray[np.float64]:
        return self.x0 + (np.arange(self.shape[1]) + 0.5) * self.dx

    def y_centres(self) -> NDArray[np.float64]:
        return self.y0 - (np.arange(self.shape[0]) + 0.5) * self.dy

    def colrow(self, x: ArrayLike, y: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Fractional (col, row) with integers at cell centres."""
        return ((np.asarray(x, np.float64) - self.x0) / self.dx - 0.5,
                (self.y0 - np.asarray(y, np.float64)) / self.dy - 0.5)

    def xy(self, col: ArrayLike, row: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World (x, y) of fractional (col, row)."""
        return (self.x0 + (np.asarray(col, np.float64) + 0.5) * self.dx,
                self.y0 - (np.asarray(row, np.float64) + 0.5) * self.dy)

    def contains(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.bool_]:
        xmin, xmax, ymin, ymax = self.extent
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)

    def sample(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Bilinear heights at (x, y); NaN outside the extent or next to a nodata cell.

        Within the outer half cell the edge values are held (clamped).
        """
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        col, row = self.colrow(x, y)
        return bilinear(self.data, col, row, inside=self.contains(x, y))

    def digest(self) -> str:
        """A digest of the values and the georeference: what a resumed step compares."""
        h = hashlib.sha256()
        for rows in row_bands(self.data):       # the float64 values, a band at a time (no copy of the grid)
            h.update(memoryview(np.ascontiguousarray(self.data[rows], dtype=np.float64)).cast("B"))
        h.update(np.array([self.x0, self.y0, self.dx, self.dy], dtype=np.float64).tobytes())
        return h.hexdigest()[:32]

    def sample_at(self, other: "Raster") -> NDArray[np.float64]:
        """This raster sampled (bilinear) at ``other``'s cell centres: an array of ``other``'s shape.

        By bands of rows (about 260 000 cells each): the temporaries stay small on any grid."""
        xs, ys = other.x_centres(), other.y_centres()
        out = np.empty(other.shape)
        for rows in row_bands(out, 1 << 18):
            gx, gy = np.meshgrid(xs, ys[rows])
            out[rows] = self.sample(gx, gy)
        return out

    def sample_nearest(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """Height of the cell containing (x, y); NaN outside."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        rows, cols = self.shape
        c = np.clip(np.floor((x - self.x0) / self.dx), 0, cols - 1)
        r = np.clip(np.floor((self.y0 - y) / self.dy), 0, rows - 1)
        out = self.data[np.nan_to_num(r).astype(np.intp), np.nan_to_num(c).astype(np.intp)]
        return np.where(self.contains(x, y), out, np.nan)

    def shifted(self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> "Raster":
        """The same raster moved by (dx, dy, dz): e.g. into or out of a block's local frame."""
        return replace(self, data=np.add(self.data, dz, dtype=np.float64), x0=self.x0 + dx, y0=self.y0 + dy,
                       copy=False)          # (float64: a float32 raster's heights shifted without rounding)

    def with_data(self, data: ArrayLike, copy: bool = True) -> "Raster":
        """Other values on the same grid (a derived raster: it no longer comes from the file, nor its notes).

        ``copy=False``: ``data`` (float64, or float32: kept so) becomes the raster's own, not copied (a
        grid-sized array less on a survey's DSM); the caller must not write to it afterwards."""
        data = as_heights(data)
        if data.shape != self.shape:
            raise SettingsError(f"new raster data has shape {data.shape}, expected {self.shape}")
        return replace(self, data=data, source=None, notes=(), copy=copy)

    @classmethod
    def empty(cls, xmin: float, ymax: float, cols: int, rows: int, cell: float, crs: str | None = None) -> "Raster":
        return cls(np.full((rows, cols), np.nan), xmin, ymax, cell, cell, crs, copy=False)


#: Cells of a band of rows in the grid-wide passes below (8 MB of float64): their temporaries stay small.
BAND_CELLS = 1 << 20


def row_bands(data: NDArray, cells: int | None = None) -> list[slice]:
    """Slices of whole rows of ``data`` (2-D), about ``cells`` (default :data:`BAND_CELLS`) cells each (one
    row at least)."""
    step = max(1, (BAND_CELLS if cells is None else cells) // max(1, data.shape[1] if data.ndim > 1 else 1))
    return [slice(r, r + step) for r in range(0, data.shape[0], step)]


def finite_count(data: NDArray[np.float64]) -> int:
    """How many values of a 2-D array are finite, by bands of rows."""
    return sum(int(np.count_nonzero(np.isfinite(data[rows]))) for rows in row_bands(data))


def bilinear(data: NDArray[np.float64], col: NDArray[np.float64], row: NDArray[np.float64],
             inside: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """Bilinear interpolation of ``data`` at fractional (col, row), clamped at the edges.

    NaN where ``inside`` is False, where the coordinates are NaN, or where one of the
    four neighbours is NaN.
    """
    rows, cols = data.shape
    finite = np.isfinite(col) & np.isfinite(row)
    c = np.clip(np.where(finite, col, 0.0), 0.0, cols - 1.0)
    r = np.clip(np.where(finite, row, 0.0), 0.0, rows - 1.0)
    c0 = np.minimum(c.astype(np.intp), max(cols - 2, 0))
    r0 = np.minimum(r.astype(np.intp), max(rows - 2, 0))
    fc, fr = c - c0, r - r0
    flat = data.reshape(-1)
    i00 = r0 * cols + c0
    step_c = 1 if cols > 1 else 0
    step_r = cols if rows > 1 else 0
    # (in float64 whatever the grid's type: float32 heights are sampled as the same values in float64 would be)
    v00 = flat.take(i00).astype(np.float64, copy=False)
    v01 = flat.take(i00 + step_c).astype(np.float64, copy=False)
    v10 = flat.take(i00 + step_r).astype(np.float64, copy=False)
    v11 = flat.take(i00 + step_r + step_c).astype(np.float64, copy=False)
    top = v00 + (v01 - v00) * fc
    bottom = v10 + (v11 - v10) * fc
    out = top + (bottom - top) * fr
    keep = finite if inside is None else finite & inside
    return np.where(keep, out, np.nan)


def group_median(idx: NDArray[np.int64], z: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
    """Median of ``z`` per distinct ``idx`` (one sort, no loop): (distinct idx, medians, counts)."""
    if idx.size == 0:
        return idx, np.zeros(0), np.zeros(0, dtype=np.int64)
    order = np.lexsort((z, idx))
    idx, z = idx[order], z[order]
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    counts = np.diff(np.r_[starts, idx.size])
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    return idx[starts], 0.5 * (z[lo] + z[hi]), counts


def grow_into(data: NDArray[np.float64], todo: NDArray[np.bool_], rounds: int | None = None) -> None:
    """Fill the ``todo`` cells in place, ring by ring, with the mean of their valid 3×3 neighbours."""
    todo = todo & ~np.isfinite(data)
    if todo.any() and np.array_equal(todo, ~np.isfinite(data)):
        _grow_rings(data, rounds)
    else:
        grow_by_rounds(data, todo, rounds)


def grow_by_rounds(data: NDArray[np.float64], todo: NDArray[np.bool_], rounds: int | None = None) -> None:
    """:func:`grow_into` by its definition: every round, each ``todo`` cell next to a valid one gets their
    mean (two filters of the whole grid a round; nodata cells outside ``todo`` stay and block the fill)."""
    todo = todo & ~np.isfinite(data)
    kernel = np.ones((3, 3), np.float64)
    k = 0
    while todo.any() and (rounds is None or k < rounds):
        valid = np.isfinite(data)
        total = np.where(valid, data, 0.0)
        cv2.filter2D(total, -1, kernel, dst=total, borderType=cv2.BORDER_CONSTANT)        # (in place)
        # The counts (at most 9) are exact in float32; the division upcasts them exactly.
        count = cv2.filter2D(valid.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
        ready = todo & (count > 0)
        if not ready.any():
            break
        data[ready] = total[ready] / count[ready]
        todo &= ~ready
        k += 1


def key_halves(keys: NDArray[np.uint64]) -> tuple[NDArray[np.uint32], NDArray[np.uint32]]:
    """(high, low) 32-bit halves of 64-bit keys, as views (no copy)."""
    words = keys.view(np.uint32).reshape(-1, 2)
    high = 1 if sys.byteorder == "little" else 0
    return words[:, high], words[:, 1 - high]


#: The ring fill takes its cells from the distances a group of rings at a time, about this many cells a group.
RING_GROUP_CELLS = 1 << 20
#: The 8 neighbours of a cell, as (row, column) steps.
_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _grow_rings(data: NDArray[np.float64], rounds: int | None) -> None:
    """:func:`grow_into` where every nodata cell is to be filled: the round that fills a cell is its
    chessboard distance to the valid cells (one distance transform), and each ring is filled from the
    rings before it, touching only its own cells (the loop filters the whole grid once a round)."""
    if finite_count(data) in (0, data.size):    # nothing to fill from, or nothing to fill
        return
    if data.size >= 1 << 32:                    # (cells are numbered in 32 bits below)
        grow_by_rounds(data, ~np.isfinite(data), rounds)
        return
    h, w = data.shape
    dist = chessboard_distance(data, rounds).ravel()
    # The cells to fill (distance 1 up to ``rounds``; the valid ones are at 0), ring by ring, each ring's
    # cells in order: taken from the distances a group of rings at a time (about RING_GROUP_CELLS cells a
    # group, as sorted keys: the ring in the high half, the cell in the low), a slice of the grid at a
    # time. No grid-sized array beside the distances, and no array of every cell to fill at once.
    top = np.inf if rounds is None else float(rounds)
    step = 1 << 20
    slices = range(0, dist.size, step)
    per_ring = np.zeros(1, np.int64)
    for a in slices:
        d = dist[a:a + step]
        n = np.bincount(d[(d >= 1) & (d <= top)].astype(np.intp))
        if n.size > per_ring.size:
            n[:per_ring.size] += per_ring
            per_ring = n
        else:
            per_ring[:n.size] += n
    if not per_ring.sum():
        return
    # The cells themselves, not a padded copy of the grid: neighbours off the grid are taken as nodata.
    work = data if data.flags.c_contiguous else np.ascontiguousarray(data)
    flat = work.reshape(-1)
    dr = np.array([d[0] for d in _NEIGHBOURS])
    dc = np.array([d[1] for d in _NEIGHBOURS])
    cum = np.cumsum(per_ring)
    first = 1
    while first < per_ring.size:
        # Rings first .. last - 1: as many as hold about RING_GROUP_CELLS cells (one ring at least).
        last = max(first + 1, int(np.searchsorted(cum, cum[first - 1] + RING_GROUP_CELLS, side="right")))
        last = min(last, per_ring.size)
        parts = []
        for a in slices:
            d = dist[a:a + step]
            sel = np.flatnonzero((d >= first) & (d < last))
            key = d[sel].astype(np.uint64)
            key <<= np.uint64(32)
            key |= (sel + a).astype(np.uint64)
            parts.append(key)
        keys = np.concatenate(parts)
        del parts
        if not keys.size:
            first = last
            continue
        keys.sort()
        ring, cells = key_halves(keys)
        cuts = np.flatnonzero(np.r_[True, ring[1:] != ring[:-1], True])
        for a, b in zip(cuts[:-1], cuts[1:]):
            # A ring's values from the rings before it only (all computed, then written), by chunks of cells.
            vals = np.empty(b - a)
            for c0 in range(a, b, 1 << 16):
                at = cells[c0:min(b, c0 + (1 << 16))].astype(np.int64)
                r, c = at // w, at % w
                rr, cc = r[:, None] + dr[None, :], c[:, None] + dc[None, :]
                inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                near = np.where(inside, flat[np.where(inside, rr * w + cc, 0)].astype(np.float64), np.nan)
                ok = np.isfinite(near)
                vals[c0 - a:c0 - a + len(at)] = np.where(ok, near, 0.0).sum(axis=1) / ok.sum(axis=1)
            flat[cells[a:b].astype(np.int64)] = vals
        first = last
    if work is not data:
        data[...] = work


def chessboard_distance(data: NDArray[np.float64], limit: int | None = None) -> NDArray:
    """Each cell's chessboard distance to the nearest finite cell of ``data`` (0 on them), as
    ``cv2.distanceTransform(..., DIST_C, 3)`` gives it on the whole grid (float32); with ``limit``, the
    distances past it come out as ``limit + 1`` (uint16).

    With a ``limit``, by tiles, each read with a margin of ``limit`` cells: a distance up to the limit is
    found inside the margin, so it is exact, in the memory of a tile (OpenCV's transform holds an int32
    copy of its input beside the float32 result: on a survey's DSM that is a grid's worth more)."""
    h, w = data.shape
    if limit is None or limit + 1 >= np.iinfo(np.uint16).max:
        return cv2.distanceTransform((~np.isfinite(data)).view(np.uint8), cv2.DIST_C, 3)
    limit = max(0, int(limit))
    out = np.empty((h, w), np.uint16)
    tile = max(1024, limit)                     # (with margins of ``limit``: a window of at most (3 tile)² cells)
    for r0 in range(0, h, tile):
        for c0 in range(0, w, tile):
            r1, c1 = min(h, r0 + tile), min(w, c0 + tile)
            a0, b0, a1, b1 = max(0, r0 - limit), max(0, c0 - limit), min(h, r1 + limit), min(w, c1 + limit)
            hole = np.isfinite(data[a0:a1, b0:b1])
            np.logical_not(hole, out=hole)
            d = cv2.distanceTransform(hole.view(np.uint8), cv2.DIST_C, 3)
            del hole
            d = d[r0 - a0:r1 - a0, c0 - b0:c1 - b0]
            np.minimum(d, limit + 1, out=d)
            out[r0:r1, c0:c1] = d
            del d
    return out


def extended(raster: Raster, cells: int, in_place: bool = False) -> Raster:
    """The raster grown outwards by up to ``cells`` cells (edge values carried out, holes closed).

    For the photo warp only: rays near the edge of the matched area, and refracted rays
    that pass under its edge, then still meet a plausible surface instead of leaving a
    band of unmoved pixels that would bias the next DSM. ``in_place``: ``raster``'s own cells are
    filled (for a caller that lets go of it; no second grid).
    """
    data = raster.data if in_place else raster.data.copy()
    _grow_rings(data, cells)                    # every nodata cell to fill: ring by ring (grow_into's way)
    return raster.with_data(data, copy=False)


def nan_range(data: NDArray[np.float64]) -> tuple[float, float]:
    """(lowest, highest) finite value of an array (NaN, NaN when none), without a copy of it."""
    flat = data.reshape(-1)
    if not flat.size:
        return np.nan, np.nan
    return float(np.fmin.reduce(flat)), float(np.fmax.reduce(flat))


def nan_percentiles(data: NDArray[np.float64], q: tuple[float, float], bins: int = 1 << 16) -> tuple[float, float]:
    """Two percentiles of the finite values of a 2-D grid, as ``np.nanpercentile`` (linear) gives them (to about
    1e-13), without a copy of the grid.

    A histogram of the heights by bands of rows finds the bin of each order statistic needed; one second
    pass takes the few heights of those bins, which are sorted."""
    lo, hi = nan_range(data)
    if not lo < hi:                                     # one height (or none)
        return lo, lo
    counts = np.zeros(bins, np.int64)
    for rows in row_bands(data):
        v = data[rows].astype(np.float64, copy=False)              # (a float32 grid binned as float64)
        counts += np.histogram(v[np.isfinite(v)], bins=bins, range=(lo, hi))[0]
    cum = np.cumsum(counts)
    pos = [(int(cum[-1]) - 1) * p / 100.0 for p in q]
    ranks = sorted({k for x in pos for k in (int(np.floor(x)), int(np.ceil(x)))})
    wanted = {k: int(np.searchsorted(cum, k, side="right")) for k in ranks}      # the bin of each rank (0-based)
    # The heights of those bins only (np.histogram's bins are half-open but the last, which holds its upper
    # edge; it places a height by these very edges), sorted: a few bins' worth, not the grid between them.
    edges = np.linspace(lo, hi, bins + 1)
    chosen = sorted(set(wanted.values()))
    found: dict[int, list] = {b: [] for b in chosen}
    for rows in row_bands(data):
        v = data[rows].astype(np.float64, copy=False)
        for b in chosen:
            upper = (v <= edges[b + 1]) if b == bins - 1 else (v < edges[b + 1])
            found[b].append(v[(v >= edges[b]) & upper])
    value = {}
    for b in chosen:
        heights = np.sort(np.concatenate(found[b]))
        start = int(cum[b - 1]) if b else 0                # heights in the bins below
        for k in ranks:
            if wanted[k] == b:
                value[k] = float(heights[k - start])
    out = []
    for x in pos:
        a, b = value[int(np.floor(x))], value[int(np.ceil(x))]
        out.append(a + (b - a) * (x - np.floor(x)))
    return out[0], out[1]
