#!/usr/bin/env python3
"""Can K be read from the SE-R embeddings alone? (issue 17, "automatic K")

For each drive folder that `terrasense experiment clustering` wrote, clusters the SE-R
embeddings by k-means (best of 10 k-means++ restarts) at K = 2..10 and prints, beside the
drive's true number of terrains, the K each criterion picks and its curve:

- silhouette (Euclidean, mean over clips): the K of the largest;
- eigengap of the self-tuning affinity (Zelnik-Manor and Perona 2004, σ_i from the 7th
  neighbour, dense): K at the largest gap λ_K − λ_(K+1) of the normalised affinity;
- the same on a 10-nearest-neighbour graph;
- prediction strength (Tibshirani and Walther 2005): clusters of one half predicted by the
  centroids of the other, 5 random halvings; the largest K whose strength is ≥ 0.8.

None of them sees the classes. The two that the service and `experiment clustering` use
are in Rust (`clustering::k_choice`: silhouette and prediction strength); the eigengaps are
here because they were tried and fail (docs/results/automatic-k.md). Usage: .venv/bin/python scripts/automatic_k.py DRIVE_DIR ...
"""
import sys
import warnings

import numpy as np

import clustering_variants as cv
from cluster_analysis import best_kmeans
from clustering_selection import silhouette

warnings.filterwarnings("ignore")
KS = range(2, 11)


def normalised_eigenvalues(w):
    deg = 1 / np.sqrt(w.sum(1) + 1e-12)
    return np.sort(np.linalg.eigvalsh(deg[:, None] * w * deg[None]))[::-1]


def dense_affinity(x, scale=7):
    d = ((x[:, None] - x[None]) ** 2).sum(-1)
    sigma = np.sqrt(np.sort(d, 1)[:, scale])
    w = np.exp(-d / (sigma[:, None] * sigma[None] + 1e-12))
    np.fill_diagonal(w, 0)
    return w


def eigengap_k(w):
    lam = normalised_eigenvalues(w)
    gaps = {k: lam[k - 1] - lam[k] for k in KS}
    return max(gaps, key=gaps.get)


def prediction_strength(x, k, rng, halvings=5):
    strengths = []
    for _ in range(halvings):
        idx = rng.permutation(len(x))
        train, test = x[idx[: len(x) // 2]], x[idx[len(x) // 2:]]
        test_labels = best_kmeans(test, k)
        train_labels = best_kmeans(train, k)
        centres = np.stack([train[train_labels == c].mean(0) for c in range(k) if (train_labels == c).any()])
        predicted = np.argmin(((test[:, None] - centres[None]) ** 2).sum(-1), 1)
        worst = 1.0
        for c in range(k):
            members = np.where(test_labels == c)[0]
            if len(members) < 2:
                continue
            together = (predicted[members][:, None] == predicted[members][None]).sum() - len(members)
            worst = min(worst, together / (len(members) * (len(members) - 1)))
        strengths.append(worst)
    return float(np.mean(strengths))


def main(drives):
    print("| drive | clips | true K | silhouette | eigengap (dense) | eigengap (10-NN) | prediction strength ≥ 0.8 | silhouette at K = 2..10 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for drive in drives:
        reps, _, truth = cv.load(drive)
        x = reps["SE-R embedding"]
        d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
        sil = {k: silhouette(best_kmeans(x, k), d) for k in KS}
        rng = np.random.default_rng(0)
        strength = {k: prediction_strength(x, k, rng) for k in KS}
        picks = [
            max(sil, key=sil.get),
            eigengap_k(dense_affinity(x)),
            eigengap_k(cv.knn_affinity(x)),
            max([k for k in KS if strength[k] >= 0.8], default=1),
        ]
        true_k = len(np.unique(truth))
        cells = " | ".join(f"**{p}**" if p == true_k else str(p) for p in picks)
        name = drive.rstrip("/").split("/")[-1]
        print(f"| {name} | {len(x)} | {true_k} | {cells} | {' '.join(f'{sil[k]:.2f}' for k in KS)} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
