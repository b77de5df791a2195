// The first page's own files, asked for as soon as the shell's HTML is parsed, before the
// shell's modules have arrived and run: the page's module, and for a link straight to a
// device's trends its plotly.js bundle. Only fetched here, never run: the bundle runs
// (about 0.2 s of main thread) when the page asks for it, after its data requests are out.
// "/" may be the sign-in form, and a session's first screen has no plot (its 3D plot
// fetches gl3d after it), so neither fetches plotly.js here. A classic script (async, in a
// block of its own), so it runs the moment it arrives, not after the document's modules.
{
const FIRST_PAGE = [[/^\/?$/, "overview"], [/^\/run$/, "run"], [/^\/sessions$/, "sessions"], [/^\/sessions\/[^/]+$/, "session"],
  [/^\/devices\/[^/]+\/trends$/, "trends", "/vendor/plotly-basic.min.js"], [/^\/devices\/[^/]+\/schedules$/, "schedules"],
  [/^\/import$/, "import"], [/^\/admin$/, "admin"]];
const path = (window.location.hash.replace(/^#/, "") || "/").split("?")[0];
const [, file, bundle] = FIRST_PAGE.find(([re]) => re.test(path)) ?? [];
const link = (rel, href, as) => {
  const el = document.createElement("link");
  el.rel = rel;
  el.href = href;
  if (as) el.as = as;
  document.head.append(el);
};
if (file) link("modulepreload", `/js/pages/${file}.js`);
if (bundle) link("preload", bundle, "script");
}
