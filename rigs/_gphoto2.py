"""A tethered DSLR or mirrorless camera through libgphoto2 (the ``gphoto2`` binding), with
shutter, aperture, ISO, white balance and focus mode locked for the whole session.

A surface light field is fitted to many photos at once, so every photo must share one
exposure and one colour response: each setting is written once, read back from a fresh
copy of the camera's configuration and recorded in every shot. RAW files are decoded
through libraw (``rawpy``) to 16-bit linear RGB with the camera's white balance and no
tone curve, so pixel values stay proportional to radiance times exposure time; JPEG
files, where the rig asks for them, stay 8-bit sRGB.

libgphoto2 names a setting differently per brand (Canon ``shutterspeed``, Nikon
``shutterspeed2``, ``f-number``), so each setting has a short list of widget names and
the first the camera offers is used. Every binding call is wrapped: a
``gphoto2.GPhoto2Error`` becomes a :class:`RigError` naming the camera, what was being
done and what to check, which the capture stage turns into a pause with the resume
command. ``python -m rigs._gphoto2`` lists the cameras found and their settings.
"""

from __future__ import annotations

import io
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ._config import CameraConfig, GPhoto2Config
from ._errors import RigError

__all__ = ["GPhoto2Camera", "list_cameras", "parse_aperture", "parse_shutter"]

# Widget names per setting, first match wins: Canon, Nikon, Sony and others.
ALIASES: dict[str, tuple[str, ...]] = {
    "shutter": ("shutterspeed", "shutterspeed2", "exposuretime"),
    "aperture": ("aperture", "f-number", "fnumber"),
    "iso": ("iso", "isospeed"),
    "white_balance": ("whitebalance", "whitebalance2"),
    "focus_mode": ("focusmode", "focusmode2", "focus-mode"),
    "image_format": ("imageformat", "imagequality"),
}
# Left to the camera, these would change from shot to shot: an automatic value is refused.
_MUST_BE_MANUAL = ("shutter", "aperture", "iso", "white_balance")
# Values that are the same setting written another way ("f/8" and "8", "1/100" and
# "0.0100s") match when their numbers agree this closely; camera steps are >= 1/3 stop.
_NUMERIC_TOLERANCE = 0.02
# libraw scales the raw white level (black subtracted) to full scale: no automatic
# brightening, and no guessing a lower white level from the image's own maximum.
WHITE_LEVEL = 65535

_HINTS = {
    "GP_ERROR_MODEL_NOT_FOUND": "no camera found: is it connected by USB, switched on, "
    "and not asleep? `gphoto2 --auto-detect` or `python -m rigs._gphoto2` lists cameras",
    "GP_ERROR_IO_USB_CLAIM": "another program holds the camera: close it (on Linux often "
    "gvfs-gphoto2-volume-monitor or a photo importer)",
    "GP_ERROR_IO": "the camera stopped answering: check the cable and the battery, and "
    "turn off the camera's auto power-off",
    "GP_ERROR_IO_USB_FIND": "the camera is gone from the USB bus: check the cable",
    "GP_ERROR_TIMEOUT": "the camera did not answer in time: check the cable and the battery",
    "GP_ERROR_CAMERA_BUSY": "the camera is busy (still writing to the card, or focusing)",
    "GP_ERROR_UNKNOWN_PORT": "unknown port: `gphoto2 --auto-detect` lists the ports",
    "GP_ERROR_NO_SPACE": "the card is full: free space (keep_on_card = false deletes "
    "each photo after download)",
}


def parse_shutter(text: str) -> float | None:
    """Seconds of a shutter choice (``"1/60"``, ``"0.5"``, ``"30"``, ``"0.0100s"``,
    ``'2"'``); ``None`` for anything else (``"bulb"``, ``"auto"``)."""
    value = text.strip().lower().rstrip('s"').strip()
    match = re.fullmatch(r"(\d+(?:\.\d+)?)\s*/\s*(\d+(?:\.\d+)?)", value)
    if match:
        numerator, denominator = float(match[1]), float(match[2])
        return numerator / denominator if denominator > 0 else None
    if re.fullmatch(r"\d+(?:\.\d+)?", value):
        seconds = float(value)
        return seconds if seconds > 0 else None
    return None


def parse_aperture(text: str) -> float | None:
    """The f-number of ``"8"``, ``"f/8"``, ``"F5.6"``; ``None`` otherwise."""
    match = re.fullmatch(r"(?:f\s*/?\s*)?(\d+(?:\.\d+)?)", text.strip().lower())
    return float(match[1]) if match and float(match[1]) > 0 else None


