"""Coordinate systems (core/crs.py) and georeferenced Metashape XMLs (geocentric chunk/component transforms).

The synthetic blocks are made the way Metashape stores them: true poses in WGS 84 / UTM 33N with
ellipsoidal heights, centres taken to ECEF by pyproj, rotations by the analytic local frame
(east-north-up at the camera's latitude and longitude, turned by the meridian convergence that
PROJ reports), then into a random internal frame by a chunk similarity, written as Metashape
1.x (chunk <transform>) and 2.x (component <transform>, cameras with component_id) would.
"""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pyproj = pytest.importorskip("pyproj")

from bathywarp.core import crs  # noqa: E402
from bathywarp.core.errors import InputError, SettingsError  # noqa: E402
from bathywarp.core.loaders import load_cameras  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "data", "real", "metashape")
_WGS84 = ('GEOGCS["WGS 84",DATUM["World Geodetic System 1984",SPHEROID["WGS 84",6378137,298.257223563,'
          'AUTHORITY["EPSG","7030"]],TOWGS84[0,0,0,0,0,0,0],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,'
          'AUTHORITY["EPSG","8901"]],UNIT["degree",0.01745329251994328,AUTHORITY["EPSG","9102"]],'
          'AUTHORITY["EPSG","4326"]]')
WKT = {
    "wgs84": _WGS84,
    "utm33": ('PROJCS["WGS 84 / UTM zone 33N",' + _WGS84 + ',PROJECTION["Transverse_Mercator",AUTHORITY["EPSG",'
              '"9807"]],PARAMETER["latitude_of_origin",0,AUTHORITY["EPSG","8801"]],PARAMETER["central_meridian",15,'
              'AUTHORITY["EPSG","8802"]],PARAMETER["scale_factor",0.9996,AUTHORITY["EPSG","8805"]],'
              'PARAMETER["false_easting",500000,AUTHORITY["EPSG","8806"]],PARAMETER["false_northing",0,'
              'AUTHORITY["EPSG","8807"]],UNIT["metre",1,AUTHORITY["EPSG","9001"]],AUTHORITY["EPSG","32633"]]'),
    "egm2008": ('COMPD_CS["WGS 84 + EGM2008 height",' + _WGS84 + ',VERT_CS["EGM2008 height",VERT_DATUM["EGM2008 '
                'geoid",2005,AUTHORITY["EPSG","1027"]],UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
                'AUTHORITY["EPSG","3855"]]]'),
    "local": 'LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],UNIT["metre",1]]',
}
SENSOR = """<sensor id="0" label="FC6310 (8.8mm)" type="frame">
        <resolution width="800" height="600"/>
        <calibration type="frame" class="adjusted">
          <resolution width="800" height="600"/>
          <f>702.5</f><cx>3.25</cx><cy>-2.5</cy><k1>-0.01</k1><k2>0.002</k2><p1>1e-4</p1><p2>-2e-4</p2>
        </calibration>
      </sensor>"""


def _rot(yaw, pitch=0.0, roll=0.0):
    """World-from-camera rotation of a camera looking down (Z up), turned by yaw, pitch, roll."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx @ np.diag([1.0, -1.0, -1.0])


def _grid_axes(epsg, lon, lat):
    """M with ENU = M · d for a direction d given in the projected CRS's (E, N, up) at (lon, lat)."""
    g = np.radians(pyproj.Proj(f"EPSG:{epsg}").get_factors(lon, lat).meridian_convergence)
    return np.array([[np.cos(g), np.sin(g), 0.0], [-np.sin(g), np.cos(g), 0.0], [0.0, 0.0, 1.0]])


def _enu_to_ecef(lon, lat):
    lo, la = np.radians(lon), np.radians(lat)
    e = [-np.sin(lo), np.cos(lo), 0.0]
    n = [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)]
    u = [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]
    return np.array([e, n, u]).T


