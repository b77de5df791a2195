// Device history: time series per metric with tolerance/action bands, the SPC baseline and
// control limits, and the server's drift flags; click a point to open its session.
import { API, get, items, qs } from "../api.js";
import { AXES, AXIS_LABEL, current, drawInTurn, errorBox, fmtNum, fmtTime, h, loadPlotly, loading, localDate, localStamp, mount, plot, statusBadge } from "../ui.js";
import { lightsOf, trendLevels } from "../model.js";

const SIX = AXES.map((a) => `max_rmse.${a}`);
const STATUS_COLOR = { ok: "#1a7f37", tolerance: "#bf8700", action: "#cf222e", none: "#6e7781" };
const DRIFT_COLOR = "#8250df";
// Statuses differ by shape as well as colour (as the ✔ ▲ ✖ badges do); lights off draws the
// shape open, lights unknown adds a dot.
const STATUS_SHAPE = { ok: "circle", tolerance: "triangle-up", action: "x" };
const LIGHT_SUFFIX = { on: "", off: "-open", unknown: "-dot" };
const symbolOf = (status, lights) => `${STATUS_SHAPE[status] ?? "square"}${LIGHT_SUFFIX[lights]}`;

// The trend answer's points, with a value. A point is coloured by the status of the metric
// shown (`status`), not by the session's overall verdict.
const pointsOf = (answer) => (answer?.points ?? []).filter((p) => p.value !== null).map((p) => ({
  session_id: p.session_id, t: p.at, value: p.value, status: p.status ?? "none", verdict: p.verdict,
  lights: lightsOf(p), drift: p.drift, rules: p.drift_rules ?? [], in_baseline: p.in_baseline,
}));

// The filters, as the address gives them: the form's inputs, and what they ask for.
function filters(q) {
  const wanted = q.get("metric");
  const metric = h("select", { id: "trend-metric" },
    h("option", { value: "six" }, "The six maximal RMSEs"),
    SIX.map((m) => h("option", { value: m }, `Max RMSE ${AXIS_LABEL[m.split(".")[1]]}`)),
    h("option", { value: "custom" }, "Other metric…"));
  const custom = h("input", { id: "trend-custom", "aria-label": "Metric name", list: "trend-metric-names", placeholder: "e.g. table_i.lr5.si_mm", hidden: true, size: 28 });
  if (wanted && wanted !== "six") {
    if (SIX.includes(wanted)) metric.value = wanted;
    else { metric.value = "custom"; custom.value = wanted; custom.hidden = false; }
  }
  const from = h("input", { type: "date", id: "trend-from", value: q.get("from") ?? localDate(new Date(Date.now() - 60 * 86400000)) });
  const to = h("input", { type: "date", id: "trend-to", value: q.get("to") ?? localDate(new Date()) });
  const baseN = h("input", { type: "number", id: "trend-baseline-n", min: 2, max: 500, step: 1, value: q.get("baseline_n") ?? 20, style: "width: 5em" });
  const baseIds = h("input", { id: "trend-baseline-sessions", placeholder: "e.g. 12, 13, 15", value: q.get("baseline_sessions") ?? "", size: 16 });
  const chosen = () => {
    if (metric.value === "custom") return [custom.value.trim()].filter(Boolean);
    return metric.value === "six" ? SIX : [metric.value];
  };
  const baseline = () => {
    const ids = baseIds.value.split(/[\s,;]+/).filter(Boolean);
    if (ids.length) return { baseline_sessions: ids };
    const n = Math.round(Number(baseN.value));
    return Number.isFinite(n) && n >= 2 ? { baseline_n: n } : {};
  };
  return { metric, custom, from, to, baseN, baseIds, chosen, baseline };
}

// The page's first requests: the charts' answers depend only on the address, and are asked
// for beside the device, the picker's list and the metric names. The device is one of the
// picker's list (asked for on its own only beyond its first page).
function firstRequests(deviceId, f) {
  const listP = get("devices").then(items);
  const meta = Promise.all([
    listP.then((list) => list.find((d) => String(d.id) === String(deviceId)) ?? get(`devices/${deviceId}`)),
    listP, get(`devices/${deviceId}/trend-metrics`).catch(() => ({ metrics: [], pose_ids: [] })),
  ]);
  const first = fetchTrends(deviceId, f.chosen(), f.from.value, f.to.value, f.baseline());
  meta.catch(() => {}); // the page reports a failure when it reads them
  first.catch(() => {}); // draw() shows a failure in place
  return { meta, first };
}

