"""The simulated sensor, exposure brackets, their merge, the response calibration and
the HDR measurement (issue 31's first and last "Must show" lines, at a small size)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from capture import (
    CaptureConfig,
    CaptureError,
    CapturePaused,
    ResponseConfig,
    Session,
    calibrate_response,
    encode_linear_png,
    read_jsonl,
    read_linear_png,
    read_photo8,
    run_calibrate_response,
    run_capture,
    sha256_file,
)
from capture._response import read_brackets
from rigs import RigError, load_rig, open_rig, parse_rig
from rigs.sim._sensor import response_inverse
from tests.bench.bench_hdr import _rig_text, capture_case, measure
from tests.conftest import SMALL

# The measurement's size: 160 x 120, 20 poses (5 held out).
MEASURE = {**SMALL, "num_shots": "20"}


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """The four captures (calibration, single, bracket, ideal) and the table, once."""
    folder = tmp_path_factory.mktemp("hdr")
    return folder, measure(folder, MEASURE, methods=("wls",))


def test_bracket_within_half_a_db_of_the_ideal_camera(measured):
    """Held-out PSNR against the exact radiance, in linear light (peak = the locked
    white) and after the tone maps sRGB(x / C) that keep 2 (C = 4) and 4 (C = 16) stops
    above white: the bracket within 0.5 dB of the camera that never clips, one exposure
    well below both (bench_hdr reports the table, and a sharper gloss whose peaks go
    beyond the bracket's reach)."""
    _, result = measured
    rows = {r["case"]: r for r in result["rows"]}
    assert result["clipped_pct"] >= 2.0  # the locked exposure clips the highlights
    for key in ("psnr_truth_linear_db", "psnr_tone4_db", "psnr_tone16_db"):
        ideal = rows["ideal"][key]
        assert abs(rows["bracket"][key] - ideal) < 0.5, key
        assert rows["single"][key] < ideal - 1.0, key


def test_calibrated_response_within_2_percent_of_the_simulated_curve(measured):
    folder, result = measured
    wls = next(r for r in result["responses"] if r["method"] == "wls")
    assert wls["max_err_pct"] < 2.0
    # The file the capture merged with is the same curve.
    session = folder / "calibration" / "session"
    doc = json.loads((session / "capture" / "response.json").read_text())
    k = load_rig(session / "rig.toml").sim.sensor.response_k
    z = np.arange(13, 243)  # the middle 90 % of the levels
    inverse = np.asarray(doc["inverse"])[z]
    assert np.max(np.abs(inverse / response_inverse(z / 255.0, k)[:, None] - 1)) < 0.02


def test_bracket_files_and_records(measured):
    folder, _ = measured
    session = folder / "bracket" / "session"
    records, _ = read_jsonl(session / "capture" / "shots.jsonl")
    brightest = 0.0
    for record in records:
        stops = [e["exposure_stops"] for e in record["bracket"]]
        assert stops == [-2.0, 0.0, 2.0]
        assert record["bracket"][1]["image"] == record["image"]  # older readers: locked
        times = [e["exposure_s"] for e in record["bracket"]]
        assert times == pytest.approx([0.0025, 0.01, 0.04])
        for entry in [*record["bracket"], record["hdr"]]:
            assert sha256_file(session / entry["image"]) == entry["sha256"]
        merged = read_linear_png(session / record["hdr"]["image"])
        assert merged.dtype == np.float32
        brightest = max(brightest, float(merged.max()))
    assert brightest > 1.5  # highlights above the locked exposure's white were kept
    # The estimate read the merges, not the 8-bit photos.
    report = next((session / "estimate").glob("*/report.json"))
    views = json.loads(report.read_text())["views"]
    assert all(v["image"].endswith("-hdr.png") for v in views)


def test_sensor_physics_raw(tmp_path):
    """Raw exposures: signal doubles per stop, noise is shot plus read noise (electrons),
    clipping at the white level, a retaken shot identical."""
    text = _rig_text(SMALL, sensor=_sensor("raw = true\nread_noise_e = 8.0\n"), shots=1)
    rig = parse_rig(text)
    devices = open_rig(rig)
    try:
        camera = devices.camera._camera  # the SimCamera behind the rig's camera
        pose = devices.ground_truth.world_from_cam(30.0, 30.0)
        shots = {s: camera.shoot(pose, shot_index=3, exposure_stops=s) for s in (-1.0, 0.0, 1.0)}
        again, _ = camera.shoot(pose, shot_index=3, exposure_stops=1.0)
        mean = camera.render_linear(pose).radiance * camera.exposure
    finally:
        devices.close()
    image0, meta0 = shots[0.0]
    assert meta0["encoding"] == "linear16" and meta0["white_level"] == 4095
    assert [shots[s][1]["exposure_s"] for s in (-1.0, 0.0, 1.0)] == pytest.approx(
        [0.005, 0.01, 0.02]
    )
    assert np.array_equal(again, shots[1.0][0])
    lo, hi = shots[-1.0][0].astype(float), shots[1.0][0].astype(float)
    ok = (hi < 4000) & (lo > 50)
    assert np.median(hi[ok] / lo[ok]) == pytest.approx(4.0, rel=0.02)
    assert hi.max() == 4095 and (mean > 0.5).any()  # the long exposure clips at white
    full = 20000.0
    expected = mean * full  # electrons at the locked exposure
    unclipped = (expected > 100) & (expected < 0.8 * full)
    residual = image0.astype(float)[unclipped] / 4095 * full - expected[unclipped]
    predicted = expected[unclipped] + 8.0**2 + (full / 4095) ** 2 / 12  # shot, read, ADC
    assert abs(np.mean(residual)) < 0.02 * np.sqrt(np.mean(predicted))
    assert np.var(residual) == pytest.approx(np.mean(predicted), rel=0.1)


def _sensor(extra: str = "") -> str:
    return "[sim.sensor]\nexposure_s = 0.01\n" + extra


def test_without_sensor_the_photo_is_the_plain_encoding(tmp_path):
    """No [sim.sensor], no bracket: capture() is the photograph of before (8-bit sRGB,
    the same metadata keys), and asking for another exposure scales it."""
    rig = parse_rig(_rig_text(SMALL, sensor="", shots=1))
    devices = open_rig(rig)
    try:
        devices.camera.configure()
        plain, meta = devices.camera.capture()
        same, _ = devices.camera.capture(exposure_stops=0.0)
        darker, meta_d = devices.camera.capture(exposure_stops=-2.0)
    finally:
        devices.close()
    assert "encoding" not in meta and "exposure_stops" not in meta  # records as before
    assert np.array_equal(plain, same) and plain.dtype == np.uint8
    assert meta_d["exposure_stops"] == -2.0
    assert darker[plain > 0].mean() < 0.7 * plain[plain > 0].mean()


def test_a_crash_mid_bracket_resumes_cleanly(tmp_path):
    """The camera fails on the second exposure of shot 2: the run pauses, the shot's
    first exposure is not counted, and the resumed capture equals an unbroken one."""
    text = _rig_text(SMALL, bracket="count = 3\nstops = 2.0\n", shots=4)
    (tmp_path / "rig.toml").write_text(text)
    rig = load_rig(tmp_path / "rig.toml")
    calls = {"n": 0}

    def flaky(rig, options):
        devices = open_rig(rig)
        capture = devices.camera.capture

        def failing(*, exposure_stops=0.0):
            calls["n"] += 1
            if calls["n"] == 8:  # shot 2 (exposures 7, 8, 9), its second exposure
                raise RigError("camera sim: disconnected")
            return capture(exposure_stops=exposure_stops)

        devices.camera.capture = failing
        return devices

    session = tmp_path / "session"
    with pytest.raises(CapturePaused, match="--resume"):
        run_capture(session, rig, CaptureConfig(scans=False), open_devices=flaky)
    records, _ = read_jsonl(session / "capture" / "shots.jsonl")
    assert [r["index"] for r in records] == [0, 1]
    run_capture(session, rig, CaptureConfig(scans=False, resume=True), open_devices=flaky)
    unbroken = tmp_path / "unbroken"
    run_capture(unbroken, rig, CaptureConfig(scans=False))
    names = sorted(p.name for p in (session / "capture" / "images").iterdir())
    assert names == sorted(p.name for p in (unbroken / "capture" / "images").iterdir())
    assert len(names) == 4 * 3  # three exposures a shot, no merge (no response), no debris
    for name in names:
        assert sha256_file(session / "capture/images" / name) == sha256_file(
            unbroken / "capture/images" / name
        )


def test_linear_png_round_trip_and_tone_mapped_view(tmp_path):
    rng = np.random.default_rng(0)
    linear = rng.random((6, 8, 3)) * 3.0
    linear[0, 0] = 0.0
    path = tmp_path / "x.png"
    path.write_bytes(encode_linear_png(linear, 4.0))
    back = read_linear_png(path)
    assert np.max(np.abs(back - linear)) <= 4.0 / 65535  # 16-bit steps of the scale
    grey = read_photo8(path, 0)  # cv2.IMREAD_GRAYSCALE
    assert grey.dtype == np.uint8 and grey.shape == (6, 8)
    assert grey[linear.min(axis=2) > 1.0].min() == 255  # above white: white
    import cv2

    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), np.full((4, 4, 3), 7, np.uint8))
    assert read_linear_png(plain) is None  # an 8-bit photo is not linear


