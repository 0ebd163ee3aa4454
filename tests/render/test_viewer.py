"""slf-view: the packed arrays reproduce pass 2, and headless Chromium (WebGL2 on
SwiftShader, no GPU) draws what the software renderer draws, within 35 dB PSNR."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from capture import Session
from estimate import SurfaceLightField, psnr_db, read_slf_npz, to_srgb8
from render import SlfScene, camera_rays
from render._viewer import ViewerServer, main, pack_scene, pinhole, session_payload, unpack
from render._views import resized, view_pose
from rigs import CameraIntrinsics

ROOT = Path(__file__).resolve().parents[2]
CAMERA_KEYS = ("run", "slf", "camera", "centre", "radius", "up", "distance", "elevation_deg")


# -- a numpy twin of the fragment shader, reading only what the page receives ----------


def _cell(i, j, fx, fy, n):
    """render._shade._cell_triangle, vectorised: corners ((i, j) x 3) and raw weights."""
    up = (fx + fy > 1.0) & (i + j <= n - 2)
    corners = (
        (np.where(up, i + 1, i), np.where(up, j + 1, j)),
        (np.where(up, i, i + 1), np.where(up, j + 1, j)),
        (np.where(up, i + 1, i), np.where(up, j, j + 1)),
    )
    w = np.where(
        up[:, None],
        np.stack([fx + fy - 1.0, 1.0 - fx, 1.0 - fy], 1),
        np.stack([1.0 - fx - fy, fx, fy], 1),
    )
    return corners, w


def _point_colour(header, t, p, view):
    colour = t["srgb_decode"][t["median"][p].astype(np.int64), 0].astype(np.float64)
    row = t["row"][p, 0]
    active = row >= 0
    a, v_dir = row[active].astype(np.int64), view[active]
    normal = t["normal"][p[active]].astype(np.float64)
    w = 2.0 * np.sum(normal * v_dir, 1, keepdims=True) * normal - v_dir
    w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-30)
    w = w @ np.asarray(header["environment"])  # rows R^T w
    s = np.sin(0.5 * np.pi * w)
    pt = s / np.abs(s).sum(1, keepdims=True)
    n = header["n"]
    u, v = np.abs(pt[:, 0]) * n, np.abs(pt[:, 1]) * n
    over = np.maximum(u + v - n, 0.0)
    u, v = u - 0.5 * over, v - 0.5 * over
    li = np.clip(np.floor(u).astype(np.int64), 0, n - 1)
    lj = np.clip(np.floor(v).astype(np.int64), 0, n - 1)
    outside = li + lj > n - 1
    li, lj = li - (outside & (li > 0)), lj - (outside & (li <= 0))
    corners, o = _cell(li, lj, u - li, v - lj, n)
    o = np.clip(o, 0.0, 1.0)
    o /= o.sum(1, keepdims=True)
    sx, sy = np.where(pt[:, 0] < 0, -1, 1), np.where(pt[:, 1] < 0, -1, 1)
    below = (pt[:, 2] < 0).astype(np.int64)
    # The lattice texture: texel (x, y) = basis.lattice[y, x].
    ids = [t["lattice"][sx * ci + n, sy * cj + n, below] for ci, cj in corners]
    q, nv = header["q"], header["v"]
    mode = header["subspace_mode"]
    table = {"zero": np.zeros_like(a), "row": a}.get(mode)
    if table is None:
        table = t["subspace"][a, 0].astype(np.int64)
    b = np.ones((len(a), q))
    if header["has_coefficients"]:
        b = t["coefficient"].reshape(-1, q)[a].astype(np.float64)
        total = b.sum(1, keepdims=True)
        b = np.where(total > 0, b / np.maximum(total, 1e-12), 1.0 / q)
    protos = t["prototype"].astype(np.float64)
    residual = np.zeros((len(a), 3))
    for j in range(q):
        first = (table * q + j) * nv
        lookup = sum(o[:, c : c + 1] * protos[first + ids[c]] for c in range(3))
        residual += b[:, j : j + 1] * lookup
    colour[active] += residual
    return np.maximum(colour, 0.0)


def shade_packed(header, t, base_face, b12, view):
    """Linear RGB of k pixels from their base face, (b1, b2) and view direction (k, 3),
    with the fragment shader's arithmetic on the unpacked textures ``t``."""
    grid = t["face_grid"][base_face].astype(np.int64)
    n, first = grid[:, 0], grid[:, 1]
    x, y = np.maximum(b12[:, 0], 0.0) * n, np.maximum(b12[:, 1], 0.0) * n
    j = np.clip(np.floor(y).astype(np.int64), 0, n - 1)
    i = np.clip(np.floor(x).astype(np.int64), 0, n - 1 - j)
    corners, w = _cell(i, j, np.clip(x - i, 0, 1), np.clip(y - j, 0, 1), n)
    w = np.maximum(w, 0.0)
    w /= np.maximum(w.sum(1, keepdims=True), 1e-30)
    out = np.zeros((len(base_face), 3))
    for c, (gi, gj) in enumerate(corners):
        p = first + gj * (n + 1) - (gj * (gj - 1)) // 2 + gi
        out += w[:, c : c + 1] * _point_colour(header, t, p, view)
    return out


