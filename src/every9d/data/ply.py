"""PLY point clouds (CO3Dv2 pointcloud.ply, uCO3D *point_cloud.ply), read with trimesh.

- `read_ply_points(path)`: the vertices, (N, 3) float64, and their colours, (N, 3) uint8 (None when the
  vertices have no red/green/blue). trimesh (`trimesh.exchange.ply.load_ply`) parses the file: ascii or
  binary (little/big endian), vertex-only clouds and meshes alike (the faces are not used).
- `ply_header_check(path)`: the vertex count from the header alone, reading at most `HEADER_LIMIT` bytes
  (the dataset check calls it for every file); a binary file must have exactly the bytes its header
  declares, as trimesh requires.

Both read the header with `read_header`, which refuses what trimesh would misread (a header line that is
not `element NAME COUNT`, `property TYPE NAME` or `property list TYPE TYPE NAME`). Every failure is one
`InputError` line that names the file and says what was expected.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.errors import BASE, InputError, require

HEADER_LIMIT = 1 << 16  # a header longer than this is not a point cloud's
FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
# PLY scalar types (the specification's and the sized names found in the wild, as trimesh reads them)
SCALARS = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "int64": "i8",
    "uint64": "u8",
    "float16": "f2",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
RGB = ("red", "green", "blue")


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[tuple[str, str | None], ...]  # (name, numpy dtype of a scalar; None: a list)

    def names(self) -> list[str]:
        return [p for p, _ in self.properties]

    def row_bytes(self) -> int | None:
        """Bytes of one binary row (None: a list property makes rows vary)."""
        if any(dt is None for _, dt in self.properties):
            return None
        return sum(np.dtype(dt).itemsize for _, dt in self.properties if dt is not None)


@dataclass(frozen=True)
class PlyHeader:
    format: str
    elements: tuple[PlyElement, ...]
    data_offset: int  # bytes before the data
    file_size: int

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)

    def data_bytes(self) -> int | None:
        """Bytes of the binary data the header declares (None: ascii, or rows of varying length)."""
        if self.format == "ascii":
            return None
        sizes = [e.row_bytes() for e in self.elements]
        if any(s is None for s in sizes):
            return None
        return sum(e.count * s for e, s in zip(self.elements, sizes) if s is not None)


def read_header(path: Path) -> PlyHeader:
    """The header of a PLY file (reads at most `HEADER_LIMIT` bytes). Raises InputError naming the file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(HEADER_LIMIT)
        size = path.stat().st_size
    except FileNotFoundError as exc:
        raise InputError(f"{path}: point cloud file not found") from exc
    except OSError as exc:
        raise InputError(f"{path}: cannot read the point cloud ({exc.strerror or exc})") from exc
    lines = head.split(b"\n")
    if lines[0].strip() != b"ply":
        raise InputError(f"{path}: not a PLY file (expected 'ply' on the first line)")
    end = next((i for i, ln in enumerate(lines) if ln.strip() == b"end_header"), None)
    if end is None:
        raise InputError(f"{path}: not a PLY file (no 'end_header' line in its first {HEADER_LIMIT} bytes)")
    try:
        text = [ln.decode("utf-8").strip() for ln in lines[1:end]]
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: PLY header is not text ({exc})") from exc
    fmt = text[0].split() if text else []
    if len(fmt) != 3 or fmt[0] != "format" or fmt[1] not in FORMATS:
        raise InputError(
            f"{path}: PLY header: expected 'format ascii|binary_little_endian|binary_big_endian 1.0' on the "
            f"second line, got {text[0][:60] if text else ''!r}"
        )
    elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []
    for n, line in enumerate(text[1:], start=3):
        tok = line.split()
        if tok[:1] in (["comment"], ["obj_info"]):
            continue
        bad = f"{path}: PLY header line {n} {line[:60]!r}"
        if tok[:1] == ["element"]:
            if len(tok) != 3 or not tok[2].isdigit():
                raise InputError(f"{bad}: expected 'element NAME COUNT'")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[:1] == ["property"]:
            if not elements:
                raise InputError(f"{bad}: a property before any element")
            if len(tok) == 3 and tok[1] in SCALARS:
                elements[-1][2].append((tok[2], SCALARS[tok[1]]))
            elif len(tok) == 5 and tok[1] == "list" and tok[2] in SCALARS and tok[3] in SCALARS:
                elements[-1][2].append((tok[4], None))
            else:
                raise InputError(f"{bad}: expected 'property TYPE NAME' or 'property list TYPE TYPE NAME'")
        else:
            raise InputError(f"{bad}: expected comment, element or property")
    offset = min(sum(len(ln) + 1 for ln in lines[: end + 1]), len(head))  # past end_header's newline
    return PlyHeader(
        fmt[1], tuple(PlyElement(name, count, tuple(props)) for name, count, props in elements), offset, size
    )


