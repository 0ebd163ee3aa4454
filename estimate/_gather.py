"""Data lumispheres: the photos' colours at each grid point (Wood et al. 2000, Sec. 4.1).

For grid point u_i and photo j: when phi(u_i) is visible from camera j, colour c_ij by
bilinear interpolation in photo j and direction w_ij from phi(u_i) towards camera j.
Visibility is a depth test against a depth image of the mesh plus geometry that
conservatively bounds the platform.

Visibility (see :func:`gather`) takes two tests per point and photo. First, the block
of depth pixels around the projection, a pixel wider on every side than the 2 x 2
bilinear footprint (so it covers every photo pixel whose area the colour sample reads),
must be free of depth discontinuities: points near silhouettes and occlusion boundaries
are rejected conservatively, where the bilinear colour would mix two surfaces. Second,
the point's depth must agree with the depth image interpolated bilinearly at its
projection; with no discontinuity in the block the interpolation is accurate to a small
fraction of a pixel footprint at any viewing angle, so one small tolerance separates
visible from occluded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import open3d as o3d

from rigs import CameraIntrinsics, ImageError, read_image, srgb_to_linear

from ._data import DataLumispheres
from ._grid import GridPoints, _project, to_camera
from ._lumisphere import EstimateError

__all__ = [
    "DataLumispheres",
    "check_photos",
    "GatherStats",
    "PhotoError",
    "backfacing_cameras",
    "default_depth_tolerance",
    "depth_edges",
    "depth_images",
    "gather",
    "load_photo",
]

# Depth images hold z along the camera axis of the first hit; nothing hit is +inf.
_NEAR_M = 1e-3


class PhotoError(EstimateError):
    """A photo that is missing, unreadable or of the wrong size (names the file)."""


@dataclass(frozen=True)
class GatherStats:
    """Per-camera outcome for the points of one chunk.

    Every point is counted once per camera, by the first test it fails (in this
    order): ``backfacing + frustum + edge + occluded + off_surface + kept ==
    num_points``. See :func:`gather` for the tests.

    Attributes
    ----------
    num_points : int
    backfacing, frustum, edge, occluded, off_surface, kept : (num_cameras,) int64
    seconds : float
    """

    num_points: int
    backfacing: np.ndarray
    frustum: np.ndarray
    edge: np.ndarray
    occluded: np.ndarray
    off_surface: np.ndarray
    kept: np.ndarray
    seconds: float

    def summary(self) -> dict:
        """Totals over the cameras (JSON-ready)."""
        out = {"num_points": self.num_points, "num_cameras": len(self.kept)}
        for name in ("backfacing", "frustum", "edge", "occluded", "off_surface", "kept"):
            out[name] = int(getattr(self, name).sum())
        out["seconds"] = round(self.seconds, 3)
        return out


# -- cameras and photos -------------------------------------------------------------------


_LUT8 = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
_LUT16: np.ndarray | None = None


def _linear_photo(path: Path) -> np.ndarray | None:
    """A linear PNG's values (capture's ``slf-linear`` format), or None for an sRGB photo."""
    from capture import CaptureError, read_linear_png

    try:
        return read_linear_png(path) if path.suffix.lower() == ".png" else None
    except (CaptureError, ImageError) as exc:
        raise PhotoError(str(exc)) from None


def load_photo(path: str | Path, intrinsics: CameraIntrinsics | None = None) -> np.ndarray:
    """Read an 8- or 16-bit sRGB PNG as linear RGB; a linear PNG (an HDR merge or a raw
    shot, :mod:`capture._hdr`) as it is, on the same scale (1.0 the locked exposure's
    white, values above it kept).

    Parameters
    ----------
    path : path
    intrinsics : CameraIntrinsics, optional
        When given, the photo must be ``height x width``.

    Returns
    -------
    (h, w, 3) float32
        Linear RGB (decoded with a lookup table: once per photo, not per sample).

    Raises
    ------
    PhotoError
        Missing or unreadable file, not 3-channel, or of the wrong size.
    """
    import cv2

    global _LUT16
    path = Path(path)
    if not path.is_file():
        raise PhotoError(f"{path}: photo missing")
    linear = _linear_photo(path)
    if linear is not None:  # a linear PNG (an HDR merge or a raw shot): no sRGB decoding
        if intrinsics is not None and linear.shape[:2] != (intrinsics.height, intrinsics.width):
            raise PhotoError(
                f"{path}: expected {intrinsics.width}x{intrinsics.height} pixels (the "
                f"camera's intrinsics), found {linear.shape[1]}x{linear.shape[0]}"
            )
        return linear
    try:
        image = read_image(path, cv2.IMREAD_UNCHANGED)
    except ImageError as exc:
        raise PhotoError(str(exc)) from None
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise PhotoError(f"{path}: expected an RGB photo, found shape {image.shape}")
    if intrinsics is not None and image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise PhotoError(
            f"{path}: expected {intrinsics.width}x{intrinsics.height} pixels (the camera's "
            f"intrinsics), found {image.shape[1]}x{image.shape[0]}"
        )
    rgb = image[:, :, 2::-1]
    if rgb.dtype == np.uint8:
        return _LUT8[rgb]
    if rgb.dtype == np.uint16:
        if _LUT16 is None:
            _LUT16 = srgb_to_linear(np.arange(65536) / 65535.0).astype(np.float32)
        return _LUT16[rgb]
    raise PhotoError(f"{path}: expected 8- or 16-bit samples, found {rgb.dtype}")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, or None if not a PNG.

    The chunks are walked and their CRCs checked on the way (no decoding, some
    milliseconds a photo), so that a truncated or damaged PNG is refused here, before
    any work, rather than when a chunk of grid points first needs it.

    Raises
    ------
    PhotoError
        A PNG whose chunks are cut short, fail their CRC, or do not end in IEND.
    """
    import zlib

    raw = path.read_bytes()
    if len(raw) < 24 or raw[:8] != _PNG_SIGNATURE or raw[12:16] != b"IHDR":
        return None
    offset = 8
    while True:
        if offset + 12 > len(raw):
            raise PhotoError(
                f"{path}: expected a complete PNG, found it cut short at byte {len(raw)} "
                "(no IEND chunk): truncated"
            )
        length = int.from_bytes(raw[offset : offset + 4], "big")
        kind = raw[offset + 4 : offset + 8]
        end = offset + 8 + length
        if end + 4 > len(raw):
            raise PhotoError(
                f"{path}: expected a complete PNG, found chunk {kind!r} at byte {offset} "
                f"cut short ({length} data bytes announced, {len(raw) - offset - 8} "
                "present): truncated"
            )
        crc = int.from_bytes(raw[end : end + 4], "big")
        if zlib.crc32(raw[offset + 4 : end]) != crc:
            raise PhotoError(
                f"{path}: expected a PNG whose chunks pass their CRC, found chunk {kind!r} "
                f"at byte {offset} damaged: corrupted"
            )
        if kind == b"IEND":
            break
        offset = end + 4
    return int.from_bytes(raw[16:20], "big"), int.from_bytes(raw[20:24], "big")


