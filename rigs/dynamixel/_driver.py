"""DYNAMIXEL axes over the official SDK (Protocol 2.0): start-up, moves, settle, health.

Safety policy: any exception leaving a bus operation first turns torque off on every
servo of the bus (and, through :class:`DynamixelAxisSet`, of every other bus of the set).
An axis is never left powered after an error.

Byte stuffing: the SDK's ``txPacket`` sends a packet unstuffed when stuffing would
lengthen it, so a payload containing ``FF FF FD`` (goal positions such as -131073 ticks
in extended position mode) would reach the servo corrupted. Such packets are encoded by
this package's codec, written with ``port.writePort`` and their status decoded here.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import serial
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    COMM_TX_FAIL,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)
from dynamixel_sdk.port_handler import LATENCY_TIMER
from dynamixel_sdk.protocol2_packet_handler import (
    PKT_ERROR,
    PKT_ID,
    PKT_INSTRUCTION,
    PKT_LENGTH_H,
    PKT_LENGTH_L,
    PKT_PARAMETER0,
)

from .._config import AxisConfig, SafetyConfig
from .._errors import RigError
from . import _control_table as ct
from ._codec import (
    BROADCAST_ID,
    ERR_CRC,
    ERRBIT_ALERT,
    PING,
    READ,
    REBOOT,
    SYNC_READ,
    SYNC_WRITE,
    WRITE,
    DynamixelPacketError,
    describe_status_error,
    encode_instruction,
    find_packet,
    instruction_name,
)
from ._emulator import DynamixelBusEmulator, EmulatorFaults

__all__ = [
    "SDK_BAUD_RATES",
    "BusStats",
    "DynamixelAxis",
    "DynamixelAxisSet",
    "DynamixelBus",
    "DynamixelCommError",
    "DynamixelHardwareError",
    "DynamixelStatusError",
    "ServoHealth",
    "open_dynamixel_axes",
    "sdk_would_send_unstuffed",
]

log = logging.getLogger(__name__)

SDK_BAUD_RATES = (
    9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000,
    1152000, 2000000, 2500000, 3000000, 3500000, 4000000,
)  # fmt: skip
"""The rates ``PortHandler.setBaudRate`` accepts (dynamixel-sdk 4.1.0)."""

REBOOT_WAIT_S = 2.0
"""How long a rebooted servo may take to answer a ping again."""

_EPS_RAD = 1e-9


# ---------------------------------------------------------------------------------------
# Errors and records
# ---------------------------------------------------------------------------------------


class DynamixelCommError(RigError):
    """No valid status packet after every retry (timeout or corruption), or a port error.

    Attributes
    ----------
    port : str
    servo_id : int
    instruction : str
        What was sent, e.g. ``"READ Present Position (132)"``.
    """

    def __init__(self, message: str, *, port: str, servo_id: int, instruction: str):
        super().__init__(message)
        self.port = port
        self.servo_id = servo_id
        self.instruction = instruction


class DynamixelStatusError(RigError):
    """A servo answered but refused the instruction (error number in its status packet).

    Attributes
    ----------
    port : str
    servo_id : int
    instruction : str
    error : int
        The status error byte.
    """

    def __init__(self, message: str, *, port: str, servo_id: int, instruction: str, error: int):
        super().__init__(message)
        self.port = port
        self.servo_id = servo_id
        self.instruction = instruction
        self.error = error


class DynamixelHardwareError(RigError):
    """A servo raised its alert bit: Hardware Error Status (70) names the fault.

    Attributes
    ----------
    port : str
    servo_id : int
    bits : int
        Hardware Error Status.
    names : tuple of str
        ``("overload",)`` etc.
    rebooted : bool
        The servo was rebooted (``safety.allow_reboot``); its torque is off.
    """

    def __init__(self, message: str, *, port: str, servo_id: int, bits: int, rebooted: bool):
        super().__init__(message)
        self.port = port
        self.servo_id = servo_id
        self.bits = bits
        self.names = ct.hardware_error_names(bits)
        self.rebooted = rebooted


@dataclass(frozen=True)
class ServoHealth:
    """One servo's health reading.

    Iterates as ``(name, servo_id, temperature_c, voltage_v, hardware_error_bits)``; also
    has the ``device`` and ``error`` attributes of :class:`rigs._devices.DeviceHealth`.
    """

    name: str
    servo_id: int
    temperature_c: float
    voltage_v: float
    hardware_error_bits: int
    port: str = ""

    def __iter__(self):
        return iter(
            (self.name, self.servo_id, self.temperature_c, self.voltage_v, self.hardware_error_bits)
        )

    @property
    def device(self) -> str:
        return f"axis '{self.name}' (DYNAMIXEL {self.port} ID {self.servo_id})"

    @property
    def error(self) -> str | None:
        if not self.hardware_error_bits:
            return None
        names = ", ".join(ct.hardware_error_names(self.hardware_error_bits))
        return f"hardware error: {names} (Hardware Error Status 0x{self.hardware_error_bits:02X})"


@dataclass
class BusStats:
    """What the driver did on a bus (for tests, benchmarks and logs)."""

    transactions: int = 0
    retries: int = 0
    guarded_packets: int = 0
    """Packets with FF FF FD in their payload, stuffed and sent by this package's codec."""
    sync_writes: int = 0
    sync_reads: int = 0
    fail_safe_torque_offs: int = 0


def sdk_would_send_unstuffed(instruction: int, params: bytes) -> bool:
    """True when the SDK's ``txPacket`` would send this body without its byte stuffing.

    Stuffing lengthens the packet exactly when ``FF FF FD`` occurs in instruction +
    parameters, and that is when dynamixel-sdk 4.1.0 drops it.
    """
    return b"\xff\xff\xfd" in bytes((instruction,)) + bytes(params)


