#!/usr/bin/env python3
"""How right the clip labels are when only the most confident clips of each cluster label.

Reads the SE-R embeddings that `terrasense experiment clustering` wrote for a drive
(target/experiments/drives/NAME/assignments/se-r-embeddings.json, with each clip's true class),
clusters them by k-means (best of 20 k-means++ restarts by inertia, scipy; the service uses
its own k-means with 100 restarts), and prints the share of correct labels (clusters matched to
classes by the Hungarian algorithm on all clips) among the clips that label: each cluster's
`share` most confident by the k-means margin (d2 - d1) / (d2 + d1), as `train_segmentation`
keeps them (`label_share`, src/clustering/terrains.rs).

Usage: .venv/bin/python scripts/confident_labels.py DRIVE_DIR [K]
"""
import json
import sys

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.optimize import linear_sum_assignment

SHARES = [1.0, 0.9, 0.8, 0.7]


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    drive = sys.argv[1]
    k = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    rows = [r for r in json.load(open(f"{drive}/assignments/se-r-embeddings.json")) if r["class"] is not None]
    x = np.array([r["embedding"] for r in rows], dtype=np.float64)
    y = np.array([r["class"] for r in rows])
    best = None
    for seed in range(20):
        centres, labels = kmeans2(x, k, minit="++", seed=seed)
        inertia = ((x - centres[labels]) ** 2).sum()
        if best is None or inertia < best[0]:
            best = (inertia, centres, labels)
    _, centres, labels = best
    dist = np.sqrt(((x[:, None, :] - centres[None]) ** 2).sum(2))
    nearest_two = np.sort(dist, axis=1)[:, :2]
    margin = (nearest_two[:, 1] - nearest_two[:, 0]) / (nearest_two[:, 1] + nearest_two[:, 0])
    counts = np.zeros((k, k), dtype=int)
    for a, b in zip(labels, y):
        counts[a, b] += 1
    clusters, classes = linear_sum_assignment(-counts)
    to_class = dict(zip(clusters, classes))
    correct = np.array([to_class[a] == b for a, b in zip(labels, y)])
    cells = []
    for share in SHARES:
        keep = np.zeros(len(y), dtype=bool)
        for c in range(k):
            members = np.flatnonzero(labels == c)
            if len(members) == 0:
                continue
            n = min(len(members), max(1, int(np.ceil(share * len(members)))))
            threshold = np.sort(margin[members])[::-1][n - 1]
            keep[members[margin[members] >= threshold]] = True
        cells.append(f"{100 * correct[keep].mean():.1f} ({keep.sum()})")
    print(f"| {drive.rstrip('/').split('/')[-1]} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--header":
        print("| drive | " + " | ".join(f"share {s}: correct labels % (clips)" for s in SHARES) + " |")
        print("| --- |" + " --- |" * len(SHARES))
    else:
        main()
