#!/usr/bin/env python3
"""Python baselines of `vlloc bench`: the same work with onnxruntime + numpy, transformers-torch and FAISS.

    .venv/bin/python tools/bench_python.py MODEL_DIR [--json] [--quick] [--threads 2]
        [--backends ort,torch,faiss] [--sections search,text,vision,index,locate]

Same model files, same inputs and the same thread count as `vlloc bench` (2 by default:
onnxruntime intra_op_num_threads = N, inter_op 1, full graph optimisation; torch.set_num_threads(N),
interop 1; faiss.omp_set_num_threads(N); OMP/OpenBLAS/MKL_NUM_THREADS = N for numpy's BLAS).
Sizes and repeat counts follow src/bench/mod.rs, --quick included.

Sections (rows mirror vlloc bench's: section, name, value, unit, detail, plus backend and key):
  text    one description per call, tokenise + run, over the lines of benches/descriptions.txt (vlloc
          bench reads the same file): ort = tokenizers (the model's tokenizer.json) + onnxruntime; torch = the
          transformers fast tokenizer + CLIPTextModelWithProjection. p50/p90/p99 ms.
  vision  images/s at batch 1, 8, 32 on preprocessed tensors (random pixels in [-1, 1]).
  index   end to end on 1024x512 JPEG panoramas written by `vlloc synth` (as src/bench/mod.rs makes
          them): a ThreadPoolExecutor of --threads workers decodes (PIL) and preprocesses
          (CLIPImageProcessor's steps: shortest edge to 224 bicubic, centre crop, rescale, mean/std;
          tools/finetune.py's code) while the main thread encodes batches of 8, L2-normalises and
          appends the vectors to a file. Timed from the first batch to the last, as vlloc bench does.
  search  exact top-10 inner product, one query at a time as locate does and in batches of 32:
          numpy (matmul + argpartition) and FAISS IndexFlatIP, over the 10,000-view store (as many
          rows as vlloc bench's index: the buildings of --data DIR, else generated ones) and a 1,000,000-row store
          (200,000 with --quick, as vlloc bench).
  locate  warm end to end (encode + score + softmax [+ expected-distance rerank over the largest
          scan]) and cold one-shot (a fresh interpreter per query: imports, model load, answer;
          with --serve, probe locate/cold, ort only).

The torch model is rebuilt from the ONNX weights themselves (tools/finetune.py
model_from_vlloc_dir), so both backends run the same weights; its outputs are checked against
onnxruntime first. A model directory without clip_config.json gets one derived from its
config.json when the shape is a known one (export_clip.py's named shapes, the tiny fixture).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# ONNX Runtime 1.31 writes a telemetry device id and upload queue into the user's cache when it
# starts, unless this is set first (as the vlloc binary does for itself).
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent
sys.path.insert(0, str(TOOLS))

SECTIONS = ["search", "text", "vision", "index", "locate"]
BACKENDS = ["ort", "torch", "faiss"]
BATCHES = [1, 8, 32]  # src/bench/mod.rs vision section
INDEX_BATCH = 8  # src/bench/mod.rs index section
TOP_K = 10
QUERY_BATCH = 32

DESCRIPTIONS_SOURCE = ROOT / "benches" / "descriptions.txt"


def descriptions() -> list[str]:
    """vlloc bench's descriptions, one per line of the file it reads too, so that both sides time
    the same texts (one copy: a stale second copy here would compare different work without a word)."""
    try:
        found = [line for line in DESCRIPTIONS_SOURCE.read_text().splitlines() if line.strip()]
    except OSError as e:
        raise SystemExit(f"bench_python: cannot read the descriptions {DESCRIPTIONS_SOURCE}: {e}") from e
    if not found:
        raise SystemExit(f"bench_python: {DESCRIPTIONS_SOURCE} is empty")
    return found


# ---------------------------------------------------------------------------------------------
# Statistics and output


def percentiles(ms: list[float]) -> dict:
    """As src/bench/mod.rs Latency::of: nearest rank at round((n - 1) q)."""
    s = sorted(ms)
    at = lambda q: s[int(round((len(s) - 1) * q))]  # noqa: E731
    return {"runs": len(s), "p50": at(0.5), "p90": at(0.9), "p99": at(0.99)}


def median(v):
    return sorted(v)[len(v) // 2]  # as src/bench/mod.rs median (upper middle)


class Out:
    def __init__(self, json_mode: bool):
        self.json = json_mode
        self.rows: list[dict] = []
        if not json_mode:
            print(f"{'section':<8} {'backend':<7} {'measure':<58} {'value':>12} {'unit':<10} detail", flush=True)

    def row(self, section, backend, key, name, value, unit, detail=""):
        r = {"section": section, "name": name, "value": float(value), "unit": unit, "detail": detail,
             "backend": backend, "key": key}
        self.rows.append(r)
        line = f"{section:<8} {backend:<7} {name:<58} {value:>12.2f} {unit:<10} {detail}"
        print(line, file=sys.stderr if self.json else sys.stdout, flush=True)

    def note(self, msg):
        print(f"bench_python: {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Models


def ort_session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def ort_tokenizer(model_dir: Path):
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(str(model_dir / "tokenizer.json"))
    tok.no_padding()
    tok.enable_truncation(77)
    return tok  # the normaliser lower-cases; the post-processor adds <|startoftext|> ... <|endoftext|>


def derived_clip_config(model_dir: Path) -> dict | None:
    """The CLIPConfig of a model dir without clip_config.json, when its config.json names a known shape."""
    import export_clip

    cfg = json.loads((model_dir / "config.json").read_text())
    shapes = dict(export_clip.NAMED_SHAPES)
    try:
        import make_tiny_clip

        shapes["tiny-clip"] = make_tiny_clip.TINY
    except Exception:  # noqa: BLE001 (an optional source of one more shape)
        pass
    m = re.match(r"random-init:(\S+)", cfg.get("source", ""))
    names = [m.group(1)] if m and m.group(1) in shapes else list(shapes)
    for name in names:
        s = shapes[name]
        if (s["projection_dim"], s["text"]["hidden_size"], s["vision"]["hidden_size"], s["vision"]["patch_size"],
                s["vision"].get("image_size", 224)) == (cfg.get("projection_dim"), cfg.get("text_hidden_size"),
                                                       cfg.get("vision_hidden_size"), cfg.get("patch_size"),
                                                       cfg.get("image_size")):
            from transformers import CLIPConfig

            text = dict(s["text"], vocab_size=49408, max_position_embeddings=cfg.get("max_position_embeddings", 77),
                        hidden_act=cfg.get("hidden_act", "quick_gelu"), bos_token_id=export_clip.BOS_ID,
                        eos_token_id=export_clip.EOS_ID, pad_token_id=1)
            vision = dict(s["vision"], hidden_act=cfg.get("hidden_act", "quick_gelu"), num_channels=3)
            c = CLIPConfig(text_config=text, vision_config=vision, projection_dim=s["projection_dim"])
            return c.to_dict()
    return None


def torch_towers(model_dir: Path, attn: str, out: Out):
    """(CLIPTextModelWithProjection, CLIPVisionModelWithProjection) with the ONNX files' weights."""
    import export_clip
    import finetune

    if (model_dir / "clip_config.json").is_file():
        model = finetune.model_from_vlloc_dir(model_dir)
    else:
        cfg = derived_clip_config(model_dir)
        if cfg is None:
            raise SystemExit(f"bench_python: {model_dir} has no clip_config.json and its shape is not a known one; "
                             "the torch backend needs the CLIPConfig (tools/finetune.py --export writes it), "
                             "or run with --backends ort,faiss")
        out.note(f"{model_dir} has no clip_config.json: derived it from config.json's shape")
        with tempfile.TemporaryDirectory(prefix="bench-clip-") as tmp:
            for f in ("text_model.onnx", "vision_model.onnx", "config.json"):
                os.symlink((model_dir / f).resolve(), Path(tmp) / f)
            (Path(tmp) / "clip_config.json").write_text(json.dumps(cfg))
            model = finetune.model_from_vlloc_dir(Path(tmp))
    text, vision = export_clip.towers(model)
    del model
    for m in (text, vision):
        m.set_attn_implementation(attn)
    return text.eval(), vision.eval()


