// Reading point clouds in the browser: what a file is (sniff), PLY (binary or ASCII, as
// Pirqa writes it: double xyz, uchar rgb, a `synthesised` flag) and XYZ text. Coordinates are
// made relative to an origin in float64 before they become float32, so that UTM-sized
// numbers keep millimetres.

const TYPES = { char: 1, uchar: 1, int8: 1, uint8: 1, short: 2, ushort: 2, int16: 2, uint16: 2,
                int: 4, uint: 4, int32: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8 };

export class CloudError extends Error {}

// Return "ply", "las", "xyz" or throw a CloudError saying why the file is not a cloud.
export async function sniff(file) {
  const name = file.name.toLowerCase();
  const head = new Uint8Array(await file.slice(0, 512).arrayBuffer());
  const text = new TextDecoder("latin1").decode(head);
  if (text.startsWith("ply\n") || text.startsWith("ply\r\n")) return "ply";
  if (text.startsWith("LASF")) return "las";
  if (/\.(xyz|txt|xyzrgb)$/.test(name)) {
    const line = text.split(/\r?\n/).find((l) => l.trim() && !l.startsWith("#")) || "";
    const numbers = line.trim().split(/[\s,;]+/).map(Number);
    if (numbers.length >= 3 && numbers.every(Number.isFinite)) return "xyz";
  }
  throw new CloudError(
    `${file.name} is not a point cloud: Pirqa reads PLY, LAS/LAZ and XYZ text files ` +
    `(a PLY starts with "ply", a LAS/LAZ with "LASF", an XYZ line holds three numbers).`);
}

function parseHeader(bytes) {
  const text = new TextDecoder("latin1").decode(bytes.subarray(0, Math.min(bytes.length, 65536)));
  const end = text.indexOf("end_header");
  if (end < 0) throw new CloudError("the PLY header has no end_header line");
  const nl = text.indexOf("\n", end);
  const header = { format: null, count: 0, props: [], bodyStart: nl + 1, comments: [] };
  let inVertex = false;
  for (const line of text.slice(0, end).split(/\r?\n/)) {
    const w = line.trim().split(/\s+/);
    if (w[0] === "format") header.format = w[1];
    else if (w[0] === "comment") header.comments.push(line.slice(8));
    else if (w[0] === "element") {
      inVertex = w[1] === "vertex";
      if (inVertex) header.count = Number(w[2]);
    } else if (w[0] === "property" && inVertex) {
      if (w[1] === "list") throw new CloudError("PLY vertex lists are not supported");
      header.props.push({ type: w[1], name: w[2], size: TYPES[w[1]] });
    }
  }
  return header;
}

function reader(view, type) {
  switch (type) {
    case "char": case "int8": return (o) => view.getInt8(o);
    case "uchar": case "uint8": return (o) => view.getUint8(o);
    case "short": case "int16": return (o) => view.getInt16(o, true);
    case "ushort": case "uint16": return (o) => view.getUint16(o, true);
    case "int": case "int32": return (o) => view.getInt32(o, true);
    case "uint": case "uint32": return (o) => view.getUint32(o, true);
    case "float": case "float32": return (o) => view.getFloat32(o, true);
    default: return (o) => view.getFloat64(o, true);
  }
}

function output(count, hasColor) {
  return { count, positions: new Float32Array(count * 3),
           colors: hasColor ? new Uint8Array(count * 3) : null,
           synthesised: new Uint8Array(count), origin: [0, 0, 0],
           min: [Infinity, Infinity, Infinity], max: [-Infinity, -Infinity, -Infinity] };
}

function place(out, i, x, y, z) {
  if (i === 0) out.origin = [x, y, z];
  const o = out.origin, p = out.positions, lo = out.min, hi = out.max, j = i * 3;
  p[j] = x - o[0]; p[j + 1] = y - o[1]; p[j + 2] = z - o[2];
  if (x < lo[0]) lo[0] = x; if (x > hi[0]) hi[0] = x;
  if (y < lo[1]) lo[1] = y; if (y > hi[1]) hi[1] = y;
  if (z < lo[2]) lo[2] = z; if (z > hi[2]) hi[2] = z;
}