# -- fields --------------------------------------------------------------------------


def _rotation(ax, ay, az):
    cx, sx, cy, sy, cz, sz = (f(np.radians(a)) for a in (ax, ay, az) for f in (np.cos, np.sin))
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _random_scene(scene: SlfScene, method: str, seed: int = 3) -> SlfScene:
    """The same geometry with a random stored field of ``method`` (lumisphere
    subdivision 2), an environment rotation for fair and hybrid: every branch of the
    shader on real geometry."""
    rng = np.random.default_rng(seed)
    n = scene.field.num_points
    diffuse = rng.random(n) < 0.3
    a, nv, q = int((~diffuse).sum()), 4 * 4**2 + 2, 3
    arrays = {
        "fair": lambda: {"values": rng.normal(0, 0.1, (a, nv, 3)).astype(np.float16)},
        "fq": lambda: {"codewords": rng.normal(0, 0.2, (9, nv, 3)).astype(np.float16),
                       "indices": rng.integers(0, 9, a).astype(np.uint16)},
        "pfa": lambda: {"prototypes": rng.normal(0, 0.2, (q, nv, 3)).astype(np.float16),
                        "coefficients": rng.integers(0, 256, (a, q)).astype(np.uint8)},
        "hybrid": lambda: {"prototypes": rng.normal(0, 0.2, (5, q, nv, 3)).astype(np.float16),
                           "assignments": rng.integers(0, 5, a).astype(np.uint16),
                           "coefficients": rng.integers(0, 256, (a, q)).astype(np.uint8)},
    }[method]()  # fmt: skip
    if method in ("fair", "hybrid"):
        arrays["environment_rotation"] = _rotation(20, -35, 50)
    field = SurfaceLightField(
        method, 2, scene.field.normals, scene.field.medians_srgb, diffuse, arrays
    )
    _, geometry = read_slf_npz(scene.path)
    return SlfScene(field, geometry, scene.occluders, scene.path)


@pytest.fixture(scope="module")
def payload(small_pfa_estimate):
    session, run = small_pfa_estimate
    header, blob, scene = session_payload(session, run)
    return header, blob, scene


