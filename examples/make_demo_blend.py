"""Build demo.blend from a finished demo run, through the add-on's operators (as a user's script would).

    python examples/make_demo_blend.py demo_out            # with the bpy module
    blender --background --python examples/make_demo_blend.py -- demo_out

Expects demo_out/block (from `bathywarp simulate`) and a run folder (from `bathywarp
correct`; default demo_out/snell, `make demo` passes demo_out/compare/snell). Writes demo_out/demo.blend (cameras with their
photos, the provisional DSM, every iteration's seabed, the water plane, one cross
section), demo_out/overview.png (a Cycles render) and demo_out/cross_section.png/.csv.
"""
from __future__ import annotations

import math
import os
import sys

import bpy
import mathutils


def main(out: str, run: str | None = None) -> None:
    import bathywarp
    from bathywarp.core.runfolder import RunFolder

    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types.Scene, "bathywarp"):
        bathywarp.register()
    scene = bpy.context.scene
    s = scene.bathywarp
    block = os.path.join(out, "block")
    run = run or os.path.join(out, "snell")
    bpy.ops.bathywarp.import_cameras(cameras=os.path.join(block, "colmap"), photos=os.path.join(block, "photos"))
    bpy.ops.bathywarp.import_dsm(filepath=RunFolder(run).dsm(0))
    s.dsm_object.hide_set(True)          # the provisional DSM is iteration 0 below; keep it, hidden
    s.dsm_object.hide_render = True
    s.ior = 1.34
    s.water_level = 0.0
    bpy.ops.bathywarp.add_water_plane()
    s.reference_path = os.path.join(block, "truth_dsm.tif")
    bpy.ops.bathywarp.load_run(out_dir=run)
    # A cross section from the beach out to the deep water, across the middle of the block.
    curve = bpy.data.curves.new("Section line", "CURVE")
    curve.dimensions = "3D"
    spline = curve.splines.new("POLY")
    spline.points.add(2)
    for k, (x, y) in enumerate([(-45.0, -6.0), (5.0, 4.0), (60.0, 0.0)]):
        spline.points[k].co = (x, y, 4.0, 1.0)
    line = bpy.data.objects.new("Section line", curve)
    scene.collection.objects.link(line)
    s.section_object = line
    s.exaggeration = 3.0
    bpy.ops.bathywarp.cross_section(png=os.path.join(out, "cross_section.png"))
    for obj in scene.objects:
        if "bathywarp_section" in obj:
            obj.data.bevel_depth = 0.25      # visible in the render
    _render_overview(scene, os.path.join(out, "overview.png"))
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(os.path.join(out, "demo.blend")))
    print(f"wrote {out}/demo.blend, {out}/overview.png, {out}/cross_section.png")


def _render_overview(scene: bpy.types.Scene, path: str) -> None:
    cam_data = bpy.data.cameras.new("Overview")
    cam_data.lens = 28.0
    cam_data.clip_end = 2000.0
    cam = bpy.data.objects.new("Overview", cam_data)
    scene.collection.objects.link(cam)
    seabeds = [o for o in scene.objects if "bathywarp_iteration" in o]
    corners = [o.matrix_world @ mathutils.Vector(c) for o in seabeds for c in o.bound_box]
    lo = mathutils.Vector((min(c.x for c in corners), min(c.y for c in corners), min(c.z for c in corners)))
    hi = mathutils.Vector((max(c.x for c in corners), max(c.y for c in corners), max(c.z for c in corners)))
    target = (lo + hi) / 2
    size = max(hi.x - lo.x, hi.y - lo.y)
    cam.location = target + mathutils.Vector((-0.55, -0.75, 0.55)) * size
    cam.rotation_euler = (target - cam.location).to_track_quat("-Z", "Y").to_euler()
    sun_data = bpy.data.lights.new("Sun", "SUN")
    sun_data.energy = 3.0
    sun = bpy.data.objects.new("Sun", sun_data)
    sun.rotation_euler = (math.radians(40), math.radians(10), math.radians(30))
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("Sky")
    world.color = (0.6, 0.7, 0.8)
    scene.world = world
    for obj in scene.objects:
        if "bathywarp_image" in obj:
            obj.hide_render = True
    previous = scene.camera
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 24
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = 1280, 720
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = os.path.abspath(path)
    bpy.ops.render.render(write_still=True)
    scene.camera = previous


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    main(args[0] if args else "demo_out", args[1] if len(args) > 1 else None)
