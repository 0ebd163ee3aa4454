"""``make bench``: run every benchmark and write ``bench-results/``.

Benchmarks measure; they never assert wall-clock times (that is for humans to read).

The whole run takes hours on a 2-core machine, so it resumes: a benchmark whose
``bench_*.json`` was written by the same code (a hash of the pipeline's source files, the
test fixtures, the benchmark's module and the benchmark modules it imports) is not run
again; ``--redo`` runs it anyway. A
benchmark that fails does not stop the others; the run then exits with status 1.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import platform
import re
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# What every figure depends on: the pipeline, the rigs and the test fixtures (and, per
# benchmark, its own module and the benchmark modules it imports).
CODE_GLOBS = (
    "capture/**/*.py", "reconstruct/**/*.py", "estimate/**/*.py", "render/**/*",
    "rigs/**/*", "tests/conftest.py", "tests/gallery.py", "tests/truth.py",
    "tests/bench/__init__.py", "pyproject.toml",
)  # fmt: skip

BENCHMARKS = [
    "tests.bench.bench_render",
    "tests.bench.bench_register",
    "tests.bench.bench_estimate",
    "tests.bench.bench_front",
    "tests.bench.bench_demo",
    "tests.bench.bench_slf_render",
    "tests.bench.bench_edit",
    "tests.bench.bench_skip",
    "tests.bench.bench_manual",
    "tests.bench.bench_cameras",
    "tests.bench.bench_cameras_seeds",
    "tests.bench.bench_cameras_turntable",
    "tests.bench.bench_pipeline",
    "tests.bench.bench_gallery",
    "tests.bench.bench_photos_only",
    "tests.bench.bench_pycolmap",
    "tests.bench.bench_scaleout",
    "tests.bench.bench_paper_scale",
    "tests.bench.bench_hdr",
]


def machine() -> dict:
    """What the figures were measured on."""
    import numpy as np

    info = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return info


def code_fingerprint(root: Path = ROOT, benchmark: str | None = None) -> str:
    """sha256 (first 16 hex digits) over the paths and bytes of the files in
    ``CODE_GLOBS`` and, for ``benchmark`` (``bench_estimate``), its module and every
    ``tests.bench`` module it imports; any edit to one of them changes it."""
    files = {p for pattern in CODE_GLOBS for p in root.glob(pattern) if p.is_file()}
    if benchmark is not None:
        todo = [root / "tests" / "bench" / f"{benchmark}.py"]
        while todo:
            module = todo.pop()
            if module in files or not module.is_file():
                continue
            files.add(module)
            if module.stem.startswith("_"):  # this runner and the report: not followed
                continue
            for name in re.findall(r"tests\.bench\.(\w+)", module.read_text()):
                todo.append(root / "tests" / "bench" / f"{name}.py")
    digest = hashlib.sha256()
    for path in sorted(files):
        if "__pycache__" in path.parts:
            continue
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _done_before(path: Path, code: str) -> dict | None:
    """The benchmark's earlier result when it was written by the same code, else None."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    run = doc.get("run") if isinstance(doc, dict) else None
    return doc if isinstance(run, dict) and run.get("code") == code else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="bench-results")
    parser.add_argument("--only", nargs="*", help="benchmark module names to run")
    parser.add_argument(
        "--redo", action="store_true", help="run benchmarks whose results are up to date too"
    )
    args = parser.parse_args(argv)
    known = [name.rsplit(".", 1)[-1] for name in BENCHMARKS]
    unknown = sorted(set(args.only or []) - set(known))
    if unknown:
        parser.error(f"--only: unknown benchmark(s) {unknown}; expected some of {known}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, Python {info['python']}")
    started = time.perf_counter()
    failed = []
    for name in BENCHMARKS:
        short = name.rsplit(".", 1)[-1]
        if args.only and short not in args.only:
            continue
        path = out / f"{short}.json"
        code = code_fingerprint(benchmark=short)
        before = None if args.redo else _done_before(path, code)
        if before is not None:
            run = before["run"]
            print(f"{short}: up to date (took {run.get('seconds')} s, finished "
                  f"{run.get('finished')}); --redo runs it again", flush=True)  # fmt: skip
            continue
        print(f"{short}: started {time.strftime('%H:%M:%S')}", flush=True)
        t0 = time.perf_counter()
        try:
            module = importlib.import_module(name)
            result = module.run(out)
        except Exception:  # noqa: BLE001 - the other benchmarks still run
            traceback.print_exc()
            failed.append(short)
            print(f"{short}: FAILED after {time.perf_counter() - t0:.0f} s", flush=True)
            continue
        seconds = round(time.perf_counter() - t0, 1)
        result["machine"] = info
        result["run"] = {
            "code": code,
            "seconds": seconds,
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        # Whole or not at all: an interrupted write never passes for a finished run.
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        os.replace(tmp, path)
        print(f"{short}: done in {seconds:.0f} s", flush=True)
    from tests.bench._report import build

    print(f"report: {build(out)} ({time.perf_counter() - started:.0f} s this run)")
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
