// Device history: time series per metric with tolerance/action bands; click a point to open it.
import { get, qs } from "../api.js";
import { AXES, AXIS_LABEL, current, errorBox, fmtTime, h, loading, localDate, localStamp, mount, plot, statusBadge } from "../ui.js";
import { trendLevels, trendPoints } from "../model.js";

const SIX = AXES.map((a) => `max_rmse.${a}`);
const VERDICT_COLOR = { ok: "#1a7f37", tolerance: "#bf8700", action: "#cf222e" };
// Verdicts differ by shape as well as colour (as the ✔ ▲ ✖ badges do); lights off draws the
// shape open, lights unknown adds a dot.
const VERDICT_SHAPE = { ok: "circle", tolerance: "triangle-up", action: "x" };
const LIGHT_SUFFIX = { on: "", off: "-open", unknown: "-dot" };
const symbolOf = (verdict, lights) => `${VERDICT_SHAPE[verdict] ?? "square"}${LIGHT_SUFFIX[lights]}`;

export async function trendsPage(deviceId, q) {
  const device = await get(`devices/${deviceId}`);
  const metric = h("select", { id: "trend-metric" },
    h("option", { value: "six" }, "The six maximal RMSEs"),
    SIX.map((m) => h("option", { value: m }, `Max RMSE ${AXIS_LABEL[m.split(".")[1]]}`)),
    h("option", { value: "custom" }, "Other metric…"));
  const custom = h("input", { id: "trend-custom", "aria-label": "Metric name", placeholder: "e.g. table_i.lr5.si_mm", hidden: true });
  const from = h("input", { type: "date", id: "trend-from", value: q.get("from") ?? localDate(new Date(Date.now() - 60 * 86400000)) });
  const to = h("input", { type: "date", id: "trend-to", value: q.get("to") ?? localDate(new Date()) });
  const out = h("div", { id: "trend-plots" });
  const redraw = () => draw(deviceId, metric.value === "custom" ? [custom.value.trim()].filter(Boolean) : metric.value === "six" ? SIX : [metric.value], from.value, to.value, out);
  metric.addEventListener("change", () => { custom.hidden = metric.value !== "custom"; if (metric.value !== "custom") redraw(); });
  for (const el of [custom, from, to]) el.addEventListener("change", redraw);
  mount(
    h("h1", {}, `Trends · ${device.name}`),
    h("div", { class: "panel row" }, h("label", {}, "Metric", metric), custom, h("label", {}, "From", from), h("label", {}, "To", to),
      h("span", { class: "small muted" }, "Verdict by shape and colour: ● ok (green), ▲ tolerance (amber), ✖ action (red) · filled: room lights on, open: lights off · click a point to open its session")),
    out);
  await redraw();
}

async function draw(deviceId, metrics, from, to, out) {
  out.replaceChildren(loading());
  const gen = current();
  // The date inputs are local calendar days; the API wants instants.
  const since = from ? new Date(`${from}T00:00:00`).toISOString() : undefined;
  const until = to ? new Date(`${to}T23:59:59.999`).toISOString() : undefined;
  const query = (m) => qs({ metric: m, from: since, to: until });
  let answers;
  try {
    answers = await Promise.all(metrics.map((m) => get(`devices/${deviceId}/trends${query(m)}`)));
  } catch (e) {
    if (gen === current()) out.replaceChildren(errorBox(e));
    return;
  }
  if (gen !== current()) return;
  if (!metrics.length) { out.replaceChildren(h("p", { class: "muted" }, "Enter a metric name.")); return; }
  const divs = metrics.map((m) => h("div", { class: "plot trend-plot", "data-metric": m, "data-query": query(m), role: "img", "aria-label": `Trend of ${m}` }));
  out.replaceChildren(h("div", { class: metrics.length > 1 ? "cards" : "" }, divs.map((d) => h("div", { class: "panel" }, d))));
  if (metrics.length > 1) out.firstChild.style.gridTemplateColumns = "repeat(auto-fill, minmax(520px, 1fr))";
  out.append(sessionList(answers[0]));
  const range = from && to ? [`${from} 00:00:00`, `${to} 23:59:59`] : undefined;
  await Promise.all(answers.map((a, i) => drawOne(divs[i], metrics[i], a, range)));
}

