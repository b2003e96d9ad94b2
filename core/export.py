"""Export a run's results: the corrected DSM, the depth map, the corrected photos with cameras."""
from __future__ import annotations

import os
import shutil

import numpy as np

from .atomic import atomic_path
from .block import Block, BlockImage
from .errors import InputError
from .io_colmap import write_colmap
from .io_geotiff import read_geotiff, write_geotiff
from .io_metashape import write_metashape_xml
from .runfolder import RunFolder


def depth_map(dsm_path: str, water_level_world: float):
    """Depth below the water (positive) of every submerged cell, NaN on land, as a raster."""
    dsm = read_geotiff(dsm_path)
    return dsm.with_data(np.where(dsm.data < water_level_world, water_level_world - dsm.data, np.nan))


def export_iteration(run_dir: str, iteration: int, dest: str, block: Block, water_level: float,
                     photos: bool = True) -> dict:
    """Write ``dsm_kk.tif``, ``depth_kk.tif`` (original coordinates) and, when the iteration has
    warped photos, ``photos_kk/`` with ``photos_kk/colmap`` and ``photos_kk/cameras.xml``.

    ``water_level`` is in the block's local frame (the block's origin is added back).
    """
    run = RunFolder(run_dir)
    dsm = run.dsm(iteration)
    if not os.path.isfile(dsm):
        raise InputError(dsm, f"iteration {iteration} has no DSM (not run yet?)")
    os.makedirs(dest, exist_ok=True)
    out = {"dsm": os.path.join(dest, f"dsm_{iteration:02d}.tif"), "depth": os.path.join(dest, f"depth_{iteration:02d}.tif")}
    with atomic_path(out["dsm"], ".tif") as tmp:
        shutil.copyfile(dsm, tmp)
    write_geotiff(depth_map(dsm, water_level + float(block.origin[2])), out["depth"])
    images = run.images(iteration)
    if photos and os.path.isdir(images):
        folder = os.path.join(dest, f"photos_{iteration:02d}")
        os.makedirs(folder, exist_ok=True)
        names = []
        for im in block.images:
            name = im.output_name
            src = os.path.join(images, name)
            if not os.path.isfile(src):
                raise InputError(src, "warped photo missing: the iteration did not finish")
            with atomic_path(os.path.join(folder, name), os.path.splitext(name)[1]) as tmp:
                shutil.copyfile(src, tmp)
            names.append(BlockImage(name, im.camera_id, im.pose, os.path.join(folder, name), name))
        b = block.with_images(names)
        write_colmap(b, os.path.join(folder, "colmap"))
        write_metashape_xml(b, os.path.join(folder, "cameras.xml"))
        out["photos"] = folder
    return out
