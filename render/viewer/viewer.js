// slf-view: a surface light field (Wood et al. 2000) drawn with WebGL2.
//
// The server (render/_viewer.py) sends the stored field as textures and the finest mesh
// as unshared corners; the fragment shader evaluates the field per pixel with the same
// arithmetic as pass 2 of the software renderer (render/_shade.py): the three grid
// points around the pixel's base-face parameter point, the view direction reflected
// about each grid point's normal, the octahedron cell of the reflected direction, and
// median + mixture of prototypes, clipped at 0, blended linearly, encoded to sRGB.
//
// The camera is an OpenCV pinhole (x right, y down, z forward; pixel centres at
// integers) with the session's fx, fy, cx, cy, placed on a sphere around the object as
// render._views.view_pose does, so that a view given as ?view=AZ,EL,DIST is the one
// slf-render --view AZ,EL,DIST draws (without lens distortion).
//
// Query: view=AZ,EL[,DIST] (degrees, degrees, metres); size=WxH (the camera resized as
// render._views.resized); readback=1 (draw, time `frames` frames, POST the canvas to
// /frame: for tests).
"use strict";

// -- errors go to the page and to the server, first of all --------------------------

const errorsBox = document.getElementById("errors");

function report(level, message) {
  if (level === "error") errorsBox.textContent += message + "\n";
  // keepalive: a report sent just before the page goes away still arrives.
  fetch("log", {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ level, message: String(message) }),
    keepalive: true,
  }).catch(() => {});
}

window.addEventListener("error", (e) =>
  report("error", `${e.message} (${e.filename}:${e.lineno}:${e.colno})`));
window.addEventListener("unhandledrejection", (e) =>
  report("error", `unhandled rejection: ${(e.reason && e.reason.stack) || e.reason}`));
const consoleError = console.error.bind(console);
console.error = (...args) => {
  consoleError(...args);
  report("error", args.map(String).join(" "));
};

// -- shaders ------------------------------------------------------------------------

const TEXTURE_UNITS = [
  ["u_face_grid", "face_grid"], ["u_row", "row"], ["u_normal", "normal"],
  ["u_median", "median"], ["u_srgb_decode", "srgb_decode"], ["u_subspace", "subspace"],
  ["u_coefficient", "coefficient"], ["u_prototype", "prototype"], ["u_lattice", "lattice"],
];

const FIELD_VS = `#version 300 es
in vec3 a_position;
in vec2 a_bary;      // b1, b2 of the corner in its base face
in int a_base_face;
uniform mat4 u_clip_from_world;
out vec3 v_world;
out vec2 v_bary;
flat out int v_base_face;
void main() {
  // Perspective-correct interpolation gives, at each pixel centre, the barycentrics of
  // the ray's hit in the finest face: what pass 1's ray-triangle test computes.
  v_world = a_position;
  v_bary = a_bary;
  v_base_face = a_base_face;
  gl_Position = u_clip_from_world * vec4(a_position, 1.0);
}`;

