"""Range-scan registration: priors, coarse global registration, joint point-to-plane ICP.

1. Every scan is prepared twice: a coarse cloud (voxel-downsampled, with grid normals) for
   finding the alignment, and its full-resolution samples for the final fit, with normals
   of planes fitted over 7 x 7 cells and a flag: trusted (away from grid edges, not
   grazing) or not.
2. Scans join the registered set in rounds, the anchor first: each round, the pending
   scan that ICP (from its prior) fits best to the registered union joins it, and with
   it every other that fits convincingly (``accept_prior_fitness``).
   When no prior fits, FPFH features + RANSAC find a coarse pose first. A candidate must
   also leave free the space the scanners saw through (below); a scan that still does not
   fit is reported as failed, never placed.
3. All placed scans are then refined together: point-to-plane ICP of every overlapping
   pair, solved as one least-squares problem over every pose but the anchor's
   (simultaneous registration: Neugebauer 1997, Pulli 1999). A scan that found no place
   is tried once more from its prior against the refined poses (the earlier rounds'
   poses of a nearly round object slide along it), and the joint fit runs again if it
   joins.

Why, as measured on the simulated blob (``tests/system/test_sim_reconstruct.py``: ten
scans 60 degrees apart, 0.2 mm range noise, truth known) and on the Stanford bunny
(``tests/reconstruct/test_bunny.py``). Errors are rotations of scans relative to the anchor.

- Free space. On a smooth object a wrong pose can overlap the registered scans as well as
  the right one: on the blob, FPFH + RANSAC poses 110-160 degrees off covered 0.33 of
  their points, the true neighbour 0.24, so no fitness threshold separates them (the
  previous one, 0.35, placed none of the nine scans). A wrong pose puts surface where
  another scanner saw through to a surface farther away: 6-22 % of such points against at
  most 0.6 % for right poses on the blob and on bun_zipper scanned in the simulator, 2-3 %
  on the real bunny (a thin part another scanner missed at grazing incidence). Candidates
  rank by fitness discounted by that fraction.
- Point-to-plane in the final fit. Point-to-point creeps along smooth surfaces (nearest
  samples of two sampling patterns pull sideways and nothing pulls back): started at the
  truth on noise-free blob scans, pairs drifted 0.1-0.9 degrees, point-to-plane 0.01.
  The previous point-to-point pairwise fits + pose graph slid the blob's scans 2-7
  degrees from the truth, and those of bun_zipper scanned in the simulator up to 0.5
  degrees (point-to-plane here: 0.014).
- Partners are found, and lever arms taken, at the mean of each sample's grid neighbours,
  while residuals use the samples themselves. Pairing and lever arms at the raw samples
  correlate with the residual's own noise (range noise moves a sample sideways too) and
  biased weakly constrained slides by 0.1-0.4 degrees on the blob (Monte Carlo over the
  noise, started at the truth).
- Fitted normals: normals from grid neighbours alone are 12 degrees off on the blob
  (0.2 mm noise over 1.2 mm), which nearly tripled the spread of the weakly constrained
  slides.
- Trusted samples. Pairs whose partner is untrusted are dropped, not re-paired (Turk and
  Levoy 1994): at the boundary of the other scan's trusted region they lean inwards
  (1.1 -> 0.08 degrees on the pair this hit hardest). Holes of up to 2 cells (dropouts at
  grazing incidence) do not make their neighbours edges: the samples around them are the
  ones that pin slides about the object (blob worst scan 0.18 -> 0.08 degrees).
- One joint problem rather than a pose graph of pairwise results: a pair's overlap
  constrains sliding weakly, and the pose graph's point-to-point information matrices did
  not say in which direction.

On the real bunny the result lies up to 0.27 degrees from the published alignment
(``bun.conf``, itself the result of an ICP of 1994) and fits the scans more closely than
it does: point-to-plane RMS 0.164 against 0.170 mm, point-to-point RMS 0.578 against
0.580 mm. The previous point-to-point fits agreed with ``bun.conf`` within 0.17 degrees.

Ill-posed poses. A plane slides within itself, a sphere turns about its centre, a
cylinder or a torus about its axis: the overlaps do not fix every direction of a pose,
and Gauss-Newton (or Open3D's ICP in the join) moves along such a direction by whatever
the noise says (10 to 20 degrees and 15 mm from 1-degree priors on synthetic planes,
spheres and cylinders). The final fit therefore measures, at the join's poses, how much
each direction of the poses is constrained: the point-to-plane normal matrix J^T J of
every pair, each sample with its own normal fitted over 21 x 21 cells (small windows'
normals are tilted at random by range noise, which feigns constraint along a plane),
rotations as arcs at the samples' RMS radius (so the figure has no unit), each scan's
block scaled by its own strongest direction. Directions below 3e-5 are reported: the
scan's status is ``ill-posed: ...`` naming them (a translation, or a rotation about an
axis through a point), the join's motion along them from the prior is undone and the
fit moves only in the others. Measured (weakest direction): synthetic planes, spheres
and cylinders with 0.03 to 0.2 mm noise at 0.5 to 1 mm spacing 3e-8 to 3e-5; bumpy
height fields 9e-4 to 2e-3; the real bunny 3.9e-3; the simulated blob 1.1e-4; the
simulated torus (20,000 facets, which fix the turn a little) 1.2e-5 for its weakest
direction, 5e-5 to 8e-5 for the next four, so only some of its scans are reported.

Known limits: rotations about an axis of symmetry that the object's facets or noise
constrain above the threshold (most of the turntable rig's torus) are not reported and
may end anywhere; with 160 x 120 blob scans (1.2 mm spacing) wrong slid poses pass both
fitness and free-space tests.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.linalg import null_space
from scipy.spatial import cKDTree

from rigs import rotation_angle_deg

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
    fine_method : {"point-to-plane", "point-to-point"}
        Residual of the final joint fit.
    fine_schedule : tuple of float
        Correspondence distances of the final joint fit, in sample spacings, coarse to
        fine (one entry: a single scale).
    fine_iterations : int
        Most Gauss-Newton steps of the final fit per entry of ``fine_schedule``.
    fine_weight_power : float
        Weights of the final fit's residuals: ``(c_s c_t) ** fine_weight_power``, with
        ``c`` the cosine between a sample's normal and its line of sight (Curless-Levoy
        confidence, grazing edge ramp left out) at both ends of the pair; 0 (default):
        every trusted pair alike. On the real bunny, 2 moves the fit nearer to
        ``bun.conf``, but on the simulator, whose range noise does not grow at grazing
        incidence, further from the truth (docs/benchmarks.md, registration and merge).
    normal_cells : int
        Side of the grid windows the fine fit's normals are fitted over (odd).
    edge_cells : float
        Samples closer than this to a grid edge are not trusted (not used as sources of
        the final fit; pairs landing on them are dropped).
    hole_cells : int
        Holes up to about twice this many cells across do not count as edges.
    min_cos : float
        Samples more grazing than this (cosine to the line of sight) are not trusted.
    min_fitness : float
        A scan joins only if at least this fraction of its coarse points lie within two
        sample spacings of the registered scans' samples after ICP.
    accept_prior_fitness : float
        Below this, ICP from the priors is not trusted and FPFH + RANSAC is tried too.
    free_space_voxels : float
        A point nearer a scanner than the surface that scanner saw along the same line of
        sight, by more than this many coarse voxels, lies in space it saw through.
    max_free_space : float
        A candidate pose is rejected if more than this fraction of the points it and the
        registered scans show each other (its own in their views, theirs in its view)
        lie in space seen through; below, its fitness is discounted in proportion.
    min_overlap : float
        A pair takes part in the final fit when this fraction of one scan's trusted
        samples lies within 4 sample spacings of the other's.
    min_constraint : float
        A direction of the final fit's poses whose curvature, relative to the strongest
        direction of the same scan's pose, is below this is not fixed by the geometry
        (a plane slides in itself, a surface of revolution turns about its axis; the
        module notes give measured values): the scan is reported ``"ill-posed: ..."``
        and keeps its prior along that direction.
        Rotations are measured as the arc at the placed samples' RMS radius, so the test
        does not depend on the unit of length.
    recheck_through : float or None
        After the joint fit, a scan whose pose puts at least this fraction more of the
        points it and the other scans show each other in space a scanner saw through
        than a fresh ICP from its prior against all the others does (at no worse
        fitness) takes that pose, and the joint fit runs again (``_recheck_placements``;
        None: no check).
    shape_cells : int
        Side of the grid windows of the normals that test the poses' conditioning (odd;
        wide, so that range noise, which tilts small windows' normals at random and so
        feigns constraint along a plane, hardly counts).
    max_prior_turn_deg, max_prior_shift : float or None
        A scan with a prior ends no further from it than this turn, or a shift of its
        samples' centroid by this fraction of their extent (bounding-box diagonal; so in
        any unit of length); None: no limit. No rig's kinematics are that wrong, and where
        the geometry cannot tell two places apart it can send ICP or RANSAC anywhere (the
        simulated leaf's top view, its thin edge 1,009 samples, was re-placed 40 degrees
        from a 0.3-degree prior; the half-size leaf ended 178 degrees from a 3-degree
        one). A re-placement or a retry further away is not taken; a scan the joint fit
        leaves further away is reported failed. Off when the priors are all alike. Not
        applied while scans join: there ICP against the few placed ones slides a thin
        part's scans 20 to 55 degrees, which the joint fit, keeping the priors along the
        directions nothing fixes, undoes.
    """

    coarse_voxel_m: float | None = None
    fine_method: str = "point-to-plane"
    fine_schedule: tuple = (4.0, 2.0)
    fine_iterations: int = 30
    fine_weight_power: float = 0.0
    normal_cells: int = 7
    edge_cells: float = 3.0
    hole_cells: int = 2
    min_cos: float = 0.3
    min_fitness: float = 0.15
    accept_prior_fitness: float = 0.5
    free_space_voxels: float = 1.0
    max_free_space: float = 0.1
    min_overlap: float = 0.2
    min_constraint: float = 3e-5
    recheck_through: float | None = 0.02
    shape_cells: int = 21
    max_prior_turn_deg: float | None = 25.0
    max_prior_shift: float | None = 0.5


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
    """A scan ready for registration (scanner frame).

    Attributes
    ----------
    name : str
    coarse : open3d.geometry.PointCloud
        Voxel-downsampled samples with grid normals.
    fine : open3d.geometry.PointCloud
        The trusted samples with grid normals, full resolution (for scoring).
    spacing_m : float
        Median distance between grid neighbours.
    prior : (4, 4) float64 or None
    points : (n, 3) float64
        Every sample with a grid normal.
    normals : (n, 3) float64
        Of planes fitted around each sample (``RegistrationOptions.normal_cells``).
    smooth : (n, 3) float64
        Mean of each sample's grid neighbours, itself left out: independent of its own
        noise (where partners are looked for, and the lever arm of its residual).
    shape_normals : (n, 3) float64
        Of planes fitted over ``RegistrationOptions.shape_cells`` cells (the conditioning
        test); NaN where a window is not full (those samples do not take part in it).
    trusted : (n,) bool
    confidence : (n,) float64
        Cosine between each sample's normal (``normals``) and its line of sight, clipped
        to [0, 1] (``RegistrationOptions.fine_weight_power``).
    tree : scipy.spatial.cKDTree
        Of ``smooth``.
    sight : _SightIndex
        Lines of sight of the samples inside continuous surface (for the free-space test).
    probe : (m, 3) float64
        Those samples voxel-downsampled (the points a candidate pose is tested with).
    """

    name: str
    coarse: o3d.geometry.PointCloud
    fine: o3d.geometry.PointCloud
    spacing_m: float
    prior: np.ndarray | None
    points: np.ndarray
    normals: np.ndarray
    smooth: np.ndarray
    shape_normals: np.ndarray
    trusted: np.ndarray
    confidence: np.ndarray
    tree: cKDTree
    sight: _SightIndex
    probe: np.ndarray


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
        ``"ok"``; ``"ill-posed: ..."`` when the overlaps leave a direction of its pose
        unfixed (the pose keeps its prior along it; the message names the direction);
        or why it failed (``"failed: no overlap found"``, ``world_from_scan`` None).
    how : str
        ``"anchor"``, ``"prior"`` (ICP from its prior), ``"global"`` (FPFH + RANSAC) or
        ``"after the joint fit"`` (it found no place until the others were refined), and
        ``", re-placed"`` after it when the re-check moved it.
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


