"""The command reference (docs/commands.md) is the commands' own: generated from their
parsers, which are built from the stages' configs."""

import dataclasses
from pathlib import Path

from capture import (
    CaptureConfig,
    HandEyeConfig,
    ImportPhotosConfig,
    ImportScansConfig,
    IntrinsicsConfig,
)
from estimate import EstimateConfig
from reconstruct import BasemeshConfig, CamerasConfig, MergeConfig, RegisterConfig
from render import EditConfig, RenderConfig
from render._config import ViewerConfig
from render.commands_doc import commands_markdown
from rigs.config import flag_of

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = [CaptureConfig, ImportScansConfig, ImportPhotosConfig, IntrinsicsConfig,
           HandEyeConfig, RegisterConfig, MergeConfig, BasemeshConfig, CamerasConfig,
           EstimateConfig, RenderConfig, EditConfig, ViewerConfig]  # fmt: skip


def test_the_committed_page_is_the_generated_one():
    committed = (ROOT / "docs/commands.md").read_text()
    assert committed == commands_markdown(), (
        "docs/commands.md is stale: run .venv/bin/python -m render.commands_doc "
        "--update docs/commands.md"
    )


def test_every_setting_of_every_stage_is_a_flag_on_the_page_with_its_default():
    page = commands_markdown()
    for cls in CONFIGS:
        for f in dataclasses.fields(cls):
            if not f.metadata.get("cli"):
                continue
            flag = flag_of(cls, f.name)
            rows = [line for line in page.splitlines() if line.startswith(f"| `{flag}`")]
            assert rows, f"{cls.__name__}.{f.name}: {flag} is not on the page"
            if f.default not in (None, False, ()):
                assert any(f"| {f.default} |" in row for row in rows), (flag, rows)


def test_every_config_refuses_a_bad_value_naming_the_field():
    import pytest

    from rigs import SlfError

    bad = {EstimateConfig: {"spacing_px": -1.0}, MergeConfig: {"voxel_mm": 0.0},
           BasemeshConfig: {"levels": 9}, CamerasConfig: {"background_level": 255},
           RenderConfig: {"orbit": -1}, EditConfig: {"bias": 2.0},
           CaptureConfig: {"num_shots": 0}, ViewerConfig: {"port": -1},
           HandEyeConfig: {"method": "guess"}}  # fmt: skip
    for cls, values in bad.items():
        (name,) = values
        with pytest.raises(SlfError, match=f"^{name}: expected") as caught:
            cls(**values)
        assert caught.value.field == name and caught.value.flag == flag_of(cls, name)
