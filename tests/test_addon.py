"""The add-on with the ``bpy`` module: clean register/unregister, and the built zip as a real extension.

Each check runs in a fresh interpreter: importing bpy starts Blender, and
extension installs change its global state.
"""
import json
import os
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_blender_python(code: str, env: dict | None = None) -> dict:
    """Run ``code`` with bpy in a subprocess; it must print one JSON line last."""
    # bpy 4.2's module crashes while exiting once a property with an update callback was registered
    # (even a trivial one, after unregistering it); Blender itself exits differently. Skip finalisation.
    code = textwrap.dedent(code) + "\nimport os as _os, sys as _sys\n_sys.stdout.flush(); _sys.stderr.flush(); _os._exit(0)\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, **(env or {})}, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


SNAPSHOT = """
    def snapshot():
        handlers = {k: len(getattr(bpy.app.handlers, k)) for k in dir(bpy.app.handlers)
                    if not k.startswith("_") and isinstance(getattr(bpy.app.handlers, k), list)}
        classes = sorted(k for k in dir(bpy.types) if k.upper().startswith("BATHYWARP"))
        props = sorted(k for k in dir(bpy.types.Scene) if "bathywarp" in k.lower())
        return {"handlers": handlers, "classes": classes, "props": props}
"""


def test_register_unregister_register_leaves_nothing_behind():
    out = run_blender_python(SNAPSHOT + """
    import json, bpy
    import bathywarp
    from bathywarp import addon
    before = snapshot()
    bathywarp.register()
    registered = addon._cli_handle is not None
    during = snapshot()
    bathywarp.unregister()
    after = snapshot()
    bathywarp.register(); again = addon._cli_handle is not None; bathywarp.unregister()
    print(json.dumps({"before": before, "after": after, "registered": registered, "again": again,
                      "cleared": addon._cli_handle is None, "during": during}))
    """)
    assert out["registered"] and out["again"] and out["cleared"]
    assert out["before"] == out["after"]


def test_cli_command_runs_the_same_main():
    out = run_blender_python("""
    import json, io, contextlib, bpy
    import bathywarp
    from bathywarp import addon
    bathywarp.register()
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = addon._run_cli(["index", "--salinity", "35", "--temperature", "20", "--json"])
    bathywarp.unregister()
    print(json.dumps({"code": code, "out": buf.getvalue()}))
    """)
    assert out["code"] == 0
    assert json.loads(out["out"].strip().splitlines()[-1])["ior"] == pytest.approx(1.3408, abs=5e-5)


