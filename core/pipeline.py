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

import hashlib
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
from .limits import DEFAULT_MAX_CELLS, DEFAULT_MAX_PIXELS, check_pixels
from .loaders import load_dsm
from .matcher import MatchSettings, ground_points
from .outputs import check_output, real
from .photowarp import WarpSettings, warp_block
from .progress import CancelCheck, Progress, check_cancel
from .raster import Raster
from .raycast import RaycastGrid
from .refraction import check_ior
from .runlock import FolderLock, clean_temporaries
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
    stop_on_divergence: bool = True      # stop when the loop runs away (see :func:`divergence`)

    def check(self) -> None:
        """Every setting on its own, before any work (the block-dependent checks: :func:`validate`)."""
        if self.mode not in MODES:
            raise SettingsError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        check_ior(self.ior)
        WaterSurface.horizontal(self.water_level)
        if self.iterations < 1:
            raise SettingsError(f"iterations must be at least 1, got {self.iterations}")
        if self.tolerance is not None and not (np.isfinite(self.tolerance) and self.tolerance >= 0):
            raise SettingsError(f"--tolerance {self.tolerance} must be a finite number of metres, 0 or more")
        if self.dsm_source not in ("embedded", "external"):
            raise SettingsError(f"DSM source must be 'embedded' or 'external', got {self.dsm_source!r}")
        if not 0.5 <= self.relaxation <= 2.0:
            raise SettingsError(f"relaxation {self.relaxation} must be between 0.5 and 2")
        if self.dsm_source == "external" and self.mode == "direct":
            raise SettingsError("direct mode matches the photos itself: it needs the embedded DSM source")
        if self.cell is not None and not (np.isfinite(self.cell) and self.cell > 0):
            raise SettingsError(f"--cell {self.cell} must be a positive number of metres")
        if self.z_range is not None and not (np.all(np.isfinite(self.z_range)) and self.z_range[0] < self.z_range[1]):
            raise SettingsError(f"--z-range {self.z_range[0]} {self.z_range[1]} must be two finite heights, "
                                "the lower first")
        check_threads(self.threads)
        self.warp.check()

    @property
    def warp(self) -> WarpSettings:
        return WarpSettings(self.mode if self.mode != "direct" else "snell", self.step, self.jpeg_quality)


def check_threads(threads: int | None) -> None:
    if threads is not None and not 1 <= threads <= 1024:
        raise SettingsError(f"--threads {threads} must be between 1 and 1024")


def validate(block: Block, settings: CorrectionSettings, dsms: dict[str, str | None] | None = None,
             max_pixels: int = DEFAULT_MAX_PIXELS, max_cells: int = DEFAULT_MAX_CELLS) -> None:
    """Everything that can be checked before any work or any write, for the CLI, the add-on and scripts.

    The settings, the photos (present, cameras of a sane size, above the water), the
    warp grid against the photo size, the DSM grid against ``max_cells`` and the
    DSM files named in ``dsms`` (flag → path) exist.
    """
    settings.check()
    check_block(block, settings.water_level, max_pixels)
    if settings.mode != "direct":
        settings.warp.check(block)
    if settings.cell is not None:
        x0, x1, y0, y1 = block_extent(block, settings.water_level)
        cells = (x1 - x0) * (y1 - y0) / settings.cell ** 2
        if cells > max_cells:
            raise SettingsError(f"--cell {settings.cell:g} m gives about {cells:,.0f} DSM cells over the block's "
                                f"{x1 - x0:.0f} x {y1 - y0:.0f} m, over the limit of {max_cells:,} (--max-cells)")
    for flag, path in (dsms or {}).items():
        if path is not None and not os.path.isfile(path):
            raise InputError(path, f"{flag}: DSM file does not exist")