def _fitted_normals(scan: RangeGrid, cells: int, min_share: float = 0.6) -> np.ndarray:
    """Normals of planes fitted to the samples of ``cells`` x ``cells`` grid windows.

    Facing the sensor; NaN where fewer than ``min_share`` of the window's cells hold a
    sample.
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
    ok = valid & (share >= min_share)
    m = mean[ok] / share[ok][:, None]
    covariance = second[ok] / share[ok][:, None, None] - m[:, :, None] * m[:, None, :]
    out = np.full((len(scan.points_scan), 3), np.nan)
    out[g[ok]] = np.linalg.eigh(covariance)[1][..., 0]
    flip = np.einsum("ij,ij->i", out, sight_directions(scan)) < 0
    out[flip] *= -1
    return out


def _neighbour_mean(scan: RangeGrid) -> np.ndarray:
    """Mean position of each sample's valid 3 x 3 grid neighbours, itself left out."""
    g, valid, p = _grid_image(scan)
    kernel = np.ones((3, 3))
    kernel[1, 1] = 0.0
    count = ndimage.correlate(valid.astype(float), kernel, mode="constant")
    total = np.stack([ndimage.correlate(p[..., a], kernel, mode="constant") for a in range(3)], -1)
    out = scan.points_scan.copy()
    has = valid & (count > 0)
    out[g[has]] = total[has] / count[has][:, None]
    return out


