"""A photogrammetric block: cameras, oriented images, the local origin and CRS."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .camera import Camera, Pose, backproject
from .errors import InputError


def _some(names: list[str], most: int = 5) -> str:
    """The first names of a list, and how many more."""
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


@dataclass(frozen=True)
class BlockImage:
    """One oriented photo: its file name (relative to the photos folder), camera id, pose."""

    name: str
    camera_id: int
    pose: Pose
    path: str | None = None  # absolute path once the photos folder is known
    rel: str | None = None   # the photo's path relative to the photos folder: outputs mirror it

    @property
    def output_name(self) -> str:
        """Where this photo's derived files go, relative to an output folder (sub-folders kept)."""
        for cand in (self.rel, self.name):
            if cand:
                norm = os.path.normpath(cand)
                if not os.path.isabs(norm) and not norm.startswith(os.pardir) and \
                        (self.path is None or os.path.normpath(self.path).endswith(norm)):
                    return norm
        return os.path.basename(self.path or self.name)


@dataclass
class Block:
    """Cameras and images in a local frame; ``origin`` is added to go back to the CRS."""

    cameras: dict[int, Camera]
    images: list[BlockImage]
    origin: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    crs: str | None = None
    source: str | None = None
    notes: list[str] = field(default_factory=list)  # warnings from the reader, shown to the user

    def __post_init__(self) -> None:
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        seen: set[str] = set()
        for im in self.images:
            if im.camera_id not in self.cameras:
                raise InputError(self.source, f"image {im.name!r} refers to unknown camera {im.camera_id}")
            if im.name in seen:
                raise InputError(self.source, f"image name {im.name!r} appears more than once: every photo "
                                 "needs its own name (rename the duplicates, or keep sub-folders in the names)")
            seen.add(im.name)

    def camera_of(self, image: BlockImage) -> Camera:
        return self.cameras[image.camera_id]

    def image(self, name: str) -> BlockImage:
        for im in self.images:
            if im.name == name:
                return im
        raise KeyError(name)

    @property
    def centres(self) -> NDArray[np.float64]:
        """(N, 3) camera centres in the local frame."""
        return np.array([im.pose.centre for im in self.images]).reshape(-1, 3)

    @property
    def names(self) -> list[str]:
        return [im.name for im in self.images]

    def with_photos(self, folder: str | os.PathLike[str], require: bool = True) -> "Block":
        """Attach photo paths from ``folder``; raise naming every missing photo when ``require``."""
        folder = os.fspath(folder)
        if not os.path.isdir(folder):
            raise InputError(folder, "photos folder does not exist")
        resolved, missing = [], []
        by_stem: dict[str, str] | None = None
        for im in self.images:
            path, rel = os.path.join(folder, im.name), im.name
            if not os.path.isfile(path):
                if by_stem is None:
                    by_stem = {}
                    for f in sorted(os.listdir(folder)):
                        by_stem.setdefault(os.path.splitext(f)[0], f)
                alt = by_stem.get(os.path.splitext(os.path.basename(im.name))[0])
                if alt is None:
                    missing.append(im.name)
                    path = None
                else:
                    path, rel = os.path.join(folder, alt), alt
            resolved.append(BlockImage(im.name, im.camera_id, im.pose, path, rel))
        if missing and require:
            raise InputError(folder, f"{len(missing)} of {len(self.images)} photos are missing: {_some(missing)}")
        return self.with_images(resolved)

    def with_images(self, images: list[BlockImage]) -> "Block":
        """The same block (cameras, origin, CRS, source, notes) with other images."""
        return Block(self.cameras, images, self.origin.copy(), self.crs, self.source, list(self.notes))

    def require_photos(self) -> None:
        """Raise naming the missing ones unless every image has its photo file attached."""
        missing = [im.name for im in self.images if not im.path]
        if missing:
            raise InputError(self.source, f"{len(missing)} of {len(self.images)} photos are not attached "
                             f"(no photos folder given, or not found there): {_some(missing)}")

    def mean_gsd(self, ground_z: float = 0.0) -> float:
        """Mean ground sample distance (m/px) at height ``ground_z`` for near-nadir photos."""
        g = [self.camera_of(im).gsd(abs(im.pose.centre[2] - ground_z)) for im in self.images]
        return float(np.mean(g)) if g else float("nan")


def footprint_extent(block: Block, z: float, margin: float = 0.1) -> tuple[float, float, float, float]:
    """Bounding box of all photos' straight footprints on the plane Z = z, widened by ``margin``."""
    pts = []
    for im in block.images:
        cam = block.camera_of(im)
        w, h = cam.width, cam.height
        border = np.array([[0, 0], [w, 0], [w, h], [0, h], [w / 2, 0], [w, h / 2], [w / 2, h], [0, h / 2]], float)
        d = backproject(cam, im.pose, border)
        t = (z - im.pose.centre[2]) / d[:, 2]
        pts.append(im.pose.centre + t[:, None] * d)
    p = np.concatenate(pts)
    xmin, ymin = p[:, :2].min(axis=0)
    xmax, ymax = p[:, :2].max(axis=0)
    mx, my = margin * (xmax - xmin), margin * (ymax - ymin)
    return float(xmin - mx), float(xmax + mx), float(ymin - my), float(ymax + my)
