"""A disk that fills while a stage writes (simulated: ``os.write`` in ``capture._atomic``,
through which every session file is written, gets part of the data out, then ENOSPC).

The stage stops with a message naming the file it could not write, the files it was
replacing keep their old content (outputs that belong together are replaced together
or not at all), no temporary file is left, and a capture can be resumed.
"""

from __future__ import annotations

import json

from capture import read_jsonl, sha256_file
from capture._cli import main as capture_main
from estimate._cli import main as estimate_main
from reconstruct._cli import main as reconstruct_main
from tests.conftest import SMALL, write_rig
from tests.faults.conftest import ESTIMATE_ARGS, assert_nothing_lost, manifest, snapshot
from tests.faults.test_files import run

FULL = "No space left on device (ENOSPC)"


def test_the_base_mesh_and_its_subdivision_are_replaced_together_or_not_at_all(
    broken, full_disk, capsys
):
    """K0 is written, then the disk fills during subdiv.npz: base.ply must not be the
    new K0 beside the old subdivision. The disk stays full, so the failed run cannot be
    recorded either: session.json is unchanged too."""
    state = snapshot(broken), manifest(broken)
    disk = full_disk("subdiv.npz", after_bytes=4096)
    code, err = run(reconstruct_main, [broken, "basemesh", "--base-faces", "80", "--force"], capsys)
    assert disk.hits > 0
    assert code == 1 and "reconstruct/subdiv.npz: cannot write" in err and FULL in err, err
    assert "previous content is kept, and the file written with it was not replaced" in err
    assert_nothing_lost(broken, *state)
    assert snapshot(broken)["session.json"] == state[0]["session.json"]


def test_a_full_disk_while_writing_the_merged_mesh_keeps_the_old_one(broken, full_disk, capsys):
    state = snapshot(broken), manifest(broken)
    full_disk("merged.ply", after_bytes=10_000, stays_full=False)
    code, err = run(reconstruct_main, [broken, "merge", "--voxel-mm", "3", "--force"], capsys)
    assert code == 1 and "reconstruct/merged.ply: cannot write" in err and FULL in err, err
    assert_nothing_lost(broken, *state)  # the failed run is recorded (disk has room again)
    record = manifest(broken)["stages"]["merge"]
    assert record["status"] == "failed" and "merged.ply" in record["error"]


def test_the_light_field_and_its_report_are_replaced_together_or_not_at_all(
    broken, full_disk, capsys
):
    """A photo retaken brighter: the same run computes a different slf.npz, then the
    disk fills during report.json; the old slf.npz must stay beside the old report."""
    import cv2

    photo = broken / "capture/images/0004.png"
    image = cv2.imread(str(photo), cv2.IMREAD_UNCHANGED)
    photo.write_bytes(cv2.imencode(".png", cv2.add(image, 20))[1].tobytes())
    state = snapshot(broken), manifest(broken)
    full_disk("report.json", after_bytes=200)
    code, err = run(estimate_main, [broken, *ESTIMATE_ARGS], capsys)
    assert code == 1 and "report.json: cannot write" in err and FULL in err, err
    # slf.npz and photograph.slf were written with it.
    assert "none of the 2 files written with it was replaced" in err
    assert_nothing_lost(broken, *state)


def _capture(tmp_path):
    rig = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="6")
    return rig, tmp_path / "session"


def _complete(session) -> None:
    records, torn = read_jsonl(session / "capture/shots.jsonl")
    assert torn == 0 and sorted(r["index"] for r in records) == list(range(6))
    for record in records:
        assert sha256_file(session / record["image"]) == record["sha256"]
    names = sorted(p.name for p in (session / "capture/images").iterdir())
    assert names == [f"{k:04d}.png" for k in range(6)]  # no temporary or unrecorded file


