// Streaming a COPC cloud (completed.copc.laz) into the viewer: the header and the octree
// hierarchy first, then the nodes level by level, coarse first, each by one range request and
// decoded with laz-perf (WebAssembly, served with the app). The arrays are allocated once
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
export async function openCopc(url) {
  const stats = { requests: 0, bytes: 0 };
  const get = rangeGetter(url, stats);
  const copc = await Copc.create(get);
  const nodes = await allNodes(get, copc);
  const total = nodes.reduce((s, n) => s + n.node.pointCount, 0);
  const origin = copc.header.min.map((v) => Math.floor(v));
  const cloud = { count: 0, positions: new Float32Array(total * 3), colors: new Uint8Array(total * 3),
                  synthesised: new Uint8Array(total), origin, total,
                  min: copc.header.min, max: copc.header.max };
  const lazPerf = createLazPerf({ locateFile: () => WASM });
  async function load(onNodes) {
    const lp = await lazPerf;
    let scale = null;
    for (const { node, level } of nodes) {
      const view = await Copc.loadPointDataView(get, copc, node, { lazPerf: lp });
      const X = view.getter("X"), Y = view.getter("Y"), Z = view.getter("Z");
      const has = (d) => d in view.dimensions;
      const R = has("Red") ? view.getter("Red") : null;
      const G = R && view.getter("Green"), B = R && view.getter("Blue");
      const S = has("Synthetic") ? view.getter("Synthetic") : null;
      const p = cloud.positions, c = cloud.colors, s = cloud.synthesised;
      const [ox, oy, oz] = origin;
      if (R && scale === null) { // 8-bit colours in 16-bit fields are common: decide once
        let top = 0;
        for (let i = 0; i < view.pointCount; i++) top = Math.max(top, R(i), G(i), B(i));
        scale = top > 255 ? 1 / 257 : 1;
      }
      for (let i = 0, j = cloud.count; i < view.pointCount; i++, j++) {
        p[j * 3] = X(i) - ox; p[j * 3 + 1] = Y(i) - oy; p[j * 3 + 2] = Z(i) - oz;
        if (R) { c[j * 3] = R(i) * scale; c[j * 3 + 1] = G(i) * scale; c[j * 3 + 2] = B(i) * scale; }
        else c.fill(200, j * 3, j * 3 + 3);
        s[j] = S ? S(i) : 0;
      }
      cloud.count += view.pointCount;
      onNodes(cloud.count, level);
    }
  }
  return { cloud, nodes, stats, load };
}
