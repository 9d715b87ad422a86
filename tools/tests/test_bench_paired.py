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
from vlloc_build import vlloc_binary  # noqa: E402 (tools/tests, on pytest's path)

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


def test_a_vlloc_only_probe_is_paired_with_the_baselines_cold_figure_of_the_same_round():
    results = {"locate/cold": {"vlloc": {"unit": "ms", "values": [400.0, 500.0, 450.0, 420.0, 480.0, 410.0]},
                               "ort": {"unit": "ms", "values": [1000.0, 1100.0, 900.0, 1200.0, 1000.0, 1000.0]}},
               "locate/warm-cli": {"vlloc": {"unit": "ms", "values": [10.0, 11.0, 9.0, 12.0, 10.0, 20.0]}},
               "locate/server": {"vlloc": {"unit": "ms", "values": [15.0, 14.0, 16.0, 13.0, 15.0, 15.0]}}}
    rows = {r["probe"]: r for r in bench_paired.summarise(results, ["ort", "torch"], 0.9)}
    assert set(rows) == {"locate/cold", "locate/warm-cli", "locate/server"}
    warm = rows["locate/warm-cli"]
    assert warm["against"] == "locate/cold" and warm["backend"] == "ort" and warm["other"] == 1000.0
    # Round by round: 1000/10, 1100/11, 900/9, 1200/12, 1000/10, 1000/20.
    assert warm["ratio"] == pytest.approx(100.0) and warm["low"] == pytest.approx(50.0)
    assert rows["locate/cold"]["against"] == "locate/cold"
    text = bench_paired.table(list(rows.values()), "h")
    assert "onnxruntime+numpy locate/cold" in text


def test_differences_are_the_median_of_the_rounds_differences_with_their_interval():
    results = {"locate/warm-cli": {"vlloc": {"unit": "ms", "values": [10.0, 11.0, 9.0, 12.0, 10.0, 20.0]}},
               "locate/server": {"vlloc": {"unit": "ms", "values": [15.0, 14.0, 16.0, 13.0, 15.0, 15.0]}}}
    (d,) = bench_paired.differences(results, 0.9)
    # Differences -5, -3, -7, -1, -5, +5: sorted -7 -5 -5 -3 -1 5; at n = 6 only the whole range
    # reaches 90 % (96.9 %).
    assert (d["probe"], d["minus"], d["rounds"]) == ("locate/warm-cli", "locate/server", 6)
    assert d["difference"] == pytest.approx(-4.0)
    assert (d["low"], d["high"]) == (-7.0, 5.0) and d["confidence"] == pytest.approx(1 - 2 / 64)
    assert bench_paired.differences({"locate/warm-cli": results["locate/warm-cli"]}, 0.9) == []
    results["locate/warm-scan"] = {"vlloc": {"unit": "ms", "values": [8.0] * 6},
                                   "ort": {"unit": "ms", "values": [1.0] * 6}}
    rows = bench_paired.differences(results, 0.9)
    assert [(r["minus"], r["difference"]) for r in rows] == [("locate/server", -4.0), ("locate/warm-scan", 2.5)]


