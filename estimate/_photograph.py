"""``photograph.slf``: the 3D photograph as one compact file a viewer reads whole.

``slf.npz`` is the estimate's working form: every array as the renderer uses it, float32
vertices, parent tables, per-point normals. Most of that can be derived. This container
keeps only what cannot, each part coded as the subdivision and the grid predict it:

- the subdivision's parents are the sorted unique edges of the level below
  (``rigs._arrays.unique_edges``, as ``reconstruct._mesh.subdivide_snapped`` numbers
  them), so no parent table is stored;
- a vertex born on an edge was snapped from the edge's midpoint along the sum of its two
  end points' vertex normals; it is stored as its offset from that midpoint in the frame
  (that normal, the edge's direction, their cross product) of the *decoded* level below,
  rounded to ``step_m``: the two tangential components are almost always zero, the normal
  one a few bits. Encoder and decoder build the frame from the same decoded positions, so
  the rounding does not accumulate across levels;
- the grid points' normals are recomputed from the decoded finest level (as the estimate
  computed them);
- colour: medians as the difference from the previous grid point (a base face's grid is
  stored row by row, so that is its neighbour), per channel; barycentric coordinates
  with their last entry predicted as 255 less the others; float16 prototypes,
  codewords and faired values as they are.

Every section is deflate-coded (zlib), which browsers decode natively
(``DecompressionStream("deflate")``). The byte layout is in ``docs/photograph.md``.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np

from rigs import unique_edges

from ._field import SCHEMA, SurfaceLightField
from ._lumisphere import EstimateError

__all__ = [
    "MAGIC",
    "PHOTOGRAPH",
    "VERSION",
    "encode_photograph",
    "photograph_section_bytes",
    "read_photograph",
    "write_photograph",
]

PHOTOGRAPH = "photograph.slf"  # its name in estimate/<run>/
MAGIC = b"SLFPHOTO"
VERSION = 1
# Rounding of the snapped vertices' offsets: 0.01 mm adds 0.003 mm RMS per component,
# against a merged surface accurate to a few hundredths of a millimetre; the grid normals
# recomputed from it then sit 0.17 degrees (median) from the unrounded ones on the
# gantry's blob, and its radiance 59 dB from the unrounded file's (0.02 mm: 0.26 degrees,
# 53 dB, 14 kB less).
DEFAULT_STEP_M = 1e-5
_PREFIX = struct.Struct("<8sII")  # magic, version, header bytes


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unnormalised sums of face cross products)."""
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], cross)
    return out


def _children(f: np.ndarray, first_new: int) -> tuple[np.ndarray, np.ndarray]:
    """The 4-to-1 split of faces ``f``: (parent edges (e, 2), child faces (4m, 3)), the
    children in ``render._scene.subdivision_faces``'s order."""
    unique, inverse = unique_edges(f)
    new = first_new + inverse.reshape(3, -1).T
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    e01, e12, e20 = new[:, 0], new[:, 1], new[:, 2]
    faces = np.concatenate([np.stack([a, e01, e20], 1), np.stack([e01, b, e12], 1),
                            np.stack([e20, e12, c], 1), np.stack([e01, e12, e20], 1)])  # fmt: skip
    return unique, faces


def _edge_frames(v: np.ndarray, f: np.ndarray, edges: np.ndarray):
    """Midpoints (e, 3) and orthonormal frames (e, 3, 3), rows (normal, along, across), of
    the edges of level (v, f): the frame the snapping used."""
    normals = _vertex_normals(v, f)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    n = normals[edges[:, 0]] + normals[edges[:, 1]]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    along = v[edges[:, 1]] - v[edges[:, 0]]
    along -= np.einsum("ij,ij->i", along, n)[:, None] * n
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-300)
    across = np.cross(n, along)
    mid = (v[edges[:, 0]] + v[edges[:, 1]]) / 2
    return mid, np.stack([n, along, across], 1)


