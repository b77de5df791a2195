// One place that knows the API's field names (SessionOut, TrendPoint in the OpenAPI
// schema), so the pages read plain values.
// A session's time: when it ended, else when it started, else when it was asked for.
export const sessionTime = (s) => s?.finished_at ?? s?.started_at ?? s?.created_at ?? null;
import { get, items } from "./api.js";
import { TERMINAL_STATUSES } from "./vocab.js";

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
// SessionOut.verdict: the current result's verdict status, null without a result.
export const sessionVerdict = (s) => s?.verdict ?? null;
export const lightsOf = (s) => {
  const v = s?.conditions?.room_lights;  // what the run and import forms send
  return v === "on" || v === "off" ? v : "unknown";
};
export const FINAL = new Set(TERMINAL_STATUSES);

// Trend answer → plain points.
export function trendPoints(tr) {
  const pts = tr?.points ?? [];
  return pts.filter((p) => p.value !== null && p.value !== undefined).map((p) => ({
    session_id: p.session_id,
    t: p.at,
    value: p.value,
    verdict: p.verdict ?? null,
    lights: lightsOf(p),
  }));
}
const UNIT = { mm: "mm", deg: "°", s: "s" };
export function trendLevels(tr) {
  return { tol: tr?.tolerance ?? null, act: tr?.action ?? null, unit: UNIT[tr?.unit] ?? "" };
}
