"""Fusion of many pairs' cell medians in bounded memory: spilled to disk by tiles, reduced tile by tile.

Each matched pair gives (cell index, median height) for the cells it saw. Holding every pair's
cells until the end costs memory in proportion to the pairs (hundreds of MB per 100 photos at
20 MP); instead each pair's cells are split by grid tile and appended to one file per tile as
they come, and the median per cell is then taken one tile at a time. The median of a cell
depends only on the heights it got, not on their order, so the result is the same to the bit
as fusing everything at once, and the same whether the tiles are reduced here or on a cluster.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from concurrent.futures import Executor

import numpy as np
from numpy.typing import NDArray


#: One spilled entry: the cell's index inside its tile and the pair's median height there.
ENTRY = np.dtype([("cell", "<u4"), ("z", "<f4")])
#: Tile side in cells: about 100 MB of entries per tile at the overlaps a survey has.
TILE = 512
SPILL_PREFIX = ".fusion-"


def clean_spills(folder: str) -> None:
    """Remove spill folders an interrupted run left in ``folder``."""
    if os.path.isdir(folder):
        for name in os.listdir(folder):
            if name.startswith(SPILL_PREFIX):
                shutil.rmtree(os.path.join(folder, name), ignore_errors=True)


class CellSpill:
    """Cell medians of many pairs, kept on disk by tiles (a context manager: the files go at the end)."""

    def __init__(self, shape: tuple[int, int], folder: str | None = None, tile: int = TILE) -> None:
        if folder is not None:
            os.makedirs(folder, exist_ok=True)
        self.shape = (int(shape[0]), int(shape[1]))
        self.tile = int(tile)
        self.tiles = (-(-self.shape[0] // self.tile), -(-self.shape[1] // self.tile))
        self.folder = tempfile.mkdtemp(prefix=SPILL_PREFIX, dir=folder)
        self.entries = 0

    def __enter__(self) -> "CellSpill":
        return self

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)

    def path(self, tile: int) -> str:
        return os.path.join(self.folder, f"tile_{tile:06d}.bin")

    def add(self, idx: NDArray[np.int64], z: NDArray[np.float32]) -> None:
        """Append one pair's cells (flat grid indices) and heights to their tiles' files."""
        if idx.size == 0:
            return
        rows, cols = np.divmod(np.asarray(idx, dtype=np.int64), self.shape[1])
        tr, tc = rows // self.tile, cols // self.tile
        tile = tr * self.tiles[1] + tc
        # Tile numbers in 16 bits when they fit: numpy's stable sort is a radix sort then.
        order = np.argsort(tile.astype(np.uint16) if self.tiles[0] * self.tiles[1] <= 1 << 16 else tile,
                           kind="stable")
        tile = tile[order]
        entries = np.empty(idx.size, dtype=ENTRY)
        entries["cell"] = ((rows - tr * self.tile) * self.tile + (cols - tc * self.tile))[order]
        entries["z"] = np.asarray(z, dtype=np.float32)[order]
        cuts = np.flatnonzero(np.r_[True, tile[1:] != tile[:-1], True])
        for a, b in zip(cuts[:-1], cuts[1:]):
            with open(self.path(int(tile[a])), "ab") as fh:
                fh.write(memoryview(entries[a:b]).cast("B"))
        self.entries += int(idx.size)

    def medians(self, executor: Executor | None = None) -> NDArray[np.float64]:
        """The grid: the median height per cell over every pair (NaN where no pair saw it).

        ``executor``: where the tiles are reduced, one task each (the spill folder must then be on
        storage the workers share); default here, one tile after the other."""
        data = np.full(self.shape, np.nan)
        todo = [k for k in range(self.tiles[0] * self.tiles[1]) if os.path.isfile(self.path(k))]
        if executor is None:
            done = ((k, tile_medians(self.path(k), self.tile)) for k in todo)
        else:
            futures = [(k, executor.submit(tile_medians, self.path(k), self.tile)) for k in todo]
            done = ((k, f.result()) for k, f in futures)
        for k, (cells, med) in done:
            tr, tc = divmod(k, self.tiles[1])
            r0, c0 = tr * self.tile, tc * self.tile
            view = data[r0:r0 + self.tile, c0:c0 + self.tile]
            r, c = np.divmod(cells.astype(np.int64), self.tile)
            view[r, c] = med
        return data


def tile_medians(path: str, tile: int) -> tuple[NDArray[np.uint32], NDArray[np.float64]]:
    """One tile's spilled entries reduced to (cell inside the tile, median height): a task."""
    return cell_medians(np.fromfile(path, dtype=ENTRY))


def cell_medians(entries: NDArray) -> tuple[NDArray[np.uint32], NDArray[np.float64]]:
    """The median height per cell of ``ENTRY`` records: :func:`medians_by_cell`."""
    return medians_by_cell(entries["cell"], entries["z"])


def medians_by_cell(cells: NDArray, z: NDArray[np.float32]) -> tuple[NDArray[np.uint32], NDArray[np.float64]]:
    """The median of float32 heights per cell (cells below 2**32), as :func:`~.raster.group_median` gives
    it: (distinct cells in order, medians).

    One sort of 64-bit keys (the cell in the high half, the height's bits made to sort as the heights do in
    the low half) instead of a two-key lexsort: the same order of heights within each cell, several times
    faster."""
    if cells.size == 0:
        return np.zeros(0, np.uint32), np.zeros(0)
    bits = np.ascontiguousarray(z, dtype=np.float32).view(np.uint32)
    sortable = np.where(bits & np.uint32(0x80000000), ~bits, bits | np.uint32(0x80000000))
    key = (cells.astype(np.uint64) << np.uint64(32)) | sortable.astype(np.uint64)
    key.sort()
    cell = (key >> np.uint64(32)).astype(np.uint32)
    low = (key & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    z = np.where(low & np.uint32(0x80000000), low & np.uint32(0x7FFFFFFF), ~low).view(np.float32)
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    counts = np.diff(np.r_[starts, cell.size])
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2
    return cell[starts], 0.5 * (z[lo].astype(np.float64) + z[hi].astype(np.float64))