def _walk_levels(base_vertices, base_faces, num_levels: int, offsets_of, step_m: float):
    """Build the levels one by one from the decoded level below: ``offsets_of(level, mid,
    frame)`` gives the level's rounded offsets (e_l, 3) from its edge midpoints (e_l, 3)
    in their frames (e_l, 3, 3). The writer rounds the true positions there, the reader
    returns what it read, so both build the same frames.

    Returns
    -------
    codes : list of (e_l, 3) int64, per level
    vertices : (n_r, 3) float64, every level's (level l uses a prefix)
    faces : list of (m_l, 3) int64, levels 0..r
    parents : list of (e_l, 2) int64, levels 1..r
    """
    v = np.asarray(base_vertices, np.float32).astype(np.float64)
    faces = [np.asarray(base_faces, np.int64)]
    codes, parents = [], []
    for level in range(1, num_levels + 1):
        edges, child = _children(faces[-1], len(v))
        mid, frame = _edge_frames(v, faces[-1], edges)
        q = np.asarray(offsets_of(level, mid, frame), np.int64)
        if q.shape != (len(edges), 3):
            raise EstimateError(f"level {level}: expected {len(edges)} new vertices, found "
                                f"{len(q)}")  # fmt: skip
        v = np.vstack([v, mid + np.einsum("eij,ei->ej", frame, q * step_m)])
        codes.append(q)
        parents.append(edges)
        faces.append(child)
    return codes, v, faces, parents


# -- sections ----------------------------------------------------------------------------


def _smallest_int(values: np.ndarray) -> np.ndarray:
    for dtype in (np.int8, np.int16, np.int32):
        info = np.iinfo(dtype)
        if values.size == 0 or (values.min() >= info.min and values.max() <= info.max):
            return values.astype(dtype)
    return values.astype(np.int64)


def _planar(array: np.ndarray) -> np.ndarray:
    """Columns first, and each element's bytes as separate planes (deflate finds the
    runs of zero high bytes)."""
    array = np.asarray(array)
    cols = int(np.prod(array.shape[1:], dtype=np.int64))  # no -1: an array may be empty
    a = np.ascontiguousarray(array.reshape(len(array), cols).T)
    return np.ascontiguousarray(a.view(np.uint8).reshape(*a.shape, a.itemsize).transpose(2, 0, 1))


def _unplanar(raw: bytes, dtype, shape) -> np.ndarray:
    dtype = np.dtype(dtype)
    rows = shape[0]
    cols = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    planes = np.frombuffer(raw, np.uint8).reshape(dtype.itemsize, cols, rows)
    a = np.ascontiguousarray(planes.transpose(1, 2, 0)).view(dtype).reshape(cols, rows)
    return np.ascontiguousarray(a.T).reshape(shape)


