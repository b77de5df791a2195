// Overview: a summary line, then one card per device with today's status, its last
// verdict, what is due, a running session and a sparkline. One request (GET /overview)
// brings every card's data; due dates are the server's (GET /due), never computed here.
// The sparklines are a few lines of SVG, not plotly.js: a 48-px line needs no axes or
// zoom, and the overview, the page opened most, then loads no plotting library at all.
import { get, items, qs } from "../api.js";
import { current, errorBox, fmtNum, fmtTime, h, loading, mount, statusBadge } from "../ui.js";
import { sessionOperator, sessionTime, sessionVerdict, trendPoints } from "../model.js";
import { reviewQueue } from "./review.js";

export async function overviewPage() {
  const ours = current(); // the navigation this render belongs to
  // The review queue is asked for beside the cards, not after them.
  const queueP = get(`sessions${qs({ review: "unreviewed", limit: 10 })}`);
  queueP.catch(() => {}); // the queue's panel shows a failure
  const answer = await get(`overview${qs({ days: 30 })}`);
  const entries = items(answer).filter((e) => e.device.active !== false);
  const devices = entries.map((e) => e.device);
  const rooms = [...new Set(devices.map((d) => d.room).filter(Boolean))].sort();
  const kinds = [...new Set(devices.map((d) => d.kind).filter(Boolean))].sort();
  const room = h("select", { id: "filter-room" }, h("option", { value: "" }, "All rooms"),
    rooms.map((r) => h("option", { value: r }, r)));
  const kind = h("select", { id: "filter-kind" }, h("option", { value: "" }, "All kinds"),
    kinds.map((k) => h("option", { value: k }, k === "ir" ? "ir (infrared)" : k)));
  const grid = h("div", { class: "cards", id: "device-cards" });
  const cards = devices.map((d) => deviceCard(d));
  const applyFilter = () => {
    for (const c of cards) {
      const show = (!room.value || c.dataset.room === room.value) && (!kind.value || c.dataset.kind === kind.value);
      c.hidden = !show;
    }
  };
  room.addEventListener("change", applyFilter);
  kind.addEventListener("change", applyFilter);
  grid.append(...cards);
  const queue = h("div", { id: "review-queue-slot" });
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(
    h("h1", {}, "Devices"),
    summaryLine(answer.summary),
    h("div", { class: "panel row" }, h("label", {}, "Room", room), h("label", {}, "Kind", kind)),
    devices.length ? grid : h("p", { class: "muted" }, "No devices yet. Add one in Admin."),
    queue,
  );
  const gen = current();
  reviewQueue(devices, queueP).then((panel) => { if (gen === current()) queue.replaceChildren(panel); });
  for (const [i, c] of cards.entries()) fillCard(c, entries[i], gen);
}

// "2 overdue · 1 action · 3 unreviewed": what needs attention, each part a link.
function summaryLine(sum) {
  if (!sum) return null;
  const parts = [
    ["overdue", sum.overdue, "overdue", "#/sessions"],
    ["due", sum.due, "due today", "#/sessions"],
    ["action", sum.action, "action", "#/sessions?verdict=action"],
    ["tolerance", sum.tolerance, "tolerance", "#/sessions?verdict=tolerance"],
    ["running", sum.running, "running", "#/sessions?status=running"],
    ["unreviewed", sum.unreviewed, "unreviewed", "#/sessions?review=unreviewed"],
  ].filter(([key, n]) => n || key === "overdue" || key === "unreviewed");
  const out = h("p", { class: "panel", id: "overview-summary", role: "status" });
  parts.forEach(([key, n, word, href], i) => {
    if (i) out.append(" · ");
    out.append(h("a", { href, "data-summary": key }, h("strong", {}, String(n)), ` ${word}`));
  });
  return out;
}

// Today's status of a card: overdue, else today's verdict, else not done today.
function todayStatus(entry) {
  if (entry.due_status === "overdue") return "overdue";
  if (entry.done_today) return sessionVerdict(entry.last_completed) ?? "none";
  return "pending";
}

function dueText(entry) {
  const due = (entry.due ?? []).filter((x) => x.status !== "upcoming");
  const next = [...(entry.due ?? [])].sort((a, b) => a.due_date.localeCompare(b.due_date))[0];
  const label = (x) => `${x.name || x.kind}${x.protocol_name ? ` (${x.protocol_name})` : ""}`;
  if (due.length) {
    return due.map((x) => x.status === "overdue"
      ? `${label(x)}: overdue since ${x.window_end}`
      : `${label(x)}: due${x.window_end !== x.due_date ? ` until ${x.window_end}` : " today"}`).join(" · ");
  }
  return next ? `Next: ${label(next)} on ${next.due_date}` : "No schedule";
}