def _what(instruction: int, reg: ct.Register | None = None, address: int | None = None) -> str:
    if reg is not None:
        return f"{instruction_name(instruction)} {reg.label()}"
    if address is not None:
        found = ct.register_at(address)
        label = found.label() if found else f"address {address}"
        return f"{instruction_name(instruction)} {label}"
    return instruction_name(instruction)


# ---------------------------------------------------------------------------------------
# The bus
# ---------------------------------------------------------------------------------------


class DynamixelBus:
    """One serial port with DYNAMIXEL servos (Protocol 2.0), through the official SDK.

    Parameters
    ----------
    port : str
        Serial device path (a pty slave path works; pyserial URLs do not).
    baud : int
        One of the rates the SDK accepts (``SDK_BAUD_RATES``).
    retries : int
        Further attempts after a timeout or a corrupted status packet.
    allow_reboot : bool
        Reboot a servo that raised a hardware alert (the error is still raised: torque is
        off and the run pauses; :meth:`DynamixelAxis.enable` resumes).
    label : str, optional
        Name of the port in messages (default: ``port``).

    Attributes
    ----------
    axes : dict of str to DynamixelAxis
    stats : BusStats
    on_fault : callable or None
        Called (with this bus) after the fail-safe torque-off of an error path.
    """

    def __init__(
        self,
        port: str,
        baud: int,
        *,
        retries: int = 3,
        allow_reboot: bool = False,
        label: str | None = None,
    ):
        self.port_name = port
        self.label = label or port
        self.baud = baud
        self.retries = int(retries)
        self.allow_reboot = bool(allow_reboot)
        self.axes: dict[str, DynamixelAxis] = {}
        self.stats = BusStats()
        self.on_fault: Callable[[DynamixelBus], None] | None = None
        self.unconfirmed_torque_off: list[int] = []
        self._lock = threading.RLock()
        self._depth = 0
        self._closed = False
        # How long a retried transaction waits for a straggling reply of an earlier
        # attempt: the SDK's status timeout for a short packet (two latency timers).
        self._late_reply_s = (2.0 * LATENCY_TIMER + 2.0) / 1000.0
        if baud not in SDK_BAUD_RATES:
            raise RigError(
                f"DYNAMIXEL bus {self.label}: baud {baud} is not one the SDK can set "
                f"(expected one of {', '.join(map(str, SDK_BAUD_RATES))})"
            )
        self._port = PortHandler(port)
        try:
            opened = self._port.setBaudRate(baud)  # opens the port
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RigError(
                f"DYNAMIXEL bus {self.label}: cannot open the serial port: {exc}"
            ) from exc
        if not opened:
            raise RigError(f"DYNAMIXEL bus {self.label}: cannot open the port at {baud} baud")
        self._ph = PacketHandler(2.0)

    # -- context --------------------------------------------------------------------------

    def __enter__(self) -> DynamixelBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @contextlib.contextmanager
    def guarded(self):
        """Hold the bus; on any exception, torque off every servo of the bus first."""
        failed = False
        try:
            with self._lock:
                if self._closed:
                    raise RigError(f"DYNAMIXEL bus {self.label}: used after close()")
                self._depth += 1
                try:
                    yield
                except BaseException:
                    if self._depth == 1:
                        failed = True
                        self._torque_off_all_quietly()
                    raise
                finally:
                    self._depth -= 1
        except BaseException:
            if failed and self.on_fault is not None:
                try:
                    self.on_fault(self)
                except Exception:  # noqa: BLE001 - the original error matters
                    log.exception("DYNAMIXEL bus %s: fault callback failed", self.label)
            raise

    # -- transactions ---------------------------------------------------------------------

    def _servo_label(self, dxl_id: int) -> str:
        for axis in self.axes.values():
            if axis.servo_id == dxl_id:
                return f"DYNAMIXEL {self.label} ID {dxl_id} (axis '{axis.name}')"
        return f"DYNAMIXEL {self.label} ID {dxl_id}"

    def _retrying(self, dxl_id: int, what: str, once, *, alert_ok: bool = False):
        """Run ``once() -> (comm_result, error_byte, value)`` until a valid status arrives.

        Timeouts, corrupted status packets and a servo's CRC error are retried; an error
        number is raised as DynamixelStatusError, an alert as DynamixelHardwareError.
        """
        with self._lock:
            return self._retrying_locked(dxl_id, what, once, alert_ok)

    def _note_retry(self, dxl_id: int, what: str, last: str, attempt: int) -> None:
        """Count and log one retried transaction (the capture summary reports the count)."""
        self.stats.retries += 1
        log.warning(
            "%s: %s failed (%s); retry %d of %d",
            self._servo_label(dxl_id),
            what,
            last,
            attempt,
            self.retries,
        )

    def _retrying_locked(self, dxl_id: int, what: str, once, alert_ok: bool):
        if self._closed:
            raise RigError(f"DYNAMIXEL bus {self.label}: used after close()")
        last = ""
        attempts = self.retries + 1
        for attempt in range(attempts):
            if attempt:
                self._note_retry(dxl_id, what, last, attempt)
            self.stats.transactions += 1
            try:
                result, error, value = once()
            except (serial.SerialException, OSError) as exc:
                self._port.is_using = False
                raise DynamixelCommError(
                    f"{self._servo_label(dxl_id)}: serial port error during {what}: {exc}",
                    port=self.label,
                    servo_id=dxl_id,
                    instruction=what,
                ) from exc
            finally:
                self._port.is_using = False
            if result != COMM_SUCCESS:
                last = self._ph.getTxRxResult(result) or f"result {result}"
                continue
            number = error & ~ERRBIT_ALERT
            if number == ERR_CRC:  # our packet was corrupted on the way: send it again
                last = "the servo reported a CRC error"
                continue
            if error & ERRBIT_ALERT and not alert_ok:
                self._raise_alert(dxl_id, what)
            if number:
                raise DynamixelStatusError(
                    f"{self._servo_label(dxl_id)}: {what} refused: "
                    f"{describe_status_error(number)} (status error {number})",
                    port=self.label,
                    servo_id=dxl_id,
                    instruction=what,
                    error=error,
                )
            if attempt:
                # An earlier attempt's reply may still be on its way; it would be taken
                # for the answer to the next instruction (clearPort runs before each
                # send, so it only drops what has already arrived). Let it land, drop it.
                time.sleep(self._late_reply_s)
                self._port.clearPort()
            return value
        raise DynamixelCommError(
            f"{self._servo_label(dxl_id)}: no valid status for {what} after {attempts} "
            f"attempt{'s' if attempts > 1 else ''} (expected a status packet; last: {last})",
            port=self.label,
            servo_id=dxl_id,
            instruction=what,
        )

    def _raise_alert(self, dxl_id: int, what: str) -> None:
        bits = self.read(dxl_id, ct.HARDWARE_ERROR_STATUS, alert_ok=True)
        rebooted = False
        if self.allow_reboot:
            self._reboot(dxl_id)
            rebooted = True
        names = ", ".join(ct.hardware_error_names(bits)) or "no bits set"
        raise DynamixelHardwareError(
            f"{self._servo_label(dxl_id)}: hardware error during {what}: {names} "
            f"(Hardware Error Status 0x{bits:02X}); torque is off"
            + (
                "; the servo was rebooted (safety.allow_reboot), check the axis before resuming"
                if rebooted
                else "; reboot the servo (power cycle, or safety.allow_reboot) once the cause "
                "is removed"
            ),
            port=self.label,
            servo_id=dxl_id,
            bits=bits,
            rebooted=rebooted,
        )

    def _guarded_txrx(self, dxl_id: int, instruction: int, params: bytes):
        """Send a packet stuffed by our codec and decode its status ourselves."""
        packet = encode_instruction(dxl_id, instruction, params)
        port = self._port
        port.is_using = True
        port.clearPort()
        if port.writePort(packet) != len(packet):
            return COMM_TX_FAIL, 0, b""
        self.stats.guarded_packets += 1
        if dxl_id == BROADCAST_ID:
            return COMM_SUCCESS, 0, b""
        # The SDK's own timeout for a status packet (port_handler.setPacketTimeout).
        timeout_ms = port.tx_time_per_byte * (len(packet) + 11) + LATENCY_TIMER * 2.0 + 2.0
        deadline = time.monotonic() + timeout_ms / 1000.0
        buffer = b""
        corrupt = False
        while True:
            chunk = port.readPort(1024)
            if chunk:
                buffer += bytes(chunk)
            while buffer:
                try:
                    status, consumed = find_packet(buffer)
                except DynamixelPacketError as exc:
                    corrupt = True
                    buffer = buffer[max(exc.consumed, 1) :]
                    continue
                buffer = buffer[consumed:]
                if status is None:
                    break
                if status.is_status and status.id == dxl_id:
                    return COMM_SUCCESS, status.error, status.params
            if time.monotonic() > deadline:
                return (COMM_RX_CORRUPT if corrupt or buffer else COMM_RX_TIMEOUT), 0, b""
            if not chunk:
                time.sleep(0.0002)

    # -- primitives: one instruction each, retried; no fail-safe (public operations, and
    #    callers composing several primitives, hold the bus through guarded()) -----------

    def ping(self, dxl_id: int) -> int:
        """PING a known ID; returns its model number."""

        def once():
            model, result, error = self._ph.ping(self._port, dxl_id)
            return result, error, model

        return self._retrying(dxl_id, _what(PING), once)

    def read_block(self, dxl_id: int, address: int, size: int, *, alert_ok: bool = False) -> bytes:
        """READ ``size`` bytes from ``address``."""

        def once():
            # The SDK's readTxRx, but checking the status's own LENGTH field: readTxRx
            # slices ``size`` bytes from wherever the parameters start, so a shorter
            # stale status (a 2-byte READ's reply arriving late) passes as ``size``
            # bytes with its CRC read as data (seen: a position of 808,108 radians).
            tx = [0] * 14
            tx[PKT_ID], tx[PKT_LENGTH_L], tx[PKT_LENGTH_H], tx[PKT_INSTRUCTION] = dxl_id, 7, 0, READ
            tx[PKT_PARAMETER0 : PKT_PARAMETER0 + 4] = ct.encode_value(address, 2) + ct.encode_value(
                size, 2
            )
            rx, result, _ = self._ph.txRxPacket(self._port, tx)
            if result != COMM_SUCCESS:
                return result, 0, b""
            error = rx[PKT_ERROR]
            if error & ~ERRBIT_ALERT:
                return result, error, b""
            if rx[PKT_LENGTH_L] | rx[PKT_LENGTH_H] << 8 != size + 4:
                # A status of the wrong length (a stale reply): not the answer to this READ.
                return COMM_RX_CORRUPT, 0, b""
            return result, error, bytes(rx[PKT_PARAMETER0 + 1 : PKT_PARAMETER0 + 1 + size])

        return self._retrying(dxl_id, _what(READ, address=address), once, alert_ok=alert_ok)

    def read(self, dxl_id: int, reg: ct.Register, *, alert_ok: bool = False) -> int:
        """READ one register's value (signed where the register is)."""
        data = self.read_block(dxl_id, reg.address, reg.size, alert_ok=alert_ok)
        return ct.decode_value(data, signed=reg.signed)

    def write_block(self, dxl_id: int, address: int, data: bytes, *, alert_ok=False) -> None:
        """WRITE bytes at ``address`` and wait for the status."""
        data = bytes(data)
        params = ct.encode_value(address, 2) + data
        if sdk_would_send_unstuffed(WRITE, params):

            def once():
                return self._guarded_txrx(dxl_id, WRITE, params)

        else:

            def once():
                result, error = self._ph.writeTxRx(
                    self._port, dxl_id, address, len(data), list(data)
                )
                return result, error, None

        self._retrying(dxl_id, _what(WRITE, address=address), once, alert_ok=alert_ok)

    def write(self, dxl_id: int, reg: ct.Register, value: int, *, alert_ok=False) -> None:
        """WRITE one register."""
        self.write_block(dxl_id, reg.address, ct.encode_value(value, reg.size), alert_ok=alert_ok)

    def _write_no_status(self, dxl_id: int, reg: ct.Register, value: int) -> None:
        """WRITE without waiting (for a servo whose Status Return Level hides the status),
        then let a possible status pass and discard it."""
        self._ph.writeTxOnly(
            self._port, dxl_id, reg.address, reg.size, list(ct.encode_value(value, reg.size))
        )
        self._port.is_using = False
        time.sleep(0.005 + 30 * self._port.tx_time_per_byte / 1000.0)
        self._port.clearPort()

    def sync_write(self, reg: ct.Register, values: dict[int, int]) -> None:
        """One SYNC_WRITE of ``reg`` to several servos (no status packets)."""
        blocks = {i: ct.encode_value(v, reg.size) for i, v in values.items()}
        params = ct.encode_value(reg.address, 2) + ct.encode_value(reg.size, 2)
        params += b"".join(bytes((i,)) + d for i, d in blocks.items())
        what = _what(SYNC_WRITE, reg)
        if sdk_would_send_unstuffed(SYNC_WRITE, params):

            def once():
                return self._guarded_txrx(BROADCAST_ID, SYNC_WRITE, params)

        else:
            group = GroupSyncWrite(self._port, self._ph, reg.address, reg.size)
            for dxl_id, data in blocks.items():
                group.addParam(dxl_id, list(data))

            def once():
                return group.txPacket(), 0, None

        self.stats.sync_writes += 1
        self._retrying(next(iter(values)), what, once)

    def sync_read(
        self, address: int, size: int, ids: list[int], *, alert_ok: bool = False
    ) -> dict[int, bytes]:
        """One SYNC_READ (GroupSyncRead); returns ``{id: bytes}``.

        The statuses are collected with ``readRx`` one servo at a time (what
        ``GroupSyncRead.rxPacket`` does) so that each servo's error byte is seen too.
        """
        with self._lock:
            if self._closed:
                raise RigError(f"DYNAMIXEL bus {self.label}: used after close()")
            return self._sync_read_locked(address, size, ids, alert_ok)

    def _sync_read_locked(self, address, size, ids, alert_ok) -> dict[int, bytes]:
        what = _what(SYNC_READ, address=address)
        group = GroupSyncRead(self._port, self._ph, address, size)
        for dxl_id in ids:
            group.addParam(dxl_id)
        attempts = self.retries + 1
        last, failed_id = "", ids[0]
        self.stats.sync_reads += 1
        for attempt in range(attempts):
            if attempt:
                self._note_retry(failed_id, what, last, attempt)
            self.stats.transactions += 1
            try:
                result = group.txPacket()
                out: dict[int, bytes] = {}
                errors: dict[int, int] = {}
                if result == COMM_SUCCESS:
                    for dxl_id in ids:
                        data, result, error = self._ph.readRx(self._port, dxl_id, size)
                        number = error & ~ERRBIT_ALERT
                        if result == COMM_SUCCESS and number == ERR_CRC:
                            result = COMM_RX_CORRUPT
                        elif result == COMM_SUCCESS and not number and len(data) != size:
                            result = COMM_RX_CORRUPT
                        if result != COMM_SUCCESS:
                            failed_id = dxl_id
                            break
                        out[dxl_id], errors[dxl_id] = bytes(data), error
            except (serial.SerialException, OSError) as exc:
                raise DynamixelCommError(
                    f"DYNAMIXEL bus {self.label}: serial port error during {what}: {exc}",
                    port=self.label,
                    servo_id=failed_id,
                    instruction=what,
                ) from exc
            finally:
                self._port.is_using = False
            if result != COMM_SUCCESS:
                last = self._ph.getTxRxResult(result) or f"result {result}"
                continue
            for dxl_id in ids:
                error = errors[dxl_id]
                if error & ERRBIT_ALERT and not alert_ok:
                    self._raise_alert(dxl_id, what)
                if error & ~ERRBIT_ALERT:
                    raise DynamixelStatusError(
                        f"{self._servo_label(dxl_id)}: {what} refused: "
                        f"{describe_status_error(error & ~ERRBIT_ALERT)}",
                        port=self.label,
                        servo_id=dxl_id,
                        instruction=what,
                        error=error,
                    )
            return out
        raise DynamixelCommError(
            f"{self._servo_label(failed_id)}: no valid status for {what} after {attempts} "
            f"attempt{'s' if attempts > 1 else ''} (expected a status packet; last: {last})",
            port=self.label,
            servo_id=failed_id,
            instruction=what,
        )

    def _reboot(self, dxl_id: int) -> None:
        """REBOOT, wait until the servo answers again, and mark its axis for set-up."""
        axis = next((a for a in self.axes.values() if a.servo_id == dxl_id), None)

        def once():
            result, error = self._ph.reboot(self._port, dxl_id)
            return result, error, None

        self._retrying(dxl_id, _what(REBOOT), once, alert_ok=True)
        deadline = time.monotonic() + REBOOT_WAIT_S
        while True:
            model, result, _ = self._ph.ping(self._port, dxl_id)
            self._port.is_using = False
            if result == COMM_SUCCESS:
                break
            if time.monotonic() > deadline:
                raise DynamixelCommError(
                    f"{self._servo_label(dxl_id)}: no answer to PING within "
                    f"{REBOOT_WAIT_S:.0f} s of a REBOOT",
                    port=self.label,
                    servo_id=dxl_id,
                    instruction="PING",
                )
        if axis is not None:
            axis._after_reboot()

    def _torque_off_all_quietly(self) -> None:
        """Fail-safe: torque off every servo of the bus; never raises."""
        self.stats.fail_safe_torque_offs += 1
        self._port.is_using = False
        ids = [axis.servo_id for axis in self.axes.values()]
        for axis in self.axes.values():
            axis.enabled = False
        if not ids:
            return
        try:
            # One packet reaches every servo still listening at once.
            group = GroupSyncWrite(self._port, self._ph, ct.TORQUE_ENABLE.address, 1)
            for dxl_id in ids:
                group.addParam(dxl_id, [0])
            group.txPacket()
        except Exception:  # noqa: BLE001 - keep going: each servo is confirmed below
            pass
        finally:
            self._port.is_using = False
        unconfirmed = []
        for dxl_id in ids:
            for _ in range(self.retries + 1):
                try:
                    result, _error = self._ph.write1ByteTxRx(
                        self._port, dxl_id, ct.TORQUE_ENABLE.address, 0
                    )
                except Exception:  # noqa: BLE001
                    result = COMM_TX_FAIL
                finally:
                    self._port.is_using = False
                if result == COMM_SUCCESS:
                    break
            else:
                unconfirmed.append(dxl_id)
        self.unconfirmed_torque_off = unconfirmed
        if unconfirmed:
            log.error(
                "DYNAMIXEL bus %s: torque off not confirmed by ID %s",
                self.label,
                ", ".join(map(str, unconfirmed)),
            )

    # -- public operations ----------------------------------------------------------------

    def move_together(self, targets: dict[str, float]) -> None:
        """Start moving several axes of this bus with ONE SYNC_WRITE of Goal Position.

        Every target is checked before anything is sent; then the goals are read back in
        one SYNC_READ, which also catches a lost sync write and any alert.

        Parameters
        ----------
        targets : dict of str to float
            Axis name -> angle, radians.
        """
        with self.guarded():
            plan: dict[DynamixelAxis, int] = {}
            for name, angle in targets.items():
                axis = self.axes.get(name)
                if axis is None:
                    raise RigError(
                        f"DYNAMIXEL bus {self.label}: no axis '{name}' "
                        f"(expected one of {', '.join(sorted(self.axes))})"
                    )
                plan[axis] = axis._goal_ticks_for(angle)
            if not plan:
                return
            raw = {axis.servo_id: ticks - axis._turn_offset for axis, ticks in plan.items()}
            ids = list(raw)
            for _attempt in range(self.retries + 1):
                self.sync_write(ct.GOAL_POSITION, raw)
                landed = self.sync_read(ct.GOAL_POSITION.address, 4, ids)
                missing = [i for i in ids if ct.decode_value(landed[i], signed=True) != raw[i]]
                if not missing:
                    break
                self.stats.retries += 1
            else:
                raise DynamixelCommError(
                    f"{self._servo_label(missing[0])}: SYNC_WRITE Goal Position (116) did not "
                    f"land after {self.retries + 1} attempts (expected {raw[missing[0]]}, "
                    f"read back {ct.decode_value(landed[missing[0]], signed=True)})",
                    port=self.label,
                    servo_id=missing[0],
                    instruction="SYNC_WRITE Goal Position (116)",
                )
            for axis, ticks in plan.items():
                axis._goal_sent(ticks)

    def read_positions(self) -> dict[str, float]:
        """Every axis's angle (radians) from one SYNC_READ of Present Position."""
        with self.guarded():
            axes = list(self.axes.values())
            data = self.sync_read(ct.PRESENT_POSITION.address, 4, [a.servo_id for a in axes])
            out = {}
            for axis in axes:
                raw = ct.decode_value(data[axis.servo_id], signed=True)
                out[axis.name] = axis._angle_from_raw(raw)
            return out

    def health(self) -> list[ServoHealth]:
        """Temperature, supply voltage and Hardware Error Status of every servo (two
        SYNC_READs; alerts are reported, not raised)."""
        with self.guarded():
            axes = list(self.axes.values())
            if not axes:
                return []
            ids = [a.servo_id for a in axes]
            # 144: Present Input Voltage (2 bytes), 146: Present Temperature (1 byte).
            measured = self.sync_read(ct.PRESENT_INPUT_VOLTAGE.address, 3, ids, alert_ok=True)
            errors = self.sync_read(ct.HARDWARE_ERROR_STATUS.address, 1, ids, alert_ok=True)
            out = []
            for axis in axes:
                m = measured[axis.servo_id]
                out.append(
                    ServoHealth(
                        axis.name,
                        axis.servo_id,
                        float(m[2]),
                        ct.volts_from_raw(m[0] | m[1] << 8),
                        errors[axis.servo_id][0],
                        port=self.label,
                    )
                )
            return out

    def close(self) -> None:
        """Torque off every servo, then close the port (idempotent; never raises)."""
        with self._lock:
            if self._closed:
                return
            try:
                self._torque_off_all_quietly()
            finally:
                self._closed = True
                try:
                    self._port.closePort()
                except Exception:  # noqa: BLE001 - closing on an error path
                    log.exception("DYNAMIXEL bus %s: closing the port failed", self.label)


