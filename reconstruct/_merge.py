"""Volumetric merge of registered range scans (Curless and Levoy 1996).

Each scan's range grid is triangulated into a range surface. For every voxel near that
surface, the signed distance to it along the sensor's line of sight is found by casting
a ray from the voxel centre towards the sensor and away from it; its weight is the
range surface's weight at the hit point, interpolated from the samples' weights (which
fall off at grazing angles and near the grid's edges and holes). The weighted average
of the signed distances over all scans is a signed distance field whose zero set,
extracted by marching cubes, is the merged surface.

What no scan saw (an object's underside on the platform, the fold under a bunny's chin,
the inside of an ear) is filled by volumetric diffusion (Davis, Marschner, Garr and Levoy
2002): the field there is the harmonic function that takes the observed voxels' values,
so its zero set spans each hole smoothly and the surface comes out closed, one piece,
with no boundary. Closing the holes afterwards on the mesh instead made flat patches that
fold where a hole's rim is not flat (the bunny's chin), and the base mesh cannot follow a
folded surface.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from rigs import transform_points

from ._errors import ReconstructError
from ._scans import RangeGrid, grid_normals, sample_weights, sight_directions

__all__ = ["MergeResult", "SurfacePrior", "cube_mask", "merge_scans", "range_surface"]


@dataclass(frozen=True)
class MergeResult:
    """A merged mesh, world frame.

    Attributes
    ----------
    vertices : (n, 3) float64, metres
    faces : (m, 3) int64
    voxel_m : float
    num_voxels_observed : int
    filled_fraction : float
        The part of the surface's area that no scan saw (faces with a corner between an
        observed and an unobserved voxel, or between two unobserved ones): the holes'
        fills.
    """

    vertices: np.ndarray
    faces: np.ndarray
    voxel_m: float
    num_voxels_observed: int
    filled_fraction: float = 0.0


@dataclass(frozen=True)
class SurfacePrior:
    """A closed surface the merge falls back on where the range grids say nothing.

    Photo depth maps leave gaps where the texture does not correlate; the photos' visual
    hull is a surface there, and a better guess than the diffusion's membrane, which
    spans a gap smoothly whatever the hull says. Near its surface the prior votes its
    signed distance, with ``weight``, in the voxels no grid voted in: where the grids saw,
    their surface stands (in a concavity the hull caps), and where none did, the
    prior's. Farther
    from it, a voxel no grid saw is inside or outside by ``inside``, unless the lines of
    sight of ``min_free`` grids pass through it to a sample behind it (within ``free_m``
    of the sample, beyond the band): that is empty space, and the prior's cap over a
    concavity the grids see into is carved there, not left as a second surface above the
    one they see.

    Attributes
    ----------
    vertices : (v, 3) float64, metres, world frame
    faces : (f, 3) int64, a closed, outward-oriented surface
    weight : float
        The vote of the prior's signed distance in a voxel, against a range sample's 1.
    inside : callable((n, 3) float64 world points) -> (n,) bool
    free_m : float
        How far in front of a sample its line of sight counts as empty (metres; 0:
        none).
    min_free : int
        Grids whose lines of sight must agree that a voxel is empty.
    override : bool
        The prior's distance replaces the grids' near its surface too: the surface is the
        prior's wherever the grids see it within the band, and theirs only where they
        see deeper (a concavity the lines of sight carve the prior's cap from).
    """

    vertices: np.ndarray
    faces: np.ndarray
    weight: float
    inside: Callable[[np.ndarray], np.ndarray]
    free_m: float = 0.0
    min_free: int = 2
    override: bool = False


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


def _band_voxels(ijk: np.ndarray, shape: tuple[int, int, int], connectivity: int = 1) -> np.ndarray:
    """The voxels ``ijk`` (n, 3) and their six face neighbours (``connectivity`` 3: all
    26) inside the grid ``shape``, each once, in lexicographic order, (m, 3) int64.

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
    mask = binary_dilation(mask, structure=generate_binary_structure(3, connectivity))
    return np.argwhere(mask).astype(np.int64) + start


# A voxel counts as observed when the scans' weights in it sum to at least this: a voxel
# touched only by the grazing edge of one scan holds noise, and its sign flips made
# sub-millimetre blisters on the bunny's ears that no face of the base mesh can follow.
MIN_WEIGHT = 0.01


def fill_unobserved(
    sdf: np.ndarray,
    observed: np.ndarray,
    *,
    outside: float,
    block: int = 4,
    sweeps: int = 30,
) -> np.ndarray:
    """The signed distances of unobserved voxels as the harmonic function that takes the
    observed voxels' values and ``outside`` beyond the grid.

    Solved by conjugate gradients on blocks of ``block``^3 voxels (the observed voxels
    of a block averaged), then ``sweeps`` Jacobi sweeps at full resolution, which smooth
    the blocks' steps: without them the zero set crossed the steps and made small handles
    in the bunny's fills.

    Parameters
    ----------
    sdf : (X, Y, Z) float32
    observed : (X, Y, Z) bool
    outside : float
        The value beyond the grid's faces (a positive distance: empty space).

    Returns
    -------
    (X, Y, Z) float32 : ``sdf`` where observed, the fill elsewhere.

    Notes
    -----
    Davis, Marschner, Garr and Levoy 2002, "Filling holes in complex surfaces using
    volumetric diffusion".
    """
    from scipy.ndimage import zoom

    shape = np.array(sdf.shape)
    cshape = -(-shape // block)
    pad = [(0, int(p)) for p in cshape * block - shape]
    values = np.pad(np.where(observed, sdf, 0.0).astype(np.float64), pad)
    seen = np.pad(observed, pad).astype(np.float64)

    def block_sum(a):
        return a.reshape(cshape[0], block, cshape[1], block, cshape[2], block).sum(axis=(1, 3, 5))

    count = block_sum(seen)
    coarse = np.where(count > 0, block_sum(values) / np.maximum(count, 1.0), 0.0)
    unknown = count == 0
    coarse[unknown] = _harmonic(coarse, unknown, outside)
    fine = zoom(coarse.astype(np.float32), block, order=1, grid_mode=True, mode="nearest")
    padded = np.pad(
        np.where(observed, sdf, fine[: shape[0], : shape[1], : shape[2]]).astype(np.float32),
        1,
        constant_values=outside,
    )
    inner, free = padded[1:-1, 1:-1, 1:-1], ~observed
    for _ in range(sweeps):
        mean = (
            padded[:-2, 1:-1, 1:-1] + padded[2:, 1:-1, 1:-1]
            + padded[1:-1, :-2, 1:-1] + padded[1:-1, 2:, 1:-1]
            + padded[1:-1, 1:-1, :-2] + padded[1:-1, 1:-1, 2:]
        ) / np.float32(6.0)  # fmt: skip
        inner[free] = mean[free]
    return inner.copy()


def _harmonic(known: np.ndarray, unknown: np.ndarray, outside: float) -> np.ndarray:
    """Values at the ``unknown`` cells (X, Y, Z) bool of the discrete harmonic function
    that equals ``known`` at the other cells and ``outside`` beyond the grid."""
    import scipy.sparse as sparse
    from scipy.sparse.linalg import cg

    index = -np.ones(unknown.shape, np.int64)
    cells = np.argwhere(unknown)
    n = len(cells)
    if n == 0:
        return np.zeros(0)
    index[unknown] = np.arange(n)
    rhs = np.zeros(n)
    rows, cols, data = [np.arange(n)], [np.arange(n)], [np.full(n, 6.0)]
    for axis in range(3):
        for step in (-1, 1):
            nb = cells.copy()
            nb[:, axis] += step
            inside = (nb[:, axis] >= 0) & (nb[:, axis] < unknown.shape[axis])
            rhs[~inside] += outside
            nb, mine = nb[inside], np.flatnonzero(inside)
            other = index[tuple(nb.T)]
            free = other >= 0
            rows.append(mine[free])
            cols.append(other[free])
            data.append(-np.ones(int(free.sum())))
            np.add.at(rhs, mine[~free], known[tuple(nb[~free].T)])
    matrix = sparse.csr_matrix(
        (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    solution, _ = cg(matrix, rhs, x0=np.full(n, outside), rtol=1e-6, maxiter=4000)
    return solution


# The grid's size at most (its arrays take some 30 bytes a voxel): a scan placed far off
# by its registration spanned a leaf's grid over 11 m, 59 billion voxels.
MAX_VOXELS = 4e8


def _too_big(scans, world_points, shape, voxel: float) -> str:
    """Why the grid would be too big, naming the scan farthest from the others."""
    centres = np.array([p.mean(axis=0) for p in world_points])
    middle = np.median(centres, axis=0)
    far = int(np.argmax(np.linalg.norm(centres - middle, axis=1)))
    extent = np.ptp(np.vstack([p.min(axis=0) for p in world_points] +
                              [p.max(axis=0) for p in world_points]), axis=0)  # fmt: skip
    return (
        f"merge: the scans span {extent[0]:.3g} x {extent[1]:.3g} x {extent[2]:.3g} m, "
        f"{np.prod(np.asarray(shape, float)):.3g} voxels of {1000 * voxel:.3g} mm, more than "
        f"{MAX_VOXELS:.0e}; {scans[far].name} lies "
        f"{np.linalg.norm(centres[far] - middle):.3g} m from the others' centre (a pose its "
        "registration got wrong? see reconstruct/registration.json), or the voxel is too "
        "small for the object (--voxel-mm)"
    )


def merge_scans(
    scans: Sequence[RangeGrid],
    world_from_scans: Sequence[np.ndarray],
    *,
    voxel_m: float | None = None,
    truncation_voxels: float = 4.0,
    fill_holes: bool = True,
    clip: Callable[[np.ndarray], np.ndarray] | None = None,
    prior: SurfacePrior | None = None,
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
    fill_holes : bool
        Fill what no scan saw by volumetric diffusion (:func:`fill_unobserved`): the
        surface comes out closed. Otherwise unobserved cubes are left out and the
        surface has holes there.
    clip : callable, optional
        ``clip(points_world (n, 3)) -> (n,)``: a lower bound on the signed distance at
        voxel centres (metres, positive outside), applied after the fill: the surface
        stays inside the region where it is negative (the photo geometry's visual hull).
    prior : SurfacePrior, optional
        The surface where no scan saw, instead of the diffusion's fill (``fill_holes``
        is then moot); the filled fraction is still the part no scan saw.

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
    extent = world_points + ([prior.vertices] if prior is not None else [])
    lo = np.min([p.min(axis=0) for p in extent], axis=0) - 2 * trunc
    hi = np.max([p.max(axis=0) for p in extent], axis=0) + 2 * trunc
    shape = tuple(np.ceil((hi - lo) / voxel).astype(int) + 1)
    if float(np.prod(np.asarray(shape, float))) > MAX_VOXELS:
        raise ReconstructError(_too_big(scans, world_points, shape, voxel))
    sum_wd = np.zeros(shape, np.float32)
    sum_w = np.zeros(shape, np.float32)
    free = np.zeros(shape, np.uint8) if prior is not None and prior.free_m > trunc else None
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
        if free is not None:
            _count_free(free, points[used], sight, lo, voxel, trunc, prior.free_m)
        if progress is not None:
            progress(k + 1, len(scans), f"merged {scan.name}")
    if prior is not None:
        _close_band_holes(sum_wd, sum_w)
    seen = sum_w >= MIN_WEIGHT
    if not np.any(seen):
        raise ReconstructError("merge: no voxel was observed by any scan")
    if prior is not None:
        _vote_prior(sum_wd, sum_w, lo, voxel, steps, prior)
    observed = sum_w >= MIN_WEIGHT
    sdf = np.where(observed, sum_wd / np.maximum(sum_w, 1e-12), trunc).astype(np.float32)
    if prior is not None:
        _fill_from_prior(sdf, observed, lo, voxel, trunc, prior.inside)
        if free is not None:
            sdf[(free >= prior.min_free) & ~seen] = trunc
            del free
        # Closed pockets of empty space inside the solid are the work of a few wrong
        # depths' lines of sight (a photo sees no inside): filled, as the hull's are.
        from scipy.ndimage import binary_fill_holes

        pocket = binary_fill_holes(sdf < 0) & (sdf >= 0)
        sdf[pocket] = -trunc
        del pocket
        mask = None
    elif fill_holes:
        sdf = fill_unobserved(sdf, observed, outside=trunc)
        mask = None
    else:
        # Only cubes whose eight corners were all observed: holes stay holes here (the
        # clean-up closes the small ones), and no surface appears between an observed
        # voxel behind the surface and an unobserved one (filled with +trunc).
        mask = cube_mask(observed)
    if clip is not None:
        _apply_clip(sdf, lo, voxel, clip)
    if prior is not None:
        _tidy_solid(sdf)
    try:
        verts, faces, _, _ = marching_cubes(sdf, level=0.0, mask=mask)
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
    # A marching-cubes vertex lies on the edge between two voxels: it was seen when both
    # were.
    lo_ijk = np.clip(np.floor(verts).astype(int), 0, np.array(shape) - 1)
    hi_ijk = np.clip(np.ceil(verts).astype(int), 0, np.array(shape) - 1)
    by_scans = seen[tuple(lo_ijk.T)] & seen[tuple(hi_ijk.T)]
    area = np.linalg.norm(normal, axis=1)
    unseen = ~np.all(by_scans[faces], axis=1)
    filled = float(area[unseen].sum() / max(area.sum(), 1e-300))
    if fill_holes or prior is not None:
        # Only the diffusion's fill is a membrane to smooth; the prior's is a surface.
        free = ~(observed[tuple(lo_ijk.T)] & observed[tuple(hi_ijk.T)])
        vertices = _smooth_unseen(vertices, faces, free)
    return MergeResult(vertices, faces, voxel, int(observed.sum()), filled)


def _vote_prior(sum_wd, sum_w, lo, voxel: float, steps: np.ndarray, prior: SurfacePrior) -> None:
    """The prior's signed distance voted, with its weight, into the voxels within the
    band (``steps`` along its vertex normals) of its surface (in place)."""
    from scipy.ndimage import binary_dilation, generate_binary_structure

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(prior.vertices), o3d.utility.Vector3iVector(prior.faces)
    )
    # The band is marked along the vertex normals: edges longer than two voxels would
    # leave gaps the one-voxel dilation does not close (a marching-cubes hull has none).
    for _ in range(8):
        tri = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)]
        if np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)) <= 2 * voxel:
            break
        mesh = mesh.subdivide_midpoint(1)
    mesh.compute_vertex_normals()
    vertices, normals = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    shape = np.array(sum_w.shape)
    band = np.zeros(sum_w.shape, bool)
    # In blocks of vertices: a hull of a million vertices has 17 million band points.
    for start in range(0, len(normals), 200_000):
        v, n = vertices[start : start + 200_000], normals[start : start + 200_000]
        along = (v[:, None, :] + steps[None, :, None] * n[:, None, :]).reshape(-1, 3)
        ijk = np.rint((along - lo) / voxel).astype(np.int64)
        band[tuple(ijk[np.all((ijk >= 0) & (ijk < shape), axis=1)].T)] = True
    band = binary_dilation(band, structure=generate_binary_structure(3, 1))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    trunc = float(steps[-1])
    ijk = np.argwhere(band)
    for start in range(0, len(ijk), 2_000_000):
        block = ijk[start : start + 2_000_000]
        d = scene.compute_signed_distance(
            o3d.core.Tensor((lo + block * voxel).astype(np.float32))
        ).numpy()
        ok = np.abs(d) <= trunc
        if not prior.override:
            # Only where the grids fell silent: beside a grid's weak edge a blend of two
            # surfaces a few voxels apart crosses zero between them (a bubble).
            ok &= sum_w[tuple(block.T)] < MIN_WEIGHT
        index = tuple(block[ok].T)
        sum_wd[index] = prior.weight * d[ok]
        sum_w[index] = prior.weight


