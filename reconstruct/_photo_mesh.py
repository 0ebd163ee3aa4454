"""Geometry from photographs: silhouettes, a visual hull, plane-sweep depth maps fused
by the scans' volumetric merge.

A session without a range scanner still has what the scans would give: the photos'
outlines against a dark backdrop, and the texture between them. The outlines bound the
object (its visual hull, :func:`reconstruct._hull.carve_visual_hull`), but the hull
cannot see a concavity (a torus's saddle, the space between a dinosaur's legs seen from
above) nor where the object stands on a platform as bright as itself. The texture can:
each photo's depth along its pixels' rays is found by a plane sweep (normalised cross
correlation of a small window against the nearest photos, warped through each depth
hypothesis), searched only between the hull's near and far sides on that ray. A sweep's
false peaks are many (on a simulated blob, 10 % of the depths lay over 2 mm off), and
rarely found twice: a depth is kept where two neighbouring photos' depth maps agree
with it (:func:`consistent_depths`), then smoothed as the scans are. The depth maps are
range grids with the camera as sensor, so the volumetric merge that fuses the scans
(:func:`reconstruct._merge.merge_scans`, Curless and Levoy 1996) fuses them too, with
the hull as its prior (:class:`reconstruct._merge.SurfacePrior`): where no depth was
kept the surface is the hull's, and where the depths lie deeper than the hull their
lines of sight carve its cap away. The field is clipped by the hull's, so nothing fused
lies outside what every outline allows. On the simulated blob the dimple the hull caps
came out, and the held-out light field on the surface rose from 24.4 to 26.7 dB.

Frames: ``world`` is the cameras' frame (``reconstruct/cameras.json``); pixel centres
at integers. Metres.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from rigs import CameraIntrinsics

from ._contours import half_coverage_mask
from ._errors import ReconstructError
from ._hull import Hull, carve_visual_hull
from ._scans import RangeGrid, smooth_ranges

__all__ = [
    "PhotoMeshOptions", "PhotoMeshResult", "consistent_depths", "find_bounds",
    "outside_distance", "photo_mesh", "silhouette", "silhouettes",
]  # fmt: skip

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class PhotoMeshOptions:
    """Settings of :func:`photo_mesh` (the stage's config maps onto these).

    Attributes
    ----------
    background_level : int
        Grey level at or below which a pixel is backdrop.
    voxel_m : float
        Finest voxel of the hull and of the merge.
    hull_levels : int
        Coarse-to-fine levels of the carving.
    tolerance_px : float
        A voxel this close outside a silhouette survives (pose errors).
    floor_z : float or None
        World height of the platform's top: the object is cut there (what lies below is
        the platform). None: no floor.
    refine : bool
        Depth maps and fusion after the hull (off: the hull's mesh is the result).
    neighbours : int
        Photos each depth map is matched against (nearest viewing directions).
    window_px : int
        Side of the correlation window (odd).
    depth_step_m : float
        Step of the depth hypotheses along each ray.
    max_depth_m : float
        Longest stretch of a ray searched behind the hull's near side.
    min_ncc : float
        Depths whose correlation (mean over the best half of the neighbours) is lower
        are left out.
    holes_pct : float
        Backdrop-dark holes inside a silhouette smaller than this percentage of its area
        are filled (see :func:`silhouettes`).
    smooth_px : int
        Side of the median filter over each silhouette (odd; 0 or 1: none).
    max_misses : int
        Views that may see a voxel off their silhouette before it is carved
        (:func:`carve_visual_hull`).
    hull_weight : float
        The hull's vote in the fusion of the depth maps, where they fall silent
        (:class:`reconstruct._merge.SurfacePrior`; a depth sample weighs up to 1). 0:
        no vote, the gaps closed by diffusion.
    agree_m : float
        A depth is kept where two neighbours' depth maps agree with it this closely
        (:func:`consistent_depths`).
    smooth_cells : int
        Each depth map's depths moved onto a quadric over this many cells around them
        before the fusion (:func:`reconstruct._scans.smooth_ranges`; 0: none).
    """

    background_level: int = 0
    voxel_m: float = 0.0005
    hull_levels: int = 5
    tolerance_px: float = 0.5
    floor_z: float | None = None
    refine: bool = True
    neighbours: int = 4
    window_px: int = 7
    depth_step_m: float = 0.0002
    max_depth_m: float = 0.03
    min_ncc: float = 0.6
    holes_pct: float = 1.0
    smooth_px: int = 5
    max_misses: int = 0
    hull_weight: float = 0.1
    agree_m: float = 0.0005
    smooth_cells: int = 3


@dataclass(frozen=True)
class PhotoMeshResult:
    """A mesh from photos, world frame.

    Attributes
    ----------
    vertices : (v, 3) float64, metres
    faces : (f, 3) int64
    hull : Hull
    hull_vertices, hull_faces : the hull's own mesh
    depth_samples : int
        Depths kept over all depth maps.
    timings : dict of seconds per step
    """

    vertices: np.ndarray
    faces: np.ndarray
    hull: Hull
    hull_vertices: np.ndarray
    hull_faces: np.ndarray
    depth_samples: int
    filled_fraction: float
    timings: dict


def silhouettes(
    grey: np.ndarray,
    level: int,
    names: Sequence[str],
    *,
    holes_pct: float = 0.0,
    smooth_px: int = 0,
) -> np.ndarray:
    """The photos' foreground (n, h, w) bool by half coverage over the backdrop level.

    A real object's photo has pixels as dark as the backdrop inside its outline (shadows,
    dark paint): 50 to 150 holes per templeRing photo, most under 10 pixels. Each would
    carve a tunnel through the hull along its ray, and a surface with thousands of
    handles cannot be decimated to a base mesh. Holes smaller than ``holes_pct`` of the
    silhouette's area are filled (the temple's see-through gaps between columns are
    over 5 %, kept); a ``smooth_px`` median then takes the outline's single-pixel
    ragged edge, which leaves voxel-sized tunnels between neighbouring views' grooves.

    Raises
    ------
    ReconstructError
        Naming the photos whose silhouette is empty or the whole frame: the backdrop
        level does not fit them.
    """
    masks = np.array([silhouette(g, level, holes_pct=holes_pct, smooth_px=smooth_px) for g in grey])
    fraction = masks.reshape(len(masks), -1).mean(axis=1)
    empty = [n for n, f in zip(names, fraction, strict=True) if f == 0.0]
    full = [n for n, f in zip(names, fraction, strict=True) if f >= 0.995]
    if empty or full:
        what = []
        if empty:
            what.append(f"no pixel above it in {', '.join(empty[:5])}")
        if full:
            what.append(f"nearly every pixel above it in {', '.join(full[:5])}")
        raise ReconstructError(
            f"background level {level}: expected the object against a darker backdrop, "
            f"found {' and '.join(what)} (set --backdrop-level to a grey level between "
            "the backdrop's and the object's)"
        )
    return masks


def silhouette(grey: np.ndarray, level: int, *, holes_pct: float = 0.0, smooth_px: int = 0):
    """One photo's foreground (h, w) bool, as :func:`silhouettes` finds it.

    Parameters
    ----------
    grey : (h, w) uint8, sRGB grey levels
    level : int
        Grey level at or below which a pixel is backdrop.
    holes_pct : float
        Holes inside the silhouette smaller than this percentage of its area are filled.
    smooth_px : int
        Side of a median filter over the mask (odd; 0 or 1: none).
    """
    import cv2

    mask = half_coverage_mask(grey, level)
    if holes_pct > 0:
        n, label, stats, _ = cv2.connectedComponentsWithStats(
            (~mask).astype(np.uint8), connectivity=4
        )
        x, y, w, h, area = stats.T
        height, width = mask.shape
        small = (x > 0) & (y > 0) & (x + w < width) & (y + h < height)  # not the backdrop
        small &= area < holes_pct / 100 * np.count_nonzero(mask)
        small[0] = False  # the label of the foreground itself
        mask = mask | small[label]
    if smooth_px > 1:
        mask = cv2.medianBlur(mask.astype(np.uint8) * 255, smooth_px) > 127
    return mask


def _cone_centre(world_from_cam: np.ndarray) -> np.ndarray:
    """The point nearest every optical axis (least squares), (3,)."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for T in world_from_cam:
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ T[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


def _min_views(n: int) -> int:
    """Photos that must frame a voxel for it to count: half of them (a turntable's
    ring frames the object in every photo; what only a few frame is the room)."""
    return max(1, n // 2)


def find_bounds(masks, intrinsics, world_from_cam, *, floor_z=None, max_misses=0) -> np.ndarray:
    """A box (2, 3) holding the visual hull: a coarse carving of a cube about the point
    the cameras look at, half the median camera distance wide each way, shrunk to what
    survives plus two coarse cells."""
    centre = _cone_centre(world_from_cam)
    distance = float(np.median(np.linalg.norm(world_from_cam[:, :3, 3] - centre, axis=1)))
    box = np.array([centre - 0.5 * distance, centre + 0.5 * distance])
    if floor_z is not None:
        box[0, 2] = max(box[0, 2], floor_z)
    cell = float(np.max(box[1] - box[0])) / 64
    coarse = carve_visual_hull(
        masks, intrinsics, world_from_cam, box, voxel_m=cell, levels=3, tolerance_px=1.0,
        min_views=_min_views(len(masks)), max_misses=max_misses,
    )  # fmt: skip
    kept = np.argwhere(coarse.occupancy)
    if len(kept) == 0:
        raise ReconstructError(
            "photo-mesh: the silhouettes leave nothing in common (poses wrong, or the "
            "backdrop level makes the object vanish in some photo)"
        )
    lo = coarse.origin + (kept.min(axis=0) - 2) * cell
    hi = coarse.origin + (kept.max(axis=0) + 2) * cell
    bounds = np.array([np.maximum(lo, box[0]), np.minimum(hi, box[1])])
    if floor_z is not None:
        bounds[0, 2] = floor_z
    return bounds


def photo_mesh(
    grey: np.ndarray,
    names: Sequence[str],
    intrinsics: CameraIntrinsics,
    world_from_cam: np.ndarray,
    options: PhotoMeshOptions = PhotoMeshOptions(),
    progress: Progress | None = None,
) -> PhotoMeshResult:
    """The object's surface from placed photos.

    Parameters
    ----------
    grey : (n, h, w) uint8, sRGB grey levels
    names : n photo names (for messages)
    intrinsics : CameraIntrinsics, shared
    world_from_cam : (n, 4, 4) float64
    options : PhotoMeshOptions

    Returns
    -------
    PhotoMeshResult
    """
    import time

    from ._merge import SurfacePrior, merge_scans
    from ._mesh import clean_mesh

    timings = {}
    t0 = time.perf_counter()
    masks = silhouettes(grey, options.background_level, names, holes_pct=options.holes_pct,
                        smooth_px=options.smooth_px)  # fmt: skip
    cams = [intrinsics] * len(masks)
    bounds = find_bounds(masks, cams, world_from_cam, floor_z=options.floor_z,
                         max_misses=options.max_misses)  # fmt: skip
    hull = carve_visual_hull(
        masks, cams, world_from_cam, bounds, voxel_m=options.voxel_m,
        levels=options.hull_levels, tolerance_px=options.tolerance_px,
        min_views=_min_views(len(masks)), max_misses=options.max_misses, progress=progress,
    )  # fmt: skip
    hull_vertices, hull_faces = hull.mesh()
    timings["hull_s"] = round(time.perf_counter() - t0, 1)
    if not options.refine:
        return PhotoMeshResult(
            hull_vertices, hull_faces, hull, hull_vertices, hull_faces, 0, 0.0, timings
        )
    t0 = time.perf_counter()
    grids = depth_maps(grey, masks, intrinsics, world_from_cam, hull_vertices, hull_faces,
                       names, options, progress)  # fmt: skip
    grids = consistent_depths(grids, intrinsics, world_from_cam,
                              _neighbours(world_from_cam, options.neighbours + 2),
                              tolerance_m=options.agree_m)  # fmt: skip
    if options.smooth_cells > 0:
        grids = [None if g is None else smooth_ranges(g, options.smooth_cells)[0] for g in grids]
    timings["depth_maps_s"] = round(time.perf_counter() - t0, 1)
    kept = [(g, world_from_cam[k]) for k, g in enumerate(grids) if g is not None]
    if not kept:
        raise ReconstructError(
            f"photo-mesh: no depth map of the {len(grids)} photos kept 16 depths that a "
            "neighbour agrees with (too little texture, or the poses are off): run without "
            "--refine for the visual hull alone"
        )
    grids, poses = zip(*kept, strict=True)
    t0 = time.perf_counter()
    prior = None
    if options.hull_weight > 0:
        # A depth lies at most the sweep's span behind the hull's near side: its line of
        # sight is empty that far in front of it, through any cap of the hull.
        span = options.max_depth_m + 4 * options.depth_step_m
        prior = SurfacePrior(hull_vertices, hull_faces, options.hull_weight, hull.contains,
                             free_m=span)  # fmt: skip
    merged = merge_scans(
        list(grids), list(poses), voxel_m=options.voxel_m, fill_holes=True,
        clip=_hull_clip(hull, options.floor_z), prior=prior, progress=progress,
    )  # fmt: skip
    vertices, faces, _ = clean_mesh(merged.vertices, merged.faces)
    timings["fusion_s"] = round(time.perf_counter() - t0, 1)
    samples = int(sum(len(g.points_scan) for g in grids))
    return PhotoMeshResult(
        vertices, faces, hull, hull_vertices, hull_faces, samples, merged.filled_fraction, timings
    )


def _hull_clip(hull: Hull, floor_z: float | None):
    """The merge's clip: at world points (n, 3), a lower bound on the signed distance,
    the hull's (outside it, positive; at most ``_CLIP_VOXELS`` voxels), and the height
    below the floor."""
    field = outside_distance(hull.occupancy, _CLIP_VOXELS)
    voxel = hull.voxel_m

    def clip(points_world: np.ndarray) -> np.ndarray:
        ijk = np.rint((points_world - hull.origin) / voxel).astype(np.int64)
        on = np.all((ijk >= 0) & (ijk < hull.shape), axis=1)
        out = np.full(len(points_world), np.inf)
        out[on] = (field[tuple(ijk[on].T)].astype(np.float64) - 0.5) * voxel
        if floor_z is not None:
            out = np.maximum(out, floor_z - points_world[:, 2])
        return out

    return clip


# The clip's distances are exact up to this many voxels and capped there: the merge's
# field lies within its truncation (4 voxels), so a bound beyond it raises a voxel to
# the same sign, and a voxel next to a negative one lies within two voxels of the hull.
_CLIP_VOXELS = 8


def outside_distance(occupancy: np.ndarray, cap: int, *, slab: int = 32) -> np.ndarray:
    """Euclidean distance (voxels) from each free voxel to the nearest occupied one,
    exact below ``cap`` and ``cap`` beyond; -inf at occupied voxels. (X, Y, Z) float16.

    Computed a slab of x at a time with ``cap`` voxels of overlap on each side: a
    distance below ``cap`` has its nearest occupied voxel within the overlap, and a
    longer one, found from less of the grid, comes out no shorter. The exact transform
    of the whole grid at once took 12 GB (float64 distances and int32 indices, 20 bytes a
    voxel) on templeRing's 450 million voxels; this keeps 2 bytes a voxel.
    """
    from scipy.ndimage import distance_transform_edt

    nx = occupancy.shape[0]
    out = np.empty(occupancy.shape, np.float16)
    for i0 in range(0, nx, slab):
        i1 = min(i0 + slab, nx)
        a, b = max(i0 - cap, 0), min(i1 + cap, nx)
        block = occupancy[a:b]
        if not block.any():
            out[i0:i1] = cap
            continue
        d = distance_transform_edt(~block)[i0 - a : i1 - a]
        inside = block[i0 - a : i1 - a]
        out[i0:i1] = np.where(inside, -np.inf, np.minimum(d, cap))
    return out


def _neighbours(world_from_cam: np.ndarray, k: int) -> list[np.ndarray]:
    """For each photo, the ``k`` others with the nearest viewing directions."""
    d = world_from_cam[:, :3, 2]
    cos = d @ d.T
    np.fill_diagonal(cos, -np.inf)
    return [np.argsort(-row)[:k] for row in cos]


def depth_maps(grey, masks, intrinsics, world_from_cam, hull_vertices, hull_faces, names,
               options: PhotoMeshOptions, progress: Progress | None = None):  # fmt: skip
    """One range grid per photo (None where no depth passed), camera frame."""
    import open3d as o3d

    h, w = intrinsics.height, intrinsics.width
    v, u = np.mgrid[0:h, 0:w]
    rays = intrinsics.pixel_rays(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(hull_vertices.astype(np.float32)),
        o3d.core.Tensor(hull_faces.astype(np.uint32)),
    )
    images = np.asarray(grey, np.float32) / 255.0
    near = _neighbours(world_from_cam, options.neighbours)
    out = []
    for r in range(len(images)):
        grid = _depth_map(r, images, masks[r], rays, scene, intrinsics, world_from_cam,
                          near[r], names[r], options)  # fmt: skip
        out.append(grid)
        if progress is not None:
            kept = 0 if grid is None else len(grid.points_scan)
            progress(r + 1, len(images), f"depth map {names[r]}: {kept} depths")
    return out


def consistent_depths(grids, intrinsics, world_from_cam, neighbours, *, tolerance_m: float,
                      min_agree: int = 2):  # fmt: skip
    """The depths that the depth maps of at least ``min_agree`` of the ``neighbours``
    photos agree with: projected into a neighbour, the point lies within
    ``tolerance_m`` of that photo's own depth at its pixel (the geometric check of
    multi-view stereo fusion). A plane sweep's wrong peaks are rarely found twice.

    Measured on the simulated blob (48 photos, 0.3 mm voxels): of 607,000 depths, 10 %
    lay over 2 mm from the true surface and 7 % over 5 mm; of the 323,000 kept (6
    neighbours, 0.5 mm, 2 agreeing), 0.3 % and 0.3 %, median 0.12 mm.

    Parameters
    ----------
    grids : list of RangeGrid or None, camera frames (:func:`depth_maps`)
    intrinsics : CameraIntrinsics
    world_from_cam : (n, 4, 4) float64
    neighbours : list of (k,) int arrays

    Returns
    -------
    list of RangeGrid or None (None where fewer than 16 depths stay)
    """
    h, w = intrinsics.height, intrinsics.width
    depth = []
    for g in grids:
        z = np.full(h * w, np.nan)
        if g is not None:
            cells = g.grid_index >= 0
            z[cells] = g.points_scan[g.grid_index[cells], 2]
        depth.append(z)
    out = []
    for r, g in enumerate(grids):
        if g is None:
            out.append(None)
            continue
        world = g.points_scan @ world_from_cam[r][:3, :3].T + world_from_cam[r][:3, 3]
        agree = np.zeros(len(world), np.int64)
        for j in neighbours[r]:
            cam_from_world = np.linalg.inv(world_from_cam[j])
            p = world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            front = p[:, 2] > 0
            uv = np.rint(intrinsics.project(np.where(front[:, None], p, 1.0))).astype(np.int64)
            inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            theirs = np.full(len(world), np.nan)
            theirs[inside] = depth[j][uv[inside, 1] * w + uv[inside, 0]]
            agree += np.abs(theirs - p[:, 2]) < tolerance_m
        keep = agree >= min_agree
        if keep.sum() < 16:
            out.append(None)
            continue
        renumber = np.full(len(world), -1, np.int64)
        renumber[keep] = np.arange(int(keep.sum()))
        index = np.where(g.grid_index >= 0, renumber[np.maximum(g.grid_index, 0)], -1)
        out.append(RangeGrid(g.name, g.points_scan[keep], index, g.grid_shape, None))
    return out


def _hull_span(scene, origin_world, rays_world):
    """Near and far distances (n,) along rays through the hull (inf where missed)."""
    import open3d as o3d

    n = len(rays_world)
    o = np.broadcast_to(origin_world, (n, 3))
    first = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, rays_world], 1).astype(np.float32)))
    t0 = first["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t0)
    start = o + (t0[:, None] + 1e-4) * rays_world
    start[~hit] = o[~hit]
    second = scene.cast_rays(
        o3d.core.Tensor(np.concatenate([start, rays_world], 1).astype(np.float32))
    )
    t1 = t0 + 1e-4 + second["t_hit"].numpy().astype(np.float64)
    return t0, np.where(np.isfinite(t1), t1, t0)


def _ncc(ref_mean, ref_var, ref, warped, valid, window):
    """Windowed normalised cross-correlation (h, w) of ``ref`` with ``warped``."""
    import cv2

    size = (window, window)
    wv = np.where(valid, warped, 0.0).astype(np.float32)
    count = cv2.boxFilter(valid.astype(np.float32), -1, size)
    mw = cv2.boxFilter(wv, -1, size) / np.maximum(count, 1e-6)
    ww = cv2.boxFilter(wv * wv, -1, size) / np.maximum(count, 1e-6) - mw * mw
    rw = cv2.boxFilter(ref * wv, -1, size) / np.maximum(count, 1e-6) - ref_mean * mw
    score = rw / np.sqrt(np.maximum(ref_var * ww, 1e-10))
    return np.where((count > 0.99) & (ww > 1e-6), score, -1.0)


def _depth_map(r, images, mask, rays, scene, intrinsics, world_from_cam, others, name, options):
    """The plane sweep of photo ``r``: depths along its pixels' rays between the hull's
    near side and ``max_depth_m`` behind it (or the far side), kept where the best
    half of the neighbours correlate above ``min_ncc``. Coarse to fine: steps of four
    ``depth_step_m`` over the whole span, then single steps about the best."""
    import cv2

    h, w = intrinsics.height, intrinsics.width
    T = world_from_cam[r]
    rays_world = rays @ T[:3, :3].T
    t_near, t_far = _hull_span(scene, T[:3, 3], rays_world)
    pick = np.flatnonzero(mask.ravel() & np.isfinite(t_near))
    if len(pick) == 0:
        return None
    coarse = 4 * options.depth_step_m
    margin = coarse + 0.001
    start = t_near[pick] - margin
    stop = np.minimum(t_far[pick], t_near[pick] + options.max_depth_m) + margin
    if options.floor_z is not None:
        # The platform is searched too, up to its top: a pixel that sees it finds its
        # best match there (and is dropped below), not a false one in the hull above it
        # (a checkerboard matches itself a period off).
        dz = rays_world[pick, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(dz < 0, (options.floor_z - T[2, 3]) / dz, np.inf)
        stop = np.where(np.isfinite(t_floor), np.maximum(stop, t_floor + margin), stop)
    # Work on the picked pixels' bounding box (the object fills a part of the frame).
    pv, pu = np.divmod(pick, w)
    half = options.window_px
    r0, r1 = max(pv.min() - half, 0), min(pv.max() + half + 1, h)
    c0, c1 = max(pu.min() - half, 0), min(pu.max() + half + 1, w)
    ref = np.ascontiguousarray(images[r][r0:r1, c0:c1])
    win = (options.window_px, options.window_px)
    ref_mean = cv2.boxFilter(ref, -1, win)
    ref_var = cv2.boxFilter(ref * ref, -1, win) - ref_mean * ref_mean
    sweep = _Sweep(
        images, others, [np.linalg.inv(world_from_cam[j]) for j in others], intrinsics,
        ref, ref_mean, ref_var, (pv - r0) * (c1 - c0) + (pu - c0), T[:3, 3],
        rays_world[pick], options.window_px,
    )  # fmt: skip
    t, _ = sweep.run(start, stop, coarse)
    found = np.isfinite(t)
    t = np.where(found, t, start)
    lo = np.maximum(t - 2 * coarse, start)
    # A pixel without a coarse peak is left out of the fine pass (its span is empty).
    hi = np.where(found, np.minimum(t + 2 * coarse, stop), lo - 1.0)
    t, best = sweep.run(lo, hi, options.depth_step_m)
    good = np.isfinite(t) & (best >= options.min_ncc)
    points_cam = t[good, None] * rays[pick][good]
    kept_pixels = pick[good]
    if options.floor_z is not None:
        z_world = (points_cam @ T[:3, :3].T + T[:3, 3])[:, 2]
        above = z_world > options.floor_z + max(2 * options.voxel_m, 0.001)
        points_cam, kept_pixels = points_cam[above], kept_pixels[above]
    if len(points_cam) < 16:
        return None
    index = np.full(h * w, -1, np.int64)
    index[kept_pixels] = np.arange(len(kept_pixels))
    return RangeGrid(name, points_cam, index, (h, w), None)


@dataclass
class _Sweep:
    """The correlation of one photo's picked pixels with its neighbours, at given ray
    distances."""

    images: np.ndarray
    others: np.ndarray
    cam_from_world: list
    intrinsics: CameraIntrinsics
    ref: np.ndarray
    ref_mean: np.ndarray
    ref_var: np.ndarray
    local: np.ndarray  # (k,) picked pixels in the crop, flat
    centre: np.ndarray  # (3,) camera centre, world
    rays_world: np.ndarray  # (k, 3)
    window: int

    def score(self, t: np.ndarray, live: np.ndarray) -> np.ndarray:
        """Mean correlation over the best half of the neighbours, (k,), -1 where dead."""
        import cv2

        h, w = self.intrinsics.height, self.intrinsics.width
        points = self.centre + t[:, None] * self.rays_world
        per_view = []
        for j, cfw in zip(self.others, self.cam_from_world, strict=True):
            cam = points @ cfw[:3, :3].T + cfw[:3, 3]
            ok = (cam[:, 2] > 0) & live
            uv = self.intrinsics.project(np.where(ok[:, None], cam, 1.0))
            mx = np.full(self.ref.shape, -10.0, np.float32)
            my = np.full(self.ref.shape, -10.0, np.float32)
            mx.ravel()[self.local[ok]] = uv[ok, 0]
            my.ravel()[self.local[ok]] = uv[ok, 1]
            warped = cv2.remap(self.images[j], mx, my, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)  # fmt: skip
            valid = (warped >= 0) & (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
            ncc = _ncc(self.ref_mean, self.ref_var, self.ref, warped, valid, self.window)
            per_view.append(ncc.ravel()[self.local])
        keep = max(1, len(per_view) // 2)
        best = np.sort(np.array(per_view), axis=0)[-keep:]
        return np.where(live, best.mean(axis=0), -1.0)

    def run(self, start: np.ndarray, stop: np.ndarray, step: float):
        """Best ray distance (k,) between ``start`` and ``stop`` in steps of ``step``,
        refined by a parabola through the best score and its neighbours (NaN at the
        span's ends: no peak inside), and that score (k,)."""
        steps = int(np.ceil(max(float(np.max(stop - start)), 0.0) / step)) + 1
        scores = np.full((steps, len(start)), -1.0, np.float32)
        for k in range(steps):
            t = start + k * step
            scores[k] = self.score(t, t <= stop)
        best_k = np.argmax(scores, axis=0)
        rows = np.arange(len(start))
        s1 = scores[best_k, rows].astype(np.float64)
        s0 = scores[np.maximum(best_k - 1, 0), rows].astype(np.float64)
        s2 = scores[np.minimum(best_k + 1, steps - 1), rows].astype(np.float64)
        last = np.floor(np.maximum(stop - start, -step) / step).astype(np.int64)
        inner = (best_k > 0) & (best_k < last)
        curvature = s0 - 2 * s1 + s2
        safe = np.where(curvature < 0, curvature, -1.0)
        shift = np.where(inner & (curvature < 0), 0.5 * (s0 - s2) / safe, 0.0)
        t = start + (best_k + np.clip(shift, -0.5, 0.5)) * step
        return np.where(inner, t, np.nan), s1
