"""The lumisphere basis: piecewise-linear RGB functions on the subdivided octahedron.

A lumisphere is a function on the sphere of directions. Wood et al. represent it by its
values at the vertices of the regular octahedron |x| + |y| + |z| = 1 subdivided s times
by 4-to-1 subdivision, linearly interpolated over each small triangle, and reach the
octahedron from a unit direction w through the map

    h(w) = (sin(pi/2 wx), sin(pi/2 wy), sin(pi/2 wz)) / (|sin(pi/2 wx)| + ... ),

which distorts less than radial projection. The subdivision is planar (midpoints stay on
the octahedron's faces), so on each face the vertices form a regular triangular lattice
of spacing 1 / 2^s in the face's barycentric coordinates: finding the triangle that holds
a direction is an O(1) lattice lookup, not a search.

Vertex order is nested: the vertices of the (s-1)-times subdivided octahedron come first,
in their own nested order, then the vertices born at level s. A lumisphere at level s
restricted to its first 4 * 4^l + 2 values is its sampling at level l.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from rigs import SlfError, unique_edges

__all__ = [
    "EstimateError",
    "LumisphereBasis",
    "direction_from_octahedron",
    "octahedron_from_direction",
]

_HALF_PI = 0.5 * np.pi


class EstimateError(SlfError, ValueError):
    """An appearance-estimation input or result is not as expected; the message names the
    argument or field, what was expected and what was found."""


def _as_vectors(array, name: str) -> np.ndarray:
    out = np.asarray(array, dtype=np.float64)
    if out.ndim != 2 or out.shape[1] != 3:
        raise EstimateError(f"{name}: expected an (m, 3) array, found shape {out.shape}")
    if not np.all(np.isfinite(out)):
        raise EstimateError(f"{name}: expected finite values, found NaN or inf")
    return out


def octahedron_from_direction(directions) -> np.ndarray:
    """The paper's map h from unit directions onto the L1 unit octahedron.

    Parameters
    ----------
    directions : (m, 3) float, unit vectors (any frame; the map is frame-free)

    Returns
    -------
    points : (m, 3) float64, on |x| + |y| + |z| = 1, same octant as the direction

    Notes
    -----
    Wood et al. 2000, Sec. 2: h(w) = sin(pi/2 w) / |sin(pi/2 w)|_1, componentwise sine.
    """
    w = _as_vectors(directions, "directions")
    s = np.sin(_HALF_PI * w)
    l1 = np.abs(s).sum(axis=1, keepdims=True)
    if np.any(l1 == 0.0):
        bad = int(np.flatnonzero(l1[:, 0] == 0.0)[0])
        raise EstimateError(f"directions: expected unit vectors, found a zero vector at row {bad}")
    return s / l1


def direction_from_octahedron(points, *, max_iterations: int = 60) -> np.ndarray:
    """The exact inverse of :func:`octahedron_from_direction`.

    Parameters
    ----------
    points : (m, 3) float, on the L1 unit octahedron (other non-zero points are first
        scaled onto it along their ray)
    max_iterations : int, Newton steps at most (about 5 are needed for 1e-15)

    Returns
    -------
    directions : (m, 3) float64, unit vectors with h(directions) == points

    Notes
    -----
    Wood et al. 2000, Sec. 2 gives only the forward map h. Its inverse: with p = h(w),
    sin(pi/2 w_i) = t p_i for one scalar t > 0 per point. Rather than solve for t, whose
    equation has a square-root singularity near the axes, solve for the largest component
    theta = |w_k| (k = argmax |p_i|, r_i = |p_i| / |p_k| in [0, 1]):

        f(theta) = theta^2 + sum_{i != k} ((2/pi) arcsin(sin(pi/2 theta) r_i))^2 - 1 = 0.

    f is increasing on [1/sqrt(3), 1], f(1/sqrt(3)) <= 0 <= f(1), and its derivative is
    bounded away from zero there, so a bracketed Newton iteration converges to machine
    precision everywhere, axes and octant edges included.
    """
    p = _as_vectors(points, "points")
    a = np.abs(p)
    l1 = a.sum(axis=1)
    if np.any(l1 == 0.0):
        bad = int(np.flatnonzero(l1 == 0.0)[0])
        raise EstimateError(f"points: expected points on the octahedron, found zero at row {bad}")
    a = a / l1[:, None]
    k = np.argmax(a, axis=1)
    rows = np.arange(len(a))
    r = a / a[rows, k][:, None]
    r[rows, k] = 0.0  # the largest component is theta itself, handled apart
    lo = np.full(len(a), 1.0 / np.sqrt(3.0))
    hi = np.ones(len(a))
    # Radial projection is a good first guess.
    theta = np.clip(a[rows, k] / np.linalg.norm(a, axis=1), lo, hi)

    def residual(th):
        s = np.sin(_HALF_PI * th)[:, None]
        sr = np.clip(s * r, 0.0, 1.0)
        other = np.arcsin(sr) / _HALF_PI
        f = th * th + np.sum(other * other, axis=1) - 1.0
        # d/dtheta (2/pi arcsin(sin(pi/2 th) r)) = r cos(pi/2 th) / sqrt(1 - (r sin)^2)
        c = np.cos(_HALF_PI * th)[:, None]
        dother = r * c / np.sqrt(np.maximum(1.0 - sr * sr, 1e-300))
        df = 2.0 * th + 2.0 * np.sum(other * dother, axis=1)
        return f, df, other

    for _ in range(max_iterations):
        f, df, _other = residual(theta)
        lo = np.where(f < 0.0, theta, lo)
        hi = np.where(f > 0.0, theta, hi)
        step = theta - f / df
        inside = (step > lo) & (step < hi)
        new = np.where(inside, step, 0.5 * (lo + hi))
        new = np.where(f == 0.0, theta, new)
        done = np.max(np.abs(new - theta), initial=0.0) < 1e-15
        theta = new
        if done:
            break
    _f, _df, other = residual(theta)
    w = other
    w[rows, k] = theta
    w = np.copysign(w, p)
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def _birth_level(coords: np.ndarray, subdivision: int) -> np.ndarray:
    """Subdivision level at which each integer lattice point (on |X|+|Y|+|Z| = 2^s) is
    born: the smallest l with every coordinate divisible by 2^(s - l)."""
    level = np.full(len(coords), subdivision, dtype=np.int64)
    for lvl in range(subdivision - 1, -1, -1):
        step = 2 ** (subdivision - lvl)
        on = np.all(coords % step == 0, axis=1)
        level[on] = lvl
    return level


@dataclass(frozen=True, eq=False)
class LumisphereBasis:
    """Piecewise-linear functions on the s-times 4-to-1 subdivided octahedron.

    Attributes
    ----------
    subdivision : int, s
    vertices_oct : (V, 3) float64, vertex positions on the L1 octahedron, V = 4 * 4^s + 2
    directions : (V, 3) float64, the unit directions that h maps onto the vertices
    faces : (F, 3) int32, counter-clockwise seen from outside, F = 8 * 4^s
    laplacian : (V, V) scipy.sparse CSR float64, the umbrella operator
        (Delta F)(v) = mean of F over v's 1-ring neighbours - F(v)
    lattice : (2N+1, 2N+1, 2) int32, N = 2^s: vertex id of the lattice point
        (X, Y, sign Z) with |X| + |Y| + |Z| = N, the last index 0 for Z >= 0 and 1 for
        Z <= 0 (both filled where Z = 0)

    Notes
    -----
    Wood et al. 2000, Sec. 2 (s = 3: 258 vertices) and Sec. 4.2 (umbrella Laplacian).
    Build with :meth:`build`.
    """

    subdivision: int
    vertices_oct: np.ndarray
    directions: np.ndarray
    faces: np.ndarray
    laplacian: sp.csr_matrix
    lattice: np.ndarray

    @classmethod
    def build(cls, subdivision: int = 3) -> LumisphereBasis:
        """The basis of the octahedron subdivided ``subdivision`` times (0 to 7)."""
        if not isinstance(subdivision, (int, np.integer)) or not 0 <= subdivision <= 7:
            raise EstimateError(f"subdivision: expected an integer in 0..7, found {subdivision!r}")
        s = int(subdivision)
        n = 2**s
        # Integer lattice points of |X| + |Y| + |Z| = N, each Z = +-rem once (rem = 0 once).
        xs, ys = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
        xs, ys = xs.ravel(), ys.ravel()
        rem = n - np.abs(xs) - np.abs(ys)
        keep = rem >= 0
        xs, ys, rem = xs[keep], ys[keep], rem[keep]
        pos = np.stack([xs, ys, rem], axis=1)
        neg = np.stack([xs, ys, -rem], axis=1)[rem > 0]
        coords = np.concatenate([pos, neg])
        # Nested order: coarser levels first, then lexicographic for determinism.
        level = _birth_level(coords, s)
        order = np.lexsort((coords[:, 2], coords[:, 1], coords[:, 0], level))
        coords = coords[order]
        num_vertices = len(coords)

        lattice = np.full((2 * n + 1, 2 * n + 1, 2), -1, dtype=np.int32)
        ids = np.arange(num_vertices, dtype=np.int32)
        zpos = coords[:, 2] >= 0
        zneg = coords[:, 2] <= 0
        lattice[coords[zpos, 0] + n, coords[zpos, 1] + n, 0] = ids[zpos]
        lattice[coords[zneg, 0] + n, coords[zneg, 1] + n, 1] = ids[zneg]

        faces = _lattice_faces(lattice, n)
        vertices_oct = coords.astype(np.float64) / n
        directions = direction_from_octahedron(vertices_oct)
        laplacian = _umbrella_laplacian(faces, num_vertices)
        return cls(
            subdivision=s,
            vertices_oct=vertices_oct,
            directions=directions,
            faces=faces,
            laplacian=laplacian,
            lattice=lattice,
        )

    @property
    def num_vertices(self) -> int:
        """V, the number of values per colour channel of one lumisphere."""
        return len(self.vertices_oct)

    @cached_property
    def thin_gram(self) -> sp.csr_matrix:
        """(V, V) CSR float64: Laplacian^T Laplacian / V, so E_thin(F) = sum_c F_c^T G F_c.

        Notes
        -----
        Wood et al. 2000, Sec. 4.2: E_thin(F) = 1/V sum_k |Delta F(v_k)|^2.
        """
        lap = self.laplacian
        return (lap.T @ lap).tocsr() / float(self.num_vertices)

    @cached_property
    def thin_gram_pinv(self) -> np.ndarray:
        """(V, V) float64: Moore-Penrose inverse of :attr:`thin_gram`.

        The umbrella Laplacian of the connected octahedron annihilates exactly the
        constants, so the null space of the thin-plate Gram is span(1) and its pseudo-
        inverse is the inverse on the complement of the constants.
        """
        values, vectors = np.linalg.eigh(self.thin_gram.toarray())
        # Drop the one zero eigenvalue (constants); the rest are well above rounding.
        inv = np.where(np.arange(len(values)) == 0, 0.0, 1.0 / np.maximum(values, 1e-300))
        return (vectors * inv) @ vectors.T

    @cached_property
    def vertex_pairs(self) -> np.ndarray:
        """(P, 2) int32, the unordered vertex pairs (a, b) that share a triangle: the V
        pairs (v, v) first, then the edges with a < b; P = V + 3F/2.

        Two lumispheres' products at a sample only ever couple vertices of one triangle,
        so a data lumisphere's Gram matrix A^T A lives on these pairs.
        """
        edges = unique_edges(self.faces.astype(np.int64))[0]
        diagonal = np.repeat(np.arange(self.num_vertices)[:, None], 2, axis=1)
        return np.concatenate([diagonal, edges]).astype(np.int32)

    @cached_property
    def _pair_table(self):
        """Pair ids by ordered key a V + b: a dense (V*V,) table when V <= 1026 (4 MB),
        else sorted keys and their ids for a binary search."""
        pairs = self.vertex_pairs.astype(np.int64)
        v = self.num_vertices
        ids = np.arange(len(pairs), dtype=np.int32)
        keys = np.concatenate([pairs[:, 0] * v + pairs[:, 1], pairs[:, 1] * v + pairs[:, 0]])
        ids = np.concatenate([ids, ids])
        if v <= 1026:
            table = np.full(v * v, -1, dtype=np.int32)
            table[keys] = ids
            return table, None
        keys, first = np.unique(keys, return_index=True)
        return keys, ids[first]

    def pair_ids(self, a, b) -> np.ndarray:
        """Index into :attr:`vertex_pairs` of the unordered pairs {a, b}, int32, the
        broadcast shape of a and b. Raises EstimateError where a and b share no triangle.
        """
        v = self.num_vertices
        query = np.asarray(a, dtype=np.int64) * v + np.asarray(b, dtype=np.int64)
        first, second = self._pair_table
        if second is None:
            out = first[query]
            ok = np.all(out >= 0)
        else:
            pos = np.clip(np.searchsorted(first, query), 0, len(first) - 1)
            ok = np.array_equal(first[pos], query)
            out = second[pos]
        if not ok:
            raise EstimateError(
                "a, b: expected vertices of one triangle, found a non-adjacent pair"
            )
        return out

    def locate(self, directions, *, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
        """The triangle of the subdivided octahedron holding each direction.

        Parameters
        ----------
        directions : (m, 3) float, unit vectors
        dtype : float dtype of the weights (float32 for bulk data, float64 for tests)

        Returns
        -------
        vertex_ids : (m, 3) int32, the three vertices of the triangle holding h(w)
        weights : (m, 3) ``dtype``, barycentric coordinates of h(w) in that triangle:
            >= 0, summing to 1, and sum_t weights_t vertices_oct[vertex_ids_t] = h(w)

        Notes
        -----
        O(1) per direction: the signs of h(w) give the octahedron face (the octant); on
        it, (|x|, |y|) * 2^s lies in a regular lattice whose cell and half-cell (upward or
        downward triangle) are read off the integer and fractional parts. Directions on
        a face boundary belong to either face; the vertex off the boundary then gets
        weight 0.
        """
        p = octahedron_from_direction(directions)
        n = 2**self.subdivision
        a = np.abs(p)
        u = a[:, 0] * n
        v = a[:, 1] * n
        # Rounding may put u + v a hair above N; pull it back onto the face.
        over = np.maximum(u + v - n, 0.0)
        u = u - 0.5 * over
        v = v - 0.5 * over
        i = np.clip(np.floor(u), 0, n - 1).astype(np.int64)
        j = np.clip(np.floor(v), 0, n - 1).astype(np.int64)
        # On the diagonal edge u + v = N both floors can sum to N: step back one cell.
        excess = i + j > n - 1
        dec_i = excess & (i > 0)
        i = i - dec_i
        j = j - (excess & ~dec_i)
        fu = u - i
        fv = v - j
        # A downward triangle exists only for i + j <= N - 2.
        down = (fu + fv > 1.0) & (i + j <= n - 2)
        li = np.where(down[:, None], np.stack([i + 1, i, i + 1], 1), np.stack([i, i + 1, i], 1))
        lj = np.where(down[:, None], np.stack([j + 1, j + 1, j], 1), np.stack([j, j, j + 1], 1))
        w = np.where(
            down[:, None],
            np.stack([fu + fv - 1.0, 1.0 - fu, 1.0 - fv], 1),
            np.stack([1.0 - fu - fv, fu, fv], 1),
        )
        w = np.clip(w, 0.0, 1.0)
        w /= w.sum(axis=1, keepdims=True)
        sx = np.where(p[:, 0] < 0, -1, 1)[:, None]
        sy = np.where(p[:, 1] < 0, -1, 1)[:, None]
        zs = np.broadcast_to((p[:, 2] < 0)[:, None], li.shape).astype(np.int64)
        ids = self.lattice[sx * li + n, sy * lj + n, zs]
        return ids.astype(np.int32), w.astype(dtype)

    def evaluate(self, values, vertex_ids, weights, *, point_index=None) -> np.ndarray:
        """Piecewise-linear evaluation of lumispheres at located directions.

        Parameters
        ----------
        values : (V, C) one lumisphere, or (n, V, C) one per point
        vertex_ids, weights : (m, 3), from :meth:`locate`
        point_index : (m,) int, required with (n, V, C) values: the lumisphere of row j

        Returns
        -------
        (m, C), dtype of ``values`` and ``weights`` combined
        """
        values = np.asarray(values)
        vertex_ids = np.asarray(vertex_ids)
        weights = np.asarray(weights)
        m = len(vertex_ids)
        if vertex_ids.shape != (m, 3) or weights.shape != (m, 3):
            raise EstimateError(
                "vertex_ids, weights: expected two (m, 3) arrays, found shapes "
                f"{vertex_ids.shape} and {weights.shape}"
            )
        num_vertices = self.num_vertices
        if values.ndim == 2:
            if values.shape[0] != num_vertices:
                raise EstimateError(
                    f"values: expected ({num_vertices}, C) for s={self.subdivision}, "
                    f"found {values.shape}"
                )
            if point_index is not None:
                raise EstimateError("point_index: only meaningful with (n, V, C) values")
            gathered = values[vertex_ids]
        elif values.ndim == 3:
            if values.shape[1] != num_vertices:
                raise EstimateError(
                    f"values: expected (n, {num_vertices}, C) for s={self.subdivision}, "
                    f"found {values.shape}"
                )
            if point_index is None:
                raise EstimateError("point_index: required with (n, V, C) values, found None")
            point_index = np.asarray(point_index)
            if point_index.shape != (m,):
                raise EstimateError(
                    f"point_index: expected shape ({m},), found {point_index.shape}"
                )
            gathered = values[point_index[:, None], vertex_ids]
        else:
            raise EstimateError(f"values: expected (V, C) or (n, V, C), found {values.shape}")
        return np.einsum("mt,mtc->mc", weights.astype(gathered.dtype, copy=False), gathered)

    def apply_laplacian(self, values) -> np.ndarray:
        """The umbrella Laplacian of each lumisphere: (n, V, C) -> (n, V, C) float64."""
        values = np.asarray(values, dtype=np.float64)
        n, num_vertices, c = values.shape
        flat = values.transpose(1, 0, 2).reshape(num_vertices, n * c)
        return (self.laplacian @ flat).reshape(num_vertices, n, c).transpose(1, 0, 2)


def _lattice_faces(lattice: np.ndarray, n: int) -> np.ndarray:
    """All 8 * N^2 triangles, counter-clockwise seen from outside."""
    faces = []
    iu, ju = np.nonzero(np.add.outer(np.arange(n), np.arange(n)) <= n - 1)
    idn, jdn = np.nonzero(np.add.outer(np.arange(n), np.arange(n)) <= n - 2)
    up_i = np.stack([iu, iu + 1, iu], 1)
    up_j = np.stack([ju, ju, ju + 1], 1)
    dn_i = np.stack([idn + 1, idn, idn + 1], 1)
    dn_j = np.stack([jdn + 1, jdn + 1, jdn], 1)
    li = np.concatenate([up_i, dn_i])
    lj = np.concatenate([up_j, dn_j])
    for sx in (1, -1):
        for sy in (1, -1):
            for sz in (1, -1):
                zs = 0 if sz > 0 else 1
                tri = lattice[sx * li + n, sy * lj + n, zs]
                # The (i, j) lattice is counter-clockwise in the + octant; each mirror
                # reverses the orientation.
                if sx * sy * sz < 0:
                    tri = tri[:, [0, 2, 1]]
                faces.append(tri)
    return np.concatenate(faces).astype(np.int32)


def _umbrella_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """(Delta F)(v) = mean over 1-ring neighbours of F - F(v), as a CSR matrix."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    adjacency = sp.coo_matrix(
        (np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_vertices, num_vertices)
    ).tocsr()
    adjacency.data[:] = 1.0  # each undirected edge appears in two faces
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    lap = sp.diags(1.0 / degree) @ adjacency - sp.identity(num_vertices, format="csr")
    return lap.tocsr()
