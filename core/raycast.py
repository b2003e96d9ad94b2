"""Ray-DSM intersection for millions of rays at once.

The DSM is the bilinear surface through its cell centres (held flat in the outer
half cell). Rays are traversed over a max-pyramid (tiles of 8, 32, 128, ... cells
holding the highest height their surface can reach): a ray skips every tile it
passes above, descends into tiles it may touch, and in the finest tiles samples
the height difference every half cell to bracket the first crossing, which is then
refined by the Illinois (modified regula falsi) method. Everything is vectorised
over the rays; the only Python loops run over traversal rounds and pyramid levels.

Statuses: HIT; MISS (the ray never meets the surface: it points up, starts under
it, or passes below the DSM's range); LEFT_GRID (it leaves, or never enters, the
DSM's footprint before hitting); NODATA (it reaches a nodata cell first).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import SettingsError
from .raster import Raster, bilinear, nan_range
from .threads import inner_threads

HIT, MISS, LEFT_GRID, NODATA = 0, 1, 2, 3
STATUS_NAMES = {HIT: "hit", MISS: "miss", LEFT_GRID: "left the grid", NODATA: "hit nodata"}

_BASE_TILE = 8       # finest tile, in cells
_FACTOR = 4          # tile size ratio between pyramid levels
_REFINE_STEPS = 4    # Illinois iterations on a half-cell bracket (converges superlinearly)


@dataclass(frozen=True)
class RayHits:
    """Intersections: points (N, 3) (NaN unless hit), ray parameter t (N,), status (N,) int8."""

    points: NDArray[np.float64]
    t: NDArray[np.float64]
    status: NDArray[np.int8]

    @property
    def hit(self) -> NDArray[np.bool_]:
        return self.status == HIT

    def counts(self) -> dict[str, int]:
        return {STATUS_NAMES[k]: int(np.sum(self.status == k)) for k in STATUS_NAMES}


def _block_max(a: NDArray[np.float64], f: int) -> NDArray[np.float64]:
    rows, cols = a.shape
    pr, pc = -rows % f, -cols % f
    if pr or pc:
        a = np.pad(a, ((0, pr), (0, pc)), constant_values=-np.inf)
    return a.reshape(a.shape[0] // f, f, a.shape[1] // f, f).max(axis=(1, 3))


def _tile_bounds(data: NDArray[np.float64], rows: int = 512) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(lowest, highest) surface value of every finest tile: the 3x3 min (nodata = -inf) and max
    (nodata = +inf) of the cells, taken over each tile. By bands of ``rows`` rows (a multiple of the
    tile) read with one row more on each side: the whole grid's result, with band-sized temporaries."""
    h = data.shape[0]
    kernel = np.ones((3, 3), np.uint8)
    low, high = [], []
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        a0, a1 = max(0, r0 - 1), min(h, r1 + 1)
        sub = data[a0:a1]
        valid = np.isfinite(sub)
        work = np.where(valid, sub, -np.inf)
        work = cv2.erode(work, kernel, dst=work, borderType=cv2.BORDER_REPLICATE)
        np.negative(work, out=work)
        low.append(-_block_max(work[r0 - a0:r1 - a0], _BASE_TILE))
        np.copyto(work, sub)
        work[~valid] = np.inf
        work = cv2.dilate(work, kernel, dst=work, borderType=cv2.BORDER_REPLICATE)
        high.append(_block_max(work[r0 - a0:r1 - a0], _BASE_TILE))
    return np.concatenate(low), np.concatenate(high)


