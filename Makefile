# Two commands do all the set-up: `make demo` and `make test`. Both create or reuse .venv.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# mypy checks the import names (odomlearn.common, …): setuptools maps them to the repository's
# folders, which mypy cannot follow, so it runs on a throw-away tree of symlinks (build/ is ignored).
TYPECHECK := build/typecheck
MYPY_PACKAGES := -p odomlearn.common -p odomlearn.services -p odomlearn.tools

.PHONY: demo test test-fast lint typecheck imports symlink-tree bench bench-outage clean robot-venv docs-check

$(STAMP): pyproject.toml setup.py requirements/robot.txt requirements/full.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch is pinned to 2.13.0 (requirements/full.txt): pip takes the local CPU wheel, not a CUDA build.
	$(PY) -m pip install --quiet -e '.[test,dev]'
	touch $(STAMP)

# DEMO_ARGS adds flags, e.g. `make demo DEMO_ARGS=--view` (the live view beside it: docs/view.md).
DEMO_ARGS ?=
demo: $(STAMP)
	$(VENV)/bin/odomlearn demo $(DEMO_ARGS)

test: $(STAMP)
	$(PY) -m pytest -q --durations=15

# The tests that start no router and no service process (no `integration` mark).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not integration"

# ruff (lint + format, config in pyproject.toml), mypy ([tool.mypy]) and the import layers
# ([tool.importlinter]); CI runs it before the tests.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	@$(MAKE) --no-print-directory typecheck
	@$(MAKE) --no-print-directory imports

imports: $(STAMP) symlink-tree
	cd $(TYPECHECK) && PYTHONPATH=. $(abspath $(VENV))/bin/lint-imports --config $(CURDIR)/pyproject.toml --no-cache

typecheck: $(STAMP) symlink-tree
	cd $(TYPECHECK) && $(abspath $(VENV))/bin/mypy --config-file $(CURDIR)/pyproject.toml \
		--python-executable $(abspath $(PY)) $(MYPY_PACKAGES)

symlink-tree:
	@mkdir -p $(TYPECHECK)/odomlearn
	@for d in common services tools deploy; do ln -sfn ../../../$$d $(TYPECHECK)/odomlearn/$$d; done

bench: $(STAMP)
	$(PY) benchmarks/compute.py
	$(PY) benchmarks/latency.py

# The covariances at the end of VIO outages (about 17 min, so not in bench; docs/fused.md).
bench-outage: $(STAMP)
	@mkdir -p var
	nice -n 5 $(PY) benchmarks/outage_calibration.py --seeds 1 2 3 --json var/outage_calibration.json \
		--plot var/outage_calibration.png

# The docs' runnable command blocks, the slow ones too, each document in an empty folder; the outputs
# marked for it are written back into the files (tools/docs_check.py; make test runs the fast ones).
docs-check: $(STAMP)
	$(PY) tools/docs_check.py --all --write

# What a robot installs: inference (ONNX Runtime), bridge, metrics, recorder; no torch (docs/deploy.md).
robot-venv:
	$(PYTHON) -m venv .venv-robot
	.venv-robot/bin/python -m pip install --quiet -r requirements/robot.txt
	.venv-robot/bin/python -m pip install --quiet --no-deps .
	.venv-robot/bin/python -c "import importlib.util as u; assert u.find_spec('torch') is None; print('robot venv: no torch')"

clean:
	rm -rf $(VENV) .venv-robot var build *.egg-info
