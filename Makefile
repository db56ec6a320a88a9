# DisasterVC developer targets. `make install` sets up .venv; every other target uses it.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0
MAIN_STEPS ?= 200000
STAMP := $(VENV)/.installed

RLLIB_VENV := bench/.venv-rllib
RLLIB_STAMP := $(RLLIB_VENV)/.installed
RAY_VERSION ?= 2.58.0

.PHONY: install test-deps test test-fast bench bench-quick bench-rllib-env run chaos lint typecheck clean

# torch first and pinned: a loose torch requirement resolved on its own pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml setup.py
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==$(TORCH_VERSION)
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# What the deploy and multi-host tests check with: promtool, kubernetes-validate, kubectl, hadolint (deploy/),
# and as root, sshd in two network namespaces (tests/netns/). Idempotent and quick once installed.
test-deps: install
	bash deploy/install-validators.sh $(VENV)
	if [ "$$(id -u)" = 0 ] && command -v ip > /dev/null; then bash tests/netns/setup_hosts.sh; fi

test: test-deps
	$(BIN)/python -m pytest -q

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow"

# RLlib is a point of comparison for the bench, never a dependency: it gets its own environment.
$(RLLIB_STAMP): pyproject.toml setup.py
	test -x $(RLLIB_VENV)/bin/python || $(PY) -m venv $(RLLIB_VENV)
	$(RLLIB_VENV)/bin/pip install --quiet --upgrade pip
	$(RLLIB_VENV)/bin/pip install --quiet torch==$(TORCH_VERSION)
	$(RLLIB_VENV)/bin/pip install --quiet 'ray[rllib]==$(RAY_VERSION)'
	$(RLLIB_VENV)/bin/pip install --quiet -e .
	touch $(RLLIB_STAMP)

bench-rllib-env: $(RLLIB_STAMP)

# About 1.5 hours (the race against RLlib is most of it); writes bench/results.json and bench/RESULTS.md.
# Run it on an otherwise idle machine.
bench: install bench-rllib-env
	$(BIN)/python bench/run_all.py

bench-quick: install bench-rllib-env
	$(BIN)/python bench/run_all.py --quick

# Each `make run` replaces the previous runs/main (--overwrite); copy that folder away to keep a run.
run: install
	$(BIN)/dvc-cluster up --actors 2 --scene city-earthquake --total-env-steps $(MAIN_STEPS) --run-dir runs/main --overwrite

# A bounded fault-injection run: kill -9 an actor, the learner and the replay in turn while training, SIGTERM
# the replay, then flood it with 100,000 batch requests from a second identity; then a second run whose
# coordinator is killed with SIGKILL, checking that none of its services is alive 10 s later.
chaos: install
	$(BIN)/dvc-cluster chaos --scene tiny --total-env-steps 80000 --run-dir runs/chaos --overwrite --eval-episodes 1 \
		--warmup-s 15 --interval-s 15 --kill actor0 --kill learner --kill replay --kill replay:TERM --kill flood
	$(BIN)/dvc-cluster chaos --scene tiny --total-env-steps 1000000 --run-dir runs/chaos-coordinator --overwrite \
		--eval-episodes 0 --warmup-s 15 --quiet --kill coordinator

lint: install
	$(BIN)/ruff check .

# tools/typecheck.py: mypy with pyproject.toml's options over every module under its installed name
# (common/ as disastervc.common, ...), so imports between our modules are checked, not taken as Any.
typecheck: install
	$(BIN)/python tools/typecheck.py tools

clean:
	rm -rf $(VENV) $(RLLIB_VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
