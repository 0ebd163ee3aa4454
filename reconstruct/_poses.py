"""Where the photos' cameras are: the pose model, the coarse placement, the uncertainty.

Photos carry ``rig_from_cam_prior`` from the rig's nominal kinematics; the object's
placement ``world_from_rig`` is unknown and the kinematics are slightly off.

- :class:`PoseModel`: how the poses follow from the parameters the refinement
  (``_refine.py``) fits. In ``rig`` mode the placement and the kinematic errors
  (elevation offset, hand-eye 6-DoF: the arm length is exactly the hand-eye's z, the
  azimuth offset the placement's yaw and the centre height its z, so those stay nominal;
  the elevation offset turns the camera about the elevation axis, a fixed rigid motion in
  the arm's frame that the hand-eye's 6 degrees of freedom absorb exactly, so the 13
  parameters have a one-dimensional null space that the poses do not see; fitted to the
  simulated gantry's true poses they reproduce every pose to 1e-15, seeded arm length
  error included); in ``free`` mode every pose.
- Coarse placement (:func:`coarse_placement`): the tracks are triangulated with the prior
  poses (rig frame), the points above the platform are aligned to the mesh by ICP from a
  ring of yaw angles about the rig's vertical axis (the object may stand at any yaw), the
  best-fitting start wins; :class:`OutlineCheck` drops starts that put the mesh onto the
  photos' background.
- Rig mode reports how well the observations pin the poses (:class:`PoseUncertainty`):
  each photo's formal rotation and centre standard deviations and the principal axes of
  the whole camera set's turn against the mesh, so that a turn the object's shape and
  texture cannot fix (a symmetric object, too few features) is named, not hidden.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rigs import CameraIntrinsics, RigKinematics

from ._tracks import MeshSurface, _inv, _rotvec, _transform

__all__ = ["OutlineCheck", "PoseModel", "PoseUncertainty", "coarse_placement"]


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


# -- how well the observations pin the poses (rig mode) --------------------------------------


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
