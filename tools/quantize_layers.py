#!/usr/bin/env python3
"""Which layers of a CLIP model lose what under int8: quantise one layer at a time, measure each.

    quantize_layers.py MODEL DATA [--max-texts N] [--markdown]

MODEL is a vlloc model directory (fp32); DATA a `vlloc synth` dataset (its queries.jsonl and
panoramas), never the held-out buildings a recipe is judged on. For each tower, every layer
group (the embeddings, each encoder block, the final projection) is quantised on its own with
quantize_model.py's settings, all else left fp32, and compared with the fp32 tower:

- cosine: the mean and the lowest cosine of the group-quantised embeddings to fp32's;
- top-1 kept: the share of descriptions whose best view (among their own scan's panoramas) is
  the same as with both towers fp32, the other tower fp32. This is the quantity the held-out
  hits@1 moves with; the cosines say how far the vectors moved.

The last rows quantise the whole tower, and the whole tower but for the groups given with
--keep (what `quantize_model.py --keep-fp32` would write). Panoramas are squashed to the model's
image size (the demo model's view mode), with CLIP's normalisation, by PIL: a stand-in for
vlloc's preprocessing that is close enough to rank layers, not to reproduce vlloc's vectors.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quantize_model  # noqa: E402  (through fuse_attention, ONNX Runtime's telemetry off)

MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)


def load_inputs(model_dir: Path, data: Path, max_texts: int):
    """Descriptions (tokenised) with their scans, and each scan's panoramas as pixel arrays."""
    import numpy as np
    from PIL import Image
    from tokenizers import Tokenizer

    config = json.loads((model_dir / "config.json").read_text())
    size = int(config.get("image_size", 224))
    tok = Tokenizer.from_file(str(model_dir / "tokenizer.json"))
    tok.no_padding()
    tok.enable_truncation(int(config.get("max_position_embeddings", 77)))
    queries = [json.loads(line) for line in (data / "queries.jsonl").read_text().splitlines()]
    singles = [q for q in queries if "text" in q]
    # Every k-th description, so that every building is among them.
    stride = max(1, len(singles) // max_texts)
    texts = [(q["scan"], tok.encode(q["text"]).ids) for q in singles[::stride][:max_texts]]
    scans = sorted({s for s, _ in texts})
    mean = np.array(MEAN, dtype=np.float32)[:, None, None]
    std = np.array(STD, dtype=np.float32)[:, None, None]
    pixels = {}
    for scan in scans:
        files = sorted((data / scan / "matterport_stitched_images").glob("*.jpg"))
        arrays = []
        for f in files:
            img = Image.open(f).convert("RGB").resize((size, size), Image.Resampling.BICUBIC)
            arrays.append((np.asarray(img, dtype=np.float32).transpose(2, 0, 1) / 255.0 - mean) / std)
        pixels[scan] = np.stack(arrays).astype(np.float32)
    return texts, pixels


def embed_texts(path: Path, texts) -> "np.ndarray":
    import numpy as np

    session = quantize_model._sessions(path)
    rows = []
    for _, ids in texts:  # one at a time: an int8 tower's ranges span its batch
        a = np.array([ids], dtype=np.int64)
        rows.append(session.run(["text_embeds"], {"input_ids": a, "attention_mask": np.ones_like(a)})[0][0])
    return quantize_model._normalized(np.stack(rows))


def embed_images(path: Path, pixels) -> dict:
    import numpy as np

    session = quantize_model._sessions(path)
    out = {}
    for scan, batch in pixels.items():
        rows = [session.run(["image_embeds"], {"pixel_values": batch[i:i + 8]})[0] for i in range(0, len(batch), 8)]
        out[scan] = quantize_model._normalized(np.concatenate(rows))
    return out


def top1(text_vectors, image_vectors, texts):
    return [int((image_vectors[scan] @ t).argmax()) for t, (scan, _) in zip(text_vectors, texts)]


def compare(reference, variant):
    import numpy as np

    if isinstance(reference, dict):
        reference = np.concatenate([reference[k] for k in sorted(reference)])
        variant = np.concatenate([variant[k] for k in sorted(variant)])
    cos = (reference * variant).sum(-1)
    return float(cos.mean()), float(cos.min())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model", type=Path, help="a vlloc model directory, fp32")
    ap.add_argument("data", type=Path, help="a vlloc synth dataset (validation buildings)")
    ap.add_argument("--max-texts", type=int, default=400, help="descriptions used (default %(default)s)")
    ap.add_argument("--keep", default="embeddings,projection",
                    help="groups left fp32 in the last row, comma-separated (default %(default)s)")
    ap.add_argument("--towers", default="text,vision", help="towers to study (default %(default)s)")
    args = ap.parse_args(argv)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    texts, pixels = load_inputs(args.model, args.data, args.max_texts)
    print(f"quantize_layers: {len(texts)} descriptions over {len(pixels)} scans, "
          f"{sum(len(p) for p in pixels.values())} panoramas", file=sys.stderr)
    ref_t = embed_texts(args.model / quantize_model.TEXT_MODEL, texts)
    ref_v = embed_images(args.model / quantize_model.VISION_MODEL, pixels)
    ref_top = top1(ref_t, ref_v, texts)
    keep = [g for g in args.keep.split(",") if g]
    print("| tower | int8 | nodes | cosine mean | cosine min | top-1 kept % |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for tower in args.towers.split(","):
            name = quantize_model.TEXT_MODEL if tower == "text" else quantize_model.VISION_MODEL
            pre = Path(tmp) / f"pre-{name}"
            quant_pre_process(str(args.model / name), str(pre), auto_merge=True)
            groups = quantize_model.quantisable_nodes(pre)
            every = [n for ns in groups.values() for n in ns]
            rows = [(g, set(ns)) for g, ns in groups.items()]
            rows.append(("all", set(every)))
            rows.append((f"all but {'+'.join(keep)}", {n for g, ns in groups.items() if g not in keep for n in ns}))
            for label, quantised in rows:
                out = Path(tmp) / f"q-{name}"
                quantize_model.quantize_tower(pre, out, preprocess=False,
                                              nodes_to_exclude=[n for n in every if n not in quantised])
                if tower == "text":
                    got = embed_texts(out, texts)
                    mean, low = compare(ref_t, got)
                    kept = top1(got, ref_v, texts)
                else:
                    got = embed_images(out, pixels)
                    mean, low = compare(ref_v, got)
                    kept = top1(ref_t, got, texts)
                same = 100 * sum(a == b for a, b in zip(ref_top, kept)) / len(texts)
                print(f"| {tower} | {label} | {len(quantised)} | {mean:.6f} | {low:.6f} | {same:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
