"""Pass 1 of the two-pass renderer (Wood et al. 2000, Sec. 5.1): a z-buffer rasteriser
that writes, per pixel, the face seen and its barycentric coordinates.

Why a rasteriser and not the ray caster the report uses: its cost follows the number of
faces drawn plus the pixels they cover, so a smaller level-of-detail mesh draws faster
(Sec. 5.2); a ray caster's acceleration structure is built once over the finest mesh.

Lens distortion bends straight edges, so coverage is not decided in the image. Each face
is projected (with distortion) only to find the pixels it may cover: per row, the span
of pixel centres inside its projected corners' triangle grown by a bound on the lens's
bend of its edges. Each candidate pixel's own ray, through the undistorted pixel centre,
is intersected with the face exactly (scalar triple products in the camera frame). The
result is the ray cast's answer per pixel centre, at a rasteriser's cost. Faces that
cross the camera's plane or reach far out of the image (a large occluder) are clipped,
in 3D and then on the normalised image plane, to find their pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from rigs import CameraIntrinsics

__all__ = ["Fragments", "camera_rays", "rasterize"]

BACKGROUND = -1
OCCLUDER = -2
TILE = 8  # pixels per side of the occluder pass's depth tiles


@dataclass
class Fragments:
    """Pass 1's output for one view.

    Attributes
    ----------
    face : (h, w) int32
        The face seen per pixel centre; ``BACKGROUND`` (-1) or ``OCCLUDER`` (-2).
    bary : (h, w, 3) float32
        Barycentric coordinates in that face (corners 0, 1, 2).
    depth : (h, w) float32
        Distance along the unit pixel ray, metres (inf where nothing is hit).
    faces_drawn : int
        Faces that reached the per-pixel stage (not culled).
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    faces_drawn: int

    @property
    def object_mask(self) -> np.ndarray:
        return self.face >= 0


_RAY_CACHE: dict = {}


