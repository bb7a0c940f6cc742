// Line plots in SVG: a training curve over epochs, a criterion's curve over K. No library:
// a polyline, dots with tooltips and the range on each axis.

import { fmtNumber, h } from "./ui.js";

const SVG = "http://www.w3.org/2000/svg";

function svg(tag, attrs, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  el.append(...children);
  return el;
}

/**
 * A line plot of `points` ([x, y] pairs) named `series`, over `x` (the axis' word); the point
 * at `mark` (an x) is drawn larger, for a chosen value.
 */
export function linePlot(points, { series, x, mark = null }) {
  const [w, h0, pad] = [320, 150, 44];
  const xs = points.map((p) => p[0]);
  const ys = points.map((p) => p[1]);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  if (y0 === y1) [y0, y1] = [y0 - 1, y1 + 1];
  const px = (v) => pad + (x1 === x0 ? 0.5 : (v - x0) / (x1 - x0)) * (w - pad - 10);
  const py = (v) => 10 + (1 - (v - y0) / (y1 - y0)) * (h0 - pad - 10);
  const line = points.map(([a, b], i) => `${i ? "L" : "M"}${px(a).toFixed(1)},${py(b).toFixed(1)}`).join(" ");
  const text = (tx, ty, s, anchor = "start") => svg("text", { x: tx, y: ty, "text-anchor": anchor, class: "axis" }, s);
  const dot = ([a, b]) => svg("circle", { cx: px(a), cy: py(b), r: a === mark ? 6 : 3, class: a === mark ? "dot mark" : "dot" }, svg("title", {}, `${x} ${a}: ${fmtNumber(b)}`));
  return h(
    "figure",
    { class: "plot", dataset: { series } },
    svg(
      "svg",
      { viewBox: `0 0 ${w} ${h0}`, role: "img", "aria-label": `${series} by ${x}` },
      svg("line", { x1: pad, y1: h0 - pad, x2: w - 10, y2: h0 - pad, class: "frame" }),
      svg("line", { x1: pad, y1: 10, x2: pad, y2: h0 - pad, class: "frame" }),
      svg("path", { d: line, class: "series" }),
      ...points.map(dot),
      text(pad - 4, 14, fmtNumber(y1), "end"),
      text(pad - 4, h0 - pad, fmtNumber(y0), "end"),
      text(pad, h0 - pad + 14, `${x} ${x0}`),
      text(w - 10, h0 - pad + 14, `${x1}`, "end"),
    ),
    h("figcaption", {}, series.replace(/_/g, " ")),
  );
}
