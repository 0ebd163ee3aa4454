"""The simulated world: shapes, exact radiance, shadows, and the camera's renders."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import rigs
from rigs import linear_to_srgb, srgb_to_linear, transform_points
from rigs.sim import (
    Light,
    SimCamera,
    build_world,
    encode_photo,
    ggx_specular,
    make_shape,
)
from rigs.sim._kernels import shade_points
from rigs.sim._world import OBJECT_ID, PLATFORM_ID
from tests.conftest import SMALL, rig_text


@pytest.fixture(scope="module")
def small_rig():
    return rigs.parse_rig(rig_text(**SMALL), source="small-sim.toml")


@pytest.fixture(scope="module")
def world_and_truth(small_rig):
    return build_world(small_rig)


def _pose(truth, h, e):
    return truth.world_from_rig @ truth.kinematics.rig_from_cam(h, e)


@pytest.mark.parametrize("name", ["blob", "torus", "sphere"])
def test_builtin_shapes_are_closed_outward_and_sized(name):
    vertices, faces = make_shape(name, size_m=0.12, num_triangles=6000)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # closed 2-manifold
    tri = vertices[faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume > 0  # outward orientation
    extent = vertices.max(0) - vertices.min(0)
    assert extent.max() == pytest.approx(0.12, rel=1e-12)
    assert vertices[:, 2].min() == pytest.approx(0.0, abs=1e-15)
    assert abs(len(faces) - 6000) / 6000 < 0.1


def test_blob_has_a_self_occluding_concavity(world_and_truth):
    world, _ = world_and_truth
    vertices, faces, normals = world.object_mesh
    # From many directions, count object vertices that face the viewer yet are hidden by
    # the object itself: a convex object has none.
    rng = np.random.default_rng(0)
    hidden_fraction = []
    for _ in range(20):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        facing = normals @ d > 0.3
        origins = vertices[facing] + 1e-5 * normals[facing]
        hits = world.cast_rays(origins, np.broadcast_to(d, origins.shape), object_only=True)
        hidden_fraction.append(np.mean(hits.hit))
    assert max(hidden_fraction) > 0.01


def test_pixel_centre_render_reproduces_radiance_exactly(small_rig, world_and_truth):
    world, truth = world_and_truth
    intrinsics = small_rig.intrinsics()
    camera = SimCamera(world, intrinsics, samples_per_pixel=1, noise_sigma=0.0)
    world_from_cam = _pose(truth, 25.0, 35.0)
    render = camera.render_linear(world_from_cam, pixel_centres=True)
    # The same rays, built here from the public camera model.
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    directions = intrinsics.pixel_rays(pixels) @ world_from_cam[:3, :3].T
    origins = np.broadcast_to(world_from_cam[:3, 3], directions.shape)
    hits = world.cast_rays(origins, directions)
    assert hits.hit.mean() > 0.3
    cam_from_world = np.linalg.inv(world_from_cam)
    back = intrinsics.project(transform_points(cam_from_world, hits.points[hits.hit]))
    assert np.max(np.abs(back - pixels[hits.hit])) < 1e-6
    expected = world.radiance(hits.points[hits.hit], -directions[hits.hit])
    got = render.radiance.reshape(-1, 3)[hits.hit]
    assert np.max(np.abs(got - expected)) <= 1e-9 * max(1.0, expected.max())
    assert np.all(render.radiance.reshape(-1, 3)[~hits.hit] == 0.0)
    assert np.all(expected > 0)  # ambient light reaches everything


def test_points_in_shadow_receive_only_ambient_light(small_rig):
    sim = dataclasses.replace(
        small_rig.sim,
        lights=(rigs.LightConfig(position_m=(0.0, 0.0, 1.0), color=(3.0, 3.0, 3.0)),),
    )
    world, truth = build_world(dataclasses.replace(small_rig, sim=sim))
    lo, hi = world.object_mesh[0].min(0), world.object_mesh[0].max(0)
    centre = (lo + hi) / 2
    # Platform points right under the object, with the light straight above it: in shadow.
    offsets = np.array([[0.0, 0.0], [0.01, 0.0], [0.0, -0.01], [-0.008, 0.008]])
    shadowed = np.column_stack([centre[:2] + offsets, np.zeros(len(offsets))])
    up = np.tile([0.0, 0.0, 1.0], (len(offsets), 1))
    radiance = world.radiance(shadowed, up)
    platform_albedos = {0.30 * world.ambient, 0.55 * world.ambient}
    for value in radiance:
        assert min(abs(value[0] - a) for a in platform_albedos) < 1e-12
    # The same platform well outside the object's shadow is lit.
    rig_origin = truth.world_from_rig[:3, 3]
    away = rig_origin[:2] + 0.11 * (rig_origin[:2] - centre[:2] + [1e-3, 0]) / np.linalg.norm(
        rig_origin[:2] - centre[:2] + [1e-3, 0]
    )
    lit = world.radiance(np.array([[away[0], away[1], 0.0]]), up[:1])
    assert lit[0, 0] > 5 * max(platform_albedos)
    # Object points facing down, away from the only light: ambient times their albedo.
    vertices, faces, normals = world.object_mesh
    down = normals[:, 2] < -0.9
    below = vertices[down]
    albedo = world.material.sample(below).albedo
    got = world.radiance(below, -normals[down])
    assert np.allclose(got, world.ambient * albedo, rtol=0, atol=1e-12)


def test_numba_shading_kernel_matches_numpy_reference():
    rng = np.random.default_rng(1)
    n = 2000

    def unit(a):
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    normals = unit(rng.normal(size=(n, 3)))
    points = rng.uniform(-0.05, 0.05, (n, 3))
    to_viewer = unit(normals + rng.normal(size=(n, 3)) * 0.8)
    albedo = rng.uniform(0, 1, (n, 3))
    specular = rng.uniform(0, 2, n)
    roughness = rng.uniform(0.05, 1.0, n)
    tint = rng.uniform(0.3, 1, (n, 3))
    lights = [
        Light(np.array([0.5, -0.3, 0.9]), np.array([2.0, 1.5, 1.0])),
        Light(np.array([-0.6, 0.4, 0.2]), np.array([0.5, 0.7, 1.2])),
    ]
    visible = rng.random((n, 2)) > 0.3
    got = shade_points(
        points,
        normals,
        to_viewer,
        albedo,
        specular,
        roughness,
        tint,
        visible,
        np.array([li.position_m for li in lights]),
        np.array([li.color for li in lights]),
        0.05,
    )
    expected = 0.05 * albedo
    for k, light in enumerate(lights):
        offset = light.position_m - points
        dist2 = np.sum(offset**2, 1)
        to_light = offset / np.sqrt(dist2)[:, None]
        n_l = np.clip(np.sum(normals * to_light, 1), 0, 1)
        brdf = (
            albedo / np.pi
            + (specular * ggx_specular(normals, to_light, to_viewer, roughness))[:, None] * tint
        )
        expected += np.where(visible[:, k], n_l / dist2, 0)[:, None] * light.color * brdf
    assert np.allclose(got, expected, rtol=1e-12, atol=1e-14)


def test_ggx_lobe_conserves_energy_roughly():
    # The lobe integrated against cos over the hemisphere is at most 1 (no energy gain).
    rng = np.random.default_rng(2)
    m = 400_000
    wi = rng.normal(size=(m, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wi[:, 2] = np.abs(wi[:, 2])
    n = np.tile([0.0, 0.0, 1.0], (m, 1))
    v = np.tile([np.sin(0.5), 0.0, np.cos(0.5)], (m, 1))
    for r in (0.2, 0.5, 0.9):
        albedo = np.mean(ggx_specular(n, wi, v, np.full(m, r)) * wi[:, 2]) * 2 * np.pi
        assert 0.3 < albedo <= 1.02


def test_radiance_scales_linearly_with_light_intensity(small_rig):
    world1, truth = build_world(small_rig)
    brighter = tuple(
        dataclasses.replace(li, color=tuple(2 * c for c in li.color)) for li in small_rig.sim.lights
    )
    world2, _ = build_world(
        dataclasses.replace(small_rig, sim=dataclasses.replace(small_rig.sim, lights=brighter))
    )
    vertices, _, normals = world1.object_mesh
    sel = slice(0, None, 7)
    views = normals[sel]
    l1 = world1.radiance(vertices[sel], views)
    l2 = world2.radiance(vertices[sel], views)
    ambient = world1.ambient * world1.material.sample(vertices[sel]).albedo
    assert np.allclose(l2 - ambient, 2 * (l1 - ambient), rtol=1e-10, atol=1e-13)


def test_photos_have_exactly_black_background_and_never_black_object(small_rig, world_and_truth):
    world, truth = world_and_truth
    camera = SimCamera(world, small_rig.intrinsics(), samples_per_pixel=4, noise_sigma=3.0, seed=5)
    world_from_cam = _pose(truth, -60.0, 20.0)
    render = camera.render_linear(world_from_cam)
    photo = encode_photo(render, exposure=1.0, noise_sigma=3.0, rng=np.random.default_rng(0))
    covered = render.coverage > 0
    assert 0.1 < covered.mean() < 0.95
    assert np.all(photo[~covered] == 0)
    assert np.all(photo[covered] >= 1)
    # Noise is there (std of the difference from the noiseless photo ~ sigma).
    clean = encode_photo(render, exposure=1.0, noise_sigma=0.0, rng=np.random.default_rng(0))
    diff = photo[covered].astype(float) - clean[covered]
    assert 2.0 < diff.std() < 4.0
    # Supersampled and pixel-centre renders agree away from edges.
    centre = camera.render_linear(world_from_cam, pixel_centres=True)
    inner = (render.coverage == 1) & (centre.coverage == 1)
    assert np.median(np.abs(render.radiance[inner] - centre.radiance[inner])) < 0.01


def test_photograph_is_reproducible_for_a_shot(small_rig, world_and_truth):
    world, truth = world_and_truth
    camera = SimCamera(world, small_rig.intrinsics(), noise_sigma=1.0, seed=9)
    pose = _pose(truth, 10.0, 40.0)
    a = camera.photograph(pose, shot_index=3)
    b = camera.photograph(pose, shot_index=3)
    c = camera.photograph(pose, shot_index=4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_srgb_round_trip():
    x = np.linspace(0, 1, 1001)
    assert np.allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    assert linear_to_srgb(np.array([0.0031308]))[0] == pytest.approx(0.04045, abs=1e-6)


def test_geometry_ids_name_object_and_platform(small_rig, world_and_truth):
    world, truth = world_and_truth
    pose = _pose(truth, 0.0, 30.0)
    camera = SimCamera(world, small_rig.intrinsics(), samples_per_pixel=1)
    render = camera.render_linear(pose, pixel_centres=True)
    assert (render.object_coverage > 0).mean() > 0.05
    assert ((render.coverage > 0) & (render.object_coverage == 0)).mean() > 0.05  # platform
    # The ids the renderer reports are the World's: a ray through the object's centre hits
    # geometry OBJECT_ID, one aimed at the platform's rim hits PLATFORM_ID.
    centre = world.object_center
    origin = pose[:3, 3]
    hit = world.cast_rays(origin[None], ((centre - origin) / np.linalg.norm(centre - origin))[None])
    assert hit.geometry_ids[0] == OBJECT_ID
    # The platform's rim on the camera's side: the ray there passes in front of the object.
    towards = origin[:2] - truth.world_from_rig[:2, 3]
    towards /= np.linalg.norm(towards)
    rim = np.append(truth.world_from_rig[:2, 3] + 0.13 * towards, 0.0)
    down = (rim - origin) / np.linalg.norm(rim - origin)
    assert world.cast_rays(origin[None], down[None]).geometry_ids[0] == PLATFORM_ID