def check_photos(
    paths: Sequence[str | Path], cameras: Sequence[tuple[CameraIntrinsics, np.ndarray]]
) -> None:
    """Check that every photo exists and has its camera's size, before any work.

    :func:`gather` reads a photo only when a point of its chunk is visible in it, so
    a bad photo would otherwise surface late and in one chunk only. PNG sizes are read
    from the header and their chunks' CRCs checked (cheap: truncated and damaged files
    are caught here); other formats are decoded.

    Raises
    ------
    PhotoError
        Naming the first bad file, what was expected and what was found.
    """
    if len(paths) != len(cameras):
        raise PhotoError(f"expected {len(cameras)} photos (one per camera), found {len(paths)}")
    for path, (intrinsics, _) in zip(paths, cameras, strict=True):
        path = Path(path)
        if not path.is_file():
            raise PhotoError(f"{path}: photo missing")
        size = _png_size(path)
        if size is None:
            load_photo(path, intrinsics)
        elif size != (intrinsics.width, intrinsics.height):
            raise PhotoError(
                f"{path}: expected {intrinsics.width}x{intrinsics.height} pixels (the "
                f"camera's intrinsics), found {size[0]}x{size[1]}"
            )


# -- depth images -------------------------------------------------------------------------


_RAY_CACHE: dict = {}


