"""Sessions: the session folder and its manifest, pose planning, the capture run engine."""

from . import command, layout
from ._atomic import (
    WriteError,
    append_jsonl,
    atomic_write_bytes,
    atomic_write_files,
    atomic_write_json,
    atomic_write_text,
    read_jsonl,
    sha256_bytes,
    sha256_file,
    sha256_json,
    write_new_bytes,
)
from ._calib import (
    HandEyeCalibration,
    IntrinsicsCalibration,
    board_pose,
    calibrate_hand_eye,
    calibrate_intrinsics,
    charuco_board,
    detect_charuco,
    rig_from_arm,
)
from ._calib_stage import BoardSpec, run_calibrate_hand_eye, run_calibrate_intrinsics
from ._config import (
    CaptureConfig,
    HandEyeConfig,
    ImportPhotosConfig,
    ImportScansConfig,
    IntrinsicsConfig,
)
from ._contact import contact_sheet
from ._errors import CaptureError
from ._import_common import perturb_poses
from ._import_middlebury import (
    MiddleburyView,
    import_photos_middlebury,
    parse_middlebury_par,
    run_import_photos,
    write_middlebury_par,
)
from ._import_stanford import (
    StanfordConf,
    StanfordScan,
    import_scans_stanford,
    parse_stanford_conf,
    run_import_scans,
    write_stanford_conf,
)
from ._plan import CapturePlan, PlannedShot, fibonacci_zone, order_poses, plan_capture
from ._progress import ProgressPrinter
from ._run import CapturePaused, CaptureStopped, plan_only, run_capture
from ._session import (
    SESSION_SCHEMA,
    Session,
    SessionError,
    StageOutput,
    StageResult,
    code_version,
    run_stage,
    stage_status,
)

__all__ = [
    "BoardSpec",
    "HandEyeConfig",
    "ImportPhotosConfig",
    "ImportScansConfig",
    "IntrinsicsConfig",
    "run_calibrate_hand_eye",
    "run_calibrate_intrinsics",
    "run_import_photos",
    "run_import_scans",
    "command",
    "layout",
    "ProgressPrinter",
    "CaptureError",
    "CaptureConfig",
    "CapturePaused",
    "CapturePlan",
    "CaptureStopped",
    "HandEyeCalibration",
    "IntrinsicsCalibration",
    "MiddleburyView",
    "PlannedShot",
    "SESSION_SCHEMA",
    "Session",
    "SessionError",
    "StageOutput",
    "StageResult",
    "StanfordConf",
    "StanfordScan",
    "WriteError",
    "append_jsonl",
    "atomic_write_bytes",
    "atomic_write_files",
    "atomic_write_json",
    "atomic_write_text",
    "board_pose",
    "calibrate_hand_eye",
    "calibrate_intrinsics",
    "charuco_board",
    "code_version",
    "contact_sheet",
    "detect_charuco",
    "fibonacci_zone",
    "import_photos_middlebury",
    "import_scans_stanford",
    "order_poses",
    "parse_middlebury_par",
    "parse_stanford_conf",
    "perturb_poses",
    "plan_capture",
    "plan_only",
    "read_jsonl",
    "rig_from_arm",
    "run_capture",
    "run_stage",
    "sha256_bytes",
    "sha256_file",
    "sha256_json",
    "stage_status",
    "write_middlebury_par",
    "write_new_bytes",
    "write_stanford_conf",
]
