"""Epipolar tangency of outlines: poses pinned by the photos' silhouettes, without a hull.

For two photos i and j of an object, the planes through the two camera centres (the
baseline) that touch the object are the same planes seen from either camera: in photo i
they are the two lines from the epipole tangent to the object's outline, in photo j the
two lines from its epipole, and the fundamental matrix maps the one onto the other (the
frontier points; Wong & Cipolla, "Structure and motion from silhouettes", ICCV 2001;
Sinha, Pollefeys & McMillan, CVPR 2004; Furukawa, Sethi, Ponce & Kriegman, PAMI 2006).
With wrong relative poses the mapped line misses the outline or cuts it; the gap in
pixels is the residual. Only the *outermost* tangents are used: those of the outline's
convex hull, which are found robustly (no inner contour, no shadow inside the object
matters) and which exist for every pair whose baseline does not pierce the object.

Unlike the outline of a carved hull (silhouette coherence), the residual needs no
geometry: at 1 degree priors the hull carved from the other views is over-carved by
tens of pixels, which pins nothing.

A tangent is skipped where the outline is clipped by the frame (the tangent point on or
near the border, or a clipped stretch of the outline near the tangent line: the unseen
part of the object may cross it; a clipped photo keeps the tangents on its open side),
and pairs whose epipole lies near the outline (the tangents' direction is then
ill-conditioned) give none.

Furukawa et al. make each frontier point a 3D unknown observed in both photos; here the
residual is the gap itself, a function of the two poses only, which to first order is
the same constraint without the extra unknowns (the tangent points slide along the
outlines as the poses move, but the gap is stationary in that slide). The residuals
join :func:`reconstruct._bundle.bundle_adjust` through :class:`TangencyTerm`. At the
published dinoSparseRing calibration they are 0.42 px (median) and a quarter-degree
turn of one camera about an image axis raises its RMS to 5 to 13 px; what one outline
cannot tell apart is a turn from a sideways shift, which only the object's depth does.

Frames: ``world_from_cam`` (4, 4) as everywhere; rotations updated on the right, in the
camera's frame (``R exp(dw)``), centres directly, as in :mod:`reconstruct._bundle`.
Pixels are ideal (undistorted) pinhole pixels, centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import CameraIntrinsics

__all__ = [
    "Outline",
    "TangencyOptions",
    "TangencyTerm",
    "Tangents",
    "find_tangents",
    "outlines_from_photos",
    "tangency_jacobian",
    "tangency_residuals",
]


@dataclass(frozen=True)
class TangencyOptions:
    """Settings of the tangency residuals.

    Attributes
    ----------
    level : float
        Grey level (0-255) of the outline: the iso-line of the photo at this level
        (Middlebury's dinosaur: 0.19 of full scale, 48).
    sigma_px : float
        Gap between a mapped tangent line and the outline that costs as much as one
        pixel of reprojection error. Half a pixel: on dinoSparseRing the gaps fit to
        0.12 px RMS at the solution (the features to 0.45 px against their 1 px); at
        1 px the outline-pinned photos were pinned formally to 0.22-0.63 degrees and two
        fewer were solved. Each frontier point is measured in both photos (two
        residuals), which this counts as independent.
    border_px : float
        A tangent point closer than this to the frame is clipped.
    clip_margin_px : float
        A tangent line passing closer than this to a clipped stretch of the outline is
        not used (the unseen part of the object may cross it).
    min_epipole_distance : float
        Pairs whose epipole lies closer to the outline's hull than this multiple of the
        hull's radius give no residuals.
    """

    level: float = 48.0
    sigma_px: float = 0.5
    border_px: float = 2.0
    clip_margin_px: float = 30.0
    min_epipole_distance: float = 0.5


@dataclass(frozen=True)
class Outline:
    """One photo's outline as its convex hull, in ideal pixels.

    Attributes
    ----------
    hull : (m, 2) float64
        Vertices of the convex hull of the outline (ideal pixels, counter-clockwise).
    clipped : (m,) bool
        Vertices on or near the frame (the object continues beyond it).
    """

    hull: np.ndarray
    clipped: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        """(2,) the mean of the hull's vertices."""
        return self.hull.mean(axis=0)

    @property
    def radius(self) -> float:
        """The largest distance (pixels) of a vertex from :attr:`centre`."""
        return float(np.max(np.linalg.norm(self.hull - self.centre, axis=1)))


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected region of ``mask`` (h, w) bool."""
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), 8)
    if count <= 1:
        return np.zeros_like(mask, bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def outline_of_photo(
    grey: np.ndarray, intrinsics: CameraIntrinsics, options: TangencyOptions = TangencyOptions()
) -> Outline | None:
    """The convex hull of the object's outline in one photo (grey (h, w), 0-255), or None
    when nothing is brighter than the level.

    The object is the largest connected region brighter than ``level`` (specks of the
    backdrop that pass the level are other, small regions); its outline is the
    sub-pixel iso-line of the photo at ``level`` around it (marching squares), so that
    no shadow inside the object matters, only the outline's outermost points. The hull
    is taken in the photo's pixels, then undistorted (nearly convex still for the
    distortion of real lenses).
    """
    import cv2
    from scipy.spatial import ConvexHull
    from skimage.measure import find_contours

    grey = np.asarray(grey, np.float32)
    h, w = grey.shape
    region = _largest_component(grey > options.level)
    if region.sum() < 10:
        return None
    near = cv2.dilate(region.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    field = np.where(near, grey, 0.0)
    # Padded with the backdrop so that a clipped object's outline closes along the frame.
    padded = np.pad(field, 1)
    points = np.concatenate(find_contours(padded, options.level)) - 1.0  # (row, col)
    uv = points[:, ::-1]
    uv[:, 0] = np.clip(uv[:, 0], 0, w - 1)
    uv[:, 1] = np.clip(uv[:, 1], 0, h - 1)
    hull = uv[ConvexHull(uv).vertices]
    b = options.border_px
    clipped = (
        (hull[:, 0] < b) | (hull[:, 0] > w - 1 - b) | (hull[:, 1] < b) | (hull[:, 1] > h - 1 - b)
    )
    # Ideal pixels (vertices on the frame stay where they are: they are not used).
    rays = intrinsics.pixel_rays(hull)
    ideal = np.stack(
        [
            intrinsics.fx * rays[:, 0] / rays[:, 2] + intrinsics.cx,
            intrinsics.fy * rays[:, 1] / rays[:, 2] + intrinsics.cy,
        ],
        axis=1,
    )
    return Outline(ideal, clipped)


def outlines_from_photos(grey, intrinsics, options: TangencyOptions = TangencyOptions()):
    """:func:`outline_of_photo` for each photo of ``grey`` (n, h, w): list of n."""
    return [outline_of_photo(g, intrinsics, options) for g in grey]


def _K(intrinsics) -> np.ndarray:
    """The pinhole camera matrix (3, 3) (ideal pixels: no distortion)."""
    return np.array(
        [[intrinsics.fx, 0, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1.0]]
    )


def fundamental(K: np.ndarray, Ri, Ci, Rj, Cj) -> np.ndarray:
    """``F`` (..., 3, 3) with ``x_j^T F x_i = 0``: the line in photo j of pixel x_i is
    ``F x_i``. ``R`` (..., 3, 3) world_from_cam rotations, ``C`` (..., 3) centres."""
    from ._bundle import _skew

    R_ji = np.swapaxes(Rj, -1, -2) @ Ri
    t_ji = np.einsum("...ji,...j->...i", Rj, Ci - Cj)
    E = _skew(t_ji) @ R_ji
    Kinv = np.linalg.inv(K)
    return Kinv.T @ E @ Kinv


def epipole(K, Ri, Ci, Cj) -> np.ndarray:
    """Homogeneous epipole (..., 3) in photo i: the image of camera j's centre."""
    return np.einsum("ab,...b->...a", K, np.einsum("...ji,...j->...i", Ri, Cj - Ci))


