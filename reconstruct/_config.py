"""The geometry stages' settings: one frozen config per stage (``rigs.config``).

``slf-reconstruct``'s flags, their help and ``docs/commands.md`` are built from these
definitions; the stages validate nothing of their own beyond what only the session can
tell (a named scan that is not there, a rig mode without axis readings).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from rigs.config import check, is_int, is_real, setting

from ._errors import ReconstructError
from ._scans import DEFAULT_SMOOTH_CELLS

__all__ = ["BasemeshConfig", "CamerasConfig", "MergeConfig", "PhotoMeshConfig", "RegisterConfig"]


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of the ``register`` stage (ICP of the range scans)."""

    error: ClassVar[type] = ReconstructError

    anchor: str | None = setting(
        None, "the scan that keeps its prior pose (its file name; default the first)"
    )


@dataclass(frozen=True)
class MergeConfig:
    """Settings of the ``merge`` stage (the volumetric merge of the registered scans)."""

    error: ClassVar[type] = ReconstructError

    voxel_mm: float | None = setting(None, "voxel size (default: the scans' sample spacing)")
    smooth_cells: int = setting(
        DEFAULT_SMOOTH_CELLS, "half-width in grid cells of the quadric fit that averages each "
        "scan's range noise before merging (0: the raw ranges)",
    )  # fmt: skip
    fill_holes: bool = setting(
        True, "fill what no scan saw by volumetric diffusion, a closed surface (off: left open)"
    )

    def __post_init__(self) -> None:
        v = self.voxel_mm
        check(self, v is None or (is_real(v) and v > 0), "voxel_mm",
              "a size > 0 in millimetres")  # fmt: skip
        check(self, is_int(self.smooth_cells, 0), "smooth_cells", "an integer >= 0")

    @property
    def voxel_m(self) -> float | None:
        """``voxel_mm`` in metres (the session's unit)."""
        return None if self.voxel_mm is None else self.voxel_mm / 1000


@dataclass(frozen=True)
class BasemeshConfig:
    """Settings of the ``basemesh`` stage (Wood et al. 2000, Sec. 3: K0 and its levels)."""

    error: ClassVar[type] = ReconstructError

    base_faces: int = setting(1000, "target face count of the base mesh K0")
    levels: int = setting(4, "subdivision levels r snapped onto the merged surface")

    def __post_init__(self) -> None:
        check(self, is_int(self.base_faces, 4), "base_faces", "an integer >= 4")
        check(self, is_int(self.levels, 0, 8), "levels", "an integer from 0 to 8")


CONTOURS = ("auto", "on", "off")


@dataclass(frozen=True)
class CamerasConfig:
    """Settings of the ``cameras`` stage (photo-to-mesh pose refinement)."""

    error: ClassVar[type] = ReconstructError

    mode: str | None = setting(
        None, "pose model: rig (one rig pose, per-shot axis readings), free (a pose per "
        "photo), or priors (the shots' prior poses as they are, nothing refined: a data "
        "set's published calibration); default rig when every photo has axis readings and "
        "the session a rig file",
        choices=("rig", "free", "priors"),
    )  # fmt: skip
    mesh: str | None = setting(
        None, "mesh to register to, session-relative or absolute (default reconstruct/merged.ply)"
    )
    photos_only: bool = setting(
        False, "bundle adjustment of the photos against the pose priors, no mesh",
        aliases=("--no-mesh",),
    )  # fmt: skip
    max_features: int = setting(4000, "SIFT keypoints per photo", aliases=("--features",))
    neighbours: int = setting(8, "photos each photo is matched with (the nearest by prior pose)")
    remeasure: bool = setting(
        True, "after a first refinement, re-measure the observations by aligning mesh-warped "
        "patches, then refine again (off: keep the SIFT positions)",
        aliases=("--no-remeasure",),
    )  # fmt: skip
    contours: str = setting(
        "auto", "rig mode: fit the mesh's outline to the photos' dark background (auto: when "
        "the features leave a turn weakly pinned and at least 5% of the pixels are "
        "background); photos only: the outlines' epipolar tangencies (auto: when the "
        "features leave photos unsolved, the session has no scans, and the frame clips "
        "at most half the outlines)",
        choices=CONTOURS,
    )  # fmt: skip
    background_level: int = setting(
        0, "grey level (0-254) at or below which a pixel is background (0: the simulated "
        "rigs'; a real black backdrop needs a few levels)",
    )  # fmt: skip
    outline_level: int = setting(
        48, "photos only: grey level (1-254) of the outlines whose epipolar tangencies pin the "
        "poses (48: Middlebury's recipe, 0.19 of full scale)",
    )  # fmt: skip
    correspondences: str | None = setting(
        None, "manual mode: a JSON file of hand-picked 2D-3D pairs per photo, solved by PnP",
        metavar="FILE.json",
    )  # fmt: skip

    def __post_init__(self) -> None:
        check(self, self.mode in (None, "rig", "free", "priors"), "mode",
              "'rig', 'free', 'priors' or None")  # fmt: skip
        check(self, is_int(self.max_features, 1), "max_features", "an integer >= 1")
        check(self, is_int(self.neighbours, 1), "neighbours", "an integer >= 1")
        check(self, self.contours in CONTOURS, "contours", "one of auto, on, off")
        check(self, is_int(self.background_level, 0, 254), "background_level",
              "a grey level from 0 to 254")  # fmt: skip
        check(self, is_int(self.outline_level, 1, 254), "outline_level",
              "a grey level from 1 to 254")  # fmt: skip
        check(self, not (self.mode == "rig" and self.photos_only), "photos_only",
              "free mode (no rig pose without a mesh)", "with mode 'rig'")  # fmt: skip

    @property
    def contours_choice(self) -> bool | None:
        """``contours`` as the stage uses it: True (on), False (off), None (auto)."""
        return {"auto": None, "on": True, "off": False}[self.contours]


