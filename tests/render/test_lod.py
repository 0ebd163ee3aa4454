"""View-dependent level of detail (Sec. 5.2) on a bumpy sphere with a random field:
the bounds hold, zero tolerance is the uniform mesh, temporary edges close every crack,
neighbours differ by at most one level, and geomorphs move vertices gradually."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest

from estimate import SurfaceLightField
from reconstruct._mesh import subdivide_snapped
from render import SlfScene
from render._lod import LodOptions
from render._views import look_at
from rigs import CameraIntrinsics

CAMERA = CameraIntrinsics(320, 240, 500.0, 500.0, 159.5, 119.5, (-0.06, 0.04, 0.0004, -0.0003, 0))
LEVELS = 4


def _bumpy(vertices: np.ndarray) -> np.ndarray:
    """Points of a sphere of 5 cm pushed out by 8 % bumps."""
    d = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    bump = 1.0 + 0.08 * np.sin(5 * d[:, 0]) * np.cos(4 * d[:, 1]) * np.sin(3 * d[:, 2] + 1)
    return 0.05 * d * bump[:, None]


@pytest.fixture(scope="module")
def scene() -> SlfScene:
    rng = np.random.default_rng(3)
    fine = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=120)
    fine_v = _bumpy(np.asarray(fine.vertices))
    fine_f = np.asarray(fine.triangles, np.int64)
    base = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=4)
    base_v = _bumpy(np.asarray(base.vertices))
    base_f = np.asarray(base.triangles, np.int64)
    mesh = subdivide_snapped(base_v, base_f, fine_v, fine_f, levels=LEVELS)
    resolution = np.full(len(base_f), 6)
    n = int(((resolution + 1) * (resolution + 2) // 2).sum())
    geometry = {
        "base_vertices": base_v,
        "base_faces": base_f,
        "levels": np.array(LEVELS),
        "face_resolution": resolution,
    }
    for level in range(1, LEVELS + 1):
        born = slice(len(mesh.vertices[level - 1]), len(mesh.vertices[level]))
        geometry[f"vertices_{level}"] = mesh.vertices[level][born]
        geometry[f"parents_{level}"] = mesh.parents[level - 1]
    nv = 66  # lumisphere vertices at s = 2
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    q = 2
    field = SurfaceLightField(
        "pfa", 2, normals.astype(np.float32), rng.integers(0, 256, (n, 3)).astype(np.uint8),
        np.zeros(n, bool),
        {"prototypes": rng.normal(0, 0.1, (q, nv, 3)).astype(np.float16),
         "coefficients": rng.integers(0, 256, (n, q)).astype(np.uint8)},
    )  # fmt: skip
    return SlfScene(field, geometry)


def _pose(distance_m: float, azimuth_deg: float = 30.0) -> np.ndarray:
    a = np.radians(azimuth_deg)
    eye = distance_m * np.array([np.cos(a), np.sin(a), 0.4])
    return look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))


def test_error_bounds_hold_the_finest_surface(scene):
    """Every finest vertex below a face lies in that face's sphere, and its offset from
    the face at the same surface parameter within the ellipsoid's two half axes."""
    h = scene.lod_hierarchy()
    rng = np.random.default_rng(0)
    fine = scene.faces[-1]
    fine_bary = h.corner_bary[h.face_offset[LEVELS] :]
    for level in range(LEVELS):
        lo, m = h.face_offset[level], len(scene.faces[level])
        for j in rng.integers(0, len(fine), 200):
            g = lo + j % m
            points = scene.vertices[fine[j]]
            assert np.all(np.linalg.norm(points - h.centre[g], axis=1) <= h.radius[g] + 1e-12)
            local = fine_bary[j] @ np.linalg.inv(h.corner_bary[g])
            offset = points - local @ scene.vertices[scene.faces[level][j % m]]
            along = offset @ h.normal[g]
            across = offset - along[:, None] * h.normal[g]
            assert np.all(np.abs(along) <= h.error_normal_m[g] + 1e-12)
            assert np.all(np.linalg.norm(across, axis=1) <= h.error_tangent_m[g] + 1e-12)
    # Coarser faces carry larger bounds, and the base mesh is far from the surface.
    assert h.error_normal_m[: h.face_offset[1]].max() > 1e-3


def test_zero_tolerance_renders_the_uniform_image(scene):
    pose = _pose(0.2)
    uniform = scene.render(CAMERA, pose)
    state = scene.lod_state(LodOptions(tolerance_px=1e-9, silhouette_tolerance_px=1e-9,
                                       geomorph_frames=0))  # fmt: skip
    lod = scene.render(CAMERA, pose, state)
    np.testing.assert_array_equal(lod.object_mask, uniform.object_mask)
    np.testing.assert_allclose(lod.linear, uniform.linear, atol=2e-5)
    # Back faces and faces outside the view stay coarse even at zero tolerance.
    assert lod.faces_shown < 0.8 * uniform.faces_shown


