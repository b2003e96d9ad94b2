"""OpenSfM reconstructions and OpenDroneMap projects as cameras (core/io_opensfm.py).

The camera conversions are checked against OpenSfM's projection formulas as its geometry
documentation writes them (normalised image coordinates: origin at the image centre, scale
max(w, h)), written out here; the poses by a synthetic block made the way OpenSfM stores one
(true poses in WGS 84 / UTM 33N with ellipsoidal heights, centres to ECEF by pyproj, then to
east-north-up at a reference; rotations by the analytic local frame turned by the meridian
convergence PROJ reports), and a real ODM project (tests/data/real/opensfm/README.md) whose
topocentric poses are compared with ODM's own projected copy.
"""
import json
import os
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pyproj = pytest.importorskip("pyproj")

from bathywarp.core.camera import Camera  # noqa: E402
from bathywarp.core.errors import InputError  # noqa: E402
from bathywarp.core.io_opensfm import camera_from_opensfm, read_opensfm, rotation_from_axis_angle  # noqa: E402
from bathywarp.core.loaders import load_cameras  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "data", "real", "opensfm")
ODM = os.path.join(DATA, "odm_aukerman")
UTM17_OFFSET = np.array([437036.0, 4572789.0, 0.0])   # odm_georeferencing/coords.txt


def _angle(a, b):
    """The angle between two rotations (atan2 of the sine and cosine parts: precise for small angles too)."""
    d = a.T @ b
    w = np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    return float(np.arctan2(np.linalg.norm(w) / 2.0, (np.trace(d) - 1.0) / 2.0))


def _axis_angle(r):
    """Axis-angle vector of a rotation matrix (scipy: well conditioned near π too, where nadir photos are)."""
    return Rotation.from_matrix(r).as_rotvec()


# --- OpenSfM's projection (geometry documentation), camera frame -> normalised image coordinates ----------
def opensfm_project(cam, p):
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    t = cam["projection_type"]
    if t == "fisheye":
        r = np.hypot(x, y)
        th = np.arctan2(r, z)
        d = 1 + cam["k1"] * th ** 2 + cam["k2"] * th ** 4
        return np.stack([cam["focal"] * d * th * x / r, cam["focal"] * d * th * y / r], axis=1)
    xn, yn = x / z, y / z
    r2 = xn ** 2 + yn ** 2
    if t == "perspective":
        d = 1 + cam["k1"] * r2 + cam["k2"] * r2 ** 2
        return np.stack([cam["focal"] * d * xn, cam["focal"] * d * yn], axis=1)
    if t in ("simple_radial", "radial"):
        d = 1 + cam["k1"] * r2 + (cam["k2"] * r2 ** 2 if t == "radial" else 0.0)
        return np.stack([cam["focal_x"] * d * xn + cam["c_x"], cam["focal_y"] * d * yn + cam["c_y"]], axis=1)
    assert t == "brown"
    dr = 1 + cam["k1"] * r2 + cam["k2"] * r2 ** 2 + cam["k3"] * r2 ** 3
    dtx = 2 * cam["p1"] * xn * yn + cam["p2"] * (r2 + 2 * xn ** 2)
    dty = 2 * cam["p2"] * xn * yn + cam["p1"] * (r2 + 2 * yn ** 2)
    return np.stack([cam["focal_x"] * (dr * xn + dtx) + cam["c_x"], cam["focal_y"] * (dr * yn + dty) + cam["c_y"]],
                    axis=1)


def to_colmap_pixels(cam, uv):
    """Normalised image coordinates -> COLMAP pixels: OpenSfM's pixel matrix (OpenCV: top-left pixel centre
    at 0, offset (w - 1)/2) shifted by half a pixel to COLMAP's (top-left pixel centre at 0.5)."""
    w, h = cam["width"], cam["height"]
    s = max(w, h)
    return np.stack([s * uv[:, 0] + (w - 1) / 2.0 + 0.5, s * uv[:, 1] + (h - 1) / 2.0 + 0.5], axis=1)


