"""``slf-view SESSION``: the browser viewer. A stored surface light field is packed into
raw little-endian arrays that WebGL2 uploads as textures as they are, and served with a
static page (``render/viewer/``) on 127.0.0.1; the page evaluates the field per pixel in a
fragment shader (the arithmetic of ``render._shade``), with orbit and zoom controls.

Wire format: ``GET /slf.json``, a header (:func:`pack_scene`: shapes, formats, byte
offsets; the camera and the object's centre), and ``GET /slf.bin``, the arrays one after
another, each at a multiple of 8 bytes. Every per-point array is a 2D texture
:data:`TEXTURE_WIDTH` texels wide (fewer when it has fewer texels), element ``i`` at texel
``(i % width, i // width)``, so the shader reads any of them with one ``texelFetch``.
What is stored stays as stored where WebGL2 can read it directly: prototypes and
codewords float16, coefficients uint8, indices uint16, medians 8-bit sRGB (decoded by a
256-entry table computed here, so the browser's ``pow`` plays no part).

The page reports back to the server: ``POST /log`` (uncaught errors and
``console.error``, JSON ``{"level", "message"}``) and ``POST /frame`` (a canvas read back
with ``gl.readPixels``, raw RGBA bytes, bottom row first, with ``width``, ``height`` and
``frame_ms`` in the query), so that a test can compare the browser's pixels with the
software renderer's without a screenshot tool.
"""

from __future__ import annotations

import argparse
import errno
import json
import signal
import sys
import threading
import webbrowser
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from capture import Session, command
from capture.layout import CAMERAS, GT_CAMERAS
from estimate import scene_occluders
from reconstruct import read_cameras
from rigs import CameraIntrinsics, SlfError, srgb_to_linear
from rigs.config import add_flags, from_args

from ._config import ViewerConfig
from ._scene import RenderError, SlfScene
from ._views import _report_of, find_slf

__all__ = [
    "TEXTURE_WIDTH",
    "PageFrame",
    "export_viewer",
    "view_settings",
    "ViewerServer",
    "main",
    "pack_scene",
    "pinhole",
    "session_payload",
    "unpack",
]

SCHEMA = 1
# WebGL2 guarantees MAX_TEXTURE_SIZE >= 2048; a wider texture could fail somewhere.
TEXTURE_WIDTH = 2048
_ALIGN = 8  # Float32Array and friends need offsets that are multiples of their size
STATIC = Path(__file__).resolve().parent / "viewer"
_STATIC_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/viewer.js": ("viewer.js", "text/javascript; charset=utf-8"),
    "/photograph.js": ("photograph.js", "text/javascript; charset=utf-8"),
}
# texture format -> (numpy dtype, channels), as WebGL2 reads them (viewer.js FORMATS)
_FORMATS = {
    "RGB32F": ("<f4", 3),
    "R32F": ("<f4", 1),
    "RGB16F": ("<f2", 3),
    "RGB8UI": ("u1", 3),
    "R8UI": ("u1", 1),
    "R16UI": ("<u2", 1),
    "R32I": ("<i4", 1),
    "RG32I": ("<i4", 2),
}
_BUFFER_TYPES = {"f32": "<f4", "i32": "<i4"}
_MAX_POST_BYTES = 64 << 20
# The page's frames kept for a caller (the tests read the latest); older ones are dropped.
_KEEP_FRAMES = 4
# A report from the page is printed at most this long, control characters shown as "?".
_MAX_LOG_CHARS = 2000


