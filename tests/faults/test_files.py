"""Damaged, missing and foreign session files, stage by stage.

Each test damages one file of a copy of a finished session (``conftest.py``), runs the
stage that reads it through its command, and checks that the command stops with exit
code 1 and a message naming the file, and that nothing else in the session changed.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from capture import sha256_file
from capture._cli import main as capture_main
from estimate._cli import main as estimate_main
from reconstruct._cli import main as reconstruct_main
from render._cli import main as render_main
from tests.faults.conftest import (
    ESTIMATE_ARGS,
    assert_nothing_lost,
    manifest,
    snapshot,
)

SCAN = "capture/scans/003.ply"
PHOTO = "capture/images/0003.png"


def run(main, argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def _rerecord(root, jsonl: str, key: str, rel: str) -> None:
    """Give ``rel``'s record in ``jsonl`` its current hash: the damage then looks like
    what the scanner or the importer wrote, so the reader itself must catch it."""
    path = root / jsonl
    lines = path.read_text().splitlines()
    records = [json.loads(line) for line in lines]
    for record in records:
        if record[key] == rel:
            record["sha256"] = sha256_file(root / rel)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def _body_start(data: bytes) -> int:
    return data.index(b"end_header\n") + len(b"end_header\n")


@pytest.fixture
def before(broken):
    """The session's state just before the stage runs: call after damaging it."""

    def take():
        return snapshot(broken), manifest(broken)

    return take


# -- photos (PNG) ---------------------------------------------------------------------


def _no_grid_points(*args, **kwargs):
    raise AssertionError("the estimate started its work before checking the photos")


@pytest.mark.parametrize("damage", ["truncated", "corrupted"])
def test_a_damaged_photo_stops_the_estimate_before_any_work(
    broken, before, damage, capsys, monkeypatch
):
    png = broken / PHOTO
    data = bytearray(png.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 2] ^= 0x5A  # inside the image data: its chunk's CRC fails
    png.write_bytes(bytes(data))
    state = before()
    monkeypatch.setattr("estimate._stages.grid_points", _no_grid_points)
    code, err = run(estimate_main, [broken, *ESTIMATE_ARGS], capsys)
    assert code == 1 and PHOTO in err and damage in err, err
    assert_nothing_lost(broken, *state, damaged=(PHOTO,))


def test_an_undecodable_photo_is_named_when_it_is_read(tmp_path):
    """load_photo itself (the report, the renderer): cv2 returns None, not an image."""
    from estimate import PhotoError, load_photo

    path = tmp_path / "photo.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(PhotoError, match=r"photo\.png: cannot read as an image"):
        load_photo(path)


def test_a_truncated_photo_stops_photo_registration(broken, before, capsys):
    png = broken / PHOTO
    png.write_bytes(png.read_bytes()[:300])
    state = before()
    code, err = run(reconstruct_main, [broken, "cameras"], capsys)
    assert code == 1 and PHOTO in err and "cannot read as an image" in err, err
    assert_nothing_lost(broken, *state, damaged=(PHOTO,))


