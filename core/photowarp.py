"""Warp whole photos: read, build the map, resample, write in the same format (Skarlatos & Agrafiotis (2018), §2.2).

One photo at a time per worker, a bounded number in flight, so memory does not
grow with the block. Originals are only read; outputs are written atomically with
the input's format and bit depth (JPEG: Exif, XMP and ICC carried over). A photo
with no submerged grid node is copied byte for byte. Per-photo statistics are
written beside the outputs (``NAME.json`` in ``stats_dir``) so an interrupted run
resumes with nothing lost.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

import cv2
import numpy as np

from .atomic import atomic_path, read_json, write_json
from .block import Block, BlockImage
from .cluster import local, share, slots
from .errors import BathywarpError, InputError, SettingsError, is_user_fault
from .jpeg_meta import metadata_segments, with_metadata
from .photos import decode_photo
from .outputs import check_not_inputs
from .progress import CancelCheck, Progress, check_cancel
from .raycast import RaycastGrid
from .runlock import clean_temporaries
from .surface import WaterSurface
from .threads import budget, cpu_count, share_of
from .warp import forward_map, invert_map, warp_image


@dataclass(frozen=True)
class WarpSettings:
    mode: str = "snell"
    step: int = 16
    jpeg_quality: int = 95

    def check(self, block: Block | None = None) -> None:
        """Refuse settings the warp cannot use; with ``block``, also a grid too coarse for its photos."""
        if self.mode not in ("paper", "snell"):
            raise SettingsError(f"warp mode must be 'paper' or 'snell', got {self.mode!r}")
        if int(self.step) != self.step or self.step < 2:
            raise SettingsError(f"--step {self.step} must be a whole number of pixels, at least 2")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise SettingsError(f"--jpeg-quality {self.jpeg_quality} must be between 1 and 100")
        if block is not None and block.cameras:
            smallest = min(min(c.width, c.height) for c in block.cameras.values())
            most = max(2, smallest // MIN_GRID_NODES)
            if self.step > most:
                raise SettingsError(f"--step {self.step} px leaves fewer than {MIN_GRID_NODES} grid nodes across "
                                    f"the smallest photo side ({smallest} px): the warp would be too coarse to "
                                    f"follow the seabed; use at most {most} (default 16)")


#: The warp grid needs at least this many nodes across a photo's short side.
MIN_GRID_NODES = 4


def _encode(image: np.ndarray, ext: str, quality: int) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext in (".jpg", ".jpeg") else []
    if ext in (".tif", ".tiff"):
        params = [cv2.IMWRITE_TIFF_COMPRESSION, 5]     # LZW, lossless
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise OSError(f"OpenCV cannot encode {ext} images")
    return buf.tobytes()


def _read_bytes(path: str) -> bytes:
    if not os.path.isfile(path):
        raise InputError(path, "photo does not exist")
    with open(path, "rb") as fh:
        return fh.read()


def warp_photo(block: Block, image: BlockImage, dsm: RaycastGrid, surface: WaterSurface, ior: float,
               out_path: str, settings: WarpSettings = WarpSettings()) -> dict:
    """Warp one photo into ``out_path``; returns its statistics."""
    return warp_one(block.camera_of(image), image, dsm, surface, ior, out_path, settings, block.source)


def warp_one(camera, image: BlockImage, dsm: RaycastGrid, surface: WaterSurface, ior: float, out_path: str,
             settings: WarpSettings = WarpSettings(), source: str | None = None) -> dict:
    """:func:`warp_photo` on plain data (the photo's camera instead of the block): what a worker runs."""
    t0 = time.perf_counter()
    if image.path is None:
        raise InputError(source, f"no photo file for image {image.name!r}")
    ext = os.path.splitext(image.path)[1].lower()
    try:
        return _warp_photo(image, camera, dsm, surface, ior, out_path, settings, ext, t0)
    except Exception as exc:
        if is_user_fault(exc) and not isinstance(exc, (BathywarpError, OSError)):
            raise InputError(image.path, f"cannot be warped: {exc}") from exc
        raise


def _warp_photo(image: BlockImage, camera, dsm: RaycastGrid, surface: WaterSurface, ior: float,
                out_path: str, settings: WarpSettings, ext: str, t0: float) -> dict:
    assert image.path is not None
    with ThreadPoolExecutor(max_workers=1) as reader:
        # Decode while the map is computed (OpenCV releases the GIL): the warp costs little more
        # than reading and writing the photo.
        raw = reader.submit(_read_bytes, image.path)
        pixels = reader.submit(lambda: decode_photo(raw.result(), image.path, camera))
        fwd = forward_map(camera, image.pose, dsm, surface, ior, settings.mode, settings.step)
        stats: dict = {"photo": image.name, **fwd.counts}
        if not fwd.moved.any():
            pixels.result()                           # still checks the photo is readable and sized right
            with atomic_path(out_path, ext) as tmp:
                shutil.copyfile(image.path, tmp)
            stats.update(copied=True, max_shift_px=0.0, mean_shift_px=0.0, inverse_residual_px=0.0)
        else:
            inv = invert_map(fwd)
            warped = warp_image(pixels.result(), inv)
            data = _encode(warped, ext, settings.jpeg_quality)
            if ext in (".jpg", ".jpeg"):
                data = with_metadata(data, metadata_segments(raw.result()))
            with atomic_path(out_path, ext) as tmp, open(tmp, "wb") as fh:
                fh.write(data)
            shift = np.linalg.norm(fwd.displacement, axis=-1)[fwd.moved]
            stats.update(copied=False, max_shift_px=float(shift.max()), mean_shift_px=float(shift.mean()),
                         inverse_residual_px=float(np.percentile(inv.residual, 99)),
                         inverse_folds=int(np.sum(inv.residual > 0.1)))
    stats["seconds"] = round(time.perf_counter() - t0, 3)
    return stats


def warp_key(block: Block, image: BlockImage, dsm: RaycastGrid, surface: WaterSurface, ior: float,
             settings: WarpSettings, dsm_digest: str) -> str:
    """A digest of everything one warped photo depends on: a resumed photo must match it."""
    cam = block.camera_of(image)
    parts = {"settings": [settings.mode, int(settings.step), int(settings.jpeg_quality)], "ior": float(ior),
             "surface": surface.key(), "dsm": dsm_digest,
             "camera": [cam.model, cam.width, cam.height, *map(float, cam.params)],
             "pose": [float(v) for v in (*image.pose.rotation.ravel(), *image.pose.centre)],
             "photo": photo_signature(image.path) if image.path else None}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode("utf-8")).hexdigest()[:32]


