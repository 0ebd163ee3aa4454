"""The whole pipeline on a small simulated gantry, each stage on the one before's output:
capture (30 photos at 320 x 240 and ten range scans), register, merge, base mesh, the
photos' poses, and a PFA estimate on that geometry, against the same estimate on the
simulator's true mesh and cameras.

Measured (75 s): 25 of 30 photos registered, 0.10 degrees and 0.87 mm
from the true poses in the merged mesh's frame; held out shots 1, 10, 17 and 26: 25.41
dB on the reconstructed geometry against 26.61 on the true one (1.2 dB; with shots 1,
10, 18 and 26 held out 0.86 dB). The bound, 2 dB, catches a broken stage, not a small
loss: an independent error of 0.2 degrees per photo costs 4.5 dB on the full-size
gantry (bench_pipeline).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture import CaptureConfig, Session, run_capture
from estimate import EstimateConfig, run_estimate
from reconstruct import (
    BasemeshConfig,
    run_basemesh,
    run_cameras,
    run_merge,
    run_register,
)
from rigs import load_rig
from tests.conftest import write_rig

SIZE = {"width": "320", "height": "240", "fx": "700.0", "fy": "700.0", "cx": "159.5",
        "cy": "119.5", "object_triangles": "4000", "num_shots": "30"}  # fmt: skip
ESTIMATE = {"method": "pfa", "base_faces": 200, "levels": 3, "spacing_px": 2.0}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sim-pipeline")
    rig = write_rig(folder / "rigs", "sim.toml", **SIZE)
    run_capture(folder / "session", load_rig(rig), CaptureConfig(scans=True))
    opened = Session.open(folder / "session")
    run_register(opened)
    run_merge(opened)
    run_basemesh(
        opened, BasemeshConfig(base_faces=ESTIMATE["base_faces"], levels=ESTIMATE["levels"])
    )
    run_cameras(opened)
    return opened


@pytest.mark.heavy
def test_the_light_field_on_the_sessions_own_geometry_is_near_the_true_geometrys(session):
    solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    ok = [s["index"] for s in solved["shots"] if s["status"] == "ok"]
    shots = len(solved["shots"])
    assert len(ok) >= 0.75 * shots, f"registered {len(ok)} of {shots}"
    # The same held-out photos for both (every seventh registered one): which photos
    # are held out moves the PSNR by more than the geometry does.
    held = ok[1::7]
    reports = {}
    for geometry in ("ground-truth", "reconstruct"):
        result = run_estimate(
            session, EstimateConfig(geometry=geometry, heldout_shots=held, **ESTIMATE)
        )
        reports[geometry] = json.loads(session.path(result.outputs[-1]).read_text())
    true, ours = reports["ground-truth"], reports["reconstruct"]
    assert true["num_photos_used"] == ours["num_photos_used"] + (shots - len(ok))
    assert np.isfinite(ours["psnr_heldout_db"]) and ours["points"]["fitted"] > 0
    # The loss is the merged mesh and the small photos' poses (0.1 degrees here; the
    # full-size gantry loses 0.16 dB, bench_pipeline).
    assert ours["psnr_heldout_db"] > true["psnr_heldout_db"] - 2.0, (ours, true)
    assert ours["psnr_truth_db"] > true["psnr_truth_db"] - 2.0
