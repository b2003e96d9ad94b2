"""The command line: ``python -m bathywarp VERB ...`` and ``blender --command bathywarp VERB ...``.

Both entry points call :func:`main`; every verb is a function taking the parsed
arguments and returning a JSON-able dict (printed as the last stdout line with
``--json``). Errors the user can act on exit with status 2 and one line on stderr.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import textwrap
from typing import Callable

from .errors import BathywarpError, describe, fault_line, is_user_fault
from .limits import DEFAULT_MAX_CELLS, DEFAULT_MAX_PIXELS

PROG = "bathywarp"

_DESCRIPTION = """\
Bathywarp corrects through-water photogrammetry for refraction at the water
surface. Structure-from-motion and multi-view stereo assume straight rays, so a
seabed seen through water comes out too shallow (about depth/1.34 near nadir,
worse towards the photo edges). Bathywarp works with your cameras (a COLMAP model
or a Metashape camera XML), your photos and a provisional DSM, and never modifies
the original photos.

Conventions (every verb): world coordinates are the block's local metric frame,
Z up; --water-level is in the same units; the refractive index is --ior N or
--salinity S --temperature T --wavelength NM; --json prints the machine-readable
result as the last line of stdout.

Nothing is lost: the original photos are never modified, no output may be an
input or lie inside an input folder, files are written atomically, one process at
a time works in an output folder, and a rerun of the same command resumes (with
other settings it is refused). Photos, rasters and point grids are checked against
--max-pixels / --max-cells before they are decoded.

Exit status: 0 done; 2 an input, a setting, the disk or the system refused, with
one line on stderr naming the file and the cause; 1 a bug in Bathywarp (one line,
and the traceback in a bathywarp-error-*.log in the output folder); 130
interrupted (Ctrl-C or SIGTERM), finished work kept.
"""

_EPILOG = """\
examples:
  bathywarp theory --focal-mm 4.3 --pixel-um 1.55 --format 4000x3000 \\
      --height 100 --overlap 80 --apparent-depth 15 --ior 1.34 --png map.png
  bathywarp index --salinity 35 --temperature 20 --wavelength 550
  bathywarp simulate block --also-dry
  bathywarp correct --images block/photos --cameras block/colmap --water-level 0 \\
      --ior 1.34 --reference block/truth_dsm.tif --out run
  bathywarp evaluate --run run --checkpoints block/checkpoints.csv --water-level 0 \\
      --report report.html

A typical survey: correct (or warp + your own MVS + correct --resume-with), then
calibrate-cf and evaluate against check points; compare puts every method in one table.

