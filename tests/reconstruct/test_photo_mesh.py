"""Geometry from the photos alone: the visual hull of a simulated turntable session
without a scanner, against the true surface in millimetres, and the chain after it
(basemesh, estimate) running unchanged on it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import open3d as o3d
import pytest

from estimate._cli import main as estimate_main
from reconstruct._cli import main as reconstruct_main
from rigs import read_mesh


def _distances_mm(a, b, n=40000, seed=0) -> np.ndarray:
    """Distances (mm) from ``n`` area samples of mesh ``a`` to mesh ``b``."""
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(a[0]), o3d.utility.Vector3iVector(a[1])
    )
    o3d.utility.random.seed(seed)
    points = np.asarray(legacy.sample_points_uniformly(n).points, np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    other = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(b[0]), o3d.utility.Vector3iVector(b[1])
    )
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(other))
    return scene.compute_distance(o3d.core.Tensor(points)).numpy() * 1000.0


@pytest.fixture(scope="module")
def photos_only(sim_capture, tmp_path_factory):
    """A turntable session of 48 photos (3 rings of 16), no scans and no platform (its
    disc, brighter than the backdrop, would stand in every outline), with the true poses
    as its cameras: the stage is judged on its own, not on the poses."""
    folder = tmp_path_factory.mktemp("photo-mesh")
    session = sim_capture(folder / "s", shots=None, rig="sim-turntable.toml",
                          platform="false", shots_per_ring="16")  # fmt: skip
    session.path("reconstruct").mkdir(exist_ok=True)
    shutil.copyfile(
        session.path("ground_truth/cameras.json"), session.path("reconstruct/cameras.json")
    )
    return session


def test_the_visual_hull_lies_on_the_true_surface(photos_only, capsys):
    session = photos_only
    assert reconstruct_main([str(session.root), "photo-mesh"]) == 0
    out = capsys.readouterr().out
    assert "photo-mesh: geometry_source photos (visual hull only)" in out, out
    photo = read_mesh(session.path("reconstruct/merged.ply"))
    truth = read_mesh(session.path("ground_truth/mesh.ply"))
    there, back = _distances_mm(photo, truth), _distances_mm(truth, photo)
    # Measured at 160 x 120 (a pixel is about 1.1 mm on the torus): 1.3 / 2.8 mm both
    # ways; at 640 x 480, 0.19 / 0.74 (docs/reconstruct.md).
    for d in (there, back):
        assert np.median(d) < 2.0 and np.percentile(d, 90) < 4.0, (
            np.median(d),
            np.percentile(d, 90),
        )
    record = json.loads(session.path("session.json").read_text())["stages"]["photo-mesh"]
    assert record["status"] == "ok" and "reconstruct/merged.ply" in record["outputs"]


def test_basemesh_and_the_estimate_run_on_the_photo_geometry(photos_only, capsys):
    session = photos_only
    if not session.path("reconstruct/merged.ply").exists():
        assert reconstruct_main([str(session.root), "photo-mesh"]) == 0
    mesh = ["--base-faces", "200", "--levels", "2"]
    assert reconstruct_main([str(session.root), "basemesh", *mesh]) == 0
    common = ["--method", "pfa", "--spacing-px", "3", "--holdout", "6"]
    assert estimate_main([str(session.root), *common]) == 0
    assert estimate_main([str(session.root), *common, *mesh, "--geometry", "ground-truth"]) == 0
    reports = {
        path.parent.name.endswith("-gt"): json.loads(path.read_text())
        for path in session.path("estimate").glob("pfa-*/report.json")
    }
    photo, truth = reports[False], reports[True]
    # The held-out photos' object is the photo-mesh stage's silhouette (its level).
    assert photo["backdrop_level"] == truth["backdrop_level"] == 8
    # The hull covers the object's outline in the held-out photos (carved from 6 of the 8).
    assert photo["coverage_pct"] >= 97.0, photo["coverage_pct"]
    # Held-out union PSNR against the same field on the true geometry. Measured at
    # 160 x 120, where the hull is 1.3 mm (1.2 px) off and the texture lands beside its
    # place: 20.8 dB against 28.2, a gap of 7.4 dB (the issue asks 1.5 at full size).
    gap = truth["psnr_union_db"] - photo["psnr_union_db"]
    assert photo["psnr_union_db"] > 18.0 and gap < 10.0, (photo["psnr_union_db"], gap)
    # photo-mesh left out every 8th photo, the estimate held out every 6th: the report
    # names the held-out shots the surface was carved from (the cameras are the truth's
    # 48, so positions are shot numbers).
    assert photo["heldout_seen_by_geometry"] == [6, 12, 18, 30, 36, 42]
    assert truth["heldout_seen_by_geometry"] == []  # the true mesh saw no photo
    # A merge over the photo mesh is refused: merged.ply is the photo-mesh stage's.
    capsys.readouterr()
    assert reconstruct_main([str(session.root), "merge"]) == 1


def test_the_whole_chain_runs_on_the_rigs_own_poses_without_a_scanner(
    sim_capture, tmp_path, capsys
):
    # What a lab without a scanner runs: cameras (the rig's poses: the simulated blob's
    # smooth marble gives too few features at this size to place photos by them), the
    # hull, basemesh, estimate, render. The rig's poses are off by its seeded errors
    # (0.2 degrees on the axis, 2 mm on the arm): the hull takes a pixel's slack.
    from render._cli import main as render_main

    session = sim_capture(tmp_path / "s", shots=None, rig="sim-turntable.toml",
                          platform="false", shots_per_ring="16")  # fmt: skip
    root = str(session.root)
    assert reconstruct_main([root, "cameras", "--mode", "priors"]) == 0
    photo_mesh = ["photo-mesh", "--hull-tolerance-px", "1", "--heldout-every", "6"]
    assert reconstruct_main([root, *photo_mesh]) == 0
    left_out = json.loads(session.path("session.json").read_text())["stages"]["photo-mesh"]
    assert left_out["summary"]["heldout_shots"] == list(range(0, 48, 6))
    assert reconstruct_main([root, "basemesh", "--base-faces", "200", "--levels", "2"]) == 0
    assert estimate_main([root, "--method", "pfa", "--spacing-px", "3", "--holdout", "6"]) == 0
    (path,) = session.path("estimate").glob("pfa-*/report.json")
    report = json.loads(path.read_text())
    # Measured: 20.5 dB over 99.5 % of the object (at the true poses, the test above,
    # 20.8 dB over 99.9 %, its hull carved from 6 of the 8 photos held out there).
    assert report["coverage_pct"] >= 95.0 and report["psnr_union_db"] > 17.0, report
    assert report["heldout_seen_by_geometry"] == []  # photos nothing was fitted to
    capsys.readouterr()
    assert render_main([root, "--heldout"]) == 0
    out = capsys.readouterr().out
    views = {v["shot"]: v["psnr_db"] for v in report["views"]}
    for shot, psnr in views.items():
        # The render stage scores its held-out sheets as the estimate did.
        line = next(x for x in out.splitlines() if x.strip().startswith(f"shot {shot}:"))
        assert abs(float(line.split()[2]) - psnr) < 0.1, (line, psnr)
    assert len(list(session.path("render").glob("*/camera-*-sheet.png"))) == len(views)


def test_silhouette_fills_small_dark_holes_and_keeps_large_ones_and_the_backdrop():
    # A bright disc (area 7,850 px) on a backdrop of grey 25, as templeRing's cloth,
    # with dark spots inside (shadows at the backdrop's level), a see-through gap of
    # 4 % of its area (kept: the temple's gaps between columns are over 5 %), and a
    # one-pixel spur on its edge (taken by the median).
    from reconstruct import silhouette

    grey = np.full((120, 160), 25, np.uint8)
    v, u = np.mgrid[0:120, 0:160]
    disc = (u - 80) ** 2 + (v - 60) ** 2 < 50**2
    grey[disc] = 200
    grey[40:43, 60:63] = 10  # 9 px: filled
    grey[70:75, 90:96] = 25  # 30 px: filled
    grey[50:68, 40:58] = 25  # 324 px, 4 %: kept
    grey[60, 130:134] = 200  # the spur, off the disc's edge at u = 130
    raw = silhouette(grey, 32)
    assert not raw[41, 61] and not raw[72, 92] and raw[60, 132]
    tidy = silhouette(grey, 32, holes_pct=1.0, smooth_px=5)
    assert tidy[41, 61] and tidy[72, 92]
    assert not tidy[59, 49]  # the large gap stays open
    assert not tidy[60, 132] and not tidy[5, 5]  # the spur and the backdrop
    # The disc's outline moves by at most a pixel.
    kept = disc.copy()
    kept[50:68, 40:58] = False
    assert np.count_nonzero(tidy ^ kept) < 0.02 * np.count_nonzero(kept)


def test_depths_no_neighbour_agrees_with_are_dropped():
    # Three photos of a plane 0.5 m ahead, 10 mm apart; one photo's depths 5 % wrong by
    # 3 to 30 mm (a plane sweep's false peaks): only those go.
    from reconstruct import RangeGrid
    from reconstruct._photo_mesh import consistent_depths
    from rigs import CameraIntrinsics

    intrinsics = CameraIntrinsics(80, 60, 100.0, 100.0, 39.5, 29.5)
    v, u = np.mgrid[0:60, 0:80]
    rays = intrinsics.pixel_rays(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    poses = np.array([np.eye(4) for _ in range(3)])
    grids = []
    for k in range(3):
        poses[k][0, 3] = 0.01 * k
        points = rays * (0.5 / rays[:, 2])[:, None]
        grids.append(RangeGrid(f"{k}.png", points, np.arange(len(points)), (60, 80), None))
    rng = np.random.default_rng(0)
    wrong = rng.choice(4800, 240, replace=False)
    grids[0].points_scan[wrong] *= (1 + rng.uniform(0.006, 0.06, 240))[:, None]
    kept = consistent_depths(grids, intrinsics, poses, [[1, 2], [0, 2], [0, 1]],
                             tolerance_m=0.0005)  # fmt: skip
    z = kept[0].points_scan[:, 2]
    assert np.all(np.abs(z - 0.5) < 0.0005)
    # The right ones stay, but for the edge the neighbours do not frame (10 mm at
    # 0.5 m is 2 pixels).
    assert len(z) > 0.9 * (4800 - 240), len(z)
    assert kept[0].grid_index[wrong].max() == -1


def test_the_hull_clips_distance_is_exact_up_to_its_cap_slab_by_slab():
    from scipy.ndimage import distance_transform_edt

    from reconstruct._photo_mesh import outside_distance

    x, y, z = np.mgrid[:90, :70, :60]
    occupied = (x - 40) ** 2 + (y - 30) ** 2 + (z - 30) ** 2 < 15**2
    occupied[np.random.default_rng(0).random(occupied.shape) < 0.0005] = True  # specks
    occupied[:20] = False
    exact = np.minimum(distance_transform_edt(~occupied), 8.0)
    # Slabs of 7 voxels, narrower than the cap: each distance under 8 must still find
    # its nearest occupied voxel in a neighbouring slab.
    got = outside_distance(occupied, 8, slab=7)
    free = ~occupied
    assert got.dtype == np.float16
    assert np.abs(got[free].astype(np.float64) - exact[free]).max() < 0.005  # voxels
    assert np.all(np.isneginf(got[occupied]))
    # Slabs with no occupied voxel within the cap are the cap.
    assert np.all(got[:10] == 8.0)
