#!/usr/bin/env python3
"""vlloc against its Python baselines in paired rounds: which is faster, with a confidence interval.

    python3 tools/bench_paired.py MODEL_DIR [--rounds 12] [--backends ort,torch,faiss]
        [--probes text/p50,vision/batch8,...] [--threads 2] [--quick] [--data DIR] [--json OUT]
        [--vlloc target/release/vlloc] [--python .venv/bin/python]

Why: on a shared VM the speed drifts by 20-40 % over minutes. `make bench` runs whole sections
minutes apart, so its ratios move with the machine as much as with the programs. Here every party
(`vlloc bench --serve`, and `tools/bench_python.py --serve --backends B` for each backend) is started
once and stays loaded; each round asks every party in turn for the same short probe (a second or
two of work; src/bench/probes.rs PROBE_SIZES), in orders that change from round to round so
that each party comes right after each other one equally often (a Williams design; a rotation
of three parties always put vlloc right after torch, and ort after vlloc), with
--gap seconds of idle between calls (so no party's spinning worker threads overlap the next
party's run). The two figures of a pair are thus seconds apart, and a round's ratio is little
moved by the drift.

Report: per probe and baseline, the median of the rounds' ratios (oriented so that > 1 means vlloc
is faster: other/vlloc for ms, vlloc/other for rates), a distribution-free confidence interval of
that median (order statistics of the ratios, the binomial sign-test interval, --confidence), how
many rounds vlloc won, and a verdict: "ahead" (the interval is above 1), "behind" (below 1),
"even" (it holds 1), or "too few rounds" (fewer than 5 rounds for a 90 % interval). The first
round of every probe is a warm-up, left out. Standard library only.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
from bench_python import PROBES  # noqa: E402 (the probe names both servers answer; stdlib-only import)
# Which probes each baseline answers (faiss: search only).
BACKEND_PROBES = {"ort": set(PROBES), "torch": set(PROBES), "faiss": {"search/10k", "search/1M"}}
BACKEND_LABEL = {"ort": "onnxruntime+numpy", "torch": "transformers-torch", "faiss": "faiss IndexFlatIP"}


class Party:
    """One serving process: a probe name in, one JSON answer out."""

    def __init__(self, name: str, argv: list[str]):
        self.name = name
        self.argv = argv
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        except OSError as e:
            raise SystemExit(f"bench_paired: cannot start {name} ({' '.join(argv)}): {e}") from e

    def ask(self, probe: str) -> dict:
        try:
            self.proc.stdin.write(probe + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        except BrokenPipeError:
            line = ""
        if not line:
            try:
                self.proc.wait(timeout=10)  # for its exit status
            except subprocess.TimeoutExpired:
                pass
        if not line:
            raise SystemExit(f"bench_paired: {self.name} ({' '.join(self.argv)}) stopped "
                             f"(exit status {self.proc.poll()}) before answering {probe}")
        answer = json.loads(line)
        if "error" in answer:
            raise SystemExit(f"bench_paired: {self.name} could not measure {probe}: {answer['error']}")
        return answer

    def close(self):
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def median(v: list[float]) -> float:
    s = sorted(v)
    n = len(s)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2


def median_interval(values: list[float], confidence: float) -> tuple[float, float, float]:
    """(lower, upper, achieved confidence): the sign-test interval of the median.

    With n values sorted, [x(k), x(n+1-k)] (1-based) holds the median with probability
    1 - 2 P(Bin(n, 1/2) < k); k is the largest for which that is at least `confidence`. With too
    few values for the confidence asked, the whole range and the confidence it has."""
    s = sorted(values)
    n = len(s)
    if n == 0:
        raise ValueError("no values")
    cdf, below = [], 0.0  # cdf[j] = P(Bin(n, 1/2) <= j)
    for j in range(n + 1):
        below += math.comb(n, j) / 2 ** n
        cdf.append(below)
    best = (s[0], s[-1], 1 - 2 / 2 ** n)
    for k in range(1, n // 2 + 1):
        achieved = 1 - 2 * (cdf[k - 1] if k >= 1 else 0.0)
        if achieved >= confidence:
            best = (s[k - 1], s[n - k], achieved)
        else:
            break
    return best


def ratio(unit: str, vlloc: float, other: float) -> float:
    """> 1 when vlloc is faster: other/vlloc for times, vlloc/other for rates."""
    return other / vlloc if unit == "ms" else vlloc / other


def verdict(lo: float, hi: float, achieved: float, confidence: float) -> str:
    if achieved < confidence:
        return "too few rounds"
    return "ahead" if lo > 1 else "behind" if hi < 1 else "even"


def summarise(results: dict, backends: list[str], confidence: float) -> list[dict]:
    """Per (probe, backend): medians of both sides, the ratio's median and interval, wins, verdict."""
    rows = []
    for probe, per_party in results.items():
        v = per_party["vlloc"]["values"]
        unit = per_party["vlloc"]["unit"]
        for b in backends:
            if b not in per_party:
                continue
            o = per_party[b]["values"]
            ratios = [ratio(unit, a, c) for a, c in zip(v, o)]
            lo, hi, achieved = median_interval(ratios, confidence)
            rows.append({
                "probe": probe, "unit": unit, "backend": b, "rounds": len(ratios),
                "vlloc": median(v), "other": median(o),
                "vlloc_spread": max(v) / min(v) if min(v) > 0 else float("inf"),
                "ratio": median(ratios), "low": lo, "high": hi, "confidence": achieved,
                "wins": sum(r > 1 for r in ratios), "verdict": verdict(lo, hi, achieved, confidence),
            })
    return rows