def _parse_iso(text: str) -> float | None:
    match = re.fullmatch(r"(?:iso\s*)?(\d+)", text.strip().lower())
    return float(match[1]) if match and int(match[1]) > 0 else None


_NUMBERS: dict[str, Callable[[str], float | None]] = {
    "shutter": parse_shutter,
    "aperture": parse_aperture,
    "iso": _parse_iso,
}


def _is_auto(value: str) -> bool:
    text = str(value).strip().lower()
    return "auto" in text or text == "awb"


def _match_choice(setting: str, asked: str, choices: list[str]) -> str | None:
    """The camera's choice that is ``asked``: the same text, or the same number."""
    for choice in choices:
        if choice == asked:
            return choice
    for choice in choices:
        if choice.strip().lower() == asked.strip().lower():
            return choice
    parse = _NUMBERS.get(setting)
    wanted = parse(asked) if parse else None
    if wanted is None:
        return None
    near = [(abs(v / wanted - 1.0), c) for c in choices if (v := parse(c)) is not None]
    near = [item for item in near if item[0] <= _NUMERIC_TOLERANCE]
    return min(near)[1] if near else None


def _load_gphoto2():
    try:
        import gphoto2
    except ImportError:
        raise RigError(
            "camera gphoto2: the driver needs the gphoto2 Python binding: pip install gphoto2"
        ) from None
    return gphoto2


