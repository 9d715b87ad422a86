#!/usr/bin/env python3
"""The Python onnxruntime baseline for benches/encode.rs, on the same model directory.

    bench_encode_python.py MODEL_DIR [--threads 2] [--criterion target/criterion]

Times, with onnxruntime's CPU provider, `intra_op_num_threads` = --threads, inter-op 1 and
full graph optimisation (what vlloc's encoders use):
  - one 25-word description (the same text as the Rust bench), unpadded, session.run only;
  - batches of 1, 8 and 32 preprocessed 224x224 images (random pixels): images/s.
Reports medians. With --criterion (default target/criterion, if present), prints the medians of
the Rust criterion run beside them (from each benchmark's new/estimates.json).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

DESCRIPTION = ("i am in a small bathroom with white tiles, there is a mirror above the sink "
               "and a towel hanging next to the shower door")


def median_time(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def criterion_median(root: Path, group: str, name: str) -> float | None:
    p = root / group / name / "new" / "estimates.json"
    if not p.is_file():
        return None
    return json.loads(p.read_text())["median"]["point_estimate"] / 1e9


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--criterion", type=Path, default=Path(__file__).resolve().parent.parent / "target" / "criterion")
    args = ap.parse_args()

    import numpy as np
    import onnxruntime as ort
    from tokenizers import Tokenizer

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = args.threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    prov = ["CPUExecutionProvider"]
    text = ort.InferenceSession(str(args.model / "text_model.onnx"), opts, providers=prov)
    vision = ort.InferenceSession(str(args.model / "vision_model.onnx"), opts, providers=prov)

    tok = Tokenizer.from_file(str(args.model / "tokenizer.json"))
    tok.no_padding()
    tok.no_truncation()
    cfg = json.loads((args.model / "config.json").read_text())
    ids = np.array([[cfg.get("bos_token_id", 49406)] + tok.encode(DESCRIPTION, add_special_tokens=False).ids
                    + [cfg.get("eos_token_id", 49407)]], dtype=np.int64)
    mask = np.ones_like(ids)
    text_s = median_time(lambda: text.run(["text_embeds"], {"input_ids": ids, "attention_mask": mask}), 50)

    rng = np.random.default_rng(0)
    size = cfg.get("image_size", 224)
    pixels = rng.uniform(-2, 2, size=(32, 3, size, size)).astype(np.float32)
    batches = {}
    for n, reps in [(1, 20), (8, 10), (32, 5)]:
        x = np.ascontiguousarray(pixels[:n])
        batches[n] = median_time(lambda: vision.run(["image_embeds"], {"pixel_values": x}), reps, warmup=2)

    print(f"model {args.model} ({cfg.get('name')}), {args.threads} intra-op threads, onnxruntime {ort.__version__}, "
          f"{os.cpu_count()} CPUs; medians")
    rust_text = criterion_median(args.criterion, "text", "run_25_words")
    rust_text_all = criterion_median(args.criterion, "text", "encode_25_words")
    print(f"{'':32} {'python ort':>12} {'rust (vlloc)':>14}")
    r = f"{rust_text * 1e3:10.2f} ms" if rust_text else "             -"
    print(f"{'text, 25 words, run only':32} {text_s * 1e3:9.2f} ms {r:>14}")
    if rust_text_all:
        print(f"{'text, 25 words, tokenize + run':32} {'':>12} {rust_text_all * 1e3:11.2f} ms")
    for n, t in batches.items():
        rt = criterion_median(args.criterion, "vision", f"batch/{n}")
        r = f"{n / rt:10.1f} im/s" if rt else "             -"
        print(f"{f'images, batch {n}':32} {n / t:7.1f} im/s {r:>14}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