def camera_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(h, w, 3) float64 unit rays in the camera frame through every pixel centre
    (distortion undone), cached per intrinsics."""
    key = intrinsics  # frozen dataclass: hashable by value
    rays = _RAY_CACHE.get(key)
    if rays is None:
        h, w = intrinsics.height, intrinsics.width
        v, u = np.mgrid[0:h, 0:w]
        pixels = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
        rays = intrinsics.pixel_rays(pixels).reshape(h, w, 3)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays
    return rays


def rasterize(
    vertices_world: np.ndarray,
    faces: np.ndarray,
    intrinsics: CameraIntrinsics,
    world_from_cam: np.ndarray,
    *,
    occluders=(),
    cull_backfaces: bool = True,
    rays: np.ndarray | None = None,
    margin_px: float = 0.05,
) -> Fragments:
    """Rasterise a mesh (and occluders, depth only) into a view.

    Parameters
    ----------
    vertices_world : (n, 3) float, metres, world frame
    faces : (m, 3) int, counter-clockwise seen from outside
    intrinsics : CameraIntrinsics
    world_from_cam : (4, 4) float64
    occluders : sequence of ((v, 3), (f, 3)) meshes that hide the object (the platform);
        they write depth and ``OCCLUDER``, never a face id
    cull_backfaces : bool
        Skip faces turned away from the camera (the object is closed); occluders are
        never culled.
    rays : (h, w, 3) float64, optional, :func:`camera_rays` of ``intrinsics``
    margin_px : float
        How far past the straight lines between its projected corners a face may be
        tested, on top of the bend of its edges by the lens (bounded per face from its
        size and the distortion coefficients).

    Returns
    -------
    Fragments
    """
    h, w = intrinsics.height, intrinsics.width
    if rays is None:
        rays = camera_rays(intrinsics)
    cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
    face_buf = np.full((h, w), BACKGROUND, np.int32)
    bary_buf = np.zeros((h, w, 3), np.float32)
    depth_buf = np.full((h, w), np.inf, np.float32)
    drawn = 0
    # The object first, then the occluders only over the object's pixels: an occluder
    # matters only where it hides the object (elsewhere the pixel is background anyway),
    # and the platform's few large faces would otherwise cost more than the object.
    meshes = [(vertices_world, faces, 0, cull_backfaces)]
    meshes += [(v, f, OCCLUDER, False) for v, f in occluders]
    clip = np.array([0, w - 1, 0, h - 1], np.int64)
    # The farthest depth written per 8 x 8 tile by the object pass: an upper bound on
    # the object's depth there (later writes are nearer), kept while drawing.
    tiles = np.full(((h + TILE - 1) // TILE, (w + TILE - 1) // TILE), -np.inf, np.float32)
    k1, k2, p1, p2, k3 = (abs(float(x)) for x in intrinsics.dist)
    corner_rays = rays[[0, 0, -1, -1], [0, -1, 0, -1]]
    r_image = float(np.max(np.hypot(corner_rays[:, 0], corner_rays[:, 1]) / corner_rays[:, 2]))
    border = np.concatenate([rays[0], rays[-1], rays[:, 0], rays[:, -1]])
    xy = border[:, :2] / border[:, 2:]
    pad = 2.0 / min(intrinsics.fx, intrinsics.fy)  # two pixels
    lens = np.array(
        [k1, k2, k3, p1 + p2, max(intrinsics.fx, intrinsics.fy), 1.25 * r_image,
         xy[:, 0].min() - pad, xy[:, 0].max() + pad, xy[:, 1].min() - pad, xy[:, 1].max() + pad,
         intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, *intrinsics.dist],
        np.float64,
    )  # fmt: skip
    for vertices, tris, tag, cull in meshes:
        v = np.asarray(vertices, np.float64)
        vc = v @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        front = vc[:, 2] > 1e-6
        uv = np.full((len(vc), 2), np.nan)
        uv[front] = intrinsics.project(vc[front])
        count, bbox = _raster(
            vc,
            uv,
            front,
            np.ascontiguousarray(tris, np.int64),
            rays,
            face_buf,
            bary_buf,
            depth_buf,
            tag,
            cull,
            clip,
            margin_px,
            tiles,
            lens,
            float(tiles.max()) if tag != 0 else np.inf,
        )
        if tag == 0:
            drawn += count
            clip = bbox  # the object's pixels lie in here
    return Fragments(face_buf, bary_buf, depth_buf, int(drawn))


@numba.njit(cache=True, nogil=True, inline="always")
def _origin_to_triangle(ax, ay, az, bx, by, bz, cx, cy, cz):
    """Distance from the origin (the camera) to the triangle abc (Ericson, Real-Time
    Collision Detection, 5.1.5, with p = 0)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = -ax, -ay, -az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return np.sqrt(ax * ax + ay * ay + az * az)
    bpx, bpy, bpz = -bx, -by, -bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return np.sqrt(bx * bx + by * by + bz * bz)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        qx, qy, qz = ax + t * abx, ay + t * aby, az + t * abz
        return np.sqrt(qx * qx + qy * qy + qz * qz)
    cpx, cpy, cpz = -cx, -cy, -cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return np.sqrt(cx * cx + cy * cy + cz * cz)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        qx, qy, qz = ax + t * acx, ay + t * acy, az + t * acz
        return np.sqrt(qx * qx + qy * qy + qz * qz)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx, qy, qz = bx + t * (cx - bx), by + t * (cy - by), bz + t * (cz - bz)
        return np.sqrt(qx * qx + qy * qy + qz * qz)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    qx = ax + abx * v + acx * w
    qy = ay + aby * v + acy * w
    qz = az + abz * v + acz * w
    return np.sqrt(qx * qx + qy * qy + qz * qz)


@numba.njit(cache=True, nogil=True, inline="always")
def _lens_bend_px(r2, edge2, lens):
    """Twice the bound (pixels) on how far the lens bends a segment of squared length
    ``edge2`` lying within squared radius ``r2`` of the normalised image plane (see
    :func:`_raster`)."""
    k1, k2, k3, p12, focal = lens[0], lens[1], lens[2], lens[3], lens[4]
    r = np.sqrt(r2)
    second = 6.0 * k1 * r + 20.0 * k2 * r * r2 + 42.0 * k3 * r * r2 * r2 + 6.0 * p12
    return 2.0 * focal * edge2 / 8.0 * second


