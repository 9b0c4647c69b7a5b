#!/usr/bin/env python3
"""The PyTorch peer of Kreisel's segmentation trainer: the same network (read from a nets
folder's `seg_net.json`), the same data (a dataset folder of `kreisel train synth`), the same
batch, loss (pixelwise cross-entropy), optimiser (Adam) and thread count; prints training
images per second.

    seg_torch_peer.py NETS_DIR DATASET_DIR [--batch 8] [--steps 30] [--threads 2]

The architecture mirrors `trainer/src/nets/`: a torchvision-layout ResNet of basic blocks
(stem conv 7x7/2 + BN + ReLU + max pool 3/2/1), four RefineNet blocks (adapting 3x3 conv and
residual conv units per path, multi-resolution fusion by 3x3 convs and bilinear resizing with
half-pixel centres, chained residual pooling with 5x5 stride-1 max pools), a residual unit,
ReLU, a 1x1 classifier (and, at inference, a bilinear resize to the input). As in Kreisel's
trainer, the loss is taken on the 1/4-resolution logits against majority-vote labels. Scenes
are decoded once before the timing (the Kreisel figure includes its loader threads; they are
not its bottleneck). Kreisel's trainer also weights classes and, by default, keeps only the
hard pixels in the loss (`--hard-pixels`: one copy of the 1/4-resolution log-probabilities to
the host and a selection per step, well under a millisecond of a ~450-ms step); neither costs
anything measurable, so the peer takes the plain cross-entropy.
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image


def conv(i, o, k, s=1, bias=False):
    return nn.Conv2d(i, o, k, s, k // 2, bias=bias)


class Rcu(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.conv1 = conv(w, w, 3, bias=True)
        self.conv2 = conv(w, w, 3)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class Crp(nn.Module):
    def __init__(self, w, stages):
        super().__init__()
        self.convs = nn.ModuleList([conv(w, w, 3) for _ in range(stages)])

    def forward(self, x):
        s = F.relu(x)
        p = s
        for c in self.convs:
            p = c(F.max_pool2d(p, 5, 1, 2))
            s = s + p
        return s


class Refine(nn.Module):
    def __init__(self, inputs, w, rcus, stages):
        super().__init__()
        self.adapt = nn.ModuleList([conv(c, w, 3) for c in inputs])
        self.rcus = nn.ModuleList([nn.Sequential(*[Rcu(w) for _ in range(rcus)]) for _ in inputs])
        self.fusion = nn.ModuleList([conv(w, w, 3) for _ in inputs]) if len(inputs) > 1 else None
        self.crp = Crp(w, stages)
        self.out = Rcu(w)

    def forward(self, xs):
        paths = [r(a(x)) for a, r, x in zip(self.adapt, self.rcus, xs)]
        if self.fusion is not None:
            size = paths[0].shape[2:]
            y = None
            for c, p in zip(self.fusion, paths):
                q = c(p)
                if q.shape[2:] != size:
                    q = F.interpolate(q, size=size, mode="bilinear", align_corners=False)
                y = q if y is None else y + q
        else:
            y = paths[0]
        return self.out(self.crp(y))


class Block(nn.Module):
    def __init__(self, i, o, s):
        super().__init__()
        self.conv1 = conv(i, o, 3, s)
        self.bn1 = nn.BatchNorm2d(o)
        self.conv2 = conv(o, o, 3)
        self.bn2 = nn.BatchNorm2d(o)
        self.down = nn.Sequential(conv(i, o, 1, s), nn.BatchNorm2d(o)) if (s != 1 or i != o) else None

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (self.down(x) if self.down is not None else x))


class SegNet(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        b = cfg["backbone"]
        w, d = b["widths"], b["depths"]
        self.conv1 = conv(3, w[0], b["stem_kernel"], 2)
        self.bn1 = nn.BatchNorm2d(w[0])
        layers = []
        c_in = w[0]
        for i in range(4):
            blocks = [Block(c_in, w[i], 1 if i == 0 else 2)] + [Block(w[i], w[i], 1) for _ in range(d[i] - 1)]
            layers.append(nn.Sequential(*blocks))
            c_in = w[i]
        self.layers = nn.ModuleList(layers)
        r = cfg["refine_widths"]
        n, p = cfg["rcus_per_path"], cfg["crp_stages"]
        self.r4 = Refine([w[3]], r[3], n, p)
        self.r3 = Refine([w[2], r[3]], r[2], n, p)
        self.r2 = Refine([w[1], r[2]], r[1], n, p)
        self.r1 = Refine([w[0], r[1]], r[0], n, p)
        self.head = Rcu(r[0])
        self.classifier = conv(r[0], len(cfg["classes"]), 1, bias=True)

    def forward(self, x):
        size = x.shape[2:]
        return F.interpolate(self.coarse(x), size=size, mode="bilinear", align_corners=False)

    def coarse(self, x):
        """Logits at 1/4 of the input: what Kreisel's trainer takes the loss on."""
        y = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        f = []
        for l in self.layers:
            y = l(y)
            f.append(y)
        y = self.r4([f[3]])
        y = self.r3([f[2], y])
        y = self.r2([f[1], y])
        y = self.r1([f[0], y])
        return self.classifier(F.relu(self.head(y)))


