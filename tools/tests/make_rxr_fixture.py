#!/usr/bin/env python3
"""Writes the fabricated RxR fixture of test_rxr_pairs.py into tools/tests/fixtures/rxr/.

    .venv/bin/python tools/tests/make_rxr_fixture.py

Everything is made up, in the real formats of ../shared/docs/formats.md section 5:

    rxr_fixture_guide.jsonl.gz                                   guide annotations (gzipped JSONL)
    pose_traces/rxr_train/004242_guide_pose_trace.npz            np.savez (stored members);
                                                                 pano <U32 [n,1], time f32 [n,1]
    pose_traces/rxr_val_seen/000017_guide_pose_trace.npz         np.savez_compressed (deflated);
                                                                 pano |S32 [n], time f32 [n]
    rxr_landmarks_fixture_guide.jsonl.gz                         RxR landmarks records
    phrases.jsonl                                                {scan, view, phrase} records

Annotations: 4242 (en-US) is the worked example of formats.md; 17 (en-IN) exercises the edge
cases (leading and trailing untimed words, a word after the last snapshot, a snapshot off the
path, exact time ties, a revisited view); 99 (hi-IN) and 123456 (te-IN) are dropped by the
English filter; 5 (en-US) has no pose trace. The expected pairs are in test_rxr_pairs.py.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "fixtures" / "rxr"
SCAN = "gZ6f7yhEvPG"
A = "80929af5cf234ae38ac3a2a4e60e4342"
B = "ba27da20782d4e1a825f0a133ad84da9"
C = "c0ffee00c0ffee00c0ffee00c0ffee00"
X = "deadbeefdeadbeefdeadbeefdeadbeef"  # a view the guide passes that is not on the path


def w(word, start=None, end=None):
    d = {"word": word}
    if start is not None:
        d["start_time"] = start
    if end is not None:
        d["end_time"] = end
    return d


def annotation(iid, language, split, path, words, scan=SCAN):
    return {
        "split": split, "instruction_id": iid, "annotator_id": 7, "language": language, "path_id": 99,
        "scan": scan, "path": path, "heading": 1.57,
        "instruction": " ".join(x["word"] for x in words), "timed_instruction": words, "edit_distance": 0.05,
    }


GUIDE = [
    annotation(4242, "en-US", "train", [A, B], [
        w("You", 0.6, 0.8), w("are", 0.8, 0.9), w("in", 0.9, 1.0), w("a"), w("kitchen.", 1.2, 1.7),
        w("Walk", 3.1, 3.4), w("past", 3.4, 3.6), w("the", 3.6, 3.7), w("fridge.", 3.7, 4.2)]),
    annotation(17, "en-IN", "val_seen", [A, B, C], [
        w("Okay"), w("turn", 0.5, 1.6), w("around", 1.5, 1.8), w("and", 2.2, 2.4), w("go", 3.0, 3.2),
        w("back", 4.0, 4.2), w("then", 4.6, 4.8), w("stop.", 7.0, 7.5), w("here")]),
    annotation(99, "hi-IN", "train", [A, B], [w("rasoi", 0.5, 0.9)]),
    annotation(5, "en-US", "train", [A, B], [w("Nothing", 0.5, 0.9), w("recorded.", 1.0, 1.2)]),
    annotation(123456, "te-IN", "train", [A, B], [w("vantagadi", 0.5, 0.9)]),
]


def trace(panos, times, dtype, column):
    n = len(panos)
    pano = np.array(panos, dtype=dtype)
    time = np.array(times, dtype=np.float32)
    if column:
        pano, time = pano.reshape(n, 1), time.reshape(n, 1)
    eye = np.eye(4, dtype=np.float32).reshape(1, 16).repeat(n, 0)
    return {
        "pano": pano, "time": time, "extrinsic_matrix": eye, "intrinsic_matrix": eye.copy(),
        "image_mask": np.zeros((len(set(panos)), 128, 256), dtype=bool),
        "feature_weights": np.zeros((len(set(panos)), 36), dtype=np.float32),
    }


def main() -> None:
    (OUT / "pose_traces" / "rxr_train").mkdir(parents=True, exist_ok=True)
    (OUT / "pose_traces" / "rxr_val_seen").mkdir(parents=True, exist_ok=True)
    with gzip.open(OUT / "rxr_fixture_guide.jsonl.gz", "wt", encoding="utf-8", compresslevel=9) as f:
        for rec in GUIDE:
            f.write(json.dumps(rec) + "\n")
    np.savez(OUT / "pose_traces" / "rxr_train" / "004242_guide_pose_trace.npz",
             **trace([A, A, A, A, B, B, B], [0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0], "<U32", column=True))
    np.savez_compressed(OUT / "pose_traces" / "rxr_val_seen" / "000017_guide_pose_trace.npz",
                        **trace([A, A, X, B, A, C], [0, 1, 2, 3, 4, 5], "|S32", column=False))
    # hi-IN and te-IN annotations have traces too: only the language filter drops them.
    np.savez(OUT / "pose_traces" / "rxr_train" / "000099_guide_pose_trace.npz",
             **trace([A, B], [0, 1], "<U32", column=True))

    landmarks = [
        {"instruction_id": 4242, "scan": SCAN, "language": "en", "split": "train", "heading": 1.57,
         "text_spans": ["kitchen", "the fridge"], "text_spans_chars_start": [0, 8], "text_spans_chars_end": [7, 18],
         "landmark_source_panos": [A, B], "landmark_source_pano_indices": [0, 1],
         "landmark_bbox_coords": [[0.1, 0.2, 0.3, 0.4], [0.5, 0.5, 0.6, 0.7]],
         "landmark_angle_coords": [[0.0, 0.0, 0.5, 0.4], [1.0, -0.1, 0.3, 0.3]],
         "instruction": "Walk out of the kitchen and past the fridge."},
        {"instruction_id": 99, "scan": SCAN, "language": "hi", "split": "train", "heading": 0.0,
         "text_spans": ["rasoi"], "text_span_chars_start": [0], "text_span_chars_end": [5],
         "landmark_source_panos": [A], "landmark_source_pano_indices": [0], "instruction": "..."},
        {"instruction_id": 17, "scan": SCAN, "language": "en", "split": "train", "heading": 0.0,
         "path": [A, B, C], "text_spans": ["  a  white\tsofa ", "stairs"],
         "text_span_chars_start": [0, 10], "text_span_chars_end": [9, 16],
         "landmark_source_pano_indices": [2, 1], "instruction": "..."},
    ]
    with gzip.open(OUT / "rxr_landmarks_fixture_guide.jsonl.gz", "wt", encoding="utf-8", compresslevel=9) as f:
        for rec in landmarks:
            f.write(json.dumps(rec) + "\n")
    (OUT / "phrases.jsonl").write_text(
        json.dumps({"scan": SCAN, "view": A, "phrase": "bathtub"}) + "\n\n"
        + json.dumps({"scan": SCAN, "view": C, "phrase": "a framed photo"}) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
