# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1

.PHONY: test demo venv bench clean clean-kernels

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,plot]'
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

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
