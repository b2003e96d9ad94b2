"""Core pieces of the correction loop and the add-on, without Blender: analytic cases and round trips."""
from __future__ import annotations

import numpy as np
import pytest

from bathywarp.core.accuracy import compare_surfaces
from bathywarp.core.convergence import surface_change
from bathywarp.core.block import Block, BlockImage
from bathywarp.core.camera import Camera, Pose, project
from bathywarp.core.checkpoints import read_checkpoints, write_checkpoints
from bathywarp.core.errors import InputError, SettingsError
from bathywarp.core.io_metashape import read_metashape_xml, write_metashape_xml
from bathywarp.core.jpeg_meta import metadata_segments, with_metadata
from bathywarp.core.matcher import rectify, triangulate_disparity
from bathywarp.core.meshgrid import auto_stride, raster_mesh
from bathywarp.core.photos import read_photo, undistorted
from bathywarp.core.pipeline import CorrectionSettings
from bathywarp.core.profile import densify, plot_profile, sample_profile, write_profile_csv
from bathywarp.core.raster import Raster
from bathywarp.sim.scene import FlightPlan, make_survey
from bathywarp.core.surface import WaterSurface
from bathywarp.core.viz import colour_map, surface_colours

DOWN = np.diag([1.0, -1.0, -1.0])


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


def test_checkpoints_read_write_and_errors(tmp_path):
    p = tmp_path / "cp.csv"
    write_checkpoints(p, [("a", 1.0, 2.0, -3.0), ("b", 4.0, 5.0, 6.0)], origin=np.array([100.0, 200.0, 0.0]))
    cp = read_checkpoints(p, origin=np.array([100.0, 200.0, 0.0]))
    assert cp.ids == ["a", "b"] and np.allclose(cp.xyz, [[1, 2, -3], [4, 5, 6]])
    (tmp_path / "semi.txt").write_text("p1;10.5;20;1\np2;11;21;2\n")
    assert np.allclose(read_checkpoints(tmp_path / "semi.txt").xyz[:, 0], [10.5, 11])
    (tmp_path / "dup.csv").write_text("id,x,y,z\na,1,2,3\na,1,2,3\n")
    with pytest.raises(InputError, match="line 3: duplicate"):
        read_checkpoints(tmp_path / "dup.csv")
    (tmp_path / "bad.csv").write_text("id,x,y,z\na,1,2,3\nb,1,x,3\n")
    with pytest.raises(InputError, match="line 3"):
        read_checkpoints(tmp_path / "bad.csv")


def test_jpeg_metadata_is_carried_byte_for_byte():
    exif = b"\xff\xe1\x00\x10Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08"
    icc = b"\xff\xe2\x00\x06ICC\x00"
    original = b"\xff\xd8" + exif + icc + b"\xff\xdb\x00\x04\x00\x00" + b"\xff\xda\x00\x02data\xff\xd9"
    assert metadata_segments(original) == [exif, icc]
    encoded = b"\xff\xd8\xff\xe0\x00\x04JF\xff\xdb\x00\x04\x00\x00\xff\xda\x00\x02x\xff\xd9"
    out = with_metadata(encoded, [exif, icc])
    assert out.startswith(b"\xff\xd8\xff\xe0\x00\x04JF" + exif + icc) and out.endswith(encoded[8:])
    assert metadata_segments(b"not a jpeg") == []


def test_grid_mesh_drops_nodata_and_faces_up():
    data = np.arange(12, dtype=float).reshape(3, 4)
    data[1, 1] = np.nan
    r = Raster(data, 10.0, 20.0, 0.5, 0.5)
    m = raster_mesh(r)
    assert len(m.vertices) == 11 and len(m.quads) == 2          # only the two quads not touching the hole
    assert np.allclose(m.vertices[0], [10.25, 19.75, 0.0])
    v = m.vertices[m.quads[:, :3]]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 1])
    assert np.all(normal[:, 2] > 0)
    big = Raster(np.zeros((3000, 3000)), 0, 0, 1, 1)
    assert auto_stride(big, 2_000_000) == 3 and auto_stride(r) == 1


