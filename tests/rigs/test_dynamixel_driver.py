"""The DYNAMIXEL axis driver (rigs/dynamixel/_driver.py) over the official SDK, against the
byte-level emulator: start-up, synchronised moves, settle, faults, alerts, torque off."""

from __future__ import annotations

import math
import time

import pytest

from rigs import AxisConfig, RigError, SafetyConfig
from rigs._protocols import Axis
from rigs.dynamixel import (
    PING,
    REBOOT,
    SYNC_READ,
    SYNC_WRITE,
    WRITE,
    DynamixelAxis,
    DynamixelAxisSet,
    DynamixelBus,
    DynamixelBusEmulator,
    DynamixelCommError,
    DynamixelHardwareError,
    EmulatorFaults,
    ServoHealth,
    decode_packet,
    open_dynamixel_axes,
    sdk_would_send_unstuffed,
)
from rigs.dynamixel import control_table as ct

# Wall-clock assertions (emulated baud rates, move times): `make test` runs these files
# on their own after the parallel part, so another test's load cannot skew them.
pytestmark = pytest.mark.timing

BAUD = 1_000_000
TICK_DEG = 360.0 / ct.TICKS_PER_REV


def _config(servo_id: int, **kw) -> AxisConfig:
    values = dict(
        driver="dynamixel",
        port="emulator",
        baud=BAUD,
        servo_id=servo_id,
        min_deg=-180.0,
        max_deg=180.0,
        max_speed_deg_s=180.0,
        max_accel_deg_s2=900.0,
        settle_s=0.05,
    )
    values.update(kw)
    return AxisConfig(**values)


# Azimuth: +-180 deg needs negative motor positions (extended position mode). Elevation:
# 5..80 deg fits one motor turn (position mode, limits written to the servo).
AXES = {
    "azimuth": _config(1),
    "elevation": _config(2, min_deg=5.0, max_deg=80.0, max_speed_deg_s=120.0),
}


@pytest.fixture
def rig():
    axis_set = open_dynamixel_axes(AXES, SafetyConfig(comm_retries=3))
    yield axis_set, axis_set.emulators[0]
    axis_set.close()


def _wait_settled(axes, timeout_s: float = 5.0) -> float:
    t0 = time.monotonic()
    while not all(a.is_settled() for a in axes):
        assert time.monotonic() - t0 < timeout_s, "axes did not settle"
        time.sleep(0.01)
    return time.monotonic() - t0


def _tick_rad(config: AxisConfig) -> float:
    return math.radians(TICK_DEG / config.gear_ratio)


# ---------------------------------------------------------------------------------------
# Start-up
# ---------------------------------------------------------------------------------------


def test_start_up_configures_limits_and_profiles_with_eeprom_written_torque_off(rig):
    axis_set, emu = rig
    assert set(axis_set.axes) == {"azimuth", "elevation"}
    for axis in axis_set.axes.values():
        assert isinstance(axis, Axis)
    for config in AXES.values():
        dxl_id = config.servo_id
        gear = config.gear_ratio
        expected_velocity = ct.profile_velocity_from_deg_s(config.max_speed_deg_s, gear)
        expected_accel = ct.profile_acceleration_from_deg_s2(config.max_accel_deg_s2, gear)
        assert emu.read_register(dxl_id, ct.PROFILE_VELOCITY) == expected_velocity
        assert emu.read_register(dxl_id, ct.PROFILE_ACCELERATION) == expected_accel
        assert emu.read_register(dxl_id, ct.TORQUE_ENABLE) == 1
        writes = emu.servo(dxl_id).writes
        assert all(w.error == 0 for w in writes), "a write was refused"
        eeprom = [w for w in writes if w.address < ct.EEPROM_END]
        assert eeprom and all(not w.torque_on for w in eeprom)
        # Torque off first, torque on last.
        assert (writes[0].address, writes[0].data) == (64, b"\x00")
        assert (writes[-1].address, writes[-1].data) == (64, b"\x01")
    # Elevation fits one motor turn: Position Control Mode, limits in the servo.
    assert emu.read_register(2, ct.OPERATING_MODE) == ct.OPERATING_MODE_POSITION
    assert emu.read_register(2, ct.MIN_POSITION_LIMIT) == round(5.0 / TICK_DEG)
    assert emu.read_register(2, ct.MAX_POSITION_LIMIT) == round(80.0 / TICK_DEG)
    assert emu.read_register(1, ct.OPERATING_MODE) == ct.OPERATING_MODE_EXTENDED_POSITION
    # One PING per known ID (more only if one was retried), no broadcast ping.
    stats = emu.stats_snapshot()
    assert 2 <= stats.instructions[PING] <= 2 + axis_set.buses[0].stats.retries
    pings = [decode_packet(f) for f in emu.rx_frames if f[7] == PING]
    assert {p.id for p in pings} == {1, 2} and len(pings) == stats.instructions[PING]


