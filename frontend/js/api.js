// Thin client for /api/v1. Every failure becomes an ApiError carrying the server's message.
export const API = "/api/v1";

export class ApiError extends Error {
  constructor(message, status) {
    super(message);
    this.status = status;
  }
}

// Every error the API sends is {"detail": "...", "code": "..."} (docs/api.md); anything
// else (a proxy's HTML page, an empty body) falls back to the HTTP status text.
function messageOf(body, fallback) {
  return typeof body?.detail === "string" ? body.detail : fallback;
}

export async function request(method, path, { json, form, headers = {} } = {}) {
  const opts = { method, headers: { Accept: "application/json", ...headers }, credentials: "same-origin" };
  if (json !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(json);
  } else if (form !== undefined) {
    opts.body = form;
  }
  let res;
  try {
    res = await fetch(path.startsWith("/") ? path : `${API}/${path}`, opts);
  } catch (e) {
    throw new ApiError(`cannot reach the server: ${e.message}`, 0);
  }
  const text = await res.text();
  let body = null;
  if (text) {
    try { body = JSON.parse(text); } catch { body = text; }
  }
  if (!res.ok) {
    throw new ApiError(`${messageOf(body, typeof body === "string" && body ? body : res.statusText)} (HTTP ${res.status})`, res.status);
  }
  return body;
}

export const get = (p) => request("GET", p);
export const post = (p, json) => request("POST", p, { json });
export const put = (p, json) => request("PUT", p, { json });
export const patch = (p, json) => request("PATCH", p, { json });
export const del = (p) => request("DELETE", p);

// Lists come bare or as a Page: {items: [...], total, limit, offset}.
export const items = (x) => (Array.isArray(x) ? x : x.items);

export function qs(params) {
  const u = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) if (v !== undefined && v !== null && v !== "") u.set(k, v);
  const s = u.toString();
  return s ? `?${s}` : "";
}
