"""Accuracy statistics checked by hand, the correction settings checked on their own, the Metashape writer round trip."""
from __future__ import annotations

import numpy as np
import pytest

from bathywarp.core.accuracy import compare_surfaces
from bathywarp.core.convergence import surface_change
from bathywarp.core.block import Block, BlockImage
from bathywarp.core.camera import Camera, Pose
from bathywarp.core.errors import SettingsError
from bathywarp.core.io_metashape import read_metashape_xml, write_metashape_xml
from bathywarp.core.pipeline import CorrectionSettings
from bathywarp.core.raster import Raster

DOWN = np.diag([1.0, -1.0, -1.0])


def test_accuracy_statistics_by_hand():
    ref = Raster(np.array([[1.0, -1.0], [-2.0, -4.0]]), 0.0, 2.0, 1.0, 1.0)
    dsm = ref.with_data(np.array([[1.5, -0.5], [-1.0, np.nan]]))
    acc = compare_surfaces(dsm, ref, water_level=0.0, min_depth=0.5, gsd=0.5)
    sea = acc["seabed"]
    assert sea["cells"] == 2 and sea["coverage"] == pytest.approx(2 / 3)
    assert sea["me"] == pytest.approx(0.75) and sea["rmse"] == pytest.approx(np.sqrt((0.25 + 1.0) / 2))
    assert sea["rmse_gsd"] == pytest.approx(sea["rmse"] / 0.5) and acc["land"]["me"] == pytest.approx(0.5)
    ch = surface_change(dsm, ref, 0.0)
    assert ch.cells == 2 and ch.mean == pytest.approx(0.75)


def test_surface_change_by_bands_equals_the_whole_grid():
    """surface_change goes by bands of rows: on a grid of several bands, on another grid, with a water level
    per cell (an array, or a function of x and y), it equals the whole-grid formula."""
    rng = np.random.default_rng(2)
    new = Raster(rng.normal(-1.0, 2.0, (1500, 900)), 10.0, 900.0, 0.5, 0.5)      # 6 bands
    new.data[rng.random(new.shape) < 0.1] = np.nan
    old = Raster(rng.normal(-1.2, 2.0, (700, 500)), 9.0, 905.0, 1.0, 1.0)
    level = np.linspace(-0.5, 0.5, new.shape[1])[None, :].repeat(new.shape[0], 0)
    gx, gy = np.meshgrid(new.x_centres(), new.y_centres())
    prev = old.sample(gx, gy)
    sub = np.isfinite(prev) & np.isfinite(new.data) & ((new.data < level) | (prev < level))
    d = (new.data - prev)[sub]
    ch = surface_change(new, old, level)
    assert ch.cells == d.size > 100_000
    assert ch.mean == pytest.approx(np.mean(d), rel=1e-12) and ch.mean_abs == pytest.approx(np.mean(np.abs(d)), rel=1e-12)
    assert ch.rms == pytest.approx(np.sqrt(np.mean(d ** 2)), rel=1e-12)
    # the level as a function of (x, y), asked a band at a time (a tilted plane): the same figures
    asked = []

    def tilted(x, y):
        asked.append(x.shape)
        return np.interp(x, [new.x_centres()[0], new.x_centres()[-1]], [-0.5, 0.5])

    assert surface_change(new, old, tilted) == ch
    assert len(asked) >= 6 and max(a[0] * a[1] for a in asked) < new.data.size / 4


def test_correction_settings_are_checked():
    with pytest.raises(SettingsError, match="mode"):
        CorrectionSettings(0.0, 1.34, "magic").check()
    with pytest.raises(SettingsError, match="1.7"):
        CorrectionSettings(0.0, 1.7).check()
    with pytest.raises(SettingsError, match="iterations"):
        CorrectionSettings(0.0, 1.34, iterations=0).check()
    with pytest.raises(SettingsError, match="relaxation"):
        CorrectionSettings(0.0, 1.34, relaxation=3.0).check()
    with pytest.raises(SettingsError, match="embedded"):
        CorrectionSettings(0.0, 1.34, "direct", dsm_source="external").check()


def test_metashape_writer_round_trip(tmp_path):
    cam = Camera("OPENCV", 640, 480, np.array([500.0, 501.5, 322.0, 238.5, -0.1, 0.02, 0.001, -0.002]))
    rng = np.random.default_rng(0)
    images = []
    for k in range(3):
        a = rng.normal(0, 0.05, 3)
        rx = np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])], [0, np.sin(a[0]), np.cos(a[0])]])
        images.append(BlockImage(f"IMG_{k}.jpg", 7, Pose(DOWN @ rx, rng.normal(0, 10, 3) + [0, 0, 80])))
    write_metashape_xml(Block({7: cam}, images), tmp_path / "c.xml")
    back = read_metashape_xml(tmp_path / "c.xml")
    assert [im.name for im in back.images] == ["IMG_0", "IMG_1", "IMG_2"]
    got = back.camera_of(back.images[0])
    assert got.model == "OPENCV" and np.allclose(got.params, cam.params, atol=1e-12)
    for a, b in zip(images, back.images):
        assert np.allclose(a.pose.matrix, b.pose.matrix, atol=1e-12)


def test_metashape_writer_georeferenced_round_trip(tmp_path):
    """A block in UTM 33N (with its origin) is written as Metashape writes a georeferenced chunk (cameras in
    ECEF) and read back in the same frame; the ECEF centres are pyproj's conversion of the UTM ones."""
    import xml.etree.ElementTree as ET

    import pyproj

    cam = Camera("SIMPLE_RADIAL", 640, 480, np.array([500.0, 320.0, 240.0, -0.05]))
    rng = np.random.default_rng(3)
    origin = np.array([450_300.0, 5_012_400.0, 0.0])
    images = [BlockImage(f"IMG_{k}.jpg", 1, Pose(DOWN @ _rx(rng.normal(0, 0.05)), rng.normal(0, 40, 3) + [0, 0, 95]))
              for k in range(5)]
    block = Block({1: cam}, images, origin, "EPSG:32633")
    write_metashape_xml(block, tmp_path / "geo.xml")
    chunk = ET.parse(tmp_path / "geo.xml").getroot().find("chunk")
    t = np.array(chunk.find("transform/translation").text.split(), float)
    m0 = np.array(chunk.find("cameras/camera/transform").text.split(), float).reshape(4, 4)
    ecef = pyproj.Transformer.from_crs("EPSG:32633", "EPSG:4978", always_xy=True)
    c0 = images[0].pose.centre + origin
    assert np.allclose(m0[:3, 3] + t, ecef.transform(*c0), atol=1e-6)
    assert np.linalg.norm(t) > 6.3e6 and chunk.find("reference").text == "EPSG:32633"
    back = read_metashape_xml(tmp_path / "geo.xml")
    assert back.crs == "EPSG:32633" and np.allclose(back.origin, origin)
    for a, b in zip(images, back.images):
        assert np.abs(a.pose.centre - b.pose.centre).max() < 1e-6
        assert np.abs(a.pose.rotation - b.pose.rotation).max() < 1e-8     # the map's rotation by 1 m differences


def _rx(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
