"""The gphoto2 camera driver against its twin, which speaks the binding's own API (widgets,
``Camera.capture``/``file_get``/``file_delete``, ``GPhoto2Error`` codes) and delivers DNG
or JPEG files from a scene: scripted calls in, values out, no clock."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import rawpy

import rigs
from capture import CaptureConfig, CaptureError, CapturePaused, read_jsonl, run_capture
from capture._run import plan_only
from rigs import RigError, linear_to_srgb, open_rig
from rigs._config import GPhoto2Config
from rigs._gphoto2 import WHITE_LEVEL, GPhoto2Camera, decode_raw, main, parse_shutter
from rigs.sim._gphoto2_twin import GPhoto2Twin, encode_dng, world_scene
from tests.conftest import RIGS, ROOT, SMALL, rig_text, write_rig

H, W = 120, 160
LOCKED = {
    "shutter": "1/60",
    "aperture": "8",
    "iso": "100",
    "white_balance": "Daylight",
    "focus_mode": "Manual",
}


def _ramp() -> np.ndarray:
    """A smooth linear test image in [0.05, 0.9]: each channel a different gradient."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([x / W * 0.9, y / H * 0.9, (x + y) / (W + H) * 0.6 + 0.05], -1)


def _camera(twin, **settings):
    config = GPhoto2Config(**{**LOCKED, **settings})
    return GPhoto2Camera(config, width=W, height=H, gp_module=twin)


# The decode's error against the linear input, as a fraction of the white level, away
# from the 4-pixel border where demosaicing lacks neighbours; measured 1.2e-4 (the 14-bit
# quantisation of the twin's DNG is 6e-5), asserted with margin.
LINEAR_TOLERANCE = 3e-4


def test_settings_are_locked_read_back_and_in_every_shot():
    twin = GPhoto2Twin(_ramp)  # starts on Auto ISO and Auto white balance
    camera = _camera(twin)
    settings = camera.configure()
    assert {k: settings[k] for k in LOCKED} == LOCKED
    assert settings["model"] == "Canon EOS 5D Mark IV" and settings["port"] == "usb:001,004"
    assert settings["image_format"] == "RAW"  # not asked: the camera's value, recorded
    # Written to the camera itself, not only recorded.
    assert twin.values["iso"] == "100" and twin.values["whitebalance"] == "Daylight"
    assert twin.values["focusmode"] == "Manual" and twin.values["shutterspeed"] == "1/60"
    for _ in range(3):
        image, meta = camera.capture()
        assert {k: meta[k] for k in settings} == settings
        assert meta["encoding"] == "linear16" and meta["white_level"] == WHITE_LEVEL
        assert meta["exposure_s"] == pytest.approx(1 / 60) and meta["exposure_stops"] == 0.0
    assert image.dtype == np.uint16 and image.shape == (H, W, 3)
    camera.close()
    assert twin.open_cameras == 0


def test_nikon_widget_names_and_spellings_are_found():
    twin = GPhoto2Twin(_ramp, brand="nikon")
    settings = _camera(twin, focus_mode="MF (fixed)").configure()
    assert settings["widgets"]["shutter"] == "shutterspeed2"
    assert settings["widgets"]["aperture"] == "f-number"
    assert settings["aperture"] == "f/8"  # "8" in the rig file is the camera's "f/8"
    assert twin.values["f-number"] == "f/8" and twin.values["focusmode2"] == "MF (fixed)"


def test_a_value_the_camera_does_not_offer_is_an_error_naming_it_and_the_choices():
    twin = GPhoto2Twin(_ramp)
    with pytest.raises(RigError) as info:
        _camera(twin, iso="150").configure()
    message = str(info.value)
    assert message.startswith("camera gphoto2 (Canon EOS 5D Mark IV at usb:001,004): ")
    assert "setting iso: expected one of the camera's choices, found '150'" in message
    assert "offers: Auto, 100, 125, 160, 200" in message
    assert twin.values["iso"] == "Auto"  # nothing written


