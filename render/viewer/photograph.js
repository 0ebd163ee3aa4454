"use strict";
// slf-view: the reader of photograph.slf (docs/photograph.md) in the browser: the file as it is on
// disk, inflated with the browser's own DecompressionStream, decoded into the same
// textures and buffers render/_viewer.py's pack_scene sends, so that the page draws it
// with the same shader. Each step mirrors estimate/_photograph.py (the subdivision,
// the snapped offsets, the lattice predictors) and estimate/_grid.py (grid normals).

const SLF_MAGIC = "SLFPHOTO";
const SLF_VERSION = 1;
const SLF_DTYPES = {
  "|u1": [Uint8Array, 1], "|i1": [Int8Array, 1], "<u2": [Uint16Array, 2],
  "<i2": [Int16Array, 2], "<i4": [Int32Array, 4], "<f2": [Uint16Array, 2],
  "<f4": [Float32Array, 4], "<f8": [Float64Array, 8],
};

async function slfInflate(bytes) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

// Planar bytes (for each element byte, for each column, every row) to a typed array.
function slfUnplanar(raw, dtype, shape, name) {
  const spec = SLF_DTYPES[dtype];
  if (!spec) throw new Error(`photograph.slf: section ${name}: unknown dtype ${dtype}`);
  const [ArrayType, size] = spec;
  const rows = shape.length ? shape[0] : 1;
  const cols = shape.slice(1).reduce((a, b) => a * b, 1);
  if (raw.length !== rows * cols * size) {
    throw new Error(`photograph.slf: section ${name}: expected ${rows * cols * size} bytes ` +
                    `inflated, found ${raw.length}`);
  }
  const out = new Uint8Array(rows * cols * size);
  for (let b = 0; b < size; b++) {
    for (let c = 0; c < cols; c++) {
      const from = (b * cols + c) * rows;
      for (let r = 0; r < rows; r++) out[(r * cols + c) * size + b] = raw[from + r];
    }
  }
  return new ArrayType(out.buffer);
}

async function slfParse(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = String.fromCharCode(...bytes.subarray(0, 8));
  if (magic !== SLF_MAGIC) throw new Error(`photograph.slf: expected a 3D photograph, found ${magic}`);
  const view = new DataView(buffer);
  const version = view.getUint32(8, true);
  if (version !== SLF_VERSION) {
    throw new Error(`photograph.slf: version: expected ${SLF_VERSION}, found ${version}`);
  }
  const size = view.getUint32(12, true);
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(16, 16 + size)));
  const start = 16 + size;
  const arrays = {};
  for (const s of header.sections) {
    const blob = bytes.subarray(start + s.offset, start + s.offset + s.bytes);
    if (blob.length !== s.bytes) {
      throw new Error(`photograph.slf: section ${s.name}: expected ${s.bytes} bytes, found ` +
                      `${blob.length} (the file is truncated)`);
    }
    arrays[s.name] = slfUnplanar(await slfInflate(blob), s.dtype, s.shape, s.name);
  }
  return { header, arrays, shapes: Object.fromEntries(header.sections.map((s) => [s.name, s.shape])) };
}

// -- geometry ------------------------------------------------------------------------

// Unit area-weighted vertex normals of (v, f); a vertex on no face keeps 0.
function slfVertexNormals(v, f, numVertices) {
  const out = new Float64Array(numVertices * 3);
  for (let i = 0; i < f.length; i += 3) {
    const a = 3 * f[i], b = 3 * f[i + 1], c = 3 * f[i + 2];
    const ux = v[b] - v[a], uy = v[b + 1] - v[a + 1], uz = v[b + 2] - v[a + 2];
    const wx = v[c] - v[a], wy = v[c + 1] - v[a + 1], wz = v[c + 2] - v[a + 2];
    const nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
    for (const k of [a, b, c]) { out[k] += nx; out[k + 1] += ny; out[k + 2] += nz; }
  }
  for (let i = 0; i < out.length; i += 3) {
    const n = Math.hypot(out[i], out[i + 1], out[i + 2]);
    if (n > 0) { out[i] /= n; out[i + 1] /= n; out[i + 2] /= n; }
  }
  return out;
}