class Truth:
    """A 3 x 4 block at 120 m ellipsoidal height on the Adriatic coast (lon 15.3, lat 43.5), in EPSG:32633."""

    def __init__(self):
        e0, n0 = pyproj.Transformer.from_crs(4326, 32633, always_xy=True).transform(15.3, 43.5)
        rng = np.random.default_rng(11)
        self.centres = np.array([[e0 + 45.0 * j + rng.normal(0, 2), n0 + 60.0 * i + rng.normal(0, 2),
                                  120.0 + rng.normal(0, 3)] for i in range(3) for j in range(4)])
        self.rots = np.array([_rot(rng.uniform(-np.pi, np.pi), rng.normal(0, 0.08), rng.normal(0, 0.05))
                              for _ in range(len(self.centres))])
        self.lonlat = crs.transform_points(self.centres, "EPSG:32633", "EPSG:4979")[:, :2]

    def in_crs(self, epsg):
        """Centres and world-from-camera rotations in another projected CRS (ellipsoidal heights)."""
        c = crs.transform_points(self.centres, "EPSG:32633", f"EPSG:{epsg}")
        r = np.array([_grid_axes(epsg, lo, la).T @ _grid_axes(32633, lo, la) @ rm
                      for (lo, la), rm in zip(self.lonlat, self.rots)])
        return c, r

    def ecef(self):
        c = crs.transform_points(self.centres, "EPSG:32633", crs.ECEF)
        r = np.array([_enu_to_ecef(lo, la) @ _grid_axes(32633, lo, la) @ rm
                      for (lo, la), rm in zip(self.lonlat, self.rots)])
        return c, r


def _fmt(a):
    return " ".join(repr(float(v)) for v in np.ravel(a))


def _similarity(seed, centre):
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q, centre + rng.normal(0, 80.0, 3), float(rng.uniform(0.05, 20.0))


def metashape_xml(path, truth, reference, version=1, seed=5, extra_component=False):
    """Write the truth as Metashape would: camera transforms in a random internal frame."""
    c_ecef, r_ecef = truth.ecef()
    rot, trans, scale = _similarity(seed, c_ecef.mean(axis=0))
    cams = []
    for i, (c, r) in enumerate(zip(c_ecef, r_ecef)):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot.T @ r, rot.T @ (c - trans) / scale
        comp = ' component_id="0"' if version == 2 else ""
        cams.append(f'<camera id="{i}" sensor_id="0"{comp} label="DJI_{i:04d}"><transform>{_fmt(m)}</transform>'
                    f'<reference x="{truth.lonlat[i, 0]!r}" y="{truth.lonlat[i, 1]!r}" z="120" enabled="true"/>'
                    '</camera>')
    cams.append(f'<camera id="{len(cams)}" sensor_id="0" label="DJI_unaligned"/>')
    tr = (f'<transform><rotation locked="false">{_fmt(rot)}</rotation><translation locked="false">{_fmt(trans)}'
          f'</translation><scale locked="false">{scale!r}</scale></transform>')
    region = '<region><center>0 0 0</center><size>10 10 10</size><R>1 0 0 0 1 0 0 0 1</R></region>'
    if version == 1:
        body = (f'<cameras next_id="{len(cams)}" next_group_id="0">{"".join(cams)}</cameras>'
                f"<reference>{reference}</reference>{tr}{region}")
        head = '<document version="1.4.0">'
    else:
        other = ""
        if extra_component:   # a second, inactive component with its own frame and one camera
            other = ('<component id="1" label="Component 2"><transform><rotation>1 0 0 0 1 0 0 0 1</rotation>'
                     '<translation>0 0 0</translation><scale>1</scale></transform></component>')
            cams.append('<camera id="99" sensor_id="0" component_id="1" label="OTHER_0001"><transform>'
                        '1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</transform></camera>')
        body = (f'<components next_id="{2 if other else 1}" active_id="0"><component id="0" label="Component 1">'
                f'{tr}{region}<partition><camera_ids>{" ".join(map(str, range(len(c_ecef))))}</camera_ids>'
                f'</partition></component>{other}</components>'
                f'<cameras next_id="{len(cams)}" next_group_id="0">{"".join(cams)}</cameras>'
                f"<reference>{reference}</reference>")
        head = '<document version="2.0.0">'
    path.write_text(f'<?xml version="1.0" encoding="UTF-8"?>\n{head}<chunk label="Chunk 1" enabled="true">'
                    f'<sensors next_id="1">{SENSOR}</sensors>{body}</chunk></document>\n')
    return path


