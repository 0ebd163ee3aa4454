"""Fitting lumispheres: data model, median and reflection, fairing, FQ, PFA, hybrid.

Synthetic data lumispheres are drawn from known piecewise-linear functions (smooth vertex
values) at random directions, with small Gaussian colour noise, so every fit has a
ground truth. Most tests use s = 2 (66 vertices) to stay fast.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np
import pytest

from estimate import (
    Codebook,
    DataLumispheres,
    EstimateError,
    LumisphereBasis,
    dist_energy,
    energy,
    evaluate_faired,
    evaluate_fq,
    evaluate_hybrid,
    evaluate_pfa,
    fair,
    hybrid,
    median_and_reflect,
    principal_functions,
    project_codebook,
    project_hybrid,
    project_prototypes,
    quantize,
    thin_energy,
)
from estimate._lambda import select_lambda

NOISE = 0.01  # colour noise, linear RGB units
LAM = 1e-3


@pytest.fixture(scope="module")
def basis():
    return LumisphereBasis.build(2)


def smooth_function(basis, rng, scale=0.5):
    """(V, 3) vertex values of a smooth RGB function: a random quadratic of direction."""
    d = basis.directions
    features = np.stack(
        [np.ones(len(d)), d[:, 0], d[:, 1], d[:, 2], d[:, 0] * d[:, 1], d[:, 2] ** 2], axis=1
    )
    return features @ (rng.normal(size=(6, 3)) * scale)


def random_directions(rng, m, *, upper=False):
    w = rng.normal(size=(m, 3))
    if upper:
        w[:, 2] = np.abs(w[:, 2])
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def sample(basis, values, counts, rng, *, noise=NOISE, upper=False):
    """Data lumispheres of points with lumispheres ``values`` (n, V, 3)."""
    counts = np.asarray(counts)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    w = random_directions(rng, int(offsets[-1]), upper=upper)
    ids, weights = basis.locate(w, dtype=np.float64)
    owner = np.repeat(np.arange(len(counts)), counts)
    colors = basis.evaluate(values, ids, weights, point_index=owner)
    colors = colors + noise * rng.normal(size=colors.shape)
    return DataLumispheres(
        offsets=offsets,
        directions=w.astype(np.float32),
        colors=colors.astype(np.float32),
        photo_ids=np.zeros(len(w), np.int32),
    )


def assert_non_increasing(history):
    h = np.asarray(history)
    assert len(h) >= 2
    assert np.all(np.diff(h) <= 1e-9 * h[:-1]), h


# --------------------------------------------------------------------------------------
# Data model


def test_data_lumispheres_validation_names_the_field():
    ok = dict(
        offsets=np.array([0, 2, 2, 3]),
        directions=np.tile([[0, 0, 1.0]], (3, 1)),
        colors=np.zeros((3, 3)),
        photo_ids=np.arange(3),
    )
    lumis = DataLumispheres(**ok)
    assert lumis.num_points == 3 and lumis.num_samples == 3
    np.testing.assert_array_equal(lumis.counts, [2, 0, 1])
    assert lumis.directions.dtype == np.float32 and lumis.photo_ids.dtype == np.int32
    for field, value, message in [
        ("offsets", np.array([0, 2, 1, 3]), "non-decreasing"),
        ("offsets", np.array([1, 2, 3]), r"offsets\[0\] = 0"),
        ("offsets", np.array([0.0, 3.0]), "integer"),
        ("offsets", np.array([0, 2, 2, 4]), "directions"),  # offsets[-1] != m
        ("directions", np.zeros((3, 2)), "directions"),
        ("colors", np.zeros((2, 3)), "colors"),
        ("colors", np.full((3, 3), np.nan), "finite"),
        ("photo_ids", np.zeros(4, int), "photo_ids"),
    ]:
        with pytest.raises(EstimateError, match=message):
            DataLumispheres(**{**ok, field: value})


def test_subset_keeps_order_and_repeats():
    rng = np.random.default_rng(0)
    counts = np.array([3, 0, 2, 4])
    lumis = DataLumispheres(
        offsets=np.concatenate([[0], np.cumsum(counts)]),
        directions=random_directions(rng, 9),
        colors=rng.random((9, 3)),
        photo_ids=np.arange(9),
    )
    sub = lumis.subset([3, 0, 3, 1])
    np.testing.assert_array_equal(sub.counts, [4, 3, 4, 0])
    np.testing.assert_array_equal(sub.photo_ids, [5, 6, 7, 8, 0, 1, 2, 5, 6, 7, 8])
    np.testing.assert_array_equal(sub.colors[:4], lumis.colors[5:9])
    with pytest.raises(EstimateError, match="point_indices"):
        lumis.subset([4])


# --------------------------------------------------------------------------------------
# Median removal and reflection (Sec. 4.4)


def test_median_and_reflect_hand_case():
    s2 = np.sqrt(0.5)
    lumis = DataLumispheres(
        offsets=np.array([0, 3, 3, 7]),
        directions=np.array(
            [[s2, 0, s2], [0, 0, 1], [0, s2, s2], [1, 0, 0], [0, 1, 0], [0, 0, 1], [s2, s2, 0]]
        ),
        colors=np.array(
            [
                [0.1, 0.9, 0.5],
                [0.3, 0.2, 0.4],
                [0.2, 0.4, 0.6],
                [4.0, 1.0, 0.0],
                [1.0, 2.0, 0.0],
                [2.0, 3.0, 0.0],
                [3.0, 4.0, 8.0],
            ]
        ),
        photo_ids=np.arange(7),
    )
    normals = np.array([[0, 0, 2.0], [1, 0, 0], [1, 0, 0]])  # not unit: normalised inside
    medians, residual = median_and_reflect(lumis, normals)
    np.testing.assert_allclose(medians, [[0.2, 0.4, 0.5], [0, 0, 0], [2.5, 2.5, 0.0]], atol=1e-7)
    np.testing.assert_allclose(residual.colors[0], [-0.1, 0.5, 0.0], atol=1e-7)
    np.testing.assert_allclose(residual.colors[6], [0.5, 1.5, 8.0], atol=1e-7)
    # Reflection about n: 2 (n.w) n - w.
    np.testing.assert_allclose(residual.directions[0], [-s2, 0, s2], atol=1e-7)
    np.testing.assert_allclose(residual.directions[1], [0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(residual.directions[3], [1, 0, 0], atol=1e-7)
    np.testing.assert_allclose(residual.directions[4], [0, -1, 0], atol=1e-7)
    np.testing.assert_allclose(residual.directions[6], [s2, -s2, 0], atol=1e-7)
    np.testing.assert_array_equal(residual.offsets, lumis.offsets)
    with pytest.raises(EstimateError, match="normals"):
        median_and_reflect(lumis, np.zeros((3, 3)))


# --------------------------------------------------------------------------------------
# Fairing (Sec. 4.2)


def test_fairing_with_small_lambda_recovers_the_function(basis):
    rng = np.random.default_rng(1)
    truth = np.stack([smooth_function(basis, rng) for _ in range(3)])
    lumis = sample(basis, truth, [400] * 3, rng, noise=0.0, upper=True)
    faired = fair(lumis, basis, lam=1e-7)
    # Where the data are (the upper hemisphere, away from its rim) the fit is the truth.
    w = random_directions(rng, 500)
    w = w[w[:, 2] > 0.3]
    point = rng.integers(0, 3, len(w))
    ids, weights = basis.locate(w, dtype=np.float64)
    got = basis.evaluate(faired.astype(np.float64), ids, weights, point_index=point)
    expected = basis.evaluate(truth, ids, weights, point_index=point)
    assert np.max(np.abs(got - expected)) < 1e-4
    assert faired.dtype == np.float32 and faired.shape == (3, basis.num_vertices, 3)


def test_larger_lambda_trades_distance_for_smoothness(basis):
    rng = np.random.default_rng(2)
    truth = np.stack([smooth_function(basis, rng) for _ in range(4)])
    lumis = sample(basis, truth, [30, 60, 5, 300], rng, noise=0.05, upper=True)
    dist, thin = [], []
    for lam in [1e-4, 1e-3, 1e-2, 1e-1, 1.0]:
        faired = fair(lumis, basis, lam=lam).astype(np.float64)
        dist.append(dist_energy(faired, lumis, basis))
        thin.append(thin_energy(faired, basis))
    dist, thin = np.array(dist), np.array(thin)
    # Along the regularisation path of exact minimisers, per point (float32 output).
    assert np.all(np.diff(thin, axis=0) < 1e-6 * thin[:-1] + 1e-12)
    assert np.all(np.diff(dist, axis=0) > -1e-6 * dist[1:] - 1e-12)
    assert thin[-1].sum() < 0.5 * thin[0].sum() and dist[-1].sum() > 2 * dist[0].sum()


def test_fairing_methods_agree_and_are_optimal(basis):
    rng = np.random.default_rng(3)
    truth = np.stack([smooth_function(basis, rng) for _ in range(5)])
    # Counts below and above the kernel/dense switch (0.4 V = 26), and an empty point.
    lumis = sample(basis, truth, [12, 0, 40, 150, 3], rng, upper=True)
    kernel = fair(lumis, basis, lam=LAM, method="kernel")
    dense = fair(lumis, basis, lam=LAM, method="dense")
    auto = fair(lumis, basis, lam=LAM)
    cg = fair(lumis, basis, lam=LAM, method="cg", cg_tolerance=1e-10)
    np.testing.assert_allclose(kernel, dense, atol=2e-5)
    np.testing.assert_allclose(auto, dense, atol=2e-5)
    np.testing.assert_allclose(cg, dense, atol=1e-3)
    assert np.all(kernel[1] == 0)  # no samples: the zero function
    best = energy(dense.astype(np.float64), lumis, basis, lam=LAM)
    for _ in range(5):
        moved = dense + 1e-3 * rng.normal(size=dense.shape)
        assert np.all(energy(moved, lumis, basis, lam=LAM) >= best - 1e-12)
    with pytest.raises(EstimateError, match="lam"):
        fair(lumis, basis, lam=0.0)
    with pytest.raises(EstimateError, match="method"):
        fair(lumis, basis, lam=LAM, method="magic")


def test_reflection_is_an_involution():
    from estimate import reflect

    rng = np.random.default_rng(11)
    w = random_directions(rng, 1000)
    n = random_directions(rng, 1000)
    once = reflect(w, n)
    np.testing.assert_allclose(np.linalg.norm(once, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(reflect(once, n), w, atol=1e-12)
    # The stage's path: median_and_reflect twice gives back the directions.
    lumis = DataLumispheres([0, 600, 1000], w, rng.random((1000, 3)), np.zeros(1000, int))
    normals = n[:2]
    _, first = median_and_reflect(lumis, normals)
    _, second = median_and_reflect(first, normals)
    np.testing.assert_allclose(second.directions, w, atol=1e-6)


@pytest.mark.parametrize("lam", [1e-9, 1e-3, 1e3])
def test_fairing_degenerate_lumispheres_stays_finite_and_sensible(basis, lam):
    """One sample, two samples, and many samples from a single direction."""
    up, side = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    c_one, c_up, c_side = [0.2, 0.4, 0.6], [0.1, 0.1, 0.1], [0.9, 0.5, 0.1]
    same = 0.5 + 0.1 * np.random.default_rng(5).normal(size=(20, 3))
    lumis = DataLumispheres(
        offsets=[0, 1, 3, 23],
        directions=np.vstack([up, up, side, np.tile(side, (20, 1))]),
        colors=np.vstack([c_one, c_up, c_side, same]),
        photo_ids=np.arange(23),
    )
    faired = fair(lumis, basis, lam=lam).astype(np.float64)
    assert np.all(np.isfinite(faired))
    # One sample, or one direction: the constant through the (mean) value, everywhere
    # (a constant fits the data best and has no thin-plate energy).
    np.testing.assert_allclose(faired[0], np.tile(c_one, (basis.num_vertices, 1)), atol=1e-4)
    np.testing.assert_allclose(
        faired[2], np.tile(same.mean(axis=0), (basis.num_vertices, 1)), atol=1e-4
    )
    # Two directions: bounded by the data's range (no overshoot of a thin plate between
    # two points), and it passes through them when lambda is small.
    assert faired[1].min() >= 0.1 - 1e-4 and faired[1].max() <= 0.9 + 1e-4
    if lam <= 1e-3:
        ids, weights = basis.locate(np.stack([up, side]), dtype=np.float64)
        got = basis.evaluate(faired[1:2], ids, weights, point_index=np.zeros(2, int))
        np.testing.assert_allclose(got, [c_up, c_side], atol=2e-3)


def test_float32_storage_agrees_with_the_float64_solution(basis):
    """fair() returns float32 from a float64 solve: it matches an independent float64
    dense solve to float32 precision; and evaluating from float16 storage (slf.npz)
    agrees with float32 to the half-precision step."""
    rng = np.random.default_rng(6)
    truth = np.stack([smooth_function(basis, rng) for _ in range(3)])
    lumis = sample(basis, truth, [50, 80, 200], rng, upper=True)
    faired = fair(lumis, basis, lam=LAM)
    thin = basis.thin_gram.toarray()
    for i in range(3):
        part = lumis.slice(i, i + 1)
        ids, weights = basis.locate(part.directions, dtype=np.float64)
        design = np.zeros((part.num_samples, basis.num_vertices))
        np.put_along_axis(design, ids.astype(np.int64), weights, axis=1)
        m = part.num_samples
        exact = np.linalg.solve(
            design.T @ design / m + LAM * thin, design.T @ part.colors.astype(np.float64) / m
        )
        np.testing.assert_allclose(faired[i], exact, atol=1e-5, rtol=1e-5)
    w = random_directions(rng, 300, upper=True)
    point = rng.integers(0, 3, 300)
    full = evaluate_faired(faired, basis, point, w)
    half = evaluate_faired(faired.astype(np.float16), basis, point, w)
    assert np.max(np.abs(half - full)) < 2e-3 * max(1.0, np.abs(faired).max())


def test_energy_definitions(basis):
    rng = np.random.default_rng(4)
    values = rng.normal(size=(3, basis.num_vertices, 3))
    lumis = sample(basis, values, [5, 0, 7], rng, noise=0.1)
    ids, weights = basis.locate(lumis.directions, dtype=np.float64)
    fitted = basis.evaluate(values, ids, weights, point_index=lumis.sample_points())
    sq = np.sum((fitted - lumis.colors) ** 2, axis=1)
    np.testing.assert_allclose(dist_energy(values, lumis, basis), [sq[:5].mean(), 0, sq[5:].mean()])
    lap = np.stack([basis.laplacian @ v for v in values])
    thin = np.sum(lap**2, axis=(1, 2)) / basis.num_vertices
    np.testing.assert_allclose(thin_energy(values, basis), thin)
    np.testing.assert_allclose(
        energy(values, lumis, basis, lam=0.3), dist_energy(values, lumis, basis) + 0.3 * thin
    )


# --------------------------------------------------------------------------------------
# Function quantization (Sec. 4.5)


@pytest.fixture(scope="module")
def four_functions(basis):
    rng = np.random.default_rng(5)
    truth = np.stack([smooth_function(basis, rng) for _ in range(4)])
    labels = np.repeat(np.arange(4), 40)
    lumis = sample(basis, truth[labels], np.full(len(labels), 30), rng)
    return truth, labels, lumis


def test_fq_recovers_four_functions(basis, four_functions):
    truth, labels, lumis = four_functions
    codebook = quantize(lumis, basis, num_codewords=4, lam=LAM, seed=0)
    assert codebook.codewords.shape == (4, basis.num_vertices, 3)
    assert codebook.codewords.dtype == np.float32
    assert_non_increasing(codebook.energy_history)
    indices, energies = project_codebook(lumis, codebook, basis, lam=LAM)
    # Each true function maps to one codeword, and distinct functions to distinct ones.
    mapping = [np.unique(indices[labels == k]) for k in range(4)]
    assert all(len(m) == 1 for m in mapping)
    mapping = np.array([m[0] for m in mapping])
    assert len(set(mapping.tolist())) == 4
    # 1200 samples per codeword (about 20 per vertex) with colour noise sigma = 0.01:
    # vertex values within sigma in RMS, the worst of the 792 within a few sigma.
    error = codebook.codewords[mapping] - truth
    assert np.sqrt(np.mean(error**2)) < 0.6 * NOISE
    assert np.max(np.abs(error)) < 6 * NOISE
    # The reported energies are E_lambda of the chosen codewords.
    direct = energy(codebook.codewords[indices].astype(np.float64), lumis, basis, lam=LAM)
    np.testing.assert_allclose(energies, direct, rtol=1e-9, atol=1e-12)
    assert np.mean(energies) < 3 * 3 * NOISE**2


def test_fq_codebook_size_need_not_be_a_power_of_two(basis, four_functions):
    _, _, lumis = four_functions
    codebook = quantize(lumis, basis, num_codewords=3, lam=LAM, training_size=100, seed=1)
    assert codebook.num_codewords == 3 and len(codebook.training_points) == 100
    assert_non_increasing(codebook.energy_history)


def test_projection_chunking_does_not_change_results(basis, four_functions):
    # Same assignments; energies equal up to the rounding of differently blocked matrix
    # products (absolute 1e-14 on energies of order 1e-4, colours of order 1).
    _, _, lumis = four_functions
    codebook = quantize(lumis, basis, num_codewords=4, lam=LAM, max_relocations=0)
    whole = project_codebook(lumis, codebook, basis, lam=LAM)
    chunked = project_codebook(lumis, codebook, basis, lam=LAM, chunk_samples=7)
    np.testing.assert_array_equal(whole[0], chunked[0])
    np.testing.assert_allclose(whole[1], chunked[1], rtol=1e-12, atol=1e-14)
    prototypes = codebook.codewords[:3]
    whole = project_prototypes(lumis, prototypes, basis, lam=LAM)
    chunked = project_prototypes(lumis, prototypes, basis, lam=LAM, chunk_samples=11)
    np.testing.assert_allclose(whole[0], chunked[0], atol=1e-7)
    np.testing.assert_allclose(whole[1], chunked[1], rtol=1e-12, atol=1e-14)
    subspaces = codebook.codewords.reshape(2, 2, basis.num_vertices, 3)
    whole = project_hybrid(lumis, subspaces, basis, lam=LAM)
    chunked = project_hybrid(lumis, subspaces, basis, lam=LAM, chunk_samples=5)
    np.testing.assert_array_equal(whole[0], chunked[0])
    np.testing.assert_allclose(whole[1], chunked[1], atol=1e-7)
    np.testing.assert_allclose(whole[2], chunked[2], rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------------------
# Principal function analysis (Sec. 4.6)


def test_pfa_recovers_barycentric_coefficients(basis):
    rng = np.random.default_rng(6)
    ends = np.stack([smooth_function(basis, rng) for _ in range(2)])
    t = np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 148)])
    coef = np.stack([t, 1 - t], axis=1)
    lumis = sample(basis, np.einsum("nk,kvc->nvc", coef, ends), np.full(150, 30), rng)
    # The spring makes the hull tight (any segment containing the data fits them as
    # well); mu = 3e-4 pulls it in within the default iterations, biasing b by < 0.02.
    result = principal_functions(lumis, basis, dim=1, lam=LAM, mu=3e-4)
    assert result.prototypes.shape == (2, basis.num_vertices, 3) and result.dim == 1
    assert_non_increasing(result.energy_history)
    got, energies = project_prototypes(lumis, result, basis, lam=LAM)
    assert got.dtype == np.float32 and np.all(got >= 0)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-6)
    error = min(np.max(np.abs(got[:, list(p)] - coef)) for p in permutations(range(2)))
    assert error < 0.03
    mixed = np.einsum("nk,kvc->nvc", got.astype(np.float64), result.prototypes)
    np.testing.assert_allclose(
        energies, energy(mixed, lumis, basis, lam=LAM), rtol=1e-5, atol=1e-10
    )


def test_projection_onto_the_hull_is_the_exact_minimum(basis):
    rng = np.random.default_rng(7)
    prototypes = np.stack([smooth_function(basis, rng) for _ in range(3)])
    # Data off the subspace, so that many optima lie on edges or vertices of the hull.
    lumis = sample(basis, np.stack([smooth_function(basis, rng) for _ in range(6)]), [8] * 6, rng)
    got, energies = project_prototypes(lumis, prototypes, basis, lam=LAM)
    step = np.linspace(0, 1, 101)
    a, b = np.meshgrid(step, step, indexing="ij")
    keep = a + b <= 1 + 1e-12
    grid = np.stack([a[keep], b[keep], np.clip(1 - a[keep] - b[keep], 0, None)], axis=1)
    for i in range(6):
        one = lumis.subset([i])
        values = np.einsum("gk,kvc->gvc", grid, prototypes)
        brute = energy(values, one.subset(np.zeros(len(grid), int)), basis, lam=LAM)
        assert energies[i] <= brute.min() + 1e-9
        assert energies[i] >= brute.min() - 0.05 * brute.min()  # the grid is 0.01 fine


@pytest.mark.parametrize("q", [2, 3, 5, 7, 9])
def test_the_active_set_simplex_qp_finds_the_enumerated_minimum(q):
    from estimate._simplex import ENUMERATE_MAX_Q, _simplex_qp, _simplex_qp_active_set
    from estimate._simplex import _simplex_qp_enumerated as enumerated

    rng = np.random.default_rng(q)
    n = 400
    a = rng.normal(size=(n, q, max(1, q // 2)))
    h = a @ a.transpose(0, 2, 1)  # rank deficient: optima on faces of every size
    h[: n // 3] += 0.1 * np.eye(q)
    dup = slice(n // 3, n // 2)  # two identical prototypes
    h[dup, :, 1], h[dup, 1, :] = h[dup, :, 0], h[dup, 0, :]
    g = rng.normal(size=(n, q))
    c0 = 50.0 + 10.0 * np.abs(rng.normal(size=n))

    def objective(beta):
        quad = np.einsum("ni,nij,nj->n", beta, h, beta)
        return quad - 2.0 * np.einsum("ni,ni->n", beta, g) + c0

    beta, value, done = _simplex_qp_active_set(h, g, c0)
    reference, _ = enumerated(h, g, c0)
    assert np.all(done)
    assert np.all(beta >= 0) and np.allclose(beta.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(objective(beta), objective(reference), rtol=0, atol=1e-9)
    np.testing.assert_allclose(value, objective(beta), rtol=0, atol=1e-9)
    # Interior optima too (every index in the support), and vertices: not only edges.
    sizes = np.count_nonzero(reference > 1e-9, axis=1)
    assert sizes.min() == 1 and (q == 2 or sizes.max() >= 3)
    # Above the enumeration limit _simplex_qp takes this path; a point it leaves
    # unconverged (here: no iterations at all) is enumerated, so the answer is the same.
    if q > ENUMERATE_MAX_Q:
        _, _, none_done = _simplex_qp_active_set(h, g, c0, max_iterations=0)
        assert not np.any(none_done)
        fast, _ = _simplex_qp(h, g, c0)
        np.testing.assert_allclose(objective(fast), objective(reference), rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------
# Hybrid: a codebook of subspaces (Sec. 7)


def test_hybrid_separates_two_one_dimensional_families(basis):
    rng = np.random.default_rng(8)
    families = np.stack(
        [np.stack([smooth_function(basis, rng) for _ in range(2)]) for _ in range(2)]
    )
    family = np.repeat([0, 1], 60)
    t = rng.uniform(0, 1, 120)
    coef = np.stack([t, 1 - t], axis=1)
    values = np.einsum("nk,nkvc->nvc", coef, families[family])
    lumis = sample(basis, values, np.full(120, 30), rng)
    result = hybrid(lumis, basis, num_subspaces=2, dim=1, lam=LAM, mu=1e-6, max_iterations=10)
    assert result.prototypes.shape == (2, 2, basis.num_vertices, 3)
    assert_non_increasing(result.energy_history)
    assignments, coefficients, energies = project_hybrid(lumis, result, basis, lam=LAM)
    first, second = np.unique(assignments[family == 0]), np.unique(assignments[family == 1])
    assert len(first) == 1 and len(second) == 1 and first[0] != second[0]
    assert np.all(coefficients >= 0)
    np.testing.assert_allclose(coefficients.sum(axis=1), 1.0, atol=1e-6)
    assert np.mean(energies) < 3 * 3 * NOISE**2


# --------------------------------------------------------------------------------------
# Evaluation helpers and points without samples


def test_evaluation_helpers_add_the_median(basis):
    rng = np.random.default_rng(9)
    n, k = 4, 50
    medians = rng.random((n, 3)).astype(np.float32)
    point = rng.integers(0, n, k)
    w = random_directions(rng, k)
    ids, weights = basis.locate(w, dtype=np.float64)
    codewords = rng.normal(size=(3, basis.num_vertices, 3)).astype(np.float32)
    indices = np.array([2, 0, 1, 2])
    expected = medians[point] + basis.evaluate(
        codewords[indices].astype(np.float64), ids, weights, point_index=point
    )
    got = evaluate_fq(medians, Codebook(codewords), indices, basis, point, w)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    coefficients = rng.dirichlet(np.ones(3), n)
    mixed = np.einsum("nk,kvc->nvc", coefficients, codewords)
    expected = medians[point] + basis.evaluate(mixed, ids, weights, point_index=point)
    np.testing.assert_allclose(
        evaluate_pfa(medians, codewords, coefficients, basis, point, w), expected, atol=1e-5
    )
    subspaces = np.stack([codewords, codewords[::-1]])
    assignments = np.array([0, 1, 1, 0])
    mixed = np.einsum("nk,nkvc->nvc", coefficients, subspaces[assignments])
    expected = medians[point] + basis.evaluate(mixed, ids, weights, point_index=point)
    got = evaluate_hybrid(medians, subspaces, assignments, coefficients, basis, point, w)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_allclose(
        evaluate_faired(mixed, basis, point, w, medians=medians), expected, atol=1e-5
    )
    with pytest.raises(EstimateError, match="directions"):
        evaluate_fq(medians, codewords, indices, basis, point, w[:-1])


def test_points_without_samples_are_handled(basis):
    rng = np.random.default_rng(10)
    truth = np.stack([smooth_function(basis, rng) for _ in range(4)])
    lumis = sample(basis, truth, [0, 20, 0, 25], rng)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    normals[0] = 0.0  # a point without samples may have no normal either
    medians, residual = median_and_reflect(lumis, normals)
    assert np.all(medians[[0, 2]] == 0)
    assert np.all(fair(residual, basis, lam=LAM)[[0, 2]] == 0)
    np.testing.assert_array_equal(dist_energy(truth, residual, basis)[[0, 2]], 0.0)
    codebook = quantize(residual, basis, num_codewords=2, lam=LAM)
    indices, energies = project_codebook(residual, codebook, basis, lam=LAM)
    assert np.all(np.isfinite(energies)) and np.all((indices >= 0) & (indices < 2))
    prototypes = principal_functions(residual, basis, dim=1, lam=LAM, mu=1e-4)
    coefficients, energies = project_prototypes(residual, prototypes, basis, lam=LAM)
    assert np.all(np.isfinite(coefficients)) and np.all(np.isfinite(energies))
    np.testing.assert_allclose(coefficients.sum(axis=1), 1.0, atol=1e-6)
    empty = DataLumispheres(np.zeros(3, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    with pytest.raises(EstimateError, match="at least one point"):
        quantize(empty, basis, num_codewords=2, lam=LAM)


# --------------------------------------------------------------------------------------
# Choosing lambda by set-aside photos


def test_select_samples_keeps_points_and_order():
    lumis = DataLumispheres(
        offsets=[0, 2, 2, 5],
        directions=np.tile([0.0, 0.0, 1.0], (5, 1)),
        colors=np.arange(15, dtype=float).reshape(5, 3),
        photo_ids=[0, 1, 0, 1, 2],
    )
    part = lumis.select_samples(np.array([False, True, True, False, True]))
    assert part.num_points == 3 and list(part.counts) == [1, 0, 2]
    np.testing.assert_array_equal(part.photo_ids, [1, 0, 2])
    with pytest.raises(EstimateError, match=r"keep: expected a \(5,\) bool mask"):
        lumis.select_samples(np.ones(4, bool))


def test_select_lambda_sets_aside_every_fifth_photo_and_takes_the_least_error(basis):
    rng = np.random.default_rng(3)
    lumis = sample(
        basis, np.stack([smooth_function(basis, rng) for _ in range(20)]), [30] * 20, rng
    )
    photo_ids = rng.integers(0, 12, lumis.num_samples).astype(np.int32)
    lumis = DataLumispheres(lumis.offsets, lumis.directions, lumis.colors, photo_ids)
    aside = np.isin(photo_ids, [0, 5, 10])
    seen = []

    def predict(fit_part, lam, idx, dirs):
        # The fit never sees a set-aside photo; the queries are exactly those samples.
        assert not np.isin(fit_part.photo_ids, [0, 5, 10]).any()
        assert fit_part.num_points == lumis.num_points
        assert len(idx) == aside.sum()
        np.testing.assert_array_equal(dirs, lumis.directions[aside])
        seen.append(lam)
        # A predictor whose error is |log10(lam) + 1| times a unit offset.
        return lumis.colors[aside] + abs(np.log10(lam) + 1.0)

    best, curve = select_lambda(lumis, predict, [1e-3, 1e-2, 0.1, 1.0, 10.0])
    assert best == 0.1 and seen == [1e-3, 1e-2, 0.1, 1.0, 10.0]
    assert [c["validation_rms"] for c in curve] == pytest.approx([2, 1, 0, 1, 2], abs=1e-6)


def test_select_lambda_with_fairing_avoids_overfitting_noise(basis):
    """Noisy samples of smooth functions: the selection picks a lambda that predicts the
    set-aside photos better than the smallest candidate (which interpolates the noise)."""
    rng = np.random.default_rng(4)
    truth = np.stack([smooth_function(basis, rng) for _ in range(40)])
    lumis = sample(basis, truth, [25] * 40, rng, noise=0.2)
    lumis = DataLumispheres(
        lumis.offsets,
        lumis.directions,
        lumis.colors,
        rng.integers(0, 10, lumis.num_samples).astype(np.int32),
    )

    def predict(part, lam, idx, dirs):
        return evaluate_faired(fair(part, basis, lam=lam), basis, idx, dirs)

    best, curve = select_lambda(lumis, predict, [1e-6, 1e-3, 1e-1, 10.0])
    errors = {c["lambda"]: c["validation_rms"] for c in curve}
    assert best > 1e-6 and errors[best] < 0.9 * errors[1e-6]
    with pytest.raises(EstimateError, match="at least 2 photos"):
        one_photo = DataLumispheres(
            lumis.offsets, lumis.directions, lumis.colors, np.zeros(lumis.num_samples, np.int32)
        )
        select_lambda(one_photo, predict, [1.0])


def test_a_faired_field_too_large_for_memory_is_refused_naming_the_way_out():
    from estimate._stages import _check_fair_fits

    _check_fair_fits(1000, 1026)  # 6 MB: goes on
    with pytest.raises(EstimateError, match=r"1,000,000,000 points x 1026 directions is "
                       r"6156\.0 GB stored.*--spacing-px"):  # fmt: skip
        _check_fair_fits(10**9, 1026)
