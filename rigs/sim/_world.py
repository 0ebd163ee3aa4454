"""The simulated world: object, platform, material, lights, and its exact radiance.

Everything here is in the world frame, which is the object's frame (DESIGN.md section 5).
The radiance leaving a surface point depends only on the point and its smoothly
interpolated normal, so :meth:`World.radiance` and the camera's renders agree exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from .._transforms import invert_transform, transform_points
from ._kernels import shade_points, smooth_normals
from ._material import Material

__all__ = ["Light", "SurfaceHits", "World"]

OBJECT_ID = 0
PLATFORM_ID = 1

# Shadow rays start this far off the surface (metres) along the smooth normal, far above
# open3d's float32 resolution (~1e-8 m at 0.1 m) and far below any feature of the scene.
_SHADOW_OFFSET_M = 2e-5
_PLATFORM_THICKNESS_M = 0.01
_PLATFORM_SEGMENTS = 128
_PLATFORM_ALBEDO = (np.array([0.30, 0.30, 0.30]), np.array([0.55, 0.55, 0.52]))
_PLATFORM_SQUARE_M = 0.02


@dataclass(frozen=True)
class Light:
    """Point light: position (3,) metres, world frame; intensity (3,) linear RGB."""

    position_m: np.ndarray
    color: np.ndarray


@dataclass(frozen=True)
class SurfaceHits:
    """Surface points found by ray casting or closest-point queries.

    Attributes
    ----------
    geometry_ids : (n,) int64
        ``0`` object, ``1`` platform, ``-1`` nothing hit.
    primitive_ids : (n,) int64
        Triangle index within its geometry.
    points : (n, 3) float64, metres
    distances : (n,) float64
        Ray parameter (metres for unit rays); ``inf`` where nothing was hit.
    """

    geometry_ids: np.ndarray
    primitive_ids: np.ndarray
    points: np.ndarray
    distances: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(n,) bool: something was hit."""
        return self.geometry_ids >= 0