def test_a_setting_the_camera_ignores_is_an_error_when_read_back():
    twin = GPhoto2Twin(_ramp, ignore={"aperture"})  # e.g. the lens's own aperture ring
    with pytest.raises(RigError, match=r"setting aperture: expected 8, found 5.6 when read back"):
        _camera(twin).configure()


def test_a_missing_widget_is_an_error_only_when_the_setting_is_asked():
    twin = GPhoto2Twin(_ramp, missing={"focusmode"})
    with pytest.raises(RigError, match=r"setting focus_mode: expected one of the widgets "):
        _camera(twin).configure()
    settings = _camera(twin, focus_mode=None).configure()
    assert settings["focus_mode"] is None and "focus_mode" not in settings["widgets"]


def test_an_automatic_value_is_refused_unless_the_rig_file_sets_it():
    twin = GPhoto2Twin(_ramp)
    with pytest.raises(RigError, match=r"setting white_balance: the camera is on 'Auto'"):
        _camera(twin, white_balance=None).configure()


def test_opening_errors_name_the_cause():
    with pytest.raises(RigError, match=r"model: expected Nikon Z 6 .*found Canon EOS"):
        _camera(GPhoto2Twin(_ramp), model="Nikon Z 6").configure()
    with pytest.raises(RigError, match=r"find port usb:009,009: \[-5\] Unknown port"):
        _camera(GPhoto2Twin(_ramp), port="usb:009,009").configure()
    with pytest.raises(RigError, match=r"another program holds the camera"):
        _camera(GPhoto2Twin(_ramp, claimed=True)).configure()
    unplugged = GPhoto2Twin(_ramp)
    unplugged.connected = False
    with pytest.raises(RigError, match=r"open the camera: \[-105\].*no camera found"):
        _camera(unplugged).configure()
    with pytest.raises(RigError, match=r"capture before configure"):
        _camera(GPhoto2Twin(_ramp)).capture()


@pytest.mark.parametrize("keep", [False, True])
def test_photos_are_deleted_from_the_card_unless_kept(keep):
    twin = GPhoto2Twin(_ramp)
    camera = _camera(twin, keep_on_card=keep)
    camera.configure()
    names = [camera.capture()[1]["file"] for _ in range(3)]
    assert names == ["IMG_0001.DNG", "IMG_0002.DNG", "IMG_0003.DNG"]
    assert sorted(name for _, name in twin.card) == (names if keep else [])


def test_raw_decodes_to_linear_with_the_white_level_at_clipping():
    ramp = _ramp()
    image, facts = decode_raw(encode_dng(ramp))
    assert facts["raw_white_level"] == 16383 and facts["raw_black_level"] == [256] * 4
    error = np.abs(image / facts["white_level"] - ramp)[4:-4, 4:-4]
    assert error.max() < LINEAR_TOLERANCE
    # Above white: clipped exactly at the white level, in every channel.
    bright = ramp.copy()
    bright[40:80, 40:80] = 1.5
    image, _ = decode_raw(encode_dng(bright))
    assert (image[44:76, 44:76] == WHITE_LEVEL).all()


def test_exposure_scales_the_raw_data_linearly():
    twin = GPhoto2Twin(_ramp)
    images = []
    for iso in ("100", "200"):
        camera = _camera(twin, iso=iso)
        camera.configure()
        images.append(camera.capture()[0].astype(float))
        camera.close()
    base, double = images
    inner = (slice(4, -4), slice(4, -4))
    # Pixels well below clipping in every channel (a clipped photosite marks its
    # neighbours as clipped too).
    unclipped = (base[inner].max(axis=-1) < 0.4 * WHITE_LEVEL) & (base[inner].min(axis=-1) > 2000)
    ratio = double[inner][unclipped] / base[inner][unclipped]
    assert np.median(ratio) == pytest.approx(2.0, abs=0.002)


