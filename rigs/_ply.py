"""PLY meshes, point clouds and range grids (the Stanford layout).

A range scan is stored as its scanner produced it: the valid points as vertices in the
scanner frame, plus a ``range_grid`` element with one entry per grid cell (row-major),
listing the vertex seen by that cell or nothing, and ``obj_info num_cols / num_rows``.
The ten Stanford bunny scans use exactly this layout (in ASCII); we write binary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from ._errors import RigError

__all__ = ["PlyData", "PlyError", "encode_ply", "read_ply"]

_TYPES = {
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
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


class PlyError(RigError):
    """A PLY file that cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class PlyData:
    """Contents of a PLY file.

    Attributes
    ----------
    vertices : (n, 3) float64, metres
    faces : (m, 3) int64 or None
    normals : (n, 3) float64 or None
    colors : (n, 3) uint8 or None
    grid_shape : (rows, cols) or None
        Range-grid size (from ``obj_info num_rows / num_cols``).
    grid_index : (rows * cols,) int64 or None
        Row-major: the vertex seen by each grid cell, ``-1`` where the cell saw nothing.
    obj_info : dict of str to str
        Every ``obj_info KEY VALUE`` header line.
    """

    vertices: np.ndarray
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    grid_index: np.ndarray | None = None
    obj_info: dict[str, str] = field(default_factory=dict)


@dataclass
class _Element:
    name: str
    count: int
    properties: list[tuple[str, str, str | None]]  # (name, dtype, list count dtype)