def _angle(a, b):
    """Rotation angle (rad) between two rotation matrices, accurate for small angles."""
    d = a.T @ b
    return float(np.linalg.norm(d - d.T) / (2.0 * np.sqrt(2.0)))


def errors(block, centres, rots):
    est_c = np.array([im.pose.centre for im in block.images]) + block.origin
    dc = float(np.max(np.linalg.norm(est_c - centres, axis=1)))
    da = max(_angle(im.pose.rotation, r) for im, r in zip(block.images, rots))
    return dc, da


@pytest.fixture(scope="module")
def truth():
    return Truth()


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("reference", ["wgs84", "utm33"])
def test_georeferenced_metashape_recovers_the_poses(tmp_path, truth, version, reference):
    block = load_cameras(metashape_xml(tmp_path / "cameras.xml", truth, WKT[reference], version))
    assert block.crs == "EPSG:32633"
    assert block.names == [f"DJI_{i:04d}" for i in range(12)]
    assert block.origin[2] == 0.0 and np.all(block.origin[:2] % 100 == 0)
    assert np.all(np.abs(block.centres[:, :2]) < 1000)              # a local frame around the origin
    why = "UTM zone of the chunk's centre" if reference == "wgs84" else "the chunk's CRS"
    assert any(why in n and "heights ellipsoidal" in n for n in block.notes), block.notes
    assert any("1 camera(s) without <transform>" in n for n in block.notes)
    dc, da = errors(block, truth.centres, truth.rots)
    assert dc < 1e-3 and da < 1e-6, (dc, da)


@pytest.mark.parametrize("how", ["user", "dsm"])
def test_working_crs_named_or_from_the_dsm(tmp_path, truth, how):
    """EPSG:32634 (the next zone: 4° of convergence) and the Croatian grid EPSG:3765 (HTRS96/TM)."""
    path = metashape_xml(tmp_path / "cameras.xml", truth, WKT["wgs84"], 2)
    epsg = 32634 if how == "user" else 3765
    block = load_cameras(path, crs=f"EPSG:{epsg}") if how == "user" else load_cameras(path, dsm_crs=f"EPSG:{epsg}")
    assert block.crs == f"EPSG:{epsg}"
    assert any(("as named" if how == "user" else "the DSM's CRS") in n for n in block.notes)
    dc, da = errors(block, *truth.in_crs(epsg))
    assert dc < 1e-3 and da < 1e-6, (dc, da)
    # a geographic DSM is no working frame: the UTM zone is taken
    assert load_cameras(path, dsm_crs="EPSG:4326").crs == "EPSG:32633"


def test_inactive_component_is_skipped(tmp_path, truth):
    block = load_cameras(metashape_xml(tmp_path / "cameras.xml", truth, WKT["wgs84"], 2, extra_component=True))
    assert "OTHER_0001" not in block.names and len(block.images) == 12
    assert any("other than the active one (0)" in n for n in block.notes)


def test_bad_working_crs_is_a_setting_error(tmp_path, truth):
    path = metashape_xml(tmp_path / "cameras.xml", truth, WKT["wgs84"])
    with pytest.raises(SettingsError, match="not projected"):
        load_cameras(path, crs="EPSG:4326")
    with pytest.raises(SettingsError, match="US survey foot"):
        load_cameras(path, crs="EPSG:2249")
    with pytest.raises(SettingsError, match="not a coordinate system"):
        load_cameras(path, crs="EPSG:99999999")


def _has_grid(name):
    try:
        crs.transformer(crs.ECEF, "EPSG:4326+3855")
        return True
    except SettingsError as exc:
        assert name in str(exc)
        return False


def test_geoid_heights_without_the_grid_are_refused(tmp_path, truth):
    path = metashape_xml(tmp_path / "cameras.xml", truth, WKT["egm2008"], 1)
    if _has_grid("us_nga_egm08_25.tif"):          # a machine with the grid: heights as pyproj gives them
        block = load_cameras(path)
        assert block.crs == "EPSG:32633+3855"
        want = crs.transform_points(truth.centres, "EPSG:32633", "EPSG:32633+3855")
        assert np.max(np.abs(block.centres + block.origin - want)) < 1e-3
        return
    with pytest.raises(InputError, match=r"us_nga_egm08_25\.tif.*never downloads") as err:
        load_cameras(path)
    assert str(path) in str(err.value) and "geocentric" in str(err.value)
    # ellipsoidal heights on request: a working CRS without a vertical datum
    dc, da = errors(load_cameras(path, crs="EPSG:32633"), truth.centres, truth.rots)
    assert dc < 1e-3 and da < 1e-6


