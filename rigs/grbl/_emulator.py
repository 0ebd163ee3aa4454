"""A byte-level GRBL 1.1 emulator behind a pseudo-terminal.

The driver talks to it exactly as to a controller on ``/dev/ttyUSB0``: through
``serial.Serial`` on the pty's slave path. Motion runs on the wall clock.

What it models (GRBL 1.1h on an Arduino, machine units = motor degrees):

* lines end with ``\\n`` or ``\\r`` (an empty line is answered ``ok``, as GRBL does);
  replies end with ``\\r\\n``; ``?``, ``!``, ``~`` and ``0x18`` are picked off the byte
  stream wherever they are, and never answered with ``ok``;
* ``G0``/``G1`` (``F``), ``G90``/``G91``, ``G53``, ``G17``/``G21``/``G54``/``G94``
  accepted as no-ops; anything else is error:20. Every block is one straight line in joint
  space: its speed and acceleration are the largest that keep each axis within its
  ``$11x`` rate and ``$12x`` acceleration, so all axes start and arrive together.
  Profiles are trapezoidal, rest to rest (no look-ahead blending between queued blocks),
  at most 15 blocks are queued (GRBL's planner) and the ``ok`` of a motion line comes when
  the block is queued, not when it has run. Positions are quantised to steps (``$10x``);
* soft limits as GRBL does them, in negative space: with ``$20=1`` every target must lie
  in ``[-$13x, 0]``, else ``ALARM:2`` and ``[MSG:Reset to continue]``: nothing but ``?``
  and a soft reset is served until a reset, after which the controller is locked
  (error:9 for G-code) until ``$X`` or ``$H``;
* ``$H`` moves every axis to 0 at the ``$25`` seek rate (no switch search, no ``$27``
  pull-off: a real GRBL ends homing at ``-$27``), state ``Home``, ``ok`` when done; with
  ``$22=1`` the emulator powers up locked in Alarm, as GRBL does;
* ``!`` decelerates to ``Hold:1`` then ``Hold:0``, ``~`` resumes; a soft reset in motion
  gives ``ALARM:3`` (position kept where the steppers stopped), after a completed hold
  none; ``$SLP`` sleeps until a reset (then Alarm);
* ``$$`` (listing), ``$N=value`` (writes, not persisted), ``$X``, ``$G``, ``$I``, ``$``.

Not modelled: the 128-byte receive buffer (input is unbounded; a host that streams
with character counting never notices), jogging, arcs, probing, overrides, work
offsets (WCO is always 0), baud-rate timing.
"""

from __future__ import annotations

import math
import os
import random
import select
import sys
import threading
import time
import traceback
import tty
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from ._protocol import (
    AXIS_LETTERS,
    LINE_BUFFER_SIZE,
    WELCOME,
    GcodeSyntaxError,
    format_setting_line,
    format_status,
    parse_words,
    preprocess_line,
)

__all__ = [
    "DEFAULT_SETTINGS",
    "GrblCounters",
    "GrblEmulator",
    "GrblFaults",
    "block_duration_s",
    "default_settings",
    "plan_block",
]

PLANNER_BLOCKS = 15  # GRBL's 16-block ring buffer holds 15
_RX_BUFFER = 128

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,  # step pulse, us
    1: 25,  # step idle delay, ms
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,  # status report: MPos
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 1,  # soft limits: the driver requires them
    21: 0,
    22: 1,  # homing: required by soft limits
    23: 0,
    24: 600.0,  # homing locate feed, motor deg/min
    25: 1800.0,  # homing seek, motor deg/min (30 deg/s)
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
}
"""Global settings of a fresh emulator: GRBL 1.1 defaults, but with soft limits and
homing on (a rig-ready controller)."""

# Per axis. 40 steps per motor degree: positions are whole steps, 0.025 deg apart.
_AXIS_DEFAULTS = {100: 40.0, 110: 5400.0, 120: 180.0, 130: 360.0}


