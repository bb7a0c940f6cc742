// Clustering: the human step of the method. The embedding scatter (hover a clip, click it to
// see its terrain patch and spectrogram and hear it), and per cluster its color, size, a
// gallery of its clips' terrain patches, a few of its clips to hear (with their spectrograms),
// and the name and traversal cost that a person gives it (`PUT /v1/clusterings/{id}/names` and
// `.../costs`); names then label the maps' legends, and costs are where the map page's route
// costs start.

import { blobUrl, can, download, getJson, sendJson } from "./api.js";
import { linePlot } from "./plot.js";
import { scatterPlot } from "./scatter.js";
import { errorBox, fill, fmtTime, h, pagedRows, shortId } from "./ui.js";

/** Clips shown per cluster: spread evenly over the cluster's clips. */
const EXAMPLES = 4;
/** Terrain patches in a cluster's gallery, spread evenly over its clips that have one. */
const GALLERY = 12;

export async function render(main, { id, signal }) {
  if (id) return renderClustering(main, id, signal);
  const messages = h("div");
  const { tbody, list } = pagedRows((url) => getJson(url, { signal }), "/v1/clusterings", {
    columns: 4,
    empty: "No clusterings yet: a pipeline's clustering stage makes one.",
    onError: (error) => messages.replaceChildren(errorBox(error)),
    row: (c) =>
      h(
        "tr",
        { class: "clickable", onclick: () => (location.hash = `#/clusterings/${encodeURIComponent(c.id)}`) },
        h("td", {}, h("a", { href: `#/clusterings/${encodeURIComponent(c.id)}` }, shortId(c.id))),
        h("td", { class: "num" }, c.num_classes),
        h("td", {}, c.names.map((n, k) => h("span", { class: "chip" }, h("span", { class: "swatch", style: { background: c.colors?.[k] } }), n || `cluster ${k}`))),
        h("td", { class: "muted nowrap" }, fmtTime(c.created_at)),
      ),
  });
  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Clusterings"), h("span", { class: "muted" }, "The terrain classes the wheel sounds fell into; name them here.")),
    messages,
    h("section", { class: "panel" }, h("table", {}, h("thead", {}, h("tr", {}, h("th", {}, "Clustering"), h("th", { class: "num" }, "K"), h("th", {}, "Clusters"), h("th", {}, "Created"))), tbody), list.el),
  );
  await list.first();
}

/** `count` items spread evenly over `items`. */
function spread(items, count) {
  if (items.length <= count) return items;
  return Array.from({ length: count }, (_, i) => items[Math.floor(((i + 0.5) * items.length) / count)]);
}

