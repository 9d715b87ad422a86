#!/usr/bin/env python3
"""What int8 costs the demo model in localisation, on held-out buildings, paired query by query.

For each held-out set (a `vlloc synth` dataset with an index of the fp32 model and one of the
int8 model), runs `vlloc eval --rerank none --per-query` on both and prints, per query kind
(single descriptions, dialogues, negations) and over all: hits@1 with fp32, with int8, the
difference in points with a 95 % bootstrap interval (paired: the same queries in every draw),
and how many queries int8 lost and won at rank 1.

Standard library only; `make demo-int8` runs it. Usage:
    tools/int8_eval.py --vlloc target/release/vlloc SET=QUERIES:FP32_INDEX:INT8_INDEX ...
"""
import argparse
import json
import random
import subprocess
import tempfile
from pathlib import Path

KINDS = ("single", "dialogue", "negation", "all")


def per_query(vlloc, index, queries, out):
    """{query id: record} of one `vlloc eval --rerank none --per-query`."""
    cmd = [vlloc, "eval", "--index", index, "--queries", queries, "--rerank", "none",
           "--json", "-q", "--per-query", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    records = [json.loads(line) for line in Path(out).read_text().splitlines()]
    return {r["id"]: r for r in records if r.get("mode", "none") == "none"}


def bootstrap(diffs, draws=2000, seed=0):
    """The 2.5th and 97.5th percentiles of the mean of `diffs` over resampled queries."""
    rng = random.Random(seed)
    n = len(diffs)
    means = sorted(sum(diffs[rng.randrange(n)] for _ in range(n)) / n for _ in range(draws))
    return means[int(0.025 * draws)], means[int(0.975 * draws) - 1]


def compare(fp32, int8):
    """One row per kind: (kind, n, fp32 hits@1 %, int8 hits@1 %, diff pts, lo, hi, lost, won)."""
    rows = []
    ids = sorted(set(fp32) & set(int8))
    for kind in KINDS:
        chosen = [i for i in ids if kind == "all" or fp32[i]["kind"] == kind]
        if not chosen:
            continue
        a = [1.0 if fp32[i]["rank"] == 1 else 0.0 for i in chosen]
        b = [1.0 if int8[i]["rank"] == 1 else 0.0 for i in chosen]
        diffs = [100 * (y - x) for x, y in zip(a, b)]
        lo, hi = bootstrap(diffs)
        rows.append((kind, len(chosen), 100 * sum(a) / len(a), 100 * sum(b) / len(b),
                     sum(diffs) / len(diffs), lo, hi,
                     sum(1 for x, y in zip(a, b) if x > y), sum(1 for x, y in zip(a, b) if y > x)))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vlloc", default="target/release/vlloc")
    ap.add_argument("sets", nargs="+", help="NAME=QUERIES:FP32_INDEX:INT8_INDEX")
    args = ap.parse_args(argv)
    print("| held-out set | queries | n | hits@1 fp32 % | hits@1 int8 % | int8 - fp32 (pts) [95 % CI] "
          "| lost / won |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for k, spec in enumerate(args.sets):
            name, _, rest = spec.partition("=")
            queries, fp32_index, int8_index = rest.split(":")
            fp32 = per_query(args.vlloc, fp32_index, queries, Path(tmp) / f"{k}-fp32.jsonl")
            int8 = per_query(args.vlloc, int8_index, queries, Path(tmp) / f"{k}-int8.jsonl")
            for kind, n, a, b, d, lo, hi, lost, won in compare(fp32, int8):
                print(f"| {name} | {kind} | {n} | {a:.2f} | {b:.2f} | {d:+.2f} [{lo:+.2f}, {hi:+.2f}] "
                      f"| {lost} / {won} |", flush=True)


if __name__ == "__main__":
    main()
