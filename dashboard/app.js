// The single page: asks `GET /v1/auth` whether a token is needed (and asks for one before any
// call fails), then draws the view that the `#/...` fragment names. Each view gets an
// AbortSignal that ends its timers and event streams when the reader moves on.

import { askToken, forgetToken, onAuthChange, session, token } from "./api.js";
import { errorBox, fill, h } from "./ui.js";

// Each page's module loads when first shown: the first page waits for its own code only (the
// fleet page with 100 recordings must load in under a second).
const views = {
  fleet: () => import("./fleet.js"),
  jobs: () => import("./jobs.js"),
  maps: () => import("./map.js"),
  recordings: () => import("./recording.js"),
  clusterings: () => import("./clustering.js"),
  models: () => import("./models.js"),
};

async function authorise() {
  for (;;) {
    const headers = token() ? { Authorization: `Bearer ${token()}` } : {};
    // Plain fetch: /v1/auth needs no token and never answers 401.
    const answer = await (await fetch("/v1/auth", { headers })).json();
    session.auth = answer.auth;
    session.scopes = new Set(answer.scopes);
    if (answer.auth === "off" || answer.token === "valid") return;
    if (answer.token === "invalid") forgetToken();
    await askToken(answer.token === "invalid" ? "That token is unknown, revoked or expired: the service did not accept it." : null);
  }
}

function showAuth() {
  const status = document.getElementById("auth-status");
  const forget = document.getElementById("forget-token");
  if (session.auth === "off") {
    status.textContent = "auth off";
    forget.hidden = true;
  } else {
    status.textContent = `token: ${[...session.scopes].join(", ") || "no scopes"}`;
    forget.hidden = !token();
  }
}

/** `#/jobs/abc?dataset=x` → { name: "jobs", id: "abc", query: URLSearchParams }. */
function parseRoute() {
  const [path, query] = (location.hash.replace(/^#\/?/, "") || "fleet").split("?");
  const [name, id] = path.split("/");
  return { name: views[name] ? name : null, id: id ? decodeURIComponent(id) : null, query: new URLSearchParams(query || "") };
}

let current = null;

async function route() {
  current?.abort();
  current = new AbortController();
  const { signal } = current;
  const { name, id, query } = parseRoute();
  for (const link of document.querySelectorAll("nav a[data-nav]")) {
    link.classList.toggle("active", link.dataset.nav === name);
  }
  const main = document.getElementById("view");
  if (!name) {
    fill(main, h("p", { class: "error" }, `There is no page "${location.hash}". `, h("a", { href: "#/fleet" }, "Go to the fleet.")));
    return;
  }
  document.title = `terrasense · ${name}`;
  try {
    const view = await views[name]();
    if (signal.aborted) return;
    await view.render(main, { id, query, signal });
  } catch (error) {
    if (error?.name === "AbortError" || signal.aborted) return;
    console.warn(error);
    main.append(errorBox(error));
  }
}

async function start() {
  document.getElementById("forget-token").addEventListener("click", () => {
    forgetToken();
    location.reload();
  });
  onAuthChange(showAuth);
  // Fetch the first page's code while the token is checked.
  const { name } = parseRoute();
  if (name) views[name]().catch(() => {});
  try {
    await authorise();
  } catch (error) {
    fill(document.getElementById("view"), errorBox(new Error(`The service does not answer: ${error.message}`)));
    return;
  }
  showAuth();
  addEventListener("hashchange", route);
  await route();
}

start();
