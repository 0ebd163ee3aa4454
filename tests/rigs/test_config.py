"""The rig-file loader (rigs/_config.py): shipped rigs, defaults, and error messages."""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import re
import typing
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import rigs
from rigs import _config, encode_ply, read_ply

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "rigs" / "sim.toml"
TURNTABLE = ROOT / "rigs" / "sim-turntable.toml"


def _sub(old: str, new: str) -> Callable[[str], str]:
    """A mutation replacing one exact, unique piece of the rig text."""

    def mutate(text: str) -> str:
        assert text.count(old) == 1, f"rig file changed: {old!r} is not found exactly once"
        return text.replace(old, new)

    return mutate


def _append(extra: str) -> Callable[[str], str]:
    return lambda text: text + "\n" + extra + "\n"


def _cut(start: str, end: str | None) -> Callable[[str], str]:
    """Remove from the first ``start`` up to (not including) the next ``end`` (or the end)."""

    def mutate(text: str) -> str:
        assert start in text, f"rig file changed: {start!r} is not found"
        i = text.index(start)
        j = text.index(end, i + len(start)) if end is not None else len(text)
        return text[:i] + text[j:]

    return mutate


def _chain(*mutations: Callable[[str], str]) -> Callable[[str], str]:
    def mutate(text: str) -> str:
        for m in mutations:
            text = m(text)
        return text

    return mutate


# ---------------------------------------------------------------------------------------------
# Shipped rigs
# ---------------------------------------------------------------------------------------------


def test_sim_gantry_loads_with_its_values_and_defaults():
    rig = rigs.load_rig(SIM)
    assert rig.rig.name == "sim-gantry"
    assert rig.rig.kind == "gantry"
    assert rig.axis_names() == ("azimuth", "elevation")
    assert set(rig.axes) == {"azimuth", "elevation"}
    assert rig.axes["elevation"].min_deg == 5.0
    assert rig.axes["elevation"].max_deg == 80.0
    assert rig.axes["azimuth"].max_speed_deg_s == 90.0
    assert rig.camera.fx == 1400.0
    assert rig.camera.dist == (-0.06, 0.04, 0.0004, -0.0003, 0.0)
    assert isinstance(rig.camera.width, int) and rig.camera.width == 640
    assert len(rig.sim.lights) == 2
    assert rig.sim.lights[1].position_m == (-0.9, 0.6, 0.6)
    assert rig.sim.material.albedo == "gold-paint"
    assert rig.plan.num_shots == 120
    assert len(rig.scanner.views_deg) == 10
    assert rig.scanner.views_deg[-1] == (0.0, 85.0)
    # Values the file leaves out take the schema defaults.
    assert rig.camera.exposure == 1.0
    assert rig.kinematics.hand_eye_rpy_deg == (0.0, 0.0, 0.0)
    assert rig.kinematics.hand_eye_xyz_m == (0.0, 0.0, 0.0)
    assert rig.scanner.dropout_start_deg == 60.0
    assert rig.scanner.dropout_end_deg == 80.0
    assert rig.plan.min_elevation_deg is None and rig.plan.max_elevation_deg is None
    assert rig.plan.shots_per_ring == 24
    # Bookkeeping: where it came from and the hash of its text.
    assert rig.source == str(SIM)
    assert rig.sha256 == "sha256:" + hashlib.sha256(SIM.read_text("utf-8").encode()).hexdigest()
    assert rig.is_simulated
    k = rig.intrinsics()
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (640, 480, 1400.0, 1400.0, 319.5, 239.5)


def test_sim_turntable_loads_with_its_values_and_defaults():
    rig = rigs.load_rig(TURNTABLE)
    assert rig.rig.name == "sim-turntable"
    assert rig.rig.kind == "turntable"
    assert rig.axis_names() == ("turntable", "elevation")
    assert set(rig.axes) == {"turntable", "elevation"}
    assert (rig.axes["turntable"].min_deg, rig.axes["turntable"].max_deg) == (-360.0, 360.0)
    assert rig.axes["elevation"].settle_s == 0.5
    assert rig.plan.ring_elevations_deg == (15.0, 35.0, 55.0)
    assert rig.plan.shots_per_ring == 30
    assert rig.sim.object == "torus"
    assert rig.sim.material.albedo == "marble"
    assert len(rig.sim.lights) == 1
    # Defaults.
    assert rig.kinematics.azimuth_offset_deg == 0.0
    assert rig.kinematics.elevation_offset_deg == 0.0
    assert rig.plan.num_shots == 100


def test_parse_rig_equals_load_rig_and_ignores_source_in_comparison():
    text = SIM.read_text("utf-8")
    assert rigs.parse_rig(text, source="elsewhere.toml") == rigs.load_rig(SIM)


