"""The photo warp's forward map against closed-form refraction over a flat seabed, and its inverse."""
import numpy as np
import pytest

from bathywarp.core.camera import Camera, Pose
from bathywarp.core.errors import SettingsError
from bathywarp.core.raster import Raster
from bathywarp.core.raycast import RaycastGrid
from bathywarp.core.surface import WaterSurface
from bathywarp.core.warp import forward_map, invert_map, warp_image

W, H, F = 400, 300, 350.0
CAM = Camera("PINHOLE", W, H, [F, F, W / 2, H / 2])
DOWN = np.diag([1.0, -1.0, -1.0])  # camera looking straight down, image x = world x


def flat_seabed(z, size=400.0, cell=0.5):
    n = int(size / cell)
    return RaycastGrid(Raster(np.full((n, n), z), -size / 2, size / 2, cell, cell))


def snell_radius(r_img, height, depth, n):
    """Closed form: normalised radius of the true point for a pixel at normalised radius r_img."""
    tan_a = r_img
    sin_b = np.sin(np.arctan(tan_a)) / n
    r_ground = height * tan_a + depth * sin_b / np.sqrt(1 - sin_b**2)
    return r_ground / (height + depth)


@pytest.mark.parametrize("depth", [1.0, 6.0])
def test_snell_mode_matches_closed_form(depth):
    h, n = 60.0, 1.34
    pose = Pose(DOWN, [0.0, 0.0, h])
    fwd = forward_map(CAM, pose, flat_seabed(-depth), WaterSurface.horizontal(0.0), n, "snell", step=25)
    gx, gy = np.meshgrid(fwd.xs, fwd.ys)
    x, y = (gx - W / 2) / F, (gy - H / 2) / F
    r = np.hypot(x, y)
    scale = np.where(r > 0, snell_radius(r, h, depth, n) / np.where(r > 0, r, 1), 1 / 1.0)
    expect = np.stack([W / 2 + x * scale * F, H / 2 + y * scale * F], axis=-1)
    assert fwd.moved.all()
    assert np.max(np.abs(fwd.target - expect)) < 1e-6
    # Every pixel moves towards the principal point: the photo shrinks (000 §2.2).
    assert np.all(np.hypot(*(fwd.target - [W / 2, H / 2]).T.swapaxes(1, 2)) <= np.hypot(gx - W / 2, gy - H / 2) + 1e-9)


def test_paper_mode_is_equation_12():
    h, depth, n = 80.0, 4.0, 1.3408
    pose = Pose(DOWN, [0.0, 0.0, h])
    fwd = forward_map(CAM, pose, flat_seabed(-depth), WaterSurface.horizontal(0.0), n, "paper", step=50)
    p_water = depth / (h + depth)
    shrink = 1.0 / ((1 - p_water) + p_water * n)
    gx, gy = np.meshgrid(fwd.xs, fwd.ys)
    expect = np.stack([W / 2 + (gx - W / 2) * shrink, H / 2 + (gy - H / 2) * shrink], axis=-1)
    assert np.max(np.abs(fwd.target - expect)) < 1e-6


def test_land_and_missing_dsm_do_not_move():
    pose = Pose(DOWN, [0.0, 0.0, 50.0])
    fwd = forward_map(CAM, pose, flat_seabed(2.0), WaterSurface.horizontal(0.0), 1.34, "snell", step=40)
    assert not fwd.moved.any() and np.allclose(fwd.displacement, 0.0)
    small = RaycastGrid(Raster(np.full((10, 10), -3.0), -2.5, 2.5, 0.5, 0.5))  # covers the centre only
    fwd = forward_map(CAM, pose, small, WaterSurface.horizontal(0.0), 1.34, "snell", step=10)
    assert 0 < fwd.counts["submerged"] < fwd.counts["grid"] and fwd.counts["no_dsm"] > 0


def test_inverse_round_trip_and_image_warp():
    h, depth, n = 40.0, 5.0, 1.34
    pose = Pose(DOWN, [3.0, -2.0, h])
    fwd = forward_map(CAM, pose, flat_seabed(-depth), WaterSurface.horizontal(0.0), n, "snell", step=10)
    inv = invert_map(fwd)
    assert inv.residual.max() < 0.01
    # A bright dot at a known pixel lands where the forward map sends it.
    img = np.zeros((H, W), np.float32)
    src = np.array([305.0, 225.0])  # COLMAP coordinates of the dot's centre (a grid node)
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    img += np.exp(-((xx - src[0]) ** 2 + (yy - src[1]) ** 2) / (2 * 2.0**2)).astype(np.float32)
    out = warp_image(img, inv)
    wsum = out.sum()
    centroid = np.array([(out * xx).sum() / wsum, (out * yy).sum() / wsum])
    i, j = np.argmin(np.abs(fwd.ys - src[1])), np.argmin(np.abs(fwd.xs - src[0]))
    assert fwd.xs[j] == src[0] and fwd.ys[i] == src[1]
    assert np.allclose(centroid, fwd.target[i, j], atol=0.05)
    # The shrunken photo leaves its border uncovered: black there.
    assert out[0, 0] == 0.0 and out.shape == img.shape


def test_bad_settings():
    pose = Pose(DOWN, [0.0, 0.0, 50.0])
    with pytest.raises(SettingsError, match="mode"):
        forward_map(CAM, pose, flat_seabed(-3.0), WaterSurface.horizontal(0.0), 1.34, "magic")
    with pytest.raises(SettingsError, match="outside"):
        forward_map(CAM, pose, flat_seabed(-3.0), WaterSurface.horizontal(0.0), 1.8)
    with pytest.raises(SettingsError, match="above every camera"):
        forward_map(CAM, pose, flat_seabed(-3.0), WaterSurface.horizontal(60.0), 1.34)