def test_start_up_turns_torque_off_before_touching_the_eeprom():
    """A servo left powered by an earlier session, with stale limits."""
    with DynamixelBusEmulator({3: 1020}, baud=BAUD) as emu:
        emu.set_register(3, ct.MAX_POSITION_LIMIT, 1000)
        emu.set_register(3, ct.TORQUE_ENABLE, 1)
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=False) as bus:
            config = _config(3, min_deg=0.0, max_deg=270.0)
            axis = DynamixelAxis(bus, "turntable", config)
            assert axis.enabled
            writes = emu.servo(3).writes
            assert [w.error for w in writes] == [0] * len(writes)
            assert writes[0].address == ct.TORQUE_ENABLE.address and writes[0].torque_on
            assert emu.read_register(3, ct.MAX_POSITION_LIMIT) == round(270.0 / TICK_DEG)
        assert emu.read_register(3, ct.TORQUE_ENABLE) == 0  # close()


def test_model_mismatch_names_port_id_expected_and_found():
    with DynamixelBusEmulator({1: 1030}, baud=BAUD) as emu:
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=False) as bus:
            with pytest.raises(RigError) as info:
                DynamixelAxis(bus, "azimuth", _config(1, model_number=1020))
            message = str(info.value)
            assert emu.port in message and "ID 1" in message
            assert "expected model XM430-W350 (1020)" in message
            assert "found XM430-W210 (1030)" in message
            assert "azimuth" in message and bus.axes == {}
        assert emu.read_register(1, ct.TORQUE_ENABLE) == 0


@pytest.mark.parametrize("allow_reboot", [False, True])
def test_a_servo_in_alert_at_start_up_is_rebooted_only_with_consent(allow_reboot):
    faults = EmulatorFaults(alert={1: (1, ct.HW_OVERLOAD)})
    with DynamixelBusEmulator({1: 1020}, baud=BAUD, faults=faults) as emu:
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=allow_reboot) as bus:
            if allow_reboot:
                axis = DynamixelAxis(bus, "azimuth", _config(1))
                assert axis.enabled and emu.read_register(1, ct.HARDWARE_ERROR_STATUS) == 0
            else:
                with pytest.raises(DynamixelHardwareError, match=r"ID 1 .*overload"):
                    DynamixelAxis(bus, "azimuth", _config(1))
                assert emu.read_register(1, ct.HARDWARE_ERROR_STATUS) == ct.HW_OVERLOAD
        reboots = emu.stats_snapshot().instructions[REBOOT]
        assert reboots == (1 if allow_reboot else 0)
        assert emu.read_register(1, ct.TORQUE_ENABLE) == 0


def test_unsupported_baud_and_speed_beyond_the_velocity_limit():
    with pytest.raises(RigError, match="baud 250000"):
        DynamixelBus("/dev/null", 250000, retries=0, allow_reboot=False)
    with pytest.raises(RigError, match="cannot open"):
        DynamixelBus("/nonexistent/ttyUSB9", 57600, retries=0, allow_reboot=False)
    with DynamixelBusEmulator({1: 1020}, baud=BAUD) as emu:
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=False) as bus:
            with pytest.raises(RigError, match=r"Velocity Limit \(44\)"):
                DynamixelAxis(bus, "azimuth", _config(1, max_speed_deg_s=2000.0))
        assert emu.read_register(1, ct.TORQUE_ENABLE) == 0


# ---------------------------------------------------------------------------------------
# Moving
# ---------------------------------------------------------------------------------------


