"""Pass 1: the rasteriser against open3d's ray caster, per pixel centre."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from render import BACKGROUND, OCCLUDER, RenderError, rasterize, subdivision_faces
from render._views import look_at
from rigs import CameraIntrinsics

# A distorted camera, as the simulated rig's (rigs/sim.toml), at 320 x 240.
CAMERA = CameraIntrinsics(320, 240, 700.0, 700.0, 159.5, 119.5, (-0.06, 0.04, 0.0004, -0.0003, 0))


def _sphere(resolution=40):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=0.05, resolution=resolution)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)


def _ray_cast(vertices, faces, intrinsics, world_from_cam):
    h, w = intrinsics.height, intrinsics.width
    v, u = np.mgrid[0:h, 0:w]
    rays = intrinsics.pixel_rays(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    rays = rays @ world_from_cam[:3, :3].T
    origins = np.broadcast_to(world_from_cam[:3, 3], rays.shape)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    cast = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, rays], 1).astype(np.float32)))
    face = cast["primitive_ids"].numpy().astype(np.int64)
    face[~np.isfinite(cast["t_hit"].numpy())] = -1
    uv = cast["primitive_uvs"].numpy()
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
    return face.reshape(h, w), bary.reshape(h, w, 3), cast["t_hit"].numpy().reshape(h, w)


@pytest.mark.parametrize("eye", [(0.25, 0.0, 0.05), (0.1, -0.18, 0.12)])
def test_rasteriser_sees_what_the_ray_caster_sees(eye):
    vertices, faces = _sphere()
    pose = look_at(np.array(eye), np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    frags = rasterize(vertices, faces, CAMERA, pose)
    face, bary, t_hit = _ray_cast(vertices, faces, CAMERA, pose)
    ours, theirs = frags.face >= 0, face >= 0
    assert theirs.sum() > 5000
    # Coverage agrees but for pixel centres within rounding of the silhouette.
    assert np.sum(ours != theirs) <= 0.002 * theirs.sum()
    both = ours & theirs
    same = frags.face[both] == face[both]
    # Shared edges: either face is right; elsewhere the same face and barycentrics.
    assert same.mean() > 0.995
    # open3d casts in float32: at grazing faces its barycentrics are off by ~5e-4.
    np.testing.assert_allclose(frags.bary[both][same], bary[both][same], atol=1e-3)
    # The depth is the distance along the unit pixel ray, as the ray caster's t.
    np.testing.assert_allclose(frags.depth[both][same], t_hit[both][same], atol=1e-5)


def test_backface_culling_halves_the_faces_drawn_and_changes_no_pixel():
    vertices, faces = _sphere()
    pose = look_at(np.array([0.3, 0.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    culled = rasterize(vertices, faces, CAMERA, pose)
    every = rasterize(vertices, faces, CAMERA, pose, cull_backfaces=False)
    # From 6 radii away, (1 - 1/6) / 2 = 42 % of the sphere's area faces the camera.
    assert 0.3 * len(faces) < culled.faces_drawn < 0.5 * len(faces)
    # Back faces are drawn too without culling (more than half the sphere, in perspective).
    assert every.faces_drawn >= 2 * culled.faces_drawn
    np.testing.assert_array_equal(culled.face, every.face)


def test_occluders_hide_the_object_and_write_no_face_id():
    vertices, faces = _sphere()
    pose = look_at(np.array([0.3, 0.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    # A square in front of the sphere's upper half (x = 0.1, z from 0 to 0.2).
    wall = np.array([[0.1, -0.2, 0.0], [0.1, 0.2, 0.0], [0.1, 0.2, 0.2], [0.1, -0.2, 0.2]])
    wall_faces = np.array([[0, 1, 2], [0, 2, 3]])
    frags = rasterize(vertices, faces, CAMERA, pose, occluders=[(wall, wall_faces)])
    plain = rasterize(vertices, faces, CAMERA, pose)
    rows = np.arange(CAMERA.height)
    upper, lower = rows < CAMERA.cy - 5, rows > CAMERA.cy + 5
    # The wall hides the object's upper half; it is drawn only where it hides the object.
    hidden = plain.face[upper] >= 0
    assert hidden.sum() > 1000
    assert np.all(frags.face[upper][hidden] == OCCLUDER)
    assert np.all(frags.face[upper][~hidden] == BACKGROUND)
    np.testing.assert_array_equal(frags.face[lower][plain.face[lower] >= 0],
                                  plain.face[lower][plain.face[lower] >= 0])  # fmt: skip
    assert np.all(frags.face[lower][plain.face[lower] == BACKGROUND] == BACKGROUND)


def test_faces_behind_the_camera_are_skipped():
    vertices, faces = _sphere()
    inside = look_at(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    frags = rasterize(vertices, faces, CAMERA, inside, cull_backfaces=False)
    # From the centre only the half in front is drawn, and every pixel sees it.
    assert frags.faces_drawn < 0.6 * len(faces)
    assert np.all(frags.face >= 0)


def test_subdivision_faces_rebuilds_the_levels_and_checks_the_parents():
    from reconstruct._mesh import subdivide_snapped

    vertices, faces = _sphere(resolution=6)
    mesh = subdivide_snapped(vertices, faces, vertices, faces, levels=2)
    rebuilt = subdivision_faces(mesh.faces[0], mesh.parents)
    for ours, theirs in zip(rebuilt, mesh.faces, strict=True):
        np.testing.assert_array_equal(ours, theirs)
    wrong = [mesh.parents[0], mesh.parents[1][:-1]]
    with pytest.raises(RenderError, match="geometry_parents_2: expected the"):
        subdivision_faces(mesh.faces[0], wrong)


def test_large_faces_under_strong_distortion_match_the_ray_caster():
    """Faces many pixels across (a level-of-detail mesh's): the lens bends their edges
    by more than the fixed margin, and faces reach out of the image, where the row spans
    and the clip to the image must still cover every pixel the ray caster sees."""
    camera = CameraIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5, (-0.25, 0.08, 0.002, -0.001, 0))
    vertices, faces = _sphere(resolution=6)
    for eye in [(0.2, 0.0, 0.05), (0.075, -0.03, 0.02)]:
        pose = look_at(np.array(eye), np.zeros(3), np.array([0.0, 0.0, 1.0]))
        frags = rasterize(vertices, faces, camera, pose)
        face, _, _ = _ray_cast(vertices, faces, camera, pose)
        ours, theirs = frags.face >= 0, face >= 0
        assert theirs.sum() > 5000
        assert np.sum(ours != theirs) <= 0.002 * theirs.sum()
        assert (frags.face[ours & theirs] == face[ours & theirs]).mean() > 0.995


def test_an_occluder_reaching_far_out_of_the_view_hides_exactly_what_it_covers():
    """A ground plane 4 m wide cutting through a sphere: its faces' corners lie
    far outside the image (where the distortion polynomial folds back); the occluder
    pass must agree with a ray cast of both."""
    vertices, faces = _sphere()
    ground = np.array([[-2, -2, -0.02], [2, -2, -0.02], [2, 2, -0.02], [-2, 2, -0.02]], float)
    ground_faces = np.array([[0, 1, 2], [0, 2, 3]])
    pose = look_at(np.array([0.3, 0.06, 0.1]), np.array([0.0, 0.0, -0.01]),
                   np.array([0.0, 0.0, 1.0]))  # fmt: skip
    frags = rasterize(vertices, faces, CAMERA, pose, occluders=[(ground, ground_faces)])
    both_v = np.vstack([vertices, ground])
    both_f = np.vstack([faces, ground_faces + len(vertices)])
    face, _, _ = _ray_cast(both_v, both_f, CAMERA, pose)
    plain = rasterize(vertices, faces, CAMERA, pose).face >= 0
    hidden_truth = plain & (face >= len(faces))
    assert hidden_truth.sum() > 200  # the ground hides the sphere's bottom
    hidden = frags.face == OCCLUDER
    assert np.sum(hidden != hidden_truth) <= 0.002 * plain.sum()
    # The ground is drawn only where it hides the object.
    assert not np.any(hidden & ~plain)
