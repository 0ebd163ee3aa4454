"""Mesh clean-up, and the base mesh with subdivision connectivity (Wood et al. Sec. 2, 5.2).

The base mesh K0 is a quadric decimation of the merged mesh (topology preserved). Each of
r levels of 4-to-1 subdivision adds one vertex per edge; the new vertex starts at the
edge's midpoint and is snapped onto the merged surface by casting a ray along the
interpolated normal (closest point where the ray misses or a snap would flip a face).
Every vertex born on an edge records the edge's two end points: the lazy-wavelet
hierarchy of the level-of-detail renderer. Every finest vertex records a base face and
its barycentric coordinates there: where the surface light field's grid points live.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from rigs import unique_edges

from ._errors import ReconstructError
from ._unfold import facing, polish, unfold

__all__ = [
    "SubdivisionMesh",
    "base_mesh_quality",
    "encode_subdivision_npz",
    "read_subdivision_npz",
    "build_base_mesh",
    "clean_mesh",
    "decimate",
    "subdivide_snapped",
    "vertex_normals",
]


def _scene(vertices: np.ndarray, faces: np.ndarray):
    """An open3d ray-casting scene of a triangle mesh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    return scene


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3)."""
    fn = _face_normals(vertices, faces)
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], fn)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(length > 0, length, 1.0)


def _largest_component(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, int]:
    """The faces of the largest vertex-connected component (by faces), and how many
    other components there were."""
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices, num_vertices))
    count, labels = connected_components(graph, directed=False)
    face_labels = labels[faces[:, 0]]
    sizes = np.bincount(face_labels)
    return faces[face_labels == sizes.argmax()], int(np.count_nonzero(sizes) - 1)


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, *, max_hole_edges: int = 3000):
    """Largest connected component, small holes closed, non-manifold parts repaired.

    Returns
    -------
    vertices (n, 3) float64, faces (m, 3) int64, and a dict of what was done.
    """
    import pymeshlab

    kept, others = _largest_component(faces, len(vertices))
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=kept.astype(np.int32)))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_unreferenced_vertices()
    before = ms.current_mesh().face_number()
    try:
        ms.meshing_close_holes(maxholesize=max_hole_edges)
    except pymeshlab.PyMeshLabException:  # nothing to close, or a hole it cannot close
        pass
    added = ms.current_mesh().face_number() - before
    # Splitting non-manifold vertices leaves coincident copies, and closing holes can
    # then make faces between a vertex and its copy: zero area, no normal; and a closed
    # hole can touch another at one vertex (non-manifold again).
    ms.meshing_remove_null_faces()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_unreferenced_vertices()
    mesh = ms.current_mesh()
    out_v = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    out_f = np.asarray(mesh.face_matrix(), dtype=np.int64)
    # The repairs cut fans and slivers loose (a dozen pieces of 4 to 60 faces on the
    # simulated gantry's blob): each would become a speck of the base mesh.
    repaired = len(out_f)
    out_f, loose = _largest_component(out_f, len(out_v))
    used = np.unique(out_f)
    remap = np.full(len(out_v), -1, np.int64)
    remap[used] = np.arange(len(used))
    report = {
        "components_removed": others + loose,
        "faces_in_other_components": int(len(faces) - len(kept) + repaired - len(out_f)),
        "faces_added_closing_holes": int(added),
    }
    return out_v[used], remap[out_f], report


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int):
    """Quadric edge-collapse decimation, topology and boundaries preserved."""
    import pymeshlab

    # Quadric decimation is not scale invariant in practice (its quadrics of sub-
    # millimetre edges in metres underflow its thresholds): decimate at a scale where the
    # object is about 100 units across, then scale back.
    centre = vertices.mean(axis=0)
    scale = 100.0 / max(float(np.linalg.norm(np.ptp(vertices, axis=0))), 1e-12)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(
            vertex_matrix=(vertices - centre) * scale, face_matrix=faces.astype(np.int32)
        )
    )
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), preservetopology=True, preservenormal=True, qualitythr=0.3
    )
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    mesh = ms.current_mesh()
    out = np.asarray(mesh.vertex_matrix(), np.float64) / scale + centre
    return out, np.asarray(mesh.face_matrix(), np.int64)


@dataclass(frozen=True)
class SubdivisionMesh:
    """A base mesh and its r levels of snapped 4-to-1 subdivision.

    Attributes
    ----------
    vertices : list of (n_l, 3) float64
        Per level; level l's first n_{l-1} vertices are level l-1's, unchanged.
    faces : list of (m_l, 3) int64
        Per level; ``m_l = 4**l * m_0``.
    parents : list of (n_l - n_{l-1}, 2) int64
        For levels 1..r: the edge end points (in level l-1) of every vertex born at l.
    base_face : (n_r,) int64
        A base face containing each finest vertex.
    base_bary : (n_r, 3) float64
        Its barycentric coordinates in that base face.
    snapped_by_ray : int
    snapped_by_closest : int
    repairs : dict
        What the construction mended: K0's folds (:func:`reconstruct._unfold.unfold`'s
        report) and, per level 1..r, the new vertices left at their edge midpoints
        (``midpoints``) because every place on the surface folded a face, and those
        moved to face the surface's way (``polished``, :func:`reconstruct._unfold.polish`).
    """

    vertices: list
    faces: list
    parents: list
    base_face: np.ndarray
    base_bary: np.ndarray
    snapped_by_ray: int
    snapped_by_closest: int
    repairs: dict = field(default_factory=dict)


def subdivide_snapped(
    base_vertices: np.ndarray,
    base_faces: np.ndarray,
    surface_vertices: np.ndarray,
    surface_faces: np.ndarray,
    levels: int,
) -> SubdivisionMesh:
    """r levels of 4-to-1 subdivision with new vertices snapped onto a surface.

    Parameters
    ----------
    base_vertices : (n0, 3), base_faces : (m0, 3)
        K0.
    surface_vertices, surface_faces
        The merged mesh to snap onto.
    levels : int
        r.
    """
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(surface_vertices.astype(np.float32)),
        o3d.core.Tensor(surface_faces.astype(np.uint32)),
    )
    vertices = [np.asarray(base_vertices, np.float64)]
    faces = [np.asarray(base_faces, np.int64)]
    parents = []
    n0 = len(base_vertices)
    # Base face and barycentrics of every vertex: base vertices take a face they are in.
    base_face = np.zeros(n0, np.int64)
    base_bary = np.zeros((n0, 3))
    for k in range(3):
        base_face[base_faces[:, k]] = np.arange(len(base_faces))
    for k in range(3):
        sel = base_faces[base_face, k] == np.arange(n0)
        base_bary[sel, k] = 1.0
    face_bary = base_bary[base_faces] * 0  # (m, 3 corners, 3): corners' bary in their base face
    face_bary[:, 0, 0] = face_bary[:, 1, 1] = face_bary[:, 2, 2] = 1.0
    face_base = np.arange(len(base_faces))
    by_ray = by_closest = 0
    midpoints, polished = [], []
    # The surface's normal where every vertex lies (K0's: at its closest point).
    landed = scene.compute_closest_points(o3d.core.Tensor(vertices[0].astype(np.float32)))
    surface_normals = landed["primitive_normals"].numpy().astype(np.float64)
    for _level in range(levels):
        v, f = vertices[-1], faces[-1]
        unique, inverse = unique_edges(f)
        inverse = inverse.reshape(3, -1).T  # (m, 3): new vertex of edges (01, 12, 20)
        n = len(v)
        new_ids = n + np.arange(len(unique))
        normals = vertex_normals(v, f)
        mid = (v[unique[:, 0]] + v[unique[:, 1]]) / 2
        direction = normals[unique[:, 0]] + normals[unique[:, 1]]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        edge_len = np.linalg.norm(v[unique[:, 0]] - v[unique[:, 1]], axis=1)
        snapped, ray_ok, snapped_normals = _snap(scene, mid, direction, edge_len)
        by_ray += int(ray_ok.sum())
        by_closest += int((~ray_ok).sum())
        v_new = np.vstack([v, snapped])
        e01, e12, e20 = (new_ids[inverse[:, k]] for k in range(3))
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        f_new = np.concatenate(
            [
                np.stack([a, e01, e20], 1),
                np.stack([e01, b, e12], 1),
                np.stack([e20, e12, c], 1),
                np.stack([e01, e12, e20], 1),
            ]
        )
        # Fold guard: a snapped child face must agree with its parent or the surface.
        v_flat = np.vstack([v, mid])
        surface_normals = np.vstack([surface_normals, snapped_normals])
        closest = scene.compute_closest_points(o3d.core.Tensor(mid.astype(np.float32)))
        fallback = (
            np.vstack([v, closest["points"].numpy().astype(np.float64)]),
            np.vstack([surface_normals[:n], closest["primitive_normals"].numpy()]),
        )
        # Where the ray missed, the snap is the closest point already.
        fallback[0][n:][~ray_ok] = snapped[~ray_ok]
        put_back = _unflip(v_new, v_flat, f_new, n, surface_normals, fallback)
        # Back at its midpoint a vertex is off the surface: it faces along its edge's
        # interpolated normal.
        surface_normals[put_back] = direction[put_back[n:]]
        midpoints.append(int(put_back.sum()))
        polished.append(polish(v_new, f_new, n, scene))
        # Barycentrics of the new vertices in their base face, through the parent face.
        fb = face_bary
        m01, m12, m20 = (
            (fb[:, 0] + fb[:, 1]) / 2,
            (fb[:, 1] + fb[:, 2]) / 2,
            (fb[:, 2] + fb[:, 0]) / 2,
        )
        bary_new = np.zeros((len(unique), 3))
        face_of_new = np.zeros(len(unique), np.int64)
        for k, m in enumerate((m01, m12, m20)):
            bary_new[inverse[:, k]] = m
            face_of_new[inverse[:, k]] = face_base
        base_bary = np.vstack([base_bary, bary_new])
        base_face = np.concatenate([base_face, face_of_new])
        face_bary = np.concatenate(
            [
                np.stack([fb[:, 0], m01, m20], 1),
                np.stack([m01, fb[:, 1], m12], 1),
                np.stack([m20, m12, fb[:, 2]], 1),
                np.stack([m01, m12, m20], 1),
            ]
        )
        face_base = np.tile(face_base, 4)
        vertices.append(v_new)
        faces.append(f_new)
        parents.append(unique)
    return SubdivisionMesh(
        vertices, faces, parents, base_face, base_bary, by_ray, by_closest,
        repairs={"midpoints": midpoints, "polished": polished},
    )  # fmt: skip


def _snap(scene, points, directions, edge_len):
    """Snap points onto the scene along +-direction (nearest hit within an edge length);
    closest point where neither ray hits close enough.

    Returns
    -------
    snapped : (n, 3) float64
    by_ray : (n,) bool
    normals : (n, 3) float64
        The surface's unit normal where each point landed.
    """
    rays = np.concatenate(
        [np.concatenate([points, directions], 1), np.concatenate([points, -directions], 1)]
    ).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t = hits["t_hit"].numpy().reshape(2, -1).copy()
    hit_normals = hits["primitive_normals"].numpy().reshape(2, -1, 3).astype(np.float64)
    # Only a surface facing the same way counts: in thin parts (a bunny's ears) the nearer
    # hit along the normal can be the far side, and snapping there folds the mesh.
    facing = np.einsum("kij,ij->ki", hit_normals, directions)
    t[facing <= 0] = np.inf
    forward = t[0] <= t[1]
    dist = np.where(forward, t[0], t[1]).astype(np.float64)
    sign = np.where(forward, 1.0, -1.0)
    ok = np.isfinite(dist) & (dist <= edge_len)
    out = points.copy()
    out[ok] = points[ok] + (sign[ok] * dist[ok])[:, None] * directions[ok]
    normals = np.where(forward[:, None], hit_normals[0], hit_normals[1])
    if np.any(~ok):
        closest = scene.compute_closest_points(o3d.core.Tensor(points[~ok].astype(np.float32)))
        out[~ok] = closest["points"].numpy()
        normals[~ok] = closest["primitive_normals"].numpy()
    return out, ok, normals


def _vertex_faces(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces around every vertex as CSR: vertex k's are ``face_ids[start[k]:start[k + 1]]``."""
    corners = faces.ravel()
    order = np.argsort(corners, kind="stable")
    start = np.searchsorted(corners[order], np.arange(num_vertices + 1))
    return start, order // 3