// The sorted distinct edges (a < b) of faces f, and each side's edge: sides 01 of all
// faces first, then 12, then 20 (rigs._arrays.unique_edges).
function slfUniqueEdges(f, numVertices) {
  const m = f.length / 3;
  const keys = new Float64Array(3 * m);
  for (let k = 0; k < 3; k++) {
    for (let i = 0; i < m; i++) {
      const a = f[3 * i + k], b = f[3 * i + ((k + 1) % 3)];
      keys[k * m + i] = Math.min(a, b) * numVertices + Math.max(a, b);
    }
  }
  const sorted = Float64Array.from(keys).sort();
  let count = 0;
  for (let i = 0; i < sorted.length; i++) if (i === 0 || sorted[i] !== sorted[i - 1]) sorted[count++] = sorted[i];
  const unique = sorted.subarray(0, count);
  const inverse = new Int32Array(3 * m);
  for (let s = 0; s < keys.length; s++) {
    let lo = 0, hi = count - 1;
    while (lo < hi) { const mid = (lo + hi) >> 1; if (unique[mid] < keys[s]) lo = mid + 1; else hi = mid; }
    inverse[s] = lo;
  }
  const edges = new Int32Array(2 * count);
  for (let e = 0; e < count; e++) {
    edges[2 * e] = Math.floor(unique[e] / numVertices);
    edges[2 * e + 1] = unique[e] - edges[2 * e] * numVertices;
  }
  return { edges, inverse };
}

// The 4-to-1 children of faces f (render._scene.subdivision_faces's order).
function slfChildren(f, inverse, firstNew) {
  const m = f.length / 3;
  const out = new Int32Array(12 * m);
  for (let i = 0; i < m; i++) {
    const a = f[3 * i], b = f[3 * i + 1], c = f[3 * i + 2];
    const e01 = firstNew + inverse[i], e12 = firstNew + inverse[m + i], e20 = firstNew + inverse[2 * m + i];
    out.set([a, e01, e20], 3 * i);
    out.set([e01, b, e12], 3 * (m + i));
    out.set([e20, e12, c], 3 * (2 * m + i));
    out.set([e01, e12, e20], 3 * (3 * m + i));
  }
  return out;
}

// Every level's vertices (float64, xyz) and faces from the base mesh and the offsets.
function slfDecodeLevels(header, arrays) {
  const step = header.step_m;
  let v = Float64Array.from(arrays.base_vertices);
  let f = Int32Array.from(arrays.base_faces);
  const faces = [f];
  for (let level = 1; level <= header.levels; level++) {
    const q = arrays[`offsets_${level}`];
    const n0 = v.length / 3;
    const { edges, inverse } = slfUniqueEdges(f, n0);
    const e = edges.length / 2;
    if (q.length !== 3 * e) {
      throw new Error(`photograph.slf: offsets_${level}: expected ${e} new vertices, found ${q.length / 3}`);
    }
    const normals = slfVertexNormals(v, f, n0);
    const next = new Float64Array(3 * (n0 + e));
    next.set(v);
    for (let k = 0; k < e; k++) {
      const a = 3 * edges[2 * k], b = 3 * edges[2 * k + 1];
      let nx = normals[a] + normals[b], ny = normals[a + 1] + normals[b + 1], nz = normals[a + 2] + normals[b + 2];
      let len = Math.max(Math.hypot(nx, ny, nz), 1e-300);
      nx /= len; ny /= len; nz /= len;
      let tx = v[b] - v[a], ty = v[b + 1] - v[a + 1], tz = v[b + 2] - v[a + 2];
      const along = tx * nx + ty * ny + tz * nz;
      tx -= along * nx; ty -= along * ny; tz -= along * nz;
      len = Math.max(Math.hypot(tx, ty, tz), 1e-300);
      tx /= len; ty /= len; tz /= len;
      const ux = ny * tz - nz * ty, uy = nz * tx - nx * tz, uz = nx * ty - ny * tx;
      const q0 = q[3 * k] * step, q1 = q[3 * k + 1] * step, q2 = q[3 * k + 2] * step;
      const o = 3 * (n0 + k);
      next[o] = (v[a] + v[b]) / 2 + q0 * nx + q1 * tx + q2 * ux;
      next[o + 1] = (v[a + 1] + v[b + 1]) / 2 + q0 * ny + q1 * ty + q2 * uy;
      next[o + 2] = (v[a + 2] + v[b + 2]) / 2 + q0 * nz + q1 * tz + q2 * uz;
    }
    f = slfChildren(f, inverse, n0);
    faces.push(f);
    v = next;
  }
  return { vertices: v, faces };
}

