"""Reference EfficientNet-Lite0 in plain PyTorch, written from the architecture (not the
package's code), to prove the tch port in `src/vision/efficientnet.rs`.

It loads the same safetensors the Rust side loads, runs two inputs and writes the fixture
`tests/fixtures/efficientnet_reference.safetensors`:
  - `hash_input_head` (16,): first values of a deterministic 2x3x224x224 input that both sides
    generate from an integer hash of the element index (so the 1.2 MB input is not committed);
  - `hash_logits` (2, 1000): logits of that input;
  - `chelsea_logits` (1, 1000): logits of `tests/fixtures/chelsea.png`, ImageNet-normalised.
It also (re)creates `tests/fixtures/chelsea.png` from `skimage.data.chelsea()` (CC0):
centre square crop, bilinear resize to 224x224.

Regenerate (from the repository root, with the project's venv):
    .venv/bin/python scripts/efficientnet_reference.py
The PyTorch-eager peer of the Rust `bench_embed_patches` (64 images, batches of 32, forward
only, 1 and 2 threads alternated, 5 runs each, medians):
    .venv/bin/python scripts/efficientnet_reference.py --bench
"""
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file

WEIGHTS = os.environ.get(
    "TERRASENSE_WEIGHTS", ".venv/share/terrasense/efficientnet-lite0.safetensors"
)
FIXTURES = "tests/fixtures"
BN_EPS = 1e-3
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
# (kernel, stride, expand ratio, output channels, repeats) of EfficientNet-Lite0's stages.
STAGES = [
    (3, 1, 1, 16, 1),
    (3, 2, 6, 24, 2),
    (5, 2, 6, 40, 2),
    (3, 2, 6, 80, 3),
    (5, 1, 6, 112, 3),
    (5, 2, 6, 192, 4),
    (3, 1, 6, 320, 1),
]


def same_pad(x, kernel, stride):
    """TensorFlow "SAME": total padding so that out = ceil(in / stride), extra on the
    bottom/right."""
    pads = []
    for size in (x.shape[3], x.shape[2]):  # F.pad wants (left, right, top, bottom)
        out = -(-size // stride)
        total = max((out - 1) * stride + kernel - size, 0)
        pads += [total // 2, total - total // 2]
    return F.pad(x, pads)


class ConvBn(torch.nn.Module):
    def __init__(self, sd, conv, bn, stride=1, groups=1, act=True):
        super().__init__()
        self.w = sd[conv + ".weight"]
        self.bn = {k: sd[f"{bn}.{k}"] for k in ("weight", "bias", "running_mean", "running_var")}
        self.stride, self.groups, self.act = stride, groups, act

    def forward(self, x):
        k = self.w.shape[-1]
        x = F.conv2d(same_pad(x, k, self.stride), self.w, stride=self.stride, groups=self.groups)
        b = self.bn
        x = F.batch_norm(x, b["running_mean"], b["running_var"], b["weight"], b["bias"], False, 0.0, BN_EPS)
        return F.relu6(x) if self.act else x


class Block(torch.nn.Module):
    def __init__(self, sd, i, stride, has_expand):
        super().__init__()
        p = f"_blocks.{i}."
        self.expand = ConvBn(sd, p + "_expand_conv", p + "_bn0") if has_expand else None
        ch = sd[p + "_depthwise_conv.weight"].shape[0]
        self.dw = ConvBn(sd, p + "_depthwise_conv", p + "_bn1", stride=stride, groups=ch)
        self.project = ConvBn(sd, p + "_project_conv", p + "_bn2", act=False)
        cin = sd[(p + "_expand_conv.weight") if has_expand else (p + "_depthwise_conv.weight")].shape
        cin = cin[1] if has_expand else cin[0]
        self.skip = stride == 1 and cin == sd[p + "_project_conv.weight"].shape[0]

    def forward(self, x):
        y = self.expand(x) if self.expand else x
        y = self.project(self.dw(y))
        return x + y if self.skip else y


class EfficientNetLite0(torch.nn.Module):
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
        self.fc_w, self.fc_b = sd["_fc.weight"], sd["_fc.bias"]

    def forward(self, x):
        x = self.stem(x)
        for b in self.blocks:
            x = b(x)
        x = self.head(x).mean(dim=(2, 3))
        return F.linear(x, self.fc_w, self.fc_b)


def hash_input():
    """2x3x224x224 values in [-2, 2) from a 64-bit integer hash of the flat index; the Rust
    test computes the same numbers bit for bit."""
    i = np.arange(2 * 3 * 224 * 224, dtype=np.uint64)
    x = i * np.uint64(0x9E3779B97F4A7C15)
    x ^= x >> np.uint64(33)
    x *= np.uint64(0xFF51AFD7ED558CCD)
    x ^= x >> np.uint64(33)
    unit = (x >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)
    return torch.from_numpy(unit * np.float32(4.0) - np.float32(2.0)).reshape(2, 3, 224, 224)


def write_chelsea(path):
    from skimage import data

    img = data.chelsea()  # (300, 451, 3) uint8
    h, w, _ = img.shape
    left = (w - h) // 2
    square = Image.fromarray(img[:, left : left + h])
    square.resize((224, 224), Image.BILINEAR).save(path, optimize=True)


def normalise(path):
    rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
    x = torch.from_numpy(rgb).permute(2, 0, 1)
    x = (x - torch.tensor(MEAN).view(3, 1, 1)) / torch.tensor(STD).view(3, 1, 1)
    return x.unsqueeze(0)


def bench(model):
    import time

    xs = torch.randn(64, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        model(xs[:32])  # warm-up
        rates = {1: [], 2: []}
        for _ in range(5):
            for threads in rates:
                torch.set_num_threads(threads)
                start = time.perf_counter()
                for chunk in xs.split(32):
                    model(chunk)
                rates[threads].append(len(xs) / (time.perf_counter() - start))
    for threads, r in rates.items():
        r.sort()
        runs = ", ".join(f"{v:.1f}" for v in r)
        print(f"PyTorch eager, {threads} thread(s), batch 32: median {r[2]:.1f} images/s ({runs})")


def main():
    torch.set_num_threads(1)
    sd = load_file(WEIGHTS)
    model = EfficientNetLite0(sd).eval()
    if sys.argv[1:] == ["--bench"]:
        return bench(model)
    chelsea = os.path.join(FIXTURES, "chelsea.png")
    write_chelsea(chelsea)
    x = hash_input()
    with torch.no_grad():
        hash_logits = model(x)
        chelsea_logits = model(normalise(chelsea))
    top1 = int(chelsea_logits.argmax())
    print(f"chelsea top-1: {top1} (logit {chelsea_logits.max():.3f})", file=sys.stderr)
    print(f"hash input top-1: {hash_logits.argmax(dim=1).tolist()}", file=sys.stderr)
    save_file(
        {
            "hash_input_head": x.flatten()[:16].contiguous(),
            "hash_logits": hash_logits.contiguous(),
            "chelsea_logits": chelsea_logits.contiguous(),
        },
        os.path.join(FIXTURES, "efficientnet_reference.safetensors"),
    )
    if not 281 <= top1 <= 285:
        sys.exit(f"the reference does not see a cat: top-1 {top1}")


if __name__ == "__main__":
    main()
