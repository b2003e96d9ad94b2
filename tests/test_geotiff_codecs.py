"""GeoTIFFs from other projects: compressions, predictors, tiles, BigTIFF, COGs, nodata, orientation, bands.

The files in tests/data/real/geotiff/ are real, copied byte for byte from rasterio, rio-tiler,
cogeotiff (blacha), georust/geotiff and imageio-ext (see its README for sources and licences).
``GDAL`` below is what GDAL 3.10.3 (through rasterio 1.4.4, which is not a dependency of
Bathywarp) read from each of them, turned into the Raster convention (north-up, rows run
south, pixel-is-area; south-up files flipped): the independent reader these are compared with.
Cases no real file was found for (a north-up PackBits file, a tiled LZW + predictor 3 BigTIFF
DSM with overviews, nodata just above the float32 maximum, an integer raster with an
impossible nodata, an east-west mirrored raster, a negative ModelPixelScale, an unknown
compression) are written here with tifffile.
"""
import math
import os
import struct

import numpy as np
import pytest
import tifffile

from bathywarp.core.errors import InputError, SettingsError
from bathywarp.core.io_geotiff import read_geotiff, write_geotiff
from bathywarp.core.loaders import load_dsm
from bathywarp.core.raster import Raster

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "real", "geotiff")
NAN = math.nan
UTM21 = (688054.25, 5683177.364485981, 7874.0, 8120.76923076923)

# name: (shape, bands, (x0, y0, dx, dy), EPSG, valid cells, sum of band 1, band 1 at row 0 col 0, sum of the last band)
GDAL = {
    "DEM_BS28_2016_1000_1141.tif": ((244, 63), 1, (1679616.531, 5362324.281, 1.0, 1.0), 2193, 8069,
                                    2601217.446243286, NAN, None),
    "austrian_capitals_model_transformation_pixel_is_point.tif": ((190, 507), 1, (4301500.0, 2811500.0, 1000.0,
                                                                                  1000.0), 3035, 9, 2295.0, NAN, None),
    "cog_gradient.tif": ((33, 35), 1, (-175.0, 87.5, 10.0, 5.0), 4326, 1155, 666435.0, 0.0, None),
    "cog_rgb.tif": ((232, 383), 3, (519467.4957275815, 4311669.7657353515, 0.14981552941953233,
                                    0.1499978958645129), 26913, 88856, 8850970.0, 143.0, 9844023.0),
    "cog_uint8_rgb_mask.tif": ((256, 256), 3, (0.0, 0.0, 0.01, 0.01), 4326, 49152, 49152.0, NAN, 49152.0),
    "cog_uint8_rgb_nodata.tif": ((256, 256), 3, (0.0, 0.0, 0.01, 0.01), 4326, 49152, 49152.0, NAN, 49152.0),
    "deflate32f_p2.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "deflate_predictor_3.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "deflatetest.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "float.tif": ((2, 3), 1, (0.0, 200.0, 100.0, 100.0), None, 6, 1.6299999505281448, 0.3199999928474426, None),
    "float_nan.tif": ((2, 3), 1, (0.0, 200.0, 100.0, 100.0), None, 5, 0.8499999791383743, 0.3199999928474426, None),
    "float_raster_with_extra_nodata.tif": ((22, 28), 1, (6300102.1, 3315630.0, 500.0, 500.0), None, 98, 0.75, NAN,
                                           None),
    "float_raster_with_nodata.tif": ((12, 13), 1, (6301612.204093784, 3314112.2306177607, 500.0, 500.0), None, 98,
                                     0.75, 0.0, None),
    "lzw32f_p3.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "lzw64_p2_bigendian.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "lzwtest.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "model_transformation.tif": ((10, 10), 64, (418080.0, 4423780.0, 10.0, 10.0), 32613, 100, 2309.0, 37.0, -2672.0),
    "notables.tif": ((512, 512), 1, (688054.25, 5683177.364485981, 461.3671875, 412.38281249999994), 26921, 262144,
                     16133487.0, 0.0, None),
    "rgba8_cog_big.tiff": ((64, 64), 4, (0.0, 0.0, 1.0, 1.0), 3857, 4096, 524288.0, 2.0, 1044480.0),
    "sampleRGBA32f_DEFLATE_p3.tif": ((16, 16), 4, (0.0, 16.0, 1.0, 1.0), 4326, 256, 32128.0, 249.0, 34150.0),
    "sampleRGBA32f_ZSTD_p3_bi.tif": ((16, 16), 4, (0.0, 16.0, 1.0, 1.0), 4326, 256, 32128.0, 249.0, 34150.0),
    "zstd.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
    "zstd_p3.tif": ((26, 30), 1, UTM21, 26921, 780, 48000.0, 0.0, None),
}
# JPEG decoders differ by a few levels (chroma upsampling of YCbCr): the sums agree to this fraction.
LOSSY = {"cog_rgb.tif": 1e-4}
# tifffile 2026.3.3's own asarray() (used here to look at the raw pixels) sets an array's shape, which numpy 2.5
# deprecates; the reader does not go through it.
RAW = pytest.mark.filterwarnings("ignore:Setting the shape on a NumPy array:DeprecationWarning")


