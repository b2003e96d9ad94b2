"""A Blender script: the whole correction through the add-on's operators, no panel needed.

    blender --background --python examples/correct_in_blender.py -- \
        --cameras block/colmap --photos block/photos --water-level 0 --ior 1.34 --out run/

(with the extension installed; or with the bpy module: python examples/correct_in_blender.py -- ...)
It imports the block, sets the water plane, runs the iterations (blocking in background
mode), exports the last iteration's DSM and depth map, and saves run/bathywarp.blend.
"""
import argparse
import os
import sys

import bpy


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="correct_in_blender.py")
    ap.add_argument("--cameras", required=True)
    ap.add_argument("--photos", required=True)
    ap.add_argument("--dsm", help="provisional DSM (default: matched from the photos)")
    ap.add_argument("--water-level", type=float, required=True)
    ap.add_argument("--ior", type=float, default=1.34)
    ap.add_argument("--mode", default="snell", choices=("snell", "paper", "direct"))
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if not hasattr(bpy.types.Scene, "bathywarp"):       # running with the bpy module, not an installed extension
        import bathywarp

        bathywarp.register()
    scene = bpy.context.scene
    s = scene.bathywarp
    bpy.ops.bathywarp.import_cameras(cameras=args.cameras, photos=args.photos)
    if args.dsm:
        bpy.ops.bathywarp.import_dsm(filepath=args.dsm)
    s.water_level = args.water_level
    bpy.ops.bathywarp.add_water_plane()
    s.ior, s.mode, s.iterations = args.ior, args.mode, args.iterations
    bpy.ops.bathywarp.run_correction(out_dir=os.path.abspath(args.out))
    for item in s.iterations_done:
        print(f"iteration {item.iteration}: mean |change| {item.mean_abs_change:.4f} m, coverage {item.valid_share:.1%}")
    bpy.ops.bathywarp.export(directory=os.path.join(os.path.abspath(args.out), "export"))
    bpy.ops.wm.save_as_mainfile(filepath=os.path.join(os.path.abspath(args.out), "bathywarp.blend"))


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