def _finite(e: np.ndarray) -> np.ndarray:
    """Homogeneous points (k, 3) to pixels (k, 2); one at infinity goes very far along
    its direction (the pencil of lines through it is then that of parallels)."""
    w = e[:, 2]
    tiny = 1e-12 * np.linalg.norm(e[:, :2], axis=1)
    w = np.where(np.abs(w) < tiny, np.where(w < 0, -tiny, tiny), w)
    return e[:, :2] / w[:, None]


@dataclass(frozen=True)
class Tangents:
    """The tangency residuals' fixed parts at one set of poses (k residuals).

    Attributes
    ----------
    i, j : (k,) int64
        The photo whose tangent point is mapped (i) and the photo it is mapped into (j).
    side : (k,) int64
        0 or 1: which of the two outer tangents from the epipole in photo i.
    point_i : (k, 2)
        The tangent point in photo i (a hull vertex, ideal pixels).
    point_j : (k, 2)
        The outline's vertex in photo j nearest the mapped line (the frontier point's
        image there at these poses).
    sign : (k,) float
        +1 or -1: the side of the mapped line the outline in j lies on.
    valid : (k,) bool
        False where the tangent no longer exists (the epipole moved into the outline).
    """

    i: np.ndarray
    j: np.ndarray
    side: np.ndarray
    point_i: np.ndarray
    point_j: np.ndarray
    sign: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    @property
    def keys(self) -> np.ndarray:
        """(k, 3) int64: ``(i, j, side)`` of each residual."""
        return np.stack([self.i, self.j, self.side], axis=1)