class GPhoto2Camera:
    """A libgphoto2 camera implementing ``rigs.Camera``.

    Parameters
    ----------
    config : GPhoto2Config
        The rig file's ``[camera.gphoto2]`` table.
    width, height : int
        The photo's size in pixels, as the rig file (and the calibration) give it; a photo
        of another size is an error.
    gp_module : module-like, optional
        The ``gphoto2`` binding (imported at ``configure`` when None), or a twin speaking
        its API (``rigs.sim._gphoto2_twin.GPhoto2Twin``).
    """

    def __init__(self, config: GPhoto2Config, *, width: int, height: int, gp_module: Any = None):
        self.config = config
        self.width = width
        self.height = height
        self._gp = gp_module
        self._camera = None
        self._original: tuple[str, bytes] | None = None  # the last photo's own file
        self._where = f"port {config.port}" if config.port else "first camera found"
        self._widgets: dict[str, str] = {}
        self._locked_shutter: str | None = None
        self._exposure_s: float | None = None
        self.settings: dict[str, Any] = {}

    @classmethod
    def from_config(cls, config: CameraConfig, **kwargs: Any) -> GPhoto2Camera:
        """From the rig file's ``[camera]`` table (``[camera.gphoto2]`` optional)."""
        return cls(
            config.gphoto2 or GPhoto2Config(), width=config.width, height=config.height, **kwargs
        )

    # -- helpers ---------------------------------------------------------------------------

    def _fail(self, what: str) -> RigError:
        return RigError(f"camera gphoto2 ({self._where}): {what}")

    def _call(self, what: str, function: Callable, *args: Any) -> Any:
        """``function(*args)``, a binding error turned into a RigError saying what to check."""
        gp = self._gp
        try:
            return function(*args)
        except gp.GPhoto2Error as exc:
            hint = next(
                (text for name, text in _HINTS.items() if getattr(gp, name, None) == exc.code),
                "",
            )
            raise self._fail(f"{what}: {exc}" + (f" ({hint})" if hint else "")) from exc

    def _find_widget(self, tree: Any, setting: str) -> Any:
        """The setting's widget under the first name the camera offers, or None."""
        gp = self._gp
        for name in ALIASES[setting]:
            try:
                return tree.get_child_by_name(name)
            except gp.GPhoto2Error:
                continue
        return None

    @staticmethod
    def _choices(widget: Any) -> list[str]:
        return [str(widget.get_choice(i)) for i in range(widget.count_choices())]

    def _fresh_values(self) -> dict[str, str]:
        """Every locked setting as a new ``get_config`` reads it."""
        tree = self._call("read the configuration", self._camera.get_config)
        values = {}
        for setting, name in self._widgets.items():
            values[setting] = str(
                self._call(f"read {name}", tree.get_child_by_name, name).get_value()
            )
        return values

    def _verify(self, expected: dict[str, str], why: str) -> None:
        found = self._fresh_values()
        for setting, value in expected.items():
            if found[setting] != value:
                raise self._fail(
                    f"setting {setting}: expected {value}, found {found[setting]} when read "
                    f"back ({why})"
                )

    # -- protocol --------------------------------------------------------------------------

    def configure(self, **_: Any) -> dict[str, Any]:
        """Open the camera, write every setting, read them all back, and lock them.

        Returns
        -------
        dict
            The locked values, recorded in every shot.
        """
        self.close()
        if self._gp is None:
            self._gp = _load_gphoto2()
        self._open()
        locked = self._lock_settings()
        self._locked_shutter = locked.get("shutter")
        self._exposure_s = parse_shutter(self._locked_shutter) if self._locked_shutter else None
        self.settings = {
            "driver": "gphoto2",
            "model": self._model,
            "port": self._port,
            **{setting: locked.get(setting) for setting in ALIASES},
            "format": self.config.format,
            "keep_on_card": self.config.keep_on_card,
            "widgets": dict(self._widgets),
        }
        return dict(self.settings)

    def _open(self) -> None:
        gp = self._gp
        camera = self._call("create the camera", gp.Camera)
        if self.config.port:
            ports = self._call("list the ports", gp.PortInfoList)
            self._call("list the ports", ports.load)
            index = self._call(f"find port {self.config.port}", ports.lookup_path, self.config.port)
            self._call("select the port", camera.set_port_info, ports[index])
        self._call("open the camera", camera.init)
        self._camera = camera
        self._model = str(self._call("read the model", camera.get_abilities).model)
        self._port = str(self._call("read the port", camera.get_port_info).get_path())
        self._where = f"{self._model} at {self._port}"
        wanted = self.config.model
        if wanted and wanted.strip().lower() != self._model.strip().lower():
            raise self._fail(
                f"model: expected {wanted} (camera.gphoto2.model), found {self._model}; "
                "another camera is connected, or set camera.gphoto2.port"
            )

    def _lock_settings(self) -> dict[str, str]:
        """Write the rig file's values (or keep the camera's manual ones), then verify."""
        tree = self._call("read the configuration", self._camera.get_config)
        targets: dict[str, str] = {}
        changed = False
        self._widgets = {}
        for setting in ALIASES:
            asked = getattr(self.config, setting)
            widget = self._find_widget(tree, setting)
            if widget is None:
                if asked is not None:
                    raise self._fail(
                        f"setting {setting}: expected one of the widgets "
                        f"{', '.join(ALIASES[setting])}, found none on this camera "
                        "(`python -m rigs._gphoto2` lists its settings)"
                    )
                continue
            present = str(widget.get_value())
            choices = self._choices(widget)
            if asked is None:
                if setting in _MUST_BE_MANUAL and _is_auto(present):
                    raise self._fail(
                        f"setting {setting}: the camera is on {present!r}, which may change "
                        f"from shot to shot; set camera.gphoto2.{setting} to one of "
                        f"{', '.join(choices) or '(no choices offered)'}"
                    )
                target = present
            else:
                target = _match_choice(setting, asked, choices)
                if target is None:
                    raise self._fail(
                        f"setting {setting}: expected one of the camera's choices, found "
                        f"{asked!r} (camera.gphoto2.{setting}); the camera offers: "
                        f"{', '.join(choices) or '(no choices)'}"
                    )
            if target != present:
                if widget.get_readonly():
                    raise self._fail(
                        f"setting {setting}: expected {target}, found {present} and read-only "
                        "(is the mode dial on M, the lens's focus switch on MF?)"
                    )
                self._call(f"set {widget.get_name()}", widget.set_value, target)
                changed = True
            self._widgets[setting] = str(widget.get_name())
            targets[setting] = target
        if changed:
            self._call("write the configuration", self._camera.set_config, tree)
        self._verify(
            targets,
            "the camera did not take it: is the mode dial on M, and does the lens allow it?",
        )
        return targets

    def capture(self, *, exposure_stops: float = 0.0) -> tuple[np.ndarray, dict[str, Any]]:
        """One photo with the locked settings, or ``exposure_stops`` away from them.

        Parameters
        ----------
        exposure_stops : float
            Exposure time relative to the locked one, in stops (log2); the nearest shutter
            choice is used and the locked shutter restored afterwards.

        Returns
        -------
        image : (height, width, 3) uint16 or uint8
            RGB; ``uint16`` linear (``format = "raw"``) or ``uint8`` sRGB (``"jpeg"``).
        metadata : dict
            The locked settings, ``encoding``, ``white_level`` (linear16), ``exposure_s``
            (s, where the shutter value is a time), ``exposure_stops``, ``shutter_used``
            and ``file`` (the name on the card).
        """
        if self._camera is None:
            raise self._fail("capture before configure()")
        locked = self._locked_shutter
        used = locked
        if exposure_stops != 0.0:
            used = self._bracket_choice(exposure_stops)
        try:
            if used != locked:
                self._set_shutter(used)
            image, facts = self._shoot()
        except RigError:
            if used != locked:  # best effort: the shot's own error is the one to report
                try:
                    self._set_shutter(locked)
                except RigError:
                    pass
            raise
        if used != locked:
            self._set_shutter(locked)
        metadata = dict(self.settings)
        metadata.update(facts)
        used_s = parse_shutter(used) if used is not None else None
        if used_s is not None:
            metadata["exposure_s"] = used_s
        metadata["exposure_stops"] = (
            round(math.log2(used_s / self._exposure_s), 6) if used != locked else 0.0
        )
        metadata["shutter_used"] = used
        return image, metadata

    def _bracket_choice(self, stops: float) -> str:
        """The shutter choice nearest (in stops) to the locked time times 2**stops."""
        if not math.isfinite(stops) or self._exposure_s is None:
            raise self._fail(
                f"exposure_stops {stops}: cannot bracket: the locked shutter "
                f"{self._locked_shutter!r} is not an exposure time"
            )
        tree = self._call("read the configuration", self._camera.get_config)
        widget = self._call("read the shutter", tree.get_child_by_name, self._widgets["shutter"])
        times = [(t, c) for c in self._choices(widget) if (t := parse_shutter(c)) is not None]
        target = self._exposure_s * 2.0**stops
        return min(times, key=lambda item: (abs(math.log2(item[0] / target)), item[0]))[1]

    def _set_shutter(self, value: str) -> None:
        tree = self._call("read the configuration", self._camera.get_config)
        name = self._widgets["shutter"]
        widget = self._call("read the shutter", tree.get_child_by_name, name)
        self._call(f"set {name}", widget.set_value, value)
        self._call("write the configuration", self._camera.set_config, tree)
        self._verify({"shutter": value}, "while bracketing")

    def _shoot(self) -> tuple[np.ndarray, dict[str, Any]]:
        """Capture, download, decode, then (unless kept) delete from the card."""
        gp = self._gp
        path = self._call("capture", self._camera.capture, gp.GP_CAPTURE_IMAGE)
        folder, name = str(path.folder), str(path.name)
        where = f"{folder}/{name}"
        file = self._call(
            f"download {where}", self._camera.file_get, folder, name, gp.GP_FILE_TYPE_NORMAL
        )
        data = bytes(memoryview(self._call(f"download {where}", file.get_data_and_size)))
        # Decoded before it leaves the card: a photo that cannot be read stays there.
        image, facts = self._decode(data, where)
        if not self.config.keep_on_card:
            self._call(f"delete {where} from the card", self._camera.file_delete, folder, name)
        facts["file"] = name
        # The camera's own file (a RAW keeps what the decode drops: the mosaic, the
        # maker notes): the capture stage archives it (take_original).
        self._original = (Path(name).suffix.lower() or ".raw", data)
        return image, facts

    def take_original(self) -> tuple[str, bytes] | None:
        """The last photo's file as the camera delivered it, ``(suffix, bytes)``, once
        (then None): the capture stage keeps it in ``capture/originals/``."""
        original, self._original = self._original, None
        return original

    def _decode(self, data: bytes, where: str) -> tuple[np.ndarray, dict[str, Any]]:
        is_jpeg = data[:3] == b"\xff\xd8\xff"
        if self.config.format == "jpeg":
            if not is_jpeg:
                raise self._fail(
                    f"photo {where}: expected a JPEG file (camera.gphoto2.format = 'jpeg'), "
                    "found another kind: set the camera's image format to JPEG "
                    "(camera.gphoto2.image_format), or format = 'raw'"
                )
            flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION  # sensor orientation
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
            if bgr is None:
                raise self._fail(f"photo {where}: not a readable JPEG file ({len(data)} bytes)")
            image, facts = np.ascontiguousarray(bgr[:, :, ::-1]), {"encoding": "srgb8"}
        else:
            if is_jpeg:
                raise self._fail(
                    f"photo {where}: expected a RAW file (camera.gphoto2.format = 'raw'), "
                    "found a JPEG: set the camera's image format to RAW "
                    "(camera.gphoto2.image_format), or format = 'jpeg'"
                )
            try:
                image, facts = decode_raw(data)
            except ValueError as exc:
                raise self._fail(f"photo {where}: {exc}") from None
        if image.shape[:2] != (self.height, self.width):
            h, w = image.shape[:2]
            raise self._fail(
                f"photo {where}: expected {self.width} x {self.height} px (camera.width, "
                f"camera.height), found {w} x {h} px: set the rig file's size (and calibrate "
                "the intrinsics) at the camera's image size"
            )
        return image, facts

    def close(self) -> None:
        """Release the camera; never raises."""
        if self._camera is not None:
            camera, self._camera = self._camera, None
            try:
                camera.exit()
            except Exception:  # noqa: BLE001 - a camera already gone cannot be released
                pass


