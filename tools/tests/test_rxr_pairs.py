"""tools/rxr_pairs.py on the fabricated RxR fixture (tools/tests/fixtures/rxr, made by make_rxr_fixture.py).

Every expected pair below was worked out by hand from the fixture with the word -> view rule of
formats.md section 5 (the derivations are in the comments).
"""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import pytest

np = pytest.importorskip("numpy", reason="rxr_pairs.py reads pose traces with numpy")

TOOLS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TOOLS))
import rxr_pairs  # noqa: E402

FIX = Path(__file__).resolve().parent / "fixtures" / "rxr"
SCAN = "gZ6f7yhEvPG"
A = "80929af5cf234ae38ac3a2a4e60e4342"
B = "ba27da20782d4e1a825f0a133ad84da9"
C = "c0ffee00c0ffee00c0ffee00c0ffee00"


def run(tmp_path, *argv):
    out = tmp_path / "pairs.jsonl"
    summary = tmp_path / "summary.json"
    assert rxr_pairs.main([*argv, "--out", str(out), "--json-summary", str(summary)]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    return rows, json.loads(summary.read_text())


def guide(tmp_path, *extra):
    return run(tmp_path, "guide", "--guide", str(FIX / "rxr_fixture_guide.jsonl.gz"),
               "--pose-traces", str(FIX / "pose_traces"), *extra)


def pairs(rows):
    return [(r["id"], r["scan"], r["view"], r["text"]) for r in rows]


# Annotation 4242: time [0, .5, 1, 1.5, 2, 3, 4], pano [A A A A B B B].
#   You .6 -> i=2 A; are .8 -> 2 A; in .9 -> 2 A; "a" untimed -> prev end 1.0 -> 2 A;
#   kitchen. 1.2 -> 3 A; Walk 3.1 -> 6 B; past 3.4, the 3.6, fridge. 3.7 -> 6 B.
# Annotation 17: time [0 1 2 3 4 5], pano [A A X B A C], path [A B C] (X off the path).
#   Okay untimed, leading -> next start .5 -> i=1 A; turn .5 -> 1 A; around 1.5 -> 2 X: skipped,
#   ends the run; and 2.2 -> 3 B; go 3.0 (tie) -> 3 B; back 4.0 (tie) -> 4 A; then 4.6 -> 5 C;
#   stop. 7.0 -> none >= 7: last, C; here untimed, trailing -> prev end 7.5 -> last, C.
EXPECTED_START = [
    ("rxr4242_0", SCAN, A, "You are in a kitchen."),
    ("rxr4242_1", SCAN, B, "Walk past the fridge."),
    ("rxr17_0", SCAN, A, "Okay turn"),
    ("rxr17_1", SCAN, B, "and go"),
    ("rxr17_2", SCAN, A, "back"),
    ("rxr17_3", SCAN, C, "then stop. here"),
]

# --word-time mid. 4242: "a" gets (1.0 + 1.2) / 2 = 1.1 -> 3 A; the rest as above: same pairs.
# 17: Okay -> both times borrowed from turn's start .5 -> 1 A; turn 1.05 -> 2 X skip; around
#   1.65 -> 2 X skip; and 2.3 -> 3 B; go 3.1 -> 4 A; back 4.1 -> 5 C; then 4.7 -> 5 C;
#   stop. 7.25 -> last C; here 7.5 -> last C.
EXPECTED_MID = [
    ("rxr4242_0", SCAN, A, "You are in a kitchen."),
    ("rxr4242_1", SCAN, B, "Walk past the fridge."),
    ("rxr17_0", SCAN, A, "Okay"),
    ("rxr17_1", SCAN, B, "and"),
    ("rxr17_2", SCAN, A, "go"),
    ("rxr17_3", SCAN, C, "back then stop. here"),
]


def test_fixture_is_in_the_real_format():
    z = np.load(FIX / "pose_traces" / "rxr_train" / "004242_guide_pose_trace.npz")
    assert z["pano"].dtype == np.dtype("<U32") and z["pano"].shape == (7, 1)
    assert z["time"].dtype == np.float32 and z["time"].shape == (7, 1)
    assert z["extrinsic_matrix"].shape == (7, 16)
    z = np.load(FIX / "pose_traces" / "rxr_val_seen" / "000017_guide_pose_trace.npz")
    assert z["pano"].dtype == np.dtype("|S32") and z["pano"].shape == (6,)
    with zipfile.ZipFile(FIX / "pose_traces" / "rxr_train" / "004242_guide_pose_trace.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}
    with zipfile.ZipFile(FIX / "pose_traces" / "rxr_val_seen" / "000017_guide_pose_trace.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}


def test_guide_pairs_by_hand(tmp_path):
    rows, summary = guide(tmp_path)
    assert pairs(rows) == EXPECTED_START
    assert summary["annotations"] == 5
    assert summary["annotations_other_language"] == 2  # hi-IN, te-IN
    assert summary["annotations_no_pose_trace"] == 1  # 5
    assert summary["annotations_used"] == 2
    assert summary["words"] == 18
    assert summary["words_untimed"] == 3
    assert summary["words_skipped_off_path"] == 1
    assert summary["pairs"] == 6 and summary["views"] == 3 and summary["scans"] == 1


def test_guide_pairs_midpoint(tmp_path):
    rows, summary = guide(tmp_path, "--word-time", "mid")
    assert pairs(rows) == EXPECTED_MID
    assert summary["words_skipped_off_path"] == 2


def test_language_and_split_filters(tmp_path):
    rows, summary = guide(tmp_path, "--language", "hi")
    assert pairs(rows) == [("rxr99_0", SCAN, B, "rasoi")]  # rasoi .5 -> time [0, 1]: i=1, pano [A B] -> B
    rows, _ = guide(tmp_path, "--language", "en-IN")
    assert [r["id"] for r in rows] == ["rxr17_0", "rxr17_1", "rxr17_2", "rxr17_3"]
    rows, summary = guide(tmp_path, "--split", "train")
    assert pairs(rows) == EXPECTED_START[:2]
    assert summary["annotations_other_split"] == 1
    rows, _ = guide(tmp_path, "--language", "all")
    assert [r["id"] for r in rows][:2] == ["rxr4242_0", "rxr4242_1"]


def test_views_without_a_panorama_are_skipped(tmp_path):
    data = tmp_path / "data"
    for v in (A, B):
        p = data / SCAN / "matterport_stitched_images" / f"{v}.jpg"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"\xff\xd8")
    rows, summary = guide(tmp_path, "--data", str(data))
    assert pairs(rows) == EXPECTED_START[:5]
    assert summary["words_skipped_no_image"] == 3  # then, stop., here (all at C)


def test_min_words(tmp_path):
    rows, summary = guide(tmp_path, "--min-words", "3")
    assert [r["text"] for r in rows] == ["You are in a kitchen.", "Walk past the fridge.", "then stop. here"]
    assert summary["pairs_too_short"] == 3


def test_pairs_file_is_a_query_file(tmp_path):
    rows, _ = guide(tmp_path)
    assert all(set(r) == {"id", "scan", "view", "text"} for r in rows)
    assert len({r["id"] for r in rows}) == len(rows)


def test_landmarks_released_format(tmp_path):
    rows, summary = run(tmp_path, "landmarks", "--landmarks", str(FIX / "rxr_landmarks_fixture_guide.jsonl.gz"))
    # 4242: spans -> landmark_source_panos; 99 is Hindi; 17: indices [2, 1] into path [A B C],
    # whitespace of the span collapsed.
    assert pairs(rows) == [
        ("lm4242_0", SCAN, A, "kitchen"),
        ("lm4242_1", SCAN, B, "the fridge"),
        ("lm17_0", SCAN, C, "a white sofa"),
        ("lm17_1", SCAN, B, "stairs"),
    ]
    assert summary["records_other_language"] == 1


def test_landmarks_phrase_jsonl(tmp_path):
    rows, _ = run(tmp_path, "landmarks", "--landmarks", str(FIX / "phrases.jsonl"))
    # blank line skipped; ids count the file's lines.
    assert pairs(rows) == [("lml1_0", SCAN, A, "bathtub"), ("lml3_0", SCAN, C, "a framed photo")]


def test_word_time_rules_directly():
    words = [{"word": "a"}, {"word": "b", "start_time": 1.0, "end_time": 2.0}, {"word": "c"}, {"word": "d"},
             {"word": "e", "start_time": 5.0}, {"word": "f"}]
    assert rxr_pairs.word_times(words, "start") == [1.0, 1.0, 2.0, 2.0, 5.0, 5.0]
    assert rxr_pairs.word_times(words, "mid") == [1.0, 1.5, 3.5, 3.5, 5.0, 5.0]
    assert rxr_pairs.word_times([{"word": "x"}], "start") == [None]
    times = [0.0, 0.5, 1.0]
    assert [rxr_pairs.snapshot_index(times, t) for t in (-1, 0, 0.2, 0.5, 0.9, 1.0, 3)] == [0, 0, 1, 1, 2, 2, 2]
