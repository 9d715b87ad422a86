#!/usr/bin/env python3
"""Export a Hugging Face CLIP checkpoint to vlloc's model layout.

    export_clip.py CHECKPOINT OUT                 # hub id or local save_pretrained directory
    export_clip.py --random-init vit-b-32 OUT     # random weights of a named shape, no download
    export_clip.py --random-init config.json OUT  # random weights of a CLIPConfig JSON file
    export_clip.py --quantize int8 CHECKPOINT OUT # int8 towers (tools/quantize_model.py), same layout

OUT receives (see ../shared/docs/design.md, "Models"):

    text_model.onnx          input_ids i64 [batch, sequence], attention_mask i64 [batch, sequence]
                             -> text_embeds f32 [batch, projection_dim]
    vision_model.onnx        pixel_values f32 [batch, 3, H, W] -> image_embeds f32 [batch, projection_dim]
    tokenizer.json           tokenizers format, CLIP BPE
    preprocessor_config.json CLIPImageProcessor fields
    config.json              projection_dim, logit_scale (the multiplier, exp of the parameter),
                             max_position_embeddings, source, ...

The towers are `CLIPTextModelWithProjection` / `CLIPVisionModelWithProjection`, exported with
dynamic batch (and, for text, sequence) axes, so a description is encoded at its real token
length. Their weights come from the checkpoint's `CLIPModel`, and each tower's `projection_dim`
is taken from the top-level config: some checkpoints leave the towers' sub-configs at 512 while
the real projection differs. The text tower pools at the first EOS token (`eos_token_id` of the
tokenizer; the legacy value 2 of old configs, which made transformers pool at argmax(input_ids),
is replaced by the real EOS id: the same token for every input the tokenizer produces).

The text tower's self-attention is then fused, one ONNX Runtime Attention node a layer
(tools/fuse_attention.py; checked against the tower as exported; --no-fuse-attention skips it).
After writing, the ONNX towers are run with onnxruntime and compared with the PyTorch model
(unpadded, padded to the maximum length, several batch sizes); the export fails if they differ.

Named shapes for --random-init: vit-b-32 (the paper's model), vit-b-16, vit-l-14. A random-init
model gets the real CLIP tokenizer (BPE merges from the open_clip_torch wheel) and the real
CLIPImageProcessor settings, so it is a drop-in stand-in for benchmarks.

--quantize int8 exports and verifies the fp32 towers in a temporary directory, then writes OUT
with tools/quantize_model.py (ONNX Runtime dynamic quantisation; its settings options apply here
too). To quantise an existing model directory without torch: `quantize_model.py SRC OUT`.
"""

from __future__ import annotations

import argparse
import gzip
import importlib.util
import json
import math
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fuse_attention  # noqa: E402  (standard library at import time; turns ONNX Runtime's telemetry off)
import quantize_model  # noqa: E402  (standard library at import time; onnxruntime only when used)

LAYOUT_FORMAT = "vlloc-clip-onnx"
LAYOUT_VERSION = 1
OPSET = 17
CONTEXT_LENGTH = 77
BOS_ID = 49406
EOS_ID = 49407

# Shapes of the OpenAI CLIP models (configs of openai/clip-vit-*), without their weights.
NAMED_SHAPES: dict[str, dict] = {
    "vit-b-32": {
        "projection_dim": 512,
        "text": dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8),
        "vision": dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                       image_size=224, patch_size=32),
    },
    "vit-b-16": {
        "projection_dim": 512,
        "text": dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8),
        "vision": dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                       image_size=224, patch_size=16),
    },
    "vit-l-14": {
        "projection_dim": 768,
        "text": dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12),
        "vision": dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=24, num_attention_heads=16,
                       image_size=224, patch_size=14),
    },
}

# CLIPImageProcessor settings of the OpenAI checkpoints.
OPENAI_PREPROCESSOR = {
    "image_processor_type": "CLIPImageProcessor",
    "do_convert_rgb": True,
    "do_resize": True,
    "size": {"shortest_edge": 224},
    "resample": 3,
    "do_center_crop": True,
    "crop_size": {"height": 224, "width": 224},
    "do_rescale": True,
    "rescale_factor": 1 / 255,
    "do_normalize": True,
    "image_mean": [0.48145466, 0.4578275, 0.40821073],
    "image_std": [0.26862954, 0.26130258, 0.27577711],
}


