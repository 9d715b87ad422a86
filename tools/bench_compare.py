#!/usr/bin/env python3
"""vlloc bench beside its Python baselines: one table from two JSON files.

    python3 tools/bench_compare.py VLLOC_JSON PYTHON_JSON [VLLOC_JSON PYTHON_JSON ...]

VLLOC_JSON is `vlloc bench --json`, PYTHON_JSON `tools/bench_python.py --json`. Several pairs are
rounds run one after the other (vlloc, python, vlloc, python, ...): each cell is then the median
of that cell over the rounds, and the ratio is of the medians, so that a burst of load on the
machine during one side's run moves a ratio less. Columns: the
measurement, vlloc, onnxruntime-python (tokenizers + onnxruntime + numpy; numpy for search),
transformers-torch, faiss, then vlloc's ratio to each, oriented so that > 1 means vlloc is better
(faster): other/vlloc for latencies (ms), vlloc/other for rates. "-" where a side lacks the row.
Rows are matched by what they measure (section and name patterns), not by exact names, so that
small wording changes on either side do not lose them. Standard library only.
"""

from __future__ import annotations

import json
import re
import sys

# (key, label, unit of the table); the order of the table.
MEASURES = [
    ("text/p50", "text encode, one description, p50", "ms"),
    ("text/p90", "text encode, one description, p90", "ms"),
    ("text/p99", "text encode, one description, p99", "ms"),
    ("vision/batch1", "vision encoder, batch 1", "images/s"),
    ("vision/batch8", "vision encoder, batch 8", "images/s"),
    ("vision/batch32", "vision encoder, batch 32", "images/s"),
    ("index/encoder", "index: vision encoder alone, batch 8", "images/s"),
    ("index/pipeline", "index: JPEG to stored vector, end to end", "views/s"),
    ("search/10k", "search top-10, ~10k views, 1 query", "queries/s"),
    ("search/10k, batch 32", "search top-10, ~10k views, batch 32", "queries/s"),
    ("search/1M", "search top-10, big store, 1 query", "queries/s"),
    ("search/1M, batch 32", "search top-10, big store, batch 32", "queries/s"),
    ("locate/warm-scan", "locate warm, one scan + rerank, p50", "ms"),
    ("locate/warm-all", "locate warm, all scans, p50", "ms"),
    ("locate/cold", "locate cold one-shot, p50", "ms"),
]
COLUMNS = [("ort", "ort-python"), ("torch", "torch"), ("faiss", "faiss")]
BACKEND_COLUMN = {"ort": "ort", "numpy": "ort", "onnxruntime": "ort", "torch": "torch", "faiss": "faiss"}


def classify(row: dict) -> list[tuple[str, float, str]]:
    """(key, value in the table's unit, size note) for one row; several for vlloc's text row."""
    section, name, unit, value = row.get("section", ""), row.get("name", ""), row.get("unit", ""), row["value"]
    detail = row.get("detail", "")
    batch = re.search(r"batch (\d+)", name)
    out = []
    if section == "text":
        for q in ("p50", "p90", "p99"):
            if f"({q})" in name:
                out.append((f"text/{q}", value, ""))
                if q == "p50" and "key" not in row:  # vlloc bench keeps p90 / p99 in the detail
                    for q2 in ("p90", "p99"):
                        m = re.search(rf"{q2} ([0-9.]+) ms", detail)
                        if m:
                            out.append((f"text/{q2}", float(m.group(1)), ""))
    elif section == "vision" and batch:
        out.append((f"vision/batch{batch.group(1)}", value, ""))
    elif section == "index":
        if "pipeline" in name:
            out.append(("index/pipeline", value, ""))
        elif "encoder alone" in name:
            out.append(("index/encoder", value, ""))
    elif section == "search":
        # vlloc bench's read-bound, share-of-bound and HNSW rows have no Python counterpart.
        if "read bound" in name or name.startswith("HNSW"):
            return out
        suffix = f", batch {batch.group(1)}" if batch else ""
        m = re.search(r"(\d+) rows x (\d+)", name)
        v = re.search(r"\((\d+) views\)", name)
        if m and not name.rstrip().endswith("f16"):
            rows, dim = int(m.group(1)), int(m.group(2))
            qps = value * 1e9 / (rows * dim * 4) if unit == "GB/s" else value
            out.append(("search/1M" + suffix, qps, f"{rows} rows x {dim}"))
        elif v and unit == "queries/s":
            out.append(("search/10k" + suffix, value, f"{v.group(1)} views"))
    elif section == "locate":
        if name.startswith("warm") and "--scan" in name:
            out.append(("locate/warm-scan", value, ""))
        elif name.startswith("warm") and "all scans" in name:
            out.append(("locate/warm-all", value, ""))
        elif name.startswith("cold"):
            out.append(("locate/cold", value, ""))
    return out


