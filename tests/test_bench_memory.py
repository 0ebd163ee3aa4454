"""The benchmarks' peak-memory figure is the measured process's own: not inherited from
the runner that started it (Linux keeps ``ru_maxrss`` across fork and exec, which made
every estimate after the bunny benchmark report the runner's 2.1 GB)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from tests.bench.bench_estimate import PEAK_SNIPPET


def _child_peak_mb(body: str = "") -> float:
    code = PEAK_SNIPPET + body + "\nprint(_peak_rss_kb())\n"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return int(done.stdout.split()[-1]) / 1024


def test_a_child_does_not_report_its_parents_peak_memory():
    held = np.ones(400 * 2**20 // 8)  # 400 MB resident in this process while it starts
    here: dict = {}
    exec(PEAK_SNIPPET, here)  # the same reading, in this process
    parent_peak_mb = here["_peak_rss_kb"]() / 1024
    assert parent_peak_mb >= 400  # so an inherited figure would show
    # A bare interpreter needs some 10-20 MB; the parent's 400 MB must not appear.
    assert _child_peak_mb() < 100
    del held


def test_a_child_reports_what_it_allocated():
    # 300 MB touched by the child itself.
    peak = _child_peak_mb("import numpy as np\na = np.ones(300 * 2**20 // 8)\n")
    assert 300 <= peak < 450
