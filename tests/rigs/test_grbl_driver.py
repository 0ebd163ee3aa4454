"""The GRBL driver (rigs/grbl/_driver.py) against its emulator over a pty: connection and
settings checks, joint moves, settling, limits, alarms, lost oks, noise, stalls, closing."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import pytest

from rigs import AxisConfig, RigError, SafetyConfig
from rigs._protocols import Axis
from rigs.grbl import (
    GrblAlarm,
    GrblAxis,
    GrblCommError,
    GrblController,
    GrblEmulator,
    GrblError,
    GrblFaults,
    block_duration_s,
    emulator_settings_for,
    open_grbl_axes,
)

# Wall-clock assertions (emulated baud rates, move times): `make test` runs these files
# on their own after the parallel part, so another test's load cannot skew them.
pytestmark = pytest.mark.timing

# Azimuth on X, direct drive: the home switch at +180 deg, so the travel [-180, 180] deg is
# motor [-360, 0]. Elevation on Y through a 3:1 reduction, home switch at +80 deg: [5, 80]
# deg is motor [-225, 0]. Fast, so that the tests are short.
AZ = AxisConfig(
    driver="grbl",
    port="emulator",
    grbl_axis="X",
    min_deg=-180.0,
    max_deg=180.0,
    homing_offset_deg=180.0,
    max_speed_deg_s=360.0,
    max_accel_deg_s2=3600.0,
    settle_s=0.1,
)
EL = AxisConfig(
    driver="grbl",
    port="emulator",
    grbl_axis="Y",
    gear_ratio=3.0,
    min_deg=5.0,
    max_deg=80.0,
    homing_offset_deg=80.0,
    max_speed_deg_s=60.0,
    max_accel_deg_s2=600.0,
    settle_s=0.1,
)
AXES = {"azimuth": AZ, "elevation": EL}
SAFETY = SafetyConfig(comm_retries=2, settle_timeout_s=5.0)
TIMEOUT_S = 0.1
MOVE = b"G90 G53 G0 "


def _open(axes=AXES, **kwargs):
    kwargs.setdefault("timeout_s", TIMEOUT_S)
    return open_grbl_axes(axes, kwargs.pop("safety", SAFETY), **kwargs)


def _emulator_threads():
    return [t for t in threading.enumerate() if t.name.startswith("grbl-emulator")]


@pytest.fixture
def rig():
    axes = _open()
    yield axes
    axes.close()


def _wait_settled(axes, timeout: float = 3.0) -> float:
    """Poll every axis until all are settled; returns the time it took."""
    start = time.monotonic()
    while not all(axis.is_settled() for axis in axes.axes.values()):
        assert time.monotonic() - start < timeout, "never settled"
        time.sleep(0.002)
    return time.monotonic() - start


def _degrees(axes) -> dict[str, float]:
    return {name: math.degrees(axis.position()) for name, axis in axes.axes.items()}


# -- connection ---------------------------------------------------------------------------


def test_open_resets_reads_settings_and_homes(rig):
    emulator = rig.emulators["emulator"]
    controller = rig.controllers["emulator"]
    assert controller.port == emulator.path
    assert controller.welcome == "Grbl 1.1h ['$' for help]"
    assert emulator.realtime[0] == b"\x18"
    assert emulator.lines == [b"$$\n", b"$H\n"]
    assert controller.settings[20] == 1 and controller.settings[22] == 1
    assert controller.settings[110] == 21600.0  # 360 deg/s
    assert controller.settings[111] == 10800.0  # 60 deg/s x 3
    assert controller.settings[131] == 225.0
    assert emulator.state == "Idle"
    for axis in rig.axes.values():
        assert isinstance(axis, Axis)
        assert isinstance(axis, GrblAxis)
    # At the home switches the axes read their homing offsets.
    assert _degrees(rig) == {"azimuth": pytest.approx(180.0), "elevation": pytest.approx(80.0)}
    assert rig.health() == []


def test_homing_options():
    with _open(homing="unlock") as axes:
        assert axes.emulators["emulator"].lines == [b"$$\n", b"$X\n"]
        assert axes.health() == []
    with pytest.raises(GrblAlarm, match="locked.*homing='none'"):
        _open(homing="none")
    assert _emulator_threads() == []  # the failed open stopped its emulator
    with pytest.raises(ValueError, match="homing"):
        _open(homing="maybe")


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({20: 0}, r"setting \$20 \(soft limits\) expected 1 .*found 0"),
        ({20: 0, 22: 0}, r"setting \$20 \(soft limits\) expected 1"),
        (
            {130: 300.0},
            r"setting \$130 \(X max travel, motor deg\) expected >= 360\.000 .*found 300\.000",
        ),
        ({131: 200.0}, r"axis 'elevation' \(GRBL Y\): setting \$131 .*expected >= 225\.000"),
        (
            {110: 30000.0},
            r"setting \$110 \(X max rate, motor deg/min\) expected <= 21600\.000 "
            r".*found 30000\.000",
        ),
        ({121: 5000.0}, r"setting \$121 \(Y acceleration, motor deg/s\^2\) expected <= 1800\.000"),
    ],
)
def test_settings_checked_against_the_rig(settings, message):
    with pytest.raises(RigError, match=message) as exc:
        _open(emulator_settings=settings)
    assert "GRBL on /dev/" in str(exc.value)  # names the port
    assert _emulator_threads() == []


def test_machine_space_is_negative():
    bad = dataclasses.replace(AZ, homing_offset_deg=0.0)
    with pytest.raises(
        RigError,
        match=r"max_deg 180.0 maps to motor \+180.000 deg.*expected "
        r"homing_offset_deg >= max_deg .*found 0.0",
    ):
        _open({"azimuth": bad})


def test_controller_without_the_axis():
    with GrblEmulator("XYZ", settings=emulator_settings_for({"azimuth": AZ})) as emulator:
        controller = GrblController(emulator.path, 115200, retries=1, timeout_s=TIMEOUT_S)
        try:
            with pytest.raises(
                RigError,
                match=r"expected a controller with axis A, found one "
                r"reporting 3 axes \(XYZ\)",
            ):
                GrblAxis(controller, "turntable", dataclasses.replace(AZ, grbl_axis="A"))
        finally:
            controller.close()


def test_open_validates_the_axes():
    with pytest.raises(RigError, match="expected driver 'grbl', found 'sim'"):
        _open({"azimuth": dataclasses.replace(AZ, driver="sim")})
    with pytest.raises(RigError, match="both use grbl_axis 'X'"):
        _open({"azimuth": AZ, "elevation": dataclasses.replace(EL, grbl_axis="X")})
    with pytest.raises(RigError, match="one baud rate per port"):
        _open({"azimuth": AZ, "elevation": dataclasses.replace(EL, baud=9600)})
    with pytest.raises(GrblCommError, match="cannot open the serial port"):
        _open({"azimuth": dataclasses.replace(AZ, port="/dev/nonexistent-grbl")})


# -- motion ---------------------------------------------------------------------------------


def test_move_sends_one_byte_exact_line(rig):
    emulator = rig.emulators["emulator"]
    rig.move_together({"azimuth": math.radians(30.0), "elevation": math.radians(45.0)})
    # azimuth: (30 - 180) x 1 = -150; elevation: (45 - 80) x 3 = -105 motor deg.
    assert emulator.lines[-1] == b"G90 G53 G0 X-150.000 Y-105.000\n"
    _wait_settled(rig)
    rig.axes["elevation"].move_to(math.radians(12.3456))
    assert emulator.lines[-1] == b"G90 G53 G0 Y-202.963\n"
    assert [line for line in emulator.lines if line.startswith(MOVE)] == [
        b"G90 G53 G0 X-150.000 Y-105.000\n",
        b"G90 G53 G0 Y-202.963\n",
    ]


def test_two_axis_move_arrives_together(rig):
    controller = rig.controllers["emulator"]
    start = time.monotonic()
    rig.move_together({"azimuth": math.radians(0.0), "elevation": math.radians(35.0)})
    samples = []
    while True:
        status = controller.status()
        if status.state == "Idle":
            break
        samples.append(status.mpos)
    elapsed = time.monotonic() - start
    # Motor: X 0 -> -180, Y 0 -> -135; Y (180 deg/s, 1800 deg/s^2) limits the line.
    expected = block_duration_s((-180.0, -135.0), (21600.0, 10800.0), (3600.0, 1800.0))
    assert elapsed == pytest.approx(expected, abs=0.05)
    assert len(samples) > 50
    for x, y, _ in samples:
        assert abs(x / -180.0 - y / -135.0) < 0.002  # same fraction of the way, always
    assert _degrees(rig) == {
        "azimuth": pytest.approx(0.0, abs=1e-9),
        "elevation": pytest.approx(35.0),
    }


def test_settle_detection(rig):
    emulator = rig.emulators["emulator"]
    azimuth = rig.axes["azimuth"]
    azimuth.move_to(math.radians(120.0))
    assert not azimuth.is_settled()
    idle_at = None
    while not azimuth.is_settled():
        if idle_at is None and emulator.state == "Idle":
            idle_at = time.monotonic()
        time.sleep(0.002)
    settled_at = time.monotonic()
    assert idle_at is not None
    # settle_s = 0.1: not before, and soon after.
    assert 0.1 - 0.01 <= settled_at - idle_at <= 0.1 + 0.05
    assert math.degrees(azimuth.position()) == pytest.approx(120.0)
    # A move to where the axis already is settles after settle_s too.
    start = time.monotonic()
    azimuth.move_to(math.radians(120.0))
    assert not azimuth.is_settled()
    _wait_settled(rig)
    assert 0.1 <= time.monotonic() - start < 0.2


def test_settle_tolerates_half_a_step():
    # 3 steps per motor degree: GRBL can only stop on thirds of a degree.
    with _open(emulator_settings={100: 3.0}) as axes:
        axes.axes["azimuth"].move_to(math.radians(30.1))  # motor -149.9 -> -450 steps
        _wait_settled(axes)
        assert math.degrees(axes.axes["azimuth"].position()) == pytest.approx(30.0)


def test_work_position_reports_are_read_as_machine_positions():
    with _open(emulator_settings={10: 0}) as axes:  # $10=0: WPos
        axes.move_together({"azimuth": math.radians(150.0), "elevation": math.radians(70.0)})
        _wait_settled(axes)
        assert axes.controllers["emulator"].status().wpos is not None
        assert _degrees(axes) == {"azimuth": pytest.approx(150.0), "elevation": pytest.approx(70.0)}


# -- limits and alarms ------------------------------------------------------------------------


def test_out_of_range_target_is_refused_before_sending(rig):
    emulator = rig.emulators["emulator"]
    sent = emulator.lines
    with pytest.raises(
        RigError,
        match=r"axis 'azimuth' \(GRBL X on /dev/\S+\): target 200\.000 deg "
        r"outside the limits \[-180\.0, 180\.0\] deg",
    ):
        rig.axes["azimuth"].move_to(math.radians(200.0))
    with pytest.raises(
        RigError, match=r"axis 'elevation'.*target 2\.000 deg outside .*\[5\.0, 80\.0\]"
    ):
        # One good target, one bad: nothing at all is sent.
        rig.move_together({"azimuth": 0.0, "elevation": math.radians(2.0)})
    with pytest.raises(RigError, match="finite"):
        rig.axes["azimuth"].move_to(math.nan)
    assert emulator.lines == sent


def test_controller_soft_limit_gives_alarm_2(rig):
    emulator = rig.emulators["emulator"]
    controller = rig.controllers["emulator"]
    rig.move_together({"azimuth": math.radians(90.0)})
    _wait_settled(rig)
    # Bypass the driver's check: the controller's own soft limits must catch it.
    with pytest.raises(GrblAlarm) as exc:
        controller.move_together({"azimuth": math.radians(200.0)}, check_limits=False)
    assert exc.value.code == 2
    message = str(exc.value)
    assert (
        f"GRBL on {emulator.path}: ALARM:2 (G-code motion target exceeds machine travel." in message
    )
    assert "'G90 G53 G0 X20.000'" in message
    assert "home it ($H" in message and "unlock it ($X" in message
    assert emulator.lines[-1] == b"G90 G53 G0 X20.000\n"
    assert emulator.counters.alarms == [2]
    with pytest.raises(GrblAlarm, match="ALARM:2"):
        rig.axes["azimuth"].is_settled()
    assert "state Alarm, ALARM:2" in rig.health()[0]
    with pytest.raises(GrblError) as locked:
        controller.command("G0 X-1")
    assert locked.value.code == 9 and "home ($H) or unlock ($X)" in str(locked.value)
    rig.unlock()
    assert rig.health() == []
    assert math.degrees(rig.axes["azimuth"].position()) == pytest.approx(90.0)  # retained
    rig.move_together({"azimuth": math.radians(45.0)})
    _wait_settled(rig)
    assert math.degrees(rig.axes["azimuth"].position()) == pytest.approx(45.0)


def test_hard_limit_mid_move_gives_alarm_1():
    with _open(faults=GrblFaults(alarm_after_moves=0)) as axes:
        axes.move_together({"azimuth": math.radians(-170.0)})
        with pytest.raises(GrblAlarm) as exc:
            _wait_settled(axes)
        assert exc.value.code == 1
        assert "Hard limit triggered" in str(exc.value)
        assert axes.health() and "ALARM:1" in axes.health()[0]
        # Mid-way: neither at the start (180) nor at the target (-170).
        assert -170.0 < math.degrees(axes.axes["azimuth"].position()) < 180.0


def test_controller_error_code_is_explained(rig):
    with pytest.raises(GrblError) as exc:
        rig.controllers["emulator"].command("G2 X-1 Y-1")
    assert exc.value.code == 20
    assert "'G2 X-1 Y-1' rejected: expected 'ok', found 'error:20' (Unsupported or invalid" in str(
        exc.value
    )


# -- faults -------------------------------------------------------------------------------


def test_lost_oks_and_noise_are_survived_without_double_moves():
    # Quick axes: ten short moves in well under a second each.
    axes_config = {
        name: dataclasses.replace(config, max_speed_deg_s=720.0, max_accel_deg_s2=14400.0)
        for name, config in AXES.items()
    }
    faults = GrblFaults(seed=5, drop_ok_rate=0.4, garbage_rate=0.4)
    with _open(axes_config, faults=faults) as axes:
        emulator = axes.emulators["emulator"]
        controller = axes.controllers["emulator"]
        targets = [(-20.0, 20.0), (20.0, 30.0), (-40.0, 40.0), (10.0, 10.0), (0.0, 60.0)]
        sent = []
        for i, (az, el) in enumerate(targets * 3):
            axes.move_together({"azimuth": math.radians(az), "elevation": math.radians(el)})
            sent.append(emulator.lines[-1])
            if i % 3 != 2:  # every third move is sent while the previous one still runs
                _wait_settled(axes)
        _wait_settled(axes)
        moves = [line for line in emulator.lines if line.startswith(MOVE)]
        assert moves == sent  # each sent once, byte for byte
        assert len(set(moves)) == 5
        counters = emulator.counters
        assert counters.moves == len(targets) * 3
        # The ok drops follow the order of the lines, not the timing (their own random
        # stream), so this seed drops the same move oks on every run.
        assert counters.move_oks_dropped >= 3 and counters.garbage_bursts >= 10
        # Every dropped ok (the moves' and homing's) was found lost; nothing was resent.
        assert controller.lost_oks == counters.oks_dropped
        assert controller.resends == 0
        assert _degrees(axes) == {
            "azimuth": pytest.approx(0.0, abs=1e-9),
            "elevation": pytest.approx(60.0),
        }


def test_stalled_controller_gives_comm_error_naming_the_port():
    with _open(faults=GrblFaults(stall_after_moves=1)) as axes:
        port = axes.emulators["emulator"].path
        axes.move_together({"azimuth": math.radians(10.0)})
        start = time.monotonic()
        with pytest.raises(GrblCommError) as exc:
            axes.move_together({"azimuth": math.radians(20.0)})
        assert time.monotonic() - start < 1.0
        assert exc.value.port == port
        assert exc.value.line == "G90 G53 G0 X-160.000"
        assert str(exc.value).startswith(f"GRBL on {port}: no status report in answer to '?'")
        assert "'G90 G53 G0 X-160.000'" in str(exc.value)
        assert "no status report" in axes.health()[0]
        start = time.monotonic()
        axes.close()
        axes.close()
        assert time.monotonic() - start < 0.5
    assert _emulator_threads() == []


def test_silent_port_at_open():
    with pytest.raises(
        GrblCommError, match=r"GRBL on /dev/\S+: no welcome line after 1 soft resets"
    ):
        _open(faults=GrblFaults(stall_after_moves=0), safety=SafetyConfig(comm_retries=0))
    assert _emulator_threads() == []


# -- stop, disable, close -------------------------------------------------------------------


def test_stop_holds_then_resets_without_losing_position(rig):
    emulator = rig.emulators["emulator"]
    azimuth = rig.axes["azimuth"]
    azimuth.move_to(math.radians(-180.0))
    time.sleep(0.25)
    azimuth.stop()
    assert emulator.realtime[-2:] == [b"!", b"\x18"]
    assert emulator.counters.alarms == []  # a completed hold: no ALARM:3
    assert emulator.state == "Idle"
    here = math.degrees(azimuth.position())
    assert -180.0 < here < 180.0
    _wait_settled(rig)
    assert math.degrees(azimuth.position()) == pytest.approx(here)
    azimuth.move_to(math.radians(0.0))  # still usable
    _wait_settled(rig)
    assert math.degrees(azimuth.position()) == pytest.approx(0.0, abs=1e-9)


def test_disable_puts_the_controller_to_sleep(rig):
    emulator = rig.emulators["emulator"]
    rig.axes["elevation"].move_to(math.radians(30.0))
    rig.axes["elevation"].disable()
    assert emulator.state == "Sleep"
    assert emulator.lines[-1] == b"$SLP\n"
    with pytest.raises(RigError, match="torque is off"):
        rig.axes["azimuth"].move_to(0.0)
    rig.axes["azimuth"].disable()  # idempotent
    rig.close()
    assert emulator.state == "Sleep"


def test_close_stops_motion_and_always_works():
    axes = _open()
    emulator = axes.emulators["emulator"]
    axes.move_together({"azimuth": math.radians(-180.0)})
    time.sleep(0.05)
    axes.close()
    assert emulator.realtime[-2:] == [b"!", b"\x18"]
    assert _emulator_threads() == []
    axes.close()  # again
    assert axes.health() == ["GRBL on " + emulator.path + ": closed"]
    # The emulator dies under the driver: close() still does not raise.
    axes = _open()
    axes.emulators["emulator"].stop()
    axes.close()