def _vertex_element(path: Path, header: PlyHeader) -> PlyElement:
    vertex = header.element("vertex")
    if vertex is None:
        raise InputError(f"{path}: PLY has no vertex element")
    missing = [a for a in "xyz" if a not in vertex.names()]
    if missing:
        raise InputError(f"{path}: PLY vertices have no {missing[0]!r} property (expected x, y and z)")
    return vertex


def _check_length(path: Path, header: PlyHeader, vertex: PlyElement) -> None:
    need = header.data_bytes()
    if need is None:
        return
    have = header.file_size - header.data_offset
    if have < need:
        raise InputError(
            f"{path}: PLY is truncated ({vertex.count} vertices declared, file has "
            f"{header.file_size} of {header.data_offset + need} bytes)"
        )
    if have > need:
        raise InputError(
            f"{path}: PLY has {have - need} bytes after the data its header declares "
            f"(expected {header.data_offset + need} bytes)"
        )


def ply_header_check(path: Path) -> int:
    """The vertex count of a PLY file from its header alone (no vertex data read); a binary file without
    list properties must be exactly as long as its header declares. Raises InputError naming the file."""
    path = Path(path)
    header = read_header(path)
    vertex = _vertex_element(path, header)
    _check_length(path, header, vertex)
    return vertex.count


def _columns(path: Path, kwargs: dict, key: str, count: int) -> np.ndarray:
    """The first three columns of trimesh's kwargs[key], checked to be `count` numeric rows (trimesh
    returns fewer rows for a truncated ascii file, and object arrays for short or unreadable rows)."""
    arr = np.asarray(kwargs.get(key))
    if arr.dtype.kind not in "biuf" or arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(f"{path}: PLY vertex rows are short or not numbers (truncated?)")
    if len(arr) != count:
        raise InputError(f"{path}: PLY is truncated ({count} vertices declared, {len(arr)} read)")
    return arr[:, :3]


def read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices of a PLY file: points (N, 3) float64 and colours (N, 3) uint8 (None without
    red/green/blue; float colours in [0, 1] are scaled to 0..255). Raises InputError naming the file."""
    path = Path(path)
    header = read_header(path)
    vertex = _vertex_element(path, header)
    _check_length(path, header, vertex)
    has_rgb = all(c in vertex.names() for c in RGB)
    if vertex.count == 0:
        return np.zeros((0, 3)), (np.zeros((0, 3), np.uint8) if has_rgb else None)
    load_ply = require("trimesh.exchange.ply", BASE, "Reading PLY point clouds").load_ply
    try:
        with open(path, "rb") as f:
            # fix_texture=False: vertices stay as the file has them (a textured mesh's are not split)
            kwargs = load_ply(f, fix_texture=False, skip_materials=True)
    except OSError as exc:
        raise InputError(f"{path}: cannot read the point cloud ({exc.strerror or exc})") from exc
    except Exception as exc:  # trimesh raises ValueError, KeyError, IndexError, ... on a malformed file
        raise InputError(f"{path}: cannot parse PLY ({type(exc).__name__}: {exc})") from exc
    points = _columns(path, kwargs, "vertices", vertex.count).astype(np.float64)
    colors = None
    if has_rgb:  # trimesh's vertex_colors: red, green, blue (then alpha, if any) in the file's type
        rgb = _columns(path, kwargs, "vertex_colors", vertex.count)
        if rgb.dtype.kind == "f" and rgb.max(initial=0) <= 1.0:
            rgb = rgb * 255.0
        colors = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    return points, colors
