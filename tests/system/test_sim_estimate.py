"""slf-estimate on a small simulated session with its true geometry and cameras.

Measured against the simulated world's exact radiance and against held-out photos.
The PSNR floors are what this small session (160x120, 24 photos, 3 held out)
reaches, a few tenths of a dB below (FQ's gain over the median alone: 0.8 dB below), so
that a regression fails; they are far from what the paper's 600-photo sessions reach
(see docs/estimate.md).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from capture import Session
from estimate import EstimateConfig, EstimateError, LumisphereBasis, read_slf_npz, run_estimate
from estimate._cli import main as estimate_main


@pytest.fixture(scope="module")
def session(tmp_path_factory, sim_capture):
    return sim_capture(tmp_path_factory.mktemp("sim-estimate") / "session", shots=24)


def _estimate(session, method, **kw):
    force = kw.pop("force", False)
    config = EstimateConfig(
        method=method, geometry="ground-truth", base_faces=200, levels=3, spacing_px=2.0, **kw
    )
    return run_estimate(session, config, force=force)


@pytest.fixture(scope="module")
def pfa(session):
    return _estimate(session, "pfa", dim=2)


def test_report_has_the_issue_fields_and_they_add_up(session, pfa):
    report = json.loads(session.path(f"estimate/{pfa.summary['run']}/report.json").read_text())
    assert report["method"] == "pfa" and report["settings"]["dim"] == 2
    assert report["num_photos_heldout"] == 3 and report["num_photos_used"] == 21
    points = report["points"]
    assert (
        points["fitted"] + points["diffuse_median_only"] + points["unseen"]
        == (report["num_grid_points"])
    )
    # The default lumisphere, s = 4: 1026 vertices (258 at s = 3).
    vertices = LumisphereBasis.build(report["settings"]["subdivision"]).num_vertices
    assert report["settings"]["subdivision"] == 4 and vertices == 1026
    assert report["bytes_faired"] == report["num_grid_points"] * vertices * 3
    assert report["compression_ratio"] == pytest.approx(
        report["bytes_faired"] / report["bytes_color_arrays"], rel=1e-2
    )
    assert report["compression_ratio"] > 20
    v = report["visibility"]  # every (point, photo) pair counted once, by its outcome
    outcomes = ("backfacing", "frustum", "edge", "occluded", "off_surface", "kept")
    assert sum(v[k] for k in outcomes) == v["num_points"] * report["num_photos_used"]
    assert v["kept"] == report["samples"] and v["num_points"] == report["num_grid_points"]


def test_pfa_against_truth_and_held_out_photos(pfa):
    # Measured: 25.33 dB held out, 25.33 dB against the exact radiance (the median
    # alone: 23.22 and 23.26; at lambda 1e-3 instead of the default 0.3, 24.58).
    assert pfa.summary["psnr_heldout_db"] > 25.0
    assert pfa.summary["psnr_truth_db"] > 25.0


def test_the_stored_field_renders_the_reported_psnr(session, pfa):
    """slf.npz read back gives the same images: the report is computed from what is
    stored, not from the float fit."""
    run = pfa.summary["run"]
    field, geometry = read_slf_npz(session.path(f"estimate/{run}/slf.npz"))
    assert field.method == "pfa" and field.num_points == pfa.summary["grid_points"]
    assert geometry["base_faces"].shape[1] == 3
    basis = LumisphereBasis.build(field.subdivision)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, field.num_points, 1000)
    dirs = rng.normal(size=(1000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    values = field.evaluate(basis, idx, dirs)
    assert values.shape == (1000, 3) and np.all(np.isfinite(values)) and np.all(values >= 0)
    medians_only = field.diffuse[idx]
    from rigs import srgb_to_linear

    np.testing.assert_allclose(
        values[medians_only],
        srgb_to_linear(field.medians_srgb[idx[medians_only]] / 255.0),
        atol=1e-6,
    )


def test_median_only_points_store_no_per_point_rows(session, pfa):
    """Schema 2: the coefficients are stored for the fitted points only, so the colour
    bytes are 3 a point plus a bit, plus q+1 bytes per fitted point, plus prototypes."""
    run = pfa.summary["run"]
    field, _ = read_slf_npz(session.path(f"estimate/{run}/slf.npz"))
    report = json.loads(session.path(f"estimate/{run}/report.json").read_text())
    n, active = field.num_points, int(np.count_nonzero(~field.diffuse))
    points = report["points"]
    assert active == points["fitted"] + points["filled_view_dependent"] < n
    assert field.arrays["coefficients"].shape == (active, 3)
    expected = 3 * n + (n + 7) // 8 + 3 * active + field.arrays["prototypes"].nbytes
    assert report["bytes_color_arrays"] == expected
    # The file codes the same colour smaller; its sections (the header counted with the
    # colour) add up to its size.
    assert 0 < report["bytes_color"] < expected
    assert report["bytes_color"] + report["bytes_geometry"] == report["bytes_file"]


def test_fig4_cone_of_photos_left_out_around_a_held_out_view(session):
    """The paper's Fig. 4 set-up: one held-out view, the photos near it removed too."""
    # s = 3: the cone is what is tested, and the coarser lumisphere fits in a quarter of
    # the time.
    kept = _estimate(session, "pfa", heldout_shots=[12], subdivision=3)
    cone = _estimate(session, "pfa", heldout_shots=[12], exclude_within_deg=40.0, subdivision=3)
    assert kept.summary["heldout"] == cone.summary["heldout"] == 1
    report = json.loads(session.path(f"estimate/{cone.summary['run']}/report.json").read_text())
    assert report["settings"]["heldout_shots"] == [12]
    assert [v["shot"] for v in report["views"]] == [12]
    excluded = report["num_photos_excluded"]
    assert excluded >= 1 and report["num_photos_used"] == 24 - 1 - excluded
    assert kept.summary["photos_used"] == 23
    # Fewer nearby photos: the held-out view is predicted worse.
    assert cone.summary["psnr_truth_db"] < kept.summary["psnr_truth_db"]
    with pytest.raises(EstimateError, match=r"heldout_shots: shots \[99\] are not usable"):
        _estimate(session, "pfa", heldout_shots=[99])


