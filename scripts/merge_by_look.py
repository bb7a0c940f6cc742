#!/usr/bin/env python3
"""k-means at K against k-means at K + 1 merged by the look of the clusters' terrain patches.

Reads drives prepared by `terrasense experiment clustering` (target/.../drives/NAME, with the
SE-R embeddings it wrote in assignments/se-r-embeddings.json, the patch features in features/,
and the true classes in gt/clips.csv) and clusters each drive's SE-R embeddings (k-means++,
Lloyd to convergence, the least inertia of 100 restarts, numpy; on these drives it finds the
inertia of the Rust k-means to the third decimal):

- k-means at K: the `cluster` job before the seventeenth session;
- k-means at K + 1, then the two clusters whose patches mix most merged (`clustering::look`:
  for each clip of either with a patch, the share of its 10 nearest patches by cosine, among
  the two clusters' clips, that belong to the other; averaged per cluster, then over the two);
- k-means at K + 1, then the two clusters whose mean unit patches are nearest merged (the
  alternative weighed against it: it also merges two terrains that look alike on average).

Prints one Markdown row per drive: Hungarian accuracy (%) over the clips with a patch and a
class (as `experiment clustering` scores). The true classes score the clusterings only.

Usage: .venv/bin/python scripts/merge_by_look.py DRIVE_DIR ...
"""
import json
import sys

import numpy as np

from cluster_analysis import table
from fit_on_camera_saw import best_centres, load, nearest, print_mean_row

K = 5
NEIGHBOURS = 10


def unit_patches(drive, clips_with_patch):
    """Unit-length patch features, one row per embedded clip with a patch, in order."""
    listed = json.load(open(f"{drive}/features/clips.json"))["clips"]
    f = np.fromfile(f"{drive}/features/features.f32", dtype="<f4").reshape(len(listed), -1).astype(np.float64)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    row_of = {c: i for i, c in enumerate(listed)}
    return np.stack([f[row_of[c]] for c in clips_with_patch])


def mixing(patches, labels, a, b):
    rows = np.where((labels == a) | (labels == b))[0]
    p, own = patches[rows], labels[rows]
    similarity = p @ p.T
    np.fill_diagonal(similarity, -np.inf)
    near = np.argsort(-similarity, axis=1)[:, :NEIGHBOURS]
    cross = (own[near] != own[:, None]).mean(1)
    return 0.5 * (cross[own == a].mean() + cross[own == b].mean())


def centroid_distance(patches, labels, a, b):
    return -np.linalg.norm(patches[labels == a].mean(0) - patches[labels == b].mean(0))


def merged(labels_all, labels_seen, patches, closeness):
    """`labels_all` with the pair of clusters that scores highest by `closeness` merged."""
    ids = sorted(set(labels_seen))
    _, a, b = max((closeness(patches, labels_seen, a, b), a, b) for a in ids for b in ids if a < b)
    return np.unique(np.where(labels_all == b, a, labels_all), return_inverse=True)[1]


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print("| drive | k-means at K (%) | K + 1, merged by patch mixing | K + 1, merged by patch centroids |")
    print("| --- | --- | --- | --- |")
    rows = []
    for drive in sys.argv[1:]:
        x, _, saw, has_class, y = load(drive)
        embedded = [e["clip_index"] for e in json.load(open(f"{drive}/assignments/se-r-embeddings.json")) if e.get("embedding")]
        patches = unit_patches(drive, [c for c, s in zip(embedded, saw) if s])
        scored = has_class & saw
        acc = lambda labels: 100 * table(labels[scored], y[scored], K)[1]
        over = nearest(x, best_centres(x, K + 1))
        scores = [
            acc(nearest(x, best_centres(x))),
            acc(merged(over, over[saw], patches, mixing)),
            acc(merged(over, over[saw], patches, centroid_distance)),
        ]
        rows.append(scores)
        name = drive.rstrip("/").split("/")[-1]
        print(f"| {name} | " + " | ".join(f"{s:.1f}" for s in scores) + " |", flush=True)
    print_mean_row(rows)


if __name__ == "__main__":
    main()
