"""Reading a DSM by windows of rows (core/io_geotiff.py ``rows=``, core/loaders.py DsmFile): what the loop uses to
measure the change between iterations with one grid in memory. Every window equals the whole file's rows, on the
real GeoTIFF corpus (strips, tiles, COG overviews, an internal mask, south-up files, many bands) and on files
written here; DsmFile samples as the whole raster does, to the bit."""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest
import tifffile

from bathywarp.core.convergence import surface_change
from bathywarp.core.errors import InputError, SettingsError
from bathywarp.core.io_geotiff import geotiff_grid, read_geotiff, write_geotiff
from bathywarp.core.loaders import DsmFile, load_dsm
from bathywarp.core.raster import Raster

CORPUS = os.path.join(os.path.dirname(__file__), "data", "real", "geotiff")


def _readable():
    out = []
    for path in sorted(glob.glob(os.path.join(CORPUS, "**", "*.tif"), recursive=True)):
        try:
            read_geotiff(path)
        except InputError:
            continue
        out.append(path)
    return out


def _windows(h: int) -> list[tuple[int, int]]:
    w = {(0, h), (0, max(1, h // 3)), (h // 3, h), (h // 4, h // 4 + 1), (max(0, h // 2 - 7), min(h, h // 2 + 9)),
         (h - 1, h)}
    return sorted(r for r in w if 0 <= r[0] < r[1] <= h)


@pytest.mark.parametrize("path", _readable(), ids=os.path.basename)
def test_windows_of_real_geotiffs_equal_their_rows_of_the_whole(path):
    full = read_geotiff(path)
    assert geotiff_grid(path) == (full.x0, full.y0, full.dx, full.dy, *full.shape)
    for r0, r1 in _windows(full.shape[0]):
        win = read_geotiff(path, rows=(r0, r1))
        assert np.array_equal(win.data, full.data[r0:r1], equal_nan=True), (r0, r1)
        assert (win.x0, win.dx, win.dy, win.crs) == (full.x0, full.dx, full.dy, full.crs)
        assert win.y0 == pytest.approx(full.y0 - r0 * full.dy, rel=0, abs=1e-9 * max(1.0, abs(full.y0)))


def test_the_corpus_has_the_layouts_windows_must_handle():
    notes = " ".join(n for p in _readable() for n in read_geotiff(p).notes)
    assert "south-up" in notes and "internal mask" in notes and "bands" in notes and "overview" in notes
    tiled = [p for p in _readable() if tifffile.TiffFile(p).pages[0].is_tiled]
    assert len(tiled) >= 3


@pytest.mark.parametrize("layout", ["strips", "tiles", "south-up"])
def test_windows_of_written_files(tmp_path, layout):
    rng = np.random.default_rng(3)
    data = rng.normal(0, 2, (301, 257)).astype(np.float32)
    data[rng.random(data.shape) < 0.1] = -9999.0
    path = str(tmp_path / f"{layout}.tif")
    e = 0.5 if layout == "south-up" else -0.5
    y_tie = 1000.0 if e < 0 else 1000.0 - 301 * 0.5
    tags = [(33550, "d", 3, (0.5, 0.5, 0.0), True), (33922, "d", 6, (0, 0, 0, 500.0, y_tie, 0), True),
            (34735, "H", 8, (1, 1, 0, 1, 1025, 0, 1, 1), True), (42113, "s", 0, "-9999", True)]
    if layout == "south-up":       # rows running north: ModelTransformation with a positive y step
        m = (0.5, 0, 0, 500.0, 0, e, 0, y_tie, 0, 0, 0, 0, 0, 0, 0, 1)
        tags = [(34264, "d", 16, m, True)] + tags[2:]
    tifffile.imwrite(path, data, compression="zlib", extratags=tags, rowsperstrip=16,
                     **({"tile": (64, 64)} if layout == "tiles" else {}))
    full = read_geotiff(path)
    assert np.isnan(full.data).any()
    assert ("south-up" in " ".join(full.notes)) == (layout == "south-up")
    assert tifffile.TiffFile(path).pages[0].is_tiled == (layout == "tiles")
    for r0, r1 in _windows(301) + [(17, 18), (15, 33)]:
        win = read_geotiff(path, rows=(r0, r1))
        assert np.array_equal(win.data, full.data[r0:r1], equal_nan=True), (layout, r0, r1)
        assert win.y0 == pytest.approx(full.y0 - r0 * full.dy, abs=1e-9)
    for bad in ((5, 5), (-1, 3), (0, 302)):
        with pytest.raises(SettingsError, match="rows"):
            read_geotiff(path, rows=bad)


def test_dsm_file_samples_as_the_whole_raster_to_the_bit(tmp_path):
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:400, 0:333].astype(np.float64)
    z = np.sin(xx / 17.0) + 0.01 * yy + rng.normal(0, 0.02, xx.shape)
    z[rng.random(z.shape) < 0.05] = np.nan
    z[100:140, 50:90] = np.nan
    origin = np.array([300000.0, 5000000.0, 12.25])
    path = str(tmp_path / "dsm.tif")
    write_geotiff(Raster(z, 300100.0, 5000400.0, 0.25, 0.25), path)
    whole = load_dsm(path, origin=origin)
    f = DsmFile(path, origin)
    assert (f.x0, f.y0, f.dx, f.dy, f.shape) == (whole.x0, whole.y0, whole.dx, whole.dy, whole.shape)
    # On the same grid (cell centres: fractions near integers) and on a shifted, finer one, band by band.
    for dx, off in ((0.25, 0.0), (0.1, 0.037)):
        other = Raster(np.zeros((int(100 / dx), int(83 / dx))), whole.x0 + off - 1.0, whole.y0 - off + 1.0, dx, dx)
        xs, ys = other.x_centres(), other.y_centres()
        for r in range(0, len(ys), 37):
            gx, gy = np.meshgrid(xs, ys[r:r + 37])
            assert np.array_equal(f.sample(gx, gy), whole.sample(gx, gy), equal_nan=True), (dx, r)
    new = whole.with_data(whole.data - 0.3 * np.isfinite(whole.data))
    assert surface_change(new, f, 0.5) == surface_change(new, whole, 0.5)


def test_dsm_file_of_another_format_samples_as_its_raster(tmp_path):
    from bathywarp.core.io_asciigrid import write_ascii_grid

    rng = np.random.default_rng(5)
    z = rng.normal(0, 1, (40, 30))
    z[rng.random(z.shape) < 0.1] = np.nan
    path = str(tmp_path / "dsm.asc")
    write_ascii_grid(Raster(z, 10.0, 50.0, 0.5, 0.5), path)
    origin = np.array([1.0, 2.0, 0.25])
    whole, f = load_dsm(path, origin=origin), DsmFile(path, origin)
    assert (f.x0, f.y0, f.shape) == (whole.x0, whole.y0, whole.shape)
    gx, gy = np.meshgrid(whole.x_centres() + 0.1, whole.y_centres()[5:9] - 0.05)
    assert np.array_equal(f.sample(gx, gy), whole.sample(gx, gy), equal_nan=True)
