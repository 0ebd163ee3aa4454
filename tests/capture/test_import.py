"""Importing Stanford range scans and Middlebury photos into a session (capture/_import_*.py).

The real data is read in place from ``../shared/data`` (read-only); perturbed copies of the
calibration files are written to ``tmp_path`` and point back at the original scans and
images through ``scans_dir`` / ``images_dir``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from capture import (
    CaptureError,
    MiddleburyView,
    Session,
    StageOutput,
    _import_common,
    _import_middlebury,
    append_jsonl,
    import_photos_middlebury,
    import_scans_stanford,
    parse_middlebury_par,
    parse_stanford_conf,
    perturb_poses,
    read_jsonl,
    run_stage,
    write_middlebury_par,
    write_stanford_conf,
)
from capture._import_common import IMPORT_PHOTOS, IMPORT_SCANS
from capture._import_middlebury import turn_back
from rigs import encode_ply, invert_transform, read_ply, rotation_angle_deg, transform_points

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BUNNY = DATA / "stanford-bunny-scans" / "data"
TEMPLE = DATA / "middlebury-templeRing"
DINO = DATA / "middlebury-dinoSparseRing"
BUN_CONF = BUNNY / "bun.conf"
TEMPLE_PAR = TEMPLE / "templeR_par.txt"
DINO_PAR = DINO / "dinoSR_par.txt"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data {path} not present")
    return path


def _sha(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def _published_par(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """name -> (K, R, t) read straight from the text, independently of the parser."""
    out = {}
    for line in path.read_text().splitlines()[1:]:
        words = line.split()
        if words:
            v = np.array(words[1:], dtype=float)
            out[words[0]] = (v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:])
    return out


# ---------------------------------------------------------------------------------------------
# Stanford bun.conf
# ---------------------------------------------------------------------------------------------


def test_parse_bun_conf():
    conf = parse_stanford_conf(_need(BUN_CONF).read_text(), source=str(BUN_CONF))
    assert [s.file for s in conf.scans] == [
        "bun000.ply", "bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply",
        "top2.ply", "top3.ply", "bun315.ply", "chin.ply", "ear_back.ply",
    ]  # fmt: skip
    assert conf.camera_line.startswith("camera -0.0172 -0.0936 -0.734")
    np.testing.assert_array_equal(conf.scans[0].world_from_scan, np.eye(4))
    # Independently: world point = R(q)^T p + t with scipy's (x, y, z, w) quaternion.
    lines = BUN_CONF.read_text().splitlines()
    bmesh = [(n, line) for n, line in enumerate(lines, 1) if line.startswith("bmesh")]
    for scan, (number, line) in zip(conf.scans, bmesh, strict=True):
        v = np.array(line.split()[2:], dtype=float)
        np.testing.assert_allclose(
            scan.world_from_scan[:3, :3], Rotation.from_quat(v[3:]).as_matrix().T, atol=1e-12
        )
        np.testing.assert_array_equal(scan.world_from_scan[:3, 3], v[:3])
        assert scan.line == number
    assert not conf.scans[1].world_from_scan.flags.writeable


def test_stanford_convention_by_hand():
    # q = +90 degrees about z, (x, y, z, w). R(q) maps x to y, so R(q)^T maps x to -y.
    s = np.sqrt(0.5)
    conf = parse_stanford_conf(f"bmesh a.ply 1 2 3 0 0 {s} {s}\n", source="hand.conf")
    world = transform_points(conf.scans[0].world_from_scan, np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(world, [[1.0, 1.0, 3.0]], atol=1e-12)
    assert conf.camera_line is None


def test_stanford_writer_round_trip():
    text = _need(BUN_CONF).read_text()
    conf = parse_stanford_conf(text, source="bun.conf")
    again = parse_stanford_conf(write_stanford_conf(conf.scans, conf.camera_line), source="w")
    assert again.camera_line == conf.camera_line
    assert [s.file for s in again.scans] == [s.file for s in conf.scans]
    for a, b in zip(conf.scans, again.scans, strict=True):
        np.testing.assert_allclose(b.world_from_scan, a.world_from_scan, rtol=0, atol=1e-15)
    # Plain (file, pose) pairs work too; a non-rigid pose is refused.
    pairs = [(s.file, s.world_from_scan) for s in conf.scans]
    assert write_stanford_conf(pairs) == write_stanford_conf(conf.scans)
    with pytest.raises(ValueError, match="rigid"):
        write_stanford_conf([("x.ply", np.diag([2.0, 1, 1, 1]))])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("bmesh a.ply 0 0 0 0 0 0\n", ["line 1", "expects 8 fields", "found 7"]),
        ("camera 0 0 0 0 0 0 1\n\nbmesh a.ply 0 0 x 0 0 0 1\n", ["line 3", "'tz'", "'x'"]),
        ("bmesh a.ply 0 0 0 0 0 nan 1\n", ["line 1", "'qz'", "finite"]),
        ("bmesh a.ply 0 0 0 0 0 0 2\n", ["line 1", "unit quaternion", "norm 2"]),
        ("mesh a.ply 0 0 0 0 0 0 1\n", ["line 1", "'camera' or 'bmesh'", "'mesh'"]),
        (
            "bmesh a.ply 0 0 0 0 0 0 1\nbmesh a.ply 0 0 0 0 0 0 1\n",
            ["line 2", "listed twice", "line 1"],
        ),
        ("camera 0 0 0 0 0 0 1\ncamera 0 0 0 0 0 0 1\n", ["line 2", "at most one 'camera'"]),
        ("camera 0 0 0 0 0 0 1\n# nothing else\n", ["at least one 'bmesh'", "found none"]),
    ],
)
def test_stanford_conf_errors(text, expected):
    with pytest.raises(CaptureError) as info:
        parse_stanford_conf(text, source="some/dir/bun.conf")
    message = str(info.value)
    assert message.startswith("some/dir/bun.conf: ")
    for part in expected:
        assert part in message, message


# ---------------------------------------------------------------------------------------------
# Middlebury *_par.txt
# ---------------------------------------------------------------------------------------------


def test_parse_temple_par():
    views = parse_middlebury_par(_need(TEMPLE_PAR).read_text(), source=str(TEMPLE_PAR))
    assert len(views) == 47
    assert views[0].name == "templeR0001.png" and views[-1].name == "templeR0047.png"
    published = _published_par(TEMPLE_PAR)
    for view in views:
        k, r, t = published[view.name]
        np.testing.assert_array_equal(view.K, k)
        # x_cam = R X + t: the inverse of world_from_cam is [R | t].
        cam_from_world = np.linalg.inv(view.world_from_cam)
        np.testing.assert_allclose(cam_from_world[:3, :3], r, atol=1e-12)
        np.testing.assert_allclose(cam_from_world[:3, 3], t, atol=1e-12)
    k = views[0].K
    assert (k[0, 0], k[1, 1], k[0, 2], k[1, 2]) == (1520.4, 1525.9, 302.32, 246.87)
    intrinsics = views[0].intrinsics(640, 480)
    np.testing.assert_array_equal(intrinsics.matrix, k)


def test_parse_dino_par():
    views = parse_middlebury_par(_need(DINO_PAR).read_text(), source=str(DINO_PAR))
    assert len(views) == 16 and views[0].K[0, 0] == 3310.4


def test_middlebury_writer_round_trip():
    views = parse_middlebury_par(_need(TEMPLE_PAR).read_text(), source="p")
    again = parse_middlebury_par(write_middlebury_par(views), source="w")
    assert [v.name for v in again] == [v.name for v in views]
    for a, b in zip(views, again, strict=True):
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_allclose(b.world_from_cam, a.world_from_cam, rtol=0, atol=1e-15)


def _par_line(name="a.png", k=(1000, 0, 320, 0, 1000, 240, 0, 0, 1), r=None, t=(0, 0, 1)):
    r = np.eye(3).ravel() if r is None else np.asarray(r).ravel()
    return " ".join([name, *map(str, k), *map(str, r), *map(str, t)])


_BAD_R = ("1", "0", "0", "q", "1", "0", "0", "0", "1")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("", ["number of views", "empty file"]),
        ("two\n" + _par_line(), ["line 1", "positive integer", "'two'"]),
        ("2\n" + _par_line(), ["line 1", "count says 2 views", "found 1 view lines"]),
        ("1\n" + _par_line()[:-2], ["line 2", "expected 22 fields", "found 21"]),
        ("2\n" + _par_line() + "\n" + _par_line("b.png", r=_BAD_R), ["line 3", "'r21'", "'q'"]),
        ("1\n" + _par_line(r=np.eye(3) * 1.001), ["line 2", "a rotation", "<= 0.0001", "0.002"]),
        ("1\n" + _par_line(r=np.diag([1, 1, -1])), ["line 2", "det -1"]),
        ("1\n" + _par_line(k=(1000, 3, 320, 0, 1000, 240, 0, 0, 1)), ["line 2", "'k12' (skew)"]),
        ("1\n" + _par_line(k=(1000, 0, 320, 0, 1000, 240, 0, 0, 2)), ["line 2", "k33"]),
        ("2\n" + _par_line() + "\n" + _par_line(), ["line 3", "listed twice", "line 2"]),
    ],
)  # fmt: skip
def test_middlebury_par_errors(text, expected):
    with pytest.raises(CaptureError) as info:
        parse_middlebury_par(text, source="d/x_par.txt")
    message = str(info.value)
    assert message.startswith("d/x_par.txt: ")
    for part in expected:
        assert part in message, message


# ---------------------------------------------------------------------------------------------
# Perturbation helper
# ---------------------------------------------------------------------------------------------


def test_perturb_poses_exact_angle_and_distance():
    rng = np.random.default_rng(3)
    poses = []
    for _ in range(6):
        m = np.eye(4)
        m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        m[:3, 3] = rng.normal(size=3)
        poses.append(m)
    out = perturb_poses(poses, rotation_deg=10.0, translation_m=0.01, seed=7, keep=(0, 3))
    assert len(out) == 6
    for i, (a, b) in enumerate(zip(poses, out, strict=True)):
        if i in (0, 3):
            np.testing.assert_array_equal(a, b)
            continue
        assert rotation_angle_deg(a, b) == pytest.approx(10.0, abs=1e-6)
        assert np.linalg.norm(b[:3, 3] - a[:3, 3]) == pytest.approx(0.01, abs=1e-15)
        np.testing.assert_allclose(b[:3, :3] @ b[:3, :3].T, np.eye(3), atol=1e-12)
    again = perturb_poses(poses, rotation_deg=10.0, translation_m=0.01, seed=7, keep=(0, 3))
    for a, b in zip(out, again, strict=True):
        np.testing.assert_array_equal(a, b)
    other = perturb_poses(poses, rotation_deg=10.0, translation_m=0.01, seed=8, keep=(0, 3))
    assert not np.allclose(other[1], out[1])
    # Which indices are kept does not change the others' perturbations.
    none_kept = perturb_poses(poses, rotation_deg=10.0, translation_m=0.01, seed=7, keep=())
    np.testing.assert_array_equal(none_kept[1], out[1])


# ---------------------------------------------------------------------------------------------
# import-scans on the real bunny
# ---------------------------------------------------------------------------------------------


def _scan_vertices(path: Path) -> np.ndarray:
    """(n, 3) vertices of an imported scan, read directly: ``read_ply`` walks the binary
    range grid cell by cell (0.6 s a scan), and only the vertices are needed here."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii")
    assert "property float x\nproperty float y\nproperty float z\nelement range_grid" in header
    n = int(header.split("element vertex ")[1].split()[0])
    return np.frombuffer(raw, "<f4", 3 * n, end).reshape(n, 3).astype(np.float64)


