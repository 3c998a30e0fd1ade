# The habitual commands. `make serve` and `make test` work on a fresh clone: each sets up .venv first, for its own
# use (scripts/setup_venv.py): the service's dependencies only (no torch), or those of the tests (torch, pytest,
# Ajv). One venv, a stamp per use; two setups started at once wait for each other (a lock), they do not race.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= results

.PHONY: setup setup-service setup-test test test-slow lint serve train train-paper eval bench image-check clean

setup: setup-test
setup-service: $(VENV)/.installed-service
setup-test: $(VENV)/.installed-test

$(VENV)/.installed-service: pyproject.toml requirements/service.txt
	$(PYTHON) scripts/setup_venv.py $(VENV) service

$(VENV)/.installed-test: pyproject.toml requirements/test.txt scripts/ajv/package-lock.json
	$(PYTHON) scripts/setup_venv.py $(VENV) test

# The service in the foreground (blocks; Ctrl-C stops it): a peer on tcp/127.0.0.1:7447, the shipped model.
serve: setup-service
	$(BIN)/endo-ik serve

# The suite in a few minutes; the slow tests (minutes of compiling from nothing, training, a clean install) apart:
# CI runs both (.ci/run).
test: setup-test
	$(BIN)/python -m pytest -m "not slow"

test-slow: setup-test
	$(BIN)/python -m pytest -m slow

lint: setup-test
	$(BIN)/ruff check service training tests scripts experiments
	$(BIN)/mypy

bench: setup-test
	$(BIN)/endo-ik bench all --out $(OUT)/bench

train: setup-test
	$(BIN)/endo-ik train --config shipped --out runs --export service/data/policy.onnx

train-paper: setup-test
	$(BIN)/endo-ik train --config experiments/configs/paper.json --out runs --export runs/paper/policy.onnx

# Build the image with podman on an mmdebstrap base and check it from outside (root; apt-gets the tools if missing).
image-check: setup-service
	$(BIN)/python scripts/image_check.py --install

eval: setup-test
	$(BIN)/endo-ik eval --solvers policy,gn,dls --targets 10000 --seed 1 --out $(OUT)/eval

clean:
	rm -rf $(VENV) $(VENV).lock .pytest_cache .mypy_cache .ruff_cache scripts/ajv/node_modules
