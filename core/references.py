"""Reference point clouds in chunks: LAS/LAZ (laspy) and XYZ text streamed, PLY read at once."""
from __future__ import annotations

import os
from typing import Iterator

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .io_pointcloud import iter_xyz, read_points

CHUNK = 2_000_000


def iter_cloud(path: str, chunk: int = CHUNK, origin: NDArray[np.float64] | None = None) -> Iterator[NDArray[np.float64]]:
    """(N, 3) float64 chunks of the cloud's points (``origin`` subtracted)."""
    if not os.path.isfile(path):
        raise InputError(path, "reference point cloud does not exist")
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    if path.lower().endswith((".las", ".laz")):
        try:
            import laspy
        except ImportError:
            raise InputError(path, "reading LAS/LAZ needs laspy (pip install laspy lazrs)") from None
        try:
            with laspy.open(path) as reader:
                for pts in reader.chunk_iterator(chunk):
                    yield np.column_stack([np.asarray(pts.x), np.asarray(pts.y), np.asarray(pts.z)]) - o
        except (laspy.errors.LaspyException, OSError, ValueError) as exc:
            raise InputError(path, f"LAS/LAZ cannot be read ({exc})") from None
        return
    if path.lower().endswith(".ply"):
        pts = read_points(path) - o          # binary PLY: one array read (24 bytes a point)
        for s in range(0, len(pts), chunk):
            yield pts[s:s + chunk]
        return
    for pts in iter_xyz(path, chunk):        # text: streamed
        yield pts - o
