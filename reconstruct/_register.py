"""Range-scan registration: priors, coarse global registration, pairwise ICP, pose graph.

1. Every scan is prepared twice: a coarse cloud (voxel-downsampled, with normals) for
   finding the alignment, and its full-resolution trusted samples (away from grid edges,
   not grazing) with grid normals for the final fit.
2. Scans join the registered set one at a time, the anchor first: each round, the
   pending scan that ICP (from its prior) fits best to the registered union joins it.
   When no prior fits, FPFH features + RANSAC find a coarse pose first. A candidate must
   also leave free the space the scanners saw through (below); a scan that still does not
   fit is reported as failed, never placed.
3. Every overlapping pair is refined by ICP at full resolution and the relative poses
   go into a pose graph, optimised with the anchor fixed (multiway registration).

The final pairwise fit is point-to-point on full-resolution samples: point-to-plane
converges faster from far away (used for the coarse stages), but on the Stanford bunny
its optimum sits 0.3 degrees from the published alignment, point-to-point's within 0.16
(measured: see the README and ``tests/bench/bench_register.py``).

Free space: on a smooth object a wrong pose can overlap the registered scans as well as
the right one. On the simulated blob (ten scans 60 degrees apart), FPFH + RANSAC poses
110-160 degrees off covered 0.33 of their points, the true neighbour 0.24, so no fitness
threshold separates them (the previous threshold, 0.35, placed none of the nine scans). A
wrong pose puts surface where another scanner saw through to a surface farther away:
6-22 % of such points against at most 0.6 % for right poses on the blob and on the bunny
mesh scanned in the simulator, 2-3 % on the real bunny (a thin part another scanner missed
at grazing incidence). Candidates are ranked by fitness discounted by that fraction.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.spatial import cKDTree

from ._scans import RangeGrid, edge_distance, grid_normals, sample_weights, sight_directions

__all__ = ["PreparedScan", "RegistrationOptions", "ScanPose", "prepare_scan", "register_scans"]

_reg = o3d.pipelines.registration


@dataclass(frozen=True)
class RegistrationOptions:
    """Registration settings (lengths in metres).

    Attributes
    ----------
    coarse_voxel_m : float or None
        Voxel of the coarse clouds; default: 4 x the median sample spacing.
    fine_method : {"point-to-point", "point-to-plane"}
        ICP of the final pairwise fits.
    fine_schedule : tuple of float
        Correspondence distances of the final pairwise fits, in sample spacings, coarse to
        fine (one entry: single-scale ICP).
    edge_cells : float
        Samples closer than this to a grid edge are left out of the fine fit.
    min_cos : float
        Samples more grazing than this (cosine to the line of sight) are left out.
    min_fitness : float
        A scan joins only if at least this fraction of its coarse points lie within two
        sample spacings of the registered scans' samples after ICP.
    accept_prior_fitness : float
        Below this, ICP from the priors is not trusted and FPFH + RANSAC is tried too.
    normal_cells : int
        Side of the grid windows over which the normals of the free-space test are
        fitted (odd).
    free_space_voxels : float
        A point nearer a scanner than the surface that scanner saw along the same line of
        sight, by more than this many coarse voxels, lies in space it saw through.
    max_free_space : float
        A candidate pose is rejected if more than this fraction of the points it and the
        registered scans show each other (its own in their views, theirs in its view)
        lie in space seen through; below, its fitness is discounted in proportion.
    graph_rounds : int
        Rounds of pairwise ICP + pose graph (each starts from the last one's poses).
    min_overlap : float
        A pair gets a pose-graph edge when this fraction of one scan's trusted samples
        lies within 4 sample spacings of the other's.
    """

    coarse_voxel_m: float | None = None
    fine_method: str = "point-to-point"
    fine_schedule: tuple = (2.0, 1.0)
    edge_cells: float = 3.0
    min_cos: float = 0.3
    min_fitness: float = 0.15
    accept_prior_fitness: float = 0.5
    normal_cells: int = 7
    free_space_voxels: float = 1.0
    max_free_space: float = 0.1
    graph_rounds: int = 1
    min_overlap: float = 0.2


@dataclass(frozen=True)
class _SightIndex:
    """Where a scanner looked: its samples by line of sight, and how far each one was.

    A line of sight is a unit direction from the sensor (perspective) or a position
    across the parallel rays (orthographic); ``depth`` grows away from the sensor.
    """

    model: str
    vector: np.ndarray
    tree: cKDTree | None
    depth: np.ndarray | None
    tolerance: float

    def coordinates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lines of sight and depths of scanner-frame points."""
        if self.model == "orthographic":
            d = self.vector / np.linalg.norm(self.vector)
            along = points @ d
            return points - along[:, None] * d, -along
        offset = points - self.vector
        depth = np.linalg.norm(offset, axis=1)
        return offset / np.maximum(depth, 1e-30)[:, None], depth


@dataclass(frozen=True)
class PreparedScan:
    """A scan ready for registration: coarse and fine open3d clouds (scanner frame).

    ``sight`` indexes the lines of sight of the samples inside continuous surface and
    ``probe`` holds those samples voxel-downsampled (for the free-space test).
    """

    name: str
    coarse: o3d.geometry.PointCloud
    fine: o3d.geometry.PointCloud
    spacing_m: float
    prior: np.ndarray | None
    sight: _SightIndex | None = None
    probe: np.ndarray | None = None


@dataclass(frozen=True)
class ScanPose:
    """Registration result of one scan.

    Attributes
    ----------
    name : str
    world_from_scan : (4, 4) float64 or None
        None when the scan could not be registered.
    fitness : float
        Fraction of its fine samples within the inlier distance of the other scans.
    inlier_rmse_m : float
    status : str
        ``"ok"``, or why it failed (``"failed: no overlap found"``).
    how : str
        ``"anchor"``, ``"prior"`` (ICP from its prior) or ``"global"`` (FPFH + RANSAC).
    """

    name: str
    world_from_scan: np.ndarray | None
    fitness: float
    inlier_rmse_m: float
    status: str
    how: str


def _spacing(points: np.ndarray, grid: np.ndarray) -> float:
    valid = (grid[:, :-1] >= 0) & (grid[:, 1:] >= 0)
    a = points[grid[:, :-1][valid]]
    b = points[grid[:, 1:][valid]]
    return float(np.median(np.linalg.norm(a - b, axis=1)))


def _grid_image(scan: RangeGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols) cell -> sample index, validity, and (rows, cols, 3) positions (0 if none)."""
    g = scan.grid()
    valid = g >= 0
    p = np.zeros(g.shape + (3,))
    p[valid] = scan.points_scan[g[valid]]
    return g, valid, p


def _fitted_normals(scan: RangeGrid, cells: int) -> np.ndarray:
    """Normals of planes fitted to the samples of ``cells`` x ``cells`` grid windows.

    Facing the sensor; NaN where fewer than 60 % of the window's cells hold a sample.
    """
    g, valid, p = _grid_image(scan)

    def box(a):
        return ndimage.uniform_filter(a, size=cells, mode="constant")

    share = box(valid.astype(float))
    mean = np.stack([box(p[..., a]) for a in range(3)], -1)
    second = np.empty(g.shape + (3, 3))
    for a in range(3):
        for b in range(a, 3):
            second[..., a, b] = second[..., b, a] = box(p[..., a] * p[..., b])
    ok = valid & (share >= 0.6)
    m = mean[ok] / share[ok][:, None]
    covariance = second[ok] / share[ok][:, None, None] - m[:, :, None] * m[:, None, :]
    out = np.full((len(scan.points_scan), 3), np.nan)
    out[g[ok]] = np.linalg.eigh(covariance)[1][..., 0]
    flip = np.einsum("ij,ij->i", out, sight_directions(scan)) < 0
    out[flip] *= -1
    return out


def _solid(scan: RangeGrid, cos: np.ndarray, spacing: float, min_cos: float) -> np.ndarray:
    """Samples inside continuous surface: their four grid neighbours present and near
    (no depth jump), not grazing.

    Next to an outline or an occluding edge a scanner misses the grazing near surface and
    sees past it, so only these samples say which space was seen through.
    """
    g, valid, p = _grid_image(scan)
    ok = np.zeros(g.shape, bool)
    ok[1:-1, 1:-1] = valid[1:-1, 1:-1]
    for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
        other = np.roll(valid, shift, axis=axis)
        gap = np.linalg.norm(p - np.roll(p, shift, axis=axis), axis=2)
        ok &= other & (gap < 5 * spacing)
    out = np.zeros(len(scan.points_scan), bool)
    out[g[ok]] = True
    return out & (cos >= min_cos)


def _sight_index(scan: RangeGrid, solid: np.ndarray) -> _SightIndex:
    model = "orthographic" if scan.sensor_model == "orthographic" else "perspective"
    index = _SightIndex(model, np.asarray(scan.sensor_scan, float), None, None, 0.0)
    lines, depth = index.coordinates(scan.points_scan)
    g = scan.grid()
    steps = []
    for a, b in ((g[:, :-1], g[:, 1:]), (g[:-1], g[1:])):
        both = (a >= 0) & (b >= 0)
        if both.any():
            steps.append(np.median(np.linalg.norm(lines[a[both]] - lines[b[both]], axis=1)))
    # 1.5 cells: a line of sight between four samples finds them; one past the outline
    # of the scan (where it saw nothing) does not.
    tolerance = 1.5 * max(steps) if steps else 0.0
    return _SightIndex(model, index.vector, cKDTree(lines[solid]), depth[solid], tolerance)


def _free_space(sight: _SightIndex, points_scan: np.ndarray, margin: float) -> tuple[int, int]:
    """How many points a scanner's samples say something about, and how many of them lie
    in space the scanner saw through.

    A point lies in seen-through space if it is nearer the sensor, by more than
    ``margin``, than every sample within about a cell of its line of sight. Points
    behind the seen surface (hidden from it) or outside the scan are not counted.
    """
    if len(points_scan) == 0 or sight.depth is None or len(sight.depth) == 0:
        return 0, 0
    lines, depth = sight.coordinates(points_scan)
    distance, index = sight.tree.query(lines, k=4, distance_upper_bound=sight.tolerance)
    near = np.isfinite(distance)
    seen = sight.depth[np.minimum(index, len(sight.depth) - 1)]
    nearest = np.where(near, seen, np.inf).min(axis=1)
    farthest = np.where(near, seen, -np.inf).max(axis=1)
    inside = near.any(axis=1)
    through = inside & (depth < nearest - margin)
    on = inside & ~through & (depth <= farthest + margin)
    return int(through.sum() + on.sum()), int(through.sum())


def prepare_scan(scan: RangeGrid, options: RegistrationOptions) -> PreparedScan:
    """Coarse and fine clouds of one scan (see module notes)."""
    normals = grid_normals(scan)
    good = np.all(np.isfinite(normals), axis=1)
    cos = sample_weights(scan, np.nan_to_num(normals), edge_cells=0.0)
    trusted = good & (edge_distance(scan) > options.edge_cells) & (cos >= options.min_cos)
    spacing = _spacing(scan.points_scan, scan.grid())
    fine = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points_scan[trusted]))
    fine.normals = o3d.utility.Vector3dVector(normals[trusted])
    voxel = options.coarse_voxel_m or 4.0 * spacing
    coarse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points_scan[good]))
    coarse.normals = o3d.utility.Vector3dVector(normals[good])
    coarse = coarse.voxel_down_sample(voxel)
    fitted = _fitted_normals(scan, options.normal_cells)
    fitted = np.where(np.isfinite(fitted), fitted, normals)
    cos_fitted = sample_weights(scan, np.nan_to_num(fitted), edge_cells=0.0)
    solid = _solid(scan, cos_fitted, spacing, options.min_cos)
    probe = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points_scan[solid]))
    return PreparedScan(
        scan.name,
        coarse,
        fine,
        spacing,
        scan.world_from_scan_prior,
        sight=_sight_index(scan, solid),
        probe=np.asarray(probe.voxel_down_sample(voxel).points),
    )


def _icp(source, target, init, distances, *, method="point-to-plane", robust=True, iters=60):
    result = None
    transform = init
    for d in distances:
        if method == "point-to-plane":
            estimation = _reg.TransformationEstimationPointToPlane(
                _reg.TukeyLoss(k=d) if robust else _reg.L2Loss()
            )
        else:
            estimation = _reg.TransformationEstimationPointToPoint()
        result = _reg.registration_icp(
            source,
            target,
            d,
            transform,
            estimation,
            _reg.ICPConvergenceCriteria(
                max_iteration=iters, relative_fitness=1e-9, relative_rmse=1e-9
            ),
        )
        transform = result.transformation
    return np.array(transform), result


def _fpfh(cloud: o3d.geometry.PointCloud, voxel: float):
    down = cloud.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    feature = _reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return down, feature


def _global(source, target_down, target_feature, voxel, seed):
    source_down, source_feature = _fpfh(source, voxel)
    o3d.utility.random.seed(seed)
    result = _reg.registration_ransac_based_on_feature_matching(
        source_down,
        target_down,
        source_feature,
        target_feature,
        True,
        1.5 * voxel,
        _reg.TransformationEstimationPointToPoint(False),
        3,
        [
            _reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            _reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel),
        ],
        _reg.RANSACConvergenceCriteria(400000, 0.9995),
    )
    return np.array(result.transformation)


def _union(clouds: Sequence[o3d.geometry.PointCloud], poses: Sequence[np.ndarray]):
    union = o3d.geometry.PointCloud()
    for cloud, pose in zip(clouds, poses, strict=True):
        moved = o3d.geometry.PointCloud(cloud)
        moved.transform(pose)
        union += moved
    return union


def _transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def _seen_through(prepared, i, transform, placed, poses, margin) -> float:
    """Fraction of the points that scan ``i`` at ``transform`` and the placed scans show
    one another which lie in space the other scanner saw through (both ways)."""
    tested = through = 0
    mine = _transform(transform, prepared[i].probe)
    for j in placed:
        t, v = _free_space(prepared[j].sight, _transform(np.linalg.inv(poses[j]), mine), margin)
        tested, through = tested + t, through + v
        theirs = _transform(np.linalg.inv(transform) @ poses[j], prepared[j].probe)
        t, v = _free_space(prepared[i].sight, theirs, margin)
        tested, through = tested + t, through + v
    return through / max(tested, 1)


def register_scans(
    scans: Sequence[RangeGrid],
    *,
    anchor: int = 0,
    options: RegistrationOptions = RegistrationOptions(),
    progress: Callable[[int, int, str], None] | None = None,
    seed: int = 0,
    debug: list | None = None,
) -> list[ScanPose]:
    """Register range scans into the anchor's world frame.

    Parameters
    ----------
    scans : sequence of RangeGrid
    anchor : int
        Index of the scan that keeps its prior pose (identity if it has none).
    options : RegistrationOptions
    progress : callable(done, total, message), optional
    seed : int
        Seed of RANSAC (results are reproducible).
    debug : list, optional
        Receives, per round, the candidates scored: (scan, method, fitness, fraction of
        seen-through points, or None where the candidate was not tested).

    Returns
    -------
    list of ScanPose
        In input order; failed scans have ``world_from_scan = None``.
    """
    if options.fine_method not in ("point-to-point", "point-to-plane"):
        raise ValueError(
            f"RegistrationOptions.fine_method: expected 'point-to-point' or 'point-to-plane', "
            f"found {options.fine_method!r}"
        )
    if not options.fine_schedule or min(options.fine_schedule) <= 0:
        raise ValueError(
            f"RegistrationOptions.fine_schedule: expected positive distances (sample "
            f"spacings), found {options.fine_schedule!r}"
        )
    n = len(scans)
    prepared = [prepare_scan(s, options) for s in scans]
    spacing = float(np.median([p.spacing_m for p in prepared]))
    voxel = options.coarse_voxel_m or 4.0 * spacing
    margin = options.free_space_voxels * voxel
    schedule = [8 * voxel, 4 * voxel, 2 * voxel, voxel]
    priors = [p.prior if p.prior is not None else np.eye(4) for p in prepared]
    poses: dict[int, np.ndarray] = {anchor: priors[anchor]}
    how = {anchor: "anchor"}
    status: dict[int, str] = {}
    pending = [i for i in range(n) if i != anchor]
    done = 1
    while pending:
        placed_now = list(poses)
        union = _union([prepared[j].coarse for j in placed_now], [poses[j] for j in placed_now])
        union_fine = _union([prepared[j].fine for j in placed_now], [poses[j] for j in placed_now])

        def score(i, transform, union_fine=union_fine):
            # Coarse points of the candidate against the registered FINE samples at two
            # sample spacings: a wrong pose of a blobby object still overlaps at coarse
            # distances, but not at this one.
            ev = _reg.evaluate_registration(prepared[i].coarse, union_fine, 2 * spacing, transform)
            return ev.fitness, ev.inlier_rmse

        through: dict[int, float] = {}

        def best_consistent(candidates, placed_now=placed_now, through=through):
            # The candidate whose fitness, discounted by the points it puts in space a
            # scanner saw through, is highest. A right pose can have a few such points
            # (a thin part the other scanner missed at grazing incidence: 2-3 % on the
            # real bunny), a wrong pose that slid along a smooth surface from 6 %. Tested
            # fittest first, until no fitness left can beat the best discounted one.
            best, best_score = None, 0.0
            for k in sorted(range(len(candidates)), key=lambda k: -candidates[k][0]):
                fitness, _, i, transform, _ = candidates[k]
                if fitness < max(options.min_fitness, best_score):
                    break
                if k not in through:
                    through[k] = _seen_through(prepared, i, transform, placed_now, poses, margin)
                if through[k] > options.max_free_space:
                    continue
                score = fitness * (1.0 - through[k] / options.max_free_space)
                if score > best_score:
                    best, best_score = candidates[k], score
            return best

        candidates = []
        for i in pending:
            transform, _ = _icp(prepared[i].coarse, union, priors[i], schedule)
            candidates.append((*score(i, transform), i, transform, "prior"))
        best = best_consistent(candidates)
        if best is None or best[0] < options.accept_prior_fitness:
            # No prior fits convincingly: coarse global registration of every pending scan.
            target_down, target_feature = _fpfh(union, 2 * voxel)
            for i in pending:
                coarse = _global(prepared[i].coarse, target_down, target_feature, 2 * voxel, seed)
                transform, _ = _icp(prepared[i].coarse, union, coarse, schedule[1:])
                candidates.append((*score(i, transform), i, transform, "global"))
            best = best_consistent(candidates)
        if debug is not None:
            debug.append(
                [
                    (c[2], c[4], round(c[0], 3), None if k not in through else round(through[k], 3))
                    for k, c in enumerate(candidates)
                ]
            )
        if best is None:
            fitness = max(c[0] for c in candidates)
            for j in pending:
                status[j] = (
                    f"failed: no alignment to the registered scans found (best fitness "
                    f"{fitness:.2f} at {2000 * spacing:.1f} mm, minimum {options.min_fitness}; "
                    f"or more than {options.max_free_space:.0%} of the points in space a "
                    "scanner saw through)"
                )
            break
        fitness, rmse, i, transform, method = best
        poses[i] = transform
        how[i] = method
        pending.remove(i)
        done += 1
        if progress is not None:
            progress(done, n, f"placed {scans[i].name}")

    placed = sorted(poses)
    refined = poses
    for _ in range(options.graph_rounds):
        refined = _pose_graph(prepared, placed, refined, anchor, spacing, options)
    results = []
    for i in range(n):
        if i not in refined:
            results.append(ScanPose(scans[i].name, None, 0.0, float("nan"), status[i], "none"))
            continue
        others = [j for j in placed if j != i]
        union = _union([prepared[j].fine for j in others], [refined[j] for j in others])
        ev = _reg.evaluate_registration(prepared[i].fine, union, 2 * spacing, refined[i])
        results.append(
            ScanPose(
                scans[i].name, refined[i], float(ev.fitness), float(ev.inlier_rmse), "ok", how[i]
            )
        )
    return results


def _pose_graph(prepared, placed, poses, anchor, spacing, options) -> dict[int, np.ndarray]:
    """Pairwise full-resolution ICP between overlapping scans, then a pose graph."""
    if len(placed) < 2:
        return dict(poses)
    index = {scan: k for k, scan in enumerate(placed)}
    graph = _reg.PoseGraph()
    for i in placed:
        graph.nodes.append(_reg.PoseGraphNode(poses[i]))
    fine_d = [k * spacing for k in options.fine_schedule]
    for a_pos, i in enumerate(placed):
        for j in placed[a_pos + 1 :]:
            init = np.linalg.inv(poses[j]) @ poses[i]  # j_from_i
            overlap = _reg.evaluate_registration(
                prepared[i].fine, prepared[j].fine, 4 * spacing, init
            )
            if overlap.fitness < options.min_overlap:
                continue
            transform, _ = _icp(
                prepared[i].fine, prepared[j].fine, init, [4 * spacing], robust=True
            )
            transform, result = _icp(
                prepared[i].fine,
                prepared[j].fine,
                transform,
                fine_d,
                method=options.fine_method,
                iters=100,
            )
            information = _reg.get_information_matrix_from_point_clouds(
                prepared[i].fine, prepared[j].fine, 2 * spacing, transform
            )
            graph.edges.append(
                _reg.PoseGraphEdge(index[i], index[j], transform, information, uncertain=False)
            )
    _reg.global_optimization(
        graph,
        _reg.GlobalOptimizationLevenbergMarquardt(),
        _reg.GlobalOptimizationConvergenceCriteria(),
        _reg.GlobalOptimizationOption(
            max_correspondence_distance=2 * spacing,
            edge_prune_threshold=0.25,
            reference_node=index[anchor],
        ),
    )
    optimised = {i: np.array(graph.nodes[index[i]].pose) for i in placed}
    # The anchor keeps its prior pose exactly: re-anchor the whole graph on it.
    fix = poses[anchor] @ np.linalg.inv(optimised[anchor])
    return {i: fix @ pose for i, pose in optimised.items()}
