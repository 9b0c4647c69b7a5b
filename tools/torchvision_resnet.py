#!/usr/bin/env python3
"""Writes a safetensors file in torchvision's ResNet layout (the names, shapes and dtypes of
`torchvision.models.resnet18().state_dict()`, including `num_batches_tracked` and the `fc`
classifier), with seeded random values, for the trainer's test of loading pretrained
backbones. numpy + safetensors only, so it runs in the peer venv without PyTorch.

    torchvision_resnet.py OUT.safetensors [--check]

`--check` (needs torch and torchvision) compares the layout with torchvision's own model.
"""
import argparse
import sys

import numpy as np
from safetensors.numpy import save_file


def resnet18_layout():
    """(name, shape, dtype) of torchvision's resnet18 state_dict, in its order."""
    out = []

    def bn(p, c):
        out.extend([(f"{p}.weight", (c,), "f"), (f"{p}.bias", (c,), "f"),
                    (f"{p}.running_mean", (c,), "f"), (f"{p}.running_var", (c,), "f"),
                    (f"{p}.num_batches_tracked", (), "i")])

    out.append(("conv1.weight", (64, 3, 7, 7), "f"))
    bn("bn1", 64)
    c_in = 64
    for layer, width in enumerate([64, 128, 256, 512], start=1):
        for block in range(2):
            p = f"layer{layer}.{block}"
            stride = 2 if (block == 0 and layer > 1) else 1
            cin = c_in if block == 0 else width
            out.append((f"{p}.conv1.weight", (width, cin, 3, 3), "f"))
            bn(f"{p}.bn1", width)
            out.append((f"{p}.conv2.weight", (width, width, 3, 3), "f"))
            bn(f"{p}.bn2", width)
            if block == 0 and (stride != 1 or cin != width):
                out.append((f"{p}.downsample.0.weight", (width, cin, 1, 1), "f"))
                bn(f"{p}.downsample.1", width)
        c_in = width
    out.append(("fc.weight", (1000, 512), "f"))
    out.append(("fc.bias", (1000,), "f"))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--check", action="store_true")
    a = ap.parse_args()
    layout = resnet18_layout()
    if a.check:
        import torchvision
        sd = torchvision.models.resnet18().state_dict()
        theirs = [(k, tuple(v.shape)) for k, v in sd.items()]
        ours = [(k, s) for k, s, _ in layout]
        if theirs != ours:
            print("FAIL layout differs from torchvision's resnet18")
            for t, o in zip(theirs, ours):
                if t != o:
                    print(" torchvision", t, "ours", o)
            return 1
        print(f"ok layout matches torchvision {torchvision.__version__} resnet18 ({len(ours)} tensors)")
    rng = np.random.default_rng(7)
    tensors = {}
    for name, shape, kind in layout:
        if kind == "i":
            tensors[name] = np.array(17, dtype=np.int64)
        elif name.endswith("running_var"):
            tensors[name] = rng.uniform(0.5, 1.5, shape).astype(np.float32)
        else:
            tensors[name] = (rng.standard_normal(shape) * 0.05).astype(np.float32)
    save_file(tensors, a.out)
    print(f"ok wrote {len(tensors)} tensors to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
