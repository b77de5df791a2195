// Review and sign-off: the session page's review panel, the overview's Unreviewed queue,
// and the static copy of the 3D plot that printing uses (a WebGL canvas prints blank).
import { ApiError, get, items, post, qs } from "../api.js";
import { errorBox, fmtTime, h } from "../ui.js";
import { sessionOperator, sessionTime } from "../model.js";
import { atLeast } from "../state.js";

export const REVIEW = {
  unreviewed: { icon: "○", text: "Unreviewed", cls: "none" },
  approved: { icon: "✔", text: "Approved", cls: "ok" },
  rejected: { icon: "✖", text: "Rejected", cls: "action" },
};

export function reviewBadge(review) {
  const r = REVIEW[review] ?? REVIEW.unreviewed;
  return h("span", { class: `status ${r.cls}`, "data-review": review ?? "" }, h("span", { "aria-hidden": "true" }, r.icon), r.text);
}

const WORD = { approve: "Approved", reject: "Rejected", comment: "Comment" };

function record(r) {
  return h("li", { "data-decision": r.decision },
    h("strong", {}, WORD[r.decision] ?? r.decision), ` by ${r.user_name} (${r.user_role}) · ${fmtTime(r.at)}`,
    r.own_work && r.decision === "approve" ? h("span", { class: "muted small" }, " · own session, with the self-approval permission") : null,
    r.comment ? h("div", { class: "review-comment" }, r.comment) : null);
}

// The panel: state, the records of the current result (older results' records folded away),
// the sign-off form for physicists while unsigned, and a comment box that only appends.
export async function reviewPanel(session, reload) {
  const panel = h("section", { class: "panel", id: "review", "data-review": session.review ?? "" });
  let records = [];
  try {
    records = await get(`sessions/${session.id}/reviews`);
  } catch (e) {
    panel.append(h("h2", {}, "Review"), errorBox(e));
    return panel;
  }
  const mine = records.filter((r) => r.result_id === session.result_id);
  const older = records.filter((r) => r.result_id !== session.result_id);
  const signed = mine.find((r) => r.decision !== "comment");
  const out = h("div", { id: "review-out", "aria-live": "polite" });
  const send = (path, body, btns) => async () => {
    btns.forEach((b) => { b.disabled = true; });
    out.replaceChildren();
    try {
      await post(path, { ...body(), result_id: session.result_id });
      await reload();
    } catch (e) {
      out.replaceChildren(errorBox(e instanceof ApiError ? e : new Error(String(e))));
      btns.forEach((b) => { b.disabled = false; });
    }
  };
  const add = (...xs) => panel.append(...xs.filter((x) => x !== null && x !== undefined));
  add(
    h("h2", {}, "Review ", reviewBadge(session.review)),
    signed
      ? h("p", { id: "review-signed" }, `${WORD[signed.decision]} by ${signed.user_name} on ${fmtTime(signed.at)}. This result is locked: later words are appended as comments.`)
      : h("p", { class: "muted small" }, "This result has not been signed. A physicist approves or rejects it; approving a session you ran yourself needs the self-approval permission."),
    mine.length ? h("ul", { class: "review-records", id: "review-records" }, mine.map(record)) : null,
    older.length ? h("details", { class: "small" }, h("summary", {}, `${older.length} record(s) on earlier results of this session`),
      h("ul", { class: "review-records" }, older.map((r) => [h("li", { class: "muted" }, `result ${r.result_id}:`), record(r)]))) : null);
  if (!signed && atLeast("physicist")) {
    const comment = h("textarea", { id: "review-comment", rows: 2, maxlength: 2000, placeholder: "Comment (needed to reject)" });
    const approve = h("button", { type: "button", id: "review-approve", class: "primary" }, "Approve");
    const reject = h("button", { type: "button", id: "review-reject" }, "Reject");
    approve.addEventListener("click", send(`sessions/${session.id}/review`, () => ({ decision: "approve", comment: comment.value }), [approve, reject]));
    reject.addEventListener("click", send(`sessions/${session.id}/review`, () => ({ decision: "reject", comment: comment.value }), [approve, reject]));
    panel.append(h("div", { class: "review-form no-print" }, h("label", {}, "Sign-off comment", comment), h("div", { class: "row" }, approve, reject)));
  }
  if (atLeast("operator")) {
    const note = h("textarea", { id: "comment-text", rows: 2, maxlength: 2000, placeholder: "Add a comment (it is appended, never edited)" });
    const addBtn = h("button", { type: "button", id: "comment-add" }, "Add comment");
    addBtn.addEventListener("click", send(`sessions/${session.id}/comments`, () => ({ comment: note.value }), [addBtn]));
    panel.append(h("details", { class: "no-print", ...(signed ? { open: true } : {}) }, h("summary", {}, "Add a comment"),
      h("label", {}, "Comment", note), h("div", { class: "row" }, addBtn)));
  }
  panel.append(out);
  return panel;
}

