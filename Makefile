# vlloc: the two set-up commands of the README are `make demo` and `make test`.
# Everything a fresh clone needs is installed by these targets; nothing by hand.
CARGO ?= cargo
VLLOC := target/release/vlloc
DEMO := demo-out

.PHONY: demo test test-rust lint build ort ort-gpu venv venv-ray browser fixtures bench-model bench-model-int8 bench bench-paired demo-model demo-calibration demo-conversation demo-asking demo-int8 bench-criterion fuzz
PYTHON ?= python3
VENV := .venv
ORT_LIB := .deps/onnxruntime/lib/libonnxruntime.so.1.31.1
BENCH_MODEL := target/models/vit-b-32-random

build:
	$(CARGO) build --release --locked

# The main job on the embedded default: synthesise two buildings, index them, locate a few
# descriptions (a table and an SVG map), and evaluate every synthetic description. With no
# --model, vlloc uses the bundled demo model models/demo (trained on the synthetic world only)
# in the view mode it was trained on.
demo: build ort
	rm -rf $(DEMO)
	$(VLLOC) synth --out $(DEMO)/data --scans 2 --seed 7 --dialogues-per-view 1 --negations-per-view 1
	$(VLLOC) info --data $(DEMO)/data
	$(VLLOC) index --data $(DEMO)/data --all --index $(DEMO)/index
	$(VLLOC) info --index $(DEMO)/index
	@scan=$$(head -n1 $(DEMO)/data/connectivity/scans.txt); \
	query=$$(grep -m1 "\"$$scan\"" $(DEMO)/data/queries.jsonl); \
	text=$$(echo "$$query" | sed 's/.*"text": *"\([^"]*\)".*/\1/'); \
	view=$$(echo "$$query" | sed 's/.*"view": *"\([^"]*\)".*/\1/'); \
	echo "== locate in $$scan: \"$$text\""; \
	$(VLLOC) locate --index $(DEMO)/index --scan $$scan --target $$view --map $(DEMO)/map.svg "$$text"; \
	$(VLLOC) locate --index $(DEMO)/index --scan $$scan --rerank expected-distance --top 3 "$$text"; \
	view=$$($(PYTHON) -c 'import json, sys; q = next(q for q in map(json.loads, open(sys.argv[1])) if q.get("kind") == "dialogue" and q["scan"] == sys.argv[2]); open(sys.argv[3], "w").write("\n".join(q["turns"]) + "\n"); print(q["view"])' $(DEMO)/data/queries.jsonl $$scan $(DEMO)/turns.txt); \
	echo "== a conversation in $$scan, one turn a line:"; cat $(DEMO)/turns.txt; \
	$(VLLOC) locate --index $(DEMO)/index --scan $$scan --target $$view --top 3 --turns $(DEMO)/turns.txt; \
	query=$$(grep -m1 "\"$$scan\".*\"negation\"" $(DEMO)/data/queries.jsonl); \
	text=$$(echo "$$query" | sed 's/.*"text": *"\([^"]*\)".*/\1/'); \
	view=$$(echo "$$query" | sed 's/.*"view": *"\([^"]*\)".*/\1/'); \
	echo "== a description with a negation: \"$$text\""; \
	$(VLLOC) locate --index $(DEMO)/index --scan $$scan --target $$view --top 3 --suggest 2 "$$text"; \
	asked=$$($(VLLOC) locate --index $(DEMO)/index --scan $$scan --suggest 1 --json "$$text" | $(PYTHON) -c 'import json, sys; s = json.load(sys.stdin)["suggestions"]; print(s[0]["category"] if s else "")'); \
	if [ -n "$$asked" ]; then \
		reply=$$($(PYTHON) -c 'import json, sys; f = next(f for f in map(json.loads, open(sys.argv[1])) if f["view"] == sys.argv[2]); shown = {n.replace("_", " ") for n in f["visible"] + f["objects"]} | {f["room_type"]}; print("yes" if sys.argv[3] in shown else "no")' $(DEMO)/data/facts.jsonl $$view "$$asked"); \
		echo "== vlloc asked about $$asked first; the person answers \"$$reply\" (what facts.jsonl says their view shows):"; \
		$(VLLOC) locate --index $(DEMO)/index --scan $$scan --target $$view --top 3 --asked "$$asked" "$$text" "$$reply"; \
	fi; \
	echo "== map written to $(DEMO)/map.svg"
	$(VLLOC) eval --index $(DEMO)/index --queries $(DEMO)/data/queries.jsonl --per-query $(DEMO)/per-query.jsonl