@pytest.mark.heavy
def test_fq_with_lambda_chosen_by_set_aside_photos_beats_the_median_alone(session):
    # s = 3: lambda's choice is what is tested (a fit per candidate), quicker at 258
    # vertices than at the default 1026.
    fq = _estimate(session, "fq", codewords=16, lam="auto", subdivision=3)
    report = json.loads(session.path(f"estimate/{fq.summary['run']}/report.json").read_text())
    curve = report["lambda_selection"]
    assert report["settings"]["lambda"] == "auto" and len(curve) == 7
    assert report["lambda_used"] == min(curve, key=lambda c: c["validation_rms"])["lambda"]
    # Every point forced onto the median-only path: the diffuse texture alone.
    median = _estimate(session, "fq", codewords=16, diffuse_rms=1e9, subdivision=3)
    assert median.summary["diffuse_points"] > 0.8 * median.summary["grid_points"]
    # Measured: FQ 26.17 dB (lambda 0.01 chosen), the median alone 23.26 dB against the
    # truth; with the fixed default lambda = 1, 24.90.
    assert fq.summary["psnr_truth_db"] > median.summary["psnr_truth_db"] + 2.0
    skipped = _estimate(session, "fq", codewords=16, lam="auto", subdivision=3)
    assert skipped.status == "skipped"  # same settings, inputs and code: not redone


def test_bad_arguments_and_missing_geometry_are_named(session, tmp_path, capsys):
    with pytest.raises(EstimateError, match="method: expected one of"):
        EstimateConfig(method="svd")
    with pytest.raises(
        EstimateError,
        match=r"reconstruct/cameras.json: not found \(run "
        r"slf-reconstruct SESSION, whose cameras stage writes it\)",
    ):
        run_estimate(session, EstimateConfig(method="pfa"))
    # Photos only (this session has no scans): the hint is the stage that makes the mesh
    # from the photos, not the scans' registration.
    copy = Session.open(tmp_path / "photos-only", create=True)
    for rel in ("capture", "rig.toml", "session.json"):
        src = session.path(rel)
        (shutil.copytree if src.is_dir() else shutil.copyfile)(src, copy.path(rel))
    copy.path("reconstruct").mkdir()
    shutil.copyfile(
        session.path("ground_truth/cameras.json"), copy.path("reconstruct/cameras.json")
    )
    with pytest.raises(
        EstimateError,
        match=r"subdiv.npz: not found \(run slf-reconstruct SESSION, whose photo-mesh stage "
        r"makes the mesh from the photos",
    ):
        run_estimate(copy, EstimateConfig(method="pfa"))
    assert estimate_main([str(session.root), "--spacing-px", "0"]) == 2
    assert estimate_main([str(session.root), "--method", "pfa"]) == 1
    with pytest.raises(SystemExit) as usage:
        estimate_main([str(session.root), "--heldout-shots", "a,b"])
    assert usage.value.code == 2
    with pytest.raises(EstimateError, match="lam: expected a number > 0 or 'auto'"):
        EstimateConfig(method="pfa", lam=0.0)
    with pytest.raises(EstimateError, match=r"diffuse_rms: expected a number >= 0"):
        EstimateConfig(diffuse_rms=-1.0)
    with pytest.raises(EstimateError, match="exclude_within_deg: expected held-out photos"):
        EstimateConfig(heldout_every=0, exclude_within_deg=10.0)
    # The command names its flag for the same refusal, and exits 2 (usage).
    assert estimate_main([str(session.root), "--lambda", "0"]) == 2
    assert "--lambda: expected a number > 0" in capsys.readouterr().err


def test_ctrl_c_stops_the_estimate_with_one_line(session):
    # A terminal's Ctrl-C reaches the whole process group: the pool's workers ignore it
    # (each printed a KeyboardInterrupt traceback), the command says "interrupted" once
    # and exits 130.
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    argv = [sys.executable, "-m", "estimate._cli", str(session.root), "--geometry",
            "ground-truth", "--base-faces", "200", "--levels", "3", "--workers", "2",
            "--no-gather-cache", "--force", "--method", "fq", "--codewords", "1024"]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(root))
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=env, cwd=root, start_new_session=True)  # fmt: skip
    try:
        # Once the data lumispheres are gathered the pool's workers are up and the fit
        # (FQ 1024: several seconds) runs.
        deadline = time.monotonic() + 120
        line = ""
        while "data lumispheres" not in line and time.monotonic() < deadline:
            line = process.stderr.readline()
            assert line or process.poll() is None, process.stdout.read()
        time.sleep(0.5)
        os.killpg(process.pid, signal.SIGINT)
        out, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130, err
    assert "slf-estimate: interrupted" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
