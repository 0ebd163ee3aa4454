"""PLY meshes, point clouds and Stanford range grids (rigs/_ply.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rigs import PlyError, RigError, encode_ply, read_mesh, read_ply

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BUNNY = DATA / "stanford-bunny-scans"


def _mesh(seed: int = 0, n: int = 50, m: int = 80):
    rng = np.random.default_rng(seed)
    vertices = rng.normal(scale=0.05, size=(n, 3))  # metres
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    faces = rng.integers(0, n, size=(m, 3))
    return vertices, faces, normals, colors


# ---------------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------------


def test_mesh_round_trip_float32(tmp_path):
    vertices, faces, normals, colors = _mesh()
    path = tmp_path / "mesh.ply"
    path.write_bytes(
        encode_ply(vertices, faces=faces, normals=normals, colors=colors, comment="test mesh")
    )
    data = read_ply(path)
    assert data.vertices.dtype == np.float64 and data.vertices.shape == vertices.shape
    # float32 storage: exactly the float32-rounded values, i.e. within 4 nm at 5 cm.
    np.testing.assert_array_equal(data.vertices, vertices.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(data.vertices, vertices, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(data.normals, normals.astype(np.float32).astype(np.float64))
    assert data.colors.dtype == np.uint8
    np.testing.assert_array_equal(data.colors, colors)
    np.testing.assert_array_equal(data.faces, faces)
    assert data.faces.dtype == np.int64
    assert data.grid_index is None and data.grid_shape is None


def test_mesh_round_trip_double_is_bit_exact(tmp_path):
    vertices, faces, normals, colors = _mesh(seed=1)
    vertices[0] = [np.pi, -1e-300, 123456.789012345678]  # values float32 cannot hold
    path = tmp_path / "mesh64.ply"
    path.write_bytes(encode_ply(vertices, faces=faces, normals=normals, colors=colors, double=True))
    assert b"property double x" in path.read_bytes()[:400]
    data = read_ply(path)
    assert data.vertices.tobytes() == vertices.tobytes()
    assert data.normals.tobytes() == normals.tobytes()
    np.testing.assert_array_equal(data.colors, colors)
    np.testing.assert_array_equal(data.faces, faces)


def test_vertices_only_round_trip(tmp_path):
    vertices, _, _, _ = _mesh(seed=2)
    path = tmp_path / "cloud.ply"
    path.write_bytes(encode_ply(vertices, double=True))
    data = read_ply(path)
    assert data.vertices.tobytes() == vertices.tobytes()
    assert data.faces is None and data.normals is None and data.colors is None


def test_point_cloud_with_range_grid_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    rows, cols = 7, 11
    seen = rng.random(rows * cols) < 0.6
    seen[0] = seen[-1] = False  # holes at both ends of the grid
    n = int(seen.sum())
    grid_index = np.full(rows * cols, -1, dtype=np.int64)
    grid_index[seen] = rng.permutation(n)
    vertices = rng.normal(size=(n, 3))
    path = tmp_path / "scan.ply"
    path.write_bytes(
        encode_ply(
            vertices,
            grid_index=grid_index,
            grid_shape=(rows, cols),
            obj_info={"scanner": "sim"},
            double=True,
        )
    )
    data = read_ply(path)
    assert data.grid_shape == (rows, cols)
    assert data.grid_index.dtype == np.int64
    np.testing.assert_array_equal(data.grid_index, grid_index)
    assert data.vertices.tobytes() == vertices.tobytes()
    assert data.obj_info == {"scanner": "sim", "num_cols": str(cols), "num_rows": str(rows)}
    assert data.faces is None


def test_range_grid_that_is_all_holes_or_all_hits(tmp_path):
    for grid_index in (np.full(12, -1), np.arange(12)):
        n = int((grid_index >= 0).sum())
        path = tmp_path / f"grid{n}.ply"
        vertices = np.arange(3 * n, dtype=np.float64).reshape(n, 3)
        path.write_bytes(encode_ply(vertices, grid_index=grid_index, grid_shape=(3, 4)))
        data = read_ply(path)
        np.testing.assert_array_equal(data.grid_index, grid_index)
        assert data.grid_shape == (3, 4)


def test_ascii_polygons_are_fan_triangulated(tmp_path):
    path = tmp_path / "quad.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 2\n4 0 1 2 3\n3 1 4 2\n",
        encoding="ascii",
    )
    data = read_ply(path)
    np.testing.assert_array_equal(data.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])
    np.testing.assert_array_equal(data.vertices[4], [2, 2, 2])


def test_big_endian_binary_is_read(tmp_path):
    vertices = np.array([[1.5, -2.25, 3.0], [0.125, 0.0, -7.0]])
    header = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\n"
        "property double y\nproperty double z\nend_header\n"
    )
    path = tmp_path / "be.ply"
    path.write_bytes(header.encode() + vertices.astype(">f8").tobytes())
    np.testing.assert_array_equal(read_ply(path).vertices, vertices)


# ---------------------------------------------------------------------------------------------
# The real Stanford bunny
# ---------------------------------------------------------------------------------------------

needs_bunny = pytest.mark.skipif(
    not BUNNY.is_dir(), reason=f"Stanford bunny data not found at {BUNNY}"
)


@needs_bunny
def test_stanford_range_scan_bun000():
    data = read_ply(BUNNY / "data" / "bun000.ply")
    assert data.vertices.shape == (40256, 3)
    assert data.grid_shape == (400, 512)
    assert data.grid_index.shape == (204800,)
    assert data.obj_info["num_cols"] == "512" and data.obj_info["num_rows"] == "400"
    assert data.faces is None
    valid = data.grid_index[data.grid_index >= 0]
    assert np.all(data.grid_index >= -1)
    # Every vertex is seen by exactly one grid cell: the valid cells are a permutation of the
    # vertices (in this file even in increasing order, the scanner's row-major output).
    assert len(valid) == 40256
    np.testing.assert_array_equal(np.sort(valid), np.arange(40256))
    assert np.all(np.diff(valid) > 0)
    # The bunny is about 15 cm across; the scan is in metres.
    extent = data.vertices.max(axis=0) - data.vertices.min(axis=0)
    assert 0.05 < extent.max() < 0.3


@needs_bunny
def test_stanford_reconstruction_bun_zipper():
    data = read_ply(BUNNY / "reconstruction" / "bun_zipper.ply")
    assert data.vertices.shape == (35947, 3)
    assert data.faces.shape == (69451, 3)
    assert data.faces.min() >= 0 and data.faces.max() < 35947
    assert data.grid_index is None and data.normals is None
    # First vertex line of the file: -0.0378297 0.12794 0.00447467 0.850855 0.5
    np.testing.assert_allclose(data.vertices[0], [-0.0378297, 0.12794, 0.00447467], atol=1e-9)
    extent = data.vertices.max(axis=0) - data.vertices.min(axis=0)
    assert 0.1 < extent.max() < 0.2  # metres


# ---------------------------------------------------------------------------------------------
# Broken files
# ---------------------------------------------------------------------------------------------


def _ascii_mesh() -> str:
    return (
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 2 3\n"
    )


def _expect_ply_error(path: Path, *fragments: str) -> PlyError:
    with pytest.raises(PlyError) as info:
        read_ply(path)
    assert isinstance(info.value, RigError)
    assert str(path) in str(info.value)
    for fragment in fragments:
        assert fragment in str(info.value)
    return info.value


def test_truncated_binary_vertices(tmp_path):
    vertices, faces, normals, _ = _mesh()
    raw = encode_ply(vertices, faces=faces, normals=normals)
    path = tmp_path / "cut.ply"
    path.write_bytes(raw[: raw.index(b"end_header") + 11 + 20 * 24])  # 20 of 50 vertices
    _expect_ply_error(path, "truncated", "vertex")


def test_truncated_binary_faces(tmp_path):
    vertices, faces, _, _ = _mesh()
    raw = encode_ply(vertices, faces=faces)
    path = tmp_path / "cut.ply"
    path.write_bytes(raw[:-7])  # the last face loses its last index and a half
    _expect_ply_error(path, "truncated", "face")


def test_truncated_binary_range_grid(tmp_path):
    raw = encode_ply(np.zeros((3, 3)), grid_index=np.array([0, -1, 1, 2]), grid_shape=(2, 2))
    path = tmp_path / "cut.ply"
    path.write_bytes(raw[:-2])
    _expect_ply_error(path, "truncated", "range_grid")


_FACE_WITH_COLOUR = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
    b"property float y\nproperty float z\nelement face 1\n"
    b"property list uchar int vertex_indices\nproperty uchar red\nend_header\n"
    + np.zeros(9, "<f4").tobytes()
    + bytes([3])
    + np.array([0, 1, 2], "<i4").tobytes()
    + bytes([200])
)


def test_binary_face_with_a_scalar_property_is_read(tmp_path):
    path = tmp_path / "coloured.ply"
    path.write_bytes(_FACE_WITH_COLOUR)
    np.testing.assert_array_equal(read_ply(path).faces, [[0, 1, 2]])


def test_truncated_binary_face_with_a_scalar_property(tmp_path):
    path = tmp_path / "cut.ply"
    path.write_bytes(_FACE_WITH_COLOUR[:-1])
    _expect_ply_error(path, "truncated", "face")


def test_truncated_ascii_vertices(tmp_path):
    text = _ascii_mesh()
    path = tmp_path / "cut.ply"
    path.write_text(text[: text.index("0 0 1\n")], encoding="ascii")  # 3 of 4 vertices
    _expect_ply_error(path, "vertex")


def test_truncated_ascii_faces(tmp_path):
    text = _ascii_mesh()
    path = tmp_path / "cut.ply"
    path.write_text(text[: text.index("3 0 1 2\n")], encoding="ascii")  # both faces missing
    _expect_ply_error(path, "truncated", "face")


def test_truncated_ascii_missing_only_the_last_line(tmp_path):
    text = _ascii_mesh()
    path = tmp_path / "cut.ply"
    path.write_text(text[: text.index("3 0 2 3\n")], encoding="ascii")  # last line cut
    _expect_ply_error(path, "face")


def test_ascii_list_shorter_than_its_count(tmp_path):
    path = tmp_path / "grid.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nobj_info num_cols 2\nobj_info num_rows 1\nelement vertex 1\n"
        "property float x\nproperty float y\nproperty float z\nelement range_grid 2\n"
        "property list uchar int vertex_indices\nend_header\n0 0 0\n0\n1\n",
        encoding="ascii",
    )
    _expect_ply_error(path, "range_grid")


def test_not_a_ply_file(tmp_path):
    path = tmp_path / "mesh.ply"
    path.write_text("solid cube\n  facet normal 0 0 1\nendsolid\n", encoding="ascii")
    _expect_ply_error(path, "not a PLY file")


def test_ply_magic_without_end_header(tmp_path):
    path = tmp_path / "mesh.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 1\n", encoding="ascii")
    _expect_ply_error(path, "end_header")


def test_unsupported_format(tmp_path):
    path = tmp_path / "mesh.ply"
    path.write_text("ply\nformat binary_middle_endian 1.0\nend_header\n", encoding="ascii")
    _expect_ply_error(path, "binary_middle_endian")


def test_missing_file(tmp_path):
    _expect_ply_error(tmp_path / "absent.ply", "cannot read")


@pytest.mark.parametrize("bad", [4, -1])
def test_face_index_out_of_range(tmp_path, bad):
    vertices = np.eye(4, 3)
    path = tmp_path / "bad-face.ply"
    path.write_bytes(encode_ply(vertices, faces=np.array([[0, 1, 2], [0, 2, bad]])))
    _expect_ply_error(path, "face indices outside [0, 4)")


def test_face_index_out_of_range_ascii(tmp_path):
    path = tmp_path / "bad-face.ply"
    path.write_text(_ascii_mesh().replace("3 0 2 3\n", "3 0 2 9\n"), encoding="ascii")
    _expect_ply_error(path, "face indices outside [0, 4)")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates(tmp_path, value):
    vertices = np.eye(4, 3)
    vertices[2, 1] = value
    with pytest.raises(PlyError, match="vertices: expected finite coordinates, found 1 of 4"):
        encode_ply(vertices, faces=np.array([[0, 1, 2]]))  # never written ...
    data = bytearray(encode_ply(np.eye(4, 3), faces=np.array([[0, 1, 2]])))
    start = data.index(b"end_header\n") + len(b"end_header\n")
    data[start + 4 * (3 * 2 + 1) : start + 4 * (3 * 2 + 2)] = np.float32(value).tobytes()
    path = tmp_path / "nan.ply"
    path.write_bytes(bytes(data))  # ... but refused when read
    _expect_ply_error(path, "1 vertices have NaN or infinite coordinates")


def test_nan_coordinates_ascii(tmp_path):
    path = tmp_path / "nan.ply"
    path.write_text(_ascii_mesh().replace("1 0 0\n", "nan 0 0\n"), encoding="ascii")
    _expect_ply_error(path, "NaN")


@pytest.mark.parametrize("bad", [3, 7])
def test_range_grid_index_out_of_range(tmp_path, bad):
    raw = encode_ply(np.zeros((3, 3)), grid_index=np.array([0, -1, bad, 2]), grid_shape=(2, 2))
    path = tmp_path / "grid.ply"
    path.write_bytes(raw)
    _expect_ply_error(path, "range_grid")


def test_range_grid_without_its_size(tmp_path):
    raw = encode_ply(np.zeros((2, 3)), grid_index=np.array([0, -1, 1, -1]), grid_shape=(2, 2))
    raw = raw.replace(b"obj_info num_cols 2\n", b"")
    path = tmp_path / "grid.ply"
    path.write_bytes(raw)
    _expect_ply_error(path, "num_rows / num_cols")


def test_range_grid_of_the_wrong_size(tmp_path):
    raw = encode_ply(np.zeros((2, 3)), grid_index=np.array([0, -1, 1, -1]), grid_shape=(2, 2))
    raw = raw.replace(b"obj_info num_cols 2\n", b"obj_info num_cols 3\n")
    path = tmp_path / "grid.ply"
    path.write_bytes(raw)
    _expect_ply_error(path, "4 cells, expected 2 x 3")


def test_no_vertex_element(tmp_path):
    path = tmp_path / "empty.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement point 1\nproperty float x\nend_header\n0\n",
        encoding="ascii",
    )
    _expect_ply_error(path, "'vertex' element")


def test_read_mesh_returns_the_triangles_and_refuses_a_point_cloud(tmp_path):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    mesh_path = tmp_path / "tri.ply"
    mesh_path.write_bytes(encode_ply(vertices, faces=np.array([[0, 1, 2]])))
    got_vertices, got_faces = read_mesh(mesh_path)
    assert got_vertices.dtype == np.float64 and got_faces.dtype == np.int64
    np.testing.assert_array_equal(got_faces, [[0, 1, 2]])
    np.testing.assert_allclose(got_vertices, vertices)
    cloud = tmp_path / "cloud.ply"
    cloud.write_bytes(encode_ply(vertices))
    with pytest.raises(PlyError, match=r"cloud\.ply: expected a mesh, found no faces"):
        read_mesh(cloud)