GRID_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, pyproj, tifffile
    grids, xml, centres = sys.argv[1], sys.argv[2], np.array(json.loads(sys.argv[3]))
    # A small stand-in for us_nga_egm08_25.tif: undulation N = 40 m + 1 m per degree east, 14-16 E, 43-45 N.
    n = 9
    data = (40.0 + np.linspace(0.0, 2.0, n)[None, :] + np.zeros((n, 1))).astype(np.float32)
    keys = [1, 1, 0, 3, 1024, 0, 1, 2, 1025, 0, 1, 2, 2048, 0, 1, 4326]
    meta = ('<GDALMetadata><Item name="TYPE">VERTICAL_OFFSET_GEOGRAPHIC_TO_VERTICAL</Item>'
            '<Item name="UNITTYPE" sample="0" role="unittype">metre</Item></GDALMetadata>')
    tifffile.imwrite(grids + "/us_nga_egm08_25.tif", data, extratags=[
        (33550, "d", 3, (0.25, 0.25, 0.0), True), (33922, "d", 6, (0, 0, 0, 14.0, 45.0, 0), True),
        (34735, "H", len(keys), tuple(keys), True), (42112, "s", 0, meta, True)])
    pyproj.datadir.append_data_dir(grids)
    from bathywarp.core.loaders import load_cameras
    b = load_cameras(xml)
    # PROJ leaves the heights of a 2D CRS unshifted: the source is WGS 84 / UTM 33N with ellipsoidal heights
    src = pyproj.CRS("EPSG:32633").to_3d()
    want = pyproj.Transformer.from_crs(src, "EPSG:32633+3855", always_xy=True).transform(*centres.T)
    print(json.dumps({"crs": b.crs, "notes": b.notes, "centres": (b.centres + b.origin).tolist(),
                      "pyproj": np.array(want).T.tolist(), "network": pyproj.network.is_network_enabled()}))
