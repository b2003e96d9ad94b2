# Bathywarp: the README's two commands are `make demo` and `make test`.
# Both create .venv/ (Blender-side pins: bpy 5.0.1, numpy 1.26) when it is missing.
# `make test` also runs the core tests under numpy 2 in .venv-np2/.

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV := .venv
VENV2 := .venv-np2
VENV3 := .venv-bpy42
BIN := $(VENV)/bin
BIN2 := $(VENV2)/bin
BIN3 := $(VENV3)/bin
DEMO_OUT ?= demo_out

.PHONY: setup setup-np2 setup-bpy42 demo test test-core test-addon test-np2 test-bpy42 bench build clean

setup: $(VENV)/.installed
$(VENV)/.installed: requirements.txt pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.txt
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $@

setup-np2: $(VENV2)/.installed
$(VENV2)/.installed: requirements-np2.txt pyproject.toml
	test -x $(BIN2)/python || $(PYTHON) -m venv $(VENV2)
	$(BIN2)/python -m pip install -q --upgrade pip
	$(BIN2)/python -m pip install -q -r requirements-np2.txt
	$(BIN2)/python -m pip install -q --no-deps -e .
	touch $@

# The demo block: 15 photos of 800x600 rendered through water by Cycles (about 1-2 min on 2 cores).
DEMO_BLOCK ?= --format 800x600 --strips 3 --photos-per-strip 5 --samples 12 --seed 7
DEMO_FLAGS = --images $(DEMO_OUT)/block/photos --cameras $(DEMO_OUT)/block/colmap --water-level 0 --ior 1.34

setup-bpy42: $(VENV3)/.installed
$(VENV3)/.installed: requirements-bpy42.txt pyproject.toml
	test -x $(BIN3)/python || $(PYTHON) -m venv $(VENV3)
	$(BIN3)/python -m pip install -q --upgrade pip
	$(BIN3)/python -m pip install -q -r requirements-bpy42.txt
	$(BIN3)/python -m pip install -q --no-deps -e .
	touch $@

demo: setup
	$(BIN)/python -m bathywarp theory --focal-mm 4.3 --pixel-um 1.55 --format 4000x3000 --height 100 \
	    --overlap 80 --apparent-depth 15 --ior 1.34 --png $(DEMO_OUT)/theory.png
	$(BIN)/python -m bathywarp simulate $(DEMO_OUT)/block $(DEMO_BLOCK)
	$(BIN)/python -m bathywarp correct $(DEMO_FLAGS) --reference $(DEMO_OUT)/block/truth_dsm.tif \
	    --mode snell --iterations 3 --tolerance 0 --out $(DEMO_OUT)/compare/snell
	$(BIN)/python -m bathywarp compare $(DEMO_FLAGS) --checkpoints $(DEMO_OUT)/block/checkpoints.csv \
	    --reference $(DEMO_OUT)/block/truth_dsm.tif --iterations 3 --out $(DEMO_OUT)/compare
	$(BIN)/python -m bathywarp evaluate --run $(DEMO_OUT)/compare/snell --checkpoints $(DEMO_OUT)/block/checkpoints.csv \
	    --reference $(DEMO_OUT)/block/truth_dsm.tif --water-level 0 --report $(DEMO_OUT)/report.html
	$(BIN)/python examples/make_demo_blend.py $(DEMO_OUT) $(DEMO_OUT)/compare/snell
	@echo "demo: planner map $(DEMO_OUT)/theory.png, block $(DEMO_OUT)/block, runs in $(DEMO_OUT)/compare,"
	@echo "      $(DEMO_OUT)/report.html, $(DEMO_OUT)/compare/compare.html, $(DEMO_OUT)/demo.blend with"
	@echo "      $(DEMO_OUT)/overview.png and $(DEMO_OUT)/cross_section.png"

test: test-core test-addon test-np2 test-bpy42

test-core: setup
	$(BIN)/python -m pytest -m "not bpy" tests

test-addon: setup
	$(BIN)/python -m pytest -m bpy tests

test-np2: setup-np2
	$(BIN2)/python -m pytest -m "not bpy" tests

test-bpy42: setup-bpy42
	$(BIN3)/python -m pytest -m bpy tests/test_addon.py tests/test_addon_operators.py

bench: setup
	$(BIN)/python bench/raycast.py
	$(BIN)/python bench/warp_speed.py
	$(BIN)/python bench/accuracy.py

build: setup
	$(BIN)/python build.py

clean:
	rm -rf $(VENV) $(VENV2) $(VENV3) build dist wheels $(DEMO_OUT) bench_out .pytest_cache
