"""Visual hull: the largest shape whose outline in every photo stays inside the photo's
silhouette (Laurentini 1994), carved on a multi-resolution voxel grid.

Carving a fine grid voxel by voxel costs a projection per voxel and view, and nearly all
voxels lie far inside or far outside. The grid is carved coarse to fine instead (an
octree's levels without its pointers): a cell whose whole footprint in some photo lies
outside that photo's silhouette is carved, one whose footprint lies inside in every
photo that sees it is kept whole, and only the cells in between, on the hull's
boundary, are split in eight and tested again. At the finest level each voxel's centre
is tested, and the voxels near the boundary keep a signed distance (the silhouettes'
signed distance in pixels, scaled to metres at the voxel's depth, the largest over the
views), so that marching cubes puts the surface between voxel centres rather than on
their faces.

Frames: ``world``; ``world_from_cam`` maps camera to world. Pixel centres sit at integer
coordinates (DESIGN.md section 5).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from rigs import CameraIntrinsics

from ._errors import ReconstructError

__all__ = ["Hull", "carve_visual_hull", "silhouette_distances", "tidy_field"]

# The footprint of a cell in a photo is bounded by a circle of the cell's projected
# half-diagonal; lens distortion and the bilinear distances' error stretch it by less
# than this factor and margin (pixels), so a cell is never carved or kept whole wrongly.
_FOOTPRINT_FACTOR = 1.25
_FOOTPRINT_MARGIN_PX = 1.0
# The Gaussian that takes a carved surface's voxel-sized handles (tidy_field): 0.7 and 1
# voxel left the same few on templeRing.
_SMOOTH_VOXELS = 0.7


@dataclass(frozen=True)
class Hull:
    """A visual hull on a regular grid, world frame.

    Attributes
    ----------
    origin : (3,) float64, metres
        Centre of voxel (0, 0, 0).
    voxel_m : float
        Edge of the finest voxels.
    shape : (3,) int64
        Size of the finest grid.
    occupied_bits : (ceil(prod(shape) / 8),) uint8
        The kept voxels, ``np.packbits`` of the C-ordered (X, Y, Z) bool grid.
    band_ijk : (k, 3) int32
        The voxels near the hull's boundary (those tested at the finest level).
    band_sdf : (k,) float32, metres
        Their signed distance to the hull, approximately: negative inside. The largest
        over the views of the silhouette's signed distance at the voxel's projection,
        scaled from pixels to metres at its depth.
    """

    origin: np.ndarray
    voxel_m: float
    shape: np.ndarray
    occupied_bits: np.ndarray
    band_ijk: np.ndarray
    band_sdf: np.ndarray

    @property
    def occupancy(self) -> np.ndarray:
        """(X, Y, Z) bool: the kept voxels."""
        n = int(np.prod(self.shape))
        return np.unpackbits(self.occupied_bits, count=n).astype(bool).reshape(tuple(self.shape))

    @property
    def num_occupied(self) -> int:
        return int(np.unpackbits(self.occupied_bits).sum())

    def contains(self, points_world: np.ndarray) -> np.ndarray:
        """Whether the points (n, 3) lie in a kept voxel, (n,) bool (False off the grid)."""
        ijk = np.rint((np.asarray(points_world, np.float64) - self.origin) / self.voxel_m)
        ijk = ijk.astype(np.int64)
        on = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        out = np.zeros(len(ijk), bool)
        out[on] = self.occupancy[tuple(ijk[on].T)]
        return out

    def field(self) -> np.ndarray:
        """(X, Y, Z) float32 signed distances, metres: the band's values, and two voxels
        inside (negative) or outside elsewhere."""
        far = np.float32(2.0 * self.voxel_m)
        out = np.where(self.occupancy, -far, far).astype(np.float32)
        out[tuple(self.band_ijk.T)] = np.clip(self.band_sdf, -far, far)
        return out

    def mesh(self, *, tidy: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The hull's surface by marching cubes of :meth:`field`, outward facing.

        Parameters
        ----------
        tidy : bool
            Keep the largest piece, without cavities, voxel-thin tunnels or bridges, and
            smooth the field by a voxel (:func:`tidy_field`) first. Off: the carving's
            own surface.

        Returns
        -------
        vertices : (v, 3) float64, metres, world frame
        faces : (f, 3) int64

        Raises
        ------
        ReconstructError
            When nothing was kept.
        """
        from skimage.measure import marching_cubes

        if self.num_occupied == 0:
            raise ReconstructError("visual hull: every voxel was carved (no surface)")
        field, corner = self.field(), np.zeros(3)
        if tidy:
            field, corner = tidy_field(self.occupancy, field, self.voxel_m)
        # Padded with empty space so that the surface closes where the hull meets the box.
        sdf = np.pad(field, 1, constant_values=np.float32(2.0 * self.voxel_m))
        verts, faces, _, _ = marching_cubes(sdf, level=0.0)
        vertices = self.origin + (verts.astype(np.float64) - 1.0 + corner) * self.voxel_m
        faces = faces.astype(np.int64)
        # skimage winds faces towards the field's increase for this orientation only on
        # some versions: orient by the field's gradient (outwards, where it grows).
        tri = vertices[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        grad = np.stack(np.gradient(sdf), axis=-1)
        idx = np.clip(np.rint(verts[faces[:, 0]]).astype(int), 0, np.array(sdf.shape) - 1)
        g = grad[idx[:, 0], idx[:, 1], idx[:, 2]]
        if np.sum(np.einsum("ij,ij->i", normal, g) > 0) < len(faces) / 2:
            faces = faces[:, ::-1].copy()
        return vertices, faces


def tidy_field(
    occupied: np.ndarray, field: np.ndarray, voxel_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """A hull's signed field cut to its largest piece and made a surface of few handles.

    Carving real photos leaves a surface that no base mesh can be decimated from:
    templeRing's had 1,800 floating pieces and a genus of 2,400 (voxel-sized tunnels
    where neighbouring views' ragged outlines cross). Here the largest 6-connected piece
    is kept, its cavities filled, a closing by one voxel fills the narrowest tunnels, and
    a Gaussian of 0.7 voxel smooths what is left. On templeRing, with the silhouettes'
    own tidying (``reconstruct._photo_mesh.silhouettes``), the genus falls from 2,400 to
    13 (its columns' gaps) and the floating pieces to a few tiny ones (dropped with the
    rest by the mesh's cleaning). An opening as well took no more handles and cut
    single-voxel bumps; the closing only adds, so the hull stays conservative but for
    the smoothing, which rounds the carving's ridges (on a 40 mm sphere at 2 mm voxels
    its median radius falls by 0.1 mm, the ridges' peak by 0.9 mm).

    Parameters
    ----------
    occupied : (X, Y, Z) bool
    field : (X, Y, Z) float32, metres, negative inside (:meth:`Hull.field`)
    voxel_m : float

    Returns
    -------
    field : (X', Y', Z') float32, the tidied field over the piece's box
    corner : (3,) int64, the box's first voxel in the input grid
    """
    from scipy import ndimage

    piece = largest_piece(occupied)
    box = ndimage.find_objects(piece.astype(np.uint8))[0]
    corner = np.array([b.start for b in box]) - 3
    pad = [(3, 3)] * 3  # room for the closing and the smoothing
    piece = np.pad(piece[box], pad)
    far = np.float32(2.0 * voxel_m)
    field = np.pad(field[box], pad, constant_values=far)
    cross = ndimage.generate_binary_structure(3, 1)
    piece = ndimage.binary_fill_holes(largest_piece(ndimage.binary_closing(piece, cross)))
    return smoothed_solid(piece, field, 1e-3 * voxel_m), corner


def largest_piece(mask: np.ndarray) -> np.ndarray:
    """The largest 6-connected piece of ``mask`` (X, Y, Z) bool, as a bool grid."""
    from scipy import ndimage

    label, _ = ndimage.label(mask)
    sizes = np.bincount(label.ravel())
    sizes[0] = 0
    return label == np.argmax(sizes)


def smoothed_solid(piece: np.ndarray, field: np.ndarray, eps: float) -> np.ndarray:
    """``field`` (metres, negative inside) made negative on ``piece`` and positive off
    it (by at least ``eps``), then smoothed by a Gaussian of 0.7 voxel, float32."""
    from scipy import ndimage

    eps = np.float32(eps)
    signed = np.where(piece, np.minimum(field, -eps), np.maximum(field, eps))
    return ndimage.gaussian_filter(signed, _SMOOTH_VOXELS).astype(np.float32)


def silhouette_distances(mask: np.ndarray) -> np.ndarray:
    """Signed distance (pixels) to a silhouette's outline, (h, w) float32.

    Negative on the silhouette, positive off it; the outline lies half-way between a
    foreground and a background pixel centre.
    """
    import cv2

    fg = np.asarray(mask, bool).astype(np.uint8)
    if not fg.any():
        return np.full(fg.shape, np.float32(1e6))
    if fg.all():
        return np.full(fg.shape, np.float32(-1e6))
    outside = cv2.distanceTransform(1 - fg, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    inside = cv2.distanceTransform(fg, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(fg > 0, 0.5 - inside, outside - 0.5).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _look_kernel(centres, radius, cam_from_world, k, dist, distances, tolerance_px, finest):
    """Classify cells of half-diagonal ``radius`` (metres) centred at ``centres`` (n, 3)
    against one view.

    Returns ``outside`` (n,) bool: the whole cell projects into the image, off the
    silhouette; ``inside`` (n,) bool: the cell's part in the image (if any) lies on the
    silhouette, or the cell lies wholly off the image or behind the camera (this view
    does not carve it); ``signed_m`` (n,) float64: at the finest level, the silhouette's
    signed distance at the centre's projection in metres at its depth (``-inf`` where
    the centre is not seen); ``seen_all``, ``seen_any``: the whole cell, or some part of
    it, projects into the image.
    """
    n = centres.shape[0]
    h, w = distances.shape
    fx, fy, cx, cy = k
    k1, k2, p1, p2, k3 = dist
    f = max(fx, fy)
    outside = np.zeros(n, np.bool_)
    inside = np.zeros(n, np.bool_)
    seen_all = np.zeros(n, np.bool_)
    seen_any = np.zeros(n, np.bool_)
    signed_m = np.full(n, -np.inf)
    for i in range(n):
        x = centres[i, 0]
        y = centres[i, 1]
        z0 = centres[i, 2]
        m = cam_from_world
        cx0 = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z0 + m[0, 3]
        cy0 = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z0 + m[1, 3]
        z = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z0 + m[2, 3]
        if z <= radius:
            # Behind the camera, or straddling its plane: not carved by this view.
            inside[i] = z < -radius
            continue
        xn = cx0 / z
        yn = cy0 / z
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        u = fx * xd + cx
        v = fy * yd + cy
        if radius > 0:
            r_px = _FOOTPRINT_FACTOR * f * radius / (z - radius) + _FOOTPRINT_MARGIN_PX
        else:
            r_px = 0.0
        into = min(min(u + 0.5, w - 0.5 - u), min(v + 0.5, h - 0.5 - v))
        if into <= -r_px and radius > 0:
            inside[i] = True
            continue
        seen_any[i] = True
        if into < r_px or into < 0:
            continue
        seen_all[i] = True
        uc = min(max(u, 0.0), w - 1.0)
        vc = min(max(v, 0.0), h - 1.0)
        u0 = min(int(uc), w - 2)
        v0 = min(int(vc), h - 2)
        a = uc - u0
        b = vc - v0
        sd = (
            (distances[v0, u0] * (1 - a) + distances[v0, u0 + 1] * a) * (1 - b)
            + (distances[v0 + 1, u0] * (1 - a) + distances[v0 + 1, u0 + 1] * a) * b
        ) - tolerance_px
        if sd > r_px:
            outside[i] = True
        elif sd + r_px <= 0:
            inside[i] = True
        if finest:
            signed_m[i] = sd * z / f
    return outside, inside, seen_all, seen_any, signed_m


@dataclass(frozen=True)
class _View:
    """One photo prepared for carving."""

    distances: np.ndarray  # (h, w) float32, pixels
    intrinsics: CameraIntrinsics
    cam_from_world: np.ndarray  # (4, 4)

    def look(self, centres: np.ndarray, radius_m: float, tolerance_px: float):
        """:func:`_look_kernel` for this view."""
        intr = self.intrinsics
        return _look_kernel(
            np.ascontiguousarray(centres, np.float64),
            float(radius_m),
            np.ascontiguousarray(self.cam_from_world, np.float64),
            np.array([intr.fx, intr.fy, intr.cx, intr.cy], np.float64),
            np.array(intr.dist, np.float64),
            self.distances,
            float(tolerance_px),
            radius_m == 0,
        )


def _level_cells(shape_fine: np.ndarray, step: int) -> np.ndarray:
    """All cells (n, 3) int64 of the level whose cells span ``step`` fine voxels."""
    size = -(-shape_fine // step)
    return np.argwhere(np.ones(tuple(size), bool)).astype(np.int64)


def _children(cells: np.ndarray, shape_level: np.ndarray) -> np.ndarray:
    """The eight children (8n, 3) of ``cells`` on the next level, inside ``shape_level``."""
    offsets = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)
    out = (2 * cells[:, None, :] + offsets[None]).reshape(-1, 3)
    return out[np.all(out < shape_level, axis=1)]


def _check_inputs(masks, intrinsics, world_from_cam, bounds_world, voxel_m, levels):
    world_from_cam = np.asarray(world_from_cam, np.float64)
    bounds = np.asarray(bounds_world, np.float64)
    n = len(masks)
    if n == 0:
        raise ReconstructError("visual hull: no silhouettes given")
    if len(intrinsics) != n or world_from_cam.shape != (n, 4, 4):
        raise ReconstructError(
            f"visual hull: expected {n} intrinsics and world_from_cam of shape ({n}, 4, 4), "
            f"found {len(intrinsics)} and {world_from_cam.shape}"
        )
    for k, (mask, intr) in enumerate(zip(masks, intrinsics, strict=True)):
        if np.shape(mask) != (intr.height, intr.width):
            raise ReconstructError(
                f"visual hull: silhouette {k} is {np.shape(mask)}, its camera "
                f"{intr.height} x {intr.width}"
            )
    if bounds.shape != (2, 3) or not np.all(bounds[1] > bounds[0]):
        raise ReconstructError(f"visual hull: bounds_world must be (2, 3) lo < hi, found {bounds}")
    if not (voxel_m > 0) or int(levels) < 1:
        raise ReconstructError(
            f"visual hull: voxel_m must be > 0 and levels >= 1, found {voxel_m}, {levels}"
        )
    return world_from_cam, bounds


def carve_visual_hull(
    masks: Sequence[np.ndarray],
    intrinsics: Sequence[CameraIntrinsics],
    world_from_cam: np.ndarray,
    bounds_world: np.ndarray,
    *,
    voxel_m: float,
    levels: int = 3,
    tolerance_px: float = 0.0,
    min_views: int = 0,
    max_misses: int = 0,
    progress: Callable[[int, int, str], None] | None = None,
) -> Hull:
    """Carve the visual hull of silhouettes inside a box, coarse to fine.

    A voxel is kept when its centre projects inside every silhouette that sees it
    (within ``tolerance_px``); a view where it projects off the image, or behind the
    camera, does not carve it.

    Parameters
    ----------
    masks : sequence of (h, w) bool
        True on the object; pixel centres at integers.
    intrinsics : sequence of CameraIntrinsics
        One per mask (distortion honoured).
    world_from_cam : (n, 4, 4) float64
    bounds_world : (2, 3) float64, metres
        Low and high corners of the box to carve.
    voxel_m : float
        Edge of the finest voxels, metres.
    levels : int
        Refinement levels: the coarsest cells span ``2 ** (levels - 1)`` finest voxels.
    tolerance_px : float
        A voxel projecting this close outside a silhouette is kept (pose errors).
    min_views : int
        A voxel whose centre projects into fewer photos than this is carved too (what
        no camera frames is otherwise kept; a box larger than the photos' fields of
        view needs it).
    max_misses : int
        A voxel is carved only when more than this many views see it off their
        silhouette: a real photo's shadow darker than the backdrop level carves what it
        covers out of the strict hull (0), here it takes ``max_misses + 1`` photos.
    progress : callable(done, total, message), optional

    Returns
    -------
    Hull

    Raises
    ------
    ReconstructError
        On inconsistent inputs (naming the silhouette), or when the grid would be too big.
    """
    world_from_cam, bounds = _check_inputs(
        masks, intrinsics, world_from_cam, bounds_world, voxel_m, levels
    )
    levels = int(levels)
    if int(max_misses) != max_misses or not 0 <= max_misses < len(masks):
        raise ReconstructError(
            f"visual hull: max_misses must be an integer from 0 to {len(masks) - 1} (one "
            f"less than the views), found {max_misses}"
        )
    max_misses = int(max_misses)
    shape = np.maximum(np.ceil((bounds[1] - bounds[0]) / voxel_m).astype(np.int64), 1)
    if float(np.prod(shape.astype(float))) > 2e9:
        raise ReconstructError(
            f"visual hull: {np.prod(shape.astype(float)):.3g} voxels of "
            f"{1000 * voxel_m:.3g} mm in the box; use a larger voxel"
        )
    origin = bounds[0] + 0.5 * voxel_m
    views = [
        _View(silhouette_distances(m), intr, np.linalg.inv(T))
        for m, intr, T in zip(masks, intrinsics, world_from_cam, strict=True)
    ]
    occupied = np.zeros(tuple(shape), bool)
    cells = None
    band = np.zeros((0, 3), np.int64)
    for level in range(levels):
        step = 2 ** (levels - 1 - level)
        shape_level = -(-shape // step)
        cells = _level_cells(shape, step) if cells is None else _children(cells, shape_level)
        finest = step == 1
        if finest:
            cells = _dilate_cells(cells, shape)
        centres = origin + (cells * step + 0.5 * (step - 1)) * voxel_m
        radius = 0.0 if finest else 0.5 * np.sqrt(3.0) * step * voxel_m
        outside_count = np.zeros(len(cells), np.int64)
        not_inside = np.zeros(len(cells), np.int64)
        # The views' largest signed distances, descending: the (max_misses + 1)-th is
        # the one that carves.
        largest = np.full((max_misses + 1, len(cells)), -np.inf)
        count_all = np.zeros(len(cells), np.int64)
        count_any = np.zeros(len(cells), np.int64)
        for view in views:
            outside, inside, seen_all, seen_any, s = view.look(centres, radius, tolerance_px)
            outside_count += outside
            not_inside += ~inside
            count_all += seen_all
            count_any += seen_any
            if finest:
                for row in largest:
                    row[:], s = np.maximum(row, s), np.minimum(row, s)
        carved = outside_count > max_misses
        whole = not_inside <= max_misses
        signed = largest[max_misses]
        if min_views > 0:
            # Seen by too few photos however the cell's parts fall: carved; perhaps too
            # few for some part: not kept whole.
            carved |= count_any < min_views
            whole &= count_all >= min_views
        if finest:
            keep = ~carved
            occupied[tuple(cells[keep].T)] = True
            signed = np.where(np.isfinite(signed), signed, -2.0 * voxel_m)
            # A voxel carved by the centre test but whose seen distances round to <= 0.
            signed = np.where(keep, np.minimum(signed, 0.0), np.maximum(signed, 1e-9))
            band = cells
            band_sdf = signed.astype(np.float32)
        else:
            _fill_cells(occupied, cells[whole & ~carved], step)
            cells = cells[~carved & ~whole]
        if progress is not None:
            progress(level + 1, levels, f"hull level {level + 1}: {len(cells)} boundary cells")
    return Hull(
        origin=origin,
        voxel_m=float(voxel_m),
        shape=shape,
        occupied_bits=np.packbits(occupied.ravel()),
        band_ijk=band.astype(np.int32),
        band_sdf=band_sdf,
    )


def _fill_cells(occupied: np.ndarray, cells: np.ndarray, step: int) -> None:
    """Mark the fine voxels of the level cells (n, 3) spanning ``step`` voxels each."""
    if len(cells) == 0:
        return
    lo = cells.min(axis=0)
    hi = cells.max(axis=0) + 1
    block = np.zeros(tuple(hi - lo), bool)
    block[tuple((cells - lo).T)] = True
    fine = block.repeat(step, 0).repeat(step, 1).repeat(step, 2)
    a = lo * step
    b = np.minimum(a + np.array(fine.shape), occupied.shape)
    e = b - a
    occupied[a[0] : b[0], a[1] : b[1], a[2] : b[2]] |= fine[: e[0], : e[1], : e[2]]


def _dilate_cells(cells: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """``cells`` (n, 3) and their six face neighbours inside ``shape``, each once.

    Marching cubes interpolates between neighbouring voxel centres: the band's
    neighbours get their own distances too, so that no cube straddles a tested voxel
    and one filled with the coarse levels' constant.
    """
    from scipy.ndimage import binary_dilation, generate_binary_structure

    if len(cells) == 0:
        return cells
    start = np.maximum(cells.min(axis=0) - 1, 0)
    stop = np.minimum(cells.max(axis=0) + 2, shape)
    grid = np.zeros(tuple(stop - start), bool)
    grid[tuple((cells - start).T)] = True
    grid = binary_dilation(grid, structure=generate_binary_structure(3, 1))
    return np.argwhere(grid).astype(np.int64) + start