def _world_points(session_root: Path) -> list[np.ndarray]:
    records, _ = read_jsonl(session_root / "capture" / "scans.jsonl")
    return [
        transform_points(
            np.array(r["world_from_scan_prior"]), _scan_vertices(session_root / r["file"])
        )
        for r in sorted(records, key=lambda r: r["index"])
    ]


def _median_nn_to_others(points: list[np.ndarray]) -> np.ndarray:
    """Per scan: median distance (m) from its points to the union of the other scans.

    Distances beyond 2 mm count as infinite: the medians are compared with 1 mm only, and a
    bounded query is fast even when the scans are far apart.
    """
    trees = [cKDTree(p) for p in points]
    medians = []
    for i, p in enumerate(points):
        query = p[::2]  # every other point: the median is the same to a few micrometres
        nearest = np.full(len(query), np.inf)
        for j, tree in enumerate(trees):
            if j != i:
                d, _ = tree.query(query, k=1, distance_upper_bound=0.002)
                nearest = np.minimum(nearest, d)
        medians.append(np.median(nearest))
    return np.array(medians)


@pytest.fixture(scope="module")
def bunny_session(tmp_path_factory) -> Path:
    _need(BUN_CONF)
    root = tmp_path_factory.mktemp("bunny") / "session"
    result = import_scans_stanford(root, BUN_CONF)
    assert result.status == "ran" and result.summary["num_scans"] == 10
    return root


