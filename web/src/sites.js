// Sites and their structures; a structure's footprint is drawn on a top-down view of the
// cloud (the preview the projector renders when an upload is committed, or one made in the
// browser from a PLY/XYZ file) or dropped in as a GeoJSON file.
import { all, api, del, events, get, post } from "./api.js";
import { CloudError, readCloudFile, topDown } from "./cloud.js";
import { flash, guarded, h, when } from "./dom.js";
import { progressCell, stateCell } from "./jobs.js";
import { navigate } from "./main.js";

// the cloud last read in this tab (the uploads page leaves it here too)
export const local = { cloud: null, name: null };

export async function sitesPage(view) {
  const sites = await all("/v1/sites");
  const name = h("input", { name: "name", required: true, placeholder: "Pikillaqta" });
  const crs = h("input", { name: "crs", required: true, value: "EPSG:32719", size: 14 });
  const form = h("form", { class: "inline", onsubmit: (e) => {
    e.preventDefault();
    guarded(async () => {
      const site = await post("/v1/sites", { name: name.value, crs: crs.value });
      navigate(`/sites/${site.id}`);
    });
  } }, h("label", {}, "Name", name), h("label", {}, "CRS of its clouds", crs),
  h("button", { class: "primary", type: "submit" }, "Create site"));
  const rows = sites.map((s) => h("tr", {},
    h("td", {}, h("a", { href: `/sites/${s.id}`, "data-link": true }, s.name)),
    h("td", {}, s.crs), h("td", {}, when(s.created_at)),
    h("td", {}, h("button", { class: "danger", onclick: () => guarded(async () => {
      if (!confirm(`Delete site ${s.name} with its structures and their jobs?`)) return;
      await del(`/v1/sites/${s.id}`);
      navigate("/sites", true);
    }) }, "Delete"))));
  view.append(h("h1", {}, "Sites"), form,
    sites.length ? h("table", { id: "sites" }, h("tr", {}, h("th", {}, "Site"), h("th", {}, "CRS"),
      h("th", {}, "Created"), h("th", {})), rows)
      : h("p", { class: "muted" }, "No sites yet: create the first one above."));
}

// --- the footprint editor -------------------------------------------------------------

class FootprintEditor {
  constructor(onChange) {
    this.canvas = h("canvas", { width: 640, height: 400, id: "draw" });
    this.view = null;
    this.uploadId = null; // the upload whose preview is shown (the API checks against it)
    this.points = [];
    this.others = [];
    this.closed = false;
    this.onChange = onChange;
    this.canvas.addEventListener("click", (e) => this.click(e));
  }

  // a view: its size in pixels, the world position of its north-west corner, the world
  // units a pixel covers, the cloud's own bounds, and what to paint (ImageData or a bitmap)
  show(view, uploadId) {
    this.view = view;
    this.uploadId = uploadId;
    this.canvas.width = view.width;
    this.canvas.height = view.height;
    // shown at a size one can draw on (a sparse survey's view has few, large cells)
    const scale = Math.min(960 / view.width, 640 / view.height);
    this.canvas.style.width = `${Math.round(view.width * scale)}px`;
    this.canvas.style.height = `${Math.round(view.height * scale)}px`;
    this.draw();
    this.onChange();
  }

  // the top-down view made here from a PLY/XYZ file read in the browser
  setCloud(cloud) {
    const v = topDown(cloud);
    this.show({ width: v.width, height: v.height, x0: v.bounds.x0, y1: v.bounds.y1,
                cell: v.span / v.size, bounds: v.bounds,
                image: new ImageData(v.rgba, v.width, v.height) }, null);
  }

  // the preview the projector rendered at the upload's commit (any format, any size)
  setPreview(preview, bitmap, uploadId) {
    const [x0, y0, x1, y1] = preview.cloud_bounds;
    this.show({ width: preview.width, height: preview.height, x0: preview.extent[0],
                y1: preview.extent[3], cell: preview.cell_size, bounds: { x0, y0, x1, y1 },
                bitmap }, uploadId);
  }

  toWorld(px, py) {
    const v = this.view;
    return [v.x0 + px * v.cell, v.y1 - py * v.cell];
  }

  toPixel([x, y]) {
    const v = this.view;
    return [(x - v.x0) / v.cell, (v.y1 - y) / v.cell];
  }

  click(e) {
    if (!this.view) { flash("Choose a survey upload or a cloud file first: the footprint is drawn on its top-down view."); return; }
    const r = this.canvas.getBoundingClientRect();
    const px = (e.clientX - r.left) * this.canvas.width / r.width;
    const py = (e.clientY - r.top) * this.canvas.height / r.height;
    this.points.push(this.toWorld(px, py));
    this.draw();
    this.onChange();
  }

  clear() { this.points = []; this.draw(); this.onChange(); }

