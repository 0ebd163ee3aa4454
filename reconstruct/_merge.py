"""Volumetric merge of registered range scans (Curless and Levoy 1996).

Each scan's range grid is triangulated into a range surface. For every voxel near that
surface, the signed distance to it along the sensor's line of sight is found by casting
a ray from the voxel centre towards the sensor and away from it; its weight is the
range surface's weight at the hit point, interpolated from the samples' weights (which
fall off at grazing angles and near the grid's edges and holes). The weighted average
of the signed distances over all scans is a signed distance field whose zero set,
extracted by marching cubes, is the merged surface.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from rigs import transform_points

from ._errors import ReconstructError
from ._scans import RangeGrid, grid_normals, sample_weights, sight_directions

__all__ = ["MergeResult", "cube_mask", "merge_scans", "range_surface"]


@dataclass(frozen=True)
class MergeResult:
    """A merged mesh, world frame.

    Attributes
    ----------
    vertices : (n, 3) float64, metres
    faces : (m, 3) int64
    voxel_m : float
    num_voxels_observed : int
    """

    vertices: np.ndarray
    faces: np.ndarray
    voxel_m: float
    num_voxels_observed: int


def cube_mask(observed: np.ndarray) -> np.ndarray:
    """The ``mask`` for skimage's marching cubes that keeps cubes with 8 observed corners.

    skimage tests the mask at a cube's FAR corner (the cube spanning voxels i-1..i is
    processed when ``mask[i]``; measured, see ``tests/reconstruct/test_merge.py``), so the
    all-corners test is stored there.

    Parameters
    ----------
    observed : (X, Y, Z) bool

    Returns
    -------
    (X, Y, Z) bool
    """
    out = observed.copy()
    nx, ny, nz = observed.shape
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                out[dx:, dy:, dz:] &= observed[: nx - dx, : ny - dy, : nz - dz]
    out[0, :, :] = out[:, 0, :] = out[:, :, 0] = False
    return out


def range_surface(scan: RangeGrid, *, max_edge_m: float, min_cos: float = 0.05):
    """Triangulate a range grid: two triangles per 2x2 block of valid samples.

    Triangles with an edge longer than ``max_edge_m`` (a depth discontinuity) or seen
    more grazing than ``min_cos`` are left out.

    Returns
    -------
    faces : (m, 3) int64
        Indices into ``scan.points_scan``, oriented to face the sensor.
    """
    g = scan.grid()
    a, b, c, d = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
    tris = np.concatenate(
        [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    )
    tris = tris[np.all(tris >= 0, axis=1)]
    p = scan.points_scan
    v0, v1, v2 = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    longest = np.max(
        [
            np.linalg.norm(v1 - v0, axis=1),
            np.linalg.norm(v2 - v1, axis=1),
            np.linalg.norm(v0 - v2, axis=1),
        ],
        axis=0,
    )
    normal = np.cross(v1 - v0, v2 - v0)
    length = np.linalg.norm(normal, axis=1)
    centre = (v0 + v1 + v2) / 3
    cos = np.einsum("ij,ij->i", normal, sight_directions(scan, centre)) / np.maximum(length, 1e-30)
    tris[cos < 0] = tris[cos < 0][:, [0, 2, 1]]
    keep = (longest <= max_edge_m) & (np.abs(cos) >= min_cos) & (length > 0)
    return tris[keep]


def _sight_world(scan: RangeGrid, world_from_scan: np.ndarray, points_world: np.ndarray):
    """Unit lines of sight (towards the sensor) at world points, (n, 3)."""
    if scan.sensor_model == "orthographic":
        d = world_from_scan[:3, :3] @ (scan.sensor_scan / np.linalg.norm(scan.sensor_scan))
        return np.broadcast_to(d, points_world.shape)
    sensor = transform_points(world_from_scan, scan.sensor_scan[None])[0]
    d = sensor - points_world
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _band_voxels(ijk: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """The voxels ``ijk`` (n, 3) and their six face neighbours inside the grid ``shape``,
    each once, in lexicographic order, (m, 3) int64.

    Neighbouring lines of sight pass up to a voxel apart: the neighbours close the gaps
    between them, so that no voxel of the band goes unobserved (a hole in the surface).
    A mask over the samples' bounding box, dilated, replaces ``np.unique(axis=0)`` on
    the rows: that sorts rows as opaque records and took 4 s a call on a bunny scan
    (126 of the bunny merge's 154 s); the result is the same array.
    """
    from scipy.ndimage import binary_dilation, generate_binary_structure

    ijk = ijk[np.all((ijk >= 0) & (ijk < np.array(shape)), axis=1)]
    if len(ijk) == 0:
        return ijk.reshape(0, 3)
    start = np.maximum(ijk.min(axis=0) - 1, 0)
    stop = np.minimum(ijk.max(axis=0) + 2, np.array(shape))
    mask = np.zeros(tuple(stop - start), bool)
    mask[tuple((ijk - start).T)] = True
    mask = binary_dilation(mask, structure=generate_binary_structure(3, 1))
    return np.argwhere(mask).astype(np.int64) + start


def merge_scans(
    scans: Sequence[RangeGrid],
    world_from_scans: Sequence[np.ndarray],
    *,
    voxel_m: float | None = None,
    truncation_voxels: float = 4.0,
    progress: Callable[[int, int, str], None] | None = None,
) -> MergeResult:
    """Merge registered range grids into one mesh (world frame).

    Parameters
    ----------
    scans : sequence of RangeGrid
    world_from_scans : sequence of (4, 4) float64
    voxel_m : float, optional
        Voxel size; default the median sample spacing of the scans.
    truncation_voxels : float
        Half-width of the band around each range surface where it votes.

    Raises
    ------
    ReconstructError
        When the scans leave no surface (nothing observed, or an empty mesh).

    Notes
    -----
    Curless and Levoy 1996; Wood et al. 2000, Sec. 3.
    """
    from skimage.measure import marching_cubes

    spacings = []
    for scan in scans:
        g = scan.grid()
        valid = (g[:, :-1] >= 0) & (g[:, 1:] >= 0)
        a, b = scan.points_scan[g[:, :-1][valid]], scan.points_scan[g[:, 1:][valid]]
        spacings.append(np.median(np.linalg.norm(a - b, axis=1)))
    spacing = float(np.median(spacings))
    voxel = float(voxel_m or spacing)
    trunc = truncation_voxels * voxel
    world_points = [
        transform_points(T, s.points_scan) for s, T in zip(scans, world_from_scans, strict=True)
    ]
    lo = np.min([p.min(axis=0) for p in world_points], axis=0) - 2 * trunc
    hi = np.max([p.max(axis=0) for p in world_points], axis=0) + 2 * trunc
    shape = tuple(np.ceil((hi - lo) / voxel).astype(int) + 1)
    sum_wd = np.zeros(shape, np.float32)
    sum_w = np.zeros(shape, np.float32)
    steps = np.arange(-truncation_voxels, truncation_voxels + 0.5, 0.5) * voxel
    for k, (scan, world_from_scan, points) in enumerate(
        zip(scans, world_from_scans, world_points, strict=True)
    ):
        faces = range_surface(scan, max_edge_m=4 * spacing)
        if len(faces) == 0:
            continue
        normals = grid_normals(scan)
        weights = sample_weights(scan, np.nan_to_num(normals))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(points.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )
        # Candidate voxels: along each sample's line of sight, within the band.
        used = np.unique(faces)
        sight = _sight_world(scan, world_from_scan, points[used])
        along = points[used][:, None, :] + steps[None, :, None] * sight[:, None, :]
        ijk = _band_voxels(np.rint((along.reshape(-1, 3) - lo) / voxel).astype(np.int64), shape)
        centres = lo + ijk * voxel
        s = np.ascontiguousarray(_sight_world(scan, world_from_scan, centres))
        rays = np.concatenate(
            [np.concatenate([centres, s], 1), np.concatenate([centres, -s], 1)]
        ).astype(np.float32)
        hits = scene.cast_rays(o3d.core.Tensor(rays))
        t = hits["t_hit"].numpy().reshape(2, -1).astype(np.float64)
        prim = hits["primitive_ids"].numpy().reshape(2, -1).astype(np.int64)
        uv = hits["primitive_uvs"].numpy().reshape(2, -1, 2).astype(np.float64)
        # Towards the sensor first hit at t: the voxel is behind the surface (negative).
        toward = t[0] <= t[1]
        dist = np.where(toward, -t[0], t[1])
        pick = np.where(toward, 0, 1)
        rows = np.arange(len(centres))
        prim_hit = prim[pick, rows]
        uv_hit = uv[pick, rows]
        ok = np.isfinite(dist) & (np.abs(dist) <= trunc)
        tri = faces[prim_hit[ok]]
        w = (
            (1 - uv_hit[ok, 0] - uv_hit[ok, 1]) * weights[tri[:, 0]]
            + uv_hit[ok, 0] * weights[tri[:, 1]]
            + uv_hit[ok, 1] * weights[tri[:, 2]]
        )
        # Behind the surface the evidence fades: the far side is unseen.
        d = dist[ok]
        w = w * np.clip(1.0 + (d + 0.5 * trunc) / (0.5 * trunc), 0.0, 1.0)
        index = tuple(ijk[ok].T)
        np.add.at(sum_wd, index, w * d)
        np.add.at(sum_w, index, w)
        if progress is not None:
            progress(k + 1, len(scans), f"merged {scan.name}")
    observed = sum_w > 1e-6
    if not np.any(observed):
        raise ReconstructError("merge: no voxel was observed by any scan")
    # Only cubes whose eight corners were all observed are polygonised: holes stay holes
    # here (the clean-up closes the small ones), and no surface appears between an
    # observed voxel behind the surface and an unobserved one (filled with +trunc).
    sdf = np.where(observed, sum_wd / np.maximum(sum_w, 1e-12), trunc)
    try:
        verts, faces, _, _ = marching_cubes(
            sdf.astype(np.float32), level=0.0, mask=cube_mask(observed)
        )
    except (ValueError, RuntimeError) as exc:
        raise ReconstructError(f"merge: marching cubes found no surface ({exc})") from None
    if len(faces) == 0:
        raise ReconstructError("merge: marching cubes found no surface")
    vertices = lo + verts.astype(np.float64) * voxel
    faces = faces.astype(np.int64)
    # Orient outwards: the field grows outwards, so face normals must follow its gradient.
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    grad = np.stack(np.gradient(sdf), axis=-1)
    idx = np.clip(np.rint(verts[faces[:, 0]]).astype(int), 0, np.array(shape) - 1)
    g = grad[idx[:, 0], idx[:, 1], idx[:, 2]]
    if np.sum(np.einsum("ij,ij->i", normal, g) > 0) < len(faces) / 2:
        faces = faces[:, ::-1]
    return MergeResult(vertices, faces, voxel, int(observed.sum()))
