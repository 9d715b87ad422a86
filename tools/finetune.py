#!/usr/bin/env python3
"""Finetune (or train from scratch) a CLIP on (description, view) pairs: the paper's recipe.

    finetune.py --pairs rxr.jsonl --data DATA --init openai/clip-vit-base-patch32 --out runs/ft \\
        --export models/finetuned
    finetune.py --pairs target/demo-train/queries.jsonl --data target/demo-train \\
        --init-random tools/demo_clip_config.json --lr 1e-3 ... --out target/demo-run --export models/demo
    finetune.py --out runs/ft --resume            # continue an interrupted run with its own settings

Inputs. `--pairs`: JSON Lines of {"scan", "view", "text"} (what tools/rxr_pairs.py and
`vlloc synth` write; extra keys ignored). `--data`: dataset directories in the Matterport layout
(equirectangular panoramas: <scan>/matterport_stitched_images/<view>.{jpg,png} or <view>_rgb.png);
pairs whose view has no panorama are skipped and counted. `--init`: a Hugging Face CLIP
checkpoint (hub id or save_pretrained dir), or a vlloc model directory with a clip_config.json
(what --export writes; models/demo has one): its ONNX weights are loaded back into PyTorch; `--init-random SHAPE|CONFIG.json`: random weights.

The paper's recipe (section "Task and Architecture"): a batch of N (text, image) pairs is encoded,
logits = scale * T I^T (N x N, both sides L2-normalised), softmax turns them into probabilities,
and binary cross-entropy pulls them to the identity matrix; Adam, lr 5e-7, weight decay 1e-3.
The paper does not say along which axis the softmax runs. Our reading (`--loss bce-rows`, the
default): along each row, i.e. for each description a distribution over the batch's images:
exactly the distribution P(view | description) of the paper's equation (1), which is what the
engine computes at query time. `bce-cols` (per image over descriptions) and `bce-both` (the mean
of the two) are offered, and `clip` is CLIP's own symmetric cross-entropy. The loss is
torch's BCELoss (mean over the N^2 entries) on the softmax output, as the paper states it.
Batches never hold one view (or one text) twice, so the identity target is right
(`--batch-scans K` draws each batch from K buildings: harder negatives, like the real task).

Images are preprocessed exactly as `vlloc index --view-mode MODE` does (PIL, the model's
preprocessor_config: `pano` = shortest edge to 224 bicubic then centre crop, `squash` = the whole
panorama resized to 224x224 bicubic; then rescale and CLIP mean/std), cached once per run in
<out>/cache. `--augment roll,flip` rolls the panorama horizontally by a random heading and
mirrors it (a description of a place does not depend on which way the camera faced);
held-out evaluation always uses the exact, unaugmented image.

Run directory <out>: args.json (the settings, reused by --resume), checkpoint/ (CLIPModel
save_pretrained + tokenizer + preprocessor + trainer_state.pt: optimizer, step, position in the
epoch; written atomically every --checkpoint-every steps and at each epoch end), loss.jsonl (one
line per step: step, epoch, loss, lr, logit_scale, elapsed_s), val.jsonl (per-epoch held-out
hits@1 / MRR ranking all of a scan's views, with --val-pairs). `--export DIR` writes the final
weights in the vlloc model layout through tools/export_clip.py, plus DIR/clip_config.json (the
CLIPConfig): `--init DIR` then rebuilds the PyTorch model from the ONNX weights, exactly.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

LOSSES = ("bce-rows", "bce-cols", "bce-both", "clip")
VIEW_MODES = ("pano", "squash")
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]
MAX_SCALE = 100.0


# ---------------------------------------------------------------------------------------------
# Pairs and panoramas


def read_pairs(paths: list[Path]) -> list[dict]:
    rows = []
    for path in paths:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                rec = json.loads(line)
                for k in ("scan", "view", "text"):
                    if not isinstance(rec.get(k), str):
                        raise SystemExit(f"finetune: {path}: line {n}: `{k}` must be a string")
                rows.append({"scan": rec["scan"], "view": rec["view"], "text": rec["text"]})
    return rows


def find_equirect(data_dirs: list[Path], scan: str, view: str) -> Path | None:
    """The equirectangular panorama of a view, in vlloc's lookup order (src/dataset/panorama.rs)."""
    for data in data_dirs:
        for base in (data / scan, data / "v1" / "scans" / scan):
            for ext in (".jpg", ".jpeg", ".png"):
                p = base / "matterport_stitched_images" / f"{view}{ext}"
                if p.is_file():
                    return p
            for p in (base / f"{view}_rgb.png", base / "equirect" / f"{view}_rgb.png"):
                if p.is_file():
                    return p
    return None


