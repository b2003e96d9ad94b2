#!/usr/bin/env python3
"""Build the Blender extension zip(s) with Blender's own extension tool.

1. Check the wheels named in ``blender_manifest.toml`` against its platforms and the
   Pythons of the Blender versions it supports (``blender_version_min`` to
   ``blender_version_max``: 3.11 for Blender 4.2 to 5.0, 3.13 for 5.1 and 5.2): every
   bundled package needs a wheel for each platform and Python (an ``abi3`` or pure
   wheel serves every Python from its own on). A gap fails the build, naming it.
2. Download them (never numpy: Blender has its own) into ``./wheels`` with
   ``pip download``, per platform and Python.
3. Validate the manifest and build one zip per platform
   (``blender_ext.py build --split-platforms``, what ``blender --command extension
   build --split-platforms`` runs) into ``dist/``.

``blender_ext.py`` ships inside the ``bpy`` wheel; with a Blender binary on PATH the
same build is ``blender --command extension build --split-platforms``.

Usage: python build.py [--platform linux-x64 ...] [--out dist]
"""
from __future__ import annotations

import argparse
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib

ROOT = os.path.dirname(os.path.abspath(__file__))
PIP_PLATFORMS = {  # Blender platform -> (pip --platform tags, wheel file name fragments)
    "linux-x64": (["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"], ("manylinux", "x86_64")),
    "windows-x64": (["win_amd64"], ("win_amd64",)),
    "macos-arm64": (["macosx_14_0_arm64", "macosx_13_0_arm64", "macosx_11_0_arm64"], ("macosx", "arm64")),
}
# The Python of each Blender release (what its `bpy` wheel on PyPI requires); later releases: the last one's.
BLENDER_PYTHON = {(4, 2): (3, 11), (4, 3): (3, 11), (4, 4): (3, 11), (4, 5): (3, 11), (5, 0): (3, 11),
                  (5, 1): (3, 13), (5, 2): (3, 13)}


def blender_ext() -> str:
    import importlib.util

    spec = importlib.util.find_spec("bpy")  # located, not imported (importing starts Blender)
    roots = list(spec.submodule_search_locations or []) if spec else []
    if spec and spec.origin and not roots:
        roots = [os.path.dirname(spec.origin)]
    hits = [h for r in roots for h in glob.glob(os.path.join(r, "*", "scripts", "addons_core", "bl_pkg", "cli",
                                                            "blender_ext.py"))]
    if not hits:
        sys.exit("build: blender_ext.py not found in the bpy module")
    return hits[0]


def read_manifest() -> dict:
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        return tomllib.load(fh)


def manifest_wheels() -> list[str]:
    return [os.path.normpath(os.path.join(ROOT, w)) for w in read_manifest().get("wheels", [])]


def _release(text: str) -> tuple[int, int]:
    major, minor = (int(x) for x in text.split(".")[:2])
    return major, minor


def blender_pythons(data: dict) -> list[tuple[int, int]]:
    """The Pythons of the Blender releases from ``blender_version_min`` up to (not including) ``_max``."""
    lo = _release(data["blender_version_min"])
    hi = _release(data["blender_version_max"]) if data.get("blender_version_max") else None
    newest = max(BLENDER_PYTHON)
    releases = [r for r in BLENDER_PYTHON if r >= lo and (hi is None or r < hi)] or [newest]
    return sorted({BLENDER_PYTHON[r] for r in releases})


