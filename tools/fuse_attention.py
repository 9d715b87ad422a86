#!/usr/bin/env python3
"""Fuse the text tower's self-attention into ONNX Runtime's Attention operator.

    fuse_attention.py SRC OUT     # a copy of the model directory SRC with a fused text tower

export_clip.py and quantize_model.py call this themselves; the command is for a model exported
before them. Needs only onnx, onnxruntime and numpy.

Why: the eager attention that torch exports is, per layer, three projections and some forty
small nodes (the shape arithmetic of the head split, four transposes, the scale, the mask,
softmax, two batched products). A description is short (the tower runs at its own length), so
those nodes cost about as much as the products; ONNX Runtime's own optimiser does not fuse this
pattern, nor does onnxruntime.transformers' (model type clip). Each layer becomes one
com.microsoft.Attention node: the three projections packed into one product, causal masking
(`unidirectional`) and the padding mask (the `attention_mask` input, as int32). quantize_dynamic
turns it into QAttention, which quantises the layer's input once for the packed product.

The rewrite is checked, never trusted: the fused tower is run beside the source one on the model's
own tokenizer (single descriptions and a padded batch), and nothing is written unless the outputs
agree to within 1e-5 of their scale (on ONNX Runtime 1.31 they are bit-identical: the same MLAS
products and softmax run in both). A layer whose nodes are not the eager pattern (other names,
weights that are not constants, a scale other than 1/sqrt(head size)) is left as it is.

One difference is left by design: a query row that may see no key at all (an all-zero mask, or a
left-padded batch pooled on a padding token) attends evenly to every key in the eager tower and
only to the past in the fused one. vlloc pads on the right and its first token is always seen, so
it never meets such a row (the check's padded batch is vlloc's layout).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

# ONNX Runtime 1.31 writes a telemetry device id and upload queue into the user's cache when it
# starts, unless this is set first (as the vlloc binary does for itself). Set here, at import,
# for the tools that import this module before they load onnxruntime (export_clip.py,
# quantize_model.py and through it quantize_layers.py).
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

TEXT_MODEL = "text_model.onnx"
CONFIG = "config.json"
CALIBRATION = "calibration.json"
MASK_INPUT = "attention_mask"
MASK_INT32 = "attention_mask_int32"
MS_DOMAIN = "com.microsoft"
# Relative to the largest output magnitude: far above float rounding, far below any real change.
TOLERANCE = 1e-5

CHECK_TEXTS = [
    "i am in a small bathroom with white tiles, there is a mirror above the sink and a towel next to the shower",
    "a kitchen with a red kettle",
    "hallway",
]

_LAYER = re.compile(r"^(.*/layers\.\d+/self_attn/)q_proj/MatMul$")


class _Graph:
    """Lookups over one ONNX graph: producers, constants (through Identity), nodes by name."""

    def __init__(self, graph):
        from onnx import numpy_helper

        self.graph = graph
        self.producer = {o: n for n in graph.node for o in n.output}
        self.by_name = {n.name: n for n in graph.node}
        self.initializers = {i.name: i for i in graph.initializer}
        self._to_array = numpy_helper.to_array

    def constant(self, name: str):
        """The value of `name` if it is a constant (initializer, Constant, Identity of one), else None."""
        while name not in self.initializers:
            node = self.producer.get(name)
            if node is None:
                return None
            if node.op_type == "Identity":
                name = node.input[0]
            elif node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
                return self._to_array(node.attribute[0].t)
            else:
                return None
        return self._to_array(self.initializers[name])


def _heads(g: _Graph, prefix: str, hidden: int) -> int | None:
    """The head count of the layer's head split, from the constant dims of the q Reshape's target."""
    reshape = g.by_name.get(prefix + "Reshape")
    if reshape is None or reshape.op_type != "Reshape" or len(reshape.input) < 2:
        return None
    concat = g.producer.get(reshape.input[1])
    if concat is None or concat.op_type != "Concat" or len(concat.input) != 4:
        return None
    dims = [g.constant(i) for i in concat.input[2:]]
    if any(d is None or d.size != 1 for d in dims):
        return None
    heads, head_size = (int(d.reshape(-1)[0]) for d in dims)
    if heads == -1 and head_size > 0 and hidden % head_size == 0:
        heads = hidden // head_size  # the export's view(batch, sequence, -1, head_size)
    return heads if heads > 0 and heads * head_size == hidden else None


def _layer(g: _Graph, prefix: str):
    """(input, packed weight, packed bias, heads, output) of one eager attention layer, or None."""
    import numpy as np

    names = {k: (prefix + f"{k}_proj/MatMul", prefix + f"{k}_proj/Add") for k in "qkv"}
    nodes = {k: (g.by_name.get(m), g.by_name.get(a)) for k, (m, a) in names.items()}
    out_proj = g.by_name.get(prefix + "out_proj/MatMul")
    scale = g.by_name.get(prefix + "Mul")
    if out_proj is None or scale is None or any(m is None or a is None for m, a in nodes.values()):
        return None
    x = nodes["q"][0].input[0]
    weights, biases = [], []
    for matmul, add in nodes.values():
        if matmul.op_type != "MatMul" or add.op_type != "Add" or matmul.input[0] != x:
            return None
        w = g.constant(matmul.input[1])
        others = [i for i in add.input if i != matmul.output[0]]
        b = g.constant(others[0]) if len(others) == 1 else None
        if w is None or b is None or w.ndim != 2 or w.shape[0] != w.shape[1] or b.shape != (w.shape[1],):
            return None
        weights.append(w)
        biases.append(b)
    hidden = weights[0].shape[0]
    if any(w.shape != (hidden, hidden) for w in weights):
        return None
    heads = _heads(g, prefix, hidden)
    if heads is None:
        return None
    # The Attention operator scales by 1/sqrt(head size); a layer scaled otherwise stays eager.
    factor = next((g.constant(i) for i in scale.input if g.constant(i) is not None), None)
    if factor is None or factor.size != 1 or abs(float(factor.reshape(-1)[0]) * (hidden / heads) ** 0.5 - 1) > 1e-6:
        return None
    weight = np.concatenate(weights, axis=1).astype(np.float32)
    bias = np.concatenate(biases).astype(np.float32)
    return x, weight, bias, heads, out_proj.input[0]


def _prune(model) -> None:
    """Keeps the nodes the outputs need, in topological order, and the initializers they read."""
    g = model.graph
    producer = {o: n for n in g.node for o in n.output}
    order, seen, stack = [], set(), [producer[o.name] for o in g.output if o.name in producer]
    # Iterative depth-first post-order: a 12-layer tower is too deep for Python's recursion.
    while stack:
        node = stack[-1]
        if id(node) in seen:
            stack.pop()
            continue
        pending = [producer[i] for i in node.input if i in producer and id(producer[i]) not in seen]
        if pending:
            stack.extend(pending)
            continue
        seen.add(id(node))
        order.append(node)
        stack.pop()
    used = {i for n in order for i in n.input}
    initializers = [i for i in g.initializer if i.name in used]
    del g.node[:]
    g.node.extend(order)
    del g.initializer[:]
    g.initializer.extend(initializers)


def fuse(model) -> int:
    """Rewrites every eager self-attention layer of an ONNX text tower (in place); returns how
    many were fused. The model must have an `attention_mask` input."""
    import onnx
    from onnx import helper, numpy_helper

    g = _Graph(model.graph)
    if MASK_INPUT not in {i.name for i in model.graph.input}:
        return 0
    layers = []
    for node in model.graph.node:
        match = _LAYER.match(node.name)
        found = _layer(g, match.group(1)) if match else None
        if found is not None:
            layers.append((match.group(1), *found))
    if not layers:
        return 0
    nodes = [helper.make_node("Cast", [MASK_INPUT], [MASK_INT32], name="/fused/attention_mask/Cast",
                              to=onnx.TensorProto.INT32)]
    for prefix, x, weight, bias, heads, output in layers:
        w, b = prefix + "qkv_proj/weight", prefix + "qkv_proj/bias"
        model.graph.initializer.extend([numpy_helper.from_array(weight, w), numpy_helper.from_array(bias, b)])
        # The eager subgraph's last node gives its output up; pruning then drops the subgraph.
        g.producer[output].output[list(g.producer[output].output).index(output)] = output + "/unfused"
        nodes.append(helper.make_node("Attention", [x, w, b, MASK_INT32], [output], name=prefix + "Attention",
                                      domain=MS_DOMAIN, num_heads=heads, unidirectional=1))
    model.graph.node.extend(nodes)
    if not any(o.domain == MS_DOMAIN for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid(MS_DOMAIN, 1))
    _prune(model)
    return len(layers)


def _check_inputs(model_dir: Path):
    """The model's own tokenizer on CHECK_TEXTS: each alone, and all three as one padded batch."""
    import numpy as np
    from tokenizers import Tokenizer

    config = json.loads((model_dir / CONFIG).read_text())
    tok = Tokenizer.from_file(str(model_dir / "tokenizer.json"))
    tok.no_padding()
    tok.enable_truncation(int(config.get("max_position_embeddings", 77)))
    encoded = [tok.encode(t).ids for t in CHECK_TEXTS]
    feeds = []
    for ids in encoded:
        ids = np.array([ids], dtype=np.int64)
        feeds.append({"input_ids": ids, MASK_INPUT: np.ones_like(ids)})
    width = max(map(len, encoded))
    ids = np.full((len(encoded), width), int(config.get("pad_token_id", 0)), dtype=np.int64)
    mask = np.zeros_like(ids)
    for row, e in enumerate(encoded):
        ids[row, : len(e)] = e
        mask[row, : len(e)] = 1
    feeds.append({"input_ids": ids, MASK_INPUT: mask})
    return feeds


