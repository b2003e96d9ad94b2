"""Ray-DSM intersection against analytic surfaces, and its per-ray statuses."""
import numpy as np
import pytest

from bathywarp.core.raster import Raster
from bathywarp.core.raycast import HIT, LEFT_GRID, MISS, NODATA, RaycastGrid


def grid(f, n=300, cell=0.1, x0=0.0, y0=30.0):
    xs = x0 + (np.arange(n) + 0.5) * cell
    ys = y0 - (np.arange(n) + 0.5) * cell
    X, Y = np.meshgrid(xs, ys)
    return Raster(f(X, Y), x0, y0, cell, cell)


def rays_from(origin, n, spread, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-spread, spread, (n, 2))
    d = np.column_stack([np.tan(a[:, 0]), np.tan(a[:, 1]), -np.ones(n)])
    return np.broadcast_to(origin, (n, 3)), d / np.linalg.norm(d, axis=1, keepdims=True)


def test_plane_is_exact():
    plane = lambda X, Y: 1.0 + 0.2 * X - 0.1 * Y  # noqa: E731  (bilinear reproduces a plane)
    g = RaycastGrid(grid(plane))
    o, d = rays_from(np.array([15.0, 15.0, 40.0]), 20000, 0.35)
    h = g.intersect(o, d)
    assert h.hit.mean() > 0.95
    inner = lambda p: (p[:, 0] > 0.05) & (p[:, 0] < 29.95) & (p[:, 1] > 0.05) & (p[:, 1] < 29.95)  # noqa: E731
    ok = h.hit.copy()
    ok[ok] = inner(h.points[ok])  # the outer half cell is held flat, not extrapolated
    p = h.points[ok]
    # Analytic: z0 + t dz = 1 + 0.2 (x0 + t dx) - 0.1 (y0 + t dy).
    t = (1.0 + 0.2 * o[ok, 0] - 0.1 * o[ok, 1] - o[ok, 2]) / (d[ok, 2] - 0.2 * d[ok, 0] + 0.1 * d[ok, 1])
    assert np.max(np.abs(h.t[ok] - t)) < 1e-8
    assert np.max(np.abs(p[:, 2] - plane(p[:, 0], p[:, 1]))) < 1e-8


def test_smooth_surface_height_within_one_percent_of_a_cell():
    f = lambda X, Y: -4.0 + 0.08 * X + 1.2 * np.sin(X / 4.0) * np.cos(Y / 5.0)  # noqa: E731
    cell = 0.1
    g = RaycastGrid(grid(f, cell=cell))
    for height, spread, seed in ((60.0, 0.05, 1), (20.0, 0.45, 2)):  # near nadir and oblique (up to 32°)
        o, d = rays_from(np.array([15.0, 15.0, height]), 50000, spread, seed)
        h = g.intersect(o, d)
        assert h.hit.mean() > 0.9
        p = h.points[h.hit]
        p = p[(p[:, 0] > 0.05) & (p[:, 0] < 29.95) & (p[:, 1] > 0.05) & (p[:, 1] < 29.95)]
        err = np.abs(p[:, 2] - f(p[:, 0], p[:, 1]))
        assert err.max() < 0.01 * cell


def test_first_intersection_of_an_occluding_ridge():
    # A wall 5 m high at x in [14, 16]: an oblique ray must stop on its face, not behind it.
    f = lambda X, Y: np.where(np.abs(X - 15.0) < 1.0, 5.0, 0.0)  # noqa: E731
    g = RaycastGrid(grid(f))
    o = np.array([[5.0, 15.0, 8.0]])
    d = np.array([[1.0, 0.0, -0.5]]) / np.linalg.norm([1.0, 0, -0.5])
    h = g.intersect(o, d)
    assert h.status[0] == HIT
    # The face rises between the cell centres 13.95 and 14.05; the ray is at z = 3.5 there.
    assert 13.95 < h.points[0, 0] < 14.05 and h.points[0, 2] == pytest.approx(3.5, abs=0.06)
    # A shallower ray clears the wall's face and lands on its top.
    d2 = np.array([[1.0, 0.0, -0.5]]) / np.linalg.norm([1.0, 0, -0.5])
    top = g.intersect(np.array([[5.0, 15.0, 10.0]]), d2)
    assert top.points[0, 2] == pytest.approx(5.0, abs=1e-9) and top.points[0, 0] == pytest.approx(15.0, abs=1e-8)


