"""``slf-estimate SESSION [--preset NAME] [flags]``: estimate and compress the surface
light field (Wood et al. 2000, Sec. 4 and 7), and report its quality and size.

The flags are :class:`estimate.EstimateConfig`'s fields (``rigs.config``): the help,
the defaults and ``docs/commands.md`` come from that one definition.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from capture import ProgressPrinter, Session, command
from rigs.config import add_flags, from_args

from ._config import PRESETS, EstimateConfig
from ._stages import run_estimate

__all__ = ["main", "parser"]

PROG = "slf-estimate"


def parser() -> argparse.ArgumentParser:
    """The command's parser (also read by ``docs/commands.md``'s generator)."""
    p = command.make_parser(
        PROG,
        "Estimate and compress the surface light field (Wood et al. 2000, Sec. 4 and 7), "
        "and report its quality and size.",
    )
    p.add_argument("session", help="session folder")
    command.add_preset_flag(p, PRESETS)
    add_flags(p, EstimateConfig)
    p.add_argument("--force", action="store_true", help="rerun even if up to date")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (``capture.command``: 0 ok, 1 error, 2 usage)."""
    args = command.parse(parser(), argv, presets=PRESETS)
    command.limit_blas_threads()
    return command.run(PROG, lambda: _estimate(args), session=args.session, argv=argv)


def _estimate(args: argparse.Namespace) -> int:
    config = from_args(EstimateConfig, args)
    result = run_estimate(
        Session.open(args.session), config, force=args.force, progress=ProgressPrinter("estimate")
    )
    if result.status == "skipped":
        print(f"estimate: skipped, {result.reason}")
    else:
        print("estimate: " + ", ".join(f"{k} {v}" for k, v in result.summary.items()))
    for line in warnings(result.summary):
        print(f"estimate: warning: {line}", file=sys.stderr)
        logging.getLogger("slf").info("estimate: warning: %s", line)  # the session log
    return 0


def warnings(summary: dict) -> list[str]:
    """What in the estimate's summary is worth a look, in words."""
    out = []
    coverage = summary.get("coverage_pct")
    if coverage is not None and coverage < 98:
        out.append(f"the render covers only {coverage} % of the object in the held-out photos: "
                   "the mesh lacks part of the object")  # fmt: skip
    seen = summary.get("heldout_seen_by_geometry")
    if seen:
        out.append(f"the surface was made from {len(seen)} of the held-out photos (shots "
                   f"{', '.join(map(str, seen))}): their scores are not of views the model "
                   "never saw (run photo-mesh with the same --heldout-every)")  # fmt: skip
    unseen, points = summary.get("unseen_points"), summary.get("grid_points")
    if unseen and points and unseen / points > 0.25:
        out.append(f"{100 * unseen / points:.0f} % of the surface no photo saw (filled from "
                   "its neighbours unless --no-fill-holes)")  # fmt: skip
    return out


if __name__ == "__main__":
    raise SystemExit(main())
