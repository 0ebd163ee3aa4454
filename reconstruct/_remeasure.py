"""Observations re-measured on the mesh at the refined poses, for a second refinement.

With a mesh, the object's observations are re-measured by aligning patches warped through
the mesh at the refined poses (:func:`remeasure_on_mesh`, coarse to fine): a SIFT keypoint
is centred on different surface points from different views of a curved surface, a bias
that the warp through the mesh removes. In rig mode the platform's observations are
re-measured through its plane (:func:`platform_tracks`). The refinement
(:func:`reconstruct._refine.refine_poses`) then runs again.
"""

from __future__ import annotations

import numpy as np

from rigs import CameraIntrinsics

from ._features import Tracks
from ._refine import _subset
from ._tracks import MeshSurface, _inv

__all__ = ["platform_tracks", "remeasure_on_mesh"]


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
        "median_change_px": float(np.median(moved[good])) if np.any(good) else None,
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
