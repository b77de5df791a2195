// Run daily QA: choose the set-up, start, follow the SSE progress stream, abort, then go to the result.
import { API, get, items, post, qs } from "../api.js";
import { current, errorBox, fmtDuration, h, mount, sessionStatusBadge } from "../ui.js";
import { FINAL } from "../model.js";

const opt = (value, text, selected) => h("option", { value, selected: selected || undefined }, text);

export async function runPage(q) {
  const ours = current(); // the navigation this render belongs to
  const [devices, phantoms, protocols, profiles, cards] = await Promise.all([
    get("devices"), get("phantoms"), get("protocols"), get("profiles"), get("overview?days=1"),
  ]).then((xs) => xs.map(items));
  // Each device's newest completed session: the fallback where a device has no default.
  const lastOf = new Map(cards.map((c) => [String(c.device.id), c.last_completed]));
  const live = h("section", { class: "panel", id: "run-live", hidden: true, "aria-live": "polite" });
  // ?session=ID: a reload (or the overview's link) reconnects to a session's live progress.
  const sid = q.get("session");
  let resumed = null;
  if (sid) resumed = await get(`sessions/${encodeURIComponent(sid)}`);
  const active = devices.filter((d) => d.active !== false);
  const wanted = q.get("device") ?? (resumed ? String(resumed.device_id) : null);
  const device = h("select", { id: "run-device", required: true },
    active.map((d) => opt(d.id, `${d.name}${d.room ? ` (room ${d.room})` : ""}`, String(d.id) === wanted)));
  const usable = phantoms.filter((p) => p.active !== false);
  const phantom = h("select", { id: "run-phantom", required: true }, usable.map((p) => opt(p.id, p.name)));
  const protocol = h("select", { id: "run-protocol", required: true },
    protocols.map((p) => opt(p.name, `${p.name} v${p.version}`, p.name === "daily-quick")));
  const profile = h("select", { id: "run-profile", required: true },
    profiles.map((p) => opt(p.name, `${p.name} v${p.version}`, p.name === "srs")));
  const duration = h("p", { id: "run-duration", class: "muted", "aria-live": "polite" });
  const source = h("p", { id: "run-defaults", class: "muted small" });
  const lightsOn = h("input", { type: "radio", name: "lights", value: "on", id: "lights-on", checked: true });
  const lightsOff = h("input", { type: "radio", name: "lights", value: "off", id: "lights-off" });
  const notes = h("textarea", { id: "run-notes", placeholder: "Conditions, anything unusual" });
  const startBtn = h("button", { class: "primary", type: "submit", id: "run-start" }, "Start");
  const err = h("div");
  const pick = (select, value) => {
    if (value === null || value === undefined) return false;
    const o = [...select.options].find((x) => x.value === String(value));
    if (o) select.value = o.value;
    return Boolean(o);
  };

  // The server's estimate for this protocol on this phantom, before Start.
  let asked = 0;
  const showDuration = async () => {
    const mine = ++asked;
    duration.textContent = "Expected duration: …";
    try {
      const d = await get(`protocols/${encodeURIComponent(protocol.value)}/duration${qs({ phantom_id: phantom.value })}`);
      if (mine !== asked) return;
      duration.textContent = `Expected duration: ${fmtDuration(d.expected_duration_s)} (${d.n_poses} poses; dwell ${fmtDuration(d.dwell_s)}, moves ${fmtDuration(d.move_s)})`;
      duration.dataset.seconds = String(d.expected_duration_s);
    } catch (e) {
      if (mine === asked) duration.replaceChildren(errorBox(e));
    }
  };

  // The device's defaults; without one, what its newest session used; else the first.
  // Synchronous, so a choice made right after the device's is never overwritten.
  const applyDefaults = () => {
    const d = active.find((x) => String(x.id) === device.value);
    if (!d) return;
    const last = lastOf.get(String(d.id)) ?? null;
    const said = [];
    if (pick(phantom, d.default_phantom_id)) said.push("phantom");
    else if (!pick(phantom, last?.phantom_id)) phantom.selectedIndex = 0;
    if (pick(protocol, d.default_protocol_name)) said.push("protocol");
    else if (!pick(protocol, last?.protocol_name)) pick(protocol, "daily-quick");
    if (pick(profile, d.default_profile_name)) said.push("profile");
    else if (!pick(profile, last?.profile_name)) pick(profile, "srs");
    source.textContent = said.length ? `The device's default ${said.join(", ")}.` : (last ? "As in the device's last session." : "");
    showDuration();
  };
  device.addEventListener("change", applyDefaults);
  protocol.addEventListener("change", showDuration);
  phantom.addEventListener("change", showDuration);

  const form = h("form", { class: "panel", onsubmit: async (ev) => {
    ev.preventDefault();
    err.replaceChildren();
    startBtn.disabled = true;
    try {
      const s = await post("sessions", {
        device_id: Number(device.value) || device.value,
        phantom_id: Number(phantom.value) || phantom.value,
        protocol: protocol.value,
        profile: profile.value,
        conditions: { room_lights: lightsOn.checked ? "on" : "off", notes: notes.value },
      });
      // Into the address, without a navigation: a reload comes back to this session.
      window.history.replaceState(null, "", `#/run?session=${s.id}`);
      follow(s, live, () => { startBtn.disabled = false; });
    } catch (e) {
      err.replaceChildren(errorBox(e));
      startBtn.disabled = false;
    }
  } },
  h("div", { class: "row" },
    h("label", {}, "Device", device), h("label", {}, "Phantom", phantom),
    h("label", {}, "Protocol", protocol), h("label", {}, "Tolerance profile", profile),
    h("fieldset", {}, h("legend", {}, "Room lights"),
      h("label", { class: "inline", for: "lights-on" }, lightsOn, "On"),
      h("label", { class: "inline", for: "lights-off" }, lightsOff, "Off"))),
  source, duration,
  h("div", { class: "row" }, h("label", { class: "grow" }, "Notes", notes), startBtn),
  err);
  // What the chosen protocol will measure with this tracker (the Cramér–Rao prediction).
  const predict = h("p", { id: "run-predict", class: "muted" });
  const showPrediction = async () => {
    const d = devices.find((x) => String(x.id) === device.value) || {};
    const src = String(d.tracker_source || "");
    const tracker = src.startsWith("sim:") ? src.slice(4) : d.kind === "surface" ? "hd-surface-like" : "polaris-like";
    try {
      const p = await get(`protocols/${encodeURIComponent(protocol.value)}/predict?tracker=${encodeURIComponent(tracker)}&profile=${encodeURIComponent(profile.value)}`);
      const w = p.evaluation.max_u_error, mm = Math.max(w.lr_mm, w.si_mm, w.ap_mm), deg = Math.max(w.pitch_deg, w.roll_deg, w.yaw_deg);
      predict.textContent = `Predicted (${tracker}): lever arm ±${p.calibration.delta_HN_mm.toFixed(2)} mm, worst pose ±${mm.toFixed(3)} mm / ±${deg.toFixed(3)}° (1σ), about ${fmtDuration(p.time_s.total)}.`;
    } catch { predict.textContent = ""; }
  };
  [device, protocol, profile].forEach((el) => el.addEventListener("change", showPrediction));
  form.insertBefore(predict, err);
  showPrediction();
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(h("h1", {}, "Run daily QA"), form, live);
  if (resumed) {
    pick(phantom, resumed.phantom_id);
    pick(protocol, resumed.protocol_name);
    pick(profile, resumed.profile_name);
    showDuration();
    if (FINAL.has(resumed.status)) {
      live.hidden = false;
      live.replaceChildren(h("h2", {}, `Session ${resumed.id}`),
        h("p", {}, sessionStatusBadge(resumed.status)),
        h("p", {}, h("a", { href: `#/sessions/${resumed.id}` }, "Open the session")));
    } else {
      startBtn.disabled = true;
      follow(resumed, live, () => { startBtn.disabled = false; });
    }
  } else {
    applyDefaults();
  }
  device.focus();
}