# ---------------------------------------------------------------------------------------
# One axis
# ---------------------------------------------------------------------------------------


class DynamixelAxis:
    """A rotary axis driven by one DYNAMIXEL servo (implements :class:`rigs.Axis`).

    Construction runs the start-up sequence: PING the configured ID and check its model
    number, torque off, configure the EEPROM (operating mode, position limits) and the
    profile, torque on.

    The axis reads ``homing_offset_deg + motor_turns * 360 / gear_ratio``. A travel that
    fits in one motor turn (0..4095 ticks) uses Position Control Mode with the limits
    written to Min/Max Position Limit (48, 52), enforced by the servo too; any other uses
    Extended Position Control Mode (+-256 turns), where the servo ignores those limits and
    only this driver enforces them.

    Parameters
    ----------
    bus : DynamixelBus
    name : str
    config : AxisConfig
    """

    def __init__(self, bus: DynamixelBus, name: str, config: AxisConfig):
        self.bus = bus
        self.name = name
        self.config = config
        self.servo_id = int(config.servo_id)
        self.enabled = False
        if config.min_deg >= config.max_deg:
            raise RigError(
                f"axis '{name}': min_deg ({config.min_deg}) must be below max_deg "
                f"({config.max_deg})"
            )
        for other in bus.axes.values():
            if other.servo_id == self.servo_id or other.name == name:
                raise RigError(
                    f"DYNAMIXEL bus {bus.label}: axis '{name}' with ID {self.servo_id} "
                    f"clashes with axis '{other.name}' (ID {other.servo_id})"
                )
        self._gear = float(config.gear_ratio)
        self._offset_deg = float(config.homing_offset_deg)
        self._min_rad = math.radians(config.min_deg)
        self._max_rad = math.radians(config.max_deg)
        self._min_ticks = self._ticks(config.min_deg)
        self._max_ticks = self._ticks(config.max_deg)
        self._velocity_units = ct.profile_velocity_from_deg_s(config.max_speed_deg_s, self._gear)
        self._accel_units = ct.profile_acceleration_from_deg_s2(config.max_accel_deg_s2, self._gear)
        fits_one_turn = 0 <= self._min_ticks and self._max_ticks < ct.TICKS_PER_REV
        self.operating_mode = (
            ct.OPERATING_MODE_POSITION if fits_one_turn else ct.OPERATING_MODE_EXTENDED_POSITION
        )
        if max(abs(self._min_ticks), abs(self._max_ticks)) > ct.EXTENDED_POSITION_RANGE:
            raise RigError(
                f"axis '{name}': travel [{config.min_deg}, {config.max_deg}] deg with "
                f"gear_ratio {self._gear} needs motor positions beyond +-256 turns"
            )
        self._turn_offset = 0  # ticks added to the servo's reading (restored after a reboot)
        self._last_ticks: int | None = None
        self._goal: int | None = None
        self._settled_since: float | None = None
        self.needs_setup = True
        bus.axes[name] = self
        try:
            with bus.guarded():
                self._start_up()
        except BaseException:
            bus.axes.pop(name, None)
            raise

    # -- conversions ----------------------------------------------------------------------

    def _ticks(self, axis_deg: float) -> int:
        return ct.ticks_from_axis_deg(
            axis_deg, gear_ratio=self._gear, homing_offset_deg=self._offset_deg
        )

    def _angle_from_raw(self, raw: int) -> float:
        ticks = raw + self._turn_offset
        self._last_ticks = ticks
        deg = ct.axis_deg_from_ticks(
            ticks, gear_ratio=self._gear, homing_offset_deg=self._offset_deg
        )
        return math.radians(deg)

    def _where(self) -> str:
        return f"axis '{self.name}' (DYNAMIXEL {self.bus.label} ID {self.servo_id})"

    # -- start-up -------------------------------------------------------------------------

    def _start_up(self) -> None:
        bus, dxl_id, config = self.bus, self.servo_id, self.config
        try:
            model = bus.ping(dxl_id)
        except DynamixelHardwareError as exc:
            if not exc.rebooted:
                raise
            model = bus.ping(dxl_id)  # rebooted with the operator's consent; a new alert raises
        if model != config.model_number:
            raise RigError(
                f"{self._where()}: expected model {ct.model_name(config.model_number)} "
                f"(axes.{self.name}.model_number), found {ct.model_name(model)}"
            )
        self._setup()
        self.enable()

    def _setup(self) -> None:
        """Torque off, EEPROM (only now: it is locked while torque is on), profile."""
        bus, dxl_id = self.bus, self.servo_id
        try:
            level = bus.read(dxl_id, ct.STATUS_RETURN_LEVEL)
        except DynamixelCommError:
            level = 0  # a servo at level 0 answers nothing but PING
        if level != 2:
            bus._write_no_status(dxl_id, ct.STATUS_RETURN_LEVEL, 2)
            bus.read(dxl_id, ct.STATUS_RETURN_LEVEL)
        bus.write(dxl_id, ct.TORQUE_ENABLE, 0)
        self.enabled = False
        # Drive Mode (10) and Operating Mode (11) in one read.
        drive, mode = bus.read_block(dxl_id, ct.DRIVE_MODE.address, 2)
        if drive & ct.DRIVE_MODE_TIME_BASED_PROFILE:
            # Profile registers must mean velocity and acceleration, not times.
            bus.write(dxl_id, ct.DRIVE_MODE, drive & ~ct.DRIVE_MODE_TIME_BASED_PROFILE)
        if mode != self.operating_mode:
            bus.write(dxl_id, ct.OPERATING_MODE, self.operating_mode)
        # Velocity Limit (44) to Min Position Limit (52): one read.
        block = bus.read_block(dxl_id, ct.VELOCITY_LIMIT.address, 12)
        velocity_limit = ct.decode_value(block[0:4])
        if self._velocity_units > velocity_limit:
            top = ct.deg_s_from_profile_velocity(velocity_limit, self._gear)
            raise RigError(
                f"{self._where()}: max_speed_deg_s = {self.config.max_speed_deg_s} needs "
                f"Profile Velocity {self._velocity_units}, above the servo's Velocity Limit "
                f"(44) of {velocity_limit} ({top:.1f} deg/s of the axis); lower "
                f"axes.{self.name}.max_speed_deg_s or raise the servo's Velocity Limit"
            )
        if self.operating_mode == ct.OPERATING_MODE_POSITION:
            limits = ct.encode_value(self._max_ticks, 4) + ct.encode_value(self._min_ticks, 4)
            if bytes(block[4:12]) != limits:  # spare the EEPROM an identical write
                bus.write_block(dxl_id, ct.MAX_POSITION_LIMIT.address, limits)
        # Profile Acceleration (108) and Profile Velocity (112): one 8-byte write.
        bus.write_block(
            dxl_id,
            ct.PROFILE_ACCELERATION.address,
            ct.encode_value(self._accel_units, 4) + ct.encode_value(self._velocity_units, 4),
        )
        raw = bus.read(dxl_id, ct.PRESENT_POSITION)
        here = self._angle_from_raw(raw)
        if not self._min_rad - 1e-6 <= here <= self._max_rad + 1e-6:
            log.warning(
                "%s: present reading %.2f deg is outside the limits [%s, %s] deg",
                self._where(),
                math.degrees(here),
                self.config.min_deg,
                self.config.max_deg,
            )
        self.needs_setup = False

    def _after_reboot(self) -> None:
        """A reboot loses the turn count (the encoder is absolute within one turn) and
        the RAM: restore the turns from the last reading, set up again before moving."""
        self.enabled = False
        self.needs_setup = True
        raw = self.bus.read(self.servo_id, ct.PRESENT_POSITION, alert_ok=True)
        if self._last_ticks is not None:
            turns = round((self._last_ticks - raw) / ct.TICKS_PER_REV)
            self._turn_offset = int(turns) * ct.TICKS_PER_REV
        self._angle_from_raw(raw)

    # -- Axis protocol --------------------------------------------------------------------

    def enable(self) -> None:
        """Torque on (after set-up again if the servo was rebooted)."""
        with self.bus.guarded():
            if self.needs_setup:
                self._setup()
            self.bus.write(self.servo_id, ct.TORQUE_ENABLE, 1)
            self.enabled = True
            self._goal = None
            self._settled_since = None

    def _goal_ticks_for(self, angle_rad: float) -> int:
        """Validate a target; its motor position in ticks (turn count included)."""
        if not self.enabled:
            raise RigError(f"{self._where()}: move while torque is off")
        if not math.isfinite(angle_rad) or not (
            self._min_rad - _EPS_RAD <= angle_rad <= self._max_rad + _EPS_RAD
        ):
            raise RigError(
                f"{self._where()}: target {math.degrees(angle_rad):.3f} deg outside the "
                f"limits [{self.config.min_deg}, {self.config.max_deg}] deg"
            )
        ticks = self._ticks(math.degrees(angle_rad))
        return min(max(ticks, self._min_ticks), self._max_ticks)

    def _goal_sent(self, ticks: int) -> None:
        self._goal = ticks
        self._settled_since = None

    def move_to(self, angle_rad: float) -> None:
        """Start a move to an absolute angle (radians); returns at once."""
        with self.bus.guarded():
            ticks = self._goal_ticks_for(angle_rad)
            self.bus.write(self.servo_id, ct.GOAL_POSITION, ticks - self._turn_offset)
            self._goal_sent(ticks)

    def position(self) -> float:
        """Present angle, radians (one READ of Present Position)."""
        with self.bus.guarded():
            return self._angle_from_raw(self.bus.read(self.servo_id, ct.PRESENT_POSITION))

    def is_settled(self) -> bool:
        """The servo reports in-position and not moving, continuously for ``settle_s``.

        One READ of Moving (122) and Moving Status (123) per call; the settle time runs
        from the first call that saw the servo at rest.
        """
        with self.bus.guarded():
            if not self.enabled:
                raise RigError(f"{self._where()}: torque is off; it cannot settle")
            moving, status = self.bus.read_block(self.servo_id, ct.MOVING.address, 2)
            now = time.monotonic()
            if moving or not status & ct.MOVING_STATUS_IN_POSITION:
                self._settled_since = None
                return False
            if self._settled_since is None:
                self._settled_since = now
            return now - self._settled_since >= self.config.settle_s

    def stop(self) -> None:
        """Stop as soon as the profile's deceleration allows: the goal becomes the point
        where braking from the present velocity ends (within the limits)."""
        with self.bus.guarded():
            block = self.bus.read_block(self.servo_id, ct.PRESENT_VELOCITY.address, 8)
            velocity = ct.ticks_per_s(ct.decode_value(block[0:4], signed=True))
            raw = ct.decode_value(block[4:8], signed=True)
            self._angle_from_raw(raw)
            accel = ct.ticks_per_s2(self._accel_units)
            braking = math.copysign(velocity * velocity / (2.0 * accel), velocity)
            ticks = int(round(raw + self._turn_offset + braking))
            ticks = min(max(ticks, self._min_ticks), self._max_ticks)
            if self.enabled:
                self.bus.write(self.servo_id, ct.GOAL_POSITION, ticks - self._turn_offset)
                self._goal_sent(ticks)

    def disable(self) -> None:
        """Torque off: the axis is free to turn by hand."""
        with self.bus.guarded():
            self.enabled = False
            self.bus.write(self.servo_id, ct.TORQUE_ENABLE, 0, alert_ok=True)


