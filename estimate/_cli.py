"""``slf-estimate SESSION --method {fair,fq,pfa,hybrid}``: estimate and compress the
surface light field (Wood et al. 2000, Sec. 4), and report its quality and size."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from capture import ProgressPrinter, Session, command

from ._field import METHODS
from ._stages import run_estimate

__all__ = ["main"]

PROG = "slf-estimate"


def _parser() -> argparse.ArgumentParser:
    p = command.make_parser(
        PROG,
        "Estimate and compress the surface light field (Wood et al. 2000, Sec. 4), "
        "and report its quality and size.",
    )
    p.add_argument("session", help="session folder")
    p.add_argument(
        "--method", choices=METHODS, default="hybrid",
        help="default hybrid (a few PFA subspaces: on the front of file bytes against "
        "held-out PSNR on the simulated worlds, bench_front)",
    )  # fmt: skip
    p.add_argument(
        "--codewords",
        type=int,
        help="FQ codebook size (default 256); hybrid: number of subspaces (default 4)",
    )
    p.add_argument(
        "--dim", type=int, default=1,
        help="PFA / hybrid dimension q (default 1; q = 2 the paper's PFA)",
    )  # fmt: skip
    p.add_argument(
        "--lambda",
        dest="lam",
        type=_lambda,
        default=None,
        help="thin-plate weight, or 'auto' to choose it by photos left out of the fit "
        "(default per method, measured: fair 3, fq 1, pfa 0.3, hybrid 0.3)",
    )
    p.add_argument("--mu", type=float, default=1e-3, help="PFA spring weight")
    p.add_argument(
        "--subdivision", type=int, default=4,
        help="lumisphere subdivision s (default 4: 1026 vertices; 3: 258, a faster fit and "
        "about 3.5 dB lower on the simulated worlds, bench_front)",
    )  # fmt: skip
    p.add_argument(
        "--heldout-every", "--holdout", dest="holdout", type=int, default=8, metavar="K",
        help="every K-th photo held out of the fit for the report (0: none)",
    )  # fmt: skip
    p.add_argument(
        "--geometry",
        choices=("reconstruct", "ground-truth"),
        default="reconstruct",
        help="ground-truth: a simulated session's true mesh and cameras",
    )
    p.add_argument("--spacing-px", type=float, default=1.0, help="grid spacing in the photos")
    p.add_argument("--base-faces", type=int, default=1000, help="ground-truth geometry: K0 faces")
    p.add_argument("--levels", type=int, default=4, help="ground-truth geometry: levels r")
    p.add_argument(
        "--training-size",
        type=int,
        default=10000,
        help="FQ / PFA / hybrid: grid points the codebook is trained on (default 10000)",
    )
    p.add_argument(
        "--diffuse-rms",
        type=float,
        default=None,
        metavar="RMS",
        help="points whose median-removed samples have a lower RMS (linear) store the "
        "median only (default 0.004; 0 fits every point)",
    )
    p.add_argument(
        "--heldout-shots",
        type=_shot_list,
        default=None,
        metavar="I,J,...",
        help="hold out these shots instead of every K-th photo",
    )
    p.add_argument(
        "--exclude-within-deg",
        "--exclude-within",
        dest="exclude_within",
        type=float,
        default=0.0,
        metavar="DEG",
        help="also leave out photos within DEG of a held-out one (Fig. 4 test; default 0)",
    )
    p.add_argument(
        "--no-fill",
        action="store_true",
        help="leave grid points no photo saw black (default: diffuse the median over the "
        "surface, copy the nearest seen point's view-dependent part)",
    )
    p.add_argument(
        "--no-gather-cache",
        action="store_true",
        help="gather the data lumispheres afresh and keep nothing (default: reuse and keep "
        "them in SESSION/estimate/.gather/ for runs with the same geometry, photos, "
        "cameras, spacing and diffuse threshold; the field is the same either way)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="local worker processes for the per-chunk work (default: one per core; "
        "1: in-process, no pool)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the per-chunk work on a Dask distributed cluster (tcp://host:8786); its "
        "workers must see the session folder at the same path",
    )
    p.add_argument("--force", action="store_true", help="rerun even if up to date")
    return p


def _lambda(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'auto', found {text!r}") from None


def _shot_list(text: str) -> list[int]:
    try:
        shots = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected shot indices separated by commas, found {text!r}"
        ) from None
    if not shots:
        raise argparse.ArgumentTypeError("expected at least one shot index")
    return shots


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (``capture.command``: 0 ok, 1 error, 2 usage)."""
    args = command.parse(_parser(), argv)
    if args.spacing_px <= 0:
        return command.usage(PROG, f"--spacing-px: expected > 0, found {args.spacing_px}")
    if args.workers is not None and args.workers < 1:
        return command.usage(PROG, f"--workers: expected >= 1, found {args.workers}")
    if args.workers is not None and args.scheduler is not None:
        return command.usage(PROG, "--workers: not with --scheduler")
    command.limit_blas_threads()
    return command.run(PROG, lambda: _estimate(args))


def _estimate(args: argparse.Namespace) -> int:
    result = run_estimate(
        Session.open(args.session),
        method=args.method,
        codewords=args.codewords,
        dim=args.dim,
        lam=args.lam,
        mu=args.mu,
        subdivision=args.subdivision,
        holdout=args.holdout,
        geometry=args.geometry,
        spacing_px=args.spacing_px,
        base_faces=args.base_faces,
        levels=args.levels,
        training_size=args.training_size,
        heldout_shots=args.heldout_shots,
        **({} if args.diffuse_rms is None else {"diffuse_rms": args.diffuse_rms}),
        exclude_within_deg=args.exclude_within,
        fill_holes=not args.no_fill,
        gather_cache=not args.no_gather_cache,
        force=args.force,
        progress=ProgressPrinter("estimate"),
        workers=args.workers,
        scheduler=args.scheduler,
    )
    if result.status == "skipped":
        print(f"estimate: skipped, {result.reason}")
    else:
        print("estimate: " + ", ".join(f"{k} {v}" for k, v in result.summary.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