def load(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise SystemExit(f"bench_compare: {path}: {e}")


def fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if v >= 1000:
        return f"{v:,.0f}"
    if v >= 100:
        return f"{v:.1f}"
    return f"{v:.2f}" if v >= 1 else f"{v:.3f}"


def median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2


def main(argv: list[str]) -> int:
    if len(argv) < 3 or len(argv) % 2 == 0 or argv[1] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if len(argv) == 2 and argv[1] in ("-h", "--help") else 2
    rounds = [(load(argv[i]), load(argv[i + 1])) for i in range(1, len(argv), 2)]
    vl, py = rounds[0]
    # key -> column -> one value per round (the first matching row of each round's file).
    samples: dict[str, dict[str, list[float]]] = {}
    sizes: dict[str, dict[str, str]] = {}
    for vl_round, py_round in rounds:
        seen: dict[str, dict[str, float]] = {}
        for row in vl_round.get("rows", []):
            for key, value, size in classify(row):
                seen.setdefault(key, {}).setdefault("vlloc", value)
                if size:
                    sizes.setdefault(key, {})["vlloc"] = size
        for row in py_round.get("rows", []):
            col = BACKEND_COLUMN.get(row.get("backend", ""))
            if col is None:
                continue
            for key, value, size in classify(row):
                seen.setdefault(key, {}).setdefault(col, value)
                if size:
                    sizes.setdefault(key, {})[col] = size
        for key, cells in seen.items():
            for col, value in cells.items():
                samples.setdefault(key, {}).setdefault(col, []).append(value)
    table = {key: {col: median(v) for col, v in cells.items()} for key, cells in samples.items()}

    notes = []
    if vl.get("threads") != py.get("threads"):
        notes.append(f"threads differ: vlloc {vl.get('threads')}, python {py.get('threads')}")
    if "quick" in py and "quick" in vl and vl["quick"] != py["quick"]:
        notes.append(f"--quick differs: vlloc {vl['quick']}, python {py['quick']}")
    head = ["measurement", "unit", "vlloc"] + [c[1] for c in COLUMNS] + [f"vlloc/{c[1]}" for c in COLUMNS]
    lines = []
    for key, label, unit in MEASURES:
        cells = table.get(key, {})
        if not cells:
            continue
        lower_better = unit == "ms"
        v = cells.get("vlloc")
        ratios = []
        for col, _ in COLUMNS:
            o = cells.get(col)
            if v is None or o is None or v <= 0 or o <= 0:
                ratios.append("-")
            else:
                ratios.append(f"{(o / v if lower_better else v / o):.2f}x")
        lines.append([label, unit, fmt(v)] + [fmt(cells.get(c)) for c, _ in COLUMNS] + ratios)
        distinct = set(sizes.get(key, {}).values())
        if len(distinct) > 1:
            notes.append(f"{label}: sizes differ: " + ", ".join(f"{k} {s}" for k, s in sizes[key].items()))
    if not lines:
        raise SystemExit("bench_compare: no row of either file matched a known measurement")
    widths = [max(len(str(r[i])) for r in [head] + lines) for i in range(len(head))]
    what = f"medians of {len(rounds)} alternating rounds" if len(rounds) > 1 else "one round"
    print(f"vlloc bench vs Python baselines ({py.get('model') or vl.get('model')}, {vl.get('threads')} threads, "
          f"{what}); ratio > 1: vlloc is faster")
    for r in [head] + lines:
        print("  ".join(str(c).ljust(w) if i < 2 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    for n in notes:
        print(f"note: {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
