// Sessions: every session, including running, failed, aborted and interrupted ones,
// filtered by device, status, verdict, review state and dates. The filters live in the
// URL (#/sessions?device=1&status=failed&...), so a filtered list can be bookmarked,
// reloaded and sent to a colleague.
import { get, items, qs } from "../api.js";
import { current, errorBox, fmtTime, h, mount, sessionStatusBadge, statusBadge } from "../ui.js";
import { FINAL, sessionOperator } from "../model.js";
import { reviewBadge } from "./review.js";
import { ReviewState, SessionStatus, VerdictStatus } from "../vocab.js";

const PAGE = 50;
// Filters of the URL and the API parameter each one becomes.
const FILTERS = { device: "device_id", status: "status", verdict: "verdict", review: "review", from: "from", to: "to" };

const opt = (value, text, selected) => h("option", { value, selected: selected || undefined }, text);
const choice = (id, all, values, chosen, label = (v) => v) =>
  h("select", { id, name: id }, opt("", all), values.map((v) => opt(v, label(v), v === chosen)));

// A date (YYYY-MM-DD, local) as the start of that local day, in ISO form for the API.
const dayStart = (d, plusDays = 0) => {
  const [y, m, dd] = d.split("-").map(Number);
  return new Date(y, m - 1, dd + plusDays).toISOString();
};

export async function sessionsPage(q) {
  const ours = current(); // the navigation this render belongs to
  const devices = items(await get("devices?limit=500"));
  const byId = new Map(devices.map((d) => [d.id, d.name]));
  const device = h("select", { id: "f-device", name: "device" }, opt("", "All devices"),
    devices.map((d) => opt(d.id, d.name, String(d.id) === q.get("device"))));
  const status = choice("f-status", "Any status", SessionStatus, q.get("status"));
  const verdict = choice("f-verdict", "Any verdict", VerdictStatus, q.get("verdict"));
  const review = choice("f-review", "Any review state", ReviewState, q.get("review"));
  const from = h("input", { type: "date", id: "f-from", value: q.get("from") ?? "" });
  const to = h("input", { type: "date", id: "f-to", value: q.get("to") ?? "" });
  const fields = { device, status, verdict, review, from, to };
  const offset = Math.max(0, Number(q.get("offset")) || 0);

  // Changing a filter rewrites the URL; the router renders the page again from it.
  const go = (extra = {}) => {
    const p = {};
    for (const [k, el] of Object.entries(fields)) if (el.value) p[k] = el.value;
    window.location.hash = `#/sessions${qs({ ...p, ...extra })}`;
  };
  for (const el of Object.values(fields)) el.addEventListener("change", () => go());
  const clear = h("button", { type: "button", id: "f-clear", onclick: () => { window.location.hash = "#/sessions"; } }, "Clear filters");

  const params = { limit: PAGE, offset };
  for (const [k, api] of Object.entries(FILTERS)) {
    const v = q.get(k);
    if (!v) continue;
    params[api] = k === "from" ? dayStart(v) : k === "to" ? dayStart(v, 1) : v;  // "to" includes its day
  }
  const out = h("div", { id: "sessions-list" });
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(
    h("h1", {}, "Sessions"),
    h("form", { class: "panel row", id: "sessions-filters", onsubmit: (ev) => { ev.preventDefault(); go(); } },
      h("label", {}, "Device", device), h("label", {}, "Status", status), h("label", {}, "Verdict", verdict),
      h("label", {}, "Review", review), h("label", {}, "From", from), h("label", {}, "To", to), clear),
    out,
  );
  let page;
  try {
    page = await get(`sessions${qs(params)}`);
  } catch (e) {
    out.replaceChildren(errorBox(e));
    return;
  }
  const rows = items(page);
  const total = page.total ?? rows.length;
  const nav = h("p", { class: "row" },
    h("span", { id: "sessions-count" }, total ? `${offset + 1}–${offset + rows.length} of ${total}` : "No sessions match"),
    offset > 0 ? h("button", { type: "button", onclick: () => go({ offset: Math.max(0, offset - PAGE) || undefined }) }, "Newer") : null,
    offset + rows.length < total ? h("button", { type: "button", onclick: () => go({ offset: offset + PAGE }) }, "Older") : null);
  if (!rows.length) { out.replaceChildren(nav); return; }
  out.replaceChildren(nav, h("div", { class: "table-wrap" }, h("table", { id: "sessions-table" },
    h("thead", {}, h("tr", {}, ["Session", "Device", "Started", "Status", "Verdict", "Review", "Source", "By", "Reason"]
      .map((c) => h("th", { scope: "col" }, c)))),
    h("tbody", {}, rows.map((s) => h("tr", { "data-session-id": s.id, "data-status": s.status },
      h("td", {}, h("a", { href: !FINAL.has(s.status) ? `#/run?session=${s.id}` : `#/sessions/${s.id}` }, `#${s.id}`)),
      h("td", {}, byId.get(s.device_id) ?? `device ${s.device_id}`),
      h("td", {}, fmtTime(s.started_at ?? s.created_at)),
      h("td", {}, sessionStatusBadge(s.status)),
      h("td", {}, s.verdict ? statusBadge(s.verdict) : "—"),
      h("td", {}, s.review ? reviewBadge(s.review) : "—"),
      h("td", {}, s.source),
      h("td", {}, sessionOperator(s)),
      h("td", { class: "small" }, s.failure_reason ?? "")))))));
}
