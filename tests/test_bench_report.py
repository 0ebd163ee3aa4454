"""The benchmark report page (``bench-results/index.html``) from benchmark JSON files:
built without running any benchmark, every figure's machine shown, the paper's
figures beside ours, and a benchmark that was not run said to be missing."""

from __future__ import annotations

import json

import pytest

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


def _fake_benchmarks(monkeypatch, calls: list, fail: set):
    """Two benchmark modules that record their runs; those in ``fail`` raise."""
    import sys
    import types

    import tests.bench.__main__ as bench

    names = []
    for short in ("bench_one", "bench_two"):
        module = types.ModuleType(f"tests._fake.{short}")

        def run(out, short=short):
            calls.append(short)
            if short in fail:
                raise RuntimeError(f"{short} broke")
            return {"benchmark": short, "rows": [{"x": 1}]}

        module.run = run
        monkeypatch.setitem(sys.modules, module.__name__, module)
        names.append(module.__name__)
    monkeypatch.setattr(bench, "BENCHMARKS", names)
    return bench


def test_bench_resumes_only_what_the_same_code_has_not_finished(tmp_path, monkeypatch, capsys):
    calls: list = []
    fail = {"bench_two"}
    bench = _fake_benchmarks(monkeypatch, calls, fail)
    out = str(tmp_path / "results")
    monkeypatch.setattr(bench, "code_fingerprint", lambda **kw: "code-a")
    # A failing benchmark does not stop the others; the run says so and exits 1.
    assert bench.main(["--out", out]) == 1
    assert calls == ["bench_one", "bench_two"]
    assert "failed: bench_two" in capsys.readouterr().err
    one = json.loads((tmp_path / "results" / "bench_one.json").read_text())
    assert one["run"]["code"] == "code-a" and one["run"]["seconds"] >= 0
    assert not (tmp_path / "results" / "bench_two.json").exists()
    # Rerun: the finished one is skipped, the failed one runs again.
    fail.clear()
    assert bench.main(["--out", out]) == 0
    assert calls == ["bench_one", "bench_two", "bench_two"]
    assert "bench_one: up to date" in capsys.readouterr().out
    # Everything up to date: nothing runs; --redo runs it all.
    assert bench.main(["--out", out]) == 0 and len(calls) == 3
    assert bench.main(["--out", out, "--redo", "--only", "bench_one"]) == 0
    assert calls[3:] == ["bench_one"]
    # Other code: its results are stale.
    monkeypatch.setattr(bench, "code_fingerprint", lambda **kw: "code-b")
    assert bench.main(["--out", out]) == 0
    assert calls[4:] == ["bench_one", "bench_two"]
    page = (tmp_path / "results" / "index.html").read_text()
    assert "2 benchmarks" in page and "all measured on the same code" in page


def test_bench_rejects_an_unknown_benchmark_name(tmp_path, monkeypatch, capsys):
    bench = _fake_benchmarks(monkeypatch, [], set())
    with pytest.raises(SystemExit) as exc:
        bench.main(["--out", str(tmp_path), "--only", "bench_oen"])
    assert exc.value.code == 2
    assert "unknown benchmark(s) ['bench_oen']" in capsys.readouterr().err


def test_code_fingerprint_follows_the_source(tmp_path):
    from tests.bench.__main__ import code_fingerprint

    (tmp_path / "estimate").mkdir()
    (tmp_path / "estimate" / "a.py").write_text("x = 1\n")
    first = code_fingerprint(tmp_path)
    assert code_fingerprint(tmp_path) == first
    (tmp_path / "estimate" / "a.py").write_text("x = 2\n")
    assert code_fingerprint(tmp_path) != first
    # Per benchmark: its module and the benchmark modules it imports, not the others.
    bench = tmp_path / "tests" / "bench"
    bench.mkdir(parents=True)
    (bench / "bench_a.py").write_text("from tests.bench.bench_b import helper\n")
    (bench / "bench_b.py").write_text("def helper(): pass\n")
    (bench / "bench_c.py").write_text("x = 1\n")
    a, c = code_fingerprint(tmp_path, "bench_a"), code_fingerprint(tmp_path, "bench_c")
    (bench / "bench_b.py").write_text("def helper(): return 1\n")
    assert code_fingerprint(tmp_path, "bench_a") != a  # an imported helper changed
    assert code_fingerprint(tmp_path, "bench_c") == c  # not imported: unchanged