def _camera(header, width, height) -> CameraIntrinsics:
    c = header["camera"]
    full = CameraIntrinsics(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"])
    return resized(full, width, height)


# -- packing, no browser --------------------------------------------------------------


@pytest.mark.parametrize("method", ["stored", "fair", "fq", "pfa", "hybrid"])
def test_packed_arrays_reproduce_pass2(payload, method):
    """A numpy twin of the shader, fed only the unpacked blob, gives pass 2's colours."""
    header, blob, scene = payload
    if method != "stored":
        scene = _random_scene(scene, method)
        header, blob = pack_scene(scene)
    assert len(blob) == header["bytes"]["sent"]
    assert header["bytes"]["color"] == scene.field.color_bytes()
    t = unpack(header, blob)
    intrinsics = pinhole(_camera(payload[0], 200, 150))
    pose = view_pose(scene.centre_and_radius()[0], [0, 0, 1], 40.0, 25.0, payload[0]["distance"])
    fragments = scene.pass1(intrinsics, pose)
    expected = scene.pass2(fragments, intrinsics, pose)
    mask = fragments.object_mask
    assert mask.sum() > 2000
    face, local = fragments.face[mask], fragments.bary[mask].astype(np.float64)
    corner = 3 * face[:, None] + np.arange(3)  # the page's unshared corners
    position = np.einsum("kc,kcj->kj", local, t["position"][corner].astype(np.float64))
    b12 = np.einsum("kc,kcj->kj", local, t["bary"][corner].astype(np.float64))
    base_face = t["base_face"][corner[:, 0], 0]
    view = pose[:3, 3] - position
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    # The shader's view direction (eye minus the interpolated point) is the pixel's ray.
    rays = -(camera_rays(intrinsics)[mask] @ pose[:3, :3].T)
    np.testing.assert_allclose(view, rays, atol=1e-6)
    np.testing.assert_array_equal(base_face, scene.finest_base_face[face])
    got = shade_packed(header, t, base_face, b12, view)
    np.testing.assert_allclose(got, expected[mask], atol=2e-5)


def test_header_describes_the_blob(payload):
    header, blob, scene = payload
    spans = sorted(
        (s["offset"], s["offset"] + s["nbytes"])
        for group in ("textures", "buffers")
        for s in header[group].values()
    )
    assert all(start % 8 == 0 for start, _ in spans)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert spans[-1][1] == len(blob)
    for name, spec in header["textures"].items():
        assert spec["width"] <= header["texture_width"] or name == "lattice"
        assert spec["width"] * spec["height"] >= max(spec["count"], 1)
    assert header["buffers"]["position"]["count"] == 3 * len(scene.faces[-1])
    assert header["buffers"]["occluder"]["count"] > 0  # the simulator's platform
    json.dumps(header)  # what /slf.json sends


# -- the browser ----------------------------------------------------------------------


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    message = "Debian's chromium is not installed (make test-deps installs it)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def browser_frame(server: ViewerServer, query: str, profile: Path, timeout_s: float = 90.0):
    """Open the page in headless Chromium (WebGL2 on SwiftShader) and wait for the
    canvas it posts back. Returns (Frame, Chromium's console lines)."""
    flags = [
        "--headless=new",
        "--no-sandbox",  # needed as root
        "--use-gl=angle",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        f"--user-data-dir={profile}",
        "--no-first-run",
        "--no-default-browser-check",
        "--disable-extensions",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-domain-reliability",
        "--disable-client-side-phishing-detection",
        "--no-pings",
        # No name resolves but the page's own address: the browser reaches nothing else.
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        "--enable-logging=stderr",
        "--v=0",
    ]
    server.frame_event.clear()
    count = server.frames_received
    process = subprocess.Popen(
        [_chromium(), *flags, server.url + "?" + query],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group: its helpers end with it
    )
    try:
        deadline = time.monotonic() + timeout_s
        while server.frames_received == count and time.monotonic() < deadline:
            if process.poll() is not None:
                break
            server.frame_event.wait(0.2)
    finally:
        try:
            os.killpg(process.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            _, err = process.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            _, err = process.communicate()
    lines = err.decode(errors="replace").splitlines()
    # Everything the page's console got (Chromium logs every level alike), less the
    # one performance note that the page's timing read-back causes by design.
    console = [
        line
        for line in lines
        if ":CONSOLE" in line and "GL Driver Message (OpenGL, Performance" not in line
    ]
    if server.frames_received == count:
        tail = "\n".join(lines[-15:])
        pytest.fail(f"no frame from the page; page reports {server.logs}; chromium:\n{tail}")
    return server.frames[-1], console


@pytest.fixture(scope="module")
def served(payload):
    header, blob, scene = payload
    server = ViewerServer(header, blob, 0)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1})
    thread.start()
    yield server
    server.shutdown()
    server.server_close()
    thread.join()


