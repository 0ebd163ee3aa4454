"""A stored surface light field made drawable: the subdivision mesh rebuilt from
``slf.npz``, and the two-pass renderer (Wood et al. 2000, Sec. 5.1).

Pass 1 is :func:`render._raster.rasterize` on the finest level. Pass 2 maps each pixel's
finest face and barycentrics to its base face's parameter domain, takes the three grid
points around it and their linear weights (``estimate.grid_weights``, as the estimate's
report does), and evaluates the stored field at the view direction reflected about the
stored normals. The estimate's report renders with a ray caster
(``estimate.ViewRenderer``); both see the same surface point per pixel centre, so the
report's PSNR can be reproduced here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from estimate import (
    LumisphereBasis,
    SurfaceLightField,
    blend_grid_points,
    finest_face_parameters,
    grid_weights,
    read_slf_npz,
)
from rigs import CameraIntrinsics, SlfError, unique_edges

from ._lod import LodHierarchy, LodMesh, LodOptions, LodState
from ._raster import Fragments, camera_rays, rasterize
from ._shade import Mixture, shade

__all__ = ["Frame", "RenderError", "SlfScene", "subdivision_faces"]


class RenderError(SlfError, ValueError):
    """Bad input to the renderer (a file, a field, an argument); the message names it."""


@dataclass(frozen=True)
class _GridLayout:
    """What ``grid_weights`` needs of the grid: points per base face and their offsets."""

    face_resolution: np.ndarray
    face_offsets: np.ndarray


@dataclass(frozen=True)
class _Levels:
    faces: list


def subdivision_faces(base_faces: np.ndarray, parents: list, path: Path | str = "slf.npz"):
    """Rebuild every level's faces from the base faces and each level's parent edges.

    Parameters
    ----------
    base_faces : (m0, 3) int
    parents : list of (e_l, 2) int, per level 1..r, the edge end points of the vertices
        born there, in the order they were numbered (sorted edges, as the subdivision
        wrote them)

    Returns
    -------
    list of (m_l, 3) int64 faces, ``m_l = 4**l m0``; children of face i of level l are
    rows ``i + k m_l`` (k = 0..3: corner a, corner b, corner c, middle)

    Raises
    ------
    RenderError
        When a level's parents are not the edges of the level below.
    """
    faces = [np.asarray(base_faces, np.int64)]
    first_new = int(faces[0].max()) + 1 if len(faces[0]) else 0
    for level, edge_parents in enumerate(parents, start=1):
        f = faces[-1]
        unique, inverse = unique_edges(f)
        if unique.shape != np.shape(edge_parents) or not np.array_equal(unique, edge_parents):
            raise RenderError(
                f"{path}: geometry_parents_{level}: expected the {len(unique)} edges of level "
                f"{level - 1}, found {len(edge_parents)} rows that differ"
            )
        new = first_new + inverse.reshape(3, -1).T  # (m, 3): vertices on edges 01, 12, 20
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        e01, e12, e20 = new[:, 0], new[:, 1], new[:, 2]
        faces.append(
            np.concatenate(
                [
                    np.stack([a, e01, e20], 1),
                    np.stack([e01, b, e12], 1),
                    np.stack([e20, e12, c], 1),
                    np.stack([e01, e12, e20], 1),
                ]
            )
        )
        first_new += len(unique)
    return faces


@dataclass
class Frame:
    """One rendered view.

    Attributes
    ----------
    linear : (h, w, 3) float32, linear RGB, 0 off the object
    object_mask : (h, w) bool
    pass1_s, pass2_s : float, wall seconds of each pass
    faces_drawn : int, faces that reached the rasteriser's per-pixel stage
    faces_shown : int, faces of the mesh drawn (the finest level's, or the LOD mesh's)
    lod_s : float, wall seconds choosing the level of detail (0 for the uniform mesh)
    """

    linear: np.ndarray
    object_mask: np.ndarray
    pass1_s: float
    pass2_s: float
    faces_drawn: int
    faces_shown: int = 0
    lod_s: float = 0.0


@numba.njit(cache=True, nogil=True, parallel=True)
def _gather(pixels, face_buf, bary_buf, rays, rotation):
    """Per object pixel (flat index): its face, barycentrics and the unit view direction
    in the world frame, from the surface towards the camera (-R d). One parallel loop
    instead of numpy's boolean gathers (a few milliseconds at 640 x 480)."""
    k = len(pixels)
    face = np.empty(k, np.int64)
    local = np.empty((k, 3), np.float32)
    view = np.empty((k, 3), np.float32)
    for n in numba.prange(k):
        p = pixels[n]
        face[n] = face_buf[p]
        for c in range(3):
            local[n, c] = bary_buf[p, c]
        for r in range(3):
            view[n, r] = -(
                rotation[r, 0] * rays[p, 0]
                + rotation[r, 1] * rays[p, 1]
                + rotation[r, 2] * rays[p, 2]
            )
    return face, local, view


