#!/usr/bin/env python3
"""The PyTorch peer of Kreisel's pose trainer: the same head (read from a nets folder's
`pose_net.json`), trained on the same cached features (`NETS_DIR/pose_features/`, f16) and
targets (the dataset's `samples.json`), with the same batch, loss (weighted squared errors
summed over the batch, the quaternion against the nearer sign of its target), optimiser
(Adam) and thread count; prints training samples per second and the loss.

    pose_torch_peer.py NETS_DIR DATASET_DIR [--batch 32] [--steps 200] [--threads 2]

Features are read into memory before the timing (Kreisel's figure includes its loader
threads; they are not its bottleneck).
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


class Head(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        c = cfg["features"]
        mean = np.array(cfg.get("feature_mean") or [0.0] * c, dtype=np.float32)
        std = np.array(cfg.get("feature_std") or [1.0] * c, dtype=np.float32)
        scale = 1.0 / np.maximum(std, 1e-3)
        self.register_buffer("scale", torch.tensor(scale).view(1, c, 1, 1))
        self.register_buffer("shift", torch.tensor(-mean * scale).view(1, c, 1, 1))
        c1, c2, c3 = cfg["convs"]
        f1, f2 = cfg["fc"]
        side = cfg["feature_px"]
        for _ in range(3):
            side = (side + 1) // 2
        self.conv1 = nn.Conv2d(c, c1, 3, 2, 1)
        self.conv2 = nn.Conv2d(c1, c2, 3, 2, 1)
        self.conv3 = nn.Conv2d(c2, c3, 3, 2, 1)
        self.fc1 = nn.Linear(c3 * side * side, f1)
        self.fc2 = nn.Linear(f1, f2)
        self.blocks = cfg["blocks"]
        self.out = nn.Linear(f2, 6 * self.blocks)

    def forward(self, x):
        x = x * self.scale + self.shift
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        x = x.flatten(1)
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        y = self.out(x).view(-1, self.blocks, 6)
        q = y[:, :, 2:]
        q = q / torch.sqrt((q * q).sum(2, keepdim=True) + 1e-8)
        return torch.cat([y[:, :, :2], q], 2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("nets")
    ap.add_argument("dataset")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = json.load(open(os.path.join(a.nets, "pose_net.json")))
    cfg = net["head"]
    spec = net["spec"]
    manifest = json.load(open(os.path.join(a.nets, "pose_features", "manifest.json")))
    dims = manifest["dims"]
    n = int(np.prod(dims))
    xs, ys, blocks = [], [], []
    for s in manifest["scenes"]:
        if s["split"] != "train":
            continue
        feats = np.fromfile(os.path.join(a.nets, "pose_features", s["file"]), dtype="<f2")
        feats = feats.astype(np.float32).reshape(-1, *dims)
        rec = json.load(open(os.path.join(a.dataset, "pose", "train", "%06d" % s["class_id"], "samples.json")))
        xs.append(feats)
        for r in rec:
            ys.append(list(r["origin_unit"]) + list(r["quaternion_wxyz"]))
            blocks.append(r["class_id"] - 1 if spec["blocks"] == "multi" else 0)
    x = torch.tensor(np.concatenate(xs))
    y = torch.tensor(np.array(ys, dtype=np.float32))
    b_idx = torch.tensor(np.array(blocks, dtype=np.int64))
    if spec["xy"] != "unit":
        sys.exit("only the [-1, 1] output is timed")
    head = Head(cfg)
    opt = torch.optim.Adam(head.parameters(), lr=a.lr, eps=1e-8)
    beta = 0.5
    g = torch.Generator().manual_seed(0)
    order = torch.randperm(len(x), generator=g)

    def step(k):
        idx = order[(k * a.batch) % (len(x) - a.batch):][: a.batch]
        pred = head(x[idx])
        pred = pred.gather(1, b_idx[idx].view(-1, 1, 1).expand(-1, 1, 6)).view(-1, 6)
        t = y[idx]
        e_xy = ((pred[:, :2] - t[:, :2]) ** 2).sum(1)
        e_q = torch.minimum(((pred[:, 2:] - t[:, 2:]) ** 2).sum(1), ((pred[:, 2:] + t[:, 2:]) ** 2).sum(1))
        loss = (beta * e_xy + (1 - beta) * e_q).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return float(loss.detach()) / a.batch

    for k in range(10):
        step(k)
    t0 = time.perf_counter()
    losses = [step(10 + k) for k in range(a.steps)]
    dt = time.perf_counter() - t0
    print(json.dumps({
        "peer": "pytorch " + torch.__version__,
        "threads": a.threads,
        "batch": a.batch,
        "steps": a.steps,
        "samples_per_s": a.steps * a.batch / dt,
        "first_loss": losses[0],
        "last_loss": losses[-1],
        "parameters": sum(p.numel() for p in head.parameters()),
    }))


if __name__ == "__main__":
    main()