def test_move_together_is_one_sync_write_then_settles_within_a_tick(rig):
    axis_set, emu = rig
    targets = {"azimuth": math.radians(-40.0), "elevation": math.radians(60.0)}
    before = emu.stats_snapshot().instructions
    t_move = time.monotonic()
    axis_set.move_together(targets)
    after = emu.stats_snapshot().instructions
    assert after[SYNC_WRITE] - before[SYNC_WRITE] == 1
    assert after[WRITE] == before[WRITE]  # no per-servo goal writes
    assert after[SYNC_READ] - before[SYNC_READ] == 1  # the goals read back
    goal_writes = [
        [w for w in emu.servo(i).writes if w.address == ct.GOAL_POSITION.address] for i in (1, 2)
    ]
    assert len(goal_writes[0]) == len(goal_writes[1]) == 1
    assert goal_writes[0][0].time == goal_writes[1][0].time  # one packet, one instant
    # Not settled while moving; settled only after the motion plus settle_s.
    axes = list(axis_set.axes.values())
    assert not any(a.is_settled() for a in axes)
    with emu.locked():
        motion_s = max(emu.servo(i)._profile.duration for i in (1, 2))
    _wait_settled(axes)
    elapsed = time.monotonic() - t_move
    assert elapsed >= motion_s + 0.05 - 0.01
    assert elapsed < motion_s + 0.05 + 0.5
    for name, target in targets.items():
        axis = axis_set.axes[name]
        assert abs(axis.position() - target) <= _tick_rad(axis.config)
    positions = axis_set.read_positions()
    for name, target in targets.items():
        assert abs(positions[name] - target) <= _tick_rad(AXES[name])


def test_settle_needs_settle_s_of_continuous_rest(rig):
    axis_set, emu = rig
    axis = axis_set.axes["azimuth"]
    axis.move_to(math.radians(5.0))
    while True:  # first poll that sees the servo at rest
        with emu.locked():
            servo = emu.servo(1)
            at_rest = not servo.state(time.monotonic())[2]
        if at_rest:
            break
        time.sleep(0.002)
    assert not axis.is_settled()  # at rest, but not yet for settle_s
    time.sleep(0.06)
    assert axis.is_settled()
    # A new move restarts the settle time.
    axis.move_to(math.radians(10.0))
    assert not axis.is_settled()


def test_gear_ratio_and_homing_offset():
    config = _config(
        4, gear_ratio=3.0, homing_offset_deg=10.0, min_deg=-50.0, max_deg=90.0, max_speed_deg_s=60.0
    )
    with DynamixelBusEmulator({4: 1020}, baud=BAUD) as emu:
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=False) as bus:
            axis = DynamixelAxis(bus, "tilt", config)
            # Motor zero reads as the homing offset.
            assert math.degrees(axis.position()) == pytest.approx(10.0)
            axis.move_to(math.radians(50.0))
            expected = round((50.0 - 10.0) * 3.0 / 360.0 * ct.TICKS_PER_REV)
            assert emu.read_register(4, ct.GOAL_POSITION) == expected
            _wait_settled([axis])
            assert abs(axis.position() - math.radians(50.0)) <= _tick_rad(config)
            with pytest.raises(RigError, match="outside the limits"):
                axis.move_to(math.radians(95.0))
            # The error path turned torque off.
            assert emu.read_register(4, ct.TORQUE_ENABLE) == 0 and not axis.enabled
            with pytest.raises(RigError, match="torque is off"):
                axis.move_to(math.radians(20.0))
            axis.enable()
            axis.move_to(math.radians(20.0))


def test_stop_brakes_short_of_the_target(rig):
    axis_set, emu = rig
    axis = axis_set.axes["azimuth"]
    axis.move_to(math.radians(170.0))
    time.sleep(0.3)
    axis.stop()
    _wait_settled([axis])
    stopped = math.degrees(axis.position())
    assert 5.0 < stopped < 165.0


def test_the_driver_stuffs_payloads_the_sdk_would_send_unstuffed():
    # Gear ratio 64: the axis at about -180 deg is the motor at -131073 ticks, whose
    # bytes FF FF FD FF the SDK would send unstuffed.
    gear = 64.0
    config = _config(1, gear_ratio=gear, min_deg=-200.0, max_deg=200.0, max_speed_deg_s=3.0)
    target_deg = ct.axis_deg_from_ticks(-131073, gear_ratio=gear, homing_offset_deg=0.0)
    with DynamixelBusEmulator({1: 1020, 2: 1020}, baud=BAUD) as emu:
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=False) as bus:
            axis = DynamixelAxis(bus, "azimuth", config)
            other = DynamixelAxis(
                bus,
                "spare",
                _config(2, gear_ratio=gear, min_deg=-200.0, max_deg=200.0, max_speed_deg_s=3.0),
            )
            params = bytes([116, 0]) + ct.encode_value(-131073, 4)
            assert sdk_would_send_unstuffed(WRITE, params)
            axis.move_to(math.radians(target_deg))
            assert emu.read_register(1, ct.GOAL_POSITION) == -131073
            assert bus.stats.guarded_packets == 1
            # The same through a sync write, for both servos.
            bus.move_together({"azimuth": math.radians(-1.0), "spare": math.radians(target_deg)})
            assert emu.read_register(2, ct.GOAL_POSITION) == -131073
            assert bus.stats.guarded_packets == 2
            assert emu.stats_snapshot().rx_errors == 0
            assert other.enabled and axis.enabled


