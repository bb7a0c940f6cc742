#!/usr/bin/env python3
"""k-means at K against k-means with more clusters merged back by the look of their terrain patches.

Reads drives prepared by `terrasense experiment clustering` (target/.../drives/NAME, with the
SE-R embeddings it wrote in assignments/se-r-embeddings.json, the patch features in features/,
and the true classes in gt/clips.csv) and clusters each drive's SE-R embeddings (k-means++,
Lloyd to convergence, the least inertia of 100 restarts, numpy; on these drives it finds the
inertia of the Rust k-means to the third decimal):

- k-means at K: the `cluster` job before the seventeenth session;
- k-means at K + 1, then the two clusters whose patches mix most merged (the seventeenth
  session's `clustering::look`: for each clip of either with a patch, the share of its 10
  nearest patches by cosine, among the two clusters' clips, that belong to the other; averaged
  per cluster, then over the two; at most 500 patches of a cluster, evenly spread);
- k-means at K + 1, then the two clusters whose mean unit patches are nearest merged (the
  alternative weighed against it: it also merges two terrains that look alike on average);
- k-means at K + 2 and at K + 3, merged by mixing, the pair that mixes most first, down to K;
- the `cluster` job's default since the eighteenth session: of K + 1, K + 2 and K + 3 merged
  down, the most extra clusters whose every merge mixes at least 0.15, else K + 1.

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
MAX_PATCHES = 500
MAX_EXTRA = 3
MIN_MIXING = 0.15


def unit_patches(drive, clips_with_patch):
    """Unit-length patch features, one row per embedded clip with a patch, in order."""
    listed = json.load(open(f"{drive}/features/clips.json"))["clips"]
    f = np.fromfile(f"{drive}/features/features.f32", dtype="<f4").reshape(len(listed), -1).astype(np.float64)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    row_of = {c: i for i, c in enumerate(listed)}
    return np.stack([f[row_of[c]] for c in clips_with_patch])


def sampled(rows):
    """At most MAX_PATCHES of a cluster's rows, evenly spread (`clustering::look::sampled_patches`)."""
    if len(rows) <= MAX_PATCHES:
        return rows
    return rows[np.arange(MAX_PATCHES) * len(rows) // MAX_PATCHES]


def mixing(patches, labels, a, b):
    rows = np.concatenate([sampled(np.where(labels == a)[0]), sampled(np.where(labels == b)[0])])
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


def merged_down(labels_all, saw, patches, k=K):
    """`labels_all` merged, the pair whose patches mix most first, until `k` clusters are left;
    with the mixing of each merge."""
    labels, mixings = labels_all.copy(), []
    while len(set(labels)) > k:
        seen = labels[saw]
        ids = sorted(set(seen))
        m, a, b = max((mixing(patches, seen, a, b), -a, -b) for a in ids for b in ids if a < b)
        labels = np.where(labels == -b, -a, labels)
        mixings.append(m)
    return np.unique(labels, return_inverse=True)[1], mixings


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print(
        "| drive | k-means at K (%) | K + 1, merged by patch mixing | K + 1, merged by patch centroids "
        "| K + 2, merged twice | K + 3, merged three times | up to K + 3, merges confirmed (extra kept) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    for drive in sys.argv[1:]:
        x, _, saw, has_class, y = load(drive)
        embedded = [e["clip_index"] for e in json.load(open(f"{drive}/assignments/se-r-embeddings.json")) if e.get("embedding")]
        patches = unit_patches(drive, [c for c, s in zip(embedded, saw) if s])
        scored = has_class & saw
        acc = lambda labels: 100 * table(labels[scored], y[scored], K)[1]
        over = {extra: nearest(x, best_centres(x, K + extra)) for extra in range(1, MAX_EXTRA + 1)}
        down = {extra: merged_down(labels, saw, patches) for extra, labels in over.items()}
        confirmed = [extra for extra, (_, mixings) in down.items() if min(mixings) >= MIN_MIXING]
        kept = max(confirmed, default=1)
        scores = [
            acc(nearest(x, best_centres(x))),
            acc(merged(over[1], over[1][saw], patches, mixing)),
            acc(merged(over[1], over[1][saw], patches, centroid_distance)),
            acc(down[2][0]),
            acc(down[3][0]),
            acc(down[kept][0]),
        ]
        rows.append(scores)
        name = drive.rstrip("/").split("/")[-1]
        cells = [f"{s:.1f}" for s in scores]
        cells[-1] += f" ({kept})"
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print_mean_row(rows)


if __name__ == "__main__":
    main()
