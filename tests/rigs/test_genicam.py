"""The genicam camera driver: scripted against the harvesters-speaking twin
(rigs/sim/_genicam.py), and against the one real GenTL producer installable here (the
genicam wheel's viky.cti, which lacks exposure, gain and trigger features)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from genicam import gentl

import rigs
from capture import CaptureConfig, CapturePaused, read_jsonl, run_capture, sha256_file
from rigs import RigError, open_rig
from rigs._genicam import GenICamCamera, frame_to_rgb
from rigs.sim._genicam import GenICamTwin, TwinHarvester, world_scene
from tests.conftest import ROOT, SMALL, rig_text

W, H = 64, 48
GREY = np.array([1.0, 1.0, 1.0])


def _flat(colour, shape=(H, W)):
    return lambda: np.broadcast_to(np.asarray(colour, float), shape + (3,)).copy()


def _camera(twin, **kwargs):
    options = dict(width=W, height=H, exposure_time_us=8000.0, gain_db=0.0)
    options.update(kwargs)
    harvester = TwinHarvester(twin) if isinstance(twin, GenICamTwin) else TwinHarvester(*twin)
    cam = GenICamCamera("/opt/vendor/producer.cti", harvester_factory=lambda: harvester, **options)
    return cam, harvester


# ---------------------------------------------------------------------------------------
# Locking
# ---------------------------------------------------------------------------------------


def test_settings_are_locked_read_back_and_recorded_in_every_shot():
    twin = GenICamTwin(_flat([0.2, 0.4, 0.1]), width=W, height=H)
    # Power-on state: auto modes running, free-running trigger, another gain and format.
    assert twin.nodes["ExposureAuto"].value == "Continuous" and twin.nodes["Gain"].value == 6.0
    cam, harvester = _camera(twin, gain_db=3.0, white_balance_ratios=(1.5, 1.0, 2.25))
    settings = cam.configure()
    assert harvester.files == ["/opt/vendor/producer.cti"]
    nodes = {name: node.value for name, node in twin.nodes.items() if name != "TriggerSoftware"}
    assert nodes["ExposureAuto"] == nodes["GainAuto"] == nodes["BalanceWhiteAuto"] == "Off"
    assert (nodes["TriggerMode"], nodes["TriggerSource"]) == ("On", "Software")
    assert nodes["PixelFormat"] == "BayerRG12" and nodes["BlackLevel"] == 0.0
    assert (nodes["ExposureTime"], nodes["Gain"]) == (8000.0, 3.0)
    assert twin._ratios == {"Red": 1.5, "Green": 1.0, "Blue": 2.25}
    assert settings == {
        "driver": "genicam",
        "camera": "SLF Simulated GX-12, serial SIM0001",
        "pixel_format": "BayerRG12",
        "width": W,
        "height": H,
        "exposure_time_us": 8000.0,
        "gain_db": 3.0,
        "white_balance_ratios": [1.5, 1.0, 2.25],
        "black_level": 0.0,
        "gamma": None,
        "trigger": "software",
        "auto_exposure": False,
        "auto_gain": False,
        "auto_white_balance": False,
    }
    for _ in range(3):
        image, meta = cam.capture()
        assert {k: meta[k] for k in settings} == settings
        assert meta["encoding"] == "linear16" and meta["white_level"] == 65520
        assert meta["exposure_s"] == pytest.approx(0.008) and meta["exposure_stops"] == 0.0
        assert image.dtype == np.uint16 and image.shape == (H, W, 3)
    # Locked: nothing the camera does between shots changed a value.
    assert twin.nodes["ExposureTime"].value == 8000.0 and twin.nodes["Gain"].value == 3.0
    cam.close()
    assert harvester.destroyed == ["SIM0001"] and harvester.was_reset


def test_auto_white_balance_runs_once_then_is_locked():
    colour = np.array([0.2, 0.4, 0.1])
    scene = {"colour": colour}
    twin = GenICamTwin(lambda: _flat(scene["colour"])(), width=W, height=H)
    cam, _ = _camera(twin, exposure_time_us=10000.0)
    settings = cam.configure()
    # The twin's grey world: G / R and G / B of the scene.
    assert settings["white_balance_ratios"] == pytest.approx([2.0, 1.0, 4.0])
    assert twin.nodes["BalanceWhiteAuto"].value == "Off"
    image, _ = cam.capture()
    centre = image[10:-10, 10:-10].reshape(-1, 3).astype(float)
    assert np.ptp(centre.mean(axis=0)) < 16  # grey: the channels within one 12-bit level
    scene["colour"] = np.array([0.4, 0.2, 0.1])  # the light changes colour: WB stays locked
    image, meta = cam.capture()
    assert meta["white_balance_ratios"] == settings["white_balance_ratios"]
    assert image[24, 32, 0] > 2 * image[24, 32, 1]


def test_each_frame_is_triggered_after_the_rig_settled_and_stale_frames_are_dropped():
    scene = {"value": 0.1}
    twin = GenICamTwin(lambda: _flat(GREY * scene["value"])(), width=W, height=H)
    cam, _ = _camera(twin, exposure_time_us=10000.0, white_balance_ratios=(1, 1, 1))
    cam.configure()
    # A frame queued before the shot (a trigger from elsewhere, a late frame): dropped.
    twin.queue.append(_stale(twin))
    scene["value"] = 0.5  # where the rig is now
    rendered = twin.frames_rendered
    image, _ = cam.capture()
    assert twin.frames_rendered == rendered + 1  # exactly one frame, triggered for this shot
    assert abs(int(image[24, 32, 1]) - round(0.5 * 4095) * 16) <= 16


def _stale(twin):
    from rigs.sim._genicam import _Buffer

    return _Buffer(twin.render())


# ---------------------------------------------------------------------------------------
# A setting the camera refuses is an error naming the node
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("twin_options", "camera_options", "message"),
    [
        (
            {},
            {"exposure_time_us": 5.0},
            r"node ExposureTime: cannot set 5\.0: Value = 5\.0 must be equal or greater than "
            r"Min = 20\.0\. \(the camera allows \[20, 1e\+06\]\)",
        ),
        (
            {"pixel_formats": ("Mono8", "BayerRG8")},
            {"pixel_format": "BayerRG12"},
            r"node PixelFormat: cannot set 'BayerRG12': .*the value is invalid\. "
            r"\(the camera allows Mono8, BayerRG8\)",
        ),
        (
            {"quirks": {"Gain": lambda v: min(v, 12.0)}},
            {"gain_db": 18.0},
            r"node Gain: asked 18\.0, found 12\.0 when read back .*allows \[0, 24\]",
        ),
        (
            {"white_balance": False},
            {"white_balance_ratios": (1.2, 1.0, 1.4)},
            r"node BalanceRatioSelector: the camera has no such feature "
            r"\(white_balance_ratios is set in the rig file\)",
        ),
        ({}, {"width": 2 * W}, rf"node Width: cannot set {2 * W}: .*Max = {W}"),
    ],
)
def test_a_refused_setting_is_an_error_naming_the_node(twin_options, camera_options, message):
    twin = GenICamTwin(_flat(GREY * 0.3), width=W, height=H, **twin_options)
    cam, harvester = _camera(twin, **camera_options)
    with pytest.raises(RigError, match=r"^camera genicam \(SLF Simulated GX-12, serial SIM0001\)"):
        try:
            cam.configure()
        except RigError as exc:
            assert re.search(message, str(exc)), str(exc)
            raise
    assert harvester.destroyed == ["SIM0001"] and harvester.was_reset  # released again


def test_the_camera_is_chosen_by_serial_number_or_index_and_a_wrong_one_is_named():
    twins = [
        GenICamTwin(_flat(GREY * v), width=W, height=H, serial_number=s)
        for v, s in ((0.1, "A17"), (0.6, "B42"))
    ]
    cam, _ = _camera(twins, serial_number="B42", white_balance_ratios=(1, 1, 1))
    assert cam.configure()["camera"] == "SLF Simulated GX-12, serial B42"
    image, _ = cam.capture()
    assert abs(int(image[24, 32, 1]) - round(0.6 * 0.8 * 4095) * 16) <= 16
    with pytest.raises(
        RigError,
        match=r"serial_number: expected 'C1', found cameras with "
        r"serial numbers A17, B42",
    ):
        _camera(twins, serial_number="C1")[0].configure()
    with pytest.raises(RigError, match=r"device_index: expected one of 0\.\.1, found 2"):
        _camera(twins, device_index=2)[0].configure()
    with pytest.raises(RigError, match=r"finds no camera"):
        _camera([], device_index=0)[0].configure()


# ---------------------------------------------------------------------------------------
# Pixel data to linear RGB
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", ["RG", "BG", "GR", "GB"])
def test_bayer_patterns_demosaic_to_the_right_colours(pattern):
    """Independent of the twin: a hand-made mosaic of a flat (R, G, B) = (400, 2000, 3600)
    scene in the PFNC layout (first row's first two pixels name the pattern)."""
    value = {"R": 400, "G": 2000, "B": 3600}
    other = {"RG": "GB", "BG": "GR", "GR": "BG", "GB": "RG"}[pattern]
    mosaic = np.empty((8, 10), np.uint16)
    for dy, row in enumerate((pattern, other)):
        for dx, colour in enumerate(row):
            mosaic[dy::2, dx::2] = value[colour]
    image, encoding, white = frame_to_rgb(mosaic.ravel(), 10, 8, f"Bayer{pattern}12")
    assert encoding == "linear16" and white == 65520
    assert np.array_equal(image[2:-2, 2:-2], np.broadcast_to([6400, 32000, 57600], (4, 6, 3)))


def test_mono_and_8_bit_formats_scale_to_their_white_level():
    data = np.array([0, 1, 2047, 4095, 5000], np.uint16)  # 5000: not a 12-bit pixel
    image, encoding, white = frame_to_rgb(data, 5, 1, "Mono12")
    assert white == 65520 and image[0, :, 0].tolist() == [0, 16, 32752, 65520, 65520]
    assert np.array_equal(image[..., 0], image[..., 2])
    image, _, white = frame_to_rgb(np.array([0, 128, 255], np.uint8), 3, 1, "BayerRG8")
    assert white == 65280
    rgb = np.array([[10, 20, 30]], np.uint8)
    assert frame_to_rgb(rgb.ravel(), 1, 1, "RGB8")[0].tolist() == [[[2560, 5120, 7680]]]
    image, encoding, white = frame_to_rgb(rgb.ravel(), 1, 1, "RGB8", gamma_encoded=True)
    assert encoding == "srgb8" and white is None and image.dtype == np.uint8


def test_12_bit_data_is_linear_in_radiance_and_exposure_time_and_clips_at_white():
    """A grey ramp from 0 to 1.5x the white level, through the twin's sensor at three
    exposures: the image equals radiance x exposure time in 12-bit levels (within the
    quantisation, where bilinear demosaicing is exact on a ramp) and is white_level
    where the sensor clipped (and the demosaic had only clipped neighbours)."""
    ramp = np.linspace(0.0, 1.5, W)[None, :, None] * np.ones((H, 1, 3))
    twin = GenICamTwin(lambda: ramp, width=W, height=H, radiance_us_at_white=10000.0)
    cam, _ = _camera(twin, exposure_time_us=10000.0, white_balance_ratios=(1, 1, 1))
    cam.configure()
    worst = 0.0
    for stops in (-1.0, 0.0, 0.5):
        image, meta = cam.capture(exposure_stops=stops)
        exact = ramp * 4095 * meta["exposure_s"] / 0.01  # 12-bit levels
        levels = image.astype(float) / 16
        inner = np.s_[2:-2, 2:-2]
        # The pixel and the neighbours it is interpolated from all below, or all above, white.
        grey = exact[..., 0].astype(np.float32)
        unclipped = (cv2.dilate(grey, np.ones((3, 3))) < 4095)[inner]
        clipped = (cv2.erode(grey, np.ones((3, 3))) > 4095.5)[inner]
        worst = max(worst, np.abs(levels[inner] - exact[inner])[unclipped].max())
        assert clipped.sum() > (100 if stops >= 0 else -1)
        assert np.all(image[inner][clipped] == meta["white_level"])
    assert worst <= 0.5 + 1e-9  # measured: 0.5 (rounding to whole 12-bit levels)


def test_demosaiced_world_photo_against_the_twins_linear_input():
    """The simulated world's radiance through the twin and the driver: the linear image
    against radiance x exposure wherever the sensor did not clip, away from the
    silhouette. Bilinear demosaicing blurs texture and edges (large single-pixel errors
    there) but is unbiased: each channel's mean is the radiance's."""
    rig = rigs.parse_rig(rig_text("sim.toml", **SMALL), source=str(ROOT / "rigs" / "sim.toml"))
    devices = open_rig(rig)
    try:
        scene = world_scene(
            devices.ground_truth, devices.intrinsics, devices.axes, rig.axis_names()
        )
        radiance = scene()
        w, h = rig.camera.width, rig.camera.height
        twin = GenICamTwin(lambda: radiance, width=w, height=h, radiance_us_at_white=7000.0)
        cam, _ = _camera(
            twin, width=w, height=h, exposure_time_us=10000.0, white_balance_ratios=(1, 1, 1)
        )
        cam.configure()
        image, meta = cam.capture()
    finally:
        devices.close()
    exact = radiance * 4095 * 10000.0 / 7000.0  # 12-bit levels
    levels = image.astype(float) / 16
    inside = cv2.erode((radiance.sum(axis=2) > 0).astype(np.uint8), np.ones((5, 5))) > 0
    inside &= (exact < 4000).all(axis=2)
    assert inside.sum() > 5000 and exact[inside].max() > 3000  # well exposed, not clipped
    error = np.abs(levels - exact)[inside] / 4095  # fraction of full scale
    # Measured on this render: median 0.0004, 99th percentile 0.084 of full scale; channel
    # means within 0.22 % of the radiance's.
    assert np.median(error) < 0.001 and np.percentile(error, 99) < 0.12
    ratio = levels[inside].mean(axis=0) / exact[inside].mean(axis=0)
    assert np.all(np.abs(ratio - 1) < 0.005)


# ---------------------------------------------------------------------------------------
# Bracketing
# ---------------------------------------------------------------------------------------


def test_bracketing_scales_the_exposure_clamps_to_the_range_and_restores():
    twin = GenICamTwin(_flat(GREY * 0.05), width=W, height=H)
    cam, _ = _camera(twin, exposure_time_us=8000.0, white_balance_ratios=(1, 1, 1))
    cam.configure()
    base, _ = cam.capture()
    double, meta = cam.capture(exposure_stops=1.0)
    assert meta["exposure_s"] == pytest.approx(0.016) and meta["exposure_stops"] == 1.0
    assert twin.exposures_used_us[-1] == 16000.0
    assert twin.nodes["ExposureTime"].value == 8000.0  # restored
    ratio = double[10:-10, 10:-10].mean() / base[10:-10, 10:-10].mean()
    assert ratio == pytest.approx(2.0, abs=0.01)
    _, meta = cam.capture(exposure_stops=10.0)  # 8.2 s asked, 1 s is the camera's longest
    assert meta["exposure_s"] == pytest.approx(1.0)
    assert meta["exposure_stops"] == pytest.approx(math.log2(1e6 / 8000))
    _, meta = cam.capture(exposure_stops=-12.0)  # 2 us asked, 20 us is the shortest
    assert meta["exposure_s"] == pytest.approx(20e-6)
    assert twin.nodes["ExposureTime"].value == 8000.0
    _, meta = cam.capture()
    assert twin.exposures_used_us[-1] == 8000.0 and meta["exposure_stops"] == 0.0


def test_a_frame_lost_while_bracketing_still_restores_the_locked_exposure():
    twin = GenICamTwin(
        _flat(GREY * 0.05),
        width=W,
        height=H,
        disconnect_at_fetch=0,
        fault=gentl.IoException("link down"),
    )
    cam, _ = _camera(twin, white_balance_ratios=(1, 1, 1))
    cam.configure()
    with pytest.raises(RigError, match=r"fetching a frame failed \(disconnected\?\): link down"):
        cam.capture(exposure_stops=1.0)
    assert twin.nodes["ExposureTime"].value == 8000.0


# ---------------------------------------------------------------------------------------
# A camera that disconnects mid-session
# ---------------------------------------------------------------------------------------


def _genicam_rig(folder: Path, shots: int) -> rigs.RigConfig:
    """The small simulated gantry with its camera replaced by a genicam camera."""
    text = rig_text("sim.toml", **SMALL, num_shots=str(shots))
    text = text.replace('[camera]\ndriver = "sim"', '[camera]\ndriver = "genicam"', 1)
    text += (
        '\n[camera.genicam]\ncti = "producer/sim.cti"\nexposure_time_us = 10000.0\n'
        "white_balance_ratios = [1.0, 1.0, 1.0]\n"
    )
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "producer").mkdir()
    (folder / "producer" / "sim.cti").write_bytes(b"")  # the twin stands in for it
    path = folder / "genicam.toml"
    path.write_text(text)
    return rigs.load_rig(path)


