"""tools/fuse_attention.py on the tiny fixture model: every layer fused, the outputs those of
transformers (the golden embeddings) and of the tower as exported, a layer off the pattern left
eager, int8 through QAttention, and vlloc itself embedding with the fused tower."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

TOOLS = Path(__file__).resolve().parents[1]
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))
import fuse_attention  # noqa: E402
import quantize_model  # noqa: E402
from vlloc_build import vlloc_binary  # noqa: E402 (tools/tests, on pytest's path)

TINY = ROOT / "tests" / "fixtures" / "tiny-clip"
GOLDEN = ROOT / "tests" / "fixtures" / "tiny-clip-golden" / "golden.json"


def _ops(path: Path) -> Counter:
    import onnx

    return Counter(n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node)


def _session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def fused(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fused")
    assert fuse_attention.fuse_model_dir(TINY, out) == 2  # tiny-clip's text tower has two layers
    return out


def test_every_layer_becomes_one_attention_node(fused, tmp_path):
    ops = _ops(fused / "text_model.onnx")
    assert ops["Attention"] == 2
    assert "Softmax" not in ops and "Transpose" not in ops
    assert sum(ops.values()) < sum(_ops(TINY / "text_model.onnx").values()) / 2
    assert json.loads((fused / "config.json").read_text())["text_attention"] == "fused"
    # A fused tower has nothing left to fuse: fusing it again copies it as it is.
    again = tmp_path / "again.onnx"
    assert fuse_attention.fuse_tower(fused, fused / "text_model.onnx", again) == 0
    assert again.read_bytes() == (fused / "text_model.onnx").read_bytes()


def test_the_fused_tower_gives_the_outputs_of_the_exported_one_and_of_transformers(fused):
    assert fuse_attention.largest_difference(TINY, TINY / "text_model.onnx", fused / "text_model.onnx") <= 1e-6
    golden = json.loads(GOLDEN.read_text())
    session = _session(fused / "text_model.onnx")
    ids = [t["ids"] for t in golden["texts"]]
    width = max(map(len, ids))
    batch = np.full((len(ids), width), json.loads((TINY / "config.json").read_text())["pad_token_id"], np.int64)
    mask = np.zeros_like(batch)
    for row, t in enumerate(ids):
        batch[row, : len(t)] = t
        mask[row, : len(t)] = 1
    # Alone and as one padded batch (the padding mask reaches the fused node as int32).
    padded = session.run(None, {"input_ids": batch, "attention_mask": mask})[0]
    for row, t in enumerate(golden["texts"]):
        one = np.array([t["ids"]], dtype=np.int64)
        alone = session.run(None, {"input_ids": one, "attention_mask": np.ones_like(one)})[0][0]
        want = np.array(t["embedding"], dtype=np.float32)
        for got in (alone, padded[row]):
            got = got / np.linalg.norm(got)
            assert np.abs(got - want).max() <= 1e-4, t["text"]


def test_a_layer_off_the_pattern_stays_as_exported():
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(TINY / "text_model.onnx"))
    g = fuse_attention._Graph(model.graph)
    scale = g.by_name["/m/text_model/encoder/layers.0/self_attn/Mul"]
    # Layer 0's scale doubled: the Attention operator could not express it.
    name = next(i for i in scale.input if g.constant(i) is not None)
    doubled = numpy_helper.from_array(2 * g.constant(name), name + "/doubled")
    model.graph.initializer.append(doubled)
    scale.input[list(scale.input).index(name)] = doubled.name
    assert fuse_attention.fuse(model) == 1
    names = [n.name for n in model.graph.node if n.op_type == "Attention"]
    assert names == ["/m/text_model/encoder/layers.1/self_attn/Attention"]
    assert any(n.op_type == "Softmax" and "layers.0/" in n.name for n in model.graph.node)


def test_the_head_count_is_read_when_the_export_names_it():
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(TINY / "text_model.onnx"))
    g = fuse_attention._Graph(model.graph)
    prefix = "/m/text_model/encoder/layers.0/self_attn/"
    concat = g.producer[g.by_name[prefix + "Reshape"].input[1]]
    # Older exports give view(batch, sequence, heads, head_size) the heads, not -1.
    assert int(g.constant(concat.input[2]).reshape(-1)[0]) == -1
    explicit = numpy_helper.from_array(np.array([2], dtype=np.int64), prefix + "heads")
    model.graph.initializer.append(explicit)
    concat.input[2] = explicit.name
    assert fuse_attention._heads(fuse_attention._Graph(model.graph), prefix, 32) == 2
    assert fuse_attention.fuse(model) == 2
    heads = {n.name: n.attribute[0].i for n in model.graph.node if n.op_type == "Attention"}
    assert set(heads.values()) == {2}


def test_the_check_catches_a_wrong_rewrite(fused, tmp_path):
    import onnx

    # The real comparison, not a stub: the fused tower with one head, and without the causal mask.
    for attribute, value in (("num_heads", 1), ("unidirectional", 0)):
        model = onnx.load(str(fused / "text_model.onnx"))
        node = next(n for n in model.graph.node if n.op_type == "Attention")
        next(a for a in node.attribute if a.name == attribute).i = value
        wrong = tmp_path / f"{attribute}.onnx"
        onnx.save(model, str(wrong))
        assert fuse_attention.largest_difference(TINY, TINY / "text_model.onnx", wrong) > 100 * fuse_attention.TOLERANCE


def test_a_model_directory_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit, match="exists and is not an empty directory"):
        fuse_attention.fuse_model_dir(TINY, taken)
    assert [f.name for f in taken.iterdir()] == ["keep.txt"]
    monkeypatch.setattr(fuse_attention, "largest_difference", lambda *_: 1e-3)
    with pytest.raises(SystemExit, match="nothing written"):
        fuse_attention.fuse_model_dir(TINY, tmp_path / "new")
    assert sorted(f.name for f in tmp_path.iterdir()) == ["taken"]  # no OUT, no staging left behind


def test_a_fusion_that_changes_the_outputs_is_refused_and_writes_nothing(tmp_path, monkeypatch):
    out = tmp_path / "text_model.onnx"
    monkeypatch.setattr(fuse_attention, "largest_difference", lambda *_: 1e-3)
    with pytest.raises(SystemExit, match=r"differs from it by 1\.00e-03 of its scale"):
        fuse_attention.fuse_tower(TINY, TINY / "text_model.onnx", out)
    assert not out.exists()


def test_int8_quantises_the_fused_attention_and_can_leave_it_eager(tmp_path):
    config = quantize_model.quantize_model_dir(TINY, tmp_path / "int8", check=False)
    assert config["text_attention"] == "fused"
    assert config["quantization"]["fuse_attention"] == {"asked": True, "layers_fused": 2}
    assert _ops(tmp_path / "int8" / "text_model.onnx")["QAttention"] == 2
    config = quantize_model.quantize_model_dir(TINY, tmp_path / "eager", check=False, fuse_attention=False)
    assert "text_attention" not in config
    ops = _ops(tmp_path / "eager" / "text_model.onnx")
    assert "QAttention" not in ops and ops["Softmax"] == 2
    # QAttention keeps the padding mask and the causal order: its padded batch is the eager int8 tower's.
    fused_int8, eager_int8 = (_session(tmp_path / d / "text_model.onnx") for d in ("int8", "eager"))
    for feeds in fuse_attention._check_inputs(TINY):
        a, b = (s.run(None, feeds)[0] for s in (fused_int8, eager_int8))
        assert np.abs(a - b).max() <= 1e-4 * np.abs(b).max()
    # An older recipe's op types, without Attention: the q, k, v products quantised as before.
    config = quantize_model.quantize_model_dir(TINY, tmp_path / "old", check=False, op_types=("MatMul", "Gather"))
    assert "text_attention" not in config and config["quantization"]["fuse_attention"]["layers_fused"] == 0
    assert "Attention" not in _ops(tmp_path / "old" / "text_model.onnx")


@pytest.mark.skipif(vlloc_binary() is None, reason="no vlloc binary built (cargo build)")
def test_vlloc_embeds_the_same_with_the_fused_tower(fused):
    texts = ["a kitchen with a red kettle", "hallway", "i am in a small bathroom with white tiles and a mirror"]

    def embed(model: Path) -> list:
        args = [str(vlloc_binary()), "embed", "--model", str(model), "--json"]
        for t in texts:
            args += ["--text", t]
        out = subprocess.run(args, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return [json.loads(line) for line in out.stdout.splitlines()]  # one JSON document a text

    got, want = embed(fused), embed(TINY)
    assert [e["text"] for e in got] == texts
    assert [e["token_ids"] for e in got] == [e["token_ids"] for e in want]
    # ONNX Runtime's CPU kernels give the fused tower bit-identical products here; allow a rounding.
    for g, w in zip(got, want):
        assert np.abs(np.array(g["embedding"]) - np.array(w["embedding"])).max() <= 1e-6, g["text"]
