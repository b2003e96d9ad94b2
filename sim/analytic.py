"""Photos of a simulated survey without Blender: per pixel the camera ray, Snell at the water surface
(a plane, tilted or not, or a raster of heights: about the local normal where the ray enters),
the hit on the terrain, a procedural texture at the hit.

For tests that need matchable photos of a known surface without Cycles (the numpy-2
tier, the dense matcher and the loop on synthetic data) and for blocks too large to
render. It reuses the core's own ray casting and refraction, so it checks the
pipeline's plumbing, not its physics: Cycles (:mod:`.cycles`) stays the accuracy
oracle. Needs no bpy.
"""
from __future__ import annotations

import os

import cv2
import numpy as np
from numpy.typing import NDArray

from ..core.atomic import atomic_path
from ..core.block import Block, BlockImage
from ..core.camera import Camera, Pose, backproject
from ..core.raster import Raster
from ..core.raycast import RaycastGrid
from ..core.surface import Surface


def texture(x: NDArray[np.float64], y: NDArray[np.float64], gsd: float, seed: int = 0) -> NDArray[np.uint8]:
    """A grey procedural texture on the ground: sums of sines at scales from 2 GSD to 100 GSD.

    Matchable at every scale: each octave's phases and directions come from ``seed``.
    """
    rng = np.random.default_rng(seed)
    v = np.zeros_like(x)
    wavelength, amp = 2.5 * gsd, 1.0
    while wavelength < 120 * gsd:
        for _ in range(3):
            th, ph = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
            v += amp * np.sin(2 * np.pi * (x * np.cos(th) + y * np.sin(th)) / wavelength + ph)
        wavelength *= 1.7
        amp *= 1.15
    v = (v - v.min()) / max(np.ptp(v), 1e-12)
    return np.clip(40 + 180 * v, 0, 255).astype(np.uint8)


def render_photo(camera: Camera, pose: Pose, terrain: RaycastGrid, surface: Surface | None, ior: float,
                 gsd: float, seed: int = 0, rows_per_chunk: int = 64) -> NDArray[np.uint8]:
    """One grey photo: straight rays to the terrain, refracted at ``surface`` when one is given."""
    out = np.zeros((camera.height, camera.width), np.uint8)
    u = np.arange(camera.width) + 0.5
    for r0 in range(0, camera.height, rows_per_chunk):
        v = np.arange(r0, min(camera.height, r0 + rows_per_chunk)) + 0.5
        gu, gv = np.meshgrid(u, v)
        d = backproject(camera, pose, np.column_stack([gu.ravel(), gv.ravel()]))
        o = np.broadcast_to(pose.centre, d.shape)
        hits = terrain.intersect(o, d)
        p, ok = hits.points, hits.hit
        if surface is not None:
            # Rays that meet the ground under the water are refracted at the surface and cast again;
            # those that meet land above it keep their straight hit.
            wet = ~ok | (surface.signed_height(np.where(ok[:, None], p, 0.0)) < 0.0)
            t, s = surface.intersect(o[wet], d[wet])
            crossed = np.isfinite(t)
            again = terrain.intersect(s[crossed], surface.refract(d[wet][crossed], ior, at=s[crossed]))
            idx = np.flatnonzero(wet)[crossed]
            p = p.copy()
            ok = ok & ~wet
            p[idx], ok[idx] = again.points, again.hit
        val = np.zeros(len(p), np.uint8)
        val[ok] = texture(p[ok, 0], p[ok, 1], gsd, seed)
        out[r0:r0 + len(v)] = val.reshape(len(v), camera.width)
    return out


def render_block(block: Block, truth: Raster, folder: str, gsd: float, surface: Surface | None = None,
                 ior: float = 1.34, seed: int = 0) -> Block:
    """Write every photo of ``block`` (PNG, named as its images) into ``folder``; returns the block on them."""
    grid = RaycastGrid(truth)
    os.makedirs(folder, exist_ok=True)
    images = []
    for im in block.images:
        path = os.path.join(folder, im.name)
        img = render_photo(block.camera_of(im), im.pose, grid, surface, ior, gsd, seed)
        with atomic_path(path, os.path.splitext(path)[1]) as tmp:
            if not cv2.imwrite(tmp, img):
                raise OSError(f"OpenCV cannot write {tmp}")
        images.append(BlockImage(im.name, im.camera_id, im.pose, path, im.name))
    return block.with_images(images)