def decode_raw(data: bytes) -> tuple[np.ndarray, dict[str, Any]]:
    """A RAW file to linear RGB through libraw: camera white balance, no tone curve.

    Parameters
    ----------
    data : bytes
        The file as downloaded (CR2, NEF, ARW, DNG, ...).

    Returns
    -------
    image : (h, w, 3) uint16
        Linear sRGB primaries, black level subtracted, the raw white level at
        ``WHITE_LEVEL``; every pixel a clipped photosite reached is set to it. In sensor
        orientation.
    facts : dict
        ``encoding`` ("linear16"), ``white_level``, the file's ``raw_black_level`` and
        ``raw_white_level`` (sensor units), ``camera_wb`` (the multipliers applied) and
        ``clipped_pixels`` (where the photosites map onto the pixels).

    Raises
    ------
    ValueError
        When libraw cannot read the file.
    """
    import rawpy

    try:
        with rawpy.imread(io.BytesIO(data)) as raw:
            image = raw.postprocess(
                gamma=(1, 1),
                no_auto_bright=True,
                output_bps=16,
                use_camera_wb=True,
                user_flip=0,
                adjust_maximum_thr=0.0,
            )
            clipped = _saturated(raw, image.shape[:2])
            facts = {
                "encoding": "linear16",
                "white_level": WHITE_LEVEL,
                "raw_black_level": [int(v) for v in raw.black_level_per_channel],
                "raw_white_level": int(raw.white_level),
                "camera_wb": [round(float(v), 6) for v in raw.camera_whitebalance],
            }
    except (rawpy.LibRawError, OSError) as exc:
        message = f"libraw cannot read it as a RAW file ({type(exc).__name__}: {exc})"
        raise ValueError(message) from None
    image = np.ascontiguousarray(image)
    if clipped is not None:
        image[clipped] = WHITE_LEVEL
        facts["clipped_pixels"] = int(clipped.sum())
    return image, facts


