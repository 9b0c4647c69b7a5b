#!/usr/bin/env python3
"""onnxruntime on the same segmentation file the runtime's tract runs: the latency peer.

    python tools/seg_latency_peer.py NETS/seg.onnx [--frames N] [--threads 1,2]

Reads `kreisel.input` from the file's metadata for the input size, feeds a fixed random
normalised input (the network's cost does not depend on the values), warms up 5 runs, then
times `--frames` runs per thread count. Where the file names its coarse logits
(`kreisel.coarse_logits`), the same graph cut there (what the runtime runs in tract) is timed
too. Prints one JSON object: per graph and thread count the mean, median and p95 milliseconds.
"""
import argparse
import json
import statistics
import time

import numpy as np
import onnx
import onnxruntime as ort


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", default="1,2")
    a = ap.parse_args()
    model = onnx.load(a.model)
    meta = {p.key: p.value for p in model.metadata_props}
    spec = json.loads(meta["kreisel.input"])
    x = np.random.default_rng(0).standard_normal((1, 3, spec["height"], spec["width"]), dtype=np.float32)
    graphs = {"threads": model.SerializeToString()}
    coarse = meta.get("kreisel.coarse_logits")
    if coarse:
        cut = onnx.ModelProto()
        cut.CopyFrom(model)
        keep = [n for n in cut.graph.node if coarse not in n.input]
        del cut.graph.node[:]
        cut.graph.node.extend(keep)
        del cut.graph.output[:]
        cut.graph.output.append(onnx.helper.make_empty_tensor_value_info(coarse))
        graphs["coarse_threads"] = cut.SerializeToString()
    out = {"onnxruntime": ort.__version__, "input": [spec["width"], spec["height"]]}
    for key, graph in graphs.items():
        out[key] = {}
        for t in [int(v) for v in a.threads.split(",")]:
            so = ort.SessionOptions()
            so.intra_op_num_threads = t
            so.inter_op_num_threads = 1
            s = ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])
            for _ in range(5):
                s.run(None, {"image": x})
            ms = []
            for _ in range(a.frames):
                t0 = time.perf_counter()
                s.run(None, {"image": x})
                ms.append((time.perf_counter() - t0) * 1e3)
            ms.sort()
            out[key][str(t)] = {
                "mean_ms": statistics.fmean(ms),
                "median_ms": statistics.median(ms),
                "p95_ms": ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))],
            }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