@numba.njit(cache=True, nogil=True, parallel=True)
def _scatter(pixels, colour, out):
    for n in numba.prange(len(pixels)):
        for c in range(3):
            out[pixels[n], c] = colour[n, c]


class SlfScene:
    """A stored field and its geometry, ready to draw.

    Parameters
    ----------
    field : SurfaceLightField
    geometry : dict, the ``geometry_*`` arrays of ``slf.npz`` (names without the prefix)
    occluders : list of ((v, 3), (f, 3)), meshes drawn for depth only (the platform)
    path : str, where it came from (for messages)
    """

    def __init__(self, field: SurfaceLightField, geometry: dict, occluders=(), path="slf.npz"):
        self.field = field
        self.path = str(path)
        for key in ("base_vertices", "base_faces", "levels", "face_resolution"):
            if key not in geometry:
                raise RenderError(f"{path}: expected an array 'geometry_{key}', found none")
        levels = int(geometry["levels"])
        missing = [
            f"geometry_{kind}_{k}"
            for k in range(1, levels + 1)
            for kind in ("vertices", "parents")
            if f"{kind}_{k}" not in geometry
        ]
        if missing:
            raise RenderError(f"{path}: expected arrays {', '.join(missing)}, found none")
        vertices = np.asarray(geometry["base_vertices"], np.float64)
        for k in range(1, levels + 1):
            vertices = np.vstack([vertices, np.asarray(geometry[f"vertices_{k}"], np.float64)])
        parents = [np.asarray(geometry[f"parents_{k}"], np.int64) for k in range(1, levels + 1)]
        self.faces = subdivision_faces(geometry["base_faces"], parents, path)
        self.vertices = vertices  # every level's vertices; level l uses a prefix
        resolution = np.asarray(geometry["face_resolution"], np.int64)
        if len(resolution) != len(self.faces[0]):
            raise RenderError(
                f"{path}: geometry_face_resolution: expected {len(self.faces[0])} base faces, "
                f"found {len(resolution)}"
            )
        offsets = np.zeros(len(resolution) + 1, np.int64)
        np.cumsum((resolution + 1) * (resolution + 2) // 2, out=offsets[1:])
        if offsets[-1] != field.num_points:
            raise RenderError(
                f"{path}: the grid of geometry_face_resolution has {offsets[-1]} points, the "
                f"field {field.num_points}"
            )
        self.layout = _GridLayout(resolution, offsets)
        self.finest_base_face, self.corner_bary = finest_face_parameters(_Levels(self.faces))
        self.basis = LumisphereBasis.build(field.subdivision)
        self.occluders = list(occluders)
        self._mixture = None
        self._lod_hierarchy = None

    @classmethod
    def load(cls, path: str | Path, occluders=()) -> SlfScene:
        """From ``slf.npz`` or a ``photograph.slf`` container (by its suffix)."""
        if str(path).endswith(".slf"):
            from estimate import read_photograph

            field, geometry = read_photograph(path)
            return cls(field, geometry, occluders, path)
        field, geometry = read_slf_npz(path)
        return cls(field, geometry, occluders, path)

    @property
    def levels(self) -> int:
        return len(self.faces) - 1

    def centre_and_radius(self) -> tuple[np.ndarray, float]:
        """The bounding box centre of the object and half its diagonal, metres."""
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))

    def lod_hierarchy(self) -> LodHierarchy:
        """The level-of-detail bounds of this mesh (computed on first use, about a
        second for 256k finest faces)."""
        if self._lod_hierarchy is None:
            self._lod_hierarchy = LodHierarchy(self.faces, self.vertices, self.corner_bary)
        return self._lod_hierarchy

    def lod_state(self, options: LodOptions | None = None) -> LodState:
        """A fresh level-of-detail state (geomorph weights) for a sequence of frames."""
        return LodState(self.lod_hierarchy(), options)

    def pass1(
        self, intrinsics: CameraIntrinsics, world_from_cam: np.ndarray, mesh: LodMesh | None = None
    ) -> Fragments:
        """Pass 1 on the finest level, or on a level-of-detail mesh."""
        if mesh is None:
            return rasterize(
                self.vertices, self.faces[-1], intrinsics, world_from_cam, occluders=self.occluders
            )
        return rasterize(
            mesh.vertices, mesh.faces, intrinsics, world_from_cam, occluders=self.occluders
        )

    def pass2(
        self,
        fragments: Fragments,
        intrinsics: CameraIntrinsics,
        world_from_cam,
        *,
        engine: str = "numba",
        mesh: LodMesh | None = None,
    ) -> np.ndarray:
        """Pass 2: (h, w, 3) float32 linear RGB of the object pixels of ``fragments``.

        ``engine``: "numba" (:func:`render._shade.shade`, one loop) or "numpy"
        (``SurfaceLightField.evaluate``, the estimate report's arithmetic; a reference).
        ``mesh``: the LOD mesh pass 1 drew, whose faces' base-face parameters replace
        the finest faces'.
        """
        base_face, corner_bary = self.finest_base_face, self.corner_bary
        if mesh is not None:
            base_face, corner_bary = mesh.base_face, mesh.corner_bary
        mask = fragments.object_mask
        h, w = mask.shape
        pixels = np.flatnonzero(mask.ravel())
        rotation = np.ascontiguousarray(np.asarray(world_from_cam, np.float64)[:3, :3])
        face, local, view_dirs = _gather(
            pixels,
            fragments.face.reshape(-1),
            fragments.bary.reshape(-1, 3),
            camera_rays(intrinsics).reshape(-1, 3),
            rotation,
        )
        if engine == "numba":
            if self._mixture is None:
                self._mixture = Mixture(self.field, self.basis)
            colour = shade(
                self._mixture,
                face,
                local,
                view_dirs,
                base_face,
                corner_bary,
                self.layout.face_resolution,
                self.layout.face_offsets,
            )
        elif engine == "numpy":
            bary = np.einsum("kc,kcj->kj", local.astype(np.float64), corner_bary[face])
            ids, weights = grid_weights(self.layout, base_face[face], bary)
            colour = blend_grid_points(self.field, self.basis, ids, weights, view_dirs)
        else:
            raise RenderError(f"engine: expected 'numba' or 'numpy', found {engine!r}")
        linear = np.zeros((h * w, 3), np.float32)
        _scatter(pixels, colour, linear)
        return linear.reshape(h, w, 3)

    def render(
        self, intrinsics: CameraIntrinsics, world_from_cam: np.ndarray, lod: LodState | None = None
    ) -> Frame:
        """Both passes, timed; on the uniform finest mesh, or with ``lod`` (a
        :meth:`lod_state`, updated for this view) on a view-dependent mesh."""
        t_lod = time.perf_counter()
        mesh = None if lod is None else lod.update(intrinsics, world_from_cam)
        t0 = time.perf_counter()
        fragments = self.pass1(intrinsics, world_from_cam, mesh)
        t1 = time.perf_counter()
        linear = self.pass2(fragments, intrinsics, world_from_cam, mesh=mesh)
        t2 = time.perf_counter()
        shown = len(self.faces[-1]) if mesh is None else len(mesh.faces)
        return Frame(
            linear,
            fragments.object_mask,
            t1 - t0,
            t2 - t1,
            fragments.faces_drawn,
            shown,
            t0 - t_lod,
        )
