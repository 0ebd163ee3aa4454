"""The estimate's gather cache (``estimate/.gather/``): a run with another method starts
from an earlier run's grid points and data lumispheres and stores the same field, to the
bit, as a run that gathers afresh; other inputs, other keys; a damaged entry is gathered
again, never trusted; old entries are evicted."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from capture import CaptureConfig, run_capture
from estimate import EstimateConfig, _gather_cache, run_estimate
from estimate._cli import main as estimate_main
from rigs import load_rig
from tests.conftest import SMALL, write_rig

# A tiny session: 160 x 120, 12 photos (10 used), 200 base faces at 3 levels.
ESTIMATE = dict(
    geometry="ground-truth", base_faces=200, levels=3, spacing_px=2.0, training_size=1500
)  # fmt: skip


@pytest.fixture(scope="module")
def session(tmp_path_factory, sim_capture):
    return sim_capture(tmp_path_factory.mktemp("gather-cache") / "session", shots=12)


def _run(session, **kw):
    """(arrays of slf.npz, report) of a forced run."""
    result = run_estimate(session, EstimateConfig(**{**ESTIMATE, **kw}), force=True)
    folder = session.path(f"estimate/{result.summary['run']}")
    with np.load(folder / "slf.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads((folder / "report.json").read_text())


def _entries(session) -> list:
    root = session.path("estimate") / _gather_cache.FOLDER
    return (
        sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
        if root.is_dir()
        else []
    )


def _assert_identical(result, reference):
    arrays, report = result
    ref_arrays, ref_report = reference
    assert arrays.keys() == ref_arrays.keys()
    for name, ref in ref_arrays.items():
        np.testing.assert_array_equal(arrays[name], ref, err_msg=name)
    for key in ("psnr_heldout_db", "psnr_truth_db", "samples", "points", "num_grid_points",
                "depth_tolerance_m", "bytes_color_arrays", "bytes_color"):  # fmt: skip
        assert report[key] == ref_report[key], key
    drop = lambda v: {k: x for k, x in v.items() if k != "seconds"}  # noqa: E731
    assert drop(report["visibility"]) == drop(ref_report["visibility"])


def test_another_method_reuses_the_gather_and_stores_the_same_field(session):
    first = _run(session, method="fair", workers=1)
    assert first[1]["gather_cache"] == "stored"
    assert len(_entries(session)) == 1
    reused = _run(session, method="pfa", dim=2, workers=1)
    assert reused[1]["gather_cache"] == "reused"
    assert "grid_s" not in reused[1]["seconds"]  # no grid points, no depth images
    fresh = _run(session, method="pfa", dim=2, workers=1, gather_cache=False)
    assert fresh[1]["gather_cache"] == "off"
    _assert_identical(reused, fresh)
    # Worker processes fit from the reused chunk files too.
    pooled = _run(session, method="pfa", dim=2, workers=2)
    assert pooled[1]["gather_cache"] == "reused"
    assert pooled[1]["executor"]["kind"] != "in-process"
    _assert_identical(pooled, fresh)
    assert len(_entries(session)) == 1  # nothing new stored


def test_other_spacing_or_threshold_is_another_entry(session):
    before = set(_entries(session))
    _run(session, method="pfa", workers=1)
    spaced = _run(session, method="pfa", workers=1, spacing_px=3.0)
    assert spaced[1]["gather_cache"] == "stored"
    after = set(_entries(session))
    assert len(after - before) == 1 or len(after) == _gather_cache.KEEP


def test_a_damaged_entry_is_gathered_again(session, caplog):
    reference = _run(session, method="pfa", workers=1, gather_cache=False)
    _run(session, method="pfa", workers=1)  # stored or reused: an entry exists
    root = session.path("estimate") / _gather_cache.FOLDER
    entry = max((p for p in root.iterdir() if not p.name.startswith(".")),
                key=lambda p: p.stat().st_mtime)  # fmt: skip
    state = entry / "state.npz"
    state.write_bytes(state.read_bytes()[:100])  # truncated
    with caplog.at_level("WARNING", logger="estimate._gather_cache"):
        again = _run(session, method="pfa", workers=1)
    assert again[1]["gather_cache"] == "stored"
    assert "damaged gather cache entry" in caplog.text and str(entry) in caplog.text
    _assert_identical(again, reference)
    # A chunk file missing from an entry: the same.
    (entry / "0003.npz").unlink()
    assert _run(session, method="pfa", workers=1)[1]["gather_cache"] == "stored"


def test_the_key_follows_photos_poses_and_settings(session, tmp_path):
    from reconstruct import read_cameras

    cameras, images, _, _ = read_cameras(session, "ground_truth/cameras.json")
    photos = [session.path(p) for p in images[:3]]
    mesh = type("Mesh", (), {"vertices": [np.eye(3)], "faces": [np.array([[0, 1, 2]])]})()
    base = dict(code="c1", mesh=mesh, occluders=[], cameras=cameras[:3], photo_paths=photos,
                spacing_px=1.0, diffuse_rms=0.01)  # fmt: skip
    key = _gather_cache.gather_key(**base)
    assert _gather_cache.gather_key(**base) == key
    copy = tmp_path / "photo.png"
    data = bytearray(photos[1].read_bytes())
    data[-20] ^= 1  # one bit of one photo
    copy.write_bytes(bytes(data))
    moved = [(cameras[1][0], cameras[1][1] @ np.diag([1.0, 1.0, 1.0, 1.0]))]
    moved[0][1][0, 3] += 1e-6  # a micrometre
    others = [
        {"photo_paths": [photos[0], copy, photos[2]]},
        {"cameras": [cameras[0], *moved, cameras[2]]},
        {"spacing_px": 2.0},
        {"diffuse_rms": 0.02},
        {"code": "c2"},
        {"occluders": [(np.eye(3), np.array([[0, 1, 2]]))]},
    ]
    keys = {_gather_cache.gather_key(**{**base, **change}) for change in others}
    assert len(keys) == len(others) and key not in keys


def test_only_the_newest_entries_are_kept(tmp_path):
    root = tmp_path / _gather_cache.FOLDER
    now = time.time()
    for k in range(_gather_cache.KEEP + 2):
        (root / f"entry{k}").mkdir(parents=True)
        os.utime(root / f"entry{k}", (now - 100 * k, now - 100 * k))
    (root / ".tmp-writing").mkdir()  # a store under way is never removed
    _gather_cache._evict(root)
    names = sorted(p.name for p in root.iterdir())
    assert names == [".tmp-writing", *[f"entry{k}" for k in range(_gather_cache.KEEP)]]


def test_cli_no_gather_cache_keeps_nothing(tmp_path):
    folder = tmp_path / "s"
    rig = write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="6")
    run_capture(folder, load_rig(rig), CaptureConfig(scans=False))
    args = [str(folder), "--geometry", "ground-truth", "--base-faces", "100", "--levels", "2",
            "--spacing-px", "3", "--holdout", "3", "--workers", "1"]  # fmt: skip
    assert estimate_main([*args, "--no-gather-cache"]) == 0
    assert not (folder / "estimate" / _gather_cache.FOLDER).exists()
    assert estimate_main([*args, "--method", "fq", "--codewords", "8"]) == 0
    assert len(list((folder / "estimate" / _gather_cache.FOLDER).iterdir())) == 1
