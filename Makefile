# The two commands a fresh machine needs (Python 3.11 on PATH):
#   make run    set up the runtime environment and serve the embedded archive (--dev)
#   make test   set up the full environment (trainer, peers, dev tools) and run every check
PY ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
# The CPU build of PyTorch; any other spec pulls a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0

.PHONY: run test lint typecheck pytest clean-venv default-archive certify-default-archive check-latest

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# deploy/constraints-runtime.txt pins the runtime closure: the venv, the tests and the image
# run the same versions, and a new release on PyPI cannot change what CI tests.
CONSTRAINTS := deploy/constraints-runtime.txt

$(VENV)/.runtime: pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/pip install --quiet -c $(CONSTRAINTS) -e .
	touch $@

$(VENV)/.full: pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/pip install --quiet -c $(CONSTRAINTS) -e '.[train,peers,dev]'
	touch $@ $(VENV)/.runtime

run: $(VENV)/.runtime
	$(BIN)/apo-morl serve --dev --stop-port 8002

test: $(VENV)/.full lint typecheck pytest

lint: $(VENV)/.full
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(VENV)/.full
	$(BIN)/mypy && $(BIN)/mypy tests

# Two workers (the 2-core edge box this is planned for; PYTEST_WORKERS=0 runs in one process).
# A test file stays on one worker: module fixtures (a running service) start once. Files go
# out in collection order, where tests/conftest.py puts the long ones first (xdist's own
# reorder, by the number of tests in a file, would hand a long file with one test out last).
PYTEST_WORKERS ?= 2
pytest: $(VENV)/.full
	$(BIN)/pytest -q --durations=15 -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder

# Train (the race, then the certification on held-out seeds: training/certify.py), export,
# then judge the archive on fresh seeds as deployed (calibration, variance split,
# collisions); assess exits non-zero if any entry collides.
default-archive: $(VENV)/.full
	$(BIN)/apo-morl train --algo apo-morl --seed 0 --budget small --out runs/default --no-evaluate
	$(BIN)/apo-morl export runs/default --out policy_store/default_archive
	$(BIN)/apo-morl assess policy_store/default_archive --seeds 100 --out docs/results/default_archive_assess.json

# The same without retraining: certify the existing runs/default (a run trained before the
# certification stage; certifying again starts from the race's rows), export, assess.
certify-default-archive: $(VENV)/.full
	$(BIN)/apo-morl certify runs/default
	$(BIN)/apo-morl export runs/default --out policy_store/default_archive
	$(BIN)/apo-morl assess policy_store/default_archive --seeds 100 --out docs/results/default_archive_assess.json

# The newest releases pyproject.toml's ranges allow, without the constraints file, in a fresh
# venv: does the next constraints bump work? Runs the fast tests (no slow, container or browser
# ones). torch stays $(TORCH_SPEC), the CPU build (any other pulls CUDA); no [peers].
# When to run it and how to bump the pins: docs/deploy.md#dependencies-ranges-and-pins.
LATEST_VENV ?= .venv-latest
# test_pins_match_this_venv compares the pins with the venv the tests run in: here, by design, newer.
FAST_TESTS ?= -m "not slow and not container and not browser" \
	--deselect tests/deploy/test_constraints.py::test_pins_match_this_venv

# $(TORCH_SPEC) goes into the eager upgrade as a requirement too: without it pip replaces it with the
# newest torch the [train] range allows, a CUDA build (2.14.1: 6.8 GB of nvidia-* wheels); the grep
# fails the target if one came in all the same.
check-latest:
	rm -rf $(LATEST_VENV)
	$(PY) -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/pip install --quiet --upgrade pip
	$(LATEST_VENV)/bin/pip install --quiet "$(TORCH_SPEC)"
	$(LATEST_VENV)/bin/pip install --quiet --upgrade --upgrade-strategy eager -e '.[train,dev]' "$(TORCH_SPEC)"
	$(LATEST_VENV)/bin/pip freeze --exclude-editable > $(LATEST_VENV)/freeze.txt
	$(LATEST_VENV)/bin/python -c "import mujoco, torch; print('check-latest: mujoco', mujoco.__version__, 'torch', torch.__version__)"
	! grep -q '^nvidia-' $(LATEST_VENV)/freeze.txt
	$(LATEST_VENV)/bin/pytest -q $(FAST_TESTS) -p no:cacheprovider

clean-venv:
	rm -rf $(VENV) $(LATEST_VENV)
