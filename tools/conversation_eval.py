#!/usr/bin/env python3
"""The conversation figures of the demo model on held-out buildings, with their controls.

Runs `vlloc eval` over one index and its queries.jsonl (from `vlloc synth
--dialogues-per-view 1 --negations-per-view 1`) and prints markdown tables:

- 3-turn dialogues, fused, against the same queries' first turn alone (`--first-turn-only`);
- negation queries with negation read, against the negated clause dropped (`--negation drop`)
  and embedded as written (`--negation literal`), with the target's median and mean rank;
- every kind of query: room accuracy@1 beside same room.

Standard library only; `make demo-conversation` runs it. Usage:
    tools/conversation_eval.py --vlloc target/release/vlloc --index I --queries Q.jsonl
"""
import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def evaluate(vlloc, index, queries, extra, workdir):
    """One `vlloc eval --json` over `queries`: its overall `none` row and per-query ranks."""
    per_query = Path(workdir) / "per-query.jsonl"
    cmd = [vlloc, "eval", "--index", index, "--queries", str(queries), "--rerank", "none",
           "--json", "-q", "--per-query", str(per_query), *extra]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    report = json.loads(done.stdout)
    row = report["modes"]["none"]
    ranks = [json.loads(line)["rank"] for line in per_query.read_text().splitlines()]
    return row, ranks


def paired_interval(a, b, draws=2000, seed=0):
    """95 % bootstrap interval (over queries, paired) of mean(1/a) - mean(1/b)."""
    import random
    rng = random.Random(seed)
    n = len(a)
    diffs = sorted(
        sum(1 / a[i] - 1 / b[i] for i in (rng.randrange(n) for _ in range(n))) / n
        for _ in range(draws))
    return diffs[int(0.025 * draws)], diffs[int(0.975 * draws)]


def sign_test(better, worse):
    """Two-sided exact sign test of `better` against `worse` (ties left out)."""
    import math
    n = better + worse
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(better, worse) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def subset(queries, keep, path):
    lines = [q for q in queries if keep(q)]
    path.write_text("".join(json.dumps(q) + "\n" for q in lines))
    return len(lines)


def pct(x):
    return f"{100 * x:.1f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vlloc", default="target/release/vlloc")
    ap.add_argument("--index", required=True)
    ap.add_argument("--queries", required=True)
    args = ap.parse_args()
    queries = [json.loads(line) for line in Path(args.queries).read_text().splitlines() if line]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dialogues = tmp / "dialogues3.jsonl"
        negations = tmp / "negations.jsonl"
        n3 = subset(queries, lambda q: q.get("kind") == "dialogue" and len(q["turns"]) == 3,
                    dialogues)
        nn = subset(queries, lambda q: q.get("kind") == "negation", negations)
        if not n3 or not nn:
            sys.exit(f"{args.queries}: needs 3-turn dialogue and negation queries "
                     "(vlloc synth --dialogues-per-view 1 --negations-per-view 1)")

        print(f"3-turn dialogue queries (n = {n3}), all-views protocol, no reranking\n")
        print("| turns used | hits@1 % | close % | same room % | room@1 % | error (m) | MRR |")
        print("|---|---|---|---|---|---|---|")
        rows = {}
        for name, extra in [("first turn only", ["--first-turn-only"]), ("all 3, fused", [])]:
            row, _ = evaluate(args.vlloc, args.index, dialogues, extra, tmp)
            rows[name] = row
            print(f"| {name} | {pct(row['hits_at_1'])} | {pct(row['close'])} | "
                  f"{pct(row['same_room'])} | {pct(row['room_accuracy'])} | "
                  f"{row['error_m']:.2f} | {row['mrr']:.3f} |")
        first, fused = rows["first turn only"], rows["all 3, fused"]
        print(f"\nhits@1 ratio {fused['hits_at_1'] / first['hits_at_1']:.2f}x, "
              f"error ratio {fused['error_m'] / first['error_m']:.2f}x\n")

        print(f"Negation queries (n = {nn}): a description plus \"there is no X\"\n")
        print("| negation | hits@1 % | MRR | median rank | mean rank | room@1 % |")
        print("|---|---|---|---|---|---|")
        ranks_of = {}
        for name, mode in [("read (vlloc)", "read"), ("clause dropped", "drop"),
                           ("embedded as written", "literal")]:
            row, ranks = evaluate(args.vlloc, args.index, negations, ["--negation", mode], tmp)
            ranks_of[mode] = ranks
            print(f"| {name} | {pct(row['hits_at_1'])} | {row['mrr']:.3f} | "
                  f"{statistics.median(ranks):g} | {statistics.mean(ranks):.2f} | "
                  f"{pct(row['room_accuracy'])} |")
        for control in ["drop", "literal"]:
            lo, hi = paired_interval(ranks_of["read"], ranks_of[control])
            better = sum(r < c for r, c in zip(ranks_of["read"], ranks_of[control]))
            worse = sum(r > c for r, c in zip(ranks_of["read"], ranks_of[control]))
            print(f"\nread - {control}: MRR difference 95 % interval [{lo:+.4f}, {hi:+.4f}] "
                  f"(bootstrap over queries, paired); target ranked better in {better} "
                  f"queries, worse in {worse} (sign test p = {sign_test(better, worse):.2g})")

        print("\nEvery query, by kind: room accuracy@1 beside same room\n")
        print("| kind | n | hits@1 % | same room % | room@1 % |")
        print("|---|---|---|---|---|")
        done = subprocess.run([args.vlloc, "eval", "--index", args.index, "--queries",
                               args.queries, "--rerank", "none", "--json", "-q"],
                              check=True, capture_output=True, text=True)
        report = json.loads(done.stdout)
        per_kind = [(kind, rows["none"]) for kind, rows in report["per_kind"].items()]
        for kind, row in [*per_kind, ("all", report["modes"]["none"])]:
            print(f"| {kind} | {row['n']} | {pct(row['hits_at_1'])} | "
                  f"{pct(row['same_room'])} | {pct(row['room_accuracy'])} |")


if __name__ == "__main__":
    main()