def default_settings(axes: str = "XYZA") -> dict[int, float]:
    """The settings of a fresh emulator with these axes.

    Per axis: 40 steps per motor degree (``$10x``), 5400 motor deg/min = 90 deg/s
    (``$11x``), 180 deg/s^2 (``$12x``), 360 deg of travel (``$13x``).
    """
    settings = dict(DEFAULT_SETTINGS)
    for index in range(len(axes)):
        for base, value in _AXIS_DEFAULTS.items():
            settings[base + index] = value
    return settings


# ---------------------------------------------------------------------------------------
# Planner core (pure)
# ---------------------------------------------------------------------------------------


def plan_block(
    delta: tuple[float, ...],
    rates_per_min: tuple[float, ...],
    accels: tuple[float, ...],
    feed_per_min: float | None = None,
) -> tuple[float, float, float]:
    """Length, speed and acceleration of a straight block in joint space, as GRBL plans it.

    Parameters
    ----------
    delta : tuple of float, (n_axes,)
        Motion per axis, motor degrees.
    rates_per_min : tuple of float, (n_axes,)
        ``$11x`` max rates, motor deg/min.
    accels : tuple of float, (n_axes,)
        ``$12x`` accelerations, motor deg/s^2.
    feed_per_min : float, optional
        ``G1`` feed along the line; None for a rapid.

    Returns
    -------
    length : float
        Euclidean length in joint space, motor degrees.
    speed : float
        Cruise speed along the line, deg/s: the largest that keeps every axis within its
        rate (and the feed, if given).
    accel : float
        Acceleration along the line, deg/s^2, likewise limited per axis.
    """
    length = math.sqrt(sum(d * d for d in delta))
    if length == 0.0:
        return 0.0, 0.0, 0.0
    speed = math.inf if feed_per_min is None else feed_per_min / 60.0
    accel = math.inf
    for d, rate, acc in zip(delta, rates_per_min, accels, strict=True):
        if d != 0.0:
            share = abs(d) / length
            speed = min(speed, rate / 60.0 / share)
            accel = min(accel, acc / share)
    return length, speed, accel


def _trapezoid(length: float, speed: float, accel: float) -> tuple[float, float, float]:
    """(accel time, cruise time, peak speed) of a rest-to-rest move."""
    if length <= 0.0:
        return 0.0, 0.0, 0.0
    if length * accel <= speed * speed:  # triangular: never reaches cruise speed
        t_accel = math.sqrt(length / accel)
        return t_accel, 0.0, accel * t_accel
    t_accel = speed / accel
    return t_accel, (length - speed * t_accel) / speed, speed


def block_duration_s(
    delta: tuple[float, ...],
    rates_per_min: tuple[float, ...],
    accels: tuple[float, ...],
    feed_per_min: float | None = None,
) -> float:
    """Duration of one block from rest to rest (see :func:`plan_block`), seconds.

    With the emulator's defaults (90 deg/s, 180 deg/s^2) a 30-degree single-axis move
    is triangular and takes ``2 * sqrt(30 / 180) = 0.816`` s.
    """
    length, speed, accel = plan_block(delta, rates_per_min, accels, feed_per_min)
    t_accel, t_cruise, _ = _trapezoid(length, speed, accel)
    return 2 * t_accel + t_cruise


