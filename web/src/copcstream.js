// Streaming a COPC cloud (completed.copc.laz) into the viewer: the header and the octree
// hierarchy first, then the nodes level by level, coarse first, each by one range request and
// decoded with laz-perf (WebAssembly, served with the app); the LAS records (formats 6-8) are
// read here directly. The arrays are allocated once
// for the whole cloud; the viewer draws whatever prefix has arrived, so the first frame comes
// after the root level, not after the whole file.
import { Copc } from "copc";
import { createLazPerf } from "laz-perf/lib/web/index.js";

const WASM = "/app/laz-perf.wasm";

// a Copc getter over HTTP range requests on `url` (a presigned artifact URL)
function rangeGetter(url, stats) {
  return async (begin, end) => {
    const response = await fetch(url, { headers: { Range: `bytes=${begin}-${end - 1}` } });
    if (response.status !== 206 && response.status !== 200) {
      throw new Error(`could not read completed.copc.laz (HTTP ${response.status})`);
    }
    const bytes = new Uint8Array(await response.arrayBuffer());
    stats.requests += 1;
    stats.bytes += bytes.length;
    // a server that ignores Range sends the whole object: cut the part asked for
    return response.status === 200 ? bytes.slice(begin, end) : bytes;
  };
}

// A node's points as raw LAS records, decoded by laz-perf into one block of its memory (one
// copy out, not one small array a point)
function decode(lp, compressed, count, format, length) {
  const blob = lp._malloc(compressed.byteLength);
  const out = lp._malloc(count * length);
  const decoder = new lp.ChunkDecoder();
  try {
    lp.HEAPU8.set(compressed, blob);
    decoder.open(format, length, blob);
    for (let i = 0; i < count; i++) decoder.getPoint(out + i * length);
    return lp.HEAPU8.slice(out, out + count * length);
  } finally {
    lp._free(blob);
    lp._free(out);
    decoder.delete();
  }
}

async function allNodes(get, copc) {
  const nodes = [];
  const pages = [copc.info.rootHierarchyPage];
  while (pages.length) {
    const page = await Copc.loadHierarchyPage(get, pages.pop());
    for (const [key, node] of Object.entries(page.nodes)) {
      if (node.pointCount > 0) nodes.push({ key, level: Number(key.split("-")[0]), node });
    }
    pages.push(...Object.values(page.pages));
  }
  return nodes.sort((a, b) => a.level - b.level);
}

// Open the COPC file at `url`; return { cloud, nodes, load(onNodes) }. `cloud` has the
// viewer's shape (positions around `origin`, colours, synthesised) sized for every point, with
// `count` = 0 until load() fills it node by node (onNodes(count, level) after each node).
// the most points a tab holds (about 19 bytes each, with both colourings): deeper levels of a
// bigger cloud are left out, whole levels at a time, so what is shown stays an even subset
export const POINT_BUDGET = 10_000_000;

// the nodes of the levels that fit in `budget` points (at least the root level)
function withinBudget(nodes, budget) {
  const kept = [];
  let sum = 0;
  for (let i = 0; i < nodes.length;) {
    const level = nodes[i].level;
    const of = nodes.filter((n) => n.level === level);
    const add = of.reduce((s, n) => s + n.node.pointCount, 0);
    if (kept.length && sum + add > budget) break;
    kept.push(...of);
    sum += add;
    i += of.length;
  }
  return kept;
}

export async function openCopc(url, { budget = POINT_BUDGET } = {}) {
  const stats = { requests: 0, bytes: 0 };
  const get = rangeGetter(url, stats);
  const copc = await Copc.create(get);
  const every = await allNodes(get, copc);
  const nodes = withinBudget(every, budget);
  const total = nodes.reduce((s, n) => s + n.node.pointCount, 0);
  const inFile = every.reduce((s, n) => s + n.node.pointCount, 0);
  const origin = copc.header.min.map((v) => Math.floor(v));
  const cloud = { count: 0, positions: new Float32Array(total * 3), colors: new Uint8Array(total * 3),
                  synthesised: new Uint8Array(total), origin, total, inFile,
                  levels: nodes.length ? nodes[nodes.length - 1].level + 1 : 0,
                  min: copc.header.min, max: copc.header.max };
  const lazPerf = createLazPerf({ locateFile: () => WASM });
  const { pointDataRecordFormat: format, pointDataRecordLength: length, scale, offset } = copc.header;
  if (![6, 7, 8].includes(format)) throw new Error(`COPC point format ${format} is not one COPC allows (6, 7, 8)`);
  const rgb = format >= 7; // PDRF 7 and 8 carry colours at byte 30
  async function load(onNodes) {
    const lp = await lazPerf;
    let colourScale = null;
    const [ox, oy, oz] = origin;
    for (const { node, level } of nodes) {
      const compressed = await get(node.pointDataOffset, node.pointDataOffset + node.pointDataLength);
      const records = decode(lp, compressed, node.pointCount, format, length);
      const dv = new DataView(records.buffer, records.byteOffset, records.byteLength);
      const p = cloud.positions, c = cloud.colors, s = cloud.synthesised;
      if (rgb && colourScale === null) { // 8-bit colours in 16-bit fields are common: decide once
        let top = 0;
        for (let i = 0, at = 30; i < node.pointCount; i++, at += length) {
          top = Math.max(top, dv.getUint16(at, true), dv.getUint16(at + 2, true), dv.getUint16(at + 4, true));
        }
        colourScale = top > 255 ? 1 / 257 : 1;
      }
      for (let i = 0, j = cloud.count, at = 0; i < node.pointCount; i++, j++, at += length) {
        p[j * 3] = dv.getInt32(at, true) * scale[0] + offset[0] - ox;
        p[j * 3 + 1] = dv.getInt32(at + 4, true) * scale[1] + offset[1] - oy;
        p[j * 3 + 2] = dv.getInt32(at + 8, true) * scale[2] + offset[2] - oz;
        s[j] = dv.getUint8(at + 15) & 1; // classification flags: bit 0 is "synthetic"
        if (rgb) {
          c[j * 3] = dv.getUint16(at + 30, true) * colourScale;
          c[j * 3 + 1] = dv.getUint16(at + 32, true) * colourScale;
          c[j * 3 + 2] = dv.getUint16(at + 34, true) * colourScale;
        } else c.fill(200, j * 3, j * 3 + 3);
      }
      cloud.count += node.pointCount;
      onNodes(cloud.count, level);
    }
  }
  return { cloud, nodes, stats, load };
}
