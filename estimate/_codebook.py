"""The subspace-codebook engine behind FQ, PFA and the hybrid: a codebook of K affine
subspaces of lumisphere space, each the convex hull of Q prototypes (FQ: Q = 1; PFA:
K = 1; hybrid: both > 1), fitted to a training set by a Lloyd-type alternation (Wood et
al. 2000, Sec. 4.5, 4.6, 7).

The objective J, its two steps and how codebooks grow are described in
:mod:`estimate._compress`, whose functions (``quantize``, ``principal_functions``,
``hybrid``) drive this engine. It holds the projection step (:func:`_project`), the
prototype step (:func:`_update_prototypes`), the PFA initialisation
(:func:`_pca_simplex`), the Lloyd driver with its over-relaxation, splits, re-seeding and
relocations (:class:`_Engine`) and the choice of the training subset.

Both steps only need, per point, the sufficient statistics of its samples: G = A^T A
(which couples only vertices sharing a triangle, so it is stored on the V + E vertex
pairs: 1026 numbers for s = 3), b = A^T c and c0 = sum |c|^2, since
sum_j |F(w_j) - c_j|^2 = <F, G F> - 2 <F, b> + c0. Projecting n points onto K codewords is
then two dense matrix products, (n x 1026) (1026 x K) and (n x 3V) (3V x K), instead of
evaluating K lumispheres at every sample (15 times faster at K = 256). A training set's
statistics are computed once and kept (up to 512 MB); all-points projections compute
them chunk by chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg

from ._data import _CHUNK_BYTES, _OUTER_SAMPLES, _pair_products, _point_chunks, _Samples
from ._fairing import _fair_samples
from ._lumisphere import EstimateError, LumisphereBasis
from ._simplex import _simplex_qp

# --------------------------------------------------------------------------------------
# The subspace-codebook engine (FQ: Q = 1; PFA: K = 1; hybrid: both > 1)


def _spring(prototypes: np.ndarray) -> np.ndarray:
    """(K, Q, V, 3) -> (K,): sum_k ||P_k - mean_k P_k||^2, norm = squares summed / V."""
    centred = prototypes - prototypes.mean(axis=1, keepdims=True)
    return np.sum(centred * centred, axis=(1, 2, 3)) / prototypes.shape[2]


def _thin_products(prototypes: np.ndarray, basis: LumisphereBasis, lam: float) -> np.ndarray:
    """(K, Q, V, 3) -> (K, Q, Q): lam <P_k, T P_l> summed over colour channels."""
    k, q, v, _ = prototypes.shape
    lap = basis.apply_laplacian(prototypes.reshape(k * q, v, 3)).reshape(k, q, v * 3)
    return lam * np.einsum("kqx,krx->kqr", lap, lap) / v


@dataclass
class _Projection:
    """Per training point: best subspace, its coefficients, E_lambda and cost."""

    labels: np.ndarray  # (n,) int64
    beta: np.ndarray  # (n, Q) float64
    energy: np.ndarray  # (n,) E_lambda at the projection
    cost: np.ndarray  # (n,) energy + mu S(P_label): what the assignment minimises
    second: np.ndarray  # (n,) least cost among the other subspaces (inf if K = 1)

    @property
    def objective(self) -> float:
        return float(np.mean(self.cost)) if len(self.cost) else 0.0


def _project(
    samples: _Samples,
    prototypes: np.ndarray,
    basis: LumisphereBasis,
    *,
    lam: float,
    subspace_cost: np.ndarray,
    chunk_samples: int | None = None,
) -> _Projection:
    """Project every point onto every subspace; keep the best (and the second best cost).

    With the points' sufficient statistics (:meth:`_Samples.statistics`) the Q x Q
    quadratic of every (point, subspace) pair is two matrix products,

        H = gram_pairs @ pair_products / m + lam <L P_k, L P_l>,  g = (A^T c) @ P / m,

    so the cost does not grow with the number of samples per point beyond one pass over
    them. Points are chunked so that the (points, K, Q, Q) block stays within budget.
    """
    k, q, v, _ = prototypes.shape
    n = samples.num_points
    num_pairs = samples.num_pairs
    products = _pair_products(prototypes, basis).reshape(num_pairs, k * q * q)
    flat = prototypes.transpose(2, 3, 0, 1).reshape(v * 3, k * q)
    thin = _thin_products(prototypes, basis, lam)
    per_point = 8 * (num_pairs + 3 * v + 3 * k * (q * q + q + 2))
    max_points = max(1, _CHUNK_BYTES // per_point)
    max_samples = chunk_samples or max(1, _CHUNK_BYTES // (8 * 24))
    out = _Projection(
        labels=np.zeros(n, dtype=np.int64),
        beta=np.zeros((n, q)),
        energy=np.zeros(n),
        cost=np.zeros(n),
        second=np.full(n, np.inf),
    )
    for p0, p1 in _point_chunks(samples.offsets, max_samples=max_samples, max_points=max_points):
        gram, rhs, c0, counts = samples.statistics(p0, p1)
        num = p1 - p0
        inv = 1.0 / np.maximum(counts, 1)
        h = (gram @ products).reshape(num, k, q, q) * inv[:, None, None, None] + thin[None]
        g = (rhs @ flat).reshape(num, k, q) * inv[:, None, None]
        beta, value = _simplex_qp(h.reshape(-1, q, q), g.reshape(-1, q), np.repeat(c0 * inv, k))
        value = value.reshape(num, k)
        total = value + subspace_cost[None, :]
        best = np.argmin(total, axis=1)
        rows = np.arange(num)
        out.labels[p0:p1] = best
        out.beta[p0:p1] = beta.reshape(num, k, q)[rows, best]
        out.energy[p0:p1] = value[rows, best]
        out.cost[p0:p1] = total[rows, best]
        if k > 1:
            total[rows, best] = np.inf
            out.second[p0:p1] = total.min(axis=1)
    return out


def _update_prototypes(
    samples: _Samples,
    labels: np.ndarray,
    beta: np.ndarray,
    prototypes: np.ndarray,
    which: np.ndarray,
    basis: LumisphereBasis,
    *,
    lam: float,
    mu: float,
) -> np.ndarray:
    """Refit the prototypes of subspaces ``which`` to their members, coefficients fixed.

    For subspace s with members i (labels == s) the prototypes X = (P_s0 .. P_sQ-1)
    minimise sum_i E_lambda(sum_k beta_ik P_sk, L_i) + T_s mu S(P_s), a quadratic with
    normal matrix

        M = sum_i (beta_i beta_i^T) (x) (A_i^T A_i / m_i + lam T) + T_s mu / V (C (x) I_V),

    C = I - 11^T / Q, right-hand side sum_i beta_i (x) A_i^T c_i / m_i, shared by the
    three colour channels. The member sums are accumulated from the points' sufficient
    statistics in one pass for all subspaces. M is solved for the step from the current
    prototypes with a 1e-10 relative ridge, so directions no member constrains (an
    unused prototype with mu = 0) stay where they were and the energy cannot increase.
    Points with label -1 are ignored.
    """
    k, q, v, _ = prototypes.shape
    dim = q * v
    new = prototypes.copy()
    member = labels >= 0
    member_count = np.bincount(labels[member], minlength=k)
    which = np.asarray([s for s in which if member_count[s] > 0], dtype=np.int64)
    if len(which) == 0:
        return new
    local = np.full(k, -1, dtype=np.int64)
    local[which] = np.arange(len(which))
    nb = len(which)
    num_pairs = samples.num_pairs
    gram_sum = np.zeros((nb, q, q, num_pairs))
    rhs_sum = np.zeros((nb, q, v, 3))
    outer_sum = np.zeros((nb, q, q))
    max_points = max(1, _CHUNK_BYTES // (8 * (num_pairs + 3 * v) * 2))
    for p0, p1 in _point_chunks(samples.offsets, max_samples=_OUTER_SAMPLES, max_points=max_points):
        lab = labels[p0:p1]
        slot = np.where(lab >= 0, local[np.where(lab >= 0, lab, 0)], -1)
        keep = np.flatnonzero(slot >= 0)
        if len(keep) == 0:
            continue
        gram, rhs, _, counts = samples.statistics(p0, p1)
        inv = 1.0 / np.maximum(counts[keep], 1)
        coef = beta[p0:p1][keep]
        # (subspace x point) sparse matrices carrying the members' weights: each block
        # sum is one sparse-dense product, without scaled copies of the statistics.
        rows = slot[keep]
        cols = np.arange(len(keep))

        def weighted_sum(weights, values, rows=rows, cols=cols):
            matrix = sp.csr_matrix((weights, (rows, cols)), shape=(nb, len(cols)))
            return (matrix @ values).toarray()

        gram_keep = gram[keep]
        rhs_keep = rhs[keep]
        for kq in range(q):
            for lq in range(kq, q):
                gram_sum[:, kq, lq] += weighted_sum(inv * coef[:, kq] * coef[:, lq], gram_keep)
            rhs_sum[:, kq] += weighted_sum(inv * coef[:, kq], rhs_keep).reshape(nb, v, 3)
        np.add.at(outer_sum, slot[keep], coef[:, :, None] * coef[:, None, :])
    # M is sparse: a vertex couples only to the vertices of its triangles (G) and of its
    # 2-ring (the thin-plate term), so it is assembled and factorised sparse. At s = 4
    # and Q = 3 (QV = 3078) that is milliseconds where a dense Cholesky is seconds.
    thin = sp.csr_matrix(lam * basis.thin_gram)
    spring = sp.kron(sp.csr_matrix(np.eye(q) - 1.0 / q), sp.identity(v), format="csr") * (mu / v)
    rows, cols, half, weight = _pair_layout(basis)
    for j, s in enumerate(which):
        grid = [[None] * q for _ in range(q)]
        for kq in range(q):
            for lq in range(kq, q):
                data = np.concatenate([gram_sum[j, kq, lq], gram_sum[j, kq, lq][half]])
                block = sp.csr_matrix((data * weight, (rows, cols)), shape=(v, v))
                grid[kq][lq] = block
                grid[lq][kq] = block
        system = sp.bmat(grid, format="csr")
        system = system + sp.kron(sp.csr_matrix(outer_sum[j]), thin, format="csr")
        system = system + member_count[s] * spring
        x_old = prototypes[s].reshape(dim, 3)
        residual = rhs_sum[j].reshape(dim, 3) - system @ x_old
        ridge = 1e-10 * system.diagonal().sum() / dim + 1e-300
        system = (system + ridge * sp.identity(dim, format="csr")).tocsc()
        try:
            step = scipy.sparse.linalg.splu(system, permc_spec="MMD_AT_PLUS_A").solve(residual)
            if not np.all(np.isfinite(step)):
                raise RuntimeError("non-finite step")
        except RuntimeError:  # exactly singular: least squares, as the dense path did
            step = scipy.linalg.lstsq(system.toarray(), residual)[0]
        new[s] = (x_old + step).reshape(q, v, 3)
    return new


def _pair_layout(basis: LumisphereBasis):
    """Where the Gram values stored on vertex pairs go in a symmetric (V, V) matrix.

    Returns
    -------
    rows, cols : (P + E,) int, each pair (a, b) at (a, b), then the E off-diagonal pairs
        again at (b, a)
    half : (E,) int, the indices of the off-diagonal pairs (their values are repeated)
    weight : (P + E,) float, the factor of each entry: 1 on the diagonal, 1/2 off it
    """
    pairs = basis.vertex_pairs
    half = np.flatnonzero(pairs[:, 0] != pairs[:, 1])
    rows = np.concatenate([pairs[:, 0], pairs[half, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[half, 0]])
    weight = np.where(rows == cols, 1.0, 0.5)
    return rows, cols, half, weight


def _regular_simplex(q: int) -> np.ndarray:
    """(q+1, q) unit vertices of a regular simplex centred at the origin of R^q."""
    centred = np.eye(q + 1) - 1.0 / (q + 1)
    _, _, vt = np.linalg.svd(centred)
    vertices = centred @ vt[:q].T
    return vertices / np.linalg.norm(vertices, axis=1, keepdims=True)


def _pca_simplex(
    samples: _Samples,
    basis: LumisphereBasis,
    q: int,
    lam: float,
    *,
    max_points: int | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Initial PFA prototypes (q+1, V, 3): a regular simplex in the q leading principal
    directions of the faired training lumispheres, centred at their mean and just large
    enough to contain all their principal coordinates.

    ``max_points``: from at most this many training points, drawn by ``rng`` (the
    fairing of all 10,000 at s = 4 took 7 of the hybrid's 21 s of training; the start
    only needs the mean and leading directions, which the Lloyd iterations then refine
    on every point).

    Notes
    -----
    The smallest containing simplex of that orientation (not centred at the mean) was
    tried too: on the simulated session of tests/system it converged to a worse optimum
    (training J 8.63e-4 against 8.52e-4, held-out PSNR 23.7 against 24.2 dB).
    """
    if max_points is not None and samples.num_points > max_points:
        rng = rng if rng is not None else np.random.default_rng(0)
        samples = samples.take(np.sort(rng.choice(samples.num_points, max_points, replace=False)))
    faired = _fair_samples(samples, basis, lam).reshape(samples.num_points, -1)
    mean = faired.mean(axis=0)
    if q == 0:
        return mean.reshape(1, basis.num_vertices, 3)
    centred = faired - mean
    axes = _leading_axes(centred, q)
    coords = centred @ axes.T  # (T, q)
    vertices = _regular_simplex(q)
    # y lies in the simplex of scale s iff e_k . y >= -s / q for every unit vertex e_k.
    scale = max(float(np.max(-q * coords @ vertices.T, initial=0.0)), 1e-6)
    protos = mean + scale * vertices @ axes
    return protos.reshape(q + 1, basis.num_vertices, 3)


