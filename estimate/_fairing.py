"""The energies of lumispheres against data lumispheres, and pointwise fairing: per
point, the lumisphere of least energy (Wood et al. 2000, Sec. 4.2).

Every fit minimises the paper's energy over the irregular samples of each grid point,

    E_dist(F, L_i) = 1/|L_i| sum_j |F(w_ij) - c_ij|^2,
    E_thin(F)      = 1/V sum_k |(Delta F)(v_k)|^2,
    E_lambda       = E_dist + lam E_thin,

with F piecewise linear on the subdivided octahedron (:class:`LumisphereBasis`). All of
them are quadratic in the lumisphere values, so every step of every fit (fairing here;
FQ, PFA and the hybrid in :mod:`estimate._compress`) is an exact linear solve; nothing
iterates to a tolerance except the Lloyd-type alternations themselves.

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
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ._data import (
    _CHUNK_BYTES,
    _OUTER_SAMPLES,
    _check_basis,
    _check_lam,
    _check_lumis,
    _check_values,
    _gather_rows,
    _point_chunks,
    _Samples,
    _segment_sum,
)
from ._lumisphere import EstimateError, LumisphereBasis

__all__ = [
    "dist_energy",
    "energy",
    "fair",
    "thin_energy",
]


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
