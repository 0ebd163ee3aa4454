"""``slf-render SESSION [render|edit] [flags]``: images, orbits and videos of an estimated
surface light field (Wood et al. 2000, Sec. 5), photo | render | difference sheets at
photo poses, and edits of a light field into a new run (Sec. 6).

The flags are :class:`render.RenderConfig`'s and :class:`render.EditConfig`'s fields
(``rigs.config``); a flag of the stage not being run is refused."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from capture import ProgressPrinter, Session, command
from rigs.config import add_flags, changed, from_args

from ._config import EditConfig, RenderConfig
from ._edit import run_edit
from ._views import run_render

__all__ = ["main", "parser"]

PROG = "slf-render"


STAGES = ("render", "edit", "report")


def parser() -> argparse.ArgumentParser:
    """The command's parser (also read by ``docs/commands.md``'s generator)."""
    p = command.make_parser(
        PROG,
        "Images, orbits and videos of an estimated surface light field (Wood et al. 2000, "
        "Sec. 5), and photo | render | difference sheets at photo poses; with the stage "
        "edit, a light field edited into a new run (Sec. 6; the original is never changed).",
    )
    p.add_argument("session", help="session folder")
    p.add_argument(
        "stage", nargs="?", choices=STAGES, default="render",
        help="render (default), edit, or report: write SESSION/report.html, the session's "
        "verdict per stage with its pictures, for a browser",
    )  # fmt: skip
    add_flags(p, RenderConfig, only=["slf"])  # both stages': the run they read
    add_flags(p.add_argument_group("render stage"), RenderConfig, prefix="render: ")
    add_flags(p.add_argument_group("edit stage"), EditConfig, prefix="edit: ")
    p.add_argument("--force", action="store_true", help="run again even if up to date")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (``capture.command``: 0 ok, 1 error, 2 usage).

    ``slf-render SESSION edit ...`` edits instead of rendering."""
    args = command.parse(parser(), argv)
    command.limit_blas_threads()
    # A flag of the stage not run would be silently ignored: refuse it.
    mine = {"render": RenderConfig, "edit": EditConfig}.get(args.stage)
    others = [cls for cls in (RenderConfig, EditConfig) if cls is not mine]
    own = changed(mine, args) if mine else []
    stray = [f for cls in others for f in changed(cls, args) if f not in own and f != "--slf"]
    if stray:
        owner = "edit" if stray[0] in changed(EditConfig, args) else "render"
        return command.usage(PROG, f"{stray[0]}: a flag of the {owner} stage, not of {args.stage}")
    if args.stage == "report":
        return command.run(PROG, lambda: _report(args), session=args.session, argv=argv)
    if args.stage == "edit":
        return command.run(PROG, lambda: _edit(args), session=args.session, argv=argv)
    return command.run(PROG, lambda: _render(args), session=args.session, argv=argv)


def _report(args: argparse.Namespace) -> int:
    from ._report import session_verdicts, write_report

    session = Session.open(args.session)
    path = write_report(session)
    for verdict in session_verdicts(session):  # what is worth a look, on the console too
        if verdict.level != "ok":
            for line in verdict.lines[:4]:
                print(f"report: {verdict.stage}: {line}")
    print(f"report: wrote {path} (open it in a browser)")
    return 0


def _edit(args: argparse.Namespace) -> int:
    config = from_args(EditConfig, args)
    session = Session.open(args.session)
    result = run_edit(session, config, force=args.force, progress=ProgressPrinter("edit"))
    new = result.summary["run"]
    if result.status == "skipped":
        print(f"edit: skipped, {result.reason}; --force edits again")
    else:
        print(f"edit: wrote {session.path('estimate/' + new + '/slf.npz')}")
    print(f"  render it with slf-render {args.session} --slf {new}")
    return 0


def _render(args: argparse.Namespace) -> int:
    config = from_args(RenderConfig, args)
    session = Session.open(args.session)
    result = run_render(session, config, force=args.force, progress=ProgressPrinter("render"))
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
