"""Editing: Perlin's bias and environment rotation (Wood et al. 2000, Sec. 6)."""

from __future__ import annotations

import numpy as np
import pytest

from render import RenderError
from render._edit import bias, biased, environment_rotation, rotated
from render._shade import Mixture, shade
from tests.render.test_shade import _case


def test_bias_is_perlins_and_keeps_the_sign():
    t = np.linspace(-1, 1, 201)
    np.testing.assert_allclose(bias(t, 0.5), t, atol=1e-12)
    # bias_b(0.5) = b, the defining property; odd, monotone, ends fixed.
    for b in (0.2, 0.8):
        assert bias(np.array([0.5]), b)[0] == pytest.approx(b)
        np.testing.assert_allclose(bias(-t, b), -bias(t, b), atol=1e-12)
        assert np.all(np.diff(bias(t, b)) >= 0)
        np.testing.assert_allclose(bias(np.array([-1.0, 0.0, 1.0]), b), [-1, 0, 1])
    assert np.all(np.abs(bias(t, 0.8)) >= np.abs(t) - 1e-12)  # stronger residuals
    with pytest.raises(RenderError, match="bias: expected 0 < B < 1"):
        bias(t, 1.5)


@pytest.mark.parametrize("method", ["fq", "pfa", "hybrid", "fair"])
def test_rotating_the_environment_turns_the_lookup_and_the_inverse_undoes_it(method):
    rng = np.random.default_rng(7)
    basis, field, face, local, view, base_of, corner, res, offs = _case(method, rng)
    args = (face, local, view, base_of, corner, res, offs)
    before = shade(Mixture(field, basis), *args)
    turn = environment_rotation([10.0, -20.0, 30.0])
    edited = rotated(field, turn)
    after = shade(Mixture(edited, basis), *args)
    assert np.abs(after - before).max() > 1e-3  # the highlights moved
    # numba and numpy agree on the rotated field too.
    from estimate import blend_grid_points, grid_weights
    from render._scene import _GridLayout

    bary = np.einsum("kc,kcj->kj", local.astype(np.float64), corner[face])
    ids, weights = grid_weights(_GridLayout(res, offs), base_of[face], bary)
    expected = blend_grid_points(edited, basis, ids, weights, view)
    np.testing.assert_allclose(after, expected, atol=2e-5)
    back = shade(Mixture(rotated(edited, turn.T), basis), *args)
    np.testing.assert_allclose(back, before, atol=2e-5)
    assert "environment_rotation" not in field.arrays  # the original is untouched


def test_bias_changes_only_the_shared_values_of_a_compressed_field():
    rng = np.random.default_rng(8)
    basis, field, *_ = _case("pfa", rng)
    edited = biased(field, 0.8)
    assert edited.arrays["prototypes"].dtype == field.arrays["prototypes"].dtype
    assert edited.arrays["coefficients"] is field.arrays["coefficients"]
    assert not np.array_equal(edited.arrays["prototypes"], field.arrays["prototypes"])
    with pytest.raises(RenderError, match="rotate_environment_deg: expected three angles"):
        environment_rotation([1.0, 2.0])


