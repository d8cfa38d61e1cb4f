# mocap7 — every target uses the virtualenv .venv/ made by `make install`.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
MOCAP7  := $(BIN)/mocap7
STAMP   := $(VENV)/.installed
SHARED  ?= ../shared

.PHONY: install demo test test-fast check node bench-accuracy bench-speed bench-setups-onto fit-swivel-prior test-blender clean

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) on PATH"; exit 1; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,dask]'
	touch $(STAMP)

install: $(STAMP)

node_modules/.installed: package.json
	npm install --no-audit --no-fund --loglevel=error
	touch node_modules/.installed

node: node_modules/.installed

# The main job on a shipped fixture with the embedded default character.
demo: install
	@mkdir -p out
	$(MOCAP7) info fixtures/walk_normal.m7
	$(MOCAP7) solve fixtures/walk_normal.m7 -o out/demo.bvh --report out/demo.report.json
	@echo "wrote out/demo.bvh (and out/demo.report.json)"

test: install node
	$(BIN)/python -m pytest -q -p no:cacheprovider

test-fast: install
	$(BIN)/python -m pytest -q -p no:cacheprovider -m "not slow"

# CI gate: solve every fixture with a NAME.expect.json and compare with its bounds (docs/cli.md#check).
check: install
	$(MOCAP7) check fixtures/

bench-accuracy: install
	$(BIN)/python bench/accuracy.py --shared $(SHARED)

bench-speed: install
	$(BIN)/python bench/speed.py

# The setups table's takes onto characters of other proportions (about 5 min; not in bench-accuracy).
bench-setups-onto: install
	$(BIN)/python bench/tables/setups_onto.py --shared $(SHARED)

# Refit the elbow's learned direction (mocap7/data/swivel_prior.json) on the shared clips (docs/solve.md).
fit-swivel-prior: install
	$(BIN)/python bench/fit_swivel_prior.py --shared $(SHARED)

test-blender: install
	bash bench/blender/run.sh

clean:
	rm -rf $(VENV) node_modules out bench/work
