// The embedding scatter, interactive: each clip of a clustering a dot on a canvas at its first
// two principal components (`GET /v1/clusterings/{id}/points`), in its cluster's color. The
// dot nearest the pointer (within a few pixels) is named in a tooltip; a click selects it.

import { h } from "./ui.js";

const RADIUS = 4;
/** How near the pointer a dot must be to count as hovered, CSS pixels. */
const REACH = 10;
const MARGIN = 14;

/**
 * `points`: the route's items; `colors`, `names`: the clustering's. `onSelect(point)` runs on
 * a click (and on `select`). Returns `{ el, select }`.
 */
export function scatterPlot(points, { colors, names, onSelect }) {
  const canvas = h("canvas", { id: "scatter-canvas", role: "img", "aria-label": "the clips' embeddings on their first two principal components, colored by cluster; hover a dot to name its clip, click it to see and hear it" });
  const tip = h("div", { class: "scatter-tip", id: "scatter-tip", hidden: true });
  const el = h("div", { class: "scatter-wrap" }, canvas, tip);
  const state = { hovered: null, selected: null, screen: [] };
  const label = (p) => `${names[p.cluster] || `cluster ${p.cluster}`} · clip ${p.clip_index}`;

  const layout = () => {
    const side = canvas.clientWidth || 400;
    const [xs, ys] = [points.map((p) => p.x), points.map((p) => p.y)];
    const span = (v) => [Math.min(...v), Math.max(...v)];
    const [[x0, x1], [y0, y1]] = [span(xs), span(ys)];
    const sx = (side - 2 * MARGIN) / Math.max(x1 - x0, 1e-12);
    const sy = (side - 2 * MARGIN) / Math.max(y1 - y0, 1e-12);
    // Where a point lands, in CSS pixels from the canvas's top left: tests hover by it.
    Object.assign(canvas.dataset, { x0: MARGIN - sx * x0, sx, y0: side - MARGIN + sy * y0, sy: -sy });
    state.screen = points.map((p) => [MARGIN + sx * (p.x - x0), side - MARGIN - sy * (p.y - y0)]);
    return side;
  };

  const draw = () => {
    const side = layout();
    const ratio = window.devicePixelRatio || 1;
    canvas.width = Math.round(side * ratio);
    canvas.height = Math.round(side * ratio);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, side, side);
    ctx.globalAlpha = 0.85;
    points.forEach((p, i) => dot(ctx, state.screen[i], colors[p.cluster] || "#808080", RADIUS));
    ctx.globalAlpha = 1;
    for (const [i, color] of [
      [state.hovered, "#6b7280"],
      [state.selected, "#111827"],
    ]) {
      if (i !== null) ring(ctx, state.screen[i], color);
    }
  };

  const nearest = (event) => {
    const box = canvas.getBoundingClientRect();
    const [x, y] = [event.clientX - box.left, event.clientY - box.top];
    let best = null;
    let bestD = REACH * REACH;
    state.screen.forEach(([px, py], i) => {
      const d = (px - x) ** 2 + (py - y) ** 2;
      if (d <= bestD) [best, bestD] = [i, d];
    });
    return best;
  };

  canvas.addEventListener("mousemove", (event) => {
    const i = nearest(event);
    if (i === state.hovered) return;
    state.hovered = i;
    canvas.style.cursor = i === null ? "default" : "pointer";
    tip.hidden = i === null;
    if (i !== null) {
      const p = points[i];
      tip.replaceChildren(h("b", {}, label(p)), h("span", { class: "muted" }, p.patch ? " · click to see and hear it" : " · click to hear it (no patch)"));
      Object.assign(tip.dataset, { recording: p.recording_id, clip: p.clip_index });
      // Beside the dot, on the side with more room, so that it stays over the plot.
      const [px, py] = state.screen[i];
      const left = px < canvas.clientWidth / 2;
      tip.style.left = left ? `${px + 10}px` : "";
      tip.style.right = left ? "" : `${canvas.clientWidth - px + 10}px`;
      tip.style.top = `${Math.max(0, py - 30)}px`;
    }
    draw();
  });
  canvas.addEventListener("mouseleave", () => {
    state.hovered = null;
    tip.hidden = true;
    draw();
  });
  const select = (i) => {
    state.selected = i;
    draw();
    onSelect(points[i]);
  };
  canvas.addEventListener("click", (event) => {
    const i = nearest(event);
    if (i !== null) select(i);
  });
  new ResizeObserver(() => draw()).observe(canvas);
  return {
    el,
    /** Selects the point of (recording, clip), as a click on it would. */
    select: (recordingId, clipIndex) => {
      const i = points.findIndex((p) => p.recording_id === recordingId && p.clip_index === clipIndex);
      if (i >= 0) select(i);
    },
  };
}

function dot(ctx, [x, y], color, r) {
  ctx.beginPath();
  ctx.arc(x, y, r, 0, 2 * Math.PI);
  ctx.fillStyle = color;
  ctx.fill();
}

function ring(ctx, [x, y], color) {
  ctx.beginPath();
  ctx.arc(x, y, RADIUS + 3, 0, 2 * Math.PI);
  ctx.lineWidth = 2;
  ctx.strokeStyle = color;
  ctx.stroke();
}