# ---------------------------------------------------------------------------------------------
# The CLIP BPE vocabulary, derived the way OpenAI's CLIP does it (clip/simple_tokenizer.py).


def bpe_merges_path() -> Path:
    """The BPE merges file that ships inside the open_clip_torch wheel (found without importing it)."""
    spec = importlib.util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("export_clip: open_clip_torch is not installed (run `make venv`)")
    path = Path(list(spec.submodule_search_locations)[0]) / "bpe_simple_vocab_16e6.txt.gz"
    if not path.is_file():
        raise SystemExit(f"export_clip: {path} is missing from the open_clip_torch install")
    return path


def bytes_to_unicode() -> dict[int, str]:
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(2**8):
        if b not in bs:
            bs.append(b)
            cs.append(2**8 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs]))


def clip_vocab_and_merges() -> tuple[dict[str, int], list[tuple[str, str]]]:
    merges_text = gzip.open(bpe_merges_path()).read().decode("utf-8").split("\n")
    merges = [tuple(m.split()) for m in merges_text[1 : 49152 - 256 - 2 + 1]]
    vocab = list(bytes_to_unicode().values())
    vocab = vocab + [v + "</w>" for v in vocab]
    vocab += ["".join(m) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    encoder = dict(zip(vocab, range(len(vocab))))
    assert len(encoder) == 49408 and encoder["<|startoftext|>"] == BOS_ID and encoder["<|endoftext|>"] == EOS_ID
    return encoder, merges


def write_vocab_files(directory: Path) -> tuple[Path, Path]:
    """vocab.json + merges.txt (with the `#version` header line the slow tokenizer skips)."""
    encoder, merges = clip_vocab_and_merges()
    directory.mkdir(parents=True, exist_ok=True)
    vocab_file = directory / "vocab.json"
    merges_file = directory / "merges.txt"
    vocab_file.write_text(json.dumps(encoder, ensure_ascii=False), encoding="utf-8")
    merges_file.write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n", encoding="utf-8")
    return vocab_file, merges_file


def clip_tokenizer():
    """transformers' CLIPTokenizer over the real CLIP BPE vocabulary, built offline."""
    from transformers import CLIPTokenizer

    encoder, merges = clip_vocab_and_merges()
    return CLIPTokenizer(vocab=encoder, merges=[tuple(m) for m in merges], model_max_length=CONTEXT_LENGTH)


# ---------------------------------------------------------------------------------------------
# Loading


def random_config(spec: str):
    from transformers import CLIPConfig

    if spec in NAMED_SHAPES:
        shape = NAMED_SHAPES[spec]
        text = dict(shape["text"], vocab_size=49408, max_position_embeddings=CONTEXT_LENGTH, hidden_act="quick_gelu",
                    bos_token_id=BOS_ID, eos_token_id=EOS_ID, pad_token_id=1)
        vision = dict(shape["vision"], hidden_act="quick_gelu", num_channels=3)
        return CLIPConfig(text_config=text, vision_config=vision, projection_dim=shape["projection_dim"],
                          logit_scale_init_value=math.log(100.0))
    path = Path(spec)
    if path.is_file():
        return CLIPConfig.from_json_file(str(path))
    if (path / "config.json").is_file():
        return CLIPConfig.from_json_file(str(path / "config.json"))
    raise SystemExit(f"export_clip: --random-init needs a named shape ({', '.join(NAMED_SHAPES)}) "
                     f"or a CLIPConfig JSON file; got {spec!r}")


def load(checkpoint: str, random_init: bool, seed: int):
    """Returns (CLIPModel, tokenizer, preprocessor dict, source description)."""
    import torch
    from transformers import AutoTokenizer, CLIPImageProcessor, CLIPModel

    if random_init:
        config = random_config(checkpoint)
        torch.manual_seed(seed)
        model = CLIPModel(config)
        source = f"random-init:{checkpoint} seed={seed}"
        tokenizer = None
        path = Path(checkpoint)
        if path.is_dir() and (path / "tokenizer.json").is_file():
            tokenizer = AutoTokenizer.from_pretrained(str(path))
        tokenizer = tokenizer or clip_tokenizer()
        preprocessor = dict(OPENAI_PREPROCESSOR)
        image_size = config.vision_config.image_size
        preprocessor["size"] = {"shortest_edge": image_size}
        preprocessor["crop_size"] = {"height": image_size, "width": image_size}
    else:
        local = Path(checkpoint).is_dir()
        kwargs = {"local_files_only": True} if local else {}
        model = CLIPModel.from_pretrained(checkpoint, attn_implementation="eager", **kwargs)
        tokenizer = AutoTokenizer.from_pretrained(checkpoint, **kwargs)
        try:
            processor = CLIPImageProcessor.from_pretrained(checkpoint, **kwargs)
            preprocessor = {k: v for k, v in processor.to_dict().items() if k in OPENAI_PREPROCESSOR}
            preprocessor["image_processor_type"] = "CLIPImageProcessor"
        except OSError:
            print("export_clip: checkpoint has no preprocessor_config.json; using OpenAI CLIP's", file=sys.stderr)
            preprocessor = dict(OPENAI_PREPROCESSOR)
        source = str(Path(checkpoint).resolve()) if local else checkpoint
    model.eval()
    return model, tokenizer, preprocessor, source


def towers(model):
    """The *WithProjection towers with the CLIPModel's weights and the real projection_dim."""
    import copy

    from transformers import CLIPTextModelWithProjection, CLIPVisionModelWithProjection

    config = model.config
    text_config = copy.deepcopy(config.text_config)
    vision_config = copy.deepcopy(config.vision_config)
    # Pitfall: the towers read projection_dim from their own sub-config; take the real one.
    text_config.projection_dim = model.text_projection.out_features
    vision_config.projection_dim = model.visual_projection.out_features
    assert text_config.projection_dim == vision_config.projection_dim == config.projection_dim, (
        text_config.projection_dim, vision_config.projection_dim, config.projection_dim)
    if text_config.eos_token_id == 2:
        text_config.eos_token_id = EOS_ID
    for c in (text_config, vision_config):
        c._attn_implementation = "eager"

    text = CLIPTextModelWithProjection(text_config)
    missing, unexpected = text.load_state_dict(
        {k: v for k, v in model.state_dict().items() if k.startswith(("text_model.", "text_projection."))}, strict=False)
    assert not unexpected and all("position_ids" in k for k in missing), (missing, unexpected)
    vision = CLIPVisionModelWithProjection(vision_config)
    missing, unexpected = vision.load_state_dict(
        {k: v for k, v in model.state_dict().items() if k.startswith(("vision_model.", "visual_projection."))},
        strict=False)
    assert not unexpected and all("position_ids" in k for k in missing), (missing, unexpected)
    return text.eval(), vision.eval()


# ---------------------------------------------------------------------------------------------
# Export


def _text_wrapper(text):
    import torch

    class TextEmbeds(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, input_ids, attention_mask):
            return self.m(input_ids=input_ids, attention_mask=attention_mask).text_embeds

    return TextEmbeds(text).eval()


def _vision_wrapper(vision):
    import torch

    class ImageEmbeds(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, pixel_values):
            return self.m(pixel_values=pixel_values).image_embeds

    return ImageEmbeds(vision).eval()


DEVICES = ("auto", "cpu", "cuda")


def torch_device(name: str, tool: str):
    """--device auto|cpu|cuda as a torch.device: auto is cuda when torch sees a GPU, else cpu; cuda
    without one is an error naming what is missing (never a silent run on the CPU)."""
    import torch

    if name not in DEVICES:
        raise SystemExit(f"{tool}: --device {name!r}: expected one of {', '.join(DEVICES)}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        built = torch.version.cuda
        why = (f"this torch ({torch.__version__}) is built without CUDA" if not built else
               f"this torch ({torch.__version__}, CUDA {built}) sees no GPU (no NVIDIA driver or device, "
               f"or CUDA_VISIBLE_DEVICES hides it)")
        raise SystemExit(f"{tool}: --device cuda: {why}; use --device cpu or auto")
    return torch.device("cuda")


def export_onnx(module, args: tuple, path: Path, input_names, output_names, dynamic_axes) -> None:
    import torch

    with torch.no_grad():
        torch.onnx.export(
            module, args, str(path),
            input_names=input_names, output_names=output_names, dynamic_axes=dynamic_axes,
            opset_version=OPSET, do_constant_folding=True, dynamo=False, external_data=False,
        )


def sample_ids(tokenizer, texts: list[str], pad_to: int | None = None):
    import torch

    enc = tokenizer(texts, padding="max_length" if pad_to else True, max_length=pad_to or CONTEXT_LENGTH,
                    truncation=True, return_tensors="pt")
    return enc["input_ids"].to(torch.int64), enc["attention_mask"].to(torch.int64)


def verify(model, tokenizer, out: Path, image_size: int, threads: int = 2) -> dict:
    """Run the exported towers with onnxruntime against the PyTorch CLIPModel (on the CPU, so that
    the reference is the same whatever --device exported it)."""
    import numpy as np
    import onnxruntime as ort
    import torch

    model = model.cpu()

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    text_sess = ort.InferenceSession(str(out / "text_model.onnx"), opts, providers=["CPUExecutionProvider"])
    vision_sess = ort.InferenceSession(str(out / "vision_model.onnx"), opts, providers=["CPUExecutionProvider"])
    texts = ["a photo of a kitchen with a red kettle", "bathroom", "", "the stairs go up past a painting of a ship"]
    report = {}
    with torch.no_grad():
        ids, mask = sample_ids(tokenizer, texts)
        ref = torch.nn.functional.normalize(_features(model.get_text_features(input_ids=ids, attention_mask=mask)), dim=-1).numpy()
        got = text_sess.run(["text_embeds"], {"input_ids": ids.numpy(), "attention_mask": mask.numpy()})[0]
        got = got / np.linalg.norm(got, axis=-1, keepdims=True)
        report["text_batch_max_abs"] = float(np.abs(got - ref).max())
        for i, t in enumerate(texts):  # unpadded, one at a time
            one, one_mask = sample_ids(tokenizer, [t])
            e = text_sess.run(["text_embeds"], {"input_ids": one.numpy(), "attention_mask": one_mask.numpy()})[0][0]
            e = e / np.linalg.norm(e)
            report.setdefault("text_unpadded_max_abs", 0.0)
            report["text_unpadded_max_abs"] = max(report["text_unpadded_max_abs"], float(np.abs(e - ref[i]).max()))
        ids77, mask77 = sample_ids(tokenizer, texts, pad_to=CONTEXT_LENGTH)
        got77 = text_sess.run(["text_embeds"], {"input_ids": ids77.numpy(), "attention_mask": mask77.numpy()})[0]
        got77 = got77 / np.linalg.norm(got77, axis=-1, keepdims=True)
        report["text_padded77_max_abs"] = float(np.abs(got77 - ref).max())

        g = torch.Generator().manual_seed(0)
        pixels = torch.randn(3, 3, image_size, image_size, generator=g)
        ref_i = torch.nn.functional.normalize(_features(model.get_image_features(pixel_values=pixels)), dim=-1).numpy()
        got_i = vision_sess.run(["image_embeds"], {"pixel_values": pixels.numpy()})[0]
        got_i = got_i / np.linalg.norm(got_i, axis=-1, keepdims=True)
        report["image_max_abs"] = float(np.abs(got_i - ref_i).max())
        got_1 = vision_sess.run(["image_embeds"], {"pixel_values": pixels[:1].numpy()})[0]
        got_1 = got_1 / np.linalg.norm(got_1, axis=-1, keepdims=True)
        report["image_batch1_max_abs"] = float(np.abs(got_1 - ref_i[:1]).max())
    bad = {k: v for k, v in report.items() if v > 1e-4}
    if bad:
        raise SystemExit(f"export_clip: exported towers disagree with transformers: {bad}")
    return report


def _features(out):
    """get_*_features returns a tensor in older transformers and a model output in newer ones."""
    import torch

    if isinstance(out, torch.Tensor):
        return out
    return out.pooler_output


def export(checkpoint: str, out: Path, random_init: bool = False, seed: int = 0, name: str | None = None,
           verify_export: bool = True, source: str | None = None, device: str = "cpu",
           fuse_text_attention: bool = True) -> dict:
    import torch
    import transformers

    dev = torch_device(device, "export_clip")
    model, tokenizer, preprocessor, loaded_from = load(checkpoint, random_init, seed)
    model = model.to(dev)
    source = source or loaded_from
    text, vision = towers(model)
    config = model.config
    out.mkdir(parents=True, exist_ok=True)

    ids, mask = sample_ids(tokenizer, ["a photo of a kitchen", "a bathroom with a mirror and a towel"])
    ids, mask = ids.to(dev), mask.to(dev)
    export_onnx(_text_wrapper(text), (ids, mask), out / "text_model.onnx", ["input_ids", "attention_mask"],
                ["text_embeds"], {"input_ids": {0: "batch", 1: "sequence"}, "attention_mask": {0: "batch", 1: "sequence"},
                                  "text_embeds": {0: "batch"}})
    image_size = config.vision_config.image_size
    pixels = torch.zeros(2, config.vision_config.num_channels, image_size, image_size, device=dev)
    export_onnx(_vision_wrapper(vision), (pixels,), out / "vision_model.onnx", ["pixel_values"], ["image_embeds"],
                {"pixel_values": {0: "batch"}, "image_embeds": {0: "batch"}})

    with tempfile.TemporaryDirectory() as tmp:
        tokenizer.save_pretrained(tmp)
        # Same content, written without indentation (about half the size).
        tok = json.loads((Path(tmp) / "tokenizer.json").read_text(encoding="utf-8"))
        (out / "tokenizer.json").write_text(json.dumps(tok, ensure_ascii=False, separators=(",", ":")) + "\n",
                                            encoding="utf-8")
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2) + "\n")

    info = {
        "format": LAYOUT_FORMAT,
        "format_version": LAYOUT_VERSION,
        "name": name or (f"random-{checkpoint}" if random_init and checkpoint in NAMED_SHAPES else source),
        "source": source,
        "projection_dim": int(config.projection_dim),
        "logit_scale": float(model.logit_scale.detach().exp().item()),
        "max_position_embeddings": int(config.text_config.max_position_embeddings),
        "bos_token_id": BOS_ID if tokenizer.bos_token_id is None else int(tokenizer.bos_token_id),
        "eos_token_id": EOS_ID if tokenizer.eos_token_id is None else int(tokenizer.eos_token_id),
        "pad_token_id": int(tokenizer.pad_token_id) if tokenizer.pad_token_id is not None else EOS_ID,
        "image_size": int(image_size),
        "patch_size": int(config.vision_config.patch_size),
        "text_hidden_size": int(config.text_config.hidden_size),
        "vision_hidden_size": int(config.vision_config.hidden_size),
        "hidden_act": str(config.text_config.hidden_act),
        "opset": OPSET,
        "exported_with": {"torch": torch.__version__.split("+")[0], "transformers": transformers.__version__},
    }
    (out / "config.json").write_text(json.dumps(info, indent=2) + "\n")
    # Checked against the tower as exported (with the tokenizer and config just written), then
    # against transformers by verify below.
    if fuse_text_attention and fuse_attention.fuse_tower(out, out / "text_model.onnx", out / "text_model.onnx"):
        info["text_attention"] = "fused"
        (out / "config.json").write_text(json.dumps(info, indent=2) + "\n")
    if verify_export:
        info["verify"] = verify(model, tokenizer, out, image_size)
        print(f"export_clip: verified against transformers: {info['verify']}")
    print(f"export_clip: wrote {out} ({info['name']}, dim {info['projection_dim']})")
    return info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("checkpoint", help="hub id, save_pretrained directory, or with --random-init a shape name / config file")
    ap.add_argument("out", type=Path, help="output model directory")
    ap.add_argument("--random-init", action="store_true", help="random weights of the given config; no download")
    ap.add_argument("--seed", type=int, default=0, help="torch seed for --random-init (default %(default)s)")
    ap.add_argument("--name", help="model name recorded in config.json")
    ap.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-transformers check")
    ap.add_argument("--device", choices=DEVICES, default="cpu",
                    help="torch device the towers are traced on: auto (cuda if torch sees a GPU), cpu or cuda "
                         "(default %(default)s); the ONNX files run on any device")
    ap.add_argument("--quantize", choices=quantize_model.PRECISIONS,
                    help="write reduced-precision towers (tools/quantize_model.py; settings below)")
    fuse_attention.add_argument(ap)
    quantize_model.add_arguments(ap.add_argument_group("quantisation (with --quantize)"))
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    if not args.quantize:
        export(args.checkpoint, args.out, args.random_init, args.seed, args.name, not args.no_verify,
               device=args.device, fuse_text_attention=args.fuse_attention)
        return 0
    with tempfile.TemporaryDirectory(prefix="export_clip-fp32-") as tmp:
        export(args.checkpoint, Path(tmp), args.random_init, args.seed, args.name, not args.no_verify,
               device=args.device, fuse_text_attention=args.fuse_attention)
        quantize_model.quantize_model_dir(Path(tmp), args.out, args.quantize, **quantize_model.settings_from(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
