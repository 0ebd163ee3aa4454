"""Fitting lumispheres to data lumispheres: pointwise fairing, median removal and
reflection, function quantization (FQ), principal function analysis (PFA) and a hybrid of
the two, a codebook of low-dimensional subspaces (Wood et al. 2000, Sec. 4.2-4.6, 7).

Every fit minimises the paper's energy over the irregular samples of each grid point,

    E_dist(F, L_i) = 1/|L_i| sum_j |F(w_ij) - c_ij|^2,
    E_thin(F)      = 1/V sum_k |(Delta F)(v_k)|^2,
    E_lambda       = E_dist + lam E_thin,

with F piecewise linear on the subdivided octahedron (:class:`LumisphereBasis`). All of
them are quadratic in the lumisphere values, so every step below is an exact linear
solve; nothing iterates to a tolerance except the Lloyd-type alternations themselves.

Pointwise fairing: how it is solved
-----------------------------------
The paper minimises E_lambda per point with conjugate gradients. Three solvers were
measured on 2000 points x 40 samples (upper hemisphere), s = 3 (V = 258), wall time on
the shared 2-core machine with ``OPENBLAS_NUM_THREADS=1`` (``fair(..., method=...)``):

============  ================  ================  =====================================
method        lam = 1e-3        lam = 1e-1        what it solves
============  ================  ================  =====================================
``"kernel"``  0.3-0.8 s         0.3-0.9 s         (m_i + 1)^2 saddle system per point
``"dense"``   1.8-3.1 s         2.0-3.1 s         V x V normal equations per point
``"cg"``      29 s, 317 it.     14 s, 144 it.     the same, Jacobi-preconditioned CG
============  ================  ================  =====================================

(CG to a relative residual of 1e-8 still differs from the exact solution by 3.5e-5 at
lam = 1e-3. With OpenBLAS's default threads on the loaded machine the dense solves took
52 s: small LAPACK calls suffer badly from thread oversubscription.) The kernel form is
exact, 3-6 times faster than the dense solves and 20-50 times faster than CG, whose
iteration count grows as lam shrinks (a small lam leaves the unobserved directions
weakly determined, so the condition number grows like 1/lam). It uses that the
thin-plate Gram T = Delta^T Delta / V has exactly the constants as null space: with
G = pinv(T) (one V x V matrix for all points), the minimiser is F = G A^T a + b 1 where
(a, b) solve

    [ A G A^T + m lam I   1 ] [a]   [c]
    [ 1^T                 0 ] [b] = [0],

A (m x V) being the sparse barycentric design matrix of the point's samples (rows sum to
1). This is the smoothing-spline / kriging form of the same minimisation, derived from
its stationarity condition; it has m + 1 unknowns per channel instead of V. Its cost
grows like m^3, and from about 0.4 V samples per point (measured: 100 for V = 258) the
dense V x V normal equations are cheaper; ``method="auto"`` (the default) switches per
point. Zero-sample points get the zero function (E_dist is 0 and every constant
minimises E_thin).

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

Both steps only need, per point, the sufficient statistics of its samples: G = A^T A
(which couples only vertices sharing a triangle, so it is stored on the V + E vertex
pairs: 1026 numbers for s = 3), b = A^T c and c0 = sum |c|^2, since
sum_j |F(w_j) - c_j|^2 = <F, G F> - 2 <F, b> + c0. Projecting n points onto K codewords is
then two dense matrix products, (n x 1026) (1026 x K) and (n x 3V) (3V x K), instead of
evaluating K lumispheres at every sample (15 times faster at K = 256). A training set's
statistics are computed once and kept (up to 512 MB); all-points projections compute
them chunk by chunk.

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

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg

from ._lumisphere import EstimateError, LumisphereBasis

__all__ = [
    "Codebook",
    "DataLumispheres",
    "Prototypes",
    "SubspaceCodebook",
    "dist_energy",
    "energy",
    "evaluate_faired",
    "evaluate_fq",
    "evaluate_hybrid",
    "evaluate_pfa",
    "fair",
    "hybrid",
    "median_and_reflect",
    "principal_functions",
    "project_codebook",
    "project_hybrid",
    "project_prototypes",
    "quantize",
    "select_lambda",
    "thin_energy",
]

# Working-set budget of one chunk; chunks bound memory whatever the number of points.
_CHUNK_BYTES = 64 * 2**20
# Samples per outer chunk of the all-points functions (locate, fair, project).
_OUTER_SAMPLES = 1 << 18
# A training set's per-point statistics are kept in memory up to this size.
_CACHE_BYTES = 512 * 2**20


# --------------------------------------------------------------------------------------
# Data lumispheres


@dataclass(frozen=True, eq=False)
class DataLumispheres:
    """Irregular samples of n grid points, ragged: point i owns rows offsets[i]:offsets[i+1].

    Attributes
    ----------
    offsets : (n+1,) int64, offsets[0] = 0, non-decreasing, offsets[-1] = m
    directions : (m, 3) float32, unit, world frame, from the surface point to the camera
    colors : (m, 3) float32, linear RGB
    photo_ids : (m,) int32

    Notes
    -----
    Wood et al. 2000, Sec. 4.1: the data lumisphere L_i = {(c_ij, w_ij)}. Arrays are
    converted to the dtypes above; shapes and offsets are checked.
    """

    offsets: np.ndarray
    directions: np.ndarray
    colors: np.ndarray
    photo_ids: np.ndarray

    def __post_init__(self):
        offsets = np.asarray(self.offsets)
        if offsets.ndim != 1 or offsets.size == 0 or not np.issubdtype(offsets.dtype, np.integer):
            raise EstimateError(
                "DataLumispheres.offsets: expected a non-empty (n+1,) integer array, found "
                f"shape {offsets.shape} dtype {offsets.dtype}"
            )
        offsets = np.ascontiguousarray(offsets, dtype=np.int64)
        if offsets[0] != 0:
            raise EstimateError(
                f"DataLumispheres.offsets: expected offsets[0] = 0, found {offsets[0]}"
            )
        steps = np.diff(offsets)
        if np.any(steps < 0):
            bad = int(np.flatnonzero(steps < 0)[0])
            raise EstimateError(
                "DataLumispheres.offsets: expected non-decreasing offsets, found "
                f"offsets[{bad}] = {offsets[bad]} > offsets[{bad + 1}] = {offsets[bad + 1]}"
            )
        m = int(offsets[-1])
        fields = {"offsets": offsets}
        for name in ("directions", "colors"):
            array = np.ascontiguousarray(getattr(self, name), dtype=np.float32)
            if array.shape != (m, 3):
                raise EstimateError(
                    f"DataLumispheres.{name}: expected shape ({m}, 3) (offsets[-1] = {m}), "
                    f"found {array.shape}"
                )
            if not np.all(np.isfinite(array)):
                raise EstimateError(
                    f"DataLumispheres.{name}: expected finite values, found NaN/inf"
                )
            fields[name] = array
        photo_ids = np.asarray(self.photo_ids)
        if photo_ids.shape != (m,) or (m and not np.issubdtype(photo_ids.dtype, np.integer)):
            raise EstimateError(
                f"DataLumispheres.photo_ids: expected a ({m},) integer array, found shape "
                f"{photo_ids.shape} dtype {photo_ids.dtype}"
            )
        fields["photo_ids"] = np.ascontiguousarray(photo_ids, dtype=np.int32)
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    @property
    def num_points(self) -> int:
        """n, the number of grid points."""
        return len(self.offsets) - 1

    @property
    def num_samples(self) -> int:
        """m, the total number of samples."""
        return int(self.offsets[-1])

    @property
    def counts(self) -> np.ndarray:
        """(n,) int64, samples per point, |L_i|."""
        return np.diff(self.offsets)

    def sample_points(self) -> np.ndarray:
        """(m,) int64, the point that owns each sample row."""
        return np.repeat(np.arange(self.num_points), self.counts)

    def subset(self, point_indices) -> DataLumispheres:
        """The data lumispheres of ``point_indices`` (k,), in that order (repeats allowed)."""
        idx = np.asarray(point_indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_points):
            raise EstimateError(
                f"point_indices: expected indices in [0, {self.num_points}), found "
                f"[{idx.min()}, {idx.max()}]"
            )
        rows, offsets = _gather_rows(self.offsets, idx)
        return DataLumispheres(
            offsets=offsets,
            directions=self.directions[rows],
            colors=self.colors[rows],
            photo_ids=self.photo_ids[rows],
        )

    def select_samples(self, keep) -> DataLumispheres:
        """The same points with only the sample rows where ``keep`` (m,) bool is set."""
        keep = np.asarray(keep, bool)
        if keep.shape != (self.num_samples,):
            raise EstimateError(
                f"keep: expected a ({self.num_samples},) bool mask, found shape {keep.shape}"
            )
        offsets = np.zeros(self.num_points + 1, np.int64)
        np.cumsum(
            _segment_sum(keep.astype(np.float64), self.counts).astype(np.int64), out=offsets[1:]
        )
        return DataLumispheres(
            offsets, self.directions[keep], self.colors[keep], self.photo_ids[keep]
        )

    def slice(self, start: int, stop: int) -> DataLumispheres:
        """The data lumispheres of points start:stop (a view, no copy of the samples)."""
        r0, r1 = int(self.offsets[start]), int(self.offsets[stop])
        return DataLumispheres(
            offsets=self.offsets[start : stop + 1] - r0,
            directions=self.directions[r0:r1],
            colors=self.colors[r0:r1],
            photo_ids=self.photo_ids[r0:r1],
        )


def _gather_rows(offsets: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample rows of points ``idx`` in order, and the offsets of the gathered set."""
    counts = offsets[idx + 1] - offsets[idx]
    new_offsets = np.zeros(len(idx) + 1, dtype=np.int64)
    np.cumsum(counts, out=new_offsets[1:])
    rows = np.arange(new_offsets[-1], dtype=np.int64) - np.repeat(
        new_offsets[:-1] - offsets[idx], counts
    )
    return rows, new_offsets


