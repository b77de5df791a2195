// Admin: devices, phantoms, protocols (JSON upload), tolerance profiles (a new version on
// every edit), users and tokens. Every change is checked and audited by the server; this
// page only asks and shows its answer.
import { del, get, items, patch, post, put, qs } from "../api.js";
import { current, errorBox, fmtTime, h, loading, mount } from "../ui.js";
import { atLeast, state } from "../state.js";
import { Attachment, DeviceKind, Role } from "../vocab.js";

const ROLES = [...Role];

export async function adminPage() {
  const ours = current(); // the navigation this render belongs to
  tokenNote.replaceChildren();
  const role = state.user?.role;
  if (!atLeast("physicist")) {
    mount(h("h1", {}, "Admin"), errorBox(new Error(`The admin pages are for physicists and admins; you are signed in as ${role}.`)));
    return;
  }
  const sections = [section("Devices", devicesPanel), section("Phantoms", phantomsPanel),
    section("Protocols", protocolsPanel), section("Tolerance profiles", profilesPanel)];
  if (role === "admin") sections.push(section("Users and tokens", usersPanel));
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(h("h1", {}, "Admin"), ...sections.map((s) => s.el));
  await Promise.all(sections.map((s) => s.load()));
}

function section(title, fill) {
  const body = h("div", {}, loading());
  const el = h("section", { class: "panel", id: `admin-${title.split(" ")[0].toLowerCase()}` }, h("h2", {}, title), body);
  const load = async () => {
    try { await fill(body, load); } catch (e) { body.replaceChildren(errorBox(e)); }
  };
  return { el, load };
}

// A small form: fields are [name, label, type | [options], default].
function smallForm(fields, submitText, onSubmit, attrs = {}) {
  const inputs = {};
  const err = h("div");
  const form = h("form", { class: "row", ...attrs, onsubmit: async (ev) => {
    ev.preventDefault();
    err.replaceChildren();
    const values = {};
    for (const [name, , type] of fields) {
      const el = inputs[name];
      values[name] = type === "checkbox" ? el.checked : type === "number" ? (el.value === "" ? null : Number(el.value))
        : type === "file" ? el.files[0] : el.value;
    }
    try { await onSubmit(values, form); } catch (e) { err.replaceChildren(errorBox(e)); }
  } },
  fields.map(([name, label, type, dflt]) => {
    const el = Array.isArray(type)
      ? h("select", { name }, type.map((o) => {
        const [value, text] = Array.isArray(o) ? o : [o, o];
        return h("option", { value, selected: String(value) === String(dflt) || undefined }, text);
      }))
      : h("input", { name, type: type || "text", value: ["checkbox", "file"].includes(type) ? undefined : (dflt ?? ""),
        checked: type === "checkbox" && dflt ? true : undefined, step: type === "number" ? "any" : undefined,
        accept: type === "file" ? ".json,application/json" : undefined,
        autocomplete: type === "password" ? "new-password" : undefined });
    inputs[name] = el;
    return h("label", { class: type === "checkbox" ? "inline" : "" }, label, el);
  }),
  h("button", { type: "submit" }, submitText), err);
  return form;
}

function table(cols, rows) {
  return h("div", { class: "table-wrap" }, h("table", {},
    h("thead", {}, h("tr", {}, cols.map((c) => h("th", {}, c)))),
    h("tbody", {}, rows.map((r) => h("tr", {}, r.map((c) => h("td", {}, c)))))));
}

// A button whose failure is shown next to it, not lost.
function action(text, run, attrs = {}) {
  const btn = h("button", { type: "button", ...attrs, onclick: async () => {
    btn.parentElement?.querySelector(".error")?.remove();
    try { await run(); } catch (e) { btn.after(errorBox(e)); }
  } }, text);
  return btn;
}

const activeToggle = (path, row, reload) => action(row.active === false ? "Activate" : "Deactivate",
  async () => { await patch(`${path}/${row.id}`, { active: !(row.active !== false) }); reload(); },
  { "aria-label": `${row.active === false ? "Activate" : "Deactivate"} ${row.name}` });

