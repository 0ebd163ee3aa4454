"""Pass 2 of the two-pass renderer (Wood et al. 2000, Sec. 5.1) as one numba loop over
the object pixels.

Every stored method is one case of a *mixture*: per active grid point a subspace index
s and coefficients b (Q of them), over a prototype table P (S, Q, V, 3), the residual
being sum_q b_q P[s, q](w~). FQ is Q = 1 with s the codeword; PFA is S = 1; the hybrid
is both; fair is one "subspace" per point. Per pixel: the base-face parameter point,
the three grid points around it and their weights (as ``estimate.grid_weights``), the
view direction reflected about each grid point's normal, the paper's map h onto the
octahedron and the triangle of the subdivided octahedron holding it (as
``LumisphereBasis.locate``), then median + residual, clipped at 0, blended with the
three weights. This is the same arithmetic as ``SurfaceLightField.evaluate`` (numpy),
which the report uses; tests check the two agree.
"""

from __future__ import annotations

import numba
import numpy as np

from estimate import LumisphereBasis, SurfaceLightField
from rigs import srgb_to_linear

__all__ = ["Mixture", "shade", "srgb8_lut", "encode_srgb8"]

# numba's default picks TBB first, and warns on every process that the TBB here is too
# old; OpenMP (libgomp, which open3d needs anyway) is the next choice it would make.
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER = "omp"


class Mixture:
    """A stored field as flat arrays for :func:`shade`.

    Attributes
    ----------
    row : (n,) int32, per grid point its active row, -1 for median only
    normals : (n, 3) float32
    medians : (n, 3) float32, linear
    subspace : (a,) int32
    coefficients : (a, Q) float32, barycentric (renormalised as the field reads them)
    prototypes : (S, Q, V, 3) float32
    lattice : (2N+1, 2N+1, 2) int32, the octahedron's vertex ids (``basis.lattice``)
    subdivision : int, s (N = 2**s)
    """

    def __init__(self, field: SurfaceLightField, basis: LumisphereBasis):
        arrays = field.arrays
        active = ~field.diffuse
        num_active = int(active.sum())
        self.row = np.where(active, np.cumsum(active) - 1, -1).astype(np.int32)
        self.normals = np.ascontiguousarray(field.normals, np.float32)
        self.medians = srgb_to_linear(field.medians_srgb / 255.0).astype(np.float32)
        nv = basis.num_vertices
        if field.method == "fair":
            self.prototypes = np.asarray(arrays["values"], np.float32)[:, None]
            self.subspace = np.arange(num_active, dtype=np.int32)
            self.coefficients = np.ones((num_active, 1), np.float32)
        elif field.method == "fq":
            self.prototypes = np.asarray(arrays["codewords"], np.float32)[:, None]
            self.subspace = np.asarray(arrays["indices"], np.int32)
            self.coefficients = np.ones((num_active, 1), np.float32)
        else:
            protos = np.asarray(arrays["prototypes"], np.float32)
            self.prototypes = protos[None] if field.method == "pfa" else protos
            b = arrays["coefficients"].astype(np.float32)
            total = b.sum(axis=1, keepdims=True)
            self.coefficients = np.where(
                total > 0, b / np.maximum(total, 1e-12), 1.0 / b.shape[1]
            ).astype(np.float32)
            self.subspace = (
                np.zeros(num_active, np.int32)
                if field.method == "pfa"
                else np.asarray(arrays["assignments"], np.int32)
            )
        self.prototypes = np.ascontiguousarray(
            self.prototypes.reshape(-1, self.prototypes.shape[1], nv, 3)
        )
        self.lattice = np.ascontiguousarray(basis.lattice, np.int32)
        self.environment = np.ascontiguousarray(
            arrays.get("environment_rotation", np.eye(3)), np.float64
        )
        self.subdivision = int(basis.subdivision)


