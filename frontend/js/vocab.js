// The API's vocabulary, generated from its OpenAPI schema by `trackqa schema vocab-js`.
// Do not edit: a test regenerates it and fails when this file differs.

export const SessionStatus = Object.freeze(["queued", "running", "analyzing", "completed", "failed", "aborted", "interrupted"]);
export const SessionSource = Object.freeze(["acquisition", "import"]);
export const VerdictStatus = Object.freeze(["ok", "tolerance", "action"]);
export const ReviewState = Object.freeze(["unreviewed", "approved", "rejected"]);
export const ReviewDecision = Object.freeze(["approve", "reject", "comment"]);
export const Role = Object.freeze(["viewer", "operator", "physicist", "admin"]);
export const DeviceKind = Object.freeze(["ir", "surface"]);
export const Attachment = Object.freeze(["server", "agent"]);
export const CalibrationMethod = Object.freeze(["joint", "sequential"]);
export const Reference = Object.freeze(["intended", "achieved"]);
export const Phase = Object.freeze(["calibration-translation", "calibration-rotation", "evaluation"]);
export const ScheduleKind = Object.freeze(["daily", "weekly", "monthly", "interval"]);
export const DueStatus = Object.freeze(["upcoming", "due", "overdue"]);
/** Statuses a session ends in. */
export const TERMINAL_STATUSES = Object.freeze(["completed", "failed", "aborted", "interrupted"]);
/** The six-vector's components, in order. */
export const AXES = Object.freeze(["lr_mm", "si_mm", "ap_mm", "pitch_deg", "roll_deg", "yaw_deg"]);