def test_a_truncated_photo_stops_the_middlebury_import(tmp_path, capsys):
    import cv2

    folder = tmp_path / "dataset"
    folder.mkdir()
    lines = ["2"]
    for k in range(2):
        image = np.full((48, 64, 3), 40 * (k + 1), np.uint8)
        ok, png = cv2.imencode(".png", image)
        data = png.tobytes()
        (folder / f"view{k}.png").write_bytes(data if k == 0 else data[: len(data) // 2])
        numbers = [100, 0, 31.5, 0, 100, 23.5, 0, 0, 1, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0.5]
        lines.append(f"view{k}.png " + " ".join(str(x) for x in numbers))
    par = folder / "set_par.txt"
    par.write_text("\n".join(lines) + "\n")
    session = tmp_path / "session"
    code, err = run(
        capture_main,
        [session, "import-photos", "--middlebury", par, "--image-turns", "0"],
        capsys,
    )
    assert code == 1 and "view1.png" in err and "cannot read as an image" in err, err
    assert len(err.strip().splitlines()) == 1 and "libpng" not in err, err  # ours, one line
    assert not (session / "capture" / "images").exists() or not any(
        (session / "capture" / "images").iterdir()
    )


# -- range scans (PLY) ----------------------------------------------------------------


def test_a_scan_changed_after_capture_is_refused(broken, before, capsys):
    """Plausible but wrong coordinates (no reader can tell): the capture record's hash."""
    path = broken / SCAN
    data = bytearray(path.read_bytes())
    start = _body_start(bytes(data))
    x = struct.unpack_from("<f", data, start)[0]
    struct.pack_into("<f", data, start, x + 0.003)  # one sample 3 mm off
    path.write_bytes(bytes(data))
    state = before()
    code, err = run(reconstruct_main, [broken, "register", "--force"], capsys)
    assert code == 1 and SCAN in err and "sha256" in err, err
    assert_nothing_lost(broken, *state, damaged=(SCAN,))


@pytest.mark.parametrize(
    "damage, expected",
    [
        ("truncated", "truncated in element"),
        ("header", "header line"),
        ("nan", "NaN or infinite"),
        ("inf", "NaN or infinite"),
    ],
)
def test_a_damaged_scan_is_named(broken, before, damage, expected, capsys):
    """As the scanner or an import wrote it (the record's hash matches the file)."""
    path = broken / SCAN
    data = bytearray(path.read_bytes())
    start = _body_start(bytes(data))
    if damage == "truncated":
        data = data[: start + (len(data) - start) // 2]
    elif damage == "header":
        data = bytes(data).replace(b"element vertex ", b"element vertex x", 1)
    else:
        struct.pack_into("<f", data, start + 4, float(damage))
    path.write_bytes(bytes(data))
    _rerecord(broken, "capture/scans.jsonl", "file", SCAN)
    state = before()
    code, err = run(reconstruct_main, [broken, "register", "--force"], capsys)
    assert code == 1 and SCAN in err and expected in err, err
    assert_nothing_lost(broken, *state, damaged=(SCAN, "capture/scans.jsonl"))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_non_finite_pose_prior_is_named(broken, before, value, capsys):
    path = broken / "capture/scans.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    records[3]["world_from_scan_prior"][0][3] = value
    path.write_text("".join(json.dumps(r) + "\n" for r in records))  # NaN / Infinity
    state = before()
    code, err = run(reconstruct_main, [broken, "register", "--force"], capsys)
    assert code == 1 and "scans.jsonl: record 4" in err and "world_from_scan_prior" in err, err
    assert "finite 4 x 4" in err
    assert_nothing_lost(broken, *state, damaged=("capture/scans.jsonl",))


def test_a_scanner_returning_nan_stops_the_capture_and_keeps_the_scans_before(
    tmp_path, capsys, monkeypatch
):
    from rigs.sim._scanner import SimRangeScanner
    from tests.conftest import SMALL, write_rig

    scan = SimRangeScanner.scan

    def faulty(self, world_from_scan, prior, *, scan_index):
        result = scan(self, world_from_scan, prior, scan_index=scan_index)
        if scan_index == 2:
            result.points_scan[5] = np.nan
        return result

    monkeypatch.setattr(SimRangeScanner, "scan", faulty)
    rig = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="3")
    session = tmp_path / "session"
    code, err = run(capture_main, [session, "--rig", rig], capsys)
    assert code == 1 and "capture/scans/002.ply" in err and "NaN or infinite" in err, err
    records = [
        json.loads(line) for line in (session / "capture/scans.jsonl").read_text().splitlines()
    ]
    assert [r["index"] for r in records] == [0, 1]
    for record in records:
        assert sha256_file(session / record["file"]) == record["sha256"]
    assert sorted(p.name for p in (session / "capture/scans").iterdir()) == ["000.ply", "001.ply"]
    monkeypatch.setattr(SimRangeScanner, "scan", scan)  # the scanner mended: resume
    code, err = run(capture_main, [session, "--rig", rig, "--resume"], capsys)
    assert code == 0, err
    assert len((session / "capture/scans.jsonl").read_text().splitlines()) == 10


def test_a_truncated_merged_mesh_stops_the_base_mesh(broken, before, capsys):
    path = broken / "reconstruct/merged.ply"
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 3])
    state = before()
    code, err = run(reconstruct_main, [broken, "basemesh"], capsys)
    assert code == 1 and "reconstruct/merged.ply" in err and "truncated" in err, err
    assert_nothing_lost(broken, *state, damaged=("reconstruct/merged.ply",))


