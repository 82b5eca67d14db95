# Everything a fresh clone needs: the first target that needs Python creates .venv and installs the
# package with its pinned dependencies into it.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
HJ     := $(VENV)/bin/hapticjax
SEQ    ?= lstm
OBJECTS ?= composite
# The table grid; empty: each command's default (61, the paper's; 31 x 31 x 9 for a mesh set such as ycb).
GRID   ?=
GRIDOPT = $(if $(strip $(GRID)),--grid $(GRID))
OUT    ?= runs/$(SEQ)
# Optional extras installed with the package (comma list): `make install EXTRAS=cuda12` for an NVIDIA GPU.
# Remembered in $(VENV)/.extras, so later targets keep them; a different EXTRAS reinstalls.
ifeq ($(origin EXTRAS),undefined)
EXTRAS := $(shell cat $(VENV)/.extras 2>/dev/null)
endif
comma  := ,
PKG    := .[dev$(if $(strip $(EXTRAS)),$(comma)$(strip $(EXTRAS)))]
# Experiments (docs/experiments.md): the paper's budget by default; shrink with e.g.
#   make table3 GRID=7 EPOCHS=2 EPISODES=50 PRETRAIN=40 SEEDS=2 SEQS=lstm
EPOCHS   ?= 200
EPISODES ?= 1000
PRETRAIN ?= 10000
SEEDS    ?= 5
SEQS     ?= lstm transformer
B_VALUES ?= 0.05 0.1 0.25 0.5 0.75 0.95
PLATFORM ?= cpu
RUNS     ?= runs
RESULTS  ?= experiments/results
BUDGET   = $(GRIDOPT) --epochs $(EPOCHS) --episodes $(EPISODES) --pretrain-sequences $(PRETRAIN) --seeds $(SEEDS)

.PHONY: FORCE install test train table render bench bench-table table3 figures sweep ham ycb experiments clean

# The install goes through uv (installed into the venv by pip first): it resolves and installs the same
# pinned versions as pip, ~10 s against pip's ~45 s on the 2-core machine with a warm pip cache
# (docs/performance.md, "A fresh make train"). UV=0, or a failed uv install, uses pip alone.
UV ?= 1
$(VENV)/.installed: pyproject.toml $(VENV)/.extras
	$(PYTHON) -m venv $(VENV)
	$(if $(filter 1,$(UV)),$(PY) -m pip install -q uv && $(VENV)/bin/uv pip install -q --python $(PY) -e '$(PKG)' || )$(PY) -m pip install -q -e '$(PKG)'
	touch $@

# Rewritten (so newer than the stamp) only when EXTRAS changes.
$(VENV)/.extras: FORCE
	@mkdir -p $(VENV)
	@[ -f $@ ] && [ "$$(cat $@)" = "$(strip $(EXTRAS))" ] || echo "$(strip $(EXTRAS))" > $@

install: $(VENV)/.installed

# One pytest worker per core (pytest-xdist); tests/conftest.py's scheduler keeps a module's tests on one
# worker (they share fixtures and compiled programs), heavy modules first. TEST_WORKERS=0: one process.
TEST_WORKERS ?= auto
test: $(VENV)/.installed
	$(PY) -m pytest -q --durations=15 -n $(TEST_WORKERS) --no-loadscope-reorder tests

train: $(VENV)/.installed
	$(HJ) train --seq $(SEQ) --objects $(OBJECTS) $(GRIDOPT) --out $(OUT) $(ARGS)

table: $(VENV)/.installed
	$(HJ) build-table --objects $(OBJECTS) $(GRIDOPT)

render: $(VENV)/.installed
	$(HJ) render --objects $(OBJECTS) --out docs/img

bench: $(VENV)/.installed
	$(HJ) bench --objects $(OBJECTS) $(GRIDOPT) $(ARGS)

bench-table: $(VENV)/.installed
	$(HJ) bench-table --objects $(OBJECTS) $(GRIDOPT)

table3: $(VENV)/.installed
	$(PY) experiments/table3.py $(BUDGET) --seq $(SEQS) --out-dir $(RUNS)/table3 --results-dir $(RESULTS) $(ARGS)

figures: $(VENV)/.installed
	$(PY) experiments/figures.py --runs-dir $(RUNS)/table3 --results-dir $(RESULTS) $(ARGS)

sweep: $(VENV)/.installed
	$(PY) experiments/sweep_b.py $(BUDGET) --b $(B_VALUES) --platform $(PLATFORM) --out-dir $(RUNS)/sweep_b --pretrain-cache $(RUNS)/table3/.pretrained --results-dir $(RESULTS) $(ARGS)

ham: $(VENV)/.installed
	$(PY) experiments/ham.py $(BUDGET) --seq $(SEQS) --out-dir $(RUNS)/ham --results-dir $(RESULTS) $(ARGS)

# The YCB set (docs/ycb.md): learned policies against the table's baselines -> $(RESULTS)/ycb.{md,json},
# then the set's pictures and tactile atlas -> $(RESULTS)/ycb/. YCB_OBJECTS: any mesh set.
YCB_OBJECTS ?= ycb
ycb: $(VENV)/.installed
	$(PY) experiments/ycb.py --objects $(YCB_OBJECTS) $(BUDGET) --seq $(SEQS) --out-dir $(RUNS)/ycb --results-dir $(RESULTS) $(ARGS)
	$(HJ) render --objects $(YCB_OBJECTS) --out $(RESULTS)/ycb --quiet

experiments: table3 figures sweep ham

clean:
	rm -rf $(VENV) .pytest_cache