  setGeoJSON(geo) {
    const f = geo.type === "FeatureCollection" ? geo.features?.[0] : geo;
    const g = f?.geometry;
    if (!g || !["LineString", "Polygon"].includes(g.type)) {
      throw new Error("the GeoJSON must hold one Feature with a LineString (wall) or Polygon (building)");
    }
    this.closed = g.type === "Polygon";
    this.points = (this.closed ? g.coordinates[0].slice(0, -1) : g.coordinates).map((c) => [c[0], c[1]]);
    this.height = f.properties?.expected_height_m;
    this.draw();
    this.onChange();
  }

  // why the footprint cannot be used, or null
  problem() {
    const need = this.closed ? 3 : 2;
    if (this.points.length < need) {
      return `Draw the footprint: click at least ${need} points on the view (or drop a GeoJSON file).`;
    }
    if (this.view) {
      const { x0, y0, x1, y1 } = this.view.bounds;
      const pad = 0.05 * Math.max(x1 - x0, y1 - y0); // as the API's check
      const out = this.points.filter(([x, y]) => x < x0 - pad || x > x1 + pad || y < y0 - pad || y > y1 + pad);
      if (out.length) {
        return `The footprint lies outside the cloud: ${out.length} of its ${this.points.length} ` +
               `points are beyond the cloud's extent (x ${x0.toFixed(1)}…${x1.toFixed(1)}, ` +
               `y ${y0.toFixed(1)}…${y1.toFixed(1)}). Draw it on the structure.`;
      }
    }
    return null;
  }

  geojson() {
    const coords = this.points.map(([x, y]) => [x, y]);
    const geometry = this.closed ? { type: "Polygon", coordinates: [[...coords, coords[0]]] }
                                 : { type: "LineString", coordinates: coords };
    return { type: "FeatureCollection", features: [{ type: "Feature", properties: {}, geometry }] };
  }