// Base-face barycentrics of every finest face's corners, (m_r * 9) (child_corner_bary).
function slfCornerBary(m0, levels) {
  let corners = new Float64Array(m0 * 9);
  for (let i = 0; i < m0; i++) { corners[9 * i] = 1; corners[9 * i + 4] = 1; corners[9 * i + 8] = 1; }
  for (let l = 0; l < levels; l++) {
    const m = corners.length / 9;
    const out = new Float64Array(corners.length * 4);
    for (let i = 0; i < m; i++) {
      const p = (k, j) => corners[9 * i + 3 * k + j];
      const mid = (k1, k2) => [0, 1, 2].map((j) => (p(k1, j) + p(k2, j)) / 2);
      const A = [0, 1, 2].map((j) => p(0, j)), B = [0, 1, 2].map((j) => p(1, j)), C = [0, 1, 2].map((j) => p(2, j));
      const e01 = mid(0, 1), e12 = mid(1, 2), e20 = mid(2, 0);
      out.set([...A, ...e01, ...e20], 9 * i);
      out.set([...e01, ...B, ...e12], 9 * (m + i));
      out.set([...e20, ...e12, ...C], 9 * (2 * m + i));
      out.set([...e01, ...e12, ...e20], 9 * (3 * m + i));
    }
    corners = out;
  }
  return corners;
}

// Grid points' normals: each lattice point located in its finest face (locate_finest),
// the finest level's vertex normals interpolated there.
function slfGridNormals(resolution, offsets, vertices, faces) {
  const finest = faces[faces.length - 1];
  const vn = slfVertexNormals(vertices, finest, vertices.length / 3);
  const m0 = resolution.length;
  const levels = faces.length - 1;
  const out = new Float32Array(offsets[m0] * 3);
  for (let face0 = 0; face0 < m0; face0++) {
    const n = resolution[face0];
    let point = offsets[face0];
    for (let j = 0; j <= n; j++) {
      for (let i = 0; i <= n - j; i++, point++) {
        let l0 = (n - i - j) / n, l1 = i / n, l2 = j / n;
        let face = face0, m = m0;
        for (let l = 0; l < levels; l++) {
          let child = 3;
          if (l2 >= 0.5) child = 2;
          if (l1 >= 0.5) child = 1;
          if (l0 >= 0.5) child = 0;
          if (child === 3) { [l0, l1, l2] = [1 - 2 * l2, 1 - 2 * l0, 1 - 2 * l1]; }
          else {
            l0 *= 2; l1 *= 2; l2 *= 2;
            if (child === 0) l0 -= 1; else if (child === 1) l1 -= 1; else l2 -= 1;
          }
          face += child * m;
          m *= 4;
        }
        const a = 3 * finest[3 * face], b = 3 * finest[3 * face + 1], c = 3 * finest[3 * face + 2];
        const x = l0 * vn[a] + l1 * vn[b] + l2 * vn[c];
        const y = l0 * vn[a + 1] + l1 * vn[b + 1] + l2 * vn[c + 1];
        const z = l0 * vn[a + 2] + l1 * vn[b + 2] + l2 * vn[c + 2];
        const len = Math.max(Math.hypot(x, y, z), 1e-300);
        out[3 * point] = x / len; out[3 * point + 1] = y / len; out[3 * point + 2] = z / len;
      }
    }
  }
  return out;
}

// -- colour --------------------------------------------------------------------------

