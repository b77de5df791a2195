// Import recorded data: the CSV pair, PLUS .igs.mha or AlignRT deltas, with the device's mapping.
import { API, ApiError, get, items } from "../api.js";
import { AXES, AXIS_LABEL, current, errorBox, fmtNum, h, loading, mount, STATUS } from "../ui.js";

const FORMATS = [
  ["trackqa", "trackqa CSV pair (poses.csv + frames.csv)"],
  ["plus", "PLUS sequence metafile (.igs.mha) for the frames"],
  ["alignrt", "AlignRT real-time deltas (RealTimeDeltas_*.txt) for the frames"],
];

export async function importPage(q) {
  const ours = current(); // the navigation this render belongs to
  const [devices, profiles] = await Promise.all([get("devices"), get("profiles")]).then((xs) => xs.map(items));
  const wanted = q.get("device");
  const device = h("select", { id: "import-device", name: "device", required: true },
    devices.map((d) => h("option", { value: d.id, selected: String(d.id) === wanted || undefined }, d.name)));
  const format = h("select", { id: "import-format", name: "format" }, FORMATS.map(([v, t]) => h("option", { value: v }, t)));
  const profile = h("select", { id: "import-profile", name: "profile" }, profiles.map((p) => h("option", { value: `${p.name}@${p.version}`, selected: p.name === "srs" || undefined }, `${p.name} v${p.version}`)));
  const method = h("select", { id: "import-method", name: "method" }, h("option", { value: "joint" }, "joint (default)"), h("option", { value: "sequential" }, "sequential"));
  const offset = h("input", { id: "import-time-offset", name: "time_offset_s", type: "number", step: "any", min: -86400, max: 86400, placeholder: "estimate", style: "width: 8em",
    "aria-describedby": "import-time-offset-help" });
  const offsetHelp = h("p", { class: "small muted", id: "import-time-offset-help" },
    "Time offset (s): added to the frames' times to put them on the poses' clock. Leave empty to estimate it from the data.");
  const poses = h("input", { type: "file", id: "import-poses", name: "poses", accept: ".csv,text/csv", required: true });
  const frames = h("input", { type: "file", id: "import-frames", name: "frames", required: true });
  const mappingNote = h("p", { class: "small muted", id: "import-mapping" });
  const mapping = h("input", { id: "import-mapping-override", name: "mapping", placeholder: "e.g. x=-LAT,y=LNG,z=VRT" });
  const transform = h("input", { id: "import-transform", name: "transform", placeholder: "e.g. ProbeToTracker" });
  const lights = h("select", { id: "import-lights" }, h("option", { value: "" }, "not recorded"), h("option", { value: "on" }, "on"), h("option", { value: "off" }, "off"));
  const showMapping = () => {
    const d = devices.find((x) => String(x.id) === device.value);
    const m = d?.axis_mapping;
    mappingNote.textContent = `Axis mapping of ${d?.name ?? "the device"} (used for AlignRT unless overridden): ${m ? (m.spec ?? JSON.stringify(m)) : "none configured"}`;
  };
  const showFields = () => {
    transform.closest("label").hidden = format.value !== "plus";
    mapping.closest("label").hidden = format.value !== "alignrt";
  };
  format.addEventListener("change", showFields);
  device.addEventListener("change", showMapping);
  showMapping();
  const out = h("div", { id: "import-result", "aria-live": "polite" });
  const submit = h("button", { class: "primary", type: "submit", id: "import-submit" }, "Import and analyse");
  const form = h("form", { class: "panel", onsubmit: async (ev) => {
    ev.preventDefault();
    const fd = new FormData();
    fd.append("poses", poses.files[0]);
    fd.append("frames", frames.files[0]);
    const [pname, pversion] = profile.value.split("@");
    // Every option that changes the import is sent and is part of the idempotency key.
    const opts = {
      device: device.value, format: format.value, profile: pname, profile_version: pversion, method: method.value,
      transform: format.value === "plus" ? transform.value.trim() : "",
      mapping: format.value === "alignrt" ? mapping.value.trim() : "",
      conditions: lights.value ? JSON.stringify({ room_lights: lights.value }) : "",
      time_offset_s: offset.value.trim(),
    };
    if (opts.time_offset_s && !offset.checkValidity()) { offset.reportValidity(); return; }
    for (const [k, v] of Object.entries(opts)) if (k !== "device" && v !== "") fd.append(k, v);
    submit.disabled = true;
    out.replaceChildren(loading("Uploading and analysing…"));
    try {
      // A retried click must not create a duplicate session, and a changed option must
      // not be answered with the session of the old one: the key covers both.
      const key = importKey(opts, poses.files[0], frames.files[0]);
      const res = await postImport(device.value, fd, key);
      showResult(res.session, out, res.replayed);
    } catch (e) {
      out.replaceChildren(importError(e, offset));
    } finally {
      submit.disabled = false;
    }
  } },
  h("div", { class: "row" }, h("label", {}, "Device", device), h("label", {}, "Format", format), h("label", {}, "Tolerance profile", profile),
    h("label", {}, "Calibration method", method)),
  h("div", { class: "row" }, h("label", {}, "PLUS transform name", transform), h("label", {}, "Axis mapping override", mapping),
    h("label", {}, "Room lights", lights), h("label", {}, "Time offset (s)", offset)),
  offsetHelp,
  mappingNote,
  h("div", { class: "row" }, h("label", {}, "Poses (poses.csv)", poses), h("label", {}, "Frames (frames.csv, .igs.mha or AlignRT .txt)", frames), submit));
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(h("h1", {}, "Import recorded data"), form, out);
  showFields();
}