def check_block(block: Block, water_level: float | None, max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
    """Photos present, every camera within ``max_pixels``, every camera above the water (when there is one)."""
    missing = [im.name for im in block.images if not im.path]
    if missing:
        raise InputError(block.source, f"{len(missing)} photo(s) not found, e.g. {missing[0]}")
    for cid, cam in block.cameras.items():
        check_pixels(block.source, cam.width, cam.height, max_pixels, what=f"camera {cid}")
    if water_level is not None:
        WaterSurface.horizontal(water_level).check_cameras_above(block.centres, block.names)


def block_extent(block: Block, z: float) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of every photo's footprint on the plane Z = ``z``."""
    pts = np.concatenate([ground_points(block.camera_of(im), im.pose, z, max(2, max(block.camera_of(im).width,
                          block.camera_of(im).height) // 8)) for im in block.images])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return float(pts[:, 0].min()), float(pts[:, 0].max()), float(pts[:, 1].min()), float(pts[:, 1].max())


def check_overlap(raster: Raster, block: Block, path: str) -> float:
    """Refuse a DSM with no valid cell under the photos; returns the share of footprint samples it covers."""
    z = float(np.nanmedian(raster.data)) if raster.valid.any() else 0.0
    pts = np.concatenate([ground_points(block.camera_of(im), im.pose, z, max(2, max(block.camera_of(im).width,
                          block.camera_of(im).height) // 16)) for im in block.images])
    share = float(np.isfinite(raster.sample_nearest(pts[:, 0], pts[:, 1])).mean())
    if share == 0.0:
        x0, x1, y0, y1 = raster.extent
        bx0, bx1, by0, by1 = block_extent(block, z)
        raise InputError(path, f"the DSM does not overlap the photos' footprints: no valid cell of its "
                         f"{x0:.1f}..{x1:.1f} x {y0:.1f}..{y1:.1f} lies under the photos' {bx0:.1f}..{bx1:.1f} x "
                         f"{by0:.1f}..{by1:.1f} (block frame); another coordinate system, or the block's origin "
                         "not applied?")
    return share


def _fingerprint(block: Block, settings: CorrectionSettings, provisional: str | None) -> dict:
    """What a resumed run must share with the run in the folder: content and real paths, not spellings."""
    keep = asdict(settings)
    for k in ("iterations", "tolerance", "threads", "stop_on_divergence"):
        keep.pop(k)
    keep["z_range"] = list(keep["z_range"]) if keep["z_range"] else None
    keep["cameras"] = real(block.source) if block.source else None
    keep["cameras_digest"] = block_digest(block)
    keep["photos"] = sorted(real(im.path) for im in block.images if im.path)
    keep["provisional_dsm"] = real(provisional) if provisional else None
    return keep


def block_digest(block: Block) -> str:
    """A digest of the block's cameras, names and poses (the content, whatever file it came from)."""
    h = hashlib.sha256()
    for cid, cam in sorted(block.cameras.items()):
        h.update(json.dumps([cid, cam.model, cam.width, cam.height, cam.params.tolist()]).encode())
    for im in block.images:
        h.update(json.dumps([im.name, im.camera_id, im.pose.rotation.tolist(), im.pose.centre.tolist()]).encode())
    h.update(json.dumps(block.origin.tolist()).encode())
    return h.hexdigest()[:32]


def _same_run(old: dict, new: dict, defaults: dict) -> list[str]:
    """The settings that differ; paths recorded by older versions are compared as real paths."""
    def norm(key: str, value):
        if key in ("cameras", "provisional_dsm") and isinstance(value, str):
            return real(value)
        if key == "photos" and isinstance(value, list):
            return sorted(real(v) for v in value)
        return value
    diff = []
    for k in sorted(set(new) | set(old)):
        if k == "cameras_digest" and k not in old:
            continue                                   # older runs recorded no digest
        if norm(k, new.get(k)) != norm(k, old.get(k, defaults.get(k))):
            diff.append(k)
    return diff


def _iter_dir(out: str, k: int) -> str:
    return os.path.join(out, f"iter_{k:02d}")


def _write_json(path: str, data: dict) -> None:
    with atomic_path(path, ".json") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=1, sort_keys=True)


def _read_json(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except ValueError as exc:
        raise InputError(path, f"damaged run file ({exc}): delete it to redo that step") from None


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


@dataclass
class _Run:
    """The state one correction run carries between its steps."""

    block: Block
    out: str
    settings: CorrectionSettings
    surface: WaterSurface
    report: dict
    progress: Progress | None
    cancelled: CancelCheck | None
    reference: Raster | None
    z_range: tuple[float, float] | None = None
    grid: Raster | None = None

    def stage(self, k: int, label: str) -> Progress:
        total_steps = 1 + (1 if self.settings.mode == "direct" else self.settings.iterations)

        def cb(done: int, total: int, msg: str) -> None:
            if self.progress is not None:
                frac = (k + done / max(total, 1)) / total_steps
                self.progress(int(round(frac * 1000)), 1000, f"iteration {k}: {label} {done}/{total}")
        return cb

    def finish_iteration(self, k: int, st: dict) -> Raster:
        """Read back what was written (float32 on disk), so fresh and resumed runs go on identically."""
        dsm = _load_local(os.path.join(_iter_dir(self.out, k), "dsm.tif"), self.block)
        if self.reference is not None:
            st["accuracy"] = compare_surfaces(dsm, self.reference, self.settings.water_level, gsd=self.report["gsd"])
        self.report["iterations"].append(st)
        return dsm


def run_correction(block: Block, out: str, settings: CorrectionSettings, provisional_dsm: str | None = None,
                   resume_with: str | None = None, reference: Raster | None = None,
                   progress: Progress | None = None, cancelled: CancelCheck | None = None,
                   max_pixels: int = DEFAULT_MAX_PIXELS, max_cells: int = DEFAULT_MAX_CELLS) -> dict:
    """Run (or resume) the loop; returns the report (also written to OUT/report.json).

    Nothing is written before :func:`validate` passes; one process at a time holds the
    run folder (:class:`~.runlock.FolderLock`).
    """
    validate(block, settings, {"--dsm": provisional_dsm, "--resume-with": resume_with}, max_pixels, max_cells)
    check_output(out, {"--images": _photos_root(block), "--cameras": block.source, "--dsm": provisional_dsm,
                       "--resume-with": resume_with})
    with FolderLock(out):
        return _run_locked(block, out, settings, provisional_dsm, resume_with, reference, progress, cancelled)


def _photos_root(block: Block) -> str | None:
    """The photos folder: where every photo's path ends with its relative name."""
    for im in block.images:
        if im.path and im.rel and os.path.normpath(im.path).endswith(os.path.normpath(im.rel)):
            return os.path.normpath(im.path)[: -len(os.path.normpath(im.rel))] or os.curdir
    return None


def _run_locked(block: Block, out: str, settings: CorrectionSettings, provisional_dsm: str | None,
                resume_with: str | None, reference: Raster | None, progress: Progress | None,
                cancelled: CancelCheck | None) -> dict:
    fp = _fingerprint(block, settings, provisional_dsm)
    _check_or_record(out, fp, settings)
    clean_temporaries(out, *(e.path for e in os.scandir(out) if e.is_dir() and e.name.startswith("iter_")))
    gsd = block.mean_gsd(settings.water_level)
    tol = settings.tolerance if settings.tolerance is not None else gsd
    report: dict = {"settings": {**fp, "iterations": settings.iterations, "tolerance": tol}, "gsd": gsd,
                    "iterations": [], "status": "running", "notes": []}
    run = _Run(block, out, settings, WaterSurface.horizontal(settings.water_level), report, progress, cancelled,
               reference)
    t_run = time.perf_counter()
    prev = _iteration_zero(run, provisional_dsm)
    last = 1 if settings.mode == "direct" else settings.iterations
    status, diverged = "finished", None
    for k in range(1, last + 1):
        st = _iteration(run, k, prev, resume_with)
        if st is None:                                  # waiting for an external DSM
            return report
        if "empty" in st:
            diverged = st["empty"]
            break
        resume_with = None
        prev = run.finish_iteration(k, st)
        ch = st.get("change", {}).get("mean_abs")
        diverged = divergence(report["iterations"]) if settings.stop_on_divergence else None
        if diverged:
            break
        if settings.mode != "direct" and ch is not None and ch < tol and k < last:
            status = f"converged after iteration {k}: mean absolute change {ch:.4f} m < tolerance {tol:.4f} m"
            break
    final = report["iterations"][-1]["iteration"]
    if diverged:
        final = best_iteration(report["iterations"])
        status = f"diverged: {diverged}; kept iteration {final}"
    report.update(status=status, diverged=bool(diverged), best_iteration=final,
                  seconds=round(time.perf_counter() - t_run, 2),
                  final_dsm=os.path.join(_iter_dir(out, final), "dsm.tif"))
    _write_json(os.path.join(out, "report.json"), report)
    return report


def _check_or_record(out: str, fp: dict, settings: CorrectionSettings) -> None:
    """A rerun must have this run's settings; a new run records them."""
    run_path = os.path.join(out, "run.json")
    if os.path.isfile(run_path):
        # A setting a run from an older version did not record had its default then.
        defaults = asdict(CorrectionSettings(settings.water_level, settings.ior))
        diff = _same_run(_read_json(run_path), fp, defaults)
        if diff:
            raise SettingsError(f"{out} holds a run with other settings ({', '.join(diff)}): "
                                "use another --out, or delete it to start again")
    else:
        _write_json(run_path, fp)


def _iteration_zero(run: _Run, provisional_dsm: str | None) -> Raster:
    """The provisional DSM: given, or matched from the original photos."""
    d0 = _iter_dir(run.out, 0)
    stats0 = os.path.join(d0, "stats.json")
    z_range = run.settings.z_range
    if not os.path.isfile(stats0):
        t0 = time.perf_counter()
        if provisional_dsm:
            dsm0 = _load_local(provisional_dsm, run.block)
            source = {"source": "given", "path": os.path.abspath(provisional_dsm)}
        else:
            check_cancel(run.cancelled, "the provisional DSM")
            if z_range is None:
                z_range = estimate_z_range(run.block)
            res = build_dsm(run.block, cell=run.settings.cell, z_range=z_range, settings=MatchSettings(),
                            threads=run.settings.threads, progress=run.stage(0, "matching"), cancelled=run.cancelled)
            dsm0 = res.raster
            source = {"source": "embedded matcher, original photos", **res.stats()}
        if not dsm0.valid.any():
            raise InputError(provisional_dsm or run.block.source, "the provisional DSM has no valid cell: "
                             "nothing was written; give --dsm, or check the photos and --z-range")
        check_overlap(dsm0, run.block, provisional_dsm or os.path.join(d0, "dsm.tif"))
        os.makedirs(d0, exist_ok=True)
        _save_dsm(dsm0, run.block, os.path.join(d0, "dsm.tif"))
        _write_json(stats0, {"iteration": 0, **source, "valid_share": float(dsm0.valid.mean()),
                             "seconds": round(time.perf_counter() - t0, 2),
                             "z_range": list(z_range) if z_range else None})
    st0 = _read_json(stats0)
    prev = run.finish_iteration(0, st0)
    if z_range is None:
        z_range = tuple(st0["z_range"]) if st0.get("z_range") else (float(np.nanpercentile(prev.data, 1)),
                                                                       float(np.nanpercentile(prev.data, 99)))
    run.z_range = z_range
    cell = run.settings.cell
    run.grid = prev if cell is None or abs(prev.cell - cell) < 1e-9 else None
    return prev


def _iteration(run: _Run, k: int, prev: Raster, resume_with: str | None) -> dict | None:
    """Iteration ``k`` (resumed when finished): its statistics; None while waiting for an external DSM;
    a dict with ``empty`` when the new DSM came out empty (nothing of the iteration is kept)."""
    s, dk = run.settings, _iter_dir(run.out, k)
    stats_k = os.path.join(dk, "stats.json")
    if os.path.isfile(stats_k):
        return _read_json(stats_k)
    os.makedirs(dk, exist_ok=True)
    t0 = time.perf_counter()
    st: dict = {"iteration": k, "mode": s.mode}
    if s.mode == "direct":
        res = build_dsm(run.block, grid=run.grid, cell=s.cell, z_range=run.z_range, surface=run.surface, ior=s.ior,
                        settings=MatchSettings(), threads=s.threads, progress=run.stage(k, "refracted matching"),
                        cancelled=run.cancelled)
        new, st["dsm"] = res.raster, res.stats()
    else:
        warped, wstats = _warp_iteration(run.block, prev, run.surface, s, dk, run.stage(k, "warp"), run.cancelled)
        st["warp"] = _warp_summary(wstats)
        st["warp_seconds"] = round(time.perf_counter() - t0, 2)
        if st["warp"]["copied"] == st["warp"]["photos"] and st["warp"]["submerged"] == 0:
            run.report["notes"].append(f"iteration {k}: no photo moved (no grid ray reached the DSM below the "
                                       "water): check --water-level against the DSM's heights")
        if s.dsm_source == "external":
            new = _external_dsm(run, k, dk, warped, st, resume_with)
            if new is None:
                return None
        else:
            t1 = time.perf_counter()
            check_cancel(run.cancelled, "the DSM of the warped photos")
            res = build_dsm(warped, grid=run.grid, cell=s.cell, z_range=_widen(run.z_range, prev),
                            settings=MatchSettings(), threads=s.threads, progress=run.stage(k, "matching"),
                            cancelled=run.cancelled)
            new, st["dsm"] = res.raster, res.stats()
            st["dsm_seconds"] = round(time.perf_counter() - t1, 2)
            if new.valid.any() and s.relaxation != 1.0:
                new = _relaxed(new, prev, s.water_level, s.relaxation)
                _save_dsm(res.raster, run.block, os.path.join(dk, "dsm_matched.tif"))
    if not new.valid.any():
        return {"empty": f"iteration {k}'s DSM came out empty (no cell matched); nothing of it was kept"}
    _save_dsm(new, run.block, os.path.join(dk, "dsm.tif"))
    st["change"] = surface_change(new, prev, s.water_level)
    st["valid_share"] = float(new.valid.mean())
    st["seconds"] = round(time.perf_counter() - t0, 2)
    _write_json(stats_k, st)
    return st


def _external_dsm(run: _Run, k: int, dk: str, warped: Block, st: dict, resume_with: str | None) -> Raster | None:
    """The DSM the user built from iteration ``k``'s photos, or None (the run waits for it)."""
    if not os.path.isfile(os.path.join(dk, "README.txt")):
        _export_for_external(warped, dk, k)
    if resume_with is None:
        _write_json(os.path.join(dk, "waiting.json"), st)
        run.report["status"] = f"waiting for an external DSM of iteration {k}"
        run.report["waiting_for"] = {"iteration": k, "photos": os.path.join(dk, "images"),
                                     "cameras": os.path.join(dk, "colmap")}
        _write_json(os.path.join(run.out, "report.json"), run.report)
        return None
    new = _load_local(resume_with, run.block)
    share = check_overlap(new, run.block, resume_with)
    st["dsm"] = {"source": "external", "path": os.path.abspath(resume_with), "footprint_coverage": share}
    return new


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
    stats = warp_block(block, RaycastGrid(extended(dsm, band)), surface, settings.ior, images_dir,
                       os.path.join(dk, "warp"), settings.warp, threads=settings.threads, progress=progress,
                       cancelled=cancelled)
    images = [BlockImage(im.name, im.camera_id, im.pose, os.path.join(images_dir, im.output_name), im.output_name)
              for im in block.images]
    return block.with_images(images), stats


def _export_for_external(block: Block, dk: str, k: int) -> None:
    names = [BlockImage(im.output_name, im.camera_id, im.pose, im.path, im.output_name) for im in block.images]
    b = block.with_images(names)
    write_colmap(b, os.path.join(dk, "colmap"))
    write_metashape_xml(b, os.path.join(dk, "cameras.xml"))
    with atomic_path(os.path.join(dk, "README.txt"), ".txt") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(_EXTERNAL_NOTE.format(k=k, prev=k - 1))


def read_report(out: str) -> dict:
    path = os.path.join(out, "report.json")
    if not os.path.isfile(path):
        raise InputError(path, "no report: the run has not finished an iteration")
    return _read_json(path)

