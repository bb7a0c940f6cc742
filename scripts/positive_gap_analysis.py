#!/usr/bin/env python3
"""How far in time and in speed a clip's nearest visual neighbour (the triplet positive) lies.

Reads drives prepared by `terrasense experiment clustering` (target/experiments/drives/NAME):
the patch features, the clips' speeds (artifacts/clips.json) and the true classes (gt/clips.csv).
For each minimum gap it prints the share of positives of the anchor's class, the median time
between anchor and positive and their mean speed difference, beside the mean speed difference
of random pairs (docs/embedding.md, "Positives apart in time").

Usage: .venv/bin/python scripts/positive_gap_analysis.py DRIVE_DIR [DRIVE_DIR ...]
"""
import csv
import json
import sys

import numpy as np


def load(drive):
    features = json.load(open(f"{drive}/features/clips.json"))
    clips = features["clips"]
    rows = np.fromfile(f"{drive}/features/features.f32", dtype="<f4").reshape(len(clips), -1)
    meta = {c["index"]: c for c in json.load(open(f"{drive}/artifacts/clips.json"))}
    truth = {
        int(r["clip_index"]): int(r["class"])
        for r in csv.DictReader(open(f"{drive}/gt/clips.csv"))
        if r["class"] != ""
    }
    keep = [i for i, c in enumerate(clips) if c in truth and meta[c].get("speed_m_s") is not None]
    if not keep:
        sys.exit(f"{drive}: no clip has a class and a speed (prepared before speeds were recorded?)")
    clips = [clips[i] for i in keep]
    t = np.array([0.5 * (meta[c]["t_start"] + meta[c]["t_end"]) for c in clips])
    v = np.array([meta[c]["speed_m_s"] for c in clips])
    y = np.array([truth[c] for c in clips])
    return rows[keep], t, v, y


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for drive in sys.argv[1:]:
        x, t, v, y = load(drive)
        sq = (x * x).sum(1)
        dist = sq[:, None] + sq[None, :] - 2.0 * x @ x.T
        np.fill_diagonal(dist, np.inf)
        print(f"{drive}: {len(y)} clips, random pairs differ by {np.abs(v[:, None] - v[None, :]).mean():.3f} m/s")
        for gap_s in [0.0, 2.5, 5.0, 10.0]:
            d = np.where(np.abs(t[:, None] - t[None, :]) < gap_s, np.inf, dist)
            np.fill_diagonal(d, np.inf)
            nearest = d.argmin(1)
            print(
                f"  gap {gap_s:4.1f} s: positive of the anchor's class {100 * (y[nearest] == y).mean():.1f} %, "
                f"median {np.median(np.abs(t[nearest] - t)):.1f} s away, "
                f"speed differs by {np.abs(v[nearest] - v).mean():.3f} m/s"
            )


if __name__ == "__main__":
    main()
