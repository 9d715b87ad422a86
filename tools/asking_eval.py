#!/usr/bin/env python3
"""The asking figures of the demo model on held-out buildings: vlloc's questions against
random questions and no questions, turn by turn, with bootstrap intervals.

Runs `vlloc eval --protocol ask:K --per-query` once over an index, its queries.jsonl and the
facts.jsonl beside it (from `vlloc synth`), and prints markdown tables:

- per turn 0..K and asker (vlloc's best question, a random one, none): hits@1, close,
  room accuracy@1 and the mean error, over every query and over single descriptions;
- hits@1 after K questions over turn 0, and best minus random, each with a 95 % bootstrap
  interval over queries (paired: the same queries in every draw).

Standard library only; `make demo-asking` runs it. Usage:
    tools/asking_eval.py --vlloc target/release/vlloc --index I --queries Q.jsonl [--k 3]
"""
import argparse
import json
import random
import subprocess
import tempfile
from collections import defaultdict
from pathlib import Path


def run_eval(vlloc, index, queries, k, workdir):
    """The report and the ask records of one `vlloc eval --protocol ask:K`."""
    per_query = Path(workdir) / "per-query.jsonl"
    cmd = [vlloc, "eval", "--index", index, "--queries", str(queries), "--protocol",
           f"ask:{k}", "--rerank", "none", "--json", "-q", "--per-query", str(per_query)]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    records = [json.loads(line) for line in per_query.read_text().splitlines()]
    return json.loads(done.stdout), [r for r in records if "asker" in r]


def by_query(records):
    """{(asker, turn): {query id: record}}."""
    out = defaultdict(dict)
    for r in records:
        out[(r["asker"], r["turn"])][r["id"]] = r
    return out


def hit(r):
    return 1.0 if r["rank"] == 1 else 0.0


def bootstrap(ids, statistic, draws=2000, seed=0):
    """95 % interval of `statistic(sample of ids)` over resamples of the queries."""
    rng = random.Random(seed)
    values = sorted(statistic([ids[rng.randrange(len(ids))] for _ in ids])
                    for _ in range(draws))
    return values[int(0.025 * draws)], values[int(0.975 * draws)]


def mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else float("nan")


def table(turns, ids, k, title):
    print(f"\n{title} (n = {len(ids)}), all-views protocol, no reranking\n")
    print("| asker | turn | hits@1 % | close % | room@1 % | error (m) |")
    print("|---|---|---|---|---|---|")
    for asker in ["none", "random", "best"]:
        for turn in range(k + 1):
            if turn == 0 and asker != "none":
                continue
            rows = [turns[(asker, turn)][i] for i in ids]
            room = [r["room_hit"] for r in rows if r["room_hit"] is not None]
            errors = [r["distance"] for r in rows if r["distance"] is not None]
            close = [1.0 if r["distance"] is not None and r["distance"] < 3.0 else 0.0
                     for r in rows]
            name = {"none": "no question", "random": "random questions",
                    "best": "vlloc's questions"}[asker]
            print(f"| {name} | {turn} | {100 * mean(map(hit, rows)):.1f} | "
                  f"{100 * mean(close):.1f} | {100 * mean(room):.1f} | {mean(errors):.2f} |")
    best = lambda sample: mean(hit(turns[("best", k)][i]) for i in sample)
    first = lambda sample: mean(hit(turns[("none", 0)][i]) for i in sample)
    rand = lambda sample: mean(hit(turns[("random", k)][i]) for i in sample)
    ratio = lambda sample: best(sample) / max(first(sample), 1e-12)
    diff = lambda sample: best(sample) - rand(sample)
    if first(ids) > 0:
        lo, hi = bootstrap(ids, ratio)
        print(f"\nhits@1 after {k} of vlloc's questions / turn 0: {ratio(ids):.2f}x "
              f"(95 % interval {lo:.2f}x to {hi:.2f}x)")
    else:
        print("\nturn 0 has no hit: no ratio")
    lo, hi = bootstrap(ids, diff)
    print(f"hits@1 after {k} questions, vlloc's minus random: {100 * diff(ids):+.1f} points "
          f"(95 % interval {100 * lo:+.1f} to {100 * hi:+.1f}, bootstrap over queries, paired)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vlloc", default="target/release/vlloc")
    ap.add_argument("--index", required=True)
    ap.add_argument("--queries", required=True)
    ap.add_argument("--k", type=int, default=3)
    args = ap.parse_args()
    kinds = {}
    for line in Path(args.queries).read_text().splitlines():
        if line:
            q = json.loads(line)
            kinds[q["id"]] = q.get("kind", "single")
    with tempfile.TemporaryDirectory() as tmp:
        report, records = run_eval(args.vlloc, args.index, args.queries, args.k, tmp)
    turns = by_query(records)
    ids = sorted(turns[("none", 0)])
    left_out = report["asking"]["without_facts"]
    print(f"ask:{args.k}: a simulated person answers from facts.jsonl "
          f"({left_out} queries left out: no facts for their target)")
    table(turns, ids, args.k, "Every query")
    for kind in ["single", "dialogue", "negation"]:
        of_kind = [i for i in ids if kinds.get(i) == kind]
        if of_kind:
            table(turns, of_kind, args.k, f"{kind.capitalize()} queries")


if __name__ == "__main__":
    main()
