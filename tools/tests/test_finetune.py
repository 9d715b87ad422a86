"""tools/finetune.py: the paper's loss, batching, a small run that lowers the loss, resume, export.

Needs torch and transformers (the project venv: `make venv`); skipped with a message without them.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="tools/finetune.py needs torch; install the venv with `make venv`")
pytest.importorskip("transformers", reason="tools/finetune.py needs transformers; install the venv with `make venv`")
np = pytest.importorskip("numpy")
Image = pytest.importorskip("PIL.Image")

TOOLS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TOOLS))
import finetune  # noqa: E402

COLOURS = {"red": (220, 30, 30), "green": (30, 200, 40), "blue": (30, 40, 220), "yellow": (230, 220, 30),
           "white": (245, 245, 245), "black": (10, 10, 10), "purple": (140, 30, 160), "orange": (250, 140, 20)}

# A CLIP much smaller than the tiny fixture: one layer per tower.
MICRO = {
    "projection_dim": 16, "logit_scale_init_value": math.log(10.0),
    "text_config": {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                    "vocab_size": 49408, "max_position_embeddings": 77, "hidden_act": "quick_gelu",
                    "bos_token_id": 49406, "eos_token_id": 49407, "pad_token_id": 1},
    "vision_config": {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                      "image_size": 224, "patch_size": 32, "hidden_act": "quick_gelu", "num_channels": 3},
}


def make_dataset(root: Path) -> Path:
    """Two scans of four views; each panorama is one colour with a stripe; two texts per view."""
    pairs = []
    names = list(COLOURS)
    for s, scan in enumerate(["scanAAAAAAA", "scanBBBBBBB"]):
        for v in range(4):
            name = names[4 * s + v]
            view = f"{4 * s + v:032x}"
            img = np.zeros((64, 128, 3), dtype=np.uint8)
            img[:] = COLOURS[name]
            img[28:36, :] = 128
            p = root / scan / "matterport_stitched_images" / f"{view}.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(p)
            pairs.append({"scan": scan, "view": view, "text": f"a {name} room"})
            pairs.append({"scan": scan, "view": view, "text": f"the walls are {name}"})
    (root / "pairs.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))
    (root / "micro.json").write_text(json.dumps(MICRO))
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ftdata"))


def losses(run: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (run / "loss.jsonl").read_text().splitlines()]


def base_args(data: Path, run: Path, *extra: str) -> list[str]:
    return ["--pairs", str(data / "pairs.jsonl"), "--data", str(data), "--init-random", str(data / "micro.json"),
            "--out", str(run), "--view-mode", "squash", "--batch-size", "8", "--lr", "3e-3", "--workers", "1",
            "--no-progress", "--threads", "2", *extra]


def test_paper_loss_values():
    # Uniform logits: every softmax entry is 1/N; BCE against the identity, mean over N^2 entries.
    n = 4
    expected = (n * -math.log(1 / n) + (n * n - n) * -math.log(1 - 1 / n)) / (n * n)
    zero = torch.zeros(n, n)
    for kind in ("bce-rows", "bce-cols", "bce-both"):
        assert finetune.contrastive_loss(zero, kind).item() == pytest.approx(expected, rel=1e-6)
    assert finetune.contrastive_loss(zero, "clip").item() == pytest.approx(math.log(n), rel=1e-6)
    # A confident, right model is near 0; rows and columns differ for a non-symmetric matrix.
    good = 30 * torch.eye(n)
    assert finetune.contrastive_loss(good, "bce-rows").item() < 1e-6
    skew = torch.tensor([[5.0, 0, 0], [5.0, 0, 0], [0, 0, 5.0]])
    assert finetune.contrastive_loss(skew, "bce-rows").item() != pytest.approx(
        finetune.contrastive_loss(skew, "bce-cols").item())


def test_batches_never_repeat_a_view_or_text():
    pairs = [{"scan": f"s{i % 3}", "view": f"v{i % 10}", "vi": i % 10, "text": f"t{i % 7}"} for i in range(200)]
    for scans in (0, 1, 2):
        batches = finetune.epoch_batches(pairs, 8, scans, seed=1, epoch=0)
        seen = sorted(i for b in batches for i in b)
        assert len(seen) == len(set(seen))
        for b in batches:
            assert len({pairs[i]["vi"] for i in b}) == len(b)
            assert len({pairs[i]["text"] for i in b}) == len(b)
            assert 2 <= len(b) <= 8
            if scans == 1:
                assert len({pairs[i]["scan"] for i in b}) == 1
    assert finetune.epoch_batches(pairs, 8, 0, 1, 0) == finetune.epoch_batches(pairs, 8, 0, 1, 0)


def test_squash_and_pano_preprocessing_match_pil(data):
    p = next((data / "scanAAAAAAA" / "matterport_stitched_images").glob("*.png"))
    pre = {"size": {"shortest_edge": 224}, "crop_size": {"height": 224, "width": 224}, "resample": 3}
    with Image.open(p) as im:
        squash = np.asarray(im.convert("RGB").resize((224, 224), Image.BICUBIC))
        pano = np.asarray(im.convert("RGB").resize((448, 224), Image.BICUBIC))[:, 112:336]
    assert (finetune.resized_uncropped(p, pre, "squash") == squash).all()
    got = finetune.centre_crop(finetune.resized_uncropped(p, pre, "pano"), 224, 224)
    assert (got == pano).all()


def test_small_run_lowers_the_loss_resumes_and_exports(data, tmp_path):
    run = tmp_path / "run"
    # 16 pairs, batches of 8: 2 steps per epoch; 40 steps.
    assert finetune.main(base_args(data, run, "--epochs", "20", "--max-steps", "25", "--train-vocab", "used",
                                   "--augment", "flip", "--checkpoint-every", "10")) == 0
    first = losses(run)
    assert len(first) == 25
    # Resume with a new total: the log continues at step 26.
    assert finetune.main(["--out", str(run), "--resume", "--max-steps", "40", "--no-progress"]) == 0
    log = [json.loads(line) for line in (run / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 41))
    ls = [r["loss"] for r in log]
    start, end = np.mean(ls[:2]), np.mean(ls[-4:])
    print(f"loss {start:.4f} -> {end:.4f}")
    assert end < 0.6 * start, (start, end)
    state = torch.load(run / "checkpoint" / "trainer_state.pt", weights_only=False)
    assert state["step"] == 40 and state["epoch"] == 20

    out = tmp_path / "model"
    finetune.export_model(run, out, "micro-test", "squash")
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["format"] == "vlloc-clip-onnx" and cfg["projection_dim"] == 16
    assert (out / "view_mode").read_text() == "squash\n"
    assert cfg["text_attention"] == "fused"  # so the --init below unpacks the fused projections
    for f in ("text_model.onnx", "vision_model.onnx", "tokenizer.json", "preprocessor_config.json", "clip_config.json"):
        assert (out / f).is_file(), f
    # The exported directory is a valid --init: the PyTorch model is rebuilt from the ONNX weights, exactly.
    model, _, _, _ = finetune.load_start(finetune.parse_args(["--out", str(tmp_path / "x"), "--init", str(out)]))
    from transformers import CLIPModel

    ref = CLIPModel.from_pretrained(str(run / "checkpoint")).state_dict()
    got = model.state_dict()
    assert set(got) == set(ref)
    for k in ref:
        assert torch.equal(got[k], ref[k]), k


def test_refuses_to_overwrite_a_run(data, tmp_path):
    run = tmp_path / "run"
    assert finetune.main(base_args(data, run, "--max-steps", "1")) == 0
    with pytest.raises(SystemExit, match="already holds a run"):
        finetune.main(base_args(data, run, "--max-steps", "1"))


def test_the_device_is_checked_before_anything_is_written(data, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        finetune.parse_args(base_args(data, run, "--device", "gpu"))
    assert e.value.code == 2, "argparse refuses the value"
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match=r"--device cuda: this torch .* (sees no GPU|without CUDA)"):
            finetune.main(base_args(data, run, "--device", "cuda", "--max-steps", "1"))
        assert not run.exists(), "nothing written"
    assert finetune.main(base_args(data, run, "--device", "auto", "--max-steps", "1")) == 0
    assert len(losses(run)) == 1


def test_export_clip_takes_the_same_devices():
    import export_clip

    assert str(export_clip.torch_device("cpu", "export_clip")) == "cpu"
    assert str(export_clip.torch_device("auto", "export_clip")) == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(SystemExit, match="expected one of auto, cpu, cuda"):
        export_clip.torch_device("tpu", "export_clip")
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="export_clip: --device cuda: .*use --device cpu or auto"):
            export_clip.torch_device("cuda", "export_clip")
