"""build.py's wheel check: every bundled package has a wheel for each platform and each Blender Python."""
import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("bathywarp_build", os.path.join(ROOT, "build.py"))
build = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build)


def _without(data, *fragments):
    return {**data, "wheels": [w for w in data["wheels"] if not all(f in w for f in fragments)]}


def test_the_manifest_covers_blender_4_2_to_5_2_on_every_platform():
    data = build.read_manifest()
    assert build.blender_pythons(data) == [(3, 11), (3, 13)]
    build.check_wheels(data)
    assert not any("numpy" in w for w in data["wheels"])


def test_a_missing_wheel_names_the_package_python_and_platform():
    data = _without(build.read_manifest(), "pycolmap", "cp313", "win_amd64")
    with pytest.raises(SystemExit, match=r"no pycolmap wheel for Python 3\.13 \(Blender 5\.1, 5\.2\) on windows-x64"):
        build.check_wheels(data)
    data = _without(build.read_manifest(), "opencv", "linux")
    with pytest.raises(SystemExit) as err:
        build.check_wheels(data)
    assert "no opencv_python_headless wheel for Python 3.11" in str(err.value)
    assert "no opencv_python_headless wheel for Python 3.13" in str(err.value) and "linux-x64" in str(err.value)
    assert "macos-arm64" not in str(err.value)


def test_pythons_follow_the_blender_range_and_stray_wheels_are_refused():
    data = build.read_manifest()
    old = _without({**data, "blender_version_max": "5.1.0"}, "cp313")       # Blender 4.2 to 5.0: Python 3.11 only
    assert build.blender_pythons(old) == [(3, 11)]
    build.check_wheels(old)
    with pytest.raises(SystemExit, match=r"cp313.*Python 3\.13, which no Blender of the manifest's range runs"):
        build.check_wheels({**data, "blender_version_max": "5.1.0"})
    assert build.blender_pythons({"blender_version_min": "5.1.0"}) == [(3, 13)]
    assert build.blender_pythons({"blender_version_min": "9.0.0"}) == [(3, 13)]   # newer than known: the newest
    stray = {**data, "wheels": data["wheels"] + ["./wheels/pycolmap-4.2.1-cp312-cp312-win_amd64.whl"]}
    with pytest.raises(SystemExit, match=r"Python 3\.12"):
        build.check_wheels(stray)
    with pytest.raises(SystemExit, match=r"windows-x64, which is not in the manifest's platforms"):
        build.check_wheels({**data, "platforms": ["linux-x64", "macos-arm64"]})


def test_wheel_tags():
    assert build.wheel_pythons("opencv_python_headless-4.11.0.86-cp37-abi3-win_amd64.whl") == ((3, 7), True)
    assert build.wheel_pythons("pycolmap-4.2.1-cp313-cp313-manylinux_2_28_x86_64.whl") == ((3, 13), False)
    assert build.wheel_pythons("tifffile-2026.3.3-py3-none-any.whl") == ((3, 0), True)


def test_a_stray_file_in_wheels_is_refused_before_anything_is_downloaded(tmp_path, monkeypatch):
    (tmp_path / "wheels").mkdir()
    (tmp_path / "wheels" / "pycolmap-4.1.0-cp311-cp311-win_amd64.whl").write_bytes(b"")
    (tmp_path / "blender_manifest.toml").write_bytes(open(os.path.join(ROOT, "blender_manifest.toml"), "rb").read())
    monkeypatch.setattr(build, "ROOT", str(tmp_path))
    monkeypatch.setattr(build, "download", lambda *a: pytest.fail("downloaded"))
    with pytest.raises(SystemExit, match=r"would be packed into every zip.*pycolmap-4\.1\.0-cp311"):
        build.build(["linux-x64"], str(tmp_path / "dist"))