def test_status_packets_with_stuffed_positions_are_read_correctly():
    """Present Position -131073 comes back stuffed (FF FF FD FD FF); the SDK's reader and
    the driver's sync read must both unstuff it."""
    gear = 64.0
    config = _config(1, gear_ratio=gear, min_deg=-200.0, max_deg=200.0, max_speed_deg_s=3.0)
    target_deg = ct.axis_deg_from_ticks(-131073, gear_ratio=gear, homing_offset_deg=0.0)
    with DynamixelBusEmulator({1: 1020}, baud=BAUD, initial_ticks={1: -131073}) as emu:
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=False) as bus:
            axis = DynamixelAxis(bus, "azimuth", config)
            assert math.degrees(axis.position()) == pytest.approx(target_deg)
            assert math.degrees(bus.read_positions()["azimuth"]) == pytest.approx(target_deg)
            assert axis.is_settled() is False  # first poll at rest starts the settle time


def test_unit_conversions():
    assert ct.ticks_from_axis_deg(90.0, gear_ratio=1.0, homing_offset_deg=0.0) == 1024
    assert ct.ticks_from_axis_deg(10.0, gear_ratio=2.0, homing_offset_deg=10.0) == 0
    assert ct.ticks_from_axis_deg(-45.0, gear_ratio=2.0, homing_offset_deg=0.0) == -1024
    for ticks in (-5000, -1, 0, 1, 4095, 123456):
        deg = ct.axis_deg_from_ticks(ticks, gear_ratio=3.5, homing_offset_deg=-20.0)
        assert ct.ticks_from_axis_deg(deg, gear_ratio=3.5, homing_offset_deg=-20.0) == ticks
    # 60 deg/s = 10 rev/min = 43.7 units of 0.229 rev/min.
    assert ct.profile_velocity_from_deg_s(60.0, 1.0) == 44
    assert ct.deg_s_from_profile_velocity(44, 1.0) == pytest.approx(60.46, abs=0.01)
    assert ct.profile_velocity_from_deg_s(0.01, 1.0) == 1  # never 0 (= unlimited)
    # 120 deg/s^2 = 1200 rev/min^2 = 5.6 units of 214.577 rev/min^2.
    assert ct.profile_acceleration_from_deg_s2(120.0, 1.0) == 6
    assert ct.profile_acceleration_from_deg_s2(120.0, 10.0) == 56
    assert ct.ticks_per_s(1) == pytest.approx(0.229 * 4096 / 60)
    assert ct.volts_from_raw(121) == pytest.approx(12.1)
    assert ct.hardware_error_names(0x24) == ("overheating", "overload")
    assert ct.hardware_error_names(0x11) == ("input voltage", "electrical shock")
    assert ct.encode_value(-131073, 4) == bytes([0xFF, 0xFF, 0xFD, 0xFF])
    assert ct.decode_value(bytes([0xFF, 0xFF, 0xFD, 0xFF]), signed=True) == -131073
    eeprom = [r for r in ct.REGISTERS if r.eeprom]
    assert {r.address for r in eeprom} >= {0, 6, 7, 8, 9, 10, 11, 20, 31, 32, 34, 48, 52, 63}
    assert all(r.address >= 64 for r in ct.REGISTERS if not r.eeprom)


# ---------------------------------------------------------------------------------------
# Faults
# ---------------------------------------------------------------------------------------


