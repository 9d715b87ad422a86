#!/usr/bin/env python3
"""vlloc against its Python baselines in paired rounds: which is faster, with a confidence interval.

    python3 tools/bench_paired.py MODEL_DIR [--rounds 12] [--backends ort,torch,faiss]
        [--probes text/p50,vision/batch8,...] [--threads 2] [--quick] [--data DIR] [--json OUT]
        [--vlloc target/release/vlloc] [--python .venv/bin/python] [--int8 INT8_MODEL_DIR]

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

The command-line probes time whole processes, spawn to exit: `locate/cold` is a one-shot `vlloc
locate --scan` against the one-shot onnxruntime script (a fresh interpreter: tokenizers +
onnxruntime + numpy); `locate/warm-cli` (`vlloc locate --warm`, its warm process running) and
`locate/server` (`vlloc locate --server URL`, a `vlloc serve` running) are vlloc's alone, so each
is paired with the baseline's `locate/cold` of the same round (AGAINST), and warm-cli with server
(and with the in-process `locate/warm-scan`, when asked) as the median of the rounds' differences
in ms, with its sign-test interval (DIFFERENCES).
Asking for either asks for `locate/cold` too. Then the issue's goals (GOALS): met when the whole
interval meets the goal, "not met" when none of it does, else "unclear".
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
# Probes only vlloc answers (src/bench/probes.rs), each paired with a baseline's figure of another
# probe in the same round: the warm paths of the command line against the one-shot script.
AGAINST = {"locate/warm-cli": "locate/cold", "locate/server": "locate/cold"}
ALL_PROBES = PROBES + [p for p in AGAINST if p not in PROBES]
# Pairs of vlloc's own probes compared as the median of the rounds' differences (first - second):
# the warm process against serve, and what the process start and the socket add to a warm locate.
DIFFERENCES = [("locate/warm-cli", "locate/server"), ("locate/warm-cli", "locate/warm-scan")]
# Pairs of vlloc's own rate probes compared as the median of the rounds' ratios (first / second):
# the index pipeline (decoding and preprocessing included) as a share of the encoder alone.
SHARES = [("index/pipeline", "vision/batch8")]
# The goals of issue 17, checked on the intervals: (kind, probe, backend or second probe, bound,
# what). "fraction": vlloc's time at most `bound` times the baseline's; "difference": vlloc's
# first probe at most `bound` ms slower than its second; "share": vlloc's first rate at least
# `bound` times its second.
GOALS = [
    ("fraction", "locate/cold", "ort", 0.35, "one-shot `vlloc locate --scan` at most 0.35x the one-shot script's time"),
    ("fraction", "locate/warm-cli", "ort", 0.06, "`vlloc locate --warm` at most 0.06x the one-shot script's time"),
    ("difference", "locate/warm-cli", "locate/server", 10.0, "`vlloc locate --warm` within 10 ms of `vlloc serve`'s "
     "answer (`locate --server`)"),
    ("share", "index/pipeline", "vision/batch8", 0.95, "the index pipeline at least 0.95x the encoder alone at "
     "batch 8"),
]
# Which probes each baseline answers (faiss: search only; torch's one-shot, about 7 s a run, is make bench's).
BACKEND_PROBES = {"ort": set(PROBES), "torch": set(PROBES) - {"locate/cold"}, "faiss": {"search/10k", "search/1M"}}
BACKEND_LABEL = {"ort": "onnxruntime+numpy", "torch": "transformers-torch", "faiss": "faiss IndexFlatIP"}
# With --int8 DIR: a second `vlloc bench --serve` on the int8 model answers the encoder probes, and
# each round gives int8's speed-up over vlloc's fp32 figure of the same round (> 1: int8 faster).
INT8_PROBES = ["text/p50", "vision/batch1", "vision/batch8", "vision/batch32", "index/pipeline"]
INT8_TEXT_GOAL = 2.5  # issue 17: int8 text encode at least 2.5x fp32's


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
    """Per (probe, backend): medians of both sides, the ratio's median and interval, wins, verdict.
    A probe of AGAINST is paired with the backend's figures of its AGAINST probe, round by round."""
    rows = []
    for probe, per_party in results.items():
        if "vlloc" not in per_party:
            continue
        v = per_party["vlloc"]["values"]
        unit = per_party["vlloc"]["unit"]
        against = AGAINST.get(probe, probe)
        for b in backends:
            theirs = results.get(against, {}).get(b)
            if theirs is None:
                continue
            if theirs["unit"] != unit:
                raise ValueError(f"{probe} in {unit} against {b}'s {against} in {theirs['unit']}")
            o = theirs["values"]
            ratios = [ratio(unit, a, c) for a, c in zip(v, o)]
            lo, hi, achieved = median_interval(ratios, confidence)
            rows.append({
                "probe": probe, "against": against, "unit": unit, "backend": b, "rounds": len(ratios),
                "vlloc": median(v), "other": median(o),
                "vlloc_spread": max(v) / min(v) if min(v) > 0 else float("inf"),
                "ratio": median(ratios), "low": lo, "high": hi, "confidence": achieved,
                "wins": sum(r > 1 for r in ratios), "verdict": verdict(lo, hi, achieved, confidence),
            })
    return rows


