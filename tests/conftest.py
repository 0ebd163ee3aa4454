"""Shared fixtures: small, fast variants of the shipped rig files, and the real data."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RIGS = ROOT / "rigs"
SHARED_DATA = ROOT.parent / "shared" / "data"

# A 320x240 camera (the same field of view as the shipped 640x480): sizes at which the
# poses' accuracy is asserted.
MEDIUM = {"width": "320", "height": "240", "fx": "700.0", "fy": "700.0", "cx": "159.5",
          "cy": "119.5", "object_triangles": "4000"}  # fmt: skip

# Keys of the shipped rigs to shrink for unit and system tests: a 160x120 camera with the
# same field of view, fewer triangles, small range grids.
SMALL = {
    "width": "160",
    "height": "120",
    "cx": "79.5",
    "cy": "59.5",
    "object_triangles": "4000",
    "grid_cols": "80",
    "grid_rows": "60",
}


def pytest_addoption(parser):
    parser.addoption(
        "--rig", default=None, metavar="FILE",
        help="rig file of the hardware tier: pytest -m hardware --rig FILE (docs/capture.md)",
    )  # fmt: skip


def pytest_collection_modifyitems(config, items):
    if config.getoption("--rig"):
        return
    skip = pytest.mark.skip(reason="hardware tier: needs a rig file, pytest -m hardware --rig FILE")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


def rig_text(base: str = "sim.toml", **overrides: str) -> str:
    """The text of a shipped rig file with ``key = value`` lines replaced.

    Keys are replaced where they first appear; ``fx``/``fy`` are scaled with the width.
    """
    text = (RIGS / base).read_text()
    values = dict(overrides)
    width = re.search(r"^width = (\d+)", text, re.M)
    if "width" in values and "fx" not in values and width:
        scale = int(values["width"]) / int(width.group(1))
        for key in ("fx", "fy"):
            old = float(re.search(rf"^{key} = ([\d.]+)", text, re.M).group(1))
            values[key] = f"{old * scale:.3f}"
    for key, value in values.items():
        text, count = re.subn(
            rf"^{re.escape(key)} = .*$", f"{key} = {value}", text, count=1, flags=re.M
        )
        if count == 0:
            raise KeyError(f"{base} has no line '{key} = ...'")
    return text


def write_rig(folder: Path, base: str = "sim.toml", **overrides: str) -> Path:
    """Write a modified rig file into ``folder`` and return its path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"test-{base}"
    path.write_text(rig_text(base, **overrides))
    return path


@pytest.fixture
def small_rig_path(tmp_path: Path) -> Path:
    """A small simulated gantry rig file (fast renders)."""
    return write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="8")


@pytest.fixture(scope="session")
def sim_capture(tmp_path_factory):
    """The one simulated capture of the test suite, as a factory:
    ``sim_capture(dest, shots=12, rig="sim.toml", size=SMALL, scans=False, **keys)``
    returns a ``Session`` at ``dest`` holding that capture.

    Each distinct capture is taken once per test run and copied for every test that
    asks for it (the simulator is deterministic, the manifest holds no absolute paths),
    so tests may add to or damage their copy. ``keys`` are more rig-file lines
    (``shots_per_ring="20"``); ``shots`` sets ``num_shots`` (gantry rigs) unless None.
    """
    from capture import CaptureConfig, Session, run_capture
    from rigs import load_rig

    taken: dict[tuple, Path] = {}

    def make(dest, *, shots=12, rig="sim.toml", size=SMALL, scans=False, **keys) -> Session:
        values = {**size, **keys}
        if shots is not None:
            values["num_shots"] = str(shots)
        key = (rig, scans, tuple(sorted(values.items())))
        if key not in taken:
            folder = tmp_path_factory.mktemp("sim-capture")
            path = write_rig(folder / "rigs", rig, **values)
            run_capture(folder / "session", load_rig(path), CaptureConfig(scans=scans))
            taken[key] = folder / "session"
        shutil.copytree(taken[key], dest)
        return Session.open(dest)

    return make


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data``; tests that need it are skipped when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} not present")
    return SHARED_DATA


@pytest.fixture(scope="session")
def small_pfa_estimate(tmp_path_factory, sim_capture):
    """(Session, run): a small simulated gantry session (160x120, 24 photos, no scans)
    with a PFA estimate on its true geometry (200 base faces, 3 levels), made once for
    the render and viewer tests (about 10 s). Tests add runs and renders to it but never
    change this run; pass ``--slf run`` rather than relying on the newest run."""
    from estimate import EstimateConfig, run_estimate

    session = sim_capture(tmp_path_factory.mktemp("small-pfa") / "session", shots=24)
    result = run_estimate(session, EstimateConfig(
        method="pfa", geometry="ground-truth", base_faces=200, levels=3, spacing_px=2.0
    ))  # fmt: skip
    return session, result.summary["run"]
