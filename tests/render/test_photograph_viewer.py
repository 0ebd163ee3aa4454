"""The browser reads ``photograph.slf`` itself (``render/viewer/photograph.js``): the
arrays it decodes are those the server packs from the same file, and the page exported by
``slf-view --export``, served by a plain static web server, draws what the software
renderer draws."""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from estimate import psnr_db, to_srgb8
from render._viewer import _Handler, export_viewer, pack_scene, pinhole, unpack, view_settings
from render._views import view_pose
from tests.render.test_viewer import _camera, browser_frame

ROOT = Path(__file__).resolve().parents[2]
DECODE = """
const fs = require("fs");
const { decodePhotograph } = require(process.argv[2]);
(async () => {
  const data = fs.readFileSync(process.argv[3]);
  const view = JSON.parse(fs.readFileSync(process.argv[4], "utf8"));
  const buffer = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
  const { header, blob } = await decodePhotograph(buffer, view);
  fs.writeFileSync(process.argv[5] + ".json", JSON.stringify(header));
  fs.writeFileSync(process.argv[5] + ".bin", Buffer.from(blob));
})().catch((e) => { console.error(e.message); process.exit(1); });
"""


def _node() -> str:
    path = shutil.which("node") or shutil.which("nodejs")
    if path is None:
        message = "Debian's nodejs is not installed (make test-deps installs it)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


def _decode_in_node(tmp_path, photograph: Path, settings: dict):
    script, view, out = tmp_path / "decode.js", tmp_path / "view.json", tmp_path / "out"
    script.write_text(DECODE)
    view.write_text(json.dumps(settings))
    reader = ROOT / "render" / "viewer" / "photograph.js"
    run = subprocess.run([_node(), str(script), str(reader), str(photograph), str(view), str(out)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    return run, out


def test_the_page_decodes_the_arrays_the_server_packs(small_pfa_estimate, tmp_path):
    session, run = small_pfa_estimate
    settings, path, scene = view_settings(session, run)
    result, out = _decode_in_node(tmp_path, path, settings)
    assert result.returncode == 0, result.stderr
    header = json.loads(out.with_suffix(".json").read_text())
    decoded = unpack(header, out.with_suffix(".bin").read_bytes())
    reference_header, blob = pack_scene(scene)
    reference = unpack(reference_header, blob)
    assert set(decoded) == set(reference)
    for name, array in reference.items():
        # The grid normals and vertices are recomputed in JavaScript's float64 as numpy
        # does; measured equal to the bit.
        np.testing.assert_allclose(decoded[name], array, rtol=0, atol=1e-6, err_msg=name)
    for key in ("method", "v", "q", "tables", "num_points", "num_active", "subspace_mode",
                "has_coefficients", "faces", "base_faces", "levels"):  # fmt: skip
        assert header[key] == reference_header[key], key


def test_a_damaged_file_is_named_in_the_page(small_pfa_estimate, tmp_path):
    session, run = small_pfa_estimate
    settings, path, _ = view_settings(session, run)
    cut = tmp_path / "cut.slf"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    result, _ = _decode_in_node(tmp_path, cut, settings)
    assert result.returncode == 1 and "truncated" in result.stderr, result.stderr


class _StaticServer(ThreadingHTTPServer):
    """A plain static file server of one folder, which also takes the page's read-back
    (``POST /frame``, ``/log``) the way slf-view's server does, for the test to see."""

    daemon_threads = True

    def __init__(self, folder: Path):
        handler = type("Handler", (SimpleHTTPRequestHandler,), {
            "do_POST": _Handler.do_POST, "_send": _Handler._send, "_host_ok": _Handler._host_ok,
            "_origin_ok": _Handler._origin_ok,
            "log_message": lambda *a: None})  # fmt: skip
        super().__init__(("127.0.0.1", 0), functools.partial(handler, directory=str(folder)))
        self.logs, self.frames, self.frame_event, self.on_log = [], [], threading.Event(), None
        self.frames_received = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/"


def test_the_exported_folder_draws_on_a_static_server(small_pfa_estimate, tmp_path):
    session, run = small_pfa_estimate
    folder = export_viewer(session, tmp_path / "export", run)
    assert sorted(p.name for p in folder.iterdir()) == [
        "index.html", "photograph.js", "photograph.slf", "slf.json", "viewer.js"]  # fmt: skip
    settings, _, scene = view_settings(session, run)
    server = _StaticServer(folder)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1})
    thread.start()
    try:
        width, height, az, el = 240, 180, 40.0, 25.0
        query = f"view={az},{el}&size={width}x{height}&readback=1&frames=5"
        started = time.monotonic()
        frame, console = browser_frame(server, query, tmp_path / "profile")
        seconds = time.monotonic() - started
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
    assert server.logs == [] and console == [], (server.logs, console)
    intrinsics = pinhole(_camera(settings, width, height))
    pose = view_pose(np.array(settings["centre"]), settings["up"], az, el, settings["distance"])
    reference = to_srgb8(scene.render(intrinsics, pose).linear)
    psnr, rms = psnr_db(frame.rgba[..., :3], reference, np.ones((height, width), bool))
    print(f"\nexported page: {psnr:.2f} dB against the software renderer, {seconds:.1f} s")
    assert int(np.any(reference > 0, axis=2).sum()) > 500
    assert psnr >= 35.0, f"{psnr:.2f} dB (rms {rms:.2f}) against the software renderer"
    assert "decoded here" in frame.query["status"]
