"""Whole captures through the REAL drivers (official dynamixel-sdk, pyserial GRBL) talking
byte for byte to the emulators, with faults: every planned index is recorded exactly once,
every image is a valid PNG matching its hash, and the motors end torque-off."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import rigs
from capture import CaptureConfig, CapturePaused, read_jsonl, run_capture, sha256_file
from capture._cli import main
from rigs import open_rig
from rigs.dynamixel import EmulatorFaults
from rigs.dynamixel import control_table as ct
from rigs.grbl import GrblFaults
from tests.conftest import SMALL, write_rig

# Wall-clock assertions (emulated baud rates, move times): `make test` runs these files
# on their own after the parallel part, so another test's load cannot skew them.
pytestmark = pytest.mark.timing

SMALL_NO_SCAN = {k: v for k, v in SMALL.items() if not k.startswith("grid")}


def _check(session, count):
    records, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert torn == 0
    assert sorted(r["index"] for r in records) == list(range(count))
    for record in records:
        assert sha256_file(session / record["image"]) == record["sha256"]
        assert cv2.imread(str(session / record["image"])) is not None
    return records


def _planned(session):
    return json.loads((session / "capture" / "plan.json").read_text())["shots"]


class Recorder:
    """open_devices for run_capture that keeps the devices (and their emulators)."""

    def __init__(self, faults=None):
        self.faults = faults
        self.devices = None

    def __call__(self, rig, options):
        self.devices = open_rig(rig, emulator_faults=self.faults)
        return self.devices

    def emulators(self):
        found = []
        for axis_set in self.devices.axis_sets:
            emulators = getattr(axis_set, "emulators", [])
            found += list(emulators.values() if isinstance(emulators, dict) else emulators)
        return found


@pytest.mark.parametrize("rig_name", ["sim-dynamixel.toml", "sim-grbl.toml"])
def test_capture_through_real_drivers_and_emulators(tmp_path, rig_name):
    overrides = dict(SMALL_NO_SCAN)
    overrides["num_shots" if "dynamixel" in rig_name else "shots_per_ring"] = "3"
    rig_path = write_rig(tmp_path / "rigs", rig_name, **overrides)
    session = tmp_path / "s"
    assert main([str(session), "--rig", str(rig_path), "--no-scans"]) == 0
    records = _check(session, 3 if "dynamixel" in rig_name else 9)
    # The photo was taken where the axes are: the readings the driver returned match the
    # plan to within the encoder's resolution (4096 ticks per turn, or 1/40 GRBL step).
    for record, planned in zip(records, _planned(session), strict=True):
        for axis, target in planned["axes_deg"].items():
            assert abs(record["axes_deg"][axis] - target) < 0.1


def test_dynamixel_faults_are_survived_and_servos_end_torque_off(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-dynamixel.toml", **SMALL_NO_SCAN, num_shots="6")
    # 8 % of replies lost or corrupted: with the default 3 retries a transaction still fails
    # once in ~25,000, and on a loaded machine the SDK's timeouts add more; a rig on such a
    # bus raises its retry bound, as an operator would.
    rig_path.write_text(rig_path.read_text() + "\n[safety]\ncomm_retries = 10\n")
    rig = rigs.load_rig(rig_path)
    recorder = Recorder({"dynamixel": EmulatorFaults(drop_rate=0.04, corrupt_rate=0.04, seed=3)})
    session = tmp_path / "s"
    result = run_capture(session, rig, CaptureConfig(scans=False), open_devices=recorder)
    assert result.status == "ran"
    _check(session, 6)
    assert result.summary["comm_retries"] > 0  # retried, and the manifest says how often
    (emulator,) = recorder.emulators()
    stats = emulator.stats_snapshot()
    assert stats.replies_dropped > 0 and stats.replies_corrupted > 0  # faults really happened
    for servo_id in (1, 2):
        assert emulator.read_register(servo_id, ct.TORQUE_ENABLE) == 0


def test_overload_pauses_the_run_then_resume_completes(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-dynamixel.toml", **SMALL_NO_SCAN, num_shots="6")
    rig = rigs.load_rig(rig_path)
    # Servo 2 reports an overload after a few dozen packets: mid-capture.
    recorder = Recorder({"dynamixel": EmulatorFaults(alert={2: (60, 0x20)})})
    session = tmp_path / "s"
    with pytest.raises(CapturePaused) as info:
        run_capture(session, rig, CaptureConfig(scans=False), open_devices=recorder)
    message = str(info.value)
    assert "ID 2" in message and "overload" in message.lower() and "--resume" in message
    (emulator,) = recorder.emulators()
    for servo_id in (1, 2):
        assert emulator.read_register(servo_id, ct.TORQUE_ENABLE) == 0
    done, _ = read_jsonl(session / "capture" / "shots.jsonl")
    assert 0 < len(done) < 6
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["stages"]["capture"]["status"] == "failed"
    # The operator fixed it: resume on a healthy bus completes without retaking anything.
    result = run_capture(session, rig, CaptureConfig(scans=False, resume=True))
    assert result.summary["resumed_shots"] == len(done)
    records = _check(session, 6)
    by_index = {r["index"]: r["sha256"] for r in records}
    assert all(by_index[r["index"]] == r["sha256"] for r in done)


def test_ctrl_c_stops_after_the_shot_with_servos_torque_off(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-dynamixel.toml", **SMALL_NO_SCAN, num_shots="6")
    rig = rigs.load_rig(rig_path)
    recorder = Recorder()
    count = {"polls": 0}

    def stop_after_two():
        count["polls"] += 1
        return count["polls"] > 2

    with pytest.raises(KeyboardInterrupt):
        run_capture(
            tmp_path / "s",
            rig,
            CaptureConfig(scans=False, should_stop=stop_after_two),
            open_devices=recorder,
        )
    done, torn = read_jsonl(tmp_path / "s" / "capture" / "shots.jsonl")
    assert len(done) == 2 and torn == 0
    (emulator,) = recorder.emulators()
    for servo_id in (1, 2):
        assert emulator.read_register(servo_id, ct.TORQUE_ENABLE) == 0


def test_grbl_faults_are_survived(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-grbl.toml", **SMALL_NO_SCAN, shots_per_ring="2")
    rig = rigs.load_rig(rig_path)
    # Seed 12 drops the 5th of this capture's 8 oks (the drops follow the order of the
    # lines, whatever the timing).
    recorder = Recorder({"grbl": GrblFaults(drop_ok_rate=0.05, garbage_rate=0.05, seed=12)})
    result = run_capture(tmp_path / "s", rig, CaptureConfig(scans=False), open_devices=recorder)
    assert result.status == "ran"
    _check(tmp_path / "s", 6)
    (emulator,) = recorder.emulators()
    counters = emulator.counters
    assert counters.oks_dropped > 0 and counters.garbage_bursts > 0  # faults happened


def test_grbl_alarm_pauses_the_run(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-grbl.toml", **SMALL_NO_SCAN, shots_per_ring="2")
    rig = rigs.load_rig(rig_path)
    recorder = Recorder({"grbl": GrblFaults(alarm_after_moves=3)})
    with pytest.raises(CapturePaused, match=r"ALARM:1.*--resume"):
        run_capture(tmp_path / "s", rig, CaptureConfig(scans=False), open_devices=recorder)
    result = run_capture(tmp_path / "s", rig, CaptureConfig(scans=False, resume=True))
    assert result.status == "ran"
    _check(tmp_path / "s", 6)


def test_photos_match_the_truth_at_the_read_positions(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-dynamixel.toml", **SMALL_NO_SCAN, num_shots="2")
    session = tmp_path / "s"
    assert main([str(session), "--rig", str(rig_path), "--no-scans"]) == 0
    cameras = json.loads((session / "ground_truth" / "cameras.json").read_text())
    rig = rigs.load_rig(rig_path)
    world, truth = rigs.sim.build_world(rig)
    for shot, cam in zip(_check(session, 2), cameras["shots"], strict=True):
        expected = truth.world_from_rig @ truth.kinematics.rig_from_cam(
            shot["axes_deg"]["azimuth"], shot["axes_deg"]["elevation"]
        )
        assert np.allclose(np.array(cam["world_from_cam"]), expected, atol=1e-9)


def test_overheating_servo_pauses_the_run_before_the_next_shot(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-dynamixel.toml", **SMALL_NO_SCAN, num_shots="3")
    rig = rigs.load_rig(rig_path)  # safety.max_temperature_c defaults to 70 C
    recorder = Recorder({"dynamixel": EmulatorFaults(overheat={1: 75.0})})
    with pytest.raises(CapturePaused, match=r"temperature 75 C is above safety.max_temperature_c"):
        run_capture(tmp_path / "s", rig, CaptureConfig(scans=False), open_devices=recorder)
    (emulator,) = recorder.emulators()
    assert emulator.read_register(1, ct.TORQUE_ENABLE) == 0