@pytest.mark.parametrize(
    ("method", "view", "size"),
    [("stored", (30.0, 20.0), (320, 240)), ("stored", (210.0, -10.0), (160, 120)),
     ("hybrid", (120.0, 35.0), (240, 180)), ("fair", (300.0, 10.0), (200, 150)),
     ("fq", (60.0, 50.0), (200, 150))],
)  # fmt: skip
def test_browser_draws_what_the_software_renderer_draws(
    payload, served, tmp_path, method, view, size
):
    header, blob, scene = payload
    if method != "stored":
        scene = _random_scene(scene, method)
        packed, served.blob = pack_scene(scene)
        packed.update({k: header[k] for k in CAMERA_KEYS})
        served.header_bytes = json.dumps(packed).encode()
    else:
        served.header_bytes, served.blob = json.dumps(header).encode(), blob
    served.logs.clear()
    (width, height), (az, el) = size, view
    query = f"view={az},{el}&size={width}x{height}&readback=1&frames=10"
    started = time.monotonic()
    frame, console = browser_frame(served, query, tmp_path / "profile")
    seconds = time.monotonic() - started
    assert served.logs == [], served.logs
    assert console == [], console  # nothing written to the page's console at all
    assert frame.rgba.shape == (height, width, 4)
    # The software renderer at the same view: the same camera without lens distortion.
    intrinsics = pinhole(_camera(header, width, height))
    pose = view_pose(np.array(header["centre"]), header["up"], az, el, header["distance"])
    reference = to_srgb8(scene.render(intrinsics, pose).linear)
    browser = frame.rgba[..., :3]
    psnr, rms = psnr_db(browser, reference, np.ones((height, width), bool))
    object_px = int(np.any(reference > 0, axis=2).sum())
    # Measured: 52.8 to 57.6 dB (the stored PFA run), the object's pixels equal within 0.1 %.
    print(f"\n{method} az {az} el {el} {width}x{height}: {psnr:.2f} dB, rms {rms:.3f}, "
          f"frame {frame.query['frame_ms']} ms, {seconds:.1f} s in chromium")  # fmt: skip
    assert object_px > 500
    assert psnr >= 35.0, f"{psnr:.2f} dB (rms {rms:.2f}) against the software renderer"
    assert float(frame.query["frame_ms"]) > 0
    assert header["method"] in frame.query["status"] or method != "stored"


# -- errors and the command -----------------------------------------------------------


def test_bad_input_is_named(small_pfa_estimate, tmp_path, capsys):
    session, run = small_pfa_estimate
    empty = tmp_path / "empty"
    Session.open(empty, create=True)
    assert main([str(empty), "--no-open-browser"]) == 1
    # An empty session: the first missing link of the chain, not "run slf-estimate".
    assert "no estimate/<run>/slf.npz (the session has no range scans" in capsys.readouterr().err
    assert main([str(session.root), "--slf", "no-such-run", "--no-open-browser"]) == 1
    assert "no-such-run/slf.npz: not found (runs in this session: [" in capsys.readouterr().err
    # A session of its own for broken files: the shared one's newest run must stay good.
    bad = tmp_path / "bad"
    shutil.copytree(session.root, bad, ignore=shutil.ignore_patterns("estimate", "render"))
    (bad / "estimate" / "garbage").mkdir(parents=True)
    (bad / "estimate" / "garbage" / "slf.npz").write_bytes(b"not a zip")
    assert main([str(bad), "--slf", "garbage", "--no-open-browser"]) == 1
    assert "garbage/slf.npz: cannot read as npz" in capsys.readouterr().err
    with np.load(session.path(f"estimate/{run}/slf.npz")) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["schema"] = np.array(1)
    (bad / "estimate" / "old").mkdir()
    np.savez(bad / "estimate" / "old" / "slf.npz", **arrays)
    assert main([str(bad), "--slf", "old", "--no-open-browser"]) == 1
    assert "old/slf.npz: schema: expected 2, found 1" in capsys.readouterr().err
    del arrays["medians_srgb"]
    arrays["schema"] = np.array(2)
    np.savez(bad / "estimate" / "old" / "slf.npz", **arrays)
    assert main([str(bad), "--slf", "old", "--no-open-browser"]) == 1
    assert "expected an array 'medians_srgb', found none" in capsys.readouterr().err
    assert main([str(tmp_path / "nowhere"), "--no-open-browser"]) == 1
    assert "session folder not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:  # a switch takes no value
        main([str(session.root), "--open-browser", "maybe"])
    assert usage.value.code == 2
    assert main([str(session.root), "--port", "70000"]) == 2
    assert "--port: expected a port from 0 to 65535, found 70000" in capsys.readouterr().err