def _check_basis(basis) -> LumisphereBasis:
    if not isinstance(basis, LumisphereBasis):
        raise EstimateError(f"basis: expected a LumisphereBasis, found {type(basis).__name__}")
    return basis


def _check_lumis(lumis) -> DataLumispheres:
    """Any object with the four fields is accepted (and validated) as DataLumispheres."""
    if isinstance(lumis, DataLumispheres):
        return lumis
    names = ("offsets", "directions", "colors", "photo_ids")
    if not all(hasattr(lumis, name) for name in names):
        raise EstimateError(
            "lumis: expected DataLumispheres (offsets, directions, colors, photo_ids), "
            f"found {type(lumis).__name__}"
        )
    return DataLumispheres(**{name: getattr(lumis, name) for name in names})


def _check_lam(lam) -> float:
    if not np.isfinite(lam) or lam <= 0:
        raise EstimateError(f"lam: expected a finite value > 0, found {lam!r}")
    return float(lam)


def _check_values(values, lumis: DataLumispheres | None, basis: LumisphereBasis, name="values"):
    values = np.asarray(values)
    num_vertices = basis.num_vertices
    n = lumis.num_points if lumis is not None else values.shape[0] if values.ndim else 0
    if values.shape != (n, num_vertices, 3):
        raise EstimateError(
            f"{name}: expected shape ({n}, {num_vertices}, 3) (points, vertices of "
            f"s={basis.subdivision}, RGB), found {values.shape}"
        )
    return values


# --------------------------------------------------------------------------------------
# Located samples: the barycentric design of each sample, computed once per fit


# The 6 vertex pairs (t <= u) of a sample's triangle, and the factor of w_t w_u in the
# pair's Gram entry (off-diagonal pairs stand for both orders).
_TRI_T = np.array([0, 1, 2, 0, 0, 1])
_TRI_U = np.array([0, 1, 2, 1, 2, 2])
_TRI_FACTOR = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])


