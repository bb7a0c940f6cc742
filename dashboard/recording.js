// Recording: one time scrubber over a drive. At the chosen instant the page shows the camera
// frame, its bird's-eye view with the robot path, the predicted mask over that view, the
// spectrogram of the clip under the wheel and a player for that clip's sound; a strip of clip
// clusters runs along the whole drive (click it to jump). One color per cluster everywhere:
// the maps', from `GET /v1/clusterings/{id}`.

import { api, blobUrl, getJson } from "./api.js";
import { errorBox, fill, fmtClock, fmtSeconds, greyChannel, h, shortId } from "./ui.js";

/** Waits this long after the scrubber stops before loading the instant's pictures. */
const SETTLE_MS = 120;

/** The last frame taken at or before `t` (the first one before the drive's first frame). */
export function frameAt(frames, t) {
  let lo = 0;
  let hi = frames.length - 1;
  while (lo < hi) {
    const mid = (lo + hi + 1) >> 1;
    if (frames[mid].timestamp <= t) lo = mid;
    else hi = mid - 1;
  }
  return frames[lo];
}

/** A picture behind the token that replaces the previous one (and frees it) when it arrives. */
function picture(id, alt) {
  const img = h("img", { id, alt, class: "view" });
  let current = null;
  let wanted = 0;
  return {
    el: img,
    async show(path) {
      const ticket = ++wanted;
      try {
        const url = path ? await blobUrl(path) : null;
        if (ticket !== wanted) {
          if (url) URL.revokeObjectURL(url);
          return;
        }
        if (current) URL.revokeObjectURL(current);
        current = url;
        img.hidden = !url;
        if (url) img.src = url;
        img.title = "";
      } catch (error) {
        if (ticket !== wanted) return;
        img.hidden = true;
        img.title = error.message;
        img.dispatchEvent(new CustomEvent("failed", { detail: error }));
      }
    },
  };
}

/** A PNG behind the token, decoded (an ImageBitmap), or null without a path. */
async function bitmap(path) {
  if (!path) return null;
  const blob = await (await api(path)).blob();
  return createImageBitmap(blob);
}

function rgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16) & 255, (n >> 8) & 255, n & 255];
}

/**
 * The bird's-eye view with the robot path, and over it the predicted mask in the clusters'
 * colors (those of the map), each pixel's opacity scaled by the model's confidence when asked.
 * The view is drawn as soon as it arrives and the mask laid over it when the model has
 * predicted it (inference takes longer than a PNG), so the panel is never blank meanwhile.
 * `data-frame` and `data-mask` on the canvas say what it shows.
 */
function bevView() {
  const canvas = h("canvas", { id: "bev", class: "view", "aria-label": "the bird's-eye view with the robot path and the predicted mask" });
  const status = h("span", { class: "muted" });
  let layers = null; // { bev, classes, confidence }
  let wanted = 0;
  const view = {
    el: canvas,
    status,
    opacity: 0.55,
    weighByConfidence: false,
    colors: [],
    async show(frameIndex, bevPath, maskPath, confidencePath) {
      const ticket = ++wanted;
      const bev = await bitmap(bevPath);
      if (ticket !== wanted) return;
      layers = { bev, classes: null, confidence: null };
      canvas.dataset.frame = frameIndex;
      canvas.dataset.mask = maskPath ? "loading" : "none";
      status.textContent = maskPath ? " The model is predicting the mask…" : "";
      view.draw();
      if (!maskPath) return;
      try {
        const [classes, confidence] = await Promise.all([bitmap(maskPath), bitmap(confidencePath)]);
        if (ticket !== wanted) return;
        layers = { bev, classes: greyChannel(classes), confidence: confidence && greyChannel(confidence) };
        canvas.dataset.mask = "drawn";
        status.textContent = "";
        view.draw();
      } catch (error) {
        if (ticket !== wanted) return;
        canvas.dataset.mask = "failed";
        status.textContent = ` No mask: ${error.message}`;
      }
    },
    draw() {
      if (!layers?.bev) return;
      const { bev, classes, confidence } = layers;
      canvas.width = bev.width;
      canvas.height = bev.height;
      const ctx = canvas.getContext("2d");
      ctx.drawImage(bev, 0, 0);
      if (!classes || classes.length !== bev.width * bev.height) return;
      const image = ctx.getImageData(0, 0, bev.width, bev.height);
      const colors = view.colors.map(rgb);
      for (let i = 0; i < classes.length; i += 1) {
        const c = classes[i];
        if (c === 255 || !colors[c]) continue;
        const a = view.opacity * (view.weighByConfidence && confidence ? confidence[i] / 255 : 1);
        for (let k = 0; k < 3; k += 1) image.data[4 * i + k] = image.data[4 * i + k] * (1 - a) + colors[c][k] * a;
      }
      ctx.putImageData(image, 0, 0);
    },
  };
  return view;
}

