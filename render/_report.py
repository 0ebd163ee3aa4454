"""The session report: ``SESSION/report.html``, one page a person reads in a browser
without a server (``slf-render SESSION report``).

It reads what the stages wrote (the manifest, ``registration.json``, ``cameras.json``,
each estimate's ``report.json``, each render's ``render.json``) and says, per stage, in
plain words what came out and what did not: photos that could not be placed and why,
surface no scan or photo saw, the held-out quality of each light field and its size. It
shows the contact sheet with the failed photos marked, the photo | render | difference
sheets, the estimates' quality against their size, and the registration's residuals.
Images are files in ``SESSION/report/`` and the session's own folders, linked by
relative paths, so the page opens from the file system. Nothing here changes a result.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture import Session, atomic_write_bytes, atomic_write_text, contact_sheet
from capture.layout import CAMERAS, REGISTRATION, SCANS, SHOTS
from rigs import ImageError, read_image

from ._scene import RenderError

__all__ = ["Verdict", "session_verdicts", "write_report"]

REPORT = "report.html"
ASSETS = "report"


@dataclass
class Verdict:
    """One stage's lines: ``level`` "ok", "warn" (worth a look) or "missing" (not run)."""

    stage: str
    level: str
    lines: list[str] = field(default_factory=list)