def test_built_zip_installs_and_enables_as_a_real_extension(tmp_path, sim_block):
    """The zip built for this machine, installed into this Blender and enabled; then Blender started again: the
    zip's wheels for this Python are the ones imported, its `bathywarp` command runs, its operators import a block."""
    dist = tmp_path / "dist"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "build.py"), "--platform", "linux-x64", "--out", str(dist)],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    zips = [z for z in os.listdir(dist) if z.endswith("linux_x64.zip")]
    assert zips, os.listdir(dist)
    user = str(tmp_path / "user")
    prelude = SNAPSHOT + """
    import json, sys, os, io, contextlib
    import bpy, addon_utils
    name = "bl_ext.user_default.bathywarp"
    def cli(mod, *args):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = mod.addon._run_cli(list(args))
        return code, buf.getvalue()
    """
    out = run_blender_python(prelude + f"""
    before = snapshot()
    res = bpy.ops.extensions.package_install_files(filepath={str(dist / zips[0])!r}, repo="user_default",
                                                   enable_on_install=True)
    mod = sys.modules.get(name)
    enabled = addon_utils.check(name)[1]
    code, text = cli(mod, "theory", "--focal-mm", "4.3", "--pixel-um", "1.55", "--format", "4000x3000", "--height",
                     "100", "--overlap", "80", "--apparent-depth", "15", "--ior", "1.34", "--json")
    core_file = sys.modules[name + ".core.theory"].__file__
    addon_utils.disable(name)
    after = snapshot()
    print(json.dumps({{"res": sorted(res), "file": mod.__file__, "enabled": enabled, "code": code,
                       "out": text, "core_file": core_file, "before": before, "after": after}}))
    """, env={"BLENDER_USER_RESOURCES": user})
    assert out["res"] == ["FINISHED"] and out["enabled"]
    assert out["file"].startswith(user)          # the installed copy, not the source tree
    assert out["core_file"].startswith(user)
    assert out["code"] == 0
    assert json.loads(out["out"].strip().splitlines()[-1])["min"] == pytest.approx(-8.23, abs=0.01)
    assert out["before"] == out["after"]

    # Blender started again: the extension's wheel folder comes first on sys.path, as in a Blender with its own Python.
    out = run_blender_python(prelude + f"""
    mod = addon_utils.enable(name, default_set=True, handle_error=None)
    import cv2, imagecodecs, numpy, pycolmap, pyproj, scipy, tifffile
    files = {{m.__name__: m.__file__ for m in (cv2, imagecodecs, numpy, pycolmap, pyproj, scipy, tifffile)}}
    utm = pyproj.CRS.from_epsg(32633).name
    index = cli(mod, "index", "--salinity", "35", "--temperature", "20", "--json")
    D = {sim_block!r}
    imported = sorted(bpy.ops.bathywarp.import_cameras(cameras=D + "/colmap", photos=D + "/photos"))
    scene = bpy.context.scene
    cams, images = len([o for o in scene.objects if "bathywarp_image" in o]), scene.bathywarp.image_count
    op_file = sys.modules[name + ".addon.operators"].__file__
    print(json.dumps({{"file": mod.__file__, "index": index, "imported": imported, "cams": cams, "images": images,
                       "files": files, "utm": utm, "op_file": op_file, "python": "python{{}}.{{}}".format(*sys.version_info[:2])}}))
    """, env={"BLENDER_USER_RESOURCES": user})
    assert out["file"].startswith(user) and out["op_file"].startswith(user)
    wheels = os.path.join(user, "extensions", ".local", "lib", out["python"], "site-packages")
    for m in ("cv2", "imagecodecs", "pycolmap", "pyproj", "scipy", "tifffile"):   # the zip's wheels for this Python
        assert out["files"][m].startswith(wheels), out["files"]
    assert out["utm"] == "WGS 84 / UTM zone 33N"                      # pyproj's proj.db came with its wheel
    assert not out["files"]["numpy"].startswith(user)                 # Blender's own numpy, never bundled
    assert out["index"][0] == 0
    assert json.loads(out["index"][1].strip().splitlines()[-1])["ior"] == pytest.approx(1.3408, abs=5e-5)
    assert out["imported"] == ["FINISHED"] and out["cams"] == out["images"] == 8

    # The installed extension's core on a local Dask cluster (where Dask is installed): its tasks name
    # bl_ext.user_default.bathywarp, which the plain worker processes lack; they warp under their own bathywarp
    # to the bytes of the extension's embedded warp.
    out = run_blender_python(prelude + f"""
    import hashlib, importlib
    addon_utils.enable(name, default_set=True, handle_error=None)
    def core(m):
        return importlib.import_module(name + ".core." + m)
    try:
        import distributed
    except ImportError:
        distributed = None
    D, T = {sim_block!r}, {str(tmp_path)!r}
    block = core("loaders").load_cameras(D + "/colmap", D + "/photos")
    grid = core("raycast").RaycastGrid(core("io_geotiff").read_geotiff(D + "/truth_dsm.tif"))
    water = core("surface").WaterSurface.horizontal(0.0)
    def warp(out, **kw):
        core("photowarp").warp_block(block, grid, water, 1.34, out, out + "/.meta", **kw)
        return {{f: hashlib.sha256(open(os.path.join(out, f), "rb").read()).hexdigest()
                 for f in sorted(os.listdir(out)) if not f.startswith(".") and os.path.isfile(os.path.join(out, f))}}
    got = {{"dask": distributed is not None, "package": core("cluster").PACKAGE}}
    if distributed is not None:
        embedded = warp(T + "/warp_threads", threads=2)
        with core("cluster").open_cluster(workers=1) as ex:
            on_cluster = warp(T + "/warp_dask", executor=ex)
        got.update(photos=len(embedded), same=embedded == on_cluster)
    print(json.dumps(got))
    """, env={"BLENDER_USER_RESOURCES": user})
    assert out["package"] == "bl_ext.user_default.bathywarp"
    if out["dask"]:
        assert out["photos"] == 8 and out["same"]