class RaycastGrid:
    """A raster prepared for ray casting (build once, intersect many times)."""

    def __init__(self, raster: Raster) -> None:
        self.raster = raster
        data = raster.data
        self.zmin, self.zmax = nan_range(data)
        if not np.isfinite(self.zmin):
            raise SettingsError("the DSM has no valid cell to cast rays onto")
        #: Lowest surface value of each finest tile (a ray below it is under the surface there), and the
        #: highest value reachable from each cell's bilinear patch (3x3 max, nodata = +inf) by finest tiles.
        self.tile_min, finest = _tile_bounds(data)
        levels = [finest]
        while max(levels[-1].shape) > 1:
            levels.append(_block_max(levels[-1], _FACTOR))
        self.levels = levels
        self.sizes = np.array([_BASE_TILE * _FACTOR**k for k in range(len(levels))], dtype=np.float64)
        # All levels in one flat array, so one gather serves rays at different levels.
        self._flat = np.concatenate([lv.ravel() for lv in levels])
        self._offset = np.cumsum([0] + [lv.size for lv in levels[:-1]]).astype(np.intp)
        self._rows = np.array([lv.shape[0] for lv in levels], dtype=np.intp)
        self._cols = np.array([lv.shape[1] for lv in levels], dtype=np.intp)

    # -- helpers ---------------------------------------------------------------------------
    def _height_diff(self, o: NDArray, d: NDArray, t: NDArray) -> NDArray[np.float64]:
        """z_ray − DSM at parameter t (broadcast over trailing sample axes)."""
        r = self.raster
        x = o[..., 0] + t * d[..., 0]
        y = o[..., 1] + t * d[..., 1]
        z = o[..., 2] + t * d[..., 2]
        col = (x - r.x0) / r.dx - 0.5
        row = (r.y0 - y) / r.dy - 0.5
        return z - bilinear(r.data, col, row)

    def intersect(self, origins: ArrayLike, directions: ArrayLike, chunk: int = 1 << 16,
                  threads: int | None = None, t_max: ArrayLike | None = None) -> RayHits:
        """First intersection of each ray ``origin + t·direction`` (t ≥ 0) with the DSM.

        ``t_max``: a distance along each ray (per ray, or one for all) past which a hit is not
        wanted (the ray is a miss there): the search stops there. Chunks of rays run on ``threads``
        threads (default: the current task's share, :func:`~.threads.inner_threads`; numpy
        releases the GIL in the array operations).
        """
        o_all = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d_all = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if o_all.shape[0] == 1 and d_all.shape[0] > 1:
            o_all = np.broadcast_to(o_all, d_all.shape)
        n = d_all.shape[0]
        t_out = np.full(n, np.nan)
        status = np.full(n, MISS, dtype=np.int8)
        limit = None if t_max is None else np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,))

        def work(s: int) -> None:
            sl = slice(s, min(n, s + chunk))
            t_out[sl], status[sl] = self._intersect_chunk(np.ascontiguousarray(o_all[sl]),
                                                          np.ascontiguousarray(d_all[sl]),
                                                          None if limit is None else limit[sl])

        cpus = threads or inner_threads()
        chunk = max(1024, min(chunk, -(-n // cpus)))        # balanced over the threads
        starts = range(0, n, chunk)
        workers = min(cpus, len(starts))
        if workers <= 1:
            for s in starts:
                work(s)
        else:
            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(work, starts))
        pts = o_all + t_out[:, None] * (d_all / np.linalg.norm(d_all, axis=1, keepdims=True))
        pts[status != HIT] = np.nan
        return RayHits(pts, np.where(status == HIT, t_out, np.nan), status)

    def _clip(self, o: NDArray, d: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Each ray's parameter interval inside the DSM's box, whether its end is the footprint's edge,
        and whether it is outside (never over the footprint within the height range)."""
        xmin, xmax, ymin, ymax = self.raster.extent
        lo = np.zeros(o.shape[0])
        hi_box = np.full(o.shape[0], np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis, a, b in ((0, xmin, xmax), (1, ymin, ymax)):
                t1 = (a - o[:, axis]) / d[:, axis]
                t2 = (b - o[:, axis]) / d[:, axis]
                par = d[:, axis] == 0.0
                inside = (o[:, axis] >= a) & (o[:, axis] <= b)
                t_near = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
                t_far = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
                lo = np.maximum(lo, t_near)
                hi_box = np.minimum(hi_box, t_far)
            # The height range, widened a hair so that a flat DSM still has a slab to enter.
            pad = 1e-9 * max(1.0, abs(self.zmin), abs(self.zmax))
            zlo, zhi = self.zmin - pad, self.zmax + pad
            t1 = (zhi - o[:, 2]) / d[:, 2]
            t2 = (zlo - o[:, 2]) / d[:, 2]
            par = d[:, 2] == 0.0
            inside = (o[:, 2] >= zlo) & (o[:, 2] <= zhi)
            z_near = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
            z_far = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        z_near = np.maximum(z_near, 0.0)
        # Outside: the footprint is never entered, or it is left before the height range is reached.
        outside = (lo > hi_box) | ((z_near <= z_far) & (hi_box < z_near))
        lo = np.maximum(lo, z_near)
        hi = np.minimum(hi_box, z_far)
        return lo, hi, hi_box < z_far, outside

    def _intersect_chunk(self, o: NDArray, d: NDArray, t_max: NDArray | None = None) -> tuple[NDArray, NDArray]:
        """One chunk of rays through the max-pyramid: descend, step, refine (see the module docstring).

        Longer than 80 lines on purpose: it is the innermost vectorised loop of the warp,
        and its working arrays (active rays, their levels and steps) are shared by every
        stage; split into functions they would be passed back and forth, or copied, for
        each of the tens of millions of rays of a block (bench/raycast.py measures it).
        """
        r = self.raster
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        n = o.shape[0]
        t_res = np.full(n, np.nan)
        status = np.full(n, MISS, dtype=np.int8)
        lo, hi, hi_is_box, outside = self._clip(o, d)
        if t_max is not None:                   # the search ends there: a miss, not the grid's edge
            limited = np.nan_to_num(t_max, nan=np.inf) < hi
            hi = np.where(limited, t_max, hi)
            hi_is_box = hi_is_box & ~limited
        status[outside] = LEFT_GRID
        live = np.flatnonzero((lo <= hi) & ~outside & np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(o), axis=1))
        # A ray that starts its interval under the surface entered through the side or from below.
        h0 = self._height_diff(o[live], d[live], lo[live])
        under = h0 <= 0.0
        status[live[under & (lo[live] > 0.0)]] = LEFT_GRID
        live = live[~under | np.isnan(h0)]
        rate_c = d[:, 0] / r.dx          # d(col)/dt, col in cells with edges at integers
        rate_r = -d[:, 1] / r.dy
        rate_h = np.hypot(rate_c, rate_r)
        nudge = 1e-6 * min(r.dx, r.dy)
        top = len(self.levels) - 1
        with np.errstate(divide="ignore"):
            inv_c = np.where(rate_c != 0, 1.0 / np.where(rate_c != 0, rate_c, 1.0), np.inf)
            inv_r = np.where(rate_r != 0, 1.0 / np.where(rate_r != 0, rate_r, 1.0), np.inf)
        # The state of the active rays, one row per quantity, compacted in one operation per round.
        S = np.stack([
            (o[live, 0] - r.x0) / r.dx, (r.y0 - o[live, 1]) / r.dy, o[live, 2],        # 0-2 cf0, rf0, oz
            rate_c[live], rate_r[live], d[live, 2],                                     # 3-5 rates
            inv_c[live], inv_r[live], (rate_c[live] >= 0).astype(float), (rate_r[live] >= 0).astype(float),
            hi[live], lo[live], np.full(live.size, float(min(2, top))), live.astype(float),  # 10-13
        ])
        for _ in range(1_000_000):
            if S.shape[1] == 0:
                break
            cf0, rf0, oz, rc, rr, dz, ic, ir, pc, pr, hi_a, t_cur, lev_f, idx_f = S
            level = lev_f.astype(np.intp)
            cf = cf0 + t_cur * rc
            rf = rf0 + t_cur * rr
            size = self.sizes[level]
            tc = np.floor(cf / size)
            tr = np.floor(rf / size)
            with np.errstate(invalid="ignore"):
                ex = np.fmin(((tc + pc) * size - cf) * ic, ((tr + pr) * size - rf) * ir)
            t_exit = np.minimum(t_cur + np.maximum(ex, 0.0), hi_a)
            cols = self._cols[level]
            tri = np.minimum(np.maximum(tr, 0).astype(np.intp), self._rows[level] - 1)
            tci = np.minimum(np.maximum(tc, 0).astype(np.intp), cols - 1)
            tmax = self._flat.take(self._offset[level] + tri * cols + tci)
            z_cur = oz + t_cur * dz
            z_end = oz + t_exit * dz
            above = np.minimum(z_cur, z_end) > tmax
            # Not above: skip forward to where the ray comes down to the tile's maximum.
            with np.errstate(divide="ignore", invalid="ignore"):
                t_top = (tmax - oz) / dz
            t_start = np.where((dz < 0) & (z_cur > tmax), np.minimum(t_top, t_exit), t_cur)
            below = ~above
            fine = below & (level == 0)
            new_t = np.where(above, t_exit + nudge, t_start)
            new_level = np.where(above, np.minimum(level + 1, top), np.maximum(level - 1, 0))
            finished = np.zeros(S.shape[1], dtype=bool)
            if fine.any():
                fi = np.flatnonzero(fine)
                # In a finest tile the crossing, if any, lies before the ray drops below the tile's minimum.
                tmin = self.tile_min[tri[fi], tci[fi]]
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_bot = np.where(dz[fi] < 0, (tmin - oz[fi]) / dz[fi], np.inf)
                # (a nudge past that point, so a flat tile still gives a bracket of non-zero length)
                seg_end = np.clip(np.nan_to_num(t_bot, nan=np.inf) + nudge, t_start[fi], t_exit[fi])
                rays = idx_f[fi].astype(np.intp)
                got, t_hit, nodata = self._fine(o[rays], d[rays], t_start[fi], seg_end, rate_h[rays])
                t_res[rays[got]] = t_hit[got]
                status[rays[got]] = HIT
                status[rays[nodata]] = NODATA
                finished[fi[got | nodata]] = True
                miss = fi[~(got | nodata)]
                new_t[miss] = t_exit[miss] + nudge
                new_level[miss] = min(1, top)
            done_range = ~finished & (new_t >= hi_a)
            if done_range.any():
                gone = idx_f[done_range].astype(np.intp)
                status[gone] = np.where(hi_is_box[gone], LEFT_GRID, MISS)
            S[11] = new_t
            S[12] = new_level
            keep = ~(finished | done_range)
            if not keep.all():
                S = S[:, keep]
        return t_res, status

    def _fine(self, o: NDArray, d: NDArray, ta: NDArray, tb: NDArray,
              rate_h: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Sample [ta, tb] every half cell; bracket and refine the first crossing.

        Rays are bucketed by their number of samples so that short segments (the
        usual case) are not padded to the longest one.
        """
        steps = np.maximum(np.ceil((tb - ta) * rate_h / 0.5), 1.0)
        got = np.zeros(o.shape[0], dtype=bool)
        nodata = np.zeros(o.shape[0], dtype=bool)
        t_hit = np.full(o.shape[0], np.nan)
        lo_edge = 0.0
        for hi_edge in (2.0, 4.0, 8.0, 16.0, np.inf):
            sel = np.flatnonzero((steps > lo_edge) & (steps <= hi_edge))
            lo_edge = hi_edge
            if sel.size == 0:
                continue
            st = steps[sel]
            kmax = int(st.max())
            frac = np.minimum(np.arange(kmax + 1)[None, :] / st[:, None], 1.0)
            ts = ta[sel, None] + (tb[sel] - ta[sel])[:, None] * frac
            h = self._height_diff(o[sel, None, :], d[sel, None, :], ts)
            stop = (h <= 0.0) | np.isnan(h)
            any_stop = stop.any(axis=1)
            k = np.argmax(stop, axis=1)
            rows = np.arange(sel.size)
            hk = h[rows, k]
            nd = any_stop & np.isnan(hk)
            g = any_stop & ~nd
            nodata[sel[nd]] = True
            got[sel[g]] = True
            first = g & (k == 0)
            t_hit[sel[first]] = ts[first, 0]
            br = np.flatnonzero(g & (k > 0))
            if br.size:
                kb = k[br]
                t_hit[sel[br]] = self._refine(o[sel[br]], d[sel[br]], ts[br, kb - 1], ts[br, kb],
                                              h[br, kb - 1], hk[br])
        return got, t_hit, nodata

    def _refine(self, o: NDArray, d: NDArray, a: NDArray, b: NDArray, fa: NDArray, fb: NDArray) -> NDArray:
        """Illinois iterations on brackets with f(a) > 0 ≥ f(b)."""
        a, b, fa, fb = a.copy(), b.copy(), fa.copy(), fb.copy()
        side = np.zeros(a.size, dtype=np.int8)
        for _ in range(_REFINE_STEPS):
            denom = fa - fb
            c = np.where(denom > 0, b + fb * (b - a) / np.where(denom > 0, denom, 1.0), 0.5 * (a + b))
            fc = self._height_diff(o, d, c)
            fc = np.where(np.isnan(fc), -0.0, fc)
            pos = fc > 0
            a = np.where(pos, c, a)
            fa = np.where(pos, fc, np.where(side == -1, fa * 0.5, fa))
            b = np.where(pos, b, c)
            fb = np.where(pos, np.where(side == 1, fb * 0.5, fb), fc)
            side = np.where(pos, 1, -1).astype(np.int8)
        denom = fa - fb
        return np.where(denom > 0, b + fb * (b - a) / np.where(denom > 0, denom, 1.0), 0.5 * (a + b))

