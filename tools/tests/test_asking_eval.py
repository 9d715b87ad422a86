"""tools/asking_eval.py on hand-written ask records: grouping, the bootstrap interval, and the
table's figures."""

from __future__ import annotations

import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TOOLS))
import asking_eval  # noqa: E402


def record(qid, asker, turn, rank, distance=1.0, room_hit=True):
    return dict(id=qid, asker=asker, turn=turn, rank=rank, distance=distance,
                room_hit=room_hit)


def records():
    out = []
    for i in range(10):
        qid = f"q{i}"
        out.append(record(qid, "none", 0, 2))
        for turn in (1, 2):
            out.append(record(qid, "none", turn, 2))
            out.append(record(qid, "random", turn, 1 if i < 3 else 2))
            out.append(record(qid, "best", turn, 1 if i < 6 else 3, distance=0.0))
    return out


def test_records_are_grouped_by_asker_turn_and_query():
    turns = asking_eval.by_query(records())
    assert set(turns) == {(a, t) for a in ("none", "random", "best") for t in (0, 1, 2)} - {
        ("random", 0), ("best", 0)}
    assert turns[("best", 2)]["q5"]["rank"] == 1 and turns[("best", 2)]["q6"]["rank"] == 3


def test_the_bootstrap_interval_contains_the_statistic_and_narrows_with_agreement():
    ids = [f"q{i}" for i in range(10)]
    turns = asking_eval.by_query(records())
    diff = lambda s: asking_eval.mean(
        asking_eval.hit(turns[("best", 2)][i]) - asking_eval.hit(turns[("random", 2)][i])
        for i in s)
    lo, hi = asking_eval.bootstrap(ids, diff)
    assert lo <= diff(ids) <= hi
    assert 0.0 <= lo < hi <= 1.0
    same = lambda s: asking_eval.mean(asking_eval.hit(turns[("none", 1)][i]) for i in s)
    assert asking_eval.bootstrap(ids, same) == (0.0, 0.0), "no variation, no width"


def test_the_table_reports_hits_and_the_ratio(capsys):
    turns = asking_eval.by_query(records())
    asking_eval.table(turns, [f"q{i}" for i in range(10)], 2, "Every query")
    out = capsys.readouterr().out
    assert "| vlloc's questions | 2 | 60.0 |" in out
    assert "| random questions | 2 | 30.0 |" in out
    assert "vlloc's minus random: +30.0 points" in out
