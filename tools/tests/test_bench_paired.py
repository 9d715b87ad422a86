"""tools/bench_paired.py: the interval and verdict arithmetic, and one real paired round.

The round runs `vlloc bench --serve` and `tools/bench_python.py --serve --backends ort` on the tiny
fixture model (the vlloc binary that `cargo test` builds), so the protocol of both servers is
checked end to end: same probe names, one JSON answer each, errors reported, not hung on."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1]
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))
import bench_paired  # noqa: E402

TINY = ROOT / "tests" / "fixtures" / "tiny-clip"


def test_sign_test_interval_uses_the_right_order_statistics():
    # n = 12 at 90 %: P(Bin(12, 1/2) <= 2) = 79/4096, so [x(3), x(10)] holds the median with
    # 1 - 158/4096 = 96.1 %; [x(4), x(9)] would hold it with only 85.4 %.
    values = [float(v) for v in range(1, 13)]
    lo, hi, achieved = bench_paired.median_interval(values[::-1], 0.9)
    assert (lo, hi) == (3.0, 10.0)
    assert achieved == pytest.approx(1 - 158 / 4096)
    # Too few values for 90 %: the whole range, with the confidence it really has.
    lo, hi, achieved = bench_paired.median_interval([2.0, 1.0, 3.0], 0.9)
    assert (lo, hi) == (1.0, 3.0) and achieved == pytest.approx(0.75)


def test_ratios_are_oriented_so_that_above_one_means_vlloc_is_faster():
    assert bench_paired.ratio("ms", 10.0, 20.0) == 2.0  # half the latency
    assert bench_paired.ratio("queries/s", 10.0, 20.0) == 0.5  # half the rate


def test_verdicts_follow_the_interval_and_refuse_too_few_rounds():
    results = {"p": {"vlloc": {"unit": "ms", "values": [10.0] * 6},
                     "ort": {"unit": "ms", "values": [12.0, 11.0, 13.0, 12.5, 11.5, 12.0]},
                     "torch": {"unit": "ms", "values": [9.0, 11.0, 10.0, 9.5, 10.5, 10.2]},
                     "faiss": {"unit": "ms", "values": [8.0] * 6}}}
    rows = {r["backend"]: r for r in bench_paired.summarise(results, ["ort", "torch", "faiss"], 0.9)}
    assert rows["ort"]["verdict"] == "ahead" and rows["ort"]["wins"] == 6
    assert rows["torch"]["verdict"] == "even"
    assert rows["faiss"]["verdict"] == "behind" and rows["faiss"]["ratio"] == pytest.approx(0.8)
    short = {"p": {"vlloc": {"unit": "ms", "values": [1.0, 1.0]}, "ort": {"unit": "ms", "values": [2.0, 2.0]}}}
    assert bench_paired.summarise(short, ["ort"], 0.9)[0]["verdict"] == "too few rounds"


def vlloc_binary() -> Path | None:
    for profile in ("release", "debug"):
        exe = ROOT / "target" / profile / "vlloc"
        if exe.is_file():
            return exe
    return None


@pytest.mark.skipif(vlloc_binary() is None, reason="no vlloc binary built (cargo build)")
def test_every_party_comes_right_after_every_other_equally_often():
    for names in (["vlloc", "ort"], ["vlloc", "ort", "torch"], ["vlloc", "ort", "torch", "faiss"],
                  list("abcde"), list("abcdef")):
        orders = bench_paired.call_orders(names)
        assert len(orders) == len(names) * (2 if len(names) % 2 else 1)
        assert [bench_paired.call_order(names, r) for r in range(2 * len(orders))] == orders * 2
        follows, places = Counter(), Counter()
        for order in orders:
            assert sorted(order) == sorted(names)
            follows.update(zip(order, order[1:]))
            places.update(enumerate(order))
        assert set(follows) == {(a, b) for a in names for b in names if a != b}, names
        assert len(set(follows.values())) == 1, follows
        assert len(places) == len(names) ** 2 and len(set(places.values())) == 1, places


def test_one_paired_round_against_onnxruntime_on_the_tiny_model(tmp_path):
    out = tmp_path / "paired.json"
    run = subprocess.run(
        [sys.executable, str(TOOLS / "bench_paired.py"), str(TINY), "--vlloc", str(vlloc_binary()),
         "--python", sys.executable, "--backends", "ort", "--probes", "text/p50,vision/batch1",
         "--rounds", "1", "--threads", "1", "--gap", "0", "--json", str(out)],
        capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    report = json.loads(out.read_text())
    for probe, unit in (("text/p50", "ms"), ("vision/batch1", "images/s")):
        for party in ("vlloc", "ort"):
            cell = report["results"][probe][party]
            assert cell["unit"] == unit and len(cell["values"]) == 1 and cell["values"][0] > 0
    assert {r["probe"] for r in report["summary"]} == {"text/p50", "vision/batch1"}
    assert "text/p50" in run.stdout


def test_a_party_that_dies_stops_the_run_with_the_party_and_probe_named():
    # /bin/false as the vlloc binary: it starts, and exits without answering.
    run = subprocess.run(
        [sys.executable, str(TOOLS / "bench_paired.py"), str(TINY), "--vlloc", "/bin/false",
         "--python", sys.executable, "--backends", "ort", "--probes", "text/p50", "--rounds", "1",
         "--threads", "1", "--gap", "0"],
        capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    assert "vlloc" in run.stderr and "stopped" in run.stderr and "text/p50" in run.stderr, run.stderr


def test_the_python_side_times_the_descriptions_of_vlloc_bench():
    import bench_python

    texts = bench_python.descriptions()
    src = bench_python.DESCRIPTIONS_SOURCE.read_text()
    assert len(texts) == 8 and all(t in src.splitlines() for t in texts)
    rust = (ROOT / "src" / "bench" / "mod.rs").read_text()
    assert 'include_str!("../../benches/descriptions.txt")' in rust


def test_vlloc_answers_every_probe_the_python_side_names():
    src = (ROOT / "src" / "bench" / "probes.rs").read_text()
    assert all(f'"{p}"' in src for p in bench_paired.PROBES)