def _cylinder(radius: float, z_top: float, thickness: float, segments: int):
    angles = np.arange(segments) * 2 * np.pi / segments
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    top = np.column_stack([ring, np.full(segments, z_top)])
    bottom = np.column_stack([ring, np.full(segments, z_top - thickness)])
    vertices = np.vstack([top, bottom, [[0, 0, z_top], [0, 0, z_top - thickness]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    ct, cb = 2 * segments, 2 * segments + 1
    faces = np.concatenate(
        [
            np.stack([np.full(segments, ct), i, j], 1),
            np.stack([np.full(segments, cb), segments + j, segments + i], 1),
            np.stack([i, segments + i, segments + j], 1),
            np.stack([i, segments + j, j], 1),
        ]
    )
    return vertices, faces.astype(np.int64)


@dataclass
class _Geometry:
    vertices: np.ndarray  # (n, 3) float64, world frame
    faces: np.ndarray  # (m, 3) int64
    vertex_normals: np.ndarray | None  # smooth shading when given, else flat
    face_normals: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.linalg.norm(n, axis=1, keepdims=True)

    def normals_at(self, primitive_ids: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Shading normals at points lying on the given triangles, (n, 3) float64."""
        if self.vertex_normals is None:
            return self.face_normals[primitive_ids]
        return smooth_normals(self.vertices, self.faces, self.vertex_normals, primitive_ids, points)


class World:
    """Object on an optional platform, lit by point lights plus ambient light.

    Parameters
    ----------
    object_vertices : (n, 3) float64, metres, world frame
    object_faces : (m, 3) int64
    object_normals : (n, 3) float64
        Unit vertex normals (smooth shading).
    material : Material
    lights : sequence of Light
    ambient : float
        Uniform ambient radiance; a point receives ``ambient * albedo`` even in shadow.
    world_from_rig : (4, 4) float64
        Where the rig (platform) is in the object's frame.
    platform_radius_m : float or None
        Radius of the platform disc (top at rig z = 0); ``None`` for no platform.
    platform_black : bool
        The platform covered in matte black (albedo 0), as a lab does for silhouettes.
    """

    def __init__(
        self,
        object_vertices: np.ndarray,
        object_faces: np.ndarray,
        object_normals: np.ndarray,
        *,
        material: Material,
        lights: list[Light],
        ambient: float,
        world_from_rig: np.ndarray,
        platform_radius_m: float | None,
        platform_black: bool = False,
    ):
        self.material = material
        self.lights = tuple(lights)
        self._light_positions = np.array([li.position_m for li in lights], np.float64).reshape(
            -1, 3
        )
        self._light_colors = np.array([li.color for li in lights], np.float64).reshape(-1, 3)
        self.ambient = float(ambient)
        self.world_from_rig = np.asarray(world_from_rig, dtype=np.float64)
        self.rig_from_world = invert_transform(self.world_from_rig)
        self.platform_radius_m = platform_radius_m
        self.platform_black = bool(platform_black)
        self._geometries = {
            OBJECT_ID: _Geometry(
                np.asarray(object_vertices, np.float64),
                np.asarray(object_faces, np.int64),
                np.asarray(object_normals, np.float64),
            )
        }
        if platform_radius_m is not None:
            v, f = _cylinder(platform_radius_m, 0.0, _PLATFORM_THICKNESS_M, _PLATFORM_SEGMENTS)
            self._geometries[PLATFORM_ID] = _Geometry(
                transform_points(self.world_from_rig, v), f, None
            )
        self._scene = o3d.t.geometry.RaycastingScene()
        self._object_scene = o3d.t.geometry.RaycastingScene()
        for gid, geometry in self._geometries.items():
            args = (
                o3d.core.Tensor(geometry.vertices.astype(np.float32)),
                o3d.core.Tensor(geometry.faces.astype(np.uint32)),
            )
            assert self._scene.add_triangles(*args) == gid
            if gid == OBJECT_ID:
                self._object_scene.add_triangles(*args)

    # -- geometry ------------------------------------------------------------------------

    @property
    def object_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, faces, vertex normals) of the object, world frame."""
        g = self._geometries[OBJECT_ID]
        return g.vertices, g.faces, g.vertex_normals

    @property
    def platform_mesh(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices, faces) of the platform cylinder, world frame, or None."""
        g = self._geometries.get(PLATFORM_ID)
        return None if g is None else (g.vertices, g.faces)

    @property
    def object_center(self) -> np.ndarray:
        """Centre of the object's bounding box, (3,) metres."""
        v = self._geometries[OBJECT_ID].vertices
        return (v.min(axis=0) + v.max(axis=0)) / 2

    def cast_rays(
        self, origins: np.ndarray, directions: np.ndarray, *, object_only: bool = False
    ) -> SurfaceHits:
        """First hits of rays with the scene.

        Parameters
        ----------
        origins, directions : (n, 3) float64
            Ray origins (metres) and unit directions, world frame.
        object_only : bool
            Ignore the platform (the range scanner's view).
        """
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        scene = self._object_scene if object_only else self._scene
        result = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = result["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        gids = result["geometry_ids"].numpy().astype(np.int64)
        pids = result["primitive_ids"].numpy().astype(np.int64)
        gids[~hit] = -1
        pids[~hit] = -1
        points = origins + np.where(hit, t, 0.0)[:, None] * directions
        return SurfaceHits(gids, pids, points, t)

    def closest_surface(self, points: np.ndarray) -> SurfaceHits:
        """Closest surface points of the scene to (n, 3) query points."""
        result = self._scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        gids = result["geometry_ids"].numpy().astype(np.int64)
        pids = result["primitive_ids"].numpy().astype(np.int64)
        closest = result["points"].numpy().astype(np.float64)
        return SurfaceHits(gids, pids, closest, np.linalg.norm(closest - points, axis=1))

    def normals(self, geometry_ids: np.ndarray, primitive_ids: np.ndarray, points: np.ndarray):
        """Shading normals (n, 3) at surface points given with their triangles."""
        out = np.zeros((len(points), 3))
        for gid, geometry in self._geometries.items():
            sel = geometry_ids == gid
            if np.any(sel):
                out[sel] = geometry.normals_at(primitive_ids[sel], points[sel])
        return out

    # -- radiance ------------------------------------------------------------------------

    def _surface_material(self, geometry_id: int, points: np.ndarray):
        """(albedo, specular, roughness, tint) of points on one geometry."""
        n = len(points)
        if geometry_id == OBJECT_ID:
            sample = self.material.sample(points)
            return sample.albedo, sample.specular, sample.roughness, sample.specular_tint
        local = transform_points(self.rig_from_world, points)
        cells = np.floor(local[:, :2] / _PLATFORM_SQUARE_M).astype(np.int64).sum(1) % 2
        albedo = np.where(cells[:, None] == 1, *_PLATFORM_ALBEDO[::-1])
        if self.platform_black:
            albedo = np.zeros_like(albedo)
        return albedo, np.zeros(n), np.ones(n), np.ones((n, 3))

    def light_visibility(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(n, num_lights) bool: light k reaches point i (hard shadows)."""
        visible = np.zeros((len(points), len(self.lights)), dtype=bool)
        rays = np.empty((len(points), 6), dtype=np.float32)
        rays[:, :3] = points + _SHADOW_OFFSET_M * normals
        for k, light in enumerate(self.lights):
            rays[:, 3:] = light.position_m - rays[:, :3]
            facing = np.einsum("ij,ij->i", rays[:, 3:], normals) > 0
            occluded = self._scene.test_occlusions(
                o3d.core.Tensor.from_numpy(rays), tnear=0.0, tfar=1.0
            ).numpy()
            visible[:, k] = facing & ~occluded
        return visible

    def shade(
        self,
        geometry_ids: np.ndarray,
        primitive_ids: np.ndarray,
        points: np.ndarray,
        to_viewer: np.ndarray,
    ) -> np.ndarray:
        """Exact radiance leaving surface points towards unit directions ``to_viewer``.

        Parameters
        ----------
        geometry_ids, primitive_ids : (n,) int64
            Where each point lies (``geometry_ids < 0``: background, radiance 0).
        points : (n, 3) float64, metres
        to_viewer : (n, 3) float64
            Unit directions from the surface towards the viewer.

        Returns
        -------
        (n, 3) float64
            Linear RGB radiance: ``ambient * albedo`` plus, for each light that reaches
            the point, ``I / d^2 * max(n.l, 0) * (albedo / pi + specular * tint * D V)``.
        """
        out = np.zeros((len(points), 3))
        for gid, geometry in self._geometries.items():
            sel = np.flatnonzero(geometry_ids == gid)
            if sel.size == 0:
                continue
            p = points[sel]
            normals = geometry.normals_at(primitive_ids[sel], p)
            albedo, specular, roughness, tint = self._surface_material(gid, p)
            out[sel] = shade_points(
                p,
                normals,
                np.ascontiguousarray(to_viewer[sel], dtype=np.float64),
                albedo,
                specular,
                roughness,
                tint,
                self.light_visibility(p, normals),
                self._light_positions,
                self._light_colors,
                self.ambient,
            )
        return out

    def radiance(self, points: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """The ground truth L(x, w): radiance leaving surface points in given directions.

        Parameters
        ----------
        points : (n, 3) float64, metres, world frame
            Points on the object or platform surface (they are snapped to the closest
            surface point, which moves a point already on the surface by < 1e-7 m).
        directions : (n, 3) float64
            Unit directions pointing away from the surface (towards a viewer).

        Returns
        -------
        (n, 3) float64
            Linear RGB radiance.
        """
        points = np.asarray(points, dtype=np.float64)
        surface = self.closest_surface(points)
        return self.shade(surface.geometry_ids, surface.primitive_ids, points, directions)
