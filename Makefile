# DisasterVC developer targets. `make install` sets up .venv; every other target uses it.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0
MAIN_STEPS ?= 100000
STAMP := $(VENV)/.installed

.PHONY: install test test-fast bench run lint typecheck clean

# torch first and pinned: a loose torch requirement resolved on its own pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml setup.py
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==$(TORCH_VERSION)
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: install
	$(BIN)/python -m pytest -q

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow"

bench: install
	$(BIN)/python bench/run_all.py

run: install
	$(BIN)/dvc-cluster up --actors 2 --scene city-earthquake --total-env-steps $(MAIN_STEPS) --run-dir runs/main

lint: install
	$(BIN)/ruff check .

typecheck: install
	$(BIN)/mypy common services disastervc

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
