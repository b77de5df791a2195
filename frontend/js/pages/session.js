// Session result: verdict, Table I, review, the 3D intended-vs-measured plot, calibration,
// poses, downloads. The first screen is words and tables; the 3D plot (WebGL, the page's one
// slow part: drawn in software where there is no GPU) is drawn when it comes into view, or
// at once when asked for (the verdict's "3D plot" button, a tab, Print).
import { API, ApiError, get, items, post } from "../api.js";
import { glossary } from "../help.js";
import { AXES, AXIS_LABEL, classify, current, errorBox, fmtNum, fmtTime, h, levelsFor, loadPlotly, mount, plot, plotText, sessionStatusBadge, statusBadge, STATUS } from "../ui.js";
import { FINAL, sessionOperator, sessionTime } from "../model.js";
import { atLeast } from "../state.js";
import { CalibrationMethod } from "../vocab.js";
import { follow } from "./run.js";
import { hookPrint, reviewPanel } from "./review.js";

// The seed's angular states, in its order; a result may hold only some of them.
const STATE_ORDER = ["none", "pitch1", "pitch5", "roll1", "roll5", "yaw1", "yaw5"];
const STATE_LABEL = { none: "No rotation", pitch1: "Pitch 1°", pitch5: "Pitch 5°", roll1: "Roll 1°", roll5: "Roll 5°", yaw1: "Yaw 1°", yaw5: "Yaw 5°" };

export async function sessionPage(id) {
  const ours = current(); // the navigation this render belongs to
  const session = await get(`sessions/${id}`);
  // A result's page needs five answers: all are fetched at once.
  const done = session.status === "completed";
  const settle = (p) => p.then((value) => ({ value }), (error) => ({ error }));
  const deviceP = get(`devices/${session.device_id}`).catch(() => null);
  const resultP = done ? settle(get(`sessions/${id}/result`)) : null;
  const reviewP = done ? settle(reviewPanel(session, () => sessionPage(id))) : null;
  const historyP = done ? get(`sessions/${id}/history`).catch(() => []) : null;
  const profilesP = done ? get("profiles").then(items).catch(() => []) : null;
  const device = await deviceP;
  const head = h("div", { class: "panel" },
    h("h1", {}, `Session ${session.id}`),
    h("p", { class: "muted" }, [
      device ? h("a", { href: `#/devices/${device.id}/trends` }, device.name) : `device ${session.device_id}`,
      session.source === "import" ? "imported" : null,
      session.protocol_name ? `${session.protocol_name} v${session.protocol_version}` : null,
      sessionStatusBadge(session.status, `status ${session.status}`), fmtTime(sessionTime(session)), `by ${sessionOperator(session)}`,
      session.conditions?.room_lights ? `room lights ${session.conditions.room_lights}` : null,
      session.conditions?.notes || null,
    ].filter(Boolean).flatMap((x, i) => (i ? [" · ", x] : [x]))));
  if (!FINAL.has(session.status)) {
    const live = h("section", { class: "panel", id: "run-live", "aria-live": "polite" });
    if (ours !== current()) return; // the user has moved on: do not cover the newer page
    mount(head, live);
    follow(session, live);
    return;
  }
  if (session.status !== "completed") {
    const text = `This session is ${session.status}${session.failure_reason ? `: ${session.failure_reason}` : ""}; it has no result.`;
    // Only a failure is an error; an aborted or interrupted session is a neutral notice.
    const box = session.status === "failed" ? errorBox(new Error(text)) : h("p", { class: "notice", id: "no-result", "data-status": session.status }, text);
    if (ours !== current()) return; // the user has moved on: do not cover the newer page
    mount(head, box, downloads(id));
    return;
  }
  const answer = await resultP;
  if (answer.error) {
    if (answer.error instanceof ApiError) { if (ours === current()) mount(head, errorBox(answer.error), downloads(id)); return; }
    throw answer.error;
  }
  const result = answer.value;
  const reviewed = await reviewP;
  if (reviewed.error) throw reviewed.error;
  const [review, history, profiles] = [reviewed.value, await historyP, await profilesP];
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  const gen = mount(head, verdictPanel(result), tablePanel(result), review, plotPanel(result),
    h("div", { class: "grid2" }, calibrationPanel(result), h("div", {}, downloads(id, true), reanalyzePanel(id, result, profiles))),
    historyPanel(history), posesPanel(result));
  hookPrint();
  drawWhenSeen(result, gen);
}

