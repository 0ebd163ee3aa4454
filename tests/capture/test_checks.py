"""Per-shot checks (capture/_checks.py) on small simulated captures with scripted faults:
a defocused shot is caught and named, a slipped object is caught at the next revisit,
nothing captured is lost, and the [checks] thresholds do what they say."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from capture import (
    CaptureConfig,
    CapturePaused,
    CaptureStopped,
    read_jsonl,
    run_capture,
    sha256_file,
)
from capture._checks import compare_views, sharpness
from rigs import RigError, load_rig, parse_rig
from tests.conftest import SMALL, rig_text, write_rig

NUM_SHOTS = 10


def _rig(tmp_path, faults: str = "", checks: str | None = "", shots: int = NUM_SHOTS):
    """The small gantry with ``[sim.faults]`` lines and a ``[checks]`` table (None: none)."""
    path = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots=str(shots))
    text = path.read_text()
    if faults:
        text = text.replace("\n[sim.errors]\n", f"\n[sim.faults]\n{faults}\n\n[sim.errors]\n")
    if checks is not None:
        text += f"\n[checks]\n{checks}\n"
    path.write_text(text)
    return load_rig(path)


def _shots(session) -> dict[int, dict]:
    records, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert torn == 0
    by_index = {r["index"]: r for r in records}
    assert len(by_index) == len(records)  # no index twice
    for record in records:
        assert sha256_file(session / record["image"]) == record["sha256"]
    return by_index


def _jsonl(session, name) -> list[dict]:
    path = session / "capture" / name
    return read_jsonl(path)[0] if path.exists() else []


def test_defocused_shot_is_caught_named_kept_aside_and_retaken(tmp_path, sim_capture):
    rig = _rig(tmp_path, "defocus_shots = [6]\ndefocus_px = 1.0")
    session = tmp_path / "s"
    with pytest.raises(CapturePaused) as info:
        run_capture(session, rig, CaptureConfig(scans=False))
    message = str(info.value)
    assert "shot 6 looks blurred" in message and "checks.blur_ratio = 0.5" in message
    assert message.endswith(f"--rig {rig.source} --resume")
    shots = _shots(session)
    assert sorted(shots) == list(range(6))  # the blurred shot is not recorded...
    assert not (session / "capture" / "images" / "0006.png").exists()
    (rejected,) = _jsonl(session, "rejected.jsonl")  # ...but kept aside, with its numbers
    assert rejected["index"] == 6 and rejected["reason"] == "blurred"
    assert sha256_file(session / rejected["image"]) == rejected["sha256"]
    assert f"sharpness {rejected['sharpness']:.3g}" in message
    assert f"median {rejected['sharpness_median']:.3g}" in message
    assert rejected["sharpness_ratio"] < 0.35  # measured 0.24: far below the 0.5 threshold
    # The shots before are the fault-free capture's photos, bit for bit, with their scores.
    baseline = _shots(sim_capture(tmp_path / "baseline", shots=NUM_SHOTS).root)
    for i, record in shots.items():
        assert record["sha256"] == baseline[i]["sha256"]
        assert 0.3 < record["sharpness"] < 1.0
        assert record["sharpness_ratio"] is None or record["sharpness_ratio"] > 0.75
    first = (session / rejected["image"]).read_bytes()

    # The fault stays (a knocked lens): resuming retakes shot 6, which pauses again; the
    # first rejected photo is kept as it was, the second goes beside it.
    with pytest.raises(CapturePaused, match="shot 6 looks blurred"):
        run_capture(session, rig, CaptureConfig(scans=False, resume=True))
    names = sorted(p.name for p in (session / "capture" / "rejected").iterdir())
    assert names == ["0006-1.png", "0006-2.png"]
    assert (session / "capture" / "rejected" / "0006-1.png").read_bytes() == first

    # The operator accepts it: the capture completes, every other shot passes the check.
    result = run_capture(session, rig, CaptureConfig(scans=False, resume=True, accept_checks=True))
    assert result.summary["rejected_shots"] == 2
    shots = _shots(session)
    assert sorted(shots) == list(range(NUM_SHOTS))
    assert shots[6].get("sharpness_accepted") is True and shots[6]["sharpness_ratio"] < 0.35
    for i, record in shots.items():
        if i != 6:
            assert "sharpness_accepted" not in record
            assert record["sharpness_ratio"] is None or record["sharpness_ratio"] > 0.75
            assert record["sha256"] == baseline[i]["sha256"]


def test_blur_ratio_and_min_shots_come_from_the_checks_table(tmp_path):
    # blur_ratio = 0.1: the same defocused shot (ratio 0.24) is recorded, not paused on.
    rig = _rig(tmp_path / "a", "defocus_shots = [6]\ndefocus_px = 1.0", "blur_ratio = 0.1")
    run_capture(tmp_path / "a" / "s", rig, CaptureConfig(scans=False))
    shots = _shots(tmp_path / "a" / "s")
    assert sorted(shots) == list(range(NUM_SHOTS)) and 0.15 < shots[6]["sharpness_ratio"] < 0.35
    assert shots[5]["sharpness_ratio"] is not None  # 5 shots before it: the default min
    # blur_min_shots = 8: no median is trusted yet at shot 6, so it is not judged.
    rig = _rig(tmp_path / "b", "defocus_shots = [6]\ndefocus_px = 1.0", "blur_min_shots = 8")
    run_capture(tmp_path / "b" / "s", rig, CaptureConfig(scans=False))
    shots = _shots(tmp_path / "b" / "s")
    assert shots[6]["sharpness_ratio"] is None and shots[8]["sharpness_ratio"] > 0.75


def test_without_the_new_tables_the_files_are_as_before(tmp_path, sim_capture):
    baseline = sim_capture(tmp_path / "baseline", shots=4).root
    rig = _rig(tmp_path, "defocus_shots = []", checks=None, shots=4)  # faults table, no faults
    run_capture(tmp_path / "s", rig, CaptureConfig(scans=False))
    ours, theirs = _shots(tmp_path / "s"), _shots(baseline)
    for i in range(4):
        assert ours[i]["sha256"] == theirs[i]["sha256"]
        assert set(ours[i]) == set(theirs[i])  # no sharpness keys without [checks]
    assert not (tmp_path / "s" / "capture" / "revisits.jsonl").exists()


def test_slip_is_caught_at_the_resume_revisit_with_the_shift_named(tmp_path):
    rig = _rig(tmp_path, "slip_after_shot = 3\nslip_deg = 5.0", shots=8)
    session = tmp_path / "s"
    polls = {"n": 0}

    def stop_after_five():
        polls["n"] += 1
        return polls["n"] > 5

    with pytest.raises(CaptureStopped):
        run_capture(session, rig, CaptureConfig(scans=False, should_stop=stop_after_five))
    assert sorted(_shots(session)) == list(range(5))
    with pytest.raises(CapturePaused) as info:
        run_capture(session, rig, CaptureConfig(scans=False, resume=True))
    message = str(info.value)
    (revisit,) = _jsonl(session, "revisits.jsonl")
    assert revisit["reason"] == "resume" and not revisit["ok"]
    assert f"shifted by {revisit['shift_norm_px']:.2f} px" in message
    assert f"differs by {revisit['difference']:.3f}" in message
    assert revisit["difference"] > 0.1  # threshold 0.05; the unslipped first pose gives 0
    assert sha256_file(session / revisit["image"]) == revisit["sha256"]
    assert sorted(_shots(session)) == list(range(5))  # nothing taken after the failed revisit

    # Accepted: this resume's revisit becomes the reference; the capture completes, and
    # the ground truth has the object turned by 5 deg for the shots after shot 3.
    result = run_capture(session, rig, CaptureConfig(scans=False, resume=True, accept_checks=True))
    assert result.summary["revisits"] == 2
    assert _jsonl(session, "revisits.jsonl")[1]["reference"] is True
    cameras = json.loads((session / "ground_truth" / "cameras.json").read_text())
    truth = load_truth(rig)
    for shot, cam in zip(sorted(_shots(session).values(), key=lambda r: r["index"]),
                         cameras["shots"], strict=True):  # fmt: skip
        az, el = shot["axes_deg"]["azimuth"], shot["axes_deg"]["elevation"]
        slip = 5.0 if shot["index"] > 3 else 0.0
        expected = truth.world_from_rig @ truth.kinematics.rig_from_cam(az + slip, el)
        assert np.allclose(np.array(cam["world_from_cam"]), expected, atol=1e-9)


def load_truth(rig):
    from rigs.sim import build_world

    return build_world(rig)[1]


def test_periodic_revisit_passes_before_the_slip_and_catches_it_after(tmp_path):
    rig = _rig(tmp_path, "slip_after_shot = 4\nslip_deg = 5.0", "revisit_every = 3", shots=9)
    session = tmp_path / "s"
    with pytest.raises(CapturePaused, match=r"revisit of shot 0's pose after shot 5 .*shifted by"):
        run_capture(session, rig, CaptureConfig(scans=False))
    first, second = _jsonl(session, "revisits.jsonl")
    assert first["ok"] and first["last_shot"] == 2
    assert first["shift_norm_px"] == 0.0 and first["difference"] == 0.0  # same pose, same photo
    assert not second["ok"] and second["last_shot"] == 5
    assert sorted(_shots(session)) == list(range(6))


def test_revisit_thresholds_come_from_the_checks_table(tmp_path):
    checks = "revisit_every = 3\nrevisit_max_difference = 5.0\nrevisit_max_shift_px = 50.0"
    rig = _rig(tmp_path, "slip_after_shot = 4\nslip_deg = 5.0", checks, shots=9)
    result = run_capture(tmp_path / "s", rig, CaptureConfig(scans=False))
    revisits = _jsonl(tmp_path / "s", "revisits.jsonl")
    assert result.summary["revisits"] == 3 and all(r["ok"] for r in revisits)
    assert revisits[1]["difference"] > 0.1  # the slip is seen, and let through


def test_sharpness_falls_with_blur_not_with_contrast_or_encoding():
    checks = parse_rig(rig_text("sim.toml") + "\n[checks]\n").checks
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.random((120, 160)), (0, 0), 0.7)
    image = np.zeros((120, 160, 3))
    image[20:100, 30:130] = (60 + 120 * texture[20:100, 30:130])[..., None]
    sharp, count = sharpness(np.rint(image).astype(np.uint8), {}, checks)
    assert count == 80 * 100
    half = sharpness(np.rint(image * 0.5).astype(np.uint8), {}, checks)[0]
    defocused = np.rint(cv2.GaussianBlur(image, (0, 0), 1.0)).astype(np.uint8)
    blurred = sharpness(defocused, {}, checks)[0]
    assert abs(half / sharp - 1) < 0.05 and blurred / sharp < 0.5
    # The same photo as 16-bit linear: the same score.
    from rigs import srgb_to_linear

    linear = np.rint(srgb_to_linear(np.rint(image) / 255.0) * 60000).astype(np.uint16)
    as16 = sharpness(linear, {"encoding": "linear16", "white_level": 60000}, checks)[0]
    assert abs(as16 / sharp - 1) < 0.02


def test_compare_views_measures_a_shift_in_pixels():
    checks = parse_rig(rig_text("sim.toml") + "\n[checks]\n").checks
    rng = np.random.default_rng(1)
    base = np.zeros((120, 160, 3))
    base[20:100, 30:130] = (50 + 150 * cv2.GaussianBlur(rng.random((80, 100)), (0, 0), 1.5))[
        ..., None
    ]
    moved = np.roll(base, (0, 3), axis=(0, 1))
    found = compare_views(base, moved, checks)
    assert found["shift_px"][0] == pytest.approx(3.0, abs=0.2)
    assert abs(found["shift_px"][1]) < 0.2 and found["difference"] > 0.1
    assert compare_views(base, base, checks) == {
        "shift_px": [0.0, 0.0], "shift_norm_px": 0.0, "difference": 0.0
    }  # fmt: skip


@pytest.mark.parametrize(
    ("table", "lines", "key"),
    [
        ("checks", "blur_ratio = 1.5", "checks.blur_ratio"),
        ("checks", "blur_ratio = 'high'", "checks.blur_ratio"),
        ("checks", "revisit_every = -1", "checks.revisit_every"),
        ("checks", "revisit_max_shift_px = 0", "checks.revisit_max_shift_px"),
        ("checks", "roi = [0.8, 0.0, 0.2, 1.0]", "checks.roi"),
        ("checks", "roi = [0.0, 0.0, 1.0]", "checks.roi"),
        ("checks", "blur_ration = 0.4", "checks.blur_ration"),
        ("sim.faults", "defocus_shots = [1.5]", "sim.faults.defocus_shots[0]"),
        ("sim.faults", "defocus_shots = 3", "sim.faults.defocus_shots"),
        ("sim.faults", "defocus_px = 0", "sim.faults.defocus_px"),
        ("sim.faults", "slip_after_shot = -2", "sim.faults.slip_after_shot"),
    ],
)
def test_bad_values_are_errors_naming_the_key(table, lines, key):
    text = rig_text("sim.toml")
    if table == "checks":
        text += f"\n[checks]\n{lines}\n"
    else:
        text = text.replace("\n[sim.errors]\n", f"\n[sim.faults]\n{lines}\n\n[sim.errors]\n")
    with pytest.raises(RigError) as info:
        parse_rig(text, source="rig.toml")
    assert f"rig.toml: key '{key}': expected" in str(info.value)