def test_larger_tolerance_and_distance_show_fewer_faces(scene):
    shown = []
    for distance, tolerance in [(0.15, 0.25), (0.15, 1.0), (0.6, 1.0)]:
        state = scene.lod_state(LodOptions(tolerance, 0.4 * tolerance, geomorph_frames=0))
        shown.append(len(state.update(CAMERA, _pose(distance)).faces))
    assert shown[0] > shown[1] > shown[2]
    assert shown[2] < 0.1 * len(scene.faces[-1])


@pytest.mark.parametrize("azimuth", [0.0, 75.0, 200.0])
def test_temporary_edges_leave_no_crack(scene, azimuth):
    """No background pixel inside the silhouette; without the temporary edges the
    T-vertices of finer neighbours open cracks (so the check can fail)."""
    pose = _pose(0.18, azimuth)
    inner = cv2.erode(scene.pass1(CAMERA, pose).object_mask.astype(np.uint8),
                      np.ones((3, 3), np.uint8)).astype(bool)  # fmt: skip
    holes = {}
    for closed in (True, False):
        state = scene.lod_state(LodOptions(0.5, 0.2, geomorph_frames=0))
        mesh = state.update(CAMERA, pose, temporary_edges=closed)
        holes[closed] = int((~scene.pass1(CAMERA, pose, mesh).object_mask & inner).sum())
    assert holes[True] == 0
    assert holes[False] > 10


def _levels_shown(scene, state, pose):
    """Per base-mesh position, the level of every shown leaf, via the split flags."""
    from render._lod import _morph

    h = state.hierarchy
    state.update(CAMERA, pose)
    return h, _morph(np.zeros_like(state.weight, bool), state.weight.copy(), 0.0,
                     h.face_offset, h.neighbours)  # fmt: skip


def test_parent_rule_neighbours_differ_by_at_most_one_level(scene):
    state = scene.lod_state(LodOptions(0.3, 0.1, geomorph_frames=0))
    h, shown = _levels_shown(scene, state, _pose(0.15))
    checked = 0
    for level in range(1, LEVELS):
        lo, hi = h.face_offset[level], h.face_offset[level + 1]
        m_parent = (hi - lo) // 4
        for i in np.flatnonzero(shown[lo:hi]):
            for nb in h.neighbours[lo + i]:
                # The neighbour exists: its parent is split.
                assert shown[h.face_offset[level - 1] + nb % m_parent]
                checked += 1
    assert checked > 100


def test_geomorphs_move_vertices_a_step_at_a_time(scene):
    """Coming closer, new vertices start at their parents' midpoint and reach their true
    place over ``geomorph_frames`` frames; faces no longer needed merge level by level,
    ``geomorph_frames`` each, and the settled mesh is the instant one."""
    frames = 4
    far, near = _pose(0.6), _pose(0.15)
    state = scene.lod_state(LodOptions(0.5, 0.2, geomorph_frames=frames))
    for _ in range(frames):
        state.update(CAMERA, far)
    h = state.hierarchy
    before = state.weight.copy()
    state.update(CAMERA, near)
    rising = (state.weight > before) & (before == 0)
    assert rising.sum() > 50
    np.testing.assert_allclose(state.weight[rising], 1.0 / frames)
    for _ in range(frames - 1):
        state.update(CAMERA, near)
    assert np.all(state.weight[rising] == 1.0)
    for _ in range(frames * LEVELS):
        morphing = state.update(CAMERA, near)
    instant = scene.lod_state(LodOptions(0.5, 0.2, geomorph_frames=0)).update(CAMERA, near)
    assert len(morphing.faces) == len(instant.faces)
    np.testing.assert_allclose(
        np.sort(morphing.vertices, axis=0), np.sort(instant.vertices, axis=0)
    )
    # Going back out nothing merges at once (the first far frame keeps every face the
    # near view split); once settled, the mesh is the far view's instant one.
    count = [len(state.update(CAMERA, far).faces) for _ in range(frames * LEVELS + 1)]
    settled = scene.lod_state(LodOptions(0.5, 0.2, geomorph_frames=0)).update(CAMERA, far)
    assert count[0] >= len(instant.faces) > len(settled.faces)
    assert count[-1] == len(settled.faces)
    assert h.levels == LEVELS