// A link straight to a device's trends: the shell asks for the page's data while it checks
// the sign-in (app.js), and the page takes those answers if it opens at once for the same
// address; the shell drops them when nobody is signed in.
let early = null;
export function prefetchTrends(deviceId, q) {
  early = { key: `${deviceId}?${q}`, at: Date.now(), ...firstRequests(deviceId, filters(q)) };
}
export function dropPrefetch() { early = null; }
function takePrefetch(deviceId, q) {
  const e = early;
  early = null;
  return e && e.key === `${deviceId}?${q}` && Date.now() - e.at < 10_000 ? e : null;
}

export async function trendsPage(deviceId, q) {
  const ours = current(); // the navigation this render belongs to
  // plotly.js first: evaluating it is the longest wait (the shell may have started it).
  loadPlotly().catch(() => {}); // a plot reports a failure
  const f = filters(q);
  const { metric, custom, from, to, baseN, baseIds, chosen, baseline } = f;
  const { meta, first } = takePrefetch(deviceId, q) ?? firstRequests(deviceId, f);
  const out = h("div", { id: "trend-plots" });
  // The filters live in the URL (without a new history entry), so a reload or a shared
  // link shows the same charts.
  const remember = () => {
    const p = new URLSearchParams();
    const m = metric.value === "custom" ? custom.value.trim() : metric.value;
    if (m && m !== "six") p.set("metric", m);
    for (const [k, el] of [["from", from], ["to", to]]) if (el.value) p.set(k, el.value);
    if (baseIds.value.trim()) p.set("baseline_sessions", baseIds.value.trim());
    else if (baseN.value) p.set("baseline_n", baseN.value);
    history.replaceState(history.state, "", `#/devices/${deviceId}/trends?${p}`);
  };
  const redraw = (answers) => draw(deviceId, chosen(), from.value, to.value, baseline(), out, answers);
  const [device, devices, names] = await meta;
  const keep = () => { const p = new URLSearchParams(q); p.delete("device"); return p.toString(); };
  const picker = h("select", { id: "trend-device", "aria-label": "Device" },
    devices.map((d) => h("option", { value: d.id, selected: d.id === device.id || undefined }, d.name)));
  picker.addEventListener("change", () => { window.location.hash = `#/devices/${picker.value}/trends${keep() ? `?${keep()}` : ""}`; });
  const list = h("datalist", { id: "trend-metric-names" },
    names.metrics.map((m) => h("option", { value: m })),
    names.pose_ids.flatMap((p) => AXES.map((a) => h("option", { value: `pose.${p}.rmse.${a}` }))));
  const changed = () => { remember(); return redraw(); };
  metric.addEventListener("change", () => { custom.hidden = metric.value !== "custom"; if (metric.value !== "custom") changed(); });
  for (const el of [custom, from, to, baseN, baseIds]) el.addEventListener("change", changed);
  // Built when first opened, like the session list: a hundred buttons nobody sees at first.
  const nameList = h("details", { class: "small", id: "trend-metric-list" },
    h("summary", {}, `Metric names (${names.metrics.length}, plus pose.<id>.rmse.<axis> and pose.<id>.error.<axis> for ${names.pose_ids.length} poses)`));
  nameList.addEventListener("toggle", () => {
    if (!nameList.open || nameList.querySelector("ul")) return;
    nameList.append(h("ul", { class: "small" }, names.metrics.map((m) => h("li", {}, h("button", { type: "button", class: "link", "data-metric": m,
      onclick: () => { metric.value = "custom"; custom.hidden = false; custom.value = m; changed(); } }, m)))));
  });
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(
    h("h1", {}, `Trends · ${device.name}`),
    h("div", { class: "panel row" }, h("label", {}, "Device", picker), h("label", {}, "Metric", metric), custom, list,
      h("label", {}, "From", from), h("label", {}, "To", to)),
    h("div", { class: "panel row" },
      h("label", {}, "Baseline: first N sessions", baseN),
      h("label", {}, "or these sessions", baseIds),
      h("span", { class: "small muted" }, "Drift (◯ purple ring) is flagged by Shewhart 3σ, EWMA (λ 0.2, 3σ) or CUSUM (k 0.5σ, h 4σ) against the baseline's mean and moving-range σ; the dashed lines are the baseline mean and its 3σ limits.")),
    h("p", { class: "small muted", id: "trend-key" }, "Key, the status of the metric shown by shape and colour: ● ok (green), ▲ tolerance (amber), ✖ action (red) · filled: room lights on, open: lights off, with a dot: lights not recorded · ◯ purple ring: drift flagged · shaded bands: ok, tolerance and action levels · click a point to open its session"),
    nameList, out);
  await redraw(first);
}