function verdictPanel(r) {
  const v = r.verdict ?? {};
  const s = STATUS[v.status] ?? { icon: "?", text: v.status };
  return h("section", { class: "panel", id: "verdict", "data-status": v.status ?? "" },
    h("div", { class: "verdict" },
      h("span", { class: `big ${v.status}` }, h("span", { "aria-hidden": "true" }, `${s.icon} `), s.text.toUpperCase()),
      h("div", {},
        h("div", {}, `Profile ${v.profile} v${v.profile_version} · ${v.n_judged} poses judged, ${v.n_not_judged} outside the judged workspace`),
        h("div", { class: "muted small" }, `Protocol ${r.protocol ? `${r.protocol.name} v${r.protocol.version}` : "—"} · reference: ${r.reference} · software ${r.software_version}`),
        h("div", { class: "muted small", id: "content-hash", title: "SHA-256 of this result document (see docs/records.md)" },
          "Content SHA-256: ", h("code", {}, r.content_sha256 ?? "—")))),
    v.reasons?.length
      ? h("ul", { class: "reasons", id: "verdict-reasons" }, v.reasons.map((x) => h("li", {}, statusBadge(x.level), " ", x.message)))
      : h("p", { class: "muted" }, "Every judged pose is inside the tolerance."),
    warningsList(r),
    h("p", { class: "no-print" }, h("button", { type: "button", id: "show-3d",
      onclick: () => {
        document.getElementById("plot-panel")?.scrollIntoView({ block: "start" });
        if (!document.getElementById("plot3d")?.dataset.state) drawPlot(r);
      } },
    "3D plot of intended vs measured ↓")));
}

// Warnings (result schema 2): what the analysis did or doubts, beside the verdict. Older
// results have none, and say nothing here.
function warningsList(r) {
  const w = r.warnings ?? [];
  if (!w.length) return null;
  return h("div", { id: "warnings" },
    h("h3", {}, `Warnings (${w.length})`),
    h("ul", { class: "reasons" }, w.map((x) => h("li", { "data-code": x.code },
      statusBadge("tolerance", x.code.replaceAll("_", " ")), " ", x.message))));
}

// --- 3D plot -------------------------------------------------------------------------------

export function evalStates(r) {
  const present = new Set((r.evaluation?.poses ?? []).map((p) => p.angular_state));
  return [...STATE_ORDER.filter((s) => present.has(s)), ...[...present].filter((s) => !STATE_ORDER.includes(s)).sort()];
}