def _edge_distance_past_holes(scan: RangeGrid, hole_cells: int) -> np.ndarray:
    """Distance of each sample from the grid's edges, holes of up to ``2 hole_cells``
    cells across closed first (scattered dropouts are not edges of the surface)."""
    if hole_cells <= 0:
        return edge_distance(scan)
    g, valid, _ = _grid_image(scan)
    padded = np.pad(valid, hole_cells)
    closed = ndimage.binary_closing(padded, iterations=hole_cells)
    closed = closed[hole_cells:-hole_cells, hole_cells:-hole_cells] | valid
    distance = ndimage.distance_transform_edt(np.pad(closed, 1))[1:-1, 1:-1]
    out = np.zeros(len(scan.points_scan))
    out[g[valid]] = distance[valid]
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
    """Coarse and fine data of one scan (see module notes)."""
    normals = grid_normals(scan)
    good = np.all(np.isfinite(normals), axis=1)
    fitted = _fitted_normals(scan, options.normal_cells)
    fitted = np.where(np.isfinite(fitted), fitted, normals)
    # Whole windows only: a part of a window on a curved surface tilts its plane.
    shape = _fitted_normals(scan, options.shape_cells, min_share=0.999)
    cos = sample_weights(scan, np.nan_to_num(fitted), edge_cells=0.0)
    edges = _edge_distance_past_holes(scan, options.hole_cells)
    trusted = good & (edges > options.edge_cells) & (cos >= options.min_cos)
    spacing = _spacing(scan.points_scan, scan.grid())
    voxel = options.coarse_voxel_m or 4.0 * spacing
    fine = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points_scan[trusted]))
    fine.normals = o3d.utility.Vector3dVector(normals[trusted])
    coarse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points_scan[good]))
    coarse.normals = o3d.utility.Vector3dVector(normals[good])
    coarse = coarse.voxel_down_sample(voxel)
    solid = _solid(scan, cos, spacing, options.min_cos)
    probe = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points_scan[solid]))
    smooth = np.ascontiguousarray(_neighbour_mean(scan)[good])
    return PreparedScan(
        name=scan.name,
        coarse=coarse,
        fine=fine,
        spacing_m=spacing,
        prior=scan.world_from_scan_prior,
        points=np.ascontiguousarray(scan.points_scan[good]),
        normals=np.ascontiguousarray(fitted[good]),
        smooth=smooth,
        shape_normals=np.ascontiguousarray(shape[good]),
        trusted=trusted[good],
        confidence=np.ascontiguousarray(cos[good]),
        tree=cKDTree(smooth),
        sight=_sight_index(scan, solid),
        probe=np.asarray(probe.voxel_down_sample(voxel).points),
    )


