"""Real point clouds, camera models and ASCII grids written by other software (issue 10).

The files in tests/data/real/{las,ply,colmap,asciigrid}/ come from laspy, PDAL, trimesh, a COLMAP
run kept in a nerfstudio fork, GDAL and Landlab (each folder's README names the repository, the
commit and the path). Every file is read with Bathywarp's own reader and compared with a reader
that shares none of its code:

- LAS/LAZ: ``references.iter_cloud`` / ``references.las_crs`` against ``laspy.read`` (the point
  count, the scaled xyz, also rebuilt here from the raw integers, the header's scale and offset)
  and the CRS against laspy's ``header.parse_crs()`` (pyproj);
- PLY: ``io_pointcloud.read_ply`` against a PLY parser written below from the header (ascii and
  both binary byte orders, list properties, elements before and after the vertices);
- COLMAP: ``io_colmap.read_colmap`` / ``loaders.load_cameras`` against ``pycolmap.Reconstruction``
  and against the binary files parsed below with ``struct`` (COLMAP's documented layout); the
  poses and the camera also by reprojecting the model's own 3D points onto their observations;
- ESRI ASCII grids: ``io_asciigrid.read_ascii_grid`` / ``loaders.load_dsm`` against the header
  and ``numpy.loadtxt`` of the values, the ``.prj`` against pyproj.

A file our reader refuses is listed with the words of the refusal; the independent reader is
asked the same question (a refusal must be right, and one line naming the file).
"""
import os
import re
import shutil
import struct

import numpy as np
import pytest

pyproj = pytest.importorskip("pyproj")
laspy = pytest.importorskip("laspy")
pycolmap = pytest.importorskip("pycolmap")

from bathywarp.core.camera import project  # noqa: E402
from bathywarp.core.errors import InputError  # noqa: E402
from bathywarp.core.io_asciigrid import read_ascii_grid  # noqa: E402
from bathywarp.core.io_colmap import read_colmap  # noqa: E402
from bathywarp.core.io_pointcloud import read_ply  # noqa: E402
from bathywarp.core.loaders import load_cameras, load_dsm  # noqa: E402
from bathywarp.core.references import iter_cloud, las_crs  # noqa: E402

REAL = os.path.join(os.path.dirname(__file__), "data", "real")
LAS_DIR, PLY_DIR = os.path.join(REAL, "las"), os.path.join(REAL, "ply")
COLMAP_DIR, ASC_DIR = os.path.join(REAL, "colmap"), os.path.join(REAL, "asciigrid")


def _files(folder, *suffixes):
    return sorted(f for f in os.listdir(folder) if f.lower().endswith(suffixes))


def _one_line_naming(exc, path):
    """A refusal is one line and names the file."""
    assert isinstance(exc, InputError)
    assert "\n" not in str(exc), str(exc)
    assert os.path.basename(exc.path) == os.path.basename(path)