Run 'bathywarp VERB --help' for the manual of a verb.
"""


class _Formatter(argparse.RawDescriptionHelpFormatter):
    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=34, width=92)


def _wrap(text: str) -> str:
    return textwrap.dedent(text).strip("\n")


# ------------------------------------------------------------------------------------------ verbs
def _add_theory(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "theory", formatter_class=_Formatter, help="map how much deeper the seabed is than it looks (planning)",
        description=_wrap("""
            Plan a survey: for a nadir stereo pair over flat water, map the true minus
            the apparent depth over the pair's overlap, as Skarlatos & Agrafiotis (2018)
            Figs 4-6 draw it. The base runs along the short side of the frame; the water
            surface is at z = 0 and the cameras --height metres above it. A point seen at
            --apparent-depth by straight-ray intersection is back-tracked to the surface
            in both photos, refracted (vector Snell) and intersected again.

            Negative values: the seabed is deeper than it looks. With the paper's Canon
            IXUS 220 HS (4.3 mm, 1.55 um, 4000x3000), 100 m, 80% overlap, 15 m apparent
            depth and n = 1.34 the map runs from -5.14 m at the centre to -8.23 m at the
            corners."""),
        epilog=_wrap("""
            example:
              bathywarp theory --focal-mm 4.3 --pixel-um 1.55 --format 4000x3000 --height 100 \\
                  --overlap 80 --apparent-depth 15 --ior 1.34 --png map.png --json"""))
    p.add_argument("--focal-mm", type=float, required=True, metavar="F", help="focal length in millimetres")
    p.add_argument("--pixel-um", type=float, required=True, metavar="P", help="pixel pitch in micrometres")
    p.add_argument("--format", required=True, metavar="WxH", help="image format in pixels, e.g. 4000x3000")
    p.add_argument("--height", type=float, required=True, metavar="H", help="flying height above the water (m)")
    p.add_argument("--overlap", type=float, required=True, metavar="O", help="forward overlap, percent (80) or fraction (0.8)")
    p.add_argument("--apparent-depth", type=float, required=True, metavar="D", help="apparent depth, metres below the surface")
    _add_ior(p)
    p.add_argument("--samples", type=int, default=81, metavar="N", help="grid samples along the long side (default 81)")
    p.add_argument("--png", metavar="FILE", help="write the map with a colour bar and labelled axes")
    p.add_argument("--json", action="store_true", help='print {"center", "min", "max"} (metres) as the last line')
    p.set_defaults(func=_run_theory)


def _run_theory(args: argparse.Namespace) -> dict:
    from .theory import plot_theory, theory_map

    try:
        w, h = (int(v) for v in args.format.lower().split("x"))
    except ValueError:
        raise BathywarpError(f"--format {args.format!r} is not WIDTHxHEIGHT in pixels") from None
    n = _ior_from(args)
    tm = theory_map(args.focal_mm, args.pixel_um, w, h, args.height, args.overlap, args.apparent_depth, n,
                    samples=args.samples)
    s = tm.summary()
    if args.png:
        plot_theory(tm, args.png)
    if not args.json:
        print(f"stereo base {tm.base:.2f} m, footprint {tm.footprint[0]:.1f} x {tm.footprint[1]:.1f} m, n = {n:.4f}")
        print(f"true - apparent depth: centre {s['center']:.3f} m, min {s['min']:.3f} m, max {s['max']:.3f} m")
        if args.png:
            print(f"map written to {args.png}")
    return s


def _add_index(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "index", formatter_class=_Formatter, help="refractive index of water from salinity, temperature, wavelength",
        description=_wrap("""
            Print the refractive index of water from salinity (PSU), temperature (deg C)
            and wavelength (nm) by Quan & Fry (1995), Eq. 13 of Skarlatos & Agrafiotis
            (2018). Sea water (S=35, T=20 C, 550 nm) gives 1.3408; fresh water 1.3343."""),
        epilog="example:\n  bathywarp index --salinity 35 --temperature 20 --wavelength 550")
    p.add_argument("--salinity", type=float, metavar="S", help="salinity in PSU (0 for fresh water)")
    p.add_argument("--temperature", type=float, metavar="T", help="water temperature in deg C")
    p.add_argument("--wavelength", type=float, default=550.0, metavar="NM", help="wavelength in nm (default 550)")
    p.add_argument("--preset", metavar="NAME", help="a named water from presets/water.json (sea-water, fresh-water, ...)")
    p.add_argument("--list-presets", action="store_true", help="list the water presets with their indices")
    p.add_argument("--json", action="store_true", help='print {"ior": n} as the last line')
    p.set_defaults(func=_run_index)


def _run_index(args: argparse.Namespace) -> dict:
    from .presets import preset, water_presets
    from .refraction import refractive_index

    if args.list_presets:
        presets = water_presets()
        if not args.json:
            for name, p in sorted(presets.items()):
                print(f"{name:18s} n = {p['ior']:.4f}  S={p['salinity']:g} T={p['temperature']:g} "
                      f"{p['wavelength']:g} nm  {p.get('label', '')}")
        return {name: p["ior"] for name, p in presets.items()}
    if args.preset:
        if args.salinity is not None or args.temperature is not None:
            raise BathywarpError("give either --preset or --salinity/--temperature, not both")
        n = preset(args.preset)["ior"]
    elif args.salinity is None or args.temperature is None:
        raise BathywarpError("give --salinity S --temperature T, or --preset NAME")
    else:
        n = refractive_index(args.salinity, args.temperature, args.wavelength)
    if not args.json:
        print(f"{n:.4f}")
    return {"ior": n}


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", formatter_class=_Formatter, help="render a ground-truth survey through water with Cycles",
        description=_wrap("""
            Render a through-water survey block with Blender Cycles: a textured beach
            and seabed of analytic shape (land --land-height above the water, sloping to
            --max-depth below it, with mounds and a ripple) under a water plane with a
            Refraction BSDF (IOR n, roughness 0), photographed by a nadir lawnmower
            flight (strips along +y, alternating, small random attitude noise).
            The photos are ground truth through real refraction: use them to test a
            correction, and --dry (or --also-dry) for the same photos without water.

            Writes OUT/photos/, OUT/photos_dry/ (--also-dry), OUT/colmap/ (true cameras,
            COLMAP binary), OUT/cameras.xml (Metashape), OUT/truth_dsm.tif (the true
            surface), OUT/checkpoints.csv (id,x,y,z on seabed and land) and
            OUT/survey.json (water level, n, GSD, every setting). Rerunning the same
            command renders only missing photos. Needs bpy: run it with Blender
            (blender --command bathywarp simulate ...) or with the bpy module."""),
        epilog=_wrap("""
            examples:
              bathywarp simulate block --ior 1.34 --also-dry
              bathywarp simulate small --format 480x360 --strips 2 --photos-per-strip 4 --samples 8
              bathywarp simulate high --height 100 --water-level 2.5 --distortion=-0.05,0.01,0,0"""))
    p.add_argument("out", metavar="OUT", help="output folder (created)")
    g = p.add_argument_group("flight")
    g.add_argument("--height", type=float, default=60.0, metavar="M", help="flying height above the water (default 60)")
    g.add_argument("--overlap", type=float, default=80.0, metavar="PCT", help="forward overlap, percent (default 80)")
    g.add_argument("--sidelap", type=float, default=60.0, metavar="PCT", help="side overlap, percent (default 60)")
    g.add_argument("--strips", type=int, default=3, metavar="N", help="flight strips (default 3)")
    g.add_argument("--photos-per-strip", type=int, default=6, metavar="N", help="photos per strip (default 6)")
    g.add_argument("--attitude-noise", type=float, default=1.0, metavar="DEG",
                   help="std. dev. of random roll/pitch/yaw, degrees (default 1)")
    g.add_argument("--seed", type=int, default=1, metavar="S", help="random seed for terrain, attitude, texture")
    g = p.add_argument_group("camera")
    g.add_argument("--focal-mm", type=float, default=8.8, metavar="F", help="focal length, mm (default 8.8)")
    g.add_argument("--sensor-mm", type=float, default=13.2, metavar="W", help="sensor width, mm (default 13.2)")
    g.add_argument("--format", default="1000x750", metavar="WxH", help="photo size in pixels (default 1000x750)")
    g.add_argument("--distortion", default="0,0,0,0", metavar="K1,K2,P1,P2",
                   help="OpenCV lens distortion applied to the photos and recorded (default none)")
    g = p.add_argument_group("scene")
    g.add_argument("--water-level", type=float, default=0.0, metavar="Z", help="water surface height (default 0)")
    g.add_argument("--land-height", type=float, default=3.0, metavar="M", help="highest land above the water (default 3)")
    g.add_argument("--max-depth", type=float, default=6.0, metavar="M", help="deepest seabed below the water (default 6)")
    g.add_argument("--checkpoints", type=int, default=40, metavar="N", help="number of check points (default 40)")
    g.add_argument("--dry", action="store_true", help="render without water into OUT/photos")
    g.add_argument("--also-dry", action="store_true", help="also render the same photos without water into OUT/photos_dry")
    g = p.add_argument_group("render")
    g.add_argument("--samples", type=int, default=16, metavar="N", help="Cycles samples per pixel (default 16)")
    g.add_argument("--jpeg", type=int, default=0, metavar="Q", help="write JPEG photos of quality Q instead of PNG")
    g.add_argument("--threads", type=int, default=0, metavar="N", help="render threads (default: all cores)")
    _add_ior(p, default=1.34)
    p.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")
    p.set_defaults(func=_run_simulate)


def _parse_format(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise BathywarpError(f"--format {text!r} is not WIDTHxHEIGHT in pixels") from None
    return w, h


def _run_simulate(args: argparse.Namespace) -> dict:
    from .scene import FlightPlan

    import importlib
    import importlib.util

    if importlib.util.find_spec("bpy") is None:   # the renderer lives in bathywarp.sim, outside the core
        raise BathywarpError("simulate renders with Blender: run 'blender --command bathywarp simulate ...' "
                             "or install the bpy module (pip install bpy==5.0.1)")

    sim = importlib.import_module("bathywarp.sim.simulate")
    cycles = importlib.import_module("bathywarp.sim.cycles")
    w, h = _parse_format(args.format)
    try:
        dist = tuple(float(v) for v in args.distortion.split(","))
    except ValueError:
        dist = ()
    if len(dist) != 4:
        raise BathywarpError(f"--distortion {args.distortion!r} is not K1,K2,P1,P2")
    plan = FlightPlan(height=args.height, overlap=args.overlap, sidelap=args.sidelap, strips=args.strips,
                      photos_per_strip=args.photos_per_strip, focal_mm=args.focal_mm, sensor_mm=args.sensor_mm,
                      width=w, height_px=h, water_level=args.water_level, attitude_sigma_deg=args.attitude_noise,
                      seed=args.seed, distortion=dist)
    settings = cycles.RenderSettings(samples=args.samples, threads=args.threads, jpeg_quality=args.jpeg)
    from .progress import ProgressBar

    bar = None if args.json else ProgressBar("render")
    res = sim.simulate(args.out, plan, _ior_from(args), dry=args.dry, also_dry=args.also_dry,
                       land_height=args.land_height, max_depth=args.max_depth, checkpoints=args.checkpoints,
                       settings=settings, progress=bar)
    if not args.json:
        print(f"{res['photos']} photos per folder ({', '.join(res['folders'])}), GSD {res['gsd']:.3f} m, "
              f"water at {res['water_level']:g}, n = {res['ior']:.4f}; written to {args.out}")
    return res


def _add_block_flags(p: argparse.ArgumentParser, dsm: str | None = "required") -> None:
    g = p.add_argument_group("block")
    g.add_argument("--images", required=True, metavar="DIR", help="folder of the original photos (never modified)")
    g.add_argument("--cameras", required=True, metavar="PATH",
                   help="COLMAP model folder (binary or text) or Metashape camera XML")
    if dsm == "required":
        g.add_argument("--dsm", required=True, metavar="FILE", help="DSM: GeoTIFF, ESRI ASCII grid, PLY or XYZ")
    elif dsm == "optional":
        g.add_argument("--dsm", metavar="FILE",
                       help="provisional DSM (GeoTIFF, ASCII grid, PLY, XYZ); default: matched from the photos")


def _add_limits(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("size limits (checked before anything is decoded)")
    g.add_argument("--max-pixels", type=int, default=DEFAULT_MAX_PIXELS, metavar="N",
                   help=f"most pixels a photo or camera may have (default {DEFAULT_MAX_PIXELS:,})")
    g.add_argument("--max-cells", type=int, default=DEFAULT_MAX_CELLS, metavar="N",
                   help=f"most cells a DSM or rasterised cloud may have (default {DEFAULT_MAX_CELLS:,})")


def _load_dsm(path: str, args: argparse.Namespace, origin=None):
    from .loaders import load_dsm

    return load_dsm(path, origin=origin, max_cells=getattr(args, "max_cells", DEFAULT_MAX_CELLS))


def _add_water(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--water-level", type=float, required=required, metavar="Z",
                   help="height of the water surface, in the block's coordinates")
    _add_ior(p)


def _add_matching(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dense matching")
    g.add_argument("--cell", type=float, metavar="M", help="DSM cell size in metres (default: the photos' GSD)")
    g.add_argument("--z-range", type=float, nargs=2, metavar=("ZMIN", "ZMAX"),
                   help="heights the ground spans (default: estimated from feature matches)")
    g.add_argument("--threads", type=int, metavar="N", help="worker threads (default: up to 4)")
    _add_limits(p)


def _block_from(args: argparse.Namespace):
    from .loaders import load_cameras

    return load_cameras(args.cameras, args.images)


def _check_out(args: argparse.Namespace, block, out: str | None, flag: str = "--out", **more: str | None) -> None:
    """Refuse an output that is, or lies inside, one of this verb's inputs (real paths compared)."""
    from .outputs import check_output

    inputs = {"--images": getattr(args, "images", None), "--cameras": block.source if block else None,
              "--dsm": getattr(args, "dsm", None) if isinstance(getattr(args, "dsm", None), str) else None,
              "--reference": getattr(args, "reference", None), "--checkpoints": getattr(args, "checkpoints", None),
              "--resume-with": getattr(args, "resume_with", None), **more}
    check_output(out, inputs, flag)