def _faces_around(vertices: np.ndarray, start: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
    """The distinct faces that have one of ``vertices`` as a corner."""
    lo, counts = start[vertices], start[vertices + 1] - start[vertices]
    # Each vertex's run lo .. lo + count - 1, all runs in one arange.
    slots = np.repeat(lo - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
    return np.unique(face_ids[slots])


def _unflip(
    v_new: np.ndarray,
    v_flat: np.ndarray,
    faces: np.ndarray,
    first_new: int,
    surface_normals: np.ndarray,
    fallback: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Move the new vertices of folded or degenerate faces to their fallback place on
    the surface, then back to their edge midpoints, until no face is folded; updates
    ``v_new`` and ``surface_normals`` and returns which vertices ended at their
    midpoints, (n,) bool.

    A face is folded when its normal opposes both its unsnapped one (its parent's) and
    the surface's normals at its corners (``surface_normals``, (n, 3), where each vertex
    landed). Either agreement will do: a base face across the rim of a thin part (a
    bunny's ear) has children that wrap round the rim, each turned far from its parent
    and agreeing with the surface under it; and a face whose new vertices are all back
    at their midpoints lies in its parent's plane, so this ends. ``fallback`` (positions
    and normals, (n, 3) each) is a second place on the surface to try first (the closest
    point where the ray along the normal landed), so fewer vertices leave the surface.

    Each pass looks only at the faces around what the pass before moved, and a vertex
    moves at most twice: the cost is the faces around the moved vertices, not a sweep of
    the whole level per pass (the bunny's level 4 had taken 16,000 sweeps).
    """
    start, face_ids = _vertex_faces(faces, len(v_new))
    # 0: where it was snapped; 1: at its fallback; 2: back at its midpoint.
    stage = np.zeros(len(v_new), np.int8)
    if fallback is None:
        stage[first_new:] = 1
    else:
        same = np.all(fallback[0][first_new:] == v_new[first_new:], axis=1)
        stage[first_new:][same] = 1  # the fallback is where it is already
    todo = np.arange(len(faces))
    while len(todo):
        f = faces[todo]
        n_snap = _face_normals(v_new, f)
        n_flat = _face_normals(v_flat, f)
        area = np.linalg.norm(n_snap, axis=1)
        # A corner back at its midpoint is off the surface: its normal there does not
        # say which way the face should face, the parent's test stands for it.
        on_surface = stage[f] < 2
        reference = np.einsum("ij,ijk->ik", on_surface, surface_normals[f])
        folded = (np.einsum("ij,ij->i", n_snap, n_flat) <= 0) & (
            np.einsum("ij,ij->i", n_snap, reference) <= 0
        )
        bad = folded | (area <= 1e-14)
        culprits = np.unique(f[bad])
        culprits = culprits[(culprits >= first_new) & (stage[culprits] < 2)]
        if len(culprits) == 0:
            break
        to_fallback = culprits[stage[culprits] == 0]
        to_middle = culprits[stage[culprits] == 1]
        if fallback is not None:
            v_new[to_fallback] = fallback[0][to_fallback]
            surface_normals[to_fallback] = fallback[1][to_fallback]
        v_new[to_middle] = v_flat[to_middle]
        stage[culprits] += 1
        todo = _faces_around(culprits, start, face_ids)
    return stage == 2


def build_base_mesh(
    vertices: np.ndarray, faces: np.ndarray, *, base_faces: int = 1000, levels: int = 4
) -> SubdivisionMesh:
    """Decimate the merged mesh to K0 and subdivide it r times onto the merged surface.

    Parameters
    ----------
    vertices : (n, 3) float64, faces : (m, 3) int64
        The merged (cleaned) mesh.
    base_faces : int
        Target face count of K0.
    levels : int
        r, levels of 4-to-1 subdivision.

    Raises
    ------
    ReconstructError
        When decimation or subdivision leaves degenerate faces.
    """
    if base_faces < 4:
        raise ReconstructError(f"basemesh: base_faces: expected at least 4, found {base_faces}")
    if not 0 <= levels <= 8:
        raise ReconstructError(f"basemesh: levels: expected 0 to 8, found {levels}")
    base_v, base_f = decimate(vertices, faces, base_faces)
    base_v, base_f, unfolded = unfold(base_v, base_f, _scene(vertices, faces))
    result = subdivide_snapped(base_v, base_f, vertices, faces, levels)
    for level, (v, f) in enumerate(zip(result.vertices, result.faces, strict=True)):
        area = np.linalg.norm(_face_normals(v, f), axis=1)
        degenerate = int(np.sum(area <= 1e-9 * np.median(area)))
        if degenerate:
            raise ReconstructError(f"basemesh: {degenerate} degenerate faces at level {level}")
    result.repairs["base"] = unfolded
    return result


def base_mesh_quality(
    mesh: SubdivisionMesh,
    surface_vertices: np.ndarray,
    surface_faces: np.ndarray,
    *,
    max_angle_deg: float = 60.0,
    samples: int = 200_000,
    seed: int = 0,
) -> dict:
    """How well the finest level follows the surface it was snapped onto.

    Returns
    -------
    dict
        ``mean_two_sided_mm`` (mean of the finest faces' centroid-to-surface and a sample
        of the surface's vertices-to-finest distances), ``max_two_sided_mm``,
        ``normals_within_pct`` (finest faces whose normal is within ``max_angle_deg`` of
        the surface's normals under them: the mean of the surface's normals at the
        closest points of seven samples of the face, so that a face across a sharp rim
        is judged by both sides), ``flipped_pct`` and ``flipped_faces`` (beyond 90
        degrees).
    """
    v, f = mesh.vertices[-1], mesh.faces[-1]
    surface = _scene(surface_vertices, surface_faces)
    cos = facing(surface, v, f)
    centroids = v[f].mean(axis=1)
    closest = surface.compute_closest_points(o3d.core.Tensor(centroids.astype(np.float32)))
    d_mesh = np.linalg.norm(closest["points"].numpy() - centroids, axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(surface_vertices), min(samples, len(surface_vertices)), replace=False)
    d_surface = np.abs(
        _scene(v, f)
        .compute_distance(o3d.core.Tensor(surface_vertices[pick].astype(np.float32)))
        .numpy()
    )
    return {
        "mean_two_sided_mm": round(500 * (float(d_mesh.mean()) + float(d_surface.mean())), 4),
        "max_two_sided_mm": round(1000 * max(float(d_mesh.max()), float(d_surface.max())), 3),
        "normals_within_pct": round(
            100 * float(np.mean(cos >= np.cos(np.radians(max_angle_deg)))), 3
        ),
        "flipped_pct": round(100 * float(np.mean(cos < 0)), 3),
        "flipped_faces": int(np.sum(cos < 0)),
    }


def encode_subdivision_npz(mesh: SubdivisionMesh) -> bytes:
    """``reconstruct/subdiv.npz`` (schema 1; docs/reconstruct.md documents its arrays)."""
    import io

    arrays = {
        "schema": np.array(1),
        "levels": np.array(len(mesh.faces) - 1),
        "base_face": mesh.base_face.astype(np.int32),
        "base_bary": mesh.base_bary.astype(np.float64),
    }
    for level, (v, f) in enumerate(zip(mesh.vertices, mesh.faces, strict=True)):
        arrays[f"vertices_{level}"] = v.astype(np.float64)
        arrays[f"faces_{level}"] = f.astype(np.int32)
        if level > 0:
            arrays[f"parents_{level}"] = mesh.parents[level - 1].astype(np.int32)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def read_subdivision_npz(path) -> SubdivisionMesh:
    """Read ``reconstruct/subdiv.npz`` written by :func:`encode_subdivision_npz`.

    Raises
    ------
    ReconstructError
        Naming the file and what is missing or inconsistent.
    """
    import zipfile
    import zlib
    from pathlib import Path

    path = Path(path)
    try:
        return _read_subdivision(path)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise ReconstructError(
            f"{path}: cannot read as .npz, damaged or cut short ({exc}); write it again with "
            "slf-reconstruct SESSION basemesh --force"
        ) from None


def _read_subdivision(path):
    data = np.load(path)
    with data:
        if "schema" not in data or int(data["schema"]) != 1:
            found = int(data["schema"]) if "schema" in data else "none"
            raise ReconstructError(f"{path}: schema: expected 1, found {found}")
        if "levels" not in data:
            raise ReconstructError(f"{path}: missing array 'levels'")
        levels = int(data["levels"])
        required = ["base_face", "base_bary"]
        required += [f"{kind}_{k}" for k in range(levels + 1) for kind in ("vertices", "faces")]
        required += [f"parents_{k}" for k in range(1, levels + 1)]
        missing = [name for name in required if name not in data.files]
        if missing:
            raise ReconstructError(f"{path}: missing array {', '.join(map(repr, missing))}")
        vertices = [np.asarray(data[f"vertices_{k}"]) for k in range(levels + 1)]
        faces = [np.asarray(data[f"faces_{k}"], np.int64) for k in range(levels + 1)]
        parents = [np.asarray(data[f"parents_{k}"], np.int64) for k in range(1, levels + 1)]
        base_face = np.asarray(data["base_face"], np.int64)
        base_bary = np.asarray(data["base_bary"])
    for k in range(1, levels + 1):
        if len(faces[k]) != 4 * len(faces[k - 1]) or len(vertices[k]) != len(vertices[k - 1]) + len(
            parents[k - 1]
        ):
            raise ReconstructError(f"{path}: level {k} is not a 4-to-1 subdivision of {k - 1}")
    if len(base_face) != len(vertices[-1]) or base_bary.shape != (len(vertices[-1]), 3):
        raise ReconstructError(
            f"{path}: base_face/base_bary: expected {len(vertices[-1])} rows, found "
            f"{len(base_face)}/{len(base_bary)}"
        )
    return SubdivisionMesh(vertices, faces, parents, base_face, base_bary, -1, -1)