# The whole test suite, as CI runs it: Rust (lint, unit, integration, benches built) and the
# Python tools' tests (rxr_pairs, finetune: needs the venv with torch, installed here; ray_index
# on a local Ray instance of 2 CPUs with the vlloc that test-rust built: venv-ray).
test: browser test-rust venv venv-ray
	$(VENV)/bin/python -m pytest -q tools/tests

# The Rust part alone: no Python venv (ONNX Runtime is still installed, from its wheel).
# It includes the fuzz targets (fuzz/, and serve's in the binary), each run for
# VLLOC_FUZZ_SECONDS (default 10) after replaying its corpus: docs/fuzzing.md.
test-rust: lint ort browser
	$(CARGO) test --locked --workspace --all-targets

# The fuzz targets for longer: FUZZ_SECONDS per Rust target (two at a time on two cores),
# each printing its runs, rate and outcomes, and FUZZ_EXAMPLES Hypothesis examples per RxR
# property test. Crashing inputs are saved under target/fuzz-crashes/<target>/.
FUZZ_SECONDS ?= 300
FUZZ_EXAMPLES ?= 5000
fuzz: venv
	VLLOC_FUZZ_SECONDS=$(FUZZ_SECONDS) $(CARGO) test --locked --workspace --test fuzz -- --nocapture
	VLLOC_FUZZ_SECONDS=$(FUZZ_SECONDS) $(CARGO) test --locked --workspace --bin vlloc fuzz_ -- --nocapture
	VLLOC_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(VENV)/bin/python -m pytest -q tools/tests/test_rxr_pairs_fuzz.py

