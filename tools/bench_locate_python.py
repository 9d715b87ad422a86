#!/usr/bin/env python3
"""The Python baseline of `vlloc bench --sections locate`: the same query path with
tokenizers + onnxruntime + numpy, same model files, same thread count.

Warm: load the tokenizer and text model once, then per query tokenise, run the text tower
unpadded, L2-normalise, score a 10,000 x dim matrix of unit vectors (numpy matmul), softmax,
and rerank one 349-view scan by expected distance (P @ D). Cold: a fresh interpreter per
query (process start to answer), as the one-shot CLI is timed.

    .venv/bin/python tools/bench_locate_python.py MODEL_DIR [--threads 2] [--runs 40]
"""
import argparse
import json
import os
import subprocess
import sys
import time

DESCRIPTIONS = [
    "i am in a small bathroom with white tiles, there is a mirror above the sink and a towel next to the shower",
    "i am standing in a bright kitchen with white cabinets, a steel fridge and a wooden table near the big window",
    "the room has a big grey sofa facing a television, a plant in the corner and a framed picture on the wall",
    "i see a double bed with blue sheets, a lamp on the nightstand and the wallpaper is ugly with green stripes",
    "i am in a long hallway with wooden floor, there are doors on both sides and a painting at the far end",
    "this looks like an office with a desk, a black chair, a bookshelf full of books and a window behind me",
    "there is a dining table with six chairs under a chandelier and through the doorway i can see the kitchen",
    "i am at the bottom of the stairs next to the front door, there is a coat rack and a small mirror",
]


def load(model_dir, threads):
    import numpy as np
    import onnxruntime as ort
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(os.path.join(model_dir, "tokenizer.json"))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(os.path.join(model_dir, "text_model.onnx"), opts, providers=["CPUExecutionProvider"])
    config = json.load(open(os.path.join(model_dir, "config.json")))
    return np, tok, sess, config


def locate(np, tok, sess, scale, text, vectors, dist):
    t0 = time.perf_counter()
    ids = tok.encode(text.lower()).ids[:77]
    ids = np.array([ids], dtype=np.int64)
    q = sess.run(["text_embeds"], {"input_ids": ids, "attention_mask": np.ones_like(ids)})[0][0]
    q = q / np.linalg.norm(q)
    t1 = time.perf_counter()
    scores = vectors @ q
    top = np.argpartition(-scores, 10)[:10]
    z = scale * scores[: dist.shape[0]]
    p = np.exp(z - z.max())
    p /= p.sum()
    t2 = time.perf_counter()
    best = int(np.argmin(p @ dist))
    t3 = time.perf_counter()
    return (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, best, top


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--cold-runs", type=int, default=5)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    np, tok, sess, config = load(args.model, args.threads)
    dim = config["projection_dim"]
    rng = np.random.default_rng(7)
    vectors = rng.random((10_000, dim), dtype=np.float32) - 0.5
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    n = 349
    pos = rng.random((n, 2)) * 30
    dist = np.sqrt(((pos[:, None] - pos[None]) ** 2).sum(-1)).astype(np.float32)
    if args.one is not None:
        locate(np, tok, sess, config["logit_scale"], args.one, vectors, dist)
        return
    for d in DESCRIPTIONS[:2]:
        locate(np, tok, sess, config["logit_scale"], d, vectors, dist)
    totals, enc, search, rerank = [], [], [], []
    for i in range(args.runs):
        t = time.perf_counter()
        e, s, r, _, _ = locate(np, tok, sess, config["logit_scale"], DESCRIPTIONS[i % len(DESCRIPTIONS)], vectors, dist)
        totals.append((time.perf_counter() - t) * 1e3)
        enc.append(e), search.append(s), rerank.append(r)
    med = lambda v: sorted(v)[len(v) // 2]
    p99 = lambda v: sorted(v)[min(len(v) - 1, round(0.99 * (len(v) - 1)))]
    print(f"python warm locate (10,000 x {dim} scores + expected-distance over {n} views): p50 {med(totals):.2f} ms, p99 {p99(totals):.2f} ms; "
          f"encode {med(enc):.2f} + search {med(search):.3f} + rerank {med(rerank):.3f} ms ({args.threads} threads)")
    colds = []
    for i in range(args.cold_runs):
        t = time.perf_counter()
        subprocess.run([sys.executable, __file__, args.model, "--threads", str(args.threads), "--one", DESCRIPTIONS[i % len(DESCRIPTIONS)]], check=True)
        colds.append((time.perf_counter() - t) * 1e3)
    print(f"python cold one-shot (interpreter start to answer): p50 {med(colds):.0f} ms over {args.cold_runs} runs")


if __name__ == "__main__":
    main()
