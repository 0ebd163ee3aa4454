"""Image features for photo registration: SIFT keypoints, matches between neighbouring
photos with geometric verification, and tracks (one scene point seen in several photos).

Keypoints are in pixels with pixel centres at integers (OpenCV's convention, as the
camera model). Matching uses RootSIFT descriptors (Arandjelovic and Zisserman 2012),
Lowe's ratio test, a mutual-nearest check and a fundamental-matrix RANSAC on the
undistorted points.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from rigs import CameraIntrinsics

__all__ = [
    "Features",
    "Matches",
    "Tracks",
    "build_tracks",
    "extract_features",
    "match_pair",
    "match_photos",
]


SIFT_OFFSET_PX = 0.25


@dataclass(frozen=True)
class Features:
    """Keypoints of one photo.

    Attributes
    ----------
    pixels : (n, 2) float64
        Keypoint positions, pixels (centres at integers).
    descriptors : (n, 128) float32
        RootSIFT descriptors (unit L2 norm).
    """

    pixels: np.ndarray
    descriptors: np.ndarray


@dataclass(frozen=True)
class Matches:
    """Verified matches between photos ``a`` and ``b``: (m, 2) keypoint indices."""

    a: int
    b: int
    pairs: np.ndarray


@dataclass(frozen=True)
class Tracks:
    """Scene points seen in several photos.

    Attributes
    ----------
    photo : (k,) int64
        Photo of each observation.
    pixel : (k, 2) float64
        Its keypoint position.
    track : (k,) int64
        Its track, 0..num_tracks-1; observations are sorted by track.
    num_tracks : int
    """

    photo: np.ndarray
    pixel: np.ndarray
    track: np.ndarray
    num_tracks: int

    def lengths(self) -> np.ndarray:
        """(num_tracks,) observations per track."""
        return np.bincount(self.track, minlength=self.num_tracks)


def extract_features(
    image: np.ndarray, *, max_features: int = 4000, contrast_threshold: float = 0.01
) -> Features:
    """SIFT keypoints and RootSIFT descriptors of one photo.

    Parameters
    ----------
    image : (h, w, 3) uint8 RGB or (h, w) uint8
    max_features : int
        The strongest this many keypoints are kept.
    contrast_threshold : float
        SIFT's; a quarter of OpenCV's default, since painted objects under soft light
        have low-contrast detail.
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(gray, None)
    if descriptors is None or len(keypoints) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    # OpenCV's SIFT reports positions 0.25 px right of and below the true ones (its
    # first octave is an upsampled image, with a pixel-centre mismatch): measured on
    # Gaussian blobs at known sub-pixel positions, 0.25 +- 0.01 px at every scale
    # (tests/reconstruct/test_features.py). Left in, it biases the triangulated points
    # by 0.2 mm into the object on the simulated rig.
    pixels = np.array([k.pt for k in keypoints], dtype=np.float64) - SIFT_OFFSET_PX
    # RootSIFT: L1-normalise, square root; the result has unit L2 norm.
    d = descriptors.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return Features(pixels, np.sqrt(d))


def match_pair(
    a: Features,
    b: Features,
    intrinsics: CameraIntrinsics,
    *,
    ratio: float = 0.8,
    threshold_px: float = 1.5,
    min_inliers: int = 15,
    seed: int = 0,
) -> np.ndarray:
    """Verified matches between two photos, (m, 2) indices into ``a`` and ``b``.

    Parameters
    ----------
    ratio : float
        Lowe's ratio test.
    threshold_px : float
        Epipolar distance of RANSAC inliers (undistorted pixels).
    min_inliers : int
        Fewer verified matches than this count as none (an empty array).
    """
    empty = np.zeros((0, 2), np.int64)
    if len(a.pixels) < 2 or len(b.pixels) < 2:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(a.descriptors, b.descriptors, k=2)
    backward = matcher.match(b.descriptors, a.descriptors)
    pairs = _mutual_ratio_pairs(forward, backward, len(b.pixels), ratio, lone=False)
    if len(pairs) < max(min_inliers, 8):
        return empty
    pairs = np.array(pairs, dtype=np.int64)
    pa = _undistorted_pixels(intrinsics, a.pixels[pairs[:, 0]])
    pb = _undistorted_pixels(intrinsics, b.pixels[pairs[:, 1]])
    cv2.setRNGSeed(seed)
    _, inlier = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, threshold_px, 0.9999, 10000)
    if inlier is None:
        return empty
    pairs = pairs[inlier.ravel().astype(bool)]
    return pairs if len(pairs) >= min_inliers else empty


