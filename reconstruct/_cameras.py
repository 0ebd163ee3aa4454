"""Photo-to-mesh pose refinement (Wood et al. Sec. 3, automated).

Photos carry ``rig_from_cam_prior`` from the rig's nominal kinematics; the object's
placement ``world_from_rig`` is unknown and the kinematics are slightly off.

1. Features: SIFT keypoints matched between neighbouring photos (by their prior viewing
   directions), verified by RANSAC, joined into tracks (``_features.py``).
2. Coarse placement: the tracks are triangulated with the prior poses (rig frame), the
   points above the platform are aligned to the mesh by ICP from a ring of yaw angles
   about the rig's vertical axis (the object may stand at any yaw), the best-fitting
   start wins.
3. Refinement, a bundle adjustment: reprojection residuals (Huber) of every
   observation, and for tracks on the object a point-to-plane residual that keeps their
   3D point on the mesh (the plane is the mesh's tangent plane at the closest point,
   renewed each outer round). Points off the mesh (the platform) stay free and still
   constrain the poses. Parameters: in ``rig`` mode the placement and the kinematic
   errors (elevation offset, hand-eye 6-DoF: the arm length is exactly the hand-eye's
   z, the azimuth offset the placement's yaw and the centre height its z, so those
   stay nominal; the elevation offset turns the camera about the elevation axis, a
   fixed rigid motion in the arm's frame that the hand-eye's 6 degrees of freedom
   absorb exactly, so the 13 parameters have a one-dimensional null space that the
   poses do not see; fitted to the simulated gantry's true poses they reproduce every
   pose to 1e-15, seeded arm length error included); in
   ``free`` mode every pose. With no mesh (``photos-only``): a joint bundle
   adjustment of every pose and point against weak priors on every pose
   (``_bundle.py``).
4. Re-measurement (with a mesh): the object's observations are re-measured by aligning
   patches warped through the mesh at the refined poses (:func:`remeasure_on_mesh`,
   coarse to fine), in rig mode the platform's through its plane
   (:func:`platform_tracks`), and the refinement runs again.
5. Photos whose inliers are too few or whose reprojection RMS is too large are reported
   as failed and left out downstream.
6. Rig mode reports how well the observations pin the poses (:class:`PoseUncertainty`):
   each photo's formal rotation and centre standard deviations and the principal axes
   of the whole camera set's turn against the mesh, so that a turn the object's shape
   and texture cannot fix (a symmetric object, too few features) is named, not hidden.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rigs import CameraIntrinsics
from rigs._kinematics import RigKinematics

from ._errors import ReconstructError
from ._features import Tracks

__all__ = [
    "MeshSurface",
    "PoseModel",
    "PoseUncertainty",
    "RefineOptions",
    "RefineResult",
    "OutlineCheck",
    "coarse_placement",
    "neighbour_pairs",
    "platform_tracks",
    "refine_poses",
    "remeasure_on_mesh",
    "triangulate",
]

Progress = Callable[[int, int, str], None]


# -- geometry helpers ----------------------------------------------------------------------


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def _transform(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 4, 4) from rotation vectors (..., 3) and translations (..., 3)."""
    rotvec = np.asarray(rotvec, float)
    shape = rotvec.shape[:-1]
    out = np.zeros(shape + (4, 4))
    out[..., :3, :3] = (
        Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(shape + (3, 3))
    )
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _rotvec(T: np.ndarray) -> np.ndarray:
    return (
        Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3))
        .as_rotvec()
        .reshape(T.shape[:-2] + (3,))
    )


def neighbour_pairs(
    world_from_cams: np.ndarray, *, neighbours: int = 8, max_angle_deg: float = 40.0
) -> list[tuple[int, int]]:
    """Photo pairs worth matching: each photo with its nearest by viewing direction.

    Parameters
    ----------
    world_from_cams : (n, 4, 4)
        Prior poses (any common frame).
    neighbours : int
        Pairs per photo (the union over photos is returned, each pair once, i < j).
    max_angle_deg : float
        Pairs whose optical axes differ by more are not matched.
    """
    axis = world_from_cams[:, :3, 2]
    cos = np.clip(axis @ axis.T, -1.0, 1.0)
    np.fill_diagonal(cos, -2.0)
    out = set()
    for i in range(len(axis)):
        for j in np.argsort(-cos[i])[:neighbours]:
            if cos[i, j] >= np.cos(np.radians(max_angle_deg)):
                out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sums of the rows of ``values`` (k, ...) per ``index`` (k,) in [0, n): (n, ...).

    The same sums as ``np.add.at`` (each bin adds its rows in their order, from zero),
    by one ``np.bincount`` per component: ``np.add.at`` took 23 of the 77 s of a rig
    refinement on the unit test's world.
    """
    flat = values.reshape(len(values), -1)
    out = np.empty((n, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + values.shape[1:])


def _sum_outer_by(index: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """Per ``index`` (k,) in [0, n), the sum of R^T R over the observations' row blocks
    ``rows`` (k, r, d): (n, d, d), symmetric.

    The same sums as ``np.add.at`` of ``einsum("kri,krj->kij")``: each entry is that
    product summed over the r rows in order, then over the observations in order; only
    the upper triangle is summed (the lower is the same numbers).
    """
    d = rows.shape[2]
    out = np.empty((n, d, d))
    for i in range(d):
        for j in range(i, d):
            products = rows[:, 0, i] * rows[:, 0, j]
            for r in range(1, rows.shape[1]):
                products = products + rows[:, r, i] * rows[:, r, j]
            out[:, i, j] = out[:, j, i] = np.bincount(index, weights=products, minlength=n)
    return out


def normalised_coordinates(intrinsics: CameraIntrinsics, pixels: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates (x/z, y/z) of pixels (k, 2), as the
    triangulations use them: computed once per set of observations, since undistorting
    (iterative) is the costly part and the pixels do not change with the poses."""
    rays = intrinsics.pixel_rays(pixels)
    return rays[:, :2] / rays[:, 2:]


