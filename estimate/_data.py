"""Data lumispheres and the samples every fit works on: the irregular samples of each
grid point (Wood et al. 2000, Sec. 4.1), their location on the subdivided octahedron with
the per-point sufficient statistics computed from it, and median removal and reflection
(Sec. 4.4).

These are the lowest layer of the fitting modules (:mod:`estimate._fairing`,
:mod:`estimate._codebook`, :mod:`estimate._compress`, :mod:`estimate._evaluate`,
:mod:`estimate._lambda`), so this module also holds what they share: the argument checks,
the chunking of points by sample count, per-point segment sums and the memory budgets
of the chunks. A fit locates its samples once (:class:`_Samples`: each sample's triangle
and barycentric weights); every quadratic energy then needs only the statistics
G = A^T A, A^T c and sum |c|^2 of each point (see :mod:`estimate._codebook` for how the
codebook engine uses them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ._lumisphere import EstimateError, LumisphereBasis

__all__ = [
    "DataLumispheres",
    "median_and_reflect",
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


def _as_prototypes(prototypes, basis, name="prototypes") -> np.ndarray:
    protos = np.asarray(getattr(prototypes, "prototypes", prototypes), dtype=np.float64)
    if protos.ndim != 3 or protos.shape[1:] != (basis.num_vertices, 3):
        raise EstimateError(
            f"{name}: expected (q+1, {basis.num_vertices}, 3), found {protos.shape}"
        )
    return protos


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