def registration_scales(
    prepared: Sequence[PreparedScan], options: RegistrationOptions
) -> tuple[float, float, list[float]]:
    """The lengths registration works at (metres).

    Returns
    -------
    spacing : float
        Median sample spacing of the scans.
    margin : float
        Free-space margin (``RegistrationOptions.free_space_voxels`` coarse voxels).
    schedule : list of float
        ICP correspondence distances, coarse to fine: 8, 4, 2 and 1 coarse voxels.
    """
    spacing = float(np.median([p.spacing_m for p in prepared]))
    voxel = options.coarse_voxel_m or 4.0 * spacing
    return spacing, options.free_space_voxels * voxel, [8 * voxel, 4 * voxel, 2 * voxel, voxel]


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
    # Open3D prints "too few correspondences after mutual filter, fall back" in colour on
    # stdout for small overlaps; the fallback is what we want, so the notice stays off the
    # user's terminal (errors still show).
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        result = _ransac(source_down, target_down, source_feature, target_feature, voxel)
    return np.array(result.transformation)


def _ransac(source_down, target_down, source_feature, target_feature, voxel):
    return _reg.registration_ransac_based_on_feature_matching(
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


def _one_open3d_thread(function):
    """Run ``function`` with open3d on one thread (its setting restored afterwards).

    open3d's ICP and RANSAC sum over threads in whatever order the threads finish, so
    the registered poses differed in their twelfth digit from run to run on the same
    scans (with ``OMP_NUM_THREADS=1`` too, which open3d does not follow), and the
    cameras stage, refining on the merged mesh, carried that into a 0.02-degree
    difference on one simulated gantry. On one thread three runs on the simulated gantry
    gave the same poses to the bit, 10 to 20 % slower (13.6-17.2 s against 16.5-18.7 s).
    """

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        threads = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)
        try:
            return function(*args, **kwargs)
        finally:
            o3d.utility.set_max_threads(threads)

    return wrapper


@_one_open3d_thread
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
    if not (np.isfinite(options.fine_weight_power) and options.fine_weight_power >= 0):
        raise ValueError(
            "RegistrationOptions.fine_weight_power: expected a finite number >= 0, found "
            f"{options.fine_weight_power!r}"
        )
    if not options.fine_schedule or min(options.fine_schedule) <= 0:
        raise ValueError(
            f"RegistrationOptions.fine_schedule: expected positive distances (sample "
            f"spacings), found {options.fine_schedule!r}"
        )
    for name in ("normal_cells", "shape_cells"):
        cells = getattr(options, name)
        if cells < 3 or cells % 2 == 0:
            raise ValueError(
                f"RegistrationOptions.{name}: expected an odd number >= 3, found {cells!r}"
            )
    n = len(scans)
    prepared = [prepare_scan(s, options) for s in scans]
    given = [p.prior for p in prepared if p.prior is not None]
    if len(given) < 2 or all(np.allclose(g, given[0]) for g in given):
        # Priors all alike (the identity for scans imported without poses) say nothing of
        # where a scan is: no limit on how far from them it may end.
        options = replace(options, max_prior_turn_deg=None, max_prior_shift=None)
    spacing, margin, schedule = registration_scales(prepared, options)
    voxel = schedule[-1]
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
        accepted = [best]
        # Other scans that fit as convincingly join in the same round: every round runs
        # ICP (and RANSAC when no prior fits) for every pending scan again, so one scan a
        # round cost the bunny without priors 246 ICP runs, 76 % of its registration
        # time. Each must fit at accept_prior_fitness after the discount for seen-through
        # points, counted against the registered scans and those accepted before it.
        for candidate in sorted(candidates, key=lambda c: (-c[0], c[2])):
            fitness, _, i, transform, _ = candidate
            if fitness < options.accept_prior_fitness:
                break
            if any(i == a[2] for a in accepted):
                continue
            ahead = {**poses, **{a[2]: a[3] for a in accepted}}
            seen = _seen_through(prepared, i, transform, list(ahead), ahead, margin)
            if fitness * (1.0 - seen / options.max_free_space) >= options.accept_prior_fitness:
                accepted.append(candidate)
        for _, _, i, transform, method in accepted:
            poses[i] = transform
            how[i] = method
            pending.remove(i)
            done += 1
            if progress is not None:
                progress(done, n, f"placed {scans[i].name}")

    placed = sorted(poses)
    refined, ill_posed = _refine_jointly(prepared, placed, poses, priors, anchor, spacing, options)
    replaced = _recheck_placements(
        prepared, placed, refined, priors, anchor, spacing, schedule, margin, options
    )
    joined = _retry_failed(
        prepared, refined, priors, sorted(status), spacing, schedule, margin, options
    )
    for i in joined:
        how[i] = "after the joint fit"
        status.pop(i)
    placed = sorted(refined)
    if replaced or joined:
        for i in replaced:
            how[i] = f"{how[i]}, re-placed"
        refined, ill_posed = _refine_jointly(
            prepared, placed, refined, priors, anchor, spacing, options
        )
    results = []
    for i in range(n):
        if i not in refined:
            results.append(ScanPose(scans[i].name, None, 0.0, float("nan"), status[i], "none"))
            continue
        others = [j for j in placed if j != i]
        union = _union([prepared[j].fine for j in others], [refined[j] for j in others])
        ev = _reg.evaluate_registration(prepared[i].fine, union, 2 * spacing, refined[i])
        why = None if i == anchor else _off_prior(prepared[i], refined[i], options)
        if why is not None:
            results.append(ScanPose(scans[i].name, None, float(ev.fitness), float("nan"),
                                    f"failed: the joint fit carried it {why}", how[i]))  # fmt: skip
            continue
        if i != anchor and ev.fitness < options.min_fitness:
            # The joint fit can carry a pose the overlaps barely hold far away (the
            # simulated leaf's top view: 5.8 m, fitness 0): never report it placed.
            results.append(ScanPose(scans[i].name, None, float(ev.fitness), float("nan"),
                                    f"failed: after the joint fit only {ev.fitness:.0%} of it "
                                    f"lies within {2000 * spacing:.1f} mm of the other scans "
                                    f"(minimum {options.min_fitness:.0%})", how[i]))  # fmt: skip
            continue
        results.append(
            ScanPose(
                scans[i].name,
                refined[i],
                float(ev.fitness),
                float(ev.inlier_rmse),
                ill_posed.get(i, "ok"),
                how[i],
            )
        )
    return results