class TwinRig:
    """open_devices for run_capture: the simulated rig, its camera a GenICamCamera on a
    twin that photographs the simulated world from where the axes are."""

    def __init__(self, **twin_options):
        self.twin_options = twin_options
        self.harvester = None

    def __call__(self, rig, options):
        devices = open_rig(rig)
        scene = world_scene(
            devices.ground_truth, devices.intrinsics, devices.axes, rig.axis_names()
        )
        twin = GenICamTwin(
            scene,
            width=rig.camera.width,
            height=rig.camera.height,
            radiance_us_at_white=20000.0,
            **self.twin_options,
        )
        self.harvester = TwinHarvester(twin)
        devices.camera = GenICamCamera.from_rig(rig, harvester_factory=lambda: self.harvester)
        return devices


@pytest.mark.parametrize(
    "fault", [gentl.TimeoutException(), gentl.IoException("GEV: device not responding")]
)
def test_a_camera_lost_mid_session_pauses_the_run_and_resume_loses_nothing(tmp_path, fault):
    rig = _genicam_rig(tmp_path / "rigs", shots=5)
    session = tmp_path / "s"
    lost = TwinRig(disconnect_at_fetch=2, fault=fault)
    with pytest.raises(CapturePaused) as info:
        run_capture(session, rig, CaptureConfig(scans=False), open_devices=lost)
    message = str(info.value)
    assert message.startswith("capture paused at shot 2 (2 of 5 shots recorded): camera genicam")
    assert "disconnected" in message
    assert message.endswith(f"slf-capture {session} --rig {rig.source} --resume")
    assert lost.harvester.destroyed == ["SIM0001"] and lost.harvester.was_reset
    before, _ = read_jsonl(session / "capture" / "shots.jsonl")
    assert [r["index"] for r in before] == [0, 1]
    # Reconnected: --resume takes the missing shots only.
    result = run_capture(
        session, rig, CaptureConfig(scans=False, resume=True), open_devices=TwinRig()
    )
    assert result.status == "ran" and result.summary["resumed_shots"] == 2
    records, torn = read_jsonl(session / "capture" / "shots.jsonl")
    assert torn == 0 and [r["index"] for r in records] == [0, 1, 2, 3, 4]
    assert [r["sha256"] for r in records[:2]] == [r["sha256"] for r in before]
    for record in records:
        assert sha256_file(session / record["image"]) == record["sha256"]
        photo = cv2.imread(str(session / record["image"]), cv2.IMREAD_UNCHANGED)
        assert photo.dtype == np.uint16 and photo.shape == (120, 160, 3)
        camera = record["camera"]
        assert camera["encoding"] == "linear16" and camera["white_level"] == 65520
        assert camera["exposure_time_us"] == 10000.0 and camera["trigger"] == "software"