def attach_images(pairs: list[dict], data_dirs: list[Path], what: str) -> tuple[list[dict], list[tuple[str, str]], dict]:
    """Keeps pairs with a panorama; returns (pairs with `vi` = index into views, views, paths)."""
    paths: dict[tuple[str, str], Path | None] = {}
    kept, views, index = [], [], {}
    missing = 0
    for p in pairs:
        key = (p["scan"], p["view"])
        if key not in paths:
            paths[key] = find_equirect(data_dirs, *key)
        if paths[key] is None:
            missing += 1
            continue
        if key not in index:
            index[key] = len(views)
            views.append(key)
        kept.append(dict(p, vi=index[key]))
    if missing:
        print(f"finetune: {what}: {missing} pairs skipped, their view has no equirectangular panorama "
              f"under {', '.join(map(str, data_dirs))}", file=sys.stderr)
    if not kept:
        raise SystemExit(f"finetune: {what}: no pair has a panorama (check --data)")
    return kept, views, {k: paths[k] for k in views}


# ---------------------------------------------------------------------------------------------
# Preprocessing (PIL, exactly as vlloc index does for the chosen view mode)


def resample_filter(pre: dict):
    from PIL import Image

    return {0: Image.NEAREST, 1: Image.LANCZOS, 2: Image.BILINEAR, 3: Image.BICUBIC, 4: Image.BOX,
            5: Image.HAMMING}[int(pre.get("resample", 3))]


def crop_size(pre: dict) -> tuple[int, int]:
    c = pre.get("crop_size", {"height": 224, "width": 224})
    if isinstance(c, int):
        return c, c
    return int(c["height"]), int(c["width"])


def resized_uncropped(path: Path, pre: dict, mode: str):
    """The image after the resize step (uint8 HxWx3); the centre crop comes after augmentation."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        im = im.convert("RGB")
        ch, cw = crop_size(pre)
        if mode == "squash":
            size = (cw, ch)
        else:
            s = pre.get("size", {"shortest_edge": 224})
            short = int(s["shortest_edge"]) if isinstance(s, dict) and "shortest_edge" in s else int(s)
            w, h = im.size
            if w <= h:
                size = (short, int(short * h / w))
            else:
                size = (int(short * w / h), short)
        return np.asarray(im.resize(size, resample=resample_filter(pre)), dtype=np.uint8)


def centre_crop(img, ch: int, cw: int):
    h, w = img.shape[-3], img.shape[-2]
    top, left = (h - ch) // 2, (w - cw) // 2
    if top < 0 or left < 0:
        raise ValueError(f"image {w}x{h} is smaller than the crop {cw}x{ch}")
    return img[..., top:top + ch, left:left + cw, :]


def _load_one(job):
    path, pre, mode = job
    return resized_uncropped(Path(path), pre, mode)


def image_cache(views, paths, pre: dict, mode: str, cache_dir: Path, workers: int, progress: bool = True):
    """uint8 [V, H, W, 3] of every view after the resize step, cached on disk by content."""
    import numpy as np

    h = hashlib.sha256(json.dumps([mode, pre.get("size"), pre.get("crop_size"), pre.get("resample")]).encode())
    for key in views:
        st = paths[key].stat()
        h.update(f"{paths[key]}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    cache_dir.mkdir(parents=True, exist_ok=True)
    file = cache_dir / f"images-{mode}-{h.hexdigest()[:16]}.npy"
    if file.is_file():
        return np.load(file, mmap_mode="r")
    jobs = [(str(paths[k]), pre, mode) for k in views]
    from tqdm import tqdm

    if workers > 1:
        from multiprocessing import Pool

        with Pool(workers) as pool:
            arrays = list(tqdm(pool.imap(_load_one, jobs, chunksize=8), total=len(jobs), desc="images", unit="view",
                               disable=not progress))
    else:
        arrays = [_load_one(j) for j in tqdm(jobs, desc="images", unit="view", disable=not progress)]
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1:
        raise SystemExit(f"finetune: panoramas of different sizes after resizing: {sorted(shapes)}; "
                         "use one panorama size per run")
    arr = np.stack(arrays)
    tmp = file.with_suffix(".tmp.npy")
    np.save(tmp, arr)
    os.replace(tmp, file)
    return np.load(file, mmap_mode="r")


def pixel_batch(cache, idx, pre: dict, rng=None, augment=frozenset()):
    """float32 [B, 3, H, W]: optional roll/flip, centre crop, rescale, normalise."""
    import numpy as np
    import torch

    imgs = np.asarray(cache[idx])  # B, H, W, 3 uint8
    if rng is not None and augment:
        imgs = imgs.copy()
        for b in range(len(imgs)):
            if "roll" in augment:
                imgs[b] = np.roll(imgs[b], int(rng.integers(imgs.shape[2])), axis=1)
            if "flip" in augment and rng.random() < 0.5:
                imgs[b] = imgs[b, :, ::-1]
    ch, cw = crop_size(pre)
    imgs = centre_crop(imgs, ch, cw)
    x = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).to(torch.float32)
    x = x * float(pre.get("rescale_factor", 1 / 255))
    mean = torch.tensor(pre.get("image_mean", CLIP_MEAN), dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(pre.get("image_std", CLIP_STD), dtype=torch.float32).view(1, 3, 1, 1)
    return (x - mean) / std


# ---------------------------------------------------------------------------------------------
# Model loading and saving


def is_vlloc_model(path: Path) -> bool:
    try:
        return json.loads((path / "config.json").read_text()).get("format") == "vlloc-clip-onnx"
    except (OSError, ValueError):
        return False


def vlloc_tokenizer(model_dir: Path):
    from transformers import PreTrainedTokenizerFast

    return PreTrainedTokenizerFast(tokenizer_file=str(model_dir / "tokenizer.json"), bos_token="<|startoftext|>",
                                   eos_token="<|endoftext|>", pad_token="<|endoftext|>",
                                   unk_token="<|endoftext|>", model_max_length=77)


def _unpacked_attention(file: Path, node, inits) -> dict:
    """The q, k and v projections of a fused Attention node (tools/fuse_attention.py packs their
    transposed weights side by side, and their biases end to end), named by its layer's module."""
    parts = node.name.strip("/").split("/")
    weight, bias = (inits.get(i) for i in node.input[1:3])
    if len(parts) < 3 or parts[0] != "m" or weight is None or bias is None or weight.shape[1] != 3 * weight.shape[0]:
        raise SystemExit(f"finetune: {file}: cannot unpack the projections of fused attention node {node.name!r}")
    module, hidden = ".".join(parts[1:-1]), weight.shape[0]
    state = {}
    for i, k in enumerate("qkv"):
        state[f"{module}.{k}_proj.weight"] = weight[:, i * hidden:(i + 1) * hidden].T
        state[f"{module}.{k}_proj.bias"] = bias[i * hidden:(i + 1) * hidden]
    return state


