"""Photo-to-mesh poses (Wood et al. Sec. 3, automated): the geometry the steps share.

The cameras stage (:func:`reconstruct._stages.run_cameras`) places the photos against the
mesh in steps, a module each: feature tracks (``_features.py``); the pose model, the
coarse placement and the poses' uncertainty (``_poses.py``); the bundle adjustment
(``_refine.py``); the observations re-measured on the mesh (``_remeasure.py``). This
module holds what they all use:

- the photo pairs worth matching: SIFT keypoints are matched between neighbouring photos
  (by their prior viewing directions, :func:`neighbour_pairs`), verified by RANSAC, and
  joined into tracks (``_features.py``);
- the tracks' linear triangulation (:func:`triangulate`) and the rigid-transform and
  summation helpers;
- :class:`MeshSurface`, the mesh to keep points on (closest points, normals, ray casts).
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rigs import CameraIntrinsics

from ._features import Tracks

__all__ = ["MeshSurface", "neighbour_pairs", "triangulate"]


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