def _leading_axes(centred: np.ndarray, q: int) -> np.ndarray:
    """The q leading principal directions (q, D) of rows ``centred`` (T, D), each signed
    so that its largest component is positive (a convention independent of the solver).

    Lanczos on X^T X through products with X: at s = 4 (D = 3,078) forming the D x D
    covariance and its dense ``eigh`` took 8 s of a 55 s fit.
    """
    dim = centred.shape[1]
    if 4 * q >= dim or dim < 200:
        _, vectors = np.linalg.eigh(centred.T @ centred)
        axes = vectors[:, ::-1][:, :q].T
    else:
        operator = scipy.sparse.linalg.LinearOperator(
            (dim, dim), matvec=lambda v: centred.T @ (centred @ v), dtype=np.float64
        )
        values, vectors = scipy.sparse.linalg.eigsh(
            operator, k=q, which="LA", v0=np.full(dim, dim**-0.5), tol=1e-12
        )
        axes = vectors[:, np.argsort(values)[::-1]].T
    largest = np.argmax(np.abs(axes), axis=1)
    return axes * np.sign(axes[np.arange(q), largest])[:, None]


class _Engine:
    """Lloyd-type fitting of a codebook of subspaces to training samples."""

    def __init__(
        self,
        samples,
        basis,
        *,
        lam,
        mu,
        max_iterations,
        tolerance,
        perturbation,
        rng,
        chunk_samples,
    ):
        self.samples = samples
        self.basis = basis
        self.lam = lam
        self.mu = mu
        self.max_iterations = max_iterations
        self.tolerance = tolerance
        self.perturbation = perturbation
        self.rng = rng
        self.chunk_samples = chunk_samples
        self.history: list[float] = []
        self.max_extrapolation = 64.0
        samples.cache_statistics()

    def project(self, prototypes) -> _Projection:
        return _project(
            self.samples,
            prototypes,
            self.basis,
            lam=self.lam,
            subspace_cost=self.mu * _spring(prototypes),
            chunk_samples=self.chunk_samples,
        )

    def update(self, prototypes, labels, beta, which=None) -> np.ndarray:
        if which is None:
            which = np.arange(len(prototypes))
        return _update_prototypes(
            self.samples, labels, beta, prototypes, which, self.basis, lam=self.lam, mu=self.mu
        )

    def reseed(self, prototypes, proj: _Projection) -> np.ndarray:
        """Empty subspaces restart at the faired lumispheres of the worst-fitting points
        (for Q > 1: the simplex of the point's current subspace, translated there)."""
        members = np.bincount(proj.labels, minlength=len(prototypes))
        empty = np.flatnonzero(members == 0)
        if len(empty) == 0:
            return prototypes
        worst = np.argsort(-proj.cost, kind="stable")[: len(empty)]
        empty = empty[: len(worst)]
        faired = _fair_samples(self.samples.take(worst), self.basis, self.lam)
        out = prototypes.copy()
        for s, point, f in zip(empty, worst, faired, strict=True):
            source = prototypes[proj.labels[point]]
            out[s] = f[None] + (source - source.mean(axis=0, keepdims=True))
        return out

    def lloyd(self, prototypes, history: list[float] | None, tolerance: float | None = None):
        """Alternate projection and optimisation until J decreases by less than the
        relative tolerance; returns the final prototypes and their projection."""
        proj = self.project(prototypes)
        if history is not None:
            history.append(proj.objective)
        for _ in range(self.max_iterations):
            updated = self.update(prototypes, proj.labels, proj.beta)
            reseeded = self.reseed(updated, proj)
            new = self.project(reseeded)
            if reseeded is updated and prototypes.shape[1] > 1:
                updated, new = self.extrapolate(prototypes, updated, new)
            else:
                updated = reseeded
            if history is not None:
                history.append(new.objective)
            decrease = proj.objective - new.objective
            prototypes, proj = updated, new
            tol = self.tolerance if tolerance is None else tolerance
            if decrease <= tol * max(abs(proj.objective), 1e-300):
                break
        return prototypes, proj

    def extrapolate(self, old, updated, proj):
        """Over-relaxation of a prototype step: with Q > 1 the alternation creeps (the
        spring pulls the prototypes in, the hull constraint holds them), so the step is
        doubled while that lowers J. Only improvements are kept: J stays monotone."""
        if self.max_extrapolation < 2:
            return updated, proj
        step = updated - old
        factor = 2.0
        while factor <= self.max_extrapolation:
            trial = old + factor * step
            trial_proj = self.project(trial)
            if not trial_proj.objective < proj.objective:
                break
            updated, proj = trial, trial_proj
            factor *= 2.0
        return updated, proj

    def _perturbation(self, prototypes, proj, s):
        members = proj.labels == s
        rms = np.sqrt(np.mean(proj.cost[members])) if np.any(members) else 0.0
        if not rms > 0:
            rms = float(np.std(prototypes[s])) + 1e-3
        v = prototypes.shape[2]
        return self.perturbation * rms * self.rng.standard_normal((v, 3))

    def _principal_halves(self, proj, s):
        """Members of subspace s on the positive side of their coefficients' principal
        direction, or None when the coefficients do not spread (Q = 1, one member)."""
        members = np.flatnonzero(proj.labels == s)
        if proj.beta.shape[1] < 2 or len(members) < 2:
            return None
        coef = proj.beta[members]
        centred = coef - coef.mean(axis=0)
        if np.linalg.norm(centred) < 1e-9:
            return None
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        side = centred @ vt[0] > 0
        if side.all() or not side.any():
            return None
        return members[side]

    def split(self, prototypes, proj, sources, targets):
        """Clone subspaces ``sources`` into slots ``targets`` (existing or appended)."""
        k = len(prototypes)
        total = max(k, int(np.max(targets)) + 1)
        out = np.zeros((total,) + prototypes.shape[1:])
        out[:k] = prototypes
        labels = proj.labels.copy()
        refit = []
        for s, t in zip(sources, targets, strict=True):
            if t < k:  # a relocated subspace: its members fall back to the second best
                labels[labels == t] = -1
            halves = self._principal_halves(proj, s)
            if halves is None:
                out[t] = prototypes[s] + self._perturbation(prototypes, proj, s)[None]
            else:
                out[t] = prototypes[s]
                labels[halves] = t
                refit.extend([s, t])
        if refit:
            out = self.update(out, labels, proj.beta, which=np.asarray(refit))
        return out

    def fit(self, initial, num_subspaces: int, max_relocations: int, coarse: float | None = None):
        """Lloyd from ``initial``, splits up to ``num_subspaces``, then relocations.
        ``coarse``: the relative tolerance of the Lloyd runs before the last split (their
        optimum is split and moved again at once); None: the engine's tolerance."""

        def tolerance(k):
            return coarse if k < num_subspaces else None

        prototypes, proj = self.lloyd(initial, self.history, tolerance(len(initial)))
        while len(prototypes) < num_subspaces:
            k = len(prototypes)
            num_split = min(k, num_subspaces - k)
            distortion = np.bincount(proj.labels, weights=proj.cost, minlength=k)
            sources = np.argsort(-distortion, kind="stable")[:num_split]
            prototypes = self.split(prototypes, proj, sources, np.arange(k, k + num_split))
            prototypes, proj = self.lloyd(prototypes, self.history, tolerance(len(prototypes)))
        for _ in range(max_relocations if len(prototypes) > 1 else 0):
            k = len(prototypes)
            utility = np.bincount(proj.labels, weights=proj.second - proj.cost, minlength=k)
            distortion = np.bincount(proj.labels, weights=proj.cost, minlength=k)
            useless = int(np.argmin(utility))
            worst = int(np.argmax(np.where(np.arange(k) == useless, -np.inf, distortion)))
            if not utility[useless] < distortion[worst]:
                break
            trial = self.split(prototypes, proj, [worst], [useless])
            trial, trial_proj = self.lloyd(trial, None)
            if not trial_proj.objective < proj.objective * (1.0 - 1e-9):
                break
            prototypes, proj = trial, trial_proj
            self.history.append(proj.objective)
        return prototypes, proj


def _training_samples(lumis, basis, training_size, seed):
    """A random subset of the points that have samples (sorted), located."""
    if training_size is not None and int(training_size) < 1:
        raise EstimateError(f"training_size: expected None or >= 1, found {training_size!r}")
    candidates = np.flatnonzero(lumis.counts > 0)
    if len(candidates) == 0:
        raise EstimateError("lumis: expected at least one point with samples, found none")
    rng = np.random.default_rng(seed)
    if training_size is not None and int(training_size) < len(candidates):
        candidates = np.sort(rng.choice(candidates, size=int(training_size), replace=False))
    return candidates, _Samples.locate(lumis.subset(candidates), basis), rng


def _check_count(value, name: str, minimum: int) -> int:
    if not isinstance(value, (int, np.integer)) or value < minimum:
        raise EstimateError(f"{name}: expected an integer >= {minimum}, found {value!r}")
    return int(value)


def _check_mu(mu) -> float:
    if not np.isfinite(mu) or mu < 0:
        raise EstimateError(f"mu: expected a finite value >= 0, found {mu!r}")
    return float(mu)