def test_dropped_and_corrupted_replies_are_retried_and_the_moves_complete():
    faults = EmulatorFaults(drop_rate=0.04, corrupt_rate=0.04, seed=11)
    axis_set = open_dynamixel_axes(AXES, SafetyConfig(comm_retries=6), faults=faults)
    try:
        emu = axis_set.emulators[0]
        for az, el in ((20.0, 30.0), (-15.0, 70.0), (0.0, 10.0)):
            targets = {"azimuth": math.radians(az), "elevation": math.radians(el)}
            axis_set.move_together(targets)
            _wait_settled(list(axis_set.axes.values()))
            positions = axis_set.read_positions()
            for name, target in targets.items():
                assert abs(positions[name] - target) <= _tick_rad(AXES[name])
        stats = emu.stats_snapshot()
        assert stats.replies_dropped > 0 and stats.replies_corrupted > 0
        assert axis_set.buses[0].stats.retries >= stats.replies_dropped
    finally:
        axis_set.close()


def test_a_late_reply_is_not_taken_for_the_next_reads_answer():
    """A reply held past the status timeout: the host retries, gets the late reply, and
    the retry's own reply follows. That straggler must not answer the next READ (before
    the fix a 2-byte Moving status answered a 4-byte Present Position READ, its CRC read
    as data: 808,108 radians)."""
    config = _config(
        4, gear_ratio=3.0, homing_offset_deg=10.0, min_deg=-50.0, max_deg=90.0, max_speed_deg_s=60.0
    )
    faults = EmulatorFaults(late_rate=0.25, late_s=0.05, seed=3)
    with DynamixelBusEmulator({4: 1020}, baud=BAUD, faults=faults) as emu:
        with DynamixelBus(emu.port, BAUD, retries=4, allow_reboot=False) as bus:
            axis = DynamixelAxis(bus, "tilt", config)
            axis.move_to(math.radians(50.0))
            _wait_settled([axis])
            for _ in range(40):
                axis.is_settled()  # a 2-byte READ (Moving, Moving Status)
                assert abs(axis.position() - math.radians(50.0)) <= _tick_rad(config)
            assert emu.stats_snapshot().replies_late > 0
            assert bus.stats.retries > 0  # the late replies did make the host retry


def test_a_servo_dead_at_start_up_raises_comm_error_naming_it():
    faults = EmulatorFaults(dead_ids={2})
    with pytest.raises(DynamixelCommError) as info:
        open_dynamixel_axes(AXES, SafetyConfig(comm_retries=2), faults=faults)
    assert info.value.servo_id == 2 and "ID 2" in str(info.value)
    assert "PING" in str(info.value) and "after 3 attempts" in str(info.value)


def test_a_servo_dying_mid_run_raises_and_the_bus_ends_torque_off(rig):
    axis_set, emu = rig
    emu.faults = EmulatorFaults(dead_after_packets={2: emu.servo(2).packets})
    with pytest.raises(DynamixelCommError) as info:
        axis_set.axes["elevation"].position()
    message = str(info.value)
    assert info.value.servo_id == 2 and "ID 2" in message and "elevation" in message
    assert "READ Present Position (132)" in message and info.value.port in message
    assert emu.read_register(1, ct.TORQUE_ENABLE) == 0  # the fail-safe reached servo 1
    assert not axis_set.axes["azimuth"].enabled


def test_overload_alert_raises_hardware_error_and_every_servo_ends_torque_off(rig):
    axis_set, emu = rig
    emu.faults = EmulatorFaults(alert={1: (emu.servo(1).packets + 1, ct.HW_OVERLOAD)})
    with pytest.raises(DynamixelHardwareError) as info:
        axis_set.move_together({"azimuth": 0.5, "elevation": 0.5})
    exc = info.value
    assert exc.servo_id == 1 and exc.names == ("overload",) and not exc.rebooted
    assert "ID 1" in str(exc) and "overload" in str(exc)
    for dxl_id in (1, 2):
        assert emu.read_register(dxl_id, ct.TORQUE_ENABLE) == 0
    assert emu.read_register(1, ct.HARDWARE_ERROR_STATUS) == ct.HW_OVERLOAD
    health = {h.servo_id: h for h in axis_set.health()}
    assert health[1].hardware_error_bits == ct.HW_OVERLOAD and "overload" in health[1].error
    assert health[2].error is None


