#!/usr/bin/env python3
"""Independent peer check of an ONNX file written by Kreisel's trainer.

    onnx_check.py MODEL.onnx INPUT.npy EXPECTED.npy [--atol 1e-4]

1. `onnx.checker.check_model(full_check=True)` (schema, types, shape inference);
2. the `kreisel.*` metadata is there and parses (kind, classes, input with NCHW);
3. onnxruntime runs the file on INPUT (float32, the graph input's shape) and its first output
   agrees with EXPECTED (what the trainer's side computed: burn, or tract in the tests) within
   `--atol` max abs, and on >= 99.99 % of the argmax pixels over the channel axis for 4-D
   outputs.

Prints one line per check and exits 1 on the first problem.
"""
import argparse
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort


def fail(msg):
    print(f"FAIL {msg}")
    sys.exit(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("input")
    ap.add_argument("expected")
    ap.add_argument("--atol", type=float, default=1e-4)
    a = ap.parse_args()

    model = onnx.load(a.model)
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as e:  # the checker raises several types
        fail(f"checker: {e}")
    print(f"ok checker (opset {model.opset_import[0].version}, ir {model.ir_version})")

    props = {p.key: p.value for p in model.metadata_props}
    for key in ("kreisel.kind", "kreisel.classes", "kreisel.input"):
        if key not in props:
            fail(f"metadata: `{key}` missing")
    if props["kreisel.kind"] not in ("segmentation", "pose"):
        fail(f"metadata: kreisel.kind `{props['kreisel.kind']}`")
    classes = json.loads(props["kreisel.classes"])
    if not classes or classes[0] != "background":
        fail("metadata: kreisel.classes must start with background")
    spec = json.loads(props["kreisel.input"])
    if spec.get("layout") != "NCHW":
        fail(f"metadata: layout {spec.get('layout')}")
    print(f"ok metadata ({props['kreisel.kind']}, {len(classes)} classes, input {spec['width']}x{spec['height']})")

    x = np.load(a.input).astype(np.float32)
    want = np.load(a.expected).astype(np.float32)
    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    got = sess.run(None, {name: x})[0]
    if got.shape != want.shape:
        fail(f"onnxruntime output shape {got.shape}, expected {want.shape}")
    diff = float(np.max(np.abs(got - want))) if got.size else 0.0
    if not diff <= a.atol:
        fail(f"onnxruntime max abs difference {diff:.3g} > {a.atol}")
    agree = 1.0
    if got.ndim == 4 and got.shape[1] > 1:
        agree = float(np.mean(np.argmax(got, axis=1) == np.argmax(want, axis=1)))
        if agree < 0.9999:
            fail(f"onnxruntime argmax agrees on {agree:.4%} of pixels")
    print(f"ok onnxruntime {ort.__version__}: max abs difference {diff:.3g}, argmax agreement {agree:.4%}")


if __name__ == "__main__":
    main()
