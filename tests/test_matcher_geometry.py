"""The dense matcher's geometry: rectification and triangulation are exact."""
from __future__ import annotations

import numpy as np

from bathywarp.core.camera import Camera, Pose, project
from bathywarp.core.matcher import rectify, triangulate_disparity

DOWN = np.diag([1.0, -1.0, -1.0])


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


def test_rectification_maps_between_their_nodes_are_within_a_hundredth_of_a_pixel():
    """rect_map computes the maps exactly every RECT_MAP_STEP pixels and bilinearly between: against the exact
    per-pixel maps, under strong lens distortion (a 20 MP OPENCV camera, a wide FULL_OPENCV one) and tilted poses."""
    from bathywarp.core.matcher import RECT_MAP_STEP, rect_map, rectifying_rotation

    cams = [Camera("OPENCV", 2736, 1824, np.array([1825.0, 1826.0, 1370.0, 909.0, -0.12, 0.08, 0.001, -0.0015])),
            Camera("FULL_OPENCV", 1000, 750, np.array([620.0, 621.0, 502.0, 371.0, -0.28, 0.11, 0.0005, 0.0003,
                                                       -0.02, 0.01, 0.005, 0.002])),
            Camera("SIMPLE_RADIAL", 640, 480, np.array([500.0, 320.0, 240.0, -0.2]))]
    tilt = np.radians(4.0)
    rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    for cam in cams:
        a = Pose(DOWN, np.array([0.0, 0.0, 80.0]))
        b = Pose(rx @ DOWN, np.array([25.0, 3.0, 81.0]))
        rect = rectify(cam, a, cam, b, (70.0, 95.0))
        rot = rectifying_rotation(a, b)
        w, h = rect.size
        for k, pose in ((0, a), (1, b)):
            exact = rect_map(cam, pose, rot, rect.focal, rect.cx[k], rect.cy, w, h, step=1)
            fast = rect.maps[k]
            inside = (exact[0] > 0) & (exact[0] < cam.width - 1) & (exact[1] > 0) & (exact[1] < cam.height - 1)
            assert inside.mean() > 0.5
            err = np.hypot(fast[0] - exact[0], fast[1] - exact[1])[inside]
            assert err.max() < 0.01, (cam.model, k, float(err.max()))


def test_pixel_directions_are_the_rays_and_points_lie_on_them():
    from bathywarp.core.matcher import pixel_directions
    cam = Camera("OPENCV", 300, 200, np.array([260.0, 262.0, 150.5, 99.0, -0.05, 0.01, 0.0, 0.0]))
    a = Pose(DOWN, np.array([0.0, 0.0, 50.0]))
    b = Pose(DOWN, np.array([3.0, 7.0, 50.4]))
    rect = rectify(cam, a, cam, b, (45.0, 60.0))
    w, h = rect.size
    rng = np.random.default_rng(4)
    cols, rows = rng.integers(0, w, 500), rng.integers(0, h, 500)
    for which in (0, 1):
        by_col, by_row = pixel_directions(rect, which)
        expect = rect.rays(cols.astype(float), rows.astype(float), which)
        assert np.allclose(by_col[:, cols] + by_row[:, rows], expect.T, rtol=0, atol=1e-14)
    # Every triangulated point lies on its left ray at the depth its disparity gives (closed form).
    disp = np.full((h, w), np.nan, np.float32)
    d = rng.uniform(-5.0, 5.0, 500).astype(np.float32)
    disp[rows, cols] = d
    pts = triangulate_disparity(rect, disp)
    assert pts.shape == (len(set(zip(rows.tolist(), cols.tolist()))), 3) and pts.flags.c_contiguous
    r, c = np.nonzero(np.isfinite(disp))
    depth = rect.baseline * rect.focal / (disp[r, c].astype(float) + rect.cx[1] - rect.cx[0])
    loc = (pts - rect.centres[0]) @ rect.rotation
    assert np.allclose(loc[:, 2], depth, rtol=1e-12)
    assert np.allclose(rect.focal * loc[:, 0] / loc[:, 2] + rect.cx[0], c, atol=1e-8)
    assert np.allclose(rect.focal * loc[:, 1] / loc[:, 2] + rect.cy, r, atol=1e-8)
