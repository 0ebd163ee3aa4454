"""Grid points: the lattice vertices of per-base-face triangular textures (Wood et al.
2000, Sec. 2).

Every base face f of K0 carries a triangular texture of resolution ``N_f``: its parameter
domain (barycentric coordinates ``(b0, b1, b2)`` of the base face) is cut into the
``N_f**2`` sub-triangles of the regular ``N_f``-subdivision, and the grid points are the
``(N_f + 1)(N_f + 2) / 2`` lattice vertices ``(b1, b2) = (i, j) / N_f``, row by row
(row ``j`` holds ``i = 0 .. N_f - j`` and starts at ``j (N_f + 1) - j (j - 1) / 2``).
The field is interpolated linearly over each sub-triangle: :func:`grid_weights` finds
the three grid points around any parameter point and their weights in O(1). (An earlier
layout put one grid point at each sub-triangle's centroid and held the field constant
over it; on the small simulated session the interpolated lattice renders training views
with a third of the error, see docs/estimate.md.)

A grid point's position is the finest subdivision level evaluated at its parameter point:
the finest face whose parameter triangle contains it (found by descending the 4-to-1
child rule), linear in that face's three vertices. Its normal is the interpolated
area-weighted vertex normal of the finest mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from reconstruct import SubdivisionMesh, vertex_normals
from rigs import CameraIntrinsics, unique_edges

__all__ = [
    "GridPoints",
    "GridResolution",
    "finest_face_parameters",
    "grid_points",
    "grid_resolution",
    "locate_finest",
    "project_in_view",
    "grid_weights",
    "texel_of",
    "to_camera",
]


@dataclass(frozen=True)
class GridPoints:
    """Grid points of a subdivision mesh, grouped by base face.

    Attributes
    ----------
    positions : (n, 3) float64, metres, world frame
        On the finest subdivision level.
    normals : (n, 3) float64
        Unit, interpolated area-weighted vertex normals of the finest level.
    base_face : (n,) int32
    bary : (n, 3) float64
        Barycentric coordinates in the base face (a lattice vertex).
    face_resolution : (m0,) int32
        ``N_f``; base face f owns ``(N_f + 1)(N_f + 2) / 2`` grid points.
    face_offsets : (m0 + 1,) int64
        Grid points of base face f are rows ``face_offsets[f]:face_offsets[f + 1]``.
    finest_face : (n,) int64
        The finest face containing each grid point.
    """

    positions: np.ndarray
    normals: np.ndarray
    base_face: np.ndarray
    bary: np.ndarray
    face_resolution: np.ndarray
    face_offsets: np.ndarray
    finest_face: np.ndarray

    @property
    def num_points(self) -> int:
        """n, the number of grid points."""
        return len(self.positions)

    def point_range(self, first_face: int, stop_face: int) -> tuple[int, int]:
        """Rows ``(start, stop)`` of the grid points of base faces ``first_face:stop_face``."""
        return int(self.face_offsets[first_face]), int(self.face_offsets[stop_face])


@dataclass(frozen=True)
class GridResolution:
    """Texture resolution per base face, from the photos' sampling density.

    Attributes
    ----------
    resolution : (m0,) int32
        ``N_f`` after capping at ``max_resolution``; 1 for faces no camera sees.
    required : (m0,) float64
        ``2**r * max_edge_px / max_spacing_px`` before rounding up and capping (0 where
        unseen).
    max_edge_px : (m0,) float64
        Longest projected finest-level edge of the face over the cameras that see it.
    num_capped : int
        Faces whose required resolution exceeded ``max_resolution``.
    num_unseen : int
        Faces no camera sees (resolution 1).
    """

    resolution: np.ndarray
    required: np.ndarray
    max_edge_px: np.ndarray
    num_capped: int
    num_unseen: int


# -- parameter domain of the finest faces -------------------------------------------------


def finest_face_parameters(mesh: SubdivisionMesh) -> tuple[np.ndarray, np.ndarray]:
    """Where every finest face lies in its base face's parameter domain.

    Parameters
    ----------
    mesh : SubdivisionMesh

    Returns
    -------
    base_face : (m_r,) int64
        Base face of each finest face (``i % m0``: children of face i of level l are
        rows ``i + k m_l``).
    corner_bary : (m_r, 3, 3) float64
        ``corner_bary[i, k]``: barycentric coordinates in that base face of corner k of
        finest face i. A point with barycentrics ``w`` in finest face i has parameter
        ``w @ corner_bary[i]``.
    """
    m0 = len(mesh.faces[0])
    corners = np.broadcast_to(np.eye(3), (m0, 3, 3)).copy()
    for _ in range(len(mesh.faces) - 1):
        corners = child_corner_bary(corners)
    return np.arange(len(corners), dtype=np.int64) % m0, corners


def child_corner_bary(corners: np.ndarray) -> np.ndarray:
    """Base-face barycentrics of the corners of the next level's faces.

    Parameters
    ----------
    corners : (m, 3, 3) float, per face of level l its corners' base-face barycentrics

    Returns
    -------
    (4 m, 3, 3) float, in the order of the 4-to-1 subdivision: children of face i are
    rows ``i + k m`` (k = 0..3: corners a, b, c, then the middle face)
    """
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    e01, e12, e20 = (a + b) / 2, (b + c) / 2, (c + a) / 2
    return np.concatenate(
        [
            np.stack([a, e01, e20], 1),
            np.stack([e01, b, e12], 1),
            np.stack([e20, e12, c], 1),
            np.stack([e01, e12, e20], 1),
        ]
    )


def locate_finest(
    mesh: SubdivisionMesh, base_face: np.ndarray, bary: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The finest face containing parameter points, and their barycentrics there.

    Parameters
    ----------
    mesh : SubdivisionMesh
    base_face : (k,) int
    bary : (k, 3) float64
        Barycentric coordinates in the base face.

    Returns
    -------
    finest_face : (k,) int64
    local_bary : (k, 3) float64
        Barycentrics in that finest face (the corner order of ``mesh.faces[-1]``).
    """
    face = np.asarray(base_face, np.int64).copy()
    local = np.asarray(bary, np.float64).copy()
    m = len(mesh.faces[0])
    for _ in range(len(mesh.faces) - 1):
        l0, l1, l2 = local[:, 0], local[:, 1], local[:, 2]
        # Corner children [a, e01, e20], [e01, b, e12], [e20, e12, c] hold the points with
        # l0, l1, l2 >= 1/2; the middle child [e01, e12, e20] the rest.
        child = np.full(len(face), 3, np.int64)
        child[l2 >= 0.5] = 2
        child[l1 >= 0.5] = 1
        child[l0 >= 0.5] = 0
        new = np.empty_like(local)
        middle = np.stack([1 - 2 * l2, 1 - 2 * l0, 1 - 2 * l1], 1)
        corner = 2 * local
        new[:] = middle
        for k in range(3):
            sel = child == k
            new[sel] = corner[sel]
            new[sel, k] -= 1.0
        local = new
        face = face + child * m
        m *= 4
    return face, local


