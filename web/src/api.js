// The /v1 API from the browser. The key lives in sessionStorage only and travels in the
// Authorization header; it is never put in a URL, a log line or an error message.
const KEY = "pirqa.key";

export class ApiError extends Error {
  constructor(status, message, body) {
    super(message);
    this.status = status;
    this.body = body;
  }
}

export const session = {
  get key() { return sessionStorage.getItem(KEY); },
  set(key) { sessionStorage.setItem(KEY, key); },
  clear() { sessionStorage.removeItem(KEY); },
};

function headers(extra = {}) {
  const h = { ...extra };
  if (session.key) h.Authorization = `Bearer ${session.key}`;
  return h;
}

async function errorOf(response) {
  let body = null;
  try { body = await response.json(); } catch { /* not JSON */ }
  const message = body?.error?.message || `${response.status} ${response.statusText}`;
  if (response.status === 401) {
    return new ApiError(401, `The API key was refused: ${message}`, body);
  }
  return new ApiError(response.status, message, body);
}

export async function api(method, path, { json, body, signal, headers: extra } = {}) {
  const init = { method, headers: headers(extra), signal };
  if (json !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(json);
  } else if (body !== undefined) {
    init.body = body;
  }
  const response = await fetch(path, init);
  if (!response.ok) throw await errorOf(response);
  if (response.status === 204) return null;
  const type = response.headers.get("content-type") || "";
  return type.includes("application/json") ? response.json() : response;
}

export const get = (path, opts) => api("GET", path, opts);
export const post = (path, json, opts = {}) => api("POST", path, { ...opts, json });
export const del = (path) => api("DELETE", path);

// Every item of a list endpoint. Each answer is one page, {items, total, next}; `next` is the
// path of the following page (null on the last), so follow it to the end.
export async function all(path) {
  const items = [];
  for (let url = path; url; ) {
    const page = await get(url);
    items.push(...page.items);
    url = page.next;
  }
  return items;
}

// Server-sent events over fetch (EventSource cannot send an Authorization header).
// Calls onEvent(name, data) for each event; reconnects after `retry` ms until stopped.
export function events(path, onEvent, { onError } = {}) {
  let stopped = false;
  let controller = null;
  let retry = 2000;
  (async function loop() {
    while (!stopped) {
      controller = new AbortController();
      try {
        const response = await fetch(path, { headers: headers({ Accept: "text/event-stream" }),
                                              signal: controller.signal });
        if (!response.ok) throw await errorOf(response);
        const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
        let buffer = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buffer += value;
          let cut;
          while ((cut = buffer.indexOf("\n\n")) >= 0) {
            const block = buffer.slice(0, cut);
            buffer = buffer.slice(cut + 2);
            let name = "message";
            const data = [];
            for (const line of block.split("\n")) {
              if (line.startsWith("event:")) name = line.slice(6).trim();
              else if (line.startsWith("data:")) data.push(line.slice(5).trimStart());
              else if (line.startsWith("retry:")) retry = Number(line.slice(6)) || retry;
            }
            if (data.length) onEvent(name, JSON.parse(data.join("\n")));
          }
        }
      } catch (err) {
        if (stopped || err.name === "AbortError") return;
        if (onError) onError(err);
        if (err.status === 401) return;
      }
      if (!stopped) await new Promise((r) => setTimeout(r, retry));
    }
  })();
  return () => { stopped = true; controller?.abort(); };
}