// Delete asks first; the server refuses (409) what sessions refer to, and says so.
const deleteButton = (path, row, reload) => action("Delete", async () => {
  if (!window.confirm(`Delete ${row.name}? This cannot be undone.`)) return;
  await del(`${path}/${row.id}`);
  reload();
}, { class: "danger", "aria-label": `Delete ${row.name}`, "data-delete": row.id });

const mappingText = (m) => (m ? (m.spec ?? Object.entries(m).map(([k, v]) => `${k}=${v}`).join(",")) : "");

async function devicesPanel(body, reload) {
  const devices = items(await get("devices?limit=500"));
  body.replaceChildren(
    table(["Name", "Kind", "Vendor / model", "Serial", "Room", "Tracker source", "QA every (days)", "Axis mapping", "Active", ""],
      devices.map((d) => [h("a", { href: `#/devices/${d.id}/trends` }, d.name), d.kind, `${d.vendor ?? ""} ${d.model ?? ""}`, d.serial ?? "", d.room ?? "",
        d.tracker_source ?? "—", d.qa_frequency_days ?? 1, mappingText(d.axis_mapping) || "none", d.active === false ? "no" : "yes",
        h("span", { class: "actions" }, activeToggle("devices", d, reload), deleteButton("devices", d, reload))])),
    h("p", { class: "muted small" }, "A device that sessions were recorded on cannot be deleted, because its records must keep it: deactivate it instead."),
    ...devices.map((d) => h("details", { class: "edit", "data-device": d.id }, h("summary", {}, `Edit ${d.name}`),
      smallForm([["name", "Name", "text", d.name], ["kind", "Kind", [...DeviceKind], d.kind], ["vendor", "Vendor", "text", d.vendor],
        ["model", "Model", "text", d.model], ["serial", "Serial", "text", d.serial], ["room", "Room", "text", d.room],
        ["tracker_source", "Tracker source", "text", d.tracker_source ?? ""],
        ["qa_frequency_days", "QA every (days)", "number", d.qa_frequency_days ?? 1],
        ["axis_mapping", "Axis mapping (e.g. x=-LAT,y=LNG,z=VRT; empty for none)", "text", mappingText(d.axis_mapping)]],
      "Save", async (v) => {
        await patch(`devices/${d.id}`, { ...v, tracker_source: v.tracker_source.trim() || null,
          axis_mapping: v.axis_mapping.trim() ? { spec: v.axis_mapping.trim() } : null });
        reload();
      }))),
    h("h3", {}, "Add a device"),
    smallForm([["name", "Name"], ["kind", "Kind", [...DeviceKind], "ir"], ["vendor", "Vendor"], ["model", "Model"], ["serial", "Serial"],
      ["room", "Room"], ["tracker_source", "Tracker source", "text", "sim:polaris-like"], ["qa_frequency_days", "QA every (days)", "number", 1],
      ["axis_mapping", "Axis mapping (optional)", "text", ""]],
    "Add device", async (v) => {
      await post("devices", { ...v, tracker_source: v.tracker_source.trim() || null,
        axis_mapping: v.axis_mapping.trim() ? { spec: v.axis_mapping.trim() } : null });
      reload();
    }, { id: "add-device" }));
}

async function phantomsPanel(body, reload) {
  const phantoms = items(await get("phantoms?limit=500"));
  body.replaceChildren(
    table(["Name", "Driver", "Port URL", "Run by", "Agent last heard", "Active", ""], phantoms.map((p) => [p.name, p.driver, p.port_url,
      h("span", { class: "attachment", "data-attachment": p.attachment ?? "server" }, p.attachment === "agent" ? "room agent" : "server"),
      p.attachment === "agent" ? (p.agent_seen_at ? fmtTime(p.agent_seen_at) : "never") : "—",
      p.active === false ? "no" : "yes",
      h("span", { class: "actions" }, activeToggle("phantoms", p, reload), deleteButton("phantoms", p, reload))])),
    ...phantoms.map((p) => h("details", { class: "edit", "data-phantom": p.id }, h("summary", {}, `Edit ${p.name}`),
      smallForm([["name", "Name", "text", p.name], ["driver", "Driver", "text", p.driver], ["port_url", "Port URL", "text", p.port_url],
        ["attachment", "Run by", [...Attachment], p.attachment ?? "server"]],
      "Save", async (v) => { await patch(`phantoms/${p.id}`, v); reload(); }))),
    h("h3", {}, "Add a phantom"),
    smallForm([["name", "Name"], ["driver", "Driver", "text", "hexapod"], ["port_url", "Port URL", "text", "sim://"],
      ["attachment", "Run by", [...Attachment], "server"]],
    "Add phantom", async (v) => { await post("phantoms", v); reload(); }, { id: "add-phantom" }));
}