def test_jpeg_format_gives_srgb8():
    twin = GPhoto2Twin(_ramp, values={"imageformat": "Large Fine JPEG"})
    camera = _camera(twin, format="jpeg")
    camera.configure()
    image, meta = camera.capture()
    assert meta["encoding"] == "srgb8" and "white_level" not in meta
    assert meta["file"] == "IMG_0001.JPG" and image.dtype == np.uint8
    expected = linear_to_srgb(_ramp()) * 255
    assert np.abs(image - expected).mean() < 1.5  # JPEG quality 95 on a smooth ramp


def test_a_file_of_the_other_kind_or_size_is_an_error_and_stays_on_the_card():
    twin = GPhoto2Twin(_ramp, values={"imageformat": "Large Fine JPEG"})
    camera = _camera(twin)  # format = "raw"
    camera.configure()
    with pytest.raises(RigError, match=r"IMG_0001.JPG: expected a RAW file .* found a JPEG"):
        camera.capture()
    assert [name for _, name in twin.card] == ["IMG_0001.JPG"]
    wrong_size = GPhoto2Camera(GPhoto2Config(**LOCKED), width=640, height=480, gp_module=twin)
    twin.values["imageformat"] = "RAW"
    wrong_size.configure()
    with pytest.raises(RigError, match=r"expected 640 x 480 px .*found 160 x 120 px"):
        wrong_size.capture()


@pytest.mark.parametrize(
    ("stops", "shutter", "seconds"),
    [
        (2.0, "1/15", 1 / 15),
        (-1.0, "1/125", 1 / 125),
        (1 / 3, "1/50", 1 / 50),
        (0.0, "1/60", 1 / 60),
    ],
)
def test_bracketing_picks_the_nearest_shutter_and_restores_the_locked_one(stops, shutter, seconds):
    twin = GPhoto2Twin(_ramp)
    camera = _camera(twin)
    camera.configure()
    base = camera.capture()[0].astype(float)
    image, meta = camera.capture(exposure_stops=stops)
    assert meta["shutter_used"] == shutter and meta["exposure_s"] == pytest.approx(seconds)
    assert meta["exposure_stops"] == pytest.approx(math.log2(seconds * 60), abs=1e-6)
    assert meta["shutter"] == "1/60" and twin.values["shutterspeed"] == "1/60"  # restored
    inner = (slice(4, -4), slice(4, -4))
    scaled = base[inner] * seconds * 60
    unclipped = (base[inner].min(axis=-1) > 2000) & (scaled.max(axis=-1) < 0.8 * WHITE_LEVEL)
    ratio = image.astype(float)[inner][unclipped] / base[inner][unclipped]
    assert np.median(ratio) == pytest.approx(seconds * 60, rel=0.002)


def test_bracketing_without_an_exposure_time_is_an_error_naming_exposure_stops():
    twin = GPhoto2Twin(_ramp, values={"shutterspeed": "bulb"})
    camera = _camera(twin, shutter=None)
    camera.configure()
    with pytest.raises(RigError, match=r"exposure_stops 1.0: cannot bracket: .*'bulb'"):
        camera.capture(exposure_stops=1.0)


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("1/60", 1 / 60), ("1/8000", 1 / 8000), ("0.5", 0.5), ("30", 30.0), ("0.0100s", 0.01),
     ('2"', 2.0), ("bulb", None), ("auto", None), ("1/0", None), ("0", None)],
)  # fmt: skip
def test_shutter_values_are_parsed(text, seconds):
    assert parse_shutter(text) == (pytest.approx(seconds) if seconds else None)


def test_listing_prints_cameras_and_their_settings(capsys):
    assert main([], gp_module=GPhoto2Twin(_ramp, brand="nikon")) == 0
    out = capsys.readouterr().out
    assert "Nikon DSC Z6 at port usb:001,004" in out
    assert "  aperture (f-number) = f/5.6: f/2.8, f/3.2" in out
    unplugged = GPhoto2Twin(_ramp)
    unplugged.connected = False
    assert main([], gp_module=unplugged) == 1


# -- the capture stage -----------------------------------------------------------------------