def _add_warp(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "warp", formatter_class=_Formatter, help="warp photos into the photos they would be without water",
        description=_wrap("""
            Warp every photo of the block into the photo it would have been without the
            water (Skarlatos & Agrafiotis 2018, section 2.2). On a grid every --step
            pixels the photo's rays are cast onto --dsm; pixels whose ray lands above the
            water do not move. Submerged ones move:
              paper  radially from the principal point by c_air/c_mixed (Eq. 12), with
                     the air/water shares of the ray taken from the point's depth;
              snell  to the straight projection of the point the refracted ray reaches
                     on the DSM (strict; with the true seabed the result equals a photo
                     taken without water).
            The grid map is inverted for resampling (round-trip residual reported) and
            the photo resampled bicubically; pixels with no source stay black. Outputs
            keep the name, size, format and bit depth of the input (JPEG: Exif, XMP and
            ICC carried over); a photo with no submerged pixel is copied unchanged.
            Rays that miss the DSM leave their pixels as they are and are counted.
            Finished photos are kept: rerunning resumes."""),
        epilog=_wrap("""
            example:
              bathywarp warp --images photos --cameras sparse/0 --dsm dsm.tif \\
                  --water-level 0 --ior 1.34 --mode snell --out warped"""))
    _add_block_flags(p)
    _add_water(p)
    p.add_argument("--mode", choices=("paper", "snell"), default="snell", help="warp model (default snell)")
    p.add_argument("--step", type=int, default=16, metavar="PX", help="grid step in whole pixels (default 16)")
    p.add_argument("--jpeg-quality", type=int, default=95, metavar="Q", help="quality of warped JPEGs (default 95)")
    p.add_argument("--threads", type=int, metavar="N", help="photos warped at once (default: up to 4)")
    _add_limits(p)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for the warped photos (created; never the photos folder or inside it)")
    p.add_argument("--json", action="store_true", help="print the per-photo statistics as JSON on the last line")
    p.set_defaults(func=_run_warp)


