"""Whole captures on the simulated rigs, checked against the simulated world's truth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import rigs
from capture import CaptureConfig, CaptureError, read_jsonl, run_capture, sha256_file
from capture._cli import main
from rigs import invert_transform, read_ply, rotation_angle_deg, transform_points
from rigs.sim import build_world
from tests.conftest import SMALL, write_rig

LAYOUT = [
    "session.json",
    "rig.toml",
    "capture/plan.json",
    "capture/shots.jsonl",
    "capture/scans.jsonl",
    "capture/calib/intrinsics.json",
    "capture/contact-sheet.png",
    "ground_truth/cameras.json",
    "ground_truth/scans.json",
    "ground_truth/mesh.ply",
    "ground_truth/world.json",
]


@pytest.fixture(scope="module")
def gantry_session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gantry")
    rig_path = write_rig(folder / "rigs", "sim.toml", **SMALL, num_shots="8")
    session = folder / "session"
    assert main([str(session), "--rig", str(rig_path)]) == 0
    return session, rig_path


def _shots(session: Path) -> list[dict]:
    records, torn = read_jsonl(session / "capture/shots.jsonl")
    assert torn == 0
    return records


def test_session_layout_and_records(gantry_session):
    session, rig_path = gantry_session
    for rel in LAYOUT:
        assert (session / rel).is_file(), rel
    assert (session / "rig.toml").read_bytes() == rig_path.read_bytes()
    shots = _shots(session)
    assert [s["index"] for s in shots] == list(range(8))
    for shot in shots:
        path = session / shot["image"]
        assert shot["image"] == f"capture/images/{shot['index']:04d}.png"
        assert sha256_file(path) == shot["sha256"]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert image.shape == (120, 160, 3) and image.dtype == np.uint8
        assert set(shot["axes_deg"]) == {"azimuth", "elevation"}
        assert np.array(shot["rig_from_cam_prior"]).shape == (4, 4)
    scans, _ = read_jsonl(session / "capture/scans.jsonl")
    assert len(scans) == 10
    for scan in scans:
        assert scan["file"] == f"capture/scans/{scan['index']:03d}.ply"
        assert np.array(scan["world_from_scan_prior"]).shape == (4, 4)
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["schema"] == 1 and manifest["rig"]["name"] == "sim-gantry"
    record = manifest["stages"]["capture"]
    assert record["status"] == "ok" and record["summary"]["num_shots"] == 8
    assert "capture/images/0007.png" in record["outputs"]


def test_ground_truth_cameras_agree_with_the_photos(gantry_session):
    session, rig_path = gantry_session
    rig = rigs.load_rig(session / "rig.toml")
    world, truth = build_world(rig)
    cameras = json.loads((session / "ground_truth/cameras.json").read_text())
    assert cameras["schema"] == 1
    intrinsics = rigs.CameraIntrinsics.from_json(cameras["intrinsics"])
    assert intrinsics == rig.intrinsics()
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    for cam in cameras["shots"]:
        world_from_cam = np.array(cam["world_from_cam"])
        photo = cv2.imread(str(session / cam["image"]))
        directions = intrinsics.pixel_rays(pixels) @ world_from_cam[:3, :3].T
        hits = world.cast_rays(np.broadcast_to(world_from_cam[:3, 3], directions.shape), directions)
        black = photo.reshape(-1, 3).max(axis=1) == 0
        # Where the pixel-centre ray sees the scene the photo is never black; where the
        # photo is black, the ray sees nothing (background is exactly 0).
        assert not np.any(black & hits.hit)
        assert np.mean(hits.hit[~black]) > 0.95
        assert (hits.geometry_ids == 0).mean() > 0.05  # the object is in view


def test_priors_are_close_to_the_truth_but_not_equal(gantry_session):
    session, _ = gantry_session
    cameras = json.loads((session / "ground_truth/cameras.json").read_text())
    world_from_rig = np.array(cameras["world_from_rig"])
    rotation_errors, centre_errors = [], []
    for shot, cam in zip(_shots(session), cameras["shots"], strict=True):
        rig_from_cam_true = invert_transform(world_from_rig) @ np.array(cam["world_from_cam"])
        prior = np.array(shot["rig_from_cam_prior"])
        rotation_errors.append(rotation_angle_deg(prior, rig_from_cam_true))
        centre_errors.append(np.linalg.norm(prior[:3, 3] - rig_from_cam_true[:3, 3]))
    # Seeded kinematic errors: tenths of a degree, millimetres.
    assert 0.01 < np.median(rotation_errors) < 1.0
    assert 1e-4 < np.median(centre_errors) < 0.01
    # The placement is unknown to the pipeline and not the identity.
    assert np.linalg.norm(world_from_rig[:2, 3]) <= 0.03 + 1e-12
    assert not np.allclose(world_from_rig, np.eye(4))


def test_scans_lie_on_the_true_mesh_at_their_true_poses(gantry_session):
    session, _ = gantry_session
    mesh = read_ply(session / "ground_truth/mesh.ply")
    truth = json.loads((session / "ground_truth/scans.json").read_text())
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    for entry in truth["scans"]:
        scan = read_ply(session / entry["file"])
        assert scan.grid_shape == (60, 80)
        points = transform_points(np.array(entry["world_from_scan"]), scan.vertices)
        d = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
        assert np.sqrt(np.mean(d**2)) < 0.0002 * 1.05  # depth noise sigma of sim.toml


def test_rerun_is_skipped_and_says_so(gantry_session, capsys):
    session, rig_path = gantry_session
    before = (session / "session.json").read_text()
    assert main([str(session), "--rig", str(rig_path)]) == 0
    out = capsys.readouterr().out
    assert "skipped" in out and "up to date" in out
    history = json.loads((session / "session.json").read_text())["history"]
    assert len(history) == len(json.loads(before)["history"])


def test_changed_settings_refuse_then_force_supersedes(tmp_path, capsys):
    rig_path = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="3")
    session = tmp_path / "s"
    assert main([str(session), "--rig", str(rig_path), "--no-scans"]) == 0
    first = {s["image"]: s["sha256"] for s in _shots(session)}
    assert main([str(session), "--rig", str(rig_path), "--no-scans", "--shots", "4"]) == 1
    err = capsys.readouterr().err
    assert "config changed: num_shots null -> 4" in err and "--force" in err
    assert {s["image"]: s["sha256"] for s in _shots(session)} == first  # untouched
    assert (
        main([str(session), "--rig", str(rig_path), "--no-scans", "--shots", "4", "--force"]) == 0
    )
    assert len(_shots(session)) == 4
    old = list((session / "superseded").iterdir())
    assert len(old) == 1
    for image, digest in first.items():  # nothing captured is lost
        assert sha256_file(old[0] / image) == digest


def test_deleted_image_is_reported_not_retaken(tmp_path, capsys):
    rig_path = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="3")
    session = tmp_path / "s"
    assert main([str(session), "--rig", str(rig_path), "--no-scans"]) == 0
    (session / "capture/images/0001.png").unlink()
    assert main([str(session), "--rig", str(rig_path), "--no-scans"]) == 1
    assert "output missing: capture/images/0001.png" in capsys.readouterr().err


def test_interrupted_capture_resumes_without_retaking(tmp_path):
    rig = rigs.load_rig(write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="6"))
    session = tmp_path / "s"

    def stop_after_three(done, total, message):
        if message.startswith("shot") and done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_capture(session, rig, CaptureConfig(scans=False), progress=stop_after_three)
    first = {s["index"]: s["sha256"] for s in _shots(session)}
    assert sorted(first) == [0, 1, 2]
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["stages"]["capture"]["status"] == "interrupted"
    with pytest.raises(CaptureError, match="--resume"):
        run_capture(session, rig, CaptureConfig(scans=False))
    # A torn, unrecorded image (a crash mid-write) is removed and retaken.
    (session / "capture/images/0003.png").write_bytes(b"\x89PNG torn")
    result = run_capture(session, rig, CaptureConfig(scans=False, resume=True))
    assert result.status == "ran" and result.summary["resumed_shots"] == 3
    shots = _shots(session)
    assert [s["index"] for s in shots] == list(range(6))
    assert all(first[i] == s["sha256"] for i, s in enumerate(shots[:3]))
    assert cv2.imread(str(session / "capture/images/0003.png")) is not None


def test_turntable_capture_takes_rings(tmp_path):
    rig_path = write_rig(tmp_path / "rigs", "sim-turntable.toml", **SMALL, shots_per_ring="4")
    session = tmp_path / "t"
    assert main([str(session), "--rig", str(rig_path)]) == 0
    shots = _shots(session)
    assert len(shots) == 12
    elevations = sorted({round(s["axes_deg"]["elevation"], 6) for s in shots})
    assert elevations == [15.0, 35.0, 55.0]
    cameras = json.loads((session / "ground_truth/cameras.json").read_text())
    assert len(cameras["shots"]) == 12


def test_plan_only_moves_nothing(tmp_path, capsys):
    rig_path = write_rig(tmp_path / "rigs", "sim.toml", **SMALL)
    session = tmp_path / "p"
    assert main([str(session), "--rig", str(rig_path), "--plan-only"]) == 0
    out = capsys.readouterr().out
    assert "plan: 120 photos (gantry), 10 range scans" in out
    assert not session.exists()


def test_bad_rig_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        (Path(rigs.__file__).parent / "sim.toml")
        .read_text()
        .replace("max_speed_deg_s = 90.0", "max_speed_deg_s = -90.0")
    )
    assert main([str(tmp_path / "s"), "--rig", str(bad)]) == 1
    err = capsys.readouterr().err
    assert str(bad) in err and "axes.azimuth.max_speed_deg_s" in err and "found -90.0" in err
