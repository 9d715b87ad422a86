# vlloc: the two set-up commands of the README are `make demo` and `make test`.
# Everything a fresh clone needs is installed by these targets; nothing by hand.
CARGO ?= cargo
VLLOC := target/release/vlloc
DEMO := demo-out

.PHONY: demo test lint build

build:
	$(CARGO) build --release --locked

# The main job on the embedded default: synthesise a building and show what it holds.
demo: build
	rm -rf $(DEMO)
	$(VLLOC) synth --out $(DEMO)/data --scans 1 --seed 7
	$(VLLOC) info --data $(DEMO)/data

# The whole test suite, as CI runs it.
test: lint
	$(CARGO) test --locked --all-targets

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --locked --all-targets -- -D warnings
