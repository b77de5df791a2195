// Entry point: trade a one-time ?token= for the session cookie, then route on the hash.
import { ApiError, get, post } from "./api.js";
import { current, errorBox, h, loadPlotly, loading, mount } from "./ui.js";
import { loadUserNames } from "./model.js";
import { atLeast, state } from "./state.js";

// Each page's module loads when the page is first opened, so a first visit fetches only
// the shell and the page it shows.
// A page module is fetched on its first visit. A page whose module arrives after the user
// has moved on is not started: it would note the newer navigation as its own and could
// then cover the page the user is on.
const lazy = (file, name) => (...args) => {
  const gen = current();
  return import(`./pages/${file}.js`).then((m) => (gen === current() ? m[name](...args) : undefined));
};
const overviewPage = lazy("overview", "overviewPage");
const runPage = lazy("run", "runPage");
const sessionPage = lazy("session", "sessionPage");
const trendsPage = lazy("trends", "trendsPage");
const importPage = lazy("import", "importPage");
const adminPage = lazy("admin", "adminPage");
const sessionsPage = lazy("sessions", "sessionsPage");
const schedulesPage = lazy("schedules", "schedulesPage");

// [pattern, nav item, tab title, render, role needed]
const ROUTES = [
  [/^\/?$/, "overview", "Overview", () => overviewPage()],
  [/^\/run$/, "run", "Run daily QA", (_, q) => runPage(q), "operator"],
  [/^\/sessions$/, "sessions", "Sessions", (_, q) => sessionsPage(q)],
  [/^\/sessions\/([^/]+)$/, "sessions", (m) => `Session ${decodeURIComponent(m[1])}`, (m) => sessionPage(decodeURIComponent(m[1]))],
  [/^\/devices\/([^/]+)\/trends$/, "overview", "Trends", (m, q) => trendsPage(decodeURIComponent(m[1]), q)],
  [/^\/devices\/([^/]+)\/schedules$/, "overview", "Schedules", (m) => schedulesPage(decodeURIComponent(m[1]))],
  [/^\/import$/, "import", "Import", (_, q) => importPage(q), "operator"],
  [/^\/admin$/, "admin", "Admin", () => adminPage()],
];
const mayDo = (role) => !role || atLeast(role);
const setTitle = (what) => { document.title = `${what} · trackqa`; };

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
  // Sessions come with their operator's name; the user list only fills in older answers,
  // so it is asked for once the page has been drawn and the browser is idle.
  if (state.user) {
    const role = state.user.role;
    (window.requestIdleCallback ?? setTimeout)(() => loadUserNames(role).catch(() => {}), { timeout: 3000 });
  }
  // The shell hides what the role cannot do (CSS keys on data-role); the server decides.
  if (state.user) document.body.dataset.role = state.user.role;
  else delete document.body.dataset.role;
  const who = document.getElementById("who");
  who.replaceChildren(...(state.user ? [`${state.user.name} · ${state.user.role} `,
    h("button", { type: "button", class: "signout", id: "sign-out", onclick: signOut }, "Sign out")] : []));
}

async function signOut() {
  try { await post("auth/logout"); } catch { /* the cookie may already be gone */ }
  state.user = null;
  delete document.body.dataset.role;
  document.getElementById("who").replaceChildren();
  loginForm();
}

// Sign in with a user name and password, or with a token (a login link's or an API token).
function loginForm(problem) {
  setTitle("Sign in");
  const err = h("div", { "aria-live": "polite" }, problem ? errorBox(new Error(problem)) : null);
  const submit = (body) => async (ev) => {
    ev.preventDefault();
    err.replaceChildren();
    try {
      await post("auth/login", body());
      await whoAmI();
      route();
    } catch (e) { err.replaceChildren(errorBox(e)); }
  };
  const user = h("input", { type: "text", id: "username-input", autocomplete: "username", required: true, maxlength: 100 });
  const pass = h("input", { type: "password", id: "password-input", autocomplete: "current-password", required: true, maxlength: 200 });
  const token = h("input", { type: "password", id: "token-input", autocomplete: "off", required: true, maxlength: 200 });
  mount(h("section", { class: "panel signin" },
    h("h1", {}, "Sign in"),
    err,
    h("form", { id: "password-form", onsubmit: submit(() => ({ username: user.value.trim(), password: pass.value })) },
      h("div", { class: "row" },
        h("label", { class: "grow" }, "User name", user),
        h("label", { class: "grow" }, "Password", pass),
        h("button", { class: "primary", type: "submit", id: "password-submit" }, "Sign in"))),
    h("h2", {}, "Or with a login link or token"),
    h("form", { id: "token-form", onsubmit: submit(() => ({ token: token.value.trim() })) },
      h("div", { class: "row" },
        h("label", { class: "grow" }, "Token", token),
        h("button", { type: "submit", id: "token-submit" }, "Sign in with token"))),
    h("div", { class: "help", id: "signin-help" },
      h("p", {}, "Open the login link that ", h("code", {}, "trackqa serve"), " printed, or paste an API token."),
      h("p", {}, "No password, or the link has expired? An admin makes you a new token with ",
        h("code", {}, "trackqa token issue YOUR-NAME"), " (paste it above), or sets a password with ",
        h("code", {}, "trackqa user set-password YOUR-NAME"), " or on the Admin page."))));
  user.focus();
}

let navigation = 0;

export function route() {
  const raw = window.location.hash.replace(/^#/, "") || "/";
  const [path, query = ""] = raw.split("?");
  const q = new URLSearchParams(query);
  for (const a of document.querySelectorAll("[data-nav]")) a.removeAttribute("aria-current");
  if (!state.user) return loginForm();
  for (const [re, nav, title, render, role] of ROUTES) {
    const m = path.match(re);
    if (!m) continue;
    document.querySelector(`[data-nav="${nav}"]`)?.setAttribute("aria-current", "page");
    setTitle(typeof title === "function" ? title(m) : title);
    if (!mayDo(role)) {
      ++navigation; // a page still loading must not cover this answer
      mount(h("h1", {}, typeof title === "function" ? title(m) : title),
        errorBox(new Error(`This page needs the ${role} role or higher; you are signed in as ${state.user.role}.`)),
        h("a", { href: "#/" }, "Back to the overview"));
      return;
    }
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
          delete document.body.dataset.role;
          return loginForm(`Your session has ended: ${e.message}`);
        }
        mount(h("h1", {}, "Error"), errorBox(e));
      });
    return;
  }
  setTitle("Not found");
  mount(h("h1", {}, "Not found"), errorBox(new Error(`no page at #${path}`)), h("a", { href: "#/" }, "Back to the overview"));
}

// A link straight to a device's trends: its data and plotly.js are asked for while the
// sign-in is checked (the data first, then the bundle, whose evaluation fills the wait).
// Not with a one-time ?token=, whose cookie does not exist yet.
function prefetchFirstPage() {
  if (new URL(window.location.href).searchParams.has("token")) return null;
  const [path, query = ""] = (window.location.hash.replace(/^#/, "") || "/").split("?");
  const m = path.match(/^\/devices\/([^/]+)\/trends$/);
  if (!m) return null;
  return import("./pages/trends.js").then((mod) => {
    mod.prefetchTrends(decodeURIComponent(m[1]), new URLSearchParams(query));
    loadPlotly().catch(() => {}); // a plot reports a failure
    return mod;
  }).catch(() => null); // the route reports a failure
}

async function start() {
  const early = prefetchFirstPage();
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
  if (!state.user) early?.then((mod) => mod?.dropPrefetch());
  route();
}

start();
