"""Property tests of rxr_pairs.py's readers on arbitrary and mutated input (Hypothesis).

Whatever a guide or landmarks file holds, `rxr_pairs.main` either writes well-formed pairs or
stops with its own error, a SystemExit whose message names the file; never another exception.
Inputs: records near the real formats with any JSON value in any field, lines of junk text,
and gzip files with flipped or cut bytes. Bounded by VLLOC_FUZZ_EXAMPLES examples per test
(default 150; `make fuzz` runs more). The fixture's pose traces give the guide records views.
"""

from __future__ import annotations

import gzip
import json
import os
import sys
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("numpy", reason="rxr_pairs.py reads pose traces with numpy")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

TOOLS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TOOLS))
import rxr_pairs  # noqa: E402

FIX = Path(__file__).resolve().parent / "fixtures" / "rxr"
VIEWS = ["80929af5cf234ae38ac3a2a4e60e4342", "ba27da20782d4e1a825f0a133ad84da9",
         "c0ffee00c0ffee00c0ffee00c0ffee00", "x", ""]

SETTINGS = settings(max_examples=int(os.environ.get("VLLOC_FUZZ_EXAMPLES", "150")), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# Any JSON value, including the ones Python's json writes beyond the standard (NaN, Infinity).
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-2**70, max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def maybe(strategy):
    """The field as the format has it, any JSON value instead, or no field at all."""
    return st.one_of(strategy, json_values, st.just(KeyError))


words = st.fixed_dictionaries({}, optional={
    "word": maybe(st.sampled_from(["You", "are", "in", "a", "kitchen.", " ", ""])),
    "start_time": maybe(st.floats(min_value=-1, max_value=10) | st.integers(0, 10)),
    "end_time": maybe(st.floats(min_value=-1, max_value=10) | st.integers(0, 10)),
})

guide_records = st.fixed_dictionaries({}, optional={
    "instruction_id": maybe(st.sampled_from([4242, 17, 5, 0])),
    "scan": maybe(st.sampled_from(["gZ6f7yhEvPG", "x"])),
    "path": maybe(st.lists(st.sampled_from(VIEWS), max_size=4)),
    "timed_instruction": maybe(st.lists(words | json_values, max_size=8)),
    "language": maybe(st.sampled_from(["en-US", "en", "hi-IN"])),
    "split": maybe(st.sampled_from(["train", "val_seen"])),
})

landmark_records = st.fixed_dictionaries({}, optional={
    "scan": maybe(st.sampled_from(["gZ6f7yhEvPG", "x"])),
    "view": maybe(st.sampled_from(VIEWS)),
    "phrase": maybe(st.text(max_size=20)),
    "instruction_id": maybe(st.integers(0, 99)),
    "language": maybe(st.sampled_from(["en-US", "hi-IN"])),
    "path": maybe(st.lists(st.sampled_from(VIEWS), max_size=4)),
    "text_spans": maybe(st.lists(st.text(max_size=10), max_size=4)),
    "landmark_source_panos": maybe(st.lists(st.sampled_from(VIEWS), max_size=4)),
    "landmark_source_pano_indices": maybe(st.lists(st.integers(-3, 5), max_size=4)),
})


def drop_missing(value):
    """Records drawn with `KeyError` for "no such field" lose those fields."""
    if isinstance(value, dict):
        return {k: drop_missing(v) for k, v in value.items() if v is not KeyError}
    if isinstance(value, list):
        return [drop_missing(v) for v in value]
    return value


def lines(records):
    """A line per record (JSON, or junk text), with blank lines here and there."""
    return st.lists(records.map(lambda r: json.dumps(drop_missing(r)))
                    | st.text(max_size=30) | st.just(""), min_size=1, max_size=6)


def file_bytes(records):
    """The file: plain JSONL, gzipped, or gzipped then damaged (bytes flipped or cut)."""
    text = lines(records).map(lambda ls: "\n".join(ls) + "\n")

    def damage(args):
        data, flips, cut = args
        data = bytearray(data)
        for at, bit in flips:
            if data:
                data[at % len(data)] ^= 1 << bit
        return bytes(data[:cut]) if cut is not None else bytes(data)

    gz = text.map(lambda t: gzip.compress(t.encode("utf-8", "surrogatepass")))
    damaged = st.tuples(gz, st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), max_size=3),
                        st.none() | st.integers(0, 200)).map(damage)
    return st.one_of(text.map(lambda t: t.encode("utf-8", "surrogatepass")), gz, damaged,
                     st.binary(max_size=64))


def run_main(kind: str, data: bytes) -> None:
    """Runs rxr_pairs on `data` as a `kind` file: pairs out, or rxr_pairs' own error."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"input_{kind}.jsonl.gz"
        src.write_bytes(data)
        out = Path(tmp) / "pairs.jsonl"
        if kind == "guide":
            argv = ["guide", "--guide", str(src), "--pose-traces", str(FIX / "pose_traces")]
        else:
            argv = ["landmarks", "--landmarks", str(src)]
        try:
            code = rxr_pairs.main([*argv, "--language", "all", "--out", str(out)])
        except SystemExit as e:
            message = str(e.code)
            assert message.startswith("rxr_pairs: ") and str(src) in message, message
            return
        assert code == 0
        for line in out.read_text(encoding="utf-8").splitlines():
            row = json.loads(line)
            assert set(row) == {"id", "scan", "view", "text"}, row
            assert all(isinstance(v, str) for v in row.values()), row
            assert row["text"].strip(), row


@SETTINGS
@given(file_bytes(guide_records))
def test_guide_files_give_pairs_or_a_named_error(data):
    run_main("guide", data)


@SETTINGS
@given(file_bytes(landmark_records))
def test_landmark_files_give_pairs_or_a_named_error(data):
    run_main("landmarks", data)