# --- LAS / LAZ ------------------------------------------------------------------------------------------
#: name -> (LAS version, point format, points, the CRS we give: "EPSG:n", None, or "wkt" (no EPSG code)).
LAS = {
    "simple.las": ("1.2", 3, 1065, None),
    "simple.laz": ("1.2", 3, 1065, None),
    "simple1_1.las": ("1.1", 1, 1065, None),
    "simple1_3.las": ("1.3", 4, 999, None),                      # a GeoTIFF key directory naming no CRS
    "test1_4.las": ("1.4", 6, 1000, "wkt"),                      # WKT VLR: NAD83(HARN) / New Mexico Central (ftUS)
    "1_4_w_evlr.laz": ("1.4", 6, 1000, "wkt"),                   # the same points, LAZ with an EVLR
    "autzen_geo_proj.las": ("1.2", 1, 106, "EPSG:2994"),         # GeoTIFF VLRs, Oregon GIC Lambert (ft)
    "extra.laz": ("1.4", 3, 1065, None),                         # extra bytes
    "simple.copc.laz": ("1.4", 7, 1065, "wkt"),                  # COPC, compound CRS (NAVD88 height ftUS)
    "unregistered_extra_bytes.las": ("1.4", 6, 4, None),
    "permutations_1.0_0.las": ("1.0", 0, 1, "EPSG:26915"),
    "permutations_1.2_2.las": ("1.2", 2, 1, "EPSG:26915"),
    "epsg_4326.las": ("1.2", 0, 5380, "EPSG:4326"),              # geographic, scale 1e-7
    "test_epsg_4326.las": ("1.2", 3, 10, "EPSG:4326"),           # GeoTIFF and WKT VLRs both
    "warsaw_small.las": ("1.2", 3, 3000, None),                  # a WKT VLR holding an empty string
    "1.2-empty-geotiff-vlrs.las": ("1.2", 1, 43, None),          # GeoTIFF VLRs with no CRS in them
}
#: name -> words of our refusal.
LAS_REFUSED = {
    "no-points.las": "has no points (point count 0)",
    # LASzip 1.2r0's variable-size chunks without a chunk table: lazrs panics (laspy too, below)
    "simple-laszip-compressor-version-1.2r0.laz": "cannot be decompressed by lazrs",
}


def test_every_las_file_is_listed():
    assert set(_files(LAS_DIR, ".las", ".laz")) == set(LAS) | set(LAS_REFUSED)


