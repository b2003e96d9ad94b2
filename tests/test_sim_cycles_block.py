"""The simulator's block: files, cameras that agree with the core, through-water geometry."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np

from bathywarp.core.camera import in_image, project
from bathywarp.core.checkpoints import read_checkpoints
from bathywarp.sim.imagecompare import patch_offsets
from bathywarp.core.io_geotiff import read_geotiff
from bathywarp.core.loaders import load_cameras
from bathywarp.core.observations import read_positions
from bathywarp.core.sfm import load_calibration


def test_outputs_and_readback(sim_block):
    meta = json.load(open(os.path.join(sim_block, "survey.json")))
    assert meta["ior"] == 1.34 and meta["water_level"] == 0.0 and meta["photos_have_water"]
    colmap = load_cameras(os.path.join(sim_block, "colmap"), os.path.join(sim_block, "photos"))
    xml = load_cameras(os.path.join(sim_block, "cameras.xml"), os.path.join(sim_block, "photos_dry"))
    assert len(colmap.images) == len(xml.images) == 8
    for a, b in zip(colmap.images, xml.images):
        assert os.path.basename(a.path) == os.path.basename(b.path)
        assert np.allclose(a.pose.matrix, b.pose.matrix, atol=1e-9)
    cam = colmap.cameras[1]
    assert (cam.width, cam.height) == (480, 360)
    assert np.allclose(xml.camera_of(xml.images[0]).params[:4], cam.params[:4])
    for im in colmap.images:
        assert cv2.imread(im.path).shape == (360, 480, 3)
    truth = read_geotiff(os.path.join(sim_block, "truth_dsm.tif"))
    assert abs(truth.cell - meta["gsd"]) < 1e-9
    assert np.nanmax(truth.data) > 1.0 and np.nanmin(truth.data) < -4.0    # beach above, seabed below
    cps = read_checkpoints(os.path.join(sim_block, "checkpoints.csv"))
    z_true = truth.sample(cps.xyz[:, 0], cps.xyz[:, 1])
    assert np.nanmax(np.abs(cps.xyz[:, 2] - z_true)) < 0.01             # on the true surface
    assert any(i.startswith("sea_") for i in cps.ids) and any(i.startswith("land_") for i in cps.ids)
    # positions.csv: the true centres plus noise of --position-noise (default 0.02 m), named as the photos
    assert open(os.path.join(sim_block, "positions.csv")).readline().strip() == "name,x,y,z"
    pos = read_positions(os.path.join(sim_block, "positions.csv"))
    assert sorted(pos) == sorted(os.listdir(os.path.join(sim_block, "photos")))
    assert [os.path.basename(im.path) for im in colmap.images] == list(pos)
    assert meta["position_noise"] == 0.02
    err = np.array([pos[os.path.basename(im.path)][0] - im.pose.centre for im in colmap.images])
    assert 0.01 < err.std() < 0.035 and np.abs(err).max() < 0.1 and abs(err.mean()) < 0.015, err
    assert all(np.isnan(s) for _, s in pos.values())
    # calibration/cameras.txt: the true camera, readable as the sfm verb's calibration
    calib = load_calibration(os.path.join(sim_block, "calibration", "cameras.txt"))
    assert (calib.model, calib.width, calib.height) == (cam.model, cam.width, cam.height)
    assert np.allclose(calib.params, cam.params, rtol=1e-12)
    assert os.listdir(os.path.join(sim_block, "calibration")) == ["cameras.txt"]
    assert load_calibration(os.path.join(sim_block, "calibration")).model == cam.model


def test_rerun_renders_nothing_and_refuses_other_settings(sim_block, run_cli):
    from tests.conftest import SMALL_BLOCK

    before = {f: os.path.getmtime(os.path.join(sim_block, "photos", f)) for f in os.listdir(os.path.join(sim_block, "photos"))}
    code, _, _ = run_cli("simulate", sim_block, *SMALL_BLOCK, "--json")
    assert code == 0
    after = {f: os.path.getmtime(os.path.join(sim_block, "photos", f)) for f in before}
    assert before == after
    code, _, err = run_cli("simulate", sim_block, *SMALL_BLOCK[:-2], "--seed", "4")
    assert code == 2 and "different simulated block" in err
    for other in (["--position-noise", "0.05"], ["--cross-strip"], ["--shore-x", "-30"]):
        code, _, err = run_cli("simulate", sim_block, *SMALL_BLOCK, *other)
        assert code == 2 and "different simulated block" in err, other


def _dry_offsets(block_dir: str, photos: str = "photos_dry", pairs=((0, 1), (1, 2), (4, 5), (2, 5)),
                 count: int = 300, seed: int = 0) -> np.ndarray:
    """Offsets between the projections of true surface points into neighbouring dry photos."""
    b = load_cameras(os.path.join(block_dir, "colmap"), os.path.join(block_dir, photos))
    truth = read_geotiff(os.path.join(block_dir, "truth_dsm.tif"))
    rng = np.random.default_rng(seed)
    offs = []
    for ia, ib in pairs:
        a, c = b.images[ia], b.images[ib]
        cam = b.camera_of(a)
        xmin, xmax, ymin, ymax = truth.extent
        xy = rng.uniform([xmin, ymin], [xmax, ymax], size=(20000, 2))
        pts = np.column_stack([xy, truth.sample(xy[:, 0], xy[:, 1])])
        pa, pc = project(cam, a.pose, pts), project(cam, c.pose, pts)
        ok = in_image(cam, pa, 18) & in_image(cam, pc, 18)     # corners (strongest distortion) included
        offs.append(patch_offsets(cv2.imread(a.path), cv2.imread(c.path), pa[ok][:count], pc[ok][:count]))
    offs = np.concatenate(offs)
    return offs[np.isfinite(offs[:, 0])]


def test_blender_cameras_agree_with_the_core_projection(sim_block):
    """A true surface point projected by the core lands on the same texture in every dry photo."""
    offs = _dry_offsets(sim_block)
    assert len(offs) > 600
    med = np.median(offs, axis=0)
    assert np.all(np.abs(med) < 0.05), med                       # no half-pixel or axis slip
    assert np.percentile(np.linalg.norm(offs, axis=1), 50) < 0.25


def test_lens_distortion_is_rendered_as_recorded(tmp_path, run_cli):
    out = str(tmp_path / "dist")
    code, _, err = run_cli("simulate", out, "--format", "320x240", "--strips", "1", "--photos-per-strip", "3",
                           "--samples", "8", "--dry", "--distortion=-0.12,0.03,0.002,-0.001", "--json")
    assert code == 0, err
    b = load_cameras(os.path.join(out, "colmap"))
    assert b.cameras[1].model == "OPENCV" and np.allclose(b.cameras[1].params[4:], [-0.12, 0.03, 0.002, -0.001])
    offs = _dry_offsets(out, "photos", pairs=((0, 1), (1, 2)), count=200, seed=1)
    assert len(offs) > 100
    assert np.all(np.abs(np.median(offs, axis=0)) < 0.08)
    assert np.percentile(np.linalg.norm(offs, axis=1), 50) < 0.3
