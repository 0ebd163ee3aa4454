"""Import Middlebury multi-view photos into a session: ``*_par.txt``, orientation, stage.

**Middlebury multi-view photos** (``*_par.txt`` + PNGs): stage ``import-photos`` writes
``capture/images/NNNN.png``, ``capture/shots.jsonl``, ``capture/calib/intrinsics.json``
and ``capture/import-photos.json``. The par-file parser is pure (text in, frozen
dataclasses out) and the writer its inverse, so that tests and benchmarks can make
perturbed copies; the refusals, superseding and resuming the stage shares with the scan
import are in ``_import_common.py``.

Conventions
-----------
Middlebury ``name k11..k33 r11..r33 t1 t2 t3``: ``x ~ K (R X + t)`` (world to camera), so
``world_from_cam = [[R^T, c], [0, 1]]`` with the camera centre ``c = -R^-1 t``. The dataset's
README says only that the image origin is top-left, x right, y down; it does not say
whether the top-left pixel's *centre* or its *corner* is (0, 0). K is used here exactly as
published, as an OpenCV camera matrix (pixel centres at integers), the way readers of these
files apply ``x = K[R|t]X`` to pixel indices. Were the corner meant, the principal point
would be off by half a pixel: at f = 1520 px a 0.02 degree turn of the camera, which photo-
to-mesh registration refines anyway; the data cannot tell the two apart. For imported
photos the "rig" frame of ``rig_from_cam_prior`` is the dataset's world frame.

A photo file need not be stored the way its calibration sees it: the templeRing copy in
``../shared/data`` holds 480 x 640 (portrait) files whose published K and poses describe
640 x 480 views, each file turned a quarter turn (clockwise for the +82 degree latitude
views, counter-clockwise for the -82 degree ones) to show the temple upright. Under the
published calibration, matches between neighbouring unturned files miss their epipolar
lines by 2.5 to 65 px (median per view), the turned-back ones by 0.07 to 0.5 px.
`detect_image_turns` measures this from the photos; the import turns such files back
(pixel-exact) so every session image fits the published K and pose, and records the turn.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rigs import CameraIntrinsics, ImageError, decode_image, invert_transform

from ._atomic import atomic_write_json, plain_json, sha256_bytes, sha256_file
from ._config import ImportPhotosConfig
from ._errors import CaptureError
from ._import_common import (
    _PHOTOS,
    IMAGES_DIR,
    IMPORT_PHOTOS,
    ROTATION_TOL,
    _check_rigid,
    _frozen,
    _Item,
    _matrix,
    _num,
    _number,
    _run_import,
)
from ._run import INTRINSICS
from ._session import Session, StageResult

__all__ = [
    "ImageTurns",
    "MiddleburyView",
    "detect_image_turns",
    "import_photos_middlebury",
    "parse_middlebury_par",
    "run_import_photos",
    "turn_back",
    "write_middlebury_par",
]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_MIDDLEBURY_FIELDS = (
    tuple(f"k{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
    + tuple(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
    + ("t1", "t2", "t3")
)


# --------------------------------------------------------------------------------------------
# Middlebury *_par.txt: parser and writer
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MiddleburyView:
    """One view of a Middlebury ``*_par.txt`` file.

    Attributes
    ----------
    name : str
        Image file name, relative to the images folder.
    K : (3, 3) float64, read-only
        Camera matrix, pixels; used as an OpenCV matrix (pixel centres at integers; see the
        module notes). No skew, ``K[2] == (0, 0, 1)``.
    world_from_cam : (4, 4) float64, read-only
        Maps camera-frame points (OpenCV: x right, y down, looking down +z; metres) to the
        dataset's world frame: ``[[R^T, c], [0, 0, 0, 1]]`` with the centre ``c = -R^-1 t``.
    line : int
        1-based line number in the par file (0 for views made in code).
    """

    name: str
    K: np.ndarray
    world_from_cam: np.ndarray
    line: int = 0

    def intrinsics(self, width: int, height: int) -> CameraIntrinsics:
        """The view's `CameraIntrinsics` for an image of ``width`` x ``height`` pixels."""
        k = self.K
        return CameraIntrinsics(
            width=int(width),
            height=int(height),
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
        )