# ---------------------------------------------------------------------------------------
# Axis sets
# ---------------------------------------------------------------------------------------


class DynamixelAxisSet:
    """The DYNAMIXEL axes of a rig, grouped by bus (what :func:`open_dynamixel_axes` returns).

    An error on one bus turns torque off on the others too.

    Attributes
    ----------
    axes : dict of str to DynamixelAxis
    buses : list of DynamixelBus
    emulators : list of DynamixelBusEmulator
        Started for ``port = "emulator"``; stopped by :meth:`close`.
    """

    def __init__(self, buses: list[DynamixelBus], emulators: list | None = None):
        self.buses = list(buses)
        self.emulators = list(emulators or [])
        self.axes: dict[str, DynamixelAxis] = {}
        for bus in self.buses:
            self.axes.update(bus.axes)
            bus.on_fault = self._fault
        self._closed = False

    def _fault(self, failed: DynamixelBus | None) -> None:
        for bus in self.buses:
            if bus is not failed and not bus.closed:
                with bus._lock:
                    bus._torque_off_all_quietly()

    def __enter__(self) -> DynamixelAxisSet:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def move_together(self, targets: dict[str, float]) -> None:
        """Start moving axes at once: one SYNC_WRITE of Goal Position per bus.

        Parameters
        ----------
        targets : dict of str to float
            Axis name -> angle, radians. Every target is checked before any is sent.
        """
        unknown = [n for n in targets if n not in self.axes]
        if unknown:
            raise RigError(
                f"DYNAMIXEL axes: no axis '{unknown[0]}' (expected one of "
                f"{', '.join(sorted(self.axes))})"
            )
        try:
            for name, angle in targets.items():
                self.axes[name]._goal_ticks_for(angle)
        except BaseException:
            self._fault(None)  # the same policy as on a bus: no servo powered after an error
            raise
        for bus in self.buses:
            mine = {n: a for n, a in targets.items() if n in bus.axes}
            if mine:
                bus.move_together(mine)

    def read_positions(self) -> dict[str, float]:
        """Every axis's angle, radians (one SYNC_READ per bus)."""
        out: dict[str, float] = {}
        for bus in self.buses:
            out.update(bus.read_positions())
        return out

    def health(self) -> list[ServoHealth]:
        """Health readings of every servo."""
        out: list[ServoHealth] = []
        for bus in self.buses:
            out.extend(bus.health())
        return out

    def close(self) -> None:
        """Torque off every servo, close the ports, stop the emulators (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            for bus in self.buses:
                bus.close()
        finally:
            for emulator in self.emulators:
                emulator.stop()


def _emulator_start_ticks(config: AxisConfig) -> int:
    """Where an emulated servo powers on: the axis at 0 deg, or the nearest limit."""
    start = min(max(0.0, config.min_deg), config.max_deg)
    return ct.ticks_from_axis_deg(
        start, gear_ratio=config.gear_ratio, homing_offset_deg=config.homing_offset_deg
    )


def open_dynamixel_axes(
    axes: dict[str, AxisConfig],
    safety: SafetyConfig,
    *,
    emulator_ok: bool = True,
    faults: EmulatorFaults | None = None,
) -> DynamixelAxisSet:
    """Open the DYNAMIXEL axes of a rig: one bus per port, every axis started up.

    Parameters
    ----------
    axes : dict of str to AxisConfig
        Axis name -> configuration (``driver = "dynamixel"``).
    safety : SafetyConfig
        ``comm_retries`` and ``allow_reboot`` apply to every bus.
    emulator_ok : bool
        Accept ``port = "emulator"``: a :class:`DynamixelBusEmulator` with the configured
        IDs and model numbers, owned by the returned set.
    faults : EmulatorFaults, optional
        Faults of the emulated buses (tests, rehearsals).

    Raises
    ------
    RigError
        Naming the axis, port and servo; every bus already opened is closed (torque off).
    """
    groups: dict[str, dict[str, AxisConfig]] = {}
    for name, config in axes.items():
        if config.driver != "dynamixel":
            raise RigError(f"axis '{name}': driver {config.driver!r}, expected 'dynamixel'")
        if not config.port:
            raise RigError(f"axis '{name}': no port (a serial device path or 'emulator')")
        groups.setdefault(config.port, {})[name] = config
    for port, group in groups.items():
        bauds = {c.baud for c in group.values()}
        if len(bauds) > 1:
            raise RigError(
                f"DYNAMIXEL bus {port}: axes {', '.join(sorted(group))} share the port but "
                f"not the baud ({', '.join(map(str, sorted(bauds)))}); expected one baud"
            )
        ids: dict[int, str] = {}
        for name, config in group.items():
            if config.servo_id in ids:
                raise RigError(
                    f"DYNAMIXEL bus {port}: axes '{ids[config.servo_id]}' and '{name}' both "
                    f"use servo ID {config.servo_id}"
                )
            ids[config.servo_id] = name
    buses: list[DynamixelBus] = []
    emulators: list[DynamixelBusEmulator] = []
    try:
        for port, group in groups.items():
            baud = next(iter(group.values())).baud
            path, label = port, port
            if port == "emulator":
                if not emulator_ok:
                    raise RigError(
                        f"axes {', '.join(sorted(group))}: port 'emulator' is not allowed here"
                    )
                emulator = DynamixelBusEmulator(
                    {c.servo_id: c.model_number for c in group.values()},
                    baud=baud,
                    faults=faults,
                    initial_ticks={c.servo_id: _emulator_start_ticks(c) for c in group.values()},
                )
                emulators.append(emulator)
                path = emulator.start()
                label = f"emulator ({path})"
            bus = DynamixelBus(
                path,
                baud,
                retries=safety.comm_retries,
                allow_reboot=safety.allow_reboot,
                label=label,
            )
            buses.append(bus)
            for name, config in group.items():
                DynamixelAxis(bus, name, config)
        return DynamixelAxisSet(buses, emulators)
    except BaseException:
        for bus in buses:
            bus.close()
        for emulator in emulators:
            emulator.stop()
        raise
