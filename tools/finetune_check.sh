#!/usr/bin/env bash
# Pretrain vs finetune, in the spirit of the paper's Table 2, on this machine.
#
# "Pretrained" model: models/demo (trained on natively planned synthetic buildings).
# New domain: synthetic rooms around 29 *real* Matterport3D navigation graphs (every scan of
# ../shared/data/mp3d with 40-90 included views; `vlloc synth --graph-from`): real layouts,
# more and smaller rooms, other furnishings. 23 of them are for finetuning, 6 are held out
# (every fifth by size). The script prints the held-out table before and after finetuning.
#
#   tools/finetune_check.sh                    # needs `make build venv ort` and models/demo
#   FT_ARGS="--loss bce-rows --lr 1e-4" tools/finetune_check.sh    # another recipe
#
# Everything goes to $OUT (default target/ft-check). Variables: VLLOC, PY, GRAPHS, OUT,
# START (model to finetune, default models/demo), VIEW_MODE (default: START/view_mode),
# FT_ARGS (finetune.py settings, default below).
set -euo pipefail
cd "$(dirname "$0")/.."

VLLOC=${VLLOC:-target/release/vlloc}
PY=${PY:-.venv/bin/python}
GRAPHS=${GRAPHS:-../shared/data/mp3d/connectivity}
OUT=${OUT:-target/ft-check}
START=${START:-models/demo}
VIEW_MODE=${VIEW_MODE:-$(cat "$START/view_mode" 2>/dev/null || echo pano)}
FT_ARGS=${FT_ARGS:---loss clip --lr 3e-4 --schedule cosine --batch-size 64 --epochs 3 --augment roll,flip --train-vocab used}

TEST_SCANS="x8F5xyUWy9e JF19kD82Mey RPmz2sHmrrY aayBHfsNo7d sT4fr6TAbpF q9vSo1VnCiC"
TRAIN_SCANS="17DRP5sb8fy YVUC4YcDtcY jh4fc5c5qoQ D7G3Y4RVNrH s8pcmisQ38h zsNo4HB9uLZ i5noydFURQK
Z6MFQCViBuw 759xd9YjKW5 VVfe2KiqLaN r47D5H71a5s EDJbREhghzL ZMojNkEp431 EU6Fwq7SyZv WYY7iVyf5p8
JmbYfDe2QKZ ARNzJeq3xxb JeFG25nYj2p X7HyMhZNoso YFuZgdQ5vWj e9zR4mvMWw7 5q7pvUzZiYa cV4RVeZvu5T"

graphs() { for s in $1; do printf -- '--graph-from %s/%s_connectivity.json ' "$GRAPHS" "$s"; done; }

rm -rf "$OUT"
mkdir -p "$OUT"
# shellcheck disable=SC2046
nice "$VLLOC" synth --out "$OUT/train" $(graphs "$TRAIN_SCANS") --seed 2 --queries-per-view 4
# shellcheck disable=SC2046
nice "$VLLOC" synth --out "$OUT/test" $(graphs "$TEST_SCANS") --seed 3

evaluate() {  # model name
    nice "$VLLOC" index --data "$OUT/test" --all --model "$1" --index "$OUT/index-$2" --view-mode "$VIEW_MODE" -q
    nice "$VLLOC" eval --index "$OUT/index-$2" --queries "$OUT/test/queries.jsonl" --markdown -q > "$OUT/eval-$2.md"
}

evaluate "$START" before
# shellcheck disable=SC2086
nice "$PY" tools/finetune.py --init "$START" --pairs "$OUT/train/queries.jsonl" --data "$OUT/train" \
    --view-mode "$VIEW_MODE" $FT_ARGS --out "$OUT/run" --export "$OUT/model" --export-name finetuned-graph-from
evaluate "$OUT/model" after

echo "== held-out real-layout buildings, $START (before finetuning)"
awk '/^### scan/{exit} {print}' "$OUT/eval-before.md"
echo "== after finetuning on 23 other real-layout buildings ($FT_ARGS)"
awk '/^### scan/{exit} {print}' "$OUT/eval-after.md"
