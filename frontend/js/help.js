// Short in-app help for the terms of the result page (the method is in docs/method.md).
import { h } from "./ui.js";

export const TERMS = {
  dHN: ["δHN", "The lever arm: where the tracked marker (or surface centroid) sits relative to the phantom's control point, in phantom coordinates. Long lever arms turn small rotation errors into large position errors."],
  dAM: ["δAM", "Where the marker was at the phantom's home pose, seen from the tracker (its frame A). Together with R_HA it ties the tracker's coordinates to the phantom's."],
  uRHA: ["u(R_HA)", "The standard uncertainty (1σ) of the calibrated rotation from tracker to phantom axes, per axis, in degrees. If it is large, the calibration poses did not pin the rotation down and every error inherits it."],
  refAchieved: ["reference: achieved", "Errors are measured against the pose the phantom reports it reached (its encoders) instead of the pose it was asked for. That separates the tracker's error from the phantom's own positioning error."],
};

// A collapsed glossary of the given terms, e.g. glossary("dHN", "dAM").
export function glossary(...keys) {
  return h("details", { class: "glossary", "data-help": keys.join(" ") },
    h("summary", {}, "What do these mean?"),
    h("dl", {}, keys.flatMap((k) => [h("dt", {}, TERMS[k][0]), h("dd", {}, TERMS[k][1])])));
}