def test_a_full_disk_during_a_photo_stops_the_capture_and_resume_finishes_it(
    tmp_path, full_disk, monkeypatch, capsys
):
    rig, session = _capture(tmp_path)
    full_disk("0003.png", after_bytes=1000, stays_full=False)
    code, err = run(capture_main, [session, "--rig", rig, "--no-scans"], capsys)
    assert code == 1 and "capture/images/0003.png: cannot write" in err and FULL in err, err
    records, torn = read_jsonl(session / "capture/shots.jsonl")
    assert [r["index"] for r in records] == [0, 1, 2] and torn == 0
    kept = {r["image"]: r["sha256"] for r in records}
    for rel, sha in kept.items():
        assert sha256_file(session / rel) == sha
    assert sorted(p.name for p in (session / "capture/images").iterdir()) == [
        "0000.png",
        "0001.png",
        "0002.png",
    ]
    monkeypatch.undo()  # space freed
    code, err = run(capture_main, [session, "--rig", rig, "--no-scans", "--resume"], capsys)
    assert code == 0, err
    _complete(session)
    for rel, sha in kept.items():  # the photos taken before are the same files
        assert sha256_file(session / rel) == sha


def test_a_full_disk_in_the_middle_of_a_record_leaves_a_torn_line_that_resume_repairs(
    tmp_path, full_disk, monkeypatch, capsys
):
    """The second record gets 30 bytes onto the disk: a torn last line, which readers
    ignore; photo 0001 is on disk without its record, so resume takes it again."""
    rig, session = _capture(tmp_path)
    full_disk("shots.jsonl", after_bytes=30, stays_full=False, skip=1)
    code, err = run(capture_main, [session, "--rig", rig, "--no-scans"], capsys)
    assert code == 1 and "capture/shots.jsonl: cannot write" in err and FULL in err, err
    assert "records before this one are kept" in err
    records, torn = read_jsonl(session / "capture/shots.jsonl")
    assert [r["index"] for r in records] == [0] and torn == 1
    monkeypatch.undo()
    code, err = run(capture_main, [session, "--rig", rig, "--no-scans", "--resume"], capsys)
    assert code == 0, err
    _complete(session)
    assert json.loads((session / "session.json").read_text())["stages"]["capture"]["status"] == "ok"


class _NumpyOnFullDisk:
    """``np`` for ``estimate._stages`` on a disk that fills: ``savez`` to a scratch file
    of chunk ``chunk`` or later raises ENOSPC; everything else is numpy's."""

    def __init__(self, chunk: int) -> None:
        import numpy

        self.numpy, self.chunk, self.hits = numpy, chunk, 0

    def __getattr__(self, name):
        return getattr(self.numpy, name)

    def savez(self, path, *args, **kw):
        import errno
        import os
        from pathlib import Path

        name = Path(path).name
        if ".spill-" in str(path) and name[:4].isdigit() and int(name[:4]) >= self.chunk:
            self.hits += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self.numpy.savez(path, *args, **kw)


def test_a_full_disk_during_the_scratch_samples_names_the_file(broken, monkeypatch, capsys):
    """The data lumispheres stream through a scratch folder in estimate/: a full disk
    there stops the run naming the scratch file, leaves no scratch folder behind and
    changes nothing in the session (before: a bare ENOSPC without a file name)."""
    import estimate._stages

    state = snapshot(broken), manifest(broken)
    fake = _NumpyOnFullDisk(chunk=3)
    monkeypatch.setattr(estimate._stages, "np", fake)
    args = [broken, *ESTIMATE_ARGS, "--workers", "1", "--no-gather-cache", "--force"]
    code, err = run(estimate_main, args, capsys)
    assert fake.hits == 1
    assert code == 1 and "data lumispheres chunk 3: " in err, err
    assert "estimate/.spill-" in err and "0003.npz: cannot write" in err and FULL in err, err
    assert "nothing in the session was changed" in err
    monkeypatch.undo()
    assert not list((broken / "estimate").glob(".spill-*"))
    assert_nothing_lost(broken, *state)
