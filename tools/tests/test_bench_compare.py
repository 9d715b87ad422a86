"""tools/bench_compare.py on hand-written rows of both sides: matching, unit conversion, ratio orientation."""

from __future__ import annotations

import json
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TOOLS))
import bench_compare  # noqa: E402


def row(section, name, value, unit, detail="", **extra):
    return dict(section=section, name=name, value=value, unit=unit, detail=detail, **extra)


VLLOC = {"threads": 2, "model": "m", "rows": [
    row("text", "encode one 20-25 word description (p50)", 10.0, "ms", "p90 12.00 ms, p99 15.00 ms, 64 runs"),
    row("vision", "vision encoder, batch 8", 40.0, "images/s"),
    row("index", "vlloc index pipeline, pano mode", 30.0, "images/s"),
    # vlloc's rows without a Python counterpart come first: they must not shadow the real ones.
    row("search", "read bound, all scans (10203 views)", 60.0, "GB/s"),
    row("search", "HNSW top-10, all scans (10203 views), ef_search 64", 9000.0, "queries/s"),
    row("search", "exact top-10, all scans (10203 views)", 1000.0, "queries/s"),
    row("search", "read bound, 1000000 rows x 512 f32", 40.96, "GB/s"),
    row("search", "exact top-10, 1000000 rows x 512 f16", 15.0, "GB/s"),
    row("search", "exact top-10, 1000000 rows x 512 f32", 20.48, "GB/s"),
    row("locate", "cold one-shot `vlloc locate --scan` (p50)", 100.0, "ms"),
]}
PYTHON = {"threads": 2, "model": "m", "rows": [
    row("text", "encode one 20-25 word description (p50)", 20.0, "ms", backend="ort", key="text/p50"),
    row("text", "encode one 20-25 word description (p90)", 24.0, "ms", backend="ort", key="text/p90"),
    row("vision", "vision encoder, batch 8", 20.0, "images/s", backend="torch"),
    row("search", "exact top-10, all scans (10203 views)", 500.0, "queries/s", backend="numpy"),
    row("search", "exact top-10, all scans (10203 views), batch 32", 4000.0, "queries/s", backend="faiss"),
    row("search", "exact top-10, 1000000 rows x 512 f32", 10.24, "GB/s", backend="faiss"),
    row("locate", "cold one-shot locate script --scan (p50)", 400.0, "ms", backend="ort"),
]}


def run(tmp_path, capsys, vl=VLLOC, py=PYTHON):
    a, b = tmp_path / "v.json", tmp_path / "p.json"
    a.write_text(json.dumps(vl))
    b.write_text(json.dumps(py))
    assert bench_compare.main(["bench_compare.py", str(a), str(b)]) == 0
    lines = capsys.readouterr().out.splitlines()
    return {ln.split("  ")[0]: ln.split() for ln in lines[2:] if not ln.startswith("note:")}, lines


def test_ratios_are_oriented_so_above_one_means_vlloc_faster(tmp_path, capsys):
    t, _ = run(tmp_path, capsys)
    # columns after the label: unit, vlloc, ort, torch, faiss, vlloc/ort, vlloc/torch, vlloc/faiss
    p50 = t["text encode, one description, p50"][-8:]
    assert p50[1:3] == ["10.00", "20.00"] and p50[5] == "2.00x"  # ms: other / vlloc
    p90 = t["text encode, one description, p90"][-8:]
    assert p90[1:3] == ["12.00", "24.00"] and p90[5] == "2.00x"  # vlloc's p90 read from its detail
    vis = t["vision encoder, batch 8"][-8:]
    assert vis[3] == "20.00" and vis[6] == "2.00x" and vis[5] == "-"  # rates: vlloc / other
    cold = t["locate cold one-shot, p50"][-8:]
    assert cold[5] == "4.00x"


def test_search_rows_match_and_gbs_becomes_queries(tmp_path, capsys):
    t, _ = run(tmp_path, capsys)
    small = t["search top-10, ~10k views, 1 query"][-8:]
    assert small[2] == "500.0" and small[5] == "2.00x"  # numpy goes to the ort-python column
    big = t["search top-10, big store, 1 query"][-8:]
    assert big[1] == "10.00" and big[4] == "5.00" and big[7] == "2.00x"  # 20.48 GB/s over 2.048 GB
    batched = t["search top-10, ~10k views, batch 32"][-8:]
    assert batched[1] == "-" and batched[7] == "-"


def test_size_mismatch_is_noted(tmp_path, capsys):
    py = json.loads(json.dumps(PYTHON))
    py["rows"][3]["name"] = "exact top-10, all scans (10087 views)"
    _, lines = run(tmp_path, capsys, py=py)
    assert any(ln.startswith("note:") and "10087 views" in ln and "10203 views" in ln for ln in lines)


def test_rounds_give_the_median_of_each_cell(tmp_path, capsys):
    files = []
    for i, (text_ms, numpy_qps) in enumerate([(10.0, 500.0), (30.0, 100.0), (20.0, 400.0)]):
        vl = json.loads(json.dumps(VLLOC))
        py = json.loads(json.dumps(PYTHON))
        vl["rows"][0]["value"] = text_ms
        py["rows"][3]["value"] = numpy_qps
        a, b = tmp_path / f"v{i}.json", tmp_path / f"p{i}.json"
        a.write_text(json.dumps(vl))
        b.write_text(json.dumps(py))
        files += [str(a), str(b)]
    assert bench_compare.main(["bench_compare.py", *files]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "medians of 3 alternating rounds" in lines[0]
    t = {ln.split("  ")[0]: ln.split() for ln in lines[2:] if not ln.startswith("note:")}
    p50 = t["text encode, one description, p50"][-8:]
    assert p50[1] == "20.00" and p50[5] == "1.00x"  # median of 10, 30, 20 against 20
    small = t["search top-10, ~10k views, 1 query"][-8:]
    assert small[2] == "400.0" and small[5] == "2.50x"  # 1000 / median(500, 100, 400)


def test_an_odd_file_count_is_refused():
    assert bench_compare.main(["bench_compare.py", "a.json"]) == 2
