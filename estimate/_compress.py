"""Function quantization (FQ), principal function analysis (PFA) and a hybrid of the
two, a codebook of low-dimensional subspaces (Wood et al. 2000, Sec. 4.5, 4.6, 7): the
fitted models, the functions that train them and the projection of every grid point
onto them. The engine they share is :mod:`estimate._codebook`.

FQ, PFA and the hybrid: one engine
----------------------------------
All three are a codebook of K affine subspaces of lumisphere space, each the convex
hull of Q prototypes: FQ is Q = 1 (a codeword), PFA is K = 1 (Q = q + 1 prototypes), the
hybrid of Sec. 7 is both. One Lloyd-type engine fits them to a random training subset of
grid points by coordinate descent on

    J = 1/T sum_i [ E_lambda(P_{s_i}(beta_i), L_i) + mu S(P_{s_i}) ],
    S(P_s) = sum_k ||P_sk - mean_k P_sk||^2,  ||X||^2 = sum of squared values / V,

alternating (1) projection: per point, the subspace and barycentric coordinates of least
cost, over the irregular samples (a Q-unknown simplex-constrained quadratic program per
point and subspace, solved exactly by enumerating the faces of the simplex), and (2)
optimisation: per subspace, the prototypes minimising its members' energy for fixed
coefficients, one exact linear solve of size QV shared by the three colour channels. For
K = 1 this is exactly the paper's PFA objective (Sec. 4.6), fitted by exact alternation
instead of the paper's non-linear CG; for Q = 1 it is the paper's FQ (Sec. 4.5). Each
step cannot increase J, so the recorded energy history is non-increasing. With Q > 1
plain alternation creeps (the spring pulls the prototypes in while the hull constraint
holds them out), so each prototype step is over-relaxed, doubled while J still falls: on
the simulated session of tests/system (grid points of commit f640b95) PFA (q = 2) then
reaches J = 8.55e-4 in 50 iterations instead of 8.83e-4 (converged: 8.50e-4), 24.15 dB
held-out PSNR against 24.02.

Codebooks grow by splitting (Sec. 4.5): after convergence the highest-distortion
subspaces are cloned. FQ perturbs the clone by small random noise; a subspace with Q > 1
is split along the principal direction of its members' coefficients and both halves are
refitted (a random translation would not separate members that the subspace already
fits: their residuals are orthogonal to it). Empty clusters are re-seeded from the
worst-fitting points. At the final size a few LBG-U relocations (Fritzke 1997) move the
least useful subspace to split the most distorted one, kept only if J decreases; plain
LBG doubling otherwise gets stuck when an early split puts three of four clusters on one
side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._codebook import (
    _check_count,
    _check_mu,
    _Engine,
    _pca_simplex,
    _project,
    _spring,
    _training_samples,
)
from ._data import (
    _OUTER_SAMPLES,
    _as_prototypes,
    _check_basis,
    _check_lam,
    _check_lumis,
    _point_chunks,
    _Samples,
)
from ._lumisphere import EstimateError

__all__ = [
    "Codebook",
    "Prototypes",
    "SubspaceCodebook",
    "hybrid",
    "principal_functions",
    "project_codebook",
    "project_hybrid",
    "project_prototypes",
    "quantize",
]


# --------------------------------------------------------------------------------------
# Function quantization (Sec. 4.5)


@dataclass(frozen=True, eq=False)
class Codebook:
    """A function-quantization codebook.

    Attributes
    ----------
    codewords : (K, V, 3) float32, lumisphere vertex values (median-removed, reflected
        frame), linear RGB
    energy_history : mean training E_lambda after every Lloyd projection (and after each
        accepted relocation), non-increasing
    training_points : (T,) int64, the grid points trained on, or None
    """

    codewords: np.ndarray
    energy_history: tuple[float, ...] = ()
    training_points: np.ndarray | None = None

    @property
    def num_codewords(self) -> int:
        return len(self.codewords)


def quantize(
    lumis,
    basis,
    *,
    num_codewords: int,
    lam: float,
    training_size: int | None = 10000,
    seed: int = 0,
    max_iterations: int = 30,
    tolerance: float = 1e-3,
    perturbation: float = 0.01,
    max_relocations: int = 3,
    chunk_samples: int | None = None,
) -> Codebook:
    """Function quantization: a codebook of lumispheres fitted to the irregular samples.

    Parameters
    ----------
    lumis : DataLumispheres, usually the residual of :func:`median_and_reflect`
    basis : LumisphereBasis
    num_codewords : int >= 1, K (need not be a power of two)
    lam : float > 0, weight of E_thin
    training_size : points in the random training subset (None: all points with samples)
    seed : seed of the training subset and of the split perturbations
    max_iterations : Lloyd iterations at most per codebook size
    tolerance : stop a Lloyd run when the relative decrease of the energy is below this
    perturbation : split perturbation, relative to the cluster's RMS fitting error
    max_relocations : LBG-U relocation attempts at the final size (0: plain LBG)
    chunk_samples : samples per projection chunk (None: from a 64 MB budget)

    Returns
    -------
    Codebook

    Notes
    -----
    Wood et al. 2000, Sec. 4.5: Lloyd iteration with projection k_i = argmin_k
    E_lambda(P_k, L_i) over the irregular samples and optimisation P_k = argmin
    sum_{i in cluster k} E_lambda(F, L_i), one V x V solve per codeword; the codebook
    starts with one codeword and grows by splitting the highest-distortion codewords
    (clone plus noise) until K. See the module docstring for re-seeding and relocation.
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam = _check_lam(lam)
    num_codewords = _check_count(num_codewords, "num_codewords", 1)
    points, samples, rng = _training_samples(lumis, basis, training_size, seed)
    engine = _Engine(
        samples,
        basis,
        lam=lam,
        mu=0.0,
        max_iterations=_check_count(max_iterations, "max_iterations", 0),
        tolerance=float(tolerance),
        perturbation=float(perturbation),
        rng=rng,
        chunk_samples=chunk_samples,
    )
    first = np.zeros((1, 1, basis.num_vertices, 3))
    everyone = np.zeros(samples.num_points, dtype=np.int64)
    first = engine.update(first, everyone, np.ones((samples.num_points, 1)))
    prototypes, _ = engine.fit(
        first, num_codewords, _check_count(max_relocations, "max_relocations", 0)
    )
    return Codebook(
        codewords=prototypes[:, 0].astype(np.float32),
        energy_history=tuple(engine.history),
        training_points=points,
    )


