// The Pirqa web app: a small client of the /v1 API. Routes are paths (deep links such as
// /jobs/{id} are served index.html by the API); views render into <main id="view">.
import { get, session } from "./api.js";
import { flash, guarded, h } from "./dom.js";
import { jobPage, jobsPage } from "./jobs.js";
import { sitePage, sitesPage } from "./sites.js";
import { uploadsPage } from "./uploads.js";
import { webhooksPage } from "./webhooks.js";

const routes = [
  [/^\/$/, () => navigate("/sites", true)],
  [/^\/sites$/, sitesPage],
  [/^\/sites\/([\w-]+)$/, sitePage],
  [/^\/uploads$/, uploadsPage],
  [/^\/jobs$/, jobsPage],
  [/^\/jobs\/([\w-]+)$/, jobPage],
  [/^\/webhooks$/, webhooksPage],
];

let cleanup = null;
export let me = null;

export function navigate(path, replace = false) {
  if (replace) history.replaceState(null, "", path);
  else history.pushState(null, "", path);
  render();
}

function signInPage(view, reason) {
  const key = h("input", { type: "password", id: "api-key", name: "api-key", autocomplete: "off",
                           placeholder: "pq_…", required: true });
  const form = h("form", { onsubmit: async (e) => {
    e.preventDefault();
    session.set(key.value.trim());
    key.value = "";
    const ok = await checkKey();
    if (ok) render();
  } }, h("label", {}, "API key", key), h("button", { class: "primary", type: "submit" }, "Sign in"));
  view.replaceChildren(h("div", { class: "card signin" }, h("h1", {}, "Sign in to Pirqa"),
    h("p", { class: "muted" }, "Use an API key of your team (an operator makes one with ",
      h("code", {}, "pirqa admin create-key"), "). It stays in this tab only."), form));
  if (reason) flash(reason);
  key.focus();
}

async function checkKey() {
  try {
    me = await get("/v1/me");
    flash(null);
    return true;
  } catch (err) {
    session.clear();
    me = null;
    flash(err.status === 401 ? "That API key was not accepted (unknown, revoked or expired). " +
          "Check it, or ask an operator for a new one." : err.message);
    return false;
  }
}

async function render() {
  const view = document.getElementById("view");
  if (cleanup) { cleanup(); cleanup = null; }
  const nav = document.getElementById("nav");
  if (!session.key || (!me && !(await checkKey()))) {
    nav.hidden = true;
    signInPage(view);
    return;
  }
  nav.hidden = false;
  document.getElementById("who").textContent = `${me.team?.name ?? ""} · ${me.key?.role ?? ""}`;
  const path = location.pathname.replace(/\/+$/, "") || "/";
  for (const [re, page] of routes) {
    const m = path.match(re);
    if (m) {
      view.replaceChildren();
      const done = await guarded(() => page(view, ...m.slice(1)));
      if (typeof done === "function") cleanup = done;
      return;
    }
  }
  view.replaceChildren(h("h1", {}, "Not found"), h("p", {}, `No page at ${path}.`));
}

document.addEventListener("click", (e) => {
  const a = e.target.closest("a[data-link]");
  if (a && !e.metaKey && !e.ctrlKey && a.origin === location.origin) {
    e.preventDefault();
    navigate(a.pathname);
  }
});
window.addEventListener("popstate", render);
document.getElementById("signout").addEventListener("click", () => {
  session.clear();
  me = null;
  navigate("/sites", true);
});
render();
