# bsdual: the two commands of the README are `make demo` and `make test`.
# Both create .venv if it is missing and install everything they need into it.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The CPU build of PyTorch (about 200 MB; the one CI and laptops need). For a GPU, install the
# CUDA build yourself first, e.g. `make demo TORCH="torch"` or `$(BIN)/pip install torch`.
TORCH ?= torch==2.13.0
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: demo test test-logs cpu-info lab docs docs-quarto venv dev drift layers nbtest pytest docs-check clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed pyproject.toml
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

venv: $(VENV)/.installed
dev: $(VENV)/.installed-dev

## The main job: the CPU demo on the embedded synthetic data.
demo: venv
	$(BIN)/bsdual demo --out runs/demo

## Every test: export drift, every notebook, pytest, the docs build and its browser check. The last
## line says which checks were skipped and why (never "all checks passed" after a skipped one).
LOGS := .test-logs
test: dev test-logs cpu-info drift layers nbtest pytest docs-check
	@skips=$$(grep -h '^SKIPPED' $(LOGS)/*.log 2>/dev/null || true); \
	if [ -n "$$skips" ]; then echo "$$skips"; \
	  echo "make test: the checks that ran passed, but some were SKIPPED (above, with why):"; \
	  echo "make test: NOT all checks ran"; \
	else echo "make test: all checks passed (none skipped)"; fi

test-logs:
	@rm -rf $(LOGS); mkdir -p $(LOGS)

## Which CPU ran the tests, and what `--precision auto` picks on it (lesson 91): first in the log.
cpu-info: dev
	@mkdir -p $(LOGS)
	@$(BIN)/python -c "import platform; from bsdual.precision import cpu_bf16_support, resolve_precision; \
	name = next((l.split(':', 1)[1].strip() for l in open('/proc/cpuinfo') if l.startswith('model name')), \
	platform.processor()) if platform.system() == 'Linux' else platform.processor(); \
	print('CPU:', name, cpu_bf16_support()); print('precision auto:', resolve_precision('auto', 'cpu'))" \
	  | tee $(LOGS)/cpu.log

drift: dev
	@bash tools/check_drift.sh

## The module graph: no circle, every import downward (tools/check_layers.py, CONTRIBUTING.md).
layers: dev
	@mkdir -p $(LOGS)
	set -o pipefail; $(BIN)/python tools/check_layers.py | tee $(LOGS)/layers.log

nbtest: dev
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/nbdev-test --n-workers 2 --timing

## pytest without the browser check (docs-check runs it after building the site once).
pytest: dev
	@mkdir -p $(LOGS)
	set -o pipefail; $(BIN)/python -m pytest -q -rs --durations=15 tests --ignore=tests/test_docs_browser.py \
	  | tee $(LOGS)/pytest.log

## The site in _docs/: notebooks executed (IN_TEST=1, cached in _docs_exec/), processed by nbdev,
## rendered by Sphinx (myst-nb, docs/conf.py). See CONTRIBUTING.md.
docs: dev
	$(BIN)/python tools/build_docs.py

## The same notebooks rendered by Quarto (nbdev-docs, _quarto.yml), on a machine that has `quarto`.
docs-quarto: dev
	$(BIN)/python tools/build_docs.py --quarto

## Headless Chromium crawls _docs/ (console errors, links, math, search, previous/next, ...) and
## saves screenshots in _docs_shots/.
docs-check: docs
	@mkdir -p $(LOGS)
	set -o pipefail; BSDUAL_DOCS_BUILT=1 $(BIN)/python -m pytest -q -rs tests/test_docs_browser.py \
	  | tee $(LOGS)/docs-check.log

lab: dev
	$(BIN)/jupyter lab nbs

clean:
	rm -rf _docs _proc _docs_exec _docs_shots $(LOGS) runs/demo
