"""Occluding contours: where the mesh's outline should meet the photos' background.

A texture-poor or symmetric object leaves its placement weakly pinned by features (the
turntable's marble torus: its tilt to 0.2-0.3 degrees even at the true poses). Where the
object is seen against a dark background, its outline is a second kind of observation:
the mesh's contour generator (the surface points whose normal is perpendicular to the
view ray) must project onto the photo's foreground boundary. This module holds the two
pure pieces: the photos' signed distances to that boundary, and each photo's contour
points for the current poses. :func:`reconstruct._refine.refine_poses` adds their
residuals to the rig-mode refinement.

Frames: ``world`` is the mesh's frame; pixels have their centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import CameraIntrinsics, unique_edges

from ._mesh import vertex_normals


@dataclass(frozen=True)
class ContourOptions:
    """Settings of the contour residuals.

    Attributes
    ----------
    background_level : int
        Grey level (0-255) at or below which a pixel is background (the simulated rig's
        background is exactly 0; a real black backdrop needs a few levels).
    sigma_px : float
        Distance between the projected contour and the photo's outline that costs as
        much as one pixel of reprojection error. Three: an outline's error is shared by
        its neighbouring points (on the gantry's glossy blob the half-coverage outline
        sits 0.1-0.2 px off the true one, differently per photo), so a point counts for
        less than a feature. On the turntable's torus, 1 px gave 0.028 degrees but
        pinned the turn about its axis formally (0.046 degrees); 3 px gives 0.043 and
        reports that turn as weakly pinned.
    per_photo : int
        Contour points kept per photo and round (an even random subset).
    side_px : float
        A contour point counts only where the photo is background this far outside it
        and foreground this far inside (the object's outline against the background,
        not against the platform or the object itself).
    min_background : float
        The residuals are used only when at least this fraction of the photos' pixels is
        background (a photo set against a lit backdrop has no such outline).
    normal_smoothing : int
        Umbrella steps over the mesh's vertex normals (:func:`smoothed_normals`).
    """

    background_level: int = 0
    sigma_px: float = 3.0
    per_photo: int = 200
    side_px: float = 3.0
    min_background: float = 0.05
    normal_smoothing: int = 8


def background_fraction(grey: np.ndarray, level: int) -> float:
    """Fraction of the pixels of ``grey`` (n, h, w) at or below ``level``."""
    return float(np.mean(np.asarray(grey) <= level))


def _linear(grey: np.ndarray) -> np.ndarray:
    """sRGB-encoded grey levels (0-255) to linear intensity in [0, 1], float32."""
    c = np.asarray(grey, np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def half_coverage_mask(image: np.ndarray, level: int = 0) -> np.ndarray:
    """Foreground pixels, (h, w) bool: those the object covers at least half of.

    Any pixel brighter than ``level`` sees the object; at the outline, one that sees it
    only in part is dimmed in proportion (the camera averages linear radiance). Its
    coverage is its linear intensity over the mean of the foreground pixels at least
    2 pixels inside (7 x 7 window), both above the background's. Counting every lit pixel
    as foreground would put the outline a third of a pixel outside the true one on the
    simulated rig (four jittered rays per pixel), which moves the cameras a millimetre
    towards the object; half coverage puts it where it is on average.

    Parameters
    ----------
    image : (h, w) grey levels 0-255, sRGB-encoded
    level : int
        Grey level at or below which a pixel is background.
    """
    import cv2

    lit = np.asarray(image) > level
    inside = cv2.distanceTransform(lit.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    linear = _linear(image)
    background = float(np.median(linear[~lit])) if np.any(~lit) else 0.0
    # The reference: a 7 x 7 mean over pixels 2.5 or more inside. (Nearer rings of 1-2.5
    # pixels, 3 x 3 or 5 x 5, were no better: on the glossy blob every variant sat 0.1-0.2
    # pixels off the true outline in some photo.)
    deep = (inside >= 2.5).astype(np.float32)
    total = cv2.boxFilter(deep * (linear - background), -1, (7, 7), normalize=False)
    count = cv2.boxFilter(deep, -1, (7, 7), normalize=False)
    reference = np.where(count > 0, total / np.maximum(count, 1.0), np.inf)
    coverage = (linear - background) / np.maximum(reference, 1e-6)
    rim = lit & (inside < 2.5) & np.isfinite(reference)
    return lit & ~(rim & (coverage < 0.5))


def outline_distances(grey: np.ndarray, level: int = 0, blur_px: float = 1.0) -> np.ndarray:
    """Signed distances (pixels) to each photo's foreground outline, (n, h, w) float32.

    Positive on the background, negative on the foreground (:func:`half_coverage_mask`);
    the outline lies half-way between a background and a foreground pixel centre. A
    slight blur makes the field smooth for finite differences without moving its zero.

    Parameters
    ----------
    grey : (n, h, w) array, grey levels 0-255
    level : int
        Grey level at or below which a pixel is background.
    blur_px : float
        Gaussian sigma; 0 for none.
    """
    import cv2

    out = np.empty(np.shape(grey), np.float32)
    for k, image in enumerate(grey):
        foreground = half_coverage_mask(image, level).astype(np.uint8)
        outside = cv2.distanceTransform(1 - foreground, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        inside = cv2.distanceTransform(foreground, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        field = np.where(foreground > 0, 0.5 - inside, outside - 0.5).astype(np.float32)
        if blur_px > 0:
            field = cv2.GaussianBlur(field, (0, 0), blur_px)
        out[k] = field
    return out


def smoothed_normals(normals: np.ndarray, edges: np.ndarray, iterations: int) -> np.ndarray:
    """Vertex normals (v, 3) averaged with their neighbours' ``iterations`` times
    (umbrella steps over ``edges`` (e, 2)), unit length.

    A scanned mesh's normals tilt at random by its noise; a contour point found with
    them sits off the true contour generator, and there a turn that slides the surface
    along itself (a torus about its axis) moves its image across the outline, feigning
    constraint. A few steps average that tilt over a few edges.
    """
    from scipy.sparse import coo_matrix, identity

    v = len(normals)
    a, b = edges[:, 0], edges[:, 1]
    ones = np.ones(len(edges))
    adjacency = coo_matrix((np.r_[ones, ones], (np.r_[a, b], np.r_[b, a])), shape=(v, v))
    step = (adjacency + identity(v)).tocsr()
    out = np.asarray(normals, np.float64)
    for _ in range(iterations):
        out = step @ out
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    return out


def _sample(field: np.ndarray, index: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field[index]`` at ``uv`` (k, 2); +inf outside the photo."""
    from ._remeasure import _bilinear_with_gradient

    _, h, w = field.shape
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u <= w - 1.001) & (v >= 0) & (v <= h - 1.001)
    value, _, _ = _bilinear_with_gradient(field, index, np.nan_to_num(u), np.nan_to_num(v))
    return np.where(inside, value, np.inf)