def test_statuses():
    f = lambda X, Y: np.zeros_like(X)  # noqa: E731
    ras = grid(f)
    data = ras.data.copy()
    data[100:200, 100:200] = np.nan
    g = RaycastGrid(ras.with_data(data))
    o = np.array([[15.0, 15.0, 10.0], [5.0, 25.0, 10.0], [5.0, 25.0, 10.0], [1.0, 15.0, 10.0], [50.0, 50.0, 10.0],
                  [5.0, 5.0, -3.0]])
    d = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, 1.0], [-1.0, 0, -0.1], [0, 0, -1.0], [0, 0, -1.0]])
    h = g.intersect(o, d / np.linalg.norm(d, axis=1, keepdims=True))
    assert h.status.tolist() == [NODATA, HIT, MISS, LEFT_GRID, LEFT_GRID, MISS]
    assert np.allclose(h.points[1], [5.0, 25.0, 0.0])
    assert np.all(np.isnan(h.points[[0, 2, 3, 4, 5]]))
    assert h.counts() == {"hit": 1, "miss": 2, "left the grid": 2, "hit nodata": 1}


def test_chunking_and_threads_agree():
    f = lambda X, Y: 0.3 * np.sin(X) + 0.2 * np.cos(Y)  # noqa: E731
    g = RaycastGrid(grid(f))
    o, d = rays_from(np.array([15.0, 15.0, 30.0]), 5000, 0.4, 5)
    a = g.intersect(o, d, chunk=5000, threads=1)
    b = g.intersect(o, d, chunk=333, threads=2)
    assert np.array_equal(a.status, b.status)
    assert np.allclose(a.t[a.hit], b.t[b.hit], atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tiny_rasters(n):
    r = Raster(np.full((n, n), 2.0), 0.0, float(n), 1.0, 1.0)
    h = RaycastGrid(r).intersect(np.array([[n / 2, n / 2, 10.0]]), np.array([[0, 0, -1.0]]))
    assert h.status[0] == HIT and h.points[0, 2] == pytest.approx(2.0)


def test_flat_dsm_every_ray_hits():
    # Regression: on a perfectly flat DSM the tile's min equals its max; every downward ray must hit.
    g = RaycastGrid(Raster(np.full((800, 800), -1.0), -200.0, 200.0, 0.5, 0.5))
    o, d = rays_from(np.array([0.0, 0.0, 60.0]), 20000, 0.6, 7)
    h = g.intersect(o, d)
    assert h.hit.all()
    assert np.allclose(h.points[:, 2], -1.0, atol=1e-9)


def test_search_limit_t_max():
    """A hit within t_max is the unlimited hit (same t); one past it is a miss, never 'left the grid'."""
    f = lambda X, Y: -4.0 + 0.08 * X + 1.2 * np.sin(X / 4.0) * np.cos(Y / 5.0)  # noqa: E731
    g = RaycastGrid(grid(f))
    o, d = rays_from(np.array([15.0, 15.0, 40.0]), 5000, 0.3, seed=3)
    full = g.intersect(o, 7.0 * d)                       # directions of any length: t is a distance
    assert full.hit.mean() > 0.9
    limit = np.where(np.arange(5000) % 2 == 0, full.t - 0.01, full.t + 0.01)
    got = g.intersect(o, 7.0 * d, t_max=np.nan_to_num(limit, nan=np.inf))
    within = full.hit & (np.arange(5000) % 2 == 1)
    past = full.hit & (np.arange(5000) % 2 == 0)
    assert np.array_equal(got.status[within], full.status[within])
    assert np.abs(got.t[within] - full.t[within]).max() < 1e-9
    assert (got.status[past] == MISS).all()
    assert np.array_equal(g.intersect(o, d, t_max=np.inf).status, g.intersect(o, d).status)
