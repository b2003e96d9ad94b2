"""The embedded dense matcher: stereo pairs with known poses → 3D points.

For a pair of photos: a common rectifying rotation (x along the baseline, z the
mean viewing direction), rectification maps built through the cameras' own models
(distortion included, no OpenCV camera conversion), OpenCV semi-global matching
with its left-right check and uniqueness test, and triangulation of every matched
pixel: straight rays in closed form, or refracted rays at the water (Skarlatos & Agrafiotis (2018), Eqs. 8-11)
for the direct, one-pass correction.

Rectified pixel coordinates follow OpenCV (pixel centres at integers); the maps
convert to the photos' COLMAP coordinates through :func:`to_opencv_pixels`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np
from numpy.typing import NDArray

from .block import Block
from .camera import Camera, Pose, backproject, ground_points, project, to_opencv_pixels
from .intersect import triangulate
from .surface import WaterSurface

MAX_RECT_SCALE = 1.6       # a rectified image is at most this much larger than the photo (per side)


@dataclass(frozen=True)
class Pair:
    left: int                 # indices into block.images
    right: int
    base_ratio: float         # baseline / distance to the ground
    overlap: float            # share of the left footprint seen by the right photo


@dataclass(frozen=True)
class MatchSettings:
    block_size: int = 5
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    min_base_ratio: float = 0.08
    max_base_ratio: float = 1.0
    min_overlap: float = 0.3
    views_per_point: int = 3   # pairs wanted over each part of the ground
    max_side: int = 2000       # photos larger than this (pixels, longer side) are matched at a reduced scale
    min_region: int = 400     # matched regions smaller than this (pixels) are dropped
    mask_glint: bool = True    # saturated highlights (sun glint, core.glint) take no part in matching


def select_pairs(block: Block, z_ground: float, settings: MatchSettings = MatchSettings()) -> list[Pair]:
    """Pairs chosen greedily to see every part of the ground by ``views_per_point`` pairs.

    Candidates need a baseline/distance ratio in [min, max] and an overlap of at least
    ``min_overlap``. Ground samples (a 24-column grid of each photo's footprint on the plane
    Z = ``z_ground``) count as covered by a pair when both photos see them; each pick
    maximises the samples it adds below the target, weighted by the pair's precision
    (wider baselines triangulate better). Sparse index sets and a lazy greedy (gains only
    shrink) keep this fast for blocks of hundreds of photos.
    """
    import heapq

    ims = block.images
    foot = [ground_points(block.camera_of(im), im.pose, z_ground,
                          step=max(2, max(block.camera_of(im).width, block.camera_of(im).height) // 24)) for im in ims]
    samples = np.concatenate(foot)
    # The samples sorted by x: each footprint's box is a slice of them, then a test in y.
    by_x = np.argsort(samples[:, 0], kind="stable")
    xs = samples[by_x, 0]
    seen: list[NDArray[np.int64]] = []
    for im, f in zip(ims, foot):
        cam = block.camera_of(im)
        lo, hi = f[:, :2].min(axis=0), f[:, :2].max(axis=0)
        near = by_x[np.searchsorted(xs, lo[0], "left"):np.searchsorted(xs, hi[0], "right")]
        near = np.sort(near[(samples[near, 1] >= lo[1]) & (samples[near, 1] <= hi[1])])
        px = project(cam, im.pose, samples[near])
        ok = np.all(np.isfinite(px), axis=1) & (px[:, 0] >= 0) & (px[:, 0] <= cam.width) \
            & (px[:, 1] >= 0) & (px[:, 1] <= cam.height)
        seen.append(near[ok])
    centres = block.centres
    dist = 0.5 * (np.abs(centres[:, None, 2] - z_ground) + np.abs(centres[None, :, 2] - z_ground))
    ratio = np.linalg.norm(centres[:, None] - centres[None], axis=2) / np.maximum(dist, 1e-9)
    cand: list[Pair] = []
    masks: list[NDArray[np.int64]] = []
    mark = np.zeros(len(samples), dtype=bool)       # the samples photo ``i`` sees (row-major pairs: i by i)
    marked = -1
    for i, j in zip(*np.nonzero(np.triu((ratio >= settings.min_base_ratio) & (ratio <= settings.max_base_ratio), 1))):
        if i != marked:
            if marked >= 0:
                mark[seen[marked]] = False
            mark[seen[i]] = True
            marked = i
        both = seen[j][mark[seen[j]]]               # sorted, as seen[j] is
        overlap = float(len(both) / max(1, len(seen[i])))
        if overlap >= settings.min_overlap:
            cand.append(Pair(int(i), int(j), float(ratio[i, j]), overlap))
            masks.append(both)
    weight = [min(p.base_ratio, 0.6) / 0.6 for p in cand]
    count = np.zeros(len(samples), dtype=int)
    floor = 0.02 * len(samples) / max(1, len(ims))
    heap = [(-weight[k] * len(masks[k]), k) for k in range(len(cand))]
    heapq.heapify(heap)
    chosen: list[Pair] = []
    while heap:
        _, k = heapq.heappop(heap)
        gain = weight[k] * int(np.sum(count[masks[k]] < settings.views_per_point))
        if heap and gain < -heap[0][0]:
            heapq.heappush(heap, (-gain, k))          # stale: gains only shrink, look again later
            continue
        if gain < floor:
            break
        chosen.append(cand[k])
        count[masks[k]] += 1
    return chosen


@dataclass(frozen=True)
class Rectification:
    """A rectified pair: shared rotation, focal, row offset; per-photo column offsets and maps."""

    rotation: NDArray[np.float64]         # world-from-rectified (columns: baseline, down, forward)
    focal: float
    size: tuple[int, int]                 # (width, height) of both rectified images
    cx: tuple[float, float]
    cy: float
    centres: tuple[NDArray[np.float64], NDArray[np.float64]]
    maps: tuple[tuple[NDArray[np.float32], NDArray[np.float32]], tuple[NDArray[np.float32], NDArray[np.float32]]]

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.centres[1] - self.centres[0]))

    def rays(self, cols: NDArray, rows: NDArray, which: int) -> NDArray[np.float64]:
        """World directions of rectified pixels of photo ``which`` (0 left, 1 right)."""
        d = np.column_stack([(cols - self.cx[which]) / self.focal, (rows - self.cy) / self.focal,
                             np.ones(len(cols))])
        return d @ self.rotation.T


def _border(camera: Camera, n: int = 48) -> NDArray[np.float64]:
    w, h = camera.width, camera.height
    t = np.linspace(0.0, 1.0, n)
    z = np.zeros(n)
    return np.concatenate([np.column_stack([t * w, z]), np.column_stack([t * w, z + h]),
                           np.column_stack([z, t * h]), np.column_stack([z + w, t * h])])


def rectifying_rotation(pose_l: Pose, pose_r: Pose) -> NDArray[np.float64]:
    """World-from-rectified rotation: x along the baseline, z the mean viewing direction."""
    ex = pose_r.centre - pose_l.centre
    ex = ex / np.linalg.norm(ex)
    a = pose_l.rotation[:, 2] + pose_r.rotation[:, 2]
    ez = a - (a @ ex) * ex
    ez = ez / np.linalg.norm(ez)
    return np.column_stack([ex, np.cross(ez, ex), ez])


def rectify(cam_l: Camera, pose_l: Pose, cam_r: Camera, pose_r: Pose,
            depth_range: tuple[float, float], scale: float = 1.0) -> Rectification:
    """Common rectification of two photos (the right photo lies along +x of the rectified frame).

    ``scale`` < 1 matches at a reduced resolution (the rectified focal is scaled; the
    maps still sample the full photos, which should then be low-pass filtered).

    The right photo's column offset makes the disparity zero at the middle of
    ``depth_range`` (rectified depths), and both images are cropped to the columns
    the two photos share plus half the disparity search on each side: SGM loses
    as many columns as its search is wide, so the search is centred on zero.
    """
    rot = rectifying_rotation(pose_l, pose_r)
    focal = float(0.5 * (np.mean(cam_l.focal) + np.mean(cam_r.focal))) * scale
    base = float(np.linalg.norm(pose_r.centre - pose_l.centre))
    boxes = []
    for cam, pose in ((cam_l, pose_l), (cam_r, pose_r)):
        d = backproject(cam, pose, _border(cam)) @ rot
        ahead = d[:, 2] > 1e-6
        uv = focal * d[ahead, :2] / d[ahead, 2:3]
        boxes.append((uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()))
    z_near, z_far = min(depth_range), max(depth_range)
    z_mid = 2.0 / (1.0 / z_near + 1.0 / z_far)            # disparity is linear in 1/Z
    shift = focal * base / z_mid                           # right column offset, relative to the left
    half = 0.5 * focal * base * (1.0 / z_near - 1.0 / z_far) + 2.0
    lo = max(boxes[0][0], boxes[1][0] + shift)             # shared columns in left-image coordinates
    hi = min(boxes[0][1], boxes[1][1] + shift)
    v_lo, v_hi = max(boxes[0][2], boxes[1][2]), min(boxes[0][3], boxes[1][3])
    limit = MAX_RECT_SCALE * scale * max(cam_l.width, cam_l.height, cam_r.width, cam_r.height)
    width = int(np.ceil(min(max(hi - lo, 0.0) + 2 * half, limit)))
    height = int(np.ceil(min(max(v_hi - v_lo, 0.0), limit)))
    cx_l = float(-0.5 * (lo + hi) + width / 2.0)
    cxs = (cx_l, cx_l + shift)
    cy = float(-0.5 * (v_lo + v_hi) + height / 2.0)
    maps = tuple(rect_map(cam, pose, rot, focal, cxs[k], cy, width, height)
                 for k, (cam, pose) in enumerate(((cam_l, pose_l), (cam_r, pose_r))))
    return Rectification(rot, focal, (width, height), cxs, cy, (pose_l.centre, pose_r.centre),
                         (maps[0], maps[1]))


#: Rectification maps are computed exactly on a grid of nodes and bilinearly in between (the map, a rotation
#: and the lens model, is smooth): the grid starts at this step and is halved until the map at the cells'
#: centres, where bilinear interpolation is worst, is within RECT_MAP_TOL of the exact one.
RECT_MAP_STEP = 16
RECT_MAP_TOL = 0.005


def _source_pixels(cam: Camera, pose: Pose, rot: NDArray, focal: float, cx: float, cy: float,
                   cols: NDArray, rows: NDArray) -> NDArray[np.float64]:
    """Photo pixels (OpenCV convention, ..., 2) seen at rectified pixels (cols, rows); NaN where none."""
    d = np.stack([(cols - cx) / focal, (rows - cy) / focal, np.ones_like(cols)], axis=-1).reshape(-1, 3)
    pts = pose.centre + d @ rot.T            # points one unit ahead, in world
    return to_opencv_pixels(project(cam, pose, pts)).reshape(cols.shape + (2,))


def rect_map(cam: Camera, pose: Pose, rot: NDArray, focal: float, cx: float, cy: float, width: int, height: int,
             step: int = RECT_MAP_STEP, tol: float = RECT_MAP_TOL) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The cv2.remap maps (x, y) of one photo into the rectified frame: exact on a grid of nodes, bilinear
    between, the grid as coarse as keeps the map within ``tol`` px (``step`` 1: exact at every pixel; so
    too where a node has no source pixel, e.g. behind the camera)."""
    def at(cols: NDArray, rows: NDArray) -> NDArray[np.float64]:
        return _source_pixels(cam, pose, rot, focal, cx, cy, *np.meshgrid(cols, rows))

    while step > 1 and width > step and height > step:
        # Nodes where cv2.resize by ``step`` samples them: node k at pixel (k - 0.5) * step - 0.5, the output
        # cropped by one step, so every pixel lies between four nodes and none is extrapolated.
        xs = (np.arange(width // step + 3) - 0.5) * step - 0.5
        ys = (np.arange(height // step + 3) - 0.5) * step - 0.5
        nodes = at(xs, ys)
        mid = at(xs[:-1] + 0.5 * step, ys[:-1] + 0.5 * step)
        guess = 0.25 * (nodes[:-1, :-1] + nodes[:-1, 1:] + nodes[1:, :-1] + nodes[1:, 1:])
        if np.isfinite(nodes).all() and np.isfinite(mid).all() and np.abs(mid - guess).max() <= tol:
            full = cv2.resize(nodes.astype(np.float32), (len(xs) * step, len(ys) * step),
                              interpolation=cv2.INTER_LINEAR)
            cv = full[step:step + height, step:step + width]
            return np.ascontiguousarray(cv[..., 0]), np.ascontiguousarray(cv[..., 1])
        step //= 2
    cv = at(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    cv[~np.all(np.isfinite(cv), axis=-1)] = -10.0
    return cv[..., 0].astype(np.float32), cv[..., 1].astype(np.float32)


def valid_mask(gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """255 where the photo has content: not in a black border (a warp's uncovered area)."""
    content = (gray > 0).astype(np.uint8)
    return cv2.dilate(content, np.ones((3, 3), np.uint8)) * 255


def disparity_range(rect: Rectification, depth_min: float, depth_max: float) -> tuple[int, int]:
    """(minDisparity, numDisparities) for rectified depths in [depth_min, depth_max]."""
    off = rect.cx[0] - rect.cx[1]
    fb = rect.focal * rect.baseline
    d_lo = fb / depth_max + off
    d_hi = fb / depth_min + off
    lo = int(np.floor(d_lo)) - 2
    num = int(np.ceil((d_hi + 2 - lo) / 16.0)) * 16
    return lo, max(16, num)


def match_pair(gray_l: NDArray[np.uint8], gray_r: NDArray[np.uint8], rect: Rectification, depth_range: tuple[float, float],
               settings: MatchSettings = MatchSettings()) -> NDArray[np.float32]:
    """SGM disparity of the left rectified image (NaN where unmatched)."""
    w, h = rect.size
    rl = cv2.remap(gray_l, *rect.maps[0], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    rr = cv2.remap(gray_r, *rect.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ml = cv2.remap(valid_mask(gray_l), *rect.maps[0], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    mr = cv2.remap(valid_mask(gray_r), *rect.maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    lo, num = disparity_range(rect, *depth_range)
    bs = settings.block_size
    sgbm = cv2.StereoSGBM_create(minDisparity=lo, numDisparities=num, blockSize=bs, P1=8 * bs * bs,
                                 P2=32 * bs * bs, disp12MaxDiff=settings.disp12_max_diff, preFilterCap=63,
                                 uniquenessRatio=settings.uniqueness, speckleWindowSize=settings.speckle_window,
                                 speckleRange=settings.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = sgbm.compute(rl, rr).astype(np.float32) / 16.0
    disp = np.where(raw >= lo, raw, np.nan).astype(np.float32)
    # The matched right pixel must have content too; the left pixel's window must lie on content.
    keep = cv2.erode(ml, np.ones((bs, bs), np.uint8)) > 0
    cols = np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(disp, nan=-1e6)
    rc = np.clip(np.rint(cols), 0, w - 1).astype(np.intp)
    keep &= (cv2.erode(mr, np.ones((bs, bs), np.uint8)) > 0)[np.arange(h)[:, None], rc] & (cols >= 0)
    disp[~keep] = np.nan
    # Islands apart from the main matched area are mismatches where the true match lies outside
    # the other photo (typically at the corners of a pair's overlap).
    n, labels, stats, _ = cv2.connectedComponentsWithStats(np.isfinite(disp).astype(np.uint8), connectivity=8)
    if n > 2:
        area = stats[1:, cv2.CC_STAT_AREA]
        small = np.r_[False, area < max(settings.min_region, 0.02 * area.max())]
        disp[small[labels]] = np.nan
    return disp


def triangulate_disparity(rect: Rectification, disp: NDArray[np.float32], surface: WaterSurface | None = None,
                          n_water: float | None = None, stride: int = 1) -> NDArray[np.float64]:
    """3D points (N, 3) of every matched left pixel; refracted rays when a surface and index are given."""
    parts = list(disparity_points(rect, disp, surface, n_water, stride))
    return np.ascontiguousarray(np.concatenate(parts, axis=1).T) if parts else np.zeros((0, 3))


#: Matched pixels are triangulated this many at a time (bounded memory: (chunk, 2, 3, 3) refracted systems).
TRIANGULATE_CHUNK = 200_000


def disparity_points(rect: Rectification, disp: NDArray[np.float32], surface: WaterSurface | None = None,
                     n_water: float | None = None, stride: int = 1) -> Iterator[NDArray[np.float64]]:
    """:func:`triangulate_disparity` by chunks of :data:`TRIANGULATE_CHUNK` matched pixels (in row-major
    order), each as the rows X, Y, Z (3, N) of its points: the same points, never more than one chunk's worth
    of work arrays at once."""
    rows, cols = np.nonzero(np.isfinite(disp[::stride, ::stride]))
    if stride != 1:
        rows, cols = rows * stride, cols * stride
    for s in range(0, len(rows), TRIANGULATE_CHUNK):
        r, c = rows[s:s + TRIANGULATE_CHUNK], cols[s:s + TRIANGULATE_CHUNK]
        yield _pixel_points(rect, r, c, disp[r, c].astype(np.float64), surface, n_water)


def pixel_directions(rect: Rectification, which: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The world direction of rectified pixel (col, row) of photo ``which`` (0 left, 1 right), as
    :meth:`Rectification.rays` gives it, split into a column part (3, width) and a row part (3, height):
    the direction is ``cols[:, col] + rows[:, row]`` (a rotation of (u, v, 1) is linear in u and v)."""
    w, h = rect.size
    rot = rect.rotation
    by_col = rot[:, 0:1] * ((np.arange(w) - rect.cx[which]) / rect.focal)[None, :] + rot[:, 2:3]
    by_row = rot[:, 1:2] * ((np.arange(h) - rect.cy) / rect.focal)[None, :]
    return by_col, by_row


def _pixel_points(rect: Rectification, rows: NDArray[np.intp], cols: NDArray[np.intp], d: NDArray[np.float64],
                  surface: WaterSurface | None, n_water: float | None) -> NDArray[np.float64]:
    """The 3D points, as rows X, Y, Z (3, N), of left pixels (rows, cols) matched at disparities ``d``
    (unmatched ones left out)."""
    if surface is None or n_water is None:
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = rect.baseline * rect.focal / (d + (rect.cx[1] - rect.cx[0]))    # u_left − u_right = that / f
        ok = np.isfinite(depth) & (depth > 0)
        if not ok.all():
            depth, rows, cols = depth[ok], rows[ok], cols[ok]
        # world = centre + depth · R · ((u − cx) / f, (v − cy) / f, 1), by tables of the columns and rows.
        by_col, by_row = pixel_directions(rect, 0)
        out = np.empty((3, depth.size))
        for i in range(3):
            np.add(by_col[i][cols], by_row[i][rows], out=out[i])
            out[i] *= depth
            out[i] += rect.centres[0][i]
        return out
    c_l = cols.astype(np.float64)
    r = rows.astype(np.float64)
    c_r = c_l - d
    dirs = np.stack([rect.rays(c_l, r, 0), rect.rays(c_r, r, 1)], axis=1)
    centres = np.broadcast_to(np.stack(rect.centres)[None], dirs.shape)
    pts = triangulate(centres, dirs, surface, n_water).points
    return np.ascontiguousarray(pts[np.all(np.isfinite(pts), axis=1)].T)