def _tidy_solid(sdf) -> None:
    """The solid (``sdf`` < 0) cut to its largest piece, closed by a voxel, its cavities
    filled and its field smoothed by a Gaussian of 0.7 voxel, in place: as the hull's
    (:func:`reconstruct._hull.tidy_field`), for the handles that a few lines of sight
    through a cap leave."""
    from scipy import ndimage

    from ._hull import largest_piece, smoothed_solid

    cross = ndimage.generate_binary_structure(3, 1)
    piece = ndimage.binary_fill_holes(ndimage.binary_closing(largest_piece(sdf < 0), cross))
    sdf[...] = smoothed_solid(piece, sdf, 1e-6)


def _close_band_holes(sum_wd, sum_w) -> None:
    """The voxels no line of sight voted in but beside ones that were, given the mean of
    their 3 x 3 x 3 neighbourhood (in place): a depth map's lines of sight pass more than
    a voxel apart, and the prior would vote in the holes between them (without a prior
    the diffusion fills them)."""
    from scipy.ndimage import uniform_filter

    hole = sum_w < MIN_WEIGHT
    w = uniform_filter(sum_w, size=3)
    hole &= w >= MIN_WEIGHT
    sum_w[hole] = w[hole]
    del w
    wd = uniform_filter(sum_wd, size=3)
    sum_wd[hole] = wd[hole]


