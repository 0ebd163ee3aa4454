"""Per-shot checks of a capture: is every photo sharp, and is the object still where it was?

Two faults spoil a capture without any device noticing: a photo out of focus (a knocked
lens, autofocus that hunted, vibration during the exposure) and a pose that is not the
planned one (a stepper that lost steps, an object that slipped on the platform). Both
are caught from the photos themselves, against the session's own photos, so nothing
about the object has to be known in advance. The checks run when the rig file has a
``[checks]`` table (without it a capture writes exactly what it wrote before).

- **Sharpness** of a photo is a band-pass energy ratio over the object: the energy of
  the finest band (the image minus its Gaussian blur at 1 px) over that of the next band
  (blur at 1 px minus blur at 3 px). Defocus takes the finest band first, so the ratio
  falls whatever the amount of texture a view shows, and a change of exposure or
  contrast scales both bands alike. On the simulated demo capture (120 views) it varies
  by 3 % between sharp views, against 15 % for the variance of the Laplacian and 20 % for
  the Tenengrad (docs/capture.md has the numbers); a photo whose score is below
  ``checks.blur_ratio`` times the median of the session's shots before it pauses the run.
  The blurred photo is moved aside to ``capture/rejected/`` (recorded in
  ``capture/rejected.jsonl``), never into the shots: ``--resume`` retakes it.
- **Repeated pose**: at ``--resume`` (and every ``checks.revisit_every`` shots) the rig
  returns to the first shot's pose and photographs it again; the object's image is
  compared with the first shot's by phase correlation (shift in pixels) and by the RMS
  difference over the object. Every revisit is kept (``capture/revisits/``,
  ``capture/revisits.jsonl``); one beyond the thresholds pauses the run.

The object is the pixels inside ``checks.roi`` brighter than ``checks.background_level``
in some channel: in simulation (and in front of a black backdrop) the background is
black; on another backdrop the region of interest frames the object.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import UTC, datetime

import cv2
import numpy as np

from rigs import RigConfig, RigDevices, RigError, linear_to_srgb

from ._atomic import append_jsonl, read_jsonl, sha256_bytes, write_new_bytes
from ._plan import CapturePlan, PlannedShot
from ._session import Session

__all__ = ["ShotChecks", "checks_summary", "compare_views", "object_mask", "sharpness"]

REJECTED = "capture/rejected.jsonl"
REVISITS = "capture/revisits.jsonl"
LUMA = np.array([0.299, 0.587, 0.114])
MIN_OBJECT_PX = 64  # fewer object pixels than this: no band energy worth a ratio


def _levels(image: np.ndarray, metadata: dict) -> np.ndarray:
    """The photo in 8-bit sRGB levels, (h, w, 3) float64, whatever its encoding."""
    if metadata.get("encoding", "srgb8") == "linear16":
        white = float(metadata.get("white_level", 65535))
        return linear_to_srgb(np.clip(image / white, 0.0, 1.0)) * 255.0
    return image.astype(np.float64)


def object_mask(levels: np.ndarray, checks) -> np.ndarray:
    """Pixels of the object, (h, w) bool: inside ``checks.roi`` and brighter than
    ``checks.background_level`` in some channel. ``levels``: (h, w, 3) in 8-bit levels."""
    h, w = levels.shape[:2]
    left, top, right, bottom = checks.roi
    inside = np.zeros((h, w), bool)
    inside[round(top * h) : round(bottom * h), round(left * w) : round(right * w)] = True
    return inside & (levels.max(axis=2) > checks.background_level)


def sharpness(image: np.ndarray, metadata: dict, checks) -> tuple[float, int]:
    """The photo's band-pass energy ratio over the object (see the module docstring).

    Returns
    -------
    score : float
        Dimensionless; about 0.4 to 0.6 for the simulator's sharp photos, falling towards
        0 with defocus. 0 when the object has fewer than 64 pixels.
    object_px : int
        Pixels the score was measured over.
    """
    levels = _levels(image, metadata)
    mask = object_mask(levels, checks)
    count = int(mask.sum())
    if count < MIN_OBJECT_PX:
        return 0.0, count
    gray = levels @ LUMA
    fine = cv2.GaussianBlur(gray, (0, 0), 1.0)
    coarse = cv2.GaussianBlur(gray, (0, 0), 3.0)
    high = float(np.mean((gray - fine)[mask] ** 2))
    band = float(np.mean((fine - coarse)[mask] ** 2))
    return (high / band if band > 0 else 0.0), count


def compare_views(reference: np.ndarray, photo: np.ndarray, checks) -> dict:
    """Compare the object's image in two photos of the same pose (8-bit levels, (h, w, 3)).

    Returns
    -------
    dict
        ``shift_px`` [dx, dy] of ``photo`` against ``reference`` (phase correlation of
        the object's fine detail, 2 px in from its outline), ``shift_norm_px`` its length,
        and ``difference``: RMS of the difference over the object (in either photo) divided
        by the reference's RMS level there.
    """
    masks = [object_mask(x, checks) for x in (reference, photo)]
    grays = [np.where(m, x @ LUMA, 0.0) for m, x in zip(masks, (reference, photo), strict=True)]
    # The shift of the object's texture: its fine detail inside the silhouette, which
    # moves with a turn of the object even where the silhouette hardly changes.
    kernel = np.ones((5, 5), np.uint8)
    detail = [
        np.where(cv2.erode(m.astype(np.uint8), kernel) > 0, g - cv2.GaussianBlur(g, (0, 0), 2.0), 0)
        for m, g in zip(masks, grays, strict=True)
    ]
    window = cv2.createHanningWindow(grays[0].shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(detail[0], detail[1], window)
    union = masks[0] | masks[1]
    level = math.sqrt(float(np.mean(grays[0][union] ** 2))) if union.any() else 0.0
    rms = math.sqrt(float(np.mean((grays[1] - grays[0])[union] ** 2))) if union.any() else 0.0
    return {
        "shift_px": [round(float(dx), 3), round(float(dy), 3)],
        "shift_norm_px": round(math.hypot(dx, dy), 3),
        "difference": round(rms / level, 4) if level > 0 else float("inf"),
    }


def _utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _paused(message: str) -> Exception:
    from ._run import CapturePaused  # the run's own pause (imported late: _run imports us)

    return CapturePaused(message)


class ShotChecks:
    """The checks over one capture run (created only for a rig file with ``[checks]``).

    Parameters
    ----------
    session, rig, devices, plan
        The run's.
    records : dict
        Shots already recorded (a resume), by index.
    settle : callable(names)
        Waits until the named axes have settled (the run's own wait).
    accept : bool
        ``--accept-checks``: keep a retake of a rejected shot whatever its sharpness, and
        make this resume's revisit the reference of later ones, instead of pausing.
    """

    def __init__(
        self,
        session: Session,
        rig: RigConfig,
        devices: RigDevices,
        plan: CapturePlan,
        records: dict[int, dict],
        settle: Callable[[list[str]], None],
        *,
        accept: bool = False,
    ):
        self.session, self.rig, self.devices, self.plan = session, rig, devices, plan
        self.config = rig.checks
        self.settle = settle
        self.accept = accept
        self.rejected = self._read(REJECTED)
        self.revisits = self._read(REVISITS)
        self.resuming = bool(records)
        self.since_revisit = 0

    def _read(self, rel: str) -> list[dict]:
        path = self.session.path(rel)
        return read_jsonl(path)[0] if path.exists() else []

    def _resume_hint(self) -> str:
        return f"slf-capture {self.session.root} --rig {self.rig.source} --resume"

    # -- sharpness --------------------------------------------------------------------

    def check_shot(
        self, shot: PlannedShot, image: np.ndarray, metadata: dict, data: bytes, records: dict
    ) -> dict:
        """The new keys of the shot's record; pauses the run (after keeping the photo in
        ``capture/rejected/``) when it is blurred against the median of the shots before.

        ``data`` is the encoded PNG of ``image``.
        """
        c = self.config
        score, object_px = sharpness(image, metadata, c)
        earlier = [r["sharpness"] for i, r in sorted(records.items()) if "sharpness" in r]
        keys: dict = {"sharpness": round(score, 5), "sharpness_ratio": None}
        if len(earlier) < c.blur_min_shots or c.blur_ratio == 0:
            return keys
        median = float(np.median(earlier))
        ratio = score / median if median > 0 else 1.0
        keys["sharpness_ratio"] = round(ratio, 4)
        if ratio >= c.blur_ratio:
            return keys
        if self.accept and any(r["index"] == shot.index for r in self.rejected):
            return {**keys, "sharpness_accepted": True}
        attempt = 1 + sum(r["index"] == shot.index for r in self.rejected)
        rel = f"capture/rejected/{shot.index:04d}-{attempt}.png"
        write_new_bytes(self.session.path(rel), data)
        rejected = {
            "index": shot.index, "image": rel, "sha256": sha256_bytes(data),
            "reason": "blurred", "sharpness": round(score, 5), "sharpness_median": median,
            "sharpness_ratio": round(ratio, 4), "blur_ratio": c.blur_ratio,
            "object_px": object_px, "camera": metadata, "time_utc": _utc(),
        }  # fmt: skip
        append_jsonl(self.session.path(REJECTED), rejected)
        self.rejected.append(rejected)
        raise _paused(
            f"capture paused at shot {shot.index} ({len(records)} of {len(self.plan.shots)} "
            f"shots recorded): shot {shot.index} looks blurred: its sharpness {score:.3g} is "
            f"{ratio:.2f} of the median {median:.3g} of the {len(earlier)} shots before it "
            f"(checks.blur_ratio = {c.blur_ratio}). The photo is kept in "
            f"{self.session.path(rel)}, not recorded; resuming retakes shot {shot.index}. "
            "Check the focus (manual focus, lens not knocked) and vibration (the axes' "
            "settle_s); if that photo is sharp and the view just has little fine detail, "
            "resume with --accept-checks, or use a lower checks.blur_ratio in a new "
            f"session. Nothing captured is lost; continue with: {self._resume_hint()}"
        )

    # -- repeated pose ----------------------------------------------------------------

    def before_shot(self, records: dict) -> None:
        """Revisit the first pose once at the start of a resumed run."""
        if self.resuming and 0 in records:
            self.resuming = False
            self._revisit(records, "resume")

    def after_shot(self, records: dict) -> None:
        """Revisit the first pose after every ``checks.revisit_every`` shots."""
        self.since_revisit += 1
        every = self.config.revisit_every
        if every and self.since_revisit >= every and 0 in records:
            self._revisit(records, f"every {every} shots")

    def _photograph_first_pose(self, records: dict) -> tuple[np.ndarray, dict, dict]:
        first = self.plan.shots[0]
        names = list(first.axes_deg)
        devices = self.devices
        try:
            devices.begin_shot(None, records)
            devices.move_together({n: math.radians(first.axes_deg[n]) for n in names})
            self.settle(names)
            read_deg = {n: round(math.degrees(devices.axes[n].position()), 6) for n in names}
            image, metadata = devices.camera.capture()
        except RigError as exc:
            raise _paused(
                f"capture paused at the revisit of shot 0's pose ({len(records)} of "
                f"{len(self.plan.shots)} shots recorded): {exc}. Nothing captured is lost; "
                f"fix the cause, then continue with: {self._resume_hint()}"
            ) from exc
        return image, metadata, read_deg

    def _reference(self, records: dict) -> tuple[str, np.ndarray]:
        accepted = [r for r in self.revisits if r.get("reference")]
        rel = accepted[-1]["image"] if accepted else records[0]["image"]
        bgr = cv2.imread(str(self.session.path(rel)), cv2.IMREAD_UNCHANGED)
        if bgr is None:
            raise _paused(f"{self.session.path(rel)}: cannot read the revisit's reference")
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        encoding = "linear16" if rgb.dtype == np.uint16 else "srgb8"
        return rel, _levels(rgb, {"encoding": encoding, **records[0].get("camera", {})})

    def _revisit(self, records: dict, reason: str) -> None:
        from ._run import _encode_png  # the shots' own PNG encoding

        self.since_revisit = 0
        image, metadata, read_deg = self._photograph_first_pose(records)
        ref_rel, reference = self._reference(records)
        found = compare_views(reference, _levels(image, metadata), self.config)
        c = self.config
        ok = found["shift_norm_px"] <= c.revisit_max_shift_px and (
            found["difference"] <= c.revisit_max_difference
        )
        data = _encode_png(image)
        rel = f"capture/revisits/{len(self.revisits):03d}.png"
        write_new_bytes(self.session.path(rel), data)
        new_reference = not ok and self.accept and reason == "resume"
        record = {
            "revisit": len(self.revisits), "image": rel, "sha256": sha256_bytes(data),
            "reason": reason, "shots_recorded": len(records), "last_shot": max(records),
            "axes_deg": read_deg, "compared_with": ref_rel, **found, "ok": ok,
            "reference": new_reference, "camera": metadata, "time_utc": _utc(),
        }  # fmt: skip
        append_jsonl(self.session.path(REVISITS), record)
        self.revisits.append(record)
        if ok or new_reference:
            return
        dx, dy = found["shift_px"]
        raise _paused(
            f"capture paused at the revisit of shot 0's pose after shot {max(records)} "
            f"({len(records)} of {len(self.plan.shots)} shots recorded): the object's image "
            f"is shifted by {found['shift_norm_px']:.2f} px (dx {dx:+.2f}, dy {dy:+.2f}; "
            f"checks.revisit_max_shift_px = {c.revisit_max_shift_px}) and differs by "
            f"{found['difference']:.3f} (checks.revisit_max_difference = "
            f"{c.revisit_max_difference}) from {ref_rel}; the revisit is kept in "
            f"{self.session.path(rel)}. An axis lost steps or the object moved on the "
            "platform since the last good revisit (capture/revisits.jsonl): re-home the "
            "axes (restart the controller) and check that the object sits where it did; "
            "the shots since may be off their poses (--force retakes the whole capture, "
            "the old one moved to superseded/; --accept-checks keeps them and makes the "
            f"next revisit the reference). Nothing captured is lost; continue with: "
            f"{self._resume_hint()}"
        )


def checks_summary(session: Session) -> dict:
    """The checks' counts for the capture's summary: rejected photos and revisits."""
    found = {}
    for rel in (REJECTED, REVISITS):
        path = session.path(rel)
        found[rel] = read_jsonl(path)[0] if path.exists() else []
    revisits = found[REVISITS]
    return {
        "rejected_shots": len(found[REJECTED]),
        "revisits": len(revisits),
        "revisit_max_shift_px": max((r["shift_norm_px"] for r in revisits), default=None),
    }
