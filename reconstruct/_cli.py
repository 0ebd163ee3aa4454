"""``slf-reconstruct SESSION [register|merge|basemesh|cameras|photo-mesh] [flags]``: the
geometry stages.

With no stage every stage whose inputs the session has runs in order (a session of
photos only: cameras, photo-mesh, basemesh); stages whose
inputs and settings did not change since their last run are skipped (and say so). The
flags are the stages' config fields (``reconstruct._config``), each prefixed in the help
with the stage it belongs to.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from capture import ProgressPrinter, Session, command
from capture.layout import SCANS, SHOTS
from rigs.config import add_flags, from_args

from ._config import BasemeshConfig, CamerasConfig, MergeConfig, PhotoMeshConfig, RegisterConfig
from ._stages import run_basemesh, run_cameras, run_merge, run_photo_mesh, run_register

__all__ = ["main", "parser"]

PROG = "slf-reconstruct"

# Stage name -> (config class, stage function), in the order they run.
STAGES = {
    "register": (RegisterConfig, run_register),
    "merge": (MergeConfig, run_merge),
    "basemesh": (BasemeshConfig, run_basemesh),
    "cameras": (CamerasConfig, run_cameras),
    "photo-mesh": (PhotoMeshConfig, run_photo_mesh),
}


def parser() -> argparse.ArgumentParser:
    """The command's parser (also read by ``docs/commands.md``'s generator)."""
    p = command.make_parser(
        PROG,
        "The geometry stages: register the range scans, merge them, build the base mesh, "
        "place the photos on it; without scans, place the photos, build the geometry from "
        "them (photo-mesh), then the base mesh. With no stage every stage whose inputs the "
        "session has runs in order; a stage whose inputs and settings did not change is "
        "skipped.",
    )
    p.add_argument("session", help="session folder")
    p.add_argument(
        "stage", nargs="?", choices=tuple(STAGES), help="one stage (default: all, in order)"
    )
    for name, (cls, _) in STAGES.items():
        add_flags(p.add_argument_group(f"{name} stage"), cls, prefix=f"{name}: ")
    p.add_argument("--force", action="store_true", help="rerun even if up to date")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (``capture.command``: 0 ok, 1 error, 2 usage)."""
    args = command.parse(parser(), argv)
    command.limit_blas_threads()
    return command.run(PROG, lambda: _reconstruct(args), session=args.session, argv=argv)


def _reconstruct(args: argparse.Namespace) -> int:
    # Every config first: a bad value fails before any stage runs.
    configs = {name: from_args(cls, args) for name, (cls, _) in STAGES.items()}
    session = Session.open(args.session)
    if args.stage:
        stages = [args.stage]
    else:  # every stage whose inputs the session has
        stages = []
        if session.path(SCANS).exists():
            stages += ["register", "merge", "basemesh"]
        if session.path(SHOTS).exists():
            stages += ["cameras"]
            if not session.path(SCANS).exists():  # photos only: geometry from the photos
                stages += ["photo-mesh", "basemesh"]
        if not stages:
            print(f"{PROG}: {session.root}: no scans or photos", file=sys.stderr)
            return command.EXIT_ERROR
    for stage in stages:
        run = STAGES[stage][1]
        result = run(session, configs[stage], force=args.force, progress=ProgressPrinter(stage))
        if result.status == "skipped":
            print(f"{stage}: skipped, {result.reason}")
        else:
            shown = {k: v for k, v in result.summary.items() if not isinstance(v, dict)}
            print(f"{stage}: " + ", ".join(f"{k} {v}" for k, v in shown.items()))
        for line in warnings(stage, result.summary):
            print(f"{stage}: warning: {line}", file=sys.stderr)
            logging.getLogger("slf").info("%s: warning: %s", stage, line)  # the session log
    return 0


def warnings(stage: str, summary: dict) -> list[str]:
    """What in a stage's summary is worth a look, in words (also for a skipped stage:
    its recorded summary)."""
    out = []
    if stage == "register" and summary.get("failed"):
        out.append(f"{len(summary['failed'])} scans not placed, left out of the merge: "
                   f"{', '.join(summary['failed'])}")  # fmt: skip
    if stage == "merge" and (summary.get("filled_area_pct") or 0) > 10:
        out.append(f"{summary['filled_area_pct']} % of the surface no scan saw, closed by "
                   "diffusion (a smooth guess there)")  # fmt: skip
    if stage == "photo-mesh" and (summary.get("filled_area_pct") or 0) > 10:
        out.append(f"{summary['filled_area_pct']} % of the surface no depth map saw, closed by "
                   "diffusion inside the visual hull (a smooth guess there)")  # fmt: skip
    if stage == "cameras":
        failed, photos = summary.get("failed") or [], summary.get("photos")
        if failed:
            out.append(f"{len(failed)} of {photos} photos not placed, left out of the estimate "
                       "(reasons in reconstruct/cameras.json; slf-render SESSION report marks "
                       "them)")  # fmt: skip
        out += [f"weakly pinned: {w}" for w in summary.get("weakly_pinned") or []]
    return out


if __name__ == "__main__":
    raise SystemExit(main())
