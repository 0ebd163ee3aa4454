"""Exposure brackets and their merge to linear radiance, and the linear PNG format.

Why: one exposure of a glossy object under fixed lights clips its highlights and loses
its shadows in noise. A bracket (``[camera.bracket]``: ``count`` exposures ``stops``
apart around the locked one) records both; with the camera's calibrated response
(``calibrate-response``, :mod:`capture._response`) the exposures merge into one linear
image that the estimate reads without any sRGB decoding.

Files of shot N (``capture/images/``): ``NNNN.png``, the locked exposure as before (what
older readers and the feature matching read); ``NNNN-e-2.png``, ``NNNN-e+2.png``, ...
the other exposures, as the camera gave them; ``NNNN-hdr.png``, the merge (when a
response is known). The shot record lists them in ``"bracket"`` and ``"hdr"``.

A linear PNG is a 16-bit RGB PNG with a ``tEXt`` chunk ``slf-linear`` holding
``{"scale": S}``: the linear value is ``stored / 65535 * S``, 1.0 being the white of the
locked exposure (the 8-bit path's white, so linear photos and decoded 8-bit photos are
on one scale). A camera's linear16 raw photo is stored the same way
(``S = 65535 / white_level``).
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from rigs import RigError

from ._atomic import sha256_bytes, sha256_file, write_new_bytes
from ._errors import CaptureError

__all__ = [
    "Bracket",
    "Response",
    "bracket_files",
    "bracket_stops",
    "encode_linear_png",
    "linear_images",
    "merge_exposures",
    "read_linear_png",
    "read_photo8",
    "store_original",
    "take_original",
    "read_response",
    "take_bracket",
    "verify_bracket",
    "write_bracket",
]

LINEAR_KEY = b"slf-linear"
RESPONSE_FILE = "capture/response.json"
HDR_INDEX = "capture/hdr.json"  # calibrate-response's merges of an unmerged capture
# The merge trusts an 8-bit level fully from RAMP levels away from 0 and 255.
RAMP = 16.0


def bracket_stops(config) -> list[float]:
    """The exposures of a bracket, in stops from the locked one, shortest first.

    ``count = 3, stops = 2`` gives ``[-2, 0, 2]``."""
    half = (config.count - 1) // 2
    return [float(k * config.stops) for k in range(-half, half + 1)]


@dataclass(frozen=True)
class Bracket:
    """The exposures of one pose: ``shots`` a list of (stops, image, metadata);
    ``originals`` the camera's own files by stops (:func:`take_original`)."""

    shots: list
    originals: dict = field(default_factory=dict)

    @property
    def locked(self) -> tuple[np.ndarray, dict]:
        """The locked exposure's (image, metadata): the shot's ``"image"``."""
        for stops, image, metadata in self.shots:
            if stops == 0:
                return image, metadata
        raise AssertionError("a bracket always holds its locked exposure")  # odd counts only


def take_bracket(camera, config) -> Bracket:
    """Every exposure of a bracket at the present pose (``camera.capture(exposure_stops=)``).

    Raises
    ------
    RigError
        From the camera (one that cannot bracket names ``exposure_stops``).
    """
    shots, originals = [], {}
    for stops in bracket_stops(config):
        try:
            image, metadata = camera.capture(exposure_stops=stops)
        except TypeError as exc:  # a driver from before the bracketing contract
            if "exposure_stops" not in str(exc):
                raise
            raise RigError(
                f"camera {type(camera).__name__}: setting exposure_stops: this camera cannot "
                "bracket; remove [camera.bracket] from the rig file"
            ) from None
        shots.append((stops, image, metadata))
        originals[stops] = take_original(camera)
    return Bracket(shots, originals)


# -- the linear PNG ----------------------------------------------------------------------


def _chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def encode_linear_png(linear: np.ndarray, scale: float, *, keep_nonzero=None) -> bytes:
    """A linear image as a 16-bit PNG with its scale.

    Parameters
    ----------
    linear : (h, w, 3) float
        Linear RGB, 1.0 the locked exposure's white; values above ``scale`` clip.
    scale : float
        The linear value stored as 65535.
    keep_nonzero : (h, w) bool, optional
        Pixels that stay at least 1 (the object is never black; black is backdrop).
    """
    stored = np.clip(np.rint(np.asarray(linear, np.float64) / scale * 65535.0), 0, 65535)
    if keep_nonzero is not None:
        stored = np.where(keep_nonzero[..., None], np.maximum(stored, 1), stored)
    return _tagged_png(stored.astype(np.uint16), scale)


def encode_linear16(image: np.ndarray, metadata: dict) -> bytes:
    """A camera's linear16 photo (``metadata["white_level"]``) as a linear PNG."""
    return _tagged_png(image, 65535.0 / float(metadata["white_level"]))


