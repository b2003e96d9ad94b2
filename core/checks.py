"""Checks before any work: the block, the settings against it, DSMs against the photos.

:func:`validate` is the one validation the CLI, the add-on and scripts share; it
reads nothing large and writes nothing.
"""
from __future__ import annotations

import os
import re

import numpy as np

from .block import Block, footprint_extent
from .camera import ground_points
from .errors import InputError, SettingsError
from .limits import DEFAULT_MAX_CELLS, DEFAULT_MAX_PIXELS, check_pixels
from .raster import Raster, nan_percentiles
from .settings import CorrectionSettings
from .surface import WaterSurface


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
        x0, x1, y0, y1 = footprint_extent(block, settings.water_level, margin=0.0)
        cells = (x1 - x0) * (y1 - y0) / settings.cell ** 2
        if cells > max_cells:
            raise SettingsError(f"--cell {settings.cell:g} m gives about {cells:,.0f} DSM cells over the block's "
                                f"{x1 - x0:.0f} x {y1 - y0:.0f} m, over the limit of {max_cells:,} (--max-cells)")
    for flag, path in (dsms or {}).items():
        if path is not None and not os.path.isfile(path):
            raise InputError(path, f"{flag}: DSM file does not exist")
    if settings.water_surface is not None:
        check_surface_covers(settings.water_surface, block, settings.water_level)


def check_surface_covers(surface, block: Block, level: float) -> None:
    """Refuse a water surface with no height under some photos' footprints, naming those photos.

    Each photo's footprint is sampled where its pixel grid meets the plane at ``level``;
    a plane covers everything, a raster surface only where it has heights.
    """
    uncovered = []
    for im in block.images:
        cam = block.camera_of(im)
        pts = ground_points(cam, im.pose, level, max(2, max(cam.width, cam.height) // 16))
        if not np.isfinite(surface.height_at(pts[:, 0], pts[:, 1])).any():
            uncovered.append(im.name)
    if uncovered:
        raise SettingsError(f"the water surface does not cover {len(uncovered)} of the {len(block.images)} photos: "
                            + ", ".join(uncovered[:8]) + (" ..." if len(uncovered) > 8 else "")
                            + "; extend it (a wider shoreline fit or raster), or leave those photos out")


def check_block(block: Block, water_level: float | None, max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
    """Photos present, every camera within ``max_pixels``, every camera above the water (when there is one)."""
    block.require_photos()
    for cid, cam in block.cameras.items():
        check_pixels(block.source, cam.width, cam.height, max_pixels, what=f"camera {cid}")
    if water_level is not None:
        WaterSurface.horizontal(water_level).check_cameras_above(block.centres, block.names)


def check_same_crs(raster: Raster, block: Block, path: str) -> None:
    """Refuse a DSM whose EPSG code differs from the cameras' (horizontal parts compared; rasters are not
    reprojected), naming both; CRSs without an EPSG code are not compared."""
    def horizontal(crs) -> int | None:
        if not crs:
            return None
        text = str(crs)
        head = re.fullmatch(r"\s*EPSG\s*:\s*(\d+)\s*\+\s*\d+\s*", text, flags=re.IGNORECASE)
        if head:
            return int(head.group(1))
        try:
            from .crs import epsg_of
        except ImportError:  # pragma: no cover
            return None
        try:
            return epsg_of(text)
        except Exception:  # noqa: BLE001 - an unreadable CRS text is not compared
            return None
    a, b = horizontal(raster.crs), horizontal(block.crs)
    if a is not None and b is not None and a != b:
        raise InputError(path, f"the DSM is in EPSG:{a} but the cameras in EPSG:{b}: rasters are not reprojected; "
                         f"reproject the DSM (e.g. gdalwarp -t_srs EPSG:{b}), or for a georeferenced Metashape or "
                         f"ODM block work in the DSM's CRS (--crs EPSG:{a})")


def check_overlap(raster: Raster, block: Block, path: str) -> float:
    """Refuse a DSM in another CRS than the cameras (:func:`check_same_crs`) or with no valid cell under the
    photos; returns the share of footprint samples it covers."""
    check_same_crs(raster, block, path)
    z = nan_percentiles(raster.data, (50, 50))[0] if raster.valid_cells() else 0.0    # the median, no copy
    pts = np.concatenate([ground_points(block.camera_of(im), im.pose, z, max(2, max(block.camera_of(im).width,
                          block.camera_of(im).height) // 16)) for im in block.images])
    share = float(np.isfinite(raster.sample_nearest(pts[:, 0], pts[:, 1])).mean())
    if share == 0.0:
        x0, x1, y0, y1 = raster.extent
        bx0, bx1, by0, by1 = footprint_extent(block, z, margin=0.0)
        size = max(bx1 - bx0, by1 - by0)
        gap = max(bx0 - x1, x0 - bx1, by0 - y1, y0 - by1)
        crs = f"the DSM in {raster.crs or 'no CRS'}, the cameras in {block.crs or 'no CRS'}"
        far = f"{gap:,.0f} m apart, more than the block's size ({size:,.0f} m): " if gap > size else ""
        raise InputError(path, f"the DSM does not overlap the photos' footprints: {far}no valid cell of its "
                         f"{x0:.1f}..{x1:.1f} x {y0:.1f}..{y1:.1f} lies under the photos' {bx0:.1f}..{bx1:.1f} x "
                         f"{by0:.1f}..{by1:.1f} (block frame; {crs}); another coordinate system, or the block's "
                         "origin not applied?")
    return share


def crs_note(raster: Raster, block: Block, what: str = "the DSM") -> str | None:
    """A note when one of the DSM and the cameras names a CRS and the other does not (they are then
    assumed to share it; :func:`check_overlap` checks that they at least overlap)."""
    if bool(raster.crs) == bool(block.crs):
        return None
    has, lacks = ((what, "the cameras") if raster.crs else ("the cameras", what))
    named = raster.crs or block.crs
    return f"{has} name{'s' if has == what else ''} {named} and {lacks} no CRS: taken to be the same"
