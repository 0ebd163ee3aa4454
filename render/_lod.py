"""View-dependent level of detail on the subdivision-connectivity mesh (Wood et al.
2000, Sec. 5.2, after Lounsbery's lazy wavelets).

The mesh of level l is the 4-to-1 subdivision of level l-1; every vertex born on an
edge carries a lazy-wavelet detail, its true position minus the midpoint of its two
parents. The displayed mesh is a restricted quadtree forest over the base faces: a face
is *split* (its four children shown) when the criteria ask for it, and every frame:

1. **Criteria, top down.** A face is split only if it can matter and its error shows:
   not wholly outside the view frustum (bounding sphere against the four side planes
   and the near plane), not wholly back-facing (a normal cone over every finest face
   below it, widened by the angle its bounding sphere subtends), and its screen-space
   error bound above the tolerance. The error bound is a normal-aligned ellipsoid
   around the face: ``d_n`` along the face normal and ``d_t`` across it, the largest
   offsets of the finest surface below the face from the face itself at the same
   surface parameter. Seen from direction ``v`` it projects to about
   ``f / z * sqrt(d_n**2 (1 - (n.v)**2) + d_t**2)`` pixels: the normal offset shows
   most where the face is seen edge on. Near the silhouette (the normal cone holds both
   front- and back-facing normals) the tolerance is tighter, because an offset there
   moves the outline against the background.
2. **Parent rule.** A split face's three edge neighbours must exist, so neighbours
   differ by at most one level (the parent of every edge wavelet is present): a pass
   from the finest level up splits the parents of the neighbours of split faces.
3. **Geomorphs.** Every split face carries a morph weight that rises to 1 over a few
   frames when it is split and falls back to 0 before it is merged (a face is merged
   only once none of its children is split). An edge vertex is shown at its parents'
   midpoint plus its weight times its detail, the weight being the largest of its two
   faces'; nothing pops.
4. **Temporary edges.** A shown face with one or two shown edge vertices (T-vertices
   from a finer neighbour) is cut into two or three triangles through them, so the
   two sides of every edge are the same vertices and no crack opens.

Every shown triangle lies in one base face; its corners' base-face barycentrics go to
pass 2 (:func:`render._shade.shade`) in place of the finest faces', so shading reads
the same grid points at the same surface parameters as the uniform mesh does. The
rasteriser's cost follows the triangles shown (:func:`render._raster.rasterize`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from estimate import child_corner_bary
from rigs import CameraIntrinsics

__all__ = ["LodHierarchy", "LodMesh", "LodOptions", "LodState"]


@dataclass(frozen=True)
class LodOptions:
    """Level-of-detail settings.

    Attributes
    ----------
    tolerance_px : float
        Largest screen-space error bound of an unsplit face, pixels.
    silhouette_tolerance_px : float
        The same near the silhouette (tighter).
    geomorph_frames : int
        Frames a split or merge takes; 0 or 1 switches at once.
    frustum_margin : float
        Widening of the view frustum, as a fraction of its half width (lens distortion
        bends the outer pixels' rays outward).
    """

    tolerance_px: float = 0.5
    silhouette_tolerance_px: float = 0.2
    geomorph_frames: int = 4
    frustum_margin: float = 0.1


class LodHierarchy:
    """Per-face bounds and adjacency of every level, computed once per mesh.

    Parameters
    ----------
    faces : list of (m_l, 3) int, l = 0..r; children of face i of level l are rows
        ``i + k m_l`` of level l+1 (k = 0..3: corners a, b, c, then the middle face
        (e01, e12, e20)), as :func:`render.subdivision_faces` builds them
    vertices : (n, 3) float, every level's true vertex positions, metres
    corner_bary : (m_r, 3, 3) float, base-face barycentrics of the finest faces' corners

    Attributes (all levels concatenated; level l's faces are rows
    ``face_offset[l] .. face_offset[l + 1]``)
    ----------
    num_base, levels : int
    face_offset : (r + 2,) int64
    faces : (M, 3) int64, corner vertices
    midpoints : (M, 3) int64, the level l+1 vertex on edges 01, 12, 20 (-1 at level r)
    neighbours : (M, 3) int64, local index of the same-level face across each edge
    corner_bary : (M, 3, 3) float64
    vertex_parents : (n, 2) int64, -1 for base vertices
    vertex_level : (n,) int64
    detail : (n, 3) float64, true position minus the parents' midpoint (0 at level 0)
    centre, radius : (M, 3), (M,) float64, a sphere holding the finest surface below
    normal : (M, 3) float64, the face's unit normal
    cone_deg : (M,) float64, half angle of the cone around ``normal`` holding every
        finest face's normal below it
    error_normal_m, error_tangent_m : (M,) float64, the ellipsoid's half axes
    """

    def __init__(self, faces: list, vertices: np.ndarray, corner_bary: np.ndarray):
        levels = len(faces) - 1
        m0 = len(faces[0])
        vertices = np.asarray(vertices, np.float64)
        self.num_base, self.levels = m0, levels
        counts = [m0 * 4**level for level in range(levels + 1)]
        self.face_offset = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.faces = np.concatenate([np.asarray(f, np.int64) for f in faces])
        n = len(vertices)
        self.vertex_parents = np.full((n, 2), -1, np.int64)
        self.vertex_level = np.zeros(n, np.int64)
        midpoints, neighbours, bary = [], [], []
        corners = np.broadcast_to(np.eye(3), (m0, 3, 3)).copy()
        for level in range(levels + 1):
            f = np.asarray(faces[level], np.int64)
            m = len(f)
            bary.append(corners)
            if level < levels:
                mid = np.asarray(faces[level + 1], np.int64)[3 * m : 4 * m]
                midpoints.append(mid)
                ends = np.stack([f, np.roll(f, -1, axis=1)], 2)  # (m, 3, 2): edge k = (k, k+1)
                self.vertex_parents[mid.ravel()] = ends.reshape(-1, 2)
                self.vertex_level[mid.ravel()] = level + 1
                corners = child_corner_bary(corners)
            else:
                midpoints.append(np.full((m, 3), -1, np.int64))
            neighbours.append(_edge_neighbours(f))
        self.midpoints = np.concatenate(midpoints)
        self.neighbours = np.concatenate(neighbours)
        self.corner_bary = np.concatenate(bary)
        if not np.allclose(bary[-1], corner_bary):
            raise ValueError("corner_bary: not the finest faces' of this subdivision")
        self.detail = np.zeros_like(vertices)
        born = self.vertex_parents[:, 0] >= 0
        p = self.vertex_parents[born]
        self.detail[born] = vertices[born] - 0.5 * (vertices[p[:, 0]] + vertices[p[:, 1]])
        self.vertices = vertices
        self._bounds(faces, vertices)

    def _bounds(self, faces, vertices):
        """Spheres, normal cones and error ellipsoids of every face against the finest
        surface below it (the finest face j lies below face ``j % m_l`` of level l)."""
        levels = self.levels
        total = self.face_offset[-1]
        self.centre = np.zeros((total, 3))
        self.radius = np.zeros(total)
        self.normal = np.zeros((total, 3))
        self.cone_deg = np.zeros(total)
        self.error_normal_m = np.zeros(total)
        self.error_tangent_m = np.zeros(total)
        fine = np.asarray(faces[levels], np.int64)
        fine_points = vertices[fine]  # (m_r, 3, 3)
        fine_normal = _unit(
            np.cross(fine_points[:, 1] - fine_points[:, 0], fine_points[:, 2] - fine_points[:, 0])
        )
        fine_bary = self.corner_bary[self.face_offset[levels] :]
        for level in range(levels + 1):
            lo, hi = self.face_offset[level], self.face_offset[level + 1]
            m = hi - lo
            f = np.asarray(faces[level], np.int64)
            corners = vertices[f]
            normal = _unit(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
            self.normal[lo:hi] = normal
            group = 4 ** (levels - level)
            pts = fine_points.reshape(group, m, 3, 3).transpose(1, 0, 2, 3).reshape(m, -1, 3)
            box_lo, box_hi = pts.min(axis=1), pts.max(axis=1)
            centre = 0.5 * (box_lo + box_hi)
            self.centre[lo:hi] = centre
            self.radius[lo:hi] = np.linalg.norm(pts - centre[:, None], axis=2).max(axis=1)
            cos = np.einsum("gmc,mc->mg", fine_normal.reshape(group, m, 3), normal).min(axis=1)
            self.cone_deg[lo:hi] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            if level == levels:
                continue
            # The coarse face at the finest corners' parameters: barycentrics in the
            # coarse face from those in the base face.
            inv = np.linalg.inv(self.corner_bary[lo:hi])  # (m, 3, 3)
            params = fine_bary.reshape(group, m, 3, 3).transpose(1, 0, 2, 3).reshape(m, -1, 3)
            local = np.einsum("mkc,mcd->mkd", params, inv)
            coarse = np.einsum("mkd,mdx->mkx", local, corners)
            offset = pts - coarse
            along = np.einsum("mkx,mx->mk", offset, normal)
            across = offset - along[..., None] * normal[:, None]
            self.error_normal_m[lo:hi] = np.abs(along).max(axis=1)
            self.error_tangent_m[lo:hi] = np.linalg.norm(across, axis=2).max(axis=1)

    def level_of(self, face_global: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.face_offset, face_global, side="right") - 1


def _unit(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(length > 0, length, 1.0)


def _edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """(m, 3) the face across edge k = (corner k, corner k+1) of each face; -1 where the
    edge has no other face (an open boundary)."""
    m = len(faces)
    ends = np.stack([faces, np.roll(faces, -1, axis=1)], 2).reshape(-1, 2)
    key = np.sort(ends, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    same = np.all(key[order[1:]] == key[order[:-1]], axis=1)
    out = np.full(3 * m, -1, np.int64)
    first = order[:-1][same]
    second = order[1:][same]
    out[first] = second // 3
    out[second] = first // 3
    return out.reshape(m, 3)


@dataclass
class LodMesh:
    """The triangles shown for one frame.

    Attributes
    ----------
    vertices : (k, 3) float64, metres, world frame (geomorphed)
    faces : (t, 3) int64 into ``vertices``
    base_face : (t,) int64, the base face each triangle lies in
    corner_bary : (t, 3, 3) float64, its corners' barycentrics in that base face
    split_faces : int, faces split this frame (all levels)
    """

    vertices: np.ndarray
    faces: np.ndarray
    base_face: np.ndarray
    corner_bary: np.ndarray
    split_faces: int


class LodState:
    """The level of detail over a sequence of frames (geomorph weights persist).

    Parameters
    ----------
    hierarchy : LodHierarchy
    options : LodOptions
    """

    def __init__(self, hierarchy: LodHierarchy, options: LodOptions | None = None):
        self.hierarchy = hierarchy
        self.options = options or LodOptions()
        self.weight = np.zeros(hierarchy.face_offset[-1], np.float64)
        self._cone_rad = np.radians(hierarchy.cone_deg)

    def update(
        self,
        intrinsics: CameraIntrinsics,
        world_from_cam: np.ndarray,
        *,
        temporary_edges: bool = True,
    ) -> LodMesh:
        """Choose, morph and triangulate the mesh for one view.

        ``temporary_edges=False`` leaves T-vertices unresolved (cracks): only for tests
        that show the cracks the temporary edges close.
        """
        h, o = self.hierarchy, self.options
        cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
        wanted = np.zeros(h.face_offset[-1], np.bool_)
        camera = np.array(
            [
                intrinsics.fx,
                intrinsics.fy,
                intrinsics.cx,
                intrinsics.cy,
                intrinsics.width,
                intrinsics.height,
                o.tolerance_px,
                o.silhouette_tolerance_px,
                o.frustum_margin,
            ],
            np.float64,
        )
        _select(
            cam_from_world,
            camera,
            h.face_offset,
            h.neighbours,
            h.centre,
            h.radius,
            h.normal,
            self._cone_rad,
            h.error_normal_m,
            h.error_tangent_m,
            wanted,
        )
        step = 1.0 if o.geomorph_frames <= 1 else 1.0 / o.geomorph_frames
        shown = _morph(wanted, self.weight, step, h.face_offset, h.neighbours)
        vertex_weight = np.full(len(h.vertices), -1.0)
        positions = h.vertices.copy()
        count = _place_vertices(
            shown,
            self.weight,
            h.face_offset,
            h.faces,
            h.midpoints,
            h.neighbours,
            h.vertex_parents,
            h.vertex_level,
            h.detail,
            vertex_weight,
            positions,
        )
        tris = np.empty((count, 3), np.int64)
        base = np.empty(count, np.int64)
        bary = np.empty((count, 3, 3), np.float64)
        written = _triangulate(
            shown,
            h.face_offset,
            h.faces,
            h.midpoints,
            h.corner_bary,
            vertex_weight,
            temporary_edges,
            tris,
            base,
            bary,
        )
        tris, base, bary = tris[:written], base[:written], bary[:written]
        used = _compact(tris, len(positions))
        return LodMesh(positions[used], tris, base, bary, int(shown.sum()))


@numba.njit(cache=True, nogil=True)
def _select(cam_from_world, camera, face_offset, neighbours, centre, radius, normal,
            cone, err_n, err_t, wanted):  # fmt: skip
    """Top-down split decisions, then the parent rule (see the module docstring)."""
    fx, fy, cx, cy, w, h, tol, tol_sil, margin = camera
    levels = len(face_offset) - 2
    # Side planes of the frustum through the camera centre (inward unit normals).
    gx0 = (cx + 0.5) / fx * (1.0 + margin)
    gx1 = (w - 0.5 - cx) / fx * (1.0 + margin)
    gy0 = (cy + 0.5) / fy * (1.0 + margin)
    gy1 = (h - 0.5 - cy) / fy * (1.0 + margin)
    planes = np.array([[1.0, 0.0, gx0], [-1.0, 0.0, gx1], [0.0, 1.0, gy0], [0.0, -1.0, gy1]])
    for p in range(4):
        planes[p] /= np.sqrt((planes[p] ** 2).sum())
    eye = -np.ascontiguousarray(cam_from_world[:3, :3].T) @ np.ascontiguousarray(
        cam_from_world[:3, 3]
    )
    near = 1e-3
    fmax = max(fx, fy)
    for level in range(levels):
        lo, hi = face_offset[level], face_offset[level + 1]
        m = hi - lo
        for i in range(m):
            g = lo + i
            if level > 0 and not wanted[face_offset[level - 1] + i % (m // 4)]:
                continue  # this face is not shown: its parent is not split
            c = centre[g]
            r = radius[g]
            cm = cam_from_world
            ccx = cm[0, 0] * c[0] + cm[0, 1] * c[1] + cm[0, 2] * c[2] + cm[0, 3]
            ccy = cm[1, 0] * c[0] + cm[1, 1] * c[1] + cm[1, 2] * c[2] + cm[1, 3]
            ccz = cm[2, 0] * c[0] + cm[2, 1] * c[1] + cm[2, 2] * c[2] + cm[2, 3]
            if ccz + r < near:
                continue
            outside = False
            for p in range(4):
                if planes[p, 0] * ccx + planes[p, 1] * ccy + planes[p, 2] * ccz < -r:
                    outside = True
            if outside:
                continue
            dx, dy, dz = c[0] - eye[0], c[1] - eye[1], c[2] - eye[2]
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            if dist <= r:
                wanted[g] = True  # the camera is inside the sphere: split
                continue
            dx, dy, dz = dx / dist, dy / dist, dz / dist
            n = normal[g]
            cos_nd = n[0] * dx + n[1] * dy + n[2] * dz  # > 0: the face turns away
            spread = cone[g] + np.arcsin(min(1.0, r / dist))
            angle = np.arccos(max(-1.0, min(1.0, cos_nd)))
            if angle + spread < 0.5 * np.pi:
                continue  # every normal below faces away from the eye
            silhouette = (np.pi - angle) + spread >= 0.5 * np.pi
            z = max(ccz - r, near)
            e_n, e_t = err_n[g], err_t[g]
            error_px = fmax / z * np.sqrt(e_n * e_n * (1.0 - cos_nd * cos_nd) + e_t * e_t)
            if error_px > (tol_sil if silhouette else tol):
                wanted[g] = True
    _parent_rule(wanted, face_offset, neighbours)


@numba.njit(cache=True, nogil=True)
def _parent_rule(split, face_offset, neighbours):
    """Split the parents of the edge neighbours of every split face, from the finest
    split level up, so that shown neighbours differ by at most one level."""
    levels = len(face_offset) - 2
    for level in range(levels - 1, 0, -1):
        lo, hi = face_offset[level], face_offset[level + 1]
        m_parent = (hi - lo) // 4
        below = face_offset[level - 1]
        for i in range(hi - lo):
            if not split[lo + i]:
                continue
            for k in range(3):
                nb = neighbours[lo + i, k]
                if nb >= 0:
                    split[below + nb % m_parent] = True


@numba.njit(cache=True, nogil=True)
def _morph(wanted, weight, step, face_offset, neighbours):
    """Advance the geomorph weights and return the faces shown split: the wanted ones,
    and those still morphing out. A face merges (its weight falls) only once none of
    its children is split, so a merge runs from the finest level up."""
    levels = len(face_offset) - 2
    shown = np.zeros(len(wanted), np.bool_)
    for level in range(levels - 1, -1, -1):
        lo, hi = face_offset[level], face_offset[level + 1]
        m = hi - lo
        for i in range(m):
            g = lo + i
            if wanted[g]:
                weight[g] = min(1.0, weight[g] + step)
            elif weight[g] > 0.0:
                busy = False
                if level + 1 < levels:
                    child0 = face_offset[level + 1] + i
                    for k in range(4):
                        if shown[child0 + k * m]:
                            busy = True
                if not busy:
                    weight[g] = max(0.0, weight[g] - step)
            shown[g] = wanted[g] or weight[g] > 0.0
    # A face held by a split child is shown even at weight 0 (its parent too).
    for level in range(levels - 1, 0, -1):
        lo, hi = face_offset[level], face_offset[level + 1]
        m_parent = (hi - lo) // 4
        for i in range(hi - lo):
            if shown[lo + i]:
                shown[face_offset[level - 1] + i % m_parent] = True
    _parent_rule(shown, face_offset, neighbours)
    # Faces forced by the parent rule start at weight 0 and morph in from there.
    return shown


@numba.njit(cache=True, nogil=True)
def _place_vertices(shown, weight, face_offset, faces, midpoints, neighbours,
                    vertex_parents, vertex_level, detail, vertex_weight, positions):  # fmt: skip
    """Weights and geomorphed positions of the shown edge vertices; returns an upper
    bound on the triangles to emit. ``vertex_weight`` is -1 where a vertex is not
    shown; base vertices are always shown at weight 1."""
    levels = len(face_offset) - 2
    n = len(vertex_level)
    for v in range(n):
        if vertex_level[v] == 0:
            vertex_weight[v] = 1.0
    triangles = 0
    for level in range(levels + 1):
        lo, hi = face_offset[level], face_offset[level + 1]
        m = hi - lo
        for i in range(m):
            g = lo + i
            exists = level == 0 or shown[face_offset[level - 1] + i % (m // 4)]
            if not exists:
                continue
            if level == levels or not shown[g]:
                triangles += 4  # a leaf: at most four triangles through its edge vertices
            if level == levels or not shown[g]:
                continue
            for k in range(3):
                v = midpoints[g, k]
                if weight[g] > vertex_weight[v]:
                    vertex_weight[v] = weight[g]
    # Vertices are numbered level by level, so parents are placed before children.
    for v in range(n):
        if vertex_level[v] == 0 or vertex_weight[v] < 0.0:
            continue
        a, b = vertex_parents[v, 0], vertex_parents[v, 1]
        for x in range(3):
            positions[v, x] = (
                0.5 * (positions[a, x] + positions[b, x]) + vertex_weight[v] * detail[v, x]
            )
    return triangles


@numba.njit(cache=True, nogil=True)
def _triangulate(shown, face_offset, faces, midpoints, corner_bary, vertex_weight,
                 temporary_edges, tris, base, bary):  # fmt: skip
    """Emit every shown leaf face, cut through its shown edge vertices."""
    levels = len(face_offset) - 2
    m0 = face_offset[1]
    t = 0
    corner = np.empty((6, 3))
    ids = np.empty(6, np.int64)
    flags = np.zeros(3, np.bool_)
    for level in range(levels + 1):
        lo, hi = face_offset[level], face_offset[level + 1]
        m = hi - lo
        for i in range(m):
            g = lo + i
            if level > 0 and not shown[face_offset[level - 1] + i % (m // 4)]:
                continue
            if level < levels and shown[g]:
                continue
            # Slots 0..2 the corners, 3..5 the edge vertices of edges 01, 12, 20.
            for k in range(3):
                ids[k] = faces[g, k]
                for x in range(3):
                    corner[k, x] = corner_bary[g, k, x]
            on = 0
            flags[:] = False
            if level < levels and temporary_edges:
                for k in range(3):
                    v = midpoints[g, k]
                    if vertex_weight[v] >= 0.0:
                        flags[k] = True
                        on += 1
                        ids[3 + k] = v
                        for x in range(3):
                            corner[3 + k, x] = 0.5 * (
                                corner_bary[g, k, x] + corner_bary[g, (k + 1) % 3, x]
                            )
            if on == 0:
                t = _emit(tris, base, bary, t, ids, corner, 0, 1, 2, i % m0)
            elif on == 3:
                t = _emit(tris, base, bary, t, ids, corner, 0, 3, 5, i % m0)
                t = _emit(tris, base, bary, t, ids, corner, 3, 1, 4, i % m0)
                t = _emit(tris, base, bary, t, ids, corner, 5, 4, 2, i % m0)
                t = _emit(tris, base, bary, t, ids, corner, 3, 4, 5, i % m0)
            elif on == 1:
                k = 0 if flags[0] else (1 if flags[1] else 2)
                a, b, c = k, (k + 1) % 3, (k + 2) % 3
                t = _emit(tris, base, bary, t, ids, corner, a, 3 + k, c, i % m0)
                t = _emit(tris, base, bary, t, ids, corner, 3 + k, b, c, i % m0)
            else:
                k = 0 if not flags[0] else (1 if not flags[1] else 2)  # the plain edge
                a, b, c = k, (k + 1) % 3, (k + 2) % 3
                mb, mc = 3 + (k + 1) % 3, 3 + (k + 2) % 3  # on edges (b, c) and (c, a)
                t = _emit(tris, base, bary, t, ids, corner, mb, c, mc, i % m0)
                t = _emit(tris, base, bary, t, ids, corner, a, b, mb, i % m0)
                t = _emit(tris, base, bary, t, ids, corner, a, mb, mc, i % m0)
    return t


@numba.njit(cache=True, nogil=True)
def _compact(tris, n):
    """Renumber ``tris`` in place to the vertices it uses; returns those vertices' old
    ids, in order."""
    index = np.full(n, -1, np.int64)
    count = 0
    for t in range(tris.shape[0]):
        for k in range(3):
            v = tris[t, k]
            if index[v] < 0:
                index[v] = count
                count += 1
    used = np.empty(count, np.int64)
    for v in range(n):
        if index[v] >= 0:
            used[index[v]] = v
    for t in range(tris.shape[0]):
        for k in range(3):
            tris[t, k] = index[tris[t, k]]
    return used


@numba.njit(cache=True, nogil=True, inline="always")
def _emit(tris, base, bary, t, ids, corner, p, q, r, base_face):
    tris[t, 0], tris[t, 1], tris[t, 2] = ids[p], ids[q], ids[r]
    base[t] = base_face
    for x in range(3):
        bary[t, 0, x] = corner[p, x]
        bary[t, 1, x] = corner[q, x]
        bary[t, 2, x] = corner[r, x]
    return t + 1