// The same sessions as links, so that every point is reachable from the keyboard too.
function sessionList(answer) {
  const pts = trendPoints(answer).reverse();
  return h("details", { class: "panel", id: "trend-sessions" }, h("summary", {}, `${pts.length} sessions in this range (newest first)`),
    h("div", { class: "table-wrap" }, h("table", {},
      h("thead", {}, h("tr", {}, ["Session", "Date", "Verdict", "Room lights"].map((t) => h("th", {}, t)))),
      h("tbody", {}, pts.map((p) => h("tr", {}, h("td", {}, h("a", { href: `#/sessions/${p.session_id}` }, `#${p.session_id}`)),
        h("td", {}, fmtTime(p.t)), h("td", {}, statusBadge(p.verdict)), h("td", {}, p.lights)))))));
}

async function drawOne(el, metric, answer, range) {
  const pts = trendPoints(answer);
  const lv = trendLevels(answer);
  const axis = metric.split(".").pop();
  const unit = lv.unit || (axis.endsWith("_deg") ? "°" : "mm");
  const prefix = metric.slice(0, metric.length - axis.length - 1);
  const label = !AXIS_LABEL[axis] ? `${metric} (${unit})`
    : prefix === "max_rmse" ? `Max RMSE ${AXIS_LABEL[axis]}` : `${prefix} · ${AXIS_LABEL[axis]}`;
  if (!pts.length) {
    el.replaceChildren(h("p", { class: "muted" }, `${label}: no sessions in this range.`));
    return;
  }
  const groups = new Map();
  for (const p of pts) {
    const key = `${p.verdict ?? "none"}|${p.lights}`;
    if (!groups.has(key)) groups.set(key, []);
    groups.get(key).push(p);
  }
  const traces = [...groups.entries()].map(([key, ps]) => {
    const [verdict, lights] = key.split("|");
    return { type: "scatter", mode: "markers", name: `${verdict} · lights ${lights}`,
      x: ps.map((p) => localStamp(p.t)), y: ps.map((p) => p.value), customdata: ps.map((p) => p.session_id),
      marker: { color: VERDICT_COLOR[verdict] ?? "#6e7781", symbol: symbolOf(verdict, lights), size: 9, line: { width: 1.5, color: VERDICT_COLOR[verdict] ?? "#6e7781" } },
      hovertemplate: `session %{customdata}<br>%{x}<br>%{y:.3f} ${unit}<br>${verdict}, lights ${lights}<extra></extra>` };
  });
  const ymax = Math.max(...pts.map((p) => p.value), (lv.act ?? 0) * 1.3);
  const band = (y0, y1, color, name) => ({ type: "rect", xref: "paper", x0: 0, x1: 1, y0, y1, fillcolor: color, opacity: 0.18, line: { width: 0 }, layer: "below", name });
  const shapes = [];
  if (lv.tol !== null) shapes.push(band(0, lv.tol, "#1a7f37", "ok"));
  if (lv.tol !== null && lv.act !== null) shapes.push(band(lv.tol, lv.act, "#bf8700", "tolerance"));
  if (lv.act !== null) shapes.push(band(lv.act, ymax * 1.05, "#cf222e", "action"));
  const annotations = [];
  if (lv.tol !== null) annotations.push({ xref: "paper", x: 1, y: lv.tol, text: `tolerance ${lv.tol} ${unit}`, showarrow: false, xanchor: "right", yanchor: "bottom", font: { size: 10 } });
  if (lv.act !== null) annotations.push({ xref: "paper", x: 1, y: lv.act, text: `action ${lv.act} ${unit}`, showarrow: false, xanchor: "right", yanchor: "bottom", font: { size: 10 } });
  await plot(el, traces, {
    title: { text: label, font: { size: 14 } }, height: 320, shapes, annotations,
    xaxis: { title: { text: "Session date (local time)" }, type: "date", range },
    yaxis: { title: { text: label }, rangemode: "tozero", range: [0, ymax * 1.05] },
    legend: { orientation: "h", y: -0.3 }, margin: { l: 60, r: 10, t: 36, b: 60 },
  });
  el.dataset.points = String(pts.length);
  el.dataset.bands = String(shapes.length);
  el.on("plotly_click", (ev) => {
    const id = ev.points?.[0]?.customdata;
    if (id !== undefined) window.location.hash = `#/sessions/${id}`;
  });
}
