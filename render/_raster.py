"""Pass 1 of the two-pass renderer (Wood et al. 2000, Sec. 5.1): a z-buffer rasteriser
that writes, per pixel, the face seen and its barycentric coordinates.

Why a rasteriser and not the ray caster the report uses: its cost follows the number of
faces drawn plus the pixels they cover, so a smaller level-of-detail mesh draws faster
(Sec. 5.2); a ray caster's acceleration structure is built once over the finest mesh.

Lens distortion bends straight edges, so coverage is not decided in the image. Each face
is projected (with distortion) only to find the pixels it may cover (its bounding box,
one pixel wider); each candidate pixel's own ray, through the undistorted pixel centre,
is intersected with the face exactly (Moller-Trumbore in the camera frame). The result
is the ray cast's answer per pixel centre, at a rasteriser's cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from rigs import CameraIntrinsics

__all__ = ["Fragments", "camera_rays", "rasterize"]

BACKGROUND = -1
OCCLUDER = -2


@dataclass
class Fragments:
    """Pass 1's output for one view.

    Attributes
    ----------
    face : (h, w) int32
        The face seen per pixel centre; ``BACKGROUND`` (-1) or ``OCCLUDER`` (-2).
    bary : (h, w, 3) float32
        Barycentric coordinates in that face (corners 0, 1, 2).
    depth : (h, w) float32
        Distance along the unit pixel ray, metres (inf where nothing is hit).
    faces_drawn : int
        Faces that reached the per-pixel stage (not culled).
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    faces_drawn: int

    @property
    def object_mask(self) -> np.ndarray:
        return self.face >= 0


_RAY_CACHE: dict = {}


