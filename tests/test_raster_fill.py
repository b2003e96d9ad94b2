"""Filling nodata cells ring by ring (core/raster.py grow_into): the ring method equals the round-by-round fill
(grow_by_rounds, the definition, which grow_into still uses where some nodata cells are not to be filled)."""
from __future__ import annotations

import numpy as np

from bathywarp.core.raster import Raster, extended, grow_by_rounds, grow_into


def _by_rounds(data: np.ndarray, rounds: int | None) -> np.ndarray:
    out = data.copy()
    grow_by_rounds(out, ~np.isfinite(out), rounds)
    return out


def test_ring_fill_equals_the_round_by_round_fill():
    rng = np.random.default_rng(8)
    yy, xx = np.mgrid[0:300, 0:420].astype(np.float64)
    z = 0.01 * xx - 0.02 * yy + np.sin(xx / 9.0) + rng.normal(0, 0.05, xx.shape)
    z[rng.random(z.shape) < 0.3] = np.nan
    z[:40] = np.nan                                      # a wide band off the edge
    z[100:180, 200:330] = np.nan                         # a large hole
    for rounds in (None, 5, 37):
        expect = _by_rounds(z, rounds)
        got = z.copy()
        grow_into(got, ~np.isfinite(got), rounds=rounds)
        assert np.array_equal(np.isnan(got), np.isnan(expect)), rounds
        assert np.nanmax(np.abs(got - expect)) < 1e-12, rounds
    assert np.isnan(_by_rounds(z, 5)).any() and not np.isnan(_by_rounds(z, None)).any()


def test_extended_carries_the_edges_out_by_its_band():
    data = np.full((50, 60), np.nan)
    data[20:30, 25:35] = 4.0
    r = extended(Raster(data, 0.0, 50.0, 1.0, 1.0), 7)
    filled = np.isfinite(r.data)
    assert filled[13:37, 18:42].all() and not filled[12].any() and not filled[:, 17].any()
    assert np.allclose(r.data[filled], 4.0)


def test_extended_in_place_fills_the_raster_it_is_given_and_nothing_else():
    rng = np.random.default_rng(2)
    z = rng.normal(0, 1, (80, 90))
    z[rng.random(z.shape) < 0.4] = np.nan
    r = Raster(z, 0.0, 80.0, 1.0, 1.0)
    copied = extended(r, 6)
    assert np.isnan(r.data).any()                          # the default leaves its input alone
    same = extended(r, 6, in_place=True)
    assert same.data is r.data and np.array_equal(same.data, copied.data, equal_nan=True)


def test_raster_copies_what_it_is_given_unless_told_it_is_its_own():
    a = np.arange(12.0).reshape(3, 4)
    r = Raster(a, 0.0, 3.0, 1.0, 1.0)
    assert r.data is not a
    own = r.with_data(a, copy=False)
    assert own.data is a and r.with_data(a).data is not a
    flipped = Raster(a[::-1], 0.0, 3.0, 1.0, 1.0, copy=False)      # a view that is not contiguous: copied
    assert flipped.data.flags.c_contiguous and np.array_equal(flipped.data, a[::-1])
    moved = own.shifted(1.0, 2.0, 0.5)
    assert np.array_equal(moved.data, a + 0.5) and (moved.x0, moved.y0) == (1.0, 5.0)


def test_percentiles_without_a_copy_equal_nanpercentile():
    from bathywarp.core.raster import nan_percentiles

    for seed in range(40):
        rng = np.random.default_rng(seed)
        shape = (int(rng.integers(1, 300)), int(rng.integers(1, 60)))
        z = rng.normal(0, 3, shape)
        z.ravel()[: z.size // 7] = 1.25                     # ties
        z[rng.random(shape) < 0.2] = np.nan
        if not np.isfinite(z).any():
            continue
        for q in ((0.5, 99.5), (1, 99), (0, 100)):
            got = nan_percentiles(z, q)
            assert np.allclose(got, np.nanpercentile(z, q), rtol=0, atol=1e-12), (seed, q)
    flat = np.full((5, 5), 2.5)
    assert nan_percentiles(flat, (1, 99)) == (2.5, 2.5)


def test_raycast_tile_bounds_by_bands_equal_the_whole_grid():
    import cv2

    from bathywarp.core.raycast import _BASE_TILE, _block_max, _tile_bounds

    rng = np.random.default_rng(4)
    kernel = np.ones((3, 3), np.uint8)
    for shape in ((1000, 1301), (513, 77), (9, 9), (1030, 5)):
        z = rng.normal(0, 1, shape)
        z[rng.random(shape) < 0.1] = np.nan
        valid = np.isfinite(z)
        low = -_block_max(-cv2.erode(np.where(valid, z, -np.inf), kernel, borderType=cv2.BORDER_REPLICATE), _BASE_TILE)
        high = _block_max(cv2.dilate(np.where(valid, z, np.inf), kernel, borderType=cv2.BORDER_REPLICATE), _BASE_TILE)
        for rows in (8, 64, 512):
            got_low, got_high = _tile_bounds(z, rows=rows)
            assert np.array_equal(got_low, low) and np.array_equal(got_high, high), (shape, rows)
