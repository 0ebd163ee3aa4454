"""High dynamic range on a glossy simulated world: one exposure against a bracket against
an ideal camera, and the calibrated response against the simulated one.

The world is ``rigs/sim.toml`` (the gold-paint blob: glossy gold patches) with the
sensor model on (``[sim.sensor]``), the gloss's roughness raised from 0.25 to 0.7 (at
0.25 the highlights' peaks reach 170 times the 98th percentile of the object's radiance,
beyond any 3-exposure bracket; at 0.55, 8 times, which the second world of the table
shows; at 0.7 they stay within the bracket's 4 x white) and ``camera.exposure`` raised
until the highlights clip at the locked exposure (the fraction of the object's pixels at 8-bit
255 in some channel is measured and reported, and the fraction whose exact radiance is
beyond the bracket's reach). Four captures of the same poses and seed:

- calibration: 5 exposures 1 stop apart at each of 6 poses, then ``calibrate-response``
  (each solver, against the simulated curve over the middle 90 % of the levels, after
  each curve's own normalisation ``inverse[255] = 1``: the scale the merge uses);
- single: the locked exposure alone, linearised with the calibrated response
  (``[camera.bracket] count = 1``);
- bracket: 3 exposures 2 stops apart, merged with the calibrated response;
- ideal: a raw sensor that never saturates (``saturate = false``): linear photos with
  the same shot and read noise and 4 bits of headroom above white.

Each is estimated on the true geometry with the same settings, and scored at the same
held-out poses against the exact radiance in linear light, unclipped
(``psnr_truth_linear_db``, peak 1.0 = the locked exposure's white), so that a clipped
highlight counts as the error it is, and after the tone maps sRGB(x / C), C = 4 and 16
(:func:`hdr_scores`), which weigh errors more evenly over the range than linear light,
where the few pixels far above white dominate; the 8-bit ``psnr_truth_db`` (which clips
the reference too) is reported beside them. Writes ``hdr.csv``, ``hdr_response.csv`` and
``hdr.md``; the sessions go to ``bench-results/work/hdr/``.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

# The benchmark's size; the test (tests/capture/test_hdr.py) runs a smaller one.
BENCH = {"width": "320", "height": "240", "fx": "700.0", "fy": "700.0", "cx": "159.5",
         "cy": "119.5", "object_triangles": "8000", "num_shots": "40"}  # fmt: skip
# The world: a gloss whose highlights a 3-exposure bracket 2 stops apart spans (peaks
# under 4 x white), exposed so that over 2 % of the object's pixels clip.
EXPOSURE = 2.3  # camera.exposure
ROUGHNESS = 0.7  # [sim.material]
# A sharper gloss, whose peaks (8 x the 98th percentile) go beyond the bracket's reach.
SHARPER = {"roughness": "0.55", "exposure": "2.6"}
CALIB_SHOTS = 6
SENSOR = "[sim.sensor]\nexposure_s = 0.01\nfull_well_e = 20000.0\nread_noise_e = 5.0\n"
ESTIMATE = {"method": "pfa", "geometry": "ground-truth", "base_faces": 200, "levels": 3,
            "spacing_px": 2.0, "heldout_every": 4, "workers": 1, "gather_cache": False}  # fmt: skip
CASES = ("single", "bracket", "ideal")
CEILINGS = (1, 4, 16)


def _rig_text(size: dict, *, bracket: str = "", sensor: str = SENSOR, shots=None) -> str:
    from tests.conftest import rig_text

    values = dict(size)
    if shots is not None:
        values["num_shots"] = str(shots)
    roughness = values.pop("roughness", f"{ROUGHNESS}")
    exposure = values.pop("exposure", f"{EXPOSURE}")
    text = rig_text("sim.toml", **values, roughness=roughness)
    # camera.exposure is not in the shipped file: add it (and the bracket) to [camera].
    camera = f"exposure = {exposure}\n" + (f"\n[camera.bracket]\n{bracket}" if bracket else "")
    text = text.replace("\n[scanner]", f"\n{camera}\n[scanner]", 1)
    return text + "\n" + sensor


def capture_case(folder: Path, name: str, size: dict, response: Path | None = None) -> Path:
    """Capture one case into ``folder/name/session`` (once); the session's path."""
    from capture import CaptureConfig, run_capture, sha256_file
    from rigs import load_rig

    session = folder / name / "session"
    ref = f'response = "{response}"\n' if response is not None else ""
    if name == "calibration":
        text = _rig_text(size, bracket="count = 5\nstops = 1.0\n", shots=CALIB_SHOTS)
    elif name == "single":
        text = _rig_text(size, bracket="count = 1\n" + ref)
    elif name == "bracket":
        text = _rig_text(size, bracket="count = 3\nstops = 2.0\n" + ref)
    else:
        text = _rig_text(size, sensor=SENSOR + "raw = true\nsaturate = false\n")
    # Reused while the rig file and the response it merged with are the same (the
    # simulator is deterministic).
    stamp = folder / name / "response.sha256"
    merged_with = sha256_file(response) if response is not None else "none"
    rig = folder / name / "rig.toml"
    if (session / "ground_truth" / "cameras.json").is_file() and stamp.is_file():
        if stamp.read_text() == merged_with and rig.read_text() == text:
            return session
    shutil.rmtree(folder / name, ignore_errors=True)
    (folder / name).mkdir(parents=True)
    rig.write_text(text)
    run_capture(session, load_rig(rig), CaptureConfig(scans=False))
    stamp.write_text(merged_with)
    return session