// The overview's queue of results waiting for sign-off, newest first.
// ``asked``: the answer of GET /sessions?review=unreviewed&limit=10, when already asked for.
export async function reviewQueue(devices, asked = null) {
  const names = new Map(devices.map((d) => [d.id, d.name]));
  const panel = h("section", { class: "panel", id: "review-queue" }, h("h2", {}, "Unreviewed"));
  try {
    const page = await (asked ?? get(`sessions${qs({ review: "unreviewed", limit: 10 })}`));
    const list = items(page);
    const total = page?.total ?? list.length;
    panel.dataset.total = String(total);
    panel.querySelector("h2").append(" ", h("span", { class: "count" }, `(${total})`));
    panel.append(list.length
      ? h("ul", { class: "queue" }, list.map((s) => h("li", { "data-session-id": s.id },
        h("a", { href: `#/sessions/${s.id}` }, `Session ${s.id}`), ` · ${names.get(s.device_id) ?? `device ${s.device_id}`} · `,
        s.verdict ? h("span", { class: `status ${s.verdict}` }, s.verdict) : null, ` · ${fmtTime(sessionTime(s))} by ${sessionOperator(s)}`)))
      : h("p", { class: "muted small" }, "Every result has been reviewed."),
    total > list.length ? h("p", { class: "muted small" }, `… and ${total - list.length} more.`) : "");
  } catch (e) {
    panel.append(errorBox(e));
  }
  return panel;
}

// Printing: a WebGL plot prints blank, so the print style shows a PNG copy of the current
// view instead. The copy is taken as printing starts ("beforeprint"), not after every draw and
// camera move: it cost a few hundred ms of the page's first load. The 3D scene reads back its
// own canvas synchronously, so the copy is there before the page is laid out for paper; the
// legend (SVG) is not in it, and the text under the plot says what the symbols are.
export function copy3dForPrint() {
  const el = document.getElementById("plot3d");
  const scene = el?._fullLayout?.scene?._scene;
  if (!el || !el.dataset.drawn || typeof scene?.toImage !== "function") return false;
  let img = document.getElementById("plot3d-print");
  if (!img) {
    img = h("img", { id: "plot3d-print", class: "print-only", alt: "3D plot of intended and measured positions (static copy for printing)" });
    el.after(img);
  }
  try {
    img.src = scene.toImage("png");
    img.dataset.state = el.dataset.state ?? "";
  } catch {
    img.remove();
    return false;
  }
  document.getElementById("plot3d-unprinted")?.remove();
  return true;
}

// Closed <details> print closed; open them for the paper copy and restore afterwards.
let printHooked = false;
export function hookPrint() {
  if (printHooked) return;
  printHooked = true;
  const opened = [];
  window.addEventListener("beforeprint", () => {
    copy3dForPrint();
    for (const d of document.querySelectorAll("main details:not([open]):not(.no-print)")) { d.open = true; opened.push(d); }
  });
  window.addEventListener("afterprint", () => { while (opened.length) opened.pop().open = false; });
}