def real(name):
    return os.path.join(DATA, name)


def _tiff(name):
    with tifffile.TiffFile(real(name)) as tif:
        page = tif.pages[0]
        return tif.is_bigtiff, len(tif.pages), int(page.compression), int(page.predictor), page.is_tiled


def test_the_corpus_covers_each_case():
    seen = {name: _tiff(name) for name in GDAL}
    assert {c for _, _, c, _, _ in seen.values()} >= {1, 5, 7, 8, 50000}        # none, LZW, JPEG, DEFLATE, ZSTD
    assert {(c, p) for _, _, c, p, _ in seen.values()} >= {(5, 2), (5, 3), (8, 2), (8, 3), (50000, 2), (50000, 3)}
    assert any(t for *_, t in seen.values()) and not all(t for *_, t in seen.values())   # tiled and striped
    assert seen["rgba8_cog_big.tiff"][0] and seen["rgba8_cog_big.tiff"][1] == 5            # BigTIFF COG
    assert _tiff("rotated.tif")[2] == 32773                                                # PackBits (rotated)
    assert sum(os.path.getsize(real(n)) for n in os.listdir(DATA)) < 300_000


@pytest.mark.parametrize("name", sorted(GDAL))
def test_real_geotiffs_read_as_gdal_reads_them(name):
    shape, bands, (x0, y0, dx, dy), epsg, valid, total, corner, last = GDAL[name]
    r = read_geotiff(real(name))
    assert r.shape == shape
    assert (r.x0, r.y0, r.dx, r.dy) == pytest.approx((x0, y0, dx, dy), rel=1e-12, abs=1e-9)
    assert r.crs == (f"EPSG:{epsg}" if epsg else None)
    assert int(r.valid.sum()) == valid
    rel = LOSSY.get(name, 1e-12)
    assert float(np.nansum(r.data)) == pytest.approx(total, rel=rel)
    if math.isnan(corner):
        assert math.isnan(r.data[0, 0])
    else:
        assert r.data[0, 0] == pytest.approx(corner, abs=16 if name in LOSSY else 1e-9)
    if bands > 1:
        assert any(f"{bands} bands" in n and "band 1 read" in n and "--band" in n for n in r.notes)
        other = read_geotiff(real(name), band=bands)
        assert float(np.nansum(other.data)) == pytest.approx(last, rel=rel)
        assert any(f"band {bands} read" in n for n in other.notes)
    else:
        assert not any("bands" in n for n in r.notes)


def test_every_codec_and_predictor_gives_the_same_pixels():
    """imageio-ext made these from one image with GDAL: each must decode to the same array."""
    names = ["deflatetest.tif", "lzwtest.tif", "zstd.tif", "deflate32f_p2.tif", "deflate_predictor_3.tif",
             "lzw32f_p3.tif", "zstd_p3.tif", "lzw64_p2_bigendian.tif"]
    first = read_geotiff(real(names[0]))
    assert len(np.unique(first.data)) == 111 and float(first.data.sum()) == 48000.0
    for name in names[1:]:
        r = read_geotiff(real(name))
        assert np.array_equal(r.data, first.data, equal_nan=True), name
        assert (r.x0, r.y0, r.dx, r.dy, r.crs) == (first.x0, first.y0, first.dx, first.dy, first.crs), name
    for name in ("sampleRGBA32f_DEFLATE_p3.tif", "sampleRGBA32f_ZSTD_p3_bi.tif"):   # pixel- and band-interleaved
        sums = [read_geotiff(real(name), band=b).data.sum() for b in (1, 2, 3, 4)]
        assert sums == [32128.0, 32128.0, 11084.0, 34150.0], name                     # GDAL's, band by band


