#!/usr/bin/env python3
"""Can the clips' own data tell a good clustering from a bad one? (issue 11)

k-means and self-tuning spectral clustering each fail on some drives and not on others
(docs/results/clustering-campuses.md). This clusters the SE-R embeddings that `terrasense
experiment clustering` wrote for each drive by k-means (best of 20 k-means++ restarts),
self-tuning spectral clustering at σ from the 7th and the 15th neighbour and their consensus
over σ at the 5th–30th (`clustering_variants.py`), and prints for each clustering its accuracy
against the true classes beside the internal criteria one could select by, none of which sees
the classes:

- stability: mean Hungarian agreement of the clustering of 8 random 80 % subsamples with the
  full clustering on the same clips (Ben-Hur, Elisseeff and Guyon 2002; Lange et al. 2004);
- silhouette (Euclidean);
- kNN consistency: the share of each clip's 10 nearest clips in its own cluster;
- classification log-likelihood per clip of one full-covariance Gaussian per cluster on the 10
  leading principal components (covariances shrunk 10 % towards their mean variance);
- Davies-Bouldin index, negated so that larger is better.

Then two other ways to cluster the same clips: evidence accumulation over k-means
over-clusterings (Fred and Jain 2005: 60 k-means runs at K drawn from 8–25, the share of runs
that put two clips together, clustered spectrally at K), and k-means on embeddings averaged
over ±w neighbouring clips in time (w = 1, 2, 4).

Usage: .venv/bin/python scripts/clustering_selection.py DRIVE_DIR ...
"""
import csv
import json
import sys
import warnings

import numpy as np
from scipy.cluster.vq import kmeans2

import clustering_variants as cv
from cluster_analysis import best_kmeans, table

warnings.filterwarnings("ignore")
K = 5


def accuracy(labels, truth):
    return table(labels, truth, K)[1]


def stability(cluster, x, full, subsamples=8, share=0.8):
    rng = np.random.default_rng(1)
    agreements = []
    for _ in range(subsamples):
        idx = np.sort(rng.choice(len(x), int(share * len(x)), replace=False))
        agreements.append(accuracy(cluster(x[idx]), full[idx]))
    return float(np.mean(agreements))


def silhouette(labels, d):
    clusters = np.unique(labels)
    values = []
    for i in range(len(labels)):
        own = labels == labels[i]
        if own.sum() < 2:
            values.append(0.0)
            continue
        a = d[i, own].sum() / (own.sum() - 1)
        b = min(d[i, labels == c].mean() for c in clusters if c != labels[i])
        values.append((b - a) / max(a, b))
    return float(np.mean(values))


def knn_consistency(labels, d, k=10):
    nearest = np.argsort(d, 1)[:, 1 : k + 1]
    return float((labels[nearest] == labels[:, None]).mean())


def classification_likelihood(x, labels, dims=10, shrink=0.1):
    centred = x - x.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    z = centred @ vt[:dims].T
    total = 0.0
    for c in np.unique(labels):
        zc = z[labels == c]
        m = len(zc)
        if m < 3:
            return -np.inf
        cov = np.cov(zc.T)
        cov = (1 - shrink) * cov + shrink * np.trace(cov) / dims * np.eye(dims)
        _, logdet = np.linalg.slogdet(cov)
        r = zc - zc.mean(0)
        maha = np.einsum("ij,jk,ik->", r, np.linalg.inv(cov), r)
        total += m * np.log(m / len(z)) - 0.5 * (m * logdet + maha + m * dims * np.log(2 * np.pi))
    return total / len(z)


def davies_bouldin(x, labels):
    clusters = np.unique(labels)
    centres = np.stack([x[labels == c].mean(0) for c in clusters])
    spread = np.array(
        [np.sqrt(((x[labels == c] - centres[i]) ** 2).sum(1)).mean() for i, c in enumerate(clusters)]
    )
    worst = [
        max((spread[i] + spread[j]) / np.linalg.norm(centres[i] - centres[j]) for j in range(len(clusters)) if j != i)
        for i in range(len(clusters))
    ]
    return -float(np.mean(worst))


def evidence_accumulation(x, k_min=8, k_max=25, runs=60):
    rng = np.random.default_rng(0)
    co = np.zeros((len(x), len(x)))
    for run in range(runs):
        _, labels = kmeans2(x, int(rng.integers(k_min, k_max + 1)), minit="++", seed=run)
        co += labels[:, None] == labels[None]
    return cv.cluster_affinity(co / runs, K)


def smoothed_in_time(drive, w):
    """k-means on each clip's embedding averaged with the clips up to w before and after it."""
    truth = {
        int(r["clip_index"]): int(r["class"])
        for r in csv.DictReader(open(f"{drive}/gt/clips.csv"))
        if r["class"] != ""
    }
    rows = json.load(open(f"{drive}/assignments/se-r-embeddings.json"))
    of = {r["clip_index"]: np.array(r["embedding"]) for r in rows if r.get("embedding")}
    keep = [c for c in sorted(truth) if c in of]
    x = np.stack([np.mean([of[j] for j in range(c - w, c + w + 1) if j in of], 0) for c in keep])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return accuracy(best_kmeans(x, K, 20), np.array([truth[c] for c in keep]))


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    methods = {
        "k-means": lambda x: best_kmeans(x, K, 20),
        "spectral σ at 7th": lambda x: cv.spectral_self_tuning(x, K, 7),
        "spectral σ at 15th": lambda x: cv.spectral_self_tuning(x, K, 15),
        "spectral consensus": lambda x: cv.spectral_consensus(x, K),
    }
    print("| drive | clustering | accuracy (%) | stability | silhouette | kNN consistency | classification log-likelihood | −Davies-Bouldin |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    others = []
    for drive in sys.argv[1:]:
        reps, _, truth = cv.load(drive)
        x = reps["SE-R embedding"]
        d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
        name = drive.rstrip("/").split("/")[-1]
        for method, cluster in methods.items():
            labels = cluster(x)
            print(
                f"| {name} | {method} | {accuracy(labels, truth) * 100:.1f} | {stability(cluster, x, labels):.3f} "
                f"| {silhouette(labels, d):.3f} | {knn_consistency(labels, d):.3f} "
                f"| {classification_likelihood(x, labels):.2f} | {davies_bouldin(x, labels):.3f} |",
                flush=True,
            )
        smoothed = " | ".join(f"{smoothed_in_time(drive, w) * 100:.1f}" for w in (1, 2, 4))
        others.append(f"| {name} | {accuracy(evidence_accumulation(x), truth) * 100:.1f} | {smoothed} |")
    print("\n| drive | evidence accumulation over k-means at K 8–25 (%) | k-means, embeddings averaged over ±1 clip | ±2 | ±4 |")
    print("| --- | --- | --- | --- | --- |")
    print("\n".join(others))


if __name__ == "__main__":
    main()