@pytest.mark.parametrize("name", sorted(LAS))
def test_las_points_equal_laspy(name):
    path = os.path.join(LAS_DIR, name)
    version, fmt, count, _ = LAS[name]
    chunks = list(iter_cloud(path, chunk=400))
    ours = np.concatenate(chunks)
    las = laspy.read(path)
    assert (f"{las.header.version.major}.{las.header.version.minor}", las.header.point_format.id) == (version, fmt)
    assert len(ours) == len(las.points) == las.header.point_count == count
    assert len(chunks) == -(-count // 400)
    np.testing.assert_array_equal(ours, np.column_stack([las.x, las.y, las.z]))
    # the same from the stored integers and the header's scale and offset
    raw = np.column_stack([np.asarray(las.X), np.asarray(las.Y), np.asarray(las.Z)]).astype(np.float64)
    np.testing.assert_allclose(ours, raw * las.header.scales + las.header.offsets, rtol=1e-15, atol=1e-9)
    origin = np.array([100.0, 200.0, 3.0])
    np.testing.assert_array_equal(np.concatenate(list(iter_cloud(path, origin=origin))), ours - origin)


@pytest.mark.parametrize("name", sorted(LAS))
def test_las_crs_equal_laspy(name):
    path = os.path.join(LAS_DIR, name)
    expected = LAS[name][3]
    ours = las_crs(path)
    with laspy.open(path) as reader:
        if name == "warsaw_small.las":   # laspy refuses the empty WKT; there is no CRS to take
            with pytest.raises(pyproj.exceptions.CRSError):
                reader.header.parse_crs()
            theirs = None
        else:
            theirs = reader.header.parse_crs()
    if expected is None:
        assert ours is None and theirs is None
        return
    assert theirs is not None and pyproj.CRS(ours) == theirs
    if expected == "wkt":
        assert not ours.startswith("EPSG:") and theirs.to_epsg(min_confidence=70) is None
    else:
        assert ours == expected == f"EPSG:{theirs.to_epsg()}"


@pytest.mark.parametrize("name", ["epsg_4326.las", "test_epsg_4326.las"])
def test_las_reprojected_equal_pyproj(name):
    """A geographic LAS asked for in UTM: our chunks against pyproj's own transformation of laspy's xyz."""
    path = os.path.join(LAS_DIR, name)
    las = laspy.read(path)
    lon = float(np.median(las.x))
    zone = int((lon + 180) // 6) + 1
    target = f"EPSG:{32600 + zone if np.median(las.y) >= 0 else 32700 + zone}"
    ours = np.concatenate(list(iter_cloud(path, chunk=1000, crs=target)))
    e, n = pyproj.Transformer.from_crs("EPSG:4326", target, always_xy=True).transform(np.asarray(las.x),
                                                                                     np.asarray(las.y))
    np.testing.assert_allclose(ours[:, 0], e, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours[:, 1], n, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours[:, 2], np.asarray(las.z), rtol=0, atol=1e-9)
    # asked for its own CRS: not transformed at all
    np.testing.assert_array_equal(np.concatenate(list(iter_cloud(path, crs="EPSG:4326"))),
                                  np.column_stack([las.x, las.y, las.z]))


@pytest.mark.parametrize("name", sorted(LAS_REFUSED))
def test_las_refused_in_one_line(name):
    path = os.path.join(LAS_DIR, name)
    with pytest.raises(InputError, match=re.escape(LAS_REFUSED[name])) as info:
        list(iter_cloud(path))
    _one_line_naming(info.value, path)
    if name == "no-points.las":
        assert len(laspy.read(path).points) == 0
    else:   # laspy (with lazrs, its only LAZ backend here) cannot decompress it either
        with pytest.raises(BaseException, match="chunk table"):
            laspy.read(path)


# --- PLY ------------------------------------------------------------------------------------------------
_PLY_NUMPY = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def parse_ply(path):
    """{element: {property: values}} of a PLY file, written from the format's description (Turk 1994)."""
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.index(b"end_header") + len(b"end_header")
    end = data.index(b"\n", end) + 1
    fmt, elements = None, []
    for line in data[:end].decode("ascii").splitlines():
        w = line.split()
        if w and w[0] == "format":
            fmt = w[1]
        elif w and w[0] == "element":
            elements.append((w[1], int(w[2]), []))
        elif w and w[0] == "property":
            elements[-1][2].append(("list", w[2], w[3], w[4]) if w[1] == "list" else ("scalar", w[1], w[2]))
    out = {}
    if fmt == "ascii":
        tokens, k = data[end:].split(), 0
        for name, count, props in elements:
            cols = {p[-1]: [] for p in props}
            for _ in range(count):
                for p in props:
                    if p[0] == "scalar":
                        cols[p[2]].append(float(tokens[k]))
                        k += 1
                    else:
                        n = int(tokens[k])
                        cols[p[3]].append([float(t) for t in tokens[k + 1:k + 1 + n]])
                        k += 1 + n
            out[name] = cols
        return out
    bo = "<" if fmt == "binary_little_endian" else ">"
    pos = end
    for name, count, props in elements:
        if all(p[0] == "scalar" for p in props):
            dt = np.dtype([(p[2], bo + _PLY_NUMPY[p[1]]) for p in props])
            rec = np.frombuffer(data, dtype=dt, count=count, offset=pos)
            pos += count * dt.itemsize
            out[name] = {p[2]: rec[p[2]].astype(np.float64) for p in props}
            continue
        cols = {p[-1]: [] for p in props}
        for _ in range(count):
            for p in props:
                if p[0] == "scalar":
                    t = np.dtype(bo + _PLY_NUMPY[p[1]])
                    cols[p[2]].append(float(np.frombuffer(data, t, 1, pos)[0]))
                    pos += t.itemsize
                else:
                    ct, vt = np.dtype(bo + _PLY_NUMPY[p[1]]), np.dtype(bo + _PLY_NUMPY[p[2]])
                    n = int(np.frombuffer(data, ct, 1, pos)[0])
                    cols[p[3]].append(np.frombuffer(data, vt, n, pos + ct.itemsize).tolist())
                    pos += ct.itemsize + n * vt.itemsize
        out[name] = cols
    assert pos == len(data), f"{path}: {len(data) - pos} bytes after the last element"
    return out


#: name -> (format, vertices, other elements with their counts)
PLY = {
    "simple_text.ply": ("ascii", 3, {}),                                      # PDAL, trailing blanks
    "simple_binary.ply": ("binary_little_endian", 3, {}),                     # CloudCompare
    "issue_2421.ply": ("ascii", 1, {}),                                       # PDAL, float64 x y z
    "mesh.ply": ("ascii", 4, {"face": 2}),                                    # PDAL, faces
    "text_extradim.ply": ("ascii", 1, {"face": 0}),                           # VCGLIB: normals, colours, extra int
    "cube_blender_uv_meshlab.ply": ("binary_little_endian", 24, {"face": 12}),  # VCGLIB, texture coordinates
    "fuze.ply": ("binary_little_endian", 502, {"face": 1000}),                # VCGLIB: colours, faces with lists
    "reference.ply": ("binary_little_endian", 845, {"face": 1610}),           # VCGLIB, RGBA vertices
    "ply_points_bin.ply": ("binary_little_endian", 8, {"face": 0}),           # VCGLIB, normals
    "points_ascii_with_lists.ply": ("ascii", 5, {"point_list": 2}),           # two list properties after
    "multi.ply": ("ascii", 4, {"face": 1}),                                   # Blender 4.3: s t, colours
    "suzanne.ply": ("ascii", 1966, {"face": 500}),                            # Blender 2.83: normals, uv
}
PLY_REFUSED = {
    "no_vertex.ply": "PLY has no vertex element",
    "ply_empty_bin.ply": "PLY has no vertices (element vertex 0): nothing to read",
    "sized_dims.ply": "PLY vertices have no x, y, z properties",      # x, y, j, i: no z
    "unsized_dims.ply": "PLY vertices have no x, y, z properties",    # y, x, i, j: no z
}


def test_every_ply_file_is_listed():
    assert set(_files(PLY_DIR, ".ply")) == set(PLY) | set(PLY_REFUSED)


@pytest.mark.parametrize("name", sorted(PLY))
def test_ply_vertices_equal_an_independent_parse(name):
    path = os.path.join(PLY_DIR, name)
    fmt, count, others = PLY[name]
    with open(path, "rb") as fh:
        assert fh.read(200).split(b"\n")[1].split()[1].decode() == fmt
    ref = parse_ply(path)
    assert {k: len(next(iter(v.values()))) if v else 0 for k, v in ref.items() if k != "vertex"} == others
    xyz = np.column_stack([np.asarray(ref["vertex"][a], dtype=np.float64) for a in "xyz"])
    ours = read_ply(path)
    assert ours.shape == (count, 3) == xyz.shape
    np.testing.assert_array_equal(ours, xyz)
    np.testing.assert_array_equal(np.concatenate(list(iter_cloud(path, chunk=100))), xyz)


def test_ply_float64_coordinates_keep_their_digits():
    ours = read_ply(os.path.join(PLY_DIR, "issue_2421.ply"))
    assert ours[0].tolist() == [1.23457, 12345.6789, 1234567890.12345]


@pytest.mark.parametrize("name", sorted(PLY_REFUSED))
def test_ply_refused_in_one_line(name):
    path = os.path.join(PLY_DIR, name)
    with pytest.raises(InputError, match=re.escape(PLY_REFUSED[name])) as info:
        read_ply(path)
    _one_line_naming(info.value, path)
    with pytest.raises(InputError):
        list(iter_cloud(path))
    ref = parse_ply(path)   # the independent parse agrees that there are no usable vertices
    if name == "no_vertex.ply":
        assert "vertex" not in ref
    elif name == "ply_empty_bin.ply":
        assert all(len(v) == 0 for v in ref["vertex"].values())
    else:
        assert "z" not in ref["vertex"] and {"x", "y"} <= set(ref["vertex"])


# --- COLMAP ---------------------------------------------------------------------------------------------
MODEL = os.path.join(COLMAP_DIR, "nerfstudio_set_1")


def parse_colmap_binary(folder):
    """cameras, images and points3D of a binary COLMAP model (COLMAP's documented layout, little endian)."""
    n_params = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12)}
    with open(os.path.join(folder, "cameras.bin"), "rb") as fh:
        b = fh.read()
    cameras, (n,), off = {}, struct.unpack_from("<Q", b, 0), 8
    for _ in range(n):
        cid, model, w, h = struct.unpack_from("<iiQQ", b, off)
        off += 24
        name, k = n_params[model]
        cameras[cid] = (name, w, h, struct.unpack_from(f"<{k}d", b, off))
        off += 8 * k
    assert off == len(b)
    with open(os.path.join(folder, "images.bin"), "rb") as fh:
        b = fh.read()
    images, (n,), off = {}, struct.unpack_from("<Q", b, 0), 8
    for _ in range(n):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = struct.unpack_from("<I7dI", b, off)
        off += 64
        end = b.index(b"\0", off)
        name, off = b[off:end].decode(), end + 1
        (m,) = struct.unpack_from("<Q", b, off)
        xy = np.array([struct.unpack_from("<dd", b, off + 8 + 24 * j) for j in range(m)]).reshape(-1, 2)
        off += 8 + 24 * m
        images[iid] = (name, cid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), xy)
    assert off == len(b)
    with open(os.path.join(folder, "points3D.bin"), "rb") as fh:
        b = fh.read()
    points, (n,), off = {}, struct.unpack_from("<Q", b, 0), 8
    for _ in range(n):
        pid, x, y, z = struct.unpack_from("<Q3d", b, off)
        off += 8 + 24 + 3 + 8
        (m,) = struct.unpack_from("<Q", b, off)
        track = [struct.unpack_from("<II", b, off + 8 + 8 * j) for j in range(m)]
        off += 8 + 8 * m
        points[pid] = (np.array([x, y, z]), track)
    assert off == len(b)
    return cameras, images, points