function deviceCard(d) {
  return h("article", { class: "card", "data-device-id": d.id, "data-room": d.room ?? "", "data-kind": d.kind ?? "" },
    h("h2", {}, d.name),
    h("div", { class: "meta" }, [d.kind, d.vendor, d.model, d.room && `room ${d.room}`].filter(Boolean).join(" · ")),
    h("div", { class: "status-slot" }, loading("Loading status…")),
    h("div", { class: "meta due" }),
    h("div", { class: "meta last" }),
    h("div", { class: "meta running" }),
    h("div", { class: "spark", "aria-label": "Worst translational RMSE over the last 30 days (mm)" }),
    h("div", { class: "links" },
      h("a", { href: `#/run?device=${d.id}` }, "Run daily QA"),
      h("a", { href: `#/devices/${d.id}/trends` }, "Trends"),
      h("a", { href: `#/devices/${d.id}/schedules`, class: "schedules-link" }, "Schedules"),
      h("a", { href: `#/import?device=${d.id}` }, "Import")));
}

function fillCard(card, entry, gen) {
  const slot = card.querySelector(".status-slot");
  const d = entry.device;
  try {
    const last = entry.last_completed ?? null;
    const status = todayStatus(entry);
    if (gen !== current()) return;
    card.classList.add(status);
    card.dataset.status = status;
    card.dataset.due = entry.due_status ?? "";
    slot.replaceChildren(statusBadge(status));
    card.querySelector(".due").replaceChildren(dueText(entry));
    // The last verdict stays visible when today's QA is not done yet.
    const verdict = sessionVerdict(last);
    card.querySelector(".last").replaceChildren(last
      ? h("span", {}, "Last: ", h("a", { href: `#/sessions/${last.id}` }, fmtTime(sessionTime(last))), ` by ${sessionOperator(last)} `,
        h("span", { class: `verdict-word ${verdict ?? "none"}`, "data-last-verdict": verdict ?? "" }, `(${verdict ?? "not judged"})`))
      : "No completed session yet");
    const run = entry.running;
    card.querySelector(".running").replaceChildren(run
      ? h("a", { href: `#/run?session=${run.id}`, "data-running": run.id }, `Session ${run.id} is ${run.status}…`)
      : "");
    sparkline(card.querySelector(".spark"), entry);
  } catch (e) {
    if (gen === current()) slot.replaceChildren(errorBox(e));
  }
}

// The SVG namespace, as the HTML parser gives it to an <svg> (no other host is named here).
let svgNs = null;
function svg(tag, attrs, ...children) {
  if (!svgNs) { const probe = document.createElement("div"); probe.innerHTML = "<svg></svg>"; svgNs = probe.firstChild.namespaceURI; }
  const el = document.createElementNS(svgNs, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  el.append(...children);
  return el;
}

// The worst translational RMSE per session, oldest first (the server's), as a line scaled
// to its own range, with that range in mm beside it. Each session is a strip that names its
// date and value on hover.
function sparkline(el, entry) {
  const pts = trendPoints({ points: entry.spark ?? [] });
  if (!pts.length) {
    el.replaceChildren(h("span", { class: "muted small" }, "No trend data"));
    return;
  }
  const W = 100;
  const H = 40;
  const ys = pts.map((p) => p.value);
  const lo = Math.min(...ys);
  const hi = Math.max(...ys);
  const span = hi - lo || Math.abs(hi) || 1;
  const x = (i) => (pts.length === 1 ? W / 2 : (i / (pts.length - 1)) * W);
  const y = (v) => (H - 4 - ((v - lo) / span) * (H - 8)).toFixed(2);
  const line = pts.length === 1 ? `0,${y(pts[0].value)} ${W},${y(pts[0].value)}` : pts.map((p, i) => `${x(i).toFixed(2)},${y(p.value)}`).join(" ");
  const step = W / pts.length;
  const strips = pts.map((p, i) => svg("rect", { x: Math.max(0, x(i) - step / 2).toFixed(2), y: 0, width: step.toFixed(2), height: H, fill: "transparent" },
    svg("title", {}, `${fmtTime(p.t)}: ${fmtNum(p.value)} mm (session ${p.session_id})`)));
  el.dataset.points = String(pts.length);
  el.replaceChildren(
    h("div", { class: "spark-axis", "aria-hidden": "true" }, h("span", {}, `${fmtNum(hi, 2)} mm`), h("span", {}, `${fmtNum(lo, 2)} mm`)),
    svg("svg", { viewBox: `0 0 ${W} ${H}`, preserveAspectRatio: "none", role: "img",
      "aria-label": `${pts.length} sessions, ${fmtNum(lo)} to ${fmtNum(hi)} mm, last ${fmtNum(ys[ys.length - 1])} mm` },
    svg("polyline", { points: line, fill: "none", stroke: "#1f6feb", "stroke-width": 1.5, "vector-effect": "non-scaling-stroke", "stroke-linejoin": "round" }),
    ...strips));
}