@RAW
def test_float32_nodata_minus_3_4e38_is_compared_in_float32():
    name = real("float_raster_with_nodata.tif")
    with tifffile.TiffFile(name) as tif:
        raw = tif.pages[0].asarray()
        text = tif.pages[0].tags[42113].value
    assert text.strip("\x00") == "-3.39999999999999996e+38"
    assert float(text.strip("\x00")) not in raw.astype(np.float64)     # the float64 value is in no cell ...
    assert (raw == np.float32(-3.4e38)).sum() == 12 * 13 - 98            # ... the float32 one in 58
    r = read_geotiff(name)
    assert int(r.valid.sum()) == 98 and np.nanmin(r.data) == 0.0 and np.nanmax(r.data) == 0.25
    assert r.nodata == float(np.float32(-3.4e38))
    assert read_geotiff(real("float_raster_with_extra_nodata.tif")).nodata == float(np.float32(-3.4e38))


def test_nan_nodata():
    r = read_geotiff(real("float_nan.tif"))
    assert math.isnan(r.nodata) and int(r.valid.sum()) == 5


@RAW
def test_south_up_files_come_out_north_up_with_the_right_origin():
    # float.tif: ModelTransformation with +100 on the y/row term. GDAL's pixel (row 0, col 0) holds 1.41 and
    # is centred at (50, 50); rows run north, so north-up it is the last row.
    r = read_geotiff(real("float.tif"))
    assert any("south-up" in n for n in r.notes)
    assert r.extent == (0.0, 300.0, 0.0, 200.0)
    assert r.sample_nearest(np.array([50.0]), np.array([50.0]))[0] == pytest.approx(1.41, abs=1e-6)
    assert r.data[1, 0] == pytest.approx(1.41, abs=1e-6) and r.xy(0, 1) == (50.0, 50.0)
    # model_transformation.tif (AlphaEarth embeddings, 64 bands, UTM 13N) is south-up too.
    m = read_geotiff(real("model_transformation.tif"))
    assert m.extent == (418080.0, 418180.0, 4423680.0, 4423780.0)
    with tifffile.TiffFile(real("model_transformation.tif")) as tif:
        band1 = tif.pages[0].asarray()[0]                     # file row 0 is the southern edge
    assert np.array_equal(m.data, band1[::-1].astype(np.float64)) and m.data[-1, 0] == band1[0, 0] == 24


def test_pixel_is_point_model_transformation_is_shifted_half_a_cell():
    r = read_geotiff(real("austrian_capitals_model_transformation_pixel_is_point.tif"))
    assert (r.x0, r.y0) == (4302000.0 - 500.0, 2811000.0 + 500.0)


@pytest.mark.parametrize("name,words", [
    ("rotated.tif", ["rotated or sheared", "gdalwarp"]),
    ("austrian_capitals_model_tie_points_pixel_is_area.tif", ["4 tie points", "ground control points"]),
    ("all-nodata.tif", ["no valid cell"]),
])
def test_real_files_refused_clearly(name, words):
    with pytest.raises(InputError) as err:
        read_geotiff(real(name))
    text = str(err.value)
    assert real(name) in text and all(w in text for w in words), text


def test_cog_overviews_masks_jpeg_and_bigtiff_notes():
    cog = read_geotiff(real("cog_uint8_rgb_nodata.tif"))
    assert cog.shape == (256, 256) and any("2 overviews left aside" in n for n in cog.notes)
    masked = read_geotiff(real("cog_uint8_rgb_mask.tif"))          # no nodata: a GDAL internal mask instead
    assert masked.nodata is None and int(masked.valid.sum()) == 49152
    assert any("internal mask: 16384 cells" in n for n in masked.notes)
    jpeg = read_geotiff(real("cog_rgb.tif"))
    assert any("JPEG compression is lossy" in n for n in jpeg.notes)
    assert any("YCBCR image: an orthophoto rather than a DSM?" in n for n in jpeg.notes)
    assert any("4 overviews" in n for n in read_geotiff(real("rgba8_cog_big.tiff")).notes)