CAMERAS = {
    "perspective": {"projection_type": "perspective", "width": 4000, "height": 3000, "focal": 0.85,
                    "k1": -0.12, "k2": 0.03},
    "simple_radial": {"projection_type": "simple_radial", "width": 3000, "height": 4000, "focal_x": 0.9,
                      "focal_y": 0.9, "c_x": 0.012, "c_y": -0.007, "k1": -0.05},
    "radial": {"projection_type": "radial", "width": 5472, "height": 3648, "focal_x": 0.72, "focal_y": 0.7205,
               "c_x": -0.004, "c_y": 0.009, "k1": -0.1, "k2": 0.02},
    "brown": {"projection_type": "brown", "width": 4896, "height": 3672, "focal_x": 0.7447595407084062,
              "focal_y": 0.7447595407084062, "c_x": 0.014447241716532003, "c_y": -0.008205488201053405,
              "k1": 0.003821469360827966, "k2": -0.01836912262413078, "p1": -0.002732256189636958,
              "p2": 0.006380017774224472, "k3": 0.012548940027177227},
    "brown_k3_0": {"projection_type": "brown", "width": 1368, "height": 912, "focal_x": 0.666, "focal_y": 0.6671,
                   "c_x": -0.0015, "c_y": 0.0047, "k1": -0.264, "k2": 0.1019, "p1": 7.3e-4, "p2": 2.6e-4,
                   "k3": 0.0},
    "fisheye": {"projection_type": "fisheye", "width": 1920, "height": 1080, "focal": 0.45, "k1": 0.02,
                "k2": -0.004},
}
MODELS = {"perspective": "RADIAL", "simple_radial": "SIMPLE_RADIAL", "radial": "OPENCV", "brown": "FULL_OPENCV",
          "brown_k3_0": "OPENCV", "fisheye": "RADIAL_FISHEYE"}


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_camera_models_project_as_opensfm(name):
    cam = CAMERAS[name]
    c = camera_from_opensfm(cam)
    assert isinstance(c, Camera) and c.model == MODELS[name] and (c.width, c.height) == (cam["width"], cam["height"])
    rng = np.random.default_rng(3)
    half = 0.9 if name == "fisheye" else 0.45       # directions across the frame (fisheye: to 50° off axis)
    xy = rng.uniform(-half, half, (500, 2)) * np.array([1.0, 0.75])
    p = np.column_stack([xy, np.ones(len(xy))]) * rng.uniform(2.0, 300.0, (len(xy), 1))
    expected = to_colmap_pixels(cam, opensfm_project(cam, p))
    got = c.img_from_cam(p)
    assert np.max(np.abs(got - expected)) < 1e-6            # pixels
    back = c.cam_from_img(expected)                          # and back: the ray x/z, y/z
    assert np.max(np.abs(back - p[:, :2] / p[:, 2:])) < 1e-8
    # the image centre: the principal point offset c_x, c_y in units of max(w, h)
    s = max(cam["width"], cam["height"])
    assert c.principal_point == pytest.approx((cam["width"] / 2 + s * cam.get("c_x", 0.0),
                                               cam["height"] / 2 + s * cam.get("c_y", 0.0)), abs=1e-9)


@pytest.mark.parametrize("kind", ["fisheye62", "spherical", "dual"])
def test_unsupported_models_refused(kind):
    with pytest.raises(InputError, match=kind):
        camera_from_opensfm({"projection_type": kind, "width": 100, "height": 80, "focal": 0.5}, "x.json")


# --- the real ODM project ---------------------------------------------------------------------------------
def _odm_copy():
    """ODM's reconstruction.json (its projected copy, offset by coords.txt) as (name -> centre, rotation)."""
    with open(os.path.join(ODM, "opensfm", "reconstruction.json")) as fh:
        shots = json.load(fh)[0]["shots"]
    out = {}
    for name, s in shots.items():
        r = rotation_from_axis_angle(s["rotation"])
        out[name] = (-r.T @ np.asarray(s["translation"]) + UTM17_OFFSET, r.T)
    return out


def test_real_odm_project():
    block = load_cameras(ODM)
    assert block.crs == "EPSG:32617" and len(block.images) == 17 and len(block.cameras) == 1
    assert any("reconstruction.topocentric.json read" in n for n in block.notes)
    assert any("coords.txt" in n and "EPSG:32617" in n for n in block.notes)
    np.testing.assert_allclose(block.origin, [437100.0, 4572800.0, 0.0])
    cam = block.cameras[1]
    assert cam.model == "FULL_OPENCV" and (cam.width, cam.height) == (4896, 3672)
    assert cam.focal[0] == pytest.approx(0.7447595407084062 * 4896)
    assert cam.principal_point == pytest.approx((2448 + 0.014447241716532003 * 4896, 1836 - 0.008205488201053405 * 4896))
    # above the ground (the sparse points of ODM's copy: ellipsoidal heights about 239 m), looking down
    with open(os.path.join(ODM, "opensfm", "reconstruction.json")) as fh:
        ground = np.median([p["coordinates"][2] for p in json.load(fh)[0]["points"].values()])
    heights = block.centres[:, 2] + block.origin[2] - ground
    assert np.all((heights > 80.0) & (heights < 130.0))
    axes = np.array([im.pose.rotation[:, 2] for im in block.images])
    assert np.all(axes[:, 2] < -0.97)
    # ODM's own projected copy of the same poses (a rigid approximation without the map's scale): cm apart
    odm = _odm_copy()
    assert len(odm) == 8
    for name, (centre, rot) in odm.items():
        im = block.image(name)
        assert np.linalg.norm(im.pose.centre + block.origin - centre) < 0.1
        assert _angle(im.pose.rotation, rot) < 1e-3
    # the same block from the dataset folder and from reconstruction.json (its topocentric original read)
    for other in (os.path.join(ODM, "opensfm"), os.path.join(ODM, "opensfm", "reconstruction.json")):
        b = load_cameras(other)
        assert b.crs == "EPSG:32617" and b.names == block.names
        np.testing.assert_allclose(b.centres + b.origin, block.centres + block.origin, atol=1e-9)


