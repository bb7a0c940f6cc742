#!/usr/bin/env python3
"""How much terrain the audio holds, against what the unsupervised clustering finds.

Reads a drive prepared by `terrasense experiment clustering` (target/experiments/drives/NAME):
the clips' log-power spectrograms (artifacts/), their speeds, the patch features (features/),
the SE-R embeddings it wrote (assignments/se-r-embeddings.json) and the true classes
(gt/clips.csv). For each representation it prints

- a supervised ceiling: the 5-fold cross-validated accuracy of a linear discriminant (shared
  covariance, shrunk) trained on the TRUE classes; the information the representation holds,
  not something the method may use;
- the unsupervised figure: Hungarian accuracy of k-means (best of 20 restarts by inertia).

Representations: hand-made audio statistics (per mel band: mean and std over time of the log
power), the same with the clip's speed, the SE-R embedding, the patch features, and the SE-R
embedding joined with the patch features (each block scaled to unit mean norm).

Usage: .venv/bin/python scripts/audio_ceiling.py DRIVE_DIR [K]
"""
import json
import sys

import numpy as np

from cluster_analysis import best_kmeans, drive_and_truth, table


def hungarian(labels, truth, k):
    return table(labels, truth, k)[1]


def lda_cv(x, y, k, folds=5, shrink=0.1):
    """Cross-validated accuracy of a linear discriminant with a shrunk shared covariance."""
    rng = np.random.default_rng(0)
    order = rng.permutation(len(y))
    correct = 0
    for f in range(folds):
        test = order[f::folds]
        train = np.setdiff1d(order, test)
        mu = x[train].mean(0)
        sd = x[train].std(0) + 1e-9
        xt, xs = (x[train] - mu) / sd, (x[test] - mu) / sd
        means = np.stack([xt[y[train] == c].mean(0) if (y[train] == c).any() else np.zeros(x.shape[1]) for c in range(k)])
        resid = xt - means[y[train]]
        cov = resid.T @ resid / len(train)
        cov = (1 - shrink) * cov + shrink * np.eye(x.shape[1]) * np.trace(cov) / x.shape[1]
        inv = np.linalg.pinv(cov)
        w = means @ inv
        b = -0.5 * np.einsum("ij,ij->i", w, means)
        pred = np.argmax(xs @ w.T + b, axis=1)
        correct += (pred == y[test]).sum()
    return correct / len(y)


def mel_matrix(bands, bins, fs=44100.0):
    def hz_to_mel(hz):
        return 2595.0 * np.log10(1.0 + hz / 700.0)

    edges_mel = np.linspace(0, hz_to_mel(fs / 2), bands + 2)
    edges = 700.0 * (10 ** (edges_mel / 2595.0) - 1.0)
    freqs = np.linspace(0, fs / 2, bins)
    m = np.zeros((bands, bins))
    for i in range(bands):
        lo, mid, hi = edges[i], edges[i + 1], edges[i + 2]
        up = (freqs - lo) / max(mid - lo, 1e-9)
        down = (hi - freqs) / max(hi - mid, 1e-9)
        m[i] = np.clip(np.minimum(up, down), 0, None)
        m[i] /= max(m[i].sum(), 1e-12)
    return m


def unit_block(x):
    x = x - x.mean(0)
    return x / np.linalg.norm(x, axis=1).mean()


def main():
    drive, k, truth = drive_and_truth(__doc__)
    manifest = json.load(open(f"{drive}/artifacts/manifest.json"))
    bands, frames = manifest["spectrogram_bands"], manifest["spectrogram_frames"]
    clips = {c["index"]: c for c in json.load(open(f"{drive}/artifacts/clips.json"))}
    spectra = np.fromfile(f"{drive}/artifacts/spectrograms.f32", dtype="<f4").reshape(-1, bands, frames)
    feature_clips = json.load(open(f"{drive}/features/clips.json"))["clips"]
    visual = np.fromfile(f"{drive}/features/features.f32", dtype="<f4").reshape(len(feature_clips), -1)
    visual_of = dict(zip(feature_clips, visual))
    try:
        emb = json.load(open(f"{drive}/assignments/se-r-embeddings.json"))
        emb_of = {e["clip_index"]: np.array(e["embedding"]) for e in emb if e.get("embedding")}
    except FileNotFoundError:
        print("no SE-R embeddings yet: audio statistics and patch features only")
        emb_of = None
    keep = [
        c
        for c in sorted(truth)
        if (emb_of is None or c in emb_of) and c in visual_of and clips[c].get("spectrogram") is not None
    ]
    y = np.array([truth[c] for c in keep])
    mel = mel_matrix(64, bands)
    logmel = np.stack([np.log(mel @ np.exp(spectra[clips[c]["spectrogram"]]) + 1e-10) for c in keep])
    stats = np.concatenate([logmel.mean(2), logmel.std(2)], axis=1)
    speed = np.array([[clips[c].get("speed_m_s") or 0.0] for c in keep])
    vis = np.stack([visual_of[c] for c in keep]).astype(np.float64)
    vis = vis / np.linalg.norm(vis, axis=1, keepdims=True)
    reps = {
        "audio statistics": stats,
        "audio statistics + speed": np.concatenate([stats, speed], axis=1),
        "patch features (unit)": vis,
        "audio statistics + patch features": np.concatenate([unit_block(stats / stats.std(0)), unit_block(vis)], axis=1),
    }
    if emb_of is not None:
        se_r = np.stack([emb_of[c] for c in keep])
        reps["SE-R embedding"] = se_r
        reps["SE-R embedding + speed"] = np.concatenate([se_r, speed], axis=1)
        reps["SE-R + patch features"] = np.concatenate([unit_block(se_r), unit_block(vis)], axis=1)
    print(f"{drive}: {len(keep)} clips")
    print("| representation | linear probe on true classes, 5-fold CV (%) | k-means accuracy (%) |")
    print("| --- | --- | --- |")
    for name, x in reps.items():
        probe = lda_cv(x, y, k)
        z = (x - x.mean(0)) / (x.std(0) + 1e-9) if "statistics" in name else x
        km = hungarian(best_kmeans(z, k, restarts=20), y, k)
        print(f"| {name} | {100 * probe:.1f} | {100 * km:.1f} |")


if __name__ == "__main__":
    main()
