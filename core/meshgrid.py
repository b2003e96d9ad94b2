"""A raster as a grid mesh: vertices at cell centres, quads between four valid cells."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .raster import Raster

MAX_VERTICES = 2_000_000


@dataclass(frozen=True)
class GridMesh:
    vertices: NDArray[np.float64]   # (N, 3) in the raster's frame
    quads: NDArray[np.int32]        # (M, 4), counter-clockwise seen from above (normals up)
    stride: int


def auto_stride(raster: Raster, max_vertices: int = MAX_VERTICES) -> int:
    """The smallest decimation keeping the valid cells under ``max_vertices``."""
    n = int(raster.valid.sum())
    return max(1, int(np.ceil(np.sqrt(n / max_vertices)))) if n > max_vertices else 1


def raster_mesh(raster: Raster, stride: int = 1) -> GridMesh:
    """Every ``stride``-th cell as a vertex (nodata cells dropped), quads where all four corners exist."""
    data = raster.data[::stride, ::stride]
    xs = raster.x_centres()[::stride]
    ys = raster.y_centres()[::stride]
    valid = np.isfinite(data)
    index = np.full(data.shape, -1, dtype=np.int64)
    index[valid] = np.arange(int(valid.sum()))
    gx, gy = np.meshgrid(xs, ys)
    verts = np.column_stack([gx[valid], gy[valid], data[valid]])
    a, b = index[:-1, :-1], index[:-1, 1:]      # row r (north), columns c, c+1
    c, d = index[1:, 1:], index[1:, :-1]        # row r+1 (south)
    ok = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    # Seen from above (x east, y north): south-west, south-east, north-east, north-west.
    quads = np.column_stack([d[ok], c[ok], b[ok], a[ok]]).astype(np.int32)
    return GridMesh(verts, quads, stride)
