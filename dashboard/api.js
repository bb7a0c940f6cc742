// The one way the pages reach the service: fetch with the tab's bearer token (when the service
// asks for one), problem documents turned into errors that read as sentences, and the few
// things `fetch` alone does not do (event streams, images and downloads behind a token, upload
// progress).

const TOKEN_KEY = "terrasense.token";

/** A failed call: `status` and the problem document's words. */
export class ApiError extends Error {
  constructor(status, problem) {
    super(describeProblem(status, problem));
    this.status = status;
    this.problem = problem;
  }
}

/** Words for a failed call, the problem's own detail first. */
function describeProblem(status, problem) {
  const detail = problem?.detail || problem?.title || "";
  const what = {
    401: "The service did not accept the token",
    403: "Your token does not allow this",
    404: "Not found",
    409: "Conflict",
    413: "Too large",
    415: "Not a supported file type",
    422: "The service refused this",
    429: "Too many requests; try again shortly",
    503: "The service is not ready",
    507: "The service's disk is full",
  }[status] || (status >= 500 ? "The service failed" : "The request failed");
  const where = [problem?.file, problem?.field].filter(Boolean).join(", ");
  return `${what} (HTTP ${status})${detail ? `: ${detail}` : ""}${where ? ` [${where}]` : ""}`;
}

/** What the token may do, from `GET /v1/auth`: pages hide what `can` denies. */
export const session = { auth: "off", scopes: new Set() };

export function can(scope) {
  return session.scopes.has(scope);
}

export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function forgetToken() {
  sessionStorage.removeItem(TOKEN_KEY);
  notifyAuth();
}

const authListeners = new Set();
export function onAuthChange(listener) {
  authListeners.add(listener);
}
function notifyAuth() {
  for (const listener of authListeners) listener(token());
}

// One dialog for every call that met a 401 at the same time.
let pendingToken = null;

/** Shows the token dialog (once, however many calls wait) and resolves when one is given. */
export function askToken(reason) {
  if (pendingToken) return pendingToken;
  const dialog = document.getElementById("token-dialog");
  const form = document.getElementById("token-form");
  const input = document.getElementById("token-input");
  const error = document.getElementById("token-error");
  error.hidden = !reason;
  error.textContent = reason || "";
  input.value = "";
  pendingToken = new Promise((resolve) => {
    const submit = (event) => {
      event.preventDefault();
      const value = input.value.trim();
      if (!value) return;
      sessionStorage.setItem(TOKEN_KEY, value);
      form.removeEventListener("submit", submit);
      dialog.close();
      pendingToken = null;
      notifyAuth();
      resolve(value);
    };
    form.addEventListener("submit", submit);
  });
  // A dialog closed by Escape would leave the page waiting: keep it open until answered.
  dialog.addEventListener("cancel", (event) => event.preventDefault(), { once: true });
  dialog.showModal();
  input.focus();
  return pendingToken;
}

async function problemOf(response) {
  const type = response.headers.get("content-type") || "";
  if (type.includes("json")) {
    try {
      return await response.json();
    } catch {
      return null;
    }
  }
  return null;
}

function authHeaders(headers) {
  const all = new Headers(headers || {});
  const t = token();
  if (t) all.set("Authorization", `Bearer ${t}`);
  return all;
}

/**
 * fetch with the token; a 401 asks for a token and tries again, any other error status is an
 * ApiError. `json` sends a JSON body.
 */
export async function api(path, { method = "GET", json, body, headers, signal } = {}) {
  let rejected = null;
  for (;;) {
    const all = authHeaders(headers);
    let payload = body;
    if (json !== undefined) {
      all.set("Content-Type", "application/json");
      payload = JSON.stringify(json);
    }
    const response = await fetch(path, { method, headers: all, body: payload, signal });
    if (response.status === 401) {
      const problem = await problemOf(response);
      rejected = token() ? new ApiError(401, problem).message : null;
      await askToken(rejected);
      continue;
    }
    if (!response.ok) throw new ApiError(response.status, await problemOf(response));
    return response;
  }
}

export async function getJson(path, options) {
  return (await api(path, options)).json();
}

export async function sendJson(method, path, json, options = {}) {
  return (await api(path, { ...options, method, json })).json();
}

/** An image (or any file) behind the token, as a blob URL for `<img>` or `<canvas>`. */
export async function blobUrl(path, options) {
  const blob = await (await api(path, options)).blob();
  return URL.createObjectURL(blob);
}

/** Saves a blob under `name`, as the browser saves a link's file. */
export function saveBlob(blob, name) {
  const url = URL.createObjectURL(blob);
  const link = document.createElement("a");
  link.href = url;
  link.download = name;
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/** Saves a file behind the token under `name`, as a link would without one. */
export async function download(path, name, options) {
  saveBlob(await (await api(path, options)).blob(), name);
}

/**
 * Server-Sent Events through fetch (EventSource cannot send an Authorization header): calls
 * `onEvent(name, data)` for each event until the stream ends or `signal` aborts.
 */
export async function streamEvents(path, onEvent, signal) {
  const response = await api(path, { headers: { Accept: "text/event-stream" }, signal });
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value.replace(/\r\n?/g, "\n");
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      let name = "message";
      const data = [];
      for (const line of block.split("\n")) {
        if (line.startsWith("event:")) name = line.slice(6).trim();
        else if (line.startsWith("data:")) data.push(line.slice(5).replace(/^ /, ""));
      }
      if (data.length) onEvent(name, data.join("\n"));
    }
  }
}

/**
 * Uploads `file` with XMLHttpRequest, whose upload events give progress (fetch has none):
 * `onProgress(sent, total)`. Resolves with { status, body }; rejects with an ApiError.
 */
export function upload(path, file, contentType, onProgress) {
  const attempt = () =>
    new Promise((resolve, reject) => {
      const xhr = new XMLHttpRequest();
      xhr.open("POST", path);
      xhr.setRequestHeader("Content-Type", contentType);
      const t = token();
      if (t) xhr.setRequestHeader("Authorization", `Bearer ${t}`);
      xhr.upload.addEventListener("progress", (e) => onProgress(e.loaded, e.lengthComputable ? e.total : file.size));
      xhr.addEventListener("load", () => {
        let body = null;
        try {
          body = JSON.parse(xhr.responseText);
        } catch {
          body = null;
        }
        resolve({ status: xhr.status, body });
      });
      xhr.addEventListener("error", () => reject(new Error("The upload broke off (network error).")));
      xhr.addEventListener("abort", () => reject(new Error("The upload was cancelled.")));
      xhr.send(file);
    });
  return (async () => {
    for (;;) {
      const { status, body } = await attempt();
      if (status === 401) {
        await askToken(token() ? new ApiError(401, body).message : null);
        continue;
      }
      if (status >= 400) throw new ApiError(status, body);
      return { status, body };
    }
  })();
}