def contour_points(
    vertices: np.ndarray,
    normals: np.ndarray,
    edges: np.ndarray,
    world_from_cams: np.ndarray,
    intrinsics: CameraIntrinsics,
    distances: np.ndarray,
    options: ContourOptions = ContourOptions(),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Each photo's contour points that meet its outline against the background.

    The contour generator is found on the mesh's edges, where the vertex normals turn
    from facing the camera to facing away (linear interpolation of ``n . (x - c)``). A
    point is kept where the photo, at the current pose, is background ``side_px``
    outside it and foreground as far inside, so that the outline it should meet is the
    object's against the background (not against the platform, and not an inner
    contour).

    Parameters
    ----------
    vertices, normals : (v, 3) float64, world frame (normals unit, either winding)
    edges : (e, 2) int64
    world_from_cams : (n, 4, 4)
    intrinsics : CameraIntrinsics
    distances : (n, h, w) float32
        :func:`outline_distances`.

    Returns
    -------
    photo : (k,) int64
    points : (k, 3) float64, world frame
    """
    rng = np.random.default_rng(seed)
    photos, points = [], []
    a, b = edges[:, 0], edges[:, 1]
    for i, world_from_cam in enumerate(world_from_cams):
        centre = world_from_cam[:3, 3]
        s = np.einsum("ij,ij->i", normals, vertices - centre)
        crossing = np.flatnonzero(s[a] * s[b] < 0)
        if len(crossing) == 0:
            continue
        # Check a few times more candidates than are kept: most are inner contours.
        take = rng.permutation(crossing)[: 8 * options.per_photo]
        ea, eb = a[take], b[take]
        t = (s[ea] / (s[ea] - s[eb]))[:, None]
        p = vertices[ea] + t * (vertices[eb] - vertices[ea])
        n = normals[ea] + t * (normals[eb] - normals[ea])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        cam_from_world = np.linalg.inv(world_from_cam)
        R, T = cam_from_world[:3, :3], cam_from_world[:3, 3]
        cam = p @ R.T + T
        ahead = cam[:, 2] > 0
        uv = intrinsics.project(cam)
        # The outline's normal in the image: where a step along the surface normal goes.
        step = 1e-3 * np.linalg.norm(cam, axis=1, keepdims=True)
        direction = intrinsics.project(cam + step * (n @ R.T)) - uv
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        index = np.full(len(p), i)
        r = options.side_px
        out_plus = _sample(distances, index, uv + r * direction)
        out_minus = _sample(distances, index, uv - r * direction)
        # The normal's sign is the winding's: either side may be the background.
        keep = (
            ahead
            & np.isfinite(out_plus + out_minus)
            & (np.maximum(out_plus, out_minus) > 0.5 * r)
            & (np.minimum(out_plus, out_minus) < -0.5 * r)
        )
        kept = np.flatnonzero(keep)[: options.per_photo]
        photos.append(np.full(len(kept), i, np.int64))
        points.append(p[kept])
    if not photos:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(photos), np.concatenate(points)


def contour_residuals(
    photo: np.ndarray,
    points: np.ndarray,
    cam_from_world: np.ndarray,
    intrinsics: CameraIntrinsics,
    distances: np.ndarray,
    sigma_px: float,
) -> np.ndarray:
    """Signed distances (in units of ``sigma_px``) of the projected contour points from
    their photos' outlines, (k,); points that leave a photo cost 10 sigma.

    Parameters
    ----------
    photo : (k,) int64
    points : (k, 3) world frame
    cam_from_world : (n, 4, 4)
    """
    cam = (
        np.einsum("kij,kj->ki", cam_from_world[photo, :3, :3], points)
        + cam_from_world[photo, :3, 3]
    )
    uv = intrinsics.project(cam)
    d = _sample(distances, photo, uv)
    return np.where(np.isfinite(d) & (cam[:, 2] > 0), d / sigma_px, 10.0)


@dataclass(frozen=True)
class Contours:
    """What the refinement needs for contour residuals: the photos' outline distances
    and the mesh's vertices, vertex normals and edges.

    Attributes
    ----------
    distances : (n, h, w) float32
    vertices, normals : (v, 3) float64
    edges : (e, 2) int64
    options : ContourOptions
    """

    distances: np.ndarray
    vertices: np.ndarray
    normals: np.ndarray
    edges: np.ndarray
    options: ContourOptions

    @classmethod
    def build(
        cls,
        grey: np.ndarray,
        vertices: np.ndarray,
        faces: np.ndarray,
        options: ContourOptions = ContourOptions(),
    ) -> Contours:
        """From the photos ``grey`` (n, h, w) and a mesh (vertices (v, 3), faces (f, 3))."""
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        edges = unique_edges(faces)[0]
        normals = smoothed_normals(vertex_normals(vertices, faces), edges, options.normal_smoothing)
        return cls(
            outline_distances(grey, options.background_level), vertices, normals, edges, options
        )

    def points(self, world_from_cams: np.ndarray, intrinsics, seed: int = 0):
        """:func:`contour_points` for these poses: photo (k,), points (k, 3)."""
        return contour_points(
            self.vertices,
            self.normals,
            self.edges,
            world_from_cams,
            intrinsics,
            self.distances,
            self.options,
            seed=seed,
        )

    def residuals(self, photo, points, cam_from_world, intrinsics) -> np.ndarray:
        """:func:`contour_residuals` for these points and poses, (k,)."""
        return contour_residuals(
            photo, points, cam_from_world, intrinsics, self.distances, self.options.sigma_px
        )

    def linearised(self, photo, points, normals, cam_from_world0, intrinsics):
        """The contour residuals to first order about ``cam_from_world0``, counting only
        the surface's motion along its normal: ``cam_from_world (n, 4, 4) -> (k,)``.

        For the formal standard deviations. A turn that slides the surface along
        itself (a torus about its axis) moves no outline; the exact residuals see it
        anyway, because a scanned mesh's contour points sit off the true contour
        generator by its noise. With ``normals`` (k, 3) smoothed over a few edges, such
        a turn has no first-order effect here. The residuals at the start are kept
        (they set the robust weights and the noise); the sign of the linear term
        (the normals' winding) does not matter to the figures.
        """
        r0 = self.residuals(photo, points, cam_from_world0, intrinsics)
        R0, T0 = cam_from_world0[photo, :3, :3], cam_from_world0[photo, :3, 3]
        cam0 = np.einsum("kij,kj->ki", R0, points) + T0
        normal_cam = np.einsum("kij,kj->ki", R0, normals)
        scale = intrinsics.fx / np.maximum(cam0[:, 2], 1e-9) / self.options.sigma_px

        def residuals(cam_from_world):
            cam = (
                np.einsum("kij,kj->ki", cam_from_world[photo, :3, :3], points)
                + cam_from_world[photo, :3, 3]
            )
            return r0 + scale * np.einsum("ki,ki->k", normal_cam, cam - cam0)

        return residuals