def test_import_scans_records(bunny_session):
    records, torn = read_jsonl(bunny_session / "capture" / "scans.jsonl")
    assert torn == 0 and [r["index"] for r in records] == list(range(10))
    conf = parse_stanford_conf(BUN_CONF.read_text(), source=str(BUN_CONF))
    for record, scan in zip(records, conf.scans, strict=True):
        assert set(record) == {
            "index", "file", "sha256", "world_from_scan_prior", "grid", "num_points",
            "time_utc", "source", "sensor",
        }  # fmt: skip
        assert record["sensor"] == {"model": "orthographic", "direction_scan": [0.0, 0.0, 1.0]}
        assert record["file"] == f"capture/scans/{record['index']:03d}.ply"
        assert record["sha256"] == _sha(bunny_session / record["file"])
        # Resolved on both sides: ../shared may be a symlink (the import records the real path).
        assert Path(record["source"]).resolve() == (BUNNY / scan.file).resolve()
        np.testing.assert_array_equal(record["world_from_scan_prior"], scan.world_from_scan)
        assert record["grid"] == [400, 512]
    # Vertices unchanged in the scanner frame (float32), range grid and obj_info kept.
    for index in (0, 9):
        original = read_ply(BUNNY / conf.scans[index].file)
        imported = read_ply(bunny_session / records[index]["file"])
        np.testing.assert_array_equal(
            _scan_vertices(bunny_session / records[index]["file"]), imported.vertices
        )
        assert records[index]["num_points"] == len(original.vertices)
        assert bunny_session.joinpath(records[index]["file"]).read_bytes()[:40].count(b"binary")
        np.testing.assert_allclose(imported.vertices, original.vertices, rtol=0, atol=1e-8)
        np.testing.assert_array_equal(imported.grid_index, original.grid_index)
        assert imported.grid_shape == original.grid_shape == (400, 512)
        assert imported.obj_info["echo_lgincr"] == original.obj_info["echo_lgincr"]
    assert records[0]["num_points"] == 40256
    info = json.loads((bunny_session / IMPORT_SCANS).read_text())
    assert info["index_of"]["bun000.ply"] == 0 and info["index_of"]["ear_back.ply"] == 9
    assert info["camera"] == conf.camera_line and info["sha256"] == _sha(BUN_CONF)
    stage = Session.open(bunny_session).stage_record("import-scans")
    assert stage["status"] == "ok" and stage["config"]["conf_sha256"] == _sha(BUN_CONF)


