// Small DOM helpers shared by the pages.
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") el.className = v;
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export const STATUS = {
  ok: { icon: "✔", text: "OK" },
  tolerance: { icon: "▲", text: "Tolerance" },
  action: { icon: "✖", text: "Action" },
  overdue: { icon: "◷", text: "Overdue" },
  pending: { icon: "○", text: "Not done today" },
  none: { icon: "–", text: "Not judged" },
  failed: { icon: "✖", text: "Failed" },
};

export function statusBadge(status, label) {
  const s = STATUS[status] || { icon: "•", text: status || "unknown" };
  return h("span", { class: `status ${STATUS[status] ? status : "none"}`, "data-status": status || "" },
    h("span", { "aria-hidden": "true" }, s.icon), label || s.text);
}

// A session's life status as a badge. A status is not a verdict, so it never takes a
// verdict's colours: a failure is red, an aborted or interrupted session (stopped by someone,
// or by the server going down) is neutral grey, never a tolerance's amber; one still in
// progress is "pending". The badge says the status in words; data-session-status names it.
const SESSION_LOOK = { completed: "ok", failed: "failed", aborted: "none", interrupted: "none" };
export function sessionStatusBadge(status, label = status) {
  const badge = statusBadge(SESSION_LOOK[status] ?? "pending", label);
  badge.dataset.sessionStatus = status ?? "";
  return badge;
}

export function loading(text = "Loading…") {
  return h("p", { class: "loading", role: "status" }, text);
}

export function errorBox(err) {
  return h("div", { class: "error", role: "alert" }, err?.message || String(err));
}

// One formatter for every call: toLocaleString with options builds a new one each time,
// which cost about a millisecond per row of a long table.
const TIME_FORMAT = new Intl.DateTimeFormat(undefined, { year: "numeric", month: "short", day: "2-digit", hour: "2-digit", minute: "2-digit" });
export function fmtTime(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  return TIME_FORMAT.format(d);
}

// Plotly shows date strings as written, so times are handed over in local time.
const pad = (n) => String(n).padStart(2, "0");
export const localDate = (d) => `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())}`;
export function localStamp(iso) {
  const d = new Date(iso);
  return `${localDate(d)} ${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
}

export function fmtNum(v, digits = 3) {
  return v === null || v === undefined || Number.isNaN(v) ? "—" : Number(v).toFixed(digits);
}

export function fmtDuration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return "—";
  s = Math.max(0, Math.round(s));
  const m = Math.floor(s / 60);
  return m ? `${m} min ${s % 60} s` : `${s} s`;
}

// Axis names of the six-vector (from the API's schema) and their units.
export { AXES } from "./vocab.js";
export const AXIS_LABEL = {
  lr_mm: "LR (mm)", si_mm: "SI (mm)", ap_mm: "AP (mm)",
  pitch_deg: "Pitch (°)", roll_deg: "Roll (°)", yaw_deg: "Yaw (°)",
};

// Classify a value against a profile's levels for one axis ("_mm" translation, "_deg" rotation).
export function levelsFor(profile, axis) {
  if (!profile) return null;
  return axis.endsWith("_mm")
    ? { tol: profile.translation_tolerance_mm, act: profile.translation_action_mm }
    : { tol: profile.rotation_tolerance_deg, act: profile.rotation_action_deg };
}

export function classify(value, lv) {
  if (value === null || value === undefined || !lv) return "none";
  if (value > lv.act) return "action";
  if (value > lv.tol) return "tolerance";
  return "ok";
}

// Render into the main panel, keeping a reference so stale async work can tell it lost.
let generation = 0;
export function mount(...children) {
  const main = document.getElementById("main");
  main.replaceChildren(...children);
  return ++generation;
}
export const current = () => generation;

// plotly.js is loaded on the first plot, so pages without plots never download it. Two
// partial bundles of one release: "basic" (2D scatter: sparklines, trends) and "gl3d" (adds
// scatter3d: the session page). The full bundle is 4.8 MB and took about a second to
// evaluate before any plot could be drawn; gl3d includes scatter, so it serves both.
const BUNDLES = { basic: "/vendor/plotly-basic.min.js", gl3d: "/vendor/plotly-gl3d.min.js" };
const bundles = {}; // kind -> Promise<Plotly>
let richest = null; // the gl3d instance once there: window.Plotly stays the one that can do most
function loadBundle(kind) {
  const url = BUNDLES[kind];
  bundles[kind] ??= new Promise((resolve, reject) => {
    const script = h("script", { src: url });
    // The load event follows the script's own run, so window.Plotly is this bundle's.
    script.addEventListener("load", () => {
      const Plotly = window.Plotly;
      if (!Plotly) { reject(new Error(`${url} did not define Plotly`)); return; }
      if (kind === "gl3d") richest = Plotly;
      else if (richest) window.Plotly = richest;
      resolve(Plotly);
    });
    script.addEventListener("error", () => {
      delete bundles[kind]; // a later plot may try again
      script.remove();
      reject(new Error(`plotly.js did not load from ${url}`));
    });
    document.head.append(script);
  });
  return bundles[kind];
}
export function loadPlotly(kind = "basic") {
  if (!BUNDLES[kind]) return Promise.reject(new Error(`no plotly.js bundle "${kind}"`));
  if (kind === "basic" && bundles.gl3d) return bundles.gl3d;
  return loadBundle(kind);
}

// Draw plots in turn, those in the first screen first, yielding a frame after each so the
// first plot shows before the others are drawn; the rest follow when the browser is idle.
// ``jobs`` are [element, () => Promise]; a job is skipped once the page has been left.
export async function drawInTurn(jobs) {
  const gen = current();
  const inView = (el) => { const r = el.getBoundingClientRect(); return r.top < window.innerHeight && r.bottom > 0; };
  const order = [...jobs.filter(([el]) => inView(el)), ...jobs.filter(([el]) => !inView(el))];
  const nextFrame = () => new Promise((resolve) => requestAnimationFrame(() => setTimeout(resolve, 0)));
  const idle = () => new Promise((resolve) => (window.requestIdleCallback ?? setTimeout)(resolve, { timeout: 200 }));
  for (const [i, [el, job]] of order.entries()) {
    if (gen !== current()) return;
    if (i > 0) await (inView(el) ? nextFrame() : idle());
    if (gen !== current()) return;
    await job();
  }
}

// Plotly reads a subset of HTML in text; uploaded strings (pose ids) must stay text.
export function plotText(s) {
  return String(s).replaceAll("&", "&amp;").replaceAll("<", "&lt;");
}

// Clinical data never leaves the site: no toolbar button sends a chart to Plotly's cloud.
// Applied after a page's own config, so no page can turn them back on.
export const PLOT_PRIVACY = {
  displaylogo: false,
  showSendToCloud: false,
  showEditInChartStudio: false,
  showLink: false,
  modeBarButtonsToRemove: ["sendDataToCloud", "editInChartStudio"],
};

// A Plotly.newPlot once the bundle is there; errors surface in place. Plots with a 3D
// trace need the "gl3d" bundle.
export async function plot(el, data, layout, config = {}) {
  const Plotly = await loadPlotly(data.some((t) => String(t.type).endsWith("3d")) ? "gl3d" : "basic");
  return Plotly.newPlot(el, data, { margin: { l: 60, r: 20, t: 30, b: 50 }, ...layout },
    { responsive: true, ...config, ...PLOT_PRIVACY });
}
