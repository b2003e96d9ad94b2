"""Two-media projection (core.twomedia) against rays traced by Fermat's principle.

The reference minimises the optical path |C − S| + n·|S − P| over S = (x, y, z_w) in
two dimensions with scipy (Nelder-Mead, then the 2-D stationarity condition solved
by scipy's root finder): it never assumes that S lies in the vertical plane through
C and P, nor uses the 1-D Snell equation of the code under test.
"""
import numpy as np
import pytest
from scipy.optimize import minimize, root
from scipy.spatial.transform import Rotation

from bathywarp.core.camera import Camera, Pose, project
from bathywarp.core.errors import SettingsError
from bathywarp.core.twomedia import (point_at_depth, project_two_media, refracted_rays,
                                     refracted_surface_point, surface_radius)

Z_W, N = 1.5, 1.3408


def fermat_surface_point(c, p, z_w, n):
    """Surface point of least optical path from ``c`` (air) to ``p`` (water), in 2-D."""
    def path(s):
        q = np.array([s[0], s[1], z_w])
        return np.linalg.norm(q - c) + n * np.linalg.norm(p - q)

    def grad(s):
        q = np.array([s[0], s[1], z_w])
        return ((q - c) / np.linalg.norm(q - c) + n * (q - p) / np.linalg.norm(p - q))[:2]

    rough = minimize(path, 0.5 * (c[:2] + p[:2]), method="Nelder-Mead",
                     options={"xatol": 1e-9, "fatol": 1e-12, "maxiter": 20000})
    fine = root(grad, rough.x, jac=None, method="hybr", options={"xtol": 1e-15})
    assert np.linalg.norm(grad(fine.x)) < 1e-12
    return np.array([fine.x[0], fine.x[1], z_w])


def random_camera_pose(rng):
    """A tilted, roughly nadir camera with lens distortion, 20-120 m above the water."""
    cam = Camera("OPENCV", 1200, 900, np.array([1000.0, 1002.0, 601.3, 448.7, -0.05, 0.01, 1e-4, -2e-4]))
    rot = Rotation.from_rotvec(rng.normal(0.0, 0.15, 3)).as_matrix()
    nadir = np.diag([1.0, -1.0, -1.0])
    centre = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), Z_W + rng.uniform(20, 120)])
    return cam, Pose(nadir @ rot, centre)


def seen_points(cam, pose, rng, count):
    """Points under water whose refracted image falls inside the photo."""
    px = rng.uniform([50, 50], [cam.width - 50, cam.height - 50], (count, 2))
    depth = rng.uniform(0.05, 15.0, count)
    return point_at_depth(cam, pose, px, Z_W, N, Z_W - depth), px


def test_projection_matches_fermat_traced_rays():
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(8):
        cam, pose = random_camera_pose(rng)
        pts, _ = seen_points(cam, pose, rng, 25)
        ref = np.array([fermat_surface_point(pose.centre, p, Z_W, N) for p in pts])
        want = project(cam, pose, ref)
        got = project_two_media(cam, pose, pts, Z_W, N)
        worst = max(worst, float(np.max(np.abs(got - want))))
        assert np.allclose(refracted_surface_point(pose.centre, pts, Z_W, N), ref, rtol=0, atol=1e-9)
    assert worst < 1e-6


def test_round_trip_pixel_to_seabed_and_back():
    rng = np.random.default_rng(8)
    for _ in range(5):
        cam, pose = random_camera_pose(rng)
        pts, px = seen_points(cam, pose, rng, 2000)
        assert np.max(np.abs(project_two_media(cam, pose, pts, Z_W, N) - px)) < 1e-6
        hits, v = refracted_rays(cam, pose, px, Z_W, N)
        assert np.allclose(hits[:, 2], Z_W) and np.all(v[:, 2] < 0)


