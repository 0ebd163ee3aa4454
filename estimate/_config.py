"""The estimate stage's settings (:class:`EstimateConfig`) and their measured defaults.

The defaults were chosen on the front of file bytes against held-out PSNR on the
simulated worlds (``tests/bench/bench_front.py``); ``docs/estimate.md`` gives the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from rigs.config import check, setting
from rigs.config import is_int as _is_int
from rigs.config import is_real as _is_number

from ._field import METHODS
from ._lumisphere import EstimateError

__all__ = [
    "DEFAULT_CODEWORDS",
    "DEFAULT_DIFFUSE_RMS",
    "DEFAULT_LAMBDA",
    "PRESETS",
    "EstimateConfig",
]

# Linear RGB: about 1.2 times the simulated camera's noise (1 level in 8-bit sRGB is
# 0.0033 linear at mid grey).
DEFAULT_DIFFUSE_RMS = 0.004

# Default thin-plate weight per method, measured (tests/bench/bench_estimate.py): on the
# simulated gantry, the held-out samples' error against lambda. Pointwise fairing needs
# a strong prior (each point has some 36 samples, the nearest 6-10 degrees from a
# held-out direction: at 1e-3 it overshoots, 0.34 RMS linear against the median's
# 0.051); codebooks chosen per point overfit at small lambda too (FQ 256: 0.065 at 1e-3,
# 0.038 at 1); PFA's prototypes are fitted to all points and need less (0.034 at 0.3,
# 0.036 at 1e-3). The hybrid at s = 4 takes PFA's: on the default gantry's own
# geometry, four subspaces of q = 1 gave 33.69 dB over the union held out at 0.3 and
# 33.51 at 1. ``lam="auto"`` measures it per session instead.
DEFAULT_LAMBDA = {"fair": 3.0, "fq": 1.0, "pfa": 0.3, "hybrid": 0.3}
# Codebook size: FQ codewords; hybrid subspaces (4 of q = 1: on the front of all three of
# bench_front's worlds and above PFA q = 1 in each; 3 fell below it on the glossy world,
# 8 at lambda 1 too). Recorded, unused, for the other methods.
DEFAULT_CODEWORDS = {"fq": 256, "hybrid": 4}


def _lambda(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"expected a number or 'auto', found {text!r}") from None


def _shots(text: str) -> tuple[int, ...]:
    """Shot indices separated by commas (``3,11,19``)."""
    try:
        shots = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ValueError(f"expected shot indices separated by commas, found {text!r}") from None
    if not shots:
        raise ValueError("expected at least one shot index")
    return shots


@dataclass(frozen=True)
class EstimateConfig:
    """Settings of the ``estimate`` stage (Wood et al. 2000, Sec. 4 and 7).

    ``codewords`` and ``lam`` left at None take the method's measured default
    (:attr:`codebook_size`, :attr:`thin_plate_weight`).
    """

    error: ClassVar[type] = EstimateError

    method: str = setting(
        "hybrid", "fair, fq, pfa or hybrid (a few PFA subspaces: on the front of file bytes "
        "against held-out PSNR on the simulated worlds)", choices=METHODS,
    )  # fmt: skip
    codewords: int | None = setting(
        None, "FQ codebook size (default 256); hybrid: number of subspaces (default 4)"
    )
    dim: int = setting(1, "PFA / hybrid subspace dimension q (2: the paper's PFA)")
    lam: float | str | None = setting(
        None, "thin-plate weight (Sec. 4.2), or 'auto' to choose it by photos left out of "
        "the fit (default per method, measured: fair 3, fq 1, pfa 0.3, hybrid 0.3)",
        flag="--lambda", parse=_lambda,
    )  # fmt: skip
    mu: float = setting(1e-3, "PFA spring weight (Sec. 4.6)")
    subdivision: int = setting(
        4, "lumisphere subdivision s (4: 1026 vertices; 3: 258, a faster fit and about "
        "3.5 dB lower on the simulated worlds)",
    )  # fmt: skip
    heldout_every: int = setting(
        8, "every K-th photo (positions 0, K, 2K, ...) is held out of the fit for the "
        "report (0: none)", aliases=("--holdout",), metavar="K",
    )  # fmt: skip
    heldout_shots: tuple[int, ...] | None = setting(
        None, "hold out these shot indices instead of every K-th photo",
        metavar="I,J,...", parse=_shots,
    )  # fmt: skip
    exclude_within_deg: float = setting(
        0.0, "also leave out of the fit the photos within this angle of a held-out one, "
        "seen from the object's centre (the paper's Fig. 4 test; 0: none)",
        aliases=("--exclude-within",), metavar="DEG",
    )  # fmt: skip
    max_heldout_views: int = setting(8, "the report renders at most this many held-out photos")
    backdrop_level: int | None = setting(
        None, "grey level (0-254) at or below which a held-out photo's pixel is backdrop, "
        "for the report's coverage and union scores (default: the photo-mesh stage's "
        "backdrop level in a photos-only session, else 0: the simulated rigs' black)",
    )  # fmt: skip
    geometry: str = setting(
        "reconstruct", "reconstruct: the session's subdivision mesh and cameras; "
        "ground-truth: a simulated session's true mesh and cameras",
        choices=("reconstruct", "ground-truth"),
    )  # fmt: skip
    spacing_px: float = setting(
        1.0, "largest spacing of neighbouring grid points projected into any photo"
    )
    base_faces: int = setting(1000, "ground-truth geometry: faces of the base mesh K0")
    levels: int = setting(4, "ground-truth geometry: subdivision levels r")
    training_size: int = setting(10000, "FQ / PFA / hybrid: grid points the codebook is trained on")
    diffuse_rms: float = setting(
        DEFAULT_DIFFUSE_RMS, "points whose median-removed samples have a lower RMS (linear "
        "RGB) store their median only (0: fit every point)", metavar="RMS",
    )  # fmt: skip
    fill_holes: bool = setting(
        True, "unseen grid points get a median diffused over the surface and the nearest "
        "seen point's view-dependent part (off: left black)", aliases=("--no-fill",),
    )  # fmt: skip
    gather_cache: bool = setting(
        True, "keep the grid points and data lumispheres in SESSION/estimate/.gather/ and "
        "start from them when another run has the same geometry, photos, cameras, spacing "
        "and diffuse threshold (the field is the same to the bit either way)",
    )  # fmt: skip
    workers: int | None = setting(
        None, "local worker processes for the per-chunk work (default: one per core from "
        "100,000 grid points, in-process below; 1: in-process)", metavar="N",
    )  # fmt: skip
    scheduler: str | None = setting(
        None, "run the per-chunk work on a Dask distributed cluster (tcp://host:8786); its "
        "workers must see the session folder at the same path", metavar="ADDRESS",
    )  # fmt: skip

    def __post_init__(self) -> None:
        check(self, self.method in METHODS, "method", f"one of {METHODS}")
        check(self, self.geometry in ("reconstruct", "ground-truth"), "geometry",
              "'reconstruct' or 'ground-truth'")  # fmt: skip
        check(self, _is_int(self.codewords, 1, none=True), "codewords", "an integer >= 1")
        check(self, _is_int(self.dim, 1), "dim", "an integer >= 1")
        check(self, _is_int(self.subdivision, 0) and self.subdivision <= 5, "subdivision",
              "an integer from 0 to 5")  # fmt: skip
        lam = self.lam
        check(self, lam is None or lam == "auto" or (_is_number(lam) and lam > 0), "lam",
              "a number > 0 or 'auto'")  # fmt: skip
        check(self, _is_number(self.mu) and self.mu >= 0, "mu", "a number >= 0")
        check(self, _is_int(self.heldout_every, 0) and self.heldout_every != 1,
              "heldout_every", "0 or an integer >= 2")  # fmt: skip
        check(self, _is_number(self.spacing_px) and self.spacing_px > 0, "spacing_px",
              "a number > 0 (pixels)")  # fmt: skip
        check(self, _is_number(self.diffuse_rms) and self.diffuse_rms >= 0, "diffuse_rms",
              "a number >= 0 (linear RGB)")  # fmt: skip
        check(self, _is_number(self.exclude_within_deg) and 0 <= self.exclude_within_deg < 180,
              "exclude_within_deg", "an angle in [0, 180) degrees")  # fmt: skip
        check(self, _is_int(self.max_heldout_views, 0), "max_heldout_views", "an integer >= 0")
        check(self, self.backdrop_level is None or _is_int(self.backdrop_level, 0, 254),
              "backdrop_level", "a grey level from 0 to 254")  # fmt: skip
        check(self, _is_int(self.base_faces, 4), "base_faces", "an integer >= 4")
        check(self, _is_int(self.levels, 0) and self.levels <= 8, "levels", "0 to 8")
        check(self, _is_int(self.training_size, 1), "training_size", "an integer >= 1")
        check(self, _is_int(self.workers, 1, none=True), "workers", "an integer >= 1")
        check(self, self.workers is None or self.scheduler is None, "workers",
              "no count with a scheduler (its workers run the chunks)")  # fmt: skip
        if self.heldout_shots is not None:
            shots = tuple(sorted({int(k) for k in self.heldout_shots}))
            check(self, len(shots) > 0, "heldout_shots", "at least one shot index")
            object.__setattr__(self, "heldout_shots", shots)
        check(self, not self.exclude_within_deg or self.heldout_every or self.heldout_shots,
              "exclude_within_deg", "held-out photos to measure the angle from "
              "(heldout_every or heldout_shots)")  # fmt: skip

    @property
    def codebook_size(self) -> int:
        """``codewords``, or the method's default."""
        return int(DEFAULT_CODEWORDS.get(self.method, 256) if self.codewords is None
                   else self.codewords)  # fmt: skip

    @property
    def thin_plate_weight(self) -> float | str:
        """``lam``, or the method's measured default (``"auto"`` stays ``"auto"``)."""
        if self.lam is None:
            return DEFAULT_LAMBDA[self.method]
        return self.lam if self.lam == "auto" else float(self.lam)


# Named settings (in the way of hloc's ``confs``): the default, and the paper's PFA
# (q = 2 at s = 3, the default before the hybrid; bench_demo measures the two side by
# side: 29.91 dB against 33.68 on the demo, 0.66 MB against 0.61).
PRESETS = {
    "default": EstimateConfig(),
    "paper-pfa": EstimateConfig(method="pfa", dim=2, subdivision=3),
}
