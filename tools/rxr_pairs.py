#!/usr/bin/env python3
"""(description, view) pairs for finetuning, from RxR guide annotations or RxR landmarks.

    rxr_pairs.py guide --guide rxr_train_guide.jsonl.gz --pose-traces pose_traces/ --out rxr.jsonl
    rxr_pairs.py landmarks --landmarks rxr_landmarks_train_guide.jsonl.gz --out landmarks.jsonl

Output: JSON Lines of {"id", "scan", "view", "text"}, which is also a valid `vlloc eval` query
file. Formats: ../shared/docs/formats.md, section 5.

**guide** (the paper's `RxR` set). For each guide annotation in the language filter (default
English: `language` starting with `en`), its pose trace
`<pose-traces>/rxr_<split>/<instruction_id:06>_guide_pose_trace.npz` (or directly under
`--pose-traces`) gives the view the guide stood at over time (`pano`, `time`). Each word of
`timed_instruction` goes to a view by the rule of the official RxR viewer:

1. its time t is `start_time` (`--word-time mid`: the midpoint of start and end). A word
   without times gets start = the end_time of the nearest earlier timed word and end = the
   start_time of the nearest later timed word; at either end of the transcript it borrows the
   one timed neighbour it has (both times from it);
2. the snapshot is the first i with time[i] >= t (time ascending); none: the last snapshot;
3. the view is pano[i]. A word whose view is not on the annotation's `path` (or, with
   `--data`, has no panorama there) is skipped and counted.

Consecutive words at one view form one description; a skipped word ends the run (a
description is always a contiguous stretch of what the guide said). A view visited twice
(A, B, A) gives two descriptions.

**landmarks** (the paper's `RxR_landmarks` set: short entity phrases mapped to whole views).
Accepts both the released file (one object per guide instruction with `text_spans` and
`landmark_source_panos`, or `landmark_source_pano_indices` into `path`) and a plain JSONL of
{"scan", "view", "phrase"}; language filter as above when a record has `language`.

A summary of what was read, kept and skipped goes to stderr (`--json-summary FILE` writes it).
"""

from __future__ import annotations

import argparse
import bisect
import gzip
import json
import re
import sys
import zlib
from collections import Counter
from pathlib import Path
from typing import Iterable, Iterator

VIEW_RE = re.compile(r"^[0-9a-f]{32}$")


# ---------------------------------------------------------------------------------------------
# Reading


def open_text(path: Path):
    """A text stream over a .jsonl or .jsonl.gz file."""
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    return gzip.open(path, "rt", encoding="utf-8") if gz else open(path, encoding="utf-8")


