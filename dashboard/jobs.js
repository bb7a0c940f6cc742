// Jobs: the queue's jobs, kept fresh; one job's detail followed live over its event stream,
// with each pipeline stage and its time, errors in words, cancel and retry; a form that starts
// a pipeline (or one stage) on a dataset.

import { can, getJson, sendJson, streamEvents } from "./api.js";
import { badge, bar, errorBox, every, fill, fmtSeconds, fmtTime, h, pager, shortId } from "./ui.js";

const PAGE = 25;
const LIST_REFRESH_MS = 2000;
const KINDS = ["pipeline", "preprocess", "embed_patches", "train_audio", "cluster", "train_segmentation", "finetune", "build_map", "update", "adapt"];
const FINAL = new Set(["succeeded", "failed", "cancelled"]);

/** How long a job ran (or has been running). */
function runtime(job) {
  if (!job.started_at) return null;
  return (job.finished_at ?? Date.now() / 1000) - job.started_at;
}

export async function render(main, { id, query, signal }) {
  const showStages = h("input", { type: "checkbox", id: "show-stages" });
  const tbody = h("tbody");
  const messages = h("div");
  const showError = (error) => !signal.aborted && messages.replaceChildren(errorBox(error));
  let latest = [];
  const draw = (jobs) => {
    latest = jobs;
    const shown = showStages.checked ? jobs : jobs.filter((j) => !j.parent_id);
    fill(tbody, shown.length ? shown.map((j) => jobRow(j, id)) : h("tr", {}, h("td", { colspan: 6, class: "empty" }, "No jobs yet.")));
  };
  showStages.addEventListener("change", () => draw(latest));
  const list = pager(
    async (cursor) => {
      const page = await getJson(`/v1/jobs?limit=${PAGE}${cursor ? `&after=${encodeURIComponent(cursor)}` : ""}`, { signal });
      return { items: page.jobs, next: page.next };
    },
    draw,
    showError,
  );
  const side = h("div");
  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Jobs"), h("span", { class: "muted" }, "The method's stages run as jobs; a pipeline runs them all.")),
    messages,
    h(
      "div",
      { class: "grid wide-side" },
      h(
        "section",
        { class: "panel", id: "job-list" },
        h("div", { class: "panel-head" }, h("h2", {}, "Queue"), h("label", { class: "toggles" }, showStages, "show stage jobs")),
        h("table", {}, h("thead", {}, h("tr", {}, h("th", {}, "Job"), h("th", {}, "Status"), h("th", {}, "Progress"), h("th", {}, "Stage"), h("th", {}, "Created"), h("th", { class: "num" }, "Time"))), tbody),
        list.el,
      ),
      side,
    ),
  );
  await list.first();
  // The list refreshes itself; the first load above already ran.
  setTimeout(() => every(LIST_REFRESH_MS, signal, () => list.reload().catch(showError)), LIST_REFRESH_MS);
  // The detail's live state reaches the list at once, not at its next refresh.
  if (id) await jobDetail(side, id, signal, () => list.reload().catch(showError));
  else if (can("admin")) side.append(await startForm(query.get("dataset"), signal));
}

function jobRow(job, selectedId) {
  const open = () => (location.hash = `#/jobs/${encodeURIComponent(job.id)}`);
  return h(
    "tr",
    { class: `clickable${job.id === selectedId ? " selected" : ""}`, onclick: open, dataset: { job: job.id } },
    h("td", { class: "nowrap" }, h("a", { href: `#/jobs/${encodeURIComponent(job.id)}` }, job.kind), " ", h("span", { class: "muted mono" }, shortId(job.id))),
    h("td", {}, badge(job.status)),
    h("td", { class: "nowrap" }, bar(job.progress), " ", h("span", { class: "muted" }, `${Math.round(job.progress * 100)} %`)),
    h("td", { class: "muted" }, job.stage || ""),
    h("td", { class: "muted nowrap" }, fmtTime(job.created_at)),
    h("td", { class: "num" }, fmtSeconds(runtime(job))),
  );
}

async function jobDetail(side, id, signal, onStatus) {
  const panel = h("section", { class: "panel", id: "job-detail" });
  side.append(panel);
  let job = await getJson(`/v1/jobs/${encodeURIComponent(id)}`, { signal });
  const stages = h("div");
  const head = h("div");
  const redraw = () => drawDetail(head, job);
  redraw();
  fill(panel, head, stages);
  const refreshStages = () => drawStages(stages, job, signal).catch((e) => !signal.aborted && stages.replaceChildren(errorBox(e)));
  await refreshStages();
  if (FINAL.has(job.status)) return;
  // Live: each event updates the header at once; the stage table follows at most every second.
  let lastStages = Date.now();
  try {
    await streamEvents(
      `/v1/jobs/${encodeURIComponent(id)}/events`,
      (name, data) => {
        if (name !== "job") return;
        const before = job.status;
        Object.assign(job, JSON.parse(data));
        redraw();
        if (job.status !== before) onStatus();
        if (Date.now() - lastStages > 1000 || FINAL.has(job.status)) {
          lastStages = Date.now();
          refreshStages();
        }
      },
      signal,
    );
    // The stream ends after the final state: read the whole job (result, times) once more.
    job = await getJson(`/v1/jobs/${encodeURIComponent(id)}`, { signal });
    redraw();
    onStatus();
    await refreshStages();
  } catch (error) {
    if (error?.name !== "AbortError") panel.append(errorBox(error));
  }
}