def _load(path: Path):
    """A JSON document, or None when it is missing or damaged (the report says so)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _records(path: Path) -> list[dict]:
    out = []
    try:
        text = path.read_text()
    except OSError:
        return out
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue  # a torn last line: a crash's leftover, as the stages read it
    return out


def session_verdicts(session: Session) -> list[Verdict]:
    """The report's verdict per stage, from the session's files."""
    out = [_capture(session), _register(session), _merge(session), _cameras(session)]
    out += _estimates(session)
    return [v for v in out if v is not None]


def _capture(session: Session) -> Verdict:
    shots, scans = _records(session.path(SHOTS)), _records(session.path(SCANS))
    if not shots and not scans:
        return Verdict("capture", "missing", ["no photos or scans yet: run slf-capture"])
    imported = any("source" in r or "source_name" in r for r in shots + scans)
    how = "imported" if imported else "captured"
    return Verdict("capture", "ok", [f"{len(shots)} photos and {len(scans)} range scans {how}"])


def _register(session: Session) -> Verdict | None:
    doc = _load(session.path(REGISTRATION))
    if doc is None:
        if session.path(SCANS).exists():
            return Verdict("register", "missing", ["scans not registered yet: run slf-reconstruct"])
        return None
    scans = doc.get("scans", [])
    ok = [s for s in scans if s.get("world_from_scan") is not None]
    failed = [s["file"] for s in scans if s.get("world_from_scan") is None]
    ill = [s["file"] for s in scans if str(s.get("status", "")).startswith("ill-posed")]
    rms = [s["inlier_rmse_m"] for s in ok if s.get("inlier_rmse_m") is not None]
    lines = [
        f"{len(ok)} of {len(scans)} scans registered"
        + (f", median inlier RMS {1000 * float(np.median(rms)):.2f} mm" if rms else "")
    ]
    if failed:
        lines.append(f"not placed, left out of the merge: {', '.join(failed)}")
    if ill:
        lines.append(
            f"placed, but a direction of the pose is not fixed by the shape: {', '.join(ill)}"
        )
    return Verdict("register", "warn" if failed or ill else "ok", lines)


def _merge(session: Session) -> Verdict | None:
    record = session.stage_record("merge")
    if record is None or record.get("status") != "ok":
        return None
    s = record.get("summary", {})
    filled = s.get("filled_area_pct")
    lines = [
        f"{s.get('scans_merged')} scans merged into {s.get('faces')} faces "
        f"(voxel {s.get('voxel_mm')} mm)"
    ]
    level = "ok"
    if filled:
        lines.append(
            f"{filled} % of the surface no scan saw, closed by volumetric diffusion: the "
            "shape there is a smooth guess (often under the object and in concavities)"
        )
        level = "warn" if filled > 10 else "ok"
    basemesh = session.stage_record("basemesh")
    if basemesh and basemesh.get("status") == "ok":
        b = basemesh.get("summary", {})
        lines.append(
            f"base mesh {b.get('base_faces')} faces, {b.get('levels')} levels "
            f"({b.get('finest_faces')} faces), {b.get('mean_two_sided_mm')} mm mean "
            "from the merged surface"
        )
    return Verdict("merge, base mesh", level, lines)


def _cameras(session: Session) -> Verdict | None:
    doc = _load(session.path(CAMERAS))
    if doc is None:
        if session.path(SHOTS).exists():
            return Verdict("cameras", "missing", ["photos not placed yet: run slf-reconstruct"])
        return None
    shots = doc.get("shots", [])
    failed = [s for s in shots if s.get("status") != "ok"]
    rms = [
        s["reprojection_rms_px"]
        for s in shots
        if s.get("status") == "ok" and s.get("reprojection_rms_px") is not None
    ]
    lines = [
        f"{len(shots) - len(failed)} of {len(shots)} photos placed ({doc.get('mode')} mode)"
        + (f", median reprojection {float(np.median(rms)):.2f} px" if rms else "")
    ]
    for s in failed[:12]:
        lines.append(f"{s.get('image')}: {s.get('status')}")
    if len(failed) > 12:
        lines.append(f"... and {len(failed) - 12} more (reconstruct/cameras.json)")
    if failed:
        lines.append("photos not placed are left out of the estimate (marked on the contact sheet)")
    for weak in doc.get("weakly_pinned", []) or []:
        lines.append(f"weakly pinned: {weak}")
    level = "warn" if failed or doc.get("weakly_pinned") else "ok"
    return Verdict("cameras", level, lines)


def _estimate_runs(session: Session) -> list[tuple[str, dict]]:
    runs = []
    for path in sorted(session.path("estimate").glob("*/report.json")):
        report = _load(path)
        if isinstance(report, dict):
            runs.append((path.parent.name, report))
    return runs


def _estimates(session: Session) -> list[Verdict]:
    runs = _estimate_runs(session)
    if not runs:
        if session.path(CAMERAS).exists():
            return [Verdict("estimate", "missing", ["no light field yet: run slf-estimate"])]
        return []
    return [_estimate(name, r) for name, r in runs]


def _estimate(name: str, r: dict) -> Verdict:
    points = r.get("points", {})
    n = max(int(r.get("num_grid_points", 0)), 1)
    unseen = int(points.get("unseen", 0))
    size = r.get("bytes_file")
    lines = (
        [
            f"{size / 1e6:.2f} MB ({r.get('ratio_to_photos')}:1 against the "
            f"{r.get('num_photos_used')} photos used), {n} grid points"
        ]
        if size
        else []
    )
    union, coverage = r.get("psnr_union_db"), r.get("coverage_pct")
    level = "ok"
    if union is not None:
        rms = r.get("rms_heldout")
        lines.append(
            f"on {r.get('num_heldout_rendered')} photos it did not use: {union} dB over the "
            f"union of the photo's and the render's object, {coverage} % of the object's "
            f"pixels covered" + (f"; RMS {rms} of 255 grey levels inside the object" if rms else "")
        )
        if coverage is not None and coverage < 98:
            level = "warn"
            lines.append(
                f"{100 - coverage:.1f} % of the object in the held-out photos is "
                "missing from the render: the mesh lacks part of the object"
            )
    else:
        lines.append("no held-out photo scored (heldout_every 0)")
    seen = r.get("heldout_seen_by_geometry") or []
    if seen:
        level = "warn"
        lines.append(
            f"the surface was made from {len(seen)} of these photos (photo-mesh used shots "
            f"{', '.join(map(str, seen))}): their scores flatter the model"
        )
    lines += _noise_floor(r)
    if unseen:
        pct = 100.0 * unseen / n
        filled = int(points.get("filled", 0))
        lines.append(
            f"{pct:.1f} % of the surface no photo saw"
            + (", filled from its neighbours (a guess)" if filled else ", left black")
        )
        level = "warn" if pct > 25 else level
    diffuse = int(points.get("diffuse_median_only", 0))
    if diffuse:
        lines.append(
            f"{100.0 * diffuse / n:.0f} % of the points store their median only "
            "(no view dependence above the noise)"
        )
    return Verdict(f"estimate {name}", level, lines)


def _noise_floor(r: dict) -> list[str]:
    """What the held-out PSNR means against the photos' own noise."""
    lines = []
    ceiling, sigma, held = (
        r.get("psnr_noise_ceiling_db"),
        r.get("noise_sigma8"),
        r.get("psnr_heldout_db"),
    )
    if ceiling is not None and held is not None:
        # The estimate counts texture as noise: an upper bound on the noise, so a lower
        # bound on what a perfect render would score.
        gap = ceiling - held
        lines.append(
            f"the photos' own noise is at most about {sigma:.1f} grey levels: a perfect render "
            f"would score at least {ceiling:.1f} dB against them"
            + (
                f"; this field is {gap:.1f} dB below that, the model's error (geometry, "
                "poses, the fit), not the photos'"
                if gap > 1.0
                else "; this field is at that floor"
            )
        )
    if r.get("psnr_truth_db") is not None:
        lines.append(f"against the simulator's exact, noise-free image: {r['psnr_truth_db']} dB")
    return lines


def _failed_shots(session: Session) -> set[int]:
    doc = _load(session.path(CAMERAS)) or {}
    return {int(s["index"]) for s in doc.get("shots", []) if s.get("status") != "ok"}


