// Webhooks: the team's URLs, their signing secret (shown once) and their deliveries.
import { all, del, get, post } from "./api.js";
import { flash, guarded, h, when } from "./dom.js";
import { navigate } from "./main.js";

export async function webhooksPage(view) {
  const hooks = await all("/v1/webhooks");
  const url = h("input", { id: "webhook-url", type: "url", required: true, size: 40,
                           placeholder: "https://example.org/pirqa-hook" });
  const form = h("form", { class: "inline", onsubmit: (e) => {
    e.preventDefault();
    guarded(async () => {
      const hook = await post("/v1/webhooks", { url: url.value });
      await navigate("/webhooks", true);
      flash(`Webhook added. Its signing secret (shown only now): ${hook.secret}`, "info");
    });
  } }, h("label", {}, "URL", url), h("button", { class: "primary", type: "submit" }, "Add webhook"));
  view.append(h("h1", {}, "Webhooks"),
    h("p", { class: "muted" }, "Each job that ends is POSTed as JSON to these URLs, signed with ",
      h("code", {}, "X-Pirqa-Signature: t=<time>,v1=<HMAC-SHA256>"), ", and retried with back-off until the receiver answers 2xx."),
    form);
  for (const hook of hooks) {
    const deliveries = (await get(`/v1/webhooks/${hook.id}/deliveries?limit=50`)).items;
    view.append(h("div", { class: "card", dataset: { webhook: hook.id } },
      h("div", { class: "toolbar" }, h("b", {}, hook.url), h("span", { class: "muted" }, `since ${when(hook.created_at)}`),
        h("button", { class: "danger", onclick: () => guarded(async () => {
          if (!confirm(`Delete the webhook ${hook.url}?`)) return;
          await del(`/v1/webhooks/${hook.id}`);
          navigate("/webhooks", true);
        }) }, "Delete")),
      deliveries.length ? h("table", {}, h("tr", {}, h("th", {}, "Job"), h("th", {}, "Event"),
        h("th", {}, "State"), h("th", {}, "Tries"), h("th", {}, "Last answer"), h("th", {}, "Created")),
      deliveries.map((d) => h("tr", {},
        h("td", {}, h("a", { href: `/jobs/${d.job_id}`, "data-link": true, class: "mono" }, d.job_id.slice(0, 8))),
        h("td", {}, d.event), h("td", { class: `state ${d.state === "delivered" ? "succeeded" : d.state === "failed" ? "failed" : "running"}` }, d.state),
        h("td", {}, d.attempts), h("td", { class: "error-text" }, d.last_error ?? (d.last_status ?? "")),
        h("td", {}, when(d.created_at)))))
        : h("p", { class: "muted" }, "No deliveries yet.")));
  }
}