// Undo the lattice predictor (estimate._photograph._lattice_code) in storage order.
function slfLatticeDecode(residual, channels, resolution, offsets, valid, decorrelate) {
  const x = new Uint8Array(residual.length);
  const r = new Int32Array(channels);
  for (let face = 0; face < resolution.length; face++) {
    const n = resolution[face];
    const base = offsets[face];
    for (let j = 0; j <= n; j++) {
      const start = j * (n + 1) - (j * (j - 1)) / 2;
      for (let i = 0; i <= n - j; i++) {
        const p = base + start + i;
        const left = i > 0 ? p - 1 : -1;
        const below = j > 0 ? base + start - (n + 2 - j) + i : -1;
        const aOk = left >= 0 && valid[left], bOk = below >= 0 && valid[below];
        for (let c = 0; c < channels; c++) r[c] = residual[p * channels + c];
        if (decorrelate) { const g = r[0]; r[0] = r[1] + g; r[1] = g; r[2] = r[2] + g; }
        for (let c = 0; c < channels; c++) {
          const a = aOk ? x[left * channels + c] : 0, b = bOk ? x[below * channels + c] : 0;
          const predicted = aOk && bOk ? Math.floor((a + b) / 2) : a + b;
          x[p * channels + c] = (((r[c] + predicted) % 256) + 256) % 256;
        }
      }
    }
  }
  return x;
}

// -- the viewer's arrays ---------------------------------------------------------------

function slfPacker(textureWidth) {
  const parts = [];
  let size = 0;
  const textures = {}, buffers = {};
  function append(typed) {
    size += (8 - (size % 8)) % 8;
    const offset = size;
    parts.push([offset, new Uint8Array(typed.buffer, typed.byteOffset, typed.byteLength)]);
    size += typed.byteLength;
    return offset;
  }
  return {
    textures, buffers,
    texture(name, values, format, channels, ArrayType, width) {
      const count = values.length / channels;
      const w = width || Math.min(Math.max(count, 1), textureWidth);
      const h = Math.max(Math.ceil(count / w), 1);
      const texels = new ArrayType(w * h * channels);
      texels.set(values);
      const offset = append(texels);
      textures[name] = { format, count, width: w, height: h, offset, nbytes: texels.byteLength };
    },
    buffer(name, values, type, components) {
      const offset = append(values);
      buffers[name] = { type, count: values.length / components, components, offset, nbytes: values.byteLength };
    },
    blob() {
      const out = new Uint8Array(size);
      for (const [offset, bytes] of parts) out.set(bytes, offset);
      return out.buffer;
    },
  };
}