@dataclass(frozen=True, eq=False)
class _Samples:
    """Samples with their triangle and barycentric weights on the octahedron."""

    offsets: np.ndarray  # (n+1,) int64
    ids: np.ndarray  # (m, 3) int32 vertex ids
    weights: np.ndarray  # (m, 3) float64 barycentric weights (rows sum to 1)
    colors: np.ndarray  # (m, 3) float64
    pairs: np.ndarray  # (m, 6) int32 ids of the triangle's vertex pairs (basis.vertex_pairs)
    num_vertices: int
    num_pairs: int
    cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def locate(cls, lumis: DataLumispheres, basis: LumisphereBasis) -> _Samples:
        ids, weights = basis.locate(lumis.directions, dtype=np.float64)
        pairs = basis.pair_ids(ids[:, _TRI_T], ids[:, _TRI_U])
        return cls(
            lumis.offsets,
            ids,
            weights,
            lumis.colors.astype(np.float64),
            pairs,
            basis.num_vertices,
            len(basis.vertex_pairs),
        )

    @property
    def num_points(self) -> int:
        return len(self.offsets) - 1

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.offsets)

    def take(self, idx: np.ndarray) -> _Samples:
        rows, offsets = _gather_rows(self.offsets, np.asarray(idx, dtype=np.int64))
        return _Samples(
            offsets,
            self.ids[rows],
            self.weights[rows],
            self.colors[rows],
            self.pairs[rows],
            self.num_vertices,
            self.num_pairs,
        )

    def cache_statistics(self, max_bytes: int = _CACHE_BYTES) -> None:
        """Keep every point's statistics in memory when they fit in ``max_bytes``: a
        training set is projected and refitted many times over."""
        # At most 6 pairs and 9 (vertex, channel) entries a sample, 12 bytes each.
        upper = 12 * 15 * int(self.offsets[-1]) + 24 * self.num_points
        if "all" in self.cache or upper > max_bytes:
            return
        parts = [
            self._statistics(p0, p1)
            for p0, p1 in _point_chunks(self.offsets, max_samples=1 << 18, max_points=1 << 30)
        ]
        gram, rhs, c0, counts = zip(*parts, strict=True)
        self.cache["all"] = (sp.vstack(gram, format="csr"), sp.vstack(rhs, format="csr"),
                             np.concatenate(c0), np.concatenate(counts))  # fmt: skip

    def statistics(self, p0: int, p1: int):
        """Sufficient statistics of points p0:p1 for every quadratic energy below.

        For any lumisphere F, sum_j |F(w_j) - c_j|^2 = <F, G F> - 2 <F, b> + c0 with
        G = A^T A, b = A^T c, c0 = sum_j |c_j|^2. G couples only vertices of a triangle,
        so it is stored on the P vertex pairs (off-diagonal entries as G_ab + G_ba).

        Returns
        -------
        gram : (p, P) float64 CSR matrix, G on the vertex pairs
        rhs : (p, 3 V) float64 CSR matrix, A^T c, column v * 3 + channel
        c0 : (p,) float64
        counts : (p,) int64
        """
        if "all" in self.cache:
            return tuple(a[p0:p1] for a in self.cache["all"])
        return self._statistics(p0, p1)

    def _statistics(self, p0: int, p1: int):
        r0, r1 = int(self.offsets[p0]), int(self.offsets[p1])
        counts = np.diff(self.offsets[p0 : p1 + 1])
        num = p1 - p0
        owner = np.repeat(np.arange(num), counts)
        w = self.weights[r0:r1]
        col = self.colors[r0:r1]
        pair_w = w[:, _TRI_T] * w[:, _TRI_U] * _TRI_FACTOR
        # Sparse rows: a point's samples touch a few of the basis's triangles (at s = 4
        # about 200 of its 4,000 pairs and 3,000 vertex channels); dense rows made these
        # statistics half of the s = 4 fit and kept them out of the cache.
        gram = sp.csr_matrix(
            (pair_w.ravel(), (np.repeat(owner, pair_w.shape[1]), self.pairs[r0:r1].ravel())),
            shape=(num, self.num_pairs),
        )
        # Columns (vertex, channel) as vertex * 3 + channel.
        keys = self.ids[r0:r1][:, :, None] * 3 + np.arange(3)
        rhs = sp.csr_matrix(
            (
                (w[:, :, None] * col[:, None, :]).ravel(),
                (np.repeat(owner, keys[0].size), keys.ravel()),
            ),
            shape=(num, 3 * self.num_vertices),
        )
        c0 = _segment_sum(np.sum(col * col, axis=1), counts)
        return gram, rhs, c0, counts


def _pair_products(prototypes: np.ndarray, basis: LumisphereBasis) -> np.ndarray:
    """(K, Q, V, 3) -> (P, K, Q, Q): (X_kq[a] . X_kr[b] + X_kq[b] . X_kr[a]) / 2 per pair,
    so that <X_kq, G X_kr> = gram_pairs . products[:, k, q, r]."""
    pairs = basis.vertex_pairs
    xa = prototypes[:, :, pairs[:, 0]]  # (K, Q, P, 3)
    xb = prototypes[:, :, pairs[:, 1]]
    prod = np.einsum("kqec,krec->ekqr", xa, xb)
    return 0.5 * (prod + prod.transpose(0, 1, 3, 2))


def _point_chunks(offsets: np.ndarray, *, max_samples: int, max_points: int):
    """Contiguous point ranges with at most ``max_samples`` rows (at least one point)."""
    n = len(offsets) - 1
    p0 = 0
    while p0 < n:
        p1 = int(np.searchsorted(offsets, offsets[p0] + max_samples, side="right")) - 1
        p1 = min(max(p1, p0 + 1), p0 + max_points, n)
        yield p0, p1
        p0 = p1


