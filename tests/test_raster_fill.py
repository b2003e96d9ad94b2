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
