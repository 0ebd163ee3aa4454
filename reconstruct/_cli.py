"""``slf-reconstruct SESSION [register|merge|basemesh|cameras]``: the geometry stages.

With no subcommand every stage runs in order; stages whose inputs and settings did not
change since their last run are skipped (and say so).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from capture import ProgressPrinter, Session, command
from capture.layout import SCANS, SHOTS

from ._scans import DEFAULT_SMOOTH_CELLS
from ._stages import run_basemesh, run_cameras, run_merge, run_register

__all__ = ["main"]

PROG = "slf-reconstruct"

STAGES = ("register", "merge", "basemesh", "cameras")


def _parser() -> argparse.ArgumentParser:
    p = command.make_parser(
        PROG,
        "The geometry stages: register the range scans, merge them, build the base mesh, "
        "place the photos on it. With no stage every stage whose inputs the session has "
        "runs in order; a stage whose inputs and settings did not change is skipped.",
    )
    p.add_argument("session", help="session folder")
    p.add_argument("stage", nargs="?", choices=STAGES, help="one stage (default: all, in order)")
    p.add_argument("--anchor", help="register: the scan that keeps its prior pose (file name)")
    p.add_argument("--voxel-mm", type=float, help="merge: voxel size (default: sample spacing)")
    p.add_argument(
        "--smooth-cells",
        type=int,
        default=DEFAULT_SMOOTH_CELLS,
        help="merge: half-width in grid cells of the quadric fit that averages each scan's "
        f"range noise before merging; 0 merges the raw ranges (default {DEFAULT_SMOOTH_CELLS})",
    )
    p.add_argument(
        "--no-fill-holes",
        action="store_true",
        help="merge: leave what no scan saw open (default: fill it by volumetric diffusion, "
        "a closed surface)",
    )
    p.add_argument(
        "--base-faces", type=int, default=1000, help="basemesh: faces of K0 (default 1000)"
    )
    p.add_argument(
        "--levels", type=int, default=4, help="basemesh: subdivision levels r (default 4)"
    )
    p.add_argument(
        "--mode", choices=("rig", "free"), help="cameras: pose model (default rig for rigs)"
    )
    p.add_argument("--mesh", help="cameras: mesh to register to (default reconstruct/merged.ply)")
    p.add_argument("--no-mesh", action="store_true", help="cameras: photos-only bundle adjustment")
    p.add_argument("--features", type=int, default=4000, help="cameras: SIFT keypoints per photo")
    p.add_argument(
        "--correspondences",
        metavar="FILE.json",
        help="cameras: manual mode, hand-picked 2D-3D pairs per photo solved by PnP",
    )
    p.add_argument(
        "--no-remeasure",
        action="store_true",
        help="cameras: keep the SIFT positions (skip the mesh-warped patch alignment)",
    )
    p.add_argument(
        "--contours",
        choices=("auto", "on", "off"),
        default="auto",
        help="cameras, rig mode: fit the mesh's outline to the photos' dark background "
        "(default auto: when the features leave a turn weakly pinned and at least 5%% of "
        "the pixels are background)",
    )
    p.add_argument(
        "--background-level",
        type=int,
        default=0,
        help="cameras: grey level (0-254) at or below which a pixel is background "
        "(default 0, the simulated rigs'; a real black backdrop needs a few levels)",
    )
    p.add_argument("--force", action="store_true", help="rerun even if up to date")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (``capture.command``: 0 ok, 1 error, 2 usage)."""
    args = command.parse(_parser(), argv)
    if args.voxel_mm is not None and args.voxel_mm <= 0:
        return command.usage(PROG, f"--voxel-mm: expected > 0, found {args.voxel_mm}")
    if args.smooth_cells < 0:
        return command.usage(PROG, f"--smooth-cells: expected >= 0, found {args.smooth_cells}")
    if args.base_faces < 4:
        return command.usage(PROG, f"--base-faces: expected >= 4, found {args.base_faces}")
    if not 0 <= args.levels <= 8:
        return command.usage(PROG, f"--levels: expected 0 to 8, found {args.levels}")
    command.limit_blas_threads()
    return command.run(PROG, lambda: _reconstruct(args))


def _reconstruct(args: argparse.Namespace) -> int:
    session = Session.open(args.session)
    if args.stage:
        stages = [args.stage]
    else:  # every stage whose inputs the session has
        stages = []
        if session.path(SCANS).exists():
            stages += ["register", "merge", "basemesh"]
        if session.path(SHOTS).exists():
            stages += ["cameras"]
        if not stages:
            print(f"{PROG}: {session.root}: no scans or photos", file=sys.stderr)
            return command.EXIT_ERROR
    for stage in stages:
        result = _run_stage(session, stage, args, ProgressPrinter(stage))
        if result.status == "skipped":
            print(f"{stage}: skipped, {result.reason}")
        else:
            shown = {k: v for k, v in result.summary.items() if not isinstance(v, dict)}
            print(f"{stage}: " + ", ".join(f"{k} {v}" for k, v in shown.items()))
    return 0


def _run_stage(session: Session, stage: str, args: argparse.Namespace, progress):
    if stage == "register":
        return run_register(session, anchor=args.anchor, force=args.force, progress=progress)
    if stage == "merge":
        return run_merge(
            session,
            voxel_m=None if args.voxel_mm is None else args.voxel_mm / 1000,
            smooth_cells=args.smooth_cells,
            fill_holes=not args.no_fill_holes,
            force=args.force,
            progress=progress,
        )
    if stage == "cameras":
        return run_cameras(
            session,
            mode=args.mode,
            mesh=args.mesh,
            no_mesh=args.no_mesh,
            max_features=args.features,
            remeasure=not args.no_remeasure,
            contours={"auto": None, "on": True, "off": False}[args.contours],
            background_level=args.background_level,
            correspondences=args.correspondences,
            force=args.force,
            progress=progress,
        )
    return run_basemesh(
        session, base_faces=args.base_faces, levels=args.levels, force=args.force,
        progress=progress,
    )  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