// photograph.slf's bytes and the view's settings (slf.json: camera, lattice table,
// occluder...) to (header, blob) as render/_viewer.py's pack_scene gives them.
async function decodePhotograph(buffer, view) {
  const { header, arrays, shapes } = await slfParse(buffer);
  const required = ["base_vertices", "base_faces", "face_resolution", "medians_srgb", "diffuse"];
  for (const name of required) if (!arrays[name]) throw new Error(`photograph.slf: no section ${name}`);
  const { vertices, faces } = slfDecodeLevels(header, arrays);
  const resolution = Int32Array.from(arrays.face_resolution);
  const m0 = resolution.length;
  const offsets = new Int32Array(m0 + 1);
  for (let f = 0; f < m0; f++) offsets[f + 1] = offsets[f] + ((resolution[f] + 1) * (resolution[f] + 2)) / 2;
  const n = header.num_points;
  if (offsets[m0] !== n) throw new Error(`photograph.slf: the grid has ${offsets[m0]} points, the field ${n}`);
  const diffuse = new Uint8Array(n), active = new Uint8Array(n), row = new Int32Array(n);
  let numActive = 0;
  for (let p = 0; p < n; p++) {
    diffuse[p] = (arrays.diffuse[p >> 3] >> (7 - (p & 7))) & 1;
    active[p] = 1 - diffuse[p];
    row[p] = active[p] ? numActive++ : -1;
  }
  const everywhere = new Uint8Array(n).fill(1);
  const medians = slfLatticeDecode(arrays.medians_srgb, 3, resolution, offsets, everywhere, true);
  const method = header.method;
  const colour = (name) => arrays[`color_${name}`];
  let coefficients = null;
  if (colour("coefficients")) {
    const q = shapes.color_coefficients[1];
    const full = new Uint8Array(n * (q - 1));
    const stored = colour("coefficients");
    for (let p = 0; p < n; p++) if (active[p]) for (let c = 0; c < q - 1; c++) full[p * (q - 1) + c] = stored[row[p] * q + c];
    const decoded = slfLatticeDecode(full, q - 1, resolution, offsets, active, false);
    coefficients = new Uint8Array(numActive * q);
    for (let p = 0; p < n; p++) {
      if (!active[p]) continue;
      let sum = 0;
      for (let c = 0; c < q - 1; c++) { coefficients[row[p] * q + c] = decoded[p * (q - 1) + c]; sum += decoded[p * (q - 1) + c]; }
      const predicted = (((255 - sum) % 256) + 256) % 256;
      coefficients[row[p] * q + q - 1] = (stored[row[p] * q + q - 1] + predicted) % 256;
    }
  }
  let prototypes, tables, q, subspace = null, mode;
  const nv = view.lumisphere_vertices;
  if (method === "fair") { prototypes = colour("values"); tables = numActive; q = 1; mode = "row"; }
  else if (method === "fq") { prototypes = colour("codewords"); tables = shapes.color_codewords[0]; q = 1; subspace = colour("indices"); mode = "texture"; }
  else if (method === "pfa") { prototypes = colour("prototypes"); tables = 1; q = shapes.color_prototypes[0]; mode = "zero"; }
  else { prototypes = colour("prototypes"); tables = shapes.color_prototypes[0]; q = shapes.color_prototypes[1]; subspace = colour("assignments"); mode = "texture"; }
  if (prototypes.length !== tables * q * nv * 3) {
    throw new Error(`photograph.slf: ${method} prototypes: expected ${nv} lumisphere vertices ` +
                    `(subdivision ${header.subdivision})`);
  }
  const normals = slfGridNormals(resolution, offsets, vertices, faces);
  const p = slfPacker(view.texture_width);
  p.texture("row", row, "R32I", 1, Int32Array);
  p.texture("normal", normals, "RGB32F", 3, Float32Array);
  p.texture("median", medians, "RGB8UI", 3, Uint8Array);
  p.texture("srgb_decode", Float32Array.from(view.srgb_decode), "R32F", 1, Float32Array);
  p.texture("prototype", prototypes, "RGB16F", 3, Uint16Array);
  p.texture("subspace", subspace || new Uint16Array(0), "R16UI", 1, Uint16Array);
  p.texture("coefficient", coefficients || new Uint8Array(0), "R8UI", 1, Uint8Array);
  const faceGrid = new Int32Array(2 * m0);
  for (let f = 0; f < m0; f++) { faceGrid[2 * f] = resolution[f]; faceGrid[2 * f + 1] = offsets[f]; }
  p.texture("face_grid", faceGrid, "RG32I", 2, Int32Array);
  const lattice = Int32Array.from(view.lattice.flat(2));
  p.texture("lattice", lattice, "RG32I", 2, Int32Array, view.lattice[0].length);
  const finest = faces[faces.length - 1];
  const corners = finest.length;
  const position = new Float32Array(3 * corners), bary = new Float32Array(2 * corners), baseFace = new Int32Array(corners);
  const cornerBary = slfCornerBary(m0, header.levels);
  for (let c = 0; c < corners; c++) {
    const vtx = finest[c];
    position.set([vertices[3 * vtx], vertices[3 * vtx + 1], vertices[3 * vtx + 2]], 3 * c);
    bary[2 * c] = cornerBary[3 * c + 1];
    bary[2 * c + 1] = cornerBary[3 * c + 2];
    baseFace[c] = Math.floor(c / 3) % m0;
  }
  p.buffer("position", position, "f32", 3);
  p.buffer("bary", bary, "f32", 2);
  p.buffer("base_face", baseFace, "i32", 1);
  p.buffer("occluder", Float32Array.from(view.occluder.flat()), "f32", 3);
  const environment = colour("environment_rotation");
  const packed = {
    ...view, schema: 1, method, subdivision: header.subdivision, n: 2 ** header.subdivision,
    v: nv, q, tables, num_points: n, num_active: numActive, subspace_mode: mode,
    has_coefficients: coefficients !== null,
    environment: environment ? [[...environment.slice(0, 3)], [...environment.slice(3, 6)], [...environment.slice(6, 9)]]
      : [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
    faces: corners / 3, base_faces: m0, levels: header.levels,
    textures: p.textures, buffers: p.buffers,
    bytes: { file: buffer.byteLength },
  };
  const blob = p.blob();
  packed.bytes.sent = blob.byteLength;
  return { header: packed, blob };
}

if (typeof module !== "undefined") module.exports = { decodePhotograph, slfParse };
