# DisasterVC developer targets. `make install` sets up .venv; every other target uses it.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0

.PHONY: install test test-fast bench run lint typecheck clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# torch first and pinned: a loose torch requirement resolved on its own pulls a multi-GB CUDA build.
install: $(BIN)/python
	$(BIN)/pip install --quiet torch==$(TORCH_VERSION)
	$(BIN)/pip install --quiet -e '.[dev]'

test: install
	$(BIN)/python -m pytest -q

test-fast:
	$(BIN)/python -m pytest -q -m "not slow"

bench: install
	$(BIN)/python bench/run_all.py

run: install
	$(BIN)/dvc-rollout --scene city-earthquake --policy greedy --render-dir runs/rollout

lint:
	$(BIN)/ruff check .

typecheck:
	$(BIN)/mypy common services disastervc

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