def wheel_pythons(wheel: str) -> tuple[tuple[int, int], bool]:
    """(lowest Python, True when it serves every later Python too: abi3 or pure) from the wheel's tags."""
    parts = os.path.basename(wheel)[:-len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise SystemExit(f"build: not a wheel file name: {os.path.basename(wheel)}")
    pys, abis = parts[-3].split("."), parts[-2].split(".")
    found = [m for t in pys if (m := re.fullmatch(r"(?:cp|py)(\d)(\d*)", t))]
    if not found or len(found) != len(pys):
        raise SystemExit(f"build: cannot read the Python tag of {os.path.basename(wheel)}")
    lowest = min((int(m.group(1)), int(m.group(2) or 0)) for m in found)
    return lowest, "abi3" in abis or abis == ["none"]


def check_wheels(data: dict) -> None:
    """Every bundled package has a wheel for each manifest platform and each Python of its Blender releases."""
    pythons = blender_pythons(data)
    platforms = data.get("platforms") or sorted(PIP_PLATFORMS)
    have: dict[str, list[tuple[str | None, tuple[int, int], bool]]] = {}
    problems = []
    for w in data.get("wheels", []):
        name = os.path.basename(w)
        plat = platform_of(name)
        if plat is not None and plat not in platforms:
            problems.append(f"{name} is for {plat}, which is not in the manifest's platforms {platforms}")
        lowest, onwards = wheel_pythons(name)
        if not onwards and lowest not in pythons:
            problems.append(f"{name} is for Python {lowest[0]}.{lowest[1]}, which no Blender of the manifest's "
                            f"range runs (Pythons {', '.join(f'{a}.{b}' for a, b in pythons)})")
        have.setdefault(name.split("-")[0].lower(), []).append((plat, lowest, onwards))
    for dist, wheels in sorted(have.items()):
        for plat in platforms:
            for py in pythons:
                if not any(p in (None, plat) and (low == py or (onwards and low <= py)) for p, low, onwards in wheels):
                    releases = ", ".join(f"{a}.{b}" for (a, b), v in sorted(BLENDER_PYTHON.items()) if v == py)
                    problems.append(f"no {dist} wheel for Python {py[0]}.{py[1]} (Blender {releases}) on {plat}")
    if problems:
        raise SystemExit("build: blender_manifest.toml's wheels do not cover its platforms and Pythons:\n  "
                         + "\n  ".join(problems))


def platform_of(wheel: str) -> str | None:
    name = os.path.basename(wheel)
    if name.endswith("-none-any.whl"):
        return None
    for plat, (_, parts) in PIP_PLATFORMS.items():
        if all(p in name for p in parts):
            return plat
    raise SystemExit(f"build: cannot tell the platform of {name}")


def download(wheels: list[str], platforms: list[str]) -> None:
    os.makedirs(os.path.join(ROOT, "wheels"), exist_ok=True)
    for w in wheels:
        plat = platform_of(w)
        if os.path.isfile(w) or (plat is not None and plat not in platforms):
            continue
        m = re.match(r"([A-Za-z0-9_.]+?)-(\d[^-]*)-", os.path.basename(w))
        if not m:
            raise SystemExit(f"build: cannot parse wheel name {w}")
        spec = f"{m.group(1).replace('_', '-')}=={m.group(2)}"
        tags = [] if plat is None else sum((["--platform", t] for t in PIP_PLATFORMS[plat][0]), [])
        (major, minor), onwards = wheel_pythons(w)
        python = "3.11" if onwards else f"{major}.{minor}"  # abi3 / pure: asked for as Blender 4.2's Python
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
                        "--python-version", python, *tags, "-d", os.path.join(ROOT, "wheels"), spec], check=True)
        if not os.path.isfile(w):
            raise SystemExit(f"build: pip did not produce {os.path.basename(w)}")


def build(platforms: list[str], out: str) -> list[str]:
    wheels = manifest_wheels()
    if any("numpy" in os.path.basename(w).lower() for w in wheels):
        raise SystemExit("build: numpy must never be bundled (Blender ships its own)")
    check_wheels(read_manifest())
    # Blender's tool packs every file of ./wheels into every zip, listed or not: refuse strays.
    stray = sorted(set(glob.glob(os.path.join(ROOT, "wheels", "*"))) - set(wheels))
    if stray:
        raise SystemExit("build: not in blender_manifest.toml, would be packed into every zip (remove them): "
                         + ", ".join(os.path.relpath(w, ROOT) for w in stray))
    download(wheels, platforms)
    tool = blender_ext()
    subprocess.run([sys.executable, tool, "validate", ROOT], check=True)
    os.makedirs(out, exist_ok=True)
    before = set(glob.glob(os.path.join(out, "*.zip")))
    # A platform whose wheels are absent cannot be built: build only the ones asked for.
    missing = [w for w in wheels if not os.path.isfile(w)]
    if missing:
        if len(platforms) != 1:
            raise SystemExit("build: wheels missing for some platforms; ask for one --platform or all")
        # Build from a temporary copy whose manifest lists only that platform and its wheels.
        with tempfile.TemporaryDirectory() as tmp:
            src = os.path.join(tmp, "bathywarp")
            shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv*", "dist", "build", "demo_out",
                                                                     "__pycache__", ".pytest_cache"))
            manifest = os.path.join(src, "blender_manifest.toml")
            text = open(manifest, encoding="utf-8").read()
            text = "\n".join(line for line in text.splitlines() if not any(os.path.basename(m) in line for m in missing))
            text = re.sub(r"platforms = \[[^\]]*\]", f'platforms = ["{platforms[0]}"]', text)
            with open(manifest, "w", encoding="utf-8") as fh:
                fh.write(text + "\n")
            subprocess.run([sys.executable, tool, "validate", src], check=True)
            subprocess.run([sys.executable, tool, "build", "--source-dir", src, "--output-filepath",
                            os.path.join(out, f"bathywarp-{_version()}-{platforms[0].replace('-', '_')}.zip")],
                           check=True, stdout=subprocess.DEVNULL)
    else:
        subprocess.run([sys.executable, tool, "build", "--source-dir", ROOT, "--output-dir", out,
                        "--split-platforms"], check=True, stdout=subprocess.DEVNULL)
    made = sorted(set(glob.glob(os.path.join(out, "*.zip"))) - before) or sorted(glob.glob(os.path.join(out, "*.zip")))
    return made


def _version() -> str:
    return read_manifest()["version"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--platform", action="append", choices=sorted(PIP_PLATFORMS),
                    help="platform(s) to build (default: all three)")
    ap.add_argument("--out", default=os.path.join(ROOT, "dist"), help="output folder (default dist/)")
    args = ap.parse_args()
    for z in build(args.platform or sorted(PIP_PLATFORMS), args.out):
        print(z)


if __name__ == "__main__":
    main()
