"""The segmentation network of `src/segmentation/model.rs` in plain PyTorch eager, written from
the architecture, for a side-by-side speed check (docs/benchmarks.md, "Segmentation").

It loads the weights the Rust bench saved (`cargo bench --profile dev --bench segmentation --
--out DIR`), runs the bench's input frame, checks the classes and confidences agree with the
Rust prediction, then times one 200x200 frame at a time (normalise, network, softmax, max),
median of --runs after a warm-up, on --threads threads:
    .venv/bin/python scripts/segmentation_reference.py --dir target/seg-bench --threads 1
With --train it times training instead, as the Rust bench's `--train-frozen 3` does: batches of
8 random 200x200 frames, the stem and the first 3 blocks frozen, batch statistics in every
batch norm (tch's train mode), weighted cross-entropy, Adam at 1e-3; seconds per frame, median of
--runs steps after a warm-up. --channels-last lays the input and kernels out NHWC (what the Rust
side does since the twentieth session) instead of PyTorch's default NCHW. The training line
also gives the share of a step spent in the frozen layers' forward pass (the stem and 3 blocks,
timed alone on the same batches): the most that caching their features across epochs could save.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(__file__))
from efficientnet_reference import MEAN, STD, STAGES, Block, ConvBn  # noqa: E402

TAPS = (2, 4, 10)
DECODER_BN_EPS = 1e-5  # tch's BatchNorm default


class Encoder(torch.nn.Module):
    def __init__(self, sd):
        super().__init__()
        self.stem = ConvBn(sd, "_conv_stem", "_bn0", stride=2)
        blocks, i = [], 0
        for _k, stride, expand, _out, repeats in STAGES:
            for r in range(repeats):
                blocks.append(Block(sd, i, stride if r == 0 else 1, expand != 1))
                i += 1
        self.blocks = torch.nn.ModuleList(blocks)
        self.head = ConvBn(sd, "_conv_head", "_bn1")

    def forward(self, x):
        maps = []
        x = self.stem(x)
        for i, b in enumerate(self.blocks):
            x = b(x)
            if i in TAPS:
                maps.append(x)
        maps.append(self.head(x))
        return maps


def bn(x, sd, p):
    return F.batch_norm(
        x, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"], sd[p + ".bias"],
        False, 0.0, DECODER_BN_EPS,
    )


def project(x, sd, p):
    return F.relu(bn(F.conv2d(x, sd[p + ".conv.weight"]), sd, p + ".bn"))


def separable(x, sd, p):
    c = x.shape[1]
    y = F.relu(bn(F.conv2d(x, sd[p + ".depthwise.weight"], padding=1, groups=c), sd, p + ".bn_dw"))
    return project(y, sd, p + ".pointwise")


def up(x, like):
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class SegNet(torch.nn.Module):
    def __init__(self, sd):
        super().__init__()
        enc = {k[len("encoder."):]: v for k, v in sd.items() if k.startswith("encoder.")}
        self.encoder = Encoder(enc)
        self.sd = {k[len("decoder."):]: v for k, v in sd.items() if k.startswith("decoder.")}

    def forward(self, x):
        f4, f8, f16, f32 = self.encoder(x)
        d = self.sd
        x16 = project(f16, d, "head16") + up(project(f32, d, "head32"), f16)
        x8 = separable(torch.cat([up(x16, f8), project(f8, d, "skip8")], 1), d, "fuse8")
        x4 = separable(torch.cat([up(x8, f4), project(f4, d, "skip4")], 1), d, "fuse4")
        x4 = separable(x4, d, "refine4")
        logits = F.conv2d(x4, d["classifier.weight"], d["classifier.bias"])
        return up(logits, x)


def predict(model, rgb_u8):
    x = torch.from_numpy(rgb_u8).permute(2, 0, 1).float() / 255.0
    x = (x - torch.tensor(MEAN).view(3, 1, 1)) / torch.tensor(STD).view(3, 1, 1)
    probs = model(x.unsqueeze(0)).softmax(1)
    conf, classes = probs.max(1)
    return classes[0].to(torch.uint8), conf[0]


FROZEN = ("encoder._conv_stem.", "encoder._bn0.") + tuple(f"encoder._blocks.{b}." for b in range(3))


def bench_training(sd, args):
    """Seconds per frame of training steps (see the module's docstring)."""
    params = []
    for name, value in sd.items():
        if args.channels_last and value.dim() == 4:
            value = value.contiguous(memory_format=torch.channels_last)
        trainable = value.is_floating_point() and not name.endswith(("running_mean", "running_var"))
        if trainable and not name.startswith(FROZEN):
            value.requires_grad_(True)
            params.append(value)
        sd[name] = value
    # The reference modules are written for inference (running statistics); training, as tch's
    # train mode, normalises with each batch's statistics.
    inference_batch_norm = F.batch_norm

    def batch_statistics(x, mean, var, weight, bias, _training, _momentum, eps):
        return inference_batch_norm(x, mean.clone(), var.clone(), weight, bias, True, 0.1, eps)

    F.batch_norm = batch_statistics
    model = SegNet(sd)
    optimiser = torch.optim.Adam(params, lr=1e-3)
    classes = sd["decoder.classifier.bias"].shape[0]
    weights = torch.ones(classes)
    x = torch.randn(8, 3, 200, 200)
    if args.channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    y = torch.randint(0, classes, (8, 200, 200))
    def frozen_forward():
        with torch.no_grad():
            z = model.encoder.stem(x)
            for block in model.encoder.blocks[:3]:
                z = block(z)
        return z

    times, frozen = [], []
    for step in range(args.runs + 2):
        start = time.perf_counter()
        loss = F.cross_entropy(model(x), y, weight=weights)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        middle = time.perf_counter()
        frozen_forward()
        if step >= 2:
            times.append((middle - start) / len(x))
            frozen.append((time.perf_counter() - middle) / len(x))
    layout = "channels-last" if args.channels_last else "NCHW"
    step_s, frozen_s = float(np.median(times)), float(np.median(frozen))
    print(
        f"torch segmentation training 200x200, 3 frozen blocks, {layout}, {args.threads} thread(s): "
        f"median {step_s:.3f} s per frame over {args.runs} batches of 8; the frozen layers' "
        f"forward {frozen_s:.4f} s per frame ({frozen_s / step_s:.1%} of a step)"
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default="target/seg-bench")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--channels-last", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.train:
        return bench_training(load_file(os.path.join(args.dir, "weights.safetensors")), args)
    model = SegNet(load_file(os.path.join(args.dir, "weights.safetensors"))).eval()
    rgb = np.asarray(Image.open(os.path.join(args.dir, "input.png")).convert("RGB")).copy()
    side = rgb.shape[0]
    with torch.no_grad():
        classes, conf = predict(model, rgb)
        want_classes = np.fromfile(os.path.join(args.dir, "classes.u8"), dtype=np.uint8)
        want_conf = np.fromfile(os.path.join(args.dir, "confidence.f32"), dtype="<f4")
        agree = float((classes.numpy().ravel() == want_classes).mean())
        diff = float(np.abs(conf.numpy().ravel() - want_conf).max())
        for _ in range(3):
            predict(model, rgb)
        times = []
        for _ in range(args.runs):
            start = time.perf_counter()
            predict(model, rgb)
            times.append((time.perf_counter() - start) * 1e3)
    print(
        f"torch segmentation inference {side}x{side}, {args.threads} thread(s): "
        f"median {float(np.median(times)):.1f} ms over {args.runs} frames "
        f"(classes agree with tch on {agree:.4%} of pixels, max confidence diff {diff:.2e})"
    )


if __name__ == "__main__":
    main()
