#!/usr/bin/env python3
"""Quantise a vlloc model directory to int8 (ONNX Runtime dynamic quantisation of both towers).

    quantize_model.py SRC OUT                 # int8 copy of the model directory SRC
    export_clip.py --quantize int8 CKPT OUT   # the same, straight from a checkpoint

Needs only onnx, onnxruntime and numpy (no torch, no transformers). OUT is the same layout as SRC
(file names, input and output names and types are unchanged, so vlloc loads it as it is):
text_model.onnx and vision_model.onnx quantised, tokenizer.json and preprocessor_config.json
copied, config.json copied with "precision": "int8" and a "quantization" record (settings,
onnxruntime version, the source model's name) added; vlloc ignores both fields.

An fp32 text tower as torch exports it has its attention fused first, one Attention node a layer
(tools/fuse_attention.py: the same outputs, fewer and larger nodes), which quantize_dynamic turns
into QAttention; --no-fuse-attention, or --op-types without Attention, quantises it as it is.

Each tower is first pre-processed as ONNX Runtime recommends (quant_pre_process: symbolic shape
inference, ORT graph optimisation, ONNX shape inference), then quantised with quantize_dynamic:
weights int8 (signed, symmetric), activations uint8 computed per run, i.e. the u8s8 kernels that
VNNI (and AMX) accelerate. Defaults: MatMul, Attention and Gather (the token embedding) quantised, per-channel
weight scales, reduce_range on (7-bit weights). reduce_range is what ONNX Runtime's documentation
prescribes against the saturation of its u8s8 kernels on x86 CPUs without VNNI (VPMADDUBSW adds two
u8 x s8 products into a saturating int16; with 7-bit weights the pair cannot overflow), so the
same file keeps its accuracy on every x86 CPU and still runs the u8s8 kernels that VNNI
accelerates; per-channel scales win back what the eighth bit gave. Measured on tiny-clip on a
Xeon without VNNI (cosine to the fp32 towers, text / image): per-tensor 0.99742 / 0.99925,
reduce_range 0.99868 / 0.99983, per-channel without reduce_range 0.97306 / 0.99855 (saturated),
per-channel + reduce_range 0.99953 / 0.99984, u8u8 weights 0.99977 / 0.99992 (no saturation either,
but no VNNI kernel: --weight-type QUInt8 for CPUs that never have VNNI).

After writing, the int8 towers are run against SRC's with onnxruntime on a few descriptions and
images; the cosine of every pair is printed and the run fails below --min-cosine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import shutil
import sys
import tempfile
from pathlib import Path

import fuse_attention as fuse_attention_tool  # also turns ONNX Runtime's telemetry off

TEXT_MODEL = "text_model.onnx"
VISION_MODEL = "vision_model.onnx"
COPIED = ("tokenizer.json", "preprocessor_config.json")
CONFIG = "config.json"
CALIBRATION = "calibration.json"
PRECISIONS = ("int8",)

DEFAULT_OP_TYPES = ("MatMul", "Gather", "Attention")
DEFAULT_MIN_COSINE = 0.98

CHECK_TEXTS = [
    "i am in a small bathroom with white tiles, there is a mirror above the sink and a towel next to the shower",
    "i see a double bed with blue sheets, a lamp on the nightstand and the wallpaper is ugly with green stripes",
    "a kitchen with a red kettle",
    "hallway",
]


def group_of(node_name: str) -> str:
    """The layer a node belongs to: 'embeddings', 'layers.NN', 'projection' (or 'other')."""
    m = re.search(r"layers\.(\d+)/", node_name)
    if m:
        return f"layers.{int(m.group(1)):02d}"
    if "embeddings" in node_name:
        return "embeddings"
    if "projection" in node_name:
        return "projection"
    return "other"


def quantisable_nodes(path: Path, op_types=DEFAULT_OP_TYPES) -> dict[str, list[str]]:
    """The nodes quantize_dynamic quantises (the op types, with a weight), by layer group."""
    import onnx

    model = onnx.load(str(path))
    weights = {i.name for i in model.graph.initializer}
    # The weight is MatMul's and Attention's second input and Gather's first (its table): a
    # Gather of a shape by a constant index is not quantised.
    weight_input = {"MatMul": 1, "Attention": 1, "Gather": 0}
    groups: dict[str, list[str]] = {}
    for node in model.graph.node:
        k = weight_input.get(node.op_type)
        if node.op_type in op_types and k is not None and len(node.input) > k and node.input[k] in weights:
            groups.setdefault(group_of(node.name), []).append(node.name)
    return dict(sorted(groups.items()))


def groups_for(tower: str, keep_fp32) -> set[str]:
    """The groups of `tower` ('text' or 'vision') that --keep-fp32 names: 'layers.00' for both
    towers, 'text:layers.00' for one, 'vision:all' for a whole tower."""
    chosen = set()
    for item in keep_fp32 or ():
        where, _, group = item.rpartition(":")
        if where in ("", tower):
            chosen.add(group)
    return chosen


def _signature(model) -> tuple:
    def io(values):
        return [(v.name, v.type.tensor_type.elem_type, len(v.type.tensor_type.shape.dim)) for v in values]

    inits = {i.name for i in model.graph.initializer}
    return io([i for i in model.graph.input if i.name not in inits]), io(model.graph.output)


def quantize_tower(src: Path, out: Path, op_types=DEFAULT_OP_TYPES, per_channel: bool = True,
                   weight_type: str = "QInt8", reduce_range: bool = True, preprocess: bool = True,
                   nodes_to_exclude=None, keep_groups=()) -> None:
    """One ONNX file -> its dynamically quantised version, signature checked unchanged.
    `keep_groups`: layer groups (group_of) left fp32; 'all' copies the tower as it is."""
    if "all" in keep_groups:
        shutil.copyfile(src, out)
        return
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src, out = Path(src).resolve(), Path(out).resolve()
    with tempfile.TemporaryDirectory() as tmp, contextlib.chdir(tmp):
        # In a scratch working directory: the shape inference steps can leave temporary files
        # (sym_shape_infer_temp.onnx, <uuid>.data) in the current directory when they fail.
        model_in = src
        if preprocess:
            model_in = Path(tmp) / "pre.onnx"
            # auto_merge: the text tower's causal mask leaves symbolic shape inference incomplete without it.
            quant_pre_process(str(src), str(model_in), auto_merge=True)
        nodes_to_exclude = list(nodes_to_exclude or [])
        if keep_groups:
            # Reading the graph's nodes loads the whole model once more: only when asked.
            groups = quantisable_nodes(model_in, op_types)
            unknown = set(keep_groups) - set(groups)
            if unknown:
                raise SystemExit(f"quantize_model: {src.name} has no layer group {', '.join(sorted(unknown))} "
                                 f"(it has: {', '.join(groups)})")
            nodes_to_exclude += [n for g in keep_groups for n in groups[g]]
        quantize_dynamic(str(model_in), str(out), op_types_to_quantize=list(op_types), per_channel=per_channel,
                         reduce_range=reduce_range, weight_type=QuantType[weight_type],
                         nodes_to_exclude=nodes_to_exclude)
    before = _signature(onnx.load(str(src), load_external_data=False))
    after = _signature(onnx.load(str(out), load_external_data=False))
    if before != after:
        raise SystemExit(f"quantize_model: {out} changed the signature of {src}: {before} -> {after}")


def _sessions(path: Path, threads: int = 2):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _normalized(x):
    import numpy as np

    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def check_images(image_size: int):
    """A few deterministic pixel_values batches: smooth colour fields and noise, normalised as CLIP."""
    import numpy as np

    rng = np.random.default_rng(0)
    mean = np.array([0.48145466, 0.4578275, 0.40821073], dtype=np.float32)[:, None, None]
    std = np.array([0.26862954, 0.26130258, 0.27577711], dtype=np.float32)[:, None, None]
    yy, xx = np.mgrid[0:image_size, 0:image_size].astype(np.float32) / image_size
    images = []
    for k in range(4):
        c = rng.uniform(0, 1, size=(3, 1, 1)).astype(np.float32)
        smooth = np.clip(c + 0.4 * np.sin((k + 1) * 3.0 * xx + k) * np.cos((k + 2) * 2.0 * yy), 0, 1)
        images.append(smooth)
    images.append(rng.uniform(0, 1, size=(3, image_size, image_size)).astype(np.float32))
    return ((np.stack(images) - mean) / std).astype(np.float32)


def compare(src_dir: Path, out_dir: Path, texts=CHECK_TEXTS, threads: int = 2) -> dict:
    """Cosines of the quantised towers' embeddings against the source model's."""
    import numpy as np
    from tokenizers import Tokenizer

    config = json.loads((src_dir / CONFIG).read_text())
    tok = Tokenizer.from_file(str(src_dir / "tokenizer.json"))
    tok.no_padding()
    tok.enable_truncation(int(config.get("max_position_embeddings", 77)))
    report = {"text": [], "image": []}
    ref_t, got_t = _sessions(src_dir / TEXT_MODEL, threads), _sessions(out_dir / TEXT_MODEL, threads)
    for t in texts:
        ids = np.array([tok.encode(t).ids], dtype=np.int64)
        feeds = {"input_ids": ids, "attention_mask": np.ones_like(ids)}
        a = _normalized(ref_t.run(["text_embeds"], feeds)[0])[0]
        b = _normalized(got_t.run(["text_embeds"], feeds)[0])[0]
        report["text"].append(float(a @ b))
    ref_v, got_v = _sessions(src_dir / VISION_MODEL, threads), _sessions(out_dir / VISION_MODEL, threads)
    pixels = check_images(int(config.get("image_size", 224)))
    a = _normalized(ref_v.run(["image_embeds"], {"pixel_values": pixels})[0])
    b = _normalized(got_v.run(["image_embeds"], {"pixel_values": pixels})[0])
    report["image"] = [float(x) for x in (a * b).sum(-1)]
    return report


def quantize_model_dir(src: Path, out: Path, precision: str = "int8", op_types=DEFAULT_OP_TYPES,
                       per_channel: bool = True, weight_type: str = "QInt8", reduce_range: bool = True,
                       preprocess: bool = True, min_cosine: float | None = DEFAULT_MIN_COSINE,
                       check: bool = True, keep_fp32=(), fuse_attention: bool = True) -> dict:
    """SRC (a vlloc model directory) -> OUT, the same layout with int8 towers. Returns config.json."""
    import onnxruntime

    if precision not in PRECISIONS:
        raise SystemExit(f"quantize_model: unknown precision {precision!r} (known: {', '.join(PRECISIONS)})")
    src, out = Path(src), Path(out)
    missing = [f for f in (CONFIG, TEXT_MODEL, VISION_MODEL, *COPIED) if not (src / f).is_file()]
    if missing:
        raise SystemExit(f"quantize_model: {src} is not a vlloc model directory (missing {', '.join(missing)})")
    if src.resolve() == out.resolve():
        raise SystemExit("quantize_model: SRC and OUT must differ")
    config = json.loads((src / CONFIG).read_text())
    if config.get("precision", "fp32") != "fp32":
        raise SystemExit(f"quantize_model: {src} is already {config['precision']}; quantise the fp32 model")
    out.mkdir(parents=True, exist_ok=True)
    settings = {"method": "onnxruntime.quantization.quantize_dynamic", "weight_type": weight_type,
                "activation_type": "QUInt8", "per_channel": per_channel, "reduce_range": reduce_range,
                "op_types": list(op_types), "pre_process": preprocess, "keep_fp32": list(keep_fp32),
                "onnxruntime": onnxruntime.__version__}
    # Fused only when Attention is quantised: op types without it (an older recipe's MatMul,Gather)
    # then quantise the q, k and v products as before instead of leaving a float Attention.
    fuse = fuse_attention and "Attention" in op_types
    fused = 0
    with tempfile.TemporaryDirectory() as tmp:
        text = src / TEXT_MODEL
        if fuse:
            # One Attention node a layer, which quantize_dynamic makes a QAttention (see
            # fuse_attention.py); a tower with none to fuse (already fused) is copied as it is.
            text = Path(tmp) / TEXT_MODEL
            fused = fuse_attention_tool.fuse_tower(src, src / TEXT_MODEL, text)
            if fused:
                config["text_attention"] = "fused"
        for tower, tower_src, name in (("text", text, TEXT_MODEL), ("vision", src / VISION_MODEL, VISION_MODEL)):
            quantize_tower(tower_src, out / name, op_types, per_channel, weight_type, reduce_range, preprocess,
                           keep_groups=sorted(groups_for(tower, keep_fp32)))
    for name in COPIED:
        shutil.copyfile(src / name, out / name)
    # The rest of the directory (the demo model's view_mode, clip_config.json) goes along; not
    # a calibration, fitted to the source's scores and fingerprint: refit it on the int8 model.
    for f in sorted(src.iterdir()):
        if f.is_file() and f.name not in (CONFIG, TEXT_MODEL, VISION_MODEL, CALIBRATION, "README.md", *COPIED):
            shutil.copyfile(f, out / f.name)
    if (src / CALIBRATION).is_file():
        print(f"quantize_model: {CALIBRATION} not copied (fitted for the fp32 model): refit it with "
              "vlloc calibrate on validation buildings indexed with the int8 model")
    config["precision"] = precision
    # What was done, not only what was asked: layers fused here (0: none matched, or already fused).
    settings["fuse_attention"] = {"asked": fuse_attention, "layers_fused": fused}
    config["quantization"] = dict(settings, source_model=config.get("name") or config.get("source") or src.name)
    if config.get("name"):
        config["name"] = f"{config['name']}-{precision}"
    (out / CONFIG).write_text(json.dumps(config, indent=2) + "\n")
    sizes = {n: (src / n).stat().st_size / 1e6 for n in (TEXT_MODEL, VISION_MODEL)}
    qsizes = {n: (out / n).stat().st_size / 1e6 for n in (TEXT_MODEL, VISION_MODEL)}
    print("quantize_model: " + ", ".join(f"{n} {sizes[n]:.1f} -> {qsizes[n]:.1f} MB" for n in sizes))
    if check:
        report = compare(src, out)
        lo = min(report["text"] + report["image"])
        print(f"quantize_model: cosine {precision} vs fp32 towers: text min {min(report['text']):.5f}, "
              f"image min {min(report['image']):.5f}")
        if min_cosine is not None and lo < min_cosine:
            raise SystemExit(f"quantize_model: {out} is too far from {src} (cosine {lo:.4f} < {min_cosine}); "
                             "the quantised towers are left there for inspection")
    print(f"quantize_model: wrote {out} ({precision})")
    return config


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The quantisation settings, shared with export_clip.py --quantize."""
    ap.add_argument("--op-types", default=",".join(DEFAULT_OP_TYPES),
                    help="operator types to quantise, comma-separated (default %(default)s)")
    ap.add_argument("--per-tensor", dest="per_channel", action="store_false",
                    help="one weight scale per tensor (default: per output channel)")
    ap.add_argument("--weight-type", choices=["QInt8", "QUInt8"], default="QInt8",
                    help="weight type (default %(default)s: u8s8 kernels, fast with VNNI)")
    ap.add_argument("--full-range", dest="reduce_range", action="store_false",
                    help="8-bit weights (default 7-bit: u8s8 products saturate on x86 CPUs without VNNI)")
    ap.add_argument("--no-pre-process", action="store_true", help="skip quant_pre_process")
    ap.add_argument("--keep-fp32", default="",
                    help="layer groups left fp32, comma-separated: embeddings, layers.NN, projection, all; "
                         "'text:' or 'vision:' before one names a tower (default: none; "
                         "tools/quantize_layers.py measures each group)")
    ap.add_argument("--min-cosine", type=float, default=DEFAULT_MIN_COSINE,
                    help="fail if an int8 embedding's cosine to the source's is below this (default %(default)s)")


def settings_from(args) -> dict:
    return dict(op_types=tuple(t for t in args.op_types.split(",") if t), per_channel=args.per_channel,
                weight_type=args.weight_type, reduce_range=args.reduce_range, preprocess=not args.no_pre_process,
                min_cosine=args.min_cosine, keep_fp32=tuple(g for g in args.keep_fp32.split(",") if g),
                fuse_attention=getattr(args, "fuse_attention", True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("src", type=Path, help="vlloc model directory (fp32)")
    ap.add_argument("out", type=Path, help="output model directory")
    ap.add_argument("--precision", choices=PRECISIONS, default="int8")
    fuse_attention_tool.add_argument(ap)
    add_arguments(ap)
    args = ap.parse_args()
    quantize_model_dir(args.src, args.out, args.precision, **settings_from(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
