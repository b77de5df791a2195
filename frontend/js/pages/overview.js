// Overview: one card per device with today's status, the last session and a sparkline.
import { get, items, qs } from "../api.js";
import { current, errorBox, fmtTime, h, loading, localStamp, mount, plot, statusBadge } from "../ui.js";
import { dailyStatus, sessionOperator, sessionTime, trendPoints } from "../model.js";
import { reviewQueue } from "./review.js";

const TRANSLATION_METRICS = ["max_rmse.lr_mm", "max_rmse.si_mm", "max_rmse.ap_mm"];

export async function overviewPage() {
  const devices = items(await get("devices")).filter((d) => d.active !== false);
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
  mount(
    h("h1", {}, "Devices"),
    h("div", { class: "panel row" }, h("label", {}, "Room", room), h("label", {}, "Kind", kind)),
    devices.length ? grid : h("p", { class: "muted" }, "No devices yet. Add one in Admin."),
    queue,
  );
  const gen = current();
  reviewQueue(devices).then((panel) => { if (gen === current()) queue.replaceChildren(panel); });
  await Promise.all(cards.map((c, i) => fillCard(c, devices[i], gen)));
}

function deviceCard(d) {
  return h("article", { class: "card", "data-device-id": d.id, "data-room": d.room ?? "", "data-kind": d.kind ?? "" },
    h("h2", {}, d.name),
    h("div", { class: "meta" }, [d.kind, d.vendor, d.model, d.room && `room ${d.room}`].filter(Boolean).join(" · ")),
    h("div", { class: "status-slot" }, loading("Loading status…")),
    h("div", { class: "meta last" }),
    h("div", { class: "spark", "aria-label": "Worst translational RMSE over the last 30 days (mm)" }),
    h("div", { class: "links" },
      h("a", { href: `#/run?device=${d.id}` }, "Run daily QA"),
      h("a", { href: `#/devices/${d.id}/trends` }, "Trends"),
      h("a", { href: `#/import?device=${d.id}` }, "Import")));
}

async function fillCard(card, d, gen) {
  const slot = card.querySelector(".status-slot");
  try {
    const sessions = items(await get(`sessions${qs({ device_id: d.id, status: "completed", limit: 1 })}`));
    const last = sessions[0] ?? null;
    const status = dailyStatus(d, last);
    if (gen !== current()) return;
    card.classList.add(status);
    card.dataset.status = status;
    slot.replaceChildren(statusBadge(status));
    card.querySelector(".last").replaceChildren(last
      ? h("span", {}, "Last: ", h("a", { href: `#/sessions/${last.id}` }, fmtTime(sessionTime(last))), ` by ${sessionOperator(last)}`)
      : "No completed session yet");
    await sparkline(card.querySelector(".spark"), d, gen);
  } catch (e) {
    if (gen === current()) slot.replaceChildren(errorBox(e));
  }
}

async function sparkline(el, d, gen) {
  const from = new Date(Date.now() - 30 * 86400000).toISOString();
  const series = await Promise.all(TRANSLATION_METRICS.map((m) => get(`devices/${d.id}/trends${qs({ metric: m, from })}`)));
  // Worst of LR/SI/AP per session.
  const worst = new Map();
  for (const s of series) {
    for (const p of trendPoints(s)) {
      const prev = worst.get(p.session_id);
      if (!prev || p.value > prev.value) worst.set(p.session_id, p);
    }
  }
  const pts = [...worst.values()].sort((a, b) => new Date(a.t) - new Date(b.t));
  if (gen !== current()) return;
  if (!pts.length) {
    el.replaceChildren(h("span", { class: "muted small" }, "No trend data"));
    return;
  }
  await plot(el, [{ x: pts.map((p) => localStamp(p.t)), y: pts.map((p) => p.value), type: "scatter", mode: "lines",
    line: { width: 1.5, color: "#1f6feb" }, hovertemplate: "%{x}<br>%{y:.3f} mm<extra></extra>" }],
  { margin: { l: 44, r: 4, t: 4, b: 4 }, height: 48, width: el.clientWidth || undefined, showlegend: false,
    xaxis: { visible: false }, yaxis: { title: { text: "" }, ticksuffix: " mm", nticks: 3, tickfont: { size: 9 } } },
  { staticPlot: false, displayModeBar: false });
}
