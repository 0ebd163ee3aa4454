"""``make demo``'s estimate, side by side with the default the compact file replaced.

The session is ``make demo``'s: ``rigs/sim.toml`` captured with its range scans (shared
with ``bench_cameras``), registered, merged, its base mesh built and its photos' poses
refined at the defaults, so the light field is estimated on the session's own geometry
as a user gets it. Then, alternately and ``REPEATS`` times each, in child processes (one
BLAS thread):

- ``default``: ``slf-estimate SESSION`` as shipped;
- ``before``: PFA q = 2 at s = 3, the default before the compact file and the measured
  front (``--method pfa --dim 2 --subdivision 3``).

Both reuse one gather (the first run stores it; the geometry, photos and grid are the
same), so the seconds are the estimate as a user reruns it. Alternating the two keeps
the machine's drift out of their ratio; the median of each is reported.

Writes ``demo.csv`` (every run) and ``demo.md`` (the README's table): file bytes, ratio
to the photos, held-out PSNR over the union of masks (photo mask from the backdrop, and
the simulator's true outline), coverage, median seconds and their ratio.
"""

from __future__ import annotations

import statistics
from pathlib import Path

REPEATS = 3
RUNS = [("default", []), ("before", ["--method", "pfa", "--dim", "2", "--subdivision", "3"])]


def _row(label: str, session: Path, args: list[str], repeat: int) -> dict:
    import json

    from tests.bench.bench_estimate import _estimate

    out = _estimate(session, args, geometry="reconstruct")
    report = json.loads((session / "estimate" / out["run"] / "report.json").read_text())
    return {
        "label": label, "run": out["run"], "repeat": repeat,
        "mb_file": report["bytes_file"] / 1e6,
        "ratio_to_photos": report["ratio_to_photos"],
        "psnr_union_db": report["psnr_union_db"],
        "coverage_pct": report["coverage_pct"],
        "psnr_union_true_outline_db": report.get("psnr_union_true_outline_db"),
        "coverage_true_outline_pct": report.get("coverage_true_outline_pct"),
        "fit_s": out["fit_s"], "total_s": out["total_s"],
    }  # fmt: skip


def _markdown(rows: list[dict]) -> str:
    median = {
        label: statistics.median(r["total_s"] for r in rows if r["label"] == label)
        for label, _ in RUNS
    }
    lines = [
        "| estimate | run | file MB | ratio to photos | union PSNR dB (photo mask) | "
        "coverage % | union PSNR dB (true outline) | coverage % (true outline) | "
        f"median s of {REPEATS} | x before |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, _ in RUNS:
        r = next(r for r in rows if r["label"] == label)
        lines.append(
            f"| {label} | {r['run']} | {r['mb_file']:.3f} | {r['ratio_to_photos']:.0f}:1 | "
            f"{r['psnr_union_db']:.2f} | {r['coverage_pct']:.2f} | "
            f"{r['psnr_union_true_outline_db']:.2f} | {r['coverage_true_outline_pct']:.2f} | "
            f"{median[label]:.1f} | {median[label] / median['before']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def run(out: Path) -> dict:
    from capture import Session
    from reconstruct._stages import run_basemesh, run_cameras
    from tests.bench.bench_cameras import _session
    from tests.bench.bench_estimate import _csv, _estimate, _print

    folder = _session(out / "work" / "gantry-scans")
    session = Session.open(folder)
    run_basemesh(session)  # the defaults; skipped when up to date
    run_cameras(session)
    _estimate(folder, [], geometry="reconstruct")  # stores the gather
    rows = []
    for repeat in range(REPEATS):
        for label, args in RUNS:
            rows.append(_row(label, folder, args, repeat))
            _print("demo (so far)", rows[-1:], list(rows[-1]))
    _csv(out / "demo.csv", rows)
    (out / "demo.md").write_text(_markdown(rows))
    print("\n" + _markdown(rows), flush=True)
    return {"benchmark": "demo", "rows": rows}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench-results"))
    run(parser.parse_args().out)
