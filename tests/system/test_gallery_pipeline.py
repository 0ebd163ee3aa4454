"""The whole chain on two gallery objects that are not blobs (``tests/gallery.py``): the
Stanford bunny's shape (thin ears, folds under the chin, a base no scanner sees) and a
deep cup (its inside seen from few views), each stage on the one before's output, at a
small size (30 photos at 320 x 240, the ten range scans at full size), against the
simulator's truth in physical units.

What is asserted is what broke before on such shapes: the base mesh of the bunny folded
at its ears and chin (the merge's hole patches folded; decimation folded K0 over a
handle in a fill) and its flip repair took one pass per vertex.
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
from tests.gallery import BUNNY_MESH, gallery_rig

SMALL = {"width": "320", "height": "240", "fx": "700.0", "fy": "700.0", "cx": "159.5",
         "cy": "119.5", "num_shots": "30"}  # fmt: skip
# The cup's marble body gives features the same fit at any turn about its axis; only the
# handle pins it, and at 320 x 240 too few features and outline pixels land on it (19 of
# 30 photos placed, all 0.58 degrees off). At 480 x 360 the coarse placement chose the
# handle's mirror image (179.5 degrees off) until the outlines ruled it out.
SIZES = {"cup": {"width": "480", "height": "360", "fx": "1050.0", "fy": "1050.0",
                 "cx": "239.5", "cy": "179.5"}}  # fmt: skip
# Photos placed (fraction) and their median rotation (degrees) and centre (mm) errors.
# The cup at 30 photos: the side views 36 degrees apart share few features on its smooth
# glaze (18 of 30 placed; 116 of 120 at the gantry's default 120), and its turn about the
# axis is held by the handle alone (0.29 degrees, 2.3 mm at 0.4 m).
CAMERA_BOUNDS = {"bunny": (0.75, 0.3, 1.5), "cup": (0.55, 0.4, 3.0)}
ESTIMATE = {"method": "pfa", "base_faces": 400, "levels": 3, "spacing_px": 2.0}


@pytest.fixture(scope="module", params=["bunny", "cup"])
def chain(request, tmp_path_factory):
    name = request.param
    if name == "bunny" and not BUNNY_MESH.is_file():
        pytest.skip(f"{BUNNY_MESH} not present")
    folder = tmp_path_factory.mktemp(f"gallery-{name}")
    rig = gallery_rig(folder / "rigs", name, **{**SMALL, **SIZES.get(name, {})})
    run_capture(folder / "session", load_rig(rig), CaptureConfig(scans=True))
    session = Session.open(folder / "session")
    summaries = {
        "register": run_register(session).summary,
        "merge": run_merge(session).summary,
        "basemesh": run_basemesh(
            session, BasemeshConfig(base_faces=ESTIMATE["base_faces"], levels=ESTIMATE["levels"])
        ).summary,
        "cameras": run_cameras(session).summary,
    }
    return name, session, summaries


def test_scans_register_and_merge_onto_the_true_surface(chain):
    from tests.bench.bench_gallery import _merge_errors, _register_errors

    name, session, summaries = chain
    register = _register_errors(session)
    # The cup's top view, the only one that sees its inside floor, joins only after the
    # joint fit (before it, the side views had slid 1 to 13 degrees about the cup).
    assert register["scans_placed"] == "10/10", register
    assert register["max_rotation_deg"] <= 0.15 and register["max_shift_mm"] <= 0.25, register
    merge = _merge_errors(session, summaries["merge"])
    # Half a voxel (0.3 mm) is the bound; measured 0.02 mm on both.
    assert merge["seen_median_mm"] <= 0.05 and merge["seen_p90_mm"] <= 0.15, merge
    # The cup's inside floor and the bunny's base and chin are filled, not left open.
    assert 2 < merge["filled_area_pct"] < 40, merge


def test_the_base_mesh_follows_the_merged_surface_without_a_fold(chain):
    name, session, summaries = chain
    basemesh = summaries["basemesh"]
    assert basemesh["normals_within_pct"] >= 99.5, basemesh
    # At this small size (K0 of 400 faces, r = 3) a bunny ear tip kept 3 of 25,600 finest
    # faces turned against the merged surface under them; at the defaults none (the
    # gallery benchmark).
    assert basemesh["flipped_faces"] <= 0.0005 * basemesh["finest_faces"], basemesh
    # Within a tenth of a millimetre of the merged surface on average, both ways.
    assert basemesh["mean_two_sided_mm"] <= 0.1, basemesh


def test_the_light_field_on_the_objects_own_geometry_is_near_the_true_geometrys(chain):
    from tests.bench.bench_gallery import _camera_errors

    name, session, summaries = chain
    cameras = _camera_errors(session)
    registered, shots = map(int, cameras["registered"].split("/"))
    placed, degrees, mm = CAMERA_BOUNDS[name]
    assert registered >= placed * shots, cameras
    assert cameras["median_deg"] <= degrees and cameras["median_mm"] <= mm, cameras
    solved = json.loads(session.path("reconstruct/cameras.json").read_text())
    ok = [s["index"] for s in solved["shots"] if s["status"] == "ok"]
    held = ok[1::7]
    reports = {}
    for geometry in ("ground-truth", "reconstruct"):
        result = run_estimate(
            session, EstimateConfig(geometry=geometry, heldout_shots=held, **ESTIMATE)
        )
        reports[geometry] = json.loads(session.path(result.outputs[-1]).read_text())
    true, ours = reports["ground-truth"], reports["reconstruct"]
    assert np.isfinite(ours["psnr_heldout_db"]) and ours["points"]["fitted"] > 0
    assert ours["psnr_heldout_db"] > true["psnr_heldout_db"] - 2.0, (ours, true)