def test_profile_sampling_plot_and_csv(tmp_path):
    d, xy = densify([(0, 0), (3, 4), (3, 10)], 1.0)
    assert d[-1] == pytest.approx(11.0) and 5.0 in d and np.allclose(xy[d == 5.0], [[3, 4]])
    xs = np.arange(40) * 0.5 + 0.25
    ys = 20 - (np.arange(40) * 0.5 + 0.25)
    gx, gy = np.meshgrid(xs, ys)
    plane = Raster(0.3 * gx - 0.2 * gy + 1.0, 0.0, 20.0, 0.5, 0.5)
    p = sample_profile({"plane": plane}, [(1, 1), (15, 12)], 0.25, water_level=0.5)
    assert np.allclose(p.heights["plane"], 0.3 * p.xy[:, 0] - 0.2 * p.xy[:, 1] + 1.0, atol=1e-9)
    write_profile_csv(p, tmp_path / "p.csv")
    rows = (tmp_path / "p.csv").read_text().splitlines()
    assert rows[0] == "distance,x,y,plane,water_level" and len(rows) == len(p.distance) + 1
    plot_profile(p, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 5000
    with pytest.raises(SettingsError):
        densify([(0, 0)], 1.0)


def test_colours():
    rgba = colour_map([0.0, 1.0, np.nan], 0.0, 1.0)
    assert np.allclose(rgba[0, :3], [0.267, 0.005, 0.329]) and np.allclose(rgba[1, :3], [0.993, 0.906, 0.144])
    assert np.allclose(rgba[2, :3], 0.5)
    z = np.array([-2.0, -1.0, 1.0, 2.0])
    dep = surface_colours(z, "depth", 0.0)
    assert np.allclose(dep[2:, :3], 0.8)                                   # land is grey in depth mode
    ch = surface_colours(z, "change", 0.0, other=z)                         # no change: the middle of the map
    assert np.allclose(ch[:, :3], 0.969)


def test_rectification_and_triangulation_are_exact():
    cam = Camera("OPENCV", 600, 400, np.array([520.0, 520.0, 301.0, 199.0, -0.05, 0.01, 0.0, 0.0]))
    a = Pose(DOWN, np.array([0.0, 0.0, 50.0]))
    tilt = np.radians(3.0)
    rz = np.array([[np.cos(tilt), -np.sin(tilt), 0], [np.sin(tilt), np.cos(tilt), 0], [0, 0, 1]])
    b = Pose(rz @ DOWN, np.array([1.0, 14.0, 50.5]))
    rect = rectify(cam, a, cam, b, (45.0, 60.0))
    point = np.array([2.0, 6.0, -3.0])
    loc = (point - rect.centres[0]) @ rect.rotation                          # in the rectified frame of the left
    loc_r = (point - rect.centres[1]) @ rect.rotation
    u_l, v_l = rect.focal * loc[:2] / loc[2] + [rect.cx[0], rect.cy]
    u_r, v_r = rect.focal * loc_r[:2] / loc_r[2] + [rect.cx[1], rect.cy]
    assert abs(v_l - v_r) < 1e-9                                             # epipolar lines are rows
    # The maps send the rectified pixel to where the photo sees the point (OpenCV pixels).
    col, row = int(round(u_l)), int(round(v_l))
    for k, pose, u in ((0, a, u_l), (1, b, u_r)):
        mx, my = rect.maps[k]
        c = int(round(u))
        ray_pt = rect.centres[k] + np.array([(c - rect.cx[k]) / rect.focal, (row - rect.cy) / rect.focal, 1.0]) @ rect.rotation.T
        expect = project(cam, pose, ray_pt[None])[0] - 0.5
        assert np.allclose([mx[row, c], my[row, c]], expect, atol=1e-3)
    disp = np.full((rect.size[1], rect.size[0]), np.nan, np.float32)
    disp[row, col] = u_l - u_r - (u_l - col)                                # the disparity at that pixel
    straight = triangulate_disparity(rect, disp)
    ray_l = rect.rays(np.array([float(col)]), np.array([float(row)]), 0)[0]
    assert np.linalg.norm(np.cross(straight[0] - rect.centres[0], ray_l)) / np.linalg.norm(ray_l) < 1e-6
    assert abs((straight[0] - rect.centres[0]) @ rect.rotation[:, 2] - loc[2]) < 0.2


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


def test_photo_size_is_checked_and_pinhole_undistortion_is_identity(tmp_path):
    import cv2

    img = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    with pytest.raises(InputError, match="60x40 but its camera is 64x48"):
        read_photo(str(tmp_path / "a.png"), Camera("PINHOLE", 64, 48, [50, 50, 32, 24]))
    pin, same = undistorted(Camera("PINHOLE", 60, 40, [50, 50, 30, 20]), img)
    assert same is img and pin.model == "PINHOLE"
    cam = Camera("OPENCV", 60, 40, [50, 50, 30, 20, -0.2, 0, 0, 0])
    yy, xx = np.mgrid[0:40, 0:60].astype(float)
    img = np.clip(128 + 60 * np.sin(xx / 5.0) + 50 * np.cos(yy / 4.0), 0, 255).astype(np.uint8)
    pin, und = undistorted(cam, img)
    assert und.shape == img.shape and np.allclose(pin.params, [50, 50, 30, 20])
    # A pixel of the undistorted image shows what the distorted photo shows at the distorted position.
    xy = np.array([[55.5, 36.5]])
    src = cam.img_from_cam(np.column_stack([(xy - [30, 20]) / 50, [[1.0]]]))[0]
    expect = cv2.getRectSubPix(img.astype(np.float32), (1, 1), tuple(float(v) for v in src - 0.5))[0, 0]
    assert abs(float(und[36, 55]) - expect) < 2.0 and abs(src[0] - 55.5) > 1.0     # it did move


def test_terrain_truth_raster_and_water_geometry():
    plan = FlightPlan(width=200, height_px=150, strips=1, photos_per_strip=2, attitude_sigma_deg=0.0)
    s = make_survey(plan, 1.34, land_height=3.0, max_depth=6.0)
    r = s.terrain.raster(s.extent, plan.gsd)
    assert r.cell == plan.gsd and np.nanmax(r.data) > 2.0 and np.nanmin(r.data) < -5.0
    gx, gy = np.meshgrid(r.x_centres(), r.y_centres())
    assert np.allclose(r.data, s.terrain.height(gx, gy))
    WaterSurface.horizontal(plan.water_level).check_cameras_above(s.block.centres)


def test_flight_plan_geometry():
    plan = FlightPlan(height=100.0, overlap=80, sidelap=60, strips=2, photos_per_strip=3, width=1000, height_px=750,
                      attitude_sigma_deg=0.0)
    s = make_survey(plan, 1.34)
    c = s.block.centres
    assert np.allclose(np.diff(c[:3, 1]), plan.base()) and np.isclose(c[3, 0] - c[0, 0], plan.spacing())
    assert np.isclose(plan.base(), 0.2 * 750 * plan.gsd) and np.allclose(c[:, 2], 100.0)
    im = s.block.images[0]
    assert np.allclose(im.pose.rotation[:, 2], [0, 0, -1])          # looks straight down
    assert np.allclose(im.pose.rotation[:, 1], [0, -1, 0])          # image up = flight direction (+y)
    assert np.allclose(s.block.images[3].pose.rotation[:, 1], [0, 1, 0])   # the next strip flies back
    with pytest.raises(Exception, match="overlap"):
        FlightPlan(overlap=100)


def test_photo_sizes_are_read_from_headers(tmp_path):
    import cv2

    from bathywarp.core.photos import check_photo_size, photo_size

    img = np.zeros((37, 53, 3), np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    exif = b"\xff\xe1\x00\x10Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08"
    (tmp_path / "a.jpg").write_bytes(buf.tobytes()[:2] + exif + buf.tobytes()[2:])
    cv2.imwrite(str(tmp_path / "b.png"), img[..., 0].astype(np.uint16))
    cv2.imwrite(str(tmp_path / "c.tif"), img)
    assert photo_size(str(tmp_path / "a.jpg")) == (53, 37) and photo_size(str(tmp_path / "b.png")) == (53, 37)
    assert photo_size(str(tmp_path / "c.tif")) is None
    with pytest.raises(InputError, match="53x37 but its camera is 50x40"):
        check_photo_size(str(tmp_path / "c.tif"), Camera("PINHOLE", 50, 40, [40, 40, 25, 20]))
    with pytest.raises(InputError, match="a.jpg.*53x37"):
        check_photo_size(str(tmp_path / "a.jpg"), Camera("PINHOLE", 50, 40, [40, 40, 25, 20]))
    check_photo_size(str(tmp_path / "b.png"), Camera("PINHOLE", 53, 37, [40, 40, 26.5, 18.5]))
