"""Views of an estimated surface light field, for the report: ray cast per pixel centre.

Pass 1 (Wood et al. 2000, Sec. 5.1) here is one open3d ray cast per pixel against the
finest subdivision mesh (plus the platform, which hides what it covers); the hit face
and its barycentric coordinates give the base face and parameter point, hence the grid
point (the light field is piecewise constant over texels, as in the paper). Pass 2
evaluates the lumisphere at the reflected view direction. ``render/`` has the fast
renderer; this one is the reference the report is computed with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from rigs import CameraIntrinsics, linear_to_srgb

from ._field import SurfaceLightField
from ._grid import GridPoints, grid_weights
from ._lumisphere import LumisphereBasis

__all__ = ["ViewRenderer", "blend_grid_points", "psnr_db"]


@dataclass
class View:
    """One rendered view.

    Attributes
    ----------
    linear : (h, w, 3) float32, linear RGB (0 off the object)
    object_mask : (h, w) bool, pixel centre ray hits the object first
    point_idx : (h, w) int64, the nearest grid point per object pixel (-1 elsewhere)
    occluder_mask : (h, w) bool or None, pixel centre ray hits an occluder (the
        platform) first
    occluder_points : (k, 3) float64 or None, where, for the occluder pixels (row-major)
    """

    linear: np.ndarray
    object_mask: np.ndarray
    point_idx: np.ndarray
    occluder_mask: np.ndarray | None = None
    occluder_points: np.ndarray | None = None


class ViewRenderer:
    """Ray-casting renderer of grid-point light fields.

    Parameters
    ----------
    finest_vertices : (n, 3) float64, world frame, metres
    finest_faces : (m, 3) int
    finest_base_face : (m,) int
        The base face of every finest face.
    finest_corner_bary : (m, 3, 3) float
        Barycentric coordinates, in the base face, of each finest face's corners.
    grid : GridPoints
    occluders : list of ((v, 3), (f, 3)) meshes that hide the object (the platform)
    """

    def __init__(
        self,
        finest_vertices,
        finest_faces,
        finest_base_face,
        finest_corner_bary,
        grid: GridPoints,
        occluders=(),
    ):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.object_id = self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(finest_vertices, np.float32)),
            o3d.core.Tensor(np.asarray(finest_faces, np.uint32)),
        )
        for vertices, faces in occluders:
            self.scene.add_triangles(
                o3d.core.Tensor(np.asarray(vertices, np.float32)),
                o3d.core.Tensor(np.asarray(faces, np.uint32)),
            )
        self.base_face = np.asarray(finest_base_face, np.int64)
        self.corner_bary = np.asarray(finest_corner_bary, np.float64)
        self.grid = grid

    def locate(self, intrinsics: CameraIntrinsics, world_from_cam: np.ndarray):
        """Pass 1: per pixel centre, the grid points around the surface point seen, their
        weights, and the unit view direction.

        Returns
        -------
        mask : (h, w) bool, the object is the first hit
        ids, weights : (k, 3) int64 and float64, for the k object pixels (row-major)
        view_dirs : (k, 3) float64, from the surface towards the camera
        """
        h, w = intrinsics.height, intrinsics.width
        v, u = np.mgrid[0:h, 0:w]
        rays_cam = intrinsics.pixel_rays(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
        rays_cam /= np.linalg.norm(rays_cam, axis=1, keepdims=True)
        rays = rays_cam @ np.asarray(world_from_cam)[:3, :3].T
        origins = np.broadcast_to(np.asarray(world_from_cam)[:3, 3], rays.shape)
        cast = self.scene.cast_rays(
            o3d.core.Tensor(np.concatenate([origins, rays], 1).astype(np.float32))
        )
        geometry = cast["geometry_ids"].numpy().astype(np.int64)
        hit = geometry == self.object_id
        occluded = (geometry != self.object_id) & (
            geometry != o3d.t.geometry.RaycastingScene.INVALID_ID
        )
        self.last_occluder_mask = occluded.reshape(h, w)
        t = cast["t_hit"].numpy().astype(np.float64)[occluded]
        self.last_occluder_points = origins[occluded] + t[:, None] * rays[occluded]
        face = cast["primitive_ids"].numpy().astype(np.int64)[hit]
        uv = cast["primitive_uvs"].numpy().astype(np.float64)[hit]
        local = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
        bary = np.einsum("kc,kcj->kj", local, self.corner_bary[face])
        ids, weights = grid_weights(self.grid, self.base_face[face], bary)
        return hit.reshape(h, w), ids, weights, -rays[hit]

    def render(
        self,
        field: SurfaceLightField,
        basis: LumisphereBasis,
        intrinsics: CameraIntrinsics,
        world_from_cam: np.ndarray,
    ) -> View:
        """Both passes: the field seen from a camera (pixel centres, no antialiasing),
        interpolated linearly between the three grid points around each surface point."""
        mask, ids, weights, view_dirs = self.locate(intrinsics, world_from_cam)
        colour = blend_grid_points(field, basis, ids, weights, view_dirs)
        linear = np.zeros((*mask.shape, 3), np.float32)
        linear[mask] = colour
        point_idx = np.full(mask.shape, -1, np.int64)
        point_idx[mask] = ids[np.arange(len(ids)), np.argmax(weights, axis=1)]
        return View(linear, mask, point_idx, self.last_occluder_mask, self.last_occluder_points)


def blend_grid_points(field, basis, ids, weights, view_dirs) -> np.ndarray:
    """The field at k surface points, each blended from its three grid points.

    Parameters
    ----------
    field : SurfaceLightField
    basis : LumisphereBasis
    ids, weights : (k, 3) int and float, from ``grid_weights``
    view_dirs : (k, 3) float, unit, from the surface towards the viewer

    Returns
    -------
    (k, 3) float32, linear RGB
    """
    colour = np.zeros((len(ids), 3), np.float32)
    for t in range(3):
        colour += weights[:, t : t + 1].astype(np.float32) * field.evaluate(
            basis, ids[:, t], view_dirs
        )
    return colour


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB to 8-bit sRGB, as a camera would store it."""
    return np.round(linear_to_srgb(linear) * 255.0).astype(np.uint8)


def psnr_db(a_srgb8: np.ndarray, b_srgb8: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """PSNR (dB, peak 255) and RMS (0-255) between two 8-bit images over masked pixels.

    Identical images give 168.1 dB (the squared error floored at 1e-12, as the
    estimate's overall PSNR is), not an infinity that no JSON report can hold; no pixels
    give NaN.
    """
    diff = a_srgb8[mask].astype(np.float64) - b_srgb8[mask].astype(np.float64)
    mse = float(np.mean(diff**2)) if diff.size else float("nan")
    rms = float(np.sqrt(mse))
    return float(10.0 * np.log10(255.0**2 / max(mse, 1e-12))) if diff.size else mse, rms
