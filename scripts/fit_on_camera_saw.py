#!/usr/bin/env python3
"""Clusters fitted on every clip or on the clips the camera saw: the same SE-R embedding both ways.

Reads drives prepared by `terrasense experiment clustering` (target/.../drives/NAME, with the
SE-R embeddings it wrote in assignments/se-r-embeddings.json, the patch features'
features/clips.json naming the clips with a patch, the clips' speeds in artifacts/clips.json and
the true classes in gt/clips.csv). For each drive it runs k-means (k-means++, Lloyd to
convergence, the least inertia of 100 restarts, numpy) on the SE-R embeddings twice:

- fitted on every clip with an embedding (the `cluster` job before the seventeenth session);
- fitted on the clips with a patch only, every clip then assigned to its nearest centroid (the
  `cluster` job's `cluster_terrains_fitted_on`).

Prints one Markdown row per drive: the clips without a patch and their mean speed against the
others', and the Hungarian accuracy of each clustering over the clips with a patch (as
`experiment clustering` scores) and over every clip with a class. The true classes score the
clusterings only.

Usage: .venv/bin/python scripts/fit_on_camera_saw.py DRIVE_DIR ...
"""
import csv
import json
import sys

import numpy as np

from cluster_analysis import table

K = 5
RESTARTS = 100


def kmeans_pp(x, k, rng):
    centres = [x[rng.integers(len(x))]]
    for _ in range(k - 1):
        d = ((x[:, None] - np.array(centres)[None]) ** 2).sum(-1).min(1)
        centres.append(x[rng.choice(len(x), p=d / d.sum())])
    return np.array(centres)


def lloyd(x, centres):
    for _ in range(300):
        labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.array(
            [x[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(len(centres))]
        )
        if np.abs(new - centres).max() < 1e-9:
            break
        centres = new
    labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
    return centres, ((x - centres[labels]) ** 2).sum()


def best_centres(x, k=K, restarts=RESTARTS, seed=0):
    rng = np.random.default_rng(seed)
    runs = (lloyd(x, kmeans_pp(x, k, rng)) for _ in range(restarts))
    return min(runs, key=lambda run: run[1])[0]


def nearest(x, centres):
    return ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)


def load(drive):
    """The embedded clips' embeddings, speeds, whether each has a patch, and true classes."""
    embedded = [e for e in json.load(open(f"{drive}/assignments/se-r-embeddings.json")) if e.get("embedding")]
    clips = [e["clip_index"] for e in embedded]
    x = np.array([e["embedding"] for e in embedded], dtype=np.float64)
    with_patch = set(json.load(open(f"{drive}/features/clips.json"))["clips"])
    speed_of = {c["index"]: c.get("speed_m_s") for c in json.load(open(f"{drive}/artifacts/clips.json"))}
    truth = {
        int(r["clip_index"]): int(r["class"])
        for r in csv.DictReader(open(f"{drive}/gt/clips.csv"))
        if r["class"] != ""
    }
    saw = np.array([c in with_patch for c in clips])
    speed = np.array([speed_of.get(c) if speed_of.get(c) is not None else np.nan for c in clips])
    has_class = np.array([c in truth for c in clips])
    y = np.array([truth.get(c, 0) for c in clips])
    return x, speed, saw, has_class, y


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print(
        "| drive | clips without a patch (mean speed, m/s; others') | fitted on every clip: clips with a patch (%) "
        "| fitted on the clips the camera saw | every clip: fitted on every clip (%) | fitted on the clips the camera saw |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    rows = []
    for drive in sys.argv[1:]:
        x, speed, saw, has_class, y = load(drive)
        every = nearest(x, best_centres(x))
        seen = nearest(x, best_centres(x[saw]))
        acc = lambda labels, rows: 100 * table(labels[rows], y[rows], K)[1]
        scores = [acc(every, has_class & saw), acc(seen, has_class & saw), acc(every, has_class), acc(seen, has_class)]
        rows.append(scores)
        unseen = (
            f"{(~saw).sum()} ({np.nanmean(speed[~saw]):.2f}; {np.nanmean(speed[saw]):.2f})"
            if (~saw).any()
            else "0"
        )
        name = drive.rstrip("/").split("/")[-1]
        print(f"| {name} | {unseen} | " + " | ".join(f"{s:.1f}" for s in scores) + " |", flush=True)
    print_mean_row(rows, blank_columns=1)


def print_mean_row(rows, blank_columns=0):
    """The Markdown row of each column's mean over the drives, with its worst in brackets."""
    mean, worst = np.mean(rows, 0), np.min(rows, 0)
    cells = [""] * blank_columns + [f"{m:.1f} ({w:.1f})" for m, w in zip(mean, worst)]
    print("| mean (worst) | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