def _tagged_png(stored: np.ndarray, scale: float) -> bytes:
    """(h, w, 3) uint16 RGB as a PNG with the ``slf-linear`` text chunk after IHDR."""
    ok, data = cv2.imencode(".png", np.ascontiguousarray(stored[:, :, ::-1]))
    if not ok:
        raise CaptureError("PNG encoding failed")
    raw = data.tobytes()
    text = _chunk(b"tEXt", LINEAR_KEY + b"\0" + json.dumps({"scale": float(scale)}).encode())
    end_of_ihdr = 8 + 8 + 13 + 4  # signature, IHDR's length and type, its data, its CRC
    return raw[:end_of_ihdr] + text + raw[end_of_ihdr:]


def linear_scale(path: str | Path) -> float | None:
    """The scale of a linear PNG, or None for any other file (an 8-bit or sRGB photo)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    offset = 8
    while offset + 8 <= len(head):
        length = int.from_bytes(head[offset : offset + 4], "big")
        kind = head[offset + 4 : offset + 8]
        if kind in (b"IDAT", b"IEND"):
            return None
        if kind == b"tEXt":
            payload = head[offset + 8 : offset + 8 + length]
            key, _, value = payload.partition(b"\0")
            if key == LINEAR_KEY:
                try:
                    return float(json.loads(value)["scale"])
                except (ValueError, KeyError, TypeError):
                    raise CaptureError(
                        f'{path}: tEXt {LINEAR_KEY.decode()}: expected {{"scale": number}}, '
                        f"found {value[:60]!r}"
                    ) from None
        offset += 12 + length
    return None


def read_linear_png(path: str | Path) -> np.ndarray | None:
    """A linear PNG as (h, w, 3) float32 linear RGB, or None when the file is not one."""
    scale = linear_scale(path)
    if scale is None:
        return None
    from rigs import read_image

    image = read_image(path, cv2.IMREAD_UNCHANGED)  # a damaged file: rigs.ImageError
    if image.dtype != np.uint16 or image.ndim != 3:
        raise CaptureError(f"{path}: expected a 16-bit RGB linear PNG, found another image")
    return image[:, :, 2::-1].astype(np.float32) * np.float32(scale / 65535.0)


def read_photo8(path: str | Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """``cv2.imread`` (BGR or grey, 8-bit) that tone-maps a linear PNG: its values,
    clipped at the locked exposure's white, sRGB-encoded to 8 bits, so the feature
    matching and the contact sheet see a linear photo as the 8-bit camera would."""
    linear = read_linear_png(path) if Path(path).suffix.lower() == ".png" else None
    if linear is None:
        from rigs import read_image

        return read_image(path, flags)  # a damaged file: rigs.ImageError, naming it
    from rigs import linear_to_srgb

    bgr = np.rint(linear_to_srgb(linear[:, :, ::-1]) * 255.0).astype(np.uint8)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if flags == cv2.IMREAD_GRAYSCALE else bgr


# -- the response and the merge ----------------------------------------------------------


@dataclass(frozen=True)
class Response:
    """A camera's inverse response: ``inverse[z, c]`` the linear signal (1.0 = white) of
    8-bit level z in channel c; (256, 3) float64, increasing, ``inverse[0] = 0``."""

    inverse: np.ndarray
    method: str = ""

    def to_json(self) -> dict:
        return {
            "schema": 1,
            "method": self.method,
            "normalisation": "inverse[255] = 1: linear 1 is the response's white",
            "inverse": np.round(self.inverse, 8).tolist(),
        }


def read_response(path: str | Path) -> Response:
    """Read a response file (``capture/response.json``).

    Raises
    ------
    CaptureError
        Missing, unreadable, or not 256 increasing levels of 3 channels.
    """
    path = Path(path)
    try:
        return _read_response(str(path), sha256_file(path))
    except FileNotFoundError:
        raise CaptureError(
            f"{path}: response file not found (calibrate-response writes one)"
        ) from None


@lru_cache(maxsize=4)
def _read_response(path: str, sha: str) -> Response:
    try:
        doc = json.loads(Path(path).read_text())
        inverse = np.asarray(doc["inverse"], np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CaptureError(f"{path}: not a response file ({exc})") from None
    if inverse.shape != (256, 3) or not np.all(np.isfinite(inverse)):
        raise CaptureError(
            f"{path}: key 'inverse': expected 256 x 3 numbers, found {inverse.shape}"
        )
    if np.any(np.diff(inverse, axis=0) < 0):
        raise CaptureError(f"{path}: key 'inverse': expected non-decreasing levels")
    return Response(inverse, str(doc.get("method", "")))


def _weight8(levels: np.ndarray) -> np.ndarray:
    """Trust of an 8-bit level: 0 at 0 and 255 (black or clipped), 1 from RAMP inside."""
    z = levels.astype(np.float64)
    return np.clip(np.minimum(z, 255.0 - z) / RAMP, 0.0, 1.0)


def merge_exposures(shots: list, response: Response | None) -> tuple[np.ndarray, float]:
    """Merge a bracket to linear radiance, relative to the locked exposure.

    Each exposure's linear estimate ``g(z) / 2**stops`` is weighted by the trust of its
    level times its exposure (shot noise makes a longer exposure's estimate better in
    proportion); a pixel clipped in every exposure takes the shortest one's value.

    Parameters
    ----------
    shots : list of (stops, image, metadata)
        8-bit images (``response`` needed) or linear16 (``metadata["white_level"]``).
    response : Response or None

    Returns
    -------
    linear : (h, w, 3) float64
    scale : float
        The largest value the bracket can record (``1 / 2**min(stops)``).
    """
    num = den = 0.0
    shortest = min(shots, key=lambda s: s[0])
    for stops, image, metadata in shots:
        t = 2.0**stops
        if image.dtype == np.uint16:
            white = float(metadata["white_level"])
            value = image.astype(np.float64) / white
            weight = np.where(image >= white, 0.0, np.clip(value * 255.0 / RAMP, 0.0, 1.0))
        else:
            if response is None:
                raise CaptureError("an 8-bit bracket needs the camera's response to merge")
            value = response.inverse[image, np.arange(3)]
            weight = _weight8(image)
        # weight * t times the estimate value / t
        num = num + weight * value
        den = den + weight * t
    s_stops, s_image, s_meta = shortest
    fallback = (
        s_image / float(s_meta["white_level"])
        if s_image.dtype == np.uint16
        else response.inverse[s_image, np.arange(3)]
    ) / 2.0**s_stops
    linear = np.where(den > 0, num / np.maximum(den, 1e-300), fallback)
    return linear, 1.0 / 2.0 ** shortest[0]


# -- the files of a bracketed shot ---------------------------------------------------------


def _stops_name(stops: float) -> str:
    return f"{stops:+g}"


def rig_response(rig) -> Response | None:
    """The response the rig file names (``[camera.bracket] response``), or None."""
    bracket = rig.camera.bracket
    if bracket is None or not bracket.response:
        return None
    return read_response(rig.resolve_path(bracket.response))


def write_bracket(session, index: int, bracket: Bracket, rig, image_rel: str) -> dict:
    """Write a bracket's other exposures and, with a response, its merge (new files
    only); the shot record's new keys ``"bracket"`` and ``"hdr"``.

    The locked exposure is the shot's image (``image_rel``), written by the caller."""
    entries = []
    for stops, image, metadata in bracket.shots:
        if stops == 0:
            rel = image_rel
            sha = sha256_file(session.path(rel))
            kept = {}  # the shot's own original is in the record (capture/_run.py)
        else:
            stem = f"{index:04d}-e{_stops_name(stops)}"
            kept = store_original(session, stem, bracket.originals.get(stops))
            rel = f"capture/images/{stem}.png"
            data = encode_shot_png(image, metadata)
            write_new_bytes(session.path(rel), data)
            sha = sha256_bytes(data)
        entries.append({
            "image": rel,
            "sha256": sha,
            "exposure_s": metadata.get("exposure_s"),
            "exposure_stops": stops,
            **kept,
        })  # fmt: skip
    out: dict = {"bracket": entries}
    response = rig_response(rig)
    raw = all(image.dtype == np.uint16 for _, image, _ in bracket.shots)
    if response is not None or raw:
        linear, scale = merge_exposures(bracket.shots, response)
        covered = np.any(bracket.locked[0] > 0, axis=2)
        data = encode_linear_png(linear, scale, keep_nonzero=covered)
        rel = f"capture/images/{index:04d}-hdr.png"
        write_new_bytes(session.path(rel), data)
        out["hdr"] = {
            "image": rel,
            "sha256": sha256_bytes(data),
            "scale": scale,
            "response": response.method if response is not None else "linear16",
        }
    return out


