"""Editing: Perlin's bias and environment rotation (Wood et al. 2000, Sec. 6)."""

from __future__ import annotations

import numpy as np
import pytest

from render._edit import bias, biased, environment_rotation, rotated
from render._scene import RenderError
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
    with pytest.raises(RenderError, match="--bias: expected 0 < B < 1"):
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
    from estimate import grid_weights
    from estimate._views import blend_grid_points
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
    with pytest.raises(RenderError, match="--rotate-environment: expected AX,AY,AZ"):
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
    from render._edit import parse_deformation

    assert parse_deformation("twist:30") == ("twist", 30.0)
    for bad in ("bend", "wave:3", "twist:x"):
        with pytest.raises(RenderError, match="--deform: expected bend:K or twist:K"):
            parse_deformation(bad)
