# The habitual commands. `make test` and `make serve` work on a fresh clone: each sets up .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= results

.PHONY: setup test lint serve train train-paper eval bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -e '.[train,test]'
	touch $@

test: setup
	$(BIN)/python -m pytest

lint: setup
	$(BIN)/ruff check service training tests scripts
	$(BIN)/mypy

serve: setup
	$(BIN)/endo-ik serve

bench: setup
	$(BIN)/endo-ik bench all --out $(OUT)/bench

train: setup
	$(BIN)/endo-ik train --config shipped --out runs --export service/data/policy.onnx

train-paper: setup
	$(BIN)/endo-ik train --config paper --out runs --export runs/paper/policy.onnx

eval: setup
	$(BIN)/endo-ik eval --solvers policy,dls --targets 10000 --seed 1 --out $(OUT)/eval

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