# The browser of the page's end-to-end test (tests/it/browser.rs): Debian's chromium and
# chromium-driver, installed with apt-get when /usr/bin/chromedriver is missing (as root;
# otherwise a message says what to run). VLLOC_SKIP_BROWSER=1 makes the test skip instead.
browser:
	@if [ -x /usr/bin/chromedriver ] && [ -x /usr/bin/chromium ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "== installing chromium and chromium-driver (the page's browser test)"; \
		DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium chromium-driver \
		|| { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium chromium-driver; }; \
	else \
		echo "make browser: /usr/bin/chromedriver is missing; install Debian's chromium and chromium-driver:"; \
		echo "    sudo apt-get install chromium chromium-driver"; \
		echo "(or set VLLOC_SKIP_BROWSER=1 to skip the page's browser test)"; \
		[ "$$VLLOC_SKIP_BROWSER" = 1 ]; \
	fi

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --locked --workspace --all-targets -- -D warnings

# ONNX Runtime 1.31.1 (the version ort 2.0.0-rc.15 loads) from the PyPI onnxruntime wheel,
# into .deps/onnxruntime/lib/ where vlloc looks for it (see src/model/runtime.rs).
ort: $(ORT_LIB)
$(ORT_LIB): tools/install_ort.py
	$(PYTHON) tools/install_ort.py

# The GPU build for `--device cuda`: the onnxruntime-gpu 1.31.1 wheel's libraries (ONNX
# Runtime and its CUDA provider; a 256 MB download) into .deps/onnxruntime-gpu/lib/. The CUDA
# and cuDNN libraries it loads come from the machine (a CUDA install, or the nvidia-* wheels
# on LD_LIBRARY_PATH). Not needed to build or test; not part of `make test`.
ORT_GPU_LIB := .deps/onnxruntime-gpu/lib/libonnxruntime.so.1.31.1
ort-gpu: $(ORT_GPU_LIB)
$(ORT_GPU_LIB): tools/install_ort.py
	$(PYTHON) tools/install_ort.py --gpu

# Python tools (export, fixtures, Python baseline); not needed to build or test. The slow
# (ftfy) CLIPTokenizer that the golden token ids come from only exists in transformers 4.x:
# it goes to $(VENV)/reference-tx4, used in a subprocess by make_tiny_clip.py.
venv: $(VENV)/.installed
$(VENV)/.installed: tools/requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -r tools/requirements.txt
	$(VENV)/bin/pip install --no-deps open_clip_torch==3.3.0
	$(VENV)/bin/pip install --no-deps --target $(VENV)/reference-tx4 transformers==4.57.6 tokenizers==0.22.2 huggingface_hub==0.36.2
	$(VENV)/bin/pip install --target $(VENV)/reference-tx4 requests
	touch $@

# Ray in the same venv, for tools/ray_index.py and its test (tools/requirements-ray.txt).
venv-ray: $(VENV)/.installed-ray
$(VENV)/.installed-ray: tools/requirements-ray.txt $(VENV)/.installed
	$(VENV)/bin/pip install -r tools/requirements-ray.txt
	touch $@

# Regenerate tests/fixtures/tiny-clip (model) and tests/fixtures/tiny-clip-golden (transformers' outputs).
fixtures: venv
	$(VENV)/bin/python tools/make_tiny_clip.py

# tests/fixtures/tiny-clip-int8: tiny-clip quantised to int8 (tools/quantize_model.py), tokenizer.json
# a link to tiny-clip's. Rerun after `make fixtures`: tests/it/quantized.rs compares it with the golden outputs.
.PHONY: fixture-int8
fixture-int8: venv
	rm -rf tests/fixtures/tiny-clip-int8
	$(VENV)/bin/python tools/quantize_model.py tests/fixtures/tiny-clip tests/fixtures/tiny-clip-int8
	ln -sf ../tiny-clip/tokenizer.json tests/fixtures/tiny-clip-int8/tokenizer.json

# models/demo, the bundled demo model: a small CLIP (tools/demo_clip_config.json) trained from
# random weights on synthetic buildings (`vlloc synth`, seed 1) with the descriptions synth
# writes, validated on other synthetic buildings (seed 1000). About 22 minutes on 2 cores.
# Held-out evaluation (seed 2000, never used in training or selection): models/demo/README.md.
DEMO_TRAIN := target/demo-model
DEMO_MODEL_OUT ?= models/demo
DEMO_TRAIN_SCANS ?= 160
DEMO_EPOCHS ?= 3
demo-model: build venv
	rm -rf $(DEMO_TRAIN)
	nice $(VLLOC) synth --out $(DEMO_TRAIN)/train --scans $(DEMO_TRAIN_SCANS) --seed 1 --queries-per-view 4
	nice $(VLLOC) synth --out $(DEMO_TRAIN)/val --scans 8 --seed 1000
	nice $(VENV)/bin/python tools/finetune.py --init-random tools/demo_clip_config.json \
		--pairs $(DEMO_TRAIN)/train/queries.jsonl --data $(DEMO_TRAIN)/train \
		--val-pairs $(DEMO_TRAIN)/val/queries.jsonl --val-data $(DEMO_TRAIN)/val --val-every 300 \
		--view-mode squash --epochs $(DEMO_EPOCHS) --batch-size 64 --lr 1e-3 --weight-decay 1e-3 \
		--schedule cosine --warmup-steps 100 --loss clip --augment roll,flip --train-vocab used \
		--checkpoint-every 300 --out $(DEMO_TRAIN)/run --export $(DEMO_MODEL_OUT) --export-name vlloc-demo
	$(MAKE) demo-calibration

# The demo model's conversation calibration (models/demo/calibration.json: the turn
# temperature and the visibility curves negation uses), fitted on its validation buildings
# (seed 1000, never the held-out ones) with their dialogues and facts.jsonl. About a minute.
DEMO_CALIB := target/demo-calibration
demo-calibration: build ort
	rm -rf $(DEMO_CALIB)/val $(DEMO_CALIB)/val-index
	$(VLLOC) synth --out $(DEMO_CALIB)/val --scans 8 --seed 1000 --dialogues-per-view 1 --negations-per-view 1
	$(VLLOC) index --data $(DEMO_CALIB)/val --all --model $(DEMO_MODEL_OUT) --index $(DEMO_CALIB)/val-index -q
	$(VLLOC) calibrate --index $(DEMO_CALIB)/val-index --facts $(DEMO_CALIB)/val/facts.jsonl \
		--queries $(DEMO_CALIB)/val/queries.jsonl --model $(DEMO_MODEL_OUT)

# The conversation figures of models/demo/README.md: 3-turn dialogues against their first
# turn, negation read against dropped and embedded as written, room accuracy per kind, on the
# held-out buildings (seed 2000). About a minute.
demo-conversation: build ort
	rm -rf $(DEMO_CALIB)/held $(DEMO_CALIB)/held-index
	$(VLLOC) synth --out $(DEMO_CALIB)/held --scans 12 --seed 2000 --dialogues-per-view 1 --negations-per-view 1
	$(VLLOC) index --data $(DEMO_CALIB)/held --all --model $(DEMO_MODEL_OUT) --index $(DEMO_CALIB)/held-index -q
	$(PYTHON) tools/conversation_eval.py --vlloc $(VLLOC) --index $(DEMO_CALIB)/held-index \
		--queries $(DEMO_CALIB)/held/queries.jsonl

# The asking figures of models/demo/README.md: ask:3 (vlloc's questions, answered by a
# simulated person from facts.jsonl) against random questions and none, with bootstrap
# intervals, on held-out buildings of their own (seed 3000: never looked at while the
# questions and the curves were designed). About a minute.
demo-asking: build ort
	rm -rf $(DEMO_CALIB)/ask $(DEMO_CALIB)/ask-index
	$(VLLOC) synth --out $(DEMO_CALIB)/ask --scans 12 --seed 3000 --dialogues-per-view 1 --negations-per-view 1
	$(VLLOC) index --data $(DEMO_CALIB)/ask --all --model $(DEMO_MODEL_OUT) --index $(DEMO_CALIB)/ask-index -q
	$(PYTHON) tools/asking_eval.py --vlloc $(VLLOC) --index $(DEMO_CALIB)/ask-index \
		--queries $(DEMO_CALIB)/ask/queries.jsonl --k 3

# The int8 table of docs/models.md: the demo model quantised (INT8_FLAGS: quantize_model.py's
# options), its calibration refitted on the validation buildings (seed 1000), then hits@1 of
# fp32 and int8 query by query on two held-out sets (seeds 2000 and 3000) with paired bootstrap
# intervals. About 5 minutes.
DEMO_INT8 := target/demo-int8
INT8_FLAGS ?=
demo-int8: build ort venv
	rm -rf $(DEMO_INT8) && mkdir -p $(DEMO_INT8)
	$(VENV)/bin/python tools/quantize_model.py $(DEMO_MODEL_OUT) $(DEMO_INT8)/model $(INT8_FLAGS)
	$(VLLOC) synth --out $(DEMO_INT8)/val --scans 8 --seed 1000 --dialogues-per-view 1 --negations-per-view 1
	$(VLLOC) index --data $(DEMO_INT8)/val --all --model $(DEMO_INT8)/model --index $(DEMO_INT8)/val-int8 -q
	$(VLLOC) calibrate --index $(DEMO_INT8)/val-int8 --facts $(DEMO_INT8)/val/facts.jsonl \
		--queries $(DEMO_INT8)/val/queries.jsonl --model $(DEMO_INT8)/model
	for seed in 2000 3000; do \
	  $(VLLOC) synth --out $(DEMO_INT8)/held-$$seed --scans 12 --seed $$seed --dialogues-per-view 1 --negations-per-view 1 && \
	  $(VLLOC) index --data $(DEMO_INT8)/held-$$seed --all --model $(DEMO_MODEL_OUT) --index $(DEMO_INT8)/held-$$seed-fp32 -q && \
	  $(VLLOC) index --data $(DEMO_INT8)/held-$$seed --all --model $(DEMO_INT8)/model --index $(DEMO_INT8)/held-$$seed-int8 -q || exit 1; \
	done
	$(PYTHON) tools/int8_eval.py --vlloc $(VLLOC) $$(for seed in 2000 3000; do \
	  echo "seed-$$seed=$(DEMO_INT8)/held-$$seed/queries.jsonl:$(DEMO_INT8)/held-$$seed-fp32:$(DEMO_INT8)/held-$$seed-int8"; done)

# A random-weight model of exactly the ViT-B/32 shape, for speed measurements.
bench-model: $(BENCH_MODEL)/config.json
$(BENCH_MODEL)/config.json: | venv
	$(VENV)/bin/python tools/export_clip.py --random-init vit-b-32 $(BENCH_MODEL)

# Its int8 copy (tools/quantize_model.py's defaults), which bench-paired times beside it.
BENCH_MODEL_INT8 := $(BENCH_MODEL)-int8
bench-model-int8: $(BENCH_MODEL_INT8)/config.json
$(BENCH_MODEL_INT8)/config.json: $(BENCH_MODEL)/config.json | venv
	rm -rf $(BENCH_MODEL_INT8)
	$(VENV)/bin/python tools/quantize_model.py $(BENCH_MODEL) $(BENCH_MODEL_INT8)

# vlloc bench beside its Python baselines (onnxruntime + numpy, transformers-torch, FAISS), same
# model, inputs and thread count (2), in BENCH_ROUNDS alternating rounds (vlloc, python, vlloc,
# ...), then one table of the per-cell medians with ratios: target/bench/compare.txt.
# BENCH_FLAGS=--quick BENCH_ROUNDS=1 for a short look.
BENCH_OUT := target/bench
# The buildings of the search and locate stores: the real Matterport3D graphs when ../shared has
# them (the figures in docs/benchmarks.md), else vlloc bench's generated ones.
BENCH_DATA ?= $(wildcard ../shared/data/mp3d)
BENCH_DATA_FLAG := $(if $(BENCH_DATA),--data $(BENCH_DATA))
BENCH_FLAGS ?=
BENCH_ROUNDS ?= 3
BENCH_SECTIONS ?= memory,search,text,vision,index,locate
bench: build ort bench-model
	rm -rf $(BENCH_OUT) && mkdir -p $(BENCH_OUT)
	for i in $$(seq 1 $(BENCH_ROUNDS)); do \
	  $(VLLOC) bench --model $(BENCH_MODEL) --sections $(BENCH_SECTIONS) $(BENCH_DATA_FLAG) $(BENCH_FLAGS) --json > $(BENCH_OUT)/vlloc-$$i.json && \
	  $(VENV)/bin/python tools/bench_python.py $(BENCH_MODEL) --sections $$(echo $(BENCH_SECTIONS) | sed 's/memory,*//') $(BENCH_DATA_FLAG) $(BENCH_FLAGS) --json > $(BENCH_OUT)/python-$$i.json || exit 1; \
	done
	$(PYTHON) tools/bench_compare.py $$(for i in $$(seq 1 $(BENCH_ROUNDS)); do echo $(BENCH_OUT)/vlloc-$$i.json $(BENCH_OUT)/python-$$i.json; done) > $(BENCH_OUT)/compare.txt
	cat $(BENCH_OUT)/compare.txt

# vlloc and each Python baseline kept loaded and asked in turn for the same short probe, in
# BENCH_PAIRED_ROUNDS rounds (orders balanced for who comes after whom): per probe and baseline, the median ratio with a sign-test
# interval and a verdict, robust to this machine's drift (tools/bench_paired.py):
# target/bench-paired/paired.txt and paired.json. BENCH_FLAGS=--quick for the smaller stores.
# The command-line probes (one-shot, --warm and --server locate, process start to answer, against
# the one-shot onnxruntime script, with issue 17's goals) alone:
# BENCH_FLAGS="--backends ort --probes locate/warm-scan,locate/cold,locate/warm-cli,locate/server".
BENCH_PAIRED_ROUNDS ?= 12
BENCH_PAIRED_OUT := target/bench-paired
bench-paired: build ort bench-model bench-model-int8
	mkdir -p $(BENCH_PAIRED_OUT)
	$(PYTHON) tools/bench_paired.py $(BENCH_MODEL) --rounds $(BENCH_PAIRED_ROUNDS) $(BENCH_DATA_FLAG) $(BENCH_FLAGS) \
		--int8 $(BENCH_MODEL_INT8) --python $(VENV)/bin/python --json $(BENCH_PAIRED_OUT)/paired.json | tee $(BENCH_PAIRED_OUT)/paired.txt

# The criterion micro-benchmarks (benches/), on the same model.
bench-criterion: ort bench-model
	VLLOC_BENCH_MODEL=$(BENCH_MODEL) $(CARGO) bench --locked -p vlloc-benches