def response_errors(session: Path, method: str) -> dict:
    """Calibrate with ``method``; its largest and RMS relative error (%) against the
    simulated curve over the middle 90 % of the levels (13..242), all channels."""
    from capture import Session, calibrate_response
    from capture._response import read_brackets
    from rigs import load_rig
    from rigs.sim._sensor import response_inverse

    brackets, stops, _ = read_brackets(Session.open(session))
    k = load_rig(session / "rig.toml").sim.sensor.response_k
    samples = 1000 if method == "opencv-debevec" else 20000
    smoothness = 100.0 if method == "opencv-debevec" else 1000.0
    t0 = time.perf_counter()
    response = calibrate_response(
        brackets, stops, method=method, smoothness=smoothness, num_samples=samples
    )
    seconds = time.perf_counter() - t0
    z = np.arange(13, 243)
    truth = response_inverse(z / 255.0, k)[:, None]
    rel = np.abs(response.inverse[z] / truth - 1.0) * 100.0
    return {"method": method, "max_err_pct": round(float(rel.max()), 3),
            "rms_err_pct": round(float(np.sqrt(np.mean(rel**2))), 3),
            "seconds": round(seconds, 2)}  # fmt: skip


def clipped_fraction(session: Path) -> tuple[float, float]:
    """Percentages of the object's pixels (true outline, every shot): at 255 in some
    channel of the locked exposure's photo, and with an exact radiance above 4 times the
    locked white in some channel (beyond the reach of a bracket 2 stops down)."""
    import cv2

    from capture import Session
    from estimate._stages import _truth_camera
    from reconstruct import read_cameras

    s = Session.open(session)
    cameras, _, shots, _ = read_cameras(s, "ground_truth/cameras.json")
    truth, linear = _truth_camera(s)
    records = {json.loads(line)["index"]: json.loads(line) for line in
               (session / "capture" / "shots.jsonl").read_text().splitlines()}  # fmt: skip
    clipped = beyond = total = 0
    for (intrinsics, _), shot in zip(cameras, shots, strict=True):
        image = cv2.imread(str(s.path(records[shot]["image"])), cv2.IMREAD_UNCHANGED)
        _, mask = truth(shot, intrinsics)
        clipped += int(np.sum((image.max(axis=2) == 255) & mask))
        beyond += int(np.sum((linear(shot, intrinsics).max(axis=2) > 4.0) & mask))
        total += int(mask.sum())
    return 100.0 * clipped / total, 100.0 * beyond / total


def estimate_case(session: Path) -> dict:
    """Estimate on the true geometry; its report, with the tone-mapped scores added."""
    from capture import Session
    from estimate import EstimateConfig, run_estimate

    s = Session.open(session)
    result = run_estimate(s, EstimateConfig(**ESTIMATE), force=True)
    report = json.loads((session / "estimate" / result.summary["run"] / "report.json").read_text())
    report.update(hdr_scores(s, result.summary["run"], report))
    return report


def _tone(linear: np.ndarray, ceiling: float) -> np.ndarray:
    """sRGB encoding (float, unrounded) of radiance over ``ceiling`` times white."""
    from rigs import linear_to_srgb

    return linear_to_srgb(np.asarray(linear, np.float64) / ceiling)


