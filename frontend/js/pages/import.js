// Import recorded data: the CSV pair, PLUS .igs.mha or AlignRT deltas, with the device's mapping.
import { get, items, request } from "../api.js";
import { AXES, AXIS_LABEL, errorBox, fmtNum, h, loading, mount, STATUS } from "../ui.js";

const FORMATS = [
  ["trackqa", "trackqa CSV pair (poses.csv + frames.csv)"],
  ["plus", "PLUS sequence metafile (.igs.mha) for the frames"],
  ["alignrt", "AlignRT real-time deltas (RealTimeDeltas_*.txt) for the frames"],
];

export async function importPage(q) {
  const [devices, profiles] = await Promise.all([get("devices"), get("profiles")]).then((xs) => xs.map(items));
  const wanted = q.get("device");
  const device = h("select", { id: "import-device", name: "device", required: true },
    devices.map((d) => h("option", { value: d.id, selected: String(d.id) === wanted || undefined }, d.name)));
  const format = h("select", { id: "import-format", name: "format" }, FORMATS.map(([v, t]) => h("option", { value: v }, t)));
  const profile = h("select", { id: "import-profile", name: "profile" }, profiles.map((p) => h("option", { value: p.name, selected: p.name === "srs" || undefined }, `${p.name} v${p.version}`)));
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
    fd.append("format", format.value);
    fd.append("profile", profile.value);
    if (format.value === "plus" && transform.value.trim()) fd.append("transform", transform.value.trim());
    if (format.value === "alignrt" && mapping.value.trim()) fd.append("mapping", mapping.value.trim());
    if (lights.value) fd.append("conditions", JSON.stringify({ room_lights: lights.value }));
    submit.disabled = true;
    out.replaceChildren(loading("Uploading and analysing…"));
    try {
      // A retried click must not create a duplicate session.
      const key = `${device.value}-${poses.files[0].name}-${poses.files[0].size}-${frames.files[0].name}-${frames.files[0].size}-${frames.files[0].lastModified}`;
      const s = await request("POST", `devices/${device.value}/imports`, { form: fd, headers: { "Idempotency-Key": key } });
      showResult(s, out);
    } catch (e) {
      out.replaceChildren(errorBox(e));
    } finally {
      submit.disabled = false;
    }
  } },
  h("div", { class: "row" }, h("label", {}, "Device", device), h("label", {}, "Format", format), h("label", {}, "Tolerance profile", profile)),
  h("div", { class: "row" }, h("label", {}, "PLUS transform name", transform), h("label", {}, "Axis mapping override", mapping),
    h("label", {}, "Room lights", lights)),
  mappingNote,
  h("div", { class: "row" }, h("label", {}, "Poses (poses.csv)", poses), h("label", {}, "Frames (frames.csv, .igs.mha or AlignRT .txt)", frames), submit));
  mount(h("h1", {}, "Import recorded data"), form, out);
  showFields();
}

async function showResult(s, out) {
  const id = s.id;
  let result = null;
  let problem = null;
  try { result = await get(`sessions/${id}/result`); } catch (e) { problem = e; }
  const v = result?.verdict;
  const max = result?.evaluation?.max_rmse ?? {};
  const untracked = result?.evaluation?.untracked ?? [];
  out.replaceChildren(h("section", { class: "panel", id: "import-done", "data-session-id": id },
    h("h2", {}, `Imported as session ${id}`),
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