def test_calibrate_response_errors(tmp_path, measured):
    folder, _ = measured
    plain = tmp_path / "plain"
    shutil.copytree(folder / "ideal" / "session", plain)  # no bracket: raw, unbracketed
    with pytest.raises(CaptureError, match="not bracketed"):
        run_calibrate_response(plain, ResponseConfig())
    single = tmp_path / "single"
    shutil.copytree(folder / "single" / "session", single)
    with pytest.raises(CaptureError, match="at least 2"):
        run_calibrate_response(single, ResponseConfig())
    with pytest.raises(CaptureError, match="method"):
        ResponseConfig(method="magic")
    with pytest.raises(CaptureError, match="no shots"):
        run_calibrate_response(Session.open(tmp_path / "empty", create=True).root,
                               ResponseConfig())  # fmt: skip


def test_rig_file_errors(tmp_path):
    with pytest.raises(RigError, match="camera.bracket.count"):
        parse_rig(_rig_text(SMALL, bracket="count = 2\n"))
    with pytest.raises(RigError, match="sim.sensor.saturate"):
        parse_rig(_rig_text(SMALL, sensor=_sensor("saturate = false\n")))
    missing = tmp_path / "rig.toml"
    missing.write_text(_rig_text(SMALL, bracket='count = 3\nresponse = "nope.json"\n', shots=2))
    with pytest.raises(CaptureError, match="response file not found"):
        run_capture(tmp_path / "s", load_rig(missing), CaptureConfig(scans=False))


