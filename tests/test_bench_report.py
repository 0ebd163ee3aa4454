"""The benchmark report page (``bench-results/index.html``) from benchmark JSON files:
built without running any benchmark, every figure's machine shown, the paper's
figures beside ours, and a benchmark that was not run said to be missing."""

from __future__ import annotations

import json

from tests.bench._report import build


def test_index_shows_every_benchmark_its_machine_and_the_paper_table(tmp_path):
    machine = {"cpu": "Test CPU 9000", "cores": 2, "python": "3.11", "numpy": "2.4"}
    render = {
        "benchmark": "slf_render",
        "rows": [{"label": "pfa q2", "frame_ms": 45.4, "lod_frame_ms": 25.1}],
        "closeup": {"uniform_pass1_ms_median": 40.0, "uniform_faces": 256000,
                    "lod_pass1_ms_median": 9.5, "lod_faces_median": 16000},
        "machine": machine,
    }  # fmt: skip
    (tmp_path / "bench_slf_render.json").write_text(json.dumps(render))
    (tmp_path / "bench_broken.json").write_text("{not json")
    (tmp_path / "slf_render.png").write_bytes(b"\x89PNG")
    page = build(tmp_path).read_text()
    assert "measured on Test CPU 9000, 2 cores" in page
    assert "0.59 s" in page and "45.4 ms (PFA q = 2, 640 x 480 orbit)" in page
    assert "9.5 ms (16,000 faces, close-up)" in page
    assert "not run (bench_estimate)" in page  # no estimate benchmark here
    assert "bench_broken.json: not valid JSON" in page
    assert "<img src='slf_render.png'" in page