# ---------------------------------------------------------------------------------------
# Rig files
# ---------------------------------------------------------------------------------------


def test_the_shipped_genicam_rig_loads_and_a_missing_producer_is_named_at_open(tmp_path):
    path = ROOT / "rigs" / "genicam-gantry.toml"
    rig = rigs.load_rig(path)  # loads here, where its producer is not installed
    assert rig.camera.driver == "genicam" and rig.camera.genicam.pixel_format == "BayerRG12"
    cti = rig.resolve_path(rig.camera.genicam.cti)
    assert not cti.exists()
    with pytest.raises(RigError) as info:
        GenICamCamera.from_rig(rig)
    assert info.value.key == "camera.genicam.cti"
    assert str(info.value).startswith(f"{path}: key 'camera.genicam.cti': expected an existing")
    assert repr(str(cti)) in str(info.value)
    # A relative path starts at the rig file's folder.
    rig = _genicam_rig(tmp_path / "rigs", shots=2)
    assert GenICamCamera.from_rig(rig).cti == str(tmp_path / "rigs" / "producer" / "sim.cti")
    # Opening the rig (rigs.open_rig, as a capture does) names the missing producer.
    (tmp_path / "rigs" / "producer" / "sim.cti").unlink()
    with pytest.raises(
        RigError,
        match=r"genicam.toml: key 'camera.genicam.cti': expected an "
        r"existing GenTL producer file \(.cti\), found '.*producer/sim.cti'",
    ):
        open_rig(rig)


