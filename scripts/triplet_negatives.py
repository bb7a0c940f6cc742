#!/usr/bin/env python3
"""How good the visual triplets of a drive can be, for ways of drawing the negative.

Reads a drive prepared by `terrasense experiment clustering` (its patch features and true
classes). The positive is always the anchor's nearest visual neighbour (L2-normalised patch
features, as the pipeline forms them); the negative is drawn

- from another cluster of a visual k-means with Kv clusters (Kv = K is the pipeline's
  `nearest_different_cluster`; larger Kv over-clusters),
- among the clips beyond a quantile of visual distance from the anchor,
- at random among all other clips (`nearest_random`).

For 20,000 random anchors it prints the share of correct triplets (positive of the anchor's
true class, negative of another), the share of negatives of the anchor's own class, and the
least-contrasted pair of classes: for anchors of class i, the share of negatives of class j
over j's share of the other clips (1 = as often as chance, 0 = never). A pair never
contrasted is a pair the triplet loss never teaches apart.

Usage: .venv/bin/python scripts/triplet_negatives.py DRIVE_DIR [K]
"""
import numpy as np

from cluster_analysis import best_kmeans, drive_and_truth, patch_features, table


def main():
    drive, k, truth = drive_and_truth(__doc__)
    x, y = patch_features(drive, truth)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    n = len(y)
    d = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.argmin(1)
    rng = np.random.default_rng(0)
    anchors = rng.integers(0, n, 20000)
    accuracy = table(best_kmeans(x, k), y, k)[1]
    print(f"{drive}: {n} clips, classes {np.bincount(y, minlength=k).tolist()}")
    print(f"nearest-neighbour positives of the anchor's class: {100 * np.mean(y[nearest] == y):.1f} %;"
          f" visual k-means (K = {k}) accuracy {100 * accuracy:.1f} %")
    print("| negative | correct triplets (%) | negatives of the anchor's class (%) | least-contrasted pair (i, j): ratio |")
    print("| --- | --- | --- | --- |")

    def row(name, draw):
        negatives = np.array([draw(a) for a in anchors])
        correct = (y[nearest[anchors]] == y[anchors]) & (y[negatives] != y[anchors])
        ratio = np.full((k, k), np.inf)
        counts = np.bincount(y, minlength=k).astype(float)
        for i in range(k):
            mine = y[anchors] == i
            if not mine.any():
                continue
            share = np.bincount(y[negatives[mine]], minlength=k) / mine.sum()
            expected = counts.copy()
            expected[i] = 0
            expected /= expected.sum()
            for j in range(k):
                if j != i:
                    ratio[i, j] = share[j] / expected[j]
        i, j = np.unravel_index(ratio.argmin(), ratio.shape)
        print(f"| {name} | {100 * correct.mean():.1f} | {100 * np.mean(y[negatives] == y[anchors]):.1f} |"
              f" ({i}, {j}): {ratio[i, j]:.2f} |")

    for kv in [k, 2 * k, 4 * k]:
        labels = best_kmeans(x, kv)
        others = [np.flatnonzero(labels != labels[a]) for a in range(n)]
        row(f"another visual cluster, Kv = {kv}", lambda a: rng.choice(others[a]))
    order = np.argsort(d, 1)
    rank = np.argsort(order, 1)
    labels = best_kmeans(x, k)
    for q in [0.25, 0.5]:
        both = [np.flatnonzero((labels != labels[a]) & (rank[a] >= int(q * (n - 1)))) for a in range(n)]
        both = [b if len(b) else np.flatnonzero(labels != labels[a]) for a, b in enumerate(both)]
        row(f"another visual cluster (Kv = {k}) and beyond the {q:g} quantile", lambda a: rng.choice(both[a]))
    for q in [0.5, 0.9]:
        far = [order[a][int(q * (n - 1)) : n - 1] for a in range(n)]
        row(f"beyond the {q:g} quantile of distance", lambda a: rng.choice(far[a]))
    row("any other clip (nearest_random)", lambda a: rng.choice(np.delete(np.arange(n), a)))


if __name__ == "__main__":
    main()
