"""GeoTIFF DSMs through tifffile: float32 / float64 / int16, nodata, EPSG.

Read: ModelPixelScale + ModelTiepoint or ModelTransformation (north-up only),
GDAL_NODATA, the EPSG code from ProjectedCSTypeGeoKey / GeographicTypeGeoKey, and
RasterPixelIsArea / RasterPixelIsPoint (a point raster is shifted by half a cell
so that :class:`~bathywarp.core.raster.Raster` is always pixel-is-area).
Write: pixel-is-area, ModelPixelScale + ModelTiepoint, GDAL_NODATA, EPSG GeoKeys,
atomically (a temporary file renamed over the target).
"""
from __future__ import annotations

import os
import re

import numpy as np
import tifffile

from .atomic import atomic_path
from .errors import InputError, SettingsError
from .limits import DEFAULT_MAX_CELLS, check_cells
from .raster import Raster

_TAG_SCALE, _TAG_TIEPOINT, _TAG_TRANSFORM, _TAG_GEOKEYS, _TAG_NODATA = 33550, 33922, 34264, 34735, 42113
_KEY_MODEL, _KEY_RASTER, _KEY_GEOGRAPHIC, _KEY_PROJECTED, _KEY_VERTICAL = 1024, 1025, 2048, 3072, 4096
_PIXEL_IS_AREA, _PIXEL_IS_POINT = 1, 2
_DTYPES = {"float32": np.float32, "float64": np.float64, "int16": np.int16}


def _geokeys(tags: dict) -> dict[int, int]:
    """Short-valued GeoKeys from the GeoKeyDirectoryTag."""
    raw = tags.get(_TAG_GEOKEYS)
    if raw is None:
        return {}
    vals = [int(v) for v in raw]
    keys = {}
    for i in range(vals[3]):
        key, loc, _count, value = vals[4 + 4 * i: 8 + 4 * i]
        if loc == 0:
            keys[key] = value
    return keys


def epsg_of(crs: str | None) -> int | None:
    """EPSG code of a CRS string like ``EPSG:32634``; None otherwise."""
    if not crs:
        return None
    m = re.fullmatch(r"\s*EPSG:(\d+)\s*", crs, flags=re.IGNORECASE)
    return int(m.group(1)) if m else None