def _run_warp(args: argparse.Namespace) -> dict:
    import os

    from .photowarp import WarpSettings, warp_block
    from .pipeline import check_block, check_overlap, check_threads
    from .progress import ProgressBar
    from .raycast import RaycastGrid
    from .runlock import FolderLock
    from .surface import WaterSurface

    settings = WarpSettings(args.mode, args.step, args.jpeg_quality)
    settings.check()
    check_threads(args.threads)
    n = _ior_from(args)
    surface = WaterSurface.horizontal(args.water_level)
    block = _block_from(args)
    settings.check(block)
    check_block(block, args.water_level, args.max_pixels)
    _check_out(args, block, args.out)
    dsm = _load_dsm(args.dsm, args, block.origin)
    check_overlap(dsm, block, args.dsm)
    with FolderLock(args.out):
        stats = warp_block(block, RaycastGrid(dsm), surface, n, args.out, os.path.join(args.out, ".bathywarp"),
                           settings, threads=args.threads, progress=None if args.json else ProgressBar("warp"))
    no_dsm = sum(s["no_dsm"] for s in stats)
    if not args.json:
        moved = sum(1 for s in stats if not s["copied"])
        print(f"{len(stats)} photos: {moved} warped, {len(stats) - moved} copied unchanged; written to {args.out}")
        if no_dsm:
            print(f"warning: {no_dsm} grid rays missed the DSM; their pixels were left as they are")
    return {"photos": stats, "no_dsm": no_dsm}


def _add_dsm(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dsm", formatter_class=_Formatter, help="build a DSM from photos with known poses (embedded matcher)",
        description=_wrap("""
            Build a DSM on the CPU from photos with known cameras: pairs with useful
            baselines and overlap are rectified through the cameras' own models,
            matched by semi-global matching (OpenCV, with left-right and uniqueness
            checks) and triangulated; each pair's points are reduced to one height per
            cell and fused across pairs by the median; outliers against the local
            median are dropped and only small holes are filled.

            With --refraction the matches are triangulated with refracted rays
            (intersected with the water plane, bent by Snell's law, intersected again):
            the direct, one-pass correction of the seabed."""),
        epilog=_wrap("""
            examples:
              bathywarp dsm --images photos --cameras sparse/0 --out dsm.tif
              bathywarp dsm --images photos --cameras cameras.xml --out seabed.tif \\
                  --refraction --water-level 0 --ior 1.34"""))
    _add_block_flags(p, dsm=None)
    p.add_argument("--out", required=True, metavar="FILE", help="output GeoTIFF")
    _add_matching(p)
    p.add_argument("--refraction", action="store_true", help="triangulate with refracted rays (needs water level, n)")
    _add_water(p, required=False)
    p.add_argument("--json", action="store_true", help="print the statistics as JSON on the last line")
    p.set_defaults(func=_run_dsm)


