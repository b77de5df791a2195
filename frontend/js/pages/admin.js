// Admin: devices, phantoms, tolerance profiles (a new version on every edit), users and tokens.
import { del, get, items, patch, post } from "../api.js";
import { errorBox, fmtTime, h, loading, mount } from "../ui.js";
import { state } from "../state.js";
import { DeviceKind, Role } from "../vocab.js";

export async function adminPage() {
  tokenNote.replaceChildren();
  const role = state.user?.role;
  if (role !== "physicist" && role !== "admin") {
    mount(h("h1", {}, "Admin"), errorBox(new Error(`The admin pages are for physicists and admins; you are signed in as ${role}.`)));
    return;
  }
  const sections = [section("Devices", devicesPanel), section("Phantoms", phantomsPanel), section("Tolerance profiles", profilesPanel)];
  if (role === "admin") sections.push(section("Users and tokens", usersPanel));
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
function smallForm(fields, submitText, onSubmit) {
  const inputs = {};
  const err = h("div");
  const form = h("form", { class: "row", onsubmit: async (ev) => {
    ev.preventDefault();
    err.replaceChildren();
    const values = {};
    for (const [name, , type] of fields) {
      const el = inputs[name];
      values[name] = type === "checkbox" ? el.checked : type === "number" ? (el.value === "" ? null : Number(el.value)) : el.value;
    }
    try { await onSubmit(values); } catch (e) { err.replaceChildren(errorBox(e)); }
  } },
  fields.map(([name, label, type, dflt]) => {
    const el = Array.isArray(type)
      ? h("select", { name }, type.map((o) => h("option", { value: o, selected: o === dflt || undefined }, o)))
      : h("input", { name, type: type || "text", value: type === "checkbox" ? undefined : (dflt ?? ""), checked: type === "checkbox" && dflt ? true : undefined, step: type === "number" ? "any" : undefined });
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

async function devicesPanel(body, reload) {
  const devices = items(await get("devices"));
  const toggle = (d) => h("button", { type: "button", onclick: async (ev) => {
    try { await patch(`devices/${d.id}`, { active: !d.active }); reload(); } catch (e) { ev.target.after(errorBox(e)); }
  } }, d.active === false ? "Activate" : "Deactivate");
  body.replaceChildren(
    table(["Name", "Kind", "Vendor / model", "Serial", "Room", "Tracker source", "QA every (days)", "Axis mapping", "Active", ""],
      devices.map((d) => [h("a", { href: `#/devices/${d.id}/trends` }, d.name), d.kind, `${d.vendor ?? ""} ${d.model ?? ""}`, d.serial ?? "", d.room ?? "",
        d.tracker_source ?? "—", d.qa_frequency_days ?? 1, d.axis_mapping ? (d.axis_mapping.spec ?? JSON.stringify(d.axis_mapping)) : "none", d.active === false ? "no" : "yes", toggle(d)])),
    ...devices.map((d) => h("details", { class: "edit", "data-device": d.id }, h("summary", {}, `Edit ${d.name}`),
      smallForm([["room", "Room", "text", d.room], ["tracker_source", "Tracker source", "text", d.tracker_source ?? ""],
        ["qa_frequency_days", "QA every (days)", "number", d.qa_frequency_days ?? 1],
        ["axis_mapping", "Axis mapping (e.g. x=-LAT,y=LNG,z=VRT; empty for none)", "text", d.axis_mapping?.spec ?? ""]],
      "Save", async (v) => {
        await patch(`devices/${d.id}`, { ...v, tracker_source: v.tracker_source || null,
          axis_mapping: v.axis_mapping.trim() ? { spec: v.axis_mapping.trim() } : null });
        reload();
      }))),
    h("h3", {}, "Add a device"),
    smallForm([["name", "Name"], ["kind", "Kind", [...DeviceKind], "ir"], ["vendor", "Vendor"], ["model", "Model"], ["serial", "Serial"],
      ["room", "Room"], ["tracker_source", "Tracker source", "text", "sim:polaris-like"], ["qa_frequency_days", "QA every (days)", "number", 1]],
    "Add device", async (v) => { await post("devices", v); reload(); }));
}

async function phantomsPanel(body, reload) {
  const phantoms = items(await get("phantoms"));
  body.replaceChildren(
    table(["Name", "Driver", "Port URL", "Run by", "Agent last heard", "Active"], phantoms.map((p) => [p.name, p.driver, p.port_url,
      h("span", { class: "attachment", "data-attachment": p.attachment ?? "server" }, p.attachment === "agent" ? "room agent" : "server"),
      p.attachment === "agent" ? (p.agent_seen_at ? fmtTime(p.agent_seen_at) : "never") : "—",
      p.active === false ? "no" : "yes"])),
    h("h3", {}, "Add a phantom"),
    smallForm([["name", "Name"], ["driver", "Driver", "text", "hexapod"], ["port_url", "Port URL", "text", "sim://"],
      ["attachment", "Run by", ["server", "agent"], "server"]],
      "Add phantom", async (v) => { await post("phantoms", v); reload(); }));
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
      "Add profile", async (v) => { await post("profiles", v); reload(); }));
}

const tokenNote = h("div", { id: "new-token", "aria-live": "polite" });

async function usersPanel(body, reload) {
  const [users, tokens] = await Promise.all([get("users"), get("tokens")]).then((xs) => xs.map(items));
  const showToken = (who, secret) => tokenNote.replaceChildren(h("div", { class: "notice" },
    `New token for ${who} (shown once, copy it now): `, h("code", {}, secret)));
  const tokenBtn = (u) => h("button", { type: "button", onclick: async (ev) => {
    try {
      const a = await post("tokens", { user_id: u.id, name: "dashboard" });
      await reload();
      showToken(u.name, a.token);
    } catch (e) { ev.target.after(errorBox(e)); }
  } }, "New token");
  const tokensOf = (u) => tokens.filter((t) => t.user_id === u.id).map((t) => h("div", { class: "small" },
    `${t.prefix}… ${t.name ?? ""} (${fmtTime(t.created_at)}${t.expires_at ? `, expires ${fmtTime(t.expires_at)}` : ""}) `,
    h("button", { type: "button", "aria-label": `Revoke token ${t.prefix} of ${u.name}`, onclick: async (ev) => {
      try { await del(`tokens/${t.id}`); reload(); } catch (e) { ev.target.after(errorBox(e)); }
    } }, "Revoke")));
  body.replaceChildren(
    table(["Name", "Role", "Active", "Created", "API tokens", ""],
      users.map((u) => [u.name, u.role, u.active === false ? "no" : "yes", fmtTime(u.created_at), tokensOf(u), tokenBtn(u)])),
    tokenNote,
    h("h3", {}, "Add a user"),
    smallForm([["name", "Name"], ["role", "Role", [...Role], "operator"]],
      "Add user", async (v) => { const a = await post("users", v); await reload(); showToken(v.name, a.token); }));
}
