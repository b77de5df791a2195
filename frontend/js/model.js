// One place that knows the API's field names, so the pages read plain values.
export const sessionTime = (s) => s?.finished_at ?? s?.completed_at ?? s?.started_at ?? s?.created_at ?? null;
export const sessionOperator = (s) =>
  s?.requested_by_name ?? s?.requested_by?.name ?? s?.operator ?? s?.user?.name ?? s?.requested_by ?? "—";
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

// Today's status of a device from its newest completed session and its QA frequency.
export function dailyStatus(device, lastCompleted, now = new Date()) {
  if (!lastCompleted) return "overdue";
  const t = new Date(sessionTime(lastCompleted));
  const freqDays = Number(device.qa_frequency_days ?? device.frequency_days ?? 1) || 1;
  const midnight = (d) => new Date(d.getFullYear(), d.getMonth(), d.getDate()).getTime();
  const days = Math.round((midnight(now) - midnight(t)) / 86400000);
  if (days <= 0) return sessionVerdict(lastCompleted) ?? "none";
  return days > freqDays ? "overdue" : "pending";
}

// Trend answer → plain points.
export function trendPoints(tr) {
  const pts = tr?.points ?? [];
  return pts.map((p) => ({
    session_id: p.session_id ?? p.id,
    t: p.timestamp ?? p.t ?? p.time ?? p.finished_at,
    value: p.value,
    verdict: p.verdict?.status ?? p.verdict ?? p.status ?? null,
    lights: lightsOf(p),
  }));
}
export function trendLevels(tr) {
  const lv = tr?.levels ?? tr;
  return {
    tol: lv?.tolerance ?? lv?.tolerance_level ?? lv?.tol ?? null,
    act: lv?.action ?? lv?.action_level ?? lv?.act ?? null,
    unit: tr?.unit ?? (String(tr?.metric ?? "").endsWith("_deg") ? "°" : "mm"),
  };
}