def check_parity(tok_ort, text_ort, vision_ort, tok_torch, text_t, vision_t, text: str, size: int) -> str:
    import numpy as np
    import torch

    ids = np.array([tok_ort.encode(text).ids], dtype=np.int64)
    a = text_ort.run(["text_embeds"], {"input_ids": ids, "attention_mask": np.ones_like(ids)})[0]
    enc = tok_torch(text, return_tensors="pt")
    if enc["input_ids"][0].tolist() != ids[0].tolist():
        raise SystemExit("bench_python: the transformers tokenizer and tokenizers disagree on token ids")
    px = np.random.default_rng(5).uniform(-1, 1, (2, 3, size, size)).astype(np.float32)
    c = vision_ort.run(["image_embeds"], {"pixel_values": px})[0]
    with torch.inference_mode():
        b = text_t(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"]).text_embeds.numpy()
        d = vision_t(pixel_values=torch.from_numpy(px)).image_embeds.numpy()
    dt, dv = float(np.abs(a - b).max()), float(np.abs(c - d).max())
    rel = max(dt / float(np.abs(a).max()), dv / float(np.abs(c).max()))
    if rel > 1e-3:
        raise SystemExit(f"bench_python: torch and onnxruntime outputs differ (max abs text {dt:.2e}, "
                         f"vision {dv:.2e}): the torch model is not the ONNX model")
    return f"torch vs onnxruntime max |diff|: text {dt:.1e}, vision {dv:.1e}"


def torch_setup(threads: int):
    """torch on `threads` intra-op threads and one inter-op thread, transformers quiet."""
    import torch
    import transformers

    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)
    transformers.utils.logging.disable_progress_bar()