def model_from_vlloc_dir(model_dir: Path):
    """The CLIPModel whose towers a vlloc model directory holds, rebuilt from its ONNX files.

    Needs model_dir/clip_config.json (the CLIPConfig; finetune.py's export writes it). Named
    initializers are the parameters themselves; the anonymous MatMul weights (nn.Linear weights,
    transposed by the exporter) are named by the module path of the MatMul node that reads them,
    and a fused text tower's packed attention projections by its Attention node's (unpacked).
    Every parameter must be recovered exactly, or this fails.
    """
    import numpy as np
    import onnx
    import torch
    from onnx import numpy_helper
    from transformers import CLIPConfig, CLIPModel

    config = CLIPConfig.from_json_file(str(model_dir / "clip_config.json"))
    config._attn_implementation = "eager"
    model = CLIPModel(config)
    state: dict[str, np.ndarray] = {}
    for file in ("text_model.onnx", "vision_model.onnx"):
        graph = onnx.load(str(model_dir / file)).graph
        inits = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
        for name, value in inits.items():
            if name.startswith("m."):
                state[name[2:]] = value
        for node in graph.node:
            # The exporter keeps one initializer for equal tensors (e.g. zero biases of a random-init
            # model); the other parameters are Identity nodes of it, named after them.
            if node.op_type == "Identity" and node.input[0].startswith("m.") and node.input[0] in inits \
                    and node.output[0].startswith("m."):
                state[node.output[0][2:]] = inits[node.input[0]]
            if node.op_type == "MatMul" and len(node.input) == 2 and node.input[1] in inits \
                    and not node.input[1].startswith("m."):
                parts = node.name.strip("/").split("/")
                if len(parts) < 3 or parts[0] != "m":
                    raise SystemExit(f"finetune: {model_dir / file}: cannot name the weight of node {node.name!r}")
                state[".".join(parts[1:-1]) + ".weight"] = inits[node.input[1]].T
            if node.op_type == "Attention" and node.domain == "com.microsoft":
                state.update(_unpacked_attention(model_dir / file, node, inits))
    params = dict(model.named_parameters())
    missing = [k for k in params if k not in state and k != "logit_scale"]
    unknown = [k for k in state if k not in params]
    if missing or unknown:
        raise SystemExit(f"finetune: {model_dir}: ONNX weights do not fit clip_config.json "
                         f"(missing {missing[:5]}, unknown {unknown[:5]})")
    with torch.no_grad():
        for k, v in state.items():
            if tuple(params[k].shape) != v.shape:
                raise SystemExit(f"finetune: {model_dir}: {k} is {list(v.shape)} in ONNX, "
                                 f"{list(params[k].shape)} in clip_config.json")
            params[k].copy_(torch.from_numpy(np.array(v, dtype=np.float32, copy=True)))
        scale = json.loads((model_dir / "config.json").read_text())["logit_scale"]
        model.logit_scale.fill_(math.log(scale))
    return model