def read_jsonl(path: Path) -> Iterator[tuple[int, dict]]:
    """(line number, object) per non-blank line. A file that cannot be read (not UTF-8, a
    damaged gzip stream), a line that is not JSON or not an object stops with the file's name."""
    n = 0
    try:
        with open_text(path) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except (ValueError, RecursionError) as e:  # JSONDecodeError, a 5000-digit int, deep nesting
                    raise SystemExit(f"rxr_pairs: {path}: line {n}: invalid JSON: {e}")
                if not isinstance(rec, dict):
                    raise SystemExit(f"rxr_pairs: {path}: line {n}: expected a JSON object")
                yield n, rec
    except (OSError, EOFError, zlib.error, UnicodeDecodeError) as e:
        raise SystemExit(f"rxr_pairs: {path}: line {n + 1}: cannot read: {e}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_str_list(x) -> bool:
    return isinstance(x, list) and all(isinstance(v, str) for v in x)


def _is_unicode(*texts: str) -> bool:
    """No lone surrogate (JSON may escape one, `\\ud800`; UTF-8 cannot hold it)."""
    try:
        for t in texts:
            t.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def check_common(rec: dict) -> str | None:
    """What is wrong with the fields guide and landmarks records share, or None."""
    if not isinstance(rec.get("scan"), str) or not _is_unicode(rec["scan"]):
        return "scan must be a string"
    for key in ("language", "split"):
        if rec.get(key) is not None and not isinstance(rec[key], str):
            return f"{key} must be a string"
    return None


def check_guide(rec: dict) -> str | None:
    """What is wrong with a guide annotation's fields (all present), or None."""
    if not _is_int(rec["instruction_id"]) or rec["instruction_id"] < 0:
        return "instruction_id must be a non-negative integer"
    if rec["path"] is not None and not _is_str_list(rec["path"]):
        return "path must be a list of view ids"
    words = rec["timed_instruction"]
    if words is not None and not (isinstance(words, list) and all(isinstance(w, dict) for w in words)):
        return "timed_instruction must be a list of objects"
    return check_common(rec)


def language_ok(language: str | None, wanted: str) -> bool:
    """`wanted` is a comma list of prefixes (`en`, `en-US,hi`), or `all`."""
    if wanted == "all":
        return True
    if language is None:
        return False
    return any(language == w or language.startswith(w + "-") for w in (x.strip() for x in wanted.split(",")) if w)


def _flat(a):
    """[n], [n,1] -> [n]."""
    import numpy as np

    a = np.asarray(a)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        raise ValueError(f"expected shape [n] or [n,1], got {list(a.shape)}")
    return a


def read_pose_trace(path: Path) -> tuple[list[str], list[float]]:
    """(pano per snapshot, time per snapshot) of a pose-trace .npz (stored or deflated members)."""
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        if "pano" not in z.files or "time" not in z.files:
            raise ValueError(f"needs `pano` and `time` arrays, has {sorted(z.files)}")
        pano = _flat(z["pano"])
        time = _flat(z["time"]).astype(np.float64)
    if len(pano) != len(time):
        raise ValueError(f"`pano` has {len(pano)} snapshots, `time` {len(time)}")
    if len(pano) == 0:
        raise ValueError("no snapshots")
    views = [p.decode("ascii") if isinstance(p, bytes) else str(p) for p in pano.tolist()]
    views = [v.rstrip("\x00").strip() for v in views]
    times = [float(t) for t in time.tolist()]
    if any(b < a for a, b in zip(times, times[1:])):
        raise ValueError("`time` is not ascending")
    return views, times


def pose_trace_path(root: Path, split: str | None, instruction_id: int) -> Path | None:
    name = f"{int(instruction_id):06d}_guide_pose_trace.npz"
    candidates = []
    if split:
        candidates.append(root / f"rxr_{split}" / name)
    candidates.append(root / name)
    for c in candidates:
        if c.is_file():
            return c
    return None


def has_panorama(data: Path, scan: str, view: str) -> bool:
    """Same lookup as vlloc (src/dataset/panorama.rs), in DATA/<scan> or DATA/v1/scans/<scan>."""
    for base in (data / scan, data / "v1" / "scans" / scan):
        stitched = base / "matterport_stitched_images"
        if any((stitched / f"{view}{ext}").is_file() for ext in (".jpg", ".jpeg", ".png")):
            return True
        if (base / f"{view}_rgb.png").is_file() or (base / "equirect" / f"{view}_rgb.png").is_file():
            return True
        sky = base / "matterport_skybox_images"
        if all((sky / f"{view}_skybox{k}_sami.jpg").is_file() for k in range(6)):
            return True
        if (sky / f"{view}_skybox_small.jpg").is_file():
            return True
    return False


# ---------------------------------------------------------------------------------------------
# Word -> view


def _num(x) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    return float(x)


def word_times(words: list[dict], mode: str = "start") -> list[float | None]:
    """The time of each word (see the module docs); None only when no word of the list is timed."""
    starts = [_num(w.get("start_time")) for w in words]
    ends = [_num(w.get("end_time")) for w in words]
    timed = [s is not None or e is not None for s, e in zip(starts, ends)]
    for i in range(len(words)):  # a word with one of its two times uses it for both
        if starts[i] is None and ends[i] is not None:
            starts[i] = ends[i]
        if ends[i] is None and starts[i] is not None:
            ends[i] = starts[i]
    out: list[float | None] = []
    for i in range(len(words)):
        s, e = starts[i], ends[i]
        if not timed[i]:
            prev = next((j for j in range(i - 1, -1, -1) if timed[j]), None)
            nxt = next((j for j in range(i + 1, len(words)) if timed[j]), None)
            if prev is None and nxt is None:
                out.append(None)
                continue
            if prev is not None and nxt is not None:
                s, e = ends[prev], starts[nxt]
            elif prev is not None:
                s = e = ends[prev]
            else:
                s = e = starts[nxt]
        out.append(s if mode == "start" else (s + e) / 2.0)
    return out


def snapshot_index(times: list[float], t: float) -> int:
    """First i with times[i] >= t; the last snapshot if there is none."""
    i = bisect.bisect_left(times, t)
    return min(i, len(times) - 1)


def guide_pairs(rec: dict, views: list[str], times: list[float], stats: Counter, mode: str = "start",
                has_image=None) -> list[tuple[str, str]]:
    """[(view, text)] of one guide annotation, in transcript order."""
    words = rec.get("timed_instruction") or []
    path = set(rec.get("path") or [])
    scan = rec["scan"]
    ts = word_times(words, mode)
    pairs: list[tuple[str, str]] = []
    run_view: str | None = None
    run: list[str] = []

    def flush():
        nonlocal run_view, run
        if run_view is not None and run:
            text = " ".join(run).strip()
            if text:
                pairs.append((run_view, text))
        run_view, run = None, []

    for w, t in zip(words, ts):
        token = str(w.get("word", "")).strip()
        stats["words"] += 1
        if _num(w.get("start_time")) is None and _num(w.get("end_time")) is None:
            stats["words_untimed"] += 1
        if not token:
            stats["words_empty"] += 1
            continue
        if t is None:
            stats["words_skipped_no_time"] += 1
            flush()
            continue
        view = views[snapshot_index(times, t)]
        if view not in path:
            stats["words_skipped_off_path"] += 1
            flush()
            continue
        if has_image is not None and not has_image(scan, view):
            stats["words_skipped_no_image"] += 1
            flush()
            continue
        if view != run_view:
            flush()
            run_view = view
        run.append(token)
    flush()
    return pairs


# ---------------------------------------------------------------------------------------------
# Commands


def run_guide(args, stats: Counter) -> Iterator[dict]:
    has_image = None
    if args.data:
        cache: dict[tuple[str, str], bool] = {}

        def has_image(scan, view):
            key = (scan, view)
            if key not in cache:
                cache[key] = has_panorama(args.data, scan, view)
            return cache[key]

    for guide in args.guide:
        for n, rec in read_jsonl(guide):
            stats["annotations"] += 1
            missing = [k for k in ("instruction_id", "scan", "path", "timed_instruction") if k not in rec]
            if missing:
                raise SystemExit(f"rxr_pairs: {guide}: line {n}: missing {', '.join(missing)}")
            problem = check_guide(rec)
            if problem:
                raise SystemExit(f"rxr_pairs: {guide}: line {n}: {problem}")
            if args.split and rec.get("split") not in (None, args.split):
                stats["annotations_other_split"] += 1
                continue
            if not language_ok(rec.get("language"), args.language):
                stats["annotations_other_language"] += 1
                continue
            split = args.split or rec.get("split")
            trace = pose_trace_path(args.pose_traces, split, rec["instruction_id"])
            if trace is None:
                stats["annotations_no_pose_trace"] += 1
                if args.strict:
                    raise SystemExit(f"rxr_pairs: no pose trace for instruction {rec['instruction_id']} "
                                     f"under {args.pose_traces}")
                continue
            try:
                views, times = read_pose_trace(trace)
            except Exception as e:  # noqa: BLE001  (a bad file is reported with its name)
                stats["annotations_bad_pose_trace"] += 1
                if args.strict:
                    raise SystemExit(f"rxr_pairs: {trace}: {e}")
                print(f"rxr_pairs: warning: {trace}: {e}; skipped", file=sys.stderr)
                continue
            stats["annotations_used"] += 1
            for k, (view, text) in enumerate(guide_pairs(rec, views, times, stats, args.word_time, has_image)):
                if len(text.split()) < args.min_words:
                    stats["pairs_too_short"] += 1
                    continue
                if not _is_unicode(text):
                    raise SystemExit(f"rxr_pairs: {guide}: line {n}: a word is not valid Unicode")
                yield {"id": f"rxr{rec['instruction_id']}_{k}", "scan": rec["scan"], "view": view, "text": text}


def landmark_records(rec: dict) -> Iterable[tuple[str, str]]:
    """(view, phrase) of one landmarks record, in either accepted shape."""
    if "phrase" in rec or "view" in rec:
        if not isinstance(rec["view"], str):
            raise ValueError("view must be a string")
        yield rec["view"], str(rec["phrase"])
        return
    spans = rec.get("text_spans") or []
    if not isinstance(spans, list):
        raise ValueError("text_spans must be a list")
    panos = rec.get("landmark_source_panos")
    if panos is None:
        indices = rec.get("landmark_source_pano_indices")
        path = rec.get("path")
        if indices is None or path is None:
            raise ValueError("has text_spans but neither landmark_source_panos nor "
                             "landmark_source_pano_indices with path")
        if not _is_str_list(path):
            raise ValueError("path must be a list of view ids")
        if not isinstance(indices, list) or not all(_is_int(i) and 0 <= i < len(path) for i in indices):
            raise ValueError(f"landmark_source_pano_indices must be indices into path (0..{len(path) - 1})")
        panos = [path[i] for i in indices]
    if not _is_str_list(panos):
        raise ValueError("landmark_source_panos must be a list of view ids")
    if len(panos) != len(spans):
        raise ValueError(f"{len(spans)} text_spans but {len(panos)} source panos")
    yield from zip(panos, (str(s) for s in spans))


def run_landmarks(args, stats: Counter) -> Iterator[dict]:
    for src in args.landmarks:
        for n, rec in read_jsonl(src):
            stats["records"] += 1
            if "scan" not in rec:
                raise SystemExit(f"rxr_pairs: {src}: line {n}: missing scan")
            problem = check_common(rec)
            if problem:
                raise SystemExit(f"rxr_pairs: {src}: line {n}: {problem}")
            if args.split and rec.get("split") not in (None, args.split):
                stats["records_other_split"] += 1
                continue
            if "language" in rec and not language_ok(rec["language"], args.language):
                stats["records_other_language"] += 1
                continue
            try:
                items = list(landmark_records(rec))
            except (KeyError, IndexError, ValueError) as e:
                raise SystemExit(f"rxr_pairs: {src}: line {n}: {e}")
            rid = rec.get("instruction_id", f"l{n}")
            for k, (view, phrase) in enumerate(items):
                stats["phrases"] += 1
                phrase = " ".join(phrase.split())
                if not phrase:
                    stats["phrases_empty"] += 1
                    continue
                if args.data and not has_panorama(args.data, rec["scan"], view):
                    stats["phrases_skipped_no_image"] += 1
                    continue
                row = {"id": f"lm{rid}_{k}", "scan": rec["scan"], "view": view, "text": phrase}
                if not _is_unicode(*row.values()):
                    raise SystemExit(f"rxr_pairs: {src}: line {n}: a view, phrase or id is not valid Unicode")
                yield row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    g = sub.add_parser("guide", help="RxR guide annotations + pose traces -> pairs")
    g.add_argument("--guide", type=Path, action="append", required=True,
                   help="rxr_<split>_guide.jsonl(.gz); repeatable")
    g.add_argument("--pose-traces", type=Path, required=True,
                   help="folder holding rxr_<split>/<id:06>_guide_pose_trace.npz (or the .npz files)")
    g.add_argument("--word-time", choices=["start", "mid"], default="start",
                   help="word time: start_time (default) or midpoint of start and end")
    g.add_argument("--min-words", type=int, default=1, help="drop descriptions with fewer words (default 1)")
    g.add_argument("--strict", action="store_true", help="fail on a missing or bad pose trace")
    lm = sub.add_parser("landmarks", help="RxR landmarks (or {scan, view, phrase} JSONL) -> pairs")
    lm.add_argument("--landmarks", type=Path, action="append", required=True,
                    help="rxr_landmarks_<split>_guide.jsonl(.gz) or a {scan, view, phrase} JSONL; repeatable")
    for p in (g, lm):
        p.add_argument("--out", type=Path, required=True, help="output JSONL ('-' for stdout)")
        p.add_argument("--language", default="en",
                       help="language prefixes to keep, comma-separated, or 'all' (default en)")
        p.add_argument("--split", help="keep only records of this split (also picks rxr_<split>/ traces)")
        p.add_argument("--data", type=Path, help="dataset dir: skip views without a panorama there")
        p.add_argument("--json-summary", type=Path, help="write the counts as JSON here")
    args = ap.parse_args(argv)

    stats: Counter = Counter()
    rows = run_guide(args, stats) if args.command == "guide" else run_landmarks(args, stats)
    out = sys.stdout if str(args.out) == "-" else open(args.out, "w", encoding="utf-8")
    scans, views = set(), set()
    try:
        for row in rows:
            out.write(json.dumps(row, ensure_ascii=False) + "\n")
            stats["pairs"] += 1
            scans.add(row["scan"])
            views.add((row["scan"], row["view"]))
    finally:
        if out is not sys.stdout:
            out.close()
    stats["scans"] = len(scans)
    stats["views"] = len(views)
    summary = dict(sorted(stats.items()))
    print("rxr_pairs: " + ", ".join(f"{k} {v}" for k, v in summary.items()), file=sys.stderr)
    if args.json_summary:
        args.json_summary.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