def test_imported_scans_overlap_and_perturbed_do_not(bunny_session, tmp_path):
    medians = _median_nn_to_others(_world_points(bunny_session))
    assert np.all(medians < 1e-3), medians  # docs/capture.md: 0.23 to 0.29 mm
    # The same check on a copy of bun.conf with all but bun000 moved must fail.
    conf = parse_stanford_conf(BUN_CONF.read_text(), source=str(BUN_CONF))
    moved = perturb_poses(
        [s.world_from_scan for s in conf.scans],
        rotation_deg=10.0,
        translation_m=0.01,
        seed=1,
        keep=(0,),
    )
    perturbed = tmp_path / "bun-perturbed.conf"
    perturbed.write_text(
        write_stanford_conf(
            [(s.file, m) for s, m in zip(conf.scans, moved, strict=True)], conf.camera_line
        )
    )
    root = tmp_path / "perturbed-session"
    import_scans_stanford(root, perturbed, scans_dir=BUNNY)
    records, _ = read_jsonl(root / "capture" / "scans.jsonl")
    for record, m in zip(records, moved, strict=True):
        np.testing.assert_allclose(record["world_from_scan_prior"], m, rtol=0, atol=1e-15)
    bad = _median_nn_to_others(_world_points(root))
    assert np.all(bad[1:] > 1e-3), bad


def test_import_scans_rerun_is_skipped_and_other_conf_refused(bunny_session, tmp_path):
    jsonl = bunny_session / "capture" / "scans.jsonl"
    before = jsonl.read_bytes()
    again = import_scans_stanford(bunny_session, BUN_CONF)
    assert again.status == "skipped" and "up to date" in again.reason
    other = tmp_path / "other.conf"
    other.write_text(BUN_CONF.read_text().replace("bun000.ply 0 0 0", "bun000.ply 0 0 0.001"))
    with pytest.raises(CaptureError, match="do not match this import") as info:
        import_scans_stanford(bunny_session, other, scans_dir=BUNNY)
    assert "--force" in str(info.value) and "conf_sha256" in str(info.value)
    assert jsonl.read_bytes() == before


# ---------------------------------------------------------------------------------------------
# import-scans behaviour on small synthetic scans
# ---------------------------------------------------------------------------------------------