class TwinRig:
    """open_devices for run_capture: the simulated rig with the gphoto2 driver on a twin
    that photographs the simulated world, one twin (one camera, one card) for all runs."""

    def __init__(self, **twin_options):
        self.options = twin_options
        self.twin = None

    def __call__(self, rig, options):
        devices = open_rig(rig)
        scene = world_scene(devices, rig)
        if self.twin is None:
            self.twin = GPhoto2Twin(scene, **self.options)
        self.twin.scene = scene
        devices.camera = GPhoto2Camera(
            GPhoto2Config(**LOCKED), width=rig.camera.width, height=rig.camera.height,
            gp_module=self.twin,
        )  # fmt: skip
        return devices


def _shots(session):
    records, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert torn == 0
    return {r["index"]: r for r in records}


def test_a_disconnect_pauses_the_capture_and_resume_loses_nothing(tmp_path):
    rig = rigs.load_rig(write_rig(tmp_path / "rigs", "sim.toml", **SMALL, num_shots="5"))
    options = CaptureConfig(scans=False)
    # The reference: the same capture, never interrupted.
    reference = run_capture(tmp_path / "ref", rig, options, open_devices=TwinRig())
    assert reference.status == "ran"
    expected = _shots(tmp_path / "ref")
    # The camera drops off the USB bus at its third capture.
    twin_rig = TwinRig(fail_capture_at={3})
    session = tmp_path / "s"
    with pytest.raises(CapturePaused) as info:
        run_capture(session, rig, options, open_devices=twin_rig)
    message = str(info.value)
    assert "(2 of 5 shots recorded)" in message and "capture: [-7] I/O problem" in message
    assert "the camera stopped answering" in message
    assert message.endswith(f"slf-capture {session} --rig {rig.source} --resume")
    before = _shots(session)
    assert len(before) == 2
    # Resumed before the camera is back: a clear error, nothing changed.
    with pytest.raises(CaptureError, match=r"open the camera: \[-105\] .*no camera found"):
        run_capture(session, rig, CaptureConfig(scans=False, resume=True), open_devices=twin_rig)
    assert _shots(session) == before
    twin_rig.twin.reconnect()
    result = run_capture(
        session, rig, CaptureConfig(scans=False, resume=True), open_devices=twin_rig
    )
    assert result.summary["resumed_shots"] == 2
    after = _shots(session)
    assert sorted(after) == list(range(5))
    assert all(after[i] == before[i] for i in before)  # the first two kept as they were
    # Every photo is the uninterrupted capture's photo, bit for bit.
    assert {i: r["sha256"] for i, r in after.items()} == {
        i: r["sha256"] for i, r in expected.items()
    }
    for record in after.values():
        assert {k: record["camera"][k] for k in LOCKED} == LOCKED
        assert record["camera"]["encoding"] == "linear16"
        photo = cv2.imread(str(session / record["image"]), cv2.IMREAD_UNCHANGED)
        assert photo.dtype == np.uint16 and photo.shape == (120, 160, 3)
    assert twin_rig.twin.card == {} and twin_rig.twin.open_cameras == 0
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["stages"]["capture"]["status"] == "ok"
    # Deleted from the card, but kept: every shot's DNG as the camera made it, recorded
    # with its hash and among the capture's outputs; the same bytes as the reference's.
    for i, record in after.items():
        original = record["original"]
        assert original["image"] == f"capture/originals/{i:04d}.dng"
        data = (session / original["image"]).read_bytes()
        assert "sha256:" + hashlib.sha256(data).hexdigest() == original["sha256"]
        assert original["sha256"] == expected[i]["original"]["sha256"]
        assert original["image"] in manifest["stages"]["capture"]["outputs"]
        assert rawpy.imread(io.BytesIO(data)).raw_image.shape[:2] == (120, 160)


# -- rig files ---------------------------------------------------------------------------


def _gphoto2_rig(extra: str) -> str:
    text = rig_text("grbl-turntable.toml").replace('driver = "v4l2"', 'driver = "gphoto2"')
    return text.replace('device = "/dev/video0"\n', "") + extra


