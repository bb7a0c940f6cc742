// Models: the audio and segmentation model versions with their lineage (dataset, the
// clustering whose labels trained them, the version they were fine-tuned from), metrics and
// training curves drawn as plots.

import { getJson } from "./api.js";
import { linePlot } from "./plot.js";
import { errorBox, fill, fmtNumber, fmtSeconds, fmtTime, h, pagedRows, shortId } from "./ui.js";

const KINDS = {
  audio: { path: "/v1/audio-models", title: "Audio embedding models" },
  segmentation: { path: "/v1/segmentation-models", title: "Segmentation models" },
};

export async function render(main, { id, query, signal }) {
  if (id) return renderModel(main, query.get("kind") || "segmentation", id, signal);
  const messages = h("div");
  const sections = Object.entries(KINDS).map(([kind, { path, title }]) => {
    const { tbody, list } = pagedRows((url) => getJson(url, { signal }), path, {
      columns: 7,
      empty: "None yet.",
      onError: (error) => messages.replaceChildren(errorBox(error)),
      row: (m) =>
        h(
          "tr",
          { class: "clickable", onclick: () => (location.hash = modelHref(kind, m.id)) },
          h("td", {}, h("a", { href: modelHref(kind, m.id) }, shortId(m.id))),
          h("td", { class: "mono muted" }, shortId(m.dataset_id)),
          h("td", { class: "mono muted" }, kind === "segmentation" ? shortId(m.clustering_id) : "–"),
          h("td", { class: "mono muted" }, m.parent_id ? shortId(m.parent_id) : "–"),
          h("td", { class: "num" }, fmtNumber(m.metrics?.final_loss)),
          h("td", { class: "num" }, fmtSeconds(m.metrics?.train_seconds)),
          h("td", { class: "muted nowrap" }, fmtTime(m.created_at)),
        ),
    });
    const table = h("table", {}, h("thead", {}, h("tr", {}, h("th", {}, "Version"), h("th", {}, "Dataset"), h("th", {}, "Labels from"), h("th", {}, "Parent"), h("th", { class: "num" }, "Final loss"), h("th", { class: "num" }, "Training"), h("th", {}, "Created"))), tbody);
    return { el: h("section", { class: "panel" }, h("h2", {}, title), table, list.el), list };
  });
  fill(main, h("div", { class: "page-head" }, h("h1", {}, "Models"), h("span", { class: "muted" }, "Every trained version, where it came from and how its training went.")), messages, sections.map((s) => s.el));
  await Promise.all(sections.map((s) => s.list.first()));
}

function modelHref(kind, id) {
  return `#/models/${encodeURIComponent(id)}?kind=${kind}`;
}


async function renderModel(main, kind, id, signal) {
  const spec = KINDS[kind] || KINDS.segmentation;
  const model = await getJson(`${spec.path}/${encodeURIComponent(id)}`, { signal });
  const epochs = model.curve?.epochs || [];
  // One small plot per measured series: their scales differ by orders of magnitude.
  const series = [...new Set(epochs.flatMap((e) => Object.keys(e)))].filter((k) => k !== "epoch" && epochs.some((e) => typeof e[k] === "number"));
  const link = (label, href, value) => [h("dt", {}, label), h("dd", { class: "mono" }, value ? (href ? h("a", { href }, shortId(value)) : shortId(value)) : "–")];
  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, `${kind === "audio" ? "Audio" : "Segmentation"} model `, h("span", { class: "mono muted" }, shortId(id))), h("span", { class: "muted" }, fmtTime(model.created_at), " · ", h("a", { href: "#/models" }, "all models"))),
    h(
      "div",
      { class: "grid" },
      h("section", { class: "panel", id: "curves" }, h("h2", {}, "Training"), series.length ? h("div", { class: "plots" }, series.map((k) => linePlot(epochs.filter((e) => typeof e[k] === "number").map((e) => [e.epoch, e[k]]), { series: k, x: "epoch" }))) : h("p", { class: "muted" }, "This version recorded no training curve.")),
      h(
        "div",
        {},
        h(
          "section",
          { class: "panel" },
          h("h2", {}, "Lineage"),
          h(
            "dl",
            { class: "kv" },
            link("Dataset", null, model.dataset_id),
            link("Labels from", model.clustering_id ? `#/clusterings/${encodeURIComponent(model.clustering_id)}` : null, model.clustering_id),
            link("Fine-tuned from", model.parent_id ? modelHref(kind, model.parent_id) : null, model.parent_id),
            link("Made by job", model.job_id ? `#/jobs/${encodeURIComponent(model.job_id)}` : null, model.job_id),
          ),
        ),
        h("section", { class: "panel" }, h("h2", {}, "Metrics"), h("dl", { class: "kv" }, Object.entries(model.metrics || {}).map(([k, v]) => [h("dt", {}, k.replace(/_/g, " ")), h("dd", {}, typeof v === "number" ? fmtNumber(v) : typeof v === "object" ? JSON.stringify(v) : String(v))]))),
        h("section", { class: "panel" }, h("details", {}, h("summary", {}, "Configuration"), h("pre", { class: "json" }, JSON.stringify(model.config, null, 2)))),
      ),
    ),
  );
}

