// Maps: the list of fused maps, and one map drawn with its legend and a confidence layer.
// Two clicks plan a route by the legend's costs (`POST /v1/routes`), drawn beside the shortest
// route (every cost 1); downloads of what the API exports.
//
// Geometry (shared/CONTRACT.md §3): `origin` is the world position of the lower-left corner of
// the lower-left cell, row 0 of the raster is at the top (largest y), cells are `resolution`
// metres square. The canvas draws each cell as `scale` × `scale` pixels.

import { api, blobUrl, download, getJson, saveBlob, sendJson } from "./api.js";
import { errorBox, fill, fmtTime, greyChannel, h, pagedRows, shortId } from "./ui.js";

const ROUTE_COLOR = "#ff00ff";
const SHORTEST_COLOR = "#111827";
/** The canvas is about this many pixels on its longer side, whole pixels per cell. */
const CANVAS_TARGET = 900;

export async function render(main, { id, signal }) {
  if (id) return renderMap(main, id, signal);
  const messages = h("div");
  const { tbody, list } = pagedRows((url) => getJson(url, { signal }), "/v1/maps", {
    columns: 6,
    empty: "No maps yet: a pipeline's last stage builds one.",
    onError: (error) => messages.replaceChildren(errorBox(error)),
    row: (m) =>
      h(
        "tr",
        { class: "clickable", onclick: () => (location.hash = `#/maps/${encodeURIComponent(m.id)}`) },
        h("td", {}, h("a", { href: `#/maps/${encodeURIComponent(m.id)}` }, shortId(m.id))),
        h("td", { class: "num" }, `${m.width} × ${m.height}`),
        h("td", { class: "num" }, `${m.resolution} m`),
        h("td", { class: "num" }, m.num_classes),
        h("td", {}, m.fusion),
        h("td", {}, fmtTime(m.created_at)),
      ),
  });
  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Maps"), h("span", { class: "muted" }, "Terrain maps fused from the predicted masks of whole drives.")),
    messages,
    h("section", { class: "panel" }, h("table", {}, h("thead", {}, h("tr", {}, h("th", {}, "Map"), h("th", { class: "num" }, "Cells"), h("th", { class: "num" }, "Resolution"), h("th", { class: "num" }, "Classes"), h("th", {}, "Fusion"), h("th", {}, "Created"))), tbody), list.el),
  );
  await list.first();
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const image = new Image();
    image.onload = () => resolve(image);
    image.onerror = () => reject(new Error("The map picture did not decode."));
    image.src = url;
  });
}

/** World metres ↔ canvas pixels for a map drawn at `scale` pixels per cell. */
export function geometry(map, scale) {
  const [ox, oy] = map.origin;
  const r = map.resolution;
  return {
    toWorld: (px, py) => [ox + (px / scale) * r, oy + (map.height - py / scale) * r],
    toCanvas: (x, y) => [((x - ox) / r) * scale, (map.height - (y - oy) / r) * scale],
  };
}

/** The share of the map's cells in each class. */
function classShares(cells) {
  const counts = new Map();
  for (const c of cells) counts.set(c, (counts.get(c) || 0) + 1);
  return new Map([...counts].map(([k, n]) => [k, n / cells.length]));
}

/**
 * A path's cost by a cost table, by the contract's rule: each move costs its length times the
 * mean of its two cells' costs. Used for the shortest route, which the service priced at 1.
 */
export function pathCost(map, cells, table, path) {
  const [ox, oy] = map.origin;
  const r = map.resolution;
  const costOf = ([x, y]) => {
    const j = Math.floor((x - ox) / r);
    const i = Math.floor(map.height - (y - oy) / r);
    const c = cells[i * map.width + j];
    const cost = table[c === 255 ? "unknown" : String(c)];
    return cost === undefined ? (c === 255 ? 10 : 1) : cost === null ? Infinity : cost;
  };
  let total = 0;
  for (let k = 1; k < path.length; k += 1) {
    const [a, b] = [path[k - 1], path[k]];
    total += Math.hypot(b[0] - a[0], b[1] - a[1]) * ((costOf(a) + costOf(b)) / 2);
  }
  return total;
}

