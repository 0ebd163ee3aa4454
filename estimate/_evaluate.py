"""Evaluation of fitted lumispheres at arbitrary (point, direction) pairs, for rendering
and reports: pointwise-faired lumispheres, and the FQ, PFA and hybrid light fields with
the median added back (Wood et al. 2000, Sec. 4.4-4.6, Sec. 5).

Every model is evaluated as a mixture of prototypes per point (one for faired values and
FQ, q+1 for PFA and the hybrid), in chunks of queries, each query gathering only the
three vertices of its direction's triangle. Kept apart from the fitting, on which it does
not depend: rendering a stored light field only evaluates it.
"""

from __future__ import annotations

import numpy as np

from ._data import _as_prototypes, _check_basis, _check_values
from ._lumisphere import EstimateError

__all__ = [
    "evaluate_faired",
    "evaluate_fq",
    "evaluate_hybrid",
    "evaluate_pfa",
]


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