// Traces for one angular state: intended (x), measured (o, error magnified), error vectors,
// and untracked poses when there are any. The browser tests count these.
export function plotTraces(r, stateName, factor) {
  const poses = (r.evaluation?.poses ?? []).filter((p) => p.angular_state === stateName);
  const tracked = poses.filter((p) => p.tracked && p.error);
  const untracked = poses.filter((p) => !(p.tracked && p.error));
  const xyz = (ps, f) => ({ x: ps.map((p) => f(p, "lr_mm")), y: ps.map((p) => f(p, "si_mm")), z: ps.map((p) => f(p, "ap_mm")) });
  const shown = (p, k) => p.intended[k] + factor * p.error[k];
  const seg = { x: [], y: [], z: [] };
  for (const p of tracked) {
    for (const [a, k] of [["x", "lr_mm"], ["y", "si_mm"], ["z", "ap_mm"]]) seg[a].push(p.intended[k], shown(p, k), null);
  }
  const hover = tracked.map((p) => `${plotText(p.pose_id)}<br>error LR ${fmtNum(p.error.lr_mm)} SI ${fmtNum(p.error.si_mm)} AP ${fmtNum(p.error.ap_mm)} mm<br>status ${p.status ?? "not judged"}`);
  const traces = [
    // Plotly draws the 3D "x" marker with an emoji glyph that closed systems often lack, so
    // the intended points are the plain text glyph "×", present in every font.
    { type: "scatter3d", mode: "text", name: "intended (×)", legendgroup: "intended", showlegend: false, ...xyz(poses, (p, k) => p.intended[k]),
      text: poses.map(() => "×"), textposition: "middle center", textfont: { size: 20, color: "#24292f" },
      hovertext: poses.map((p) => `${plotText(p.pose_id)}: intended`), hoverinfo: "text" },
    { type: "scatter3d", mode: "markers", name: `measured (o), error ×${factor}`, ...xyz(tracked, shown),
      marker: { symbol: "circle-open", size: 6, color: "#1f6feb" }, text: hover, hovertemplate: "%{text}<extra></extra>" },
    { type: "scatter3d", mode: "lines", name: `error ×${factor}`, ...seg, line: { color: "#cf222e", width: 4 }, hoverinfo: "skip" },
  ];
  if (untracked.length) {
    traces.push({ type: "scatter3d", mode: "markers", name: "untracked (◆, at the intended position)", ...xyz(untracked, (p, k) => p.intended[k]),
      marker: { symbol: "diamond", size: 7, color: "#cf222e" }, text: untracked.map((p) => `${plotText(p.pose_id)}: not tracked`), hovertemplate: "%{text}<extra></extra>" });
  }
  // A text trace's legend glyph is "Aa": this empty trace, last so the others keep their
  // places, gives the legend a drawn × for the intended positions.
  traces.push({ type: "scatter3d", mode: "markers", name: "intended (×)", legendgroup: "intended", x: [null], y: [null], z: [null],
    marker: { symbol: "x", size: 6, color: "#24292f" }, hoverinfo: "skip" });
  return traces;
}

function plotPanel(r) {
  const states = evalStates(r);
  const tabs = h("div", { class: "tabs", role: "group", "aria-label": "Angular state", id: "state-tabs" },
    states.map((s, i) => h("button", { type: "button", "data-state": s, "aria-pressed": i === 0 ? "true" : "false",
      onclick: (ev) => {
        for (const b of tabs.querySelectorAll("button")) b.setAttribute("aria-pressed", "false");
        ev.currentTarget.setAttribute("aria-pressed", "true");
        drawPlot(r);
      } }, STATE_LABEL[s] ?? s)));
  const factor = h("input", { type: "number", id: "magnify", min: 1, max: 1000, step: "any", value: 20, style: "width: 6em",
    "aria-describedby": "magnify-help", onchange: () => { if (magnification() !== null) drawPlot(r); } });
  return h("section", { class: "panel", id: "plot-panel" },
    h("h2", {}, "Intended vs measured positions"),
    h("div", { class: "row" }, tabs, h("label", { class: "inline" }, "Magnify errors ×", factor)),
    h("div", { class: "plot plot3d", id: "plot3d", role: "img", "aria-label": "3D plot of intended and measured positions in mm" },
      h("p", { class: "muted plot-pending" }, "The 3D plot is drawn when it comes into view.")),
    h("p", { class: "print-only muted", id: "plot3d-unprinted" }, "The 3D plot was not drawn before printing: use the page's Print button, or scroll to the plot and print again."),
    h("p", { class: "small muted", id: "magnify-help" }, "×: intended position · o: intended position + error × the factor (at least 1) · red: error vector × the factor. The axes are in mm of the phantom; only the errors are magnified."));
}

// The magnification typed in, or null (and the field marked invalid) unless it is a number ≥ 1.
function magnification() {
  const input = document.getElementById("magnify");
  if (!input) return 1;
  const v = Number(input.value);
  const ok = input.value.trim() !== "" && Number.isFinite(v) && v >= 1 && v <= 1000;
  input.setCustomValidity(ok ? "" : "Magnification must be a number from 1 to 1000.");
  input.setAttribute("aria-invalid", ok ? "false" : "true");
  if (!ok) input.reportValidity();
  return ok ? v : null;
}