const fieldFS = (textureWidth) => `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp isampler2D;
precision highp usampler2D;

in vec3 v_world;
in vec2 v_bary;
flat in int v_base_face;
out vec4 o_color;

uniform vec3 u_eye;
uniform mat3 u_env_t;   // R^T of the environment rotation: look up R^T w~
uniform int u_q;        // prototypes per subspace
uniform int u_v;        // lumisphere vertices
uniform int u_n;        // 2^s
uniform int u_subspace_mode;  // 0: one table (PFA), 1: stored index (FQ, hybrid), 2: the row (fair)
uniform bool u_has_coefficients;

uniform highp isampler2D u_face_grid;   // per base face: resolution, first grid point
uniform highp isampler2D u_row;         // per grid point: active row, -1 median only
uniform sampler2D u_normal;             // per grid point
uniform highp usampler2D u_median;      // per grid point, 8-bit sRGB
uniform sampler2D u_srgb_decode;        // 256 linear values
uniform highp usampler2D u_subspace;    // per active row
uniform highp usampler2D u_coefficient; // per active row, q of them, uint8
uniform sampler2D u_prototype;          // float16 RGB, element (s q + j) V + v
uniform highp isampler2D u_lattice;     // texel (Y + N, X + N): vertex ids, z >= 0 / z <= 0

const int TW = ${textureWidth};
ivec2 at(int i) { return ivec2(i % TW, i / TW); }

// sin(pi/2 x) on [-1, 1], the polynomial of render._shade._sin_half_pi: the same
// function on both sides, whatever the GPU's sin is.
float sin_half_pi(float x) {
  float x2 = x * x;
  return x * (1.57079629 + x2 * (-0.645963358 + x2 * (0.0796884737 + x2 * (
      -0.00467221857 + x2 * 0.000150816313))));
}

// The triangle of lattice cell (i, j) holding fractional parts (fx, fy), as
// render._shade._cell_triangle: the downward triangle exists for i + j <= n - 2.
void cell_triangle(int i, int j, float fx, float fy, int n,
                   out ivec2 c0, out ivec2 c1, out ivec2 c2, out vec3 w) {
  if (fx + fy > 1.0 && i + j <= n - 2) {
    c0 = ivec2(i + 1, j + 1); c1 = ivec2(i, j + 1); c2 = ivec2(i + 1, j);
    w = vec3(fx + fy - 1.0, 1.0 - fx, 1.0 - fy);
  } else {
    c0 = ivec2(i, j); c1 = ivec2(i + 1, j); c2 = ivec2(i, j + 1);
    w = vec3(1.0 - fx - fy, fx, fy);
  }
}

int lattice_vertex(ivec2 c, int sx, int sy, bool below) {
  ivec2 ids = texelFetch(u_lattice, ivec2(sy * c.y + u_n, sx * c.x + u_n), 0).rg;
  return below ? ids.g : ids.r;
}

vec3 prototype(int table, int vertex) {
  return texelFetch(u_prototype, at(table * u_v + vertex), 0).rgb;
}

// Linear RGB leaving grid point p towards the viewer (SurfaceLightField.evaluate).
vec3 point_colour(int p, vec3 view) {
  uvec3 m = texelFetch(u_median, at(p), 0).rgb;
  vec3 c = vec3(texelFetch(u_srgb_decode, ivec2(int(m.r), 0), 0).r,
                texelFetch(u_srgb_decode, ivec2(int(m.g), 0), 0).r,
                texelFetch(u_srgb_decode, ivec2(int(m.b), 0), 0).r);
  int a = texelFetch(u_row, at(p), 0).r;
  if (a < 0) return max(c, 0.0);
  // Reflect the view direction about the point's normal.
  vec3 nrm = texelFetch(u_normal, at(p), 0).rgb;
  vec3 w = 2.0 * dot(nrm, view) * nrm - view;
  float len = length(w);
  if (len > 0.0) w /= len;
  w = u_env_t * w;
  // h: componentwise sine onto the L1 octahedron, then the cell of its face lattice.
  vec3 s = vec3(sin_half_pi(w.x), sin_half_pi(w.y), sin_half_pi(w.z));
  vec3 pt = s / (abs(s.x) + abs(s.y) + abs(s.z));
  float nl = float(u_n);
  float u = abs(pt.x) * nl;
  float v = abs(pt.y) * nl;
  float over = max(u + v - nl, 0.0);
  u -= 0.5 * over;
  v -= 0.5 * over;
  int li = clamp(int(floor(u)), 0, u_n - 1);
  int lj = clamp(int(floor(v)), 0, u_n - 1);
  if (li + lj > u_n - 1) {
    if (li > 0) li -= 1; else lj -= 1;
  }
  ivec2 c0, c1, c2;
  vec3 o;
  cell_triangle(li, lj, u - float(li), v - float(lj), u_n, c0, c1, c2, o);
  o = clamp(o, 0.0, 1.0);
  o /= o.x + o.y + o.z;
  int sx = pt.x < 0.0 ? -1 : 1;
  int sy = pt.y < 0.0 ? -1 : 1;
  bool below = pt.z < 0.0;
  int v0 = lattice_vertex(c0, sx, sy, below);
  int v1 = lattice_vertex(c1, sx, sy, below);
  int v2 = lattice_vertex(c2, sx, sy, below);
  int sub = 0;
  if (u_subspace_mode == 1) sub = int(texelFetch(u_subspace, at(a), 0).r);
  else if (u_subspace_mode == 2) sub = a;
  // Stored coefficients are b * 255 rounded: renormalised as the field reads them.
  float total = 0.0;
  if (u_has_coefficients) {
    for (int q = 0; q < u_q; ++q) total += float(texelFetch(u_coefficient, at(a * u_q + q), 0).r);
  }
  for (int q = 0; q < u_q; ++q) {
    float b = 1.0;
    if (u_has_coefficients) {
      float raw = float(texelFetch(u_coefficient, at(a * u_q + q), 0).r);
      b = total > 0.0 ? raw / max(total, 1e-12) : 1.0 / float(u_q);
    }
    if (b == 0.0) continue;
    int table = sub * u_q + q;
    c += b * (o.x * prototype(table, v0) + o.y * prototype(table, v1) + o.z * prototype(table, v2));
  }
  return max(c, 0.0);
}

int grid_index(int first, int n, ivec2 g) {
  return first + g.y * (n + 1) - (g.y * (g.y - 1)) / 2 + g.x;
}

// rigs._color.linear_to_srgb; the 8-bit target rounds as estimate._views.to_srgb8.
float encode(float x) {
  x = clamp(x, 0.0, 1.0);
  return x <= 0.0031308 ? 12.92 * x : 1.055 * pow(x, 1.0 / 2.4) - 0.055;
}

void main() {
  // The three grid points around the parameter point (estimate.grid_weights).
  ivec2 grid = texelFetch(u_face_grid, at(v_base_face), 0).rg;
  int n = grid.x;
  float x = max(v_bary.x, 0.0) * float(n);
  float y = max(v_bary.y, 0.0) * float(n);
  int j = clamp(int(floor(y)), 0, n - 1);
  int i = clamp(int(floor(x)), 0, n - 1 - j);
  ivec2 g0, g1, g2;
  vec3 w;
  cell_triangle(i, j, clamp(x - float(i), 0.0, 1.0), clamp(y - float(j), 0.0, 1.0), n,
                g0, g1, g2, w);
  w = max(w, 0.0);
  w /= max(w.x + w.y + w.z, 1e-30);
  vec3 view = normalize(u_eye - v_world);
  vec3 linear = w.x * point_colour(grid_index(grid.y, n, g0), view)
              + w.y * point_colour(grid_index(grid.y, n, g1), view)
              + w.z * point_colour(grid_index(grid.y, n, g2), view);
  o_color = vec4(encode(linear.r), encode(linear.g), encode(linear.b), 1.0);
}`;