def encode_shot_png(image: np.ndarray, metadata: dict) -> bytes:
    """A photo as the capture stores it: 8-bit PNG, or a linear PNG for linear16."""
    if metadata.get("encoding") == "linear16":
        return encode_linear16(image, metadata)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise CaptureError("PNG encoding failed")
    return data.tobytes()


def bracket_files(record: dict) -> list[str]:
    """The files of a shot record besides its ``"image"``: other exposures, the merge,
    the camera's original files (``"original"``, :func:`store_original`)."""
    return [e["image"] for e in _extra_entries(record)]


def _extra_entries(record: dict) -> list[dict]:
    entries = [e for e in record.get("bracket", ()) if e["image"] != record["image"]]
    entries += [record["hdr"]] if "hdr" in record else []
    originals = [record, *record.get("bracket", ())]
    entries += [r["original"] for r in originals if "original" in r]
    seen, out = set(), []
    for entry in entries:  # the locked exposure's original is listed twice
        if entry["image"] not in seen:
            seen.add(entry["image"])
            out.append(entry)
    return out


def take_original(camera) -> tuple[str, bytes] | None:
    """The camera's own file of the photo just taken, where the driver keeps one
    (``camera.take_original()``: gphoto2's RAW or JPEG as downloaded), else None."""
    take = getattr(camera, "take_original", None)
    return take() if take is not None else None