// Draw the 3D plot once any of it is on the screen (at once if it is there from the start,
// as on a tall screen). When the first screen is shown and the browser is idle, plotly.js
// (gl3d) is fetched and evaluated, so the draw does not wait for it.
function drawWhenSeen(r, gen) {
  const el = document.getElementById("plot3d");
  if (!el || gen !== current()) return;
  const idle = window.requestIdleCallback ?? ((f) => setTimeout(f, 200));
  idle(() => { if (gen === current()) loadPlotly("gl3d").catch(() => {}); }, { timeout: 2000 }); // a draw reports a failure
  const seen = new IntersectionObserver((entries) => {
    if (!entries.some((e) => e.isIntersecting)) return;
    seen.disconnect();
    if (gen === current() && !el.dataset.state) drawPlot(r);
  });
  seen.observe(el);
  // Print asks for the plot too: the paper copy is an image of it (review.js).
  print3d = () => (el.dataset.drawn ? Promise.resolve() : drawPlot(r));
}
let print3d = null;
export const drawForPrint = () => (document.getElementById("plot3d") && print3d ? print3d() : Promise.resolve());

// The draw in flight, so that a tab, the button and the observer do not draw twice at once.
let drawing = null;
function drawPlot(r) {
  const gen = current();
  const run = async () => {
    await drawing?.catch(() => {});
    if (gen === current()) await drawNow(r); // not once the page has been left
  };
  drawing = run();
  return drawing;
}

async function drawNow(r) {
  const el = document.getElementById("plot3d");
  if (!el) return;
  const stateName = document.querySelector("#state-tabs [aria-pressed='true']")?.dataset.state;
  const factor = magnification();
  if (factor === null) return;
  if (!stateName) { el.replaceChildren(h("p", { class: "muted" }, "No evaluation poses in this result.")); return; }
  el.dataset.state = stateName;
  el.dataset.factor = String(factor);
  const pending = el.querySelector(".plot-pending");
  if (pending) pending.textContent = "Drawing the 3D plot…";
  const axis = (t) => ({ title: { text: `${t} (mm; errors ×${factor})` } });
  // The camera the user left stays put across angular-state tabs and magnifications.
  const camera = el._fullLayout?.scene?.camera;
  try {
    await loadPlotly("gl3d");
    if (!el.isConnected) return;
    if (window.Plotly && el.data) window.Plotly.purge(el);
    el.querySelector(".plot-pending")?.remove();
    delete el.dataset.drawn;
    await plot(el, plotTraces(r, stateName, factor), {
      margin: { l: 0, r: 0, t: 10, b: 0 }, legend: { x: 0, y: 1 },
      scene: { xaxis: axis("LR"), yaxis: axis("SI"), zaxis: axis("AP"), aspectmode: "cube", ...(camera ? { camera: structuredClone(camera) } : {}) },
      uirevision: "keep",
    });
    el.dataset.drawn = stateName;
  } catch (e) {
    el.replaceChildren(errorBox(e));
  }
}

// --- tables ----------------------------------------------------------------------------------

function rmseCell(value, profile, axis) {
  const lv = levelsFor(profile, axis);
  const st = classify(value, lv);
  const s = STATUS[st];
  const unit = axis.endsWith("_mm") ? "mm" : "°";
  return h("td", { class: `num cell-${st}`, "data-status": st,
    title: lv ? `${s.text}: tolerance ${lv.tol} ${unit}, action ${lv.act} ${unit}` : "" },
  fmtNum(value), value === null || value === undefined ? null : h("span", { class: "cell-icon", "aria-label": s.text }, s.icon));
}

