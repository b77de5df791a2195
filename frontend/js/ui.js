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

export function fmtTime(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  return d.toLocaleString(undefined, { year: "numeric", month: "short", day: "2-digit", hour: "2-digit", minute: "2-digit" });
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

// plotly.js is loaded on the first plot, so pages without plots never download it.
const PLOTLY_URL = "/vendor/plotly.min.js";
let plotlyLoading = null;
export function loadPlotly() {
  if (window.Plotly) return Promise.resolve(window.Plotly);
  plotlyLoading ??= new Promise((resolve, reject) => {
    const script = h("script", { src: PLOTLY_URL });
    script.addEventListener("load", () => window.Plotly
      ? resolve(window.Plotly) : reject(new Error(`${PLOTLY_URL} did not define Plotly`)));
    script.addEventListener("error", () => {
      plotlyLoading = null;  // a later plot may try again
      script.remove();
      reject(new Error(`plotly.js did not load from ${PLOTLY_URL}`));
    });
    document.head.append(script);
  });
  return plotlyLoading;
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

// A Plotly.newPlot once the bundle is there; errors surface in place.
export async function plot(el, data, layout, config = {}) {
  const Plotly = await loadPlotly();
  return Plotly.newPlot(el, data, { margin: { l: 60, r: 20, t: 30, b: 50 }, ...layout },
    { responsive: true, ...config, ...PLOT_PRIVACY });
}