""")


def test_geoid_heights_with_a_local_grid(tmp_path, truth):
    """With the grid installed locally (a stand-in, in a child process), heights are EGM2008 heights."""
    path = metashape_xml(tmp_path / "cameras.xml", truth, WKT["egm2008"], 2)
    (tmp_path / "grids").mkdir()
    out = subprocess.run([sys.executable, "-c", GRID_SCRIPT, str(tmp_path / "grids"), str(path),
                          json.dumps(truth.centres.tolist())], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["crs"] == "EPSG:32633+3855" and res["network"] is False
    assert any("heights of EGM2008 height" in n for n in res["notes"])
    got, want = np.array(res["centres"]), np.array(res["pyproj"])
    assert np.max(np.abs(got - want)) < 1e-3
    undulation = 40.0 + (truth.lonlat[:, 0] - 14.0)
    assert np.allclose(got[:, 2], truth.centres[:, 2] - undulation, atol=1e-3)
    assert np.allclose(got[:, :2], truth.centres[:, :2], atol=1e-3)


def test_network_stays_off():
    pyproj.network.set_network_enabled(True)
    try:
        crs.transformer(crs.ECEF, "EPSG:32633")
        assert pyproj.network.is_network_enabled() is False
        if not _has_grid("us_nga_egm08_25.tif"):     # only local grids count, even with the network asked for
            pyproj.network.set_network_enabled(True)
            with pytest.raises(SettingsError, match="not installed"):
                crs.transformer(crs.ECEF, "EPSG:4326+3855")
    finally:
        pyproj.network.set_network_enabled(False)
    assert pyproj.network.is_network_enabled() is False


def test_without_pyproj(tmp_path, truth, monkeypatch):
    geo = metashape_xml(tmp_path / "geo.xml", truth, WKT["wgs84"])
    local = tmp_path / "local.xml"
    local.write_text(geo.read_text().replace(WKT["wgs84"], WKT["local"]))
    monkeypatch.setitem(sys.modules, "pyproj", None)
    with pytest.raises(SettingsError, match=r"needs pyproj: pip install pyproj"):
        crs.parse_crs("EPSG:32633")
    assert crs.epsg_of("EPSG:32633") == 32633 and crs.epsg_of("PROJCS[...]") is None and crs.is_local(WKT["local"])
    with pytest.raises(InputError, match=r"needs pyproj: pip install pyproj") as err:
        load_cameras(geo)
    assert str(geo) in str(err.value)
    block = load_cameras(local)                     # a local frame needs no pyproj
    assert block.crs.startswith("LOCAL_CS") and np.all(block.origin == 0)


def test_real_metashape_2_component_transform():
    """A real Metashape 2.0 export (DJI Mavic 3M, California; open-forest-observatory/geograypher, BSD-3-Clause).

    Its calibration has skew b2 and radial k4 that COLMAP's models cannot hold (refused, as any such
    sensor); with those two zeroed the pose is read from the component's geocentric transform, and its
    centre lands on the camera's recorded <reference> position (GNSS lon/lat/height).
    """
    path = os.path.join(DATA, "geograypher_m3m_component.xml")
    with pytest.raises(InputError, match="skew b2"):
        load_cameras(path)


def test_real_metashape_2_pose(tmp_path):
    with open(os.path.join(DATA, "geograypher_m3m_component.xml"), encoding="utf-8") as fh:
        text = fh.read()
    p = tmp_path / "cameras.xml"
    p.write_text(text.replace("<b2>-0.3058334293</b2>", "").replace("<k4>-0.0761413904</k4>", ""))
    block = load_cameras(p)
    assert block.crs == "EPSG:32610"
    assert any("no <reference>" in n for n in block.notes)
    lon, lat, h = crs.transform_points(block.centres[0] + block.origin, block.crs, "EPSG:4979")[0]
    east = (lon - -120.417985477) * 111320.0 * np.cos(np.radians(lat))
    north = (lat - 39.41191747) * 110950.0
    assert np.hypot(east, north) < 0.1 and abs(h - 2420.109) < 0.05, (east, north, h)
    r = block.images[0].pose.rotation
    assert r[2, 2] < -0.9998                             # looking straight down (pitch 0.1 recorded)
    top = -r[:, 1]                                       # the image's top in the working frame
    conv = pyproj.Proj("EPSG:32610").get_factors(lon, lat).meridian_convergence
    heading = (np.degrees(np.arctan2(top[0], top[1])) + conv) % 360.0
    assert abs(heading - 179.9) < 3.0                    # the drone's compass yaw, 179.9


def test_parse_and_name():
    assert crs.epsg_of("EPSG:32633") == 32633 and crs.epsg_of("epsg:4326") == 4326
    assert crs.epsg_of(WKT["utm33"]) == 32633 and crs.epsg_of(WKT["wgs84"]) == 4326   # TOWGS84 kept by Metashape
    assert crs.epsg_of("+proj=utm +zone=33 +datum=WGS84 +units=m +no_defs") == 32633
    assert crs.epsg_of(WKT["local"]) is None and crs.epsg_of(None) is None
    assert crs.crs_string(32633) == crs.crs_string("32633") == "EPSG:32633"
    assert crs.crs_string(WKT["egm2008"]) in ("EPSG:9518", "EPSG:4326+3855")
    assert crs.crs_string("EPSG:32633+3855") == "EPSG:32633+3855"
    assert crs.parse_crs(WKT["local"]).is_engineering
    with pytest.raises(SettingsError, match="not a coordinate system"):
        crs.parse_crs("GEOGCS[\"WGS 84\",DATUM[\"World Geodetic System 1984\"]]")
    assert crs.geocentric_of("EPSG:4326").to_epsg() == 4978
    assert crs.geocentric_of("EPSG:25833").is_geocentric                          # ETRS89's own


@pytest.mark.parametrize("lon,lat,epsg", [(15.3, 43.5, 32633), (-120.4, 39.4, 32610), (5.5, 60.0, 32632),
                                          (20.0, 78.0, 32633), (10.0, 78.0, 32633), (-70.0, -33.0, 32719),
                                          (179.99, 0.0, 32660), (-180.0, 10.0, 32601)])
def test_utm_zone(lon, lat, epsg):
    assert crs.epsg_of(crs.utm_crs(lon, lat)) == epsg


def test_working_crs_order():
    assert crs.epsg_of(crs.working_crs(reference="EPSG:4326", lonlat=(15.3, 43.5))) == 32633
    assert crs.epsg_of(crs.working_crs(reference="EPSG:3765", lonlat=(15.3, 43.5))) == 3765
    assert crs.epsg_of(crs.working_crs(dsm="EPSG:32634", reference="EPSG:3765")) == 32634
    assert crs.epsg_of(crs.working_crs(user="EPSG:25833", dsm="EPSG:32634", reference="EPSG:3765")) == 25833
    assert crs.crs_string(crs.working_crs(reference=WKT["egm2008"], lonlat=(15.3, 43.5))) == "EPSG:32633+3855"
    with pytest.raises(SettingsError, match="no projected CRS"):
        crs.working_crs(reference="EPSG:4326")
    with pytest.raises(SettingsError, match="UTM covers"):
        crs.utm_crs(0.0, 88.0)


def test_transform_points_and_rotations():
    p = crs.transform_points([[15.0, 45.0, 100.0], [15.5, 45.5, 10.0]], "EPSG:4979", crs.ECEF)
    back = crs.transform_points(p, crs.ECEF, "EPSG:4326")                # a 2D geographic CRS: ellipsoidal heights
    assert np.allclose(back, [[15.0, 45.0, 100.0], [15.5, 45.5, 10.0]], atol=1e-9)
    utm = crs.transform_points(p, crs.ECEF, "EPSG:32633")
    assert np.allclose(utm[0], [500000.0, 4982950.4002, 100.0], atol=1e-3)
    q = crs.map_rotations(p, crs.ECEF, "EPSG:32633")
    for (lon, lat), r in zip([(15.0, 45.0), (15.5, 45.5)], q):
        want = _grid_axes(32633, lon, lat).T @ _enu_to_ecef(lon, lat).T
        assert _angle(r, want) < 1e-9
    with pytest.raises(SettingsError, match="could not be transformed"):
        crs.transform_points([[15.0, 45.0, 0.0], [15.0, 95.0, 0.0]], "EPSG:4979", "EPSG:32633")


def test_cli_block_takes_crs_and_the_dsm_geotiffs(tmp_path, truth):
    """The verbs' block: --crs, else the --dsm GeoTIFF's CRS read from its header."""
    import argparse

    from bathywarp.cli.flags import block_from
    from bathywarp.core.io_geotiff import geotiff_crs, write_geotiff
    from bathywarp.core.raster import Raster

    path = str(metashape_xml(tmp_path / "cameras.xml", truth, WKT["wgs84"], 2))
    dsm = str(tmp_path / "dsm.tif")
    write_geotiff(Raster(np.zeros((4, 4)), 0.0, 4.0, 1.0, 1.0, crs="EPSG:32634"), dsm)
    assert geotiff_crs(dsm) == "EPSG:32634" and geotiff_crs(str(tmp_path / "cameras.xml")) is None
    ns = lambda **kw: argparse.Namespace(cameras=path, images=None, **kw)  # noqa: E731
    assert block_from(ns(crs=None, dsm=dsm)).crs == "EPSG:32634"
    assert block_from(ns(crs="EPSG:3765", dsm=dsm)).crs == "EPSG:3765"
    assert block_from(ns(crs=None, dsm=None)).crs == "EPSG:32633"


def test_ecef_heights_and_distances_against_pyproj(tmp_path, truth):
    """Issue 10's targets: centres in the working frame have pyproj's ECEF->geodetic heights to 1 cm, and
    distances between cameras equal the ECEF distances times the projection's scale factor."""
    block = load_cameras(metashape_xml(tmp_path / "cameras.xml", truth, WKT["wgs84"], 2))
    names = [f"DJI_{i:04d}" for i in range(12)]
    got = np.array([block.image(n).pose.centre for n in names]) + block.origin
    ecef, _ = truth.ecef()
    geodetic = pyproj.Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True).transform(*ecef.T)
    assert np.max(np.abs(got[:, 2] - np.asarray(geodetic[2]))) < 0.01          # heights: ellipsoidal, to 1 cm
    k = np.array([pyproj.Proj("EPSG:32633").get_factors(lo, la).meridional_scale for lo, la in truth.lonlat])
    for i in range(12):
        for j in range(i + 1, 12):
            d_ecef = np.linalg.norm(ecef[i] - ecef[j])
            dz = got[i, 2] - got[j, 2]
            horizontal = np.hypot(*(got[i, :2] - got[j, :2]))
            # grid distance = scale factor x the distance on the ellipsoid: the cameras' horizontal distance
            # reduced from their height h to the ellipsoid by R / (R + h); heights are not scaled
            h = 0.5 * (got[i, 2] + got[j, 2])
            on_ellipsoid = np.sqrt(max(d_ecef ** 2 - dz ** 2, 0.0)) * 6_371_000.0 / (6_371_000.0 + h)
            assert horizontal == pytest.approx(on_ellipsoid * 0.5 * (k[i] + k[j]), rel=2e-6), (i, j)