// Protocols are edited as JSON: download one, change it, upload it as the next version.
// The server checks it, including that the chosen phantom's struts reach every pose.
const MAX_UPLOAD_BYTES = 1024 * 1024;

async function protocolsPanel(body, reload) {
  const [protocols, phantoms] = await Promise.all([get("protocols"), get("phantoms?active=true&limit=500")]);
  const note = h("div", { "aria-live": "polite" });
  const download = (p) => {
    const blob = new Blob([JSON.stringify(p.definition, null, 2)], { type: "application/json" });
    return h("a", { class: "small", href: URL.createObjectURL(blob), download: `${p.name}-v${p.version}.json` }, "JSON");
  };
  body.replaceChildren(
    table(["Name", "Version", "Poses", "Built in", "Description", ""], protocols.map((p) => [p.name, p.version,
      (p.definition?.poses ?? []).length, p.builtin ? "yes" : "no", p.definition?.description ?? "", download(p)])),
    h("h3", {}, "Upload a protocol (JSON)"),
    h("p", { class: "muted small" }, "A file like the downloaded ones: {\"name\", \"dwell_s\", \"poses\": [{\"pose_id\", \"phase\", \"lr_mm\", …}]}. ",
      "A known name is stored as its next version; stored versions never change."),
    smallForm([["file", "Protocol file", "file"],
      ["phantom_id", "Check reach on", [["", "the default hexapod"], ...items(phantoms).map((p) => [p.id, p.name])], ""]],
    "Upload", async (v) => {
      note.replaceChildren();
      if (!v.file) throw new Error("Choose a protocol file first.");
      if (v.file.size > MAX_UPLOAD_BYTES) throw new Error(`The file is ${Math.round(v.file.size / 1024)} kB; a protocol file has at most 1024 kB.`);
      let def;
      try { def = JSON.parse(await v.file.text()); } catch (e) { throw new Error(`The file is not valid JSON: ${e.message}`); }
      if (!def || typeof def !== "object" || Array.isArray(def) || typeof def.name !== "string") {
        throw new Error("The file must hold one protocol object with a \"name\".");
      }
      const known = protocols.some((p) => p.name === def.name);
      const q = qs({ phantom_id: v.phantom_id });
      const row = known ? await post(`protocols/${encodeURIComponent(def.name)}/versions${q}`, def) : await post(`protocols${q}`, def);
      await reload();
      body.querySelector("[aria-live]")?.replaceChildren(h("div", { class: "notice" }, `Stored ${row.name} version ${row.version} (${row.definition.poses.length} poses).`));
    }, { id: "upload-protocol" }),
    note);
}

const PROFILE_FIELDS = [
  ["translation_tolerance_mm", "Translation tolerance (mm)"], ["translation_action_mm", "Translation action (mm)"],
  ["rotation_tolerance_deg", "Rotation tolerance (°)"], ["rotation_action_deg", "Rotation action (°)"],
  ["workspace_translation_mm", "Judged workspace ‖t‖∞ (mm)"], ["workspace_rotation_deg", "Judged workspace angle (°)"],
];

const profileDef = (p) => p.definition ?? p;

