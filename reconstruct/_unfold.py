"""Folds in the base mesh K0, undone where they are.

Quadric decimation down to a thousand faces folds a few faces over their neighbours where
the surface turns sharply (a bunny's ears, the fold under its chin): a cluster of slivers
around a vertex, some facing inwards. A snapped child inherits its parent's orientation,
so every finest face below a folded face of K0 faces inwards too and no later level can
mend it. Here each face of K0 is judged against the surface it stands for, by the
surface's normals at the closest points of a few samples of the face, and a folded face
is mended in place, the cheapest way that works:

1. a corner moved onto the surface at the centre of its ring of neighbours (a corner that
   pokes through its neighbours folds two or three faces at once);
2. an edge flipped;
3. the faces around it cut out and the hole, a disc, filled by a fan from one new vertex
   on the surface (one ring of faces around the folded one, then two).

Then every vertex of K0 is moved onto the surface (decimation leaves them off it) unless
that folds a face.

Each is kept only if every face it makes faces the surface's way. K0 is small (hundreds
to a few thousand faces) and its folds few, so this is plain Python over its faces.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

__all__ = ["facing", "unfold"]

# Barycentric samples of a face: its centroid and six points towards its corners and
# edges, so that a face lying across a rim is judged by both sides.
_SAMPLES = np.array(
    [[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [1, 2, 2], [2, 1, 2], [2, 2, 1]], np.float64
)
_SAMPLES /= _SAMPLES.sum(axis=1, keepdims=True)
# A face is folded when the surface's normals under it oppose its own on average by more
# than this (cosine): across a thin part's rim they average out near 0, a fold is near -1.
FOLDED_COS = -0.25


def facing(scene, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Mean cosine between each face's normal and the surface's normals at the closest
    points of its samples, (m,) float64; -1 for a face without area.

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
        The surface.
    vertices : (n, 3) float64, faces : (m, 3) int64
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    points = np.einsum("sk,mkd->msd", _SAMPLES, tri).reshape(-1, 3)
    closest = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    surface = closest["primitive_normals"].numpy().reshape(len(faces), len(_SAMPLES), 3)
    cos = np.einsum("msd,md->m", surface, normal) / len(_SAMPLES)
    return np.where(length > 0, cos / np.maximum(length, 1e-300), -1.0)


class _Mesh:
    """K0 under repair: vertices that only grow, faces that can die."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, scene):
        self.v = [np.asarray(p, np.float64) for p in vertices]
        self.f = [list(map(int, t)) for t in faces]
        self.alive = [True] * len(self.f)
        self.scene = scene

    def positions(self) -> np.ndarray:
        return np.asarray(self.v)

    def live(self) -> list[int]:
        return [k for k, a in enumerate(self.alive) if a]

    def around(self, vertex: int) -> list[int]:
        return [k for k in self.live() if vertex in self.f[k]]

    def good(self, faces: list[list[int]]) -> bool:
        return bool(np.all(facing(self.scene, self.positions(), faces) >= FOLDED_COS))

    def on_surface(self, point: np.ndarray) -> np.ndarray:
        closest = self.scene.compute_closest_points(o3d.core.Tensor(point[None].astype(np.float32)))
        return closest["points"].numpy()[0].astype(np.float64)


def unfold(
    vertices: np.ndarray, faces: np.ndarray, scene, *, max_passes: int = 10
) -> tuple[np.ndarray, np.ndarray, dict]:
    """K0 with its folded faces mended in place.

    Parameters
    ----------
    vertices : (n, 3) float64, faces : (m, 3) int64
        A consistently oriented triangle mesh (K0).
    scene : open3d.t.geometry.RaycastingScene
        The surface K0 stands for (the merged mesh).

    Returns
    -------
    vertices (n', 3), faces (m', 3), and a dict: ``folded_before``, how many were mended
    by ``moves``, ``flips`` and ``fans``, and ``folded_after`` (what none could mend).
    """
    mesh = _Mesh(vertices, faces, scene)
    report = {"folded_before": 0, "moves": 0, "flips": 0, "fans": 0, "folded_after": 0}
    for attempt in range(max_passes):
        live = mesh.live()
        cos = facing(scene, mesh.positions(), [mesh.f[k] for k in live])
        folded = [k for k, c in zip(live, cos, strict=True) if c < FOLDED_COS]
        if attempt == 0:
            report["folded_before"] = len(folded)
        mended = False
        for k in folded:
            if not mesh.alive[k] or mesh.good([mesh.f[k]]):
                continue  # gone, or mended with a neighbour
            for name, mend in (("moves", _move), ("flips", _flip), ("fans", _fan)):
                if mend(mesh, k):
                    report[name] += 1
                    mended = True
                    break
        if not mended:
            break
    live = np.asarray([mesh.f[k] for k in mesh.live()], np.int64)
    v = _onto_surface(mesh.positions(), live, scene)
    report["folded_after"] = int(np.sum(facing(scene, v, live) < FOLDED_COS))
    used = np.unique(live)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[live], report


