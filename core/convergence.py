"""When the loop stops: converged, diverged, and which iteration to keep."""
from __future__ import annotations

from typing import Callable

import numpy as np

from .raster import Raster, row_bands
from .stats import SurfaceChange


def divergence(iterations: list[dict]) -> str | None:
    """Why the loop should stop as diverged, or None.

    The submerged mean absolute change grew twice in a row, or the DSM's valid share
    fell below half of iteration 0's (the matcher no longer finds the seabed).
    """
    v0 = iterations[0].get("valid_share")
    last = iterations[-1]
    if v0 and last["iteration"] > 0 and last.get("valid_share", v0) < 0.5 * v0:
        return (f"iteration {last['iteration']}'s DSM covers {100 * last['valid_share']:.1f}% of its grid, "
                f"less than half of iteration 0's {100 * v0:.1f}%")
    ch = [(it.get("change") or {}).get("mean_abs") for it in iterations[1:]]
    if len(ch) >= 3 and all(c is not None for c in ch[-3:]) and ch[-1] > ch[-2] > ch[-3]:
        return (f"the submerged mean change grew twice in a row ({ch[-3]:.4f}, {ch[-2]:.4f}, {ch[-1]:.4f} m)")
    return None


def best_iteration(iterations: list[dict]) -> int:
    """The iteration to keep when the loop diverged: the best seabed RMSE against the reference when
    there is one, otherwise the smallest submerged change."""
    acc = [(it["accuracy"]["seabed"]["rmse"], it["iteration"]) for it in iterations
           if (it.get("accuracy") or {}).get("seabed", {}).get("rmse") is not None]
    if acc:
        return min(acc)[1]
    ch = [((it.get("change") or {}).get("mean_abs"), it["iteration"]) for it in iterations[1:]]
    ch = [c for c in ch if c[0] is not None]
    return min(ch)[1] if ch else iterations[-1]["iteration"]


def surface_change(new: Raster, old, water_level: float | np.ndarray | Callable) -> SurfaceChange:
    """Change of the submerged DSM between two iterations (new − old, at ``new``'s cells).

    ``old``: a :class:`~.raster.Raster`, or anything that samples as one (:class:`~.loaders.DsmFile`: a DSM
    on disk, read a window of rows for each band).
    ``water_level``: a number, the water's height per cell of ``new`` (an array of its shape), or a function
    of the cells' (x, y) giving it (asked one band at a time: a tilted or a raster surface without a
    grid of heights). By bands of rows (about 260 000 cells each), so it needs no grid-sized temporaries.
    """
    xs, ys = new.x_centres(), new.y_centres()
    level = None if callable(water_level) else np.asarray(water_level, dtype=np.float64)
    n, total, total_abs, total_sq = 0, 0.0, 0.0, 0.0
    for rows in row_bands(new.data, 1 << 18):
        gx, gy = np.meshgrid(xs, ys[rows])
        prev = old.sample(gx, gy)
        cur = new.data[rows].astype(np.float64, copy=False)           # (a float32 DSM compared in float64)
        w = np.asarray(water_level(gx, gy), dtype=np.float64) if level is None else \
            level[rows] if level.ndim == 2 else level
        sub = np.isfinite(prev) & np.isfinite(cur) & ((cur < w) | (prev < w))
        d = (cur - prev)[sub]
        n += int(d.size)
        total += float(d.sum())
        total_abs += float(np.abs(d).sum())
        total_sq += float((d * d).sum())
    if not n:
        return SurfaceChange(0, None, None, None)
    return SurfaceChange(n, total / n, total_abs / n, float(np.sqrt(total_sq / n)))