def _run_dsm(args: argparse.Namespace) -> dict:
    from .dsm import build_dsm
    from .io_geotiff import write_geotiff
    from .progress import ProgressBar
    from .surface import WaterSurface

    from .pipeline import check_block, check_threads

    check_threads(args.threads)
    if args.cell is not None and not args.cell > 0:
        raise BathywarpError(f"--cell {args.cell} must be a positive number of metres")
    block = _block_from(args)
    check_block(block, args.water_level if args.refraction else None, args.max_pixels)
    _check_out(args, block, args.out)
    surface = n = None
    if args.refraction:
        if args.water_level is None:
            raise BathywarpError("--refraction needs --water-level")
        n = _ior_from(args)
        surface = WaterSurface.horizontal(args.water_level)
        surface.check_cameras_above(block.centres, block.names)
    res = build_dsm(block, cell=args.cell, z_range=tuple(args.z_range) if args.z_range else None, surface=surface,
                    ior=n, threads=args.threads, progress=None if args.json else ProgressBar("match"))
    o = block.origin
    write_geotiff(res.raster.shifted(o[0], o[1], o[2]), args.out)
    st = res.stats()
    if not args.json:
        print(f"{st['pairs']} pairs, {st['points']} points, {st['valid_cells']}/{st['cells']} cells of "
              f"{res.raster.cell:.3f} m; written to {args.out}")
    return st


def _add_correct(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "correct", formatter_class=_Formatter, help="the iterative refraction correction (warp, rebuild the DSM, repeat)",
        description=_wrap("""
            Run the iterative photo-warp correction (Skarlatos & Agrafiotis 2018, Fig. 9):
            the provisional DSM (--dsm, or matched from the original photos) is used to
            warp every original photo; a new DSM is matched from the warped photos; and
            again, until the mean absolute change of the submerged DSM falls below
            --tolerance or after --iterations. --mode direct instead matches the
            originals once with refracted rays.

            Writes OUT/iter_00/dsm.tif, then OUT/iter_kk/{images/, dsm.tif, stats.json}
            for each iteration, and OUT/report.json. Rerunning the same command resumes:
            finished iterations and photos are kept. The loop watches itself: when the
            submerged change grows twice in a row, or the DSM loses more than half of
            iteration 0's cells, it stops, marks the run "diverged" and keeps the best
            iteration as the final DSM (the smallest change, or the best seabed RMSE
            against --reference); --keep-going runs every iteration regardless.

            With --dsm-source external the run stops after an iteration's photos are
            written with their cameras (COLMAP and Metashape XML, see iter_kk/README.txt);
            build a DSM elsewhere and rerun with --resume-with DSM.tif."""),
        epilog=_wrap("""
            examples:
              bathywarp correct --images photos --cameras sparse/0 --water-level 0 \\
                  --salinity 35 --temperature 20 --out run
              bathywarp correct --images photos --cameras cameras.xml --dsm dsm.tif \\
                  --water-level 0 --ior 1.34 --mode paper --iterations 3 --out run
              bathywarp correct ... --dsm-source external --out run     (then)
              bathywarp correct ... --dsm-source external --out run --resume-with dem1.tif"""))
    _add_block_flags(p, dsm="optional")
    _add_water(p)
    p.add_argument("--mode", choices=("paper", "snell", "direct"), default="snell", help="correction (default snell)")
    p.add_argument("--iterations", type=int, default=4, metavar="K", help="most iterations (default 4)")
    p.add_argument("--tolerance", type=float, metavar="M",
                   help="stop when the submerged DSM's mean absolute change is below M metres (default: the GSD)")
    p.add_argument("--step", type=int, default=16, metavar="PX", help="warp grid step in whole pixels (default 16)")
    p.add_argument("--relaxation", type=float, default=1.0, metavar="W",
                   help="over-relax the seabed update: DSM_k = DSM_k-1 + W*(matched - DSM_k-1); 1 (default) is the "
                        "paper's plain iteration; 1.5 needed one or two iterations where 1 needs three on the "
                        "benchmark blocks")
    p.add_argument("--dsm-source", choices=("embedded", "external"), default="embedded",
                   help="who builds each iteration's DSM (default embedded)")
    p.add_argument("--resume-with", metavar="DSM", help="the external DSM of the iteration the run waits for")
    p.add_argument("--reference", metavar="FILE", help="a true surface to report each iteration's accuracy against")
    p.add_argument("--keep-going", action="store_true",
                   help="run every iteration even when the loop diverges (the submerged change grows twice in a "
                        "row, or the DSM loses half its cells); by default it stops and keeps the best iteration")
    _add_matching(p)
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (created; rerun to resume)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on the last line")
    p.set_defaults(func=_run_correct)


def _run_correct(args: argparse.Namespace) -> dict:
    from .pipeline import CorrectionSettings, run_correction, validate
    from .progress import ProgressBar

    settings = CorrectionSettings(water_level=args.water_level, ior=_ior_from(args), mode=args.mode,
                                  iterations=args.iterations, tolerance=args.tolerance, step=args.step,
                                  cell=args.cell, z_range=tuple(args.z_range) if args.z_range else None,
                                  dsm_source=args.dsm_source, threads=args.threads, relaxation=args.relaxation,
                                  stop_on_divergence=not args.keep_going)
    settings.check()
    block = _block_from(args)
    validate(block, settings, {"--dsm": args.dsm, "--resume-with": args.resume_with, "--reference": args.reference},
             args.max_pixels, args.max_cells)
    _check_out(args, block, args.out)
    reference = _load_dsm(args.reference, args, block.origin) if args.reference else None
    rep = run_correction(block, args.out, settings, provisional_dsm=args.dsm, resume_with=args.resume_with,
                         reference=reference, progress=None if args.json else ProgressBar("correct"),
                         max_pixels=args.max_pixels, max_cells=args.max_cells)
    if not args.json:
        print(format_report(rep))
    if rep.get("diverged"):
        print(f"{PROG} correct: warning: the loop diverged; the final DSM is iteration {rep['best_iteration']}'s "
              f"({rep['final_dsm']})", file=sys.stderr)
    for note in rep.get("notes", []):
        print(f"{PROG} correct: note: {note}", file=sys.stderr)
    return rep