function drawDetail(head, job) {
  const pct = Math.round((job.progress || 0) * 100);
  const progress = h("div", { class: `progress${job.status === "succeeded" ? " ok" : job.status === "failed" ? " bad" : ""}`, id: "job-progress", role: "progressbar", "aria-valuenow": pct, "aria-valuemin": 0, "aria-valuemax": 100 }, h("div", { style: { width: `${pct}%` } }));
  const actions = h("div", { class: "actions" });
  if (can("admin") && !FINAL.has(job.status)) actions.append(h("button", { type: "button", class: "danger", onclick: () => cancel(job, head) }, job.cancel_requested ? "Cancelling…" : "Cancel"));
  if (can("admin") && (job.status === "failed" || job.status === "cancelled")) actions.append(h("button", { type: "button", class: "primary", onclick: () => retry(job, head) }, "Retry"));
  fill(
    head,
    h("h2", {}, `${job.kind} `, badge(job.status)),
    h("p", { class: "mono muted" }, job.id),
    progress,
    h("p", { id: "job-progress-text" }, [`${pct} %`, ...doing(job)].join(" · ")),
    job.error ? h("p", { class: "error", role: "alert" }, `Failed: ${job.error}`) : null,
    !job.error && job.last_error ? h("p", { class: "error" }, `Attempt ${job.attempt - 1} failed: ${job.last_error}; it will run again.`) : null,
    h(
      "dl",
      { class: "kv" },
      h("dt", {}, "Dataset"),
      h("dd", {}, job.dataset_id ? h("span", { class: "mono" }, shortId(job.dataset_id)) : "–"),
      h("dt", {}, "Attempt"),
      h("dd", {}, `${job.attempt} of ${job.max_attempts}`),
      h("dt", {}, "Created"),
      h("dd", {}, fmtTime(job.created_at)),
      h("dt", {}, "Started"),
      h("dd", {}, fmtTime(job.started_at)),
      h("dt", {}, "Finished"),
      h("dd", {}, fmtTime(job.finished_at)),
      h("dt", {}, "Time"),
      h("dd", {}, fmtSeconds(runtime(job))),
      job.parent_id ? [h("dt", {}, "Part of"), h("dd", {}, h("a", { href: `#/jobs/${job.parent_id}` }, shortId(job.parent_id)))] : null,
    ),
    resultLinks(job.result),
    actions,
    h("details", {}, h("summary", { class: "muted" }, "Parameters"), h("pre", { class: "json" }, JSON.stringify(job.params, null, 2))),
  );
}

/** The stage and the worker's last words, without saying the stage twice. */
function doing(job) {
  const message = (job.message || "").trim().replace(/:$/, "");
  if (!job.stage) return message ? [message] : [];
  return message && message !== job.stage ? (message.startsWith(job.stage) ? [message] : [job.stage, message]) : [job.stage];
}

/** The dashboard page of each kind of id a job's result names. */
const RESULT_PAGES = {
  audio_model_id: (id) => `#/models/${encodeURIComponent(id)}?kind=audio`,
  clustering_id: (id) => `#/clusterings/${encodeURIComponent(id)}`,
  segmentation_model_id: (id) => `#/models/${encodeURIComponent(id)}?kind=segmentation`,
  map_id: (id) => `#/maps/${encodeURIComponent(id)}`,
};

/** Links to what a finished job made. */
function resultLinks(result) {
  if (!result) return null;
  const links = [];
  if (result.clustering_id) links.push(h("a", { class: "button", href: `#/clusterings/${encodeURIComponent(result.clustering_id)}`, id: "open-clustering" }, "Name the clusters"));
  if (result.segmentation_model_id) links.push(h("a", { class: "button", href: `#/models/${encodeURIComponent(result.segmentation_model_id)}?kind=segmentation`, id: "open-model" }, "Training curves"));
  if (result.map_id) links.push(h("a", { class: "button", href: `#/maps/${encodeURIComponent(result.map_id)}`, id: "open-map" }, "Open the map"));
  const ids = ["audio_model_id", "clustering_id", "segmentation_model_id", "map_id"].filter((k) => result[k]);
  return h(
    "div",
    {},
    h("h3", {}, "Result"),
    driftLine(result),
    ids.length ? h("dl", { class: "kv" }, ids.map((k) => [h("dt", {}, k.replace(/_id$/, "").replace(/_/g, " ")), h("dd", { class: "mono" }, RESULT_PAGES[k] ? h("a", { href: RESULT_PAGES[k](result[k]) }, shortId(result[k])) : shortId(result[k]))])) : h("pre", { class: "json" }, JSON.stringify(result, null, 2)),
    links.length ? h("div", { class: "actions" }, links) : null,
  );
}