def shade(
    mixture: Mixture,
    face: np.ndarray,
    local_bary: np.ndarray,
    view_dirs: np.ndarray,
    finest_base_face: np.ndarray,
    corner_bary: np.ndarray,
    face_resolution: np.ndarray,
    face_offsets: np.ndarray,
) -> np.ndarray:
    """Linear RGB of k object pixels.

    Parameters
    ----------
    mixture : Mixture
    face : (k,) int, finest face per pixel
    local_bary : (k, 3) float, barycentrics in that face
    view_dirs : (k, 3) float, unit, world frame, from the surface towards the viewer
    finest_base_face : (m,) int, corner_bary : (m, 3, 3) float
    face_resolution : (m0,) int, face_offsets : (m0 + 1,) int

    Returns
    -------
    (k, 3) float32
    """
    out = np.empty((len(face), 3), np.float32)
    _shade(
        np.ascontiguousarray(face, np.int64),
        np.ascontiguousarray(local_bary, np.float32),
        np.ascontiguousarray(view_dirs, np.float32),
        np.ascontiguousarray(finest_base_face, np.int64),
        np.ascontiguousarray(corner_bary, np.float64),
        np.ascontiguousarray(face_resolution, np.int64),
        np.ascontiguousarray(face_offsets, np.int64),
        mixture.row,
        mixture.normals,
        mixture.medians,
        mixture.subspace,
        mixture.coefficients,
        mixture.prototypes,
        mixture.lattice,
        2**mixture.subdivision,
        mixture.environment,
        out,
    )
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _sin_half_pi(x):
    """sin(pi/2 x) for x in [-1, 1]: an odd degree-9 least-squares polynomial on
    Chebyshev nodes, within 3.4e-9 of the sine (float32 resolves 6e-8); measured 2.7 ns
    against 11.5 ns for np.sin in a numba loop here."""
    x2 = x * x
    return x * (1.57079629 + x2 * (-0.645963358 + x2 * (0.0796884737 + x2 * (
        -0.00467221857 + x2 * 0.000150816313))))  # fmt: skip


@numba.njit(cache=True, nogil=True, inline="always")
def _cell_triangle(i, j, fx, fy, n):
    """The triangle of lattice cell (i, j) of a resolution-n triangle holding the point
    with fractional parts (fx, fy): its corners (i, j) and raw linear weights. The
    downward triangle exists only for i + j <= n - 2. The grid of a base face
    (``estimate.grid_weights``) and a face of the octahedron (``LumisphereBasis.locate``)
    are both such lattices; each caller clips the weights as its numpy twin does."""
    if fx + fy > 1.0 and i + j <= n - 2:
        return i + 1, j + 1, i, j + 1, i + 1, j, fx + fy - 1.0, 1.0 - fx, 1.0 - fy
    return i, j, i + 1, j, i, j + 1, 1.0 - fx - fy, fx, fy