def photo_signature(path: str) -> list:
    """A photo's identity that survives moving or copying it: its size and a digest of its first 64 KiB."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
        size = os.fstat(fh.fileno()).st_size
    return [size, hashlib.sha256(head).hexdigest()[:24]]


def output_paths(block: Block, out_dir: str, stats_dir: str) -> list[tuple[str, str]]:
    """(photo, statistics) paths of every image: sub-folders mirrored, clashes and inputs refused."""
    block.require_photos()
    paths, seen = [], {}
    for im in block.images:
        rel = im.output_name
        key = os.path.normcase(rel)
        if key in seen:
            raise InputError(im.path, f"photos {seen[key]!r} and {im.name!r} would both be written as {rel!r}")
        seen[key] = im.name
        paths.append((os.path.join(out_dir, rel), os.path.join(stats_dir, rel + ".json")))
    check_not_inputs([p for p, _ in paths], [im.path for im in block.images if im.path], "the warped photo")
    return paths


def warp_task(camera, image: BlockImage, dsm: RaycastGrid, surface: WaterSurface, ior: float, out: str, meta: str,
              key: str, settings: WarpSettings, source: str | None = None, threads: int = 1) -> dict:
    """One photo warped into ``out`` and its statistics written to ``meta``: the task of :func:`warp_block`,
    in a thread here or on a cluster worker (top level and plain data, so it pickles), with ``threads``
    threads for its ray casting (:mod:`.threads`)."""
    with budget(threads):
        st = {**warp_one(camera, image, local(dsm), local(surface), ior, out, settings, source), "key": key}
    write_json(meta, st, indent=None, sort_keys=False)
    return st


def warp_block(block: Block, dsm: RaycastGrid, surface: WaterSurface, ior: float, out_dir: str,
               stats_dir: str, settings: WarpSettings = WarpSettings(), threads: int | None = None,
               progress: Progress | None = None, cancelled: CancelCheck | None = None,
               executor: Executor | None = None) -> list[dict]:
    """Warp every photo of the block into ``out_dir`` (sub-folders mirrored); finished photos are skipped.

    A finished photo is kept only when it was warped with the same settings, DSM,
    water surface, camera and source photo; otherwise the run is refused. ``executor``
    (see :mod:`.cluster`): where the photos are warped, one task each; default a pool of
    ``threads`` threads here. On a cluster the workers read and write the same paths.
    """
    settings.check(block)
    surface.check_cameras_above(block.centres, block.names)
    paths = output_paths(block, out_dir, stats_dir)
    digest = dsm.raster.digest()
    jobs, results = [], {}
    for im, (out, meta) in zip(block.images, paths):
        key = warp_key(block, im, dsm, surface, ior, settings, digest)
        if os.path.isfile(out) and os.path.isfile(meta):
            old = read_json(meta)
            if old.get("key", key) != key:
                raise SettingsError(f"{out_dir} holds {im.output_name} warped with other settings, another DSM "
                                    "or another photo: use another output folder, or delete it to start again")
            results[im.name] = old
        else:
            jobs.append((im, out, meta, key))
    for folder in sorted({os.path.dirname(p) for pair in paths for p in pair}):
        os.makedirs(folder, exist_ok=True)
        clean_temporaries(folder)
    total, done = len(block.images), len(results)
    if progress is not None and done:
        progress(done, total, "resumed")

    total_threads = threads or min(4, cpu_count())
    workers = slots(executor, total_threads)
    # Threads for each photo's own work: a share of this pool's; one on a cluster (a task per worker thread).
    inner = 1 if executor is not None else share_of(total_threads, min(workers, max(1, len(jobs))))
    pending: dict[Future, BlockImage] = {}
    queue = list(jobs)
    with contextlib.ExitStack() as stack:
        pool = executor if executor is not None else stack.enter_context(ThreadPoolExecutor(max_workers=workers))
        # On a cluster the DSM and the water surface are sent to every worker once, not with every photo.
        grid, water = (share(executor, dsm), share(executor, surface)) if jobs else (dsm, surface)
        while queue or pending:
            while queue and len(pending) < 2 * workers and not (cancelled is not None and cancelled()):
                im, out, meta, key = queue.pop(0)
                pending[pool.submit(warp_task, block.camera_of(im), im, grid, water, ior, out, meta, key,
                                    settings, block.source, inner)] = im
            if not pending:
                break
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                im = pending.pop(fut)
                results[im.name] = fut.result()
                done += 1
                if progress is not None:
                    progress(done, total, os.path.basename(im.path or im.name))
    check_cancel(cancelled, "the photo warp")
    return [results[im.name] for im in block.images]