def _synthetic_scans(folder: Path, n: int = 3, seed: int = 0, *, shift: float = 0.0) -> Path:
    """A conf and n small binary range-grid PLYs in `folder`; returns the conf path."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i in range(n):
        index = np.arange(20)
        index[rng.choice(20, 5, replace=False)] = -1
        index[index >= 0] = np.arange(np.count_nonzero(index >= 0))
        vertices = rng.normal(scale=0.05, size=(int(np.count_nonzero(index >= 0)), 3))
        (folder / f"s{i}.ply").write_bytes(
            encode_ply(vertices, grid_index=index, grid_shape=(4, 5))
        )
        pose = np.eye(4)
        pose[:3, 3] = [0.01 * i + shift, 0.0, 0.0]
        entries.append((f"s{i}.ply", pose))
    conf = folder / "synthetic.conf"
    conf.write_text(write_stanford_conf(entries, "camera 0 0 1 0 0 0 1"))
    return conf


def test_import_scans_refuses_captured_scans(tmp_path):
    conf = _synthetic_scans(tmp_path / "data")
    root = tmp_path / "session"
    session = Session.open(root, create=True)

    def fake_capture() -> StageOutput:
        path = session.path("capture/scans.jsonl")
        append_jsonl(path, {"index": 0, "file": "capture/scans/000.ply", "sha256": "x"})
        return StageOutput(outputs=["capture/scans.jsonl"])

    run_stage(session, "capture", {}, [], fake_capture)
    for force in (False, True):
        with pytest.raises(CaptureError, match="holds captured scans") as info:
            import_scans_stanford(root, conf, force=force)
        assert "never replace captured data" in str(info.value)
    assert not (root / "capture" / "scans").exists()


def test_import_scans_force_supersedes_an_earlier_import(tmp_path):
    root = tmp_path / "session"
    first = _synthetic_scans(tmp_path / "a")
    second = _synthetic_scans(tmp_path / "b", seed=1)
    assert import_scans_stanford(root, first).status == "ran"
    old = (root / "capture" / "scans" / "000.ply").read_bytes()
    with pytest.raises(CaptureError, match="do not match"):
        import_scans_stanford(root, second)
    result = import_scans_stanford(root, second, force=True)
    assert result.status == "ran" and result.summary["superseded"].startswith("superseded/")
    kept = root / result.summary["superseded"] / "capture"
    assert (kept / "scans" / "000.ply").read_bytes() == old
    assert (kept / "scans.jsonl").is_file() and (kept / "import-scans.json").is_file()
    records, _ = read_jsonl(root / "capture" / "scans.jsonl")
    assert [r["source"] for r in records] == [str(tmp_path / "b" / f"s{i}.ply") for i in range(3)]
    assert import_scans_stanford(root, second).status == "skipped"


def test_import_scans_resumes_after_an_interruption(tmp_path, monkeypatch):
    conf = _synthetic_scans(tmp_path / "data")
    root = tmp_path / "session"
    real_append = _import_common.append_jsonl
    calls = []

    def crash_on_second(path, obj):
        calls.append(obj["index"])
        if len(calls) == 2:  # the second scan's file is written, its record is not
            raise KeyboardInterrupt
        real_append(path, obj)

    monkeypatch.setattr(_import_common, "append_jsonl", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        import_scans_stanford(root, conf)
    monkeypatch.setattr(_import_common, "append_jsonl", real_append)
    assert Session.open(root).stage_record("import-scans")["status"] == "interrupted"
    assert (root / "capture" / "scans" / "001.ply").is_file()  # unrecorded debris
    # An unfinished import of other data is not mixed with this one.
    other = _synthetic_scans(tmp_path / "other", shift=1.0)
    with pytest.raises(CaptureError, match="unfinished import does not match"):
        import_scans_stanford(root, other)
    result = import_scans_stanford(root, conf)
    assert result.status == "ran" and result.summary["resumed"] == 1
    records, _ = read_jsonl(root / "capture" / "scans.jsonl")
    assert [r["index"] for r in records] == [0, 1, 2]
    for r in records:
        assert _sha(root / r["file"]) == r["sha256"]


def test_import_scans_leaves_unclaimed_files_alone(tmp_path):
    conf = _synthetic_scans(tmp_path / "data")
    root = tmp_path / "session"
    Session.open(root, create=True)
    stray = root / "capture" / "scans" / "000.ply"
    stray.parent.mkdir(parents=True)
    stray.write_bytes(b"copied here by hand")
    with pytest.raises(CaptureError, match="holds files no record describes"):
        import_scans_stanford(root, conf)
    assert stray.read_bytes() == b"copied here by hand"
    result = import_scans_stanford(root, conf, force=True)
    moved = root / result.summary["superseded"] / "capture" / "scans" / "000.ply"
    assert moved.read_bytes() == b"copied here by hand"


def test_import_scans_names_a_missing_or_gridless_scan(tmp_path):
    conf = _synthetic_scans(tmp_path / "data")
    (tmp_path / "data" / "s1.ply").unlink()
    with pytest.raises(CaptureError) as info:
        import_scans_stanford(tmp_path / "session", conf)
    message = str(info.value)
    assert str(conf) in message and "line 3" in message and "s1.ply" in message
    (tmp_path / "data" / "s1.ply").write_bytes(encode_ply(np.zeros((4, 3))))
    with pytest.raises(CaptureError, match="line 3: .*expected a range grid"):
        import_scans_stanford(tmp_path / "session2", conf)


# ---------------------------------------------------------------------------------------------
# import-photos on the real Middlebury rings
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def temple_session(tmp_path_factory) -> Path:
    _need(TEMPLE_PAR)
    root = tmp_path_factory.mktemp("temple") / "session"
    result = import_photos_middlebury(root, TEMPLE_PAR)
    assert result.status == "ran" and result.summary["num_photos"] == 47
    return root


def _shots(root: Path) -> list[dict]:
    records, torn = read_jsonl(root / "capture" / "shots.jsonl")
    assert torn == 0
    return records


def test_turn_helpers_agree_pixel_for_pixel():
    rng = np.random.default_rng(0)
    calibrated = rng.integers(0, 256, size=(6, 9), dtype=np.uint8)  # H x W = 6 x 9
    for turns in range(4):
        stored = calibrated
        for _ in range(turns):
            stored = cv2.rotate(stored, cv2.ROTATE_90_CLOCKWISE)
        np.testing.assert_array_equal(turn_back(stored, turns), calibrated)
        h, w = stored.shape
        ys, xs = np.mgrid[0:h, 0:w]
        pixels = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
        uv = _import_middlebury._calibrated_pixels(pixels, turns, w, h).astype(int)
        np.testing.assert_array_equal(calibrated[uv[:, 1], uv[:, 0]], stored.ravel())


def test_import_temple_records(temple_session):
    shots = _shots(temple_session)
    assert [s["index"] for s in shots] == list(range(47))
    published = _published_par(TEMPLE_PAR)
    # The stored files are portrait, turned a quarter turn from their 640 x 480 calibration:
    # clockwise at latitude +82 degrees, counter-clockwise at -82 (templeR_ang.txt).
    angles = (TEMPLE / "templeR_ang.txt").read_text().splitlines()
    latitude = {w[2]: float(w[0]) for w in map(str.split, angles) if w}
    for shot in shots:
        name = shot["source_name"]
        original = TEMPLE / name
        assert shot["image"] == f"capture/images/{shot['index']:04d}.png"
        assert shot["source_sha256"] == _sha(original)
        assert shot["sha256"] == _sha(temple_session / shot["image"])
        assert shot["source_turns_cw"] == (1 if latitude[name] > 0 else 3)
        stored = cv2.imread(str(original), cv2.IMREAD_UNCHANGED)
        session_image = cv2.imread(str(temple_session / shot["image"]), cv2.IMREAD_UNCHANGED)
        assert stored.shape == (640, 480, 3) and session_image.shape == (480, 640, 3)
        np.testing.assert_array_equal(session_image, turn_back(stored, shot["source_turns_cw"]))
        k, r, t = published[name]
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3], cam_from_world[:3, 3] = r, t
        np.testing.assert_allclose(
            shot["rig_from_cam_prior"], np.linalg.inv(cam_from_world), rtol=0, atol=1e-12
        )  # the published world_from_cam (templeRing's R is orthonormal to 7e-16)
        assert shot["axes_deg"] is None and shot["camera"] == {}
        intr = shot["intrinsics"]
        assert (intr["fx"], intr["fy"], intr["cx"], intr["cy"]) == (
            k[0, 0], k[1, 1], k[0, 2], k[1, 2],
        )  # fmt: skip
    calib = json.loads((temple_session / "capture" / "calib" / "intrinsics.json").read_text())
    assert Path(calib["source"]).resolve() == TEMPLE_PAR.resolve()
    assert calib["intrinsics"] == {
        "width": 640, "height": 480, "fx": 1520.4, "fy": 1525.9, "cx": 302.32, "cy": 246.87,
        "dist": [0.0] * 5,
    }  # fmt: skip
    info = json.loads((temple_session / IMPORT_PHOTOS).read_text())
    assert info["index_of"]["templeR0047.png"] == 46 and info["image_turns_method"] == "auto"
    assert all(e["conclusive"] for e in info["image_turns_evidence"].values())


def _closest_to_axes(poses: list[np.ndarray]) -> np.ndarray:
    """The point nearest (least squares) to every camera's optical axis, world frame."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for pose in poses:
        centre, axis = pose[:3, 3], pose[:3, 2]
        p = np.eye(3) - np.outer(axis, axis)
        a += p
        b += p @ centre
    return np.linalg.solve(a, b)