// The query of one metric's trend: the date inputs are local calendar days; the API wants instants.
function trendQuery(m, from, to, baseline) {
  const since = from ? new Date(`${from}T00:00:00`).toISOString() : undefined;
  const until = to ? new Date(`${to}T23:59:59.999`).toISOString() : undefined;
  const base = qs({ metric: m, from: since, to: until, baseline_n: baseline.baseline_n });
  const extra = (baseline.baseline_sessions ?? []).map((id) => `baseline_sessions=${encodeURIComponent(id)}`).join("&");
  return extra ? `${base}${base ? "&" : "?"}${extra}` : base;
}

// Several metrics in one request (the batch route answers each as /trends does).
function fetchTrends(deviceId, metrics, from, to, baseline) {
  if (metrics.length === 1) return get(`devices/${deviceId}/trends${trendQuery(metrics[0], from, to, baseline)}`).then((a) => [a]);
  const rest = trendQuery(metrics[0], from, to, baseline).replace(/^\?metric=[^&]*/, "");
  const names = metrics.map((m) => `metric=${encodeURIComponent(m)}`).join("&");
  return get(`devices/${deviceId}/trends/batch?${names}${rest}`).then((b) => b.trends);
}

// ``prefetched``: the answers for these very arguments, asked for earlier.
async function draw(deviceId, metrics, from, to, baseline, out, prefetched) {
  out.replaceChildren(loading());
  const gen = current();
  if (!metrics.length) { out.replaceChildren(h("p", { class: "muted" }, "Enter a metric name.")); return; }
  const query = (m) => trendQuery(m, from, to, baseline);
  let answers;
  try {
    answers = await (prefetched ?? fetchTrends(deviceId, metrics, from, to, baseline));
  } catch (e) {
    if (gen === current()) out.replaceChildren(errorBox(e));
    return;
  }
  if (gen !== current()) return;
  const divs = metrics.map((m) => h("div", { class: "plot trend-plot", "data-metric": m, "data-query": query(m), role: "img", "aria-label": `Trend of ${m}` }));
  // The title and the key are HTML beside the chart, not plotly's: a plotly title and
  // legend are measured and laid out on every draw, a third of a chart's first draw.
  const panels = metrics.map((m, i) => h("div", { class: "panel" }, h("h3", { class: "trend-title" }, labelOf(m, answers[i])), divs[i], driftNote(answers[i], m),
    h("a", { class: "button small trend-csv", href: `${API}/devices/${deviceId}/trends.csv${query(m)}`, download: "", "data-metric": m }, "CSV")));
  out.replaceChildren(driftSummary(answers, metrics), h("div", { class: metrics.length > 1 ? "cards" : "" }, panels));
  if (metrics.length > 1) out.children[1].style.gridTemplateColumns = "repeat(auto-fill, minmax(min(520px, 100%), 1fr))";
  out.append(sessionList(answers[0]));
  const range = from && to ? [`${from} 00:00:00`, `${to} 23:59:59`] : undefined;
  await drawInTurn(answers.map((a, i) => [divs[i], () => drawOne(divs[i], metrics[i], a, range)]));
}