@numba.njit(cache=True, nogil=True, inline="always")
def _distort(x, y, lens):
    """OpenCV's projection of a normalised image point to pixels (``cv2.projectPoints``)."""
    fx, fy, cx, cy = lens[10], lens[11], lens[12], lens[13]
    k1, k2, p1, p2, k3 = lens[14], lens[15], lens[16], lens[17], lens[18]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return fx * xd + cx, fy * yd + cy


@numba.njit(cache=True, nogil=True)
def _clip_to_image(vc, a, b, c, lens, poly):
    """The part of triangle abc in front of the camera (z >= 1e-6, clipped in 3D), as a
    polygon on the normalised image plane, clipped to the image's bounds there,
    ``lens[6:10]`` (x0, x1, y0, y1); Sutherland-Hodgman. Writes the polygon to
    ``poly[0]`` and returns its corner count (0: nothing in view)."""
    near = 1e-6
    n = 0
    for k in range(3):
        p, q = (a, b, c)[k], (b, c, a)[k]
        zp, zq = vc[p, 2], vc[q, 2]
        if zp >= near:
            poly[0, n, 0], poly[0, n, 1] = vc[p, 0] / zp, vc[p, 1] / zp
            n += 1
        if (zp >= near) != (zq >= near):
            t = (near - zp) / (zq - zp)
            x = vc[p, 0] + t * (vc[q, 0] - vc[p, 0])
            y = vc[p, 1] + t * (vc[q, 1] - vc[p, 1])
            poly[0, n, 0], poly[0, n, 1] = x / near, y / near
            n += 1
    if n == 0:
        return 0
    src = 0
    for side in range(4):
        axis = side // 2
        bound = lens[6 + side]
        keep_above = side % 2 == 0  # x >= x0, x <= x1, y >= y0, y <= y1
        dst = 1 - src
        m = 0
        for k in range(n):
            px, py = poly[src, k, 0], poly[src, k, 1]
            qx, qy = poly[src, (k + 1) % n, 0], poly[src, (k + 1) % n, 1]
            pv = (px if axis == 0 else py) - bound
            qv = (qx if axis == 0 else qy) - bound
            if not keep_above:
                pv, qv = -pv, -qv
            if pv >= 0.0:
                poly[dst, m, 0], poly[dst, m, 1] = px, py
                m += 1
            if (pv >= 0.0) != (qv >= 0.0):
                t = pv / (pv - qv)
                poly[dst, m, 0] = px + t * (qx - px)
                poly[dst, m, 1] = py + t * (qy - py)
                m += 1
        n = m
        src = dst
        if n == 0:
            return 0
    if src == 1:
        for k in range(n):
            poly[0, k, 0], poly[0, k, 1] = poly[1, k, 0], poly[1, k, 1]
    return n


