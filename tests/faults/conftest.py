"""A small finished session to break, and the checks every fault test makes.

The session (built once, about 20 s): the simulated gantry at 160 x 120 with 10 photos
and its ten 80 x 60 range scans, registered, merged, a base mesh (100 faces, 2 levels)
and a PFA estimate on the true geometry. Each test works on its own copy.

Every fault test checks the same three things: the command stops (exit code 1, no
traceback), its message names the file at fault, and nothing already in the session is
overwritten or lost: every file keeps its sha256, no file appears or disappears, and
``session.json`` only gains the failed run's record (earlier records unchanged).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import pytest

from capture import sha256_file
from tests.conftest import SMALL, write_rig

NUM_SHOTS = 10
ESTIMATE_ARGS = [
    "--method",
    "pfa",
    "--geometry",
    "ground-truth",
    "--base-faces",
    "100",
    "--levels",
    "2",
    "--spacing-px",
    "4",
    "--holdout",
    "5",
]


@pytest.fixture(scope="session")
def finished_session(tmp_path_factory) -> Path:
    """A session with every stage but ``cameras`` run; never modified (tests copy it)."""
    from capture import CaptureConfig, Session, run_capture
    from estimate._cli import main as estimate_main
    from reconstruct import BasemeshConfig, run_basemesh, run_merge, run_register
    from rigs import load_rig

    folder = tmp_path_factory.mktemp("faults")
    # Scans of 120 x 90: at SMALL's 80 x 60 the blob's scans registered 60 to 130
    # degrees from the truth and from their priors, which registration now refuses.
    # These tests need every stage to run, not its accuracy (here 7 to 14 degrees).
    rig = write_rig(folder / "rigs", "sim.toml", **{**SMALL, "grid_cols": "120", "grid_rows": "90"},
                    num_shots=str(NUM_SHOTS))  # fmt: skip
    run_capture(folder / "session", load_rig(rig), CaptureConfig(scans=True))
    session = Session.open(folder / "session")
    run_register(session)
    run_merge(session)
    run_basemesh(session, BasemeshConfig(base_faces=100, levels=2))
    assert estimate_main([str(session.root), *ESTIMATE_ARGS]) == 0
    return session.root


@pytest.fixture
def broken(finished_session, tmp_path) -> Path:
    """A private copy of the finished session, to damage."""
    root = tmp_path / "session"
    shutil.copytree(finished_session, root)
    return root


LOG = "log.txt"  # append-only: it may only grow


def snapshot(root: Path) -> dict[str, str | bytes]:
    """Session-relative path -> sha256 of every file under ``root`` (the session log's
    content itself, to check that a run only appended to it)."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes() if p.name == LOG else sha256_file(p)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def assert_nothing_lost(
    root: Path, before: dict[str, str], manifest_before: dict, *, damaged: tuple[str, ...] = ()
) -> None:
    """Every file as it was (but the ones the test damaged itself, and session.json,
    which may only gain a failed run's record); no file added or removed."""
    after = snapshot(root)
    if LOG in before:
        assert after[LOG].startswith(before[LOG]), "the session log was rewritten, not appended to"
    else:
        after.pop(LOG, None)  # the first command run on the session starts it
    assert sorted(after) == sorted(before), (
        f"added {sorted(set(after) - set(before))}, removed {sorted(set(before) - set(after))}"
    )
    skip = ("session.json", LOG, *damaged)
    changed = [k for k in before if before[k] != after[k] and k not in skip]
    assert not changed, f"overwritten: {changed}"
    manifest = json.loads((root / "session.json").read_text())
    old_history = manifest_before["history"]
    assert manifest["history"][: len(old_history)] == old_history
    for record in manifest["history"][len(old_history) :]:
        assert record["status"] == "failed", record
    for stage, record in manifest_before["stages"].items():
        if manifest["stages"][stage] != record:
            assert manifest["stages"][stage]["status"] == "failed", stage


def manifest(root: Path) -> dict:
    return json.loads((root / "session.json").read_text())


class _FullDisk:
    """``os`` for ``capture._atomic`` on a disk that fills while a file is written.

    After ``skip`` writes to files whose name contains ``match``, the next one gets
    ``after_bytes`` bytes onto the disk, then ENOSPC; from then on every write fails (a
    full disk stays full) unless ``stays_full`` is False.
    """

    def __init__(self, match: str, after_bytes: int, stays_full: bool, skip: int) -> None:
        self.match, self.left, self.stays_full, self.skip = match, after_bytes, stays_full, skip
        self.full = False
        self.hits = 0

    def __getattr__(self, name):
        return getattr(os, name)

    def write(self, fd, data):
        name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        if not self.full and self.match not in name:
            return os.write(fd, data)
        if self.full and not self.stays_full and self.match not in name:
            return os.write(fd, data)
        self.hits += 1
        if self.hits <= self.skip:
            return os.write(fd, data)
        if self.left > 0:
            n = os.write(fd, bytes(memoryview(data)[: self.left]))
            self.left -= n
            return n
        self.full = True
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.fixture
def full_disk(monkeypatch):
    """``full_disk(match, after_bytes=..., stays_full=True, skip=0)``: see `_FullDisk`."""
    import capture._atomic

    def arm(
        match: str, *, after_bytes: int = 100, stays_full: bool = True, skip: int = 0
    ) -> _FullDisk:
        fake = _FullDisk(match, after_bytes, stays_full, skip)
        monkeypatch.setattr(capture._atomic, "os", fake)
        return fake

    return arm
