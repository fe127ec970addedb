// Jobs: submit, a live list (one server-sent-event stream for all of them), cancel, retry,
// the error in full; /jobs/{id} is a shareable page with the result when there is one.
import { all, events, get, post } from "./api.js";
import { flash, guarded, h, when } from "./dom.js";
import { navigate } from "./main.js";
import { resultView } from "./result.js";

const FINISHED = ["succeeded", "failed", "cancelled"];

export function stateCell(job) {
  return h("span", { class: `state ${job.state}`, dataset: { state: job.state } }, job.state);
}

function actions(job, after) {
  const out = [];
  if (!FINISHED.includes(job.state)) {
    out.push(h("button", { class: "danger", onclick: () => guarded(async () => {
      after(await post(`/v1/jobs/${job.id}/cancel`));
    }) }, "Cancel"));
  }
  if (job.state === "failed" || job.state === "cancelled") {
    out.push(h("button", { onclick: () => guarded(async () => {
      after(await post(`/v1/jobs/${job.id}/retry`));
    }) }, "Retry"));
  }
  return out;
}

export function progressCell(job) {
  return h("div", {}, h("progress", { max: 1, value: job.progress }),
    h("span", { class: "muted" }, `${Math.round(job.progress * 100)} % ${job.stage ?? ""}`));
}

async function submitForm(onSubmitted) {
  const [sites, uploads] = await Promise.all([all("/v1/sites"), all("/v1/uploads")]);
  const structures = (await Promise.all(sites.map((s) => all(`/v1/sites/${s.id}/structures`)
    .then((list) => list.map((st) => ({ ...st, site: s.name })))))).flat();
  const kind = h("select", { id: "job-kind" }, h("option", { value: "complete" }, "complete (restore)"),
    h("option", { value: "project" }, "project (MCOP only)"));
  const structure = h("select", { id: "job-structure" },
    structures.map((s) => h("option", { value: s.id }, `${s.site} / ${s.name}`)));
  const upload = h("select", { id: "job-upload" },
    uploads.filter((u) => u.state === "committed").map((u) => h("option", { value: u.id }, u.filename)));
  const params = h("input", { id: "job-params", placeholder: '{"mesh_depth": 7}', size: 30 });
  return h("form", { class: "inline", onsubmit: (e) => {
    e.preventDefault();
    guarded(async () => {
      let p = null;
      if (params.value.trim()) {
        try { p = JSON.parse(params.value); } catch { throw new Error("Params must be a JSON object, such as {\"mesh_depth\": 7}"); }
      }
      if (!structure.value) throw new Error("Create a structure first (Sites), then submit its job.");
      if (!upload.value) throw new Error("Upload the site's cloud first (Uploads), then submit a job on it.");
      const body = { kind: kind.value, structure_id: structure.value, upload_id: upload.value };
      if (p !== null) body.params = p; // no params: the kind's defaults (null is refused)
      const job = await post("/v1/jobs", body,
                             { headers: { "Idempotency-Key": crypto.randomUUID() } });
      onSubmitted(job);
    });
  } }, h("label", {}, "Kind", kind), h("label", {}, "Structure", structure),
  h("label", {}, "Cloud", upload), h("label", {}, "Params (JSON)", params),
  h("button", { class: "primary", type: "submit", id: "job-submit" }, "Submit"));
}

export async function jobsPage(view) {
  const newest = await get("/v1/jobs?limit=200"); // one page: the newest 200
  const jobs = new Map(newest.items.map((j) => [j.id, j]));
  const table = h("table", { id: "jobs" });
  const draw = () => {
    const list = [...jobs.values()].sort((a, b) => b.created_at.localeCompare(a.created_at));
    table.replaceChildren(h("tr", {}, h("th", {}, "Job"), h("th", {}, "Kind"), h("th", {}, "State"),
      h("th", {}, "Progress"), h("th", {}, "Error"), h("th", {}, "Created"), h("th", {})),
      ...list.map((j) => h("tr", { dataset: { job: j.id } },
        h("td", {}, h("a", { href: `/jobs/${j.id}`, "data-link": true, class: "mono" }, j.id.slice(0, 8))),
        h("td", {}, j.kind), h("td", {}, stateCell(j)), h("td", {}, progressCell(j)),
        h("td", { class: "error-text" }, j.error ?? ""), h("td", {}, when(j.created_at)),
        h("td", {}, actions(j, (x) => { jobs.set(x.id, x); draw(); })))));
  };
  draw();
  const form = await submitForm((job) => navigate(`/jobs/${job.id}`));
  view.append(h("h1", {}, "Jobs"), h("div", { class: "card" }, h("h2", {}, "Submit a job"), form),
    h("p", { class: "muted", id: "live" }, "Live: updates arrive as the workers report."),
    newest.next ? h("p", { class: "muted", id: "jobs-shown" },
      `The newest ${newest.items.length} of ${newest.total} jobs.`) : "", table);
  return events("/v1/jobs/events", (name, job) => {
    if (name === "job") { jobs.set(job.id, job); draw(); }
  }, { onError: (err) => flash(`Live updates paused: ${err.message}`) });
}

export async function jobPage(view, jobId) {
  let job = await get(`/v1/jobs/${jobId}`);
  const head = h("div", { class: "card", id: "job" });
  const result = h("section", { id: "result" });
  let shown = null;
  const draw = () => {
    head.replaceChildren(...[
      h("h1", {}, `${job.kind} job `, h("span", { class: "mono" }, job.id)),
      h("p", {}, stateCell(job), " · attempt ", `${job.attempts} of ${job.max_attempts}`,
        " · created ", when(job.created_at), job.finished_at ? ` · finished ${when(job.finished_at)}` : ""),
      progressCell(job),
      job.error ? h("pre", { class: "error-text", id: "job-error" }, job.error) : null,
      h("div", { class: "toolbar" }, actions(job, (x) => { job = x; draw(); }),
        h("span", { class: "muted" }, "Share this page: its address is the job's link."))]
      .filter(Boolean));
    if (job.state === "succeeded" && shown !== job.finished_at) {
      shown = job.finished_at;
      guarded(() => resultView(result, job));
    }
  };
  draw();
  view.append(head, result);
  return events("/v1/jobs/events", (name, j) => {
    if (name === "job" && j.id === jobId) { job = j; draw(); }
  }, { onError: (err) => flash(`Live updates paused: ${err.message}`) });
}
