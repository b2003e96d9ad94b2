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