def _saturated(raw, shape: tuple[int, int]) -> np.ndarray | None:
    """Pixels whose value a clipped photosite entered, (h, w) bool; None when the
    photosites do not map one to one onto the output pixels (e.g. a rotated sensor).

    A photosite clips in the output once (value - black) times its channel's white
    balance gain, relative to the smallest, reaches the raw white range; demosaicing and
    the colour matrix then spread and mix it, leaving values a little below full scale,
    so every pixel within the demosaicing footprint is set to the white level.
    """
    sites = raw.raw_image_visible
    if sites.shape != shape:
        return None
    colours = raw.raw_colors_visible
    gains = np.asarray(raw.camera_whitebalance[:4], dtype=np.float64)
    if gains[3] == 0:
        gains[3] = gains[1]  # the second green as the first
    gains = gains / gains[gains > 0].min()
    black = np.asarray(raw.black_level_per_channel, dtype=np.float64)[colours]
    limit = black + (float(raw.white_level) - black) / gains[colours]
    clipped = (sites >= limit).astype(np.uint8)
    return cv2.dilate(clipped, np.ones((5, 5), np.uint8)).astype(bool)


def list_cameras(gp_module: Any = None) -> list[tuple[str, str]]:
    """(model, port) of every camera libgphoto2 detects."""
    gp = gp_module or _load_gphoto2()
    found = gp.Camera.autodetect()
    return [(str(found.get_name(i)), str(found.get_value(i))) for i in range(found.count())]


def main(argv: list[str] | None = None, gp_module: Any = None) -> int:
    """Print the cameras found and, for each, the settings this driver locks."""
    gp = gp_module or _load_gphoto2()
    cameras = list_cameras(gp)
    if not cameras:
        print("no camera found (connected by USB, switched on, not held by another program?)")
        return 1
    for model, port in cameras:
        print(f"{model} at port {port}")
        camera = GPhoto2Camera(GPhoto2Config(port=port), width=1, height=1, gp_module=gp)
        try:
            camera._open()
            tree = camera._call("read the configuration", camera._camera.get_config)
            for setting in ALIASES:
                widget = camera._find_widget(tree, setting)
                if widget is None:
                    print(f"  {setting}: not offered")
                    continue
                choices = ", ".join(camera._choices(widget))
                print(f"  {setting} ({widget.get_name()}) = {widget.get_value()}: {choices}")
        except RigError as exc:
            print(f"  {exc}")
        finally:
            camera.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
