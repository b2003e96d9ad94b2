"""The correction factor, the evaluation statistics, the report: hand-computed cases and analytic geometry."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bathywarp.core.block import Block, BlockImage
from bathywarp.core.camera import Camera, Pose
from bathywarp.core.cf import apply_factor, cross_validate, depth_bands, fit_factor, pair_depths
from bathywarp.core.dietrich import per_point_correction
from bathywarp.core.errors import InputError, SettingsError
from bathywarp.core.evaluate import NearestNeighbours, against_cloud, at_checkpoints, iho_s44, regression
from bathywarp.core.evaluation_report import evaluate_all
from bathywarp.core.io_geotiff import write_geotiff
from bathywarp.core.raster import Raster


def _plane(value, n=40, cell=1.0, x0=0.0, y0=40.0, crs=None):
    data = value if np.ndim(value) else np.full((n, n), float(value))
    return Raster(np.asarray(data, float), x0, y0, cell, cell, crs=crs)


def test_fit_factor_by_hand_and_its_limits():
    a, r = np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.array([1.3, 2.7, 4.1, 5.5, 7.0])
    assert fit_factor(a, r) == pytest.approx(np.sum(a * r) / np.sum(a * a))
    with pytest.raises(SettingsError, match="at least 5"):
        fit_factor(a[:4], r[:4])


def test_methods_rank_on_oblique_geometry_and_bands_by_hand():
    rng = np.random.default_rng(1)
    gx = np.arange(40) + 0.5
    true_plane = np.tile(-0.2 * gx, (40, 1))                 # 0 to 8 m deep across x
    dsm = _plane(true_plane / 1.46)                          # oblique rays: deeper than 1.34 predicts
    xy = rng.uniform(1, 39, (60, 2))
    real = 0.2 * xy[:, 0] + rng.normal(0, 0.03, 60)
    xyz = np.column_stack([xy, -real])
    pairs = pair_depths([f"p{i}" for i in range(60)], xyz, dsm, 0.0)
    assert len(pairs.apparent) == 60 and np.allclose(pairs.apparent, 0.2 * xy[:, 0] / 1.46)
    cv = cross_validate(pairs, trials=200, seed=3)
    m = cv["methods"]
    assert m["3"]["rmse_mean"] < m["2"]["rmse_mean"] < m["1"]["rmse_mean"]
    assert m["3"]["c_mean"] == pytest.approx(1.46, abs=0.02) and m["1"]["me_mean"] > 0
    e = np.array([0.1, -0.3, 0.2, 0.5])
    d = np.array([0.5, 0.7, 1.5, 9.0])
    b = depth_bands(d, e)
    assert [x["band"] for x in b] == ["0-1 m", "1-2 m", "8-12 m"]
    assert b[0]["rmse"] == pytest.approx(np.sqrt((0.01 + 0.09) / 2)) and b[0]["max_abs"] == pytest.approx(0.3)
    assert b[0]["rmse_pct_depth"] == pytest.approx(100 * b[0]["rmse"] / 0.6)
    elev, depth = apply_factor(_plane(np.array([[1.0, -2.0]])), 0.0, 1.5)
    assert np.allclose(elev.data, [[1.0, -3.0]]) and np.isnan(depth.data[0, 0]) and depth.data[0, 1] == 3.0


def test_depths_given_positive_are_detected_and_outside_points_listed():
    dsm = _plane(-3.0)
    xyz = np.array([[5.0, 5.0, 4.0], [6, 6, 4.2], [7, 7, 3.9], [8, 8, 4.1], [500.0, 5.0, 4.0]])
    ids = ["a", "b", "c", "d", "far"]
    with pytest.raises(InputError, match="look like depths"):
        pair_depths(ids, xyz, dsm, 0.0, path="cps.csv")
    p = pair_depths(ids, xyz, dsm, 0.0, depths_positive=True)
    assert p.outside == ["far"] and np.allclose(p.real, [4.0, 4.2, 3.9, 4.1]) and np.allclose(p.apparent, 3.0)


def test_iho_tvu_and_regression_by_hand():
    res = iho_s44(np.array([10.0, 10.0]), np.array([0.2, 0.4]))
    assert res["Exclusive"]["share_within"] == 0.0           # TVU = sqrt(0.15² + 0.075²) = 0.168
    assert res["Special"]["share_within"] == 0.5             # TVU = 0.261
    assert res["1a"]["share_within"] == 1.0 and res["2"]["a"] == 1.0
    reg = regression(np.array([1.0, 2.0, 3.0]), np.array([0.12, 0.22, 0.32]))
    assert reg["slope"] == pytest.approx(0.1) and reg["intercept"] == pytest.approx(0.02) and reg["r2"] == pytest.approx(1.0)


def test_kd_tree_is_exact_and_cloud_comparison_streams(tmp_path):
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 50, (3000, 3))
    q = rng.uniform(0, 50, (500, 3))
    idx, d = NearestNeighbours(pts).query(q)
    brute = np.linalg.norm(q[:, None] - pts[None], axis=2)
    nn = NearestNeighbours(pts)
    assert nn.exact and np.allclose(d, brute.min(axis=1), atol=1e-9) and np.array_equal(idx, brute.argmin(axis=1))
    dsm = _plane(-2.0)
    cloud = np.column_stack([rng.uniform(1, 39, 1000), rng.uniform(1, 39, 1000), np.full(1000, -2.5)])
    res = against_cloud(dsm, [cloud[:300], cloud[300:]], 0.0)
    assert res["points"] == 1000 and res["over_dsm"] == 1000
    assert res["seabed"]["me"] == pytest.approx(0.5) and res["c2c_seabed"]["max_abs"] <= np.sqrt(0.5 + 0.25) + 1e-6
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales = [0.001] * 3
    las.x, las.y, las.z = cloud[:, 0], cloud[:, 1], cloud[:, 2]
    las.write(str(tmp_path / "ref.laz"))
    from bathywarp.core.references import iter_cloud

    chunks = list(iter_cloud(str(tmp_path / "ref.laz"), chunk=256))
    assert len(chunks) == 4 and np.allclose(np.concatenate(chunks), cloud, atol=1e-3)


def test_checkpoint_evaluation_and_html_report(tmp_path):
    ref = _plane(np.linspace(2.0, -6.0, 40)[None, :].repeat(40, axis=0), crs="EPSG:32633")
    dsm = ref.with_data(np.where(ref.data < 0, ref.data * 0.75, ref.data))
    write_geotiff(dsm, str(tmp_path / "dsm.tif"))
    write_geotiff(ref, str(tmp_path / "ref.tif"))
    rng = np.random.default_rng(4)
    xy = rng.uniform(1, 39, (30, 2))
    z = ref.sample(xy[:, 0], xy[:, 1])
    (tmp_path / "cp.csv").write_text("id,x,y,z\n" + "".join(f"p{i},{a},{b},{c}\n" for i, (a, b, c) in
                                                            enumerate(zip(xy[:, 0], xy[:, 1], z))) + "off,900,5,1\n")
    res = at_checkpoints(dsm, [f"p{i}" for i in range(30)], np.column_stack([xy, z]), 0.0)
    sea = z < 0
    assert res["seabed"]["n"] == int(sea.sum()) and res["seabed"]["me"] == pytest.approx(np.mean(-0.25 * z[sea]))
    assert res["land"]["rmse"] == pytest.approx(0.0, abs=1e-9)
    report = tmp_path / "r.html"
    out = evaluate_all([str(tmp_path / "dsm.tif")], None, str(tmp_path / "cp.csv"), str(tmp_path / "ref.tif"), None,
                       0.0, str(report))
    assert out["dsms"]["dsm"]["checkpoints"]["seabed"]["n"] == res["seabed"]["n"]
    text = report.read_text()
    assert "<svg" in text and "data:image/png;base64," in text and "IHO Special" in text and "off" in text
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["dsms"]["dsm"]["checkpoints"]["outside"] == ["off"]
    assert data["dsms"]["dsm"]["raster"]["seabed"]["regression"]["slope"] == pytest.approx(0.25, abs=1e-6)
    write_geotiff(ref.with_data(ref.data), str(tmp_path / "ref2.tif"))
    other = Raster(ref.data, 0, 40, 1, 1, crs="EPSG:32634")
    write_geotiff(other, str(tmp_path / "ref_other.tif"))
    with pytest.raises(InputError, match="EPSG:32634"):
        evaluate_all([str(tmp_path / "dsm.tif")], None, None, str(tmp_path / "ref_other.tif"), None, 0.0, None)


def test_per_point_camera_correction_recovers_an_analytic_point():
    """A true point T at a cell centre, 4 m deep; the ray from the camera refracts at S to T (found by
    bisection on Snell's law); the apparent point A lies above T on the straight extension of the
    incident ray (Dietrich's geometry). With one camera the correction is exact."""
    n, height, depth = 1.34, 50.0, 4.0
    cell = 0.5
    dsm = Raster(np.zeros((21, 21)), 0.0, 10.5, cell, cell)
    tx, ty = dsm.x_centres()[15], dsm.y_centres()[4]
    c = np.array([tx - 14.0, ty - 6.0, height])
    big_r = float(np.hypot(tx - c[0], ty - c[1]))
    lo, hi = 0.0, big_r
    for _ in range(200):                                   # n1 sin(alpha) = n sin(beta) for the entry radius
        r_s = 0.5 * (lo + hi)
        f = r_s / np.hypot(r_s, height) - n * (big_r - r_s) / np.hypot(big_r - r_s, depth)
        lo, hi = (r_s, hi) if f < 0 else (lo, r_s)
    apparent = -(big_r - r_s) * height / r_s
    dsm = dsm.with_data(np.full((21, 21), apparent))
    cam = Camera("PINHOLE", 4000, 3000, [2000.0, 2000.0, 2000.0, 1500.0])
    block = Block({1: cam}, [BlockImage("a", 1, Pose(np.diag([1.0, -1.0, -1.0]), c))])
    out, used = per_point_correction(dsm, block, 0.0, n)
    assert used.data[4, 15] == 1 and out.data[4, 15] == pytest.approx(-depth, abs=1e-9)
    assert abs(apparent) < depth / 1.34                    # off nadir: shallower than nadir refraction says


def test_text_clouds_stream_in_chunks(tmp_path):
    from bathywarp.core.io_pointcloud import read_xyz
    from bathywarp.core.references import iter_cloud

    pts = np.random.default_rng(5).uniform(0, 10, (2503, 3))
    (tmp_path / "c.xyz").write_text("x y z\n" + "".join(f"{a} {b} {c}\n" for a, b, c in pts))
    chunks = list(iter_cloud(str(tmp_path / "c.xyz"), chunk=1000, origin=np.array([1.0, 2.0, 3.0])))
    assert [len(c) for c in chunks] == [1000, 1000, 503]
    assert np.allclose(np.concatenate(chunks), pts - [1, 2, 3]) and np.allclose(read_xyz(tmp_path / "c.xyz"), pts)
    (tmp_path / "bad.xyz").write_text("1 2 3\n4 5 x\n")
    with pytest.raises(InputError, match="line 2"):
        list(iter_cloud(str(tmp_path / "bad.xyz")))
