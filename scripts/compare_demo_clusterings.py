#!/usr/bin/env python3
"""Two demo runs' clusterings side by side: the same partition? the same labelling clips?

Reads the clustering each `scripts/demo.sh` run stored (DEMO_OUT/data/terrasense.db, its
cluster_assignments with each clip's confidence) and the day drive's true classes
(DEMO_OUT/sim-day/gt/clips.csv), and prints how the clusters of run A map onto those of run B,
how many clips label the path in each (each cluster's 80 % most confident, as
`train_segmentation` picks them) and in both, and the share of those that are right (clusters
matched to classes by the Hungarian algorithm on every clip).

Usage: .venv/bin/python scripts/compare_demo_clusterings.py DEMO_OUT_A DEMO_OUT_B
"""
import csv
import sqlite3
import sys
from collections import Counter

import numpy as np
from scipy.optimize import linear_sum_assignment

from cluster_analysis import table

SHARE = 0.8


def assignments(out):
    db = sqlite3.connect(f"{out}/data/terrasense.db")
    (clustering,) = db.execute("SELECT id FROM clusterings ORDER BY rowid DESC LIMIT 1").fetchone()
    rows = db.execute(
        "SELECT clip_index, cluster, confidence FROM cluster_assignments WHERE clustering_id = ? ORDER BY clip_index",
        (clustering,),
    ).fetchall()
    return [r[0] for r in rows], np.array([r[1] for r in rows]), np.array([r[2] for r in rows])


def labelling(clusters, confidence):
    keep = np.zeros(len(clusters), bool)
    for c in set(clusters):
        members = np.where(clusters == c)[0]
        ranked = np.sort(confidence[members])[::-1]
        keep[members[confidence[members] >= ranked[int(np.ceil(SHARE * len(members))) - 1]]] = True
    return keep


def right(clusters, truth):
    """Whether each clip's cluster is its class under the Hungarian matching."""
    known = truth >= 0
    counts, _ = table(clusters[known], truth[known], max(clusters.max(), truth.max()) + 1)
    r, c = linear_sum_assignment(-counts)
    match = dict(zip(r, c))
    return np.array([match.get(a) == b for a, b in zip(clusters, truth)]) & known


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a_out, b_out = sys.argv[1:]
    clips, a, a_conf = assignments(a_out)
    clips_b, b, b_conf = assignments(b_out)
    if clips != clips_b:
        sys.exit("the two runs clustered different clips")
    classes = {int(r["clip_index"]): int(r["class"]) for r in csv.DictReader(open(f"{a_out}/sim-day/gt/clips.csv")) if r["class"] != ""}
    truth = np.array([classes.get(c, -1) for c in clips])
    print("cluster in A -> cluster in B: clips")
    for (x, y), n in sorted(Counter(zip(a.tolist(), b.tolist())).items()):
        print(f"  {x} -> {y}: {n}")
    ka, kb = labelling(a, a_conf), labelling(b, b_conf)
    ra, rb = right(a, truth), right(b, truth)
    print(f"labelling clips: A {ka.sum()}, B {kb.sum()}, both {(ka & kb).sum()}")
    print(f"right among them: A {100 * ra[ka].mean():.1f} %, B {100 * rb[kb].mean():.1f} %")


if __name__ == "__main__":
    main()