@numba.njit(cache=True, nogil=True)
def _raster(vc, uv, front, faces, rays, face_buf, bary_buf, depth_buf, tag, cull, clip,
            margin0, tiles, lens, far):  # fmt: skip
    """The per-face loop over pixels inside ``clip`` (i0, i1, j0, j1). ``tag`` 0 writes
    face ids; a negative tag (an occluder) is tested only at object pixels, only in
    ``tiles`` where the object may lie beyond the face's nearest point (``far``: the
    farthest object depth, to skip a face at once), and writes the tag. The object pass
    (tag 0) raises ``tiles`` to every depth it writes (an upper bound on each 8 x 8
    tile's final object depth). Returns the faces drawn and the bounding box of the
    pixels written.

    Per row, only the span of pixel centres inside the projected face grown by
    a margin (its three edge lines moved outward) is tested; each such pixel's own ray
    then decides exactly. The margin is ``margin0`` plus a bound on how far the lens
    bends the face's edges: the image of a straight segment of length l (normalised
    image plane) under the distortion map D leaves its chord by at most l**2 / 8 times
    the largest second derivative of D on it, which for OpenCV's model within radius r
    is at most 6 k1 r + 20 k2 r**3 + 42 k3 r**5 + 6 (p1 + p2) (absolute values); twice
    that is used. A face with a corner well outside the image (radius ``lens[5]``),
    where the distortion polynomial need not even be monotonic, is tested over all of
    ``clip`` instead: its projection onto the normalised image plane (an exact triangle)
    is clipped to the image's bounds there, and the clipped polygon's projected corners
    bound it."""
    r_valid = lens[5]
    poly = np.empty((2, 10, 2))  # a triangle cut by 5 planes has at most 8 corners
    drawn = 0
    tile = TILE
    bi0, bi1, bj0, bj1 = clip[1] + 1, clip[0] - 1, clip[3] + 1, clip[2] - 1
    line = np.empty((3, 3))  # per edge: A, B, C of A x + B y + C >= 0 inside (grown)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        in_front = front[a] + front[b] + front[c]
        if in_front == 0:
            continue
        e1x, e1y, e1z = vc[b, 0] - vc[a, 0], vc[b, 1] - vc[a, 1], vc[b, 2] - vc[a, 2]
        e2x, e2y, e2z = vc[c, 0] - vc[a, 0], vc[c, 1] - vc[a, 1], vc[c, 2] - vc[a, 2]
        if cull:
            # Outward normal (e1 x e2) against the ray to the face (the camera is at 0).
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            if nx * vc[a, 0] + ny * vc[a, 1] + nz * vc[a, 2] >= 0.0:
                continue
        umin = min(uv[a, 0], uv[b, 0], uv[c, 0])
        umax = max(uv[a, 0], uv[b, 0], uv[c, 0])
        vmin = min(uv[a, 1], uv[b, 1], uv[c, 1])
        vmax = max(uv[a, 1], uv[b, 1], uv[c, 1])
        # Pixel centres at integers. The projected corners bound the face up to the bend
        # of its edges by the lens.
        r2 = 0.0
        edge2 = 0.0
        for k in range(3):
            if in_front < 3:
                break
            p, q = (a, b, c)[k], (b, c, a)[k]
            xp, yp = vc[p, 0] / vc[p, 2], vc[p, 1] / vc[p, 2]
            xq, yq = vc[q, 0] / vc[q, 2], vc[q, 1] / vc[q, 2]
            r2 = max(r2, xp * xp + yp * yp)
            edge2 = max(edge2, (xq - xp) ** 2 + (yq - yp) ** 2)
        # Partly behind the camera (a large occluder), or reaching well out of the image.
        outside = in_front < 3 or np.sqrt(r2) > r_valid
        margin = margin0 + _lens_bend_px(r2, edge2, lens)
        if outside:
            count = _clip_to_image(vc, a, b, c, lens, poly)
            if count == 0:
                continue
            umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
            r2 = 0.0
            edge2 = 0.0
            for k in range(count):
                x, y = poly[0, k, 0], poly[0, k, 1]
                xn, yn = poly[0, (k + 1) % count, 0], poly[0, (k + 1) % count, 1]
                r2 = max(r2, x * x + y * y)
                edge2 = max(edge2, (xn - x) ** 2 + (yn - y) ** 2)
                pu, pv = _distort(x, y, lens)
                umin, umax = min(umin, pu), max(umax, pu)
                vmin, vmax = min(vmin, pv), max(vmax, pv)
            margin = margin0 + _lens_bend_px(r2, edge2, lens)
            i0 = max(int(np.ceil(umin - margin)), clip[0])
            i1 = min(int(np.floor(umax + margin)), clip[1])
            j0 = max(int(np.ceil(vmin - margin)), clip[2])
            j1 = min(int(np.floor(vmax + margin)), clip[3])
        else:
            i0 = max(int(np.ceil(umin - margin)), clip[0])
            i1 = min(int(np.floor(umax + margin)), clip[1])
            j0 = max(int(np.ceil(vmin - margin)), clip[2])
            j1 = min(int(np.floor(vmax + margin)), clip[3])
        if i0 > i1 or j0 > j1:
            continue
        drawn += 1
        area = (uv[b, 0] - uv[a, 0]) * (uv[c, 1] - uv[a, 1]) - (uv[c, 0] - uv[a, 0]) * (
            uv[b, 1] - uv[a, 1]
        )
        spans = abs(area) > 1e-9 and not outside
        if spans:
            sign = -1.0 if area > 0.0 else 1.0
            for k in range(3):
                p, q = (a, b, c)[k], (b, c, a)[k]
                ex, ey = uv[q, 0] - uv[p, 0], uv[q, 1] - uv[p, 1]
                # E(x, y) = (x - xp) ey - (y - yp) ex is -area inside: sign it positive.
                line[k, 0] = sign * ey
                line[k, 1] = -sign * ex
                grow = margin * np.sqrt(ex * ex + ey * ey)
                line[k, 2] = sign * (uv[p, 1] * ex - uv[p, 0] * ey) + grow
        dmin = 0.0
        if tag != 0:
            dmin = _origin_to_triangle(vc[a, 0], vc[a, 1], vc[a, 2], vc[b, 0], vc[b, 1],
                                       vc[b, 2], vc[c, 0], vc[c, 1], vc[c, 2])  # fmt: skip
            if dmin >= far:
                continue  # behind the farthest object pixel: hides nothing
        # Per pixel ray d: the scalar triple products d.(b x c), d.(c x a), d.(a x b)
        # (camera at the origin) are the barycentrics times n.d; inside where all three
        # have the sign of det = a.(b x c), at distance det / (n.d) along d.
        ax, ay, az = vc[a, 0], vc[a, 1], vc[a, 2]
        bx, by, bz = vc[b, 0], vc[b, 1], vc[b, 2]
        cx, cy, cz = vc[c, 0], vc[c, 1], vc[c, 2]
        nax, nay, naz = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
        nbx, nby, nbz = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax
        ncx, ncy, ncz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        det = ax * nax + ay * nay + az * naz
        if det == 0.0:
            continue  # the face's plane passes through the camera: seen edge on
        if det < 0.0:  # seen from behind (occluders are not culled): flip the signs
            det = -det
            nax, nay, naz, nbx, nby, nbz = -nax, -nay, -naz, -nbx, -nby, -nbz
            ncx, ncy, ncz = -ncx, -ncy, -ncz
        for j in range(j0, j1 + 1):
            lo, hi = float(i0), float(i1)
            if spans:
                for k in range(3):
                    rest = line[k, 1] * j + line[k, 2]
                    if line[k, 0] > 1e-12:
                        lo = max(lo, -rest / line[k, 0])
                    elif line[k, 0] < -1e-12:
                        hi = min(hi, -rest / line[k, 0])
                    elif rest < 0.0:
                        hi = lo - 1.0
            s0, s1 = int(np.ceil(lo)), int(np.floor(hi))
            i = s0
            while i <= s1:
                if tag != 0:
                    # Skip a whole tile the face cannot be in front of anywhere.
                    if tiles[j // tile, i // tile] <= dmin:
                        i = (i // tile + 1) * tile
                        continue
                    if face_buf[j, i] < 0:
                        i += 1
                        continue
                dx, dy, dz = rays[j, i, 0], rays[j, i, 1], rays[j, i, 2]
                i += 1
                wa = dx * nax + dy * nay + dz * naz
                wb = dx * nbx + dy * nby + dz * nbz
                wc = dx * ncx + dy * ncy + dz * ncz
                total = wa + wb + wc
                if total <= 0.0:
                    continue
                slack = -1e-7 * total  # shared edges: both faces may claim a pixel centre
                if wa < slack or wb < slack or wc < slack:
                    continue
                t = det / total
                inv = 1.0 / total
                u, v = wb * inv, wc * inv
                col = i - 1
                if t <= 0.0 or t >= depth_buf[j, col]:
                    continue
                depth_buf[j, col] = t
                if tag == 0:
                    if t > tiles[j // tile, col // tile]:
                        tiles[j // tile, col // tile] = t
                    face_buf[j, col] = f
                    bary_buf[j, col, 0] = 1.0 - u - v
                    bary_buf[j, col, 1] = u
                    bary_buf[j, col, 2] = v
                    bi0, bi1 = min(bi0, col), max(bi1, col)
                    bj0, bj1 = min(bj0, j), max(bj1, j)
                else:
                    face_buf[j, col] = tag
    return drawn, np.array([bi0, bi1, bj0, bj1], np.int64)
