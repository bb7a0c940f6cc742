// Small helpers every page shares: building elements, formatting, errors in words, pagination.

/**
 * `h("td", { class: "num" }, "3")`: an element with attributes, listeners (`onclick`), `style`
 * as an object, and children.
 */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") el.addEventListener(key.slice(2), value);
    else if (key === "class") el.className = value;
    // Through the CSSOM: the page's Content-Security-Policy refuses inline style attributes.
    else if (key === "style") Object.assign(el.style, value);
    else if (key === "dataset") Object.assign(el.dataset, value);
    else if (value === true) el.setAttribute(key, "");
    else el.setAttribute(key, String(value));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

/** Replaces an element's children. */
export function fill(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

/** An error (ApiError or any other) as a red sentence. */
export function errorBox(error) {
  return h("p", { class: "error", role: "alert" }, error?.message || String(error));
}

export function fmtSeconds(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "–";
  if (seconds < 1) return `${Math.round(seconds * 1000)} ms`;
  if (seconds < 60) return `${seconds.toFixed(1)} s`;
  const m = Math.floor(seconds / 60);
  const s = Math.round(seconds % 60);
  if (m < 60) return `${m} min ${s} s`;
  return `${Math.floor(m / 60)} h ${m % 60} min`;
}

/** A Unix time (seconds) or an ISO date as local date and time. */
export function fmtTime(value) {
  if (value === null || value === undefined) return "–";
  const date = typeof value === "number" ? new Date(value * 1000) : new Date(value);
  if (Number.isNaN(date.getTime())) return String(value);
  return date.toLocaleString(undefined, { month: "short", day: "numeric", year: "numeric", hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23" });
}

/** A recording's clock: Unix times as dates, small (simulated) clocks as seconds. */
export function fmtClock(seconds) {
  if (!Number.isFinite(seconds)) return "–";
  return seconds > 1e8 ? fmtTime(seconds) : `t = ${seconds.toFixed(1)} s`;
}

export function fmtBytes(bytes) {
  if (!Number.isFinite(bytes)) return "–";
  const units = ["B", "KiB", "MiB", "GiB"];
  let i = 0;
  while (bytes >= 1024 && i < units.length - 1) {
    bytes /= 1024;
    i += 1;
  }
  return `${bytes.toFixed(i ? 1 : 0)} ${units[i]}`;
}

/** A number for people: compact above 10 000, four significant digits otherwise. */
export function fmtNumber(value) {
  if (typeof value !== "number") return "–";
  if (Math.abs(value) >= 10_000) return new Intl.NumberFormat(undefined, { notation: "compact", maximumSignificantDigits: 3 }).format(value);
  if (Number.isInteger(value)) return value.toLocaleString();
  return value.toPrecision(4);
}

export function shortId(id) {
  return id ? String(id).slice(0, 8) : "–";
}

export function badge(status) {
  return h("span", { class: `badge ${status}` }, status);
}

export function bar(fraction) {
  const pct = Math.max(0, Math.min(1, fraction || 0)) * 100;
  return h("span", { class: "bar", title: `${pct.toFixed(0)} %` }, h("span", { style: { width: `${pct}%` } }));
}

/**
 * A paginated list over the service's `?limit=&after=` (or `cursor`) pages: `load(cursor)`
 * resolves with `{ items, next }`; `show(items)` draws them. Keeps the cursors of earlier pages
 * for "Previous"; a page that fails to load goes to `onError`.
 */
export function pager(load, show, onError = console.warn) {
  const cursors = [null];
  let index = 0;
  const status = h("span", { class: "muted" });
  const prev = h("button", { type: "button", disabled: true }, "← Previous");
  const next = h("button", { type: "button", disabled: true }, "Next →");
  const el = h("div", { class: "pager" }, status, prev, next);
  const go = async (i) => {
    prev.disabled = next.disabled = true;
    const page = await load(cursors[i]);
    index = i;
    if (page.next) cursors[i + 1] = page.next;
    else cursors.length = i + 1;
    show(page.items);
    status.textContent = `Page ${i + 1}`;
    prev.disabled = i === 0;
    next.disabled = !page.next;
  };
  prev.addEventListener("click", () => go(index - 1).catch(onError));
  next.addEventListener("click", () => go(index + 1).catch(onError));
  return { el, first: () => go(0), reload: () => go(index) };
}

/**
 * A table body over a paginated `/v1` list at `path` (`?limit=&cursor=`), one row per item by
 * `row(item)`, `empty` in a cell across `columns` when there is none: `{ tbody, list }`.
 */
export function pagedRows(getPage, path, { row, empty, columns, onError, limit = 20 }) {
  const tbody = h("tbody");
  const list = pager(
    (cursor) => getPage(`${path}${path.includes("?") ? "&" : "?"}limit=${limit}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ""}`),
    (items) => fill(tbody, items.length ? items.map(row) : h("tr", {}, h("td", { colspan: columns, class: "empty" }, empty))),
    onError,
  );
  return { tbody, list };
}

/** The first channel of every pixel of a grey PNG (class indices, confidences), row by row. */
export function greyChannel(image) {
  const canvas = new OffscreenCanvas(image.width, image.height);
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(image, 0, 0);
  const { data } = ctx.getImageData(0, 0, image.width, image.height);
  const out = new Uint8Array(image.width * image.height);
  for (let i = 0; i < out.length; i += 1) out[i] = data[4 * i];
  return out;
}

/** Runs `fn` now and every `ms` until `signal` aborts; a failing run does not stop it. */
export function every(ms, signal, fn) {
  let timer = null;
  const tick = async () => {
    try {
      await fn();
    } finally {
      if (!signal.aborted) timer = setTimeout(tick, ms);
    }
  };
  signal.addEventListener("abort", () => clearTimeout(timer));
  return tick();
}
