#!/usr/bin/env python3
"""Where a drive's clusters go wrong: the visual k-means and the SE-R clusters against the truth.

Reads a drive prepared by `terrasense experiment clustering` (target/experiments/drives/NAME):
the patch features, the SE-R assignments and embeddings it wrote (assignments/se-r*.json), the
clips' speeds (artifacts/clips.json) and the true classes (gt/clips.csv). Prints

- the visual k-means (k-means++, best of 10 restarts by inertia, scipy) on raw and on
  L2-normalised patch features, as counts of clips per visual cluster and true class, with its
  Hungarian accuracy;
- the SE-R clusters per true class with the mean speed of each (class, cluster) cell.

Usage: .venv/bin/python scripts/cluster_analysis.py DRIVE_DIR [K]
"""
import csv
import json
import sys

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.optimize import linear_sum_assignment


def best_kmeans(x, k, restarts=10):
    best = None
    for seed in range(restarts):
        centres, labels = kmeans2(x, k, minit="++", seed=seed)
        inertia = ((x - centres[labels]) ** 2).sum()
        if best is None or inertia < best[0]:
            best = (inertia, labels)
    return best[1]


def table(labels, truth, k):
    counts = np.zeros((k, k), dtype=int)
    for a, b in zip(labels, truth):
        counts[a, b] += 1
    rows, cols = linear_sum_assignment(-counts)
    return counts, counts[rows, cols].sum() / counts.sum()


def drive_and_truth(usage):
    """DRIVE_DIR [K] from the command line, and the drive's true class of each clip."""
    if len(sys.argv) < 2:
        sys.exit(usage)
    drive = sys.argv[1]
    k = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    truth = {
        int(r["clip_index"]): int(r["class"])
        for r in csv.DictReader(open(f"{drive}/gt/clips.csv"))
        if r["class"] != ""
    }
    return drive, k, truth


def patch_features(drive, truth):
    """The patch features (float64 rows) and true classes of the clips the truth classes."""
    clips = json.load(open(f"{drive}/features/clips.json"))["clips"]
    x = np.fromfile(f"{drive}/features/features.f32", dtype="<f4").reshape(len(clips), -1)
    keep = [i for i, c in enumerate(clips) if c in truth]
    return x[keep].astype(np.float64), np.array([truth[clips[i]] for i in keep])


def main():
    drive, k, truth = drive_and_truth(__doc__)
    x, y = patch_features(drive, truth)
    for name, rows in [("raw", x), ("L2-normalised", x / np.linalg.norm(x, axis=1, keepdims=True))]:
        counts, accuracy = table(best_kmeans(rows, k), y, k)
        print(f"visual k-means on {name} patch features: accuracy {100 * accuracy:.1f} %")
        print("  rows: visual clusters, columns: true classes")
        for row in counts:
            print("  " + " ".join(f"{v:5d}" for v in row))
    speed = {c["index"]: c.get("speed_m_s") for c in json.load(open(f"{drive}/artifacts/clips.json"))}
    assigned = {
        a["clip_index"]: a["cluster"]
        for a in json.load(open(f"{drive}/assignments/se-r.json"))["assignments"]
        if a["cluster"] is not None
    }
    print("SE-R clusters: clips (mean speed, m/s) per true class and cluster")
    for cls in range(k):
        cells = []
        for cluster in range(k):
            members = [c for c, t in truth.items() if t == cls and assigned.get(c) == cluster]
            speeds = [speed[c] for c in members if speed.get(c) is not None]
            if members:
                mean = f"{np.mean(speeds):.2f}" if speeds else "?"
                cells.append(f"cluster {cluster}: {len(members)} ({mean})")
        print(f"  class {cls}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