def format_report(rep: dict) -> str:
    """The per-iteration table of a correction report, for people."""
    lines = [f"{'iter':>4} {'mean change':>12} {'mean |chg|':>11} {'RMS chg':>9} {'valid':>6}"
             + ("  seabed RMSE (m / GSD)   ME (m)" if any("accuracy" in it for it in rep["iterations"]) else "")]
    for it in rep["iterations"]:
        ch = it.get("change") or {}
        f = lambda v: f"{v:12.4f}" if isinstance(v, float) else f"{'-':>12}"  # noqa: E731
        row = f"{it['iteration']:>4} {f(ch.get('mean'))} {f(ch.get('mean_abs'))[1:]} {f(ch.get('rms'))[3:]} " \
              f"{it.get('valid_share', 0) * 100:5.1f}%"
        acc = (it.get("accuracy") or {}).get("seabed")
        if acc and "rmse" in acc:
            row += f"  {acc['rmse']:8.4f} / {acc.get('rmse_gsd', float('nan')):5.2f}     {acc['me']:+.4f}"
        lines.append(row)
    lines.append(f"status: {rep['status']}")
    if rep.get("final_dsm"):
        lines.append(f"final DSM: {rep['final_dsm']}")
    return "\n".join(lines)


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-cf", formatter_class=_Formatter, help="fit the empirical depth correction factor at check points",
        description=_wrap("""
            The empirical correction of Partama et al. (2023): at check points the apparent
            depth k_S (water level minus the uncorrected DSM) and the real depth k_N (water
            level minus the point's height) give the factor c in k_N = c * k_S.
            Method 1: c = 1 (no correction); method 2: c = 1.34; method 3: c fitted by least
            squares through the origin. Each is assessed by --trials random training /
            validation splits: validation RMSE and mean error (ME, + = too shallow) with
            their spread, the fitted c with its spread, method 3's RMSE against the number
            of training points, and a per-depth-band table (001 Table 3). Points on land
            give the land accuracy and are not used in the fit. --apply writes the
            corrected elevations and the depths as GeoTIFFs."""),
        epilog=_wrap("""
            example:
              bathywarp calibrate-cf --dsm run/iter_00/dsm.tif --checkpoints cps.csv \\
                  --water-level 0 --trials 1000 --apply corrected.tif"""))
    p.add_argument("--dsm", required=True, metavar="FILE", help="the apparent (uncorrected) DSM")
    p.add_argument("--checkpoints", required=True, metavar="CSV", help="id,x,y,z (header optional, delimiter sniffed)")
    p.add_argument("--water-level", type=float, required=True, metavar="Z", help="height of the water surface")
    p.add_argument("--depths-positive", action="store_true", help="the z column holds depths below the water")
    p.add_argument("--origin", type=float, nargs=3, metavar=("X0", "Y0", "Z0"), default=None,
                   help="subtract this from check points and DSM (the block's origin)")
    p.add_argument("--trials", type=int, default=1000, metavar="N", help="random splits (default 1000)")
    p.add_argument("--train-fraction", type=float, default=0.5, metavar="F", help="share used for training (0.5)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--apply", metavar="OUT.tif", help="write corrected elevations (and OUT_depth.tif) with method 3's c")
    p.add_argument("--json", action="store_true", help="print the results as JSON on the last line")
    p.set_defaults(func=_run_calibrate)