def _outer_projection(lumis, basis, prototypes, *, lam, subspace_cost, chunk_samples):
    """Project all points chunk by chunk (located per chunk, so memory stays bounded)."""
    n = lumis.num_points
    q = prototypes.shape[1]
    labels = np.zeros(n, dtype=np.int64)
    beta = np.zeros((n, q))
    energies = np.zeros(n)
    outer = max(_OUTER_SAMPLES, chunk_samples or 0)
    for p0, p1 in _point_chunks(lumis.offsets, max_samples=outer, max_points=1 << 30):
        samples = _Samples.locate(lumis.slice(p0, p1), basis)
        proj = _project(
            samples,
            prototypes,
            basis,
            lam=lam,
            subspace_cost=subspace_cost,
            chunk_samples=chunk_samples,
        )
        labels[p0:p1], beta[p0:p1], energies[p0:p1] = proj.labels, proj.beta, proj.energy
    return labels, beta, energies


def project_codebook(
    lumis, codebook, basis, *, lam: float, chunk_samples: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Project every point onto the codebook.

    Parameters
    ----------
    lumis : DataLumispheres, n points (the same frame as the codebook's training data)
    codebook : Codebook
    basis : LumisphereBasis
    lam : float > 0, weight of E_thin (as in training)
    chunk_samples : samples per chunk (None: from a 64 MB budget); results do not depend
        on it

    Returns
    -------
    indices : (n,) int32, k_i = argmin_k E_lambda(P_k, L_i); points without samples get
        the smoothest codeword
    energies : (n,) float64, E_lambda(P_{k_i}, L_i)

    Notes
    -----
    Wood et al. 2000, Sec. 4.5, final projection of all grid points.
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam = _check_lam(lam)
    codewords = np.asarray(codebook.codewords, dtype=np.float64)
    if codewords.ndim != 3 or codewords.shape[1:] != (basis.num_vertices, 3):
        raise EstimateError(
            f"codebook.codewords: expected (K, {basis.num_vertices}, 3), found {codewords.shape}"
        )
    labels, _, energies = _outer_projection(
        lumis,
        basis,
        codewords[:, None],
        lam=lam,
        subspace_cost=np.zeros(len(codewords)),
        chunk_samples=chunk_samples,
    )
    return labels.astype(np.int32), energies


# --------------------------------------------------------------------------------------
# Principal function analysis (Sec. 4.6)


@dataclass(frozen=True, eq=False)
class Prototypes:
    """Prototypes of a PFA subspace.

    Attributes
    ----------
    prototypes : (q+1, V, 3) float32, lumisphere vertex values, linear RGB
    energy_history : training objective 1/T sum_i E_lambda + mu sum_k ||P_k - P_mean||^2
        after every projection, non-increasing
    training_points : (T,) int64 or None
    """

    prototypes: np.ndarray
    energy_history: tuple[float, ...] = ()
    training_points: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """q, the dimension of the affine subspace."""
        return len(self.prototypes) - 1


def principal_functions(
    lumis,
    basis,
    *,
    dim: int,
    lam: float,
    mu: float,
    training_size: int | None = 10000,
    seed: int = 0,
    max_iterations: int = 50,
    tolerance: float = 1e-4,
    chunk_samples: int | None = None,
) -> Prototypes:
    """Principal function analysis: q+1 prototypes whose convex hull fits the data.

    Parameters
    ----------
    lumis : DataLumispheres, usually the residual of :func:`median_and_reflect`
    basis : LumisphereBasis
    dim : int >= 0, q
    lam : float > 0, weight of E_thin
    mu : float >= 0, spring weight keeping the prototypes together
    training_size, seed, max_iterations, tolerance, chunk_samples : as in :func:`quantize`

    Returns
    -------
    Prototypes

    Notes
    -----
    Wood et al. 2000, Sec. 4.6: minimises 1/T sum_i E_lambda(pi_V(L_i), L_i) +
    mu sum_k ||P_k - P_mean||^2, pi_V the projection restricted to the convex hull of the
    prototypes. The paper uses non-linear CG; here the objective is minimised by exact
    alternation (projection with fixed prototypes: a small QP per point; prototypes with
    fixed coefficients: one (q+1)V linear solve), which cannot increase it. Initialised
    with a regular simplex in the leading principal directions of the faired training
    lumispheres that contains all their principal coordinates.
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam, mu = _check_lam(lam), _check_mu(mu)
    q = _check_count(dim, "dim", 0)
    points, samples, rng = _training_samples(lumis, basis, training_size, seed)
    engine = _Engine(
        samples,
        basis,
        lam=lam,
        mu=mu,
        max_iterations=_check_count(max_iterations, "max_iterations", 0),
        tolerance=float(tolerance),
        perturbation=0.0,
        rng=rng,
        chunk_samples=chunk_samples,
    )
    initial = _pca_simplex(samples, basis, q, lam)[None]
    prototypes, _ = engine.fit(initial, 1, 0)
    return Prototypes(
        prototypes=prototypes[0].astype(np.float32),
        energy_history=tuple(engine.history),
        training_points=points,
    )


def project_prototypes(
    lumis, prototypes, basis, *, lam: float, chunk_samples: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Project every point onto the convex hull of the prototypes.

    Parameters
    ----------
    lumis : DataLumispheres, n points
    prototypes : Prototypes, or its (q+1, V, 3) array
    basis : LumisphereBasis
    lam : float > 0
    chunk_samples : as in :func:`project_codebook`

    Returns
    -------
    coefficients : (n, q+1) float32, barycentric (>= 0, summing to 1), the exact
        minimiser of E_lambda(sum_k b_k P_k, L_i) over the simplex
    energies : (n,) float64, that minimum

    Notes
    -----
    Wood et al. 2000, Sec. 4.6, pi_V restricted to the convex hull of the prototypes.
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam = _check_lam(lam)
    protos = _as_prototypes(prototypes, basis)
    _, beta, energies = _outer_projection(
        lumis, basis, protos[None], lam=lam, subspace_cost=np.zeros(1), chunk_samples=chunk_samples
    )
    return beta.astype(np.float32), energies


# --------------------------------------------------------------------------------------
# Hybrid: a codebook of subspaces (Sec. 7)


@dataclass(frozen=True, eq=False)
class SubspaceCodebook:
    """A codebook of K affine subspaces, each the convex hull of q+1 prototypes.

    Attributes
    ----------
    prototypes : (K, q+1, V, 3) float32, linear RGB
    energy_history : training objective J (module docstring) after every projection and
        accepted relocation, non-increasing
    training_points : (T,) int64 or None
    """

    prototypes: np.ndarray
    energy_history: tuple[float, ...] = ()
    training_points: np.ndarray | None = None

    @property
    def num_subspaces(self) -> int:
        return self.prototypes.shape[0]

    @property
    def dim(self) -> int:
        return self.prototypes.shape[1] - 1


def hybrid(
    lumis,
    basis,
    *,
    num_subspaces: int,
    dim: int,
    lam: float,
    mu: float,
    training_size: int | None = 10000,
    seed: int = 0,
    max_iterations: int = 30,
    tolerance: float = 1e-3,
    perturbation: float = 0.01,
    max_relocations: int = 3,
    chunk_samples: int | None = None,
    start_points: int | None = 2500,
    coarse_tolerance: float | None = 1e-2,
) -> SubspaceCodebook:
    """k-subspaces: a codebook of K PFA subspaces of dimension q (Wood et al. Sec. 7).

    Parameters
    ----------
    num_subspaces : int >= 1, K
    dim : int >= 0, q (q = 0 is FQ, K = 1 is PFA)
    lam, mu : as in :func:`principal_functions`
    start_points : int or None
        Training points the PCA start is faired from (None: all of them); PFA's own
        start uses all.
    coarse_tolerance : float or None
        Relative tolerance of the Lloyd runs before the last split (None: ``tolerance``).
    other parameters : as in :func:`quantize`

    Returns
    -------
    SubspaceCodebook

    Notes
    -----
    Wood et al. 2000, Sec. 7 names the idea. Starts from PFA on the training set and
    grows like FQ (Sec. 4.5): each point is assigned to the subspace of least projected
    E_lambda + mu S(P_s), each subspace is refitted to its cluster by the PFA prototype
    solve; splits separate a subspace's members along their principal coefficient
    direction (see the module docstring).
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam, mu = _check_lam(lam), _check_mu(mu)
    q = _check_count(dim, "dim", 0)
    num_subspaces = _check_count(num_subspaces, "num_subspaces", 1)
    points, samples, rng = _training_samples(lumis, basis, training_size, seed)
    engine = _Engine(
        samples,
        basis,
        lam=lam,
        mu=mu,
        max_iterations=_check_count(max_iterations, "max_iterations", 0),
        tolerance=float(tolerance),
        perturbation=float(perturbation),
        rng=rng,
        chunk_samples=chunk_samples,
    )
    initial = _pca_simplex(
        samples, basis, q, lam, max_points=start_points, rng=np.random.default_rng(seed + 1)
    )[None]
    prototypes, _ = engine.fit(
        initial,
        num_subspaces,
        _check_count(max_relocations, "max_relocations", 0),
        coarse=coarse_tolerance,
    )
    return SubspaceCodebook(
        prototypes=prototypes.astype(np.float32),
        energy_history=tuple(engine.history),
        training_points=points,
    )


def project_hybrid(
    lumis,
    subspaces,
    basis,
    *,
    lam: float,
    mu: float = 0.0,
    chunk_samples: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project every point onto its best subspace of a :class:`SubspaceCodebook`.

    Parameters
    ----------
    lumis : DataLumispheres, n points
    subspaces : SubspaceCodebook, or its (K, q+1, V, 3) array
    basis : LumisphereBasis
    lam : float > 0
    mu : float >= 0: each subspace's cost is E_lambda + mu S(P_s), as in training; the
        default 0 assigns by E_lambda alone (the best fit)
    chunk_samples : as in :func:`project_codebook`

    Returns
    -------
    assignments : (n,) int32, the subspace of each point
    coefficients : (n, q+1) float32, barycentric in that subspace
    energies : (n,) float64, E_lambda of the projection
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam, mu = _check_lam(lam), _check_mu(mu)
    protos = np.asarray(getattr(subspaces, "prototypes", subspaces), dtype=np.float64)
    if protos.ndim != 4 or protos.shape[2:] != (basis.num_vertices, 3):
        raise EstimateError(
            f"subspaces: expected (K, q+1, {basis.num_vertices}, 3), found {protos.shape}"
        )
    labels, beta, energies = _outer_projection(
        lumis,
        basis,
        protos,
        lam=lam,
        subspace_cost=mu * _spring(protos),
        chunk_samples=chunk_samples,
    )
    return labels.astype(np.int32), beta.astype(np.float32), energies
