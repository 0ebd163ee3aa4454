"""The session folder's layout: every path a stage reads or writes, in one place.

A session is one folder (DESIGN.md section 3). Paths here are relative to it, with
forward slashes, as ``Session.path`` takes them and as the manifest (``session.json``)
records them. Each artefact has one owner, the stage that writes it; the owner's package
exports the artefact's reader (for example ``reconstruct.read_cameras``), and every
other stage goes through that reader rather than parsing the file itself.

::

    rig.toml                      the rig file the session was captured with (capture)
    session.json                  the manifest: stages, settings, inputs, outputs
    log.txt                       every command run on the session, and what it said
    capture/shots.jsonl           one record per photo (capture, import-photos)
    capture/scans.jsonl           one record per range scan (capture, import-scans)
    capture/images/NNNN.png       the photos
    capture/originals/NNNN.*      the camera's own files (RAW, JPEG), where it gives them
    capture/scans/NNN.ply         the range scans
    capture/plan.json             the planned poses and their order
    capture/contact-sheet.png     every photo, small
    capture/calib/intrinsics.json calibrate-intrinsics
    capture/calib/hand_eye.json   calibrate-hand-eye
    capture/import-*.json         what an import read, for a rerun to compare
    reconstruct/registration.json register: each scan's pose
    reconstruct/merged.ply        merge: the closed surface
    reconstruct/base.ply          basemesh: K0
    reconstruct/subdiv.npz        basemesh: every level of the subdivision
    reconstruct/cameras.json      cameras: every photo's pose (or why it has none)
    estimate/RUN/                 one estimate: photograph.slf, slf.npz, report.json
    estimate/.gather/             the gathered data lumispheres, shared by runs
    render/RUN/                   renders, photo | render | difference sheets
    ground_truth/                 simulated sessions only: the world's truth
"""

from __future__ import annotations

__all__ = [
    "BASE", "CAMERAS", "CONTACT_SHEET", "ESTIMATE_DIR", "GT_CAMERAS", "GT_MESH",
    "GT_PLATFORM", "GT_SCANS", "GT_WORLD", "HAND_EYE", "IMAGES_DIR", "IMPORT_PHOTOS",
    "IMPORT_SCANS", "INTRINSICS", "LOG", "MANIFEST", "MERGED", "PLAN", "REGISTRATION",
    "RENDER_DIR", "RIG", "SCANS", "SCANS_DIR", "SHOTS", "SUBDIV", "estimate_run",
    "missing_hint", "render_run", "scan_file", "shot_image",
]  # fmt: skip

RIG = "rig.toml"
MANIFEST = "session.json"
LOG = "log.txt"

SHOTS = "capture/shots.jsonl"
SCANS = "capture/scans.jsonl"
IMAGES_DIR = "capture/images"
SCANS_DIR = "capture/scans"
PLAN = "capture/plan.json"
CONTACT_SHEET = "capture/contact-sheet.png"
INTRINSICS = "capture/calib/intrinsics.json"
HAND_EYE = "capture/calib/hand_eye.json"
IMPORT_SCANS = "capture/import-scans.json"
IMPORT_PHOTOS = "capture/import-photos.json"

REGISTRATION = "reconstruct/registration.json"
MERGED = "reconstruct/merged.ply"
BASE = "reconstruct/base.ply"
SUBDIV = "reconstruct/subdiv.npz"
CAMERAS = "reconstruct/cameras.json"

ESTIMATE_DIR = "estimate"
RENDER_DIR = "render"

GT_CAMERAS = "ground_truth/cameras.json"
GT_SCANS = "ground_truth/scans.json"
GT_WORLD = "ground_truth/world.json"
GT_MESH = "ground_truth/mesh.ply"
GT_PLATFORM = "ground_truth/platform.ply"


def shot_image(index: int) -> str:
    """The photo of shot ``index`` as the capture writes it."""
    return f"{IMAGES_DIR}/{index:04d}.png"


def scan_file(index: int) -> str:
    """The range scan ``index`` as the capture writes it."""
    return f"{SCANS_DIR}/{index:03d}.ply"


def estimate_run(name: str) -> str:
    """The folder of one estimate run (``estimate/<run>``)."""
    return f"{ESTIMATE_DIR}/{name}"


def render_run(name: str) -> str:
    """The folder of one render run (``render/<run>``)."""
    return f"{RENDER_DIR}/{name}"


# What writes each artefact a later stage reads, and what that step needs in turn.
_MAKES = {
    SHOTS: ("capture the photos with slf-capture SESSION --rig FILE, or import them with "
            "slf-capture SESSION import-photos", ()),
    SCANS: ("the session has no range scans: import them with slf-capture SESSION "
            "import-scans, or make the mesh from the photos with slf-reconstruct SESSION "
            "photo-mesh", ()),
    REGISTRATION: ("run slf-reconstruct SESSION, whose register stage writes it", (SCANS,)),
    MERGED: ("run slf-reconstruct SESSION, whose merge stage writes it", (REGISTRATION,)),
    BASE: ("run slf-reconstruct SESSION, whose basemesh stage writes it", (MERGED,)),
    SUBDIV: ("run slf-reconstruct SESSION, whose basemesh stage writes it", (MERGED,)),
    CAMERAS: ("run slf-reconstruct SESSION, whose cameras stage writes it", (SHOTS,)),
}  # fmt: skip


def missing_hint(exists, rel: str) -> str:
    """The one step to take when ``rel`` is missing: the step that writes the first
    missing link of the chain behind it (a merge without scans is told to import the
    scans, not to register them first).

    Parameters
    ----------
    exists : callable(rel) -> bool
        Whether the session holds ``rel`` (``lambda rel: session.path(rel).exists()``).
    rel : str
        The missing artefact, session-relative.
    """
    if rel.startswith("ground_truth/"):
        return "a simulated session's ground_truth/ is written by slf-capture"
    makes = dict(_MAKES)
    if exists(SHOTS) and not exists(SCANS):  # photos only: the mesh from the photos
        makes[MERGED] = ("run slf-reconstruct SESSION, whose photo-mesh stage makes the "
                         "mesh from the photos (no range scans here)", (CAMERAS,))  # fmt: skip
    while True:
        step, needs = makes.get(rel, (f"no stage writes {rel}", ()))
        missing = [n for n in needs if not exists(n)]
        if not missing:
            return step
        rel = missing[0]