def largest_difference(model_dir: Path, a: Path, b: Path) -> float:
    """The largest |a - b| over the check inputs, relative to the largest |a|."""
    import numpy as np
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sessions = [ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"]) for p in (a, b)]
    worst = 0.0
    for feeds in _check_inputs(model_dir):
        x, y = (s.run(None, feeds)[0] for s in sessions)
        worst = max(worst, float(np.abs(x - y).max() / max(np.abs(x).max(), 1e-30)))
    return worst


def fuse_tower(model_dir: Path, src: Path, out: Path) -> int:
    """src (the text tower of model_dir) -> out, fused and checked; returns the layers fused
    (0: out is a copy of src)."""
    import onnx

    model = onnx.load(str(src))
    fused = fuse(model)
    if not fused:
        if Path(src).resolve() != Path(out).resolve():
            shutil.copyfile(src, out)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        candidate = Path(tmp) / TEXT_MODEL
        onnx.save(model, str(candidate))
        diff = largest_difference(model_dir, src, candidate)
        if diff > TOLERANCE:
            raise SystemExit(f"fuse_attention: the fused {src} differs from it by {diff:.2e} of its scale "
                             f"(at most {TOLERANCE} allowed); nothing written "
                             "(--no-fuse-attention leaves it as exported)")
        shutil.copyfile(candidate, out)
    return fused


def fuse_model_dir(src: Path, out: Path) -> int:
    """SRC -> OUT (new, or an empty directory), written whole or not at all; returns the layers fused."""
    src, out = Path(src), Path(out)
    if src.resolve() == out.resolve():
        raise SystemExit("fuse_attention: SRC and OUT must differ")
    missing = [f for f in (CONFIG, TEXT_MODEL, "tokenizer.json") if not (src / f).is_file()]
    if missing:
        raise SystemExit(f"fuse_attention: {src} is not a vlloc model directory (missing {', '.join(missing)})")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SystemExit(f"fuse_attention: {out} exists and is not an empty directory; nothing written")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    staging.chmod(0o777 & ~umask)  # a directory as mkdir makes it, not mkdtemp's 0700
    try:
        # Not a calibration: it is fitted to the source's fingerprint, which the new tower changes.
        for f in sorted(src.iterdir()):
            if f.is_file() and f.name not in (TEXT_MODEL, CONFIG, CALIBRATION):
                shutil.copyfile(f, staging / f.name)
        fused = fuse_tower(src, src / TEXT_MODEL, staging / TEXT_MODEL)
        config = json.loads((src / CONFIG).read_text())
        if fused:
            config["text_attention"] = "fused"
        (staging / CONFIG).write_text(json.dumps(config, indent=2) + "\n")
        os.replace(staging, out)  # rename(2) takes the place of an empty directory too
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return fused


def add_argument(ap: argparse.ArgumentParser) -> None:
    """--no-fuse-attention, for export_clip.py and quantize_model.py."""
    ap.add_argument("--no-fuse-attention", dest="fuse_attention", action="store_false",
                    help="leave the text tower's attention as torch exports it (default: one fused "
                         "Attention node a layer, tools/fuse_attention.py)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path, help="vlloc model directory")
    ap.add_argument("out", type=Path, help="output model directory")
    args = ap.parse_args()
    fused = fuse_model_dir(args.src, args.out)
    print(f"fuse_attention: wrote {args.out} ({fused} attention layers fused)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
