"""The PLY reader (every9d.data.ply, on trimesh) against files written by hand with struct and by
independent writers (the test fixtures, the synthetic world's mesh writer, trimesh's exporter): the
values come back exactly, colours as uint8; a broken file is one InputError line naming it."""

from __future__ import annotations

import struct

import dataset_fixtures as fx
import numpy as np
import pytest

from every9d.data import ply
from every9d.data.ply import HEADER_LIMIT, ply_header_check, read_ply_points
from every9d.data.synthetic.world import write_ply as write_mesh_ply
from every9d.errors import InputError

RNG = np.random.default_rng(7)
PTS = RNG.normal(size=(11, 3))
COLS = RNG.integers(0, 256, (11, 3))


def _header(fmt: str, n: int, props: list[str], extra: str = "") -> bytes:
    lines = ["ply", f"format {fmt} 1.0", "comment written by hand", f"element vertex {n}"]
    lines += [f"property {p}" for p in props]
    return ("\n".join(lines) + "\n" + extra + "end_header\n").encode("ascii")


def _one_line_error(exc_info, path) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return msg


@pytest.mark.parametrize("binary", [True, False])
def test_float_points_and_uchar_colours_come_back(tmp_path, binary):
    path = tmp_path / "p.ply"
    fx.write_ply(path, PTS.astype(np.float32), COLS, binary=binary)
    P, C = read_ply_points(path)
    assert P.dtype == np.float64 and P.shape == (11, 3) and C.dtype == np.uint8 and C.shape == (11, 3)
    np.testing.assert_allclose(P, PTS.astype(np.float32), rtol=1e-6)
    np.testing.assert_array_equal(C, COLS)
    assert ply_header_check(path) == 11


def test_big_endian_doubles_without_colours_are_exact(tmp_path):
    path = tmp_path / "be.ply"
    body = b"".join(struct.pack(">ddd", *p) for p in PTS)
    path.write_bytes(_header("binary_big_endian", len(PTS), ["double x", "double y", "double z"]) + body)
    P, C = read_ply_points(path)
    np.testing.assert_array_equal(P, PTS)
    assert C is None


def test_extra_properties_and_alpha_are_skipped_in_any_order(tmp_path):
    path = tmp_path / "x.ply"
    props = ["uchar alpha", "float nx", "double z", "uchar blue", "double x", "uchar green", "double y", "uchar red"]
    body = b"".join(struct.pack("<BfdBdBdB", 9, 0.5, p[2], c[2], p[0], c[1], p[1], c[0]) for p, c in zip(PTS, COLS))
    path.write_bytes(_header("binary_little_endian", len(PTS), props) + body)
    P, C = read_ply_points(path)
    np.testing.assert_array_equal(P, PTS)
    np.testing.assert_array_equal(C, COLS)


def test_float_colours_in_0_1_become_uint8(tmp_path):
    path = tmp_path / "fc.ply"
    props = ["float x", "float y", "float z", "float red", "float green", "float blue"]
    rows = "".join("%.9g %.9g %.9g %.9g %.9g %.9g\n" % (*p, *(c / 255.0)) for p, c in zip(PTS, COLS))
    path.write_bytes(_header("ascii", len(PTS), props) + rows.encode())
    _, C = read_ply_points(path)
    np.testing.assert_array_equal(C, COLS)


def test_a_mesh_gives_its_vertices(tmp_path):
    """The synthetic world's object.ply: float64 vertices, then a face list with a per-face int."""
    path = tmp_path / "mesh.ply"
    faces = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7], [8, 9, 10]])
    write_mesh_ply(path, PTS, faces, face_material=np.arange(4))
    P, C = read_ply_points(path)
    np.testing.assert_array_equal(P, PTS)
    assert C is None
    assert ply_header_check(path) == 11  # a list property: no length check, the count still comes back


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_trimesh_exports_of_a_cloud_and_a_mesh(tmp_path, encoding):
    import trimesh

    rgba = np.column_stack([COLS, np.full(len(COLS), 200)]).astype(np.uint8)
    cloud = trimesh.PointCloud(PTS, colors=rgba)
    (tmp_path / "cloud.ply").write_bytes(cloud.export(file_type="ply", encoding=encoding))
    P, C = read_ply_points(tmp_path / "cloud.ply")
    np.testing.assert_allclose(P, PTS, rtol=1e-6, atol=1e-7)  # trimesh writes float32 / 8 decimals
    np.testing.assert_array_equal(C, COLS)
    mesh = trimesh.Trimesh(PTS[:4], [[0, 1, 2], [0, 2, 3]], process=False)
    (tmp_path / "mesh.ply").write_bytes(mesh.export(file_type="ply", encoding=encoding))
    P, _ = read_ply_points(tmp_path / "mesh.ply")
    np.testing.assert_allclose(P, PTS[:4], rtol=1e-6, atol=1e-7)  # trimesh writes float32 / 8 decimals