def _depth_rays(intrinsics: CameraIntrinsics, downsample: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit camera-frame rays through the depth pixels' centres, cached per camera model.

    Depth pixel ``(i, j)`` of a downsampled image sits at photo pixel
    ``(d j + (d - 1) / 2, d i + (d - 1) / 2)``: the centre of its d x d block.

    Returns
    -------
    rays : (h, w, 3) float32
    rays_t : (3, h * w) float32
        The same, transposed (for rotating them all at once).
    """
    key = (intrinsics, downsample)
    if key not in _RAY_CACHE:
        d = downsample
        h, w = -(-intrinsics.height // d), -(-intrinsics.width // d)
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        pixels = np.stack([d * u + (d - 1) / 2, d * v + (d - 1) / 2], -1).reshape(-1, 2)
        rays = intrinsics.pixel_rays(pixels).reshape(h, w, 3).astype(np.float32)
        if len(_RAY_CACHE) >= 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = (rays, np.ascontiguousarray(rays.reshape(-1, 3).T))
    return _RAY_CACHE[key]


def depth_images(
    cameras: Sequence[tuple[CameraIntrinsics, np.ndarray]],
    meshes: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    downsample: int = 1,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[np.ndarray]:
    """Depth images of a scene by ray casting, one per camera.

    Parameters
    ----------
    cameras : sequence of (CameraIntrinsics, (4, 4) world_from_cam)
    meshes : sequence of (vertices (n, 3) metres world frame, faces (m, 3))
        Everything that can hide a grid point: the object surface the grid points lie
        on (pass the finest subdivision level, so a visible point's depth matches its
        own surface exactly) plus the occluders (the platform mesh, which
        conservatively bounds what the object stands on).
    downsample : int
        Depth pixel size in photo pixels (1: full resolution).
    progress : callable(done, total, message), optional

    Returns
    -------
    list of (ceil(height / d), ceil(width / d)) float32
        Depth along the camera's z axis, metres; ``inf`` where the ray hits nothing.

    Notes
    -----
    Wood et al. 2000, Sec. 4.1: "depth image of the mesh plus geometry that
    conservatively bounds the platform". One open3d ``RaycastingScene`` for all
    cameras; memory is one float32 image per camera plus one ray table per intrinsics.
    """
    if downsample < 1:
        raise ValueError(f"downsample: expected >= 1, found {downsample}")
    scene = o3d.t.geometry.RaycastingScene()
    for vertices, faces in meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
        )
    out = []
    buffer = None
    for index, (intrinsics, world_from_cam) in enumerate(cameras):
        world_from_cam = np.asarray(world_from_cam, np.float64)
        rays_cam, rays_t = _depth_rays(intrinsics, downsample)
        h, w, _ = rays_cam.shape
        if buffer is None or len(buffer) != h * w:
            buffer = np.empty((h * w, 6), np.float32)
        buffer[:, :3] = world_from_cam[:3, 3]
        buffer[:, 3:] = (world_from_cam[:3, :3].astype(np.float32) @ rays_t).T
        t = scene.cast_rays(o3d.core.Tensor.from_numpy(buffer))["t_hit"].numpy()
        out.append((t.reshape(h, w) * rays_cam[:, :, 2]).astype(np.float32))
        if progress is not None:
            progress(index + 1, len(cameras), f"depth image {index}")
    return out


# -- visibility ---------------------------------------------------------------------------


def depth_edges(depth: np.ndarray, focal_px: float, *, max_slope_deg: float = 80.0) -> np.ndarray:
    """Pixels next to a depth discontinuity (silhouettes, occlusion boundaries).

    Parameters
    ----------
    depth : (h, w) float32, metres
        A depth image (``inf``: nothing there).
    focal_px : float
        Focal length in pixels of this depth image.
    max_slope_deg : float
        Steepest continuous surface: between 4-adjacent pixels a continuous surface seen
        at view angle theta changes depth by about ``z tan(theta) / f``; a larger step
        is a discontinuity.

    Returns
    -------
    (h, w) bool
        Both pixels of every 4-adjacent pair whose depths differ by more than
        ``min(z) tan(max_slope) / f``, or where exactly one of them sees nothing.
    """
    ratio = np.tan(np.radians(max_slope_deg)) / focal_px
    edges = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        a = depth[:-1] if axis == 0 else depth[:, :-1]
        b = depth[1:] if axis == 0 else depth[:, 1:]
        fa, fb = np.isfinite(a), np.isfinite(b)
        with np.errstate(invalid="ignore"):
            jump = (fa != fb) | (fa & fb & (np.abs(a - b) > ratio * np.minimum(a, b)))
        if axis == 0:
            edges[:-1] |= jump
            edges[1:] |= jump
        else:
            edges[:, :-1] |= jump
            edges[:, 1:] |= jump
    return edges


def _block_any(mask: np.ndarray, margin: int) -> np.ndarray:
    """``out[v, u]``: any of ``mask[v - margin : v + 2 + margin, u - margin : ...]``."""
    import cv2

    size = 2 + 2 * margin
    kernel = np.ones((size, size), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel, anchor=(margin, margin)).astype(bool)


def default_depth_tolerance(
    grid: GridPoints, cameras: Sequence[tuple[CameraIntrinsics, np.ndarray]]
) -> float:
    """A depth tolerance for :func:`gather`, metres: half the median pixel footprint.

    ``0.5 * median_j(|c_j - g|) / f`` with ``g`` the grid points' centroid, ``c_j`` the
    camera centres and ``f`` the mean focal length in pixels.

    Notes
    -----
    The depth test compares the point's depth with the depth image interpolated
    bilinearly at its projection, on a block free of discontinuities (see
    :func:`gather`). The depth images are rendered from the surface the grid points
    lie on, so the two agree to float32 rounding plus the interpolation error over one
    pixel, which is a small fraction of a footprint wherever the grid is as fine as the
    photos (Wood et al. 2000, Sec. 2). Half a footprint keeps a margin while any
    occluder that is not in contact with the surface (more than half a pixel's width
    in front of it) is caught; thinner gaps are caught as depth edges.
    """
    centroid = grid.positions.mean(axis=0) if grid.num_points else np.zeros(3)
    distances, focal = [], []
    for intrinsics, world_from_cam in cameras:
        distances.append(np.linalg.norm(np.asarray(world_from_cam)[:3, 3] - centroid))
        focal.append((intrinsics.fx + intrinsics.fy) / 2)
    return float(0.5 * np.median(distances) / np.mean(focal))


# -- gather -------------------------------------------------------------------------------


def _photo_source(photos, cameras):
    if callable(photos):
        return lambda j: (photos(j), f"photo {j}")
    paths = list(photos)
    if len(paths) != len(cameras):
        raise ValueError(
            f"photos: expected {len(cameras)} paths (one per camera), found {len(paths)}"
        )
    return lambda j: (load_photo(paths[j], cameras[j][0]), str(paths[j]))


@numba.njit(cache=True, nogil=True)
def _bilinear_kernel(image, u, v, out):
    # The numpy reference's float32 arithmetic in its order (same values to the bit),
    # in one pass: the fancy-indexed version made four (k, 3) temporaries per call
    # (measured: 15x faster alone, the whole gather 1.17x).
    channels = out.shape[1]
    for k in range(len(u)):
        u0, v0 = int(np.floor(u[k])), int(np.floor(v[k]))
        fu, fv = np.float32(u[k] - u0), np.float32(v[k] - v0)
        gu, gv = np.float32(1) - fu, np.float32(1) - fv
        for c in range(channels):
            top = image[v0, u0, c] * gu + image[v0, u0 + 1, c] * fu
            bottom = image[v0 + 1, u0, c] * gu + image[v0 + 1, u0 + 1, c] * fu
            out[k, c] = top * gv + bottom * fv


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(k, ...)``; ``(u, v)`` must keep both neighbours inside."""
    if image.dtype == np.float32 and image.ndim in (2, 3) and len(u):
        planes = image if image.ndim == 3 else image[:, :, None]
        out = np.empty((len(u), planes.shape[2]), np.float32)
        _bilinear_kernel(planes, np.asarray(u, np.float64), np.asarray(v, np.float64), out)
        return out if image.ndim == 3 else out[:, 0]
    return _bilinear_numpy(image, u, v)


def _bilinear_numpy(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The reference of :func:`_bilinear` (any dtype)."""
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
    if image.ndim == 3:
        fu, fv = fu[:, None], fv[:, None]
    top = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    bottom = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv


def _downsample_of(intrinsics: CameraIntrinsics, depth: np.ndarray, j: int) -> int:
    dh, dw = depth.shape
    d = max(int(round(intrinsics.width / dw)), 1)
    if -(-intrinsics.width // d) != dw or -(-intrinsics.height // d) != dh:
        raise ValueError(
            f"depths[{j}]: shape {depth.shape} is no downsampling of "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    return d


def backfacing_cameras(
    positions: np.ndarray, normals: np.ndarray, centres: np.ndarray
) -> np.ndarray:
    """Cameras that see every one of a patch's points from behind, by bounds alone.

    Parameters
    ----------
    positions : (n, 3) float64, metres, world frame
    normals : (n, 3) float64, unit
    centres : (k, 3) float64, metres, world frame
        Camera centres.

    Returns
    -------
    (k,) bool
        True only where ``normal . (centre - position) <= 0`` for all n points
        (conservative: False where the bounds cannot tell).

    Notes
    -----
    The points lie in a sphere (centre ``o``, radius ``r``) and the normals in a cone
    (axis ``a``, half angle ``alpha``). From a camera at distance ``d > r`` from ``o``,
    every direction ``centre - position`` lies within ``asin(r / d)`` of ``centre -
    o``; if that direction is at least ``90 + alpha + asin(r / d)`` degrees from
    ``a``, no normal can face the camera. A chunk of 1/32 of the surface has a cone
    of 30-100 degrees: on the default gantry 1 in 8 chunk-camera pairs drops out.
    """
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    out = np.zeros(len(centres), bool)
    if len(positions) == 0:
        return ~out
    origin = positions.mean(axis=0)
    radius = float(np.sqrt(np.max(np.sum((positions - origin) ** 2, axis=1))))
    axis = normals.sum(axis=0)
    length = float(np.linalg.norm(axis))
    if length < 1e-6 * len(normals):  # normals all round: no cone
        return out
    axis /= length
    half = float(np.arccos(np.clip(np.min(normals @ axis), -1.0, 1.0)))
    to_cam = centres - origin
    dist = np.linalg.norm(to_cam, axis=1)
    far = dist > radius * (1 + 1e-9)
    cos_beta = np.einsum("ij,j->i", to_cam[far], axis) / dist[far]
    beta = np.arccos(np.clip(cos_beta, -1.0, 1.0))
    spread = np.arcsin(radius / dist[far])
    # A margin of 1e-9 rad for rounding: a camera exactly on the bound is not culled.
    out[far] = beta - half - spread >= np.pi / 2 + 1e-9
    return out


def gather(
    grid: GridPoints,
    cameras: Sequence[tuple[CameraIntrinsics, np.ndarray]],
    photos,
    depths: Sequence[np.ndarray],
    *,
    depth_tolerance_m: float,
    point_range: tuple[int, int] | None = None,
    margin_px: int = 1,
    max_slope_deg: float = 80.0,
    cull_cameras: bool = True,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[DataLumispheres, GatherStats]:
    """Data lumispheres of a contiguous range of grid points.

    Parameters
    ----------
    grid : GridPoints
    cameras : sequence of (CameraIntrinsics, (4, 4) world_from_cam)
    photos : callable(j) -> (h, w, 3) float32 linear RGB, or sequence of paths
        One per camera; paths are read with :func:`load_photo` (8/16-bit sRGB PNG),
        only for cameras that keep a sample.
    depths : sequence of (h', w') float32
        From :func:`depth_images` (any ``downsample``; inferred from the shape).
    depth_tolerance_m : float
        Largest difference between a point's depth and the interpolated depth image;
        see :func:`default_depth_tolerance`.
    point_range : (start, stop), optional
        Rows of ``grid`` (a chunk of base faces: ``grid.point_range``); default all.
    margin_px : int
        Depth pixels beyond the 2 x 2 bilinear neighbours, on every side, that must be
        free of depth edges (default 1: a 4 x 4 block, which covers the area the four
        photo pixels integrate over).
    max_slope_deg : float
        See :func:`depth_edges`.
    cull_cameras : bool
        Skip, without per-point work, the cameras that see the whole range from behind
        (:func:`backfacing_cameras`); the result is the same either way (the benchmark
        measures the time saved).
    progress : callable(done, total, message), optional

    Returns
    -------
    DataLumispheres
        Points ``start..stop-1`` renumbered from 0.
    GatherStats

    Raises
    ------
    PhotoError
        A photo missing or of the wrong size (names the file, expected and found).

    Notes
    -----
    Wood et al. 2000, Sec. 4.1. Per camera, vectorised over the chunk's points:

    1. back-facing: ``normal . (c - p) <= 0`` (interpolated vertex normal);
    2. frustum: in front of the camera, projecting inside the image with its bilinear
       neighbours and depth block;
    3. edge: the block of depth pixels around the projection touches a depth
       discontinuity (:func:`depth_edges`): silhouettes and occlusion boundaries,
       where the bilinear colour would mix two surfaces (conservative: the block is a
       pixel wider than the bilinear footprint on every side);
    4. depth test: with ``D`` the depth image interpolated bilinearly at the projection
       (continuous there, by 3), ``z > D + tol``: occluded; ``z < D - tol``:
       off-surface (the depth image does not hold the point's surface, which cannot
       happen when it was rendered from the finest mesh, except by rounding);
    5. kept: bilinear colour in the linear photo at the projection, direction ``(c -
       p) / |c - p|``.
    """
    started = time.perf_counter()
    start, stop = (0, grid.num_points) if point_range is None else map(int, point_range)
    if not 0 <= start <= stop <= grid.num_points:
        raise ValueError(f"point_range: expected within 0..{grid.num_points}, found {point_range}")
    if len(depths) != len(cameras):
        raise ValueError(f"depths: expected {len(cameras)} images, found {len(depths)}")
    if depth_tolerance_m <= 0:
        raise ValueError(f"depth_tolerance_m: expected > 0, found {depth_tolerance_m}")
    if margin_px < 0:
        raise ValueError(f"margin_px: expected >= 0, found {margin_px}")
    positions = grid.positions[start:stop]
    normals = grid.normals[start:stop]
    num = stop - start
    num_cameras = len(cameras)
    names = ("backfacing", "frustum", "edge", "occluded", "off_surface", "kept")
    stats = {k: np.zeros(num_cameras, np.int64) for k in names}
    photo_of = _photo_source(photos, cameras)
    parts_idx, parts_col, parts_dir, parts_cam = [], [], [], []
    centres = np.array([np.asarray(c[1], np.float64)[:3, 3] for c in cameras]).reshape(-1, 3)
    behind = (
        backfacing_cameras(positions, normals, centres)
        if cull_cameras
        else np.zeros(num_cameras, bool)
    )
    for j, (intrinsics, world_from_cam) in enumerate(cameras):
        if behind[j]:  # every point back-facing: the cascade's first step, for all at once
            stats["backfacing"][j] = num
            if progress is not None:
                progress(j + 1, num_cameras, f"photo {j}")
            continue
        world_from_cam = np.asarray(world_from_cam, np.float64)
        centre = world_from_cam[:3, 3]
        depth = np.asarray(depths[j])
        d = _downsample_of(intrinsics, depth, j)
        dh, dw = depth.shape
        to_cam = centre - positions
        front = np.einsum("ij,ij->i", normals, to_cam) > 0
        stats["backfacing"][j] = num - int(front.sum())
        idx = np.flatnonzero(front)
        p_cam = to_camera(positions[idx], world_from_cam)
        pixels, _, ok = _project(intrinsics, p_cam, _NEAR_M)
        u, v = pixels[:, 0], pixels[:, 1]
        ud, vd = (u - (d - 1) / 2) / d, (v - (d - 1) / 2) / d
        with np.errstate(invalid="ignore"):
            ok &= (u >= 0) & (u < intrinsics.width - 1) & (v >= 0) & (v < intrinsics.height - 1)
            ok &= (ud >= margin_px) & (ud < dw - 1 - margin_px)
            ok &= (vd >= margin_px) & (vd < dh - 1 - margin_px)
        stats["frustum"][j] = len(idx) - int(ok.sum())
        idx, z, u, v, ud, vd = idx[ok], p_cam[ok, 2], u[ok], v[ok], ud[ok], vd[ok]
        if len(idx):
            focal = (intrinsics.fx + intrinsics.fy) / (2 * d)
            iu, iv = np.floor(ud).astype(np.int64), np.floor(vd).astype(np.int64)
            # Edges only where this chunk projects: the blocks plus the pixels next to
            # them (a chunk of base faces covers a small part of each photo).
            r0, c0 = max(int(iv.min()) - margin_px - 1, 0), max(int(iu.min()) - margin_px - 1, 0)
            r1 = min(int(iv.max()) + margin_px + 3, dh)
            c1 = min(int(iu.max()) + margin_px + 3, dw)
            crop = depth_edges(depth[r0:r1, c0:c1], focal, max_slope_deg=max_slope_deg)
            edge = _block_any(crop, margin_px)[iv - r0, iu - c0]
            with np.errstate(invalid="ignore"):
                seen = _bilinear(depth, ud, vd).astype(np.float64)
            occluded = ~edge & (z > seen + depth_tolerance_m)
            off = ~edge & ~occluded & ~(z >= seen - depth_tolerance_m)
            visible = ~(edge | occluded | off)
        else:
            edge = occluded = off = visible = np.zeros(0, bool)
        stats["edge"][j] = int(edge.sum())
        stats["occluded"][j] = int(occluded.sum())
        stats["off_surface"][j] = int(off.sum())
        stats["kept"][j] = int(visible.sum())
        if np.any(visible):
            image, name = photo_of(j)
            image = np.asarray(image)
            if image.shape != (intrinsics.height, intrinsics.width, 3):
                raise PhotoError(
                    f"{name}: expected {intrinsics.width}x{intrinsics.height}x3, found "
                    f"{'x'.join(map(str, image.shape))}"
                )
            keep = idx[visible]
            colors = _bilinear(image, u[visible], v[visible])
            direction = to_cam[keep]
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            parts_idx.append(keep)
            parts_col.append(colors.astype(np.float32))
            parts_dir.append(direction.astype(np.float32))
            parts_cam.append(np.full(len(keep), j, np.int32))
        if progress is not None:
            progress(j + 1, num_cameras, f"photo {j}")
    if parts_idx:
        point = np.concatenate(parts_idx)
        order = np.argsort(point, kind="stable")  # cameras stay in order within a point
        colors = np.concatenate(parts_col)[order]
        directions = np.concatenate(parts_dir)[order]
        photo_ids = np.concatenate(parts_cam)[order]
        counts = np.bincount(point, minlength=num)
    else:
        colors = np.zeros((0, 3), np.float32)
        directions = np.zeros((0, 3), np.float32)
        photo_ids = np.zeros(0, np.int32)
        counts = np.zeros(num, np.int64)
    offsets = np.zeros(num + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    result = DataLumispheres(offsets, directions, colors, photo_ids)
    return result, GatherStats(num_points=num, seconds=time.perf_counter() - started, **stats)
