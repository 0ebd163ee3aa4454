"""``photograph.slf`` (``estimate._photograph``): the colour comes back to the bit, the
geometry within its rounding step, the grid normals recomputed near the stored ones, the
renderer reads it, and a damaged file is named with what is wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimate import EstimateError, LumisphereBasis, SurfaceLightField, read_slf_npz
from estimate._photograph import (
    DEFAULT_STEP_M,
    PHOTOGRAPH,
    encode_photograph,
    photograph_section_bytes,
    read_photograph,
)
from rigs import linear_to_srgb


@pytest.fixture(scope="module")
def stored(small_pfa_estimate):
    session, run = small_pfa_estimate
    folder = session.path(f"estimate/{run}")
    npz_field, npz_geometry = read_slf_npz(folder / "slf.npz")
    field, geometry = read_photograph(folder / PHOTOGRAPH)
    report = json.loads((folder / "report.json").read_text())
    return folder, (npz_field, npz_geometry), (field, geometry), report


def test_the_colour_and_the_connectivity_come_back_to_the_bit(stored):
    _, (npz_field, npz_geometry), (field, geometry), _ = stored
    assert field.method == npz_field.method and field.subdivision == npz_field.subdivision
    np.testing.assert_array_equal(field.medians_srgb, npz_field.medians_srgb)
    np.testing.assert_array_equal(field.diffuse, npz_field.diffuse)
    assert set(field.arrays) == set(npz_field.arrays)
    for name, array in npz_field.arrays.items():
        np.testing.assert_array_equal(field.arrays[name], array)
    for level in range(1, int(npz_geometry["levels"]) + 1):
        key = f"parents_{level}"
        np.testing.assert_array_equal(geometry[key], npz_geometry[key])


def test_the_vertices_come_back_within_the_rounding_step(stored):
    _, (_, npz_geometry), (_, geometry), _ = stored
    np.testing.assert_array_equal(geometry["base_vertices"], npz_geometry["base_vertices"])
    for level in range(1, int(npz_geometry["levels"]) + 1):
        error = np.linalg.norm(
            geometry[f"vertices_{level}"].astype(float) - npz_geometry[f"vertices_{level}"], axis=1
        )
        # Each of the three components within half a step (plus float32's rounding).
        assert error.max() <= 0.87 * DEFAULT_STEP_M + 1e-7, (level, error.max())
        assert error.mean() > 0  # they are rounded, not stored


def test_recomputed_normals_give_the_stored_fields_radiance(stored):
    _, (npz_field, _), (field, _), _ = stored
    angle = np.degrees(np.arccos(np.clip(np.sum(field.normals * npz_field.normals, 1), -1, 1)))
    assert np.median(angle) < 0.5, np.percentile(angle, [50, 99])
    basis = LumisphereBasis.build(field.subdivision)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, field.num_points, 50_000)
    view = rng.normal(size=(len(idx), 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    view *= np.sign(np.sum(view * npz_field.normals[idx], 1))[:, None]
    a = linear_to_srgb(np.clip(npz_field.evaluate(basis, idx, view), 0, 1))
    b = linear_to_srgb(np.clip(field.evaluate(basis, idx, view), 0, 1))
    psnr = 10 * np.log10(1.0 / np.mean((a - b) ** 2))
    assert psnr > 45.0, psnr  # measured 59 dB on the gantry's blob


def test_the_report_gives_the_files_bytes(stored):
    folder, _, _, report = stored
    data = (folder / PHOTOGRAPH).read_bytes()
    assert report["file"] == PHOTOGRAPH and report["bytes_file"] == len(data)
    parts = photograph_section_bytes(data)
    assert report["bytes_geometry"] == parts["geometry"]
    assert report["bytes_color"] == parts["color"]
    assert parts["geometry"] + parts["color"] == len(data)
    # 22 photos used of 160 x 120 (two held out), 8-bit RGB.
    photos = report["num_photos_used"] * 160 * 120 * 3
    assert report["ratio_to_photos"] == pytest.approx(photos / len(data), abs=0.05)
    assert (folder / PHOTOGRAPH).stat().st_size < (folder / "slf.npz").stat().st_size / 4


@pytest.mark.parametrize("method", ["fair", "fq", "hybrid"])
def test_every_methods_arrays_come_back_to_the_bit(stored, method):
    _, (npz_field, npz_geometry), _, _ = stored
    n, active = npz_field.num_points, ~npz_field.diffuse
    a = int(active.sum())
    rng = np.random.default_rng(1)
    v = len(LumisphereBasis.build(npz_field.subdivision).directions)
    coefficients = rng.dirichlet(np.ones(3), a)
    arrays = {
        "fair": {"values": rng.normal(0, 0.1, (a, v, 3)).astype(np.float16)},
        "fq": {"codewords": rng.normal(0, 0.1, (40, v, 3)).astype(np.float16),
               "indices": rng.integers(0, 40, a).astype(np.uint16)},
        "hybrid": {"prototypes": rng.normal(0, 0.1, (5, 3, v, 3)).astype(np.float16),
                   "assignments": rng.integers(0, 5, a).astype(np.uint16),
                   "coefficients": np.round(coefficients * 255).astype(np.uint8)},
    }[method]  # fmt: skip
    field = SurfaceLightField(method, npz_field.subdivision, npz_field.normals,
                              npz_field.medians_srgb, npz_field.diffuse, arrays)  # fmt: skip
    assert n == field.num_points
    data = encode_photograph(field, npz_geometry)
    path = stored[0].parent / f"{method}.slf"
    path.write_bytes(data)
    back, _ = read_photograph(path)
    assert back.method == method
    for name, array in arrays.items():
        np.testing.assert_array_equal(back.arrays[name], array)


def test_a_damaged_file_is_named_with_what_is_wrong(stored, tmp_path):
    folder = stored[0]
    data = (folder / PHOTOGRAPH).read_bytes()
    cut = tmp_path / "cut.slf"
    cut.write_bytes(data[: len(data) - 100])
    with pytest.raises(EstimateError, match=r"cut\.slf: section .*truncated"):
        read_photograph(cut)
    other = tmp_path / "other.slf"
    other.write_bytes(b"PK\x03\x04" + data[4:])
    with pytest.raises(EstimateError, match=r"other\.slf: expected a 3D photograph"):
        read_photograph(other)
    flipped = bytearray(data)
    flipped[-50] ^= 0xFF
    bad = tmp_path / "bad.slf"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(EstimateError, match=r"bad\.slf: section .*cannot decode"):
        read_photograph(bad)
    with pytest.raises(EstimateError, match=r"missing\.slf: cannot read"):
        read_photograph(tmp_path / "missing.slf")


def test_the_renderer_reads_the_file(stored):
    from render import SlfScene

    folder, (npz_field, _), _, _ = stored
    scene = SlfScene.load(folder / PHOTOGRAPH)
    reference = SlfScene.load(folder / "slf.npz")
    assert scene.field.num_points == npz_field.num_points
    assert [len(f) for f in scene.faces] == [len(f) for f in reference.faces]
    assert np.abs(scene.vertices - reference.vertices).max() <= DEFAULT_STEP_M


def test_the_held_out_views_from_the_file_score_within_a_tenth_of_a_db(stored):
    """The file's round trip against the unquantised field, as the report scores it: the
    held-out photos against the render, over the rendered object."""
    from capture import Session
    from capture.layout import CAMERAS, GT_CAMERAS
    from estimate import interior_mask, load_photo, scene_occluders, to_srgb8
    from reconstruct import read_cameras
    from render import SlfScene

    folder, _, _, report = stored
    session = Session.open(folder.parents[1])
    geometry = report["settings"].get("geometry", "reconstruct")
    cameras, images, shots, _ = read_cameras(
        session, GT_CAMERAS if geometry == "ground-truth" else CAMERAS
    )
    psnr = {}
    for name in ("slf.npz", PHOTOGRAPH):
        scene = SlfScene.load(folder / name)
        scene.occluders = scene_occluders(session, geometry, scene.vertices)
        sq = count = 0.0
        for view in report["views"]:
            k = shots.index(view["shot"])
            intrinsics, pose = cameras[k]
            frame = scene.render(intrinsics, pose, None)
            photo = to_srgb8(load_photo(session.path(images[k]), intrinsics))
            mask = interior_mask(frame.object_mask)
            d = to_srgb8(frame.linear)[mask].astype(float) - photo[mask]
            sq, count = sq + float(np.sum(d**2)) / 3, count + int(mask.sum())
        psnr[name] = 10 * np.log10(255.0**2 / (sq / count))
    # Measured on the demo's session: 0.003 dB at s = 3, 0.010 dB at s = 4.
    assert abs(psnr["slf.npz"] - psnr[PHOTOGRAPH]) <= 0.1, psnr


def test_a_median_only_field_comes_back(stored):
    """Every point median only (``--diffuse-rms`` large): the per-point arrays are empty."""
    _, (npz_field, npz_geometry), _, _ = stored
    v = len(LumisphereBasis.build(npz_field.subdivision).directions)
    arrays = {"codewords": np.zeros((16, v, 3), np.float16), "indices": np.zeros(0, np.uint16)}
    diffuse = np.ones(npz_field.num_points, bool)
    field = SurfaceLightField("fq", npz_field.subdivision, npz_field.normals,
                              npz_field.medians_srgb, diffuse, arrays)  # fmt: skip
    path = stored[0].parent / "median-only.slf"
    path.write_bytes(encode_photograph(field, npz_geometry))
    back, _ = read_photograph(path)
    assert back.diffuse.all() and len(back.arrays["indices"]) == 0
    np.testing.assert_array_equal(back.medians_srgb, npz_field.medians_srgb)