def test_goals_are_met_only_when_the_whole_interval_meets_them():
    def row(probe, ratio, lo, hi, confidence=0.96):
        return {"probe": probe, "backend": "ort", "ratio": ratio, "low": lo, "high": hi, "rounds": 12,
                "confidence": confidence}

    def diff(value, lo, hi):
        return {"probe": "locate/warm-cli", "minus": "locate/server", "unit": "ms", "difference": value,
                "low": lo, "high": hi, "rounds": 12, "confidence": 0.96}

    # Ratios are theirs over vlloc's: 1 / 0.35 = 2.86 and 1 / 0.06 = 16.7.
    got = bench_paired.goals([row("locate/cold", 3.2, 3.0, 3.4), row("locate/warm-cli", 12.0, 10.0, 14.0)],
                             [diff(-3.0, -5.0, 1.0)], 0.9)
    assert [g["status"] for g in got] == ["met", "not met", "met"]
    assert got[0]["value"] == pytest.approx(1 / 3.2) and got[0]["high"] == pytest.approx(1 / 3.0)
    assert "0.083x [0.071, 0.100] (bound 0.06x): not met; 1.39x the goal" in bench_paired.goals_table(got, [])
    got = bench_paired.goals([row("locate/cold", 3.0, 2.5, 3.4)], [diff(9.0, 7.0, 12.0)], 0.9)
    assert [g["status"] for g in got] == ["unclear", "unclear"]
    got = bench_paired.goals([row("locate/cold", 1.5, 1.4, 1.6, confidence=0.75)], [diff(15.0, 11.0, 20.0)], 0.9)
    assert [g["status"] for g in got] == ["too few rounds", "not met"]
    text = bench_paired.goals_table(got, [])
    assert "not met; +5.00 ms beyond it" in text and "(bound 0.35x): too few rounds\n" in text
    assert bench_paired.goals([], [], 0.9) == []


def test_the_pipeline_share_is_the_median_of_the_rounds_ratios_and_an_at_least_goal():
    results = {"vision/batch8": {"vlloc": {"unit": "images/s", "values": [20.0, 10.0, 21.0, 20.0, 19.0, 20.0]}},
               "index/pipeline": {"vlloc": {"unit": "views/s", "values": [19.0, 9.6, 19.0, 19.6, 18.0, 19.8]}}}
    (r,) = bench_paired.shares(results, 0.9)
    # Ratios 0.95, 0.96, 0.905, 0.98, 0.947, 0.99: a slow round moves both sides, not the ratio.
    assert (r["probe"], r["over"], r["rounds"]) == ("index/pipeline", "vision/batch8", 6)
    assert r["ratio"] == pytest.approx((0.95 + 0.96) / 2)
    assert (r["low"], r["high"]) == (pytest.approx(19.0 / 21.0), pytest.approx(0.99))
    (g,) = bench_paired.goals([], [], 0.9, [r])
    assert (g["kind"], g["status"]) == ("share", "unclear")
    assert bench_paired.goals([], [], 0.9, [dict(r, low=0.95, high=0.99)])[0]["status"] == "met"
    assert bench_paired.goals([], [], 0.9, [dict(r, low=0.85, high=0.93)])[0]["status"] == "not met"
    text = bench_paired.goals_table(bench_paired.goals([], [], 0.9, [dict(r, low=0.85, high=0.93, ratio=0.9)]), [],
                                    [r])
    assert "index/pipeline / vision/batch8: 0.955x" in text and "0.900x [0.850, 0.930] (bound 0.95x): not met" in text
    assert bench_paired.shares({"index/pipeline": results["index/pipeline"]}, 0.9) == []


def test_asking_for_a_warm_probe_asks_for_the_cold_one_it_is_paired_with():
    assert bench_paired.with_baseline_probes(["text/p50", "locate/warm-cli", "locate/server"]) == \
        ["text/p50", "locate/cold", "locate/warm-cli", "locate/server"]
    assert bench_paired.with_baseline_probes(["locate/warm-cli", "locate/cold"]) == ["locate/warm-cli", "locate/cold"]
    assert "locate/cold" not in bench_paired.BACKEND_PROBES["torch"]
    assert set(bench_paired.AGAINST) <= set(bench_paired.ALL_PROBES)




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


def one_round(tmp_path, backends: str, probes: str, *extra: str, timeout: int = 300):
    """One round of bench_paired.py on the tiny model with `vlloc_binary()`: the finished process
    (exit status checked) and the report it wrote."""
    out = tmp_path / "paired.json"
    run = subprocess.run(
        [sys.executable, str(TOOLS / "bench_paired.py"), str(TINY), "--vlloc", str(vlloc_binary()),
         "--python", sys.executable, "--backends", backends, "--probes", probes, *extra,
         "--rounds", "1", "--threads", "1", "--gap", "0", "--json", str(out)],
        capture_output=True, text=True, timeout=timeout)
    assert run.returncode == 0, run.stderr
    return run, json.loads(out.read_text())


