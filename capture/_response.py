"""The camera's response from bracketed photos of a static scene (``calibrate-response``).

Why: an 8-bit camera's levels are not linear in light (a JPEG pipeline's tone curve,
not exactly sRGB), so exposures can only be merged, and photos only be read as
radiance, through the inverse of its response. Each pose of a bracketed session sees one
static scene at several known exposure ratios, which is what Debevec and Malik (1997)
recover the response from.

Three solvers (``--method``):

- ``wls`` (shipped default): our own Debevec-Malik weighted least squares, the log
  inverse response ``g(z)`` and every sample's log irradiance at once, a hat weight
  over the levels, a second-difference smoothness term of weight ``--smoothness``; the
  samples are stratified over the locked exposure's levels (every level represented),
  from every pose's object pixels (never the black backdrop);
- ``opencv-debevec``: ``cv2.createCalibrateDebevec`` on a mosaic of the poses' object
  crops (one image per exposure, so its samples fall on the scene);
- ``opencv-robertson``: ``cv2.createCalibrateRobertson`` on the same mosaic.

Every curve is normalised so that ``inverse[255] = 1``: linear 1 is the response's white,
which is the 8-bit white of the locked exposure (the scale of every linear photo). The
benchmark ``tests/bench/bench_hdr.py`` measures all three against the simulated curve.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ._atomic import atomic_write_json, read_jsonl, sha256_file
from ._errors import CaptureError
from ._hdr import RESPONSE_FILE, Response, merge_session

__all__ = ["calibrate_response", "read_brackets", "run_calibrate_response"]

METHODS = ("wls", "opencv-debevec", "opencv-robertson")


def _hat(z: np.ndarray) -> np.ndarray:
    """Debevec and Malik's weight: 0 at levels 0 and 255, largest mid-range."""
    z = np.asarray(z, np.float64)
    return np.minimum(z, 255.0 - z)


