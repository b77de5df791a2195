// One place that knows the API's field names, so the pages read plain values.
export const sessionTime = (s) => s?.finished_at ?? s?.completed_at ?? s?.started_at ?? s?.created_at ?? null;
import { get, items } from "./api.js";

// Names of users by id. Only admins may list users; others see "user N".
let userNames = null;
export async function loadUserNames(role) {
  if (userNames || role !== "admin") return;
  try {
    userNames = new Map(items(await get("users?limit=500")).map((u) => [u.id, u.name]));
  } catch {
    userNames = new Map();
  }
}
export const sessionOperator = (s) => {
  if (s?.requested_by_name) return s.requested_by_name;
  const id = s?.requested_by_id;
  if (id === null || id === undefined) return s?.source === "import" ? "import" : "the scheduler";
  return userNames?.get(id) ?? `user ${id}`;
};
export const sessionVerdict = (s) => {
  const v = s?.verdict ?? s?.result?.verdict;
  return typeof v === "string" ? v : (v?.status ?? null);
};
export const lightsOf = (s) => {
  const c = s?.conditions ?? {};
  const v = c.room_lights ?? c.lights ?? c.lights_on;
  if (v === true || v === "on") return "on";
  if (v === false || v === "off") return "off";
  return "unknown";
};
export const FINAL = new Set(["completed", "failed", "aborted", "interrupted"]);

// Trend answer → plain points.
export function trendPoints(tr) {
  const pts = tr?.points ?? [];
  return pts.filter((p) => p.value !== null && p.value !== undefined).map((p) => ({
    session_id: p.session_id ?? p.id,
    t: p.at ?? p.timestamp ?? p.t,
    value: p.value,
    verdict: p.verdict?.status ?? p.verdict ?? p.status ?? null,
    lights: lightsOf(p),
  }));
}
const UNIT = { mm: "mm", deg: "°", s: "s" };
export function trendLevels(tr) {
  return { tol: tr?.tolerance ?? null, act: tr?.action ?? null, unit: UNIT[tr?.unit] ?? tr?.unit ?? "" };
}