function share(fraction) {
  return h("span", { class: "share muted", title: "share of the map's cells" }, `${((fraction || 0) * 100).toFixed(1)} %`);
}

/** Dark where the map is unsure: alpha grows as the winner's vote share falls. */
function confidenceShade(image) {
  const confidence = greyChannel(image);
  const shade = new ImageData(image.width, image.height);
  for (let i = 0; i < confidence.length; i += 1) shade.data[4 * i + 3] = Math.round((1 - confidence[i] / 255) * 0.8 * 255);
  const canvas = new OffscreenCanvas(image.width, image.height);
  canvas.getContext("2d").putImageData(shade, 0, 0);
  return canvas;
}

async function renderMap(main, id, signal) {
  const path = `/v1/maps/${encodeURIComponent(id)}`;
  const map = await getJson(path, { signal });
  const picture = await loadImage(await blobUrl(`${path}/color.png`, { signal }));
  // Maps built before the evidence layers existed have no confidence.png.
  const confidence = await blobUrl(`${path}/confidence.png`, { signal })
    .then(loadImage)
    .then(confidenceShade)
    .catch(() => null);
  const classes = await blobUrl(`${path}/classes.png`, { signal })
    .then(loadImage)
    .then(greyChannel);
  const shares = classShares(classes);
  const scale = Math.max(1, Math.floor(CANVAS_TARGET / Math.max(map.width, map.height)));
  const geo = geometry(map, scale);
  const canvas = h("canvas", { id: "map-canvas", width: map.width * scale, height: map.height * scale, "aria-label": "the map; click twice to plan a route" });
  const state = { start: null, goal: null, routes: null, shade: false };

  const costInputs = new Map();
  // Where the clustering's costs are set, they are the starting point; else the contract's.
  const costInput = (key, fallback) => {
    const set = map.costs && key in map.costs ? map.costs[key] : fallback;
    const value = set === null ? "" : set;
    const input = h("input", { type: "number", min: 0, step: "any", value, "aria-label": `cost of ${key}`, dataset: { costKey: key } });
    input.addEventListener("change", () => plan());
    costInputs.set(key, input);
    return input;
  };
  const legend = h(
    "ul",
    { class: "legend", id: "legend" },
    map.classes.map((c) => h("li", {}, h("span", { class: "swatch", style: { background: c.color } }), h("span", { class: "name" }, c.name || `cluster ${c.index}`), share(shares.get(c.index)), costInput(String(c.index), 1))),
    h("li", {}, h("span", { class: "swatch", style: { background: map.unknown_color } }), h("span", { class: "name" }, "unknown"), share(shares.get(255)), costInput("unknown", 10)),
  );
  const costs = () => {
    const table = {};
    for (const [key, input] of costInputs) table[key] = input.value === "" ? null : Number(input.value);
    return table;
  };
  const shortestCosts = () => Object.fromEntries([...costInputs.keys()].map((k) => [k, 1]));

  const routeInfo = h("div", { id: "route-info" }, h("p", { class: "hint" }, "Click the start, then the goal."));
  const drives = await trajectories(map, signal);
  const drivesBox = h("input", { type: "checkbox", id: "trajectory-toggle", checked: drives.length > 0, disabled: !drives.length });
  drivesBox.addEventListener("change", () => draw());
  const shadeBox = h("input", { type: "checkbox", id: "confidence-toggle", disabled: !confidence });
  shadeBox.addEventListener("change", () => {
    state.shade = shadeBox.checked;
    draw();
  });

  function draw() {
    const ctx = canvas.getContext("2d");
    // Lines and markers keep their size on screen, however the canvas is scaled to fit.
    const shown = canvas.getBoundingClientRect().width;
    const px = shown ? canvas.width / shown : 1;
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(picture, 0, 0, canvas.width, canvas.height);
    if (state.shade && confidence) ctx.drawImage(confidence, 0, 0, canvas.width, canvas.height);
    const line = (route, color, dash, width = 3) => {
      if (!route) return;
      ctx.save();
      ctx.strokeStyle = color;
      ctx.lineWidth = width * px;
      ctx.lineJoin = ctx.lineCap = "round";
      ctx.setLineDash(dash.map((d) => d * px));
      ctx.beginPath();
      route.path.forEach(([x, y], i) => ctx[i ? "lineTo" : "moveTo"](...geo.toCanvas(x, y)));
      ctx.stroke();
      ctx.restore();
    };
    if (drivesBox.checked) {
      for (const path of drives) {
        line({ path }, "rgba(17, 24, 39, 0.55)", [], 3.5);
        line({ path }, "rgba(255, 255, 255, 0.9)", [], 1.5);
      }
    }
    line(state.routes?.shortest, SHORTEST_COLOR, [6, 5]);
    line(state.routes?.terrain, ROUTE_COLOR, []);
    const marker = (point, fill) => {
      if (!point) return;
      const [cx, cy] = geo.toCanvas(...point);
      ctx.beginPath();
      ctx.arc(cx, cy, 6 * px, 0, 2 * Math.PI);
      ctx.fillStyle = fill;
      ctx.fill();
      ctx.lineWidth = 2 * px;
      ctx.strokeStyle = fill === "#ffffff" ? "#111827" : "#ffffff";
      ctx.stroke();
    };
    marker(state.start, "#ffffff");
    marker(state.goal, "#111827");
  }

  async function plan() {
    if (!state.start || !state.goal) return;
    const body = (table) => ({ map_id: id, start: state.start, goal: state.goal, costs: table });
    fill(routeInfo, h("p", { class: "hint" }, "Planning…"));
    try {
      const [terrain, shortest] = await Promise.all([sendJson("POST", "/v1/routes", body(costs())), sendJson("POST", "/v1/routes", body(shortestCosts()))]);
      state.routes = { terrain, shortest };
      shortest.cost_by_legend = pathCost(map, classes, costs(), shortest.path);
      fill(routeInfo, routeTable(state, terrain, shortest));
    } catch (error) {
      state.routes = null;
      fill(routeInfo, errorBox(error));
    }
    draw();
  }

  canvas.addEventListener("click", (event) => {
    const rect = canvas.getBoundingClientRect();
    const px = ((event.clientX - rect.left) * canvas.width) / rect.width;
    const py = ((event.clientY - rect.top) * canvas.height) / rect.height;
    const point = geo.toWorld(px, py);
    if (!state.start || state.goal) {
      Object.assign(state, { start: point, goal: null, routes: null });
      fill(routeInfo, h("p", { class: "hint" }, `Start at (${point[0].toFixed(2)}, ${point[1].toFixed(2)}) m; now click the goal.`));
      draw();
    } else {
      state.goal = point;
      draw();
      plan();
    }
  });

  const downloads = h(
    "div",
    { class: "downloads" },
    h("button", { type: "button", onclick: () => download(`${path}/color.png`, `map-${shortId(id)}.png`) }, "PNG (color)"),
    h("button", { type: "button", onclick: () => download(`${path}/classes.png`, `map-${shortId(id)}-classes.png`) }, "PNG (classes)"),
    h("button", { type: "button", onclick: () => download(`${path}/nav2.yaml?image=map-${shortId(id)}.pgm`, `map-${shortId(id)}.yaml`) }, "nav2 YAML"),
    h("button", { type: "button", onclick: () => download(`${path}/nav2.pgm?costs=${encodeURIComponent(costQuery(costs()))}`, `map-${shortId(id)}.pgm`) }, "nav2 PGM"),
    h("button", { type: "button", id: "geojson", onclick: () => downloadGeoJson(id, state, costs()) }, "Route GeoJSON"),
  );

  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Map ", h("span", { class: "mono muted" }, shortId(id))), h("span", { class: "muted" }, `${map.width} × ${map.height} cells of ${map.resolution} m · ${map.fusion} fusion · `, h("a", { href: "#/maps" }, "all maps"))),
    h(
      "div",
      { class: "grid" },
      h("section", { class: "panel" }, h("div", { class: "map-wrap" }, canvas), h("p", { class: "hint" }, "Click twice: a start and a goal. North (+y) is up; the pink line is the route by the legend's costs, the dashed one the shortest.")),
      h(
        "div",
        {},
        h("section", { class: "panel" }, h("h2", {}, "Legend and costs"), legend, h("p", { class: "hint" }, "Cost per metre of each terrain; empty is impassable."), h("div", { class: "toggles" }, h("label", {}, shadeBox, confidence ? "Shade cells the map is unsure of" : "No confidence layer (map built before it existed)"), h("label", {}, drivesBox, drives.length ? `The drives' trajectories (${drives.length})` : "No drive of this map's dataset to draw"))),
        h("section", { class: "panel" }, h("h2", {}, "Route"), routeInfo),
        h("section", { class: "panel" }, h("h2", {}, "Downloads"), downloads),
      ),
    ),
  );
  draw();
  addEventListener("resize", draw, { signal });
}