def test_a_gphoto2_rig_file_loads():
    rig = rigs.parse_rig(_gphoto2_rig('\n[camera.gphoto2]\niso = "200"\nformat = "jpeg"\n'))
    assert rig.camera.driver == "gphoto2"
    assert rig.camera.gphoto2 == GPhoto2Config(iso="200", format="jpeg")
    assert rigs.parse_rig(_gphoto2_rig("")).camera.gphoto2 is None  # the table is optional
    camera = GPhoto2Camera.from_config(rig.camera, gp_module=GPhoto2Twin(_ramp))
    assert (camera.width, camera.height, camera.config.iso) == (1280, 720, "200")


def test_an_unknown_key_in_the_gphoto2_table_is_refused_naming_it():
    with pytest.raises(RigError) as info:
        rigs.parse_rig(_gphoto2_rig('\n[camera.gphoto2]\nisos = "200"\n'), source="r.toml")
    message = str(info.value)
    assert message.startswith("r.toml: key 'camera.gphoto2.isos': expected a known key (")
    assert "did you mean 'iso'?" in message
    with pytest.raises(RigError, match=r"key 'camera.gphoto2.format': expected one of 'raw'"):
        rigs.parse_rig(_gphoto2_rig('\n[camera.gphoto2]\nformat = "tiff"\n'))


@pytest.mark.parametrize("path", sorted(RIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_rig_file_loads_and_plans(path):
    plan = plan_only(rigs.load_rig(path))
    assert len(plan.shots) > 0


# -- the real libgphoto2 --------------------------------------------------------------------

_VUSB = """
import json, sys
import gphoto2
from rigs._config import GPhoto2Config
from rigs._gphoto2 import GPhoto2Camera
config = GPhoto2Config(shutter="1/100", aperture="8", format="jpeg")
camera = GPhoto2Camera(config, width=160, height=120)
settings = camera.configure()
image, meta = camera.capture()
_, bracket = camera.capture(exposure_stops=1.0)
again = camera._fresh_values()
camera.close()
print(json.dumps({"settings": settings, "meta": meta, "bracket": bracket, "again": again,
                  "mean": image.reshape(-1, 3).mean(0).tolist()}))
"""


def test_the_driver_runs_against_libgphoto2s_own_virtual_camera(tmp_path):
    """python-gphoto2 bundles libgphoto2's virtual PTP camera (a Nikon D750 on a virtual
    USB bus, serving the JPEG files of $VCAMERADIR); it is loaded instead of the real USB
    layer when VCAMERADIR is set before the import, hence a subprocess."""
    import gphoto2

    if not (Path(gphoto2.__file__).parent / "libgphoto2" / "vusb").is_dir():
        pytest.skip("this python-gphoto2 wheel has no virtual camera")
    photo = np.zeros((120, 160, 3), np.uint8)
    photo[:] = (40, 120, 200)  # BGR
    cv2.imwrite(str(tmp_path / "photo.jpg"), photo)
    env = {**os.environ, "VCAMERADIR": str(tmp_path), "PYTHONPATH": str(ROOT)}
    run = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_VUSB)],
        env=env, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    settings, meta, bracket = out["settings"], out["meta"], out["bracket"]
    assert settings["model"] == "Nikon DSC D750"
    assert settings["widgets"]["shutter"] == "shutterspeed"
    assert settings["widgets"]["aperture"] == "f-number"
    assert settings["shutter"] == "0.0100s" and settings["aperture"] == "f/8"  # numbers matched
    assert out["again"]["shutter"] == "0.0100s" and out["again"]["aperture"] == "f/8"
    assert meta["encoding"] == "srgb8" and meta["exposure_s"] == pytest.approx(0.01)
    assert np.allclose(out["mean"], [200, 120, 40], atol=3)  # RGB order
    # The virtual camera's shutter steps are 1, 0.1, 0.05, 0.02, 0.01, ...: +1 stop is 0.02 s.
    assert bracket["shutter_used"] == "0.0200s" and bracket["exposure_stops"] == pytest.approx(1)