// Occluders (the platform) hide the object and are drawn black, as pass 1 marks them
// and the software renderer leaves them (background and occluder are both 0).
const OCCLUDER_VS = `#version 300 es
in vec3 a_position;
uniform mat4 u_clip_from_world;
void main() { gl_Position = u_clip_from_world * vec4(a_position, 1.0); }`;
const OCCLUDER_FS = `#version 300 es
precision mediump float;
out vec4 o_color;
void main() { o_color = vec4(0.0, 0.0, 0.0, 1.0); }`;

function compile(gl, vsSource, fsSource, what) {
  const program = gl.createProgram();
  for (const [type, source] of [[gl.VERTEX_SHADER, vsSource], [gl.FRAGMENT_SHADER, fsSource]]) {
    const shader = gl.createShader(type);
    gl.shaderSource(shader, source);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
      throw new Error(`${what} shader: ${gl.getShaderInfoLog(shader)}`);
    }
    gl.attachShader(program, shader);
  }
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) {
    throw new Error(`${what} program: ${gl.getProgramInfoLog(program)}`);
  }
  return program;
}

// -- data -----------------------------------------------------------------------------

function formats(gl) {
  // name -> internal format, format, type, typed array, channels (render/_viewer.py _FORMATS)
  return {
    RGB32F: [gl.RGB32F, gl.RGB, gl.FLOAT, Float32Array, 3],
    R32F: [gl.R32F, gl.RED, gl.FLOAT, Float32Array, 1],
    RGB16F: [gl.RGB16F, gl.RGB, gl.HALF_FLOAT, Uint16Array, 3],
    RGB8UI: [gl.RGB8UI, gl.RGB_INTEGER, gl.UNSIGNED_BYTE, Uint8Array, 3],
    R8UI: [gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, Uint8Array, 1],
    R16UI: [gl.R16UI, gl.RED_INTEGER, gl.UNSIGNED_SHORT, Uint16Array, 1],
    R32I: [gl.R32I, gl.RED_INTEGER, gl.INT, Int32Array, 1],
    RG32I: [gl.RG32I, gl.RG_INTEGER, gl.INT, Int32Array, 2],
  };
}