def _off_prior(scan: PreparedScan, transform: np.ndarray, options: RegistrationOptions):
    """Why ``transform`` is too far from the scan's prior (``max_prior_turn_deg``,
    ``max_prior_shift``), or None when it is not (or the scan has no prior)."""
    if scan.prior is None:
        return None
    turn = float(rotation_angle_deg(transform, scan.prior))
    points = np.asarray(scan.fine.points)
    centroid = points.mean(axis=0)
    shift = float(np.linalg.norm(_transform(transform, centroid[None])[0]
                                 - _transform(scan.prior, centroid[None])[0]))  # fmt: skip
    extent = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
    if options.max_prior_turn_deg is not None and turn > options.max_prior_turn_deg:
        return f"{turn:.1f} degrees from its prior (limit {options.max_prior_turn_deg:g})"
    if options.max_prior_shift is not None and shift > options.max_prior_shift * extent:
        limit = options.max_prior_shift * extent
        return (f"{1000 * shift:.0f} mm from its prior (limit {1000 * limit:.0f} mm, "
                f"{options.max_prior_shift:g} of the scan's extent)")  # fmt: skip
    return None


def _retry_failed(prepared, poses, priors, failed, spacing, schedule, margin, options) -> list[int]:
    """Fit the scans that found no place once more, from their priors, against the
    others' jointly refined poses (``poses``, which gains those that fit); returns those
    placed.

    Scans join against the poses of earlier rounds, and on a nearly round object those
    slide along it before the joint fit pulls them back: the simulated cup's scans were
    1 to 13 degrees off when its top view, the only one that sees the inside floor, was
    tried, and it was refused with 28 % of its points in space the slid scans saw
    through; against the refined poses it fits from its prior with 0.1 %. The test is the
    join's: fitness at least ``min_fitness`` and at most ``max_free_space`` seen
    through. From the prior only: where the rounds' FPFH + RANSAC found nothing, a
    second draw against the same surface has no better chance, and nothing keeps it near
    the prior."""
    joined = []
    for i in failed:
        placed = sorted(poses)
        union = _union([prepared[j].coarse for j in placed], [poses[j] for j in placed])
        union_fine = _union([prepared[j].fine for j in placed], [poses[j] for j in placed])
        transform, _ = _icp(prepared[i].coarse, union, priors[i], schedule)
        fitness = _reg.evaluate_registration(
            prepared[i].coarse, union_fine, 2 * spacing, transform
        ).fitness
        if fitness < options.min_fitness or _off_prior(prepared[i], transform, options):
            continue
        if _seen_through(prepared, i, transform, placed, poses, margin) <= options.max_free_space:
            poses[i] = transform
            joined.append(i)
    return joined


def _recheck_placements(
    prepared, placed, poses, priors, anchor, spacing, schedule, margin, options
) -> list[int]:
    """Re-place, in ``poses`` (changed in place), the scans the others now contradict.

    Scans join one by one against the few placed before them, and on a smooth, nearly
    round object ICP against a small overlap can slide a scan a long way along the
    surface to where it overlaps more (the simulated gantry with seed 13: a scan slid
    33 degrees, which put the next scan's ICP 108 degrees off, so RANSAC's answer,
    turned 180 degrees, joined with 83 % fitness; the joint fit then pulled the slid
    scan back, but not the turned one). With every other scan placed and refined, each
    scan is fitted again from its prior against all the others, and the new pose
    replaces the old one only where the old one puts at least
    ``RegistrationOptions.recheck_through`` more of the points it and the others show
    each other in space a scanner saw through, and the new one fits no worse (fitness
    within 0.05). Fitness alone cannot decide: a slid pose can overlap the others more
    than the right one does (there, 0.885 against 0.745), but it cannot avoid the space
    they saw through. A right pose (a few per cent seen through at most) is never
    replaced. Scans are checked worst first, each against the others' current poses.

    Returns
    -------
    list of int
        The scans re-placed, in the order they were.
    """
    free = [i for i in placed if i != anchor]
    if not free or options.recheck_through is None:
        return []

    def judged(i, transform, others, union_fine):
        fitness = _reg.evaluate_registration(
            prepared[i].coarse, union_fine, 2 * spacing, transform
        ).fitness
        return fitness, _seen_through(prepared, i, transform, others, poses, margin)

    def state(i):
        others = [j for j in placed if j != i]
        union_fine = _union([prepared[j].fine for j in others], [poses[j] for j in others])
        return others, union_fine, judged(i, poses[i], others, union_fine)

    now = {i: state(i) for i in free}
    replaced = []
    for i in sorted(free, key=lambda i: (-now[i][2][1], i)):
        # Judged again only when a scan re-placed before it changed its surroundings.
        others, union_fine, (fitness, through) = state(i) if replaced else now[i]
        if through < options.recheck_through:
            continue  # nothing could undercut it by the margin
        union = _union([prepared[j].coarse for j in others], [poses[j] for j in others])
        transform, _ = _icp(prepared[i].coarse, union, priors[i], schedule)
        new_fitness, new_through = judged(i, transform, others, union_fine)
        better = new_through <= through - options.recheck_through and new_fitness >= fitness - 0.05
        if better and _off_prior(prepared[i], transform, options) is None:
            poses[i] = transform
            replaced.append(i)
    return replaced


