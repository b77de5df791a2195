// A device's QA set-up: its run-form defaults (phantom, protocol, profile) and its
// schedules (daily, weekly, monthly, every N days, with a due window). Physicists and
// admins change them; the server checks every value and audits every change.
import { del, get, items, patch, post } from "../api.js";
import { current, errorBox, h, mount, statusBadge } from "../ui.js";
import { state } from "../state.js";

const KINDS = [["daily", "Daily"], ["weekly", "Weekly"], ["monthly", "Monthly"], ["interval", "Every N days"]];
const ROLE_RANK = { viewer: 0, operator: 1, physicist: 2, admin: 3 };
const DUE_LOOK = { overdue: "overdue", due: "pending", upcoming: "ok" };

const opt = (value, text, selected) => h("option", { value, selected: selected || undefined }, text);

export async function schedulesPage(deviceId) {
  const ours = current(); // the navigation this render belongs to
  const id = encodeURIComponent(deviceId);
  const [device, schedules, phantoms, protocols, profiles, due] = await Promise.all([
    get(`devices/${id}`), get(`devices/${id}/schedules`), get("phantoms?limit=500"),
    get("protocols"), get("profiles"), get(`due?device_id=${id}`),
  ]);
  const canEdit = (ROLE_RANK[state.user?.role] ?? -1) >= ROLE_RANK.physicist;
  const reload = () => window.dispatchEvent(new HashChangeEvent("hashchange"));
  const names = (xs) => items(xs).map((x) => x.name);
  const protocolNames = names(protocols);

  // Defaults of the run form.
  const pick = (elId, values, chosen, none) => h("select", { id: elId, disabled: !canEdit || undefined },
    opt("", none, !chosen), values.map(([v, t]) => opt(v, t, String(v) === String(chosen ?? ""))));
  const dPhantom = pick("def-phantom", items(phantoms).map((p) => [p.id, p.name]), device.default_phantom_id, "— first active —");
  const dProtocol = pick("def-protocol", protocolNames.map((n) => [n, n]), device.default_protocol_name, "— as last time —");
  const dProfile = pick("def-profile", names(profiles).map((n) => [n, n]), device.default_profile_name, "— as last time —");
  const defErr = h("div");
  const defaults = h("form", { class: "panel", id: "device-defaults", onsubmit: async (ev) => {
    ev.preventDefault();
    defErr.replaceChildren();
    try {
      await patch(`devices/${id}`, {
        default_phantom_id: dPhantom.value ? Number(dPhantom.value) : null,
        default_protocol_name: dProtocol.value || null,
        default_profile_name: dProfile.value || null,
      });
      defErr.replaceChildren(h("p", { id: "def-saved", role: "status" }, "Saved: the run form proposes these for this device."));
    } catch (e) { defErr.replaceChildren(errorBox(e)); }
  } },
  h("h2", {}, "Run-form defaults"),
  h("div", { class: "row" }, h("label", {}, "Phantom", dPhantom), h("label", {}, "Protocol", dProtocol),
    h("label", {}, "Tolerance profile", dProfile),
    canEdit ? h("button", { type: "submit", id: "def-save" }, "Save defaults") : null),
  defErr);

  // One editable row per schedule, and an empty one to add.
  const stateOf = new Map(items(due).map((x) => [x.schedule_id, x]));
  const row = (s) => {
    const kind = h("select", { class: "s-kind", disabled: !canEdit || undefined }, KINDS.map(([v, t]) => opt(v, t, v === (s?.kind ?? "daily"))));
    const every = h("input", { class: "s-every", type: "number", min: 1, max: 366, step: 1, value: s?.every_n_days ?? "", disabled: !canEdit || undefined, "aria-label": "Every N days" });
    const windowDays = h("input", { class: "s-window", type: "number", min: 0, max: 366, step: 1, value: s?.window_days ?? 0, disabled: !canEdit || undefined, "aria-label": "Due window (days)" });
    const name = h("input", { class: "s-name", type: "text", maxlength: 100, value: s?.name ?? "", disabled: !canEdit || undefined, "aria-label": "Name" });
    const protocol = h("select", { class: "s-protocol", disabled: !canEdit || undefined, "aria-label": "Protocol that counts" },
      opt("", "any protocol", !s?.protocol_name), protocolNames.map((n) => opt(n, n, n === s?.protocol_name)));
    const sync = () => { every.disabled = !canEdit || kind.value !== "interval"; if (every.disabled) every.value = ""; };
    kind.addEventListener("change", sync);
    sync();
    if (s?.kind === "interval") every.value = s.every_n_days;
    const err = h("td", { class: "small" });
    const body = () => ({
      name: name.value, kind: kind.value, window_days: Number(windowDays.value),
      every_n_days: kind.value === "interval" ? Number(every.value) : null,
      protocol_name: protocol.value || null,
    });
    const act = async (fn) => {
      err.replaceChildren();
      try { await fn(); reload(); } catch (e) { err.replaceChildren(errorBox(e)); }
    };
    const st = s ? stateOf.get(s.id) : null;
    return h("tr", { "data-schedule-id": s?.id ?? "new" },
      h("td", {}, name), h("td", {}, kind), h("td", {}, every), h("td", {}, windowDays), h("td", {}, protocol),
      h("td", {}, st ? h("span", {}, statusBadge(DUE_LOOK[st.status] ?? "none", st.status), ` ${st.due_date}`) : (s ? "inactive" : "")),
      h("td", {}, canEdit ? (s
        ? [h("button", { type: "button", class: "s-save", onclick: () => act(() => patch(`schedules/${s.id}`, body())) }, "Save"), " ",
          h("button", { type: "button", class: "s-delete danger", onclick: () => act(() => del(`schedules/${s.id}`)) }, "Delete")]
        : h("button", { type: "button", class: "s-add primary", onclick: () => act(() => post(`devices/${id}/schedules`, body())) }, "Add"))
        : null),
      err);
  };
  const list = items(schedules);
  const implicit = !list.length && items(due)[0];
  if (ours !== current()) return; // the user has moved on: do not cover the newer page
  mount(
    h("h1", {}, `${device.name}: QA set-up`),
    defaults,
    h("section", { class: "panel", id: "device-schedules" },
      h("h2", {}, "Schedules"),
      implicit ? h("p", { class: "muted" }, `No schedule of its own: due every ${device.qa_frequency_days ?? 1} day(s), ${implicit.status} (${implicit.due_date}).`) : null,
      h("div", { class: "table-wrap" }, h("table", {},
        h("thead", {}, h("tr", {}, ["Name", "Kind", "Every N days", "Window (days)", "Counts", "Today", "", ""].map((c) => h("th", { scope: "col" }, c)))),
        h("tbody", {}, list.map(row), canEdit ? row(null) : null))),
      h("p", { class: "muted small" }, `Due dates are calendar dates in the clinic's time zone (${due.timezone}).`)),
  );
}