def coarse_labels(lab, classes):
    """Most frequent label of every 4x4 block (255 = ignored does not vote), as Kreisel's
    `train::seg::coarse_labels`; the size rounds up."""
    h, w = lab.shape
    ch, cw = -(-(-(-h // 2)) // 2), -(-(-(-w // 2)) // 2)
    pad = np.full((ch * 4, cw * 4), 255, np.int64)
    pad[:h, :w] = lab
    blocks = pad.reshape(ch, 4, cw, 4).transpose(0, 2, 1, 3).reshape(ch, cw, 16)
    counts = np.stack([(blocks == c).sum(-1) for c in range(classes)], -1)
    out = counts.argmax(-1)
    out[counts.max(-1) == 0] = 255
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("nets")
    ap.add_argument("dataset")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = json.load(open(os.path.join(a.nets, "seg_net.json")))
    inp = cfg["input"]
    mean = np.array(inp["mean"], np.float32)
    std = np.array(inp["std"], np.float32)
    scale = inp["pixel_scale"]
    root = os.path.join(a.dataset, "seg", "train")
    n = min(64, len(os.listdir(os.path.join(root, "rgb"))))
    xs, ys = [], []
    for i in range(n):
        rgb = np.asarray(Image.open(os.path.join(root, "rgb", f"{i:06}.png")).convert("RGB"), np.float32)
        lab = np.asarray(Image.open(os.path.join(root, "labels", f"{i:06}.png")), np.int64)
        xs.append(((rgb * scale - mean) / std).transpose(2, 0, 1))
        ys.append(coarse_labels(lab, len(cfg["classes"])))
    xs = torch.from_numpy(np.stack(xs))
    ys = torch.from_numpy(np.stack(ys))
    net = SegNet(cfg)
    params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    net.train()

    def step(k):
        idx = [(k * a.batch + j) % n for j in range(a.batch)]
        x, y = xs[idx], ys[idx]
        loss = F.cross_entropy(net.coarse(x), y, ignore_index=255)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    for k in range(3):  # warm-up
        step(k)
    t = time.perf_counter()
    for k in range(a.steps):
        loss = step(k + 3)
    dt = time.perf_counter() - t
    print(json.dumps({
        "framework": f"pytorch {torch.__version__}",
        "threads": a.threads,
        "parameters": params,
        "input": [inp["width"], inp["height"]],
        "batch": a.batch,
        "steps": a.steps,
        "images_per_s": a.steps * a.batch / dt,
        "last_loss": loss,
    }))


if __name__ == "__main__":
    sys.exit(main())