# -- texels -------------------------------------------------------------------------------


def face_lattice(n: int) -> np.ndarray:
    """((n+1)(n+2)/2, 3) barycentrics of the lattice vertices (i/n, j/n) of one base
    face, row by row (row j holds i = 0..n-j)."""
    rows = [np.stack([np.arange(n - j + 1), np.full(n - j + 1, j)], 1) for j in range(n + 1)]
    ij = np.concatenate(rows)
    # From integers, so that corners and edges are exact (b0 never -1e-17).
    return np.column_stack([n - ij[:, 0] - ij[:, 1], ij[:, 0], ij[:, 1]]) / n


def _lattice_index(n, i, j):
    """Row-major index of lattice vertex (i, j) in a face of resolution n."""
    return j * (n + 1) - (j * (j - 1)) // 2 + i


def grid_weights(
    grid: GridPoints, base_face: np.ndarray, bary: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The three grid points around each parameter point and their linear weights.

    Parameters
    ----------
    grid : GridPoints
    base_face : (k,) int
    bary : (k, 3) float64
        Barycentric coordinates in the base face; slightly outside values (rounding)
        are clamped into the face.

    Returns
    -------
    ids : (k, 3) int64
        Rows of the grid points in ``grid`` (the lattice sub-triangle's corners).
    weights : (k, 3) float64
        Non-negative, summing to one.

    Notes
    -----
    O(1) per point: with ``x = N b1``, ``y = N b2``, the cell is ``(floor x, floor y)``;
    its lower (upright) triangle when the fractional parts sum to at most one, else the
    upper one. The light field is interpolated linearly between grid points (the paper
    holds it constant over a texel; PAPER.md Sec. 2 allows either, and interpolation
    measures better: see docs/estimate.md).
    """
    base_face = np.asarray(base_face, np.int64)
    bary = np.asarray(bary, np.float64)
    n = grid.face_resolution[base_face].astype(np.int64)
    x = np.maximum(bary[:, 1], 0.0) * n
    y = np.maximum(bary[:, 2], 0.0) * n
    j = np.clip(np.floor(y).astype(np.int64), 0, n - 1)
    i = np.clip(np.floor(x).astype(np.int64), 0, n - 1 - j)
    fx = np.clip(x - i, 0.0, 1.0)
    fy = np.clip(y - j, 0.0, 1.0)
    upper = (fx + fy > 1.0) & (i + j <= n - 2)
    base = grid.face_offsets[base_face]
    ids = np.empty((len(n), 3), np.int64)
    w = np.empty((len(n), 3))
    lo = ~upper
    ids[lo, 0] = _lattice_index(n[lo], i[lo], j[lo])
    ids[lo, 1] = _lattice_index(n[lo], i[lo] + 1, j[lo])
    ids[lo, 2] = _lattice_index(n[lo], i[lo], j[lo] + 1)
    w[lo] = np.stack([1.0 - fx[lo] - fy[lo], fx[lo], fy[lo]], 1)
    up = upper
    ids[up, 0] = _lattice_index(n[up], i[up] + 1, j[up] + 1)
    ids[up, 1] = _lattice_index(n[up], i[up], j[up] + 1)
    ids[up, 2] = _lattice_index(n[up], i[up] + 1, j[up])
    w[up] = np.stack([fx[up] + fy[up] - 1.0, 1.0 - fx[up], 1.0 - fy[up]], 1)
    w = np.maximum(w, 0.0)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    return ids + base[:, None], w


def texel_of(grid: GridPoints, base_face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """The nearest grid point (largest weight of :func:`grid_weights`), (k,) int64."""
    ids, w = grid_weights(grid, base_face, bary)
    return ids[np.arange(len(ids)), np.argmax(w, axis=1)]


# -- resolution ---------------------------------------------------------------------------


def to_camera(points: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """World points (n, 3) to the camera frame of ``world_from_cam`` (4, 4), (n, 3).

    ``einsum``: numpy's ``matmul`` of an (n, 3) by a (3, 3) array is several times
    slower here.
    """
    world_from_cam = np.asarray(world_from_cam, np.float64)
    return np.einsum("ij,jk->ik", points - world_from_cam[:3, 3], world_from_cam[:3, :3])


@lru_cache(maxsize=16)
def _frustum_bounds(intrinsics: CameraIntrinsics) -> tuple[float, float, float, float]:
    """Undistorted normalised-coordinate box that holds the image (with a margin).

    Polynomial distortion folds back far outside the image; points outside this box are
    out of view whatever their distorted projection says.
    """
    w, h = intrinsics.width, intrinsics.height
    t = np.linspace(0, 1, 33)
    border = np.concatenate(
        [
            np.column_stack([t * (w - 1), np.zeros_like(t)]),
            np.column_stack([t * (w - 1), np.full_like(t, h - 1)]),
            np.column_stack([np.zeros_like(t), t * (h - 1)]),
            np.column_stack([np.full_like(t, w - 1), t * (h - 1)]),
        ]
    )
    rays = intrinsics.pixel_rays(border)
    xy = rays[:, :2] / rays[:, 2:3]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    margin = 0.1 * (hi - lo)
    return lo[0] - margin[0], hi[0] + margin[0], lo[1] - margin[1], hi[1] + margin[1]


def _project(intrinsics: CameraIntrinsics, points_cam: np.ndarray, near_m: float):
    x0, x1, y0, y1 = _frustum_bounds(intrinsics)
    z = points_cam[:, 2]
    safe_z = np.where(z > near_m, z, 1.0)
    xy = points_cam[:, :2] / safe_z[:, None]
    in_box = (z > near_m) & (xy[:, 0] >= x0) & (xy[:, 0] <= x1)
    in_box &= (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    d = intrinsics.distort(xy)
    pixels = np.column_stack(
        [intrinsics.fx * d[:, 0] + intrinsics.cx, intrinsics.fy * d[:, 1] + intrinsics.cy]
    )
    in_image = in_box & (pixels[:, 0] >= -0.5) & (pixels[:, 0] <= intrinsics.width - 0.5)
    in_image &= (pixels[:, 1] >= -0.5) & (pixels[:, 1] <= intrinsics.height - 0.5)
    return pixels, in_box, in_image


def project_in_view(
    intrinsics: CameraIntrinsics, points_cam: np.ndarray, *, near_m: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of camera-frame points and whether they fall in the image.

    Parameters
    ----------
    intrinsics : CameraIntrinsics
    points_cam : (n, 3) float64, metres, camera frame
    near_m : float
        Near plane.

    Returns
    -------
    pixels : (n, 2) float64
        Distorted projection (meaningless where not in view).
    in_view : (n,) bool
        In front of the camera (``z > near_m``), inside the undistorted frustum box,
        and projecting within ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.
    """
    pixels, _, in_image = _project(intrinsics, np.asarray(points_cam, np.float64), near_m)
    return pixels, in_image


def grid_resolution(
    mesh: SubdivisionMesh,
    cameras,
    *,
    max_spacing_px: float = 1.0,
    max_resolution: int = 64,
) -> GridResolution:
    """Per-base-face texture resolution so that texels project at most a pixel apart.

    Parameters
    ----------
    mesh : SubdivisionMesh
    cameras : sequence of (CameraIntrinsics, (4, 4) world_from_cam)
    max_spacing_px : float
        Largest allowed projected texel pitch (distance between neighbouring texel
        centres of the same orientation; edge-adjacent centres are ``1/sqrt(3)`` of it).
    max_resolution : int
        Cap on ``N_f``.

    Returns
    -------
    GridResolution

    Notes
    -----
    Wood et al. 2000, Sec. 2: grid points are "spaced so that neighbouring grid points
    project at most one pixel apart in every photo". The 4-to-1 subdivision keeps every
    finest edge parallel (in the parameter domain) to a base edge and ``2**-r`` of it
    long; a texel step along a base-edge direction is ``1/N_f`` of the base edge, so it
    covers ``2**r / N_f`` finest edges and its projection is at most ``2**r / N_f``
    times the longest projected finest edge of the face. Hence
    ``N_f = ceil(2**r * max_edge_px / max_spacing_px)`` where ``max_edge_px`` is taken
    over the finest faces of f that a camera sees (a vertex in the image, front-facing)
    and over those cameras. Occlusion is ignored (conservative: more resolution).
    """
    if max_spacing_px <= 0:
        raise ValueError(f"max_spacing_px: expected > 0, found {max_spacing_px}")
    if max_resolution < 1:
        raise ValueError(f"max_resolution: expected >= 1, found {max_resolution}")
    v, f = mesh.vertices[-1], mesh.faces[-1]
    m0 = len(mesh.faces[0])
    levels = len(mesh.faces) - 1
    tri = v[f]
    centroids = tri.mean(axis=1)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    offset = np.einsum("ij,ij->i", normals, centroids)  # front: normals . c > offset
    edges, face_edges = unique_edges(f)
    edge_a, edge_b = np.ascontiguousarray(edges[:, 0]), np.ascontiguousarray(edges[:, 1])
    face_edges = np.ascontiguousarray(face_edges.reshape(3, -1).T)
    f0, f1, f2 = (np.ascontiguousarray(f[:, k]) for k in range(3))
    best = np.zeros(len(f))
    for intrinsics, world_from_cam in cameras:
        world_from_cam = np.asarray(world_from_cam, np.float64)
        centre = world_from_cam[:3, 3]
        points_cam = to_camera(v, world_from_cam)
        pixels, in_box, in_image = _project(intrinsics, points_cam, 1e-3)
        # Seen: front-facing with a corner in the image. A face partly in the image is
        # measured whole: its corners' projections are valid inside the frustum box.
        seen = normals @ centre > offset
        seen &= in_image[f0] | in_image[f1] | in_image[f2]
        seen &= in_box[f0] & in_box[f1] & in_box[f2]
        faces = np.flatnonzero(seen)
        if len(faces) == 0:
            continue
        pu, pv = np.ascontiguousarray(pixels[:, 0]), np.ascontiguousarray(pixels[:, 1])
        length = np.hypot(pu[edge_a] - pu[edge_b], pv[edge_a] - pv[edge_b])
        longest = length[face_edges[faces]].max(axis=1)
        best[faces] = np.maximum(best[faces], longest)
    max_edge = best.reshape(-1, m0).max(axis=0)
    required = (2**levels) * max_edge / max_spacing_px
    resolution = np.maximum(np.ceil(required - 1e-9), 1).astype(np.int64)
    capped = resolution > max_resolution
    resolution = np.minimum(resolution, max_resolution)
    return GridResolution(
        resolution=resolution.astype(np.int32),
        required=required,
        max_edge_px=max_edge,
        num_capped=int(capped.sum()),
        num_unseen=int((max_edge == 0).sum()),
    )


# -- grid points --------------------------------------------------------------------------


def grid_points(
    mesh: SubdivisionMesh,
    *,
    resolution=None,
    cameras=None,
    max_spacing_px: float = 1.0,
    max_resolution: int = 64,
) -> GridPoints:
    """The grid points of a subdivision mesh.

    Parameters
    ----------
    mesh : SubdivisionMesh
    resolution : int or (m0,) int array, optional
        Fixed ``N_f`` (all faces, or per face). Without it, computed from ``cameras``
        by :func:`grid_resolution`.
    cameras : sequence of (CameraIntrinsics, (4, 4) world_from_cam), optional
    max_spacing_px, max_resolution
        See :func:`grid_resolution`.

    Returns
    -------
    GridPoints

    Notes
    -----
    Wood et al. 2000, Sec. 2: per-base-face textures. Here the grid points are the
    vertices of the face's regular N_f-subdivision in its parameter domain ((N_f+1)(N_f+2)/2
    a face; points on a base edge exist once per face), and the field is interpolated
    between them (:func:`grid_weights`).
    """
    m0 = len(mesh.faces[0])
    if resolution is None:
        if cameras is None:
            raise ValueError("grid_points: give resolution= or cameras= to compute it from")
        resolution = grid_resolution(
            mesh, cameras, max_spacing_px=max_spacing_px, max_resolution=max_resolution
        ).resolution
    res = np.broadcast_to(np.asarray(resolution, np.int64), (m0,)).copy()
    if np.any(res < 1):
        raise ValueError(f"resolution: expected >= 1 per base face, found {res.min()}")
    counts = (res + 1) * (res + 2) // 2
    offsets = np.zeros(m0 + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    base_face = np.repeat(np.arange(m0, dtype=np.int64), counts)
    bary = np.empty((int(offsets[-1]), 3))
    for n in np.unique(res):
        faces_n = np.flatnonzero(res == n)
        lattice = face_lattice(int(n))
        rows = (offsets[faces_n][:, None] + np.arange(len(lattice))[None, :]).ravel()
        bary[rows] = np.tile(lattice, (len(faces_n), 1))
    finest, local = locate_finest(mesh, base_face, bary)
    v, f = mesh.vertices[-1], mesh.faces[-1]
    corners = f[finest]
    positions = np.einsum("ik,ikj->ij", local, v[corners])
    vn = vertex_normals(v, f)
    normals = np.einsum("ik,ikj->ij", local, vn[corners])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    return GridPoints(
        positions=positions,
        normals=normals,
        base_face=base_face.astype(np.int32),
        bary=bary,
        face_resolution=res.astype(np.int32),
        face_offsets=offsets,
        finest_face=finest,
    )