def _count_free(free, points, sight, lo, voxel: float, trunc: float, free_m: float) -> None:
    """One more count (in place, saturating) in the voxels that the lines of sight of one
    grid's samples (``points`` (n, 3) world, ``sight`` (n, 3) towards the sensor) cross
    from the band's edge to ``free_m`` in front of them, and their neighbours:
    neighbouring lines of sight pass more than a voxel apart."""
    marks = [
        np.rint((points + t * sight - lo) / voxel).astype(np.int64)
        for t in np.arange(trunc, free_m + 0.5 * voxel, 0.5 * voxel)
    ]
    if not marks:
        return
    # Dilated over all 26 neighbours: a voxel diagonal to the marks is as empty.
    ijk = _band_voxels(np.concatenate(marks), free.shape, connectivity=3)
    flat = np.ravel_multi_index(ijk.T, free.shape)
    view = free.reshape(-1)
    view[flat] = np.minimum(view[flat], 254) + 1


def _slab_centres(shape: tuple[int, int, int], lo: np.ndarray, voxel: float):
    """For each x index ``i`` of a grid, ``(i, centres)``: the world centres (ny * nz, 3)
    of its slab of voxels, row-major (the centres of a whole grid would take 24 bytes a
    voxel)."""
    _, ny, nz = shape
    j, k = np.meshgrid(np.arange(ny), np.arange(nz), indexing="ij")
    for i in range(shape[0]):
        yield i, lo + np.stack([np.full(j.size, i), j.ravel(), k.ravel()], 1) * voxel