def test_alert_with_allow_reboot_reboots_keeps_the_turn_count_and_resumes():
    config = _config(1, gear_ratio=4.0, min_deg=-180.0, max_deg=180.0, max_speed_deg_s=300.0)
    with DynamixelBusEmulator({1: 1020}, baud=BAUD) as emu:
        emu.set_register(1, ct.VELOCITY_LIMIT, 1023)  # a fast motor, for a short test
        with DynamixelBus(emu.port, BAUD, retries=2, allow_reboot=True) as bus:
            axis = DynamixelAxis(bus, "azimuth", config)
            axis.move_to(math.radians(120.0))  # 1.33 motor turns
            _wait_settled([axis])
            before = axis.position()
            emu.faults = EmulatorFaults(alert={1: (emu.servo(1).packets + 1, ct.HW_OVERHEATING)})
            with pytest.raises(DynamixelHardwareError) as info:
                axis.position()
            assert info.value.rebooted and info.value.names == ("overheating",)
            assert emu.read_register(1, ct.HARDWARE_ERROR_STATUS) == 0
            assert emu.read_register(1, ct.TORQUE_ENABLE) == 0 and not axis.enabled
            # The servo lost its turn count; the driver restored it.
            assert emu.read_register(1, ct.PRESENT_POSITION) < ct.TICKS_PER_REV
            assert axis.position() == pytest.approx(before, abs=_tick_rad(config))
            axis.enable()
            axis.move_to(math.radians(100.0))
            _wait_settled([axis])
            assert abs(axis.position() - math.radians(100.0)) <= _tick_rad(config)


def test_a_fault_on_one_bus_turns_torque_off_on_the_others():
    with (
        DynamixelBusEmulator({1: 1020}, baud=BAUD) as emu_a,
        DynamixelBusEmulator({1: 1020}, baud=BAUD) as emu_b,
    ):
        bus_a = DynamixelBus(emu_a.port, BAUD, retries=2, allow_reboot=False)
        bus_b = DynamixelBus(emu_b.port, BAUD, retries=2, allow_reboot=False)
        DynamixelAxis(bus_a, "azimuth", _config(1))
        DynamixelAxis(bus_b, "elevation", _config(1, min_deg=5.0, max_deg=80.0))
        with DynamixelAxisSet([bus_a, bus_b]) as axis_set:
            emu_a.faults = EmulatorFaults(dead_ids={1})
            with pytest.raises(DynamixelCommError):
                axis_set.move_together({"azimuth": 0.1, "elevation": 0.2})
            assert emu_b.read_register(1, ct.TORQUE_ENABLE) == 0
            assert not axis_set.axes["elevation"].enabled


# ---------------------------------------------------------------------------------------
# Health and closing
# ---------------------------------------------------------------------------------------


def test_an_overheated_servo_does_not_start():
    faults = EmulatorFaults(overheat={2: 85.0})
    with pytest.raises(DynamixelHardwareError, match=r"ID 2 .*overheating"):
        open_dynamixel_axes(AXES, SafetyConfig(), faults=faults)


def test_health_reports_temperature_voltage_and_errors(rig):
    axis_set, emu = rig
    emu.faults = EmulatorFaults(overheat={2: 85.0}, voltage={1: 11.5})
    readings = axis_set.health()
    assert all(isinstance(r, ServoHealth) for r in readings)
    (name1, id1, t1, v1, bits1), (name2, id2, t2, v2, bits2) = readings
    assert (name1, id1, t1, v1, bits1) == ("azimuth", 1, 35.0, pytest.approx(11.5), 0)
    assert (name2, id2, t2) == ("elevation", 2, 85.0) and bits2 == ct.HW_OVERHEATING
    assert readings[0].error is None
    assert "overheating" in readings[1].error and "ID 2" in readings[1].device
    # The overheated servo shut down; health() itself raises nothing.
    assert emu.read_register(2, ct.TORQUE_ENABLE) == 0


def test_close_leaves_every_servo_torque_off_and_the_bus_closed(rig):
    axis_set, emu = rig
    assert emu.read_register(1, ct.TORQUE_ENABLE) == 1
    axis_set.close()
    assert emu.read_register(1, ct.TORQUE_ENABLE) == 0
    assert emu.read_register(2, ct.TORQUE_ENABLE) == 0
    assert all(bus.closed for bus in axis_set.buses)
    with pytest.raises(RigError, match="after close"):
        axis_set.axes["azimuth"].position()
    axis_set.close()  # idempotent


def test_default_baud_57600():
    axes = {n: AxisConfig(**{**vars(c), "baud": 57600}) for n, c in AXES.items()}
    with open_dynamixel_axes(axes, SafetyConfig()) as axis_set:
        axis_set.move_together({"azimuth": math.radians(3.0), "elevation": math.radians(8.0)})
        _wait_settled(list(axis_set.axes.values()))
        assert abs(math.degrees(axis_set.axes["azimuth"].position()) - 3.0) <= TICK_DEG
