"""A DSM's height envelope: the lowest and highest height of each block of its cells.

The matcher's search for a pair of photos need only span the heights of the ground that pair sees: the
envelope of the last DSM over the pair's footprint, with margins, and as deep as the block's search
wherever that footprint reaches under the water (:meth:`HeightEnvelope.widened`). A coarse grid (a block of :data:`ENVELOPE_CELLS` cells a
side per value), made by bands of rows: no copy of the DSM.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .raster import Raster

ENVELOPE_CELLS = 32


@dataclass(frozen=True)
class HeightEnvelope:
    """Lowest and highest height per block of cells (NaN where a block has no valid cell)."""

    x0: float                       # west edge of the first block column
    y0: float                       # north edge of the first block row
    dx: float                       # a block's size east (m)
    dy: float                       # a block's size south (m)
    low: NDArray[np.float64]        # (block rows, block columns)
    high: NDArray[np.float64]

    @classmethod
    def of(cls, raster: Raster, cells: int = ENVELOPE_CELLS) -> "HeightEnvelope":
        """The envelope of ``raster`` by blocks of ``cells`` × ``cells`` cells (the last row and column of
        blocks as large as the grid leaves them)."""
        data = raster.data
        h, w = data.shape
        starts = np.arange(0, w, cells)
        low = np.full((-(-h // cells), len(starts)), np.nan)
        high = low.copy()
        with np.errstate(invalid="ignore"):
            for b, r in enumerate(range(0, h, cells)):
                band = data[r:r + cells]                            # (a view)
                # fmin / fmax skip NaN: a block is NaN only when all its cells are.
                low[b] = np.fmin.reduce(np.fmin.reduceat(band, starts, axis=1), axis=0)
                high[b] = np.fmax.reduce(np.fmax.reduceat(band, starts, axis=1), axis=0)
        return cls(float(raster.x0), float(raster.y0), cells * float(raster.dx), cells * float(raster.dy), low, high)

    def centres(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The blocks' centres (x, y), each of the envelope's shape."""
        rows, cols = self.low.shape
        return np.meshgrid(self.x0 + (np.arange(cols) + 0.5) * self.dx, self.y0 - (np.arange(rows) + 0.5) * self.dy)

    def widened(self, level: float | NDArray[np.float64], margin: float) -> "HeightEnvelope":
        """The envelope widened by ``margin`` (m) at both ends, and open below (−∞) at every block whose
        lowest height lies under ``level`` (the water's height, a number or one per block; NaN: no water
        known there): a pair that sees water searches as deep as the block's whole search, for a DSM's
        seabed may lie shallower than the refraction alone explains (a surveyor's DSM over glinting or
        bare water, reconstructed near the surface)."""
        with np.errstate(invalid="ignore"):
            wet = self.low < np.asarray(level, dtype=np.float64)
        low = np.where(wet, -np.inf, self.low - margin)
        return HeightEnvelope(self.x0, self.y0, self.dx, self.dy, low, self.high + margin)

    def over(self, xmin: float, xmax: float, ymin: float, ymax: float) -> tuple[float, float] | None:
        """(lowest, highest) over the blocks that the box [xmin, xmax] × [ymin, ymax] touches; None when
        none of them has a height (the box off the DSM, or over its holes only)."""
        rows, cols = self.low.shape
        c0 = max(0, int(np.floor((xmin - self.x0) / self.dx)))
        c1 = min(cols, int(np.floor((xmax - self.x0) / self.dx)) + 1)
        r0 = max(0, int(np.floor((self.y0 - ymax) / self.dy)))
        r1 = min(rows, int(np.floor((self.y0 - ymin) / self.dy)) + 1)
        if c0 >= c1 or r0 >= r1:
            return None
        low, high = self.low[r0:r1, c0:c1], self.high[r0:r1, c0:c1]
        if np.isnan(low).all():                 # (−∞, an open low end, is a height)
            return None
        return float(np.nanmin(low)), float(np.nanmax(high))
