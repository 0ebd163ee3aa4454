"""Hole filling (beyond the paper): grid points that no photo saw get plausible values.

Without it they store a zero median and render black. Here the median ("diffuse") map
is diffused over the surface: on the k-nearest-neighbour graph of the grid points, the
unseen points' medians are the harmonic extension of the seen ones (each the mean of its
neighbours; one sparse solve). The view-dependent part (codeword, coefficients,
subspace, faired lumisphere) is copied from the nearest seen point, since averaging
discrete indices has no meaning and a reflected lumisphere carries its highlight with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

__all__ = ["FillResult", "fill_unseen"]


@dataclass
class FillResult:
    """The filled field.

    Attributes
    ----------
    medians : (n, 3) float32, linear
    active : (n,) bool, points with a view-dependent part
    per_point : dict of arrays, one row per active point in point order
    filled : int, unseen points given values
    """

    medians: np.ndarray
    active: np.ndarray
    per_point: dict
    filled: int


def fill_unseen(
    positions: np.ndarray,
    seen: np.ndarray,
    medians: np.ndarray,
    active: np.ndarray,
    per_point: dict,
    *,
    neighbours: int = 8,
) -> FillResult:
    """Give every unseen grid point a median and, from its nearest seen point, the rest.

    Parameters
    ----------
    positions : (n, 3) float, grid point positions (metres)
    seen : (n,) bool, points with samples
    medians : (n, 3) float, linear; the unseen rows are ignored
    active : (n,) bool, points with a view-dependent part (a subset of ``seen``)
    per_point : dict of str to (a, ...) arrays, one row per active point in point order
    neighbours : int, k of the graph

    Returns
    -------
    FillResult
    """
    positions = np.asarray(positions, np.float64)
    seen = np.asarray(seen, bool)
    active = np.asarray(active, bool)
    medians = np.asarray(medians, np.float32).copy()
    n = len(positions)
    unseen = np.flatnonzero(~seen)
    if len(unseen) == 0 or not seen.any():
        return FillResult(medians, active.copy(), dict(per_point), 0)
    seen_idx = np.flatnonzero(seen)
    k = min(neighbours + 1, n)
    _, nbr = cKDTree(positions).query(positions[unseen], k=k)
    nbr = nbr[:, 1:]  # drop the point itself
    # Harmonic extension: for every unseen i, deg_i m_i - sum_{j unseen} m_j =
    # sum_{j seen} m_j over its neighbours.
    position_of = np.full(n, -1, np.int64)
    position_of[unseen] = np.arange(len(unseen))
    rows = np.repeat(np.arange(len(unseen)), nbr.shape[1])
    cols = nbr.ravel()
    inner = position_of[cols] >= 0
    u = len(unseen)
    src, dst = rows[inner], position_of[cols[inner]]  # edges between unseen points
    coupling = sp.csr_matrix((np.ones(len(src)), (src, dst)), shape=(u, u))
    rhs = np.zeros((u, 3))
    np.add.at(rhs, rows[~inner], medians[cols[~inner]].astype(np.float64))
    touches_seen = np.bincount(rows[~inner], minlength=u) > 0
    # The neighbour graph is directed (j among i's k nearest, not always i among j's), so
    # a point's equation is tied to the seen medians only if a chain of neighbours leads
    # from it to a point with a seen neighbour. Others (an island, or a tight cluster of
    # unseen points that are each other's nearest while a point beside it counts them
    # among its own: connected, yet its rows sum to zero and the system is singular)
    # take their nearest seen point's median, kept out of the solve.
    solvable = _reaches(src, dst, touches_seen)
    seen_tree = cKDTree(positions[seen_idx])
    _, nearest = seen_tree.query(positions[unseen])
    source = seen_idx[nearest]
    values = medians[source].astype(np.float64)
    if solvable.any():
        keep = np.flatnonzero(solvable)
        # A solvable point's neighbours outside the solve enter with their fixed values.
        fixed = solvable[src] & ~solvable[dst]
        np.add.at(rhs, src[fixed], values[dst[fixed]])
        system = sp.diags(np.full(u, float(nbr.shape[1]))) - coupling
        system = system[keep][:, keep].tocsc()
        values[keep] = spla.spsolve(system, rhs[keep]).reshape(len(keep), 3)
    medians[unseen] = values.astype(np.float32)
    # The view-dependent part: the nearest seen point's, if it has one.
    from_point = np.arange(n)
    from_point[unseen] = source
    new_active = active[from_point]
    row_of = np.cumsum(active) - 1
    rows_out = row_of[from_point[new_active]]
    filled = {name: np.asarray(array)[rows_out] for name, array in per_point.items()}
    return FillResult(medians, new_active, filled, len(unseen))


def _reaches(src: np.ndarray, dst: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(u,) bool: the nodes from which the edges ``src`` -> ``dst`` ((e,) int each) lead
    to a node of ``targets`` ((u,) bool), those included."""
    u = len(targets)
    # Breadth first from one extra node (u) joined to every target, along reversed edges.
    start = np.flatnonzero(targets)
    reverse = sp.csr_matrix(
        (np.ones(len(src) + len(start)), (np.r_[dst, np.full(len(start), u)], np.r_[src, start])),
        shape=(u + 1, u + 1),
    )
    order = csgraph.breadth_first_order(reverse, u, directed=True, return_predecessors=False)
    out = np.zeros(u, bool)
    out[order[order < u]] = True
    return out
