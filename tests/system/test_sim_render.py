"""slf-render on a small simulated session: the renderer reproduces the estimate's
report at held-out photos, and writes orbits and videos."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from estimate import EstimateConfig, read_slf_npz, run_estimate
from render._cli import main as render_main
from rigs import load_rig


@pytest.fixture(scope="module")
def estimated(small_pfa_estimate):
    """The shared small PFA session of tests/conftest.py (the viewer tests use it too)."""
    return small_pfa_estimate


def test_held_out_renders_match_the_report_within_a_tenth_of_a_db(estimated, capsys):
    session, run = estimated
    assert render_main([str(session.root), "--slf", run, "--heldout"]) == 0
    report = json.loads(session.path(f"estimate/{run}/report.json").read_text())
    rendered = json.loads(session.path(f"render/{run}/render.json").read_text())
    by_shot = {e["shot"]: e for e in rendered["images"]}
    assert sorted(by_shot) == sorted(v["shot"] for v in report["views"])
    sq, pixels = 0.0, 0
    for view in report["views"]:
        ours = by_shot[view["shot"]]
        assert abs(ours["psnr_db"] - view["psnr_db"]) <= 0.1
        assert abs(ours["pixels"] - view["pixels"]) <= 0.01 * view["pixels"]
        sq += ours["rms"] ** 2 * ours["pixels"]
        pixels += ours["pixels"]
        assert session.path(ours["sheet"]).is_file() and session.path(ours["file"]).is_file()
    pooled = 10 * np.log10(255.0**2 / (sq / pixels))
    assert abs(pooled - report["psnr_heldout_db"]) <= 0.1
    out = capsys.readouterr().out
    assert f"shot {report['views'][0]['shot']}:" in out and "median pass 1" in out


def test_orbit_video_and_views(estimated, tmp_path):
    session, run = estimated
    video = tmp_path / "orbit.mp4"
    argv = [str(session.root), "--slf", run, "--orbit", "6", "--video", str(video),
            "--size", "128x96", "--view", "30,40"]  # fmt: skip
    assert render_main(argv) == 0
    rendered = json.loads(session.path(f"render/{run}/render.json").read_text())
    orbit = [e for e in rendered["images"] if "orbit-" in e["file"]]
    assert len(orbit) == 6 and rendered["size"] == [128, 96]
    # The object is in every frame, and the orbit turns it: the frames differ.
    assert all(e["object_pixels"] > 300 for e in rendered["images"])
    frames = [cv2.imread(str(session.path(e["file"]))) for e in orbit]
    assert frames[0].shape == (96, 128, 3)
    assert np.abs(frames[0].astype(int) - frames[3].astype(int)).mean() > 1.0
    # The whole object is framed: nothing of it on the frames' edges.
    for frame in frames:
        lit = frame.max(axis=2) > 0
        assert not (lit[0].any() or lit[-1].any() or lit[:, 0].any() or lit[:, -1].any())
    capture = cv2.VideoCapture(str(video))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    assert count == 6


def test_bad_requests_are_named(estimated, tmp_path, capsys):
    session, run = estimated
    assert render_main([str(session.root), "--slf", "no-such-run"]) == 1
    assert "no-such-run/slf.npz: not found (runs in this session: ['" in capsys.readouterr().err
    assert render_main([str(session.root), "--slf", run, "--camera", "999"]) == 1
    assert "camera: shot 999 is not a usable photo" in capsys.readouterr().err
    assert render_main([str(session.root), "--video", str(tmp_path / "v.mp4")]) == 2
    assert "--video: expected an orbit of N > 0 frames" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:
        render_main([str(session.root), "--size", "640by480"])
    assert usage.value.code == 2


def test_hole_filling_leaves_no_black_object_pixels(estimated):
    """Grid points no photo saw render black without hole filling; with it (the default)
    they take a diffused median, so object pixels are hardly ever black."""
    session, run = estimated
    unfilled = run_estimate(session, EstimateConfig(
        method="pfa", geometry="ground-truth", base_faces=200, levels=3, spacing_px=2.0,
        fill_holes=False,
    )).summary["run"]  # fmt: skip
    report = json.loads(session.path(f"estimate/{run}/report.json").read_text())
    assert report["points"]["filled"] == report["points"]["unseen"] > 0
    from estimate import scene_occluders
    from render import SlfScene
    from render._views import orbit_poses

    black = {}
    for name in (run, unfilled):
        scene = SlfScene.load(session.path(f"estimate/{name}/slf.npz"))
        scene.occluders = scene_occluders(session, "ground-truth", scene.vertices)
        centre, radius = scene.centre_and_radius()
        intrinsics = load_rig(session.path("rig.toml")).intrinsics()
        dark = total = 0
        for pose in orbit_poses(centre, [0, 0, 1], 8, 5.0, 6 * radius):
            frame = scene.render(intrinsics, pose)
            dark += int(np.sum(np.all(frame.linear[frame.object_mask] <= 0, axis=1)))
            total += int(frame.object_mask.sum())
        black[name] = dark / total
    # Measured: 7.6 % of the object pixels black without filling; with it 0.08 %, one
    # speck where a filled neighbourhood's view-dependent part, in a direction no photo
    # saw (5 degrees up), goes below zero (its medians are bright).
    assert black[unfilled] > 0.02
    assert black[run] < 0.002 and black[run] < 0.05 * black[unfilled]


def test_edit_writes_a_new_run_and_never_touches_the_original(estimated, capsys):
    import hashlib

    session, run = estimated
    original = session.path(f"estimate/{run}/slf.npz")
    digest = hashlib.sha256(original.read_bytes()).hexdigest()
    argv = [str(session.root), "edit", "--slf", run, "--rotate-environment", "0,0,30"]
    assert render_main(argv) == 0
    new = f"{run}-edit-rot0_0_30"
    assert f"--slf {new}" in capsys.readouterr().out
    assert render_main(argv) == 0  # the same edit again: up to date, skipped
    assert "edit: skipped" in capsys.readouterr().out
    assert render_main(argv + ["--force"]) == 0  # a derived run: --force writes it again
    # A folder of that name the manifest did not write is never overwritten.
    stray = session.path(f"estimate/{run}-edit-bias0.3")
    stray.mkdir()
    assert render_main([str(session.root), "edit", "--slf", run, "--bias", "0.3"]) == 1
    assert "exists and was not written by this edit" in capsys.readouterr().err
    # A flag of the other stage is refused, not ignored.
    assert render_main([str(session.root), "--slf", run, "--bias", "0.3"]) == 2
    assert "--bias: a flag of the edit stage, not of render" in capsys.readouterr().err
    assert hashlib.sha256(original.read_bytes()).hexdigest() == digest
    # The medians were relit by default; --keep-median leaves them as photographed.
    assert render_main(argv + ["--keep-median"]) == 0
    kept = f"{run}-edit-rot0_0_30-keepmedian"
    source, _ = read_slf_npz(original)
    relit, _ = read_slf_npz(session.path(f"estimate/{new}/slf.npz"))
    unlit, _ = read_slf_npz(session.path(f"estimate/{kept}/slf.npz"))
    assert np.array_equal(unlit.medians_srgb, source.medians_srgb)
    assert not np.array_equal(relit.medians_srgb, source.medians_srgb)
    edit = json.loads(session.path(f"estimate/{new}/edit.json").read_text())
    assert edit["median_relit"]["points"] == source.num_points
    assert (
        json.loads(session.path(f"estimate/{kept}/edit.json").read_text())["median_relit"] is None
    )
    # For one material: the view-dependent part from the point with the turned normal.
    assert render_main(argv + ["--match-normals"]) == 0
    matched = json.loads(
        session.path(f"estimate/{run}-edit-rot0_0_30-matched/edit.json").read_text()
    )["normals_matched"]
    assert 0 <= matched["median_deg"] <= matched["p95_deg"] <= matched["max_deg"] < 180
    # The edited run renders, at the source report's held-out views.
    assert render_main([str(session.root), "--slf", new, "--heldout"]) == 0
    rendered = json.loads(session.path(f"render/{new}/render.json").read_text())
    report = json.loads(session.path(f"estimate/{run}/report.json").read_text())
    assert len(rendered["images"]) == len(report["views"])
    assert render_main([str(session.root), "edit", "--slf", run, "--bias", "0.7"]) == 0
    # A twisted copy: the geometry moves (its silhouette changes), and it still renders.
    assert render_main([str(session.root), "edit", "--slf", run, "--deform", "twist:40"]) == 0
    twisted = f"{run}-edit-twist40"
    assert render_main([str(session.root), "--slf", twisted, "--view", "0,20"]) == 0
    assert render_main([str(session.root), "--slf", run, "--view", "0,20"]) == 0
    views = [json.loads(session.path(f"render/{r}/render.json").read_text())["images"][-1]
             for r in (twisted, run)]  # fmt: skip
    first, second = (cv2.imread(str(session.path(v["file"]))) for v in views)
    assert first.shape == second.shape and views[0]["object_pixels"] > 300
    assert np.any(np.all(first == 0, axis=2) != np.all(second == 0, axis=2))
    assert render_main([str(session.root), "edit", "--slf", run]) == 1
    assert "nothing to do: expected an edit" in capsys.readouterr().err


def test_level_of_detail_matches_the_uniform_mesh_without_cracks(estimated):
    """LOD renders (0.5 px tolerance) against the uniform finest mesh at the same views:
    at least 40 dB, fewer faces, and no background pixel inside the silhouette."""
    session, run = estimated
    from estimate import psnr_db, scene_occluders, to_srgb8
    from render import SlfScene
    from render._lod import LodOptions
    from render._views import view_pose

    scene = SlfScene.load(session.path(f"estimate/{run}/slf.npz"))
    scene.occluders = scene_occluders(session, "ground-truth", scene.vertices)
    centre, radius = scene.centre_and_radius()
    intrinsics = load_rig(session.path("rig.toml")).intrinsics()
    for azimuth, distance in [(0, 6), (120, 6), (240, 2.5)]:
        pose = view_pose(centre, [0, 0, 1], azimuth, 25.0, distance * radius)
        uniform = scene.render(intrinsics, pose)
        lod = scene.render(intrinsics, pose, scene.lod_state(LodOptions(0.5, 0.2, 0)))
        everywhere = np.ones(uniform.object_mask.shape, bool)
        psnr, _ = psnr_db(to_srgb8(lod.linear), to_srgb8(uniform.linear), everywhere)
        assert psnr >= 40.0, (azimuth, distance, psnr)
        assert lod.faces_shown < 0.7 * uniform.faces_shown
        inner = cv2.erode(uniform.object_mask.astype(np.uint8), np.ones((3, 3), np.uint8))
        assert not np.any(inner.astype(bool) & ~lod.object_mask)


def test_lod_orbit_records_its_settings_and_faces(estimated):
    session, run = estimated
    argv = [str(session.root), "--slf", run, "--orbit", "4", "--view", "30,20", "--lod"]
    assert render_main([*argv, "--heldout"]) == 0
    rendered = json.loads(session.path(f"render/{run}/render.json").read_text())
    assert rendered["lod"] == {"tolerance_px": 0.5, "silhouette_tolerance_px": 0.2,
                               "geomorph_frames": 4}  # fmt: skip
    lod = [e for e in rendered["images"] if "orbit-" in e["file"] or "view-" in e["file"]]
    assert len(lod) == 5 and all(0 < e["faces_shown"] < rendered["faces"] for e in lod)
    # Photo poses stay on the uniform mesh: their PSNR is the report's.
    photos = [e for e in rendered["images"] if "psnr_db" in e]
    assert photos and all(e["faces_shown"] == rendered["faces"] for e in photos)
    assert render_main([*argv, "--lod-tolerance", "0"]) == 2  # a bad value: usage


def test_render_goes_through_the_manifest_and_skips_when_unchanged(estimated, capsys):
    # A render is a stage: recorded as render:<run>, skipped when the field, its report,
    # the cameras and the view spec are unchanged and its images are there, rerun with
    # --force or when an image it wrote is gone.
    session, run = estimated
    argv = [str(session.root), "--slf", run, "--view", "30,20", "--size", "64x48"]
    assert render_main(argv) == 0
    assert "render: 1 images" in capsys.readouterr().out
    record = session.stage_record(f"render:{run}")
    assert record["status"] == "ok" and record["config"]["views"] == [[30.0, 20.0]]
    assert render_main(argv) == 0
    assert "render: skipped" in capsys.readouterr().out
    assert render_main([*argv, "--force"]) == 0
    assert "render: 1 images" in capsys.readouterr().out
    written = sorted(session.path(f"render/{run}").glob("view-az30-el20-*.png"))
    assert len(written) == 1
    written[0].unlink()
    assert render_main(argv) == 0
    assert "render: 1 images" in capsys.readouterr().out and written[0].is_file()