def test_one_paired_round_against_onnxruntime_on_the_tiny_model(tmp_path):
    run, report = one_round(tmp_path, "ort", "text/p50,vision/batch1")
    for probe, unit in (("text/p50", "ms"), ("vision/batch1", "images/s")):
        for party in ("vlloc", "ort"):
            cell = report["results"][probe][party]
            assert cell["unit"] == unit and len(cell["values"]) == 1 and cell["values"][0] > 0
    assert {r["probe"] for r in report["summary"]} == {"text/p50", "vision/batch1"}
    assert "text/p50" in run.stdout


def test_int8_speed_ups_are_paired_round_by_round_and_judged_against_the_goal():
    results = {
        "text/p50": {"vlloc": {"unit": "ms", "values": [20.0] * 12},
                     "int8": {"unit": "ms", "values": [8.0] * 6 + [7.9] * 6}},
        "vision/batch8": {"vlloc": {"unit": "images/s", "values": [20.0] * 12},
                          "int8": {"unit": "images/s", "values": [30.0] * 12}},
        "search/10k": {"vlloc": {"unit": "queries/s", "values": [1.0] * 12}},
    }
    rows = {r["probe"]: r for r in bench_paired.int8_rows(results, 0.9)}
    assert set(rows) == {"text/p50", "vision/batch8"}
    assert rows["text/p50"]["speedup"] == pytest.approx((20.0 / 8.0 + 20.0 / 7.9) / 2)  # median of 12
    assert rows["text/p50"]["goal"] == "met"
    assert rows["vision/batch8"]["speedup"] == pytest.approx(1.5) and rows["vision/batch8"]["goal"] == ""
    results["text/p50"]["int8"]["values"] = [12.5] * 12  # 1.6x: the whole interval below 2.5x
    assert bench_paired.int8_rows(results, 0.9)[0]["goal"] == "not met"


TINY_INT8 = ROOT / "tests" / "fixtures" / "tiny-clip-int8"


@pytest.mark.skipif(vlloc_binary() is None, reason="no vlloc binary built (cargo build)")
def test_one_paired_round_of_int8_beside_fp32_on_the_tiny_models(tmp_path):
    run, report = one_round(tmp_path, "", "text/p50", "--int8", str(TINY_INT8))
    assert [r["probe"] for r in report["int8"]] == ["text/p50"]
    assert report["int8"][0]["fp32"] > 0 and report["int8"][0]["int8"] > 0
    assert "int8 against fp32" in run.stdout


@pytest.mark.skipif(vlloc_binary() is None, reason="no vlloc binary built (cargo build)")
def test_one_paired_round_of_the_command_line_probes_on_the_tiny_model(tmp_path):
    run, report = one_round(tmp_path, "ort", "locate/warm-cli,locate/server", timeout=600)
    assert set(report["results"]["locate/cold"]) == {"vlloc", "ort"}
    for probe in ("locate/cold", "locate/warm-cli", "locate/server"):
        cell = report["results"][probe]["vlloc"]
        assert cell["unit"] == "ms" and len(cell["values"]) == 1 and cell["values"][0] > 0
    assert {(r["probe"], r["against"]) for r in report["summary"]} == {
        ("locate/cold", "locate/cold"), ("locate/warm-cli", "locate/cold"), ("locate/server", "locate/cold")}
    assert [(d["probe"], d["minus"]) for d in report["differences"]] == [("locate/warm-cli", "locate/server")]
    assert [g["status"] for g in report["goals"]] == ["too few rounds"] * 3
    assert "goal: " in run.stdout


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
    assert all(f'"{p}"' in src for p in bench_paired.ALL_PROBES)
