"""Simplex-constrained quadratic programs: the exact minimum of a convex quadratic over
the barycentric coordinates of a simplex, batched over points (projection onto a convex
hull, Wood et al. 2000, Sec. 4.6).

Projecting a data lumisphere onto a PFA subspace, or onto one subspace of a hybrid, is
such a program: its Q unknowns are the coefficients of the lumisphere in the convex hull
of the Q prototypes. The codebook engine (:mod:`estimate._codebook`) solves one per point
and subspace, exactly: by enumerating the faces of the simplex up to ``ENUMERATE_MAX_Q``
unknowns, by a primal active-set method above that (:func:`_simplex_qp` says why both are
exact). Kept apart because it is plain numerics: it knows nothing of lumispheres.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

from ._data import _CHUNK_BYTES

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