def _middlebury_view(words: list[str], *, source: str, line: int) -> MiddleburyView:
    name = words[0]
    what = f"view {name!r}"
    values = np.array(
        [
            _number(word, source=source, line=line, field=field, what=what)
            for word, field in zip(words[1:], _MIDDLEBURY_FIELDS, strict=True)
        ]
    )
    k = values[:9].reshape(3, 3)
    r = values[9:18].reshape(3, 3)
    t = values[18:]
    where = f"{source}: line {line}: {what}"
    if k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0 or k[2, 2] != 1:
        raise CaptureError(
            f"{where}: fields 'k21 k31 k32 k33': expected 0 0 0 1 (an upper-triangular camera "
            f"matrix), found {k[1, 0]:g} {k[2, 0]:g} {k[2, 1]:g} {k[2, 2]:g}"
        )
    if k[0, 1] != 0:
        raise CaptureError(
            f"{where}: field 'k12' (skew): expected 0 (the camera model has no skew), "
            f"found {k[0, 1]:g}"
        )
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise CaptureError(
            f"{where}: fields 'k11', 'k22' (focal lengths): expected positive numbers, "
            f"found {k[0, 0]:g} and {k[1, 1]:g}"
        )
    err = float(np.abs(r @ r.T - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if err > ROTATION_TOL or det <= 0:
        raise CaptureError(
            f"{where}: fields 'r11'..'r33': expected a rotation (max |R R^T - I| <= "
            f"{ROTATION_TOL:g}, det +1), found max |R R^T - I| = {err:.3g}, det {det:.6g}"
        )
    # x_cam = R X + t. R is kept as published (no re-orthonormalisation; dinoSR's is
    # orthonormal to 1.4e-6 only), and the rigid inverse uses R^T, so that
    # invert_transform(world_from_cam) gives back the published [R | t] (to rounding).
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = r.T
    world_from_cam[:3, 3] = -np.linalg.solve(r, t)  # the exact centre: K (R c + t) = 0
    return MiddleburyView(name, _frozen(k), _frozen(world_from_cam), line)


def parse_middlebury_par(text: str, *, source: str) -> list[MiddleburyView]:
    """Parse a Middlebury multi-view ``*_par.txt`` calibration file.

    Parameters
    ----------
    text : str
        First line: the number of views; then one line per view,
        ``name k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 .. r33 t1 t2 t3``, with
        ``x ~ K (R X + t)``. Blank lines are ignored.
    source : str
        The file's path, used in error messages.

    Returns
    -------
    list of MiddleburyView
        In file order, with ``K`` (3, 3) and ``world_from_cam`` (4, 4).

    Raises
    ------
    CaptureError
        Naming `source`, the line number and the field: a bad count line, a count that does
        not match the view lines, a wrong number of values, a value that is not a finite
        number, a K with skew or a last row other than (0, 0, 1), non-positive focal lengths,
        an R that is not a rotation within 1e-4, or an image listed twice.
    """
    lines = [(n, raw.split()) for n, raw in enumerate(text.splitlines(), start=1)]
    lines = [(n, words) for n, words in lines if words]
    if not lines:
        raise CaptureError(f"{source}: expected the number of views on line 1, found an empty file")
    count_line, count_words = lines[0]
    if len(count_words) != 1 or not count_words[0].isdigit() or int(count_words[0]) < 1:
        raise CaptureError(
            f"{source}: line {count_line}: expected the number of views (one positive "
            f"integer), found {' '.join(count_words)!r}"
        )
    count = int(count_words[0])
    views: list[MiddleburyView] = []
    first_seen: dict[str, int] = {}
    for number, words in lines[1:]:
        if len(words) != 22:
            raise CaptureError(
                f"{source}: line {number}: expected 22 fields (an image name, then k11..k33 "
                f"r11..r33 t1 t2 t3), found {len(words)}"
            )
        if words[0] in first_seen:
            raise CaptureError(
                f"{source}: line {number}: image {words[0]!r} is listed twice (first on line "
                f"{first_seen[words[0]]})"
            )
        views.append(_middlebury_view(words, source=source, line=number))
        first_seen[words[0]] = number
    if len(views) != count:
        raise CaptureError(
            f"{source}: line {count_line}: the count says {count} views, found {len(views)} "
            "view lines"
        )
    return views


def write_middlebury_par(views: Iterable[MiddleburyView]) -> str:
    """The text of a Middlebury ``*_par.txt`` file; the inverse of `parse_middlebury_par`.

    Parameters
    ----------
    views : iterable of MiddleburyView
        Views in order (``line`` is ignored); ``world_from_cam`` must be rigid.

    Returns
    -------
    str
        Count line, then ``name K(9) R(9) t(3)`` per view with ``R = world_from_cam[:3,
        :3]^T`` and ``t = -R c``, numbers written to round-trip exactly.

    Raises
    ------
    ValueError
        If a ``world_from_cam`` is not rigid or a name contains white space.
    """
    body = []
    for view in views:
        if not view.name or any(c.isspace() for c in view.name):
            raise ValueError(f"image name {view.name!r}: expected a name without white space")
        m = _check_rigid(view.world_from_cam, f"view {view.name!r}: world_from_cam")
        r = m[:3, :3].T
        t = -r @ m[:3, 3]
        numbers = " ".join(_num(v) for v in (*np.asarray(view.K).ravel(), *r.ravel(), *t))
        body.append(f"{view.name} {numbers}")
    return "\n".join([str(len(body)), *body]) + "\n"


# --------------------------------------------------------------------------------------------
# Image orientation: do the photos match their calibration?
# --------------------------------------------------------------------------------------------

#: Median epipolar distance (px) below which a turn hypothesis explains a view pair.
TURN_MAX_RESIDUAL_PX = 2.0
#: The best hypothesis must beat the runner-up by this factor to count as conclusive.
TURN_MIN_RATIO = 3.0
_TURN_MIN_MATCHES = 20
_TURN_FEATURES = 1500
_TURN_NEIGHBOURS = 2


@dataclass(frozen=True)
class ImageTurns:
    """How each stored photo is turned relative to the view its calibration describes.

    Attributes
    ----------
    turns : tuple of int
        Per view, in 0..3: the stored file is the calibrated image turned this many quarter
        turns clockwise (``cv2.ROTATE_90_CLOCKWISE`` applied ``turns`` times).
    residual_px : tuple of float or None
        Per view: median distance (px) of matched features to their epipolar lines in the
        neighbouring views under the chosen turns; None where no pair had enough matches.
    conclusive : tuple of bool
        Per view: whether its own matches decided its turn (else it was inferred from the
        agreement of the conclusive views).
    """

    turns: tuple[int, ...]
    residual_px: tuple[float | None, ...]
    conclusive: tuple[bool, ...]


def turn_back(image: np.ndarray, turns: int) -> np.ndarray:
    """Undo `turns` clockwise quarter turns of an (h, w[, c]) image (pixel-exact)."""
    out = image
    for _ in range(turns % 4):
        out = cv2.rotate(out, cv2.ROTATE_90_COUNTERCLOCKWISE)
    return out


def _calibrated_pixels(points: np.ndarray, turns: int, width: int, height: int) -> np.ndarray:
    """Map (n, 2) pixels of a stored image (width x height) to the calibrated image's pixels.

    One clockwise turn takes calibrated ``(u, v)`` in a W x H image to ``(H - 1 - v, u)``
    (pixel centres at integers); undoing it: ``u = y``, ``v = H - 1 - x`` with H the stored
    width.
    """
    x, y = points[:, 0].copy(), points[:, 1].copy()
    w, h = width, height
    for _ in range(turns % 4):
        x, y = y, (w - 1) - x
        w, h = h, w
    return np.stack([x, y], axis=1)


def _fundamental(a: MiddleburyView, b: MiddleburyView) -> np.ndarray:
    """F with ``x_b^T F x_a = 0`` for calibrated pixels of views a and b."""
    a_cam = invert_transform(np.asarray(a.world_from_cam))
    b_cam = invert_transform(np.asarray(b.world_from_cam))
    r = b_cam[:3, :3] @ a_cam[:3, :3].T
    t = b_cam[:3, 3] - r @ a_cam[:3, 3]
    t_cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(np.asarray(b.K)).T @ t_cross @ r @ np.linalg.inv(np.asarray(a.K))


def _epipolar_px(f: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> float:
    lines = np.c_[pa, np.ones(len(pa))] @ f.T
    num = np.abs(np.sum(np.c_[pb, np.ones(len(pb))] * lines, axis=1))
    return float(np.median(num / np.linalg.norm(lines[:, :2], axis=1)))


def detect_image_turns(views: Sequence[MiddleburyView], images: Sequence[np.ndarray]) -> ImageTurns:
    """Find how each photo is turned relative to its calibration, from the photos themselves.

    A turned photo (some mirrors of the Middlebury sets store the images turned upright,
    a quarter turn from their calibration) still matches its neighbours, but only under the
    right turns do the matches lie on the epipolar lines the published poses predict. For
    each view and its nearest cameras (by centre, baseline at least 1 % of the ring's
    radius), SIFT matches are scored under all 4 x 4 turn pairs by their median distance to
    the epipolar lines; a view's turn is conclusive when its best score is below
    `TURN_MAX_RESIDUAL_PX` and `TURN_MIN_RATIO` times better than the next.

    Parameters
    ----------
    views : sequence of MiddleburyView
    images : sequence of (h, w) or (h, w, c) uint8
        The stored photos, in view order.

    Returns
    -------
    ImageTurns
        Inconclusive views (too few matches, e.g. untextured objects) take the turn all
        conclusive views agree on.

    Raises
    ------
    CaptureError
        If no view is conclusive (the poses do not explain the photos under any turn: a
        perturbed or wrong calibration), or the conclusive views disagree and some views
        are left undecided; the caller then has to state the turns.
    """
    grays = [
        im if im.ndim == 2 else cv2.cvtColor(im[:, :, :3], cv2.COLOR_BGR2GRAY) for im in images
    ]
    sift = cv2.SIFT_create(_TURN_FEATURES)
    features = [sift.detectAndCompute(g, None) for g in grays]
    centres = np.array([np.asarray(v.world_from_cam)[:3, 3] for v in views])
    radius = float(np.mean(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))
    matcher = cv2.BFMatcher()
    scores: dict[tuple[int, int], np.ndarray] = {}  # (i, j) -> (4, 4) errors [turn_i, turn_j]
    for i in range(len(views)):
        distance = np.linalg.norm(centres - centres[i], axis=1)
        distance[distance < 0.01 * radius] = np.inf  # itself, and views taken from one spot
        for j in np.argsort(distance)[:_TURN_NEIGHBOURS]:
            j = int(j)
            if not np.isfinite(distance[j]) or (j, i) in scores:
                continue
            (ka, da), (kb, db) = features[i], features[j]
            if da is None or db is None or len(da) < 2 or len(db) < 2:
                continue
            good = [p for p, q in matcher.knnMatch(da, db, k=2) if p.distance < 0.7 * q.distance]
            if len(good) < _TURN_MIN_MATCHES:
                continue
            pa = np.array([ka[m.queryIdx].pt for m in good])
            pb = np.array([kb[m.trainIdx].pt for m in good])
            f = _fundamental(views[i], views[j])
            (hi, wi), (hj, wj) = grays[i].shape, grays[j].shape
            table = np.empty((4, 4))
            for ti in range(4):
                ca = _calibrated_pixels(pa, ti, wi, hi)
                for tj in range(4):
                    table[ti, tj] = _epipolar_px(f, ca, _calibrated_pixels(pb, tj, wj, hj))
            scores[(i, j)] = table
    turns: list[int | None] = []
    for i in range(len(views)):
        rows = [t.min(axis=1) for (a, _), t in scores.items() if a == i]
        rows += [t.min(axis=0) for (_, b), t in scores.items() if b == i]
        if not rows:
            turns.append(None)
            continue
        mean = np.mean(rows, axis=0)
        order = np.argsort(mean)
        best, second = mean[order[0]], mean[order[1]]
        ok = best < TURN_MAX_RESIDUAL_PX and second >= TURN_MIN_RATIO * best
        turns.append(int(order[0]) if ok else None)
    decided = {t for t in turns if t is not None}
    if not decided:
        raise CaptureError(
            "image orientation: no view's photo matches its neighbours under the published "
            f"poses (median epipolar distance below {TURN_MAX_RESIDUAL_PX} px for one turn "
            "only); the calibration does not fit these photos (perturbed?) or they lack "
            "texture: give the turns explicitly (image_turns=0 if they are as calibrated)"
        )
    undecided = [views[i].name for i, t in enumerate(turns) if t is None]
    if undecided and len(decided) > 1:
        raise CaptureError(
            f"image orientation: views {', '.join(undecided[:4])}"
            f"{' ...' if len(undecided) > 4 else ''} could not be decided and the others "
            f"disagree (turns {sorted(decided)}); give image_turns as a name -> turns map"
        )
    fill = next(iter(decided))
    final = [fill if t is None else t for t in turns]
    residual: list[float | None] = []
    for i in range(len(views)):
        errors = [t[final[i], final[b]] for (a, b), t in scores.items() if a == i]
        errors += [t[final[a], final[i]] for (a, b), t in scores.items() if b == i]
        residual.append(round(float(np.median(errors)), 4) if errors else None)
    return ImageTurns(tuple(final), tuple(residual), tuple(t is not None for t in turns))


# --------------------------------------------------------------------------------------------
# Stage: import-photos (Middlebury)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Photo:
    raw: bytes
    image: np.ndarray
    source_sha256: str


def _read_photo(path: Path, *, par_path: Path, view: MiddleburyView) -> _Photo:
    where = f"{par_path}: line {view.line}: image {view.name!r}"
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CaptureError(f"{where}: cannot read {path}: {exc.strerror}") from None
    try:
        image = decode_image(raw, cv2.IMREAD_UNCHANGED, source=str(path))
    except ImageError as exc:
        raise CaptureError(f"{where}: {exc}") from None
    if image.dtype != np.uint8:
        raise CaptureError(f"{where}: expected 8-bit pixels in {path}, found {image.dtype}")
    return _Photo(raw, image, sha256_bytes(raw))


def _session_png(photo: _Photo, turns: int, where: str) -> bytes:
    """The photo as the session stores it: a byte copy when possible, else lossless PNG."""
    if turns % 4 == 0 and photo.raw.startswith(_PNG_SIGNATURE):
        return photo.raw  # the session holds the very same file
    ok, png = cv2.imencode(".png", turn_back(photo.image, turns))
    if not ok:
        raise CaptureError(f"{where}: PNG encoding failed")
    return png.tobytes()


def _turns_spec(image_turns: str | int | Mapping[str, int], views: Sequence[MiddleburyView]):
    """Validate `image_turns`; return "auto" or a per-view list of ints in 0..3."""
    if isinstance(image_turns, str):
        if image_turns != "auto":
            raise CaptureError(
                f"image_turns: expected 'auto', an integer 0..3 or a name -> turns map, "
                f"found {image_turns!r}"
            )
        return "auto"
    if isinstance(image_turns, Mapping):
        names = {v.name for v in views}
        unknown = sorted(set(image_turns) - names)
        missing = [v.name for v in views if v.name not in image_turns]
        if unknown or missing:
            raise CaptureError(
                f"image_turns: expected one entry per view; unknown {unknown[:4]}, "
                f"missing {missing[:4]}"
            )
        values = [image_turns[v.name] for v in views]
    else:
        values = [image_turns] * len(views)
    for value in values:
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 3:
            raise CaptureError(f"image_turns: expected integers in 0..3, found {value!r}")
    return [int(v) for v in values]


def import_photos_middlebury(
    session_root: str | Path,
    par_path: str | Path,
    *,
    images_dir: str | Path | None = None,
    image_turns: str | int | Mapping[str, int] = "auto",
    force: bool = False,
) -> StageResult:
    """Import Middlebury multi-view photos and calibration (the ``import-photos`` stage).

    Each view's photo goes to ``capture/images/NNNN.png`` in par-file order, from 0000:
    a byte copy when it is a PNG that matches its calibration; turned back (pixel-exact,
    lossless PNG) when the stored file is turned relative to its calibration (see
    `detect_image_turns`), so that every session image fits the *published* K and pose.
    ``capture/shots.jsonl`` gets ``index``, ``image``, ``sha256``, ``source_name``,
    ``source_sha256``, ``source_turns_cw``, ``axes_deg`` (null: no rig axes),
    ``rig_from_cam_prior`` (the published ``world_from_cam``: for imported photos the rig
    frame is the dataset's world frame), ``intrinsics`` (the view's own, size from the
    session image, no distortion), ``camera`` ({}) and ``time_utc``.
    ``capture/calib/intrinsics.json`` holds the shared intrinsics when all views share them,
    else ``"intrinsics": null``, each view's under ``"per_view"`` and a ``note``.
    ``capture/import-photos.json`` maps the original names to indices and records the turns.

    Parameters
    ----------
    session_root : path
        Session folder; created when missing.
    par_path : path
        The ``*_par.txt`` file.
    images_dir : path, optional
        Where the images are; default: the par file's folder (a perturbed copy of a par
        file elsewhere can point back at the original images).
    image_turns : "auto", int or mapping of name to int
        Clockwise quarter turns of each stored file relative to its calibrated view.
        ``"auto"`` (default) measures them (`detect_image_turns`, a few seconds); an
        integer applies to every view; a mapping gives them per image name (needed for a
        perturbed calibration, which "auto" rightly refuses to judge).
    force : bool
        Import again even when up to date; an earlier *import* is moved to
        ``superseded/<UTC>/`` first. Captured photos are never moved.

    Returns
    -------
    StageResult
        ``skipped`` when the session already holds this import, unchanged.

    Raises
    ------
    CaptureError
        A malformed par file (file, line, field), a missing or unreadable image (naming it
        and its par line), undecidable turns with ``"auto"``, or a session that already
        holds other photos (captured ones, or another import without `force`).
    """
    par_path = Path(par_path).expanduser().resolve()
    try:
        raw = par_path.read_bytes()
    except OSError as exc:
        raise CaptureError(f"{par_path}: cannot read the par file: {exc.strerror}") from None
    views = parse_middlebury_par(raw.decode("utf-8", "replace"), source=str(par_path))
    spec = _turns_spec(image_turns, views)
    folder = Path(images_dir).expanduser().resolve() if images_dir is not None else par_path.parent
    sources = [folder / view.name for view in views]
    hashes = {}
    for view, path in zip(views, sources, strict=True):
        if not path.is_file():
            raise CaptureError(
                f"{par_path}: line {view.line}: image {view.name!r}: expected an image file at "
                f"{path}, found nothing" + ("" if images_dir else " (see --images DIR)")
            )
        hashes[view.name] = sha256_file(path)
    config = {
        "par_path": str(par_path),
        "par_sha256": sha256_bytes(raw),
        "images_dir": str(folder),
        "images_sha256": hashes,
        "image_turns": spec if spec == "auto" else dict(zip(hashes, spec, strict=True)),
    }
    found: dict[str, Any] = {}

    def build() -> list[_Item]:
        photos = [
            _read_photo(path, par_path=par_path, view=view)
            for view, path in zip(views, sources, strict=True)
        ]
        if spec == "auto":
            detected = detect_image_turns(views, [p.image for p in photos])
            turns = list(detected.turns)
            found["evidence"] = {
                view.name: {"residual_px": r, "conclusive": c}
                for view, r, c in zip(views, detected.residual_px, detected.conclusive, strict=True)
            }
        else:
            turns = spec
        found["turns"] = turns
        items = []
        for index, (view, photo, k) in enumerate(zip(views, photos, turns, strict=True)):
            where = f"{par_path}: line {view.line}: image {view.name!r}"
            data = _session_png(photo, k, where)
            height, width = photo.image.shape[:2] if k % 2 == 0 else photo.image.shape[1::-1]
            rel = f"{IMAGES_DIR}/{index:04d}.png"
            record = {
                "index": index,
                "image": rel,
                "sha256": sha256_bytes(data),
                "source_name": view.name,
                "source_sha256": photo.source_sha256,
                "source_turns_cw": k,
                "axes_deg": None,
                "rig_from_cam_prior": _matrix(view.world_from_cam),
                "intrinsics": view.intrinsics(width, height).to_json(),
                "camera": {},
            }
            items.append(_Item(rel, data, plain_json(record)))
        return items

    def finish(session: Session, items: list[_Item]) -> list[str]:
        intrinsics = [item.record["intrinsics"] for item in items]
        doc: dict[str, Any] = {"schema": 1, "source": str(par_path)}
        if all(i == intrinsics[0] for i in intrinsics):
            doc["intrinsics"] = intrinsics[0]
        else:
            doc["intrinsics"] = None
            doc["per_view"] = [{"index": i, "intrinsics": k} for i, k in enumerate(intrinsics)]
            doc["note"] = (
                "the views do not share one camera matrix and image size; each shot's record "
                "in capture/shots.jsonl carries its own 'intrinsics'"
            )
        atomic_write_json(session.path(INTRINSICS), doc)
        turns = found.get("turns") or [int(item.record["source_turns_cw"]) for item in items]
        atomic_write_json(
            session.path(IMPORT_PHOTOS),
            {
                "schema": 1,
                "format": "middlebury-par",
                "source": str(par_path),
                "sha256": config["par_sha256"],
                "images_dir": str(folder),
                "index_of": {view.name: i for i, view in enumerate(views)},
                "image_turns": {view.name: k for view, k in zip(views, turns, strict=True)},
                "image_turns_method": "auto" if spec == "auto" else "given",
                "image_turns_evidence": found.get("evidence"),
            },
        )
        return [INTRINSICS, IMPORT_PHOTOS]

    return _run_import(session_root, _PHOTOS, config, build, finish, force=force)


def run_import_photos(
    session_root: str | Path, config: ImportPhotosConfig, *, force: bool = False
) -> StageResult:
    """The ``import-photos`` stage from its config (one source format so far:
    Middlebury's ``_par.txt`` layout, :func:`import_photos_middlebury`)."""
    return import_photos_middlebury(
        session_root, config.middlebury, images_dir=config.images_dir,
        image_turns=config.turns, force=force,
    )  # fmt: skip