def hdr_scores(session, run: str, report: dict) -> dict:
    """PSNR against the exact radiance at the report's held-out views, over the pixels
    ``psnr_truth_db`` counts, after the tone map ``sRGB(x / C)`` for C = 1 (what an 8-bit
    camera shows), 4 (the bracket's reach, 2 stops above white) and 16 (the ideal
    camera's): peak 1, unrounded."""
    from estimate import interior_mask
    from estimate._stages import _truth_camera
    from reconstruct import read_cameras
    from render import SlfScene
    from render._views import find_slf

    _, slf = find_slf(session, run)
    scene = SlfScene.load(slf)
    cameras, _, shots, _ = read_cameras(session, "ground_truth/cameras.json")
    truth8, linear = _truth_camera(session)
    sums = {c: 0.0 for c in CEILINGS}
    count = 0
    for view in report["views"]:
        intrinsics, world_from_cam = cameras[shots.index(view["shot"])]
        frame = scene.render(intrinsics, world_from_cam, None)
        _, truth_mask = truth8(view["shot"], intrinsics)
        both = interior_mask(frame.object_mask) & truth_mask
        exact = linear(view["shot"], intrinsics)[both]
        for c in CEILINGS:
            sums[c] += float(np.sum((_tone(frame.linear[both], c) - _tone(exact, c)) ** 2)) / 3
        count += int(both.sum())
    return {f"psnr_tone{c}_db": round(float(10 * np.log10(count / sums[c])), 3) for c in CEILINGS}


SOLVERS = ("wls", "opencv-debevec", "opencv-robertson")


def measure(folder: Path, size: dict, methods=SOLVERS) -> dict:
    """Every case at ``size``: the response errors of ``methods``, the clipped fraction,
    the table."""
    from capture import ResponseConfig, run_calibrate_response

    folder.mkdir(parents=True, exist_ok=True)
    calib = capture_case(folder, "calibration", size)
    responses = [response_errors(calib, m) for m in methods]
    run_calibrate_response(calib, ResponseConfig(), force=True)
    response = (calib / "capture" / "response.json").resolve()
    rows = []
    for name in CASES:
        session = capture_case(folder, name, size, response)
        summary = estimate_case(session)
        rows.append({
            "case": name,
            "psnr_truth_linear_db": summary["psnr_truth_linear_db"],
            "psnr_truth_8bit_db": summary["psnr_truth_db"],
            **{f"psnr_tone{c}_db": summary[f"psnr_tone{c}_db"] for c in CEILINGS},
            "psnr_heldout_db": summary["psnr_heldout_db"],
            "photos": summary["num_photos_used"],
            "seconds": summary["seconds"]["total_s"],
            "heldout": summary["num_heldout_rendered"],
        })  # fmt: skip
    clipped, beyond = clipped_fraction(folder / "single" / "session")
    return {"clipped_pct": round(clipped, 2), "beyond_bracket_pct": round(beyond, 3),
            "responses": responses, "rows": rows}  # fmt: skip


def _markdown(result: dict) -> str:
    rows, lines = result["rows"], []
    ideal = next(r for r in rows if r["case"] == "ideal")
    lines += [f"Object pixels clipped at the locked exposure: {result['clipped_pct']} %; "
              f"with an exact radiance beyond the bracket's reach (4 x white): "
              f"{result['beyond_bracket_pct']} %.", "",
              "Held-out PSNR (dB) against the exact radiance: linear, unclipped (peak = "
              "the locked white); after the tone map sRGB(x / C) for C = 4 and 16; and "
              "the estimate's 8-bit score, whose reference is clipped at white too.", "",
              "| capture | linear | vs ideal | tone C=4 | vs ideal | tone C=16 | vs ideal "
              "| 8-bit (clipped) | photos fitted | held-out views |",
              "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        cells = [r["case"]]
        for key in ("psnr_truth_linear_db", "psnr_tone4_db", "psnr_tone16_db"):
            cells += [f"{r[key]:.2f}", f"{r[key] - ideal[key]:+.2f}"]
        cells += [f"{r['psnr_truth_8bit_db']:.2f}", str(r["photos"]), str(r["heldout"])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Calibrated response against the simulated curve, levels 13-242 (the "
              "middle 90 %), relative error of the inverse response:", "",
              "| response solver | max error (%) | RMS error (%) | seconds |",
              "|---|---|---|---|"]  # fmt: skip
    for r in result["responses"]:
        lines.append(
            f"| {r['method']} | {r['max_err_pct']} | {r['rms_err_pct']} | {r['seconds']} |"
        )
    return "\n".join(lines) + "\n"


def run(out: Path) -> dict:
    worlds = {
        f"roughness {ROUGHNESS}, exposure {EXPOSURE}": measure(out / "work" / "hdr", BENCH),
        f"roughness {SHARPER['roughness']}, exposure {SHARPER['exposure']} (a sharper "
        "gloss)": measure(out / "work" / "hdr-sharper", {**BENCH, **SHARPER}),
    }
    result = next(iter(worlds.values()))
    for name, rows in (("hdr.csv", result["rows"]), ("hdr_response.csv", result["responses"])):
        keys = list(rows[0])
        (out / name).write_text(
            "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n"
        )
    text = "\n".join(f"### {world}\n\n{_markdown(r)}" for world, r in worlds.items())
    (out / "hdr.md").write_text(text)
    print(text)
    return {"benchmark": "hdr", **result, "sharper": worlds[list(worlds)[1]]}
