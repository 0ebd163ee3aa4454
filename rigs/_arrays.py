"""Small array helpers shared by the packages."""

from __future__ import annotations

import numpy as np


def unique_pairs(pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of a non-negative integer pair array, sorted, and the inverse.

    The same result as ``np.unique(pairs, axis=0, return_inverse=True)`` (rows in
    lexicographic order, ``unique[inverse] == pairs``), through one int64 key per row:
    ``np.unique(axis=0)`` sorts the rows as opaque records, 4.2 s against 0.16 s for
    the 768,000 edge rows of a 256,000-face mesh.

    Parameters
    ----------
    pairs : (m, 2) integer array, entries >= 0 (mesh edges as vertex-index pairs)

    Returns
    -------
    unique : (u, 2) int64
    inverse : (m,) int64
    """
    pairs = np.asarray(pairs)
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"unique_pairs: expected an (m, 2) array, found shape {pairs.shape}")
    pairs = pairs.astype(np.int64, copy=False)
    if len(pairs) == 0:
        return pairs.reshape(0, 2), np.zeros(0, np.int64)
    if pairs.min() < 0:
        raise ValueError("unique_pairs: expected non-negative entries")
    base = int(pairs[:, 1].max()) + 1
    if int(pairs[:, 0].max()) >= (2**63 - 1) // base:
        raise ValueError("unique_pairs: entries too large for one int64 key per row")
    keys, inverse = np.unique(pairs[:, 0] * base + pairs[:, 1], return_inverse=True)
    unique = np.stack([keys // base, keys % base], axis=1)
    return unique, inverse.reshape(-1).astype(np.int64, copy=False)


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct edges of a triangle mesh and each face corner's edge.

    Parameters
    ----------
    faces : (m, 3) non-negative integer array

    Returns
    -------
    edges : (u, 2) int64
        Vertex pairs (a < b), in lexicographic order.
    inverse : (3m,) int64
        The edge of every face's sides, all sides 01 first, then 12, then 20:
        ``inverse.reshape(3, -1).T`` is (m, 3) per face.
    """
    f = np.asarray(faces)
    sides = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return unique_pairs(np.sort(sides, axis=1))
