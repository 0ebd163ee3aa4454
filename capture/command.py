"""One command family: how every ``slf-*`` command builds its parser, shows its
defaults and version, limits BLAS threads, and turns errors into exit codes.

Each package's ``_cli`` module keeps its own flags (they are the stage's settings) but
goes through these helpers, so that every command behaves the same way:

- ``--help`` shows every flag's default (``HelpFormatter``) and ``--version`` the
  installed version;
- flags may come before or after a stage name (:func:`parse`, argparse's intermixed
  parsing);
- a bad flag value prints ``PROG: --flag: expected ..., found ...`` and exits 2
  (:func:`usage`), as argparse's own usage errors do;
- a config that refuses a value (``rigs.config.check``) exits 2 the same way, its
  message naming the flag instead of the field;
- an error the pipeline raises on purpose (``rigs.SlfError``) prints its message and
  exits 1; Ctrl-C prints one line and exits 130 (:func:`run`); anything else is a bug
  and keeps its traceback.

Exit codes: 0 done (or skipped, up to date), 1 error, 2 usage, 3 paused (a capture
stopped by a device fault, resumable), 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

__all__ = [
    "EXIT_ERROR", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_PAUSED", "EXIT_USAGE",
    "HelpFormatter", "add_preset_flag", "limit_blas_threads", "make_parser", "parse",
    "parser_markdown", "refused", "run", "usage", "version",
]  # fmt: skip

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_PAUSED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help with each flag's default appended, unless the help text already
    states it (or there is none to state: a switch, an unset option)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or not action.option_strings
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or isinstance(action, argparse._VersionAction | argparse._HelpAction)
        ):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


def version() -> str:
    """The installed version of the ``slf`` distribution."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("slf")
    except PackageNotFoundError:  # run from a source tree that was not installed
        return "unknown (not installed)"


def make_parser(prog: str, description: str, **kw) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with the family's formatter and ``--version``."""
    p = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=HelpFormatter, **kw
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    return p


def add_preset_flag(parser: argparse.ArgumentParser, presets: dict) -> None:
    """``--preset NAME``: start from a named config; flags given beside it override it."""
    parser.add_argument(
        "--preset", choices=sorted(presets), default=None,
        help="start from these named settings; other flags override them",
    )  # fmt: skip


def parse(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    *,
    presets: dict | None = None,
) -> argparse.Namespace:
    """Parse ``argv`` with flags allowed before and after positionals (``SESSION --force
    cameras`` as well as ``SESSION cameras --force``).

    With ``presets`` (name -> config) a ``--preset NAME`` given in ``argv`` makes that
    config's fields the defaults of their flags before the real parse.
    """
    if presets:
        chosen, _ = parser.parse_known_args(argv)
        if getattr(chosen, "preset", None):
            import dataclasses

            preset = presets[chosen.preset]
            parser.set_defaults(
                **{f.name: getattr(preset, f.name) for f in dataclasses.fields(preset)}
            )
    return parser.parse_intermixed_args(argv)


def usage(prog: str, message: str) -> int:
    """Report a bad flag value (``message`` names the flag, what was expected and what
    was found); returns the usage exit code."""
    print(f"{prog}: {message}", file=sys.stderr)
    return EXIT_USAGE


def limit_blas_threads() -> None:
    """One BLAS thread, unless ``OPENBLAS_NUM_THREADS`` (or ``OMP_NUM_THREADS``) says
    otherwise. The estimate's fits are many small dense solves: with OpenBLAS's own
    threads they ran 10 to 30 times slower whenever another process shared a 2-core
    machine (FQ training 88 s against 11 s). numpy is loaded by the time a command
    runs, so an environment variable set here would be too late; threadpoolctl sets
    the loaded library's limit instead."""
    if "OPENBLAS_NUM_THREADS" in os.environ or "OMP_NUM_THREADS" in os.environ:
        return
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def refused(prog: str, exc: Exception) -> int:
    """Print an ``SlfError``'s message and return its exit code: 2 (usage) for a value a
    config refused (``rigs.config.check``; the message names the flag instead of the
    field), else 1."""
    flag = getattr(exc, "flag", None)
    if flag:
        field, text = getattr(exc, "field", ""), str(exc)
        return usage(prog, flag + text[len(field) :] if text.startswith(field) else text)
    print(f"{prog}: error: {exc}", file=sys.stderr)
    return EXIT_ERROR


def run(
    prog: str,
    body: Callable[[], int | None],
    *,
    session: str | os.PathLike | None = None,
    argv: Sequence[str] | None = None,
) -> int:
    """Call ``body`` and map its outcome to an exit code: its own return value (None
    counts as 0), 1 with the message for an ``SlfError``, 130 on Ctrl-C.

    With ``session``, the run is written to the session's log (``SESSION/log.txt``):
    the command line (``argv``, default ``sys.argv[1:]``), the stages' records, the
    libraries' warnings, and the outcome. Our own warnings go to the terminal too.
    """
    from rigs import SlfError

    from ._log import session_log

    argv = sys.argv[1:] if argv is None else argv
    with session_log(prog, session, argv) as note:
        try:
            code = body()
        except SlfError as exc:
            note("error", str(exc))
            code = refused(prog, exc)
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            code = EXIT_INTERRUPTED
        code = EXIT_OK if code is None else int(code)
        note("info", f"exit {code}")
    return code


def parser_markdown(parser: argparse.ArgumentParser, *, title: str | None = None) -> str:
    """A command's reference in Markdown, from its parser: the usage line, the
    description, and per group a table of its flags (every option string, the
    default, the help); subcommands follow, each with its own."""
    heading = title or parser.prog
    lines = [f"### `{heading}`", "", parser.description or "", "", "```text"]
    # A fixed width: the page must not depend on the terminal it was generated in.
    formatter = parser.formatter_class(prog=parser.prog, width=100)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups)
    lines += [formatter.format_help().strip().removeprefix("usage: "), "```", ""]
    subparsers = []
    for group in parser._action_groups:
        rows = []
        for action in group._group_actions:
            if isinstance(action, argparse._SubParsersAction):
                subparsers.append(action)
                continue
            if action.help == argparse.SUPPRESS or isinstance(
                action, argparse._HelpAction | argparse._VersionAction
            ):
                continue
            names = ", ".join(f"`{o}`" for o in action.option_strings) or f"`{action.dest}`"
            if action.choices is not None and not isinstance(action.choices, dict):
                names += " (" + ", ".join(str(c) for c in action.choices) + ")"
            default = action.default
            shown = "" if default in (None, argparse.SUPPRESS) or default is False else default
            text = (action.help or "").replace("%%", "%").replace("|", "\\|")
            rows.append(f"| {names} | {shown} | {text} |")
        if rows:
            name = {"positional arguments": "arguments", "options": "options"}.get(
                group.title, group.title
            )
            lines += [f"**{name}**", "", "| flag | default | meaning |", "|---|---|---|"]
            lines += [*rows, ""]
    for action in subparsers:
        for name, sub in action.choices.items():
            lines.append(parser_markdown(sub, title=f"{parser.prog} SESSION {name}"))
    return "\n".join(lines)