def test_working_crs_named_and_photos(tmp_path):
    block = load_cameras(ODM, crs="EPSG:32618")
    assert block.crs == "EPSG:32618" and any("as named" in n for n in block.notes)
    photos = tmp_path / "images"
    photos.mkdir()
    names = load_cameras(ODM).names
    for n in names[:-2]:
        (photos / n).write_bytes(b"")
    with pytest.raises(InputError, match="2 of 17 photos are missing"):
        load_cameras(ODM, photos)
    for n in names[-2:]:
        (photos / n).write_bytes(b"")
    assert all(im.path for im in load_cameras(ODM, photos).images)


# --- synthetic round trip ---------------------------------------------------------------------------------
REF = (52.1, 15.4, 80.0)        # latitude, longitude, altitude of the topocentric origin


def _enu_to_ecef(lon, lat):
    """Columns east, north, up at (lon, lat): the unit derivatives of pyproj's geodetic -> ECEF map along
    longitude and latitude (central differences of 1e-3°), up = east × north."""
    t = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    h = 1e-3
    d_lon = np.subtract(t.transform(lon + h, lat, 0.0), t.transform(lon - h, lat, 0.0))
    d_lat = np.subtract(t.transform(lon, lat + h, 0.0), t.transform(lon, lat - h, 0.0))
    e, n = d_lon / np.linalg.norm(d_lon), d_lat / np.linalg.norm(d_lat)
    return np.column_stack([e, n, np.cross(e, n)])


def _grid_axes(epsg, lon, lat):
    """G with ENU = G · d for a direction d in the projected CRS's (E, N, up) at (lon, lat)."""
    g = np.radians(pyproj.Proj(f"EPSG:{epsg}").get_factors(lon, lat).meridian_convergence)
    return np.array([[np.cos(g), np.sin(g), 0.0], [-np.sin(g), np.cos(g), 0.0], [0.0, 0.0, 1.0]])


def _rot(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx @ np.diag([1.0, -1.0, -1.0])


def synthetic(n=12, seed=5):
    """True centres (UTM 33N, ellipsoidal heights), world-from-camera rotations, and OpenSfM shots."""
    rng = np.random.default_rng(seed)
    lat0, lon0, alt0 = REF
    utm = pyproj.Transformer.from_crs(pyproj.CRS("EPSG:32633").to_3d(), "EPSG:4978", always_xy=True)
    geo = pyproj.Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True)
    e0, n0 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True).transform(lon0, lat0)
    x0 = np.array(pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True).transform(lon0, lat0, alt0))
    m0 = _enu_to_ecef(lon0, lat0)
    centres = np.column_stack([e0 + rng.uniform(-400, 400, n), n0 + rng.uniform(-300, 300, n),
                               alt0 + rng.uniform(90, 130, n)])
    rots = np.array([_rot(rng.uniform(-np.pi, np.pi), rng.normal(0, 0.05), rng.normal(0, 0.05)) for _ in range(n)])
    shots = {}
    for i, (c, r) in enumerate(zip(centres, rots)):
        lon, lat = geo.transform(c[0], c[1])
        x = np.array(utm.transform(*c))
        c_topo = m0.T @ (x - x0)
        r_topo = m0.T @ _enu_to_ecef(lon, lat) @ _grid_axes(32633, lon, lat) @ r     # world-from-camera
        r_cw = r_topo.T
        shots[f"IMG_{i:04d}.JPG"] = {"rotation": _axis_angle(r_cw).tolist(), "translation": (-r_cw @ c_topo).tolist(),
                                     "camera": "v2 test cam 4000 3000 perspective 0.85",
                                     "gps_position": c_topo.tolist(), "gps_dop": 5.0}
    return centres, rots, shots


