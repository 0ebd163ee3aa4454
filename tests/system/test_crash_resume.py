"""Stop a real slf-capture process (Ctrl-C once, twice, kill -9) and resume it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from capture import read_jsonl, sha256_file
from tests.conftest import ROOT, write_rig

NUM_SHOTS = 12


def _start(session: Path, rig: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "capture._cli",
            str(session),
            "--rig",
            str(rig),
            "--no-scans",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_shots(session: Path, count: int, process: subprocess.Popen, timeout_s=120.0):
    path = session / "capture" / "shots.jsonl"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.read_bytes().count(b"\n") >= count:
            return
        if process.poll() is not None:
            pytest.fail(f"capture ended early: {process.communicate()}")
        time.sleep(0.01)
    pytest.fail("capture did not reach the expected shot count")


def _check_complete(session: Path) -> None:
    records, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert torn == 0
    assert sorted(r["index"] for r in records) == list(range(NUM_SHOTS))  # each exactly once
    for record in records:
        path = session / record["image"]
        assert sha256_file(path) == record["sha256"]
        assert cv2.imread(str(path)) is not None
    names = sorted(p.name for p in (session / "capture" / "images").iterdir())
    assert names == [f"{i:04d}.png" for i in range(NUM_SHOTS)]  # no debris left


@pytest.fixture
def rig(tmp_path):
    return write_rig(
        tmp_path / "rigs",
        "sim.toml",
        width="320",
        height="240",
        cx="159.5",
        cy="119.5",
        object_triangles="4000",
        num_shots=str(NUM_SHOTS),
    )


@pytest.mark.parametrize("how", ["sigint", "sigint-twice", "sigkill"])
def test_stopped_capture_resumes_with_every_shot_exactly_once(tmp_path, rig, how):
    session = tmp_path / "session"
    process = _start(session, rig)
    _wait_for_shots(session, 3, process)
    if how == "sigkill":
        process.send_signal(signal.SIGKILL)
    else:
        process.send_signal(signal.SIGINT)
        if how == "sigint-twice":
            time.sleep(0.005)
            process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=60)
    if how == "sigkill":
        assert process.returncode == -signal.SIGKILL
    else:
        assert process.returncode == 130, err
        assert "finishing the current shot" in err
        assert "--resume" in err
    recorded, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert 3 <= len(recorded) < NUM_SHOTS
    if how == "sigint":
        assert torn == 0  # a clean stop ends on a complete record
    # Resuming without --resume is refused; with it, the capture completes.
    refused = _start(session, rig)
    _, err = refused.communicate(timeout=120)
    assert refused.returncode == 1 and "--resume" in err
    resumed = _start(session, rig, "--resume")
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    _check_complete(session)
    for record in recorded:  # nothing taken before the stop was retaken
        assert sha256_file(session / record["image"]) == record["sha256"]


def test_stray_unrecorded_image_is_replaced_on_resume(tmp_path, rig):
    # A kill -9 between the rename and the record leaves an unrecorded image; emulate it
    # and check that --resume replaces it rather than trusting it.
    session = tmp_path / "session"
    process = _start(session, rig)
    _wait_for_shots(session, 2, process)
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=60)
    recorded, _ = read_jsonl(session / "capture" / "shots.jsonl")
    stray = session / "capture" / "images" / f"{len(recorded):04d}.png"
    stray.write_bytes(b"not a png")
    os.utime(stray)
    resumed = _start(session, rig, "--resume")
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    _check_complete(session)


def test_late_second_interrupt_after_the_capture_returned_is_ignored():
    """CI once saw exit -2 instead of 130: the second Ctrl-C arrived after the capture
    had stopped, while the resume hint was printed, with the default handler back. The
    handler now stays installed until main returns and ignores Ctrl-C once finished."""
    from capture._cli import _StopOnInterrupt

    stop = _StopOnInterrupt()
    stop._handle(signal.SIGINT, None)
    assert stop()
    with pytest.raises(KeyboardInterrupt):
        stop._handle(signal.SIGINT, None)  # second, mid-capture: stop at once
    stop.finished = True
    stop._handle(signal.SIGINT, None)  # after the capture returned: nothing to stop


def test_the_commands_handler_stays_until_the_process_exits():
    """In ``slf-capture``'s own process the handler is not swapped back for Python's
    default after the capture (a Ctrl-C in that gap killed it with -2 in make test);
    called in-process, as the tests do, it is restored."""
    from capture._cli import _StopOnInterrupt

    before = signal.getsignal(signal.SIGINT)
    try:
        with _StopOnInterrupt(restore=False) as stop:
            pass
        assert signal.getsignal(signal.SIGINT) == stop._handle
        stop._handle(signal.SIGINT, None)  # ignored: finished
        assert not stop.requested
    finally:
        signal.signal(signal.SIGINT, before)
    with _StopOnInterrupt():
        pass
    assert signal.getsignal(signal.SIGINT) == before


def test_the_command_ignores_ctrl_c_once_main_has_returned(monkeypatch):
    """Python restores the default SIGINT action at interpreter exit for signals with a
    Python handler, so a Ctrl-C during the shutdown killed slf-capture with -2 (seen in
    make test, the sigint-twice case above). ``console`` ignores SIGINT before
    it exits, the one disposition the interpreter keeps."""
    import capture._cli as cli

    monkeypatch.setattr(cli, "main", lambda **kw: 130)
    before = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(SystemExit) as exited:
            cli.console()
        assert exited.value.code == 130
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