def test_band_is_checked():
    with pytest.raises(InputError, match=r"band 4 asked for, but the file has 3 bands") as err:
        read_geotiff(real("cog_rgb.tif"), band=4)
    assert real("cog_rgb.tif") in str(err.value)
    with pytest.raises(InputError, match=r"band 2 asked for, but the file has 1 band$"):
        read_geotiff(real("zstd.tif"), band=2)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(SettingsError, match="band"):
            read_geotiff(real("zstd.tif"), band=bad)


def test_load_dsm_passes_band_and_keeps_the_notes(tmp_path):
    r = load_dsm(real("model_transformation.tif"), band=64, origin=np.array([418000.0, 4423000.0, 10.0]))
    assert r.source == real("model_transformation.tif") and r.x0 == 80.0 and r.y0 == 780.0
    assert float(np.nansum(r.data)) == -2672.0 - 100 * 10.0
    assert any("band 64 read" in n for n in r.notes) and any("south-up" in n for n in r.notes)
    assert r.with_data(r.data).notes == () and r.shifted(dz=1.0).notes == r.notes
    assert load_dsm(real("zstd.tif")).notes == ()
    grid = tmp_path / "g.asc"
    grid.write_text("ncols 1\nnrows 1\nxllcorner 0\nyllcorner 0\ncellsize 1\n5\n")
    assert load_dsm(grid, band=1).data[0, 0] == 5.0
    with pytest.raises(SettingsError, match="band 2 is for a GeoTIFF DSM"):
        load_dsm(grid, band=2)


# ---- cases written here with tifffile (no real public file found for them) ----

def _georef(x0=500.0, y0=6000.0, cell=0.5, sy=None):
    return [(33550, "d", 3, (cell, cell if sy is None else sy, 0.0), True),
            (33922, "d", 6, (0.0, 0.0, 0.0, x0, y0, 0.0), True)]


def _nodata(text):
    return [(42113, "s", 0, text, True)]


def _heights(rows=64, cols=80):
    r, c = np.mgrid[0:rows, 0:cols]
    return (-4.0 + 0.013 * c - 0.021 * r + 0.3 * np.sin(c / 5.0)).astype(np.float32)


def test_written_packbits_north_up(tmp_path):
    z = _heights()
    p = tmp_path / "packbits.tif"
    tifffile.imwrite(p, z, compression="packbits", extratags=_georef(), metadata=None, rowsperstrip=7)
    r = read_geotiff(p)
    assert np.array_equal(r.data, z.astype(np.float64)) and (r.x0, r.y0, r.cell) == (500.0, 6000.0, 0.5)


def test_written_tiled_lzw_bigtiff_dsm_with_overviews(tmp_path):
    """An OpenDroneMap-like DSM: float32, tiled, LZW + floating-point predictor, BigTIFF, overviews, nodata."""
    z = _heights(300, 260)
    z[:40, :50] = -9999.0
    p = tmp_path / "dsm.tif"
    with tifffile.TiffWriter(p, bigtiff=True) as tw:
        tw.write(z, tile=(64, 64), compression="lzw", predictor=3, extratags=_georef() + _nodata("-9999"),
                 metadata=None)
        for k in (2, 4):
            tw.write(z[::k, ::k].copy(), tile=(64, 64), compression="lzw", predictor=3, subfiletype=1, metadata=None)
    r = read_geotiff(p)
    assert r.shape == (300, 260) and int((~r.valid).sum()) == 40 * 50 and r.nodata == -9999.0
    ok = z != -9999.0
    assert np.array_equal(r.data[ok], z[ok].astype(np.float64))
    assert any("2 overviews left aside" in n for n in r.notes)