// One line above the charts: which metrics drift, since which session. Hospital systems
// read the same flags from the API (`points[].drift`).
function driftSummary(answers, metrics) {
  const drifting = answers.map((a, i) => [metrics[i], a]).filter(([, a]) => a.first_drift_session_id);
  if (!drifting.length) return h("p", { class: "notice", id: "trend-drift", "data-drift": "none" }, "No drift flagged against the baseline in this range.");
  return h("div", { class: "error", id: "trend-drift", role: "status", "data-drift": drifting.map(([m]) => m).join(" ") },
    h("strong", {}, "Drift flagged: "),
    drifting.map(([m, a], i) => [i ? "; " : "", `${m} since `,
      h("a", { href: `#/sessions/${a.first_drift_session_id}` }, `session ${a.first_drift_session_id}`),
      ` (${a.n_drift} flagged point${a.n_drift === 1 ? "" : "s"})`]).flat(),
    " — investigate before the tolerance is reached.");
}

function driftNote(answer, metric) {
  const b = answer.baseline;
  const cl = answer.control_limits;
  const unit = trendLevels(answer).unit;
  const text = !b?.complete
    ? `Baseline incomplete: ${b?.n ?? 0} of ${b?.n_requested} sessions with a value; no drift assessment yet.`
    : `Baseline ${b.kind === "sessions" ? "of the chosen" : "of the first"} ${b.n} sessions (${fmtTime(b.from)} – ${fmtTime(b.to)}): mean ${fmtNum(cl.center)} ${unit}, σ ${fmtNum(cl.sigma, 4)} ${unit}, limits ${fmtNum(cl.lcl)} – ${fmtNum(cl.ucl)} ${unit}.`;
  return h("p", { class: "small muted drift-note", "data-metric": metric, "data-first-drift": answer.first_drift_session_id ?? "" }, text);
}

// The same sessions as links, so that every point is reachable from the keyboard too. The
// list starts closed, so its table is built when it is first opened, not before the charts.
function sessionList(answer) {
  const pts = pointsOf(answer).reverse();
  const details = h("details", { class: "panel", id: "trend-sessions" }, h("summary", {}, `${pts.length} sessions in this range (newest first)`));
  details.addEventListener("toggle", () => { if (details.open && !details.querySelector("table")) details.append(sessionTable(answer, pts)); });
  return details;
}

function sessionTable(answer, pts) {
  return h("div", { class: "table-wrap" }, h("table", {},
    h("thead", {}, h("tr", {}, ["Session", "Date", `Status of ${answer.metric}`, "Verdict", "Drift", "Room lights"].map((t) => h("th", {}, t)))),
    h("tbody", {}, pts.map((p) => h("tr", { "data-drift": String(p.drift) }, h("td", {}, h("a", { href: `#/sessions/${p.session_id}` }, `#${p.session_id}`)),
      h("td", {}, fmtTime(p.t)), h("td", {}, statusBadge(p.status)), h("td", {}, statusBadge(p.verdict)),
      h("td", {}, p.in_baseline ? "baseline" : p.drift ? `flagged (${p.rules.join(", ")})` : p.drift === false ? "—" : "not assessed"),
      h("td", {}, p.lights))))));
}

// The y range: the data and the control limits, with a margin; never the action level alone.
export function yRange(values, limits) {
  const ys = [...values, ...(limits ? [limits.lcl, limits.ucl] : [])].filter(Number.isFinite);
  let lo = Math.min(...ys);
  let hi = Math.max(...ys);
  const pad = Math.max((hi - lo) * 0.1, Math.abs(hi) * 0.02, 1e-6);
  lo = lo - pad;
  hi = hi + pad;
  if (Math.min(...values) >= 0) lo = Math.max(0, lo);
  return [lo, hi];
}

// A chart's title and y-axis title, with its unit.
function labelOf(metric, answer) {
  const axis = metric.split(".").pop();
  const unit = trendLevels(answer).unit || (axis.endsWith("_deg") ? "°" : "mm");
  const prefix = metric.slice(0, metric.length - axis.length - 1);
  return !AXIS_LABEL[axis] ? `${metric} (${unit})`
    : prefix === "max_rmse" ? `Max RMSE ${AXIS_LABEL[axis]}` : `${prefix} · ${AXIS_LABEL[axis]}`;
}