def test_no_vertices_declared_gives_empty_arrays(tmp_path):
    path = tmp_path / "empty.ply"
    path.write_bytes(
        _header("binary_little_endian", 0, ["float x", "float y", "float z", "uchar red", "uchar green", "uchar blue"])
    )
    P, C = read_ply_points(path)
    assert P.shape == (0, 3) and C is not None and C.shape == (0, 3) and C.dtype == np.uint8
    assert ply_header_check(path) == 0


# ascii: at least the last value and its newline go (a cut inside the last number leaves a valid file)
@pytest.mark.parametrize("binary, cut", [(True, 1), (True, 5), (True, 20), (False, 5), (False, 20), (False, 100)])
def test_a_truncated_file_is_one_line_naming_it(tmp_path, binary, cut):
    full = tmp_path / "full.ply"
    fx.write_ply(full, PTS.astype(np.float32), COLS, binary=binary)
    data = full.read_bytes()
    path = tmp_path / "cut.ply"
    path.write_bytes(data[: len(data) - cut])
    with pytest.raises(InputError) as exc:
        read_ply_points(path)
    msg = _one_line_error(exc, path)
    assert "truncated" in msg
    if binary:  # the header says how long the file must be
        with pytest.raises(InputError, match="PLY is truncated"):
            ply_header_check(path)


def test_bytes_after_the_declared_data(tmp_path):
    path = tmp_path / "long.ply"
    fx.write_ply(path, PTS.astype(np.float32), COLS, binary=True)
    path.write_bytes(path.read_bytes() + b"\n")
    for fn in (read_ply_points, ply_header_check):
        with pytest.raises(InputError) as exc:
            fn(path)
        assert "1 bytes after the data its header declares" in _one_line_error(exc, path)


BROKEN = {
    "png.ply": (b"\x89PNG\r\n\x1a\n" + bytes(200), "not a PLY file (expected 'ply' on the first line)"),
    "text.ply": (b"hello\nworld\n", "not a PLY file"),
    "noend.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header' line"),
    "faces.ply": (
        b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n",
        "PLY has no vertex element",
    ),
    "noz.ply": (_header("ascii", 1, ["float x", "float y"]) + b"1 2\n", "PLY vertices have no 'z' property"),
    "type.ply": (_header("ascii", 1, ["float x", "float y", "quad z"]) + b"1 2 3\n", "header line 7"),
    "format.ply": (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "expected 'format ascii|"),
    "blank.ply": (b"ply\nformat ascii 1.0\n\nelement vertex 0\nend_header\n", "expected comment, element or property"),
    "count.ply": (b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", "expected 'element NAME COUNT'"),
    "words.ply": (_header("ascii", 2, ["float x", "float y", "float z"]) + b"1 2 3\nfour five six\n", "cannot parse"),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_file_is_one_line_naming_it(tmp_path, name):
    data, expected = BROKEN[name]
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError) as exc:
        read_ply_points(path)
    assert expected in _one_line_error(exc, path)
    if name != "words.ply":  # everything but the rows shows in the header
        with pytest.raises(InputError) as exc:
            ply_header_check(path)
        assert expected in _one_line_error(exc, path)


def test_a_missing_file(tmp_path):
    for fn in (read_ply_points, ply_header_check):
        with pytest.raises(InputError, match="point cloud file not found"):
            fn(tmp_path / "absent.ply")


def test_the_header_check_reads_only_the_header(tmp_path, monkeypatch):
    """A (sparse) 1 GiB cloud: the check reads one block of at most HEADER_LIMIT bytes."""
    n = (1 << 30) // 15
    path = tmp_path / "big.ply"
    head = _header(
        "binary_little_endian", n, ["float x", "float y", "float z", "uchar red", "uchar green", "uchar blue"]
    )
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(len(head) + 15 * n)
    reads = []
    real_open = open

    class Spy:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def read(self, size=-1):
            reads.append(size)
            return self.f.read(size)

    monkeypatch.setattr(ply, "open", lambda *a, **k: Spy(real_open(*a, **k)), raising=False)
    assert ply_header_check(path) == n
    assert reads == [HEADER_LIMIT]