def test_a_port_in_use_is_named(small_pfa_estimate, capsys):
    session, run = small_pfa_estimate
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = [str(session.root), "--slf", run, "--port", str(port), "--no-open-browser"]
        assert main(argv) == 1
    err = capsys.readouterr().err
    assert f"--port: 127.0.0.1:{port} is in use" in err and "--port 0" in err


def test_the_command_serves_the_page_until_stopped(small_pfa_estimate):
    session, run = small_pfa_estimate
    argv = [sys.executable, "-m", "render._viewer", str(session.root), "--slf", run,
            "--port", "0", "--no-open-browser"]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                               text=True, cwd=ROOT)  # fmt: skip
    try:
        line = process.stdout.readline()
        assert line.startswith(f"slf-view: {run} (pfa, 12800 faces; photograph.slf,"), line
        url = line.split(" at ")[1].split()[0]
        with urllib.request.urlopen(url + "slf.json", timeout=10) as response:
            header = json.loads(response.read())
        assert header["method"] == "pfa" and header["run"] == run
        # The 3D photograph as it is on disk, for the page to decode.
        assert header["photograph"] == "photograph.slf"
        with urllib.request.urlopen(url + "photograph.slf", timeout=10) as response:
            assert response.read() == session.path(f"estimate/{run}/photograph.slf").read_bytes()
        for page in ("", "viewer.js", "photograph.js"):
            with urllib.request.urlopen(url + page, timeout=10) as response:
                assert response.status == 200 and b"slf-view" in response.read()
        with pytest.raises(urllib.error.HTTPError) as missing:
            urllib.request.urlopen(url + "etc/passwd", timeout=10)
        assert missing.value.code == 404
        request = urllib.request.Request(
            url + "log", data=b'{"level": "error", "message": "from the test"}', method="POST"
        )
        with urllib.request.urlopen(request, timeout=10) as response:
            assert response.status == 204
        # A report's control characters (terminal escape codes) are not printed as such.
        request = urllib.request.Request(
            url + "log", data=b'{"level": "error", "message": "\\u001b[2Jwiped"}', method="POST"
        )
        with urllib.request.urlopen(request, timeout=10) as response:
            assert response.status == 204
        # Another host name pointed at 127.0.0.1 (DNS rebinding) is refused.
        request = urllib.request.Request(url + "slf.json", headers={"Host": "evil.example:80"})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(request, timeout=10)
        assert refused.value.code == 403
        # A page of another site posting to the viewer carries its Origin: refused.
        request = urllib.request.Request(
            url + "log", data=b'{"level": "error", "message": "x"}', method="POST",
            headers={"Origin": "http://evil.example"},
        )  # fmt: skip
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(request, timeout=10)
        assert refused.value.code == 403
        # A Content-Length that is not a number: a 400, not a server traceback.
        host, port = url.split("//")[1].rstrip("/").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as raw:
            raw.sendall(f"POST /log HTTP/1.1\r\nHost: {host}:{port}\r\n"
                        "Content-Length: abc\r\n\r\n".encode())  # fmt: skip
            assert raw.recv(100).startswith(b"HTTP/1.1 400")
    finally:
        process.send_signal(signal.SIGTERM)  # as Ctrl-C; SIGINT may be ignored in CI
        out, err = process.communicate(timeout=20)
    assert process.returncode == 0, err
    assert "slf-view: stopped" in out
    assert "slf-view: page error: from the test" in err
    assert "slf-view: page error: ?[2Jwiped" in err and "\x1b" not in err
    assert "Traceback" not in err