def _run_calibrate(args: argparse.Namespace) -> dict:
    import os

    import numpy as np

    from .cf import apply_factor, cross_validate, depth_bands, fit_factor, pair_depths, rmse_by_training_size
    from .checkpoints import read_checkpoints
    from .evaluate import error_stats
    from .io_geotiff import write_geotiff
    from .loaders import load_dsm

    origin = np.array(args.origin) if args.origin else None
    if args.apply:
        _check_out(args, None, args.apply, "--apply")
        _check_out(args, None, os.path.splitext(args.apply)[0] + "_depth.tif", "--apply")
    dsm = load_dsm(args.dsm, origin=origin)
    cps = read_checkpoints(args.checkpoints, origin)
    zw = args.water_level - (origin[2] if origin is not None else 0.0)
    pairs = pair_depths(cps.ids, cps.xyz, dsm, zw, args.depths_positive, args.checkpoints)
    c = fit_factor(pairs.apparent, pairs.real)
    cv = cross_validate(pairs, args.trials, args.train_fraction, args.seed)
    curve = rmse_by_training_size(pairs, trials=max(20, args.trials // 5), seed=args.seed)
    bands = {m: depth_bands(pairs.real, pairs.real - cm * pairs.apparent)
             for m, cm in (("1", 1.0), ("2", 1.34), ("3", c))}
    res = {"c": c, "seabed_points": len(pairs.ids), "land_points": len(pairs.land_ids), "outside": pairs.outside,
           "cross_validation": cv, "training_curve": curve, "bands": bands, "land": error_stats(pairs.land_error)}
    if args.apply:
        elev, depth = apply_factor(dsm, zw, c)
        o = origin if origin is not None else np.zeros(3)
        write_geotiff(elev.shifted(o[0], o[1], o[2]), args.apply)
        depth_path = os.path.splitext(args.apply)[0] + "_depth.tif"
        write_geotiff(depth, depth_path)
        res["applied"] = {"elevation": args.apply, "depth": depth_path}
    if not args.json:
        print(f"{len(pairs.ids)} check points in the water, {len(pairs.land_ids)} on land, "
              f"{len(pairs.outside)} off the DSM{': ' + ', '.join(pairs.outside[:8]) if pairs.outside else ''}")
        print(f"fitted on all points: c = {c:.4f}")
        print(f"{args.trials} splits, {cv['train_points']} training / {cv['validation_points']} validation points:")
        print(f"{'method':>8} {'c':>14} {'RMSE (m)':>16} {'ME (m)':>16}")
        for m, r in cv["methods"].items():
            print(f"{m:>8} {r['c_mean']:8.4f}±{r['c_std']:.4f} {r['rmse_mean']:9.4f}±{r['rmse_std']:.4f} "
                  f"{r['me_mean']:+9.4f}±{r['me_std']:.4f}")
        print("method 3 per depth band (c fitted on all points):")
        for b in bands["3"]:
            print(f"  {b['band']:>9}: {b['points']:3d} points, max {b['max_abs']:.3f} m, RMSE {b['rmse']:.3f} m "
                  f"({b['rmse_pct_depth']:.1f}% of depth)")
        if res["land"].get("n"):
            print(f"land: {res['land']['n']} points, RMSE {res['land']['rmse']:.3f} m, ME {res['land']['me']:+.3f} m")
        few = next((r for r in curve if r["training_points"] >= 5), None)
        if few:
            print(f"method 3 with 5 training points: RMSE {few['rmse_mean']:.4f} m")
        if args.apply:
            print(f"corrected DSM {args.apply}, depths {res['applied']['depth']}")
    return res


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", formatter_class=_Formatter, help="accuracy of DSMs against check points, clouds or rasters",
        description=_wrap("""
            Evaluate one or more DSMs (--dsm A.tif B.tif ..., or --run DIR for every
            iteration of a correction run) against check points (--checkpoints), a
            reference point cloud (--reference-cloud: LAS/LAZ, PLY, XYZ; streamed; cloud to
            cloud nearest neighbour distances through a KD-tree and vertical differences)
            and/or a reference raster (--reference: DSM to DSM). Errors are DSM minus
            reference (+ = too shallow); RMSE, ME, percentiles, per depth band, separately
            for land and seabed; error against depth with its regression line; the share
            of points within the IHO S-44 total vertical uncertainty of each order. Writes
            one self-contained HTML report (--report) and the same numbers as JSON."""),
        epilog=_wrap("""
            example:
              bathywarp evaluate --run run/ --checkpoints cps.csv --water-level 0 --report report.html"""))
    p.add_argument("--dsm", nargs="+", default=[], metavar="FILE", help="DSMs to evaluate")
    p.add_argument("--run", metavar="DIR", help="evaluate every iteration of this correction run")
    p.add_argument("--checkpoints", metavar="CSV", help="check points id,x,y,z")
    p.add_argument("--reference", metavar="FILE", help="reference raster (GeoTIFF, ASCII grid)")
    p.add_argument("--reference-cloud", metavar="FILE", help="reference point cloud (LAS/LAZ, PLY, XYZ)")
    p.add_argument("--water-level", type=float, required=True, metavar="Z", help="height of the water surface")
    p.add_argument("--allow-crs-mismatch", action="store_true", help="compare even if the CRS differ")
    p.add_argument("--report", metavar="HTML", help="write the HTML report (and the JSON beside it)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on the last line")
    p.set_defaults(func=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> dict:
    from .evaluation_report import evaluate_all

    if args.report:
        extra = {f"--dsm {d}": d for d in args.dsm}
        _check_out(args, None, args.report, "--report", **{"--run": args.run, "--reference-cloud": args.reference_cloud,
                                                          **extra})
        _check_out(args, None, os.path.splitext(args.report)[0] + ".json", "--report", **{"--run": args.run, **extra})
    res = evaluate_all(args.dsm, args.run, args.checkpoints, args.reference, args.reference_cloud, args.water_level,
                       args.report, allow_crs_mismatch=args.allow_crs_mismatch)
    if not args.json:
        for name, r in res["dsms"].items():
            line = f"{name:>18}:"
            for key in ("checkpoints", "raster", "cloud"):
                sb = (r.get(key) or {}).get("seabed") or {}
                if sb.get("n"):
                    line += f"  {key} seabed RMSE {sb['rmse']:.3f} m ME {sb['me']:+.3f} m (n={sb['n']})"
            print(line)
        if args.report:
            print(f"report: {args.report}")
    return res


def _add_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", formatter_class=_Formatter, help="one table of every correction on a block with a reference",
        description=_wrap("""
            On a block with check points and/or a reference surface, run and compare every
            correction from one provisional DSM (matched from the original photos):
            uncorrected, depth x 1.34, c fitted at the check points (Partama et al. 2023),
            a per-point camera-geometry correction in the manner of Dietrich (2017) /
            pyBathySfM, the paper warp, the snell warp and the direct refracted matching.
            Prints the table of seabed RMSE and ME; writes OUT/compare.html, OUT/compare.json
            and every method's DSM in OUT/methods/. Reruns resume."""),
        epilog=_wrap("""
            example:
              bathywarp compare --images photos --cameras sparse/0 --water-level 0 --ior 1.34 \\
                  --checkpoints cps.csv --reference truth.tif --out cmp"""))
    _add_block_flags(p, dsm=None)
    _add_water(p)
    p.add_argument("--checkpoints", metavar="CSV", help="check points id,x,y,z")
    p.add_argument("--reference", metavar="FILE", help="reference surface (GeoTIFF)")
    p.add_argument("--iterations", type=int, default=3, metavar="K", help="iterations of the warp loops (default 3)")
    p.add_argument("--out", required=True, metavar="DIR", help="work folder (created; reruns resume)")
    p.add_argument("--json", action="store_true", help="print the table as JSON on the last line")
    p.set_defaults(func=_run_compare)


def _run_compare(args: argparse.Namespace) -> dict:
    from .compare import compare_methods
    from .progress import ProgressBar

    block = _block_from(args)
    res = compare_methods(block, args.out, args.water_level, _ior_from(args), args.checkpoints, args.reference,
                          args.iterations, progress=None if args.json else ProgressBar("compare"))
    if not args.json:
        print(f"{'method':44s} {'cp RMSE':>8} {'cp ME':>8} {'ref RMSE':>9} {'ref ME':>8} {'GSD':>6}")
        for r in res["rows"]:
            f = lambda k, fmt: format(r[k], fmt) if r.get(k) is not None else "-"  # noqa: E731
            print(f"{r['method']:44s} {f('cp_rmse', '8.3f'):>8} {f('cp_me', '+8.3f'):>8} {f('ref_rmse', '9.3f'):>9} "
                  f"{f('ref_me', '+8.3f'):>8} {f('ref_rmse_gsd', '6.2f'):>6}")
        for n in res["notes"]:
            print("note: " + n)
        print(f"report: {args.out}/compare.html")
    return res


# ---------------------------------------------------------------------------------- shared flags
def _add_ior(p: argparse.ArgumentParser, default: float | None = None) -> None:
    g = p.add_argument_group("refractive index (either --ior, or salinity/temperature/wavelength)")
    g.add_argument("--ior", type=float, metavar="N", help="refractive index of the water (1.0-1.6)"
                   + (f"; default {default}" if default is not None else ""))
    p.set_defaults(ior_default=default)
    g.add_argument("--salinity", type=float, metavar="S", help="salinity, PSU")
    g.add_argument("--temperature", type=float, metavar="T", help="temperature, deg C")
    g.add_argument("--wavelength", type=float, default=550.0, metavar="NM", help="wavelength, nm (default 550)")


def _ior_from(args: argparse.Namespace) -> float:
    from .refraction import check_ior, refractive_index

    if args.ior is not None:
        if args.salinity is not None or args.temperature is not None:
            raise BathywarpError("give either --ior or --salinity/--temperature, not both")
        return check_ior(args.ior)
    if args.salinity is None and args.temperature is None and getattr(args, "ior_default", None) is not None:
        return check_ior(args.ior_default)
    if args.salinity is None or args.temperature is None:
        raise BathywarpError("the refractive index is needed: --ior N, or --salinity S --temperature T")
    return check_ior(refractive_index(args.salinity, args.temperature, args.wavelength))


VERBS: list[Callable[[argparse._SubParsersAction], None]] = [_add_theory, _add_index, _add_simulate, _add_warp, _add_dsm, _add_correct, _add_calibrate,
                                                           _add_evaluate, _add_compare]


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, formatter_class=_Formatter, description=_DESCRIPTION,
                                     epilog=_EPILOG)
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(title="verbs", dest="verb", metavar="VERB")
    for add in VERBS:
        add(sub)
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """Run one verb; returns the exit status.

    0: done. 2: the input, a setting, the disk or the system refused (one line on
    stderr naming the file and the cause). 1: a bug in Bathywarp (one line asking
    for a report; the traceback goes to a log file in the output folder). 130:
    interrupted (Ctrl-C or SIGTERM); finished work is kept and a rerun resumes.
    """
    parser = build_parser(prog)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    with _sigterm_as_interrupt():
        try:
            result = args.func(args)
        except KeyboardInterrupt:
            print(f"{prog} {args.verb}: interrupted; finished work is kept and a rerun resumes", file=sys.stderr)
            return 130
        except Exception as exc:  # the last line of defence: one line, never a bare traceback
            if is_user_fault(exc):
                print(f"{prog} {args.verb}: error: {describe(exc)}", file=sys.stderr)
                return 2
            log = _write_crash_log(args, exc)
            print(f"{prog} {args.verb}: {fault_line(exc)} with the log {log}", file=sys.stderr)
            return 1
    if getattr(args, "json", False):
        print(json.dumps(result, sort_keys=True))
    sys.stdout.flush()
    return 0