def test_a_damaged_true_mesh_stops_the_estimate(broken, before, capsys):
    path = broken / "ground_truth/mesh.ply"
    data = path.read_bytes()
    path.write_bytes(data.replace(b"property list uchar int", b"property list uchar integer", 1))
    state = before()
    code, err = run(estimate_main, [broken, *ESTIMATE_ARGS], capsys)
    assert code == 1 and "ground_truth/mesh.ply" in err and "header line" in err, err
    assert_nothing_lost(broken, *state, damaged=("ground_truth/mesh.ply",))


def test_a_stanford_scan_with_nan_stops_the_import(tmp_path, capsys):
    folder = tmp_path / "scans"
    folder.mkdir()
    rows, cols = 3, 4
    points = [[0.001 * c, 0.001 * r, 0.1] for r in range(rows) for c in range(cols)]
    points[5][2] = float("nan")
    header = [
        "ply",
        "format ascii 1.0",
        f"obj_info num_cols {cols}",
        f"obj_info num_rows {rows}",
        f"element vertex {len(points)}",
        "property float x",
        "property float y",
        "property float z",
        f"element range_grid {rows * cols}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [" ".join(f"{v:g}" for v in p) for p in points] + [f"1 {k}" for k in range(rows * cols)]
    (folder / "a.ply").write_text("\n".join(header + body) + "\n")
    conf = folder / "a.conf"
    conf.write_text("bmesh a.ply 0 0 0 0 0 0 1\n")
    session = tmp_path / "session"
    code, err = run(capture_main, [session, "import-scans", "--stanford-conf", conf], capsys)
    assert code == 1 and "a.conf: line 1" in err and "a.ply" in err and "NaN" in err, err
    assert not (session / "capture" / "scans.jsonl").exists()


# -- NaN in the other records -----------------------------------------------------------


def test_a_non_finite_camera_pose_stops_the_estimate(broken, before, capsys):
    path = broken / "ground_truth/cameras.json"
    document = json.loads(path.read_text())
    document["shots"][2]["world_from_cam"][1][3] = float("nan")
    path.write_text(json.dumps(document))
    state = before()
    code, err = run(estimate_main, [broken, *ESTIMATE_ARGS], capsys)
    assert code == 1 and "ground_truth/cameras.json" in err and "finite 4x4" in err, err
    assert_nothing_lost(broken, *state, damaged=("ground_truth/cameras.json",))


def test_a_non_finite_registered_pose_stops_the_merge(broken, before, capsys):
    path = broken / "reconstruct/registration.json"
    document = json.loads(path.read_text())
    document["scans"][3]["world_from_scan"][0][0] = float("inf")
    path.write_text(json.dumps(document))
    state = before()
    code, err = run(reconstruct_main, [broken, "merge"], capsys)
    assert code == 1 and "registration.json: scans[3]" in err and "finite 4 x 4" in err, err
    assert_nothing_lost(broken, *state, damaged=("reconstruct/registration.json",))


# -- missing files --------------------------------------------------------------------


@pytest.mark.parametrize(
    "rel, main, argv, expected",
    [
        (SCAN, reconstruct_main, ["register", "--force"], "expected a file, found nothing"),
        (PHOTO, estimate_main, ESTIMATE_ARGS, "expected a file, found nothing"),
        ("reconstruct/registration.json", reconstruct_main, ["merge"], "not registered yet"),
        ("reconstruct/merged.ply", reconstruct_main, ["basemesh"], "no merged mesh yet"),
        ("ground_truth/mesh.ply", estimate_main, ESTIMATE_ARGS, "not found"),
        ("capture/scans.jsonl", reconstruct_main, ["register"], "no range scans"),
    ],
)
def test_a_missing_file_is_named(broken, before, rel, main, argv, expected, capsys):
    (broken / rel).unlink()
    state = before()
    code, err = run(main, [broken, *argv], capsys)
    assert code == 1 and rel in err and expected in err, err
    assert_nothing_lost(broken, *state)


@pytest.mark.parametrize("main", [capture_main, reconstruct_main, estimate_main, render_main])
def test_a_folder_without_its_manifest_is_no_session(broken, before, main, capsys):
    (broken / "session.json").unlink()
    files = snapshot(broken)
    argv = ["--rig", broken / "rig.toml", "--resume"] if main is capture_main else []
    code, err = run(main, [broken, *argv], capsys)
    assert code == 1 and "session.json" in err, err
    assert snapshot(broken) == files


# -- another schema version -----------------------------------------------------------


@pytest.mark.parametrize("main", [capture_main, reconstruct_main, estimate_main, render_main])
@pytest.mark.parametrize("schema", [2, 0])
def test_a_session_of_another_schema_is_refused_by_every_command(broken, main, schema, capsys):
    path = broken / "session.json"
    document = json.loads(path.read_text())
    document["schema"] = schema
    path.write_text(json.dumps(document))
    files = snapshot(broken)
    argv = ["--rig", broken / "rig.toml", "--resume"] if main is capture_main else []
    code, err = run(main, [broken, *argv], capsys)
    assert code == 1 and "session.json: field 'schema': expected 1" in err, err
    assert f"found {schema}" in err
    assert snapshot(broken) == files  # not even the manifest is rewritten


def test_a_registration_of_another_schema_stops_the_merge(broken, before, capsys):
    path = broken / "reconstruct/registration.json"
    document = json.loads(path.read_text())
    document["schema"] = 2
    path.write_text(json.dumps(document))
    state = before()
    code, err = run(reconstruct_main, [broken, "merge"], capsys)
    assert code == 1 and "registration.json: field 'schema': expected 1, found 2" in err, err
    assert_nothing_lost(broken, *state, damaged=("reconstruct/registration.json",))


def test_cameras_of_another_schema_stop_the_estimate(broken, before, capsys):
    path = broken / "ground_truth/cameras.json"
    document = json.loads(path.read_text())
    document["schema"] = 2
    path.write_text(json.dumps(document))
    state = before()
    code, err = run(estimate_main, [broken, *ESTIMATE_ARGS], capsys)
    assert code == 1 and "cameras.json: schema: expected 1, found 2" in err, err
    assert_nothing_lost(broken, *state, damaged=("ground_truth/cameras.json",))


def test_a_light_field_of_another_schema_stops_the_renderer(broken, before, capsys):
    [run_dir] = [p.parent for p in (broken / "estimate").glob("*/slf.npz")]
    path = run_dir / "slf.npz"
    with np.load(path) as data:
        arrays = dict(data)
    arrays["schema"] = np.array(1)
    with open(path, "wb") as stream:
        np.savez_compressed(stream, **arrays)
    state = before()
    code, err = run(render_main, [broken, "--slf", run_dir.name, "--view", "0,30"], capsys)
    assert code == 1 and "slf.npz: schema: expected 2, found 1" in err, err
    assert_nothing_lost(broken, *state, damaged=(f"estimate/{run_dir.name}/slf.npz",))


def test_a_subdivision_of_another_schema_is_named(broken):
    from reconstruct import ReconstructError, read_subdivision_npz

    path = broken / "reconstruct/subdiv.npz"
    with np.load(path) as data:
        arrays = dict(data)
    arrays["schema"] = np.array(2)
    with open(path, "wb") as stream:
        np.savez_compressed(stream, **arrays)
    with pytest.raises(ReconstructError, match=r"subdiv\.npz: schema: expected 1, found 2"):
        read_subdivision_npz(path)


def test_a_corrupt_line_in_the_middle_of_the_records_is_named(broken, before, capsys):
    """A torn last line is a crash's leftover and ignored; a bad line with records after
    it is damage, and the stage stops naming the file and line."""
    path = broken / "capture/scans.jsonl"
    lines = path.read_text().splitlines()
    lines[4] = lines[4][: len(lines[4]) // 2]
    path.write_text("\n".join(lines) + "\n")
    state = before()
    code, err = run(reconstruct_main, [broken, "register", "--force"], capsys)
    assert code == 1 and "scans.jsonl: line 5" in err, err
    assert_nothing_lost(broken, *state, damaged=("capture/scans.jsonl",))


def test_a_corrupt_line_in_the_photo_records_stops_a_resume(broken, before, capsys):
    """A capture stopped by Ctrl-C (its record says so), then a record damaged: resume
    names the file and line rather than failing with a traceback. (A finished capture
    refuses a changed shots.jsonl before reading it: "output modified".)"""
    path = broken / "capture/shots.jsonl"
    lines = path.read_text().splitlines()
    lines[2] = "{" + lines[2][5:]
    path.write_text("\n".join(lines) + "\n")
    document = manifest(broken)
    document["stages"]["capture"]["status"] = "interrupted"
    (broken / "session.json").write_text(json.dumps(document, indent=2))
    state = before()
    code, err = run(capture_main, [broken, "--rig", broken / "rig.toml", "--resume"], capsys)
    assert code == 1 and "shots.jsonl: line 3" in err and "restore the file" in err, err
    assert_nothing_lost(broken, *state, damaged=("capture/shots.jsonl",))


# -- camera intrinsics ----------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, expected",
    [
        ("fx", float("nan"), "fx: expected a finite number, found nan"),
        ("fy", -700.0, "fy: expected > 0 pixels, found -700.0"),
        ("width", 0, "width: expected a positive integer, found 0"),
        ("dist", [0.0, 0.1], "dist: expected 5 coefficients"),
    ],
)
def test_bad_intrinsics_in_the_cameras_stop_the_estimate(broken, before, field, value, expected,
                                                         capsys):  # fmt: skip
    path = broken / "ground_truth/cameras.json"
    document = json.loads(path.read_text())
    document["intrinsics"][field] = value
    path.write_text(json.dumps(document))
    state = before()
    code, err = run(estimate_main, [broken, *ESTIMATE_ARGS, "--force"], capsys)
    assert code == 1 and "ground_truth/cameras.json: intrinsics: " + expected in err, err
    assert_nothing_lost(broken, *state, damaged=("ground_truth/cameras.json",))


def test_nan_intrinsics_stop_photo_registration(broken, before, capsys):
    path = broken / "capture/calib/intrinsics.json"
    document = json.loads(path.read_text())
    document["intrinsics"]["cx"] = float("nan")
    path.write_text(json.dumps(document))
    state = before()
    code, err = run(reconstruct_main, [broken, "cameras"], capsys)
    assert code == 1 and "intrinsics.json: intrinsics: cx: expected a finite number" in err, err
    assert_nothing_lost(broken, *state, damaged=("capture/calib/intrinsics.json",))


def test_a_corrupt_line_in_the_photo_records_stops_photo_registration(broken, before, capsys):
    path = broken / "capture/shots.jsonl"
    lines = path.read_text().splitlines()
    lines[3] = lines[3][: len(lines[3]) // 2]
    path.write_text("\n".join(lines) + "\n")
    state = before()
    code, err = run(reconstruct_main, [broken, "cameras"], capsys)
    assert code == 1 and "shots.jsonl: line 4" in err, err
    assert_nothing_lost(broken, *state, damaged=("capture/shots.jsonl",))


@pytest.mark.parametrize("keep", [0, 200, 0.5])
def test_a_cut_short_light_field_stops_the_renderer_with_a_message(broken, before, keep, capsys):
    # Empty, a zip header only, half the file: each was a BadZipFile traceback.
    [run_dir] = [p.parent for p in (broken / "estimate").glob("*/slf.npz")]
    path = run_dir / "slf.npz"
    data = path.read_bytes()
    path.write_bytes(data[: int(keep * len(data)) if isinstance(keep, float) else keep])
    state = before()
    code, err = run(render_main, [broken, "--slf", run_dir.name, "--view", "0,30"], capsys)
    assert code == 1 and "slf.npz: cannot read as npz, damaged or cut short" in err, err
    assert "slf-estimate SESSION --force" in err and "Traceback" not in err
    assert_nothing_lost(broken, *state, damaged=(f"estimate/{run_dir.name}/slf.npz",))


def test_a_cut_short_report_stops_the_renderer_with_a_message(broken, before, capsys):
    [run_dir] = [p.parent for p in (broken / "estimate").glob("*/report.json")]
    path = run_dir / "report.json"
    path.write_text(path.read_text()[:300])
    state = before()
    code, err = run(render_main, [broken, "--slf", run_dir.name, "--view", "0,30"], capsys)
    assert code == 1 and "report.json: cannot read as JSON, damaged or cut short" in err, err
    assert_nothing_lost(broken, *state, damaged=(f"estimate/{run_dir.name}/report.json",))


def test_a_cut_short_subdivision_is_named_with_the_command_that_rewrites_it(broken):
    # The estimate reads it through this reader (this session has no photos to estimate).
    from reconstruct import ReconstructError, read_subdivision_npz

    path = broken / "reconstruct/subdiv.npz"
    path.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ReconstructError, match=r"subdiv\.npz: cannot read as \.npz, damaged") as e:
        read_subdivision_npz(path)
    assert "slf-reconstruct SESSION basemesh --force" in str(e.value)
