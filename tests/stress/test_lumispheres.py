"""Fitting lumispheres with very few or clustered samples, lambda from 1e-9 to 1e3, and
colours at 0 and saturated (hypothesis; derandomised, so every run draws the same
cases).

What "sensible" means here, for the exact minimisers of E_lambda that every method
computes: finite everywhere; no worse than the best constant (fairing) or than any
single prototype (PFA, hybrid), since those are candidates of the minimisation; and,
at the directions that were observed, within the data's colour range widened by its span
(measured over 400 random clusters at s = 3: within [-0.3, 1.41] for data in [0, 1]).
Away from a cluster the thin-plate term extrapolates its gradient (up to 1.2e5 for
binary colours 1e-6 rad apart at lambda 1e-9), so there nothing is bounded but the
storage: slf.npz refuses what float16 cannot hold, with a message to raise lambda.
The existing tests in ``tests/estimate/test_fit.py`` cover one, two and single-direction
samples for fairing, reflection twice, and float16 against float32 storage.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimate import (
    DataLumispheres,
    EstimateError,
    LumisphereBasis,
    SurfaceLightField,
    energy,
    evaluate_faired,
    fair,
    hybrid,
    median_and_reflect,
    principal_functions,
    project_codebook,
    project_hybrid,
    project_prototypes,
    quantize,
)

BASIS = LumisphereBasis.build(2)
SETTINGS = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@st.composite
def point_samples(draw):
    """One point's samples: 1 to 40, spread over the sphere or clustered (10^-9 to 0.1
    rad about one direction, or all the very same direction); colours random, all 0,
    all saturated (1), or 0 and 1 mixed."""
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    count = draw(st.integers(1, 40))
    layout = draw(st.sampled_from(["spread", "cluster", "same"]))
    base = _unit(rng.normal(size=3))
    if layout == "spread":
        directions = _unit(rng.normal(size=(count, 3)))
    elif layout == "same":
        directions = np.tile(base, (count, 1))
    else:
        width = 10.0 ** draw(st.floats(-9, -1))
        directions = _unit(base + width * rng.normal(size=(count, 3)))
    colours = draw(st.sampled_from(["random", "zero", "saturated", "binary"]))
    colors = {
        "random": rng.random((count, 3)),
        "zero": np.zeros((count, 3)),
        "saturated": np.ones((count, 3)),
        "binary": rng.integers(0, 2, (count, 3)).astype(float),
    }[colours]
    return directions, colors


def _lumis(points) -> DataLumispheres:
    counts = [len(d) for d, _ in points]
    return DataLumispheres(
        offsets=np.concatenate([[0], np.cumsum(counts)]),
        directions=np.vstack([d for d, _ in points]).astype(np.float32),
        colors=np.vstack([c for _, c in points]).astype(np.float32),
        photo_ids=np.arange(sum(counts)),
    )


LAMBDA = st.floats(-9, 3).map(lambda e: 10.0**e)


@SETTINGS
@given(st.lists(point_samples(), min_size=1, max_size=4), LAMBDA)
def test_fairing_is_finite_optimal_and_bounded_at_the_data(points, lam):
    lumis = _lumis(points)
    values = fair(lumis, BASIS, lam=lam).astype(np.float64)
    assert np.all(np.isfinite(values))
    for i, (directions, colors) in enumerate(points):
        part = lumis.slice(i, i + 1)
        constant = np.tile(colors.mean(axis=0), (BASIS.num_vertices, 1))[None]
        e = energy(values[i : i + 1], part, BASIS, lam=lam)[0]
        e_constant = energy(constant, part, BASIS, lam=lam)[0]
        assert e <= e_constant * (1 + 1e-5) + 1e-9, (e, e_constant)
        at = evaluate_faired(values[i : i + 1], BASIS, np.zeros(len(colors), int), directions)
        lo, hi = colors.min(axis=0), colors.max(axis=0)
        span = hi - lo
        assert np.all(at >= lo - span - 1e-3) and np.all(at <= hi + span + 1e-3)


@SETTINGS
@given(st.lists(point_samples(), min_size=1, max_size=5), LAMBDA, st.integers(1, 3))
def test_fq_pfa_and_hybrid_are_finite_and_no_worse_than_a_prototype(points, lam, size):
    """The codebook methods on the median-removed, reflected data (colours all 0 or all
    saturated leave a residual of exactly zero: identical prototypes, singular systems
    that the simplex QP's ridge keeps solvable)."""
    normals = _unit(np.random.default_rng(len(points)).normal(size=(len(points), 3)))
    medians, residual = median_and_reflect(_lumis(points), normals)
    assert np.all(np.isfinite(medians)) and np.all(np.isfinite(residual.directions))

    codebook = quantize(residual, BASIS, num_codewords=size, lam=lam, max_iterations=5)
    indices, e_fq = project_codebook(residual, codebook, BASIS, lam=lam)
    assert np.all(np.isfinite(codebook.codewords)) and np.all(np.isfinite(e_fq))
    assert np.all((indices >= 0) & (indices < size))

    prototypes = principal_functions(residual, BASIS, dim=size, lam=lam, mu=1e-3, max_iterations=5)
    beta, e_pfa = project_prototypes(residual, prototypes, BASIS, lam=lam)
    assert np.all(np.isfinite(prototypes.prototypes)) and np.all(np.isfinite(e_pfa))
    assert np.all(beta >= 0) and np.allclose(beta.sum(axis=1), 1.0, atol=1e-6)
    for k in range(size + 1):  # each prototype alone is a point of the hull
        alone = np.broadcast_to(
            prototypes.prototypes[k], (residual.num_points, BASIS.num_vertices, 3)
        )
        e_k = energy(np.asarray(alone, np.float64), residual, BASIS, lam=lam)
        assert np.all(e_pfa <= e_k * (1 + 1e-4) + 1e-7)

    subspaces = hybrid(residual, BASIS, num_subspaces=2, dim=1, lam=lam, mu=1e-3, max_iterations=3)
    assignments, beta_h, e_h = project_hybrid(residual, subspaces, BASIS, lam=lam)
    assert np.all(np.isfinite(subspaces.prototypes)) and np.all(np.isfinite(e_h))
    assert np.all(beta_h >= 0) and np.allclose(beta_h.sum(axis=1), 1.0, atol=1e-6)


def test_pfa_on_a_zero_residual_is_exact():
    """Every colour 0, or every colour saturated: the residual is 0, so are the
    prototypes (all identical: every face of the simplex QP is singular), and the
    projection is exact."""
    rng = np.random.default_rng(3)
    for value in (0.0, 1.0):
        points = [(_unit(rng.normal(size=(12, 3))), np.full((12, 3), value)) for _ in range(6)]
        medians, residual = median_and_reflect(_lumis(points), _unit(rng.normal(size=(6, 3))))
        assert np.all(medians == value)
        prototypes = principal_functions(residual, BASIS, dim=3, lam=1e-3, mu=1e-3)
        beta, energies = project_prototypes(residual, prototypes, BASIS, lam=1e-3)
        assert np.abs(prototypes.prototypes).max() < 1e-6
        assert np.all(np.isfinite(beta)) and np.allclose(beta.sum(axis=1), 1)
        assert energies.max() < 1e-10


@pytest.mark.parametrize("lam", [0.0, -1.0, float("nan"), float("inf")])
def test_a_lambda_that_is_no_weight_is_a_clear_error(lam):
    lumis = _lumis(
        [(np.tile([0.0, 0.0, 1.0], (3, 1)), np.array([[0, 0, 0], [1, 1, 1], [0, 1, 0]]))]
    )
    for call in (
        lambda: fair(lumis, BASIS, lam=lam),
        lambda: quantize(lumis, BASIS, num_codewords=2, lam=lam),
        lambda: principal_functions(lumis, BASIS, dim=1, lam=lam, mu=1e-3),
    ):
        with pytest.raises(EstimateError, match="lam: expected a finite value > 0"):
            call()


def test_a_zero_normal_is_a_clear_error():
    lumis = _lumis([(np.tile([0.0, 0.0, 1.0], (3, 1)), np.ones((3, 3)))])
    with pytest.raises(EstimateError, match="normals: expected non-zero finite normals"):
        median_and_reflect(lumis, np.zeros((1, 3)))


def test_a_fit_float16_cannot_hold_is_refused_with_a_hint():
    """Binary colours some 1e-6 rad apart at lambda 1e-9: the faired lumisphere
    extrapolates to 1.1e5 away from the samples; stored, that would be infinities."""
    rng = np.random.default_rng(12)
    base = _unit(rng.normal(size=3))
    directions = _unit(base + 1e-6 * rng.normal(size=(40, 3)))
    colors = rng.integers(0, 2, (40, 3)).astype(float)
    basis = LumisphereBasis.build(3)
    values = fair(_lumis([(directions, colors)]), basis, lam=1e-9)
    assert np.all(np.isfinite(values)) and np.abs(values).max() > 65504
    with pytest.raises(EstimateError, match=r"fair values: expected values that float16 can"):
        SurfaceLightField.from_fit(
            "fair",
            basis,
            normals=np.array([[0.0, 0.0, 1.0]]),
            medians_linear=np.array([[0.5, 0.5, 0.5]]),
            diffuse=np.array([False]),
            fit={"values": values},
            settings={"lambda": 1e-9},
        )


def test_a_field_of_medians_only_stores_its_empty_arrays():
    """Every point diffuse (a median-only field): the per-point arrays have no rows."""
    for method, fit in [
        ("fair", {"values": np.zeros((0, BASIS.num_vertices, 3), np.float16)}),
        (
            "pfa",
            {"prototypes": np.zeros((2, BASIS.num_vertices, 3)), "coefficients": np.zeros((0, 2))},
        ),  # fmt: skip
    ]:
        field = SurfaceLightField.from_fit(
            method, BASIS, normals=np.tile([0.0, 0.0, 1.0], (3, 1)),
            medians_linear=np.full((3, 3), 0.5), diffuse=np.ones(3, bool), fit=fit,
            settings={},
        )  # fmt: skip
        assert field.num_points == 3 and all(a.shape[0] in (0, 2) for a in field.arrays.values())


@pytest.mark.parametrize("value", [0.0, 1.0])
def test_black_and_saturated_fields_store_and_render_exactly(value):
    """Medians at 0 and 1 are stored as 0 and 255; a zero residual adds nothing."""
    from estimate import to_srgb8

    n = 4
    field = SurfaceLightField.from_fit(
        "pfa",
        BASIS,
        normals=np.tile([0.0, 0.0, 1.0], (n, 1)),
        medians_linear=np.full((n, 3), value),
        diffuse=np.zeros(n, bool),
        fit={
            "prototypes": np.zeros((3, BASIS.num_vertices, 3)),
            "coefficients": np.full((n, 3), 1 / 3),
        },
        settings={},
    )
    assert np.all(field.medians_srgb == round(255 * value))
    w = _unit(np.random.default_rng(1).normal(size=(n, 3)))
    linear = field.evaluate(BASIS, np.arange(n), w)
    assert np.all(to_srgb8(linear) == round(255 * value))