def _onto_surface(v: np.ndarray, faces: np.ndarray, scene) -> np.ndarray:
    """K0's vertices moved to their closest points on the surface, except where that
    folds a face: quadric decimation places them off it (0.2 to 0.4 mm at a bunny's ear
    tips), and the finest faces beside a vertex off the surface tilt away from it."""
    closest = scene.compute_closest_points(o3d.core.Tensor(v.astype(np.float32)))
    moved = closest["points"].numpy().astype(np.float64)
    before = facing(scene, v, faces) >= FOLDED_COS
    after = facing(scene, moved, faces) >= FOLDED_COS
    keep = np.ones(len(v), bool)
    keep[np.unique(faces[before & ~after])] = False  # corners of faces the move folds
    out = v.copy()
    out[keep] = moved[keep]
    return out


def _move(mesh: _Mesh, k: int) -> bool:
    """A corner of face k moved to the surface at the centre of its ring, or to the
    centre itself, if every face around it then faces the surface's way."""
    for a in mesh.f[k]:
        around = mesh.around(a)
        ring = sorted({x for j in around for x in mesh.f[j]} - {a})
        centre = np.mean([mesh.v[x] for x in ring], axis=0)
        old = mesh.v[a]
        for target in (mesh.on_surface(centre), centre):
            mesh.v[a] = target
            if mesh.good([mesh.f[j] for j in around]):
                return True
        mesh.v[a] = old
    return False


def _flip(mesh: _Mesh, k: int) -> bool:
    """One of face k's edges flipped, if both new faces face the surface's way."""
    f = mesh.f
    for side in range(3):
        a, b, c = f[k][side], f[k][(side + 1) % 3], f[k][(side + 2) % 3]
        other = [j for j in mesh.around(a) if j != k and b in f[j]]
        if len(other) != 1:
            continue  # a boundary or non-manifold edge
        j = other[0]
        d = next(x for x in f[j] if x not in (a, b))
        if any(d in f[i] for i in mesh.around(c)):
            continue  # the edge c-d exists already
        # f[k] runs a -> b, so f[j] runs b -> a: (c, a, d) and (c, d, b) keep the
        # orientation.
        new = [[c, a, d], [c, d, b]]
        if mesh.good(new):
            f[k], f[j] = new
            return True
    return False


def _fan(mesh: _Mesh, k: int) -> bool:
    """The faces within one (then two) rings of face k cut out and the hole filled by a
    fan from a new vertex on the surface, if the hole is a disc and every fan face faces
    the surface's way."""
    region = {k}
    for _ in range(2):
        corners = {x for j in region for x in mesh.f[j]}
        region = {j for j in mesh.live() if corners & set(mesh.f[j])}
        loop = _boundary_loop([mesh.f[j] for j in region])
        if loop is None:
            continue
        centre = mesh.on_surface(np.mean([mesh.v[x] for x in loop], axis=0))
        hub = len(mesh.v)
        mesh.v.append(centre)
        # The loop runs as the region's faces do, so each (a, b, hub) keeps their
        # orientation.
        new = [[a, b, hub] for a, b in zip(loop, loop[1:] + loop[:1], strict=True)]
        if mesh.good(new):
            for j in region:
                mesh.alive[j] = False
            mesh.f.extend(new)
            mesh.alive.extend([True] * len(new))
            return True
        mesh.v.pop()
    return False