// Follow a session's progress in ``live``; also used by the session page for a running session.
export function follow(session, live, onEnd = () => {}) {
  const bar = h("div");
  const track = h("div", { class: "progress", role: "progressbar", id: "run-progress", "aria-valuemin": 0,
    "aria-valuemax": 100, "aria-valuenow": 0, "aria-label": "Session progress" }, bar);
  const text = h("p", { id: "run-progress-text" }, "Queued…");
  const statusEl = h("p", {}, sessionStatusBadge("queued"));
  const err = h("div");
  const abort = h("button", { class: "danger", type: "button", id: "run-abort", onclick: async () => {
    if (!window.confirm(`Abort session ${session.id}? The phantom stops; the data received so far is kept.`)) return;
    abort.disabled = true;
    try { await post(`sessions/${session.id}/abort`); } catch (e) { err.replaceChildren(errorBox(e)); abort.disabled = false; }
  } }, "Abort");
  live.hidden = false;
  live.replaceChildren(h("h2", {}, `Session ${session.id}`), statusEl, track, text, h("div", { class: "row" }, abort), err);

  const es = new EventSource(`${API}/sessions/${session.id}/events`);
  let done = false;
  // Leaving the page stops listening; the session itself runs on in the server.
  window.addEventListener("hashchange", () => { if (!done) { done = true; es.close(); } }, { once: true });
  const finish = (status, reason) => {
    if (done) return;
    done = true;
    es.close();
    abort.disabled = true;
    onEnd();
    if (status === "completed") {
      const target = `#/sessions/${session.id}`;
      if (window.location.hash === target) window.dispatchEvent(new HashChangeEvent("hashchange"));
      else window.location.hash = target;
    } else {
      statusEl.replaceChildren(sessionStatusBadge(status));
      if (reason) err.replaceChildren(errorBox(new Error(reason)));
      live.append(h("p", {}, h("a", { href: `#/sessions/${session.id}` }, "Open the session")));
    }
  };
  const onData = (ev) => {
    let d;
    try { d = JSON.parse(ev.data); } catch { return; }
    const status = d.status;
    if (status) statusEl.replaceChildren(sessionStatusBadge(status));
    const { k, n } = d;
    if (Number.isFinite(k) && Number.isFinite(n) && n > 0) {
      const pct = Math.round((100 * k) / n);
      if (String(pct) !== track.getAttribute("aria-valuenow")) {
        bar.style.width = `${pct}%`;
        track.setAttribute("aria-valuenow", pct);
      }
      text.textContent = `${d.phase ?? ""} · pose ${k} of ${n}${d.pose_id ? ` (${d.pose_id})` : ""} · ${pct} % · ETA ${fmtDuration(d.eta_wall_s ?? d.eta_s)}`;
    } else if (d.phase || status) {
      text.textContent = `${d.phase ?? status}`;
    }
    if (status && FINAL.has(status)) {
      if (status === "completed") { bar.style.width = "100%"; track.setAttribute("aria-valuenow", 100); }
      finish(status, d.reason);
    }
  };
  es.onmessage = onData;
  for (const type of ["progress", "status"]) es.addEventListener(type, onData);
  es.onerror = async () => {
    if (done) return;
    // The stream ended or broke: ask the server for the final state instead of guessing.
    try {
      const s = await get(`sessions/${session.id}`);
      if (FINAL.has(s.status)) finish(s.status, s.failure_reason);
    } catch (e) { err.replaceChildren(errorBox(e)); }
  };
}