def load_start(args):
    """(CLIPModel, tokenizer, preprocessor dict, description) to start from."""
    import export_clip
    from transformers import CLIPModel

    if args.init_random:
        model, tok, pre, source = export_clip.load(args.init_random, True, args.seed)
        return model, tok, pre, source
    init = Path(args.init)
    if init.is_dir() and is_vlloc_model(init):
        if (init / "clip_config.json").is_file():
            model = model_from_vlloc_dir(init)
        elif (init / "checkpoint" / "config.json").is_file():
            model = CLIPModel.from_pretrained(str(init / "checkpoint"), attn_implementation="eager",
                                              local_files_only=True).float()
        else:
            raise SystemExit(f"finetune: {init} is a vlloc model without clip_config.json (the CLIPConfig its "
                             "ONNX towers were exported from); start from the Hugging Face checkpoint it was "
                             "exported from instead")
        tok = vlloc_tokenizer(init)
        pre = json.loads((init / "preprocessor_config.json").read_text())
        return model, tok, pre, str(init)
    model, tok, pre, source = export_clip.load(args.init, False, 0)
    return model.float(), tok, pre, source


def save_checkpoint(run: Path, model, tok, pre: dict, state: dict) -> None:
    import torch

    tmp = run / "checkpoint.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    model.save_pretrained(str(tmp))
    tok.save_pretrained(str(tmp))
    (tmp / "preprocessor_config.json").write_text(json.dumps(pre, indent=2) + "\n")
    torch.save(state, tmp / "trainer_state.pt")
    final = run / "checkpoint"
    old = run / "checkpoint.old"
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


def load_checkpoint(run: Path):
    import torch
    from transformers import AutoTokenizer, CLIPModel

    ck = run / "checkpoint"
    if not (ck / "trainer_state.pt").is_file():
        old = run / "checkpoint.old"  # crash between the two renames of save_checkpoint
        if (old / "trainer_state.pt").is_file():
            ck = old
        else:
            raise SystemExit(f"finetune: --resume: no checkpoint in {run}")
    model = CLIPModel.from_pretrained(str(ck), attn_implementation="eager", local_files_only=True).float()
    tok = AutoTokenizer.from_pretrained(str(ck))
    pre = json.loads((ck / "preprocessor_config.json").read_text())
    state = torch.load(ck / "trainer_state.pt", weights_only=False, map_location="cpu")
    return model, tok, pre, state


def compact_vocab(model, used: list[int]) -> None:
    """Swap the text tower's token embedding for one whose only trainable rows are `used`."""
    import torch

    class CompactEmbedding(torch.nn.Module):
        def __init__(self, full: torch.nn.Embedding, used_ids: list[int]):
            super().__init__()
            self.num_embeddings, self.embedding_dim = full.weight.shape
            self.register_buffer("full", full.weight.detach().clone(), persistent=False)
            used_t = torch.tensor(used_ids, dtype=torch.int64)
            remap = torch.full((self.num_embeddings,), -1, dtype=torch.int64)
            remap[used_t] = torch.arange(len(used_ids))
            self.register_buffer("used", used_t, persistent=False)
            self.register_buffer("remap", remap, persistent=False)
            self.weight_c = torch.nn.Parameter(full.weight.detach()[used_t].clone())

        def forward(self, ids):
            r = self.remap[ids]
            known = (r >= 0).unsqueeze(-1)
            return torch.where(known, self.weight_c[r.clamp(min=0)], self.full[ids])

        def merged(self) -> torch.nn.Embedding:
            w = self.full.clone()
            w[self.used] = self.weight_c.detach()
            e = torch.nn.Embedding(self.num_embeddings, self.embedding_dim)
            e.weight.data.copy_(w)
            return e

    emb = model.text_model.embeddings
    emb.token_embedding = CompactEmbedding(emb.token_embedding, used)


class full_vocab:
    """Context manager: the model with a plain nn.Embedding (for saving), compact again after."""

    def __init__(self, model):
        self.emb = model.text_model.embeddings
        self.compact = None

    def __enter__(self):
        te = self.emb.token_embedding
        if hasattr(te, "merged"):
            self.compact = te
            self.emb.token_embedding = te.merged()
        return self

    def __exit__(self, *exc):
        if self.compact is not None:
            self.emb.token_embedding = self.compact
        return False


# ---------------------------------------------------------------------------------------------
# Batches and loss


