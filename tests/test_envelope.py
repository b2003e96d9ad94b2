"""The height envelope: per-block extremes of a DSM, and the heights a pair's footprint may search."""
from __future__ import annotations

import numpy as np

from bathywarp.core.envelope import HeightEnvelope
from bathywarp.core.raster import Raster


def _dsm(shape, seed, dtype=np.float32):
    rng = np.random.default_rng(seed)
    z = (np.cumsum(rng.normal(0, 0.1, shape), axis=0) + np.linspace(-8, 4, shape[1])[None]).astype(dtype)
    z[rng.random(shape) < 0.2] = np.nan
    z[:40, :50] = np.nan                                  # a block of nothing but holes
    return Raster(z, 100.0, 500.0, 0.5, 0.25, copy=False)


def test_the_envelope_is_each_blocks_lowest_and_highest_cell():
    for shape, cells, dtype in (((130, 171), 32, np.float32), ((64, 64), 16, np.float64), ((7, 300), 32, np.float32)):
        r = _dsm(shape, 1, dtype)
        env = HeightEnvelope.of(r, cells)
        rows, cols = -(-shape[0] // cells), -(-shape[1] // cells)
        assert env.low.shape == env.high.shape == (rows, cols) and env.low.dtype == np.float64
        for i in range(rows):
            for j in range(cols):
                block = r.data[i * cells:(i + 1) * cells, j * cells:(j + 1) * cells].astype(np.float64)
                if np.isfinite(block).any():
                    assert env.low[i, j] == np.nanmin(block) and env.high[i, j] == np.nanmax(block)
                else:
                    assert np.isnan(env.low[i, j]) and np.isnan(env.high[i, j])
        assert (env.dx, env.dy) == (cells * 0.5, cells * 0.25)


def test_a_box_gets_the_extremes_of_the_cells_it_touches_and_none_off_the_grid():
    r = _dsm((130, 171), 2)
    env = HeightEnvelope.of(r, 16)
    xs, ys = r.x_centres(), r.y_centres()
    for (xa, xb, ya, yb) in ((130.0, 160.0, 480.0, 490.0), (99.0, 300.0, 400.0, 501.0), (141.3, 141.4, 470.1, 470.2)):
        got = env.over(xa, xb, ya, yb)
        # Every block the box touches, as cells: the cells of the blocks of the box's corner cells.
        c0, c1 = int((xa - 100.0) // 8.0), int((xb - 100.0) // 8.0)
        r0, r1 = int((500.0 - yb) // 4.0), int((500.0 - ya) // 4.0)
        cells = r.data[max(0, r0) * 16:(r1 + 1) * 16, max(0, c0) * 16:(c1 + 1) * 16]
        assert got == (float(np.nanmin(cells)), float(np.nanmax(cells))), (xa, xb, ya, yb)
        inside = (xs[None] >= xa) & (xs[None] <= xb) & (ys[:, None] >= ya) & (ys[:, None] <= yb)
        vals = r.data[inside & np.isfinite(r.data)]
        if vals.size:                                    # the box's own cells lie within what it gets
            assert got[0] <= vals.min() and vals.max() <= got[1]
    assert env.over(0.0, 50.0, 0.0, 50.0) is None                       # off the grid
    assert env.over(100.0, 110.0, 495.0, 499.0) is None                 # over holes only


def test_widened_opens_the_low_end_of_blocks_under_the_water():
    r = _dsm((64, 96), 3, np.float64)
    env = HeightEnvelope.of(r, 32)
    d = env.widened(-3.0, 1.0)
    wet = env.low < -3.0
    assert wet.any() and (~wet & np.isfinite(env.low)).any()
    assert np.all(d.low[wet] == -np.inf)
    dry = env.low >= -3.0
    assert np.allclose(d.low[dry], env.low[dry] - 1.0) and np.allclose(d.high, env.high + 1.0, equal_nan=True)
    # No water known at a block (NaN level): only the margin.
    level = np.where(np.arange(env.low.shape[1])[None] % 2 == 0, 0.0, np.nan) * np.ones(env.low.shape)
    d2 = env.widened(level, 1.0)
    assert np.all(d2.low[np.isfinite(env.low) & (level == 0.0)] == -np.inf)
    odd = np.isfinite(env.low) & np.isnan(level)
    assert np.allclose(d2.low[odd], env.low[odd] - 1.0)
    assert np.array_equal(np.isnan(d2.low), np.isnan(env.low))
    # A box reaching a wet block searches from the bottom of the block's search (pair_search clamps -inf).
    xs, ys = env.centres()
    assert xs.shape == env.low.shape and np.isclose(xs[0, 0], 100.0 + 16 * 0.5) and np.isclose(ys[0, 0], 500.0 - 16 * 0.25)
    i, j = np.argwhere(wet)[0]
    lo, hi = d.over(xs[i, j] - 1.0, xs[i, j] + 1.0, ys[i, j] - 1.0, ys[i, j] + 1.0)
    assert lo == -np.inf and hi == env.high[i, j] + 1.0