def sample_pixels(brackets: list, num_samples: int, seed: int = 0) -> np.ndarray:
    """Sample levels for the solver, stratified over the locked exposure's grey level.

    Parameters
    ----------
    brackets : list of (p, h, w, 3) uint8
        Per pose, its exposures (shortest first).

    Returns
    -------
    (n, p, 3) uint8
    """
    rng = np.random.default_rng(seed)
    pools = []
    for stack in brackets:
        locked = stack[len(stack) // 2]
        obj = np.flatnonzero(locked.max(axis=2).ravel() > 0)
        pools.append((stack.reshape(len(stack), -1, 3)[:, obj], locked.reshape(-1, 3)[obj]))
    values = np.concatenate([p[0] for p in pools], axis=1)  # (p, m, 3)
    grey = np.concatenate([p[1] for p in pools], axis=0).mean(axis=1)
    per_level = max(1, num_samples // 64)
    picks = []
    for lo in range(0, 256, 4):  # 64 bins of 4 levels
        members = np.flatnonzero((grey >= lo) & (grey < lo + 4))
        if len(members):
            picks.append(rng.choice(members, min(per_level, len(members)), replace=False))
    if not picks:
        raise CaptureError("response calibration: no object pixels in the photos")
    return np.transpose(values[:, np.concatenate(picks)], (1, 0, 2))


def solve_wls(levels: np.ndarray, log_t: np.ndarray, smoothness: float) -> np.ndarray:
    """Debevec-Malik: the log inverse response of one channel.

    Minimises ``sum_ij w(z_ij)^2 (g(z_ij) - ln E_i - ln t_j)^2 + smoothness^2
    sum_z w(z)^2 (g - ln)''(z)^2`` with ``g(128) = 0``. Each sample's ``ln E_i`` is eliminated in
    closed form (its weighted mean), which leaves a 256 x 256 system in g whatever the
    number of samples.

    Parameters
    ----------
    levels : (n, p) int, the n samples' levels in the p exposures
    log_t : (p,) float, natural log of the exposure times (relative)
    smoothness : float
        Weight of the second differences of g (lambda).

    Returns
    -------
    (256,) float64, g(z) = ln inverse(z), up to a constant
    """
    levels = levels[_hat(levels).sum(axis=1) > 0]  # a sample clipped everywhere says nothing
    n, p = levels.shape
    w2 = _hat(levels) ** 2  # (n, p)
    # Q_i = W - w w^T / sum(w), W = diag(w): the residual's projection once ln E_i is
    # at its optimum; the normal equations gather S_i^T Q_i S_i and S_i^T Q_i ln t.
    q = -w2[:, :, None] * w2[:, None, :] / w2.sum(axis=1)[:, None, None]
    q[:, np.arange(p), np.arange(p)] += w2
    normal = np.zeros((256, 256))
    rhs = np.zeros(256)
    for j in range(p):
        for k in range(p):
            np.add.at(normal, (levels[:, j], levels[:, k]), q[:, j, k])
        np.add.at(rhs, levels[:, j], q[:, j, :] @ log_t)
    k = np.arange(1, 255)
    smooth = np.zeros((254, 256))
    ws = smoothness * _hat(k)
    smooth[k - 1, k - 1], smooth[k - 1, k], smooth[k - 1, k + 1] = ws, -2 * ws, ws
    normal += smooth.T @ smooth
    # The smoothness acts on g(z) - ln z: an inverse response with a linear toe (every
    # camera's near black, as sRGB's) has g = ln z + const there, whose curvature a
    # plain smoothness term flattens (+4 % at level 13 with lambda 600, measured).
    prior = np.log(np.maximum(np.arange(256), 0.5))
    rhs += smooth.T @ (smooth @ prior)
    normal[128, 128] += 1.0  # g(128) = 0
    return np.linalg.solve(normal, rhs)


def _normalised(inverse: np.ndarray, method: str) -> Response:
    """``inverse`` (256, 3) made increasing from 0, scaled to 1 at level 255; levels the
    solver left undefined (OpenCV's Robertson: levels no pixel has) interpolated."""
    inverse = np.array(inverse, np.float64)
    z = np.arange(256)
    for c in range(3):
        ok = np.isfinite(inverse[:, c])
        inverse[:, c] = np.interp(z, z[ok], inverse[ok, c])
    inverse = np.maximum.accumulate(np.maximum(inverse, 0.0), axis=0)
    inverse[0] = 0.0
    return Response(inverse / inverse[255], method)


def _mosaic(brackets: list) -> list[np.ndarray]:
    """One image per exposure: the poses' object crops side by side (BGR)."""
    crops = []
    for stack in brackets:
        mask = stack[len(stack) // 2].max(axis=2) > 0
        ys, xs = np.nonzero(mask)
        crops.append(stack[:, ys.min() : ys.max() + 1, xs.min() : xs.max() + 1])
    height = max(c.shape[1] for c in crops)
    padded = [np.pad(c, ((0, 0), (0, height - c.shape[1]), (0, 0), (0, 0))) for c in crops]
    wide = np.concatenate(padded, axis=2)
    return [np.ascontiguousarray(wide[j][:, :, ::-1]) for j in range(len(wide))]


def calibrate_response(
    brackets: list,
    stops: list[float],
    *,
    method: str = "wls",
    smoothness: float = 1000.0,
    num_samples: int = 20000,
    seed: int = 0,
) -> Response:
    """The camera's inverse response from bracketed photos of static scenes.

    Parameters
    ----------
    brackets : list of (p, h, w, 3) uint8 RGB
        Per pose, its p exposures, in the order of ``stops``.
    stops : list of p floats
        Each exposure's stops from the locked one (exposure time ratio 2**stops).
    method : "wls", "opencv-debevec" or "opencv-robertson"
    smoothness : float
        wls: lambda; opencv-debevec: its lambda.
    num_samples : int
        wls: pixels sampled; opencv-debevec: its sample count.

    Returns
    -------
    Response
    """
    times = 2.0 ** np.asarray(stops, np.float64)
    if method == "wls":
        levels = sample_pixels(brackets, num_samples, seed)
        g = np.stack([solve_wls(levels[:, :, c], np.log(times), smoothness) for c in range(3)], 1)
        return _normalised(np.exp(g), method)
    images = _mosaic(brackets)
    t32 = times.astype(np.float32)
    if method == "opencv-debevec":
        solver = cv2.createCalibrateDebevec(samples=num_samples, lambda_=smoothness, random=True)
    elif method == "opencv-robertson":
        solver = cv2.createCalibrateRobertson()
    else:
        raise CaptureError(f"method: expected one of {', '.join(METHODS)}, found {method!r}")
    curve = solver.process(images, t32).reshape(256, 3)[:, ::-1].astype(np.float64)
    return _normalised(curve, method)


def read_brackets(session, *, with_records: bool = False) -> tuple:
    """A session's bracketed shots as (brackets, stops, shot indices) (and their records
    with ``with_records``).

    Raises
    ------
    CaptureError
        No shots, shots without a bracket, fewer than 2 exposures, brackets that differ,
        photos that are not 8-bit.
    """
    shots_path = session.path("capture/shots.jsonl")
    if not shots_path.exists():
        raise CaptureError(f"{shots_path}: no shots; capture bracketed photos first")
    records = read_jsonl(shots_path)[0]
    if not records:
        raise CaptureError(f"{shots_path}: no shots; capture bracketed photos first")
    plain = [r["index"] for r in records if "bracket" not in r]
    if plain:
        raise CaptureError(
            f"{shots_path}: shots {plain[:8]} are not bracketed (no 'bracket' key); "
            "calibrate-response needs a capture with a [camera.bracket] table"
        )
    stops = [float(e["exposure_stops"]) for e in records[0]["bracket"]]
    if len(stops) < 2:
        raise CaptureError(
            f"{shots_path}: the brackets hold {len(stops)} exposure; calibrate-response "
            "needs at least 2 (set [camera.bracket] count = 3 or more)"
        )
    brackets = []
    for record in records:
        here = [float(e["exposure_stops"]) for e in record["bracket"]]
        if here != stops:
            raise CaptureError(
                f"{shots_path}: index {record['index']}: exposures {here} stops, expected "
                f"{stops} as the first shot's"
            )
        stack = []
        for entry in record["bracket"]:
            path = session.path(entry["image"])
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None or image.dtype != np.uint8 or image.ndim != 3:
                raise CaptureError(
                    f"{path}: expected an 8-bit RGB photo (a linear camera needs no response), "
                    f"found {'nothing readable' if image is None else image.dtype}"
                )
            stack.append(image[:, :, ::-1])
        brackets.append(np.stack(stack))
    indices = [int(r["index"]) for r in records]
    return (brackets, stops, indices, records) if with_records else (brackets, stops, indices)


def run_calibrate_response(session_root: str | Path, config, *, force: bool = False):
    """Calibrate the response from the session's brackets; write ``capture/response.json``
    and merge the brackets the capture left unmerged (``capture/hdr/``, ``capture/hdr.json``;
    the estimate reads those merges)."""
    from ._session import Session, StageOutput, code_version, run_stage

    session = Session.open(session_root)
    shots_path = session.path("capture/shots.jsonl")
    if not shots_path.exists():
        raise CaptureError(f"{shots_path}: no shots; capture bracketed photos first")
    settings = {"method": config.method, "smoothness": config.smoothness,
                "samples": config.samples}  # fmt: skip

    def body() -> StageOutput:
        brackets, stops, used, records = read_brackets(session, with_records=True)
        response = calibrate_response(
            brackets, stops, method=config.method, smoothness=config.smoothness,
            num_samples=config.samples,
        )  # fmt: skip
        document = response.to_json()
        document.update(stops=stops, shots_used=used,
                        shots_sha256=sha256_file(shots_path))  # fmt: skip
        atomic_write_json(session.path(RESPONSE_FILE), document)
        # The capture knew no response: its brackets are merged here (capture/hdr/).
        merged = merge_session(session, brackets, stops, records, response,
                               sha256_file(session.path(RESPONSE_FILE)))  # fmt: skip
        mid = response.inverse[128]
        summary = {"method": config.method, "shots": len(used), "exposures": len(stops),
                   "merged": max(len(merged) - 1, 0),
                   "inverse_128": [round(float(v), 4) for v in mid]}  # fmt: skip
        return StageOutput(outputs=[RESPONSE_FILE, *merged], summary=summary)

    return run_stage(
        session, "calibrate-response", settings, ["capture/shots.jsonl"], body, force=force,
        code_version=code_version("rigs", "capture"),
    )  # fmt: skip
