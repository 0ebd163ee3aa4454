"""``slf-capture SESSION --rig rigs/X.toml``: plan and run a capture into a session."""

from __future__ import annotations

import argparse
import functools
import signal
import sys
import threading
from collections.abc import Sequence

from rigs import SlfError, load_rig
from rigs.config import add_flags, flag_of, from_args

from . import command
from ._calib_stage import run_calibrate_hand_eye, run_calibrate_intrinsics
from ._config import (
    CaptureConfig,
    HandEyeConfig,
    ImportPhotosConfig,
    ImportScansConfig,
    IntrinsicsConfig,
    ResponseConfig,
)
from ._import_middlebury import run_import_photos
from ._import_stanford import run_import_scans
from ._log import session_log
from ._progress import ProgressPrinter
from ._response import run_calibrate_response
from ._run import CapturePaused, plan_only, run_capture

__all__ = ["main"]


# Subcommand -> (config class, stage function, one line of help): the actions that
# take the place of a capture run.
ACTIONS = {
    "import-scans": (ImportScansConfig, run_import_scans,
                     "import range scans from a scanner's software (Stanford layout)"),
    "import-photos": (ImportPhotosConfig, run_import_photos,
                      "import calibrated photos (Middlebury layout)"),
    "calibrate-intrinsics": (IntrinsicsConfig, run_calibrate_intrinsics,
                             "calibrate the camera from ChArUco photos -> "
                             "capture/calib/intrinsics.json"),
    "calibrate-hand-eye": (HandEyeConfig, run_calibrate_hand_eye,
                           "hand-eye calibration from this session's photos of a board on "
                           "the platform -> capture/calib/hand_eye.json"),
    "calibrate-response": (ResponseConfig, run_calibrate_response,
                           "the camera's response from this session's bracketed photos "
                           "-> capture/response.json"),
}  # fmt: skip
REQUIRED = {"import-scans": "stanford_conf", "import-photos": "middlebury",
            "calibrate-intrinsics": "images"}  # fmt: skip


def parser() -> argparse.ArgumentParser:
    """The command's parser (also read by ``docs/commands.md``'s generator)."""
    p = command.make_parser(
        "slf-capture", "Plan and run a capture (photos and range scans) into a session folder."
    )
    p.add_argument("session", help="session folder (created when missing)")
    p.add_argument("--rig", help="rig description file, e.g. rigs/sim.toml (capture runs)")
    p.add_argument("--plan-only", action="store_true", help="print the plan and stop")
    add_flags(p, CaptureConfig)
    sub = p.add_subparsers(
        dest="action", metavar="ACTION", help="instead of a capture run:",
        parser_class=functools.partial(argparse.ArgumentParser,
                                       formatter_class=command.HelpFormatter),
    )  # fmt: skip
    for name, (cls, _, text) in ACTIONS.items():
        action = sub.add_parser(name, help=text, description=text)
        add_flags(action, cls)
        action.add_argument(
            "--force", action="store_true", dest="action_force",
            help="run again even if nothing changed (an import: replace an earlier, "
            "different one, moved to superseded/)",
        )  # fmt: skip
    return p


def _action(args) -> int:
    cls, run, _ = ACTIONS[args.action]
    required = REQUIRED.get(args.action)
    if required and not getattr(args, required):
        flag = flag_of(cls, required)
        return command.usage("slf-capture", f"{args.action}: {flag} is required")
    result = run(args.session, from_args(cls, args), force=args.action_force)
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
    args = parser().parse_args(argv)
    if args.action is not None:
        return command.run("slf-capture", lambda: _action(args), session=args.session, argv=argv)
    try:
        from_args(CaptureConfig, args)  # a bad value is a usage error before the rig opens
    except SlfError as exc:
        return command.refused("slf-capture", exc)
    if not args.rig:
        return command.usage("slf-capture", "--rig: required for a capture run")
    stop = _StopOnInterrupt(restore=not own_process)
    # The handler stays installed while the outcome is reported, so a late second
    # Ctrl-C cannot kill the process between the stop and its message. Drivers log
    # retried packets and other recoverable faults as warnings: terminal and log.
    argv = sys.argv[1:] if argv is None else argv
    with stop, session_log("slf-capture", args.session, argv) as note:
        code = _run_capture(args, stop, note)
        note("info", f"exit {code}")
        return code


def _run_capture(args: argparse.Namespace, stop: _StopOnInterrupt, note) -> int:
    try:
        rig = load_rig(args.rig)
        if args.plan_only:
            for line in plan_only(rig, num_shots=args.num_shots).summary_lines():
                print(line)
            return 0
        options = from_args(CaptureConfig, args, should_stop=stop)
        try:
            result = run_capture(args.session, rig, options, progress=ProgressPrinter("capture"))
        finally:
            stop.finished = True
    except CapturePaused as exc:
        note("warning", str(exc))
        print(f"slf-capture: {exc}", file=sys.stderr)
        return 3
    except SlfError as exc:
        note("error", str(exc))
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
    with -2 instead of 130 (seen under a loaded make test). The ignore disposition is
    the one the interpreter leaves in place.
    """
    code = main(own_process=True)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    console()
