"""Accuracy of a DSM against a reference surface: RMSE and ME (DSM − reference), metres and GSD."""
from __future__ import annotations

import numpy as np

from .evaluate import error_stats
from .raster import Raster


def compare_surfaces(dsm: Raster, reference: Raster, water_level, min_depth: float = 0.5,
                     gsd: float | None = None) -> dict:
    """Errors of ``dsm`` (at its cell centres) against ``reference`` (bilinear), split into seabed and land.

    Seabed: reference deeper than ``min_depth`` below ``water_level``; land: reference above the water.
    Error = DSM − reference (negative: the DSM is too deep). ``water_level`` is a number, or
    the water's height per cell of ``dsm`` (an array of its shape: a tilted or raster surface).
    """
    ref = reference.sample_at(dsm)
    err = np.subtract(dsm.data, ref, dtype=np.float64)      # (a float32 DSM's heights in float64)
    out: dict = {}
    for name, sel in (("seabed", ref < water_level - min_depth), ("land", ref > water_level)):
        known = sel & np.isfinite(ref)
        e = err[known & np.isfinite(err)]
        row = {"cells": int(e.size), "coverage": float(e.size / max(1, int(known.sum())))}
        if e.size:
            st = error_stats(e)
            row.update(rmse=st["rmse"], me=st["me"], p95_abs=st["p95_abs"])
            if gsd:
                row.update(rmse_gsd=row["rmse"] / gsd, me_gsd=row["me"] / gsd)
            if name == "seabed":
                use = known & np.isfinite(err)
                zw = water_level[use] if np.ndim(water_level) else water_level
                depth_true = zw - ref[use]
                depth_dsm = zw - dsm.data[use].astype(np.float64)
                row["depth_ratio"] = float(np.median(depth_dsm / depth_true))
        out[name] = row
    return out