def _marked_contact_sheet(session: Session, out: Path) -> str | None:
    """The photos tiled, each failed photo framed in red and labelled; its path."""
    import cv2

    shots = _records(session.path(SHOTS))
    if not shots:
        return None
    failed = _failed_shots(session)
    thumbs, labels = [], []
    for r in shots:
        try:
            image = read_image(session.path(r["image"]), cv2.IMREAD_COLOR)
        except ImageError:
            continue  # the photos' own stages name a damaged one; the sheet goes on
        image = image[:, :, ::-1].copy()
        if int(r["index"]) in failed:
            t = max(2, image.shape[1] // 40)
            red = np.array([220, 30, 30], np.uint8)
            image[:t] = image[-t:] = red
            image[:, :t] = image[:, -t:] = red
        thumbs.append(image)
        labels.append(f"{r['index']}" + (" failed" if int(r["index"]) in failed else ""))
    if not thumbs or len({t.shape for t in thumbs}) != 1:
        return None
    sheet = contact_sheet(thumbs, labels)
    ok, data = cv2.imencode(".png", sheet[:, :, ::-1])
    if not ok:
        return None
    atomic_write_bytes(out, data.tobytes())
    return f"{ASSETS}/{out.name}"


def _front_svg(runs: list[tuple[str, dict]]) -> str:
    """Held-out PSNR (union) against file size, one dot per estimate."""
    points = [
        (r["bytes_file"] / 1e6, r["psnr_union_db"], name)
        for name, r in runs
        if r.get("bytes_file") and r.get("psnr_union_db") is not None
    ]
    if not points:
        return "<p>No scored estimate yet.</p>"
    w, h, pad = 560, 320, 48
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    x0, x1 = min(xs) * 0.9, max(xs) * 1.1
    y0, y1 = min(ys) - 1.0, max(ys) + 1.0

    def sx(x):
        return pad + (x - x0) / (x1 - x0) * (w - 2 * pad)

    def sy(y):
        return h - pad - (y - y0) / (y1 - y0) * (h - 2 * pad)

    parts = [
        f'<svg width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" '
        'aria-label="held-out PSNR against file size">',
        f'<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="#888"/>',
        f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{h - pad}" stroke="#888"/>',
        f'<text x="{w / 2}" y="{h - 12}" text-anchor="middle">file, MB</text>',
        f'<text x="14" y="{h / 2}" transform="rotate(-90 14 {h / 2})" '
        'text-anchor="middle">held-out PSNR, dB</text>',
    ]
    for x in np.linspace(x0, x1, 4):
        parts.append(
            f'<text x="{sx(x):.0f}" y="{h - pad + 16}" text-anchor="middle">{x:.2f}</text>'
        )
    for y in np.linspace(y0, y1, 4):
        parts.append(f'<text x="{pad - 6}" y="{sy(y) + 4:.0f}" text-anchor="end">{y:.1f}</text>')
    for x, y, name in points:
        parts.append(
            f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="5" fill="#2a6fdb">'
            f"<title>{html.escape(name)}: {x:.3f} MB, {y} dB</title></circle>"
        )
        parts.append(
            f'<text x="{sx(x) + 8:.1f}" y="{sy(y) - 6:.1f}" font-size="11">'
            f"{html.escape(name)}</text>"
        )
    parts.append("</svg>")
    return "\n".join(parts)


def _sheets(session: Session) -> list[tuple[str, str]]:
    """(image path, caption) of every photo | render | difference sheet of the renders."""
    out = []
    for path in sorted(session.path("render").glob("*/render.json")):
        doc = _load(path)
        if not isinstance(doc, dict):
            continue
        for e in doc.get("images", []):
            if "sheet" in e and session.path(e["sheet"]).is_file():
                caption = (
                    f"{doc.get('run')}, shot {e.get('shot')}: {e.get('psnr_db')} dB over "
                    f"{e.get('pixels')} interior object pixels"
                )
                out.append((e["sheet"], caption))
    return out


def _table(head: list[str], rows: list[list]) -> str:
    cells = "".join(f"<th>{html.escape(str(c))}</th>" for c in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{cells}</tr></thead><tbody>{body}</tbody></table>"


STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; max-width: 1100px; margin: 2em auto;
       padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ddd; }
.verdict { border-left: 5px solid #3a3; padding: 0.3em 0.8em; margin: 0.6em 0; }
.verdict.warn { border-color: #d90; background: #fff8e6; }
.verdict.missing { border-color: #999; background: #f4f4f4; }
.verdict h3 { margin: 0.2em 0; font-size: 1.05em; }
.verdict ul { margin: 0.2em 0; padding-left: 1.2em; }
table { border-collapse: collapse; margin: 0.5em 0; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left; }
figure { margin: 1em 0; } img { max-width: 100%; border: 1px solid #ccc; }
figcaption { color: #555; font-size: 0.9em; }
"""


def report_html(session: Session, contact: str | None) -> str:
    """The page's text."""
    verdicts = session_verdicts(session)
    runs = _estimate_runs(session)
    parts = [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>slf session report: {html.escape(session.root.name)}</title>"
        f"<style>{STYLE}</style></head><body>",
        f"<h1>Session {html.escape(session.root.name)}</h1>",
        "<p>What each stage produced, from the session's own files. Amber: worth a "
        "look; grey: not run yet.</p>",
        "<h2>Verdict</h2>",
    ]
    for v in verdicts:
        items = "".join(f"<li>{html.escape(line)}</li>" for line in v.lines)
        parts.append(
            f"<div class='verdict {v.level}'><h3>{html.escape(v.stage)}</h3><ul>{items}</ul></div>"
        )
    if contact:
        parts += [
            "<h2>Photos</h2>",
            f"<figure><img src='{contact}' alt='contact sheet'>"
            "<figcaption>Every photo; those the cameras stage could not place are "
            "framed in red.</figcaption></figure>",
        ]
    sheets = _sheets(session)
    parts.append("<h2>Held-out photos against the light field</h2>")
    if sheets:
        parts.append(
            "<p>Each sheet: the photo, the light field rendered at its pose, and "
            "their difference four times brighter (the scale bar under it).</p>"
        )
        for src, caption in sheets:
            parts.append(
                f"<figure><img src='{html.escape(src)}' alt='{html.escape(caption)}'>"
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
    else:
        parts.append(
            "<p>No render yet: <code>slf-render SESSION</code> draws the held-out "
            "photos' sheets.</p>"
        )
    if runs:
        parts += ["<h2>Quality against size</h2>", _front_svg(runs)]
        rows = [
            [
                name,
                r.get("method"),
                f"{r['bytes_file'] / 1e6:.3f}" if r.get("bytes_file") else "",
                r.get("ratio_to_photos"),
                r.get("psnr_union_db"),
                r.get("coverage_pct"),
                r.get("psnr_truth_db") or "",
            ]
            for name, r in runs
        ]
        parts.append(
            _table(
                [
                    "run",
                    "method",
                    "photograph.slf, MB",
                    "ratio to photos",
                    "held-out PSNR (union), dB",
                    "coverage, %",
                    "PSNR against the exact image, dB",
                ],
                rows,
            )
        )
    reg = _load(session.path(REGISTRATION))
    if isinstance(reg, dict) and reg.get("scans"):
        rows = [
            [
                s.get("file"),
                s.get("status"),
                s.get("fitness"),
                "" if s.get("inlier_rmse_m") is None else f"{1000 * s['inlier_rmse_m']:.3f}",
            ]
            for s in reg["scans"]
        ]
        parts += [
            "<h2>Registration residuals</h2>",
            _table(["scan", "status", "overlap (fitness)", "inlier RMS, mm"], rows),
        ]
    parts += ["<h2>Files</h2>", _table(["file", "MB"], _file_sizes(session))]
    # Marks the page once every image has loaded (or failed): the tests read it back.
    parts.append(
        "<script>window.addEventListener('load', () => { const imgs = [...document.images];"
        " const bad = imgs.filter(i => !i.complete || i.naturalWidth === 0).length;"
        " document.body.dataset.images = imgs.length + ' loaded ' + (imgs.length - bad)"
        " + ' failed ' + bad; });</script>"
    )
    parts.append("</body></html>")
    return "\n".join(parts)


def _file_sizes(session: Session) -> list[list]:
    rows = []
    images = (
        list(session.path("capture/images").glob("*"))
        if session.path("capture/images").is_dir()
        else []
    )
    if images:
        total = sum(p.stat().st_size for p in images)
        rows.append([f"capture/images/ ({len(images)} photos)", f"{total / 1e6:.1f}"])
    for rel in ("reconstruct/merged.ply", "reconstruct/subdiv.npz"):
        if session.path(rel).is_file():
            rows.append([rel, f"{session.path(rel).stat().st_size / 1e6:.1f}"])
    for path in sorted(session.path("estimate").glob("*/photograph.slf")):
        rows.append([str(path.relative_to(session.root)), f"{path.stat().st_size / 1e6:.3f}"])
    return rows


def write_report(session: Session) -> Path:
    """Write ``SESSION/report.html`` (and its images in ``SESSION/report/``); its path."""
    if not session.root.is_dir():
        raise RenderError(f"{session.root}: not a session folder")
    assets = session.path(ASSETS)
    assets.mkdir(exist_ok=True)
    contact = _marked_contact_sheet(session, assets / "contact-sheet.png")
    path = session.path(REPORT)
    atomic_write_text(path, report_html(session, contact))
    return path
