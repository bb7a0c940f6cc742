// Fleet: the recordings the robots uploaded (paginated), an upload by drag and drop with its
// progress, and the datasets made of recordings, with a form to make one.

import { can, getJson, sendJson, upload } from "./api.js";
import { errorBox, fill, fmtBytes, fmtClock, fmtSeconds, fmtTime, h, pager, shortId } from "./ui.js";

const PAGE = 20;

/** Content types of `POST /v1/recordings`, by file name. */
function contentTypeOf(name) {
  const lower = name.toLowerCase();
  if (lower.endsWith(".tar.gz") || lower.endsWith(".tgz")) return "application/gzip";
  if (lower.endsWith(".tar")) return "application/x-tar";
  if (lower.endsWith(".zip")) return "application/zip";
  if (lower.endsWith(".mcap")) return "application/x-mcap";
  return null;
}

/** The audio's span: the drive's start and length. */
function span(recording) {
  const audio = recording.summary?.spans?.audio;
  return audio ? { start: audio.start, seconds: audio.end - audio.start } : { start: NaN, seconds: NaN };
}

export async function render(main, { signal }) {
  const messages = h("div");
  const showError = (error) => messages.replaceChildren(errorBox(error));
  const selected = new Set();
  const tbody = h("tbody");
  const recordings = pager(
    (cursor) => getJson(`/v1/recordings?limit=${PAGE}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ""}`, { signal }),
    (items) => fill(tbody, items.length ? items.map((r) => recordingRow(r, selected)) : h("tr", {}, h("td", { colspan: 10, class: "empty" }, "No recordings yet: drop a bundle on the upload box."))),
    showError,
  );
  const datasetsBody = h("tbody");
  const datasets = pager(
    (cursor) => getJson(`/v1/datasets?limit=${PAGE}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ""}`, { signal }),
    (items) => fill(datasetsBody, items.length ? items.map(datasetRow) : h("tr", {}, h("td", { colspan: 6, class: "empty" }, "No datasets yet: tick recordings and make one."))),
    showError,
  );

  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, "Fleet"), h("span", { class: "muted" }, "Drives uploaded by the robots, and the datasets made of them.")),
    messages,
    h(
      "div",
      { class: "grid fleet-grid" },
      h(
        "div",
        {},
        h(
          "section",
          { class: "panel", id: "recordings" },
          h("h2", {}, "Recordings"),
          h(
            "div",
            { class: "table-scroll" },
            h(
            "table",
            {},
            h("thead", {}, h("tr", {}, h("th", {}, ""), h("th", {}, "Robot"), h("th", {}, "Name"), h("th", {}, "Start"), h("th", { class: "num" }, "Duration"), h("th", { class: "num" }, "Frames"), h("th", { class: "num" }, "Clips"), h("th", {}, "Classes"), h("th", { class: "num", title: "clips / frames outside the trajectory" }, "Skipped"), h("th", { class: "num" }, "Size"))),
            tbody,
            ),
          ),
          recordings.el,
        ),
        h(
          "section",
          { class: "panel", id: "datasets" },
          h("h2", {}, "Datasets"),
          h("table", {}, h("thead", {}, h("tr", {}, h("th", {}, "Name"), h("th", { class: "num" }, "Recordings"), h("th", { class: "num" }, "Classes"), h("th", { class: "num" }, "Clip"), h("th", {}, "Created"), h("th", {}, ""))), datasetsBody),
          datasets.el,
        ),
      ),
      h("div", {}, can("upload") ? uploadPanel(() => recordings.reload().catch(showError)) : null, can("admin") ? datasetForm(selected, () => datasets.reload().catch(showError)) : hiddenNote()),
    ),
  );
  await Promise.all([recordings.first(), datasets.first()]);
}

function hiddenNote() {
  return h("section", { class: "panel" }, h("h2", {}, "Datasets"), h("p", { class: "muted" }, "Making datasets needs a token with the admin scope."));
}

function recordingRow(r, selected) {
  const { start, seconds } = span(r);
  const box = h("input", { type: "checkbox", "aria-label": `select ${r.id}`, checked: selected.has(r.id) });
  box.addEventListener("change", () => (box.checked ? selected.add(r.id) : selected.delete(r.id)));
  // Clips / frames outside the trajectory, short so that the row fits beside the upload box.
  const skipped = r.skipped.clips || r.skipped.frames ? `${r.skipped.clips} / ${r.skipped.frames}` : "none";
  return h(
    "tr",
    { dataset: { recording: r.id } },
    h("td", {}, box),
    h("td", { class: "nowrap" }, r.robot_id),
    h("td", { title: r.id }, h("a", { href: `#/recordings/${encodeURIComponent(r.id)}` }, r.name || shortId(r.id))),
    h("td", { class: "start" }, fmtClock(start)),
    h("td", { class: "num" }, fmtSeconds(seconds)),
    h("td", { class: "num" }, r.frames),
    h("td", { class: "num" }, r.clips),
    h("td", {}, classShares(r.class_shares)),
    h("td", { class: "num muted", title: `${r.skipped.clips} clips and ${r.skipped.frames} frames outside the trajectory` }, skipped),
    h("td", { class: "num muted" }, fmtBytes(r.size_bytes)),
  );
}

/**
 * The recording's clips by cluster (of the newest clustering that assigned them) as a stacked
 * bar in the clusters' colors, linking that clustering; a dash before one did.
 */