def differences(results: dict, confidence: float) -> list[dict]:
    """Per pair of DIFFERENCES that both ran: vlloc's medians of each, and the median of the rounds'
    differences (first - second, in the probes' unit) with its sign-test interval."""
    rows = []
    for first, second in DIFFERENCES:
        a, b = (results.get(p, {}).get("vlloc") for p in (first, second))
        if a is None or b is None:
            continue
        if a["unit"] != b["unit"]:
            raise ValueError(f"{first} in {a['unit']} against {second} in {b['unit']}")
        diffs = [x - y for x, y in zip(a["values"], b["values"])]
        lo, hi, achieved = median_interval(diffs, confidence)
        rows.append({"probe": first, "minus": second, "unit": a["unit"], "rounds": len(diffs),
                     "first": median(a["values"]), "second": median(b["values"]),
                     "difference": median(diffs), "low": lo, "high": hi, "confidence": achieved})
    return rows


def shares(results: dict, confidence: float) -> list[dict]:
    """Per pair of SHARES that both ran: vlloc's medians of each, and the median of the rounds'
    ratios (first / second) with its sign-test interval."""
    rows = []
    for first, second in SHARES:
        a, b = (results.get(p, {}).get("vlloc") for p in (first, second))
        if a is None or b is None:
            continue
        ratios = [x / y for x, y in zip(a["values"], b["values"])]
        lo, hi, achieved = median_interval(ratios, confidence)
        rows.append({"probe": first, "over": second, "units": [a["unit"], b["unit"]], "rounds": len(ratios),
                     "first": median(a["values"]), "second": median(b["values"]),
                     "ratio": median(ratios), "low": lo, "high": hi, "confidence": achieved})
    return rows


def goals(summary: list[dict], diffs: list[dict], confidence: float, shared: list[dict] = ()) -> list[dict]:
    """The GOALS that were measured: the figure, its interval, and "met" (all of the interval meets
    the goal), "not met" (none of it does), "unclear" or "too few rounds"."""
    out = []
    for kind, probe, other, bound, what in GOALS:
        if kind == "share":
            row = next((r for r in shared if r["probe"] == probe and r["over"] == other), None)
            if row is None:
                continue
            value, lo, hi = row["ratio"], row["low"], row["high"]
            # An "at least" goal: met when the whole interval is at or above the bound.
            status = ("too few rounds" if row["confidence"] < confidence else
                      "met" if lo >= bound else "not met" if hi < bound else "unclear")
            out.append({"goal": what, "kind": kind, "probe": probe, "other": other, "bound": bound, "unit": "x",
                        "value": value, "low": lo, "high": hi, "rounds": row["rounds"], "status": status})
            continue
        if kind == "fraction":
            row = next((r for r in summary if r["probe"] == probe and r["backend"] == other), None)
            if row is None:
                continue
            # vlloc's time over theirs: the inverse of the table's ratio (theirs over vlloc's).
            value, lo, hi = 1 / row["ratio"], 1 / row["high"], 1 / row["low"]
            unit = "x"
        else:
            row = next((r for r in diffs if r["probe"] == probe and r["minus"] == other), None)
            if row is None:
                continue
            value, lo, hi, unit = row["difference"], row["low"], row["high"], " " + row["unit"]
        status = ("too few rounds" if row["confidence"] < confidence else
                  "met" if hi <= bound else "not met" if lo > bound else "unclear")
        out.append({"goal": what, "kind": kind, "probe": probe, "other": other, "bound": bound, "unit": unit,
                    "value": value, "low": lo, "high": hi, "rounds": row["rounds"], "status": status})
    return out


