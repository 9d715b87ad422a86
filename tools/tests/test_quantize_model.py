"""tools/quantize_model.py's layer groups and --keep-fp32 on the tiny fixture model, and the
paired arithmetic of tools/int8_eval.py."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1]
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))
import int8_eval  # noqa: E402
import quantize_model  # noqa: E402

TINY = ROOT / "tests" / "fixtures" / "tiny-clip"


def test_nodes_fall_into_their_layer_groups():
    assert quantize_model.group_of("/m/text_model/encoder/layers.3/mlp/fc1/MatMul") == "layers.03"
    assert quantize_model.group_of("/m/vision_model/encoder/layers.11/self_attn/q_proj/MatMul") == "layers.11"
    assert quantize_model.group_of("/m/text_model/embeddings/token_embedding/Gather") == "embeddings"
    assert quantize_model.group_of("/m/text_projection/MatMul") == "projection"
    keep = ["layers.00", "text:projection", "vision:all"]
    assert quantize_model.groups_for("text", keep) == {"layers.00", "projection"}
    assert quantize_model.groups_for("vision", keep) == {"layers.00", "all"}


def _op_types_by_group(path: Path) -> dict[str, set[str]]:
    import onnx

    model = onnx.load(str(path))
    out: dict[str, set[str]] = {}
    for node in model.graph.node:
        out.setdefault(quantize_model.group_of(node.name), set()).add(node.op_type)
    return out


def test_keep_fp32_leaves_the_named_groups_unquantised(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(TINY, src)
    (src / "view_mode").write_text("squash\n")
    (src / "calibration.json").write_text("{}\n")
    out = tmp_path / "int8"
    config = quantize_model.quantize_model_dir(src, out, keep_fp32=("text:layers.00", "vision:all"), check=False)
    assert config["quantization"]["keep_fp32"] == ["text:layers.00", "vision:all"]
    text = _op_types_by_group(out / "text_model.onnx")
    # Layer 0 keeps its float MatMuls; layer 1 is quantised.
    assert "MatMul" in text["layers.00"] and not any("Integer" in t or "Quantize" in t for t in text["layers.00"])
    assert any("Integer" in t or "Quantize" in t for t in text["layers.01"])
    # A whole tower kept fp32 is the source file, byte for byte.
    assert (out / "vision_model.onnx").read_bytes() == (src / "vision_model.onnx").read_bytes()
    # The rest of the directory goes along, but not a calibration fitted for the fp32 model.
    assert (out / "view_mode").read_text() == "squash\n"
    assert not (out / "calibration.json").exists()


def test_a_group_the_tower_does_not_have_is_refused_with_the_ones_it_has(tmp_path):
    with pytest.raises(SystemExit, match=r"has no layer group layers\.42 \(it has: embeddings, layers\.00"):
        quantize_model.quantize_model_dir(TINY, tmp_path / "int8", keep_fp32=("layers.42",), check=False)


def test_int8_eval_pairs_queries_and_counts_what_int8_lost_and_won():
    def rec(kind, rank):
        return {"kind": kind, "rank": rank}

    fp32 = {"a": rec("single", 1), "b": rec("single", 2), "c": rec("negation", 1), "d": rec("negation", 1)}
    int8 = {"a": rec("single", 1), "b": rec("single", 1), "c": rec("negation", 3), "d": rec("negation", 1),
            "e": rec("single", 1)}  # e: not in both, left out
    rows = {r[0]: r for r in int8_eval.compare(fp32, int8)}
    kind, n, a, b, d, lo, hi, lost, won = rows["single"]
    assert (n, a, b, d, lost, won) == (2, 50.0, 100.0, 50.0, 0, 1)
    assert lo <= d <= hi
    assert rows["negation"][1:5] == (2, 100.0, 50.0, -50.0) and rows["negation"][7:] == (1, 0)
    assert rows["all"][1] == 4 and rows["all"][4] == 0.0
    assert "dialogue" not in rows
