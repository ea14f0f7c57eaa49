# Quick start: `make serve` and `make test` on a fresh machine; both create .venv first.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install serve test test-fast torch test-torch fuzz lint test-image bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[pocl,test,cluster,plots]'
	touch $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/currents serve   # CURRENTS_HOST, CURRENTS_PORT, CURRENTS_DATA_DIR (127.0.0.1, 8000, ./data)

test: lint
	$(PY) -m pytest -q $(PYTEST_ARGS)

# everything but the tests that start processes (servers, Dask, the CLI, browsers): seconds
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

# PyTorch for the bridge (docs/torch.md), into .venv: TORCH (default torch==2.13.0) from
# TORCH_INDEX when given, e.g. PyTorch's CPU-only index (PyPI's Linux wheels bundle CUDA: GBs)
TORCH       ?= torch==2.13.0
TORCH_INDEX ?=
torch: $(STAMP)
	$(PY) -m pip install --quiet '$(TORCH)' $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))

# the PyTorch bridge's tests, torch installed first
test-torch: torch
	$(PY) -m pytest -q tests/test_torch.py

# schemathesis against a real server, longer than in make test
fuzz: $(STAMP)
	CURRENTS_FUZZ_EXAMPLES=$${CURRENTS_FUZZ_EXAMPLES:-300} $(PY) -m pytest -q -s tests/test_fuzz.py

# the linter, the formatter's check and the type checker (strict on domain/ and compute/: pyproject.toml)
lint: $(STAMP)
	$(VENV)/bin/ruff check service tests bench
	$(VENV)/bin/ruff format --check service tests bench
	$(VENV)/bin/mypy

# builds docker/Dockerfile with buildah on a debootstrap base and checks the running image
test-image: $(STAMP)
	PY=$(PY) bash docker/test-image.sh

bench: $(STAMP)
	$(PY) bench/pair.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) build dist .pytest_cache
