#!/usr/bin/env python3
"""Is it the clustering or the embedding? Other unsupervised clusterings of the same clips.

Reads drives prepared by `terrasense experiment clustering` (target/.../drives/NAME, with the
SE-R embeddings it wrote) and clusters two representations of the same clips, the SE-R
embedding and hand-made audio statistics (per mel band: mean and std over time of the log
power, each dimension standardised), by:

- k-means (k-means++, best of 20 restarts by inertia): what the `cluster` job does;
- k-means on the 16 leading principal components, whitened (each scaled to unit variance);
- spectral clustering on the symmetric 10-nearest-neighbour graph (normalised Laplacian,
  k-means on the K leading eigenvectors, rows scaled to unit length);
- self-tuning spectral clustering (Zelnik-Manor and Perona, NIPS 2004): the same, on the dense
  affinity exp(-d²/(σᵢσⱼ)) of every pair, σᵢ the distance to the 7th nearest neighbour (no
  graph to fall apart into components when clips are few);
- the consensus of self-tuning spectral clusterings at σ from the 5th, 7th, 10th, 15th, 20th and
  30th neighbour: the share of scales that put two clips together is the affinity clustered
  the same way (`clustering::spectral`, the `cluster` job's `"method": "spectral"`);
- Ward's agglomerative clustering;
- speed-conditioned k-means: every cluster is a line in the representation, its centre moving
  linearly with the clip's speed (`speed_m_s` from odometry), fitted by alternating
  assignment and per-cluster least squares, best of 20 k-means++ starts by residual.

Prints one Markdown row per drive and representation: Hungarian accuracy (%) / NMI of each.
The true classes score the clusterings only; no method sees them.

Usage: .venv/bin/python scripts/clustering_variants.py DRIVE_DIR[=EMBEDDINGS_JSON] ...
(EMBEDDINGS_JSON: another run's se-r-embeddings.json of the same drive; default the drive's own)
"""
import json
import sys

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

import audio_ceiling as ac
from cluster_analysis import best_kmeans, table

K = 5


def nmi(labels, truth):
    joint = np.zeros((labels.max() + 1, truth.max() + 1))
    np.add.at(joint, (labels, truth), 1)
    joint /= joint.sum()
    pa, pb = joint.sum(1), joint.sum(0)
    nz = joint > 0
    mi = (joint[nz] * np.log(joint[nz] / np.outer(pa, pb)[nz])).sum()
    h = lambda p: -(p[p > 0] * np.log(p[p > 0])).sum()
    return 2 * mi / max(h(pa) + h(pb), 1e-12)


def load(drive, embeddings=None):
    """The SE-R embeddings, standardised audio statistics, speeds and true classes of the
    clips that have all of them."""
    sys.argv = ["", drive]
    drive, _, truth = ac.drive_and_truth("")
    manifest = json.load(open(f"{drive}/artifacts/manifest.json"))
    bands, frames = manifest["spectrogram_bands"], manifest["spectrogram_frames"]
    clips = {c["index"]: c for c in json.load(open(f"{drive}/artifacts/clips.json"))}
    spectra = np.fromfile(f"{drive}/artifacts/spectrograms.f32", dtype="<f4").reshape(-1, bands, frames)
    emb = json.load(open(embeddings or f"{drive}/assignments/se-r-embeddings.json"))
    emb_of = {e["clip_index"]: np.array(e["embedding"]) for e in emb if e.get("embedding")}
    keep = [c for c in sorted(truth) if c in emb_of and clips[c].get("spectrogram") is not None]
    mel = ac.mel_matrix(64, bands)
    logmel = np.stack([np.log(mel @ np.exp(spectra[clips[c]["spectrogram"]]) + 1e-10) for c in keep])
    stats = np.concatenate([logmel.mean(2), logmel.std(2)], axis=1)
    stats = (stats - stats.mean(0)) / (stats.std(0) + 1e-9)
    reps = {"SE-R embedding": np.stack([emb_of[c] for c in keep]), "audio statistics": stats}
    speed = np.array([clips[c].get("speed_m_s") or 0.0 for c in keep])
    return reps, speed, np.array([truth[c] for c in keep])


def pca_whitened(x, dims=16):
    x = x - x.mean(0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:dims].T / (s[:dims] / np.sqrt(len(x)))