def int8_rows(results: dict, confidence: float) -> list[dict]:
    """Per encoder probe both models ran: fp32's and int8's medians, int8's speed-up over fp32 round
    by round (its median and sign-test interval), and for text/p50 whether the goal is met."""
    rows = []
    for probe in INT8_PROBES:
        fp32, int8 = (results.get(probe, {}).get(k) for k in ("vlloc", "int8"))
        if fp32 is None or int8 is None:
            continue
        speedups = [ratio(fp32["unit"], q, f) for f, q in zip(fp32["values"], int8["values"])]
        lo, hi, achieved = median_interval(speedups, confidence)
        goal = ""
        if probe == "text/p50":
            goal = ("too few rounds" if achieved < confidence else "met" if lo >= INT8_TEXT_GOAL else
                    "not met" if hi < INT8_TEXT_GOAL else "unclear")
        rows.append({"probe": probe, "unit": fp32["unit"], "fp32": median(fp32["values"]),
                     "int8": median(int8["values"]), "speedup": median(speedups), "low": lo, "high": hi,
                     "rounds": len(speedups), "goal": goal})
    return rows


def int8_table(rows: list[dict], model: Path) -> str:
    out = [f"int8 against fp32, both vlloc, paired ({model}; speed-up > 1: int8 faster)",
           f"{'probe':<17} {'unit':<10} {'fp32':>9} {'int8':>9} {'speed-up':>9} interval"]
    for r in rows:
        fmt = (lambda x: f"{x:,.1f}") if r["unit"] != "ms" else (lambda x: f"{x:.2f}")
        goal = f"  goal >= {INT8_TEXT_GOAL}x: {r['goal']}" if r["goal"] else ""
        out.append(f"{r['probe']:<17} {r['unit']:<10} {fmt(r['fp32']):>9} {fmt(r['int8']):>9} "
                   f"{r['speedup']:>8.2f}x [{r['low']:.2f}, {r['high']:.2f}] over {r['rounds']} rounds{goal}")
    return "\n".join(out)


def goals_table(rows: list[dict], diffs: list[dict], shared: list[dict] = ()) -> str:
    out = []
    for r in shared:
        out.append(f"{r['probe']} / {r['over']}: {r['ratio']:.3f}x [{r['low']:.3f}, {r['high']:.3f}] over "
                   f"{r['rounds']} rounds (medians {r['first']:.2f} {r['units'][0]} and {r['second']:.2f} "
                   f"{r['units'][1]})")
    for d in diffs:
        out.append(f"{d['probe']} - {d['minus']}: {d['difference']:+.2f} {d['unit']} "
                   f"[{d['low']:+.2f}, {d['high']:+.2f}] over {d['rounds']} rounds "
                   f"(medians {d['first']:.2f} and {d['second']:.2f} {d['unit']})")
    for g in rows:
        fmt = (lambda x: f"{x:.3f}") if g["kind"] in ("fraction", "share") else (lambda x: f"{x:+.2f}")
        how_far = ""
        if g["status"] == "not met" and g["kind"] in ("fraction", "share"):
            how_far = f"; {g['value'] / g['bound']:.2f}x the goal"
        elif g["status"] == "not met":
            how_far = f"; {g['value'] - g['bound']:+.2f}{g['unit']} beyond it"
        out.append(f"goal: {g['goal']}: {fmt(g['value'])}{g['unit']} [{fmt(g['low'])}, {fmt(g['high'])}] "
                   f"(bound {g['bound']:g}{g['unit']}): {g['status']}{how_far}")
    return "\n".join(out)


def with_baseline_probes(probes: list[str]) -> list[str]:
    """`probes` with each AGAINST probe's baseline probe asked too (just before it, if missing)."""
    out: list[str] = []
    for p in probes:
        if p in AGAINST and AGAINST[p] not in probes and AGAINST[p] not in out:
            out.append(AGAINST[p])
        if p not in out:
            out.append(p)
    return out