@dataclass
class _Segment:
    """Motion along a straight line in joint space from ``start`` (motor deg).

    ``kind`` ``move``/``home``: rest to rest over ``length``; ``hold``: a deceleration from
    ``v0`` to rest (a feed hold), whose unfinished block goes back to the queue.
    """

    kind: str
    t0: float
    start: tuple[float, ...]
    unit: tuple[float, ...]
    length: float
    speed: float
    accel: float
    v0: float = 0.0
    block: _Block | None = None
    alarm_at: float | None = None

    def __post_init__(self):
        if self.kind == "hold":
            self._t_accel, self._t_cruise = 0.0, 0.0
            self.duration = self.v0 / self.accel if self.accel > 0 else 0.0
            self.length = 0.5 * self.v0 * self.duration
        else:
            self._t_accel, self._t_cruise, self._peak = _trapezoid(
                self.length, self.speed, self.accel
            )
            self.duration = 2 * self._t_accel + self._t_cruise

    def distance(self, t: float) -> float:
        t = min(max(t - self.t0, 0.0), self.duration)
        if self.kind == "hold":
            return self.v0 * t - 0.5 * self.accel * t * t
        if t < self._t_accel:
            return 0.5 * self.accel * t * t
        if t < self._t_accel + self._t_cruise:
            return 0.5 * self.accel * self._t_accel**2 + self._peak * (t - self._t_accel)
        remaining = self.duration - t
        return self.length - 0.5 * self.accel * remaining * remaining

    def velocity(self, t: float) -> float:
        t = t - self.t0
        if t < 0.0 or t >= self.duration:
            return 0.0
        if self.kind == "hold":
            return self.v0 - self.accel * t
        if t < self._t_accel:
            return self.accel * t
        if t < self._t_accel + self._t_cruise:
            return self._peak
        return self.accel * (self.duration - t)

    def position(self, t: float) -> tuple[float, ...]:
        s = self.distance(t)
        return tuple(p + u * s for p, u in zip(self.start, self.unit, strict=True))

    @property
    def end_time(self) -> float:
        return self.t0 + self.duration


@dataclass
class _Block:
    target: tuple[float, ...]
    feed_per_min: float | None