// Untracked poses count against the result (lost_tracking in the verdict): Table I shows
// them per row and lists those outside every row, so an ACTION result is never all green.
function untrackedCell(n) {
  if (n === undefined || n === null) return h("td", { class: "num" }, "—");
  return n > 0
    ? h("td", { class: "num cell-action", "data-status": "action", title: `${n} pose(s) here were not tracked` }, String(n), h("span", { class: "cell-icon", "aria-label": "Action" }, STATUS.action.icon))
    : h("td", { class: "num" }, "0");
}

function tablePanel(r) {
  const rows = r.evaluation?.table_i ?? [];
  const prof = r.profile;
  const maxRow = r.evaluation?.max_rmse;
  const untracked = r.evaluation?.untracked ?? [];
  const inRows = rows.reduce((n, row) => n + (row.n_untracked ?? 0), 0);
  return h("section", { class: "panel" },
    h("h2", {}, "RMSE per position and axis (Table I)"),
    h("p", { class: "small muted" }, prof
      ? `Cells against ${prof.name} v${prof.version}: ✔ ≤ ${prof.translation_tolerance_mm} mm / ${prof.rotation_tolerance_deg}° · ▲ tolerance ≤ ${prof.translation_action_mm} mm / ${prof.rotation_action_deg}° · ✖ action above.`
      : "No profile snapshot in this result."),
    h("div", { class: "table-wrap" }, h("table", { id: "rmse-table" },
      h("thead", {}, h("tr", {}, h("th", {}, "Position (mm)"), AXES.map((a) => h("th", { scope: "col" }, `RMSE ${AXIS_LABEL[a]}`)), h("th", {}, "Poses"), h("th", {}, "Untracked"))),
      h("tbody", {},
        rows.map((row) => h("tr", { "data-group": row.group, "data-untracked": row.n_untracked ?? 0 }, h("th", { scope: "row" }, row.label), AXES.map((a) => rmseCell(row.rmse?.[a], prof, a)), h("td", { class: "num" }, row.n_poses), untrackedCell(row.n_untracked))),
        maxRow ? h("tr", { "data-group": "max" }, h("th", { scope: "row" }, "Maximum (all tracked)"), AXES.map((a) => rmseCell(maxRow[a], prof, a)), h("td", {}), untrackedCell(untracked.length)) : null,
        untracked.length ? h("tr", { "data-group": "untracked", class: "untracked" },
          h("th", { scope: "row" }, h("span", { class: "cell-icon", "aria-hidden": "true" }, STATUS.action.icon), " Untracked"),
          h("td", { colspan: AXES.length + 2, class: "cell-action", "data-status": "action" },
            `${untracked.length} evaluation pose(s) not tracked, not in any RMSE above${untracked.length > inRows ? ` (${untracked.length - inRows} off the axes)` : ""}: ${untracked.join(", ")}`)) : null))));
}

function vec(v, unit) {
  return Array.isArray(v) ? `[${v.map((x) => fmtNum(x)).join(", ")}] ${unit}` : "—";
}

function calibrationPanel(r) {
  const c = r.calibration ?? {};
  const res = c.residuals ?? {};
  const u = c.uncertainty ?? {};
  const kv = (k, v) => [h("dt", {}, k), h("dd", {}, v)];
  return h("section", { class: "panel", id: "calibration" },
    h("h2", {}, "Calibration"),
    h("dl", { class: "kv" },
      kv("Method", c.method ?? "—"),
      kv("Lever arm |δHN|", `${fmtNum(c.lever_arm_mm, 2)} mm`),
      kv("Poses used", Object.entries(c.n_poses ?? {}).map(([k, n]) => `${k}: ${n}`).join(", ") || "—"),
      kv("Residual translation RMS / max", `${fmtNum(res.translation_rms_mm)} / ${fmtNum(res.translation_max_mm)} mm`),
      kv("Residual rotation RMS / max", `${fmtNum(res.rotation_rms_deg)} / ${fmtNum(res.rotation_max_deg)} °`),
      kv("δHN", vec(c.delta_HN_mm, "mm")), kv("δAM", vec(c.delta_AM_mm, "mm")), kv("δBM", vec(c.delta_BM_mm, "mm")),
      kv("u(R_HA) (1σ)", vec(u.R_HA_deg, "°")), kv("u(δHN) (1σ)", vec(u.delta_HN_mm, "mm")),
      kv("u(δAM) (1σ)", vec(u.delta_AM_mm, "mm")), kv("u(R_AM) (1σ)", vec(u.R_AM_deg, "°")),
      kv("Condition number", fmtNum(c.condition_number, 2)),
      kv("Time offset", `${fmtNum(r.time_offset_s)} s${r.timing ? ` (${r.timing.source === "given" ? "given" : r.timing.applied ? "estimated, applied" : r.timing.reliable ? "estimated, too small to apply" : "estimate unreliable, not applied"})` : ""}`),
      kv("Pose-to-pose scatter", c.pose_scatter_mm == null ? "—" : `${fmtNum(c.pose_scatter_mm, 4)} mm, ${fmtNum(c.pose_scatter_deg, 4)} °`)),
    glossary("dHN", "dAM", "uRHA", "refAchieved"));
}