// A short, stable key from the options and the files' identity (FNV-1a, 2 × 32 bits: no
// secure context needed, unlike crypto.subtle).
export function importKey(opts, ...files) {
  const text = JSON.stringify([opts, files.map((f) => [f.name, f.size, f.lastModified])]);
  const fnv = (seed) => {
    let x = seed >>> 0;
    for (let i = 0; i < text.length; i++) { x ^= text.charCodeAt(i); x = Math.imul(x, 16777619) >>> 0; }
    return x.toString(16).padStart(8, "0");
  };
  return `import-${opts.device}-${fnv(2166136261)}${fnv(0x811c9dc5 ^ 0x5bd1e995)}`;
}

// The import POST: a replay (200 with Idempotent-Replay) is told apart from a new session,
// and an error body's session_id (a failed analysis stored the session) is kept.
async function postImport(deviceId, form, key) {
  let res;
  try {
    res = await fetch(`${API}/devices/${deviceId}/imports`, { method: "POST", body: form, credentials: "same-origin",
      headers: { Accept: "application/json", "Idempotency-Key": key } });
  } catch (e) {
    throw new ApiError(`cannot reach the server: ${e.message}`, 0);
  }
  const body = await res.json().catch(() => null);
  if (!res.ok) {
    const d = body?.detail;
    const text = typeof d === "string" ? d : Array.isArray(d) ? d.map((x) => x.msg).join("; ") : res.statusText;
    const err = new ApiError(`${text} (HTTP ${res.status})`, res.status);
    err.code = body?.code;
    err.sessionId = body?.session_id ?? (body?.code === "idempotency_mismatch" ? Number(/session (\d+)/.exec(text)?.[1]) || null : null);
    throw err;
  }
  return { session: body, replayed: res.headers.get("Idempotent-Replay") === "true" };
}

// The error, with a link to the session it stored (if any) and to the time-offset field
// when the message asks for it.
function importError(e, offset) {
  const box = errorBox(e);
  if (e.sessionId) {
    box.append(" ", h("a", { href: `#/sessions/${e.sessionId}`, id: "import-error-session" },
      e.code === "idempotency_mismatch" ? `Open session ${e.sessionId}` : `Open the stored session ${e.sessionId}`));
  }
  if (/time.offset/i.test(e.message)) {
    box.append(" ", h("a", { href: "#import-time-offset", id: "import-error-offset", onclick: (ev) => { ev.preventDefault(); offset.focus(); offset.scrollIntoView({ block: "center" }); } },
      "Set the time offset"));
  }
  return box;
}

async function showResult(s, out, replayed = false) {
  const id = s.id;
  let result = null;
  let problem = null;
  try { result = await get(`sessions/${id}/result`); } catch (e) { problem = e; }
  const v = result?.verdict;
  const max = result?.evaluation?.max_rmse ?? {};
  const untracked = result?.evaluation?.untracked ?? [];
  out.replaceChildren(h("section", { class: "panel", id: "import-done", "data-session-id": id },
    h("h2", {}, replayed ? `Already imported as session ${id}` : `Imported as session ${id}`),
    replayed ? h("p", { class: "notice", id: "import-replayed" }, "The same files with the same options were imported before; nothing new was stored.") : null,
    v ? h("div", { class: "verdict" },
      h("span", { class: `big ${v.status}`, "data-status": v.status }, h("span", { "aria-hidden": "true" }, `${STATUS[v.status].icon} `), STATUS[v.status].text.toUpperCase()),
      h("span", {}, `${v.n_judged} poses judged against ${v.profile} v${v.profile_version}`)) : null,
    v?.reasons?.length ? h("ul", { class: "reasons" }, v.reasons.map((r) => h("li", {}, r.message))) : null,
    result ? h("div", { class: "table-wrap" }, h("table", { id: "import-max-rmse" },
      h("thead", {}, h("tr", {}, AXES.map((a) => h("th", {}, `Max RMSE ${AXIS_LABEL[a]}`)))),
      h("tbody", {}, h("tr", {}, AXES.map((a) => h("td", { class: "num" }, fmtNum(max[a]))))))) : null,
    untracked.length ? h("p", { class: "error" }, `Untracked poses: ${untracked.join(", ")}`) : null,
    problem ? errorBox(problem) : null,
    h("p", {}, h("a", { href: `#/sessions/${id}` }, "Open the full result"))));
}