export async function render(main, { id, signal }) {
  const base = `/v1/recordings/${encodeURIComponent(id)}`;
  const [recording, frameList, models] = await Promise.all([getJson(base, { signal }), getJson(`${base}/frames`, { signal }), getJson("/v1/segmentation-models?limit=500", { signal })]);
  const frames = frameList.items;
  const spans = recording.summary.spans;
  const clipSeconds = recording.summary.clip_seconds || 0.5;
  const start = spans.audio.start;
  const end = spans.audio.end;
  const clipCount = Math.floor((end - start) / clipSeconds + 1e-9);
  // Segmentation models, newest first: the mask and the clusters come from the chosen one.
  const modelChoices = [...models.items].reverse();

  const scrubber = h("input", { type: "range", id: "scrubber", min: start, max: end, step: "any", value: start + clipSeconds / 2, "aria-label": "time in the drive" });
  const clock = h("span", { class: "clock", id: "clock" });
  const frameInfo = h("span", { class: "muted" });
  const clipInfo = h("span", { class: "muted" });
  const camera = picture("camera", "the camera frame");
  const bev = bevView();
  const spectrogram = picture("spectrogram", "the clip's spectrogram");
  const audio = h("audio", { id: "clip-audio", controls: true, preload: "auto" });
  const opacity = h("input", { type: "range", min: 0, max: 1, step: 0.05, value: bev.opacity, "aria-label": "mask opacity" });
  opacity.addEventListener("input", () => {
    bev.opacity = Number(opacity.value);
    bev.draw();
  });
  const byConfidence = h("input", { type: "checkbox", id: "mask-confidence" });
  const modelSelect = h(
    "select",
    { id: "model-select", "aria-label": "segmentation model" },
    h("option", { value: "" }, "no mask"),
    modelChoices.map((m, i) => h("option", { value: m.id, selected: i === 0 }, `model ${shortId(m.id)}${m.dataset_id ? ` (dataset ${shortId(m.dataset_id)})` : ""}`)),
  );
  const strip = h("canvas", { id: "cluster-strip", width: 1200, height: 36, "aria-label": "clip clusters along the drive; click to jump" });
  const stripLegend = h("div", { class: "strip-legend" });
  const messages = h("div");
  const playDrive = h("button", { type: "button", id: "play-drive" }, "▶ Play the drive");
  let audioUrl = null;
  let clusters = null; // { byClip: Map(index → cluster), colors, names }
  let shown = { frame: null, clip: null };
  let playing = false;

  const clipAt = (t) => Math.max(0, Math.min(clipCount - 1, Math.floor((t - start) / clipSeconds)));

  async function loadClusters() {
    clusters = null;
    const model = modelChoices.find((m) => m.id === modelSelect.value);
    if (model?.clustering_id) {
      const [clustering, rows] = await Promise.all([getJson(`/v1/clusterings/${encodeURIComponent(model.clustering_id)}`, { signal }), getJson(`/v1/clusterings/${encodeURIComponent(model.clustering_id)}/assignments?recording_id=${encodeURIComponent(id)}`, { signal })]);
      clusters = { byClip: new Map(rows.map((r) => [r.clip_index, r.cluster])), colors: clustering.colors, names: clustering.names };
    }
    bev.colors = clusters?.colors || [];
    drawStrip();
  }

  function drawStrip() {
    const ctx = strip.getContext("2d");
    ctx.fillStyle = "#e5e7eb";
    ctx.fillRect(0, 0, strip.width, strip.height);
    const w = strip.width / Math.max(1, clipCount);
    if (clusters) {
      for (const [clip, cluster] of clusters.byClip) {
        ctx.fillStyle = clusters.colors[cluster] || "#808080";
        ctx.fillRect(clip * w, 0, Math.ceil(w), strip.height);
      }
      fill(
        stripLegend,
        clusters.colors.map((color, k) => h("span", { class: "chip" }, h("span", { class: "swatch", style: { background: color } }), clusters.names[k] || `cluster ${k}`)),
        h("span", { class: "chip muted" }, h("span", { class: "swatch" }), "not in the clustering"),
      );
    } else {
      fill(stripLegend, h("span", { class: "muted" }, "No clustering of this recording for the chosen model."));
    }
    const x = ((Number(scrubber.value) - start) / (end - start)) * strip.width;
    ctx.fillStyle = "#111827";
    ctx.fillRect(x - 1.5, 0, 3, strip.height);
  }

  async function showInstant() {
    const t = Number(scrubber.value);
    const frame = frameAt(frames, t);
    const clip = clipAt(t);
    fill(clock, fmtClock(t), h("span", { class: "muted" }, ` · ${fmtSeconds(t - start)} into the drive`));
    frameInfo.textContent = `frame ${frame.index} at ${fmtSeconds(frame.timestamp - start)}`;
    const cluster = clusters?.byClip.get(clip);
    clipInfo.textContent = `clip ${clip} (${fmtSeconds(clip * clipSeconds)}–${fmtSeconds((clip + 1) * clipSeconds)})${cluster === undefined ? "" : ` · ${clusters.names[cluster] || `cluster ${cluster}`}`}`;
    drawStrip();
    const loads = [];
    if (shown.frame !== frame.index || shown.model !== modelSelect.value || shown.confidence !== byConfidence.checked) {
      shown.confidence = byConfidence.checked;
      shown.frame = frame.index;
      shown.model = modelSelect.value;
      const f = `${base}/frames/${frame.index}`;
      loads.push(camera.show(`${f}/image`), showBev(frame));
    }
    if (shown.clip !== clip) {
      shown.clip = clip;
      loads.push(spectrogram.show(`${base}/clips/${clip}/spectrogram.png?clip_seconds=${clipSeconds}`), loadAudio(clip));
    }
    await Promise.all(loads);
  }

  function showBev(frame) {
    const masks = `/v1/segmentation-models/${encodeURIComponent(modelSelect.value)}/masks?recording_id=${encodeURIComponent(id)}&frame_index=${frame.index}`;
    bev.weighByConfidence = byConfidence.checked;
    return bev.show(frame.index, `${base}/frames/${frame.index}/bev.png?overlay=path&clip_seconds=${clipSeconds}`, modelSelect.value ? masks : null, modelSelect.value && byConfidence.checked ? `${masks}&format=confidence` : null);
  }

  async function loadAudio(clip) {
    const url = await blobUrl(`${base}/clips/${clip}/audio.wav?clip_seconds=${clipSeconds}`);
    if (shown.clip !== clip) {
      URL.revokeObjectURL(url);
      return;
    }
    if (audioUrl) URL.revokeObjectURL(audioUrl);
    audioUrl = url;
    audio.src = url;
    if (playing) await audio.play().catch(() => stopDrive());
  }

  // Playing the drive: each clip's sound in turn, the scrubber following.
  function stopDrive() {
    playing = false;
    playDrive.textContent = "▶ Play the drive";
  }
  playDrive.addEventListener("click", async () => {
    if (playing) {
      stopDrive();
      audio.pause();
      return;
    }
    playing = true;
    playDrive.textContent = "❚❚ Pause";
    await audio.play().catch((error) => {
      stopDrive();
      messages.replaceChildren(errorBox(new Error(`The browser would not play the clip: ${error.message}`)));
    });
  });
  audio.addEventListener("ended", () => {
    if (!playing) return;
    const next = clipAt(Number(scrubber.value)) + 1;
    if (next >= clipCount) return stopDrive();
    scrubber.value = start + (next + 0.5) * clipSeconds;
    showInstant().catch(report);
  });

  const report = (error) => !signal.aborted && messages.replaceChildren(errorBox(error));
  let settle = null;
  scrubber.addEventListener("input", () => {
    clearTimeout(settle);
    settle = setTimeout(() => showInstant().catch(report), SETTLE_MS);
    drawStrip();
  });
  strip.addEventListener("click", (event) => {
    const rect = strip.getBoundingClientRect();
    scrubber.value = start + ((event.clientX - rect.left) / rect.width) * (end - start);
    showInstant().catch(report);
  });
  modelSelect.addEventListener("change", () => loadClusters().then(showInstant).catch(report));
  byConfidence.addEventListener("change", () => showInstant().catch(report));
  signal.addEventListener("abort", () => {
    audio.pause();
    if (audioUrl) URL.revokeObjectURL(audioUrl);
  });

  const panel = (title, ...body) => h("section", { class: "panel view-panel" }, h("h2", {}, title), ...body);
  fill(
    main,
    h("div", { class: "page-head" }, h("h1", {}, recording.name || `Recording ${shortId(id)}`), h("span", { class: "muted" }, `${recording.robot_id} · ${fmtSeconds(end - start)} · ${recording.frames} frames · ${recording.clips} clips · `, h("a", { href: "#/fleet" }, "fleet"))),
    messages,
    h(
      "section",
      { class: "panel" },
      h("div", { class: "scrub-row" }, playDrive, scrubber, clock),
      strip,
      stripLegend,
      h("div", { class: "scrub-row muted" }, h("label", { class: "inline" }, "Mask of ", modelSelect), h("label", { class: "inline" }, "opacity ", opacity), h("label", { class: "inline" }, byConfidence, " fade where the model is unsure")),
    ),
    h(
      "div",
      { class: "views" },
      panel("Camera", camera.el, h("p", { class: "hint" }, frameInfo)),
      panel("Bird's-eye view", bev.el, h("p", { class: "hint" }, "Forward is up. The robot path is tinted by clip; over the ground the chosen model's mask, in the clusters' colors.", bev.status)),
      panel("Under the wheel", spectrogram.el, audio, h("p", { class: "hint" }, clipInfo)),
    ),
  );
  await loadClusters();
  await showInstant();
}
