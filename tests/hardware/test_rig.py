"""The hardware tier: a short real session on the rig that ``--rig`` names.

    pytest -m hardware --rig rigs/my-rig.toml

Run it on a rig before its first real capture (docs/capture.md, "Before the first real
capture"). It opens the rig (a GRBL controller homes when opened), plans three poses,
moves, settles and shoots the first, stops there as a Ctrl-C would (the motors are
turned off), then resumes and takes the other two. It asserts what real hardware can
show: each axis read back at its planned angle, every photo on disk with its recorded
sha256, no shot taken twice, the torque off after each run where the driver can tell
(DYNAMIXEL: every servo confirmed its torque-off write), and the first pose revisited at
the resume when the rig file has a ``[checks]`` table. Skipped without ``--rig``;
``rigs/sim-dynamixel.toml`` and ``rigs/sim-grbl.toml`` run it through the real drivers
against their byte-level emulators.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import pytest

from capture import CaptureConfig, CaptureStopped, read_jsonl, run_capture, sha256_file
from capture._run import plan_only
from rigs import RigError, load_rig, open_rig
from rigs.dynamixel import control_table as ct

pytestmark = pytest.mark.hardware

# A tenth of a degree: one DYNAMIXEL encoder tick is 0.088 deg, a GRBL rig's step is finer.
TOLERANCE_DEG = 0.1


@pytest.fixture
def rig(request):
    path = Path(request.config.getoption("--rig"))
    try:
        return load_rig(path)
    except RigError as exc:
        pytest.fail(f"--rig: {exc}", pytrace=False)


class Recorder:
    """``open_devices`` for run_capture that keeps the opened devices to inspect."""

    def __init__(self):
        self.devices = None

    def __call__(self, rig, options):
        self.devices = open_rig(rig, real_time=options.real_time)
        return self.devices


def _torque_still_on(devices) -> list[str]:
    """Axes whose torque is known to be on after the run closed its devices."""
    found = []
    for axis_set in devices.axis_sets:
        for bus in getattr(axis_set, "buses", []):
            found += [f"servo ID {i}: torque off not confirmed" for i in bus.unconfirmed_torque_off]
        for name, axis in axis_set.axes.items():
            if getattr(axis, "enabled", False):
                found.append(f"axis '{name}': still enabled")
        emulators = getattr(axis_set, "emulators", [])
        for emulator in emulators.values() if isinstance(emulators, dict) else emulators:
            if hasattr(emulator, "read_register"):  # the DYNAMIXEL emulator: its registers
                for name, axis in axis_set.axes.items():
                    if emulator.read_register(axis.config.servo_id, ct.TORQUE_ENABLE) != 0:
                        found.append(f"axis '{name}': emulator reads Torque Enable 1")
    return found


def test_short_session_stopped_and_resumed(rig, tmp_path):
    per_run = 3 if rig.rig.kind == "gantry" else 1  # a turntable: 1 photo on each of its rings
    plan = plan_only(rig, num_shots=per_run)  # every pose within the rig file's limits
    options = CaptureConfig(num_shots=per_run, scans=False)
    session = tmp_path / "session"
    polls = {"n": 0}

    def ctrl_c_after_first_shot() -> bool:
        polls["n"] += 1
        return polls["n"] > 1

    first = Recorder()
    with pytest.raises(CaptureStopped):
        run_capture(
            session, rig, dataclasses.replace(options, should_stop=ctrl_c_after_first_shot),
            open_devices=first,
        )  # fmt: skip
    assert _torque_still_on(first.devices) == []
    (before,), _ = read_jsonl(session / "capture" / "shots.jsonl")

    second = Recorder()
    result = run_capture(
        session, rig, dataclasses.replace(options, resume=True), open_devices=second
    )
    assert _torque_still_on(second.devices) == []
    assert result.summary["resumed_shots"] == 1
    records, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert torn == 0
    assert [r["index"] for r in records] == [s.index for s in plan.shots]  # each once, in order
    assert records[0] == before  # the shot taken before the stop is kept as it was
    for record, planned in zip(records, plan.shots, strict=True):
        assert sha256_file(session / record["image"]) == record["sha256"]
        assert cv2.imread(str(session / record["image"])) is not None
        for axis, target in planned.axes_deg.items():
            read = record["axes_deg"][axis]
            assert abs(read - target) <= TOLERANCE_DEG, (
                f"shot {record['index']}: axis '{axis}' read back {read:.3f} deg, "
                f"planned {target:.3f} deg"
            )
    if rig.checks is not None:
        revisits, _ = read_jsonl(session / "capture" / "revisits.jsonl")
        assert [r["reason"] for r in revisits] == ["resume"] and revisits[0]["ok"]