function uploadTexture(gl, unit, name, spec, blob) {
  const table = formats(gl)[spec.format];
  if (!table) throw new Error(`slf.json: textures.${name}: unknown format ${spec.format}`);
  const [internal, format, type, ArrayType, channels] = table;
  const limit = gl.getParameter(gl.MAX_TEXTURE_SIZE);
  if (spec.width > limit || spec.height > limit) {
    throw new Error(`textures.${name}: ${spec.width} x ${spec.height} texels, more than this ` +
                    `browser's MAX_TEXTURE_SIZE ${limit}`);
  }
  const data = new ArrayType(blob, spec.offset, spec.width * spec.height * channels);
  const texture = gl.createTexture();
  gl.activeTexture(gl.TEXTURE0 + unit);
  gl.bindTexture(gl.TEXTURE_2D, texture);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);  // rows of RGB8 / RGB16F are not 4-byte multiples
  gl.texImage2D(gl.TEXTURE_2D, 0, internal, spec.width, spec.height, 0, format, type, data);
  // Integer and float32 textures are incomplete (read as 0) with the default mipmap filter.
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  return texture;
}

function attribute(gl, program, name, spec, blob) {
  const location = gl.getAttribLocation(program, name);
  const buffer = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
  const ArrayType = spec.type === "i32" ? Int32Array : Float32Array;
  gl.bufferData(gl.ARRAY_BUFFER, new ArrayType(blob, spec.offset, spec.count * spec.components),
                gl.STATIC_DRAW);
  if (location < 0) return;  // optimised away
  gl.enableVertexAttribArray(location);
  if (spec.type === "i32") gl.vertexAttribIPointer(location, spec.components, gl.INT, 0, 0);
  else gl.vertexAttribPointer(location, spec.components, gl.FLOAT, false, 0, 0);
}

// -- camera ---------------------------------------------------------------------------

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                         a[0] * b[1] - a[1] * b[0]];
const normalize = (a) => scale(a, 1 / Math.hypot(a[0], a[1], a[2]));