def store_original(session, stem: str, original: tuple[str, bytes] | None) -> dict:
    """Keep a photo's original file (:func:`take_original`) at
    ``capture/originals/<stem><suffix>`` (a new file, never over one); the record's
    ``{"original": {"image", "sha256"}}``, or {} without one. The decoded photo is what
    the stages read; the original is the capture's archive of what the camera made."""
    if original is None:
        return {}
    suffix, data = original
    rel = f"capture/originals/{stem}{suffix}"
    write_new_bytes(session.path(rel), data)
    return {"original": {"image": rel, "sha256": sha256_bytes(data)}}


def verify_bracket(session, record: dict, jsonl: Path) -> None:
    """Every bracket file and original of a record present with its recorded hash (at
    resume)."""
    for entry in _extra_entries(record):
        file = session.path(entry["image"])
        if not file.exists() or sha256_file(file) != entry["sha256"]:
            raise CaptureError(
                f"{jsonl}: index {record['index']}: {entry['image']} is missing or differs "
                f"from its recorded hash {entry['sha256'][:19]}...; the captured file was "
                "changed after capture. Restore it from a backup, or start a new session folder"
            )


def linear_images(session, images: list[str]) -> list[str]:
    """The photos the estimate reads: each shot's merge where it has one (the capture's,
    ``"hdr"`` in its record; else ``calibrate-response``'s, in ``capture/hdr.json``),
    else the image itself (8-bit, decoded from sRGB; or a linear PNG, read as it is)."""
    from ._atomic import read_jsonl

    path = session.path("capture/shots.jsonl")
    if not path.exists():
        return list(images)
    records = read_jsonl(path)[0]
    merged = {r["image"]: r["hdr"]["image"] for r in records if "hdr" in r}
    index = session.path(HDR_INDEX)
    if index.exists():
        later = {int(e["index"]): e["image"] for e in json.loads(index.read_text())["shots"]}
        for r in records:
            if "hdr" not in r and int(r["index"]) in later:
                merged[r["image"]] = later[int(r["index"])]
    return [merged.get(image, image) for image in images]


def merge_session(session, brackets: list, stops: list[float], records: list, response,
                  response_sha256: str) -> list[str]:  # fmt: skip
    """Merge the bracketed shots a capture left unmerged (no response was known then)
    into ``capture/hdr/NNNN.png``, indexed by ``capture/hdr.json``.

    These are derived from the captured exposures, never captured themselves: a later
    calibration replaces them all together (the exposures are untouched).

    Parameters
    ----------
    brackets : list of (p, h, w, 3) uint8, one per record
    stops : the p exposures' stops
    records : the shot records, in the order of ``brackets``
    response : Response
    response_sha256 : str, the response file's hash, recorded in the index

    Returns
    -------
    list of str, the files written (relative to the session); empty when every shot was
    merged by the capture.
    """
    from ._atomic import atomic_write_files

    items, entries = [], []
    for stack, record in zip(brackets, records, strict=True):
        if "hdr" in record:
            continue
        shots = [(s, im, {}) for s, im in zip(stops, stack, strict=True)]
        linear, scale = merge_exposures(shots, response)
        covered = np.any(stack[len(stack) // 2] > 0, axis=2)
        data = encode_linear_png(linear, scale, keep_nonzero=covered)
        rel = f"capture/hdr/{int(record['index']):04d}.png"
        items.append((session.path(rel), data))
        entries.append({"index": int(record["index"]), "image": rel,
                        "sha256": sha256_bytes(data), "scale": scale})  # fmt: skip
    if not items:
        return []
    doc = {"schema": 1, "response_sha256": response_sha256, "shots": entries}
    items.append((session.path(HDR_INDEX), (json.dumps(doc, indent=1) + "\n").encode()))
    atomic_write_files(items)
    return [e["image"] for e in entries] + [HDR_INDEX]