def knn_affinity(x, neighbours=10):
    """Symmetric k-nearest-neighbour graph, Gaussian weights with local scales."""
    d = ((x[:, None] - x[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, 1)[:, :neighbours]
    sigma = np.sqrt(d[np.arange(len(x)), nearest[:, -1]])
    w = np.zeros_like(d)
    for i, row in enumerate(nearest):
        w[i, row] = np.exp(-d[i, row] / (sigma[i] * sigma[row]))
    return np.maximum(w, w.T)


def spectral(x, k, neighbours=10):
    w = knn_affinity(x, neighbours)
    deg = 1 / np.sqrt(w.sum(1) + 1e-12)
    _, vecs = np.linalg.eigh(deg[:, None] * w * deg[None])
    u = vecs[:, -k:]
    return best_kmeans(u / np.linalg.norm(u, axis=1, keepdims=True), k, restarts=20)


def cluster_affinity(w, k):
    deg = 1 / np.sqrt(w.sum(1) + 1e-12)
    _, vecs = np.linalg.eigh(deg[:, None] * w * deg[None])
    u = vecs[:, -k:]
    return best_kmeans(u / np.linalg.norm(u, axis=1, keepdims=True), k, restarts=20)


def spectral_self_tuning(x, k, scale_neighbour=7, d=None):
    d = ((x[:, None] - x[None]) ** 2).sum(-1) if d is None else d
    sigma = np.sqrt(np.sort(d, 1)[:, scale_neighbour])
    w = np.exp(-d / (sigma[:, None] * sigma[None] + 1e-12))
    np.fill_diagonal(w, 0)
    return cluster_affinity(w, k)


def spectral_consensus(x, k, scales=(5, 7, 10, 15, 20, 30)):
    d = ((x[:, None] - x[None]) ** 2).sum(-1)
    labellings = [spectral_self_tuning(x, k, s, d) for s in scales]
    return cluster_affinity(np.mean([l[:, None] == l[None] for l in labellings], 0), k)


def ward(x, k):
    return fcluster(linkage(x, method="ward"), k, criterion="maxclust") - 1


def speed_kmeans(x, speed, k, restarts=20, iterations=50):
    v = speed - speed.mean()
    rng = np.random.default_rng(0)
    best = None
    for r in range(restarts):
        labels = best_kmeans(x, k, restarts=1) if r == 0 else None
        if labels is None:
            from scipy.cluster.vq import kmeans2
            _, labels = kmeans2(x, k, minit="++", seed=int(rng.integers(1 << 30)))
        for _ in range(iterations):
            a = np.zeros((k, x.shape[1]))
            b = np.zeros((k, x.shape[1]))
            for c in range(k):
                m = labels == c
                if m.sum() < 3:
                    a[c] = x[rng.integers(len(x))]
                    continue
                dv = v[m] - v[m].mean()
                b[c] = (dv[:, None] * (x[m] - x[m].mean(0))).sum(0) / max((dv**2).sum(), 1e-9)
                a[c] = x[m].mean(0) - b[c] * v[m].mean()
            residual = ((x[:, None] - a[None] - b[None] * v[:, None, None]) ** 2).sum(-1)
            new = residual.argmin(1)
            if (new == labels).all():
                break
            labels = new
        cost = residual[np.arange(len(x)), labels].sum()
        if best is None or cost < best[0]:
            best = (cost, labels)
    return best[1]


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    args = sys.argv[1:]
    methods = {
        "k-means": lambda x, s: best_kmeans(x, K, restarts=20),
        "k-means, 16 whitened PCs": lambda x, s: best_kmeans(pca_whitened(x), K, restarts=20),
        "spectral, 10-NN graph": lambda x, s: spectral(x, K),
        "self-tuning spectral, σ at 7th": lambda x, s: spectral_self_tuning(x, K),
        "self-tuning spectral, σ at 15th": lambda x, s: spectral_self_tuning(x, K, 15),
        "consensus of self-tuning spectral, σ at 5th–30th": lambda x, s: spectral_consensus(x, K),
        "Ward": lambda x, s: ward(x, K),
        "speed-conditioned k-means": lambda x, s: speed_kmeans(x, s, K),
    }
    print("| drive | representation | " + " | ".join(methods) + " |")
    print("| --- | --- |" + " --- |" * len(methods))
    for arg in args:
        drive, _, embeddings = arg.partition("=")
        reps, speed, truth = load(drive, embeddings or None)
        for name, x in reps.items():
            cells = []
            for method in methods.values():
                labels = method(x, speed)
                cells.append(f"{100 * table(labels, truth, K)[1]:.1f} / {nmi(labels, truth):.2f}")
            print(f"| {drive.rstrip('/').split('/')[-1]} | {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