def ort_encoders(model_dir: Path, threads: int):
    """(tokenizer, text session, vision session, encode(text) -> vector, run(pixels) -> vectors)."""
    import numpy as np

    tok = ort_tokenizer(model_dir)
    text = ort_session(model_dir / "text_model.onnx", threads)
    vision = ort_session(model_dir / "vision_model.onnx", threads)

    def encode(s):
        ids = np.array([tok.encode(s).ids], dtype=np.int64)
        return text.run(["text_embeds"], {"input_ids": ids, "attention_mask": np.ones_like(ids)})[0][0]

    def run(px):
        return vision.run(["image_embeds"], {"pixel_values": px})[0]

    return tok, text, vision, encode, run


def torch_encoders(model_dir: Path, attn: str, out: Out):
    """(tokenizer, text tower, vision tower, encode(text) -> vector, run(pixels) -> vectors), rebuilt
    from the ONNX files' weights; check them with check_parity before timing."""
    import finetune
    import torch

    text_t, vision_t = torch_towers(model_dir, attn, out)
    tok = finetune.vlloc_tokenizer(model_dir)

    def encode(s):
        e = tok(s, return_tensors="pt")
        with torch.inference_mode():
            return text_t(input_ids=e["input_ids"], attention_mask=e["attention_mask"]).text_embeds[0].numpy()

    def run(px):
        with torch.inference_mode():
            return vision_t(pixel_values=torch.from_numpy(px)).image_embeds.numpy()

    return tok, text_t, vision_t, encode, run


# ---------------------------------------------------------------------------------------------
# Data: the stores of vlloc bench


LAYOUT_DATA: Path | None = None  # --data: the dataset whose buildings the stores take their layout from


def dataset_layout(data: Path, limit: int = 10_000):
    """(included views per scan, in vlloc's scan order, up to the first scan that reaches `limit`; poses).

    As src/bench/mod.rs layout_scans over `vlloc bench --data DIR`."""
    d = data / "connectivity"
    if not d.is_dir():
        raise SystemExit(f"bench_python: --data {data}: no connectivity/ folder")
    ids = sorted(f.name[: -len("_connectivity.json")] for f in d.iterdir() if f.name.endswith("_connectivity.json"))
    scans, poses, total = [], {}, 0
    for s in ids:
        if total >= limit:
            break
        recs = [r for r in json.loads((d / f"{s}_connectivity.json").read_text()) if r.get("included", True)]
        scans.append((s, len(recs)))
        poses[s] = [(r["pose"][3], r["pose"][7], r["pose"][11]) for r in recs]
        total += len(recs)
    return scans, poses


