"""The correction loop (000 Fig. 9, METHOD §4-5): DSM_0 → warp all photos → DSM_1 → ...

One function, :func:`run_correction`, serves the CLI, the add-on and scripts. Layout::

    OUT/run.json                 the settings of this run (a rerun must match them)
    OUT/iter_00/dsm.tif          the provisional DSM (given, or matched from the originals)
    OUT/iter_kk/images/          the original photos warped with DSM_(k-1)
    OUT/iter_kk/warp/            per-photo warp statistics (resume bookkeeping)
    OUT/iter_kk/dsm.tif          the DSM of the warped photos
    OUT/iter_kk/stats.json       written last: the iteration is finished when it exists
    OUT/report.json              every iteration's statistics, timings and status

``direct`` mode skips the warp: iteration 1 is the refracted matching of the
originals. ``dsm_source="external"`` stops after writing an iteration's photos
with their cameras; ``resume_with`` brings the DSM the user built and goes on.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from .accuracy import compare_surfaces, surface_change
from .atomic import atomic_path
from .block import Block, BlockImage
from .dsm import build_dsm, estimate_z_range, extended
from .errors import InputError, SettingsError
from .io_colmap import write_colmap
from .io_geotiff import write_geotiff
from .io_metashape import write_metashape_xml
from .loaders import load_dsm
from .matcher import MatchSettings
from .photowarp import WarpSettings, warp_block
from .progress import CancelCheck, Progress, check_cancel
from .raster import Raster
from .raycast import RaycastGrid
from .refraction import check_ior
from .surface import WaterSurface

MODES = ("paper", "snell", "direct")
_EXTERNAL_NOTE = """\
Bathywarp iteration {k}: the photos in images/ are warped for refraction with the DSM of
iteration {prev}. Build a DSM from them with your own software, keeping the camera poses
and calibration fixed (they are in colmap/ and cameras.xml):

- Metashape: add the photos of images/, File > Import > Import Cameras (cameras.xml),
  keep the alignment (do not re-optimise), build the depth maps and the DEM, and export
  the DEM as GeoTIFF in the block's coordinate system.
- OpenDroneMap / COLMAP: use colmap/ as the known model (COLMAP: image_undistorter
  and patch_match_stereo on it; ODM: --sfm-algorithm with a known reconstruction).

Then continue the loop with the same command plus --resume-with DEM.tif.
"""


@dataclass(frozen=True)
class CorrectionSettings:
    water_level: float
    ior: float
    mode: str = "snell"
    iterations: int = 4
    tolerance: float | None = None       # metres; default: the GSD
    step: int = 16
    cell: float | None = None
    z_range: tuple[float, float] | None = None
    dsm_source: str = "embedded"
    threads: int | None = None
    jpeg_quality: int = 95
    relaxation: float = 1.0              # 1: the paper's plain iteration; > 1 over-relaxes the seabed update

    def check(self) -> None:
        if self.mode not in MODES:
            raise SettingsError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        check_ior(self.ior)
        if self.iterations < 1:
            raise SettingsError(f"iterations must be at least 1, got {self.iterations}")
        if self.dsm_source not in ("embedded", "external"):
            raise SettingsError(f"DSM source must be 'embedded' or 'external', got {self.dsm_source!r}")
        if not 0.5 <= self.relaxation <= 2.0:
            raise SettingsError(f"relaxation {self.relaxation} must be between 0.5 and 2")
        if self.dsm_source == "external" and self.mode == "direct":
            raise SettingsError("direct mode matches the photos itself: it needs the embedded DSM source")


def _fingerprint(block: Block, settings: CorrectionSettings, provisional: str | None) -> dict:
    keep = asdict(settings)
    for k in ("iterations", "tolerance", "threads"):
        keep.pop(k)
    keep["z_range"] = list(keep["z_range"]) if keep["z_range"] else None
    keep["cameras"] = block.source
    keep["photos"] = sorted(os.path.abspath(im.path) for im in block.images if im.path)
    keep["provisional_dsm"] = os.path.abspath(provisional) if provisional else None
    return keep


def _iter_dir(out: str, k: int) -> str:
    return os.path.join(out, f"iter_{k:02d}")


def _write_json(path: str, data: dict) -> None:
    with atomic_path(path, ".json") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=1, sort_keys=True)


def _save_dsm(raster: Raster, block: Block, path: str) -> None:
    """Write a local-frame DSM back in the block's coordinates."""
    o = block.origin
    write_geotiff(raster.shifted(o[0], o[1], o[2]), path)