def _lattice_neighbours(resolution: np.ndarray):
    """Per grid point (storage order: base face by base face, row j by row, i along it)
    its left (i - 1, j) and lower (i, j - 1) neighbours' indices (-1 for none) and its
    diagonal i + j: both neighbours are on the diagonal before."""
    resolution = np.asarray(resolution, np.int64)
    offsets = np.zeros(len(resolution) + 1, np.int64)
    np.cumsum((resolution + 1) * (resolution + 2) // 2, out=offsets[1:])
    n = int(offsets[-1])
    left, below, diagonal = (np.empty(n, np.int64) for _ in range(3))
    for size in np.unique(resolution):
        size = int(size)
        j = np.concatenate([np.full(size + 1 - r, r) for r in range(size + 1)])
        i = np.concatenate([np.arange(size + 1 - r) for r in range(size + 1)])
        start = j * (size + 1) - j * (j - 1) // 2
        local_left = np.where(i > 0, start + i - 1, -1)
        local_below = np.where(j > 0, start - (size + 2 - j) + i, -1)
        firsts = offsets[:-1][resolution == size]
        rows = (firsts[:, None] + np.arange(len(i))[None, :]).ravel()
        base = np.repeat(firsts, len(i))
        count = len(firsts)
        local_left, local_below = np.tile(local_left, count), np.tile(local_below, count)
        left[rows] = np.where(local_left >= 0, base + local_left, -1)
        below[rows] = np.where(local_below >= 0, base + local_below, -1)
        diagonal[rows] = np.tile(i + j, count)
    return left, below, diagonal


def _predict(x, valid, left, below):
    """Mean (floored) of the valid neighbours (left, below) of a set of points; the one
    where only one is valid, 0 where none."""
    a_ok = (left >= 0) & valid[np.maximum(left, 0)]
    b_ok = (below >= 0) & valid[np.maximum(below, 0)]
    a = np.where(a_ok[:, None], x[np.maximum(left, 0)], 0).astype(np.int64)
    b = np.where(b_ok[:, None], x[np.maximum(below, 0)], 0).astype(np.int64)
    both = (a_ok & b_ok)[:, None]
    return np.where(both, (a + b) // 2, a + b)


def _lattice_code(values: np.ndarray, resolution: np.ndarray, valid: np.ndarray, *,
                  decorrelate: bool) -> np.ndarray:  # fmt: skip
    """Residuals (n, c) uint8 of ``values`` (n, c) uint8 against their grid neighbours'
    mean, mod 256; with ``decorrelate`` (RGB) the residuals as (G, R - G, B - G)."""
    x = values.astype(np.int64)
    left, below, _ = _lattice_neighbours(resolution)
    residual = x - _predict(x, valid, left, below)
    if decorrelate:
        residual = np.stack([residual[:, 1], residual[:, 0] - residual[:, 1],
                             residual[:, 2] - residual[:, 1]], 1)  # fmt: skip
    return (residual % 256).astype(np.uint8)


def _lattice_decode(residual: np.ndarray, resolution: np.ndarray, valid: np.ndarray, *,
                    decorrelate: bool) -> np.ndarray:  # fmt: skip
    """Inverse of :func:`_lattice_code`, one diagonal i + j at a time."""
    r = residual.astype(np.int64)
    if decorrelate:
        g = r[:, 0]
        r = np.stack([r[:, 1] + g, g, r[:, 2] + g], 1)
    left, below, diagonal = _lattice_neighbours(resolution)
    order = np.argsort(diagonal, kind="stable")
    bounds = np.searchsorted(diagonal[order], np.arange(diagonal.max() + 2 if len(r) else 1))
    x = np.zeros_like(r)
    for d in range(len(bounds) - 1):
        here = order[bounds[d] : bounds[d + 1]]
        x[here] = (r[here] + _predict(x, valid, left[here], below[here])) % 256
    return x.astype(np.uint8)


def _bary_residual(b: np.ndarray) -> np.ndarray:
    """The last coordinate against 255 less the others, mod 256 (mostly 0)."""
    out = b.copy()
    predicted = (255 - b[:, :-1].astype(np.int64).sum(axis=1)) % 256
    out[:, -1] = ((b[:, -1].astype(np.int64) - predicted) % 256).astype(np.uint8)
    return out


def _bary_restore(r: np.ndarray) -> np.ndarray:
    out = r.copy()
    predicted = (255 - r[:, :-1].astype(np.int64).sum(axis=1)) % 256
    out[:, -1] = ((r[:, -1].astype(np.int64) + predicted) % 256).astype(np.uint8)
    return out


# -- writing -----------------------------------------------------------------------------


_BEST_BELOW = 64 << 20  # bytes of a section deflated at the best level


def encode_photograph(field: SurfaceLightField, geometry: dict, *,
                      step_m: float = DEFAULT_STEP_M) -> bytes:  # fmt: skip
    """The container's bytes for ``field`` and its ``slf.npz`` geometry arrays.

    Parameters
    ----------
    field : SurfaceLightField
    geometry : dict
        ``base_vertices`` (n0, 3), ``base_faces`` (m0, 3), ``levels``, ``face_resolution``
        (m0,), ``vertices_<l>`` (e_l, 3) for l = 1..levels (``estimate._stages``'s form).
    step_m : float
        Rounding of the vertex offsets, metres.
    """
    levels = int(geometry["levels"])
    born = [np.asarray(geometry[f"vertices_{k}"], np.float64) for k in range(1, levels + 1)]

    def rounded(level, mid, frame):
        offset = np.einsum("eij,ej->ei", frame, born[level - 1] - mid)
        return np.rint(offset / step_m)

    codes = _walk_levels(geometry["base_vertices"], geometry["base_faces"], levels, rounded,
                         step_m)[0]  # fmt: skip
    sections: list[tuple[str, np.ndarray, str]] = [
        ("base_vertices", np.asarray(geometry["base_vertices"], "<f4"), "none"),
        ("base_faces", _smallest_int(np.asarray(geometry["base_faces"], np.int64)), "none"),
        (
            "face_resolution",
            _smallest_int(np.asarray(geometry["face_resolution"], np.int64)),
            "none",
        ),  # fmt: skip
    ]
    sections += [(f"offsets_{k}", _smallest_int(q), "frame") for k, q in enumerate(codes, 1)]
    resolution = np.asarray(geometry["face_resolution"], np.int64)
    everywhere = np.ones(field.num_points, bool)
    medians = _lattice_code(field.medians_srgb, resolution, everywhere, decorrelate=True)
    sections += [
        ("medians_srgb", medians, "lattice-rgb"),
        ("diffuse", np.packbits(field.diffuse), "none"),
    ]
    active = ~field.diffuse
    for name, array in field.arrays.items():
        if name == "coefficients":
            full = np.zeros((field.num_points, array.shape[1]), np.uint8)
            full[active] = _bary_residual(np.asarray(array))
            coded = full.copy()
            coded[:, :-1] = _lattice_code(full[:, :-1], resolution, active, decorrelate=False)
            sections.append((f"color_{name}", coded[active], "lattice-bary"))
        else:
            sections.append((f"color_{name}", np.asarray(array), "none"))
    header = {
        "format": "slf-photograph",
        "version": VERSION,
        "method": field.method,
        "subdivision": int(field.subdivision),
        "num_points": int(field.num_points),
        "levels": levels,
        "step_m": float(step_m),
        "settings": field.settings,
        "sections": [],
    }
    blobs, offset = [], 0
    for name, array, predictor in sections:
        array = np.asarray(array)
        little = array.astype(array.dtype.newbyteorder("<"), copy=False)
        raw = _planar(little).tobytes() if array.ndim else little.tobytes()
        # Level 9 gains a few per cent on the compact methods' arrays; on a faired
        # field's (6 GB for a million points) it would take a quarter of an hour.
        blob = zlib.compress(raw, 9 if len(raw) < _BEST_BELOW else 1)
        header["sections"].append({
            "name": name, "dtype": little.dtype.str, "shape": list(array.shape),
            "predictor": predictor, "codec": "deflate", "offset": offset, "bytes": len(blob),
        })  # fmt: skip
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":")).encode()
    return _PREFIX.pack(MAGIC, VERSION, len(text)) + text + b"".join(blobs)