def quat_to_matrix(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("loader", [read_colmap, load_cameras])
def test_colmap_model_equal_pycolmap_and_the_binary_files(loader):
    block = loader(MODEL)
    rec = pycolmap.Reconstruction(MODEL)
    cameras, images, _ = parse_colmap_binary(MODEL)
    assert len(block.images) == rec.num_reg_images() == len(images) == 8
    assert sorted(im.name for im in block.images) == sorted(i.name for i in rec.images.values()) \
        == sorted(v[0] for v in images.values())
    assert set(block.cameras) == set(rec.cameras) == set(cameras) == {1}
    for cid, cam in block.cameras.items():
        model, w, h, params = cameras[cid]
        assert (cam.model, cam.width, cam.height) == (model, w, h) == (rec.cameras[cid].model.name,
                                                                       rec.cameras[cid].width, rec.cameras[cid].height)
        np.testing.assert_array_equal(cam.params, params)
        np.testing.assert_array_equal(cam.params, rec.cameras[cid].params)
    by_name = {v[0]: v for v in images.values()}
    by_name_rec = {i.name: i for i in rec.images.values()}
    for im in block.images:
        name, cid, q, t, _ = by_name[im.name]
        assert im.camera_id == cid
        r_cw, t_cw = im.pose.cam_from_world
        np.testing.assert_allclose(r_cw, quat_to_matrix(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(t_cw, t, rtol=0, atol=1e-12)
        m = np.asarray(by_name_rec[im.name].cam_from_world().matrix())
        np.testing.assert_allclose(r_cw, m[:, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(t_cw, m[:, 3], rtol=0, atol=1e-12)
    assert block.crs is None and np.array_equal(block.origin, np.zeros(3))


def test_colmap_points_reproject_onto_their_observations():
    """Our camera and poses put the model's 142 points back where COLMAP observed them."""
    block = read_colmap(MODEL)
    _, images, points = parse_colmap_binary(MODEL)
    names = {iid: v[0] for iid, v in images.items()}
    poses = {im.name: im for im in block.images}
    per_point, n = [], 0
    for xyz, track in points.values():
        err = []
        for iid, idx in track:
            im = poses[names[iid]]
            err.append(np.linalg.norm(project(block.cameras[im.camera_id], im.pose, xyz)[0] - images[iid][4][idx]))
        per_point.append(np.mean(err))
        n += len(err)
        assert max(err) < 4.0
    assert n == 788
    # COLMAP's figure: the mean over the points of each point's mean error over its track
    assert abs(np.mean(per_point) - pycolmap.Reconstruction(MODEL).compute_mean_reprojection_error()) < 1e-9
    assert 0.7 < np.mean(per_point) < 0.72


def test_colmap_unsupported_camera_model_is_refused_naming_it(tmp_path):
    """The real model with its camera's model name changed to one COLMAP has and Bathywarp does not
    (SIMPLE_DIVISION, the same four parameters as SIMPLE_RADIAL), as text: refused naming the model."""
    rec = pycolmap.Reconstruction(MODEL)
    rec.write_text(str(tmp_path))
    cams = tmp_path / "cameras.txt"
    cams.write_text(cams.read_text().replace(" SIMPLE_RADIAL ", " SIMPLE_DIVISION "))
    assert pycolmap.Reconstruction(str(tmp_path)).cameras[1].model.name == "SIMPLE_DIVISION"
    for loader in (read_colmap, load_cameras):
        with pytest.raises(InputError, match="camera model 'SIMPLE_DIVISION' is not supported") as info:
            loader(str(tmp_path))
        assert "\n" not in str(info.value) and info.value.path == str(tmp_path)


def test_colmap_text_copy_reads_the_same(tmp_path):
    pycolmap.Reconstruction(MODEL).write_text(str(tmp_path))
    a, b = read_colmap(MODEL), read_colmap(str(tmp_path))
    assert [im.name for im in a.images] == [im.name for im in b.images]
    for x, y in zip(a.images, b.images):
        np.testing.assert_allclose(x.pose.matrix, y.pose.matrix, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.cameras[1].params, b.cameras[1].params)


# --- ESRI ASCII grids -----------------------------------------------------------------------------------
_KEYS = {"ncols", "nrows", "xllcorner", "yllcorner", "xllcenter", "yllcenter", "cellsize", "nodata_value"}


def parse_ascii_grid(path):
    """(header, values (rows, cols)) read with numpy.loadtxt after the header lines."""
    with open(path, encoding="ascii") as fh:
        lines = fh.read().splitlines()
    header, k = {}, 0
    while k < len(lines) and (not lines[k].split() or lines[k].split()[0].lower() in _KEYS):
        if lines[k].split():
            key, value = lines[k].split()
            header[key.lower()] = float(value)
        k += 1
    values = np.loadtxt(lines[k:], dtype=np.float64, ndmin=1)
    return header, values.reshape(int(header["nrows"]), int(header["ncols"]))


#: name -> (shape, x0 (west edge), y0 (north edge), cell, valid cells)
ASC = {
    "float64.asc": ((5, 5), 440720.0, 3750420.0, 60.0, 1),                 # GDAL: nodata -1.234567890123
    "nodata_float.asc": ((5, 5), 440720.0, 3750420.0, 60.0, 25),          # GDAL: nodata -99999.
    "nodata_nan.asc": ((2, 3), 0.0, 2.0, 1.0, 5),                         # GDAL: NODATA_value nan
    "testserialization.asc": ((1, 1), 0.0, 1.0, 1.0, 1),                  # GDAL: 1 x 1, no nodata
    "4_x_3.asc": ((4, 3), 1.0, 42.0, 10.0, 12),                           # Landlab
    "4_x_3_no_nodata_value.asc": ((4, 3), 1.0, 42.0, 10.0, 12),           # Landlab, no NODATA_value
}
ASC_REFUSED = {
    # 24 NaN cells and no NODATA_value declared for them
    "starting_with_nan.asc": "grid contains NaN or inf and declares no NODATA_value",
    # its .PRJ is ArcInfo's older keyword form, which pyproj cannot read either (below)
    "case_sensitive.ASC": "the .prj beside the grid cannot be read (it is the older ArcInfo form",
}


def test_every_grid_is_listed():
    assert set(_files(ASC_DIR, ".asc")) == set(ASC) | set(ASC_REFUSED)


def _compare(raster, path, expected=None):
    header, values = parse_ascii_grid(path)
    cell = header["cellsize"]
    rows, cols = values.shape
    x0 = header["xllcorner"] if "xllcorner" in header else header["xllcenter"] - cell / 2
    yll = header["yllcorner"] if "yllcorner" in header else header["yllcenter"] - cell / 2
    valid = ~np.isnan(values)
    if "nodata_value" in header and not np.isnan(header["nodata_value"]):
        valid &= values != header["nodata_value"]
    assert raster.data.shape == (rows, cols)
    assert (raster.x0, raster.y0, raster.dx, raster.dy) == (x0, yll + rows * cell, cell, cell)
    np.testing.assert_array_equal(raster.valid, valid)
    np.testing.assert_array_equal(raster.data[valid], values[valid])
    if expected is not None:
        shape, ex0, ey0, ecell, nvalid = expected
        assert (raster.data.shape, raster.x0, raster.y0, raster.dx, int(valid.sum())) == (shape, ex0, ey0, ecell,
                                                                                        nvalid)


@pytest.mark.parametrize("name", sorted(ASC))
def test_ascii_grid_equal_loadtxt(name):
    path = os.path.join(ASC_DIR, name)
    raster = read_ascii_grid(path)
    _compare(raster, path, ASC[name])
    assert raster.crs is None   # none of these has a .prj
    dsm = load_dsm(path)
    np.testing.assert_array_equal(dsm.data, raster.data)
    assert (dsm.x0, dsm.y0, dsm.dx) == (raster.x0, raster.y0, raster.dx)


@pytest.mark.parametrize("name", sorted(ASC_REFUSED))
def test_ascii_grid_refused_in_one_line(name):
    path = os.path.join(ASC_DIR, name)
    with pytest.raises(InputError) as info:
        read_ascii_grid(path)
    assert ASC_REFUSED[name] in str(info.value)
    assert "\n" not in str(info.value)
    if name == "case_sensitive.ASC":   # named: the .PRJ
        assert os.path.basename(info.value.path) == "case_sensitive.PRJ"
        with pytest.raises(pyproj.exceptions.CRSError):
            with open(os.path.join(ASC_DIR, "case_sensitive.PRJ"), encoding="ascii") as fh:
                pyproj.CRS(fh.read())
    else:
        _one_line_naming(info.value, path)
        assert np.isnan(parse_ascii_grid(path)[1]).sum() == 24


def test_ascii_grid_without_its_prj_equal_loadtxt(tmp_path):
    """GDAL's CRLF grid with one value a line and blank lines (Fortran-style E notation), its .PRJ left
    behind: read equal to loadtxt (180 cells, 0 the most common value)."""
    path = str(tmp_path / "case_sensitive.ASC")
    shutil.copy(os.path.join(ASC_DIR, "case_sensitive.ASC"), path)
    raster = read_ascii_grid(path)
    _compare(raster, path, ((12, 15), 100000.0, 650600.0, 50.0, 180))
    assert raster.crs is None and raster.data.max() == 3450.0


def test_ascii_grid_with_dx_dy_is_refused_naming_them(tmp_path):
    """Non-square cells as GDAL's AAIGrid driver writes them (DX / DY instead of cellsize; this one is
    written here, no real file had them): refused naming DX and DY."""
    path = tmp_path / "nonsquare.asc"
    path.write_text("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ndx 2\ndy 1\n1 2\n3 4\n")
    with pytest.raises(InputError, match="DX 2.0 / DY 1.0 headers") as info:
        read_ascii_grid(str(path))
    _one_line_naming(info.value, str(path))