def test_temple_centre_projects_inside_every_image(temple_session):
    shots = _shots(temple_session)
    poses = [np.array(s["rig_from_cam_prior"]) for s in shots]
    centre = _closest_to_axes(poses)
    # The published bounding box of the temple (README.txt), padded by 1 cm.
    lo, hi = np.array([-0.023121, -0.038009, -0.091940]), np.array([0.078626, 0.121636, -0.017395])
    assert np.all(centre > lo - 0.01) and np.all(centre < hi + 0.01), centre
    for shot, pose in zip(shots, poses, strict=True):
        height, width = cv2.imread(str(temple_session / shot["image"])).shape[:2]
        p = transform_points(invert_transform(pose), centre[None])[0]
        assert p[2] > 0.4  # in front, about 0.57 m away
        intr = shot["intrinsics"]
        u = intr["fx"] * p[0] / p[2] + intr["cx"]
        v = intr["fy"] * p[1] / p[2] + intr["cy"]
        assert 0 <= u <= width - 1 and 0 <= v <= height - 1, (shot["index"], u, v)


def _epipolar_median_px(img_a, img_b, k_a, k_b, world_from_a, world_from_b) -> float:
    sift = cv2.SIFT_create(1500)
    ka, da = sift.detectAndCompute(cv2.cvtColor(img_a, cv2.COLOR_BGR2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(img_b, cv2.COLOR_BGR2GRAY), None)
    good = [p for p, q in cv2.BFMatcher().knnMatch(da, db, k=2) if p.distance < 0.7 * q.distance]
    assert len(good) > 50
    pa = np.array([ka[m.queryIdx].pt for m in good])
    pb = np.array([kb[m.trainIdx].pt for m in good])
    b_from_a = invert_transform(world_from_b) @ world_from_a
    r, t = b_from_a[:3, :3], b_from_a[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    f = np.linalg.inv(k_b).T @ tx @ r @ np.linalg.inv(k_a)
    lines = np.c_[pa, np.ones(len(pa))] @ f.T
    d = np.abs(np.sum(np.c_[pb, np.ones(len(pb))] * lines, 1)) / np.linalg.norm(
        lines[:, :2], axis=1
    )
    return float(np.median(d))


def test_temple_images_fit_their_calibration(temple_session):
    """Matches between neighbouring session images lie on the predicted epipolar lines; the
    unturned source files under the same calibration do not (this test can fail)."""
    shots = _shots(temple_session)
    views = {v.name: v for v in parse_middlebury_par(TEMPLE_PAR.read_text(), source="p")}
    for i, j in [(7, 8), (20, 21), (34, 35), (44, 45)]:  # 7.7 degrees apart on the ring
        a, b = shots[i], shots[j]
        ka = views[a["source_name"]].K
        kb = views[b["source_name"]].K
        pa, pb = np.array(a["rig_from_cam_prior"]), np.array(b["rig_from_cam_prior"])
        imported = _epipolar_median_px(
            cv2.imread(str(temple_session / a["image"])),
            cv2.imread(str(temple_session / b["image"])),
            ka, kb, pa, pb,
        )  # fmt: skip
        raw = _epipolar_median_px(
            cv2.imread(str(TEMPLE / a["source_name"])),
            cv2.imread(str(TEMPLE / b["source_name"])),
            ka, kb, pa, pb,
        )  # fmt: skip
        assert imported < 0.5, (i, j, imported)
        assert raw > 2.0, (i, j, raw)


def test_import_dino_is_a_byte_copy(tmp_path):
    root = tmp_path / "session"
    result = import_photos_middlebury(root, _need(DINO_PAR))
    assert result.status == "ran"
    published = _published_par(DINO_PAR)
    for shot in _shots(root):
        assert shot["source_turns_cw"] == 0
        assert shot["sha256"] == shot["source_sha256"] == _sha(DINO / shot["source_name"])
        assert (root / shot["image"]).read_bytes() == (DINO / shot["source_name"]).read_bytes()
        # The dino's R is orthonormal to 1.4e-6 only: world_from_cam is [R^T, -R^T t], so the
        # rigid inverse gives back the published [R | t].
        _, r, t = published[shot["source_name"]]
        np.testing.assert_allclose(
            invert_transform(np.array(shot["rig_from_cam_prior"]))[:3],
            np.c_[r, t],
            rtol=0,
            atol=1e-12,
        )


def test_import_photos_rerun_skipped_and_other_photos_refused(temple_session):
    jsonl = temple_session / "capture" / "shots.jsonl"
    before = jsonl.read_bytes()
    again = import_photos_middlebury(temple_session, TEMPLE_PAR)
    assert again.status == "skipped" and "up to date" in again.reason
    with pytest.raises(CaptureError, match="holds imported photos that do not match") as info:
        import_photos_middlebury(temple_session, _need(DINO_PAR))
    assert "par_sha256" in str(info.value) and "--force" in str(info.value)
    assert jsonl.read_bytes() == before


def test_import_photos_refuses_captured_photos(tmp_path):
    root = tmp_path / "session"
    session = Session.open(root, create=True)
    record = {"index": 0, "image": "capture/images/0000.png", "sha256": "x", "axes_deg": {}}
    append_jsonl(session.path("capture/shots.jsonl"), record)
    for force in (False, True):
        with pytest.raises(CaptureError, match="holds captured photos") as info:
            import_photos_middlebury(root, _need(DINO_PAR), force=force)
        assert "without 'source_name'" in str(info.value)


def test_perturbed_par_with_images_dir(temple_session, tmp_path):
    views = parse_middlebury_par(TEMPLE_PAR.read_text(), source=str(TEMPLE_PAR))
    moved = perturb_poses(
        [v.world_from_cam for v in views], rotation_deg=2.0, translation_m=0.005, seed=4
    )
    par = tmp_path / "templeR_par.txt"
    par.write_text(
        write_middlebury_par(
            [MiddleburyView(v.name, v.K, m) for v, m in zip(views, moved, strict=True)]
        )
    )
    # The images are not next to the copy: the error names the image, the line, the option.
    with pytest.raises(CaptureError) as info:
        import_photos_middlebury(tmp_path / "s0", par)
    message = str(info.value)
    assert str(par) in message and "line 2" in message and "templeR0001.png" in message
    assert "--images" in message
    # A perturbed calibration cannot judge the orientation: the turns are given.
    turns = json.loads((temple_session / IMPORT_PHOTOS).read_text())["image_turns"]
    root = tmp_path / "s1"
    import_photos_middlebury(root, par, images_dir=TEMPLE, image_turns=turns)
    for shot, reference, m in zip(_shots(root), _shots(temple_session), moved, strict=True):
        assert shot["sha256"] == reference["sha256"]
        np.testing.assert_allclose(shot["rig_from_cam_prior"], m, rtol=0, atol=1e-15)


def test_auto_turns_refuse_a_perturbed_calibration(tmp_path):
    views = parse_middlebury_par(_need(DINO_PAR).read_text(), source=str(DINO_PAR))
    moved = perturb_poses(
        [v.world_from_cam for v in views], rotation_deg=5.0, translation_m=0.01, seed=2
    )
    par = tmp_path / "dinoSR_par.txt"
    par.write_text(
        write_middlebury_par(
            [MiddleburyView(v.name, v.K, m) for v, m in zip(views, moved, strict=True)]
        )
    )
    with pytest.raises(CaptureError, match="image orientation: .*give the turns explicitly"):
        import_photos_middlebury(tmp_path / "s", par, images_dir=DINO)
    result = import_photos_middlebury(tmp_path / "s", par, images_dir=DINO, image_turns=0)
    assert result.status == "ran"


@pytest.mark.parametrize(
    ("turns", "expected"),
    [("sideways", "expected 'auto'"), (4, "integers in 0..3"), ({"x.png": 1}, "one entry")],
)
def test_image_turns_spec_errors(turns, expected, tmp_path):
    with pytest.raises(CaptureError, match=expected):
        import_photos_middlebury(tmp_path / "s", _need(DINO_PAR), image_turns=turns)
    assert not (tmp_path / "s").exists()  # refused before the session is created