// render._views.view_pose and look_at: the camera's axes x, y, z and its eye.
function viewPose(centre, up, azimuthDeg, elevationDeg, distance) {
  up = normalize(up);
  const ref = Math.abs(up[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  const e1 = normalize(sub(ref, scale(up, dot(ref, up))));
  const e2 = cross(up, e1);
  const az = azimuthDeg * Math.PI / 180;
  const el = elevationDeg * Math.PI / 180;
  const direction = add(scale(add(scale(e1, Math.cos(az)), scale(e2, Math.sin(az))),
                              Math.cos(el)), scale(up, Math.sin(el)));
  const eye = add(centre, scale(direction, distance));
  const z = normalize(sub(centre, eye));
  const x = normalize(cross(z, up));
  const y = cross(z, x);
  return { x, y, z, eye };
}

// render._views.resized: the same camera at another size, pixel centres aligned.
function resizedCamera(camera, width, height) {
  const sx = width / camera.width;
  const sy = height / camera.height;
  return { width, height, fx: camera.fx * sx, fy: camera.fy * sy,
           cx: (camera.cx + 0.5) * sx - 0.5, cy: (camera.cy + 0.5) * sy - 0.5 };
}

// Column-major clip_from_world of an OpenCV pinhole. Pixel u (centre at an integer)
// is window x = u + 0.5; image rows go down, window rows up: window y = H - (v + 0.5).
function clipFromWorld(camera, pose, near, far) {
  const { width: w, height: h, fx, fy, cx, cy } = camera;
  const p = [  // row-major projection of camera-frame points (w_clip = z)
    [2 * fx / w, 0, (2 * cx + 1) / w - 1, 0],
    [0, -2 * fy / h, 1 - (2 * cy + 1) / h, 0],
    [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
    [0, 0, 1, 0],
  ];
  const { x, y, z, eye } = pose;
  const v = [  // cam_from_world: rows are the camera axes
    [x[0], x[1], x[2], -dot(x, eye)],
    [y[0], y[1], y[2], -dot(y, eye)],
    [z[0], z[1], z[2], -dot(z, eye)],
    [0, 0, 0, 1],
  ];
  const m = new Float32Array(16);
  for (let r = 0; r < 4; ++r) {
    for (let c = 0; c < 4; ++c) {
      let s = 0;
      for (let k = 0; k < 4; ++k) s += p[r][k] * v[k][c];
      m[c * 4 + r] = s;
    }
  }
  return m;
}

function parseNumbers(text, counts, what) {
  const values = text.split(",").map(Number);
  if (!counts.includes(values.length) || values.some((x) => !Number.isFinite(x))) {
    throw new Error(`?${what}: expected ${what === "view" ? "AZ,EL[,DIST]" : "W,H"}, found ${text}`);
  }
  return values;
}

// -- the viewer -----------------------------------------------------------------------

async function fetchOk(url, how) {
  const response = await fetch(url);
  if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
  return how === "json" ? response.json() : response.arrayBuffer();
}

function formatBytes(n) {
  return n >= 1 << 20 ? `${(n / (1 << 20)).toFixed(2)} MiB` : `${(n / 1024).toFixed(1)} KiB`;
}

async function main() {
  const params = new URLSearchParams(location.search);
  let header = await fetchOk("slf.json", "json");
  if (header.schema !== 1) throw new Error(`slf.json: schema: expected 1, found ${header.schema}`);
  let blob;
  if (header.photograph) {
    // The 3D photograph as it is on disk, decoded here (photograph.js).
    ({ header, blob } = await decodePhotograph(await fetchOk(header.photograph, "binary"), header));
  } else {
    blob = await fetchOk("slf.bin", "binary");
    if (blob.byteLength !== header.bytes.sent) {
      throw new Error(`slf.bin: expected ${header.bytes.sent} bytes, found ${blob.byteLength}`);
    }
  }
  let camera = header.camera;
  if (params.has("size")) {
    const [w, h] = parseNumbers(params.get("size").replace("x", ","), [2], "size");
    camera = resizedCamera(camera, Math.round(w), Math.round(h));
  }
  const home = { az: 0, el: header.elevation_deg, dist: header.distance };
  if (params.has("view")) {
    const v = parseNumbers(params.get("view"), [2, 3], "view");
    Object.assign(home, { az: v[0], el: v[1], dist: v.length > 2 ? v[2] : header.distance });
  }
  const view = { ...home };

  const canvas = document.getElementById("canvas");
  canvas.width = camera.width;
  canvas.height = camera.height;
  // No multisampling: pass 1 samples each pixel centre once.
  const gl = canvas.getContext("webgl2", { antialias: false, alpha: false, depth: true });
  if (!gl) throw new Error("this browser has no WebGL2");

  const field = compile(gl, FIELD_VS, fieldFS(header.texture_width), "field");
  const occluder = compile(gl, OCCLUDER_VS, OCCLUDER_FS, "occluder");
  gl.useProgram(field);
  TEXTURE_UNITS.forEach(([uniform, name], unit) => {
    if (!header.textures[name]) throw new Error(`slf.json: no texture ${name}`);
    uploadTexture(gl, unit, name, header.textures[name], blob);
    gl.uniform1i(gl.getUniformLocation(field, uniform), unit);
  });
  const mode = { zero: 0, texture: 1, row: 2 }[header.subspace_mode];
  gl.uniform1i(gl.getUniformLocation(field, "u_subspace_mode"), mode);
  gl.uniform1i(gl.getUniformLocation(field, "u_has_coefficients"), header.has_coefficients ? 1 : 0);
  gl.uniform1i(gl.getUniformLocation(field, "u_q"), header.q);
  gl.uniform1i(gl.getUniformLocation(field, "u_v"), header.v);
  gl.uniform1i(gl.getUniformLocation(field, "u_n"), header.n);
  // Row-major R read column-major is R^T.
  gl.uniformMatrix3fv(gl.getUniformLocation(field, "u_env_t"), false, header.environment.flat());

  const fieldVao = gl.createVertexArray();
  gl.bindVertexArray(fieldVao);
  attribute(gl, field, "a_position", header.buffers.position, blob);
  attribute(gl, field, "a_bary", header.buffers.bary, blob);
  attribute(gl, field, "a_base_face", header.buffers.base_face, blob);
  const occluderVao = gl.createVertexArray();
  gl.bindVertexArray(occluderVao);
  attribute(gl, occluder, "a_position", header.buffers.occluder, blob);
  gl.bindVertexArray(null);
  const corners = header.buffers.position.count;
  const occluderCorners = header.buffers.occluder.count;

  const fieldClip = gl.getUniformLocation(field, "u_clip_from_world");
  const fieldEye = gl.getUniformLocation(field, "u_eye");
  const occluderClip = gl.getUniformLocation(occluder, "u_clip_from_world");
  gl.enable(gl.DEPTH_TEST);
  gl.depthFunc(gl.LESS);
  gl.viewport(0, 0, camera.width, camera.height);
  gl.clearColor(0, 0, 0, 1);
  gl.pixelStorei(gl.PACK_ALIGNMENT, 1);

  const one = new Uint8Array(4);
  function draw() {
    const pose = viewPose(header.centre, header.up, view.az, view.el, view.dist);
    // Near close enough for a platform in front of the object; far past all of it.
    const near = Math.max(0.02 * view.dist, view.dist - 4 * header.radius);
    const clip = clipFromWorld(camera, pose, near, view.dist + 20 * header.radius);
    const t0 = performance.now();
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.useProgram(field);
    gl.enable(gl.CULL_FACE);  // pass 1 culls back faces (the object is closed)
    gl.uniformMatrix4fv(fieldClip, false, clip);
    gl.uniform3fv(fieldEye, pose.eye);
    gl.bindVertexArray(fieldVao);
    gl.drawArrays(gl.TRIANGLES, 0, corners);
    if (occluderCorners) {
      gl.useProgram(occluder);
      gl.disable(gl.CULL_FACE);  // occluders are never culled
      gl.uniformMatrix4fv(occluderClip, false, clip);
      gl.bindVertexArray(occluderVao);
      gl.drawArrays(gl.TRIANGLES, 0, occluderCorners);
    }
    gl.bindVertexArray(null);
    // Reading a pixel waits for the frame (finish() does not, in Chromium): the time is
    // the frame's, not its submission's. Chromium notes the stall once, as a
    // performance message on the console.
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, one);
    const ms = performance.now() - t0;
    const error = gl.getError();
    if (error !== gl.NO_ERROR) throw new Error(`WebGL error 0x${error.toString(16)} while drawing`);
    return ms;
  }

  const times = [];
  const median = (xs) => [...xs].sort((a, b) => a - b)[Math.floor(xs.length / 2)];
  const status = document.getElementById("status");
  function showStatus() {
    status.textContent =
      `${header.run} | ${header.method} | ` +
      (header.bytes.file ? `${formatBytes(header.bytes.file)} file, decoded here | `
        : `colour ${formatBytes(header.bytes.color)} stored, ${formatBytes(header.bytes.sent)} sent | `) +
      `${header.faces} faces | ` +
      `${camera.width}x${camera.height} | frame ${median(times).toFixed(1)} ms | ` +
      `az ${view.az.toFixed(1)} el ${view.el.toFixed(1)} dist ${view.dist.toFixed(3)}`;
  }

  if (params.get("readback") === "1") {
    draw();  // the first frame compiles and uploads: not timed
    const count = Math.max(1, Number(params.get("frames") || 10));
    for (let k = 0; k < count; ++k) times.push(draw());
    draw();
    const pixels = new Uint8Array(camera.width * camera.height * 4);
    gl.readPixels(0, 0, camera.width, camera.height, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
    showStatus();
    const query = new URLSearchParams({
      width: camera.width, height: camera.height, frame_ms: median(times).toFixed(3),
      view: `${view.az},${view.el},${view.dist}`, status: status.textContent,
    });
    const response = await fetch(`frame?${query}`, { method: "POST", body: pixels });
    if (!response.ok) throw new Error(`frame: HTTP ${response.status}`);
    document.title = "slf-view: frame sent";
    return;
  }

  let pending = false;
  function redraw() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
      pending = false;
      try {
        times.push(draw());
        if (times.length > 30) times.shift();
        showStatus();
      } catch (e) {
        report("error", e.stack || String(e));
      }
    });
  }
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    // Dragging right turns the object right (the camera goes left); up looks from above.
    view.az -= 0.4 * (e.clientX - drag.x);
    view.el = Math.min(89, Math.max(-89, view.el + 0.4 * (e.clientY - drag.y)));
    drag = { x: e.clientX, y: e.clientY };
    redraw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.dist = Math.min(50 * header.radius,
                         Math.max(1.2 * header.radius, view.dist * Math.exp(0.001 * e.deltaY)));
    redraw();
  }, { passive: false });
  canvas.addEventListener("dblclick", () => { Object.assign(view, home); redraw(); });
  redraw();
}

main().catch((e) => report("error", (e && e.stack) || String(e)));
