"""Sub-pixel displacement between two images of the same scene, by patch phase correlation.

Used to check the warp against renders without water (the warp's fixed point: with the true seabed a warped photo equals one taken without water)
and the simulator's cameras against the core's projection.
"""
from __future__ import annotations

import os

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.camera import backproject


def patch_offsets(reference: NDArray, moving: NDArray, points: ArrayLike, points_moving: ArrayLike | None = None,
                  size: int = 31, min_response: float = 0.2) -> NDArray[np.float64]:
    """Offsets (N, 2) of ``moving`` against ``reference`` around COLMAP pixel ``points``.

    The patch of ``moving`` is taken at ``points_moving`` (default: the same pixels).
    A patch touching black (no data) or with a weak correlation peak gives NaN.
    """
    a = _gray32(reference)
    b = _gray32(moving)
    pa = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pb = pa if points_moving is None else np.asarray(points_moving, dtype=np.float64).reshape(-1, 2)
    win = cv2.createHanningWindow((size, size), cv2.CV_32F)
    out = np.full((len(pa), 2), np.nan)
    for k, (p, q) in enumerate(zip(pa, pb)):
        pr = cv2.getRectSubPix(a, (size, size), (float(p[0] - 0.5), float(p[1] - 0.5)))
        pm = cv2.getRectSubPix(b, (size, size), (float(q[0] - 0.5), float(q[1] - 0.5)))
        if pr.min() <= 0 or pm.min() <= 0 or pr.std() < 1e-3:
            continue
        (dx, dy), resp = cv2.phaseCorrelate(pr, pm, win)
        if resp >= min_response:
            out[k] = (dx, dy)
    return out


def _gray32(image: NDArray) -> NDArray[np.float32]:
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    return image.astype(np.float32)


def fixed_point_offsets(block, warped_dir: str, dry_dir: str, truth, water_level: float, spacing: int = 12,
                        min_depth: float = 0.5, border: int = 24) -> NDArray[np.float64]:
    """|offset| (px) between warped photos and photos without water, over submerged pixels.

    ``block`` holds the cameras; photos of the same names are read from both folders.
    ``truth`` is a :class:`~.raycast.RaycastGrid` of the true surface: a pixel counts as
    submerged when its straight ray (the photo without water) meets the truth more than
    ``min_depth`` below the water. Patches touching black (uncovered) pixels are skipped.
    """
    out = []
    for im in block.images:
        cam = block.camera_of(im)
        ys, xs = np.mgrid[border:cam.height - border:spacing, border:cam.width - border:spacing]
        pix = np.column_stack([xs.ravel() + 0.5, ys.ravel() + 0.5])
        hits = truth.intersect(im.pose.centre[None], backproject(cam, im.pose, pix))
        wet = hits.hit & (np.nan_to_num(hits.points[:, 2], nan=np.inf) < water_level - min_depth)
        name = os.path.basename(im.path or im.name)
        dry = cv2.imread(os.path.join(dry_dir, name), cv2.IMREAD_UNCHANGED)
        warped = cv2.imread(os.path.join(warped_dir, name), cv2.IMREAD_UNCHANGED)
        out.append(patch_offsets(dry, warped, pix[wet]))
    offs = np.concatenate(out) if out else np.zeros((0, 2))
    return np.linalg.norm(offs[np.isfinite(offs[:, 0])], axis=1)