def test_written_nodata_edge_cases(tmp_path):
    z = _heights(8, 9)
    top = np.finfo(np.float32).max
    z[0, 0] = top
    p = tmp_path / "max.tif"
    tifffile.imwrite(p, z, extratags=_georef() + _nodata("3.40282346638529e+38"), metadata=None)  # rounded up
    r = read_geotiff(p)
    assert math.isnan(r.data[0, 0]) and int(r.valid.sum()) == 71 and r.nodata == float(top)
    b = tmp_path / "byte.tif"
    tifffile.imwrite(b, np.arange(12, dtype=np.uint8).reshape(3, 4), extratags=_georef() + _nodata("-9999"),
                     metadata=None)
    r = read_geotiff(b)
    assert r.nodata is None and int(r.valid.sum()) == 12
    assert any("GDAL_NODATA -9999 is not a uint8 value: ignored" in n for n in r.notes)
    f = tmp_path / "ninf.tif"
    z = _heights(3, 3)
    z[1, 1] = -np.inf
    tifffile.imwrite(f, z, extratags=_georef() + _nodata("-inf"), metadata=None)
    r = read_geotiff(f)
    assert int(r.valid.sum()) == 8 and r.nodata is None


def test_written_negative_pixel_scale_and_mirrored_transform(tmp_path):
    z = _heights(5, 6)
    south = tmp_path / "south.tif"          # a negative ModelPixelScale y: rows run north from the tie point
    tifffile.imwrite(south, z, extratags=_georef(100.0, 200.0, 2.0, sy=-2.0), metadata=None)
    r = read_geotiff(south)
    assert r.extent == (100.0, 112.0, 200.0, 210.0) and np.array_equal(r.data, z[::-1].astype(np.float64))
    mirror = tmp_path / "mirror.tif"        # x decreasing with the column, rows running north, pixel-is-point
    m = (-2.0, 0, 0, 100.0, 0, 2.0, 0, 200.0, 0, 0, 0, 0, 0, 0, 0, 1)
    keys = (1, 1, 0, 1, 1025, 0, 1, 2)
    tifffile.imwrite(mirror, z, extratags=[(34264, "d", 16, m, True), (34735, "H", len(keys), keys, True)],
                     metadata=None)
    r = read_geotiff(mirror)
    assert r.extent == (89.0, 101.0, 199.0, 209.0) and np.array_equal(r.data, z[::-1, ::-1].astype(np.float64))
    assert any("east-west mirrored" in n for n in r.notes) and any("south-up" in n for n in r.notes)
    # The file's cell (row 0, col 0) is centred on (100, 200), as the transform says.
    assert r.sample_nearest(np.array([100.0]), np.array([200.0]))[0] == z[0, 0]


def test_written_unknown_compression_is_named(tmp_path):
    p = tmp_path / "odd.tif"
    tifffile.imwrite(p, _heights(4, 4), extratags=_georef(), metadata=None)
    raw = bytearray(p.read_bytes())
    ifd = struct.unpack("<I", raw[4:8])[0]
    for i in range(struct.unpack("<H", raw[ifd:ifd + 2])[0]):
        entry = ifd + 2 + 12 * i
        if struct.unpack("<H", raw[entry:entry + 2])[0] == 259:           # Compression
            raw[entry + 8:entry + 10] = struct.pack("<H", 34000)
    p.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="unknown TIFF compression 34000: cannot be decoded") as err:
        read_geotiff(p)
    assert str(p) in str(err.value)


def test_written_files_keep_their_geokeys(tmp_path):
    ras = Raster(_heights(70, 90).astype(np.float64), 512345.5, 6601234.0, 0.25, 0.25, crs="EPSG:32634")
    p = tmp_path / "out.tif"
    write_geotiff(ras, p)
    with tifffile.TiffFile(p) as tif:
        page = tif.pages[0]
        keys = page.tags[34735].value
        assert int(page.compression) == 8 and page.tags[42113].value.strip("\x00") == "-9999.0"
    assert tuple(keys[4:]) == (1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 32634)
    back = read_geotiff(p)
    assert np.allclose(back.data, ras.data, atol=1e-6) and back.notes == ()
    assert (back.x0, back.y0, back.dx, back.dy, back.crs) == (ras.x0, ras.y0, ras.dx, ras.dy, ras.crs)