def triangulate(
    tracks: Tracks,
    cam_from_world: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    xy: np.ndarray | None = None,
    with_angle: bool = True,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Linear (DLT) triangulation of every track.

    Parameters
    ----------
    tracks : Tracks
    cam_from_world : (n_photos, 4, 4)
    intrinsics : CameraIntrinsics
    xy : (k, 2), optional
        The observations' :func:`normalised_coordinates`, when already known.
    with_angle : bool
        Also the ray angles (the refinement's evaluations need only the points).

    Returns
    -------
    points : (num_tracks, 3) float64
        World frame; NaN where a track has fewer than two usable views or lies behind a
        camera.
    angle_deg : (num_tracks,) float64, or None without ``with_angle``
        Largest angle between the track's rays (small: depth is poorly determined).
    """
    if xy is None:
        xy = normalised_coordinates(intrinsics, tracks.pixel)
    P = cam_from_world[tracks.photo, :3, :]  # (k, 3, 4)
    rows = np.concatenate(
        [xy[:, 0:1] * P[:, 2] - P[:, 0], xy[:, 1:2] * P[:, 2] - P[:, 1]], axis=1
    ).reshape(-1, 2, 4)
    # Normal equations per track: sum of A^T A (4x4), smallest eigenvector.
    M = _sum_outer_by(tracks.track, rows, tracks.num_tracks)
    _, vectors = np.linalg.eigh(M)
    h = vectors[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        points = h[:, :3] / h[:, 3:4]
    # Depth must be positive in every view.
    cam = np.einsum("kij,kj->ki", cam_from_world[tracks.photo, :3, :3], points[tracks.track])
    cam += cam_from_world[tracks.photo, :3, 3]
    behind = np.bincount(tracks.track, ~(cam[:, 2] > 0), minlength=tracks.num_tracks) > 0
    angle = _ray_angles_deg(tracks, cam_from_world, points) if with_angle else None
    points[behind | (tracks.lengths() < 2)] = np.nan
    return points, angle


def _ray_angles_deg(tracks: Tracks, cam_from_world: np.ndarray, points: np.ndarray):
    """(num_tracks,) twice the largest angle between a view's ray to the track's point
    (t, 3) and the track's mean ray, degrees."""
    centres = _inv(cam_from_world)[tracks.photo, :3, 3]
    rays = points[tracks.track] - centres
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    mean = _sum_by(tracks.track, rays, tracks.num_tracks)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    cos = np.einsum("ij,ij->i", rays, mean[tracks.track])
    min_cos = np.ones(tracks.num_tracks)
    np.minimum.at(min_cos, tracks.track, cos)
    return 2 * np.degrees(np.arccos(np.clip(min_cos, -1, 1)))


# -- the mesh ------------------------------------------------------------------------------


class MeshSurface:
    """A mesh to keep points on: closest points, normals and ray casts (open3d).

    Parameters
    ----------
    vertices : (n, 3) float64, world frame, metres
    faces : (m, 3) int64
        Faces of (nearly) zero area are left out: open3d gives them NaN normals, and
        a track whose closest point lands on one would stop the refinement with
        non-finite residuals. Clean-ups that split non-manifold vertices and then
        close holes leave such faces (two corners at one position), and Taubin
        smoothing makes more.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        self.num_degenerate_faces = 0
        if len(faces):
            # Areas as open3d sees them (float32 corners): a sliver of a millionth of
            # the median area covers nothing and has no reliable normal.
            corners = self.vertices.astype(np.float32).astype(np.float64)[faces]
            area = 0.5 * np.linalg.norm(
                np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
            )
            keep = area > 1e-6 * np.median(area)
            self.num_degenerate_faces = int(np.count_nonzero(~keep))
            faces = faces[keep]
        if len(faces) == 0:
            raise ValueError("MeshSurface: the mesh has no face of non-zero area")
        self.faces = faces
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)),
            o3d.core.Tensor(self.faces.astype(np.uint32)),
        )
        self.size_m = float(np.linalg.norm(np.ptp(self.vertices, axis=0)))

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points (n, 3), their face normals (n, 3) and distances (n,)."""
        q = self.scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        closest = q["points"].numpy().astype(np.float64)
        normals = q["primitive_normals"].numpy().astype(np.float64)
        return closest, normals, np.linalg.norm(points - closest, axis=1)

    def cast(self, origins: np.ndarray, directions: np.ndarray, *, normals: bool = False):
        """Distance along each unit ray to the first hit, (n,); inf where it misses
        (and with ``normals``, the hit faces' unit normals, (n, 3))."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = hits["t_hit"].numpy().astype(np.float64)
        if normals:
            return t, hits["primitive_normals"].numpy().astype(np.float64)
        return t

    def smooth_normals(self, points: np.ndarray, radius_m: float) -> np.ndarray:
        """Unit normals (n, 3) at surface ``points`` (n, 3), the area-weighted mean of
        the face normals whose centroids lie within ``radius_m`` (the closest face's
        where none does): a noisy mesh's face normals tilt at random, which feigns
        constraint on a surface sliding along itself."""
        tree, area_normals = self._face_centroids
        _, own, _ = self.closest(points)
        out = np.array(own, dtype=float)
        for i, near in enumerate(tree.query_ball_point(points, radius_m)):
            if near:
                total = area_normals[near].sum(axis=0)
                length = np.linalg.norm(total)
                if length > 0:
                    out[i] = total / length
        return out

    @cached_property
    def _face_centroids(self) -> tuple[cKDTree, np.ndarray]:
        """A k-d tree of the faces' centroids and their normals scaled by their areas."""
        corners = self.vertices[self.faces]
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        return cKDTree(corners.mean(axis=1)), 0.5 * cross

    def median_edge_m(self) -> float:
        """Median edge length of the mesh's faces."""
        corners = self.vertices[self.faces]
        return float(np.median(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)))

    def sample(self, count: int, seed: int = 0) -> o3d.geometry.PointCloud:
        """A uniform sample of the surface with normals (for ICP)."""
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.faces)
        )
        mesh.compute_triangle_normals()
        o3d.utility.random.seed(seed)
        return mesh.sample_points_uniformly(count, use_triangle_normal=True)


# -- the pose model --------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseModel:
    """How poses follow from parameters.

    Attributes
    ----------
    mode : {"rig", "free"}
    kinematics : RigKinematics or None
        Nominal kinematics (rig mode).
    axes_deg : (n, 2) float64 or None
        Per photo (horizontal, elevation) readings (rig mode).
    """

    mode: str
    kinematics: RigKinematics | None = None
    axes_deg: np.ndarray | None = None

    def num_params(self, num_photos: int) -> int:
        return 13 if self.mode == "rig" else 6 * num_photos

    def world_from_cams(self, params: np.ndarray, num_photos: int) -> np.ndarray:
        """(n, 4, 4) poses for a parameter vector."""
        if self.mode == "free":
            p = params.reshape(num_photos, 6)
            return _transform(p[:, :3], p[:, 3:])
        world_from_rig = _transform(params[0:3], params[3:6])
        k = self.kinematics
        kin = RigKinematics(
            kind=k.kind,
            arm_length_m=k.arm_length_m,
            center_height_m=k.center_height_m,
            azimuth_offset_rad=k.azimuth_offset_rad,
            elevation_offset_rad=k.elevation_offset_rad + params[6],
            ideal_cam_from_cam=_transform(params[7:10], params[10:13]),
        )
        rig_from_cams = np.stack([kin.rig_from_cam(h, e) for h, e in self.axes_deg])
        return world_from_rig @ rig_from_cams

    def initial(self, world_from_rig: np.ndarray, world_from_cams: np.ndarray) -> np.ndarray:
        """Parameters that reproduce the nominal model (rig) or the given poses (free)."""
        if self.mode == "free":
            return np.concatenate([_rotvec(world_from_cams), world_from_cams[:, :3, 3]], 1).ravel()
        H = self.kinematics.ideal_cam_from_cam
        return np.concatenate(
            [_rotvec(world_from_rig), world_from_rig[:3, 3], [0.0], _rotvec(H), H[:3, 3]]
        )

    def kinematics_of(self, params: np.ndarray) -> RigKinematics:
        """The refined kinematics (rig mode)."""
        k = self.kinematics
        return RigKinematics(
            kind=k.kind,
            arm_length_m=k.arm_length_m,
            center_height_m=k.center_height_m,
            azimuth_offset_rad=k.azimuth_offset_rad,
            elevation_offset_rad=k.elevation_offset_rad + float(params[6]),
            ideal_cam_from_cam=_transform(params[7:10], params[10:13]),
        )


# -- coarse placement -----------------------------------------------------------------------


