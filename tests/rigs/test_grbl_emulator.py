"""The byte-level GRBL emulator (rigs/grbl/_emulator.py), driven over its pty with raw
pyserial: replies, real-time commands, motion, soft limits, homing, holds and faults."""

from __future__ import annotations

import time

import pytest
import serial

from rigs.grbl import GrblEmulator, GrblFaults, block_duration_s, parse_status
from rigs.grbl._emulator import _NOISE

# Wall-clock assertions (emulated baud rates, move times): `make test` runs these files
# on their own after the parallel part, so another test's load cannot skew them.
pytestmark = pytest.mark.timing

# X: 360 deg/s, 3600 deg/s^2; Y: 120 deg/s, 1200 deg/s^2; homing seek 120 deg/s (fast
# moves keep the tests short).
FAST = {110: 21600.0, 111: 7200.0, 120: 3600.0, 121: 1200.0, 25: 7200.0}
QUIET_S = 0.15  # "no answer" means none within this long


class Client:
    """A bare serial client: lines out, reply lines back."""

    def __init__(self, path: str):
        self.port = serial.Serial(path, 115200, timeout=0.02)
        self.buffer = b""

    def raw(self, timeout: float = QUIET_S) -> bytes:
        """Everything received within ``timeout`` (after the buffer)."""
        deadline = time.monotonic() + timeout
        data = self.buffer
        self.buffer = b""
        while time.monotonic() < deadline:
            data += self.port.read(4096)
        return data

    def line(self, timeout: float = 1.0) -> str | None:
        deadline = time.monotonic() + timeout
        while b"\n" not in self.buffer:
            if time.monotonic() > deadline:
                return None
            self.buffer += self.port.read(max(1, self.port.in_waiting))
        raw, _, self.buffer = self.buffer.partition(b"\n")
        return raw.decode("latin-1").rstrip("\r")

    def until(self, predicate, timeout: float = 1.0) -> list[str]:
        """Lines up to and including the first one ``predicate`` accepts."""
        lines = []
        while True:
            text = self.line(timeout)
            assert text is not None, f"no matching line; got {lines}"
            lines.append(text)
            if predicate(text):
                return lines

    def send(self, text: str, timeout: float = 1.0) -> list[str]:
        """Send a line; its reply lines up to ok / error:N / ALARM:N."""
        self.port.write(text.encode() + b"\n")
        return self.until(lambda t: t == "ok" or t.startswith(("error:", "ALARM:")), timeout)

    def status(self):
        self.port.write(b"?")
        return parse_status(self.until(lambda t: t.startswith("<"))[-1])

    def wait_idle(self, timeout: float = 3.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = self.status()
            if status.state == "Idle":
                return status
            time.sleep(0.005)
        raise AssertionError("never Idle")

    def reset(self) -> list[str]:
        self.port.write(b"\x18")
        lines = self.until(lambda t: t.startswith("Grbl "))
        return lines + [t for t in [self.line(0.05)] if t is not None]

    def close(self):
        self.port.close()


@pytest.fixture
def emulator():
    with GrblEmulator("XY", settings=FAST) as emu:
        yield emu


@pytest.fixture
def client(emulator):
    c = Client(emulator.path)
    # pyserial flushes its input when it opens the port, so the power-up banner may or may
    # not be there: drop it, and start from a soft reset.
    c.raw(0.05)
    assert c.reset() == ["", "Grbl 1.1h ['$' for help]", "[MSG:'$H'|'$X' to unlock]"]
    yield c
    c.close()


def _unlocked(client):
    assert client.send("$X") == ["[MSG:Caution: Unlocked]", "ok"]


def test_constructor_validates():
    with pytest.raises(ValueError, match="prefix"):
        GrblEmulator("XA")
    with pytest.raises(ValueError, match=r"\$20=1"):
        GrblEmulator("XYZ", settings={22: 0})
    with pytest.raises(ValueError, match="drop_ok_rate"):
        GrblFaults(drop_ok_rate=1.5)
    with pytest.raises(ValueError, match="stall_after_moves"):
        GrblFaults(stall_after_moves=-1)


def test_power_up_locked_then_unlocked(emulator, client):
    status = client.status()
    assert status.state == "Alarm"
    assert status.mpos == (0.0, 0.0)
    assert client.send("G0 X-1") == ["error:9"]  # G-code locked out during alarm
    _unlocked(client)
    assert client.status().state == "Idle"
    assert client.send("$X") == ["ok"]  # no effect when not locked
    assert emulator.counters.errors == 1


def test_status_query_is_real_time_and_never_answered_ok(client):
    # '?' is picked off the byte stream even in the middle of a line.
    client.port.write(b"$?$\n")
    lines = client.until(lambda t: t == "ok")
    assert lines[0].startswith("<Alarm|MPos:0.000,0.000|FS:0,0")
    assert lines[1] == "$0=10"
    assert lines.count("ok") == 1  # for the '$$' line only
    assert client.raw() == b""


def test_default_four_axis_status_and_listing():
    with GrblEmulator() as emu:
        c = Client(emu.path)
        c.raw()
        status = c.status()
        assert status.mpos == (0.0, 0.0, 0.0, 0.0)
        listing = c.send("$$")
        assert listing[-1] == "ok"
        assert "$20=1" in listing and "$22=1" in listing
        assert "$103=40.000" in listing and "$113=5400.000" in listing
        assert "$123=180.000" in listing and "$133=360.000" in listing
        assert c.send("$I") == ["[VER:1.1h.20190830:]", "[OPT:V,15,128]", "ok"]
        assert c.send("$G")[0] == "[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]"
        c.close()


@pytest.mark.parametrize(
    ("line", "code"),
    [
        ("1G0", 1),  # expected command letter
        ("G0 X", 2),  # bad number format
        ("G0 X1.2.3", 1),
        ("G2 X-1 Y-1", 20),  # unsupported command
        ("G0 Z-1", 20),  # not an axis of this controller
        ("M3", 20),
        ("G0 G1 X-1", 21),  # two motion commands
        ("G0 X-1 X-2", 25),  # repeated word
        ("G1 X-1", 22),  # feed rate undefined
        ("$Q", 3),
        ("$110=abc", 2),
        ("$110=-5", 4),
        ("$140=1", 3),  # no such setting
        ("G0 X-1 " + "Y-1 " * 30, 11),  # too long
    ],
)
def test_error_codes(client, line, code):
    _unlocked(client)
    assert client.send(line) == [f"error:{code}"]


def test_empty_line_is_answered_ok_and_lines_are_recorded(emulator, client):
    assert client.send("") == ["ok"]
    _unlocked(client)
    client.port.write(b"!~\x18")
    client.until(lambda t: t.startswith("Grbl "))
    assert emulator.lines == [b"\n", b"$X\n"]
    assert emulator.realtime == [b"\x18", b"!", b"~", b"\x18"]  # the fixture reset first


def test_settings_write_and_limits_interlock(emulator, client):
    assert client.send("$110=1234.5") == ["ok"]
    assert "$110=1234.500" in client.send("$$")
    assert emulator.settings[110] == 1234.5
    assert client.send("$22=0") == ["ok"]  # homing off forces soft limits off, as in GRBL
    assert emulator.settings[20] == 0
    assert client.send("$20=1") == ["error:10"]  # soft limits need homing
    assert client.send("$H") == ["error:5"]  # homing not enabled


def test_two_axis_rapid_is_one_straight_line_in_joint_space(emulator, client):
    _unlocked(client)
    start = time.monotonic()
    assert client.send("G90 G53 G0 X-90 Y-20") == ["ok"]  # queued: ok before the move ends
    assert client.status().state == "Run"
    samples = []
    while True:
        status = client.status()
        if status.state == "Idle":
            break
        assert status.state == "Run"
        samples.append(status)
        time.sleep(0.003)
    elapsed = time.monotonic() - start
    expected = block_duration_s((-90.0, -20.0), (21600.0, 7200.0), (3600.0, 1200.0))
    assert expected == pytest.approx(0.5, abs=0.25)  # a useful move, not an instant one
    assert elapsed == pytest.approx(expected, abs=0.05)
    assert len(samples) > 20
    for s in samples:
        # Both axes have covered the same fraction of their way (steps: 1/40 deg).
        x, y = s.mpos
        assert abs(x / -90.0 - y / -20.0) < 0.002, s
        assert s.feed > 0
    assert status.mpos == (-90.0, -20.0)
    assert emulator.counters.moves == 1
    assert emulator.counters.blocks_completed == 1


def test_moves_queue_and_g91_is_incremental(emulator, client):
    _unlocked(client)
    for line in ("G91 G0 X-10", "X-10 Y-5", "G90 G0 X-5"):
        assert client.send(line) == ["ok"]
    assert client.wait_idle().mpos == (-5.0, -5.0)
    # G53 overrides incremental mode: machine coordinates.
    assert client.send("G91 G53 G0 X-7") == ["ok"]
    assert client.wait_idle().mpos == (-7.0, -5.0)
    assert client.send("G1 X-8 F600") == ["ok"]  # G91 is modal: 8 deg at 10 deg/s
    time.sleep(0.2)
    status = client.status()
    assert status.state == "Run" and status.feed == pytest.approx(600, abs=1)
    assert client.wait_idle().mpos == (-15.0, -5.0)
    assert emulator.counters.moves == 5


def test_positions_are_whole_steps():
    with GrblEmulator("XY", settings={**FAST, 100: 3.0}) as emu:
        c = Client(emu.path)
        c.raw()
        _unlocked(c)
        c.send("G0 X-10.1 Y-10.1")
        # X: 3 steps per degree, -30.3 steps -> -30 steps; Y: 40 per degree, exact.
        assert c.wait_idle().mpos == (-10.0, -10.1)
        assert emu.positions() == {"X": -10.0, "Y": -10.1}
        c.close()


def test_soft_limit_alarm_holds_until_reset_then_locks(emulator, client):
    _unlocked(client)
    client.send("G0 X-10")
    client.wait_idle()
    # Machine space is negative: [-$130, 0]. A positive target is beyond the travel.
    assert client.send("G0 X5") == ["ALARM:2"]
    assert client.line() == "[MSG:Reset to continue]"
    assert client.status().state == "Alarm"
    client.port.write(b"G0 X-1\n$X\n")  # nothing but '?' and reset is served now
    assert client.raw() == b""
    assert client.reset() == ["", "Grbl 1.1h ['$' for help]", "[MSG:'$H'|'$X' to unlock]"]
    assert client.send("G0 X-1") == ["error:9"]
    _unlocked(client)
    assert client.status().mpos == (-10.0, 0.0)  # position safely retained
    assert client.send("G0 Y-360.001") == ["ALARM:2"]  # below -$131
    assert emulator.counters.alarms == [2, 2]
    assert emulator.counters.moves == 1


def test_soft_limit_while_moving_stops_in_a_controlled_way(emulator, client):
    _unlocked(client)
    client.send("G0 X-300")
    time.sleep(0.3)
    client.port.write(b"G0 X1\n")
    lines = client.until(lambda t: t.startswith("ALARM:"))
    assert lines[-1] == "ALARM:2"
    client.line()
    status = client.status()
    assert status.state == "Alarm"
    assert -300.0 < status.mpos[0] < -10.0  # stopped between, not at either target
    client.reset()
    assert client.status().mpos == status.mpos


def test_homing_moves_to_zero_and_clears_the_alarm(emulator, client):
    _unlocked(client)
    client.send("G0 X-60 Y-30")
    client.wait_idle()
    client.port.write(b"$H\n")
    time.sleep(0.05)
    homing = client.status()
    assert homing.state == "Home"
    assert homing.mpos[0] > -60.0
    assert client.until(lambda t: t == "ok")[-1] == "ok"  # when the cycle is done
    status = client.status()
    assert (status.state, status.mpos) == ("Idle", (0.0, 0.0))
    assert emulator.counters.homing_cycles == 1
    # From the power-up lock, homing unlocks too.
    client.reset()
    client.send("G0 X1")
    client.reset()
    assert client.status().state == "Alarm"
    assert client.send("$H") == ["ok"]
    assert client.status().state == "Idle"


def test_feed_hold_and_resume(emulator, client):
    _unlocked(client)
    client.send("G0 X-180")
    time.sleep(0.15)
    client.port.write(b"!")
    assert client.status().state_text == "Hold:1"  # decelerating
    time.sleep(0.15)
    held = client.status()
    assert held.state_text == "Hold:0"
    assert -180.0 < held.mpos[0] < -20.0
    time.sleep(0.05)
    assert client.status().mpos == held.mpos  # stays put
    client.port.write(b"~")
    assert client.status().state == "Run"
    assert client.wait_idle().mpos == (-180.0, 0.0)
    assert emulator.counters.feed_holds == 1


def test_reset_in_motion_alarms_but_not_after_a_completed_hold(emulator, client):
    _unlocked(client)
    client.send("G0 X-180")
    time.sleep(0.1)
    lines = client.reset()
    assert lines[0] == "ALARM:3"
    assert lines[-1] == "[MSG:'$H'|'$X' to unlock]"
    stopped = client.status()
    assert stopped.state == "Alarm" and -180.0 < stopped.mpos[0] < 0.0
    _unlocked(client)
    client.send("G0 X-300")
    time.sleep(0.1)
    client.port.write(b"!")
    time.sleep(0.2)
    assert client.status().state_text == "Hold:0"
    assert client.reset() == ["", "Grbl 1.1h ['$' for help]"]
    assert client.status().state == "Idle"  # queue flushed, position kept, no alarm
    assert emulator.counters.alarms == [3]


def test_sleep_until_reset(client):
    _unlocked(client)
    assert client.send("$SLP") == ["ok"]
    assert client.line() == "[MSG:Sleeping]"
    assert client.status().state == "Sleep"
    client.port.write(b"$$\n")
    assert client.raw() == b""
    client.reset()
    assert client.status().state == "Alarm"


def test_fault_dropped_oks(emulator):
    with GrblEmulator("XY", settings=FAST, faults=GrblFaults(drop_ok_rate=1.0)) as emu:
        c = Client(emu.path)
        c.raw()
        c.port.write(b"$X\nG0 X-5\n")
        assert c.raw() == b"[MSG:Caution: Unlocked]\r\n"
        assert c.wait_idle().mpos == (-5.0, 0.0)  # executed all the same
        counters = emu.counters
        assert (counters.oks_dropped, counters.oks_sent, counters.moves) == (2, 0, 1)
        c.close()


def test_fault_garbage_precedes_lines():
    with GrblEmulator("XY", faults=GrblFaults(seed=3, garbage_rate=1.0)) as emu:
        c = Client(emu.path)
        c.raw()
        c.port.write(b"$X\n")
        time.sleep(0.05)
        c.port.write(b"?")
        data = c.raw()
        lines = data.split(b"\r\n")[:-1]
        assert len(lines) == 3
        for raw, text in zip(lines, [b"[MSG:Caution: Unlocked]", b"ok", b"<Idle|"], strict=True):
            start = raw.index(text)
            assert 1 <= start <= 6
            assert all(b in _NOISE for b in raw[:start])
        assert emu.counters.garbage_bursts >= 3
        c.close()


def test_fault_hard_limit_mid_move():
    faults = GrblFaults(alarm_after_moves=1)
    with GrblEmulator("XY", settings=FAST, faults=faults) as emu:
        c = Client(emu.path)
        c.raw()
        _unlocked(c)
        c.send("G0 X-20")
        assert c.wait_idle().mpos == (-20.0, 0.0)
        start = time.monotonic()
        assert c.send("G0 X-200") == ["ok"]
        assert c.until(lambda t: t.startswith("ALARM:"))[-1] == "ALARM:1"
        took = time.monotonic() - start
        assert took == pytest.approx(
            0.5 * block_duration_s((-180.0,), (21600.0,), (3600.0,)), abs=0.05
        )
        assert c.line() == "[MSG:Reset to continue]"
        status = c.status()
        assert status.state == "Alarm"
        assert status.mpos[0] == pytest.approx(-110.0, abs=0.05)  # halfway
        assert emu.counters.alarms == [1]
        c.close()


def test_fault_stall_after_moves():
    with GrblEmulator("XY", settings=FAST, faults=GrblFaults(stall_after_moves=1)) as emu:
        c = Client(emu.path)
        c.raw()
        _unlocked(c)
        assert c.send("G0 X-5") == ["ok"]
        c.port.write(b"?\x18$$\n")
        assert c.raw(0.3) == b""
        assert emu.counters.stalled
    with GrblEmulator("XY", faults=GrblFaults(stall_after_moves=0)) as emu:
        c = Client(emu.path)
        c.port.write(b"\x18?")
        assert c.raw() == b""  # not even a power-up banner
        c.close()
