# The README's two set-up commands. Each creates .venv on first use and reinstalls only
# when pyproject.toml or requirements.txt change.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint clean mutation

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python requirements.txt pyproject.toml
	$(BIN)/pip install -q -r requirements.txt -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/md demo --out demo-out

lint: $(VENV)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# one pytest worker per core (tests/conftest.py gives each one OpenMP thread), at most 4: a
# container's CPU quota does not show in the core count auto reads, and each worker holds torch
test: lint
	$(BIN)/python -m pytest -n auto --maxprocesses 4

# Mutation testing (tools/mutation.py, docs/testing.md): by hand, never part of test or CI;
# hours for everything, minutes a group (make mutation GROUPS="train runtime"; GROUPS=generative
# is the generative half; WORKERS=2 runs two mutants at once). mutmut goes into the venv on
# first use.
MUTMUT := mutmut==3.10.0
WORKERS ?= 1

$(BIN)/mutmut: $(VENV)/.installed
	$(BIN)/pip install -q '$(MUTMUT)'
	touch $@

mutation: $(BIN)/mutmut
	$(BIN)/python tools/mutation.py --max-children $(WORKERS) $(foreach g,$(GROUPS),--group $(g))

clean:
	rm -rf $(VENV) demo-out build/mutation