function classShares(shares) {
  if (!shares || !shares.clips) return h("span", { class: "muted", title: "no clustering has assigned this recording's clips yet" }, "–");
  const label = (c) => `${c.name || `cluster ${c.cluster}`}: ${c.clips} clips (${Math.round(100 * c.share)} %)`;
  const parts = shares.classes.filter((c) => c.clips > 0);
  const top = parts.reduce((a, b) => (b.clips > a.clips ? b : a));
  return h(
    "a",
    { class: "shares-cell", href: `#/clusterings/${encodeURIComponent(shares.clustering_id)}`, title: parts.map(label).join("\n"), "aria-label": `class shares: ${parts.map(label).join("; ")}`, dataset: { clustering: shares.clustering_id } },
    h("span", { class: "shares" }, parts.map((c) => h("span", { dataset: { cluster: c.cluster }, style: { width: `${100 * c.share}%`, background: c.color } }))),
    h("span", { class: "muted nowrap" }, `${Math.round(100 * top.share)} % ${top.name || `cluster ${top.cluster}`}`),
  );
}

function datasetRow(d) {
  return h(
    "tr",
    {},
    h("td", { title: d.id }, d.name),
    h("td", { class: "num" }, d.recording_ids.length),
    h("td", { class: "num" }, d.num_classes),
    h("td", { class: "num" }, `${d.clip_seconds} s`),
    h("td", { class: "muted" }, fmtTime(d.created_at)),
    h("td", { class: "nowrap" }, can("admin") ? h("a", { href: `#/jobs?dataset=${encodeURIComponent(d.id)}` }, "Run pipeline →") : null),
  );
}

function uploadPanel(onStored) {
  const input = h("input", { type: "file", accept: ".tar,.tar.gz,.tgz,.zip,.mcap", hidden: true });
  const progress = h("div", { class: "progress", hidden: true }, h("div"));
  const status = h("p", { class: "hint", "aria-live": "polite" });
  const zone = h(
    "div",
    { class: "dropzone", id: "dropzone" },
    h("strong", {}, "Drop a recording here"),
    "a bundle (tar, tar.gz or zip) or a ROS 2 bag (.mcap) — or ",
    h("button", { type: "button", class: "link-button", onclick: () => input.click() }, "choose a file"),
  );
  const send = async (file) => {
    const type = contentTypeOf(file.name);
    if (!type) {
      status.replaceChildren(errorBox(new Error(`${file.name}: not a .tar, .tar.gz, .zip or .mcap file.`)));
      return;
    }
    progress.hidden = false;
    progress.className = "progress";
    status.textContent = `Uploading ${file.name} (${fmtBytes(file.size)})…`;
    const bar = progress.firstChild;
    try {
      const { status: code, body } = await upload("/v1/recordings", file, type, (sent, total) => {
        bar.style.width = `${total ? (100 * sent) / total : 0}%`;
        status.textContent = sent < total ? `Uploading ${file.name}: ${fmtBytes(sent)} of ${fmtBytes(total)}` : "Validating the recording…";
      });
      bar.style.width = "100%";
      progress.className = "progress ok";
      status.textContent = `${code === 200 ? "Already stored" : "Stored"}: ${body.clips} clips, ${body.frames} frames (${body.skipped.clips} clips and ${body.skipped.frames} frames outside the trajectory skipped).`;
      onStored();
    } catch (error) {
      progress.className = "progress bad";
      status.replaceChildren(errorBox(error));
    }
  };
  input.addEventListener("change", () => input.files[0] && send(input.files[0]));
  zone.addEventListener("dragover", (e) => {
    e.preventDefault();
    zone.classList.add("over");
  });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    const file = e.dataTransfer?.files?.[0];
    if (file) send(file);
  });
  return h("section", { class: "panel" }, h("h2", {}, "Upload"), zone, input, progress, status);
}

function datasetForm(selected, onCreated) {
  const name = h("input", { name: "name", required: true, placeholder: "campus-december" });
  const classes = h("input", { name: "num_classes", type: "number", min: 2, max: 64, value: 5 });
  const clip = h("input", { name: "clip_seconds", type: "number", min: 0.05, max: 10, step: 0.05, value: 0.5 });
  const result = h("div");
  const form = h(
    "form",
    {},
    h("p", { class: "hint" }, "Tick recordings in the list, name the dataset and choose how many terrain classes the clustering looks for. Then run the pipeline on it from the Jobs page."),
    h("label", {}, "Name", name),
    h("label", {}, "Terrain classes (K)", classes),
    h("label", {}, "Clip length, seconds", clip),
    h("div", { class: "actions" }, h("button", { type: "submit", class: "primary" }, "Make dataset")),
    result,
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    if (!selected.size) {
      result.replaceChildren(errorBox(new Error("Tick at least one recording first.")));
      return;
    }
    try {
      const made = await sendJson("POST", "/v1/datasets", {
        name: name.value.trim(),
        recording_ids: [...selected],
        num_classes: Number(classes.value),
        clip_seconds: Number(clip.value),
      });
      result.replaceChildren(h("p", { class: "notice" }, "Dataset made. ", h("a", { href: `#/jobs?dataset=${encodeURIComponent(made.id)}` }, "Run the pipeline on it →")));
      onCreated();
    } catch (error) {
      result.replaceChildren(errorBox(error));
    }
  });
  return h("section", { class: "panel", id: "make-dataset" }, h("h2", {}, "Make a dataset"), form);
}
