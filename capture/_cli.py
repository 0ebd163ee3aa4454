"""``slf-capture SESSION --rig rigs/X.toml``: plan and run a capture into a session."""

from __future__ import annotations

import argparse
import functools
import logging
import signal
import sys
import threading
from collections.abc import Sequence

from rigs import SlfError, load_rig

from . import command
from ._progress import ProgressPrinter
from ._run import CaptureOptions, CapturePaused, plan_only, run_capture

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = command.make_parser(
        "slf-capture", "Plan and run a capture (photos and range scans) into a session folder."
    )
    p.add_argument("session", help="session folder (created when missing)")
    p.add_argument("--rig", help="rig description file, e.g. rigs/sim.toml (capture runs)")
    p.add_argument("--plan-only", action="store_true", help="print the plan and stop")
    p.add_argument(
        "--shots",
        type=int,
        default=None,
        metavar="N",
        help="photos (gantry) or photos per ring (turntable); default: rig file",
    )
    p.add_argument("--no-scans", action="store_true", help="skip the range scans")
    p.add_argument("--resume", action="store_true", help="continue a capture that stopped")
    p.add_argument(
        "--force",
        action="store_true",
        help="retake a finished capture (the old one is moved to superseded/)",
    )
    p.add_argument(
        "--real-time",
        action="store_true",
        help="simulated rigs: move on the wall clock instead of a virtual one",
    )
    sub = p.add_subparsers(
        dest="action", metavar="ACTION", help="instead of a capture run:",
        parser_class=functools.partial(argparse.ArgumentParser,
                                       formatter_class=command.HelpFormatter),
    )  # fmt: skip
    scans = sub.add_parser(
        "import-scans", help="import range scans (Stanford layout) into the session"
    )
    scans.add_argument(
        "--stanford-conf",
        required=True,
        metavar="PATH",
        help="bun.conf-style file: 'bmesh FILE tx ty tz qx qy qz qw' lines",
    )
    scans.add_argument("--scans", metavar="DIR", help="folder of the scans (default: the conf's)")
    scans.add_argument(
        "--force",
        action="store_true",
        dest="import_force",
        help="replace an earlier, different import (moved to superseded/)",
    )
    photos = sub.add_parser("import-photos", help="import calibrated photos into the session")
    photos.add_argument(
        "--middlebury",
        required=True,
        metavar="PATH",
        help="Middlebury xxx_par.txt: 'name k11..k33 r11..r33 t1 t2 t3' lines",
    )
    photos.add_argument(
        "--images", metavar="DIR", help="folder of the images (default: the par file's)"
    )
    photos.add_argument(
        "--image-turns",
        default="auto",
        choices=["auto", "0", "1", "2", "3"],
        help="quarter turns clockwise that bring the files back to their "
        "calibrated orientation (auto: measured from epipolar geometry)",
    )
    photos.add_argument(
        "--force",
        action="store_true",
        dest="import_force",
        help="replace an earlier, different import (moved to superseded/)",
    )
    intr = sub.add_parser(
        "calibrate-intrinsics",
        help="calibrate the camera from ChArUco photos -> capture/calib/intrinsics.json",
    )
    intr.add_argument("--images", required=True, metavar="DIR", help="folder of board photos")
    intr.add_argument(
        "--board",
        default="10x7:0.02:0.015:DICT_5X5_100",
        help="SXxSY:SQUARE_M:MARKER_M[:DICT] (default: %(default)s)",
    )
    intr.add_argument(
        "--force",
        action="store_true",
        dest="import_force",
        help="recalibrate even if nothing changed",
    )
    he = sub.add_parser(
        "calibrate-hand-eye",
        help="hand-eye calibration from this session's photos of a board on the platform "
        "-> capture/calib/hand_eye.json",
    )
    he.add_argument(
        "--board",
        default="10x7:0.02:0.015:DICT_5X5_100",
        help="SXxSY:SQUARE_M:MARKER_M[:DICT] (default: %(default)s)",
    )
    he.add_argument(
        "--method",
        default="tsai",
        choices=["tsai", "park", "daniilidis"],
        help="first method tried; the others are fallbacks",
    )
    he.add_argument(
        "--force",
        action="store_true",
        dest="import_force",
        help="recalibrate even if nothing changed",
    )
    return p


def _calibrate(args):
    from ._calib_stage import BoardSpec, run_calibrate_hand_eye, run_calibrate_intrinsics

    board = BoardSpec.parse(args.board)
    if args.action == "calibrate-intrinsics":
        return run_calibrate_intrinsics(args.session, args.images, board, force=args.import_force)
    return run_calibrate_hand_eye(args.session, board, method=args.method, force=args.import_force)