def _segment_sum(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per-point sums of contiguous sample rows; zero for points without samples."""
    out = np.zeros((len(counts),) + values.shape[1:], dtype=np.float64)
    nonempty = counts > 0
    if np.any(nonempty):
        starts = (np.cumsum(counts) - counts)[nonempty]
        out[nonempty] = np.add.reduceat(values, starts, axis=0)
    return out


# --------------------------------------------------------------------------------------
# Median removal and reflection (Sec. 4.4)


def median_and_reflect(lumis, normals) -> tuple[np.ndarray, DataLumispheres]:
    """Per-point median colour and the reflected, median-removed data lumispheres.

    Parameters
    ----------
    lumis : DataLumispheres, n points
    normals : (n, 3) float, unit surface normals in the world frame (normalised here)

    Returns
    -------
    medians : (n, 3) float32, per-channel median of each point's colours, linear RGB;
        0 for points without samples
    residual : DataLumispheres, colours c_ij - m_i and directions reflected about the
        point's normal, 2 (n . w) n - w; offsets and photo ids unchanged

    Notes
    -----
    Wood et al. 2000, Sec. 4.4. The median of an even number of values is the mean of the
    two middle ones (as numpy.median).
    """
    lumis = _check_lumis(lumis)
    normals = np.asarray(normals, dtype=np.float64)
    n = lumis.num_points
    if normals.shape != (n, 3):
        raise EstimateError(f"normals: expected shape ({n}, 3), found {normals.shape}")
    counts = lumis.counts
    length = np.linalg.norm(normals, axis=1)
    bad = (counts > 0) & ~(np.isfinite(length) & (length > 0))
    if np.any(bad):
        raise EstimateError(
            f"normals: expected non-zero finite normals, found {normals[bad][0]} at point "
            f"{int(np.flatnonzero(bad)[0])}"
        )
    unit = normals / np.where(length > 0, length, 1.0)[:, None]

    point = lumis.sample_points()
    medians = np.zeros((n, 3), dtype=np.float32)
    nonempty = counts > 0
    starts = lumis.offsets[:-1][nonempty]
    low = starts + (counts[nonempty] - 1) // 2
    high = starts + counts[nonempty] // 2
    for c in range(3):
        # Sorting by (point, value) puts each point's values in order inside its rows.
        ordered = lumis.colors[np.lexsort((lumis.colors[:, c], point)), c].astype(np.float64)
        medians[nonempty, c] = 0.5 * (ordered[low] + ordered[high])

    w = lumis.directions.astype(np.float64)
    nrm = unit[point]
    reflected = 2.0 * np.sum(nrm * w, axis=1, keepdims=True) * nrm - w
    reflected /= np.linalg.norm(reflected, axis=1, keepdims=True)
    residual = DataLumispheres(
        offsets=lumis.offsets,
        directions=reflected.astype(np.float32),
        colors=lumis.colors - medians[point],
        photo_ids=lumis.photo_ids,
    )
    return medians, residual


# --------------------------------------------------------------------------------------
# Energies (Sec. 4.2)


def dist_energy(values, lumis, basis) -> np.ndarray:
    """E_dist of one lumisphere per point against its data lumisphere.

    Parameters
    ----------
    values : (n, V, 3) float, lumisphere vertex values per point, linear RGB
    lumis : DataLumispheres, n points
    basis : LumisphereBasis

    Returns
    -------
    (n,) float64: 1/|L_i| sum_j |F_i(w_ij) - c_ij|^2; 0 for points without samples

    Notes
    -----
    Wood et al. 2000, Sec. 4.2, E_dist.
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    values = _check_values(values, lumis, basis)
    out = np.zeros(lumis.num_points)
    for p0, p1 in _point_chunks(lumis.offsets, max_samples=_OUTER_SAMPLES, max_points=1 << 30):
        part = lumis.slice(p0, p1)
        ids, weights = basis.locate(part.directions, dtype=np.float64)
        fitted = basis.evaluate(
            values[p0:p1].astype(np.float64), ids, weights, point_index=part.sample_points()
        )
        sq = np.sum((fitted - part.colors) ** 2, axis=1)
        counts = part.counts
        out[p0:p1] = _segment_sum(sq, counts) / np.maximum(counts, 1)
    return out


def thin_energy(values, basis) -> np.ndarray:
    """E_thin per lumisphere, (n, V, 3) -> (n,) float64: 1/V sum_k |(Delta F)(v_k)|^2.

    Notes
    -----
    Wood et al. 2000, Sec. 4.2, E_thin with the umbrella Laplacian.
    """
    basis = _check_basis(basis)
    values = _check_values(values, None, basis)
    lap = basis.apply_laplacian(values)
    return np.sum(lap * lap, axis=(1, 2)) / basis.num_vertices


def energy(values, lumis, basis, *, lam: float) -> np.ndarray:
    """E_lambda = E_dist + lam E_thin per point, (n,) float64 (Wood et al. 2000, Sec. 4.2)."""
    lam = _check_lam(lam)
    return dist_energy(values, lumis, basis) + lam * thin_energy(values, basis)


# --------------------------------------------------------------------------------------
# Pointwise fairing (Sec. 4.2)


def fair(
    lumis,
    basis,
    *,
    lam: float,
    method: str = "auto",
    cg_tolerance: float = 1e-8,
    cg_max_iterations: int = 5000,
) -> np.ndarray:
    """Pointwise fairing: per point, the lumisphere minimising E_lambda.

    Parameters
    ----------
    lumis : DataLumispheres, n points
    basis : LumisphereBasis
    lam : float > 0, weight of E_thin
    method : "auto" (kernel form for points with fewer than 0.4 V samples, dense normal
        equations otherwise), "kernel", "dense" (both exact) or "cg" (the paper's
        conjugate gradients, Jacobi preconditioned; for comparison)
    cg_tolerance, cg_max_iterations : stopping rule of "cg" (relative residual)

    Returns
    -------
    values : (n, V, 3) float32, faired lumisphere vertex values, linear RGB; zero for
        points without samples

    Notes
    -----
    Wood et al. 2000, Sec. 4.2. The solver choice and its measurements are in the module
    docstring.
    """
    lumis, basis = _check_lumis(lumis), _check_basis(basis)
    lam = _check_lam(lam)
    if method not in ("auto", "kernel", "dense", "cg"):
        raise EstimateError(f"method: expected auto, kernel, dense or cg, found {method!r}")
    out = np.zeros((lumis.num_points, basis.num_vertices, 3), dtype=np.float32)
    for p0, p1 in _point_chunks(lumis.offsets, max_samples=_OUTER_SAMPLES, max_points=1 << 30):
        samples = _Samples.locate(lumis.slice(p0, p1), basis)
        if method == "cg":
            out[p0:p1] = _fair_cg(
                samples, basis, lam, tolerance=cg_tolerance, max_iterations=cg_max_iterations
            )[0]
        else:
            out[p0:p1] = _fair_samples(samples, basis, lam, method=method)
    return out


def _kernel_limit(basis: LumisphereBasis) -> int:
    """Sample count from which the V x V normal equations beat the kernel form: measured
    at about 100 for V = 258 (kernel 0.8 ms per point at 80 samples, 2.2 ms at 130;
    dense 1.1-1.2 ms whatever the count)."""
    return max(int(0.4 * basis.num_vertices), 8)


def _fair_samples(samples: _Samples, basis: LumisphereBasis, lam: float, *, method="auto"):
    """Exact fairing of every point of ``samples``: (n, V, 3) float64."""
    counts = samples.counts
    out = np.zeros((samples.num_points, basis.num_vertices, 3))
    if method == "kernel":
        small = counts > 0
    elif method == "dense":
        small = np.zeros(len(counts), dtype=bool)
    else:
        small = (counts > 0) & (counts < _kernel_limit(basis))
    large = (counts > 0) & ~small
    if np.any(small):
        _fair_kernel(samples, np.flatnonzero(small), basis, lam, out)
    if np.any(large):
        _fair_dense(samples, np.flatnonzero(large), basis, lam, out)
    return out


def _padded(samples: _Samples, points: np.ndarray):
    """Rows of ``points`` padded to their largest count: ids, weights, colours, mask."""
    counts = samples.counts[points]
    width = int(counts.max())
    j = np.arange(width)
    mask = j[None, :] < counts[:, None]
    rows = np.where(mask, samples.offsets[points][:, None] + j[None, :], 0)
    ids = samples.ids[rows]
    weights = samples.weights[rows] * mask[..., None]
    colors = samples.colors[rows] * mask[..., None]
    return ids, weights, colors, mask


def _fair_kernel(samples, points, basis, lam, out):
    """Kernel (smoothing-spline) form of the fairing solve; see the module docstring."""
    g_pinv = basis.thin_gram_pinv
    num_vertices = basis.num_vertices
    order = points[np.argsort(samples.counts[points], kind="stable")]
    sorted_counts = samples.counts[order]
    p = 0
    while p < len(order):
        # Points sorted by count: a chunk is padded to its last (largest) count.
        take = len(order) - p
        for _ in range(2):
            width = int(sorted_counts[p + take - 1])
            take = max(
                1,
                min(
                    take,
                    _CHUNK_BYTES // (8 * width * num_vertices),
                    _CHUNK_BYTES // (8 * 4 * (width + 1) ** 2),
                ),
            )
        chunk = order[p : p + take]
        p += take
        count = samples.counts[chunk]
        ids, w, col, mask = _padded(samples, chunk)
        num, width = mask.shape
        design = sp.csr_matrix(
            (w.ravel(), ids.ravel(), np.arange(0, 3 * num * width + 1, 3)),
            shape=(num * width, num_vertices),
        )
        b = np.asarray(design @ g_pinv).reshape(num, width, num_vertices)  # rows of A G
        gathered = np.take_along_axis(b, ids.reshape(num, 1, width * 3), axis=2)
        kern = np.einsum("pjku,pku->pjk", gathered.reshape(num, width, width, 3), w)
        kern = 0.5 * (kern + kern.transpose(0, 2, 1))  # A G A^T, symmetric up to rounding
        system = np.zeros((num, width + 1, width + 1))
        system[:, :width, :width] = kern
        diag = np.arange(width)
        # Padded rows become identity rows (their multipliers come out 0).
        system[:, diag, diag] += np.where(mask, (count * lam)[:, None], 1.0)
        system[:, :width, width] = mask
        system[:, width, :width] = mask
        rhs = np.zeros((num, width + 1, 3))
        rhs[:, :width] = col
        sol = np.linalg.solve(system, rhs)
        alpha, offset = sol[:, :width], sol[:, width]
        # F = G+ A^T alpha = (A G+)^T alpha, G+ being symmetric: the rows of A G+ are at
        # hand, so no (V x V) product per point (at s = 4 that was a fifth of the fit).
        out[chunk] = np.matmul(b.transpose(0, 2, 1), alpha) + offset[:, None, :]


def _fair_dense(samples, points, basis, lam, out):
    """V x V normal equations per point: (A^T A / m + lam T) F = A^T c / m."""
    num_vertices = basis.num_vertices
    thin = lam * basis.thin_gram.toarray()
    per_point = 8 * num_vertices * num_vertices * 2
    step = max(1, _CHUNK_BYTES // per_point)
    for start in range(0, len(points), step):
        chunk = points[start : start + step]
        num = len(chunk)
        rows, _ = _gather_rows(samples.offsets, chunk)
        owner = np.repeat(np.arange(num), samples.counts[chunk])
        inv_count = 1.0 / samples.counts[chunk][owner]
        ids, w, col = samples.ids[rows], samples.weights[rows], samples.colors[rows]
        keys = (owner[:, None, None] * num_vertices + ids[:, :, None]) * num_vertices + ids[
            :, None, :
        ]
        vals = w[:, :, None] * w[:, None, :] * inv_count[:, None, None]
        gram = np.bincount(keys.ravel(), vals.ravel(), minlength=num * num_vertices**2)
        system = gram.reshape(num, num_vertices, num_vertices) + thin
        bkeys = (owner[:, None] * num_vertices + ids).ravel()
        rhs = np.stack(
            [
                np.bincount(
                    bkeys,
                    (w * (col[:, c] * inv_count)[:, None]).ravel(),
                    minlength=num * num_vertices,
                )
                for c in range(3)
            ],
            axis=1,
        ).reshape(num, num_vertices, 3)
        out[chunk] = np.linalg.solve(system, rhs)


def _fair_cg(samples, basis, lam, *, tolerance, max_iterations):
    """Batched Jacobi-preconditioned CG on the V x V normal equations (the paper's way).

    All points' systems are one block-diagonal sparse matrix (n V x n V), so one CG
    iteration for every point and channel is a single sparse product.

    Returns (values (n, V, 3) float64, iterations used).
    """
    num_vertices = basis.num_vertices
    n = samples.num_points
    counts = samples.counts
    owner = np.repeat(np.arange(n), counts)
    scale = 1.0 / np.sqrt(np.maximum(counts, 1))[owner]
    # Rows of A_i / sqrt(m_i), columns offset by point: A_big^T A_big = blockdiag(A^T A / m).
    design = sp.csr_matrix(
        (
            (samples.weights * scale[:, None]).ravel(),
            (owner[:, None] * num_vertices + samples.ids).ravel(),
            np.arange(0, 3 * len(owner) + 1, 3),
        ),
        shape=(len(owner), n * num_vertices),
    )
    system = ((design.T @ design) + sp.kron(sp.identity(n), lam * basis.thin_gram)).tocsr()
    b = np.asarray(design.T @ (samples.colors * scale[:, None]))  # (n V, 3)
    diag = system.diagonal()[:, None]
    diag = np.where(diag > 0, diag, 1.0)
    x = np.zeros_like(b)
    r = b.copy()
    z = r / diag
    p = z.copy()

    def per_point(a):  # (n V, 3) -> (n, 3) sums over each point's V rows
        return a.reshape(n, num_vertices, 3).sum(axis=1)

    rz = per_point(r * z)  # one CG per point and channel
    b_norm = np.maximum(np.sqrt(per_point(b * b)), 1e-300)
    iteration = 0
    while iteration < max_iterations:
        iteration += 1
        ap = system @ p
        pap = per_point(p * ap)
        alpha = np.where(pap > 0, rz / np.where(pap > 0, pap, 1.0), 0.0)
        x += np.repeat(alpha, num_vertices, axis=0) * p
        r -= np.repeat(alpha, num_vertices, axis=0) * ap
        if np.max(np.sqrt(per_point(r * r)) / b_norm) < tolerance:
            break
        z = r / diag
        rz_new = per_point(r * z)
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
        p = z + np.repeat(beta, num_vertices, axis=0) * p
        rz = rz_new
    x = x.reshape(n, num_vertices, 3)
    x[counts == 0] = 0.0
    return x, iteration


# --------------------------------------------------------------------------------------
# Simplex-constrained quadratic programs (projection onto a convex hull, Sec. 4.6)


def _faces_by_size(num: int) -> list[np.ndarray]:
    return [np.array(list(combinations(range(num), s))) for s in range(2, num + 1)]


def _simplex_qp(h: np.ndarray, g: np.ndarray, c0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact min of b^T H b - 2 g^T b + c0 over the simplex b >= 0, sum b = 1.

    Parameters
    ----------
    h : (N, Q, Q) float64 symmetric positive semi-definite
    g : (N, Q) float64
    c0 : (N,) float64

    Returns
    -------
    beta : (N, Q) float64 barycentric minimisers
    value : (N,) float64, the minimum (clipped at 0: it is an energy)

    Notes
    -----
    The minimum of a convex quadratic over the simplex lies in the relative interior of
    one face S, where it is the minimiser over the affine hull of S: the solution of the
    KKT system [[H_S, 1], [1^T, 0]] [b; nu] = [g_S; 1]. Enumerating all 2^Q - 1 faces,
    keeping each candidate after clipping it onto the simplex (a feasible point, so never
    better than the optimum) and taking the least value is therefore exact; for the
    Q <= 6 of the paper that is at most 63 small systems per point, batched. A relative
    ridge of 1e-12 keeps faces with singular H_S (identical prototypes) solvable.

    Above ``ENUMERATE_MAX_Q`` the faces grow as 2^Q (511 at Q = 9, PFA q = 8, some 20
    times the work of Q = 6), so a primal active-set method finds the face instead
    (:func:`_simplex_qp_active_set`, a few KKT solves per point); it stops only where the
    KKT conditions hold, so it is exact too, and the rare point it leaves unconverged is
    enumerated.
    """
    num, q = g.shape
    if q == 1:
        return np.ones((num, 1)), np.maximum(h[:, 0, 0] - 2.0 * g[:, 0] + c0, 0.0)
    if q > ENUMERATE_MAX_Q:
        beta, value, done = _simplex_qp_active_set(h, g, c0)
        if not np.all(done):
            rest = np.flatnonzero(~done)
            beta[rest], value[rest] = _simplex_qp_enumerated(h[rest], g[rest], c0[rest])
        return beta, value
    return _simplex_qp_enumerated(h, g, c0)


# Largest Q solved by enumerating the simplex's faces (2^Q - 1 of them).
ENUMERATE_MAX_Q = 6


def _simplex_qp_enumerated(h, g, c0):
    num, q = g.shape
    faces = _faces_by_size(q)
    worst = max(len(f) * (f.shape[1] + 1) ** 2 for f in faces)
    step = max(1, _CHUNK_BYTES // (8 * 4 * worst))
    beta = np.zeros((num, q))
    value = np.zeros(num)
    for start in range(0, num, step):
        sl = slice(start, start + step)
        beta[sl], value[sl] = _simplex_qp_chunk(h[sl], g[sl], c0[sl], faces)
    return beta, value


def _simplex_qp_active_set(
    h: np.ndarray, g: np.ndarray, c0: np.ndarray, max_iterations: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """min b^T H b - 2 g^T b + c0 over the simplex by a primal active-set method, batched.

    Every point starts at its best vertex, a support S = {k}. Each step solves the KKT
    system on S, [[H_S, 1], [1^T, 0]] [z; mu] = [g_S; 1] (rows outside S held at 0):
    if z >= 0 it is the point's iterate, and the index outside S with the most negative
    multiplier (H b - g)_i + mu joins S, or, with none negative, the point is done (the
    KKT conditions of the convex problem: the global minimum); if some z_i < 0 the
    iterate moves towards z until the first coordinate reaches 0, which leaves S. The
    objective never increases, so (barring degenerate cycling, capped by
    ``max_iterations``) it ends in finitely many steps: typically about |S| + 2.

    Returns
    -------
    beta : (N, Q) float64
    value : (N,) float64, the objective at beta (clipped at 0)
    done : (N,) bool, True where the KKT conditions hold (the others: the last iterate)
    """
    num, q = g.shape
    max_iterations = 4 * q + 10 if max_iterations is None else max_iterations
    rows = np.arange(num)
    diag = h[:, np.arange(q), np.arange(q)]
    scale = np.abs(diag).mean(axis=1) + np.abs(g).max(axis=1) + 1e-300
    ridge = 1e-12 * np.abs(diag).mean(axis=1) + 1e-300
    tol = 1e-11 * scale
    start = np.argmin(diag - 2.0 * g, axis=1)
    beta = np.zeros((num, q))
    beta[rows, start] = 1.0
    support = beta > 0
    done = np.zeros(num, bool)
    for _ in range(max_iterations):
        idx = np.flatnonzero(~done)
        if len(idx) == 0:
            break
        s = support[idx]
        m = len(idx)
        kkt = np.zeros((m, q + 1, q + 1))
        both = s[:, :, None] & s[:, None, :]
        kkt[:, :q, :q] = np.where(both, h[idx], 0.0)
        kkt[:, np.arange(q), np.arange(q)] += np.where(s, ridge[idx, None], 1.0)
        kkt[:, :q, q] = s
        kkt[:, q, :q] = s
        rhs = np.zeros((m, q + 1, 1))
        rhs[:, :q, 0] = np.where(s, g[idx], 0.0)
        rhs[:, q, 0] = 1.0
        sol = np.linalg.solve(kkt, rhs)[..., 0]
        z, mu = np.where(s, sol[:, :q], 0.0), sol[:, q]
        b = beta[idx]
        feasible = np.all(z >= -1e-14, axis=1)
        # Feasible: take z; then the multipliers of the indices outside S.
        zf = np.clip(z[feasible], 0.0, None)
        zf /= zf.sum(axis=1, keepdims=True)
        fi = idx[feasible]
        beta[fi] = zf
        reduced = np.einsum("nij,nj->ni", h[fi], zf) - g[fi] + mu[feasible, None]
        reduced = np.where(support[fi], np.inf, reduced)
        j = np.argmin(reduced, axis=1)
        optimal = reduced[np.arange(len(fi)), j] >= -tol[fi]
        done[fi[optimal]] = True
        grow = ~optimal
        support[fi[grow], j[grow]] = True
        # Infeasible: step towards z until a coordinate of S reaches 0; it leaves S.
        ii = idx[~feasible]
        bi, zi, si = b[~feasible], z[~feasible], s[~feasible]
        falling = si & (zi < bi) & (zi < 0)
        ratio = np.where(falling, bi / np.where(falling, bi - zi, 1.0), np.inf)
        blocking = np.argmin(ratio, axis=1)
        alpha = np.clip(ratio[np.arange(len(ii)), blocking], 0.0, 1.0)
        nb = bi + alpha[:, None] * (zi - bi)
        nb[np.arange(len(ii)), blocking] = 0.0
        nb = np.where(si, np.clip(nb, 0.0, None), 0.0)
        nb /= nb.sum(axis=1, keepdims=True)
        beta[ii] = nb
        support[ii] = si & (nb > 0)
    value = np.einsum("ni,nij,nj->n", beta, h, beta) - 2.0 * np.einsum("ni,ni->n", beta, g) + c0
    return beta, np.maximum(value, 0.0), done


def _simplex_qp_chunk(h, g, c0, faces):
    num, q = g.shape
    rows = np.arange(num)
    diag = h[:, np.arange(q), np.arange(q)]
    vertex_values = diag - 2.0 * g + c0[:, None]
    best_k = np.argmin(vertex_values, axis=1)
    best_value = vertex_values[rows, best_k]
    best_beta = np.zeros((num, q))
    best_beta[rows, best_k] = 1.0
    ridge = 1e-12 * np.abs(diag).mean(axis=1) + 1e-300
    for subsets in faces:
        s = subsets.shape[1]
        hs = h[:, subsets[:, :, None], subsets[:, None, :]]  # (num, faces, s, s)
        gs = g[:, subsets]
        if s == 2:
            # Edges in closed form: b = (t, 1 - t) with t the clipped 1-D minimiser.
            curvature = hs[..., 0, 0] - 2.0 * hs[..., 0, 1] + hs[..., 1, 1]
            slope = hs[..., 1, 1] - hs[..., 0, 1] + gs[..., 0] - gs[..., 1]
            t = np.clip(slope / np.maximum(curvature, ridge[:, None]), 0.0, 1.0)
            b = np.stack([t, 1.0 - t], axis=-1)
        else:
            kkt = np.zeros(hs.shape[:2] + (s + 1, s + 1))
            kkt[..., :s, :s] = hs
            kkt[..., np.arange(s), np.arange(s)] += ridge[:, None, None]
            kkt[..., :s, s] = 1.0
            kkt[..., s, :s] = 1.0
            rhs = np.zeros(hs.shape[:2] + (s + 1, 1))
            rhs[..., :s, 0] = gs
            rhs[..., s, 0] = 1.0
            b = np.linalg.solve(kkt, rhs)[..., :s, 0]
        b = np.clip(b, 0.0, None)
        total = b.sum(axis=-1, keepdims=True)
        ok = np.isfinite(total[..., 0]) & (total[..., 0] > 0)
        b = np.where(ok[..., None], b / np.where(ok[..., None], total, 1.0), 0.0)
        vals = (
            np.einsum("nfi,nfij,nfj->nf", b, hs, b)
            - 2.0 * np.einsum("nfi,nfi->nf", b, gs)
            + c0[:, None]
        )
        vals = np.where(ok, vals, np.inf)
        f = np.argmin(vals, axis=1)
        v = vals[rows, f]
        better = v < best_value
        if np.any(better):
            idx = rows[better]
            best_value[idx] = v[better]
            best_beta[idx] = 0.0
            best_beta[idx[:, None], subsets[f[better]]] = b[idx, f[better]]
    return best_beta, np.maximum(best_value, 0.0)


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


def _pca_simplex(samples: _Samples, basis: LumisphereBasis, q: int, lam: float) -> np.ndarray:
    """Initial PFA prototypes (q+1, V, 3): a regular simplex in the q leading principal
    directions of the faired training lumispheres, centred at their mean and just large
    enough to contain all their principal coordinates.

    Notes
    -----
    The smallest containing simplex of that orientation (not centred at the mean) was
    tried too: on the simulated session of tests/system it converged to a worse optimum
    (training J 8.63e-4 against 8.52e-4, held-out PSNR 23.7 against 24.2 dB).
    """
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

    def lloyd(self, prototypes, history: list[float] | None):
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
            if decrease <= self.tolerance * max(abs(proj.objective), 1e-300):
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

    def fit(self, initial, num_subspaces: int, max_relocations: int):
        prototypes, proj = self.lloyd(initial, self.history)
        while len(prototypes) < num_subspaces:
            k = len(prototypes)
            num_split = min(k, num_subspaces - k)
            distortion = np.bincount(proj.labels, weights=proj.cost, minlength=k)
            sources = np.argsort(-distortion, kind="stable")[:num_split]
            prototypes = self.split(prototypes, proj, sources, np.arange(k, k + num_split))
            prototypes, proj = self.lloyd(prototypes, self.history)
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


def _as_prototypes(prototypes, basis, name="prototypes") -> np.ndarray:
    protos = np.asarray(getattr(prototypes, "prototypes", prototypes), dtype=np.float64)
    if protos.ndim != 3 or protos.shape[1:] != (basis.num_vertices, 3):
        raise EstimateError(
            f"{name}: expected (q+1, {basis.num_vertices}, 3), found {protos.shape}"
        )
    return protos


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
) -> SubspaceCodebook:
    """k-subspaces: a codebook of K PFA subspaces of dimension q (Wood et al. Sec. 7).

    Parameters
    ----------
    num_subspaces : int >= 1, K
    dim : int >= 0, q (q = 0 is FQ, K = 1 is PFA)
    lam, mu : as in :func:`principal_functions`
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
    initial = _pca_simplex(samples, basis, q, lam)[None]
    prototypes, _ = engine.fit(
        initial, num_subspaces, _check_count(max_relocations, "max_relocations", 0)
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


# --------------------------------------------------------------------------------------
# Evaluation at arbitrary (point, direction) pairs, for rendering and reports

_EVAL_CHUNK = 1 << 16


def _check_queries(point_idx, directions, n):
    point_idx = np.asarray(point_idx, dtype=np.int64).reshape(-1)
    directions = np.asarray(directions)
    if directions.shape != (len(point_idx), 3):
        raise EstimateError(
            f"directions: expected shape ({len(point_idx)}, 3) (one per point index), "
            f"found {directions.shape}"
        )
    if point_idx.size and (point_idx.min() < 0 or point_idx.max() >= n):
        raise EstimateError(
            f"point_idx: expected indices in [0, {n}), found [{point_idx.min()}, {point_idx.max()}]"
        )
    return point_idx, directions


def _check_medians(medians, n):
    if medians is None:
        return None
    medians = np.asarray(medians, dtype=np.float32)
    if medians.shape != (n, 3):
        raise EstimateError(f"medians: expected shape ({n}, 3), found {medians.shape}")
    return medians


def _evaluate_mixture(basis, protos, select, mix, point_idx, directions, medians):
    """sum_k mix[p, k] protos[select[p], k](w) (+ median) in chunks of queries."""
    out = np.zeros((len(point_idx), 3), dtype=np.float32)
    for start in range(0, len(point_idx), _EVAL_CHUNK):
        sl = slice(start, start + _EVAL_CHUNK)
        p = point_idx[sl]
        ids, weights = basis.locate(directions[sl])
        # Gather only the three vertices of each query: (k, Q, 3 vertices, 3 channels).
        at = protos[
            select[p][:, None, None], np.arange(protos.shape[1])[None, :, None], ids[:, None, :]
        ]
        values = np.einsum("kt,kqtc,kq->kc", weights, at, mix[p].astype(np.float32))
        if medians is not None:
            values += medians[p]
        out[sl] = values
    return out


def evaluate_faired(values, basis, point_idx, directions, *, medians=None) -> np.ndarray:
    """Evaluate pointwise-faired lumispheres at (point, direction) pairs.

    Parameters
    ----------
    values : (n, V, 3) float, one lumisphere per point
    basis : LumisphereBasis
    point_idx : (k,) int, grid point of each query
    directions : (k, 3) float, unit, in the frame the lumispheres were fitted in (already
        reflected if they were fitted to reflected data)
    medians : (n, 3) float or None, added back when given

    Returns
    -------
    (k, 3) float32, linear RGB
    """
    basis = _check_basis(basis)
    values = _check_values(values, None, basis)
    n = len(values)
    point_idx, directions = _check_queries(point_idx, directions, n)
    medians = _check_medians(medians, n)
    protos = values.astype(np.float32, copy=False)[:, None]
    select = np.arange(n)
    return _evaluate_mixture(
        basis, protos, select, np.ones((n, 1), np.float32), point_idx, directions, medians
    )


def evaluate_fq(medians, codebook, indices, basis, point_idx, reflected_dirs) -> np.ndarray:
    """Evaluate an FQ light field: m_i + P_{k_i}(w~) at (point, reflected direction) pairs.

    Parameters
    ----------
    medians : (n, 3) float, the median ("diffuse") map
    codebook : Codebook, or its (K, V, 3) codewords
    indices : (n,) int, codeword per point
    basis : LumisphereBasis
    point_idx : (k,) int
    reflected_dirs : (k, 3) float, view directions already reflected about the normal

    Returns
    -------
    (k, 3) float32, linear RGB

    Notes
    -----
    Wood et al. 2000, Sec. 4.4-4.5, Sec. 5 (rendering).
    """
    basis = _check_basis(basis)
    codewords = np.asarray(getattr(codebook, "codewords", codebook), dtype=np.float32)
    if codewords.ndim != 3 or codewords.shape[1:] != (basis.num_vertices, 3):
        raise EstimateError(
            f"codebook: expected (K, {basis.num_vertices}, 3) codewords, found {codewords.shape}"
        )
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    n = len(indices)
    medians = _check_medians(medians, n)
    point_idx, reflected_dirs = _check_queries(point_idx, reflected_dirs, n)
    if n and (indices.min() < 0 or indices.max() >= len(codewords)):
        raise EstimateError(
            f"indices: expected values in [0, {len(codewords)}), found out of range"
        )
    return _evaluate_mixture(
        basis,
        codewords[:, None],
        indices,
        np.ones((n, 1), np.float32),
        point_idx,
        reflected_dirs,
        medians,
    )


def evaluate_pfa(medians, prototypes, coefficients, basis, point_idx, reflected_dirs) -> np.ndarray:
    """Evaluate a PFA light field: m_i + sum_k b_ik P_k(w~) at (point, direction) pairs.

    Parameters
    ----------
    medians : (n, 3) float
    prototypes : Prototypes, or its (q+1, V, 3) array
    coefficients : (n, q+1) float, barycentric per point
    basis, point_idx, reflected_dirs : as in :func:`evaluate_fq`

    Returns
    -------
    (k, 3) float32

    Notes
    -----
    Wood et al. 2000, Sec. 4.6, Sec. 5: rendering cost linear in q.
    """
    basis = _check_basis(basis)
    protos = _as_prototypes(prototypes, basis).astype(np.float32)
    coefficients = np.asarray(coefficients, dtype=np.float32)
    n = len(coefficients)
    if coefficients.shape != (n, len(protos)):
        raise EstimateError(
            f"coefficients: expected shape (n, {len(protos)}), found {coefficients.shape}"
        )
    medians = _check_medians(medians, n)
    point_idx, reflected_dirs = _check_queries(point_idx, reflected_dirs, n)
    return _evaluate_mixture(
        basis, protos[None], np.zeros(n, np.int64), coefficients, point_idx, reflected_dirs, medians
    )


def evaluate_hybrid(
    medians, subspaces, assignments, coefficients, basis, point_idx, reflected_dirs
) -> np.ndarray:
    """Evaluate a hybrid light field: m_i + sum_k b_ik P_{s_i,k}(w~).

    Parameters
    ----------
    medians : (n, 3) float
    subspaces : SubspaceCodebook, or its (K, q+1, V, 3) array
    assignments : (n,) int, subspace per point
    coefficients : (n, q+1) float, barycentric per point
    basis, point_idx, reflected_dirs : as in :func:`evaluate_fq`

    Returns
    -------
    (k, 3) float32
    """
    basis = _check_basis(basis)
    protos = np.asarray(getattr(subspaces, "prototypes", subspaces), dtype=np.float32)
    if protos.ndim != 4 or protos.shape[2:] != (basis.num_vertices, 3):
        raise EstimateError(
            f"subspaces: expected (K, q+1, {basis.num_vertices}, 3), found {protos.shape}"
        )
    assignments = np.asarray(assignments, dtype=np.int64).reshape(-1)
    coefficients = np.asarray(coefficients, dtype=np.float32)
    n = len(assignments)
    if coefficients.shape != (n, protos.shape[1]):
        raise EstimateError(
            f"coefficients: expected shape ({n}, {protos.shape[1]}), found {coefficients.shape}"
        )
    if n and (assignments.min() < 0 or assignments.max() >= len(protos)):
        raise EstimateError(
            f"assignments: expected values in [0, {len(protos)}), found out of range"
        )
    medians = _check_medians(medians, n)
    point_idx, reflected_dirs = _check_queries(point_idx, reflected_dirs, n)
    return _evaluate_mixture(
        basis, protos, assignments, coefficients, point_idx, reflected_dirs, medians
    )


# --------------------------------------------------------------------------------------
# Choosing lambda by held-out photos


def select_lambda(lumis, predict, lambdas, *, every: int = 5) -> tuple[float, list[dict]]:
    """The thin-plate weight that best predicts photos left out of the fit.

    Every ``every``-th photo (by sorted photo id) of ``lumis`` is set aside; for each
    candidate lambda the model is fitted to the other samples and evaluated at the
    set-aside samples' directions. The photos the report holds out are not involved:
    ``lumis`` holds the estimate's own photos only.

    Parameters
    ----------
    lumis : DataLumispheres
        Median-removed, reflected data lumispheres (typically the training set).
    predict : callable (fit_lumis, lam, point_idx, directions) -> (k, 3)
        Fits the method to ``fit_lumis`` with ``lam`` and evaluates point ``point_idx``
        at ``directions`` (in the frame of ``lumis``).
    lambdas : sequence of float > 0
    every : int >= 2

    Returns
    -------
    best : float, the lambda of least RMS over the set-aside samples
    curve : list of {"lambda", "validation_rms"} (linear RGB, one per candidate)

    Notes
    -----
    Not in the paper, which fixed lambda by hand. Measured in the README: the best
    lambda depends on the method and on how densely the photos sample each lumisphere.
    """
    lumis = _check_lumis(lumis)
    if int(every) < 2:
        raise EstimateError(f"every: expected >= 2, found {every}")
    lambdas = [_check_lam(lam) for lam in lambdas]
    if not lambdas:
        raise EstimateError("lambdas: expected at least one candidate, found none")
    photos = np.unique(lumis.photo_ids)
    if len(photos) < 2:
        raise EstimateError(
            f"lumis: expected samples from at least 2 photos to choose lambda, found {len(photos)}"
        )
    aside = np.isin(lumis.photo_ids, photos[:: int(every)])
    fit_part = lumis.select_samples(~aside)
    points = lumis.sample_points()[aside]
    # Set-aside samples of points that keep no fitting sample predict nothing: skipped.
    seen = fit_part.counts[points] > 0
    points, directions = points[seen], lumis.directions[aside][seen]
    truth = lumis.colors[aside][seen].astype(np.float64)
    if len(points) == 0:
        raise EstimateError("lumis: no set-aside sample has a fitted point; cannot choose lambda")
    curve = []
    for lam in lambdas:
        predicted = np.asarray(predict(fit_part, lam, points, directions), np.float64)
        rms = float(np.sqrt(np.mean((predicted - truth) ** 2)))
        curve.append({"lambda": lam, "validation_rms": round(rms, 6)})
    best = min(curve, key=lambda c: c["validation_rms"])["lambda"]
    return best, curve