@numba.njit(cache=True, nogil=True, parallel=True)
def _shade(face, local, view, base_of, corner, res, offs, row, normals, medians, sub, coef,
           protos, lattice, nlat, env, out):  # fmt: skip
    q_count = protos.shape[1]
    for k in numba.prange(face.shape[0]):
        f = face[k]
        # Parameter point in the base face.
        b1 = (
            local[k, 0] * corner[f, 0, 1]
            + local[k, 1] * corner[f, 1, 1]
            + local[k, 2] * corner[f, 2, 1]
        )
        b2 = (
            local[k, 0] * corner[f, 0, 2]
            + local[k, 1] * corner[f, 1, 2]
            + local[k, 2] * corner[f, 2, 2]
        )
        bf = base_of[f]
        n = res[bf]
        x = max(b1, 0.0) * n
        y = max(b2, 0.0) * n
        j = min(max(int(np.floor(y)), 0), n - 1)
        i = min(max(int(np.floor(x)), 0), n - 1 - j)
        fx = min(max(x - i, 0.0), 1.0)
        fy = min(max(y - j, 0.0), 1.0)
        gi0, gj0, gi1, gj1, gi2, gj2, w0, w1, w2 = _cell_triangle(i, j, fx, fy, n)
        w0, w1, w2 = max(w0, 0.0), max(w1, 0.0), max(w2, 0.0)
        wsum = max(w0 + w1 + w2, 1e-300)
        base = offs[bf]
        r = 0.0
        g = 0.0
        bl = 0.0
        for t in range(3):
            if t == 0:
                gi, gj, wt = gi0, gj0, w0 / wsum
            elif t == 1:
                gi, gj, wt = gi1, gj1, w1 / wsum
            else:
                gi, gj, wt = gi2, gj2, w2 / wsum
            p = base + gj * (n + 1) - (gj * (gj - 1)) // 2 + gi
            cr, cg, cb = medians[p, 0], medians[p, 1], medians[p, 2]
            a = row[p]
            if a >= 0:
                # Reflect the view direction about the point's normal.
                nx, ny, nz = normals[p, 0], normals[p, 1], normals[p, 2]
                vx, vy, vz = view[k, 0], view[k, 1], view[k, 2]
                d = 2.0 * (nx * vx + ny * vy + nz * vz)
                wx, wy, wz = d * nx - vx, d * ny - vy, d * nz - vz
                norm = np.sqrt(wx * wx + wy * wy + wz * wz)
                if norm > 0:
                    wx, wy, wz = wx / norm, wy / norm, wz / norm
                # A rotated environment: look up R^T w~.
                wx, wy, wz = (
                    env[0, 0] * wx + env[1, 0] * wy + env[2, 0] * wz,
                    env[0, 1] * wx + env[1, 1] * wy + env[2, 1] * wz,
                    env[0, 2] * wx + env[1, 2] * wy + env[2, 2] * wz,
                )
                # h: componentwise sine, onto the L1 octahedron.
                sx, sy, sz = _sin_half_pi(wx), _sin_half_pi(wy), _sin_half_pi(wz)
                l1 = abs(sx) + abs(sy) + abs(sz)
                px, py, pz = sx / l1, sy / l1, sz / l1
                u = abs(px) * nlat
                v = abs(py) * nlat
                over = max(u + v - nlat, 0.0)
                u -= 0.5 * over
                v -= 0.5 * over
                li = min(max(int(np.floor(u)), 0), nlat - 1)
                lj = min(max(int(np.floor(v)), 0), nlat - 1)
                if li + lj > nlat - 1:
                    if li > 0:
                        li -= 1
                    else:
                        lj -= 1
                fu = u - li
                fv = v - lj
                ai, aj, bi, bj, ci, cj, o0, o1, o2 = _cell_triangle(li, lj, fu, fv, nlat)
                o0, o1, o2 = min(max(o0, 0.0), 1.0), min(max(o1, 0.0), 1.0), min(max(o2, 0.0), 1.0)
                osum = o0 + o1 + o2
                o0, o1, o2 = o0 / osum, o1 / osum, o2 / osum
                signx = -1 if px < 0 else 1
                signy = -1 if py < 0 else 1
                zs = 1 if pz < 0 else 0
                v0 = lattice[signx * ai + nlat, signy * aj + nlat, zs]
                v1 = lattice[signx * bi + nlat, signy * bj + nlat, zs]
                v2 = lattice[signx * ci + nlat, signy * cj + nlat, zs]
                s = sub[a]
                for q in range(q_count):
                    c = coef[a, q]
                    if c == 0.0:
                        continue
                    cr += c * (
                        o0 * protos[s, q, v0, 0]
                        + o1 * protos[s, q, v1, 0]
                        + o2 * protos[s, q, v2, 0]
                    )
                    cg += c * (
                        o0 * protos[s, q, v0, 1]
                        + o1 * protos[s, q, v1, 1]
                        + o2 * protos[s, q, v2, 1]
                    )
                    cb += c * (
                        o0 * protos[s, q, v0, 2]
                        + o1 * protos[s, q, v1, 2]
                        + o2 * protos[s, q, v2, 2]
                    )
            r += wt * max(cr, 0.0)
            g += wt * max(cg, 0.0)
            bl += wt * max(cb, 0.0)
        out[k, 0] = r
        out[k, 1] = g
        out[k, 2] = bl


def srgb8_lut(size: int = 65536) -> np.ndarray:
    """(size,) uint8: 8-bit sRGB of linear values i / (size - 1), rounded. At 65536
    entries a step is at most 0.05 of an 8-bit level (near black, where sRGB is
    steepest), so it rounds as the exact encoding but at level boundaries."""
    from rigs import linear_to_srgb

    return np.round(linear_to_srgb(np.linspace(0.0, 1.0, size)) * 255.0).astype(np.uint8)


@numba.njit(cache=True, nogil=True, parallel=True)
def _encode(linear, lut, out):
    top = lut.shape[0] - 1
    for k in numba.prange(linear.shape[0]):
        for c in range(3):
            x = min(max(linear[k, c], 0.0), 1.0)
            out[k, c] = lut[int(x * top + 0.5)]


def encode_srgb8(linear: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """(k, 3) linear float32 to 8-bit sRGB through ``lut`` (:func:`srgb8_lut`)."""
    flat = np.ascontiguousarray(linear.reshape(-1, 3), np.float32)
    out = np.empty(flat.shape, np.uint8)
    _encode(flat, lut, out)
    return out.reshape(linear.shape)
