"""The command reference, ``docs/commands.md``, generated from the commands' parsers:
``python -m render.commands_doc [--update docs/commands.md]``.

The parsers are built from the stages' config classes (``rigs.config``), so the page
says what ``--help`` says and what the stages accept. It lives in ``render`` because
that is the one package that sees every other one (dependencies run one way).
``make test`` checks that the committed page is the generated one.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

HEADER = """# Every command

Generated from the commands' own parsers by `python -m render.commands_doc --update
docs/commands.md`; `make test` fails when this page and the code disagree. Every command
shows the same in `--help`. What they share (flags before or after the stage, skips and
`--force`, exit codes) is in the [README](../README.md#every-command).

Every switch has the two forms `--x` and `--no-x`. Old flag names still accepted are
not listed (`--holdout`, `--no-mesh`, `--features`, `--no-fill`, `--keep-median`, ...).
"""


# Command -> the section it goes in, in the order a session runs them.
SECTIONS = {
    "slf-capture": "Capture, import, calibrate",
    "slf-reconstruct": "Geometry",
    "slf-estimate": "Appearance",
    "slf-render": "Rendering and editing",
    "slf-view": "The viewer",
}


def command_parsers() -> dict:
    """Each installed ``slf-*`` command's parser, found through its entry point (the
    module that defines the command also builds its parser, as ``parser()``)."""
    import importlib
    from importlib.metadata import entry_points

    found = {ep.name: ep.module for ep in entry_points(group="console_scripts")}
    missing = [name for name in SECTIONS if name not in found]
    if missing:
        raise RuntimeError(f"commands not installed: {missing} (run make setup)")
    return {name: importlib.import_module(found[name]).parser() for name in SECTIONS}


def commands_markdown() -> str:
    """The whole page."""
    from capture.command import parser_markdown
    from estimate import PRESETS

    parts = [HEADER]
    for name, parser in command_parsers().items():
        parts += [f"## {SECTIONS[name]}", "", parser_markdown(parser)]
        if name == "slf-estimate":
            parts += [_presets(PRESETS)]
    return "\n".join(parts).rstrip() + "\n"


def _presets(presets: dict) -> str:
    lines = ["**presets** (`--preset NAME`: these settings, other flags override them)", ""]
    for name, config in presets.items():
        base = type(config)()
        changed = [
            f"`{f.name}={getattr(config, f.name)}`"
            for f in dataclasses.fields(config)
            if getattr(config, f.name) != getattr(base, f.name)
        ]
        lines.append(f"- `{name}`: " + (", ".join(changed) or "the defaults"))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--update", metavar="FILE", help="write the page to FILE")
    args = p.parse_args(argv)
    text = commands_markdown()
    if args.update:
        Path(args.update).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
