#!/usr/bin/env python3
"""What the weak labels of one prepared drive hold, against its dense ground truth.

Reads a drive prepared by a `terrasense experiment` command (WORK_DIR/drives/NAME): the
per-frame BEV cell → clip maps of the preprocessing (artifacts/labels/*.u32, one little-endian
u32 per cell, clip index or none), the clips' true classes (gt/clips.csv) and the dense masks
(gt/masks/*.png). Each clip's TRUE class labels the cells its clip covers (the ladder's
"true clip classes" rung). Prints the clips per class, the share of weakly labelled and of
dense pixels per class, each class's label precision (labelled pixels whose dense truth
agrees) and coverage (the class's visible pixels that carry a label), and the confusion.

Needs numpy and pillow (`pip install pillow` in the venv).

Usage: .venv/bin/python scripts/weak_label_stats.py DRIVE_DIR
"""
import csv
import glob
import os
import sys

import numpy as np
from PIL import Image

CLASSES = ["asphalt", "grass", "cobblestone", "parking_lot", "gravel"]


def main(drive):
    clip_class = {
        int(r["clip_index"]): int(r["class"]) for r in csv.DictReader(open(f"{drive}/gt/clips.csv"))
    }
    k = len(CLASSES)
    print("clips per class", dict(zip(CLASSES, np.bincount(list(clip_class.values()), minlength=k).tolist())))
    last = max(clip_class)
    to_class = np.full(last + 1, 255, np.uint8)
    for clip, c in clip_class.items():
        to_class[clip] = c
    dense = np.zeros(k, np.int64)
    confusion = np.zeros((k, k), np.int64)  # rows: weak label, columns: dense truth
    frames = 0
    for path in sorted(glob.glob(f"{drive}/artifacts/labels/*.u32")):
        index = int(os.path.basename(path)[:-4])
        mask = f"{drive}/gt/masks/{index:06d}.png"
        if not os.path.exists(mask):
            continue
        frames += 1
        clips = np.fromfile(path, dtype="<u4")
        truth = np.array(Image.open(mask)).reshape(-1)
        weak = np.full(clips.shape, 255, np.uint8)
        known = clips <= last
        weak[known] = to_class[clips[known]]
        dense += np.bincount(truth[truth < k], minlength=k)[:k]
        both = (weak < k) & (truth < k)
        np.add.at(confusion, (weak[both], truth[both]), 1)
    weak_total = confusion.sum(axis=1)
    share = lambda v: {c: round(float(x) / max(float(v.sum()), 1.0), 3) for c, x in zip(CLASSES, v)}
    print("frames", frames)
    print("weak pixels per class (share)", share(weak_total))
    print("dense pixels per class (share)", share(dense))
    print("label precision", {c: round(float(confusion[i, i]) / max(int(weak_total[i]), 1), 3) for i, c in enumerate(CLASSES)})
    print("coverage", {c: round(float(confusion[:, i].sum()) / max(int(dense[i]), 1), 3) for i, c in enumerate(CLASSES)})
    print("confusion (rows: weak label, columns: dense truth)")
    print(confusion)


if __name__ == "__main__":
    main(sys.argv[1])