def write_photograph(path: str | Path, field: SurfaceLightField, geometry: dict, **kw) -> int:
    """Write the container to ``path`` (through a temporary file); returns its bytes."""
    path = Path(path)
    data = encode_photograph(field, geometry, **kw)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return len(data)


# -- reading -----------------------------------------------------------------------------


def _parse(path: Path, data: bytes) -> tuple[dict, dict]:
    if len(data) < _PREFIX.size or data[:8] != MAGIC:
        raise EstimateError(f"{path}: expected a 3D photograph (starting {MAGIC!r}), found "
                            f"{data[:8]!r}")  # fmt: skip
    _, version, size = _PREFIX.unpack_from(data)
    if version != VERSION:
        raise EstimateError(f"{path}: version: expected {VERSION}, found {version} (written by "
                            "another version of slf)")  # fmt: skip
    start = _PREFIX.size + size
    try:
        header = json.loads(data[_PREFIX.size : start].decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise EstimateError(f"{path}: header: cannot read as JSON ({exc}); the file is "
                            "damaged") from None  # fmt: skip
    arrays = {}
    for s in header.get("sections", []):
        blob = data[start + s["offset"] : start + s["offset"] + s["bytes"]]
        if len(blob) != s["bytes"]:
            raise EstimateError(f"{path}: section {s['name']}: expected {s['bytes']} bytes, found "
                                f"{len(blob)} (the file is truncated)")  # fmt: skip
        try:
            raw = zlib.decompress(blob)
            shape = tuple(s["shape"])
            arrays[s["name"]] = (_unplanar(raw, s["dtype"], shape) if shape
                                 else np.frombuffer(raw, s["dtype"]).reshape(()))  # fmt: skip
        except (zlib.error, ValueError) as exc:
            raise EstimateError(f"{path}: section {s['name']}: cannot decode ({exc}); the file "
                                "is damaged") from None  # fmt: skip
    return header, arrays


def read_photograph(path: str | Path) -> tuple[SurfaceLightField, dict]:
    """Read the container: the field (its grid normals recomputed from the decoded mesh)
    and geometry arrays in ``slf.npz``'s form (``read_slf_npz``'s second value).

    Raises
    ------
    EstimateError
        Naming the file and the section that is missing, truncated or damaged.
    """
    from reconstruct import SubdivisionMesh

    from ._grid import grid_points

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise EstimateError(f"{path}: cannot read ({exc.strerror})") from None
    header, a = _parse(path, data)
    levels = int(header["levels"])
    needed = ["base_vertices", "base_faces", "face_resolution", "medians_srgb", "diffuse"]
    needed += [f"offsets_{k}" for k in range(1, levels + 1)]
    missing = [n for n in needed if n not in a]
    if missing:
        raise EstimateError(f"{path}: expected sections {', '.join(missing)}, found none")
    codes = [a[f"offsets_{k}"] for k in range(1, levels + 1)]
    _, vertices, faces, parents = _walk_levels(
        a["base_vertices"], a["base_faces"], levels, lambda level, *_: codes[level - 1],
        float(header["step_m"]),
    )  # fmt: skip
    counts = np.cumsum([len(a["base_vertices"])] + [len(e) for e in parents]).tolist()
    mesh = SubdivisionMesh([vertices[:c] for c in counts], faces, parents, None, None, 0, 0)
    resolution = np.asarray(a["face_resolution"], np.int64)
    grid = grid_points(mesh, resolution=resolution)
    n = int(header["num_points"])
    if len(grid.normals) != n:
        raise EstimateError(f"{path}: the grid of face_resolution has {len(grid.normals)} "
                            f"points, the field {n}")  # fmt: skip
    diffuse = np.unpackbits(a["diffuse"])[:n].astype(bool)
    active = ~diffuse
    colour = {}
    for name, array in a.items():
        if not name.startswith("color_"):
            continue
        key = name[6:]
        if key == "coefficients":
            full = np.zeros((n, array.shape[1]), np.uint8)
            full[active] = array
            full[:, :-1] = _lattice_decode(full[:, :-1], resolution, active, decorrelate=False)
            array = _bary_restore(full[active])
        colour[key] = array
    everywhere = np.ones(n, bool)
    medians = _lattice_decode(a["medians_srgb"], resolution, everywhere, decorrelate=True)
    field = SurfaceLightField(
        header["method"], int(header["subdivision"]), grid.normals.astype(np.float32),
        medians, diffuse, colour, dict(header.get("settings", {})),
    )  # fmt: skip
    geometry = {"base_vertices": np.asarray(a["base_vertices"], np.float32),
                "base_faces": np.asarray(a["base_faces"], np.int32),
                "levels": np.array(levels, np.int32), "face_resolution": resolution}  # fmt: skip
    for k in range(1, levels + 1):
        geometry[f"vertices_{k}"] = vertices[counts[k - 1] : counts[k]].astype(np.float32)
        geometry[f"parents_{k}"] = parents[k - 1].astype(np.int32)
    return field, geometry


def section_bytes(path: str | Path) -> dict:
    """Coded bytes per section of a container on disk, and the header's."""
    path = Path(path)
    data = path.read_bytes()
    header, _ = _parse(path, data)
    out = {s["name"]: s["bytes"] for s in header["sections"]}
    out["header"] = _PREFIX.size + _PREFIX.unpack_from(data)[2]
    return out


_GEOMETRY_SECTIONS = ("base_vertices", "base_faces", "face_resolution")


def photograph_section_bytes(data: bytes) -> dict:
    """Bytes of a container's geometry and colour sections (the header counted with the
    colour), from its bytes."""
    header, _ = _parse(Path("photograph.slf"), data)
    geometry = sum(
        s["bytes"]
        for s in header["sections"]
        if s["name"] in _GEOMETRY_SECTIONS or s["name"].startswith("offsets_")
    )
    return {"geometry": int(geometry), "color": int(len(data) - geometry)}


assert SCHEMA == 2  # the colour arrays coded here are those of slf.npz schema 2