def _line_distance(lines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distances (k,) of pixels (k, 2) from homogeneous lines (k, 3)."""
    norm = np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-300)
    return ((lines[:, :2] * points).sum(1) + lines[:, 2]) / norm


def _split(world_from_cams):
    """Rotations (n, 3, 3) and centres (n, 3) of world_from_cam poses (n, 4, 4)."""
    return world_from_cams[:, :3, :3], world_from_cams[:, :3, 3]


def _padded(outlines: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The outlines' hulls as one array (n, m, 2), padded by repeating the first vertex
    (harmless to extremes), their clipped flags (n, m), centres (n, 2), radii (n,); a
    missing outline is a single vertex at the origin (never used)."""
    n = len(outlines)
    m = max((len(o.hull) for o in outlines if o is not None), default=1)
    hull, clipped = np.zeros((n, m, 2)), np.zeros((n, m), bool)
    centre, radius = np.zeros((n, 2)), np.zeros(n)
    for k, o in enumerate(outlines):
        if o is None:
            continue
        pad = m - len(o.hull)
        hull[k] = np.concatenate([o.hull, np.repeat(o.hull[:1], pad, axis=0)])
        clipped[k] = np.concatenate([o.clipped, np.repeat(o.clipped[:1], pad)])
        centre[k], radius[k] = o.centre, o.radius
    return hull, clipped, centre, radius


def _distances(lines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distances (k, m) of pixels (k, m, 2) from homogeneous lines (k, 3)."""
    norm = np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-300)[:, None]
    return (np.einsum("ka,kma->km", lines[:, :2], points) + lines[:, 2:3]) / norm


def _clear(lines, hull, clipped, margin) -> np.ndarray:
    """(k,) whether each line keeps ``margin`` pixels from every clipped vertex."""
    near = np.abs(_distances(lines, hull)) < margin
    return ~np.any(near & clipped, axis=1)


def find_tangents(
    outlines: list,
    world_from_cams: np.ndarray,
    intrinsics: CameraIntrinsics,
    pairs: np.ndarray | None = None,
    options: TangencyOptions = TangencyOptions(),
    *,
    keys: np.ndarray | None = None,
    padded=None,
) -> Tangents:
    """The outer tangents at these poses: of every pair, both ways (up to 4 per pair),
    those clear of the frame; or, with ``keys``, exactly those residuals (their tangent
    points found again at these poses, unchecked; ``valid`` False where the tangent is
    gone).

    Parameters
    ----------
    outlines : list of n Outline or None
    world_from_cams : (n, 4, 4)
    pairs : (p, 2) int64, photo indices (when no ``keys``)
    keys : (k, 3) int64, optional
        ``Tangents.keys`` of an earlier call.
    padded : optional
        ``_padded(outlines)``, when already made.
    """
    hull, clipped, centre, radius = _padded(outlines) if padded is None else padded
    present = np.array([o is not None for o in outlines])
    if keys is None:
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        ij = np.concatenate([pairs, pairs[:, ::-1]])
        keys = np.concatenate([np.c_[ij, np.zeros(len(ij), np.int64)],
                               np.c_[ij, np.ones(len(ij), np.int64)]])  # fmt: skip
        check = True
    else:
        keys, check = np.asarray(keys, np.int64).reshape(-1, 3), False
    keys = keys[present[keys[:, 0]] & present[keys[:, 1]]]
    i, j, side = keys[:, 0], keys[:, 1], keys[:, 2]
    K = _K(intrinsics)
    R, C = _split(world_from_cams)
    e = epipole(K, R[i], C[i], C[j])
    point = _finite(e)
    towards = centre[i] - point
    far = options.min_epipole_distance if check else 0.0
    valid = np.linalg.norm(towards, axis=1) >= (1.0 + far) * radius[i]
    d = hull[i] - point[:, None, :]
    cross = towards[:, 0:1] * d[:, :, 1] - towards[:, 1:2] * d[:, :, 0]
    angle = np.arctan2(cross, np.einsum("kma,ka->km", d, towards))
    t = np.where(side == 0, np.argmin(angle, axis=1), np.argmax(angle, axis=1))
    ti = hull[i, t]
    F = fundamental(K, R[i], C[i], R[j], C[j])
    ti_h = np.c_[ti, np.ones(len(keys))]
    lines = np.einsum("kab,kb->ka", F, ti_h)
    dist = _distances(lines, hull[j])
    sign = np.where(_distances(lines, centre[j][:, None, :])[:, 0] >= 0, 1.0, -1.0)
    v = np.argmin(sign[:, None] * dist, axis=1)
    if check:
        line_i = np.cross(e, ti_h)
        m = options.clip_margin_px
        valid &= ~clipped[i, t] & ~clipped[j, v]
        valid &= _clear(line_i, hull[i], clipped[i], m) & _clear(lines, hull[j], clipped[j], m)
        keep = valid
    else:
        keep = np.ones(len(keys), bool)
    return Tangents(i[keep], j[keep], side[keep], ti[keep], hull[j, v][keep], sign[keep],
                    valid[keep])  # fmt: skip


def _gaps(tangents: Tangents, K: np.ndarray, Wi: np.ndarray, Wj: np.ndarray) -> np.ndarray:
    """Residual k at the poses ``Wi[k]``, ``Wj[k]`` (k, 4, 4) of its two photos."""
    F = fundamental(K, Wi[:, :3, :3], Wi[:, :3, 3], Wj[:, :3, :3], Wj[:, :3, 3])
    lines = np.einsum("kab,kb->ka", F, np.c_[tangents.point_i, np.ones(len(tangents))])
    return tangents.sign * _line_distance(lines, tangents.point_j)


def tangency_residuals(
    tangents: Tangents, world_from_cams: np.ndarray, intrinsics: CameraIntrinsics
) -> np.ndarray:
    """Gaps (pixels, (k,)) between each mapped tangent line and the outline's vertex in
    photo j found with it: positive where the line misses the outline, negative where
    it cuts it (the tangent points held; to first order that is the gap of the true
    tangents, which slide along the outlines as the poses move)."""
    return _gaps(tangents, _K(intrinsics), world_from_cams[tangents.i], world_from_cams[tangents.j])


def tangency_jacobian(
    tangents: Tangents, world_from_cams: np.ndarray, intrinsics: CameraIntrinsics,
    step: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Residuals (k,) and their derivatives (k, 12) with respect to photo i's then
    photo j's pose update ``(dw, dC)`` (``R exp(dw)``, ``C + dC``; radians, metres), by
    central differences."""
    from ._bundle import _exp

    K = _K(intrinsics)
    W = (world_from_cams[tangents.i], world_from_cams[tangents.j])
    r0 = _gaps(tangents, K, *W)
    J = np.zeros((len(tangents), 12))
    for side in range(2):
        for axis in range(6):
            out = []
            for h in (step, -step):
                moved = W[side].copy()
                if axis < 3:
                    delta = np.zeros(3)
                    delta[axis] = h
                    moved[:, :3, :3] = moved[:, :3, :3] @ _exp(delta)
                else:
                    moved[:, axis - 3, 3] += h
                pair = (moved, W[1]) if side == 0 else (W[0], moved)
                out.append(_gaps(tangents, K, *pair))
            J[:, 6 * side + axis] = (out[0] - out[1]) / (2 * step)
    return r0, J


class TangencyTerm:
    """The tangency residuals as a term of the bundle adjustment (:mod:`reconstruct._bundle`).

    The set of residuals (their keys ``(i, j, side)``) is chosen at the start of each
    round of the adjustment, at that round's poses, and held through the round (so that
    the cost does not jump as a tangent comes near the frame); the tangent points are
    found again at every evaluation. Residuals dropped as outliers stay out.

    Parameters
    ----------
    outlines : list of n Outline or None
    intrinsics : CameraIntrinsics
    options : TangencyOptions
    """

    def __init__(self, outlines: list, intrinsics: CameraIntrinsics, options: TangencyOptions):
        import itertools

        self.outlines = outlines
        self.intrinsics = intrinsics
        self.options = options
        n = len(outlines)
        self.pairs = np.array(list(itertools.combinations(range(n), 2)), np.int64).reshape(-1, 2)
        self.keys = np.zeros((0, 3), np.int64)
        self.padded = _padded(outlines)
        self.excluded: set[tuple[int, int, int]] = set()

    def refresh(self, world_from_cams: np.ndarray) -> int:
        """Choose the residuals at these poses (those clear of the frame, not dropped
        before); returns their number."""
        found = find_tangents(self.outlines, world_from_cams, self.intrinsics, self.pairs,
                              self.options, padded=self.padded)  # fmt: skip
        keep = [k for k in map(tuple, found.keys.tolist()) if k not in self.excluded]
        self.keys = np.array(keep, np.int64).reshape(-1, 3)
        return len(self.keys)

    def _tangents(self, world_from_cams):
        return find_tangents(
            self.outlines,
            world_from_cams,
            self.intrinsics,
            None,
            self.options,
            keys=self.keys,
            padded=self.padded,
        )

    def residuals(self, world_from_cams: np.ndarray) -> tuple[np.ndarray, np.ndarray, Tangents]:
        """Residuals (k,) in units of ``sigma_px``, whether each is valid (k,), and the
        tangents they were measured with."""
        t = self._tangents(world_from_cams)
        r = tangency_residuals(t, world_from_cams, self.intrinsics) / self.options.sigma_px
        return np.where(t.valid, r, 0.0), t.valid, t

    def linearise(self, world_from_cams: np.ndarray):
        """Residuals (k,) and Jacobians (k, 12) in units of ``sigma_px``, validity (k,)
        and the tangents: see :func:`tangency_jacobian`."""
        t = self._tangents(world_from_cams)
        r, J = tangency_jacobian(t, world_from_cams, self.intrinsics)
        s = self.options.sigma_px
        r, J = np.where(t.valid, r / s, 0.0), np.where(t.valid[:, None], J / s, 0.0)
        return r, J, t.valid, t

    def drop(self, world_from_cams: np.ndarray, threshold: float) -> int:
        """Exclude the residuals beyond ``threshold`` (units of ``sigma_px``) or no
        longer valid; returns how many."""
        r, valid, t = self.residuals(world_from_cams)
        bad = ~valid | (np.abs(r) > threshold)
        self.excluded |= set(map(tuple, t.keys[bad].tolist()))
        self.keys = t.keys[~bad]
        return int(bad.sum())

    def counts(self, n: int) -> np.ndarray:
        """Residuals per photo (as either photo of the pair), (n,)."""
        return np.bincount(self.keys[:, 0], minlength=n) + np.bincount(self.keys[:, 1], minlength=n)