def read_geotiff(path: str | os.PathLike[str], max_cells: int = DEFAULT_MAX_CELLS) -> Raster:
    """Read band 1 of a GeoTIFF as a :class:`Raster`; raise naming the file on any problem.

    The size declared in the header is checked against ``max_cells`` before anything
    is decoded; of a multi-band file only band 1 is kept, read strip by strip.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "GeoTIFF does not exist")
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            tags = {t.code: t.value for t in page.tags.values()}
            data = _band1(path, page, max_cells)
    except InputError:
        raise
    except Exception as exc:  # tifffile raises many types on damaged files
        raise InputError(path, f"not a readable TIFF (truncated or damaged: {exc})") from None
    if data.dtype.kind not in "fiu":
        raise InputError(path, f"unsupported sample type {data.dtype}")
    keys = _geokeys(tags)
    raster_type = keys.get(_KEY_RASTER, _PIXEL_IS_AREA)
    rows, cols = data.shape
    if _TAG_TRANSFORM in tags:
        m = np.asarray(tags[_TAG_TRANSFORM], dtype=np.float64).reshape(4, 4)
        if abs(m[0, 1]) > 1e-12 * abs(m[0, 0]) or abs(m[1, 0]) > 1e-12 * abs(m[1, 1]):
            raise InputError(path, "rotated georeference (ModelTransformation with rotation) is not supported")
        dx, dy, x0, y0 = m[0, 0], -m[1, 1], m[0, 3], m[1, 3]
    elif _TAG_SCALE in tags and _TAG_TIEPOINT in tags:
        sx, sy = (float(v) for v in list(tags[_TAG_SCALE])[:2])
        tp = [float(v) for v in tags[_TAG_TIEPOINT]]
        if len(tp) < 6:
            raise InputError(path, "ModelTiepoint has fewer than 6 values")
        if len(tp) > 6:
            raise InputError(path, "several tie points (a warped raster) are not supported")
        i, j, x, y = tp[0], tp[1], tp[3], tp[4]
        dx, dy = sx, sy
        x0, y0 = x - i * sx, y + j * sy
    else:
        raise InputError(path, "TIFF is not georeferenced (no ModelPixelScale+ModelTiepoint or ModelTransformation)")
    if raster_type == _PIXEL_IS_POINT:
        x0, y0 = x0 - 0.5 * dx, y0 + 0.5 * dy
    if dx <= 0:
        raise InputError(path, f"pixel width {dx} is not positive")
    if dy < 0:  # south-up raster: flip to north-up
        data, dy, y0 = data[::-1], -dy, y0 - rows * (-dy)
    if dy == 0:
        raise InputError(path, "pixel height is zero")
    nodata = None
    if _TAG_NODATA in tags:
        text = str(tags[_TAG_NODATA]).strip().strip("\x00")
        try:
            nodata = float(text)
        except ValueError:
            raise InputError(path, f"GDAL_NODATA {text!r} is not a number") from None
    values = data.astype(np.float64)
    if nodata is not None and np.isfinite(nodata):
        values[values == nodata] = np.nan
    elif data.dtype.kind == "f" and np.isinf(values).any():
        raise InputError(path, f"{int(np.isinf(values).sum())} cells are infinite and no nodata value is declared")
    code = keys.get(_KEY_PROJECTED) or keys.get(_KEY_GEOGRAPHIC)
    crs = f"EPSG:{code}" if code and code != 32767 else None
    if not np.isfinite(values).any():
        raise InputError(path, "raster has no valid cell (all nodata)")
    return Raster(values, x0, y0, dx, dy, crs=crs, nodata=nodata)


def _band1(path: str, page: tifffile.TiffPage, max_cells: int) -> np.ndarray:
    """Band 1 of ``page`` as a (rows, cols) array, refused before decoding when over ``max_cells``."""
    separate, depth, rows, cols, contig = page.shaped
    check_cells(path, cols, rows, max_cells, "raster")
    if depth != 1:
        raise InputError(path, f"expected a single-band raster, got shape {page.shape}")
    if separate * contig == 1:
        return page.asarray().reshape(rows, cols)
    chunk = page.chunks
    check_cells(path, chunk[1] if len(chunk) > 1 else cols, chunk[0], max_cells, "one strip or tile",
                bands=contig)
    out = np.empty((rows, cols), dtype=page.dtype)

    def keep_band1(decoded: tuple) -> None:
        segment, (s, _d, y, x, _c), shape = decoded
        if s == 0:
            out[y:y + shape[1], x:x + shape[2]] = (page.nodata if segment is None
                                                    else segment[0, :rows - y, :cols - x, 0])

    for _ in page.segments(func=keep_band1, sort=True):
        pass
    return out


def write_geotiff(raster: Raster, path: str | os.PathLike[str], dtype: str = "float32",
                  nodata: float | None = None) -> None:
    """Write ``raster`` as a pixel-is-area GeoTIFF, atomically."""
    path = os.fspath(path)
    if dtype not in _DTYPES:
        raise SettingsError(f"GeoTIFF sample type must be one of {sorted(_DTYPES)}, got {dtype!r}")
    np_type = _DTYPES[dtype]
    if nodata is None:
        nodata = raster.nodata if raster.nodata is not None else (-32768.0 if dtype == "int16" else -9999.0)
    values = np.where(np.isfinite(raster.data), raster.data, nodata)
    if dtype == "int16":
        values = np.clip(np.rint(values), -32768, 32767)
    out = values.astype(np_type)
    keys = [1, 1, 0, 0]
    entries = [(_KEY_RASTER, _PIXEL_IS_AREA)]
    code = epsg_of(raster.crs)
    if code is not None:
        geographic = 4000 <= code < 5000
        entries.insert(0, (_KEY_MODEL, 2 if geographic else 1))
        entries.append((_KEY_GEOGRAPHIC if geographic else _KEY_PROJECTED, code))
    for key, value in sorted(entries):
        keys += [key, 0, 1, value]
    keys[3] = len(entries)
    extratags = [
        (_TAG_SCALE, "d", 3, (raster.dx, raster.dy, 0.0), True),
        (_TAG_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, raster.x0, raster.y0, 0.0), True),
        (_TAG_GEOKEYS, "H", len(keys), tuple(keys), True),
        (_TAG_NODATA, "s", 0, repr(float(nodata)) if dtype != "int16" else str(int(nodata)), True),
    ]
    with atomic_path(path, ".tif") as tmp:
        tifffile.imwrite(tmp, out, extratags=extratags, compression="zlib" if out.size > 4096 else None,
                         metadata=None)