def _load_local(path: str, block: Block) -> Raster:
    return load_dsm(path, origin=block.origin)


def _warp_summary(stats: list[dict]) -> dict:
    keys = ("grid", "submerged", "dry", "no_dsm")
    s = {k: int(sum(st.get(k, 0) for st in stats)) for k in keys}
    s["photos"] = len(stats)
    s["copied"] = int(sum(1 for st in stats if st.get("copied")))
    s["refracted_miss"] = int(sum(st.get("refracted_miss", 0) for st in stats))
    s["max_shift_px"] = float(max((st.get("max_shift_px", 0.0) for st in stats), default=0.0))
    s["max_inverse_residual_px"] = float(max((st.get("inverse_residual_px", 0.0) for st in stats), default=0.0))
    return s


def run_correction(block: Block, out: str, settings: CorrectionSettings, provisional_dsm: str | None = None,
                   resume_with: str | None = None, reference: Raster | None = None,
                   progress: Progress | None = None, cancelled: CancelCheck | None = None) -> dict:
    """Run (or resume) the loop; returns the report (also written to OUT/report.json)."""
    settings.check()
    surface = WaterSurface.horizontal(settings.water_level)
    surface.check_cameras_above(block.centres, block.names)
    missing = [im.name for im in block.images if not im.path]
    if missing:
        raise InputError(block.source, f"{len(missing)} photo(s) not found, e.g. {missing[0]}")
    os.makedirs(out, exist_ok=True)
    fp = _fingerprint(block, settings, provisional_dsm)
    run_path = os.path.join(out, "run.json")
    if os.path.isfile(run_path):
        with open(run_path, encoding="utf-8") as fh:
            old = json.load(fh)
        # A setting a run from an older version did not record had its default then.
        defaults = asdict(CorrectionSettings(settings.water_level, settings.ior))
        diff = sorted(k for k in set(fp) | set(old) if fp.get(k) != old.get(k, defaults.get(k)))
        if diff:
            raise SettingsError(f"{out} holds a run with other settings ({', '.join(diff)}): "
                                "use another --out, or delete it to start again")
    else:
        _write_json(run_path, fp)
    t_run = time.perf_counter()
    gsd = block.mean_gsd(settings.water_level)
    tol = settings.tolerance if settings.tolerance is not None else gsd
    match = MatchSettings()
    report: dict = {"settings": {**fp, "iterations": settings.iterations, "tolerance": tol}, "gsd": gsd,
                    "iterations": [], "status": "running"}
    total_steps = 1 + (1 if settings.mode == "direct" else settings.iterations)

    def stage(k: int, label: str) -> Progress:
        def cb(done: int, total: int, msg: str) -> None:
            if progress is not None:
                frac = (k + done / max(total, 1)) / total_steps
                progress(int(round(frac * 1000)), 1000, f"iteration {k}: {label} {done}/{total}")
        return cb

    # -- iteration 0: the provisional DSM ------------------------------------------------------
    d0 = _iter_dir(out, 0)
    stats0 = os.path.join(d0, "stats.json")
    z_range = settings.z_range
    if not os.path.isfile(stats0):
        t0 = time.perf_counter()
        os.makedirs(d0, exist_ok=True)
        if provisional_dsm:
            dsm0 = _load_local(provisional_dsm, block)
            source = {"source": "given", "path": os.path.abspath(provisional_dsm)}
        else:
            check_cancel(cancelled, "the provisional DSM")
            if z_range is None:
                z_range = estimate_z_range(block)
            res = build_dsm(block, cell=settings.cell, z_range=z_range, settings=match, threads=settings.threads,
                            progress=stage(0, "matching"), cancelled=cancelled)
            dsm0 = res.raster
            source = {"source": "embedded matcher, original photos", **res.stats()}
        _save_dsm(dsm0, block, os.path.join(d0, "dsm.tif"))
        _write_json(stats0, {"iteration": 0, **source, "valid_share": float(dsm0.valid.mean()),
                             "seconds": round(time.perf_counter() - t0, 2),
                             "z_range": list(z_range) if z_range else None})
    with open(stats0, encoding="utf-8") as fh:
        st0 = json.load(fh)
    prev = _load_local(os.path.join(d0, "dsm.tif"), block)
    if z_range is None:
        z_range = tuple(st0["z_range"]) if st0.get("z_range") else (float(np.nanpercentile(prev.data, 1)),
                                                                       float(np.nanpercentile(prev.data, 99)))
    grid = prev if settings.cell is None or abs(prev.cell - settings.cell) < 1e-9 else None
    if reference is not None:
        st0["accuracy"] = compare_surfaces(prev, reference, settings.water_level, gsd=gsd)
    report["iterations"].append(st0)

    last = 1 if settings.mode == "direct" else settings.iterations
    status = "finished"
    for k in range(1, last + 1):
        dk = _iter_dir(out, k)
        stats_k = os.path.join(dk, "stats.json")
        if os.path.isfile(stats_k):
            with open(stats_k, encoding="utf-8") as fh:
                st = json.load(fh)
        else:
            os.makedirs(dk, exist_ok=True)
            t0 = time.perf_counter()
            st = {"iteration": k, "mode": settings.mode}
            if settings.mode == "direct":
                res = build_dsm(block, grid=grid, cell=settings.cell, z_range=z_range, surface=surface,
                                ior=settings.ior, settings=match, threads=settings.threads,
                                progress=stage(k, "refracted matching"), cancelled=cancelled)
                new = res.raster
                st["dsm"] = res.stats()
            else:
                warped = _warp_iteration(block, prev, surface, settings, dk, stage(k, "warp"), cancelled)
                st["warp"] = _warp_summary(warped[1])
                st["warp_seconds"] = round(time.perf_counter() - t0, 2)
                dsm_path = os.path.join(dk, "dsm.tif")
                if settings.dsm_source == "external":
                    if not os.path.isfile(os.path.join(dk, "README.txt")):
                        _export_for_external(warped[0], dk, k)
                    if resume_with is None:
                        _write_json(os.path.join(dk, "waiting.json"), st)
                        report["status"] = f"waiting for an external DSM of iteration {k}"
                        report["waiting_for"] = {"iteration": k, "photos": os.path.join(dk, "images"),
                                                 "cameras": os.path.join(dk, "colmap")}
                        _write_json(os.path.join(out, "report.json"), report)
                        return report
                    new = _load_local(resume_with, block)
                    resume_with = None
                    st["dsm"] = {"source": "external", "path": os.path.abspath(dsm_path)}
                else:
                    t1 = time.perf_counter()
                    check_cancel(cancelled, "the DSM of the warped photos")
                    res = build_dsm(warped[0], grid=grid, cell=settings.cell, z_range=_widen(z_range, prev),
                                    settings=match, threads=settings.threads, progress=stage(k, "matching"),
                                    cancelled=cancelled)
                    new = res.raster
                    st["dsm"] = res.stats()
                    st["dsm_seconds"] = round(time.perf_counter() - t1, 2)
                    if settings.relaxation != 1.0:
                        new = _relaxed(new, prev, settings.water_level, settings.relaxation)
                        _save_dsm(res.raster, block, os.path.join(dk, "dsm_matched.tif"))
            _save_dsm(new, block, os.path.join(dk, "dsm.tif"))
            st["change"] = surface_change(new, prev, settings.water_level)
            st["valid_share"] = float(new.valid.mean())
            st["seconds"] = round(time.perf_counter() - t0, 2)
            _write_json(stats_k, st)
        # Read back what was written (float32 on disk): a fresh run and a resumed one continue identically.
        new = _load_local(os.path.join(dk, "dsm.tif"), block)
        if reference is not None:
            st["accuracy"] = compare_surfaces(new, reference, settings.water_level, gsd=gsd)
        report["iterations"].append(st)
        prev = new
        ch = st.get("change", {}).get("mean_abs")
        if settings.mode != "direct" and ch is not None and ch < tol and k < last:
            status = f"converged after iteration {k}: mean absolute change {ch:.4f} m < tolerance {tol:.4f} m"
            break
    report["status"] = status
    report["seconds"] = round(time.perf_counter() - t_run, 2)
    report["final_dsm"] = os.path.join(_iter_dir(out, report["iterations"][-1]["iteration"]), "dsm.tif")
    _write_json(os.path.join(out, "report.json"), report)
    return report