def _import(args) -> int:
    from ._import_middlebury import import_photos_middlebury
    from ._import_stanford import import_scans_stanford

    if args.action.startswith("calibrate"):
        result = _calibrate(args)
    elif args.action == "import-scans":
        result = import_scans_stanford(
            args.session, args.stanford_conf, scans_dir=args.scans, force=args.import_force
        )
    else:
        turns = args.image_turns if args.image_turns == "auto" else int(args.image_turns)
        result = import_photos_middlebury(
            args.session,
            args.middlebury,
            images_dir=args.images,
            image_turns=turns,
            force=args.import_force,
        )
    if result.status == "skipped":
        print(f"{args.action}: skipped, {result.reason}")
    else:
        summary = ", ".join(
            f"{k} {v}" for k, v in result.summary.items() if not isinstance(v, dict | list)
        )
        print(f"{args.action}: {summary} -> {args.session}")
    return 0


class _StopOnInterrupt:
    """First Ctrl-C: finish the current shot, then stop cleanly. Second: stop at once
    (the engine's finally clauses still turn the motors off). Once the capture has
    returned (``finished``), further Ctrl-C are ignored until the handler is removed:
    there is nothing left to stop, and dying then would lose the exit code and the
    resume hint. ``restore=False`` (a process of its own) keeps the handler installed
    after the ``with`` block too, up to the process's exit: restoring Python's default
    there would let a Ctrl-C arriving between the report and the exit kill the process
    (exit status -2 instead of 130; seen in make test)."""

    def __init__(self, *, restore: bool = True):
        self.requested = False
        self.finished = False
        self.restore = restore
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        self.finished = True
        if self._previous is not None and self.restore:
            signal.signal(signal.SIGINT, self._previous)

    def _handle(self, signum, frame):
        if self.finished:
            return
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\nslf-capture: finishing the current shot, then stopping "
            "(Ctrl-C again to stop at once)",
            file=sys.stderr,
        )

    def __call__(self) -> bool:
        return self.requested


def main(argv: Sequence[str] | None = None, *, own_process: bool = False) -> int:
    """Entry point; returns the exit code (0 ok, 1 error, 2 usage, 3 paused by a device
    fault, 130 interrupted). ``own_process``: called by :func:`console`, which exits
    right after (the Ctrl-C handler is then left installed)."""
    args = _parser().parse_args(argv)
    # Drivers log retried packets and other recoverable faults as warnings.
    logging.basicConfig(level=logging.WARNING, format="slf-capture: %(name)s: %(message)s")
    if args.shots is not None and args.shots < 1:
        return command.usage(
            "slf-capture", f"--shots: expected a positive integer, found {args.shots}"
        )
    if args.action is not None:
        try:
            return _import(args)
        except SlfError as exc:
            print(f"slf-capture: error: {exc}", file=sys.stderr)
            return 1
    if not args.rig:
        return command.usage("slf-capture", "--rig: required for a capture run")
    stop = _StopOnInterrupt(restore=not own_process)
    # The handler stays installed while the outcome is reported, so a late second
    # Ctrl-C cannot kill the process between the stop and its message.
    with stop:
        return _run_capture(args, stop)


def _run_capture(args: argparse.Namespace, stop: _StopOnInterrupt) -> int:
    try:
        rig = load_rig(args.rig)
        if args.plan_only:
            for line in plan_only(rig, num_shots=args.shots).summary_lines():
                print(line)
            return 0
        options = CaptureOptions(
            num_shots=args.shots,
            scans=not args.no_scans,
            resume=args.resume,
            force=args.force,
            real_time=args.real_time,
            should_stop=stop,
        )
        try:
            result = run_capture(args.session, rig, options, progress=ProgressPrinter("capture"))
        finally:
            stop.finished = True
    except CapturePaused as exc:
        print(f"slf-capture: {exc}", file=sys.stderr)
        return 3
    except SlfError as exc:
        print(f"slf-capture: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        detail = f" ({exc})" if str(exc) else ""
        print(
            f"slf-capture: interrupted{detail}; every recorded shot is complete. Continue with: "
            f"slf-capture {args.session} --rig {args.rig} --resume",
            file=sys.stderr,
        )
        return 130
    if result.status == "skipped":
        print(f"capture: skipped, {result.reason}; --force retakes it")
    else:
        s = result.summary
        print(
            f"capture: {s['num_shots']} photos, {s['num_scans']} scans in {s['seconds']:.1f} s "
            f"(rig time {s['rig_time_s']:.0f} s) -> {args.session}"
        )
    return 0


def console() -> None:
    """The ``slf-capture`` command: :func:`main` in a process of its own.

    Ctrl-C is ignored from the moment main returns: at its exit the interpreter puts
    back the default SIGINT action for every signal that has a Python handler, so a
    late second Ctrl-C, arriving while the interpreter shuts down, killed the process
    with -2 instead of 130 (a loaded make test, 2026-12-21). The ignore disposition is
    the one the interpreter leaves in place.
    """
    code = main(own_process=True)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    console()
