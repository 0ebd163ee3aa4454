"""The capture package's stage settings (``rigs.config``): the capture run, the two
imports and the two calibrations. ``slf-capture``'s flags are built from them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from rigs.config import check, is_int, is_real, setting

from ._errors import CaptureError

__all__ = [
    "CaptureConfig", "HandEyeConfig", "ImportPhotosConfig", "ImportScansConfig",
    "IntrinsicsConfig", "ResponseConfig",
]  # fmt: skip

DEFAULT_BOARD = "10x7:0.02:0.015:DICT_5X5_100"


@dataclass(frozen=True)
class CaptureConfig:
    """Settings of one capture run (the rig itself comes from its rig file)."""

    error: ClassVar[type] = CaptureError

    num_shots: int | None = setting(
        None, "photos (gantry) or photos per ring (turntable); default: the rig file's",
        flag="--shots", metavar="N",
    )  # fmt: skip
    scans: bool = setting(True, "take the range scans too (when the rig has a scanner)")
    resume: bool = setting(False, "continue a capture that stopped part-way")
    force: bool = setting(
        False, "retake a finished capture (the old one is moved to superseded/, not deleted)"
    )
    real_time: bool = setting(False, "simulated rigs: move on the wall clock, not a virtual one")
    accept_checks: bool = setting(
        False, "with --resume, after a pause by a [checks] check: keep the retake of a "
        "shot found blurred whatever its sharpness, and make this resume's revisit of the "
        "first pose the reference of later revisits",
    )  # fmt: skip
    should_stop: Callable[[], bool] | None = setting(
        None, "polled between shots: True ends the run cleanly after the current shot",
        cli=False,
    )  # fmt: skip

    def __post_init__(self) -> None:
        n = self.num_shots
        check(self, is_int(n, 1, none=True), "num_shots",
              "a positive integer")  # fmt: skip


@dataclass(frozen=True)
class ImportScansConfig:
    """Range scans from a scanner's software into the session (Stanford layout)."""

    error: ClassVar[type] = CaptureError

    stanford_conf: str | None = setting(
        None, "bun.conf-style file: 'bmesh FILE tx ty tz qx qy qz qw' lines (required)",
        metavar="PATH",
    )  # fmt: skip
    scans_dir: str | None = setting(
        None, "folder of the scans (default: the conf file's)", flag="--scans", metavar="DIR"
    )

    def __post_init__(self) -> None:
        check(self, bool(self.stanford_conf), "stanford_conf", "a .conf file", "none")


@dataclass(frozen=True)
class ImportPhotosConfig:
    """Calibrated photos into the session (Middlebury layout)."""

    error: ClassVar[type] = CaptureError

    middlebury: str | None = setting(
        None, "Middlebury xxx_par.txt: 'name k11..k33 r11..r33 t1 t2 t3' lines (required)",
        metavar="PATH",
    )  # fmt: skip
    images_dir: str | None = setting(
        None, "folder of the images (default: the par file's)", flag="--images", metavar="DIR"
    )
    image_turns: str = setting(
        "auto", "quarter turns clockwise that bring the files back to their calibrated "
        "orientation (auto: measured from epipolar geometry)",
        choices=("auto", "0", "1", "2", "3"),
    )  # fmt: skip

    def __post_init__(self) -> None:
        check(self, bool(self.middlebury), "middlebury", "a _par.txt file", "none")
        check(self, str(self.image_turns) in ("auto", "0", "1", "2", "3"), "image_turns",
              "auto or 0 to 3 quarter turns")  # fmt: skip

    @property
    def turns(self) -> str | int:
        """``image_turns`` as the import takes it: "auto" or an int."""
        return "auto" if self.image_turns == "auto" else int(self.image_turns)


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Camera intrinsics from photos of a ChArUco board."""

    error: ClassVar[type] = CaptureError

    images: str | None = setting(None, "folder of board photos (required)", metavar="DIR")
    board: str = setting(
        DEFAULT_BOARD, "the ChArUco board: squares, square and marker size (metres), "
        "dictionary", metavar="SXxSY:SQUARE_M:MARKER_M[:DICT]",
    )  # fmt: skip

    def __post_init__(self) -> None:
        check(self, bool(self.images), "images", "a folder of board photos", "none")
        _check_board(self)


@dataclass(frozen=True)
class HandEyeConfig:
    """The gantry's hand-eye calibration from a session's photos of a board."""

    error: ClassVar[type] = CaptureError

    board: str = setting(
        DEFAULT_BOARD, "the ChArUco board: squares, square and marker size (metres), "
        "dictionary", metavar="SXxSY:SQUARE_M:MARKER_M[:DICT]",
    )  # fmt: skip
    method: str = setting(
        "tsai", "the first method tried; the others are fallbacks",
        choices=("tsai", "park", "daniilidis"),
    )  # fmt: skip

    def __post_init__(self) -> None:
        check(self, self.method in ("tsai", "park", "daniilidis"), "method",
              "tsai, park or daniilidis")  # fmt: skip
        _check_board(self)


@dataclass(frozen=True)
class ResponseConfig:
    """The camera's response from this session's bracketed photos of a static scene."""

    error: ClassVar[type] = CaptureError

    method: str = setting(
        "wls", "wls: our weighted least squares (Debevec-Malik); opencv-debevec, "
        "opencv-robertson: OpenCV's calibrators", choices=("wls", "opencv-debevec",
                                                            "opencv-robertson"),
    )  # fmt: skip
    smoothness: float = setting(
        1000.0, "weight of the curve's second differences (wls, opencv-debevec)",
        metavar="LAMBDA",
    )  # fmt: skip
    samples: int = setting(
        20000, "pixels sampled, spread over the levels (wls, opencv-debevec)", metavar="N"
    )

    def __post_init__(self) -> None:
        check(self, self.method in ("wls", "opencv-debevec", "opencv-robertson"), "method",
              "wls, opencv-debevec or opencv-robertson")  # fmt: skip
        check(
            self, is_real(self.smoothness) and self.smoothness >= 0, "smoothness", "a number >= 0"
        )
        check(self, is_int(self.samples, 10), "samples", "an integer >= 10")


def _check_board(config) -> None:
    from ._calib_stage import BoardSpec

    try:
        BoardSpec.parse(config.board)
    except CaptureError as exc:
        text = str(exc).removeprefix("--board: ").removeprefix("board: ")
        exc = CaptureError(f"board: {text}")
        exc.field, exc.flag = "board", "--board"
        raise exc from None
