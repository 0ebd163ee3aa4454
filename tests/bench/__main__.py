"""``make bench``: run every benchmark and write ``bench-results/``.

Benchmarks measure; they never assert wall-clock times (that is for humans to read).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
from pathlib import Path

BENCHMARKS = [
    "tests.bench.bench_render",
    "tests.bench.bench_register",
    "tests.bench.bench_estimate",
    "tests.bench.bench_slf_render",
    "tests.bench.bench_edit",
    "tests.bench.bench_skip",
    "tests.bench.bench_manual",
    "tests.bench.bench_photos_only",
    "tests.bench.bench_scaleout",
    "tests.bench.bench_paper_scale",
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="bench-results")
    parser.add_argument("--only", nargs="*", help="benchmark module names to run")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, Python {info['python']}")
    for name in BENCHMARKS:
        if args.only and name.rsplit(".", 1)[-1] not in args.only:
            continue
        module = importlib.import_module(name)
        result = module.run(out)
        result["machine"] = info
        (out / f"{name.rsplit('.', 1)[-1]}.json").write_text(json.dumps(result, indent=2) + "\n")
    from tests.bench._report import build

    print(f"report: {build(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