def camera_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(h, w, 3) float64 unit rays in the camera frame through every pixel centre
    (distortion undone), cached per intrinsics."""
    key = intrinsics  # frozen dataclass: hashable by value
    rays = _RAY_CACHE.get(key)
    if rays is None:
        h, w = intrinsics.height, intrinsics.width
        v, u = np.mgrid[0:h, 0:w]
        pixels = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
        rays = intrinsics.pixel_rays(pixels).reshape(h, w, 3)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays
    return rays


def rasterize(
    vertices_world: np.ndarray,
    faces: np.ndarray,
    intrinsics: CameraIntrinsics,
    world_from_cam: np.ndarray,
    *,
    occluders=(),
    cull_backfaces: bool = True,
    rays: np.ndarray | None = None,
) -> Fragments:
    """Rasterise a mesh (and occluders, depth only) into a view.

    Parameters
    ----------
    vertices_world : (n, 3) float, metres, world frame
    faces : (m, 3) int, counter-clockwise seen from outside
    intrinsics : CameraIntrinsics
    world_from_cam : (4, 4) float64
    occluders : sequence of ((v, 3), (f, 3)) meshes that hide the object (the platform);
        they write depth and ``OCCLUDER``, never a face id
    cull_backfaces : bool
        Skip faces turned away from the camera (the object is closed); occluders are
        never culled.
    rays : (h, w, 3) float64, optional, :func:`camera_rays` of ``intrinsics``

    Returns
    -------
    Fragments
    """
    h, w = intrinsics.height, intrinsics.width
    if rays is None:
        rays = camera_rays(intrinsics)
    cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
    face_buf = np.full((h, w), BACKGROUND, np.int32)
    bary_buf = np.zeros((h, w, 3), np.float32)
    depth_buf = np.full((h, w), np.inf, np.float32)
    drawn = 0
    # The object first, then the occluders only over the object's pixels: an occluder
    # matters only where it hides the object (elsewhere the pixel is background anyway),
    # and the platform's few large faces would otherwise cost more than the object.
    meshes = [(vertices_world, faces, 0, cull_backfaces)]
    meshes += [(v, f, OCCLUDER, False) for v, f in occluders]
    clip = np.array([0, w - 1, 0, h - 1], np.int64)
    for vertices, tris, tag, cull in meshes:
        v = np.asarray(vertices, np.float64)
        vc = v @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        front = vc[:, 2] > 1e-6
        uv = np.full((len(vc), 2), np.nan)
        uv[front] = intrinsics.project(vc[front])
        count, bbox = _raster(
            vc,
            uv,
            front,
            np.ascontiguousarray(tris, np.int64),
            rays,
            face_buf,
            bary_buf,
            depth_buf,
            tag,
            cull,
            clip,
        )
        if tag == 0:
            drawn += count
            clip = bbox  # the object's pixels lie in here
    return Fragments(face_buf, bary_buf, depth_buf, int(drawn))


@numba.njit(cache=True, nogil=True)
def _raster(vc, uv, front, faces, rays, face_buf, bary_buf, depth_buf, tag, cull, clip):
    """The per-face loop over pixels inside ``clip`` (i0, i1, j0, j1). ``tag`` 0 writes
    face ids; a negative tag (an occluder) is tested only at object pixels and writes
    the tag. Returns the faces drawn and the bounding box of the pixels written."""
    drawn = 0
    bi0, bi1, bj0, bj1 = clip[1] + 1, clip[0] - 1, clip[3] + 1, clip[2] - 1
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if not (front[a] and front[b] and front[c]):
            continue
        e1x, e1y, e1z = vc[b, 0] - vc[a, 0], vc[b, 1] - vc[a, 1], vc[b, 2] - vc[a, 2]
        e2x, e2y, e2z = vc[c, 0] - vc[a, 0], vc[c, 1] - vc[a, 1], vc[c, 2] - vc[a, 2]
        if cull:
            # Outward normal (e1 x e2) against the ray to the face (the camera is at 0).
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            if nx * vc[a, 0] + ny * vc[a, 1] + nz * vc[a, 2] >= 0.0:
                continue
        umin = min(uv[a, 0], uv[b, 0], uv[c, 0])
        umax = max(uv[a, 0], uv[b, 0], uv[c, 0])
        vmin = min(uv[a, 1], uv[b, 1], uv[c, 1])
        vmax = max(uv[a, 1], uv[b, 1], uv[c, 1])
        # Pixel centres at integers. The projected corners bound the face up to the bend
        # of its edges by the lens (far below 0.05 pixel over a face of the finest
        # mesh): a margin of 0.05 pixel.
        i0 = max(int(np.ceil(umin - 0.05)), clip[0])
        i1 = min(int(np.floor(umax + 0.05)), clip[1])
        j0 = max(int(np.ceil(vmin - 0.05)), clip[2])
        j1 = min(int(np.floor(vmax + 0.05)), clip[3])
        if i0 > i1 or j0 > j1:
            continue
        drawn += 1
        ax, ay, az = vc[a, 0], vc[a, 1], vc[a, 2]
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                if tag != 0 and face_buf[j, i] < 0:
                    continue
                dx, dy, dz = rays[j, i, 0], rays[j, i, 1], rays[j, i, 2]
                # Moller-Trumbore: origin 0, direction d.
                px = dy * e2z - dz * e2y
                py = dz * e2x - dx * e2z
                pz = dx * e2y - dy * e2x
                det = e1x * px + e1y * py + e1z * pz
                if abs(det) < 1e-18:
                    continue
                inv = 1.0 / det
                tx, ty, tz = -ax, -ay, -az
                u = (tx * px + ty * py + tz * pz) * inv
                if u < -1e-7 or u > 1.0 + 1e-7:
                    continue
                qx = ty * e1z - tz * e1y
                qy = tz * e1x - tx * e1z
                qz = tx * e1y - ty * e1x
                v = (dx * qx + dy * qy + dz * qz) * inv
                if v < -1e-7 or u + v > 1.0 + 1e-7:
                    continue
                t = (e2x * qx + e2y * qy + e2z * qz) * inv
                if t <= 0.0 or t >= depth_buf[j, i]:
                    continue
                depth_buf[j, i] = t
                if tag == 0:
                    face_buf[j, i] = f
                    bary_buf[j, i, 0] = 1.0 - u - v
                    bary_buf[j, i, 1] = u
                    bary_buf[j, i, 2] = v
                    bi0, bi1 = min(bi0, i), max(bi1, i)
                    bj0, bj1 = min(bj0, j), max(bj1, j)
                else:
                    face_buf[j, i] = tag
    return drawn, np.array([bi0, bi1, bj0, bj1], np.int64)