def generated_layout(limit: int = 10_000):
    """vlloc bench's buildings without --data (src/bench/mod.rs generated_layout): a scan of 349 views
    and one of the rest, on a 2 m grid of 20 columns."""
    scans = [(s, n) for s, n in (("scan", min(349, limit)), ("rest", max(limit - 349, 0))) if n > 0]
    poses = {s: [(2.0 * (i % 20), 2.0 * (i // 20), 1.5) for i in range(n)] for s, n in scans}
    return scans, poses


def unit_rows(rng, n: int, dim: int):
    import numpy as np

    out = np.empty((n, dim), dtype=np.float32)
    for i in range(0, n, 65536):
        x = rng.random((min(65536, n - i), dim), dtype=np.float32) - 0.5
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        out[i:i + len(x)] = x
    return out


def store_layout(out: Out):
    """The buildings of the 10k-view stores: those of --data, else vlloc bench's generated ones."""
    return dataset_layout(LAYOUT_DATA) if LAYOUT_DATA is not None else generated_layout()


def locate_inputs(scans, poses, dim: int):
    """(largest scan, its vectors, its pose distances, the whole store) of the locate benchmarks: a
    10k-view store (seed 7) and the largest scan's slice of it with Euclidean pose distances."""
    import numpy as np

    store = unit_rows(np.random.default_rng(7), sum(n for _, n in scans), dim)
    largest, n_largest = max(scans, key=lambda s: (s[1], s[0]))
    start = 0
    for s, n in scans:
        if s == largest:
            break
        start += n
    scan_vecs = np.ascontiguousarray(store[start:start + n_largest])
    p = (np.asarray(poses[largest], dtype=np.float64) if poses is not None
         else np.random.default_rng(7).random((n_largest, 3)) * 30)
    dist = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1)).astype(np.float32)
    return largest, scan_vecs, dist, store


def synth_panoramas(tmp: Path, views: int, out: Out) -> list[Path]:
    """1024x512 JPEG panoramas as src/bench/mod.rs index_bench makes them (vlloc synth, seed 11)."""
    data = tmp / "index-data"
    exe = ROOT / "target" / "release" / "vlloc"
    if exe.is_file():
        subprocess.run([str(exe), "synth", "--out", str(data), "--scans", "1", "--seed", "11", "--width", "1024",
                        "--rooms", str(max(views // 4, 4)), "--force"], check=True, stdout=subprocess.DEVNULL)
        return sorted(data.glob("*/matterport_stitched_images/*.jpg"))
    out.note(f"{exe} not built: writing {views} plain synthetic 1024x512 JPEGs with PIL instead")
    import numpy as np
    from PIL import Image, ImageDraw

    rng = np.random.default_rng(11)
    data.mkdir(parents=True)
    paths = []
    for i in range(views):
        im = Image.new("RGB", (1024, 512), tuple(int(c) for c in rng.integers(0, 255, 3)))
        dr = ImageDraw.Draw(im)
        for _ in range(40):
            x, y = int(rng.integers(0, 1000)), int(rng.integers(0, 500))
            dr.rectangle([x, y, x + int(rng.integers(10, 200)), y + int(rng.integers(10, 200))],
                         fill=tuple(int(c) for c in rng.integers(0, 255, 3)))
        p = data / f"{i:04}.jpg"
        im.save(p, quality=90)
        paths.append(p)
    return paths


# ---------------------------------------------------------------------------------------------
# Sections


def text_times(encode, texts, n):
    """Milliseconds of each of n encodes, `texts` in turn."""
    times = []
    for i in range(n):
        t = time.perf_counter()
        encode(texts[i % len(texts)])
        times.append((time.perf_counter() - t) * 1e3)
    return times


def bench_text(out, backend, encode, texts, quick):
    for d in texts[:3]:
        encode(d)
    p = percentiles(text_times(encode, texts, 16 if quick else 64))
    what = {"ort": "tokenizers + onnxruntime", "torch": "transformers tokenizer + CLIPTextModelWithProjection"}[backend]
    for q in ("p50", "p90", "p99"):
        out.row("text", backend, f"text/{q}", f"encode one 20-25 word description ({q})", p[q], "ms",
                f"{what}, tokenise + run, {p['runs']} runs")


def vision_rate(run, batch, size, repeats):
    import numpy as np

    px = (np.random.default_rng(3).random((batch, 3, size, size), dtype=np.float32) * 2 - 1)
    run(px)
    return vision_rate_of(run, px, batch, repeats)


def vision_rate_of(run, px, batch, repeats):
    """Images/s of a warm encoder: the median over `repeats` timed batches."""
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        run(px)
        rates.append(batch / (time.perf_counter() - t))
    return median(rates)


def preprocess_one(path, pre):
    """CLIPImageProcessor's steps with PIL: float32 [3, H, W] (tools/finetune.py's resize and crop)."""
    import numpy as np
    import finetune

    img = finetune.resized_uncropped(Path(path), pre, "pano")
    ch, cw = finetune.crop_size(pre)
    img = finetune.centre_crop(img, ch, cw)
    x = img.astype(np.float32) * np.float32(pre.get("rescale_factor", 1 / 255))
    x -= np.asarray(pre["image_mean"], dtype=np.float32)
    x /= np.asarray(pre["image_std"], dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def index_pipeline(paths, pre, run, batch, workers, vec_path):
    """views/s from the start (model loaded) to the last finished batch, every image's reading,
    decoding and preprocessing inside; decode in a thread pool meanwhile. (Timing from the first
    finished batch instead would leave out the pool's head start: the pool takes every path at
    once, and by the first batch's end it has preprocessed nearly all of a small set.)"""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    started = time.perf_counter()
    with ThreadPoolExecutor(max_workers=workers) as pool, open(vec_path, "wb") as f:
        images = pool.map(preprocess_one, paths, [pre] * len(paths))
        buf = []
        for i, x in enumerate(images):
            buf.append(x)
            if len(buf) == batch or i == len(paths) - 1:
                v = run(np.stack(buf))
                v = v / np.linalg.norm(v, axis=1, keepdims=True)
                f.write(np.ascontiguousarray(v, dtype=np.float32).tobytes())
                buf = []
    return len(paths) / (time.perf_counter() - started)


def top_k(scores, k):
    import numpy as np

    idx = np.argpartition(-scores, k)[:k]
    return idx[np.argsort(-scores[idx], kind="stable")]


def searchers(backend: str, store, all_scans: bool, logit_scale: float, threads: int):
    """(one query -> top-10, a batch of queries -> top-10 each) over `store` for one backend: numpy
    ("ort", the onnxruntime + numpy stack; matmul + argpartition), torch (mv / matmul + topk) or
    FAISS IndexFlatIP. With all_scans, one query also takes the softmax normaliser (log-sum-exp),
    as search_all_scans does."""
    import numpy as np

    if backend == "ort":
        def single(q):
            s = store @ q
            if all_scans:
                z = logit_scale * s
                np.log(np.exp(z - z.max()).sum())
            return top_k(s, TOP_K)

        def batched(qs):
            s = qs @ store.T
            idx = np.argpartition(-s, TOP_K, axis=1)[:, :TOP_K]
            return np.take_along_axis(idx, np.argsort(-np.take_along_axis(s, idx, 1), 1), 1)

        return single, batched
    if backend == "torch":
        import torch

        ts = torch.from_numpy(store)

        def single(q):
            with torch.inference_mode():
                s = torch.mv(ts, torch.from_numpy(q))
                if all_scans:
                    torch.logsumexp(logit_scale * s, 0)
                return torch.topk(s, TOP_K)

        def batched(qs):
            with torch.inference_mode():
                return torch.topk(torch.from_numpy(qs) @ ts.T, TOP_K, dim=1)

        return single, batched
    if backend == "faiss":
        import faiss

        faiss.omp_set_num_threads(threads)
        index = faiss.IndexFlatIP(store.shape[1])
        index.add(store)
        return (lambda q: index.search(q[None], TOP_K)), (lambda qs: index.search(qs, TOP_K))
    raise ValueError(f"unknown backend {backend!r}")


def bench_search(out, backends, store, name, unit, queries, repeats, logit_scale, all_scans):
    """One query at a time and batched; numpy and FAISS. unit: queries/s (10k) or GB/s (1M), as vlloc."""
    import numpy as np

    rows, dim = store.shape
    nbytes = rows * dim * 4
    key = "search/10k" if all_scans else "search/1M"

    def report(backend, ms, suffix="", batch=1, extra=""):
        qps = batch * 1e3 / ms
        gbs = nbytes * batch / ms / 1e6
        if batch == 1 and unit == "GB/s":
            out.row("search", backend, key, name, gbs, "GB/s", f"{ms:.1f} ms/query, {qps:.2f} queries/s{extra}")
        else:
            out.row("search", backend, key + suffix, name + suffix, qps, "queries/s",
                    f"{ms / batch:.3f} ms/query, {gbs:.1f} GB/s{extra}")

    qs = np.stack(queries[:QUERY_BATCH])
    what = {"ort": ("numpy", ", matmul + argpartition"), "torch": ("torch", ", torch.mv + topk"),
            "faiss": ("faiss", ", IndexFlatIP")}
    for backend in ("ort", "torch", "faiss"):
        if backend not in backends:
            continue
        if backend == "faiss":
            try:
                import faiss
            except ImportError:
                out.note("faiss is not installed (pip install faiss-cpu, see tools/requirements.txt): FAISS rows skipped")
                continue
        single, batched = searchers(backend, store, all_scans, logit_scale, out.threads)
        label, extra = what[backend]
        single(queries[0])
        t = []
        for i in range(repeats):
            q = queries[i % len(queries)]
            t0 = time.perf_counter()
            single(q)
            t.append((time.perf_counter() - t0) * 1e3)
        version = f", faiss {faiss.__version__}" if backend == "faiss" else ""
        report(label, median(t), extra=extra + version)
        batched(qs)
        t = []
        for _ in range(max(3, repeats // 16)):
            t0 = time.perf_counter()
            batched(qs)
            t.append((time.perf_counter() - t0) * 1e3)
        report(label, median(t), f", batch {QUERY_BATCH}", QUERY_BATCH,
               ", matmul + topk" if backend == "torch" else extra)
        del single, batched


def locate_once(encode, scale, text, scan_vecs, dist, store=None):
    """One locate: encode, L2-normalise, score, softmax(scale * cos); with dist, the expected-distance
    rerank over the scan (P @ D); without, all scans' top 5. Returns the top-5 view indices."""
    import numpy as np

    q = encode(text)
    q = q / np.linalg.norm(q)
    if dist is not None:
        z = scale * (scan_vecs @ q)
        p = np.exp(z - z.max())
        p /= p.sum()
        return np.argsort(p @ dist, kind="stable")[:5]
    s = store @ q
    z = scale * s
    top = top_k(s, 5)
    p = np.exp(z[top] - z.max()) / np.exp(z - z.max()).sum()
    return top, p


def one_shot(args) -> int:
    """The cold run: what a one-shot locate script does, from interpreter start to the answer."""
    import numpy as np

    store = Path(args.one_shot_store)
    model = Path(args.model)
    scale = json.loads((model / "config.json").read_text())["logit_scale"]
    if args.one_shot_backend == "torch":
        import torch
        from transformers import CLIPTextModelWithProjection, PreTrainedTokenizerFast

        torch_setup(args.threads)
        tok = PreTrainedTokenizerFast.from_pretrained(str(store / "text-tower"))
        text = CLIPTextModelWithProjection.from_pretrained(str(store / "text-tower")).eval()

        def encode(s):
            e = tok(s, return_tensors="pt")
            with torch.inference_mode():
                return text(input_ids=e["input_ids"], attention_mask=e["attention_mask"]).text_embeds[0].numpy()
    else:
        tok = ort_tokenizer(model)
        sess = ort_session(model / "text_model.onnx", args.threads)

        def encode(s):
            ids = np.array([tok.encode(s).ids], dtype=np.int64)
            return sess.run(["text_embeds"], {"input_ids": ids, "attention_mask": np.ones_like(ids)})[0][0]
    vecs = np.load(store / "scan.npy", mmap_mode="r")
    dist = np.load(store / "dist.npy", mmap_mode="r")
    print(json.dumps(locate_once(encode, scale, args.one_shot, vecs, dist).tolist()))
    return 0


def one_shot_times(model_dir: Path, threads: int, texts: list[str], store: Path, backend: str, runs: int) -> list[float]:
    """ms of `runs` one-shot locate scripts (texts in turn), each a fresh interpreter, from the
    spawn to its exit with the answer printed; `store` holds the scan's scan.npy and dist.npy."""
    times = []
    for i in range(runs):
        t = time.perf_counter()
        subprocess.run([sys.executable, __file__, str(model_dir), "--threads", str(threads),
                        "--one-shot", texts[i % len(texts)], "--one-shot-store", str(store),
                        "--one-shot-backend", backend], check=True, stdin=subprocess.DEVNULL,
                       stdout=subprocess.DEVNULL)
        times.append((time.perf_counter() - t) * 1e3)
    return times


# ---------------------------------------------------------------------------------------------
# --serve: one probe at a time, as `vlloc bench --serve` (src/bench/probes.rs; same names and sizes)

PROBES = ["text/p50", "vision/batch1", "vision/batch8", "vision/batch32", "index/pipeline", "search/10k",
          "search/1M", "locate/warm-scan", "locate/warm-all", "locate/cold"]


class Probes:
    """What one backend's probes have built so far (encoders, stores), kept for the next call."""

    def __init__(self, args, backend: str, out: Out):
        import numpy as np

        self.np, self.args, self.backend, self.out = np, args, backend, out
        self.model_dir = args.model
        cfg = json.loads((self.model_dir / "config.json").read_text())
        self.pre = json.loads((self.model_dir / "preprocessor_config.json").read_text())
        self.dim, self.scale = int(cfg["projection_dim"]), float(cfg["logit_scale"])
        self.size = int(cfg.get("image_size", 224))
        self.texts = descriptions()
        self.queries = list(unit_rows(np.random.default_rng(2), 32, self.dim))
        self.tmp = Path(tempfile.mkdtemp(prefix="bench-python-serve-"))
        self.built: dict = {}
        if backend == "torch":
            torch_setup(args.threads)

    def once(self, name, build):
        if name not in self.built:
            self.built[name] = build()
        return self.built[name]

    def encoders(self):
        """(encode(text) -> vector, run(pixels) -> vectors) of this backend."""
        if self.backend == "ort":
            return ort_encoders(self.model_dir, self.args.threads)[3:]
        if self.backend == "torch":
            tok_t, text_t, vision_t, enc, vis = torch_encoders(self.model_dir, self.args.torch_attn, self.out)
            tok, text, vision = ort_encoders(self.model_dir, 1)[:3]
            self.out.note(check_parity(tok, text, vision, tok_t, text_t, vision_t, self.texts[0], self.size))
            return enc, vis
        raise ValueError(f"the {self.backend} backend has no encoders (search probes only)")

    def searcher(self, store, all_scans):
        """One query -> top-10 over `store`, as the search section times this backend."""
        return searchers(self.backend, store, all_scans, self.scale, self.args.threads)[0]

    def measure(self, probe: str):
        """(value, unit, timed runs) of one call of `probe`."""
        np = self.np
        if probe == "text/p50":
            enc = self.once("encoders", self.encoders)[0]
            return median(text_times(enc, self.texts, 64)), "ms", 64
        if probe.startswith("vision/batch") and probe in PROBES:
            batch = int(probe[len("vision/batch"):])
            run = self.once("encoders", self.encoders)[1]
            px = self.once(probe, lambda: (np.random.default_rng(3).random((batch, 3, self.size, self.size),
                                                                            dtype=np.float32) * 2 - 1))
            runs = max(2, 16 // batch)
            return vision_rate_of(run, px, batch, runs), "images/s", runs
        if probe == "index/pipeline":
            run = self.once("encoders", self.encoders)[1]
            paths = self.once("index-data", lambda: synth_panoramas(self.tmp, 24 if self.args.quick else 64, self.out))
            return index_pipeline(paths, self.pre, run, INDEX_BATCH, self.args.threads, self.tmp / "vectors.f32"), \
                "views/s", 1
        if probe == "search/10k":
            def build():
                n10k = sum(n for _, n in store_layout(self.out)[0])
                return self.searcher(unit_rows(np.random.default_rng(1), n10k, self.dim), True)
            search = self.once(probe, build)
            times = []
            for i in range(256):
                q = self.queries[i % len(self.queries)]
                t = time.perf_counter()
                search(q)
                times.append((time.perf_counter() - t) * 1e3)
            return 1e3 / median(times), "queries/s", 256
        if probe == "search/1M":
            rows = 200_000 if self.args.quick else 1_000_000
            search = self.once(probe, lambda: self.searcher(unit_rows(np.random.default_rng(1), rows, self.dim), False))
            times = []
            for q in self.queries[:5]:
                t = time.perf_counter()
                search(q)
                times.append((time.perf_counter() - t) * 1e3)
            return 1e3 / median(times), "queries/s", 5
        if probe in ("locate/warm-scan", "locate/warm-all"):
            enc = self.once("encoders", self.encoders)[0]
            kw = self.once("locate", self.locate_data)[probe]
            times = []
            for i in range(12):
                t = time.perf_counter()
                locate_once(enc, self.scale, self.texts[i % len(self.texts)], **kw)
                times.append((time.perf_counter() - t) * 1e3)
            return median(times), "ms", 12
        if probe == "locate/cold":
            if self.backend != "ort":
                raise ValueError("locate/cold: the ort backend's only here (make bench times torch's one-shot)")
            store = self.once("one-shot-store", self.one_shot_store)
            return median(one_shot_times(self.model_dir, self.args.threads, self.texts, store, "ort", 3)), "ms", 3
        raise ValueError(f"unknown probe {probe!r}: expected one of {', '.join(PROBES)}")

    def one_shot_store(self) -> Path:
        """The largest scan's vectors and pose distances as the one-shot script reads them."""
        np = self.np
        kw = self.once("locate", self.locate_data)["locate/warm-scan"]
        store = self.tmp / "one-shot"
        store.mkdir(exist_ok=True)
        np.save(store / "scan.npy", kw["scan_vecs"])
        np.save(store / "dist.npy", kw["dist"])
        return store

    def locate_data(self):
        """locate_once's arguments per locate probe, as the locate section builds them."""
        _, scan_vecs, dist, store = locate_inputs(*store_layout(self.out), self.dim)
        return {"locate/warm-scan": dict(scan_vecs=scan_vecs, dist=dist),
                "locate/warm-all": dict(scan_vecs=None, dist=None, store=store)}


def serve(args, backend: str) -> int:
    """Probe names on stdin, one JSON line per answer on stdout (as vlloc bench --serve)."""
    probes = Probes(args, backend, Out(True))
    try:
        for line in sys.stdin:
            probe = line.strip()
            if not probe:
                continue
            try:
                value, unit, runs = probes.measure(probe)
                answer = {"probe": probe, "value": float(value), "unit": unit, "runs": runs}
            except Exception as e:  # noqa: BLE001 (reported to the driver, which stops)
                answer = {"probe": probe, "error": f"{type(e).__name__}: {e}"}
            sys.stdout.write(json.dumps(answer) + "\n")
            sys.stdout.flush()
    finally:
        shutil.rmtree(probes.tmp, ignore_errors=True)
    return 0


# ---------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path, help="vlloc model directory (tools/export_clip.py layout)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (rows as vlloc bench --json)")
    ap.add_argument("--quick", action="store_true", help="the sizes of vlloc bench --quick")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", type=Path, help="dataset whose buildings the stores take (as vlloc bench --data)")
    ap.add_argument("--backends", default="ort,torch,faiss", help="some of ort, torch, faiss")
    ap.add_argument("--sections", default=",".join(SECTIONS), help="some of " + ", ".join(SECTIONS))
    ap.add_argument("--torch-attn", default="sdpa", choices=["sdpa", "eager"],
                    help="transformers attention implementation (sdpa: what from_pretrained picks by default)")
    ap.add_argument("--serve", action="store_true",
                    help="answer probes (names on stdin, one JSON line each on stdout) for one backend, as "
                         "`vlloc bench --serve`; tools/bench_paired.py drives both")
    ap.add_argument("--one-shot", help=argparse.SUPPRESS)
    ap.add_argument("--one-shot-store", help=argparse.SUPPRESS)
    ap.add_argument("--one-shot-backend", help=argparse.SUPPRESS)
    args = ap.parse_args()
    global LAYOUT_DATA
    LAYOUT_DATA = args.data
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[v] = str(args.threads)  # before numpy / torch / faiss load their thread pools
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    if args.one_shot is not None:
        return one_shot(args)

    backends = [b for b in args.backends.split(",") if b]
    sections = [s for s in args.sections.split(",") if s]
    for b in backends:
        if b not in BACKENDS:
            ap.error(f"unknown backend {b!r}: expected some of {', '.join(BACKENDS)}")
    if args.serve:
        if len(backends) != 1:
            ap.error("--serve answers for one backend: give --backends ort, torch or faiss")
        return serve(args, backends[0])
    for s in sections:
        if s not in SECTIONS:
            ap.error(f"unknown section {s!r}: expected some of {', '.join(SECTIONS)}")
    model_dir = args.model
    if not (model_dir / "config.json").is_file():
        ap.error(f"{model_dir}: not a model directory (no config.json); `make bench-model` writes one")

    import numpy as np
    import onnxruntime

    out = Out(args.json)
    out.threads = args.threads
    quick = args.quick
    texts = descriptions()
    cfg = json.loads((model_dir / "config.json").read_text())
    pre = json.loads((model_dir / "preprocessor_config.json").read_text())
    dim, scale, size = int(cfg["projection_dim"]), float(cfg["logit_scale"]), int(cfg.get("image_size", 224))
    versions = {"python": sys.version.split()[0], "numpy": np.__version__, "onnxruntime": onnxruntime.__version__}
    models = ("text", "vision", "index", "locate")
    need_ort = "ort" in backends and any(s in sections for s in models)
    need_torch = "torch" in backends and any(s in sections for s in models)

    if "torch" in backends:
        import torch
        import transformers

        torch_setup(args.threads)
        versions.update(torch=torch.__version__, transformers=transformers.__version__)
    tok_ort = text_ort = vision_ort = tok_torch = text_t = vision_t = None
    enc_ort = enc_torch = None
    if need_ort or need_torch:
        tok_ort, text_ort, vision_ort, enc_ort, vis_ort = ort_encoders(model_dir, args.threads)
    if need_torch:
        t0 = time.perf_counter()
        tok_torch, text_t, vision_t, enc_torch, vis_torch = torch_encoders(model_dir, args.torch_attn, out)
        parity = check_parity(tok_ort, text_ort, vision_ort, tok_torch, text_t, vision_t, texts[0], size)
        out.note(f"torch model rebuilt from the ONNX weights in {time.perf_counter() - t0:.1f} s; {parity}")
    encoders = {k: v for k, v in (("ort", enc_ort), ("torch", enc_torch)) if v is not None and k in backends}
    visions = {}
    if "ort" in backends and vision_ort is not None:
        visions["ort"] = vis_ort
    if need_torch:
        visions["torch"] = vis_torch

    tmp = Path(tempfile.mkdtemp(prefix="bench-python-"))
    try:
        rng = np.random.default_rng(1)
        scans, poses = store_layout(out)
        n10k = sum(n for _, n in scans)
        queries = list(unit_rows(np.random.default_rng(2), 32, dim))

        if "search" in sections:
            store = unit_rows(rng, n10k, dim)
            bench_search(out, backends, store, f"exact top-10, all scans ({n10k} views)", "queries/s", queries,
                         64 if quick else 256, scale, True)
            del store
            rows = 200_000 if quick else 1_000_000
            store = unit_rows(rng, rows, dim)
            bench_search(out, backends, store, f"exact top-10, {rows} rows x {dim} f32", "GB/s", queries,
                         5 if quick else 15, scale, False)
            del store

        if "text" in sections:
            for b, enc in encoders.items():
                bench_text(out, b, enc, texts, quick)

        if "vision" in sections:
            for b, run in visions.items():
                for batch in BATCHES:
                    r = vision_rate(run, batch, size, 2 if quick else 4)
                    out.row("vision", b, f"vision/batch{batch}", f"vision encoder, batch {batch}", r, "images/s",
                            "preprocessed tensors")

        if "index" in sections and visions:
            views = 24 if quick else 64
            paths = synth_panoramas(tmp, views, out)
            for b, run in visions.items():
                enc = vision_rate(run, INDEX_BATCH, size, 4)
                out.row("index", b, "index/encoder", f"vision encoder alone, batch {INDEX_BATCH}", enc, "images/s",
                        "preprocessed tensors")
                rate = index_pipeline(paths, pre, run, INDEX_BATCH, args.threads, tmp / f"vectors-{b}.f32")
                out.row("index", b, "index/pipeline", "index pipeline, pano mode", rate, "images/s",
                        f"{len(paths)} 1024x512 JPEGs, batch {INDEX_BATCH}, {args.threads} decode threads "
                        f"(ThreadPoolExecutor, PIL): {100 * rate / enc:.1f}% of the encoder alone")

        if "locate" in sections and encoders:
            largest, scan_vecs, dist, store = locate_inputs(scans, poses, dim)
            np.save(tmp / "scan.npy", scan_vecs)
            np.save(tmp / "dist.npy", dist)
            for b, enc in encoders.items():
                for label, key, kw in (
                        (f"locate --scan {largest} --rerank expected-distance", "locate/warm-scan",
                         dict(scan_vecs=scan_vecs, dist=dist)),
                        (f"locate across all scans ({n10k} views)", "locate/warm-all",
                         dict(scan_vecs=None, dist=None, store=store))):
                    totals = []
                    for i in range(12 if quick else 40):
                        t = time.perf_counter()
                        locate_once(enc, scale, texts[i % len(texts)], **kw)
                        if i >= 2:
                            totals.append((time.perf_counter() - t) * 1e3)
                    lat = percentiles(totals)
                    out.row("locate", b, key, f"warm {label} (p50)", lat["p50"], "ms",
                            f"p99 {lat['p99']:.2f} ms, {lat['runs']} runs; encode + numpy score + softmax"
                            + (" + P @ D (Euclidean pose distances)" if kw["dist"] is not None else " + top 5"))
            if "torch" in encoders:
                text_t.save_pretrained(str(tmp / "text-tower"))
                tok_torch.save_pretrained(str(tmp / "text-tower"))
            for b in encoders:
                lat = percentiles(one_shot_times(model_dir, args.threads, texts, tmp, b, 3 if quick else 7))
                what = ("tokenizers + onnxruntime + numpy, text_model.onnx" if b == "ort" else
                        "transformers + torch, CLIPTextModelWithProjection.from_pretrained (safetensors)")
                out.row("locate", b, "locate/cold", "cold one-shot locate script --scan (p50)", lat["p50"], "ms",
                        f"interpreter start to answer ({what}; mmap'd .npy scan), {lat['runs']} runs")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    if args.json:
        json.dump({"threads": args.threads, "model": str(model_dir), "quick": quick, "versions": versions,
                   "rows": out.rows}, sys.stdout)
        sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