  draw() {
    const ctx = this.canvas.getContext("2d");
    ctx.fillStyle = "#222";
    ctx.fillRect(0, 0, this.canvas.width, this.canvas.height);
    if (!this.view) {
      ctx.fillStyle = "#aaa";
      ctx.font = "15px system-ui";
      ctx.fillText("Choose a survey upload (or a PLY/XYZ file) to see it from above", 20, 40);
      return;
    }
    if (this.view.image) ctx.putImageData(this.view.image, 0, 0);
    else ctx.drawImage(this.view.bitmap, 0, 0);
    const path = (pts, closed, colour) => {
      if (!pts.length) return;
      ctx.strokeStyle = colour; ctx.fillStyle = colour; ctx.lineWidth = 2;
      ctx.beginPath();
      pts.forEach((p, i) => { const [x, y] = this.toPixel(p); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
      if (closed) ctx.closePath();
      ctx.stroke();
      for (const p of pts) { const [x, y] = this.toPixel(p); ctx.fillRect(x - 3, y - 3, 6, 6); }
    };
    for (const o of this.others) path(o.points, o.closed, "#9ad0ff");
    path(this.points, this.closed, "#ffcc33");
  }
}

function footprintPoints(fp) {
  const g = (fp.type === "FeatureCollection" ? fp.features?.[0] : fp)?.geometry;
  if (!g) return null;
  if (g.type === "LineString") return { points: g.coordinates, closed: false };
  if (g.type === "Polygon") return { points: g.coordinates[0], closed: true };
  return null;
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

// Wait for an upload's preview (rendered by the projector after the commit); null if the page
// was left meanwhile. A file that is not a readable cloud is an error saying why.
export async function waitPreview(upload, { still = () => true, timeoutMs = 300_000 } = {}) {
  const until = Date.now() + timeoutMs;
  for (let wait = 300; ; wait = Math.min(wait * 1.5, 3000)) {
    const p = await get(`/v1/uploads/${upload.id}/preview`);
    if (p.state === "ready") return p;
    if (p.state === "failed") {
      throw new Error(`${upload.filename} could not be read as a point cloud: ${p.error}`);
    }
    if (!still()) return null;
    if (Date.now() > until) throw new Error(`The top-down view of ${upload.filename} is still being rendered; try again in a minute.`);
    await sleep(wait);
  }
}

// --- the site's survey: one upload indexed once (COPC) for all its structures --------------

const isLas = (u) => /\.(las|laz)$/i.test(u.filename);

// The card that shows the site's survey and indexes a committed LAS/LAZ upload as it (an
// `index` job, its progress live as on the jobs page). The upload becomes the survey when
// its index succeeds; a failed index leaves the survey as it was and can be retried.
async function surveyCard(site, uploads) {
  const card = h("div", { class: "card", id: "survey-card" });
  const las = uploads.filter(isLas);
  const filename = (id) => uploads.find((u) => u.id === id)?.filename ?? id;
  const indexJob = async (uploadId) =>
    (await get(`/v1/jobs?kind=index&upload_id=${encodeURIComponent(uploadId)}&limit=1`)).items[0] ?? null;
  let survey = site.survey_upload_id ? await indexJob(site.survey_upload_id) : null;
  let job = site.pending_survey_upload_id ? await indexJob(site.pending_survey_upload_id) : null;
  const pick = h("select", { id: "survey-upload" },
    las.length ? las.slice().reverse().map((u) => h("option", { value: u.id }, `${u.filename} (${when(u.committed_at)})`))
      : h("option", { value: "" }, "— no LAS/LAZ uploads yet —"));
  const index = (uploadId) => guarded(async () => {
    if (!uploadId) throw new Error("Upload the site's survey (a LAS or LAZ file) on the Uploads page first, then index it here.");
    job = await post("/v1/jobs", { kind: "index", site_id: site.id, upload_id: uploadId });
    await settle();
  });
  async function settle() { // the job ended or was answered: the site says what the survey is
    site = await get(`/v1/sites/${site.id}`);
    if (site.survey_upload_id && site.survey_upload_id === job?.upload_id) {
      survey = job;
      if (job.state === "succeeded") job = null;
    }
    draw();
  }
  function draw() {
    const parts = [h("h2", {}, "Survey")];
    if (site.survey_upload_id) {
      const r = survey?.result ?? {};
      parts.push(h("p", { id: "survey-current" }, "Survey: ", h("strong", {}, filename(site.survey_upload_id)),
        r.points ? `, indexed: ${r.points.toLocaleString()} points in ${r.nodes ?? "?"} octree node${r.nodes === 1 ? "" : "s"}. ` : ", indexed. ",
        "Each structure's job reads only its bounds from it."));
    } else {
      parts.push(h("p", { class: "muted", id: "survey-current" },
        "No survey yet: index a committed LAS/LAZ upload of the whole site, once; every structure's job then reads only its bounds from it."));
    }
    if (job) {
      parts.push(h("div", { id: "survey-job", dataset: { job: job.id, state: job.state } },
        h("p", {}, `Indexing ${filename(job.upload_id)}: `, stateCell(job), " ",
          h("a", { href: `/jobs/${job.id}`, "data-link": true, class: "mono" }, job.id.slice(0, 8))),
        progressCell(job)));
      if (job.state === "failed" || job.state === "cancelled") {
        parts.push(h("p", { class: "error-text", id: "survey-error" }, job.error ?? `The index job was ${job.state}.`),
          h("p", { class: "muted" }, site.survey_upload_id
            ? "The site keeps its survey: its structures' jobs still read it."
            : "The site has no survey until an index succeeds."),
          h("button", { id: "survey-retry", onclick: () => index(job.upload_id) }, "Retry the index"));
      }
    }
    parts.push(h("div", { class: "toolbar" }, h("label", {}, "Upload (LAS/LAZ)", pick),
      h("button", { class: "primary", id: "index-survey", type: "button", onclick: () => index(pick.value) },
        "Index as the site's survey")));
    card.replaceChildren(...parts);
  }
  draw();
  const stop = events("/v1/jobs/events", (name, j) => {
    if (name !== "job" || j.id !== job?.id) return;
    job = j;
    if (["succeeded", "failed", "cancelled"].includes(j.state)) guarded(settle);
    else draw();
  }, { onError: (err) => flash(`Live updates paused: ${err.message}`) });
  return { card, stop };
}

export async function sitePage(view, siteId) {
  const site = await get(`/v1/sites/${siteId}`);
  const structures = await all(`/v1/sites/${siteId}/structures`);
  const uploads = (await all("/v1/uploads")).filter((u) => u.state === "committed");
  const status = h("p", { class: "muted", id: "draw-status" });
  const editor = new FootprintEditor(() => { status.textContent = editor.problem() || "Footprint ready."; });
  editor.others = structures.map((s) => footprintPoints(s.footprint)).filter(Boolean);
  editor.draw();

  let asked = 0; // the newest survey choice wins over a slower earlier one
  async function showUpload(id) {
    const upload = uploads.find((u) => u.id === id);
    if (!upload) return;
    const mine = ++asked;
    status.textContent = `Rendering the top-down view of ${upload.filename}…`;
    const preview = await waitPreview(upload, { still: () => mine === asked && editor.canvas.isConnected });
    if (!preview || mine !== asked) return;
    const blob = await (await api("GET", preview.image_url)).blob();
    editor.setPreview(preview, await createImageBitmap(blob), upload.id);
    status.textContent = `${upload.filename}: ${preview.points.toLocaleString()} points, ` +
      `${preview.cell_size.toFixed(2)} units a pixel. Click to draw the footprint.`;
  }
  const survey = h("select", { id: "survey", onchange: () => guarded(async () => {
    if (survey.value) await showUpload(survey.value);
  }) }, h("option", { value: "" }, uploads.length ? "— choose an upload —" : "— no uploads yet —"),
  ...uploads.slice().reverse().map((u) => h("option", { value: u.id }, `${u.filename} (${when(u.committed_at)})`)));

  const file = h("input", { type: "file", id: "cloud-file", accept: ".ply,.xyz,.txt,.xyzrgb,.las,.laz",
    onchange: () => guarded(async () => {
      const f = file.files[0];
      if (!f) return;
      status.textContent = `Reading ${f.name}…`;
      try {
        local.cloud = await readCloudFile(f);
        local.name = f.name;
      } catch (err) {
        status.textContent = "";
        throw err instanceof CloudError ? err : new Error(`Could not read ${f.name}: ${err.message}`);
      }
      asked++;
      survey.value = "";
      editor.setCloud(local.cloud);
      status.textContent = `${f.name}: ${local.cloud.count.toLocaleString()} points. Click to draw the footprint.`;
    }) });
  const shape = h("select", { id: "shape", onchange: () => { editor.closed = shape.value === "Polygon"; editor.draw(); editor.onChange(); } },
    h("option", { value: "LineString" }, "wall (centre line)"), h("option", { value: "Polygon" }, "building (outline)"));
  const drop = h("div", { class: "drop", id: "geojson-drop" }, "…or drop a GeoJSON footprint file here");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    guarded(async () => {
      const f = e.dataTransfer.files[0];
      let geo;
      try { geo = JSON.parse(await f.text()); } catch {
        throw new Error(`${f.name} is not GeoJSON (it does not parse as JSON)`);
      }
      editor.setGeoJSON(geo);
      shape.value = editor.closed ? "Polygon" : "LineString";
      if (editor.height) height.value = editor.height;
    });
  });
  const name = h("input", { name: "name", required: true, placeholder: "wall A", id: "structure-name" });
  const height = h("input", { name: "height", type: "number", step: "0.1", min: "0.1", placeholder: "2.0", id: "structure-height" });
  const form = h("form", { class: "inline", onsubmit: (e) => {
    e.preventDefault();
    guarded(async () => {
      const why = editor.problem();
      if (why) throw new Error(why);
      const body = { name: name.value, footprint: editor.geojson() };
      if (height.value) body.expected_height_m = Number(height.value);
      if (editor.uploadId) body.upload_id = editor.uploadId; // the API checks it lies on the cloud
      await post(`/v1/sites/${siteId}/structures`, body);
      navigate(`/sites/${siteId}`, true);
    });
  } }, h("label", {}, "Structure name", name), h("label", {}, "Expected height (m)", height),
  h("button", { type: "button", onclick: () => editor.clear() }, "Clear drawing"),
  h("button", { class: "primary", type: "submit" }, "Create structure"));

  const rows = structures.map((s) => h("tr", {}, h("td", {}, s.name),
    h("td", {}, footprintPoints(s.footprint)?.closed ? "building" : "wall"),
    h("td", {}, s.expected_height_m ?? ""), h("td", { class: "mono" }, s.id),
    h("td", {}, h("button", { class: "danger", onclick: () => guarded(async () => {
      if (!confirm(`Delete structure ${s.name} and its jobs?`)) return;
      await del(`/v1/structures/${s.id}`);
      navigate(`/sites/${siteId}`, true);
    }) }, "Delete"))));
  const surveyPart = await surveyCard(site, uploads);
  view.append(h("h1", {}, site.name, " ", h("span", { class: "muted" }, site.crs)),
    surveyPart.card,
    h("h2", {}, "Structures"),
    structures.length ? h("table", { id: "structures" }, h("tr", {}, h("th", {}, "Name"), h("th", {}, "Kind"),
      h("th", {}, "Height (m)"), h("th", {}, "Id"), h("th", {})), rows)
      : h("p", { class: "muted" }, "No structures yet."),
    h("h2", {}, "New structure"),
    h("div", { class: "toolbar" }, h("label", {}, "Survey upload (top-down view)", survey),
      h("label", {}, "…or a PLY/XYZ file", file), h("label", {}, "Shape", shape)),
    h("div", { class: "draw-wrap" }, editor.canvas), status, drop, form);
  if (local.cloud) {
    editor.setCloud(local.cloud);
    status.textContent = `${local.name}: ${local.cloud.count.toLocaleString()} points. Click to draw the footprint.`;
  } else {
    const newest = uploads.filter((u) => u.preview_state !== "failed").pop(); // the newest survey
    if (newest) {
      survey.value = newest.id;
      guarded(() => showUpload(newest.id));
    }
  }
  return surveyPart.stop;
}