class _Packer:
    """Arrays appended to one blob at aligned offsets, described in a header."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.textures: dict = {}
        self.buffers: dict = {}

    def _append(self, data: bytes) -> int:
        pad = -self.size % _ALIGN
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        offset = self.size
        self.parts.append(data)
        self.size += len(data)
        return offset

    def texture(self, name: str, values, fmt: str, *, width: int | None = None) -> None:
        """A texture of ``values`` (count, channels) in layout order (or ``width`` wide,
        for a genuinely 2D table). At least one texel: WebGL2 has no empty texture and
        every sampler must be bound (the unused ones get a zero texel)."""
        dtype, channels = _FORMATS[fmt]
        flat = np.asarray(values).astype(dtype, copy=False).reshape(-1, channels)
        count = len(flat)
        if width is None:
            width = min(max(count, 1), TEXTURE_WIDTH)
        height = max(-(-count // width), 1)
        texels = np.zeros((width * height, channels), dtype)
        texels[:count] = flat
        offset = self._append(texels.tobytes())
        self.textures[name] = {
            "format": fmt,
            "count": count,
            "width": width,
            "height": height,
            "offset": offset,
            "nbytes": texels.nbytes,
        }

    def buffer(self, name: str, values, kind: str) -> None:
        """A vertex attribute buffer (count, components)."""
        array = np.ascontiguousarray(values, _BUFFER_TYPES[kind])
        array = array.reshape(len(array), -1)
        offset = self._append(array.tobytes())
        self.buffers[name] = {
            "type": kind,
            "count": len(array),
            "components": array.shape[1],
            "offset": offset,
            "nbytes": array.nbytes,
        }

    def blob(self) -> bytes:
        return b"".join(self.parts)


def pack_scene(scene: SlfScene) -> tuple[dict, bytes]:
    """Pack a scene's field and finest mesh for the browser.

    Parameters
    ----------
    scene : SlfScene
        Its ``occluders`` are packed too (drawn black, depth only, as pass 1 does).

    Returns
    -------
    header : dict, JSON-able: ``textures`` and ``buffers`` (name -> format, count,
        width, height or components, offset, nbytes), the mixture's sizes ``q``
        (prototypes per subspace), ``v`` (lumisphere vertices), ``n`` (2**s),
        ``subspace_mode`` ("zero": PFA, one table; "texture": FQ and hybrid, the stored
        index; "row": fair, each active point its own table), ``has_coefficients``,
        ``environment`` (3, 3) row-major, ``bytes`` (``color``: as the report counts
        them; ``sent``: the blob)
    blob : bytes, the arrays at their offsets

    Notes
    -----
    Textures, per grid point (n): ``row`` R32I (its active row, -1 median only),
    ``normal`` RGB32F, ``median`` RGB8UI (sRGB); per active point (a): ``subspace`` R16UI,
    ``coefficient`` R8UI (a * q, row-major); ``prototype`` RGB16F (S * q * V, element
    ``(s q + j) V + v``); per base face ``face_grid`` RG32I (resolution N_f, offset of its
    first grid point); ``lattice`` RG32I (2N+1) x (2N+1), texel (x, y) = ``basis.lattice
    [y, x]`` (the vertex ids for z >= 0 and z <= 0); ``srgb_decode`` R32F (256,).
    Buffers, per corner of the finest faces (3 m, unshared so that each corner carries its
    own base face): ``position`` f32 x 3 (world, metres), ``bary`` f32 x 2 (b1, b2 of
    the corner in its base face: ``corner_bary[:, :, 1:]``), ``base_face`` i32; and
    ``occluder`` f32 x 3 (unrolled triangles).
    """
    field_ = scene.field
    method = field_.method
    arrays = field_.arrays
    active = ~field_.diffuse
    num_active = int(active.sum())
    p = _Packer()
    p.texture("row", np.where(active, np.cumsum(active) - 1, -1), "R32I")
    p.texture("normal", field_.normals, "RGB32F")
    p.texture("median", field_.medians_srgb, "RGB8UI")
    p.texture("srgb_decode", srgb_to_linear(np.arange(256) / 255.0), "R32F")
    if method == "fair":
        prototypes = np.asarray(arrays["values"])[:, None]  # (a, 1, V, 3)
        subspace, subspace_mode, coefficients = None, "row", None
    elif method == "fq":
        prototypes = np.asarray(arrays["codewords"])[:, None]
        subspace, subspace_mode, coefficients = arrays["indices"], "texture", None
    elif method == "pfa":
        prototypes = np.asarray(arrays["prototypes"])[None]
        subspace, subspace_mode, coefficients = None, "zero", arrays["coefficients"]
    else:
        prototypes = np.asarray(arrays["prototypes"])
        subspace, subspace_mode = arrays["assignments"], "texture"
        coefficients = arrays["coefficients"]
    num_tables, q, nv = prototypes.shape[:3]
    if nv != scene.basis.num_vertices:
        raise RenderError(
            f"{scene.path}: {method} prototypes: expected {scene.basis.num_vertices} lumisphere "
            f"vertices (subdivision {field_.subdivision}), found {nv}"
        )
    # float16 as stored: the shader's values are the file's values.
    p.texture("prototype", np.asarray(prototypes, np.float16), "RGB16F")
    p.texture("subspace", np.zeros(0) if subspace is None else subspace, "R16UI")
    p.texture("coefficient", np.zeros(0) if coefficients is None else coefficients, "R8UI")
    layout = scene.layout
    p.texture("face_grid", np.stack([layout.face_resolution, layout.face_offsets[:-1]], 1), "RG32I")
    lattice = np.asarray(scene.basis.lattice)
    p.texture("lattice", lattice, "RG32I", width=lattice.shape[1])

    faces = scene.faces[-1]
    p.buffer("position", scene.vertices[faces.reshape(-1)], "f32")
    p.buffer("bary", scene.corner_bary[:, :, 1:].reshape(-1, 2), "f32")
    p.buffer("base_face", np.repeat(scene.finest_base_face, 3), "i32")
    p.buffer("occluder", _occluder_corners(scene), "f32")

    # Indices the shader computes in int32 and texture heights the browser must allow.
    largest = max(field_.num_points, num_tables * q * nv, num_active * q)
    if largest >= 2**31:
        raise RenderError(f"{scene.path}: {largest} elements in one table exceed int32 indices")
    blob = p.blob()
    header = {
        "schema": SCHEMA,
        "method": method,
        "subdivision": int(field_.subdivision),
        "n": 2 ** int(field_.subdivision),
        "v": int(nv),
        "q": int(q),
        "tables": int(num_tables),
        "num_points": int(field_.num_points),
        "num_active": num_active,
        "subspace_mode": subspace_mode,
        "has_coefficients": coefficients is not None,
        "environment": np.asarray(
            arrays.get("environment_rotation", np.eye(3)), np.float64
        ).tolist(),
        "texture_width": TEXTURE_WIDTH,
        "faces": int(len(faces)),
        "base_faces": int(len(scene.faces[0])),
        "levels": scene.levels,
        "textures": p.textures,
        "buffers": p.buffers,
        "bytes": {"color": field_.color_bytes(), "sent": len(blob)},
    }
    return header, blob


def unpack(header: dict, blob: bytes) -> dict:
    """The arrays of :func:`pack_scene` back from the blob, as the page sees them.

    Returns
    -------
    dict : textures as (count, channels) arrays (the layout's padding dropped; the
        lattice as (height, width, 2)), buffers as (count, components)
    """
    out = {}
    for name, spec in header["textures"].items():
        dtype, channels = _FORMATS[spec["format"]]
        texels = np.frombuffer(
            blob, dtype, spec["width"] * spec["height"] * channels, spec["offset"]
        ).reshape(-1, channels)
        if name == "lattice":
            out[name] = texels.reshape(spec["height"], spec["width"], channels)
        else:
            out[name] = texels[: spec["count"]]
    for name, spec in header["buffers"].items():
        dtype = _BUFFER_TYPES[spec["type"]]
        out[name] = np.frombuffer(
            blob, dtype, spec["count"] * spec["components"], spec["offset"]
        ).reshape(spec["count"], spec["components"])
    return out


# -- the session ----------------------------------------------------------------------


def session_payload(session: Session, run: str | None = None) -> tuple[dict, bytes, SlfScene]:
    """Pack a session's estimate for the page, with the camera ``slf-render`` would use.

    The camera is the session's (its first usable photo's intrinsics, *without* lens
    distortion: the page is a plain pinhole), the orbit centre the object's bounding box
    centre, ``up`` the rig's z axis, the distance the median photo distance, as
    ``render._views.render_session`` chooses them.

    Returns
    -------
    header : dict, :func:`pack_scene`'s plus ``run``, ``slf`` (path), ``camera``
        (width, height, fx, fy, cx, cy), ``centre``, ``radius``, ``up``, ``distance``,
        ``elevation_deg``
    blob : bytes
    scene : SlfScene, as packed (with its occluders)

    Raises
    ------
    RenderError, EstimateError
        No ``slf.npz``, a bad one (``estimate.read_slf_npz``'s messages), no cameras.
    """
    name, slf_path = find_slf(session, run)
    scene, orbit = _scene_and_orbit(session, slf_path, slf_path)
    header, blob = pack_scene(scene)
    header.update(run=name, slf=str(slf_path), **orbit)
    return header, blob, scene


def _scene_and_orbit(session: Session, slf_path: Path, path: Path) -> tuple[SlfScene, dict]:
    """The scene in ``path`` (``slf.npz`` or ``photograph.slf``) with its occluders, and
    the camera and orbit the page starts from (``camera``, ``centre``, ``radius``,
    ``up``, ``distance``, ``elevation_deg``), as ``render._views.render_session`` chooses
    them; ``slf_path`` is the run's ``slf.npz`` (its report names the geometry)."""
    report = _report_of(session, slf_path)
    geometry = report.get("settings", {}).get("geometry", "reconstruct")
    scene = SlfScene.load(path)
    scene.occluders = scene_occluders(session, geometry, scene.vertices)
    cameras_rel = GT_CAMERAS if geometry == "ground-truth" else CAMERAS
    cameras, _images, _shots, world_from_rig = read_cameras(session, cameras_rel)
    intrinsics = pinhole(cameras[0][0])
    centre, radius = scene.centre_and_radius()
    up = world_from_rig[:3, 2] if world_from_rig is not None else np.array([0.0, 0.0, 1.0])
    distances = [np.linalg.norm(w[:3, 3] - centre) for _, w in cameras]
    return scene, {
        "camera": {k: getattr(intrinsics, k) for k in ("width", "height", "fx", "fy", "cx", "cy")},
        "centre": centre.tolist(),
        "radius": float(radius),
        "up": (np.asarray(up, np.float64) / np.linalg.norm(up)).tolist(),
        "distance": float(np.median(distances)),
        "elevation_deg": 20.0,
    }


def _occluder_corners(scene: SlfScene) -> np.ndarray:
    """The occluders' triangles unrolled, (3 t, 3) float64 (drawn for depth only)."""
    corners = [np.asarray(v, np.float64)[np.asarray(f, np.int64).reshape(-1)]
               for v, f in scene.occluders]  # fmt: skip
    return np.vstack(corners) if corners else np.zeros((0, 3))


def view_settings(session: Session, run: str | None = None) -> tuple[dict, Path, SlfScene]:
    """What the page needs beside ``photograph.slf`` to draw it (``slf.json`` in
    photograph mode): the camera and orbit of :func:`session_payload`, the occluders'
    triangles (the platform), and the tables that depend only on the lumisphere basis's
    subdivision (its lattice, the sRGB decode table). The file itself is sent as it is
    on disk and decoded by the page (``viewer/photograph.js``).

    Returns
    -------
    settings : dict, JSON-able, with ``photograph`` the file's name on the server
    path : Path of the run's ``photograph.slf``
    scene : SlfScene, read from that file (with its occluders), for a reference render
    """
    from estimate import PHOTOGRAPH

    name, slf_path = find_slf(session, run)
    path = slf_path.with_name(PHOTOGRAPH)
    if not path.is_file():
        raise RenderError(
            f"{path}: no such file (the run was estimated before the estimate wrote one; "
            f"rerun slf-estimate with --force)"
        )
    scene, orbit = _scene_and_orbit(session, slf_path, path)
    settings = {
        "schema": SCHEMA,
        "photograph": path.name,
        "run": name,
        "method": scene.field.method,
        "slf": str(path),
        **orbit,
        "texture_width": TEXTURE_WIDTH,
        "lumisphere_vertices": int(scene.basis.num_vertices),
        "lattice": np.asarray(scene.basis.lattice).tolist(),
        "srgb_decode": srgb_to_linear(np.arange(256) / 255.0).astype(np.float32).tolist(),
        "occluder": _occluder_corners(scene).astype(np.float32).tolist(),
    }
    return settings, path, scene


def export_viewer(session: Session, folder: Path, run: str | None = None) -> Path:
    """Write a folder any static web server can host: the page, its scripts,
    ``slf.json`` (:func:`view_settings`) and the run's ``photograph.slf`` as it is."""
    settings, path, _ = view_settings(session, run)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("index.html", "viewer.js", "photograph.js"):
        (folder / name).write_bytes((STATIC / name).read_bytes())
    settings["slf"] = path.name
    (folder / "slf.json").write_text(json.dumps(settings))
    (folder / path.name).write_bytes(path.read_bytes())
    return folder


def pinhole(intrinsics: CameraIntrinsics) -> CameraIntrinsics:
    """The same camera without lens distortion: what the page draws."""
    return replace(intrinsics, dist=(0.0, 0.0, 0.0, 0.0, 0.0))


# -- the server -----------------------------------------------------------------------


@dataclass
class PageFrame:
    """A canvas read back by the page.

    Attributes
    ----------
    rgba : (h, w, 4) uint8, top row first (flipped from ``gl.readPixels``)
    query : dict of str to str, what the page sent with it (``frame_ms``, ``view``, ...)
    """

    rgba: np.ndarray
    query: dict = field(default_factory=dict)


class ViewerServer(ThreadingHTTPServer):
    """The viewer's HTTP server on 127.0.0.1.

    Parameters
    ----------
    header, blob : from :func:`session_payload` or :func:`pack_scene`
    port : int, 0 for any free port
    on_log : callable (level, message), optional, called for every ``POST /log``

    Attributes
    ----------
    header_bytes, blob : bytes, what ``/slf.json`` and ``/slf.bin`` serve
    logs : list of (level, message), what the page reported
    frames : list of PageFrame
    frame_event : threading.Event, set whenever a frame arrives

    Raises
    ------
    RenderError
        When the port is in use (or cannot be bound).
    """

    daemon_threads = True

    def __init__(self, header: dict, blob: bytes, port: int = 8000, *, on_log=None, files=None):
        self.header_bytes = json.dumps(header).encode()
        self.blob = blob
        self.files = dict(files or {})  # path -> bytes served as they are (photograph.slf)
        self.logs: list[tuple[str, str]] = []
        self.frames: list[PageFrame] = []  # the latest _KEEP_FRAMES
        self.frames_received = 0
        self.frame_event = threading.Event()
        self.on_log = on_log
        try:
            super().__init__(("127.0.0.1", int(port)), _Handler)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise RenderError(
                    f"--port: 127.0.0.1:{port} is in use (another slf-view or server?); "
                    "choose another with --port N, or --port 0 for any free port"
                ) from None
            raise RenderError(f"--port: cannot listen on 127.0.0.1:{port} ({exc})") from None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/"

    def handle_error(self, request, client_address):
        # A browser closing a kept-alive connection (a tab closed, a test ending) is
        # not an error of the server; anything else is printed as usual.
        if not isinstance(sys.exc_info()[1], (ConnectionResetError, BrokenPipeError)):
            super().handle_error(request, client_address)


class _Handler(BaseHTTPRequestHandler):
    server: ViewerServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass  # one line per request would drown the page's own reports

    def _send(self, status: int, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _host_ok(self) -> bool:
        """Only requests addressed to this server by its loopback name: a page on another
        site that points its own host name at 127.0.0.1 (DNS rebinding) is refused."""
        host = (self.headers.get("Host") or "").strip().lower()
        name, _, port = host.rpartition(":") if host.count(":") == 1 else (host, "", "")
        if name in ("127.0.0.1", "localhost") and port in ("", str(self.server.server_address[1])):
            return True
        self._send(HTTPStatus.FORBIDDEN, b"expected Host 127.0.0.1:PORT\n", "text/plain")
        return False

    def _origin_ok(self) -> bool:
        """A POST from the viewer's own page, or from no page (a script): a page of
        another site posting to 127.0.0.1 sends its own Origin and is refused."""
        origin = (self.headers.get("Origin") or "").strip().lower()
        port = self.server.server_address[1]
        if not origin or origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}"):
            return True
        self._send(HTTPStatus.FORBIDDEN, b"expected Origin http://127.0.0.1:PORT\n",
                   "text/plain")  # fmt: skip
        return False

    def do_GET(self):  # noqa: N802 - http.server's name
        if not self._host_ok():
            return
        path = urlsplit(self.path).path
        if path in _STATIC_FILES:
            name, content_type = _STATIC_FILES[path]
            self._send(HTTPStatus.OK, (STATIC / name).read_bytes(), content_type)
        elif path == "/slf.json":
            self._send(HTTPStatus.OK, self.server.header_bytes, "application/json")
        elif path == "/slf.bin":
            self._send(HTTPStatus.OK, self.server.blob, "application/octet-stream")
        elif path in self.server.files:
            self._send(HTTPStatus.OK, self.server.files[path], "application/octet-stream")
        elif path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
        else:
            self._send(HTTPStatus.NOT_FOUND, f"{path}: not found\n".encode(), "text/plain")

    def do_POST(self):  # noqa: N802
        if not self._host_ok() or not self._origin_ok():
            return
        parts = urlsplit(self.path)
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            self.close_connection = True  # the body's end is unknown
            self._send(HTTPStatus.BAD_REQUEST, b"Content-Length: expected a byte count\n",
                       "text/plain")  # fmt: skip
            return
        if not 0 <= length <= _MAX_POST_BYTES:
            self._send(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, b"too large\n", "text/plain")
            return
        body = self.rfile.read(length)
        query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
        if parts.path == "/log":
            try:
                entry = json.loads(body)
                level, message = str(entry["level"]), str(entry["message"])
            except (ValueError, KeyError, TypeError):
                level, message = "error", f"/log: unreadable report {body[:200]!r}"
            level, message = _printable(level)[:20], _printable(message)[:_MAX_LOG_CHARS]
            self.server.logs.append((level, message))
            if self.server.on_log is not None:
                self.server.on_log(level, message)
        elif parts.path == "/frame":
            try:
                w, h = int(query["width"]), int(query["height"])
                rgba = np.frombuffer(body, np.uint8).reshape(h, w, 4)
            except (KeyError, ValueError):
                self._send(HTTPStatus.BAD_REQUEST, b"expected width x height x 4 bytes\n",
                           "text/plain")  # fmt: skip
                return
            # gl.readPixels returns the bottom row first.
            self.server.frames.append(PageFrame(np.ascontiguousarray(rgba[::-1]), query))
            del self.server.frames[:-_KEEP_FRAMES]
            self.server.frames_received += 1
            self.server.frame_event.set()
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
            return
        self._send(HTTPStatus.NO_CONTENT, b"", "text/plain")


def _printable(text: str) -> str:
    """``text`` with control characters (terminal escape codes among them) as "?"."""
    return "".join("?" if ord(c) < 32 or 127 <= ord(c) < 160 else c for c in text)


# -- the command ----------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    """The command's parser (also read by ``docs/commands.md``'s generator)."""
    p = command.make_parser(
        "slf-view",
        "Serve the browser viewer (WebGL2) of an estimated surface light field on 127.0.0.1.",
    )
    p.add_argument("session", help="session folder")
    add_flags(p, ViewerConfig)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (0 stopped by Ctrl-C or SIGTERM, 1 error, 2 usage)."""
    args = command.parse(parser(), argv)
    try:
        config = from_args(ViewerConfig, args)
    except SlfError as exc:  # a refused value
        return command.refused("slf-view", exc)

    def on_log(level, message):
        print(f"slf-view: page {level}: {message}", file=sys.stderr, flush=True)

    try:
        session = Session.open(args.session)
        if config.export:
            folder = export_viewer(session, Path(config.export), config.slf)
            print(f"slf-view: wrote {folder} (serve it with any static web server, e.g. "
                  f"python -m http.server -d {folder})")  # fmt: skip
            return 0
        try:
            settings, path, _scene = view_settings(session, config.slf)
        except RenderError as exc:
            if "no such file" not in str(exc):
                raise
            # A run estimated before the container existed: the packed arrays instead.
            header, blob, _scene = session_payload(session, config.slf)
            server = ViewerServer(header, blob, config.port, on_log=on_log)
            what = f"{header['bytes']['sent']} bytes packed from slf.npz"
        else:
            data = path.read_bytes()
            server = ViewerServer(settings, b"", config.port, on_log=on_log,
                                  files={f"/{path.name}": data})  # fmt: skip
            header = {"run": settings["run"], "method": _scene.field.method,
                      "faces": len(_scene.faces[-1])}  # fmt: skip
            what = f"{path.name}, {len(data)} bytes, decoded in the browser"
    except (SlfError, OSError) as exc:
        print(f"slf-view: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"slf-view: {header['run']} ({header['method']}, {header['faces']} faces; {what}) at "
        f"{server.url} (Ctrl-C to stop)",
        flush=True,
    )
    if config.open_browser:
        webbrowser.open(server.url)
    # SIGTERM stops as Ctrl-C does (a background job may have SIGINT ignored).
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    print("slf-view: stopped", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
