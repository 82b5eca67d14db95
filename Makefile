# Everything a fresh clone needs: the first target that needs Python creates .venv and installs the
# package with its pinned dependencies into it.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
HJ     := $(VENV)/bin/hapticjax
SEQ    ?= lstm
OBJECTS ?= composite
GRID   ?= 61
OUT    ?= runs/$(SEQ)

.PHONY: install test train table render bench-table clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed

test: $(VENV)/.installed
	$(PY) -m pytest -q tests

train: $(VENV)/.installed
	$(HJ) train --seq $(SEQ) --objects $(OBJECTS) --grid $(GRID) --out $(OUT) $(ARGS)

table: $(VENV)/.installed
	$(HJ) build-table --objects $(OBJECTS) --grid $(GRID)

render: $(VENV)/.installed
	$(HJ) render --objects $(OBJECTS) --out docs/img

bench-table: $(VENV)/.installed
	$(HJ) bench-table --objects $(OBJECTS) --grid $(GRID)

clean:
	rm -rf $(VENV) .pytest_cache
