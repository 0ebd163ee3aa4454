"""Built-in object shapes of the simulated world, as triangle meshes.

Every shape is returned in its own frame, scaled so that the largest extent of its
bounding box is ``size_m``, centred on the z axis with its lowest point at z = 0 (it
stands on the platform).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SHAPES", "geodesic_sphere", "make_shape", "normalize_mesh", "vertex_normals"]

# The built-in shapes, for ``[sim] object``.
SHAPES = ("blob", "torus", "sphere", "cup", "leaf", "bumpy")

_GOLDEN = (1.0 + 5.0**0.5) / 2.0


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    v = np.array(
        [
            [-1, _GOLDEN, 0],
            [1, _GOLDEN, 0],
            [-1, -_GOLDEN, 0],
            [1, -_GOLDEN, 0],
            [0, -1, _GOLDEN],
            [0, 1, _GOLDEN],
            [0, -1, -_GOLDEN],
            [0, 1, -_GOLDEN],
            [_GOLDEN, 0, -1],
            [_GOLDEN, 0, 1],
            [-_GOLDEN, 0, -1],
            [-_GOLDEN, 0, 1],
        ],
        dtype=np.float64,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ],
        dtype=np.int64,
    )
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def geodesic_sphere(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Class-I geodesic unit sphere with ``20 * frequency**2`` triangles.

    Parameters
    ----------
    frequency : int
        Each icosahedron edge is split into this many segments.

    Returns
    -------
    vertices : (n, 3) float64
        Unit vectors.
    faces : (20 * frequency**2, 3) int64
        Counter-clockwise seen from outside.
    """
    n = int(frequency)
    if n < 1:
        raise ValueError(f"geodesic frequency must be >= 1, got {frequency}")
    ico_v, ico_f = _icosahedron()
    # Barycentric lattice of one face: points (i, j) with i + j <= n.
    ij = np.array([(i, j) for i in range(n + 1) for j in range(n + 1 - i)], dtype=np.int64)
    index = -np.ones((n + 1, n + 1), dtype=np.int64)
    index[ij[:, 0], ij[:, 1]] = np.arange(len(ij))
    local = []
    for i in range(n):
        for j in range(n - i):
            local.append((index[i, j], index[i + 1, j], index[i, j + 1]))
            if i + j < n - 1:
                local.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    local = np.array(local, dtype=np.int64)
    w = np.stack([n - ij[:, 0] - ij[:, 1], ij[:, 0], ij[:, 1]], axis=1) / n
    points = np.einsum("pk,fkd->fpd", w, ico_v[ico_f]).reshape(-1, 3)
    faces = (local[None, :, :] + (np.arange(len(ico_f)) * len(ij))[:, None, None]).reshape(-1, 3)
    # Merge the duplicated vertices on shared icosahedron edges (exact lattice points).
    keys = np.round(points * (4 * n), 6)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    vertices = points[first]
    faces = inverse.reshape(-1)[faces]
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    return vertices, faces


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3) float64."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def normalize_mesh(vertices: np.ndarray, size_m: float) -> np.ndarray:
    """Scale to a largest bounding-box extent of ``size_m``, centre on z, bottom at z = 0."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    scale = size_m / float(np.max(hi - lo))
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return (vertices - centre) * scale


def _blob_radius(directions: np.ndarray) -> np.ndarray:
    # A fixed shape (its own seed), independent of the world's seed, so that "blob" is
    # always the same object. Smooth bumps from a few random plane waves...
    rng = np.random.default_rng(20000)
    freqs = rng.normal(size=(7, 3)) * 2.2
    phases = rng.uniform(0, 2 * np.pi, size=7)
    amps = rng.uniform(0.03, 0.07, size=7)
    r = 1.0 + np.sin(directions @ freqs.T + phases) @ amps
    # ...and one deep dimple on the side, whose rim hides its floor from oblique views
    # and casts shadows into it.
    axis = np.array([0.8, -0.45, 0.2])
    axis /= np.linalg.norm(axis)
    angle = np.arccos(np.clip(directions @ axis, -1.0, 1.0))
    r -= 0.42 * np.exp(-((angle / 0.36) ** 4))
    return r


def _revolve(profile: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed surface of revolution about z.

    Parameters
    ----------
    profile : (k, 2) float64
        (radius, height) from a point on the axis to another point on the axis, the
        solid on the right when walking along it (outward normals).
    segments : int
        Around the axis.
    """
    inner = profile[1:-1]
    angles = np.arange(segments) * 2 * np.pi / segments
    ring = np.stack(
        [
            inner[:, None, 0] * np.cos(angles)[None],
            inner[:, None, 0] * np.sin(angles)[None],
            np.broadcast_to(inner[:, None, 1], (len(inner), segments)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    first, last = len(ring), len(ring) + 1
    vertices = np.vstack([ring, [[0, 0, profile[0, 1]], [0, 0, profile[-1, 1]]]])
    j = np.arange(segments)
    k = (j + 1) % segments
    faces = [np.stack([np.full(segments, first), k, j], 1)]  # the fan at the first pole
    for i in range(len(inner) - 1):
        a, b = i * segments + j, i * segments + k
        c, d = (i + 1) * segments + j, (i + 1) * segments + k
        faces += [np.stack([a, b, d], 1), np.stack([a, d, c], 1)]
    base = (len(inner) - 1) * segments
    faces.append(np.stack([np.full(segments, last), base + j, base + k], 1))
    return vertices, np.concatenate(faces).astype(np.int64)


def _resample(points: np.ndarray, num: int) -> np.ndarray:
    """``num`` points evenly spaced by arc length along a polyline (k, 2)."""
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    at = np.linspace(0.0, arc[-1], num)
    return np.stack([np.interp(at, arc, points[:, 0]), np.interp(at, arc, points[:, 1])], 1)


def _arc(centre, radius, start_deg, stop_deg, num=24):
    t = np.radians(np.linspace(start_deg, stop_deg, num))
    return np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)], 1)