def test_a_genicam_rig_without_its_table_is_an_error_naming_it():
    text = rig_text("sim.toml").replace('[camera]\ndriver = "sim"', '[camera]\ndriver = "genicam"')
    with pytest.raises(RigError, match=r"key 'camera.genicam': expected a table"):
        rigs.parse_rig(text, source="rigs/x.toml")
    table = '[camera.genicam]\ncti = "a.cti"\nexposure_time_us = 100.0\npixel_format = "Bayer"'
    bad = text + "\n" + table + "\n"
    with pytest.raises(RigError, match=r"key 'camera.genicam.pixel_format': expected one of"):
        rigs.parse_rig(bad, source="rigs/x.toml")


# ---------------------------------------------------------------------------------------
# The real GenTL producer shipped in the genicam wheel
# ---------------------------------------------------------------------------------------

VIKY = Path(__import__("genicam").__file__).parent / "viky.cti"
needs_viky = pytest.mark.skipif(not VIKY.is_file(), reason="genicam's viky.cti is not installed")


@needs_viky
def test_real_producer_a_camera_without_exposure_control_is_refused_by_name():
    cam = GenICamCamera(
        VIKY,
        width=400,
        height=400,
        exposure_time_us=1000.0,
        pixel_format="Mono8",
        serial_number="1",
    )
    with pytest.raises(
        RigError,
        match=r"Viky, serial 1\): node ExposureTime: the camera has no "
        r"such feature$",
    ):
        cam.configure()
    cam = GenICamCamera(
        VIKY,
        width=400,
        height=400,
        exposure_time_us=1000.0,
        pixel_format="BayerRG12",
        serial_number="0",
    )
    with pytest.raises(
        RigError,
        match=r"node PixelFormat: cannot set 'BayerRG12': .*invalid\. "
        r"\(the camera allows RGBa8, Mono8\)$",
    ):
        cam.configure()


@needs_viky
def test_real_producer_a_mono8_buffer_converts_to_linear_rgb():
    from harvesters.core import Harvester

    harvester = Harvester()
    harvester.add_file(str(VIKY))
    harvester.update()
    ia = harvester.create({"serial_number": "2"})
    try:
        ia.remote_device.node_map.PixelFormat.value = "Mono8"
        ia.start()
        with ia.fetch(timeout=3.0) as buffer:
            component = buffer.payload.components[0]
            raw = np.array(component.data, copy=True)
            image, encoding, white = frame_to_rgb(
                raw, component.width, component.height, component.data_format
            )
    finally:
        ia.stop()
        ia.destroy()
        harvester.reset()
    assert (encoding, white, image.shape) == ("linear16", 65280, (400, 400, 3))
    assert np.array_equal(image[..., 0].ravel(), raw.astype(np.uint16) << 8)
