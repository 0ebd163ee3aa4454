"""The estimate's front: held-out PSNR over the union of masks against file bytes,
over method x q x s x codewords x lambda, on three simulated worlds.

Worlds (each captured once into ``bench-results/work/front-<world>/``, photos only, the
estimate on the true geometry and cameras, ``--geometry ground-truth``):

- ``gantry``: ``rigs/sim.toml`` as shipped (the default world, ``make demo``'s rig);
- ``turntable``: ``rigs/sim-turntable.toml`` as shipped;
- ``glossy``: the gantry with a sharper, stronger highlight (specular 0.9, roughness
  0.12 against 0.6 and 0.25).

Every run is one ``slf-estimate --force`` in its own process (``bench_estimate``'s child,
one BLAS thread). The runs of a world share one gather, and a first, discarded run
stores it, so every run's ``total_s`` is the estimate as a user reruns it with the
gather kept (``estimate/.gather/``); ``fit_s`` is the method's own part. The median-only
run gathers afresh (another diffuse threshold) and its ``total_s`` includes its gather.

A run is on the front of its world when no other run there has both a higher union
PSNR and a smaller file. ``default`` marks the run that matches ``slf-estimate``'s
defaults (read from its parser, so the mark follows the code).

Writes ``front.csv``, ``front.md`` (the README's table) and ``front.png`` (PSNR against
file MB, fit time as colour, the default ringed).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from tests.bench.bench_estimate import _capture, _csv, _estimate

WORLDS = {
    "gantry": ("sim.toml", {}),
    "turntable": ("sim-turntable.toml", {}),
    "glossy": ("sim.toml", {"specular": "0.9", "roughness": "0.12"}),
}
# (label, slf-estimate flags). s is the lumisphere's subdivision (3: 258 vertices, 4:
# 1026); l the thin-plate weight (each method's default where not given). Left out, as
# measured off the front on the gantry at two to five times the time: pointwise fairing
# (the uncompressed reference, 254 MB; bench_estimate has it), FQ 1024 at s = 3, FQ 256
# and PFA q = 5 at s = 4.
RUNS = [
    ("median only", ["--method", "pfa", "--diffuse-rms", "1e9"]),
    ("fq 256 s3", ["--method", "fq", "--codewords", "256", "--subdivision", "3"]),
    ("pfa q1 s3", ["--method", "pfa", "--dim", "1", "--subdivision", "3"]),
    ("pfa q2 s3", ["--method", "pfa", "--dim", "2", "--subdivision", "3"]),
    ("pfa q3 s3", ["--method", "pfa", "--dim", "3", "--subdivision", "3"]),
    ("pfa q1 s4", ["--method", "pfa", "--dim", "1", "--subdivision", "4"]),
    ("pfa q2 s4", ["--method", "pfa", "--dim", "2", "--subdivision", "4"]),
    ("pfa q3 s4", ["--method", "pfa", "--dim", "3", "--subdivision", "4"]),
    ("pfa q2 s4 l0.1", ["--method", "pfa", "--dim", "2", "--subdivision", "4", "--lambda", "0.1"]),
    ("pfa q2 s4 l1", ["--method", "pfa", "--dim", "2", "--subdivision", "4", "--lambda", "1"]),
    ("fq 64 s4", ["--method", "fq", "--codewords", "64", "--subdivision", "4"]),
    (
        "hybrid 8 x q1 s4",
        ["--method", "hybrid", "--codewords", "8", "--dim", "1", "--subdivision", "4"],
    ),  # fmt: skip
    *(
        (
            f"hybrid {k} x q1 s4 l0.3",
            [
                "--method",
                "hybrid",
                "--codewords",
                str(k),
                "--dim",
                "1",
                "--subdivision",
                "4",
                "--lambda",
                "0.3",
            ],
        )
        for k in (4, 3, 2)
    ),  # fmt: skip
]
KEYS = ["world", "label", "default", "front", "mb_file", "mb_geometry", "mb_color",
        "ratio_to_photos", "psnr_union_db", "coverage_pct", "psnr_heldout_db",
        "psnr_truth_db", "fit_s", "total_s"]  # fmt: skip


def _defaults() -> dict:
    """``slf-estimate``'s defaults of the flags the runs vary, as their text."""
    from estimate._cli import parser

    parsed = parser().parse_args(["session"])
    return {"--method": parsed.method, "--dim": str(parsed.dim),
            "--subdivision": str(parsed.subdivision)}  # fmt: skip


