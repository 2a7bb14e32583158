# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1

.PHONY: test test-fast lint demo venv bench clean clean-kernels

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,plot]'
	touch $(STAMP)

venv: $(STAMP)

# pytest-xdist: a worker per core, a test file's tests on one worker (tests/conftest.py)
WORKERS := -n auto --dist loadfile

# The whole suite, what CI runs (.ci/run): the linters first, then every tier.
test: lint
	$(PY) -m pytest -q $(WORKERS)

# The edit loop: the unit tier, without the daemon runs, the network namespaces, SocketCAN and the
# long ones (the markers in pyproject.toml).
test-fast: $(STAMP)
	$(PY) -m pytest -q $(WORKERS) -m "not e2e and not netns and not vcan and not slow"

# ruff (pyflakes, bugbear, import order) and import-linter (the layering's contracts), both
# configured in pyproject.toml; no cache, so that a module that became a package is seen as one.
lint: $(STAMP)
	$(VENV)/bin/ruff check --no-cache .
	$(VENV)/bin/lint-imports --no-cache

demo: $(STAMP)
	$(PY) -m arrowd.demo

bench: $(STAMP)
	$(PY) bench/paper_table.py

clean:
	rm -rf $(VENV) build *.egg-info

# numba's compiled kernels beside the sources (docs/daemon.md, "Pacing": a kernel keeps a callee
# of another module as it was compiled, so remove them after editing a kernel module by hand)
clean-kernels:
	find arrowd drivers sim_plant -path '*/__pycache__/*' \( -name '*.nbi' -o -name '*.nbc' \) -delete

# the generated pages of docs/ (the configuration reference, from the parsers)
.PHONY: docs
docs: $(STAMP)
	$(PY) tools/config_reference.py