def _icp_point_to_plane(
    source: np.ndarray,
    target: np.ndarray,
    normals: np.ndarray,
    tree: cKDTree,
    distance: float,
    start: np.ndarray,
    max_iterations: int = 50,
) -> np.ndarray:
    """Point-to-plane ICP with Tukey weights (scale ``distance``), deterministic.

    open3d 0.20's ``registration_icp`` returns slightly different transforms on identical
    inputs from run to run (parallel reductions), which made the whole cameras stage
    irreproducible; this is the same fit with single-threaded correspondences and a
    fixed summation order.

    Parameters
    ----------
    source : (n, 3) points moved by the transform
    target, normals : (m, 3) target points and their unit normals; ``tree`` is over them
    distance : correspondences farther than this are left out
    start : (4, 4) initial transform

    Returns
    -------
    (4, 4) target_from_source
    """
    transform = np.array(start, dtype=float)
    previous = None
    for _ in range(max_iterations):
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        d, index = tree.query(moved, distance_upper_bound=distance)
        keep = np.isfinite(d)
        if keep.sum() < 6:
            break
        p, q, n = moved[keep], target[index[keep]], normals[index[keep]]
        residual = np.einsum("ij,ij->i", p - q, n)
        weight = np.clip(1.0 - (residual / distance) ** 2, 0.0, None) ** 2
        jac = np.hstack([np.cross(p, n), n])
        h = (jac * weight[:, None]).T @ jac
        b = -(jac * weight[:, None]).T @ residual
        try:
            x = np.linalg.solve(h, b)
        except np.linalg.LinAlgError:
            break
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        step[:3, 3] = x[3:]
        transform = step @ transform
        # open3d's default convergence test: fitness and RMSE both change by < 1e-6.
        fitness = keep.mean()
        rmse = float(np.sqrt(np.mean(residual**2)))
        if previous is not None and (
            abs(fitness - previous[0]) < 1e-6 and abs(rmse - previous[1]) < 1e-6 * max(rmse, 1e-30)
        ):
            break
        previous = (fitness, rmse)
    return transform


@dataclass(frozen=True)
class OutlineCheck:
    """The photos' backgrounds, to rule out placements that put the mesh onto them.

    A shape nearly symmetric about the rig's axis (a mug: its body is, its handle is
    not) gives the triangulated features the same fit at any yaw; on the simulated cup
    at 480 x 360 the coarse placement chose the handle's mirror image, 179.5 degrees
    off, and no refinement comes back from there. The handle's outline does tell.

    Attributes
    ----------
    background : (n, h, w) bool
        Pixels well clear of the object and the platform in each photo (dark backdrop,
        eroded so that a few pixels of prior pose error do not count against a start).
    rig_from_cams : (n, 4, 4)
        The photos' prior poses in the rig frame.
    intrinsics : CameraIntrinsics
    """

    background: np.ndarray
    rig_from_cams: np.ndarray
    intrinsics: CameraIntrinsics

    @classmethod
    def from_photos(cls, grey, rig_from_cams, intrinsics, *, level=0, margin_px=3,
                    max_photos=12) -> OutlineCheck:  # fmt: skip
        """From grey photos (n, h, w), ``max_photos`` of them evenly spread."""
        import cv2

        pick = np.unique(np.linspace(0, len(grey) - 1, min(max_photos, len(grey))).astype(int))
        kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
        background = np.array(
            [
                cv2.erode((np.asarray(grey[k]) <= level).astype(np.uint8), kernel) > 0 for k in pick
            ]  # fmt: skip
        )
        return cls(background, np.asarray(rig_from_cams, float)[pick], intrinsics)

    def misfit(self, world_from_rig: np.ndarray, points_world: np.ndarray) -> float:
        """Fraction of the projections of ``points_world`` (m, 3), on the mesh, that fall
        on background for the placement ``world_from_rig``; points behind a camera or off
        its image do not count either way."""
        h, w = self.background.shape[1:]
        cam_from_world = _inv(world_from_rig @ self.rig_from_cams)
        hits = total = 0
        for mask, pose in zip(self.background, cam_from_world, strict=True):
            cam = points_world @ pose[:3, :3].T + pose[:3, 3]
            front = cam[:, 2] > 1e-6
            uv = np.rint(self.intrinsics.project(cam[front])).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            hits += int(mask[uv[inside, 1], uv[inside, 0]].sum())
            total += int(inside.sum())
        return hits / max(total, 1)