def _parse_header(raw: bytes, path: str) -> tuple[str, list[_Element], dict, int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (expected 'ply' ... 'end_header')")
    newline = raw.find(b"\n", end)
    body_start = newline + 1 if newline >= 0 else len(raw)
    fmt = None
    elements: list[_Element] = []
    obj_info: dict[str, str] = {}
    for number, line in enumerate(raw[:end].decode("ascii", "replace").splitlines(), 1):
        words = line.split()
        if not words or words[0] in ("ply", "comment"):
            continue
        # A damaged header names its line: what was expected there, and what is there.
        if words[0] == "format":
            if len(words) < 2:
                raise PlyError(
                    f"{path}: header line {number}: expected 'format KIND 1.0', "
                    f"found {line.strip()!r}"
                )
            fmt = words[1]
        elif words[0] == "obj_info" and len(words) >= 2:
            obj_info[words[1]] = " ".join(words[2:])
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PlyError(
                    f"{path}: header line {number}: expected 'element NAME COUNT' with a "
                    f"count >= 0, found {line.strip()!r}"
                )
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise PlyError(
                    f"{path}: header line {number}: expected 'element' before 'property', "
                    f"found {line.strip()!r}"
                )
            if len(words) >= 2 and words[1] == "list":
                if len(words) != 5 or words[2] not in _TYPES or words[3] not in _TYPES:
                    raise PlyError(
                        f"{path}: header line {number}: expected 'property list COUNT_TYPE "
                        f"VALUE_TYPE NAME' with known types, found {line.strip()!r}"
                    )
                elements[-1].properties.append((words[4], _TYPES[words[3]], _TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1].properties.append((words[2], _TYPES[words[1]], None))
            else:
                raise PlyError(
                    f"{path}: header line {number}: expected 'property TYPE NAME' with a "
                    f"known type, found {line.strip()!r}"
                )
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, obj_info, body_start


def _read_binary(body: memoryview, elements: list[_Element], endian: str, path: str) -> dict:
    out: dict[str, dict[str, np.ndarray | list]] = {}
    offset = 0
    for el in elements:
        if all(p[2] is None for p in el.properties):
            dtype = np.dtype([(name, endian + t) for name, t, _ in el.properties])
            size = dtype.itemsize * el.count
            if offset + size > len(body):
                raise PlyError(f"{path}: truncated in element '{el.name}' (file too short)")
            arr = np.frombuffer(body, dtype=dtype, count=el.count, offset=offset)
            out[el.name] = {name: arr[name] for name, _, _ in el.properties}
            offset += size
            continue
        # Elements with lists: read the common fixed-size case (faces of 3) vectorised,
        # else one entry at a time.
        if len(el.properties) == 1:
            name, t, ct = el.properties[0]
            fixed = np.dtype([("n", endian + ct), ("v", endian + t, (3,))])
            if offset + fixed.itemsize * el.count <= len(body):
                arr = np.frombuffer(body, dtype=fixed, count=el.count, offset=offset)
                if np.all(arr["n"] == 3):
                    out[el.name] = {name: arr["v"]}
                    offset += fixed.itemsize * el.count
                    continue
        if len(el.properties) == 1 and endian == "<":
            name, t, ct = el.properties[0]
            if ct == "u1" and t == "i4":
                singles, end = _single_entry_lists(np.frombuffer(body, np.uint8), offset, el.count)
                if end >= 0:  # every entry holds 0 or 1 value: the range-grid case, fast
                    out[el.name] = {name: singles}
                    offset = end
                    continue
                if end == -2:
                    raise PlyError(f"{path}: truncated in element '{el.name}'")
        columns: dict[str, list] = {p[0]: [] for p in el.properties}
        for _ in range(el.count):
            for name, t, ct in el.properties:
                if ct is None:
                    size = np.dtype(t).itemsize
                    if offset + size > len(body):
                        raise PlyError(f"{path}: truncated in element '{el.name}'")
                    columns[name].append(np.frombuffer(body, endian + t, 1, offset)[0])
                    offset += size
                else:
                    csize = np.dtype(ct).itemsize
                    if offset + csize > len(body):
                        raise PlyError(f"{path}: truncated in element '{el.name}'")
                    n = int(np.frombuffer(body, endian + ct, 1, offset)[0])
                    offset += csize
                    size = np.dtype(t).itemsize * n
                    if offset + size > len(body):
                        raise PlyError(f"{path}: truncated in element '{el.name}'")
                    columns[name].append(np.frombuffer(body, endian + t, n, offset))
                    offset += size
        out[el.name] = columns
    return out


@numba.njit(cache=True)
def _single_entry_lists(buffer, offset, count):  # pragma: no cover - compiled
    """Parse ``count`` little-endian (uchar n, int32 * n) lists holding 0 or 1 value.

    Returns the values (-1 for empty lists) and the end offset; the offset is -1 when an
    entry holds more than one value (the caller falls back), -2 when the data ends early.
    """
    values = np.full(count, -1, dtype=np.int64)
    size = buffer.shape[0]
    for k in range(count):
        if offset >= size:
            return values, -2
        n = buffer[offset]
        if n == 0:
            offset += 1
        elif n == 1:
            if offset + 5 > size:
                return values, -2
            v = (
                np.int64(buffer[offset + 1])
                | (np.int64(buffer[offset + 2]) << 8)
                | (np.int64(buffer[offset + 3]) << 16)
                | (np.int64(buffer[offset + 4]) << 24)
            )
            if v >= 2**31:
                v -= 2**32
            values[k] = v
            offset += 5
        else:
            return values, -1
    return values, offset


def _read_ascii(text: str, elements: list[_Element], path: str) -> dict:
    # A final newline ends the last line; it does not start an empty one.
    lines = text.rstrip("\n").split("\n")
    out: dict[str, dict] = {}
    row = 0
    for el in elements:
        block = lines[row : row + el.count]
        if len(block) < el.count:
            raise PlyError(
                f"{path}: truncated in element '{el.name}': expected {el.count} lines, "
                f"found {len(block)}"
            )
        row += el.count
        if all(p[2] is None for p in el.properties):
            try:
                arr = np.array(" ".join(block).split(), dtype=np.float64)
                arr = arr.reshape(el.count, len(el.properties))
            except ValueError:
                raise PlyError(f"{path}: element '{el.name}' has malformed lines") from None
            out[el.name] = {p[0]: arr[:, i] for i, p in enumerate(el.properties)}
        else:
            columns: dict[str, list] = {p[0]: [] for p in el.properties}
            for number, line in enumerate(block, row - el.count + 1):
                words = line.split()
                k = 0
                try:
                    for name, _, ct in el.properties:
                        if ct is None:
                            columns[name].append(float(words[k]))
                            k += 1
                        else:
                            n = int(words[k])
                            if len(words) < k + 1 + n:
                                raise ValueError(f"a list of {n} values has {len(words) - k - 1}")
                            values = np.array(words[k + 1 : k + 1 + n], dtype=np.int64)
                            columns[name].append(values)
                            k += 1 + n
                except (IndexError, ValueError) as exc:
                    raise PlyError(
                        f"{path}: element '{el.name}', data line {number + 1}: malformed "
                        f"({exc or 'too few values'}): {line[:60]!r}"
                    ) from None
            out[el.name] = columns
    return out


def read_ply(path: str | Path) -> PlyData:
    """Read a PLY mesh, point cloud or Stanford range grid (ASCII or binary).

    Raises
    ------
    PlyError
        Naming the file and what is wrong (not PLY, truncated, malformed, no vertices).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise PlyError(f"{path}: cannot read: {exc.strerror or exc}") from None
    fmt, elements, obj_info, start = _parse_header(raw, str(path))
    if fmt == "ascii":
        data = _read_ascii(raw[start:].decode("ascii", "replace"), elements, str(path))
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        data = _read_binary(memoryview(raw)[start:], elements, endian, str(path))
    vertex = data.get("vertex")
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise PlyError(f"{path}: expected a 'vertex' element with x, y, z; found none")
    vertices = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], axis=1)
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise PlyError(f"{path}: {bad} vertices have NaN or infinite coordinates")
    normals = None
    if all(k in vertex for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vertex[k], np.float64) for k in ("nx", "ny", "nz")], 1)
    colors = None
    if all(k in vertex for k in ("red", "green", "blue")):
        colors = np.stack([np.asarray(vertex[k]) for k in ("red", "green", "blue")], 1)
        colors = colors.astype(np.uint8)
    faces = None
    if "face" in data:
        column = next(iter(data["face"].values()))
        faces = _triangles(column, str(path))
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise PlyError(f"{path}: face indices outside [0, {len(vertices)})")
    grid_shape = grid_index = None
    if "range_grid" in data:
        try:
            rows, cols = int(obj_info["num_rows"]), int(obj_info["num_cols"])
        except (KeyError, ValueError):
            raise PlyError(f"{path}: range_grid without obj_info num_rows / num_cols") from None
        column = next(iter(data["range_grid"].values()))
        if len(column) != rows * cols:
            raise PlyError(f"{path}: range_grid has {len(column)} cells, expected {rows} x {cols}")
        if isinstance(column, np.ndarray) and column.ndim == 1:
            grid_index = column.astype(np.int64)
        else:
            grid_index = np.array([int(c[0]) if len(c) else -1 for c in column], dtype=np.int64)
        if grid_index.size and (grid_index.min() < -1 or grid_index.max() >= len(vertices)):
            raise PlyError(f"{path}: range_grid indices outside [0, {len(vertices)})")
        grid_shape = (rows, cols)
    return PlyData(vertices, faces, normals, colors, grid_shape, grid_index, obj_info)


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from a PLY file, refusing one without faces.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64, m > 0

    Raises
    ------
    PlyError
        As :func:`read_ply`, or naming the file when it holds no faces (a point cloud
        or an empty mesh where a surface is needed).
    """
    mesh = read_ply(path)
    if mesh.faces is None or len(mesh.faces) == 0:
        raise PlyError(f"{path}: expected a mesh, found no faces")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _triangles(column, path: str) -> np.ndarray:
    if isinstance(column, np.ndarray):
        return column.astype(np.int64).reshape(-1, 3)
    tris = []
    for polygon in column:
        polygon = np.asarray(polygon, dtype=np.int64)
        if len(polygon) < 3:
            raise PlyError(f"{path}: a face has {len(polygon)} vertices, expected >= 3")
        for k in range(1, len(polygon) - 1):  # fan-triangulate polygons
            tris.append((polygon[0], polygon[k], polygon[k + 1]))
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def encode_ply(
    vertices: np.ndarray,
    *,
    faces: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    grid_index: np.ndarray | None = None,
    grid_shape: tuple[int, int] | None = None,
    obj_info: dict[str, str] | None = None,
    double: bool = False,
    comment: str = "",
) -> bytes:
    """Encode a binary little-endian PLY.

    Parameters
    ----------
    vertices : (n, 3) float, metres
    faces : (m, 3) int, optional
    normals : (n, 3) float, optional
    colors : (n, 3) uint8, optional
    grid_index, grid_shape : optional
        A Stanford range grid: row-major vertex index per cell, ``-1`` for none.
    double : bool
        Store coordinates as float64 (ground truth) instead of float32.

    Raises
    ------
    PlyError
        If a vertex or normal has a NaN or infinite coordinate (`read_ply` refuses such
        files, so none is written), or a float32 file cannot hold a coordinate.
    """
    n = len(vertices)
    for name, values in (("vertices", vertices), ("normals", normals)):
        if values is None:
            continue
        values = np.asarray(values, np.float64)
        bad = ~np.all(np.isfinite(values), axis=1) if values.ndim == 2 else ~np.isfinite(values)
        if not double:
            with np.errstate(over="ignore"):
                bad |= ~np.all(np.isfinite(values.astype(np.float32)), axis=-1)
        if np.any(bad):
            raise PlyError(
                f"{name}: expected finite coordinates, found {int(np.count_nonzero(bad))} of "
                f"{len(values)} with NaN or infinite ones (first at row {int(np.argmax(bad))})"
            )
    ftype, fcode = ("double", "f8") if double else ("float", "f4")
    fields = [("x", fcode), ("y", fcode), ("z", fcode)]
    if normals is not None:
        fields += [("nx", fcode), ("ny", fcode), ("nz", fcode)]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header.append(f"comment {comment}")
    info = dict(obj_info or {})
    if grid_shape is not None:
        info["num_cols"], info["num_rows"] = str(grid_shape[1]), str(grid_shape[0])
    header += [f"obj_info {k} {v}" for k, v in info.items()]
    header.append(f"element vertex {n}")
    for name, code in fields:
        header.append(f"property {ftype if code == fcode else 'uchar'} {name}")
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    if grid_index is not None:
        header += [
            f"element range_grid {len(grid_index)}",
            "property list uchar int vertex_indices",
        ]
    header.append("end_header")
    parts = [("\n".join(header) + "\n").encode("ascii")]
    arr = np.zeros(n, dtype=np.dtype([(k, "<" + c) for k, c in fields]))
    for i, k in enumerate("xyz"):
        arr[k] = vertices[:, i]
    if normals is not None:
        for i, k in enumerate(("nx", "ny", "nz")):
            arr[k] = normals[:, i]
    if colors is not None:
        for i, k in enumerate(("red", "green", "blue")):
            arr[k] = colors[:, i]
    parts.append(arr.tobytes())
    if faces is not None:
        rec = np.zeros(len(faces), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
        rec["n"] = 3
        rec["v"] = faces
        parts.append(rec.tobytes())
    if grid_index is not None:
        # Each cell: count byte (0 or 1) then, when 1, a little-endian int32 index.
        index = np.asarray(grid_index, dtype=np.int64)
        valid = index >= 0
        starts = np.concatenate([[0], np.cumsum(np.where(valid, 5, 1))[:-1]])
        buffer = np.zeros(int(np.sum(np.where(valid, 5, 1))), dtype=np.uint8)
        buffer[starts[valid]] = 1
        ints = index[valid].astype("<i4").view(np.uint8).reshape(-1, 4)
        buffer[(starts[valid] + 1)[:, None] + np.arange(4)] = ints
        parts.append(buffer.tobytes())
    return b"".join(parts)