/** The paths of the drives the map was fused from (its dataset's recordings), as [x, y] lists. */
async function trajectories(map, signal) {
  if (!map.dataset_id) return [];
  try {
    const dataset = await getJson(`/v1/datasets/${encodeURIComponent(map.dataset_id)}`, { signal });
    const paths = await Promise.all(dataset.recording_ids.map((id) => getJson(`/v1/recordings/${encodeURIComponent(id)}/trajectory`, { signal })));
    return paths.map((p) => p.items.map((q) => [q.x, q.y]));
  } catch (error) {
    if (error?.name === "AbortError") throw error;
    return [];
  }
}

function routeTable(state, terrain, shortest) {
  const row = (name, color, dashed, cost, route, id) =>
    h(
      "tr",
      {},
      h("td", {}, h("span", { class: "route-key", style: { background: dashed ? `repeating-linear-gradient(90deg, ${color} 0 6px, transparent 6px 10px)` : color } }), name),
      h("td", { class: "num", id: `${id}-cost`, dataset: { cost } }, Number.isFinite(cost) ? cost.toFixed(2) : "impassable"),
      h("td", { class: "num", id: `${id}-length`, dataset: { length: route.length_m } }, `${route.length_m.toFixed(2)} m`),
    );
  const [sx, sy] = state.start;
  const [gx, gy] = state.goal;
  return h(
    "div",
    { id: "route", dataset: { start: JSON.stringify(state.start), goal: JSON.stringify(state.goal) } },
    h("p", { class: "hint" }, `From (${sx.toFixed(2)}, ${sy.toFixed(2)}) to (${gx.toFixed(2)}, ${gy.toFixed(2)}) m.`),
    h("table", { class: "routes-table" }, h("thead", {}, h("tr", {}, h("th", {}, "Route"), h("th", { class: "num" }, "Cost"), h("th", { class: "num" }, "Length"))), h("tbody", {}, row("By terrain", ROUTE_COLOR, false, terrain.cost, terrain, "route"), row("Shortest", SHORTEST_COLOR, true, shortest.cost_by_legend, shortest, "shortest"))),
    h("p", { class: "hint" }, "Both costs by the legend's costs; the shortest route is planned with every cost 1."),
  );
}

/** `KEY:COST,...` of `nav2.pgm`, `null` for impassable. */
function costQuery(table) {
  return Object.entries(table)
    .map(([k, v]) => `${k}:${v === null ? "null" : v}`)
    .join(",");
}

async function downloadGeoJson(id, state, costs) {
  if (!state.start || !state.goal) return;
  const response = await api("/v1/routes", { method: "POST", json: { map_id: id, start: state.start, goal: state.goal, costs }, headers: { Accept: "application/geo+json" } });
  saveBlob(await response.blob(), `route-${shortId(id)}.geojson`);
}
