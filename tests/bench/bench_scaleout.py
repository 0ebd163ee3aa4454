"""Scale-out of the estimate stage: its per-chunk tasks on 1 and 2 workers.

The default gantry session of ``bench_estimate`` (``rigs/sim.toml``: 120 photos at
640 x 480, true geometry, 562,308 grid points), PFA q = 2 at its default lambda, each run
``slf-estimate SESSION --geometry ground-truth --method pfa --dim 2 --force`` in its own
process (one BLAS thread) with

- ``--workers 1`` (in-process) and ``--workers 2`` (a local process pool);
- ``--scheduler ADDRESS`` of a Dask ``LocalCluster`` on 127.0.0.1 started here with 1
  and with 2 worker processes (one thread each), a fresh cluster per run (so each run
  pays its workers' imports, as the pool does).

The tasks are the data lumispheres (gather, median removal, skip test; ``gather_s``)
and the projection onto the trained prototypes (``project_s``); the rest (grid, depth
images, the training fit, the report) runs in the main process either way. Writes
``scaleout.csv``: seconds per phase, the CPU seconds inside the tasks and their share of
the workers' time in the chunked phases (``workers_busy``: below 1 when workers wait for
a core, start up or idle), the speed-up of each run's total and of its chunked phases
over the same executor with one worker, and the 1-minute load average when the run
started (the machine is shared; the figures move with it).

Each configuration runs ``SLF_BENCH_SCALEOUT_REPEATS`` times (default 2), the four
interleaved, and its fastest run is kept (other work on a shared machine only ever slows
a run down). ``SLF_BENCH_SCALEOUT_SPACING=2`` runs at 2 px grid spacing instead
(157,382 grid points, about 3.6 times fewer: a shorter look).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tests.bench.bench_estimate import _capture, _csv, _estimate, _print

PHASES = ["geometry_s", "grid_s", "share_s", "gather_s", "train_s", "project_s", "fit_s",
          "report_s", "total_s"]  # fmt: skip


def _run(session: Path, extra: list[str], spacing: str) -> dict:
    args = ["--method", "pfa", "--dim", "2", *extra]
    if spacing != "1":
        args += ["--spacing-px", spacing]
    load = round(os.getloadavg()[0], 2)
    row = _estimate(session, args, cache=False)  # every run gathers: that is what scales
    report = json.loads((session / "estimate" / row["run"] / "report.json").read_text())
    seconds = report["seconds"]
    executor = report["executor"]
    task_cpu = round(sum(executor["task_cpu_s"].values()), 1)
    chunked_wall = executor["workers"] * (seconds["gather_s"] + seconds["project_s"])
    return {
        "executor": executor["kind"],
        "workers": executor["workers"],
        **{k: seconds.get(k, 0.0) for k in PHASES},
        # CPU seconds in the tasks, and their share of the workers' time in those phases.
        "task_cpu_s": task_cpu,
        "workers_busy": round(task_cpu / max(chunked_wall, 1e-9), 2),
        "psnr_heldout_db": row["psnr_heldout_db"],
        "grid_points": row["grid_points"],
        "peak_rss_mb": row["peak_rss_mb"],
        "load_avg_1min": load,
    }


def _dask_run(session: Path, workers: int, spacing: str) -> dict:
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        host="127.0.0.1",
        processes=True,
        dashboard_address=None,
    ) as cluster:
        return _run(session, ["--scheduler", cluster.scheduler_address], spacing)


def run(out: Path) -> dict:
    import dask

    session = _capture(out / "work" / "gantry")
    spacing = os.environ.get("SLF_BENCH_SCALEOUT_SPACING", "1")
    repeats = int(os.environ.get("SLF_BENCH_SCALEOUT_REPEATS", "2"))
    configs = [(kind, workers) for kind in ("local", "dask") for workers in (1, 2)]
    best: dict[str, dict] = {}
    for repeat in range(repeats):
        for kind, workers in configs:
            label = f"{kind} {workers}"
            if kind == "local":
                row = _run(session, ["--workers", str(workers)], spacing)
            else:
                row = _dask_run(session, workers, spacing)
            row = {"label": label, **row, "repeat": repeat}
            _print("scale-out (so far)", [row], ["label", "repeat", "gather_s", "project_s",
                                                 "total_s", "load_avg_1min"])  # fmt: skip
            if label not in best or row["total_s"] < best[label]["total_s"]:
                best[label] = row
    rows = [best[f"{kind} {workers}"] for kind, workers in configs]
    for r in rows:
        one = next(b for b in rows if b["label"].split()[0] == r["label"].split()[0]
                   and b["workers"] == 1)  # fmt: skip
        chunked = r["gather_s"] + r["project_s"]
        r["speedup_total"] = round(one["total_s"] / max(r["total_s"], 1e-9), 2)
        r["speedup_chunked"] = round((one["gather_s"] + one["project_s"]) / max(chunked, 1e-9), 2)
    _csv(out / "scaleout.csv", rows)
    _print("scale-out: PFA q2 on the gantry, seconds per phase", rows,
           ["label", "workers", "share_s", "gather_s", "train_s", "project_s", "report_s",
            "total_s", "task_cpu_s", "workers_busy", "speedup_total", "speedup_chunked",
            "load_avg_1min"])  # fmt: skip
    return {"benchmark": "scaleout", "spacing_px": float(spacing), "repeats": repeats,
            "dask": dask.__version__, "runs": rows}  # fmt: skip
