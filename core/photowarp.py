"""Warp whole photos: read, build the map, resample, write in the same format (METHOD §4).

One photo at a time per worker, a bounded number in flight, so memory does not
grow with the block. Originals are only read; outputs are written atomically with
the input's format and bit depth (JPEG: Exif, XMP and ICC carried over). A photo
with no submerged grid node is copied byte for byte. Per-photo statistics are
written beside the outputs (``NAME.json`` in ``stats_dir``) so an interrupted run
resumes with nothing lost.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass

import cv2
import numpy as np

from .atomic import atomic_path
from .block import Block, BlockImage
from .errors import InputError
from .jpeg_meta import metadata_segments, with_metadata
from .photos import decode_photo
from .progress import CancelCheck, Progress, check_cancel
from .raycast import RaycastGrid
from .surface import WaterSurface
from .warp import forward_map, invert_map, warp_image


@dataclass(frozen=True)
class WarpSettings:
    mode: str = "snell"
    step: int = 16
    jpeg_quality: int = 95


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
    t0 = time.perf_counter()
    camera = block.camera_of(image)
    if image.path is None:
        raise InputError(block.source, f"no photo file for image {image.name!r}")
    ext = os.path.splitext(image.path)[1].lower()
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


def warp_block(block: Block, dsm: RaycastGrid, surface: WaterSurface, ior: float, out_dir: str,
               stats_dir: str, settings: WarpSettings = WarpSettings(), threads: int | None = None,
               progress: Progress | None = None, cancelled: CancelCheck | None = None) -> list[dict]:
    """Warp every photo of the block into ``out_dir`` (same names); finished photos are skipped."""
    surface.check_cameras_above(block.centres, block.names)
    os.makedirs(out_dir, exist_ok=True)
    os.makedirs(stats_dir, exist_ok=True)
    jobs, results = [], {}
    for im in block.images:
        if im.path is None:
            raise InputError(block.source, f"no photo file for image {im.name!r}")
        name = os.path.basename(im.path)
        out = os.path.join(out_dir, name)
        meta = os.path.join(stats_dir, name + ".json")
        if os.path.isfile(out) and os.path.isfile(meta):
            with open(meta, encoding="utf-8") as fh:
                results[im.name] = json.load(fh)
        else:
            jobs.append((im, out, meta))
    total, done = len(block.images), len(results)
    if progress is not None and done:
        progress(done, total, "resumed")

    def one(im: BlockImage, out: str, meta: str) -> dict:
        st = warp_photo(block, im, dsm, surface, ior, out, settings)
        with atomic_path(meta, ".json") as tmp, open(tmp, "w", encoding="utf-8") as fh:
            json.dump(st, fh)
        return st

    workers = threads or min(4, os.cpu_count() or 1)
    pending: dict[Future, BlockImage] = {}
    queue = list(jobs)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        while queue or pending:
            while queue and len(pending) < 2 * workers and not (cancelled is not None and cancelled()):
                im, out, meta = queue.pop(0)
                pending[pool.submit(one, im, out, meta)] = im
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
