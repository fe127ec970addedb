// Uploads: sha256 in a web worker, parts sent in parallel with a progress bar, resumable
// after a reload (the upload's id is kept per file in localStorage; the API says which parts
// it already has), then committed.
import { all, ApiError, del, get, post, session } from "./api.js";
import { CloudError, readCloudFile, sniff } from "./cloud.js";
import { bytes, flash, guarded, h, when } from "./dom.js";
import { local, waitPreview } from "./sites.js";

const PARALLEL = 4;
const fileKey = (f) => `pirqa.upload:${f.name}:${f.size}:${f.lastModified}`;

function hashInWorker(file, onProgress) {
  return new Promise((resolve, reject) => {
    const worker = new Worker("/app/hash-worker.js", { type: "module" });
    worker.onmessage = (e) => {
      if (e.data.progress !== undefined) onProgress(e.data.progress);
      if (e.data.sha256) { worker.terminate(); resolve(e.data.sha256); }
    };
    worker.onerror = (e) => { worker.terminate(); reject(new Error(`hashing failed: ${e.message}`)); };
    worker.postMessage({ file });
  });
}

// PUT one part through the API with upload progress (fetch cannot report it; XHR can)
function putPart(uploadId, n, blob, onProgress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("PUT", `/v1/uploads/${uploadId}/parts/${n}`);
    xhr.setRequestHeader("Authorization", `Bearer ${session.key}`);
    xhr.setRequestHeader("Content-Type", "application/octet-stream");
    xhr.upload.onprogress = (e) => onProgress(e.loaded);
    xhr.onload = () => {
      if (xhr.status >= 200 && xhr.status < 300) { onProgress(blob.size); resolve(JSON.parse(xhr.responseText)); return; }
      let message = `part ${n}: HTTP ${xhr.status}`;
      try { message = `part ${n}: ${JSON.parse(xhr.responseText).error.message}`; } catch { /* keep */ }
      reject(new ApiError(xhr.status, message));
    };
    xhr.onerror = () => reject(new Error(`part ${n}: the connection failed; choose the file again to resume`));
    xhr.send(blob);
  });
}

async function resumeOrCreate(file, sha256) {
  const saved = localStorage.getItem(fileKey(file));
  if (saved) {
    try {
      const up = await get(`/v1/uploads/${saved}`);
      if (up.state === "created" && up.sha256 === sha256) return up;
      if (up.state === "committed" && up.sha256 === sha256) return up;
    } catch { /* gone: start again */ }
  }
  const up = await post("/v1/uploads", { filename: file.name, size_bytes: file.size, sha256 });
  localStorage.setItem(fileKey(file), up.id);
  return up;
}

export async function uploadFile(file, ui) {
  await sniff(file); // a clear message for a file that is not a cloud, before any byte goes
  ui.stage("Computing sha256…");
  const sha256 = await hashInWorker(file, (p) => ui.progress(p));
  const up = await resumeOrCreate(file, sha256);
  if (up.state === "committed") { ui.stage("Already uploaded."); ui.progress(1); return up; }
  const have = new Set(up.parts_received);
  const todo = [];
  for (let n = 1; n <= up.part_count; n++) if (!have.has(n)) todo.push(n);
  const sent = new Map();
  const partSize = (n) => Math.min(up.part_size, file.size - (n - 1) * up.part_size);
  let done = [...have].reduce((s, n) => s + partSize(n), 0);
  const report = () => ui.progress((done + [...sent.values()].reduce((a, b) => a + b, 0)) / file.size);
  ui.stage(have.size ? `Resuming: ${have.size} of ${up.part_count} parts were already sent…`
                     : `Sending ${up.part_count} part(s)…`);
  report();
  const queue = [...todo];
  async function lane() {
    while (queue.length) {
      const n = queue.shift();
      const blob = file.slice((n - 1) * up.part_size, (n - 1) * up.part_size + partSize(n));
      await putPart(up.id, n, blob, (loaded) => { sent.set(n, loaded); report(); });
      sent.delete(n);
      done += blob.size;
      report();
    }
  }
  await Promise.all(Array.from({ length: Math.min(PARALLEL, todo.length) }, lane));
  ui.stage("Committing…");
  const committed = await post(`/v1/uploads/${up.id}/commit`);
  localStorage.removeItem(fileKey(file));
  ui.stage(have.size ? `Uploaded (resumed: ${have.size} of ${up.part_count} parts were already sent).`
                     : "Uploaded.");
  ui.progress(1);
  return committed;
}

export async function uploadsPage(view) {
  const uploads = await all("/v1/uploads");
  const bar = h("progress", { id: "upload-progress", max: 1, value: 0 });
  const stage = h("p", { id: "upload-stage", class: "muted" });
  const ui = { progress: (p) => { bar.value = p; }, stage: (s) => { stage.textContent = s; } };
  const input = h("input", { type: "file", id: "upload-file", accept: ".ply,.las,.laz,.xyz,.txt,.xyzrgb" });
  const start = h("button", { class: "primary", id: "upload-start", onclick: () => guarded(async () => {
    const file = input.files[0];
    if (!file) throw new Error("Choose a cloud file first.");
    start.disabled = true;
    try {
      const committed = await uploadFile(file, ui);
      try { // keep its top-down view for drawing footprints on
        local.cloud = await readCloudFile(file);
        local.name = file.name;
      } catch (err) { if (!(err instanceof CloudError)) throw err; }
      flash(`${file.name} is uploaded; its top-down view is being rendered…`, "info");
      await refresh();
      // the projector reads the whole file now: a file that passed the browser's look at its
      // first bytes but is not a readable cloud is told here, with the reader's reason
      await waitPreview(committed, { still: () => table.isConnected });
      if (table.isConnected) flash(`${file.name} is uploaded; its top-down view is ready for drawing footprints.`, "info");
    } catch (err) {
      stage.textContent = "";
      throw err;
    } finally {
      start.disabled = false;
      if (table.isConnected) await refresh();
    }
  }) }, "Upload");
  const table = h("table", { id: "uploads" });
  async function refresh() {
    const list = await all("/v1/uploads");
    table.replaceChildren(h("tr", {}, h("th", {}, "File"), h("th", {}, "Size"), h("th", {}, "State"),
      h("th", {}, "Top-down view"), h("th", {}, "Id"), h("th", {}, "Created"), h("th", {})),
      ...list.map((u) => h("tr", { dataset: { upload: u.id } }, h("td", {}, u.filename), h("td", {}, bytes(u.size_bytes)),
        h("td", {}, u.state === "created" ? `${u.parts_received.length}/${u.part_count} parts` : u.state),
        h("td", { class: u.preview_state === "failed" ? "preview error-text" : "preview" },
          { ready: "ready", pending: "rendering…", failed: `not a readable cloud: ${u.preview_error}` }[u.preview_state] || ""),
        h("td", { class: "mono" }, u.id), h("td", {}, when(u.created_at)),
        h("td", {}, h("button", { class: "danger", onclick: () => guarded(async () => {
          if (!confirm(`Delete ${u.filename}?`)) return;
          await del(`/v1/uploads/${u.id}`);
          await refresh();
        }) }, "Delete")))));
  }
  view.append(h("h1", {}, "Uploads"),
    h("div", { class: "card" }, h("div", { class: "toolbar" }, input, start), bar, stage,
      h("p", { class: "muted" }, "An interrupted upload resumes when you choose the same file again.")),
    h("h2", {}, "Files"), table);
  if (uploads) await refresh();
  return undefined;
}