def _overlapping_pairs(prepared, placed, poses, spacing, min_overlap) -> list[tuple[int, int]]:
    pairs = []
    for a, i in enumerate(placed):
        for j in placed[a + 1 :]:
            j_from_i = np.linalg.inv(poses[j]) @ poses[i]
            fraction = max(
                _reg.evaluate_registration(
                    prepared[s].fine, prepared[t].fine, 4 * spacing, pose
                ).fitness
                for s, t, pose in ((i, j, j_from_i), (j, i, np.linalg.inv(j_from_i)))
            )
            if fraction >= min_overlap:
                pairs.append((i, j))
    return pairs


def _correspondences(source: PreparedScan, target: PreparedScan, target_from_source, distance):
    """Trusted samples of ``source`` paired with the nearest ``target`` sample.

    Nearest by neighbour means (``PreparedScan.smooth``), not by the samples: which
    partner a sample gets then does not depend on its own noise.

    Returns
    -------
    rows : (m,) int
        Source samples paired.
    index : (m,) int
        Their partners in ``target``.
    """
    rows = np.flatnonzero(source.trusted)
    d, index = target.tree.query(
        _transform(target_from_source, source.smooth[rows]), distance_upper_bound=distance
    )
    keep = np.isfinite(d)
    # Dropped, not re-paired: near the boundary of the target's trusted region they
    # would all lean inwards.
    keep[keep] = target.trusted[index[keep]]
    # Facing opposite ways: the two sides of a thin part, not the same surface.
    normals = source.normals[rows[keep]] @ target_from_source[:3, :3].T
    keep[keep] = np.einsum("ij,ij->i", normals, target.normals[index[keep]]) > 0.5
    return rows[keep], index[keep]


def _normal_equations(
    prepared, pairs, poses, column, centre, distance, plane, shape=False, power=0.0
):
    """Gauss-Newton normal equations ``h delta = b`` of every pair's residuals, both ways,
    over the free poses (``column``: scan -> first of its 6 columns, omega then shift);
    ``shape``: point-to-plane with the wide windows' normals (the conditioning test);
    ``power``: residuals weighted by the pair's confidences to that power
    (``RegistrationOptions.fine_weight_power``; not in the conditioning test). Also
    returns how many residual rows went in and the sum of their squares (m^2)."""
    h = np.zeros((6 * len(column), 6 * len(column)))
    b = np.zeros(6 * len(column))
    count = 0
    sse = 0.0
    for i, j in pairs:
        for s, t in ((i, j), (j, i)):
            src, tgt = prepared[s], prepared[t]
            rows, index = _correspondences(src, tgt, np.linalg.inv(poses[t]) @ poses[s], distance)
            if len(rows) == 0:
                continue
            # World frame, about the centre. The lever arm is taken at the neighbour
            # mean: at the sample itself it would carry the sample's sideways noise,
            # correlated with the residual.
            p = _transform(poses[s], src.points[rows]) - centre
            q = _transform(poses[t], tgt.points[index]) - centre
            lever = _transform(poses[s], src.smooth[rows]) - centre
            if shape:
                # Each sample with its own wide-window normal (Gelfand et al. 2003): on
                # a sphere or a cylinder these rows vanish exactly along the symmetry,
                # where a partner's normal, a sample away, would not.
                normal = np.nan_to_num(src.shape_normals[rows]) @ poses[s][:3, :3].T
                jac = np.hstack([np.cross(lever, normal), normal])[:, None, :]
                res = np.einsum("ij,ij->i", normal, p - q)[:, None]
            elif plane:
                normal = tgt.normals[index] @ poses[t][:3, :3].T
                jac = np.hstack([np.cross(lever, normal), normal])[:, None, :]
                res = np.einsum("ij,ij->i", normal, p - q)[:, None]
            else:
                skew = np.zeros((len(p), 3, 3))
                skew[:, 0, 1], skew[:, 0, 2] = -lever[:, 2], lever[:, 1]
                skew[:, 1, 2] = -lever[:, 0]
                skew -= skew.transpose(0, 2, 1)
                jac = np.concatenate([-skew, np.broadcast_to(np.eye(3), skew.shape)], 2)
                res = p - q
            if power > 0 and not shape:
                weight = (src.confidence[rows] * tgt.confidence[index]) ** power
                jac = jac * np.sqrt(weight)[:, None, None]
                res = res * np.sqrt(weight)[:, None]
            jtj = np.einsum("nki,nkj->ij", jac, jac)
            jtr = np.einsum("nki,nk->i", jac, res)
            count += res.size
            sse += float(np.sum(res * res))
            # The residual moves with s's pose (+) and against t's (-).
            for u, sign_u in ((s, 1.0), (t, -1.0)):
                if u not in column:
                    continue
                cu = column[u]
                b[cu : cu + 6] -= sign_u * jtr
                for v, sign_v in ((s, 1.0), (t, -1.0)):
                    if v in column:
                        cv = column[v]
                        h[cu : cu + 6, cv : cv + 6] += sign_u * sign_v * jtj
    return h, b, count, sse


@dataclass(frozen=True)
class _Conditioning:
    """The free poses' normal matrix in unit-free coordinates, and its weak directions.

    ``z = scale * delta``: rotations as arcs at the radius ``radius`` (so both halves of
    a pose are lengths), then each scan's block divided by its own largest curvature, so
    that a scan with little overlap is not mistaken for an ill-posed one. Scans without
    pairs (an all-zero block) are left out (``active``).
    """

    scale: np.ndarray
    active: np.ndarray
    values: np.ndarray
    vectors: np.ndarray
    weak: np.ndarray