def _boundary_loop(faces: list[list[int]]) -> list[int] | None:
    """The boundary of a set of faces as one loop of vertices in the faces' orientation,
    or None when the set is not a disc (no boundary, several loops, or a pinch)."""
    directed = {(t[s], t[(s + 1) % 3]) for t in faces for s in range(3)}
    edges = [(a, b) for a, b in directed if (b, a) not in directed]
    vertices = {x for t in faces for x in t}
    undirected = {tuple(sorted(e)) for e in directed}
    if not edges or len(vertices) - len(undirected) + len(faces) != 1:
        return None
    following = {}
    for a, b in edges:
        if a in following:
            return None  # a pinched boundary
        following[a] = b
    loop = [edges[0][0]]
    while following.get(loop[-1]) != loop[0]:
        if loop[-1] not in following:
            return None  # an open chain: faces of opposite orientations meet here
        loop.append(following[loop[-1]])
        if len(loop) > len(edges):
            return None
    return loop if len(loop) == len(edges) else None


def polish(
    vertices: np.ndarray, faces: np.ndarray, first_movable: int, scene, *, rounds: int = 6
) -> int:
    """Move the vertices of faces that oppose the surface under them (``facing`` below
    0) to the surface point nearest the centre of their ring of neighbours, where that
    leaves fewer such faces around them and none without area; in place. Returns how
    many vertices moved.

    What is left for this is small and local: a face of a level that a sub-millimetre
    crease of the merged surface turns against (where a hole's fill meets what the scans
    saw). Only vertices from ``first_movable`` on move, so coarser levels keep theirs.

    Parameters
    ----------
    vertices : (n, 3) float64
        Changed in place.
    faces : (m, 3) int64
    first_movable : int
    scene : open3d.t.geometry.RaycastingScene
    """
    from rigs import unique_edges

    # Screen by the centroid's closest point (one query a face), judge by the samples.
    centroids = vertices[faces].mean(axis=1)
    closest = scene.compute_closest_points(o3d.core.Tensor(centroids.astype(np.float32)))
    normal = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    suspect = np.flatnonzero(
        np.einsum("ij,ij->i", normal, closest["primitive_normals"].numpy())
        < 0.3 * np.linalg.norm(normal, axis=1)
    )
    bad = suspect[facing(scene, vertices, faces[suspect]) < 0]
    if len(bad) == 0:
        return 0
    edges, _ = unique_edges(faces)
    # A move may not squeeze a face to nothing (the base mesh refuses degenerate faces).
    smallest = 1e-6 * float(np.median(np.linalg.norm(normal, axis=1)))
    corners = faces.ravel()
    order = np.argsort(corners, kind="stable")
    start = np.searchsorted(corners[order], np.arange(len(vertices) + 1))
    moved = set()
    for _ in range(rounds):
        movable = np.unique(faces[bad])
        movable = movable[movable >= first_movable]
        if len(movable) == 0:
            break
        # The faces around the movable vertices, and how many of them oppose the surface.
        counts = start[movable + 1] - start[movable]
        slots = np.repeat(start[movable] - np.cumsum(counts) + counts, counts) + np.arange(
            counts.sum()
        )
        around = np.unique(order[slots] // 3)
        cos_before = facing(scene, vertices, faces[around])
        ring_sum = np.zeros((len(vertices), 3))
        ring_count = np.zeros(len(vertices))
        np.add.at(ring_sum, edges[:, 0], vertices[edges[:, 1]])
        np.add.at(ring_sum, edges[:, 1], vertices[edges[:, 0]])
        np.add.at(ring_count, edges.ravel(), 1.0)
        centre = ring_sum[movable] / ring_count[movable, None]
        target = scene.compute_closest_points(o3d.core.Tensor(centre.astype(np.float32)))
        old = vertices[movable].copy()
        vertices[movable] = target["points"].numpy()
        # Keep the moves whose faces got no worse and none squeezed to nothing: per
        # vertex, the faces around it that oppose the surface, before and after.
        for _ in range(3):
            cos = facing(scene, vertices, faces[around])
            tri = vertices[faces[around]]
            area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            worse = np.zeros(len(vertices))
            np.add.at(
                worse,
                faces[around].ravel(),
                np.repeat((cos < 0).astype(float) - (cos_before < 0), 3),
            )
            np.add.at(
                worse, faces[around].ravel(), np.repeat(np.where(area <= smallest, 1e6, 0.0), 3)
            )
            undo = worse[movable] > 0
            if not np.any(undo & np.any(vertices[movable] != old, axis=1)):
                break
            vertices[movable[undo]] = old[undo]
        kept = np.any(vertices[movable] != old, axis=1)
        if not np.any(kept):
            break
        moved.update(movable[kept].tolist())
        bad = around[facing(scene, vertices, faces[around]) < 0]
        if len(bad) == 0:
            break
    return len(moved)
