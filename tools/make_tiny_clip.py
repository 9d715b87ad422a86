#!/usr/bin/env python3
"""Build the tiny random-weight CLIP test fixture and its golden outputs.

    make_tiny_clip.py [--model-out tests/fixtures/tiny-clip] [--golden-out tests/fixtures/tiny-clip-golden]

1. A small CLIP (seeded random weights, real architecture: QuickGELU, causal text tower pooled at
   EOS, ViT with patch 32 on 224x224) with the real CLIP BPE vocabulary (49408 tokens, derived
   from the merges file shipped in the open_clip_torch wheel the way OpenAI's CLIP does it) and
   the real CLIPImageProcessor settings of openai/clip-vit-base-patch32. Its top-level
   projection_dim (48) differs from the towers' sub-configs (left at 512), so the export path's
   projection_dim pitfall is exercised. It is saved with `save_pretrained` to a scratch directory
   and exported with tools/export_clip.py like any local checkpoint.

2. Golden outputs computed by transformers itself, into --golden-out:
   - golden.json: texts with token ids from the *slow* (Python, ftfy) CLIPTokenizer of
     transformers 4.57 (.venv/reference-tx4, installed by `make venv`; transformers 5 has only the
     tokenizers-backed one), cross-checked against OpenAI's own SimpleTokenizer (shipped in
     open_clip) and the fast tokenizer (tokenizer.json), with text_embeds from CLIPModel; images
     with their reference preprocessing, pixel_values checksums and image_embeds.
   - images/: the golden input images (several sizes, aspect ratios and modes).
   - pixels/<image>.png: CLIPImageProcessor's resized + centre-cropped uint8 image, from which
     its pixel_values are exactly (u8 * rescale_factor in f64, to f32, - mean) / std in f32; the
     reconstruction is checked bit-exact here against CLIPImageProcessorPil's own output, and its
     sha256 (f32 little-endian) is stored so the Rust tests check the same.
   - bad/: small ONNX files for the error tests (other names, another image size, another dim).

Run it with the project's virtualenv: `make fixtures` (needs `make venv`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))

SEED = 20240611
TINY = {
    "projection_dim": 48,
    "text": dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2),
    "vision": dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                   image_size=224, patch_size=32),
}

LONG = (
    "I am standing in a long hallway with white walls and a dark wooden floor, there is a tall window at the end "
    "of it with light blue curtains, on my left there is a small table with a lamp and a bowl of green apples, on "
    "my right a door to a bathroom with a big mirror, a white sink, a towel rail and a shower behind a glass wall, "
    "further ahead I can see the stairs going down to the kitchen where somebody left the lights on all night long"
)

TEXTS = [
    "A photo of a kitchen.",
    "the wallpaper is ugly, there's a toilet and a framed photo",
    "I'm standing next to the 2nd door on the left; there are 3 chairs & 1 table!!",
    "Room 101: the TV is ON (volume 11/10)... isn't it?",
    "",
    "   \t  ",
    "tabs\tand\nnewlines   and  spaces  ",
    "UPPER lower MiXeD CamelCase snake_case kebab-case",
    "numbers: 1234567890 3.14159 1e10 50% #7 $20 @home",
    "Café au lait — naïve résumé, façade",
    "ΟΔΟΣ ΣΤΟ ΣΑΛΟΝΙ",
    "İstanbul straße ÆØÅ ǅ",
    "\u00e9 vs e\u0301 (precomposed vs combining)",
    "我在厨房里，旁边有一张桌子",
    "there's a 🚽 and a 🖼️ next to me 👍🏽",
    "don’t “quote” me, it‘s fine",
    "the ﬁreplace is ﬂanked by two lamps",
    "ＦＵＬＬＷＩＤＴＨ text and ｶﾀｶﾅ",
    "Tom &amp; Jerry&#39;s room &lt;3 &eacute;t&eacute; &#x263A;",
    "a <b>bold</b> &amp; claim",
    "line one\r\nline two\u2028line three\x0bfour\x00five",
    "\x1b[31mred\x1b[0m alert",
    "zero\u200bwidth and\u00a0no-break\u3000space",
    " ".join(["a"] * 75),
    " ".join(["a"] * 76),
    LONG,
    LONG + " " + LONG,
]


# ---------------------------------------------------------------------------------------------
# Slow tokenizer (transformers 4.x), run in a subprocess with .venv/reference-tx4 first on the path.


def slow_ids_subprocess(vocab_dir: Path, texts: list[str]) -> dict:
    ref = ROOT / ".venv" / "reference-tx4"
    if not (ref / "transformers").is_dir():
        raise SystemExit(f"make_tiny_clip: {ref} is missing (run `make venv`)")
    with tempfile.TemporaryDirectory() as tmp:
        inp = Path(tmp) / "in.json"
        out = Path(tmp) / "out.json"
        inp.write_text(json.dumps({"vocab_dir": str(vocab_dir), "texts": texts}))
        env = dict(os.environ, PYTHONPATH=str(ref), TRANSFORMERS_NO_ADVISORY_WARNINGS="1")
        subprocess.run([sys.executable, __file__, "--slow-ids", str(inp), str(out)], check=True, env=env)
        return json.loads(out.read_text())


def slow_ids_main(inp: Path, out: Path) -> int:
    import ftfy  # noqa: F401  (the slow tokenizer uses ftfy when it is installed, as OpenAI's does)
    import transformers
    from transformers import CLIPTokenizer

    assert transformers.__version__.startswith("4."), transformers.__version__
    job = json.loads(inp.read_text())
    d = Path(job["vocab_dir"])
    tok = CLIPTokenizer(str(d / "vocab.json"), str(d / "merges.txt"))
    assert tok.fix_text is not None, "slow CLIPTokenizer is not using ftfy"
    ids = [tok(t, truncation=True, max_length=77)["input_ids"] for t in job["texts"]]
    full = [tok(t)["input_ids"] for t in job["texts"]]
    out.write_text(json.dumps({"transformers": transformers.__version__, "ids": ids, "untruncated_len": [len(x) for x in full]}))
    return 0


def openai_ids(texts: list[str]) -> list[list[int]]:
    """OpenAI's SimpleTokenizer (as shipped in open_clip), loaded from its file without open_clip's deps."""
    import importlib.util

    import export_clip

    path = export_clip.bpe_merges_path().parent / "tokenizer.py"
    spec = importlib.util.spec_from_file_location("openai_clip_tokenizer", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tok = mod.SimpleTokenizer(str(export_clip.bpe_merges_path()))
    out = []
    for t in texts:
        ids = [tok.sot_token_id] + tok.encode(t)[:75] + [tok.eot_token_id]
        out.append(ids)
    return out


# ---------------------------------------------------------------------------------------------
# Images


def _scene(w: int, h: int, rng):
    """A smooth, photo-like RGB test image: gradients, shapes, texture and noise (float 0..255)."""
    import numpy as np

    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    for c in range(3):
        a, b, p = rng.uniform(-1, 1, 3)
        img[..., c] = 128 + 60 * np.sin(a * x / w * 6 + p) * np.cos(b * y / h * 5)
    for _ in range(6):  # discs and boxes with hard edges (ringing in bicubic shows up there)
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.05, 0.3) * min(w, h)
        col = rng.uniform(0, 255, 3)
        if rng.uniform() < 0.5:
            m = (x - cx) ** 2 + (y - cy) ** 2 < r * r
        else:
            m = (abs(x - cx) < r) & (abs(y - cy) < r * 0.6)
        img[m] = col
    img += (40 * np.sin(x * 0.9) * np.sin(y * 0.7))[..., None]  # fine texture near Nyquist: tests antialiasing
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255)


def _png_16bit_rgb(path: Path, arr) -> None:
    """Write a 16-bit RGB PNG (PIL cannot write one)."""
    h, w, _ = arr.shape
    raw = b"".join(b"\x00" + arr[i].astype(">u2").tobytes() for i in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    path.write_bytes(png)


def make_images(directory: Path) -> list[dict]:
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(SEED)
    directory.mkdir(parents=True, exist_ok=True)
    specs = []

    def rgb(w, h):
        return _scene(w, h, rng).round().astype(np.uint8)

    Image.fromarray(rgb(320, 240), "RGB").save(directory / "rgb_landscape.png")
    specs.append(dict(file="rgb_landscape.png", what="RGB PNG, landscape 4:3"))

    Image.fromarray(rgb(180, 300), "RGB").save(directory / "rgb_portrait.jpg", quality=92)
    specs.append(dict(file="rgb_portrait.jpg", what="RGB JPEG, portrait 3:5"))

    Image.fromarray(rgb(512, 256), "RGB").save(directory / "panorama_2to1.jpg", quality=90)
    specs.append(dict(file="panorama_2to1.jpg", what="RGB JPEG, 2:1 panorama-like"))

    grey = _scene(250, 250, rng).mean(axis=2).round().astype(np.uint8)
    Image.fromarray(grey, "L").save(directory / "grey.png")
    specs.append(dict(file="grey.png", what="greyscale (L) PNG, square 250"))

    rgba = np.dstack([rgb(300, 200), np.zeros((200, 300), np.uint8)])
    yy, xx = np.mgrid[0:200, 0:300]
    rgba[..., 3] = np.clip(xx * 255 / 299, 0, 255).astype(np.uint8)  # transparent left -> opaque right
    rgba[:40, :, 3] = 0  # a fully transparent band
    rgba[-30:, :, 3] = 255
    Image.fromarray(rgba, "RGBA").save(directory / "rgba.png")
    specs.append(dict(file="rgba.png", what="RGBA PNG with an alpha ramp (composited on white)"))

    # 16-bit samples whose low byte is 0x10 on the left and 0xC8 on the right: 16 -> 8 bits by
    # rounding and by dropping the low byte (PIL) differ on the right half.
    rgb16 = rgb(210, 280).astype(np.uint16) * 256
    rgb16[:, :105] += 0x10
    rgb16[:, 105:] += 0xC8
    _png_16bit_rgb(directory / "rgb16.png", rgb16)
    specs.append(dict(file="rgb16.png", what="16-bit RGB PNG, portrait 3:4"))

    g16 = _scene(230, 300, rng).mean(axis=2).round().astype(np.uint16) * 256 + 0x80
    Image.fromarray(g16).save(directory / "grey16.png")  # mode I;16
    specs.append(dict(file="grey16.png", what="16-bit greyscale PNG"))

    pal = Image.fromarray(rgb(200, 150), "RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    pal.save(directory / "palette.png")
    specs.append(dict(file="palette.png", what="palette (P) PNG, 64 colours"))

    pal_t = Image.fromarray(rgb(160, 240), "RGB").quantize(colors=32, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    pal_t.save(directory / "palette_transparent.png", transparency=0)
    specs.append(dict(file="palette_transparent.png", what="palette PNG with a transparent index (tRNS)"))

    rot = Image.fromarray(rgb(320, 200), "RGB")
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 CW to display
    rot.save(directory / "exif_rotated.jpg", quality=92, exif=exif.tobytes())
    specs.append(dict(file="exif_rotated.jpg", what="RGB JPEG stored 320x200 with EXIF Orientation 6 (shown 200x320)"))

    Image.fromarray(rgb(100, 80), "RGB").save(directory / "small_upscale.png")
    specs.append(dict(file="small_upscale.png", what="RGB PNG smaller than 224 (upsampling)"))

    Image.fromarray(rgb(700, 90), "RGB").save(directory / "wide_strip.png")
    specs.append(dict(file="wide_strip.png", what="RGB PNG, very wide 70:9"))
    return specs


def reference_image(path: Path):
    """The image as the reference sees it: PIL open, EXIF orientation applied (as
    transformers.image_utils.load_image does). Returns (image, note)."""
    import numpy as np
    from PIL import Image, ImageOps

    im = Image.open(path)
    im = ImageOps.exif_transpose(im)
    note = None
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        # PIL's convert("RGB") clamps 16-bit grey values to 255 (a white image); vlloc scales to
        # 8 bits (v >> 8) instead, so the reference here is CLIPImageProcessor on that image.
        im = Image.fromarray((np.asarray(im).astype(np.uint32) >> 8).astype(np.uint8), "L")
        note = "16-bit grey scaled to 8 bits (v >> 8) before CLIPImageProcessor; PIL's own convert('RGB') clamps to 255"
    return im, note


def reconstruct(u8_chw, processor):
    import numpy as np

    x = (u8_chw.astype(np.float64) * processor.rescale_factor).astype(np.float32)
    mean = np.array(processor.image_mean, dtype=np.float32)[:, None, None]
    std = np.array(processor.image_std, dtype=np.float32)[:, None, None]
    return (x - mean) / std


def processor_u8(processor, im):
    """CLIPImageProcessorPil's resize + centre crop, stopped before rescale/normalise."""
    out = processor(images=im, do_rescale=False, do_normalize=False, return_tensors="np")["pixel_values"][0]
    return out


