"""The session report (``slf-render SESSION report``): verdicts from the session's own
files, and a page that headless Chromium draws with every image loaded and no console
error."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from capture import Session
from render._cli import main as render_main
from render._report import session_verdicts
from tests.render.test_viewer import _chromium


@pytest.fixture
def session(small_pfa_estimate, tmp_path):
    """A copy of the small estimated session whose cameras file says two photos failed
    (the true poses, two statuses changed: what the cameras stage writes for a photo it
    could not place)."""
    source, run = small_pfa_estimate
    root = tmp_path / "session"
    shutil.copytree(source.root, root)
    truth = json.loads((root / "ground_truth/cameras.json").read_text())
    shots = [
        {"index": s["index"], "image": s["image"], "world_from_cam": s["world_from_cam"],
         "reprojection_rms_px": 0.4, "status": "ok"}
        for s in truth["shots"]
    ]  # fmt: skip
    shots[3]["status"] = "failed: 33 % of its observations are outliers (limit 20 %)"
    shots[7]["status"] = "failed: too few observations (3, at least 6)"
    document = {"schema": 1, "mode": "rig", "intrinsics": truth["intrinsics"], "shots": shots,
                "weakly_pinned": ["the cameras' common turn about (0, 0, 1) is pinned to 1.8 "
                                  "degrees"]}  # fmt: skip
    (root / "reconstruct").mkdir(exist_ok=True)
    (root / "reconstruct/cameras.json").write_text(json.dumps(document))
    assert render_main([str(root), "--slf", run, "--heldout"]) == 0
    return Session.open(root), run


def test_the_verdicts_name_failed_photos_unseen_surface_and_held_out_quality(session):
    session, run = session
    report = json.loads(session.path(f"estimate/{run}/report.json").read_text())
    verdicts = {v.stage: v for v in session_verdicts(session)}
    cameras = verdicts["cameras"]
    assert cameras.level == "warn"
    assert cameras.lines[0].startswith("22 of 24 photos placed")
    assert any("0003.png: failed: 33 % of its observations" in line for line in cameras.lines)
    assert any("weakly pinned" in line for line in cameras.lines)
    estimate = verdicts[f"estimate {run}"]
    text = " ".join(estimate.lines)
    assert f"{report['psnr_union_db']} dB over the union" in text
    assert f"{report['coverage_pct']} % of the object's pixels covered" in text
    unseen = 100.0 * report["points"]["unseen"] / report["num_grid_points"]
    assert report["points"]["unseen"] > 0 and f"{unseen:.1f} % of the surface no photo saw" in text
    assert verdicts["capture"].lines == ["24 photos and 0 range scans captured"]
    # The simulated photos have noise 1 grey level (the rig file's noise_sigma). The
    # estimate counts texture as noise too (about 2.8 here, at 160 x 120): an upper bound,
    # never below the truth, and the verdict says so.
    assert 0.95 <= report["noise_sigma8"] <= 4.0, report["noise_sigma8"]
    ceiling = report["psnr_noise_ceiling_db"]
    assert f"a perfect render would score at least {ceiling:.1f} dB" in text


def test_the_page_draws_in_chromium_with_every_image_and_no_console_error(session, tmp_path,
                                                                          capsys):  # fmt: skip
    session, run = session
    capsys.readouterr()
    assert render_main([str(session.root), "report"]) == 0
    out = capsys.readouterr().out
    assert "report: cameras: 22 of 24 photos placed" in out
    page = session.path("report.html")
    text = page.read_text()
    assert "framed in red" in text and "Quality against size" in text
    assert text.count("-sheet.png") >= 3  # the held-out sheets, captioned with their PSNR
    flags = ["--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
             f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0",
             "--host-resolver-rules=MAP * ~NOTFOUND"]  # fmt: skip
    done = subprocess.run(
        [_chromium(), *flags, "--dump-dom", page.as_uri()],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    images = session.path("report").glob("*.png")
    assert any(images)
    found = re.search(r'data-images="(\d+) loaded (\d+) failed (\d+)"', done.stdout)
    assert found, done.stderr[-2000:]
    total, loaded, failed = (int(g) for g in found.groups())
    assert total >= 4 and loaded == total and failed == 0, found.group(0)
    console = [line for line in done.stderr.splitlines() if ":CONSOLE" in line]
    assert not console, console


def test_an_estimate_scored_on_photos_its_surface_was_made_from_is_a_warning():
    from render._report import _estimate

    run = {"num_grid_points": 100, "psnr_union_db": 30.0, "coverage_pct": 99.5,
           "num_heldout_rendered": 2, "points": {"unseen": 0}}  # fmt: skip
    assert _estimate("r", {**run, "heldout_seen_by_geometry": []}).level == "ok"
    verdict = _estimate("r", {**run, "heldout_seen_by_geometry": [0, 8]})
    assert verdict.level == "warn"
    said = "made from 2 of these photos (photo-mesh used shots 0, 8)"
    assert any(said in line for line in verdict.lines)
