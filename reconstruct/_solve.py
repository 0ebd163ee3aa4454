"""The cameras stage's core: the photos' poses from their features, priors and a mesh
(Wood et al. 2000, Sec. 3: the photos registered to the scanned geometry).

:func:`solve_cameras` takes arrays (grey photos, their features, pose priors, the
mesh) and the stage's config, and knows nothing of the session folder; the stage
(``reconstruct._stages.run_cameras``) reads the photos and writes ``cameras.json``.

Steps: matches between neighbouring photos (by prior pose) into tracks; the tracks'
triangulated points placed on the mesh (``coarse_placement``, checked against the
photos' outlines where the backdrop is dark); a refinement of the pose model (one
rig pose and the per-shot axis readings, or a pose per photo) against the tracks and
the mesh; where the features leave a turn of the camera set weakly pinned, the mesh's
outline against the photos' backdrop (``reconstruct._contours``); the observations
re-measured by aligning mesh-warped patches, the platform's through its plane, and a
last refinement. Without a mesh: bundle adjustment against the priors.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ._config import CamerasConfig
from ._contours import ContourOptions, Contours, background_fraction
from ._errors import ReconstructError
from ._features import build_tracks, match_photos
from ._poses import OutlineCheck, PoseModel, coarse_placement
from ._refine import refine_poses
from ._remeasure import platform_tracks, remeasure_on_mesh
from ._tracks import _inv, neighbour_pairs, triangulate

__all__ = ["WEAK_TURN_DEG", "CamerasSolution", "solve_cameras", "weak_turns"]

# A turn of the whole camera set pinned to worse than this (1 sigma, degrees) is
# reported as weakly pinned, and turns the outline fitting on by default.
WEAK_TURN_DEG = 0.1


@dataclass
class CamerasSolution:
    """What :func:`solve_cameras` found.

    Attributes
    ----------
    mode : {"rig", "free", "photos-only"}
    model : PoseModel or None
        The pose model refined (None without a mesh).
    result
        The last refinement's result (``RefineResult``; ``BundleResult`` without a mesh):
        per-photo poses, status, residuals, the tracks' points.
    tracks : Tracks
    placement_fitness : float or None
        The coarse placement's fit of the triangulated points to the mesh.
    contours : dict
        Whether the outline fitting was used and why (the summary's ``contours``).
    remeasured : dict or None
        The re-measurement's figures (None when off).
    timings : dict
        Seconds per step (``matching_s``, ``placement_s``, ``refine_s``).
    """

    mode: str
    model: PoseModel | None
    result: object
    tracks: object
    placement_fitness: float | None
    contours: dict
    remeasured: dict | None
    timings: dict


def solve_cameras(
    grey: np.ndarray,
    features: list,
    priors: np.ndarray,
    intrinsics,
    config: CamerasConfig,
    *,
    mode: str,
    surface=None,
    axes: np.ndarray | None = None,
    kinematics=None,
    has_axes: bool = False,
    has_scans: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
    where: str = "photos",
) -> CamerasSolution:
    """The photos' poses.

    Parameters
    ----------
    grey : (n, h, w) float32
        The photos, grey levels 0-255.
    features : list of n Features
        Their keypoints and descriptors (``extract_features``).
    priors : (n, 4, 4)
        rig_from_cam pose priors (the rig's readings, or an import's calibration).
    intrinsics : CameraIntrinsics
    config : CamerasConfig
    mode : {"rig", "free"}
        The pose model (resolved by the stage from the session).
    surface : MeshSurface, optional
        The mesh to register to; None: bundle adjustment against the priors.
    axes : (n, k) degrees, optional
        Rig mode: each photo's axis readings, in ``kinematics``' order.
    kinematics : RigKinematics, optional
        Rig mode: the rig's kinematic model.
    has_axes : bool
        The photos have axis readings (the platform's top is then z = 0 in the rig
        frame and its points are not the object's).
    has_scans : bool
        The session has range scans: without a mesh, the outlines' tangencies only when
        ``contours`` is on (a session with scans is solved as before).
    where : str
        Names the photos in error messages (their shots file).
    """
    n = len(features)
    contours, background_level = config.contours_choice, config.background_level
    remeasure = config.remeasure
    timings: dict[str, float] = {}

    def refine(tracks_, start, **extra):
        return refine_poses(tracks_, intrinsics, model, start, num_photos=n, surface=surface,
                            progress=progress, **extra)  # fmt: skip

    pairs = neighbour_pairs(priors, neighbours=config.neighbours)
    t0 = time.perf_counter()
    matches = match_photos(features, pairs, intrinsics, progress=progress)
    tracks = build_tracks(features, matches)
    timings["matching_s"] = round(time.perf_counter() - t0, 1)
    if tracks.num_tracks == 0 and (surface is not None or config.contours_choice is False):
        raise ReconstructError(f"{where}: no feature matched between photos")
    world_from_rig = np.eye(4)
    placement_fitness = None
    t0 = time.perf_counter()
    if surface is not None:
        points, angle = triangulate(tracks, _inv(priors), intrinsics)
        ok = np.isfinite(points).all(axis=1) & (angle >= 2.0)
        if has_axes:
            # Rig frame: the platform's top is z = 0; its points are not the object's.
            ok &= points[:, 2] > 0.003
        if ok.sum() < 20:
            raise ReconstructError(
                f"cameras: only {int(ok.sum())} triangulated points on the object; "
                "cannot place it on the mesh"
            )
        check = None
        if background_fraction(grey, background_level) >= ContourOptions().min_background:
            check = OutlineCheck.from_photos(grey, priors, intrinsics, level=background_level)
        world_from_rig, placement_fitness = coarse_placement(points[ok], surface, outlines=check)
    timings["placement_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    if surface is None:
        return _solve_photos_only(grey, features, matches, tracks, priors, intrinsics, config,
                                  timings, progress, where, has_scans)  # fmt: skip
    if mode == "rig":
        model = PoseModel("rig", kinematics, axes)
        params0 = model.initial(world_from_rig, None)
        params_start = params0
    else:
        model = PoseModel("free")
        start = world_from_rig @ priors
        params_start = model.initial(None, start)
    # The object's outline against a dark background (rig mode). By default only
    # where the features leave a turn of the camera set weakly pinned (the
    # turntable's torus): on the gantry's blob, where they pin everything, the
    # outlines' own small biases cost more than they bring (docs/reconstruct.md).
    outlines = None
    summary_contours = {"used": False}
    wanted = mode == "rig" and contours is not False
    if wanted:
        options = ContourOptions(background_level=background_level)
        fraction = background_fraction(grey, options.background_level)
        summary_contours["background_fraction"] = round(fraction, 4)
        wanted = bool(contours) or fraction >= options.min_background

    # The final refinement's figures are the ones written; the first one's decide
    # whether the outlines are needed (and are written when it is the only one).
    result = refine(
        tracks,
        params_start,
        uncertainty=(wanted and contours is None) or (not remeasure and not wanted),
    )
    if wanted and contours is None:
        weak_features = weak_turns(result.uncertainty)
        summary_contours["weak_with_features_only"] = weak_features
        wanted = bool(weak_features)
    if wanted:
        outlines = Contours.build(grey, surface.vertices, surface.faces, options)
        summary_contours["used"] = True
        if not remeasure:  # the outlines join the only refinement
            result = refine(tracks, result.params, contours=outlines)
    remeasured = None
    if remeasure:
        # Keypoints are biased on curved surfaces; re-measure against the mesh at the
        # refined poses, then refine again (see remeasure_on_mesh).
        cam_from_world = _inv(result.world_from_cams)
        tracks_mesh, remeasured = remeasure_on_mesh(
            tracks,
            grey,
            cam_from_world,
            intrinsics,
            surface,
            result.points,
            result.on_mesh,
        )
        remeasured["platform"] = None
        if mode == "rig":
            # The platform's tracks the same way, through its plane (rig z = 0).
            free = ~result.on_mesh & np.isfinite(result.points).all(axis=1)
            found = platform_tracks(result.points, free, result.params_world_from_rig(model))
            if found is not None:
                plane, on_plane = found
                # The most frontal reference here: the platform is not the object
                # (on the simulated gantry, seed 12, the darkest kept fewer of its
                # observations, 3,979 against 4,525, at the same turn).
                tracks_mesh, remeasured["platform"] = remeasure_on_mesh(
                    tracks_mesh,
                    grey,
                    cam_from_world,
                    intrinsics,
                    plane,
                    result.points,
                    on_plane,
                    reference="frontal",
                )
        result = refine(tracks_mesh, result.params, contours=outlines)
    timings["refine_s"] = round(time.perf_counter() - t0, 1)
    return CamerasSolution(
        mode, model, result, tracks, placement_fitness, summary_contours, remeasured, timings
    )


def _registered(result) -> int:
    return sum(s == "ok" for s in result.status)


def _solve_photos_only(grey, features, matches, tracks, priors, intrinsics, config, timings,
                       progress, where, has_scans=False):  # fmt: skip
    """Bundle adjustment against the priors, with the outlines' epipolar tangencies
    (``reconstruct._tangency``) when ``contours`` is on; by default (auto) only when the
    features alone leave a photo unsolved (too few inliers, or its rotation not pinned)
    and at least 5 % of the pixels are backdrop. Photos still unsolved are then matched
    again along the epipolar lines the outlines pinned, and adjusted again.

    In auto mode each step is kept only when it solves more photos than the one before
    (the simulated turntable's platform, clipped by every frame, leaves its outlines
    few usable tangents, and its checkered top matched along epipolar lines gives tracks
    that join wrongly); on the textured templeRing, where the backdrop's lit folds join
    some outlines, the features alone solve every photo and nothing changes."""
    from ._bundle import bundle_adjust

    choice = config.contours_choice
    if choice is None and has_scans:
        choice = False  # a session with scans: as before, unless asked
    summary: dict = {"used": False}
    result = None
    t0 = time.perf_counter()

    def done(best):
        timings["refine_s"] = round(time.perf_counter() - t0, 1)
        return CamerasSolution("photos-only", None, best, tracks, None, summary, None, timings)

    def by_outlines(final, tangencies=None):
        """Record the photos solved only with the outlines (``summary["by_outlines"]``:
        [index, what the features alone gave, how it was solved]); ``tangencies``: the
        result before the guided matches (photos solved only after them say so)."""
        tangencies = final if tangencies is None else tangencies
        summary["by_outlines"] = [
            [k, "no features" if first is None else first.status[k],
             "the outlines' tangencies" if tangencies.status[k] == "ok" else
             "the outlines' tangencies and matches along the epipolar lines they pinned"]
            for k, st in enumerate(final.status)
            if st == "ok" and (first is None or first.status[k] != "ok")
        ]  # fmt: skip
        return final

    first = None
    if choice is False and not tracks.num_tracks:
        raise ReconstructError(f"{where}: no feature matched between photos")
    if choice is not True and tracks.num_tracks:
        result = first = bundle_adjust(tracks, intrinsics, priors, priors, progress=progress)
        unsolved = len(result.status) - _registered(result)
        summary["unsolved_with_features_only"] = unsolved
        if choice is False or not unsolved:
            return done(result)
    fraction = background_fraction(grey, config.background_level)
    summary["background_fraction"] = round(fraction, 4)
    if choice is None and fraction < ContourOptions().min_background:
        if result is None:
            raise ReconstructError(f"{where}: no feature matched between photos, and too little "
                                   "dark backdrop for outlines")  # fmt: skip
        return done(result)
    tangency = _tangency_term(grey, intrinsics, config, timings, summary)
    clipped = sum(o is None or bool(o.clipped.any()) for o in tangency.outlines)
    summary["outlines_clipped"] = clipped
    if result is not None and choice is None and clipped > len(grey) / 2:
        # Where the frame clips most outlines (the simulated turntable's platform runs
        # off every photo) few tangents are usable, and those few pinned nothing there.
        summary["kept"] = "features only (the frame clips most outlines)"
        return done(result)
    found = bundle_adjust(tracks, intrinsics, priors, priors, progress=progress,
                          tangency=tangency)  # fmt: skip
    summary["tangents"] = int(len(tangency.keys))
    summary["unsolved_with_outlines"] = len(found.status) - _registered(found)
    if result is not None and choice is None and _registered(found) <= _registered(result):
        summary["kept"] = "features only (the outlines solved no more photos)"
        return done(result)
    result = found
    summary["used"] = True
    unsolved = [k for k, s in enumerate(result.status) if s != "ok"]
    if not unsolved:
        return done(by_outlines(result))
    guided = _with_guided_matches(result, unsolved, features, matches, intrinsics, priors,
                                  tangency, progress, summary)  # fmt: skip
    if guided is None or (choice is None and _registered(guided[0]) <= _registered(result)):
        if guided is not None:
            summary["kept"] = "without the guided matches (they solved no more photos)"
        return done(by_outlines(result))
    found, tracks = guided
    return done(by_outlines(found, result))


def _with_guided_matches(result, unsolved, features, matches, intrinsics, priors, tangency,
                         progress, summary):  # fmt: skip
    """The outlines put the photos the features could not solve within a few pixels of
    their epipolar lines: matches searched along those lines for the ``unsolved``, and
    everything adjusted again from ``result``'s poses. (BundleResult, Tracks), or None
    when nothing matched; ``summary`` gets ``guided_matches`` and ``tangents``."""
    from ._bundle import bundle_adjust

    guided = _guided_matches(features, intrinsics, result.world_from_cams, unsolved)
    summary["guided_matches"] = int(sum(len(m.pairs) for m in guided))
    if not guided:
        return None
    tracks = build_tracks(features, list(matches) + guided)
    tangency = type(tangency)(tangency.outlines, intrinsics, tangency.options)  # afresh
    found = bundle_adjust(tracks, intrinsics, result.world_from_cams, priors,
                          progress=progress, tangency=tangency)  # fmt: skip
    summary["tangents_with_guided_matches"] = int(len(tangency.keys))
    return found, tracks


def _guided_matches(features, intrinsics, world_from_cams, photos) -> list:
    """Matches of each of ``photos`` with every other photo along the epipolar lines of
    the poses ``world_from_cams`` (n, 4, 4): a list of Matches. (Only the nearest by
    viewing direction, or only pairs without verified matches, were measured worse on
    dinoSparseRing: 0.169 and 0.140 degrees median against 0.122.)"""
    from ._features import Matches, match_pair_guided
    from ._tangency import fundamental

    K = intrinsics.matrix
    R, C = world_from_cams[:, :3, :3], world_from_cams[:, :3, 3]
    out, done = [], set()
    for v in photos:
        for j in range(len(features)):
            if j == v or (min(v, j), max(v, j)) in done:
                continue
            done.add((min(v, j), max(v, j)))
            F = fundamental(K, R[v], C[v], R[j], C[j])
            found = match_pair_guided(features[v], features[j], intrinsics, F)
            if len(found):
                out.append(Matches(int(v), int(j), found))
    return out


def _tangency_term(grey, intrinsics, config, timings, summary):
    """The outlines' tangency term of the bundle adjustment (``summary`` updated)."""
    from ._tangency import TangencyOptions, TangencyTerm, outlines_from_photos

    t0 = time.perf_counter()
    options = TangencyOptions(level=float(config.outline_level))
    outlines = outlines_from_photos(grey, intrinsics, options)
    timings["outlines_s"] = round(time.perf_counter() - t0, 1)
    summary.update(kind="epipolar tangency", outlines=sum(o is not None for o in outlines))
    return TangencyTerm(outlines, intrinsics, options)


def weak_turns(u) -> list[str]:
    """One message per axis of the camera set's common turn pinned worse than
    ``WEAK_TURN_DEG``, the worst first."""
    out = []
    order = np.argsort(-u.turn_sigma_deg, kind="stable")
    for sigma, axis in zip(u.turn_sigma_deg[order], u.turn_axes_world[order], strict=True):
        if sigma > WEAK_TURN_DEG:
            shown = f"{sigma:.3g}" if sigma < 180 else "more than 180"
            out.append(
                f"the cameras' common turn about the mesh-frame axis "
                f"({axis[0]:+.3f}, {axis[1]:+.3f}, {axis[2]:+.3f}) is pinned to {shown} degrees "
                f"(1 sigma; limit {WEAK_TURN_DEG}): the object's shape and texture hardly fix it "
                "(an object symmetric about that axis, or too few features on it)"
            )
    return out