def _write_crash_log(args: argparse.Namespace, exc: BaseException) -> str:
    """Write the traceback and the command line into the output folder (or the temp folder); returns its path."""
    import datetime
    import tempfile
    import traceback

    from .. import __version__

    out = next((getattr(args, k) for k in ("out", "report", "apply", "run") if getattr(args, k, None)), None)
    folder = out if out and os.path.isdir(out) else (os.path.dirname(os.path.abspath(out)) if out else "")
    if not folder or not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        folder = tempfile.gettempdir()
    stamp = datetime.datetime.now().strftime("%Y%m%dT%H%M%S")
    path = os.path.join(folder, f"bathywarp-error-{args.verb}-{stamp}.log")
    try:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(f"bathywarp {__version__}, python {sys.version.split()[0]}\n")
            fh.write("command: " + " ".join(sys.argv) + "\n")
            fh.write(f"arguments: {vars(args)!r}\n\n")
            fh.write("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    except OSError:
        return "(no log: the folder is not writable)"
    return path


class _sigterm_as_interrupt:
    """While a verb runs from the main thread, SIGTERM stops it like Ctrl-C: temporaries are removed."""

    def __enter__(self) -> "_sigterm_as_interrupt":
        import signal
        import threading

        self._old = None
        if threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGTERM"):
            if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
                def handler(signum, frame):
                    raise KeyboardInterrupt
                self._old = signal.signal(signal.SIGTERM, handler)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
