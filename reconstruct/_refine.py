"""Photo-to-mesh pose refinement, a bundle adjustment (:func:`refine_poses`).

Reprojection residuals (Huber) of every observation, and for tracks on the object a
point-to-plane residual that keeps their 3D point on the mesh (the plane is the mesh's
tangent plane at the closest point, renewed each outer round). Points off the mesh (the
platform) stay free and still constrain the poses. The parameters are those of
:class:`reconstruct._poses.PoseModel` (in ``rig`` mode the placement and the kinematic
errors, in ``free`` mode every pose), started from the coarse placement
(:func:`reconstruct._poses.coarse_placement`). With no mesh (``photos-only``): a joint
bundle adjustment of every pose and point against weak priors on every pose
(``_bundle.py``). With a mesh, the observations are then re-measured on it
(``_remeasure.py``) and the refinement runs again.

Photos whose inliers are too few or whose reprojection RMS is too large are reported as
failed and left out downstream.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from rigs import CameraIntrinsics

from ._errors import ReconstructError
from ._features import Tracks
from ._poses import SMOOTH_NORMAL_EDGES, PoseModel, PoseUncertainty, _pose_uncertainty
from ._tracks import (
    MeshSurface,
    _inv,
    _sum_by,
    _sum_outer_by,
    _transform,
    normalised_coordinates,
    triangulate,
)

__all__ = ["RefineOptions", "RefineResult", "refine_poses"]

Progress = Callable[[int, int, str], None]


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