def test_snell_holds_at_the_surface_point():
    rng = np.random.default_rng(9)
    k = 100000
    c = np.column_stack([rng.uniform(-50, 50, k), rng.uniform(-50, 50, k), Z_W + rng.uniform(1, 200, k)])
    p = np.column_stack([rng.uniform(-100, 100, k), rng.uniform(-100, 100, k), Z_W - rng.uniform(0.01, 30, k)])
    s = refracted_surface_point(c, p, Z_W, N)
    assert np.all(s[:, 2] == Z_W)
    a, b = s - c, p - s
    sin1 = np.hypot(a[:, 0], a[:, 1]) / np.linalg.norm(a, axis=1)
    sin2 = np.hypot(b[:, 0], b[:, 1]) / np.linalg.norm(b, axis=1)
    # To rounding: P − S loses ~1e-16 of the coordinates' size (≤ 250 m) relative to its length.
    tol = 1e-12 + 16 * np.finfo(float).eps * N * 250.0 / np.linalg.norm(b, axis=1)
    assert np.all(np.abs(sin1 - N * sin2) <= tol)
    deep = p[:, 2] < Z_W - 1.0
    assert np.max(np.abs(sin1 - N * sin2)[deep]) < 1e-13
    # S lies between the nadirs of C and P, in their vertical plane.
    u = p[:, :2] - c[:, :2]
    w = s[:, :2] - c[:, :2]
    cross = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    assert np.max(np.abs(cross) / np.linalg.norm(u, axis=1) ** 2) < 1e-13
    t = np.einsum("ij,ij->i", u, w) / np.einsum("ij,ij->i", u, u)
    assert np.all((t >= 0) & (t <= 1))
    # The air ray is flatter than the straight line to P (it bends towards the normal in water).
    assert np.all(t >= (c[:, 2] - Z_W) / (c[:, 2] - p[:, 2]) - 1e-15)


def test_root_converges_in_extreme_geometry():
    # Grazing rays, near-surface points, very deep points, tiny and huge radial distances.
    h = np.array([0.01, 1.0, 100.0, 100.0, 5.0, 1e4, 50.0])
    d = np.array([50.0, 1e-9, 1e-6, 1e3, 5.0, 0.5, 20.0])
    r_ = np.array([1e3, 10.0, 1e4, 1e-9, 0.0, 1e4, 1e-300])
    r = surface_radius(h, d, r_, N)
    f = r / np.hypot(r, h) - N * (r_ - r) / np.hypot(r_ - r, d)
    assert np.all((r >= 0) & (r <= r_))
    # |f| is as small as rounding allows: f' · (a few ulps of the pair's size).
    fp = h**2 / np.hypot(r, h) ** 3 + N * d**2 / np.hypot(r_ - r, d) ** 3
    assert np.all(np.abs(f) <= 1e-14 * np.maximum(1.0, fp * (r_ + h + d)))
    assert r[4] == 0.0


def central_differences(fun, x, step=1e-6):
    return np.column_stack([(fun(x + e) - fun(x - e)) / (2 * step) for e in np.eye(x.size) * step])


def test_derivatives_match_finite_differences():
    rng = np.random.default_rng(12)
    cases = [(np.array([1.0, 2.0, 50.0]), np.array([1.0, 2.0, -3.0])),          # P below C's nadir
             (np.array([1.0, 2.0, 50.0]), np.array([1.0 + 1e-9, 2.0, -3.0])),   # almost
             (np.array([1.0, 2.0, 50.0]), np.array([30.0, 2.0, -1e-3])),        # just under the surface
             (np.array([1.0, 2.0, 50.0]), np.array([30.0, 2.0, 1.0]))]          # land: S = P
    cases += [(np.array([*rng.uniform(-40, 40, 2), Z_W + rng.uniform(5, 150)]),
               np.array([*rng.uniform(-80, 80, 2), Z_W - rng.uniform(0.1, 20)])) for _ in range(20)]
    for c, p in cases:
        s, ds_dc, ds_dp = refracted_surface_point(c, p, Z_W, N, jacobian=True)
        assert np.array_equal(s, refracted_surface_point(c, p, Z_W, N))
        num_c = central_differences(lambda x: refracted_surface_point(x, p, Z_W, N), c)
        num_p = central_differences(lambda x: refracted_surface_point(c, x, Z_W, N), p)
        # Central differences of S (≤ 100 m, ~1e-14 m of rounding) over 1e-6 m carry ~1e-8 of noise.
        assert np.allclose(ds_dc, num_c, rtol=0, atol=1e-7)
        assert np.allclose(ds_dp, num_p, rtol=0, atol=1e-7)
    # Vectorised: the same derivatives as one by one.
    cs, ps = np.array([c for c, _ in cases]), np.array([p for _, p in cases])
    _, all_c, all_p = refracted_surface_point(cs, ps, Z_W, N, jacobian=True)
    assert np.allclose(all_c[7], refracted_surface_point(cs[7], ps[7], Z_W, N, jacobian=True)[1], atol=1e-15)