function downloads(id, hasResult = false) {
  const a = (path, name, text, extra = {}) => h("a", { class: "button", href: `${API}/sessions/${id}/${path}`, download: name, ...extra }, text);
  return h("section", { class: "panel", id: "downloads" }, h("h2", {}, "Downloads"),
    h("div", { class: "row" },
      hasResult ? a("report.pdf", `session-${id}-report.pdf`, "Report (PDF)", { id: "report-pdf", class: "button primary" }) : null,
      hasResult ? h("button", { type: "button", id: "print-page", onclick: () => drawForPrint().finally(() => window.print()) }, "Print") : null,
      hasResult ? a("result", `session-${id}-result.json`, "Result JSON") : null, a("frames.csv", `session-${id}-frames.csv`, "frames.csv"), a("poses.csv", `session-${id}-poses.csv`, "poses.csv")));
}

function reanalyzePanel(id, result, profiles) {
  if (!atLeast("physicist")) return null;
  const opt = (v, text, sel) => h("option", { value: v, selected: sel || undefined }, text);
  const method = h("select", { id: "reanalyze-method" }, CalibrationMethod.map((m) => opt(m, m, m === result.calibration?.method)));
  const reference = h("select", { id: "reanalyze-reference" },
    opt("intended", "intended (the protocol's poses)", result.reference === "intended"),
    opt("achieved", "achieved (the phantom's encoder read-back)", result.reference === "achieved"));
  const shown = result.verdict ?? {};
  const profile = h("select", { id: "reanalyze-profile" }, profiles.map((p) =>
    opt(`${p.name}@${p.version}`, `${p.name} v${p.version}`, p.name === shown.profile && p.version === shown.profile_version)));
  const reason = h("input", { id: "reanalyze-reason", required: true, maxlength: 500, size: 40, placeholder: "why (kept in the audit log)" });
  const out = h("div", { "aria-live": "polite" });
  const btn = h("button", { type: "submit", id: "reanalyze" }, "Reanalyse…");
  const form = h("form", { onsubmit: async (ev) => {
    ev.preventDefault();
    if (!reason.value.trim()) { reason.setCustomValidity("Give a reason for the reanalysis."); reason.reportValidity(); return; }
    reason.setCustomValidity("");
    const [pname, pversion] = profile.value.split("@");
    const summary = `Reanalyse session ${id} with method ${method.value}, reference ${reference.value}, profile ${pname} v${pversion}?\n\nA new result is stored and shown; the current one is kept in the history.`;
    if (!window.confirm(summary)) return;
    btn.disabled = true;
    out.replaceChildren(h("p", { class: "loading" }, "Reanalysing…"));
    try {
      await post(`sessions/${id}/reanalyze`, { method: method.value, reference: reference.value, profile: pname, profile_version: Number(pversion), reason: reason.value.trim() });
      out.replaceChildren(h("p", { class: "notice" }, "A new result was stored; the old one is kept."));
      setTimeout(() => sessionPage(id).catch((e) => out.replaceChildren(errorBox(e))), 600);
    } catch (e) { out.replaceChildren(errorBox(e)); btn.disabled = false; }
  } },
  h("div", { class: "row" }, h("label", {}, "Method", method), h("label", {}, "Reference", reference), h("label", {}, "Profile", profile)),
  h("div", { class: "row" }, h("label", {}, "Reason", reason), btn));
  reason.addEventListener("input", () => reason.setCustomValidity(""));
  return h("section", { class: "panel no-print", id: "reanalysis" }, h("h2", {}, "Reanalysis"),
    h("p", { class: "small muted" }, "Runs the analysis again on the stored raw data with the current software; the old result stays in the history."),
    form, out);
}

