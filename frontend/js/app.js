// Entry point: trade a one-time ?token= for the session cookie, then route on the hash.
import { ApiError, get, post } from "./api.js";
import { errorBox, h, loading, mount } from "./ui.js";
import { loadUserNames } from "./model.js";
import { overviewPage } from "./pages/overview.js";
import { runPage } from "./pages/run.js";
import { sessionPage } from "./pages/session.js";
import { sessionsPage } from "./pages/sessions.js";
import { schedulesPage } from "./pages/schedules.js";
import { trendsPage } from "./pages/trends.js";
import { importPage } from "./pages/import.js";
import { adminPage } from "./pages/admin.js";
import { state } from "./state.js";


const ROUTES = [
  [/^\/?$/, "overview", () => overviewPage()],
  [/^\/run$/, "run", (_, q) => runPage(q)],
  [/^\/sessions$/, "sessions", (_, q) => sessionsPage(q)],
  [/^\/sessions\/([^/]+)$/, "sessions", (m) => sessionPage(decodeURIComponent(m[1]))],
  [/^\/devices\/([^/]+)\/trends$/, "overview", (m, q) => trendsPage(decodeURIComponent(m[1]), q)],
  [/^\/devices\/([^/]+)\/schedules$/, "overview", (m) => schedulesPage(decodeURIComponent(m[1]))],
  [/^\/import$/, "import", (_, q) => importPage(q)],
  [/^\/admin$/, "admin", () => adminPage()],
];

async function login() {
  const url = new URL(window.location.href);
  const token = url.searchParams.get("token");
  if (!token) return;
  // Remove the secret from the address bar and history before anything else.
  url.searchParams.delete("token");
  window.history.replaceState(null, "", url.pathname + url.search + url.hash);
  await post("auth/login", { token });
}

async function whoAmI() {
  try {
    state.user = await get("auth/me");
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) state.user = null;
    else throw e;
  }
  if (state.user) await loadUserNames(state.user.role);
  const who = document.getElementById("who");
  who.replaceChildren(...(state.user ? [`${state.user.name} · ${state.user.role} `,
    h("button", { type: "button", class: "signout", id: "sign-out", onclick: signOut }, "Sign out")] : []));
}

async function signOut() {
  try { await post("auth/logout"); } catch { /* the cookie may already be gone */ }
  state.user = null;
  document.getElementById("who").replaceChildren();
  loginForm();
}

function loginForm(problem) {
  const input = h("input", { type: "password", id: "token-input", autocomplete: "off", required: true });
  const err = h("div", {}, problem ? errorBox(new Error(problem)) : null);
  const form = h("form", { class: "panel", onsubmit: async (ev) => {
    ev.preventDefault();
    err.replaceChildren();
    try {
      await post("auth/login", { token: input.value.trim() });
      await whoAmI();
      route();
    } catch (e) { err.replaceChildren(errorBox(e)); }
  } },
  h("h1", {}, "Sign in"),
  h("p", {}, "Open the login link that `trackqa serve` printed, or paste an API token."),
  h("div", { class: "row" }, h("label", { class: "grow" }, "API token", input),
    h("button", { class: "primary", type: "submit" }, "Sign in")),
  err);
  mount(form);
  input.focus();
}

let navigation = 0;

export function route() {
  const raw = window.location.hash.replace(/^#/, "") || "/";
  const [path, query = ""] = raw.split("?");
  const q = new URLSearchParams(query);
  for (const a of document.querySelectorAll("[data-nav]")) a.removeAttribute("aria-current");
  if (!state.user) return loginForm();
  for (const [re, nav, render] of ROUTES) {
    const m = path.match(re);
    if (!m) continue;
    document.querySelector(`[data-nav="${nav}"]`)?.setAttribute("aria-current", "page");
    mount(loading());
    // After a navigation, keyboard and screen-reader users continue in the new content.
    if (document.activeElement && document.activeElement !== document.body) document.getElementById("main").focus({ preventScroll: true });
    const mine = ++navigation;
    Promise.resolve()
      .then(() => render(m, q))
      .catch((e) => {
        if (mine !== navigation) return; // the user has moved on; do not cover the new page
        if (e instanceof ApiError && e.status === 401) {
          state.user = null;
          document.getElementById("who").textContent = "";
          return loginForm(`Your session has ended: ${e.message}`);
        }
        mount(h("h1", {}, "Error"), errorBox(e));
      });
    return;
  }
  mount(h("h1", {}, "Not found"), errorBox(new Error(`no page at #${path}`)), h("a", { href: "#/" }, "Back to the overview"));
}

async function start() {
  window.addEventListener("hashchange", route);
  // The skip link focuses the content without touching the hash, which is the router's.
  document.querySelector(".skip").addEventListener("click", (ev) => {
    ev.preventDefault();
    document.getElementById("main").focus();
  });
  try {
    await login();
  } catch (e) {
    await whoAmI().catch(() => {});
    if (!state.user) return loginForm(`The login link was refused: ${e.message}`);
  }
  try {
    await whoAmI();
  } catch (e) {
    mount(h("h1", {}, "Error"), errorBox(e));
    return;
  }
  route();
}

start();