def _relaxed(new: Raster, prev: Raster, water_level: float, omega: float) -> Raster:
    """Over-relaxed update of the submerged cells: prev + ω·(new − prev), land left as matched.

    The loop's error shrinks by a roughly constant factor per iteration, so ω > 1 reaches
    the same fixed point in fewer iterations; the matched DSM is kept as dsm_matched.tif.
    """
    gx, gy = np.meshgrid(new.x_centres(), new.y_centres())
    old = prev.sample(gx, gy)
    wet = np.isfinite(old) & np.isfinite(new.data) & ((new.data < water_level) | (old < water_level))
    data = new.data.copy()
    data[wet] = old[wet] + omega * (new.data[wet] - old[wet])
    return new.with_data(data)


def _widen(z_range: tuple[float, float], prev: Raster) -> tuple[float, float]:
    """The matcher's search heights for the next iteration: last DSM's range, deepened."""
    lo, hi = float(np.nanpercentile(prev.data, 0.5)), float(np.nanpercentile(prev.data, 99.5))
    lo, hi = min(lo, z_range[0]), max(hi, z_range[1])
    return lo - 0.3 * (hi - lo) - 0.5, hi + 0.5


def _warp_iteration(block: Block, dsm: Raster, surface: WaterSurface, settings: CorrectionSettings, dk: str,
                    progress: Progress, cancelled: CancelCheck | None) -> tuple[Block, list[dict]]:
    """Warp the original photos with ``dsm`` into ``dk/images``; the warped block points at them."""
    images_dir = os.path.join(dk, "images")
    band = int(np.ceil(0.1 * max(dsm.shape)))       # carry the DSM's edges out by 10% of its size
    stats = warp_block(block, RaycastGrid(extended(dsm, band)), surface, settings.ior, images_dir, os.path.join(dk, "warp"),
                       WarpSettings(settings.mode, settings.step, settings.jpeg_quality), threads=settings.threads,
                       progress=progress, cancelled=cancelled)
    images = [BlockImage(im.name, im.camera_id, im.pose, os.path.join(images_dir, os.path.basename(im.path)))
              for im in block.images]
    return Block(block.cameras, images, block.origin, block.crs, block.source), stats


def _export_for_external(block: Block, dk: str, k: int) -> None:
    names = [BlockImage(os.path.basename(im.path), im.camera_id, im.pose, im.path) for im in block.images]
    b = Block(block.cameras, names, block.origin, block.crs, block.source)
    write_colmap(b, os.path.join(dk, "colmap"))
    write_metashape_xml(b, os.path.join(dk, "cameras.xml"))
    with atomic_path(os.path.join(dk, "README.txt"), ".txt") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(_EXTERNAL_NOTE.format(k=k, prev=k - 1))


def read_report(out: str) -> dict:
    path = os.path.join(out, "report.json")
    if not os.path.isfile(path):
        raise InputError(path, "no report: the run has not finished an iteration")
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)

