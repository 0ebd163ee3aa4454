"""A DYNAMIXEL Protocol 2.0 bus emulator behind a pseudo-terminal.

The official SDK opens the pty's slave device like a USB serial adapter and talks to the
emulated servos byte for byte. Each servo has a full control table, refuses EEPROM writes
while torque is on, follows a velocity-based trapezoidal profile on the wall clock (the
SDK's timeouts are real), answers after its return delay and the bytes' time on the wire,
and can be given faults: lost or corrupted replies, dead servos, hardware alerts and
overheating.

The emulator follows the specification where the SDK does not: it requires byte stuffing
in received packets, and stuffs its own replies.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import random
import select
import termios
import threading
import time
import tty
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from .._errors import RigError
from . import _control_table as ct
from ._codec import (
    BROADCAST_ID,
    BULK_READ,
    BULK_WRITE,
    ERR_ACCESS,
    ERR_CRC,
    ERR_DATA_LENGTH,
    ERR_DATA_LIMIT,
    ERR_DATA_RANGE,
    ERR_INSTRUCTION,
    ERR_RESULT_FAIL,
    ERRBIT_ALERT,
    HEADER,
    PING,
    READ,
    REBOOT,
    STATUS,
    SYNC_READ,
    SYNC_WRITE,
    WRITE,
    DynamixelPacketError,
    Packet,
    encode_status,
    find_packet,
)

__all__ = [
    "DynamixelBusEmulator",
    "EmulatedServo",
    "EmulatorFaults",
    "EmulatorStats",
    "MotionProfile",
    "WriteRecord",
    "motion_state",
    "plan_motion",
]

REBOOT_TIME_S = 0.1
"""A rebooting servo answers nothing for this long."""

PARTIAL_TIMEOUT_S = 0.05
"""A packet still incomplete after this long is dropped (a servo's receive timeout)."""

_INFINITE_ACCEL = 1e9  # ticks/s^2: profile acceleration 0 means "as fast as possible"
_FIRMWARE = {1020: 48, 1030: 38, 1060: 48}


# ---------------------------------------------------------------------------------------
# Motion: a velocity-based profile from any state (pure)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionProfile:
    """A planned motion, as piecewise-constant acceleration segments.

    Attributes
    ----------
    t0 : float
        Start time, seconds (any origin; the emulator uses ``time.monotonic``).
    segments : tuple of (t_start, x_start, v_start, accel, duration)
        Relative start time (s), position (ticks), velocity (ticks/s), acceleration
        (ticks/s^2) and duration (s) of each piece.
    target : float
        Final position, ticks; reached at rest.
    kind : int
        Profile type for Moving Status bits 4-5 (0 step, 1 rectangular, 2 triangular,
        3 trapezoidal).
    """

    t0: float
    segments: tuple[tuple[float, float, float, float, float], ...]
    target: float
    kind: int

    @property
    def duration(self) -> float:
        if not self.segments:
            return 0.0
        t, _, _, _, d = self.segments[-1]
        return t + d


def plan_motion(
    x0: float, v0: float, target: float, vmax: float, amax: float, t0: float = 0.0
) -> MotionProfile:
    """Plan a move to ``target`` ending at rest, from position ``x0`` moving at ``v0``.

    Accelerates at ``amax`` up to ``vmax``, cruises, then decelerates; a move started while
    moving away, or too fast to stop in time, first brakes (and comes back).

    Parameters
    ----------
    x0, v0 : float
        Present position (ticks) and velocity (ticks/s).
    target : float
        Goal, ticks.
    vmax, amax : float
        Profile speed (ticks/s) and acceleration (ticks/s^2), both > 0.
    t0 : float
        Start time, s.
    """
    segments: list[tuple[float, float, float, float, float]] = []
    t, x, v = 0.0, float(x0), float(v0)

    def add(accel: float, duration: float) -> None:
        nonlocal t, x, v
        if duration <= 0.0:
            return
        segments.append((t, x, v, accel, duration))
        x += v * duration + 0.5 * accel * duration * duration
        v += accel * duration
        t += duration

    reached_vmax = False
    for _ in range(3):  # brake / overshoot, then at most one clean approach
        d = target - x
        if d == 0.0 and v == 0.0:
            break
        s = 1.0 if (d > 0 or (d == 0 and v < 0)) else -1.0
        u = v * s  # speed towards the target
        if u < 0:  # moving away: stop first
            add(s * amax, -u / amax)
            v = 0.0
            continue
        if u > vmax:
            add(-s * amax, (u - vmax) / amax)
            u = vmax
            v = s * vmax
        dist = abs(target - x)
        if u * u / (2 * amax) > dist + 1e-9:  # cannot stop in time: brake, then come back
            add(-s * amax, u / amax)
            v = 0.0
            continue
        full = (vmax * vmax - u * u) / (2 * amax) + vmax * vmax / (2 * amax)
        if full <= dist:
            peak, cruise = vmax, (dist - full) / vmax
            reached_vmax = True
        else:
            peak, cruise = math.sqrt(max(0.0, (2 * amax * dist + u * u) / 2)), 0.0
        add(s * amax, (peak - u) / amax)
        add(0.0, cruise)
        add(-s * amax, peak / amax)
        break
    if amax >= _INFINITE_ACCEL:
        kind = ct.PROFILE_RECTANGULAR
    else:
        kind = ct.PROFILE_TRAPEZOIDAL if reached_vmax else ct.PROFILE_TRIANGULAR
    return MotionProfile(t0, tuple(segments), float(target), kind)


def motion_state(profile: MotionProfile, now: float) -> tuple[float, float, bool]:
    """Position (ticks), velocity (ticks/s) and whether the profile is still running."""
    rel = now - profile.t0
    if rel >= profile.duration:
        return profile.target, 0.0, False
    for t_start, x, v, a, d in profile.segments:
        if rel < t_start + d:
            dt = max(0.0, rel - t_start)
            return x + v * dt + 0.5 * a * dt * dt, v + a * dt, True
    return profile.target, 0.0, False  # pragma: no cover - rel < duration above


# ---------------------------------------------------------------------------------------
# Faults and statistics
# ---------------------------------------------------------------------------------------


def _frozen_map(value) -> Mapping:
    return MappingProxyType(dict(value or {}))


@dataclass(frozen=True)
class EmulatorFaults:
    """Faults injected into the emulated bus (reproducible: seeded).

    Attributes
    ----------
    drop_rate : float
        Fraction of replies never sent.
    corrupt_rate : float
        Fraction of replies sent with one byte flipped.
    dead_ids : frozenset of int
        Servos that never answer (nor act).
    dead_after_packets : mapping of int to int
        ``{id: n}``: the servo handles its first ``n`` packets, then goes silent.
    alert : mapping of int to (int, int)
        ``{id: (after_packets, hardware_error_bits)}``: from its ``after_packets``-th
        packet on, the servo reports a hardware error (alert bit in every status, bits in
        Hardware Error Status) and, for the bits its Shutdown register selects, torque off.
    late_rate : float
        Fraction of replies held back by ``late_s`` (past the host's status timeout: the
        host retries, and the retry's reply follows the late one).
    late_s : float
    overheat : mapping of int to float
        ``{id: temperature_c}``: Present Temperature; above Temperature Limit (31) the
        servo raises the overheating error.
    voltage : mapping of int to float
        ``{id: volts}``: Present Input Voltage (default 12.0 V); outside the voltage
        limits the servo raises the input voltage error.
    seed : int
    """

    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    dead_ids: frozenset = frozenset()
    dead_after_packets: Mapping = field(default_factory=dict)
    alert: Mapping = field(default_factory=dict)
    overheat: Mapping = field(default_factory=dict)
    voltage: Mapping = field(default_factory=dict)
    seed: int = 0
    late_rate: float = 0.0
    late_s: float = 0.05

    def __post_init__(self):
        object.__setattr__(self, "dead_ids", frozenset(self.dead_ids))
        for name in ("dead_after_packets", "alert", "overheat", "voltage"):
            object.__setattr__(self, name, _frozen_map(getattr(self, name)))
        for name in ("drop_rate", "corrupt_rate", "late_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"EmulatorFaults.{name} must be in [0, 1]")


@dataclass
class EmulatorStats:
    """Counters of what the emulated bus saw and did (for tests and benchmarks)."""

    packets_seen: int = 0
    rx_errors: int = 0
    replies_sent: int = 0
    replies_dropped: int = 0
    replies_corrupted: int = 0
    replies_late: int = 0
    baud_mismatches: int = 0
    instructions: collections.Counter = field(default_factory=collections.Counter)

    def copy(self) -> EmulatorStats:
        out = EmulatorStats(**{k: v for k, v in vars(self).items() if k != "instructions"})
        out.instructions = collections.Counter(self.instructions)
        return out


@dataclass(frozen=True)
class WriteRecord:
    """One write a servo received (also refused ones).

    Attributes
    ----------
    time : float
        ``time.monotonic()``.
    address : int
    data : bytes
    torque_on : bool
        Torque Enable at the moment of the write (before it applied).
    error : int
        The status error number returned (0: applied).
    """

    time: float
    address: int
    data: bytes
    torque_on: bool
    error: int


# ---------------------------------------------------------------------------------------
# One servo
# ---------------------------------------------------------------------------------------


class EmulatedServo:
    """The state of one emulated X-series servo (used under the emulator's lock).

    Parameters
    ----------
    dxl_id, model_number : int
    baud : int
        Bits per second; sets Baud Rate (8).
    initial_ticks : int
        Present Position at power-on.
    """

    def __init__(self, dxl_id: int, model_number: int, *, baud: int, initial_ticks: int = 0):
        self.table = bytearray(ct.CONTROL_TABLE_SIZE)
        for reg in ct.REGISTERS:
            self._put(reg, reg.default)
        self._put(ct.MODEL_NUMBER, model_number)
        self._put(ct.FIRMWARE_VERSION, _FIRMWARE.get(model_number, 48))
        self._put(ct.ID, dxl_id)
        self._put(ct.BAUD_RATE, ct.baud_register_value(baud))
        self._eeprom_defaults = bytes(self.table[: ct.EEPROM_END])
        self.packets = 0
        self.alert_fired = False
        self.rebooting_until = 0.0
        self.writes: list[WriteRecord] = []
        self.temperature_c = ct.PRESENT_TEMPERATURE.default
        self.voltage_v = ct.PRESENT_INPUT_VOLTAGE.default * ct.VOLTAGE_UNIT_V
        self._profile = MotionProfile(0.0, (), float(initial_ticks), ct.PROFILE_STEP)
        self._put(ct.GOAL_POSITION, initial_ticks)
        self.refresh(time.monotonic())

    # -- raw registers ------------------------------------------------------------------

    def _put(self, reg: ct.Register, value: int) -> None:
        self.table[reg.address : reg.end] = ct.encode_value(value, reg.size)

    def get(self, reg: ct.Register) -> int:
        """A register's value (no refresh)."""
        return ct.decode_value(self.table[reg.address : reg.end], signed=reg.signed)

    @property
    def id(self) -> int:
        return self.table[ct.ID.address]

    @property
    def baud(self) -> int:
        return ct.BAUD_RATES.get(self.table[ct.BAUD_RATE.address], 0)

    @property
    def torque_on(self) -> bool:
        return bool(self.table[ct.TORQUE_ENABLE.address])

    @property
    def hardware_error(self) -> int:
        return self.table[ct.HARDWARE_ERROR_STATUS.address]

    def status_error(self, number: int = 0) -> int:
        """Status error byte: the error number, plus the alert bit while a hardware error
        is latched."""
        return number | (ERRBIT_ALERT if self.hardware_error else 0)

    def return_delay_s(self) -> float:
        return self.table[ct.RETURN_DELAY_TIME.address] * 2e-6

    # -- dynamics -----------------------------------------------------------------------

    def _motion_limits(self) -> tuple[float, float]:
        """Effective profile speed and acceleration, ticks/s and ticks/s^2."""
        limit = self.get(ct.VELOCITY_LIMIT) or 1023
        velocity = self.get(ct.PROFILE_VELOCITY)
        # 0 means "no profile limit": the Velocity Limit (44) still caps the speed.
        velocity = limit if velocity == 0 else min(velocity, limit)
        accel = self.get(ct.PROFILE_ACCELERATION)
        return ct.ticks_per_s(velocity), (ct.ticks_per_s2(accel) if accel > 0 else _INFINITE_ACCEL)

    def state(self, now: float) -> tuple[float, float, bool]:
        """Position (ticks), velocity (ticks/s), profile running."""
        return motion_state(self._profile, now)

    def _hold(self, now: float) -> None:
        """Stop where the motor is now (torque off, shutdown): no more motion."""
        x, _, _ = self.state(now)
        self._profile = MotionProfile(now, (), x, ct.PROFILE_STEP)

    def trigger_hardware_error(self, bits: int, now: float) -> None:
        """Latch hardware error bits; torque off for those the Shutdown register selects."""
        self._put(ct.HARDWARE_ERROR_STATUS, self.hardware_error | bits)
        if bits & self.get(ct.SHUTDOWN) and self.torque_on:
            self._hold(now)
            self._put(ct.TORQUE_ENABLE, 0)

    def refresh(self, now: float) -> None:
        """Bring the measured registers up to date and check the protections."""
        x, v, running = self.state(now)
        ticks = int(round(x))
        goal = self.get(ct.GOAL_POSITION)
        self._put(ct.PRESENT_POSITION, ticks)
        self._put(ct.POSITION_TRAJECTORY, ticks)
        self._put(ct.PRESENT_VELOCITY, ct.velocity_units_from_ticks_per_s(v))
        self._put(ct.VELOCITY_TRAJECTORY, ct.velocity_units_from_ticks_per_s(v))
        self._put(ct.MOVING, 1 if running else 0)
        in_position = (not running) and abs(goal - ticks) <= 1 and self.torque_on
        status = (
            (ct.MOVING_STATUS_IN_POSITION if in_position else 0)
            | (ct.MOVING_STATUS_PROFILE_ONGOING if running else 0)
            | (self._profile.kind << ct.PROFILE_TYPE_SHIFT)
        )
        self._put(ct.MOVING_STATUS, status)
        self._put(ct.REALTIME_TICK, int(now * 1000) % 32768)
        self._put(ct.PRESENT_TEMPERATURE, int(round(self.temperature_c)))
        self._put(ct.PRESENT_INPUT_VOLTAGE, int(round(self.voltage_v / ct.VOLTAGE_UNIT_V)))
        if self.temperature_c > self.get(ct.TEMPERATURE_LIMIT):
            self.trigger_hardware_error(ct.HW_OVERHEATING, now)
        raw_v = self.get(ct.PRESENT_INPUT_VOLTAGE)
        if not self.get(ct.MIN_VOLTAGE_LIMIT) <= raw_v <= self.get(ct.MAX_VOLTAGE_LIMIT):
            self.trigger_hardware_error(ct.HW_INPUT_VOLTAGE, now)

    # -- instructions -------------------------------------------------------------------

    def read(self, address: int, size: int, now: float) -> tuple[int, bytes]:
        """READ: (error number, data)."""
        if size <= 0 or address < 0 or address + size > ct.CONTROL_TABLE_SIZE:
            return ERR_ACCESS, b""
        self.refresh(now)
        return 0, bytes(self.table[address : address + size])

    def _check_write(self, address: int, data: bytes) -> tuple[int, list]:
        """Validate a write: (error number, [(register, value)]) without applying it."""
        end = address + len(data)
        if not data or address < 0 or end > ct.CONTROL_TABLE_SIZE:
            return ERR_ACCESS, []
        items = []
        pos = address
        while pos < end:
            reg = ct.register_at(pos)
            if reg is None:
                return ERR_ACCESS, []  # an undefined address, or the middle of an item
            if reg.end > end:
                return ERR_DATA_LENGTH, []
            if not reg.writable:
                return ERR_ACCESS, []
            if reg.eeprom and self.torque_on:
                return ERR_ACCESS, []  # the EEPROM is locked while torque is on
            value = ct.decode_value(data[pos - address : reg.end - address], signed=reg.signed)
            if (reg.min is not None and value < reg.min) or (
                reg.max is not None and value > reg.max
            ):
                return ERR_DATA_RANGE, []
            items.append((reg, value))
            pos = reg.end
        for reg, value in items:
            if reg is ct.OPERATING_MODE and value not in ct.OPERATING_MODES:
                return ERR_DATA_RANGE, []
            if reg is ct.GOAL_POSITION and self.get(ct.OPERATING_MODE) == (
                ct.OPERATING_MODE_POSITION
            ):
                lo, hi = self.get(ct.MIN_POSITION_LIMIT), self.get(ct.MAX_POSITION_LIMIT)
                if not lo <= value <= hi:
                    return ERR_DATA_LIMIT, []
            if reg is ct.TORQUE_ENABLE and value == 1:
                if self.hardware_error & self.get(ct.SHUTDOWN):
                    return ERR_RESULT_FAIL, []  # only a reboot clears a shutdown
        return 0, items

    def write(self, address: int, data: bytes, now: float, *, record: bool = True) -> int:
        """WRITE: validate all, then apply all; returns the error number.

        ``record=False`` keeps the write out of :attr:`writes` (test set-up).
        """
        self.refresh(now)
        error, items = self._check_write(address, bytes(data))
        if record:
            self.writes.append(WriteRecord(now, address, bytes(data), self.torque_on, error))
        if error:
            return error
        for reg, value in items:
            was_on = self.torque_on
            self._put(reg, value)
            if reg is ct.TORQUE_ENABLE:
                if value and not was_on:
                    # Torque on: the servo holds where it is.
                    self._hold(now)
                    self._put(ct.GOAL_POSITION, int(round(self._profile.target)))
                elif not value and was_on:
                    self._hold(now)
            elif reg is ct.GOAL_POSITION and self.torque_on:
                x, v, _ = self.state(now)
                vmax, amax = self._motion_limits()
                self._profile = plan_motion(x, v, float(value), vmax, amax, now)
                if self.get(ct.PROFILE_VELOCITY) == 0 and self.get(ct.PROFILE_ACCELERATION) == 0:
                    self._profile = dataclasses.replace(self._profile, kind=ct.PROFILE_STEP)
        self.refresh(now)
        return 0

    def reboot(self, now: float) -> None:
        """REBOOT: RAM to defaults, hardware error cleared, torque off. The absolute encoder
        keeps the position within one turn; the turn count is lost."""
        x, _, _ = self.state(now)
        ticks = int(round(x)) % ct.TICKS_PER_REV
        for reg in ct.REGISTERS:
            if not reg.eeprom:
                self._put(reg, reg.default)
        self._profile = MotionProfile(now, (), float(ticks), ct.PROFILE_STEP)
        self._put(ct.GOAL_POSITION, ticks)
        self.rebooting_until = now + REBOOT_TIME_S
        self.refresh(now)


# ---------------------------------------------------------------------------------------
# The bus
# ---------------------------------------------------------------------------------------


def _termios_speeds() -> dict[int, int]:
    out = {}
    for name in dir(termios):
        if name.startswith("B") and name[1:].isdigit():
            out[getattr(termios, name)] = int(name[1:])
    return out


_TERMIOS_SPEEDS = _termios_speeds()


class DynamixelBusEmulator:
    """Emulated servos on a pseudo-terminal, served by a daemon thread.

    Parameters
    ----------
    servos : dict of int to int
        Servo ID -> model number (1020 = XM430-W350).
    baud : int
        Baud Rate (8) of every servo. A host whose serial port is set to another rate is
        not heard (as on a real bus, where it would be garbage).
    faults : EmulatorFaults, optional
        None: a perfect bus.
    return_delay_s : float, optional
        Delay before each reply; default: each servo's Return Delay Time (9), 500 us
        from the factory.
    initial_ticks : dict of int to int, optional
        Present Position of each servo at power-on (default 0).
    wire_time : bool
        Also wait the bytes' transmission time at ``baud`` (10 bits a byte).

    Examples
    --------
    >>> with DynamixelBusEmulator({1: 1020}) as emu:  # doctest: +SKIP
    ...     port = PortHandler(emu.port)
    """

    def __init__(
        self,
        servos: dict[int, int],
        *,
        baud: int = 57600,
        faults: EmulatorFaults | None = None,
        return_delay_s: float | None = None,
        initial_ticks: dict[int, int] | None = None,
        wire_time: bool = True,
    ):
        if baud not in ct.BAUD_RATES.values():
            raise RigError(
                f"DYNAMIXEL emulator: baud {baud} is not a servo baud rate "
                f"(expected one of {sorted(ct.BAUD_RATES.values())})"
            )
        for dxl_id in servos:
            if not 0 <= dxl_id <= 252:
                raise RigError(f"DYNAMIXEL emulator: servo ID {dxl_id} outside [0, 252]")
        initial_ticks = initial_ticks or {}
        faults = faults if faults is not None else EmulatorFaults()
        self.baud = baud
        self._servos = [
            EmulatedServo(i, m, baud=baud, initial_ticks=initial_ticks.get(i, 0))
            for i, m in sorted(servos.items())
        ]
        self.return_delay_s = return_delay_s
        self.wire_time = wire_time
        self.stats = EmulatorStats()
        self.rx_frames: collections.deque[bytes] = collections.deque(maxlen=256)
        """The most recent raw frames received (valid or not), for tests."""
        self._lock = threading.RLock()
        self._faults = faults
        self._rng = random.Random(faults.seed)
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._master = self._slave = -1
        self._wake_r = self._wake_w = -1
        self.port: str | None = None

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> str:
        """Open the pty and serve; returns the slave device path (give it to PortHandler)."""
        if self._thread is not None:
            raise RigError("DYNAMIXEL emulator: already started")
        self._master, self._slave = os.openpty()
        # Raw mode: no echo, no line discipline, every byte passes unchanged.
        tty.setraw(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(
            target=self._serve, name=f"dynamixel-emulator {self.port}", daemon=True
        )
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop serving and close the pty (idempotent)."""
        if self._thread is None:
            return
        self._stopping.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._thread = None

    def __enter__(self) -> DynamixelBusEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- inspection (tests) ---------------------------------------------------------------

    @property
    def faults(self) -> EmulatorFaults:
        return self._faults

    @faults.setter
    def faults(self, faults: EmulatorFaults) -> None:
        """Replace the faults (and reseed the fault RNG) while running."""
        with self._lock:
            self._faults = faults
            self._rng = random.Random(faults.seed)

    def servo(self, dxl_id: int) -> EmulatedServo:
        """The emulated servo with this ID (hold :meth:`locked` while touching it)."""
        for servo in self._servos:
            if servo.id == dxl_id:
                return servo
        raise KeyError(f"no emulated servo with ID {dxl_id}")

    def locked(self):
        """The emulator's lock, for consistent reads of servo state from another thread."""
        return self._lock

    def read_register(self, dxl_id: int, register: ct.Register) -> int:
        """A register's present value, straight from the servo's table."""
        with self._lock:
            servo = self.servo(dxl_id)
            servo.refresh(time.monotonic())
            return servo.get(register)

    def set_register(self, dxl_id: int, register: ct.Register, value: int) -> None:
        """Set a register directly, bypassing the protocol's rules (test set-up)."""
        with self._lock:
            servo = self.servo(dxl_id)
            now = time.monotonic()
            if register is ct.GOAL_POSITION or register is ct.TORQUE_ENABLE:
                # With the side effects (motion, holding), but not in the write log.
                data = ct.encode_value(value, register.size)
                servo.write(register.address, data, now, record=False)
            else:
                servo._put(register, value)

    def stats_snapshot(self) -> EmulatorStats:
        with self._lock:
            return self.stats.copy()

    # -- serving --------------------------------------------------------------------------

    def _host_baud(self) -> int | None:
        """The baud rate the host set on its end of the pty, if readable."""
        try:
            speed = termios.tcgetattr(self._slave)[5]
        except (termios.error, OSError):
            return None
        return _TERMIOS_SPEEDS.get(speed)

    def _serve(self) -> None:
        buffer = b""
        last_rx = time.monotonic()
        while not self._stopping.is_set():
            timeout = PARTIAL_TIMEOUT_S if buffer else 0.5
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], timeout)
            except OSError:
                return
            if self._wake_r in ready:
                return
            now = time.monotonic()
            if self._master in ready:
                try:
                    chunk = os.read(self._master, 4096)
                except OSError:
                    # EIO: no process has the slave open; wait for the host to reopen it.
                    time.sleep(0.01)
                    continue
                buffer += chunk
                last_rx = now
            elif buffer and now - last_rx > PARTIAL_TIMEOUT_S:
                # An incomplete packet (its length field was corrupted, or bytes were lost).
                with self._lock:
                    self.stats.rx_errors += 1
                    self.rx_frames.append(buffer)
                skip = buffer.find(HEADER, 1)
                buffer = buffer[skip:] if skip > 0 else b""
                continue
            buffer = self._drain(buffer, now)

    def _drain(self, buffer: bytes, rx_time: float) -> bytes:
        while buffer:
            try:
                packet, consumed = find_packet(buffer)
            except DynamixelPacketError as exc:
                with self._lock:
                    self.stats.rx_errors += 1
                    self.rx_frames.append(buffer[: max(exc.consumed, 1)])
                    replies = self._reply_packet_error(exc)
                buffer = buffer[max(exc.consumed, 1) :]
                self._send(replies, rx_time, 0)
                continue
            if packet is None:
                return buffer[consumed:]
            frame_len = consumed - buffer.find(HEADER)
            with self._lock:
                self.rx_frames.append(buffer[consumed - frame_len : consumed])
                replies = self._handle(packet, time.monotonic())
            buffer = buffer[consumed:]
            self._send(replies, rx_time, frame_len)
        return buffer

    def _sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)

    def _wire_s(self, n_bytes: int) -> float:
        return n_bytes * 10.0 / self.baud if self.wire_time else 0.0

    def _send(self, replies: list[tuple[EmulatedServo, bytes]], rx_time: float, rx_len: int):
        """Send replies one after another, each after its servo's return delay."""
        t = rx_time + self._wire_s(rx_len)
        for servo, data in replies:
            delay = self.return_delay_s
            if delay is None:
                with self._lock:
                    delay = servo.return_delay_s()
            t = max(t, time.monotonic()) + delay
            self._sleep_until(t)
            with self._lock:
                data = self._apply_reply_faults(data)
            if data is not None and self._late():
                time.sleep(self._faults.late_s)
                t = time.monotonic()
            if data is not None:
                try:
                    os.write(self._master, data)
                except OSError:
                    return
            t += self._wire_s(len(data) if data else 0)
        if replies:
            self._sleep_until(t)  # the bus is busy until the last byte is out

    def _late(self) -> bool:
        """Whether to hold this reply back (a draw only when late replies are asked for,
        so the seeded fates of the other faults stay as they were)."""
        if self._faults.late_rate <= 0.0:
            return False
        with self._lock:
            if self._rng.random() >= self._faults.late_rate:
                return False
            self.stats.replies_late += 1
            return True

    def _apply_reply_faults(self, data: bytes) -> bytes | None:
        # Two draws for every reply, so a seed gives the same fates in the same order.
        drop, corrupt = self._rng.random(), self._rng.random()
        index, flip = self._rng.randrange(len(data)), self._rng.randrange(1, 256)
        if drop < self._faults.drop_rate:
            self.stats.replies_dropped += 1
            return None
        if corrupt < self._faults.corrupt_rate:
            self.stats.replies_corrupted += 1
            out = bytearray(data)
            out[index] ^= flip
            data = bytes(out)
        self.stats.replies_sent += 1
        return data

    # -- protocol -------------------------------------------------------------------------

    def _listening(self, servo: EmulatedServo, now: float, host_baud: int | None) -> bool:
        """Whether the servo hears this packet, counting it (and firing faults) if so."""
        faults = self._faults
        if servo.id in faults.dead_ids or now < servo.rebooting_until:
            return False
        if host_baud is not None and host_baud != servo.baud:
            self.stats.baud_mismatches += 1
            return False
        servo.packets += 1
        limit = faults.dead_after_packets.get(servo.id)
        if limit is not None and servo.packets > limit:
            return False
        if servo.id in faults.overheat:
            servo.temperature_c = float(faults.overheat[servo.id])
        if servo.id in faults.voltage:
            servo.voltage_v = float(faults.voltage[servo.id])
        alert = faults.alert.get(servo.id)
        if alert is not None and not servo.alert_fired and servo.packets >= alert[0]:
            servo.alert_fired = True
            servo.trigger_hardware_error(int(alert[1]), now)
        servo.refresh(now)
        return True

    def _find(self, dxl_id: int) -> EmulatedServo | None:
        for servo in self._servos:
            if servo.id == dxl_id:
                return servo
        return None

    def _reply_packet_error(self, exc: DynamixelPacketError) -> list:
        """A servo answers a corrupted packet addressed to it with a CRC error; a packet
        with bad stuffing (intact CRC) with a result-fail error."""
        if exc.reason not in ("crc", "stuffing") or exc.dxl_id is None:
            return []
        servo = self._find(exc.dxl_id)
        now = time.monotonic()
        if servo is None or not self._listening(servo, now, self._host_baud()):
            return []
        number = ERR_CRC if exc.reason == "crc" else ERR_RESULT_FAIL
        return [(servo, encode_status(servo.id, servo.status_error(number)))]

    def _status(self, servo: EmulatedServo, number: int, params: bytes = b"", *, read=False):
        """A status packet, or None where Status Return Level (68) suppresses it."""
        level = servo.table[ct.STATUS_RETURN_LEVEL.address]
        if level == 0 or (level == 1 and not read):
            return None
        return (servo, encode_status(servo.id, servo.status_error(number), params))

    def _handle(self, packet: Packet, now: float) -> list[tuple[EmulatedServo, bytes]]:
        self.stats.packets_seen += 1
        self.stats.instructions[packet.instruction] += 1
        if packet.instruction == STATUS:
            return []  # another device's status (an echo on a half-duplex line)
        host_baud = self._host_baud()
        p = packet.params
        replies: list = []

        def listening(servo):
            return servo is not None and self._listening(servo, now, host_baud)

        if packet.instruction == PING:
            targets = self._servos if packet.id == BROADCAST_ID else [self._find(packet.id)]
            for servo in targets:
                if listening(servo):
                    info = ct.encode_value(servo.get(ct.MODEL_NUMBER), 2) + bytes(
                        (servo.get(ct.FIRMWARE_VERSION),)
                    )
                    # PING is answered whatever Status Return Level says.
                    replies.append((servo, encode_status(servo.id, servo.status_error(), info)))
            return replies

        if packet.instruction in (SYNC_READ, SYNC_WRITE, BULK_READ, BULK_WRITE):
            if packet.id != BROADCAST_ID:
                return []
            return self._handle_group(packet.instruction, p, now, listening)

        if packet.id == BROADCAST_ID:
            # Broadcast WRITE / REBOOT act on every servo and are never answered.
            for servo in list(self._servos):
                if listening(servo):
                    if packet.instruction == WRITE and len(p) >= 3:
                        servo.write(p[0] | p[1] << 8, p[2:], now)
                    elif packet.instruction == REBOOT:
                        servo.reboot(now)
            return []

        servo = self._find(packet.id)
        if not listening(servo):
            return []
        if packet.instruction == READ:
            if len(p) != 4:
                return [r for r in [self._status(servo, ERR_DATA_LENGTH, read=True)] if r]
            error, data = servo.read(p[0] | p[1] << 8, p[2] | p[3] << 8, now)
            return [r for r in [self._status(servo, error, data, read=True)] if r]
        if packet.instruction == WRITE:
            if len(p) < 3:
                return [r for r in [self._status(servo, ERR_DATA_LENGTH)] if r]
            error = servo.write(p[0] | p[1] << 8, p[2:], now)
            return [r for r in [self._status(servo, error)] if r]
        if packet.instruction == REBOOT:
            reply = self._status(servo, 0)
            servo.reboot(now)
            return [r for r in [reply] if r]
        # REG_WRITE, ACTION, FACTORY_RESET, CLEAR and unknown codes are not emulated.
        return [r for r in [self._status(servo, ERR_INSTRUCTION)] if r]

    def _handle_group(self, instruction: int, p: bytes, now: float, listening) -> list:
        replies: list = []
        if instruction in (SYNC_READ, SYNC_WRITE):
            if len(p) < 4:
                return []
            address, size = p[0] | p[1] << 8, p[2] | p[3] << 8
            body = p[4:]
            if instruction == SYNC_READ:
                for dxl_id in body:
                    servo = self._find(dxl_id)
                    if listening(servo):
                        error, data = servo.read(address, size, now)
                        reply = self._status(servo, error, data, read=True)
                        if reply:
                            replies.append(reply)
                return replies
            block = 1 + size
            if size == 0 or len(body) % block:
                return []  # malformed: a servo cannot tell where its data starts
            for k in range(0, len(body), block):
                servo = self._find(body[k])
                if listening(servo):
                    servo.write(address, body[k + 1 : k + block], now)
            return []
        if instruction == BULK_READ:
            if len(p) % 5:
                return []
            for k in range(0, len(p), 5):
                servo = self._find(p[k])
                if listening(servo):
                    address, size = p[k + 1] | p[k + 2] << 8, p[k + 3] | p[k + 4] << 8
                    error, data = servo.read(address, size, now)
                    reply = self._status(servo, error, data, read=True)
                    if reply:
                        replies.append(reply)
            return replies
        # BULK_WRITE: (id, address, length, data) blocks.
        k = 0
        while k + 5 <= len(p):
            dxl_id, address, size = p[k], p[k + 1] | p[k + 2] << 8, p[k + 3] | p[k + 4] << 8
            data = p[k + 5 : k + 5 + size]
            if len(data) != size:
                break
            servo = self._find(dxl_id)
            if listening(servo):
                servo.write(address, data, now)
            k += 5 + size
        return []