def _effective(args: list[str], defaults: dict) -> tuple:
    """The settings the flags ``args`` amount to: each method's own default codebook
    size and lambda filled in, the codebook size only for the methods that have one."""
    from estimate import DEFAULT_CODEWORDS, DEFAULT_DIFFUSE_RMS, DEFAULT_LAMBDA

    given = {**defaults, **dict(zip(args[::2], args[1::2], strict=True))}
    method = given["--method"]
    codewords = given.get("--codewords", DEFAULT_CODEWORDS.get(method))
    return (
        method,
        int(codewords) if method in ("fq", "hybrid") else None,
        int(given["--dim"]) if method in ("pfa", "hybrid") else None,
        int(given["--subdivision"]),
        float(given.get("--lambda", DEFAULT_LAMBDA[method])),
        float(given.get("--diffuse-rms", DEFAULT_DIFFUSE_RMS)),
    )


def _is_default(args: list[str], defaults: dict) -> bool:
    """Whether the flags ``args`` amount to ``slf-estimate``'s defaults."""
    return _effective(args, defaults) == _effective([], defaults)


def _mark_front(rows: list[dict]) -> None:
    for r in rows:
        r["front"] = not any(
            o is not r and o["psnr_union_db"] >= r["psnr_union_db"]
            and o["mb_file"] <= r["mb_file"]
            and (o["psnr_union_db"], -o["mb_file"]) != (r["psnr_union_db"], -r["mb_file"])
            for o in rows
        )  # fmt: skip


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tests.bench.bench_register import _machine_note

    worlds = list(dict.fromkeys(r["world"] for r in rows))
    fig, axes = plt.subplots(1, len(worlds), figsize=(6 * len(worlds), 5), squeeze=False)
    top = max(r["fit_s"] for r in rows) or 1.0
    for ax, world in zip(axes[0], worlds, strict=True):
        mine = [r for r in rows if r["world"] == world]
        dots = ax.scatter([r["mb_file"] for r in mine], [r["psnr_union_db"] for r in mine],
                          c=[r["fit_s"] for r in mine], cmap="viridis", vmin=0, vmax=top,
                          s=45, zorder=3)  # fmt: skip
        front = sorted((r for r in mine if r["front"]), key=lambda r: r["mb_file"])
        ax.plot([r["mb_file"] for r in front], [r["psnr_union_db"] for r in front],
                color="grey", lw=1, zorder=2)  # fmt: skip
        for r in mine:
            ax.annotate(r["label"], (r["mb_file"], r["psnr_union_db"]), xytext=(4, 3),
                        textcoords="offset points", fontsize=7)  # fmt: skip
            if r["default"]:
                ax.scatter(r["mb_file"], r["psnr_union_db"], s=220, facecolors="none",
                           edgecolors="red", lw=1.5, zorder=4,
                           label="slf-estimate default")  # fmt: skip
        ax.set_xlabel("photograph.slf (MB)")
        if ax is axes[0][0]:
            ax.set_ylabel("held-out PSNR over the union of masks (dB)")
        ax.set_title(f"{world} (true geometry)")
        ax.grid(alpha=0.3)
        if any(r["default"] for r in mine):
            ax.legend(loc="lower right", fontsize=8)
    fig.colorbar(dots, ax=axes[0].tolist(), label="fit seconds (gather reused)")
    fig.text(0.01, 0.01, f"measured on {_machine_note()}", fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _markdown(rows: list[dict]) -> str:
    head = ["world", "run", "file MB", "geometry / colour MB", "ratio to photos",
            "union PSNR dB", "coverage %", "fit s", "total s"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = r["label"] + (" **(default)**" if r["default"] else "")
        name += " (front)" if r["front"] else ""
        lines.append(
            f"| {r['world']} | {name} | {r['mb_file']:.3f} | {r['mb_geometry']:.3f} / "
            f"{r['mb_color']:.3f} | {r['ratio_to_photos']:.0f}:1 | {r['psnr_union_db']:.2f} "
            f"| {r['coverage_pct']:.2f} | {r['fit_s']:.1f} | {r['total_s']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _row(world: str, label: str, session: Path, args: list[str], defaults: dict) -> dict:
    import json

    out = _estimate(session, args)
    report = json.loads((session / "estimate" / out["run"] / "report.json").read_text())
    return {
        "world": world, "label": label, "default": _is_default(args, defaults),
        "front": False,
        "mb_file": report["bytes_file"] / 1e6,
        "mb_geometry": report["bytes_geometry"] / 1e6,
        "mb_color": report["bytes_color"] / 1e6,
        "ratio_to_photos": report["ratio_to_photos"],
        "psnr_union_db": report["psnr_union_db"], "coverage_pct": report["coverage_pct"],
        "psnr_heldout_db": out["psnr_heldout_db"], "psnr_truth_db": out["psnr_truth_db"],
        "fit_s": out["fit_s"], "total_s": out["total_s"], "run": out["run"],
    }  # fmt: skip


def run(out: Path, worlds: list[str] | None = None, labels: list[str] | None = None) -> dict:
    from estimate._gather_cache import FOLDER
    from tests.bench.bench_estimate import _print

    defaults = _defaults()
    rows = []
    for world in worlds or list(WORLDS):
        base, overrides = WORLDS[world]
        folder = out / "work" / f"front-{world}"
        session = _capture_world(folder, base, overrides)
        shutil.rmtree(session / "estimate" / FOLDER, ignore_errors=True)
        _estimate(session, ["--method", "pfa", "--dim", "1"])  # stores the gather
        mine = []
        for label, args in RUNS:
            if labels and label not in labels:
                continue
            mine.append(_row(world, label, session, args, defaults))
            _print("front (so far)", mine[-1:], KEYS)
        _mark_front(mine)
        rows += mine
        _csv(out / "front.csv", rows)
    (out / "front.md").write_text(_markdown(rows))
    _plot(rows, out / "front.png")
    _print("the front: file bytes against held-out PSNR over the union", rows, KEYS)
    return {"benchmark": "front", "defaults": {k: v for k, v in defaults.items() if v},
            "runs": rows}  # fmt: skip


def _capture_world(folder: Path, base: str, overrides: dict) -> Path:
    """``bench_estimate._capture`` for another shipped rig file than ``sim.toml``."""
    if base == "sim.toml":
        return _capture(folder, **overrides)
    from capture import CaptureConfig, run_capture
    from rigs import load_rig
    from tests.conftest import write_rig

    session = folder / "session"
    if not (session / "ground_truth" / "cameras.json").is_file():
        rig = write_rig(folder / "rigs", base, **overrides)
        print(f"capturing {session} ...", flush=True)
        run_capture(session, load_rig(rig), CaptureConfig(scans=False))
    return session


def redraw(out: Path) -> None:
    """``front.md`` and ``front.png`` again from ``front.csv``, the default marked as the
    code's parser gives it now (nothing is measured)."""
    import csv

    defaults, flags = _defaults(), dict(RUNS)
    with (out / "front.csv").open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for key in KEYS[4:]:
            r[key] = float(r[key])
        r["default"] = r["label"] in flags and _is_default(flags[r["label"]], defaults)
    for world in dict.fromkeys(r["world"] for r in rows):
        _mark_front([r for r in rows if r["world"] == world])
    (out / "front.md").write_text(_markdown(rows))
    _plot(rows, out / "front.png")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench-results"))
    parser.add_argument("--worlds", nargs="*", choices=list(WORLDS))
    parser.add_argument("--runs", nargs="*", help="labels of RUNS to run (default all)")
    parser.add_argument("--redraw", action="store_true", help="only redraw from front.csv")
    ns = parser.parse_args()
    redraw(ns.out) if ns.redraw else run(ns.out, ns.worlds, ns.runs)