async function drawOne(el, metric, answer, range) {
  const pts = pointsOf(answer);
  const lv = trendLevels(answer);
  const axis = metric.split(".").pop();
  const unit = lv.unit || (axis.endsWith("_deg") ? "°" : "mm");
  const label = labelOf(metric, answer);
  if (!pts.length) {
    el.replaceChildren(h("p", { class: "muted" }, `${label}: no sessions in this range.`));
    return;
  }
  const groups = new Map();
  for (const p of pts) {
    const key = `${p.status}|${p.lights}`;
    if (!groups.has(key)) groups.set(key, []);
    groups.get(key).push(p);
  }
  const traces = [...groups.entries()].map(([key, ps]) => {
    const [status, lights] = key.split("|");
    return { type: "scatter", mode: "markers", name: `${status} · lights ${lights}`, meta: "points",
      x: ps.map((p) => localStamp(p.t)), y: ps.map((p) => p.value), customdata: ps.map((p) => p.session_id),
      marker: { color: STATUS_COLOR[status], symbol: symbolOf(status, lights), size: 9, line: { width: 1.5, color: STATUS_COLOR[status] } },
      hovertemplate: `session %{customdata}<br>%{x}<br>%{y:.3f} ${unit}<br>${status} (this metric), lights ${lights}<extra></extra>` };
  });
  const flagged = pts.filter((p) => p.drift);
  if (flagged.length) {
    traces.push({ type: "scatter", mode: "markers", name: "drift flagged", meta: "drift",
      x: flagged.map((p) => localStamp(p.t)), y: flagged.map((p) => p.value), customdata: flagged.map((p) => p.session_id),
      marker: { symbol: "circle-open", size: 17, color: DRIFT_COLOR, line: { width: 2, color: DRIFT_COLOR } },
      hovertemplate: "session %{customdata}: drift (%{text})<extra></extra>", text: flagged.map((p) => p.rules.join(", ")) });
  }
  const cl = answer.control_limits;
  const [ylo, yhi] = yRange(pts.map((p) => p.value), cl);
  const band = (y0, y1, color, name) => ({ type: "rect", xref: "paper", x0: 0, x1: 1, y0, y1, fillcolor: color, opacity: 0.18, line: { width: 0 }, layer: "below", name });
  const shapes = [];
  if (lv.tol !== null) shapes.push(band(Math.min(0, ylo), lv.tol, "#1a7f37", "ok"));
  if (lv.tol !== null && lv.act !== null) shapes.push(band(lv.tol, lv.act, "#bf8700", "tolerance"));
  if (lv.act !== null) shapes.push(band(lv.act, Math.max(yhi, lv.act) * 1.05, "#cf222e", "action"));
  const line = (y, name, dash) => ({ type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y, name, line: { color: DRIFT_COLOR, width: 1, dash } });
  if (cl) shapes.push(line(cl.center, "baseline mean", "dot"), line(cl.ucl, "ucl", "dash"), line(cl.lcl, "lcl", "dash"));
  const annotations = [];
  const note = (y, text) => annotations.push({ xref: "paper", x: 1, y, text, showarrow: false, xanchor: "right", yanchor: "bottom", font: { size: 10 } });
  if (lv.tol !== null) note(Math.min(lv.tol, yhi), lv.tol > yhi ? `tolerance ${lv.tol} ${unit} (above)` : `tolerance ${lv.tol} ${unit}`);
  if (lv.act !== null && lv.act <= yhi) note(lv.act, `action ${lv.act} ${unit}`);
  await plot(el, traces, {
    height: 310, shapes, annotations, showlegend: false,
    xaxis: { title: { text: "Session date (local time)" }, type: "date", range },
    yaxis: { title: { text: label }, range: [ylo, yhi] },
    margin: { l: 60, r: 10, t: 22, b: 50 },  // t: room for a level's note above the plot
  });
  el.dataset.points = String(pts.length);
  el.dataset.bands = String(shapes.filter((s) => s.type === "rect").length);
  el.dataset.drift = String(flagged.length);
  el.on("plotly_click", (ev) => {
    const id = ev.points?.[0]?.customdata;
    if (id !== undefined) window.location.hash = `#/sessions/${id}`;
  });
}