def write_dataset(folder, shots, extra_reconstructions=(), reference=True):
    folder.mkdir(parents=True, exist_ok=True)
    cams = {"v2 test cam 4000 3000 perspective 0.85": CAMERAS["perspective"]}
    recs = [{"cameras": cams, "shots": shots, "points": {}}] + [
        {"cameras": cams, "shots": dict(list(shots.items())[:k]), "points": {}} for k in extra_reconstructions]
    (folder / "reconstruction.json").write_text(json.dumps(recs))
    if reference:
        (folder / "reference_lla.json").write_text(json.dumps(dict(zip(("latitude", "longitude", "altitude"), REF))))
    return folder


@pytest.mark.parametrize("how", ["utm", "named"])
def test_synthetic_round_trip(tmp_path, how):
    centres, rots, shots = synthetic()
    path = write_dataset(tmp_path / "ds", shots, extra_reconstructions=(3, 2))
    block = load_cameras(path) if how == "utm" else load_cameras(path / "reconstruction.json", crs="EPSG:32633")
    assert block.crs == "EPSG:32633"
    assert any(("UTM zone" if how == "utm" else "as named") in n for n in block.notes)
    assert any("3 reconstructions" in n and "12 shots" in n and "3, 2 shots" in n for n in block.notes)
    assert block.names == sorted(shots)
    est = block.centres + block.origin
    assert np.max(np.linalg.norm(est - centres, axis=1)) < 1e-6
    assert max(_angle(im.pose.rotation, r) for im, r in zip(block.images, rots)) < 1e-8
    assert block.origin[2] == 0.0 and np.all(block.origin[:2] % 100.0 == 0.0)
    assert block.cameras[1].model == "RADIAL"


def test_dsm_crs_of_the_project(tmp_path):
    """An ODM project's DSM CRS (here coords.txt's zone; --dsm's CRS first) is the working frame."""
    centres, rots, shots = synthetic()
    proj = tmp_path / "proj"
    write_dataset(proj / "opensfm", shots)
    (proj / "odm_georeferencing").mkdir()
    (proj / "odm_georeferencing" / "coords.txt").write_text("WGS84 UTM 34N\n0 0\n")
    block = load_cameras(proj)
    assert block.crs == "EPSG:32634" and any("ODM project's CRS, from odm_georeferencing/coords.txt" in n
                                             for n in block.notes)
    (proj / "odm_georeferencing" / "proj.txt").write_text("+proj=utm +zone=33 +datum=WGS84 +units=m +no_defs")
    assert load_cameras(proj).crs == "EPSG:32633"
    b = load_cameras(proj, dsm_crs="EPSG:32634")
    assert b.crs == "EPSG:32634" and any("the DSM's CRS" in n for n in b.notes)


# --- errors -----------------------------------------------------------------------------------------------
def test_missing_reference_refused(tmp_path):
    _, _, shots = synthetic(4)
    path = write_dataset(tmp_path / "ds", shots, reference=False)
    with pytest.raises(InputError, match="reference_lla.json") as err:
        load_cameras(path)
    assert "topocentric" in str(err.value) and "reconstruction.json" in str(err.value)
    # a topocentric file by name is refused too, GPS or not
    topo = tmp_path / "odm" / "opensfm"
    shutil.copytree(os.path.join(ODM, "opensfm"), topo)
    os.remove(topo / "reference_lla.json")
    with pytest.raises(InputError, match="reference_lla.json"):
        load_cameras(tmp_path / "odm")


def test_local_frame_without_gps(tmp_path):
    _, _, shots = synthetic(4)
    for s in shots.values():
        s.pop("gps_position")
    block = load_cameras(write_dataset(tmp_path / "ds", shots, reference=False))
    assert block.crs is None and np.all(block.origin == 0.0)
    assert any("arbitrary" in n for n in block.notes)


def test_malformed_files_named(tmp_path):
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "reconstruction.json").write_text('[{"cameras": {}, "shots": {')
    with pytest.raises(InputError, match="malformed JSON") as err:
        load_cameras(ds)
    assert err.value.path.endswith("reconstruction.json")
    (ds / "reconstruction.json").write_text('{"hello": 1}')
    with pytest.raises(InputError, match="no shots"):
        read_opensfm(ds / "reconstruction.json")
    _, _, shots = synthetic(3)
    write_dataset(ds, shots)
    (ds / "reference_lla.json").write_text("{latitude: 1")
    with pytest.raises(InputError, match="malformed JSON") as err:
        load_cameras(ds)
    assert err.value.path.endswith("reference_lla.json")
    shots["IMG_0000.JPG"]["camera"] = "nope"
    write_dataset(ds, shots)
    with pytest.raises(InputError, match="unknown camera 'nope'"):
        load_cameras(ds)
    with pytest.raises(InputError, match="nor OpenSfM"):
        load_cameras(tmp_path)
