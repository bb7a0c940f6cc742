"""The SE-R network and training step of src/embedding in PyTorch eager, for the speed
comparison in docs/benchmarks.md ("Audio embedding training").

Same layers (stride-2 3x3 convs + batch norm + leaky ReLU 0.01, linear to 128; mirrored
transposed 3x3 convs (stride 2, padding 1, output padding 1), output cropped to the input's
bands x 42), same loss (beta 0.5, margin 1), AdaDelta (lr 1, rho 0.9, eps 1e-6), batches of 32
triplets run as one batch of 96 spectrograms. `--bands 64` is the default mel input of
src/embedding (the Rust side pools 513 bins into 64 mel bands once before training, so the
training steps timed here see 64 x 42 on both sides); `--bands 513` the linear input.

    python scripts/embedding_reference.py --threads 1 --bands 64

`--channels-last` lays the network and its input out NHWC; `--bf16` runs the forward passes
under CPU autocast to bfloat16 (weights and optimiser stay f32): the fastest PyTorch itself
trains this network on a CPU with native bf16, the ceiling of what the same kernels give
(docs/benchmarks.md, "Audio embedding training").
"""

import argparse
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

CHANNELS = [16, 32, 64, 128, 128]
BANDS, FRAMES, DIM = 64, 42, 128


def halve(n):
    return (n + 1) // 2


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        h, w = BANDS, FRAMES
        enc, c_in = [], 1
        for c in CHANNELS:
            enc += [nn.Conv2d(c_in, c, 3, 2, 1, bias=False), nn.BatchNorm2d(c)]
            c_in, h, w = c, halve(h), halve(w)
        self.enc = nn.ModuleList(enc)
        self.map = (c_in, h, w)
        self.enc_fc = nn.Linear(c_in * h * w, DIM)
        self.dec_fc = nn.Linear(DIM, c_in * h * w)
        outs = CHANNELS[::-1][1:] + [1]
        dec = []
        for i, c in enumerate(outs):
            dec.append(nn.ConvTranspose2d(c_in, c, 3, 2, 1, output_padding=1))
            dec.append(nn.BatchNorm2d(c) if i < len(outs) - 1 else nn.Identity())
            c_in = c
        self.dec = nn.ModuleList(dec)

    def encode(self, x):
        for conv, bn in zip(self.enc[::2], self.enc[1::2]):
            x = F.leaky_relu(bn(conv(x)), 0.01)
        return self.enc_fc(x.flatten(1))

    def decode(self, z):
        y = F.leaky_relu(self.dec_fc(z), 0.01).view(-1, *self.map)
        n = len(self.dec) // 2
        for i, (deconv, bn) in enumerate(zip(self.dec[::2], self.dec[1::2])):
            y = deconv(y)
            if i < n - 1:
                y = F.leaky_relu(bn(y), 0.01)
        return y[:, :, :BANDS, :FRAMES]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--bands", type=int, default=64)
    ap.add_argument("--reconstruct", choices=["anchors", "all"], default="anchors",
                    help="which triplet members the decoder reconstructs (the Rust default: anchors)")
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--bf16", action="store_true", help="CPU autocast to bfloat16")
    args = ap.parse_args()
    global BANDS
    BANDS = args.bands
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    clips = torch.randn(256, 1, BANDS, FRAMES)
    labels = torch.arange(256) % 2
    g = torch.Generator().manual_seed(1)
    triplets = []
    while len(triplets) < 256:
        a, p, n = torch.randint(0, 256, (3,), generator=g).tolist()
        if a != p and labels[a] == labels[p] and labels[a] != labels[n]:
            triplets.append((a, p, n))
    triplets = torch.tensor(triplets)
    net = Net()
    if args.channels_last:
        net = net.to(memory_format=torch.channels_last)
        clips = clips.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.Adadelta(net.parameters(), lr=1.0, rho=0.9, eps=1e-6)
    net.train()
    rates = []
    for _ in range(args.epochs):
        start = time.perf_counter()
        order = torch.randperm(len(triplets))
        for chunk in order.split(32):
            t = triplets[chunk]
            b = len(t)
            x = clips[torch.cat([t[:, 0], t[:, 1], t[:, 2]])]
            r = b if args.reconstruct == "anchors" else 3 * b
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
                z = net.encode(x)
                decoded = net.decode(z[:r])
            z = z.float()
            za, zp, zn = z[:b], z[b : 2 * b], z[2 * b :]
            lt = F.relu(((za - zp) ** 2).sum(1) - ((za - zn) ** 2).sum(1) + 1.0).mean()
            lr = F.mse_loss(decoded.float(), x[:r])
            loss = 0.5 * lt + 0.5 * lr
            opt.zero_grad()
            loss.backward()
            opt.step()
        rates.append(len(triplets) / (time.perf_counter() - start))
    layout = ("channels-last" if args.channels_last else "NCHW") + (", bf16 autocast" if args.bf16 else "")
    print(f"PyTorch eager SE-R {BANDS} bands, {layout}, reconstructing {args.reconstruct}, {args.threads} thread(s): triplets/s per epoch "
          + ", ".join(f"{r:.1f}" for r in rates))


if __name__ == "__main__":
    main()
