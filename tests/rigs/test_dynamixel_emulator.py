"""The DYNAMIXEL bus emulator (rigs/dynamixel/_emulator.py) driven by the REAL official SDK
over a pseudo-terminal, and its pure motion core."""

from __future__ import annotations

import math
import time

import pytest
from dynamixel_sdk import (
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupBulkWrite,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from rigs.dynamixel import (
    BROADCAST_ID,
    ERR_ACCESS,
    ERR_DATA_LENGTH,
    ERR_DATA_LIMIT,
    ERR_RESULT_FAIL,
    ERRBIT_ALERT,
    PING,
    READ,
    SYNC_WRITE,
    WRITE,
    DynamixelBusEmulator,
    DynamixelPacketError,
    EmulatorFaults,
    decode_packet,
    encode_instruction,
    find_packet,
    motion_state,
    plan_motion,
)
from rigs.dynamixel import control_table as ct
from rigs.sim import move_distance, move_duration_s

# Wall-clock assertions (emulated baud rates, move times): `make test` runs these files
# on their own after the parallel part, so another test's load cannot skew them.
pytestmark = pytest.mark.timing

BAUD = 1_000_000
STUFFED_GOAL = -131073  # 0xFFFDFFFF: little-endian bytes FF FF FD FF


class Link:
    """The official SDK's port and packet handler on an emulator's pty."""

    def __init__(self, emulator: DynamixelBusEmulator, baud: int = BAUD):
        self.emulator = emulator
        self.port = PortHandler(emulator.port)
        assert self.port.setBaudRate(baud)
        self.ph = PacketHandler(2.0)
        self.sent: list[bytes] = []
        write = self.port.writePort

        def recording_write(packet):
            self.sent.append(bytes(packet))
            return write(packet)

        self.port.writePort = recording_write

    def call(self, name: str, *args, tries: int = 3):
        """An SDK call, repeated on a communication failure (a loaded test machine can
        miss the SDK's 34 ms timeout; the tests of faults call the SDK directly)."""
        for _ in range(tries):
            out = getattr(self.ph, name)(self.port, *args)
            result = out if isinstance(out, int) else out[-2] if len(out) == 3 else out[0]
            if result == COMM_SUCCESS:
                return out
        return out

    def raw(self, packet: bytes, wait_s: float = 0.05) -> list:
        """Write raw bytes and collect every packet that comes back within ``wait_s``."""
        self.port.clearPort()
        self.port.writePort(packet)
        deadline = time.monotonic() + wait_s
        buffer, packets = b"", []
        while time.monotonic() < deadline:
            buffer += bytes(self.port.readPort(1024))
            while True:
                found, consumed = find_packet(buffer)
                buffer = buffer[consumed:]
                if found is None:
                    break
                packets.append(found)
            time.sleep(0.001)
        return packets

    def close(self):
        self.port.closePort()


@pytest.fixture
def bus():
    with DynamixelBusEmulator({1: 1020, 2: 1020}, baud=BAUD) as emulator:
        link = Link(emulator)
        yield emulator, link
        link.close()


def _wait_for(predicate, timeout_s: float = 1.0) -> bool:
    """Poll ``predicate`` until true: packets without a reply are handled asynchronously."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def _torque_on(link: Link, dxl_id: int) -> None:
    assert link.call("write1ByteTxRx", dxl_id, ct.TORQUE_ENABLE.address, 1) == (COMM_SUCCESS, 0)


# ---------------------------------------------------------------------------------------
# The SDK on the pty
# ---------------------------------------------------------------------------------------


def test_sdk_ping_returns_the_model_number(bus):
    emulator, link = bus
    assert link.call("ping", 1) == (1020, COMM_SUCCESS, 0)
    assert link.call("ping", 2) == (1020, COMM_SUCCESS, 0)
    model, result, _ = link.ph.ping(link.port, 9)  # nobody there
    assert result == COMM_RX_TIMEOUT and model == 0
    # The status on the wire carries model number and firmware (e-manual layout).
    (status,) = link.raw(encode_instruction(1, PING))
    assert status.params == bytes([0xFC, 0x03, 48])


def test_broadcast_ping_is_answered_in_id_order():
    with DynamixelBusEmulator({7: 1020, 3: 1030, 5: 1060}, baud=BAUD) as emulator:
        link = Link(emulator)
        replies = link.raw(encode_instruction(BROADCAST_ID, PING), wait_s=0.1)
        assert [p.id for p in replies] == [3, 5, 7]
        models = [int.from_bytes(p.params[:2], "little") for p in replies]
        assert models == [1030, 1060, 1020]
        # The SDK's own broadcast ping finds them all too.
        found, result = link.ph.broadcastPing(link.port)
        assert result == COMM_SUCCESS
        assert {i: v[0] for i, v in found.items()} == {3: 1030, 5: 1060, 7: 1020}
        link.close()


def test_sdk_write_and_read_goal_position(bus):
    emulator, link = bus
    _torque_on(link, 1)
    assert link.call("write4ByteTxRx", 1, ct.GOAL_POSITION.address, 2000) == (COMM_SUCCESS, 0)
    assert link.call("read4ByteTxRx", 1, ct.GOAL_POSITION.address) == (2000, COMM_SUCCESS, 0)
    assert emulator.read_register(1, ct.GOAL_POSITION) == 2000
    # A negative goal (extended position mode) comes back in two's complement.
    assert link.call("write1ByteTxRx", 1, ct.TORQUE_ENABLE.address, 0)[0] == COMM_SUCCESS
    assert link.call("write1ByteTxRx", 1, ct.OPERATING_MODE.address, 4)[0] == COMM_SUCCESS
    _torque_on(link, 1)
    assert link.call("write4ByteTxRx", 1, 116, (-5000) & 0xFFFFFFFF) == (COMM_SUCCESS, 0)
    value, result, _ = link.call("read4ByteTxRx", 1, 116)
    assert result == COMM_SUCCESS and value - (1 << 32) == -5000


def test_eeprom_is_locked_while_torque_is_on(bus):
    emulator, link = bus
    addr = ct.MAX_POSITION_LIMIT.address
    assert link.call("write4ByteTxRx", 1, addr, 3000) == (COMM_SUCCESS, 0)
    _torque_on(link, 1)
    assert link.call("write4ByteTxRx", 1, addr, 2500) == (COMM_SUCCESS, ERR_ACCESS)
    assert emulator.read_register(1, ct.MAX_POSITION_LIMIT) == 3000
    records = emulator.servo(1).writes
    assert [(r.address, r.torque_on, r.error) for r in records] == [
        (addr, False, 0),
        (64, False, 0),
        (addr, True, ERR_ACCESS),
    ]
    # Read-only registers, partial items and limits are refused too.
    assert link.call("write4ByteTxRx", 1, ct.PRESENT_POSITION.address, 5)[1] == ERR_ACCESS
    assert link.call("write2ByteTxRx", 1, ct.GOAL_POSITION.address, 5)[1] == ERR_DATA_LENGTH
    # Position Control Mode: the goal must lie within Min/Max Position Limit.
    assert link.call("write4ByteTxRx", 1, ct.GOAL_POSITION.address, 3500)[1] == ERR_DATA_LIMIT


def test_sdk_sends_a_payload_with_ff_ff_fd_unstuffed_and_the_emulator_rejects_it(bus):
    emulator, link = bus
    assert link.call("write1ByteTxRx", 1, ct.OPERATING_MODE.address, 4)[0] == COMM_SUCCESS
    _torque_on(link, 1)
    before = emulator.read_register(1, ct.GOAL_POSITION)
    errors_before = emulator.stats_snapshot().rx_errors
    link.sent.clear()
    result, error = link.ph.write4ByteTxRx(link.port, 1, 116, STUFFED_GOAL & 0xFFFFFFFF)
    (wire,) = link.sent
    assert wire in emulator.rx_frames  # what the emulator received, byte for byte
    # On the wire: FF FF FD FF inside the parameters, no stuffing byte, length 9.
    assert wire[7:14] == bytes([WRITE, 116, 0, 0xFF, 0xFF, 0xFD, 0xFF])
    assert int.from_bytes(wire[5:7], "little") == 9
    with pytest.raises(DynamixelPacketError, match="stuffing"):
        decode_packet(wire)
    # The emulator follows the specification: refused, the goal is unchanged.
    assert (result, error) == (COMM_SUCCESS, ERR_RESULT_FAIL)
    assert emulator.read_register(1, ct.GOAL_POSITION) == before
    assert emulator.stats_snapshot().rx_errors == errors_before + 1
    # The same write stuffed by our codec arrives intact.
    packet = encode_instruction(1, WRITE, bytes([116, 0]) + bytes([0xFF, 0xFF, 0xFD, 0xFF]))
    assert packet[7:15] == bytes([WRITE, 116, 0, 0xFF, 0xFF, 0xFD, 0xFD, 0xFF])
    (status,) = link.raw(packet)
    assert status.id == 1 and status.error == 0
    assert emulator.read_register(1, ct.GOAL_POSITION) == STUFFED_GOAL
    # The emulator stuffs its replies, and the SDK's reader removes the stuffing.
    (reply,) = link.raw(encode_instruction(1, READ, bytes([116, 0, 4, 0])))
    assert reply.params == bytes([0xFF, 0xFF, 0xFD, 0xFF])
    value, result, error = link.call("read4ByteTxRx", 1, 116)
    assert (result, error) == (COMM_SUCCESS, 0) and value == STUFFED_GOAL & 0xFFFFFFFF


def test_sync_write_and_sync_read_through_the_sdk_groups(bus):
    emulator, link = bus
    _torque_on(link, 1)
    _torque_on(link, 2)
    counts = emulator.stats_snapshot().instructions
    group = GroupSyncWrite(link.port, link.ph, ct.GOAL_POSITION.address, 4)
    group.addParam(1, list(ct.encode_value(300, 4)))
    group.addParam(2, list(ct.encode_value(1200, 4)))
    assert group.txPacket() == COMM_SUCCESS
    assert _wait_for(lambda: emulator.stats_snapshot().instructions[SYNC_WRITE] > 0)
    after = emulator.stats_snapshot().instructions
    assert after[SYNC_WRITE] - counts[SYNC_WRITE] == 1
    assert after[WRITE] == counts[WRITE]
    # One packet: both servos applied it at the same instant.
    t1 = [r.time for r in emulator.servo(1).writes if r.address == 116]
    t2 = [r.time for r in emulator.servo(2).writes if r.address == 116]
    assert t1 == t2 and len(t1) == 1
    reader = GroupSyncRead(link.port, link.ph, ct.GOAL_POSITION.address, 4)
    reader.addParam(1)
    reader.addParam(2)
    assert reader.txRxPacket() == COMM_SUCCESS
    assert reader.getData(1, 116, 4) == 300 and reader.getData(2, 116, 4) == 1200


def test_bulk_read_and_bulk_write(bus):
    emulator, link = bus
    _torque_on(link, 2)
    writer = GroupBulkWrite(link.port, link.ph)
    assert writer.addParam(1, ct.LED.address, 1, [1])
    assert writer.addParam(2, ct.GOAL_POSITION.address, 4, list(ct.encode_value(700, 4)))
    assert writer.txPacket() == COMM_SUCCESS
    assert _wait_for(lambda: emulator.read_register(2, ct.GOAL_POSITION) == 700)
    assert emulator.read_register(1, ct.LED) == 1
    reader = GroupBulkRead(link.port, link.ph)
    assert reader.addParam(1, ct.MODEL_NUMBER.address, 2)
    assert reader.addParam(2, ct.GOAL_POSITION.address, 4)
    assert reader.txRxPacket() == COMM_SUCCESS
    assert reader.getData(1, ct.MODEL_NUMBER.address, 2) == 1020
    assert reader.getData(2, ct.GOAL_POSITION.address, 4) == 700


def test_motion_follows_the_profile_with_moving_status_bits():
    with DynamixelBusEmulator({1: 1020}, baud=BAUD) as emulator:
        link = Link(emulator)
        # 40 rev/min^2-ish: 20 units of acceleration, 60 units of velocity.
        assert link.call("write4ByteTxRx", 1, ct.PROFILE_ACCELERATION.address, 20)[0] == 0
        assert link.call("write4ByteTxRx", 1, ct.PROFILE_VELOCITY.address, 60)[0] == 0
        _torque_on(link, 1)
        vmax, amax = ct.ticks_per_s(60), ct.ticks_per_s2(20)
        distance = 2000
        expected = move_duration_s(distance, vmax, amax)
        # The motion starts between sending the goal and receiving its status: bracket
        # every sample's time conservatively on both sides.
        t_send = time.monotonic()
        assert link.call("write4ByteTxRx", 1, 116, distance) == (COMM_SUCCESS, 0)
        t_ack = time.monotonic()
        samples = []
        while time.monotonic() - t_ack < expected + 0.3:
            before = time.monotonic()
            position, result, _ = link.call("read4ByteTxRx", 1, 132)
            moving, r2, _ = link.call("read1ByteTxRx", 1, 122)
            status, r3, _ = link.call("read1ByteTxRx", 1, 123)
            assert result == r2 == r3 == COMM_SUCCESS
            samples.append((before - t_ack, time.monotonic() - t_send, position, moving, status))
            time.sleep(0.01)
        link.close()
    during = [s for s in samples if s[1] < expected - 0.02]
    after = [s for s in samples if s[0] > expected + 0.02]
    assert during and after
    positions = [s[2] for s in samples]
    assert positions == sorted(positions)  # monotonic
    for *_, position, moving, status in during:
        assert moving == 1 and status & 0x02 and not status & 0x01
        assert (status >> 4) & 3 == ct.PROFILE_TRAPEZOIDAL
        assert 0 <= position < distance
    for *_, position, moving, status in after:
        assert moving == 0 and status & 0x01 and not status & 0x02
        assert position == distance
    # Every sample lies on the trapezoid between its bracket's times (a sample taken
    # under load has a wide bracket, not a wrong position).
    for since_ack, since_send, position, *_ in samples:
        low = move_distance(since_ack, distance, vmax, amax)
        high = move_distance(since_send, distance, vmax, amax)
        assert low - 2 <= position <= high + 2


def test_return_delay_is_honoured():
    with DynamixelBusEmulator({1: 1020}, baud=BAUD, return_delay_s=0.015) as emulator:
        link = Link(emulator)
        t0 = time.perf_counter()
        assert link.call("ping", 1)[1] == COMM_SUCCESS
        assert time.perf_counter() - t0 >= 0.015
        link.close()


def test_status_return_level_and_reboot(bus):
    emulator, link = bus
    # Level 1: reads answer, writes do not.
    emulator.set_register(1, ct.STATUS_RETURN_LEVEL, 1)
    result, _ = link.ph.write1ByteTxRx(link.port, 1, ct.LED.address, 1)
    assert result == COMM_RX_TIMEOUT
    assert emulator.read_register(1, ct.LED) == 1  # executed all the same
    assert link.call("read1ByteTxRx", 1, ct.LED.address) == (1, COMM_SUCCESS, 0)
    # REBOOT restores RAM (Status Return Level 2, LED off).
    assert link.ph.reboot(link.port, 1)[0] in (COMM_SUCCESS, COMM_RX_TIMEOUT)
    time.sleep(0.15)
    assert emulator.read_register(1, ct.STATUS_RETURN_LEVEL) == 2
    assert emulator.read_register(1, ct.LED) == 0


def test_host_at_another_baud_is_not_heard():
    with DynamixelBusEmulator({1: 1020}, baud=57600) as emulator:
        link = Link(emulator, baud=BAUD)
        _, result, _ = link.ph.ping(link.port, 1)
        assert result == COMM_RX_TIMEOUT
        assert emulator.stats_snapshot().baud_mismatches >= 1
        link.close()


# ---------------------------------------------------------------------------------------
# Faults
# ---------------------------------------------------------------------------------------


def test_dropped_and_corrupted_replies_are_counted():
    faults = EmulatorFaults(drop_rate=1.0)
    with DynamixelBusEmulator({1: 1020}, baud=BAUD, faults=faults) as emulator:
        link = Link(emulator)
        assert link.ph.ping(link.port, 1)[1] == COMM_RX_TIMEOUT
        emulator.faults = EmulatorFaults(corrupt_rate=1.0, seed=2)
        results = [link.ph.ping(link.port, 1)[1] for _ in range(5)]
        assert COMM_SUCCESS not in results
        # A failed call may return (timeout) before the emulator has handled the packet.
        assert _wait_for(lambda: emulator.stats_snapshot().packets_seen == 6)
        stats = emulator.stats_snapshot()
        assert stats.replies_dropped == 1 and stats.replies_corrupted == 5
        assert stats.packets_seen == 6
        link.close()


def test_dead_servos():
    faults = EmulatorFaults(dead_ids={2}, dead_after_packets={1: 3})
    with DynamixelBusEmulator({1: 1020, 2: 1020}, baud=BAUD, faults=faults) as emulator:
        link = Link(emulator)
        assert link.ph.ping(link.port, 2)[1] == COMM_RX_TIMEOUT
        assert [link.ph.ping(link.port, 1)[1] for _ in range(4)] == [0, 0, 0, COMM_RX_TIMEOUT]
        link.close()


def test_alert_sets_the_error_bit_and_turns_torque_off():
    faults = EmulatorFaults(alert={1: (4, ct.HW_OVERLOAD)})
    with DynamixelBusEmulator({1: 1020}, baud=BAUD, faults=faults) as emulator:
        link = Link(emulator)
        _torque_on(link, 1)  # packet 1
        assert link.call("ping", 1)[2] == 0  # packet 2
        assert link.call("write4ByteTxRx", 1, 116, 1000) == (COMM_SUCCESS, 0)  # packet 3
        model, result, error = link.call("ping", 1)  # packet 4: the overload
        assert result == COMM_SUCCESS and error == ERRBIT_ALERT
        bits, _, error = link.call("read1ByteTxRx", 1, ct.HARDWARE_ERROR_STATUS.address)
        assert bits == ct.HW_OVERLOAD and error & ERRBIT_ALERT
        assert emulator.read_register(1, ct.TORQUE_ENABLE) == 0
        # Torque cannot come back until a reboot.
        assert link.call("write1ByteTxRx", 1, 64, 1)[1] == ERRBIT_ALERT | ERR_RESULT_FAIL
        assert link.call("reboot", 1)[0] == COMM_SUCCESS
        time.sleep(0.15)
        assert link.call("ping", 1) == (1020, COMM_SUCCESS, 0)
        assert emulator.read_register(1, ct.HARDWARE_ERROR_STATUS) == 0
        link.close()


def test_overheating_and_undervoltage():
    faults = EmulatorFaults(overheat={1: 85.0}, voltage={2: 9.0})
    with DynamixelBusEmulator({1: 1020, 2: 1020}, baud=BAUD, faults=faults) as emulator:
        link = Link(emulator)
        # Accepted, with the alert bit: the input voltage error does not shut down.
        assert link.call("write1ByteTxRx", 2, 64, 1) == (COMM_SUCCESS, ERRBIT_ALERT)
        temperature, result, error = link.call("read1ByteTxRx", 1, 146)
        assert (temperature, result) == (85, COMM_SUCCESS) and error & ERRBIT_ALERT
        assert emulator.read_register(1, ct.HARDWARE_ERROR_STATUS) == ct.HW_OVERHEATING
        volts, _, error = link.call("read2ByteTxRx", 2, 144)
        assert volts == 90 and error & ERRBIT_ALERT
        assert emulator.read_register(2, ct.HARDWARE_ERROR_STATUS) == ct.HW_INPUT_VOLTAGE
        # Input voltage is not in the default Shutdown set: torque stays on.
        assert emulator.read_register(2, ct.TORQUE_ENABLE) == 1
        link.close()


def test_corrupted_instruction_gets_a_crc_error_status(bus):
    emulator, link = bus
    packet = bytearray(encode_instruction(1, READ, bytes([132, 0, 4, 0])))
    packet[-1] ^= 0x55
    (status,) = link.raw(bytes(packet))
    assert status.id == 1 and status.error == 3
    assert emulator.stats_snapshot().rx_errors == 1


# ---------------------------------------------------------------------------------------
# The motion core (pure)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("distance", [10.0, 500.0, 4000.0, -3000.0])
def test_plan_from_rest_matches_the_trapezoid_duration(distance):
    vmax, amax = 800.0, 2000.0
    profile = plan_motion(100.0, 0.0, 100.0 + distance, vmax, amax, t0=5.0)
    assert profile.duration == pytest.approx(move_duration_s(distance, vmax, amax), rel=1e-9)
    full_speed = abs(distance) * amax > vmax**2
    assert profile.kind == (ct.PROFILE_TRAPEZOIDAL if full_speed else ct.PROFILE_TRIANGULAR)
    x_end, v_end, running = motion_state(profile, 5.0 + profile.duration + 1e-9)
    assert (x_end, v_end, running) == (100.0 + distance, 0.0, False)
    prev = 100.0
    for k in range(1, 200):
        x, v, running = motion_state(profile, 5.0 + profile.duration * k / 200)
        assert running and abs(v) <= vmax + 1e-9
        assert (x - prev) * math.copysign(1, distance) >= -1e-9
        prev = x


def test_plan_from_motion_brakes_and_comes_back():
    vmax, amax = 800.0, 2000.0
    # Moving at full speed away from the target: brake, return, stop on it.
    profile = plan_motion(0.0, 800.0, -100.0, vmax, amax)
    x, v, _ = motion_state(profile, profile.duration + 1e-9)
    assert (x, v) == (-100.0, 0.0)
    brake_time = 800.0 / amax  # the first segment ends at rest, at the farthest point
    assert motion_state(profile, brake_time)[0] == pytest.approx(800.0**2 / (2 * amax))
    peak = max(motion_state(profile, t / 1000 * profile.duration)[0] for t in range(1001))
    assert peak <= 800.0**2 / (2 * amax) + 1e-9
    # Too fast to stop before the target: overshoot, then come back.
    profile = plan_motion(0.0, 800.0, 10.0, vmax, amax)
    samples = [motion_state(profile, t / 200 * profile.duration)[0] for t in range(201)]
    assert max(samples) > 10.0
    assert motion_state(profile, profile.duration + 1e-9)[:2] == (10.0, 0.0)
    # Velocity is continuous everywhere.
    dt = profile.duration / 1000
    velocities = [motion_state(profile, k * dt)[1] for k in range(1001)]
    assert max(abs(a - b) for a, b in zip(velocities, velocities[1:], strict=False)) <= (
        amax * dt * 1.01
    )
