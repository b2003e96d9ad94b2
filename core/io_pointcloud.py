"""Point clouds (PLY from COLMAP / Metashape / CloudCompare, XYZ text) and rasterising them."""
from __future__ import annotations

import csv
import os
from typing import Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError
from .limits import DEFAULT_MAX_CELLS, check_cells
from .raster import Raster, group_median

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_header(fh, path: str) -> tuple[str, list[tuple[str, int, list[tuple[str, str]], bool]], int]:
    if fh.readline().strip() != b"ply":
        raise InputError(path, "not a PLY file (first line is not 'ply')")
    fmt, elements = None, []
    while True:
        raw = fh.readline()
        if not raw:
            raise InputError(path, "PLY header has no end_header (truncated)")
        parts = raw.decode("ascii", "replace").split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), [], False))
        elif parts[0] == "property":
            if not elements:
                raise InputError(path, "PLY property before any element")
            name, count, props, has_list = elements[-1]
            if parts[1] == "list":
                elements[-1] = (name, count, props + [(parts[-1], "list")], True)
            else:
                if parts[1] not in _PLY_TYPES:
                    raise InputError(path, f"unknown PLY property type {parts[1]!r}")
                props.append((parts[2], _PLY_TYPES[parts[1]]))
        elif parts[0] == "end_header":
            break
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(path, f"unsupported PLY format {fmt!r}")
    return fmt, elements, fh.tell()


def read_ply(path: str | os.PathLike[str]) -> NDArray[np.float64]:
    """(N, 3) vertex coordinates of a PLY file (ASCII or binary)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "PLY file does not exist")
    with open(path, "rb") as fh:
        fmt, elements, offset = _ply_header(fh, path)
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise InputError(path, "PLY has no vertex element")
        vi = names.index("vertex")
        _, count, props, has_list = elements[vi]
        if count == 0:
            raise InputError(path, "PLY has no vertices (element vertex 0): nothing to read")
        pnames = [p[0] for p in props]
        if not all(a in pnames for a in "xyz"):
            raise InputError(path, "PLY vertices have no x, y, z properties")
        if has_list:
            raise InputError(path, "PLY vertex element has list properties (not supported)")
        if fmt == "ascii":
            for e in elements[:vi]:
                for _ in range(e[1]):
                    fh.readline()
            rows = [fh.readline() for _ in range(count)]
            try:
                table = np.array([[float(v) for v in r.split()[:len(props)]] for r in rows], dtype=np.float64)
            except ValueError:
                raise InputError(path, "PLY vertex list contains a non-numeric value") from None
            if table.shape != (count, len(props)):
                raise InputError(path, f"PLY vertex list is truncated (expected {count} vertices)")
            xyz = table[:, [pnames.index(a) for a in "xyz"]]
        else:
            end = "<" if fmt == "binary_little_endian" else ">"
            skip = 0
            for e in elements[:vi]:
                if e[3]:
                    raise InputError(path, f"PLY element {e[0]!r} before the vertices has list properties")
                skip += e[1] * np.dtype([(p[0], end + p[1]) for p in e[2]]).itemsize
            dtype = np.dtype([(p[0], end + p[1]) for p in props])
            fh.seek(offset + skip)
            buf = fh.read(count * dtype.itemsize)
            if len(buf) < count * dtype.itemsize:
                raise InputError(path, f"PLY is truncated: {len(buf) // dtype.itemsize} of {count} vertices present")
            rec = np.frombuffer(buf, dtype=dtype, count=count)
            xyz = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
    if not np.all(np.isfinite(xyz)):
        raise InputError(path, f"{int((~np.isfinite(xyz).all(axis=1)).sum())} vertices have NaN or inf coordinates")
    return xyz


def iter_xyz(path: str | os.PathLike[str], chunk: int = 1_000_000) -> Iterator[NDArray[np.float64]]:
    """(≤ chunk, 3) blocks of a text file with x y z in the first columns (space, tab, comma or ;)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "point file does not exist")
    with open(path, encoding="utf-8", errors="replace") as fh:
        sample = fh.read(8192)
        fh.seek(0)
        try:
            delim = csv.Sniffer().sniff(sample, delimiters=",; \t").delimiter
        except csv.Error:
            delim = None
        pts: list[list[float]] = []
        seen = 0
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#") or s.startswith("//"):
                continue
            parts = [p for p in (s.split(delim) if delim and delim != " " else s.split()) if p.strip()]
            try:
                pts.append([float(p) for p in parts[:3]])
            except ValueError:
                if not seen and not pts and lineno == 1:
                    continue  # a header line
                raise InputError(path, f"line {lineno}: non-numeric value in {s[:60]!r}") from None
            if len(pts[-1]) < 3:
                raise InputError(path, f"line {lineno}: fewer than 3 columns")
            if len(pts) >= chunk:
                yield _checked(pts, path)
                seen += len(pts)
                pts = []
        if pts:
            yield _checked(pts, path)
        elif not seen:
            raise InputError(path, "no points")