# ---------------------------------------------------------------------------------------------
# Bad ONNX files for the error tests


def make_bad_onnx(directory: Path, dim: int) -> None:
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    import numpy as np

    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)

    def vision_like(in_name: str, out_name: str, out_dim: int, path: Path, size: int = 224):
        w = numpy_helper.from_array(rng.normal(size=(3, out_dim)).astype(np.float32), "w")
        nodes = [
            helper.make_node("ReduceMean", [in_name], ["m"], axes=[2, 3], keepdims=0),
            helper.make_node("MatMul", ["m", "w"], [out_name]),
        ]
        g = helper.make_graph(
            nodes, "tiny",
            [helper.make_tensor_value_info(in_name, TensorProto.FLOAT, ["batch", 3, size, size])],
            [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["batch", out_dim])],
            initializer=[w])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
        onnx.checker.check_model(m)
        onnx.save(m, str(path))

    vision_like("pixel_values", "image_embeds", dim + 8, directory / "vision_other_dim.onnx")
    vision_like("images", "features", dim, directory / "vision_other_names.onnx")
    vision_like("pixel_values", "image_embeds", dim, directory / "vision_other_size.onnx", size=256)


# ---------------------------------------------------------------------------------------------


def build(model_out: Path, golden_out: Path) -> None:
    import numpy as np
    import torch
    import transformers
    from tokenizers import Tokenizer
    from transformers import CLIPConfig, CLIPImageProcessorPil, CLIPModel

    import export_clip

    with tempfile.TemporaryDirectory(prefix="tiny-clip-") as tmp:
        ckpt = Path(tmp) / "checkpoint"
        vocab_dir = Path(tmp) / "vocab"
        export_clip.write_vocab_files(vocab_dir)

        # 1. the checkpoint, saved the way a user's would be
        text = dict(TINY["text"], vocab_size=49408, max_position_embeddings=77, hidden_act="quick_gelu",
                    bos_token_id=export_clip.BOS_ID, eos_token_id=export_clip.EOS_ID, pad_token_id=1)
        vision = dict(TINY["vision"], hidden_act="quick_gelu")
        config = CLIPConfig(text_config=text, vision_config=vision, projection_dim=TINY["projection_dim"])
        assert config.text_config.projection_dim == 512 != config.projection_dim  # the pitfall, on purpose
        torch.manual_seed(SEED)
        model = CLIPModel(config).eval()
        with torch.no_grad():  # non-trivial norms so that a mis-ordered op cannot hide
            for name, p in model.named_parameters():
                if "layer_norm" in name or "layrnorm" in name:
                    p.add_(torch.randn_like(p) * 0.2)
        model.save_pretrained(ckpt)
        export_clip.clip_tokenizer().save_pretrained(ckpt)
        processor = CLIPImageProcessorPil(**{k: v for k, v in export_clip.OPENAI_PREPROCESSOR.items()
                                             if k != "image_processor_type"})
        processor.save_pretrained(ckpt)

        # 2. export like any local checkpoint
        info = export_clip.export(str(ckpt), model_out, name="tiny-clip-random",
                                  source=f"tools/make_tiny_clip.py (random weights, seed {SEED})")

        # 3. golden outputs, from a fresh load of the checkpoint
        ref = CLIPModel.from_pretrained(ckpt).eval()
        slow = slow_ids_subprocess(vocab_dir, TEXTS)
        oai = openai_ids(TEXTS)
        fast_tok = Tokenizer.from_file(str(model_out / "tokenizer.json"))
        fast_tok.no_truncation()
        fast_tok.no_padding()

    golden_out.mkdir(parents=True, exist_ok=True)
    texts = []
    with torch.no_grad():
        for i, t in enumerate(TEXTS):
            ids = slow["ids"][i]
            fast = fast_tok.encode(t).ids
            if len(fast) > 77:
                fast = fast[:76] + [export_clip.EOS_ID]
            x = torch.tensor([ids])
            e = export_clip._features(ref.get_text_features(input_ids=x, attention_mask=torch.ones_like(x)))
            e = torch.nn.functional.normalize(e, dim=-1)[0]
            pad = torch.full((1, 77), export_clip.EOS_ID)
            pad[0, : len(ids)] = x[0]
            m = torch.zeros_like(pad)
            m[0, : len(ids)] = 1
            e77 = torch.nn.functional.normalize(
                export_clip._features(ref.get_text_features(input_ids=pad, attention_mask=m)), dim=-1)[0]
            entry = {
                "text": t,
                "ids": ids,
                "truncated": slow["untruncated_len"][i] > 77,
                "untruncated_len": slow["untruncated_len"][i],
                "openai_agrees": oai[i] == ids,
                "fast_agrees": fast == ids,
                "embedding": [float(v) for v in e.tolist()],
                "padded77_max_abs": float((e - e77).abs().max()),
            }
            if fast != ids:
                entry["fast_ids"] = fast
            if oai[i] != ids:
                entry["openai_ids"] = oai[i]
            texts.append(entry)

    images = []
    img_dir = golden_out / "images"
    pix_dir = golden_out / "pixels"
    pix_dir.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    for spec in make_images(img_dir):
        path = img_dir / spec["file"]
        raw = Image.open(path)
        im, note = reference_image(path)
        pv = processor(images=im, return_tensors="np")["pixel_values"][0]
        u8 = processor_u8(processor, im)
        assert u8.dtype == np.uint8 and u8.shape == pv.shape, (u8.dtype, u8.shape)
        rec = reconstruct(u8, processor)
        assert rec.dtype == np.float32 and np.array_equal(rec, pv), f"{spec['file']}: reconstruction is not exact"
        stem = Path(spec["file"]).stem
        Image.fromarray(np.moveaxis(u8, 0, -1), "RGB").save(pix_dir / f"{stem}.png", optimize=True)
        with torch.no_grad():
            e = export_clip._features(ref.get_image_features(pixel_values=torch.from_numpy(pv[None])))
            e = torch.nn.functional.normalize(e, dim=-1)[0]
        entry = dict(spec)
        entry.update({
            "pil_mode": raw.mode,
            "stored_size": list(raw.size),
            "reference_size": list(im.size),
            "pixels": f"pixels/{stem}.png",
            "shape": list(pv.shape),
            "pixel_values_sha256": hashlib.sha256(pv.astype("<f4").tobytes()).hexdigest(),
            "embedding": [float(v) for v in e.tolist()],
        })
        if note:
            entry["reference_note"] = note
        images.append(entry)

    make_bad_onnx(golden_out / "bad", TINY["projection_dim"])
    golden = {
        "about": "Golden outputs of transformers for tests/fixtures/tiny-clip; written by tools/make_tiny_clip.py",
        "model": info["name"],
        "seed": SEED,
        "versions": {
            "transformers": transformers.__version__,
            "transformers_slow_tokenizer": slow["transformers"],
            "torch": torch.__version__.split("+")[0],
            "pillow": __import__("PIL").__version__,
            "ftfy": __import__("ftfy").__version__,
            "numpy": np.__version__,
        },
        "tokenizer_reference": "CLIPTokenizer (slow, Python, with ftfy) of transformers "
                               f"{slow['transformers']}, truncation=True, max_length=77",
        "text_embeds_reference": "CLIPModel.get_text_features on the slow ids (unpadded), L2-normalised",
        "image_reference": "PIL.Image.open + ImageOps.exif_transpose (as transformers.image_utils.load_image), then "
                           "CLIPImageProcessorPil (transparency composited on white)",
        "pixel_values_from_u8": "pixel_values == ((u8 as f64 * rescale_factor) as f32 - mean) / std in f32, "
                                "checked bit-exact; sha256 over the f32 little-endian CHW bytes",
        "image_embeds_reference": "CLIPModel.get_image_features on CLIPImageProcessorPil's pixel_values, L2-normalised",
        "preprocessor": {k: v for k, v in export_clip.OPENAI_PREPROCESSOR.items() if k != "image_processor_type"},
        "projection_dim": info["projection_dim"],
        "texts": texts,
        "images": images,
    }
    (golden_out / "golden.json").write_text(json.dumps(golden, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    n_fast = sum(not t["fast_agrees"] for t in texts)
    n_oai = sum(not t["openai_agrees"] for t in texts)
    print(f"make_tiny_clip: {len(texts)} texts ({n_fast} where tokenizer.json differs from the slow tokenizer, "
          f"{n_oai} where OpenAI's differs), {len(images)} images; "
          f"max padded-vs-unpadded {max(t['padded77_max_abs'] for t in texts):.2e}")
    for t in texts:
        if not t["fast_agrees"] or not t["openai_agrees"]:
            print(f"  differs: {t['text']!r} fast={t['fast_agrees']} openai={t['openai_agrees']}")


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "--slow-ids":
        return slow_ids_main(Path(sys.argv[2]), Path(sys.argv[3]))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--model-out", type=Path, default=ROOT / "tests" / "fixtures" / "tiny-clip")
    ap.add_argument("--golden-out", type=Path, default=ROOT / "tests" / "fixtures" / "tiny-clip-golden")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    build(args.model_out, args.golden_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