async function renderClustering(main, id, signal) {
  const path = `/v1/clusterings/${encodeURIComponent(id)}`;
  // A scatter that fails to load leaves the rest of the page working.
  const [clustering, rows, points] = await Promise.all([getJson(path, { signal }), getJson(`${path}/assignments`, { signal }), getJson(`${path}/points`, { signal }).catch((error) => ({ error }))]);
  // The points carry the dataset's clip length; without them, ask the dataset.
  const clipSeconds = points.clip_seconds ?? (await datasetClipSeconds(clustering.dataset_id, signal)) ?? 0.5;
  const patchSide = points.patch_side_m ?? 1;
  const names = clustering.names.map((n, k) => n || `cluster ${k}`);
  // The scatter's legend; saving names renames it (the tooltips read `names`).
  const legend = names.map((n) => h("span", {}, n));
  const clipPath = (row, what) => `/v1/recordings/${encodeURIComponent(row.recording_id)}/clips/${row.clip_index}/${what}?clip_seconds=${clipSeconds}${what === "patch.png" ? `&patch_side_m=${patchSide}` : ""}`;

  const player = h("audio", { id: "cluster-audio", preload: "auto" });
  let playerUrl = null;
  signal.addEventListener("abort", () => player.pause());
  const play = async (row, button) => {
    try {
      const url = await blobUrl(clipPath(row, "audio.wav"), { signal });
      if (playerUrl) URL.revokeObjectURL(playerUrl);
      playerUrl = url;
      player.src = url;
      detail.pause();
      document.querySelectorAll(".clip.playing").forEach((el) => el.classList.remove("playing"));
      button.closest(".clip").classList.add("playing");
      await player.play();
    } catch (error) {
      button.closest(".clip").append(errorBox(error));
    }
  };
  player.addEventListener("ended", () => document.querySelectorAll(".clip.playing").forEach((el) => el.classList.remove("playing")));

  const detail = pointDetail({ clipPath, names, colors: clustering.colors, signal, onPlay: () => player.pause(), patchSide });
  const plot = points.items?.length ? scatterPlot(points.items, { colors: clustering.colors, names, onSelect: detail.show }) : null;

  const nameInputs = clustering.names.map((name, k) => h("input", { type: "text", value: name || "", placeholder: `cluster ${k}`, maxlength: 100, dataset: { cluster: k }, "aria-label": `name of cluster ${k}`, disabled: !can("admin") }));
  // A cost per cluster and for unknown ground: the one set, else the contract's default.
  const costInput = (key, fallback) => {
    const set = clustering.costs && key in clustering.costs ? clustering.costs[key] : fallback;
    return h("input", { type: "number", min: 0, step: "any", class: "cost", value: set === null ? "" : set, title: "cost per metre; empty is impassable", "aria-label": `cost of ${key}`, dataset: { costKey: key }, disabled: !can("admin") });
  };
  const costInputs = clustering.names.map((_, k) => costInput(String(k), 1));
  const unknownCost = costInput("unknown", 10);
  const saved = h("div", { id: "names-status" });
  const save = h("button", { type: "button", class: "primary", id: "save-names", hidden: !can("admin") }, "Save names and costs");
  save.addEventListener("click", async () => {
    const given = nameInputs.map((input) => input.value.trim() || null);
    const costs = Object.fromEntries([...costInputs, unknownCost].map((input) => [input.dataset.costKey, input.value === "" ? null : Number(input.value)]));
    try {
      const answer = await sendJson("PUT", `${path}/names`, { names: given });
      answer.names.forEach((n, k) => {
        nameInputs[k].value = n || "";
        names[k] = n || `cluster ${k}`;
        legend[k].textContent = names[k];
      });
      await sendJson("PUT", `${path}/costs`, { costs });
      saved.replaceChildren(h("p", { class: "notice" }, "Saved: maps of this clustering show the names in their legends and start their route costs from these."));
    } catch (error) {
      saved.replaceChildren(errorBox(error));
    }
  });

  const gallery = (k) => {
    if (points.error) return h("p", { class: "muted" }, "No patches: the points did not load.");
    const withPatch = points.items.filter((p) => p.cluster === k && p.patch);
    if (!withPatch.length) return h("p", { class: "muted" }, "No clip of this cluster has a terrain patch (no frame saw its ground whole before the wheel got there).");
    return h(
      "div",
      { class: "gallery", "aria-label": `terrain patches of cluster ${k}` },
      spread(withPatch, GALLERY).map((p) => {
        const img = h("img", { class: "patch", alt: `terrain patch of clip ${p.clip_index}`, title: `clip ${p.clip_index}: click to see and hear it`, dataset: { recording: p.recording_id, clip: p.clip_index } });
        lazyImage(img, clipPath(p, "patch.png"), signal, "patch unavailable");
        img.addEventListener("click", () => (plot ? plot.select(p.recording_id, p.clip_index) : detail.show(p)));
        return img;
      }),
    );
  };

  const clusterCards = clustering.names.map((_, k) => {
    const clips = spread(
      rows.filter((r) => r.cluster === k),
      EXAMPLES,
    );
    return h(
      "section",
      { class: "panel cluster", dataset: { cluster: k } },
      h("div", { class: "cluster-head" }, h("span", { class: "swatch big", style: { background: clustering.colors[k] } }), nameInputs[k], h("label", { class: "inline muted" }, "cost", costInputs[k]), h("span", { class: "muted nowrap" }, `${clustering.cluster_sizes[k]} clips`)),
      h("h3", {}, "Ground under the wheel"),
      gallery(k),
      h("h3", {}, "Sounds"),
      clips.length
        ? h(
            "div",
            { class: "clips" },
            clips.map((row) => {
              const img = h("img", { class: "view", alt: `spectrogram of clip ${row.clip_index}` });
              lazyImage(img, clipPath(row, "spectrogram.png"), signal, "spectrogram unavailable");
              const button = h("button", { type: "button", class: "clip-play", title: "play this clip" }, "▶");
              button.addEventListener("click", () => play(row, button));
              return h("figure", { class: "clip" }, img, h("figcaption", {}, button, h("a", { href: `#/recordings/${encodeURIComponent(row.recording_id)}`, class: "muted" }, `clip ${row.clip_index}`)));
            }),
          )
        : h("p", { class: "muted" }, "No clip of the dataset fell into this cluster."),
    );
  });

  const png = h("button", { type: "button", class: "link-button", onclick: () => download(`${path}/scatter.png`, `scatter-${shortId(id)}.png`).catch((error) => detail.el.append(errorBox(error))) }, "scatter.png");
  const scatterPanel = h(
    "section",
    { class: "panel", id: "embeddings" },
    h("h2", {}, "Embeddings"),
    points.error ? errorBox(points.error) : plot ? plot.el : h("p", { class: "muted" }, "This clustering has no clips."),
    h(
      "p",
      { class: "hint" },
      "Each clip's audio embedding on its first two principal components, colored by cluster",
      points.total > points.items?.length ? ` (${points.items.length} of ${points.total} clips, evenly thinned)` : "",
      ". Hover a dot to name its clip; click it to see the ground under the wheel and hear it. Also as ",
      png,
      ".",
    ),
    h("div", { class: "strip-legend" }, names.map((_, k) => h("span", { class: "chip" }, h("span", { class: "swatch", style: { background: clustering.colors[k] } }), legend[k]))),
    detail.el,
  );

  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Clustering ", h("span", { class: "mono muted" }, shortId(id))), h("span", { class: "muted" }, `${clustering.num_classes} clusters of ${rows.length} clips · `, h("a", { href: "#/clusterings" }, "all clusterings"))),
    h(
      "div",
      { class: "grid wide-side" },
      h("div", {}, clusterCards, h("section", { class: "panel cluster-head" }, h("span", { class: "swatch big unknown" }), h("span", { class: "grow" }, "Ground no frame saw (unknown)"), h("label", { class: "inline muted" }, "cost", unknownCost)), h("div", { class: "actions" }, save), saved, player),
      h("div", {}, scatterPanel, kChoicePanel(clustering.metrics?.k_choice)),
    ),
  );
}

