#!/usr/bin/env python3
"""Random images with CLIPImageProcessor's output, for a large preprocessing check.

    .venv/bin/python tools/image_cases.py target/image_cases [--n 60] [--seed 3]
    VLLOC_IMAGE_CASES=target/image_cases cargo test --test it image_cases_from_env

Sizes from 1 pixel to 1600 on a side (down- and up-scaling, extreme aspect ratios), modes RGB,
L, LA, RGBA, P (with and without transparency), I;16, 16-bit RGB, as PNG; and JPEGs of several
qualities and chroma subsamplings, baseline and progressive, colour and grey, some with EXIF
orientations. The reference is the one of the golden fixture (make_tiny_clip.reference_image,
then CLIPImageProcessorPil), stored as in tests/fixtures/tiny-clip-golden.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> int:
    import numpy as np
    from PIL import Image
    from transformers import CLIPImageProcessorPil

    import export_clip
    import make_tiny_clip as mtc

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    (args.out / "images").mkdir(parents=True, exist_ok=True)
    (args.out / "pixels").mkdir(parents=True, exist_ok=True)
    cfg = {k: v for k, v in export_clip.OPENAI_PREPROCESSOR.items() if k != "image_processor_type"}
    processor = CLIPImageProcessorPil(**cfg)
    cases = []
    for i in range(args.n):
        kind = rng.choice(["png_rgb", "png_l", "png_la", "png_rgba", "png_p", "png_pt", "png_i16", "png_rgb16",
                           "jpg", "jpg", "jpg", "jpg_grey", "jpg_progressive"])
        side = lambda: int(np.clip(np.exp(rng.uniform(0, np.log(1600))), 1, 1600))  # noqa: E731
        w, h = side(), side()
        if rng.uniform() < 0.15:
            w, h = max(1, w // 20), h  # extreme aspect ratios
        rgb = mtc._scene(w, h, rng).round().astype(np.uint8)
        name = f"case{i:03d}_{kind}_{w}x{h}"
        if kind == "png_rgb":
            Image.fromarray(rgb, "RGB").save(args.out / "images" / f"{name}.png"); f = f"{name}.png"
        elif kind == "png_l":
            Image.fromarray(rgb[..., 0], "L").save(args.out / "images" / f"{name}.png"); f = f"{name}.png"
        elif kind == "png_la":
            Image.fromarray(np.dstack([rgb[..., 0], rgb[..., 1]]), "LA").save(args.out / "images" / f"{name}.png"); f = f"{name}.png"
        elif kind == "png_rgba":
            Image.fromarray(np.dstack([rgb, rgb[..., 2:3] ^ rgb[..., 0:1]]), "RGBA").save(args.out / "images" / f"{name}.png"); f = f"{name}.png"
        elif kind in ("png_p", "png_pt"):
            p = Image.fromarray(rgb, "RGB").quantize(colors=int(rng.integers(2, 256)))
            kw = {"transparency": int(rng.integers(0, 2))} if kind == "png_pt" else {}
            p.save(args.out / "images" / f"{name}.png", **kw); f = f"{name}.png"
        elif kind == "png_i16":
            Image.fromarray(rgb[..., 1].astype(np.uint16) * 257).save(args.out / "images" / f"{name}.png"); f = f"{name}.png"
        elif kind == "png_rgb16":
            v = rgb.astype(np.uint16) * 256 + rng.integers(0, 256, rgb.shape).astype(np.uint16)
            mtc._png_16bit_rgb(args.out / "images" / f"{name}.png", v); f = f"{name}.png"
        else:
            im = Image.fromarray(rgb[..., 0], "L") if kind == "jpg_grey" else Image.fromarray(rgb, "RGB")
            kw = {"quality": int(rng.integers(40, 100)), "subsampling": int(rng.integers(0, 3))}
            if kind == "jpg_progressive":
                kw["progressive"] = True
            if rng.uniform() < 0.3:
                ex = Image.Exif()
                ex[0x0112] = int(rng.integers(1, 9))
                kw["exif"] = ex.tobytes()
            f = f"{name}.jpg"
            im.save(args.out / "images" / f, **kw)
        im, note = mtc.reference_image(args.out / "images" / f)
        pv = processor(images=im, return_tensors="np")["pixel_values"][0]
        u8 = mtc.processor_u8(processor, im)
        assert np.array_equal(mtc.reconstruct(u8, processor), pv)
        stem = Path(f).stem
        Image.fromarray(np.moveaxis(u8, 0, -1), "RGB").save(args.out / "pixels" / f"{stem}.png")
        cases.append({"file": f, "what": kind, "pixels": f"pixels/{stem}.png", "shape": list(pv.shape),
                      "pixel_values_sha256": hashlib.sha256(pv.astype("<f4").tobytes()).hexdigest(),
                      "embedding": []})
    (args.out / "cases.json").write_text(json.dumps({"preprocessor": cfg, "images": cases}, indent=1))
    print(f"image_cases: {len(cases)} images -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