def match_pair_guided(
    a: Features,
    b: Features,
    intrinsics: CameraIntrinsics,
    fundamental_ab: np.ndarray,
    *,
    band_px: float = 3.0,
    ratio: float = 0.8,
    min_inliers: int = 8,
) -> np.ndarray:
    """Matches between two photos whose poses are known, (m, 2) indices into ``a`` and
    ``b``: each keypoint's nearest descriptor among the keypoints of ``b`` within
    ``band_px`` of its epipolar line (ideal pixels), with the ratio test among those
    and mutual.

    Where texture is poor, the unguided ratio test over the whole photo rejects nearly
    every match (dinoSparseRing's side views: none verified); within a band around the
    epipolar line the competitors are few. The bundle adjustment's outlier rounds judge
    what this lets through.

    Parameters
    ----------
    fundamental_ab : (3, 3)
        ``x_b^T F x_a = 0`` in ideal pixels.
    """
    empty = np.zeros((0, 2), np.int64)
    if len(a.pixels) < 2 or len(b.pixels) < 2:
        return empty
    pa = np.c_[_undistorted_pixels(intrinsics, a.pixels).reshape(-1, 2), np.ones(len(a.pixels))]
    pb = np.c_[_undistorted_pixels(intrinsics, b.pixels).reshape(-1, 2), np.ones(len(b.pixels))]
    lines = pa @ np.asarray(fundamental_ab).T
    distance = (
        np.abs(lines @ pb.T) / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-300)[:, None]
    )
    mask = (distance <= band_px).astype(np.uint8)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(a.descriptors, b.descriptors, k=2, mask=mask)
    backward = matcher.match(b.descriptors, a.descriptors, mask=np.ascontiguousarray(mask.T))
    # A keypoint alone in its band has no competitor: it passes the ratio test.
    pairs = _mutual_ratio_pairs(forward, backward, len(b.pixels), ratio, lone=True)
    if len(pairs) < min_inliers:
        return empty
    return np.array(pairs, dtype=np.int64)


def _mutual_ratio_pairs(forward, backward, num_b: int, ratio: float, *, lone: bool) -> list:
    """The (a, b) index pairs of ``forward`` (k = 2 matches of a's descriptors in b) that
    pass Lowe's ratio test and are each other's nearest (``backward``, b to a); with
    ``lone``, a keypoint with a single candidate passes the ratio test."""
    best_back = np.full(num_b, -1)
    for m in backward:
        best_back[m.queryIdx] = m.trainIdx
    return [
        (m[0].queryIdx, m[0].trainIdx)
        for m in forward
        if (len(m) == 2 and m[0].distance < ratio * m[1].distance or lone and len(m) == 1)
        and best_back[m[0].trainIdx] == m[0].queryIdx
    ]


def _undistorted_pixels(intrinsics: CameraIntrinsics, pixels: np.ndarray) -> np.ndarray:
    """Where the pixels would be without lens distortion, (n, 2)."""
    rays = intrinsics.pixel_rays(pixels)
    return rays[:, :2] / rays[:, 2:] * [intrinsics.fx, intrinsics.fy] + [
        intrinsics.cx,
        intrinsics.cy,
    ]


def match_photos(
    features: Sequence[Features],
    pairs: Sequence[tuple[int, int]],
    intrinsics: CameraIntrinsics,
    *,
    progress: Callable[[int, int, str], None] | None = None,
    **options,
) -> list[Matches]:
    """:func:`match_pair` over the given photo pairs; pairs without matches are dropped."""
    out = []
    for k, (i, j) in enumerate(pairs):
        found = match_pair(features[i], features[j], intrinsics, **options)
        if len(found):
            out.append(Matches(int(i), int(j), found))
        if progress is not None:
            progress(k + 1, len(pairs), f"matched {i}-{j}")
    return out


def build_tracks(features: Sequence[Features], matches: Sequence[Matches]) -> Tracks:
    """Join pairwise matches into tracks (connected components of matched keypoints).

    A component that holds two keypoints of the same photo is inconsistent (a wrong
    match somewhere) and is dropped.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offsets = np.concatenate([[0], np.cumsum([len(f.pixels) for f in features])])
    if not matches:
        return Tracks(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), 0)
    rows = np.concatenate([offsets[m.a] + m.pairs[:, 0] for m in matches])
    cols = np.concatenate([offsets[m.b] + m.pairs[:, 1] for m in matches])
    n = int(offsets[-1])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    used = np.unique(np.concatenate([rows, cols]))
    photo_of = np.searchsorted(offsets, used, side="right") - 1
    comp = label[used]
    # Inconsistent components: a photo twice.
    key = comp.astype(np.int64) * (len(features) + 1) + photo_of
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    bad = np.unique(comp[first[counts > 1]])
    keep = ~np.isin(comp, bad)
    used, photo_of, comp = used[keep], photo_of[keep], comp[keep]
    order = np.argsort(comp, kind="stable")
    used, photo_of, comp = used[order], photo_of[order], comp[order]
    _, track = np.unique(comp, return_inverse=True)
    pixel = np.concatenate([f.pixels for f in features])[used]
    count = int(track.max() + 1) if len(track) else 0
    return Tracks(photo_of.astype(np.int64), pixel, track.astype(np.int64), count)