/** How K was chosen from the data, when it was: the criterion's curve with the K it chose. */
function kChoicePanel(choice) {
  if (!choice?.curve?.length) return null;
  const words = { silhouette: "the largest mean silhouette", prediction_strength: "the largest K whose prediction strength is at least 0.8" };
  return h(
    "section",
    { class: "panel", id: "k-choice" },
    h("h2", {}, `K = ${choice.chosen}, chosen from the sounds`),
    linePlot(
      choice.curve.map((s) => [s.k, s.score]),
      { series: choice.criterion, x: "K", mark: choice.chosen },
    ),
    h("p", { class: "hint" }, `K was left to the data: the clustering took ${words[choice.criterion] || choice.criterion} over K = ${choice.curve[0].k}..${choice.curve.at(-1).k}, on the clips' audio embeddings.`),
  );
}

/**
 * The selected clip: its terrain patch, its spectrogram and a player that plays it at once.
 * `show(point)` loads a clip; an answer for an earlier one never replaces a later one's.
 */
function pointDetail({ clipPath, names, colors, signal, onPlay, patchSide }) {
  const patch = h("img", { id: "point-patch", class: "view patch-view", alt: "the clip's terrain patch" });
  const spectrogram = h("img", { id: "point-spectrogram", class: "view", alt: "the clip's spectrogram" });
  const audio = h("audio", { id: "point-audio", controls: true, preload: "auto" });
  const title = h("h3", {}, "A clip");
  const note = h("p", { class: "hint" }, "Click a dot (or a patch in a cluster's gallery) to see its ground and hear it.");
  const links = h("p", { class: "hint" });
  const patchFigure = h("figure", {}, patch, h("figcaption", { class: "muted" }, `ground under the wheel (${patchSide} m)`));
  const views = h("div", { class: "point-views", hidden: true }, patchFigure, h("figure", {}, spectrogram, h("figcaption", { class: "muted" }, "spectrogram")));
  const el = h("div", { id: "point-detail", class: "point-detail" }, title, note, views, audio, links);
  const urls = [];
  let shown = 0;
  signal.addEventListener("abort", () => audio.pause());
  audio.addEventListener("play", onPlay);
  const load = async (img, path, ticket) => {
    const url = await blobUrl(path, { signal });
    if (ticket !== shown) return URL.revokeObjectURL(url);
    urls.push(url);
    img.src = url;
  };
  const show = async (p) => {
    const ticket = ++shown;
    urls.splice(0).forEach((u) => URL.revokeObjectURL(u));
    Object.assign(el.dataset, { recording: p.recording_id, clip: p.clip_index });
    title.replaceChildren(h("span", { class: "swatch", style: { background: colors[p.cluster] } }), ` ${names[p.cluster]} · clip ${p.clip_index}`);
    links.replaceChildren(h("a", { href: `#/recordings/${encodeURIComponent(p.recording_id)}` }, `its drive (${shortId(p.recording_id)}) →`));
    views.hidden = false;
    patch.removeAttribute("src");
    spectrogram.removeAttribute("src");
    note.textContent = p.patch ? "" : "No frame saw this clip's ground whole before the wheel reached it, so it has no patch.";
    patchFigure.hidden = !p.patch;
    try {
      await Promise.all([p.patch ? load(patch, clipPath(p, "patch.png"), ticket) : null, load(spectrogram, clipPath(p, "spectrogram.png"), ticket), load(audio, clipPath(p, "audio.wav"), ticket)]);
      if (ticket === shown) await audio.play();
    } catch (error) {
      if (ticket === shown && error.name !== "AbortError") note.replaceChildren(errorBox(error));
    }
  };
  return { el, show, pause: () => audio.pause() };
}

async function datasetClipSeconds(datasetId, signal) {
  if (!datasetId) return null;
  try {
    return (await getJson(`/v1/datasets/${encodeURIComponent(datasetId)}`, { signal })).clip_seconds;
  } catch {
    return null;
  }
}

/** Loads an image behind the token once it scrolls near the window. */
function lazyImage(img, path, signal, failed) {
  const observer = new IntersectionObserver(
    (entries) => {
      if (!entries.some((e) => e.isIntersecting)) return;
      observer.disconnect();
      blobUrl(path, { signal })
        .then((url) => (img.src = url))
        .catch(() => (img.alt = failed));
    },
    { rootMargin: "200px" },
  );
  observer.observe(img);
  signal.addEventListener("abort", () => observer.disconnect());
}