# ---------------------------------------------------------------------------------------
# Faults and counters
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GrblFaults:
    """Faults the emulator injects, from a seeded RNG.

    Attributes
    ----------
    seed : int
    drop_ok_rate : float
        Probability that an ``ok`` is never sent (the line was executed).
    garbage_rate : float
        Probability that 1 to 6 noise bytes (non-printable: control characters other than
        CR/LF, and 0x80-0xFF) precede a reply line.
    alarm_after_moves : int or None
        After this many motion blocks have started, the next one trips a hard limit halfway:
        ``ALARM:1``, steppers killed, ``[MSG:Reset to continue]``.
    stall_after_moves : int or None
        After answering this many motion lines, the controller goes silent for good (0:
        silent from power-up). Input is read and dropped; nothing is ever sent again.
    """

    seed: int = 0
    drop_ok_rate: float = 0.0
    garbage_rate: float = 0.0
    alarm_after_moves: int | None = None
    stall_after_moves: int | None = None

    def __post_init__(self):
        for name in ("drop_ok_rate", "garbage_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"GrblFaults.{name}: expected a value in [0, 1], found {value}")
        for name in ("alarm_after_moves", "stall_after_moves"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"GrblFaults.{name}: expected None or >= 0, found {value}")


@dataclass
class GrblCounters:
    """What the emulator has seen and done (tests read a snapshot: ``emulator.counters``)."""

    lines: int = 0  # complete lines received (empty ones included)
    moves: int = 0  # motion lines accepted (answered ``ok`` or with the ``ok`` dropped)
    blocks_started: int = 0  # motion blocks of non-zero length that began to run
    blocks_completed: int = 0
    status_reports: int = 0
    oks_sent: int = 0
    oks_dropped: int = 0
    move_oks_dropped: int = 0  # of oks_dropped, those answering an accepted motion line
    errors: int = 0
    garbage_bursts: int = 0
    alarms: list[int] = field(default_factory=list)
    resets: int = 0
    feed_holds: int = 0
    homing_cycles: int = 0
    stalled: bool = False


_NOISE = bytes([*range(0x00, 0x0A), 0x0B, 0x0C, *range(0x0E, 0x20), *range(0x80, 0x100)])
_MOTION_STATES = ("Run", "Home")


# ---------------------------------------------------------------------------------------
# The emulator
# ---------------------------------------------------------------------------------------


class GrblEmulator:
    """A GRBL 1.1 controller behind a pseudo-terminal, served by a daemon thread.

    Parameters
    ----------
    axes : str
        ``X``, ``XY``, ``XYZ``, ``XYZA``, ``XYZAB`` or ``XYZABC`` (GRBL's axis order; 4+
        axes as in 4-axis builds such as grbl-Mega-5X).
    settings : dict of int to float, optional
        Overrides of :func:`default_settings`.
    faults : GrblFaults

    Examples
    --------
    >>> with GrblEmulator("XY") as emulator:        # doctest: +SKIP
    ...     port = serial.Serial(emulator.path, 115200)
    """

    def __init__(
        self,
        axes: str = "XYZA",
        *,
        settings: Mapping[int, float] | None = None,
        faults: GrblFaults = GrblFaults(),
    ):
        if axes not in [AXIS_LETTERS[:n] for n in range(1, len(AXIS_LETTERS) + 1)]:
            raise ValueError(
                f"axes: expected a prefix of {AXIS_LETTERS!r} (e.g. 'XYZA'), found {axes!r}"
            )
        self.axes = axes
        self.faults = faults
        self._settings = default_settings(axes)
        for number, value in (settings or {}).items():
            self._settings[int(number)] = float(value)
        if self._settings[20] and not self._settings[22]:
            raise ValueError("settings: $20=1 (soft limits) needs $22=1 (homing), as in GRBL")
        self._rng = random.Random(faults.seed)
        # The ok drops draw from their own stream: which ok is dropped then depends only
        # on the order of the lines, not on how many status reports (timing) came between.
        self._ok_rng = random.Random(faults.seed + 7919)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.path: str | None = None
        self._counters = GrblCounters()
        self._lines: list[bytes] = []
        self._realtime: list[bytes] = []
        self._out = bytearray()
        n = len(axes)
        self._pos = (0.0,) * n  # motor degrees, exact (reports quantise to steps)
        self._planner_pos = self._pos  # where the last queued block ends
        self._queue: deque[_Block] = deque()
        self._segment: _Segment | None = None
        self._rx = bytearray()
        self._pending: deque[bytes] = deque()
        self._state = "Alarm" if self._settings[22] else "Idle"
        self._hold_complete = False
        self._critical = False  # ALARM:1/2: only '?' and reset until a reset
        self._soft_alarm_after_hold = False
        self._distance_mode = 90
        self._motion_mode = 0
        self._feed: float | None = None
        self._report_count = 0
        self._stalled = faults.stall_after_moves == 0

    # -- life cycle -------------------------------------------------------------------

    def start(self) -> str:
        """Open the pty, start serving, and return the slave path (e.g. ``/dev/pts/4``)."""
        with self._lock:
            if self._thread is not None:
                return self.path
            master, slave = os.openpty()
            # Raw: no echo, no CR/LF translation, no line discipline between driver and
            # emulator. The emulator keeps the slave open so the master never sees EIO
            # while no driver has the port open.
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            self.path = os.ttyname(slave)
            self._counters.stalled = self._stalled
            self._power_up_message()
            self._thread = threading.Thread(
                target=self._serve, name=f"grbl-emulator {self.path}", daemon=True
            )
            self._thread.start()
            return self.path

    def stop(self) -> None:
        """Stop serving and close the pty (idempotent)."""
        thread = self._thread
        self._stop.set()
        if thread is not None:
            thread.join(timeout=2.0)
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self._master = self._slave = None
            self._thread = None

    def __enter__(self) -> GrblEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- observation (tests) ----------------------------------------------------------

    @property
    def counters(self) -> GrblCounters:
        """A snapshot of the counters."""
        with self._lock:
            return replace(self._counters, alarms=list(self._counters.alarms))

    @property
    def lines(self) -> list[bytes]:
        """Every line received, as received, terminator included (``b"G90 ...\\n"``)."""
        with self._lock:
            return list(self._lines)

    @property
    def realtime(self) -> list[bytes]:
        """The real-time command bytes received, in order (``?`` excluded)."""
        with self._lock:
            return list(self._realtime)

    @property
    def settings(self) -> dict[int, float]:
        with self._lock:
            return dict(self._settings)

    @property
    def state(self) -> str:
        """Present state as a status report would give it (``Idle``, ``Hold:1``, ...)."""
        with self._lock:
            now = time.monotonic()
            self._advance(now)
            return self._state_text()

    def positions(self) -> dict[str, float]:
        """Present machine positions, motor degrees, quantised to steps as reported."""
        with self._lock:
            now = time.monotonic()
            self._advance(now)
            return dict(zip(self.axes, self._reported(self._position(now)), strict=True))

    # -- serving ----------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                with self._lock:
                    master = self._master
                    busy = self._segment is not None or bool(self._pending)
                    want_write = bool(self._out)
                if master is None:
                    return
                readable, writable, _ = select.select(
                    [master], [master] if want_write else [], [], 0.002 if busy else 0.01
                )
                data = b""
                if readable:
                    try:
                        data = os.read(master, 4096)
                    except (BlockingIOError, InterruptedError):
                        data = b""
                    except OSError:  # the other side went away: keep serving the pty
                        time.sleep(0.01)
                with self._lock:
                    now = time.monotonic()
                    if data:
                        self._receive(data, now)
                    self._advance(now)
                    self._process_pending(now)
                    self._flush_output()
            except Exception:  # noqa: BLE001 - a bug must not silently kill the controller
                traceback.print_exc(file=sys.stderr)
                time.sleep(0.01)

    def _flush_output(self) -> None:
        if not self._out or self._master is None:
            return
        try:
            written = os.write(self._master, bytes(self._out))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._out.clear()
            return
        del self._out[:written]

    # -- output -----------------------------------------------------------------------

    def _emit(self, text: str) -> None:
        if self._stalled:
            return
        if self.faults.garbage_rate and self._rng.random() < self.faults.garbage_rate:
            count = self._rng.randint(1, 6)
            self._out += bytes(self._rng.choice(_NOISE) for _ in range(count))
            self._counters.garbage_bursts += 1
        self._out += text.encode("ascii") + b"\r\n"

    def _ok(self, *, move: bool = False) -> None:
        if self._stalled:
            return
        if self.faults.drop_ok_rate and self._ok_rng.random() < self.faults.drop_ok_rate:
            self._counters.oks_dropped += 1
            self._counters.move_oks_dropped += int(move)
            return
        self._counters.oks_sent += 1
        self._emit("ok")

    def _error(self, code: int) -> None:
        self._counters.errors += 1
        self._emit(f"error:{code}")

    def _power_up_message(self) -> None:
        self._emit("")
        self._emit(WELCOME)
        if self._state == "Alarm":
            self._emit("[MSG:'$H'|'$X' to unlock]")

    # -- input ------------------------------------------------------------------------

    def _receive(self, data: bytes, now: float) -> None:
        for byte in data:
            char = bytes([byte])
            if self._stalled:
                continue
            if char == b"?":
                self._status_report(now)
            elif char == b"!":
                self._realtime.append(char)
                self._feed_hold(now)
            elif char == b"~":
                self._realtime.append(char)
                self._cycle_start(now)
            elif char == b"\x18":
                self._realtime.append(char)
                self._soft_reset(now)
            elif byte >= 0x80:
                pass  # GRBL 1.1 extended real-time commands (overrides): not modelled
            elif char in (b"\n", b"\r"):
                line = bytes(self._rx)
                self._rx.clear()
                self._lines.append(line + char)
                self._counters.lines += 1
                self._pending.append(line)
            else:
                self._rx += char

    def _process_pending(self, now: float) -> None:
        while self._pending and not self._stalled:
            # GRBL's main loop is blocked while it waits for a reset (critical alarm, sleep),
            # runs a homing cycle, brings a soft-limit violation to a stop, or waits for
            # room in a full planner; lines wait in the receive buffer meanwhile.
            if self._critical or self._state in ("Sleep", "Home") or self._soft_alarm_after_hold:
                return
            if len(self._queue) >= PLANNER_BLOCKS:
                return
            line = self._pending.popleft()
            self._execute(line.decode("latin-1"), now)

    # -- state ------------------------------------------------------------------------

    def _state_text(self) -> str:
        if self._state == "Hold":
            return "Hold:0" if self._hold_complete else "Hold:1"
        return self._state

    def _position(self, now: float) -> tuple[float, ...]:
        if self._segment is not None:
            return self._segment.position(now)
        return self._pos

    def _reported(self, position: tuple[float, ...]) -> tuple[float, ...]:
        # GRBL counts steps: a position is a whole number of steps of each axis.
        out = []
        for index, value in enumerate(position):
            steps = self._settings.get(100 + index, 0.0)
            out.append(round(value * steps) / steps if steps > 0 else value)
        return tuple(out)

    def _axis_limits(self, base: int) -> tuple[float, ...]:
        return tuple(self._settings[base + i] for i in range(len(self.axes)))

    def _start_next_block(self, t0: float) -> None:
        """Begin the next queued block at ``t0`` (or go Idle)."""
        while self._queue:
            block = self._queue.popleft()
            delta = tuple(b - p for b, p in zip(block.target, self._pos, strict=True))
            steps = self._axis_limits(100)
            if all(
                (round(b * s) == round(p * s)) if s > 0 else b == p
                for b, p, s in zip(block.target, self._pos, steps, strict=True)
            ):
                self._pos = block.target  # GRBL drops blocks without a single step
                continue
            length, speed, accel = plan_block(
                delta, self._axis_limits(110), self._axis_limits(120), block.feed_per_min
            )
            unit = tuple(d / length for d in delta)
            segment = _Segment("move", t0, self._pos, unit, length, speed, accel, block=block)
            trip = self.faults.alarm_after_moves
            if trip is not None and self._counters.blocks_started == trip:
                segment.alarm_at = t0 + 0.5 * segment.duration
            self._counters.blocks_started += 1
            self._segment = segment
            self._state = "Run"
            return
        self._segment = None
        if self._state == "Run":
            self._state = "Idle"

    def _advance(self, now: float) -> None:
        """Bring the motion timeline up to ``now`` (exactly, whatever the loop cadence)."""
        while self._segment is not None:
            segment = self._segment
            if segment.alarm_at is not None and now >= segment.alarm_at:
                self._pos = segment.position(segment.alarm_at)
                self._segment = None
                self._critical_alarm(1)
                return
            if now < segment.end_time:
                return
            end = segment.end_time
            self._pos = segment.position(end)
            self._segment = None
            if segment.kind == "home":
                self._pos = (0.0,) * len(self.axes)
                self._planner_pos = self._pos
                self._state = "Idle"
                self._counters.homing_cycles += 1
                self._ok()
                return
            if segment.kind == "hold":
                # The rest of the interrupted block runs again (from rest) on resume.
                if segment.block is not None:
                    self._queue.appendleft(segment.block)
                self._hold_complete = True
                if self._soft_alarm_after_hold:
                    self._soft_alarm_after_hold = False
                    self._critical_alarm(2)
                return
            self._pos = segment.block.target
            self._counters.blocks_completed += 1
            self._start_next_block(end)

    def _critical_alarm(self, code: int) -> None:
        """ALARM:1 (hard limit) or ALARM:2 (soft limit): stop, flush, wait for a reset."""
        self._segment = None
        self._queue.clear()
        self._planner_pos = self._pos
        self._state = "Alarm"
        self._critical = True
        self._counters.alarms.append(code)
        self._emit(f"ALARM:{code}")
        self._emit("[MSG:Reset to continue]")

    # -- real-time commands -----------------------------------------------------------

    def _status_report(self, now: float) -> None:
        self._advance(now)
        self._counters.status_reports += 1
        mask = int(self._settings.get(10, 1))
        speed = self._segment.velocity(now) if self._segment is not None else 0.0
        # GRBL sends WCO and overrides every so many reports (and on the first after a
        # reset), never both in one report.
        count = self._report_count
        self._report_count += 1
        text = format_status(
            self._state_text(),
            self._reported(self._position(now)),
            machine=bool(mask & 1),
            feed=speed * 60.0,
            buffer=(PLANNER_BLOCKS - len(self._queue), _RX_BUFFER) if mask & 2 else None,
            wco=(0.0,) * len(self.axes) if count % 30 == 0 else None,
            overrides=(100, 100, 100) if count % 20 == 1 else None,
        )
        self._emit(text)

    def _feed_hold(self, now: float) -> None:
        self._advance(now)
        if self._critical or self._state in ("Alarm", "Sleep", "Home", "Hold"):
            return
        self._counters.feed_holds += 1
        self._begin_hold(now)

    def _begin_hold(self, now: float) -> None:
        segment = self._segment
        self._state = "Hold"
        if segment is None:  # Idle: the hold is complete at once
            self._hold_complete = True
            return
        self._hold_complete = False
        here = segment.position(now)
        self._segment = _Segment(
            "hold",
            now,
            here,
            segment.unit,
            0.0,
            0.0,
            segment.accel,
            v0=segment.velocity(now),
            block=segment.block,
        )
        self._advance(now)

    def _cycle_start(self, now: float) -> None:
        self._advance(now)
        if self._state == "Hold" and self._hold_complete:
            self._state = "Run"
            self._start_next_block(now)

    def _soft_reset(self, now: float) -> None:
        self._advance(now)
        moving = self._state == "Run" or (self._state == "Hold" and not self._hold_complete)
        alarm = 6 if self._state == "Home" else 3 if moving else None
        self._pos = self._position(now)  # steppers stop where they are
        self._planner_pos = self._pos
        self._segment = None
        self._queue.clear()
        self._pending.clear()
        self._rx.clear()
        self._distance_mode, self._motion_mode, self._feed = 90, 0, None
        self._critical = False
        self._soft_alarm_after_hold = False
        self._hold_complete = False
        self._report_count = 0
        self._counters.resets += 1
        if alarm is not None:
            self._counters.alarms.append(alarm)
            self._emit(f"ALARM:{alarm}")
            self._state = "Alarm"
        if self._state in ("Alarm", "Sleep"):
            self._state = "Alarm"
        else:
            self._state = "Idle"
        self._power_up_message()

    # -- lines ------------------------------------------------------------------------

    def _execute(self, raw: str, now: float) -> None:
        block = preprocess_line(raw)
        if len(block) >= LINE_BUFFER_SIZE - 1:
            self._error(11)
        elif not block:
            self._ok()
        elif block.startswith("$"):
            self._system_command(block, now)
        elif self._state == "Alarm":
            self._error(9)
        else:
            try:
                self._gcode(block, now)
            except GcodeSyntaxError as exc:
                self._error(exc.code)

    def _system_command(self, block: str, now: float) -> None:
        idle_or_alarm = self._state in ("Idle", "Alarm")
        if block == "$":
            self._emit("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            self._ok()
        elif block == "$$":
            if self._state in ("Run", "Hold"):
                return self._error(8)
            for number in sorted(self._settings):
                self._emit(format_setting_line(number, self._settings[number]))
            self._ok()
        elif block == "$G":
            feed = 0 if self._feed is None else int(round(self._feed))
            self._emit(
                f"[GC:G{self._motion_mode} G54 G17 G21 G{self._distance_mode} G94 M5 M9 T0 "
                f"F{feed} S0]"
            )
            self._ok()
        elif block == "$X":
            if self._state == "Alarm":
                self._emit("[MSG:Caution: Unlocked]")
                self._state = "Idle"
            self._ok()
        elif not idle_or_alarm:
            self._error(8)
        elif block == "$H":
            if not self._settings[22]:
                return self._error(5)
            self._home(now)
        elif block == "$SLP":
            self._ok()
            self._emit("[MSG:Sleeping]")
            self._state = "Sleep"
        elif block == "$I":
            self._emit("[VER:1.1h.20190830:]")
            self._emit(f"[OPT:V,{PLANNER_BLOCKS},{_RX_BUFFER}]")
            self._ok()
        else:
            self._store_setting(block)

    def _store_setting(self, block: str) -> None:
        name, sep, value = block[1:].partition("=")
        if not sep or not name.isdigit():
            return self._error(3)
        try:
            number, number_value = int(name), float(value)
        except ValueError:
            return self._error(2)
        valid = set(DEFAULT_SETTINGS) | {
            base + i for base in _AXIS_DEFAULTS for i in range(len(self.axes))
        }
        if number not in valid:
            return self._error(3)
        if number_value < 0:
            return self._error(4)
        if number == 20 and number_value and not self._settings[22]:
            return self._error(10)
        if number == 22 and not number_value:
            self._settings[20] = 0  # GRBL forces soft limits off with homing
        if number in (20, 21, 22) and number_value not in (0, 1):
            return self._error(3)
        self._settings[number] = number_value
        self._ok()

    def _gcode(self, block: str, now: float) -> None:
        words = parse_words(block)
        seen: set[str] = set()
        motion = distance = None
        absolute_override = False
        axis_words: dict[int, float] = {}
        feed = None
        for letter, value in words:
            if letter == "G":
                if value != int(value):
                    raise GcodeSyntaxError(20, f"G{value}")
                code = int(value)
                if code in (0, 1):
                    if motion is not None:
                        raise GcodeSyntaxError(21, "two motion commands")
                    motion = code
                elif code in (90, 91):
                    if distance is not None:
                        raise GcodeSyntaxError(21, "G90 and G91")
                    distance = code
                elif code == 53:
                    absolute_override = True
                elif code in (17, 21, 54, 94):
                    pass  # the only plane, unit, coordinate system and feed mode there are
                else:
                    raise GcodeSyntaxError(20, f"G{code}")
                continue
            if letter in seen:
                raise GcodeSyntaxError(25, letter)
            seen.add(letter)
            if letter in self.axes:
                axis_words[self.axes.index(letter)] = value
            elif letter == "F":
                if value < 0:
                    raise GcodeSyntaxError(4, "F")
                feed = value
            elif letter == "N":
                if value != int(value) or value < 0:
                    raise GcodeSyntaxError(27, "N")
            else:
                raise GcodeSyntaxError(20, f"word {letter}")
        # Modal updates apply even when the block has no motion (as in GRBL).
        motion = self._motion_mode if motion is None else motion
        distance = self._distance_mode if distance is None else distance
        if feed is not None:
            self._feed = feed
        if motion == 1 and axis_words and not self._feed:
            raise GcodeSyntaxError(22)
        self._motion_mode, self._distance_mode = motion, distance
        if not axis_words:
            return self._ok()
        target = list(self._planner_pos)
        for index, value in axis_words.items():
            incremental = distance == 91 and not absolute_override
            target[index] = target[index] + value if incremental else value
        target = tuple(target)
        if self._settings[20] and self._beyond_travel(target):
            return self._soft_limit(now)
        self._queue.append(_Block(target, self._feed if motion == 1 else None))
        self._planner_pos = target
        self._counters.moves += 1
        if self._state == "Idle":
            self._start_next_block(now)
        self._ok(move=True)
        stall = self.faults.stall_after_moves
        if stall is not None and self._counters.moves >= stall:
            self._stalled = True
            self._counters.stalled = True

    def _beyond_travel(self, target: tuple[float, ...]) -> bool:
        # GRBL's machine space after homing is negative: [-max travel, 0] on every axis.
        travel = self._axis_limits(130)
        return any(t > 0.0 or t < -m for t, m in zip(target, travel, strict=True))

    def _soft_limit(self, now: float) -> None:
        if self._state == "Run":
            # GRBL brings the buffered motion (all within travel) to a controlled stop, so
            # the position is kept, then alarms.
            self._soft_alarm_after_hold = True
            self._begin_hold(now)  # ALARM:2 once the hold is complete (see _advance)
            return
        self._critical_alarm(2)

    def _home(self, now: float) -> None:
        here = self._position(now)
        delta = tuple(-p for p in here)
        seek = self._settings.get(25, 500.0)
        rates = tuple(min(seek, r) for r in self._axis_limits(110))
        length, speed, accel = plan_block(delta, rates, self._axis_limits(120))
        unit = tuple(d / length for d in delta) if length else (0.0,) * len(delta)
        self._state = "Home"
        self._critical = False
        self._segment = _Segment("home", now, here, unit, length, speed, accel)
        self._advance(now)
