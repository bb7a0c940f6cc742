// Clustering: the human step of the method. The embedding scatter, and per cluster its color,
// size, a few of its clips to hear (with their spectrograms), and the name and traversal cost
// that a person gives it (`PUT /v1/clusterings/{id}/names` and `.../costs`); names then label
// the maps' legends, and costs are where the map page's route costs start.

import { blobUrl, can, getJson, sendJson } from "./api.js";
import { errorBox, fill, fmtTime, h, pagedRows, shortId } from "./ui.js";

/** Clips shown per cluster: spread evenly over the cluster's clips. */
const EXAMPLES = 4;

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
  const [clustering, rows] = await Promise.all([getJson(path, { signal }), getJson(`${path}/assignments`, { signal })]);
  const clipSeconds = (await datasetClipSeconds(clustering.dataset_id, signal)) ?? 0.5;
  const scatter = h("img", { id: "scatter", class: "view", alt: "the clips' embeddings, two principal components, colored by cluster" });
  blobUrl(`${path}/scatter.png`, { signal })
    .then((url) => (scatter.src = url))
    .catch((error) => scatter.replaceWith(errorBox(error)));

  const player = h("audio", { id: "cluster-audio", preload: "auto" });
  let playerUrl = null;
  signal.addEventListener("abort", () => player.pause());
  const play = async (row, button) => {
    try {
      const url = await blobUrl(`/v1/recordings/${encodeURIComponent(row.recording_id)}/clips/${row.clip_index}/audio.wav?clip_seconds=${clipSeconds}`, { signal });
      if (playerUrl) URL.revokeObjectURL(playerUrl);
      playerUrl = url;
      player.src = url;
      document.querySelectorAll(".clip.playing").forEach((el) => el.classList.remove("playing"));
      button.closest(".clip").classList.add("playing");
      await player.play();
    } catch (error) {
      button.closest(".clip").append(errorBox(error));
    }
  };
  player.addEventListener("ended", () => document.querySelectorAll(".clip.playing").forEach((el) => el.classList.remove("playing")));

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
    const names = nameInputs.map((input) => input.value.trim() || null);
    const costs = Object.fromEntries([...costInputs, unknownCost].map((input) => [input.dataset.costKey, input.value === "" ? null : Number(input.value)]));
    try {
      const answer = await sendJson("PUT", `${path}/names`, { names });
      answer.names.forEach((n, k) => (nameInputs[k].value = n || ""));
      await sendJson("PUT", `${path}/costs`, { costs });
      saved.replaceChildren(h("p", { class: "notice" }, "Saved: maps of this clustering show the names in their legends and start their route costs from these."));
    } catch (error) {
      saved.replaceChildren(errorBox(error));
    }
  });

  const clusterCards = clustering.names.map((_, k) => {
    const clips = spread(
      rows.filter((r) => r.cluster === k),
      EXAMPLES,
    );
    return h(
      "section",
      { class: "panel cluster", dataset: { cluster: k } },
      h("div", { class: "cluster-head" }, h("span", { class: "swatch big", style: { background: clustering.colors[k] } }), nameInputs[k], h("label", { class: "inline muted" }, "cost", costInputs[k]), h("span", { class: "muted nowrap" }, `${clustering.cluster_sizes[k]} clips`)),
      clips.length
        ? h(
            "div",
            { class: "clips" },
            clips.map((row) => {
              const img = h("img", { class: "view", alt: `spectrogram of clip ${row.clip_index}`, loading: "lazy" });
              lazyImage(img, `/v1/recordings/${encodeURIComponent(row.recording_id)}/clips/${row.clip_index}/spectrogram.png?clip_seconds=${clipSeconds}`, signal);
              const button = h("button", { type: "button", class: "clip-play", title: "play this clip" }, "▶");
              button.addEventListener("click", () => play(row, button));
              return h("figure", { class: "clip" }, img, h("figcaption", {}, button, h("a", { href: `#/recordings/${encodeURIComponent(row.recording_id)}`, class: "muted" }, `clip ${row.clip_index}`)));
            }),
          )
        : h("p", { class: "muted" }, "No clip of the dataset fell into this cluster."),
    );
  });

  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Clustering ", h("span", { class: "mono muted" }, shortId(id))), h("span", { class: "muted" }, `${clustering.num_classes} clusters of ${rows.length} clips · `, h("a", { href: "#/clusterings" }, "all clusterings"))),
    h(
      "div",
      { class: "grid" },
      h("div", {}, clusterCards, h("section", { class: "panel cluster-head" }, h("span", { class: "swatch big unknown" }), h("span", { class: "grow" }, "Ground no frame saw (unknown)"), h("label", { class: "inline muted" }, "cost", unknownCost)), h("div", { class: "actions" }, save), saved, player),
      h("section", { class: "panel" }, h("h2", {}, "Embeddings"), scatter, h("p", { class: "hint" }, "Each clip's audio embedding on its first two principal components, colored by cluster. Listen to a cluster's clips, then name it for the terrain it is.")),
    ),
  );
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
function lazyImage(img, path, signal) {
  const observer = new IntersectionObserver(
    (entries) => {
      if (!entries.some((e) => e.isIntersecting)) return;
      observer.disconnect();
      blobUrl(path, { signal })
        .then((url) => (img.src = url))
        .catch(() => (img.alt = "spectrogram unavailable"));
    },
    { rootMargin: "200px" },
  );
  observer.observe(img);
  signal.addEventListener("abort", () => observer.disconnect());
}