def test_nadir_point_and_point_at_the_surface():
    cam, pose = Camera("PINHOLE", 800, 600, np.array([700.0, 700.0, 400.0, 300.0])), \
        Pose(np.diag([1.0, -1.0, -1.0]), np.array([3.0, -2.0, 60.0]))
    below = np.array([[3.0, -2.0, -4.0]])
    assert np.array_equal(refracted_surface_point(pose.centre, below, 0.0, N), [[3.0, -2.0, 0.0]])
    assert np.allclose(project_two_media(cam, pose, below, 0.0, N), [[400.0, 300.0]], atol=1e-12)
    on = np.array([[10.0, 5.0, 0.0]])
    assert np.array_equal(refracted_surface_point(pose.centre, on, 0.0, N), on)
    # Just below the surface the projection tends to the straight one (continuous at the plane).
    near = np.array([[10.0, 5.0, -1e-9]])
    assert np.allclose(project_two_media(cam, pose, near, 0.0, N), project(cam, pose, on), atol=1e-6)


def test_land_points_project_straight():
    rng = np.random.default_rng(10)
    cam, pose = random_camera_pose(rng)
    land = np.column_stack([rng.uniform(-30, 30, 500), rng.uniform(-30, 30, 500), Z_W + rng.uniform(0, 10, 500)])
    assert np.array_equal(project_two_media(cam, pose, land, Z_W, N), project(cam, pose, land))
    mixed = np.concatenate([land, land - [0, 0, 12.0]])
    got = project_two_media(cam, pose, mixed, Z_W, N)
    assert np.array_equal(got[:500], project(cam, pose, land))
    # Seabed points appear further from the nadir than their straight projection would put them.
    straight = project(cam, pose, mixed[500:])
    nadir = project(cam, pose, [[*pose.centre[:2], Z_W]])[0]
    assert np.all(np.linalg.norm(got[500:] - nadir, axis=1) >= np.linalg.norm(straight - nadir, axis=1) - 1e-9)


def test_broadcasting_shapes():
    rng = np.random.default_rng(11)
    c = np.array([0.0, 0.0, 50.0])
    p = np.concatenate([rng.uniform(-9, 9, (4, 6, 2)), -np.ones((4, 6, 1))], axis=-1)
    s = refracted_surface_point(c, p, 0.0, N)
    assert s.shape == (4, 6, 3)
    one = refracted_surface_point(c, p[1, 2], 0.0, N)
    assert one.shape == (3,) and np.allclose(one, s[1, 2])


@pytest.mark.parametrize("z", [60.0, 61.0])
def test_camera_at_or_below_the_water_is_refused(z):
    cam = Camera("PINHOLE", 800, 600, np.array([700.0, 700.0, 400.0, 300.0]))
    pose = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 60.0]))
    with pytest.raises(SettingsError):
        project_two_media(cam, pose, [[1.0, 1.0, 50.0]], z, N)
    with pytest.raises(SettingsError):
        refracted_surface_point([[0, 0, 70.0], [0, 0, z - 1]], [[1.0, 1.0, 0.0]], z, N)