def test_rgb_albedo_is_accepted_as_a_triple():
    text = _sub('albedo = "gold-paint"', "albedo = [0.5, 0.25, 1]")(SIM.read_text("utf-8"))
    rig = rigs.parse_rig(text, source="rigs/sim.toml")
    assert rig.sim.material.albedo == (0.5, 0.25, 1.0)


# ---------------------------------------------------------------------------------------------
# Every validation error names its key
# ---------------------------------------------------------------------------------------------

# (id, base rig file, mutation, dotted key, fragments the message must contain)
CASES = [
    ("unknown-top-level", SIM, _append("[extras]\nfoo = 1"), "extras", ["'extras'"]),
    (
        "unknown-nested-with-hint",
        SIM,
        _sub("fx = 1400.0\n", "fx = 1400.0\nfxx = 1400.0\n"),
        "camera.fxx",
        ["'fxx'", "did you mean 'fx'"],
    ),
    (
        "string-for-number",
        SIM,
        _sub("fx = 1400.0", 'fx = "1400"'),
        "camera.fx",
        ["'1400'", "a string was given"],
    ),
    (
        "bool-for-integer",
        SIM,
        _sub("width = 640", "width = true"),
        "camera.width",
        ["True", "an integer"],
    ),
    (
        "number-for-bool",
        SIM,
        _sub("platform = true", "platform = 1"),
        "sim.platform",
        ["found 1", "true or false"],
    ),
    (
        "negative-speed",
        SIM,
        _sub("max_speed_deg_s = 90.0", "max_speed_deg_s = -90.0"),
        "axes.azimuth.max_speed_deg_s",
        ["-90.0", "(0.0, 3600.0]"],
    ),
    (
        "roughness-zero",
        SIM,
        _sub("roughness = 0.25", "roughness = 0"),
        "sim.material.roughness",
        ["found 0", "[0.02, 1.0]"],
    ),
    (
        "elevation-120",
        SIM,
        _sub("[plan]\n", "[plan]\nmax_elevation_deg = 120.0\n"),
        "plan.max_elevation_deg",
        ["120.0", "[-90, 90]"],
    ),
    (
        "speed-zero-exclusive-minimum",
        SIM,
        _sub("max_speed_deg_s = 90.0", "max_speed_deg_s = 0"),
        "axes.azimuth.max_speed_deg_s",
        ["found 0", "(0.0, 3600.0]"],
    ),
    (
        "dist-4-values",
        SIM,
        _sub("dist = [-0.06, 0.04, 0.0004, -0.0003, 0.0]", "dist = [-0.06, 0.04, 0.0004, -0.0003]"),
        "camera.dist",
        ["a list of 5 numbers", "4 values"],
    ),
    (
        "position-2-values",
        SIM,
        _sub("position_m = [0.8, -0.5, 1.2]", "position_m = [0.8, -0.5]"),
        "sim.lights[0].position_m",
        ["a list of 3 numbers", "[0.8, -0.5]", "2 values"],
    ),
    (
        "bad-choice-with-hint",
        SIM,
        _sub('kind = "gantry"', 'kind = "gantri"'),
        "rig.kind",
        ["'gantri'", "did you mean 'gantry'", "'turntable'"],
    ),
    ("missing-camera-fx", SIM, _sub("fx = 1400.0\n", ""), "camera.fx", ["nothing"]),
    ("missing-rig-name", SIM, _sub('name = "sim-gantry"\n', ""), "rig.name", ["nothing"]),
    (
        "lights-empty",
        SIM,
        _chain(_cut("[[sim.lights]]", "[sim.errors]"), _sub("[sim]\n", "[sim]\nlights = []\n")),
        "sim.lights",
        ["[]", "at least one"],
    ),
    (
        "elevation-max-not-above-min",
        SIM,
        _sub("max_deg = 80.0", "max_deg = 5.0"),
        "axes.elevation.max_deg",
        ["found 5.0", "min_deg (5.0)"],
    ),
    (
        "gantry-without-elevation-axis",
        SIM,
        _cut("[axes.elevation]", "[kinematics]"),
        "axes.elevation",
        ["nothing", "[axes.elevation]"],
    ),
    (
        "turntable-with-azimuth-axis",
        TURNTABLE,
        _sub("[kinematics]", "[axes.azimuth]\nmin_deg = -180.0\nmax_deg = 180.0\n\n[kinematics]"),
        "axes.azimuth",
        ["'azimuth'", "turntable, elevation"],
    ),
    (
        "samples-not-square",
        SIM,
        _sub("samples_per_pixel = 4", "samples_per_pixel = 5"),
        "sim.samples_per_pixel",
        ["found 5", "square"],
    ),
    (
        "object-file-missing",
        SIM,
        _sub('object = "blob"', 'object = "nonexistent.ply"'),
        "sim.object",
        ["'nonexistent.ply'", ".ply"],
    ),
    (
        "cx-outside-image",
        SIM,
        _sub("cx = 319.5", "cx = 640.0"),
        "camera.cx",
        ["640.0", "[0, 640)"],
    ),
    (
        "plan-elevation-outside-axis",
        SIM,
        _sub("[plan]\n", "[plan]\nmin_elevation_deg = 2.0\n"),
        "plan.min_elevation_deg",
        ["2.0", "[5.0, 80.0]"],
    ),
    (
        "plan-min-above-max",
        SIM,
        _sub("[plan]\n", "[plan]\nmin_elevation_deg = 50.0\nmax_elevation_deg = 40.0\n"),
        "plan.max_elevation_deg",
        ["40.0", "50.0"],
    ),
    (
        "dropout-end-before-start",
        SIM,
        _sub(
            "depth_noise_m = 0.0002\n",
            "depth_noise_m = 0.0002\ndropout_start_deg = 70.0\ndropout_end_deg = 65.0\n",
        ),
        "scanner.dropout_end_deg",
        ["65.0", "dropout_start_deg (70.0)"],
    ),
    ("sim-table-missing", SIM, _cut("[sim]\n", None), "sim", ["nothing", "[sim]"]),
    ("nan-number", SIM, _sub("fx = 1400.0", "fx = nan"), "camera.fx", ["found nan"]),
]


