"""The estimate's report on photos it did not use: which photos are held out, and how
the stored light field rendered at their poses compares with them.

The scores (:func:`score_heldout`) know nothing of the session folder: they take the
renderer, the held-out views and two functions that give a photo's and, on simulated
sessions, the exact radiance's 8-bit image. Two measures per view (Wood et al. 2000
report only the first):

- PSNR over the render's interior object pixels (the object the mesh has);
- coverage and PSNR over the union of the photo's object and the render's
  (:class:`_OutlineScore`): a part of the object the mesh lacks counts as error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from reconstruct import heldout_positions
from rigs import CameraIntrinsics

from ._lumisphere import EstimateError
from ._views import psnr_db, to_srgb8

__all__ = ["HeldoutScore", "heldout_photos", "interior_mask", "score_heldout"]


def heldout_photos(
    cameras, shot_indices, surface_points, holdout, heldout_shots, exclude_within_deg, path
) -> tuple[np.ndarray, np.ndarray]:
    """Which photos are held out, and which are left out of the estimate for being
    within ``exclude_within_deg`` of a held-out one (seen from the object's centre).

    Returns
    -------
    held, excluded : (num_photos,) bool each, disjoint
    """
    num = len(cameras)
    if heldout_shots:
        index = {int(s): k for k, s in enumerate(shot_indices)}
        missing = [s for s in heldout_shots if s not in index]
        if missing:
            raise EstimateError(
                f"heldout_shots: shots {missing} are not usable photos of {path} "
                f"(usable shots: {min(index)}..{max(index)}, {len(index)} in all)"
            )
        held = np.zeros(num, bool)
        held[[index[s] for s in heldout_shots]] = True
    else:
        held = heldout_positions(num, holdout)
    excluded = np.zeros(num, bool)
    if exclude_within_deg > 0:
        centre = 0.5 * (surface_points.min(axis=0) + surface_points.max(axis=0))
        dirs = np.stack([w[:3, 3] for _, w in cameras]) - centre
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        cos_limit = np.cos(np.radians(exclude_within_deg))
        excluded = np.any(dirs @ dirs[held].T > cos_limit, axis=1) & ~held
    return held, excluded


MIN_BACKGROUND = 0.05


def _photo_object(photo8: np.ndarray, view, footprint=None, backdrop=None) -> np.ndarray | None:
    """The object's pixels in a photo (h, w) bool: brighter than the backdrop (the
    simulated rigs' black; or ``backdrop(photo8)``, a real one's silhouette), less the
    platform where the rendered occluders put it, except where they put it under the
    object's base (``footprint``): a part of the object the mesh lacks shows the platform
    there, which no camera above the platform can see. None when the photo has too
    little backdrop to tell (a lit background)."""
    lit = photo8.max(axis=2) > 0 if backdrop is None else backdrop(photo8)
    if np.mean(~lit) < MIN_BACKGROUND:
        return None
    if view.occluder_mask is not None:
        platform = view.occluder_mask.copy()
        if footprint is not None and view.occluder_points is not None:
            platform[platform] = ~footprint.under(view.occluder_points)
        lit &= ~platform
    return lit


class _Footprint:
    """Where the object stands over the platform: the platform points inside the mesh's
    solid, by the parity of a vertical ray's crossings of the mesh.

    A ray up from a platform point (lifted by ``lift`` of the object's size) crosses the
    mesh an odd number of times when the point lies under the object: under a base the
    mesh lacks, it crosses only the top. Under an overhang (a torus's outer rim) it
    crosses twice and through an opening (the torus's hole) never: that platform is in
    sight of the cameras and stays platform. (A convex hull of the object's lowest
    part, used before, took the torus's hole for object: 82 % coverage on the true
    geometry of the simulated turntable.)

    Parameters
    ----------
    vertices : (n, 3) the object's mesh, world frame
    faces : (m, 3) int
    platform : ((v, 3), (f, 3)) the platform occluder (its top is a plane)
    """

    def __init__(self, vertices, faces, platform, lift: float = 0.005):
        import open3d as o3d  # as the view renderer: its ray casting

        self._tensor = o3d.core.Tensor
        points = np.asarray(platform[0], np.float64)
        origin = points.mean(axis=0)
        normal = np.linalg.svd(points - origin, full_matrices=False)[2][2]
        v = np.asarray(vertices, np.float64)
        if np.median((v - origin) @ normal) < 0:
            normal = -normal
        self.up = normal
        self.lift = lift * float(np.linalg.norm(np.ptp(v, axis=0)))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(v.astype(np.float32)),
            o3d.core.Tensor(np.asarray(faces).astype(np.uint32)),
        )

    def under(self, points: np.ndarray) -> np.ndarray:
        """(k,) bool: platform points (k, 3) under the object."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros(0, bool)
        rays = np.hstack([points + self.lift * self.up, np.broadcast_to(self.up, points.shape)])
        counts = self.scene.count_intersections(self._tensor(rays.astype(np.float32)))
        return counts.numpy() % 2 == 1


class _OutlineScore:
    """Coverage (the reference object pixels the render draws) and PSNR against the photo
    over the union of the reference and rendered object, both eroded by one pixel (a
    pixel at the outline mixes object and backdrop); per view and pooled, for each kind
    of reference ("photo": from the backdrop; "truth": the simulator's outline)."""

    NAMES = {"photo": ("coverage_pct", "psnr_union_db"),
             "truth": ("coverage_true_outline_pct", "psnr_union_true_outline_db")}  # fmt: skip

    def __init__(self):
        self.sums = {k: [0, 0, 0.0, 0] for k in self.NAMES}  # covered, reference, sq, union

    def add(self, kind, view, rendered8, photo8, reference) -> dict:
        if reference is None:
            return {}
        drawn = view.object_mask
        union = interior_mask(drawn | reference)
        covered, total = int(np.sum(drawn & reference)), int(reference.sum())
        d = rendered8[union].astype(np.float64) - photo8[union].astype(np.float64)
        sq, n = float(np.sum(d**2)) / 3.0, int(union.sum())
        acc = self.sums[kind]
        for i, value in enumerate((covered, total, sq, n)):
            acc[i] += value
        return self._figures(kind, covered, total, sq, n)

    def _figures(self, kind, covered, total, sq, n) -> dict:
        cov, psnr = self.NAMES[kind]
        return {
            cov: round(100.0 * covered / total, 2) if total else None,
            psnr: round(float(10 * np.log10(255.0**2 / max(sq / n, 1e-12))), 3) if n else None,
        }

    def pooled(self) -> dict:
        out = {}
        for kind, acc in self.sums.items():
            if acc[1] or acc[3]:
                out.update(self._figures(kind, *acc))
        return out


def _psnr_linear(mse: float) -> float:
    """PSNR (dB) of a linear mean squared error, peak 1.0 (the locked exposure's white)."""
    return float(10.0 * np.log10(1.0 / max(mse, 1e-12)))


def interior_mask(mask: np.ndarray) -> np.ndarray:
    """Object pixels whose 8 neighbours are object pixels too: silhouette pixels of a
    photo mix object and background, a pixel-centre render cannot match them."""
    return ndimage.binary_erosion(mask, structure=np.ones((3, 3), bool), border_value=1)


@dataclass(frozen=True)
class HeldoutScore:
    """The held-out report: ``views`` one dict per rendered photo (shot, image, pixels,
    PSNR and RMS over the render's interior, the outline scores), ``pooled`` the same
    figures over all of them (None where no pixel counted)."""

    views: list
    pooled: dict


def noise_sigma8(photo: np.ndarray, mask: np.ndarray) -> float | None:
    """The photo's own noise, standard deviation in 8-bit levels, inside ``mask``.

    Immerkaer's estimator ("Fast noise variance estimation", 1996): the image filtered
    with the difference of two Laplacians, which cancels every ramp and most smooth
    shading, then ``sigma = sqrt(pi / 2) * mean(|filtered|) / 6``. Texture the filter
    does not cancel counts as noise, so on a textured object this is an upper bound
    (2.8 levels on the simulated gold paint at 160 x 120, whose noise is 1 level): the
    ceiling it implies for the PSNR is then low, never flattering.

    Parameters
    ----------
    photo : (h, w, 3) uint8
    mask : (h, w) bool
        Where to measure (the object's interior, off its outline).

    Returns
    -------
    float or None
        None when fewer than 100 pixels are left after keeping off the mask's edge.
    """
    import cv2

    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    inner[[0, -1], :] = inner[:, [0, -1]] = False
    if inner.sum() < 100:
        return None
    grey = photo.astype(np.float32).mean(axis=2)
    response = np.abs(cv2.filter2D(grey, -1, kernel, borderType=cv2.BORDER_REFLECT))
    # The three channels' noise is independent: the mean's sigma is sigma / sqrt(3).
    return float(np.sqrt(np.pi / 2.0) * response[inner].mean() / 6.0 * np.sqrt(3.0))


def score_heldout(
    render: Callable,
    views: Sequence[tuple[int, str, CameraIntrinsics, np.ndarray]],
    photo8: Callable[[str, CameraIntrinsics], np.ndarray],
    truth: Callable[[int, CameraIntrinsics], tuple[np.ndarray, np.ndarray]] | None = None,
    footprint: _Footprint | None = None,
    *,
    truth_linear: Callable[[int, CameraIntrinsics], np.ndarray] | None = None,
    backdrop: Callable[[np.ndarray], np.ndarray] | None = None,
) -> HeldoutScore:
    """Score the light field at held-out poses.

    Parameters
    ----------
    render : callable(intrinsics, world_from_cam) -> view
        The stored field rendered (``ViewRenderer.render`` bound to the field): a view
        with ``linear`` (h, w, 3) radiance, ``object_mask`` and the occluders' masks.
    views : sequence of (shot, image, intrinsics, world_from_cam)
    photo8 : callable(image, intrinsics) -> (h, w, 3) uint8 sRGB
    truth : callable(shot, intrinsics) -> (uint8 image, object mask), optional
        The exact radiance (simulated sessions).
    footprint : _Footprint, optional
        Where the object stands on the platform (the photo's object mask keeps it).
    truth_linear : callable(shot, intrinsics) -> (h, w, 3) float, optional
        The exact linear radiance, unclipped (1.0 the locked exposure's white): the
        render's linear values are scored against it over the same pixels as
        ``psnr_truth_db`` (``psnr_truth_linear_db``, peak 1.0), so that a highlight
        brighter than white counts, which no 8-bit reference can show.
    backdrop : callable((h, w, 3) uint8) -> (h, w) bool, optional
        The object's pixels in a held-out photo: the reference of the coverage and union
        scores (default: every pixel not black, the simulated rigs' backdrop).
    """
    per_view, sq_photo, sq_truth, num_px, num_px_truth = [], 0.0, 0.0, 0, 0
    sq_linear = 0.0
    outline = _OutlineScore()
    for shot, image, intrinsics, world_from_cam in views:
        view = render(intrinsics, world_from_cam)
        photo = photo8(image, intrinsics)
        rendered8 = to_srgb8(view.linear)
        mask = interior_mask(view.object_mask)
        psnr, rms8 = psnr_db(rendered8, photo, mask)
        entry = {"shot": shot, "image": image, "pixels": int(mask.sum()),
                 "psnr_db": round(psnr, 3), "rms": round(rms8, 3)}  # fmt: skip
        sigma = noise_sigma8(photo, mask)
        if sigma is not None:
            entry["noise_sigma8"] = round(sigma, 3)
        sq_photo += rms8**2 * mask.sum()
        entry.update(
            outline.add(
                "photo",
                view,
                rendered8,
                photo,
                _photo_object(photo, view, footprint, backdrop),
            )  # fmt: skip
        )
        if truth is not None:
            truth8, truth_mask = truth(shot, intrinsics)
            entry.update(outline.add("truth", view, rendered8, photo, truth_mask))
            both = mask & truth_mask
            psnr_t, _ = psnr_db(rendered8, truth8, both)
            entry["psnr_truth_db"] = round(psnr_t, 3)
            d = rendered8[both].astype(np.float64) - truth8[both].astype(np.float64)
            sq_truth += float(np.sum(d**2)) / 3.0
            num_px_truth += int(both.sum())
            if truth_linear is not None:
                e = view.linear[both].astype(np.float64) - truth_linear(shot, intrinsics)[both]
                entry["psnr_truth_linear_db"] = round(_psnr_linear(np.mean(e**2)), 3)
                sq_linear += float(np.sum(e**2)) / 3.0
        num_px += int(mask.sum())
        per_view.append(entry)

    def psnr_of(mse):
        return None if not num_px else round(10 * np.log10(255.0**2 / max(mse, 1e-12)), 3)

    sigmas = [e["noise_sigma8"] for e in per_view if "noise_sigma8" in e]
    sigma = float(np.median(sigmas)) if sigmas else None
    pooled = {
        # A perfect render scores this against photos with that noise: the ceiling.
        "noise_sigma8": None if sigma is None else round(sigma, 3),
        "psnr_noise_ceiling_db": None if not sigma else psnr_of(sigma**2),
        "psnr_heldout_db": psnr_of(sq_photo / num_px) if num_px else None,
        "rms_heldout": round(float(np.sqrt(sq_photo / num_px)), 3) if num_px else None,
        "psnr_truth_db": psnr_of(sq_truth / num_px_truth) if num_px_truth else None,
        **(
            {"psnr_truth_linear_db": round(_psnr_linear(sq_linear / num_px_truth), 3)}
            if truth_linear is not None and num_px_truth
            else {}
        ),
        # Over the photos' object (backdrop, less the platform) and, on simulated
        # sessions, the true outline: a missing part of the object counts as error.
        **outline.pooled(),
    }
    return HeldoutScore(per_view, pooled)