def table(rows: list[dict], header: str) -> str:
    out = [header,
           f"{'probe':<17} {'unit':<10} {'vlloc':>9} {'baseline':<31} {'theirs':>9} {'ratio':>7} "
           f"{'interval':<15} {'wins':>6}  verdict   (vlloc's own spread over the rounds)"]
    for r in rows:
        fmt = (lambda x: f"{x:,.1f}") if r["unit"] != "ms" else (lambda x: f"{x:.2f}")
        label = BACKEND_LABEL[r["backend"]] + ("" if r.get("against", r["probe"]) == r["probe"] else f" {r['against']}")
        out.append(f"{r['probe']:<17} {r['unit']:<10} {fmt(r['vlloc']):>9} {label:<31} "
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
    ap.add_argument("--probes", default=",".join(ALL_PROBES))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="the smaller stores of --quick (200,000-row big store)")
    ap.add_argument("--data", type=Path, help="dataset whose buildings both sides' stores take (vlloc bench --data)")
    ap.add_argument("--gap", type=float, default=0.3, help="idle seconds between two calls")
    ap.add_argument("--confidence", type=float, default=0.9)
    ap.add_argument("--vlloc", type=Path, default=ROOT / "target" / "release" / "vlloc")
    ap.add_argument("--python", type=Path, default=ROOT / ".venv" / "bin" / "python")
    ap.add_argument("--json", type=Path, help="also write every round's figures and the summary here")
    ap.add_argument("--int8", type=Path, help="an int8 copy of MODEL (tools/quantize_model.py): its encoder "
                    "probes beside fp32's")
    args = ap.parse_args()
    backends = [b for b in args.backends.split(",") if b]
    probes = with_baseline_probes([p for p in args.probes.split(",") if p])
    for b in backends:
        if b not in BACKEND_PROBES:
            ap.error(f"unknown backend {b!r}: expected some of {', '.join(BACKEND_PROBES)}")
    for p in probes:
        if p not in ALL_PROBES:
            ap.error(f"unknown probe {p!r}: expected some of {', '.join(ALL_PROBES)}")
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    if not args.vlloc.is_file():
        ap.error(f"{args.vlloc}: no vlloc binary (cargo build --release)")
    common = (["--threads", str(args.threads)] + (["--quick"] if args.quick else [])
              + (["--data", str(args.data)] if args.data else []))
    parties = {"vlloc": Party("vlloc", [str(args.vlloc), "bench", "--serve", "--model", str(args.model)] + common)}
    try:
        if args.int8:
            parties["int8"] = Party("int8", [str(args.vlloc), "bench", "--serve", "--model", str(args.int8)] + common)
        for b in backends:
            parties[b] = Party(b, [str(args.python), str(ROOT / "tools" / "bench_python.py"), str(args.model),
                                   "--serve", "--backends", b] + common)
        results: dict = {p: {} for p in probes}
        started = time.time()
        for r in range(args.rounds + 1):
            for p in probes:
                names = ["vlloc"] + [b for b in backends if p in PROBES and p in BACKEND_PROBES[b]]
                if args.int8 and p in INT8_PROBES:
                    names.append("int8")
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
    diffs = differences(results, args.confidence)
    shared = shares(results, args.confidence)
    met = goals(summary, diffs, args.confidence, shared)
    header = (f"vlloc vs Python baselines, paired ({args.model}, {args.threads} threads, {args.rounds} rounds after a "
              f"warm-up; ratio > 1: vlloc faster; interval: {args.confidence:.0%} sign-test interval of the median "
              f"ratio)")
    print(table(summary, header))
    if diffs or met or shared:
        print(goals_table(met, diffs, shared))
    quantised = int8_rows(results, args.confidence)
    if quantised:
        print(int8_table(quantised, args.int8))
    if args.json:
        args.json.write_text(json.dumps({"model": str(args.model), "threads": args.threads, "quick": args.quick,
                                         "rounds": args.rounds, "gap_s": args.gap, "results": results,
                                         "summary": summary, "differences": diffs, "shares": shared,
                                         "goals": met, "int8": quantised},
                                        indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
