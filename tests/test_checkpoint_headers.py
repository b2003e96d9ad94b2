"""Check point and GCP files that say what their columns are: headers, layouts, gcp_list.

The OpenDroneMap files in tests/data/real/checkpoints/ are real (see its README); the Emlid,
Metashape and surveying-software examples below are written here after those programs'
exports (column names as they write them, values made up), no licensed public example
having been found.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from bathywarp.core.checkpoints import CheckPoints, read_checkpoints
from bathywarp.core.errors import InputError, SettingsError

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "real", "checkpoints")

# Emlid Flow's "CSV" export of a Reach RS2+ survey (the header as Emlid Flow writes it).
EMLID = (
    "Name,Code,Code description,Easting,Northing,Elevation,Description,Longitude,Latitude,"
    "Ellipsoidal height,Origin,Tilt angle,Easting RMS,Northing RMS,Elevation RMS,Lateral RMS,"
    "Antenna height,Antenna height units,Solution status,Correction type,Averaging start,"
    "Averaging end,Samples,PDOP,GDOP,Base easting,Base northing,Base elevation,Base longitude,"
    "Base latitude,Base ellipsoidal height,Baseline,Mount point,CS name\n"
    "CP1,CP,check point,512345.678,5276543.210,401.234,,9.166012345,47.634512345,449.012,Global,,"
    "0.008,0.009,0.014,0.012,1.800,m,FIX,RTK,2026-05-14 10:00:00.0 UTC+02:00,"
    "2026-05-14 10:00:05.0 UTC+02:00,5,1.2,1.4,,,,,,,,SAPOS_RTK,ETRS89 / UTM zone 32N + DHHN2016 height\n"
    "CP2,,,512360.100,5276550.900,399.870,,9.166203456,47.634580123,447.650,Global,,"
    "0.007,0.008,0.013,0.011,1.800,m,FIX,RTK,2026-05-14 10:02:00.0 UTC+02:00,"
    "2026-05-14 10:02:05.0 UTC+02:00,5,1.2,1.4,,,,,,,,SAPOS_RTK,ETRS89 / UTM zone 32N + DHHN2016 height\n"
)

# Metashape's File > Export > Export Reference, markers, CSV.
METASHAPE = (
    "# CoordinateSystem: ETRS89 / UTM zone 32N (EPSG::25832)\n"
    "#Label,X/Easting,Y/Northing,Z/Altitude,Accuracy_X/Y_(m),Accuracy_Z_(m),Error_(m),"
    "X_error,Y_error,Z_error,X_est,Y_est,Z_est\n"
    "point 1,512345.678,5276543.210,401.234,0.005,0.010,0.021,0.010,-0.012,0.014,512345.688,5276543.198,401.248\n"
    "point 2,512360.100,5276550.900,399.870,0.005,0.010,0.018,-0.008,0.011,-0.011,512360.092,5276550.911,399.859\n"
)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_columns_by_name_in_any_order(tmp_path):
    cp = read_checkpoints(_write(tmp_path, "a.csv", "Point,Northing,Easting,Elevation\nA,5276543.2,512345.6,401.2\n"))
    assert cp.ids == ["A"] and np.allclose(cp.xyz, [[512345.6, 5276543.2, 401.2]])
    assert "x from 'Easting' (column 3)" in cp.notes[0] and "y from 'Northing' (column 2)" in cp.notes[0]
    # case, blanks, units in brackets, extra columns, a Height where no other z is there
    cp = read_checkpoints(_write(tmp_path, "b.csv", " height (m) ,remark, N [m],ID , Easting (m)\n3.5,stake,20,p1,10\n"))
    assert cp.ids == ["p1"] and np.allclose(cp.xyz, [[10, 20, 3.5]])
    assert any("no Z, Elevation, Altitude or H column" in n for n in cp.notes)


def test_emlid_reach_csv_with_code_and_two_heights(tmp_path):
    cp = read_checkpoints(_write(tmp_path, "emlid.csv", EMLID), origin=np.array([512000.0, 5276000.0, 0.0]))
    assert cp.ids == ["CP1", "CP2"]
    assert np.allclose(cp.xyz, [[345.678, 543.210, 401.234], [360.100, 550.900, 399.870]])
    assert "z from 'Elevation' (column 6), not 'Ellipsoidal height' (column 10)" in cp.notes
    assert cp.crs == "ETRS89 / UTM zone 32N + DHHN2016 height"
    # the older ReachView export: no Code, CRLF, a byte order mark
    (tmp_path / "rv.csv").write_bytes(("\ufeffName,Easting,Northing,Elevation,Description,Longitude,Latitude,"
                                       "Ellipsoidal height,CS name\r\nB1,1.5,2.5,3.5,,9.1,47.6,51.5,x\r\n").encode())
    assert np.allclose(read_checkpoints(tmp_path / "rv.csv").xyz, [[1.5, 2.5, 3.5]])


def test_metashape_marker_export(tmp_path):
    cp = read_checkpoints(_write(tmp_path, "markers.txt", METASHAPE))
    assert cp.ids == ["point 1", "point 2"] and np.allclose(cp.xyz[1], [512360.100, 5276550.900, 399.870])
    assert cp.crs == "ETRS89 / UTM zone 32N (EPSG::25832)"
    assert any("x from 'X/Easting' (column 2)" in n for n in cp.notes)
    # a header in a comment that does not fit the rows is a comment (id, x, y, z as before)
    cp = read_checkpoints(_write(tmp_path, "c.csv", "# x, y in metres\nq,1,2,3\n"))
    assert cp.ids == ["q"] and "no header" in cp.notes[0]


def test_layouts_without_a_header(tmp_path):
    rows = "1,5276543.2,512345.6,401.2,stake\n2,5276550.9,512360.1,399.9,nail\n"
    p = _write(tmp_path, "pnezd.csv", rows)
    assert np.allclose(read_checkpoints(p, layout="pnezd").xyz[0], [512345.6, 5276543.2, 401.2])
    assert np.allclose(read_checkpoints(p, layout="penzd").xyz[0], [5276543.2, 512345.6, 401.2])
    cp = read_checkpoints(p)                                   # no layout: id, x, y, z as always
    assert np.allclose(cp.xyz[0], [5276543.2, 512345.6, 401.2]) and cp.notes == ("no header: columns read as id, x, y, z",)
    assert "y = column 2" in read_checkpoints(p, layout="pnezd").notes[0]
    # a header must agree with a layout given; one it cannot read is left to the layout
    h = _write(tmp_path, "h.csv", "Point,Northing,Easting,Z\n" + rows)
    with pytest.raises(InputError, match="line 1: the header gives x in column 3 .'Easting'. but layout penzd"):
        read_checkpoints(h, layout="penzd")
    assert np.allclose(read_checkpoints(h, layout="pnezd").xyz[0], [512345.6, 5276543.2, 401.2])
    q = _write(tmp_path, "q.csv", "P,N,E,Z,D\n" + rows)
    cp = read_checkpoints(q, layout="pnezd")
    assert np.allclose(cp.xyz[0], [512345.6, 5276543.2, 401.2]) and "not used" in cp.notes[0]
    with pytest.raises(SettingsError, match="layout must be one of"):
        read_checkpoints(p, layout="nezp")


def test_separators_and_decimal_commas(tmp_path):
    cp = read_checkpoints(_write(tmp_path, "s.csv", "Name;Easting;Northing;Elevation\nA;1234,56;7890,12;-3,5\n"))
    assert np.allclose(cp.xyz, [[1234.56, 7890.12, -3.5]])
    assert np.allclose(read_checkpoints(_write(tmp_path, "s2.txt", "A;1234,56;7890;1\n")).xyz, [[1234.56, 7890, 1]])
    cp = read_checkpoints(_write(tmp_path, "t.txt", "Label\tY\tX\tZ\tNote\nA\t2\t1\t3\tsome words\n"))
    assert np.allclose(cp.xyz, [[1, 2, 3]])
    cp = read_checkpoints(_write(tmp_path, "w.txt", "  N   E   H  id\n  2.0 1.0 3.0 p1\n"))
    assert cp.ids == ["p1"] and np.allclose(cp.xyz, [[1, 2, 3]])
    assert read_checkpoints(_write(tmp_path, "w2.txt", "p1   1.0  2.0 3.0\n")).ids == ["p1"]


def test_ambiguous_or_missing_columns_are_refused(tmp_path):
    with pytest.raises(InputError, match=r"a\.csv: line 2: columns 'X' \(column 2\) and 'Easting' \(column 5\) all give x"):
        read_checkpoints(_write(tmp_path, "a.csv", "# survey\nid,X,Y,Z,Easting\np,1,2,3,4\n"))
    with pytest.raises(InputError, match=r"line 1: no column gives z .*columns are 'id', 'x', 'y', 'code'"):
        read_checkpoints(_write(tmp_path, "b.csv", "id,x,y,code\np,1,2,c\n"))
    with pytest.raises(InputError, match=r"'Ellipsoidal height' \(column 4\) and 'Height' \(column 5\) all give z"):
        read_checkpoints(_write(tmp_path, "c.csv", "Name,Easting,Northing,Ellipsoidal height,Height\np,1,2,3,4\n"))
    with pytest.raises(InputError, match="no column gives x .*'Longitude', 'Latitude': geographic coordinates"):
        read_checkpoints(_write(tmp_path, "d.csv", "Name,Longitude,Latitude,Elevation\np,9.1,47.6,400\n"))
    with pytest.raises(InputError, match=r"line 3: x, y, z must be numbers"):    # Emlid Studio: no Easting
        read_checkpoints(_write(tmp_path, "e.csv", "Name,Easting,Northing,Elevation\na,1,2,3\nb,,,5\n"))


def test_duplicate_ids_name_both_lines(tmp_path):
    with pytest.raises(InputError, match=r"line 6: duplicate check point id 'a' \(first on line 3\)"):
        read_checkpoints(_write(tmp_path, "dup.csv", "# comment\nName,Easting,Northing,Elevation\na,1,2,3\n\nA,1,2,3\na,4,5,6\n"))


def test_odm_gcp_list_real_file():
    """OpenDroneMap/odm_data_copr gcp_list.txt: tab separated, a proj string, named GCPs."""
    cp = read_checkpoints(os.path.join(DATA, "odm_copr_gcp_list.txt"))
    assert cp.crs == "+proj=utm +zone=11 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"
    assert cp.ids == ["gcp02", "gcp04", "gcp09", "gcp08", "gcp07", "gcp05", "gcp03", "gcp01", "gcp00", "gcp06"]
    assert np.allclose(cp.xyz[0], [235269.88, 3811198.11, 0.0]) and np.allclose(cp.xyz[-1], [235258.91, 3811213.6, 0])
    assert "27 image observations of 10 points, grouped by gcp_name" in cp.notes[1]
    assert cp.notes[0].startswith("CRS '+proj=utm +zone=11")
    local = read_checkpoints(os.path.join(DATA, "odm_copr_gcp_list.txt"), origin=np.array([235000.0, 3811000.0, 0.0]))
    assert np.allclose(local.xyz[0], [269.88, 198.11, 0.0])
    with pytest.raises(SettingsError, match="no layout to choose"):
        read_checkpoints(os.path.join(DATA, "odm_copr_gcp_list.txt"), layout="pnezd")


def test_odm_gcp_list_without_images_real_file():
    """odm_data_copr gcp_list_noimg.txt: the CRS line, then id, x, y, z (here longitude, latitude)."""
    cp = read_checkpoints(os.path.join(DATA, "odm_copr_gcp_list_noimg.txt"))
    assert cp.crs == "EPSG:4326" and len(cp) == 10 and cp.ids[0] == "gcp01"
    assert np.allclose(cp.xyz[0], [-119.879992097, 34.4082988202, 0])


def test_odm_gcp_list_grouped_by_coordinates(tmp_path):
    # written after OpenDroneMap/odm_data_bellus gcp_list.txt (no gcp_name, spaces, a trailing blank)
    p = _write(tmp_path, "gcp_list.txt",
               "WGS84 UTM 17N\n"
               "441024.157 4564001.875 345.169 2648 2147 IMG_1356_RGB.jpg \n"
               "441004.670 4564119.587 351.331 1678 1442 IMG_1346_RGB.jpg\n"
               "441024.157 4564001.875 345.169 1210 988 IMG_1357_RGB.jpg  # second view\n"
               "# a comment line\n")
    cp = read_checkpoints(p)
    assert cp.crs == "WGS84 UTM 17N" and cp.ids == ["line2", "line3"]
    assert np.allclose(cp.xyz, [[441024.157, 4564001.875, 345.169], [441004.670, 4564119.587, 351.331]])
    assert "3 image observations of 2 points, grouped by identical geo_x geo_y geo_z" in cp.notes[1]
    bad = _write(tmp_path, "bad.txt", "EPSG:32632\n1 2 3 10 20 a.jpg g1\n1 2 4 11 21 b.jpg g1\n")
    with pytest.raises(InputError, match=r"line 3: gcp 'g1' at 1 2 4 but at 1 2 3 on line 2"):
        read_checkpoints(bad)
    short = _write(tmp_path, "short.txt", "EPSG:32632\n1 2 3 10 20 a.jpg g1\n1 2 3 10 b.jpg g1\n")
    with pytest.raises(InputError, match=r"line 3: expected geo_x geo_y geo_z im_x im_y image_name"):
        read_checkpoints(short)


def test_api_kept():
    cp = CheckPoints(["a"], np.zeros((1, 3)))
    assert cp.notes == () and cp.crs is None and len(cp) == 1


def test_points_in_another_crs_are_reprojected_onto_the_dsm(tmp_path):
    """gcp points stated in UTM 34N evaluated on a DSM in UTM 33N: reprojected by pyproj, errors ~ 0."""
    import pyproj

    from bathywarp.core.checkpoints import in_crs
    from bathywarp.core.evaluation_report import evaluate_all
    from bathywarp.core.io_geotiff import write_geotiff
    from bathywarp.core.raster import Raster

    x0, y0 = 700_000.0, 4_800_000.0                          # UTM 33N, near the 34N edge
    n = 200
    xs = x0 + (np.arange(n) + 0.5)
    ys = y0 - (np.arange(n) + 0.5)
    gx, gy = np.meshgrid(xs, ys)
    plane = lambda x, y: -3.0 + 0.01 * (x - x0) + 0.02 * (y0 - y)  # noqa: E731
    write_geotiff(Raster(plane(gx, gy), x0, y0, 1.0, 1.0, crs="EPSG:32633"), str(tmp_path / "dsm.tif"))
    rng = np.random.default_rng(3)
    pts = np.column_stack([x0 + rng.uniform(20, 180, 12), y0 - rng.uniform(20, 180, 12)])
    e34, n34 = pyproj.Transformer.from_crs(32633, 32634, always_xy=True).transform(pts[:, 0], pts[:, 1])
    lines = ["EPSG:32634"] + [f"g{k} {e:.4f} {nn:.4f} {plane(*p):.4f}" for k, (e, nn, p) in
                              enumerate(zip(e34, n34, pts))]
    (tmp_path / "gcp_list.txt").write_text("\n".join(lines) + "\n")
    cps = read_checkpoints(tmp_path / "gcp_list.txt")
    assert cps.crs and np.allclose(in_crs(cps, "EPSG:32633").xyz[:, :2], pts, atol=1e-3)
    assert in_crs(cps, "EPSG:32634") is cps and in_crs(cps, None) is cps
    res = evaluate_all([str(tmp_path / "dsm.tif")], None, str(tmp_path / "gcp_list.txt"), None, None, 0.0, None)
    cp = next(iter(res["dsms"].values()))["checkpoints"]
    assert not cp["outside"] and any("reprojected" in note for note in res["notes"])
    assert cp["seabed"]["n"] + cp["land"]["n"] == 12                        # every point found on the DSM
    assert max(cp["seabed"]["rmse"], cp["land"]["rmse"]) < 2e-3              # at the right place
    unprojected = evaluate_all([str(tmp_path / "dsm.tif")], None, None, str(tmp_path / "dsm.tif"), None, 0.0, None)
    assert unprojected["notes"] == []
