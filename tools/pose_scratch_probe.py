#!/usr/bin/env python3
"""A probe, not a peer: how well does a small CNN trained from scratch in PyTorch pose the crops of
a Kreisel dataset? It answers whether the pose errors of `kreisel train pose` come from the
data (crops, targets) or from Kreisel's trainer: if a plain CNN that sees the crops themselves
does no better, the targets are learnable only slowly without pretrained features.

    pose_scratch_probe.py DATASET_DIR [--classes 2] [--epochs 12] [--side 96] [--threads 2]

Reads the first `--classes` pose scenes of each split (`DATASET_DIR/pose/{train,val}/NNNNNN/`:
`samples.json` and `rgb/`), scales each crop to `--side` (bilinear), and trains five stride-2
blocks (two 3 x 3 convolutions with batch norm each, 32 ... 128 wide) and two fully connected
layers to `x, y` in [-1, 1] and the quaternion, with Kreisel's weighted loss (beta 0.5, the
quaternion against the nearer sign of its target, summed over batches of 32), Adam 1e-3.
Prints per epoch the median pixel error at the 320-px scale and the median angle
`2 acos |<q, q^>|` (no symmetry: use asymmetric objects) on 1000 training and all validation
samples.
"""
import argparse
import glob
import json
import time

import numpy as np
import torch
import torch.nn as nn
from PIL import Image


def load(root, split, classes, side):
    xs, ys = [], []
    for f in sorted(glob.glob(f"{root}/pose/{split}/*/samples.json"))[:classes]:
        scene = f.rsplit("/", 1)[0]
        for r in json.load(open(f)):
            im = Image.open(f"{scene}/rgb/{r['image_id']:06d}.png").convert("RGB")
            im = im.resize((side, side), Image.BILINEAR)
            xs.append(np.asarray(im, dtype=np.float32) / 255.0)
            ys.append(list(r["origin_unit"]) + list(r["quaternion_wxyz"]))
    if not xs:
        raise SystemExit(f"no pose samples under {root}/pose/{split}")
    x = torch.tensor(np.stack(xs)).permute(0, 3, 1, 2)
    return (x - 0.45) / 0.225, torch.tensor(ys, dtype=torch.float32)


def block(i, o):
    return nn.Sequential(
        nn.Conv2d(i, o, 3, 2, 1), nn.BatchNorm2d(o), nn.ReLU(),
        nn.Conv2d(o, o, 3, 1, 1), nn.BatchNorm2d(o), nn.ReLU(),
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--classes", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--side", type=int, default=96)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    t = time.time()
    xt, yt = load(a.dataset, "train", a.classes, a.side)
    xv, yv = load(a.dataset, "val", a.classes, a.side)
    print(f"{len(xt)} training, {len(xv)} validation crops read in {time.time() - t:.1f} s")
    reduced = -(-a.side // 32)
    net = nn.Sequential(
        block(3, 32), block(32, 64), block(64, 96), block(96, 128), block(128, 128),
        nn.Flatten(), nn.Linear(128 * reduced * reduced, 256), nn.ReLU(), nn.Linear(256, 6),
    )
    opt = torch.optim.Adam(net.parameters(), 1e-3)

    def errors(x, y):
        net.eval()
        with torch.no_grad():
            p = torch.cat([net(x[i:i + 256]) for i in range(0, len(x), 256)])
        net.train()
        px = ((p[:, :2] - y[:, :2]) * 160).norm(dim=1).median().item()
        q = p[:, 2:] / p[:, 2:].norm(dim=1, keepdim=True)
        cos = (q * y[:, 2:]).sum(1).abs().clamp(max=1)
        deg = (2 * torch.rad2deg(torch.acos(cos))).median().item()
        return f"{px:.1f} px, {deg:.1f} deg"

    for epoch in range(a.epochs):
        t = time.time()
        order = torch.randperm(len(xt))
        for i in range(0, len(xt) - 31, 32):
            b = order[i:i + 32]
            p, y = net(xt[b]), yt[b]
            q = p[:, 2:] / (p[:, 2:].norm(dim=1, keepdim=True) + 1e-8)
            eq = torch.minimum(((q - y[:, 2:]) ** 2).sum(1), ((q + y[:, 2:]) ** 2).sum(1))
            loss = (0.5 * ((p[:, :2] - y[:, :2]) ** 2).sum(1) + 0.5 * eq).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        print(f"epoch {epoch + 1}: train {errors(xt[:1000], yt[:1000])}, "
              f"val {errors(xv, yv)} ({time.time() - t:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