def epoch_batches(pairs: list[dict], batch_size: int, batch_scans: int, seed: int, epoch: int) -> list[list[int]]:
    """Pair indices per batch for one epoch: no view and no text twice in a batch."""
    import numpy as np

    rng = np.random.default_rng([seed, epoch])
    if batch_scans > 0:
        by_scan = defaultdict(list)
        for i, p in enumerate(pairs):
            by_scan[p["scan"]].append(i)
        scans = sorted(by_scan)
        rng.shuffle(scans)
        groups = [sum((by_scan[s] for s in scans[k:k + batch_scans]), []) for k in range(0, len(scans), batch_scans)]
    else:
        groups = [list(range(len(pairs)))]
    batches = []
    for group in groups:
        order = [group[i] for i in rng.permutation(len(group))]
        open_batches: list[tuple[list[int], set, set]] = []
        for i in order:
            v, t = pairs[i]["vi"], pairs[i]["text"]
            for b in open_batches:
                if v not in b[1] and t not in b[2]:
                    break
            else:
                b = ([], set(), set())
                open_batches.append(b)
            b[0].append(i)
            b[1].add(v)
            b[2].add(t)
            if len(b[0]) == batch_size:
                batches.append(b[0])
                open_batches.remove(b)
        batches.extend(b[0] for b in open_batches if len(b[0]) >= 2)
    order = rng.permutation(len(batches))
    return [batches[i] for i in order]


def contrastive_loss(logits, kind: str):
    """logits [N texts, N images]; target: the identity."""
    import torch
    import torch.nn.functional as F

    n = logits.shape[0]
    eye = torch.eye(n, dtype=logits.dtype, device=logits.device)
    if kind == "clip":
        target = torch.arange(n, device=logits.device)
        return (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target)) / 2
    rows = lambda: F.binary_cross_entropy(logits.softmax(dim=1), eye)  # noqa: E731
    cols = lambda: F.binary_cross_entropy(logits.softmax(dim=0), eye)  # noqa: E731
    if kind == "bce-rows":
        return rows()
    if kind == "bce-cols":
        return cols()
    if kind == "bce-both":
        return (rows() + cols()) / 2
    raise ValueError(kind)


def _embeds(out):
    import torch

    return out if isinstance(out, torch.Tensor) else out.pooler_output


def encode_texts(model, ids_list, pad_id: int):
    import torch

    n = max(len(x) for x in ids_list)
    ids = torch.full((len(ids_list), n), pad_id, dtype=torch.int64)
    mask = torch.zeros((len(ids_list), n), dtype=torch.int64)
    for i, x in enumerate(ids_list):
        ids[i, :len(x)] = torch.tensor(x, dtype=torch.int64)
        mask[i, :len(x)] = 1
    dev = model.logit_scale.device
    t = _embeds(model.get_text_features(input_ids=ids.to(dev), attention_mask=mask.to(dev)))
    return torch.nn.functional.normalize(t, dim=-1)


def encode_images(model, pixels):
    import torch

    pixels = pixels.to(model.logit_scale.device)
    return torch.nn.functional.normalize(_embeds(model.get_image_features(pixel_values=pixels)), dim=-1)


def logit_scale_value(model, fixed: float | None):
    import torch

    if fixed is not None:
        return torch.tensor(fixed, device=model.logit_scale.device)
    return model.logit_scale.exp().clamp(max=MAX_SCALE)


# ---------------------------------------------------------------------------------------------
# Held-out evaluation (all of a scan's views ranked, as vlloc eval --protocol all does)


def evaluate(model, val, cache, pre, tok_ids, pad_id, batch=64) -> dict:
    import torch

    pairs, views = val
    model.eval()
    with torch.no_grad():
        img = torch.cat([encode_images(model, pixel_batch(cache, list(range(k, min(k + batch, len(views)))), pre))
                         for k in range(0, len(views), batch)])
        txt = torch.cat([encode_texts(model, tok_ids[k:k + batch], pad_id) for k in range(0, len(pairs), batch)])
    model.train()
    by_scan = defaultdict(list)
    for vi, (scan, _) in enumerate(views):
        by_scan[scan].append(vi)
    hits = rr = 0.0
    for qi, p in enumerate(pairs):
        cand = by_scan[p["scan"]]
        scores = img[cand] @ txt[qi]
        target = scores[cand.index(p["vi"])]
        rank = int((scores > target).sum().item()) + 1
        hits += rank == 1
        rr += 1.0 / rank
    n = len(pairs)
    random_hits = sum(1.0 / len(by_scan[p["scan"]]) for p in pairs) / n
    return {"hits1": hits / n, "mrr": rr / n, "random_hits1": random_hits, "queries": n}