def test_opencv_solvers_run_on_the_brackets(measured):
    """OpenCV's calibrators take the same brackets (their accuracy: bench_hdr)."""
    folder, _ = measured
    brackets, stops, _ = read_brackets(Session.open(folder / "calibration" / "session"))
    for method in ("opencv-debevec", "opencv-robertson"):
        response = calibrate_response(brackets, stops, method=method, num_samples=200,
                                      smoothness=100.0)  # fmt: skip
        assert response.inverse[255].tolist() == [1.0, 1.0, 1.0]
        assert np.all(np.diff(response.inverse, axis=0) >= 0)


def test_capture_case_is_reused(measured):
    folder, _ = measured
    before = sha256_file(folder / "bracket" / "session" / "capture" / "shots.jsonl")
    response = (folder / "calibration" / "session" / "capture" / "response.json").resolve()
    capture_case(folder, "bracket", MEASURE, response)
    assert sha256_file(folder / "bracket" / "session" / "capture" / "shots.jsonl") == before


def test_a_camera_that_cannot_bracket_is_named():
    from capture._hdr import take_bracket

    class OldCamera:
        def capture(self):
            return np.zeros((2, 2, 3), np.uint8), {}

    rig = parse_rig(_rig_text(SMALL, bracket="count = 3\n"))
    with pytest.raises(RigError, match="OldCamera: setting exposure_stops"):
        take_bracket(OldCamera(), rig.camera.bracket)


def test_the_ideal_camera_never_clips(measured):
    """The reference camera's linear photos stay below their 16-bit top (nothing
    clipped), while holding values well above the locked white."""
    import cv2

    folder, _ = measured
    session = folder / "ideal" / "session"
    records, _ = read_jsonl(session / "capture" / "shots.jsonl")
    top = 0
    for record in records:
        assert record["camera"]["encoding"] == "linear16"
        stored = cv2.imread(str(session / record["image"]), cv2.IMREAD_UNCHANGED)
        top = max(top, int(stored.max()))
        assert read_linear_png(session / record["image"]) is not None
    assert 4095 * 1.5 < top < 65535  # white is 4095: highlights above it, none clipped


def test_calibrate_response_merges_an_unmerged_capture(measured):
    """The calibration session was captured with no response: calibrate-response merges
    its brackets into capture/hdr/, and the estimate's photo list takes them; the merge
    of a clipped-free pixel matches the locked exposure linearised by the response."""
    from capture import linear_images, read_response

    folder, _ = measured
    session = Session.open(folder / "calibration" / "session")
    records, _ = read_jsonl(session.path("capture/shots.jsonl"))
    index = json.loads(session.path("capture/hdr.json").read_text())
    assert [e["index"] for e in index["shots"]] == [r["index"] for r in records]
    assert index["response_sha256"] == sha256_file(session.path("capture/response.json"))
    images = [r["image"] for r in records]
    assert linear_images(session, images) == [e["image"] for e in index["shots"]]
    response = read_response(session.path("capture/response.json"))
    import cv2

    locked = cv2.imread(str(session.path(records[0]["image"])))[:, :, ::-1]
    merged = read_linear_png(session.path(index["shots"][0]["image"]))
    mid = (locked > 60) & (locked < 200)  # well exposed in the locked photo
    decoded = response.inverse[locked, np.arange(3)]
    ratio = merged[mid] / decoded[mid]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.02)
