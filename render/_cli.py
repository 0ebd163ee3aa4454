"""``slf-render SESSION``: images, orbits and videos of an estimated surface light field
(Wood et al. 2000, Sec. 5), and photo | render | difference sheets at photo poses."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from capture import ProgressPrinter, Session, command

from ._views import ViewSpec, run_render

__all__ = ["main"]

PROG = "slf-render"


def _numbers(text: str, count: tuple[int, ...], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}") from None
    if len(values) not in count:
        raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}")
    return values


def _view(text: str) -> tuple[float, ...]:
    return _numbers(text, (2, 3), "AZ,EL[,DIST] (degrees, degrees, metres)")


def _size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, found {text!r}") from None
    if not (8 <= width <= 8192 and 8 <= height <= 8192):
        raise argparse.ArgumentTypeError(f"expected 8..8192 pixels a side, found {text!r}")
    return width, height


def _parser() -> argparse.ArgumentParser:
    p = command.make_parser(
        PROG,
        "Images, orbits and videos of an estimated surface light field (Wood et al. 2000, "
        "Sec. 5), and photo | render | difference sheets at photo poses.",
        epilog="slf-render SESSION edit [flags]: edit a light field into a new run instead "
        "(slf-render SESSION edit --help lists its flags).",
    )
    p.add_argument("session", help="session folder")
    p.add_argument("--slf", metavar="RUN", help="estimate/RUN/slf.npz (default: the newest)")
    p.add_argument(
        "--camera", type=int, action="append", default=[], metavar="SHOT",
        help="a photo's pose (repeatable); writes the render and a photo|render|diff sheet",
    )  # fmt: skip
    p.add_argument("--heldout", action="store_true", help="every held-out view of the report")
    p.add_argument("--view", type=_view, action="append", default=[], metavar="AZ,EL[,DIST]")
    p.add_argument("--orbit", type=int, default=0, metavar="N", help="N frames around the object")
    p.add_argument(
        "--elevation-deg", "--elevation", dest="elevation", type=float, default=20.0,
        help="orbit elevation (degrees)",
    )  # fmt: skip
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="image size")
    p.add_argument("--video", metavar="FILE.mp4", help="the orbit as a video (OpenCV, mp4v)")
    p.add_argument("--fps", type=float, default=30.0, help="video frame rate")
    p.add_argument(
        "--lod", action="store_true",
        help="view-dependent level of detail (Sec. 5.2) for --view and --orbit (photo poses "
        "stay on the uniform finest mesh, so their PSNR is the report's)",
    )  # fmt: skip
    p.add_argument(
        "--lod-tolerance-px", "--lod-tolerance", dest="lod_tolerance", type=float,
        default=0.5, metavar="PX",
        help="LOD screen-space error tolerance, pixels (0.4 of it at the silhouette)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="render again even if up to date")
    return p


def _edit_parser() -> argparse.ArgumentParser:
    p = command.make_parser(
        f"{PROG} SESSION edit", "Edit a light field into a new run (the original is never "
        "changed).",
    )  # fmt: skip
    p.add_argument("session", help="session folder")
    p.add_argument("--slf", metavar="RUN", help="estimate/RUN/slf.npz (default: the newest)")
    p.add_argument("--bias", type=float, metavar="B", help="Perlin bias, 0 < B < 1 (0.5: none)")
    p.add_argument(
        "--rotate-environment",
        type=lambda text: _numbers(text, (3,), "AX,AY,AZ (degrees)"),
        metavar="AX,AY,AZ",
        help="rotate the environment about the world's x, y, z axes (degrees)",
    )
    p.add_argument(
        "--keep-median",
        action="store_true",
        help="with --rotate-environment: leave the medians as photographed (the paper's "
        "edit; default: relight them by a fitted irradiance of the normal)",
    )
    p.add_argument(
        "--match-normals",
        action="store_true",
        help="with --rotate-environment, for an object of one material: each point takes "
        "the view-dependent part of the point whose normal is nearest R^T n",
    )
    p.add_argument(
        "--deform",
        metavar="bend:K|twist:K",
        help="bend or twist the geometry by K degrees over the object's height (z up)",
    )
    return p


def _edit(argv: list[str]) -> int:
    args = command.parse(_edit_parser(), argv)
    return command.run(PROG, lambda: _edit_run(args))


def _edit_run(args: argparse.Namespace) -> int:
    from ._edit import edit_session

    session = Session.open(args.session)
    new = edit_session(
        session,
        run=args.slf,
        bias_b=args.bias,
        rotate_deg=args.rotate_environment,
        relight_median=not args.keep_median,
        match_normals=args.match_normals,
        deform=args.deform,
    )
    print(f"edit: wrote {session.path('estimate/' + new + '/slf.npz')}; render it with "
          f"slf-render {args.session} --slf {new}")  # fmt: skip
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (``capture.command``: 0 ok, 1 error, 2 usage).

    ``slf-render SESSION edit ...`` edits instead of rendering."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command.limit_blas_threads()
    if len(argv) >= 2 and argv[1] == "edit":
        return _edit([argv[0], *argv[2:]])
    args = command.parse(_parser(), argv)
    if args.orbit < 0:
        return command.usage(PROG, f"--orbit: expected N >= 0, found {args.orbit}")
    spec = ViewSpec(
        cameras=tuple(args.camera),
        heldout=args.heldout or not (args.camera or args.view or args.orbit),
        views=tuple(args.view),
        orbit=args.orbit,
        elevation_deg=args.elevation,
        size=args.size,
        video=args.video,
        fps=args.fps,
        lod=args.lod,
        lod_tolerance_px=args.lod_tolerance,
    )
    return command.run(PROG, lambda: _render(args, spec))


def _render(args: argparse.Namespace, spec: ViewSpec) -> int:
    session = Session.open(args.session)
    result = run_render(
        session, spec, run=args.slf, force=args.force, progress=ProgressPrinter("render")
    )
    if result.status == "skipped":
        print(f"render: skipped, {result.reason}; --force renders again")
        return 0
    summary = json.loads(session.path(f"render/{result.summary['run']}/render.json").read_text())
    frames = summary["images"]
    p1 = sorted(e["pass1_ms"] for e in frames)[len(frames) // 2]
    p2 = sorted(e["pass2_ms"] for e in frames)[len(frames) // 2]
    shown = sorted(e["faces_shown"] for e in frames)[len(frames) // 2]
    lod = (
        f", LOD {sorted(e['lod_ms'] for e in frames)[len(frames) // 2]} ms"
        if summary["lod"]
        else ""
    )
    print(
        f"render: {len(frames)} images of {summary['run']} ({summary['method']}, "
        f"{summary['faces']} faces, {summary['size'][0]}x{summary['size'][1]}) -> "
        f"{session.path('render/' + summary['run'])}; median pass 1 {p1} ms, pass 2 {p2} ms"
        f"{lod}, {shown} faces shown"
    )
    for e in frames:
        if "psnr_db" in e:
            print(f"  shot {e['shot']}: {e['psnr_db']} dB against {e['photo']} -> {e['sheet']}")
    if summary["video"]:
        print(f"  video: {summary['video']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