def coarse_placement(
    points_rig: np.ndarray,
    surface: MeshSurface,
    *,
    yaw_steps: int = 24,
    keep_starts: int = 3,
    coarse_points: int = 600,
    seed: int = 0,
    outlines: OutlineCheck | None = None,
    misfit_slack: float = 0.003,
) -> tuple[np.ndarray, float]:
    """``world_from_rig`` that puts triangulated points onto the mesh.

    Parameters
    ----------
    points_rig : (n, 3)
        Triangulated points on the object (rig frame; the platform's points removed).
    surface : MeshSurface
    yaw_steps : int
        ICP starts: yaw angles about the rig's z axis, each with the point cloud's centre
        moved onto the mesh's.
    keep_starts : int
        The starts that fit best after the coarse ICP (10 % and 4 % of the object's size)
        go on to the fine ICP (1.5 % and 0.6 %); the others are dropped.
    coarse_points : int
        The coarse ICP uses an even subsample of this many points (every k-th): it only
        has to find the basin, and it was 90 % of the placement's time on all of them.
    outlines : OutlineCheck, optional
        Starts whose mesh falls on the photos' background more than the best start's
        does (by ``misfit_slack``, a fraction of the mesh's projected points) are dropped
        before the fits are compared.

    Returns
    -------
    world_from_rig : (4, 4)
    fitness : float
        Fraction of points within 1 % of the object's size of the mesh.
    """
    sample = surface.sample(100_000, seed=seed)
    target = np.asarray(sample.points, dtype=float)
    normals = np.asarray(sample.normals, dtype=float)
    tree = cKDTree(target)
    source = np.asarray(points_rig, dtype=float)
    coarse = source[:: max(1, len(source) // coarse_points)]
    size = surface.size_m
    mesh_centre = surface.vertices.mean(axis=0)
    cloud_centre = np.median(points_rig, axis=0)

    def score(transform):
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        d, _ = tree.query(moved, distance_upper_bound=0.01 * size)
        inlier = np.isfinite(d)
        rmse = float(np.sqrt(np.mean(d[inlier] ** 2))) if inlier.any() else np.inf
        return float(inlier.mean()), rmse

    starts = []
    for k in range(yaw_steps):
        yaw = 2 * np.pi * k / yaw_steps
        transform = np.eye(4)
        transform[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
        transform[:3, 3] = mesh_centre - transform[:3, :3] @ cloud_centre
        for distance in (0.1 * size, 0.04 * size):
            transform = _icp_point_to_plane(coarse, target, normals, tree, distance, transform)
        fitness, rmse = score(transform)
        starts.append((-fitness, rmse, k, transform))
    if outlines is not None:
        probe = target[:: max(1, len(target) // 5000)]
        misfits = [outlines.misfit(s[3], probe) for s in starts]
        starts = [s for s, m in zip(starts, misfits, strict=True)
                  if m <= min(misfits) + misfit_slack]  # fmt: skip
    refined = []
    # Sorted by fitness, then RMSE, then yaw index: a fixed order, so ties break alike
    # (max keeps the first of equals).
    for _, _, _, transform in sorted(starts, key=lambda s: s[:3])[:keep_starts]:
        for distance in (0.015 * size, 0.006 * size):
            transform = _icp_point_to_plane(source, target, normals, tree, distance, transform)
        refined.append((*score(transform), transform))
    fitness, _, transform = max(refined, key=lambda r: (r[0], -r[1]))
    return transform, fitness


# -- refinement ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RefineOptions:
    """Bundle-adjustment settings.

    Attributes
    ----------
    rounds : int
        Rig mode: outer rounds (solve, drop outliers).
    max_alternations : int
        Free mode: rounds of points-then-poses at most.
    converged : float
        Stop when no parameter moved more than this (radians or metres) in a round.
    loss_scale_px : float
        Scale of the robust loss on reprojection residuals (Cauchy in rig mode, Huber in
        the resections).
    outlier_px : float
        Observations whose residual exceeds this after a round are dropped.
    on_mesh_m : float or None
        A track whose point lies within this of the mesh is held on it; default 1 % of
        the object's size.
    mesh_sigma_m : float
        Distance off the mesh's tangent plane that costs as much as one pixel of
        reprojection error (the mesh is accurate to a few hundredths of a millimetre on
        the simulated rig; one pixel is about 0.4 mm on the object there).
    min_inliers : int
        A photo with fewer inlier observations fails.
    max_rms_px : float
        A photo whose reprojection RMS exceeds this fails.
    """

    rounds: int = 4
    loss_scale_px: float = 0.7
    outlier_px: float = 2.0
    on_mesh_m: float | None = None
    mesh_sigma_m: float = 1e-4
    min_inliers: int = 20
    max_rms_px: float = 2.0
    max_alternations: int = 30
    converged: float = 1e-7


@dataclass(frozen=True)
class PoseUncertainty:
    """Rig mode: formal (first-order) standard deviations of the refined poses.

    From the last round's normal equations, each residual weighted as the robust loss
    weighs it at the solution, scaled by the observation noise estimated from the
    residuals. They say how well the observations pin each direction, not how far the
    poses are off: a bias of the observations (highlights that move over the surface)
    or of the mesh is not in them.

    Attributes
    ----------
    rotation_sigma_deg : (n,) float64
        Each photo's rotation: the largest of its three principal standard deviations.
    centre_sigma_mm : (n,) float64
        Each photo's centre: the largest principal standard deviation.
    turn_sigma_deg : (3,) float64
        The whole camera set's common turn against the mesh (the placement's rotation,
        a world-frame rotation vector): principal standard deviations, ascending.
    turn_axes_world : (3, 3) float64
        Row k: the world-frame axis of ``turn_sigma_deg[k]``.
    noise_px : float
        The observation noise the figures are scaled by (pixels: the robustly weighted
        residuals' RMS, the track points' degrees of freedom counted out, read as the
        Gaussian noise that gives it).
    """

    rotation_sigma_deg: np.ndarray
    centre_sigma_mm: np.ndarray
    turn_sigma_deg: np.ndarray
    turn_axes_world: np.ndarray
    noise_px: float


def _rotation_change(R: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """(..., 3) world-frame rotation vectors of ``R @ R0^T``, (..., 3, 3) each."""
    return Rotation.from_matrix((R @ np.swapaxes(R0, -1, -2)).reshape(-1, 3, 3)).as_rotvec()


def _gaussian_noise(weighted_rms: float, loss_scale: float) -> float:
    """The standard deviation of Gaussian residuals whose Cauchy-weighted RMS
    (weights ``1 / (1 + (r / loss_scale)^2)``) is ``weighted_rms``: the weights favour
    the small residuals, so the weighted RMS reads low (0.267 for 0.3 px at a scale of
    0.7 px)."""
    x, w = np.polynomial.hermite_e.hermegauss(60)  # E over N(0, 1)
    sigma = weighted_rms
    for _ in range(50):
        r = sigma * x
        cauchy = 1.0 / (1.0 + (r / loss_scale) ** 2)
        reads = np.sqrt(np.sum(w * cauchy * r**2) / np.sum(w * cauchy))
        if reads <= 0:
            break
        sigma *= weighted_rms / reads
    return float(sigma)


SMOOTH_NORMAL_EDGES = 4.0  # radius of the uncertainty's mesh normals, in median edges


def _pose_uncertainty(
    residuals: Callable[[np.ndarray], np.ndarray],
    params: np.ndarray,
    model: PoseModel,
    num_photos: int,
    loss_scale_px: float,
    point_dof: int,
    step: float = 1e-6,
) -> PoseUncertainty:
    """Formal standard deviations of rig-mode poses at ``params`` (see
    :class:`PoseUncertainty`).

    ``residuals`` (p,) -> (m,) is the last round's (reprojections in pixels, distances
    off the mesh in pixel-equivalents), under the Cauchy loss of scale ``loss_scale_px``;
    ``point_dof`` the coordinates of the track points eliminated in it (3 a track).
    Directions of the parameters that move no pose (the elevation offset against the
    hand-eye) are projected out first; a direction the observations do not pin at all
    (a turn about a symmetric object's axis) gets a standard deviation near 1e7 times
    the best-pinned one's, not an error.
    """
    p = np.asarray(params, float)
    k = len(p)
    r0 = residuals(p)
    jac = np.empty((len(r0), k))
    poses = np.empty((2, k, num_photos, 4, 4))
    placements = np.empty((2, k, 4, 4))
    for j in range(k):
        d = np.zeros(k)
        d[j] = step
        jac[:, j] = (residuals(p + d) - residuals(p - d)) / (2 * step)
        for side, sign in enumerate((1.0, -1.0)):
            poses[side, j] = model.world_from_cams(p + sign * d, num_photos)
            placements[side, j] = _transform(p[0:3] + sign * d[0:3], p[3:6] + sign * d[3:6])
    weight = 1.0 / (1.0 + (r0 / loss_scale_px) ** 2)  # Cauchy's IRLS weight
    # The residuals' variance at unit weight, the degrees of freedom the eliminated
    # points took counted out: most tracks have two or three views, and a point fitted
    # to two rays leaves a quarter of their noise in the residuals (not counting them,
    # a 40-photo session read 0.05 px for 0.3).
    weighted = float(np.sqrt(np.sum(weight * r0**2) / max(np.sum(weight) - k - point_dof, 1.0)))
    noise2 = _gaussian_noise(weighted, loss_scale_px) ** 2
    jw = jac * np.sqrt(weight)[:, None]
    # Pose map Jacobians, (n, 6, k): world-frame rotation vector and centre per photo.
    rot = _rotation_change(poses[0, :, :, :3, :3], poses[1, :, :, :3, :3]).reshape(
        k, num_photos, 3
    ) / (2 * step)
    centre = (poses[0, :, :, :3, 3] - poses[1, :, :, :3, 3]) / (2 * step)
    g = np.concatenate([rot, centre], axis=2).transpose(1, 2, 0)
    turn = _rotation_change(placements[0, :, :3, :3], placements[1, :, :3, :3]).T / (2 * step)
    # The directions that move some pose: the row space of the stacked pose map.
    _, sv, vt = np.linalg.svd(g.reshape(-1, k), full_matrices=False)
    basis = vt[sv > 1e-9 * sv[0]].T
    h = basis.T @ (jw.T @ jw) @ basis
    lam, vec = np.linalg.eigh(h)
    lam = np.maximum(lam, 1e-14 * lam[-1])
    cov = noise2 * basis @ (vec / lam) @ vec.T @ basis.T
    rot_cov = np.einsum("nak,kl,nbl->nab", g[:, :3], cov, g[:, :3])
    centre_cov = np.einsum("nak,kl,nbl->nab", g[:, 3:], cov, g[:, 3:])
    turn_var, turn_axes = np.linalg.eigh(turn @ cov @ turn.T)
    return PoseUncertainty(
        rotation_sigma_deg=np.degrees(np.sqrt(np.linalg.eigvalsh(rot_cov)[:, -1])),
        centre_sigma_mm=1000.0 * np.sqrt(np.linalg.eigvalsh(centre_cov)[:, -1]),
        turn_sigma_deg=np.degrees(np.sqrt(np.maximum(turn_var, 0.0))),
        turn_axes_world=turn_axes.T,
        noise_px=float(np.sqrt(noise2)),
    )


@dataclass
class RefineResult:
    """Refined poses and per-photo statistics.

    Attributes
    ----------
    world_from_cams : (n, 4, 4)
    params : (p,) the final parameters of the pose model
    rms_px : (n,) reprojection RMS over each photo's inlier observations (NaN: none)
    inliers : (n,) int
    status : list of str, ``"ok"`` or ``"failed: ..."``
    points : (t, 3) track points (NaN: unused)
    on_mesh : (t,) bool
    history : list of dict, per round
    uncertainty : PoseUncertainty or None
        Rig mode: the formal standard deviations of the poses (free mode, or
        ``uncertainty=False``: None).
    """

    world_from_cams: np.ndarray
    params: np.ndarray
    rms_px: np.ndarray
    inliers: np.ndarray
    status: list
    points: np.ndarray
    on_mesh: np.ndarray
    history: list = field(default_factory=list)
    uncertainty: PoseUncertainty | None = None

    def params_world_from_rig(self, model: PoseModel) -> np.ndarray:
        """Rig mode: the refined placement ``world_from_rig`` (4, 4)."""
        if model.mode != "rig":
            raise ValueError("world_from_rig is a rig-mode parameter")
        return _transform(self.params[0:3], self.params[3:6])


def _project(intrinsics: CameraIntrinsics, cam_from_world: np.ndarray, photo, points):
    """Pixels of world points seen by the given photos, (k, 2); and depth (k,)."""
    cam = (
        np.einsum("kij,kj->ki", cam_from_world[photo, :3, :3], points)
        + cam_from_world[photo, :3, 3]
    )
    return intrinsics.project(cam), cam[:, 2]


# A track held on the mesh must be seen by at least one of its cameras within this
# cosine of its surface normal (73 degrees).
_MIN_VIEW_COS = 0.3


@dataclass(frozen=True)
class _Plan:
    """Which tracks are free and which are held on the mesh, fixed for one round so
    that the residuals are smooth in the pose parameters (no track switching on or off
    between the evaluations of a finite difference).

    Attributes
    ----------
    free : (t,) bool
        Tracks triangulated without the mesh.
    on_mesh : (t,) bool
        Tracks held on the mesh's tangent plane at their closest point.
    plane_points, plane_normals : (t, 3) float64
        That tangent plane (world frame; rows of other tracks are unused).
    """

    free: np.ndarray
    on_mesh: np.ndarray
    plane_points: np.ndarray
    plane_normals: np.ndarray

    def used_observations(self, tracks: Tracks) -> np.ndarray:
        """(k,) bool: observations of free or on-mesh tracks."""
        return (self.free | self.on_mesh)[tracks.track]


def _plan_round(tracks, cam_from_world, intrinsics, surface, near_m, previous=None) -> _Plan:
    """Free and on-mesh tracks for the current poses (see :class:`_Plan`).

    ``previous`` (t, 3): last round's on-mesh points (NaN elsewhere). Their tangent
    planes are taken at those points rather than at the noisier free triangulation, so
    that the re-linearisation settles instead of hopping between faces."""
    points, angle = triangulate(tracks, cam_from_world, intrinsics)
    ok = np.isfinite(points).all(axis=1) & (angle >= 1.0)
    if previous is not None:
        known = ok & np.isfinite(previous).all(axis=1)
        points[known] = previous[known]
    zeros = np.zeros((tracks.num_tracks, 3))
    if surface is None or not np.any(ok):
        return _Plan(ok, np.zeros_like(ok), zeros, zeros)
    closest, normals, dist = surface.closest(np.nan_to_num(points))
    near = ok & (dist <= near_m)
    # Near the silhouette a feature is no fixed surface point: the outline slides over
    # the surface as the view changes, and held on the mesh such tracks pull every
    # camera towards the object. Tracks seen at a grazing angle from all of their
    # photos are left out.
    centres = _inv(cam_from_world)[tracks.photo, :3, 3]
    view = centres - closest[tracks.track]
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    # abs: a mesh's winding (hence its face normals) may point either way.
    cos = np.abs(np.einsum("ij,ij->i", view, normals[tracks.track]))
    max_cos = np.zeros(tracks.num_tracks)
    np.maximum.at(max_cos, tracks.track, cos)
    grazing = near & (max_cos < _MIN_VIEW_COS)
    return _Plan(ok & ~near, near & ~grazing, closest, normals)


def _on_mesh_points(
    tracks: Tracks,
    cam_from_world: np.ndarray,
    intrinsics: CameraIntrinsics,
    plan: _Plan,
    mesh_sigma_m: float,
    xy: np.ndarray | None = None,
) -> np.ndarray:
    """Points of the on-mesh tracks: the least-squares point of all their rays and of
    their tangent plane, (t, 3), NaN for the other tracks.

    Notes
    -----
    Each view contributes the two DLT rows divided by the point's depth (at the plane
    point) and scaled by fx, so that a row's residual is close to that view's
    reprojection error in pixels; the plane contributes ``n . (X - p0) / mesh_sigma_m``.
    Every view counts alike. (An earlier version cast one "reference" ray onto the mesh:
    that view's noise went straight into the point, and on the synthetic world the
    refinement stalled 0.2 degrees from the truth; this one reaches 0.008 degrees.)
    """
    use = plan.on_mesh[tracks.track]
    photo, track = tracks.photo[use], tracks.track[use]
    xy = normalised_coordinates(intrinsics, tracks.pixel[use]) if xy is None else xy[use]
    P = cam_from_world[photo, :3, :]  # (k, 3, 4)
    depth = np.einsum("ki,ki->k", P[:, 2, :3], plan.plane_points[track]) + P[:, 2, 3]
    scale = (intrinsics.fx / depth)[:, None]
    # Both rows of every view, the x rows first (the order the sums were taken in).
    rows = np.concatenate([(xy[:, a : a + 1] * P[:, 2] - P[:, a]) * scale for a in (0, 1)])
    A, b = rows[:, :3], -rows[:, 3]
    both = np.concatenate([track, track])
    M = _sum_outer_by(both, A[:, None, :], tracks.num_tracks)
    v = _sum_by(both, A * b[:, None], tracks.num_tracks)
    n, p0 = plan.plane_normals, plan.plane_points
    w2 = 1.0 / mesh_sigma_m**2
    M += w2 * n[:, :, None] * n[:, None, :]
    v += w2 * n * np.einsum("ij,ij->i", n, p0)[:, None]
    points = np.full((tracks.num_tracks, 3), np.nan)
    on = plan.on_mesh
    points[on] = np.linalg.solve(M[on], v[on][:, :, None])[:, :, 0]
    return points


def _track_points(
    tracks: Tracks,
    cam_from_world: np.ndarray,
    intrinsics: CameraIntrinsics,
    plan: _Plan,
    mesh_sigma_m: float,
    xy: np.ndarray | None = None,
) -> np.ndarray:
    """Track points for the given poses: free tracks triangulated, on-mesh tracks by
    :func:`_on_mesh_points` (the depth from the mesh, not from the small baselines
    between neighbouring photos).

    Returns
    -------
    (t, 3) float64, NaN for tracks that are neither
    """
    if xy is None:
        xy = normalised_coordinates(intrinsics, tracks.pixel)
    points, _ = triangulate(tracks, cam_from_world, intrinsics, xy=xy, with_angle=False)
    points[~plan.free] = np.nan
    if np.any(plan.on_mesh):
        on_mesh = _on_mesh_points(tracks, cam_from_world, intrinsics, plan, mesh_sigma_m, xy)
        points[plan.on_mesh] = on_mesh[plan.on_mesh]
    return points


def _plane_residuals(points: np.ndarray, plan: _Plan, mesh_sigma_m: float) -> np.ndarray:
    """(number of on-mesh tracks,) distances off the tangent planes in units of
    ``mesh_sigma_m`` (the pixel-equivalent cost of leaving the mesh)."""
    on = plan.on_mesh
    offset = points[on] - plan.plane_points[on]
    return np.einsum("ij,ij->i", plan.plane_normals[on], offset) / mesh_sigma_m


def refine_poses(
    tracks: Tracks,
    intrinsics: CameraIntrinsics,
    model: PoseModel,
    params0: np.ndarray,
    *,
    num_photos: int,
    surface: MeshSurface,
    options: RefineOptions = RefineOptions(),
    progress: Progress | None = None,
    uncertainty: bool = True,
    contours=None,
) -> RefineResult:
    """Refine the pose model against the tracks (and the mesh).

    Parameters
    ----------
    tracks : Tracks
    intrinsics : CameraIntrinsics
    model : PoseModel
    params0 : (p,)
        Start (from :meth:`PoseModel.initial`).
    num_photos : int
    surface : MeshSurface
        Track points near it are held on it (photos without a mesh:
        :func:`reconstruct._bundle.bundle_adjust`).
    uncertainty : bool
        Rig mode: compute :attr:`RefineResult.uncertainty` (26 more evaluations of the
        last round's residuals; off for a refinement whose result is refined again).
    contours : reconstruct._contours.Contours, optional
        Rig mode: the photos' outlines against the background; each round the mesh's
        contour points at the current poses join the residuals (their signed distances
        from the outlines).

    Notes
    -----
    Rig mode has few parameters, so the points are eliminated: every evaluation
    re-triangulates the tracks with the candidate poses, the object's points held on the
    mesh's tangent planes (fixed per round, re-linearised between rounds), and the
    reprojection error plus the distances off the planes is minimised over the 13
    parameters alone (variable projection). Free mode alternates: points from the
    current poses, then every pose against them (one block-diagonal least-squares
    problem for all photos), until the poses stop moving.
    """
    if surface is None:
        raise ReconstructError(
            "refine_poses: a mesh is needed (photos only: reconstruct._bundle.bundle_adjust)"
        )
    params = np.asarray(params0, float).copy()
    size = surface.size_m
    near = options.on_mesh_m or 0.01 * size
    sigma = options.mesh_sigma_m
    active = np.ones(len(tracks.photo), bool)
    history = []
    rounds = options.rounds if model.mode == "rig" else options.max_alternations
    previous = None  # last round's on-mesh points (track ids are kept by _subset)
    for round_ in range(rounds):
        sub = _subset(tracks, active)
        cfw0 = _inv(model.world_from_cams(params, num_photos))
        plan = _plan_round(sub, cfw0, intrinsics, surface, near, previous)
        use = plan.used_observations(sub)
        xy = normalised_coordinates(intrinsics, sub.pixel)  # fixed while the poses move
        outline = (np.zeros(0, np.int64), np.zeros((0, 3)))
        if contours is not None and model.mode == "rig":
            # Fixed for the round like the tangent planes: to first order a contour
            # point's image slides along the outline as the contour generator moves.
            outline = contours.points(_inv(cfw0), intrinsics, seed=round_)
        if model.mode == "rig":
            outline_residuals = None
            if len(outline[0]):

                def outline_residuals(cfw, outline=outline):
                    return contours.residuals(*outline, cfw, intrinsics)

            def residuals(p, sub=sub, plan=plan, use=use, xy=xy, contour=outline_residuals):
                cfw = _inv(model.world_from_cams(p, num_photos))
                pts = _track_points(sub, cfw, intrinsics, plan, sigma, xy)
                uv, _ = _project(intrinsics, cfw, sub.photo[use], pts[sub.track[use]])
                reprojection = np.nan_to_num(uv - sub.pixel[use], nan=10.0).ravel()
                blocks = [reprojection, _plane_residuals(pts, plan, sigma)]
                if contour is not None:
                    blocks.append(contour(cfw))
                return np.concatenate(blocks)

            fit = least_squares(
                residuals,
                params,
                loss="cauchy",
                f_scale=options.loss_scale_px,
                x_scale="jac",
                method="trf",
                diff_step=1e-6,
                max_nfev=50,
                # The placement's cost valley is shallow (the mesh pins it only through
                # its curvature): tolerances far below scipy's defaults.
                gtol=1e-12,
                xtol=1e-12,
                ftol=1e-12,
            )
            moved = np.max(np.abs(fit.x - params))
            params = fit.x
        else:
            pts = _track_points(sub, cfw0, intrinsics, plan, sigma, xy)
            use = use & np.isfinite(pts[sub.track]).all(axis=1)
            photo, pixel, X = sub.photo[use], sub.pixel[use], pts[sub.track[use]]
            problem = _Resection(intrinsics, num_photos, photo, pixel, X)
            fit = least_squares(
                problem.residuals,
                params,
                jac_sparsity=problem.sparsity(),
                loss="huber",
                f_scale=options.loss_scale_px,
                x_scale="jac",
                method="trf",
                tr_solver="lsmr",
                max_nfev=30,
            )
            moved = np.max(np.abs(fit.x - params))
            params = fit.x
        # Residuals at the new poses; drop outliers for the next round.
        cfw = _inv(model.world_from_cams(params, num_photos))
        pts = _track_points(sub, cfw, intrinsics, plan, sigma, xy)
        use = plan.used_observations(sub) & np.isfinite(pts[sub.track]).all(axis=1)
        uv, depth = _project(intrinsics, cfw, sub.photo[use], pts[sub.track[use]])
        err = np.full(len(sub.photo), np.inf)
        err[use] = np.where(depth > 0, np.linalg.norm(uv - sub.pixel[use], axis=1), np.inf)
        previous = np.where(plan.on_mesh[:, None], pts, np.nan)
        bad = err > options.outlier_px
        active[np.flatnonzero(active)[bad]] = False
        good = ~bad
        history.append(
            {
                "round": round_ + 1,
                "observations": int(good.sum()),
                "tracks_on_mesh": int(plan.on_mesh.sum()),
                "tracks_free": int(plan.free.sum()),
                "median_px": float(np.median(err[good])) if np.any(good) else float("nan"),
                "rms_px": float(np.sqrt(np.mean(err[good] ** 2))) if np.any(good) else float("nan"),
                "dropped": int(bad.sum()),
                "max_param_change": float(moved),
            }
        )
        if len(outline[0]):
            off = contours.residuals(*outline, cfw, intrinsics) * contours.options.sigma_px
            history[-1]["contour_points"] = len(off)
            history[-1]["contour_median_px"] = float(np.median(np.abs(off)))
        if progress is not None:
            progress(round_ + 1, rounds, f"round {round_ + 1}: rms {history[-1]['rms_px']:.3f} px")
        if round_ > 0 and moved < options.converged and not np.any(bad):
            break
    world_from_cams = model.world_from_cams(params, num_photos)
    photo = sub.photo[good]
    e = err[good]
    rms = np.full(num_photos, np.nan)
    inliers = np.bincount(photo, minlength=num_photos)
    sums = np.bincount(photo, weights=e**2, minlength=num_photos)
    rms[inliers > 0] = np.sqrt(sums[inliers > 0] / inliers[inliers > 0])
    status = []
    for i in range(num_photos):
        if inliers[i] < options.min_inliers:
            status.append(f"failed: {inliers[i]} inlier observations (need {options.min_inliers})")
        elif rms[i] > options.max_rms_px:
            status.append(f"failed: reprojection RMS {rms[i]:.2f} px (limit {options.max_rms_px})")
        else:
            status.append("ok")
    pinned = None
    if model.mode == "rig" and uncertainty:
        # The figures' tangent planes take their normals over a few edges: the merged
        # mesh's face normals carry its range noise, which pins a turn of a symmetric
        # object formally (on the turntable's torus 0.2 degrees about its axis, against
        # 5 on the true mesh).
        on = plan.on_mesh
        normals = np.array(plan.plane_normals)
        if on.any():
            normals[on] = surface.smooth_normals(
                plan.plane_points[on], SMOOTH_NORMAL_EDGES * surface.median_edge_m()
            )
        smooth = _Plan(plan.free, on, plan.plane_points, normals)
        contour = None
        if len(outline[0]):
            # The outlines likewise: only the surface's motion along its (smoothed)
            # normal moves them (on the turntable's torus the exact residuals pinned
            # the turn about its axis to 0.10 degrees).
            contour = contours.linearised(
                *outline,
                surface.smooth_normals(outline[1], SMOOTH_NORMAL_EDGES * surface.median_edge_m()),
                _inv(model.world_from_cams(params, num_photos)),
                intrinsics,
            )
        pinned = _pose_uncertainty(
            lambda q: residuals(q, plan=smooth, contour=contour),
            params,
            model,
            num_photos,
            options.loss_scale_px,
            point_dof=3 * int(np.count_nonzero(plan.free | plan.on_mesh)),
        )
    return RefineResult(
        world_from_cams, params, rms, inliers, status, pts, plan.on_mesh, history, pinned
    )


@dataclass(frozen=True)
class _Resection:
    """Every photo's pose against fixed points: block-diagonal least squares."""

    intrinsics: CameraIntrinsics
    n_photos: int
    photo: np.ndarray
    pixel: np.ndarray
    points: np.ndarray

    def residuals(self, x: np.ndarray) -> np.ndarray:
        p = x.reshape(self.n_photos, 6)
        wfc = _transform(p[:, :3], p[:, 3:])
        uv, _ = _project(self.intrinsics, _inv(wfc), self.photo, self.points)
        return (uv - self.pixel).ravel()

    def sparsity(self):
        from scipy.sparse import coo_matrix

        k = len(self.photo)
        rows = np.repeat(np.arange(2 * k), 6)
        cols = (6 * np.repeat(self.photo, 2)[:, None] + np.arange(6)).ravel()
        shape = (2 * k, 6 * self.n_photos)
        return coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=shape).tocsr()


def _subset(tracks: Tracks, keep: np.ndarray) -> Tracks:
    return Tracks(tracks.photo[keep], tracks.pixel[keep], tracks.track[keep], tracks.num_tracks)


# -- observations re-measured on the mesh ----------------------------------------------------


def _blurred(images: np.ndarray, sigma_px: float) -> np.ndarray:
    """A Gaussian blur of every photo, (n, h, w) float32."""
    import cv2

    return np.stack([cv2.GaussianBlur(image, (0, 0), sigma_px) for image in images])


def _bilinear_with_gradient(images: np.ndarray, index: np.ndarray, u: np.ndarray, v: np.ndarray):
    """Bilinear samples of ``images[index]`` at (u, v) and their u, v derivatives.

    images : (n, h, w) float32; index, u, v : same shape (...); outside is clamped.
    """
    _, h, w = images.shape
    u = np.clip(u, 0.0, w - 1.001)
    v = np.clip(v, 0.0, h - 1.001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    i00 = images[index, v0, u0]
    i01 = images[index, v0, u0 + 1]
    i10 = images[index, v0 + 1, u0]
    i11 = images[index, v0 + 1, u0 + 1]
    top = i00 + fu * (i01 - i00)
    bottom = i10 + fu * (i11 - i10)
    value = top + fv * (bottom - top)
    du = (1 - fv) * (i01 - i00) + fv * (i11 - i10)
    dv = bottom - top
    return value, du, dv


def remeasure_on_mesh(
    tracks: Tracks,
    images: np.ndarray,
    cam_from_world: np.ndarray,
    intrinsics: CameraIntrinsics,
    surface: MeshSurface,
    points: np.ndarray,
    on_mesh: np.ndarray,
    *,
    half_size: int = 8,
    iterations: int = 10,
    min_ncc: float = 0.8,
    max_shift_px: float = 2.0,
    blur_px: tuple[float, ...] = (1.2, 0.0),
    reference: str = "darkest",
) -> tuple[Tracks, dict]:
    """Re-measure the observations of on-mesh tracks by aligning patches warped
    through the mesh's tangent plane; each track's reference view (see ``reference``)
    keeps its keypoint.

    SIFT finds a texture blob where its image is centred, and the image of a blob on a
    curved surface is centred on different surface points from different views: on the
    simulated gantry, triangulated keypoints sit 0.2 mm inside the object even with the
    true poses (the keypoints lie 0.26 px inside the true projections on average,
    towards the object's interior in the image), and every camera ends 1.9 mm too far
    from the object. Here the surface points seen by a square of pixels around the
    reference keypoint (ray cast onto the mesh) are projected into every other view of
    the track, and a shift, gain and offset are fitted (Gauss-Newton) so that the two
    photos agree on them: the foreshortening is in the warp, not in the measurement.

    The fit runs coarse to fine (``blur_px``): first on photos blurred by a Gaussian of
    1.2 px, then on the photos themselves from where that ended. On the sharp photos
    alone the fit settles in a local minimum near wherever it starts (the photos'
    noise, and texture detail near the pixel pitch): on the simulated gantry with the
    true poses and an 11 x 11 patch, fits started 0.3 px either side of the true
    position ended 0.16 px apart on average, and started at the SIFT keypoints they
    kept two thirds of the keypoints' bias (0.14 of 0.26 px), which left every camera
    0.6 mm too far from the object. After the blurred fit they end 0.01 px apart; the
    sharp pass (the photos' own resolution, which a blur would spread differently on
    the surface in each view) only polishes. The 17 x 17 patch (``half_size`` 8) is
    less noisy than 11 x 11 at the simulated rig's 640 x 480 and noise (median error
    0.38 against 0.43 px in the unit test) and halves what is left of the bias (the
    cameras 0.12 mm too far instead of 0.25).

    Parameters
    ----------
    images : (n_photos, h, w) float32
        Grey photos (any linear scale).
    points, on_mesh : (t, 3), (t,) bool
        The tracks' current points and which are held on the mesh (from
        :func:`refine_poses`).
    blur_px : tuple of float
        Gaussian blur (standard deviation, pixels) of each pass of the fit, coarse to
        fine; 0 is the photos themselves.
    reference : {"darkest", "frontal"}
        Which observation of a track keeps its keypoint and lends the others its
        patch: the one whose patch around the keypoint is darkest on average, or the
        one that sees the surface most nearly head on.

    Returns
    -------
    tracks : Tracks
        The same observations, re-measured where the alignment held; observations
        whose alignment failed (correlation below ``min_ncc``, or a shift beyond
        ``max_shift_px`` from the keypoint) are dropped.
    stats : dict
        Counts and the median change, pixels.

    Notes
    -----
    The reference is the darkest view of the track because reflected light only adds
    to a surface point's radiance: with one exposure for all photos, the darkest view
    of a patch is the one with the least of the highlights in it. A highlight moves
    over a glossy surface as the camera moves, and features near it move with it; the
    alignment follows the reference's appearance, so a highlight in the reference pulls
    the track's other observations the same way. On the simulated gantry (specular
    0.6, lights fixed to the object) that turned the whole camera set against the true
    mesh about one object-fixed axis in every world: with the most frontal view as the
    reference 0.069 and 0.057 degrees (seeds 13 and 12), with the darkest 0.042 and
    0.034; on the same world with a diffuse paint 0.014 and 0.013 (seed 13), so
    the choice costs nothing where there are no highlights.
    """
    world_from_cam = _inv(cam_from_world)
    # The last pass is on the photos themselves: blurring each photo in its own image
    # space is a different blur on the surface in each view, the very bias this removes
    # (fitting on photos blurred by 1 px alone raised the unit test's error from 0.09 to
    # 0.13 px). The blurred pass before it only finds the right basin.
    if not blur_px:
        raise ValueError("remeasure_on_mesh: blur_px needs at least one pass")
    if reference not in ("darkest", "frontal"):
        raise ValueError(
            f"remeasure_on_mesh: reference: expected 'darkest' or 'frontal', found {reference!r}"
        )
    use = on_mesh & np.isfinite(points).all(axis=1)
    closest, normals, _ = surface.closest(np.nan_to_num(points))
    obs = np.flatnonzero(use[tracks.track])
    track = tracks.track[obs]
    photo = tracks.photo[obs]
    g = np.arange(-half_size, half_size + 1, dtype=np.float64)
    a, b = [x.ravel() for x in np.meshgrid(g, g)]
    # Reference per track: its darkest observation (see Notes) or its most frontal.
    if reference == "darkest":
        around = tracks.pixel[obs][:, None, :] + np.stack([a, b], 1)[None]  # (k, s, 2)
        index = np.broadcast_to(photo[:, None], around.shape[:2])
        brightness, _, _ = _bilinear_with_gradient(images, index, around[..., 0], around[..., 1])
        order = np.lexsort((brightness.mean(axis=1), track))
    else:
        rays = np.einsum(
            "kij,kj->ki", world_from_cam[photo, :3, :3], intrinsics.pixel_rays(tracks.pixel[obs])
        )
        cos = np.abs(np.einsum("ij,ij->i", rays, normals[track]))
        order = np.lexsort((-cos, track))
    first = np.ones(len(order), bool)
    first[1:] = track[order][1:] != track[order][:-1]
    reference_of = np.full(tracks.num_tracks, -1, np.int64)
    reference_of[track[order][first]] = obs[order][first]
    ref_obs = reference_of[track]
    is_ref = ref_obs == obs
    others = np.flatnonzero(~is_ref)
    # A square of pixels around the reference keypoint, cast onto the mesh: the surface
    # points the reference photo sees there (not a tangent plane: its curvature would
    # bias the warp the same way, a little).
    r_photo = tracks.photo[ref_obs[others]]
    ref_uv = tracks.pixel[ref_obs[others]][:, None, :] + np.stack([a, b], 1)[None]  # (k, s, 2)
    k, s_ = ref_uv.shape[:2]
    r_rays = np.einsum(
        "kij,ksj->ksi",
        world_from_cam[r_photo, :3, :3],
        intrinsics.pixel_rays(ref_uv.reshape(-1, 2)).reshape(k, s_, 3),
    )
    r_origin = np.broadcast_to(world_from_cam[r_photo, None, :3, 3], r_rays.shape)
    t_hit = surface.cast(r_origin.reshape(-1, 3), r_rays.reshape(-1, 3)).reshape(k, s_)
    patch = r_origin + np.nan_to_num(t_hit, posinf=0.0)[..., None] * r_rays  # (k, s, 3)
    whole = np.isfinite(t_hit).all(axis=1)
    anchor = patch[:, (len(a) - 1) // 2]  # the keypoint's own surface point

    def project(photos, world_points):
        cam = np.einsum("kij,ksj->ksi", cam_from_world[photos, :3, :3], world_points)
        cam += cam_from_world[photos, None, :3, 3]
        return intrinsics.project(cam)

    ref_idx = np.broadcast_to(r_photo[:, None], ref_uv.shape[:2])
    o_photo = photo[others]
    pred = project(o_photo, patch)  # (k, s, 2)
    centre = project(o_photo, anchor[:, None, :])[:, 0]
    shift = tracks.pixel[obs[others]] - centre  # start where the keypoint is
    start = shift.copy()
    gain = np.ones(len(others))
    offset = np.zeros(len(others))
    idx = np.broadcast_to(o_photo[:, None], pred.shape[:2])
    for sigma in blur_px:
        level = images if sigma <= 0 else _blurred(images, sigma)
        ref_val, _, _ = _bilinear_with_gradient(level, ref_idx, ref_uv[..., 0], ref_uv[..., 1])
        for _ in range(iterations):
            uv = pred + shift[:, None, :]
            val, du, dv = _bilinear_with_gradient(level, idx, uv[..., 0], uv[..., 1])
            r = val - (gain[:, None] * ref_val + offset[:, None])
            J = np.stack([du, dv, -ref_val, -np.ones_like(ref_val)], axis=2)  # (k, s, 4)
            H = np.einsum("ksi,ksj->kij", J, J) + 1e-9 * np.eye(4)
            delta = -np.linalg.solve(H, np.einsum("ksi,ks->ki", J, r)[:, :, None])[:, :, 0]
            shift += delta[:, :2]
            gain += delta[:, 2]
            offset += delta[:, 3]
    uv = pred + shift[:, None, :]  # the correlation on the last pass's photos
    val, _, _ = _bilinear_with_gradient(level, idx, uv[..., 0], uv[..., 1])
    x = val - val.mean(axis=1, keepdims=True)
    y = ref_val - ref_val.mean(axis=1, keepdims=True)
    ncc = np.sum(x * y, axis=1) / np.maximum(
        np.sqrt(np.sum(x * x, axis=1) * np.sum(y * y, axis=1)), 1e-12
    )
    moved = np.linalg.norm(shift - start, axis=1)
    good = whole & np.isfinite(moved) & (ncc >= min_ncc) & (moved <= max_shift_px)
    pixel = tracks.pixel.copy()
    pixel[obs[others[good]]] = centre[good] + shift[good]
    keep = np.ones(len(pixel), bool)
    keep[obs[others[~good]]] = False
    stats = {
        "remeasured": int(good.sum()),
        "dropped": int((~good).sum()),
        "references": int(is_ref.sum()),
        "median_change_px": float(np.median(moved[good])) if np.any(good) else float("nan"),
    }
    refined = Tracks(tracks.photo, pixel, tracks.track, tracks.num_tracks)
    return _subset(refined, keep), stats


# -- the platform's top, for the observations of the tracks on it ----------------------------


def platform_tracks(
    points: np.ndarray,
    free: np.ndarray,
    world_from_rig: np.ndarray,
    *,
    band_m: float = 0.005,
    tolerance_m: float = 0.001,
    min_tracks: int = 50,
) -> tuple[MeshSurface, np.ndarray] | None:
    """The platform's top as a plane, and the free tracks that lie on it (rig mode).

    The rig frame's origin is on the platform's top and its z axis is the azimuth
    axis, so the platform's points (the checkerboard's corners on the simulated rigs)
    lie near rig z = 0. A plane is fitted to the free track points within ``band_m`` of
    it (three rounds, each keeping those within ``tolerance_m`` of the last fit: the
    nominal centre height may be a little off), and returned as a square of two
    triangles for :func:`remeasure_on_mesh`: the platform's observations are then
    re-measured through its plane, as the object's are through the mesh. Their points
    stay free in the refinement (the platform is no part of the scanned mesh).

    Parameters
    ----------
    points : (t, 3)
        Track points, world frame (NaN: unused).
    free : (t,) bool
        Tracks not held on the mesh.
    world_from_rig : (4, 4)

    Returns
    -------
    (plane, on_plane) or None
        The plane as a :class:`MeshSurface` (world frame) and a (t,) mask of the tracks
        on it; None when fewer than ``min_tracks`` tracks are.
    """
    rig_from_world = _inv(world_from_rig)
    finite = free & np.isfinite(points).all(axis=1)
    rig = np.full_like(points, np.nan)
    rig[finite] = points[finite] @ rig_from_world[:3, :3].T + rig_from_world[:3, 3]
    on = finite.copy()
    on[finite] = np.abs(rig[finite, 2]) < band_m
    if on.sum() < min_tracks:
        return None
    centre, normal = np.zeros(3), np.array([0.0, 0.0, 1.0])
    for _ in range(3):
        centre = rig[on].mean(axis=0)
        _, _, vt = np.linalg.svd(rig[on] - centre, full_matrices=False)
        normal = vt[2] if vt[2, 2] > 0 else -vt[2]
        on = finite.copy()
        on[finite] = np.abs((rig[finite] - centre) @ normal) < tolerance_m
        if on.sum() < min_tracks:
            return None
    # A square around the platform's points, four times their extent.
    half = 2.0 * float(np.max(np.linalg.norm(rig[on, :2] - centre[:2], axis=1)))
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    corners = centre + half * np.array([-u - v, u - v, u + v, -u + v])
    corners = corners @ world_from_rig[:3, :3].T + world_from_rig[:3, 3]
    return MeshSurface(corners, np.array([[0, 1, 2], [0, 2, 3]])), on