// Parse a PLY file's ArrayBuffer into float32 positions (relative to `origin`), colours and
// the synthesised flag (0 observed, 1 restored).
export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const h = parseHeader(bytes);
  const names = h.props.map((p) => p.name);
  for (const axis of ["x", "y", "z"]) {
    if (!names.includes(axis)) throw new CloudError(`the PLY has no ${axis} property`);
  }
  const hasColor = ["red", "green", "blue"].every((n) => names.includes(n));
  const out = output(h.count, hasColor);
  if (h.format === "ascii") {
    const lines = new TextDecoder().decode(bytes.subarray(h.bodyStart)).split(/\r?\n/);
    const at = Object.fromEntries(names.map((n, i) => [n, i]));
    for (let i = 0; i < h.count; i++) {
      const w = lines[i].trim().split(/\s+/).map(Number);
      place(out, i, w[at.x], w[at.y], w[at.z]);
      if (hasColor) out.colors.set([w[at.red], w[at.green], w[at.blue]], i * 3);
      if ("synthesised" in at) out.synthesised[i] = w[at.synthesised] ? 1 : 0;
    }
    return out;
  }
  if (h.format !== "binary_little_endian") {
    throw new CloudError(`PLY format ${h.format} is not supported here (binary_little_endian and ascii are)`);
  }
  const view = new DataView(buffer);
  let stride = 0;
  const offset = {};
  const read = {};
  for (const p of h.props) {
    offset[p.name] = stride;
    read[p.name] = reader(view, p.type);
    stride += p.size;
  }
  if (h.bodyStart + stride * h.count > buffer.byteLength) {
    throw new CloudError("the PLY file is shorter than its header says (truncated?)");
  }
  const scale = hasColor && h.props.find((p) => p.name === "red").size > 1 ? 1 / 257 : 1;
  for (let i = 0; i < h.count; i++) {
    const base = h.bodyStart + i * stride;
    place(out, i, read.x(base + offset.x), read.y(base + offset.y), read.z(base + offset.z));
    if (hasColor) {
      out.colors[i * 3] = read.red(base + offset.red) * scale;
      out.colors[i * 3 + 1] = read.green(base + offset.green) * scale;
      out.colors[i * 3 + 2] = read.blue(base + offset.blue) * scale;
    }
    if (read.synthesised) out.synthesised[i] = read.synthesised(base + offset.synthesised) ? 1 : 0;
  }
  return out;
}

export function parseXyz(text) {
  const rows = text.split(/\r?\n/).filter((l) => l.trim() && !l.startsWith("#"));
  const first = rows[0]?.trim().split(/[\s,;]+/) || [];
  const out = output(rows.length, first.length >= 6);
  rows.forEach((line, i) => {
    const w = line.trim().split(/[\s,;]+/).map(Number);
    place(out, i, w[0], w[1], w[2]);
    if (out.colors) {
      const s = Math.max(w[3], w[4], w[5]) <= 1 ? 255 : 1;
      out.colors.set([w[3] * s, w[4] * s, w[5] * s], i * 3);
    }
  });
  return out;
}

// A top-down raster of a cloud (highest point per cell, coloured as captured or by height),
// with the world bounds it covers: the view a footprint is drawn on.
export function topDown(cloud, { size = 640 } = {}) {
  const [x0, y0] = cloud.min;
  const [x1, y1] = cloud.max;
  const span = Math.max(x1 - x0, y1 - y0) || 1;
  const w = Math.max(1, Math.round(size * (x1 - x0) / span));
  const h = Math.max(1, Math.round(size * (y1 - y0) / span));
  const top = new Float32Array(w * h).fill(-Infinity);
  const rgba = new Uint8ClampedArray(w * h * 4);
  const zmin = cloud.min[2], zspan = (cloud.max[2] - cloud.min[2]) || 1;
  const [ox, oy, oz] = cloud.origin;
  for (let i = 0; i < cloud.count; i++) {
    const x = cloud.positions[i * 3] + ox, y = cloud.positions[i * 3 + 1] + oy;
    const z = cloud.positions[i * 3 + 2] + oz;
    const c = Math.min(w - 1, Math.floor((x - x0) / span * size));
    const r = Math.min(h - 1, Math.floor((y1 - y) / span * size));
    const k = r * w + c;
    if (z <= top[k]) continue;
    top[k] = z;
    if (cloud.colors) {
      rgba.set([cloud.colors[i * 3], cloud.colors[i * 3 + 1], cloud.colors[i * 3 + 2], 255], k * 4);
    } else {
      const t = (z - zmin) / zspan;
      rgba.set([60 + 180 * t, 90 + 120 * t, 140 - 60 * t, 255], k * 4);
    }
  }
  // one pass of dilation: an empty cell takes a filled neighbour's colour, so that thin walls
  // in sparse clouds show as lines rather than dust
  const filled = Uint8Array.from(top, (v) => (v > -Infinity ? 1 : 0));
  for (let r = 0; r < h; r++) {
    for (let c = 0; c < w; c++) {
      const k = r * w + c;
      if (filled[k]) continue;
      const from = [k - 1, k + 1, k - w, k + w].find((n) => n >= 0 && n < w * h && filled[n] &&
                                                        Math.abs((n % w) - c) <= 1);
      if (from !== undefined) rgba.copyWithin(k * 4, from * 4, from * 4 + 4);
    }
  }
  return { width: w, height: h, rgba, bounds: { x0, y0, x1, y1 }, span, size };
}

export async function readCloudFile(file) {
  const kind = await sniff(file);
  if (kind === "ply") return parsePly(await file.arrayBuffer());
  if (kind === "xyz") return parseXyz(await file.text());
  throw new CloudError(`${file.name} is LAS/LAZ: upload it, then choose it under "Survey upload" ` +
                       "(its top-down view is rendered on the server), or drop a GeoJSON footprint");
}