async function profilesPanel(body, reload) {
  const profiles = items(await get("profiles"));
  // Editing never changes a stored version: saving stores the next version of the profile.
  const edit = (p) => {
    const d = profileDef(p);
    return h("details", { class: "edit", "data-profile": p.name }, h("summary", {}, `Edit ${p.name} (saves v${p.version + 1})`),
      smallForm([...PROFILE_FIELDS.map(([k, label]) => [k, label, "number", d[k]]), ["description", "Description", "text", d.description ?? ""]],
        `Save as v${p.version + 1}`, async (v) => { await post(`profiles/${encodeURIComponent(p.name)}/versions`, { ...d, ...v, name: p.name }); reload(); }));
  };
  body.replaceChildren(
    table(["Name", "Version", ...PROFILE_FIELDS.map(([, l]) => l), "Description"],
      profiles.map((p) => { const d = profileDef(p); return [p.name, p.version, ...PROFILE_FIELDS.map(([k]) => d[k] ?? "—"), d.description ?? ""]; })),
    ...profiles.map(edit),
    h("h3", {}, "Add a profile"),
    smallForm([["name", "Name"], ...PROFILE_FIELDS.map(([k, label]) => [k, label, "number", ""]), ["description", "Description"]],
      "Add profile", async (v) => { await post("profiles", v); reload(); }, { id: "add-profile" }));
}

const tokenNote = h("div", { id: "new-token", "aria-live": "polite" });

async function usersPanel(body, reload) {
  const [users, tokens] = await Promise.all([get("users?limit=500"), get("tokens?limit=500")]).then((xs) => xs.map(items));
  const showToken = (who, secret) => tokenNote.replaceChildren(h("div", { class: "notice" },
    `New token for ${who} (shown once, copy it now): `, h("code", {}, secret)));
  const tokenBtn = (u) => action("New token", async () => {
    const a = await post("tokens", { user_id: u.id, name: "dashboard" });
    await reload();
    showToken(u.name, a.token);
  }, { "aria-label": `New token for ${u.name}` });
  const tokensOf = (u) => tokens.filter((t) => t.user_id === u.id).map((t) => h("div", { class: "small" },
    `${t.prefix}… ${t.name ?? ""} (${fmtTime(t.created_at)}${t.expires_at ? `, expires ${fmtTime(t.expires_at)}` : ""}) `,
    action("Revoke", async () => { await del(`tokens/${t.id}`); reload(); }, { "aria-label": `Revoke token ${t.prefix} of ${u.name}` })));
  const self = (u) => u.id === state.user?.id;
  const roleSelect = (u) => {
    const sel = h("select", { "aria-label": `Role of ${u.name}`, "data-role-of": u.name, disabled: self(u) || undefined,
      onchange: async () => {
        sel.parentElement.querySelector(".error")?.remove();
        try { await patch(`users/${u.id}`, { role: sel.value }); reload(); } catch (e) { sel.after(errorBox(e)); sel.value = u.role; }
      } }, ROLES.map((r) => h("option", { value: r, selected: r === u.role || undefined }, r)));
    return sel;
  };
  const passwordForm = (u) => h("details", { class: "edit", "data-password-of": u.name }, h("summary", {}, "Set password"),
    smallForm([["password", `New password for ${u.name} (at least 10 characters)`, "password", ""]], "Save password", async (v, form) => {
      await put(`users/${u.id}/password`, { password: v.password });
      form.replaceWith(h("div", { class: "notice" }, `Password of ${u.name} set; their browser sessions have ended.`));
    }));
  body.replaceChildren(
    table(["Name", "Role", "Active", "Created", "Password", "API tokens", ""],
      users.map((u) => [u.name, roleSelect(u), u.active === false ? "no" : "yes", fmtTime(u.created_at), passwordForm(u), tokensOf(u),
        h("span", { class: "actions" }, tokenBtn(u), self(u) ? null : activeToggle("users", u, reload))])),
    h("p", { class: "muted small" }, "A deactivated user's tokens and browser sessions stop working at once; activating them again restores the tokens."),
    tokenNote,
    h("h3", {}, "Add a user"),
    smallForm([["name", "Name"], ["role", "Role", ROLES, "operator"], ["password", "Password (optional)", "password", ""]],
      "Add user", async (v) => {
        const a = await post("users", { name: v.name, role: v.role });
        if (v.password) await put(`users/${a.user.id}/password`, { password: v.password });
        await reload();
        showToken(v.name, a.token);
      }, { id: "add-user" }));
}