def _fill_from_prior(sdf, observed, lo, voxel: float, trunc: float, inside) -> None:
    """The voxels nothing voted in (far from every surface) set to -trunc inside the
    prior and +trunc outside it, a slab of x at a time (in place)."""
    for i, centres in _slab_centres(sdf.shape, lo, voxel):
        free = ~observed[i].ravel()
        if free.any():
            row = sdf[i].ravel()
            row[free] = np.where(inside(centres[free]), -trunc, trunc)
            sdf[i] = row.reshape(sdf.shape[1:])


def _apply_clip(sdf: np.ndarray, lo: np.ndarray, voxel: float, clip) -> None:
    """``sdf`` (X, Y, Z) raised in place to ``clip`` at its voxel centres, a slab of x at a
    time."""
    for i, centres in _slab_centres(sdf.shape, lo, voxel):
        bound = np.asarray(clip(centres), np.float64).reshape(sdf.shape[1:])
        sdf[i] = np.maximum(sdf[i], np.minimum(bound, np.float32(3e38)))


def _smooth_unseen(
    vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, *, iterations: int = 20
) -> np.ndarray:
    """The ``free`` vertices moved towards their neighbours' mean (a membrane, the seen
    vertices fixed): the fill's zero set carries ripples of half a millimetre from its
    coarse solve, and the base mesh folds over a ripple narrower than its faces."""
    from rigs import unique_edges

    edges, _ = unique_edges(faces)
    count = np.bincount(edges.ravel(), minlength=len(vertices)).astype(np.float64)
    out = vertices.copy()
    moving = free & (count > 0)
    for _ in range(iterations):
        total = np.zeros_like(out)
        np.add.at(total, edges[:, 0], out[edges[:, 1]])
        np.add.at(total, edges[:, 1], out[edges[:, 0]])
        out[moving] = 0.5 * out[moving] + 0.5 * total[moving] / count[moving, None]
    return out