def table(rows: list[dict], header: str) -> str:
    out = [header,
           f"{'probe':<17} {'unit':<10} {'vlloc':>9} {'baseline':<19} {'theirs':>9} {'ratio':>7} "
           f"{'interval':<15} {'wins':>6}  verdict   (vlloc's own spread over the rounds)"]
    for r in rows:
        fmt = (lambda x: f"{x:,.1f}") if r["unit"] != "ms" else (lambda x: f"{x:.2f}")
        out.append(f"{r['probe']:<17} {r['unit']:<10} {fmt(r['vlloc']):>9} {BACKEND_LABEL[r['backend']]:<19} "
                   f"{fmt(r['other']):>9} {r['ratio']:>6.2f}x [{r['low']:.2f}, {r['high']:.2f}]  "
                   f"{r['wins']:>2}/{r['rounds']:<3}  {r['verdict']:<8}  ({r['vlloc_spread']:.2f}x)")
    return "\n".join(out)


def call_orders(names: list[str]) -> list[list[str]]:
    """One cycle of call orders: a Williams design. Over the cycle every party takes every place
    once (twice for an odd number of parties) and comes right after every other party equally
    often, in n orders for n parties (2n when n is odd). A rotation does not balance the second:
    of three parties, each always comes right after the same one."""
    n = len(names)
    first, low, high = [0], 1, n - 1
    while len(first) < n:
        first.append(low)
        low += 1
        if len(first) < n:
            first.append(high)
            high -= 1
    rows = [[(x + i) % n for x in first] for i in range(n)]
    if n % 2 == 1:
        rows += [row[::-1] for row in rows]
    return [[names[x] for x in row] for row in rows]


def call_order(names: list[str], round_no: int) -> list[str]:
    """The parties' order in round `round_no`: the orders of `call_orders` in turn."""
    orders = call_orders(names)
    return orders[round_no % len(orders)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("--rounds", type=int, default=12, help="timed rounds (after one warm-up round)")
    ap.add_argument("--backends", default="ort,torch,faiss")
    ap.add_argument("--probes", default=",".join(PROBES))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="the smaller stores of --quick (200,000-row big store)")
    ap.add_argument("--data", type=Path, help="dataset whose buildings both sides' stores take (vlloc bench --data)")
    ap.add_argument("--gap", type=float, default=0.3, help="idle seconds between two calls")
    ap.add_argument("--confidence", type=float, default=0.9)
    ap.add_argument("--vlloc", type=Path, default=ROOT / "target" / "release" / "vlloc")
    ap.add_argument("--python", type=Path, default=ROOT / ".venv" / "bin" / "python")
    ap.add_argument("--json", type=Path, help="also write every round's figures and the summary here")
    args = ap.parse_args()
    backends = [b for b in args.backends.split(",") if b]
    probes = [p for p in args.probes.split(",") if p]
    for b in backends:
        if b not in BACKEND_PROBES:
            ap.error(f"unknown backend {b!r}: expected some of {', '.join(BACKEND_PROBES)}")
    for p in probes:
        if p not in PROBES:
            ap.error(f"unknown probe {p!r}: expected some of {', '.join(PROBES)}")
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    if not args.vlloc.is_file():
        ap.error(f"{args.vlloc}: no vlloc binary (cargo build --release)")
    common = (["--threads", str(args.threads)] + (["--quick"] if args.quick else [])
              + (["--data", str(args.data)] if args.data else []))
    parties = {"vlloc": Party("vlloc", [str(args.vlloc), "bench", "--serve", "--model", str(args.model)] + common)}
    try:
        for b in backends:
            parties[b] = Party(b, [str(args.python), str(ROOT / "tools" / "bench_python.py"), str(args.model),
                                   "--serve", "--backends", b] + common)
        results: dict = {p: {} for p in probes}
        started = time.time()
        for r in range(args.rounds + 1):
            for p in probes:
                names = ["vlloc"] + [b for b in backends if p in BACKEND_PROBES[b]]
                for name in call_order(names, r):
                    answer = parties[name].ask(p)
                    if r > 0:  # round 0 builds and warms up
                        cell = results[p].setdefault(name, {"unit": answer["unit"], "values": []})
                        cell["values"].append(answer["value"])
                    time.sleep(args.gap)
            if r > 0:
                print(f"bench_paired: round {r}/{args.rounds} done ({time.time() - started:.0f} s)", file=sys.stderr,
                      flush=True)
    finally:
        for party in parties.values():
            party.close()
    summary = summarise(results, backends, args.confidence)
    header = (f"vlloc vs Python baselines, paired ({args.model}, {args.threads} threads, {args.rounds} rounds after a "
              f"warm-up; ratio > 1: vlloc faster; interval: {args.confidence:.0%} sign-test interval of the median "
              f"ratio)")
    print(table(summary, header))
    if args.json:
        args.json.write_text(json.dumps({"model": str(args.model), "threads": args.threads, "quick": args.quick,
                                         "rounds": args.rounds, "gap_s": args.gap, "results": results,
                                         "summary": summary}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
