// The result of a job: the 3D view with its provenance legend and mesh toggle, the input and
// output MCOP images side by side with a slider, the report's numbers and the downloads.
import { all } from "./api.js";
import { parsePly } from "./cloud.js";
import { bytes, h } from "./dom.js";
import { openCopc } from "./copcstream.js";
import { CloudViewer } from "./viewer.js";

function legend() {
  return h("div", { class: "legend", id: "legend" }, "Points:",
    h("span", { class: "sw obs" }), "observed", h("span", { class: "sw res" }), "restored (synthesised)");
}

function compare(before, after) {
  const top = h("div", { class: "top" }, h("img", { src: after.url, alt: "output MCOP image" }));
  const base = h("img", { src: before.url, alt: "input MCOP image" });
  const slider = h("input", { type: "range", min: 0, max: 100, value: 50, id: "mcop-slider" });
  const wrap = h("div", { class: "compare" }, base, top);
  const place = () => {
    top.style.width = `${slider.value}%`;
    top.firstChild.style.width = `${base.clientWidth}px`;
  };
  slider.addEventListener("input", place);
  base.addEventListener("load", place);
  return h("div", {}, h("p", { class: "muted" }, "MCOP image: left of the line the completion (output), right the input as observed (magenta: missing)."),
    wrap, slider);
}

function numbers(report) {
  const cells = [];
  const add = (label, value) => cells.push(h("div", {}, label, h("b", {}, value)));
  if (report.pixels) add("observed share of the faces", `${(100 * report.pixels_observed / report.pixels).toFixed(1)} %`);
  for (const [k, v] of Object.entries(report)) {
    if (typeof v === "number") add(k.replaceAll("_", " "), Number.isInteger(v) ? v.toLocaleString() : v.toFixed(3));
    else if (typeof v === "boolean" || (typeof v === "string" && v.length < 60)) add(k.replaceAll("_", " "), String(v));
    else if (v && typeof v === "object" && !Array.isArray(v)) {
      for (const [k2, v2] of Object.entries(v)) if (typeof v2 === "number") add(`${k.replaceAll("_", " ")}: ${k2}`, `${v2}`);
    }
  }
  return h("div", { class: "numbers", id: "report" }, cells);
}

async function wholePly(canvas, url) {
  const response = await fetch(url);
  if (!response.ok) throw new Error(`could not download completed.ply (HTTP ${response.status})`);
  const cloud = parsePly(await response.arrayBuffer());
  return { viewer: new CloudViewer(canvas, cloud), cloud, streamed: null };
}

// the first view once this many points (or the whole cloud) have arrived
const FIRST_VIEW_POINTS = 100_000;

async function streamCopc(canvas, url, status, t0) {
  // ?points=N caps what the tab holds (default POINT_BUDGET): deeper levels are left out
  const asked = Number(new URLSearchParams(location.search).get("points"));
  const stream = await openCopc(url, asked > 0 ? { budget: asked } : {});
  const { cloud } = stream;
  let viewer = null;
  let firstS = null;
  await stream.load((count, level) => {
    if (!viewer && (count >= FIRST_VIEW_POINTS || count === cloud.total)) {
      viewer = new CloudViewer(canvas, cloud);
      viewer.startStream(); // draws the first points, sizes what is drawn while streaming
      window.pirqaViewer = viewer;
      firstS = (performance.now() - t0) / 1000;
    } else if (viewer) {
      viewer.grow(count);
    }
    status.textContent = `Streaming the cloud: ${count.toLocaleString()} of ${cloud.total.toLocaleString()} ` +
                         `arrived (octree level ${level})…`;
  });
  viewer.finishStream();
  return { viewer, cloud, streamed: { firstS, requests: stream.stats.requests } };
}

export async function resultView(root, job) {
  const arts = Object.fromEntries((await all(`/v1/jobs/${job.id}/artifacts`)).map((a) => [a.name, a]));
  const downloads = h("ul", { id: "downloads" }, Object.values(arts).map((a) =>
    h("li", {}, h("a", { href: a.url, download: a.name }, a.name), ` (${bytes(a.size_bytes)})`)));
  root.replaceChildren(h("h2", {}, "Result"));
  if (arts["completed.copc.laz"] || arts["completed.ply"]) {
    const canvas = h("canvas", { id: "viewer-canvas" });
    const status = h("span", { class: "muted", id: "viewer-status" }, "Loading the cloud…");
    const mode = h("select", { id: "colour-mode" }, h("option", { value: "captured" }, "colours as captured"),
      h("option", { value: "provenance" }, "provenance"));
    const meshBox = h("input", { type: "checkbox", id: "show-mesh", disabled: true });
    root.append(h("div", { class: "toolbar" }, h("label", {}, "Colour", mode),
      h("label", {}, h("span", {}, "Mesh (GLB)"), meshBox), status),
      h("div", { class: "viewer" }, canvas, legend()));
    const t0 = performance.now();
    const { viewer, cloud, streamed } = arts["completed.copc.laz"]
      ? await streamCopc(canvas, arts["completed.copc.laz"].url, status, t0)
      : await wholePly(canvas, arts["completed.ply"].url);
    const loadedS = (performance.now() - t0) / 1000;
    const firstFrameMs = viewer.calibrate();
    const restored = cloud.synthesised.subarray(0, cloud.count).reduce((s, v) => s + v, 0);
    const partial = cloud.inFile !== undefined && cloud.inFile > cloud.count
      ? ` of ${cloud.inFile.toLocaleString()} (octree levels 0-${cloud.levels - 1}, the point budget)` : "";
    status.textContent = `${cloud.count.toLocaleString()} points${partial}, ${restored.toLocaleString()} restored · ` +
                         (streamed ? `streamed (COPC): first view in ${(streamed.firstS).toFixed(1)} s, all in ${loadedS.toFixed(1)} s, ` +
                                     `${streamed.requests} range requests · `
                                   : `loaded in ${loadedS.toFixed(1)} s · `) +
                         `full frame ${firstFrameMs.toFixed(0)} ms, moving copy ${viewer.movingPoints.toLocaleString()} points`;
    if (streamed) status.dataset.firstViewS = String(streamed.firstS);
    window.pirqaViewer = viewer; // the browser test reads frame times from it
    mode.addEventListener("change", () => viewer.setMode(mode.value));
    if (arts["mesh.glb"]) {
      viewer.loadMesh(arts["mesh.glb"].url).then(() => { meshBox.disabled = false; })
        .catch((err) => { status.textContent += ` · mesh unavailable: ${err.message}`; });
      meshBox.addEventListener("change", () => viewer.showMesh(meshBox.checked));
    }
  }
  const before = arts["previews-input_color.png"], after = arts["previews-output_color.png"];
  if (before && after) root.append(h("h2", {}, "MCOP images"), compare(before, after));
  else if (arts["preview-color.png"]) {
    root.append(h("h2", {}, "MCOP image"), h("img", { src: arts["preview-color.png"].url, alt: "MCOP colour" }));
  }
  if (arts["report.json"]) {
    const report = await (await fetch(arts["report.json"].url)).json();
    root.append(h("h2", {}, "Report"), numbers(report));
  }
  root.append(h("h2", {}, "Downloads"), downloads);
}
