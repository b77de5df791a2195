// Overview: one card per device with today's status, the last session and a sparkline.
// One request (GET /overview) brings every card's data.
import { get, items, qs } from "../api.js";
import { current, errorBox, fmtTime, h, loading, localStamp, mount, plot, statusBadge } from "../ui.js";
import { dailyStatus, sessionOperator, sessionTime, trendPoints } from "../model.js";
import { reviewQueue } from "./review.js";

export async function overviewPage() {
  const entries = items(await get(`overview${qs({ days: 30 })}`)).filter((e) => e.device.active !== false);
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
  mount(
    h("h1", {}, "Devices"),
    h("div", { class: "panel row" }, h("label", {}, "Room", room), h("label", {}, "Kind", kind)),
    devices.length ? grid : h("p", { class: "muted" }, "No devices yet. Add one in Admin."),
    queue,
  );
  const gen = current();
  reviewQueue(devices).then((panel) => { if (gen === current()) queue.replaceChildren(panel); });
  await Promise.all(cards.map((c, i) => fillCard(c, entries[i], gen)));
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

async function fillCard(card, entry, gen) {
  const slot = card.querySelector(".status-slot");
  const d = entry.device;
  try {
    const last = entry.last_completed ?? null;
    const status = dailyStatus(d, last);
    if (gen !== current()) return;
    card.classList.add(status);
    card.dataset.status = status;
    slot.replaceChildren(statusBadge(status));
    card.querySelector(".last").replaceChildren(last
      ? h("span", {}, "Last: ", h("a", { href: `#/sessions/${last.id}` }, fmtTime(sessionTime(last))), ` by ${sessionOperator(last)}`)
      : "No completed session yet");
    await sparkline(card.querySelector(".spark"), entry, gen);
  } catch (e) {
    if (gen === current()) slot.replaceChildren(errorBox(e));
  }
}

async function sparkline(el, entry, gen) {
  // The server sends the worst of LR/SI/AP per session, oldest first.
  const pts = trendPoints({ points: entry.spark ?? [] });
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