FLOORS = ("auto", "off")


@dataclass(frozen=True)
class PhotoMeshConfig:
    """Settings of the ``photo-mesh`` stage (geometry from the photos: silhouettes, a
    visual hull, plane-sweep depth maps fused by the volumetric merge)."""

    error: ClassVar[type] = ReconstructError

    backdrop_level: int = setting(
        8, "grey level (0-254) at or below which a pixel is backdrop: the silhouettes' "
        "threshold (8 works for the simulator's black and Middlebury's near-black backdrop)",
    )  # fmt: skip
    photo_voxel_mm: float = setting(0.5, "finest voxel of the hull and of the fusion")
    hull_tolerance_px: float = setting(
        0.5, "a voxel projecting this close outside a silhouette is kept (the poses' and "
        "the outlines' error, pixels)",
    )  # fmt: skip
    hull_misses: int = setting(
        0, "photos that may see a voxel off their silhouette before it is carved: a real "
        "object's shadows darker than the backdrop level carve it away otherwise (0: the "
        "strict visual hull, for a backdrop no part of the object matches)",
    )  # fmt: skip
    silhouette_holes_pct: float = setting(
        1.0, "backdrop-dark holes inside a silhouette smaller than this percentage of its "
        "area are filled (shadows and dark spots on the object; 0: none)",
    )  # fmt: skip
    silhouette_median_px: int = setting(
        5, "median filter over each silhouette, pixels (odd; 0: none): takes the ragged "
        "edge of a real photo's outline",
    )  # fmt: skip
    hull_levels: int = setting(5, "coarse-to-fine levels of the carving (the coarsest cells "
                               "span 2^(levels-1) voxels)")  # fmt: skip
    refine: bool = setting(
        False, "depth maps by plane sweep, fused with the hull where two neighbours agree: "
        "the concavities no outline shows (minutes more: one plane sweep per photo)",
        aliases=("!--hull-only",),
    )  # fmt: skip
    heldout_every: int = setting(
        8, "every K-th placed photo (positions 0, K, 2K, ...: the photos the estimate holds "
        "out by default) is left out of the geometry, so the estimate's held-out scores are "
        "of photos nothing was fitted to (0: use every photo)", aliases=("--holdout",),
        metavar="K",
    )  # fmt: skip
    sweep_neighbours: int = setting(4, "photos each depth map is correlated with (nearest "
                                    "viewing directions)")  # fmt: skip
    depth_step_mm: float = setting(0.2, "step of the depth hypotheses along each ray")
    max_depth_mm: float = setting(30.0, "longest stretch of a ray searched behind the hull")
    min_ncc: float = setting(0.6, "depths correlating worse (best half of the neighbours) "
                             "are dropped")  # fmt: skip
    hull_weight: float = setting(
        0.1, "the hull's vote in the depth maps' fusion where they fall silent (a depth "
        "sample weighs up to 1; 0: no vote, the gaps closed by diffusion)",
    )  # fmt: skip
    depth_agree_mm: float = setting(
        0.5, "a depth is kept where two neighbouring photos' depth maps agree with it "
        "this closely",
    )  # fmt: skip
    depth_smooth_cells: int = setting(
        3, "each depth map smoothed over this many cells before the fusion (0: none)"
    )
    floor: str = setting(
        "auto", "cut the object at the platform's top (auto: for sessions with a turntable or "
        "gantry rig file, the rig frame's z = 0; off: no platform)", choices=FLOORS,
    )  # fmt: skip

    def __post_init__(self) -> None:
        check(self, is_int(self.backdrop_level, 0, 254), "backdrop_level",
              "a grey level from 0 to 254")  # fmt: skip
        for name in ("photo_voxel_mm", "depth_step_mm", "max_depth_mm", "depth_agree_mm"):
            value = getattr(self, name)
            check(self, is_real(value) and value > 0, name, "a size > 0 in millimetres")
        check(self, is_int(self.hull_levels, 1, 10), "hull_levels", "an integer from 1 to 10")
        check(self, is_real(self.silhouette_holes_pct) and 0 <= self.silhouette_holes_pct
              <= 100, "silhouette_holes_pct", "a percentage from 0 to 100")  # fmt: skip
        check(self, is_int(self.hull_misses, 0), "hull_misses", "an integer >= 0")
        check(self, is_real(self.hull_tolerance_px) and self.hull_tolerance_px >= 0,
              "hull_tolerance_px", "a distance >= 0 in pixels")  # fmt: skip
        median = self.silhouette_median_px
        check(self, is_int(median, 0, 31) and (median == 0 or median % 2 == 1),
              "silhouette_median_px", "0 or an odd number of pixels up to 31")  # fmt: skip
        check(self, is_int(self.sweep_neighbours, 1), "sweep_neighbours", "an integer >= 1")
        check(self, is_int(self.heldout_every, 0) and self.heldout_every != 1,
              "heldout_every", "0 or an integer >= 2")  # fmt: skip
        check(self, is_int(self.depth_smooth_cells, 0, 20), "depth_smooth_cells",
              "an integer from 0 to 20")  # fmt: skip
        check(self, is_real(self.hull_weight) and self.hull_weight >= 0, "hull_weight",
              "a weight >= 0")  # fmt: skip
        check(self, is_real(self.min_ncc) and -1 <= self.min_ncc <= 1, "min_ncc",
              "a correlation from -1 to 1")  # fmt: skip
        check(self, self.floor in FLOORS, "floor", "auto or off")
