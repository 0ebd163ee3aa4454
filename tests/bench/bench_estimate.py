"""Estimation on the simulated rig: colour bytes against PSNR against seconds.

Every run is ``slf-estimate SESSION --geometry ground-truth`` in its own process (one
BLAS thread, as ``make test``), so its peak resident memory is its own:

- methods: the default gantry (``rigs/sim.toml``: 120 photos at 640 x 480, 15 held out,
  true mesh and cameras) with pointwise fairing, FQ, PFA and the hybrid, each at its
  default lambda, plus PFA with ``--lambda auto``; and the median alone;
- Fig. 4 (Wood et al. 2000): one held-out view, every photo within 10 and 20 degrees of
  it removed as well; fairing and PFA q = 3 at that view;
- the diffuse skip: a purely diffuse material (specular 0, 320 x 240, 60 photos) with
  and without the median-only path (``--diffuse-rms 0``);
- memory: PFA q = 2 at grid spacing 2 px and 1 px (3.6 times the grid points), in one
  process (``--workers 1``).

``peak_rss_mb`` is the estimate process's own high-water mark (VmHWM); with the default
pool its workers' memory is not in it.

The method runs share one gather (``estimate/.gather/``, the first run stores it, the
others reuse it; the field is the same to the bit); the diffuse and memory runs gather
afresh (``--no-gather-cache``).

Writes ``estimate.csv``, ``estimate.png`` (the Pareto plot), ``estimate_fig4.csv``,
``estimate_skip.csv``, ``estimate_memory.csv``. The sessions are captured once into
``bench-results/work/`` and reused (the simulator is deterministic). Times are wall
seconds of one run each on a shared machine.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

METHOD_RUNS = [
    ("median only", ["--method", "pfa", "--diffuse-rms", "1e9"]),
    ("fair", ["--method", "fair"]),
    ("fq 64", ["--method", "fq", "--codewords", "64"]),
    ("fq 256", ["--method", "fq", "--codewords", "256"]),
    ("fq 1024", ["--method", "fq", "--codewords", "1024"]),
    ("fq 4096", ["--method", "fq", "--codewords", "4096"]),
    ("pfa q1", ["--method", "pfa", "--dim", "1"]),
    ("pfa q2", ["--method", "pfa", "--dim", "2"]),
    ("pfa q2 auto", ["--method", "pfa", "--dim", "2", "--lambda", "auto"]),
    ("pfa q3", ["--method", "pfa", "--dim", "3"]),
    ("pfa q5", ["--method", "pfa", "--dim", "5"]),
    ("pfa q8", ["--method", "pfa", "--dim", "8"]),
    ("hybrid 4 x q2", ["--method", "hybrid", "--codewords", "4", "--dim", "2"]),
    ("hybrid 8 x q2", ["--method", "hybrid", "--codewords", "8", "--dim", "2"]),
    ("hybrid 8 x q1", ["--method", "hybrid", "--codewords", "8", "--dim", "1"]),
    # The lumisphere at s = 4 (1026 vertices) instead of the default 3 (258).
    ("pfa q2 s4", ["--method", "pfa", "--dim", "2", "--subdivision", "4"]),
    ("fq 64 s4", ["--method", "fq", "--codewords", "64", "--subdivision", "4"]),
    (
        "hybrid 8 x q1 s4",
        ["--method", "hybrid", "--codewords", "8", "--dim", "1", "--subdivision", "4"],
    ),  # fmt: skip
]
FIG4_SHOT = 52  # a mid-elevation view of the default plan
FIG4_CONES_DEG = [0, 10, 20]
PEAK = "PEAK_RSS_KB"
# The child's own peak resident memory: VmHWM, the high-water mark of the address space
# that exec gave it. Not getrusage's ru_maxrss: Linux carries that over from the parent
# across fork (or vfork) and exec, so every child of a runner that once held 2 GB
# reported at least 2 GB (measured: a child of a 1 GB parent, 13 MB resident, reported
# 981 MB). ru_maxrss only where /proc is missing.
PEAK_SNIPPET = (
    "def _peak_rss_kb():\n"
    "    try:\n"
    "        with open('/proc/self/status') as f:\n"
    "            for line in f:\n"
    "                if line.startswith('VmHWM:'):\n"
    "                    return int(line.split()[1])\n"
    "    except OSError:\n"
    "        pass\n"
    "    import resource\n"
    "    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
)
_CHILD = "\n".join([
    "import sys",
    PEAK_SNIPPET,
    "from estimate._cli import main",
    "rc = main(sys.argv[1:])",
    f"print('{PEAK}', _peak_rss_kb())",
    "sys.exit(rc)",
])  # fmt: skip


def _capture(folder: Path, **overrides: str) -> Path:
    """The session of ``rigs/sim.toml`` with ``key = value`` overrides, captured once."""
    from capture import CaptureConfig, run_capture
    from rigs import load_rig
    from tests.conftest import write_rig

    session = folder / "session"
    if (session / "ground_truth" / "cameras.json").is_file():
        return session
    rig = write_rig(folder / "rigs", "sim.toml", **overrides)
    print(f"capturing {session} ...", flush=True)
    run_capture(session, load_rig(rig), CaptureConfig(scans=False))
    return session


def _estimate(
    session: Path, args: list[str], *, cache: bool = True, geometry: str = "ground-truth"
) -> dict:
    """One ``slf-estimate --force`` run in a child process: its report and peak RSS.
    ``cache=False``: ``--no-gather-cache`` (the gather's time and memory are measured);
    ``geometry``: ``--geometry`` (``reconstruct``: the session's own base mesh and
    cameras)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-c", _CHILD, str(session), "--geometry", geometry, "--force"]
    if not cache:
        cmd.append("--no-gather-cache")
    done = subprocess.run(cmd + args, env=env, capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"slf-estimate {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    run = re.search(r"estimate: run ([^,]+),", done.stdout).group(1)
    peak_kb = int(re.search(rf"{PEAK} (\d+)", done.stdout).group(1))
    report = json.loads((session / "estimate" / run / "report.json").read_text())
    return {
        "run": run,
        "grid_points": report["num_grid_points"],
        "fitted_points": report["points"]["fitted"],
        "photos_used": report["num_photos_used"],
        "lambda": report["lambda_used"],
        "bytes_color": report["bytes_color_arrays"],
        "bytes_file": report["bytes_file"],
        "psnr_union_db": report.get("psnr_union_db"),
        "compression_ratio": report["compression_ratio"],
        "psnr_heldout_db": report["psnr_heldout_db"],
        "psnr_truth_db": report["psnr_truth_db"],
        "fit_s": report["seconds"]["fit_s"],
        "total_s": report["seconds"]["total_s"],
        "gather": report.get("gather_cache", "off"),
        "peak_rss_mb": round(peak_kb / 1024),
    }


def _csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as CSV, the first row's keys as the header (fields quoted where needed:
    labels may hold commas)."""
    import csv

    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tests.bench.bench_register import _machine_note

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, key, name in (
        (axes[0], "bytes_color", "colour bytes as stored"),
        # The method's own time: the gather before it is the same for every method and
        # shared (the first run stores it, the others reuse it).
        (axes[1], "fit_s", "fit time (s; 0.1 shown for 0): the method's own work"),
    ):
        for r in rows:
            family = r["label"].split()[0]
            colour = {"median": "grey", "fair": "black", "fq": "tab:blue", "pfa": "tab:orange",
                      "hybrid": "tab:green"}[family]  # fmt: skip
            x = max(r[key], 0.1)
            ax.scatter(x, r["psnr_truth_db"], color=colour, s=40)
            ax.scatter(x, r["psnr_heldout_db"], facecolors="none", edgecolors=colour, s=40)
            ax.annotate(r["label"], (x, r["psnr_truth_db"]), xytext=(4, 3),
                        textcoords="offset points", fontsize=7)  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel("PSNR (dB): vs exact radiance (filled), vs held-out photos (hollow)")
        ax.grid(alpha=0.3)
    fig.suptitle("Surface light field estimation, simulated gantry, true geometry")
    fig.text(0.01, 0.01, f"measured on {_machine_note()}", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _print(title: str, rows: list[dict], keys: list[str]) -> None:
    print(f"\n{title}")
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(str(r[k]) for k in keys), flush=True)


def run(out: Path) -> dict:
    import shutil

    from estimate._gather_cache import FOLDER

    work = out / "work"
    gantry = _capture(work / "gantry")
    diffuse = _capture(
        work / "diffuse",
        width="320", height="240", fx="700.0", fy="700.0", cx="159.5", cy="119.5",
        num_shots="60", specular="0.0",
    )  # fmt: skip
    # The first run of each geometry and photo set gathers (column gather: "stored"), the
    # others reuse it ("reused"): their fit_s is the method's, their total_s without the
    # gather. A cache left by an earlier bench is dropped, so that first run is cold.
    shutil.rmtree(gantry / "estimate" / FOLDER, ignore_errors=True)
    keys = ["label", "bytes_color", "compression_ratio", "psnr_heldout_db", "psnr_truth_db",
            "lambda", "fit_s", "total_s", "gather", "peak_rss_mb"]  # fmt: skip

    methods = []
    for label, args in METHOD_RUNS:
        methods.append({"label": label, **_estimate(gantry, args)})
        _print("methods (so far)", methods[-1:], keys)
    _csv(out / "estimate.csv", methods)
    _plot(methods, out / "estimate.png")

    fig4 = []
    for cone in FIG4_CONES_DEG:  # cone by cone: both methods use the cone's gather
        for method, dim in (("fair", "2"), ("pfa", "3")):
            args = ["--method", method, "--dim", dim, "--heldout-shots", str(FIG4_SHOT),
                    "--exclude-within", str(cone)]  # fmt: skip
            row = _estimate(gantry, args)
            fig4.append({"label": f"{method} cone {cone}", "cone_deg": cone, **row})
    _csv(out / "estimate_fig4.csv", fig4)

    skip = []
    for method in ("fair", "pfa"):
        for label, extra in (("skip", []), ("no skip", ["--diffuse-rms", "0"])):
            # Cold runs: the skip's saving in the gather and the fit both show.
            row = _estimate(diffuse, ["--method", method, *extra], cache=False)
            skip.append({"label": f"{method} {label}", **row})
    _csv(out / "estimate_skip.csv", skip)

    # Cold runs in one process (--workers 1): the peak with the photos, the gather and
    # the fit all in it (elsewhere the pool's workers hold the chunks and are not counted).
    one = ["--method", "pfa", "--workers", "1"]
    memory = [
        {"label": "pfa q2 spacing 2 px", **_estimate(gantry, [*one, "--spacing-px", "2"],
                                                     cache=False)},
        {"label": "pfa q2 1 px", **_estimate(gantry, one, cache=False)},
    ]  # fmt: skip
    _csv(out / "estimate_memory.csv", memory)

    _print("methods, simulated gantry, true geometry", methods, keys)
    _print(f"Fig. 4: shot {FIG4_SHOT} held out, photos within the cone removed", fig4,
           ["label", "photos_used", "psnr_heldout_db", "psnr_truth_db"])  # fmt: skip
    _print("diffuse material: the median-only path", skip, keys)
    _print("memory against grid points", memory, ["label", "grid_points", "peak_rss_mb",
                                                   "total_s"])  # fmt: skip
    return {"benchmark": "estimate", "methods": methods, "fig4": fig4, "skip": skip,
            "memory": memory}  # fmt: skip
