"""Shared fixtures: small, fast variants of the shipped rig files, and the real data."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RIGS = ROOT / "rigs"
SHARED_DATA = ROOT.parent / "shared" / "data"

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
def shared_data() -> Path:
    """``../shared/data``; tests that need it are skipped when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} not present")
    return SHARED_DATA


@pytest.fixture(scope="session")
def small_pfa_estimate(tmp_path_factory):
    """(Session, run): a small simulated gantry session (160x120, 24 photos, no scans)
    with a PFA estimate on its true geometry (200 base faces, 3 levels), made once for
    the render and viewer tests (about 10 s). Tests add runs and renders to it but never
    change this run; pass ``--slf run`` rather than relying on the newest run."""
    from capture import CaptureConfig, Session, run_capture
    from estimate import EstimateConfig, run_estimate
    from rigs import load_rig

    folder = tmp_path_factory.mktemp("small-pfa")
    rig = write_rig(folder / "rigs", "sim.toml", **SMALL, num_shots="24")
    run_capture(folder / "session", load_rig(rig), CaptureConfig(scans=False))
    session = Session.open(folder / "session")
    result = run_estimate(session, EstimateConfig(
        method="pfa", geometry="ground-truth", base_faces=200, levels=3, spacing_px=2.0
    ))  # fmt: skip
    return session, result.summary["run"]