# ---------------------------------------------------------------------------------------------
# Main


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, logs, cache)")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out with its saved settings")
    ap.add_argument("--pairs", type=Path, action="append", help="training pairs JSONL; repeatable")
    ap.add_argument("--data", type=Path, action="append", help="dataset directory with the panoramas; repeatable")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--init", help="HF CLIP checkpoint (hub id or dir) or a vlloc model dir with clip_config.json")
    src.add_argument("--init-random", metavar="SHAPE|CONFIG", help="random weights: a named shape of "
                     "export_clip.py (vit-b-32, ...) or a CLIPConfig JSON file")
    ap.add_argument("--view-mode", choices=VIEW_MODES, default="pano",
                    help="what the model sees of a panorama; index with the same mode (default pano)")
    ap.add_argument("--epochs", type=float, help="passes over the pairs (default 1; with --resume: a new total)")
    ap.add_argument("--max-steps", type=int, help="stop after this many steps (with --resume: a new total)")
    ap.add_argument("--batch-size", type=int, default=32, help="N pairs per contrastive batch (default 32)")
    ap.add_argument("--batch-scans", type=int, default=0,
                    help="draw each batch from this many buildings (0: from anywhere, default)")
    ap.add_argument("--lr", type=float, default=5e-7, help="learning rate (default 5e-7, the paper's)")
    ap.add_argument("--weight-decay", type=float, default=1e-3, help="weight decay (default 1e-3, the paper's)")
    ap.add_argument("--optimizer", choices=["adam", "adamw"], default="adam",
                    help="adam (the paper's: L2 weight decay) or adamw (decoupled)")
    ap.add_argument("--schedule", choices=["constant", "cosine"], default="constant",
                    help="learning-rate schedule (default constant)")
    ap.add_argument("--warmup-steps", type=int, default=0, help="linear warm-up steps (default 0)")
    ap.add_argument("--loss", choices=LOSSES, default="bce-rows",
                    help="bce-rows (default: the paper's softmax + BCE against the identity, softmax per "
                         "description), bce-cols, bce-both, or clip (symmetric cross-entropy)")
    ap.add_argument("--logit-scale", type=float,
                    help="fix the logit multiplier to this value (default: the model's, learnt)")
    ap.add_argument("--init-logit-scale", type=float, help="start the learnt multiplier at this value")
    ap.add_argument("--augment", default="", help="comma list of roll, flip (default none)")
    ap.add_argument("--val-pairs", type=Path, action="append", help="held-out pairs, evaluated each epoch")
    ap.add_argument("--val-data", type=Path, action="append", help="dataset dirs of --val-pairs (default --data)")
    ap.add_argument("--val-every", type=int, default=0, help="also evaluate every N steps (default: epochs only)")
    ap.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    ap.add_argument("--log-every", type=int, default=1, help="steps between loss.jsonl lines (default 1)")
    ap.add_argument("--export", type=Path, help="write the final model here in the vlloc layout")
    ap.add_argument("--export-name", help="model name recorded in the exported config.json")
    ap.add_argument("--train-vocab", choices=["all", "used"], default="all",
                    help="used: keep only the token-embedding rows the training texts use as a trainable "
                         "table (same updates for those rows, far less optimizer work; the other rows keep "
                         "their start values instead of decaying); default all")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu",
                    help="torch device: auto (cuda if torch sees a GPU), cpu or cuda (default %(default)s: the "
                         "demo model's figures are the CPU's; a run may --resume on another device)")
    ap.add_argument("--workers", type=int, default=2, help="image preprocessing processes (default 2)")
    ap.add_argument("--seed", type=int, default=0, help="seed of init, batch order and augmentation")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


