"""``bench-results/index.html``: one page showing every benchmark's figures, tables and
plots, the machine each ran on, and the paper's reference figures beside ours.

Built from the ``bench_*.json`` files ``make bench`` writes (so it can be rebuilt
without rerunning anything: ``python -m tests.bench._report bench-results``). Pure
formatting: it never measures.
"""

from __future__ import annotations

import html
import json
import sys
import time
from pathlib import Path

# Wood et al. 2000 (PAPER.md Sec. 4.7 and Fig. 9) and where our figure comes from:
# (quantity, paper, benchmark, how to read ours from its JSON).
PAPER_ROWS = [
    ("PFA q = 2 colour bytes (fish / elephant)", "1.7 MB / 3.7 MB", "bench_estimate",
     lambda d: _method(d, "pfa q2", "bytes_color", 1e-6, "MB")),
    ("PFA q = 2 compression against the faired field", "more than 70:1", "bench_estimate",
     lambda d: _method(d, "pfa q2", "compression_ratio", 1, ":1")),
    ("FQ 1024 colour bytes (fish)", "2.7 MB", "bench_estimate",
     lambda d: _method(d, "fq 1024", "bytes_color", 1e-6, "MB")),
    ("PFA q = 5 colour bytes (fish)", "2.3 MB", "bench_estimate",
     lambda d: _method(d, "pfa q5", "bytes_color", 1e-6, "MB")),
    ("Fig. 9 uniform r = 4: pass 1 (false colour)", "0.36 s (102,400 faces)", "bench_slf_render",
     lambda d: f"{d['closeup']['uniform_pass1_ms_median']} ms ({d['closeup']['uniform_faces']:,} "
     "faces, close-up)"),
    ("Fig. 9 LOD: pass 1 (false colour)", "0.07 s (5,823 faces)", "bench_slf_render",
     lambda d: f"{d['closeup']['lod_pass1_ms_median']} ms ({d['closeup']['lod_faces_median']:,} "
     "faces, close-up)"),
    ("Fig. 9 uniform r = 4: whole frame", "0.59 s", "bench_slf_render",
     lambda d: f"{_row(d['rows'], 'pfa q2')['frame_ms']} ms (PFA q = 2, 640 x 480 orbit)"),
    ("Fig. 9 LOD: whole frame", "0.31 s", "bench_slf_render",
     lambda d: f"{_row(d['rows'], 'pfa q2')['lod_frame_ms']} ms (PFA q = 2, 640 x 480 orbit)"),
]  # fmt: skip


# Plots a benchmark writes whose names do not start with its own.
PLOTS = {"bench_register": ["merge"]}


def _row(rows: list, label: str) -> dict:
    for row in rows:
        if row.get("label") == label:
            return row
    raise KeyError(label)


def _method(doc: dict, label: str, key: str, scale: float, unit: str) -> str:
    value = _row(doc["methods"], label)[key] * scale
    return f"{value:.2f} {unit}" if unit == "MB" else f"{value:.0f}{unit}"


def _cell(value) -> str:
    if isinstance(value, list):
        text = ", ".join(str(v) for v in value[:12]) + (" ..." if len(value) > 12 else "")
        return html.escape(f"[{text}]")
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape(str(value))


def _table(rows: list) -> str:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = "".join(
        "<tr>" + "".join(f"<td>{_cell(row.get(k, ''))}</td>" for k in keys) + "</tr>"
        for row in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _machine(info: dict | None) -> str:
    if not info:
        return "<p class=m>machine: not recorded</p>"
    return (
        f"<p class=m>measured on {html.escape(str(info.get('cpu')))}, {info.get('cores')} "
        f"cores, Python {info.get('python')}, numpy {info.get('numpy')}</p>"
    )


def _runs(docs: dict) -> str:
    """How long each benchmark took and which code it measured."""
    rows = []
    for name, doc in docs.items():
        run = doc.get("run") or {}
        rows.append({"benchmark": name, "seconds": run.get("seconds", "not recorded"),
                     "finished": run.get("finished", ""), "code": run.get("code", "")})  # fmt: skip
    codes = {r["code"] for r in rows}
    total = sum(r["seconds"] for r in rows if isinstance(r["seconds"], (int, float)))
    note = (
        "all measured on the same code"
        if len(codes) == 1 and "" not in codes
        else "<b>measured on different versions of the code</b> (see the code column)"
    )
    return (
        f"<h2>Runs</h2><p>{len(rows)} benchmarks, {total / 3600:.2f} hours in all; {note}.</p>"
        + (_table(rows) if rows else "")
    )


def build(folder: Path) -> Path:
    """Write ``folder/index.html`` from the ``bench_*.json`` there; returns its path."""
    docs = {}
    for path in sorted(folder.glob("bench_*.json")):
        try:
            docs[path.stem] = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            docs[path.stem] = {"error": f"{path}: not valid JSON ({exc})"}
    parts = [
        "<!doctype html><meta charset=utf-8><title>Surface light fields: benchmarks</title>",
        "<style>body{font:14px sans-serif;max-width:1200px;margin:2em auto}"
        "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;"
        "padding:2px 6px;text-align:right}th{background:#eee}.m{color:#666}"
        "img{max-width:100%}</style>",
        "<h1>Surface light fields: benchmarks</h1>",
        f"<p>Built {time.strftime('%Y-%m-%d %H:%M')} from the bench_*.json files in this "
        "folder (<code>make bench</code>). Benchmarks measure; tests assert.</p>",
        _runs(docs),
        "<h2>The paper's figures beside ours</h2>",
        "<p>Wood et al. 2000 (fish and elephant, real photos; a 450 MHz Pentium III) against "
        "this pipeline on the default simulated object (256,000 finest faces, 640 x 480); "
        "the objects differ, so read the bytes as orders of magnitude.</p>",
    ]
    rows = []
    for quantity, paper, bench, ours in PAPER_ROWS:
        try:
            value = ours(docs[bench]) if bench in docs else f"not run ({bench})"
        except (KeyError, TypeError, IndexError) as exc:
            value = f"not in {bench}.json ({exc})"
        rows.append({"quantity": quantity, "paper": paper, "ours": value})
    parts.append(_table(rows))
    for name, doc in docs.items():
        parts.append(f"<h2 id={name}>{html.escape(name)}</h2>")
        parts.append(_machine(doc.get("machine")))
        scalars = {k: v for k, v in doc.items()
                   if k != "machine" and not (isinstance(v, list) and v and isinstance(v[0], dict))
                   and not isinstance(v, dict)}  # fmt: skip
        if scalars:
            parts.append(_table([scalars]))
        for key, value in doc.items():
            if key == "machine":
                continue
            if isinstance(value, dict):
                parts.append(f"<h3>{html.escape(key)}</h3>" + _table([value]))
            elif isinstance(value, list) and value and isinstance(value[0], dict):
                parts.append(f"<h3>{html.escape(key)}</h3>" + _table(value))
        prefixes = (name.removeprefix("bench_").split("_")[0], *PLOTS.get(name, []))
        for png in sorted(folder.glob("*.png")):
            if png.stem.startswith(prefixes):
                parts.append(f"<p><img src='{html.escape(png.name)}' alt='{png.stem}'></p>")
    out = folder / "index.html"
    out.write_text("\n".join(parts) + "\n")
    return out


if __name__ == "__main__":
    print(build(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-results")))