@pytest.mark.parametrize(
    ("base", "mutate", "key", "fragments"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_every_rig_validation_error_names_its_key(tmp_path, base, mutate, key, fragments):
    path = tmp_path / base.name
    path.write_text(mutate(base.read_text("utf-8")), encoding="utf-8")
    with pytest.raises(rigs.RigError) as info:
        rigs.load_rig(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert f"key '{key}'" in message, message
    assert "expected" in message and "found" in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    assert info.value.key == key
    assert info.value.file == str(path)


def test_every_case_mutates_a_valid_file():
    """The unmutated base files load, so each failure above is due to its mutation."""
    for base in (SIM, TURNTABLE):
        rigs.load_rig(base)


def test_parse_rig_names_its_source_in_errors():
    text = _sub('kind = "gantry"', 'kind = "gantri"')(SIM.read_text("utf-8"))
    with pytest.raises(rigs.RigError) as info:
        rigs.parse_rig(text, source="rigs/sim.toml")
    assert str(info.value).startswith("rigs/sim.toml: key 'rig.kind': expected ")
    assert info.value.key == "rig.kind"


def test_invalid_toml_names_the_file_and_line(tmp_path):
    text = SIM.read_text("utf-8")
    line = text[: text.index("fx = 1400.0")].count("\n") + 1
    path = tmp_path / "broken.toml"
    path.write_text(_sub("fx = 1400.0", "fx = = 1400.0")(text), encoding="utf-8")
    with pytest.raises(rigs.RigError) as info:
        rigs.load_rig(path)
    message = str(info.value)
    assert message.startswith(f"{path}: not valid TOML"), message
    assert f"line {line}" in message, message
    assert info.value.file == str(path)
    assert info.value.key is None


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "no-such-rig.toml"
    with pytest.raises(rigs.RigError) as info:
        rigs.load_rig(path)
    assert str(path) in str(info.value)
    assert "not found" in str(info.value)
    assert info.value.file == str(path)


# ---------------------------------------------------------------------------------------------
# sim.object as a PLY path relative to the rig file
# ---------------------------------------------------------------------------------------------


def _write_tetrahedron(path: Path) -> np.ndarray:
    vertices = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    path.write_bytes(encode_ply(vertices, faces=faces))
    return vertices


def test_sim_object_may_be_a_ply_path_relative_to_the_rig_file(tmp_path, monkeypatch):
    folder = tmp_path / "rigdir"
    (folder / "meshes").mkdir(parents=True)
    vertices = _write_tetrahedron(folder / "meshes" / "tet.ply")
    text = _sub('object = "blob"', 'object = "meshes/tet.ply"')(SIM.read_text("utf-8"))
    (folder / "rig.toml").write_text(text, encoding="utf-8")
    # The working directory is not the rig's folder: the path must resolve against the file.
    monkeypatch.chdir(tmp_path)
    for rig_path in (folder / "rig.toml", Path("rigdir/rig.toml")):
        rig = rigs.load_rig(rig_path)
        assert rig.sim.object == "meshes/tet.ply"
        resolved = rig.resolve_path(rig.sim.object)
        assert resolved.resolve() == (folder / "meshes" / "tet.ply").resolve()
        np.testing.assert_array_equal(read_ply(resolved).vertices, vertices.astype(np.float32))


def test_sim_object_that_is_not_ply_is_refused_even_if_it_exists(tmp_path):
    (tmp_path / "mesh.obj").write_text("v 0 0 0\n", encoding="utf-8")
    path = tmp_path / "rig.toml"
    path.write_text(
        _sub('object = "blob"', 'object = "mesh.obj"')(SIM.read_text("utf-8")), encoding="utf-8"
    )
    with pytest.raises(rigs.RigError) as info:
        rigs.load_rig(path)
    assert info.value.key == "sim.object"
    assert "'mesh.obj'" in str(info.value)


# ---------------------------------------------------------------------------------------------
# Reference documentation
# ---------------------------------------------------------------------------------------------


def _schema_classes() -> list[type]:
    return [
        obj
        for _, obj in inspect.getmembers(_config, inspect.isclass)
        if dataclasses.is_dataclass(obj) and obj.__module__ == _config.__name__
    ]


def _is_table(cls: type, f: dataclasses.Field) -> bool:
    """A field documented as a table of its own (a nested dataclass, a dict or array of them)."""
    annotation = typing.get_type_hints(cls)[f.name]
    return dataclasses.is_dataclass(annotation) or any(
        dataclasses.is_dataclass(a) for a in typing.get_args(annotation)
    )


def _sections(markdown: str) -> dict[str, list[str]]:
    """Header (e.g. ``[sim.material]``) -> the keys of its table rows."""
    sections: dict[str, list[str]] = {}
    current = None
    for line in markdown.splitlines():
        header = re.fullmatch(r"`(\[.*\])`", line)
        if header:
            current = header.group(1)
            sections[current] = []
            continue
        row = re.match(r"\| `(\w+)` \|", line)
        if row and current is not None:
            sections[current].append(row.group(1))
    return sections


def test_reference_markdown_mentions_every_key_of_every_schema_class():
    markdown = rigs.rig_reference_markdown()
    sections = _sections(markdown)
    classes = _schema_classes()
    assert {c.__name__ for c in classes} >= {
        "RigConfig",
        "RigInfo",
        "AxisConfig",
        "KinematicsConfig",
        "CameraConfig",
        "ScannerConfig",
        "PlanConfig",
        "MaterialConfig",
        "LightConfig",
        "SimErrorsConfig",
        "SimConfig",
    }
    for cls in classes:
        leaf = set()
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                assert f"`{f.name}`" not in markdown, f"internal field {f.name} documented"
            elif _is_table(cls, f):
                # Documented as its own table: [name], [parent.name], [name.NAME], [[a.name]].
                pattern = rf"\[\[?([\w.]+\.)?{f.name}(\.NAME)?\]\]?"
                assert any(re.fullmatch(pattern, h) for h in sections), f"no table [{f.name}]"
            else:
                leaf.add(f.name)
        if leaf:
            # One table lists exactly this class's keys, each once.
            matching = [h for h, keys in sections.items() if sorted(keys) == sorted(leaf)]
            assert matching, f"{cls.__name__}: no table lists exactly {sorted(leaf)}"
    # (Every schema table is checked above; these are the ones the shipped rigs use.)
    assert set(sections) >= {
        "[rig]",
        "[axes.NAME]",
        "[kinematics]",
        "[camera]",
        "[scanner]",
        "[plan]",
        "[sim]",
        "[sim.material]",
        "[[sim.lights]]",
        "[sim.errors]",
    }


def test_reference_markdown_rows_carry_type_default_and_meaning():
    markdown = rigs.rig_reference_markdown()
    rows = [line for line in markdown.splitlines() if re.match(r"\| `\w+` \|", line)]
    assert len(rows) == sum(
        1
        for cls in _schema_classes()
        for f in dataclasses.fields(cls)
        if not f.metadata.get("internal") and not _is_table(cls, f)
    )
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) >= 4 and all(cells[:4]), row
    assert "| `fx` | number in [1.0, 1000000.0] (px) | required | Focal length along x. |" in (
        markdown
    )
    assert "| `settle_s` | number in [0.0, 60.0] (s) | `0.2` |" in markdown


def test_nan_and_infinity_are_refused_in_vectors_too():
    text = SIM.read_text("utf-8")
    for value in ("nan", "inf", "-inf"):
        mutated = _sub("position_m = [0.8, -0.5, 1.2]", f"position_m = [0.8, {value}, 1.2]")(text)
        with pytest.raises(rigs.RigError) as info:
            rigs.parse_rig(mutated, source="rigs/sim.toml")
        assert info.value.key == "sim.lights[0].position_m[1]"
        assert f"found {value}" in str(info.value)