def test_colmap_model_reprojected_into_the_dsms_crs(tmp_path):
    """A COLMAP model in UTM 33N taken into UTM 34N (about 3 degrees of convergence here): ground points
    reprojected by pyproj land on the same pixels to the maps' scale difference."""
    from bathywarp.core.camera import Camera, Pose, project
    from bathywarp.core.block import Block, BlockImage
    from bathywarp.core.io_colmap import write_colmap

    e0, n0 = 700_000.0, 4_800_000.0
    cam = Camera("PINHOLE", 1000, 750, np.array([800.0, 800.0, 500.0, 375.0]))
    rng = np.random.default_rng(4)
    images = [BlockImage(f"IMG_{k}.png", 1, Pose(_rot(rng.uniform(-np.pi, np.pi), rng.normal(0, 0.05),
                                                     rng.normal(0, 0.05)),
                                                np.array([40.0 * k, 10.0 * (k % 2), 60.0])))
              for k in range(4)]
    block = Block({1: cam}, images, np.array([e0, n0, 0.0]), "EPSG:32633")
    write_colmap(block, str(tmp_path / "m"))
    moved = load_cameras(str(tmp_path / "m"), dsm_crs="EPSG:32634")
    assert moved.crs == "EPSG:32634" and any("reprojected" in n for n in moved.notes)
    assert load_cameras(str(tmp_path / "m"), dsm_crs="EPSG:4326").crs == "EPSG:32633"    # geographic: kept
    assert load_cameras(str(tmp_path / "m"), dsm_crs="EPSG:32633").origin.tolist() == [e0, n0, 0.0]
    ground = np.column_stack([rng.uniform(-40, 160, 400), rng.uniform(-50, 60, 400), rng.uniform(-5, 2, 400)])
    there = crs.transform_points(ground + block.origin, "EPSG:32633", "EPSG:32634") - moved.origin
    worst = 0.0
    for a, b in zip(block.images, moved.images):
        pa, pb = project(cam, a.pose, ground), project(cam, b.pose, there)
        inside = (pa[:, 0] > 0) & (pa[:, 0] < 1000) & (pa[:, 1] > 0) & (pa[:, 1] < 750)
        worst = max(worst, float(np.max(np.linalg.norm(pa[inside] - pb[inside], axis=1))))
    k33 = pyproj.Proj("EPSG:32633").get_factors(*crs.transform_points(block.origin, "EPSG:32633", "EPSG:4979")[0, :2])
    k34 = pyproj.Proj("EPSG:32634").get_factors(*crs.transform_points(block.origin, "EPSG:32633", "EPSG:4979")[0, :2])
    ratio = abs(k34.meridional_scale / k33.meridional_scale - 1.0)
    # the maps' scales differ by `ratio` horizontally, not vertically: a ray tilted by up to ~40 degrees
    # over up to 65 m of height sees that as at most ratio x 65 m x 800 px / 60 m
    print(f"reprojected 33N -> 34N: worst pixel change {worst:.4f} px, scale ratio {ratio:.2e}")
    assert worst < max(0.05, 2.0 * ratio * 65.0 * 800.0 / 60.0), (worst, ratio)