@pytest.mark.parametrize("kind", ["bend", "twist"])
def test_deformed_normals_stay_normal_to_the_deformed_surface(kind):
    """For any tangent t of the surface, J t is a tangent of the deformed surface and
    J^-T n stays perpendicular to it: checked on a sphere's own tangents."""
    from render._edit import _deformed_normals, deform_points

    rng = np.random.default_rng(9)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    points = 0.05 * n + [0.0, 0.0, 0.06]
    box = (points.min(axis=0), points.max(axis=0))
    tangent = np.cross(n, rng.normal(size=(500, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    h = 1e-4
    moved_tangent = (deform_points(points + h * tangent, kind, 40.0, box)
                     - deform_points(points - h * tangent, kind, 40.0, box)) / (2 * h)  # fmt: skip
    carried = _deformed_normals(points, n, kind, 40.0, box)
    cosine = np.abs(np.sum(carried * moved_tangent, axis=1)) / np.linalg.norm(moved_tangent, axis=1)
    assert cosine.max() < 1e-5
    assert np.abs(carried - n).max() > 0.1  # the normals did turn
    # The bottom stays; the top turns by the full angle.
    bottom = points[:, 2] == box[0][2]
    np.testing.assert_allclose(deform_points(points[bottom], kind, 40.0, box), points[bottom])


def test_deformation_arguments_are_checked():
    from render import EditConfig

    assert EditConfig(deform="twist:30").deformation == ("twist", 30.0)
    for bad in ("bend", "wave:3", "twist:x", "bend:inf"):
        with pytest.raises(RenderError, match="deform: expected bend:K or twist:K"):
            EditConfig(deform=bad)
    with pytest.raises(RenderError, match="bias: expected 0 < B < 1, found 1.5"):
        EditConfig(bias=1.5)


def _lit_medians(normals, albedo, light_dirs, ambient=0.02):
    """Lambertian radiance under distant lights (rows of ``light_dirs``, unit) plus
    ambient: the exact medians of a textured diffuse object."""
    cosines = np.maximum(normals @ np.asarray(light_dirs).T, 0.0).sum(axis=1, keepdims=True)
    return albedo * (ambient + 0.3 * cosines)


def test_relit_medians_follow_the_rotated_lights_and_keep_the_texture():
    from estimate import SurfaceLightField
    from render._edit import relit_medians
    from rigs import linear_to_srgb, srgb_to_linear

    rng = np.random.default_rng(11)
    n = 20000
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    albedo = rng.uniform(0.2, 0.9, (n, 3))  # a texture the ratio must keep
    lights = np.array([[0.5, -0.3, 0.81], [-0.7, 0.45, 0.55]])
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    medians = _lit_medians(normals, albedo, lights)
    # A tenth of the points carry a left-over highlight the robust fit must not follow.
    spots = rng.random(n) < 0.1
    photographed = medians + spots[:, None] * 0.3
    srgb = np.round(linear_to_srgb(np.clip(photographed, 0, 1)) * 255).astype(np.uint8)
    field = SurfaceLightField("pfa", 2, normals.astype(np.float32), srgb, np.ones(n, bool),
                              {"prototypes": np.zeros((3, 162, 3), np.float16),
                               "coefficients": np.zeros((0, 3), np.uint8)})  # fmt: skip
    turn = environment_rotation([0.0, 0.0, 30.0])
    relit, summary = relit_medians(field, turn)
    truth = _lit_medians(normals, albedo, lights @ turn.T)  # lights at R l
    got = srgb_to_linear(relit.medians_srgb / 255.0)
    clean = ~spots
    err_relit = np.sqrt(np.mean((got - truth)[clean] ** 2))
    err_kept = np.sqrt(np.mean((medians - truth)[clean] ** 2))
    # Measured: 0.0107 against 0.0254; the rest is order-2 harmonics missing the
    # terminator's kink (the same with no highlights; 0.0129 with them and no
    # reweighting).
    assert err_relit < 0.5 * err_kept, (err_relit, err_kept)
    assert summary["points"] == n and 0 < summary["fit_rms_rel"] < 1
    assert field.medians_srgb is srgb and np.array_equal(field.medians_srgb, srgb)
    # No rotation, no change (within the 8-bit step).
    same, _ = relit_medians(field, np.eye(3))
    assert np.abs(same.medians_srgb.astype(int) - srgb).max() <= 1


def test_normal_matching_takes_the_rotated_normals_data_and_renders_it_exactly():
    """On a ring of normals that a 30-degree turn about z maps onto itself, each point's
    edited radiance towards v is the source point's (normal R^T n) towards R^T v."""
    from estimate import LumisphereBasis, SurfaceLightField
    from render import EditConfig
    from render._edit import normal_matched

    rng = np.random.default_rng(5)
    azimuth = np.radians(np.arange(0, 360, 10.0))
    elevation = np.radians(25.0)
    normals = np.stack([np.cos(azimuth) * np.cos(elevation),
                        np.sin(azimuth) * np.cos(elevation),
                        np.full_like(azimuth, np.sin(elevation))], axis=1)  # fmt: skip
    n = len(normals)
    diffuse = rng.random(n) < 0.3
    a = int((~diffuse).sum())
    basis = LumisphereBasis.build(2)
    field = SurfaceLightField(
        # Bright medians and small residuals: no radiance clipped at 0.
        "pfa", 2, normals.astype(np.float32), rng.integers(230, 256, (n, 3)).astype(np.uint8),
        diffuse, {"prototypes": rng.normal(0, 0.1, (3, basis.num_vertices, 3)).astype(np.float16),
                  "coefficients": rng.integers(1, 256, (a, 3)).astype(np.uint8)},
    )  # fmt: skip
    turn = environment_rotation([0.0, 0.0, 30.0])
    edited, summary = normal_matched(rotated(field, turn), turn)
    assert summary["max_deg"] < 1e-3
    source = (np.arange(n) - 3) % n  # R^T n_i: the normal 30 degrees back
    np.testing.assert_array_equal(edited.diffuse, diffuse[source])
    np.testing.assert_array_equal(edited.medians_srgb, field.medians_srgb)  # its own
    # Radiance minus the median: the view-dependent part, the source point's.
    view = rng.normal(size=(n, 3))
    view = view / np.linalg.norm(view, axis=1, keepdims=True)
    from rigs import srgb_to_linear

    own = srgb_to_linear(field.medians_srgb / 255.0)
    got = edited.evaluate(basis, np.arange(n), view) - own
    expected = field.evaluate(basis, source, view @ turn) - own[source]  # rows R^T v
    lit = ~diffuse[source]
    np.testing.assert_allclose(got[lit], expected[lit], atol=2e-3)
    assert np.abs(got[~lit]).max() < 1e-6  # a diffuse source: the median alone
    with pytest.raises(RenderError, match="match_normals: expected a rotated environment"):
        EditConfig(match_normals=True, bias=0.6)