def _checked(pts: list[list[float]], path: str) -> NDArray[np.float64]:
    xyz = np.asarray(pts, dtype=np.float64)
    if not np.all(np.isfinite(xyz)):
        raise InputError(path, "points contain NaN or inf")
    return xyz


def read_xyz(path: str | os.PathLike[str]) -> NDArray[np.float64]:
    """(N, 3) points of a text file with x y z in the first columns (space, tab, comma or ;)."""
    return np.concatenate(list(iter_xyz(path)))


def read_points(path: str | os.PathLike[str]) -> NDArray[np.float64]:
    """PLY or XYZ text, by extension."""
    return read_ply(path) if os.fspath(path).lower().endswith(".ply") else read_xyz(path)


def auto_cell(points: ArrayLike, source: str | os.PathLike[str] | None = None) -> float:
    """A cell size holding about four points: twice the mean spacing over the points' bounding box.

    Refused (:class:`InputError` naming ``source``) when the points do not cover an area:
    all in one spot, or on a line (narrower across than one such cell), where the
    density gives no cell size and the grid would explode.
    """
    xy = np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, :2]
    span = np.ptp(xy, axis=0) if xy.size else np.zeros(2)
    n = xy.shape[0]
    if n >= 3 and span[0] * span[1] > 0:
        cell = float(np.sqrt(span[0] * span[1] / n) * 2.0)
        if _width(xy) >= cell:
            return cell
    where = "in one spot" if not span.any() else "on a line"
    raise InputError(source, f"the {n} points span {span[0]:.6g} x {span[1]:.6g} m and lie {where}: "
                             "no cell size follows from their density; pass one (--cell)")


def _width(xy: NDArray[np.float64]) -> float:
    """Width of the points across their main direction (of a uniform band with the same spread)."""
    spread = np.linalg.eigvalsh(np.cov(xy, rowvar=False))[0]
    return float(np.sqrt(12.0 * max(spread, 0.0)))


def grid_bounds(points: NDArray[np.float64], cell: float) -> tuple[float, float, int, int]:
    """(xmin, ymax, cols, rows): the points' extent snapped to multiples of ``cell``."""
    xmin = np.floor(points[:, 0].min() / cell) * cell
    ymax = np.ceil(points[:, 1].max() / cell) * cell
    if ymax == points[:, 1].max():
        ymax += cell
    return xmin, ymax, _count(points[:, 0].max() - xmin, cell), _count(ymax - points[:, 1].min(), cell)


def _count(extent: float, cell: float) -> int:
    """Cells of size ``cell`` needed from 0 to ``extent`` inclusive (capped, never overflowing)."""
    return int(min(np.floor(extent / cell), 1e18)) + 1


def rasterise_median(points: ArrayLike, cell: float, bounds: tuple[float, float, int, int] | None = None,
                     crs: str | None = None, min_count: int = 1, max_cells: int = DEFAULT_MAX_CELLS,
                     source: str | os.PathLike[str] | None = None) -> Raster:
    """Grid points into cells of ``cell`` metres, each cell the median of its points' z.

    ``bounds`` = (xmin, ymax, cols, rows); by default the points' extent snapped to
    multiples of ``cell``. Cells with fewer than ``min_count`` points are nodata.
    A grid of more than ``max_cells`` cells is refused before it is allocated, with an
    :class:`InputError` naming ``source`` (the points' file).
    Vectorised: one sort, no loop over cells.
    """
    if not (cell > 0 and np.isfinite(cell)):
        raise InputError(source, f"cell size {cell} is not a positive number")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] == 0:
        raise InputError(source, "no finite points to rasterise")
    xmin, ymax, cols, rows = grid_bounds(p, cell) if bounds is None else bounds
    check_cells(source, cols, rows, max_cells, f"the grid at cell size {cell:g} m",
                advice="pass a larger cell size (--cell)")
    c = np.floor((p[:, 0] - xmin) / cell).astype(np.int64)
    r = np.floor((ymax - p[:, 1]) / cell).astype(np.int64)
    ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
    cells, med, counts = group_median(r[ok] * cols + c[ok], p[ok, 2])
    out = np.full(rows * cols, np.nan)
    keep = counts >= min_count
    out[cells[keep]] = med[keep]
    return Raster(out.reshape(rows, cols), xmin, ymax, cell, cell, crs=crs)