// Every analysis of the session; the current one is the one this page shows.
function historyPanel(history) {
  if (!history.length) return null;
  return h("section", { class: "panel", id: "result-history" }, h("h2", {}, `Result history (${history.length})`),
    h("div", { class: "table-wrap" }, h("table", {},
      h("thead", {}, h("tr", {}, ["Result", "When", "Who", "Method", "Reference", "Profile", "Verdict", "Reason", "Shown"].map((t) => h("th", {}, t)))),
      h("tbody", {}, history.map((x) => h("tr", { "data-result-id": x.id, "data-current": String(x.is_current), class: x.is_current ? "current" : "" },
        h("td", {}, `#${x.id}`), h("td", {}, fmtTime(x.created_at)),
        h("td", {}, x.created_by_name ?? (x.created_by_id ? `user ${x.created_by_id}` : "—")),
        h("td", {}, x.method), h("td", {}, x.reference), h("td", {}, `${x.profile_name} v${x.profile_version}`),
        h("td", {}, statusBadge(x.verdict_status)), h("td", {}, x.reason ?? (x.id === history[0].id ? "first analysis" : "—")),
        h("td", {}, x.is_current ? h("strong", {}, "shown here") : h("a", { href: `${API}/sessions/${x.session_id}/results/${x.id}`, download: `session-${x.session_id}-result-${x.id}.json` }, "JSON"))))))));
}

function posesPanel(r) {
  const poses = r.evaluation?.poses ?? [];
  const dwell = poses.some((p) => p.dwell_end); // live runs say why each dwell ended
  const untracked = poses.filter((p) => !p.tracked);
  return h("section", { class: "panel", id: "poses" },
    h("h2", {}, "Evaluation poses"),
    untracked.length
      ? h("div", { class: "error", id: "untracked" }, `${untracked.length} pose(s) not tracked: ${untracked.map((p) => p.pose_id).join(", ")}`)
      : h("p", { class: "muted small", id: "untracked" }, "Every evaluation pose was tracked."),
    h("details", {}, h("summary", {}, `All ${poses.length} evaluation poses`),
      h("div", { class: "table-wrap" }, h("table", {},
        h("thead", {}, h("tr", {}, ["Pose", "Position", "State", "Frames (valid/expected)", "Availability (%)", ...(dwell ? ["Dwell ended"] : [])].map((t) => h("th", {}, t)),
          AXES.map((a) => h("th", {}, `Error ${AXIS_LABEL[a]}`)), h("th", {}, "Status"))),
        h("tbody", {}, poses.map((p) => h("tr", { class: p.tracked ? "" : "untracked" },
          h("td", {}, p.pose_id), h("td", {}, p.position), h("td", {}, p.angular_state),
          h("td", { class: "num" }, `${p.n_frames}/${p.n_expected ?? p.n_total}`), h("td", { class: "num" }, fmtNum(100 * (p.availability ?? p.valid_fraction), 1)),
          dwell ? h("td", { class: "dwell-end" }, (p.dwell_end ?? "—").replace("_", " ")) : null,
          AXES.map((a) => h("td", { class: "num" }, fmtNum(p.error?.[a]))),
          h("td", {}, p.tracked ? (p.status ? statusBadge(p.status) : statusBadge("none")) : statusBadge("action", "untracked")))))))));
}