def _conditioning(h: np.ndarray, radius: float, min_constraint: float) -> _Conditioning:
    unit = np.tile([radius] * 3 + [1.0] * 3, len(h) // 6)
    hy = h / np.outer(unit, unit)
    top = np.array([np.linalg.eigvalsh(hy[k : k + 6, k : k + 6])[-1] for k in range(0, len(h), 6)])
    active = np.repeat(top > 0, 6)
    scale = unit * np.repeat(np.sqrt(np.where(top > 0, top, 1.0)), 6)
    hz = (h / np.outer(scale, scale))[np.ix_(active, active)]
    values, vectors = np.linalg.eigh(hz)
    return _Conditioning(scale, active, values, vectors, values < min_constraint)


def _twist(motion: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(omega, shift) with ``_rigid(omega, shift, centre) == motion`` (inverse of _rigid)."""
    rotation = motion[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))
    axis = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    if angle < 1e-12:
        omega = axis / 2.0
    elif angle > np.pi - 1e-6:  # half a turn: the axis from the symmetric part
        eigenvalues, eigenvectors = np.linalg.eigh((rotation + rotation.T) / 2.0)
        omega = angle * eigenvectors[:, -1]
    else:
        omega = angle * axis / (2.0 * np.sin(angle))
    shift = motion[:3, 3] - (centre - rotation @ centre)
    return np.concatenate([omega, shift])


def _describe_weak(
    cond: _Conditioning, free: list, centre: np.ndarray, min_constraint: float
) -> dict[int, str]:
    """Per scan, the directions of its pose the overlaps leave unfixed, in words.

    The weak directions restricted to a scan's pose span its unfixed motions (left
    singular vectors with a share above 0.3); each is named as a screw: a translation,
    or a rotation about an axis through a point (world frame, session units).
    """
    where = np.flatnonzero(cond.active)
    weak = np.zeros((len(cond.scale), int(cond.weak.sum())))
    weak[where] = cond.vectors[:, cond.weak]
    smallest = float(max(cond.values[cond.weak].min(), 0.0)) if cond.weak.any() else 0.0
    out: dict[int, str] = {}
    for n, i in enumerate(free):
        block = weak[6 * n : 6 * n + 6]
        if not block.any():
            continue
        left, share, _ = np.linalg.svd(block, full_matrices=False)
        # Back from unit-free coordinates to (omega, shift), then a basis of the same
        # motions in which the translations are pure (a plane: two translations and a
        # rotation, rather than three rotations about arbitrary points).
        basis = left[:, share**2 > 0.3] / cond.scale[6 * n : 6 * n + 6, None]
        arcs = basis[:3] * cond.scale[6 * n] / cond.scale[6 * n + 3]
        basis = basis @ np.linalg.svd(arcs)[2].T
        words = []
        for x in basis.T:
            omega, shift = x[:3], x[3:]
            arc = np.linalg.norm(omega) * cond.scale[6 * n] / cond.scale[6 * n + 3]
            if arc < 0.1 * np.linalg.norm(shift):
                words.append("translation along ({:.2f}, {:.2f}, {:.2f})".format(*_unit(shift)))
            else:
                # Motion of x: omega x (x - centre) + shift; the axis passes through
                # centre + omega x shift / |omega|^2.
                through = centre + np.cross(omega, shift) / (omega @ omega)
                axis = "({:.2f}, {:.2f}, {:.2f})".format(*_unit(omega))
                words.append(
                    f"rotation about {axis} through ({', '.join(f'{c:.4g}' for c in through)})"
                )
        if words:
            out[i] = (
                f"ill-posed: the overlaps leave {len(words)} of the pose's 6 directions "
                f"unfixed ({'; '.join(words)}; world frame), constraint {smallest:.1e} of "
                f"the strongest, minimum {min_constraint:g}; the pose keeps its prior there"
            )
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    v = v / np.linalg.norm(v)
    return v * np.sign(v[np.argmax(np.abs(v))])  # one sign for one axis


def _refine_jointly(
    prepared, placed, poses, priors, anchor, spacing, options
) -> tuple[dict[int, np.ndarray], dict[int, str]]:
    """Point-to-plane (or point-to-point) ICP of every overlapping pair at once.

    Minimises the sum, over overlapping pairs both ways, of squared distances between
    trusted samples and their partners, by Gauss-Newton over every pose but the anchor's.
    Each pose is updated by a small rotation about the centre of the placed samples and
    a shift (world frame), which keeps the normal equations well scaled.

    Directions of the poses the overlaps do not fix (``RegistrationOptions.min_constraint``:
    planes, spheres, surfaces of revolution) get no Gauss-Newton steps, and the motion
    the join made along them from the priors is undone: the pose keeps its prior there.

    Returns
    -------
    poses : dict of scan -> (4, 4)
    ill_posed : dict of scan -> status
        ``"ill-posed: ..."`` for the scans with a direction left unfixed.
    """
    poses = {i: np.array(poses[i], dtype=float) for i in placed}
    if len(placed) < 2:
        return poses, {}
    pairs = _overlapping_pairs(prepared, placed, poses, spacing, options.min_overlap)
    free = [i for i in placed if i != anchor]
    column = {i: 6 * k for k, i in enumerate(free)}
    world = [_transform(poses[i], prepared[i].points) for i in placed]
    centre = np.mean([w.mean(axis=0) for w in world], 0)
    # The rotations' lever: the placed samples' RMS distance from the centre.
    radius = float(np.sqrt(np.mean(np.concatenate([np.sum((w - centre) ** 2, 1) for w in world]))))
    plane = options.fine_method == "point-to-plane"
    # Which directions the geometry fixes, from the wide windows' normals at the
    # join's poses (a pose moves little from here on).
    h, _, _, _ = _normal_equations(
        prepared, pairs, poses, column, centre, options.fine_schedule[0] * spacing, plane, True
    )
    cond = _conditioning(h, radius, options.min_constraint)
    x = np.concatenate([_twist(poses[i] @ np.linalg.inv(priors[i]), centre) for i in free])
    hz = h / np.outer(cond.scale, cond.scale)
    # Unit-free coordinates of the active poses (z = scale * delta), embedded.
    embed = np.zeros((len(x), int(cond.active.sum())))
    embed[cond.active] = np.eye(int(cond.active.sum()))
    fixed = [embed @ cond.vectors[:, cond.weak]]
    for i in free:
        # A scan the join carried beyond the prior limit, along a direction its overlaps,
        # the others held, barely fix (up to ten times the limit): the simulated torus's
        # turn about its axis, which pairwise ICP slid 49 to 127 degrees from six
        # scans' priors. Its motion along it is undone too, as along the unfixed ones.
        c = column[i]
        if not cond.active[c] or _off_prior(prepared[i], poses[i], options) is None:
            continue
        values, vectors = np.linalg.eigh(hz[c : c + 6, c : c + 6])
        local = np.zeros((len(x), int(np.sum(values < 10 * options.min_constraint))))
        local[c : c + 6] = vectors[:, values < 10 * options.min_constraint]
        fixed.append(local)
    fixed = np.hstack(fixed)
    strong = None
    if fixed.shape[1]:
        # Undo the join's motion (from the prior) along the unfixed directions, and
        # take Gauss-Newton steps only in the others: x = strong @ y.
        basis, _ = np.linalg.qr(fixed)
        back = -(basis @ (basis.T @ (x * cond.scale))) / cond.scale
        for i in free:
            c = column[i]
            poses[i] = _rigid(back[c : c + 3], back[c + 3 : c + 6], centre) @ poses[i]
        # The steps: orthogonal to those directions, none for a scan without pairs.
        strong = null_space(np.vstack([basis.T, np.eye(len(x))[~cond.active]]))
        strong /= cond.scale[:, None]
    for step in options.fine_schedule:
        rms = []
        for _ in range(options.fine_iterations):
            h, b, count, sse = _normal_equations(
                prepared, pairs, poses, column, centre, step * spacing, plane,
                power=options.fine_weight_power,
            )  # fmt: skip
            # A scan without pairs (or a part of the graph cut off from the anchor) has
            # no information: a touch of damping keeps it where the join put it.
            if strong is not None:
                hs = strong.T @ h @ strong
                hs += np.eye(len(hs)) * 1e-9 * max(np.trace(hs) / max(len(hs), 1), 1e-30)
                delta = strong @ np.linalg.solve(hs, strong.T @ b)
            else:
                h += np.eye(len(h)) * 1e-9 * max(np.trace(h) / max(len(h), 1), 1e-30)
                delta = np.linalg.solve(h, b)
            # A trust region: no pose moves further in one step than the partners'
            # window, beyond which it would have none. A scan that only a sliver of
            # overlap holds (the simulated leaf's top view) otherwise slid metres along
            # the direction the sliver hardly fixes within a few steps.
            largest = max(
                max(0.1 * np.linalg.norm(delta[column[i] : column[i] + 3]),
                    np.linalg.norm(delta[column[i] + 3 : column[i] + 6]))
                for i in free
            )  # fmt: skip
            delta *= min(1.0, step * spacing / max(largest, 1e-300))
            for i in free:
                omega = delta[column[i] : column[i] + 3]
                shift = delta[column[i] + 3 : column[i] + 6]
                poses[i] = _rigid(omega, shift, centre) @ poses[i]
            # Partners change between steps, so the steps do not shrink to nothing; at a
            # hundredth of a sample spacing (10 cm lever for rotations) they are noise.
            # So are steps that move the residuals by a thousandth of a spacing (RMS,
            # from the normal equations), however far they turn the poses: a slide along
            # a direction the overlaps hardly fix. The simulated torus slid about its
            # axis for all 60 iterations (79 s; now 13 s, the same poses within 0.002
            # degrees after the turn about the axis); the blob's worst scan ends 0.005
            # degrees from where the 60 iterations took it (0.090 against 0.085).
            moved = float(np.sqrt(max(delta @ h @ delta, 0.0) / max(count, 1)))
            if largest < 0.01 * spacing or moved < 0.001 * spacing:
                break
            # And once the residuals stop falling: three steps that take the RMS down
            # by less than a thousandth of a spacing in all. On a thin part the partners
            # of both sides trade places from step to step and the steps never shrink
            # (the simulated leaf ran every iteration, 48 s against the blob's 12).
            rms.append(np.sqrt(sse / max(count, 1)))
            if len(rms) > 3 and rms[-4] - min(rms[-3:]) < 0.001 * spacing:
                break
    return poses, _describe_weak(cond, free, centre, options.min_constraint)


def _rigid(omega: np.ndarray, shift: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """World-frame update: rotate by ``omega`` (axis times angle) about ``centre``, shift."""
    angle = float(np.linalg.norm(omega))
    k = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    if angle < 1e-12:
        rotation = np.eye(3) + k
    else:
        k /= angle
        rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = centre - rotation @ centre + shift
    return out
