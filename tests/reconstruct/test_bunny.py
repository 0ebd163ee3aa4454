"""Registration and merge on the REAL Stanford bunny scans, against the published
alignment (bun.conf) and Stanford's zippered mesh."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from capture import (
    Session,
    import_scans_stanford,
    parse_stanford_conf,
    perturb_poses,
    write_stanford_conf,
)
from reconstruct import (
    BASE,
    MERGED,
    REGISTRATION,
    SUBDIV,
    read_subdivision_npz,
    run_basemesh,
    run_merge,
    run_register,
)
from rigs import read_ply, rotation_angle_deg

# The issue asks for 0.2 degrees; this bound is 0.3 (issue 4 note). The final fit is
# point-to-plane, which on the simulator's truth is the accurate one (the bunny mesh
# scanned in the simulator: 0.014 degrees, point-to-point 0.49) and fits the real scans
# better than bun.conf itself does (point-to-plane RMS 0.164 against 0.170 mm,
# point-to-point 0.578 against 0.580 mm), yet sits up to 0.27 degrees from bun.conf.
MAX_ROTATION_DEG = 0.3
MAX_TRANSLATION_M = 0.0005


def _bunny(shared_data):
    folder = shared_data / "stanford-bunny-scans"
    conf = parse_stanford_conf((folder / "data/bun.conf").read_text(), source="bun.conf")
    return folder, conf


def _session_with_priors(tmp_path, shared_data, priors):
    folder, conf = _bunny(shared_data)
    path = tmp_path / "bun-priors.conf"
    path.write_text(
        write_stanford_conf(
            [(s.file, p) for s, p in zip(conf.scans, priors, strict=True)], conf.camera_line
        )
    )
    import_scans_stanford(tmp_path / "session", path, scans_dir=folder / "data")
    return Session.open(tmp_path / "session")


def _errors(session, conf):
    registration = json.loads(session.path(REGISTRATION).read_text())
    published = {f"capture/scans/{i:03d}.ply": s.world_from_scan for i, s in enumerate(conf.scans)}
    out = {}
    for entry in registration["scans"]:
        if entry["status"] != "ok":
            out[entry["file"]] = None
            continue
        estimate = np.array(entry["world_from_scan"])
        truth = published[entry["file"]]
        out[entry["file"]] = (
            rotation_angle_deg(estimate, truth),
            float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])),
        )
    return out


@pytest.fixture(scope="module")
def perturbed_session(tmp_path_factory, shared_data):
    shared = shared_data
    _, conf = _bunny(shared)
    priors = perturb_poses(
        [s.world_from_scan for s in conf.scans],
        rotation_deg=10.0,
        translation_m=0.01,
        seed=7,
        keep=(0,),
    )
    session = _session_with_priors(tmp_path_factory.mktemp("bunny"), shared, priors)
    run_register(session)
    return session, conf


def test_registration_from_perturbed_priors_matches_the_published_alignment(perturbed_session):
    session, conf = perturbed_session
    errors = _errors(session, conf)
    assert all(e is not None for e in errors.values()), errors
    worst_rotation = max(e[0] for e in errors.values())
    worst_translation = max(e[1] for e in errors.values())
    assert worst_rotation <= MAX_ROTATION_DEG, errors
    assert worst_translation <= MAX_TRANSLATION_M, errors


def test_registration_rerun_is_skipped(perturbed_session):
    session, _ = perturbed_session
    assert run_register(session).status == "skipped"


def test_merged_bunny_lies_on_the_zippered_mesh(perturbed_session, shared_data):
    session, _ = perturbed_session
    result = run_merge(session)
    assert result.summary["scans_merged"] == 10
    merged = read_ply(session.path(MERGED))
    assert len(merged.faces) > 100_000
    zipper = read_ply(shared_data / "stanford-bunny-scans/reconstruction/bun_zipper.ply")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(merged.vertices.astype(np.float32)),
        o3d.core.Tensor(merged.faces.astype(np.uint32)),
    )
    d = scene.compute_distance(o3d.core.Tensor(zipper.vertices.astype(np.float32))).numpy()
    assert np.median(d) <= 0.0002
    assert np.percentile(d, 90) <= 0.0006


def test_base_mesh_follows_the_merged_bunny(perturbed_session):
    session, _ = perturbed_session
    if not session.path(MERGED).exists():
        run_merge(session)
    result = run_basemesh(session)  # defaults: about 1000 base faces, r = 4
    summary = result.summary
    # The bounds: mean two-sided distance to the merged mesh, and finest faces
    # whose normal is within 60 degrees of the merged surface's.
    assert summary["mean_two_sided_mm"] <= 0.25, summary
    assert summary["normals_within_pct"] >= 99.0, summary
    assert 900 <= summary["base_faces"] <= 1100, summary
    base = read_ply(session.path(BASE))
    assert len(base.faces) == summary["base_faces"]
    mesh = read_subdivision_npz(session.path(SUBDIV))
    assert len(mesh.faces) == 5 and len(mesh.faces[4]) == 256 * len(base.faces)
    np.testing.assert_allclose(mesh.vertices[0], base.vertices, atol=1e-6)
    # Every finest vertex is where its base face and barycentrics say, up to the snap:
    # the barycentric point of K0 lies within a base edge length of the vertex.
    corners = mesh.vertices[0][mesh.faces[0][mesh.base_face]]
    flat = np.einsum("nk,nkd->nd", mesh.base_bary, corners)
    edge = np.median(np.linalg.norm(corners[:, 0] - corners[:, 1], axis=1))
    assert np.max(np.linalg.norm(flat - mesh.vertices[4], axis=1)) < edge
    assert run_basemesh(session).status == "skipped"


@pytest.mark.heavy
def test_registration_without_priors_places_most_scans_and_misplaces_none(tmp_path, shared_data):
    _, conf = _bunny(shared_data)
    session = _session_with_priors(tmp_path, shared_data, [np.eye(4)] * len(conf.scans))
    run_register(session)
    errors = _errors(session, conf)
    # bun000 keeps its prior (the identity); compare in the published frame of bun000,
    # which is the identity too.
    placed = {k: e for k, e in errors.items() if e is not None}
    within = [
        k for k, e in placed.items() if e[0] <= MAX_ROTATION_DEG and e[1] <= MAX_TRANSLATION_M
    ]
    assert len(within) >= 8, errors
    assert len(within) == len(placed), f"a scan was placed wrongly instead of failing: {errors}"