/** An `adapt` job's measurement and decision, in words. */
function driftLine(result) {
  const d = result.drift;
  if (!d) return null;
  const pct = (x) => `${(100 * x).toFixed(1)} %`;
  const decision = result.adapted ? "adapted: the model was fine-tuned on the recording and the map fused again" : "not adapted: the model sees it about as surely as its training drives, in their light";
  return h(
    "p",
    { id: "drift" },
    `Mean confidence ${pct(d.confidence)} on the new recording against ${pct(d.reference_confidence)} on the dataset's drives: a drop of ${pct(d.drop)} (threshold ${pct(d.threshold)}); light ${d.light_change.toFixed(2)} × the training light's (threshold ${d.light_threshold.toFixed(1)} ×); ${decision}.`,
  );
}

/** The pipeline's stages (its child jobs) with status and time; the result adds reuse. */
async function drawStages(el, job, signal) {
  if (job.kind !== "pipeline") return;
  const page = await getJson(`/v1/jobs?parent_id=${encodeURIComponent(job.id)}&limit=50`, { signal });
  const children = [...page.jobs].sort((a, b) => a.created_at - b.created_at);
  const reused = new Map((job.result?.stages || []).map((s) => [s.job_id, s]));
  fill(
    el,
    h("h3", {}, "Stages"),
    children.length
      ? h(
          "table",
          { id: "stages" },
          h("thead", {}, h("tr", {}, h("th", {}, "Stage"), h("th", {}, "Status"), h("th", {}, "Progress"), h("th", { class: "num" }, "Time"))),
          h(
            "tbody",
            {},
            children.map((c) => {
              const stage = reused.get(c.id);
              const time = stage ? stage.seconds : runtime(c);
              return h(
                "tr",
                { class: "clickable", onclick: () => (location.hash = `#/jobs/${c.id}`) },
                h("td", { title: c.kind }, stage?.name || c.kind, stage?.reused ? h("span", { class: "muted" }, " (reused)") : null),
                h("td", {}, badge(c.status)),
                h("td", {}, bar(c.progress)),
                h("td", { class: "num" }, fmtSeconds(time)),
              );
            }),
          ),
        )
      : h("p", { class: "muted" }, "No stage has started yet."),
  );
}

async function cancel(job, head) {
  try {
    Object.assign(job, await sendJson("POST", `/v1/jobs/${encodeURIComponent(job.id)}/cancel`, undefined));
  } catch (error) {
    head.append(errorBox(error));
  }
}

/** Runs the same job again as a new one (the queue's own retries are for failed attempts). */
async function retry(job, head) {
  try {
    const made = await sendJson("POST", "/v1/jobs", { kind: job.kind, dataset_id: job.dataset_id, params: job.params, priority: job.priority });
    location.hash = `#/jobs/${encodeURIComponent(made.id)}`;
  } catch (error) {
    head.append(errorBox(error));
  }
}

async function startForm(datasetId, signal) {
  const datasets = (await getJson("/v1/datasets?limit=500", { signal })).items;
  const dataset = h("select", { name: "dataset_id", required: true }, datasets.map((d) => h("option", { value: d.id, selected: d.id === datasetId }, `${d.name} (${d.recording_ids.length} recording${d.recording_ids.length === 1 ? "" : "s"}, K = ${d.num_classes})`)));
  const kind = h("select", { name: "kind" }, KINDS.map((k) => h("option", { value: k }, k)));
  const params = h("textarea", { name: "params", rows: 14, spellcheck: "false" }, "{}");
  const result = h("div");
  const form = h(
    "form",
    { id: "start-job" },
    datasets.length ? null : h("p", { class: "notice" }, "Make a dataset on the Fleet page first."),
    h("label", {}, "Dataset", dataset),
    h("label", {}, "Kind", kind),
    h("label", {}, "Parameters (JSON; {} takes every stage's defaults)", params),
    h("div", { class: "actions" }, h("button", { type: "submit", class: "primary", disabled: !datasets.length }, "Start")),
    result,
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    let parsed;
    try {
      parsed = JSON.parse(params.value || "{}");
    } catch (error) {
      result.replaceChildren(errorBox(new Error(`The parameters are not JSON: ${error.message}`)));
      return;
    }
    try {
      const made = await sendJson("POST", "/v1/jobs", { kind: kind.value, dataset_id: dataset.value, params: parsed });
      location.hash = `#/jobs/${encodeURIComponent(made.id)}`;
    } catch (error) {
      result.replaceChildren(errorBox(error));
    }
  });
  return h("section", { class: "panel" }, h("h2", {}, "Start a job"), form);
}