def _cup(num_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """A deep mug: outer radius 0.5 (0.425 across), height 1, walls 0.06 thick, floor
    0.12, rounded rim and corners, a pouring lip and a handle opposite it; the inside
    floor is 0.88 deep, seen only from above."""
    r_out, wall, floor, height, fillet = 0.5, 0.06, 0.12, 1.0, 0.08
    r_in = r_out - wall
    profile = np.vstack(
        [
            [[0.0, 0.0]],
            _arc((r_out - fillet, fillet), fillet, -90, 0),  # bottom edge
            _arc((r_out - wall / 2, height - wall / 2), wall / 2, 0, 180),  # the rim
            _arc((r_in - fillet, floor + fillet), fillet, 0, -90),  # inside corner
            [[0.0, floor]],
        ]
    )
    # Square-ish triangles: the profile's spacing equal to the spacing round the axis
    # at the outer wall.
    length = float(np.sum(np.linalg.norm(np.diff(profile, axis=0), axis=1)))
    segments = max(8, int(round(np.sqrt(num_triangles * np.pi * r_out / length))))
    rows = max(4, int(round(num_triangles / (2 * segments))))
    vertices, faces = _revolve(_resample(profile, rows + 1), segments)
    # A mug, not a cylinder: a surface of revolution slides about its axis under ICP
    # (the scans of a round cup registered 2 of 10, an oval jug with a lip 6 of 10,
    # three of them half a turn off). An oval section, a pouring lip and a handle.
    angle = np.arctan2(vertices[:, 1], vertices[:, 0])
    lip = 0.25 * np.exp(-((angle / 0.45) ** 2)) * np.clip(vertices[:, 2] / height, 0, 1) ** 6
    vertices[:, 0] *= 1.0 + lip
    vertices[:, 1] *= 0.85 * (1.0 + lip)
    return _union(vertices, faces, *_handle(r_out, height, num_triangles))


def _handle(r_out: float, height: float, num_triangles: int):
    """A mug's handle opposite the lip: a tube of radius 0.045 along a half-ellipse
    0.22 out from the wall, its ends sunk into the wall."""
    around = 16
    along = max(12, int(round(num_triangles / 400)))
    u = np.linspace(-np.pi / 2 - 0.4, np.pi / 2 + 0.4, along)
    path = np.stack(
        [-(r_out - 0.07) - 0.22 * np.cos(u), np.zeros(along), 0.55 * height + 0.28 * np.sin(u)], 1
    )
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.array([0.0, 1.0, 0.0])
    normal = np.cross(side, tangent)
    w = np.arange(around) * 2 * np.pi / around
    tube = path[:, None, :] + 0.045 * (
        np.cos(w)[None, :, None] * normal[:, None, :] + np.sin(w)[None, :, None] * side
    )
    i, j = np.meshgrid(np.arange(along - 1), np.arange(around), indexing="ij")
    a, b = i * around + j, (i + 1) * around + j
    c, d = (i + 1) * around + (j + 1) % around, i * around + (j + 1) % around
    k = np.arange(around)
    first, last = along * around, along * around + 1
    faces = np.concatenate(
        [
            np.stack([a, c, b], -1).reshape(-1, 3),
            np.stack([a, d, c], -1).reshape(-1, 3),
            np.stack([np.full(around, first), (k + 1) % around, k], 1),
            np.stack([np.full(around, last), (along - 1) * around + k,
                      (along - 1) * around + (k + 1) % around], 1),
        ]
    )  # fmt: skip
    return np.vstack([tube.reshape(-1, 3), path[0], path[-1]]), faces


def _union(va, fa, vb, fb) -> tuple[np.ndarray, np.ndarray]:
    """The boolean union of two closed meshes (pymeshlab's, from libigl)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=va, face_matrix=fa.astype(np.int32)))
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vb, face_matrix=fb.astype(np.int32)))
    ms.generate_boolean_union(first_mesh=0, second_mesh=1)
    mesh = ms.current_mesh()
    return np.asarray(mesh.vertex_matrix(), np.float64), np.asarray(mesh.face_matrix(), np.int64)


def _leaf(num_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """A leaf standing on its tip: an upright lens 1 tall, 0.6 wide and 0.03 thick at the
    middle, its faces flat until near the rim (a superellipsoid), bent about the
    vertical and the horizontal so that neither side is a plane; both sides are seen."""
    frequency = max(1, int(round((num_triangles / 20.0) ** 0.5)))
    d, faces = geodesic_sphere(frequency)
    # |x|^4-like rim: thickness stays near full until close to the outline.
    scale = (np.abs(d[:, 0]) ** 4 + np.abs(d[:, 1]) ** 4 + np.abs(d[:, 2]) ** 4) ** 0.25
    p = d / scale[:, None]
    x, y, z = 0.3 * p[:, 0], 0.015 * p[:, 1], 0.5 * p[:, 2]
    x = x * (1.0 + 0.35 * z)  # wider above the middle, like a leaf
    y = y + 1.5 * x**2 + 0.3 * z**2 + 0.4 * x * z  # curled across, bent along, twisted
    return np.stack([x, y, z], 1), faces


def _bumpy_radius(directions: np.ndarray) -> np.ndarray:
    # About 600 round bumps 3 % of the radius high on a Fibonacci lattice, each 0.05 rad
    # across: fine detail a base-mesh face (about 0.15 rad) spans several of.
    count = 600
    k = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * k / count)
    azimuth = np.pi * (1 + 5**0.5) * k
    centres = np.stack(
        [np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], 1
    )
    radius = np.ones(len(directions))
    for chunk in range(0, len(directions), 20000):
        cos = np.clip(directions[chunk : chunk + 20000] @ centres.T, -1.0, 1.0)
        angle = np.arccos(cos.max(axis=1))
        bump = np.where(angle < 0.05, np.cos(np.pi * angle / 0.1) ** 2, 0.0)
        radius[chunk : chunk + 20000] += 0.03 * bump
    return radius


def make_shape(name: str, *, size_m: float, num_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """A built-in shape as (vertices (n, 3) float64 metres, faces (m, 3) int64).

    Parameters
    ----------
    name : {"blob", "torus", "sphere", "cup", "leaf", "bumpy"}
        ``cup``: a deep concavity (an oval mug with a lip and a handle); ``leaf``: a thin
        part seen from both sides; ``bumpy``: fine surface detail (the blob with 600
        bumps of 3 % of its radius).
    size_m : float
        Largest bounding-box extent.
    num_triangles : int
        Approximate triangle count (the geodesic shapes use ``20 * f**2``).
    """
    if name == "cup":
        vertices, faces = _cup(num_triangles)
        return normalize_mesh(vertices, size_m), faces
    if name == "leaf":
        vertices, faces = _leaf(num_triangles)
        return normalize_mesh(vertices, size_m), faces
    if name in ("blob", "sphere", "bumpy"):
        frequency = max(1, int(round((num_triangles / 20.0) ** 0.5)))
        directions, faces = geodesic_sphere(frequency)
        if name == "blob":
            # Elongated and asymmetric so registration has no symmetry to slip along.
            scaled = directions * _blob_radius(directions)[:, None]
            vertices = scaled * np.array([1.0, 0.78, 0.68])
        elif name == "bumpy":
            # The blob's body, bumps on it: on a plain ellipsoid, whose half turns map its
            # bumps nearly onto one another, one scan registered 177 degrees off.
            radius = _blob_radius(directions) + _bumpy_radius(directions) - 1.0
            vertices = directions * radius[:, None] * np.array([1.0, 0.78, 0.68])
        else:
            vertices = directions
    elif name == "torus":
        minor_ratio = 0.38
        # 2 * nu * nv triangles with nu / nv = 1 / minor_ratio keeps the quads square.
        nv = max(3, int(round((num_triangles * minor_ratio / 2.0) ** 0.5)))
        nu = max(3, int(round(nv / minor_ratio)))
        u = np.arange(nu) * 2 * np.pi / nu
        v = np.arange(nv) * 2 * np.pi / nv
        uu, vv = np.meshgrid(u, v, indexing="ij")
        ring = 1.0 + minor_ratio * np.cos(vv)
        vertices = np.stack(
            [ring * np.cos(uu), ring * np.sin(uu), minor_ratio * np.sin(vv)], axis=-1
        ).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        a = i * nv + j
        b = ((i + 1) % nu) * nv + j
        c = ((i + 1) % nu) * nv + (j + 1) % nv
        d = i * nv + (j + 1) % nv
        faces = np.concatenate(
            [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
        )
    else:
        raise ValueError(f"unknown built-in shape {name!r}: expected one of {', '.join(SHAPES)}")
    return normalize_mesh(vertices, size_m), faces.astype(np.int64)
