"""Sun glint: saturated specular highlights on the water, as a per-photo mask the dense matcher leaves out.

A wavy sea mirrors the sun wherever a facet's normal bisects the sun and the camera: near-white
blobs that move from photo to photo (each photo sees another sea), so any match on them is wrong.
A pixel is glint when every channel is at or above ``threshold`` (a share of the largest value
of the photo's type: 255 for 8-bit, 65535 for 16-bit); the blobs are grown by ``grow`` pixels
to take their blurred rims too. Optionally only where the pixel's ray meets the water before
the ground (:func:`over_water`: the water surface, and the DSM when one is known), so that
white roofs or surf on land stay in.

On calm water without highlights the mask is empty, and the matcher's result is exactly the
one without masking.
"""
from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from .camera import Camera, Pose, backproject
from .raycast import RaycastGrid
from .surface import Surface

#: the share of the type's largest value every channel must reach
DEFAULT_THRESHOLD = 0.98
#: pixels the saturated blobs are grown by
DEFAULT_GROW = 3


def type_max(image: NDArray) -> float:
    """The largest value of the photo's sample type (1.0 for floating-point photos)."""
    if np.issubdtype(image.dtype, np.integer):
        return float(np.iinfo(image.dtype).max)
    return 1.0


def saturated(image: NDArray, threshold: float = DEFAULT_THRESHOLD) -> NDArray[np.bool_]:
    """Pixels whose every colour channel (alpha aside) is at least ``threshold`` of the type's maximum."""
    if image.ndim == 3:
        image = image[..., :3] if image.shape[2] >= 3 else image[..., :1]
        low = image.min(axis=2)
    else:
        low = image
    return low >= threshold * type_max(image)


def glint_mask(image: NDArray, threshold: float = DEFAULT_THRESHOLD, grow: int = DEFAULT_GROW) -> NDArray[np.bool_]:
    """The saturated highlights of one photo, grown by ``grow`` pixels (a disc), as a boolean mask."""
    sat = saturated(image, threshold)
    if grow > 0 and sat.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
        sat = cv2.dilate(sat.astype(np.uint8), k) > 0
    return sat


def over_water(mask: NDArray[np.bool_], camera: Camera, pose: Pose, surface: Surface,
               dsm: RaycastGrid | None = None) -> NDArray[np.bool_]:
    """``mask`` kept only where the pixel's ray meets the water surface before the ground.

    Without a DSM every ray that reaches the water counts; with one, rays that meet the ground
    above the water first (land) are dropped. Pixels in COLMAP convention (centres at +0.5).
    """
    rows, cols = np.nonzero(mask)
    out = np.zeros_like(mask)
    if rows.size == 0:
        return out
    px = np.column_stack([cols + 0.5, rows + 0.5]).astype(np.float64)
    d = backproject(camera, pose, px)
    o = np.broadcast_to(pose.centre, d.shape)
    t_water, _ = surface.intersect(o, d)
    keep = np.isfinite(t_water)
    if dsm is not None and keep.any():
        hits = dsm.intersect(o[keep], d[keep])
        land = hits.hit & (surface.signed_height(np.where(hits.hit[:, None], hits.points, 0.0)) >= 0.0)
        idx = np.flatnonzero(keep)
        keep[idx[land]] = False
    out[rows[keep], cols[keep]] = True
    return out


def masked_share(mask: NDArray[np.bool_]) -> float:
    """The share of the photo's pixels the mask takes out."""
    return float(mask.mean()) if mask.size else 0.0
