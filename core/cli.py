"""The command line: ``python -m bathywarp VERB ...`` and ``blender --command bathywarp VERB ...``.

Both entry points call :func:`main`; every verb is a function taking the parsed
arguments and returning a JSON-able dict (printed as the last stdout line with
``--json``). Errors the user can act on exit with status 2 and one line on stderr.
"""
from __future__ import annotations

import argparse
import json
import sys
import textwrap
from typing import Callable

from .errors import BathywarpError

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
result as the last line of stdout. Exit status 0 on success, 2 with a one-line
reason on stderr when an input or setting is unusable.
"""

_EPILOG = """\
examples:
  bathywarp theory --focal-mm 4.3 --pixel-um 1.55 --format 4000x3000 \\
      --height 100 --overlap 80 --apparent-depth 15 --ior 1.34 --png map.png
  bathywarp index --salinity 35 --temperature 20 --wavelength 550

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
              bathywarp simulate high --height 100 --water-level 2.5 --distortion -0.05,0.01,0,0"""))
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


VERBS: list[Callable[[argparse._SubParsersAction], None]] = [_add_theory, _add_index, _add_simulate]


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
    """Run one verb; returns the exit status (0 ok, 2 unusable input or settings)."""
    parser = build_parser(prog)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except BathywarpError as exc:
        print(f"{prog} {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog} {args.verb}: interrupted; finished work is kept", file=sys.stderr)
        return 130
    if getattr(args, "json", False):
        print(json.dumps(result, sort_keys=True))
    sys.stdout.flush()
    return 0