SAVED = ("pairs", "data", "init", "init_random", "view_mode", "epochs", "max_steps", "batch_size", "batch_scans",
         "lr", "weight_decay", "optimizer", "schedule", "warmup_steps", "loss", "logit_scale", "init_logit_scale",
         "augment", "train_vocab", "val_pairs", "val_data", "val_every", "checkpoint_every", "log_every", "seed")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    run: Path = args.out
    try:
        import export_clip
    except ImportError as e:
        raise SystemExit(f"finetune: needs torch ({e}); run `make venv`")
    device = export_clip.torch_device(args.device, "finetune")  # before anything is written
    if args.resume:
        saved = json.loads((run / "args.json").read_text())
        overrides = {k: getattr(args, k) for k in ("epochs", "max_steps") if getattr(args, k) is not None}
        saved.update(overrides)
        if overrides:
            (run / "args.json").write_text(json.dumps(saved, indent=2) + "\n")
        for k in SAVED:
            v = saved.get(k)
            if k in ("pairs", "data", "val_pairs", "val_data") and v is not None:
                v = [Path(x) for x in v]
            setattr(args, k, v)
    else:
        if args.epochs is None:
            args.epochs = 1.0
        if not args.pairs or not args.data:
            raise SystemExit("finetune: --pairs and --data are required (or --resume)")
        if not args.init and not args.init_random:
            raise SystemExit("finetune: give --init CHECKPOINT or --init-random SHAPE (or --resume)")
        if (run / "checkpoint").exists():
            raise SystemExit(f"finetune: {run} already holds a run; --resume it or choose another --out")
        run.mkdir(parents=True, exist_ok=True)
        (run / "args.json").write_text(json.dumps(
            {k: ([str(x) for x in v] if isinstance(v, list) else v) for k, v in
             ((k, getattr(args, k)) for k in SAVED)}, indent=2) + "\n")

    try:
        import numpy as np
        import torch
    except ImportError as e:
        raise SystemExit(f"finetune: needs torch and numpy ({e}); run `make venv`")
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    augment = frozenset(a for a in (args.augment or "").split(",") if a)
    if augment - {"roll", "flip"}:
        raise SystemExit(f"finetune: unknown --augment {sorted(augment - {'roll', 'flip'})}")

    if args.resume:
        model, tok, pre, state = load_checkpoint(run)
    else:
        torch.manual_seed(args.seed)
        model, tok, pre, source = load_start(args)
        if args.init_logit_scale is not None:
            with torch.no_grad():
                model.logit_scale.fill_(math.log(args.init_logit_scale))
        state = {"step": 0, "epoch": 0, "batch": 0, "optimizer": None, "source": source, "elapsed_s": 0.0}
    model.train()
    if args.logit_scale is not None:
        model.logit_scale.requires_grad_(False)
        with torch.no_grad():
            model.logit_scale.fill_(math.log(args.logit_scale))

    pairs, views, paths = attach_images(read_pairs(args.pairs), args.data, "training pairs")
    cache = image_cache(views, paths, pre, args.view_mode, run / "cache", args.workers, not args.no_progress)
    pad_id = tok.pad_token_id if tok.pad_token_id is not None else 49407
    ids = tok([p["text"] for p in pairs], truncation=True, max_length=77)["input_ids"]
    val = None
    if args.val_pairs:
        vp, vviews, vpaths = attach_images(read_pairs(args.val_pairs), args.val_data or args.data, "held-out pairs")
        vcache = image_cache(vviews, vpaths, pre, args.view_mode, run / "cache", args.workers, not args.no_progress)
        vids = tok([p["text"] for p in vp], truncation=True, max_length=77)["input_ids"]
        val = ((vp, vviews), vcache, vids)

    steps_per_epoch = len(epoch_batches(pairs, args.batch_size, args.batch_scans, args.seed, 0))
    total = int(math.ceil(args.epochs * steps_per_epoch))
    if args.max_steps:
        total = min(total, args.max_steps)
    if args.train_vocab == "used":
        compact_vocab(model, sorted({t for x in ids for t in x}))
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt_cls = torch.optim.Adam if args.optimizer == "adam" else torch.optim.AdamW
    opt = opt_cls(params, lr=args.lr, weight_decay=args.weight_decay)
    if state["optimizer"] is not None:
        opt.load_state_dict(state["optimizer"])

    def lr_at(step: int) -> float:
        if args.warmup_steps and step < args.warmup_steps:
            return args.lr * (step + 1) / args.warmup_steps
        if args.schedule == "cosine":
            k = (step - args.warmup_steps) / max(1, total - args.warmup_steps)
            return args.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, k)))
        return args.lr

    # The loss log holds exactly the steps up to the checkpoint (a crashed run's tail is dropped).
    log_path = run / "loss.jsonl"
    val_path = run / "val.jsonl"
    for path, key in ((log_path, "step"), (val_path, "step")):
        if path.exists():
            keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)[key] <= state["step"]]
            path.write_text("".join(ln + "\n" for ln in keep))
    log = open(log_path, "a")

    print(f"finetune: {len(pairs)} pairs over {len(views)} views of {len({v[0] for v in views})} scans; "
          f"{steps_per_epoch} batches of <= {args.batch_size} per epoch, {total} steps; view mode "
          f"{args.view_mode}; loss {args.loss}; lr {args.lr:g}; start {state['source']}"
          + (f"; resuming at step {state['step']}" if state["step"] else ""), file=sys.stderr)

    def do_val(step, epoch):
        if val is None:
            return None
        r = evaluate(model, val[0], val[1], pre, val[2], pad_id)
        r.update(step=step, epoch=epoch)
        with open(val_path, "a") as f:
            f.write(json.dumps(r) + "\n")
        tqdm.write(f"finetune: step {step} epoch {epoch}: held-out hits@1 {100 * r['hits1']:.1f}% "
                   f"(random {100 * r['random_hits1']:.1f}%), MRR {r['mrr']:.3f}")
        return r

    def checkpoint(step, epoch, batch):
        state.update(step=step, epoch=epoch, batch=batch, optimizer=opt.state_dict(),
                     elapsed_s=elapsed0 + time.time() - t_start, cpu_s=cpu0 + time.process_time() - c_start)
        log.flush()
        with full_vocab(model):
            save_checkpoint(run, model, tok, pre, state)

    if state["step"] == 0 and val is not None:
        do_val(0, 0)
    step, epoch, first = state["step"], state["epoch"], state["batch"]
    t_start, c_start = time.time(), time.process_time()
    elapsed0, cpu0 = state["elapsed_s"], state.get("cpu_s", 0.0)
    bar = tqdm(total=total, initial=step, disable=args.no_progress, unit="step", dynamic_ncols=True)
    ema = None
    while step < total:
        batches = epoch_batches(pairs, args.batch_size, args.batch_scans, args.seed, epoch)
        bi = first
        while bi < len(batches) and step < total:
            idx = batches[bi]
            rng = np.random.default_rng([args.seed, 1, step])
            pixels = pixel_batch(cache, [pairs[i]["vi"] for i in idx], pre, rng, augment)
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            t = encode_texts(model, [ids[i] for i in idx], pad_id)
            im = encode_images(model, pixels)
            scale = logit_scale_value(model, args.logit_scale)
            loss = contrastive_loss(scale * t @ im.t(), args.loss)
            scale = float(scale.detach())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bi += 1
            lv = float(loss.item())
            ema = lv if ema is None else 0.98 * ema + 0.02 * lv
            if step % args.log_every == 0 or step == total:
                log.write(json.dumps({"step": step, "epoch": epoch, "loss": lv, "lr": lr_at(step - 1),
                                      "logit_scale": scale, "batch": len(idx),
                                      "elapsed_s": round(elapsed0 + time.time() - t_start, 3),
                                      "cpu_s": round(cpu0 + time.process_time() - c_start, 3)}) + "\n")
            bar.set_postfix(loss=f"{ema:.4f}", scale=f"{scale:.1f}", epoch=epoch)
            bar.update(1)
            if args.val_every and step % args.val_every == 0:
                do_val(step, epoch)
            if step % args.checkpoint_every == 0 and step < total and bi < len(batches):
                checkpoint(step, epoch, bi)
        if bi >= len(batches):  # epoch done
            epoch, first = epoch + 1, 0
            if step < total:
                if not (args.val_every and step % args.val_every == 0):
                    do_val(step, epoch)
                checkpoint(step, epoch, 0)
        else:
            first = bi
    bar.close()
    final_val = None
    if val is not None:
        final_val = do_val(step, epoch) if not (args.val_every and step % args.val_every == 0) else \
            json.loads(val_path.read_text().splitlines()[-1])
    checkpoint(step, epoch, first)
    log.close()
    elapsed, cpu = state["elapsed_s"], state["cpu_s"]
    print(f"finetune: {step} steps in {elapsed:.0f} s ({cpu:.0f} CPU s); checkpoint in {run / 'checkpoint'}",
          file=sys.stderr)
    summary = {"steps": step, "epochs": epoch, "elapsed_s": elapsed, "cpu_s": cpu, "val": final_val}
    (run / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    if args.export:
        export_model(run, args.export, args.export_name, args.view_mode)
    return 0


def export_model(run: Path, out: Path, name: str | None, view_mode: str) -> None:
    """The run's checkpoint -> the vlloc model layout (tools/export_clip.py), plus out/clip_config.json
    (the CLIPConfig, so that `--init OUT` can rebuild the PyTorch model from the ONNX files) and
    out/view_mode (the view mode it was trained on: `vlloc index` uses it unless told otherwise)."""
    import export_clip

    ck = run / "checkpoint"
    info = export_clip.export(str(ck), out, name=name or f"finetuned:{run.name}")
    cfg = json.loads((out / "config.json").read_text())
    cfg["source"] = f"tools/finetune.py run {run.name}"
    (out / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    clip_cfg = json.loads((ck / "config.json").read_text())
    for k in ("dtype", "torch_dtype", "architectures", "transformers_version"):
        clip_cfg.pop(k, None)
    (out / "clip_config.json").write_text(json.dumps(clip_cfg, indent=2, sort_keys=True) + "\n")
    (out / "view_mode").write_text(view_mode + "\n")
    stale = out / "checkpoint"
    if stale.is_dir():
        shutil.rmtree(stale)
    print(f"finetune: exported {out} (logit_scale {info['logit_scale']:.2f})", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
